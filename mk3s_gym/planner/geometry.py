"""Corners, arcs and path validation: the speed-independent geometry of a rounded polyline."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from .. import kinematics
from ..arm import ArmParams, ik
from . import kernels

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
    f = np.asarray
    return float(kernels.interior_angle(f(a, dtype=float), f(b, dtype=float), f(c, dtype=float)))


def corner_geometry(
    a: FloatArray, b: FloatArray, c: FloatArray, rho: float, index: int, rule: RadiusRule = "errata"
) -> CornerGeometry:
    """Arc tangent to legs AB and BC at corner B.

    ``rho`` is the clearance the arc midpoint keeps from the legs (m) for the
    errata rule; the chapter rule uses ``2 rho`` (deviations §3).
    """
    k = 1.0 if rule == "errata" else 2.0
    b = np.asarray(b, dtype=float)
    beta, r, tl, center, e1, e2 = kernels.corner_arc(np.asarray(a, dtype=float), b, np.asarray(c, dtype=float),
                                                     float(rho), k)  # fmt: skip
    return CornerGeometry(index, b.copy(), float(beta), float(r), float(tl), center, e1, e2, math.pi - beta, k * rho)


def raise_unreachable(p: FloatArray, bad: int, arm: ArmParams) -> None:
    if bad >= 0:
        pt = np.atleast_2d(p)[bad]
        ik(pt, arm)  # raises with the message that names the point
        raise ValueError(f"point {tuple(pt)} m is unreachable")  # pragma: no cover


def full_corners(wp: FloatArray, rho_c: float, rule: RadiusRule) -> list[CornerGeometry | None]:
    """The arc at each interior waypoint at the full clearance ``rho_c`` (None where collinear)."""
    w = np.ascontiguousarray(wp, dtype=float)
    # A task's corners are asked for several times (acceptance, geometry, observation): keep the last few.
    return list(_full_corners_of(w.tobytes(), w.shape[0], float(rho_c), rule))


@functools.lru_cache(maxsize=64)
def _full_corners_of(key: bytes, n: int, rho_c: float, rule: RadiusRule) -> tuple[CornerGeometry | None, ...]:
    wp = np.frombuffer(key, dtype=np.float64).reshape(n, 3)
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
        c = corner_geometry(wp[i - 1], wp[i], wp[i + 1], rho_c, i, rule)
        for a in (c.vertex, c.center, c.e1, c.e2):  # shared by the cache's callers: read-only
            a.flags.writeable = False
        out.append(c)
    return tuple(out)


def clearance(tolerance: float, tolerance_margin: float, rule: RadiusRule) -> float:
    return tolerance * (1.0 - tolerance_margin) if rule == "errata" else tolerance


def arc_use(wp: FloatArray, corners: Sequence[CornerGeometry | None]) -> tuple[FloatArray, FloatArray]:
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
    rho_c = clearance(tolerance, tolerance_margin, rule)
    full = full_corners(wp, rho_c, rule)
    seglen, used = arc_use(wp, full)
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
    seglen, used = arc_use(wp, full_corners(wp, clearance(tolerance, tolerance_margin, rule), rule))
    return bool(np.all(used < seglen))


def path_points(
    wp: FloatArray, corners: Sequence[CornerGeometry | None], step: float = 2.0e-3
) -> tuple[FloatArray, FloatArray]:
    """Points (m) every ``step`` (m) or closer along the rounded path, and its unit tangents there.

    Lines between the arcs of ``corners`` (:func:`polyline_corners`), then each arc;
    both ends of every piece are included.  Shapes (N, 3).  Each piece's points are
    ``np.linspace``'s over it (a line's fraction, an arc's angle), computed for all pieces
    at once: the numbers of a piece-by-piece construction, in a few array operations.
    """
    arcs = [g for g in corners if g is not None]
    # Each line runs from the end of the previous arc (the first waypoint) to the next arc's start.
    starts = [np.asarray(wp[0], dtype=float)]
    stops = []
    if arcs:
        center = np.array([g.center for g in arcs])
        e1 = np.array([g.e1 for g in arcs])
        e2 = np.array([g.e2 for g in arcs])
        radius = np.array([g.radius for g in arcs])
        angle = np.array([g.angle for g in arcs])
        end = center + radius[:, None] * (np.cos(angle)[:, None] * e1 + np.sin(angle)[:, None] * e2)
        for i, g in enumerate(arcs):
            stops.append(g.start)
            starts.append(end[i])
    stops.append(np.asarray(wp[-1], dtype=float))
    # Lines: fractions t of each, a + t (b - a), tangent (b - a) / |b - a| (a zero-length line has none).
    line_rows: list[int] = []
    line_t: list[FloatArray] = []
    line_pieces = []
    for a, b in zip(starts, stops):
        d = b - a
        L = float(np.linalg.norm(d))
        if L <= 0.0:
            line_pieces.append(None)
            continue
        n = max(1, int(math.ceil(L / step)))
        line_t.append(_linspace(0.0, 1.0, n + 1))
        line_rows.append(n + 1)
        line_pieces.append((a, d, d / L))
    # Arcs: angles phi of each, the arc's point and tangent there.
    arc_t = [_linspace(0.0, g.angle, max(2, int(math.ceil(g.length / step)) + 1)) for g in arcs]
    phi = np.concatenate(arc_t) if arcs else np.zeros(0)
    cs, sn = np.cos(phi)[:, None], np.sin(phi)[:, None]
    if arcs:
        rows = [t.size for t in arc_t]
        ac, ar = np.repeat(center, rows, axis=0), np.repeat(radius, rows)[:, None]
        a1, a2 = np.repeat(e1, rows, axis=0), np.repeat(e2, rows, axis=0)
        arc_pts = ac + ar * (cs * a1 + sn * a2)
        arc_tan = -sn * a1 + cs * a2
    kept = [x for x in line_pieces if x is not None]
    if kept:
        t = np.concatenate(line_t)[:, None]
        la = np.repeat(np.array([x[0] for x in kept]), line_rows, axis=0)
        ld = np.repeat(np.array([x[1] for x in kept]), line_rows, axis=0)
        line_pts = la + t * ld
        line_tan = np.repeat(np.array([x[2] for x in kept]), line_rows, axis=0)
    # Interleave in path order: line 0, arc 0, line 1, arc 1, ..., the last line.
    pts, tans = [], []
    lo_l = lo_a = j = 0
    for i, piece in enumerate(line_pieces):
        if piece is not None:
            rows_l = line_rows[j]
            j += 1
            pts.append(line_pts[lo_l: lo_l + rows_l])
            tans.append(line_tan[lo_l: lo_l + rows_l])
            lo_l += rows_l
        if i < len(arcs):
            m = arc_t[i].size
            pts.append(arc_pts[lo_a: lo_a + m])
            tans.append(arc_tan[lo_a: lo_a + m])
            lo_a += m
    return np.concatenate(pts), np.ascontiguousarray(np.concatenate(tans))


def _linspace(start: float, stop: float, num: int) -> FloatArray:
    """``np.linspace(start, stop, num)`` (num >= 2, a non-zero step), the same numbers without its overhead."""
    step = (stop - start) / (num - 1)
    if step == 0.0:
        return np.linspace(start, stop, num)
    y = np.arange(num, dtype=float) * step + start
    y[-1] = stop
    return y


def check_polyline(wp: FloatArray, arm: ArmParams) -> tuple[FloatArray, FloatArray]:
    """Reject repeated and unreachable waypoints, and segments through joint 1's +-180 deg limit.

    Returns the segment lengths (m), shape (n-1,), and the waypoints' joint angles (rad), shape (n, 3).
    """
    seglen = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    for i, L in enumerate(seglen):
        if L < MIN_SEGMENT_M:
            point = tuple(float(x) for x in wp[i])
            raise ValueError(f"waypoints {i} and {i + 1} repeat the point {point} m; remove one")
    w = np.ascontiguousarray(wp, dtype=float)
    q, _, bad = kinematics.ik_jac_batch(w, np.asarray(arm.links, dtype=float))
    raise_unreachable(wp, bad, arm)  # names the first unreachable waypoint and how far out it is
    i = kernels.base_axis_crossing(w)
    if i >= 0:
        raise ValueError(base_axis_message(w, i, arm))
    i = kernels.joint1_limit_crossing(w)
    if i >= 0:
        raise ValueError(joint1_limit_message(w, i))
    return seglen, q


#: A segment whose interior comes closer than this (m) to the base axis x = y = 0 passes through it:
#: waypoints written to pass exactly through it (the shoulder point, say) miss it by a rounding
#: error of their decimals (1e-17 m), which the exact test of
#: :func:`~mk3s_gym.planner.kernels.base_axis_crossing` does not catch.  As for repeated waypoints.
AXIS_CLEARANCE_M = MIN_SEGMENT_M


def base_axis_message(wp: FloatArray, i: int, arm: ArmParams) -> str:
    """Why segment ``i`` of ``wp`` (m), which passes through the base axis, is rejected."""
    a, b = wp[i], wp[i + 1]
    t = (a[0] * a[0] + a[1] * a[1]) / ((a[0] - b[0]) * a[0] + (a[1] - b[1]) * a[1])
    z = a[2] + t * (b[2] - a[2])
    where = f"z = {z:.4g} m"
    if abs(z - arm.links[0]) < AXIS_CLEARANCE_M:
        where += " (the shoulder point, where the arm is singular too)"
    return (
        f"segment {i} (waypoints {i}-{i + 1}) passes through the base axis x = y = 0 at {where}, where "
        "joint 1 is undefined (it would turn 180 deg at once); move the path off the axis"
    )


def check_axis_clearance(wp: FloatArray, arm: ArmParams) -> None:
    """Reject a segment that passes through the base axis but for a rounding error of its waypoints'
    decimals (:data:`AXIS_CLEARANCE_M`), as :func:`check_polyline` rejects one exactly through it.
    A check of the task files (``mk3s``) only: the planner and the envs keep the exact test."""
    w = np.ascontiguousarray(wp, dtype=float)
    i = near_axis_crossing(w)
    if i >= 0:
        raise ValueError(base_axis_message(w, i, arm))


def near_axis_crossing(wp: FloatArray, clearance: float = AXIS_CLEARANCE_M) -> int:
    """The first segment of ``wp`` (m) whose interior passes within ``clearance`` (m) of the base
    axis x = y = 0, or -1.  Its ends are checked as waypoints."""
    a, b = wp[:-1, :2], wp[1:, :2]
    d = b - a
    dd = np.einsum("ij,ij->i", d, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -np.einsum("ij,ij->i", a, d) / dd  # where the segment's line comes closest to the axis
        dist = np.abs(a[:, 0] * d[:, 1] - a[:, 1] * d[:, 0]) / np.sqrt(dd)
    hit = (dd > 0.0) & (t > 0.0) & (t < 1.0) & (dist < clearance)
    return int(np.argmax(hit)) if bool(np.any(hit)) else -1


def joint1_limit_message(wp: FloatArray, i: int) -> str:
    """Why segment ``i`` of ``wp`` (m) is rejected (:func:`~mk3s_gym.planner.kernels.joint1_limit_crossing`)."""
    a, b = wp[i], wp[i + 1]
    x = kernels.joint1_crossing_x(a, b)
    t = 0.0 if b[0] == a[0] else (x - a[0]) / (b[0] - a[0])
    z = a[2] + t * (b[2] - a[2])
    return (
        f"segment {i} (waypoints {i}-{i + 1}) passes behind the base through joint 1's limit of +-180 deg "
        f"(the half-plane y = 0, x < 0) at ({x:.4g}, 0, {z:.4g}) m; joint 1 turns within (-180, 180] deg: "
        "rotate the path about the z axis, or move it, so that it does not cross behind the base"
    )
