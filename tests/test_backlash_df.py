"""epsilon(A/alpha), the describing function of the LSS-rocker backlash (eqs. 26-30)."""

import numpy as np
import pytest

from analysis.parameters import Parameters
from drake_systems import backlash_df as bdf


@pytest.mark.parametrize("ratio", [1.2, 2.0, 3.5, 4.2, 7.0, 30.0])
def test_quadrature_matches_the_closed_form(ratio):
    assert bdf.epsilon_numeric(ratio) == pytest.approx(bdf.epsilon_closed_form(ratio), abs=1e-6)


def test_inside_the_gap_nothing_is_transmitted_and_large_motions_see_the_shaft():
    assert bdf.epsilon_closed_form(0.5) == 0.0 and bdf.epsilon_closed_form(1.0) == 0.0
    assert bdf.epsilon_closed_form(1000.0) == pytest.approx(1.0, abs=2e-3)
    r = np.linspace(1.0, 50.0, 200)
    assert np.all(np.diff(bdf.epsilon_closed_form(r)) > 0)


def test_the_paper_interval_gives_064_to_070_not_05_to_07():
    lo, hi = bdf.a_over_alpha_from_current(Parameters())
    assert lo == pytest.approx(3.5, abs=0.1) and hi == pytest.approx(4.2, abs=0.1)  # eq. (30)
    assert bdf.epsilon_closed_form(3.5) == pytest.approx(0.641, abs=1e-3)
    assert bdf.epsilon_closed_form(4.2) == pytest.approx(0.700, abs=1e-3)


def test_damped_backlash_model_adds_almost_no_phase():
    """eq. (29): simulating eq. (10) with c_LSS gives the dead-zone value and ~no phase."""
    eps = bdf.epsilon_simulated(3.5, frequency_hz=2.0, periods=4, steps_per_period=2000)
    assert abs(eps) == pytest.approx(bdf.epsilon_closed_form(3.5), rel=5e-3)
    assert abs(np.angle(eps)) < 0.01


def test_default_is_the_hand_tuned_value_and_overridable():
    assert bdf.epsilon() == 0.5
    assert bdf.epsilon(Parameters().with_overrides({"epsilon": 0.67})) == 0.67
    with pytest.raises(ValueError):
        bdf.epsilon(Parameters().with_overrides({"epsilon": 0.0}))


def test_table_rows():
    rows = bdf.epsilon_table()
    assert [r["a_over_alpha"] for r in rows] == list(bdf.TABLE_RATIOS)
    assert all(abs(r["epsilon_numeric"] - r["epsilon_closed_form"]) < 1e-6 for r in rows)
