"""Metrics, ISO 2631-1 W_k weighting, CAN-message alignment and log loading (analysis.*)."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from repo_files import SAMPLE_LOG

from analysis import iso2631, metrics
from analysis.errors import ConfigError, LogFormatError
from analysis.log_tables import add_derived_signals, can_messages_to_topics
from analysis.parameters import Parameters
from analysis.schema import BODY, DRIVE, SUSPENSION, TIME, WHEEL
from can_bridge.logfiles import McapLogWriter, load_log

SAMPLE = str(SAMPLE_LOG)


# ---------------------------------------------------------------- ISO 2631-1 W_k -----------
# ISO 2631-1:1997 Table 3, W_k weighting factors (x1000) at one-third-octave band centres.
WK_TABLE = {
    0.1: 31.2,
    0.5: 418,
    1.0: 482,
    2.0: 531,
    4.0: 967,
    6.3: 1054,
    8.0: 1036,
    12.5: 902,
    31.5: 405,
    63: 186,
    100: 88.7,
}


@pytest.mark.parametrize("nominal_hz,factor", sorted(WK_TABLE.items()))
def test_wk_magnitude_matches_the_standards_table(nominal_hz, factor):
    # the table is evaluated at the exact band centres 10^(n/10) Hz
    exact = 10.0 ** (round(10.0 * math.log10(nominal_hz)) / 10.0)
    assert iso2631.wk_magnitude(exact)[0] == pytest.approx(factor / 1000.0, rel=0.01)


def test_wk_weighted_rms_of_a_sine_is_its_rms_times_the_gain():
    fs = 500.0
    t = np.arange(0, 20.0, 1 / fs)
    for f in (0.8, 2.0, 4.0, 16.0):
        a = 3.0 * np.sin(2 * np.pi * f * t) + 0.7  # the offset has zero weight (high-pass)
        expected = 3.0 / math.sqrt(2) * iso2631.wk_magnitude(f)[0]
        assert iso2631.wk_weighted_rms(a, fs) == pytest.approx(expected, rel=1e-6)


def test_time_domain_wk_filter_agrees_with_the_analog_weighting_in_steady_state():
    fs = 1000.0
    t = np.arange(0, 30.0, 1 / fs)
    a = np.sin(2 * np.pi * 5.0 * t)
    y = iso2631.wk_filter(a, fs)[int(10 * fs) :]  # after the 0.4 Hz high-pass transient
    assert math.sqrt(np.mean(y**2)) == pytest.approx(
        iso2631.wk_magnitude(5.0)[0] / math.sqrt(2), rel=5e-3
    )


def test_iso_rms_of_jittered_timestamps_is_resampled():
    rng = np.random.default_rng(0)
    t = np.arange(0, 10.0, 5e-3) + rng.uniform(0, 2e-4, 2000)
    a = np.sin(2 * np.pi * 2.0 * t)
    assert metrics.iso2631_wk_rms(t, a) == pytest.approx(
        iso2631.wk_magnitude(2.0)[0] / math.sqrt(2), rel=0.01
    )


# ---------------------------------------------------------------- plain metrics ------------


def test_rms_metrics_are_about_the_mean():
    assert metrics.rms_about_mean([1, 2, 3, 4]) == pytest.approx(math.sqrt(1.25))
    assert metrics.rms_about_mean([np.nan, 5.0, 5.0]) == 0.0
    assert math.isnan(metrics.rms_about_mean([]))
    t = np.arange(0, 1.0, 1e-3)
    a = 2.0 + 1.5 * np.sin(2 * np.pi * 2 * t)
    assert metrics.sprung_acceleration_rms(a) == pytest.approx(1.5 / math.sqrt(2), rel=1e-9)
    ls = 0.004 + 0.01 * np.sin(2 * np.pi * 2 * t)  # 10 mm amplitude about a 4 mm offset
    assert metrics.suspension_deflection_rms_mm(ls) == pytest.approx(10 / math.sqrt(2), rel=1e-9)


def test_power_means_split_by_the_sign_of_mechanical_power():
    torque = [1.0, 1.0, -1.0, 0.0, 1.0]
    speed = [10.0, 20.0, 10.0, 5.0, -3.0]
    power = [12.0, 25.0, -8.0, 0.3, -2.0]  # last: generating (T*w < 0)
    m = metrics.power_metrics(power, torque, speed)
    assert m["power_motoring_mean_W"] == pytest.approx(18.5)
    assert m["power_generating_mean_W"] == pytest.approx(-5.0)
    assert m["power_total_mean_W"] == pytest.approx((12 + 25 - 8 + 0.3 - 2) / 5)
    assert m["power_motoring_peak_W"] == 25.0
    assert m["motoring_fraction"] == pytest.approx(0.4)
    passive = metrics.power_metrics([0.1, 0.1], [0.0, 0.0], [1.0, 2.0])
    assert math.isnan(passive["power_motoring_mean_W"]) and passive[
        "power_total_mean_W"
    ] == pytest.approx(0.1)


def test_derived_torque_and_power_from_iq():
    p = Parameters()
    topics = {
        DRIVE.name: pd.DataFrame(
            {TIME: [0.0, 1.0], "hss_speed_rad_s": [100.0, -50.0], "iq_A": [2.0, 1.0]}
        )
    }
    assert add_derived_signals(topics, p) == ["electromagnetic_torque_Nm", "pmsm_power_W"]
    d = topics[DRIVE.name]
    assert d["electromagnetic_torque_Nm"].tolist() == pytest.approx(
        [1.02, 0.51]
    )  # K_e = 0.51 N*m/A
    # P = T*w + 1.5*R_s*iq^2 with R_s = 0.6 ohm
    assert d["pmsm_power_W"].tolist() == pytest.approx([102 + 1.5 * 0.6 * 4, -25.5 + 1.5 * 0.6 * 1])


def test_speed_overshoot_is_small_for_a_sine_and_large_for_spikes():
    t = np.arange(0, 2.0, 1e-3)
    w = 50 * np.sin(2 * np.pi * 2 * t)
    m = metrics.speed_metrics(w)
    assert m["hss_speed_peak_rad_s"] == pytest.approx(50, rel=1e-4)
    assert m["hss_speed_overshoot_percent"] == pytest.approx(
        100 * (1 / math.sin(0.95 * math.pi / 2) - 1), abs=0.05
    )
    w[500] = 80.0
    assert metrics.speed_metrics(w)["hss_speed_overshoot_percent"] == pytest.approx(
        100 * (80 / 50 / math.sin(0.95 * math.pi / 2) - 1), rel=1e-3
    )


def test_time_at_current_limit():
    t = np.arange(0, 1.0, 1e-3)
    iq = np.where((t >= 0.2) & (t < 0.3 - 1e-9), -7.4, 1.0)  # 7.4 A >= 0.98*7.5 A for 100 samples
    m = metrics.current_metrics(t, iq, 7.5)
    assert m["iq_peak_A"] == 7.4
    assert m["time_at_current_limit_s"] == pytest.approx(0.1, abs=1e-9)
    assert m["current_limit_fraction"] == pytest.approx(0.1)
    assert metrics.current_metrics(t, np.full(t.size, 7.3), 7.5)["time_at_current_limit_s"] == 0.0


def test_tyre_load_variation():
    f = 3630.0 + 500 * np.sin(np.linspace(0, 20 * np.pi, 2001))
    m = metrics.tyre_load_metrics(f)
    assert m["tyre_load_rms_N"] == pytest.approx(500 / math.sqrt(2), rel=1e-3)
    assert m["tyre_load_relative_rms"] == pytest.approx(500 / math.sqrt(2) / 3630, rel=1e-3)


def test_window_parsing_and_selection():
    assert metrics.parse_window("1:2.5") == (1.0, 2.5)
    assert metrics.parse_window(":3") == (0.0, 3.0)
    assert metrics.parse_window("2:") == (2.0, None)
    for bad in ("3", "a:b", "2:1", "-1:2"):
        with pytest.raises(ConfigError):
            metrics.parse_window(bad)
    t = np.arange(0, 5.0, 0.5)
    topics = {BODY.name: pd.DataFrame({TIME: t, "sprung_acceleration_m_s2": t})}
    win, window_s = metrics.select_window(topics, (1.0, 2.0))
    assert win[BODY.name][TIME].tolist() == [1.0, 1.5, 2.0] and window_s == (1.0, 2.0)
    _, window_s = metrics.select_window(topics, (1.0, None))
    assert window_s == (1.0, 4.5)


def test_reduction_percent():
    base = {k: math.nan for k in metrics.METRICS}
    base.update(sprung_acceleration_rms_m_s2=2.70, suspension_deflection_rms_mm=8.6)
    act = dict(
        base,
        sprung_acceleration_rms_m_s2=1.89,
        suspension_deflection_rms_mm=4.0,
        power_total_mean_W=8.3,
    )
    red = metrics.reduction_percent(act, base)
    # the paper's Table III: 2.70 -> 1.89 m/s^2 is a 30.0 % reduction, 8.6 -> 4.0 mm 53.5 %
    assert red["sprung_acceleration_rms_m_s2"] == pytest.approx(30.0)
    assert red["suspension_deflection_rms_mm"] == pytest.approx(53.49, abs=0.01)
    assert math.isnan(red["power_total_mean_W"])
    signs = metrics.reduction_percent(
        dict(base, power_total_mean_W=8.3, power_generating_mean_W=-25.1),
        dict(base, power_total_mean_W=-0.01, power_generating_mean_W=-18.1),
    )
    assert math.isnan(signs["power_total_mean_W"])  # opposite signs: no reduction
    assert signs["power_generating_mean_W"] == pytest.approx(100 * (-18.1 + 25.1) / 18.1)


# ---------------------------------------------------------------- CAN alignment ------------


def test_can_messages_align_onto_the_base_message_instants():
    k = np.arange(10)
    t0 = 1000.0
    sync = t0 + k * 5e-3
    messages = {
        "DRIVE_TPDO2": {TIME: sync + 250e-6, "hss_speed_rad_s": k * 1.0, "iq_A": k * 0.1},
        "DRIVE_TPDO1": {
            TIME: np.delete(sync + 120e-6, 4),
            "electromagnetic_torque_Nm": np.delete(k * 0.051, 4),
            "lss_angle_rad": np.delete(k * 1e-3, 4),
        },
        "DRIVE_RPDO2": {TIME: np.array([t0 + 0.012]), "mode_of_operation": np.array([10])},
        "RIG_IO_TPDO1": {
            TIME: sync + 380e-6,
            "sprung_acceleration_m_s2": k * 0.5,
            "suspension_deflection_m": k * 1e-4,
            "road_position_m": k * 0.0,
            "rig_io_sample_counter": k,
        },
    }
    topics = can_messages_to_topics(messages, start_time_s=t0)
    drive = topics[DRIVE.name]
    # base = TPDO2 (two measured drive signals); times from the log's first frame
    np.testing.assert_allclose(drive[TIME], k * 5e-3 + 250e-6, atol=1e-9)
    torque = drive["electromagnetic_torque_Nm"].to_numpy()
    np.testing.assert_allclose(np.delete(torque, 4), np.delete(k * 0.051, 4))
    assert math.isnan(torque[4])  # TPDO1 of cycle 4 missing: nothing within half a period
    mode = drive["mode_of_operation"].to_numpy()
    assert np.isnan(mode[:3]).all() and (mode[3:] == 10).all()  # event-driven: held from t=12 ms
    assert list(drive.columns)[:3] == [TIME, "hss_speed_rad_s", "iq_A"]
    np.testing.assert_allclose(topics[BODY.name]["sprung_acceleration_m_s2"], k * 0.5)
    assert topics["/actuator/shaft"]["lss_angle_rad"].size == 9


# ---------------------------------------------------------------- loading ------------------


def _mcap(path, *, start=0.0, metadata=None):
    t = start + np.arange(0, 2.0, 1e-3)
    with McapLogWriter(path) as w:
        if metadata:
            w.add_metadata("pals", metadata)
        w.add_topic(BODY)
        w.write_block(BODY.name, t, np.column_stack([0 * t, 0 * t, np.sin(2 * np.pi * 2 * t)]))
        w.add_topic(DRIVE, ["hss_speed_rad_s", "iq_A"])
        w.write_block(DRIVE.name, t + 0.5, np.column_stack([10 + 0 * t, 2 + 0 * t]))
    return path


def test_load_mcap_times_from_first_sample_and_derived_power(tmp_path):
    params = json.dumps({"stator_resistance_ohm": 1.0, "not_a_parameter": 3})
    log = load_log(_mcap(tmp_path / "a.mcap", start=3.0, metadata={"parameters": params}))
    assert log.source == "mcap" and log.frames is None and log.start_time_s == 3.0
    assert log.topics[BODY.name][TIME].iloc[0] == 0.0
    assert log.topics[DRIVE.name][TIME].iloc[0] == pytest.approx(0.5)
    # R_s = 1 ohm from the log's metadata: P = 0.51*2*10 + 1.5*1*4
    assert log.topics[DRIVE.name]["pmsm_power_W"].iloc[0] == pytest.approx(10.2 + 6.0)
    log = load_log(tmp_path / "a.mcap", overrides={"stator_resistance_ohm": 0.0})
    assert log.topics[DRIVE.name]["pmsm_power_W"].iloc[0] == pytest.approx(10.2)
    with pytest.raises(ConfigError, match="no_such"):
        load_log(tmp_path / "a.mcap", overrides={"no_such": 1.0})


def test_logged_power_is_kept_unless_a_parameter_is_overridden(tmp_path):
    path = tmp_path / "p.mcap"
    with McapLogWriter(path) as w:
        w.add_topic(DRIVE, ["hss_speed_rad_s", "iq_A", "electromagnetic_torque_Nm", "pmsm_power_W"])
        w.write(DRIVE.name, 0.0, [10.0, 2.0, 1.02, 99.0])
    assert load_log(path).topics[DRIVE.name]["pmsm_power_W"].iloc[0] == 99.0
    assert load_log(path, overrides={"stator_resistance_ohm": 0.0}).topics[DRIVE.name][
        "pmsm_power_W"
    ].iloc[0] == pytest.approx(10.2)


def test_bad_inputs_are_one_line_log_format_errors(tmp_path):
    with pytest.raises(LogFormatError, match="no such file"):
        load_log(tmp_path / "missing.mcap")
    (tmp_path / "x.txtx").write_text("hello")
    with pytest.raises(LogFormatError, match="unknown log format"):
        load_log(tmp_path / "x.txtx")
    (tmp_path / "y.mcap").write_text("hello")
    with pytest.raises(LogFormatError, match="not an MCAP file"):
        load_log(tmp_path / "y.mcap")
    raw_only = tmp_path / "raw.mcap"
    with McapLogWriter(raw_only) as w:
        w.write_raw_can(0.0, 0x181, b"\0" * 8)
    with pytest.raises(LogFormatError, match="raw CAN frames only"):
        load_log(raw_only)
    network_only = tmp_path / "net.mcap"
    from analysis.schema import NETWORK

    with McapLogWriter(network_only) as w:
        w.add_topic(NETWORK, ["sync_counter"])
        w.write(NETWORK.name, 0.0, [1.0])
    with pytest.raises(LogFormatError, match="no rig signals"):
        load_log(network_only)


def test_metrics_of_a_synthetic_log(tmp_path):
    path = tmp_path / "m.mcap"
    t = np.arange(0, 4.0, 1e-3)
    with McapLogWriter(path) as w:
        w.add_topic(BODY)
        w.write_block(
            BODY.name, t, np.column_stack([0 * t, 0 * t, 2.0 * np.sin(2 * np.pi * 2 * t)])
        )
        w.add_topic(SUSPENSION, ["suspension_deflection_m"])
        w.write_block(SUSPENSION.name, t, 0.008 * np.sin(2 * np.pi * 2 * t))
        w.add_topic(WHEEL, ["tyre_force_N"])
        w.write_block(WHEEL.name, t, 3600 + 100 * np.sin(2 * np.pi * 2 * t))
    log = load_log(path)
    m, window_s = metrics.compute_metrics(log.topics, current_limit_A=7.5, window=(1.0, 3.0))
    assert window_s == (1.0, 3.0)
    assert m["sprung_acceleration_rms_m_s2"] == pytest.approx(2 / math.sqrt(2), rel=1e-3)
    assert m["suspension_deflection_rms_mm"] == pytest.approx(8 / math.sqrt(2), rel=1e-3)
    assert m["iso2631_wk_rms_m_s2"] == pytest.approx(
        2 / math.sqrt(2) * iso2631.wk_magnitude(2.0)[0], rel=0.01
    )
    assert m["tyre_load_rms_N"] == pytest.approx(100 / math.sqrt(2), rel=1e-3)
    assert math.isnan(m["power_total_mean_W"]) and math.isnan(m["iq_peak_A"])
    assert set(m) == set(metrics.METRICS)


def test_shared_sample_log_matches_the_independent_decoder():
    log = load_log(SAMPLE)
    assert log.source == "can"
    assert (
        log.frames["decoded"] == 5100
        and log.frames["unknown_id"] == 0
        and log.frames["bad_length"] == 0
    )
    assert len(log.topics[BODY.name]) == 1000
    m, _ = metrics.compute_metrics(log.topics, current_limit_A=7.5)
    # tests/files/rig-2hz-sample.md: figures of an independent decoder over the whole record
    assert m["sprung_acceleration_rms_m_s2"] == pytest.approx(1.9981, abs=1e-4)
    assert m["suspension_deflection_rms_mm"] == pytest.approx(10.7652, abs=1e-4)
    assert m["iq_peak_A"] == pytest.approx(2.355, abs=1e-3)
    iq = log.topics[DRIVE.name]["iq_A"]
    assert metrics.rms_about_mean(iq) == pytest.approx(1.6004, abs=1e-4)


def test_wk_rms_of_an_awkward_record_length_is_unchanged_by_fft_padding():
    fs = 200.0
    n = 2 * 49999  # 49999 is prime: the FFT is zero-padded to a fast length
    t = np.arange(n) / fs
    a = np.sin(2 * np.pi * 3.0 * t) + 0.5 * np.sin(2 * np.pi * 0.9 * t)
    expected = math.sqrt(
        (iso2631.wk_magnitude(3.0)[0] ** 2 + 0.25 * iso2631.wk_magnitude(0.9)[0] ** 2) / 2
    )
    assert iso2631.wk_weighted_rms(a, fs) == pytest.approx(expected, rel=1e-3)


def test_airgap_power_in_window_takes_the_window_inclusive_and_reads_T_em_omega():
    """Only the samples with t0 <= t <= t1 count, and the power is T_em*omega_HSS (no copper)."""
    t = np.arange(11) / 10.0  # 0.0, 0.1, ..., 1.0 s (each the double nearest k/10)
    torque = np.where(t < 0.45, 2.0, -1.0)  # N*m
    speed = np.full_like(t, 3.0)  # rad/s
    m = metrics.airgap_power_in_window(t, torque, speed, (0.3, 0.6))  # samples 0.3 .. 0.6
    assert m["power_motoring_mean_W"] == pytest.approx(6.0)  # 0.3, 0.4: 2 N*m * 3 rad/s
    assert m["power_generating_mean_W"] == pytest.approx(-3.0)  # 0.5, 0.6
    assert m["motoring_fraction"] == pytest.approx(0.5)
    assert m["power_total_mean_W"] == pytest.approx(1.5)
