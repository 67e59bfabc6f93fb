"""H-inf synthesis (Section IV.A): our gamma iteration, its verification, the PALS controllers."""

import math

import control
import numpy as np
import pytest
import scipy.optimize

from analysis.parameters import Parameters
from drake_systems import hinf


def scalar_problem(a):
    """x' = a x + w1 + u, z = [x; u], y = x + w2: both Riccatis are -k X^2 + 2 a X + 1 = 0
    (k = 1 - 1/gamma^2), X = (a + sqrt(a^2 + k))/k, and gamma_opt solves X = gamma."""
    P = control.ss(
        [[a]], [[1.0, 0.0, 1.0]], [[1.0], [0.0], [1.0]], [[0, 0, 0], [0, 0, 1], [0, 1, 0]]
    )
    f = lambda g: (a + math.sqrt(a * a + 1 - g**-2)) / (1 - g**-2) - g  # noqa: E731
    return P, scipy.optimize.brentq(f, 1.0 + 1e-9, 100.0)


@pytest.mark.parametrize("a, known", [(0.0, math.sqrt(2.0)), (1.0, 1.0 + math.sqrt(3.0))])
def test_gamma_iteration_finds_the_textbook_optimum(a, known):
    P, gopt = scalar_problem(a)
    assert gopt == pytest.approx(known, rel=1e-9)
    K, g = hinf.riccati_gamma_iteration(P, 1, 1)
    assert g == pytest.approx(known, rel=5e-3)
    cl = hinf.lft(P, K, 1, 1)
    assert hinf.is_stable(cl)
    norm, _ = hinf.hinf_norm(cl)
    assert known * (1 - 1e-6) <= norm <= g * (1 + 1e-6)  # no controller beats the optimum


def test_below_the_optimum_no_controller_exists():
    P, gopt = scalar_problem(1.0)
    with pytest.raises(hinf.RiccatiFailure):
        hinf.central_controller(P, 1, 1, 0.95 * gopt)


def test_slycot_agrees_on_the_textbook_problem():
    P, gopt = scalar_problem(0.0)
    K, g, rcond = hinf.slycot_hinfsyn(P, 1, 1, gamma0=10.0, timeout_s=60.0)
    assert g == pytest.approx(gopt, rel=1e-2)
    assert hinf.hinf_norm(hinf.lft(P, K, 1, 1))[0] == pytest.approx(gopt, rel=2e-2)


def test_timeout_guard():
    P, _ = scalar_problem(0.0)
    with pytest.raises(TimeoutError):
        hinf.slycot_hinfsyn(P, 1, 1, gamma0=10.0, timeout_s=1e-3)


def test_noise_floor_makes_d21_regular():
    P, _ = hinf.generalized_plant("torque")
    D21 = np.asarray(P.D)[3:, :3]
    assert np.linalg.matrix_rank(D21) == 2
    assert np.linalg.matrix_rank(np.asarray(P.D)[:3, 3:]) == 1  # D12 from the biproper W_eff
    no_floor = hinf.Weights(noise_floor_hz=1e12)  # floor pushed out of reach: D21 ~ 0
    P0, _ = hinf.generalized_plant("torque", weights=no_floor)
    assert np.max(np.abs(np.asarray(P0.D)[3:, :3])) < 1e-8


