"""``pals bridge``: the rig on a CAN bus - simulated drive, controller node, gateway logger, run.

Each node is its own command and its own process, usable alone against real hardware; every one
takes ``--interface`` / ``--channel`` / ``--bitrate`` as python-can names them (default
``socketcan`` / ``vcan0``). On exit each prints its JSON summary on stdout (and writes it to
``--summary FILE``). SIGINT / SIGTERM stop a node cleanly: files finalised, exit 0.

``pals bridge log`` imports no Drake: it runs on a gateway board without pydrake.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from pathlib import Path

import click

from analysis.errors import ConfigError
from pals_cli.errors import clean_errors
from pals_cli.options import encoding_option


def _bus_options(fn):
    fn = click.option(
        "--bitrate",
        type=int,
        default=1_000_000,
        show_default=True,
        help="Bit rate [bit/s] where the interface sets it at open time "
        "(SocketCAN takes it from `ip link`).",
    )(fn)
    fn = click.option(
        "--channel",
        default=None,
        metavar="NAME",
        help="python-can channel (default vcan0 for socketcan, 239.74.163.2 for udp_multicast).",
    )(fn)
    fn = click.option(
        "--interface",
        default="socketcan",
        show_default=True,
        help="python-can interface name (socketcan, udp_multicast, virtual, pcan, ...).",
    )(fn)
    return fn


def _timing_options(fn):
    fn = click.option(
        "--lockstep",
        "timing",
        flag_value="lockstep",
        help="Next SYNC only after the previous cycle's TPDOs arrived (tests).",
    )(fn)
    fn = click.option(
        "--realtime",
        "timing",
        flag_value="realtime",
        default=True,
        help="Wall-clock SYNC at the control rate (default).",
    )(fn)
    return fn


def _rate_option(fn):
    return click.option(
        "--rate",
        "rate_hz",
        type=float,
        default=200.0,
        show_default=True,
        metavar="HZ",
        help="SYNC / control rate [Hz] (1..1000).",
    )(fn)


def _rt_option(fn, auto: bool = True):
    default_help = (
        "default: 50 with --realtime, normal scheduling with --lockstep (a lockstep "
        "node runs flat out and must not starve the machine)"
        if auto
        else "default: normal scheduling"
    )
    fn = click.option(
        "--cpus",
        default=None,
        metavar="LIST",
        help="Pin the process to these CPUs (e.g. 1 or 0-1; default: all).",
    )(fn)
    return click.option(
        "--rt-priority",
        type=click.IntRange(0, 99),
        default=None,
        help="Run under SCHED_FIFO with this priority and lock the memory "
        "(0: normal scheduling; " + default_help + "). What a real-time "
        "gateway does so that other load cannot delay a SYNC or a quick "
        "stop; without the right to (root or CAP_SYS_NICE) one warning and "
        "normal scheduling.",
    )(fn)


def _log_rt_option(fn):
    return _rt_option(fn, auto=False)


def _set_rt_priority(priority: int | None, cpus: str | None = None, timing: str = "realtime"):
    """Real-time setup of this process (can_bridge.realtime); returns its status dict."""
    from can_bridge.realtime import DEFAULT_RT_PRIORITY, parse_cpus, setup_realtime

    if priority is None:
        priority = DEFAULT_RT_PRIORITY if timing == "realtime" else 0
    try:
        cpu_set = parse_cpus(cpus)
    except ValueError as exc:
        raise ConfigError(f"--cpus: {exc}") from None
    return setup_realtime(priority, cpu_set).as_dict()


def _check_rate(rate_hz: float) -> None:
    if not (1.0 <= rate_hz <= 1000.0):
        raise ConfigError(f"--rate must be 1..1000 Hz, got {rate_hz:g}")


def _node_items(model_items, set_items, rate_hz: float, duration_s: float | None = None):
    """What a node command checks first: ``--model``, ``--rate`` and (given) a positive
    ``--duration``; returns ``--model``'s items then ``--set``'s (which win)."""
    items = _model_items(model_items) + tuple(set_items)
    _check_rate(rate_hz)
    if duration_s is not None and not duration_s > 0:
        raise ConfigError(f"--duration must be positive, got {duration_s:g}")
    return items


def _stop_event() -> threading.Event:
    """SIGINT and SIGTERM set the event (the node then finishes its cycle and its files)."""
    stop = threading.Event()

    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def _emit(summary: dict, path: str | None) -> None:
    text = json.dumps(summary, indent=2, sort_keys=True, default=str)
    if path:
        tmp = Path(path).with_name(Path(path).name + ".partial")
        tmp.write_text(text + "\n")
        tmp.replace(path)
    click.echo(text)


def _touch(path: str | None) -> None:
    if path:
        Path(path).write_text("ready\n")


def _model_items(value: str | None) -> tuple[str, ...]:
    """``--model NAME|FILE`` as ``NAME=VALUE`` items put before ``--set``'s (which win), so the
    nodes a run starts get the model's values through their own ``--set``."""
    if value is None:
        return ()
    from analysis.parameters import load_parameter_file
    from pals_cli.model import model_path

    values = load_parameter_file(model_path(value))
    return tuple(f"{name}={values[name]!r}" for name in sorted(values))


