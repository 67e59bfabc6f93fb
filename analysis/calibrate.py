"""``pals table3 --calibrated``: fit the model to the passive column of the paper's Table III.

Job: which plant effect (or declared value) closes the gap between the simulated and measured
passive Table III figures (sprung acceleration and deflection RMS of the harmonic, bump and sweep
roads), by replay of each road with the drive in torque mode at zero target
(:func:`passive_table3_figures`). Contract: :func:`calibrate_to_table3` returns the calibrated
``Parameters`` and a report; :func:`write_table3_model` writes it as a ``pals simulate --model``
file; :func:`cached_table3_model` computes it once per starting model. The per-log search of
``pals residual`` is ``drake_systems.identify``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from analysis import residual as rd
from drake_systems.effects import EffectParameter
from drake_systems.parameters import Parameters
from drake_systems.replay import Replayer, ReplayInputs

log = logging.getLogger(__name__)

#: a candidate is added when it cuts the cost (sum of squared log errors) by at least this
TABLE3_MIN_SCORE = 0.10


# --------------------------------------------------------------------------------------------
# Aggregate targets: the passive column of the paper's Table III (``pals table3 --calibrated``)
#: Measured passive figures of Table III: road -> (sprung acceleration RMS [m/s^2], deflection RMS [mm]).
TABLE3_PASSIVE = {"harmonic": (2.70, 8.6), "bump": (1.65, 4.2), "sweep": (1.81, 6.0)}
#: Simulated windows as ``pals table3`` takes them: road -> (run duration, window) [s].
TABLE3_WINDOWS = {"harmonic": (4.0, (3.0, 4.0)), "bump": (1.5, (0.0, 1.0)), "sweep": (50.0, (0.0, 50.0))}
#: Plant candidates for the aggregate fit. Section II.A names rail and plate friction; the
#: declared figures most likely off; and the actuator chain's losses (eq. 2: HSS Coulomb T_rf
#: and viscous c_r), which the paper's passive case contains because the rocker stays keyed to
#: the gearbox and back-drives it (the drive is in torque mode at zero target, not uncoupled),
#: and which the paper's conclusion names as the main cause of T_RC* != T_RC: a prior from the
#: paper's text, not from Table III. ``gearbox_efficiency`` is not a candidate: back-driven,
#: the HSS is always generating (M = -1 in eq. 3-4), so the passive figures see T_rf/eta and
#: c_r/eta only and cannot tell eta apart from the HSS losses (eta stays the paper's 0.70).
TABLE3_CANDIDATES = ("rail_friction", "suspension_friction", "damper_asymmetry", "spring_nonlinearity",
                     "sprung_mass", "unsprung_mass", "tyre_stiffness", "hss_friction", "hss_damping")
TABLE3_EXTRA = {
    "strut_damping": EffectParameter("strut_damping_Ns_per_m", 1000.0, 30000.0, 500.0),
    "plate_friction": EffectParameter("plate_friction_coefficient", 0.0, 1.0, 0.05, 0.0),
    # J_m, the rotor reflected through 40^2 (eq. 5): a "chosen" figure, a quarter to 4x of it
    "motor_inertia": EffectParameter("motor_side_inertia_kgm2", 0.05, 0.8, 0.02),
}
TABLE3_DT_S = 0.005  #: replay grid of the passive cases (200 Hz, 5 RK4 substeps)
#: replays per free parameter a fit may take (a start across the T_rf / strut-friction valley
#: needs ~60 for two parameters)
TABLE3_MAX_NFEV = 60
#: fractions of each candidate's physical range where its profile is taken (``fit_candidate``)
TABLE3_GRID = (0.1, 0.3, 0.5, 0.7, 0.9)
#: Two models whose BIC differ by less than this are equivalent fits of the six figures
#: ("not worth more than a bare mention", Kass & Raftery 1995): between them the rule prefers
#: the one that leaves the paper's stated values (Table I/II, source "paper") as they are, i.e.
#: an effect the paper names but does not quantify over re-tuning a figure it states.
TABLE3_BIC_TIE = 2.0


def passive_table3_figures(params: Parameters) -> dict[str, tuple[float, float]]:
    """Passive Table III figures of the model by replay (drive in torque mode at zero target).

    road -> (sprung acceleration RMS about the mean [m/s^2], deflection RMS about the mean [mm])
    over the windows of ``pals table3``. The replay holds i_q = 0 (the current loop at zero
    target; the Drake Diagram's passive run, with the PI current loop against the back-EMF,
    gives the same figures within 0.5 %, ``tests/test_residual_table3.py``) and keeps the whole
    actuator chain keyed to the rocker: the rocker back-drives the LSS through the backlash gap,
    the gearbox (eta^M with M = -1) and the motor, whose losses T_rf, c_r (eq. 2) and inertia
    J_m act on the rocker.
    """
    from drake_systems.road import RoadSpec, road_profile

    out = {}
    for road, (duration, (w0, w1)) in TABLE3_WINDOWS.items():
        t, z, _ = road_profile(RoadSpec(kind=road), duration, TABLE3_DT_S)
        o = Replayer(params, ReplayInputs(TABLE3_DT_S, z, np.zeros_like(z))).run()
        m = (t >= w0 - 1e-9) & (t <= w1 + 1e-9)
        out[road] = (rd.rms_about_mean(o[m, 0]), 1e3 * rd.rms_about_mean(o[m, 1]))
    return out


def _t3_residual(fig: Mapping[str, tuple[float, float]]) -> np.ndarray:
    """log(simulated / paper) of the six passive figures (relative errors, scale-free)."""
    r = []
    for road, (acc, dfl) in TABLE3_PASSIVE.items():
        a, d = fig[road]
        r += [math.log(max(a, 1e-9) / acc), math.log(max(d, 1e-9) / dfl)]
    return np.array(r)


def table3_bic(cost: float, n_free: int, n: int = 6) -> float:
    """BIC of a fit of the ``n`` passive figures with ``n_free`` parameters, the error variance
    estimated from the fit: n ln(SSE/n) + k ln n (SSE = ``cost``, the sum of squared log errors)."""
    return n * math.log(max(cost, 1e-300) / n) + n_free * math.log(n)


def _table3_pool(candidates: Sequence[str] | None) -> dict[str, tuple[EffectParameter, ...]]:
    from drake_systems.effects import PLANT_EFFECTS

    pool: dict[str, tuple[EffectParameter, ...]] = {}
    for name in (candidates or TABLE3_CANDIDATES + tuple(TABLE3_EXTRA)):
        if name in PLANT_EFFECTS:
            pool[name] = PLANT_EFFECTS[name].parameters
        elif name in TABLE3_EXTRA:
            pool[name] = (TABLE3_EXTRA[name],)
        else:
            raise KeyError(f"unknown table3 candidate {name!r}")
    return pool


def _restates_paper(pars: Sequence[EffectParameter]) -> bool:
    """Whether any of ``pars`` is a value the paper states (``Parameters`` source "paper")."""
    source = {f.name: f.metadata.get("source") for f in dataclasses.fields(Parameters)}
    return any(source.get(q.name) == "paper" for q in pars)


def calibrate_to_table3(params: Parameters | None = None, candidates: Sequence[str] | None = None,
                        max_effects: int = 2, progress: Callable[[str], None] | None = None):
    """Which effect closes the gap between the simulated and measured PASSIVE Table III figures.

    Starting from ``params`` (default: declared), every candidate's parameters are fitted by
    least squares on log(simulated/paper) of the six passive figures (accel and deflection RMS of
    harmonic, bump, sweep), jointly with the effects already accepted. Selection, per round:
    the candidates within ``TABLE3_BIC_TIE`` of the lowest BIC (:func:`table3_bic`) are
    equivalent fits; among them one that changes no paper-stated value is preferred
    (:func:`_restates_paper`), then the lowest cost. It is added when it cuts the cost by
    >= ``TABLE3_MIN_SCORE`` (10 %) and lowers the BIC; then a second is searched on top of it (greedy).
    Only the passive column is used: the active columns stay the honest test
    (``pals table3 --calibrated``).

    Returns ``(calibrated_params, report)``; report: ``{"before": {road: {...}}, "after": ...,
    "paper": ..., "findings": [{"effect", "parameters", "cost"}], "candidates": [{"round",
    "effect", "parameters", "cost", "bic", "equivalent"}], "cost_before", "cost_after",
    "bic_before", "bic_after", "rule", "note"}``.
    """
    from scipy.optimize import least_squares

    say = progress or (lambda msg: None)
    start = params or Parameters()
    pool = _table3_pool(candidates)

    def cost_of(p: Parameters) -> tuple[float, np.ndarray, dict]:
        fig = passive_table3_figures(p)
        r = _t3_residual(fig)
        return float(r @ r), r, fig

    def fit_free(p0: Parameters, free: Sequence[EffectParameter]):
        names = [f.name for f in free]
        x0 = np.array([f.initial if f.initial is not None else getattr(p0, f.name) for f in free], float)
        lo, hi = np.array([f.lower for f in free]), np.array([f.upper for f in free])
        sc = np.array([f.scale for f in free])
        x0 = np.clip(x0, lo, hi)
        # y = 1 + (x - lo)/scale >= 1: scipy's diff_step is relative to |y| (a step of 0 at y = 0
        # falls back to 1.5e-8, below the replay's resolution at a large T_rf), so from y >= 1
        # the difference step is >= 0.01 scale units. A start on the lower bound moves half a
        # unit inside (trf's scaling would keep it there).
        y0 = 1.0 + (x0 - lo) / sc
        y0 = np.where(x0 <= lo, 1.5, y0)

        def p_of(y):
            return p0.with_overrides(dict(zip(names, np.clip(lo + (y - 1.0) * sc, lo, hi).tolist())))

        res = least_squares(lambda y: _t3_residual(passive_table3_figures(p_of(y))), y0,
                            bounds=(np.ones_like(y0), 1.0 + (hi - lo) / sc), diff_step=1e-2,
                            max_nfev=TABLE3_MAX_NFEV * len(free))
        p = p_of(res.x)
        return p, float(2 * res.cost)

    def fit_candidate(p0: Parameters, own: Sequence[EffectParameter], joint: Sequence[EffectParameter]):
        """Profile, then polish. Least squares from the current value alone is not enough: the
        six figures trade one dissipation against another along narrow curved valleys (from a
        430 N strut friction, T_rf = 0.02 N*m is a local minimum; 280 N with 0.45 N*m is 7x
        better), and where a step lands there decides the end point. So the candidate's own
        parameters are first set on a grid over their physical range (and their current value),
        the accepted effects refitted at each (``fit_free`` of ``joint`` only), and the best of
        these starts the joint fit of everything."""
        grid = [{q.name: getattr(p0, q.name) for q in own}]
        grid += [{q.name: q.lower + f * (q.upper - q.lower) for q in own} for f in TABLE3_GRID]
        starts = []
        for values in grid:
            p = p0.with_overrides(values)
            starts.append(fit_free(p, joint) if joint else (p, cost_of(p)[0]))
        p_start, _ = min(starts, key=lambda pc: pc[1])
        return fit_free(p_start, [dataclasses.replace(q, initial=None) for q in list(own) + list(joint)])

    c0, _, fig0 = cost_of(start)
    bic0 = table3_bic(c0, 0)
    say(f"passive Table III, declared: cost {c0:.3f}")
    current, c_cur, bic_cur = start, c0, bic0
    accepted: list[str] = []
    findings, rows = [], []
    for round_no in range(1, max_effects + 1):
        tried = []
        for name, pars in pool.items():
            if name in accepted:
                continue
            joint = [dataclasses.replace(q, initial=None) for a in accepted for q in pool[a]]
            free = list(pars) + joint
            p, c = fit_candidate(current, pars, joint)
            vals = {q.name: float(getattr(p, q.name)) for q in pars}
            row = {"round": round_no, "effect": name, "parameters": vals, "cost": c,
                   "bic": table3_bic(c, len(free)), "equivalent": False}
            rows.append(row)
            tried.append((row, p))
            say(f"round {round_no}: {name:<22s} cost {c:.4f}  BIC {row['bic']:+.1f}  {vals}")
        if not tried:
            break
        best_bic = min(r["bic"] for r, _ in tried)
        tie = [(r, p) for r, p in tried if r["bic"] <= best_bic + TABLE3_BIC_TIE]
        for r, _ in tie:
            r["equivalent"] = True
        row, p = min(tie, key=lambda rp: (_restates_paper(pool[rp[0]["effect"]]), rp[0]["cost"]))
        if row["cost"] > (1.0 - TABLE3_MIN_SCORE) * c_cur or row["bic"] >= bic_cur:
            break
        accepted.append(row["effect"])
        current, c_cur, bic_cur = p, row["cost"], row["bic"]
        findings.append({"effect": row["effect"], "cost": c_cur,
                         "parameters": {q.name: float(getattr(current, q.name)) for q in pool[row["effect"]]}})
    for f in findings:  # values of the final joint fit
        f["parameters"] = {k: float(getattr(current, k)) for k in f["parameters"]}
    fig1 = passive_table3_figures(current)

    def table(fig):
        return {road: {"sprung_acceleration_rms_m_s2": a, "suspension_deflection_rms_mm": d} for road, (a, d) in fig.items()}

    report = {"before": table(fig0), "after": table(fig1),
              "paper": {road: {"sprung_acceleration_rms_m_s2": a, "suspension_deflection_rms_mm": d}
                        for road, (a, d) in TABLE3_PASSIVE.items()},
              "cost_before": c0, "cost_after": c_cur, "bic_before": bic0, "bic_after": bic_cur,
              "findings": findings, "candidates": rows,
              "rule": (f"per round: lowest BIC; within {TABLE3_BIC_TIE:g} of it, one changing no paper-stated "
                       f"value first, then lowest cost; accepted if it cuts the cost by >= {TABLE3_MIN_SCORE:.0%} "
                       "and lowers the BIC"),
              "note": "fitted on the passive column only, by replay with i_q = 0 (torque mode, zero target; "
                      "the rocker back-drives gearbox and motor, their losses act)"}
    return current, report


def write_table3_model(path: str | os.PathLike, params: Parameters, report: Mapping) -> Path:
    """The calibrated model as a parameter file for ``pals table3 --calibrated FILE`` /
    ``pals simulate --model FILE`` (values that differ from the declared defaults), with the
    calibration report beside it."""
    default = Parameters().as_dict()
    doc = {"source": "analysis.calibrate.calibrate_to_table3 (passive column of Table III)",
           "parameters": {k: v for k, v in params.as_dict().items() if v != default[k]},
           "report": report}
    out = Path(path)
    tmp = out.with_name(out.name + ".partial")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, out)
    return out


def cached_table3_model(params: Parameters | None = None, cache_dir: str | os.PathLike | None = None,
                        progress: Callable[[str], None] | None = None) -> tuple[Path, dict]:
    """The Table III calibration as a model file, computed once per starting model.

    Cached in ``$PALS_CACHE_DIR`` (or ``~/.cache/pals``, as the H-inf synthesis) under a hash of
    the starting parameters, the candidate pool with every candidate's bounds, and the selection
    rule's constants (a changed calibration is a new entry, never the old one); returns
    ``(path, report)``. For ``pals table3 --calibrated`` without a file of its own.
    """
    import hashlib

    start = params or Parameters()
    # the key holds everything the calibration depends on: the pool with each candidate's
    # bounds, the selection thresholds, the windows and the replay grid
    pool = {k: [dataclasses.astuple(q) for q in v] for k, v in _table3_pool(None).items()}
    key = json.dumps({"params": start.as_dict(), "pool": pool, "min_score": TABLE3_MIN_SCORE,
                      "bic_tie": TABLE3_BIC_TIE, "max_nfev": TABLE3_MAX_NFEV, "grid": TABLE3_GRID, "windows": TABLE3_WINDOWS, "dt": TABLE3_DT_S, "version": 2},
                     sort_keys=True, default=str)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    root = Path(cache_dir or os.environ.get("PALS_CACHE_DIR") or Path.home() / ".cache" / "pals")
    path = root / f"table3-calibrated-{digest}.json"
    if path.is_file():
        try:
            return path, json.loads(path.read_text())["report"]
        except (ValueError, KeyError):
            log.warning("%s: unreadable cache entry, recomputing", path)
    root.mkdir(parents=True, exist_ok=True)
    calibrated, report = calibrate_to_table3(start, progress=progress)
    write_table3_model(path, calibrated, report)
    return path, report
