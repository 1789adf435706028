"""Analytical settings: corner velocities from the kinematics, poles from T(s).

The derivation is in ``docs/analytic.md``; in short:

Corner velocity (deviations §5)
    On an arc of radius r at constant speed v the joints need
    ``qdd = J^-1 (v^2 kappa n - Jdot qd) = v^2 c(phi)``, so the largest v_t
    keeping every joint within its (planning) limit is
    ``min over phi and j of sqrt(a_j / |c_j(phi)|)``.  The minimum is taken
    over a grid that includes both ends of the arc: there the curvature jumps
    from 0 to 1/r, and the arc's one-sided demand at phi = 0 and phi = end is
    what the joints meet on entry and exit.  It is capped at the planned v_r.
Poles
    In the linear region the compensated servo is T(s) (deviations §2), so the
    command is T applied to the planned acceleration, plus the ripple of the
    held taught data within each period.  In the family
    ``(mu1, mu2, gamma) = (-lam, -lam, -POLE_RATIO lam)`` (the chapter's
    shape) we take the largest lam for which that linear response keeps
    every command within the joint limit at both ends of every period, the
    simulated speed within v_r and the path within rho (each less 1e-4 of its
    limit, MARGIN).  While the command
    stays within the limit the saturating servo *is* this linear system, so
    the selection holds in simulation without tuning on it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import kinematics, libm
from .compensator import Poles, design
from .config import Task
from .core.settings import Settings
from .metrics import polyline_distance
from .pipeline import SETTLE_TIME_S, kinematic_corner_limits, sample_grid
from .planner import TrajectorySample, line_reach_speed, plan, polyline_corners
from .servo import ServoParams, linear_response

FloatArray = NDArray[np.float64]

#: gamma / mu of the pole family: the chapter's -200 / -60.
POLE_RATIO = 200.0 / 60.0
#: Range of lam (1/s) searched, and the log grid scanned from the fast end.  The top keeps
#: gamma = POLE_RATIO lam = 667 1/s inside the envs' action range (poles down to -1000 1/s).
LAMBDA_RANGE = (1.0, 200.0)
LAMBDA_GRID = 47
#: Pole shapes ``(r2, r3)`` of ``(-lam, -r2 lam, -r3 lam)`` tried in order when no lam of the
#: chapter's shape keeps the constraints: a faster observer pole, then a slower second
#: regulator pole (found on the wide-distribution servos of ``bench_tuners.py``).
FALLBACK_SHAPES: tuple[tuple[float, float], ...] = (
    (1.0, 6.0), (1.0, 10.0), (0.3, 3.33), (0.3, 2.0), (0.3, 6.0), (0.1, 3.33), (0.3, 1.0),
)  # fmt: skip
#: The fastest pole magnitude (1/s) the fallback shapes use: the envs' action range.
POLE_LIMIT = 1000.0
#: Bisection steps between the fastest feasible grid point and the next one.
BISECTION_STEPS = 24
#: The selection keeps the linear command, speed and contour error within ``(1 - MARGIN)``
#: of their limits, so that the settings survive a float32 action (relative rounding ~6e-8)
#: and the rounding differences between this response and the saturating servo; without it
#: the bisection lands exactly on a constraint's boundary.
MARGIN = 1.0e-4


@dataclass(frozen=True)
class LinearCheck:
    """Constraints (5)-(7) on the linear response for one set of poles.

    Attributes
    ----------
    command_ratio : float
        max over joints and periods of ``|z| / a_j`` (1 = at the limit).
    max_speed_mps : float
    max_contour_error_m : float
    ok : bool
        All three constraints hold.
    """

    command_ratio: float
    max_speed_mps: float
    max_contour_error_m: float
    ok: bool

    def excess(self, task: Task) -> float:
        """Sum of the relative excesses over the three limits (0 when all hold)."""
        return (
            max(self.command_ratio - 1.0, 0.0)
            + max(self.max_speed_mps / task.rated_velocity - 1.0, 0.0)
            + max(self.max_contour_error_m / task.tolerance - 1.0, 0.0)
        )


@dataclass(frozen=True)
class PoleSelection:
    """Result of :func:`select_poles`.

    Attributes
    ----------
    poles : Poles
    lam : float
        The family parameter (1/s).
    feasible : bool
        False when no lam of the grid keeps the constraints; ``poles`` is then
        the grid lam with the smallest :meth:`LinearCheck.excess`.
    check : LinearCheck
        The linear response at ``lam``.
    shape : tuple of float
        ``(r2, r3)``: the poles are ``(-lam, -r2 lam, -r3 lam)``; the chapter's
        ``(1, POLE_RATIO)`` unless a fallback shape was needed.
    """

    poles: Poles
    lam: float
    feasible: bool
    check: LinearCheck
    shape: tuple[float, float] = (1.0, POLE_RATIO)


def pole_family(lam: float) -> Poles:
    """``(-lam, -lam, -POLE_RATIO lam)`` (1/s)."""
    return Poles(-lam, -lam, -POLE_RATIO * lam)


def _whole_samples(length: float, v: float, ts: float) -> float:
    """The arc speed the planner runs for a requested v (eq. 9: whole samples; never above v)."""
    return length / (max(1, math.ceil(length / (v * ts) - 1e-9)) * ts)


def kinematic_corner_velocity(task: Task) -> tuple[float, ...]:
    """Per corner, the largest arc speed (m/s) keeping every joint within its planning limit.

    ``min(v_r plan, min over the arc (ends included) and joints of sqrt(a_j / |c_j|))``
    (:func:`~mk3s_gym.pipeline.kinematic_corner_limits`); a collinear waypoint (no arc)
    gets the planned v_r.
    """
    return tuple(min(task.planning_rated_velocity, v) for v in kinematic_corner_limits(task))


def reachable_corner_velocity(task: Task, corner_velocity: tuple[float, ...]) -> tuple[float, ...]:
    """``corner_velocity`` (m/s) lowered where a line cannot connect its two corner speeds.

    A forward pass caps each corner at what the line before it can reach from
    the previous corner at full joint acceleration, a backward pass at what
    the line after it can still slow down from
    (:func:`~mk3s_gym.planner.line_reach_speed`); each speed is then rounded
    down to a whole number of samples on its arc, as the planner does (eq. 9).
    Speeds the planner accepts come back unchanged but for that rounding.
    """
    from .core.functional import corner_speeds_plan  # lazy: the compiled core loads the planner's kernels

    inp = task.planner_input()
    ts = task.servo.ts
    corners = polyline_corners(task.waypoints, task.tolerance, task.tolerance_margin)
    v = list(corner_velocity)
    real = [i for i, g in enumerate(corners) if g is not None]
    for i in real:
        g = corners[i]
        assert g is not None
        v[i] = _whole_samples(g.length, v[i], ts)
    wp = task.waypoints
    # Lines between real corners: (start point, end point, corner before or None, corner after or None).
    lines: list[tuple[FloatArray, FloatArray, int | None, int | None]] = []
    prev_p, prev_i = wp[0], None
    for i in real:
        g = corners[i]
        assert g is not None
        lines.append((prev_p, g.start, prev_i, i))
        prev_p, prev_i = g.end, i
    lines.append((prev_p, wp[-1], prev_i, None))
    slack = 1.0 - 1e-6  # the planner compares on its own via grid; stay clear of the edge
    for _ in range(3):
        for a, b, i0, i1 in lines:  # forward: can the line reach its end corner's speed?
            if i1 is not None:
                reach = line_reach_speed(a, b, 0.0 if i0 is None else v[i0], inp) * slack
                if v[i1] > reach:
                    g = corners[i1]
                    assert g is not None
                    v[i1] = _whole_samples(g.length, reach, ts)
        for a, b, i0, i1 in reversed(lines):  # backward: can it slow to the next corner's speed?
            if i0 is not None:
                reach = line_reach_speed(b, a, 0.0 if i1 is None else v[i1], inp) * slack
                if v[i0] > reach:
                    g = corners[i0]
                    assert g is not None
                    v[i0] = _whole_samples(g.length, reach, ts)
        if corner_speeds_plan(task, v):  # the compiled planner: plan()'s answer, faster
            break
        # else a lowered start speed can make the next line short again: one more pass
    return tuple(v)


#: :func:`plannable_corner_velocity`'s rule where the reach passes are not enough: the corner at the
#: end of a line too short to speed up (at the start of one too short to slow down) is lowered by
#: this factor, rounded down to whole samples, at most :data:`LOWER_STEPS` times.
LOWER_FACTOR = 0.99
LOWER_STEPS = 500


def plannable_corner_velocity(task: Task, corner_velocity: tuple[float, ...]) -> tuple[float, ...]:
    """Corner speeds (m/s) the planner runs as requested, at or below ``corner_velocity``.

    ``corner_velocity`` itself when it plans, else :func:`reachable_corner_velocity` of it.
    The reach passes run a fixed number of times against each line's continuous reach,
    and a lowered corner can leave the line before it short again; where the planner
    still rejects a line, the corner it names is lowered by :data:`LOWER_FACTOR` until
    every line plans.  Should that not end within :data:`LOWER_STEPS` steps, every speed
    is halved until the path plans.  A path that plans at no speed (a point out of reach)
    gets the reach passes' speeds, which the planner rejects with its reason.
    """
    from .core.functional import corner_speeds_plan

    if corner_speeds_plan(task, corner_velocity):
        return tuple(corner_velocity)
    return _lower_until_planned(task, reachable_corner_velocity(task, corner_velocity))


def _lower_until_planned(task: Task, corner_velocity: tuple[float, ...]) -> tuple[float, ...]:
    """:func:`plannable_corner_velocity`'s lowering rule, from speeds (m/s) the reach passes left."""
    from .core.functional import LOWER_HALVINGS, pack, plan_status
    from .planner.kernels import PLAN_OK, PLAN_TOO_SHORT_TO_SLOW, PLAN_TOO_SHORT_TO_SPEED_UP

    v = list(corner_velocity)
    try:
        packed = pack(task, task.geometry)
    except ValueError:  # the path itself does not plan: the planner gives the reason downstream
        return tuple(corner_velocity)
    corners = task.geometry.corners  # the real corners, in order: line k ends at corners[k]
    ts = task.servo.ts
    for _ in range(LOWER_STEPS):
        status, line, _ = plan_status(packed, v)
        if status == PLAN_OK:
            return tuple(v)
        if status == PLAN_TOO_SHORT_TO_SPEED_UP and line < len(corners):
            g = corners[line]
        elif status == PLAN_TOO_SHORT_TO_SLOW and line > 0:
            g = corners[line - 1]
        else:
            break
        v[g.index - 1] = _whole_samples(g.length, v[g.index - 1] * LOWER_FACTOR, ts)
    for _ in range(LOWER_HALVINGS + 1):  # the transition's own last resort, as many times
        if plan_status(packed, v)[0] == PLAN_OK:
            return tuple(v)
        v = [0.5 * x for x in v]
    return tuple(corner_velocity)


