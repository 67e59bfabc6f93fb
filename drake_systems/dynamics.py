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

from drake_systems.drive import DRIVE_STATE_NAMES, drive_evaluate
from drake_systems.geometry import NUMPY_OPS
from drake_systems.parameters import Parameters
from drake_systems.rig import RIG_STATE_NAMES, RigModel
from drake_systems.shaft import SHAFT_STATE_NAMES, shaft_evaluate

PLANT_STATE_NAMES = RIG_STATE_NAMES + SHAFT_STATE_NAMES + DRIVE_STATE_NAMES
PLANT_INPUT_NAMES = ("road_position_m", "road_velocity_m_s", "mode_of_operation", "target_torque_Nm", "target_lss_angle_rad")
_N_RIG, _N_SHAFT = len(RIG_STATE_NAMES), len(SHAFT_STATE_NAMES)


class PlantModel:
    """The coupled equations at one parameter set (the polynomial fit is done once here)."""

    def __init__(self, params: Parameters):
        self.params = params
        self.rig = RigModel(params)

    def equilibrium_state(self) -> np.ndarray:
        """Rig at static equilibrium, key centred in the gap, drive at rest (as the Diagram starts)."""
        return np.array(self.rig.equilibrium_state() + [0.0] + [0.0] * len(DRIVE_STATE_NAMES))

    def evaluate(self, x: Sequence, inputs: Sequence, ops=NUMPY_OPS) -> dict[str, Any]:
        """``derivatives`` (len ``PLANT_STATE_NAMES``) and every schema signal of the plant."""
        p = self.params
        xr, xb, xd = x[:_N_RIG], x[_N_RIG], x[_N_RIG + _N_SHAFT:]
        z_r, zd_r, mode, target_torque, target_angle = inputs
        kin = self.rig.kinematics_outputs(xr[1], ops)
        lk = self.rig.linkage_from_outputs(xr[1], kin, ops)
        th_lss, w_lss = xd[5], xd[6]  # drive outputs are its states (no feedthrough)
        shaft = shaft_evaluate(xb, [th_lss, w_lss, kin[0], kin[1] * xr[3]], p, ops)
        t_s = shaft["rocker_torque_Nm"]
        rig = self.rig.evaluate(xr, [z_r, zd_r, t_s], ops, lk=lk)
        drive = drive_evaluate(xd, [mode, target_torque, target_angle, t_s], p, ops)
        out = {**drive, **shaft, **rig}
        out["derivatives"] = list(rig["derivatives"]) + list(shaft["derivatives"]) + list(drive["derivatives"])
        out.update(road_position_m=z_r, road_velocity_m_s=zd_r, mode_of_operation=mode,
                   target_torque_Nm=target_torque, target_lss_angle_rad=target_angle)
        return out


@functools.lru_cache(maxsize=8)
def plant_model(params: Parameters) -> PlantModel:
    return PlantModel(params)


def rhs_numpy(t: float, x: Sequence, inputs: Sequence, params: Parameters) -> np.ndarray:
    """dx/dt of the coupled plant at time t [s] (unused: the inputs carry the time dependence)."""
    return np.array([float(v) for v in plant_model(params).evaluate(x, inputs)["derivatives"]])


def signals_numpy(x: Sequence, inputs: Sequence, params: Parameters, names: Sequence[str]) -> np.ndarray:
    """The schema signals ``names`` at state x and inputs (e.g. a topic's ``signal_names``)."""
    ev = plant_model(params).evaluate(x, inputs)
    return np.array([float(ev[n]) for n in names])
