"""The four-bar's mean shift as the band of a deflection or LSS-angle offset in ``pals residual``.

The replay's strut and rocker act through the four-bar: the strut force along the deflection and
the rocker angle have quadratic terms, so under motion the mean deflection and LSS angle move
from a linear suspension's by (k2/k1) <x^2>. A log of a linear-equivalent rig lacks that shift;
an offset within GEOMETRY_OFFSET_MARGIN x it is not a sensor effect. Logs of
``tests/residual_input_logs.py`` (a linear-equivalent quarter car in numba, not the replay).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from analysis.parameters import Parameters
from drake_systems import identify as I
from drake_systems.geometry import Geometry
from pals_cli.main import cli

sys.path.insert(0, str(Path(__file__).parent))
import residual_input_logs as L  # noqa: E402


def _strut_force_along_deflection(p: Parameters, x: float) -> float:
    """Strut spring force referred to the deflection [N] at deflection ``x`` [m]: k_SD (l - l0)
    times dl/dx, dl/dx by a central difference."""
    g, h = Geometry(p), 1e-6

    def length(xx):
        return float(g.kinematics(np.arcsin(xx / p.wishbone_length_m)).strut_length)

    dl = (length(x + h) - length(x - h)) / (2 * h)
    return p.strut_stiffness_N_per_m * (length(x) - g.strut_free_length_m()) * dl


def test_the_band_is_the_mean_shift_of_the_four_bars_quadratic_term():
    """From three strut forces at 0 and +-5 mm (k1 = (F+ - F-) / 2a, k2 = (F+ + F- - 2 F0) /
    2a^2) the deflection's mean shift for <x^2> = (12 mm)^2 is (k2/k1) <x^2>; the function's
    cubic fit over +-40 mm gives it within 3 %, grows as the variance (4x for twice the RMS)
    and is 0 without a deflection signal."""
    p = Parameters()
    a = 0.005
    f_minus, f0, f_plus = (_strut_force_along_deflection(p, x) for x in (-a, 0.0, a))
    k1 = (f_plus - f_minus) / (2 * a)
    k2 = (f_plus + f_minus - 2 * f0) / (2 * a * a)
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 0.012, 20000)
    band = I.geometric_offset_band(p, x)
    assert band["suspension_deflection_m"] == pytest.approx(abs(k2 / k1) * np.var(x), rel=0.03)
    assert band["suspension_deflection_m"] > 0 and band["lss_angle_rad"] > 0
    double = I.geometric_offset_band(p, 2.0 * x)
    for name in band:
        assert double[name] == pytest.approx(4.0 * band[name], rel=1e-9)
    assert I.geometric_offset_band(p, None) == {
        "suspension_deflection_m": 0.0,
        "lss_angle_rad": 0.0,
    }


def _findings(sig: dict, tmp_path: Path, name: str) -> list[dict]:
    log = L.write(L.bus(sig), tmp_path / name)
    res = CliRunner().invoke(cli, ["residual", str(log), "--json"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)["findings"]


@pytest.mark.slow
def test_a_passive_linear_log_has_no_offset_but_a_real_one_is_found(tmp_path):
    """12 s with the drive never enabled (the generator's linear spring on its road), every
    candidate: the four-bar's mean shift (0.74 mm, and 5.3 mrad of LSS angle: both named as
    sensor offsets, score 0.29 and 0.34, without the band) is not taken for an offset; the
    same log with 2 mm added to the deflection names that offset."""
    sig = L.simulate(12.0, enable_at_s=1e9, seed=2)
    assert _findings(sig, tmp_path, "passive.log") == []
    shifted = dict(sig)
    shifted["suspension_deflection_m"] = sig["suspension_deflection_m"] + 0.002
    found = _findings(shifted, tmp_path, "offset.log")
    assert found and found[0]["effect"] == "sensor_offset"
    assert found[0]["channel"] == "suspension_deflection_m"
