"""`pals sweep`: case expansion and keys, the result store, and the Dask engine on a real cluster.

The engine tests run a real ``dask.distributed`` LocalCluster with 2 worker processes and
deterministic numerical case runners defined here (pickled to the workers by value), so they
prove the machinery independently of Drake; the end-to-end test at the bottom runs the real
simulate + metrics runner when the Diagram is available.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from repo_files import SAMPLE_LOG

from analysis.errors import ConfigError
from analysis.sweep_cases import SweepCase, expand, make_spec, parse_vary
from analysis.sweep_store import ResultStore
from pals_cli.sweep_runner import SweepProgress, execute_case, run_sweep

# ------------------------------------------------------------------------------------------
# case runners (pure functions of the case; they run on the workers)


def oscillator_runner(case: SweepCase) -> dict:
    """Euler-integrate a damped oscillator whose stiffness/damping come from the case.

    Thousands of floating-point steps: any difference in how a case reached its worker (or a
    case run with the wrong parameters) shows in the last digits.
    """
    p = case.overrides_dict
    alpha = p.get("backlash_half_gap_rad", 0.01)
    eps = p.get("epsilon", 0.5)
    k = 1000.0 * (1.0 + 10.0 * alpha) * (1.5 if case.scheme == "position" else 1.0)
    c = 20.0 * eps
    x, v, dt = 0.01, 0.0, 1e-3
    xs = np.empty(int(case.duration_s / dt))
    for i in range(xs.size):
        a = -k * x - c * v + 0.1 * math.sin(2 * math.pi * 2.0 * i * dt)
        v += a * dt
        x += v * dt
        xs[i] = x
    return {
        "rms_m": float(np.sqrt(np.mean(xs**2))),
        "peak_m": float(np.max(np.abs(xs))),
        "final": {"x_m": x},
    }


def failing_runner(case: SweepCase) -> dict:
    if case.overrides_dict.get("epsilon") == 0.7:
        raise ValueError(
            f"diverged at epsilon 0.7 (alpha {case.overrides_dict['backlash_half_gap_rad']})"
        )
    return oscillator_runner(case)


def make_logging_runner(log_path: str, sleep_s: float):
    """A runner that appends ``<key> <pid>`` to ``log_path`` each time it runs a case."""

    def runner(case: SweepCase) -> dict:
        with open(log_path, "a") as f:
            f.write(f"{case.key} {os.getpid()}\n")
        time.sleep(sleep_s)
        return oscillator_runner(case)

    return runner


def make_crashing_runner(bad_key: str, log_path: str):
    """Kills its own worker process on one case (a segfault stand-in), runs the others."""

    def runner(case: SweepCase) -> dict:
        with open(log_path, "a") as f:
            f.write(f"{case.key} {os.getpid()}\n")
        if case.key == bad_key:
            os._exit(13)
        return oscillator_runner(case)

    return runner


def executions(log_path: Path) -> list[tuple[str, int]]:
    if not log_path.exists():
        return []
    return [(k, int(p)) for k, p in (line.split() for line in log_path.read_text().splitlines())]


def small_spec(duration_s=0.5, **kw):
    return make_spec(
        ["torque", "position"],
        ["iso8608:B"],
        ["alpha=0.005:0.03:3", "epsilon=0.4,0.7"],
        duration_s=duration_s,
        **kw,
    )


def new_store(tmp_path, spec, name="sweep") -> tuple[ResultStore, list[SweepCase]]:
    cases = expand(spec)
    store = ResultStore(tmp_path / name)
    store.create_or_check(spec.describe(), len(cases))
    return store, cases


@pytest.fixture(autouse=True)
def _pickle_runners_by_value():
    # the workers need not import this test module: its runners travel by value
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


@pytest.fixture(scope="module")
def cluster():
    """One LocalCluster with 2 single-threaded worker processes for the module's engine tests."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    ) as lc:
        with distributed.Client(lc) as client:
            client.wait_for_workers(2, timeout=60)
            yield lc, client


# ------------------------------------------------------------------------------------------
# cases


