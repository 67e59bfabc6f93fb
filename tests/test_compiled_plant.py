"""The numba plant engine (drake_systems.compiled_plant) against the plant SymbolicVectorSystem.

Unit checks without a Simulator (derivatives and outputs at random states and inputs), a
translator error for an unsupported Expression kind, and short runs of both engines.
"""

import numpy as np
import pytest

pytest.importorskip("pydrake")
pytest.importorskip("numba")

import pydrake.symbolic as sym  # noqa: E402

from analysis.parameters import Parameters  # noqa: E402
from analysis.roads import parse_road  # noqa: E402
from drake_systems.compiled_plant import UnsupportedExpression, make_compiled_plant, translate  # noqa: E402
from drake_systems.diagram import DEFAULT_ACCURACY, PASSIVE_COMMAND, build_diagram, simulate  # noqa: E402
from drake_systems.dynamics import make_plant_systems, plant_model  # noqa: E402

PARAMS = Parameters()


def _random_cases(n, rng):
    x_eq = plant_model(PARAMS).equilibrium_state()
    # around equilibrium: +-10 mm / +-0.03 rad rig, the key anywhere across and beyond the gap,
    # drive states (currents, filters, LSS angle/rate) O(1): every clamp/backlash branch is hit
    scale = np.array([0.01, 0.03, 0.3, 1.0, 0.01] + [1.0] * (len(x_eq) - 5))
    for _ in range(n):
        x = x_eq + scale * rng.standard_normal(len(x_eq))
        road = np.array([0.01, 0.3]) * rng.standard_normal(2)
        command = np.array(
            [
                float(rng.choice([1, 4, 8, 10])),
                2.0 * rng.standard_normal(),
                0.05 * rng.standard_normal(),
            ]
        )
        yield x, road, command


def _symbolic(plant, kin, x, road, command):
    ctx = plant.CreateDefaultContext()
    ctx.SetContinuousState(x)
    y = plant.get_output_port().Eval(ctx)
    u = np.asarray(kin.D()) @ np.concatenate([y, road, command]) + np.asarray(kin.y0())
    plant.get_input_port().FixValue(ctx, u)
    return plant.EvalTimeDerivatives(ctx).CopyToVector(), np.asarray(y)


def _compiled(plant, x, road, command):
    ctx = plant.CreateDefaultContext()
    ctx.SetContinuousState(x)
    plant.get_input_port(0).FixValue(ctx, road)
    if plant.num_input_ports() > 1:
        plant.get_input_port(1).FixValue(ctx, command)
    return plant.EvalTimeDerivatives(ctx).CopyToVector(), np.asarray(
        plant.get_output_port().Eval(ctx)
    )


@pytest.mark.parametrize(
    "command", [PASSIVE_COMMAND, None], ids=["constant-command", "command-input"]
)
def test_derivatives_and_outputs_equal_symbolic(command):
    plant, kin = make_plant_systems(PARAMS, command)
    compiled = make_compiled_plant(PARAMS, command)
    assert compiled.num_input_ports() == (1 if command is not None else 2)
    assert compiled.get_output_port().size() == plant.get_output_port().size()
    assert compiled.num_continuous_states() == plant.num_continuous_states()
    # no direct feedthrough: the log Multiplexer and the loop rely on it
    assert not compiled.HasAnyDirectFeedthrough()
    rng = np.random.default_rng(7)
    for x, road, cmd in _random_cases(40, rng):
        cmd = np.asarray(PASSIVE_COMMAND) if command is not None else cmd
        d_sym, y_sym = _symbolic(plant, kin, x, road, cmd)
        d_num, y_num = _compiled(compiled, x, road, cmd)
        np.testing.assert_allclose(y_num, y_sym, rtol=1e-12, atol=0)
        np.testing.assert_allclose(d_num, d_sym, rtol=1e-12, atol=1e-12 * np.max(np.abs(d_sym)))


def test_derivatives_depend_on_the_inputs():
    """Changing the road (an input, not cached away) changes the derivatives."""
    compiled = make_compiled_plant(PARAMS, PASSIVE_COMMAND)
    ctx = compiled.CreateDefaultContext()
    ctx.SetContinuousState(plant_model(PARAMS).equilibrium_state())
    compiled.get_input_port(0).FixValue(ctx, [0.0, 0.0])
    a = compiled.EvalTimeDerivatives(ctx).CopyToVector().copy()
    compiled.get_input_port(0).FixValue(ctx, [0.01, 0.0])
    b = compiled.EvalTimeDerivatives(ctx).CopyToVector()
    assert not np.allclose(a, b)


