"""A private Linux network namespace for running bridge nodes over ``udp_multicast``.

Multicast must never leave the machine's loopback or a namespace we create: each
:class:`NetworkNamespace` is ``<prefix>-<pid>-<n>`` with only ``lo`` up and the 224.0.0.0/4 route
on it. Processes started through it run under ``ip netns exec``; :meth:`NetworkNamespace.close`
kills what is left inside (only pids ``ip netns pids`` names) and deletes the namespace.

Used by the netns tests, ``bench/bench_bridge.py`` and the reliability campaign. Needs root and
iproute2; :func:`unavailable_reason` says why not, for a skip message.
"""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_counter = itertools.count()


def unavailable_reason() -> str | None:
    """``None`` when namespaces can be made here, else the reason (for ``pytest.skip``)."""
    if os.geteuid() != 0:
        return "needs root for `ip netns add`"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    name = f"pals-probe-{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


class NetworkNamespace:
    """A namespace with loopback up and multicast routed to it; a context manager."""

    def __init__(self, prefix: str = "pals", cwd: Path = REPO):
        self.name = f"{prefix}-{os.getpid()}-{next(_counter)}"
        self.cwd = cwd
        self.procs: list[subprocess.Popen] = []
        for cmd in (
            ["ip", "netns", "add", self.name],
            ["ip", "netns", "exec", self.name, "ip", "link", "set", "lo", "up"],
            ["ip", "netns", "exec", self.name, "ip", "route", "add", "224.0.0.0/4", "dev", "lo"],
        ):
            subprocess.run(cmd, check=True, capture_output=True)

    def popen(self, argv: list[str], **kw) -> subprocess.Popen:
        """Start ``argv`` inside the namespace (stdout/stderr piped unless given)."""
        kw.setdefault("stdout", subprocess.PIPE)
        kw.setdefault("stderr", subprocess.PIPE)
        p = subprocess.Popen(["ip", "netns", "exec", self.name, *argv], cwd=self.cwd, **kw)
        self.procs.append(p)
        return p

    def pals(self, *args: str, **kw) -> subprocess.Popen:
        """``pals ARGS`` inside the namespace.

        stderr goes to a temporary file by default, never an unread pipe: a node blocked on a
        full pipe is a stalled node.
        """
        kw.setdefault("stderr", tempfile.TemporaryFile())
        return self.popen([sys.executable, "-m", "pals_cli.main", *args], **kw)

    def python(self, code: str, *args: str, **kw) -> subprocess.Popen:
        return self.popen([sys.executable, "-c", code, *args], **kw)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        pids = subprocess.run(
            ["ip", "netns", "pids", self.name], capture_output=True, text=True
        ).stdout.split()
        for pid in pids:  # only processes inside our own namespace
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
        subprocess.run(["ip", "netns", "del", self.name], capture_output=True)

    def __enter__(self) -> "NetworkNamespace":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
