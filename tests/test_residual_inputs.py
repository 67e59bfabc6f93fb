"""`pals residual` on logs a rig that is not ours sends: other SYNC rates, epoch timestamps, a
drive enabled late, foreign frames, missing RPDOs, the SYNC counter byte, lost, duplicated and
missing stretches of frames, candump/ASC/BLF/MCAP written by other tools, short logs.

The logs come from ``tests/residual_input_logs.py`` (a linear-equivalent model, not the
replay), with a suspension friction of 150 N hidden; each must name it first at its value (or,
clean, name nothing), through the real CLI, with the JSON contract. Runs use two candidates
(the friction and the rail friction it is likeliest taken for) to stay fast; the clean log runs
all of them.
"""

from __future__ import annotations

import functools
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pals_cli.main import cli

sys.path.insert(0, str(Path(__file__).parent))
import residual_input_logs as L  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

FRICTION_N = 150.0
HIDDEN = {"suspension_friction_N": FRICTION_N}
CANDIDATES = "suspension_friction,rail_friction"  # the friction and its likeliest confusion
SIGNALS = {
    "sprung_acceleration_m_s2",
    "suspension_deflection_m",
    "hss_speed_rad_s",
    "lss_angle_rad",
}
DURATION_S = 10.0


@functools.lru_cache(maxsize=None)
def _truth(duration_s=DURATION_S, rate_hz=200.0, friction=True, enable_at_s=0.0, seed=3):
    return L.simulate(
        duration_s, rate_hz, HIDDEN if friction else None, enable_at_s=enable_at_s, seed=seed
    )


BUS_OPTIONS = ("with_commands", "sync_counter", "t0_s", "drive_pdos_from_s")


def _frames(**kw):
    """The frames of ``_truth(**kw)`` on the bus; ``L.bus``'s options among ``kw`` go to it."""
    bus_kw = {k: kw.pop(k) for k in BUS_OPTIONS if k in kw}
    return L.bus(_truth(**kw), **bus_kw)


def _residual(path, *args) -> tuple[int, str, str]:
    res = CliRunner().invoke(cli, ["residual", str(path), *args], catch_exceptions=False)
    return res.exit_code, res.stdout, res.stderr


def _doc_err(path, candidates: str | None = CANDIDATES) -> tuple[dict, str]:
    """The ``--json`` document of a run and its stderr (the warnings)."""
    only = ["--candidates", candidates] if candidates else []
    code, out, err = _residual(path, "--json", *only)
    assert code == 0, err
    assert "Traceback" not in err
    doc = json.loads(out)
    _check_contract(doc)
    return doc, err


def _doc(path, candidates: str | None = CANDIDATES) -> dict:
    return _doc_err(path, candidates)[0]


def _check_contract(doc: dict) -> None:
    """The documented JSON: keys, finite numbers, never worse."""
    assert {"error_before", "error_after", "findings", "signals"} <= set(doc)
    assert math.isfinite(doc["error_before"]) and math.isfinite(doc["error_after"])
    assert 0.0 <= doc["error_after"] <= doc["error_before"]
    assert set(doc["signals"]) == SIGNALS
    for s in doc["signals"].values():
        assert set(s) == {"error_before", "error_after"}
    for f in doc["findings"]:
        keys = {"effect", "parameters", "error_after", "score", "interval", "runner_up"}
        keys.add("ambiguous")
        assert keys <= set(f)
        assert f["error_after"] <= doc["error_before"]
        for name, value in f["parameters"].items():
            lo, hi = f["interval"][name]
            assert lo <= value <= hi
        ru = f["runner_up"]
        assert ru is None or {"effect", "parameters", "score"} <= set(ru)


def _names_the_friction(doc: dict, rel: float = 0.10) -> None:
    assert doc["findings"], f"nothing found: {doc}"
    first = doc["findings"][0]
    assert first["effect"] == "suspension_friction", doc["findings"]
    assert first["parameters"]["suspension_friction_N"] == pytest.approx(FRICTION_N, rel=rel)
    assert doc["error_after"] <= 0.4 * doc["error_before"]


def _log(tmp_path: Path, frames, name="rig.log") -> Path:
    return L.write(frames, tmp_path / name)