#: ``controller_node.ControllerConfig.pace_lag_syncs`` (not imported: the CLI starts without
#: python-can; a test holds the two equal)
PACE_LAG_SYNCS = 1000


def _pace_lag_option(hidden: bool = False):
    return click.option(
        "--pace-lag",
        "pace_lag_syncs",
        type=click.IntRange(1, None),
        default=PACE_LAG_SYNCS,
        show_default=True,
        metavar="N",
        hidden=hidden,
        help="--lockstep with processes: the controller holds its SYNCs while the logger is "
        "more than N SYNCs behind (a datagram bus drops what a receive buffer cannot hold).",
    )


def _model_option(fn):
    return click.option(
        "--model",
        "model_items",
        default=None,
        metavar="NAME|FILE",
        help="Parameter file (a saved model, `pals residual --save-model`) or a named model "
        "(`calibrated`: the shipped Table III calibration); `--set` values override it.",
    )(fn)


def _overrides(set_items) -> dict:
    if not set_items:
        return {}
    from pals_cli.model import parse_set

    return parse_set(set_items)


#: Bytes the logger writes per SYNC cycle into one output file, at most (the ~10 frames of a
#: cycle: ~180 B in candump form, ~430 B in MCAP with the decoded channels).
LOG_BYTES_PER_CYCLE = 1000


def _check_log_room(duration_s: float, rate_hz: float, n_files: int, out_dir: str) -> None:
    """One error line before a run whose bus logs cannot fit on the disk at ``out_dir``."""
    from drake_systems.simulate import check_room

    check_room(
        f"--duration {duration_s:g} s",
        0.0,
        duration_s * rate_hz * LOG_BYTES_PER_CYCLE * n_files,
        out_dir,
    )


@click.group()
def bridge() -> None:
    """The rig on a CAN bus: simulated drive (drive), controller node, gateway logger (log), run."""


