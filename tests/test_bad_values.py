"""Bad values get one line: every parameter's physical range, checked wherever parameters enter.

Each command that takes parameters (``--set``, ``--model``, ``--calibrated``, a ``--save-model``
file) refuses a value outside its range, a non-number, NaN or inf with one ``error:`` line that
names the parameter, its value and its range, exit code 2, before any simulation starts; a
duration whose logs cannot fit in memory or on disk is refused the same way. A property test
draws values and model files for every parameter and command and finds no traceback.
"""

import dataclasses
import json
import math
from pathlib import Path

import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from analysis.errors import ConfigError
from analysis.parameters import ParameterError, Parameters, Range, check_values
from analysis.schema import TOPICS
from drake_systems import simulate as sim
from pals_cli.main import cli

FILES = Path(__file__).parent / "files"
SHORT_LOG = (
    FILES / "rig_small.log"
)  # too short for a replay: `pals residual` stops after loading its model
NAMES = [f.name for f in dataclasses.fields(Parameters)]


def _invoke(args, env=None):
    return CliRunner().invoke(cli, [str(a) for a in args], env=env)


def _one_error_line(result):
    """Exit 2 and exactly one line of output, ``error: ...``, no traceback."""
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


@pytest.fixture(autouse=True)
def _keep_signal_handlers():
    """The bridge nodes install SIGINT/SIGTERM handlers before they check their --set values."""
    import signal

    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, handler in saved.items():
        signal.signal(s, handler)


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if a simulation, sweep, Table III run or bridge run starts."""

    def boom(*a, **k):
        raise AssertionError("work started despite a bad value")

    import can_bridge.run
    import pals_cli.sweep_runner
    import pals_cli.table3

    monkeypatch.setattr(sim, "run_simulation", boom)
    monkeypatch.setattr(pals_cli.sweep_runner, "run_sweep", boom)
    monkeypatch.setattr(pals_cli.table3, "run_table3", boom)
    monkeypatch.setattr(can_bridge.run, "run_bridge", boom)


# -- the ranges -----------------------------------------------------------------------------------


def test_every_default_lies_in_its_range_and_every_range_says_why():
    p = Parameters()
    for f in dataclasses.fields(Parameters):
        rng = f.metadata["range"]
        assert isinstance(rng, Range), f.name
        assert getattr(p, f.name) in rng, (f.name, getattr(p, f.name), str(rng))
        assert rng.low < rng.high and len(rng.reason) > 10, f.name
        # finite ends: a huge value (1e300 N/m) is refused, not integrated until it stalls
        assert math.isfinite(rng.low) and math.isfinite(rng.high), f.name


def test_ranges_follow_the_physics():
    r = Parameters.range_of
    # open at 0: a zero would divide (ZeroDivisionError in the model) or mean no body at all
    for name in (
        "sprung_mass_kg",
        "unsprung_mass_kg",
        "tyre_stiffness_N_per_m",
        "strut_stiffness_N_per_m",
        "gearbox_ratio",
        "gearbox_efficiency",
        "rocker_inertia_kgm2",
        "motor_side_inertia_kgm2",
        "lss_damping_Nms_per_rad",
        "epsilon",
        "q_inductance_H",
        "current_ti_s",
        "velocity_ti_s",
    ):
        assert 0.0 not in r(name) and 1e-9 in r(name), name
    # closed at 0: no damping, no friction, no backlash are physical
    for name in (
        "strut_damping_Ns_per_m",
        "tyre_damping_Ns_per_m",
        "rail_friction_N",
        "hss_friction_Nm",
        "plate_friction_coefficient",
        "backlash_half_gap_rad",
        "stator_resistance_ohm",
    ):
        assert 0.0 in r(name) and -1e-9 not in r(name), name
    assert 1.0 in r("gearbox_efficiency") and 1.0 + 1e-12 not in r("gearbox_efficiency")
    assert math.pi - 1e-9 in r("backlash_half_gap_rad") and math.pi not in r(
        "backlash_half_gap_rad"
    )
    assert -1.0 in r("strut_damping_asymmetry") and 1.0 in r("strut_damping_asymmetry")
    assert 1.0 + 1e-9 not in r("strut_damping_asymmetry")
    assert 0.0 not in r("control_rate_hz")


def test_range_text_and_membership():
    half_open = Range.parse("(0, 1]", "x")
    assert (half_open.low, half_open.high, half_open.low_closed, half_open.high_closed) == (
        0.0,
        1.0,
        False,
        True,
    )
    assert 1.0 in half_open and 0.0 not in half_open and str(half_open) == "(0, 1]"
    angle = Range.parse("(-pi/2, pi/2)", "x")
    assert angle.low == -math.pi / 2 and angle.high == math.pi / 2 and str(angle) == "(-pi/2, pi/2)"
    assert str(Range.parse("[0, pi)", "x")) == "[0, pi)"


def test_the_geometry_must_assemble():
    # K at (0.1322, 0.1030), E at r (cos th, sin th), r = 0.2617 m: the four-bar closes where
    # |K - E| lies in (|l_RC - l_PR|, l_RC + l_PR) = (0.0737, 0.2221) m. A pivot at y = -0.2 m is,
    # at the start of the travel th = -0.15 rad, hypot(0.4588, 0.1421) = 0.4803 m from E.
    with pytest.raises(
        ParameterError,
        match=r"do not assemble: \|K - E\| = 0\.4803 m at theta_LW = -0\.15 rad"
        r".*\(0\.0737, 0\.2221\) m",
    ):
        Parameters().with_overrides({"rocker_pivot_y_m": -0.2})
    # E at half the radius closes at equilibrium (|K - E| = 0.103 m) but not at th = 0.23 rad of the
    # travel the model covers: hypot(0.1322 - 0.12741, 0.1030 - 0.02983) = 0.07333 m < 0.0737 m
    # (the rocker angle would be NaN there and the simulation would stall).
    with pytest.raises(ParameterError, match=r"\|K - E\| = 0\.07333 m at theta_LW = 0\.23 rad"):
        Parameters().with_overrides({"strut_mount_radius_m": 0.13085})
    Parameters().with_overrides({"strut_mount_radius_m": 0.2})  # closes over the whole travel
    with pytest.raises(
        ParameterError, match=r"wishbone_angle_eq_rad = 1\.4 rad: its travel 1\.25\.\.1\.65 rad"
    ):
        Parameters().with_overrides({"wishbone_angle_eq_rad": 1.4})
    # G below E: the strut lengthens as the wheel rises, it cannot carry the body in compression
    with pytest.raises(ParameterError, match="does not compress"):
        Parameters().with_overrides({"strut_top_z_m": -0.3})
    with pytest.raises(
        ParameterError, match="current_limit_peak_A = 5 A is below current_limit_continuous_A"
    ):
        Parameters().with_overrides({"current_limit_peak_A": 5.0})


def test_check_values_names_the_source_parameter_value_and_range():
    with pytest.raises(
        ParameterError, match=r"^--set: gearbox_efficiency = 1\.5 is outside its range \(0, 1\]"
    ):
        check_values({"gearbox_efficiency": 1.5}, "--set")
    with pytest.raises(ParameterError, match=r"epsilon = 'x' is not a number"):
        check_values({"epsilon": "x"})
    with pytest.raises(ParameterError, match=r"epsilon = True is not a number"):
        check_values({"epsilon": True})
    with pytest.raises(ParameterError, match=r"is not finite \(its range is \(0, 10000\]\)"):
        check_values({"sprung_mass_kg": 10**400})
    with pytest.raises(KeyError, match="unknown parameter 'warp_factor'"):
        check_values({"warp_factor": 1.0})
    assert check_values({"epsilon": 1, "backlash_half_gap_rad": 0}) == {
        "epsilon": 1.0,
        "backlash_half_gap_rad": 0.0,
    }


def test_pals_model_shows_every_range():
    result = _invoke(["model", "--json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.output)["parameters"]
    assert set(rows) == set(NAMES)
    for name, row in rows.items():
        assert row["range"] == str(Parameters.range_of(name)) and row["range_reason"], name
    assert rows["gearbox_efficiency"]["range"] == "(0, 1]"
    text = _invoke(["model"]).output
    assert "gearbox_efficiency" in text and "range (0, 1]" in text


def test_no_backlash_is_inside_the_range_and_works():
    """alpha = 0 closes the range [0, pi): the controller summary's A/alpha is then infinite and
    the dead zone's describing function 1 (a shaft without gap), not a ZeroDivisionError; JSON
    has no infinity, so the document says null there."""
    result = _invoke(["model", "--controller", "--json", "--set", "backlash_half_gap_rad=0"])
    assert result.exit_code == 0, result.output
    eps = json.loads(result.output)["epsilon"]
    assert eps["a_over_alpha_interval"] == [None, None]
    assert eps["describing_function_interval"] == [1.0, 1.0]


# -- the reported cases -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--set", "gearbox_ratio=0"], "gearbox_ratio = 0 is outside its range (0, 1000]"),
        (
            ["--scheme", "torque", "--set", "control_rate_hz=0"],
            "control_rate_hz = 0 Hz is outside its range [1, 8000]",
        ),
        (
            ["--set", "tyre_stiffness_N_per_m=-1"],
            "tyre_stiffness_N_per_m = -1 N/m is outside its range (0, 1e+08]",
        ),
        (
            ["--set", "backlash_half_gap_rad=-0.01"],
            "backlash_half_gap_rad = -0.01 rad is outside its range [0, pi)",
        ),
        (
            ["--set", "gearbox_efficiency=1.5"],
            "gearbox_efficiency = 1.5 is outside its range (0, 1]",
        ),
        (["--set", "epsilon=nan"], "epsilon = nan is not finite (its range is (0, 1])"),
        (["--set", "sprung_mass_kg=-inf"], "sprung_mass_kg = -inf is not finite"),
        (["--set", "sprung_mass_kg=heavy"], "'heavy' is not a number"),
    ],
)
def test_simulate_refuses_a_bad_value_before_it_runs(args, needle, tmp_path, no_work):
    line = _one_error_line(
        _invoke(["simulate", *args, "--duration", "0.05", "--out", tmp_path / "x.mcap"])
    )
    assert needle in line, line


def test_simulate_refuses_a_model_file_with_a_negative_mass(tmp_path, no_work):
    model = tmp_path / "m.json"
    model.write_text(json.dumps({"sprung_mass_kg": -5}))
    line = _one_error_line(_invoke(["simulate", "--model", model, "--out", tmp_path / "x.mcap"]))
    assert f"{model}: sprung_mass_kg = -5 kg is outside its range (0, 10000]" in line


def _save_model_file(path: Path, **parameters) -> Path:
    """A file in the form `pals residual --save-model` writes
    (drake_systems.identify.save_model_file)."""
    path.write_text(json.dumps({"parameters": parameters, "sensors": {}}))
    return path


def test_a_save_model_file_out_of_range_is_refused_by_every_reader(tmp_path, no_work):
    bad = _save_model_file(tmp_path / "found.json", rail_friction_N=-20.0)
    needle = f"{bad}: rail_friction_N = -20 N is outside its range [0, 10000]"
    for args in (
        ["simulate", "--model", bad, "--out", tmp_path / "x.mcap"],
        ["table3", "--calibrated", bad],
        ["residual", SHORT_LOG, "--model", bad],
    ):
        assert needle in _one_error_line(_invoke(args)), args


def test_calibrated_file_and_set_are_checked_together(tmp_path, no_work):
    ok = _save_model_file(tmp_path / "m.json", current_limit_continuous_A=7.0)
    line = _one_error_line(
        _invoke(["table3", "--calibrated", ok, "--set", "current_limit_peak_A=6.5"])
    )
    assert "current_limit_peak_A = 6.5 A is below current_limit_continuous_A = 7 A" in line


@pytest.mark.parametrize(
    "args",
    [
        [
            "sweep",
            "--scheme",
            "passive",
            "--road",
            "harmonic",
            "--set",
            "gearbox_efficiency=1.5",
            "--out",
            "OUT",
        ],
        # a grid value outside the range (alpha is backlash_half_gap_rad)
        [
            "sweep",
            "--scheme",
            "passive",
            "--road",
            "harmonic",
            "--vary",
            "alpha=-0.01:0.02:4",
            "--out",
            "OUT",
        ],
        # random draws +-50 N around a zero friction reach below zero
        [
            "sweep",
            "--scheme",
            "passive",
            "--road",
            "harmonic",
            "--vary",
            "f_rail=~50",
            "--samples",
            "20",
            "--out",
            "OUT",
        ],
        ["table3", "--set", "epsilon=0"],
        ["bridge", "run", "--scheme", "torque", "--set", "gearbox_ratio=-40", "--out", "OUT"],
        [
            "bridge",
            "controller",
            "--scheme",
            "position",
            "--set",
            "epsilon=2",
            "--interface",
            "virtual",
        ],
        ["bridge", "drive", "--set", "lss_damping_Nms_per_rad=0", "--interface", "virtual"],
        ["model", "--set", "unsprung_mass_kg=0"],
    ],
)
def test_every_command_refuses_out_of_range_values(args, tmp_path, no_work):
    line = _one_error_line(_invoke([tmp_path / "out" if a == "OUT" else a for a in args]))
    assert "is outside its range" in line, line
    assert not (tmp_path / "out").exists()


# -- durations ------------------------------------------------------------------------------------


def test_run_size_counts_every_logged_value():
    values_per_sample = sum(len(t.signals) for t in TOPICS) + len(
        TOPICS
    )  # signals and a time stamp each
    memory, disk = sim.run_size_bytes(2.0, 1e-3)
    assert memory == pytest.approx(2001 * values_per_sample * sim.MEMORY_BYTES_PER_VALUE)
    assert disk == pytest.approx(2001 * values_per_sample * sim.DISK_BYTES_PER_VALUE)


def test_a_real_simulate_file_is_within_the_disk_estimate(tmp_path):
    out = tmp_path / "x.mcap"
    result = _invoke(["simulate", "--scheme", "torque", "--duration", "0.5", "--out", out])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size < sim.run_size_bytes(0.5)[1]


def test_check_room_against_memory_and_disk(tmp_path, monkeypatch):
    monkeypatch.setattr(sim, "available_memory_bytes", lambda: 4e9)
    monkeypatch.setattr(sim, "free_disk_bytes", lambda path: 1e9)
    sim.check_room("--duration 10 s", 3.9e9, 0.9e9, tmp_path)  # fits
    with pytest.raises(
        ConfigError,
        match=(
            r"^--duration 10 s: the run would need about 5 GB of memory \(4 GB available\); "
            r"shorten it$"
        ),
    ):
        sim.check_room("--duration 10 s", 5e9, 0.5e9, tmp_path)
    with pytest.raises(ConfigError, match=r"about 2 TB on disk at .* \(1 GB free\)"):
        sim.check_room("--duration 10 s", 1e9, 2e12, tmp_path)


def test_free_disk_is_read_at_the_nearest_existing_directory(tmp_path):
    import shutil

    assert sim.free_disk_bytes(tmp_path / "not" / "yet" / "x.mcap") == pytest.approx(
        shutil.disk_usage(tmp_path).free, rel=0.01
    )


@pytest.mark.parametrize(
    "args",
    [
        ["simulate", "--road", "bump", "--duration", "1e9", "--out", "OUT.mcap"],
        ["sweep", "--scheme", "passive", "--road", "bump", "--duration", "1e9", "--out", "OUT"],
        ["bridge", "run", "--scheme", "torque", "--duration", "1e9", "--out", "OUT"],
    ],
)
def test_a_duration_that_cannot_fit_is_one_line(args, tmp_path, no_work):
    # 1e9 s at 1 kHz: 1e12 samples, petabytes; a bus log of 2e11 SYNC cycles: hundreds of TB
    line = _one_error_line(
        _invoke([str(tmp_path / "out") + a[3:] if a.startswith("OUT") else a for a in args])
    )
    assert line.startswith("error: --duration 1e+09 s") and "the run would need about" in line, line
    assert " PB " in line or " TB " in line, line
    assert not list(tmp_path.iterdir())


# -- shell completion -----------------------------------------------------------------------------


def _complete(words: str, shell: str = "bash"):
    env = {
        "_PALS_COMPLETE": f"{shell}_complete",
        "COMP_WORDS": words,
        "COMP_CWORD": str(len(words.split(" ")) - 1),
    }
    result = CliRunner().invoke(cli, [], env=env, prog_name="pals")
    assert result.exit_code == 0, result.output
    return result.output


def test_shell_completion_of_scheme_and_road():
    assert _complete("pals simulate --scheme ").splitlines() == [
        "plain,passive",
        "plain,torque",
        "plain,position",
    ]
    assert _complete("pals simulate --scheme po").splitlines() == ["plain,position"]
    roads = [line.split(",", 1)[1] for line in _complete("pals simulate --road ").splitlines()]
    assert roads == ["harmonic", "bump", "sweep"] + [f"iso8608:{c}" for c in "ABCDEFGH"]
    assert _complete("pals simulate --road iso8608:C").splitlines() == ["plain,iso8608:C"]
    assert "position" in _complete("pals simulate --scheme p", shell="zsh")


def test_shell_completion_of_sweep_lists():
    assert _complete("pals sweep --scheme torque,p").splitlines() == [
        "plain,torque,passive",
        "plain,torque,position",
    ]
    assert "plain,harmonic,iso8608:B" in _complete("pals sweep --road harmonic,iso").splitlines()


def test_the_completion_scheme_names_are_the_diagrams():
    from drake_systems import diagram

    schemes = diagram.load_schemes()
    assert set(_complete("pals simulate --scheme ").replace("plain,", "").split()) == set(schemes)


# -- property test: no value and no file gives a traceback ---------------------------------------


def _in_range(name: str):
    """Values inside the range near the default (a factor 0.5..2, the closed ends): cheap to run."""
    rng, default = Parameters.range_of(name), getattr(Parameters(), name)
    candidates = [
        default * 0.5,
        default * 2.0,
        default + 0.1 * (rng.high - rng.low) if math.isfinite(rng.high) else default,
    ]
    ends = [e for e, closed in ((rng.low, rng.low_closed), (rng.high, rng.high_closed)) if closed]
    return st.sampled_from([v for v in candidates + ends if v in rng] or [default])


def _out_of_range(name: str):
    rng = Parameters.range_of(name)
    below = st.floats(
        max_value=rng.low, allow_nan=False, allow_infinity=False, exclude_max=rng.low_closed
    )
    above = st.floats(
        min_value=rng.high, allow_nan=False, allow_infinity=False, exclude_min=rng.high_closed
    )
    # a sweep keeps 12 significant digits: 10000.000000000002 is its 10000, inside (0, 1e4]
    return st.one_of(below, above).filter(
        lambda v: min(abs(v - rng.low), abs(v - rng.high)) > 1e-9 * max(1.0, abs(v))
    )


_NOT_NUMBERS = st.one_of(
    st.just(math.nan), st.just(math.inf), st.just(-math.inf), st.just(1e308 * 10)
)
_TEXT = st.text(alphabet=st.characters(blacklist_categories=("Cs", "Cc")), min_size=0, max_size=12)


def _not_a_number(text: str) -> bool:
    try:
        return not math.isfinite(float(text))
    except ValueError:
        return True


@st.composite
def _set_item(draw):
    """A ``--set NAME=VALUE`` text no command may accept: out of range, not finite, not a number,
    or not a parameter's name."""
    name = draw(st.sampled_from(NAMES))
    kind = draw(st.sampled_from(["out", "out", "bad", "text", "name"]))
    if kind == "out":
        return f"{name}={draw(_out_of_range(name))!r}"
    if kind == "bad":
        return f"{name}={draw(_NOT_NUMBERS)!r}"
    if kind == "text":
        return f"{name}={draw(_TEXT.filter(_not_a_number))}"
    return f"{draw(_TEXT)}={draw(st.floats())!r}"


