"""CiA 301 network management: the NMT slave state machine, heartbeat producer and consumer.

Pure Python, no bus: the nodes feed these objects with decoded commands and the current time
(seconds, any monotonic clock) and send what they return. The COB-IDs and state bytes are those
of ``tests/files/can-schema.md``: NMT on 0x000 (command, node-ID; 0 = all nodes), heartbeat on
0x700 + node-ID carrying the NMT state every 100 ms.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
HEARTBEAT_BASE = 0x700

#: Heartbeat producer time 0x1017 of every rig node (spec: every 100 ms).
HEARTBEAT_PERIOD_S = 0.100
#: [s] without a SYNC after which a lockstep run clock follows the node's clock again
RUN_CLOCK_IDLE_S = 1.0


class NmtState(enum.IntEnum):
    """NMT state as the heartbeat byte encodes it (CiA 301 Table 'heartbeat state')."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class NmtCommand(enum.IntEnum):
    """NMT command specifier, byte 0 of COB-ID 0x000."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtSlave:
    """The NMT state machine of one node (CiA 301 Fig. 48), plus its heartbeat producer.

    After power-on the node sends its boot-up message (a heartbeat with state 0x00) and enters
    pre-operational on its own; START makes it operational (PDOs allowed), STOP stops it (only
    NMT and heartbeat), RESET_NODE / RESET_COMMUNICATION go back through boot-up. ``reset_count``
    counts resets so the application can reinitialise itself (a node reset clears the drive).
    """

    def __init__(self, node_id: int, heartbeat_period_s: float = HEARTBEAT_PERIOD_S):
        if not 1 <= node_id <= 127:
            raise ValueError(f"node-ID must be 1..127, got {node_id}")
        self.node_id = node_id
        self.heartbeat_period_s = float(heartbeat_period_s)
        self.state = NmtState.BOOT_UP
        self.reset_count = 0
        self.unknown_commands = 0
        self._next_heartbeat_s: float | None = None
        self._boot_pending = True

    @property
    def heartbeat_cob_id(self) -> int:
        return HEARTBEAT_BASE + self.node_id

    @property
    def pdo_allowed(self) -> bool:
        """PDOs (and SYNC processing) run only in operational (CiA 301 Table 'NMT states')."""
        return self.state == NmtState.OPERATIONAL

    def on_command(self, command: int, node_id: int) -> bool:
        """Apply one NMT frame. Returns True if it addressed this node and changed something.

        Commands for other nodes and unknown specifiers are ignored (the latter logged): CiA 301
        gives a slave no way to reject an NMT command, so ignoring is the safe reading.
        """
        if node_id not in (0, self.node_id):
            return False
        try:
            cmd = NmtCommand(command)
        except ValueError:
            # debug, not warning: a flood of bad frames must not become a flood of log lines
            log.debug("node %d: unknown NMT command 0x%02X ignored", self.node_id, command)
            self.unknown_commands += 1
            return False
        before = self.state
        if cmd in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self.reset_count += 1
            self.state = NmtState.BOOT_UP
            self._boot_pending = True
            self._next_heartbeat_s = None
            return True
        if self.state == NmtState.BOOT_UP:
            # Boot-up finishes on its own (next poll); a command that arrives first still applies.
            self._boot_pending = True
        if cmd == NmtCommand.START:
            self.state = NmtState.OPERATIONAL
        elif cmd == NmtCommand.STOP:
            self.state = NmtState.STOPPED
        elif cmd == NmtCommand.ENTER_PRE_OPERATIONAL:
            self.state = NmtState.PRE_OPERATIONAL
        return self.state != before

    def poll(self, now_s: float) -> list[int]:
        """Heartbeat bytes to send now (boot-up first, then one state byte every period)."""
        out: list[int] = []
        if self._boot_pending:
            self._boot_pending = False
            out.append(int(NmtState.BOOT_UP))
            if self.state == NmtState.BOOT_UP:
                self.state = NmtState.PRE_OPERATIONAL  # transition 2: automatic after boot-up
            self._next_heartbeat_s = now_s + self.heartbeat_period_s
            return out
        if self._next_heartbeat_s is None:
            self._next_heartbeat_s = now_s
        if now_s >= self._next_heartbeat_s:
            out.append(int(self.state))
            # Schedule from the nominal time, but never let a stall queue up a burst.
            self._next_heartbeat_s = max(
                self._next_heartbeat_s + self.heartbeat_period_s,
                now_s + 0.5 * self.heartbeat_period_s,
            )
        return out


@dataclass
class _Watched:
    timeout_s: float
    last_seen_s: float | None = None
    state: NmtState | None = None
    boot_ups: int = 0
    lost: bool = False


@dataclass
class HeartbeatConsumer:
    """Heartbeat consumer (0x1016): watches nodes, reports those silent for longer than their
    timeout.

    A node counts as lost if it was never heard within ``timeout_s`` of :meth:`start`, or if its
    last heartbeat is older than ``timeout_s``. A boot-up message from a node that was already
    running is counted (``boot_ups``): it means the node rebooted and lost its configuration.
    """

    nodes: dict[int, _Watched] = field(default_factory=dict)
    started_s: float | None = None
    bad_heartbeats: int = 0  # heartbeat frames with a state byte no NMT state has

    def watch(self, node_id: int, timeout_s: float) -> None:
        self.nodes[node_id] = _Watched(timeout_s=float(timeout_s))

    def start(self, now_s: float) -> None:
        self.started_s = now_s
        for w in self.nodes.values():
            w.lost = False

    def on_heartbeat(self, node_id: int, state_byte: int, now_s: float) -> bool:
        """Record one heartbeat. Returns True if it is a boot-up of an already-seen node."""
        w = self.nodes.get(node_id)
        if w is None:
            return False
        try:
            state = NmtState(state_byte)
        except ValueError:
            log.debug("node %d: heartbeat with unknown state 0x%02X", node_id, state_byte)
            self.bad_heartbeats += 1
            return False
        rebooted = state == NmtState.BOOT_UP and w.state is not None
        if state == NmtState.BOOT_UP:
            w.boot_ups += 1
        w.last_seen_s = now_s
        w.state = state
        return rebooted

    def state_of(self, node_id: int) -> NmtState | None:
        return self.nodes[node_id].state

    def credit(self, blind_s: float, now_s: float) -> None:
        """The consumer itself did not run for ``blind_s`` [s] before ``now_s``: that time is not
        held against the nodes (never moved past ``now_s``)."""
        if self.started_s is not None:
            self.started_s = min(now_s, self.started_s + blind_s)
        for w in self.nodes.values():
            if w.last_seen_s is not None:
                w.last_seen_s = min(now_s, w.last_seen_s + blind_s)

    def expired(self, now_s: float) -> list[int]:
        """Node-IDs whose heartbeat is overdue at ``now_s`` (marks them lost)."""
        out = []
        for node_id, w in self.nodes.items():
            ref = w.last_seen_s if w.last_seen_s is not None else self.started_s
            if ref is None:
                continue
            if now_s - ref > w.timeout_s:
                w.lost = True
                out.append(node_id)
        return out


class RunClock:
    """The run's time [s] that heartbeats are produced and consumed on.

    ``mode="wall"``: the node's clock as given. ``mode="sync"`` (``--lockstep``, where the
    controlled time runs at the pace of the SYNCs, not of the wall clock): each SYNC advances it
    by one SYNC period ``period_s``; while no SYNC has come for ``idle_s`` of the node's clock
    (boot, after the run) it follows that clock. A producer and a consumer on this clock keep
    the declared 100 ms heartbeat cycle in the controlled time, also across a stall of the
    process shorter than ``idle_s`` (a loaded machine, a VM pause: up to 0.27 s seen).
    """

    def __init__(
        self, mode: str = "wall", period_s: float = 0.005, idle_s: float = RUN_CLOCK_IDLE_S
    ):
        if mode not in ("wall", "sync"):
            raise ValueError(f"run clock mode must be wall or sync, got {mode!r}")
        self.mode = mode
        self.period_s = float(period_s)
        self.idle_s = float(idle_s)
        self._t: float | None = None
        self._last_clock: float | None = None
        self._last_sync: float | None = None

    def now(self, clock_s: float) -> float:
        """The run time at the node's clock reading ``clock_s``."""
        if self.mode == "wall":
            return clock_s
        if self._t is None:
            self._t = clock_s
        elif self._last_sync is None or clock_s - self._last_sync > self.idle_s:
            self._t += max(0.0, clock_s - self._last_clock)
        self._last_clock = clock_s
        return self._t

    def on_sync(self, clock_s: float) -> float:
        """A SYNC was sent or received at ``clock_s``: one period more (sync mode)."""
        t = self.now(clock_s)
        if self.mode == "sync":
            self._t = t + self.period_s
            self._last_sync = clock_s
        return self._t if self.mode == "sync" else t
