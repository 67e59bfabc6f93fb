"""The compiled engine's source and the bridge's stepper on it.

:func:`stepper_source` translates the plant's Expressions (the derivatives, the bus of the
Diagram's "plant_signals" system, the SYNC measurements) at a symbolic view of the parameters
(:mod:`drake_systems.engine_params`) into one numba module with the road's cubic Hermite
interpolation (Drake's ``PiecewisePolynomial.CubicHermite`` of the same 1 ms samples, held
beyond its end) and an embedded Dormand-Prince 5(4) (scipy's RK45 pair and error norm), so one
call advances a whole period; every parameter is read from the vector ``q``.
:class:`CompiledRigStepper` is :class:`drake_systems.stepper.RigStepper`'s interface on that
module (the CAN bridge's drive node), tested against the Drake RigStepper at tight accuracy
(``tests/test_compiled_stepper.py``). Why a hand-written integrator: docs/fast-engine.md.
"""

from __future__ import annotations

import logging

import numpy as np

from analysis.errors import PalsError
from analysis.parameters import Parameters
from analysis.schema import MODE_TORQUE
from drake_systems.diagram import DEFAULT_MAX_STEP_S, bus_names
from drake_systems.engine_params import STAGE_ROWS, entry_point

log = logging.getLogger(__name__)

#: Relative and absolute tolerances of the embedded integrator (per state, in the state's SI
#: unit). rtol 1e-6 keeps the per-period error far below the bus quantization (schema scalings:
#: 1e-5 m of deflection, 1e-3 m/s^2) and below the Drake Simulator's default RK3 at 1e-3.
DEFAULT_RTOL = 1e-6
DEFAULT_ATOL = 1e-9
#: Road samples [s] (as ``add_road_source``'s default)
ROAD_DT_S = 1e-3
#: The bus signals a scheme's law samples at every SYNC (``measure`` of the generated module)
MEASURED = ("suspension_deflection_m", "sprung_acceleration_m_s2")

# The road and the integrator, appended to the plant's generated module: they call plant() as
# a module global (a jitted function passed as an argument would defeat numba's on-disk cache).
_ROAD_SOURCE = '''

@numba.njit(cache=True, fastmath=False, error_model="numpy")
def road_eval(t, dt, z, zd, r):
    """cubic Hermite through (z, zd) at knots k*dt; outside the knots' span it holds still
    (value at the nearest end, zero velocity), as Drake's PiecewisePolynomial does"""
    n = z.shape[0]
    t_end = (n - 1) * dt
    if t < 0.0:
        r[0] = z[0]
        r[1] = 0.0
        return
    if t > t_end:
        r[0] = z[n - 1]
        r[1] = 0.0
        return
    k = int(t / dt)
    if k > n - 2:
        k = n - 2
    s = (t - k * dt) / dt
    s2 = s * s
    s3 = s2 * s
    z0 = z[k]
    z1 = z[k + 1]
    m0 = zd[k] * dt
    m1 = zd[k + 1] * dt
    r[0] = ((2.0 * s3 - 3.0 * s2 + 1.0) * z0 + (s3 - 2.0 * s2 + s) * m0 + (3.0 * s2 - 2.0 * s3) * z1
            + (s3 - s2) * m1)
    r[1] = ((6.0 * s2 - 6.0 * s) * z0 + (3.0 * s2 - 4.0 * s + 1.0) * m0 + (6.0 * s - 6.0 * s2) * z1
            + (3.0 * s2 - 2.0 * s) * m1) / dt
'''

