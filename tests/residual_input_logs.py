"""Rig logs as another rig would send them, for ``tests/test_residual_inputs.py``.

The truth is not the replay: a linear-equivalent quarter car with the paper's motor, gearbox and
backlash shaft (the equations of ``bench/residual_corpus.py``'s family B, written again here as
one numba kernel, fixed-step RK4 at 0.1 ms), its current through a first-order loop behind a
velocity-feedback torque controller sampled at the SYNC rate, with an open-loop excitation.
:func:`simulate` gives the signals at the SYNC instants (noise added); :func:`bus` the frames a
rig of that rate sends (drive enabled late, foreign traffic, losses, duplicates, a gap);
:func:`write` a candump -L (this module's own text), or ASC/BLF through python-can's writers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from analysis.parameters import Parameters

#: Paper, Section III: linear equivalents at static equilibrium (N/m, N*s/m, N*m/rad).
K_SD_EQ, C_SD_EQ, K_LSS_EQ = 57986.0, 2029.0, 211200.0
STEP_S = 1e-4  #: RK4 step of the truth [s]
CURRENT_LOOP_S = 0.5e-3  #: first-order closed current loop of the drive [s]
W0_RAD_S, P0_W, V0_M_S = 0.5, 0.5, 0.002  #: regularisations of sign() (speed, power, velocity)
#: road: (amplitude [m], frequency [Hz], phase [rad]), faded in over ROAD_RAMP_S
ROAD = ((0.01375, 2.0, 0.0), (0.004, 1.1, 0.3), (0.003, 5.3, 0.7))
ROAD_RAMP_S = 0.5
#: open-loop excitation torque added to the feedback: (amplitude [N*m], frequency [Hz], phase)
EXCITATION = ((0.6, 1.3, 0.0), (0.4, 3.7, 1.0), (0.25, 7.9, 2.0))
SKYHOOK_GAIN_NM_PER_M_S, SKYHOOK_TAU_S, TORQUE_LIMIT_NM = 8.0, 1.0, 2.5
#: white noise of the logged channels (standard deviation, SI): a few quantization steps
NOISE = {
    "sprung_acceleration_m_s2": 0.02,
    "suspension_deflection_m": 2e-5,
    "hss_speed_rad_s": 0.02,
    "lss_angle_rad": 2e-6,
    "road_position_m": 1e-5,
    "iq_A": 0.01,
}
#: declared values off by a few % in every log (a rig no one measured exactly)
MISMATCH = {
    "sprung_mass_kg": 1.02,
    "unsprung_mass_kg": 0.98,
    "strut_stiffness_N_per_m": 1.03,
    "strut_damping_Ns_per_m": 0.97,
    "tyre_stiffness_N_per_m": 1.02,
    "torque_constant_Nm_per_A": 0.98,
    "gearbox_efficiency": 1.02,
}
#: the declared values a random nominal mismatch (:func:`random_mismatch`) perturbs
MISMATCH_NAMES = (
    "sprung_mass_kg",
    "unsprung_mass_kg",
    "strut_stiffness_N_per_m",
    "strut_damping_Ns_per_m",
    "tyre_stiffness_N_per_m",
    "lss_stiffness_Nm_per_rad",
    "torque_constant_Nm_per_A",
)
EPOCH_S = 1.767e9  #: absolute time of a log's first frame (epoch seconds, Jan 2026)


def _vector(p: Parameters) -> np.ndarray:
    d0 = Parameters()
    r = math.sqrt(K_LSS_EQ / d0.lss_stiffness_Nm_per_rad)
    rho = math.sqrt(C_SD_EQ / d0.strut_damping_Ns_per_m)
    return np.array(
        [
            r,
            rho,
            K_SD_EQ * p.strut_stiffness_N_per_m / d0.strut_stiffness_N_per_m,
            C_SD_EQ * p.strut_damping_Ns_per_m / d0.strut_damping_Ns_per_m,
            p.strut_damping_asymmetry,
            p.strut_progressive_stiffness_N_per_m3,
            p.sprung_mass_kg,
            p.unsprung_mass_kg,
            p.tyre_stiffness_N_per_m,
            p.tyre_damping_Ns_per_m,
            (p.sprung_mass_kg + p.unsprung_mass_kg) * p.gravity_m_s2,
            p.rail_friction_N,
            p.suspension_friction_N,
            p.gearbox_ratio,
            math.log(p.gearbox_efficiency),
            p.motor_side_inertia_kgm2,
            p.hss_viscous_Nms_per_rad,
            p.hss_friction_Nm,
            p.torque_constant_Nm_per_A,
            p.lss_stiffness_Nm_per_rad,
            p.lss_damping_Nms_per_rad,
            p.backlash_half_gap_rad,
            p.current_limit_peak_A,
        ]
    )


@numba.njit(cache=True)
def _road(t, road):
    """Cam displacement and speed [m, m/s]: the sum of ``road``'s sines, or with a row of
    frequency < 0, the linear chirp 0 -> |f| Hz over ``road[0, 2]`` s of amplitude road[0, 0]
    (phase road[0, 3] at t = 0 when given)."""
    ramp, dramp = (t / ROAD_RAMP_S, 1.0 / ROAD_RAMP_S) if t < ROAD_RAMP_S else (1.0, 0.0)
    z, zd = 0.0, 0.0
    if road[0, 1] < 0.0:  # the chirp (a 4th column: its phase at t = 0 [rad])
        rate = -road[0, 1] / road[0, 2]  # [Hz/s]
        phase = 2.0 * math.pi * 0.5 * rate * t * t + (road[0, 3] if road.shape[1] > 3 else 0.0)
        z = road[0, 0] * math.sin(phase)
        zd = road[0, 0] * math.cos(phase) * 2.0 * math.pi * rate * t
        return ramp * z, ramp * zd + dramp * z
    for k in range(road.shape[0]):
        w = 2.0 * math.pi * road[k, 1]
        s, c = math.sin(w * t + road[k, 2]), math.cos(w * t + road[k, 2])
        z += road[k, 0] * s
        zd += road[k, 0] * w * c
    return ramp * z, ramp * zd + dramp * z


@numba.njit(cache=True)
def _rhs(t, y, i_ref, P, road, dy):
    """States [z_s, v_s, z_u, v_u, theta_m, omega_m, theta_b, i_q]; returns a_s [m/s^2]."""
    r, rho, k_eq, c_eq, a_asym, k3 = P[0], P[1], P[2], P[3], P[4], P[5]
    m_s, m_u, k_t, c_t, weight, f_rail, f_susp = P[6], P[7], P[8], P[9], P[10], P[11], P[12]
    G, log_eta, J_m, c_r, T_rf, K_e = P[13], P[14], P[15], P[16], P[17], P[18]
    k_l, c_l, alpha, i_peak = P[19], P[20], P[21], P[22]
    z_s, v_s, z_u, v_u, th_m, w_m, th_b, i_q = y[0], y[1], y[2], y[3], y[4], y[5], y[6], y[7]
    z_r, zd_r = _road(t, road)
    dl, dl_dot = z_u - z_s, v_u - v_s  # deflection, compression positive
    th_b = min(max(th_b, -alpha), alpha)  # backlash angle of the LSS key
    d, d_dot = th_m - r * dl, w_m - r * dl_dot
    f = d_dot + k_l / c_l * (d - th_b)
    thb_dot = min(0.0, f) if th_b >= alpha else (max(0.0, f) if th_b <= -alpha else f)
    T_s = k_l * (d - th_b) + c_l * (d_dot - thb_dot)
    w_h = G * w_m
    T_hss = K_e * i_q - (c_r * abs(w_h) + T_rf) * math.tanh(w_h / W0_RAD_S)
    T_lss = G * T_hss * math.exp(math.tanh(T_hss * w_h / P0_W) * log_eta)
    v_strut = -rho * dl_dot
    c_eff = c_eq * (1.0 + a_asym * math.tanh(v_strut / V0_M_S))
    F_sd = (
        k_eq * dl
        + c_eff * dl_dot
        + rho * k3 * (rho * dl) ** 3
        + f_susp * math.tanh(dl_dot / V0_M_S)
    )
    F_c = r * T_s - F_sd
    F_t = max(k_t * (z_r - z_u) + c_t * (zd_r - v_u), -weight)
    a_s = (-F_c - f_rail * math.tanh(v_s / V0_M_S)) / m_s
    dy[0], dy[1], dy[2], dy[3] = v_s, a_s, v_u, (F_c + F_t) / m_u
    dy[4], dy[5], dy[6] = w_m, (T_lss - T_s) / J_m, thb_dot
    dy[7] = (min(max(i_ref, -i_peak), i_peak) - i_q) / CURRENT_LOOP_S
    return a_s


@numba.njit(cache=True)
def _run(
    P, road, exc, period, n_sync, n_sub, enable_k, k_e_declared, accel_noise, accel_delay, out
):
    """One row of ``out`` per SYNC: [a_s, dl, theta_m, omega_hss, i_q, z_r, torque target].

    a_s is what the accelerometer reports, ``accel_delay`` [s] late (linear between the RK4
    steps; 0 before the start, the rig at rest); the controller reads that too."""
    h = period / n_sub
    hist = np.zeros(n_sync * n_sub + 1)  # true a_s at every RK4 step [m/s^2]
    y = np.zeros(8)
    k1, k2, k3, k4, tmp = np.zeros(8), np.zeros(8), np.zeros(8), np.zeros(8), np.zeros(8)
    v_est, pending = 0.0, 0.0
    for k in range(n_sync):
        t0 = k * period
        enabled = k >= enable_k
        applied = pending if enabled else 0.0  # the command of SYNC k-1 takes effect now
        i_ref = applied / k_e_declared  # the drive's configured K_e
        if not enabled:
            y[7] = 0.0  # a disabled drive's windings carry no current
        hist[k * n_sub] = _rhs(t0, y, i_ref, P, road, k1)
        a_now = hist[k * n_sub]
        if accel_delay > 0.0:
            x = (t0 - accel_delay) / h
            if x <= 0.0:
                a_now = 0.0
            else:
                i = int(math.floor(x))
                a_now = hist[i] + (x - i) * (hist[i + 1] - hist[i])
        # the controller samples the (noisy) accelerometer at the SYNC
        v_est = v_est * (1.0 - period / SKYHOOK_TAU_S) + period * (a_now + accel_noise[k])
        cmd = SKYHOOK_GAIN_NM_PER_M_S * v_est
        for j in range(exc.shape[0]):
            cmd += exc[j, 0] * math.sin(2.0 * math.pi * exc[j, 1] * t0 + exc[j, 2])
        pending = min(max(cmd, -TORQUE_LIMIT_NM), TORQUE_LIMIT_NM) if enabled else 0.0
        z_r, _ = _road(t0, road)
        out[k, 0], out[k, 1], out[k, 2] = a_now, y[2] - y[0], y[4]
        out[k, 3], out[k, 4], out[k, 5], out[k, 6] = P[13] * y[5], y[7], z_r, pending
        for s in range(n_sub):
            t = t0 + s * h
            hist[k * n_sub + s] = _rhs(t, y, i_ref, P, road, k1)
            for i in range(8):
                tmp[i] = y[i] + 0.5 * h * k1[i]
            _rhs(t + 0.5 * h, tmp, i_ref, P, road, k2)
            for i in range(8):
                tmp[i] = y[i] + 0.5 * h * k2[i]
            _rhs(t + 0.5 * h, tmp, i_ref, P, road, k3)
            for i in range(8):
                tmp[i] = y[i] + h * k3[i]
            _rhs(t + h, tmp, i_ref, P, road, k4)
            for i in range(8):
                y[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
            y[6] = min(max(y[6], -P[21]), P[21])
            if not enabled:
                y[7] = 0.0


def random_mismatch(seed: int, spread: float = 0.03) -> dict[str, float]:
    """Factors on :data:`MISMATCH_NAMES`, each uniform in 1 +- ``spread``, seeded."""
    rng = np.random.default_rng(seed)
    return {k: float(f) for k, f in zip(MISMATCH_NAMES, rng.uniform(-spread, spread, 7) + 1.0)}


def simulate(
    duration_s: float,
    rate_hz: float = 200.0,
    plant: dict[str, float] | None = None,
    enable_at_s: float = 0.0,
    seed: int = 0,
    sweep: bool = False,
    *,
    excitation: bool = True,
    mismatch: dict[str, float] | None = None,
    accel_delay_s: float = 0.0,
    sweep_phase_rad: float = 0.0,
) -> dict[str, np.ndarray]:
    """What the rig's sensors report at each SYNC [SI, schema names] over ``duration_s``.

    ``plant``: true values that differ from the declared ones (the hidden effect), on top of
    ``mismatch`` (factors on declared values; None: :data:`MISMATCH`); ``enable_at_s``: the
    drive carries no current before this time [s]; ``sweep``: the road is a 0 -> 2.5 Hz chirp
    over the log (2.75 cm peak-to-peak, phase ``sweep_phase_rad`` at t = 0), not :data:`ROAD`;
    ``excitation``: the open-loop torque :data:`EXCITATION` is added to the feedback;
    ``accel_delay_s``: the accelerometer reports (and the controller reads) the sprung
    acceleration that late [s].
    """
    d0 = Parameters()
    factors = MISMATCH if mismatch is None else mismatch
    over = {k: getattr(d0, k) * f for k, f in factors.items()}
    over.update(plant or {})
    p = d0.with_overrides(over)
    period = 1.0 / rate_hz
    n_sync = int(round(duration_s * rate_hz)) + 1
    n_sub = max(1, int(round(period / STEP_S)))
    rng = np.random.default_rng(seed)
    accel_noise = rng.normal(0.0, NOISE["sprung_acceleration_m_s2"], n_sync)
    out = np.zeros((n_sync, 7))
    road = [(0.01375, -2.5, duration_s, sweep_phase_rad)] if sweep else [r + (0.0,) for r in ROAD]
    _run(
        _vector(p),
        np.array(road, float),
        np.array(EXCITATION if excitation else [(0.0, 1.0, 0.0)], float),
        period,
        n_sync,
        n_sub,
        int(round(enable_at_s * rate_hz)),
        d0.torque_constant_Nm_per_A,
        accel_noise,
        float(accel_delay_s),
        out,
    )
    sig = {
        "time_s": period * np.arange(n_sync),
        "sprung_acceleration_m_s2": out[:, 0] + accel_noise,  # what the controller sampled
        "suspension_deflection_m": out[:, 1],
        "lss_angle_rad": out[:, 2],
        "hss_speed_rad_s": out[:, 3],
        "iq_A": out[:, 4],
        "road_position_m": out[:, 5],
        "target_torque_Nm": out[:, 6],
    }
    for name, sd in NOISE.items():
        if name != "sprung_acceleration_m_s2":
            sig[name] = sig[name] + rng.normal(0.0, sd, n_sync)
    # the drive reports its torque from the measured current with its configured K_e
    sig["electromagnetic_torque_Nm"] = d0.torque_constant_Nm_per_A * sig["iq_A"]
    sig["enabled"] = sig["time_s"] >= enable_at_s - 1e-9
    return sig


# --------------------------------------------------------------------------------------------
# The bus
@dataclass
class Frames:
    """Frames column-wise: time [s, absolute], identifier, data (bytes per frame), kind."""

    time_s: np.ndarray
    can_id: np.ndarray
    data: list[bytes]
    kind: np.ndarray  #: 0 data (11-bit), 1 data (29-bit), 2 remote, 3 error frame, 4 CAN FD

    def take(self, keep: np.ndarray) -> "Frames":
        idx = np.flatnonzero(keep) if keep.dtype == bool else keep
        return Frames(
            self.time_s[idx], self.can_id[idx], [self.data[i] for i in idx], self.kind[idx]
        )

    def __len__(self) -> int:
        return self.time_s.size


def _le(value: np.ndarray, scale: float, nbytes: int) -> np.ndarray:
    """Little-endian two's complement bytes [n, nbytes] of round(value / scale), saturated."""
    lim = 2 ** (8 * nbytes - 1)
    raw = np.clip(np.round(np.asarray(value, float) / scale), -lim, lim - 1).astype(np.int64)
    raw &= (1 << (8 * nbytes)) - 1
    return np.stack([(raw >> (8 * b)) & 0xFF for b in range(nbytes)], axis=1).astype(np.uint8)


