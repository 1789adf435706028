"""Planning headroom for a servo whose gains are known only to within +-f: robust margins.

The compensator ``C = G^-1 T`` is designed for the nominal gains Kp, Kv; the plant
has ``Kp' = Kp (1 + dp)``, ``Kv' = Kv (1 + dv)`` with ``|dp|, |dv| <= f``
(:mod:`mk3s_gym.mismatch`).  Per joint the executed joint is ``T R q_ref`` with

``R = G' / G``,  ``G = Kp Kv / (s^2 + Kv s + Kp Kv)``.

Two things follow (derivation: ``docs/robust.md``, section 3.1):

* **Saturation.**  The commanded acceleration is ``T R`` applied to the planned
  acceleration plus the held taught data's ripple ``Kp' Kv' |thd| ts / 2``.  So the
  plan keeps the real limit ``a_j`` on every plant of the box when
  ``max_box ||h_{T R}||_1 a_plan_j + (1 + f)^2 r_j <= a_j`` (``r_j`` the nominal ripple,
  :mod:`mk3s_gym.headroom`): :func:`robust_accel_limits`.
* **Contour error.**  ``R - 1 = -tau s + s^2 K(s)`` with the ramp-lag error
  ``tau = 1/Kp' - 1/Kp`` and a strictly proper K.  The joint error from the nominal
  joint trajectory ``q_n = T q_ref`` is ``e_j = -tau_j qd_n,j + k_j * qdd_n,j``.  At a
  path point with unit tangent t, speed v and ``w = J^-1 t``, the first term moves the
  end effector by ``-v J diag(tau) w``; its part along t only delays the run, the
  part across t is contour error.  It is linear in tau, so its norm is largest at a
  corner of the tau box (:func:`lag_sensitivity`, m per m/s).  The second term is at
  most ``||k_j||_1 max|qdd_n,j|`` per joint (:func:`transient_contour_bound`).  The plan
  speed ``v_plan`` then keeps ``v_plan S + E_k <= beta rho``
  (:func:`robust_margins`).

The transport delay shifts the whole response by ``d ts`` (a time-invariant servo
starting at rest): it changes neither bound.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numba
import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from . import kinematics
from .compensator import Poles, q_coefficient
from .config import Task
from .headroom import MIN_PLAN_FRACTION, joint_speed_bound
from .planner import path_points, polyline_corners

FloatArray = NDArray[np.float64]

#: Share of the tolerance rho the mismatch's contour error may use on the lines (the rest is
#: left to the nominal servo's own error and to what the bounds leave out).
CONTOUR_SHARE = 0.5
#: The gain factors (1 +- f) are checked on this many points per axis of each joint's box
#: (the ends included): the L1 norms below are not proven to peak at a corner.
BOX_GRID = 3
#: The plan speed never drops below this share of v_r (a task needing less has no usable headroom).
MIN_VELOCITY_FRACTION = 0.01
#: Impulse-response samples per fastest time constant, time constants (slowest) simulated, cap.
_SAMPLES_PER_FAST_TAU = 20
_SAMPLES_PER_SLOW_TAU = 400
_TAUS = 40.0
_MAX_SAMPLES = 400_000


@dataclass(frozen=True)
class RobustMargins:
    """The margins :func:`robust_margins` derives for one task and gain uncertainty.

    Attributes
    ----------
    fraction : float
        f (dimensionless).
    accel_margin : float
        Share of every joint limit left free (the largest of the joints').
    velocity_margin : float
        Share of v_r left free: ``1 - v_plan / v_r``.
    accel_limit : tuple of float
        Per-joint robust planning limits before the common share is taken (rad/s^2).
    transient_gain : tuple of float
        ``max_box ||h_{T R}||_1`` per joint (dimensionless, >= 1).
    lag_sensitivity : float
        S: the largest steady contour error per unit of path speed on the box (s, i.e. m per m/s).
    transient_error : float
        E_k: bound on the contour error of R's transient (m).
    overshoot_margin : float
        The share of v_r the worst plant's speed overshoot needs.
    nominal_velocity_margin : float
        The nominal task's own velocity margin (the robust one is never below it).
    feasible : bool
        False when ``beta rho`` leaves no positive speed or a joint keeps less than
        ``MIN_PLAN_FRACTION`` of its limit.
    """

    fraction: float
    accel_margin: float
    velocity_margin: float
    accel_limit: tuple[float, float, float]
    transient_gain: tuple[float, float, float]
    lag_sensitivity: float
    transient_error: float
    overshoot_margin: float
    nominal_velocity_margin: float
    feasible: bool

    def planning_rated_velocity(self, task: Task) -> float:
        """v_plan = v_r (1 - velocity_margin) of ``task`` (m/s)."""
        return task.rated_velocity * (1.0 - self.velocity_margin)

    def to_dict(self) -> dict[str, object]:
        return {
            "fraction": self.fraction,
            "accel_margin": self.accel_margin,
            "velocity_margin": self.velocity_margin,
            "planning_accel_limit_radps2": list(self.accel_limit),
            "transient_gain": list(self.transient_gain),
            "lag_sensitivity_s": self.lag_sensitivity,
            "transient_error_m": self.transient_error,
            "overshoot_margin": self.overshoot_margin,
            "nominal_velocity_margin": self.nominal_velocity_margin,
            "contour_share": CONTOUR_SHARE,
            "feasible": self.feasible,
        }


def compensated_servo_polys(kv: float, poles: Poles) -> tuple[FloatArray, FloatArray]:
    """T = num / den (descending powers of s) of the compensated nominal servo."""
    m1, m2, g = poles.as_tuple()
    return np.array([q_coefficient(kv, poles), -m1 * m2 * g]), np.poly([m1, m2, g])


def _r_polys(kp: float, kv: float, sp: float, sv: float) -> tuple[FloatArray, FloatArray]:
    """R = G' / G with ``Kp' = sp Kp``, ``Kv' = sv Kv``."""
    kp2, kv2 = kp * sp, kv * sv
    return kp2 * kv2 * np.array([1.0, kv, kp * kv]), kp * kv * np.array([1.0, kv2, kp2 * kv2])


def _k_polys(kp: float, kv: float, sp: float, sv: float) -> tuple[FloatArray, FloatArray]:
    """K = ((R - 1) / s + tau) / s: the kernel of R's error on the joint acceleration (module docstring)."""
    kp2, kv2 = kp * sp, kv * sv
    n = np.array([kp2 * kv2 - kp * kv, kv * kv2 * (kp2 - kp)])  # (R - 1) / s = n / d
    d = kp * kv * np.array([1.0, kv2, kp2 * kv2])
    d0, n0 = d[-1], n[-1]
    top = np.polysub(n * d0, n0 * d)  # vanishes at s = 0
    assert abs(top[-1]) <= 1e-9 * max(1.0, float(np.max(np.abs(top))))
    return top[:-1], d * d0


@numba.njit(cache=True)
def _response_stats(
    ad: FloatArray, bd: FloatArray, c: FloatArray, direct: float, n: int, h: float
) -> tuple[float, float, float]:
    """Of ``y_k = direct + c x_k``, ``x_{k+1} = ad x_k + bd``, x_0 = 0 (a held unit step), from y = 0
    before the step: total variation, overshoot area ``sum (y - 1)^+ h`` (s) and the last y."""
    m = ad.shape[0]
    x = np.zeros(m)
    xn = np.empty(m)
    y_prev = 0.0
    tv = 0.0
    area = 0.0
    for _ in range(n):
        for i in range(m):
            s = bd[i]
            for k in range(m):
                s += ad[i, k] * x[k]
            xn[i] = s
        x[:] = xn
        y = direct
        for i in range(m):
            y += c[i] * x[i]
        tv += abs(y - y_prev)
        area += max(y - 1.0, 0.0) * h
        y_prev = y
    return tv, area, y_prev


def step_stats(num: FloatArray, den: FloatArray) -> tuple[float, float, float]:
    """Step response of the stable, proper ``num / den`` (descending powers of s), simulated exactly
    (matrix exponential of the controllable canonical form over a held unit step).

    Returns ``(total variation, overshoot area (s), final value)``.  The total variation of the
    step response is the L1 norm of the impulse response (a direct term's jump included).  The
    step is ``min(tau_slow / 400, tau_fast / 20)`` over ``40 tau_slow``, at most 400 000 steps.
    """
    den = np.asarray(den, float)
    num = np.asarray(num, float)
    den, num = den / den[0], num / den[0]
    n = den.size - 1
    num = np.concatenate([np.zeros(n + 1 - num.size), num])
    direct = float(num[0])
    rest = num[1:] - direct * den[1:]  # the strictly proper part, s^{n-1} .. s^0
    a = np.zeros((n, n))
    a[:-1, 1:] = np.eye(n - 1)
    a[-1, :] = -den[1:][::-1]
    c = np.ascontiguousarray(rest[::-1])
    roots = np.abs(np.roots(den))
    slow, fast = 1.0 / float(np.min(roots)), 1.0 / float(np.max(roots))
    h = min(slow / _SAMPLES_PER_SLOW_TAU, fast / _SAMPLES_PER_FAST_TAU)
    steps = int(min(_TAUS * slow / h, _MAX_SAMPLES))
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = a
    aug[n - 1, n] = 1.0
    e = scipy.linalg.expm(aug * h)
    tv, area, last = _response_stats(
        np.ascontiguousarray(e[:n, :n]), np.ascontiguousarray(e[:n, n]), c, direct, steps, h
    )
    return float(tv), float(area), float(last)


def _box(fraction: float) -> FloatArray:
    return np.linspace(1.0 - fraction, 1.0 + fraction, BOX_GRID)


@functools.lru_cache(maxsize=4096)
def plant_transient(kp: float, kv: float, poles: Poles, fraction: float) -> tuple[float, float, float]:
    """Over one joint's gain box (``BOX_GRID``^2 points): ``max ||h_{T R}||_1`` (dimensionless),
    the largest overshoot area of T R's step response (s) and ``max ||k||_1`` (s^2).

    ``k`` is the impulse response of K (module docstring); its L1 norm is the total variation
    of K's step response.
    """
    tn, td = compensated_servo_polys(kv, poles)
    gain, area, kl1, kt1 = 1.0, 0.0, 0.0, 0.0
    for sp in _box(fraction):
        for sv in _box(fraction):
            rn, rd = _r_polys(kp, kv, float(sp), float(sv))
            g, a, _ = step_stats(np.polymul(tn, rn), np.polymul(td, rd))
            kn, kd = _k_polys(kp, kv, float(sp), float(sv))
            kl = kt = 0.0
            if np.any(kn):
                kl = step_stats(kn, kd)[0]
                kt = step_stats(np.polymul(kn, tn), np.polymul(kd, td))[0]
            gain, area, kl1, kt1 = max(gain, g), max(area, a), max(kl1, kl), max(kt1, kt)
    return gain, area, kl1, kt1


def lag_sensitivity(points: FloatArray, tangents: FloatArray, links: FloatArray, kp: tuple[float, ...],
                    fraction: float) -> tuple[float, float]:  # fmt: skip
    """S (s): the largest ``|P_perp J diag(tau) J^-1 t|`` over the path points and the 8 corners of
    the tau box, ``tau_j in {1/(Kp_j (1 + f)) - 1/Kp_j, 1/(Kp_j (1 - f)) - 1/Kp_j}``; and J's
    largest singular value over the points (m/rad).

    At path speed v the steady lag moves the end effector across the path by at most ``v S``.
    """
    _, jac, bad = kinematics.ik_jac_batch(np.ascontiguousarray(points, dtype=float), np.asarray(links, dtype=float))
    n = points.shape[0] if bad < 0 else bad
    if n == 0:
        return 0.0, 0.0
    jac = jac[:n]
    t = np.asarray(tangents, dtype=float)[:n]
    w = np.linalg.solve(jac, t[:, :, None])[..., 0]  # joint speed per unit path speed (rad/m)
    kp_a = np.asarray(kp, dtype=float)
    lo, hi = 1.0 / (kp_a * (1.0 + fraction)) - 1.0 / kp_a, 1.0 / (kp_a * (1.0 - fraction)) - 1.0 / kp_a
    worst = 0.0
    for mask in range(8):
        tau = np.where([(mask >> j) & 1 for j in range(3)], hi, lo)
        e = np.einsum("nij,nj->ni", jac, tau * w)
        e -= np.sum(e * t, axis=1, keepdims=True) * t
        worst = max(worst, float(np.max(np.linalg.norm(e, axis=1))))
    return worst, float(np.max(np.linalg.svd(jac, compute_uv=False)))


def transient_contour_bound(
    kt1: tuple[float, ...],
    kl1: tuple[float, ...],
    plan_accel: tuple[float, ...],
    ripple: tuple[float, ...],
    sigma_max: float,
) -> float:
    """``sigma_max sqrt(sum_j (||h_{K_j T}||_1 a_plan_j + ||k_j||_1 r_j)^2)`` (m): the end effector's error
    from R's transient.

    The nominal joint acceleration is T applied to the planned one (bounded by ``a_plan_j``, rad/s^2)
    plus the held taught data's ripple (bounded by ``r_j``, rad/s^2); K turns it into joint error.
    """
    return sigma_max * math.sqrt(sum((kt * a + kl * r) ** 2 for kt, kl, a, r in zip(kt1, kl1, plan_accel, ripple)))


def robust_margins(task: Task, fraction: float, share: float = CONTOUR_SHARE) -> RobustMargins:
    """The robust ``accel_margin`` and ``velocity_margin`` of ``task`` for gains within ``+-fraction``.

    Parameters
    ----------
    task : Task
        The nominal task (its servo's nominal gains, poles and path).
    fraction : float
        f, in [0, 1).
    share : float
        beta: the share of rho the mismatch's contour error may take.

    Returns
    -------
    RobustMargins
    """
    f = float(fraction)
    sv = task.servo
    pts, tan = path_points(task.waypoints, polyline_corners(task.waypoints, task.tolerance, task.tolerance_margin))
    w, _ = joint_speed_bound(pts, tan, task.arm, task.rated_velocity)
    plan, gains, areas, kls, kts = [], [], [], [], []
    feasible = True
    for j in range(3):
        g, area, kl, kt = plant_transient(float(sv.kp[j]), float(sv.kv[j]), task.poles, f)
        ripple = (1.0 + f) ** 2 * sv.kp[j] * sv.kv[j] * float(w[j]) * sv.ts / 2.0
        aj = (sv.accel_limit[j] - ripple) / g
        if aj < MIN_PLAN_FRACTION * sv.accel_limit[j]:
            feasible, aj = False, MIN_PLAN_FRACTION * sv.accel_limit[j]
        plan.append(aj)
        gains.append(g)
        areas.append(area)
        kls.append(kl)
        kts.append(kt)
    am = max(1.0 - a / lim for a, lim in zip(plan, sv.accel_limit))
    s_lag, sigma = lag_sensitivity(pts, tan, np.asarray(task.arm.links, float), sv.kp, f)
    # The nominal joint's acceleration is at most ||h_T||_1 a_plan + r (mk3s_gym.headroom); R's
    # transient turns it into contour error E_k, which the plan limits keep within half the share.
    half = 0.5 * share * task.tolerance
    speed = task.rated_velocity
    e_k, x = 0.0, 1.0 - am
    # The ripple of the nominal run grows with the joint speed, i.e. with the plan speed, which
    # itself follows from E_k: two rounds of the fixed point from v_r down (each only lowers v).
    for _ in range(2):
        ripple = [
            kp * kv * float(wj) * speed / task.rated_velocity * sv.ts / 2.0 for kp, kv, wj in zip(sv.kp, sv.kv, w)
        ]

        def e_k_at(x: float, ripple: list[float] = ripple) -> float:
            return transient_contour_bound(kts, kls, [lim * x for lim in sv.accel_limit], ripple, sigma)

        lo_x, x = MIN_PLAN_FRACTION, 1.0 - am
        if e_k_at(x) > half:
            if e_k_at(lo_x) > half:
                x = lo_x
            else:
                for _ in range(40):  # E_k grows with x: the largest x that keeps it within half the share
                    mid = 0.5 * (lo_x + x)
                    lo_x, x = (mid, x) if e_k_at(mid) <= half else (lo_x, mid)
                x = lo_x
        e_k = e_k_at(x)
        budget = share * task.tolerance - e_k
        v_lag = budget / s_lag if s_lag > 0.0 else math.inf
        speed = max(min(task.rated_velocity, v_lag), MIN_VELOCITY_FRACTION * task.rated_velocity)
    if budget <= 0.0 or x <= MIN_PLAN_FRACTION:
        feasible = False
    am = 1.0 - x
    common = [lim * x for lim in sv.accel_limit]
    # The worst plant's speed overshoot, as mk3s_gym.headroom's, with T R's overshoot area.
    over = sigma * math.sqrt(sum((a * p + lim * sv.ts / 2.0) ** 2 for a, p, lim in zip(common, areas, sv.accel_limit)))
    vm_over = over / task.rated_velocity
    nominal_vm = float(
        task.velocity_margin if task.velocity_margin is not None else task.headroom.velocity_margin or 0.0
    )
    vm = max(nominal_vm, vm_over, 1.0 - speed / task.rated_velocity)
    if vm > 1.0 - MIN_VELOCITY_FRACTION:
        feasible, vm = False, 1.0 - MIN_VELOCITY_FRACTION
    return RobustMargins(
        f, float(am), float(vm), (plan[0], plan[1], plan[2]), (gains[0], gains[1], gains[2]),
        s_lag, e_k, vm_over, nominal_vm, feasible,
    )  # fmt: skip


def plan_robust(task: Task, fraction: float, share: float = CONTOUR_SHARE) -> tuple[Task, RobustMargins | None]:
    """``task`` planned with :func:`robust_margins` (fixed ``accel_margin`` and ``velocity_margin``, corner
    velocities capped at v_plan), and the margins; ``(task, None)`` for ``fraction = 0`` (nothing to cover)."""
    if float(fraction) == 0.0:
        return task, None
    m = robust_margins(task, fraction, share)
    v_plan = m.planning_rated_velocity(task)
    # The task's own corner velocities (a placeholder when none were given) may not exceed v_plan.
    cv = tuple(min(float(v), v_plan) for v in task.corner_velocity)
    planned = dataclasses.replace(
        task, accel_margin=m.accel_margin, velocity_margin=m.velocity_margin, corner_velocity=cv
    )
    return planned, m


def robust_task(task: Task, fraction: float, share: float = CONTOUR_SHARE) -> Task:
    """The task of :func:`plan_robust`."""
    return plan_robust(task, fraction, share)[0]
