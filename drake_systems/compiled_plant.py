"""The Expression -> numba translator, and the Drake Simulator's compiled plant.

:func:`translate` turns pydrake.symbolic Expressions into straight-line Python statements
(``Expression.Unapply()``, each distinct sub-expression once; with :class:`Hoisted`, the
parameter-only ones go to a ``derive(q)`` run once a parameter set); kinds it does not know
raise :class:`UnsupportedExpression`. :func:`make_compiled_plant` is the Simulator's
``plant_engine="numba"``: :func:`drake_systems.dynamics.plant_expressions` and the kinematics
AffineSystem as one ``@numba.njit(cache=True)`` function behind a LeafSystem, its values
compiled in, written to ``$PALS_CACHE_DIR`` (default ``~/.cache/pals``) as ``plant_<hash>.py``
so numba's on-disk cache is reused. Measurements: docs/performance.md.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import logging
import os
import sys
from typing import Sequence

import numpy as np
import pydrake.symbolic as sym

from analysis.errors import PalsError
from analysis.parameters import Parameters
from drake_systems.engine_params import cache_dir, entry_point

log = logging.getLogger(__name__)

PLANT_ENGINES = ("symbolic", "numba")

_K = sym.ExpressionKind
_F = sym.FormulaKind
_UNARY = {
    _K.Abs: "abs",
    _K.Tanh: "math.tanh",
    _K.Sin: "math.sin",
    _K.Cos: "math.cos",
    _K.Sqrt: "math.sqrt",
    _K.Exp: "math.exp",
    _K.Log: "math.log",
    _K.Tan: "math.tan",
    _K.Sinh: "math.sinh",
    _K.Cosh: "math.cosh",
    _K.Asin: "math.asin",
    _K.Acos: "math.acos",
    _K.Atan: "math.atan",
}
# tanh from one exp: within 2.3e-16 of libm's tanh absolute (4.3e-16 relative for |x| > 0.5), odd
# and 0 at 0 exactly, +-1 where tanh rounds to +-1 (|x| > 20), where the smoothed frictions and
# the power-flow switch are saturated (no exp then): a replay costs ~26 % less than with
# math.tanh (docs/residual-speed.md, "A tanh from one exp"). A function named ``_tanh`` (its
# decorator the caller's), called by ``translate(..., functions=FAST_FUNCTIONS)``.
TANH_SOURCE = """def _tanh(x):
    if abs(x) > 20.0:
        return 1.0 if x > 0.0 else -1.0
    t = 1.0 - 2.0 / (math.exp(2.0 * abs(x)) + 1.0)
    return t if x >= 0.0 else -t