COMMANDS = {
    "simulate": lambda tmp: ["simulate", "--duration", "0.01", "--out", tmp / "x.mcap"],
    "sweep": lambda tmp: [
        "sweep",
        "--scheme",
        "torque",
        "--road",
        "harmonic",
        "--duration",
        "0.01",
        "--dry-run",
    ],
    "table3": lambda tmp: ["table3", "--quick", "--cases", "harmonic:passive"],
    "bridge": lambda tmp: [
        "bridge",
        "run",
        "--scheme",
        "torque",
        "--duration",
        "0.01",
        "--out",
        tmp / "bus",
    ],
    "model": lambda tmp: ["model", "--json"],
}
_settings = settings(
    max_examples=40, deadline=None, suppress_health_check=list(HealthCheck), database=None
)


@_settings
@given(command=st.sampled_from(sorted(COMMANDS)), item=_set_item())
def test_property_bad_set_values_never_trace_back(command, item, tmp_path_factory):
    """Out of range, NaN, inf, overflow, text, unknown names: one error line, before any work."""
    text = item
    tmp = tmp_path_factory.mktemp("p")
    with pytest.MonkeyPatch.context() as mp:

        def boom(*a, **k):
            raise AssertionError("work started despite a bad value")

        import can_bridge.run
        import pals_cli.sweep_runner
        import pals_cli.table3

        for target in (sim, pals_cli.sweep_runner, pals_cli.table3, can_bridge.run):
            for attr in ("run_simulation", "run_sweep", "run_table3", "run_bridge"):
                if hasattr(target, attr):
                    mp.setattr(target, attr, boom)
        _one_error_line(_invoke([*COMMANDS[command](tmp), "--set", text]))