def test_vary_grammar_grid_list_and_random_forms():
    g = parse_vary("alpha=0.005:0.03:6")
    assert (g.name, g.kind) == ("backlash_half_gap_rad", "grid")
    # linspace, normalised to 12 significant digits: no 0.015000000000000001
    assert g.values == (0.005, 0.01, 0.015, 0.02, 0.025, 0.03)
    assert parse_vary("epsilon=0.4,0.5,0.7").values == (0.4, 0.5, 0.7)
    r = parse_vary("sprung_mass_kg=~10%")
    assert (r.kind, r.relative, r.half_width) == ("around", True, pytest.approx(0.1))
    a = parse_vary("m_u=~2.5")
    assert (a.name, a.relative, a.half_width) == ("unsprung_mass_kg", False, 2.5)
    u = parse_vary("speed=5~20")
    assert (u.target, u.name, u.low, u.high) == ("road", "speed_m_s", 5.0, 20.0)


@pytest.mark.parametrize(
    "text, message",
    [
        ("alfa=0.01", "did you mean alpha"),
        ("alpha", "NAME=SPEC"),
        ("alpha=0.01:0.02:0", "COUNT"),
        ("alpha=0.01:x", "START:STOP:COUNT"),
        ("alpha=0.03~0.01", "LO <= HI"),
        ("alpha=nan", "finite"),
    ],
)
def test_bad_vary_is_one_clear_error(text, message):
    with pytest.raises(ConfigError, match=message):
        parse_vary(text)


def test_cartesian_product_size_and_key_is_documented_hash():
    spec = make_spec(
        ["torque", "position"],
        ["iso8608:B", "iso8608:C"],
        ["alpha=0.005:0.03:6", "epsilon=0.4,0.5,0.7"],
        duration_s=10,
    )
    cases = expand(spec)
    assert len(cases) == 2 * 2 * 6 * 3 == len({c.key for c in cases})
    c = cases[0]
    canonical = json.dumps(
        {
            "scheme": "torque",
            "road": "iso8608:B",
            "duration_s": 10.0,
            "seed": 0,
            "overrides": {"backlash_half_gap_rad": 0.005, "epsilon": 0.4},
        },
        sort_keys=True,
        separators=(",", ":"),
    )
    assert c.key == hashlib.sha256(canonical.encode()).hexdigest()[:16]
    # the order of --vary options does not change any key
    swapped = make_spec(
        ["torque", "position"],
        ["iso8608:B", "iso8608:C"],
        ["epsilon=0.4,0.5,0.7", "alpha=0.005:0.03:6"],
        duration_s=10,
    )
    assert {x.key for x in expand(swapped)} == {x.key for x in cases}


def test_monte_carlo_draws_are_seeded_paired_and_within_bounds():
    kw = dict(samples=5, duration_s=1)
    spec = make_spec(
        ["torque", "position"], ["iso8608:B"], ["alpha=0.01,0.02", "m_s=~10%"], seed=3, **kw
    )
    cases = expand(spec)
    assert len(cases) == 2 * 2 * 5
    masses = {(c.scheme, c.overrides_dict["backlash_half_gap_rad"]): [] for c in cases}
    for c in cases:
        m = c.overrides_dict["sprung_mass_kg"]
        assert 288.0 <= m <= 352.0  # 320 kg +- 10 %
        masses[(c.scheme, c.overrides_dict["backlash_half_gap_rad"])].append(m)
    # the same 5 draws for every scheme and grid point (paired comparison)
    assert len({tuple(v) for v in masses.values()}) == 1
    again = expand(
        make_spec(
            ["torque", "position"], ["iso8608:B"], ["alpha=0.01,0.02", "m_s=~10%"], seed=3, **kw
        )
    )
    assert [c.key for c in again] == [c.key for c in cases]
    other = expand(
        make_spec(
            ["torque", "position"], ["iso8608:B"], ["alpha=0.01,0.02", "m_s=~10%"], seed=4, **kw
        )
    )
    assert {c.key for c in other}.isdisjoint({c.key for c in cases})


