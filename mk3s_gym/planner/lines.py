"""Lines and limits: the speed profile of each line, and the speed limits of lines and arcs."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from .. import kinematics
from ..arm import ArmParams, ik, jacobian, jdot_qd, solve3
from . import kernels
from .geometry import CornerGeometry, raise_unreachable
from .input import PlannerInput
from .trajectory import CartesianPiece, Piece, ProfiledLinePiece, ViaPiece

FloatArray = NDArray[np.float64]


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


#: Refinement of :func:`corner_speed_limit` around each joint's worst grid point: rounds of
#: REFINE_POINTS points spanning the previous round's neighbours (a shrink of (REFINE_POINTS - 1) / 2 per round).
REFINE_ROUNDS, REFINE_POINTS = 5, 17


def corner_speed_limit(
    geom: CornerGeometry, accel_limit: Sequence[float], arm: ArmParams, n_grid: int = 257
) -> CornerSpeedLimit:
    """Kinematic corner limit: ``min over arc and joints of sqrt(a_j / |c_j|)``.

    A dense grid over the arc (entry and exit included) is refined around the
    worst grid point of each joint by :data:`REFINE_ROUNDS` rounds of
    :data:`REFINE_POINTS`-point grids (all three joints in one evaluation per round),
    each spanning the previous best point's neighbours: the binding angle to
    ``grid step / 8**5`` (about 1e-7 of the arc), so ``|c|`` near its smooth maximum
    to about 1e-14 relative.
    """
    amax = np.asarray(accel_limit, dtype=float)
    phis = np.linspace(0.0, geom.angle, n_grid)
    c = np.abs(arc_accel_coefficients(geom, phis, arm))
    idx = np.argmax(c, axis=0)
    cj = c[idx, np.arange(3)]
    pj = phis[idx]
    h = np.full(3, phis[1] - phis[0])
    t = np.linspace(-1.0, 1.0, REFINE_POINTS)
    for _ in range(REFINE_ROUNDS):
        cand = np.clip(pj[:, None] + h[:, None] * t[None, :], 0.0, geom.angle)  # (3, P)
        cc = np.abs(arc_accel_coefficients(geom, cand.ravel(), arm)).reshape(3, REFINE_POINTS, 3)
        own = cc[np.arange(3), :, np.arange(3)]  # joint j's |c_j| at its own candidates, (3, P)
        k = np.argmax(own, axis=1)
        better = own[np.arange(3), k] > cj
        cj = np.where(better, own[np.arange(3), k], cj)
        pj = np.where(better, cand[np.arange(3), k], pj)
        h = h * 2.0 / (REFINE_POINTS - 1)
    v = np.where(cj > 0, np.sqrt(amax / np.where(cj > 0, cj, 1.0)), math.inf)
    j = int(np.argmin(v))
    return CornerSpeedLimit(v_max=float(v[j]), joint=j, phi=float(pj[j]))


class LinePrep(NamedTuple):
    """The speed-independent part of one line's plan (:func:`line_prep`)."""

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


def line_prep(a: FloatArray, b: FloatArray, inp: PlannerInput) -> LinePrep:
    """Length L (m), direction, via count n, via arc lengths s (m), and per via point the
    joint angles and Jacobian, plus the middle piece's demand: its qdd is v_r^2 c(s) with
    c = J^-1 (-Jdot q' q') for unit speed (deviations §5 with zero curvature).  A line whose
    demand at v_r exceeds a limit also gets q'(s) and q''(s) for its time-optimal profile
    (:mod:`~mk3s_gym.planner.kernels`).  Independent of the speeds, so :class:`PathGeometry`
    computes it once per path."""
    L = float(np.linalg.norm(b - a))
    d = (b - a) / L
    n = max(1, int(math.ceil(L / inp.via_spacing)))
    s = np.arange(n + 1, dtype=np.float64) * (L / n)
    s[-1] = L
    links = np.asarray(inp.arm.links, dtype=float)
    q, J, cl, bad = kernels.line_prep(a, d, s, links)
    if bad >= 0:
        try:
            raise_unreachable(a + s[bad] * d, 0, inp.arm)
        except ValueError as exc:  # the point lies between waypoints: say which stretch of the path
            ends = " to ".join("(" + ", ".join(f"{float(x):.4g}" for x in p) + ")" for p in (a, b))
            raise ValueError(f"the path's line from {ends} m: {exc}") from None
    vr = inp.rated_velocity
    holds = bool(np.all(vr * vr * cl <= np.asarray(inp.accel_limit)))
    prep = LinePrep(L, d, n, s, q, J, cl, holds, None, None)
    return prep if holds else with_profile(prep, a, inp)