@settings(_settings, max_examples=12)
@given(
    scheme=st.sampled_from(["passive", "torque", "position"]),
    values=st.dictionaries(st.sampled_from(NAMES), st.none(), min_size=1, max_size=4).flatmap(
        lambda d: st.fixed_dictionaries({n: _in_range(n) for n in d})
    ),
)
def test_property_in_range_values_simulate_or_give_one_line(scheme, values, tmp_path_factory):
    """Values inside their ranges run (a 10 ms simulation) or, where together they make no
    consistent rig, stop with one error line: exit 0 or 2, never a traceback."""
    out = tmp_path_factory.mktemp("s") / "x.mcap"
    sets = [a for n, v in values.items() for a in ("--set", f"{n}={v!r}")]
    result = _invoke(
        [
            "simulate",
            "--scheme",
            scheme,
            "--engine",
            "symbolic",
            "--duration",
            "0.01",
            "--out",
            out,
            *sets,
        ]
    )
    if result.exit_code == 0:
        assert out.exists()
    else:
        _one_error_line(result)


class _Reached(Exception):
    """Raised by a stand-in for the long run of a command: its parameters were accepted."""


def _reached(*a, **k):
    raise _Reached


DRY_COMMANDS = {
    # each validates the values, then stops cheaply: the sweep lists its cases, Table III reaches
    # its run (a stand-in), the controller node synthesizes its H-inf law and fails to open its bus
    "model": (["model", "--json"], None),
    "sweep": (["sweep", "--scheme", "torque,position", "--road", "harmonic", "--dry-run"], None),
    "table3": (["table3", "--quick"], None),
    "bridge": (
        ["bridge", "controller", "--scheme", "position", "--interface", "nosuch"],
        "unknown CAN interface",
    ),
}


