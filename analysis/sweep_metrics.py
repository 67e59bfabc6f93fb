"""Report metrics of an in-memory simulation result (a sweep case), without writing a log.

The sweep workers hold each case's logged topics as numpy arrays (``SimulationResult.topics``:
topic -> ``(t_s [N], values [N, n])`` in schema signal order). This turns them into the
per-topic DataFrames :func:`can_bridge.logfiles.load_log` gives for an MCAP file (``time_s`` from
the first sample, one column per schema signal) and runs :func:`analysis.metrics.compute_metrics`,
so a sweep row holds exactly the metrics ``pals report`` would print for that case's MCAP.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import pandas as pd

from analysis.metrics import METRICS, compute_metrics
from analysis.schema import TIME, TOPICS_BY_NAME


def topics_to_frames(
    topics: Mapping[str, tuple[np.ndarray, np.ndarray]],
) -> dict[str, pd.DataFrame]:
    """``{topic: DataFrame(time_s, signals...)}``; time from the earliest first sample [s]."""
    nonempty = {k: v for k, v in topics.items() if len(v[0])}
    t0 = min((float(t[0]) for t, _ in nonempty.values()), default=0.0)
    frames = {}
    for name, (t, values) in nonempty.items():
        names = TOPICS_BY_NAME[name].signal_names
        df = pd.DataFrame(
            np.asarray(values, dtype=float).reshape(len(t), len(names)), columns=list(names)
        )
        df.insert(0, TIME, np.asarray(t, dtype=float) - t0)
        frames[name] = df
    return frames


def metrics_from_topics(
    topics: Mapping[str, tuple[np.ndarray, np.ndarray]],
    *,
    current_limit_A: float,
    window: tuple[float, float | None] | None = None,
) -> dict[str, float]:
    """Every metric of :data:`analysis.metrics.METRICS` (NaN where the signal is missing)."""
    values, _ = compute_metrics(
        topics_to_frames(topics), current_limit_A=current_limit_A, window=window
    )
    return {k: float(values.get(k, float("nan"))) for k in METRICS}