def _u(value, nbytes: int, n: int) -> np.ndarray:
    raw = np.broadcast_to(np.asarray(value, np.int64), (n,))
    return np.stack([(raw >> (8 * b)) & 0xFF for b in range(nbytes)], axis=1).astype(np.uint8)


#: the schema's scales (docs: can-schema.md; rated torque 2.866 N*m, rated current 5.62 A)
LSS_ANGLE_SCALE = 2 * math.pi / (131072 * 40)  # motor increments of a 17-bit encoder, G = 40
SPEED_SCALE = 0.01 * 2 * math.pi / 60  # 0.01 rpm
TORQUE_SCALE, CURRENT_SCALE = 2.866e-3, 5.62e-3  # per mille of rated


def bus(
    sig: dict[str, np.ndarray],
    *,
    t0_s: float = EPOCH_S,
    with_commands: bool = True,
    sync_counter: bool = False,
    heartbeats: bool = True,
    drive_pdos_from_s: float = 0.0,
) -> Frames:
    """The rig bus of ``sig`` (:func:`simulate`): SYNC, the drive's TPDO1/TPDO2, the rig I/O
    TPDO1, the controller's RPDO1/RPDO2 (``with_commands``) and 100 ms heartbeats, each
    encoded by the schema's byte layout (written here, not by the project's DBC).

    ``sync_counter``: the SYNC carries CiA 301's counter byte (1..240). The drive is
    pre-operational (no PDOs, heartbeat 0x7F) before ``drive_pdos_from_s`` [s from the log's
    start], then started by NMT; its statusword reads operation enabled (0x27) only while
    ``sig["enabled"]``, "switched on" (0x23) before.
    """
    t = np.asarray(sig["time_s"], float)
    n = t.size
    k = np.arange(n)
    drive_on = t >= drive_pdos_from_s - 1e-9
    status = np.where(sig.get("enabled", np.ones(n, bool)), 0x27, 0x23)
    tpdo1 = np.hstack(
        [
            _u(status, 2, n),
            _le(sig["lss_angle_rad"], LSS_ANGLE_SCALE, 4),
            _le(sig["electromagnetic_torque_Nm"], TORQUE_SCALE, 2),
        ]
    )
    tpdo2 = np.hstack(
        [
            _le(sig["hss_speed_rad_s"], SPEED_SCALE, 4),
            _le(sig["iq_A"], CURRENT_SCALE, 2),
            _u(10, 1, n),
            _u(0, 1, n),
        ]
    )
    rig = np.hstack(
        [
            _le(sig["sprung_acceleration_m_s2"], 1e-3, 2),
            _le(sig["suspension_deflection_m"], 1e-5, 2),
            _le(sig["road_position_m"], 1e-5, 2),
            _u(k % 256, 1, n),
        ]
    )
    # (id, offset after SYNC [s], payloads [n, dlc] or None for an empty frame, rows sent)
    rows = [
        (0x080, 0.0, _u(k % 240 + 1, 1, n) if sync_counter else None, np.ones(n, bool)),
        (0x181, 1.2e-4, tpdo1, drive_on),
        (0x281, 2.5e-4, tpdo2, drive_on),
        (0x182, 3.8e-4, rig, np.ones(n, bool)),
    ]
    if with_commands:
        rpdo1 = np.hstack(
            [
                _u(np.where(sig.get("enabled", np.ones(n, bool)), 0x0F, 0x07), 2, n),
                _u(0, 4, n),
                _le(sig["target_torque_Nm"], TORQUE_SCALE, 2),
            ]
        )
        period = float(np.median(np.diff(t)))
        off = min(1.6e-3, 0.4 * period)
        rows += [(0x201, off, rpdo1, drive_on), (0x301, off + 1e-5, _u(10, 1, n), drive_on)]
    times, ids, datas = [], [], []
    for can_id, offset, payload, sent in rows:
        idx = np.flatnonzero(sent)
        times.append(t0_s + t[idx] + offset)
        ids.append(np.full(idx.size, can_id))
        datas += [b""] * idx.size if payload is None else [bytes(payload[i]) for i in idx]
    if heartbeats:
        hb = np.arange(0.0, t[-1], 0.1)
        pre = hb < drive_pdos_from_s
        times += [t0_s + hb + 5e-5, t0_s + hb + 7e-5]
        ids += [np.full(hb.size, 0x701), np.full(hb.size, 0x702)]
        datas += [bytes([0x7F if p else 0x05]) for p in pre] + [b"\x05"] * hb.size
        if drive_pdos_from_s > 0:  # the NMT start of the drive
            times.append(np.array([t0_s + drive_pdos_from_s - 2e-3]))
            ids.append(np.array([0x000]))
            datas.append(b"\x01\x01")
    time_s = np.concatenate(times)
    order = np.argsort(time_s, kind="stable")
    can_id = np.concatenate(ids)
    return Frames(
        time_s[order], can_id[order], [datas[i] for i in order], np.zeros(time_s.size, np.int8)
    )


