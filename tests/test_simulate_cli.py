"""`pals simulate`: MCAP layout (channels, ns timestamps, metadata), end-to-end run, bad input."""

import json
import os

import numpy as np
import pytest
from click.testing import CliRunner
from mcap_read import read_mcap_tables as read_mcap

from analysis.errors import ConfigError
from analysis.parameters import Parameters
from analysis.roads import parse_road
from analysis.schema import BODY, ROAD, TOPICS_BY_NAME
from drake_systems import simulate as sim
from pals_cli.main import cli
from pals_cli.simulate import write_result


@pytest.fixture(autouse=True)
def _no_ahead_of_time_build(monkeypatch):
    """No detached engine build from these tests' runs (tests/test_fast_engine.py tests it)."""
    monkeypatch.setenv("PALS_ENGINE_AOT", "0")


def _fake_result(duration=0.2, dt=1e-3):
    cfg = sim.SimulationConfig(
        road=parse_road("bump"), duration_s=duration, overrides={"sprung_mass_kg": 330.0}
    )
    t = np.round(np.arange(0.0, duration + dt / 2, dt), 9)
    topics = {
        BODY.name: (t, np.column_stack([t, 2 * t, np.sin(t)])),
        ROAD.name: (t, np.column_stack([np.cos(t), -np.sin(t)])),
    }
    return sim.SimulationResult(
        topics=topics, metadata=sim.build_metadata(cfg, cfg.parameters()), config=cfg
    )


def test_write_result_channels_timestamps_and_metadata(tmp_path):
    from mcap.reader import make_reader

    res = _fake_result()
    path = write_result(res, tmp_path / "fake.mcap")
    assert sorted(os.listdir(tmp_path)) == ["fake.mcap"]  # written atomically, no .partial left
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert topics == {BODY.name, ROAD.name}
        for schema in summary.schemas.values():
            assert schema.encoding == "protobuf"  # the default message encoding
            from google.protobuf import descriptor_pb2

            files = descriptor_pb2.FileDescriptorSet.FromString(schema.data).file
            assert "time_s" in [f.name for f in files[0].message_type[0].field]
        stamps = [m.log_time for _, c, m in reader.iter_messages(topics=[BODY.name])]
    expected = np.rint(res.topics[BODY.name][0] * 1e9).astype(np.int64)
    assert stamps == expected.tolist()  # integer nanoseconds
    log = read_mcap(path)
    assert list(log.topics[BODY.name].columns) == ["time_s", *BODY.signal_names]
    assert log.topics[BODY.name]["sprung_velocity_m_s"].to_numpy() == pytest.approx(
        res.topics[BODY.name][1][:, 1]
    )
    md = log.metadata["pals"]
    assert md["scheme"] == "passive" and md["road"] == "bump" and float(md["duration_s"]) == 0.2
    assert json.loads(md["parameters"])["sprung_mass_kg"] == 330.0
    assert set(json.loads(md["parameters"])) == set(Parameters().as_dict())
    assert json.loads(md["road_spec"])["speed_m_s"] == pytest.approx(10 / 3.6)
    assert md["package_version"] not in ("",)


def test_parameter_file_round_trips_pals_model_json(tmp_path):
    doc = CliRunner().invoke(cli, ["model", "--json", "--set", "backlash_half_gap_rad=0.02"]).output
    path = tmp_path / "m.json"
    path.write_text(doc)
    cfg = sim.SimulationConfig(model_file=str(path), overrides={"sprung_mass_kg": 300.0})
    p = cfg.parameters()
    assert p.backlash_half_gap_rad == 0.02 and p.sprung_mass_kg == 300.0
    (tmp_path / "flat.json").write_text('{"tyre_stiffness_N_per_m": 250000}')
    assert (
        sim.SimulationConfig(model_file=str(tmp_path / "flat.json"))
        .parameters()
        .tyre_stiffness_N_per_m
        == 250000
    )
    for bad in ('{"nope": 1}', '{"sprung_mass_kg": "heavy"}', "[1, 2]", "{oops"):
        (tmp_path / "bad.json").write_text(bad)
        with pytest.raises(ConfigError):
            sim.SimulationConfig(model_file=str(tmp_path / "bad.json")).parameters()


@pytest.fixture
def no_simulation(monkeypatch):
    """Bad input must be rejected before any simulation starts."""

    def boom(*a, **k):
        raise AssertionError("simulation started despite bad input")

    monkeypatch.setattr(sim, "run_simulation", boom)


