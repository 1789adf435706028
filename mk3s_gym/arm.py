"""Kinematics of the 3-DOF Performer MK-3s arm (chapter eqs. 1-2).

All functions are pure and work on arrays with a trailing axis of 3: joint
angles ``q`` (rad) of shape ``(..., 3)`` and positions ``p`` (m) of shape
``(..., 3)``.  The link lengths are not published anywhere; docs/deviations.md §5 fixes
the assumed values L1 = 0.10 m, L2 = L3 = 0.25 m, which live in
``configs/robot.yaml``, not here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray

from . import libm
from .defaults import packaged

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ArmParams:
    """Link lengths of the arm.

    Attributes
    ----------
    links : tuple of float
        ``(L1, L2, L3)`` in m.  L1 is the horizontal shoulder offset, L2 the
        upper arm and L3 the forearm (chapter Fig. 1, eq. 1).
    """

    # Default: configs/robot.yaml (mk3s_gym.defaults), so the lengths live in one place.
    links: tuple[float, float, float] = field(default_factory=lambda: packaged().links)

    def __post_init__(self) -> None:
        if len(self.links) != 3:
            raise ValueError(f"links must hold 3 lengths (m), got {self.links!r}")
        for name, v in zip(("L1", "L2", "L3"), self.links):
            if not np.isfinite(v) or v <= 0.0:
                raise ValueError(f"link length {name} = {v!r} m must be a positive finite number")


def _trailing3(a: FloatArray, what: str) -> FloatArray:
    """``a`` as a float array, or ValueError unless its trailing axis has length 3 (one entry per joint
    or axis): a longer one would be truncated silently, a shorter one fail with an IndexError."""
    a = np.asarray(a, dtype=float)
    if a.shape[-1:] != (3,):
        raise ValueError(f"{what} must have a trailing axis of 3, got shape {a.shape}")
    return a


def _trig(q: FloatArray) -> tuple[FloatArray, ...]:
    q = _trailing3(q, "joint angles q (rad)")
    t1, t2, t3 = q[..., 0], q[..., 1], q[..., 2]
    return np.sin(t1), np.cos(t1), np.sin(t2), np.cos(t2), np.sin(t2 + t3), np.cos(t2 + t3)


def fk(q: FloatArray, arm: ArmParams) -> FloatArray:
    """Forward kinematics, eq. (1).

    Parameters
    ----------
    q : array_like, shape (..., 3)
        Joint angles (rad).
    arm : ArmParams

    Returns
    -------
    p : ndarray, shape (..., 3)
        End-effector position (m).

    Raises
    ------
    ValueError
        If the trailing axis of ``q`` is not 3.
    """
    L1, L2, L3 = arm.links
    s1, c1, s2, c2, s23, c23 = _trig(q)
    R = L1 + L2 * s2 + L3 * s23
    return np.stack((R * c1, R * s1, L2 * c2 + L3 * c23), axis=-1)


def jacobian(q: FloatArray, arm: ArmParams) -> FloatArray:
    """Analytic Jacobian dp/dq, eq. (2).

    Parameters
    ----------
    q : array_like, shape (..., 3)
        Joint angles (rad).

    Returns
    -------
    J : ndarray, shape (..., 3, 3)
        ``J[..., i, j] = d p_i / d q_j`` (m/rad).

    Raises
    ------
    ValueError
        If the trailing axis of ``q`` is not 3.
    """
    L1, L2, L3 = arm.links
    s1, c1, s2, c2, s23, c23 = _trig(q)
    R = L1 + L2 * s2 + L3 * s23
    Z = L2 * c2 + L3 * c23
    J = np.empty(np.shape(R) + (3, 3))
    J[..., 0, 0] = -s1 * R
    J[..., 0, 1] = c1 * Z
    J[..., 0, 2] = L3 * c1 * c23
    J[..., 1, 0] = c1 * R
    J[..., 1, 1] = s1 * Z
    J[..., 1, 2] = L3 * s1 * c23
    J[..., 2, 0] = 0.0
    J[..., 2, 1] = -L2 * s2 - L3 * s23
    J[..., 2, 2] = -L3 * s23
    return J


def jdot_qd(q: FloatArray, qd: FloatArray, arm: ArmParams) -> FloatArray:
    """The velocity-product term ``Jdot(q, qd) @ qd`` (m/s^2).

    It is the end-effector acceleration produced by joint velocity alone
    (zero joint acceleration), so that ``pdd = J qdd + jdot_qd``.

    Parameters
    ----------
    q, qd : array_like, shape (..., 3)
        Joint angles (rad) and joint velocities (rad/s).

    Returns
    -------
    ndarray, shape (..., 3)

    Raises
    ------
    ValueError
        If the trailing axis of ``q`` or ``qd`` is not 3.
    """
    L1, L2, L3 = arm.links
    s1, c1, s2, c2, s23, c23 = _trig(q)
    qd = _trailing3(qd, "joint velocities qd (rad/s)")
    w1, w2, w23 = qd[..., 0], qd[..., 1], qd[..., 1] + qd[..., 2]
    R = L1 + L2 * s2 + L3 * s23
    Rd = L2 * c2 * w2 + L3 * c23 * w23
    Rdd0 = -L2 * s2 * w2**2 - L3 * s23 * w23**2
    Zdd0 = -L2 * c2 * w2**2 - L3 * c23 * w23**2
    x = -2.0 * s1 * w1 * Rd - R * c1 * w1**2 + c1 * Rdd0
    y = 2.0 * c1 * w1 * Rd - R * s1 * w1**2 + s1 * Rdd0
    return np.stack((x, y, Zdd0), axis=-1)


def ik(p: FloatArray, arm: ArmParams) -> FloatArray:
    """Closed-form inverse kinematics on the elbow branch theta3 > 0.

    Parameters
    ----------
    p : array_like, shape (..., 3)
        End-effector positions (m).

    Returns
    -------
    q : ndarray, shape (..., 3)
        Joint angles (rad) with ``theta3`` in (0, pi).

    Raises
    ------
    ValueError
        If a point is outside the workspace (or on its boundary, where the
        elbow branch is singular).  The message names the first such point
        and how far outside it lies (m).
    """
    L1, L2, L3 = arm.links
    p = np.asarray(p, dtype=float)
    if p.shape[-1:] != (3,):
        raise ValueError(f"positions must have a trailing axis of 3 (x, y, z in m), got shape {p.shape}")
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    rxy = libm.hypot(x, y)
    r = rxy - L1
    d2 = r * r + z * z
    cos3 = (d2 - L2 * L2 - L3 * L3) / (2.0 * L2 * L3)
    bad = ~(np.abs(cos3) < 1.0) | ~(rxy > 0.0)
    if np.any(bad):
        first = int(np.argmax(np.ravel(bad)))
        pt = p.reshape(-1, 3)[first]
        raise ValueError(_unreachable_message(pt, arm))
    t3 = libm.arccos(cos3)
    t2 = np.arctan2(r, z) - np.arctan2(L3 * np.sin(t3), L2 + L3 * cos3)
    t1 = np.arctan2(y, x)
    return np.stack((t1, t2, t3), axis=-1)


def _unreachable_message(pt: FloatArray, arm: ArmParams) -> str:
    L1, L2, L3 = arm.links
    x, y, z = (float(v) for v in pt)
    pstr = f"({x:.6g}, {y:.6g}, {z:.6g}) m"
    if not np.all(np.isfinite(pt)):
        return f"point {pstr} is not finite"
    rxy = float(np.hypot(x, y))
    if rxy == 0.0:
        return f"point {pstr} lies on the base axis x = y = 0, where theta1 is undefined"
    dist = float(np.hypot(rxy - L1, z))
    outer, inner = L2 + L3, abs(L2 - L3)
    if dist > outer:
        return (
            f"point {pstr} is unreachable: it is {dist - outer:.6g} m beyond the workspace "
            f"(shoulder distance {dist:.6g} m, reach L2+L3 = {outer:.6g} m)"
        )
    if dist < inner:
        return (
            f"point {pstr} is unreachable: it is {inner - dist:.6g} m inside the inner workspace "
            f"boundary (shoulder distance {dist:.6g} m, minimum |L2-L3| = {inner:.6g} m)"
        )
    # In the shell by this distance, yet ik's cos(theta3) rounded to +-1: the point is on a
    # boundary (or within rounding of it), where the elbow is singular.  Name the nearer one.
    if outer - dist <= dist - inner:
        where, bound = "outer", f"reach L2+L3 = {outer:.6g} m"
    else:
        where, bound = "inner", f"minimum |L2-L3| = {inner:.6g} m"
    return (
        f"point {pstr} is unreachable: it is at the {where} workspace boundary (within rounding), "
        f"where the elbow is singular (shoulder distance {dist:.6g} m, {bound})"
    )


def workspace_margin(p: FloatArray, arm: ArmParams) -> FloatArray:
    """Signed distance (m) inside the reachable shell; negative means unreachable."""
    L1, L2, L3 = arm.links
    p = np.asarray(p, dtype=float)
    dist = libm.hypot(libm.hypot(p[..., 0], p[..., 1]) - L1, p[..., 2])
    return np.minimum(L2 + L3 - dist, dist - abs(L2 - L3))


def solve3(J: FloatArray, b: FloatArray) -> FloatArray:
    """Solve ``J x = b`` for batches of 3x3 systems by Cramer's rule.

    Much faster than ``np.linalg.solve`` for many small systems; the arm's
    Jacobian is well conditioned on the paths we plan (deviations §5: smallest
    singular value 0.113 m on the experiment's path).

    Parameters
    ----------
    J : ndarray, shape (..., 3, 3)
    b : ndarray, shape (..., 3)

    Returns
    -------
    ndarray, shape (..., 3)

    Raises
    ------
    ValueError
        If a ``J`` is singular (Cramer's determinant exactly 0); the message names the
        first.  A nearly singular ``J`` is not detected: its ``x`` is large and inaccurate.
    """
    J = np.asarray(J, dtype=float)
    b = np.asarray(b, dtype=float)
    shape = np.broadcast_shapes(J.shape[:-2], b.shape[:-1])
    Jf = np.ascontiguousarray(np.broadcast_to(J, shape + (3, 3))).reshape(-1, 3, 3)
    bf = np.ascontiguousarray(np.broadcast_to(b, shape + (3,))).reshape(-1, 3)
    try:
        x = _solve3_kernel(Jf, bf)
    except ZeroDivisionError:  # the kernel's 1 / det; found after the fact, so free when none is 0
        raise ValueError(_singular_message(Jf, shape)) from None
    return x.reshape(shape + (3,))


def _singular_message(Jf: FloatArray, shape: tuple[int, ...]) -> str:
    """Which of the flattened systems ``Jf`` (n, 3, 3) is singular, by the kernel's own determinant."""
    a = Jf
    det = (a[:, 0, 0] * (a[:, 1, 1] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 1])
           + a[:, 0, 1] * (a[:, 1, 2] * a[:, 2, 0] - a[:, 1, 0] * a[:, 2, 2])
           + a[:, 0, 2] * (a[:, 1, 0] * a[:, 2, 1] - a[:, 1, 1] * a[:, 2, 0]))  # fmt: skip
    k = int(np.argmax(det == 0.0))
    at = f" at index {tuple(int(i) for i in np.unravel_index(k, shape))}" if shape else ""
    return f"J{at} = {Jf[k].tolist()} is singular (determinant 0): J x = b has no unique solution"


@numba.njit(cache=True)
def _solve3_kernel(J: FloatArray, b: FloatArray) -> FloatArray:
    n = J.shape[0]
    x = np.empty((n, 3))
    for k in range(n):
        a = J[k]
        m00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
        m01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
        m02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
        inv = 1.0 / (a[0, 0] * m00 + a[0, 1] * m01 + a[0, 2] * m02)
        b0, b1, b2 = b[k, 0], b[k, 1], b[k, 2]
        x[k, 0] = inv * (m00 * b0 + (a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]) * b1
                         + (a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]) * b2)
        x[k, 1] = inv * (m01 * b0 + (a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]) * b1
                         + (a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]) * b2)
        x[k, 2] = inv * (m02 * b0 + (a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]) * b1
                         + (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]) * b2)
    return x
