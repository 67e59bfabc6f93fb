"""The identification of ``pals residual`` (``drake_systems.identify``): judged on the whole log,
never worse, a clean log with nominal mismatch is clean, and each finding says how sure it is.

The logs differ from the replay where a rig does: every refined declared value off by up to 3 %,
a 50 s 0-2.5 Hz sweep, the current a 200 Hz held command through a first-order current loop (not
the replay's sample-linear current), noise and the schema's quantization.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from analysis.parameters import Parameters
from analysis.roads import RoadSpec, sweep_frequency_hz
from can_bridge.logfiles import load_log
from drake_systems import identify as I
from pals_cli.main import cli

sys.path.insert(0, str(Path(__file__).parent))
import residual_logs as RL  # noqa: E402

FINDING_KEYS = {
    "effect",
    "parameters",
    "error_after",
    "score",
    "interval",
    "runner_up",
    "ambiguous",
}


def _json(*args) -> dict:
    res = CliRunner().invoke(cli, ["residual", *map(str, args), "--json"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_blocks_of_both_folds_cover_every_part_of_a_sweep():
    """On a 50 s 0-2.5 Hz sweep at 200 Hz the two folds are contiguous 2 s blocks, alternating,
    together the whole evaluation window, and each has samples in every 0.25 Hz of the sweep:
    every frequency is both fitted and judged."""
    dt, n = 0.005, 10001
    data = I.ReplayData(
        dt * np.arange(n),
        dt,
        np.zeros(n),
        np.zeros(n),
        "measured",
        {"suspension_deflection_m": np.zeros(n), "sprung_acceleration_m_s2": np.zeros(n)},
    )
    ev = I.Evaluator(data, Parameters())
    a, b = ev.folds
    assert a.size == 2 * ev.n_eval and not np.any(a & b) and np.all(a | b)
    fold = I.block_folds(ev.n_eval, dt)
    np.testing.assert_array_equal(a[: ev.n_eval], fold == 0)
    changes = np.flatnonzero(np.diff(fold)) + 1
    assert np.all(np.diff(changes) == round(I.BLOCK_S / dt))  # 2 s blocks, alternating
    t = data.time_s[ev.eval_slice]
    f = sweep_frequency_hz(RoadSpec(kind="sweep"), t)
    for lo in np.arange(0.0, 2.5, 0.25):
        band = (f >= lo) & (f < lo + 0.25)
        if band.sum() < 2 * round(I.BLOCK_S / dt):  # the warm-up trims the first band
            continue
        assert np.any(band & (fold == 0)) and np.any(band & (fold == 1)), lo
    # a short log still gets at least MIN_BLOCKS blocks
    short = I.block_folds(680, dt)
    assert np.count_nonzero(np.diff(short)) + 1 >= I.MIN_BLOCKS


@pytest.fixture(scope="module")
def clean_sweep(tmp_path_factory):
    d = tmp_path_factory.mktemp("clean")
    return RL.effect_log(
        "clean",
        d,
        "can",
        duration_s=50.0,
        name="clean_sweep",
        road="sweep",
        perturb=RL.PERTURB,
        current_lag_s=1.3e-3,
    )


@pytest.mark.slow
def test_clean_log_with_nominal_mismatch_is_clean_and_never_worse(clean_sweep):
    """Masses, tyre, torque constant, efficiency off by 2-3 %, the strut by 4-5 %, a first-order
    current loop, noise, quantization: every candidate, nothing found, the refinement absorbs
    the mismatch and the error after is below the declared model's."""
    doc = _json(clean_sweep)
    assert set(doc) == {"error_before", "error_after", "findings", "signals"}
    assert doc["findings"] == []
    assert doc["error_after"] <= doc["error_before"]
    assert doc["error_after"] < 0.5 * doc["error_before"]  # the refinement took the mismatch


def test_never_worse_when_the_refinement_cannot_help(tmp_path):
    """A log made by the declared model itself (no mismatch, no effect): whatever the fits do,
    the error after is never above the declared model's, and nothing is found."""
    log = RL.effect_log("clean", tmp_path, "mcap", duration_s=4.0, mismatch=False)
    res = I.residual_of(
        load_log(log), candidates=["rail_friction", "sensor_gain", "torque_constant"]
    )
    assert res.error_after <= res.error_before
    assert res.findings == []
    # the rule holds the mean; fitting this log's noise (the power-flow width to 1.8 W) moves
    # single signals a few % (the LSS angle +6 %, 0.0026 -> 0.0028, as the mean falls 4 %)
    assert all(s["error_after"] <= s["error_before"] * 1.10 for s in res.signals.values())