# Dormand-Prince 5(4) (Dormand & Prince 1980; scipy's RK45): stages 0-5, the 5th-order weights
# as stage 6 (f at the new point: FSAL), error weights b5 - b4, and the free 4th-order dense
# output (Shampine 1986; scipy's RK45.P): y(t + th h) = x + h sum_p (K^T P)[:, p] th^(p + 1)
_DP5_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_DP5_A = {
    1: {0: 1 / 5},
    2: {0: 3 / 40, 1: 9 / 40},
    3: {0: 44 / 45, 1: -56 / 15, 2: 32 / 9},
    4: {0: 19372 / 6561, 1: -25360 / 2187, 2: 64448 / 6561, 3: -212 / 729},
    5: {0: 9017 / 3168, 1: -355 / 33, 2: 46732 / 5247, 3: 49 / 176, 4: -5103 / 18656},
    6: {0: 35 / 384, 2: 500 / 1113, 3: 125 / 192, 4: -2187 / 6784, 5: 11 / 84},
}
_DP5_E = {
    0: 71 / 57600,
    2: -71 / 16695,
    3: 71 / 1920,
    4: -17253 / 339200,
    5: 22 / 525,
    6: -1 / 40,
}
_DP5_P = (
    {0: 1.0},
    {
        0: -8048581381 / 2820520608,
        2: 131558114200 / 32700410799,
        3: -1754552775 / 470086768,
        4: 127303824393 / 49829197408,
        5: -282668133 / 205662961,
        6: 40617522 / 29380423,
    },
    {
        0: 8663915743 / 2820520608,
        2: -68118460800 / 10900136933,
        3: 14199869525 / 1410260304,
        4: -318862633887 / 49829197408,
        5: 2019193451 / 616988883,
        6: -110615467 / 29380423,
    },
    {
        0: -12715105075 / 11282082432,
        2: 87487479700 / 32700410799,
        3: -10690763975 / 1880347072,
        4: 701980252875 / 199316789632,
        5: -1453857185 / 822651844,
        6: 69997945 / 29380423,
    },
)


def _combination(weights: dict) -> str:
    """sum_j w_j * k[j, i] as source text (the nonzero weights only, as exact float literals)."""
    return " + ".join(f"{float(w)!r} * k[{j}, i]" for j, w in sorted(weights.items()))


def pair_source(
    a: dict, c: tuple, e: dict, p: tuple, *, name: str, advance: str, dense: str
) -> str:
    """``dense`` and ``advance`` of an embedded 7-stage FSAL pair (``name``: its name in the
    docstring) with its tableau written out (nonzero weights only): ``a`` the stage rows, ``c``
    the nodes, ``e`` the error weights, ``p`` the dense output's 4 polynomial rows; the
    contract: :data:`_ADVANCE`'s docstring."""
    stages = []
    for s in range(1, 7):
        stages += [
            "        for i in range(n):",
            f"            xs[i] = x[i] + h * ({_combination(a[s])})",
            f"        ts = t + {float(c[s])!r} * h",
        ]
        if s < 6:  # stage 6 is at t + h, as stage 5: the same road
            stages.append("        road_eval(ts, road_dt, road_z, road_zd, r)")
        stages.append("        c[2] = a0 + slope * (ts - t0)")
        stages.append(f"        plant(xs, r, c, q, k[{s}], y)")
    coefficients = [f"                q{m} = {_combination(p[m])}" for m in range(4)]
    src = _DENSE.replace("{coefficients}", "\n".join(coefficients)) + _ADVANCE.replace(
        "{stages}", "\n".join(stages)
    ).replace("{e}", _combination(e))
    return src.replace("{pair}", name).replace("{advance}", advance).replace("{dense}", dense)


def integrator_source() -> str:
    """The generated module's road, ``dense_rows`` and ``advance``: the Dormand-Prince 5(4)
    pair above (:func:`pair_source`)."""
    return _ROAD_SOURCE + pair_source(
        _DP5_A,
        _DP5_C,
        _DP5_E,
        _DP5_P,
        name="Dormand-Prince 5(4)",
        advance="advance",
        dense="dense_rows",
    )


_DENSE = '''

@numba.njit(cache=True, fastmath=False, error_model="numpy")
def {dense}(x, xs, k, h, t, t_new, final, log_t, j, raw, row0):
    """The state at the log instants log_t[j], ... in the accepted step of size h from (t, x) to
    (t_new, xs) (every remaining one if ``final``) into raw[row0 + j, :n]: xs itself at the
    step's end, else the pair's free 4th-order dense output. Returns the next j."""
    n = x.shape[0]
    n_log = log_t.shape[0]
    while j < n_log and (final or log_t[j] <= t_new):
        th = (log_t[j] - t) / h
        row = row0 + j
        if log_t[j] >= t_new or th >= 1.0:
            for i in range(n):
                raw[row, i] = xs[i]
        else:
            for i in range(n):
{coefficients}
                raw[row, i] = x[i] + h * th * (q0 + th * (q1 + th * (q2 + th * q3)))
        j += 1
    return j
'''

