"""``pals table3``: the paper's Table III in simulation, beside the measured one.

Runs the 9 road x scheme cases (harmonic, bump, sweep x passive, torque, position) with
``drake_systems.simulate.run_simulation``, writes each to MCAP and takes its metrics with the
report library (``analysis.report.build_report``: the same definitions as ``pals report``).

Windows (the paper's RMS values are over 1 s of the harmonic and bump records and 50 s of the
sweep): harmonic 1 s of steady state, [3, 4] s of a 4 s run (the road ramps in over 0.5 s);
bump [0, 1] s, the second that contains the bump (it starts at 0.2 s and lasts 0.5 s); sweep
the whole 50 s. ``--quick`` shortens every case (harmonic [1, 2] s, bump [0, 1] s, a 5 s sweep)
for tests and smoke runs: its numbers are not the paper's cases, and the output says so.

JSON (``--json``): ``{"rows": [{"road", "scheme", "metric", "simulated", "paper", "set"}],
"protocol", "pmsm_power", "goal", "calibration"?}``; ``metric`` a report metric key, NaN/missing
-> null, ``paper`` null where Table III has "-", ``set`` "calibration" | "validation" (the
protocol of ``analysis.paper.SPLITS``); ``goal`` the counts per set and the orderings;
``calibration`` the effects a calibrated model file records. The power figures are the paper's
reading of "PMSM power", T_em*omega_HSS (``analysis.metrics.airgap_power_metrics``).
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import click

from analysis.paper import ROADS, SCHEMES, figure_set
from analysis.paper import TABLE3 as PAPER
from pals_cli.errors import clean_errors

SCHEME_LABELS = {"passive": "passive", "torque": "active-t", "position": "active-p"}

#: Metrics whose reduction over passive Table III states (not the power figures: passive draws
#: ~0 W).
RELATIVE_METRICS = ("sprung_acceleration_rms_m_s2", "suspension_deflection_rms_mm")

#: Metrics beyond Table III printed for the paper's qualitative claims (speed overshoots,
#: i_q saturation near 2.5 Hz).
EXTRA_METRICS = ("hss_speed_overshoot_percent", "iq_peak_A", "time_at_current_limit_s")


@dataclass(frozen=True)
class Case:
    road: str
    scheme: str
    duration_s: float
    window_s: tuple[float, float]
    sweep_duration_s: float = 50.0


def parse_cases(text: str | None) -> set[tuple[str, str]] | None:
    """``"harmonic:passive,bump:torque"`` -> {(road, scheme)}; None = all 9 (ConfigError if bad)."""
    from analysis.errors import ConfigError

    if not text:
        return None
    out = set()
    for item in text.split(","):
        road, _, scheme = item.strip().partition(":")
        if road not in ROADS or scheme not in SCHEMES:
            raise ConfigError(
                f"--cases: {item.strip()!r} is not ROAD:SCHEME with ROAD in {'|'.join(ROADS)} "
                f"and SCHEME in {'|'.join(SCHEMES)}"
            )
        out.add((road, scheme))
    return out


def cases(quick: bool = False, only: set[tuple[str, str]] | None = None) -> list[Case]:
    if quick:
        plan = {
            "harmonic": (2.0, (1.0, 2.0)),
            "bump": (1.0, (0.0, 1.0)),
            "sweep": (5.0, (0.0, 5.0)),
        }
    else:
        plan = {
            "harmonic": (4.0, (3.0, 4.0)),
            "bump": (1.5, (0.0, 1.0)),
            "sweep": (50.0, (0.0, 50.0)),
        }
    return [
        Case(road, scheme, plan[road][0], plan[road][1], sweep_duration_s=plan["sweep"][0])
        for road in ROADS
        for scheme in SCHEMES
        if only is None or (road, scheme) in only
    ]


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
    metrics.update(airgap_power(result, window))
    out = {
        "case": case,
        "path": str(path),
        "metrics": metrics,
        "electrical_power": electrical,
        "window_s": window,
        "wall_s": time.perf_counter() - t0,
    }
    if case.road == "sweep":
        out["sweep_local_overshoot_percent"] = local_overshoot_percent(
            result, case.sweep_duration_s
        )
    if case.road == "sweep":  # i_q saturation near 2.5 Hz: the last fifth of the sweep
        tail = (0.8 * case.sweep_duration_s, case.sweep_duration_s)
        r2 = build_report([loaded], window=tail)
        out["sweep_tail"] = (
            {"window_s": tail, "metrics": dict(r2.logs[0].metrics)} if not r2.problems else None
        )
    return out


def airgap_power(result, window_s: tuple[float, float]) -> dict[str, float]:
    """The power figures of one run as the paper reads "PMSM power": T_em*omega_HSS [W] over
    the window (inclusive, as ``pals report``)."""
    from analysis.metrics import airgap_power_metrics

    t, torque = result.signal("electromagnetic_torque_Nm")
    _, speed = result.signal("hss_speed_rad_s")
    m = (t >= window_s[0]) & (t <= window_s[1])
    return airgap_power_metrics(torque[m], speed[m])


def local_overshoot_percent(result, sweep_duration_s: float, n_windows: int = 8) -> float:
    """Mean over ``n_windows`` equal windows of the last 80 % of the sweep of the omega_HSS
    overshoot (``analysis.metrics.speed_metrics``: peak over P95 of |omega_HSS|, in %).

    Over the whole sweep record that metric compares the final, largest amplitude with the
    record's P95, i.e. it measures the amplitude growth of the sweep, not the overshoots of the
    speed variation; per window (5 s of a 50 s sweep) the amplitude is nearly constant. The first
    20 % (below 0.5 Hz, speeds of a few rad/s) is left out: there the ratio is noise."""
    import numpy as np

    from analysis.metrics import speed_metrics

    t, w = result.signal("hss_speed_rad_s")
    edges = np.linspace(0.2 * sweep_duration_s, sweep_duration_s, n_windows + 1)
    values = [
        speed_metrics(w[(t >= a) & (t < b)])["hss_speed_overshoot_percent"]
        for a, b in zip(edges, edges[1:])
    ]
    values = [v for v in values if math.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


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


def _num(x):
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


#: The protocol, stated before any fit (text and JSON).
PROTOCOL = (
    "calibration set: the passive column (6 figures) and the torque scheme on the 2 Hz "
    "harmonic road (acceleration, deflection, motoring/generating/total mean power: 5); "
    "validation set: the other 17, never fitted nor used to choose an effect; check split: "
    "calibrate on the harmonic road (all schemes, 12), validate on bump and sweep (16)"
)
PMSM_POWER = (
    "mechanical, T_em*omega_HSS with T_em = K_e i_q (what the rig's current transducers "
    "and encoder give; the paper names no voltage measurement)"
)


def json_rows(results: list[dict], model_doc: dict | None = None, split: str = "primary") -> dict:
    by = {(r["case"].road, r["case"].scheme): r for r in results}
    rows = []
    for road in ROADS:
        for metric, paper in PAPER[road].items():
            for scheme in SCHEMES:
                r = by.get((road, scheme))
                rows.append(
                    {
                        "road": road,
                        "scheme": scheme,
                        "metric": metric,
                        "simulated": _num(r["metrics"].get(metric)) if r else None,
                        "paper": paper[scheme],
                        "set": figure_set(road, scheme, split),
                    }
                )
    agree = paper_agreement(results, split=split)
    goal = {
        "sets": agree["sets"],
        "within": agree["within"],
        "figures": agree["figures"],
        "orderings_kept": agree["orderings_kept"],
        "orderings": agree["orderings"],
        "broken": [list(b) for b in agree["broken"]],
    }
    doc = {"rows": rows, "protocol": PROTOCOL, "pmsm_power": PMSM_POWER, "goal": goal}
    if model_doc is not None:
        doc["calibration"] = calibration_summary(model_doc)
    return doc


def calibration_summary(model_doc: dict) -> dict:
    """What a calibrated model file records: its effects (stage 1 on the passive column, stage
    2 on the calibration set) with their values, and the check split's refit."""
    rep = model_doc.get("report") or {}
    if "stage2" not in rep:  # a stage-1 file (``--calibrated passive``, older caches)
        return {"effects": [{"stage": 1, **f} for f in rep.get("findings", [])]}
    final = model_doc.get("parameters", {})

    def valued(stage, finding):  # the model's values: stage 2 refits stage 1's effects
        values = {k: final.get(k, v) for k, v in finding.get("parameters", {}).items()}
        return {"stage": stage, "effect": finding["effect"], "parameters": values}

    effects = [valued(1, f) for f in rep["stage1"].get("findings", [])]
    effects += [valued(2, f) for f in rep["stage2"].get("findings", [])]
    # flat in every round it was tried: not identifiable on the calibration set
    rounds: dict[str, list[bool]] = {}
    for c in rep["stage2"].get("candidates", []):
        rounds.setdefault(c["effect"], []).append(bool(c.get("flat")))
    flat = [name for name, f in rounds.items() if all(f)]
    return {
        "effects": effects,
        "flat": sorted(set(flat)),
        "power": rep.get("power"),
        "parameters": model_doc.get("parameters", {}),
        "split2": {
            k: rep["split2"].get(k)
            for k in ("model", "findings", "cost_before", "cost_after")
            if k in rep["split2"]
        },
        "cost": {
            "stage2_before": rep["stage2"].get("cost_before"),
            "stage2_after": rep["stage2"].get("cost_after"),
        },
    }