def analytic_corner_velocity(task: Task) -> tuple[float, ...]:
    """The analytical v_t (m/s) per corner.

    1. :func:`kinematic_corner_velocity`, the arc's own limit;
    2. :func:`reachable_corner_velocity`: lowered where a line is too short to
       connect its two corner speeds at full joint acceleration, and rounded
       down to a whole number of samples on the arc, as the planner does
       (eq. 9), so the value is the arc speed actually run;
    3. where the planner still rejects a line, :func:`plannable_corner_velocity`'s rule.
    """
    return _lower_until_planned(task, reachable_corner_velocity(task, kinematic_corner_velocity(task)))


def reference_sample(task: Task, corner_velocity: tuple[float, ...]) -> TrajectorySample:
    """The planned trajectory on the pipeline's time grid (duration plus settling)."""
    traj = plan(task.planner_input(corner_velocity))
    return traj.sample(sample_grid(traj.duration, task.servo.ts, SETTLE_TIME_S))


def linear_check(task: Task, ref: TrajectorySample, poles: Poles, plant: ServoParams | None = None) -> LinearCheck:
    """Constraints (5)-(7) on the linear response of the compensated servo to ``ref``.

    The compensator is designed for the task's servo; ``plant`` (default: that servo) is the
    servo whose linear response to the taught data is checked (:mod:`mk3s_gym.mismatch`).
    """
    comp = design(task.servo.kp, task.servo.kv, poles, task.servo.ts)
    lin = linear_response(comp.apply(ref.q), task.servo if plant is None else plant, th0=ref.q[0])
    amax = np.asarray(task.servo.accel_limit)
    ratio = float(max(np.max(np.abs(lin.z) / amax), np.max(np.abs(lin.z_end) / amax)))
    p, v = kinematics.fk_velocity(lin.th, lin.thd, np.asarray(task.arm.links, dtype=float))
    speed = float(np.sqrt(np.max(np.einsum("ni,ni->n", v, v))))
    contour = float(np.max(polyline_distance(p, np.ascontiguousarray(task.waypoints))))
    keep = 1.0 - MARGIN
    ok = ratio <= keep and speed <= task.rated_velocity * keep and contour <= task.tolerance * keep
    return LinearCheck(ratio, speed, contour, ok)


