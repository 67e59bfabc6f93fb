"""``pals residual`` on a log whose drive ran its own position/speed loop (CiA 402 modes 8 etc.).

The replay's input is the logged current; in such a mode the drive's speed loop shapes it within
each sample period, so the log is flagged: ``residual.current_input`` (the share of the judged
window in such a mode with the power stage on), a ``current_input`` key in ``--json`` and a
warning line. Its findings are kept as they are.
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from analysis.log_tables import LoadedLog
from analysis.parameters import Parameters
from analysis.schema import MODE_POSITION, MODE_TORQUE, TIME
from can_bridge.run import RunConfig, run_bridge
from drake_systems import identify as I
from pals_cli import residual as R
from pals_cli.main import cli

DT_S = 0.005
N = 2001  # 0-10 s at 200 Hz: the warm-up is min(1 s, 15 %) = 200 samples, 1801 judged
#: switch instants half a sample step off the grid [s], so no sample ties with one
TO_POSITION_S, SHUTDOWN_S = 6.9975, 9.4975


def _log(mode_name: str | None, modes, status=None, iq_start_s: float = 0.0) -> LoadedLog:
    """A log on the 200 Hz grid: zero road and outputs, a current from ``iq_start_s`` [s],
    ``mode_name`` holding ``modes`` [(from_s, mode)] and the statusword ``status``
    [(from_s, word)], one sample per grid step."""
    t = np.arange(N) * DT_S
    zero = np.zeros(N)

    def steps(pairs):
        v = np.full(N, np.nan)
        for t0, x in pairs:
            v[t >= t0] = x
        return v

    drive = {TIME: t, "hss_speed_rad_s": zero, "iq_A": np.where(t >= iq_start_s, 0.1, np.nan)}
    state = {TIME: t}
    if mode_name == "mode_of_operation":
        drive[mode_name] = steps(modes)
    elif mode_name is not None:
        state[mode_name] = steps(modes)
    if status is not None:
        state["statusword"] = steps(status)
    topics = {
        "/rig/road": pd.DataFrame({TIME: t, "road_position_m": zero}),
        "/rig/body": pd.DataFrame({TIME: t, "sprung_acceleration_m_s2": zero}),
        "/actuator/drive": pd.DataFrame(drive),
        "/can/drive_state": pd.DataFrame(state),
    }
    return LoadedLog(path="synthetic.log", source="can", topics=topics, frames=None)


def _flag(loaded: LoadedLog):
    data = I.prepare(loaded, Parameters())
    return R.current_input(SimpleNamespace(data=data))


def test_the_share_of_the_judged_window_in_position_mode_is_counted_by_hand():
    """Mode display 10, then 8 from the sample at 7 s (1400): judged samples 200..2000, each
    by the mode of the sample before it, so 1401..2000 are in mode 8 (600 of 1801); with the
    drive quick-stopped (statusword 0x07) from the sample at 9.5 s (1900) 1401..1900 count
    (500 of 1801)."""
    loaded = _log("mode_of_operation_display", [(0.0, MODE_TORQUE), (TO_POSITION_S, 8)])
    got = _flag(loaded)
    assert got["fraction"] == pytest.approx(600 / 1801, abs=1e-12)
    assert (got["drive_mode"], got["drive_mode_name"]) == (8, "cyclic_synchronous_position")
    assert got["mode_signal"] == "mode_of_operation_display"
    assert "cyclic synchronous position (mode 8) for 33 %" in got["reason"]
    status = [(0.0, 0x27), (SHUTDOWN_S, 0x07)]
    loaded = _log("mode_of_operation_display", [(0.0, 10), (TO_POSITION_S, 8)], status)
    assert _flag(loaded)["fraction"] == pytest.approx(500 / 1801, abs=1e-12)


def test_the_grid_starts_where_road_and_current_overlap():
    """The current logged from 2.5 s: the replay's grid (and its 1 s warm-up, 15 % of 1501
    samples = 225 > 200) starts there, judged 700..2000 (1301); mode 8: 1401..2000, 600."""
    loaded = _log("mode_of_operation_display", [(0.0, 10), (TO_POSITION_S, 8)], iq_start_s=2.5)
    assert _flag(loaded)["fraction"] == pytest.approx(600 / 1301, abs=1e-12)


def test_only_a_material_share_in_a_drive_loop_mode_is_flagged():
    """Torque mode throughout, no mode logged, or mode 8 for 100 of 1801 judged samples (5.6 %,
    under LOOP_MODE_FRACTION): no flag. The commanded mode (an MCAP's /actuator/drive) stands in
    where no display is logged, and a velocity mode (9) counts as well."""
    assert _flag(_log("mode_of_operation_display", [(0.0, MODE_TORQUE)])) is None
    assert _flag(_log(None, [])) is None
    assert _flag(_log("mode_of_operation_display", [(0.0, 10), (SHUTDOWN_S, 8)])) is None
    got = _flag(_log("mode_of_operation", [(0.0, MODE_POSITION)]))
    assert (got["mode_signal"], got["fraction"]) == ("mode_of_operation", 1.0)
    got = _flag(_log("mode_of_operation_display", [(0.0, 9)]))
    assert got["drive_mode_name"] == "cyclic_synchronous_velocity"


def _bridge_log(tmp_path, scheme: str):
    """A 0.6 s ``pals bridge`` run (virtual bus, lockstep, inertia plant, test law)."""
    out = tmp_path / scheme
    cfg = RunConfig(
        scheme=scheme,
        plant="inertia",
        law="test",
        duration_s=0.6,
        out_dir=str(out),
        formats=(".log",),
    )
    summary = run_bridge(cfg)
    assert summary["exit_code"] == 0, summary["problems"]
    return out / "bus.log"


def _residual(*args):
    res = CliRunner().invoke(
        cli, ["residual", *map(str, args), "--candidates", "hss_friction"], catch_exceptions=False
    )
    assert res.exit_code == 0, res.output
    return res


def test_a_position_mode_bridge_log_is_flagged_and_a_torque_mode_one_is_not(tmp_path):
    """The position scheme's drive displays mode 8 on every TPDO2: ``--json`` gains
    ``current_input`` beside the existing keys, and both modes print one warning line; the
    torque scheme's log gets neither."""
    pos = _bridge_log(tmp_path, "position")
    res = _residual(pos, "--json")
    doc = json.loads(res.stdout)
    assert {"error_before", "error_after", "findings", "signals"} <= set(doc)
    got = doc["current_input"]
    assert (got["drive_mode"], got["mode_signal"]) == (8, "mode_of_operation_display")
    assert got["fraction"] > 0.9  # all but the samples after the shutdown
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("warning: current input: ")]
    assert lines == [f"warning: current input: {got['reason']}"]
    assert f"warning: current input: {got['reason']}" in _residual(pos).stderr.splitlines()
    res = _residual(_bridge_log(tmp_path, "torque"), "--json")
    assert "current_input" not in json.loads(res.stdout)
    assert "current input" not in res.stderr
