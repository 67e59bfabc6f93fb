"""`pals demo`: the declared model, the shipped calibrated model and the paper side by side."""

from __future__ import annotations

import re

import pytest
from click.testing import CliRunner

from pals_cli.main import cli


@pytest.mark.slow
def test_demo_shows_declared_calibrated_and_paper_side_by_side(tmp_path):
    pytest.importorskip("pydrake")
    out = tmp_path / "demo.mcap"
    res = CliRunner().invoke(cli, ["demo", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "demo-calibrated.mcap").is_file()
    first = re.search(r"sprung-mass acceleration RMS\s+([0-9.]+) m/s\^2", res.output)
    row = re.search(
        r"sprung acceleration RMS \[m/s\^2\]\s+([0-9.]+)\s+([0-9.]+)\s+([0-9.]+)", res.output
    )
    dfl = re.search(
        r"deflection variation RMS \[mm\]\s+([0-9.]+)\s+([0-9.]+)\s+([0-9.]+)", res.output
    )
    assert first and row and dfl, res.output
    declared, calibrated, paper = (float(g) for g in row.groups())
    assert declared == pytest.approx(float(first.group(1)), abs=0.01)  # the file it wrote first
    assert paper == 2.70 and float(dfl.group(3)) == 8.60
    # the passive column is what the calibration fitted: the calibrated model lands near it,
    # the declared model (no rig friction) far above
    assert calibrated == pytest.approx(paper, rel=0.05) and declared > 1.4 * paper
    assert "calibrated model: Found (stage 1): suspension_friction" in res.output
