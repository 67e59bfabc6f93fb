"""Every parameter of the PALS rig model: value, SI unit, source ("paper" or "chosen").

Standard library only (no pydrake): ``pals report`` needs ``stator_resistance_ohm`` and
``torque_constant_Nm_per_A`` on a gateway without Drake, and ``pals model`` prints this table.

"paper" means Table I / Table II / Section II of "Position Control of Parallel Active Link
Suspension with Backlash"; "chosen" values are ours, each with the reason in its description.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

RPM = 2.0 * math.pi / 60.0  #: rad/s per rpm


def _p(value: float, unit: str, source: str, description: str) -> Any:
    return field(default=value, metadata={"unit": unit, "source": source, "description": description})


@dataclass(frozen=True)
class Parameters:
    """Model parameters in SI units. Build variants with :meth:`with_overrides`."""

    # --- Table I: quarter-car rig ---------------------------------------------------------
    sprung_mass_kg: float = _p(320.0, "kg", "paper", "m_s, sprung mass (Table I)")
    unsprung_mass_kg: float = _p(50.0, "kg", "paper", "m_u, unsprung mass at the wheel centre (Table I)")
    strut_stiffness_N_per_m: float = _p(157614.0, "N/m", "paper", "k_SD, strut spring (Table I)")
    strut_damping_Ns_per_m: float = _p(5792.0, "N*s/m", "paper", "c_SD, linearised strut damping (Table I)")
    tyre_stiffness_N_per_m: float = _p(275000.0, "N/m", "paper", "k_t, tyre radial stiffness (Table I)")
    tyre_damping_Ns_per_m: float = _p(300.0, "N*s/m", "paper", "c_t, tyre damping (Table I)")
    rocker_length_m: float = _p(0.0742, "m", "paper", "l_RC, rocker K-J (Table I)")
    pushrod_length_m: float = _p(0.1479, "m", "paper", "l_PR, pushrod J-E (Table I)")
    gravity_m_s2: float = _p(9.81, "m/s^2", "chosen", "g, standard gravity")

    # --- Geometry hard points (body frame: y lateral outboard, z up; LW pivot A at origin) ---
    # Chosen so that at static equilibrium the equivalents of eqs. (14), (15), (20) match the
    # paper within 2 % (see drake_systems/geometry.py and tests/test_geometry.py).
    wishbone_length_m: float = _p(0.400, "m", "chosen", "A to wheel centre along the lower wishbone (parallelogram double wishbone: upright translates)")
    wishbone_angle_eq_rad: float = _p(0.0, "rad", "chosen", "theta_LW at static equilibrium (wishbone horizontal)")
    strut_mount_radius_m: float = _p(0.2617, "m", "chosen", "A to E (strut and pushrod lower mount) along the wishbone")
    strut_top_y_m: float = _p(0.1084, "m", "chosen", "G, strut upper mount on the body, lateral")
    strut_top_z_m: float = _p(0.3257, "m", "chosen", "G, strut upper mount on the body, vertical")
    rocker_pivot_y_m: float = _p(0.1322, "m", "chosen", "K, rocker pivot (LSS axis) on the body, lateral")
    rocker_pivot_z_m: float = _p(0.1030, "m", "chosen", "K, rocker pivot (LSS axis) on the body, vertical")

    # --- Practical rig features (Section II.A); the paper gives no values -----------------
    rail_friction_N: float = _p(0.0, "N", "chosen", "f_rail, Coulomb friction of the sprung-mass carriage on its rail (0: the declared model)")
    rail_friction_speed_m_s: float = _p(0.005, "m/s", "chosen", "tanh smoothing speed of f_rail")
    plate_friction_coefficient: float = _p(0.0, "1", "chosen", "mu of lateral tyre/Teflon-plate friction, F_ty = -mu*F_tz*tanh(v_y/v0) (0: declared model)")
    plate_friction_speed_m_s: float = _p(0.005, "m/s", "chosen", "tanh smoothing speed of F_ty")
    rocker_inertia_kgm2: float = _p(2.0e-3, "kg*m^2", "chosen", "J_l, rocker inertia about K (steel rocker, 74 mm)")

    # --- Candidate effects of `pals residual` (drake_systems/effects.py); the defaults leave the
    # declared model unchanged, a fitted value adds the effect --------------------------------
    suspension_friction_N: float = _p(0.0, "N", "chosen", "f_susp, Coulomb friction on the suspension deflection (strut, joints, tyre scrub), -f tanh(dl_s_dot/v0) along l_s (0: declared model)")
    suspension_friction_speed_m_s: float = _p(0.005, "m/s", "chosen", "tanh smoothing speed of f_susp")
    strut_damping_asymmetry: float = _p(0.0, "1", "chosen", "a: strut damping c_SD (1 + a) in rebound (strut extending), c_SD (1 - a) in compression, blended by tanh(v/v0) (0: declared model)")
    strut_damping_asymmetry_speed_m_s: float = _p(0.01, "m/s", "chosen", "v0 of the rebound/compression blend tanh(dl_SD/dt / v0)")
    strut_progressive_stiffness_N_per_m3: float = _p(0.0, "N/m^3", "chosen", "k3, progressive strut spring / bump stop: tension + k3 (l_SD - l_SD,eq)^3 about the static length (0: declared model)")

    # --- Actuator chain, eqs. (1)-(10), Table II ----------------------------------------
    torque_constant_Nm_per_A: float = _p(0.51, "N*m/A", "paper", "K_e, PMSM torque constant (Table II)")
    gearbox_ratio: float = _p(40.0, "1", "paper", "G_gbx, HSS:LSS (Section II.B)")
    gearbox_efficiency: float = _p(0.70, "1", "paper", "eta_gbx, applied by power flow eta^M (eq. 3-4)")
    motor_side_inertia_kgm2: float = _p(0.20, "kg*m^2", "chosen", "J_m at the LSS: rotor 1.25e-4 kg*m^2 reflected through 40^2 (eq. 5)")
    hss_viscous_Nms_per_rad: float = _p(1.0e-4, "N*m*s/rad", "chosen", "c_r, HSS viscous loss (eq. 2)")
    hss_friction_Nm: float = _p(0.02, "N*m", "chosen", "T_rf, rotor friction torque, 0.7 % of rated (eq. 2)")
    hss_friction_speed_rad_s: float = _p(1.0, "rad/s", "chosen", "tanh smoothing speed of sign(omega_HSS) in eq. (2) and of the power-flow mode M")
    lss_stiffness_Nm_per_rad: float = _p(3300.0, "N*m/rad", "paper", "k_LSS (eq. 7)")
    lss_damping_Nms_per_rad: float = _p(10.0, "N*m*s/rad", "paper", "c_LSS (eq. 6)")
    backlash_half_gap_rad: float = _p(0.01, "rad", "paper", "alpha, half backlash gap LSS-rocker (eq. 10); 0.02 for the early design")

    # --- PMSM servo drive, Table II ------------------------------------------------------
    stator_resistance_ohm: float = _p(0.6, "ohm", "chosen", "R_s, q-axis phase resistance (small: the paper's net power harvesting leaves little copper loss)")
    q_inductance_H: float = _p(2.5e-3, "H", "chosen", "L_q; with Kp 12.3 V/A the current loop has ~780 Hz bandwidth")
    dc_bus_voltage_V: float = _p(300.0, "V", "chosen", "DC link; |v_q| <= V_dc/sqrt(3)")
    current_kp_V_per_A: float = _p(12.3, "V/A", "paper", "current PI proportional gain (Table II)")
    current_ti_s: float = _p(0.725e-3, "s", "paper", "current PI integral time (Table II)")
    current_limit_continuous_A: float = _p(5.62, "A", "paper", "rated (continuous) current clamp (Table II)")
    current_limit_peak_A: float = _p(7.50, "A", "paper", "peak current clamp (Table II)")
    velocity_kp_A_per_rad_s: float = _p(0.083 / RPM, "A/(rad/s)", "paper", "velocity PI gain 0.083 A/rpm (Table II)")
    velocity_ti_s: float = _p(6.0e-3, "s", "paper", "velocity PI integral time (Table II)")
    speed_limit_rad_s: float = _p(3000.0 * RPM, "rad/s", "paper", "HSS speed limit 3000 rpm (Table II)")
    acceleration_limit_rad_s2: float = _p(20000.0, "rad/s^2", "chosen", "HSS speed-reference slew limit (Section IV.B names one, no value)")
    iq_filter_hz: float = _p(500.0, "Hz", "chosen", "first-order low-pass on i_q* against torque ripple (Section IV.B)")
    position_kp_rad_s_per_rad: float = _p(40000.0 * RPM, "(rad/s)/rad", "paper", "position P 40000 rpm per rad of LSS error, output HSS speed (Table II)")
    peak_current_time_s: float = _p(2.0, "s", "chosen", "I^2t budget: the peak current may be held this long from cold before the clamp folds back to the continuous limit (typical servo-drive rating)")
    speed_reference_tracking_s: float = _p(0.5e-3, "s", "chosen", "time constant with which the slew-limited speed reference follows its command (continuous stand-in for the 8 kHz per-sample slew limiter)")
    power_flow_smoothing_W: float = _p(2.0, "W", "chosen", "P0 of the smoothed power-flow mode M = tanh(T_HSS*omega_HSS/P0) in eq. (3)-(4)")

    # --- Control (Section IV) -------------------------------------------------------------
    control_rate_hz: float = _p(200.0, "Hz", "paper", "microcontroller / SYNC rate (Section IV.C)")
    epsilon: float = _p(0.5, "1", "paper", "backlash compensation epsilon, hand-tuned on the rig (Section V.A)")

    # --- Derived and lookup -----------------------------------------------------------------
    def with_overrides(self, overrides: dict[str, float] | None = None) -> "Parameters":
        """A copy with ``{name: value}`` replaced; ``KeyError``/``ValueError`` name the culprit."""
        if not overrides:
            return self
        names = {f.name for f in dataclasses.fields(self)}
        for name, value in overrides.items():
            if name not in names:
                raise KeyError(f"unknown parameter {name!r}")
            if not math.isfinite(float(value)):
                raise ValueError(f"parameter {name!r} must be finite, got {value!r}")
        return dataclasses.replace(self, **{k: float(v) for k, v in overrides.items()})

    def table(self) -> list[dict[str, Any]]:
        """One row per parameter: name, value, unit, source, description."""
        return [
            {"name": f.name, "value": getattr(self, f.name), **f.metadata}
            for f in dataclasses.fields(self)
        ]

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @property
    def back_emf_V_per_rad_s(self) -> float:
        """q-axis back-EMF per HSS rad/s: omega_e*psi = (2/3)*K_e*omega for T_em = 1.5*p*psi*i_q."""
        return self.torque_constant_Nm_per_A / 1.5

    @property
    def voltage_limit_V(self) -> float:
        return self.dc_bus_voltage_V / math.sqrt(3.0)


def parse_overrides(items: list[str] | tuple[str, ...]) -> dict[str, float]:
    """``["name=value", ...]`` -> dict; ``ValueError`` with the offending item."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--set expects NAME=VALUE, got {item!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ValueError(f"--set {name.strip()}: {value!r} is not a number") from None
    Parameters().with_overrides(out)  # validates names and finiteness
    return out


DEFAULT = Parameters()