#: The goal for every Table III figure: within this fraction of the paper's value.
AGREEMENT_TOLERANCE = 0.15


def paper_orderings() -> list[tuple[str, str, str, str]]:
    """The orderings Table III shows, as ``(road, metric, lower_scheme, higher_scheme)``.

    Two kinds: torque vs position for every figure both active columns state (11, e.g. the
    position scheme's harmonic deflection 3.6 < the torque scheme's 4.0), and each active
    scheme below passive for the RMS figures (12: the "reduction over the passive case")."""
    out = []
    for road in ROADS:
        for metric, paper in PAPER[road].items():
            t, p = paper["torque"], paper["position"]
            if t is not None and p is not None and t != p:
                out.append(
                    (road, metric, "torque", "position")
                    if t < p
                    else (road, metric, "position", "torque")
                )
            if metric in RELATIVE_METRICS:
                out += [
                    (road, metric, s, "passive")
                    for s in ("torque", "position")
                    if paper[s] < paper["passive"]
                ]
    return out


def paper_agreement(
    results: list[dict], tolerance: float = AGREEMENT_TOLERANCE, split: str = "primary"
) -> dict:
    """How far the simulated Table III is from the goal (every figure within
    ``tolerance`` of the paper's, the paper's orderings kept), over the cases in ``results``.

    Returns ``{"within": n, "figures": m, "outside": [(road, scheme, metric, simulated, paper)],
    "orderings_kept": k, "orderings": j, "broken": [(road, metric, lower, higher)],
    "sets": {"calibration"|"validation": {"within", "figures"}}, "split"}`` (the sets of
    ``split``, ``analysis.paper.SPLITS``); a figure
    or an ordering whose cases were not run (or gave NaN) is not counted."""
    by = {(r["case"].road, r["case"].scheme): r["metrics"] for r in results}

    def sim(road, scheme, metric):
        m = by.get((road, scheme))
        return _num(m.get(metric)) if m is not None else None

    within, outside = 0, []
    sets = {name: {"within": 0, "figures": 0} for name in ("calibration", "validation")}
    for road in ROADS:
        for metric, paper in PAPER[road].items():
            for scheme in SCHEMES:
                ref, value = paper[scheme], sim(road, scheme, metric)
                if ref is None or value is None:
                    continue
                tally = sets[figure_set(road, scheme, split)]
                tally["figures"] += 1
                if abs(value - ref) <= tolerance * abs(ref):
                    within += 1
                    tally["within"] += 1
                else:
                    outside.append((road, scheme, metric, value, ref))
    kept, broken = 0, []
    for road, metric, lower, higher in paper_orderings():
        a, b = sim(road, lower, metric), sim(road, higher, metric)
        if a is None or b is None:
            continue
        if a < b:
            kept += 1
        else:
            broken.append((road, metric, lower, higher))
    return {
        "within": within,
        "figures": within + len(outside),
        "outside": outside,
        "orderings_kept": kept,
        "orderings": kept + len(broken),
        "broken": broken,
        "sets": sets,
        "split": split,
    }


