"""`pals report`, `pals convert` and `pals bridge log` run on a gateway without Drake.

Each command runs in a fresh interpreter whose import system refuses ``pydrake`` (a meta-path
finder raising ImportError, as on a board where the wheel does not exist). The wrapper also
records every attempt, so an import that some code catches and survives still fails the test.
Parts whose command module does not exist yet are skipped.
"""

from __future__ import annotations

import importlib.util
import json

import no_pydrake
import numpy as np
import pytest

from analysis.schema import BODY, DRIVE
from can_bridge.logfiles import McapLogWriter

CLI = """
    import sys
    from pals_cli.main import cli
    try:
        cli.main(args=sys.argv[1:], prog_name="pals")
    except SystemExit as exc:
        code = exc.code
        sys.exit(code)
"""


def _pals(*args, timeout=120):
    return no_pydrake.run(CLI, *args, timeout=timeout)


def _has(module):
    return importlib.util.find_spec(module) is not None


def test_the_block_works():
    proc = no_pydrake.run("import pydrake.systems.framework\n", check_attempts=False)
    assert proc.returncode != 0 and "pydrake is blocked" in proc.stderr
    assert no_pydrake.attempts(proc.stderr) == ["pydrake"]
    # caught and survived: still recorded
    proc = no_pydrake.run(
        "try:\n    import pydrake\nexcept ImportError:\n    pass\n", check_attempts=False
    )
    assert proc.returncode == 0 and no_pydrake.attempts(proc.stderr) == ["pydrake"]


def _small_log(path):
    t = np.arange(0, 1.0, 1e-3)
    with McapLogWriter(path) as w:
        w.add_topic(BODY, ["sprung_acceleration_m_s2"])
        w.write_block(BODY.name, t, np.sin(2 * np.pi * 2 * t))
        w.add_topic(DRIVE, ["hss_speed_rad_s", "iq_A"])
        w.write_block(
            DRIVE.name, t, np.column_stack([np.sin(2 * np.pi * 2 * t), np.cos(2 * np.pi * 2 * t)])
        )
    return path


def _candump(path):
    lines = []
    for k in range(20):
        t = 1797000000.0 + 5e-3 * k
        lines += [
            f"({t:.6f}) vcan0 080#",
            f"({t + 1e-4:.6f}) vcan0 181#2700000000000200",
            f"({t + 2e-4:.6f}) vcan0 281#10270000F4010A00",
            f"({t + 3e-4:.6f}) vcan0 182#E803640000000{k % 10}",
        ]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_report_runs_without_pydrake(tmp_path):
    proc = _pals(
        "report",
        _small_log(tmp_path / "a.mcap"),
        _candump(tmp_path / "b.log"),
        "--json",
        "--set",
        "stator_resistance_ohm=0.7",
        "--figures",
        tmp_path / "figs",
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert [e["source"] for e in doc["logs"]] == ["mcap", "can"]
    assert (tmp_path / "figs" / "time_series.png").exists()


@pytest.mark.skipif(not _has("pals_cli.convert"), reason="pals convert not written yet")
def test_convert_runs_without_pydrake(tmp_path):
    assert _pals("convert", "--help").returncode == 0
    out = tmp_path / "b.mcap"
    proc = _pals("convert", _candump(tmp_path / "b.log"), out)
    assert proc.returncode == 0, proc.stderr
    assert out.exists()


@pytest.mark.skipif(not _has("pals_cli.bridge"), reason="pals bridge not written yet")
def test_bridge_log_help_runs_without_pydrake():
    proc = _pals("bridge", "log", "--help")
    assert proc.returncode == 0, proc.stderr
    assert "Usage" in proc.stdout
