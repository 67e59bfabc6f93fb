"""The chosen hard points reproduce the paper's equivalents at static equilibrium (within 2 %)."""

import numpy as np
import pytest

from analysis.parameters import Parameters
from drake_systems.geometry import Geometry


@pytest.fixture(scope="module")
def eq():
    return Geometry(Parameters()).equivalents()


@pytest.mark.parametrize(
    "key, paper",
    [
        ("k_sd_eq_N_per_m", 57986.0),  # eq. (14), both terms
        ("c_sd_eq_Ns_per_m", 2029.0),  # eq. (15)
        ("k_lss_eq_N_per_m", 211200.0),  # eq. (20)
        ("beta1_over_beta2_rad_per_m", 8.0),
    ],
)
def test_equivalents_match_paper(eq, key, paper):
    assert eq[key] == pytest.approx(paper, rel=0.02)


def test_motion_ratio_and_compression_shortens_strut(eq):
    assert abs(eq["beta3_over_beta2"]) == pytest.approx(0.59, rel=0.02)
    assert eq["beta3_m_per_rad"] < 0  # wheel up shortens the strut
    assert eq["strut_preload_N"] > 0  # compressed at rest


def test_strut_preload_carries_sprung_weight(eq):
    p = Parameters()
    # virtual work: F_SD * |beta3/beta2| = m_s g
    assert eq["strut_preload_N"] * abs(eq["beta3_over_beta2"]) == pytest.approx(
        p.sprung_mass_kg * p.gravity_m_s2, rel=1e-6
    )


def test_eq14_is_the_second_derivative_of_strut_energy():
    """k_SD^eq is d^2 V_SD / d l_s^2 (the definition behind eq. 14), by finite differences in
    l_s."""
    g = Geometry(Parameters())
    p = g.p
    l0 = g.strut_free_length_m()

    def energy(ls):
        th = np.arcsin(ls / p.wishbone_length_m)
        return 0.5 * p.strut_stiffness_N_per_m * (g.kinematics(th).strut_length - l0) ** 2

    h = 1e-4
    k_fd = (energy(h) - 2 * energy(0.0) + energy(-h)) / h**2
    assert k_fd == pytest.approx(g.equivalents()["k_sd_eq_N_per_m"], rel=1e-3)


def test_four_bar_closes_over_the_stroke():
    g = Geometry(Parameters())
    p = g.p
    for th in np.linspace(-0.15, 0.15, 31):
        k = g.kinematics(th)
        ey, ez = p.strut_mount_radius_m * np.cos(th), p.strut_mount_radius_m * np.sin(th)
        assert np.hypot(
            k.joint_y - p.rocker_pivot_y_m, k.joint_z - p.rocker_pivot_z_m
        ) == pytest.approx(p.rocker_length_m)
        assert np.hypot(k.joint_y - ey, k.joint_z - ez) == pytest.approx(p.pushrod_length_m)


def test_wheel_scrubs_sideways_with_deflection():
    g = Geometry(Parameters())
    y0 = g.kinematics(0.0).wheel_y
    assert g.kinematics(0.1).wheel_y < y0 and g.kinematics(-0.1).wheel_y < y0


def test_beta_lss_inverts_geometry():
    g = Geometry(Parameters())
    assert g.beta_lss(0.0) == pytest.approx(1 / 8.0, rel=0.01)
    assert g.beta_lss(np.array([-0.01, 0.0, 0.01])).shape == (3,)


def test_scalar_math_path_equals_the_numpy_path():
    """The per-period scalar paths (math functions on floats) give the numpy path's values."""
    import numpy as np

    from analysis.parameters import Parameters
    from drake_systems.geometry import MATH_OPS, NUMPY_OPS, Geometry

    g = Geometry(Parameters())
    dl = np.linspace(-0.06, 0.06, 41)
    np.testing.assert_allclose(
        [g.theta_from_deflection(float(v)) for v in dl],
        g.theta_from_deflection(dl),
        rtol=1e-15,
        atol=1e-16,
    )
    assert np.isnan(g.theta_from_deflection(float("nan")))
    for th in g.theta_from_deflection(dl)[::8]:
        km, kn = g.kinematics(float(th), MATH_OPS), g.kinematics(np.float64(th), NUMPY_OPS)
        for name in ("wheel_y", "wheel_z", "rocker_angle", "strut_length", "joint_y", "joint_z"):
            assert getattr(km, name) == pytest.approx(
                float(getattr(kn, name)), rel=1e-14, abs=1e-15
            )
    b = g.betas(0.01)
    assert g.beta_lss(
        float(g.p.wishbone_length_m * (np.sin(0.01) - np.sin(g.p.wishbone_angle_eq_rad)))
    ) == pytest.approx(b["beta2"] / b["beta1"], rel=1e-9)