@bridge.command()
@_bus_options
@_rate_option
@_timing_options
@click.option(
    "--plant",
    type=click.Choice(["rig", "inertia"]),
    default="rig",
    show_default=True,
    help="rig: the Drake rig + drive model; inertia: a protocol-test plant (no Drake).",
)
@click.option(
    "--engine",
    type=click.Choice(["compiled", "symbolic", "numba"]),
    default=None,
    help="Rig plant engine: compiled (the Drake model's equations compiled with numba, "
    "a whole SYNC period per call; default, falls back to symbolic with a "
    "warning), symbolic or numba (Drake's Simulator with the symbolic or the numba "
    "plant).",
)
@click.option(
    "--road",
    default="harmonic",
    show_default=True,
    metavar="ROAD",
    help="Road of the rig plant, as `pals simulate --road`.",
)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option(
    "--set",
    "set_items",
    multiple=True,
    metavar="NAME=VALUE",
    help="Parameter override (repeatable), names as in `pals model`.",
)
@click.option(
    "--rpdo-timeout-periods",
    type=int,
    default=3,
    show_default=True,
    help="SYNC periods without a valid RPDO1 before the drive quick-stops.",
)
@click.option(
    "--sync-timeout",
    "sync_timeout_s",
    type=float,
    default=None,
    metavar="S",
    help="Wall-clock time without a valid RPDO1 before the drive quick-stops "
    "(default: RPDO timeout - 1/2 period; 1 s with --lockstep).",
)
@click.option(
    "--csp-substeps",
    type=click.IntRange(1, 100),
    default=None,
    help="Mode 8: sub-steps of the target ramp over one SYNC period (default 20 with "
    "--lockstep, 5 with --realtime, where each costs a plant step).",
)
@click.option(
    "--torque-slew",
    "torque_slew",
    type=float,
    default=1000.0,
    show_default=True,
    metavar="NM_PER_S",
    help="Slew limit of the target torque [N*m/s, motor shaft].",
)
@click.option(
    "--duration",
    "duration_s",
    type=float,
    default=None,
    metavar="S",
    help="Serve this long [s wall clock] (default: until SIGINT/SIGTERM).",
)
@click.option("--summary", "summary_path", default=None, metavar="FILE.json")
@click.option("--ready-file", default=None, hidden=True)
@_model_option
@_rt_option
@clean_errors
def drive(
    interface,
    channel,
    bitrate,
    rate_hz,
    timing,
    plant,
    engine,
    road,
    seed,
    set_items,
    rpdo_timeout_periods,
    sync_timeout_s,
    csp_substeps,
    torque_slew,
    duration_s,
    summary_path,
    ready_file,
    model_items,
    rt_priority,
    cpus,
):
    """Nodes 1 (CiA 402 drive) and 2 (rig I/O) around the rig model."""
    set_items = _node_items(model_items, set_items, rate_hz)
    from can_bridge.bus import make_bus
    from can_bridge.drive_node import OWN_IDS, DriveConfig, DriveNode
    from pals_cli.bridge_parts import make_plant

    if rpdo_timeout_periods < 1:
        raise ConfigError("--rpdo-timeout-periods must be >= 1")
    if sync_timeout_s is None and timing == "lockstep":
        sync_timeout_s = 1.0
    stop = _stop_event()
    the_plant = make_plant(plant, road, _overrides(set_items), seed, engine)
    rt = _set_rt_priority(rt_priority, cpus, timing)
    bus = make_bus(interface, channel, bitrate, own_ids=OWN_IDS)
    try:
        import dataclasses

        from can_bridge.cia402 import CommandLimits

        if not torque_slew > 0:
            raise ConfigError(f"--torque-slew must be positive, got {torque_slew:g}")
        limits = dataclasses.replace(CommandLimits(), torque_slew_Nm_per_s=torque_slew)
        node = DriveNode(
            bus,
            the_plant,
            DriveConfig(
                period_s=1.0 / rate_hz,
                rpdo_timeout_periods=rpdo_timeout_periods,
                sync_timeout_s=sync_timeout_s,
                limits=limits,
                csp_substeps=csp_substeps or (20 if timing == "lockstep" else 5),
                heartbeat_clock=("sync" if timing == "lockstep" else "wall"),
            ),
        )
        _touch(ready_file)
        summary = node.run(stop, duration_s)
    finally:
        bus.shutdown()
    summary["realtime"] = rt
    _emit(summary, summary_path)


