"""The linkage curvature (``Parameters.linkage_curvature``; ``model.linkage_curvature`` in the
fit) as the replay runs it and ``pals residual`` refines it: a model parameter, the same one the
Diagram and ``pals simulate`` run (``tests/test_linkage_curvature.py``).

1 is the declared four-bar; 0 keeps the strut length and the rocker angle on their tangents at the
static wishbone angle, as straight as the paper's linear equivalents. Held here: the four-bar's
mean shift under motion (the strut force's quadratic term) scales with it, a replay at the
parameters' value is the one without the argument, and the refinement moves it on a
linear-equivalent log (``tests/residual_input_logs.py``) and keeps it on a four-bar one
(``tests/residual_logs.py``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from analysis.parameters import Parameters
from drake_systems import identify as I
from drake_systems.replay import OUTPUT_NAMES, Replayer, ReplayInputs

sys.path.insert(0, str(Path(__file__).parent))
import residual_input_logs as L  # noqa: E402
import residual_logs as RL  # noqa: E402

DT_S = 0.005


def _passive_replay(curvature: float | None) -> np.ndarray:
    """Deflection [m] of 8 s of a 2 Hz, 1.2 cm road, no current, from the static equilibrium,
    the backlash gap wider than the rocker's travel (no shaft torque: the motor side's inertia
    through the rocker's curvature would add a mean force of its own)."""
    t = DT_S * np.arange(1601)
    road = 0.012 * np.sin(2 * np.pi * 2.0 * t) * np.minimum(t / 0.5, 1.0)
    p = Parameters().with_overrides({"backlash_half_gap_rad": 1.0})
    rep = Replayer(p, ReplayInputs(DT_S, road, np.zeros_like(t)))
    out = rep.run() if curvature is None else rep.run(curvature=curvature)
    return out[:, OUTPUT_NAMES.index("suspension_deflection_m")]


def test_the_four_bars_mean_shift_scales_with_the_curvature():
    """Against the straight linkage (0) the four-bar (1) shifts the mean deflection by
    (k2/k1) <x^2> within 1 % (``identify.geometric_offset_band``: cubic fits of the declared
    geometry), half of it at 0.5: the quadratic term of the strut force along the deflection
    is linear in the curvature. The argument at the parameters' value (the declared 1) replays
    as the replay without it, bit for bit."""
    x = {c: _passive_replay(c) for c in (0.0, 0.5, 1.0)}
    assert np.array_equal(x[1.0], _passive_replay(None))
    late = slice(800, None)  # the last 4 s: the body mode (zeta ~0.24, 1.3 Hz) has settled
    mean = {c: float(np.mean(v[late])) for c, v in x.items()}
    shift = mean[1.0] - mean[0.0]
    band = I.geometric_offset_band(Parameters(), x[0.0][late])["suspension_deflection_m"]
    assert band > 3e-4  # 0.55 mm at this stroke: well above the replay's numerical error
    assert abs(shift) == pytest.approx(band, rel=0.01)
    assert mean[0.5] - mean[0.0] == pytest.approx(0.5 * shift, rel=0.01)


def test_the_refinement_frees_the_curvature_about_the_declared_four_bar():
    """Free within -0.5 .. 2.5 with a prior of sd 1 about 1; a model file keeps it."""
    declared = I.Model(Parameters())
    assert declared.value(I.CURVATURE) == 1.0
    (free,) = [f for f in I.refinement_free(declared, DT_S) if f.name == I.CURVATURE]
    assert (free.lower, free.upper, free.prior_centre, free.prior_sd) == (-0.5, 2.5, 1.0, 1.0)
    m = declared.with_values({I.CURVATURE: 0.25})
    assert m.value(I.CURVATURE) == 0.25 and m.params == declared.params


def _refined_curvature(data: I.ReplayData) -> tuple[float, float, float]:
    """(refined curvature, whole-log error with it, error of the refinement without it)."""
    declared = I.Model(Parameters())
    ev = I.Evaluator(data, declared.params)
    free = I.refinement_free(declared, data.dt_s)
    with_k = I.fit_joint(ev, declared, free)
    without = I.fit_joint(ev, declared, [f for f in free if f.name != I.CURVATURE])
    return with_k.model.value(I.CURVATURE), ev.error(with_k.model), ev.error(without.model)


def _data(sig: dict) -> I.ReplayData:
    t = np.asarray(sig["time_s"], float)
    return I.ReplayData(
        t - t[0],
        float(t[1] - t[0]),
        np.asarray(sig["road_position_m"], float),
        np.asarray(sig["iq_A"], float),
        "measured",
        {n: np.asarray(sig[n], float) for n in OUTPUT_NAMES},
        [],
    )


def test_a_linear_equivalent_rig_refines_to_a_straight_linkage():
    """12 s of the linear-equivalent model's sweep (declared values, its noise): the curvature
    goes below 0.25 (0.04 measured) and the whole-log error falls by more than 15 % from the
    refinement's without it (24 % measured)."""
    sig = L.simulate(12.0, sweep=True, excitation=True, mismatch={}, seed=5)
    kappa, e_with, e_without = _refined_curvature(_data(sig))
    assert kappa < 0.25
    assert e_with < 0.85 * e_without


def test_a_four_bar_rig_keeps_its_curvature():
    """A log the replay makes of the model at the declared four-bar (``tests/residual_logs.py``:
    its strut mismatch and noise) refines the curvature to within 0.1 of 1 (0.997 measured), the
    error as without it."""
    sig = RL.truth(8.0, {}, {}, seed=2)
    kappa, e_with, e_without = _refined_curvature(_data(sig))
    assert abs(kappa - 1.0) < 0.1
    assert e_with <= e_without + 1e-4
