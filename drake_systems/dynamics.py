"""The coupled plant (rig + shaft + drive) as one numpy right-hand side, for reference solvers.

Same functions as the Drake systems (``RigModel.evaluate``, ``shaft_evaluate``,
``drive_evaluate`` with ``NUMPY_OPS``), same polynomial kinematics, same wiring as
``diagram.add_plant``: a scipy ``solve_ivp`` of :func:`rhs_numpy` integrates the very equations
the Diagram does. No pydrake import.

State ``PLANT_STATE_NAMES`` = rig [z_s, theta_LW, zdot_s, thetadot_LW], shaft [theta_b], drive
(``DRIVE_STATE_NAMES``); inputs ``PLANT_INPUT_NAMES`` = road [z_r, zdot_r] and the drive command
[mode, target torque at the motor N*m, target LSS angle rad].
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

import numpy as np

from analysis.parameters import Parameters
from drake_systems.drive import DRIVE_STATE_NAMES, drive_evaluate
from drake_systems.geometry import NUMPY_OPS
from drake_systems.rig import KINEMATICS_OUTPUTS, RIG_STATE_NAMES, RigModel
from drake_systems.shaft import SHAFT_STATE_NAMES, shaft_evaluate

PLANT_STATE_NAMES = RIG_STATE_NAMES + SHAFT_STATE_NAMES + DRIVE_STATE_NAMES
PLANT_INPUT_NAMES = (
    "road_position_m",
    "road_velocity_m_s",
    "mode_of_operation",
    "target_torque_Nm",
    "target_lss_angle_rad",
)
ROAD_NAMES, DRIVE_COMMAND_NAMES = PLANT_INPUT_NAMES[:2], PLANT_INPUT_NAMES[2:]
_N_RIG, _N_SHAFT = len(RIG_STATE_NAMES), len(SHAFT_STATE_NAMES)
#: Affine functions of the state, theta_LW's polynomials and the road that the plant's kinematics
#: system forms (``PlantModel.feature_matrix``) so the plant's expressions read one variable
#: instead of their terms: the shaft's omega_LSS + (k/c)(theta_LSS - theta_RC) [rad/s], the
#: tyre's compression d = z_r - z_s - (z_W - z_W0) + d0 [m] and k_t d + c_t (zdot_r - zdot_s) [N]
#: (its force law's argument but for the -c_t beta2 thetadot term).
PLANT_FEATURES = ("shaft_spring_rate_rad_s", "tyre_compression_m", "tyre_force_linear_N")
#: Rig coefficients the plant does not read (the features carry them).
_FEATURE_COEFFICIENTS = ("rocker_angle_rad", "wheel_height_m")


class PlantModel:
    """The coupled equations at one parameter set (the polynomial fit is done once here)."""

    def __init__(self, params: Parameters):
        self.params = params
        self.rig = RigModel(params)

    def equilibrium_state(self) -> np.ndarray:
        """Rig at static equilibrium, key centred in the gap, drive at rest (as the Diagram
        starts)."""
        return np.array(self.rig.equilibrium_state() + [0.0] + [0.0] * len(DRIVE_STATE_NAMES))

    def coefficients(
        self, x: Sequence, road: Sequence, ops=NUMPY_OPS, powers: Sequence | None = None
    ) -> dict:
        """``plant_coefficient_names`` values at state x, road [z_r, zdot_r]: the rig's theta-only
        acceleration coefficients and the affine ``PLANT_FEATURES`` (what the plant's kinematics
        system outputs, but for the command it passes through)."""
        p = self.params
        c = self.rig.coefficients(x[1], ops, powers=powers)
        k_over_c = p.lss_stiffness_Nm_per_rad / p.lss_damping_Nms_per_rad
        i_lss, i_wlss = PLANT_STATE_NAMES.index("theta_lss"), PLANT_STATE_NAMES.index("omega_lss")
        c["shaft_spring_rate_rad_s"] = x[i_wlss] + k_over_c * (x[i_lss] - c["rocker_angle_rad"])
        compression = road[0] - x[0] - c["wheel_height_m"] + self.rig.tyre_precompression_m
        c["tyre_compression_m"] = compression
        c["tyre_force_linear_N"] = (
            p.tyre_stiffness_N_per_m * compression + p.tyre_damping_Ns_per_m * (road[1] - x[2])
        )
        return c

    def feature_matrix(self):
        """(F [n_features x (n_state + n_powers + 2)], f0): ``PLANT_FEATURES`` = F @ [state,
        powers, road] + f0."""
        p = self.params
        d, y0 = self.rig.coefficient_matrix()
        rows = {n: i for i, n in enumerate(self.rig.coefficient_names)}
        n_x, n_pw = len(PLANT_STATE_NAMES), d.shape[1]
        f = np.zeros((len(PLANT_FEATURES), n_x + n_pw + 2))
        f0 = np.zeros(len(PLANT_FEATURES))
        k_over_c = p.lss_stiffness_Nm_per_rad / p.lss_damping_Nms_per_rad
        f[0, PLANT_STATE_NAMES.index("omega_lss")] = 1.0
        f[0, PLANT_STATE_NAMES.index("theta_lss")] = k_over_c
        f[0, n_x : n_x + n_pw] = -k_over_c * d[rows["rocker_angle_rad"]]
        f0[0] = -k_over_c * y0[rows["rocker_angle_rad"]]
        f[1, 0] = -1.0  # -z_s
        f[1, n_x : n_x + n_pw] = -d[rows["wheel_height_m"]]
        f[1, n_x + n_pw] = 1.0  # z_r
        f0[1] = self.rig.tyre_precompression_m - y0[rows["wheel_height_m"]]
        f[2] = p.tyre_stiffness_N_per_m * f[1]
        f0[2] = p.tyre_stiffness_N_per_m * f0[1]
        f[2, 2] -= p.tyre_damping_Ns_per_m  # -c_t zdot_s
        f[2, n_x + n_pw + 1] += p.tyre_damping_Ns_per_m  # c_t zdot_r
        return f, f0

    def evaluate(
        self,
        x: Sequence,
        inputs: Sequence,
        ops=NUMPY_OPS,
        kin: Sequence | None = None,
        coef: dict | None = None,
    ) -> dict[str, Any]:
        """``derivatives`` (len ``PLANT_STATE_NAMES``) and every schema signal of the plant.

        ``kin`` (``KINEMATICS_OUTPUTS`` values) and ``coef`` (:meth:`coefficients`: the rig's
        theta-only acceleration coefficients and the ``PLANT_FEATURES``; default both: the
        polynomials at x) let the Drake plant take them from its kinematics system
        (:func:`make_plant_systems`). The accelerations are the rig's coefficient form
        (``RigModel.evaluate``), the shaft reads the coefficients' spring rate and beta1.
        """
        p = self.params
        xr, xb, xd = x[:_N_RIG], x[_N_RIG], x[_N_RIG + _N_SHAFT :]
        z_r, zd_r, mode, target_torque, target_angle = inputs
        pw = self.rig.powers(xr[1], ops) if coef is None or kin is None else None
        if coef is None:
            coef = self.coefficients(x, inputs[:2], ops, powers=pw)
        if kin is None:
            kin = self.rig.kinematics_outputs(xr[1], ops, powers=pw)
        lk = self.rig.linkage_from_outputs(xr[1], kin, ops)
        th_lss, w_lss = xd[5], xd[6]  # drive outputs are its states (no feedthrough)
        shaft = shaft_evaluate(
            xb,
            [th_lss, w_lss, kin[0], coef["beta1_rad_per_rad"] * xr[3]],
            p,
            ops,
            spring_rate=coef["shaft_spring_rate_rad_s"],
        )
        t_s = shaft["rocker_torque_Nm"]
        rig = self.rig.evaluate(xr, [z_r, zd_r, t_s], ops, lk=lk, coef=coef)
        drive = drive_evaluate(xd, [mode, target_torque, target_angle, t_s], p, ops)
        out = {**drive, **shaft, **rig}
        out["derivatives"] = (
            list(rig["derivatives"]) + list(shaft["derivatives"]) + list(drive["derivatives"])
        )
        out.update(
            road_position_m=z_r,
            road_velocity_m_s=zd_r,
            mode_of_operation=mode,
            target_torque_Nm=target_torque,
            target_lss_angle_rad=target_angle,
        )
        return out


@functools.lru_cache(maxsize=8)
def plant_model(params: Parameters) -> PlantModel:
    return PlantModel(params)


def rhs_numpy(t: float, x: Sequence, inputs: Sequence, params: Parameters) -> np.ndarray:
    """dx/dt of the coupled plant at time t [s] (unused: the inputs carry the time dependence)."""
    return np.array([float(v) for v in plant_model(params).evaluate(x, inputs)["derivatives"]])


def signals_numpy(
    x: Sequence, inputs: Sequence, params: Parameters, names: Sequence[str]
) -> np.ndarray:
    """The schema signals ``names`` at state x and inputs (e.g. a topic's ``signal_names``)."""
    ev = plant_model(params).evaluate(x, inputs)
    return np.array([float(ev[n]) for n in names])


def plant_system_input_names(
    params: Parameters, command: Sequence[float] | None = None
) -> tuple[str, ...]:
    """Input of the Drake plant system (:func:`make_plant_systems`), its kinematics system's
    output: the drive command (``DRIVE_COMMAND_NAMES``, passed through; not when ``command``
    compiles a constant one in), then the rig's acceleration coefficients and the features
    (``plant_coefficient_names``). The road reaches the plant through the features only."""
    head = DRIVE_COMMAND_NAMES if command is None else ()
    return head + plant_coefficient_names(params)


def plant_coefficient_names(params: Parameters) -> tuple[str, ...]:
    """The kinematics system's outputs: the rig coefficients the plant reads, then
    ``PLANT_FEATURES``."""
    names = plant_model(params).rig.coefficient_names
    return tuple(n for n in names if n not in _FEATURE_COEFFICIENTS) + PLANT_FEATURES


def _symbolic_plant(
    params: Parameters, with_kinematics: bool = False, command: Sequence[float] | None = None
):
    """(state Variables, input Variables, PlantModel.evaluate with SYMBOLIC_OPS): inputs
    ``plant_system_input_names`` (+ ``ROAD_NAMES`` and ``KINEMATICS_OUTPUTS`` with
    ``with_kinematics``, for the signals; without, the signals that need them are not
    meaningful: the derivatives do not read them). A constant ``command`` [mode, target torque,
    target angle] is substituted (its mode's branches only)."""
    import pydrake.symbolic as sym

    from drake_systems.symbolic_ops import SYMBOLIC_OPS

    head = plant_system_input_names(params, command)
    names = head + ((ROAD_NAMES + KINEMATICS_OUTPUTS) if with_kinematics else ())
    x = [sym.Variable(n) for n in PLANT_STATE_NAMES]
    u = [sym.Variable(n) for n in names]
    v = dict(zip(names, u))
    coef = {n: v[n] for n in plant_coefficient_names(params)}
    kin = (
        [v[n] for n in KINEMATICS_OUTPUTS]
        if with_kinematics
        else [0.0, coef["beta1_rad_per_rad"], 0.0, 0.0, 0.0]
    )
    road = [v[n] for n in ROAD_NAMES] if with_kinematics else [0.0, 0.0]
    cmd = [v[n] for n in DRIVE_COMMAND_NAMES] if command is None else [float(c) for c in command]
    return x, u, plant_model(params).evaluate(x, road + cmd, SYMBOLIC_OPS, kin=kin, coef=coef)


def plant_expressions(params: Parameters, command: Sequence[float] | None = None):
    """(state Variables, input Variables, dynamics, output): the Expressions of the plant
    SymbolicVectorSystem (:func:`make_plant_systems`; ``drake_systems.compiled_plant`` compiles
    the same ones)."""
    from drake_systems.symbolic_ops import SYMBOLIC_OPS, expression_vector, fold_constants

    x, u, ev = _symbolic_plant(params, command=command)
    dynamics = expression_vector([fold_constants(e) for e in expression_vector(ev["derivatives"])])
    allowed = {v.get_id() for v in list(x) + list(u)}
    assert all(v.get_id() in allowed for e in dynamics for v in e.GetVariables())
    powers = [
        fold_constants(e)
        for e in expression_vector(plant_model(params).rig.powers(x[1], SYMBOLIC_OPS))
    ]
    return x, u, dynamics, expression_vector(list(x) + powers)


def make_plant_systems(params: Parameters, command: Sequence[float] | None = None):
    """(plant, kinematics): the Diagram's continuous plant as two C++-evaluated systems.

    * ``plant``: one SymbolicVectorSystem with the whole state (``PLANT_STATE_NAMES``: rig, shaft,
      drive), input ``plant_system_input_names`` [road, drive command, acceleration
      coefficients], and output [state, x^1..x^n] (x the scaled theta_LW of the kinematics
      polynomials, ``RigModel.powers``): no direct feedthrough.
    * ``kinematics``: an AffineSystem from that output to the acceleration coefficients (their
      polynomials, ``RigModel.coefficient_matrix``), wired back to the plant's input.

    Why one plant and not rig/shaft/drive systems (measured, 50 s passive sweep, RK3): Drake's
    SymbolicVectorSystem copies an Environment (a hash map) holding *all* its variables (state
    + inputs) at every derivative and every output evaluation, ~0.07 us per variable, every
    variable node it evaluates is a hash look-up (~0.04 us), every factor of a product a pow()
    call (~0.02 us), and each system and port in the derivative loop costs ~0.3-2 us of cache
    and copy work. One plant has one input mux and one loop through the kinematics (the shaft
    torque, the drive's LSS angle and the rig's rocker angle never cross a port); the powers
    come out of the plant's own output evaluation (which the loop needs anyway), so no stateless
    system (each costs a dummy-state derivative) is in the loop; the rig's rows are the
    coefficient form (``RigModel.evaluate``: no trig, no determinant in the interpreter);
    expressions are :func:`drake_systems.symbolic_ops.fold_constants`-ed. A constant ``command``
    (the passive scheme's) can be compiled in: no command inputs (each variable of the system
    costs at every evaluation), only its mode's branches.
    """
    import numpy as np
    from pydrake.systems.primitives import AffineSystem, SymbolicVectorSystem

    model = plant_model(params)
    x, u, dynamics, output = plant_expressions(params, command)
    plant = SymbolicVectorSystem(
        state=np.array(x), input=np.array(u), dynamics=dynamics, output=output
    )
    # kinematics: input [plant output (state, powers), road, command] -> [command (passed
    # through, unless compiled in), coefficients, features]
    d, y0 = model.rig.coefficient_matrix()
    keep = [i for i, n in enumerate(model.rig.coefficient_names) if n not in _FEATURE_COEFFICIENTS]
    f, f0 = model.feature_matrix()
    n_x, n_pw, n_cmd = len(x), d.shape[1], len(DRIVE_COMMAND_NAMES)
    n_in = n_x + n_pw + len(ROAD_NAMES) + n_cmd
    coef_rows = np.zeros((len(keep), n_in))
    coef_rows[:, n_x : n_x + n_pw] = d[keep]
    feat_rows = np.zeros((f.shape[0], n_in))
    feat_rows[:, : f.shape[1]] = f
    blocks, offsets = [coef_rows, feat_rows], [y0[keep], f0]
    if command is None:
        pass_rows = np.zeros((n_cmd, n_in))
        pass_rows[:, n_in - n_cmd :] = np.eye(n_cmd)
        blocks, offsets = [pass_rows] + blocks, [np.zeros(n_cmd)] + offsets
    kinematics = AffineSystem(D=np.vstack(blocks), y0=np.concatenate(offsets))
    assert kinematics.get_output_port().size() == len(u)
    return plant, kinematics


def make_kinematics_outputs_system(params: Parameters):
    """AffineSystem: the plant's output [state, powers] -> ``KINEMATICS_OUTPUTS`` (for the bus)."""
    import numpy as np
    from pydrake.systems.primitives import AffineSystem

    d, y0 = plant_model(params).rig.kinematics_matrix()
    return AffineSystem(D=np.hstack([np.zeros((d.shape[0], len(PLANT_STATE_NAMES))), d]), y0=y0)


def make_plant_signals_system(
    params: Parameters, names: Sequence[str], command: Sequence[float] | None = None
):
    """Stateless SymbolicVectorSystem: input [state, ``plant_system_input_names``, ``ROAD_NAMES``,
    ``KINEMATICS_OUTPUTS``] -> signals ``names``.

    ``names``: any key of :meth:`PlantModel.evaluate` (schema signals of the plant, the command,
    the road), or an input name.
    """
    from drake_systems.symbolic_ops import stateless_system

    inputs, outputs = plant_signal_expressions(params, names, command)
    return stateless_system(inputs, outputs)


def plant_signal_expressions(
    params: Parameters, names: Sequence[str], command: Sequence[float] | None = None
):
    """(input Variables, Expressions) of :func:`make_plant_signals_system`: inputs [state,
    ``plant_system_input_names``, ``ROAD_NAMES``, ``KINEMATICS_OUTPUTS``], one Expression per name
    (``drake_systems.compiled_stepper`` compiles the same ones)."""
    from drake_systems.symbolic_ops import fold_constants

    x, u, ev = _symbolic_plant(params, with_kinematics=True, command=command)
    values = dict(ev)
    values.update(
        zip(plant_system_input_names(params, command) + ROAD_NAMES + KINEMATICS_OUTPUTS, u)
    )
    return list(x) + list(u), [fold_constants(values[n]) for n in names]
