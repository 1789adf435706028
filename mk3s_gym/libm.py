"""The C library's exp, log, acos, tanh and hypot on float64 arrays, elementwise, and geomspace.

numpy takes vectorised code paths for these on CPUs with AVX-512 whose results differ from the
C library's in the last bit for a few per cent of the inputs (seen: exp 4.5 %, acos 9.5 %,
hypot 0.5 %, tanh 30 %); elsewhere it calls the C library.  The compiled kernels call the C
library on every machine.  So the Python-side steps whose numbers feed a run (decoding an
action, the inverse kinematics of waypoints and arc points, the shipped policies' activations)
use these instead, and a seed's results do not depend on whether the CPU has AVX-512.  Values
outside a function's domain give what C gives (nan, inf), as numpy's do; a 0-d input gives a
numpy scalar, as numpy's do.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@numba.njit(cache=True)
def _exp(x: FloatArray) -> FloatArray:
    out = np.empty_like(x)
    for i in range(x.size):
        out[i] = math.exp(x[i])
    return out


@numba.njit(cache=True)
def _log(x: FloatArray) -> FloatArray:
    out = np.empty_like(x)
    for i in range(x.size):
        out[i] = math.log(x[i]) if x[i] > 0.0 else (-math.inf if x[i] == 0.0 else math.nan)
    return out


@numba.njit(cache=True)
def _acos(x: FloatArray) -> FloatArray:
    out = np.empty_like(x)
    for i in range(x.size):
        out[i] = math.acos(x[i])
    return out


@numba.njit(cache=True)
def _hypot(x: FloatArray, y: FloatArray) -> FloatArray:
    out = np.empty_like(x)
    for i in range(x.size):
        out[i] = math.hypot(x[i], y[i])
    return out


@numba.njit(cache=True)
def _tanh(x: FloatArray) -> FloatArray:
    out = np.empty_like(x)
    for i in range(x.size):
        out[i] = math.tanh(x[i])
    return out


def _flat(x: ArrayLike) -> tuple[FloatArray, tuple[int, ...]]:
    a = np.asarray(x, dtype=np.float64)
    return np.ascontiguousarray(a).reshape(-1), a.shape


def _unary(kernel: Callable[[FloatArray], FloatArray], x: ArrayLike) -> FloatArray:
    """``kernel`` on ``x`` flattened, in ``x``'s shape (a numpy scalar for a 0-d ``x``)."""
    a, shape = _flat(x)
    return kernel(a).reshape(shape)[()]  # type: ignore[no-any-return]


def exp(x: ArrayLike) -> FloatArray:
    """``e**x`` elementwise (float64, the shape of ``x``)."""
    return _unary(_exp, x)


def log(x: ArrayLike) -> FloatArray:
    """The natural logarithm elementwise (float64, the shape of ``x``; -inf at 0, nan below)."""
    return _unary(_log, x)


def arccos(x: ArrayLike) -> FloatArray:
    """``acos`` elementwise (rad, float64, the shape of ``x``; nan outside [-1, 1])."""
    return _unary(_acos, x)


def tanh(x: ArrayLike) -> FloatArray:
    """``tanh`` elementwise (float64, the shape of ``x``)."""
    return _unary(_tanh, x)


def hypot(x: ArrayLike, y: ArrayLike) -> FloatArray:
    """``sqrt(x**2 + y**2)`` elementwise without overflow (float64, the broadcast shape)."""
    a, b = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
    fa, shape = _flat(a)
    fb, _ = _flat(b)
    return _hypot(fa, fb).reshape(shape)[()]


def geomspace(start: float, stop: float, num: int) -> FloatArray:
    """``numpy.geomspace(start, stop, num)`` for positive ``start`` and ``stop``, by numpy's own
    steps (``10**linspace(log10 start, log10 stop)``, the ends set exactly) through the C
    library's ``log10`` and ``pow``."""
    if not (start > 0.0 and stop > 0.0) or num < 0:
        raise ValueError(f"geomspace({start!r}, {stop!r}, {num!r}) takes positive ends and num >= 0")
    y = np.linspace(math.log10(start), math.log10(stop), num)
    out = np.array([math.pow(10.0, v) for v in y.tolist()], dtype=np.float64)
    if num > 0:
        out[0] = start
    if num > 1:
        out[-1] = stop
    return out
