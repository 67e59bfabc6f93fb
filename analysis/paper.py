"""The paper's Table III ("Position Control of PALS with Backlash"): the one copy in pals.

``TABLE3[road][metric][scheme]`` is the rig's measured figure in the unit of the report metric
``metric`` (``analysis.metrics.METRICS``), None where the table has "-". Everything that
compares with Table III (``pals table3``, its calibration, ``pals demo``, benchmarks) reads it
from here.
"""

from __future__ import annotations

ROADS = ("harmonic", "bump", "sweep")
SCHEMES = ("passive", "torque", "position")

#: Table III of the paper (measured on the rig). None = "-" in the table.
TABLE3: dict[str, dict[str, dict[str, float | None]]] = {
    "harmonic": {
        "sprung_acceleration_rms_m_s2": {"passive": 2.70, "torque": 1.89, "position": 1.93},
        "suspension_deflection_rms_mm": {"passive": 8.6, "torque": 4.0, "position": 3.6},
        "power_motoring_mean_W": {"passive": None, "torque": 28.7, "position": 9.8},
        "power_generating_mean_W": {"passive": None, "torque": -18.1, "position": -25.1},
        "power_total_mean_W": {"passive": None, "torque": 8.3, "position": -3.2},
    },
    "bump": {
        "sprung_acceleration_rms_m_s2": {"passive": 1.65, "torque": 1.24, "position": 1.37},
        "suspension_deflection_rms_mm": {"passive": 4.2, "torque": 3.3, "position": 2.7},
        "power_motoring_peak_W": {"passive": None, "torque": 61.2, "position": 35.1},
    },
    "sweep": {
        "sprung_acceleration_rms_m_s2": {"passive": 1.81, "torque": 1.39, "position": 1.42},
        "suspension_deflection_rms_mm": {"passive": 6.0, "torque": 3.2, "position": 2.5},
        "power_motoring_peak_W": {"passive": None, "torque": 75.1, "position": 44.0},
    },
}

#: The passive column: road -> (sprung acceleration RMS [m/s^2], deflection RMS [mm]).
TABLE3_PASSIVE: dict[str, tuple[float, float]] = {
    road: (
        TABLE3[road]["sprung_acceleration_rms_m_s2"]["passive"],
        TABLE3[road]["suspension_deflection_rms_mm"]["passive"],
    )
    for road in ROADS
}


def table3_figures() -> list[tuple[str, str, str, float]]:
    """Every stated figure as ``(road, scheme, metric, value)``, in table order (28)."""
    return [
        (road, scheme, metric, row[scheme])
        for road in ROADS
        for metric, row in TABLE3[road].items()
        for scheme in SCHEMES
        if row[scheme] is not None
    ]


#: The protocol of the Table III identification, fixed before any fit. A split names its
#: calibration figures, ``(road, scheme)`` cells whose every stated figure is fitted; every
#: other stated figure is its validation set, never fitted and never used to choose an effect.
#: "primary": the passive column (6) and the torque scheme on the 2 Hz harmonic road (5),
#: validation the other 17; "harmonic": the harmonic road, all three schemes (12), as a check
#: that the finding does not depend on the cells it was fitted to (validation: bump, sweep).
SPLITS: dict[str, frozenset[tuple[str, str]]] = {
    "primary": frozenset({(road, "passive") for road in ROADS} | {("harmonic", "torque")}),
    "harmonic": frozenset({("harmonic", scheme) for scheme in SCHEMES}),
}


def figure_set(road: str, scheme: str, split: str = "primary") -> str:
    """``"calibration"`` or ``"validation"``: the role of the figures of one cell in ``split``."""
    return "calibration" if (road, scheme) in SPLITS[split] else "validation"


def split_figures(split: str = "primary") -> dict[str, list[tuple[str, str, str, float]]]:
    """``{"calibration": [...], "validation": [...]}`` of :func:`table3_figures` rows."""
    out: dict[str, list[tuple[str, str, str, float]]] = {"calibration": [], "validation": []}
    for row in table3_figures():
        out[figure_set(row[0], row[1], split)].append(row)
    return out
