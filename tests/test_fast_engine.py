"""The fast engine (drake_systems.fast_engine) against Drake's Simulator on the same Diagram.

Every scheme on every road kind, the Simulator at tight accuracy (RK3 at 1e-6, steps <= 0.2 ms)
as the reference: the same topics at the same sample times, every logged signal's RMS within
1e-3 relative, the command and /control series sample by sample (a SYNC of latency more or
less, or a CSP ramp started at the wrong target, moves them by several % of their RMS), and
every Table III metric within 0.5 % over the Table III quick windows, the sign-split power
figures within the tolerance measured for them (SIGN_SPLIT_TOLERANCE).
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.metrics import compute_metrics
from analysis.parameters import Parameters
from analysis.roads import parse_road
from analysis.schema import TIME, TOPICS_BY_NAME
from drake_systems import diagram as dg
from drake_systems.fast_engine import simulate_fast

TIGHT_ACCURACY, TIGHT_MAX_STEP_S = 1e-6, 2e-4
#: road kind -> (road text, duration [s], metric window [s]): `pals table3 --quick`'s cases
#: (the sweep over 5 s), and an ISO 8608 road
CASES = {
    "harmonic": ("harmonic", 2.0, (1.0, 2.0)),
    "bump": ("bump", 1.0, (0.0, 1.0)),
    "sweep": ("sweep:sweep_duration=5", 5.0, (0.0, 5.0)),
    "iso8608": ("iso8608:C", 2.0, None),
}
SCHEMES = ("passive", "torque", "position")
#: Metrics that count samples by the sign of T_em * omega_HSS: a sample near zero power changes
#: class with any numerical difference. Measured against the tight Simulator on these cases:
#: up to 2.0e-2 relative (torque and position on the bump, whose 1 s window holds many samples
#: near standstill), <= 2.5e-3 on the others; tolerance 3 %.
SIGN_SPLIT = ("power_motoring_mean_W", "power_generating_mean_W", "motoring_fraction")
SIGN_SPLIT_TOLERANCE = 3e-2
METRIC_TOLERANCE = 5e-3
RMS_TOLERANCE = 1e-3
#: The command the drive sees and the law's output: follow the SYNC timing exactly.
DISCRETE_SIGNALS = {
    "/actuator/drive": ("mode_of_operation", "target_torque_Nm", "target_lss_angle_rad"),
    "/control": ("control_effort", "rocker_torque_ref_Nm", "lss_angle_ref_rad"),
}


@pytest.fixture(autouse=True)
def _no_ahead_of_time_build(monkeypatch):
    """No detached engine build from these tests' runs (the one test of it builds in-process)."""
    monkeypatch.setenv("PALS_ENGINE_AOT", "0")


def rms(x):
    return float(np.sqrt(np.mean((x - np.mean(x)) ** 2)))


@functools.cache
def runs(scheme: str, road: str):
    """(fast topics, tight Simulator topics) of one case, computed once for the module."""
    text, duration, _ = CASES[road]
    params, spec = Parameters(), parse_road(text)
    fast, _ = simulate_fast(params, spec, scheme, duration)
    built = dg.build_diagram(params, spec, scheme=scheme, duration_s=duration)
    drake = dg.simulate(built, duration, accuracy=TIGHT_ACCURACY, max_step_s=TIGHT_MAX_STEP_S)
    return fast, drake


CASE_IDS = [(s, r) for s in SCHEMES for r in CASES]


@pytest.mark.parametrize("scheme,road", CASE_IDS)
def test_every_logged_signal_rms_within_1e3_of_the_simulator(scheme, road):
    fast, drake = runs(scheme, road)
    assert set(fast) == set(drake)
    worst = []
    for name, (t, v) in drake.items():
        tf, vf = fast[name]
        assert tf.shape == t.shape and np.allclose(tf, t, rtol=0, atol=1e-12), name
        assert vf.shape == v.shape, name
        for i, signal in enumerate(TOPICS_BY_NAME[name].signal_names):
            a, b = rms(vf[:, i]), rms(v[:, i])
            if b < 1e-12:  # a constant signal (e.g. the mode) stays constant
                assert a < 1e-12 and np.allclose(vf[:, i], v[:, i], rtol=0, atol=1e-12), (
                    name,
                    signal,
                )
                continue
            worst.append((abs(a - b) / b, signal))
    assert max(worst)[0] <= RMS_TOLERANCE, sorted(worst, reverse=True)[:3]