def shaped_poles(lam: float, shape: tuple[float, float]) -> Poles:
    """``(-lam, -r2 lam, -r3 lam)`` (1/s) for ``shape = (r2, r3)``."""
    return Poles(-lam, -shape[0] * lam, -shape[1] * lam)


#: A constraint check of one set of poles: (5)-(7) on some linear response (:func:`linear_check`).
PoleCheck = Callable[[Poles], LinearCheck]


def _select_in_shape(
    task: Task,
    check: PoleCheck,
    shape: tuple[float, float],
    lam_range: tuple[float, float],
    bisection_steps: int = BISECTION_STEPS,
) -> tuple[PoleSelection, list[LinearCheck]]:
    """The fastest lam of one pole shape whose linear response keeps (5)-(7): a log grid of
    ``LAMBDA_GRID`` points from the fast end, then bisection towards the failing neighbour."""
    grid = libm.geomspace(lam_range[1], lam_range[0], LAMBDA_GRID)
    checks: list[LinearCheck] = []
    first: int | None = None
    for k, lam in enumerate(grid):
        checks.append(check(shaped_poles(float(lam), shape)))
        if checks[-1].ok:
            first = k
            break
    if first is None:
        best = int(np.argmin([c.excess(task) for c in checks]))
        lam = float(grid[best])
        return PoleSelection(shaped_poles(lam, shape), lam, False, checks[best], shape), checks
    lo, best_check = float(grid[first]), checks[first]
    if first > 0:  # refine between the fastest feasible grid point and its faster neighbour
        hi = float(grid[first - 1])
        for _ in range(bisection_steps):
            mid = math.sqrt(lo * hi)
            cm = check(shaped_poles(mid, shape))
            if cm.ok:
                lo, best_check = mid, cm
            else:
                hi = mid
    return PoleSelection(shaped_poles(lo, shape), lo, True, best_check, shape), checks


