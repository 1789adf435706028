# ruff: noqa: E501
"""The planner's compiled (numba) kernels, in one place.

* via points of a line (:func:`line_prep`) and the chapter's via-point pass
  (eqs. 10-14: :func:`via_pass`, :func:`retime_interval`);
* the time-optimal profile of a line the joints cannot hold at v_r
  (:func:`line_coefficients`, :func:`profile_kernel`), in the manner of TOPP-RA
  (Pham & Pham, 2018): on each via interval the path acceleration is constant, so
  ``x = s'^2`` is linear in s; a backward pass computes each grid point's controllable
  set of x, a forward pass takes the largest admissible path acceleration; both solve
  two-variable linear programs exactly (Fourier-Motzkin elimination);
* sampling a planned trajectory (:func:`sample_pieces`).

A trajectory crosses into these kernels as flat arrays: one row per piece of
``PIECE_*`` kind, its start time, a ``CART_*`` row of Cartesian data, and the
interval rows of its via or profile intervals.  The ``PIECE_*`` and ``CART_*``
constants below are that layout's only definition.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from ..kinematics import fk_scalar, ik_jac_batch, ik_scalar, ik_trig, jac_trig, jdot_trig, solve_into, solve_one
from ..trig import sincos

FloatArray = NDArray[np.float64]

#: Piece kinds in the packed layout.
PIECE_VIA, PIECE_LINE, PIECE_ARC, PIECE_PROFILE = 0, 1, 2, 3
#: Columns of a piece's Cartesian row: start point, unit direction, arc centre, arc
#: basis e1 and e2 (each 3 columns), arc radius (m) and constant speed (m/s).
CART_START, CART_DIR, CART_CENTER, CART_E1, CART_E2, CART_RADIUS, CART_SPEED = 0, 3, 6, 9, 12, 15, 16
#: Width of the Cartesian row.
CART_WIDTH = 17
#: Columns of a profile interval's row: arc length s (m), speed s' (m/s), path acceleration s'' (m/s^2).
PROF_S, PROF_SD, PROF_SDD = 0, 1, 2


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
        if not ik_trig(a[0] + s[k] * d[0], a[1] + s[k] * d[1], a[2] + s[k] * d[2], links, q, tr):
            return q1, q2, k
        jac_trig(tr, links, J)
        solve_into(J, d[0], d[1], d[2], q1[k])
        jdot_trig(tr, q1[k, 0], q1[k, 1], q1[k, 2], links, h)
        solve_into(J, -h[0], -h[1], -h[2], q2[k])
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


@numba.njit(cache=True)
def min_feasible_time(dq: FloatArray, qd: FloatArray, amax: FloatArray) -> float:
    """Smallest t > 0 with |2 (dq_j - qd_j t) / t^2| <= amax_j for every joint.

    Each bound is ``a t^2 + b t + c >= 0``; it forbids the open interval
    between the roots.  The answer is the smallest right-hand root that no
    other forbidden interval contains (a joint is then exactly at its limit).
    """
    lo = np.empty(6)
    hi = np.empty(6)
    m = 0
    for j in range(3):
        a = amax[j]
        for sgn in (1.0, -1.0):
            b = 2.0 * sgn * qd[j]
            c = -2.0 * sgn * dq[j]
            disc = b * b - 4.0 * a * c
            if disc <= 0.0:
                continue
            sq = math.sqrt(disc)
            qq = -0.5 * (b + (sq if b >= 0.0 else -sq))
            r1 = qq / a
            r2 = c / qq if qq != 0.0 else 0.0
            if r1 > r2:
                r1, r2 = r2, r1
            if r2 <= 0.0:
                continue
            lo[m] = r1
            hi[m] = r2
            m += 1
    best = math.inf
    for i in range(m):
        cand = hi[i]
        ok = True
        for k in range(m):
            if k != i and lo[k] < cand and cand < hi[k] * (1.0 - 1e-14):
                ok = False
                break
        if ok and cand < best:
            best = cand
    return best


@numba.njit(cache=True)
def cartesian_speed(J: FloatArray, qd: FloatArray) -> float:
    s = 0.0
    for i in range(3):
        v = J[i, 0] * qd[0] + J[i, 1] * qd[1] + J[i, 2] * qd[2]
        s += v * v
    return math.sqrt(s)


@numba.njit(cache=True)
def via_pass(
    q: FloatArray, J: FloatArray, qd0: FloatArray, amax: FloatArray, v_cap: float
) -> tuple[int, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Eqs. (10)-(14) from via point 0 until the speed reaches ``v_cap``.

    Returns ``(K, dt, qdd, qd, v)``: the last via point reached, interval
    times (s), interval accelerations (rad/s^2), via-point joint velocities
    (rad/s) and via-point speeds (m/s); entries past K are unused.
    """
    n = q.shape[0] - 1
    dt = np.zeros(n)
    qdd = np.zeros((n, 3))
    qd = np.zeros((n + 1, 3))
    v = np.zeros(n + 1)
    qd[0] = qd0
    v[0] = cartesian_speed(J[0], qd0)
    k = 0
    while k < n and v[k] < v_cap:
        dq = q[k + 1] - q[k]
        t = min_feasible_time(dq, qd[k], amax)
        dt[k] = t
        for j in range(3):
            a = 2.0 * (dq[j] - qd[k, j] * t) / (t * t)
            qdd[k, j] = a
            qd[k + 1, j] = qd[k, j] + a * t
        v[k + 1] = cartesian_speed(J[k + 1], qd[k + 1])
        k += 1
    return k, dt, qdd, qd, v


