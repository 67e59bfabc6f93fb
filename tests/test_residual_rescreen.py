"""A judged candidate is searched again about its judged fit (``identify.JUDGE_RESCREENS``).

The screening linearises the refinement about the declared model; far from it that start is
poor and a few Levenberg-Marquardt iterations stop short of the candidate's optimum. On a log
of the replay's own equations with a rotor viscous loss of 4e-3 N*m*s/rad (declared 1e-4) and
the strut's mismatch, the judged fit from a start at 1.5e-3 ends at 2.75e-3 (-31 %, score 0.80)
without the search again and at 4.008e-3 with it (score 0.998; 78 replays instead of 37).
"""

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

TRUE_C_R = RL.EFFECT_CASES["hss_damping"][0]["hss_viscous_Nms_per_rad"]


@pytest.fixture(scope="module")
def judged_case(tmp_path_factory):
    d = tmp_path_factory.mktemp("rescreen")
    data = I.prepare(load_log(RL.effect_log("hss_damping", d, duration_s=4.0)), Parameters())
    declared = I.Model(Parameters())
    ev = I.Evaluator(data, Parameters())
    free = I.refinement_free(declared, data.dt_s)
    base = I.fit_joint(ev, declared, free)
    n_eff = ev.effective_samples(ev.residual(base.model))
    effect = PLANT_EFFECTS["hss_damping"]
    start = base.model.with_values({"hss_viscous_Nms_per_rad": 1.5e-3})
    cand = I.Candidate(effect, 1.5e-3, start, 0.5, 1.0, 2.0, 0.01, -10.0, 1e-6, True)
    return ev, cand, base, free, n_eff, declared


def _judge(judged_case):
    ev, cand, base, free, n_eff, declared = judged_case
    return I.judge(ev, cand, base, base.lin.cross_validated(), free, n_eff, declared)


def test_the_search_again_reaches_the_loss_the_first_fit_stops_short_of(judged_case, monkeypatch):
    monkeypatch.setattr(I, "JUDGE_RESCREENS", 0)
    short = _judge(judged_case)
    monkeypatch.setattr(I, "JUDGE_RESCREENS", 5)
    again = _judge(judged_case)
    assert abs(short.value / TRUE_C_R - 1.0) > 0.10  # the situation the search again is for
    assert abs(again.value / TRUE_C_R - 1.0) < 0.10
    assert again.fit.cost <= short.fit.cost  # kept only when the cost drops
    assert again.score >= short.score


def test_every_candidate_screened_high_enough_is_judged_in_round_one():
    """Four candidates screened 0.2-0.5 (hss_damping-2-B's rotor loss screened 4th, 0.231,
    behind three judged 0.02-0.13): all four are judged, not only the best three."""

    def cand(name, score):
        return I.Candidate(PLANT_EFFECTS[name], 1.0, None, score, 1.0, 1.0, 0.0, 0.0, 1.0, True)

    ranked = [
        cand(n, s)
        for n, s in (
            ("torque_constant", 0.262),
            ("sprung_mass", 0.258),
            ("hss_friction", 0.245),
            ("hss_damping", 0.231),
            ("tyre_stiffness", 0.072),
        )
    ]
    names = [c.effect.name for c in I.to_judge(ranked, set(), I.JUDGED)]
    assert names == ["torque_constant", "sprung_mass", "hss_friction", "hss_damping"]


def test_only_the_best_judged_and_its_close_rivals_are_searched_again(tmp_path, monkeypatch):
    """find_effects judges every top candidate of a round without the search again, then
    searches again, from their fits, the best judged and those within AMBIGUITY of its score."""
    calls = []
    orig = I.judge

    def spy(ev, cand, *a, search_again=True, start=None, **k):
        j = orig(ev, cand, *a, search_again=search_again, start=start, **k)
        calls.append((cand.effect.label, search_again, start is not None, j.score))
        return j

    monkeypatch.setattr(I, "judge", spy)
    log = RL.effect_log("hss_damping", tmp_path, duration_s=4.0)
    I.residual_of(
        load_log(log), candidates=["hss_damping", "hss_friction", "torque_constant", "sprung_mass"]
    )
    assert all(searched == continued for _, searched, continued, _ in calls)
    rounds, cur = [], []  # a round: its first fits, then its searches again
    for c in calls:
        if not c[2] and cur and cur[-1][2]:
            rounds.append(cur)
            cur = []
        cur.append(c)
    rounds.append(cur)
    assert any(c[2] for c in calls)
    for rnd in rounds:
        fits = [c for c in rnd if not c[2]]
        best = max(c[3] for c in fits)
        wanted = {c[0] for c in fits if c[3] >= best - I.AMBIGUITY * abs(best)}
        assert [c[0] for c in rnd if c[2]] and {c[0] for c in rnd if c[2]} == wanted
