"""``pals simulate``: run the rig Diagram on one road case and write one MCAP file.

Everything the user typed is checked before the simulation starts (road, scheme, --set names
and values inside their ranges, the parameter file, the output path, the duration against the
memory and disk its logs need), so a typo costs no simulation time and ends with one ``error:``
line and exit code 2.

The module imports no pydrake (``pals --help`` lists commands without Drake; a warm fast engine
runs without it); the scheme names are ``analysis.sweep_cases.SCHEMES``, held equal to the
Diagram's registry by a test.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from analysis.errors import ConfigError
from analysis.sweep_cases import SCHEMES
from pals_cli.errors import clean_errors
from pals_cli.model import model_path, parse_set
from pals_cli.options import encoding_option

DEFAULT_OUT_DIR = Path("out")


def default_out_path(scheme: str, road_kind: str) -> Path:
    return DEFAULT_OUT_DIR / f"simulate-{scheme}-{road_kind}.mcap"


def make_config(
    scheme: str,
    road: str,
    duration_s: float | None,
    set_items,
    seed: int,
    model_file: str | None,
    out: str | None,
    engine: str | None = None,
):
    """Validate every option and return ``(SimulationConfig, output path)`` (ConfigError if bad)."""
    from analysis.roads import parse_road
    from drake_systems.simulate import SimulationConfig, check_output_path, check_run_size

    spec = parse_road(road, seed=seed)
    if duration_s is None:
        # The sweep needs its whole 50 s; the other cases settle well within 5 s.
        duration_s = spec.sweep_duration_s if spec.kind == "sweep" else 5.0
    overrides = parse_set(set_items)
    if model_file is not None:
        # a named model -> its file; missing: ConfigError
        model_file = model_path(model_file)
    engine = engine or "auto"
    if engine == "auto":
        engine = _auto_engine(model_file, overrides)
    if scheme not in SCHEMES:
        raise ConfigError(f"unknown scheme {scheme!r} (choose {', '.join(SCHEMES)})")
    config = SimulationConfig(
        scheme=scheme,
        road=spec,
        duration_s=float(duration_s),
        overrides=tuple(sorted(overrides.items())),
        model_file=model_file,
        engine="fast" if engine == "fast" else "drake",
        plant_engine=engine if engine in ("symbolic", "numba") else None,
    )
    config.parameters()  # the parameter file and overrides, validated now
    out_path = Path(out) if out is not None else default_out_path(scheme, spec.kind)
    if out is None:
        DEFAULT_OUT_DIR.mkdir(exist_ok=True)
    check_output_path(out_path)
    check_run_size(config, out_path)
    from drake_systems.fast_engine import needs_pydrake

    if needs_pydrake(config.parameters(), config.engine):
        raise ConfigError(
            f"pals simulate --engine {engine} needs pydrake (pip install drake) for this model; "
            f"it is not importable here"
        )
    return config, out_path


def _auto_engine(model_file: str | None, overrides: dict) -> str:
    """``--engine auto``: the fast engine for every parameter set of a model structure that is
    compiled already, or of the declared model's structure (one compile per installation);
    Drake's Simulator, with a note, for a set that changes the structure (a parameter at zero
    leaves its terms out), whose compile (~8 s CPU) would cost a short run more than it saves.
    ``--engine fast`` compiles any structure."""
    from analysis.parameters import Parameters, load_parameter_file
    from drake_systems import fast_engine

    if model_file is None and not overrides:
        return "fast"
    values = dict(load_parameter_file(model_file)) if model_file else {}
    values.update(overrides)
    params = Parameters().with_overrides(values)
    if fast_engine.is_warm(params) or fast_engine.model_key(params) == fast_engine.model_key(
        Parameters()
    ):
        return "fast"
    click.echo(
        "note: engine drake (this parameter set changes the fast engine's model structure, "
        "a parameter at zero; --engine fast compiles it, ~8 s once)",
        err=True,
    )
    return "drake"


class _Progress:
    """A rich progress bar on stderr, shown only when stderr is a terminal."""

    def __init__(self, duration_s: float, enabled: bool):
        self._bar = None
        if enabled:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

            self._bar = Progress(
                TextColumn("simulating"),
                BarColumn(),
                TextColumn("{task.completed:.1f}/{task.total:.1f} s"),
                TimeRemainingColumn(),
                console=Console(stderr=True),
                transient=True,
            )
            self._task = self._bar.add_task("sim", total=duration_s)

    def __enter__(self):
        if self._bar is not None:
            self._bar.start()
        return self

    def __call__(self, t_s: float, duration_s: float) -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=min(t_s, duration_s))

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.stop()


def run(
    config,
    out_path: Path,
    show_progress: bool,
    encoding: str = "protobuf",
    precision: str = "float64",
    indexed: bool = True,
):
    """Simulate ``config``, write ``out_path`` (MCAP message ``encoding``, values of
    ``precision``, ``indexed`` or not); returns the SimulationResult."""
    from drake_systems.simulate import run_simulation

    with _Progress(config.duration_s, show_progress) as progress:
        try:
            result = run_simulation(config, progress=progress)
        except RuntimeError as exc:
            raise diverged(exc) from None
    write_result(result, out_path, encoding, precision, indexed)
    if config.engine == "fast":
        # once per model structure: the kernels built ahead of time for the next warm start
        # (a detached process; drake_systems.engine_aot), which then imports no numba
        from drake_systems.fast_engine import start_ahead_of_time_build

        start_ahead_of_time_build(config.parameters())
    return result


def write_result(
    result,
    out_path: Path,
    encoding: str = "protobuf",
    precision: str = "float64",
    indexed: bool = True,
) -> Path:
    """Write a ``SimulationResult`` as MCAP (message ``encoding``, signal values of
    ``precision``, ``indexed`` or not): one channel per topic and the run's metadata record,
    written atomically."""
    from analysis.schema import TOPICS_BY_NAME
    from can_bridge.logfiles.mcap_writer import McapLogWriter
    from drake_systems.simulate import METADATA_NAME

    with McapLogWriter(
        out_path, atomic=True, encoding=encoding, precision=precision, indexed=indexed
    ) as writer:
        writer.add_metadata(METADATA_NAME, result.metadata)
        for topic_name, (t, values) in result.topics.items():
            writer.add_topic(TOPICS_BY_NAME[topic_name])
            writer.write_block(topic_name, t, values)
    return Path(out_path)


#: Drake's integrator gives up with this when the state blows up (the parameters are in their
#: ranges, but together too stiff or unstable to integrate).
DRAKE_STEP_FAILURE = "Error control wants to select step smaller than minimum allowed"


def diverged(exc: RuntimeError) -> Exception:
    """Drake's integrator failure as one ConfigError line; any other RuntimeError unchanged."""
    if DRAKE_STEP_FAILURE not in str(exc):
        return exc
    return ConfigError(
        f"the simulation diverged ({str(exc).split('. ')[0]}): the parameters, each in its "
        f"range, make the model unstable or too stiff to integrate"
    )