@numba.njit(cache=True)
def line_reach_kernel(
    a: FloatArray, d: FloatArray, length: float, via_spacing: float, v_start: float, links: FloatArray,
    amax: FloatArray, v_cap: float,
) -> tuple[float, float]:  # fmt: skip
    """:func:`mk3s_gym.planner.line_reach_speed` in one compiled call: the speed (m/s) at the end
    of the full-acceleration pass from ``v_start`` at ``a`` along ``d`` (unit) for ``length`` (m).

    The same steps, in the same order, as :func:`mk3s_gym.planner.line_prep` (the via grid,
    :func:`line_prep`, and :func:`line_coefficients` on the fine grid where the joints cannot
    hold ``v_cap``) and then :func:`profile_kernel` or :func:`via_pass`.  Returns
    ``(speed, bad_s)``: ``bad_s`` is the arc length (m) of the first unreachable point, or -1.
    """
    n = max(1, int(math.ceil(length / via_spacing)))
    s = np.arange(n + 1, dtype=np.float64) * (length / n)
    s[-1] = length
    q, J, cl, bad = line_prep(a, d, s, links)
    if bad >= 0:
        return 0.0, s[bad]
    holds = True
    for j in range(3):
        if not (v_cap * v_cap * cl[j] <= amax[j]):
            holds = False
    if not holds:  # the time-optimal profile with a free end speed
        fine = np.empty(2 * n + 1)
        for i in range(n + 1):
            fine[2 * i] = s[i]
        for i in range(n):
            fine[2 * i + 1] = 0.5 * (s[i] + s[i + 1])
        q1, q2, badf = line_coefficients(a, d, fine, links)
        if badf >= 0:
            return 0.0, fine[badf]
        ds = np.empty(n)
        for i in range(n):
            ds[i] = s[i + 1] - s[i]
        x, _, status = profile_kernel(ds, q1, q2, amax, v_cap * v_cap, v_start * v_start, 0.0, v_cap * v_cap, True)
        return (min(math.sqrt(x[-1]), v_cap) if status == OK else 0.0), -1.0
    b = np.empty(3)
    for j in range(3):
        b[j] = d[j] * v_start
    qd0 = solve_one(J[0], b)
    k, _, _, _, v = via_pass(q, J, qd0, amax, v_cap)
    return (min(v[k], v_cap) if k == n else v_cap), -1.0


@numba.njit(cache=True)
def retime_interval(
    dq: FloatArray, qd: FloatArray, J1: FloatArray, amax: FloatArray, v_target: float, t_min: float, ds: float
) -> float:
    """Lengthen one interval so that it ends at speed ``v_target``; -1 if no feasible time."""
    v0 = cartesian_speed(J1, qd)
    t_hi = 4.0 * ds / max(v0 + v_target, 1e-300) + t_min
    qe = np.empty(3)
    for _ in range(60):
        for j in range(3):
            qe[j] = 2.0 * dq[j] / t_hi - qd[j]
        if cartesian_speed(J1, qe) < v_target:
            break
        t_hi *= 2.0
    else:
        return -1.0
    t_lo = t_min
    for _ in range(100):
        tm = 0.5 * (t_lo + t_hi)
        for j in range(3):
            qe[j] = 2.0 * dq[j] / tm - qd[j]
        if cartesian_speed(J1, qe) > v_target:
            t_lo = tm
        else:
            t_hi = tm
    t = t_hi
    for j in range(3):
        if abs(2.0 * (dq[j] - qd[j] * t) / (t * t)) > amax[j]:
            return -1.0
    return t


@numba.njit(cache=True)
def eval_via_into(
    tau: FloatArray, starts: FloatArray, q0: FloatArray, qd0: FloatArray, qdd0: FloatArray,
    q: FloatArray, qd: FloatArray, qdd: FloatArray,
) -> None:  # fmt: skip
    n = tau.shape[0]
    m = starts.shape[0]
    for k in range(n):
        i = min(max(np.searchsorted(starts, tau[k], side="right") - 1, 0), m - 1)
        h = tau[k] - starts[i]
        for j in range(3):
            a = qdd0[i, j]
            qdd[k, j] = a
            qd[k, j] = qd0[i, j] + a * h
            q[k, j] = q0[i, j] + qd0[i, j] * h + 0.5 * a * h * h


@numba.njit(cache=True)
def line_prep(a: FloatArray, d: FloatArray, s: FloatArray,
              links: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, int]:  # fmt: skip
    """Via points ``a + s d`` of a line: IK, Jacobian, and the peak over the line of
    ``|J^-1 (-Jdot q' q')|`` per joint (rad/m^2), i.e. joint acceleration per unit
    squared Cartesian speed.  The last value is the first unreachable index or -1."""
    n = s.shape[0]
    q = np.empty((n, 3))
    J = np.empty((n, 3, 3))
    cmax = np.zeros(3)
    q1 = np.empty(3)
    c = np.empty(3)
    h = np.empty(3)
    tr = np.empty(6)
    for k in range(n):
        if not ik_trig(a[0] + s[k] * d[0], a[1] + s[k] * d[1], a[2] + s[k] * d[2], links, q[k], tr):
            return q, J, cmax, k
        jac_trig(tr, links, J[k])
        solve_into(J[k], d[0], d[1], d[2], q1)
        jdot_trig(tr, q1[0], q1[1], q1[2], links, h)
        solve_into(J[k], -h[0], -h[1], -h[2], c)
        for j in range(3):
            cmax[j] = max(cmax[j], abs(c[j]))
    return q, J, cmax, -1


@numba.njit(cache=True)
def constant_speed_motion(
    arc: bool, start: FloatArray, direction: FloatArray, center: FloatArray, e1: FloatArray, e2: FloatArray,
    radius: float, v: float, tau: FloatArray, links: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, int]:  # fmt: skip
    """Joint motion along a line ``start + v tau direction`` or an arc
    ``center + r (cos(phi) e1 + sin(phi) e2)``, ``phi = v tau / r``, at constant speed v (m/s).

    Returns q, qd, qdd (rad, rad/s, rad/s^2), p (m), pd (m/s), and the first
    unreachable index or -1.
    """
    n = tau.shape[0]
    q = np.empty((n, 3))
    qd = np.empty((n, 3))
    qdd = np.empty((n, 3))
    p = np.empty((n, 3))
    pd = np.empty((n, 3))
    bad = constant_speed_motion_into(arc, start, direction, center, e1, e2, radius, v, tau, links, q, qd, qdd, p, pd)
    return q, qd, qdd, p, pd, bad


