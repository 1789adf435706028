"""Planning headroom from the servo's physics: how much of each joint limit the plan may use.

The planner drives at least one joint at its planning limit ``a_plan_j``.  The
servo then sees two things on top of that plan (derivation: ``docs/analytic.md``,
"Planning headroom"):

* **The compensator's transient.**  In the linear region the commanded
  acceleration is ``T(s)`` applied to the planned acceleration (the compensated
  servo C G is T).  For any input bounded by ``a_plan`` the output is bounded by
  ``||h_T||_1 a_plan``, the L1 norm of T's impulse response, which equals the
  total variation of its step response: ``1 + 2 overshoot`` when the step
  response overshoots once.  The planner's acceleration jumps from +a to -a at
  some piece boundaries, so the whole factor, not ``1 + overshoot``, is needed.
* **The ripple of the held taught data.**  The taught data is held for one
  sample time ts while the joint moves at ``thd``, so the command
  ``Kv (Kp (u - th) - thd)`` drifts by ``Kp Kv |thd| ts`` over the period, i.e.
  ``Kp Kv |thd| ts / 2`` either side of the linear response.

So the plan keeps the real limit ``a_j`` when
``||h_T||_1 a_plan_j + Kp_j Kv_j max|thd_j| ts / 2 <= a_j``; :func:`physics_headroom`
solves this for ``a_plan_j``, with ``max|thd_j|`` bounded from the path and v_r.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from . import kinematics, libm
from .arm import ArmParams
from .compensator import Poles, q_coefficient

FloatArray = NDArray[np.float64]

#: Below this share of a joint limit left to the plan there is no usable headroom: the plan
#: still runs at this share (so results can be written and shown), and the task is reported
#: as one that no setting can run within its limits.
MIN_PLAN_FRACTION = 0.05
#: Above this share of v_r taken by the servo's speed overshoot the task has no usable headroom.
MAX_VELOCITY_MARGIN = 0.5
#: Step-response samples per slowest time constant, and the time constants simulated.
_STEP_SAMPLES_PER_TAU = 400
_STEP_TAUS = 40.0

HeadroomSource = Literal["physics", "fixed"]


@dataclass(frozen=True)
class Headroom:
    """The planning limits of one task and where they come from.

    Attributes
    ----------
    accel_limit : tuple of float
        Planning acceleration limit per joint (rad/s^2).
    margin : tuple of float
        Share of each joint limit left free, ``1 - accel_limit / limit``.
    source : {"physics", "fixed"}
        ``"physics"``: from :func:`physics_headroom`; ``"fixed"``: a fixed margin
        of the task file (``accel_margin``).
    velocity_margin : float or None
        Share of v_r left free for the servo's speed overshoot (physics only;
        None for a fixed margin, where the task's own ``velocity_margin`` applies).
    transient_gain : tuple of float
        ``||h_T||_1`` per joint (dimensionless, >= 1); 1 for a fixed margin.
    ripple : tuple of float
        Ripple bound ``Kp Kv max|thd| ts / 2`` per joint (rad/s^2); 0 for a fixed margin.
    joint_speed_bound : tuple of float
        Bound on ``|thd_j|`` (rad/s) used for the ripple; 0 for a fixed margin.
    feasible : bool
        False when the ripple leaves less than ``MIN_PLAN_FRACTION`` of a joint
        limit to the plan: no corner velocity or pole setting can then keep the
        servo out of saturation.
    reason : str or None
        One line saying why it is infeasible and what to change.
    """

    accel_limit: tuple[float, float, float]
    margin: tuple[float, float, float]
    source: HeadroomSource
    velocity_margin: float | None = None
    transient_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ripple: tuple[float, float, float] = (0.0, 0.0, 0.0)
    joint_speed_bound: tuple[float, float, float] = (0.0, 0.0, 0.0)
    feasible: bool = True
    reason: str | None = None

    def to_dict(self) -> dict[str, object]:
        return {
            "source": self.source,
            "planning_accel_limit_radps2": list(self.accel_limit),
            "margin": list(self.margin),
            "velocity_margin": self.velocity_margin,
            "transient_gain": list(self.transient_gain),
            "ripple_radps2": list(self.ripple),
            "joint_speed_bound_radps": list(self.joint_speed_bound),
            "feasible": self.feasible,
            "reason": self.reason,
        }

    @property
    def constraint(self) -> str | None:
        """The constraint an infeasible headroom cannot leave room for: ``"(6) speed"`` where the
        servo's speed overshoot is the reason, else ``"(5) joint acceleration"``; None if feasible."""
        if self.feasible:
            return None
        return "(6) speed" if (self.reason or "").startswith(SPEED_OVERSHOOT_REASON) else "(5) joint acceleration"