def test_samples_with_grid_options_only_is_a_random_design():
    spec = make_spec(
        ["torque"],
        ["iso8608:B", "iso8608:C"],
        ["alpha=0.005:0.03:6", "eps=0.4,0.5,0.7"],
        samples=7,
        seed=1,
        duration_s=1,
    )
    cases = expand(spec)
    assert len(cases) == 7 * 2  # not 6 x 3 x 2
    alphas = [c.overrides_dict["backlash_half_gap_rad"] for c in cases]
    assert all(0.005 <= a <= 0.03 for a in alphas) and len(set(alphas)) == 7  # drawn in the range
    assert {c.overrides_dict["epsilon"] for c in cases} <= {0.4, 0.5, 0.7}  # drawn from the list


def test_spec_errors():
    with pytest.raises(ConfigError, match="needs --samples"):
        make_spec(["torque"], ["iso8608:B"], ["m_s=~10%"])
    with pytest.raises(ConfigError, match="unknown scheme"):
        make_spec(["torqe"], ["iso8608:B"], [])
    with pytest.raises(ConfigError, match="unknown ISO 8608 class"):
        make_spec(["torque"], ["iso8608:Q"], [])
    with pytest.raises(ConfigError, match="both --set and --vary"):
        make_spec(["torque"], ["iso8608:B"], ["alpha=0.01,0.02"], sets={"alpha": 0.01})


def test_varied_road_speed_goes_into_the_road_text():
    spec = make_spec(["torque"], ["iso8608:C"], ["speed=10,20"], duration_s=1)
    roads = [c.road for c in expand(spec)]
    assert roads == ["iso8608:C:speed_m_s=10.0", "iso8608:C:speed_m_s=20.0"]
    from analysis.roads import parse_road

    assert [parse_road(r).speed for r in roads] == [10.0, 20.0]


# ------------------------------------------------------------------------------------------
# store


def test_store_atomic_parts_resume_keys_and_consolidation(tmp_path):
    spec = small_spec()
    store, cases = new_store(tmp_path, spec)
    (store.parts / f".{cases[0].key}.ok.parquet.tmp-1-2").write_bytes(
        b"half a file"
    )  # a crash leftover
    rows = [execute_case(failing_runner, c) for c in cases]
    for row in rows:
        store.write(row)
    assert store.finished() == {r["case_key"]: r["status"] for r in rows}
    assert sorted(set(store.finished().values())) == ["error", "ok"]
    path = store.consolidate(csv=True)
    assert path.name == "results.parquet" and (store.dir / "results.csv").exists()
    assert not list(store.parts.glob("*.parquet"))  # merged parts are gone
    df = store.dataframe()
    assert len(df) == len(cases) and set(df["case_key"]) == {c.key for c in cases}
    assert store.finished() == {r["case_key"]: r["status"] for r in rows}
    # a retried error that now succeeds replaces its row
    bad = next(r for r in rows if r["status"] == "error")
    fixed = dict(bad, status="ok", error=None, rms_m=1.0, finished_at="9999-01-01T00:00:00.000000Z")
    store.write(fixed)
    assert store.finished()[bad["case_key"]] == "ok"
    row = store.dataframe().set_index("case_key").loc[bad["case_key"]]
    assert row["status"] == "ok" and row["rms_m"] == 1.0


def test_store_refuses_a_different_sweep(tmp_path):
    store, _ = new_store(tmp_path, small_spec())
    other = make_spec(["torque"], ["iso8608:B"], ["alpha=0.01,0.02"], duration_s=0.5)
    with pytest.raises(ConfigError, match="different sweep.*schemes"):
        store.create_or_check(other.describe(), 2)
    store.create_or_check(small_spec().describe(), 12)  # the same sweep: resume is fine