def select_poles(task: Task, corner_velocity: tuple[float, ...]) -> PoleSelection:
    """The fastest poles of the family whose linear response keeps (5)-(7).

    Scans ``LAMBDA_GRID`` log-spaced lam from the fast end of ``LAMBDA_RANGE``
    and takes the first that passes :func:`linear_check`, then bisects
    between it and the faster grid neighbour that failed.  When no lam of the
    chapter's shape passes (a servo whose T overshoots too much for the
    tolerance's lag budget), the shapes of ``FALLBACK_SHAPES`` are tried in
    order, each with lam up to where its fastest pole reaches ``POLE_LIMIT``;
    the first that passes is taken.  If none does, the result is infeasible
    with the chapter shape's closest lam.
    """
    ref = reference_sample(task, corner_velocity)
    return select_poles_by(task, lambda poles: linear_check(task, ref, poles))


def select_poles_by(
    task: Task,
    check: PoleCheck,
    bisection_steps: int = BISECTION_STEPS,
    shapes: tuple[tuple[float, float], ...] = FALLBACK_SHAPES,
) -> PoleSelection:
    """:func:`select_poles`'s search (the chapter's shape, then ``shapes``) with another constraint
    check, e.g. one over several servos (:mod:`mk3s_gym.robust`)."""
    primary, _ = _select_in_shape(task, check, (1.0, POLE_RATIO), LAMBDA_RANGE, bisection_steps)
    if primary.feasible:
        return primary
    for shape in shapes:
        top = POLE_LIMIT / max(1.0, *shape)
        sel, _ = _select_in_shape(task, check, shape, (LAMBDA_RANGE[0], top), bisection_steps)
        if sel.feasible:
            return sel
    return primary


def analytic_settings(task: Task) -> tuple[Settings, PoleSelection]:
    """Corner velocities, then the poles for them."""
    vt = analytic_corner_velocity(task)
    sel = select_poles(task, vt)
    return Settings(vt, sel.poles), sel