"""
#: ``translate``'s ``functions`` for code that defines :data:`TANH_SOURCE`
FAST_FUNCTIONS = {_K.Tanh: "_tanh"}

_RELATIONS = {_F.Eq: "==", _F.Neq: "!=", _F.Gt: ">", _F.Geq: ">=", _F.Lt: "<", _F.Leq: "<="}


class UnsupportedExpression(PalsError):
    """An Expression/Formula kind the numba translator does not translate."""


class _Translator:
    """Expressions -> straight-line Python statements, one temporary per distinct sub-expression.

    ``hoist`` (a :class:`Hoisted`): sub-expressions of parameter Variables only are not computed
    in the function but once per parameter set, in the generated ``derive(q)``, and read as
    ``q[k]``; a sum's or product's parameter-only terms or factors are gathered into one.
    ``functions``: the Python names of some unary kinds instead of ``math``'s."""

    def __init__(
        self, names: dict[int, str], hoist: "Hoisted | None" = None, functions=None
    ) -> None:
        self.names = names  # Variable id -> Python expression (e.g. "x[3]")
        self.hoist = hoist
        self.functions = {**_UNARY, **(functions or {})}
        self.lines: list[str] = []
        self._memo: dict[str, str] = {}

    def _emit(self, key: str, code: str) -> str:
        if key in self._memo:
            return self._memo[key]
        name = f"t{len(self._memo)}"
        self._memo[key] = name
        self.lines.append(f"    {name} = {code}")
        return name

    def _parameter_only(self, e) -> bool:
        return self.hoist is not None and self.hoist.covers(e)

    def expr(self, e) -> str:
        if isinstance(e, sym.Variable):
            e = sym.Expression(e)
        if not isinstance(e, sym.Expression):
            return repr(float(e))
        kind = e.get_kind()
        if kind == _K.Constant:
            return repr(float(e.Evaluate()))
        if kind == _K.Var:
            (var,) = e.GetVariables()
            if var.get_id() not in self.names:
                raise UnsupportedExpression(
                    f"variable {var.get_name()!r} is not a state or input of the plant"
                )
            return self.names[var.get_id()]
        if self._parameter_only(e):
            return self.hoist.expr(e)
        key = e.to_string()
        if key in self._memo:
            return self._memo[key]
        _, args = e.Unapply()
        if kind == _K.Add:  # c0 + sum of terms (Unapply: the constant, then the terms)
            c0 = float(args[0])
            terms = list(args[1:])
            fixed = [a for a in terms if self._parameter_only(a)]
            if fixed:  # c0 + the parameter-only terms: one value of derive()
                terms = [a for a in terms if not self._parameter_only(a)]
                parts = [self.hoist.expr(sum(fixed, sym.Expression(c0)))] + [
                    self.expr(a) for a in terms
                ]
            else:
                parts = ([repr(c0)] if c0 != 0.0 else []) + [self.expr(a) for a in terms]
            code = " + ".join(parts)
        elif kind == _K.Mul:  # c * prod of factors
            c = float(args[0])
            factors = list(args[1:])
            fixed = [a for a in factors if self._parameter_only(a)]
            if fixed:
                factors = [a for a in factors if not self._parameter_only(a)]
                prod = sym.Expression(c)
                for a in fixed:
                    prod = prod * a
                parts = [self.hoist.expr(prod)] + [self.expr(a) for a in factors]
            else:
                parts = ([repr(c)] if c != 1.0 else []) + [self.expr(a) for a in factors]
            code = " * ".join(parts)
        elif kind == _K.Div:
            code = f"{self.expr(args[0])} / {self.expr(args[1])}"
        elif kind == _K.Pow:
            base, exponent = args
            if isinstance(exponent, sym.Expression) and exponent.get_kind() == _K.Constant:
                n = float(exponent.Evaluate())
                b = self.expr(base)
                # std::pow(b, n) with small integer n: numba's b**n (same value to rounding)
                code = f"{b} ** {int(n)}" if n.is_integer() and abs(n) <= 16 else f"{b} ** {n!r}"
            else:
                code = f"{self.expr(base)} ** {self.expr(exponent)}"
        elif kind in self.functions:
            code = f"{self.functions[kind]}({self.expr(args[0])})"
        elif kind == _K.Atan2:
            code = f"math.atan2({self.expr(args[0])}, {self.expr(args[1])})"
        elif kind in (_K.Max, _K.Min):
            # Drake: max(a, b) = a < b ? b : a; Python max(a, b) = b if b > a else a: equal for
            # non-NaN operands (how a NaN propagates does not matter here: no plant value is NaN)
            a, b = self.expr(args[0]), self.expr(args[1])
            code = f"max({a}, {b})" if kind == _K.Max else f"min({a}, {b})"
        elif kind == _K.IfThenElse:
            cond, then, other = args
            c = self.formula(cond)
            # both branches are computed (as temporaries) before the choice, unlike Drake's
            # interpreter; error_model="numpy" makes a division by zero or a math domain error in
            # the branch not taken inf/nan (as in C++), not an exception, and the choice discards it
            code = f"{self.expr(then)} if {c} else {self.expr(other)}"
        else:
            raise UnsupportedExpression(
                f"expression kind {kind} is not supported by the numba plant "
                f"translator (in {key[:120]})"
            )
        return self._emit(key, code)

    def formula(self, f) -> str:
        kind = f.get_kind()
        if kind in _RELATIONS:
            lhs, rhs = f.Unapply()[1]
            return f"({self.expr(lhs)} {_RELATIONS[kind]} {self.expr(rhs)})"
        if kind in (_F.And, _F.Or):
            op = " and " if kind == _F.And else " or "
            return "(" + op.join(self.formula(a) for a in f.Unapply()[1]) + ")"
        if kind == _F.Not:
            return f"(not {self.formula(f.Unapply()[1][0])})"
        if kind == _F.True_:
            return "True"
        if kind == _F.False_:
            return "False"
        raise UnsupportedExpression(
            f"formula kind {kind} is not supported by the numba plant translator"
        )


