"""The rig Diagram's equations as one plain-Python right-hand side, for ``solve_ivp``.

No pydrake. The scipy implementation ``bench/bench_simulate.py`` races the Diagram against, and
the independent evaluation ``tests/test_simulate_cli.py`` checks the Diagram's derivatives with.
Nothing is re-derived: the rig, shaft and drive equation functions
(:meth:`drake_systems.rig.RigModel.evaluate`, :func:`drake_systems.shaft.shaft_evaluate`,
:func:`drake_systems.drive.drive_evaluate`) run on scalar ``math`` operations (:data:`MATH_OPS`),
wired as :func:`drake_systems.diagram.add_plant` wires them, with the Diagram's road (the same
cubic Hermite interpolation of :func:`analysis.roads.road_profile`) and a constant command (the
passive scheme). State x = [rig (4), shaft (1), drive (8)] in the Diagram's subsystem order
(``RIG_STATE_NAMES``, ``SHAFT_STATE_NAMES``, ``DRIVE_STATE_NAMES``); the wiring of each input:
docs/fast-engine.md.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Sequence

import numpy as np

from analysis.parameters import Parameters
from analysis.roads import RoadSpec, road_profile
from analysis.schema import MODE_TORQUE
from drake_systems.drive import DRIVE_OUTPUTS, DRIVE_STATE_NAMES, drive_evaluate
from drake_systems.rig import RIG_SIGNAL_NAMES, RIG_STATE_NAMES, RigModel
from drake_systems.shaft import SHAFT_OUTPUTS, SHAFT_STATE_NAMES, shaft_evaluate

MATH_OPS = SimpleNamespace(
    sin=math.sin,
    cos=math.cos,
    sqrt=math.sqrt,
    atan2=math.atan2,
    tanh=math.tanh,
    maximum=max,
    minimum=min,
    where=lambda c, a, b: a if c else b,
    abs=abs,
)

STATE_NAMES = RIG_STATE_NAMES + SHAFT_STATE_NAMES + DRIVE_STATE_NAMES
N_RIG, N_SHAFT = len(RIG_STATE_NAMES), len(SHAFT_STATE_NAMES)
PASSIVE_COMMAND = (MODE_TORQUE, 0.0, 0.0)


class ReferenceModel:
    """Plain-Python rig + shaft + drive with a constant drive command."""

    def __init__(
        self,
        params: Parameters,
        road: RoadSpec,
        duration_s: float,
        command: Sequence[float] = PASSIVE_COMMAND,
    ):
        self.p = params
        self.rig = RigModel(params)
        self.road = road
        self.command = tuple(float(c) for c in command)
        self.n_evaluations = 0
        self._road_dt = 1e-3
        _, self._z, self._zd = road_profile(road, duration_s + 0.1, self._road_dt)
        self._z, self._zd = self._z.tolist(), self._zd.tolist()

    def initial_state(self) -> np.ndarray:
        """Static equilibrium, key centred in the gap, drive at rest (as
        ``diagram.set_equilibrium``)."""
        return np.array(self.rig.equilibrium_state() + [0.0] + [0.0] * len(DRIVE_STATE_NAMES))

    def _road(self, t: float) -> tuple[float, float]:
        """Cubic Hermite between the 1 ms samples (held beyond the last one, as the source)."""
        h = self._road_dt
        k = min(max(int(t / h), 0), len(self._z) - 2)
        u = min(max(t / h - k, 0.0), 1.0)
        z0, z1, d0, d1 = self._z[k], self._z[k + 1], self._zd[k] * h, self._zd[k + 1] * h
        u2, u3 = u * u, u * u * u
        z = (
            (2 * u3 - 3 * u2 + 1) * z0
            + (u3 - 2 * u2 + u) * d0
            + (3 * u2 - 2 * u3) * z1
            + (u3 - u2) * d1
        )
        zd = (
            (6 * u2 - 6 * u) * z0
            + (3 * u2 - 4 * u + 1) * d0
            + (6 * u - 6 * u2) * z1
            + (3 * u2 - 2 * u) * d1
        ) / h
        return z, zd

    def evaluate(
        self, t: float, x: Sequence[float], road: tuple[float, float] | None = None
    ) -> dict:
        """Every derivative and signal at (t, x); ``road`` = (z_r, zdot_r) overrides the profile."""
        p = self.p
        xr, xb, xd = list(x[:N_RIG]), x[N_RIG], list(x[N_RIG + N_SHAFT :])
        z_r, zd_r = self._road(t) if road is None else road
        th, thd = xr[1], xr[3]
        lk = self.rig.kinematics(
            th, MATH_OPS
        )  # the Diagram's polynomial four-bar, exact wheel trig
        rocker_angle = lk.rocker_angle - self.rig.rocker_angle0_rad
        rocker_speed = lk.beta1 * thd
        # drive outputs are state functions: theta_LSS and omega_LSS are drive states
        th_lss, w_lss = (
            xd[DRIVE_STATE_NAMES.index("theta_lss")],
            xd[DRIVE_STATE_NAMES.index("omega_lss")],
        )
        sh = shaft_evaluate(xb, [th_lss, w_lss, rocker_angle, rocker_speed], p, MATH_OPS)
        t_s = sh["rocker_torque_Nm"]
        rg = self.rig.evaluate(xr, [z_r, zd_r, t_s], MATH_OPS, lk=lk)
        dr = drive_evaluate(xd, [*self.command, t_s], p, MATH_OPS)
        self.n_evaluations += 1
        out = {**dr, **sh, **rg}
        out["derivatives"] = [*rg["derivatives"], *sh["derivatives"], *dr["derivatives"]]
        out["road_position_m"], out["road_velocity_m_s"] = z_r, zd_r
        return out

    def rhs(self, t: float, x: np.ndarray) -> list[float]:
        """dx/dt for ``solve_ivp``."""
        return self.evaluate(t, x.tolist())["derivatives"]

    def signals(self, t: np.ndarray, states: np.ndarray, names: Sequence[str]) -> np.ndarray:
        """Signals ``names`` (schema names) at samples t [N], states [N, 13] -> [N, len(names)]."""
        rows = []
        for k in range(len(t)):
            ev = self.evaluate(float(t[k]), states[k].tolist())
            rows.append([float(ev[n]) for n in names])
        return np.array(rows).reshape(len(t), len(names))


#: Signal names the reference model produces (for comparisons with the Diagram's logs).
REFERENCE_SIGNALS = RIG_SIGNAL_NAMES + SHAFT_OUTPUTS + DRIVE_OUTPUTS


def solve(
    model: ReferenceModel,
    duration_s: float,
    t_eval: np.ndarray | None = None,
    method: str = "RK45",
    rtol: float = 1e-4,
    atol: float = 1e-8,
    max_step_s: float = 2e-3,
):
    """``scipy.integrate.solve_ivp`` of the model from equilibrium; returns the OdeResult."""
    from scipy.integrate import solve_ivp

    return solve_ivp(
        model.rhs,
        (0.0, duration_s),
        model.initial_state(),
        method=method,
        t_eval=t_eval,
        rtol=rtol,
        atol=atol,
        max_step=max_step_s,
    )