def with_foreign(frames: Frames, seed: int = 0) -> Frames:
    """Frames the schema does not have, between the rig's: other 11-bit and 29-bit identifiers
    (another ECU at 50 Hz and 10 Hz; 29-bit ones numbered as the rig's TPDOs), error frames,
    remote frames (every 0.5 s) and CAN FD frames of 12 bytes (20 Hz)."""
    rng = np.random.default_rng(seed)
    t0, t1 = frames.time_s[0], frames.time_s[-1]
    extra_t, extra_id, extra_data, extra_kind = [], [], [], []
    for can_id, period, kind, dlc in (
        (0x3A5, 0.02, 0, 8),  # an ECU's status at 50 Hz
        (0x18FEF100, 0.1, 1, 8),  # a J1939 message at 10 Hz
        (0x601, 0.5, 0, 8),  # an SDO request to the drive (it answers nothing in this log)
        (0x20000004, 0.5, 3, 8),  # error frame: controller problem
        (0x123, 0.5, 2, 4),  # remote frame
        (0x182, 0.01, 1, 8),  # 29-bit identifiers with the numbers of the rig's TPDOs
        (0x181, 0.01, 1, 8),
        (0x3A6, 0.05, 4, 12),  # CAN FD (a bus shared with FD nodes)
    ):
        ts = np.arange(t0 + 3.3e-3, t1, period)
        extra_t.append(ts)
        extra_id.append(np.full(ts.size, can_id))
        extra_kind.append(np.full(ts.size, kind, np.int8))
        extra_data += [
            b"" if kind == 2 else bytes(rng.integers(0, 256, dlc, dtype=np.uint8))
            for _ in range(ts.size)
        ]
    time_s = np.concatenate([frames.time_s, *extra_t])
    order = np.argsort(time_s, kind="stable")
    ids = np.concatenate([frames.can_id, *extra_id])
    kinds = np.concatenate([frames.kind, *extra_kind])
    data = frames.data + extra_data
    return Frames(time_s[order], ids[order], [data[i] for i in order], kinds[order])