def _pct(value, base):
    value, base = _num(value), _num(base)
    if value is None or base is None or base == 0:
        return ""
    return f" ({100.0 * (base - value) / abs(base):.1f} %)"


def _fmt(x, digits=2):
    x = _num(x)
    return "-" if x is None else f"{x:.{digits}f}"


def text_table(
    results: list[dict], quick: bool, model_file: str | None = None, model_doc: dict | None = None
) -> str:
    from analysis.metrics import METRICS

    by = {(r["case"].road, r["case"].scheme): r for r in results}
    lines = [
        "Table III, simulated (sim) beside the paper's measurements (paper); "
        "(x %) = reduction over passive.",
        (
            f"Model: calibrated parameter file {model_file}."
            if model_file
            else "Model: uncalibrated declared model (no rail/plate friction): "
            "expect passive far above the rig's."
        ),
        f"Protocol: {PROTOCOL}.",
        f"PMSM power: {PMSM_POWER}.",
    ]
    if model_doc is not None:
        lines += calibration_lines(calibration_summary(model_doc))
    if quick:
        lines.append("QUICK RUN: shortened cases (5 s sweep); these are not the paper's cases.")
    head = f"{'road':<9} {'metric':<30} " + " ".join(
        f"{SCHEME_LABELS[s] + ' sim/paper':>26}" for s in SCHEMES
    )
    lines += [head, "-" * len(head)]
    for road in ROADS:
        for metric, paper in PAPER[road].items():
            unit = METRICS.get(metric, ("", ""))[0]
            cells = []
            for scheme in SCHEMES:
                r = by.get((road, scheme))
                sim = r["metrics"].get(metric) if r else None
                base_sim = (
                    by[(road, "passive")]["metrics"].get(metric)
                    if (road, "passive") in by
                    else None
                )
                psv = paper["passive"]
                relative = scheme != "passive" and metric in RELATIVE_METRICS
                s = _fmt(sim) + (_pct(sim, base_sim) if relative else "")
                p = _fmt(paper[scheme]) + (_pct(paper[scheme], psv) if relative else "")
                cells.append(f"{s + ' / ' + p:>26}")
            lines.append(f"{road:<9} {metric + ' [' + unit + ']':<30} " + " ".join(cells))
    agree = paper_agreement(results)
    if agree["figures"]:
        lines.append(
            f"Goal: {agree['within']} of {agree['figures']} figures within "
            f"+-{100 * AGREEMENT_TOLERANCE:g} % of the paper's; {agree['orderings_kept']} of "
            f"{agree['orderings']} of the paper's orderings kept"
            + (
                " (broken: "
                + "; ".join(
                    f"{road} {metric} {lo} < {hi}" for road, metric, lo, hi in agree["broken"]
                )
                + ")"
                if agree["broken"]
                else ""
            )
            + "."
        )
        sets = agree["sets"]
        lines.append(
            "Per set: "
            + "; ".join(
                f"{name} {sets[name]['within']} of {sets[name]['figures']} within +-"
                f"{100 * AGREEMENT_TOLERANCE:g} %"
                for name in ("calibration", "validation")
            )
            + "."
        )
    lines.append("")
    lines += figure_lines(by)
    lines.append("")
    lines.append("Beyond the table (simulated): " + ", ".join(EXTRA_METRICS))
    for road in ROADS:
        for metric in EXTRA_METRICS:
            if not any((road, s) in by for s in SCHEMES):
                continue
            cells = [
                f"{_fmt(by[(road, s)]['metrics'].get(metric)) if (road, s) in by else '-':>12}"
                for s in SCHEMES
            ]
            lines.append(f"{road:<9} {metric:<30} " + " ".join(cells))
    local = {
        s: by[("sweep", s)].get("sweep_local_overshoot_percent")
        for s in SCHEMES
        if ("sweep", s) in by
    }
    if local:
        cells = [f"{_fmt(local.get(s)):>12}" for s in SCHEMES]
        lines.append(
            f"{'sweep':<9} {'hss_speed_overshoot, windows':<30} "
            + " ".join(cells)
            + "   (mean of 8 windows over the last 80 %; the whole-record figure measures the"
            " sweep's amplitude growth)"
        )
    for scheme in SCHEMES:
        r = by.get(("sweep", scheme))
        tail = r.get("sweep_tail") if r else None
        if tail:
            m = tail["metrics"]
            lines.append(
                f"sweep {SCHEME_LABELS[scheme]}: "
                f"last {tail['window_s'][1] - tail['window_s'][0]:g} s "
                f"(2.0-2.5 Hz): peak i_q {_fmt(m.get('iq_peak_A'))} A, "
                f"{_fmt(m.get('time_at_current_limit_s'), 3)} s at the current limit"
            )
    lines.append("")
    lines.append(
        "Windows: "
        + "; ".join(
            f"{r['case'].road} {r['window_s'][0]:g}-{r['window_s'][1]:g} s"
            for r in {r["case"].road: r for r in results}.values()
        )
        + " (harmonic: 1 s of steady state; bump: the 1 s containing it; sweep: the whole record)."
    )
    lines.append(
        "Wall time: "
        + ", ".join(f"{r['case'].road}/{r['case'].scheme} {r['wall_s']:.1f} s" for r in results)
        + f"; total {sum(r['wall_s'] for r in results):.1f} s"
    )
    return "\n".join(lines)


