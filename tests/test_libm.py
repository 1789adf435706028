"""mk3s_gym.libm against the C library itself (CPython's math module, and ctypes for hypot,
which CPython computes its own way): the same bits, whatever numpy's vectorised paths give."""

from __future__ import annotations

import ctypes
import ctypes.util
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mk3s_gym import libm
from mk3s_gym.core.codec import lerp_log, unlerp_log

FLOATS = st.floats(allow_nan=False, allow_infinity=False, width=64)
ARRAYS = st.lists(FLOATS, min_size=0, max_size=40)


def _same(a: np.ndarray, b: list[float]) -> bool:
    return np.asarray(a).tobytes() == np.asarray(b, dtype=np.float64).tobytes()


@settings(max_examples=200, deadline=None)
@given(xs=st.lists(st.floats(-700.0, 700.0), max_size=40))
def test_exp_is_the_c_librarys(xs) -> None:
    assert _same(libm.exp(np.array(xs)), [math.exp(x) for x in xs])


@settings(max_examples=200, deadline=None)
@given(xs=st.lists(st.floats(0.0, 1e300, exclude_min=True), max_size=40))
def test_log_is_the_c_librarys(xs) -> None:
    assert _same(libm.log(np.array(xs)), [math.log(x) for x in xs])


@settings(max_examples=200, deadline=None)
@given(xs=st.lists(st.floats(-1.0, 1.0), max_size=40))
def test_arccos_is_the_c_librarys(xs) -> None:
    assert _same(libm.arccos(np.array(xs)), [math.acos(x) for x in xs])


_LIBM = ctypes.util.find_library("m")


@pytest.mark.skipif(_LIBM is None, reason="no C math library to load")
@settings(max_examples=200, deadline=None)
@given(pairs=st.lists(st.tuples(FLOATS, FLOATS), max_size=40))
def test_hypot_is_the_c_librarys(pairs) -> None:
    lib = ctypes.CDLL(_LIBM)
    lib.hypot.restype = ctypes.c_double
    lib.hypot.argtypes = [ctypes.c_double, ctypes.c_double]
    x = np.array([p[0] for p in pairs])
    y = np.array([p[1] for p in pairs])
    assert _same(libm.hypot(x, y), [lib.hypot(a, b) for a, b in pairs])


def test_shapes_specials_and_scalars_follow_numpy() -> None:
    assert libm.exp(np.zeros((2, 3))).shape == (2, 3) and libm.hypot(np.ones((2, 3)), 2.0).shape == (2, 3)
    assert isinstance(libm.exp(1.0), np.float64) and libm.exp(1.0) == math.e
    assert np.isneginf(libm.log(0.0)) and np.isnan(libm.log(-1.0)) and np.isnan(libm.arccos(1.5))
    assert np.isposinf(libm.exp(1000.0)) and libm.exp(np.array([])).shape == (0,)


@settings(max_examples=100, deadline=None)
@given(a=st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=30), lo=st.floats(1e-4, 1.0), f=st.floats(1.5, 1e4))
def test_the_action_codec_decodes_with_the_c_librarys_exp(a, lo, f) -> None:
    """The numbers an action decodes to are the C library's on every CPU (numpy's AVX-512 exp gave
    other last bits for a few % of them), and the inverse maps back."""
    hi = lo * f
    want = [math.exp(math.log(lo) + (x + 1.0) * 0.5 * (math.log(hi) - math.log(lo))) for x in a]
    got = lerp_log(np.array(a), lo, hi)
    assert _same(got, want)
    assert np.allclose(unlerp_log(got, lo, hi), a, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(a=st.floats(1e-6, 1e6), b=st.floats(1e-6, 1e6), n=st.integers(0, 500))
def test_geomspace_is_numpys_steps_through_the_c_library(a, b, n) -> None:
    y = np.linspace(math.log10(a), math.log10(b), n)
    want = [math.pow(10.0, v) for v in y.tolist()]
    if n:
        want[0] = a
    if n > 1:
        want[-1] = b
    got = libm.geomspace(a, b, n)
    assert _same(got, want)
    assert np.allclose(got, np.geomspace(a, b, n), rtol=1e-14)  # numpy's, to its last bits
