"""`pals model`: golden JSON, physical checks of the natural frequencies, bad input -> exit 2.

Regenerate the golden file after a deliberate model change with
``pals model --json > tests/files/model.json`` (and say why in the commit).
"""

import json
import math
from pathlib import Path

import no_pydrake
import pytest
from click.testing import CliRunner

from pals_cli.main import cli

GOLDEN = Path(__file__).parent / "files" / "model.json"


def _run(*args):
    return CliRunner().invoke(cli, ["model", *args])


@pytest.fixture(scope="module")
def doc():
    result = _run("--json")
    assert result.exit_code == 0, result.output
    return json.loads(result.output)


def _close(a, b, where):
    if isinstance(b, dict):
        assert isinstance(a, dict), where
        assert set(a) == set(b), f"{where}: keys differ: {sorted(set(a) ^ set(b))}"
        for k in b:
            _close(a[k], b[k], f"{where}.{k}")
    elif isinstance(b, list):
        assert isinstance(a, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{where}[{i}]")
    elif isinstance(b, float) or isinstance(a, float):
        assert a == pytest.approx(b, rel=1e-6, abs=1e-12), where
    else:
        assert a == b, where


def test_json_matches_golden(doc):
    golden = json.loads(GOLDEN.read_text())
    _close(doc["equivalent"], golden["equivalent"], "equivalent")
    _close(
        doc["natural_frequencies_hz"], golden["natural_frequencies_hz"], "natural_frequencies_hz"
    )
    # Every golden parameter keeps its value, unit and source; parameters other helpers add
    # later do not break this golden (they are checked by their own tests).
    for name, row in golden["parameters"].items():
        assert name in doc["parameters"], f"parameter {name} disappeared"
        _close(doc["parameters"][name], row, f"parameters.{name}")


def test_contract_keys(doc):
    assert {"parameters", "equivalent", "natural_frequencies_hz"} <= set(doc)
    for row in doc["parameters"].values():
        assert {"value", "unit", "source", "range", "range_reason"} <= set(row)
        assert row["source"] in ("paper", "chosen")
    for key in (
        "k_sd_eq_N_per_m",
        "c_sd_eq_Ns_per_m",
        "k_lss_eq_N_per_m",
        "beta1_over_beta2_rad_per_m",
        "beta1_rad_per_rad",
        "beta2_m_per_rad",
        "beta3_m_per_rad",
    ):
        assert key in doc["equivalent"]
    assert doc["parameters"]["sprung_mass_kg"] == {
        **doc["parameters"]["sprung_mass_kg"],
        "value": 320.0,
        "unit": "kg",
        "source": "paper",
    }


def test_quarter_car_frequencies_obey_the_two_mass_invariants(doc):
    """For M^-1 K of the 2-DOF car: w1^2 w2^2 = k k_t/(m_s m_u), w1^2 + w2^2 = trace."""
    p, eq, nf = doc["parameters"], doc["equivalent"], doc["natural_frequencies_hz"]
    ms, mu = p["sprung_mass_kg"]["value"], p["unsprung_mass_kg"]["value"]
    k, kt = eq["k_sd_eq_N_per_m"], p["tyre_stiffness_N_per_m"]["value"]
    w1, w2 = (2 * math.pi * nf["sprung_hz"]) ** 2, (2 * math.pi * nf["unsprung_hz"]) ** 2
    assert w1 * w2 == pytest.approx(k * kt / (ms * mu), rel=1e-9)
    assert w1 + w2 == pytest.approx(k / ms + (k + kt) / mu, rel=1e-9)
    assert nf["sprung_hz"] == pytest.approx(
        2.0, abs=0.1
    )  # the paper's "resonant frequency at 2 Hz"
    jm = p["motor_side_inertia_kgm2"]["value"]
    assert nf["shaft_motor_hz"] == pytest.approx(
        math.sqrt(p["lss_stiffness_Nm_per_rad"]["value"] / jm) / (2 * math.pi)
    )


def test_set_changes_the_model():
    result = _run("--json", "--set", "sprung_mass_kg=400", "--set", "lss_stiffness_Nm_per_rad=6600")
    assert result.exit_code == 0, result.output
    d = json.loads(result.output)
    assert d["parameters"]["sprung_mass_kg"]["value"] == 400.0
    assert d["equivalent"]["k_lss_eq_N_per_m"] == pytest.approx(2 * 211200, rel=0.02)
    assert d["natural_frequencies_hz"]["sprung_hz"] < 1.9


def test_text_output_names_the_equivalents():
    result = _run()
    assert result.exit_code == 0
    assert (
        "k_SD^eq" in result.output
        and "beta1 / beta2" in result.output
        and "sprung_mass_kg" in result.output
    )


@pytest.mark.parametrize(
    "item", ["nope=1", "sprung_mass_kg=abc", "sprung_mass_kg", "sprung_mass_kg=inf"]
)
def test_bad_set_is_one_line_exit_2(item):
    result = _run("--set", item)
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in result.output


def test_model_runs_without_pydrake():
    """`pals model` is numpy-only: it works on a gateway where pydrake cannot be imported."""
    code = """
        from pals_cli.main import cli
        cli(["model", "--json"])
    """
    proc = no_pydrake.run(code, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["equivalent"]["k_lss_eq_N_per_m"] > 0


def _refuse_constant(name):
    raise ValueError(f"not JSON: {name}")


@pytest.mark.parametrize(
    "args", [("--json",), ("--json", "--controller", "--set", "backlash_half_gap_rad=0")]
)
def test_json_is_standard_json_even_without_a_backlash_gap(args):
    """Infinity/NaN are not JSON: with no gap the describing function's A/alpha is infinite and
    is written as null, so strict readers (jq, JavaScript's JSON.parse) take the document."""
    result = _run(*args)
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output, parse_constant=_refuse_constant)
    if "--controller" in args:
        assert None in _leaves(doc)


def _leaves(x):
    if isinstance(x, dict):
        return [v for y in x.values() for v in _leaves(y)]
    if isinstance(x, list):
        return [v for y in x for v in _leaves(y)]
    return [x]
