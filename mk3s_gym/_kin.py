# ruff: noqa: E501
"""Compiled (numba) per-sample kinematics for the hot paths.

These mirror :func:`mk3s_gym.arm.fk`, :func:`~mk3s_gym.arm.jacobian`,
:func:`~mk3s_gym.arm.ik` and :func:`~mk3s_gym.arm.jdot_qd` point by point;
the test suite checks them against those numpy references.  ``links`` is
``(L1, L2, L3)`` in m as a float64 array.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@numba.njit(cache=True, inline="always")
def _trig_q(t1: float, t2: float, t3: float, tr: FloatArray) -> None:
    """tr = (s1, c1, s2, c2, s23, c23) of joint angles."""
    tr[0], tr[1] = math.sin(t1), math.cos(t1)
    tr[2], tr[3] = math.sin(t2), math.cos(t2)
    tr[4], tr[5] = math.sin(t2 + t3), math.cos(t2 + t3)


@numba.njit(cache=True, inline="always")
def _jac_trig(tr: FloatArray, links: FloatArray, J: FloatArray) -> None:
    L1, L2, L3 = links[0], links[1], links[2]
    s1, c1, s2, c2, s23, c23 = tr[0], tr[1], tr[2], tr[3], tr[4], tr[5]
    R = L1 + L2 * s2 + L3 * s23
    Z = L2 * c2 + L3 * c23
    J[0, 0] = -s1 * R
    J[0, 1] = c1 * Z
    J[0, 2] = L3 * c1 * c23
    J[1, 0] = c1 * R
    J[1, 1] = s1 * Z
    J[1, 2] = L3 * s1 * c23
    J[2, 0] = 0.0
    J[2, 1] = -L2 * s2 - L3 * s23
    J[2, 2] = -L3 * s23


@numba.njit(cache=True, inline="always")
def _solve_into(a: FloatArray, b0: float, b1: float, b2: float, x: FloatArray) -> None:
    m00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    m01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    m02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    inv = 1.0 / (a[0, 0] * m00 + a[0, 1] * m01 + a[0, 2] * m02)
    x[0] = inv * (m00 * b0 + (a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]) * b1 + (a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]) * b2)
    x[1] = inv * (m01 * b0 + (a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]) * b1 + (a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]) * b2)
    x[2] = inv * (m02 * b0 + (a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]) * b1 + (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]) * b2)


@numba.njit(cache=True, inline="always")
def _ik_trig(x: float, y: float, z: float, links: FloatArray, q: FloatArray, tr: FloatArray) -> bool:
    """IK on the elbow branch theta3 > 0; also fills tr = (s1, c1, s2, c2, s23, c23)
    algebraically, without further sin/cos calls.  False if unreachable."""
    L1, L2, L3 = links[0], links[1], links[2]
    rxy = math.hypot(x, y)
    r = rxy - L1
    d2 = r * r + z * z
    c3 = (d2 - L2 * L2 - L3 * L3) / (2.0 * L2 * L3)
    if not (abs(c3) < 1.0) or not (rxy > 0.0):
        return False
    s3 = math.sqrt(1.0 - c3 * c3)
    d = math.sqrt(d2)
    q[0] = math.atan2(y, x)
    q[1] = math.atan2(r, z) - math.atan2(L3 * s3, L2 + L3 * c3)
    q[2] = math.acos(c3)
    # theta2 = alpha - beta with alpha = atan2(r, z), beta = atan2(L3 s3, L2 + L3 c3); both radii are d.
    sa, ca = r / d, z / d
    sb, cb = L3 * s3 / d, (L2 + L3 * c3) / d
    s2 = sa * cb - ca * sb
    c2 = ca * cb + sa * sb
    tr[0], tr[1] = y / rxy, x / rxy
    tr[2], tr[3] = s2, c2
    tr[4], tr[5] = s2 * c3 + c2 * s3, c2 * c3 - s2 * s3
    return True


@numba.njit(cache=True, inline="always")
def _jdot_trig(tr: FloatArray, w1: float, w2: float, w3: float, links: FloatArray, out: FloatArray) -> None:
    L1, L2, L3 = links[0], links[1], links[2]
    s1, c1, s2, c2, s23, c23 = tr[0], tr[1], tr[2], tr[3], tr[4], tr[5]
    w23 = w2 + w3
    R = L1 + L2 * s2 + L3 * s23
    Rd = L2 * c2 * w2 + L3 * c23 * w23
    Rdd0 = -L2 * s2 * w2 * w2 - L3 * s23 * w23 * w23
    out[0] = -2.0 * s1 * w1 * Rd - R * c1 * w1 * w1 + c1 * Rdd0
    out[1] = 2.0 * c1 * w1 * Rd - R * s1 * w1 * w1 + s1 * Rdd0
    out[2] = -L2 * c2 * w2 * w2 - L3 * c23 * w23 * w23


@numba.njit(cache=True)
def ik_jac_batch(p: FloatArray, links: FloatArray) -> tuple[FloatArray, FloatArray, int]:
    """IK and Jacobian of each point; the third value is the first unreachable index or -1."""
    n = p.shape[0]
    q = np.empty((n, 3))
    J = np.empty((n, 3, 3))
    tr = np.empty(6)
    for k in range(n):
        if not _ik_trig(p[k, 0], p[k, 1], p[k, 2], links, q[k], tr):
            return q, J, k
        _jac_trig(tr, links, J[k])
    return q, J, -1


@numba.njit(cache=True)
def cartesian_to_joint(p: FloatArray, pd: FloatArray, pdd: FloatArray,
                       links: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, int]:  # fmt: skip
    """Joint position, velocity and acceleration along a Cartesian motion.

    ``qd = J^-1 pd`` and ``qdd = J^-1 (pdd - Jdot qd)``.  The last value is
    the first unreachable index or -1.
    """
    n = p.shape[0]
    q = np.empty((n, 3))
    qd = np.empty((n, 3))
    qdd = np.empty((n, 3))
    J = np.empty((3, 3))
    h = np.empty(3)
    tr = np.empty(6)
    for k in range(n):
        if not _ik_trig(p[k, 0], p[k, 1], p[k, 2], links, q[k], tr):
            return q, qd, qdd, k
        _jac_trig(tr, links, J)
        _solve_into(J, pd[k, 0], pd[k, 1], pd[k, 2], qd[k])
        _jdot_trig(tr, qd[k, 0], qd[k, 1], qd[k, 2], links, h)
        _solve_into(J, pdd[k, 0] - h[0], pdd[k, 1] - h[1], pdd[k, 2] - h[2], qdd[k])
    return q, qd, qdd, -1


@numba.njit(cache=True)
def fk_velocity(q: FloatArray, qd: FloatArray, links: FloatArray) -> tuple[FloatArray, FloatArray]:
    """End-effector position (m) and Cartesian velocity ``J qd`` (m/s) of each sample."""
    n = q.shape[0]
    p = np.empty((n, 3))
    v = np.empty((n, 3))
    fk_velocity_into(q, qd, links, p, v)
    return p, v


@numba.njit(cache=True)
def fk_velocity_into(q: FloatArray, qd: FloatArray, links: FloatArray, p: FloatArray, v: FloatArray) -> None:
    """:func:`fk_velocity` writing into ``p`` and ``v``."""
    n = q.shape[0]
    J = np.empty((3, 3))
    tr = np.empty(6)
    L1, L2, L3 = links[0], links[1], links[2]
    for k in range(n):
        _trig_q(q[k, 0], q[k, 1], q[k, 2], tr)
        _jac_trig(tr, links, J)
        R = L1 + L2 * tr[2] + L3 * tr[4]
        p[k, 0] = R * tr[1]
        p[k, 1] = R * tr[0]
        p[k, 2] = L2 * tr[3] + L3 * tr[5]
        for i in range(3):
            v[k, i] = J[i, 0] * qd[k, 0] + J[i, 1] * qd[k, 1] + J[i, 2] * qd[k, 2]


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
        if not _ik_trig(a[0] + s[k] * d[0], a[1] + s[k] * d[1], a[2] + s[k] * d[2], links, q[k], tr):
            return q, J, cmax, k
        _jac_trig(tr, links, J[k])
        _solve_into(J[k], d[0], d[1], d[2], q1)
        _jdot_trig(tr, q1[0], q1[1], q1[2], links, h)
        _solve_into(J[k], -h[0], -h[1], -h[2], c)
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
            c, s = math.cos(phi), math.sin(phi)
            for i in range(3):
                p[k, i] = center[i] + radius * (c * e1[i] + s * e2[i])
                pd[k, i] = v * (-s * e1[i] + c * e2[i])
                pdd[i] = -(v * v / radius) * (c * e1[i] + s * e2[i])
        else:
            for i in range(3):
                p[k, i] = start[i] + v * tau[k] * direction[i]
                pd[k, i] = v * direction[i]
        if not _ik_trig(p[k, 0], p[k, 1], p[k, 2], links, q[k], tr):
            return k
        _jac_trig(tr, links, J)
        _solve_into(J, pd[k, 0], pd[k, 1], pd[k, 2], qd[k])
        _jdot_trig(tr, qd[k, 0], qd[k, 1], qd[k, 2], links, h)
        _solve_into(J, pdd[0] - h[0], pdd[1] - h[1], pdd[2] - h[2], qdd[k])
    return -1


@numba.njit(cache=True)
def solve_one(J: FloatArray, b: FloatArray) -> FloatArray:
    """x with J x = b for one 3x3 system."""
    x = np.empty(3)
    _solve_into(J, b[0], b[1], b[2], x)
    return x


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
    J = np.empty((3, 3))
    h = np.empty(3)
    tr = np.empty(6)
    pdd = np.zeros(3)
    w = np.zeros(3)  # end-effector velocity of the current sample (m/s)
    i = 0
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
        if kind[i] == 0:
            lo, hi = voff[i], voff[i + 1]
            r = lo + np.searchsorted(vstart[lo:hi], tau, side="right") - 1
            r = min(max(r, lo), hi - 1)
            dt = tau - vstart[r]
            for c in range(3):
                a = vqdd[r, c]
                q[k, c] = vq[r, c] + vqd[r, c] * dt + 0.5 * a * dt * dt
                if derivatives:
                    qdd[k, c] = a
                    qd[k, c] = vqd[r, c] + a * dt
            _trig_q(q[k, 0], q[k, 1], q[k, 2], tr)
            R = links[0] + links[1] * tr[2] + links[2] * tr[4]
            p[k, 0] = R * tr[1]
            p[k, 1] = R * tr[0]
            p[k, 2] = links[1] * tr[3] + links[2] * tr[5]
            if derivatives:
                _jac_trig(tr, links, J)
                for c in range(3):
                    pd[k, c] = J[c, 0] * qd[k, 0] + J[c, 1] * qd[k, 1] + J[c, 2] * qd[k, 2]
            continue
        v = cart[i, 16]
        if kind[i] == 3:
            lo, hi = voff[i], voff[i + 1]
            r = lo + np.searchsorted(vstart[lo:hi], tau, side="right") - 1
            r = min(max(r, lo), hi - 1)
            dt = tau - vstart[r]
            sd = vq[r, 1] + vq[r, 2] * dt
            sp = vq[r, 0] + vq[r, 1] * dt + 0.5 * vq[r, 2] * dt * dt
            for c in range(3):
                p[k, c] = cart[i, c] + sp * cart[i, 3 + c]
                w[c] = sd * cart[i, 3 + c]
                pdd[c] = vq[r, 2] * cart[i, 3 + c]
        elif kind[i] == 2:
            radius = cart[i, 15]
            phi = v * tau / radius
            cs, sn = math.cos(phi), math.sin(phi)
            for c in range(3):
                u1, u2 = cart[i, 9 + c], cart[i, 12 + c]
                p[k, c] = cart[i, 6 + c] + radius * (cs * u1 + sn * u2)
                w[c] = v * (-sn * u1 + cs * u2)
                pdd[c] = -(v * v / radius) * (cs * u1 + sn * u2)
        else:
            for c in range(3):
                p[k, c] = cart[i, c] + v * tau * cart[i, 3 + c]
                w[c] = v * cart[i, 3 + c]
                pdd[c] = 0.0
        if not _ik_trig(p[k, 0], p[k, 1], p[k, 2], links, q[k], tr):
            return k
        if derivatives:
            for c in range(3):
                pd[k, c] = w[c]
            _jac_trig(tr, links, J)
            _solve_into(J, w[0], w[1], w[2], qd[k])
            _jdot_trig(tr, qd[k, 0], qd[k, 1], qd[k, 2], links, h)
            _solve_into(J, pdd[0] - h[0], pdd[1] - h[1], pdd[2] - h[2], qdd[k])
    return -1