@numba.njit(cache=True)
def constant_speed_motion_into(
    arc: bool, start: FloatArray, direction: FloatArray, center: FloatArray, e1: FloatArray, e2: FloatArray,
    radius: float, v: float, tau: FloatArray, links: FloatArray,
    q: FloatArray, qd: FloatArray, qdd: FloatArray, p: FloatArray, pd: FloatArray,
) -> int:  # fmt: skip
    """:func:`constant_speed_motion` writing into the given arrays; returns the first unreachable index or -1."""
    n = tau.shape[0]
    J = np.empty((3, 3))
    h = np.empty(3)
    tr = np.empty(6)
    pdd = np.zeros(3)
    for k in range(n):
        if arc:
            phi = v * tau[k] / radius
            s, c = sincos(phi)
            for i in range(3):
                p[k, i] = center[i] + radius * (c * e1[i] + s * e2[i])
                pd[k, i] = v * (-s * e1[i] + c * e2[i])
                pdd[i] = -(v * v / radius) * (c * e1[i] + s * e2[i])
        else:
            for i in range(3):
                p[k, i] = start[i] + v * tau[k] * direction[i]
                pd[k, i] = v * direction[i]
        if not ik_trig(p[k, 0], p[k, 1], p[k, 2], links, q[k], tr):
            return k
        jac_trig(tr, links, J)
        solve_into(J, pd[k, 0], pd[k, 1], pd[k, 2], qd[k])
        jdot_trig(tr, qd[k, 0], qd[k, 1], qd[k, 2], links, h)
        solve_into(J, pdd[0] - h[0], pdd[1] - h[1], pdd[2] - h[2], qdd[k])
    return -1


@numba.njit(cache=True, inline="always")
def _interval(starts: FloatArray, lo: int, hi: int, tau: float, r: int) -> int:
    """The interval of ``starts[lo:hi]`` holding ``tau``: the last r with ``starts[r] <= tau``,
    or lo (as ``searchsorted(side="right") - 1`` clamped to [lo, hi - 1]), searched forward from
    the interval ``r`` of an earlier, smaller tau: sorted times cost O(1) each, not O(log n)."""
    while r + 1 < hi and starts[r + 1] <= tau:
        r += 1
    return r


@numba.njit(cache=True)
def sample_pieces(
    t: FloatArray, kind: NDArray[np.int64], t0: FloatArray, cart: FloatArray, voff: NDArray[np.int64],
    vstart: FloatArray, vq: FloatArray, vqd: FloatArray, vqdd: FloatArray, duration: float,
    end_q: FloatArray, end_p: FloatArray, links: FloatArray,
    q: FloatArray, qd: FloatArray, qdd: FloatArray, p: FloatArray, pd: FloatArray, idx: NDArray[np.int64],
    derivatives: bool,
) -> int:  # fmt: skip
    """All pieces of a trajectory at sorted times ``t`` in one pass (one dispatch per sample call).

    With ``derivatives`` False only q and p are written (qd, qdd and pd are left
    untouched): the env's hot path needs no more.

    ``kind[i]``: 0 via piece (intervals ``voff[i]:voff[i+1]`` of vstart/vq/vqd/vqdd,
    starts relative to ``t0[i]``), 1 line, 2 arc, 3 profiled line (intervals as for
    kind 0, with vq rows holding arc length, speed and path acceleration);
    ``cart[i]`` = start(3), direction(3), center(3), e1(3), e2(3), radius, speed.  Times at or past ``duration`` hold the end
    at rest.  Returns the first unreachable sample index or -1.
    """
    n = t.shape[0]
    m = kind.shape[0]
    L1, L2, L3 = links[0], links[1], links[2]
    J = np.empty((3, 3))
    h = np.empty(3)
    tr = np.empty(6)
    pdd = np.zeros(3)
    w = np.zeros(3)  # end-effector velocity of the current sample (m/s)
    i = 0
    r = 0  # the interval of piece rpiece that the last sample fell in (times are sorted)
    rpiece = -1
    for k in range(n):
        tk = t[k]
        while i + 1 < m and tk >= t0[i + 1]:
            i += 1
        idx[k] = i
        if tk >= duration:
            for c in range(3):
                q[k, c] = end_q[c]
                p[k, c] = end_p[c]
                if derivatives:
                    qd[k, c] = 0.0
                    qdd[k, c] = 0.0
                    pd[k, c] = 0.0
            continue
        tau = tk - t0[i]
        if kind[i] == PIECE_VIA:
            r = _interval(vstart, voff[i], voff[i + 1], tau, r if rpiece == i else voff[i])
            rpiece = i
            dt = tau - vstart[r]
            # In locals, not through q and tr: the compiler would reload them after every store.
            q0 = vq[r, 0] + vqd[r, 0] * dt + 0.5 * vqdd[r, 0] * dt * dt
            q1 = vq[r, 1] + vqd[r, 1] * dt + 0.5 * vqdd[r, 1] * dt * dt
            q2 = vq[r, 2] + vqd[r, 2] * dt + 0.5 * vqdd[r, 2] * dt * dt
            q[k, 0], q[k, 1], q[k, 2] = q0, q1, q2
            s1, c1 = sincos(q0)
            s2, c2 = sincos(q1)
            s23, c23 = sincos(q1 + q2)
            p[k, 0], p[k, 1], p[k, 2] = fk_scalar(s1, c1, s2, c2, s23, c23, L1, L2, L3)
            if derivatives:
                for c in range(3):
                    a = vqdd[r, c]
                    qdd[k, c] = a
                    qd[k, c] = vqd[r, c] + a * dt
                tr[0], tr[1], tr[2], tr[3], tr[4], tr[5] = s1, c1, s2, c2, s23, c23
                jac_trig(tr, links, J)
                for c in range(3):
                    pd[k, c] = J[c, 0] * qd[k, 0] + J[c, 1] * qd[k, 1] + J[c, 2] * qd[k, 2]
            continue
        v = cart[i, CART_SPEED]
        if kind[i] == PIECE_PROFILE:
            r = _interval(vstart, voff[i], voff[i + 1], tau, r if rpiece == i else voff[i])
            rpiece = i
            dt = tau - vstart[r]
            sd = vq[r, PROF_SD] + vq[r, PROF_SDD] * dt
            sp = vq[r, PROF_S] + vq[r, PROF_SD] * dt + 0.5 * vq[r, PROF_SDD] * dt * dt
            for c in range(3):
                p[k, c] = cart[i, CART_START + c] + sp * cart[i, CART_DIR + c]
                w[c] = sd * cart[i, CART_DIR + c]
                pdd[c] = vq[r, PROF_SDD] * cart[i, CART_DIR + c]
        elif kind[i] == PIECE_ARC:
            radius = cart[i, CART_RADIUS]
            phi = v * tau / radius
            sn, cs = sincos(phi)
            for c in range(3):
                u1, u2 = cart[i, CART_E1 + c], cart[i, CART_E2 + c]
                p[k, c] = cart[i, CART_CENTER + c] + radius * (cs * u1 + sn * u2)
                w[c] = v * (-sn * u1 + cs * u2)
                pdd[c] = -(v * v / radius) * (cs * u1 + sn * u2)
        else:
            for c in range(3):
                p[k, c] = cart[i, CART_START + c] + v * tau * cart[i, CART_DIR + c]
                w[c] = v * cart[i, CART_DIR + c]
                pdd[c] = 0.0
        ok, q0, q1, q2, s1, c1, s2, c2, s23, c23 = ik_scalar(p[k, 0], p[k, 1], p[k, 2], L1, L2, L3)
        if not ok:
            return k
        q[k, 0], q[k, 1], q[k, 2] = q0, q1, q2
        if derivatives:
            tr[0], tr[1], tr[2], tr[3], tr[4], tr[5] = s1, c1, s2, c2, s23, c23
            for c in range(3):
                pd[k, c] = w[c]
            jac_trig(tr, links, J)
            solve_into(J, w[0], w[1], w[2], qd[k])
            jdot_trig(tr, qd[k, 0], qd[k, 1], qd[k, 2], links, h)
            solve_into(J, pdd[0] - h[0], pdd[1] - h[1], pdd[2] - h[2], qdd[k])
    return -1