def test_store_keeps_rows_whose_metric_changes_type_and_locks_its_directory(tmp_path):
    store, cases = new_store(tmp_path, small_spec())
    store.write(dict(cases[0].row(), status="ok", error=None, note=1.5, finished_at="a"))
    store.write(dict(cases[1].row(), status="ok", error=None, note="n/a", finished_at="b"))
    df = store.dataframe().set_index("case_key")
    assert df.loc[cases[0].key, "note"] == "1.5" and df.loc[cases[1].key, "note"] == "n/a"
    with store.lock():
        with pytest.raises(
            ConfigError, match=f"in use by another pals sweep \\(pid {os.getpid()}\\)"
        ):
            run_sweep(cases, ResultStore(store.dir), oscillator_runner, serial=True)
    assert run_sweep(cases[:3], store, oscillator_runner, serial=True).ok == 1  # 2 were recorded


# ------------------------------------------------------------------------------------------
# engine on a real LocalCluster (2 worker processes)


def test_parallel_sweep_matches_serial_to_the_last_digit(cluster, tmp_path):
    lc, client = cluster
    spec = small_spec()
    par, cases = new_store(tmp_path, spec, "parallel")
    ser, _ = new_store(tmp_path, spec, "serial")
    s1 = run_sweep(cases, par, oscillator_runner, scheduler=lc.scheduler_address)
    s2 = run_sweep(cases, ser, oscillator_runner, serial=True)
    assert (s1.ok, s1.failed, s2.ok, s2.failed) == (len(cases), 0, len(cases), 0)
    assert s1.info.workers == 2 and s1.info.scheduler == lc.scheduler_address
    a = par.dataframe().set_index("case_key").sort_index()
    b = ser.dataframe().set_index("case_key").sort_index()
    assert len({w for w in a["worker"]}) == 2  # both workers ran cases
    for col in ("rms_m", "peak_m", "final.x_m", "backlash_half_gap_rad", "epsilon"):
        assert [x.hex() for x in a[col]] == [x.hex() for x in b[col]], col


def test_failing_case_is_recorded_and_the_others_finish(cluster, tmp_path):
    lc, _ = cluster
    store, cases = new_store(tmp_path, small_spec())
    summary = run_sweep(cases, store, failing_runner, scheduler=lc.scheduler_address)
    df = store.dataframe()
    bad = df[df["status"] == "error"]
    assert summary.failed == len(bad) == 2 * 3  # every epsilon = 0.7 case, both schemes
    assert summary.ok == len(cases) - len(bad)
    assert all(e.startswith("ValueError: diverged at epsilon 0.7") for e in bad["error"])
    assert bad["rms_m"].isna().all() and df[df["status"] == "ok"]["rms_m"].notna().all()


def test_killing_a_worker_mid_sweep_loses_no_result_and_the_sweep_completes(cluster, tmp_path):
    lc, client = cluster
    client.wait_for_workers(2, timeout=60)
    spec = make_spec(
        ["torque", "position"],
        ["iso8608:B"],
        ["alpha=0.005:0.03:4", "epsilon=0.4,0.7"],
        duration_s=0.2,
    )
    store, cases = new_store(tmp_path, spec)
    log_path = tmp_path / "runs.log"
    before_kill: dict = {}
    killed: list[int] = []

    def kill_one_worker(p: SweepProgress):
        if p.done == 3 and not killed:
            before_kill.update(store.dataframe().set_index("case_key")["finished_at"].to_dict())
            pids = client.run(os.getpid)
            victim = sorted(pids.values())[0]
            os.kill(victim, signal.SIGKILL)
            killed.append(victim)

    summary = run_sweep(
        cases,
        store,
        make_logging_runner(str(log_path), 0.15),
        client=client,
        on_progress=kill_one_worker,
    )
    df = store.dataframe()
    assert killed and summary.ok == len(cases) and summary.failed == 0, df[
        df.status != "ok"
    ].error.tolist()
    df = store.dataframe().set_index("case_key")
    assert set(df.index) == {c.key for c in cases} and (df["status"] == "ok").all()
    # every row written before the kill is still there, untouched, and its case never ran again
    assert len(before_kill) == 3
    for key, stamp in before_kill.items():
        assert df.loc[key, "finished_at"] == stamp
    runs = executions(log_path)
    counts = {k: sum(1 for x, _ in runs if x == k) for k in df.index}
    assert all(counts[k] == 1 for k in before_kill)
    assert all(n >= 1 for n in counts.values())
    # only cases in flight on the killed worker may have run twice
    assert all(any(p == killed[0] for x, p in runs if x == k) for k, n in counts.items() if n > 1)
    client.wait_for_workers(2, timeout=60)
    assert killed[0] not in client.run(os.getpid).values()  # the nanny replaced the dead worker