@settings(_settings, max_examples=16)
@given(
    command=st.sampled_from(sorted(DRY_COMMANDS)),
    values=st.dictionaries(st.sampled_from(NAMES), st.none(), min_size=1, max_size=4).flatmap(
        lambda d: st.fixed_dictionaries({n: _in_range(n) for n in d})
    ),
)
def test_property_in_range_values_pass_every_command_s_checks(command, values):
    """Values inside their ranges pass every command's checks (or, inconsistent together, give
    one error line): `pals model` computes its equivalents, the sweep lists its cases, the
    controller synthesizes its law for them; never a traceback."""
    import pals_cli.table3

    args, stop = DRY_COMMANDS[command]
    sets = [a for n, v in values.items() for a in ("--set", f"{n}={v!r}")]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pals_cli.table3, "run_table3", _reached)
        result = _invoke([*args, *sets])
    if isinstance(result.exception, _Reached):
        assert command == "table3"
    elif result.exit_code != 0:
        line = _one_error_line(result)
        assert stop is None or stop in line or "--set" in line, line
    else:
        assert command in ("model", "sweep"), result.output


def _model_documents():
    value = st.one_of(
        st.floats(),
        st.integers(),
        _TEXT,
        st.booleans(),
        st.none(),
        st.lists(st.floats(), max_size=2),
    )
    row = st.one_of(
        value, st.fixed_dictionaries({"value": value}), st.dictionaries(_TEXT, value, max_size=2)
    )
    params = st.dictionaries(st.one_of(st.sampled_from(NAMES), _TEXT), row, max_size=4)
    doc = st.one_of(
        params,
        st.fixed_dictionaries({"parameters": st.one_of(params, value)}),
        st.fixed_dictionaries(
            {"parameters": params, "sensors": st.dictionaries(_TEXT, value, max_size=2)}
        ),
        st.lists(value, max_size=3),
        value,
    )
    as_json = doc.map(lambda d: json.dumps(d, allow_nan=True))
    broken = st.one_of(
        _TEXT,
        as_json.map(lambda t: t[: max(0, len(t) - 1)]),
        st.binary(max_size=16).map(lambda b: b.decode("latin-1")),
        st.just("[" * 100000),
    )
    return st.one_of(as_json, broken)