#: How the reason of a headroom that the speed overshoot makes infeasible begins.
SPEED_OVERSHOOT_REASON = "the servo's speed overshoot"


def transient_gain(kv: float, poles: Poles) -> float:
    """``||h_T||_1``: the L1 norm of the impulse response of the compensated servo T(s).

    The total variation of T's step response (:func:`step_characteristics`).
    Dimensionless, >= 1 (T(0) = 1).
    """
    return step_characteristics(kv, poles)[0]


@functools.lru_cache(maxsize=1024)
def step_characteristics(kv: float, poles: Poles) -> tuple[float, float]:
    """T's step response, simulated exactly (matrix exponential of the controllable canonical
    form) over ``_STEP_TAUS`` slowest time constants: ``(||h_T||_1, overshoot area)``.

    The overshoot area ``P = int (y - 1)^+ dt`` (s) is how far a joint's speed
    overshoots, per unit of the acceleration that brought it to a constant speed:
    ``T`` applied to a ramp of slope a that then holds exceeds the held value by at
    most ``a P``.
    """
    m1, m2, g = poles.as_tuple()
    q = q_coefficient(kv, poles)
    num0 = -m1 * m2 * g  # T = (q s + num0) / den
    c = np.array([num0, q, 0.0])
    tv, area = _output_stats(step_states(poles), c, step_discretization(poles)[3])
    return float(max(1.0, tv)), float(area)


@functools.lru_cache(maxsize=64)
def step_discretization(poles: Poles) -> tuple[FloatArray, FloatArray, int, float]:
    """The exact discretisation of T's denominator under a unit step held over each sample, for
    :func:`step_characteristics`: ``(Ad, Bd, n, h)`` with ``x_{k+1} = Ad x_k + Bd``, ``n`` samples
    of ``h`` (s) spanning ``_STEP_TAUS`` slowest time constants.

    It depends on the poles alone (the gain enters T's numerator only), so one matrix exponential
    serves every joint and task with these poles (a RandomPath-v1 draw has new gains but the
    chapter's poles).  ``Ad`` and ``Bd`` are shared by the cache's callers: read-only.
    """
    m1, m2, g = poles.as_tuple()
    den = np.poly([m1, m2, g])  # s^3 + d2 s^2 + d1 s + d0
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-den[3], -den[2], -den[1]]])
    tau = 1.0 / min(abs(m1), abs(m2), abs(g))
    h = tau / _STEP_SAMPLES_PER_TAU
    n = int(_STEP_TAUS * _STEP_SAMPLES_PER_TAU)
    # x_{k+1} = Ad x_k + Bd (unit step held), from the augmented exponential.
    aug = np.zeros((4, 4))
    aug[:3, :3] = a
    aug[2, 3] = 1.0
    e = scipy.linalg.expm(aug * h)
    ad, bd = np.ascontiguousarray(e[:3, :3]), np.ascontiguousarray(e[:3, 3])
    ad.flags.writeable = False
    bd.flags.writeable = False
    return ad, bd, n, h


@functools.lru_cache(maxsize=32)
def step_states(poles: Poles) -> FloatArray:
    """The states x_1 ... x_n (shape (n, 3)) of T's denominator under a unit step
    (:func:`step_discretization`), from x_0 = 0.  They depend on the poles alone, so each gain's
    output (:func:`step_characteristics`) reads them instead of running the recurrence again
    (a RandomPath-v1 task draws new gains, but its poles are the chapter's).  Read-only."""
    ad, bd, n, _ = step_discretization(poles)
    x = _step_states(ad, bd, n)
    x.flags.writeable = False
    return x


