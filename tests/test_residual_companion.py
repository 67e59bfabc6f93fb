"""An effect's companion constant in ``pals residual``: the rotor friction's reversal speed (the
tanh width of sign(omega_HSS), eq. (2)) is fitted with the friction's level, and counted."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from analysis.parameters import Parameters
from can_bridge.logfiles import load_log
from drake_systems import identify as I
from drake_systems.effects import PLANT_EFFECTS

sys.path.insert(0, str(Path(__file__).parent))
import residual_logs as RL  # noqa: E402


def test_the_rotor_friction_frees_its_reversal_speed_about_the_declared_value():
    """Declared 0.8 rad/s: free within 0.2-2 x it (0.16-1.6 rad/s), prior centre 0.8 rad/s and
    sd 0.8 rad/s; the friction counts two fitted parameters, an effect without a companion one."""
    declared = I.Model(Parameters().with_overrides({"hss_friction_speed_rad_s": 0.8}))
    free = {f.name: f for f in I.effect_free(PLANT_EFFECTS["hss_friction"], declared)}
    assert set(free) == {"hss_friction_Nm", "hss_friction_speed_rad_s"}
    f = free["hss_friction_speed_rad_s"]
    assert (f.lower, f.upper, f.prior_centre, f.prior_sd) == pytest.approx((0.16, 1.6, 0.8, 0.8))
    assert free["hss_friction_Nm"].prior_sd is None
    assert I.n_fitted(PLANT_EFFECTS["hss_friction"]) == 2
    assert I.n_fitted(PLANT_EFFECTS["rail_friction"]) == 1
    assert [f.name for f in I.effect_free(PLANT_EFFECTS["rail_friction"], declared)] == [
        "rail_friction_N"
    ]


def test_a_friction_reversing_over_half_the_declared_speed_is_fitted_there(tmp_path):
    """A 4 s replay-made log with a rotor friction of 0.3 N*m reversing over 0.5 rad/s (declared
    1 rad/s): the friction's fit with its companion moves the speed from 1 rad/s towards 0.5
    and ends with a lower SSE than the same fit at the declared speed."""
    log = RL.truth(4.0, {"hss_friction_Nm": 0.3, "hss_friction_speed_rad_s": 0.5}, seed=3)
    data = I.prepare(load_log(RL.write_can(log, tmp_path / "f.log")), Parameters())
    declared = I.Model(Parameters())
    ev = I.Evaluator(data, Parameters())
    ref = I.refinement_free(declared, data.dt_s)
    start = declared.with_values({"hss_friction_Nm": 0.3})
    effect = PLANT_EFFECTS["hss_friction"]
    with_speed = I.fit_joint(ev, start, ref + I.effect_free(effect, declared))
    fixed = I.fit_joint(ev, start, ref + I.effect_free(effect, declared)[:1])
    speed = with_speed.model.value("hss_friction_speed_rad_s")
    assert abs(speed - 0.5) < 0.5 * abs(1.0 - 0.5)
    assert with_speed.sse < fixed.sse
