"""Synthetic rig logs with an undeclared effect in them, for the ``pals residual`` tests and bench.

The "truth" is the replay's own equations (``drake_systems.replay``) at 1 kHz input resolution
with 4 RK4 substeps, with the effect under test switched on (plant: a Parameters field; sensor:
delay/gain/offset of one channel), a nominal mismatch the fit must absorb (strut stiffness
+4 %, strut damping -5 %), white measurement noise and the schema's quantization (the CAN form
through ``can_bridge.frame_encode`` and the candump writer; the MCAP form carries the values
decoded from those frames). Inputs: a 2 Hz harmonic cam (2.75 cm peak-to-peak) plus a 5.3 Hz
component, and a multi-sine current, sampled at 200 Hz; or the 0-2.5 Hz sweep.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from analysis.parameters import Parameters
from drake_systems.replay import OUTPUT_NAMES, Replayer, ReplayInputs

RATE_HZ = 200.0
MISMATCH = {"strut_stiffness_N_per_m": 157614.0 * 1.04, "strut_damping_Ns_per_m": 5792.0 * 0.95}

#: effect name -> (plant overrides, sensor corrections) that the test logs carry.
EFFECT_CASES = {
    "rail_friction": ({"rail_friction_N": 120.0}, {}),
    "suspension_friction": ({"suspension_friction_N": 120.0}, {}),
    "damper_asymmetry": ({"strut_damping_asymmetry": 0.5}, {}),
    "spring_nonlinearity": ({"strut_progressive_stiffness_N_per_m3": 4.0e9}, {}),
    "backlash_gap": ({"backlash_half_gap_rad": 0.03}, {}),
    "gearbox_efficiency": ({"gearbox_efficiency": 0.45}, {}),
    "shaft_stiffness": ({"lss_stiffness_Nm_per_rad": 900.0}, {}),
    "sprung_mass": ({"sprung_mass_kg": 380.0}, {}),
    "unsprung_mass": ({"unsprung_mass_kg": 70.0}, {}),
    "tyre_stiffness": ({"tyre_stiffness_N_per_m": 180000.0}, {}),
    "torque_constant": ({"torque_constant_Nm_per_A": 0.70}, {}),
    "hss_friction": ({"hss_friction_Nm": 0.3}, {}),
    "hss_damping": ({"hss_viscous_Nms_per_rad": 0.004}, {}),
    "sensor_delay": ({}, {"sensor.sprung_acceleration_m_s2.delay_s": 0.015}),
    "sensor_gain": ({}, {"sensor.suspension_deflection_m.gain": 1.25}),
    "sensor_offset": ({}, {"sensor.sprung_acceleration_m_s2.offset": 0.6}),
}

NOISE = {  # white measurement noise, standard deviation in SI
    "sprung_acceleration_m_s2": 0.02,
    "suspension_deflection_m": 2e-5,
    "hss_speed_rad_s": 0.02,
    "lss_angle_rad": 2e-6,
    "road_position_m": 1e-5,
    "iq_A": 0.01,
}


def inputs(t: np.ndarray, current_amplitude_A: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Road z_r [m] and current i_q [A] at times t [s]."""
    ramp = np.clip(t / 0.5, 0.0, 1.0)
    z = ramp * (0.01375 * np.sin(2 * np.pi * 2.0 * t) + 0.003 * np.sin(2 * np.pi * 5.3 * t + 0.7))
    iq = (
        current_amplitude_A
        * ramp
        * (
            1.5 * np.sin(2 * np.pi * 1.3 * t)
            + 1.0 * np.sin(2 * np.pi * 3.7 * t + 1.0)
            + 0.6 * np.sin(2 * np.pi * 7.9 * t + 2.0)
        )
    )
    return z, iq