# --------------------------------------------------------------------------- compiled planning

#: Status of :func:`plan_path`: planned, or a line too short to slow down / speed up
#: between its corner speeds (the planner's "too short" error; the segment is returned too).
PLAN_OK, PLAN_TOO_SHORT_TO_SLOW, PLAN_TOO_SHORT_TO_SPEED_UP, PLAN_UNREACHABLE = 0, 1, 2, 3


@numba.njit(cache=True)
def fine_coefficients(a: FloatArray, d: FloatArray, s: FloatArray,
                      links: FloatArray) -> tuple[FloatArray, FloatArray, int]:  # fmt: skip
    """:func:`line_coefficients` at a line's via points and their midpoints, in order (the
    profile's grid, as :func:`mk3s_gym.planner.lines.with_profile` builds it)."""
    n = s.shape[0] - 1
    fine = np.empty(2 * n + 1)
    for i in range(n + 1):
        fine[2 * i] = s[i]
    for i in range(n):
        fine[2 * i + 1] = 0.5 * (s[i] + s[i + 1])
    return line_coefficients(a, d, fine, links)


@numba.njit(cache=True)
def _put_via(kind: NDArray[np.int64], t0: FloatArray, pdur: FloatArray, voff: NDArray[np.int64], vs: FloatArray,
             vq: FloatArray, vqd: FloatArray, vqdd: FloatArray, m: int, r: int, t: float,
             dt: FloatArray, q: FloatArray, qd: FloatArray, qdd: FloatArray, cnt: int) -> None:
    """Append a via piece of ``cnt`` intervals as piece m, its rows from r."""
    kind[m] = PIECE_VIA
    t0[m] = t
    acc = 0.0
    for j in range(cnt):
        vs[r + j] = acc
        acc = acc + dt[j]
        for c in range(3):
            vq[r + j, c] = q[j, c]
            vqd[r + j, c] = qd[j, c]
            vqdd[r + j, c] = qdd[j, c]
    # duration = starts[-1] + dt[-1], as the piece computes it
    pdur[m] = vs[r + cnt - 1] + dt[cnt - 1]
    voff[m + 1] = r + cnt


@numba.njit(cache=True)
def _put_profile(kind: NDArray[np.int64], t0: FloatArray, pdur: FloatArray, cart: FloatArray,
                 voff: NDArray[np.int64], vs: FloatArray, vq: FloatArray, vqd: FloatArray, vqdd: FloatArray,
                 m: int, r: int, t: float, a: FloatArray, d: FloatArray, s: FloatArray, q1: FloatArray, q2: FloatArray,
                 amax: FloatArray, vr: float, v_start: float, v_end: float) -> int:
    """Append the time-optimal profile of a line as piece m; returns a PLAN_* status."""
    n = s.shape[0] - 1
    ds = np.empty(n)
    for i in range(n):
        ds[i] = s[i + 1] - s[i]
    x, u, status = profile_kernel(ds, q1, q2, amax, vr * vr, v_start * v_start, v_end * v_end, v_end * v_end, False)
    if status == TOO_FAST_AT_START:
        return PLAN_TOO_SHORT_TO_SLOW
    if status != OK:
        return PLAN_TOO_SHORT_TO_SPEED_UP
    dt = interval_times(ds, x)
    kind[m] = PIECE_PROFILE
    t0[m] = t
    for c in range(CART_WIDTH):
        cart[m, c] = 0.0
    for c in range(3):
        cart[m, CART_START + c] = a[c]
        cart[m, CART_DIR + c] = d[c]
    acc = 0.0
    for j in range(n):
        vs[r + j] = acc
        acc = acc + dt[j]
        vq[r + j, PROF_S] = s[j]
        vq[r + j, PROF_SD] = math.sqrt(x[j])
        vq[r + j, PROF_SDD] = u[j]
        for c in range(3):
            vqd[r + j, c] = 0.0
            vqdd[r + j, c] = 0.0
    pdur[m] = vs[r + n - 1] + dt[n - 1]
    voff[m + 1] = r + n
    return PLAN_OK


