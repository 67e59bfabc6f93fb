"""``pals residual``: replay a log, find the effect the model misses, add it, error before/after.

Workflow (:func:`find_effects`):

1. **Replay** (``drake_systems.replay``): the log's road displacement and measured current (or
   its torque commands through the drive's torque path) drive the model from a state estimated
   from the first samples; a warm-up window (``WARMUP``) is discarded so that the estimate's
   error has decayed.
2. **Residual** (``analysis.residual``): normalised RMS per measured signal; the error is their
   average.
3. **Refinement**: the declared strut (k_SD, c_SD, ``effects.REFINEMENT``) is fitted first and
   with every plant candidate, so that a few % of nominal mismatch is not taken for an effect.
4. **Trace**: every candidate (``drake_systems.effects``) is fitted by ``scipy.optimize.
   least_squares`` (trf, physical bounds) on the *fit window* (the first ``FIT_FRACTION`` after
   the warm-up) and judged on the *held-out window* (the rest): its score is the relative
   reduction of the held-out sum of squared normalised residuals. An effect is accepted when its
   score is at least ``MIN_SCORE``, the held-out RMS drops by ``MIN_RMS_REDUCTION``, its BIC
   improves (n_eff ln(SSE ratio) + k ln n_eff < 0) and the nested F-test gives p < ``MAX_P_VALUE``,
   n_eff being the effective number of independent residual samples (``residual.effective_samples``). Greedy: after the best effect
   is accepted, every remaining candidate is fitted again on top of it for a second one.

Sensor candidates act on the predicted outputs only: they are fitted with the plant held, which
needs no replay.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from analysis import residual as rd
from analysis.errors import ConfigError, LogFormatError
from analysis.schema import TIME
from drake_systems.effects import PLANT, REFINEMENT, SENSOR, Effect, EffectParameter, resolve_candidates
from drake_systems.parameters import Parameters
from drake_systems.replay import (
    OUTPUT_NAMES, STATE_NAMES, Replayer, ReplayInputs, current_from_torque_commands, initial_state,
    substeps_for,
)

log = logging.getLogger(__name__)

WARMUP_S, WARMUP_FRACTION = 1.0, 0.15  #: discarded: min(1 s, 15 % of the log)
FIT_FRACTION = 0.7  #: of the post-warm-up samples used for fitting; the rest is held out
MIN_SCORE = 0.10  #: minimum relative reduction of the held-out squared error for an effect
#: ... and minimum absolute reduction of the held-out RMS of the normalised residual [1]: below
#: 1 % of the signals' RMS an "effect" is indistinguishable from the replay's own floor
#: (measurement noise, quantization, and inputs known only at the 200 Hz samples: with a 0.03 rad
#: backlash the true parameters leave 0.7 % and a 7 N "rail friction" trims 0.75 % of it).
MIN_RMS_REDUCTION = 0.01
#: Significance of the added parameters (nested-model F-test on the fit window with the effective
#: number of independent residual samples, so a coloured residual does not count every sample).
MAX_P_VALUE = 0.01
MAX_EFFECTS = 2
#: Candidates are fitted and scored on at most this much log after the warm-up [s] (70 % fit,
#: 30 % held out): 20 s at 200 Hz hold many periods of every rig mode, and a 50 s log then
#: fits in the benchmark's 2 minutes. The errors reported are over the whole log.
SEARCH_MAX_S = 20.0
MAX_NFEV = 40
#: relative tolerances of the fits: 1e-5 of the cost or the scaled parameters is far below what
#: the held-out score can resolve (scipy's 1e-8 default costs twice the replays)
FIT_TOL = 1e-5
#: forward-difference step of the fits [scale units of each parameter], the same everywhere
#: (see ``fit``: the solver's variables are offset by Z_OFFSET so scipy's relative step is this)
FD_STEP = 1e-3
Z_OFFSET = 10.0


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


def _series(loaded, name):
    df = loaded.signal(name)
    if df is None:
        return None
    t, v = df[TIME].to_numpy(float), df[name].to_numpy(float)
    ok = np.isfinite(t) & np.isfinite(v)
    return (t[ok], v[ok]) if ok.sum() >= 2 else None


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
        raise LogFormatError(f"{loaded.path}: only {n} samples of road and current overlap (need >= 50)")
    t = t0 + dt * np.arange(n)
    z_r = np.interp(t, *road)
    if iq is not None:
        current, source = np.interp(t, *iq), "measured"
    elif cmd is not None:
        mode = _series(loaded, "mode_of_operation")
        if mode is not None and np.any(np.abs(mode[1] - 8.0) < 0.5):
            raise LogFormatError(f"{loaded.path}: no measured current and position-mode commands: "
                                 "only torque-mode commands can be replayed without i_q")
        current = current_from_torque_commands(np.interp(t, *cmd), dt, params)
        source = "torque commands"
    else:
        raise LogFormatError(f"{loaded.path}: neither a measured current (iq_A) nor torque commands to replay")
    measured = {}
    for name in OUTPUT_NAMES:
        s = _series(loaded, name)
        if s is not None and s[0][0] <= t[0] + dt and s[0][-1] >= t[-1] - dt:
            measured[name] = np.interp(t, *s)
        elif s is not None:
            warnings.append(f"{name}: does not cover the replay window, not used")
    if not measured:
        raise LogFormatError(f"{loaded.path}: none of the measured signals {', '.join(OUTPUT_NAMES)} is in the log")
    return ReplayData(t - t[0], dt, z_r, current, source, measured, warnings)


# --------------------------------------------------------------------------------------------
# Model = plant parameters + sensor corrections
@dataclass(frozen=True)
class Model:
    params: Parameters
    sensors: tuple[tuple[str, float], ...] = ()

    def sensor(self, key: str, default: float) -> float:
        return dict(self.sensors).get(key, default)

    def with_values(self, values: Mapping[str, float]) -> "Model":
        plant = {k: v for k, v in values.items() if not k.startswith("sensor.")}
        sens = dict(self.sensors)
        sens.update({k: float(v) for k, v in values.items() if k.startswith("sensor.")})
        return Model(self.params.with_overrides(plant) if plant else self.params, tuple(sorted(sens.items())))

    def value(self, name: str) -> float:
        if name.startswith("sensor."):
            return self.sensor(name, 1.0 if name.endswith(".gain") else 0.0)
        return float(getattr(self.params, name))


def apply_sensors(model: Model, time_s: np.ndarray, predicted: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """What each sensor reports for the predicted plant output: y(t - delay) * gain + offset."""
    out = {}
    for name, y in predicted.items():
        d = model.sensor(f"sensor.{name}.delay_s", 0.0)
        if d:
            y = np.interp(time_s - d, time_s, y)
        out[name] = y * model.sensor(f"sensor.{name}.gain", 1.0) + model.sensor(f"sensor.{name}.offset", 0.0)
    return out


class Evaluator:
    """Replays + residuals of one log for many models (the cost functions of the fits)."""

    def __init__(self, data: ReplayData, base: Parameters, substeps: int | None = None):
        self.data = data
        self.channels = tuple(data.measured)
        dt = data.dt_s
        x0 = initial_state(base, data.road_position_m, data.measured.get("suspension_deflection_m"),
                           data.measured.get("lss_angle_rad"), dt)
        self.replayer = Replayer(base, ReplayInputs(dt, data.road_position_m, data.iq_A, x0),
                                 substeps or substeps_for(dt))
        n = data.time_s.size
        i0 = int(min(round(WARMUP_S / dt), round(WARMUP_FRACTION * n)))
        i1 = i0 + int(round(FIT_FRACTION * (n - i0)))
        self.eval_slice, self.fit_slice, self.held_slice = slice(i0, n), slice(i0, i1), slice(i1, n)
        ev = self.eval_slice
        self.scale = {c: rd.rms_about_mean(data.measured[c][ev]) or 1.0 for c in self.channels}
        self._cache: dict = {}

    def plant_outputs(self, params: Parameters, with_states: bool = False):
        key = (tuple(sorted(params.as_dict().items())), with_states)
        if key not in self._cache:
            if len(self._cache) > 64:
                self._cache.clear()
            res = self.replayer.run(_diff(params, self.replayer.base), with_states=with_states)
            out, states = res if with_states else (res, None)
            pred = {name: out[:, OUTPUT_NAMES.index(name)] for name in self.channels}
            self._cache[key] = (pred, states)
        return self._cache[key]

    def predict(self, model: Model) -> dict[str, np.ndarray]:
        pred, _ = self.plant_outputs(model.params)
        return apply_sensors(model, self.data.time_s, pred)

    def residual_vector(self, pred: Mapping[str, np.ndarray], sl: slice) -> np.ndarray:
        parts = []
        for c in self.channels:
            r = (pred[c][sl] - self.data.measured[c][sl]) / self.scale[c]
            parts.append(np.where(np.isfinite(r), r, 10.0))  # a diverged replay is a large residual
        return np.concatenate(parts)

    def errors(self, model: Model) -> dict[str, float]:
        pred = self.predict(model)
        ev = self.eval_slice
        return {c: rd.normalised_rms(self.data.measured[c][ev], pred[c][ev]) for c in self.channels}

    def sse(self, model: Model, sl: slice) -> float:
        r = self.residual_vector(self.predict(model), sl)
        return float(np.dot(r, r))


def _diff(p: Parameters, base: Parameters) -> dict[str, float]:
    a, b = p.as_dict(), base.as_dict()
    return {k: v for k, v in a.items() if v != b[k]}


# --------------------------------------------------------------------------------------------
# Fitting
@dataclass
class Fit:
    effect: Effect | None
    model: Model
    values: dict[str, float]  #: the effect's own fitted parameters
    sse_fit: float
    sse_held: float
    n_free: int
    nfev: int


def fit(ev: Evaluator, start: Model, free: Sequence[EffectParameter], effect: Effect | None = None) -> Fit:
    """Least squares over ``free`` (scaled: z = (x - x_start)/scale), bounds from the effect."""
    from scipy.optimize import least_squares

    names = [f.name for f in free]
    x_start = np.array([f.initial if f.initial is not None else start.value(f.name) for f in free], float)
    lo = np.array([f.lower for f in free])
    hi = np.array([f.upper for f in free])
    x_start = np.clip(x_start, lo, hi)
    scale = np.array([f.scale for f in free])
    plant_free = any(not n.startswith("sensor.") for n in names)
    sl = ev.fit_slice

    # The solver works on y = z + Z_OFFSET: scipy's relative diff_step is a fraction of |y|, and
    # at y = 0 (every fit starts at z = 0) it falls back to sqrt(eps) = 1.5e-8 of a scale unit,
    # a step that friction, backlash and quantized data answer with noise or nothing. With the
    # offset the step is FD_STEP scale units wherever the fit goes (|z| << Z_OFFSET).
    def model_of(y):
        x = np.clip(x_start + (y - Z_OFFSET) * scale, lo, hi)
        return start.with_values(dict(zip(names, x.tolist())))

    if plant_free:
        def fun(y):
            return ev.residual_vector(ev.predict(model_of(y)), sl)
    else:  # sensors only: the plant prediction is fixed
        plant_pred, _ = ev.plant_outputs(start.params)

        def fun(y):
            return ev.residual_vector(apply_sensors(model_of(y), ev.data.time_s, plant_pred), sl)

    # trf's Coleman-Li scaling shrinks steps to the distance from a bound, so a start exactly on
    # a bound (a friction of 0) would never leave it: start half a scale unit inside.
    z0 = np.zeros(len(free))
    z0[x_start <= lo] = np.minimum(0.5, 0.5 * (hi - lo)[x_start <= lo] / scale[x_start <= lo])
    z0[x_start >= hi] = -np.minimum(0.5, 0.5 * (hi - lo)[x_start >= hi] / scale[x_start >= hi])
    res = least_squares(fun, z0 + Z_OFFSET, bounds=((lo - x_start) / scale + Z_OFFSET, (hi - x_start) / scale + Z_OFFSET),
                        method="trf", diff_step=FD_STEP / Z_OFFSET, x_scale=1.0, max_nfev=MAX_NFEV * len(free),
                        ftol=FIT_TOL, xtol=FIT_TOL, gtol=FIT_TOL)
    model = model_of(res.x)
    values = {n: model.value(n) for n in (f.name for f in (effect.parameters if effect else ()))}
    return Fit(effect, model, values, float(2 * res.cost), ev.sse(model, ev.held_slice), len(free), int(res.nfev))


@dataclass
class Candidate:
    fit: Fit
    score: float  #: relative reduction of the held-out squared error
    delta_bic: float
    rms_reduction: float  #: reduction of the held-out RMS normalised residual [1]
    p_value: float  #: F-test of the added parameters on the fit window, n_eff samples

    @property
    def accepted(self) -> bool:
        return (self.score >= MIN_SCORE and self.delta_bic < 0 and self.rms_reduction >= MIN_RMS_REDUCTION
                and self.p_value < MAX_P_VALUE)


def _try(ev: Evaluator, base: Fit, effect: Effect, accepted: Sequence[Effect], n_eff: float) -> Candidate:
    if effect.kind == PLANT:
        free = list(effect.parameters) + _joint(accepted)
    else:
        free = list(effect.parameters)
    f = fit(ev, base.model, free, effect)
    score = 1.0 - f.sse_held / base.sse_held if base.sse_held > 0 else 0.0
    ratio = max(f.sse_fit, 1e-300) / max(base.sse_fit, 1e-300)
    dbic = n_eff * math.log(ratio) + len(effect.parameters) * math.log(n_eff)
    n_held = (ev.held_slice.stop - ev.held_slice.start) * len(ev.channels)
    rms_red = math.sqrt(base.sse_held / n_held) - math.sqrt(f.sse_held / n_held)
    return Candidate(f, float(score), float(dbic), float(rms_red), f_test(base.sse_fit, f.sse_fit,
                                                                          len(effect.parameters), f.n_free, n_eff))


def f_test(sse_base: float, sse_new: float, added: int, n_free: int, n_eff: float) -> float:
    """p-value of F = ((SSE0 - SSE1)/k) / (SSE1/(n_eff - n_free)) (1 when nothing improved)."""
    from scipy.stats import f as f_dist

    dof = n_eff - n_free
    if sse_new >= sse_base or dof <= 0 or sse_new <= 0:
        return 1.0 if sse_new >= sse_base else 0.0
    stat = ((sse_base - sse_new) / added) / (sse_new / dof)
    return float(f_dist.sf(stat, added, dof))


def _joint(accepted: Sequence[Effect]) -> list[EffectParameter]:
    """The refinement and every accepted effect's parameters, each starting from its current value."""
    return list(REFINEMENT) + [dataclasses.replace(p, initial=None) for e in accepted for p in e.parameters]