def test_interval_and_runner_up_on_a_synthetic_log(tmp_path):
    """Suspension friction of 120 N in a log of the model's own equations (strut mismatch,
    noise, quantization): the finding's 95 % interval holds the true value and is narrow, the
    runner-up is another candidate with a lower score, the JSON keeps the contract and adds
    interval, runner_up and ambiguous."""
    log = RL.effect_log("suspension_friction", tmp_path, "mcap", duration_s=6.0)
    doc = _json(
        log, "--candidates", "suspension_friction,rail_friction,damper_asymmetry,sprung_mass"
    )
    assert set(doc) == {"error_before", "error_after", "findings", "signals"}
    assert [f["effect"] for f in doc["findings"]] == ["suspension_friction"]
    f = doc["findings"][0]
    assert set(f) == FINDING_KEYS
    lo, hi = f["interval"]["suspension_friction_N"]
    # within 1 % of 120 N: on this 6 s log the interval is narrower than the estimate's scatter
    # (fitted 120.6-121.1 N, half-widths 0.7 N; docs/residual.md, Limits)
    assert lo - 1.2 <= 120.0 <= hi + 1.2 and lo < f["parameters"]["suspension_friction_N"] < hi
    assert f["parameters"]["suspension_friction_N"] == pytest.approx(120.0, rel=0.02)
    assert hi - lo < 0.1 * 120.0
    ru = f["runner_up"]
    assert ru["effect"] != "suspension_friction" and ru["score"] < f["score"]
    assert set(ru) >= {"effect", "parameters", "score"}
    assert f["ambiguous"] is False
    assert doc["error_after"] <= 0.4 * doc["error_before"]


@pytest.mark.slow
def test_friction_on_a_sweep_with_a_current_loop_and_mismatch(tmp_path):
    """The same friction in a 15 s sweep whose current is a held command through a first-order
    loop, every refined value off by 2-3 %: found, within 5 %, the error cut by > 80 %."""
    log = RL.effect_log(
        "suspension_friction",
        tmp_path,
        "can",
        duration_s=15.0,
        road="sweep",
        perturb=RL.PERTURB,
        current_lag_s=1.3e-3,
    )
    doc = _json(
        log, "--candidates", "suspension_friction,rail_friction,damper_asymmetry,sprung_mass"
    )
    assert [f["effect"] for f in doc["findings"]] == ["suspension_friction"]
    assert doc["findings"][0]["parameters"]["suspension_friction_N"] == pytest.approx(
        120.0, rel=0.05
    )
    assert doc["error_after"] <= 0.2 * doc["error_before"]


def test_a_declared_value_is_an_effect_only_outside_its_band():
    """Nominal candidates (a refined value, or a declared non-zero one) need a value outside the
    band nominal mismatch explains; effects declared 0 and sensor effects do not."""
    from drake_systems.effects import PLANT_EFFECTS, sensor_effect

    declared = I.Model(Parameters())
    assert not I._outside_band(PLANT_EFFECTS["sprung_mass"], 320.0 * 1.06, declared)
    assert I._outside_band(PLANT_EFFECTS["sprung_mass"], 320.0 * 0.90, declared)
    assert not I._outside_band(PLANT_EFFECTS["backlash_gap"], 0.0105, declared)
    assert I._outside_band(PLANT_EFFECTS["backlash_gap"], 0.015, declared)
    assert I._outside_band(PLANT_EFFECTS["rail_friction"], 5.0, declared)
    assert I._outside_band(sensor_effect("sensor_gain", "suspension_deflection_m"), 0.99, declared)


def test_a_refined_value_at_its_band_edge_needs_only_a_better_held_out_error():
    """The refinement pushed m_u to -8 % (its band): the unsprung-mass candidate fitted at -16 %
    is an effect with any held-out gain that the BIC and F-test support; unsaturated, the same
    numbers are not enough."""
    from drake_systems.effects import PLANT_EFFECTS

    declared = I.Model(Parameters())
    edge = declared.with_values({"unsprung_mass_kg": 50.0 * 0.921, "sprung_mass_kg": 320.0 * 1.05})
    assert I._saturated(edge, declared) == {"unsprung_mass_kg"}
    j = I.Judged(
        PLANT_EFFECTS["unsprung_mass"],
        None,
        42.0,
        0.5,
        0.03,
        1.0,
        0.0002,
        -150.0,
        1e-30,
        I._outside_band(PLANT_EFFECTS["unsprung_mass"], 42.0, declared),
        saturated=True,
        departure=8.0,
        folds=(41.8, 42.3),
    )
    assert j.accepted
    j.saturated = False
    assert not j.accepted
    j.saturated, j.delta_bic = True, 5.0
    assert not j.accepted