_ADVANCE = '''

@numba.njit(cache=True, fastmath=False, error_model="numpy")
def {advance}(x, t, t_end, command, slope, q, road_dt, road_z, road_zd, h, rtol, atol, h_max, k, xs,
            y, r, c, stats, log_t, raw, row0, first):
    """{pair} from t to t_end; x is updated in place.

    The command is held, except its target LSS angle command[2], which ramps at ``slope``
    [rad/s] from its value at t (CSP interpolation; 0: held). Steps end at t_end and at the
    road's knots k * road_dt (its cubic pieces meet there with a jump in the second derivative;
    f carries over: FSAL). Error norm: scipy's RK45 one with rtol (n,) a relative tolerance per
    state, atol the absolute one. Log instants log_t (ascending, in (t, t_end]) end no steps:
    their states go to raw[row0 + j, :n] (``{dense}``). q: the parameter vector. k: (STAGE_ROWS,
    n) stage derivatives, xs: (n,) stage state (at the end of a step: the 5th-order solution),
    y: plant output scratch, r: road (2,), c: (3,) command of a stage, stats: [steps, rejected
    steps, derivative evaluations] (accumulated), first[0]: the first accepted step's size [s].
    Returns the step size to start the next call with, or -1.0 when the step size underflows.
    """
    n = x.shape[0]
    t0 = t
    a0 = command[2]
    c[0] = command[0]
    c[1] = command[1]
    c[2] = a0
    road_eval(t, road_dt, road_z, road_zd, r)
    plant(x, r, c, q, k[0], y)
    stats[2] += 1
    if h <= 0.0:
        h = 1e-4
    if h > h_max:
        h = h_max
    h_next = h
    accepted = False
    j = 0
    # the next knot after t (a knot within 1 ns of t or t_end counts as that instant)
    tiny = 1e-6 * road_dt
    knot = int((t + tiny) / road_dt) + 1
    while t < t_end:
        stop = t_end
        t_knot = knot * road_dt
        if t_knot < t_end - tiny:
            stop = t_knot
        last = False
        if t + h >= stop - 1e-15 * abs(stop):
            h_next = h
            h = stop - t
            last = True
{stages}
        stats[2] += 6
        err2 = 0.0
        for i in range(n):
            e = {e}
            sc = atol + rtol[i] * max(abs(x[i]), abs(xs[i]))
            err2 += (h * e / sc) ** 2
        err = (err2 / n) ** 0.5
        if err <= 1.0:
            final = last and stop == t_end
            t_new = stop if last else t + h
            if j < log_t.shape[0] and (final or log_t[j] <= t_new):
                j = {dense}(x, xs, k, h, t, t_new, final, log_t, j, raw, row0)
            if not accepted:
                accepted = True
                first[0] = h
            if last and not final:
                knot += 1
            t = t_new
            for i in range(n):
                x[i] = xs[i]
                k[0, i] = k[6, i]  # FSAL: f at the new point is the next step's first stage
            stats[0] += 1
            fac = 5.0 if err == 0.0 else min(5.0, max(0.2, 0.9 * err ** -0.2))
            if last:
                # a step truncated at a knot or t_end says little: go on with the step size
                # the error control had before the truncation (at most grown by fac)
                h = min(h_max, max(h_next, h * fac))
            else:
                h = min(h_max, h * fac)
        else:
            stats[1] += 1
            h = h * max(0.2, 0.9 * err ** -0.2)
            if h < 1e-12:
                return -1.0
    return h
'''


def symbolic_plant(view, with_kinematics: bool = False):
    """(state Variables, input Variables, ``PlantModel.evaluate`` with SYMBOLIC_OPS) of the
    plant at a :class:`engine_params.SymbolicParameters` view, the command an input: the wiring
    of ``dynamics.plant_expressions`` / ``plant_signal_expressions`` (inputs
    ``plant_system_input_names``, + ``ROAD_NAMES`` and ``KINEMATICS_OUTPUTS`` with
    ``with_kinematics``), whose check that the Expressions read states and inputs only would
    reject the parameter Variables."""
    import pydrake.symbolic as sym

    from drake_systems.dynamics import (
        DRIVE_COMMAND_NAMES,
        PLANT_STATE_NAMES,
        ROAD_NAMES,
        plant_coefficient_names,
        plant_model,
        plant_system_input_names,
    )
    from drake_systems.rig import KINEMATICS_OUTPUTS
    from drake_systems.symbolic_ops import SYMBOLIC_OPS

    head = plant_system_input_names(view, None)
    names = head + ((ROAD_NAMES + KINEMATICS_OUTPUTS) if with_kinematics else ())
    x = [sym.Variable(n) for n in PLANT_STATE_NAMES]
    u = [sym.Variable(n) for n in names]
    v = dict(zip(names, u))
    coef = {n: v[n] for n in plant_coefficient_names(view)}
    kin = (
        [v[n] for n in KINEMATICS_OUTPUTS]
        if with_kinematics
        else [0.0, coef["beta1_rad_per_rad"], 0.0, 0.0, 0.0]
    )
    road = [v[n] for n in ROAD_NAMES] if with_kinematics else [0.0, 0.0]
    cmd = [v[n] for n in DRIVE_COMMAND_NAMES]
    return x, u, plant_model(view).evaluate(x, road + cmd, SYMBOLIC_OPS, kin=kin, coef=coef)


