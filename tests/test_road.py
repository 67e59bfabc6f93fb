"""Road cases: the paper's harmonic, bump and sweep (Section V) and ISO 8608 random roads."""

import numpy as np
import pytest
from scipy.signal import welch

from analysis.errors import ConfigError
from analysis.roads import (
    ISO_BAND_CYCLES_PER_M,
    ISO_N0_CYCLES_PER_M,
    RoadSpec,
    iso_spatial_profile,
    parse_road,
    road_at,
    road_profile,
    sweep_frequency_hz,
)


def _zero_crossings_up(t, z):
    i = np.nonzero((z[:-1] < 0) & (z[1:] >= 0))[0]
    return t[i] - z[i] * (t[i + 1] - t[i]) / (z[i + 1] - z[i])


def test_harmonic_is_2hz_with_2_75_cm_peak_to_peak_after_the_ramp():
    t, z, zd = road_profile(parse_road("harmonic"), 4.0)
    steady = t >= 0.5
    assert z[steady].max() - z[steady].min() == pytest.approx(0.0275, rel=1e-4)
    assert np.diff(_zero_crossings_up(t[steady], z[steady])) == pytest.approx(0.5, abs=1e-6)
    assert abs(z[steady].mean()) < 1e-4  # centred on the static equilibrium


def test_every_case_starts_at_rest_and_velocity_is_the_derivative():
    for text in ("harmonic", "bump", "sweep", "iso8608:C"):
        spec = parse_road(text)
        t, z, zd = road_profile(spec, 3.0, 1e-4)
        assert z[0] == 0.0 and zd[0] == pytest.approx(0.0, abs=1e-12), text
        # central differences agree with the analytic velocity (to the O(dt^2) of the difference)
        fd = np.gradient(z, t)[1:-1]
        scale = np.max(np.abs(zd)) + 1e-12
        assert np.max(np.abs(fd - zd[1:-1])) < 2e-3 * scale, text
        assert np.max(np.abs(np.diff(z))) < 0.01 * (z.max() - z.min() + 1e-12), f"{text}: jump"


def test_bump_is_2_75_cm_high_1_4_m_long_at_10_kmh():
    spec = parse_road("bump")
    t, z, _ = road_profile(spec, 2.0, 1e-4)
    assert z.max() == pytest.approx(0.0275, rel=1e-6)
    on = t[z > 1e-12]
    speed = 10 / 3.6
    assert on[0] == pytest.approx(spec.start_s, abs=2e-4)
    assert (on[-1] - on[0]) * speed == pytest.approx(1.4, abs=1e-3)
    assert t[np.argmax(z)] == pytest.approx(spec.start_s + 0.7 / speed, abs=2e-4)
    assert np.all(z >= 0)


def test_bump_speed_option_changes_duration():
    t, z, _ = road_profile(parse_road("bump:speed=5"), 2.0, 1e-4)
    on = t[z > 1e-12]
    assert (on[-1] - on[0]) == pytest.approx(1.4 / 5.0, abs=2e-4)


def test_sweep_instantaneous_frequency_rises_linearly_to_2_5_hz_in_50_s():
    spec = parse_road("sweep")
    t, z, _ = road_profile(spec, 50.0)
    up = _zero_crossings_up(t, z)
    f_meas = 1.0 / np.diff(up)
    mid = 0.5 * (up[1:] + up[:-1])
    assert f_meas == pytest.approx(2.5 * mid / 50.0, rel=0.01, abs=0.01)
    assert sweep_frequency_hz(spec, np.array([0.0, 25.0, 50.0, 60.0])) == pytest.approx(
        [0, 1.25, 2.5, 2.5]
    )
    late = t > 10
    assert z[late].max() - z[late].min() == pytest.approx(0.0275, rel=1e-3)


@pytest.mark.parametrize("cls, gd", [("A", 16e-6), ("C", 256e-6), ("H", 262144e-6)])
def test_iso8608_psd_matches_the_class_geometric_mean(cls, gd):
    spec = parse_road(f"iso8608:{cls}:seed=7")
    assert spec.iso_gd_n0_m3 == pytest.approx(gd)
    dx = 0.01
    x = np.arange(0.0, 1024.0, dx)
    z, _ = iso_spatial_profile(spec, x)
    n, psd = welch(z, fs=1.0 / dx, nperseg=2**14)
    target = gd * (np.maximum(n, 1e-9) / ISO_N0_CYCLES_PER_M) ** -2.0
    for lo, hi in [(0.03, 0.1), (0.1, 0.3), (0.3, 1.0), (1.0, 2.5)]:
        band = (n >= lo) & (n < hi)
        ratio = np.exp(np.mean(np.log(psd[band] / target[band])))
        assert ratio == pytest.approx(1.0, abs=0.25), (lo, hi)
    # deterministic amplitudes: the variance is exactly the integral of G_d over the band
    n1, n2 = ISO_BAND_CYCLES_PER_M
    var = gd * ISO_N0_CYCLES_PER_M**2 * (1 / n1 - 1 / n2)
    assert np.var(z) == pytest.approx(var, rel=0.03)


def test_iso8608_seed_reproduces_and_is_independent_of_duration():
    a = road_profile(parse_road("iso8608:D", seed=3), 5.0)[1]
    b = road_profile(parse_road("iso8608:D:seed=3"), 10.0)[1]
    c = road_profile(parse_road("iso8608:D", seed=4), 5.0)[1]
    assert np.array_equal(a, b[: a.size])
    assert np.max(np.abs(a - c)) > 1e-3


def test_iso8608_speed_scales_time():
    slow = parse_road("iso8608:C:speed=5:ramp=0")
    fast = parse_road("iso8608:C:speed=10:ramp=0")
    t = np.linspace(0.0, 2.0, 201)
    assert road_at(fast, t)[0] == pytest.approx(road_at(slow, 2 * t)[0], abs=1e-12)
    assert road_at(fast, t)[1] == pytest.approx(2 * road_at(slow, 2 * t)[1], abs=1e-9)


@pytest.mark.parametrize(
    "text",
    [
        "",
        "foo",
        "iso8608",
        "iso8608:Z",
        "iso8608:speed=3",
        "bump:wat=1",
        "bump:speed=x",
        "bump:speed=-1",
        "sweep:f1=nan",
        "harmonic:=3",
    ],
)
def test_bad_roads_raise_one_line_config_errors(text):
    with pytest.raises(ConfigError) as info:
        parse_road(text)
    assert "\n" not in str(info.value)


def test_label_round_trips():
    for text in ("harmonic", "iso8608:E:speed=20:seed=5", "bump:start=0.5", "sweep:f1=3"):
        spec = parse_road(text)
        assert parse_road(spec.label()) == spec
    assert RoadSpec().label() == "harmonic"


def test_drake_source_outputs_road_and_velocity():
    pytest.importorskip("pydrake")
    from pydrake.systems.framework import DiagramBuilder

    from drake_systems.road import add_road_source

    for text in ("harmonic", "iso8608:C"):
        spec = parse_road(text)
        builder = DiagramBuilder()
        port = add_road_source(builder, spec, 2.0)
        builder.ExportOutput(port, "road")
        diagram = builder.Build()
        ctx = diagram.CreateDefaultContext()
        for time in (0.0, 0.3333, 1.23456, 2.0):
            ctx.SetTime(time)
            z, zd = diagram.GetOutputPort("road").Eval(ctx)
            ez, ezd = road_at(spec, np.array([time]))
            assert z == pytest.approx(ez[0], abs=1e-7) and zd == pytest.approx(ezd[0], abs=1e-4), (
                text,
                time,
            )