def truth(
    duration_s: float,
    plant: dict | None = None,
    sensors: dict | None = None,
    seed: int = 0,
    mismatch: bool = True,
    road: str = "mixed",
    perturb: dict | None = None,
    current_lag_s: float | None = None,
) -> dict[str, np.ndarray]:
    """Signals a rig would log at 200 Hz (noise added, not yet quantized).

    ``road``: "mixed" (:func:`inputs`) or "sweep" (the 0-2.5 Hz, 2.75 cm sweep of
    ``analysis.roads``); ``perturb``: relative factors on declared values (e.g. +-3 % on
    masses, tyre, strut, torque constant); ``current_lag_s``: the current is a command held
    over each 5 ms SYNC period through a first-order loop of that time constant (a drive's
    current loop, not the replay's sample-linear current), integrated on a 0.25 ms grid.
    """
    overrides = dict(MISMATCH) if mismatch else {}
    for name, factor in (perturb or {}).items():
        overrides[name] = overrides.get(name, getattr(Parameters(), name)) * factor
    overrides.update(plant or {})
    p = Parameters().with_overrides(overrides)
    fine = 1e-3 if current_lag_s is None else 2.5e-4
    n = int(round(duration_s / fine)) + 1
    tf = fine * np.arange(n)
    z, iq = inputs(tf)
    if road == "sweep":
        from analysis.roads import RoadSpec, road_at

        z = road_at(RoadSpec(kind="sweep"), tf)[0]
    step = int(round(1.0 / RATE_HZ / fine))
    if current_lag_s is not None:
        held = np.repeat(iq[::step], step)[:n]
        a = math.exp(-fine / current_lag_s)
        x, lagged = 0.0, np.empty(n)
        for k in range(n):  # exact first-order lag of the held command
            lagged[k] = x
            x = held[k] + (x - held[k]) * a
        iq = lagged
    out = Replayer(p, ReplayInputs(fine, z, iq), substeps=4 if step == 5 else 1).run()
    t = tf[::step]
    sig = {"time_s": t, "road_position_m": z[::step], "iq_A": iq[::step]}
    for k, name in enumerate(OUTPUT_NAMES):
        sig[name] = out[::step, k]
    for key, value in (sensors or {}).items():
        _, name, kind = key.split(".")
        if kind == "delay_s":
            sig[name] = np.interp(t - value, t, sig[name])
        elif kind == "gain":
            sig[name] = sig[name] * value
        elif kind == "offset":
            sig[name] = sig[name] + value
    rng = np.random.default_rng(seed)
    for name, sd in NOISE.items():
        sig[name] = sig[name] + rng.normal(0.0, sd, t.size)
    sig["electromagnetic_torque_Nm"] = Parameters().torque_constant_Nm_per_A * sig["iq_A"]
    return sig


def to_frames(sig: dict[str, np.ndarray], t0: float = 1.7e9):
    """CAN frames of the schema at 200 Hz: SYNC, drive TPDO1/TPDO2, rig I/O TPDO1 (DBC layout,
    encoded by ``can_bridge.frame_encode``)."""
    from can_bridge.frame_encode import torque_mode_traffic

    return torque_mode_traffic(sig, t0, with_command=False)


def write_can(sig, path: Path) -> Path:
    from can_bridge.logfiles import write_frames

    write_frames(to_frames(sig), path)
    return path


def write_mcap(sig, path: Path) -> Path:
    """MCAP with the rig's measured signals, quantized as the CAN schema quantizes them."""
    from analysis.schema import TOPICS_BY_NAME
    from can_bridge.dbc import load_dbc
    from can_bridge.decode import decode_frames
    from can_bridge.logfiles import McapLogWriter

    dec = decode_frames(to_frames(sig), load_dbc()).messages
    q = {}
    for msg in dec.values():
        q.update({k: v for k, v in msg.items() if k != "time_s"})
    t = sig["time_s"]
    layout = {
        "/rig/body": ["sprung_acceleration_m_s2"],
        "/rig/suspension": ["suspension_deflection_m"],
        "/rig/road": ["road_position_m"],
        "/actuator/shaft": ["lss_angle_rad"],
        "/actuator/drive": ["hss_speed_rad_s", "iq_A", "electromagnetic_torque_Nm"],
    }
    with McapLogWriter(path, atomic=True) as w:
        for topic, names in layout.items():
            w.add_topic(TOPICS_BY_NAME[topic], names)
            w.write_block(topic, t, np.column_stack([np.asarray(q[n], float) for n in names]))
    return path