@dataclass
class ResidualResult:
    error_before: float
    error_after: float
    findings: list[dict]
    signals: dict[str, dict[str, float]]
    declared: Model
    final: Model
    refinement: dict[str, float]
    candidates: list[dict]  #: every candidate of every round: label, round, score, delta_bic, values
    diagnostics_before: dict
    diagnostics_after: dict
    data: ReplayData
    wall_time_s: float
    n_replays: int
    log_path: str = ""

    def as_json(self) -> dict:
        """The ``--json`` document (exactly these four keys; NaN -> null)."""
        return _finite({"error_before": self.error_before, "error_after": self.error_after,
                        "findings": self.findings, "signals": self.signals})


def _finite(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def load_model_file(path: str | os.PathLike) -> Model:
    """A ``--save-model`` file (or any ``pals simulate --model`` file): parameters + sensors."""
    from drake_systems.simulate import load_parameter_file

    values = load_parameter_file(path)
    doc = json.loads(Path(path).read_text())
    sensors = doc.get("sensors", {}) if isinstance(doc, dict) else {}
    if not isinstance(sensors, dict) or not all(isinstance(v, (int, float)) for v in sensors.values()):
        raise ConfigError(f"{path}: \"sensors\" must be an object of numbers")
    return Model(Parameters().with_overrides(values), tuple(sorted((k, float(v)) for k, v in sensors.items())))


def save_model_file(result: ResidualResult, path: str | os.PathLike) -> Path:
    """Write the found model: ``{"parameters": {name: value}}`` (read by ``pals simulate --model``;
    only the values that differ from the declared defaults) and ``"sensors"`` (``pals residual --model``)."""
    default = Parameters().as_dict()
    params = {k: v for k, v in result.final.params.as_dict().items() if v != default[k]}
    doc = _finite({"source": "pals residual", "log": result.log_path,
                   "parameters": params, "sensors": dict(result.final.sensors), "findings": result.findings,
                   "error_before": result.error_before, "error_after": result.error_after})
    out = Path(path)
    tmp = out.with_name(out.name + ".partial")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, out)
    return out