@numba.njit(cache=True)
def _exceeds(v0: FloatArray, prev: FloatArray, amax: FloatArray, dt: float) -> bool:
    for c in range(3):
        if abs(v0[c] - prev[c]) > amax[c] * dt + 1e-9:
            return True
    return False


@numba.njit(cache=True)
def plan_line(a: FloatArray, holds: bool, L: float, d: FloatArray, s: FloatArray, q: FloatArray, J: FloatArray,
              q1: FloatArray, q2: FloatArray, links: FloatArray, v_start: float, v_end: float, amax: FloatArray,
              vr: float, t_start: float, kind: NDArray[np.int64], t0: FloatArray, pdur: FloatArray, cart: FloatArray, voff: NDArray[np.int64],
              vs: FloatArray, vq: FloatArray, vqd: FloatArray, vqdd: FloatArray, m: int, r: int) -> tuple[int, int, int]:
    """The pieces of one line a -> a + L d (m) from ``v_start`` to ``v_end`` (m/s), appended from piece m, row r.

    The compiled form of :func:`mk3s_gym.planner.lines.line_pieces` (same arithmetic, same
    order: the two give equal trajectories, which the tests check).  ``s``, ``q``, ``J``:
    the line's via points (:class:`~mk3s_gym.planner.lines.LinePrep`); ``q1``, ``q2``: its
    profile coefficients, or empty (0 rows) to compute them here if the profile is needed.
    Returns (status, m, r) after the appended pieces.
    """
    n = s.shape[0] - 1
    if not holds:
        st = _put_profile(kind, t0, pdur, cart, voff, vs, vq, vqd, vqdd, m, r, t_start, a, d, s, q1, q2,
                          amax, vr, v_start, v_end)
        return st, m + 1, r + n
    b0 = np.empty(3)
    for c in range(3):
        b0[c] = d[c] * v_start
    qd_a = np.empty(3)
    solve_into(J[0], b0[0], b0[1], b0[2], qd_a)
    for c in range(3):
        b0[c] = d[c] * v_end
    qd_b = np.empty(3)
    solve_into(J[n], b0[0], b0[1], b0[2], qd_b)
    Kf, dtf, qddf, qdf, vf = via_pass(q, J, qd_a, amax, vr)
    qrev = q[::-1].copy()
    Jrev = J[::-1].copy()
    Kr, dtr, qddr, qdr, vr_rev = via_pass(qrev, Jrev, -qd_b, amax, vr)
    kf = Kf
    kb = n - Kr
    vb = np.full(n + 1, np.inf)
    for j in range(Kr + 1):
        vb[kb + j] = vr_rev[Kr - j]
    vfx = np.full(n + 1, np.inf)
    for j in range(kf + 1):
        vfx[j] = vf[j]
    ds = L / n
    if kf <= kb:
        join_f, target_f, mid = kf, vr, True
    else:
        if not vb[0] >= v_start * (1 - 1e-9) and kb == 0:
            return PLAN_TOO_SHORT_TO_SLOW, m, r
        if not vfx[n] >= v_end * (1 - 1e-9) and kf == n:
            return PLAN_TOO_SHORT_TO_SPEED_UP, m, r
        off = 0
        for j in range(kf + 1 - kb):
            if vfx[kb + j] >= vb[kb + j]:
                off = j
                break
        kc = kb + off
        join_f, target_f, mid = kc, vb[kc], False
    join_r = kb if mid else join_f
    fwd_dt = dtf[:join_f].copy()
    fwd_qdd = qddf[:join_f].copy()
    fwd_qd = qdf[:join_f].copy()
    if join_f > 0:
        k = join_f - 1
        tnew = retime_interval(q[k + 1] - q[k], qdf[k], J[k + 1], amax, target_f, dtf[k], ds)
        if tnew > 0:
            fwd_dt[k] = tnew
            for c in range(3):
                fwd_qdd[k, c] = 2.0 * (q[k + 1, c] - q[k, c] - qdf[k, c] * tnew) / (tnew * tnew)
        else:  # no feasible retiming: end the forward piece one via point early
            join_f = k
            if not mid:
                join_r = k
    mr = n - join_r
    rdt = np.empty(mr)
    rqdd = np.empty((mr, 3))
    rqd = np.empty((mr, 3))
    for j in range(mr):
        rdt[j] = dtr[mr - 1 - j]
        for c in range(3):
            rqdd[j, c] = qddr[mr - 1 - j, c]
            rqd[j, c] = -qdr[mr - j, c]
    first = 0
    if mid and mr > 0:
        i = mr - 1
        tnew = retime_interval(qrev[i + 1] - qrev[i], qdr[i], Jrev[i + 1], amax, vr, dtr[i], ds)
        if tnew > 0:
            rdt[0] = tnew
            for c in range(3):
                rqdd[0, c] = 2.0 * (qrev[i + 1, c] - qrev[i, c] - qdr[i, c] * tnew) / (tnew * tnew)
                rqd[0, c] = -(qdr[i, c] + rqdd[0, c] * tnew)
        else:  # no feasible retiming: give that interval to the middle piece
            first = 1
            join_r += 1
    # The pieces, and the joint velocities at their ends for the continuity check.
    m0, r0 = m, r
    t = t_start
    prev_v = qd_a.copy()
    prev_dt = 0.0
    ok = True
    if join_f > 0:
        _put_via(kind, t0, pdur, voff, vs, vq, vqd, vqdd, m, r, t, fwd_dt, q, fwd_qd, fwd_qdd, join_f)
        t += pdur[m]
        edge = max(fwd_dt[0], fwd_dt[join_f - 1])
        if _exceeds(fwd_qd[0], prev_v, amax, max(prev_dt, edge)):
            ok = False
        for c in range(3):
            prev_v[c] = fwd_qd[join_f - 1, c] + fwd_qdd[join_f - 1, c] * fwd_dt[join_f - 1]
        prev_dt = edge
        m += 1
        r += join_f
    if mid and join_r > join_f:
        dur = (s[join_r] - s[join_f]) / vr
        kind[m] = PIECE_LINE
        t0[m] = t
        pdur[m] = dur
        for c in range(CART_WIDTH):
            cart[m, c] = 0.0
        for c in range(3):
            cart[m, CART_START + c] = a[c] + s[join_f] * d[c]
            cart[m, CART_DIR + c] = d[c]
        cart[m, CART_SPEED] = vr
        voff[m + 1] = r
        t += dur
        for c in range(3):
            b0[c] = d[c] * vr
        v0 = np.empty(3)
        solve_into(J[join_f], b0[0], b0[1], b0[2], v0)
        edge = ds / vr
        if ok and _exceeds(v0, prev_v, amax, max(prev_dt, edge)):
            ok = False
        solve_into(J[join_r], b0[0], b0[1], b0[2], prev_v)
        prev_dt = edge
        m += 1
    if join_r < n:
        cnt = n - join_r
        _put_via(kind, t0, pdur, voff, vs, vq, vqd, vqdd, m, r, t, rdt[first:], q[join_r:n], rqd[first:],
                 rqdd[first:], cnt)
        edge = max(rdt[first], rdt[first + cnt - 1])
        if ok and _exceeds(rqd[first], prev_v, amax, max(prev_dt, edge)):
            ok = False
        for c in range(3):
            prev_v[c] = rqd[first + cnt - 1, c] + rqdd[first + cnt - 1, c] * rdt[first + cnt - 1]
        prev_dt = edge
        m += 1
        r += cnt
    if ok:
        for c in range(3):
            if not abs(qd_b[c] - prev_v[c]) <= amax[c] * prev_dt + 1e-9:
                ok = False
    if not ok:
        # The chapter's pieces failed to meet: this line runs the profile instead.
        if q1.shape[0] == 0:
            q1, q2, bad = fine_coefficients(a, d, s, links)
            if bad >= 0:
                return PLAN_UNREACHABLE, m0, r0
        st = _put_profile(kind, t0, pdur, cart, voff, vs, vq, vqd, vqdd, m0, r0, t_start, a, d, s, q1, q2,
                          amax, vr, v_start, v_end)
        return st, m0 + 1, r0 + n
    return PLAN_OK, m, r