def effect_log(
    effect: str,
    directory: Path,
    fmt: str = "can",
    duration_s: float = 4.0,
    seed: int = 1,
    name: str | None = None,
    **kw,
) -> Path:
    """A log with ``effect`` (``EFFECT_CASES``, or "clean"); ``kw`` go to :func:`truth`."""
    plant, sensors = EFFECT_CASES[effect] if effect != "clean" else ({}, {})
    sig = truth(duration_s, plant, sensors, seed=seed, **kw)
    path = Path(directory) / f"{name or effect}.{'log' if fmt == 'can' else 'mcap'}"
    return write_can(sig, path) if fmt == "can" else write_mcap(sig, path)


#: Nominal mismatch of the "unseen-like" logs: every declared value the refinement carries,
#: off by up to 3 % (a log made with values no one declared).
PERTURB = {
    "sprung_mass_kg": 1.03,
    "unsprung_mass_kg": 0.97,
    "tyre_stiffness_N_per_m": 1.03,
    "torque_constant_Nm_per_A": 0.97,
    "gearbox_efficiency": 1.02,
}


def amplitude(x) -> float:
    return float(math.sqrt(np.mean(np.square(x))))


def command_log(
    directory: Path, plant: dict | None = None, duration_s: float = 4.0, seed: int = 2
) -> Path:
    """MCAP log with torque commands (mode 10) but no current: the drive's torque path
    (``replay.current_from_torque_commands`` on the 1 kHz truth grid) makes the current."""
    from analysis.schema import TOPICS_BY_NAME
    from can_bridge.logfiles import McapLogWriter
    from drake_systems.replay import current_from_torque_commands

    overrides = dict(MISMATCH)
    overrides.update(plant or {})
    p = Parameters().with_overrides(overrides)
    fine = 1e-3
    n = int(round(duration_s / fine)) + 1
    tf = fine * np.arange(n)
    z, iq_wanted = inputs(tf)
    step = int(round(1.0 / RATE_HZ / fine))
    cmd = Parameters().torque_constant_Nm_per_A * iq_wanted[::step]  # commands at 200 Hz
    held = np.repeat(cmd, step)[:n]
    # the drive's lags on the fine grid (its latency is one SYNC = `step` fine samples); the drive
    # converts torque to current with its configured (declared) K_e, the motor has the true one
    iq = current_from_torque_commands(
        np.concatenate([np.zeros(step - 1), held])[:n], fine, Parameters()
    )
    out = Replayer(p, ReplayInputs(fine, z, iq), substeps=4).run()
    t = tf[::step]
    rng = np.random.default_rng(seed)
    cols = {
        name: out[::step, k] + rng.normal(0.0, NOISE[name], t.size)
        for k, name in enumerate(OUTPUT_NAMES)
    }
    cols["road_position_m"] = z[::step] + rng.normal(0.0, NOISE["road_position_m"], t.size)
    layout = {
        "/rig/body": ["sprung_acceleration_m_s2"],
        "/rig/suspension": ["suspension_deflection_m"],
        "/rig/road": ["road_position_m"],
        "/actuator/shaft": ["lss_angle_rad"],
        "/actuator/drive": ["hss_speed_rad_s", "mode_of_operation", "target_torque_Nm"],
    }
    cols["mode_of_operation"] = np.full(t.size, 10.0)
    cols["target_torque_Nm"] = cmd
    path = Path(directory) / "commands.mcap"
    with McapLogWriter(path, atomic=True) as w:
        for topic, names in layout.items():
            w.add_topic(TOPICS_BY_NAME[topic], names)
            w.write_block(topic, t, np.column_stack([np.asarray(cols[k], float) for k in names]))
    return path