# --------------------------------------------------------------------------------------------
# Sample rates and time bases
@pytest.mark.parametrize("rate_hz", [100.0, 500.0, 1000.0])
def test_sync_rates_other_than_200_hz(rate_hz, tmp_path):
    """The SYNC (and every PDO) at 100 Hz, 500 Hz, 1 kHz: the controller and the log at that
    rate; the replay's grid is the log's."""
    _names_the_friction(_doc(_log(tmp_path, _frames(rate_hz=rate_hz))))


def test_epoch_and_relative_timestamps_give_the_same_answer(tmp_path):
    """The same frames at epoch seconds (1.77e9 s: float64 steps of 2.4e-7 s, candump keeps
    microseconds) and from 0 s: the same answer (within 0.1 %)."""
    epoch = _doc(_log(tmp_path, _frames(), "epoch.log"))
    _names_the_friction(epoch)
    zero = _doc(_log(tmp_path, _frames(t0_s=0.0), "zero.log"))
    assert zero["error_before"] == pytest.approx(epoch["error_before"], rel=1e-3)
    assert zero["findings"][0]["parameters"]["suspension_friction_N"] == pytest.approx(
        epoch["findings"][0]["parameters"]["suspension_friction_N"], rel=1e-3
    )


def test_logger_started_while_the_rig_runs(tmp_path):
    """The first frame 3.3 s into the run: no rest state, the replay starts mid-motion."""
    frames = _frames()
    _names_the_friction(_doc(_log(tmp_path, frames.take(frames.time_s >= frames.time_s[0] + 3.3))))


def test_software_timestamps_with_jitter(tmp_path):
    """Each frame's time off by up to +-0.2 ms (a USB adapter timestamped by the host), so that
    frames are out of time order in the file."""
    _names_the_friction(_doc(_log(tmp_path, L.jitter(_frames(), 2e-4, seed=1))))


def test_drive_enabled_late(tmp_path):
    """The first 2 s without drive PDOs (pre-operational; the rig I/O sends), then NMT start,
    the drive switched on but not enabled (no current) until 3 s, then torque control."""
    frames = _frames(enable_at_s=3.0, drive_pdos_from_s=2.0)
    _names_the_friction(_doc(_log(tmp_path, frames)))


# --------------------------------------------------------------------------------------------
# What else is on the bus, and what is missing
def test_foreign_error_and_remote_frames_interleaved(tmp_path):
    frames = L.with_foreign(_frames())
    _names_the_friction(_doc(_log(tmp_path, frames)))


def test_two_interfaces_in_one_log(tmp_path):
    """A gateway logging two buses, a second rig (the same node-IDs) on can1: one error line
    naming the channels; ``--channel can0`` gives can0's rig, a channel not in the log is one
    error line."""
    other = L.bus(L.simulate(DURATION_S, 200.0, seed=11), t0_s=L.EPOCH_S + 1.7e-3)
    log = L.write_candump_channels({"can0": _frames(), "can1": other}, tmp_path / "two.log")
    code, out, err = _residual(log, "--json", "--candidates", CANDIDATES)
    assert code == 2 and out == "" and err.startswith("error:"), err
    assert "can0" in err and "can1" in err and "--channel" in err
    assert len(err.strip().splitlines()) == 1
    code, out, err = _residual(log, "--json", "--candidates", CANDIDATES, "--channel", "can0")
    assert code == 0, err
    _names_the_friction(json.loads(out))
    code, out, err = _residual(log, "--json", "--channel", "can7")
    assert code == 2 and "can7" in err and len(err.strip().splitlines()) == 1, err


def test_only_the_drive_and_io_tpdos_logged(tmp_path):
    """A logger filtered to the TPDOs: no SYNC, none of the controller's RPDOs (the torque
    commands), no heartbeats."""
    frames = L.only_ids(_frames(), (0x181, 0x281, 0x182))
    _names_the_friction(_doc(_log(tmp_path, frames)))


@pytest.mark.parametrize(
    "ids, message",
    [
        ((0x181, 0x281), "no road displacement"),  # the rig I/O not logged
        ((0x181, 0x182), "neither a measured current"),  # no TPDO2 (i_q), no RPDOs
    ],
)
def test_without_road_or_current_is_one_error_line(ids, message, tmp_path):
    code, out, err = _residual(_log(tmp_path, L.only_ids(_frames(), ids)), "--json")
    assert code == 2 and out == "", err
    assert err.startswith("error:") and message in err and len(err.strip().splitlines()) == 1


