"""Every parameter of the PALS rig model: value, SI unit, source ("paper" or "chosen") and the
range of values it may take (a :class:`Range` with the physics that sets its ends).

Every :class:`Parameters` is checked when it is built: each value a finite number inside its
range, the geometry assembling over the travel the model covers. :func:`check_values` is that
check for user-given values (``--set``, parameter files, sweep cases): one
:class:`ParameterError` line naming the parameter, its value and its range.

Standard library only (no pydrake): ``pals report`` needs ``stator_resistance_ohm`` and
``torque_constant_Nm_per_A`` on a gateway without Drake, and ``pals model`` prints this table.

"paper" means Table I / Table II / Section II of "Position Control of Parallel Active Link
Suspension with Backlash"; "chosen" values are ours, each with the reason in its description.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from analysis.errors import ConfigError

RPM = 2.0 * math.pi / 60.0  #: rad/s per rpm

#: theta_LW range [rad] about ``wishbone_angle_eq_rad`` that the model covers: drake_systems.rig
#: fits its polynomial kinematics over it (deflection about -60 mm .. +99 mm; the four-bar
#: reaches its toggle near -0.31 rad in rebound, where beta1 diverges). The geometry check
#: below asks the four-bar to close over all of it.
KINEMATICS_RANGE_RAD = (-0.15, 0.25)


class ParameterError(ConfigError, ValueError):
    """A parameter value that is not a number, not finite, outside its range or inconsistent
    with the others; the message names the parameter, the value and the range (one line)."""


@dataclass(frozen=True)
class Range:
    """The values a parameter may take: an interval with open or closed ends, and the physics
    (or the model's validity) that sets them."""

    low: float
    high: float
    low_closed: bool
    high_closed: bool
    reason: str

    _END = re.compile(r"^\s*([\[(])\s*([^,]+?)\s*,\s*([^,]+?)\s*([\])])\s*$")

    @classmethod
    def parse(cls, text: str, reason: str) -> "Range":
        """``"(0, 1]"``, ``"[0, pi)"``, ``"(-pi/2, pi/2)"``, ``"(0, inf)"``."""
        m = cls._END.match(text)
        if m is None:
            raise ValueError(f"bad range {text!r}")
        return cls(_end(m.group(2)), _end(m.group(3)), m.group(1) == "[", m.group(4) == "]", reason)

    def __contains__(self, value: float) -> bool:
        above = value >= self.low if self.low_closed else value > self.low
        below = value <= self.high if self.high_closed else value < self.high
        return above and below

    def __str__(self) -> str:
        low = "[" if self.low_closed else "("
        high = "]" if self.high_closed else ")"
        return f"{low}{_fmt(self.low)}, {_fmt(self.high)}{high}"


def _end(text: str) -> float:
    sign = -1.0 if text.startswith("-") else 1.0
    body = text.lstrip("+-")
    if body.startswith("pi"):
        div = body[2:]
        return sign * math.pi / (float(div[1:]) if div.startswith("/") else 1.0)
    return sign * float(body)


def _fmt(x: float) -> str:
    for text in ("pi", "pi/2"):
        if abs(abs(x) - _end(text)) < 1e-15:
            return ("-" if x < 0 else "") + text
    return f"{x:g}"


def _p(
    value: float,
    unit: str,
    source: str,
    description: str,
    allowed: str = "(-inf, inf)",
    reason: str = "",
) -> Any:
    # A parameter declared without a range takes any finite value; tests/test_bad_values.py asks
    # every parameter for its range and reason.
    return field(
        default=value,
        metadata={
            "unit": unit,
            "source": source,
            "description": description,
            "range": Range.parse(allowed, reason),
        },
    )


@dataclass(frozen=True)
class Parameters:
    """Model parameters in SI units. Build variants with :meth:`with_overrides`."""

    # --- Table I: quarter-car rig ---------------------------------------------------------
    sprung_mass_kg: float = _p(
        320.0,
        "kg",
        "paper",
        "m_s, sprung mass (Table I)",
        "(0, 1e4]",
        "a mass is positive; 1e4 kg is a quarter of a 40 t truck",
    )
    unsprung_mass_kg: float = _p(
        50.0,
        "kg",
        "paper",
        "m_u, unsprung mass at the wheel centre (Table I)",
        "(0, 2000]",
        "a mass is positive; 2000 kg is beyond any road wheel assembly",
    )
    strut_stiffness_N_per_m: float = _p(
        157614.0,
        "N/m",
        "paper",
        "k_SD, strut spring (Table I)",
        "(0, 1e8]",
        "the strut carries the body: a spring of k <= 0 holds no weight; 1e8 N/m is a rigid "
        "steel "
        "link",
    )
    strut_damping_Ns_per_m: float = _p(
        5792.0,
        "N*s/m",
        "paper",
        "c_SD, linearised strut damping (Table I)",
        "[0, 1e6]",
        "a damper dissipates (c >= 0; 0: undamped)",
    )
    tyre_stiffness_N_per_m: float = _p(
        275000.0,
        "N/m",
        "paper",
        "k_t, tyre radial stiffness (Table I)",
        "(0, 1e8]",
        "a tyre pushes back when compressed; 1e8 N/m is a rigid steel wheel",
    )
    tyre_damping_Ns_per_m: float = _p(
        300.0,
        "N*s/m",
        "paper",
        "c_t, tyre damping (Table I)",
        "[0, 1e6]",
        "a damper dissipates (c >= 0)",
    )
    rocker_length_m: float = _p(
        0.0742,
        "m",
        "paper",
        "l_RC, rocker K-J (Table I)",
        "(0, 2]",
        "a length; 2 m is beyond any corner",
    )
    pushrod_length_m: float = _p(
        0.1479,
        "m",
        "paper",
        "l_PR, pushrod J-E (Table I)",
        "(0, 2]",
        "a length; 2 m is beyond any corner",
    )
    gravity_m_s2: float = _p(
        9.81,
        "m/s^2",
        "chosen",
        "g, standard gravity",
        "[0, 30]",
        "0 (no weight) up to ~3 g, beyond any planet's surface but Jupiter's 24.8",
    )

    # --- Geometry hard points (body frame: y lateral outboard, z up; LW pivot A at origin) ---
    # Chosen so that at static equilibrium the equivalents of eqs. (14), (15), (20) match the
    # paper within 2 % (see drake_systems/geometry.py and tests/test_geometry.py).
    wishbone_length_m: float = _p(
        0.400,
        "m",
        "chosen",
        "A to wheel centre along the lower wishbone (parallelogram double wishbone: upright "
        "translates)",
        "(0, 2]",
        "a length; 2 m is beyond any corner",
    )
    wishbone_angle_eq_rad: float = _p(
        0.0,
        "rad",
        "chosen",
        "theta_LW at static equilibrium (wishbone horizontal)",
        "(-pi/2, pi/2)",
        "at +-pi/2 the wishbone is vertical: the wheel no longer moves up (beta2 = L cos theta = "
        "0)",
    )
    strut_mount_radius_m: float = _p(
        0.2617,
        "m",
        "chosen",
        "A to E (strut and pushrod lower mount) along the wishbone",
        "(0, 2]",
        "E lies on the wishbone beyond its pivot A (at most its length, checked with it)",
    )
    strut_top_y_m: float = _p(
        0.1084,
        "m",
        "chosen",
        "G, strut upper mount on the body, lateral",
        "[-2, 2]",
        "a hard point within 2 m of the wishbone pivot",
    )
    strut_top_z_m: float = _p(
        0.3257,
        "m",
        "chosen",
        "G, strut upper mount on the body, vertical",
        "[-2, 2]",
        "a hard point within 2 m of the wishbone pivot",
    )
    rocker_pivot_y_m: float = _p(
        0.1322,
        "m",
        "chosen",
        "K, rocker pivot (LSS axis) on the body, lateral",
        "[-2, 2]",
        "a hard point within 2 m of the wishbone pivot",
    )
    rocker_pivot_z_m: float = _p(
        0.1030,
        "m",
        "chosen",
        "K, rocker pivot (LSS axis) on the body, vertical",
        "[-2, 2]",
        "a hard point within 2 m of the wishbone pivot",
    )
    linkage_curvature: float = _p(
        1.0,
        "1",
        "chosen",
        "c, the linkage's curvature: strut length and rocker angle are their tangents in the "
        "deflection at the static equilibrium plus c times the rest of the four-bar's (1: the "
        "declared four-bar; 0: both linear in the deflection, as the paper's linear "
        "equivalents), with a spring of (1 - c) times the strut preload's share of the linear "
        "stiffness so that it stays; pals residual refines it",
        "[-10, 10]",
        "a factor on what the four-bar adds to its tangents: 10 times the declared four-bar's "
        "either way is far beyond the hard points' tolerances (the refinement's band is "
        "-0.5..2.5 about 1)",
    )

    # --- Practical rig features (Section II.A); the paper gives no values -----------------
    rail_friction_N: float = _p(
        0.0,
        "N",
        "chosen",
        "f_rail, Coulomb friction of the sprung-mass carriage on its rail (0: the declared model)",
        "[0, 1e4]",
        "Coulomb friction opposes motion (f >= 0); 1e4 N holds the whole body",
    )
    rail_friction_speed_m_s: float = _p(
        0.005,
        "m/s",
        "chosen",
        "tanh smoothing speed of f_rail",
        "(0, 10]",
        "a smoothing speed divides (tanh(v/v0)): v0 > 0; above 10 m/s it is no Coulomb friction",
    )
    plate_friction_coefficient: float = _p(
        0.0,
        "1",
        "chosen",
        "mu of lateral tyre/Teflon-plate friction, F_ty = -mu*F_tz*tanh(v_y/v0) (0: declared "
        "model)",
        "[0, 2]",
        "a friction coefficient is >= 0; 2 is beyond any dry contact (PTFE on steel ~0.05)",
    )
    plate_friction_speed_m_s: float = _p(
        0.005,
        "m/s",
        "chosen",
        "tanh smoothing speed of F_ty",
        "(0, 10]",
        "a smoothing speed divides: v0 > 0",
    )
    rocker_inertia_kgm2: float = _p(
        2.0e-3,
        "kg*m^2",
        "chosen",
        "J_l, rocker inertia about K (steel rocker, 74 mm)",
        "(0, 10]",
        "an inertia is positive (the rocker's acceleration divides by it)",
    )

    # --- Candidate effects of `pals residual` (drake_systems/effects.py); the defaults leave the
    # declared model unchanged, a fitted value adds the effect --------------------------------
    suspension_friction_N: float = _p(
        0.0,
        "N",
        "chosen",
        "f_susp, Coulomb friction on the suspension deflection (strut, joints, tyre scrub), -f "
        "tanh(dl_s_dot/v0) along l_s (0: declared model)",
        "[0, 1e4]",
        "Coulomb friction opposes motion (f >= 0)",
    )
    suspension_friction_speed_m_s: float = _p(
        0.005,
        "m/s",
        "chosen",
        "tanh smoothing speed of f_susp",
        "(0, 10]",
        "a smoothing speed divides: v0 > 0",
    )
    strut_damping_asymmetry: float = _p(
        0.0,
        "1",
        "chosen",
        "a: strut damping c_SD (1 + a) in rebound (strut extending), c_SD (1 - a) in "
        "compression, "
        "blended by tanh(v/v0) (0: declared model)",
        "[-1, 1]",
        "c_SD (1 +- a) is a damping in both directions only for |a| <= 1",
    )
    strut_damping_asymmetry_speed_m_s: float = _p(
        0.01,
        "m/s",
        "chosen",
        "v0 of the rebound/compression blend tanh(dl_SD/dt / v0)",
        "(0, 10]",
        "a smoothing speed divides: v0 > 0",
    )
    strut_progressive_stiffness_N_per_m3: float = _p(
        0.0,
        "N/m^3",
        "chosen",
        "k3, progressive strut spring / bump stop: tension + k3 (l_SD - l_SD,eq)^3 about the "
        "static length (0: declared model)",
        "[0, 1e13]",
        "a bump stop stiffens (k3 >= 0; k3 < 0 softens the spring until it collapses)",
    )

    # --- Actuator chain, eqs. (1)-(10), Table II ----------------------------------------
    torque_constant_Nm_per_A: float = _p(
        0.51,
        "N*m/A",
        "paper",
        "K_e, PMSM torque constant (Table II)",
        "(0, 100]",
        "K_e > 0: current makes torque in the commanded sense",
    )
    gearbox_ratio: float = _p(
        40.0,
        "1",
        "paper",
        "G_gbx, HSS:LSS (Section II.B)",
        "(0, 1000]",
        "a speed ratio is positive (torques and speeds divide by it); 1000:1 is beyond any servo "
        "gearbox",
    )
    gearbox_efficiency: float = _p(
        0.70,
        "1",
        "paper",
        "eta_gbx, applied by power flow eta^M (eq. 3-4)",
        "(0, 1]",
        "a gearbox loses power (eta <= 1) and transmits some (eta > 0: the generating mode "
        "divides "
        "by it)",
    )
    motor_side_inertia_kgm2: float = _p(
        0.20,
        "kg*m^2",
        "chosen",
        "J_m at the LSS: rotor 1.25e-4 kg*m^2 reflected through 40^2 (eq. 5)",
        "(0, 1e3]",
        "an inertia is positive (the LSS acceleration divides by it)",
    )
    hss_viscous_Nms_per_rad: float = _p(
        1.0e-4,
        "N*m*s/rad",
        "chosen",
        "c_r, HSS viscous loss (eq. 2)",
        "[0, 10]",
        "a viscous loss dissipates (c_r >= 0)",
    )
    hss_friction_Nm: float = _p(
        0.02,
        "N*m",
        "chosen",
        "T_rf, rotor friction torque, 0.7 % of rated (eq. 2)",
        "[0, 100]",
        "a friction torque opposes motion (T_rf >= 0)",
    )
    hss_friction_speed_rad_s: float = _p(
        1.0,
        "rad/s",
        "chosen",
        "tanh smoothing speed of sign(omega_HSS) in eq. (2) and of the power-flow mode M",
        "(0, 1e3]",
        "a smoothing speed divides: > 0",
    )
    # Losses under load, identified from Table III's calibration set (drake_systems.table3_fit);
    # every default leaves eqs. (1)-(4) as the paper writes them.
    gearbox_generating_efficiency_ratio: float = _p(
        1.0,
        "1",
        "chosen",
        "eta_gen / eta_gbx: efficiency back-driven (M = -1) over the motoring eta_gbx "
        "(1: eq. 3 as printed, one eta both ways)",
        "[0.5, 1.4]",
        "a back-driven stage loses from half to all of the forward loss again; "
        "eta_gen = ratio * eta <= 1 is checked with eta",
    )
    gearbox_coulomb_friction_Nm: float = _p(
        0.0,
        "N*m",
        "chosen",
        "T_c, load-independent gearbox friction at the LSS: -T_c tanh(omega_HSS/w0) on T_LSS "
        "(0: declared model)",
        "[0, 50]",
        "a friction torque opposes motion (>= 0); 50 N*m at the LSS is 60 % of the "
        "actuator's rated output",
    )
    gearbox_load_friction_coefficient: float = _p(
        0.0,
        "1",
        "chosen",
        "mu_gbx, gearbox friction proportional to the transmitted torque: "
        "-mu G |T_HSS| tanh(omega_HSS/w0) on T_LSS (0: declared model)",
        "[0, 0.5]",
        "tooth friction grows with the load it carries (>= 0); above half the load "
        "no gearbox is rated",
    )
    torque_constant_ratio: float = _p(
        1.0,
        "1",
        "chosen",
        "K_e,motor / K_e: the motor's torque (and back-EMF) constant over the drive's K_e of "
        "Table II, which sets i_q* and the reported T_em (1: declared model)",
        "[0.6, 1.15]",
        "a PMSM's K_e is within +-10 % of its rating new and drops with magnet "
        "heating or demagnetisation, to ~0.6 for a damaged rotor",
    )
    lss_stiffness_Nm_per_rad: float = _p(
        3300.0,
        "N*m/rad",
        "paper",
        "k_LSS (eq. 7)",
        "(0, 1e8]",
        "a shaft is stiff (k > 0: the rocker torque of eq. 6 needs it)",
    )
    lss_damping_Nms_per_rad: float = _p(
        10.0,
        "N*m*s/rad",
        "paper",
        "c_LSS (eq. 6)",
        "(0, 1e5]",
        "the shaft twist relaxes at k_LSS/c_LSS (eq. 6-7): c_LSS > 0",
    )
    backlash_half_gap_rad: float = _p(
        0.01,
        "rad",
        "paper",
        "alpha, half backlash gap LSS-rocker (eq. 10); 0.02 for the early design",
        "[0, pi)",
        "a gap is >= 0 (0: no backlash); a key turning half a revolution free (2 alpha >= 2 pi) "
        "is "
        "no joint",
    )

    # --- PMSM servo drive, Table II ------------------------------------------------------
    stator_resistance_ohm: float = _p(
        0.6,
        "ohm",
        "chosen",
        "R_s, q-axis phase resistance (small: the paper's net power harvesting leaves little "
        "copper loss)",
        "[0, 100]",
        "a winding dissipates (R_s >= 0)",
    )
    q_inductance_H: float = _p(
        2.5e-3,
        "H",
        "chosen",
        "L_q; with Kp 12.3 V/A the current loop has ~780 Hz bandwidth",
        "(0, 10]",
        "L_q > 0: the current's rate divides by it",
    )
    dc_bus_voltage_V: float = _p(
        300.0,
        "V",
        "chosen",
        "DC link; |v_q| <= V_dc/sqrt(3)",
        "(0, 1e4]",
        "the drive needs a DC link voltage",
    )
    current_kp_V_per_A: float = _p(
        12.3,
        "V/A",
        "paper",
        "current PI proportional gain (Table II)",
        "(0, 1e4]",
        "a PI gain of the current loop: > 0 or the current is not controlled",
    )
    current_ti_s: float = _p(
        0.725e-3,
        "s",
        "paper",
        "current PI integral time (Table II)",
        "(0, 10]",
        "an integral time divides (Kp/Ti): > 0",
    )
    current_limit_continuous_A: float = _p(
        5.62,
        "A",
        "paper",
        "rated (continuous) current clamp (Table II)",
        "(0, 1e3]",
        "a current clamp is positive (at most the peak clamp, checked with it)",
    )
    current_limit_peak_A: float = _p(
        7.50,
        "A",
        "paper",
        "peak current clamp (Table II)",
        "(0, 1e3]",
        "a current clamp is positive and not below the continuous one",
    )
    velocity_kp_A_per_rad_s: float = _p(
        0.083 / RPM,
        "A/(rad/s)",
        "paper",
        "velocity PI gain 0.083 A/rpm (Table II)",
        "(0, 1e3]",
        "a PI gain of the speed loop: > 0",
    )
    velocity_ti_s: float = _p(
        6.0e-3,
        "s",
        "paper",
        "velocity PI integral time (Table II)",
        "(0, 10]",
        "an integral time divides: > 0",
    )
    speed_limit_rad_s: float = _p(
        3000.0 * RPM,
        "rad/s",
        "paper",
        "HSS speed limit 3000 rpm (Table II)",
        "(0, 1e5]",
        "a speed limit is positive",
    )
    acceleration_limit_rad_s2: float = _p(
        20000.0,
        "rad/s^2",
        "chosen",
        "HSS speed-reference slew limit (Section IV.B names one, no value)",
        "(0, 1e8]",
        "a slew limit is positive",
    )
    iq_filter_hz: float = _p(
        500.0,
        "Hz",
        "chosen",
        "first-order low-pass on i_q* against torque ripple (Section IV.B)",
        "(0, 1e5]",
        "a filter's corner frequency is positive",
    )
    position_kp_rad_s_per_rad: float = _p(
        40000.0 * RPM,
        "(rad/s)/rad",
        "paper",
        "position P 40000 rpm per rad of LSS error, output HSS speed (Table II)",
        "(0, 1e6]",
        "a position gain: > 0 or the position is not controlled",
    )
    peak_current_time_s: float = _p(
        2.0,
        "s",
        "chosen",
        "I^2t budget: the peak current may be held this long from cold before the clamp folds "
        "back "
        "to the continuous limit (typical servo-drive rating)",
        "(0, 1e4]",
        "the I^2t budget divides by it: > 0",
    )
    speed_reference_tracking_s: float = _p(
        0.5e-3,
        "s",
        "chosen",
        "time constant with which the slew-limited speed reference follows its command "
        "(continuous "
        "stand-in for the 8 kHz per-sample slew limiter)",
        "(0, 1]",
        "a time constant divides: > 0",
    )
    power_flow_smoothing_W: float = _p(
        2.0,
        "W",
        "chosen",
        "P0 of the smoothed power-flow mode M = tanh(T_HSS*omega_HSS/P0) in eq. (3)-(4)",
        "(0, 1e3]",
        "a smoothing power divides (tanh(P/P0)): > 0",
    )

    # --- Control (Section IV) -------------------------------------------------------------
    control_rate_hz: float = _p(
        200.0,
        "Hz",
        "paper",
        "microcontroller / SYNC rate (Section IV.C)",
        "[1, 8000]",
        "a sample rate (the controller and the periods divide by it); 1 Hz is the bridge's "
        "slowest "
        "SYNC; above the drive model's 8 kHz sample loop a command is not taken",
    )
    epsilon: float = _p(
        0.5,
        "1",
        "paper",
        "backlash compensation epsilon, hand-tuned on the rig (Section V.A)",
        "(0, 1]",
        "the describing-function ratio N_A/k_LSS of eq. (29): a dead zone only softens the shaft "
        "(<= 1), and the scheme applies 1/epsilon (> 0)",
    )

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            _check_number(f.name, value)
            rng = f.metadata["range"]
            if value not in rng:
                unit = f.metadata["unit"]
                raise ParameterError(
                    f"{f.name} = {value:.12g}{'' if unit == '1' else ' ' + unit} is outside its "
                    f"range {rng}: {rng.reason}"
                )
        _check_consistency(self)

    # --- Derived and lookup -----------------------------------------------------------------
    def with_overrides(
        self, overrides: Mapping[str, Any] | None = None, source: str = ""
    ) -> "Parameters":
        """A copy with ``{name: value}`` replaced (every value checked, see :func:`check_values`).

        ``KeyError`` for an unknown name, :class:`ParameterError` (a ``ValueError``) for a bad
        value; ``source`` (``"--set"``, a file name) prefixes the message."""
        if not overrides:
            return self
        return _apply(overrides, source, self)[1]

    def table(self) -> list[dict[str, Any]]:
        """One row per parameter: name, value, unit, source, description, range, range_reason."""
        rows = []
        for f in dataclasses.fields(self):
            meta = {k: v for k, v in f.metadata.items() if k != "range"}
            rng = f.metadata["range"]
            rows.append(
                {
                    "name": f.name,
                    "value": getattr(self, f.name),
                    **meta,
                    "range": str(rng),
                    "range_reason": rng.reason,
                }
            )
        return rows

    @classmethod
    def range_of(cls, name: str) -> Range:
        """The :class:`Range` of parameter ``name`` (``KeyError`` if there is none)."""
        for f in dataclasses.fields(cls):
            if f.name == name:
                return f.metadata["range"]
        raise KeyError(f"unknown parameter {name!r}")

    def as_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @property
    def back_emf_V_per_rad_s(self) -> float:
        """q-axis back-EMF per HSS rad/s: omega_e*psi = (2/3)*K_e*omega for T_em = 1.5*p*psi*i_q."""
        return self.torque_constant_Nm_per_A / 1.5

    @property
    def voltage_limit_V(self) -> float:
        return self.dc_bus_voltage_V / math.sqrt(3.0)


def _check_number(name: str, value: Any) -> None:
    if type(value) is float and value - value == 0.0:  # the common case, fast: finite float
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ParameterError(f"{name} = {_show(value)} is not a number")
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an int beyond float's range
        finite = False
    if not finite:
        raise ParameterError(
            f"{name} = {_show(value)} is not finite (its range is {Parameters.range_of(name)})"
        )


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _check_consistency(p: Parameters) -> None:
    """Ranges that depend on other parameters: the geometry must assemble at the static
    equilibrium, and the peak current clamp is not below the continuous one."""
    if p.current_limit_peak_A < p.current_limit_continuous_A:
        raise ParameterError(
            f"current_limit_peak_A = {p.current_limit_peak_A:g} A is below "
            f"current_limit_continuous_A = {p.current_limit_continuous_A:g} A"
        )
    if p.gearbox_efficiency * p.gearbox_generating_efficiency_ratio > 1.0:
        eta_gen = p.gearbox_efficiency * p.gearbox_generating_efficiency_ratio
        raise ParameterError(
            f"gearbox_generating_efficiency_ratio = "
            f"{p.gearbox_generating_efficiency_ratio:g} gives a back-driven "
            f"efficiency {eta_gen:g} > 1 with gearbox_efficiency = "
            f"{p.gearbox_efficiency:g}"
        )
    if p.strut_mount_radius_m > p.wishbone_length_m:
        raise ParameterError(
            f"strut_mount_radius_m = {p.strut_mount_radius_m:g} m is outside its range "
            f"(0, wishbone_length_m = {p.wishbone_length_m:g}] (E lies on the wishbone)"
        )
    # The four-bar must close over the whole wishbone travel the model covers (the polynomial
    # kinematics of drake_systems.rig), or its rocker angle is NaN there (hard points as in
    # drake_systems.geometry.Geometry.kinematics).
    th0 = p.wishbone_angle_eq_rad
    travel = [
        th0 + KINEMATICS_RANGE_RAD[0] + (KINEMATICS_RANGE_RAD[1] - KINEMATICS_RANGE_RAD[0]) * i / 40
        for i in range(41)
    ]  # every 10 mrad
    if not (-math.pi / 2 < travel[0] and travel[-1] < math.pi / 2):
        raise ParameterError(
            f"wishbone_angle_eq_rad = {th0:.12g} rad: its travel "
            f"{travel[0]:.4g}..{travel[-1]:.4g} "
            "rad "
            f"leaves (-pi/2, pi/2), where the wheel stops rising with the wishbone"
        )
    lo, hi = abs(p.rocker_length_m - p.pushrod_length_m), p.rocker_length_m + p.pushrod_length_m
    for th in travel:
        ey, ez = p.strut_mount_radius_m * math.cos(th), p.strut_mount_radius_m * math.sin(th)
        d = math.hypot(ey - p.rocker_pivot_y_m, ez - p.rocker_pivot_z_m)
        if not lo < d < hi:
            raise ParameterError(
                f"the rocker and pushrod do not assemble: |K - E| = {d:.4g} m at theta_LW = "
                f"{th:.3g} rad "
                f"(travel {travel[0]:.3g}..{travel[-1]:.3g} rad) is outside (|rocker_length_m - "
                "pushrod_length_m|, "
                f"rocker_length_m + pushrod_length_m) = ({lo:.4g}, {hi:.4g}) m"
            )
    ey, ez = p.strut_mount_radius_m * math.cos(th0), p.strut_mount_radius_m * math.sin(th0)
    gy, gz = ey - p.strut_top_y_m, ez - p.strut_top_z_m
    l_sd = math.hypot(gy, gz)
    # beta3 = d l_SD / d theta_LW: the coil-over strut must shorten as the wheel rises, so that
    # it carries the body's weight in compression (and the motion ratio beta3/beta2 is not 0).
    beta3 = (gy * -ez + gz * ey) / l_sd if l_sd > 0 else 0.0
    if not beta3 < 0:
        raise ParameterError(
            "the strut G-E does not compress as the wheel rises (d l_SD/d theta_LW = "
            f"{beta3:.4g} "
            "m/rad, "
            f"must be < 0): check strut_top_y_m, strut_top_z_m, strut_mount_radius_m"
        )


def check_values(
    values: Mapping[str, Any], source: str = "", base: Parameters | None = None
) -> dict[str, float]:
    """The one check of user-given parameter values (``--set``, ``--model`` files, sweeps).

    Every name must be a parameter, every value a finite number inside the parameter's
    :class:`Range`, and the values applied on ``base`` (default: the declared model) must be
    consistent with each other. Returns ``{name: float}``; raises ``KeyError`` (unknown name) or
    :class:`ParameterError` (one line naming the parameter, its value and its range), both
    prefixed with ``source`` (e.g. ``"--set"``, the file name) when given."""
    return _apply(values, source, base or DEFAULT)[0]


def _apply(
    values: Mapping[str, Any], source: str, base: Parameters
) -> tuple[dict[str, float], Parameters]:
    prefix = f"{source}: " if source else ""
    out: dict[str, float] = {}
    try:
        for name, value in values.items():
            if name not in _NAMES:
                raise KeyError(f"{prefix}unknown parameter {name!r}")
            _check_number(name, value)
            out[name] = float(value)
        return out, dataclasses.replace(base, **out)  # __post_init__: ranges and consistency
    except ParameterError as exc:
        raise ParameterError(f"{prefix}{exc}") from None


def parse_overrides(items: list[str] | tuple[str, ...], source: str = "--set") -> dict[str, float]:
    """``["name=value", ...]`` -> dict, checked with :func:`check_values`; ``ValueError``
    names the item."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ParameterError(f"{source} expects NAME=VALUE, got {item!r}")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ParameterError(f"{source} {name.strip()}: {value!r} is not a number") from None
    return check_values(out, source)


_NAMES = frozenset(f.name for f in dataclasses.fields(Parameters))
DEFAULT = Parameters()
#: Where ``pals residual --save-model`` files kept ``linkage_curvature`` before it was a parameter
OLD_CURVATURE_KEY = "model.linkage_curvature"


def load_parameter_file(path: str | os.PathLike) -> dict[str, float]:
    """Parameter values from a JSON file: ``{"parameters": {name: {"value": v} | v}}`` or
    ``{name: v}``.

    Every value is checked as ``--set`` values are (:func:`analysis.parameters.check_values`: a
    finite number inside the parameter's range, consistent with the rest of the model), so a
    bad file fails before any work starts. Raises ConfigError (one line naming the file, and the
    parameter, its value and its range); OSError (missing file, permissions) propagates for the
    CLI to report. An older ``pals residual`` file's ``"sensors"`` entry
    ``model.linkage_curvature`` is read as the parameter ``linkage_curvature``.
    """
    raw = Path(path).read_bytes()
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (ValueError, RecursionError) as exc:  # not UTF-8, not JSON, nested beyond the parser
        reason = exc if isinstance(exc, ValueError) else "nested too deeply"
        raise ConfigError(f"{path}: not a JSON parameter file ({reason})") from None
    rows = doc.get("parameters", doc) if isinstance(doc, dict) else None
    if not isinstance(rows, dict):
        raise ConfigError(f"{path}: expected an object of parameters")
    values = {
        name: row.get("value") if isinstance(row, dict) else row for name, row in rows.items()
    }
    # a pals residual file written before the curvature was a parameter: under "sensors"
    sensors = doc.get("sensors") if rows is not doc else None
    if isinstance(sensors, dict) and OLD_CURVATURE_KEY in sensors:
        values.setdefault("linkage_curvature", sensors[OLD_CURVATURE_KEY])
    try:
        return check_values(values, source=str(path))
    except KeyError as exc:
        raise ConfigError(f"{exc.args[0]} (see `pals model` for the names)") from None