def find_effects(data: ReplayData, declared: Model | None = None, candidates: Sequence[str] | None = None,
                 substeps: int | None = None, max_effects: int = MAX_EFFECTS,
                 progress: Callable[[str], None] | None = None) -> ResidualResult:
    """The whole workflow on prepared data (see the module docstring)."""
    t_start = time.perf_counter()
    declared = declared or Model(Parameters())
    full = Evaluator(data, declared.params, substeps)
    ev = full
    n_search = int(round((min(WARMUP_S, WARMUP_FRACTION * data.time_s[-1]) + SEARCH_MAX_S) / data.dt_s)) + 1
    if n_search < data.time_s.size:
        ev = Evaluator(_head(data, n_search), declared.params, substeps)
        say_window = f"candidates fitted on the first {data.time_s[n_search - 1]:.1f} s"
    else:
        say_window = "candidates fitted on the whole log"
    effects = resolve_candidates(candidates, ev.channels, ev.scale)
    say = progress or (lambda msg: None)
    say(say_window)

    err_before = full.errors(declared)
    base = fit(ev, declared, list(REFINEMENT))
    refinement = {p.name: base.model.value(p.name) for p in REFINEMENT}
    say(f"declared error {rd.mean_error(err_before):.4f}; strut refined -> {rd.mean_error(full.errors(base.model)):.4f}")
    pred = ev.predict(base.model)
    r_base = ev.residual_vector(pred, ev.fit_slice)
    n_eff = sum(rd.effective_samples(r_base[i * (ev.fit_slice.stop - ev.fit_slice.start):(i + 1) * (ev.fit_slice.stop - ev.fit_slice.start)])
                for i in range(len(ev.channels)))

    accepted: list[Effect] = []
    findings: list[dict] = []
    rows: list[dict] = []
    current = base
    for round_no in range(1, max_effects + 1):
        tried: list[Candidate] = []
        for eff in effects:
            if any(a.label == eff.label for a in accepted):
                continue
            if eff.kind == SENSOR and any(a.kind == SENSOR and a.channel == eff.channel and a.name == eff.name for a in accepted):
                continue
            cand = _try(ev, current, eff, accepted, n_eff)
            tried.append(cand)
            rows.append({"round": round_no, "effect": eff.label, "score": cand.score, "delta_bic": cand.delta_bic,
                         "rms_reduction": cand.rms_reduction, "p_value": cand.p_value,
                         "parameters": cand.fit.values, "accepted": False})
            say(f"round {round_no}: {eff.label:<45s} score {cand.score:+.3f}  dBIC {cand.delta_bic:+.1f}  "
                f"dRMS {cand.rms_reduction:+.4f}  p {cand.p_value:.2g}")
        good = [c for c in tried if c.accepted]
        if not good:
            break
        best = max(good, key=lambda c: c.score)
        rows[len(rows) - len(tried) + tried.index(best)]["accepted"] = True
        accepted.append(best.fit.effect)
        current = best.fit
        # Polish: refit the accepted effects and the refinement together from where they are.
        # A sensor effect was fitted with the plant held (the refinement had absorbed part of
        # it); a non-smooth plant effect (backlash) may stop short; either way the next round
        # must not credit a second effect with what this refit gives.
        polished = fit(ev, current.model, _joint(accepted), best.fit.effect)
        if polished.sse_fit <= current.sse_fit:
            current = polished
        err = rd.mean_error(full.errors(current.model))
        findings.append({"effect": best.fit.effect.name, "parameters": dict(best.fit.values),
                         "error_after": err, "score": best.score})
        say(f"accepted {best.fit.effect.label}: error {err:.4f}")
    final = current.model
    # the findings' parameters are those of the final joint model (a second fit refines the first)
    for fnd, eff in zip(findings, accepted):
        fnd["parameters"] = {p.name: final.value(p.name) for p in eff.parameters}
    if not findings:
        final = base.model
    err_after = full.errors(final)
    signals = {c: {"error_before": err_before[c], "error_after": err_after[c]} for c in full.channels}

    regs_before = _regressors(full, declared)
    regs_after = _regressors(full, final)
    sl = full.eval_slice
    t = data.time_s[sl]
    meas = {c: data.measured[c][sl] for c in full.channels}
    diag_before = rd.diagnose(t, meas, {c: v[sl] for c, v in full.predict(declared).items()}, regs_before)
    diag_after = rd.diagnose(t, meas, {c: v[sl] for c, v in full.predict(final).items()}, regs_after)
    return ResidualResult(
        error_before=rd.mean_error(err_before), error_after=rd.mean_error(err_after), findings=findings,
        signals=signals, declared=declared, final=final, refinement=refinement, candidates=rows,
        diagnostics_before=diag_before, diagnostics_after=diag_after, data=data,
        wall_time_s=time.perf_counter() - t_start,
        n_replays=ev.replayer.n_replays + (full.replayer.n_replays if full is not ev else 0),
    )