def test_resumed_sweep_runs_only_the_missing_cases(cluster, tmp_path):
    lc, _ = cluster
    store, cases = new_store(tmp_path, small_spec())
    log_path = tmp_path / "runs.log"
    runner = make_logging_runner(str(log_path), 0.05)

    def interrupt(p: SweepProgress):
        if p.done == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(cases, store, runner, scheduler=lc.scheduler_address, on_progress=interrupt)
    first = set(store.finished())
    assert len(first) == 5
    ran_first = {k for k, _ in executions(log_path)}
    log_path.unlink()
    summary = run_sweep(cases, store, runner, scheduler=lc.scheduler_address)
    assert summary.skipped == 5 and summary.ok == len(cases) - 5
    second = [k for k, _ in executions(log_path)]
    assert set(second) == {c.key for c in cases} - first
    assert len(second) == len(set(second))  # nothing ran twice in the resumed run
    assert first <= ran_first
    assert set(store.finished()) == {c.key for c in cases}
    # and a third run has nothing left to do
    log_path.unlink()
    third = run_sweep(cases, store, runner, scheduler=lc.scheduler_address)
    assert (third.skipped, third.ok, third.failed) == (len(cases), 0, 0) and not log_path.exists()


def test_a_case_that_kills_every_worker_is_recorded_as_failed(tmp_path):
    distributed = pytest.importorskip("distributed")
    import dask

    store, cases = new_store(tmp_path, small_spec(duration_s=0.1))
    bad = cases[1].key
    log_path = tmp_path / "runs.log"
    # allowed-failures 0: the first worker death of a task makes it a KilledWorker (default 3),
    # which also blames whatever else was queued on the dying worker
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as lc:
            summary = run_sweep(
                cases,
                store,
                make_crashing_runner(bad, str(log_path)),
                scheduler=lc.scheduler_address,
            )
    df = store.dataframe().set_index("case_key")
    assert summary.failed == 1 and summary.ok == len(cases) - 1
    assert df.loc[bad, "status"] == "error" and "KilledWorker" in df.loc[bad, "error"]
    assert "also when it ran alone" in df.loc[bad, "error"]
    runs = [k for k, _ in executions(log_path)]
    assert runs.count(bad) == 2  # once among the others, once alone


# ------------------------------------------------------------------------------------------
# the real runner: Drake diagram per worker, report metrics


def test_worker_reuses_its_diagram_and_equals_a_fresh_simulation_bit_for_bit(tmp_path, monkeypatch):
    pytest.importorskip("pydrake")
    monkeypatch.setenv("PALS_CACHE_DIR", str(tmp_path / "cache"))  # H-inf designs of this test
    from drake_systems import sweep_worker as W
    from drake_systems.simulate import run_simulation

    W.clear_cache()
    before = dict(W.STATS)
    # same parameters, two roads: one build, the second case swaps the road trajectory; then the
    # torque scheme (Python LeafSystem with discrete controller state) twice on one Diagram
    spec = make_spec(["passive"], ["harmonic", "iso8608:C"], ["alpha=0.015"], duration_s=0.4)
    torque = make_spec(["torque"], ["harmonic"], ["alpha=0.015"], duration_s=0.4)
    cases = expand(spec) + expand(torque) * 2
    results = [W.simulate_case(c, "drake") for c in cases]
    assert W.STATS["builds"] - before["builds"] == 2
    assert W.STATS["reuses"] - before["reuses"] == 2
    assert W.STATS["road_updates"] - before["road_updates"] == 1
    for case, got in zip(cases[1:3], results[1:3]):  # the reused ones
        fresh = run_simulation(W.config_of(case, "drake"))
        assert set(got.topics) == set(fresh.topics)
        for name, (t, v) in fresh.topics.items():
            assert np.array_equal(got.topics[name][0], t) and np.array_equal(
                got.topics[name][1], v
            ), name
    # two different roads really gave two different runs
    assert not np.array_equal(results[0].topics["/rig/road"][1], results[1].topics["/rig/road"][1])