@pytest.mark.parametrize("scheme,road", [c for c in CASE_IDS if c[0] != "passive"])
def test_commands_follow_the_diagrams_sync_timing(scheme, road):
    """The drive's command and /control sample by sample: RMS of the difference <= 1e-3 of the
    signal's RMS, and before the first command takes effect (t <= 1 SYNC) the drive sees zeros."""
    fast, drake = runs(scheme, road)
    period = 1.0 / Parameters().control_rate_hz
    for name, signals in DISCRETE_SIGNALS.items():
        names = TOPICS_BY_NAME[name].signal_names
        t = drake[name][0]
        for s in signals:
            a, b = fast[name][1][:, names.index(s)], drake[name][1][:, names.index(s)]
            if rms(b) < 1e-12:
                assert np.array_equal(a, b), (name, s)
                continue
            assert rms(a - b) <= 1e-3 * rms(b), (name, s, rms(a - b) / rms(b))
    names = TOPICS_BY_NAME["/actuator/drive"].signal_names
    t, v = fast["/actuator/drive"]
    early = t <= period + 1e-9
    assert np.all(v[early, names.index("mode_of_operation")] == 0.0)
    assert np.all(
        v[~early, names.index("mode_of_operation")] == (10.0 if scheme == "torque" else 8.0)
    )


def _frames(topics):
    return {
        n: pd.DataFrame(
            {TIME: t, **{s: v[:, i] for i, s in enumerate(TOPICS_BY_NAME[n].signal_names)}}
        )
        for n, (t, v) in topics.items()
    }


@pytest.mark.parametrize("scheme,road", CASE_IDS)
def test_table3_metrics_within_half_a_percent_of_the_simulator(scheme, road):
    fast, drake = runs(scheme, road)
    window = CASES[road][2]
    limit = Parameters().current_limit_peak_A
    mf, _ = compute_metrics(_frames(fast), current_limit_A=limit, window=window)
    md, _ = compute_metrics(_frames(drake), current_limit_A=limit, window=window)
    assert set(mf) == set(md)
    checked = 0
    for key, ref in md.items():
        if not np.isfinite(ref):
            assert not np.isfinite(mf[key]), key
            continue
        if abs(ref) < 1e-12:
            assert abs(mf[key]) < 1e-9, (key, mf[key])
            continue
        tol = SIGN_SPLIT_TOLERANCE if key in SIGN_SPLIT else METRIC_TOLERANCE
        assert abs(mf[key] - ref) <= tol * abs(ref), (key, mf[key], ref)
        checked += 1
    assert checked >= 10


def test_sample_times_and_partial_periods_as_the_simulator():
    """A duration that is neither a whole SYNC period nor a whole log period: the same samples
    (the last log instant before the end, not the end itself) and the same values."""
    params, spec, duration = Parameters(), parse_road("harmonic"), 0.0123
    fast, _ = simulate_fast(params, spec, "torque", duration)
    built = dg.build_diagram(params, spec, scheme="torque", duration_s=duration)
    # tighter than TIGHT_ACCURACY (12 ms cost nothing): at 1e-6 the Simulator's own error on
    # the LSS torque at 12 ms is 1e-3 relative (the fast engine at rtol 1e-7 and 1e-12 agree
    # to 1e-8 there), which the element-wise 1e-5 below would count against the fast engine
    drake = dg.simulate(built, duration, accuracy=1e-9, max_step_s=1e-5)
    for name, (t, v) in drake.items():
        assert np.allclose(fast[name][0], t, rtol=0, atol=1e-12), name
        assert np.allclose(fast[name][1], v, rtol=1e-5, atol=1e-9), name
    assert fast["/rig/body"][0][-1] == pytest.approx(0.012)


