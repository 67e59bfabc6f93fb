"""``pals residual``'s identification: which undeclared effect a log shows, fitted by replay.

Contract of :func:`find_effects` (and :func:`residual_of` for a loaded log): from a log on a
uniform grid (:func:`prepare`) and a starting model, the error of the starting model (mean over
the measured signals of the normalised residual RMS after a warm-up), the declared refinement,
the effects found (each with its fitted parameters, 95 % interval, held-out score, runner-up and
whether it is ambiguous) and the error with them, which is never larger than before: a step is
kept only when it lowers the whole-log error. The candidates come from ``drake_systems.effects``,
the replay from ``drake_systems.replay``. Candidates are fitted and judged by two-fold
cross-validation over interleaved blocks of the whole log; the refinement is carried through
every candidate fit as a linearised, prior-weighted least-squares step (variable projection).
Method, thresholds and how they were measured: docs/residual.md.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from analysis import jsondoc
from analysis import residual as rd
from analysis.errors import ConfigError, LogFormatError
from analysis.parameters import Parameters
from analysis.schema import TIME
from drake_systems.effects import PLANT, REFINEMENT, SENSOR, Effect, resolve_candidates
from drake_systems.replay import (
    OUTPUT_NAMES,
    STATE_NAMES,
    Replayer,
    ReplayInputs,
    current_from_torque_commands,
    initial_state,
    substeps_for,
)

log = logging.getLogger(__name__)

WARMUP_S, WARMUP_FRACTION = 1.0, 0.15  #: discarded: min(1 s, 15 % of the log)
#: Cross-validation blocks [s]: contiguous blocks of this length alternate between the two folds,
#: so a 0-2.5 Hz sweep has every 0.1 Hz of it in both; a short log gets at least MIN_BLOCKS.
BLOCK_S = 2.0
MIN_BLOCKS = 8
MIN_BLOCK_S = 0.25
#: Acceptance of a candidate (all must hold; calibrated on clean and effect logs, docs/residual.md):
#: relative reduction of the held-out squared error ...
MIN_SCORE = 0.25
#: ... absolute reduction of the held-out RMS normalised residual [1] (1.6x the largest a clean
#: corpus log's candidate outside its band reached judged, 0.0015) ...
MIN_RMS_REDUCTION = 0.0024
#: ... the nested F-test of the added parameter with the effective sample count (p below this),
#: and a lower BIC (n_eff ln(SSE ratio) + k ln n_eff < 0).
MAX_P_VALUE = 0.01
#: Two candidates whose held-out squared errors and gains differ by less than this fraction
#: explain the residual equally well: the finding is "ambiguous" and names both.
AMBIGUITY = 0.05
#: A candidate on a declared non-zero plant value outside the refinement (backlash gap, shaft
#: stiffness, rotor losses) is an effect only this far (relative) from the declared value; the
#: refined ones only outside their band (``effects.REFINEMENT``).
NOMINAL_BAND = 0.10
#: A sensor offset on the deflection or the LSS angle is an effect only beyond this multiple of
#: the mean shift the four-bar's strut and rocker give over a linear suspension on this log's
#: motion (:func:`geometric_offset_band`): a linear-equivalent truth lacks that shift.
GEOMETRY_OFFSET_MARGIN = 1.25
#: A refined value this close (relative to the declared value) to its band's edge after the
#: refinement is one the band cannot hold: its own candidate needs only a better held-out error
#: (and the BIC and F-test) when fitted outside the band. No clean corpus log came within 3 %.
SATURATION = 0.01
#: A finding's magnitude must be one the log pins down: the two folds' estimates (each fitted on
#: one half of the blocks) may differ by at most this fraction of its departure from the
#: declared value, i.e. each within +-25 % of their mean departure.
FOLD_AGREEMENT = 0.5
MAX_EFFECTS = 2
#: Candidates of round 1 refitted nonlinearly with the refinement and judged (the best screened;
#: the screening ranks those above JUDGE_MIN_SCREEN poorly: a rotor loss screened 4th at 0.23
#: was judged 0.28, the three before it 0.02-0.13) ...
JUDGED = 6
#: ... and of round 2
JUDGED_ROUND2 = 2
#: ... of those in round 1, only the ones whose screening score reaches this (or that a band
#: could not hold, ``SATURATION``): on the corpus a round-1 judged score exceeded its
#: screening score by up to 0.15 (the judged fit's optimiser noise), so one screened under 0.1
#: stays under ``MIN_SCORE`` and its fit is not run. Round 2's screening, linearised about the
#: first effect's fit, is a poorer guide (0.05 screened, 0.45 judged): there every top
#: candidate is judged.
JUDGE_MIN_SCREEN = 0.10
#: Candidates screened in round 2: the best of round 1's screening (a second effect that
#: explained little alone is not searched on top of the first one)
ROUND2_SCREENED = 4
#: joint fits (Gauss-Newton): at most this many iterations, stopping when one gains less than
#: JOINT_TOL of the cost
JOINT_ITERATIONS = 4
LM_DAMPING = (
    0.0,
    0.1,
    1.0,
    10.0,
)  #: Levenberg-Marquardt damping tried in turn until a step lowers the cost
JUDGE_ITERATIONS = 3  #: ... for each judged candidate (it starts from its screened solution)
#: ... then, for the best judged of a round and those within AMBIGUITY of its score, the search
#: again: the refinement linearised about the judged fit instead of the declared model, and a
#: fit from there, at most this often (while the search predicts a gain, the value moves and the
#: fit's cost drops)
JUDGE_RESCREENS = 5
JOINT_TOL = 1e-3
JAC_STEP = 0.2  #: finite-difference step of the refinement's Jacobian [prior standard deviations]
BRENT_ITER = 6  #: bounded scalar search per candidate, after the grid
#: A model constant freed with an effect in its judged fit and, once accepted, in the final
#: model: (name, lower, upper) relative to the declared value, prior sd relative to it. A
#: Coulomb friction's level and the speed over which it reverses (the tanh width of sign(omega)
#: in eq. (2)) are seen together at each reversal; the BIC and F-test count both.
COMPANIONS: dict[str, tuple[tuple[str, float, float, float], ...]] = {
    "hss_friction_Nm": (("hss_friction_speed_rad_s", 0.2, 2.0, 1.0),),
}
#: threads of the replays that do not depend on each other (the replay kernel releases the GIL):
#: the candidates of a screening, the columns of a finite-difference Jacobian
WORKERS = max(1, min(2, os.cpu_count() or 1))
_IN_WORKER = threading.local()


def _pmap(fn: Callable, items: Sequence) -> list:
    """``[fn(x) for x in items]`` on ``WORKERS`` threads; serially inside one of them (a
    Jacobian of a candidate screened on a worker thread), so the threads never nest."""
    items = list(items)
    if WORKERS <= 1 or len(items) <= 1 or getattr(_IN_WORKER, "on", False):
        return [fn(x) for x in items]

    def run(x):
        _IN_WORKER.on = True
        try:
            return fn(x)
        finally:
            _IN_WORKER.on = False

    with ThreadPoolExecutor(max_workers=WORKERS) as pool:
        return list(pool.map(run, items))


Z95 = 1.959963984540054  #: two-sided 95 % normal quantile of the intervals


# --------------------------------------------------------------------------------------------
# The log on a uniform grid
@dataclass
class ReplayData:
    """A log resampled onto the input grid: time [s], inputs, measured outputs (schema names)."""

    time_s: np.ndarray
    dt_s: float
    road_position_m: np.ndarray
    iq_A: np.ndarray
    current_source: str  #: "measured" or "torque commands"
    measured: dict[str, np.ndarray]
    warnings: list[str] = field(default_factory=list)
    #: the CiA 402 mode in force for each sample's period with the power stage on (NaN where
    #: it is off or not known), from ``drive_mode_signal``; None when the log has no mode
    drive_mode: np.ndarray | None = None
    drive_mode_signal: str | None = None


def warmup_samples(n: int, dt_s: float) -> int:
    """Samples at the start of an ``n``-sample grid of step ``dt_s`` [s] the judgement skips:
    min(WARMUP_S, WARMUP_FRACTION of the log)."""
    return int(min(round(WARMUP_S / dt_s), round(WARMUP_FRACTION * n)))


def _series(loaded, name):
    df = loaded.signal(name)
    if df is None:
        return None
    t, v = df[TIME].to_numpy(float), df[name].to_numpy(float)
    ok = np.isfinite(t) & np.isfinite(v)
    return (t[ok], v[ok]) if ok.sum() >= 2 else None


#: CiA 402 statusword: (mask, value) of "operation enabled", the only state with the power stage
#: on (bits 0-3, 5, 6)
OPERATION_ENABLED = (0x6F, 0x27)
#: CiA 402 modes (0x6060 commanded, 0x6061 displayed) in which the drive closes its own position
#: or speed loop around the current (the DBC's value names of 8; the others per CiA 402): the
#: current then follows the motor speed within a SYNC period, which the log's samples miss
DRIVE_LOOP_MODES = {
    1: "profile_position",
    3: "profile_velocity",
    7: "interpolated_position",
    8: "cyclic_synchronous_position",
    9: "cyclic_synchronous_velocity",
}


def state_before(series: tuple[np.ndarray, np.ndarray], t: np.ndarray) -> np.ndarray:
    """The drive state ``series`` (t [s], values) in force for the period each sample of ``t``
    [s] (a uniform grid) ends; NaN before its first value. A sample is the state at its SYNC,
    the end of the period before, and what the drive reports after a SYNC is the state it
    entered there (can_bridge/drive_node.py), so a sample is judged by the SYNC before it: the
    last value at least half a sample step earlier (a cycle's frames, in any order, come within
    half a period of its SYNC); a sample with none so early by its own."""
    ts, v = series
    t = np.asarray(t, float)
    half = 0.5 * float(np.median(np.diff(t))) if t.size > 1 else 0.0
    k = np.searchsorted(ts, t - half, side="right") - 1
    k = np.where(k >= 0, k, np.searchsorted(ts, t, side="right") - 1)
    return np.where(k >= 0, v[np.clip(k, 0, None)], np.nan)


def _disabled(words: np.ndarray) -> np.ndarray:
    """Where statuswords (NaN: not known) say the power stage is off."""
    known = np.isfinite(words)
    state = np.round(np.where(known, words, 0.0)).astype(np.int64)
    return known & ((state & OPERATION_ENABLED[0]) != OPERATION_ENABLED[1])


def zero_where_disabled(current: np.ndarray, t: np.ndarray, statusword) -> np.ndarray:
    """The current [A] with 0 at each sample of ``t`` [s] (a uniform grid) that ends a period
    the drive spent outside "operation enabled" (:func:`state_before`): a drive with its power
    stage off carries no current, what it reports there is its sensor's noise (which would
    drive the replay's motor)."""
    if statusword is None:
        return current
    off = _disabled(state_before(statusword, t))
    return np.where(off, 0.0, current) if off.any() else current


