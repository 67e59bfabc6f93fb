"""The residual corpus generator (bench/residual_corpus.py) checked on short logs of its own.

Two 12 s, 2 Hz harmonic cases with the same seed (the same +-3 % perturbation): one of family A (the
Drake Diagram) with a large rail friction, as candump; one clean of family B (the independent paper
model), as MCAP through the convert path. Checked: the manifest, that the hidden effect is in the
signals, that family B agrees with family A where nothing is hidden and shows the effect as the
Diagram does, that it imports neither the replay nor the rig model, that the logged values sit on
the DBC's quantization grid (python-can + cantools, not the project's decoder), that ``pals report``
reads both logs. Whether ``pals residual`` finds the effect is the residual tests' business.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
import residual_corpus as RC  # noqa: E402

pytestmark = pytest.mark.slow

SEED = 11
RAIL_N = 300.0
RAIL = RC.Case(
    "rail-A", "A", "harmonic", 12.0, "can", SEED, "rail_friction", (("rail_friction_N", RAIL_N),)
)
CLEAN = RC.Case("clean-B", "B", "harmonic", 12.0, "mcap", SEED)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("corpus")
    params_rail, _, _ = RC.case_parameters(RAIL)
    params_clean, _, _ = RC.case_parameters(CLEAN)
    truth = {
        "A_rail": RC.family_a(RAIL, params_rail),
        "A_clean": RC.family_a(dataclasses.replace(CLEAN, family="A"), params_clean),
        "B_clean": RC.family_b(CLEAN, params_clean),
        "B_rail": RC.family_b(dataclasses.replace(RAIL, family="B"), params_rail),
    }
    logs = {
        "rail": RC.write_log(RAIL, RC.measured(RAIL, truth["A_rail"], {}), out),
        "clean": RC.write_log(CLEAN, RC.measured(CLEAN, truth["B_clean"], {}), out),
    }
    return {"dir": out, "truth": truth, "logs": logs}


def _settled(sig, name):
    m = sig["time_s"] > 2.0
    return np.asarray(sig[name])[m]


def test_manifest_records_truth_perturbation_and_seed(corpus):
    entry = RC.manifest_entry(RAIL, corpus["logs"]["rail"])
    assert entry["effect"] == "rail_friction" and entry["parameters"] == {"rail_friction_N": RAIL_N}
    assert entry["declared"] == {"rail_friction_N": 0.0}
    assert entry["seed"] == SEED and entry["format"] == "can" and entry["road"] == "harmonic"
    assert Path(entry["path"]).exists()
    base = RC.Parameters()
    # every listed parameter moved, none by more than 3 %; the same seed gives the same draw
    assert set(entry["perturbed"]) == set(RC.PERTURBED)
    for name, value in entry["perturbed"].items():
        rel = value / getattr(base, name) - 1.0
        assert 0.0 < abs(rel) <= RC.PERTURBATION, name
    assert entry["perturbed"] == RC.manifest_entry(CLEAN, corpus["logs"]["clean"])["perturbed"]
    # the hidden value is what the simulated plant got, on top of the perturbation
    params, over, _ = RC.case_parameters(RAIL)
    assert params.rail_friction_N == RAIL_N and params.sprung_mass_kg == over["sprung_mass_kg"]
    assert json.loads(json.dumps(entry)) == entry
    # the sensor effects' true values are in the parameter pals residual fits
    sensor = [c for c in RC.corpus_cases() if c.effect == "sensor_delay"][0]
    assert dict(sensor.values) == {"sensor.sprung_acceleration_m_s2.delay_s": 0.003}
    assert RC.manifest_entry(sensor, Path("x"))["declared"] == {
        "sensor.sprung_acceleration_m_s2.delay_s": 0.0
    }


def test_corpus_size_and_mix():
    cases = RC.corpus_cases()
    effects = [c for c in cases if c.effect]
    assert len(cases) >= 24 and len(cases) - len(effects) >= 6
    # every plant effect and every sensor kind at two different magnitudes
    from drake_systems.effects import PLANT_EFFECTS, SENSOR_KINDS

    for name in list(PLANT_EFFECTS) + list(SENSOR_KINDS):
        mags = {dict(c.values)[RC.EFFECTS[name][0]] for c in effects if c.effect == name}
        assert len(mags) == 2, name
        # the parameter is the one the effect library fits
        if name in PLANT_EFFECTS:
            assert RC.EFFECTS[name][0] == PLANT_EFFECTS[name].parameters[0].name
    assert {c.family for c in cases} == {"A", "B"} and {c.fmt for c in cases} == {"can", "mcap"}
    assert {c.road for c in cases} == {"sweep", "harmonic"}
    assert len({c.name for c in cases}) == len(cases)


def test_hidden_effect_is_in_the_signals(corpus):
    with_f, without = corpus["truth"]["A_rail"], corpus["truth"]["A_clean"]
    for name in ("sprung_acceleration_m_s2", "suspension_deflection_m"):
        a, b = _settled(with_f, name), _settled(without, name)
        # 300 N of Coulomb force on a 320 kg body moves the signals far beyond the log's noise
        assert np.sqrt(np.mean((a - b) ** 2)) > 0.05 * np.std(b), name
    # the friction dissipates: it is measurable as less body motion at the same road
    assert np.std(_settled(with_f, "sprung_acceleration_m_s2")) != pytest.approx(
        np.std(_settled(without, "sprung_acceleration_m_s2")), rel=0.02
    )


def test_family_b_agrees_with_the_diagram_where_nothing_is_hidden(corpus):
    a, b = corpus["truth"]["A_clean"], corpus["truth"]["B_clean"]
    assert np.array_equal(a["time_s"], b["time_s"])
    for name in (
        "sprung_acceleration_m_s2",
        "suspension_deflection_m",
        "lss_angle_rad",
        "hss_speed_rad_s",
        "iq_A",
    ):
        x, y = _settled(a, name), _settled(b, name)
        # the same rig, two models: the linear equivalent differs by a few % (not the same model)
        nrms = np.sqrt(np.mean((x - y) ** 2)) / np.std(x)
        assert 0.0 < nrms < 0.10, (name, nrms)
        assert np.corrcoef(x, y)[0, 1] > 0.99, name


def test_family_b_hides_the_effect_as_the_diagram_does(corpus):
    """The same parameter means the same physics in both families: the change rail friction
    makes to the signals is alike in shape and size."""
    tr = corpus["truth"]
    for name in ("sprung_acceleration_m_s2", "suspension_deflection_m", "hss_speed_rad_s"):
        da = _settled(tr["A_rail"], name) - _settled(tr["A_clean"], name)
        db = _settled(tr["B_rail"], name) - _settled(tr["B_clean"], name)
        assert np.corrcoef(da, db)[0, 1] > 0.9, name
        assert np.std(db) == pytest.approx(np.std(da), rel=0.3), name


def test_family_b_imports_neither_the_replay_nor_the_rig_model():
    code = (
        "import sys; sys.path.insert(0, 'bench'); import residual_corpus as RC\n"
        "c = RC.Case('b', 'B', 'harmonic', 0.2, 'can', 1)\n"
        "RC.family_b(c, RC.case_parameters(c)[0])\n"
        "bad = [m for m in ('drake_systems.replay', 'drake_systems.rig', 'drake_systems.shaft',"
        " 'drake_systems.drive', 'drake_systems.dynamics', 'pydrake') if m in sys.modules]\n"
        "print(bad)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True
    )
    assert out.stdout.strip() == "[]"


def test_values_sit_on_the_dbc_quantization_grid(corpus):
    import can
    import cantools

    db = cantools.database.load_file(str(REPO / "can_bridge" / "pals_rig.dbc"))
    values: dict[str, list[float]] = {}
    ids = []
    with can.LogReader(str(corpus["logs"]["rail"])) as reader:
        for msg in reader:
            ids.append(msg.arbitration_id)
            for k, v in db.decode_message(
                msg.arbitration_id, msg.data, decode_choices=False
            ).items():
                values.setdefault(k, []).append(float(v))
    n = ids.count(0x080)
    assert n == int(RAIL.duration_s * RC.RATE_HZ) + 1  # every SYNC at 200 Hz
    assert all(ids.count(f) == n for f in (0x181, 0x281, 0x182, 0x201, 0x301))
    for name in (
        "sprung_acceleration_m_s2",
        "suspension_deflection_m",
        "road_position_m",
        "lss_angle_rad",
        "hss_speed_rad_s",
        "iq_A",
        "target_torque_Nm",
        "electromagnetic_torque_Nm",
    ):
        sig = next(s for m in db.messages for s in m.signals if s.name == name)
        v = np.asarray(values[name])
        steps = (v - sig.offset) / sig.scale
        assert np.allclose(steps, np.round(steps), atol=1e-6), name
        # the finest difference between logged values is one scaling step: quantized, no finer
        diffs = np.diff(np.unique(v))
        assert diffs.min() == pytest.approx(sig.scale, rel=1e-6), name
    # and they are the simulated signals (1 kHz truth at the SYNCs, plus noise)
    truth = corpus["truth"]["A_rail"]["sprung_acceleration_m_s2"][::5]
    acc = np.asarray(values["sprung_acceleration_m_s2"])
    assert np.std(acc - truth) == pytest.approx(RC.NOISE["sprung_acceleration_m_s2"], rel=0.15)


def test_mcap_form_carries_the_rig_topics(corpus):
    from mcap.reader import make_reader

    with open(corpus["logs"]["clean"], "rb") as f:
        topics = {ch.topic for ch in make_reader(f).get_summary().channels.values()}
    assert {"/rig/body", "/rig/suspension", "/rig/road", "/actuator/drive", "/can/raw"} <= topics


def test_pals_report_reads_both_logs(corpus):
    from pals_cli.main import cli

    res = CliRunner().invoke(
        cli, ["report", "--json", str(corpus["logs"]["rail"]), str(corpus["logs"]["clean"])]
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    rail, clean = (log["metrics"] for log in doc["logs"])
    # the report's accelerometer RMS (about the mean, whole log) is the simulated one with the
    # log's 0.02 m/s^2 of white noise added in quadrature
    for metrics, key in ((rail, "A_rail"), (clean, "B_clean")):
        acc = corpus["truth"][key]["sprung_acceleration_m_s2"][::5]
        expected = np.hypot(np.std(acc), RC.NOISE["sprung_acceleration_m_s2"])
        assert metrics["sprung_acceleration_rms_m_s2"] == pytest.approx(expected, rel=0.02), key


def test_manifest_keeps_every_built_log_and_rebuilds_only_stale_ones(tmp_path, monkeypatch):
    built = []

    def fake_build(case, out_dir):  # the bookkeeping only: an empty file stands for the log
        built.append(case.name)
        path = Path(out_dir) / case.filename
        path.write_bytes(b"")
        return RC.manifest_entry(case, path, 0.0)

    monkeypatch.setattr(RC, "build_case", fake_build)
    a, b = (c.name for c in RC.corpus_cases()[:2])
    RC.generate(tmp_path, jobs=1, names=[a])
    doc = RC.generate(tmp_path, jobs=1, names=[b])
    assert [e["name"] for e in doc["logs"]] == [a, b] and built == [a, b]
    assert RC.generate(tmp_path, jobs=1, names=[a, b])["logs"] == doc["logs"] and built == [a, b]
    # a stale entry (another generator version) is rebuilt, the other kept
    stale = json.loads((tmp_path / "manifest.json").read_text())
    stale["logs"][0]["key"] = "0"
    (tmp_path / "manifest.json").write_text(json.dumps(stale))
    RC.generate(tmp_path, jobs=1, names=[a, b])
    assert built == [a, b, a]
    assert len(json.loads((tmp_path / "manifest.json").read_text())["logs"]) == 2