@pytest.mark.parametrize(
    "args",
    [
        ["--road", "gravel"],
        ["--road", "iso8608:Q"],
        ["--road", "bump:speed=fast"],
        ["--set", "nope=1"],
        ["--set", "sprung_mass_kg=heavy"],
        ["--set", "sprung_mass_kg"],
        ["--duration", "-1"],
        ["--duration", "nan"],
        ["--out", "/nonexistent-dir/x.mcap"],
        ["--out", "OUTDIR"],
        ["--out", "x.csv"],
        ["--model", "/nonexistent.json"],
        ["--model", "BADJSON"],
        ["--scheme", "levitation"],
    ],
)
def test_bad_input_is_one_line_exit_2_before_simulating(args, tmp_path, no_simulation, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.json").write_text("{")
    args = [
        str(tmp_path) if a == "OUTDIR" else str(tmp_path / "bad.json") if a == "BADJSON" else a
        for a in args
    ]
    if "--out" not in args:
        args += ["--out", str(tmp_path / "x.mcap")]
    result = CliRunner().invoke(cli, ["simulate", *args])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    assert "Traceback" not in result.output


def test_unwritable_output_directory(tmp_path, no_simulation):
    targets = ["/proc/pals-test.mcap"]  # no file can be created in /proc, even by root
    if os.geteuid() != 0:
        d = tmp_path / "ro"
        d.mkdir()
        d.chmod(0o500)
        targets.append(str(d / "x.mcap"))
    for target in targets:
        result = CliRunner().invoke(cli, ["simulate", "--out", target])
        assert result.exit_code == 2 and "not writable" in result.output, result.output
        assert len(result.output.strip().splitlines()) == 1


@pytest.mark.slow
def test_simulate_end_to_end_writes_a_readable_mcap(tmp_path):
    out = tmp_path / "x.mcap"
    result = CliRunner().invoke(
        cli,
        [
            "simulate",
            "--road",
            "harmonic",
            "--duration",
            "0.5",
            "--out",
            str(out),
            "--set",
            "backlash_half_gap_rad=0.02",
        ],
    )
    assert result.exit_code == 0, result.output
    assert str(out) in result.output and "real time" in result.output
    log = read_mcap(out)
    assert log.complete and not log.warnings
    for name in (
        "/rig/body",
        "/rig/wheel",
        "/rig/suspension",
        "/rig/road",
        "/actuator/shaft",
        "/actuator/drive",
    ):
        df = log.topics[name]
        assert list(df.columns) == ["time_s", *TOPICS_BY_NAME[name].signal_names], name
        t = df["time_s"].to_numpy()
        assert t[0] == pytest.approx(0.0) and t[-1] == pytest.approx(0.5, abs=1e-3), name
        assert np.all(np.diff(t) > 0) and np.all(np.isfinite(df.to_numpy())), name
    road = log.topics["/rig/road"]
    ref = parse_road("harmonic")
    from analysis.roads import road_at

    assert road["road_position_m"].to_numpy() == pytest.approx(
        road_at(ref, road["time_s"].to_numpy())[0], abs=1e-6
    )
    md = log.metadata["pals"]
    assert md["scheme"] == "passive" and md["road"] == "harmonic" and float(md["duration_s"]) == 0.5
    assert json.loads(md["parameters"])["backlash_half_gap_rad"] == 0.02
    # the rig starts at static equilibrium and the road moves it: the body responds
    body = log.topics["/rig/body"]
    assert abs(body["sprung_position_m"].iloc[0]) < 1e-9
    assert np.ptp(body["sprung_acceleration_m_s2"].to_numpy()) > 0.1


def test_diagram_derivatives_equal_the_reference_model_at_a_moving_state():
    """Two evaluations of the same equations: the Drake Diagram and drake_systems.reference.

    At a state with the rig moving, the key in contact and the drive running, every continuous
    derivative of the plant (rig, shaft and drive) agrees with the plain-Python right-hand
    side (which bench/bench_simulate.py races against the Diagram).
    """
    pytest.importorskip("pydrake")
    from drake_systems import diagram as dg
    from drake_systems.reference import N_RIG, N_SHAFT, ReferenceModel

    p = Parameters()
    road = parse_road("harmonic")
    built = dg.build_diagram(p, road, duration_s=1.0)
    ref = ReferenceModel(p, road, 1.0)
    x = ref.initial_state()
    # rig: z_s, theta_LW, zdot_s, thetadot_LW; shaft: theta_b at +alpha (contact); drive states
    x[:N_RIG] += [0.004, 0.02, -0.05, 0.3]
    x[N_RIG] = p.backlash_half_gap_rad
    x[N_RIG + N_SHAFT :] = [0.8, 1.5, 0.3, 0.7, 20.0, 0.05, 1.2, 0.0]
    t = 0.7
    ctx = built.diagram.CreateDefaultContext()
    ctx.SetTime(t)
    plant = built.systems["plant"]  # rig, shaft and drive: one system, state in that order
    built.diagram.GetMutableSubsystemContext(plant, ctx).SetContinuousState(x)
    drake = plant.EvalTimeDerivatives(built.diagram.GetSubsystemContext(plant, ctx)).CopyToVector()
    expected = np.array(ref.rhs(t, x))
    assert np.any(np.abs(expected[N_RIG + N_SHAFT :]) > 1.0)  # the drive is really driven
    assert drake == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_simulate_without_pydrake_is_one_clear_line_or_the_warm_fast_engine(tmp_path):
    """Without pydrake: bad input and the Simulator (`--engine drake`) are one `error:` line; the
    fast engine, compiled already for the model's structure, runs (it needs no pydrake)."""
    import subprocess
    import sys
    from pathlib import Path

    from analysis.parameters import Parameters
    from drake_systems.fast_engine import prepare

    prepare(Parameters(), "passive")  # the declared structure compiled (the default cache)
    code = (
        "import sys; sys.modules['pydrake'] = None\n"
        "from pals_cli.main import cli\n"
        "cli(sys.argv[1:])\n"
    )
    root = Path(__file__).parent.parent
    out = str(tmp_path / "nodrake.mcap")
    for args, needle in (
        (["--road", "gravel"], "unknown road"),
        (["--out", out, "--engine", "drake"], "needs pydrake"),
    ):
        proc = subprocess.run(
            [sys.executable, "-c", code, "simulate", *args],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=root,
        )
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], proc.stderr
    proc = subprocess.run(
        [sys.executable, "-c", code, "simulate", "--duration", "0.5", "--out", out],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=root,
    )
    assert proc.returncode == 0 and "wrote" in proc.stdout, proc.stderr
    assert read_mcap(out).metadata["pals"]["engine"] == "fast"


@pytest.mark.slow
def test_demo_prints_the_metrics_of_the_file_it_wrote(tmp_path):
    import re

    out = tmp_path / "demo.mcap"
    result = CliRunner().invoke(cli, ["demo", "--out", str(out)])
    assert result.exit_code == 0, result.output
    match = re.search(r"sprung-mass acceleration RMS\s+([0-9.]+) m/s\^2", result.output)
    assert match, result.output
    body = read_mcap(out).topics["/rig/body"]
    win = body[(body.time_s >= 2.0) & (body.time_s <= 4.0)]["sprung_acceleration_m_s2"].to_numpy()
    assert float(match.group(1)) == pytest.approx(
        np.sqrt(np.mean((win - win.mean()) ** 2)), rel=0.01
    )
    assert "suspension deflection variation RMS" in result.output


def test_config_seed_is_the_road_seed_and_is_recorded():
    cfg = sim.SimulationConfig(road=parse_road("iso8608:C"), seed=5)
    assert cfg.road.seed == 5 and cfg.seed == 5
    assert sim.SimulationConfig(road=parse_road("iso8608:C:seed=3")).seed == 3
    md = sim.build_metadata(cfg, cfg.parameters())
    assert (
        md["seed"] == "5"
        and json.loads(md["road_spec"])["seed"] == 5
        and md["road"] == "iso8608:C:seed=5"
    )
    assert parse_road(md["road"]) == cfg.road  # the record gives back the exact road


def test_model_takes_the_shipped_calibrated_model_by_name(tmp_path):
    """`--model calibrated` runs on the shipped Table III calibration: the metadata names its
    file and carries its values; an unknown name is a missing file (one `error:` line)."""
    from analysis.parameters import load_parameter_file
    from pals_cli.model import model_path

    out = tmp_path / "cal.mcap"
    args = ["simulate", "--model", "calibrated", "--duration", "0.2", "--out", str(out)]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    meta = read_mcap(out).metadata["pals"]
    shipped = model_path("calibrated")
    assert meta["model_file"] == shipped
    params = json.loads(meta["parameters"])
    calibrated = dict(load_parameter_file(shipped))
    assert calibrated and all(params[k] == pytest.approx(v) for k, v in calibrated.items())
    assert calibrated != {k: Parameters().as_dict()[k] for k in calibrated}

    missing = CliRunner().invoke(cli, [*args[:2], "calibratedd", *args[3:]])
    assert missing.exit_code == 2
    assert missing.output.strip() == "error: --model calibratedd: no such file"


def test_model_file_of_pals_residual_runs_its_linkage_curvature(tmp_path):
    """A `pals residual --save-model` file of before the curvature was a parameter (it under
    "sensors"): simulate runs its parameters and the curvature, without a warning, as the same
    file with the curvature a parameter; the metadata records it."""
    old, new = tmp_path / "old.json", tmp_path / "new.json"
    old.write_text(
        json.dumps(
            {
                "parameters": {"sprung_mass_kg": 241.0},
                "sensors": {"input.iq_lead_s": 0.0017, "model.linkage_curvature": 0.25},
            }
        )
    )
    new.write_text(json.dumps({"parameters": {"sprung_mass_kg": 241.0, "linkage_curvature": 0.25}}))
    body = {}
    for path in (old, new):
        out = tmp_path / f"{path.stem}.mcap"
        args = ["simulate", "--model", str(path), "--duration", "0.3", "--out", str(out)]
        result = CliRunner().invoke(cli, args)
        assert result.exit_code == 0, result.output
        assert "warning" not in result.output
        mcap = read_mcap(out)
        params = json.loads(mcap.metadata["pals"]["parameters"])
        assert params["sprung_mass_kg"] == 241.0 and params["linkage_curvature"] == 0.25
        body[path.stem] = mcap.topics["/rig/suspension"].to_numpy()
    assert np.array_equal(body["old"], body["new"])


def test_an_older_residual_file_gives_the_bridge_its_curvature(tmp_path):
    """pals bridge --model FILE hands the nodes a file's parameters as --set items: an older
    pals residual file's curvature (under "sensors") among them, as the parameter."""
    from pals_cli.bridge import _model_items

    path = tmp_path / "fitted.json"
    path.write_text(json.dumps({"parameters": {}, "sensors": {"model.linkage_curvature": 0.5}}))
    assert _model_items(str(path)) == ("linkage_curvature=0.5",)


def test_run_simulation_is_its_build_and_result_functions_and_keeps_the_fast_stats():
    """run_simulation on the fast engine exposes simulate_fast's statistics; on Drake's Simulator
    its topics are diagram.simulate's of build_config_diagram, and simulation_result makes the
    same record of them."""
    from drake_systems import diagram, fast_engine

    fast = sim.SimulationConfig(
        scheme="torque", road=parse_road("bump"), duration_s=0.1, engine="fast"
    )
    result = sim.run_simulation(fast)
    topics, stats = fast_engine.simulate_fast(
        fast.parameters(), fast.road, "torque", 0.1, log_period_s=fast.log_period_s
    )
    assert result.engine_stats == stats and stats["steps"] > 0
    assert result.topics.keys() == topics.keys()
    for name, (t, v) in topics.items():
        np.testing.assert_array_equal(result.topics[name][0], t)
        np.testing.assert_array_equal(result.topics[name][1], v)

    drake = sim.SimulationConfig(scheme="torque", road=parse_road("bump"), duration_s=0.05)
    result = sim.run_simulation(drake)
    assert result.engine_stats == {} and result.metadata["engine"] == "drake"
    built = sim.build_config_diagram(drake)
    topics = diagram.simulate(built, drake.duration_s)
    assert result.topics.keys() == topics.keys()
    for name, (t, v) in topics.items():
        np.testing.assert_array_equal(result.topics[name][0], t)
        np.testing.assert_array_equal(result.topics[name][1], v)
    again = sim.simulation_result(
        drake, drake.parameters(), topics, "drake", built.plant_engine, (0.0, 0.5, 0.5)
    )
    assert again.metadata["real_time_factor"] == "0.100"  # 0.05 s simulated in 0.5 s
    del again.metadata["real_time_factor"], result.metadata["real_time_factor"]
    assert again.metadata == result.metadata and again.cpu_time_s == 0.5