def summary_line(config, result, out_path: Path) -> str:
    n = sum(t.size for t, _ in result.topics.values())
    return (
        f"wrote {out_path}: {config.duration_s:g} s of {config.scheme} on {config.road.label()}, "
        f"{len(result.topics)} channels, {n} messages; simulated in {result.wall_time_s:.2f} s "
        f"({result.real_time_factor:.1f}x real time, build {result.build_time_s:.2f} s)"
    )


def complete_road(ctx, param, incomplete: str) -> list[str]:
    """Shell completion of ``--road``: the road kinds and the ISO 8608 classes."""
    from analysis.roads import KINDS

    words = [k for k in KINDS if k != "iso8608"] + [f"iso8608:{c}" for c in "ABCDEFGH"]
    return [w for w in words if w.startswith(incomplete)]


@click.command()
@click.option(
    "--scheme",
    default="passive",
    show_default=True,
    type=click.Choice(SCHEMES),
    help="Control scheme (the names in drake_systems.diagram.SCHEMES).",
)
@click.option(
    "--road",
    default="harmonic",
    show_default=True,
    metavar="ROAD",
    shell_complete=complete_road,
    help="harmonic | bump | sweep | iso8608:CLASS (A..H), options as :name=value, "
    "e.g. iso8608:C:speed=20.",
)
@click.option(
    "--duration",
    "duration_s",
    type=float,
    default=None,
    metavar="S",
    help="Simulated time [s] (default 50 for the sweep, else 5).",
)
@click.option(
    "--set",
    "set_items",
    multiple=True,
    metavar="NAME=VALUE",
    help="Override a parameter (repeatable); names as in `pals model`.",
)
@click.option(
    "--out",
    default=None,
    metavar="FILE.mcap",
    help="Output MCAP file (default out/simulate-SCHEME-ROAD.mcap).",
)
@click.option(
    "--seed", type=int, default=0, show_default=True, help="Seed of random (ISO 8608) roads."
)
@click.option(
    "--model",
    "model_file",
    default=None,
    metavar="NAME|FILE",
    help="The model: a JSON parameter file (e.g. edited `pals model --json`) or `calibrated` "
    "(the shipped one); --set applies on top.",
)
@click.option(
    "--engine",
    type=click.Choice(["auto", "fast", "drake", "symbolic", "numba"]),
    default="auto",
    show_default=True,
    help="auto: fast for every parameter set (one compiled module per model structure), drake "
    "for a set that changes the structure (a parameter at zero; --engine fast compiles it, "
    "~8 s once); fast: the Diagram's equations compiled and its discrete laws stepped at "
    "their instants "
    "(drake_systems.fast_engine), every scheme; drake: Drake's Simulator on the Diagram (the "
    "reference); symbolic / numba: the Simulator with that plant (Drake's SymbolicVectorSystem, "
    "or its Expressions compiled with numba).",
)
@encoding_option
@click.option(
    "--precision",
    type=click.Choice(["float64", "float32"]),
    default="float64",
    show_default=True,
    help="Signal values in the MCAP file: float64 (lossless) or float32 (rounded: relative "
    "error <= 6e-8, below the resolution of the rig's CAN signals; the file ~30 % smaller). "
    "time_s stays float64. Foxglove and pals read both (docs/mcap.md).",
)
@click.option(
    "--index",
    type=click.Choice(["full", "none"]),
    default="full",
    show_default=True,
    help="MCAP indexes: full (message and chunk indexes: Foxglove seeks by them) or none "
    "(16 bytes per message less; Foxglove then loads the whole file into memory, files up "
    "to 1 GB; pals and the mcap library read it the same). docs/mcap.md.",
)
@clean_errors
def simulate(
    scheme,
    road,
    duration_s,
    set_items,
    out,
    seed,
    model_file,
    engine,
    encoding,
    precision,
    index,
) -> None:
    """Simulate the PALS quarter-car rig and write one MCAP file."""
    config, out_path = make_config(
        scheme, road, duration_s, set_items, seed, model_file, out, engine
    )
    result = run(
        config,
        out_path,
        show_progress=sys.stderr.isatty(),
        encoding=encoding,
        precision=precision,
        indexed=index == "full",
    )
    click.echo(summary_line(config, result, out_path))