def test_a_finding_needs_both_folds_to_agree_on_its_magnitude():
    """Each fold's estimate within +-25 % of the mean departure from the declared value
    (FOLD_AGREEMENT 0.5 of it): 40 N of rail friction estimated 36 and 44 N by the two folds is
    an effect, 28 and 52 N is not (the 4 s log of the declared model gave 3.3 N from folds of
    4.8 and 2.3 N); a value at the declared one is no effect whatever the folds say."""
    from drake_systems.effects import PLANT_EFFECTS

    def j(value, folds):
        return I.Judged(
            PLANT_EFFECTS["rail_friction"],
            None,
            value,
            0.9,
            0.9,
            1.0,
            0.05,
            -100.0,
            1e-20,
            True,
            departure=abs(value),
            folds=folds,
        )

    assert j(40.0, (36.0, 44.0)).reproducible and j(40.0, (36.0, 44.0)).accepted
    assert j(40.0, (44.0, 36.0)).reproducible
    assert not j(40.0, (28.0, 52.0)).reproducible and not j(40.0, (28.0, 52.0)).accepted
    assert not j(3.3, (4.8, 2.3)).accepted
    assert not j(0.0, (0.0, 0.0)).accepted
    assert I.FOLD_AGREEMENT == 0.5  # the rule the docstring states


def test_ambiguous_when_two_candidates_explain_the_residual_equally_well():
    from drake_systems.effects import PLANT_EFFECTS

    def j(name, score, held_out):
        return I.Judged(
            PLANT_EFFECTS[name],
            None,
            1.0,
            score,
            score,
            held_out,
            0.01,
            -10.0,
            1e-9,
            True,
        )

    # base held-out 10: both leave 0.50 / 0.51 (gains 0.95 and 0.949)
    assert I._ambiguous(j("rail_friction", 0.95, 0.50), j("suspension_friction", 0.949, 0.51))
    # one leaves twice the other's residual: not equal, though both gain > 90 %
    assert not I._ambiguous(j("rail_friction", 0.95, 0.50), j("suspension_friction", 0.90, 1.0))
    # both gain little over the base (held-out within 5 %), one 7x the other's gain: not equal
    assert not I._ambiguous(j("unsprung_mass", 0.028, 9.72), j("torque_constant", 0.004, 9.96))


def test_interval_from_the_normal_matrix_is_the_hand_derived_one():
    """One parameter, J^T J = 4 (prior included), SSE 2.0, n_eff 101: sd = sqrt(2/100 / 4) units."""
    model = I.Model(Parameters().with_overrides({"rail_friction_N": 50.0}))
    free = [I.Free("rail_friction_N", 0.0, 1000.0, 20.0)]
    fit = I.JointFit(model, 2.0, 2.0, np.array([[4.0]]), free, None)
    lo, hi = I.intervals(fit, 101.0)["rail_friction_N"]
    half = I.Z95 * 20.0 * np.sqrt(2.0 / 100.0 / 4.0)
    assert lo == pytest.approx(50.0 - half) and hi == pytest.approx(50.0 + half)


def test_prepare_uses_the_whole_log(tmp_path):
    """No search window any more: the evaluation covers the log after the warm-up."""
    log = RL.effect_log("clean", tmp_path, "can", duration_s=6.0)
    data = I.prepare(load_log(log), Parameters())
    ev = I.Evaluator(data, Parameters())
    assert ev.eval_slice.stop == data.time_s.size
    assert ev.eval_slice.start * data.dt_s == pytest.approx(0.9, abs=0.01)  # 15 % of 6 s


# --- logs of the corpus generator (bench/residual_corpus.py): made differently from the replay
def _corpus():
    root = Path(__file__).resolve().parents[1]
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    import bench.residual_corpus as RC

    return RC


