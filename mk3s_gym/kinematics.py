# ruff: noqa: E501
"""Compiled (numba) kinematics of the arm, point by point, for the hot paths.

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

from .trig import sincos

FloatArray = NDArray[np.float64]


@numba.njit(cache=True, inline="always")
def fk_scalar(s1: float, c1: float, s2: float, c2: float, s23: float, c23: float, L1: float, L2: float,
              L3: float) -> tuple[float, float, float]:  # fmt: skip
    """End-effector position (m) from the joints' sines and cosines (eq. 1), in scalars."""
    R = L1 + L2 * s2 + L3 * s23
    return R * c1, R * s1, L2 * c2 + L3 * c23


@numba.njit(cache=True, inline="always")
def jac_scalar(s1: float, c1: float, s2: float, c2: float, s23: float, c23: float, L1: float, L2: float,
               L3: float):  # type: ignore[no-untyped-def]
    """The Jacobian (m/rad, eq. 2) from the joints' sines and cosines, row by row: 9 scalars. The hot
    loops keep them in registers (through an array the compiler reloads them after every store)."""
    R = L1 + L2 * s2 + L3 * s23
    Z = L2 * c2 + L3 * c23
    return (-s1 * R, c1 * Z, L3 * c1 * c23,
            c1 * R, s1 * Z, L3 * s1 * c23,
            0.0, -L2 * s2 - L3 * s23, -L3 * s23)  # fmt: skip


@numba.njit(cache=True, inline="always")
def jac_trig(tr: FloatArray, links: FloatArray, J: FloatArray) -> None:
    """:func:`jac_scalar` of tr = (s1, c1, s2, c2, s23, c23) into J (3, 3)."""
    (J[0, 0], J[0, 1], J[0, 2], J[1, 0], J[1, 1], J[1, 2], J[2, 0], J[2, 1], J[2, 2]) = jac_scalar(
        tr[0], tr[1], tr[2], tr[3], tr[4], tr[5], links[0], links[1], links[2]
    )


@numba.njit(cache=True, inline="always")
def solve_into(a: FloatArray, b0: float, b1: float, b2: float, x: FloatArray) -> None:
    m00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    m01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    m02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    inv = 1.0 / (a[0, 0] * m00 + a[0, 1] * m01 + a[0, 2] * m02)
    x[0] = inv * (m00 * b0 + (a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]) * b1 + (a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]) * b2)
    x[1] = inv * (m01 * b0 + (a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]) * b1 + (a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]) * b2)
    x[2] = inv * (m02 * b0 + (a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]) * b1 + (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]) * b2)


@numba.njit(cache=True, inline="always")
def ik_scalar(x: float, y: float, z: float, L1: float, L2: float, L3: float):  # type: ignore[no-untyped-def]
    """IK on the elbow branch theta3 > 0 in scalars: ``(ok, t1, t2, t3, s1, c1, s2, c2, s23, c23)``,
    the sines and cosines found algebraically, without further sin/cos calls; ``ok`` False (and
    the rest zero) if unreachable.  The hot loops keep these in registers rather than arrays."""
    rxy = math.hypot(x, y)
    r = rxy - L1
    d2 = r * r + z * z
    c3 = (d2 - L2 * L2 - L3 * L3) / (2.0 * L2 * L3)
    if not (abs(c3) < 1.0) or not (rxy > 0.0):
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    s3 = math.sqrt(1.0 - c3 * c3)
    d = math.sqrt(d2)
    t1 = math.atan2(y, x)
    t2 = math.atan2(r, z) - math.atan2(L3 * s3, L2 + L3 * c3)
    t3 = math.acos(c3)
    # theta2 = alpha - beta with alpha = atan2(r, z), beta = atan2(L3 s3, L2 + L3 c3); both radii are d.
    sa, ca = r / d, z / d
    sb, cb = L3 * s3 / d, (L2 + L3 * c3) / d
    s2 = sa * cb - ca * sb
    c2 = ca * cb + sa * sb
    return True, t1, t2, t3, y / rxy, x / rxy, s2, c2, s2 * c3 + c2 * s3, c2 * c3 - s2 * s3