def test_sync_with_counter_byte(tmp_path):
    """CiA 301's optional SYNC counter (1..240) in a 1-byte SYNC."""
    _names_the_friction(_doc(_log(tmp_path, _frames(sync_counter=True))))


# --------------------------------------------------------------------------------------------
# Losses
def test_one_percent_of_tpdos_lost(tmp_path):
    tpdos = (0x181, 0x281, 0x182)
    frames = L.drop(_frames(), 0.01, ids=tpdos, seed=5)
    sent, kept = (len(L.only_ids(f, tpdos)) for f in (_frames(), frames))
    assert 0.005 < 1 - kept / sent < 0.02
    doc, err = _doc_err(_log(tmp_path, frames))
    _names_the_friction(doc)
    assert "longest stretch" not in err  # single losses are not gaps


def test_half_second_gap_in_the_middle(tmp_path):
    """The logger lost every frame for 0.5 s (a USB hiccup): interpolated across, the made-up
    road and current would swamp the residual; the longest stretch without the gap is replayed
    instead, with a warning naming it."""
    frames = L.gap(_frames(), 2.5, 0.5)
    doc, err = _doc_err(_log(tmp_path, frames))
    _names_the_friction(doc)
    (line,) = [w for w in err.splitlines() if "longest stretch" in w]
    assert "no samples for 0.5" in line and "at 2.49" in line and "3.000-10.000 s" in line, line
    assert "more gaps" not in line


def _every_frame_twice(frames, offset_s: float):
    twice = L.duplicate(frames, 1.0)
    twice.time_s[1::2] += offset_s - 2e-5
    return twice


@pytest.mark.parametrize("offset_s", [0.0, 2e-5])
def test_every_frame_logged_twice(offset_s, tmp_path):
    """Every frame twice (a logger on two sockets, a bridge's echo), at the same time or 20 us
    later: the repeats are dropped, the answer is the log's."""
    doc, err = _doc_err(_log(tmp_path, _every_frame_twice(_frames(duration_s=6.0), offset_s)))
    _names_the_friction(doc)
    assert "repeat" in err


def test_every_frame_twice_further_apart_is_an_answer_or_one_error_line(tmp_path):
    """Every frame twice, 0.3 ms apart (beyond what the loader takes for a repeat): the
    friction named, or one error line that says why, at once (not a replay on a grid of the
    0.3 ms step, 17x the log's samples)."""
    log = _log(tmp_path, _every_frame_twice(_frames(), 3e-4))
    code, out, err = _residual(log, "--json", "--candidates", CANDIDATES)
    if code == 0:
        _names_the_friction(json.loads(out))
    else:
        assert code == 2 and err.startswith("error:") and "logged twice" in err, err
        assert len(err.strip().splitlines()) == 1


def test_clock_step_back(tmp_path):
    """The logger's clock stepped back 0.3 s at 5 s (an NTP correction): the loader splits the
    log there, the longest stretch is replayed."""
    frames = _frames()
    frames.time_s = frames.time_s.copy()
    frames.time_s[frames.time_s - frames.time_s[0] > 5.0] -= 0.3
    doc, err = _doc_err(_log(tmp_path, frames))
    _names_the_friction(doc)
    assert "longest stretch" in err


# --------------------------------------------------------------------------------------------
# Formats written by other tools
@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_asc_and_blf_written_by_python_can(suffix, tmp_path):
    frames = L.with_foreign(_frames(duration_s=6.0))
    _names_the_friction(_doc(_log(tmp_path, frames, "rig" + suffix)))