MODEL_COMMANDS = {
    "simulate": lambda tmp, m: [
        "simulate",
        "--engine",
        "symbolic",
        "--duration",
        "0.01",
        "--out",
        tmp / "x.mcap",
        "--model",
        m,
    ],
    "table3": lambda tmp, m: [
        "table3",
        "--quick",
        "--cases",
        "harmonic:passive",
        "--calibrated",
        m,
    ],
    "residual": lambda tmp, m: ["residual", SHORT_LOG, "--model", m],
}


@_settings
@given(command=st.sampled_from(sorted(MODEL_COMMANDS)), text=_model_documents())
def test_property_model_files_never_trace_back(command, text, tmp_path_factory):
    """Random parameter files (bad JSON, wrong types, unknown names, bad values): one error line,
    or, for a file that is a valid model, the command goes on: simulate runs 10 ms, table3
    reaches its run (a stand-in here), residual stops at its too-short log after reading it."""
    import pals_cli.table3

    tmp = tmp_path_factory.mktemp("m")
    model = tmp / "model.json"
    model.write_text(text, encoding="utf-8", errors="surrogateescape")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pals_cli.table3, "run_table3", _reached)
        result = _invoke(MODEL_COMMANDS[command](tmp, model))
    if isinstance(result.exception, _Reached):
        assert command == "table3"
    elif result.exit_code != 0:
        _one_error_line(result)
    else:
        assert command == "simulate" and (tmp / "x.mcap").exists(), result.output