@bridge.command()
@_bus_options
@_rate_option
@_timing_options
@click.option(
    "--scheme",
    type=click.Choice(["torque", "position"]),
    required=True,
    help="H-inf scheme of the paper (Section IV): torque (mode 10) or position (mode 8).",
)
@click.option(
    "--law",
    type=click.Choice(["hinf", "test"]),
    default="hinf",
    show_default=True,
    help="hinf: the paper's scheme; test: a deflection-rate damper for protocol tests.",
)
@click.option(
    "--duration",
    "duration_s",
    type=float,
    default=10.0,
    show_default=True,
    metavar="S",
    help="Controlled time [s] from the first cycle with operation enabled.",
)
@click.option("--set", "set_items", multiple=True, metavar="NAME=VALUE")
@click.option("--sync-counter", is_flag=True, help="Send the 1-byte SYNC counter (1..240).")
@click.option(
    "--heartbeat-timeout",
    "heartbeat_timeout_s",
    type=float,
    default=0.35,
    show_default=True,
    metavar="S",
    help="Heartbeat consumer time for nodes 1 and 2.",
)
@click.option(
    "--tpdo-timeout-periods",
    type=int,
    default=3,
    show_default=True,
    help="Consecutive cycles without the TPDOs before the controller stops.",
)
@click.option(
    "--boot-timeout",
    "boot_timeout_s",
    type=click.FloatRange(min=0.0, min_open=True),
    default=3.0,
    show_default=True,
    metavar="S",
    help="Wait this long for both nodes' heartbeats before NMT start (a `pals bridge drive` "
    "on a new installation compiles its model first, ~10 s).",
)
@click.option(
    "--max-recoveries",
    type=click.IntRange(0, 1000),
    default=3,
    show_default=True,
    help="Re-enable the drive after a quick stop this node's own stall caused (EMCY "
    "controller lost / RPDO timeout right after a late command) at most this "
    "often per minute; 0: stop (exit 3) instead.",
)
@click.option("--summary", "summary_path", default=None, metavar="FILE.json")
@click.option("--pace-file", default=None, hidden=True)
@_pace_lag_option(hidden=True)
@_model_option
@_rt_option
@clean_errors
def controller(
    interface,
    channel,
    bitrate,
    rate_hz,
    timing,
    scheme,
    law,
    duration_s,
    set_items,
    sync_counter,
    heartbeat_timeout_s,
    tpdo_timeout_periods,
    boot_timeout_s,
    max_recoveries,
    summary_path,
    pace_file,
    pace_lag_syncs,
    model_items,
    rt_priority,
    cpus,
):
    """SYNC producer, NMT master and H-inf controller; exits 3 on a safety stop."""
    set_items = _node_items(model_items, set_items, rate_hz, duration_s)
    from can_bridge.bus import make_bus
    from can_bridge.controller_node import OWN_IDS, ControllerConfig, ControllerNode
    from pals_cli.bridge_parts import make_law

    stop = _stop_event()
    the_law = make_law(scheme, law, rate_hz, _overrides(set_items))
    cfg = ControllerConfig(
        rate_hz=rate_hz,
        timing=timing,
        duration_s=duration_s,
        sync_counter=sync_counter,
        heartbeat_timeout_s=heartbeat_timeout_s,
        tpdo_timeout_periods=tpdo_timeout_periods,
        boot_timeout_s=boot_timeout_s,
        max_recoveries_per_min=max_recoveries,
        pace_file=pace_file,
        pace_lag_syncs=pace_lag_syncs,
    )
    rt = _set_rt_priority(rt_priority, cpus, timing)
    bus = make_bus(interface, channel, bitrate, own_ids=OWN_IDS)
    try:
        result = ControllerNode(bus, the_law, cfg).run(stop)
    finally:
        bus.shutdown()
    _emit({**result.summary(), "realtime": rt}, summary_path)
    if result.exit_code:
        click.echo(f"error: {result.reason}", err=True)
        raise SystemExit(result.exit_code)