@numba.njit(cache=True)
def _step_states(ad: FloatArray, bd: FloatArray, n: int) -> FloatArray:
    """x_1 ... x_n of ``x_{k+1} = ad x_k + bd``, x_0 = 0."""
    out = np.empty((n, 3))
    x = np.zeros(3)
    xn = np.empty(3)
    for k in range(n):
        for i in range(3):
            xn[i] = ad[i, 0] * x[0] + ad[i, 1] * x[1] + ad[i, 2] * x[2] + bd[i]
        x[:] = xn
        out[k] = x
    return out


@numba.njit(cache=True)
def _output_stats(x: FloatArray, c: FloatArray, h: float) -> tuple[float, float]:
    """Total variation and overshoot area (s) of ``y_k = c x_k`` over the states ``x`` (n, 3), y_0 = 0."""
    y_prev = 0.0
    tv = 0.0
    area = 0.0
    for k in range(x.shape[0]):
        y = c[0] * x[k, 0] + c[1] * x[k, 1] + c[2] * x[k, 2]
        tv += abs(y - y_prev)
        area += max(y - 1.0, 0.0) * h
        y_prev = y
    return tv, area


def joint_speed_bound(
    points: FloatArray, tangents: FloatArray, arm: ArmParams, speed: float
) -> tuple[FloatArray, float]:
    """Bound (rad/s) on each joint's speed along a path run at up to ``speed`` (m/s).

    ``|thd_j| = |row_j(J^-1) t| s'`` with ``s' <= speed``, maximised over the
    given points of the path and their unit tangents (:func:`~mk3s_gym.planner.path_points`).

    Returns
    -------
    bound : ndarray, shape (3,)
    sigma_max : float
        The largest singular value of J over the points (m/rad): a joint-speed
        error of norm e moves the end-effector at most ``sigma_max e`` (m/s).
    """
    _, J, bad = kinematics.ik_jac_batch(np.ascontiguousarray(points, dtype=float), np.asarray(arm.links, dtype=float))
    n = points.shape[0] if bad < 0 else bad  # the planner names unreachable points; bound the rest
    if n == 0:
        return np.zeros(3), 0.0
    qd = np.linalg.solve(J[:n], np.asarray(tangents, dtype=float)[:n, :, None])[..., 0]
    # LAPACK's value, but only at the points where a closed-form estimate (1e-8 relative at worst) comes
    # within 1e-6 of the largest: the same maximum as over every point, at a fraction of the cost.
    est = kinematics.largest_singular_value_estimates(J[:n])
    near = est >= est.max() * (1.0 - 1e-6) if np.all(np.isfinite(est)) else np.ones(n, dtype=bool)
    return speed * np.max(np.abs(qd), axis=0), float(np.max(np.linalg.svd(J[:n][near], compute_uv=False)))


