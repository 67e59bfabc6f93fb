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
    sin=sym.sin, cos=sym.cos, sqrt=sym.sqrt, atan2=sym.atan2, tanh=sym.tanh,
    maximum=sym.max, minimum=sym.min, where=sym.if_then_else, abs=sym.abs,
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
        state=np.array([dummy]), input=np.array(inputs),
        dynamics=np.array([sym.Expression(0.0)]), output=expression_vector(outputs),
    )
