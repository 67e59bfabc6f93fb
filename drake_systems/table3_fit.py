"""Table III calibration: the passive column, then the actuator's losses under load.

Stage 1 (:func:`calibrate_to_table3`): which plant effect closes the gap between the simulated
and measured PASSIVE figures, by replay with the drive in torque mode at zero target. Stage 2
(:func:`identify_losses`): which loss of the drive and gearbox (``ACTIVE_CANDIDATES``) closes
the gap on the calibration set of ``analysis.paper.SPLITS`` (the passive column and the torque
scheme on the 2 Hz harmonic road), by BIC, every value inside its physical range; the other
figures are never fitted. :func:`build_calibrated_model` runs both and writes the model file
that ships as ``pals ... --model calibrated``. Measurements: docs/table3-active-gap.md.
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
from analysis.paper import TABLE3, TABLE3_PASSIVE
from analysis.parameters import Parameters
from drake_systems.effects import EffectParameter
from drake_systems.replay import Replayer, ReplayInputs

log = logging.getLogger(__name__)

#: a candidate is added when it cuts the cost (sum of squared log errors) by at least this
TABLE3_MIN_SCORE = 0.10


# --------------------------------------------------------------------------------------------
# Aggregate targets: the passive column of the paper's Table III (``pals table3 --calibrated``)
#: Simulated windows as ``pals table3`` takes them: road -> (run duration, window) [s].
TABLE3_WINDOWS = {
    "harmonic": (4.0, (3.0, 4.0)),
    "bump": (1.5, (0.0, 1.0)),
    "sweep": (50.0, (0.0, 50.0)),
}
#: Plant candidates for the aggregate fit. Section II.A names rail and plate friction; the
#: declared figures most likely off; and the actuator chain's losses (eq. 2: HSS Coulomb T_rf
#: and viscous c_r), which the paper's passive case contains because the rocker stays keyed to
#: the gearbox and back-drives it (the drive is in torque mode at zero target, not uncoupled),
#: and which the paper's conclusion names as the main cause of T_RC* != T_RC: a prior from the
#: paper's text, not from Table III. ``gearbox_efficiency`` is not a candidate: back-driven,
#: the HSS is always generating (M = -1 in eq. 3-4), so the passive figures see T_rf/eta and
#: c_r/eta only and cannot tell eta apart from the HSS losses (eta stays the paper's 0.70).
TABLE3_CANDIDATES = (
    "rail_friction",
    "suspension_friction",
    "damper_asymmetry",
    "spring_nonlinearity",
    "sprung_mass",
    "unsprung_mass",
    "tyre_stiffness",
    "hss_friction",
    "hss_damping",
)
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
    from analysis.roads import RoadSpec, road_profile

    out = {}
    for road, (duration, (w0, w1)) in TABLE3_WINDOWS.items():
        t, z, _ = road_profile(RoadSpec(kind=road), duration, TABLE3_DT_S)
        o = Replayer(
            passive_equivalent(params), ReplayInputs(TABLE3_DT_S, z, np.zeros_like(z))
        ).run()
        m = (t >= w0 - 1e-9) & (t <= w1 + 1e-9)
        out[road] = (rd.rms_about_mean(o[m, 0]), 1e3 * rd.rms_about_mean(o[m, 1]))
    return out


def passive_equivalent(p: Parameters) -> Parameters:
    """The model of eqs. (2)-(3) that the passive replay runs, equal to ``p`` at i_q = 0.

    Back-driven, T_HSS = -(c_r w + T_rf tanh(w/w0)) reaches the LSS as G T_HSS / eta_gen, less
    the gearbox friction (T_c + mu G |T_HSS|) tanh(w/w0); with w >> w0 that is
    G/eta_gen [c_r (1 + mu eta_gen) w + (T_rf (1 + mu eta_gen) + eta_gen T_c / G) tanh(w/w0)]:
    eta -> eta_gen, c_r and T_rf scaled, T_c moved to the HSS. The motor's K_e makes no torque
    at i_q = 0. Exact but for the smoothing near zero speed."""
    eta_gen = p.gearbox_efficiency * p.gearbox_generating_efficiency_ratio
    mu, t_c = p.gearbox_load_friction_coefficient, p.gearbox_coulomb_friction_Nm
    if p.gearbox_generating_efficiency_ratio == 1.0 and mu == 0.0 and t_c == 0.0:
        return p
    scale = 1.0 + mu * eta_gen
    return p.with_overrides(
        {
            "gearbox_efficiency": eta_gen,
            "gearbox_generating_efficiency_ratio": 1.0,
            "gearbox_load_friction_coefficient": 0.0,
            "gearbox_coulomb_friction_Nm": 0.0,
            "hss_viscous_Nms_per_rad": p.hss_viscous_Nms_per_rad * scale,
            "hss_friction_Nm": p.hss_friction_Nm * scale + eta_gen * t_c / p.gearbox_ratio,
        }
    )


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
    for name in candidates or TABLE3_CANDIDATES + tuple(TABLE3_EXTRA):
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


def calibrate_to_table3(
    params: Parameters | None = None,
    candidates: Sequence[str] | None = None,
    max_effects: int = 2,
    progress: Callable[[str], None] | None = None,
):
    """Which effect closes the gap between the simulated and measured PASSIVE Table III figures.

    Starting from ``params`` (default: declared), every candidate's parameters are fitted by
    least squares on log(simulated/paper) of the six passive figures (accel and deflection RMS of
    harmonic, bump, sweep), jointly with the effects already accepted. Selection, per round:
    the candidates within ``TABLE3_BIC_TIE`` of the lowest BIC (:func:`table3_bic`) are
    equivalent fits; among them one that changes no paper-stated value is preferred
    (:func:`_restates_paper`), then the lowest cost. It is added when it cuts the cost by
    >= ``TABLE3_MIN_SCORE`` (10 %) and lowers the BIC; then a second is searched on top of it
    (greedy).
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
        x0 = np.array(
            [f.initial if f.initial is not None else getattr(p0, f.name) for f in free], float
        )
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
            return p0.with_overrides(
                dict(zip(names, np.clip(lo + (y - 1.0) * sc, lo, hi).tolist()))
            )

        res = least_squares(
            lambda y: _t3_residual(passive_table3_figures(p_of(y))),
            y0,
            bounds=(np.ones_like(y0), 1.0 + (hi - lo) / sc),
            diff_step=1e-2,
            max_nfev=TABLE3_MAX_NFEV * len(free),
        )
        p = p_of(res.x)
        return p, float(2 * res.cost)

    def fit_candidate(
        p0: Parameters, own: Sequence[EffectParameter], joint: Sequence[EffectParameter]
    ):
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
        return fit_free(
            p_start, [dataclasses.replace(q, initial=None) for q in list(own) + list(joint)]
        )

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
            row = {
                "round": round_no,
                "effect": name,
                "parameters": vals,
                "cost": c,
                "bic": table3_bic(c, len(free)),
                "equivalent": False,
            }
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
        findings.append(
            {
                "effect": row["effect"],
                "cost": c_cur,
                "parameters": {
                    q.name: float(getattr(current, q.name)) for q in pool[row["effect"]]
                },
            }
        )
    for f in findings:  # values of the final joint fit
        f["parameters"] = {k: float(getattr(current, k)) for k in f["parameters"]}
    fig1 = passive_table3_figures(current)

    def table(fig):
        return {
            road: {"sprung_acceleration_rms_m_s2": a, "suspension_deflection_rms_mm": d}
            for road, (a, d) in fig.items()
        }

    report = {
        "before": table(fig0),
        "after": table(fig1),
        "paper": {
            road: {"sprung_acceleration_rms_m_s2": a, "suspension_deflection_rms_mm": d}
            for road, (a, d) in TABLE3_PASSIVE.items()
        },
        "cost_before": c0,
        "cost_after": c_cur,
        "bic_before": bic0,
        "bic_after": bic_cur,
        "findings": findings,
        "candidates": rows,
        "rule": (
            f"per round: lowest BIC; within {TABLE3_BIC_TIE:g} of it, one changing no paper-stated "
            "value first, then lowest cost; accepted if it cuts the cost by "
            f">= {TABLE3_MIN_SCORE:.0%} and lowers the BIC"
        ),
        "note": "fitted on the passive column only, by replay with i_q = 0 "
        "(torque mode, zero target; the rocker back-drives gearbox and motor, their losses act)",
    }
    return current, report


