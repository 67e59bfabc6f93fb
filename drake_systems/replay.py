"""Replay: drive the rig model with a log's own inputs, fast enough to fit parameters on it.

Inputs on the log's sample grid (e.g. the rig's 200 Hz SYNC), linear between samples: the road
displacement z_r [m] and the measured q-axis current i_q [A] (T_em = K_e i_q, so the electrical
loop drops out; a log with torque commands but no current gets i_q from the drive's torque
path, :func:`current_from_torque_commands`). Integrated: the Diagram's plant rows of the rig
(z_s, theta_LW and rates), the backlash key and the motor-side mechanics (theta_LSS, omega_LSS),
7 states, every candidate effect and the linkage's curvature; fixed-step RK4 (step <= 1 ms) in
the kernel generated from the Diagram's Expressions (:mod:`drake_systems.replay_codegen`), its
parameters at run time, so a fit never recompiles. Held against the Diagram's equations in
``tests/test_replay_codegen.py`` and ``tests/test_residual_replay.py``. Why not the Diagram
itself, and the replay's cost: docs/residual.md, docs/residual-speed.md.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np

from analysis.parameters import Parameters
from drake_systems.geometry import Geometry
from drake_systems.rig import RigModel

log = logging.getLogger(__name__)

#: Predicted signals, in this order (schema names): what the rig's sensors measure besides the
#: two inputs (accelerometer, deflection potentiometer, motor speed and position of the drive).
OUTPUT_NAMES = (
    "sprung_acceleration_m_s2",
    "suspension_deflection_m",
    "hss_speed_rad_s",
    "lss_angle_rad",
)
STATE_NAMES = (
    "z_s",
    "theta_lw",
    "zdot_s",
    "thetadot_lw",
    "backlash_angle",
    "theta_lss",
    "omega_lss",
)
#: Default RK4 substeps per log sample: 1 kHz at a 200 Hz log (the backlash gap relaxes at
#: k_LSS/c_LSS = 330 1/s, the tyre mode is ~12 Hz; RK4's error at 1 ms is < 1e-3 of the
#: signals, see the test against solve_ivp).
DEFAULT_SUBSTEPS = 5
MAX_STEP_S = 1e-3  #: the RK4 step :func:`substeps_for` keeps to (a 1 kHz log: 1 substep)


def substeps_for(dt_s: float) -> int:
    """RK4 substeps per sample interval of ``dt_s`` [s] that keep the step <= 1 ms."""
    return max(1, int(math.ceil(dt_s / MAX_STEP_S - 1e-9)))


_GEOMETRY_FIELDS = (
    "wishbone_length_m",
    "wishbone_angle_eq_rad",
    "strut_mount_radius_m",
    "strut_top_y_m",
    "strut_top_z_m",
    "rocker_pivot_y_m",
    "rocker_pivot_z_m",
    "rocker_length_m",
    "pushrod_length_m",
)


def geometry_key(p: Parameters) -> tuple:
    return tuple(getattr(p, n) for n in _GEOMETRY_FIELDS)


@dataclass(frozen=True)
class ReplayInputs:
    """A log's inputs on a uniform grid: ``dt_s`` [s], road z_r [m], current i_q [A] (length N)."""

    dt_s: float
    road_position_m: np.ndarray
    iq_A: np.ndarray
    #: initial state (``STATE_NAMES``); None: from the first measured samples
    #: (:func:`initial_state`)
    x0: np.ndarray | None = None


_MODELS: dict[tuple, RigModel] = {}


def rig_model(p: Parameters) -> RigModel:
    """A RigModel of the declared four-bar with ``p``'s geometry (cached: its kinematics
    polynomials depend on nothing else): the static equilibrium, the four-bar's shape."""
    key = geometry_key(p)
    if key not in _MODELS:
        if len(_MODELS) > 16:
            _MODELS.clear()
        _MODELS[key] = RigModel(p.with_overrides({"linkage_curvature": 1.0}))
    return _MODELS[key]


class Replayer:
    """Replays one log's inputs for many parameter sets (geometry fixed by ``base``)."""

    def __init__(self, base: Parameters, inputs: ReplayInputs, substeps: int = DEFAULT_SUBSTEPS):
        from drake_systems.replay_codegen import kernel_for

        self.base = base
        self.inputs = inputs
        self.substeps = int(substeps)
        self.model = rig_model(base)
        self._road = np.ascontiguousarray(inputs.road_position_m, float)
        self._iq = np.ascontiguousarray(inputs.iq_A, float)
        self._x0 = None if inputs.x0 is None else np.asarray(inputs.x0, float)
        self.n_replays = 0
        self.kernel = kernel_for(base)  # the generated kernel of base's structure
        self._kernels = {self.kernel.structure: self.kernel}

    def params(self, overrides: dict[str, float] | None = None) -> Parameters:
        p = self.base.with_overrides(overrides) if overrides else self.base
        if geometry_key(p) != geometry_key(self.base):
            raise ValueError("a replay keeps the geometry of its base parameters")
        return p

    def set_initial_state(self, x0) -> None:
        self._x0 = np.asarray(x0, float)

    def _kernel_for(self, p: Parameters):
        """The generated kernel of ``p``'s structure (another zero field: its own module)."""
        from drake_systems.replay_codegen import kernel_for, structure_key

        key = structure_key(p)
        if key not in self._kernels:
            self._kernels[key] = kernel_for(p)
        return self._kernels[key]

    def run(
        self,
        overrides: dict[str, float] | None = None,
        *,
        with_states: bool = False,
        iq_A: np.ndarray | None = None,
        curvature: float | None = None,
    ):
        """Predicted ``OUTPUT_NAMES`` [N, 4] (and states [N, 7] with ``with_states``);
        ``iq_A``: a current [A] to use instead of the inputs' (same length); ``curvature``: the
        linkage's (``Parameters.linkage_curvature``; None: the parameters')."""
        p = self.params(overrides)
        if curvature is not None and curvature != p.linkage_curvature:
            p = p.with_overrides({"linkage_curvature": curvature})
        n = self.inputs.road_position_m.size
        out = np.full((n, len(OUTPUT_NAMES)), np.nan)
        states = np.full((n, len(STATE_NAMES)), np.nan)
        x0 = self._x0 if self._x0 is not None else equilibrium_state(p, self.model)
        x0 = x0.copy()
        x0[4] = min(max(x0[4], -p.backlash_half_gap_rad), p.backlash_half_gap_rad)
        iq = self._iq if iq_A is None else np.ascontiguousarray(iq_A, float)
        kernel = self.kernel if self.kernel.serves(p) else self._kernel_for(p)
        kernel.run(p, float(self.inputs.dt_s), self.substeps, self._road, iq, x0, out, states)
        self.n_replays += 1
        return (out, states) if with_states else out