def test_log_instants_inside_steps_come_from_the_dense_output():
    """Log instants do not end the integrator's steps (the pair's 4th-order dense output gives
    their states): a 0.5 ms log holds the 1 ms log's samples unchanged (the same steps), and every
    signal's RMS over its samples in between is within 1e-3 of the tight Simulator's."""
    params, spec, duration, fine_s = Parameters(), parse_road("harmonic"), 1.0, 5e-4
    fine, fine_stats = simulate_fast(params, spec, "position", duration, log_period_s=fine_s)
    coarse, coarse_stats = simulate_fast(params, spec, "position", duration)
    assert fine_stats == coarse_stats
    for name, (t, v) in coarse.items():
        assert np.array_equal(fine[name][0][::2], t), name
        assert np.array_equal(fine[name][1][::2], v), name
    built = dg.build_diagram(
        params, spec, scheme="position", duration_s=duration, log_period_s=fine_s
    )
    drake = dg.simulate(built, duration, accuracy=TIGHT_ACCURACY, max_step_s=TIGHT_MAX_STEP_S)
    checked = 0
    for name, (t, v) in drake.items():
        assert np.allclose(fine[name][0], t, rtol=0, atol=1e-12), name
        for i, signal in enumerate(TOPICS_BY_NAME[name].signal_names):
            a, b = rms(fine[name][1][1::2, i]), rms(v[1::2, i])
            if b > 1e-12:
                assert abs(a - b) <= RMS_TOLERANCE * b, (name, signal, abs(a - b) / b)
                checked += 1
    assert checked >= 20


def test_progress_reaches_the_end_in_about_100_calls():
    calls = []
    simulate_fast(
        Parameters(),
        parse_road("harmonic"),
        "torque",
        0.6,
        progress=lambda t, d: calls.append((t, d)),
    )
    times = [t for t, _ in calls]
    assert 50 <= len(calls) <= 130 and times == sorted(times) and times[-1] == pytest.approx(0.6)
    calls.clear()
    simulate_fast(
        Parameters(),
        parse_road("harmonic"),
        "passive",
        0.6,
        progress=lambda t, d: calls.append((t, d)),
    )
    assert len(calls) == 100 and calls[-1][0] == pytest.approx(0.6)


def test_cli_default_is_the_fast_engine_and_drake_the_reference(tmp_path):
    """`pals simulate` runs the fast engine unless told `--engine drake`; both files read back
    (the pals reader) and say which engine made them; their signals agree."""
    from click.testing import CliRunner
    from mcap_read import read_mcap_tables as read_mcap

    from pals_cli.main import cli

    out = {}
    for engine in (None, "drake"):
        path = tmp_path / f"{engine or 'default'}.mcap"
        args = ["simulate", "--scheme", "position", "--duration", "0.3", "--out", str(path)]
        result = CliRunner().invoke(cli, args + (["--engine", engine] if engine else []))
        assert result.exit_code == 0, result.output
        log = read_mcap(path)
        assert not log.warnings and log.complete
        out[engine] = (
            log.metadata["pals"],
            log.topics["/rig/body"]["sprung_acceleration_m_s2"].to_numpy(),
        )
    assert out[None][0]["engine"] == "fast" and out[None][0]["plant_engine"] == "compiled"
    assert out["drake"][0]["engine"] == "drake"
    a, b = out[None][1], out["drake"][1]
    assert a.shape == b.shape == (301,)
    assert abs(rms(a) - rms(b)) <= 2e-3 * rms(b)  # the Simulator at its default accuracy 1e-3


def test_cli_auto_engine_is_fast_for_new_values_and_drake_for_a_new_structure(
    tmp_path, monkeypatch
):
    """`--engine auto` (the default): a new parameter set of the declared structure runs fast (one
    module per structure, no note); a set with a parameter at zero changes the structure and,
    not compiled yet, runs on the Simulator with one note; `--engine fast` compiles it."""
    from click.testing import CliRunner
    from mcap_read import read_mcap_tables as read_mcap

    from drake_systems.fast_engine import prepare
    from pals_cli.main import cli

    prepare(Parameters(), "passive")  # the declared structure, compiled in the default cache

    def engine_of(extra, name):
        args = [
            "simulate",
            "--scheme",
            "passive",
            "--duration",
            "0.2",
            "--out",
            str(tmp_path / name),
        ]
        result = CliRunner().invoke(cli, args + extra)
        assert result.exit_code == 0, result.output
        return read_mcap(tmp_path / name).metadata["pals"]["engine"], result.output

    engine, output = engine_of(["--set", "sprung_mass_kg=317.5"], "values.mcap")
    assert engine == "fast" and "note:" not in output
    monkeypatch.setenv("PALS_CACHE_DIR", str(tmp_path / "cache"))
    engine, output = engine_of(["--set", "tyre_damping_Ns_per_m=0"], "structure.mcap")
    assert engine == "drake" and "note: engine drake" in output