@pytest.fixture(scope="module")
def designs(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PALS_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        yield {s: hinf.design(s) for s in ("torque", "position")}


def test_controllers_are_verified_by_our_own_closed_loop(designs):
    """The gamma the iteration reports is the norm of our own closed loop F_l(P, K): stable, within
    1 % (measured 3.6450 reported, 3.6430 verified for the default weights)."""
    for d in designs.values():
        assert d.method == "riccati" and d.closed_loop_stable and d.consistent
        assert d.gamma_verified == pytest.approx(d.gamma_reported, rel=0.01)
        assert d.gamma_verified <= d.gamma_reported * (
            1 + 1e-6
        )  # ||F_l(P, K)|| < gamma for a central controller at gamma
        assert 1.0 < d.gamma_verified < 10.0


def test_an_inconsistent_synthesis_claim_is_flagged(monkeypatch):
    """A routine that claims a gamma its controller does not reach is reported, not trusted."""
    real = hinf.riccati_gamma_iteration
    monkeypatch.setattr(
        hinf, "riccati_gamma_iteration", lambda P, nu, ny: (real(P, nu, ny)[0], 0.5)
    )
    d = hinf.synthesize("torque")
    assert not d.consistent and d.gamma_verified > 1.0
    assert any("reported gamma 0.5" in n for n in d.notes)


def test_equal_effort_penalties_give_the_same_design_through_the_shaft(designs):
    """With the torque scheme's W_eff gain set to the position scheme's (8/350 per N*m), the two
    problems are one through the static map T_RC = k_LSS (beta1/beta2) dl_TOR: the controllers
    differ by that factor only. The default torque design (1/350 per N*m) is a different one."""
    t = hinf.design("torque", weights=hinf.Weights(torque_effort_gain_scale=8.0)).controller
    p = designs["position"].controller
    factor = hinf.effort_unit_factor("position", Parameters())  # N*m of T_RC per m of dl_TOR
    f = 2 * np.pi * np.array([0.1, 1.0, 2.0, 10.0])
    assert np.allclose(np.abs(t(1j * f)), factor * np.abs(p(1j * f)), rtol=1e-3)
    default = np.abs(designs["torque"].controller(1j * f))
    assert not np.allclose(default, factor * np.abs(p(1j * f)), rtol=0.1)


def _is_band_pass(gains) -> bool:
    """|K| at 0.1 Hz and at 20 Hz below half of the lowest |K| at 0.5, 2 and 5 Hz."""
    lo, band, hi = gains[0], gains[1:4], gains[4]
    return max(lo, hi) < 0.5 * min(band)


def test_controller_is_a_band_pass_for_both_inputs(designs):
    """Section IV.A: the (position) H-inf controller is a 0.5-5 Hz band-pass from y1 and from y2.
    The paper states no shape for the torque scheme's; with its W_eff gain as printed it is not
    one (measured |K_y2| 20.2 at 5 Hz, 20.1 at 20 Hz; docs/control.md)."""
    for d in (designs["position"],):
        g = hinf.band_gains(d.controller)
        assert g["frequency_hz"] == [0.1, 0.5, 2.0, 5.0, 20.0]
        for key in ("from_suspension_deflection", "from_sprung_acceleration"):
            assert _is_band_pass(g[key]), (d.scheme, key, g[key])


def test_the_printed_weights_give_no_band_pass(tmp_path, monkeypatch):
    """Why W_eff was changed: with eq. (24) as printed the controller keeps (or raises) its gain
    towards DC from both inputs (a constant torque costs only the flat 1/350)."""
    monkeypatch.setenv("PALS_CACHE_DIR", str(tmp_path))
    d = hinf.design("torque", weights=hinf.Weights.paper())
    assert d.consistent
    g = hinf.band_gains(d.controller)
    for key in ("from_suspension_deflection", "from_sprung_acceleration"):
        assert not _is_band_pass(g[key])
        assert g[key][0] > 0.5 * g[key][2]  # 0.1 Hz gain not below half the 2 Hz gain


def test_default_effort_gain_per_scheme():
    """Eq. (24)'s 1/350 on each scheme's own actuator quantity. Torque scheme: per N*m of its
    manipulated variable T_RC, as printed. Position scheme (dl_TOR in metres; 1/350 per metre
    diverges, docs/table3-active-gap.md): per newton of the linear equivalent actuator force
    F_RC = (beta1/beta2) T_RC (eq. 18), i.e. 8/350 per N*m: beta1/beta2 = sqrt(k_LSS_eq/k_LSS)
    = sqrt(211200/3300) = 8 from the paper's figures (eq. 20)."""
    from drake_systems import linear_model

    ratio = linear_model.Equivalents.from_parameters(Parameters()).beta1_over_beta2_rad_per_m
    assert ratio == pytest.approx(math.sqrt(211200.0 / 3300.0), rel=1e-3)
    w = hinf.Weights()
    per_newton = w.effort_gain_per_Nm * w.effort_scale("position") / ratio  # [1/N] on F_RC
    assert per_newton == pytest.approx(1.0 / 350.0, rel=1e-3)
    s = 1j * 2 * math.pi * 1e-3  # the weight's shape factors are 1 at DC, bar the added DC rise
    rise = w.effort_lowfreq_ratio**w.effort_lowfreq_order
    dc_position = abs(w.tf("position")["W_eff"](s)) / rise
    assert dc_position == pytest.approx(per_newton * ratio, rel=1e-2)
    dc_torque = abs(w.tf("torque")["W_eff"](s)) / rise
    assert dc_torque == pytest.approx(1.0 / 350.0, rel=1e-2)


def test_closed_loop_attenuates_the_2hz_body_resonance(designs):
    """Linear closed loop at 2 Hz, sprung acceleration over the open loop's: the position design
    cuts it by a paper-like amount (measured ratio 0.57); the torque design, with eq. (24)'s gain
    per N*m, by more (measured 0.30): in the rig model its losses, the motor's torque constant
    and the backlash take part of that away (docs/table3-active-gap.md)."""
    w = 2 * np.pi * 2.0
    ratios = {}
    for scheme in ("position", "torque"):
        P, sc = hinf.generalized_plant(scheme)
        K = hinf._rescale_to_plant(designs[scheme].controller, sc)
        closed = abs(hinf.lft(P, K, 1, 2)(1j * w)[0, 0])
        opened = abs(hinf.lft(P, control.ss([], [], [], np.zeros((1, 2))), 1, 2)(1j * w)[0, 0])
        ratios[scheme] = closed / opened
    assert 0.4 < ratios["position"] < 0.75
    assert 0.15 < ratios["torque"] < 0.45


def test_rocker_torque_stays_within_the_drive_at_the_2hz_road(designs):
    """2.75 cm p-p at 2 Hz: |T_RC| from the linear closed loop below K_e*i_peak*G_gbx = 153 N*m."""
    d = designs["torque"]
    from drake_systems import linear_model as lm

    g = lm.torque_model()
    K = d.controller
    s = 1j * 2 * np.pi * 2.0
    Gs = g(s)  # outputs [v, dl_s, dl_t, acc], inputs [road v, T]
    Ks = K(s)
    y_idx = [1, 3]
    Gyr, Gyu = Gs[y_idx, 0], Gs[y_idx, 1]
    road_v = 0.01375 * 2 * np.pi * 2.0
    T = (Ks @ Gyr) / (1 - Ks @ Gyu) * road_v
    p = Parameters()
    assert abs(T) < p.torque_constant_Nm_per_A * p.current_limit_peak_A * p.gearbox_ratio


def test_discretization_keeps_the_frequency_response(designs):
    K = designs["torque"].controller
    Kd = designs["torque"].discrete(200.0)
    f = np.array([0.1, 0.5, 2.0, 5.0, 20.0])
    z = np.exp(1j * 2 * np.pi * f * Kd.dt)
    hd = np.array([Kd.C @ np.linalg.solve(zz * np.eye(Kd.nstates) - Kd.A, Kd.B) + Kd.D for zz in z])
    hc = np.moveaxis(np.asarray(K(1j * 2 * np.pi * f)).reshape(1, 2, -1), -1, 0)
    assert np.allclose(np.abs(hd[:4]), np.abs(hc[:4]), rtol=0.01)  # the 0.1-5 Hz band
    assert np.allclose(np.abs(hd[4]), np.abs(hc[4]), rtol=0.10)  # warping near 20 Hz
    assert np.max(np.abs(np.linalg.eigvals(Kd.A))) < 1.0


def test_discrete_controller_steps_like_the_difference_equation(designs):
    Kd = designs["position"].discrete(200.0)
    rng = np.random.default_rng(0)
    ys = rng.normal(size=(50, 2)) * [0.005, 1.0]
    x = np.zeros(Kd.nstates)
    for y in ys:
        expect = Kd.C @ x + Kd.D @ y
        x = Kd.A @ x + Kd.B @ y
        assert np.allclose(Kd.step(y), expect)
    Kd.reset()
    assert not Kd.x.any()


def test_cache_is_keyed_by_the_inputs(designs, tmp_path, monkeypatch):
    monkeypatch.setenv("PALS_CACHE_DIR", str(tmp_path))
    d1 = hinf.design("torque")
    files = list(tmp_path.glob("hinf-torque-*.pkl"))
    assert len(files) == 1
    d2 = hinf.design("torque")
    assert np.allclose(d1.controller.A, d2.controller.A) and d2.gamma_verified == d1.gamma_verified
    hinf.design("torque", weights=hinf.Weights(torque_effort_gain_scale=2.0))  # new key
    hinf.design("torque", weights=hinf.Weights(effort_lowfreq_order=1))
    hinf.design("torque", Parameters().with_overrides({"sprung_mass_kg": 300.0}))
    hinf.design(
        "torque", Parameters().with_overrides({"epsilon": 0.7})
    )  # not a plant parameter: same key
    assert len(list(tmp_path.glob("hinf-torque-*.pkl"))) == 4
    files[0].write_bytes(b"garbage")  # a corrupt entry is recomputed, not fatal
    assert hinf.design("torque").consistent


def test_model_controller_cli_without_pydrake(tmp_path):
    """`pals model --controller` (and hinf/linear_model/backlash_df) run with pydrake blocked."""
    import json
    import os

    import no_pydrake

    code = """
        import sys
        from pals_cli.main import cli
        cli(["model", "--controller", "--json", "--figures", sys.argv[1]])
    """
    env = {**os.environ, "PALS_CACHE_DIR": str(tmp_path / "cache"), "MPLBACKEND": "Agg"}
    proc = no_pydrake.run(code, tmp_path / "figs", env=env)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    g = doc["schemes"]["torque"]["gains"]
    assert g["frequency_hz"] == [0.1, 0.5, 2.0, 5.0, 20.0]
    assert doc["schemes"]["torque"]["gamma_verified"] == pytest.approx(
        doc["schemes"]["torque"]["gamma_reported"], rel=0.01
    )
    assert doc["epsilon"]["applied"] == 0.5
    assert (tmp_path / "figs" / "controller_bode.png").stat().st_size > 10_000
    assert (tmp_path / "figs" / "epsilon.png").stat().st_size > 5_000
    assert "pydrake" not in proc.stderr