class Hoisted:
    """The parameter-only values of a generated module: ``q[k]`` for k >= the base values,
    computed by one ``derive(q)`` function (:meth:`source`) from the base values ``q[i]``
    (``variables``: (Variable, base index))."""

    def __init__(self, variables: Sequence[tuple[object, int]]):
        self.ids = {v.get_id() for v, _ in variables}
        self.n_base = len(variables)
        self._tr = _Translator({v.get_id(): f"q[{i}]" for v, i in variables})
        self._next = self.n_base
        self._memo: dict[str, str] = {}

    def covers(self, e) -> bool:
        """Whether ``e`` reads parameter Variables only (and is not a constant)."""
        if not isinstance(e, sym.Expression):
            return False
        variables = e.GetVariables()
        return variables.size() > 0 and all(v.get_id() in self.ids for v in variables)

    def expr(self, e) -> str:
        if e.get_kind() == _K.Var:
            return self._tr.expr(e)
        key = e.to_string()
        if key not in self._memo:
            code = self._tr.expr(e)
            name = f"q[{self._next}]"
            self._next += 1
            self._tr.lines.append(f"    {name} = {code}")
            self._memo[key] = name
        return self._memo[key]

    @property
    def n_q(self) -> int:
        return self._next

    def source(self) -> str:
        """``derive(q)``, plain Python (once a parameter set: compiling it would cost more);
        q a float64 numpy array, so a division by zero is inf as in the compiled code."""
        return "\n\ndef derive(q):\n" + "\n".join(self._tr.lines or ["    pass"]) + "\n"


def translate(
    exprs: Sequence,
    variables: Sequence[tuple[object, str]],
    targets: Sequence[str],
    hoist: Hoisted | None = None,
    functions: dict | None = None,
) -> list[str]:
    """Statements assigning ``targets[i] = exprs[i]``; ``variables``: (Variable, Python name);
    ``hoist``: parameter Variables and where their parameter-only values go; ``functions``:
    ExpressionKind -> the Python name of the function to call for it (default ``math``'s)."""
    tr = _Translator({v.get_id(): name for v, name in variables}, hoist, functions)
    if hoist is not None:
        tr.names.update(hoist._tr.names)
    values = [tr.expr(e) for e in exprs]
    return tr.lines + [f"    {t} = {v}" for t, v in zip(targets, values)]


def affine_lines(
    d: np.ndarray, y0: np.ndarray, inputs: Sequence[str], targets: Sequence[str], entry=None
) -> list[str]:
    """targets = D @ inputs + y0, nonzero entries of D only (an AffineSystem's matrices). The
    numbers are written out, or with ``entry(i, j)`` / ``entry(i, None)`` (Python names of
    D[i, j] / y0[i], e.g. elements of a parameter vector) read at run time."""
    lines = []
    for row, (target, c0) in enumerate(zip(targets, y0)):
        if entry is None:
            terms = [f"{float(d[row, j])!r} * {inputs[j]}" for j in np.flatnonzero(d[row])]
            head = [repr(float(c0))] if c0 != 0.0 or not terms else []
        else:
            terms = [f"{entry(row, j)} * {inputs[j]}" for j in np.flatnonzero(d[row])]
            head = [entry(row, None)]
        lines.append(f"    {target} = " + " + ".join(head + terms))
    return lines


def plant_source(params: Parameters, command: Sequence[float] | None = None) -> tuple[str, dict]:
    """(module source, layout): the compiled plant for ``params`` (and a constant ``command``).

    layout: "n_state", "n_output", "n_road", "n_command" (0 with a constant command).
    """
    from drake_systems.dynamics import (
        DRIVE_COMMAND_NAMES,
        ROAD_NAMES,
        make_plant_systems,
        plant_expressions,
    )

    x, u, dynamics, output = plant_expressions(params, command)
    _, kinematics = make_plant_systems(params, command)  # the very matrices the Diagram uses
    d, y0 = np.asarray(kinematics.D()), np.asarray(kinematics.y0())
    n_x, n_out = len(x), len(output)
    n_cmd = len(DRIVE_COMMAND_NAMES) if command is None else 0
    xnames = [f"x[{i}]" for i in range(n_x)]
    out_names = [f"y[{i}]" for i in range(n_out)]
    lines = translate(output, list(zip(x, xnames)), out_names)
    output_body = "\n".join(lines)
    # kinematics input [output, road, command] (command only when it is not compiled in; the
    # AffineSystem's command columns exist in both cases)
    kin_in = (
        out_names
        + [f"road[{i}]" for i in range(len(ROAD_NAMES))]
        + [f"command[{i}]" for i in range(len(DRIVE_COMMAND_NAMES))]
    )
    if command is not None:
        assert not np.any(d[:, n_out + len(ROAD_NAMES) :]), (
            "a constant command must not feed the kinematics"
        )
    unames = [f"u{i}" for i in range(len(u))]
    lines += affine_lines(d, y0, kin_in, unames)
    lines += translate(
        dynamics, list(zip(x, xnames)) + list(zip(u, unames)), [f"xdot[{i}]" for i in range(n_x)]
    )
    body = "\n".join(lines)
    src = (
        '"""Generated by drake_systems.compiled_plant (do not edit): the pals plant derivatives\n'
        'and output [state, powers] with the kinematics AffineSystem folded in."""\n'
        "import math\n\nimport numba\n\n\n"
        '@numba.njit(cache=True, fastmath=False, error_model="numpy")\n'
        "def plant(x, road, command, xdot, y):\n"
        f"{body}\n\n\n"
        '@numba.njit(cache=True, fastmath=False, error_model="numpy")\n'
        "def output(x, y):\n"
        f"{output_body}\n"
    )
    return src, {"n_state": n_x, "n_output": n_out, "n_road": len(ROAD_NAMES), "n_command": n_cmd}