def test_two_parameter_sets_run_on_one_compiled_module():
    """Two parameter sets (other masses, stiffnesses, gains and drive limits) share one compiled
    module, and each matches the tight Simulator: every logged signal's RMS within 1e-3."""
    from drake_systems.fast_engine import engine_module, prepare

    other = Parameters().with_overrides(
        {
            "sprung_mass_kg": 280.0,
            "unsprung_mass_kg": 58.0,
            "tyre_stiffness_N_per_m": 240000.0,
            "strut_damping_Ns_per_m": 4500.0,
            "lss_stiffness_Nm_per_rad": 2500.0,
            "current_kp_V_per_A": 10.0,
            "current_limit_peak_A": 9.0,
        }
    )
    assert engine_module(other)[0] is engine_module(Parameters())[0]
    spec = parse_road("bump")
    for params in (Parameters(), other):
        prepared = prepare(params, "torque")
        assert prepared.module is engine_module(Parameters())[0]
        fast, _ = simulate_fast(params, spec, "torque", 1.0, prepared=prepared)
        built = dg.build_diagram(params, spec, scheme="torque", duration_s=1.0)
        drake = dg.simulate(built, 1.0, accuracy=TIGHT_ACCURACY, max_step_s=TIGHT_MAX_STEP_S)
        for name, (t, v) in drake.items():
            for i, signal in enumerate(TOPICS_BY_NAME[name].signal_names):
                b = rms(v[:, i])
                if b > 1e-12 and signal != "backlash_contact":
                    assert abs(rms(fast[name][1][:, i]) - b) <= RMS_TOLERANCE * b, (name, signal)
    a = simulate_fast(Parameters(), spec, "torque", 1.0)[0]["/rig/body"][1]
    b = simulate_fast(other, spec, "torque", 1.0)[0]["/rig/body"][1]
    assert rms(a[:, 0] - b[:, 0]) > 1e-2 * rms(a[:, 0])  # the values did reach the module


def test_the_generated_source_holds_no_parameter_value():
    """The engine's source is the same for two parameter sets of one structure (every value is
    read from the parameter vector), and differs when a parameter is zero."""
    from drake_systems.fast_engine import engine_source, model_key

    base = Parameters()
    other = base.with_overrides(
        {
            "sprung_mass_kg": 301.0,
            "rocker_length_m": 0.0750,
            "gearbox_ratio": 36.0,
            "stator_resistance_ohm": 0.5,
        }
    )
    assert model_key(base) == model_key(other)
    assert engine_source(base)[0] == engine_source(other)[0]
    zero = base.with_overrides({"tyre_damping_Ns_per_m": 0.0})
    assert model_key(zero) != model_key(base)


def test_fast_engine_rejects_a_drake_plant_choice():
    from analysis.errors import ConfigError
    from drake_systems.simulate import SimulationConfig

    with pytest.raises(ConfigError, match="fast engine"):
        SimulationConfig(engine="fast", plant_engine="numba")
    with pytest.raises(ConfigError, match="--engine"):
        SimulationConfig(engine="rk4")


@pytest.mark.parametrize("scheme", ["torque", "position"])
def test_compiled_law_is_the_scheme_law(scheme):
    """The compiled loop's law and latches (run_sync) against SchemeLaw.compute called in Python at
    every SYNC: the same run to rounding (1e-7 of each signal's RMS at every sample)."""
    params, spec = Parameters(), parse_road("iso8608:D")
    compiled, _ = simulate_fast(params, spec, scheme, 1.0)
    python, _ = simulate_fast(params, spec, scheme, 1.0, compiled_law=False)
    for name, (t, v) in python.items():
        assert np.array_equal(compiled[name][0], t)
        scale = np.sqrt(np.mean(v**2, axis=0)) + 1e-12
        assert np.all(np.abs(compiled[name][1] - v) <= 1e-7 * scale), name