@numba.njit(cache=True)
def plan_path(
    wp0: FloatArray, corner_wp: NDArray[np.int64], corner_len: FloatArray, corner_arc: FloatArray,
    line_a: FloatArray, line_holds: NDArray[np.bool_], line_len: FloatArray, line_dir: FloatArray,
    line_off: NDArray[np.int64], s: FloatArray, q: FloatArray, J: FloatArray, fine_off: NDArray[np.int64],
    q1: FloatArray, q2: FloatArray, links: FloatArray, corner_velocity: FloatArray, amax: FloatArray, vr: float,
    ts: float,
    kind: NDArray[np.int64], t0: FloatArray, pdur: FloatArray, cart: FloatArray, voff: NDArray[np.int64],
    vs: FloatArray, vq: FloatArray, vqd: FloatArray, vqdd: FloatArray,
) -> tuple[int, int, int, int, float]:
    """The compiled form of :func:`mk3s_gym.planner.plan` on a packed :class:`PathGeometry`.

    Corner c: its waypoint ``corner_wp[c]``, arc length ``corner_len[c]`` (m) and arc
    row ``corner_arc[c]`` (``CART_*`` columns: centre, e1, e2, radius).  Line k (one more
    than the corners): start ``line_a[k]``, whether it holds v_r, length, direction, and
    its via points ``s, q, J[line_off[k]:line_off[k+1]]`` and profile coefficients
    ``q1, q2[fine_off[k]:fine_off[k+1]]`` (none for a line that holds v_r: computed
    if needed); ``links`` (m): the arm's.  ``corner_velocity``: v_t per interior
    waypoint (m/s).  Writes the pieces into the packed arrays (sized for the path:
    4 per line and intervals for every via interval).

    Returns (status, line, pieces, rows, duration s); ``line`` is the line a rejected plan failed on.
    """
    nc = corner_wp.shape[0]
    m = 0
    r = 0
    voff[0] = 0
    t = 0.0
    v_from = 0.0
    for k in range(nc + 1):
        lo, hi = line_off[k], line_off[k + 1]
        flo, fhi = fine_off[k], fine_off[k + 1]
        if k < nc:
            L = corner_len[k]
            nsamp = max(1, int(math.ceil(L / (corner_velocity[corner_wp[k] - 1] * ts) - 1e-9)))
            v_to = L / (nsamp * ts)
        else:
            v_to = 0.0
        st, m, r = plan_line(line_a[k], line_holds[k], line_len[k], line_dir[k], s[lo:hi], q[lo:hi], J[lo:hi],
                             q1[flo:fhi], q2[flo:fhi], links, v_from, v_to, amax, vr, t, kind, t0, pdur, cart, voff, vs, vq,
                             vqd, vqdd, m, r)
        if st != PLAN_OK:
            return st, k, m, r, 0.0
        t = t0[m - 1] + pdur[m - 1]
        if k == nc:
            break
        kind[m] = PIECE_ARC
        t0[m] = t
        pdur[m] = corner_len[k] / v_to
        for c in range(CART_WIDTH):
            cart[m, c] = corner_arc[k, c]
        cart[m, CART_SPEED] = v_to
        voff[m + 1] = r
        t += corner_len[k] / v_to
        m += 1
        v_from = v_to
    return PLAN_OK, nc, m, r, t0[m - 1] + pdur[m - 1]


# --------------------------------------------------------------------------- corners


@numba.njit(cache=True)
def _norm3(v: FloatArray) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


@numba.njit(cache=True)
def interior_angle(a: FloatArray, b: FloatArray, c: FloatArray) -> float:
    """Interior angle ABC (rad) at b: pi for a straight line, 0 for a reversal."""
    u = a - b
    w = c - b
    cosb = (u[0] * w[0] + u[1] * w[1] + u[2] * w[2]) / (_norm3(u) * _norm3(w))
    return math.acos(min(1.0, max(-1.0, cosb)))


