"""The polynomials' intrinsic of the replay kernel: 4 columns a vector, the scalar Horner loop's
values bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

numba = pytest.importorskip("numba")

from drake_systems.horner import horner, padded_columns  # noqa: E402

N_ROWS, N_COLS = 16, 24
_horner = horner(N_ROWS, N_COLS)


@numba.njit(fastmath={"contract"}, error_model="numpy")
def _vector(C, x):
    return _horner(C, x)


@numba.njit(fastmath={"contract"}, error_model="numpy")
def _scalar(C, x, out):
    for j in range(C.shape[1]):
        c = C[C.shape[0] - 1, j]
        for i in range(C.shape[0] - 2, -1, -1):
            c = c * x + C[i, j]
        out[j] = c


def test_every_column_is_the_scalar_horner_loop_bit_for_bit():
    rng = np.random.default_rng(5)
    out = np.empty(N_COLS)
    for _ in range(200):
        C = rng.standard_normal((N_ROWS, N_COLS)) * 10.0 ** rng.uniform(-8, 8, N_COLS)
        x = float(rng.uniform(-1.2, 1.2))
        _scalar(C, x, out)
        got = np.array(_vector(C, x))
        assert np.array_equal(got, out)
        want = [np.polynomial.polynomial.polyval(x, C[:, j]) for j in range(N_COLS)]
        scale = np.abs(C).sum(axis=0)
        assert np.all(np.abs(got - want) <= 1e-14 * scale)


def test_a_column_of_zeros_is_zero_and_a_constant_its_value():
    C = np.zeros((N_ROWS, N_COLS))
    C[0, 3] = 2.5
    got = _vector(C, 0.7)
    assert got[3] == 2.5 and all(v == 0.0 for k, v in enumerate(got) if k != 3)


def test_columns_pad_to_four_and_other_shapes_are_refused():
    assert [padded_columns(n) for n in (1, 4, 5, 21, 24)] == [4, 4, 8, 24, 24]
    with pytest.raises(ValueError, match="multiple of 4"):
        horner(16, 21)
    assert horner(N_ROWS, N_COLS) is _horner  # one intrinsic a shape