def load_generated(src: str, stem: str):
    """Import generated source ``src`` as a module, written to :func:`cache_dir` as
    ``<stem>_<hash>.py`` (the hash over the source), so numba's on-disk cache (``cache=True``,
    keyed by the file) is reused by every later run with the same source."""
    digest = hashlib.sha256(src.encode()).hexdigest()[:20]
    directory = cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{stem}_{digest}.py"
    if not path.is_file() or path.read_text() != src:
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(src)
        os.replace(tmp, path)  # atomic: concurrent runs never import half a file
    spec = importlib.util.spec_from_file_location(f"pals_{stem}_{digest}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # numba's cache loader imports the module by name
    spec.loader.exec_module(module)
    return module


@functools.lru_cache(maxsize=8)
def compiled_plant(params: Parameters, command: tuple[float, ...] | None = None):
    """(module with numba functions plant(x, road, command, xdot, y) and output(x, y), layout),
    written to and loaded from :func:`cache_dir` (``plant_<hash>.py``)."""
    src, layout = plant_source(params, command)
    module = load_generated(src, "plant")
    # compile now (or load numba's cache), not inside the first derivative evaluation
    n_x, n_out = layout["n_state"], layout["n_output"]
    # (C-contiguous float64 vectors: what CopyToVector and InputPort.Eval return)
    module.output(np.zeros(n_x), np.zeros(n_out))
    module.plant(
        np.zeros(n_x),
        np.zeros(layout["n_road"]),
        np.zeros(max(layout["n_command"], 1)),
        np.zeros(n_x),
        np.zeros(n_out),
    )
    log.debug("compiled plant %s", module.__file__)
    return module, layout


def make_compiled_plant(params: Parameters, command: Sequence[float] | None = None):
    """A LeafSystem "plant" like the SymbolicVectorSystem's, with the kinematics folded in.

    State: continuous, ``dynamics.PLANT_STATE_NAMES``. Inputs: 0 "road" [z_r m, zdot_r m/s],
    1 "command" (``DRIVE_COMMAND_NAMES``; absent with a constant ``command``). Output 0 "y0"
    [state, powers] (same name and layout as the SymbolicVectorSystem's), depends on the state
    only (no direct feedthrough). The derivatives depend on the state and the inputs.
    """
    from pydrake.systems.framework import BasicVector, LeafSystem

    module, layout = compiled_plant(
        params, None if command is None else tuple(float(c) for c in command)
    )
    n_x, n_out, n_cmd = layout["n_state"], layout["n_output"], layout["n_command"]
    fn, output_fn = entry_point(module.plant), entry_point(module.output)

    class CompiledPlant(LeafSystem):
        def __init__(self):
            LeafSystem.__init__(self)
            self.DeclareContinuousState(n_x)
            self._road = self.DeclareVectorInputPort("road", layout["n_road"])
            self._cmd = self.DeclareVectorInputPort("command", n_cmd) if n_cmd else None
            self._road_eval = self._road.Eval
            self._cmd_eval = self._cmd.Eval if self._cmd is not None else None
            # scratch arrays per system (Drake calls a system's callbacks one at a time)
            self._no_cmd, self._xdot, self._y = np.zeros(1), np.zeros(n_x), np.zeros(n_out)
            self.DeclareVectorOutputPort(
                "y0",
                BasicVector(n_out),
                self._calc_output,
                prerequisites_of_calc={self.xc_ticket()},
            )

        def DoCalcTimeDerivatives(self, context, derivatives):  # noqa: N802 (Drake's name)
            cmd = self._cmd_eval(context) if self._cmd_eval is not None else self._no_cmd
            fn(
                context.get_continuous_state_vector().CopyToVector(),
                self._road_eval(context),
                cmd,
                self._xdot,
                self._y,
            )
            derivatives.SetFromVector(self._xdot)

        def _calc_output(self, context, output):
            y = self._y
            output_fn(
                context.get_continuous_state_vector().CopyToVector(), y
            )  # state only: no feedthrough
            output.SetFromVector(y)

    system = CompiledPlant()
    system.set_name("plant")
    return system
