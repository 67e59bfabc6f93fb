"""``pals bridge run``: drive, controller and gateway logger on one bus, started, stopped cleanly.

On a real inter-process bus (``socketcan``, ``udp_multicast``, any python-can interface) the
three run as processes (``python -m pals_cli.main bridge drive|controller|log``), each writing a
JSON summary: logger first, then drive, then controller; when the controller exits the others
get SIGINT and finalise their files. On ``virtual`` they run as threads of this process.
The caller hands a run its plant and law (``plant_factory`` / ``law_factory``: pals_cli builds
the rig model and the H-inf law); without them only the protocol-test parts run
(:func:`protocol_plant`, :func:`protocol_law`).

Output directory: ``bus.mcap``, ``bus.log`` (the bus from the road's start, t = 0 as in
``pals simulate``), ``startup.log`` (the frames before it), ``drive.json``, ``controller.json``,
``logger.json``, ``run.json``; compared with ``pals simulate`` by :mod:`can_bridge.equivalence`.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from analysis.errors import ConfigError
from analysis.parameters import parse_overrides
from can_bridge.cia402 import MODE_POSITION, MODE_TORQUE
from can_bridge.controller_node import PACE_LAG_SYNCS, ControlLaw, DeflectionRateLaw
from can_bridge.drive_node import InertiaPlant, Plant

log = logging.getLogger(__name__)

PLANTS = ("rig", "inertia")
LAWS = ("hinf", "test")


@dataclass
class RunConfig:
    scheme: str = "torque"
    road: str = "harmonic"
    duration_s: float = 5.0
    out_dir: str = "out/bridge"
    timing: str = "lockstep"
    rate_hz: float = 200.0
    interface: str = "virtual"
    channel: str | None = None
    bitrate: int | None = None
    plant: str = "rig"
    #: rig plant engine (``pals bridge drive --engine``; None: the default with its fallback)
    engine: str | None = None
    law: str = "hinf"
    set_items: tuple[str, ...] = ()
    seed: int = 0
    formats: tuple[str, ...] = (".mcap", ".log")
    sync_counter: bool = False
    #: SCHED_FIFO priority of the drive and controller processes (0: off; None: the nodes'
    #: default, can_bridge.realtime.DEFAULT_RT_PRIORITY with realtime timing)
    rt_priority: int | None = None
    #: --lockstep on processes: SYNCs the logger may fall behind before the controller waits
    pace_lag_syncs: int = PACE_LAG_SYNCS
    extra_env: dict = field(default_factory=dict)


def _bus_args(cfg: RunConfig) -> list[str]:
    args = ["--interface", cfg.interface]
    if cfg.channel:
        args += ["--channel", cfg.channel]
    if cfg.bitrate:
        args += ["--bitrate", str(cfg.bitrate)]
    return args


def _outputs(cfg: RunConfig) -> list[Path]:
    return [Path(cfg.out_dir) / f"bus{s}" for s in cfg.formats]


#: the frames before the road's start (boot-up, NMT, the enabling sequence): candump
STARTUP_LOG = "startup.log"
#: the logger's progress (frames, controlled cycles and time), rewritten 4 times a second
PROGRESS_FILE = "logger.progress"


#: seconds between two progress reports of :func:`run_bridge`
PROGRESS_INTERVAL_S = 0.25


#: a run's plant / control law from its config and its parsed ``--set`` values
PlantFactory = Callable[[RunConfig, dict], Plant]
LawFactory = Callable[[RunConfig, dict], ControlLaw]


def protocol_plant(cfg: RunConfig, overrides: dict) -> Plant:
    """The plant can_bridge builds itself: ``inertia`` (:class:`InertiaPlant`) only."""
    if cfg.plant not in PLANTS:
        raise ConfigError(f"unknown plant {cfg.plant!r} (choose {', '.join(PLANTS)})")
    if cfg.plant != "inertia":
        raise ConfigError(f"--plant {cfg.plant} is built by the caller (plant_factory)")
    return InertiaPlant()


def protocol_law(cfg: RunConfig, overrides: dict) -> ControlLaw:
    """The law can_bridge builds itself: ``test`` (:class:`DeflectionRateLaw`) only."""
    if cfg.scheme not in ("torque", "position"):
        raise ConfigError(f"unknown scheme {cfg.scheme!r} (choose torque or position)")
    if cfg.law not in LAWS:
        raise ConfigError(f"unknown law {cfg.law!r} (choose {', '.join(LAWS)})")
    if cfg.law != "test":
        raise ConfigError(f"--law {cfg.law} is built by the caller (law_factory)")
    return DeflectionRateLaw(
        MODE_TORQUE if cfg.scheme == "torque" else MODE_POSITION, period_s=1.0 / cfg.rate_hz
    )


def run_bridge(
    cfg: RunConfig,
    progress: Callable[[dict], None] | None = None,
    *,
    plant_factory: PlantFactory = protocol_plant,
    law_factory: LawFactory = protocol_law,
) -> dict:
    """Run the three nodes for ``cfg.duration_s`` of controlled time; returns the run summary.

    ``progress``: called about every :data:`PROGRESS_INTERVAL_S` while the run goes with the
    logger's count so far: ``frames`` received, ``cycles`` and ``controlled_s`` [s] since the
    road's start (``started``: whether it has started). ``plant_factory`` / ``law_factory``
    build the drive's plant and the controller's law of a ``virtual`` (in-process) run; the
    node processes of any other interface build their own (``pals bridge drive|controller``).
    """
    from can_bridge.bus import check_interface

    if cfg.timing not in ("lockstep", "realtime"):
        raise ConfigError(f"timing must be lockstep or realtime, got {cfg.timing!r}")
    check_interface(cfg.interface)  # before any node is started or any file made
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    if cfg.interface == "virtual":
        summary = _run_threads(cfg, progress, plant_factory, law_factory)
    else:
        summary = _run_processes(cfg, progress)
    summary["wall_time_s"] = round(time.monotonic() - t0, 3)
    summary["config"] = {k: v for k, v in asdict(cfg).items() if k != "extra_env"}
    summary["files"] = [str(p) for p in _outputs(cfg)] + [str(out / STARTUP_LOG)]
    try:
        (out / "run.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    except OSError as exc:  # e.g. the disk the logs filled: the summary is still returned
        log.error("could not write %s: %s", out / "run.json", exc)
        summary["problems"].append(f"run.json not written: {exc}")
        summary["exit_code"] = summary["exit_code"] or 2
    return summary


def _run_threads(
    cfg: RunConfig, progress, plant_factory: PlantFactory, law_factory: LawFactory
) -> dict:
    from can_bridge.bus import make_bus
    from can_bridge.controller_node import ControllerConfig, ControllerNode
    from can_bridge.drive_node import DriveConfig, DriveNode
    from can_bridge.logger import log_bus, make_logger

    try:
        overrides = parse_overrides(list(cfg.set_items)) if cfg.set_items else {}
    except (KeyError, ValueError) as exc:
        raise ConfigError(f"--set: {exc.args[0] if exc.args else exc}") from None
    channel = cfg.channel or f"pals-run-{os.getpid()}-{id(cfg)}"
    period = 1.0 / cfg.rate_hz
    law = law_factory(cfg, overrides)
    plant = plant_factory(cfg, overrides)
    buses = [make_bus("virtual", channel) for _ in range(3)]
    lock = cfg.timing == "lockstep"
    drive = DriveNode(
        buses[0],
        plant,
        DriveConfig(
            period_s=period,
            sync_timeout_s=1.0 if lock else None,
            csp_substeps=20 if lock else 5,
            heartbeat_clock="sync" if lock else "wall",
        ),
    )
    logger = make_logger(
        _outputs(cfg),
        start_at="enabled",
        startup_outputs=[Path(cfg.out_dir) / STARTUP_LOG],
        time_base="sync" if lock else "wall",
        period_s=period,
        metadata=_metadata(cfg),
    )
    ctl = ControllerNode(
        buses[1],
        law,
        ControllerConfig(
            rate_hz=cfg.rate_hz,
            timing=cfg.timing,
            duration_s=cfg.duration_s,
            sync_counter=cfg.sync_counter,
        ),
    )
    stop_drive, stop_log = threading.Event(), threading.Event()
    results: dict = {}

    def run_logger() -> None:
        # A logger that fails (disk full, a file gone) must not take the control loop with it:
        # the drive and controller go on with their own safety behaviour; the failure is a
        # problem of the run (exit code != 0) and what was written stays readable.
        try:
            results["logger"] = log_bus(buses[2], logger, stop_log)
        except OSError as exc:
            log.error("logger failed: %s", exc)
            results["logger_error"] = str(exc)

    t_log = threading.Thread(target=run_logger, name="pals-logger", daemon=True)
    t_drive = threading.Thread(
        target=lambda: results.update(drive=drive.run(stop_drive)), name="pals-drive", daemon=True
    )
    t_log.start()
    t_drive.start()
    done = threading.Event()
    t_progress = None
    if progress is not None:

        def report() -> None:
            while not done.wait(PROGRESS_INTERVAL_S):
                progress(logger.progress())

        t_progress = threading.Thread(target=report, name="pals-progress", daemon=True)
        t_progress.start()
    try:
        res = ctl.run()
    finally:
        done.set()
        if t_progress is not None:
            t_progress.join(1)
        time.sleep(0.05)
        stop_drive.set()
        t_drive.join(5)
        time.sleep(0.05)
        stop_log.set()
        t_log.join(10)
        for b in buses:
            b.shutdown()
    results["controller"] = res.summary()
    return _combine(cfg, results)


def _metadata(cfg: RunConfig) -> dict:
    return {
        "scheme": cfg.scheme,
        "road": cfg.road,
        "timing": cfg.timing,
        "rate_hz": cfg.rate_hz,
        "plant": cfg.plant,
        "law": cfg.law,
        "set": ";".join(cfg.set_items),
    }


def _combine(cfg: RunConfig, results: dict) -> dict:
    ctl = results.get("controller") or {}
    code = ctl.get("exit_code", 1)
    problems = []
    if "logger_error" in results:
        problems.append(f"logger failed: {results['logger_error']}")
    for node in ("drive", "logger"):
        if node not in results and not (node == "logger" and "logger_error" in results):
            problems.append(f"{node} did not report")
    missing = _unlogged_syncs(ctl, results.get("logger"))
    if missing:
        problems.append(
            f"the bus log misses {missing} of the {ctl['counts']['syncs_sent']} SYNC cycles "
            "(the logger fell behind the bus)"
        )
    return {
        "exit_code": code if code else (1 if problems else 0),
        "problems": problems,
        "controller": ctl,
        "drive": results.get("drive"),
        "logger": results.get("logger"),
    }


def _unlogged_syncs(ctl: dict, logger: dict | None) -> int:
    """SYNCs the controller sent that neither of the logger's logs holds (0 if unknown)."""
    sent = (ctl.get("counts") or {}).get("syncs_sent")
    if not sent or not logger:
        return 0
    logged = sum(
        int((part.get("per_id") or {}).get("0x080", 0))
        for part in (logger, logger.get("startup") or {})
    )
    return max(0, int(sent) - logged)


