"""``pals table3``: the paper's Table III in simulation, beside the measured one.

Runs the cases of ``analysis.table3.cases`` (9 road x scheme, or ``--quick`` shortened ones)
with ``drake_systems.simulate.run_simulation``, writes each to MCAP and takes its metrics with
the report library (``analysis.report.build_report``: the same definitions as ``pals report``),
the power figures as T_em*omega_HSS (``analysis.metrics.airgap_power_in_window``). Scoring and
the JSON document: ``analysis.table3``; the text table: ``analysis.table3_text``.

JSON (``--json``): ``{"rows": [{"road", "scheme", "metric", "simulated", "paper", "set"}],
"protocol", "pmsm_power", "goal", "calibration"?}`` (``analysis.table3.json_rows``). Windows,
the protocol and the calibration: docs/table3.md.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import click

from analysis.paper import ROADS
from analysis.table3 import PROTOCOL, Case, cases, json_rows, parse_cases
from analysis.table3_text import text_table
from pals_cli.errors import clean_errors

#: Engines of ``pals table3`` ("fast": ``drake_systems.fast_engine``, one compile per model
#: structure, ~15 s CPU, then cached; "drake": Drake's Simulator, the reference).
ENGINES = ("fast", "drake")


def run_case(
    case: Case,
    overrides: dict[str, float],
    out_dir: Path,
    model_file: str | None = None,
    engine: str = "fast",
) -> dict:
    """Simulate one case, write its MCAP into ``out_dir``; its metrics over the case window."""
    import drake_systems.controllers  # noqa: F401 - registers "torque" and "position"
    from analysis.errors import PalsError
    from analysis.metrics import airgap_power_in_window, sweep_local_overshoot_percent
    from analysis.report import build_report
    from analysis.roads import RoadSpec
    from can_bridge.logfiles.load import load_or_failure
    from drake_systems.simulate import SimulationConfig, run_simulation
    from pals_cli.simulate import write_result

    road = RoadSpec(kind=case.road)
    if case.road == "sweep":
        road = replace(road, sweep_duration_s=case.sweep_duration_s)
    config = SimulationConfig(
        scheme=case.scheme,
        road=road,
        duration_s=case.duration_s,
        overrides=tuple(sorted(overrides.items())),
        model_file=model_file,
        engine=engine,
    )
    t0 = time.perf_counter()
    result = run_simulation(config)
    path = out_dir / f"table3-{case.road}-{case.scheme}.mcap"
    write_result(result, path)
    loaded = load_or_failure(path)  # read once: the case window and the sweep's tail
    report = build_report([loaded], window=case.window_s)
    if report.problems:
        raise PalsError("; ".join(report.problems))
    metrics = dict(report.logs[0].metrics)
    window = tuple(report.logs[0].window_s)
    electrical = {k: v for k, v in metrics.items() if k.startswith("power_")}
    t, torque = result.signal("electromagnetic_torque_Nm")
    t_speed, speed = result.signal("hss_speed_rad_s")
    metrics.update(airgap_power_in_window(t, torque, speed, window))
    out = {
        "case": case,
        "path": str(path),
        "metrics": metrics,
        "electrical_power": electrical,
        "window_s": window,
        "wall_s": time.perf_counter() - t0,
    }
    if case.road == "sweep":
        out["sweep_local_overshoot_percent"] = sweep_local_overshoot_percent(
            t_speed, speed, case.sweep_duration_s
        )
    if case.road == "sweep":  # i_q saturation near 2.5 Hz: the last fifth of the sweep
        tail = (0.8 * case.sweep_duration_s, case.sweep_duration_s)
        r2 = build_report([loaded], window=tail)
        out["sweep_tail"] = (
            {"window_s": tail, "metrics": dict(r2.logs[0].metrics)} if not r2.problems else None
        )
    return out


def run_table3(
    overrides: dict[str, float] | None = None,
    quick: bool = False,
    out_dir: Path | None = None,
    progress=None,
    only: set[tuple[str, str]] | None = None,
    model_file: str | None = None,
    engine: str = "fast",
) -> list[dict]:
    """Every case's result dict (see :func:`run_case`), in ROADS x SCHEMES order.

    ``model_file``: a JSON parameter file (``pals residual --save-model``, ``pals model --json``)
    applied under ``overrides``: the calibrated model. The H-inf controllers are synthesized for
    the plant parameters the simulation uses (cached per parameter set)."""
    overrides = dict(overrides or {})
    results = []
    with tempfile.TemporaryDirectory(prefix="pals-table3-") as tmp:
        target = Path(out_dir) if out_dir is not None else Path(tmp)
        target.mkdir(parents=True, exist_ok=True)
        for case in cases(quick, only):
            results.append(run_case(case, overrides, target, model_file, engine))
            if progress is not None:
                progress(results[-1])
    return results


def write_figures(results: list[dict], directory: Path) -> list[str]:
    """Per road, the report library's figures with passive / active-t / active-p overlaid."""
    from analysis.figures import write_figures as report_figures
    from analysis.parameters import Parameters
    from pals_cli.report import report_logs

    p = Parameters()
    k = p.torque_constant_Nm_per_A
    written = []
    for road in ROADS:
        rs = [r for r in results if r["case"].road == road]
        if not rs:
            continue
        rep = report_logs([r["path"] for r in rs], window=rs[0]["window_s"])
        written += report_figures(
            rep.logs,
            str(directory / road),
            rated_torque_Nm=k * p.current_limit_continuous_A,
            peak_torque_Nm=k * p.current_limit_peak_A,
        )
    return written


