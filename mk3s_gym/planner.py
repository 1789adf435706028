"""The realizable-trajectory planner (chapter §3, with docs/deviations.md §3-§4).

A polyline of waypoints goes in (:class:`PlannerInput`); a
:class:`RealizableTrajectory` comes out, with ``.duration`` (s) and
``sample(t)`` returning joint positions, velocities and accelerations.

* Corners are circular arcs tangent to both legs with radius
  ``rho_c / (1 - sin(beta/2))`` (deviations §3: the chapter's eq. (8) radius
  ``2 rho / (1 - sin(beta/2))`` puts the arc 2 rho from the legs, breaking the
  tolerance by a factor of two; it is kept as ``radius_rule="chapter"`` for
  comparison only).  ``rho_c = rho * (1 - tolerance_margin)`` leaves part of
  the tube to the servo's own tracking error.  Arcs are run at constant speed
  with the sample-count rounding of eq. (9).
* Straight lines have a forward piece (eqs. 10-14 from the line's start), a
  middle piece at the rated velocity in Cartesian space (eq. 15 with the
  missing ``t`` restored, deviations §4) and a reverse piece (eqs. 10-14 run
  backwards from the line's end).  The via-point interval time is the
  smallest time at which *every* joint stays within its limit, not eq. (11)'s
  max of per-joint accelerating times (deviations §4: eq. 12 can otherwise put a
  decelerating joint above its limit).  Short lines take the lower of the
  forward and reverse profiles.
* A line the joints cannot hold at v_r (or whose chapter pieces fail to meet)
  runs a time-optimal speed profile capped at v_r instead
  (:class:`ProfiledLinePiece`, :mod:`~mk3s_gym.line_profile`; deviations §7).
* Arcs that would need more of a segment than it has are shrunk to fit
  (:func:`polyline_corners`; deviations §8).  Only repeated waypoints and
  reversals are errors.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numba
import numpy as np
import scipy.optimize
from numpy.typing import NDArray

from . import _kin, line_profile
from .arm import ArmParams, ik, jacobian, jdot_qd, solve3

FloatArray = NDArray[np.float64]

#: Turning angles (pi - beta, rad) below this are collinear: passed straight through.
COLLINEAR_TURN_RAD = 1e-7
#: Interior angles (rad) below this are reversals and rejected (1 degree).
MIN_INTERIOR_ANGLE_RAD = math.radians(1.0)
#: Waypoints closer than this (m) count as repeated.
MIN_SEGMENT_M = 1e-9
#: Share of a segment that its two arcs take when at the full clearance they would not fit.
ARC_FIT_SHARE = 0.9

RadiusRule = Literal["errata", "chapter"]


@dataclass(frozen=True)
class PlannerInput:
    """Everything the planner needs.

    Attributes
    ----------
    waypoints : ndarray, shape (n, 3)
        Objective polyline (m), n >= 2.
    rated_velocity : float
        Rated Cartesian velocity v_r on straight lines (m/s).
    corner_velocity : tuple of float
        Tangential velocity v_t (m/s) for each interior waypoint (n - 2
        values).  The value of a collinear waypoint is unused.
    accel_limit : tuple of float
        Joint acceleration limits (rad/s^2), shape (3,).
    tolerance : float
        Trajectory error tolerance rho (m).
    ts : float
        Sample time (s).
    arm : ArmParams
    tolerance_margin : float
        Fraction of rho kept free for the servo's tracking error; the arcs
        use ``rho_c = rho * (1 - tolerance_margin)``.
    radius_rule : {"errata", "chapter"}
        ``"errata"``: ``r = rho_c/(1 - sin(beta/2))`` (default).
        ``"chapter"``: eq. (8), ``r = 2 rho/(1 - sin(beta/2))``, which leaves the
        tube; for comparison only.
    via_spacing : float
        Distance (m) between the via points of eqs. (10)-(14).
    """

    waypoints: FloatArray
    rated_velocity: float
    corner_velocity: tuple[float, ...]
    accel_limit: tuple[float, float, float]
    tolerance: float
    ts: float = 1.0e-3
    arm: ArmParams = field(default_factory=ArmParams)
    tolerance_margin: float = 0.2
    radius_rule: RadiusRule = "errata"
    via_spacing: float = 1.0e-3

    def __post_init__(self) -> None:
        wp = np.asarray(self.waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[1] != 3 or wp.shape[0] < 2:
            raise ValueError(f"waypoints must have shape (n, 3) with n >= 2 (m), got {wp.shape}")
        if not np.all(np.isfinite(wp)):
            raise ValueError("waypoints contain NaN or infinite values")
        object.__setattr__(self, "waypoints", wp)
        _positive("rated_velocity", self.rated_velocity, "m/s")
        _positive("tolerance", self.tolerance, "m")
        _positive("ts", self.ts, "s")
        _positive("via_spacing", self.via_spacing, "m")
        vt = tuple(float(v) for v in self.corner_velocity)
        if len(vt) != wp.shape[0] - 2:
            raise ValueError(
                f"corner_velocity has {len(vt)} values but the path has {wp.shape[0] - 2} "
                "interior waypoints (corners); give one per corner"
            )
        for k, v in enumerate(vt):
            _positive(f"corner_velocity[{k}]", v, "m/s")
            if v > self.rated_velocity:
                raise ValueError(
                    f"corner_velocity[{k}] = {v!r} m/s exceeds the rated velocity "
                    f"{self.rated_velocity!r} m/s; it must lie in (0, v_r]"
                )
        object.__setattr__(self, "corner_velocity", vt)
        if len(self.accel_limit) != 3:
            raise ValueError(f"accel_limit must hold 3 values (rad/s^2), got {self.accel_limit!r}")
        for j, a in enumerate(self.accel_limit):
            _positive(f"accel_limit[{j}]", a, "rad/s^2")
        object.__setattr__(self, "accel_limit", tuple(float(a) for a in self.accel_limit))
        if not (0.0 <= self.tolerance_margin < 1.0):
            raise ValueError(f"tolerance_margin = {self.tolerance_margin!r} must lie in [0, 1)")
        if self.radius_rule not in ("errata", "chapter"):
            raise ValueError(f"radius_rule = {self.radius_rule!r}; valid: 'errata', 'chapter'")


def _positive(name: str, v: float, unit: str) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} = {v!r} must be a number ({unit})")
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} = {v!r} {unit} must be a positive finite number")


# --------------------------------------------------------------------------- corners


@dataclass(frozen=True)
class CornerGeometry:
    """A rounded corner: arc tangent to both legs at waypoint ``index``.

    Attributes
    ----------
    index : int
        Index of the corner's waypoint in the polyline.
    vertex : ndarray, shape (3,)
        The sharp corner B (m).
    beta : float
        Interior angle (rad); pi is straight, 0 a reversal.
    radius : float
        Arc radius r (m).
    tangent_length : float
        Distance (m) from the vertex to each tangent point, ``r / tan(beta/2)``.
    center, e1, e2 : ndarray, shape (3,)
        Arc centre (m) and the in-plane unit vectors: the arc is
        ``center + r (cos(phi) e1 + sin(phi) e2)`` for phi in [0, angle].
    angle : float
        Swept angle ``pi - beta`` (rad).
    deviation : float
        Distance (m) of the arc's midpoint from the legs: the clearance it was
        built for (errata rule), or twice it (chapter rule).  Below the
        tolerance where the arc was shrunk to fit its legs.
    """

    index: int
    vertex: FloatArray
    beta: float
    radius: float
    tangent_length: float
    center: FloatArray
    e1: FloatArray
    e2: FloatArray
    angle: float
    deviation: float = math.nan

    @property
    def start(self) -> FloatArray:
        return self.center + self.radius * self.e1

    @property
    def end(self) -> FloatArray:
        return self.point(self.angle)

    @property
    def length(self) -> float:
        return self.radius * self.angle

    def point(self, phi: FloatArray | float) -> FloatArray:
        phi = np.asarray(phi, dtype=float)[..., None]
        return self.center + self.radius * (np.cos(phi) * self.e1 + np.sin(phi) * self.e2)

    def tangent(self, phi: FloatArray | float) -> FloatArray:
        phi = np.asarray(phi, dtype=float)[..., None]
        return -np.sin(phi) * self.e1 + np.cos(phi) * self.e2


def interior_angle(a: FloatArray, b: FloatArray, c: FloatArray) -> float:
    """Interior angle ABC (rad) at b: pi for a straight line, 0 for a reversal."""
    u, w = a - b, c - b
    cosb = float(np.dot(u, w) / (np.linalg.norm(u) * np.linalg.norm(w)))
    return math.acos(min(1.0, max(-1.0, cosb)))


def corner_geometry(
    a: FloatArray, b: FloatArray, c: FloatArray, rho: float, index: int, rule: RadiusRule = "errata"
) -> CornerGeometry:
    """Arc tangent to legs AB and BC at corner B.

    ``rho`` is the clearance the arc midpoint keeps from the legs (m) for the
    errata rule; the chapter rule uses ``2 rho`` (deviations §3).
    """
    beta = interior_angle(a, b, c)
    half = 0.5 * beta
    k = 1.0 if rule == "errata" else 2.0
    r = k * rho / (1.0 - math.sin(half))
    ua = (a - b) / np.linalg.norm(a - b)
    uc = (c - b) / np.linalg.norm(c - b)
    bis = ua + uc
    bis /= np.linalg.norm(bis)
    center = b + bis * (r / math.sin(half))
    tl = r / math.tan(half)
    start = b + ua * tl
    e1 = (start - center) / r
    e2 = -ua
    return CornerGeometry(index, b.copy(), beta, r, tl, center, e1, e2, math.pi - beta, k * rho)


def arc_accel_coefficients(geom: CornerGeometry, phi: FloatArray, arm: ArmParams) -> FloatArray:
    """Joint accelerations per unit squared speed on an arc, ``c(phi)``.

    At constant speed v the joint accelerations on the arc are ``v^2 c(phi)``
    with ``c = J^-1 (n / r - Jdot(q, q') q')`` and ``q' = J^-1 t`` (deviations §5).

    Returns
    -------
    ndarray, shape (len(phi), 3)
        In rad/m^2, i.e. (rad/s^2) / (m/s)^2.
    """
    phi = np.asarray(phi, dtype=float)
    p = geom.point(phi)
    q = ik(p, arm)
    J = jacobian(q, arm)
    q1 = solve3(J, geom.tangent(phi))
    normal = (geom.center - p) / geom.radius  # unit vector towards the centre
    rhs = normal / geom.radius - jdot_qd(q, q1, arm)
    return solve3(J, rhs)


@dataclass(frozen=True)
class CornerSpeedLimit:
    """Result of :func:`corner_speed_limit`.

    Attributes
    ----------
    v_max : float
        Largest constant arc speed (m/s) keeping every joint within its limit.
    joint : int
        The joint (0-based) that binds.
    phi : float
        Arc angle (rad) where it binds; 0 is arc entry, ``angle`` arc exit.
    """

    v_max: float
    joint: int
    phi: float


def corner_speed_limit(
    geom: CornerGeometry, accel_limit: Sequence[float], arm: ArmParams, n_grid: int = 257
) -> CornerSpeedLimit:
    """Kinematic corner limit: ``min over arc and joints of sqrt(a_j / |c_j|)``.

    A dense grid over the arc (entry and exit included) is refined by a
    bounded scalar search around the worst grid point of each joint.
    """
    amax = np.asarray(accel_limit, dtype=float)
    phis = np.linspace(0.0, geom.angle, n_grid)
    c = np.abs(arc_accel_coefficients(geom, phis, arm))
    best = (math.inf, 0, 0.0)
    h = phis[1] - phis[0]
    for j in range(3):
        i = int(np.argmax(c[:, j]))
        cj, pj = float(c[i, j]), float(phis[i])
        lo, hi = max(0.0, pj - h), min(geom.angle, pj + h)
        if hi > lo:
            res = scipy.optimize.minimize_scalar(
                lambda x, j=j: -abs(float(arc_accel_coefficients(geom, np.array([x]), arm)[0, j])),
                bounds=(lo, hi),
                method="bounded",
                options={"xatol": 1e-10 * max(geom.angle, 1e-12)},
            )
            if -res.fun > cj:
                cj, pj = float(-res.fun), float(res.x)
        v = math.sqrt(amax[j] / cj) if cj > 0 else math.inf
        if v < best[0]:
            best = (v, j, pj)
    return CornerSpeedLimit(v_max=best[0], joint=best[1], phi=best[2])


# --------------------------------------------------------------------------- via-point kernel


@numba.njit(cache=True)
def _min_feasible_time(dq: FloatArray, qd: FloatArray, amax: FloatArray) -> float:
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
def _speed(J: FloatArray, qd: FloatArray) -> float:
    s = 0.0
    for i in range(3):
        v = J[i, 0] * qd[0] + J[i, 1] * qd[1] + J[i, 2] * qd[2]
        s += v * v
    return math.sqrt(s)


@numba.njit(cache=True)
def _via_pass(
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
    v[0] = _speed(J[0], qd0)
    k = 0
    while k < n and v[k] < v_cap:
        dq = q[k + 1] - q[k]
        t = _min_feasible_time(dq, qd[k], amax)
        dt[k] = t
        for j in range(3):
            a = 2.0 * (dq[j] - qd[k, j] * t) / (t * t)
            qdd[k, j] = a
            qd[k + 1, j] = qd[k, j] + a * t
        v[k + 1] = _speed(J[k + 1], qd[k + 1])
        k += 1
    return k, dt, qdd, qd, v


@numba.njit(cache=True)
def _retime_interval(
    dq: FloatArray, qd: FloatArray, J1: FloatArray, amax: FloatArray, v_target: float, t_min: float, ds: float
) -> float:
    """Lengthen one interval so that it ends at speed ``v_target``; -1 if no feasible time."""
    v0 = _speed(J1, qd)
    t_hi = 4.0 * ds / max(v0 + v_target, 1e-300) + t_min
    qe = np.empty(3)
    for _ in range(60):
        for j in range(3):
            qe[j] = 2.0 * dq[j] / t_hi - qd[j]
        if _speed(J1, qe) < v_target:
            break
        t_hi *= 2.0
    else:
        return -1.0
    t_lo = t_min
    for _ in range(100):
        tm = 0.5 * (t_lo + t_hi)
        for j in range(3):
            qe[j] = 2.0 * dq[j] / tm - qd[j]
        if _speed(J1, qe) > v_target:
            t_lo = tm
        else:
            t_hi = tm
    t = t_hi
    for j in range(3):
        if abs(2.0 * (dq[j] - qd[j] * t) / (t * t)) > amax[j]:
            return -1.0
    return t


# --------------------------------------------------------------------------- pieces


class _Evaluates:
    """Shared by the pieces: :meth:`evaluate` allocates and calls the piece's ``evaluate_into``."""

    def evaluate_into(self, t: FloatArray, arm: ArmParams, q: FloatArray, qd: FloatArray, qdd: FloatArray,
                      p: FloatArray, pd: FloatArray) -> None:  # fmt: skip
        raise NotImplementedError

    def evaluate(self, t: FloatArray, arm: ArmParams) -> tuple[FloatArray, ...]:
        """q, qd, qdd (rad, rad/s, rad/s^2), p (m) and pd (m/s) at absolute times t (s)."""
        out = tuple(np.empty((np.size(t), 3)) for _ in range(5))
        self.evaluate_into(np.asarray(t, dtype=float), arm, *out)
        return out


@dataclass(frozen=True)
class ViaPiece(_Evaluates):
    """Joint-space piece of constant-acceleration intervals between via points (eqs. 13-14).

    Attributes
    ----------
    label : str
        ``"forward"`` or ``"reverse"``.
    t0 : float
        Start time (s).
    starts : ndarray, shape (m,)
        Interval start times relative to t0 (s).
    dt : ndarray, shape (m,)
        Interval durations (s).
    q, qd, qdd : ndarray, shape (m, 3)
        Joint angle (rad) and velocity (rad/s) at each interval start, and the
        interval's constant acceleration (rad/s^2).
    retimed : ndarray of bool, shape (m,)
        True for an interval lengthened to meet a speed (the join with the
        middle piece or the other profile); no joint need be at its limit there.
    """

    label: str
    t0: float
    starts: FloatArray
    dt: FloatArray
    q: FloatArray
    qd: FloatArray
    qdd: FloatArray
    retimed: NDArray[np.bool_]

    @property
    def duration(self) -> float:
        return float(self.starts[-1] + self.dt[-1]) if self.dt.size else 0.0

    def evaluate_into(self, t: FloatArray, arm: ArmParams, q: FloatArray, qd: FloatArray, qdd: FloatArray,
                      p: FloatArray, pd: FloatArray) -> None:  # fmt: skip
        """:meth:`evaluate` writing into the given (N, 3) arrays."""
        _eval_via_into(t - self.t0, self.starts, self.q, self.qd, self.qdd, q, qd, qdd)
        _kin.fk_velocity_into(q, qd, np.asarray(arm.links, dtype=float), p, pd)


@numba.njit(cache=True)
def _eval_via_into(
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


@dataclass(frozen=True)
class CartesianPiece(_Evaluates):
    """A constant-speed Cartesian piece: a straight middle piece or a corner arc.

    ``kind`` is ``"line"`` (``p = start + v tau direction``) or ``"arc"``.
    """

    label: str
    t0: float
    duration: float
    speed: float
    kind: Literal["line", "arc"]
    start: FloatArray
    direction: FloatArray
    corner: CornerGeometry | None = None

    def evaluate_into(self, t: FloatArray, arm: ArmParams, q: FloatArray, qd: FloatArray, qdd: FloatArray,
                      p: FloatArray, pd: FloatArray) -> None:  # fmt: skip
        """:meth:`evaluate` writing into the given (N, 3) arrays."""
        g = self.corner
        zero = np.zeros(3)
        if g is None:
            geo = (False, self.start, self.direction, zero, zero, zero, 1.0)
        else:
            geo = (True, zero, zero, g.center, g.e1, g.e2, g.radius)
        links = np.asarray(arm.links, dtype=float)
        bad = _kin.constant_speed_motion_into(*geo, self.speed, t - self.t0, links, q, qd, qdd, p, pd)
        _raise_unreachable(p, bad, arm)


@dataclass(frozen=True)
class ProfiledLinePiece(_Evaluates):
    """A straight line run on a time-optimal speed profile (a line the joints cannot hold at v_r).

    ``p = start + s(t) direction`` with constant path acceleration on each via
    interval (:mod:`~mk3s_gym.line_profile`); the speed ``s'`` never exceeds v_r.

    Attributes
    ----------
    label : str
        ``"profile"``.
    t0 : float
        Start time (s).
    starts, dt : ndarray, shape (m,)
        Interval start times relative to t0, and durations (s).
    s0, sd0, sdd : ndarray, shape (m,)
        Arc length (m), speed (m/s) at each interval start, and the interval's
        constant path acceleration (m/s^2).
    start, direction : ndarray, shape (3,)
        The line's start point (m) and unit direction.
    """

    label: str
    t0: float
    starts: FloatArray
    dt: FloatArray
    s0: FloatArray
    sd0: FloatArray
    sdd: FloatArray
    start: FloatArray
    direction: FloatArray

    @property
    def duration(self) -> float:
        return float(self.starts[-1] + self.dt[-1]) if self.dt.size else 0.0

    @property
    def peak_speed(self) -> float:
        """Highest speed on the line (m/s); x = s'^2 is linear within an interval, so a grid point."""
        return float(max(np.max(self.sd0), self.sd0[-1] + self.sdd[-1] * self.dt[-1]))

    def path_state(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """s (m), s' (m/s) and s'' (m/s^2) at absolute times t (s)."""
        tau = np.asarray(t, dtype=float) - self.t0
        i = np.clip(np.searchsorted(self.starts, tau, side="right") - 1, 0, self.starts.size - 1)
        h = tau - self.starts[i]
        return self.s0[i] + self.sd0[i] * h + 0.5 * self.sdd[i] * h * h, self.sd0[i] + self.sdd[i] * h, self.sdd[i]

    def evaluate_into(self, t: FloatArray, arm: ArmParams, q: FloatArray, qd: FloatArray, qdd: FloatArray,
                      p: FloatArray, pd: FloatArray) -> None:  # fmt: skip
        """:meth:`evaluate` writing into the given (N, 3) arrays."""
        s, sd, sdd = self.path_state(t)
        d = self.direction
        p[:] = self.start + s[:, None] * d
        pd[:] = sd[:, None] * d
        q[:], qd[:], qdd[:] = joint_motion(p, pd, sdd[:, None] * d, arm)


def _raise_unreachable(p: FloatArray, bad: int, arm: ArmParams) -> None:
    if bad >= 0:
        pt = np.atleast_2d(p)[bad]
        ik(pt, arm)  # raises with the message that names the point
        raise ValueError(f"point {tuple(pt)} m is unreachable")  # pragma: no cover


def joint_motion(
    p: FloatArray, pd: FloatArray, pdd: FloatArray, arm: ArmParams
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Joint angles, velocities and accelerations of a Cartesian motion.

    Parameters
    ----------
    p, pd, pdd : ndarray, shape (N, 3)
        End-effector position (m), velocity (m/s) and acceleration (m/s^2).

    Returns
    -------
    q, qd, qdd : ndarray, shape (N, 3)
        In rad, rad/s and rad/s^2: ``qd = J^-1 pd``, ``qdd = J^-1 (pdd - Jdot qd)``.
    """
    p = np.ascontiguousarray(p, dtype=float)
    q, qd, qdd, bad = _kin.cartesian_to_joint(
        p, np.ascontiguousarray(pd, dtype=float), np.ascontiguousarray(pdd, dtype=float),
        np.asarray(arm.links, dtype=float),
    )  # fmt: skip
    _raise_unreachable(p, bad, arm)
    return q, qd, qdd


Piece = ViaPiece | CartesianPiece | ProfiledLinePiece


@dataclass(frozen=True)
class TrajectorySample:
    """Samples of a trajectory; arrays have N rows.

    Attributes
    ----------
    t : ndarray, shape (N,)
        Time (s).
    q, qd, qdd : ndarray, shape (N, 3)
        Joint angles (rad), velocities (rad/s), accelerations (rad/s^2).
    p : ndarray, shape (N, 3)
        End-effector position (m).
    speed : ndarray, shape (N,)
        End-effector speed (m/s).
    piece : ndarray of int, shape (N,)
        Index into ``piece_labels`` of the piece each sample lies in.
    piece_labels : tuple of str
        ``forward``, ``middle``, ``reverse`` or ``corner-k`` (k: waypoint index).
    """

    t: FloatArray
    q: FloatArray
    qd: FloatArray
    qdd: FloatArray
    p: FloatArray
    speed: FloatArray
    piece: NDArray[np.intp]
    piece_labels: tuple[str, ...]

    @property
    def labels(self) -> NDArray[np.str_]:
        """Label of each sample, shape (N,)."""
        return np.asarray(self.piece_labels)[self.piece]


@dataclass(frozen=True)
class RealizableTrajectory:
    """The planner's output: a sequence of pieces in time.

    Attributes
    ----------
    pieces : tuple of Piece
    corners : tuple of CornerGeometry
        Only the real corners (collinear waypoints are not corners).
    ts : float
        Sample time (s) of :meth:`sampled`.
    arm : ArmParams
    end_q : ndarray, shape (3,)
        Joint angles (rad) at the final waypoint, held after ``duration``.
    end_p : ndarray, shape (3,)
        The final waypoint (m).
    """

    pieces: tuple[Piece, ...]
    corners: tuple[CornerGeometry, ...]
    ts: float
    arm: ArmParams
    end_q: FloatArray
    end_p: FloatArray

    @property
    def duration(self) -> float:
        """Total time (s)."""
        last = self.pieces[-1]
        return float(last.t0 + last.duration)

    @functools.cached_property
    def _packed(self) -> tuple[NDArray[np.int64], FloatArray, FloatArray, NDArray[np.int64], FloatArray,
                               FloatArray, FloatArray, FloatArray]:  # fmt: skip
        """The pieces as flat arrays for :func:`~mk3s_gym._kin.sample_pieces` (derived from
        the frozen fields only, so caching it on the instance is safe)."""
        m = len(self.pieces)
        kind = np.zeros(m, dtype=np.int64)
        t0 = np.array([pc.t0 for pc in self.pieces])
        cart = np.zeros((m, 17))
        voff = np.zeros(m + 1, dtype=np.int64)
        vs, vq, vqd, vqdd = [], [], [], []
        for i, pc in enumerate(self.pieces):
            if isinstance(pc, ViaPiece):
                vs.append(pc.starts)
                vq.append(pc.q)
                vqd.append(pc.qd)
                vqdd.append(pc.qdd)
                voff[i + 1] = voff[i] + pc.starts.size
                continue
            if isinstance(pc, ProfiledLinePiece):  # kind 3: vq rows hold (s, s', s'') per interval
                kind[i] = 3
                m_i = pc.starts.size
                vs.append(pc.starts)
                vq.append(np.column_stack((pc.s0, pc.sd0, pc.sdd)))
                vqd.append(np.zeros((m_i, 3)))
                vqdd.append(np.zeros((m_i, 3)))
                voff[i + 1] = voff[i] + m_i
                cart[i, 0:3], cart[i, 3:6] = pc.start, pc.direction
                continue
            voff[i + 1] = voff[i]
            g = pc.corner
            if g is None:
                kind[i] = 1
                cart[i, 0:3], cart[i, 3:6] = pc.start, pc.direction
            else:
                kind[i] = 2
                cart[i, 6:9], cart[i, 9:12], cart[i, 12:15], cart[i, 15] = g.center, g.e1, g.e2, g.radius
            cart[i, 16] = pc.speed
        cat = (lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape))  # noqa: E731
        return (kind, t0, cart, voff, cat(vs, (0,)), np.ascontiguousarray(cat(vq, (0, 3))),
                np.ascontiguousarray(cat(vqd, (0, 3))), np.ascontiguousarray(cat(vqdd, (0, 3))))  # fmt: skip

    def sample(self, t: FloatArray | float) -> TrajectorySample:
        """Evaluate at times ``t`` (s); times past the end hold the final state at rest."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        n = t.size
        labels = tuple(pc.label for pc in self.pieces)
        if n < 2 or bool(np.all(t[1:] >= t[:-1])):
            # Sorted times (the usual case): one compiled pass over all pieces.
            q, qd, qdd, p, v = (np.empty((n, 3)) for _ in range(5))
            idx = np.empty(n, dtype=np.int64)
            tc = np.ascontiguousarray(t)
            bad = _kin.sample_pieces(
                tc, *self._packed, self.duration, self.end_q, self.end_p,
                np.asarray(self.arm.links, dtype=float), q, qd, qdd, p, v, idx, True,
            )  # fmt: skip
            _raise_unreachable(p, bad, self.arm)
            speed = np.sqrt(np.einsum("ni,ni->n", v, v))
            return TrajectorySample(t, q, qd, qdd, p, speed, idx.astype(np.intp), labels)
        q, qd, qdd = np.empty((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        p, v = np.empty((n, 3)), np.zeros((n, 3))
        starts = np.array([pc.t0 for pc in self.pieces])
        idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(self.pieces) - 1)
        after = t >= self.duration
        q[after] = self.end_q
        p[after] = self.end_p
        for i, pc in enumerate(self.pieces):
            m = np.flatnonzero((idx == i) & ~after)
            if m.size:
                q[m], qd[m], qdd[m], p[m], v[m] = pc.evaluate(t[m], self.arm)
        speed = np.sqrt(np.einsum("ni,ni->n", v, v))
        return TrajectorySample(t, q, qd, qdd, p, speed, idx, labels)

    def positions(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Joint angles q (rad) and positions p (m), shape (N, 3), at sorted times ``t`` (s).

        :meth:`sample` without the derivatives: the env's hot path (about a third cheaper).
        """
        t = np.ascontiguousarray(t, dtype=float)
        if t.ndim != 1 or (t.size > 1 and not bool(np.all(t[1:] >= t[:-1]))):
            raise ValueError("positions() needs a 1-D array of sorted times; use sample() otherwise")
        n = t.size
        q, p = np.empty((n, 3)), np.empty((n, 3))
        dummy = np.empty((0, 3))
        idx = np.empty(n, dtype=np.int64)
        bad = _kin.sample_pieces(
            t, *self._packed, self.duration, self.end_q, self.end_p,
            np.asarray(self.arm.links, dtype=float), q, dummy, dummy, p, dummy, idx, False,
        )  # fmt: skip
        _raise_unreachable(p, bad, self.arm)
        return q, p

    def sampled(self) -> TrajectorySample:
        """Samples at ``k ts`` for k = 0 .. ceil(duration / ts)."""
        n = int(math.ceil(self.duration / self.ts - 1e-9)) + 1
        return self.sample(np.arange(n, dtype=np.float64) * self.ts)


# --------------------------------------------------------------------------- planning


class LinePrep(NamedTuple):
    """The speed-independent part of one line's plan (:func:`_line_prep`)."""

    length: float  # m
    direction: FloatArray  # unit vector
    n: int  # via intervals
    s: FloatArray  # via arc lengths (m), shape (n + 1,)
    q: FloatArray  # joint angles at the via points (rad), shape (n + 1, 3)
    J: FloatArray  # Jacobians at the via points, shape (n + 1, 3, 3)
    cl: FloatArray  # peak |J^-1 (-Jdot q' q')| per joint (rad/m^2), shape (3,)
    holds_rated: bool  # v_r^2 cl <= the limits: the chapter's pieces apply
    q1: FloatArray | None  # q'(s) at via points and midpoints (rad/m), shape (2 n + 1, 3); profile lines only
    q2: FloatArray | None  # q''(s) likewise (rad/m^2)


def _line_prep(a: FloatArray, b: FloatArray, inp: PlannerInput) -> LinePrep:
    """Length L (m), direction, via count n, via arc lengths s (m), and per via point the
    joint angles and Jacobian, plus the middle piece's demand: its qdd is v_r^2 c(s) with
    c = J^-1 (-Jdot q' q') for unit speed (deviations §5 with zero curvature).  A line whose
    demand at v_r exceeds a limit also gets q'(s) and q''(s) for its time-optimal profile
    (:mod:`~mk3s_gym.line_profile`).  Independent of the speeds, so :class:`PathGeometry`
    computes it once per path."""
    L = float(np.linalg.norm(b - a))
    d = (b - a) / L
    n = max(1, int(math.ceil(L / inp.via_spacing)))
    s = np.arange(n + 1, dtype=np.float64) * (L / n)
    s[-1] = L
    links = np.asarray(inp.arm.links, dtype=float)
    q, J, cl, bad = _kin.line_prep(a, d, s, links)
    if bad >= 0:
        _raise_unreachable(a + s[bad] * d, 0, inp.arm)
    vr = inp.rated_velocity
    holds = bool(np.all(vr * vr * cl <= np.asarray(inp.accel_limit)))
    prep = LinePrep(L, d, n, s, q, J, cl, holds, None, None)
    return prep if holds else _with_profile(prep, a, inp)


def _too_short(seg: int, v_start: float, v_end: float, slow: bool) -> ValueError:
    what = f"slow from {v_start:.6g} m/s to" if slow else f"speed up from {v_start:.6g} m/s to"
    return ValueError(
        f"segment {seg} (waypoints {seg}-{seg + 1}) is too short to {what} {v_end:.6g} m/s "
        "within the joint acceleration limits; lower the corner velocity"
    )


def _profile(prep: LinePrep, v_start: float, v_end_lo: float, v_end_hi: float,
             inp: PlannerInput, clamp_start: bool = False) -> tuple[FloatArray, FloatArray, int]:  # fmt: skip
    """:func:`~mk3s_gym.line_profile.profile_kernel` on a prepared line: (x, u, status)."""
    assert prep.q1 is not None and prep.q2 is not None
    ds = np.diff(prep.s)
    vr = inp.rated_velocity
    return line_profile.profile_kernel(
        ds, prep.q1, prep.q2, np.asarray(inp.accel_limit), vr * vr, v_start * v_start,
        v_end_lo * v_end_lo, v_end_hi * v_end_hi, clamp_start,
    )  # fmt: skip


def _profile_piece(a: FloatArray, prep: LinePrep, v_start: float, v_end: float, inp: PlannerInput,
                   t0: float, seg: int) -> ProfiledLinePiece:  # fmt: skip
    """The time-optimal line of a line the joints cannot hold at v_r (docs/deviations.md §7)."""
    x, u, status = _profile(prep, v_start, v_end, v_end, inp)
    if status == line_profile.TOO_FAST_AT_START:
        raise _too_short(seg, v_start, v_end, slow=True)
    if status != line_profile.OK:
        raise _too_short(seg, v_start, v_end, slow=False)
    ds = np.diff(prep.s)
    dt = line_profile.interval_times(ds, x)
    starts = np.concatenate(([0.0], np.cumsum(dt)[:-1]))
    return ProfiledLinePiece("profile", t0, starts, dt, prep.s[:-1].copy(), np.sqrt(x[:-1]), u,
                             np.asarray(a, dtype=float).copy(), prep.direction.copy())  # fmt: skip


def _line_pieces(
    a: FloatArray,
    b: FloatArray,
    v_start: float,
    v_end: float,
    inp: PlannerInput,
    t0: float,
    seg: int,
    prep: LinePrep | None = None,
) -> list[Piece]:
    """Forward, middle and reverse pieces of the line a -> b (m), speeds in m/s."""
    amax = np.asarray(inp.accel_limit)
    vr = inp.rated_velocity
    prep = prep if prep is not None else _line_prep(a, b, inp)
    if not prep.holds_rated:
        return [_profile_piece(a, prep, v_start, v_end, inp, t0, seg)]
    L, d, n, s, q, J = prep[:6]
    qd_a = _kin.solve_one(J[0], d * v_start)
    qd_b = _kin.solve_one(J[-1], d * v_end)
    Kf, dtf, qddf, qdf, vf = _via_pass(q, J, qd_a, amax, vr)
    Kr, dtr, qddr, qdr, vr_rev = _via_pass(q[::-1].copy(), J[::-1].copy(), -qd_b, amax, vr)
    kf = Kf  # forward reaches v_r at via point kf (or kf = n)
    kb = n - Kr  # reverse reaches v_r at via point kb (or kb = 0)
    vb = np.full(n + 1, np.inf)
    vb[kb:] = vr_rev[: Kr + 1][::-1]
    vfx = np.full(n + 1, np.inf)
    vfx[: kf + 1] = vf[: kf + 1]
    ds = L / n
    if kf <= kb:
        join_f, target_f, mid = kf, vr, True
    else:
        if not vb[0] >= v_start * (1 - 1e-9) and kb == 0:
            raise _too_short(seg, v_start, v_end, slow=True)
        if not vfx[n] >= v_end * (1 - 1e-9) and kf == n:
            raise _too_short(seg, v_start, v_end, slow=False)
        kc = kb + int(np.argmax(vfx[kb : kf + 1] >= vb[kb : kf + 1]))
        join_f, target_f, mid = kc, float(vb[kc]), False
    # Forward intervals [0, join_f); the last is retimed to end at target_f.
    join_r = kb if mid else join_f
    fwd_dt, fwd_qdd, fwd_qd = dtf[:join_f].copy(), qddf[:join_f].copy(), qdf[:join_f].copy()
    fwd_ret = np.zeros(join_f, dtype=bool)
    if join_f > 0:
        k = join_f - 1
        tnew = _retime_interval(q[k + 1] - q[k], qdf[k], J[k + 1], amax, target_f, dtf[k], ds)
        if tnew > 0:
            fwd_dt[k] = tnew
            fwd_qdd[k] = 2.0 * (q[k + 1] - q[k] - qdf[k] * tnew) / tnew**2
            fwd_ret[k] = True
        else:  # no feasible retiming: end the forward piece one via point early
            fwd_dt, fwd_qdd, fwd_qd, fwd_ret = fwd_dt[:k], fwd_qdd[:k], fwd_qd[:k], fwd_ret[:k]
            join_f = k
            if not mid:
                join_r = k
    # Reverse intervals [join_r, n) in forward time: reverse-pass interval i = n - 1 - k.
    qrev, Jrev = q[::-1], J[::-1]
    m = n - join_r
    rdt, rqdd = dtr[:m][::-1].copy(), qddr[:m][::-1].copy()
    rqd = -qdr[1 : m + 1][::-1].copy()  # time reversal flips the velocity, keeps the acceleration
    rret = np.zeros(m, dtype=bool)
    if mid and m > 0:
        i = m - 1  # the reverse-pass interval that reached v_r
        tnew = _retime_interval(qrev[i + 1] - qrev[i], qdr[i], Jrev[i + 1], amax, vr, dtr[i], ds)
        if tnew > 0:
            rdt[0] = tnew
            rqdd[0] = 2.0 * (qrev[i + 1] - qrev[i] - qdr[i] * tnew) / tnew**2
            rqd[0] = -(qdr[i] + rqdd[0] * tnew)
            rret[0] = True
        else:  # no feasible retiming: give that interval to the middle piece
            rdt, rqdd, rqd, rret = rdt[1:], rqdd[1:], rqd[1:], rret[1:]
            join_r += 1
    pieces: list[Piece] = []
    t = t0
    if join_f > 0:
        starts = np.concatenate(([0.0], np.cumsum(fwd_dt)[:-1]))
        pieces.append(ViaPiece("forward", t, starts, fwd_dt, q[:join_f].copy(), fwd_qd, fwd_qdd, fwd_ret))
        t += pieces[-1].duration
    if mid and join_r > join_f:
        dur = (s[join_r] - s[join_f]) / vr
        pieces.append(CartesianPiece("middle", t, dur, vr, "line", a + s[join_f] * d, d))
        t += dur
    if join_r < n:
        starts = np.concatenate(([0.0], np.cumsum(rdt)[:-1]))
        pieces.append(ViaPiece("reverse", t, starts, rdt, q[join_r:n].copy(), rqd, rqdd, rret))
    if not _joins_continuous(pieces, qd_a, qd_b, J, d, vr, join_f, join_r, ds, amax):
        # The chapter's pieces failed to meet (a retiming with no feasible time left a jump in
        # the joint velocity): this line is not feasible their way, so it runs the profile.
        return [_profile_piece(a, _with_profile(prep, a, inp), v_start, v_end, inp, t0, seg)]
    return pieces


def _joins_continuous(pieces: Sequence[Piece], qd_a: FloatArray, qd_b: FloatArray, J: FloatArray, d: FloatArray,
                      vr: float, join_f: int, join_r: int, ds: float, amax: FloatArray) -> bool:  # fmt: skip
    """Do the joint velocities of a line's pieces meet, at the line's ends and between pieces?

    A join may differ by what one adjacent interval's acceleration limit allows (the via
    pieces meet at via points, to one interval), no more.
    """
    ends: list[tuple[FloatArray, FloatArray, float]] = []  # (start velocity, end velocity, edge interval)
    for pc in pieces:
        if isinstance(pc, ViaPiece):
            end = pc.qd[-1] + pc.qdd[-1] * pc.dt[-1]
            ends.append((pc.qd[0], end, float(max(pc.dt[0], pc.dt[-1]))))
        else:
            ends.append((_kin.solve_one(J[join_f], d * vr), _kin.solve_one(J[join_r], d * vr), ds / vr))
    prev_v, prev_dt = qd_a, 0.0
    for v0, v1, dt in ends:
        if np.any(np.abs(v0 - prev_v) > amax * max(prev_dt, dt) + 1e-9):
            return False
        prev_v, prev_dt = v1, dt
    return bool(np.all(np.abs(qd_b - prev_v) <= amax * prev_dt + 1e-9))


def _with_profile(prep: LinePrep, a: FloatArray, inp: PlannerInput) -> LinePrep:
    """``prep`` with q'(s) and q''(s) for the profile (computed here for a line that holds v_r)."""
    if prep.q1 is not None:
        return prep
    s = prep.s
    fine = np.empty(2 * prep.n + 1)
    fine[0::2] = s
    fine[1::2] = 0.5 * (s[:-1] + s[1:])
    q1, q2, bad = line_profile.line_coefficients(a, prep.direction, fine, np.asarray(inp.arm.links, dtype=float))
    if bad >= 0:
        _raise_unreachable(a + fine[bad] * prep.direction, 0, inp.arm)
    return prep._replace(q1=q1, q2=q2)


def line_reach_speed(a: FloatArray, b: FloatArray, v_start: float, inp: PlannerInput) -> float:
    """Speed (m/s) at ``b`` of the full-acceleration via pass from ``v_start`` at ``a``.

    Capped at the planner's rated velocity.  It is the highest speed a line
    a -> b can end at when it starts at ``v_start`` (and, run from b to a, the
    highest speed it can start at to end at ``v_start``); the planner rejects
    corner speeds beyond it ("too short to speed up / slow").
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    prep = _line_prep(a, b, inp)
    if not prep.holds_rated:  # the time-optimal profile with a free end speed
        x, _, status = _profile(prep, v_start, 0.0, inp.rated_velocity, inp, clamp_start=True)
        return float(min(math.sqrt(x[-1]), inp.rated_velocity)) if status == line_profile.OK else 0.0
    L, d, n, s, q, J = prep[:6]
    qd0 = _kin.solve_one(J[0], d * v_start)
    k, _, _, _, v = _via_pass(q, J, qd0, np.asarray(inp.accel_limit), inp.rated_velocity)
    return float(min(v[k], inp.rated_velocity)) if k == n else float(inp.rated_velocity)


def _full_corners(wp: FloatArray, rho_c: float, rule: RadiusRule) -> list[CornerGeometry | None]:
    """The arc at each interior waypoint at the full clearance ``rho_c`` (None where collinear)."""
    out: list[CornerGeometry | None] = []
    for i in range(1, len(wp) - 1):
        beta = interior_angle(wp[i - 1], wp[i], wp[i + 1])
        if math.pi - beta < COLLINEAR_TURN_RAD:
            out.append(None)
            continue
        if beta < MIN_INTERIOR_ANGLE_RAD:
            raise ValueError(
                f"waypoint {i} is a reversal corner: interior angle {math.degrees(beta):.4g} deg, "
                f"below the minimum {math.degrees(MIN_INTERIOR_ANGLE_RAD):.4g} deg"
            )
        out.append(corner_geometry(wp[i - 1], wp[i], wp[i + 1], rho_c, i, rule))
    return out


def _clearance(tolerance: float, tolerance_margin: float, rule: RadiusRule) -> float:
    return tolerance * (1.0 - tolerance_margin) if rule == "errata" else tolerance


def _arc_use(wp: FloatArray, corners: Sequence[CornerGeometry | None]) -> tuple[FloatArray, FloatArray]:
    """Per segment: its length (m) and the length its two end arcs take from it (m)."""
    seglen = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    used = np.zeros(len(wp) - 1)
    for g in corners:
        if g is not None:
            used[g.index - 1] += g.tangent_length
            used[g.index] += g.tangent_length
    return seglen, used


def polyline_corners(
    wp: FloatArray, tolerance: float, tolerance_margin: float, rule: RadiusRule = "errata"
) -> list[CornerGeometry | None]:
    """The arc at each interior waypoint (None where collinear), as the planner builds it.

    The errata rule uses the clearance ``rho_c = tolerance (1 - tolerance_margin)``; the
    chapter rule uses the tolerance itself (eq. 8).  Where the arcs at that clearance
    would need all of a segment or more (a nearly straight corner, or two corners close
    together), both arcs on it are shrunk so that together they take ``ARC_FIT_SHARE`` of
    it: the tolerance is a bound, not a target.  The tangent length is proportional to
    the clearance, so an arc's clearance shrinks by the factor of its tighter leg.
    Raises ValueError for a reversal corner.
    """
    rho_c = _clearance(tolerance, tolerance_margin, rule)
    full = _full_corners(wp, rho_c, rule)
    seglen, used = _arc_use(wp, full)
    scale = np.where(used >= seglen, ARC_FIT_SHARE * seglen / np.maximum(used, 1e-300), 1.0)
    out: list[CornerGeometry | None] = []
    for g in full:
        if g is None or min(scale[g.index - 1], scale[g.index]) >= 1.0:
            out.append(g)
            continue
        f = float(min(scale[g.index - 1], scale[g.index]))
        i = g.index
        out.append(corner_geometry(wp[i - 1], wp[i], wp[i + 1], rho_c * f, i, rule))
    return out


def arcs_fit_at_full_tolerance(wp: FloatArray, tolerance: float, tolerance_margin: float,
                               rule: RadiusRule = "errata") -> bool:  # fmt: skip
    """True when no arc needed shrinking: at the full clearance, the arcs leave part of every segment."""
    seglen, used = _arc_use(wp, _full_corners(wp, _clearance(tolerance, tolerance_margin, rule), rule))
    return bool(np.all(used < seglen))


def path_points(
    wp: FloatArray, corners: Sequence[CornerGeometry | None], step: float = 2.0e-3
) -> tuple[FloatArray, FloatArray]:
    """Points (m) every ``step`` (m) or closer along the rounded path, and its unit tangents there.

    Lines between the arcs of ``corners`` (:func:`polyline_corners`), then each arc;
    both ends of every piece are included.  Shapes (N, 3).
    """
    pts, tans = [], []
    p_from = np.asarray(wp[0], dtype=float)
    ends = [g for g in corners if g is not None]

    def line(a: FloatArray, b: FloatArray) -> None:
        L = float(np.linalg.norm(b - a))
        if L <= 0.0:
            return
        n = max(1, int(math.ceil(L / step)))
        pts.append(a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a))
        tans.append(np.broadcast_to((b - a) / L, (n + 1, 3)))

    for g in ends:
        line(p_from, g.start)
        phi = np.linspace(0.0, g.angle, max(2, int(math.ceil(g.length / step)) + 1))
        pts.append(g.point(phi))
        tans.append(g.tangent(phi))
        p_from = g.end
    line(p_from, np.asarray(wp[-1], dtype=float))
    return np.concatenate(pts), np.ascontiguousarray(np.concatenate(tans))


def check_polyline(wp: FloatArray, arm: ArmParams) -> tuple[FloatArray, FloatArray]:
    """Reject repeated and unreachable waypoints.

    Returns the segment lengths (m), shape (n-1,), and the waypoints' joint angles (rad), shape (n, 3).
    """
    seglen = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    for i, L in enumerate(seglen):
        if L < MIN_SEGMENT_M:
            raise ValueError(f"waypoints {i} and {i + 1} repeat the point {tuple(wp[i])} m; remove one")
    q, _, bad = _kin.ik_jac_batch(np.ascontiguousarray(wp, dtype=float), np.asarray(arm.links, dtype=float))
    _raise_unreachable(wp, bad, arm)  # names the first unreachable waypoint and how far out it is
    return seglen, q


@dataclass(frozen=True)
class PathGeometry:
    """What the planner derives from the path alone, independent of the speeds.

    Built by :func:`path_geometry`; pass it to :func:`plan` to plan many corner
    velocities on one path (the envs do, once per task).

    Attributes
    ----------
    key : tuple
        The inputs it was built from (waypoints, tolerance, margin, radius rule,
        via spacing, arm, v_r, limits); :func:`plan` checks it.
    seglen : ndarray, shape (n-1,)
        Segment lengths (m).
    q_wp : ndarray, shape (n, 3)
        Joint angles at the waypoints (rad).
    corners : tuple of CornerGeometry
        The real corners.
    lines : tuple of LinePrep
        Per line between corners, the speed-independent part of the via pass.
    """

    key: tuple[object, ...]
    seglen: FloatArray
    q_wp: FloatArray
    corners: tuple[CornerGeometry, ...]
    lines: tuple[LinePrep, ...]


def _geometry_key(inp: PlannerInput) -> tuple[object, ...]:
    return (inp.waypoints.tobytes(), inp.waypoints.shape, inp.tolerance, inp.tolerance_margin, inp.radius_rule,
            inp.via_spacing, inp.arm, inp.rated_velocity, tuple(inp.accel_limit))  # fmt: skip


def path_geometry(inp: PlannerInput) -> PathGeometry:
    """The speed-independent part of :func:`plan` (same errors as :func:`plan` for the path)."""
    wp = inp.waypoints
    seglen, q_wp = check_polyline(wp, inp.arm)
    corners = tuple(g for g in polyline_corners(wp, inp.tolerance, inp.tolerance_margin, inp.radius_rule) if g)
    ends = [wp[0]] + [p for g in corners for p in (g.start, g.end)] + [wp[-1]]
    lines = tuple(_line_prep(ends[2 * k], ends[2 * k + 1], inp) for k in range(len(corners) + 1))
    return PathGeometry(_geometry_key(inp), seglen, q_wp, corners, lines)


def plan(inp: PlannerInput, geometry: PathGeometry | None = None) -> RealizableTrajectory:
    """Plan the realizable trajectory through ``inp.waypoints``.

    Parameters
    ----------
    inp : PlannerInput
    geometry : PathGeometry, optional
        :func:`path_geometry` of the same input (only the corner velocities
        may differ); saves recomputing it.

    Raises
    ------
    ValueError
        With the reason: repeated waypoints, a reversal corner, an unreachable
        point, or corner speeds a line is too short to connect.  Lines the joints
        cannot hold at v_r and arcs that do not fit their legs are not errors
        (module docstring).
    """
    if geometry is None:
        geometry = path_geometry(inp)
    elif geometry.key != _geometry_key(inp):
        raise ValueError("plan(): the PathGeometry was built for a different path or limits")
    wp = inp.waypoints
    speeds: list[float] = []
    for g in geometry.corners:
        # Arc speed after eq. (9)'s rounding to a whole number of samples.
        nsamp = max(1, int(math.ceil(g.length / (inp.corner_velocity[g.index - 1] * inp.ts) - 1e-9)))
        speeds.append(g.length / (nsamp * inp.ts))
    # Lines between: start / arc exits and arc entries / end.
    pieces: list[Piece] = []
    t = 0.0
    p_from, v_from = wp[0], 0.0
    seg = 0
    for k, (g, v) in enumerate(zip(geometry.corners, speeds)):
        pieces += _line_pieces(p_from, g.start, v_from, v, inp, t, seg, geometry.lines[k])
        t = pieces[-1].t0 + pieces[-1].duration
        pieces.append(CartesianPiece(f"corner-{g.index}", t, g.length / v, v, "arc", g.start, g.e2, g))
        t += pieces[-1].duration
        p_from, v_from, seg = g.end, v, g.index
    pieces += _line_pieces(p_from, wp[-1], v_from, 0.0, inp, t, seg, geometry.lines[-1])
    return RealizableTrajectory(tuple(pieces), geometry.corners, inp.ts, inp.arm, geometry.q_wp[-1], wp[-1].copy())