_NJIT = '\n\n@numba.njit(cache=True, fastmath=False, error_model="numpy")\n'


def stepper_source(params: Parameters, extra=None) -> tuple[str, dict]:
    """(module source, layout) of the engine for ``params``' structure, its parameters read at
    run time from the vector ``q`` (:mod:`drake_systems.engine_params`): ``derive(q)``,
    ``plant(x, road, command, q, xdot, y)``, ``output(x, q, y)``, ``bus(x, road, command, q, y,
    out)`` (every ``bus_names()`` signal: the Diagram's "plant_signals" system with its input
    wiring folded in), ``road_eval`` and ``advance``. ``extra(view)``: more functions, a list
    of (``def`` line, Expressions, [(Variable, name)], targets), translated alike.

    layout: "n_state", "n_output", "n_work" (the size of ``y``: the output, then the loops'
    sums), "n_road", "n_command", "n_bus", "q_names" (the base values), "n_q"."""
    from drake_systems.compiled_plant import FAST_FUNCTIONS, TANH_SOURCE, Hoisted, translate
    from drake_systems.dynamics import DRIVE_COMMAND_NAMES, ROAD_NAMES, plant_system_input_names
    from drake_systems.engine_params import base_values, engine_matrices, symbolic_view
    from drake_systems.rig import KINEMATICS_OUTPUTS
    from drake_systems.symbolic_ops import SYMBOLIC_OPS, expression_vector, fold_constants

    view, model = symbolic_view(params)
    x, u, ev = symbolic_plant(view)
    dynamics = [fold_constants(e) for e in expression_vector(ev["derivatives"])]
    powers = [fold_constants(e) for e in expression_vector(model.rig.powers(x[1], SYMBOLIC_OPS))]
    output = list(expression_vector(list(x) + powers))
    names = list(bus_names())
    names[names.index("drive_rocker_torque_input_Nm")] = "rocker_torque_Nm"  # as add_bus
    xb, ub, evb = symbolic_plant(view, with_kinematics=True)
    values = dict(evb)
    values.update(zip(plant_system_input_names(view, None) + ROAD_NAMES + KINEMATICS_OUTPUTS, ub))
    signals = [fold_constants(values[n]) for n in names]
    extra_functions = extra(view) if extra is not None else []

    # the matrices are numbers of the parameter set, read from q (their sparsity is structure)
    matrices = engine_matrices(params)
    (d, y0, d_mask), (dk, yk, dk_mask) = matrices["kin"], matrices["kout"]
    n_x, n_out = len(x), len(output)
    n_pw = n_out - n_x
    # the matrices' power columns (the kinematics polynomials: dense) as loops over one block of
    # q each (numba's compile time grows with every statement, most with every array read); the
    # other entries (features, command pass-through) written out. Block names come first in q.
    kin_power = [i for i in range(d.shape[0]) if d_mask[i, n_x:n_out].all()]
    blocks = {"kin": (kin_power, n_x), "kout": (list(range(dk.shape[0])), 0)}
    for name, (rows, col0) in blocks.items():
        for i in rows:
            for j in range(col0, col0 + n_pw):
                view.variable(f"{name}:{i}:{j}")
    for name, (m, m0, mask) in matrices.items():
        rows, col0 = blocks[name]
        for i, j in zip(*np.nonzero(mask)):
            if not (i in rows and col0 <= j < col0 + n_pw):
                view.variable(f"{name}:{i}:{j}")
        for i in range(len(m0)):
            view.variable(f"{name}0:{i}")
    q_names = list(view.variables)
    index = {n: i for i, n in enumerate(q_names)}
    hoist = Hoisted([(v, index[n]) for n, v in view.variables.items()])
    available = base_values(params)
    missing = [n for n in q_names if n not in available]
    assert not missing, f"base values the run time cannot fill: {missing}"

    work = n_out  # y[n_out:]: the loops' results
    loops: dict[str, list[str]] = {}
    sums: dict[str, dict[int, str]] = {}
    for name, (rows, col0) in blocks.items():
        if not rows:
            loops[name], sums[name] = [], {}
            continue
        first = index[f"{name}:{rows[0]}:{col0}"]
        # power by power over all rows: independent sums (each in its own order, as one row's
        # loop would add it) where a row's loop is one dependent chain; ~12 % of a step's CPU
        loops[name] = [
            f"    for i in range({len(rows)}):",
            f"        y[{work} + i] = 0.0",
            f"    for j in range({n_pw}):",
            f"        p = y[{n_x} + j]",
            f"        for i in range({len(rows)}):",
            f"            y[{work} + i] += q[{first} + {n_pw} * i + j] * p",
        ]
        sums[name] = {i: f"y[{work + k}]" for k, i in enumerate(rows)}
        work += len(rows)

    def affine(name, m, m0, mask, inputs, targets):
        rows, col0 = blocks[name]
        lines = list(loops[name])
        for i, target in enumerate(targets):
            terms = [f"q[{index[f'{name}0:{i}']}]"] + ([sums[name][i]] if i in sums[name] else [])
            terms += [
                f"q[{index[f'{name}:{i}:{j}']}] * {inputs[j]}"
                for j in np.flatnonzero(mask[i])
                if not (i in rows and col0 <= j < col0 + n_pw)
            ]
            lines.append(f"    {target} = " + " + ".join(terms))
        return lines

    xnames = [f"x[{i}]" for i in range(n_x)]
    out_names = [f"y[{i}]" for i in range(n_out)]
    kin_in = (
        out_names
        + [f"road[{i}]" for i in range(len(ROAD_NAMES))]
        + [f"command[{i}]" for i in range(len(DRIVE_COMMAND_NAMES))]
    )
    unames = [f"u{i}" for i in range(d.shape[0])]
    knames = [f"kin{j}" for j in range(dk.shape[0])]
    out_lines = translate(output, list(zip(x, xnames)), out_names, hoist, FAST_FUNCTIONS)
    kin_lines = affine("kin", d, y0, d_mask, kin_in, unames)
    plant_lines = (
        out_lines
        + kin_lines
        + translate(
            dynamics,
            list(zip(x, xnames)) + list(zip(u, unames)),
            [f"xdot[{i}]" for i in range(n_x)],
            hoist,
            FAST_FUNCTIONS,
        )
    )
    kout_lines = affine("kout", dk, yk, dk_mask, out_names[n_x:], knames)
    bus_lines = out_lines + kin_lines + kout_lines
    x_b, u_b = xb, ub
    assert len(u_b) == len(unames) + len(ROAD_NAMES) + len(knames)
    sig_vars = list(zip(x_b, xnames)) + list(
        zip(u_b, unames + [f"road[{i}]" for i in range(len(ROAD_NAMES))] + knames)
    )
    bus_lines += translate(
        signals, sig_vars, [f"out[{i}]" for i in range(len(names))], hoist, FAST_FUNCTIONS
    )
    # what a scheme's law samples at every SYNC: the bus's deflection and sprung acceleration
    # alone (the whole bus compiles ~3x longer; the bridge's stepper compiles it when built)
    sampled = [names.index(n) for n in MEASURED]
    measure_lines = (
        out_lines
        + kin_lines
        + kout_lines
        + translate(
            [signals[i] for i in sampled], sig_vars, ["out[0]", "out[1]"], hoist, FAST_FUNCTIONS
        )
    )
    parts = [
        _NJIT + "def plant(x, road, command, q, xdot, y):\n" + "\n".join(plant_lines) + "\n",
        _NJIT + "def output(x, q, y):\n" + "\n".join(out_lines) + "\n",
        _NJIT + "def bus(x, road, command, q, y, out):\n" + "\n".join(bus_lines) + "\n",
        _NJIT + "def measure(x, road, command, q, y, out):\n" + "\n".join(measure_lines) + "\n",
    ]
    for header, exprs, variables, targets in extra_functions:
        parts.append(
            _NJIT
            + header
            + "\n"
            + "\n".join(translate(exprs, variables, targets, hoist, FAST_FUNCTIONS))
            + "\n"
        )
    src = (
        '"""Generated by drake_systems.compiled_stepper (do not edit): the pals plant, its bus'
        " and\n"
        'integrator, every parameter read from q."""\n'
        "import math\n\nimport numba\n"
        + hoist.source()
        + _NJIT
        + TANH_SOURCE
        + "".join(parts)
        + integrator_source()
    )
    layout = {
        "n_state": n_x,
        "n_output": n_out,
        "n_work": work,
        "n_road": len(ROAD_NAMES),
        "n_command": len(DRIVE_COMMAND_NAMES),
        "n_bus": len(names),
        "q_names": q_names,
        "n_q": hoist.n_q,
    }
    return src, layout


