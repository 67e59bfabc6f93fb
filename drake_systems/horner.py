"""Many polynomials in one argument, evaluated 4 at a time: a numba intrinsic for generated code.

``horner(n_rows, n_cols)`` is an intrinsic ``(C, x) -> tuple of n_cols floats``: column j of the
C-contiguous float64 matrix ``C`` [n_rows, n_cols] holds the coefficients of 1, x, .., x^(n_rows-1)
of polynomial j, evaluated by Horner's rule with fused multiply-adds on vectors of 4 columns
(``llvm.fma.v4f64``). Each lane is the scalar ``c = c * x + C[i, j]`` contracted to an FMA, so the
values are those of the scalar loop bit for bit; LLVM does not vectorize that loop by itself.
``n_cols`` must be a multiple of 4 (pad ``C`` with zero columns).
"""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

LANES = 4

_INTRINSICS: dict[tuple[int, int], object] = {}


def horner(n_rows: int, n_cols: int):
    """The intrinsic for ``C`` of shape [n_rows, n_cols] (one per shape, made once a process)."""
    key = (int(n_rows), int(n_cols))
    if key in _INTRINSICS:
        return _INTRINSICS[key]
    if n_rows < 1 or n_cols < LANES or n_cols % LANES:
        raise ValueError(f"C of {n_rows} x {n_cols}: n_cols must be a multiple of {LANES}")

    @intrinsic
    def polynomials(typingctx, C, x):
        sig = types.UniTuple(types.float64, n_cols)(C, x)

        def codegen(context, builder, signature, args):
            data = context.make_array(signature.args[0])(context, builder, value=args[0]).data
            vec = ir.VectorType(ir.DoubleType(), LANES)
            fma = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(vec, [vec] * 3), f"llvm.fma.v{LANES}f64"
            )
            i32, i64 = ir.IntType(32), ir.IntType(64)
            xv = ir.Constant(vec, ir.Undefined)
            for lane in range(LANES):
                xv = builder.insert_element(xv, args[1], ir.Constant(i32, lane))

            def row(i, k):  # C[i, LANES k : LANES (k + 1)]
                at = builder.gep(data, [ir.Constant(i64, i * n_cols + LANES * k)])
                return builder.load(builder.bitcast(at, vec.as_pointer()), align=8)

            acc = [row(n_rows - 1, k) for k in range(n_cols // LANES)]
            for i in range(n_rows - 2, -1, -1):
                acc = [builder.call(fma, [a, xv, row(i, k)]) for k, a in enumerate(acc)]
            values = [
                builder.extract_element(a, ir.Constant(i32, lane))
                for a in acc
                for lane in range(LANES)
            ]
            return context.make_tuple(builder, signature.return_type, values)

        return sig, codegen

    _INTRINSICS[key] = polynomials
    return polynomials


def padded_columns(n: int) -> int:
    """Columns of ``C`` for ``n`` polynomials: ``n`` rounded up to a multiple of 4."""
    return max(LANES, -(-n // LANES) * LANES)
