"""A ``pals bridge run`` log against ``pals simulate`` of the same case, on one time axis.

:func:`controlled_topics` takes the bridge log's controlled cycles on plant time,
:func:`sync_sampled_topics` a simulation at the same SYNC instants, :func:`compare_metrics`
their Table III metrics, and :func:`quantize_to_bus` rounds a simulation to the bus's DBC
resolutions, which separates the schema's quantization from everything else.
"""

from __future__ import annotations

import os

from analysis.errors import ConfigError


def controlled_topics(bridge_log: str | os.PathLike, period_s: float, duration_s: float) -> dict:
    """The bridge log's decoded topics over the controlled run only, on plant time.

    Rows from the first SYNC cycle whose drive TPDO1 says OPERATION ENABLED (plant time 0 with the
    drive's ``road_start="enabled"``) for ``duration_s`` / ``period_s`` cycles, time re-based to
    k * period: what ``pals simulate`` samples at its SYNC instants.
    """
    import numpy as np

    from analysis.schema import TIME
    from can_bridge.logfiles import load_log

    topics = load_log(str(bridge_log)).topics
    state = topics["/can/drive_state"]
    sw = np.nan_to_num(state["statusword"].to_numpy(), nan=0.0).astype(int)
    enabled = (sw & 0x6F) == 0x27
    if not enabled.any():
        raise ConfigError(f"{bridge_log}: the drive never reported operation enabled")
    t_en = float(state[TIME].to_numpy()[enabled.argmax()])
    n = int(round(duration_s / period_s))
    out = {}
    for name, df in topics.items():
        if name == "/can/network":
            continue
        t = df[TIME].to_numpy()
        rows = df[(t >= t_en - 1e-9)].head(n).copy()
        rows[TIME] = [k * period_s for k in range(len(rows))]
        out[name] = rows.reset_index(drop=True)
    return out


def sync_sampled_topics(sim_log: str | os.PathLike, period_s: float, duration_s: float) -> dict:
    """A ``pals simulate`` log's topics at the SYNC instants k * period, k < duration / period."""
    import numpy as np

    from analysis.schema import TIME
    from can_bridge.logfiles import load_log

    topics = load_log(str(sim_log)).topics
    out = {}
    n = int(round(duration_s / period_s))
    for name, df in topics.items():
        t = df[TIME].to_numpy()
        k = np.rint(t / period_s)
        keep = (np.abs(t - k * period_s) < 1e-7) & (k < n)
        out[name] = df[keep].reset_index(drop=True)
    return out


def compare_metrics(sim_topics: dict, bridge_topics: dict, current_limit_A: float = 7.5) -> dict:
    """Table III metrics of both and their relative difference [%] (metrics both logs have)."""
    import math

    from analysis.metrics import compute_metrics

    a, _ = compute_metrics(sim_topics, current_limit_A=current_limit_A)
    b, _ = compute_metrics(bridge_topics, current_limit_A=current_limit_A)
    rows = {}
    for k in a:
        x, y = a[k], b.get(k, float("nan"))
        if not (math.isfinite(x) and math.isfinite(y)):
            continue
        rel = 0.0 if x == y else 100.0 * abs(y - x) / max(abs(x), 1e-12)
        rows[k] = {"simulate": x, "bridge": y, "diff_percent": rel}
    return rows


def quantize_to_bus(
    topics: dict, stator_resistance_ohm: float = 0.6, torque_constant_Nm_per_A: float = 0.51
) -> dict:
    """A copy of ``topics`` with every signal the bus carries rounded to its DBC resolution.

    Then ``pmsm_power_W`` is recomputed from the rounded T_em, omega_HSS and i_q exactly as the
    analysis derives it from a CAN log (P = T_em omega + 1.5 R_s i_q^2). Comparing a bridge log
    with a simulation passed through this separates the schema's quantization from everything
    else (timing, latency, control law).
    """
    import numpy as np

    from can_bridge.bus import RigCodec

    scale = {
        s.name: float(s.scale)
        for m in RigCodec().db.messages
        for s in m.signals
        if s.scale not in (None, 1, 1.0)
    }
    out = {}
    for name, df in topics.items():
        df = df.copy()
        for col in df.columns:
            if col in scale:
                df[col] = np.round(df[col].to_numpy() / scale[col]) * scale[col]
        out[name] = df
    drive = out.get("/actuator/drive")
    if drive is not None and {"iq_A", "hss_speed_rad_s", "electromagnetic_torque_Nm"} <= set(
        drive.columns
    ):
        T = drive["electromagnetic_torque_Nm"].to_numpy()
        w = drive["hss_speed_rad_s"].to_numpy()
        i = drive["iq_A"].to_numpy()
        drive["pmsm_power_W"] = T * w + 1.5 * stator_resistance_ohm * i**2
    return out