def stepper_engine(params: Parameters):
    """(module, layout, q): the engine of ``params``' structure
    (:func:`drake_systems.fast_engine.engine_module`: one compiled module per model structure,
    shared with ``pals simulate``) and ``params``' parameter vector."""
    from drake_systems.fast_engine import engine_module, parameter_vector

    module, layout = engine_module(params)
    return module, layout, parameter_vector(params, module, layout)


class _Bound:
    """The engine's ``bus`` and ``advance`` for one parameter set, with the signatures they had
    when the values were compiled in (no ``q``; ``y`` any scratch: the engine's own is used)."""

    def __init__(self, module, layout, q):
        self._m, self._q = module, q
        self._y = np.zeros(layout["n_work"])
        self._no_log = (np.zeros(0), np.zeros((0, layout["n_state"])), np.zeros(1))
        self.road_eval = module.road_eval

    def bus(self, x, road, command, y, out):
        self._m.bus(x, road, command, self._q, self._y, out)
        y[:] = self._y[: len(y)]

    def advance(
        self,
        x,
        t,
        t_end,
        command,
        slope,
        road_dt,
        road_z,
        road_zd,
        h,
        rtol,
        atol,
        h_max,
        k,
        xs,
        y,
        r,
        c,
        stats,
    ):
        return self._m.advance(
            x,
            t,
            t_end,
            command,
            slope,
            self._q,
            road_dt,
            road_z,
            road_zd,
            h,
            np.full(x.shape[0], float(rtol)),
            atol,
            h_max,
            k,
            xs,
            self._y,
            r,
            c,
            stats,
            self._no_log[0],
            self._no_log[1],
            0,
            self._no_log[2],
        )


