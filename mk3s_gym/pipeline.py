"""End-to-end runs: plan, compensate, simulate the saturating servo, score.

Methods of the chapter's experiment (§4.1):

``conventional``
    Uniform speed (0.05 m/s) along the sharp polyline, through IK, with no
    compensator.
``proposed``
    Planner plus compensator at the chapter's settings (v_t = 0.02 m/s).
``proposed_uncompensated``
    The same realizable trajectory sent to the servo as taught data directly.
``proposed_safe``
    ``proposed`` with each corner's v_t lowered to its kinematic limit where
    the requested value exceeds it (deviations §5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import kinematics
from .compensator import DiscreteCompensator, DiscretisationMethod, Poles, design
from .config import Task
from .metrics import Metrics, compute_metrics
from .planner import (
    PathGeometry,
    RealizableTrajectory,
    check_polyline,
    corner_speed_limit,
    joint_motion,
    plan,
    polyline_corners,
)
from .servo import ServoResponse, simulate

FloatArray = NDArray[np.float64]

#: Simulated time (s) after the taught data ends, so the servo can settle.
SETTLE_TIME_S = 0.3
#: The conventional baseline lags by 1/Kp and saturates; it needs longer to settle.
CONVENTIONAL_SETTLE_TIME_S = 1.5

METHODS = ("conventional", "proposed", "proposed_uncompensated", "proposed_safe")


@dataclass(frozen=True)
class RunResult:
    """One executed trajectory.  Arrays have N rows, sampled every ``ts``.

    Attributes
    ----------
    name : str
    t : ndarray, shape (N,)
        Time (s).
    q_ref : ndarray, shape (N, 3)
        Reference joint trajectory (rad): realizable, or the conventional one.
    u : ndarray, shape (N, 3)
        Taught data sent to the servo (rad).
    p_ref : ndarray, shape (N, 3)
        Reference end-effector position (m).
    response : ServoResponse
        Simulated joints.
    p, v : ndarray, shape (N, 3)
        Simulated end-effector position (m) and velocity (m/s).
    metrics : Metrics
    corner_velocity : tuple of float
        v_t (m/s) requested per interior waypoint (empty for conventional).
    trajectory : RealizableTrajectory or None
    """

    name: str
    t: FloatArray
    q_ref: FloatArray
    u: FloatArray
    p_ref: FloatArray
    response: ServoResponse
    p: FloatArray
    v: FloatArray
    metrics: Metrics
    corner_velocity: tuple[float, ...]
    trajectory: RealizableTrajectory | None


def _execute(
    name: str,
    task: Task,
    t: FloatArray,
    q_ref: FloatArray,
    p_ref: FloatArray,
    u: FloatArray,
    duration: float,
    corner_velocity: tuple[float, ...],
    trajectory: RealizableTrajectory | None,
) -> RunResult:
    resp = simulate(u, task.servo, th0=q_ref[0])
    p, v = kinematics.fk_velocity(resp.th, resp.thd, np.asarray(task.arm.links, dtype=float))
    m = compute_metrics(
        t, p, v, p_ref, resp.thdd, resp.z, resp.saturated, task.waypoints, duration,
        task.rated_velocity, task.tolerance, z_end=resp.z_end,
    )  # fmt: skip
    return RunResult(name, t, q_ref, u, p_ref, resp, p, v, m, corner_velocity, trajectory)


#: The most samples a run whose arrays are kept may have (the reference pipeline, the outputs of
#: ``mk3s simulate`` and ``mk3s tune``): about 1.5 GB of arrays, 50 min at a 1 ms sample time.
#: Runs that only score (the envs, the search) keep no arrays and have no such limit.
MAX_KEPT_SAMPLES = 3_000_000


def grid_samples(duration: float, ts: float, settle: float = SETTLE_TIME_S) -> int:
    """The number of samples of :func:`sample_grid` (no array made)."""
    return int(math.ceil((duration + settle) / ts)) + 1


def check_kept_samples(n: int, ts: float) -> None:
    """Raise ValueError (one line: how long, and what to change) when a kept run of ``n`` samples
    at sample time ``ts`` (s) exceeds :data:`MAX_KEPT_SAMPLES`."""
    if n > MAX_KEPT_SAMPLES:
        raise ValueError(
            f"the run lasts {(n - 1) * ts:.6g} s, {n} samples at sample_time = {ts!r} s: more than the "
            f"{MAX_KEPT_SAMPLES} samples a kept run may hold; raise sample_time, rated_velocity or "
            "max_joint_acceleration, or split the path"
        )


def sample_grid(duration: float, ts: float, settle: float = SETTLE_TIME_S) -> FloatArray:
    """Sample times (s) ``k ts`` from 0 through ``duration + settle`` (s), shape (N,).

    Raises ValueError for more than :data:`MAX_KEPT_SAMPLES` samples (:func:`check_kept_samples`).
    """
    n = grid_samples(duration, ts, settle)
    check_kept_samples(n, ts)
    return np.arange(n, dtype=np.float64) * ts


def run_proposed(
    task: Task,
    corner_velocity: tuple[float, ...] | None = None,
    compensate: bool = True,
    compensator: DiscreteCompensator | None = None,
    poles: Poles | None = None,
    name: str = "proposed",
    method: DiscretisationMethod = "tustin",
    geometry: PathGeometry | None = None,
) -> RunResult:
    """Plan the realizable trajectory, compensate it and simulate the servo.

    Parameters
    ----------
    task : Task
    corner_velocity : tuple of float, optional
        v_t per interior waypoint (m/s); default ``task.corner_velocity``.
    compensate : bool
        False sends the realizable trajectory itself as taught data.
    compensator : DiscreteCompensator, optional
        A pre-designed filter, used as given (``poles`` and ``method`` are then ignored).
        Default: :func:`~mk3s_gym.compensator.design` for ``task.servo`` at ``method``; a
        closed form for "tustin" (a few microseconds), python-control's ``sample_system``
        for "zoh" and "foh" (a few ms), which is what a pre-designed filter saves.
    poles : Poles, optional
        Default ``task.poles``.
    geometry : PathGeometry, optional
        ``path_geometry(task.planner_input())``, to plan many settings on one task.
    """
    vt = task.corner_velocity if corner_velocity is None else tuple(corner_velocity)
    traj = plan(task.planner_input(vt), geometry)
    t = sample_grid(traj.duration, task.servo.ts)
    q, p = traj.positions(t)
    if compensate:
        comp = compensator or design(task.servo.kp, task.servo.kv, poles or task.poles, task.servo.ts, method)
        u = comp.apply(q)
    else:
        u = q
    return _execute(name, task, t, q, p, u, traj.duration, vt, traj)


def conventional_reference(task: Task, speed: float | None = None) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """Uniform-speed motion along the sharp polyline (chapter §4.1).

    Returns
    -------
    t : ndarray, shape (N,)
        Time (s), including the settling tail.
    q : ndarray, shape (N, 3)
        Joint angles (rad) by IK.
    p : ndarray, shape (N, 3)
        Positions (m).
    duration : float
        Path length / speed (s).
    """
    v = task.conventional_velocity if speed is None else speed
    wp = task.waypoints
    seg, _ = check_polyline(wp, task.arm)
    cum = np.concatenate(([0.0], np.cumsum(seg)))
    duration = float(cum[-1] / v)
    t = sample_grid(duration, task.servo.ts, CONVENTIONAL_SETTLE_TIME_S)
    s = np.minimum(v * t, cum[-1])
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    frac = ((s - cum[i]) / seg[i])[:, None]
    p = wp[i] + frac * (wp[i + 1] - wp[i])
    q, _, _ = joint_motion(p, np.zeros_like(p), np.zeros_like(p), task.arm)
    return t, q, p, duration


def run_conventional(task: Task, speed: float | None = None) -> RunResult:
    """The conventional baseline: no rounding, no compensator, taught data = IK of the path."""
    t, q, p, duration = conventional_reference(task, speed)
    return _execute("conventional", task, t, q, p, q, duration, (), None)


def kinematic_corner_limits(task: Task) -> list[float]:
    """Kinematic corner limit v_max (m/s) for each interior waypoint (inf where collinear).

    The largest constant arc speed that keeps every joint within its planning
    acceleration limit (``task.planning_accel_limit``) on the arc the planner
    builds (deviations §5).
    """
    corners = polyline_corners(task.waypoints, task.tolerance, task.tolerance_margin)
    return [
        math.inf if g is None else corner_speed_limit(g, task.planning_accel_limit, task.arm).v_max
        for g in corners
    ]


def safe_corner_velocity(task: Task) -> tuple[float, ...]:
    """Each corner's v_t, lowered to its kinematic limit where it exceeds it (m/s)."""
    return tuple(min(v, lim) for v, lim in zip(task.corner_velocity, kinematic_corner_limits(task)))


def reproduce(task: Task) -> dict[str, RunResult]:
    """The chapter's experiment: all four methods on ``task``."""
    comp = design(task.servo.kp, task.servo.kv, task.poles, task.servo.ts)
    return {
        "conventional": run_conventional(task),
        "proposed": run_proposed(task, compensator=comp),
        "proposed_uncompensated": run_proposed(task, compensate=False, name="proposed_uncompensated"),
        "proposed_safe": run_proposed(task, safe_corner_velocity(task), compensator=comp, name="proposed_safe"),
    }