def physics_headroom(
    accel_limit: tuple[float, float, float],
    kp: tuple[float, float, float],
    kv: tuple[float, float, float],
    ts: float,
    poles: Poles,
    points: FloatArray,
    tangents: FloatArray,
    arm: ArmParams,
    rated_velocity: float,
    accel_margin: float | None = None,
    *,
    trade: bool = False,
    path_length: float | None = None,
    lines: int = 1,
) -> Headroom:
    """Planning limits ``a_plan_j = (a_j - ripple_j) / ||h_T,j||_1`` and the speed margin (module docstring).

    With ``trade``, acceleration is traded for speed where that pays: the servo's speed
    overshoot grows with the acceleration that brought it to speed, so a strong arm's full
    derived limits can leave the plan little of v_r.  The derived limits are then all scaled
    down by the one factor that minimises the time estimate of :func:`slower_acceleration`,
    where that estimate is more than ``TRADE_GAIN`` shorter than at the full limits, or where
    the full limits leave less than half of v_r.  Without it (the environments' rule) they
    are kept, and a speed margin above ``MAX_VELOCITY_MARGIN`` leaves the task infeasible.

    Parameters
    ----------
    accel_limit : tuple of float
        Joint acceleration limits a_j (rad/s^2).
    kp, kv : tuple of float
        Servo gains per joint (1/s).
    ts : float
        Sample time (s).
    poles : Poles
        The compensator poles the taught data is made with (1/s).
    points, tangents : ndarray, shape (N, 3)
        Points of the rounded path (m) and its unit tangents there.
    arm : ArmParams
    rated_velocity : float
        v_r (m/s), the top speed of the plan.
    accel_margin : float, optional
        A fixed share of each joint limit to leave free instead of the derived one
        (the speed margin is still derived, from these limits, and never traded for acceleration).
    trade : bool
        Trade acceleration for speed (above); only where the limits are derived (no ``accel_margin``).
    path_length : float, optional
        Length of the path (m), for the time estimate; default: the length through ``points``.
    lines : int
        Number of the path's lines (each starts and ends at a corner speed), for the time estimate.
    """
    w, sigma = joint_speed_bound(points, tangents, arm, rated_velocity)
    plan, margin, gain, ripple, areas = [], [], [], [], []
    speed_error2 = 0.0
    reason = None
    for j in range(3):
        gj, area = step_characteristics(kv[j], poles)
        rj = kp[j] * kv[j] * float(w[j]) * ts / 2.0
        aj = (accel_limit[j] - rj) / gj
        if aj < MIN_PLAN_FRACTION * accel_limit[j] and reason is None:
            reason = (
                f"joint {j + 1}: the held taught data's ripple Kp Kv |thd| ts / 2 = {rj:.4g} rad/s^2 "
                f"(|thd| up to {w[j]:.4g} rad/s at v_r) and the compensator's transient (x{gj:.3f}) leave "
                f"less than {MIN_PLAN_FRACTION:.0%} of its limit {accel_limit[j]:.4g} rad/s^2 to the plan; "
                "use a shorter sample time, lower gains or a lower rated velocity"
            )
        aj = max(aj, MIN_PLAN_FRACTION * accel_limit[j])
        if accel_margin is not None:
            aj, reason = accel_limit[j] * (1.0 - accel_margin), None
        # The joint's speed overshoots a held value by up to aj P (T's overshoot area), and the
        # held taught data adds a_j ts / 2 within each period.
        speed_error2 += (aj * area + accel_limit[j] * ts / 2.0) ** 2
        plan.append(aj)
        margin.append(1.0 - aj / accel_limit[j])
        gain.append(gj)
        ripple.append(rj)
        areas.append(area)
    vm = sigma * math.sqrt(speed_error2) / rated_velocity
    if trade and reason is None and accel_margin is None:
        if path_length is None:
            path_length = float(np.sum(np.linalg.norm(np.diff(np.asarray(points, dtype=float), axis=0), axis=1)))
        slower = slower_acceleration(
            tuple(plan), accel_limit, gain, ripple, areas, ts, sigma, w, rated_velocity, path_length, lines, vm,
        )  # fmt: skip
        if slower is not None:
            scale, vm = slower
            plan = [a * scale for a in plan]
            margin = [1.0 - a / lim for a, lim in zip(plan, accel_limit)]
    if vm > MAX_VELOCITY_MARGIN and reason is None:
        reason = (
            f"{SPEED_OVERSHOOT_REASON} ({vm * rated_velocity:.4g} m/s) leaves less than "
            f"{1 - MAX_VELOCITY_MARGIN:.0%} of the rated velocity {rated_velocity:.4g} m/s to the plan; "
            "use faster compensator poles, a shorter sample time or a higher rated velocity"
            + ("" if accel_margin is None else ", or plan with less acceleration (a larger accel_margin, or auto)")
        )
    return Headroom(
        accel_limit=(plan[0], plan[1], plan[2]),
        margin=(margin[0], margin[1], margin[2]),
        source="physics" if accel_margin is None else "fixed",
        velocity_margin=min(vm, MAX_VELOCITY_MARGIN),
        transient_gain=(gain[0], gain[1], gain[2]),
        ripple=(ripple[0], ripple[1], ripple[2]),
        joint_speed_bound=(float(w[0]), float(w[1]), float(w[2])),
        feasible=reason is None,
        reason=reason,
    )


#: Scales of the derived planning limits :func:`slower_acceleration` chooses from: this many,
#: log-spaced over four decades below the largest one that leaves half of v_r.
_SCALE_GRID = 400
#: The least share of the time estimate that trading acceleration for speed must save where the
#: full limits leave at least half of v_r: a path whose plan would change by less keeps its limits.
TRADE_GAIN = 0.003