def test_compiled_geometry_terms_are_the_laws():
    """geometry_terms (generated from Geometry.kinematics as Expressions) against SchemeLaw's
    numpy beta and rocker angle over the deflection range, to 1e-9 relative."""
    from drake_systems.fast_engine import engine_module, parameter_vector
    from drake_systems.hinf_law import SchemeLaw

    params = Parameters()
    module, layout = engine_module(params)
    q = parameter_vector(params, module, layout)
    law = SchemeLaw("position", params)
    g = np.zeros(2)
    for dl in np.linspace(-0.04, 0.04, 81):
        module.geometry_terms(float(dl), q, g)
        beta = float(law.geometry.beta_lss(float(dl)))
        assert g[0] == pytest.approx(beta, rel=1e-9)
        assert g[1] == pytest.approx(law.rocker_angle_rad(float(dl)), rel=1e-9, abs=1e-12)


def test_warm_start_needs_neither_pydrake_nor_python_control(tmp_path):
    """After one run (the generated module indexed under the structure's key, the laws in the
    parameter set's file), a new process runs every scheme without importing pydrake or
    python-control, on the same module. (Both processes are fresh: each keys the code it reads.)"""
    import subprocess
    import sys

    run = (
        "import sys\n"
        "from drake_systems.fast_engine import simulate_fast\n"
        "from analysis.parameters import Parameters\n"
        "from analysis.roads import parse_road\n"
        "for s in ('passive', 'torque', 'position'):\n"
        "    topics, _ = simulate_fast(Parameters(), parse_road('bump'), s, 0.05)\n"
        "    assert topics['/rig/body'][1].shape == (51, len(topics['/rig/body'][1][0]))\n"
        "mods = [m for m in sys.modules if m.startswith(('pals_engine_', 'pydrake', 'control'))]\n"
        "print(' '.join(sorted(mods)))\n"
    )
    subprocess.run([sys.executable, "-c", run], capture_output=True, text=True, check=True)
    out = subprocess.run(
        [sys.executable, "-c", run], capture_output=True, text=True, check=True
    ).stdout.split()
    assert len(out) == 1 and out[0].startswith("pals_engine_"), out


def test_a_damaged_cache_is_generated_again(tmp_path, monkeypatch):
    """An index naming a module file that is not Python: one warning, the module generated again
    into the cache directory (imported only: numba compiles at the first call) and indexed."""
    import logging

    from drake_systems import fast_engine

    params = Parameters()
    monkeypatch.setenv("PALS_CACHE_DIR", str(tmp_path))
    bad = tmp_path / "engine_broken.py"
    bad.write_text("this is not python\n")
    fast_engine._write_index(
        params,
        {"module": {"path": str(bad), "name": "pals_engine_broken", "layout": {"n_state": 1}}},
    )
    caplog_records = []
    handler = logging.Handler()
    handler.emit = caplog_records.append
    logging.getLogger("drake_systems.fast_engine").addHandler(handler)
    try:
        module, layout = fast_engine._generated_module(params)
    finally:
        logging.getLogger("drake_systems.fast_engine").removeHandler(handler)
    assert any("unusable" in r.getMessage() for r in caplog_records)
    assert Path(module.__file__).parent == tmp_path and layout["n_state"] > 1
    assert (
        json.loads(fast_engine._index_path(params).read_text())["module"]["path"] == module.__file__
    )


def test_an_unusable_cache_directory_falls_back_to_the_simulator(tmp_path, monkeypatch, caplog):
    """`pals simulate`'s default must not stop a run Drake can do: with $PALS_CACHE_DIR a plain
    file, one warning and the run on Drake's Simulator (the metadata says so)."""
    import logging

    from drake_systems import fast_engine
    from drake_systems.simulate import SimulationConfig, run_simulation

    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    monkeypatch.setenv("PALS_CACHE_DIR", str(not_a_dir))
    fast_engine.forget_modules()
    try:
        with caplog.at_level(logging.WARNING, logger="drake_systems.simulate"):
            result = run_simulation(SimulationConfig(engine="fast", duration_s=0.05))
    finally:
        fast_engine.forget_modules()
    assert result.metadata["engine"] == "drake"
    assert "fast engine unavailable" in caplog.text
    assert result.topics["/rig/body"][0].shape == (51,)


