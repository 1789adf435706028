"""mk3s_gym.trig.sincos gives the C library's sin and cos bit for bit (its reason to exist)."""

from __future__ import annotations

import math

import numba
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mk3s_gym.trig import sincos


@numba.njit(cache=True)
def _pairs(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    one = np.empty((x.shape[0], 2))
    two = np.empty((x.shape[0], 2))
    for i in range(x.shape[0]):
        one[i, 0], one[i, 1] = sincos(x[i])
        two[i, 0], two[i, 1] = math.sin(x[i]), math.cos(x[i])
    return one, two


def _same_bits(x: np.ndarray) -> None:
    one, two = _pairs(np.ascontiguousarray(x, dtype=np.float64))
    bad = np.flatnonzero((one.view(np.int64) != two.view(np.int64)).any(axis=1))
    assert bad.size == 0, f"sincos differs from sin, cos at x = {x[bad[:5]].tolist()}"


def test_sincos_equals_sin_and_cos_on_a_dense_sweep_of_joint_angles() -> None:
    rng = np.random.default_rng(20261223)
    # The joint and arc angles the kernels see (|x| < 2 pi), the branch points of the C library's
    # argument reduction (tiny, near 0.855, pi/2 and beyond), and large angles.
    x = np.concatenate([
        rng.uniform(-7.0, 7.0, 400_000),
        rng.uniform(-1e-7, 1e-7, 20_000),
        rng.uniform(0.85, 0.86, 20_000),
        rng.uniform(2.4, 2.5, 20_000),
        rng.uniform(-1e3, 1e3, 20_000),
        np.array([0.0, -0.0, math.pi, -math.pi, math.pi / 2, 2 * math.pi, 1e300, math.inf, -math.inf, math.nan]),
    ])  # fmt: skip
    _same_bits(x)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=False, width=64), min_size=1, max_size=64))
def test_sincos_equals_sin_and_cos_for_any_float(xs: list[float]) -> None:
    _same_bits(np.array(xs))