def equilibrium_state(p: Parameters, model: RigModel | None = None) -> np.ndarray:
    model = model or RigModel(p)
    return np.array(model.equilibrium_state() + [0.0, 0.0, 0.0])


def initial_state(
    p: Parameters,
    road_position_m: np.ndarray,
    deflection_m: np.ndarray | None,
    lss_angle_rad: np.ndarray | None,
    dt_s: float,
    model: RigModel | None = None,
) -> np.ndarray:
    """A state consistent with the first measured samples (no metadata needed).

    theta_LW from the measured deflection (inverting l_s = L sin theta), its rate from the first
    difference; the tyre at its static compression (z_s = z_r - l_s, the wheel on the road);
    theta_LSS from the measured LSS angle with the key centred where the shaft is untwisted;
    everything else at rest. The fit discards a warm-up window, so errors here decay out.
    """
    model = model or RigModel(p)
    x0 = equilibrium_state(p, model)
    g = Geometry(p)
    zr = np.asarray(road_position_m, float)
    if deflection_m is not None and np.isfinite(deflection_m[:2]).all():
        th = g.theta_from_deflection(deflection_m[:2])
        x0[1] = float(th[0])
        x0[3] = float((th[1] - th[0]) / dt_s)
        x0[0] = float(zr[0] - deflection_m[0])
        x0[2] = float((zr[1] - zr[0] - deflection_m[1] + deflection_m[0]) / dt_s)
    if lss_angle_rad is not None and np.isfinite(lss_angle_rad[:2]).all():
        x0[5] = float(lss_angle_rad[0])
        x0[6] = float((lss_angle_rad[1] - lss_angle_rad[0]) / dt_s)
        rc = float(model.rocker_poly.value(x0[1])) - model.rocker_angle0_rad
        x0[4] = x0[5] - rc  # theta_b = theta_d when the shaft is untwisted (clamped to the gap)
    return x0


def current_from_torque_commands(
    target_torque_Nm: np.ndarray, dt_s: float, p: Parameters
) -> np.ndarray:
    """i_q [A] at the samples from cyclic-synchronous-torque commands (mode 10), no current logged.

    The drive's torque-mode path of ``drive.py``: i_cmd = clamp(T*/K_e, +-I_peak), one SYNC of
    RPDO latency (a command sent in period k acts from SYNC k+1), the i_q* low-pass at
    ``iq_filter_hz`` and the current loop as a first-order lag at Kp_i/L_q (~780 Hz; its PI
    zero cancels the R_s/L_q pole). Both lags are discretized exactly for the zero-order-held
    command. Not modelled here: the I^2t fold-back (a replay of a log that stays under the
    continuous rating is unaffected) and the back-EMF disturbance the PI rejects.
    """
    cmd = np.clip(
        np.asarray(target_torque_Nm, float) / p.torque_constant_Nm_per_A,
        -p.current_limit_peak_A,
        p.current_limit_peak_A,
    )
    cmd = np.concatenate([[0.0], cmd[:-1]])  # one SYNC of latency
    a1 = 2.0 * math.pi * p.iq_filter_hz
    a2 = p.current_kp_V_per_A / p.q_inductance_H
    # two cascaded first-order lags under ZOH, exact per interval (distinct poles a1 != a2)
    e1, e2 = math.exp(-a1 * dt_s), math.exp(-a2 * dt_s)
    x1 = x2 = 0.0
    out = np.empty_like(cmd)
    for k, u in enumerate(cmd):
        out[k] = x2
        # x2' = a2 (x1 - x2), x1' = a1 (u - x1); closed-form over one interval
        c = a2 / (a2 - a1)
        x2_new = u + (x2 - u) * e2 + (x1 - u) * c * (e1 - e2)
        x1 = u + (x1 - u) * e1
        x2 = x2_new
    return out


def with_params(p: Parameters, values: dict[str, float]) -> Parameters:
    """``p`` with the Parameters fields among ``values`` replaced (other keys ignored)."""
    names = {f.name for f in dataclasses.fields(Parameters)}
    return p.with_overrides({k: v for k, v in values.items() if k in names})