@bridge.command(name="log")
@_bus_options
@click.option(
    "--out",
    "outputs",
    multiple=True,
    required=True,
    metavar="FILE",
    help="Output file, format by suffix: .log (candump -L), .asc, .blf, .trc, .mcap "
    "(raw + decoded). Repeatable.",
)
@click.option(
    "--time-base",
    type=click.Choice(["wall", "sync"]),
    default="wall",
    show_default=True,
    help="sync: SYNC k at k/rate s (for --lockstep runs).",
)
@click.option(
    "--rate",
    "rate_hz",
    type=float,
    default=200.0,
    show_default=True,
    metavar="HZ",
    help="SYNC rate for --time-base sync.",
)
@click.option(
    "--duration",
    "duration_s",
    type=float,
    default=None,
    metavar="S",
    help="Stop after this long [s] (default: until SIGINT/SIGTERM).",
)
@click.option(
    "--meta",
    "meta_items",
    multiple=True,
    metavar="KEY=VALUE",
    help="Metadata stored in the MCAP 'gateway_logger' record.",
)
@click.option(
    "--start-at",
    type=click.Choice(["first-frame", "enabled"]),
    default="first-frame",
    show_default=True,
    help="t = 0 of the --out files: the first frame, or the road's start (the SYNC "
    "after which the drive first reports operation enabled); with 'enabled' the "
    "frames before it go to the --startup-out files.",
)
@click.option(
    "--startup-out",
    "startup_outputs",
    multiple=True,
    metavar="FILE",
    help="With --start-at enabled: file(s) for the frames before the road's start.",
)
@click.option("--summary", "summary_path", default=None, metavar="FILE.json")
@encoding_option
@click.option("--ready-file", default=None, hidden=True)
@click.option("--progress-file", default=None, hidden=True)
@_log_rt_option
@clean_errors
def log_cmd(
    interface,
    channel,
    bitrate,
    outputs,
    time_base,
    rate_hz,
    duration_s,
    meta_items,
    start_at,
    startup_outputs,
    summary_path,
    encoding,
    ready_file,
    progress_file,
    rt_priority,
    cpus,
):
    """Gateway logger: every frame to candump/ASC/BLF/TRC and/or MCAP, with counters and bus
    load."""
    from can_bridge.bus import make_bus
    from can_bridge.logger import log_bus, make_logger

    _check_rate(rate_hz)
    meta = {}
    for item in meta_items:
        k, sep, v = item.partition("=")
        if not sep or not k:
            raise ConfigError(f"--meta expects KEY=VALUE, got {item!r}")
        meta[k] = v
    stop = _stop_event()
    logger = make_logger(
        list(outputs),
        start_at=start_at,
        startup_outputs=list(startup_outputs),
        progress_path=progress_file,
        bitrate=bitrate,
        time_base=time_base,
        period_s=1.0 / rate_hz,
        metadata=meta,
        channel=channel or interface,
        mcap_encoding=encoding,
    )
    try:
        rt = _set_rt_priority(rt_priority, cpus, "lockstep")  # lockstep: no default priority
        bus = make_bus(interface, channel, bitrate)
    except BaseException:
        logger.close()
        raise
    try:
        _touch(ready_file)
        summary = log_bus(bus, logger, stop, duration_s)
    finally:
        logger.close()
        bus.shutdown()
    summary["realtime"] = rt
    _emit(summary, summary_path)


def format_progress(p: dict, duration_s: float) -> str:
    """The progress line of `pals bridge run`: controlled cycles and time [s], frames logged."""
    frames = int(p.get("frames", 0))
    if not p.get("started"):
        return f"bridge run: starting, {frames} frames"
    return (
        f"bridge run: {int(p.get('cycles', 0))} cycles, "
        f"{float(p.get('controlled_s', 0.0)):.2f}/{duration_s:g} s controlled, {frames} frames"
    )


class _RunProgress:
    """A one-line rich status on stderr while the run goes, only when stderr is a terminal."""

    def __init__(self, duration_s: float, enabled: bool):
        self.duration_s = duration_s
        self._status = None
        if enabled:
            from rich.console import Console

            self._status = Console(stderr=True).status(format_progress({}, duration_s))

    def __enter__(self):
        if self._status is not None:
            self._status.start()
            return self
        return None  # run_bridge then skips progress reports altogether

    def __call__(self, p: dict) -> None:
        self._status.update(format_progress(p, self.duration_s))

    def __exit__(self, *exc):
        if self._status is not None:
            self._status.stop()