@numba.njit(cache=True, inline="always")
def ik_trig(x: float, y: float, z: float, links: FloatArray, q: FloatArray, tr: FloatArray) -> bool:
    """:func:`ik_scalar` into arrays: q (3,) the joint angles and tr = (s1, c1, s2, c2, s23, c23).
    False (q and tr untouched) if unreachable."""
    ok, t1, t2, t3, s1, c1, s2, c2, s23, c23 = ik_scalar(x, y, z, links[0], links[1], links[2])
    if not ok:
        return False
    q[0], q[1], q[2] = t1, t2, t3
    tr[0], tr[1], tr[2], tr[3], tr[4], tr[5] = s1, c1, s2, c2, s23, c23
    return True


@numba.njit(cache=True, inline="always")
def jdot_trig(tr: FloatArray, w1: float, w2: float, w3: float, links: FloatArray, out: FloatArray) -> None:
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
        if not ik_trig(p[k, 0], p[k, 1], p[k, 2], links, q[k], tr):
            return q, J, k
        jac_trig(tr, links, J[k])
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
        if not ik_trig(p[k, 0], p[k, 1], p[k, 2], links, q[k], tr):
            return q, qd, qdd, k
        jac_trig(tr, links, J)
        solve_into(J, pd[k, 0], pd[k, 1], pd[k, 2], qd[k])
        jdot_trig(tr, qd[k, 0], qd[k, 1], qd[k, 2], links, h)
        solve_into(J, pdd[k, 0] - h[0], pdd[k, 1] - h[1], pdd[k, 2] - h[2], qdd[k])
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
    L1, L2, L3 = links[0], links[1], links[2]
    for k in range(n):
        s1, c1 = sincos(q[k, 0])
        s2, c2 = sincos(q[k, 1])
        s23, c23 = sincos(q[k, 1] + q[k, 2])
        w0, w1, w2 = qd[k, 0], qd[k, 1], qd[k, 2]
        p[k, 0], p[k, 1], p[k, 2] = fk_scalar(s1, c1, s2, c2, s23, c23, L1, L2, L3)
        j00, j01, j02, j10, j11, j12, j20, j21, j22 = jac_scalar(s1, c1, s2, c2, s23, c23, L1, L2, L3)
        v[k, 0] = j00 * w0 + j01 * w1 + j02 * w2
        v[k, 1] = j10 * w0 + j11 * w1 + j12 * w2
        v[k, 2] = j20 * w0 + j21 * w1 + j22 * w2


@numba.njit(cache=True)
def largest_singular_value_estimates(J: FloatArray) -> FloatArray:
    """The largest singular value of each J (N, 3, 3), m/rad, in closed form: the square root of the
    largest eigenvalue of J^T J (the trigonometric solution of its cubic).  Within about 1e-10
    relative of LAPACK's (1e-8 where singular values repeat), not equal to it: use it to find
    where the largest one is, not as its value."""
    n = J.shape[0]
    out = np.empty(n)
    A = np.empty((3, 3))
    for k in range(n):
        for i in range(3):
            for j in range(3):
                A[i, j] = J[k, 0, i] * J[k, 0, j] + J[k, 1, i] * J[k, 1, j] + J[k, 2, i] * J[k, 2, j]
        q = (A[0, 0] + A[1, 1] + A[2, 2]) / 3.0
        p1 = A[0, 1] ** 2 + A[0, 2] ** 2 + A[1, 2] ** 2
        p2 = (A[0, 0] - q) ** 2 + (A[1, 1] - q) ** 2 + (A[2, 2] - q) ** 2 + 2.0 * p1
        p = math.sqrt(p2 / 6.0)
        if p == 0.0:
            lam = q
        else:
            b00, b11, b22 = (A[0, 0] - q) / p, (A[1, 1] - q) / p, (A[2, 2] - q) / p
            b01, b02, b12 = A[0, 1] / p, A[0, 2] / p, A[1, 2] / p
            r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
            r = min(1.0, max(-1.0, r))
            lam = q + 2.0 * p * math.cos(math.acos(r) / 3.0)
        out[k] = math.sqrt(max(lam, 0.0))
    return out


@numba.njit(cache=True)
def solve_one(J: FloatArray, b: FloatArray) -> FloatArray:
    """x with J x = b for one 3x3 system."""
    x = np.empty(3)
    solve_into(J, b[0], b[1], b[2], x)
    return x