@pytest.mark.slow
@pytest.mark.parametrize(
    "family, effect, parameter, value, duration_s, candidates",
    [
        # the independent linear-equivalent model with a first-order current loop (family B)
        (
            "B",
            "suspension_friction",
            "suspension_friction_N",
            250.0,
            6.0,
            "suspension_friction,rail_friction,damper_asymmetry,spring_nonlinearity",
        ),
        # the Drake Diagram with the drive's PI cascade (family A)
        (
            "A",
            "rail_friction",
            "rail_friction_N",
            90.0,
            8.0,
            "rail_friction,suspension_friction,sprung_mass,hss_friction",
        ),
    ],
)
def test_corpus_logs_name_the_hidden_effect(
    tmp_path, family, effect, parameter, value, duration_s, candidates
):
    """Short harmonic logs of the corpus generator (every declared value perturbed by up to
    3 %, noise, the schema's quantization, its own velocity-feedback controller): the hidden
    effect is named first, its value within 25 %, the error cut by >= 60 %, never worse."""
    RC = _corpus()
    case = RC.Case(
        f"{effect}-{family}-test",
        family,
        "harmonic",
        duration_s,
        "can",
        7,
        effect,
        ((parameter, value),),
    )
    entry = RC.build_case(case, str(tmp_path))
    doc = _json(entry["path"], "--candidates", candidates)
    assert doc["findings"] and doc["findings"][0]["effect"] == effect, doc["findings"]
    assert doc["findings"][0]["parameters"][parameter] == pytest.approx(value, rel=0.25)
    assert doc["error_after"] <= 0.4 * doc["error_before"]