@bridge.command()
@click.option("--scheme", type=click.Choice(["torque", "position"]), required=True)
@click.option("--road", default="harmonic", show_default=True, metavar="ROAD")
@click.option(
    "--duration",
    "duration_s",
    type=float,
    default=5.0,
    show_default=True,
    metavar="S",
    help="Controlled time [s].",
)
@click.option(
    "--out",
    "out_dir",
    required=True,
    metavar="DIR",
    help="Output directory: bus.<suffix> per --format, startup.log, JSON summaries.",
)
@click.option(
    "--lockstep",
    "timing",
    flag_value="lockstep",
    default=True,
    help="Deterministic, as fast as possible (default).",
)
@click.option("--realtime", "timing", flag_value="realtime", help="Wall-clock SYNC.")
@_rate_option
@click.option(
    "--interface",
    default="virtual",
    show_default=True,
    help="virtual: the three nodes as threads of this process; any other python-can "
    "interface (socketcan, udp_multicast, ...): three processes on that bus.",
)
@click.option("--channel", default=None, metavar="NAME")
@click.option("--bitrate", type=int, default=None)
@click.option("--plant", type=click.Choice(["rig", "inertia"]), default="rig", show_default=True)
@click.option(
    "--engine",
    type=click.Choice(["compiled", "symbolic", "numba"]),
    default=None,
    help="Rig plant engine of the drive (as `pals bridge drive --engine`).",
)
@click.option("--law", type=click.Choice(["hinf", "test"]), default="hinf", show_default=True)
@click.option("--set", "set_items", multiple=True, metavar="NAME=VALUE")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option(
    "--format",
    "formats",
    multiple=True,
    default=(".mcap", ".log"),
    show_default=True,
    type=click.Choice([".mcap", ".log", ".asc", ".blf", ".trc"]),
    help="Logger output formats (repeatable).",
)
@click.option(
    "--rt-priority",
    type=click.IntRange(0, 99),
    default=None,
    help="SCHED_FIFO priority of the drive and controller processes (0: normal "
    "scheduling; default: theirs, 50 with --realtime).",
)
@_pace_lag_option()
@_model_option
@clean_errors
def run(
    scheme,
    road,
    duration_s,
    out_dir,
    timing,
    rate_hz,
    interface,
    channel,
    bitrate,
    plant,
    engine,
    law,
    set_items,
    seed,
    formats,
    rt_priority,
    pace_lag_syncs,
    model_items,
):
    """Drive, controller and logger on one bus; logs go straight into `pals report`."""
    set_items = _node_items(model_items, set_items, rate_hz, duration_s)
    from can_bridge.run import RunConfig, run_bridge
    from pals_cli.bridge_parts import law_for_run, plant_for_run

    _overrides(set_items)  # validate before starting anything
    _check_log_room(duration_s, rate_hz, len(formats), out_dir)
    cfg = RunConfig(
        scheme=scheme,
        road=road,
        duration_s=duration_s,
        out_dir=out_dir,
        timing=timing,
        rate_hz=rate_hz,
        interface=interface,
        channel=channel,
        bitrate=bitrate,
        plant=plant,
        engine=engine,
        law=law,
        set_items=tuple(set_items),
        seed=seed,
        formats=tuple(formats),
        rt_priority=rt_priority,
        pace_lag_syncs=pace_lag_syncs,
    )
    with _RunProgress(duration_s, enabled=sys.stderr.isatty()) as progress:
        summary = run_bridge(
            cfg, progress=progress, plant_factory=plant_for_run, law_factory=law_for_run
        )
    ctl = summary.get("controller") or {}
    # the logs as written (the --format ones, then startup.log); pals report reads any of them
    written = [Path(f) for f in dict.fromkeys(summary.get("files", [])) if Path(f).is_file()]
    bus = [p for p in written if p.stem == "bus"]
    report = next((p for p in bus if p.suffix == ".mcap"), bus[0] if bus else None)
    logs = (
        f"logs in {out_dir}: {', '.join(p.name for p in written)}"
        if written
        else f"no logs in {out_dir}"
    )
    click.echo(
        f"bridge run: {ctl.get('counts', {}).get('enabled_cycles', 0)} controlled cycles, "
        f"controller: {ctl.get('reason', 'no report')}; {logs}"
        + (f" (pals report {report})" if report else "")
    )
    for problem in summary.get("problems") or ():
        click.echo(f"error: {problem}", err=True)
    if summary["exit_code"]:
        raise SystemExit(summary["exit_code"])