class LineTooShort(ValueError):
    """A line too short to join its two speeds within the joint acceleration limits.

    Attributes
    ----------
    segment : int
        The line: segment k joins waypoints k and k + 1 (corner k - 1 to corner k).
    v_start, v_end : float
        The speeds (m/s) it was asked to join.
    slow : bool
        True if it could not slow down to ``v_end``, False if it could not speed up.
    """

    def __init__(self, segment: int, v_start: float, v_end: float, slow: bool) -> None:
        what = f"slow from {v_start:.6g} m/s to" if slow else f"speed up from {v_start:.6g} m/s to"
        super().__init__(
            f"segment {segment} (waypoints {segment}-{segment + 1}) is too short to {what} {v_end:.6g} m/s "
            "within the joint acceleration limits; lower the corner velocity"
        )
        self.segment, self.v_start, self.v_end, self.slow = segment, v_start, v_end, slow


def too_short(seg: int, v_start: float, v_end: float, slow: bool) -> LineTooShort:
    return LineTooShort(seg, v_start, v_end, slow)


def profile(prep: LinePrep, v_start: float, v_end_lo: float, v_end_hi: float,
             inp: PlannerInput, clamp_start: bool = False) -> tuple[FloatArray, FloatArray, int]:  # fmt: skip
    """:func:`~mk3s_gym.kernels.profile_kernel` on a prepared line: (x, u, status)."""
    assert prep.q1 is not None and prep.q2 is not None
    ds = np.diff(prep.s)
    vr = inp.rated_velocity
    return kernels.profile_kernel(
        ds, prep.q1, prep.q2, np.asarray(inp.accel_limit), vr * vr, v_start * v_start,
        v_end_lo * v_end_lo, v_end_hi * v_end_hi, clamp_start,
    )  # fmt: skip


def profile_piece(a: FloatArray, prep: LinePrep, v_start: float, v_end: float, inp: PlannerInput,
                   t0: float, seg: int) -> ProfiledLinePiece:  # fmt: skip
    """The time-optimal line of a line the joints cannot hold at v_r (docs/deviations.md §7)."""
    x, u, status = profile(prep, v_start, v_end, v_end, inp)
    if status == kernels.TOO_FAST_AT_START:
        raise too_short(seg, v_start, v_end, slow=True)
    if status != kernels.OK:
        raise too_short(seg, v_start, v_end, slow=False)
    ds = np.diff(prep.s)
    dt = kernels.interval_times(ds, x)
    starts = np.concatenate(([0.0], np.cumsum(dt)[:-1]))
    return ProfiledLinePiece("profile", t0, starts, dt, prep.s[:-1].copy(), np.sqrt(x[:-1]), u,
                             np.asarray(a, dtype=float).copy(), prep.direction.copy())  # fmt: skip