@numba.njit(cache=True)
def corner_arc(a: FloatArray, b: FloatArray, c: FloatArray, rho: float,
               k: float) -> tuple[float, float, float, FloatArray, FloatArray, FloatArray]:  # fmt: skip
    """The arc tangent to legs AB and BC at B keeping ``k rho`` (m) from them at its midpoint:
    (beta rad, radius m, tangent length m, centre, e1, e2), as :class:`~mk3s_gym.planner.CornerGeometry`."""
    beta = interior_angle(a, b, c)
    half = 0.5 * beta
    r = k * rho / (1.0 - math.sin(half))
    ua = (a - b) / _norm3(a - b)
    uc = (c - b) / _norm3(c - b)
    bis = ua + uc
    bis = bis / _norm3(bis)
    center = b + bis * (r / math.sin(half))
    tl = r / math.tan(half)
    start = b + ua * tl
    e1 = (start - center) / r
    return beta, r, tl, center, e1, -ua


# --------------------------------------------------------------------------- path geometry

#: Status codes of :func:`path_geometry_kernel`.
GEO_OK, GEO_NOT_HELD, GEO_INVALID, GEO_NOT_FIT = 0, 1, 2, 3
#: Columns of a corner's row in :func:`path_geometry_kernel`: interior angle (rad), radius (m),
#: tangent length (m), the clearance it was built for (m), centre, e1, e2, start and end (3 columns each).
GC_BETA, GC_RADIUS, GC_TANGENT, GC_RHO, GC_CENTER, GC_E1, GC_E2, GC_START, GC_END = 0, 1, 2, 3, 4, 7, 10, 13, 16
#: Width of a corner's row.
GC_WIDTH = 19


@numba.njit(cache=True)
def joint1_limit_crossing(wp: FloatArray) -> int:
    """The first segment of the polyline ``wp`` (m) that passes behind the base through joint 1's
    limit theta1 = +-pi (the half-plane y = 0, x < 0, where atan2 wraps by 2 pi), or -1.  A
    waypoint on that half-plane counts as atan2 takes it: theta1 = pi at y = +0, -pi at y = -0."""
    for i in range(wp.shape[0] - 1):
        ya, yb = wp[i, 1], wp[i + 1, 1]
        if (math.copysign(1.0, ya) > 0.0) == (math.copysign(1.0, yb) > 0.0):
            continue
        if joint1_crossing_x(wp[i], wp[i + 1]) < 0.0:
            return i
    return -1


@numba.njit(cache=True)
def base_axis_crossing(wp: FloatArray) -> int:
    """The first segment of ``wp`` (m) whose interior passes through the base axis x = y = 0, where
    theta1 is undefined (it turns by pi at once), or -1.  Its ends are checked as waypoints."""
    for i in range(wp.shape[0] - 1):
        ax, ay, bx, by = wp[i, 0], wp[i, 1], wp[i + 1, 0], wp[i + 1, 1]
        if ax * by - ay * bx == 0.0 and ax * bx + ay * by < 0.0:
            return i
    return -1


@numba.njit(cache=True)
def joint1_crossing_x(a: FloatArray, b: FloatArray) -> float:
    """Where segment a -> b (m) meets the plane y = 0: its x (m); the smaller x where both ends
    lie on that plane."""
    d = a[1] - b[1]
    if d == 0.0:
        return min(a[0], b[0])
    return a[0] + (a[1] / d) * (b[0] - a[0])