def test_the_kinematics_matrices_are_the_diagrams():
    """engine_params.kinematics_affine (numpy, what a warm start fills the parameter vector
    from) equals the kinematics AffineSystem the Diagram's plant is wired with."""
    from drake_systems.dynamics import make_plant_systems
    from drake_systems.engine_params import kinematics_affine

    for params in (
        Parameters(),
        Parameters().with_overrides({"rail_friction_N": 5.0, "sprung_mass_kg": 290.0}),
    ):
        d, y0, mask = kinematics_affine(params)
        _, kinematics = make_plant_systems(params, None)
        assert np.array_equal(d, kinematics.D()) and np.array_equal(y0, kinematics.y0())
        assert not np.any(d[~mask])


def test_the_ahead_of_time_build_runs_bit_for_bit_and_without_numba(tmp_path, monkeypatch):
    """The kernels built ahead of time (drake_systems.engine_aot) give every logged value of the
    JIT module exactly, and a warm process on them imports no numba (nor pydrake)."""
    import subprocess
    import sys
    from types import SimpleNamespace

    from drake_systems import engine_aot, fast_engine

    monkeypatch.setenv("PALS_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("PALS_ENGINE_AOT", "sync")
    fast_engine.forget_modules()
    params, road = Parameters(), parse_road("bump")
    try:
        jit = {s: fast_engine.prepare(params, s) for s in ("passive", "position")}
        assert not isinstance(jit["passive"].module, SimpleNamespace)
        assert fast_engine.start_ahead_of_time_build(params)
        entry = json.loads(fast_engine._index_path(params).read_text())["aot"]
        assert Path(entry["path"]).is_file(), entry
        assert not fast_engine.start_ahead_of_time_build(params)  # built: not again
        # an index without the entry (a new structure key, the same generated source) takes
        # the build that is there, building nothing
        fast_engine.update_json(fast_engine._index_path(params), {"aot": None})
        monkeypatch.setattr(engine_aot, "build", None)
        assert fast_engine.start_ahead_of_time_build(params)
        index = json.loads(fast_engine._index_path(params).read_text())
        assert index["aot"] == entry
        fast_engine.forget_modules()
        for scheme, prepared in jit.items():
            aot = fast_engine.prepare(params, scheme)
            assert isinstance(aot.module, SimpleNamespace)
            np.testing.assert_array_equal(aot.q, prepared.q)
            a, sa = simulate_fast(params, road, scheme, 1.0, prepared=aot)
            b, sb = simulate_fast(params, road, scheme, 1.0, prepared=prepared)
            assert sa == sb and a.keys() == b.keys()
            for name in a:
                np.testing.assert_array_equal(a[name][1], b[name][1], err_msg=name)
    finally:
        fast_engine.forget_modules()
    run = (
        "import sys\n"
        "from drake_systems.fast_engine import simulate_fast\n"
        "from analysis.parameters import Parameters\n"
        "from analysis.roads import parse_road\n"
        "topics, _ = simulate_fast(Parameters(), parse_road('bump'), 'position', 0.05)\n"
        "print(' '.join(m for m in sys.modules if m.startswith(('numba', 'pydrake', 'pals_'))))\n"
    )
    proc = subprocess.run([sys.executable, "-c", run], capture_output=True, text=True, check=True)
    out = proc.stdout.split()
    assert out and all(m.startswith("pals_aot_") for m in out), (out[:5], proc.stderr)


def test_a_build_for_another_cpu_is_not_loaded_and_this_cpus_is_built(tmp_path, monkeypatch):
    """The build is compiled for the host CPU: an index entry of another CPU (a cache directory
    shared between machines), or of a build before the CPU was recorded, is not loaded (the JIT
    module serves) and this CPU's build starts; the CPU's hash is in the build's name."""
    from types import SimpleNamespace

    from drake_systems import engine_aot, fast_engine

    monkeypatch.setenv("PALS_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("PALS_ENGINE_AOT", "sync")
    fast_engine.forget_modules()
    started = []
    monkeypatch.setattr(engine_aot, "start", lambda spec, index, sync=False: started.append(spec))
    try:
        params = Parameters()
        module = fast_engine.prepare(params, "position").module
        assert not isinstance(module, SimpleNamespace)
        fake = tmp_path / "pals_aot_elsewhere.so"
        fake.write_bytes(b"not for this machine")
        cpu = engine_aot.host_cpu()
        assert len(cpu) == 16 and cpu == engine_aot.host_cpu()
        for other in ({"cpu": "0" * 16}, {}):
            entry = {"path": str(fake), "derive": str(fake), "name": "pals_aot_elsewhere", **other}
            assert not engine_aot.usable(entry)
            assert engine_aot.usable({**entry, "cpu": cpu})
            fast_engine.update_json(fast_engine._index_path(params), {"aot": entry})
            fast_engine.forget_modules()
            prepared = fast_engine.prepare(params, "position")
            assert not isinstance(prepared.module, SimpleNamespace)
            simulate_fast(params, parse_road("bump"), "position", 0.05, prepared=prepared)
            assert fast_engine.start_ahead_of_time_build(params)  # after a run, as the CLI
        assert len(started) == 2 and started[0]["name"] == started[1]["name"]
        signatures = started[0]["signatures"]
        monkeypatch.setattr(engine_aot, "host_cpu", lambda: "f" * 16)  # another machine's
        assert engine_aot.build_name(module.__name__, signatures) != started[0]["name"]
    finally:
        fast_engine.forget_modules()


def test_a_passive_run_on_a_module_from_numbas_cache_starts_the_build(tmp_path):
    """A process that loads the JIT module from numba's cache (compiled by an earlier one) and
    runs only the passive scheme still knows every export's signature, so it starts the
    ahead-of-time build (a loaded kernel has a signature only once called)."""
    import os
    import subprocess
    import sys

    # background mode, the default (the suite turns the build off); the start is recorded only
    env = {**os.environ, "PALS_CACHE_DIR": str(tmp_path), "PALS_ENGINE_AOT": "background"}
    compile_only = (
        "from drake_systems import fast_engine\n"
        "from analysis.parameters import Parameters\n"
        "fast_engine.engine_module(Parameters())\n"
    )
    passive_run = (
        "from drake_systems import engine_aot, fast_engine\n"
        "from drake_systems.fast_engine import simulate_fast\n"
        "from analysis.parameters import Parameters\n"
        "from analysis.roads import parse_road\n"
        "started = []\n"
        "engine_aot.start = lambda spec, index, sync=False: started.append(spec)\n"
        "params = Parameters()\n"
        "simulate_fast(params, parse_road('bump'), 'passive', 0.05)\n"
        "module, _ = fast_engine.engine_module(params)\n"
        "print(sorted(len(getattr(module, f).signatures) for f in engine_aot.EXPORTS))\n"
        "print(fast_engine.start_ahead_of_time_build(params), len(started))\n"
    )
    for code in (compile_only, passive_run):
        proc = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=False
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split("\n")[:2] == ["[1, 1, 1, 1]", "True 1"], proc.stdout


def test_a_failed_ahead_of_time_build_leaves_the_jit_module_serving(tmp_path, monkeypatch):
    """A build that fails (no C compiler, no numba.pycc) is recorded once: no retry, and runs
    go on on the JIT module."""
    from types import SimpleNamespace

    from drake_systems import engine_aot, fast_engine

    def no_compiler(spec):
        raise OSError("no C compiler")

    monkeypatch.setenv("PALS_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("PALS_ENGINE_AOT", "sync")
    monkeypatch.setattr(engine_aot, "build", no_compiler)
    fast_engine.forget_modules()
    try:
        params = Parameters()
        fast_engine.prepare(params, "passive")
        assert fast_engine.start_ahead_of_time_build(params)
        entry = json.loads(fast_engine._index_path(params).read_text())["aot"]
        assert "no C compiler" in entry["failed"]
        assert not fast_engine.start_ahead_of_time_build(params)
        fast_engine.forget_modules()
        assert not isinstance(fast_engine.prepare(params, "passive").module, SimpleNamespace)
    finally:
        fast_engine.forget_modules()


def test_the_error_norm_scales_rtol_per_state():
    """rtol_vector: rtol times RTOL_SCALE for the states it names, rtol for the others (an
    unknown name is an error); a scale of 1 for the named states is the one-rtol norm bit for bit,
    the default scale takes fewer evaluations on the position scheme (the current loop no
    longer sets the steps) and every logged signal's RMS stays within 1e-5 of a run at rtol 1e-10
    (the 0/+-1 contact flag: at most 2 samples differ)."""
    from drake_systems.dynamics import PLANT_STATE_NAMES
    from drake_systems.fast_engine import DEFAULT_RTOL, RTOL_SCALE, prepare, rtol_vector

    v = rtol_vector(2e-7)
    assert RTOL_SCALE and all(s > 1.0 for s in RTOL_SCALE.values())
    for name, r in zip(PLANT_STATE_NAMES, v):
        assert r == pytest.approx(2e-7 * RTOL_SCALE.get(name, 1.0), rel=1e-15), name
    assert np.array_equal(rtol_vector(2e-7, {}), np.full(len(PLANT_STATE_NAMES), 2e-7))
    with pytest.raises(ValueError, match="no_such_state"):
        rtol_vector(1e-7, {"no_such_state": 2.0})

    params, spec, duration = Parameters(), parse_road("harmonic"), 1.0
    prepared = prepare(params, "position")
    one, one_stats = simulate_fast(
        params, spec, "position", duration, prepared=prepared, rtol_scale={}
    )
    ones, ones_stats = simulate_fast(
        params,
        spec,
        "position",
        duration,
        prepared=prepared,
        rtol_scale={n: 1.0 for n in RTOL_SCALE},
    )
    per_state, stats = simulate_fast(params, spec, "position", duration, prepared=prepared)
    assert ones_stats == one_stats
    for name, (t, values) in one.items():
        assert np.array_equal(ones[name][1], values), name
    assert stats["derivative_evaluations"] < 0.8 * one_stats["derivative_evaluations"]
    tight, _ = simulate_fast(
        params, spec, "position", duration, prepared=prepared, rtol=1e-10, atol=1e-13
    )
    assert DEFAULT_RTOL == 1e-7
    for name, (t, values) in tight.items():
        for i, signal in enumerate(TOPICS_BY_NAME[name].signal_names):
            b = rms(values[:, i])
            if b < 1e-12:
                continue
            if signal == "backlash_contact":
                assert np.sum(per_state[name][1][:, i] != values[:, i]) <= 2
                continue
            assert abs(rms(per_state[name][1][:, i]) - b) <= 1e-5 * b, (name, signal)


def test_the_tsitouras_tables_are_a_5_4_pair_with_a_4th_order_dense_output():
    """fast_engine's Tsit5 tables, one step in numpy on y' = [-2 t y0^2, y1 cos t] (exact
    solution [1 / (1 + t^2), exp(sin t)]): the stages' rows sum to their nodes, the last stage is
    the solution (FSAL), the error weights sum to 0; halving h divides the local error of the
    solution by ~2^6 (5th order), of the error estimate by ~2^5 (its 4th-order partner) and of
    the dense output inside the step by ~2^5 (4th order); the dense output ends on the solution."""
    from drake_systems.fast_engine import TSIT5_A, TSIT5_C, TSIT5_E, TSIT5_P

    for s, row in TSIT5_A.items():
        assert sum(row.values()) == pytest.approx(TSIT5_C[s], abs=1e-14), s
    assert TSIT5_C[6] == 1.0 and sum(TSIT5_E.values()) == pytest.approx(0.0, abs=1e-15)

    def f(t, y):
        return np.array([-2.0 * t * y[0] ** 2, y[1] * np.cos(t)])

    def exact(t):
        return np.array([1.0 / (1.0 + t * t), np.exp(np.sin(t))])

    def step(t, h):
        y = exact(t)
        k = [f(t, y)]
        for s in range(1, 7):
            k.append(f(t + TSIT5_C[s] * h, y + h * sum(w * k[j] for j, w in TSIT5_A[s].items())))
        y1 = y + h * sum(w * k[j] for j, w in TSIT5_A[6].items())
        err = h * sum(w * k[j] for j, w in TSIT5_E.items())

        def dense(th):
            return y + h * th * sum(
                th**m * sum(w * k[j] for j, w in TSIT5_P[m].items()) for m in range(4)
            )

        inside = max(
            np.abs(dense(th) - exact(t + th * h)).max() for th in np.linspace(0.05, 0.95, 19)
        )
        assert np.allclose(dense(1.0), y1, rtol=0, atol=1e-14)
        return np.abs(y1 - exact(t + h)).max(), np.abs(err).max(), inside

    coarse, fine = step(0.3, 0.05), step(0.3, 0.025)
    local, estimate, dense = (np.log2(a / b) for a, b in zip(coarse, fine))
    assert 5.5 < local < 7.5, local
    assert 4.5 < estimate < 5.5, estimate
    assert 4.5 < dense < 5.5, dense