def drop(frames: Frames, fraction: float, ids=(0x181, 0x281, 0x182), seed: int = 0) -> Frames:
    """Each frame of ``ids`` lost with probability ``fraction`` (independently)."""
    rng = np.random.default_rng(seed)
    lost = np.isin(frames.can_id, ids) & (rng.random(len(frames)) < fraction)
    return frames.take(~lost)


def gap(frames: Frames, start_s: float, length_s: float) -> Frames:
    """No frame at all for ``length_s`` from ``start_s`` [s after the first frame]."""
    rel = frames.time_s - frames.time_s[0]
    return frames.take((rel < start_s) | (rel >= start_s + length_s))


def duplicate(frames: Frames, fraction: float, seed: int = 0) -> Frames:
    """Each frame logged twice with probability ``fraction`` (a gateway that forwards twice):
    the copy 20 us after the original, same identifier and data."""
    rng = np.random.default_rng(seed)
    twice = np.flatnonzero(rng.random(len(frames)) < fraction)
    idx = np.sort(np.concatenate([np.arange(len(frames)), twice]), kind="stable")
    out = frames.take(idx)
    copies = np.flatnonzero(np.diff(idx) == 0) + 1
    out.time_s = out.time_s.copy()
    out.time_s[copies] += 2e-5
    return out