def test_sweep_cli_end_to_end_with_the_real_runner(tmp_path):
    pytest.importorskip("pydrake")
    # (the default cache: the workers load the fast engine's compiled module from it)
    from click.testing import CliRunner

    from analysis.metrics import METRICS
    from drake_systems import sweep_worker as W
    from pals_cli.main import cli

    out = tmp_path / "wear"
    args = [
        "sweep",
        "--scheme",
        "passive,torque",
        "--road",
        "harmonic",
        "--vary",
        "alpha=0.01,0.02",
        "--duration",
        "0.5",
        "--workers",
        "2",
        "--out",
        str(out),
        "--csv",
    ]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    assert (
        "sweep: 4 cases, 0 already done, 4 to run on a local Dask cluster (2 workers" in res.stderr
    )
    assert "dask dashboard: http://" in res.stderr
    assert "progress: 4/4 done (4 this run), 0 failed, 0 remaining" in res.stderr
    assert "4 cases: 4 ok, 0 failed this run, 0 already done" in res.stdout
    store = ResultStore(out)
    df = store.dataframe()
    assert len(df) == 4 and (df["status"] == "ok").all() and (out / "results.csv").exists()
    assert set(METRICS) <= set(df.columns)
    assert (
        df["sprung_acceleration_rms_m_s2"].notna().all() and df["power_total_mean_W"].notna().all()
    )
    # a row from the cluster equals the same case run here, to rounding: in another process the
    # same arithmetic may round differently in the last bits (numpy's SIMD reductions, for one,
    # depend on memory alignment); seen: 1.1144770749847215 against ...7228 m/s^2, 1.2e-15
    # relative. 1e-9 relative is far above that and far below what any change of case or model
    # gives.
    case = next(
        c for c in expand(make_spec(["torque"], ["harmonic"], ["alpha=0.02"], duration_s=0.5))
    )
    here = W.run_case(case)
    row = df.set_index("case_key").loc[case.key]
    for k in METRICS:
        assert row[k] == pytest.approx(here[k], rel=1e-9, abs=0, nan_ok=True), k
    # the same command again: nothing left to run
    again = CliRunner().invoke(cli, args)
    assert (
        again.exit_code == 0 and "4 cases: 0 ok, 0 failed this run, 4 already done" in again.stdout
    )
    # figures: each metric against alpha, one line per scheme
    figs = CliRunner().invoke(
        cli,
        [
            "sweep",
            "plot",
            str(out),
            "--metric",
            "sprung_acceleration_rms_m_s2",
            "--metric",
            "power_motoring_peak_W",
        ],
    )
    assert figs.exit_code == 0, figs.output
    paths = [Path(p) for p in figs.stdout.split()]
    assert [p.name for p in paths] == [
        "sprung_acceleration_rms_m_s2__vs__backlash_half_gap_rad.png",
        "power_motoring_peak_W__vs__backlash_half_gap_rad.png",
    ]
    assert all(p.stat().st_size > 10_000 for p in paths)