def write_table3_model(path: str | os.PathLike, params: Parameters, report: Mapping) -> Path:
    """The calibrated model as a parameter file for ``pals table3 --calibrated FILE`` /
    ``pals simulate --model FILE`` (values that differ from the declared defaults), with the
    calibration report beside it."""
    default = Parameters().as_dict()
    doc = {
        "source": "drake_systems.table3_fit.calibrate_to_table3 (passive column of Table III)",
        "parameters": {k: v for k, v in params.as_dict().items() if v != default[k]},
        "report": report,
    }
    out = Path(path)
    tmp = out.with_name(out.name + ".partial")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, out)
    return out


def cached_table3_model(
    params: Parameters | None = None,
    cache_dir: str | os.PathLike | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[Path, dict]:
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
    key = json.dumps(
        {
            "params": start.as_dict(),
            "pool": pool,
            "min_score": TABLE3_MIN_SCORE,
            "bic_tie": TABLE3_BIC_TIE,
            "max_nfev": TABLE3_MAX_NFEV,
            "grid": TABLE3_GRID,
            "windows": TABLE3_WINDOWS,
            "dt": TABLE3_DT_S,
            "version": 2,
        },
        sort_keys=True,
        default=str,
    )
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


# --------------------------------------------------------------------------------------------
# Stage 2: the actuator's losses under load, on a split's calibration set
#: The candidates, each with its physical range (units of the ``Parameters`` field). Gearbox
#: efficiency per power-flow direction: eta from 0.5 (a worn stage) to 0.95 (the paper's
#: nominal 90 % and a little more), the back-driven ratio as its field; load-dependent
#: gearbox friction; the motor's torque constant; the rotor's viscous loss (its Coulomb part
#: T_rf is stage 1's, refitted with the passive figures at every step); copper loss (enters
#: the figures only with the electrical reading of the power); current-loop voltage and I^2t
#: limits (the torque scheme's 2 Hz currents reach neither, so they are expected to be flat);
#: the backlash gap, whose overshoots the paper blames for the torque scheme's power.
ACTIVE_CANDIDATES: dict[str, tuple[EffectParameter, ...]] = {
    "gearbox_efficiency_per_direction": (
        EffectParameter("gearbox_efficiency", 0.5, 0.95, 0.05),
        EffectParameter("gearbox_generating_efficiency_ratio", 0.5, 1.4, 0.05),
    ),
    "gearbox_load_friction": (
        EffectParameter("gearbox_coulomb_friction_Nm", 0.0, 50.0, 2.0),
        EffectParameter("gearbox_load_friction_coefficient", 0.0, 0.5, 0.02),
    ),
    "torque_constant": (EffectParameter("torque_constant_ratio", 0.6, 1.15, 0.02),),
    "rotor_viscous_loss": (EffectParameter("hss_viscous_Nms_per_rad", 0.0, 0.03, 0.001),),
    "copper_loss": (EffectParameter("stator_resistance_ohm", 0.1, 5.0, 0.2),),
    "voltage_limit": (EffectParameter("dc_bus_voltage_V", 48.0, 600.0, 20.0),),
    "i2t_limit": (EffectParameter("peak_current_time_s", 0.2, 10.0, 0.5),),
    # the LSS-rocker key's gap: the paper's 0.01 rad is the design value; a worn keyway (the
    # gearbox is rated "with fatigue effect") opens it, up to three times; not below half
    "backlash_gap": (EffectParameter("backlash_half_gap_rad", 0.005, 0.03, 0.001),),
}
#: the passive-stage effects refitted (replay only) at every step of stage 2
PASSIVE_FREE = (
    EffectParameter("suspension_friction_N", 0.0, 1000.0, 20.0),
    EffectParameter("hss_friction_Nm", 0.0, 1.5, 0.05),
)
#: "mechanical": T_em omega_HSS with T_em = K_e i_q (the paper's reading, docs); "electrical":
#: the drive's pmsm_power_W (+ 1.5 R_s i_q^2)
POWER_READINGS = ("mechanical", "electrical")
#: a candidate whose cost changes by less than this fraction over its whole range is flat:
#: the calibration set cannot identify it (not fitted, never accepted)
FLAT_FRACTION = 0.01
#: outer evaluations (one simulation each) a candidate's fit may take per free parameter
ACTIVE_MAX_NFEV = 4


def cell_figures(
    signal: Callable[[str], tuple[np.ndarray, np.ndarray]],
    window: tuple[float, float],
    metrics: Sequence[str],
    power: str = "mechanical",
) -> dict[str, float]:
    """Table III figures of one simulated cell over ``window`` [s] (inclusive, as ``pals
    report``): ``signal(name) -> (t_s, values)`` of a run; ``power`` the reading of the PMSM
    power (``POWER_READINGS``)."""
    from analysis import metrics as am

    def cut(name):
        t, v = signal(name)
        return v[(t >= window[0]) & (t <= window[1])]

    out = {}
    if "sprung_acceleration_rms_m_s2" in metrics:
        out["sprung_acceleration_rms_m_s2"] = am.sprung_acceleration_rms(
            cut("sprung_acceleration_m_s2")
        )
    if "suspension_deflection_rms_mm" in metrics:
        out["suspension_deflection_rms_mm"] = am.suspension_deflection_rms_mm(
            cut("suspension_deflection_m")
        )
    if any(m.startswith("power_") for m in metrics):
        torque, speed = cut("electromagnetic_torque_Nm"), cut("hss_speed_rad_s")
        if power == "mechanical":
            out.update(am.airgap_power_metrics(torque, speed))
        else:
            out.update(am.power_metrics(cut("pmsm_power_W"), torque, speed))
    return {m: out[m] for m in metrics}


#: Engine of the fit's simulations: "fast" (compiled once per model structure, values at run
#: time; within 0.2 % of Drake on Table III) or "drake" (the Simulator; a controller swapped in
#: by hand, as bench/power_schemes.py does, reaches only this one)
FIT_ENGINE = "fast"


def simulate_cell(
    p: Parameters, road: str, scheme: str, power: str = "mechanical", engine: str | None = None
) -> dict[str, float]:
    """The stated Table III figures of one active cell, simulated (no file written)."""
    import drake_systems.controllers  # noqa: F401 - registers "torque" and "position"
    from analysis.roads import RoadSpec
    from drake_systems.simulate import SimulationConfig, run_simulation

    duration, window = TABLE3_WINDOWS[road]
    default = Parameters().as_dict()
    changed = {k: v for k, v in p.as_dict().items() if v != default[k]}
    result = run_simulation(
        SimulationConfig(
            scheme=scheme,
            road=RoadSpec(kind=road),
            duration_s=duration,
            overrides=tuple(sorted(changed.items())),
            engine=engine or FIT_ENGINE,
        )
    )
    metrics = [m for m, row in TABLE3[road].items() if row[scheme] is not None]
    return cell_figures(result.signal, window, metrics, power)


def _relative(sim: float, paper: float) -> float:
    return (sim - paper) / abs(paper) if math.isfinite(sim) else 10.0


class SplitObjective:
    """Relative errors (sim - paper)/|paper| of a split's calibration figures for a model.

    The passive figures come from the replay (cheap); at every model the passive-stage
    effects (``PASSIVE_FREE``) are first refitted to the split's passive figures, so a loss
    the passive column sees (back-driven efficiency, gearbox friction) is traded against
    them as a joint fit would; the active cells are simulated once per model.
    """

    def __init__(self, split: str = "primary", power: str = "mechanical"):
        from analysis.paper import SPLITS

        self.split, self.power = split, power
        cells = SPLITS[split]
        self.passive_roads = [r for r in TABLE3_WINDOWS if (r, "passive") in cells]
        self.active_cells = sorted(c for c in cells if c[1] != "passive")
        self.evaluations = 0

    def n_figures(self) -> int:
        n = 2 * len(self.passive_roads)
        return n + sum(
            sum(v is not None for v in (row[s] for row in TABLE3[r].values()))
            for r, s in self.active_cells
        )

    def passive_residual(self, p: Parameters) -> np.ndarray:
        fig = passive_table3_figures(p)
        return np.array(
            [
                _relative(v, ref)
                for road in self.passive_roads
                for v, ref in zip(fig[road], TABLE3_PASSIVE[road])
            ]
        )

    def refit_passive(self, p: Parameters) -> Parameters:
        from scipy.optimize import least_squares

        free = PASSIVE_FREE
        lo, hi = np.array([f.lower for f in free]), np.array([f.upper for f in free])
        x0 = np.clip([getattr(p, f.name) for f in free], lo, hi)

        def p_of(x):
            return p.with_overrides({f.name: float(v) for f, v in zip(free, np.clip(x, lo, hi))})

        x_scale = np.array([f.scale for f in free])
        res = least_squares(
            lambda x: self.passive_residual(p_of(x)),
            x0,
            bounds=(lo, hi),
            x_scale=x_scale,
            diff_step=1e-3,
            max_nfev=40,
        )
        return p_of(res.x)

    def figures(self, p: Parameters) -> dict[tuple[str, str, str], float]:
        """Every calibration figure of ``p`` (no refit): (road, scheme, metric) -> value."""
        out = {}
        fig = passive_table3_figures(p)
        for road in self.passive_roads:
            out[(road, "passive", "sprung_acceleration_rms_m_s2")] = fig[road][0]
            out[(road, "passive", "suspension_deflection_rms_mm")] = fig[road][1]
        for road, scheme in self.active_cells:
            self.evaluations += 1
            for metric, value in simulate_cell(p, road, scheme, self.power).items():
                out[(road, scheme, metric)] = value
        return out

    def residual(self, p: Parameters) -> np.ndarray:
        return np.array(
            [_relative(v, TABLE3[r][m][s]) for (r, s, m), v in sorted(self.figures(p).items())]
        )


def _clamped(p: Parameters, values: Mapping[str, float]) -> Parameters:
    """``p`` with ``values``, the back-driven ratio held to eta_gen <= 1 (its joint range)."""
    values = dict(values)
    eta = values.get("gearbox_efficiency", p.gearbox_efficiency)
    ratio = values.get("gearbox_generating_efficiency_ratio", p.gearbox_generating_efficiency_ratio)
    if eta * ratio > 1.0:
        values["gearbox_generating_efficiency_ratio"] = 1.0 / eta
    return p.with_overrides(values)


def identify_losses(
    start: Parameters,
    split: str = "primary",
    power: str = "mechanical",
    candidates: Sequence[str] | None = None,
    max_effects: int = 2,
    progress: Callable[[str], None] | None = None,
):
    """Stage 2: the losses under load that close the gap on ``split``'s calibration set.

    From ``start`` (stage 1's model), per round every candidate of ``ACTIVE_CANDIDATES`` not
    yet accepted is profiled at the ends and middle of its range (the passive-stage effects
    refitted at each point); a candidate whose cost moves by less than ``FLAT_FRACTION`` is
    flat (not identifiable); the others are fitted by least squares (scipy, bounded to their
    ranges) from the best profile point, with the accepted effects. Selection as stage 1:
    lowest BIC over the calibration figures (n = their count, k = all free parameters,
    the two passive-stage ones included); accepted when it cuts the cost by >=
    ``TABLE3_MIN_SCORE`` and lowers the BIC. Returns ``(params, report)``.
    """

    say = progress or (lambda msg: None)
    obj = SplitObjective(split, power)
    n = obj.n_figures()
    names = list(candidates or ACTIVE_CANDIDATES)

    def cost_at(p0: Parameters, values: Mapping[str, float]):
        p = obj.refit_passive(_clamped(p0, values))
        r = obj.residual(p)
        return float(r @ r), p

    start = obj.refit_passive(start)  # the baseline is a joint fit on this split's passive figures
    r0 = obj.residual(start)
    c0 = float(r0 @ r0)
    k_passive = len(PASSIVE_FREE)
    bic0 = table3_bic(c0, k_passive, n)
    say(f"stage 2 ({split}, {n} figures, power {power}): start cost {c0:.4f} BIC {bic0:+.1f}")
    current, c_cur, bic_cur = start, c0, bic0
    accepted: list[str] = []
    rows, findings = [], []
    for round_no in range(1, max_effects + 1):
        tried = []
        joint = [q for a in accepted for q in ACTIVE_CANDIDATES[a]]
        for name in names:
            if name in accepted:
                continue
            own = ACTIVE_CANDIDATES[name]
            grid = [
                {q.name: q.lower + f * (q.upper - q.lower) for q in own} for f in (0.0, 0.5, 1.0)
            ]
            profile = [cost_at(current, g) for g in grid]
            costs = [c for c, _ in profile]
            row = {"round": round_no, "effect": name, "profile": costs, "flat": False}
            if max(costs) - min(costs) < FLAT_FRACTION * c_cur:
                row.update(
                    flat=True,
                    cost=c_cur,
                    bic=bic_cur,
                    parameters={q.name: float(getattr(current, q.name)) for q in own},
                )
                say(
                    f"round {round_no}: {name:<34s} flat over its range "
                    f"(cost {min(costs):.4f}..{max(costs):.4f})"
                )
                rows.append(row)
                continue
            best = min(profile + [(c_cur, current)], key=lambda cp: cp[0])[1]
            p, c = _fit_bounded(obj, best, list(own) + joint)
            k = k_passive + len(own) + len(joint)
            row.update(
                cost=c,
                bic=table3_bic(c, k, n),
                parameters={q.name: float(getattr(p, q.name)) for q in own},
            )
            rows.append(row)
            tried.append((row, p))
            say(
                f"round {round_no}: {name:<34s} cost {c:.4f}  BIC {row['bic']:+.1f}  "
                f"{row['parameters']}"
            )
        if not tried:
            break
        row, p = min(tried, key=lambda rp: rp[0]["bic"])
        if row["cost"] > (1.0 - TABLE3_MIN_SCORE) * c_cur or row["bic"] >= bic_cur:
            break
        accepted.append(row["effect"])
        current, c_cur, bic_cur = p, row["cost"], row["bic"]
        findings.append({"effect": row["effect"], "parameters": dict(row["parameters"])})
    for f in findings:  # values of the final joint fit
        f["parameters"] = {k: float(getattr(current, k)) for k in f["parameters"]}
    report = {
        "split": split,
        "power": power,
        "figures": n,
        "cost_before": c0,
        "cost_after": c_cur,
        "bic_before": bic0,
        "bic_after": bic_cur,
        "findings": findings,
        "candidates": rows,
        "passive_refit": {f.name: float(getattr(current, f.name)) for f in PASSIVE_FREE},
        "simulations": obj.evaluations,
        "rule": (
            f"per round: profile at both ends and the middle of each range (flat if the cost "
            f"moves < {FLAT_FRACTION:.0%}), least squares from the best point; lowest BIC "
            f"(n = {n}); accepted if it cuts the cost by >= {TABLE3_MIN_SCORE:.0%} "
            "and lowers the BIC"
        ),
    }
    return current, report


def _fit_bounded(
    obj: "SplitObjective", p0: Parameters, free: Sequence[EffectParameter]
) -> tuple[Parameters, float]:
    """Least squares (scipy, bounded to each range) of ``free`` from ``p0``, the passive-stage
    effects refitted at every evaluation; returns (model, cost)."""
    from scipy.optimize import least_squares

    lo, hi = np.array([f.lower for f in free]), np.array([f.upper for f in free])
    sc = np.array([f.scale for f in free])
    x0 = np.clip([getattr(p0, f.name) for f in free], lo, hi)
    # y = 1 + (x - lo)/scale (as stage 1): scipy's relative difference step stays >= 0.05
    # scale units from y >= 1, above the simulation's resolution
    cache: dict[tuple, tuple[np.ndarray, Parameters]] = {}

    def run(y):
        key = tuple(np.round(y, 9))
        if key not in cache:
            x = np.clip(lo + (y - 1.0) * sc, lo, hi)
            p = obj.refit_passive(_clamped(p0, dict(zip([f.name for f in free], x.tolist()))))
            cache[key] = (obj.residual(p), p)
        return cache[key]

    y0 = 1.0 + (x0 - lo) / sc
    res = least_squares(
        lambda y: run(y)[0],
        y0,
        bounds=(np.ones_like(y0), 1.0 + (hi - lo) / sc),
        diff_step=5e-2,
        max_nfev=ACTIVE_MAX_NFEV * len(free),
    )
    r, p = run(res.x)
    return p, float(r @ r)


def refit_structure(
    start: Parameters, findings: Sequence[Mapping], split: str, power: str = "mechanical"
) -> tuple[Parameters, dict]:
    """The effects ``findings`` found, their values refitted on another split's calibration set
    (least squares, the passive-stage effects refitted as in :func:`identify_losses`)."""

    obj = SplitObjective(split, power)
    free = [q for f in findings for q in ACTIVE_CANDIDATES[f["effect"]]]
    if not free:
        p = obj.refit_passive(start)
        r = obj.residual(p)
        return p, {"split": split, "cost": float(r @ r), "parameters": {}}
    p, cost = _fit_bounded(obj, start, free)
    return p, {
        "split": split,
        "cost": cost,
        "simulations": obj.evaluations,
        "parameters": {f.name: float(getattr(p, f.name)) for f in free},
    }


def declared_key() -> str:
    """sha256 (16 hex) of the declared parameter values: a shipped model built from other
    defaults is stale."""
    import hashlib

    blob = json.dumps(Parameters().as_dict(), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_calibrated_model(
    out: str | os.PathLike,
    start: Parameters | None = None,
    power: str = "mechanical",
    split2_selection: bool = True,
    progress: Callable[[str], None] | None = None,
) -> Path:
    """Stage 1 and stage 2 on the primary split, the check on the harmonic split; writes the
    model file (``pals ... --model calibrated`` ships the one built from the declared model).

    The harmonic split runs stage 2 on its own calibration set from stage 1's model
    (``split2_selection`` False: refits the primary split's effect set there, no selection)."""
    import time

    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    start = start or Parameters()
    p1, rep1 = calibrate_to_table3(start, progress=say)
    t1 = time.perf_counter()
    p2, rep2 = identify_losses(p1, "primary", power, progress=say)
    t2 = time.perf_counter()
    if split2_selection:
        p3, rep3 = identify_losses(p1, "harmonic", power, progress=say)
    else:
        p3, rep3 = refit_structure(p1, rep2["findings"], "harmonic", power)
    rep3["model"] = _changed(p3)
    t3 = time.perf_counter()
    report = {
        "stage1": rep1,
        "stage2": rep2,
        "split2": rep3,
        "power": power,
        "declared_key": declared_key(),
        "start": _changed(start),
        "cpu_note": "wall times of the build under shared load",
        "wall_s": {"stage1": t1 - t0, "stage2": t2 - t1, "split2": t3 - t2},
    }
    doc = {
        "source": "drake_systems.table3_fit.build_calibrated_model (Table III, primary split)",
        "parameters": _changed(p2),
        "report": report,
    }
    path = Path(out)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return path


def _changed(p: Parameters) -> dict[str, float]:
    default = Parameters().as_dict()
    return {k: v for k, v in p.as_dict().items() if v != default[k]}


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drake_systems.table3_fit [--out FILE]``: rebuild the shipped model."""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument(
        "--out",
        default=str(Path(__file__).resolve().parents[1] / "analysis" / "calibrated_model.json"),
    )
    ap.add_argument("--power", choices=POWER_READINGS, default="mechanical")
    ap.add_argument(
        "--split2-refit",
        action="store_true",
        help="the check split refits the primary split's effects instead of selecting",
    )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    path = build_calibrated_model(
        args.out, power=args.power, split2_selection=not args.split2_refit, progress=log.info
    )
    log.info("wrote %s", path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