# -- logs recorded with values outside today's ranges still report --------------------------------


def test_a_log_recording_parameters_outside_their_ranges_still_reports(tmp_path):
    """A simulate file whose metadata records gearbox_efficiency = 1.5 (made before the ranges,
    or edited): its signals are good data, so `pals report` reads them with the declared
    model's parameters and says why, instead of refusing the log."""
    import numpy as np

    from analysis.roads import parse_road
    from analysis.schema import BODY, ROAD
    from pals_cli.simulate import write_result

    cfg = sim.SimulationConfig(road=parse_road("harmonic"), duration_s=2.0)
    t = np.round(np.arange(0.0, 2.0005, 1e-3), 9)
    acc = np.sin(2 * np.pi * 2.0 * t)  # 1 m/s^2 amplitude: RMS 1/sqrt(2)
    topics = {
        BODY.name: (t, np.column_stack([0.01 * acc, 0.1 * acc, acc])),
        ROAD.name: (t, np.column_stack([0.01 * acc, 0.1 * acc])),
    }
    md = sim.build_metadata(cfg, Parameters())
    md["parameters"] = json.dumps({**Parameters().as_dict(), "gearbox_efficiency": 1.5})
    simulated = sim.SimulationResult(topics=topics, metadata=md, config=cfg)
    path = write_result(simulated, tmp_path / "old.mcap")
    result = CliRunner().invoke(cli, ["report", str(path), "--json"])
    assert result.exit_code == 0, result.output
    assert (
        "recorded parameters are not used (gearbox_efficiency = 1.5 is outside its range (0, 1]"
        in result.stderr
    )
    found = []

    def walk(node):
        if isinstance(node, dict):
            found.extend(v for k, v in node.items() if k == "sprung_acceleration_rms_m_s2")
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(json.loads(result.stdout))
    assert found and found[0] == pytest.approx(1 / math.sqrt(2), rel=1e-3)  # RMS of a unit sine


def test_a_missing_choice_and_an_unknown_set_name_are_one_line_each():
    """click lists a missing option's choices one per line: pals prints them on the error's
    line; the parameter check's own "--set:" is not repeated."""
    result = _invoke(["bridge", "run", "--interface", "virtual", "--out", "x"])
    _one_error_line(result)
    assert "Choose from: torque, position" in result.output
    result = _invoke(["model", "--set", "warp_factor=1"])
    _one_error_line(result)
    assert result.output.strip() == (
        "error: --set: unknown parameter 'warp_factor' (see `pals model` for the names)"
    )