def _head(data: ReplayData, n: int) -> ReplayData:
    """The first ``n`` samples of ``data``."""
    return dataclasses.replace(data, time_s=data.time_s[:n], road_position_m=data.road_position_m[:n],
                               iq_A=data.iq_A[:n], measured={k: v[:n] for k, v in data.measured.items()})


def _regressors(ev: Evaluator, model: Model) -> dict[str, np.ndarray]:
    """Inputs and model states on the evaluation window, for the cross-correlations."""
    _, states = ev.plant_outputs(model.params, with_states=True)
    sl = ev.eval_slice
    regs = {"road_position_m": ev.data.road_position_m[sl], "iq_A": ev.data.iq_A[sl]}
    for name in ("zdot_s", "thetadot_lw", "omega_lss"):
        regs[f"state:{name}"] = states[sl, STATE_NAMES.index(name)]
    return regs


def residual_log(path: str | os.PathLike, *, model_file: str | None = None, candidates: Sequence[str] | None = None,
                 substeps: int | None = None, progress: Callable[[str], None] | None = None) -> ResidualResult:
    """Load a log (MCAP or CAN), run :func:`find_effects` from the declared (or ``model_file``) model."""
    from analysis.frames import load_log

    declared = load_model_file(model_file) if model_file else Model(Parameters())
    loaded = load_log(path)
    data = prepare(loaded, declared.params)
    data.warnings = list(loaded.warnings) + data.warnings
    result = find_effects(data, declared, candidates, substeps=substeps, progress=progress)
    result.log_path = os.fspath(path)
    return result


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
    >= ``MIN_SCORE`` (10 %) and lowers the BIC; then a second is searched on top of it (greedy).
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
        if row["cost"] > (1.0 - MIN_SCORE) * c_cur or row["bic"] >= bic_cur:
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
                       f"value first, then lowest cost; accepted if it cuts the cost by >= {MIN_SCORE:.0%} "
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
    key = json.dumps({"params": start.as_dict(), "pool": pool, "min_score": MIN_SCORE,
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