def test_fast_runner_matches_the_drake_runner_on_one_compiled_module():
    """The default runner (fast engine) against the Drake runner (the Simulator at its default
    accuracy 1e-3, whose own error dominates: the tight comparison is tests/test_fast_engine.py)
    on cases of three parameter sets: the Table III metrics that are not sign-split within 2 %
    (the sign-split ones move by up to 25 % with the Simulator's accuracy); every case on one
    compiled module."""
    pytest.importorskip("pydrake")
    from drake_systems import fast_engine
    from drake_systems import sweep_worker as W

    spec = make_spec(
        ["passive", "torque"], ["harmonic"], ["alpha=0.008,0.012", "m_s=300"], duration_s=1.0
    )
    cases = expand(spec)
    assert len(cases) == 4
    modules = set()
    for case in cases:
        fast, drake = W.run_case(case), W.run_case_drake(case)
        modules.add(id(fast_engine.engine_module(W.config_of(case).parameters())[0]))
        for key in (
            "sprung_acceleration_rms_m_s2",
            "suspension_deflection_rms_mm",
            "power_total_mean_W",
            "power_motoring_peak_W",
        ):
            if np.isfinite(drake[key]) and abs(drake[key]) > 1e-9:
                assert fast[key] == pytest.approx(drake[key], rel=2e-2), (case.key, key)
    assert len(modules) == 1


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["--scheme", "torque", "--road", "iso8608:B", "--vary", "alpha=1:2", "--out", "X"],
            "START:STOP:COUNT",
        ),
        (
            ["--scheme", "torque", "--road", "iso8608:B", "--vary", "m_s=~10%", "--out", "X"],
            "needs --samples",
        ),
        (["--scheme", "torque", "--road", "iso8608:B"], "give --out DIR"),
        (["--road", "iso8608:B", "--out", "X"], "give --scheme"),
        (
            ["--scheme", "torque", "--road", "iso8608:B", "--out", "X", "--runner", "nope"],
            "MODULE:FUNCTION",
        ),
        (["--scheme", "torque", "--road", "iso8608:B", "--out", "X", "--window", "2:1"], "T0 < T1"),
    ],
)
def test_sweep_cli_bad_input_is_one_line_exit_2(tmp_path, args, message):
    from click.testing import CliRunner

    from pals_cli.main import cli

    args = [str(tmp_path / a) if a == "X" else a for a in args]
    res = CliRunner().invoke(cli, ["sweep", *args])
    assert res.exit_code == 2, res.output
    assert message in res.stderr and res.stderr.count("\n") == 1 and "Traceback" not in res.output


def test_sweep_cli_serial_with_a_custom_runner_and_a_different_sweep_refused(tmp_path, monkeypatch):
    from click.testing import CliRunner

    from pals_cli.main import cli

    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    out = str(tmp_path / "s")
    base = [
        "sweep",
        "--scheme",
        "torque",
        "--road",
        "iso8608:B",
        "--vary",
        "alpha=0.01,0.02",
        "--vary",
        "eps=0.5,0.7",
        "--duration",
        "0.2",
        "--out",
        out,
        "--serial",
        "--runner",
        "test_sweep:failing_runner",
    ]
    res = CliRunner().invoke(cli, base)
    assert res.exit_code == 0, res.output
    assert "4 cases: 2 ok, 2 failed this run" in res.stdout
    assert "ValueError: diverged at epsilon 0.7" in res.stderr
    longer = [("0.3" if a == "0.2" else a) for a in base]
    res = CliRunner().invoke(cli, longer)
    assert res.exit_code == 2 and "holds a different sweep (differs in duration_s)" in res.stderr


def test_report_parallel_gives_the_serial_report(cluster, tmp_path):
    lc, _ = cluster
    from click.testing import CliRunner

    from pals_cli.main import cli

    logs = []
    for name in ("day1.log", "day2.log"):
        (tmp_path / name).write_bytes(SAMPLE_LOG.read_bytes())
        logs.append(str(tmp_path / name))
    (tmp_path / "broken.log").write_text("this is not candump\n")
    args = [
        "report",
        *logs,
        str(tmp_path / "broken.log"),
        "--baseline",
        logs[0],
        "--json",
        "--window",
        "1:4",
    ]
    serial = CliRunner().invoke(cli, args)
    par = CliRunner().invoke(cli, args + ["--parallel", "--scheduler", lc.scheduler_address])
    assert serial.exit_code == par.exit_code == 0, par.output
    assert json.loads(par.stdout) == json.loads(serial.stdout)
    assert len(json.loads(par.stdout)["logs"]) == 2
    assert f"report: 4 logs on {lc.scheduler_address} (2 workers)" in par.stderr
    # the bad log is one error line in both
    err = lambda r: sorted(x for x in r.stderr.splitlines() if x.startswith("error:"))  # noqa: E731
    assert err(par) == err(serial) and len(err(par)) == 1 and "broken.log" in err(par)[0]
