"""Performance metrics of one executed trajectory (chapter §2.3, constraints 5-7).

:func:`compute_metrics` scores a whole run; :func:`segment_reports` breaks a
planned run down per corner (requested and run arc speed, deviation, contour
error) and per line (planned and simulated peak speed, profile or not).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numba
import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:  # the planner imports nothing from here, but keep this module at the bottom of the graph
    from .planner import RealizableTrajectory

FloatArray = NDArray[np.float64]

#: Relative slack on the rated velocity before constraint (6) counts as broken.
SPEED_RTOL = 1e-6


#: Slack (m) on the pruning bound of :func:`polyline_distance`: far above the rounding of the
#: bound (about 1e-12 m after 1e5 samples), far below the gap between a path's legs.
PRUNE_SLACK_M = 1.0e-9
#: Fewest legs on which :func:`polyline_distance` prunes (measured: no gain on 3 legs).
PRUNE_MIN_LEGS = 4


@numba.njit(cache=True)
def polyline_distance_brute(p: FloatArray, waypoints: FloatArray) -> FloatArray:
    """Distance (m) of each point ``p`` (N, 3) to the polyline ``waypoints`` (n, 3), every leg
    of every point: the definition that :func:`polyline_distance` reproduces bit for bit."""
    n = p.shape[0]
    m = waypoints.shape[0] - 1
    d = np.empty((max(m, 0), 3))
    inv = np.empty(max(m, 0))
    for i in range(m):
        for c in range(3):
            d[i, c] = waypoints[i + 1, c] - waypoints[i, c]
        inv[i] = 1.0 / (d[i, 0] ** 2 + d[i, 1] ** 2 + d[i, 2] ** 2)
    out = np.empty(n)
    for k in range(n):
        best = math.inf
        for i in range(m):
            best = min(best, _leg_e2(p, k, waypoints, d, inv, i))
        out[k] = math.sqrt(best)
    return out


@numba.njit(cache=True, inline="always")
def _leg_e2(p: FloatArray, k: int, waypoints: FloatArray, d: FloatArray, inv: FloatArray, i: int) -> float:
    """Squared distance (m^2) of point k to leg i (clamped projection)."""
    w0 = p[k, 0] - waypoints[i, 0]
    w1 = p[k, 1] - waypoints[i, 1]
    w2 = p[k, 2] - waypoints[i, 2]
    s = min(1.0, max(0.0, (w0 * d[i, 0] + w1 * d[i, 1] + w2 * d[i, 2]) * inv[i]))
    e0, e1, e2 = w0 - s * d[i, 0], w1 - s * d[i, 1], w2 - s * d[i, 2]
    return e0 * e0 + e1 * e1 + e2 * e2


@numba.njit(cache=True)
def polyline_distance(p: FloatArray, waypoints: FloatArray) -> FloatArray:
    """Distance (m) of each point ``p`` (N, 3) to the polyline ``waypoints`` (n, 3).

    Equal, bit for bit, to :func:`polyline_distance_brute`, but a leg is measured only when
    it could be the nearest: a point that has travelled ``D`` since leg i was last measured at
    distance ``d_i`` is at least ``d_i - D`` from it (triangle inequality), so the leg is skipped
    while that bound exceeds the nearest distance found, plus :data:`PRUNE_SLACK_M`.  The minimum
    over the legs measured is then the minimum over all.  Consecutive points of a trajectory
    measure one or two legs each instead of all of them.
    """
    n = p.shape[0]
    m = waypoints.shape[0] - 1
    if m < PRUNE_MIN_LEGS:  # the bookkeeping costs what it saves on so few legs
        return polyline_distance_brute(p, waypoints)
    d = np.empty((m, 3))
    inv = np.empty(m)
    for i in range(m):
        for c in range(3):
            d[i, c] = waypoints[i + 1, c] - waypoints[i, c]
        inv[i] = 1.0 / (d[i, 0] ** 2 + d[i, 1] ** 2 + d[i, 2] ** 2)
    out = np.empty(n)
    key = np.full(m, -math.inf)  # key[i] - travel: lower bound (m) on the distance to leg i
    travel = 0.0  # path length of the points so far (m)
    near = 0  # the leg nearest the previous point
    for k in range(n):
        if k > 0:
            dx, dy, dz = p[k, 0] - p[k - 1, 0], p[k, 1] - p[k - 1, 1], p[k, 2] - p[k - 1, 2]
            travel += math.sqrt(dx * dx + dy * dy + dz * dz)
        best = _leg_e2(p, k, waypoints, d, inv, near)
        key[near] = math.sqrt(best) + travel
        # Legs whose bound is within the nearest distance so far (of leg `near`) plus the slack.
        thr = travel + PRUNE_SLACK_M + math.sqrt(best)
        arg = near
        for i in range(m):
            if key[i] <= thr and i != near:
                e2 = _leg_e2(p, k, waypoints, d, inv, i)
                key[i] = math.sqrt(e2) + travel
                if e2 < best:
                    arg = i
                best = min(best, e2)
        near = arg
        out[k] = math.sqrt(best)
    return out


#: Columns of the running scores of :func:`score_block`.
ACC_MAX_E, ACC_SUM_E2, ACC_MAX_TR2, ACC_MAX_V2, ACC_LAST_OUT = 0, 1, 2, 3, 4
ACC_WIDTH = 5


@numba.njit(cache=True)
def score_block(
    e: FloatArray, p: FloatArray, v: FloatArray, p_ref: FloatArray, end: FloatArray, tol: float,
    lo: int, hi: int, acc: FloatArray, first: int,
) -> None:  # fmt: skip
    """Fold rows ``lo`` to ``hi`` into the running scores ``acc`` (``ACC_*`` columns: max contour
    error (m), sum of squared contour errors (m^2), max squared tracking error and speed, last
    sample outside the tolerance ball around ``end``, -1 if none): consecutive blocks from
    ``[0, 0, 0, 0, -1]`` give :func:`score_rows`'s numbers, bit for bit.  Row k of the arrays
    is sample ``first + k`` of the run (0 for whole-run arrays, a block's start for a block's)."""
    max_e, sum_e2, max_tr2, max_v2 = acc[ACC_MAX_E], acc[ACC_SUM_E2], acc[ACC_MAX_TR2], acc[ACC_MAX_V2]
    last_out = int(acc[ACC_LAST_OUT])
    for k in range(lo, hi):
        max_e = max(max_e, e[k])
        sum_e2 += e[k] * e[k]
        tr2 = 0.0
        v2 = 0.0
        de2 = 0.0
        for i in range(3):
            tr2 += (p[k, i] - p_ref[k, i]) ** 2
            v2 += v[k, i] ** 2
            de2 += (p[k, i] - end[i]) ** 2
        max_tr2 = max(max_tr2, tr2)
        max_v2 = max(max_v2, v2)
        if de2 > tol * tol:
            last_out = first + k
    acc[ACC_MAX_E], acc[ACC_SUM_E2], acc[ACC_MAX_TR2], acc[ACC_MAX_V2] = max_e, sum_e2, max_tr2, max_v2
    acc[ACC_LAST_OUT] = last_out


@numba.njit(cache=True)
def score_rows(
    e: FloatArray, p: FloatArray, v: FloatArray, p_ref: FloatArray, waypoints: FloatArray, tol: float
) -> tuple[float, float, float, float, int]:
    """:func:`scores` from the contour errors ``e`` (N,) already computed (:func:`polyline_distance`)."""
    n = p.shape[0]
    acc = np.zeros(ACC_WIDTH)
    acc[ACC_LAST_OUT] = -1.0
    score_block(e, p, v, p_ref, waypoints[waypoints.shape[0] - 1], tol, 0, n, acc, 0)
    return (acc[ACC_MAX_E], acc[ACC_SUM_E2] / n, math.sqrt(acc[ACC_MAX_TR2]), math.sqrt(acc[ACC_MAX_V2]),
            int(acc[ACC_LAST_OUT]))  # fmt: skip


@numba.njit(cache=True)
def scores(
    p: FloatArray, v: FloatArray, p_ref: FloatArray, waypoints: FloatArray, tol: float
) -> tuple[float, float, float, float, int]:
    """max and mean-square contour error, max tracking error, max speed, last sample outside
    the tolerance ball around the final waypoint (-1 if none)."""
    return score_rows(polyline_distance(p, waypoints), p, v, p_ref, waypoints, tol)


@numba.njit(cache=True)
def absmax_columns(x: FloatArray, y: FloatArray) -> FloatArray:
    """max over rows of max(|x[:, j]|, |y[:, j]|) per column (numpy's strided axis-0
    reduction is ~10x slower here)."""
    out = np.zeros(x.shape[1])
    for k in range(x.shape[0]):
        for j in range(x.shape[1]):
            out[j] = max(out[j], abs(x[k, j]), abs(y[k, j]))
    return out


@dataclass(frozen=True)
class Metrics:
    """Scores of one run.  Units in the names.

    Attributes
    ----------
    cycle_time_s : float
        Time (s) after which the simulated end-effector stays within the
        tolerance of the final waypoint; inf (None in JSON) if it never does
        within the simulated time.
    planned_duration_s : float
        Duration (s) of the taught trajectory.
    max_contour_error_m, rms_contour_error_m : float
        Distance of the simulated end-effector from the objective polyline (m).
    max_tracking_error_m : float
        Distance from the reference (realizable) end-effector position (m).
    max_speed_mps : float
        Peak simulated end-effector speed (m/s).
    max_joint_accel_radps2, max_command_accel_radps2 : list of float
        Per joint, peak |actual| and |commanded| acceleration (rad/s^2); the
        command's peak is over each whole sample period (its start and end).
    saturated_fraction : float
        Fraction of samples with a saturated joint.
    satisfies : dict
        ``acceleration`` (5): no saturation; ``velocity`` (6): speed within
        ``v_r (1 + 1e-6)``; ``tolerance`` (7): max contour error <= rho.
    """

    cycle_time_s: float
    planned_duration_s: float
    max_contour_error_m: float
    rms_contour_error_m: float
    max_tracking_error_m: float
    max_speed_mps: float
    max_joint_accel_radps2: list[float]
    max_command_accel_radps2: list[float]
    saturated_fraction: float
    satisfies: dict[str, bool]

    def to_dict(self) -> dict[str, Any]:
        """Plain data for JSON; a cycle time that never settled (inf) becomes None."""
        # By hand: dataclasses.asdict deep-copies recursively and costs ~0.1 ms per env step.
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["max_joint_accel_radps2"] = list(self.max_joint_accel_radps2)
        d["max_command_accel_radps2"] = list(self.max_command_accel_radps2)
        d["satisfies"] = dict(self.satisfies)
        if not math.isfinite(d["cycle_time_s"]):
            d["cycle_time_s"] = None
        return d


def compute_metrics(
    t: FloatArray,
    p: FloatArray,
    v: FloatArray,
    p_ref: FloatArray,
    thdd: FloatArray,
    z: FloatArray,
    saturated: NDArray[np.bool_],
    waypoints: FloatArray,
    planned_duration: float,
    rated_velocity: float,
    tolerance: float,
    z_end: FloatArray | None = None,
) -> Metrics:
    """Score a simulated run.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times (s).
    p, v : ndarray, shape (N, 3)
        Simulated end-effector position (m) and velocity (m/s).
    p_ref : ndarray, shape (N, 3)
        Reference end-effector position (m).
    thdd, z : ndarray, shape (N, 3)
        Actual and commanded joint accelerations (rad/s^2).
    z_end : ndarray, shape (N, 3), optional
        The command at the end of each period (:class:`~mk3s_gym.servo.ServoResponse`);
        with it the reported peak command is over whole periods and agrees
        with the saturation flag.
    saturated : ndarray of bool, shape (N,)
    waypoints : ndarray, shape (n, 3)
        The objective polyline (m).
    """
    max_e, ms_e, max_tr, max_v, last_out = scores(
        np.ascontiguousarray(p), np.ascontiguousarray(v), np.ascontiguousarray(p_ref),
        np.ascontiguousarray(waypoints), float(tolerance),
    )  # fmt: skip
    if last_out + 1 < t.size:
        cycle = float(t[last_out + 1])
    else:
        cycle = math.inf  # never settled within the simulated time
    sat_frac = float(np.count_nonzero(saturated)) / saturated.size
    return Metrics(
        cycle_time_s=cycle,
        planned_duration_s=float(planned_duration),
        max_contour_error_m=max_e,
        rms_contour_error_m=math.sqrt(ms_e),
        max_tracking_error_m=max_tr,
        max_speed_mps=max_v,
        max_joint_accel_radps2=[float(x) for x in absmax_columns(thdd, thdd)],
        max_command_accel_radps2=[float(x) for x in absmax_columns(z, z if z_end is None else z_end)],
        saturated_fraction=sat_frac,
        satisfies={
            "acceleration": sat_frac == 0.0,
            "velocity": max_v <= rated_velocity * (1.0 + SPEED_RTOL),
            "tolerance": max_e <= tolerance,
        },
    )


# --------------------------------------------------------------------------- per corner and per line


@dataclass(frozen=True)
class CornerReport:
    """One interior waypoint of a planned run.

    Attributes
    ----------
    index : int
        Waypoint index (the planner's piece ``corner-<index>``).
    requested_vt_mps : float
        The v_t the plan was asked for (m/s).
    arc_speed_mps : float or None
        The speed the arc is run at (m/s): the request rounded down to whole
        samples on the arc (eq. 9).  None where the waypoint is collinear (no arc).
    deviation_m : float or None
        Distance of the arc's midpoint from the legs (m).
    max_contour_error_m : float or None
        Largest contour error (m) over the samples whose reference lies on
        this corner's arc.
    """

    index: int
    requested_vt_mps: float
    arc_speed_mps: float | None
    deviation_m: float | None
    max_contour_error_m: float | None

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class LineReport:
    """The pieces between two corners (or a path end and a corner) of a planned run.

    Attributes
    ----------
    index : int
        0 for the line from the first waypoint, counting up.
    start, end : str
        ``"start"``, ``"corner-<k>"`` or ``"end"``.
    pieces : list of str
        The planner's labels, in order: the chapter's ``forward`` / ``middle`` /
        ``reverse``, or ``profile``.
    profile : bool
        True when the line runs on a time-optimal speed profile (its speed
        limited by the joints, not by v_r).
    peak_planned_speed_mps, peak_simulated_speed_mps : float
        Highest reference and simulated end-effector speed (m/s) over the
        samples whose reference lies on the line (the last line includes the
        settling samples after the plan ends).
    """

    index: int
    start: str
    end: str
    pieces: list[str]
    profile: bool
    peak_planned_speed_mps: float
    peak_simulated_speed_mps: float

    def to_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["pieces"] = list(self.pieces)
        return d


def segment_reports(
    trajectory: RealizableTrajectory,
    t: FloatArray,
    p: FloatArray,
    v: FloatArray,
    waypoints: FloatArray,
    corner_velocity: tuple[float, ...],
) -> tuple[tuple[CornerReport, ...], tuple[LineReport, ...]]:
    """Per corner and per line: requested and run speeds, deviation, contour error.

    Parameters
    ----------
    trajectory : RealizableTrajectory
        The plan of the run.
    t : ndarray, shape (N,)
        Sample times (s), sorted.
    p, v : ndarray, shape (N, 3)
        Simulated end-effector position (m) and velocity (m/s).
    waypoints : ndarray, shape (n, 3)
        The objective polyline (m).
    corner_velocity : tuple of float
        v_t requested per interior waypoint (m/s).
    """
    from .planner import CartesianPiece, ProfiledLinePiece  # here: the planner is not needed to score a run

    ref = trajectory.sample(t)
    piece = ref.piece  # samples after the plan's end belong to the last piece (the servo still settles there)
    sim_speed = np.sqrt(np.einsum("ni,ni->n", v, v))
    pieces = trajectory.pieces
    arcs = {
        pc.corner.index: (i, pc, pc.corner)
        for i, pc in enumerate(pieces) if isinstance(pc, CartesianPiece) and pc.corner is not None
    }  # fmt: skip
    corners = []
    for k, vt in enumerate(corner_velocity):
        idx = k + 1
        if idx not in arcs:
            corners.append(CornerReport(idx, float(vt), None, None, None))
            continue
        i, arc, g = arcs[idx]
        on = piece == i
        err = float(np.max(polyline_distance(np.ascontiguousarray(p[on]), waypoints))) if on.any() else None
        corners.append(CornerReport(idx, float(vt), float(arc.speed), float(g.deviation), err))
    lines: list[LineReport] = []
    run: list[int] = []
    start = "start"

    def close(end: str) -> None:
        on = np.isin(piece, run)
        labels = [pieces[i].label for i in run]
        planned = float(np.max(ref.speed[on])) if on.any() else 0.0
        for i in run:  # the profile's exact peak can fall between samples
            pc = pieces[i]
            if isinstance(pc, ProfiledLinePiece):
                planned = max(planned, pc.peak_speed)
        simulated = float(np.max(sim_speed[on])) if on.any() else 0.0
        lines.append(LineReport(len(lines), start, end, labels, "profile" in labels, planned, simulated))

    for i, pc in enumerate(pieces):
        if pc.label.startswith("corner-"):
            if run:
                close(pc.label)
            run, start = [], pc.label
        else:
            run.append(i)
    if run:
        close("end")
    return tuple(corners), tuple(lines)