def drive_mode_on_grid(loaded, t: np.ndarray) -> tuple[np.ndarray | None, str | None]:
    """The CiA 402 mode in force for each sample's period of ``t`` [s] (:func:`state_before`),
    NaN where the statusword says the power stage is off; from the drive's display (0x6061,
    every SYNC on the bus), else the commanded mode (0x6060). (None, None) without either."""
    for name in ("mode_of_operation_display", "mode_of_operation"):
        series = _series(loaded, name)
        if series is None:
            continue
        mode = np.round(state_before(series, t))
        status = _series(loaded, "statusword")
        if status is not None:
            mode = np.where(_disabled(state_before(status, t)), np.nan, mode)
        return mode, name
    return None, None


def prepare(loaded, params: Parameters, max_duration_s: float | None = None) -> ReplayData:
    """Inputs and measured signals of a loaded log on the road signal's (uniform) sample grid."""
    road = _series(loaded, "road_position_m")
    if road is None:
        raise LogFormatError(f"{loaded.path}: no road displacement (road_position_m) to replay")
    t_road = road[0]
    dt = float(np.median(np.diff(t_road)))
    if not dt > 0:
        raise LogFormatError(f"{loaded.path}: road samples have no time step")
    warnings: list[str] = []
    iq = _series(loaded, "iq_A")
    cmd = _series(loaded, "target_torque_Nm")
    t0 = t_road[0]
    t_end = t_road[-1]
    if iq is not None:
        t0, t_end = max(t0, iq[0][0]), min(t_end, iq[0][-1])
    if max_duration_s is not None:
        t_end = min(t_end, t0 + max_duration_s)
    n = int(math.floor((t_end - t0) / dt + 1e-9)) + 1
    if n < 50:
        raise LogFormatError(
            f"{loaded.path}: only {n} samples of road and current overlap (need >= 50)"
        )
    t = t0 + dt * np.arange(n)
    z_r = np.interp(t, *road)
    drive_mode = mode_signal = None
    if iq is not None:
        current, source = np.interp(t, *iq), "measured"
        current = zero_where_disabled(current, t, _series(loaded, "statusword"))
        drive_mode, mode_signal = drive_mode_on_grid(loaded, t)
    elif cmd is not None:
        mode = _series(loaded, "mode_of_operation")
        if mode is not None and np.any(np.abs(mode[1] - 8.0) < 0.5):
            raise LogFormatError(
                f"{loaded.path}: no measured current and position-mode commands: "
                "only torque-mode commands can be replayed without i_q"
            )
        current = current_from_torque_commands(np.interp(t, *cmd), dt, params)
        source = "torque commands"
    else:
        raise LogFormatError(
            f"{loaded.path}: neither a measured current (iq_A) nor torque commands to replay"
        )
    measured = {}
    for name in OUTPUT_NAMES:
        s = _series(loaded, name)
        if s is not None and s[0][0] <= t[0] + dt and s[0][-1] >= t[-1] - dt:
            measured[name] = np.interp(t, *s)
        elif s is not None:
            warnings.append(f"{name}: does not cover the replay window, not used")
    if not measured:
        raise LogFormatError(
            f"{loaded.path}: none of the measured signals {', '.join(OUTPUT_NAMES)} is in the log"
        )
    return ReplayData(
        t - t[0], dt, z_r, current, source, measured, warnings, drive_mode, mode_signal
    )


