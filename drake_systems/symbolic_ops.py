"""``pydrake.symbolic`` counterpart of :data:`drake_systems.geometry.NUMPY_OPS`.

The model equations (``rig.py``, ``shaft.py``, ``drive.py``) are written once against an ``ops``
namespace; with ``SYMBOLIC_OPS`` they build the Expressions of the C++-evaluated
``SymbolicVectorSystem``s, with ``NUMPY_OPS`` the very same functions are plain numpy (scipy
reference model, tests). Both namespaces have the same members:
sin, cos, sqrt, atan2, tanh, maximum, minimum, where, abs.
"""

from __future__ import annotations

from types import SimpleNamespace

import pydrake.symbolic as sym

SYMBOLIC_OPS = SimpleNamespace(
    sin=sym.sin,
    cos=sym.cos,
    sqrt=sym.sqrt,
    atan2=sym.atan2,
    tanh=sym.tanh,
    maximum=sym.max,
    minimum=sym.min,
    where=sym.if_then_else,
    abs=sym.abs,
)


def clip(x, lo, hi, ops):
    """min(max(x, lo), hi) with either ops namespace (lo <= hi assumed)."""
    return ops.minimum(ops.maximum(x, lo), hi)


def as_expression(value) -> sym.Expression:
    """An Expression from an Expression, Variable, or number (ops results may be any of them)."""
    if isinstance(value, sym.Expression):
        return value
    if isinstance(value, sym.Variable):
        return sym.Expression(value)
    return sym.Expression(float(value))


def expression_vector(values):
    import numpy as np

    return np.array([as_expression(v) for v in values], dtype=object)


def stateless_system(inputs, outputs):
    """A feedthrough-only SymbolicVectorSystem ``outputs(inputs)``.

    Drake 1.51's SymbolicVectorSystem without state aborts in DoCalcTimeDerivatives when it sits in
    a Diagram with continuous state (DRAKE_DEMAND dynamics_.size() > 0), so it gets one constant
    dummy state with zero derivative that no output uses.
    """
    import numpy as np
    from pydrake.systems.primitives import SymbolicVectorSystem

    dummy = sym.Variable("unused_state")
    return SymbolicVectorSystem(
        state=np.array([dummy]),
        input=np.array(inputs),
        dynamics=np.array([sym.Expression(0.0)]),
        output=expression_vector(outputs),
    )


def fold_constants(e):
    """``e`` rebuilt so that Drake's Expression interpreter spends no ``pow`` on a constant factor.

    ``Expression::Evaluate`` of a product c * b1^e1 * ... calls ``std::pow`` once per factor,
    even for exponent 1 (drake/common/symbolic/expression/expression_cell.cc,
    ExpressionMul::Evaluate), while a sum c0 + sum(c_i * t_i) multiplies its coefficients for
    free. So c * (sum) becomes the sum with its coefficients scaled, (sum) / c likewise, and
    c * (n / d) becomes (c n) / d. Mathematically the same Expression; the values differ by
    rounding only (distributing a factor). A lone c * e with nothing to absorb c (a variable, a
    function) becomes e / (1/c): a division, no pow.
    """
    e = as_expression(e)
    kind = e.get_kind()
    K = sym.ExpressionKind
    if kind in (K.Constant, K.Var):
        return e
    fn, args = e.Unapply()
    if kind == K.Add:
        return _sum(float(args[0]), [_fold_term(a) for a in args[1:]])
    if kind == K.Mul:
        c = float(args[0])
        factors = [fold_constants(a) for a in args[1:]]
        if len(factors) == 1 and c != 1.0:
            return _scaled(c, factors[0])
        out = sym.Expression(c)
        for f in factors:
            out = out * f
        return out
    if kind == K.Div:
        num, den = fold_constants(args[0]), fold_constants(args[1])
        if den.get_kind() == K.Constant and num.get_kind() in (K.Add, K.Mul, K.Div):
            return _scaled(1.0 / den.Evaluate(), num)
        return num / den
    if kind == K.IfThenElse:
        cond, a, b = args
        return sym.if_then_else(_fold_formula(cond), fold_constants(a), fold_constants(b))
    return fn(*[fold_constants(a) if isinstance(a, sym.Expression) else a for a in args])


def _fold_term(t):
    """A term of a sum: its constant coefficient stays a (free) coefficient of the sum."""
    if t.get_kind() == sym.ExpressionKind.Mul:
        _, args = t.Unapply()
        if len(args) == 2:
            return float(args[0]) * fold_constants(args[1])
    return fold_constants(t)


def _sum(constant: float, terms):
    out = sym.Expression(constant)
    for t in terms:
        out = out + t
    return out


def _scaled(c: float, e):
    """c * e without a product cell where ``e`` is a sum, a quotient or a product."""
    K = sym.ExpressionKind
    kind = e.get_kind()
    if kind == K.Add:
        _, args = e.Unapply()
        return _sum(
            c * float(args[0]),
            [_scaled(c, t) if t.get_kind() == K.Mul else c * t for t in args[1:]],
        )
    if kind == K.Mul:  # c * (c2 * factors): one product with constant c * c2
        _, args = e.Unapply()
        out = sym.Expression(c * float(args[0]))
        for f in args[1:]:
            out = out * f
        return out
    if kind == K.Div:
        num, den = e.Unapply()[1]
        if num.get_kind() in (K.Add, K.Mul, K.Div):
            return _scaled(c, num) / den
        return (c * num) / den
    if kind == K.IfThenElse:
        cond, a, b = e.Unapply()[1]
        return sym.if_then_else(cond, _scaled(c, a), _scaled(c, b))
    if kind in (K.Max, K.Min) and c != 0.0:
        a, b = e.Unapply()[1]
        # c max(a, b) = max(c a, c b) for c > 0, min(...) for c < 0
        keep = (kind == K.Max) == (c > 0.0)
        return (sym.max if keep else sym.min)(_scaled(c, a), _scaled(c, b))
    if kind == K.Constant:
        return sym.Expression(c * e.Evaluate())
    if c == 0.0:
        return sym.Expression(0.0)
    # a lone product c * e costs a pow(); a quotient by a constant does not
    return e / (1.0 / c)


def _fold_formula(f):
    fn, args = f.Unapply()
    if all(isinstance(a, sym.Expression) for a in args):
        return fn(*[fold_constants(a) for a in args])
    return f