@numba.njit(cache=True)
def path_geometry_kernel(
    wp: FloatArray, links: FloatArray, rho_c: float, k: float, via_spacing: float, vr: float, amax: FloatArray,
    min_segment: float, collinear_turn: float, min_interior: float, fit_share: float, stop_unheld: bool,
    need_fit: bool,
) -> tuple[int, FloatArray, FloatArray, NDArray[np.int64], FloatArray, FloatArray, FloatArray,
           NDArray[np.int64], FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:  # fmt: skip
    """:func:`~mk3s_gym.planner.path_geometry` of a polyline in one call, without the profile
    coefficients (the caller adds them to the lines the joints cannot hold at ``vr``).

    Every value is computed as the Python planner computes it, operation for operation (the row
    norms as ``sqrt((x^2 + y^2) + z^2)``, a vector's norm as ``sqrt(x^2 + y^2 + z^2)``, as numpy
    evaluates them), so the two agree bit for bit (the tests check it).

    Returns
    -------
    status : int
        ``GEO_OK``; ``GEO_NOT_HELD`` when ``stop_unheld`` and a line's demand at ``vr`` exceeds a
        limit (the lines after it are not computed); ``GEO_NOT_FIT`` when ``need_fit`` and the arcs
        at the full clearance would not leave part of every segment
        (:func:`~mk3s_gym.planner.arcs_fit_at_full_tolerance` False; nothing after is computed);
        ``GEO_INVALID`` for a path the planner rejects (repeated or unreachable points, a segment
        through joint 1's limit, a reversal corner: the caller names the error).
    seglen : ndarray, shape (n - 1,)
        Segment lengths (m).
    q_wp : ndarray, shape (n, 3)
        Joint angles at the waypoints (rad).
    corner_index : ndarray of int, shape (nc,)
        The real corners' waypoint indices.
    corner : ndarray, shape (nc, GC_WIDTH)
        Their ``GC_*`` rows.
    line_len, line_dir : ndarray, shapes (nc + 1,) and (nc + 1, 3)
        Per line between corners: length (m) and unit direction.
    line_n : ndarray of int, shape (nc + 1,)
        Via intervals per line.
    s, q, J : ndarray
        The lines' via arc lengths (m), joint angles (rad) and Jacobians, concatenated
        (``line_n + 1`` rows per line).
    cl : ndarray, shape (nc + 1, 3)
        Peak ``|J^-1 (-Jdot q' q')|`` per line and joint (rad/m^2).
    holds : ndarray of bool, shape (nc + 1,)
        ``vr^2 cl <= amax`` on every joint.
    """
    n = wp.shape[0]
    e1d = np.empty(0)
    e2d = np.empty((0, 3))
    e3d = np.empty((0, 3, 3))
    ei = np.empty(0, dtype=np.int64)
    eb = np.empty(0, dtype=np.bool_)
    seglen = np.empty(n - 1)
    for i in range(n - 1):
        dx, dy, dz = wp[i + 1, 0] - wp[i, 0], wp[i + 1, 1] - wp[i, 1], wp[i + 1, 2] - wp[i, 2]
        seglen[i] = math.sqrt((dx * dx + dy * dy) + dz * dz)
        if seglen[i] < min_segment:
            return GEO_INVALID, seglen, e2d, ei, e2d, e1d, e2d, ei, e1d, e2d, e3d, e2d, eb
    q_wp, _, bad = ik_jac_batch(wp, links)
    if bad >= 0 or base_axis_crossing(wp) >= 0 or joint1_limit_crossing(wp) >= 0:
        return GEO_INVALID, seglen, q_wp, ei, e2d, e1d, e2d, ei, e1d, e2d, e3d, e2d, eb
    # The arcs at the full clearance (None where collinear), then shrunk where they would not fit.
    full = np.zeros((n, GC_WIDTH))
    real = np.zeros(n, dtype=np.bool_)
    used = np.zeros(n - 1)
    for i in range(1, n - 1):
        beta = interior_angle(wp[i - 1], wp[i], wp[i + 1])
        if math.pi - beta < collinear_turn:
            continue
        if beta < min_interior:
            return GEO_INVALID, seglen, q_wp, ei, e2d, e1d, e2d, ei, e1d, e2d, e3d, e2d, eb
        _corner_row(wp, i, rho_c, k, full[i])
        real[i] = True
        used[i - 1] += full[i, GC_TANGENT]
        used[i] += full[i, GC_TANGENT]
    if need_fit:
        for i in range(n - 1):
            if not used[i] < seglen[i]:
                return GEO_NOT_FIT, seglen, q_wp, ei, e2d, e1d, e2d, ei, e1d, e2d, e3d, e2d, eb
    scale = np.ones(n - 1)
    for i in range(n - 1):
        if used[i] >= seglen[i]:
            scale[i] = fit_share * seglen[i] / max(used[i], 1e-300)
    nc = 0
    for i in range(1, n - 1):
        nc += real[i]
    corner_index = np.empty(nc, dtype=np.int64)
    corner = np.empty((nc, GC_WIDTH))
    c = 0
    for i in range(1, n - 1):
        if not real[i]:
            continue
        f = min(scale[i - 1], scale[i])
        if f >= 1.0:
            corner[c] = full[i]
        else:
            _corner_row(wp, i, rho_c * f, k, corner[c])
        corner_index[c] = i
        c += 1
    # Lines: start to the first arc's entry, arc exits to the next entries, the last exit to the end.
    nl = nc + 1
    ends = np.empty((2 * nl, 3))
    ends[0] = wp[0]
    for c in range(nc):
        ends[2 * c + 1] = corner[c, GC_START : GC_START + 3]
        ends[2 * c + 2] = corner[c, GC_END : GC_END + 3]
    ends[2 * nl - 1] = wp[n - 1]
    line_len = np.empty(nl)
    line_dir = np.empty((nl, 3))
    line_n = np.empty(nl, dtype=np.int64)
    rows = 0
    for m in range(nl):
        a, b = ends[2 * m], ends[2 * m + 1]
        dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
        L = math.sqrt(dx * dx + dy * dy + dz * dz)
        line_len[m] = L
        line_dir[m, 0], line_dir[m, 1], line_dir[m, 2] = dx / L, dy / L, dz / L
        line_n[m] = max(1, int(math.ceil(L / via_spacing)))
        rows += line_n[m] + 1
    s = np.empty(rows)
    q = np.empty((rows, 3))
    J = np.empty((rows, 3, 3))
    cl = np.zeros((nl, 3))
    holds = np.zeros(nl, dtype=np.bool_)
    vv = vr * vr
    o = 0
    for m in range(nl):
        nm = line_n[m]
        L = line_len[m]
        sm = s[o : o + nm + 1]
        step = L / nm
        for j in range(nm + 1):
            sm[j] = j * step
        sm[nm] = L
        qm, Jm, cm, bad = line_prep(ends[2 * m], line_dir[m], sm, links)
        if bad >= 0:
            return GEO_INVALID, seglen, q_wp, ei, e2d, e1d, e2d, ei, e1d, e2d, e3d, e2d, eb
        q[o : o + nm + 1] = qm
        J[o : o + nm + 1] = Jm
        cl[m] = cm
        holds[m] = vv * cm[0] <= amax[0] and vv * cm[1] <= amax[1] and vv * cm[2] <= amax[2]
        if stop_unheld and not holds[m]:
            return GEO_NOT_HELD, seglen, q_wp, corner_index, corner, line_len, line_dir, line_n, s, q, J, cl, holds
        o += nm + 1
    return GEO_OK, seglen, q_wp, corner_index, corner, line_len, line_dir, line_n, s, q, J, cl, holds


@numba.njit(cache=True)
def _corner_row(wp: FloatArray, i: int, rho: float, k: float, row: FloatArray) -> None:
    """The ``GC_*`` row of the arc at waypoint i for the clearance ``rho`` (m): :func:`corner_arc`, its
    start ``center + r e1`` and its end ``center + r (cos(angle) e1 + sin(angle) e2)``."""
    beta, r, tl, center, e1, e2 = corner_arc(wp[i - 1], wp[i], wp[i + 1], rho, k)
    angle = math.pi - beta
    sn, cs = sincos(angle)
    row[GC_BETA] = beta
    row[GC_RADIUS] = r
    row[GC_TANGENT] = tl
    row[GC_RHO] = rho
    for j in range(3):
        row[GC_CENTER + j] = center[j]
        row[GC_E1 + j] = e1[j]
        row[GC_E2 + j] = e2[j]
        row[GC_START + j] = center[j] + r * e1[j]
        row[GC_END + j] = center[j] + r * (cs * e1[j] + sn * e2[j])