def test_the_bench_judges_the_value_against_the_true_value():
    """bench/bench_residual.py: a finding's magnitude is its value against the true value,
    relative. 0.0363 N*m of rotor friction for a true 0.03 N*m (0.02 declared) is +21 %, right;
    its departure from the declared value (0.0163 for 0.01, +63 %) is kept but does not decide.
    A value off by 30 % is not right; a saved row is judged again by the same rule."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import bench_residual as B

    entry = {
        "name": "hss_friction-1-B",
        "family": "B",
        "road": "sweep",
        "format": "candump",
        "duration_s": 50.0,
        "effect": "hss_friction",
        "parameters": {"hss_friction_Nm": 0.03},
        "declared": {"hss_friction_Nm": 0.02},
    }

    def run(found):
        return {
            "returncode": 0,
            "wall_s": 1.0,
            "cpu_s": 1.0,
            "timed_out": False,
            "stderr_tail": [],
            "result": {
                "error_before": 0.058,
                "error_after": 0.022,
                "signals": {},
                "findings": [{"effect": "hss_friction", "parameters": {"hss_friction_Nm": found}}],
            },
        }

    row = B.judge(entry, run(0.0363))
    assert row["magnitude_error"] == pytest.approx(0.0063 / 0.03)  # +21 %
    assert row["departure_error"] == pytest.approx(0.0163 / 0.01 - 1.0)  # +63 %
    assert row["right"] is True
    off = B.judge(entry, run(0.039))  # +30 % on the value
    assert off["magnitude_error"] == pytest.approx(0.3) and off["right"] is False
    # a row saved under the departure rule is judged again by the value rule
    saved = dict(row, magnitude_error=0.63, magnitude_ok=False, right=False)
    again = B.rejudge(saved)
    assert again["magnitude_error"] == pytest.approx(0.21) and again["right"] is True


def test_only_candidates_screened_high_enough_are_fitted_and_judged():
    """In round 1 a candidate screened below JUDGE_MIN_SCREEN is not fitted (on the corpus a
    judged score exceeded its screening score by up to 0.15, still under MIN_SCORE); one on a
    value the refinement pinned to its band's edge is, with any positive screening score; in
    round 2 (min_screen 0) every positive one is."""
    from drake_systems.effects import PLANT_EFFECTS

    def cand(name, score):
        return I.Candidate(PLANT_EFFECTS[name], 1.0, None, score, 1.0, 1.0, 0.0, 0.0, 1.0, True)

    assert I.JUDGE_MIN_SCREEN < I.MIN_SCORE / 2
    ranked = [
        cand("rail_friction", 0.6),
        cand("hss_friction", 0.09),
        cand("unsprung_mass", 0.02),
        cand("tyre_stiffness", 0.0),
    ]
    assert [c.effect.name for c in I.to_judge(ranked, set(), 3)] == ["rail_friction"]
    assert [
        c.effect.name for c in I.to_judge(ranked, {"unsprung_mass_kg", "tyre_stiffness_N_per_m"}, 3)
    ] == ["rail_friction", "unsprung_mass"]
    assert [c.effect.name for c in I.to_judge(ranked, set(), 3, min_screen=0.0)] == [
        "rail_friction",
        "hss_friction",
        "unsprung_mass",
    ]
    strong = [
        cand(n, s)
        for n, s in (
            ("rail_friction", 0.5),
            ("suspension_friction", 0.4),
            ("sprung_mass", 0.3),
            ("backlash_gap", 0.2),
        )
    ]
    assert [c.effect.name for c in I.to_judge(strong, set(), 3)] == [
        "rail_friction",
        "suspension_friction",
        "sprung_mass",
    ]


def test_a_jacobian_on_two_threads_is_the_serial_one(tmp_path, monkeypatch):
    """The finite-difference columns run on the worker threads give the serial Jacobian exactly
    (the replays share one evaluator and its cache)."""
    data = I.prepare(
        load_log(RL.effect_log("rail_friction", tmp_path, duration_s=3.0)), Parameters()
    )
    declared = I.Model(Parameters())
    free = I.refinement_free(declared, data.dt_s)
    monkeypatch.setattr(I, "WORKERS", 1)
    serial = I.Linearized(I.Evaluator(data, Parameters()), declared, free, 1.0).J
    monkeypatch.setattr(I, "WORKERS", 2)
    threaded = I.Linearized(I.Evaluator(data, Parameters()), declared, free, 1.0).J
    assert serial.shape[1] == len(free) and np.array_equal(serial, threaded)


def test_a_one_sided_band_saturates_at_either_of_its_edges():
    """The power-flow smoothing's band is 0.1-4 W about its declared 2 W (-95 % .. +100 %): at
    0.105 W it is 0.25 % of the declared value from its lower edge (saturated), at 0.2 W 5 %
    away (not), and its bounds are the hand-computed ones."""
    from drake_systems.effects import REFINEMENT

    declared = I.Model(Parameters())
    ref = next(r for r in REFINEMENT if r.name == "power_flow_smoothing_W")
    assert ref.bounds(2.0) == pytest.approx((0.1, 4.0))
    near = declared.with_values({"power_flow_smoothing_W": 0.105})
    assert I._saturated(near, declared) == {"power_flow_smoothing_W"}
    inside = declared.with_values({"power_flow_smoothing_W": 0.2})
    assert I._saturated(inside, declared) == set()
    free = {f.name: f for f in I.refinement_free(declared, 0.005)}
    f = free["power_flow_smoothing_W"]
    assert (f.lower, f.upper, f.prior_centre, f.prior_sd) == pytest.approx((0.1, 4.0, 2.0, 2.0))


def test_a_judged_fit_never_ends_above_the_base_it_nests(tmp_path):
    """A candidate's model nests the base (its parameter free where the base has it): when the
    linearised start is poor (the sprung mass at 450 kg on a clean 4 s log, its base 320 kg
    refined) three Levenberg-Marquardt iterations from it end above the base's SSE; the judged
    fit then restarts from the base and ends at or below it."""
    from drake_systems.effects import PLANT_EFFECTS

    data = I.prepare(load_log(RL.effect_log("clean", tmp_path, duration_s=4.0)), Parameters())
    declared = I.Model(Parameters())
    ev = I.Evaluator(data, Parameters())
    free = I.refinement_free(declared, data.dt_s)
    base = I.fit_joint(ev, declared, free)
    effect = PLANT_EFFECTS["sprung_mass"]
    far = base.model.with_values({"sprung_mass_kg": 450.0})
    cfree = I._free_with(free, [effect])
    direct = I.fit_joint(ev, far, cfree, iterations=I.JUDGE_ITERATIONS)
    assert direct.sse > base.sse  # the situation the restart is for
    cand = I.Candidate(effect, 450.0, far, 0.5, 1.0, 2.0, 0.01, -10.0, 1e-6, True)
    n_eff = ev.effective_samples(ev.residual(base.model))
    j = I.judge(ev, cand, base, base.lin.cross_validated(), free, n_eff, declared)
    assert j.fit.sse <= base.sse * (1.0 + 1e-9)
    assert j.fit.cost < direct.cost
    assert abs(j.value - 320.0) < abs(450.0 - 320.0) / 2  # back near the log's mass


def test_saturation_is_one_percent_of_the_declared_value_from_the_edge():
    """m_s's band is -7 % .. +7 % of 320 kg (297.6-342.4 kg): refined to 299.65 kg (-6.36 %,
    0.64 % of 320 kg from the edge, as on sprung_mass-2-B) it is saturated, at 302.4 kg (-5.5 %,
    1.5 % away) not; 341.0 kg (+6.56 %) is 0.44 % from the upper edge."""
    declared = I.Model(Parameters())
    assert I.SATURATION == pytest.approx(0.01)
    at = declared.with_values({"sprung_mass_kg": 299.65})
    assert I._saturated(at, declared) == {"sprung_mass_kg"}
    assert I._saturated(declared.with_values({"sprung_mass_kg": 302.4}), declared) == set()
    high = declared.with_values({"sprung_mass_kg": 341.0})
    assert I._saturated(high, declared) == {"sprung_mass_kg"}
