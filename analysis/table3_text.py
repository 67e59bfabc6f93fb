"""The text form of the Table III comparison (``pals table3`` without ``--json``).

``text_table`` renders results (see ``analysis.table3``; here also ``window_s`` and ``wall_s``
per case) beside the paper's figures, with the goal counts, the figures beyond the table and the
windows; ``figure_lines`` one line per stated figure; ``calibration_lines`` the effects of a
calibrated model file. Pure formatting: strings in, strings out.
"""

from __future__ import annotations

from analysis.metrics import METRICS
from analysis.paper import figure_set
from analysis.table3 import (
    AGREEMENT_TOLERANCE,
    EXTRA_METRICS,
    PAPER,
    PMSM_POWER,
    PROTOCOL,
    RELATIVE_METRICS,
    ROADS,
    SCHEME_LABELS,
    SCHEMES,
    calibration_summary,
    finite_or_none,
    paper_agreement,
)


def _pct(value, base):
    value, base = finite_or_none(value), finite_or_none(base)
    if value is None or base is None or base == 0:
        return ""
    return f" ({100.0 * (base - value) / abs(base):.1f} %)"


def _fmt(x, digits=2):
    x = finite_or_none(x)
    return "-" if x is None else f"{x:.{digits}f}"


def text_table(
    results: list[dict], quick: bool, model_file: str | None = None, model_doc: dict | None = None
) -> str:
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
                value = finite_or_none(r["metrics"].get(metric))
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