def test_unsupported_expression_kind_is_an_error():
    v = sym.Variable("v")
    with pytest.raises(UnsupportedExpression, match="not supported"):
        translate([sym.ceil(v) + 1.0], [(v, "x[0]")], ["out"])
    with pytest.raises(UnsupportedExpression, match="not a state or input"):
        translate([sym.Variable("w") * 2.0], [(v, "x[0]")], ["out"])
    lines = translate(
        [sym.if_then_else(v > 1.0, sym.max(v, 2.0), sym.tanh(v)) * 3.0], [(v, "x[0]")], ["out"]
    )
    ns = {}
    exec("import math\ndef f(x):\n" + "\n".join(lines) + "\n    return out\n", ns)
    for value in (0.5, 1.5, 3.0):
        expected = 3.0 * (max(value, 2.0) if value > 1.0 else np.tanh(value))
        assert ns["f"]([value]) == pytest.approx(expected, rel=1e-15)


@pytest.mark.parametrize("scheme", ["passive", "torque"])
def test_short_runs_of_both_engines_agree(scheme):
    road = parse_road("harmonic")
    out = {}
    for engine in ("symbolic", "numba"):
        built = build_diagram(PARAMS, road, scheme=scheme, duration_s=0.5, plant_engine=engine)
        out[engine] = simulate(built, 0.5)
    for topic, (t, v) in out["symbolic"].items():
        t2, v2 = out["numba"][topic]
        np.testing.assert_array_equal(t, t2)
        span = np.ptp(v, axis=0) + 1e-12
        # same equations, same integrator and step control: they differ by rounding only, which
        # the backlash impacts amplify (~2e-5 of a signal's span measured); bound: the
        # integrator's target accuracy
        assert np.max(np.abs(v2 - v) / span) < DEFAULT_ACCURACY, topic


def test_unknown_engine():
    with pytest.raises(ValueError, match="unknown plant engine"):
        build_diagram(PARAMS, parse_road("harmonic"), duration_s=0.1, plant_engine="jax")


def test_cli_engine_option(tmp_path):
    from click.testing import CliRunner

    from pals_cli.main import cli

    out = tmp_path / "n.mcap"
    result = CliRunner().invoke(
        cli, ["simulate", "--engine", "numba", "--duration", "0.2", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 0 and "wrote" in result.output
    bad = CliRunner().invoke(
        cli, ["simulate", "--engine", "jax", "--duration", "0.2", "--out", str(out)]
    )
    assert bad.exit_code == 2 and "Traceback" not in bad.output


def test_default_engine_per_scheme():
    from pydrake.systems.primitives import SymbolicVectorSystem

    from drake_systems import diagram

    road = parse_road("harmonic")
    passive = build_diagram(PARAMS, road, duration_s=0.1).systems["plant"]
    torque = build_diagram(PARAMS, road, scheme="torque", duration_s=0.1).systems["plant"]
    assert isinstance(passive, SymbolicVectorSystem) == (diagram.PASSIVE_PLANT_ENGINE == "symbolic")
    assert isinstance(torque, SymbolicVectorSystem) == (diagram.DEFAULT_PLANT_ENGINE == "symbolic")


def test_default_falls_back_to_symbolic_when_numba_plant_cannot_build(
    tmp_path, monkeypatch, caplog
):
    from pydrake.systems.primitives import SymbolicVectorSystem

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("PALS_CACHE_DIR", str(blocker / "cache"))  # cannot be made: a file's child
    params = PARAMS.with_overrides({"sprung_mass_kg": 321.5})  # not in compiled_plant's lru cache
    road = parse_road("harmonic")
    with caplog.at_level("WARNING"):
        built = build_diagram(params, road, duration_s=0.1)
    assert (
        isinstance(built.systems["plant"], SymbolicVectorSystem)
        and built.plant_engine == "symbolic"
    )
    assert any("numba plant unavailable" in r.getMessage() for r in caplog.records)
    with pytest.raises(OSError):  # asked for explicitly, the failure is not hidden
        build_diagram(params, road, duration_s=0.1, plant_engine="numba")


def test_branch_not_taken_may_divide_by_zero():
    """Both branches are computed: a division by zero in the one not taken must not raise."""
    v = sym.Variable("v")
    lines = translate(
        [sym.if_then_else(v > 0.0, 1.0 / v, sym.Expression(-1.0))], [(v, "x[0]")], ["y[0]"]
    )
    src = "import numba\n@numba.njit(error_model='numpy')\ndef f(x, y):\n" + "\n".join(lines) + "\n"
    ns = {}
    exec(src, ns)
    y = np.zeros(1)
    ns["f"](np.array([0.0]), y)
    assert y[0] == -1.0
    ns["f"](np.array([4.0]), y)
    assert y[0] == 0.25