def test_mcap_from_pals_convert(tmp_path):
    log = _log(tmp_path, _frames(duration_s=6.0))
    mcap = tmp_path / "rig.mcap"
    res = CliRunner().invoke(cli, ["convert", str(log), str(mcap)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    _names_the_friction(_doc(mcap))


# --------------------------------------------------------------------------------------------
# Short logs, and a clean one
def test_five_second_log(tmp_path):
    doc = _doc(_log(tmp_path, _frames(duration_s=5.0)))
    _names_the_friction(doc)
    assert "low_confidence" not in doc


def test_one_second_log_is_marked_low_confidence(tmp_path):
    """1 s: fewer cross-validation blocks than the method needs. The result is still given,
    with ``low_confidence`` in the JSON and a warning line."""
    log = _log(tmp_path, _frames(duration_s=1.0))
    doc = _doc(log)
    low = doc["low_confidence"]
    assert low["judged_s"] < low["needed_s"]
    code, out, err = _residual(log, "--candidates", CANDIDATES)
    assert code == 0 and "low confidence" in err


def test_too_short_to_replay_is_one_error_line(tmp_path):
    """0.2 s (40 samples): not enough to replay, one error line and exit 2."""
    frames = _frames(duration_s=0.2)
    code, out, err = _residual(_log(tmp_path, frames), "--json")
    assert code == 2 and out == ""
    assert err.startswith("error:") and len(err.strip().splitlines()) == 1


def test_clean_log_has_no_finding(tmp_path):
    """No hidden effect (the few-% mismatch only), every candidate: nothing named."""
    doc = _doc(_log(tmp_path, L.bus(_truth(friction=False))), candidates=None)
    assert doc["findings"] == [], doc["findings"]
    assert doc["error_after"] < 0.5 * doc["error_before"]


# --------------------------------------------------------------------------------------------
# The sweep road under the velocity feedback alone (bench/residual_rehearsal.py's logs, shorter)
def _sweep_log(tmp_path: Path, plant=None, duration_s=10.0) -> Path:
    """A 0 -> 2.5 Hz chirp over ``duration_s``, no open-loop excitation, the declared values."""
    sig = L.simulate(duration_s, plant=plant, sweep=True, excitation=False, mismatch={}, seed=5)
    return _log(tmp_path, L.bus(sig), "sweep.log")


def test_clean_sweep_has_no_finding(tmp_path):
    """Declared values, nothing hidden, every candidate: nothing named, the error not larger."""
    doc = _doc(_sweep_log(tmp_path), candidates=None)
    assert doc["findings"] == [], doc["findings"]


def test_rotor_friction_on_a_sweep_is_named_within_25_percent(tmp_path):
    """T_rf 0.03 N*m for the declared 0.02: named first within 25 % of 0.03 (the candidates:
    it and the gearbox loss, the other actuator torque loss)."""
    doc = _doc(
        _sweep_log(tmp_path, {"hss_friction_Nm": 0.03}),
        candidates="hss_friction,gearbox_efficiency",
    )
    first = doc["findings"][0]
    assert first["effect"] == "hss_friction", doc["findings"]
    assert first["parameters"]["hss_friction_Nm"] == pytest.approx(0.03, rel=0.25)
    assert len(doc["findings"]) == 1
    assert doc["error_after"] <= 0.5 * doc["error_before"]


def test_passive_mean_deflection_differs_by_the_four_bar_spring(tmp_path):
    """The generator's suspension is linear; the replay's strut acts through the four-bar, its
    force along the deflection F(x) = k1 x + k2 x^2 + ..., so oscillating about the static
    equilibrium its mean deflection moves by -(k2 / k1) <x^2>. On a passive log (drive never
    enabled) replayed at the generator's true values, measured - predicted mean deflection is
    that, and the LSS angle's mean differs by r times it less the rocker's own k2 term."""
    from analysis.parameters import Parameters
    from can_bridge.logfiles import load_log
    from drake_systems import identify

    d0 = Parameters()
    true = d0.with_overrides({k: getattr(d0, k) * f for k, f in L.MISMATCH.items()})
    log = _log(tmp_path, L.bus(L.simulate(DURATION_S, enable_at_s=1e9, seed=1)))
    data = identify.prepare(load_log(log), d0)
    ev = identify.Evaluator(data, true)
    pred = ev.predict(identify.Model(true))
    sl = ev.eval_slice
    meas = {c: data.measured[c][sl] for c in ("suspension_deflection_m", "lss_angle_rad")}
    diff = {c: float(np.mean(meas[c] - pred[c][sl])) for c in meas}
    # the four-bar's mean shifts for this motion (static strut force and rocker angle fitted as
    # polynomials of the deflection), as the residual's offset band takes them
    band = identify.geometric_offset_band(true, meas["suspension_deflection_m"])
    for c in ("suspension_deflection_m", "lss_angle_rad"):
        assert diff[c] == pytest.approx(band[c], rel=0.1), c
    assert band["suspension_deflection_m"] > 2e-4  # 24 mm RMS of deflection: a visible shift