# --------------------------------------------------------------------------------------------
# Model = plant parameters + sensor corrections
#: The replay's input timing, refined with the declared values: the measured current is linear
#: between its samples, but a drive's current follows each held command within a fraction of
#: the period (a fast current loop), so the sample-linear current lags the real one by up to
#: half a period; the replay's current is advanced by this lead [s].
IQ_LEAD = "input.iq_lead_s"
#: The linkage's curvature (``Parameters.linkage_curvature``: 1 the declared four-bar), refined
#: with the declared values (``effects.REFINEMENT``); a fit holds it here, a model file and the
#: replay as the parameter.
CURVATURE = "model.linkage_curvature"


def _correction(name: str) -> bool:
    return name.startswith(("sensor.", "input.", "model."))


@dataclass(frozen=True)
class Model:
    """Plant parameters, sensor corrections (``sensor.<signal>.<kind>``), the input timing
    (``IQ_LEAD``) and the replay's linkage curvature (``CURVATURE``)."""

    params: Parameters
    sensors: tuple[tuple[str, float], ...] = ()

    def sensor(self, key: str, default: float) -> float:
        return dict(self.sensors).get(key, default)

    def with_values(self, values: Mapping[str, float]) -> "Model":
        plant = {k: v for k, v in values.items() if not _correction(k)}
        sens = dict(self.sensors)
        sens.update({k: float(v) for k, v in values.items() if _correction(k)})
        return Model(
            self.params.with_overrides(plant) if plant else self.params, tuple(sorted(sens.items()))
        )

    def value(self, name: str) -> float:
        if name == CURVATURE:
            return self.sensor(name, self.params.linkage_curvature)
        if _correction(name):
            return self.sensor(name, 1.0 if name.endswith(".gain") else 0.0)
        return float(getattr(self.params, name))


def _inputs(model: Model) -> dict[str, float]:
    """The replay's settings of ``model`` besides its parameters (``Evaluator.plant_outputs``)."""
    return {"lead_s": model.value(IQ_LEAD), "curvature": model.value(CURVATURE)}