def speed_margin(
    scale: float, plan: tuple[float, ...], accel_limit: tuple[float, ...], gain: list[float], ripple: list[float],
    area: list[float], ts: float, sigma: float, rated_velocity: float,
) -> float:  # fmt: skip
    """The speed margin (share of v_r) with the planning limits ``scale * plan`` (rad/s^2).

    As in :func:`physics_headroom`, but the speed change within a held period is bounded by the
    command's own bound ``||h_T||_1 a_plan + ripple`` where that is below the limit (a plan that
    uses less acceleration changes the speed less within a period)."""
    e2 = 0.0
    for j in range(3):
        a = scale * plan[j]
        held = min(accel_limit[j], gain[j] * a + ripple[j])
        e2 += (a * area[j] + held * ts / 2.0) ** 2
    return sigma * math.sqrt(e2) / rated_velocity


def slower_acceleration(
    plan: tuple[float, ...], accel_limit: tuple[float, ...], gain: list[float], ripple: list[float],
    area: list[float], ts: float, sigma: float, joint_speed: FloatArray, rated_velocity: float,
    path_length: float, lines: int, full_margin: float,
) -> tuple[float, float] | None:  # fmt: skip
    """The scale (0, 1) of the derived planning limits ``plan`` (rad/s^2) that a strong arm plans
    with, and its speed margin; None where the full limits (speed margin ``full_margin``) are
    kept, or no scale leaves half of v_r.

    Less acceleration lets the plan run faster: the servo's speed overshoot grows with the
    acceleration that brought it to speed.  Of the scales whose speed margin is at most
    ``MAX_VELOCITY_MARGIN``, the one minimising the time estimate

        T(k) = L / v(k) + n v(k) / A(k),   v(k) = v_r (1 - m(k)),   A(k) = k min_j plan_j v_r / w_j

    (L the path's length, n its lines, each speeding up and slowing down at A; w_j the bound on
    joint j's speed at v_r; m the speed margin, :func:`speed_margin`) is taken, where the full
    limits leave less than half of v_r or its estimate is more than ``TRADE_GAIN`` shorter than
    theirs.
    """

    def m(k: float) -> float:
        return speed_margin(k, plan, accel_limit, gain, ripple, area, ts, sigma, rated_velocity)

    if m(0.0) >= MAX_VELOCITY_MARGIN:
        return None
    lo, hi = 0.0, 1.0  # m(lo) <= MAX < m(hi): the largest scale that leaves half of v_r, by bisection
    for _ in range(60 if full_margin > MAX_VELOCITY_MARGIN else 0):
        mid = 0.5 * (lo + hi)
        if m(mid) <= MAX_VELOCITY_MARGIN:
            lo = mid
        else:
            hi = mid
    if full_margin <= MAX_VELOCITY_MARGIN:
        lo = 1.0
    if lo <= 0.0:
        return None
    moving = [plan[j] * rated_velocity / float(joint_speed[j]) for j in range(3) if joint_speed[j] > 0.0]
    if not moving:
        return None
    accel = min(moving)  # m/s^2 of the path at scale 1 (centripetal terms aside)

    def estimate(k: float, mk: float) -> float:
        v = rated_velocity * (1.0 - mk)
        return path_length / v + lines * v / (k * accel)

    best_k, best_t = lo, math.inf
    for k in lo * libm.geomspace(1.0e-4, 1.0, _SCALE_GRID):
        t = estimate(float(k), m(float(k)))
        if t < best_t:
            best_k, best_t = float(k), t
    # Where the full limits leave half of v_r, they are kept unless trading saves TRADE_GAIN of the
    # estimate: ordinary tasks plan exactly as they did before the trade existed.
    if full_margin <= MAX_VELOCITY_MARGIN and (
        best_k >= 1.0 or best_t >= (1.0 - TRADE_GAIN) * estimate(1.0, full_margin)
    ):
        return None
    return best_k, m(best_k)


def fixed_headroom(accel_limit: tuple[float, float, float], accel_margin: float) -> Headroom:
    """Planning limits ``a_j (1 - accel_margin)`` (a fixed margin from the task file)."""
    f = 1.0 - accel_margin
    return Headroom(
        accel_limit=(accel_limit[0] * f, accel_limit[1] * f, accel_limit[2] * f),
        margin=(accel_margin,) * 3,  # type: ignore[arg-type]
        source="fixed",
    )