def jitter(frames: Frames, amplitude_s: float, seed: int = 0) -> Frames:
    """Each timestamp off by U(-a, a) (a host's software timestamps), the file order kept."""
    rng = np.random.default_rng(seed)
    offset = rng.uniform(-amplitude_s, amplitude_s, len(frames))
    return Frames(frames.time_s + offset, frames.can_id, frames.data, frames.kind)


def only_ids(frames: Frames, ids) -> Frames:
    return frames.take(np.isin(frames.can_id, ids))


# --------------------------------------------------------------------------------------------
# Files
def candump_lines(frames: Frames, channel: str = "can0") -> list[tuple[float, str]]:
    """(time, line) of candump -L: ``(seconds) channel ID#DATA``; 29-bit and error-frame
    identifiers in 8 hex digits (the error flag 0x20000000 set), remote frames ``ID#R``, CAN FD
    ``ID##<flags>DATA``."""
    lines = []
    for t, can_id, data, kind in zip(frames.time_s, frames.can_id, frames.data, frames.kind):
        ident = f"{int(can_id):08X}" if kind in (1, 3) else f"{int(can_id):03X}"
        payload = "R" if kind == 2 else ("#0" if kind == 4 else "") + data.hex().upper()
        lines.append((float(t), f"({t:.6f}) {channel} {ident}#{payload}\n"))
    return lines