def line_pieces(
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
    prep = prep if prep is not None else line_prep(a, b, inp)
    if not prep.holds_rated:
        return [profile_piece(a, prep, v_start, v_end, inp, t0, seg)]
    L, d, n, s, q, J = prep[:6]
    qd_a = kinematics.solve_one(J[0], d * v_start)
    qd_b = kinematics.solve_one(J[-1], d * v_end)
    Kf, dtf, qddf, qdf, vf = kernels.via_pass(q, J, qd_a, amax, vr)
    Kr, dtr, qddr, qdr, vr_rev = kernels.via_pass(q[::-1].copy(), J[::-1].copy(), -qd_b, amax, vr)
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
            raise too_short(seg, v_start, v_end, slow=True)
        if not vfx[n] >= v_end * (1 - 1e-9) and kf == n:
            raise too_short(seg, v_start, v_end, slow=False)
        kc = kb + int(np.argmax(vfx[kb : kf + 1] >= vb[kb : kf + 1]))
        join_f, target_f, mid = kc, float(vb[kc]), False
    # Forward intervals [0, join_f); the last is retimed to end at target_f.
    join_r = kb if mid else join_f
    fwd_dt, fwd_qdd, fwd_qd = dtf[:join_f].copy(), qddf[:join_f].copy(), qdf[:join_f].copy()
    fwd_ret = np.zeros(join_f, dtype=bool)
    if join_f > 0:
        k = join_f - 1
        tnew = kernels.retime_interval(q[k + 1] - q[k], qdf[k], J[k + 1], amax, target_f, dtf[k], ds)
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
        tnew = kernels.retime_interval(qrev[i + 1] - qrev[i], qdr[i], Jrev[i + 1], amax, vr, dtr[i], ds)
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
    if not joins_continuous(pieces, qd_a, qd_b, J, d, vr, join_f, join_r, ds, amax):
        # The chapter's pieces failed to meet (a retiming with no feasible time left a jump in
        # the joint velocity): this line is not feasible their way, so it runs the profile.
        return [profile_piece(a, with_profile(prep, a, inp), v_start, v_end, inp, t0, seg)]
    return pieces


def joins_continuous(pieces: Sequence[Piece], qd_a: FloatArray, qd_b: FloatArray, J: FloatArray, d: FloatArray,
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
            ends.append((kinematics.solve_one(J[join_f], d * vr), kinematics.solve_one(J[join_r], d * vr), ds / vr))
    prev_v, prev_dt = qd_a, 0.0
    for v0, v1, dt in ends:
        if np.any(np.abs(v0 - prev_v) > amax * max(prev_dt, dt) + 1e-9):
            return False
        prev_v, prev_dt = v1, dt
    return bool(np.all(np.abs(qd_b - prev_v) <= amax * prev_dt + 1e-9))


def with_profile(prep: LinePrep, a: FloatArray, inp: PlannerInput) -> LinePrep:
    """``prep`` with q'(s) and q''(s) for the profile (computed here for a line that holds v_r)."""
    if prep.q1 is not None:
        return prep
    s = prep.s
    fine = np.empty(2 * prep.n + 1)
    fine[0::2] = s
    fine[1::2] = 0.5 * (s[:-1] + s[1:])
    q1, q2, bad = kernels.line_coefficients(a, prep.direction, fine, np.asarray(inp.arm.links, dtype=float))
    if bad >= 0:
        raise_unreachable(a + fine[bad] * prep.direction, 0, inp.arm)
    return prep._replace(q1=q1, q2=q2)


def line_reach_speed(a: FloatArray, b: FloatArray, v_start: float, inp: PlannerInput) -> float:
    """Speed (m/s) at ``b`` of the full-acceleration via pass from ``v_start`` at ``a``.

    Capped at the planner's rated velocity.  It is the highest speed a line
    a -> b can end at when it starts at ``v_start`` (and, run from b to a, the
    highest speed it can start at to end at ``v_start``); the planner rejects
    corner speeds beyond it ("too short to speed up / slow").  One compiled call
    (:func:`~mk3s_gym.planner.kernels.line_reach_kernel`) on :func:`line_prep`'s grid:
    the time-optimal profile with a free end speed where the joints cannot hold v_r.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    L = float(np.linalg.norm(b - a))  # as line_prep computes them
    d = (b - a) / L
    links = np.asarray(inp.arm.links, dtype=float)
    speed, bad_s = kernels.line_reach_kernel(
        a, d, L, inp.via_spacing, float(v_start), links, np.asarray(inp.accel_limit, dtype=float), inp.rated_velocity
    )
    if bad_s >= 0.0:
        raise_unreachable(a + bad_s * d, 0, inp.arm)
    return float(speed)