def _spawn(args: list[str], cfg: RunConfig, name: str, out: Path) -> subprocess.Popen:
    env = dict(os.environ)
    env.update(cfg.extra_env)
    err = open(out / f"{name}.stderr", "wb")
    cmd = [sys.executable, "-m", "pals_cli.main", "bridge"] + args
    log.info("starting %s: %s", name, " ".join(cmd))
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env)


def last_error_line(stderr_path: Path) -> str | None:
    """The last ``error: ...`` line a node wrote to its stderr file (its own words), or None."""
    try:
        with open(stderr_path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 65536))  # the tail is enough: the error line is the last
            lines = f.read().decode("utf-8", "replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith("error:"):
            return line[len("error:") :].strip()
    return None


def _wait_file(path: Path, proc: subprocess.Popen, timeout_s: float, name: str) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if path.exists():
            return
        if proc.poll() is not None:
            stderr = path.parent / (name + ".stderr")
            said = last_error_line(stderr)
            if said:
                raise ConfigError(f"{name}: {said}")
            raise ConfigError(
                f"{name} exited with code {proc.returncode} before it was ready (see {stderr})"
            )
        time.sleep(0.02)
    raise ConfigError(f"{name} not ready within {timeout_s} s")


def _stop(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _read_progress(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # not written yet, or being replaced


def _run_processes(cfg: RunConfig, progress=None) -> dict:
    out = Path(cfg.out_dir)
    bus = _bus_args(cfg)
    lock = ["--lockstep"] if cfg.timing == "lockstep" else ["--realtime"]
    rate = ["--rate", repr(cfg.rate_hz)]
    sets = [a for item in cfg.set_items for a in ("--set", item)]
    for name in ("logger", "drive"):
        (out / f"{name}.ready").unlink(missing_ok=True)
    (out / PROGRESS_FILE).unlink(missing_ok=True)  # not a previous run's progress
    log_args = (
        ["log"]
        + bus
        + [a for p in _outputs(cfg) for a in ("--out", str(p))]
        + ["--time-base", "sync" if cfg.timing == "lockstep" else "wall"]
        + rate
        + [
            "--start-at",
            "enabled",
            "--startup-out",
            str(out / STARTUP_LOG),
            "--progress-file",
            str(out / PROGRESS_FILE),
        ]
        + ["--summary", str(out / "logger.json"), "--ready-file", str(out / "logger.ready")]
        + [a for k, v in _metadata(cfg).items() for a in ("--meta", f"{k}={v}")]
    )
    rt = ["--rt-priority", str(cfg.rt_priority)] if cfg.rt_priority is not None else []
    drive_args = (
        ["drive"]
        + bus
        + rate
        + lock
        + rt
        + ["--plant", cfg.plant, "--road", cfg.road, "--seed", str(cfg.seed)]
        + sets
        + (["--engine", cfg.engine] if cfg.engine else [])
        + ["--summary", str(out / "drive.json"), "--ready-file", str(out / "drive.ready")]
    )
    ctl_args = (
        ["controller"]
        + bus
        + rate
        + lock
        + rt
        + ["--scheme", cfg.scheme, "--law", cfg.law, "--duration", repr(cfg.duration_s)]
        + sets
        + ["--summary", str(out / "controller.json")]
        + (["--sync-counter"] if cfg.sync_counter else [])
        # lockstep: as fast as the logger keeps up (a datagram bus drops what it cannot hold)
        + (
            ["--pace-file", str(out / PROGRESS_FILE), "--pace-lag", str(cfg.pace_lag_syncs)]
            if cfg.timing == "lockstep"
            else []
        )
    )
    procs: dict[str, subprocess.Popen] = {}
    try:
        procs["logger"] = _spawn(log_args, cfg, "logger", out)
        _wait_file(out / "logger.ready", procs["logger"], 30, "logger")
        procs["drive"] = _spawn(drive_args, cfg, "drive", out)
        _wait_file(out / "drive.ready", procs["drive"], 60, "drive")
        procs["controller"] = _spawn(ctl_args, cfg, "controller", out)
        budget = 120 + cfg.duration_s * (20 if cfg.timing == "realtime" else 10)
        t_end = time.monotonic() + budget
        while True:
            try:
                procs["controller"].wait(
                    max(0.0, min(PROGRESS_INTERVAL_S, t_end - time.monotonic()))
                )
                break
            except subprocess.TimeoutExpired:
                if time.monotonic() >= t_end:
                    procs["controller"].kill()
                    procs["controller"].wait()
                    break
            if progress is not None:
                p = _read_progress(out / PROGRESS_FILE)
                if p is not None:
                    progress(p)
        time.sleep(0.1)
        _stop(procs["drive"])
        time.sleep(0.1)
        _stop(procs["logger"])
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    results: dict = {}
    for name in ("controller", "drive", "logger"):
        f = out / f"{name}.json"
        if f.exists():
            try:
                results[name] = json.loads(f.read_text())
            except ValueError:
                pass
    summary = _combine(cfg, results)
    summary["return_codes"] = {n: p.returncode for n, p in procs.items()}
    return summary