def write_candump(frames: Frames, path: Path, channel: str = "can0") -> Path:
    path.write_text("".join(line for _, line in candump_lines(frames, channel)))
    return path


def write_candump_channels(buses: dict[str, Frames], path: Path) -> Path:
    """One candump -L of several interfaces (channel name -> its frames), lines in time order."""
    lines = sorted((x for ch, f in buses.items() for x in candump_lines(f, ch)), key=lambda x: x[0])
    path.write_text("".join(line for _, line in lines))
    return path


def write_python_can(frames: Frames, path: Path) -> Path:
    """ASC or BLF (by ``path``'s suffix) through python-can's own writers."""
    import can

    writer = can.ASCWriter(str(path)) if path.suffix == ".asc" else can.BLFWriter(str(path))
    try:
        for t, can_id, data, kind in zip(frames.time_s, frames.can_id, frames.data, frames.kind):
            writer.on_message_received(
                can.Message(
                    timestamp=float(t),
                    arbitration_id=int(can_id) & (0x1FFFFFFF if kind == 3 else 0xFFFFFFFF),
                    is_extended_id=bool(kind in (1, 3)),
                    is_remote_frame=kind == 2,
                    is_error_frame=kind == 3,
                    is_fd=kind == 4,
                    dlc=4 if kind == 2 else len(data),
                    data=None if kind == 2 else data,
                    channel=0,
                )
            )
    finally:
        writer.stop()
    return path


def write(frames: Frames, path: Path) -> Path:
    """candump -L (``.log``), ASC or BLF by suffix."""
    path = Path(path)
    return write_candump(frames, path) if path.suffix == ".log" else write_python_can(frames, path)