def figure_lines(by: dict, split: str = "primary") -> list[str]:
    """Every stated figure on one line: sim, paper, deviation, its set."""
    lines = [f"{'road':<9} {'scheme':<9} {'figure':<30} {'sim':>8} {'paper':>8} {'dev':>8}  set"]
    for road in ROADS:
        for metric, paper in PAPER[road].items():
            for scheme in SCHEMES:
                ref, r = paper[scheme], by.get((road, scheme))
                if ref is None or r is None:
                    continue
                value = _num(r["metrics"].get(metric))
                dev = "-" if value is None else f"{100 * (value - ref) / abs(ref):+.0f} %"
                mark = (
                    ""
                    if value is not None and abs(value - ref) <= AGREEMENT_TOLERANCE * abs(ref)
                    else " *"
                )
                lines.append(
                    f"{road:<9} {SCHEME_LABELS[scheme]:<9} {metric:<30} {_fmt(value):>8} "
                    f"{_fmt(ref):>8} {dev:>8}  {figure_set(road, scheme, split)}{mark}"
                )
    lines.append(f"(* = outside +-{100 * AGREEMENT_TOLERANCE:g} %)")
    return lines


def calibration_lines(summary: dict) -> list[str]:
    """The effects a calibrated model file records, one line each."""
    lines = []
    for e in summary.get("effects", []):
        values = ", ".join(f"{k} = {v:.4g}" for k, v in e.get("parameters", {}).items())
        lines.append(f"Found (stage {e['stage']}): {e['effect']} ({values})")
    if not summary.get("effects"):
        lines.append("Found: nothing")
    if summary.get("flat"):
        lines.append(
            "Not identifiable on the calibration set (flat over their range): "
            + ", ".join(summary["flat"])
        )
    return lines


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