def _calibrate_on_passive_column(overrides: dict, quiet: bool) -> str:
    """``--calibrated passive``: stage 1 alone (``drake_systems.table3_fit.cached_table3_model``)
    from the declared model (+ ``--set``); prints what it found and the passive figures
    before/after to stderr."""
    from analysis.parameters import Parameters
    from drake_systems.table3_fit import cached_table3_model

    path, rep = cached_table3_model(Parameters().with_overrides(overrides))
    if not quiet:
        found = (
            ", ".join(
                f"{f['effect']} ("
                + ", ".join(f"{k} = {v:.4g}" for k, v in f["parameters"].items())
                + ")"
                for f in rep["findings"]
            )
            or "nothing"
        )
        click.echo(
            "calibration on the passive column of Table III (replay, i_q = 0): "
            f"{found}; model {path}",
            err=True,
        )
        for road, figs in rep["paper"].items():
            for metric, paper in figs.items():
                click.echo(
                    f"  {road:<9s} {metric:<30s} before {rep['before'][road][metric]:6.2f}  "
                    f"after {rep['after'][road][metric]:6.2f}  paper {paper:6.2f}",
                    err=True,
                )
    return str(path)


@click.command()
@click.option("--json", "as_json", is_flag=True, help='Print {"rows": [...]} as JSON.')
@click.option(
    "--figures",
    "figures_dir",
    default=None,
    metavar="DIR",
    help="Write the 9 MCAP files and per-road figures (time series, operating points) into DIR.",
)
@click.option(
    "--set",
    "set_items",
    multiple=True,
    metavar="NAME=VALUE",
    help="Override a parameter (repeatable), e.g. --set epsilon=0.67.",
)
@click.option(
    "--quick", is_flag=True, help="Shortened cases (tests, smoke runs); not the paper's windows."
)
@click.option(
    "--cases",
    "case_list",
    default=None,
    metavar="ROAD:SCHEME,...",
    help="Run only these cases (e.g. harmonic:passive,harmonic:torque); default all 9.",
)
@click.option(
    "--calibrated",
    "model_file",
    default=None,
    metavar="FILE.json",
    is_flag=False,
    flag_value="auto",
    help="Simulate a calibrated model: a parameter file from `pals residual --save-model` "
    "(or `pals model --json`); --set applies on top. `--calibrated` without a file: "
    "the shipped Table III calibration (`--model calibrated`); `--calibrated passive`: "
    "fit the passive column only, first (cached).",
)
@click.option(
    "--model",
    "model_name",
    default=None,
    metavar="NAME|FILE.json",
    help="A parameter file, or a named model: `calibrated` (shipped with pals).",
)
@click.option(
    "--engine",
    type=click.Choice(ENGINES),
    default="fast",
    show_default=True,
    help="fast: compiled (once per model structure, ~15 s); drake: Drake's Simulator.",
)
@clean_errors
def table3(
    as_json: bool,
    figures_dir: str | None,
    set_items,
    quick: bool,
    case_list: str | None,
    model_file: str | None,
    model_name: str | None = None,
    engine: str = "fast",
) -> None:
    """Simulate the 9 road x scheme cases and print Table III beside the paper's."""
    from analysis.errors import ConfigError
    from pals_cli.model import model_path, parse_set

    overrides = parse_set(set_items)
    only = parse_cases(case_list)
    if model_file is not None and model_name is not None:
        raise ConfigError("--calibrated and --model name the model twice: give one")
    from analysis.parameters import Parameters

    # the protocol is stated after the options are checked, before any fit or simulation
    protocol_line = None if as_json else f"protocol: {PROTOCOL}"
    if model_file == "passive" and not Path("passive").is_file():
        Parameters().with_overrides(overrides, source="--set")
        if protocol_line:
            click.echo(protocol_line, err=True)
            protocol_line = None
        model_file = _calibrate_on_passive_column(overrides, quiet=as_json)
    elif model_file == "auto" and not Path("auto").is_file():
        model_file = model_path("calibrated", "--calibrated")
    elif model_file is not None:
        model_file = model_path(model_file, "--calibrated")
    elif model_name is not None:
        model_file = model_path(model_name)
    model_doc = None
    if model_file is not None:
        from analysis.parameters import load_parameter_file

        # the file, and --set on top of it, validated before any simulation
        Parameters().with_overrides(
            {**load_parameter_file(model_file), **overrides}, source="--calibrated/--set"
        )
        model_doc = _model_document(model_file)
    if protocol_line:
        click.echo(protocol_line, err=True)
    out_dir = Path(figures_dir) if figures_dir else None

    def progress(r):
        c = r["case"]
        click.echo(
            f"  {c.road}/{c.scheme}: {c.duration_s:g} s simulated in {r['wall_s']:.1f} s", err=True
        )

    results = run_table3(
        overrides,
        quick=quick,
        out_dir=out_dir,
        progress=None if as_json else progress,
        only=only,
        model_file=model_file,
        engine=engine,
    )
    if out_dir is not None:
        for path in write_figures(results, out_dir):
            click.echo(f"wrote {path}", err=True)
    if as_json:
        click.echo(json.dumps(json_rows(results, model_doc), indent=1))
    else:
        click.echo(text_table(results, quick, model_file, model_doc))


def _model_document(path: str) -> dict | None:
    """The whole JSON document of a model file when it records a calibration report."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and isinstance(doc.get("report"), dict) else None
