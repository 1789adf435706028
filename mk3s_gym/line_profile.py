# ruff: noqa: E501
"""Time-optimal speed along a straight line that the joints cannot hold at the rated velocity.

The chapter's line (forward piece, middle piece at v_r, reverse piece) needs
``v_r^2 |c_j(s)| <= a_j`` everywhere on the line, where ``c = J^-1 (-Jdot q' q')``
is the joint acceleration per unit squared speed at constant Cartesian speed.
Near some poses that fails, and the line must run slower there.  This module
plans such a line as a time-optimal profile ``s(t)`` along the exact line,
capped at v_r, in the manner of TOPP-RA (Pham & Pham, 2018):

* the line is cut into the planner's via intervals; on interval i the path
  acceleration ``u_i = s''`` is constant, so ``x = s'^2`` is linear in s;
* the joint accelerations are ``qdd = q'(s) u + q''(s) x`` with
  ``q' = J^-1 d`` and ``q'' = J^-1 (-Jdot(q, q') q')``; every joint must stay
  within its limit at the start, the middle and the end of each interval, and
  ``x <= v_r^2``;
* a backward pass computes each grid point's controllable set of x (the
  speeds from which the end speed can still be met), a forward pass then
  takes the largest admissible u at each step.

Both passes solve two-variable linear programs exactly (Fourier-Motzkin
elimination of u), so the result is deterministic and needs no solver.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from ._kin import _ik_trig, _jac_trig, _jdot_trig, _solve_into

FloatArray = NDArray[np.float64]

#: Relative slack on the joint limits inside the profile: the constraints hold exactly at
#: three points per interval; this covers the (higher-order) variation of q' and q'' between
#: them, measured at up to 1.3e-6 of the limit on the wide test tasks.
PROFILE_SLACK = 1.0e-4
#: |coefficient of u| below this (rad/m) counts as zero in the elimination.
_ZERO = 1.0e-12

#: Status codes of :func:`profile_kernel`.
OK, TOO_FAST_AT_START, TOO_SLOW_AT_START, EMPTY = 0, 1, 2, 3


@numba.njit(cache=True)
def line_coefficients(a: FloatArray, d: FloatArray, s: FloatArray, links: FloatArray) -> tuple[FloatArray, FloatArray, int]:
    """``q'(s)`` (rad/m) and ``q''(s)`` (rad/m^2) at the points ``a + s d`` of a line.

    Returns (q1, q2, bad): arrays of shape (len(s), 3) and the first
    unreachable index or -1.
    """
    n = s.shape[0]
    q1 = np.empty((n, 3))
    q2 = np.empty((n, 3))
    q = np.empty(3)
    J = np.empty((3, 3))
    h = np.empty(3)
    tr = np.empty(6)
    for k in range(n):
        if not _ik_trig(a[0] + s[k] * d[0], a[1] + s[k] * d[1], a[2] + s[k] * d[2], links, q, tr):
            return q1, q2, k
        _jac_trig(tr, links, J)
        _solve_into(J, d[0], d[1], d[2], q1[k])
        _jdot_trig(tr, q1[k, 0], q1[k, 1], q1[k, 2], links, h)
        _solve_into(J, -h[0], -h[1], -h[2], q2[k])
    return q1, q2, -1


@numba.njit(cache=True)
def _rows(i: int, ds: float, q1: FloatArray, q2: FloatArray, amax: FloatArray, xcap: float,
          lo_next: float, hi_next: float, gx: FloatArray, gu: FloatArray, h: FloatArray) -> None:  # fmt: skip
    """The 22 constraints ``gx x + gu u <= h`` of interval i in (x = x_i, u = u_i)."""
    m = 0
    for p in range(3):  # start, middle, end of the interval
        c = 0.5 * p
        k = 2 * i + p
        for j in range(3):
            b = q2[k, j]
            au = q1[k, j] + 2.0 * c * ds * b
            lim = amax[j] * (1.0 - PROFILE_SLACK)
            gx[m], gu[m], h[m] = b, au, lim
            gx[m + 1], gu[m + 1], h[m + 1] = -b, -au, lim
            m += 2
    gx[m], gu[m], h[m] = 1.0, 0.0, xcap  # x_i <= v_r^2
    gx[m + 1], gu[m + 1], h[m + 1] = 1.0, 2.0 * ds, min(xcap, hi_next)  # x_{i+1} <= min(cap, hi)
    gx[m + 2], gu[m + 2], h[m + 2] = -1.0, 0.0, 0.0  # x_i >= 0
    gx[m + 3], gu[m + 3], h[m + 3] = -1.0, -2.0 * ds, -max(0.0, lo_next)  # x_{i+1} >= lo


@numba.njit(cache=True)
def _x_range(gx: FloatArray, gu: FloatArray, h: FloatArray) -> tuple[float, float]:
    """[min x, max x] over the polygon ``gx x + gu u <= h`` (lo > hi when empty)."""
    m = gx.shape[0]
    lo, hi = -math.inf, math.inf
    for p in range(m):
        if abs(gu[p]) <= _ZERO:
            if gx[p] > 0.0:
                hi = min(hi, h[p] / gx[p])
            elif gx[p] < 0.0:
                lo = max(lo, h[p] / gx[p])
            elif h[p] < 0.0:
                return 1.0, -1.0
    for p in range(m):  # u <= beta_p - alpha_p x
        if gu[p] <= _ZERO:
            continue
        ap, bp = gx[p] / gu[p], h[p] / gu[p]
        for q in range(m):  # u >= beta_q - alpha_q x
            if gu[q] >= -_ZERO:
                continue
            aq, bq = gx[q] / gu[q], h[q] / gu[q]
            da, db = ap - aq, bp - bq
            if da > 0.0:
                hi = min(hi, db / da)
            elif da < 0.0:
                lo = max(lo, db / da)
            elif db < 0.0:
                return 1.0, -1.0
    return lo, hi


@numba.njit(cache=True)
def _u_range(x: float, gx: FloatArray, gu: FloatArray, h: FloatArray) -> tuple[float, float]:
    """[min u, max u] of the constraints at a given x."""
    lo, hi = -math.inf, math.inf
    for p in range(gx.shape[0]):
        r = h[p] - gx[p] * x
        if gu[p] > _ZERO:
            hi = min(hi, r / gu[p])
        elif gu[p] < -_ZERO:
            lo = max(lo, r / gu[p])
    return lo, hi


@numba.njit(cache=True)
def profile_kernel(ds: FloatArray, q1: FloatArray, q2: FloatArray, amax: FloatArray, xcap: float,
                   x0: float, x_end_lo: float, x_end_hi: float,
                   clamp_start: bool = False) -> tuple[FloatArray, FloatArray, int]:  # fmt: skip
    """Time-optimal ``x = s'^2`` (m^2/s^2) at the n + 1 grid points and ``u = s''`` (m/s^2) per interval.

    Parameters
    ----------
    ds : ndarray, shape (n,)
        Interval lengths (m).
    q1, q2 : ndarray, shape (2 n + 1, 3)
        ``q'`` and ``q''`` at the grid points and the interval midpoints, in order.
    amax : ndarray, shape (3,)
        Joint acceleration limits (rad/s^2).
    xcap : float
        ``v_r^2``.
    x0 : float
        Squared speed at the start.
    x_end_lo, x_end_hi : float
        Admissible range of the squared end speed.
    clamp_start : bool
        Start from x0 moved into the start's controllable set instead of failing
        (for the reach of a line: what the fastest admissible start can give).

    Returns
    -------
    x, u, status
        ``status`` is OK, TOO_FAST_AT_START (the end speed cannot be met from x0:
        the line is too short to slow down), TOO_SLOW_AT_START (too short to
        speed up) or EMPTY (no admissible speed at some point).
    """
    n = ds.shape[0]
    lo = np.empty(n + 1)
    hi = np.empty(n + 1)
    lo[n], hi[n] = max(0.0, x_end_lo), min(xcap, x_end_hi)
    gx, gu, h = np.empty(22), np.empty(22), np.empty(22)
    x = np.zeros(n + 1)
    u = np.zeros(n)
    for i in range(n - 1, -1, -1):
        _rows(i, ds[i], q1, q2, amax, xcap, lo[i + 1], hi[i + 1], gx, gu, h)
        a, b = _x_range(gx, gu, h)
        if a > b * (1.0 + 1e-12) + 1e-15:
            return x, u, EMPTY
        # a set empty only by rounding (a just above b) is the single point a
        lo[i], hi[i] = max(0.0, a), max(0.0, a, b)
    tol = 1e-9 * max(x0, hi[0], 1e-12)
    if clamp_start:
        x0 = min(max(x0, lo[0]), hi[0])
    if x0 > hi[0] + tol:
        return x, u, TOO_FAST_AT_START
    if x0 < lo[0] - tol:
        return x, u, TOO_SLOW_AT_START
    x[0] = x0
    for i in range(n):
        _rows(i, ds[i], q1, q2, amax, xcap, lo[i + 1], hi[i + 1], gx, gu, h)
        _, ub = _u_range(x[i], gx, gu, h)
        u[i] = ub
        xn = x[i] + 2.0 * ds[i] * ub
        x[i + 1] = min(max(xn, lo[i + 1]), hi[i + 1])
        u[i] = (x[i + 1] - x[i]) / (2.0 * ds[i])
    return x, u, OK


@numba.njit(cache=True)
def interval_times(ds: FloatArray, x: FloatArray) -> FloatArray:
    """Duration (s) of each interval at constant path acceleration: ``2 ds / (v_i + v_{i+1})``."""
    n = ds.shape[0]
    dt = np.empty(n)
    for i in range(n):
        dt[i] = 2.0 * ds[i] / (math.sqrt(x[i]) + math.sqrt(x[i + 1]))
    return dt
