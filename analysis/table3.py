"""The Table III comparison: its cases, scoring against the paper, and the JSON document.

``cases`` plans the 9 road x scheme runs (paper windows, or ``quick`` shortened ones);
``paper_agreement`` counts the figures within ``AGREEMENT_TOLERANCE`` of the paper's and the
paper's orderings kept, per set of a split (``analysis.paper.SPLITS``); ``json_rows`` builds the
``pals table3 --json`` document. A result is a dict with at least ``case`` (a :class:`Case`) and
``metrics`` (report metric key -> value); nothing here runs a simulation. Definitions and
windows: docs/table3.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from analysis.errors import ConfigError
from analysis.paper import ROADS, SCHEMES, figure_set
from analysis.paper import TABLE3 as PAPER

SCHEME_LABELS = {"passive": "passive", "torque": "active-t", "position": "active-p"}

#: Metrics whose reduction over passive Table III states (not the power figures: passive draws
#: ~0 W).
RELATIVE_METRICS = ("sprung_acceleration_rms_m_s2", "suspension_deflection_rms_mm")

#: Metrics beyond Table III printed for the paper's qualitative claims (speed overshoots,
#: i_q saturation near 2.5 Hz).
EXTRA_METRICS = ("hss_speed_overshoot_percent", "iq_peak_A", "time_at_current_limit_s")


@dataclass(frozen=True)
class Case:
    """One road x scheme run: simulated for ``duration_s`` [s], metrics over ``window_s`` [s];
    ``sweep_duration_s`` [s] the sweep road's length (the plan's, also on other roads)."""

    road: str
    scheme: str
    duration_s: float
    window_s: tuple[float, float]
    sweep_duration_s: float = 50.0


def parse_cases(text: str | None) -> set[tuple[str, str]] | None:
    """``"harmonic:passive,bump:torque"`` -> {(road, scheme)}; None = all 9 (ConfigError if bad)."""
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
    """The cases in ROADS x SCHEMES order (``only``: just these); ``quick`` shortened ones."""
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


def finite_or_none(x):
    """``x`` as a float, None for None, NaN or infinity (JSON ``null``)."""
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
                        "simulated": finite_or_none(r["metrics"].get(metric)) if r else None,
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
        return finite_or_none(m.get(metric)) if m is not None else None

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
