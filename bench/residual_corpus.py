"""A corpus of rig logs that the replay did not make, for judging ``pals residual``.

Each log has one undeclared ("hidden") effect or none, every declared parameter perturbed by up
to +-3 % (uniform, seeded), sensor noise and the CAN schema's quantization, at 200 Hz; the
manifest records what is hidden, in the parameter ``pals residual`` reports it in. Two
families of truth, both unlike ``drake_systems.replay``: **A**, the full Drake Diagram of
``pals simulate`` under a velocity-feedback torque controller of its own; **B**, an independent
linear-equivalent model from the paper's equations (:func:`family_b`, scipy ``solve_ivp``).
Logs are candump -L (frames by ``can_bridge.frame_encode``) or MCAP converted from it; a log
whose case and generator version are unchanged is not rebuilt. The families in full:
docs/residual.md.

    python bench/residual_corpus.py --out /tmp/pals_corpus [--quick] [--jobs 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from analysis.parameters import Parameters  # noqa: E402

#: Bumped whenever a change alters what a case of that family generates (invalidates its cache).
FAMILY_VERSION = {"A": 4, "B": 3}
GENERATOR_VERSION = max(FAMILY_VERSION.values())
RATE_HZ = 200.0  #: rig logger / SYNC rate
FINE_S = 1e-3  #: truth grid [s] (sensor delays are applied on it, then sampled at the SYNCs)
CAN_T0_S = 1.7e9  #: absolute time of the first SYNC in the candump [s]

#: Declared parameters perturbed by up to +-3 % in every log (masses, stiffnesses, damping,
#: actuator and motor constants, the rig's declared losses). Not perturbed: the geometry hard
#: points (measured to a fraction of a mm on a rig), the drive's configured gains and limits,
#: the smoothing constants of the model, gravity and the effects declared 0.
PERTURBED = (
    "sprung_mass_kg",
    "unsprung_mass_kg",
    "strut_stiffness_N_per_m",
    "strut_damping_Ns_per_m",
    "tyre_stiffness_N_per_m",
    "tyre_damping_Ns_per_m",
    "rocker_inertia_kgm2",
    "torque_constant_Nm_per_A",
    "gearbox_efficiency",
    "motor_side_inertia_kgm2",
    "hss_viscous_Nms_per_rad",
    "hss_friction_Nm",
    "lss_stiffness_Nm_per_rad",
    "lss_damping_Nms_per_rad",
    "backlash_half_gap_rad",
    "stator_resistance_ohm",
    "q_inductance_H",
)
PERTURBATION = 0.03

#: White measurement noise of the logged channels (standard deviation, SI): a few quantization
#: steps of the schema (accelerometer 1e-3 m/s^2, potentiometers 1e-5 m, encoder speed 1e-3
#: rad/s, LSS angle 1.2e-6 rad, current 5.6e-3 A).
NOISE = {
    "sprung_acceleration_m_s2": 0.02,
    "suspension_deflection_m": 2e-5,
    "hss_speed_rad_s": 0.02,
    "lss_angle_rad": 2e-6,
    "road_position_m": 1e-5,
    "iq_A": 0.01,
}

#: Hidden effects: name -> (parameter reported by ``pals residual``, two true values). Each within
#: its physical range (drake_systems.effects) and well outside the +-3 % nominal mismatch.
#: Declared values: rail/suspension friction 0 N, asymmetry 0 (a = 0.2: rebound 1.5x compression,
#: a = 0.4: 2.33x), k3 0 (5e7 / 1.5e8 N/m^3 add ~10 % / ~30 % to the strut force at a 2 cm
#: strut stroke), backlash 0.01 rad, eta 0.70, T_rf 0.02 N*m, c_r 1e-4 N*m*s/rad, k_LSS 3300
#: N*m/rad, m_s 320 kg, m_u 50 kg, k_t 275 kN/m, K_e 0.51 N*m/A; sensors: delay 0, gain 1,
#: offset 0.
EFFECTS: dict[str, tuple[str, tuple[float, float]]] = {
    "rail_friction": ("rail_friction_N", (40.0, 90.0)),
    "suspension_friction": ("suspension_friction_N", (100.0, 250.0)),
    "damper_asymmetry": ("strut_damping_asymmetry", (0.2, 0.4)),
    "spring_nonlinearity": ("strut_progressive_stiffness_N_per_m3", (5.0e7, 1.5e8)),
    "backlash_gap": ("backlash_half_gap_rad", (0.02, 0.015)),
    "gearbox_efficiency": ("gearbox_efficiency", (0.60, 0.85)),
    "hss_friction": ("hss_friction_Nm", (0.03, 0.05)),
    "hss_damping": ("hss_viscous_Nms_per_rad", (4e-4, 1e-3)),
    "shaft_stiffness": ("lss_stiffness_Nm_per_rad", (2400.0, 4300.0)),
    "sprung_mass": ("sprung_mass_kg", (355.0, 290.0)),
    "unsprung_mass": ("unsprung_mass_kg", (60.0, 42.0)),
    "tyre_stiffness": ("tyre_stiffness_N_per_m", (230000.0, 330000.0)),
    "torque_constant": ("torque_constant_Nm_per_A", (0.45, 0.58)),
    "sensor_delay": ("sensor.sprung_acceleration_m_s2.delay_s", (0.003, 0.006)),
    "sensor_gain": ("sensor.suspension_deflection_m.gain", (1.10, 0.92)),
    "sensor_offset": ("sensor.sprung_acceleration_m_s2.offset", (0.25, 0.10)),
}

#: Effects a 2 Hz harmonic shows (the others need the sweep's band): some of their logs are
#: harmonic.
HARMONIC_OK = (
    "rail_friction",
    "suspension_friction",
    "damper_asymmetry",
    "hss_friction",
    "sensor_delay",
    "sensor_offset",
    "torque_constant",
    "gearbox_efficiency",
)

#: Velocity-feedback torque controller: motor torque = K v_est, v_est the sprung velocity from a
#: leaky integral of the measured acceleration (time constant TAU: a 0.16 Hz high-pass), clamped
#: below the drive's continuous torque K_e I_cont = 2.87 N*m. The sign (positive torque compresses
#: the suspension, pushing the body down) makes it a skyhook: on the 2 Hz harmonic it brings the
#: body acceleration from 4.4 to ~1.6 m/s^2 RMS at ~2.4 A RMS.
SKYHOOK_GAIN_NM_PER_M_S = 8.0
SKYHOOK_TAU_S = 1.0
SKYHOOK_LIMIT_NM = 2.5

SWEEP_S = 50.0
HARMONIC_S = 30.0


@dataclass(frozen=True)
class Case:
    """One log of the corpus. ``effect`` None: clean (nominal mismatch only)."""

    name: str
    family: str  #: "A" (Drake Diagram) or "B" (independent paper model)
    road: str  #: "sweep" or "harmonic"
    duration_s: float
    fmt: str  #: "can" (candump -L) or "mcap"
    seed: int
    effect: str | None = None
    values: tuple[tuple[str, float], ...] = ()  #: hidden parameter(s) -> true value

    @property
    def filename(self) -> str:
        return f"{self.name}.{'log' if self.fmt == 'can' else 'mcap'}"

    def key(self) -> str:
        blob = json.dumps([FAMILY_VERSION[self.family], dataclasses.asdict(self)], sort_keys=True)
        return hashlib.blake2b(blob.encode(), digest_size=8).hexdigest()


def corpus_cases(quick: bool = False) -> list[Case]:
    """The corpus: every effect at two magnitudes (one log of each family), 8 clean logs.

    Most logs are 50 s sweeps; effects in ``HARMONIC_OK`` get a 30 s harmonic in one family;
    every third log is MCAP. ``quick``: 8 logs (4 effects, both families, 2 clean), 20 s sweeps.
    """
    cases: list[Case] = []
    seed = 100
    for i, (effect, (par, mags)) in enumerate(EFFECTS.items()):
        for j, mag in enumerate(mags):
            seed += 1
            family = "B" if (i + j) % 2 == 0 else "A"
            road = "harmonic" if effect in HARMONIC_OK and family == "A" else "sweep"
            fmt = "mcap" if seed % 3 == 0 else "can"
            cases.append(
                Case(
                    f"{effect}-{j + 1}-{family}",
                    family,
                    road,
                    HARMONIC_S if road == "harmonic" else SWEEP_S,
                    fmt,
                    seed,
                    effect,
                    ((par, mag),),
                )
            )
    for k in range(8):
        seed += 1
        family = "AB"[k % 2]
        road = "harmonic" if k in (2, 3) else "sweep"
        cases.append(
            Case(
                f"clean-{k + 1}-{family}",
                family,
                road,
                HARMONIC_S if road == "harmonic" else SWEEP_S,
                "mcap" if k in (1, 4) else "can",
                seed,
            )
        )
    if quick:
        keep = (
            "rail_friction-2",
            "suspension_friction-2",
            "sensor_delay-2",
            "hss_friction-1",
            "damper_asymmetry-1",
            "sprung_mass-1",
            "clean-1",
            "clean-2",
        )
        cases = [
            dataclasses.replace(c, road="sweep", duration_s=20.0, name=c.name + "-quick")
            for c in cases
            if c.name.rsplit("-", 1)[0] in keep
        ]
    return cases


# --------------------------------------------------------------------------------------------
# Parameters of a case
def perturbed_overrides(seed: int) -> dict[str, float]:
    """Every ``PERTURBED`` parameter scaled by U(1 - 3 %, 1 + 3 %), seeded."""
    rng = np.random.default_rng(seed)
    base = Parameters()
    return {
        n: getattr(base, n) * (1.0 + rng.uniform(-PERTURBATION, PERTURBATION)) for n in PERTURBED
    }


def case_parameters(case: Case) -> tuple[Parameters, dict[str, float], dict[str, float]]:
    """(true plant Parameters, the perturbation overrides, sensor corrections) of a case."""
    over = perturbed_overrides(case.seed)
    plant = {k: v for k, v in case.values if not k.startswith("sensor.")}
    sensors = {k: v for k, v in case.values if k.startswith("sensor.")}
    return Parameters().with_overrides({**over, **plant}), over, sensors


def road_spec(case: Case):
    from analysis.roads import RoadSpec

    return RoadSpec(kind=case.road)


# --------------------------------------------------------------------------------------------
# The controller (both families)
class SkyhookLaw:
    """Discrete velocity feedback at the SYNC rate: ``step(a_measured) -> target torque [N*m]``."""

    def __init__(self, period_s: float = 1.0 / RATE_HZ):
        self.period_s = period_s
        self.v_est = 0.0

    def step(self, accel_m_s2: float) -> float:
        self.v_est = self.v_est * (1.0 - self.period_s / SKYHOOK_TAU_S) + self.period_s * accel_m_s2
        return float(
            min(max(SKYHOOK_GAIN_NM_PER_M_S * self.v_est, -SKYHOOK_LIMIT_NM), SKYHOOK_LIMIT_NM)
        )


def _skyhook_system(period_s: float, torque_scale: float = 1.0):
    from pydrake.systems.framework import BasicVector, LeafSystem

    from analysis.schema import MODE_TORQUE

    class VelocityFeedback(LeafSystem):
        """SkyhookLaw as a Drake system: input sprung acceleration, state output the drive command
        (its torque times ``torque_scale``)."""

        def __init__(self):
            super().__init__()
            self.law = SkyhookLaw(period_s)
            self.accel = self.DeclareVectorInputPort("sprung_acceleration", BasicVector(1))
            self._v = self.DeclareDiscreteState(1)
            self._cmd = self.DeclareDiscreteState(3)  # [mode, target torque, target angle]
            self.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, self._update)
            self.command = self.DeclareStateOutputPort("drive_command", self._cmd)

        def _update(self, context, state):
            self.law.v_est = float(context.get_discrete_state(self._v).get_value()[0])
            torque = self.law.step(float(self.accel.Eval(context)[0]))
            state.set_value(self._v, [self.law.v_est])
            state.set_value(self._cmd, [MODE_TORQUE, torque * torque_scale, 0.0])

    return VelocityFeedback()


# --------------------------------------------------------------------------------------------
# Family A: the Drake Diagram
def family_a(case: Case, params: Parameters) -> dict[str, np.ndarray]:
    """Truth on the 1 kHz grid from the full Diagram (``pals simulate``'s) under the skyhook.

    The Diagram's drive turns a torque target into current with the plant's K_e; a real drive
    uses its configured (declared) constant, so the target is scaled by K_e,true / K_e,declared
    on its way in (and the log carries what the controller sent).
    """
    from analysis.schema import TOPICS_BY_NAME
    from drake_systems import diagram as D

    def wire(builder, handles, p):
        system = builder.AddNamedSystem("scheme", _skyhook_system(handles.control_period_s, scale))
        builder.Connect(handles.signal_port(["sprung_acceleration_m_s2"]), system.accel)
        handles.connect_drive_command(system.command, latency_periods=1)

    scale = params.torque_constant_Nm_per_A / Parameters().torque_constant_Nm_per_A
    built = D.build_diagram(
        params,
        road_spec(case),
        scheme="velocity_feedback",
        duration_s=case.duration_s,
        log_period_s=FINE_S,
        scheme_factory=wire,
    )
    out = D.simulate(built, case.duration_s)
    sig: dict[str, np.ndarray] = {}
    for topic, names in (
        ("/rig/body", ["sprung_acceleration_m_s2"]),
        ("/rig/suspension", ["suspension_deflection_m"]),
        ("/rig/road", ["road_position_m"]),
        ("/actuator/shaft", ["lss_angle_rad"]),
        ("/actuator/drive", ["hss_speed_rad_s", "iq_A", "target_torque_Nm"]),
    ):
        t, values = out[topic]
        for n in names:
            sig[n] = values[:, TOPICS_BY_NAME[topic].signal_names.index(n)]
        sig["time_s"] = t
    # the drive's input is the command after its SYNC of latency: the RPDO carrying it was sent
    # at the SYNC before (shift it back one period for the log)
    step = int(round(1.0 / RATE_HZ / FINE_S))
    sent = sig["target_torque_Nm"] / scale
    sig["target_torque_Nm"] = np.concatenate([sent[step:], np.full(step, sent[-1])])
    return sig


# --------------------------------------------------------------------------------------------
# Family B: an independent model from the paper's equations
#: Paper, Section III: equivalents at static equilibrium (N/m, N*s/m, N/m).
K_SD_EQ, C_SD_EQ, K_LSS_EQ = 57986.0, 2029.0, 211200.0
CURRENT_LOOP_S = (
    0.5e-3  #: first-order closed current loop (drive bandwidth ~780 Hz and its i_q* filter)
)
W0_RAD_S = 0.5  #: regularisation of sign(omega_HSS) in eq. (2) [rad/s]
P0_W = 0.5  #: regularisation of M = sign(T_HSS omega_HSS) in eq. (4) [W]
V0_M_S = 0.002  #: regularisation of the Coulomb frictions and of the damper blend [m/s]


def family_b(
    case: Case, params: Parameters, sensor_noise_seed: int | None = None
) -> dict[str, np.ndarray]:
    """Truth on the 1 kHz grid from the linear-equivalent quarter car and eqs. (1)-(10).

    States [z_s, v_s, z_u, v_u, theta_m (motor-side LSS angle), omega_m, theta_b (eq. 10's
    backlash angle), i_q]. Deflection dl = z_u - z_s (compression +); the rocker follows the
    deflection, theta_RC = r dl with r = sqrt(k_LSS^eq / k_LSS) (eq. 20, 8.0 rad/m), and its
    torque T_s acts on the deflection as r T_s (eq. 18; the rocker's own inertia, 0.13 kg at the
    deflection, is neglected). The paper's equivalents are scaled by the case's k_SD, c_SD,
    k_LSS against the declared values. The controller samples the noisy accelerometer at each
    SYNC; its torque reaches the drive at the next SYNC; the drive turns torque into current with
    the declared K_e (its configuration), the motor makes K_e,true i_q.
    """
    from scipy.integrate import solve_ivp

    from analysis.roads import road_at

    p, d0 = params, Parameters()
    r = math.sqrt(K_LSS_EQ / d0.lss_stiffness_Nm_per_rad)
    rho = math.sqrt(C_SD_EQ / d0.strut_damping_Ns_per_m)  # strut stroke per deflection (eq. 15)
    k_eq = K_SD_EQ * p.strut_stiffness_N_per_m / d0.strut_stiffness_N_per_m
    c_eq = C_SD_EQ * p.strut_damping_Ns_per_m / d0.strut_damping_Ns_per_m
    a_asym, k3 = p.strut_damping_asymmetry, p.strut_progressive_stiffness_N_per_m3
    m_s, m_u, k_t, c_t = (
        p.sprung_mass_kg,
        p.unsprung_mass_kg,
        p.tyre_stiffness_N_per_m,
        p.tyre_damping_Ns_per_m,
    )
    weight = (m_s + m_u) * p.gravity_m_s2
    f_rail, f_susp = p.rail_friction_N, p.suspension_friction_N
    G, eta, J_m = p.gearbox_ratio, p.gearbox_efficiency, p.motor_side_inertia_kgm2
    log_eta = math.log(eta)
    c_r, T_rf, K_e = p.hss_viscous_Nms_per_rad, p.hss_friction_Nm, p.torque_constant_Nm_per_A
    k_l, c_l, alpha = p.lss_stiffness_Nm_per_rad, p.lss_damping_Nms_per_rad, p.backlash_half_gap_rad
    i_peak = p.current_limit_peak_A

    # road on a fine grid, linearly interpolated inside the right-hand side
    dt_road = 1e-4
    t_road = dt_road * np.arange(int(round(case.duration_s / dt_road)) + 2)
    z_road, zd_road = (np.asarray(a, float).tolist() for a in road_at(road_spec(case), t_road))

    def road(t):
        x = t / dt_road
        i = min(int(x), len(z_road) - 2)
        f = x - i
        return z_road[i] + f * (z_road[i + 1] - z_road[i]), zd_road[i] + f * (
            zd_road[i + 1] - zd_road[i]
        )

    def forces(t, y, i_cmd):
        z_s, v_s, z_u, v_u, th_m, w_m, th_b, i_q = y
        z_r, zd_r = road(t)
        dl, dl_dot = z_u - z_s, v_u - v_s
        # elastic LSS with backlash, eqs. (6), (9), (10)
        th_b = min(max(th_b, -alpha), alpha)
        d, d_dot = th_m - r * dl, w_m - r * dl_dot
        f = d_dot + k_l / c_l * (d - th_b)
        if th_b >= alpha:
            thb_dot = min(0.0, f)
        elif th_b <= -alpha:
            thb_dot = max(0.0, f)
        else:
            thb_dot = f
        T_s = k_l * (d - th_b) + c_l * (d_dot - thb_dot)
        # motor and gearbox, eqs. (1)-(5)
        w_h = G * w_m
        T_hss = K_e * i_q - (c_r * abs(w_h) + T_rf) * math.tanh(w_h / W0_RAD_S)
        M = math.tanh(T_hss * w_h / P0_W)
        T_lss = G * T_hss * math.exp(M * log_eta)
        # suspension (linear equivalent) and the rig's extra forces
        v_strut = -rho * dl_dot  # strut extension rate (rebound > 0)
        c_eff = c_eq * (1.0 + a_asym * math.tanh(v_strut / V0_M_S))
        stroke = rho * dl
        F_sd = (
            k_eq * dl + c_eff * dl_dot + rho * k3 * stroke**3 + f_susp * math.tanh(dl_dot / V0_M_S)
        )
        F_c = r * T_s - F_sd  # net force compressing the suspension
        F_t = max(
            k_t * (z_r - z_u) + c_t * (zd_r - v_u), -weight
        )  # tyre leaves the road at 0 total load
        a_s = (-F_c - f_rail * math.tanh(v_s / V0_M_S)) / m_s
        a_u = (F_c + F_t) / m_u
        i_ref = min(max(i_cmd, -i_peak), i_peak)
        return (
            v_s,
            a_s,
            v_u,
            a_u,
            w_m,
            (T_lss - T_s) / J_m,
            thb_dot,
            (i_ref - i_q) / CURRENT_LOOP_S,
        )

    period = 1.0 / RATE_HZ
    n_sync = int(round(case.duration_s * RATE_HZ))
    sub = int(round(period / FINE_S))
    n = n_sync * sub + 1
    states = np.zeros((n, 8))
    accel = np.zeros(n)
    cmd_log = np.zeros(n)
    y = np.zeros(8)
    law = SkyhookLaw(period)
    rng = np.random.default_rng(
        sensor_noise_seed if sensor_noise_seed is not None else case.seed + 7
    )
    applied, pending = 0.0, 0.0
    for k in range(n_sync):
        t0 = k * period
        # SYNC k: the command sent at SYNC k-1 takes effect; the controller samples and computes
        applied = pending
        a_now = forces(t0, y, applied / d0.torque_constant_Nm_per_A)[1]
        pending = law.step(a_now + rng.normal(0.0, NOISE["sprung_acceleration_m_s2"]))
        i_cmd = applied / d0.torque_constant_Nm_per_A
        t_eval = t0 + FINE_S * np.arange(sub + 1)
        sol = solve_ivp(
            lambda t, s: forces(t, s, i_cmd),
            (t0, t0 + period),
            y,
            method="RK45",
            t_eval=t_eval,
            rtol=1e-7,
            atol=1e-9,
            max_step=period,
        )
        if not sol.success:
            raise RuntimeError(f"{case.name}: solve_ivp failed at t = {t0:.3f} s: {sol.message}")
        ys = sol.y.T
        rows = slice(k * sub, k * sub + sub)
        states[rows] = ys[:-1]
        cmd_log[rows] = pending
        for j in range(sub):
            accel[k * sub + j] = forces(t_eval[j], ys[j], i_cmd)[1]
        y = ys[-1].copy()
        y[6] = min(max(y[6], -alpha), alpha)
    states[-1] = y
    accel[-1] = forces(n_sync * period, y, pending / d0.torque_constant_Nm_per_A)[1]
    cmd_log[-1] = pending
    t = FINE_S * np.arange(n)
    z_r = np.asarray(road_at(road_spec(case), t)[0], float)
    return {
        "time_s": t,
        "sprung_acceleration_m_s2": accel,
        "suspension_deflection_m": states[:, 2] - states[:, 0],
        "road_position_m": z_r,
        "lss_angle_rad": states[:, 4],
        "hss_speed_rad_s": G * states[:, 5],
        "iq_A": states[:, 7],
        "target_torque_Nm": cmd_log,
    }


# --------------------------------------------------------------------------------------------
# Sensors, noise, the CAN log
def measured(
    case: Case, truth: dict[str, np.ndarray], sensors: dict[str, float]
) -> dict[str, np.ndarray]:
    """What the rig logger records at the SYNCs: sensor effects (on the 1 kHz truth), noise."""
    t = truth["time_s"]
    sig = {k: np.asarray(v, float).copy() for k, v in truth.items()}
    for key, value in sensors.items():
        _, name, kind = key.split(".")
        if kind == "delay_s":
            sig[name] = np.interp(t - value, t, sig[name], left=sig[name][0])
        elif kind == "gain":
            sig[name] = sig[name] * value
        elif kind == "offset":
            sig[name] = sig[name] + value
        else:
            raise KeyError(key)
    step = int(round(1.0 / RATE_HZ / FINE_S))
    out = {k: v[::step] for k, v in sig.items()}
    rng = np.random.default_rng(case.seed)
    for name, sd in NOISE.items():
        out[name] = out[name] + rng.normal(0.0, sd, out[name].size)
    # the drive reports T_em from the measured current with its configured (declared) K_e
    out["electromagnetic_torque_Nm"] = Parameters().torque_constant_Nm_per_A * out["iq_A"]
    return out


def to_frames(sig: dict[str, np.ndarray], t0: float = CAN_T0_S):
    """The rig's CAN traffic at 200 Hz, each payload encoded through the project's DBC (scaled,
    rounded, saturated to the field's range: ``can_bridge.frame_encode``): SYNC, the
    controller's RPDO1/RPDO2 (torque target, mode 10) and the drive's and rig I/O's TPDOs, in
    bus order after each SYNC."""
    from can_bridge.frame_encode import torque_mode_traffic

    return torque_mode_traffic(sig, t0)


def write_log(case: Case, sig: dict[str, np.ndarray], out_dir: Path) -> Path:
    """candump -L via the rig logger's writer; MCAP from that candump through ``pals convert``'s
    path."""
    from can_bridge.convert import convert_log
    from can_bridge.logfiles import write_frames

    path = out_dir / case.filename
    frames = to_frames(sig)
    if case.fmt == "can":
        tmp = path.with_name(path.name + ".partial.log")
        write_frames(frames, tmp)
        os.replace(tmp, path)
    else:
        tmp = path.with_name(path.stem + ".candump.partial.log")
        write_frames(frames, tmp)
        try:
            convert_log(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    return path


def simulate_case(case: Case) -> dict[str, np.ndarray]:
    """Measured signals of a case at 200 Hz (noise in, not yet quantized)."""
    params, _, sensors = case_parameters(case)
    truth = family_a(case, params) if case.family == "A" else family_b(case, params)
    return measured(case, truth, sensors)


def manifest_entry(case: Case, path: Path, wall_s: float | None = None) -> dict:
    _, over, _ = case_parameters(case)
    entry = {
        "name": case.name,
        "path": str(path),
        "format": case.fmt,
        "family": case.family,
        "road": case.road,
        "duration_s": case.duration_s,
        "seed": case.seed,
        "effect": case.effect,
        "parameters": dict(case.values),
        "declared": {k: _declared(k) for k, _ in case.values},
        "perturbed": over,
        "key": case.key(),
    }
    if wall_s is not None:
        entry["generate_s"] = round(wall_s, 2)
    return entry


def _declared(name: str) -> float:
    if name.startswith("sensor."):
        return 1.0 if name.endswith(".gain") else 0.0
    return float(getattr(Parameters(), name))


def build_case(case: Case, out_dir: str) -> dict:
    t0 = time.perf_counter()
    path = write_log(case, simulate_case(case), Path(out_dir))
    return manifest_entry(case, path, time.perf_counter() - t0)


def generate(
    out_dir: str | os.PathLike,
    quick: bool = False,
    jobs: int = 2,
    names: list[str] | None = None,
    progress=None,
) -> dict:
    """Build every missing or stale log of the corpus into ``out_dir``; returns the manifest.

    The manifest (``manifest.json``) is rewritten after each log, so a partial corpus is usable.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mpath = out / "manifest.json"
    old = {}
    if mpath.exists():
        try:
            old = {e["name"]: e for e in json.loads(mpath.read_text())["logs"]}
        except (ValueError, KeyError):
            old = {}
    cases = corpus_cases(quick)
    if names:
        cases = [c for c in cases if c.name in names]
    done = {
        c.name: old[c.name]
        for c in cases
        if c.name in old and old[c.name].get("key") == c.key() and (out / c.filename).exists()
    }
    todo = [c for c in cases if c.name not in done]

    def save():
        # every log of the corpus that is built (a run limited to some names keeps the others),
        # then entries of other corpora (--quick) sharing the directory
        entries = []
        for c in corpus_cases(quick):
            e = done.get(c.name) or old.get(c.name)
            if e is not None and e.get("key") == c.key() and Path(e["path"]).exists():
                entries.append(e)
        names_here = {e["name"] for e in entries}
        others = [
            e
            for n, e in old.items()
            if n not in names_here
            and Path(e["path"]).exists()
            and n not in {c.name for c in corpus_cases(quick)}
        ]
        doc = {"generator_version": GENERATOR_VERSION, "rate_hz": RATE_HZ, "logs": entries + others}
        tmp = mpath.with_suffix(".json.partial")
        tmp.write_text(json.dumps(doc, indent=1))
        os.replace(tmp, mpath)
        return doc

    say = progress or (lambda msg: None)
    if jobs <= 1:
        for c in todo:
            done[c.name] = build_case(c, str(out))
            say(f"{c.name}: {done[c.name]['generate_s']:.1f} s")
            save()
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(build_case, c, str(out)): c for c in todo}
            from concurrent.futures import as_completed

            for fut in as_completed(futures):
                c = futures[fut]
                done[c.name] = fut.result()
                say(f"{c.name}: {done[c.name]['generate_s']:.1f} s")
                save()
    return save()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--out", default="/tmp/pals_corpus", help="corpus directory (manifest.json and the logs)"
    )
    ap.add_argument("--quick", action="store_true", help="the 8-log 20 s subset")
    ap.add_argument(
        "--jobs", type=int, default=2, help="logs built in parallel (at most 2 on the rig PC)"
    )
    ap.add_argument("--only", default="", help="comma-separated case names")
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    args = ap.parse_args(argv)
    if args.list:
        for c in corpus_cases(args.quick):
            print(
                f"{c.name:<28s} {c.family} {c.road:<8s} {c.duration_s:4.0f} s {c.fmt:<4s} "
                f"{dict(c.values)}"
            )
        return 0
    t0 = time.perf_counter()
    doc = generate(
        args.out,
        args.quick,
        max(1, min(args.jobs, 2)),
        [n for n in args.only.split(",") if n] or None,
        progress=lambda m: print(m, flush=True),
    )
    print(f"{len(doc['logs'])} logs in {args.out} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