def apply_sensors(
    model: Model, time_s: np.ndarray, predicted: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """What each sensor reports for the predicted plant output: y(t - delay) * gain + offset."""
    out = {}
    for name, y in predicted.items():
        d = model.sensor(f"sensor.{name}.delay_s", 0.0)
        if d:
            y = np.interp(time_s - d, time_s, y)
        out[name] = y * model.sensor(f"sensor.{name}.gain", 1.0) + model.sensor(
            f"sensor.{name}.offset", 0.0
        )
    return out


def block_folds(n: int, dt_s: float) -> np.ndarray:
    """Fold (0 or 1) of each of ``n`` samples: contiguous blocks of ``BLOCK_S`` (at least
    ``MIN_BLOCKS`` blocks, none shorter than ``MIN_BLOCK_S``), alternating."""
    span = n * dt_s
    block_s = max(MIN_BLOCK_S, min(BLOCK_S, span / MIN_BLOCKS))
    per = max(1, int(round(block_s / dt_s)))
    return (np.arange(n) // per) % 2


class Evaluator:
    """Replays + normalised residuals of one log for many models (the cost functions of the
    fits)."""

    def __init__(self, data: ReplayData, base: Parameters, substeps: int | None = None):
        self.data = data
        self.channels = tuple(data.measured)
        dt = data.dt_s
        x0 = initial_state(
            base,
            data.road_position_m,
            data.measured.get("suspension_deflection_m"),
            data.measured.get("lss_angle_rad"),
            dt,
        )
        self.replayer = Replayer(
            base,
            ReplayInputs(dt, data.road_position_m, data.iq_A, x0),
            substeps or substeps_for(dt),
        )
        n = data.time_s.size
        i0 = warmup_samples(n, dt)
        self.eval_slice = slice(i0, n)
        self.n_eval = n - i0
        fold = block_folds(self.n_eval, dt)
        rows = np.tile(fold, len(self.channels))
        #: row masks of the residual vector: fold A, fold B
        self.folds = (rows == 0, rows == 1)
        ev = self.eval_slice
        self.scale = {c: rd.rms_about_mean(data.measured[c][ev]) or 1.0 for c in self.channels}
        self._meas = np.concatenate([data.measured[c][ev] / self.scale[c] for c in self.channels])
        self._cache: dict = {}
        defl = data.measured.get("suspension_deflection_m")
        #: the four-bar's mean shifts on this log's motion (see geometric_offset_band)
        self.offset_band = geometric_offset_band(base, None if defl is None else defl[ev])

    def plant_outputs(
        self,
        params: Parameters,
        with_states: bool = False,
        lead_s: float = 0.0,
        curvature: float | None = None,
    ):
        """Predicted outputs (and states) for ``params``, the current advanced by ``lead_s``,
        the linkage's ``curvature`` (None: ``params``')."""
        key = (tuple(sorted(params.as_dict().items())), with_states, lead_s, curvature)
        hit = self._cache.get(key)  # (get/set only: the screening threads share the cache)
        if hit is None:
            t = self.data.time_s
            iq = np.interp(t + lead_s, t, self.data.iq_A) if lead_s else None
            res = self.replayer.run(
                _diff(params, self.replayer.base),
                with_states=with_states,
                iq_A=iq,
                curvature=curvature,
            )
            out, states = res if with_states else (res, None)
            hit = ({name: out[:, OUTPUT_NAMES.index(name)] for name in self.channels}, states)
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = hit
        return hit

    def predict(self, model: Model) -> dict[str, np.ndarray]:
        pred, _ = self.plant_outputs(model.params, **_inputs(model))
        return apply_sensors(model, self.data.time_s, pred)

    def residual_vector(self, pred: Mapping[str, np.ndarray]) -> np.ndarray:
        """Normalised residual (prediction - measurement) / scale over the evaluation window."""
        ev = self.eval_slice
        r = np.concatenate([pred[c][ev] / self.scale[c] for c in self.channels]) - self._meas
        return np.where(np.isfinite(r), r, 10.0)  # a diverged replay is a large residual

    def residual(self, model: Model) -> np.ndarray:
        return self.residual_vector(self.predict(model))

    def errors(self, model: Model) -> dict[str, float]:
        pred = self.predict(model)
        ev = self.eval_slice
        return {c: rd.normalised_rms(self.data.measured[c][ev], pred[c][ev]) for c in self.channels}

    def error(self, model: Model) -> float:
        return rd.mean_error(self.errors(model))

    def effective_samples(self, r: np.ndarray) -> float:
        """Independent samples a residual vector is worth: the sum over channels (Bartlett)."""
        m = self.n_eval
        return float(
            sum(rd.effective_samples(r[i * m : (i + 1) * m]) for i in range(len(self.channels)))
        )


def _diff(p: Parameters, base: Parameters) -> dict[str, float]:
    a, b = p.as_dict(), base.as_dict()
    return {k: v for k, v in a.items() if v != b[k]}


# --------------------------------------------------------------------------------------------
# Free parameters of the fits
@dataclass(frozen=True)
class Free:
    """A fitted quantity: bounds [lower, upper], ``unit`` (the fit's variable is (x - x0)/unit)
    and an optional Gaussian prior (centre, standard deviation) in SI."""

    name: str
    lower: float
    upper: float
    unit: float
    prior_centre: float | None = None
    prior_sd: float | None = None


def refinement_free(declared: Model, dt_s: float, exclude: Sequence[str] = ()) -> list[Free]:
    """The refinement's free values: ``effects.REFINEMENT`` about the declared model, and the
    current's lead within +-half a sample period (prior: 0, sd a quarter period)."""
    out = [
        Free(IQ_LEAD, -0.5 * dt_s, 0.5 * dt_s, 0.25 * dt_s, declared.value(IQ_LEAD), 0.25 * dt_s)
    ]
    for r in REFINEMENT:
        if r.name in exclude:
            continue
        x = declared.value(r.name)
        (lo, hi), sd = _refined_band(r, x)
        out.append(Free(r.name, lo, hi, sd, x, sd))
    return out


def _refined_band(r, x: float) -> tuple[tuple[float, float], float]:
    """([lower, upper], prior sd) of refined value ``r`` about ``x``: the curvature's are its
    band and prior as widths about ``x`` (the same at the declared 1; a declared 0, a straight
    linkage, keeps them), every other value's relative to ``x``."""
    if r.name == CURVATURE:
        return (x - r.band, x + r.band), r.prior
    return r.bounds(x), abs(x) * r.prior


def effect_free(effect: Effect, declared: Model | None = None) -> list[Free]:
    """The effect's parameters (no prior) and their ``COMPANIONS`` about ``declared``."""
    out = [Free(p.name, p.lower, p.upper, p.scale) for p in effect.parameters]
    declared = declared or Model(Parameters())
    for p in effect.parameters:
        for name, lo, hi, sd in COMPANIONS.get(p.name, ()):
            x = declared.value(name)
            out.append(Free(name, lo * x, hi * x, sd * x, x, sd * x))
    return out


def n_fitted(effect: Effect) -> int:
    """Parameters an effect adds to the fit (its own and their ``COMPANIONS``)."""
    return sum(1 + len(COMPANIONS.get(p.name, ())) for p in effect.parameters)


@dataclass
class JointFit:
    model: Model
    sse: float  #: data part of the cost (whole evaluation window)
    cost: float  #: sse + prior terms
    normal: np.ndarray  #: J^T J with the prior terms, in each parameter's ``unit``
    free: list[Free]
    lin: "Linearized"  #: the linearisation about ``model`` (Jacobian of the last iteration)


def fit_joint(
    ev: Evaluator,
    start: Model,
    free: Sequence[Free],
    iterations: int = JOINT_ITERATIONS,
    first: "Linearized | None" = None,
) -> JointFit:
    """Levenberg-Marquardt of ``free`` on the whole evaluation window, prior-weighted:
    cost = sum r^2 + lam sum ((x - centre) / sd)^2 over the parameters with a prior, lam the
    residual variance per effective sample at the current point (:func:`_lambda`, updated after
    each step). Each iteration one finite-difference Jacobian (one replay per plant parameter)
    and one step, damped until the cost drops (a few iterations: it starts from a linearised
    solution). ``first``: a linearisation at or near ``start`` whose Jacobian the first
    iteration takes (a search again about a judged fit starts near it)."""
    free = list(free)
    model = start.with_values(
        {f.name: float(np.clip(start.value(f.name), f.lower, f.upper)) for f in free}
    )
    lin = None

    def prior(m: Model) -> float:
        return sum(
            ((m.value(f.name) - f.prior_centre) / f.prior_sd) ** 2
            for f in free
            if f.prior_sd is not None
        )

    r = ev.residual(model)
    sse = float(r @ r)
    lam = _lambda(sse, ev.effective_samples(r))
    for it in range(iterations):
        lin = Linearized(
            ev, model, free, lam, jac=first.J if it == 0 and first is not None else None
        )
        cols = lin.columns(None)
        cost = sse + lam * prior(model)
        improved = False
        for mu in LM_DAMPING:
            d, _ = lin.solve(r, 2, cols, mu)
            trial = lin.apply(model, cols, d)
            r_t = ev.residual(trial)
            s_t = float(r_t @ r_t)
            c_t = s_t + lam * prior(trial)
            if c_t < cost:
                improved = True
                break
        if not improved:
            break
        gain = (cost - c_t) / cost if cost > 0 else 0.0
        model, sse, r = trial, s_t, r_t
        lam = _lambda(sse, ev.effective_samples(r))
        if gain < JOINT_TOL:
            break
    # about the end point with the last Jacobian (taken one step before it)
    lin = Linearized(ev, model, free, lam, jac=None if lin is None else lin.J)
    normal = lin.G[2] + lam * np.diag(lin.weight)
    return JointFit(model, sse, sse + lam * prior(model), normal, free, lin)


def intervals(fit: JointFit, n_eff: float) -> dict[str, tuple[float, float]]:
    """95 % intervals of the fitted values. Standard deviation: the larger of the statistical
    one, covariance (SSE / n_eff) (J^T J + prior)^-1 (a coloured residual counts n_eff samples,
    not N), and the spread of the two folds' estimates, |x_A - x_B| / 2 (each fold holds half
    the data: var(x_A - x_B) = 4 var(x)), which also sees a model error that differs between
    parts of the log (frequencies of a sweep)."""
    s2 = fit.sse / max(n_eff - len(fit.free), 1.0)
    cov = s2 * np.linalg.pinv(fit.normal)
    steps = getattr(fit.lin, "fold_steps", None) if fit.lin is not None else None
    out = {}
    for i, f in enumerate(fit.free):
        x = fit.model.value(f.name)
        sd = math.sqrt(max(cov[i, i], 0.0))
        if steps:
            sd = max(sd, 0.5 * abs(float(steps[0][i] - steps[1][i])))
        half = Z95 * f.unit * sd
        out[f.name] = (max(f.lower, x - half), min(f.upper, x + half))
    return out


# --------------------------------------------------------------------------------------------
# The linearised refinement (variable projection) and the candidate search
class Linearized:
    """The refinement (and the accepted effects) as a linear least-squares step about a model:
    residual(x + unit*d) ~ r + J d, with the priors as ridge terms. Solved per fold."""

    def __init__(
        self,
        ev: Evaluator,
        model: Model,
        free: Sequence[Free],
        lam: float,
        jac: np.ndarray | None = None,
    ):
        """``jac``: a Jacobian to reuse (taken near ``model``) instead of finite differences."""
        self.ev, self.model, self.free, self.lam = ev, model, list(free), lam
        r0 = ev.residual(model)
        if jac is None:

            def column(f: Free) -> np.ndarray:
                x = model.value(f.name)
                step = JAC_STEP * f.unit
                if x + step > f.upper:
                    step = -step
                rs = ev.residual(model.with_values({f.name: x + step}))
                return (rs - r0) / (step / f.unit)

            cols = _pmap(column, self.free)
            jac = np.column_stack(cols) if cols else np.zeros((r0.size, 0))
        self.J = jac
        x0 = np.array([model.value(f.name) for f in self.free])
        unit = np.array([f.unit for f in self.free])
        self.has_prior = np.array([f.prior_sd is not None for f in self.free], bool)
        # prior on d (in units): centre (x_c - x0)/unit, weight (unit/sd)^2
        self.centre = np.array(
            [
                ((f.prior_centre - x) / f.unit) if f.prior_sd is not None else 0.0
                for f, x in zip(self.free, x0)
            ]
        )
        self.weight = np.array(
            [(f.unit / f.prior_sd) ** 2 if f.prior_sd is not None else 0.0 for f in self.free]
        )
        self.lo = np.array([(f.lower - x) / u for f, x, u in zip(self.free, x0, unit)])
        self.hi = np.array([(f.upper - x) / u for f, x, u in zip(self.free, x0, unit)])
        n = r0.size
        masks = (*ev.folds, np.ones(n, bool))
        self.Jm = [self.J[m] for m in masks]
        self.G = [jm.T @ jm for jm in self.Jm]
        self.frac = [m.sum() / n for m in masks]
        self.masks = masks
        self.names = [f.name for f in self.free]

    def columns(self, exclude: str | None) -> np.ndarray:
        return np.array([i for i, n in enumerate(self.names) if n != exclude], int)

    def solve(
        self, r: np.ndarray, fold: int, cols: np.ndarray, mu: float = 0.0
    ) -> tuple[np.ndarray, float]:
        """Step d on ``cols`` minimising the fold's |r + J d|^2 + lam_f sum w (d - c)^2; its cost.
        ``mu``: Levenberg-Marquardt damping (mu diag(J^T J) added)."""
        rf = r[self.masks[fold]]
        if cols.size == 0:
            return np.zeros(0), float(rf @ rf)
        jf = self.Jm[fold][:, cols]
        lam = self.lam * self.frac[fold]
        w, c = self.weight[cols], self.centre[cols]
        g = self.G[fold][np.ix_(cols, cols)]
        a = g + np.diag(
            lam * w + mu * np.diag(g) + 1e-12 * (1.0 + np.trace(self.G[fold]) / cols.size)
        )
        d = np.linalg.solve(a, -(jf.T @ rf) + lam * w * c)
        d = np.clip(d, self.lo[cols], self.hi[cols])
        res = rf + jf @ d
        return d, float(res @ res + lam * np.sum(w * (d - c) ** 2))

    def cross_validated(self) -> float:
        """Two-fold held-out squared error of a linear step from ``model``: fitted on one
        fold, judged on the other, both ways (every block is judged once)."""
        r = self.ev.residual(self.model)
        cols = self.columns(None)
        ho = 0.0
        self.fold_steps = []
        for fit_fold, judge_fold in ((0, 1), (1, 0)):
            d, _ = self.solve(r, fit_fold, cols)
            self.fold_steps.append(d)
            ho += self.held_out(r, judge_fold, cols, d)
        return ho

    def held_out(self, r: np.ndarray, fold: int, cols: np.ndarray, d: np.ndarray) -> float:
        rh = r[self.masks[fold]]
        if cols.size:
            rh = rh + self.Jm[fold][:, cols] @ d
        return float(rh @ rh)

    def apply(self, model: Model, cols: np.ndarray, d: np.ndarray) -> Model:
        return model.with_values(
            {
                self.names[i]: float(
                    np.clip(
                        self.model.value(self.names[i]) + di * self.free[i].unit,
                        self.free[i].lower,
                        self.free[i].upper,
                    )
                )
                for i, di in zip(cols, d)
            }
        )


@dataclass
class Candidate:
    effect: Effect
    value: float  #: fitted on the whole log (with the linearised refinement)
    model: Model  #: current model with the effect and the linearised refinement step
    score: float  #: relative reduction of the linearised whole-log cost (screening)
    cost: float
    cost_base: float
    rms_reduction: float  #: of the RMS normalised residual [1]
    delta_bic: float
    p_value: float
    outside_band: bool  #: a nominal-parameter candidate: fitted outside the refinement's band
    n_replays: int = 0

    @property
    def accepted(self) -> bool:
        return (
            self.score >= MIN_SCORE
            and self.rms_reduction >= MIN_RMS_REDUCTION
            and self.delta_bic < 0
            and self.p_value < MAX_P_VALUE
            and self.outside_band
        )


def _grid(lo: float, hi: float, current: float) -> list[float]:
    """Where a candidate's cost is first evaluated: its current value and points spread over its
    physical range (dense near a lower bound of 0, geometric over a wide positive range)."""
    if lo == 0.0:
        pts = [lo + (hi - lo) * f for f in (0.01, 0.03, 0.1, 0.3, 0.6)]
    elif lo > 0 and hi / lo >= 20.0:
        pts = [lo * (hi / lo) ** f for f in (0.1, 0.3, 0.5, 0.7, 0.9)]
    else:
        pts = [lo + (hi - lo) * f for f in (0.05, 0.25, 0.5, 0.75, 0.95)]
    return sorted(set([float(np.clip(current, lo, hi))] + pts))


def f_test(sse_base: float, sse_new: float, added: int, n_free: int, n_eff: float) -> float:
    """p-value of F = ((SSE0 - SSE1)/k) / (SSE1/(n_eff - n_free)) (1 when nothing improved)."""
    from scipy.stats import f as f_dist

    dof = n_eff - n_free
    if sse_new >= sse_base or dof <= 0 or sse_new <= 0:
        return 1.0 if sse_new >= sse_base else 0.0
    stat = ((sse_base - sse_new) / added) / (sse_new / dof)
    return float(f_dist.sf(stat, added, dof))


def search(lin: Linearized, effect: Effect, n_eff: float, declared: Model) -> Candidate:
    """Screen one candidate: its parameter by grid + bounded Brent on the whole log, the
    refinement (and accepted effects) as the linear step of ``lin`` at every trial value. The
    score is the relative reduction of that linearised cost (in-sample: only for ranking)."""
    from scipy.optimize import minimize_scalar

    ev, base = lin.ev, lin.model
    (par,) = effect.parameters
    name = par.name
    cols = lin.columns(name)
    n_before = ev.replayer.n_replays
    if effect.kind == SENSOR:
        plant_pred, _ = ev.plant_outputs(base.params, **_inputs(base))

        def resid(v):
            return ev.residual_vector(
                apply_sensors(base.with_values({name: v}), ev.data.time_s, plant_pred)
            )
    else:

        def resid(v):
            return ev.residual(base.with_values({name: v}))

    def cost(v):
        return lin.solve(resid(float(v)), 2, cols)[1]

    x_cur = base.value(name)
    grid = _grid(par.lower, par.upper, x_cur)
    costs = [cost(v) for v in grid]
    c_base = costs[grid.index(float(np.clip(x_cur, par.lower, par.upper)))]
    k = int(np.argmin(costs))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    best_v, best_c = grid[k], costs[k]
    if b > a:
        r = minimize_scalar(
            cost,
            bounds=(a, b),
            method="bounded",
            options={"maxiter": BRENT_ITER, "xatol": 1e-3 * par.scale},
        )
        if r.fun < best_c:
            best_v, best_c = float(r.x), float(r.fun)
    n_rows = lin.J.shape[0]
    score = 1.0 - best_c / c_base if c_base > 0 else 0.0
    rms_red = math.sqrt(c_base / n_rows) - math.sqrt(best_c / n_rows)
    dbic = n_eff * math.log(max(best_c, 1e-300) / max(c_base, 1e-300)) + math.log(n_eff)
    p = f_test(c_base, best_c, 1, cols.size + 1, n_eff)
    d, _ = lin.solve(resid(best_v), 2, cols)
    model = lin.apply(base.with_values({name: best_v}), cols, d)
    return Candidate(
        effect,
        best_v,
        model,
        float(score),
        best_c,
        c_base,
        float(rms_red),
        float(dbic),
        p,
        _outside_band(effect, best_v, declared, ev.offset_band),
        ev.replayer.n_replays - n_before,
    )


# --------------------------------------------------------------------------------------------
# The workflow
@dataclass
class ResidualResult:
    error_before: float
    error_after: float
    findings: list[dict]
    signals: dict[str, dict[str, float]]
    declared: Model
    final: Model
    refinement: dict[str, float]
    candidates: list[dict]  #: every candidate of every round: effect, round, score, ... accepted
    diagnostics_before: dict
    diagnostics_after: dict
    data: ReplayData
    wall_time_s: float
    n_replays: int
    log_path: str = ""

    def as_json(self) -> dict:
        """The ``--json`` document: these four keys (the CLI adds ``low_confidence``); NaN: null."""
        return jsondoc.finite(
            {
                "error_before": self.error_before,
                "error_after": self.error_after,
                "findings": self.findings,
                "signals": self.signals,
            }
        )


def _lambda(sse: float, n_eff: float) -> float:
    """Weight of the priors: the residual variance per effective sample (SSE / n_eff), so that
    the data count n_eff independent samples against a prior of one standard deviation."""
    return sse / max(n_eff, 1.0)


def _free_with(
    ref_free: Sequence[Free], effects: Sequence[Effect], declared: Model | None = None
) -> list[Free]:
    """The refinement and the effects' parameters (an effect on a refined value replaces its
    refinement entry: bounds of the effect, no prior)."""
    own = [f for e in effects for f in effect_free(e, declared)]
    names = {f.name for f in own}
    return [f for f in ref_free if f.name not in names] + own


@dataclass
class Judged:
    """A screened candidate refitted with the refinement (nonlinear) and judged by two-fold
    cross-validation of a linear step about that fit, against the base model's."""

    effect: Effect
    fit: JointFit
    value: float
    screen_score: float
    score: float
    held_out: float
    rms_reduction: float
    delta_bic: float
    p_value: float
    outside_band: bool
    #: the refinement had pushed this candidate's (refined) value to the edge of its band
    saturated: bool = False
    #: |value - declared value| and the two folds' estimates of the value (the linear steps
    #: about the fit, each fitted on one fold), in the parameter's unit
    departure: float = 0.0
    folds: tuple[float, float] = (0.0, 0.0)

    @property
    def reproducible(self) -> bool:
        """Both folds give the value's departure from the declared one within
        ``FOLD_AGREEMENT`` of it (a value of no departure is no effect)."""
        spread = abs(self.folds[0] - self.folds[1])
        return self.departure > 0 and spread <= FOLD_AGREEMENT * self.departure

    @property
    def accepted(self) -> bool:
        tests = (
            self.delta_bic < 0
            and self.p_value < MAX_P_VALUE
            and self.outside_band
            and self.reproducible
        )
        if self.saturated:  # the band is already known too narrow: better held-out is enough
            return tests and self.score > 0 and self.rms_reduction > 0
        return tests and self.score >= MIN_SCORE and self.rms_reduction >= MIN_RMS_REDUCTION


def _saturated(model: Model, declared: Model) -> set[str]:
    """Refined values within ``SATURATION`` of their band's edge (relative)."""
    out = set()
    for r in REFINEMENT:
        x0 = declared.value(r.name)
        if not x0:
            continue
        (lo, hi), _ = _refined_band(r, x0)
        x = model.value(r.name)
        if min(x - lo, hi - x) < SATURATION * abs(x0):
            out.add(r.name)
    return out


def _ambiguous(best: "Judged", other: "Judged") -> bool:
    """Two candidates explain the residual equally well: held-out squared errors within
    ``AMBIGUITY`` of each other and the other's gain at least 1 - ``AMBIGUITY`` x the best's
    (so two that both gain little over the base are not "equal" for it)."""
    return (
        other.held_out <= best.held_out * (1.0 + AMBIGUITY)
        and best.score > 0
        and other.score >= (1.0 - AMBIGUITY) * best.score
    )


def geometric_offset_band(params: Parameters, deflection_m: np.ndarray | None) -> dict[str, float]:
    """|mean shift| [m, rad] of the deflection and LSS angle that the four-bar's quadratic terms
    give about the static equilibrium, against a suspension linear in the deflection, for a
    motion of the variance of ``deflection_m``: strut force along the deflection k1 x + k2 x^2,
    rocker angle a1 x + a2 x^2, so the mean deflection moves by (k2/k1) <x^2>, the LSS angle by
    a1 (k2/k1) <x^2> - a2 <x^2>."""
    from drake_systems.geometry import Geometry
    from drake_systems.replay import rig_model

    g, rig = Geometry(params), rig_model(params)
    x = np.linspace(-0.04, 0.04, 41)
    th = np.arcsin(x / params.wishbone_length_m)
    l_sd = np.array([float(g.kinematics(t).strut_length) for t in th])
    force = params.strut_stiffness_N_per_m * (l_sd - g.strut_free_length_m()) * np.gradient(l_sd, x)
    _, k2, k1, _ = np.polyfit(x, force, 3)
    _, a2, a1, _ = np.polyfit(x, [float(rig.rocker_poly.value(t)) for t in th], 3)
    var = float(np.var(deflection_m)) if deflection_m is not None else 0.0
    shift = k2 / k1 * var
    return {
        "suspension_deflection_m": abs(shift),
        "lss_angle_rad": abs(a1 * shift - a2 * var),
    }


def _outside_band(
    effect: Effect, value: float, declared: Model, offset_band: Mapping[str, float] | None = None
) -> bool:
    """Whether a plant candidate on a declared non-zero value is outside what nominal mismatch
    explains (the refinement's band, or NOMINAL_BAND); a deflection or LSS-angle offset beyond
    GEOMETRY_OFFSET_MARGIN x ``offset_band``; other candidates always are."""
    (par,) = effect.parameters
    if effect.name == "sensor_offset" and offset_band and effect.channel in offset_band:
        return abs(value) > GEOMETRY_OFFSET_MARGIN * offset_band[effect.channel]
    x_decl = declared.value(par.name)
    if effect.kind != PLANT or x_decl == 0.0:
        return True
    band = next((r.band for r in REFINEMENT if r.name == par.name), NOMINAL_BAND)
    return abs(value / x_decl - 1.0) > band


def judge(
    ev: Evaluator,
    cand: Candidate,
    base: JointFit,
    ho_base: float,
    free: Sequence[Free],
    n_eff: float,
    declared: Model,
    saturated: set[str] = frozenset(),
    search_again: bool = True,
    start: JointFit | None = None,
) -> Judged:
    """The nonlinear joint fit of a screened candidate (from its linearised solution; from the
    base too when that one ends above the base), searched again about itself if
    ``search_again``, and its cross-validated score against the base. ``start``: that candidate's
    fit already made (a judged candidate's ``fit``), continued from."""
    (par,) = cand.effect.parameters
    cfree = _free_with(free, [cand.effect], declared)
    if start is not None:
        jf = start
    else:
        jf = fit_joint(ev, cand.model, cfree, iterations=JUDGE_ITERATIONS)
        if jf.sse > base.sse:
            # the candidate's model nests the base (its parameter free at the base's value): a
            # fit ending above the base's SSE has not converged from the linearised start; from
            # the base
            alt = fit_joint(ev, base.model, cfree, iterations=JUDGE_ITERATIONS)
            if alt.cost < jf.cost:
                jf = alt
    for _ in range(JUDGE_RESCREENS if search_again else 0):
        # a few iterations from a start far from the declared model stop short: the search
        # again with the refinement linearised about the judged fit, then a fit from there
        again = search(jf.lin, cand.effect, n_eff, declared)
        moved = abs(again.value - jf.model.value(par.name)) > 1e-3 * par.scale
        if again.score < JOINT_TOL or not moved:
            break
        alt = fit_joint(ev, again.model, cfree, iterations=JUDGE_ITERATIONS, first=jf.lin)
        if not alt.cost < jf.cost:
            break
        jf = alt
    ho = jf.lin.cross_validated()
    i = [f.name for f in jf.free].index(par.name)
    folds = tuple(
        jf.model.value(par.name) + jf.free[i].unit * float(d[i]) for d in jf.lin.fold_steps
    )
    n_rows = jf.lin.J.shape[0]
    value = jf.model.value(par.name)
    score = 1.0 - ho / ho_base if ho_base > 0 else 0.0
    rms_red = math.sqrt(ho_base / n_rows) - math.sqrt(ho / n_rows)
    k = n_fitted(cand.effect)
    dbic = n_eff * math.log(max(jf.sse, 1e-300) / max(base.sse, 1e-300)) + k * math.log(n_eff)
    p = f_test(base.sse, jf.sse, k, len(jf.free), n_eff)
    return Judged(
        cand.effect,
        jf,
        value,
        cand.score,
        float(score),
        ho,
        float(rms_red),
        float(dbic),
        p,
        _outside_band(cand.effect, value, declared, ev.offset_band),
        par.name in saturated,
        abs(value - declared.value(par.name)),
        folds,
    )


def to_judge(
    ranked: Sequence[Candidate], saturated: set[str], n: int, min_screen: float = JUDGE_MIN_SCREEN
) -> list[Candidate]:
    """The screened candidates (best first) worth a nonlinear fit: the best ``n`` of those with
    a positive screening score that reaches ``min_screen`` or is on a value whose band could
    not hold it (``saturated``)."""
    keep = [
        c
        for c in ranked
        if c.score > 0 and (c.score >= min_screen or c.effect.parameters[0].name in saturated)
    ]
    return keep[:n]


def find_effects(
    data: ReplayData,
    declared: Model | None = None,
    candidates: Sequence[str] | None = None,
    substeps: int | None = None,
    max_effects: int = MAX_EFFECTS,
    progress: Callable[[str], None] | None = None,
) -> ResidualResult:
    """The whole workflow on prepared data (see the module docstring and docs/residual.md)."""
    t_start = time.perf_counter()
    declared = declared or Model(Parameters())
    say = progress or (lambda msg: None)
    ev = Evaluator(data, declared.params, substeps)
    effects = resolve_candidates(candidates, ev.channels, ev.scale)
    for e in effects:
        if len(e.parameters) != 1:
            raise ValueError(f"candidate {e.label}: one parameter per effect expected")
    say(
        "candidates fitted and judged on the whole log "
        f"({ev.n_eval * data.dt_s:.1f} s after the warm-up, two folds of interleaved blocks)"
    )

    err_declared = ev.errors(declared)
    e_decl = rd.mean_error(err_declared)
    r_decl = ev.residual(declared)
    n_eff = ev.effective_samples(r_decl)
    ref_free = refinement_free(declared, data.dt_s)
    lam = _lambda(float(r_decl @ r_decl), n_eff)
    # the declared model linearised: the anchor of the first round's screening
    anchor = Linearized(ev, declared, ref_free, lam)
    refined = fit_joint(ev, declared, ref_free, first=anchor)
    e_ref = ev.error(refined.model)
    # never worse: the refinement is kept only if it lowers the whole-log error
    if e_ref < e_decl:
        base, e_cur = refined, e_ref
    else:
        base, e_cur = fit_joint(ev, declared, ref_free, iterations=0), e_decl
    anchor.lam = base.lin.lam  # the screening's priors weighted as at the refined fit
    say(
        f"declared error {e_decl:.4f}; refined -> {e_ref:.4f}"
        + ("" if e_ref < e_decl else " (not kept)")
        + f" ({ev.replayer.n_replays} replays)"
    )

    accepted: list[Effect] = []
    findings: list[dict] = []
    rows: list[dict] = []
    round1: list[str] = []
    for round_no in range(1, max_effects + 1):
        free = _free_with(ref_free, accepted, declared)
        ho_base = base.lin.cross_validated()
        saturated = _saturated(base.model, declared) - {a.parameters[0].name for a in accepted}
        if saturated:
            say(f"refinement at the edge of its band: {', '.join(sorted(saturated))}")
        todo = [
            eff
            for eff in effects
            if not any(a.label == eff.label for a in accepted)
            and (round_no == 1 or eff.label in round1[: ROUND2_SCREENED + len(accepted)])
        ]
        screened = _pmap(lambda eff: search(anchor, eff, n_eff, declared), todo)
        for cand in screened:
            say(
                f"round {round_no}: {cand.effect.label:<45s} screen {cand.score:+.3f}  "
                f"value {cand.value:.6g}"
            )
        ranked = sorted(screened, key=lambda c: c.score, reverse=True)
        if round_no == 1:
            round1 = [c.effect.label for c in ranked]
        top = (
            to_judge(ranked, saturated, JUDGED)
            if round_no == 1
            else to_judge(ranked, saturated, JUDGED_ROUND2, min_screen=0.0)
        )
        # one candidate at a time, each Jacobian's columns on the threads (three fits on two
        # threads would leave one alone at the end)
        judged = [
            judge(ev, c, base, ho_base, free, n_eff, declared, saturated, search_again=False)
            for c in top
        ]
        # the search again for the best judged and any within AMBIGUITY of its score: what is
        # chosen, and what it could be ambiguous with, converged; the others rank behind
        lead = max((j.score for j in judged), default=0.0)
        judged = [
            judge(ev, c, base, ho_base, free, n_eff, declared, saturated, start=j.fit)
            if j.score >= lead - AMBIGUITY * abs(lead)
            else j
            for c, j in zip(top, judged)
        ]
        for cand, j in zip(top, judged):
            say(
                f"round {round_no}: {cand.effect.label:<45s} score {j.score:+.3f}  "
                f"dRMS {j.rms_reduction:+.4f}  "
                f"dBIC {j.delta_bic:+.1f}  p {j.p_value:.2g}  value {j.value:.6g}"
                f"  folds {j.folds[0]:.4g} / {j.folds[1]:.4g}"
                + ("" if j.outside_band else "  (within the nominal band)")
                + ("" if j.reproducible else "  (the folds disagree)")
            )
        judged.sort(key=lambda j: j.score, reverse=True)
        for c in ranked:
            j = next((j for j in judged if j.effect is c.effect), None)
            rows.append(
                {
                    "round": round_no,
                    "effect": c.effect.label,
                    "screen_score": c.score,
                    "score": j.score if j else c.score,
                    "rms_reduction": j.rms_reduction if j else c.rms_reduction,
                    "delta_bic": j.delta_bic if j else c.delta_bic,
                    "p_value": j.p_value if j else c.p_value,
                    "parameters": {c.effect.parameters[0].name: j.value if j else c.value},
                    "outside_band": j.outside_band if j else c.outside_band,
                    "saturated": bool(j.saturated) if j else False,
                    "accepted": False,
                }
            )
        chosen = None
        for j in [j for j in judged if j.accepted]:
            e_new = ev.error(j.fit.model)
            if e_new < e_cur:  # never worse: the whole-log error must drop
                chosen = (j, e_new)
                break
            say(f"{j.effect.label}: whole-log error {e_new:.4f} not below {e_cur:.4f}, not kept")
        if chosen is None:
            break
        j, e_new = chosen
        next(r for r in rows if r["round"] == round_no and r["effect"] == j.effect.label)[
            "accepted"
        ] = True
        accepted.append(j.effect)
        base, e_cur = j.fit, e_new
        anchor = j.fit.lin
        others = [o for o in judged if o is not j]
        if others:
            ru = {
                "effect": others[0].effect.name,
                "parameters": {others[0].effect.parameters[0].name: others[0].value},
                "score": others[0].score,
            }
            ambiguous = _ambiguous(j, others[0])
        else:
            rest = [c for c in ranked if c.effect is not j.effect]
            ru = (
                None
                if not rest
                else {
                    "effect": rest[0].effect.name,
                    "parameters": {rest[0].effect.parameters[0].name: rest[0].value},
                    "score": rest[0].score,
                }
            )
            ambiguous = False
        if ru is not None and others and others[0].effect.channel:
            ru["channel"] = others[0].effect.channel
        finding = {
            "effect": j.effect.name,
            "parameters": {},
            "error_after": e_new,
            "score": j.score,
            "runner_up": ru,
            "ambiguous": bool(ambiguous),
        }
        if j.effect.channel is not None:
            finding["channel"] = j.effect.channel
        findings.append(finding)
        say(
            f"accepted {j.effect.label}: error {e_new:.4f}"
            + (f" (ambiguous with {ru['effect']})" if ambiguous else "")
        )
    if accepted:
        # the judged fit stopped after JUDGE_ITERATIONS: the accepted model converged, kept only
        # if it lowers the whole-log error
        conv = fit_joint(ev, base.model, _free_with(ref_free, accepted, declared))
        e_conv = ev.error(conv.model)
        if e_conv < e_cur:
            base, e_cur = conv, e_conv
            findings[-1]["error_after"] = e_conv
    final = base.model
    # the findings' parameters are those of the final joint model, with their intervals
    if findings:
        ci = intervals(base, ev.effective_samples(ev.residual(final)))
        for fnd, eff in zip(findings, accepted):
            fnd["parameters"] = {p.name: final.value(p.name) for p in eff.parameters}
            fnd["interval"] = {p.name: list(ci[p.name]) for p in eff.parameters}
    err_after = ev.errors(final)
    refinement = {f.name: final.value(f.name) for f in ref_free}
    signals = {
        c: {"error_before": err_declared[c], "error_after": err_after[c]} for c in ev.channels
    }

    sl = ev.eval_slice
    t = data.time_s[sl]
    meas = {c: data.measured[c][sl] for c in ev.channels}
    diag_before = rd.diagnose(
        t, meas, {c: v[sl] for c, v in ev.predict(declared).items()}, _regressors(ev, declared)
    )
    diag_after = rd.diagnose(
        t, meas, {c: v[sl] for c, v in ev.predict(final).items()}, _regressors(ev, final)
    )
    return ResidualResult(
        error_before=e_decl,
        error_after=rd.mean_error(err_after),
        findings=findings,
        signals=signals,
        declared=declared,
        final=final,
        refinement=refinement,
        candidates=rows,
        diagnostics_before=diag_before,
        diagnostics_after=diag_after,
        data=data,
        wall_time_s=time.perf_counter() - t_start,
        n_replays=ev.replayer.n_replays,
    )


def _regressors(ev: Evaluator, model: Model) -> dict[str, np.ndarray]:
    """Inputs and model states on the evaluation window, for the cross-correlations."""
    _, states = ev.plant_outputs(model.params, with_states=True, **_inputs(model))
    sl = ev.eval_slice
    regs = {"road_position_m": ev.data.road_position_m[sl], "iq_A": ev.data.iq_A[sl]}
    for name in ("zdot_s", "thetadot_lw", "omega_lss"):
        regs[f"state:{name}"] = states[sl, STATE_NAMES.index(name)]
    return regs


# --------------------------------------------------------------------------------------------
# Files
def load_model_file(path: str | os.PathLike) -> Model:
    """A ``--save-model`` file (or any ``pals simulate --model`` file): parameters + sensors."""
    from analysis.parameters import load_parameter_file

    values = load_parameter_file(path)  # an older file's curvature under "sensors" included
    doc = json.loads(Path(path).read_text())
    sensors = doc.get("sensors", {}) if isinstance(doc, dict) else {}
    if not isinstance(sensors, dict) or not all(
        isinstance(v, (int, float)) for v in sensors.values()
    ):
        raise ConfigError(f'{path}: "sensors" must be an object of numbers')
    return Model(
        Parameters().with_overrides(values),
        tuple(sorted((k, float(v)) for k, v in sensors.items() if k != CURVATURE)),
    )


def save_model_file(result: ResidualResult, path: str | os.PathLike) -> Path:
    """Write the found model: ``{"parameters": {name: value}}`` (read by ``pals simulate --model``;
    only the values that differ from the declared defaults, the linkage's curvature too) and
    ``"sensors"`` (``pals residual --model``)."""
    default = Parameters().as_dict()
    final = result.final.params.with_overrides({"linkage_curvature": result.final.value(CURVATURE)})
    params = {k: v for k, v in final.as_dict().items() if v != default[k]}
    doc = jsondoc.finite(
        {
            "source": "pals residual",
            "log": result.log_path,
            "parameters": params,
            "sensors": {k: v for k, v in result.final.sensors if k != CURVATURE},
            "findings": result.findings,
            "error_before": result.error_before,
            "error_after": result.error_after,
        }
    )
    out = Path(path)
    tmp = out.with_name(out.name + ".partial")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, out)
    return out


def residual_of(
    loaded,
    *,
    declared: Model | None = None,
    candidates: Sequence[str] | None = None,
    substeps: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> ResidualResult:
    """:func:`find_effects` on a loaded log (``can_bridge.logfiles.load_log``: the caller loads
    it, this layer reads no files but model files) from ``declared`` (default: the declared
    model; :func:`load_model_file` reads a ``--model`` file)."""
    declared = declared or Model(Parameters())
    data = prepare(loaded, declared.params)
    data.warnings = list(loaded.warnings) + data.warnings
    result = find_effects(data, declared, candidates, substeps=substeps, progress=progress)
    result.log_path = os.fspath(loaded.path)
    return result