def compiled_stepper_module(params: Parameters):
    """(engine functions bound to ``params``: ``bus``, ``advance``, ``road_eval``, layout)."""
    module, layout, q = stepper_engine(params)
    return _Bound(module, layout, q), layout


class CompiledRigStepper:
    """:class:`drake_systems.stepper.RigStepper`'s interface and equations, one numba call a step.

    ``road_spec``: a :class:`analysis.roads.RoadSpec` (sampled for ``duration_s`` + 0.1 s,
    held beyond) or None (flat road). ``step`` returns every bus signal at the new time.
    ``stats``: integrator steps, rejected steps and derivative evaluations so far.
    """

    plant_engine = "compiled"

    def __init__(
        self,
        params: Parameters,
        road_spec,
        duration_s: float = 600.0,
        rtol: float = DEFAULT_RTOL,
        atol: float = DEFAULT_ATOL,
        max_step_s: float = DEFAULT_MAX_STEP_S,
    ):
        from drake_systems.dynamics import plant_model

        self.params = params
        module, layout, self._q = stepper_engine(params)
        self._advance = entry_point(module.advance)
        self._bus_fn = entry_point(module.bus)
        self._road_eval = module.road_eval
        n_x, n_out = layout["n_state"], layout["n_work"]
        if road_spec is None:
            self._road_z = np.zeros(2)
            self._road_zd = np.zeros(2)
        else:
            from analysis.roads import road_profile

            _, z, zd = road_profile(road_spec, duration_s + 0.1, ROAD_DT_S)
            self._road_z = np.ascontiguousarray(z, dtype=float)
            self._road_zd = np.ascontiguousarray(zd, dtype=float)
        self.rtol, self.atol, self.max_step_s = float(rtol), float(atol), float(max_step_s)
        self._rtol_v = np.full(n_x, self.rtol)  # one rtol for every state
        self.bus_names = bus_names()
        self._x0 = np.ascontiguousarray(plant_model(params).equilibrium_state(), dtype=float)
        self._k = np.zeros((STAGE_ROWS, n_x))
        self._no_log_t, self._no_raw = np.zeros(0), np.zeros((0, n_x))
        self._first = np.zeros(1)  # the last step's first accepted step size [s]
        self._xs = np.zeros(n_x)
        self._y = np.zeros(n_out)
        self._r = np.zeros(2)
        self._out = np.zeros(layout["n_bus"])
        self._c = np.zeros(3)
        self.stats = np.zeros(3)
        self._warm_up(module)

    def _warm_up(self, module) -> None:
        """One step and the signals, then back to the start: numba compiles (or loads from its
        cache) ``advance`` and ``bus`` here rather than at the first SYNC of a run, where a cold
        cache's seconds of compiling would stall the drive; then their compiled entry points."""
        self.reset()
        self.step(ROAD_DT_S, MODE_TORQUE, 0.0, 0.0)
        self._advance = entry_point(module.advance)
        self._bus_fn = entry_point(module.bus)
        self.stats[:] = 0.0
        self.reset()

    @property
    def time_s(self) -> float:
        return self._t

    @property
    def state(self) -> np.ndarray:
        """The plant's state (``dynamics.PLANT_STATE_NAMES``), a copy."""
        return self._x.copy()

    def reset(self) -> None:
        """Back to t = 0 at static equilibrium, passive command (torque mode, zero target)."""
        self._t = 0.0
        self._x = self._x0.copy()
        self._h = 0.0
        self._first[0] = 0.0
        self._command = np.array([MODE_TORQUE, 0.0, 0.0])

    def signals(self) -> dict[str, float]:
        self._road_eval(self._t, ROAD_DT_S, self._road_z, self._road_zd, self._r)
        self._bus_fn(self._x, self._r, self._command, self._q, self._y, self._out)
        return dict(zip(self.bus_names, self._out.tolist()))

    def step(
        self, dt_s: float, mode: float, target_torque_Nm: float, target_lss_angle_rad: float
    ) -> dict[str, float]:
        """Hold the command for ``dt_s`` seconds; signals at the new time (bus names -> float)."""
        return self._advance_to(dt_s, mode, target_torque_Nm, target_lss_angle_rad, 0.0)

    def step_ramp(
        self,
        dt_s: float,
        mode: float,
        target_torque_Nm: float,
        from_lss_angle_rad: float,
        to_lss_angle_rad: float,
    ) -> dict[str, float]:
        """Like :meth:`step`, the target LSS angle ramping linearly from ``from_lss_angle_rad`` to
        ``to_lss_angle_rad`` [rad] over ``dt_s``: a CiA 402 drive's CSP interpolation between two
        SYNC targets, continuous (as ``drake_systems.controllers`` models it for ``pals
        simulate``), where :class:`RigStepper` needs held sub-steps."""
        slope = (to_lss_angle_rad - from_lss_angle_rad) / dt_s if dt_s > 0.0 else 0.0
        return self._advance_to(dt_s, mode, target_torque_Nm, from_lss_angle_rad, slope)

    def _advance_to(self, dt_s, mode, target_torque_Nm, target_lss_angle_rad, slope):
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        cmd = self._command
        cmd[0], cmd[1], cmd[2] = mode, target_torque_Nm, target_lss_angle_rad
        t_end = self._t + dt_s
        # a step is a SYNC period (a new command): start it with the previous one's first
        # accepted step size, as the fast engine's run_sync does
        h0 = self._first[0] if self._first[0] > 0.0 else self._h
        h = self._advance(
            self._x,
            self._t,
            t_end,
            cmd,
            float(slope),
            self._q,
            ROAD_DT_S,
            self._road_z,
            self._road_zd,
            h0,
            self._rtol_v,
            self.atol,
            self.max_step_s,
            self._k,
            self._xs,
            self._y,
            self._r,
            self._c,
            self.stats,
            self._no_log_t,
            self._no_raw,
            0,
            self._first,
        )
        if not h > 0.0 or not np.isfinite(self._x).all():
            raise PalsError(
                f"compiled plant: the integration failed between t = {self._t:.6f} s and "
                f"{t_end:.6f} s (step size underflow or a non-finite state)"
            )
        self._t, self._h = t_end, h
        cmd[2] = self._c[2]  # the command at the end of the step (the ramp's end value)
        return self.signals()
