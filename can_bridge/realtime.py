"""What a real-time Linux gateway process does before its control loop, and inside it.

* :func:`setup_realtime`: ``SCHED_FIFO`` priority, optional CPU affinity and ``mlockall``; where
  the process may not (no CAP_SYS_NICE / CAP_IPC_LOCK) one warning and normal scheduling.
* :class:`CycleGc`: the cyclic garbage collector disabled inside the loop and run by the loop
  itself in its slack, at most once per ``every_s``, after ``gc.freeze`` of the start-up objects.
* :func:`wait_until`: sleep (in the bus's receive, so frames are still handled) to shortly before
  a deadline, then poll up to it, taking a blocking wait's wake-up jitter out of the SYNC instant.

Why each, and what was measured on the development VM (its whole-machine pauses): docs/bridge.md,
"Real time".
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import time
from dataclasses import dataclass
from typing import Callable

log = logging.getLogger(__name__)

#: default SCHED_FIFO priority of the drive and controller nodes with --realtime (1..99): above
#: every normal task, below the kernel's own real-time threads (migration, watchdogs at 99)
DEFAULT_RT_PRIORITY = 50

_MCL_CURRENT = 1
_MCL_FUTURE = 2


@dataclass
class RealtimeStatus:
    """What :func:`setup_realtime` obtained (reported in the node's summary)."""

    priority: int = 0  # SCHED_FIFO priority in effect (0: normal scheduling)
    cpus: tuple[int, ...] | None = None  # CPU affinity in effect (None: all)
    memory_locked: bool = False
    warnings: tuple[str, ...] = ()

    def as_dict(self) -> dict:
        return {
            "sched_fifo_priority": self.priority,
            "cpus": list(self.cpus) if self.cpus is not None else None,
            "memory_locked": self.memory_locked,
            "warnings": list(self.warnings),
        }


def parse_cpus(text: str | None) -> tuple[int, ...] | None:
    """``"0"``, ``"0,1"``, ``"0-1"`` -> CPU numbers; ``None``/``""`` -> None (all CPUs)."""
    if not text:
        return None
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise ValueError(f"CPU list expects numbers like 0,1 or 0-1, got {text!r}") from None
        if a < 0 or b < a:
            raise ValueError(f"bad CPU range {part!r} in {text!r}")
        out.update(range(a, b + 1))
    return tuple(sorted(out))


def setup_realtime(
    priority: int, cpus: tuple[int, ...] | None = None, lock_memory: bool = True
) -> RealtimeStatus:
    """Apply the real-time settings to the calling process; never raises for a missing right.

    ``priority`` 0 leaves the scheduling alone (and then locks no memory either: a normal
    process has no business pinning its pages). Each setting that cannot be applied adds one
    warning (logged once, kept in the status).
    """
    warnings: list[str] = []
    status = RealtimeStatus()
    if cpus is not None:
        try:
            os.sched_setaffinity(0, set(cpus))
            status.cpus = tuple(sorted(os.sched_getaffinity(0)))
        except (OSError, ValueError, AttributeError) as exc:
            warnings.append(f"CPU affinity {list(cpus)} not set ({exc}); running on all CPUs")
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
            status.priority = int(priority)
        except (PermissionError, AttributeError, OSError) as exc:
            warnings.append(
                f"SCHED_FIFO priority {priority} not permitted ({exc}); running with "
                f"normal scheduling (expect more jitter on a loaded machine)"
            )
        if lock_memory:
            ok, why = _mlockall()
            status.memory_locked = ok
            if not ok:
                warnings.append(f"memory not locked ({why}); page faults may delay a cycle")
    for w in warnings:
        log.warning("real-time setup: %s", w)
    status.warnings = tuple(warnings)
    return status


def _mlockall() -> tuple[bool, str]:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6", use_errno=True)
        rc = libc.mlockall(_MCL_CURRENT | _MCL_FUTURE)
    except (OSError, AttributeError) as exc:
        return False, str(exc)
    if rc != 0:
        return False, os.strerror(ctypes.get_errno())
    return True, ""


class CycleGc:
    """Garbage collection under the loop's control (see the module docstring).

    ``enter()`` at loop start (collect + freeze + disable), ``maybe_collect(slack_s)`` once per
    cycle with the time left before the next deadline, ``exit()`` at loop end (re-enables the
    collector if it was enabled at ``enter``). ``runs`` / ``max_s`` report what the collections
    cost [s].
    """

    def __init__(
        self,
        every_s: float = 1.0,
        min_slack_s: float = 2e-4,
        clock: Callable[[], float] = time.perf_counter,
    ):
        self.every_s = every_s
        self.min_slack_s = min_slack_s
        self.clock = clock
        self.runs = 0
        self.max_s = 0.0
        self._was_enabled = True
        self._last = 0.0

    def enter(self) -> None:
        gc.collect()
        gc.freeze()
        self._was_enabled = gc.isenabled()
        gc.disable()
        self._last = self.clock()

    def maybe_collect(self, slack_s: float) -> None:
        now = self.clock()
        if now - self._last < self.every_s or slack_s < self.min_slack_s:
            return
        gc.collect(1)  # the young generations: what the cycles allocated since the last run
        t = self.clock()
        self.runs += 1
        self.max_s = max(self.max_s, t - now)
        self._last = t

    def exit(self) -> None:
        if self._was_enabled:
            gc.enable()

    def as_dict(self) -> dict:
        return {"runs": self.runs, "max_ms": round(self.max_s * 1e3, 3)}


def wait_until(
    deadline: float, receive: Callable[[float], None], clock: Callable[[], float], spin_s: float
) -> None:
    """Handle frames until ``deadline`` [s on ``clock``]: ``receive(timeout_s)`` blocks for at
    most its argument; the last ``spin_s`` [s] are polled with timeout 0 (a precise deadline)."""
    while True:
        remaining = deadline - clock()
        if remaining <= 0:
            return
        receive(remaining - spin_s if remaining > spin_s else 0.0)
