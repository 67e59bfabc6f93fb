"""`pals residual` end to end: logs with an undeclared effect (plus noise, the schema's
quantization and a few-% strut mismatch), in CAN and MCAP form; the effect must come out first
and the error drop by >= 60 %; a clean log must come back with no effect."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from drake_systems.effects import CANDIDATE_NAMES
from pals_cli.main import cli

sys.path.insert(0, str(Path(__file__).parent))
import residual_logs as RL  # noqa: E402
from repo_files import SAMPLE_LOG as SAMPLE  # noqa: E402

pytestmark = pytest.mark.slow

#: The effect and the candidates it is most easily confused with (keeps each run short); the
#: full candidate list runs on the clean logs and on one effect log below.
CONFUSABLE = {
    "rail_friction": ["suspension_friction", "damper_asymmetry", "sprung_mass"],
    "suspension_friction": ["rail_friction", "damper_asymmetry"],
    "damper_asymmetry": ["suspension_friction", "spring_nonlinearity", "sensor_offset"],
    "spring_nonlinearity": ["tyre_stiffness", "damper_asymmetry"],
    "backlash_gap": ["shaft_stiffness", "gearbox_efficiency"],
    "gearbox_efficiency": ["torque_constant", "backlash_gap"],
    "shaft_stiffness": ["backlash_gap", "torque_constant"],
    "sprung_mass": ["unsprung_mass", "sensor_gain"],
    "unsprung_mass": ["tyre_stiffness", "sprung_mass"],
    "tyre_stiffness": ["unsprung_mass", "spring_nonlinearity"],
    "torque_constant": ["gearbox_efficiency", "sensor_gain"],
    "hss_friction": ["gearbox_efficiency", "suspension_friction"],
    "hss_damping": ["hss_friction", "gearbox_efficiency"],
    "sensor_delay": ["sensor_gain", "shaft_stiffness"],
    "sensor_gain": ["sprung_mass", "sensor_offset"],
    "sensor_offset": ["sensor_gain", "damper_asymmetry"],
}
assert set(CONFUSABLE) == set(CANDIDATE_NAMES) == set(RL.EFFECT_CASES)


def _run(*args):
    res = CliRunner().invoke(cli, ["residual", *map(str, args)], catch_exceptions=False)
    return res


def _json(*args) -> dict:
    res = _run(*args, "--json")
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def _check_found(doc: dict, effect: str):
    assert set(doc) == {"error_before", "error_after", "findings", "signals"}
    assert doc["findings"], f"{effect}: nothing found"
    assert doc["findings"][0]["effect"] == effect, doc["findings"]
    assert doc["error_after"] <= 0.4 * doc["error_before"], (
        doc["error_before"],
        doc["error_after"],
    )
    # the contract keys, plus how sure: interval, runner_up, ambiguous (and a sensor's channel)
    keys = {"effect", "parameters", "error_after", "score", "interval", "runner_up", "ambiguous"}
    assert set(doc["findings"][0]) - {"channel"} == keys


@pytest.mark.parametrize("effect", sorted(CONFUSABLE))
def test_each_effect_is_named_first_and_cuts_the_error(effect, tmp_path):
    """Each candidate effect in one log format (alternating CAN / MCAP)."""
    fmt = "can" if sorted(CONFUSABLE).index(effect) % 2 == 0 else "mcap"
    log = RL.effect_log(effect, tmp_path, fmt)
    doc = _json(log, "--candidates", ",".join([effect] + CONFUSABLE[effect]))
    _check_found(doc, effect)
    plant, sensors = RL.EFFECT_CASES[effect]
    truth = {**plant, **sensors}
    for name, value in doc["findings"][0]["parameters"].items():  # and the value is the true one
        assert value == pytest.approx(truth[name], rel=0.1), name


@pytest.mark.parametrize("fmt", ["can", "mcap"])
def test_clean_log_has_no_effect(fmt, tmp_path):
    """No undeclared effect (but noise, quantization, strut mismatch): every candidate, none
    found."""
    doc = _json(RL.effect_log("clean", tmp_path, fmt))
    assert doc["findings"] == []
    assert doc["error_after"] <= doc["error_before"]
    assert set(doc["signals"]) == {
        "sprung_acceleration_m_s2",
        "suspension_deflection_m",
        "hss_speed_rad_s",
        "lss_angle_rad",
    }


def test_all_candidates_on_an_mcap_log_with_save_model_and_figures(tmp_path):
    """Every candidate on a log with suspension friction; the saved model is a `pals simulate
    --model` file with the friction in it, and `pals residual --model` of it finds nothing more."""
    log = RL.effect_log("suspension_friction", tmp_path, "mcap")
    model = tmp_path / "model.json"
    figs = tmp_path / "figs"
    doc = _json(log, "--save-model", model, "--figures", figs)
    _check_found(doc, "suspension_friction")
    from analysis.parameters import load_parameter_file

    saved = load_parameter_file(model)
    assert saved["suspension_friction_N"] == pytest.approx(120.0, rel=0.1)
    assert len(list(figs.glob("residual_*.png"))) == 5  # 4 signals + the candidate scores
    again = _json(
        log, "--model", model, "--candidates", "suspension_friction,rail_friction,damper_asymmetry"
    )
    assert again["findings"] == []
    assert again["error_before"] == pytest.approx(doc["error_after"], rel=0.2)


def test_saved_model_runs_in_pals_simulate(tmp_path):
    log = RL.effect_log("damper_asymmetry", tmp_path, "can")
    model = tmp_path / "model.json"
    _json(log, "--candidates", "damper_asymmetry", "--save-model", model)
    out = tmp_path / "sim.mcap"
    res = CliRunner().invoke(
        cli,
        ["simulate", "--model", str(model), "--duration", "0.2", "--out", str(out)],
        catch_exceptions=False,
    )
    assert res.exit_code == 0, res.output
    assert out.stat().st_size > 0


def test_shared_sample_log_runs_through():
    """The 5 s rig sample (velocity-feedback torque control, no metadata) is replayed."""
    res = _run(SAMPLE)
    assert res.exit_code == 0, res.output
    assert "total (mean)" in res.stdout


def test_list_needs_no_log():
    """`pals residual --list` names every candidate without a LOG; without both, one error line."""
    res = CliRunner().invoke(cli, ["residual", "--list"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    for name in CANDIDATE_NAMES:
        assert name in res.output
    res = CliRunner().invoke(cli, ["residual"], catch_exceptions=False)
    assert res.exit_code == 2 and res.output.startswith("error:") and "--list" in res.output


def test_bad_input_is_one_line_exit_2(tmp_path):
    res = _run(tmp_path / "missing.log")
    assert res.exit_code == 2 and res.output.startswith("error:") and "Traceback" not in res.output
    log = RL.effect_log("clean", tmp_path, "can", duration_s=1.0)
    res = _run(log, "--candidates", "warp_drive")
    assert res.exit_code == 2 and "unknown candidate effect 'warp_drive'" in res.output
    res = _run(log, "--candidates", "sensor_delay:not_a_signal")
    assert res.exit_code == 2 and "not a measured channel" in res.output


def test_model_takes_the_shipped_calibrated_model_by_name(tmp_path):
    """`--model calibrated` starts from the shipped Table III calibration (not the declared
    model, so the error before differs); a missing model file is one error line, exit 2."""
    log = RL.effect_log("clean", tmp_path, "can", duration_s=1.0)
    only = ("--candidates", "suspension_friction")
    declared = _json(log, *only)
    calibrated = _json(log, "--model", "calibrated", *only)
    assert calibrated["error_before"] != pytest.approx(declared["error_before"], rel=1e-3)
    res = _run(log, "--model", tmp_path / "no-such-model.json")
    assert res.exit_code == 2, res.output
    assert res.output.startswith("error: --model ") and "no such file" in res.output
    assert len(res.output.strip().splitlines()) == 1


def test_log_with_commands_but_no_current_goes_through_the_drive_path(tmp_path):
    """No i_q in the log, only torque commands: the replay makes the current with the drive's
    torque path and still finds a wrong torque constant."""
    log = RL.command_log(tmp_path, {"torque_constant_Nm_per_A": 0.70})
    res = _run(log, "--candidates", "torque_constant,gearbox_efficiency")
    assert res.exit_code == 0, res.output
    assert "current: torque commands" in res.output
    doc = _json(log, "--candidates", "torque_constant,gearbox_efficiency")
    _check_found(doc, "torque_constant")


def test_log_of_the_drake_diagram_under_hinf_torque_control(tmp_path):
    """Truth from `pals simulate` (the Diagram: full PMSM drive, H-inf torque scheme at 200 Hz,
    Drake's integrator, 1 kHz log) with suspension friction: the replay of its road and current
    names the friction and its value."""
    log = tmp_path / "drake.mcap"
    res = CliRunner().invoke(
        cli,
        [
            "simulate",
            "--scheme",
            "torque",
            "--duration",
            "3",
            "--set",
            "suspension_friction_N=80",
            "--out",
            str(log),
        ],
        catch_exceptions=False,
    )
    assert res.exit_code == 0, res.output
    doc = _json(log, "--candidates", "suspension_friction,rail_friction,damper_asymmetry")
    _check_found(doc, "suspension_friction")
    assert doc["findings"][0]["parameters"]["suspension_friction_N"] == pytest.approx(
        80.0, rel=0.05
    )


def _blas_timeout_after_the_cli_sets_it(env: dict) -> str:
    code = (
        "import os, sys\n"
        "from pals_cli.main import cli\n"
        "from pals_cli.residual import blas_threads_sleep\n"
        "assert 'numpy' not in sys.modules, 'numpy loaded before the residual command'\n"
        "blas_threads_sleep()\n"
        "print(os.environ.get('OPENBLAS_THREAD_TIMEOUT'))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_blas_workers_are_told_to_sleep_unless_the_user_chose_otherwise():
    """The residual command sets OpenBLAS's spin timeout before numpy loads (the CLI's imports
    leave numpy unloaded until then), and leaves a user's own setting alone."""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}
    assert _blas_timeout_after_the_cli_sets_it(env) == "4"
    assert _blas_timeout_after_the_cli_sets_it({**env, "OPENBLAS_THREAD_TIMEOUT": "7"}) == "7"
