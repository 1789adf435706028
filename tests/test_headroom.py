"""Planning headroom from the servo's physics, cross-checked with python-control."""

from __future__ import annotations

import dataclasses

import control
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mk3s_gym.analytic import POLE_RATIO, analytic_settings, linear_check, pole_family, reference_sample
from mk3s_gym.compensator import Poles, closed_loop_tf
from mk3s_gym.config import experiment_task
from mk3s_gym.headroom import MIN_PLAN_FRACTION, step_characteristics, transient_gain
from mk3s_gym.pipeline import run_proposed
from mk3s_gym.servo import ServoParams
from mk3s_gym.tasks import WIDE_TASK_PARAMS, random_task

SETTINGS = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
POLE = st.floats(5.0, 600.0)


def _step(kv: float, poles: Poles) -> tuple[np.ndarray, np.ndarray]:
    tau = 1.0 / min(abs(p) for p in poles.as_tuple())
    t = np.linspace(0.0, 40.0 * tau, 40_001)
    return t, np.squeeze(control.step_response(closed_loop_tf(kv, poles), t).outputs)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kv=st.floats(5.0, 40.0), m1=POLE, m2=POLE, g=POLE)
def test_transient_gain_and_overshoot_area_match_python_controls_step_response(kv, m1, m2, g) -> None:
    poles = Poles(-m1, -m2, -g)
    t, y = _step(kv, poles)
    gain, area = step_characteristics(kv, poles)
    assert gain == pytest.approx(max(1.0, np.sum(np.abs(np.diff(y)))), rel=2e-3)
    assert area == pytest.approx(np.trapezoid(np.maximum(y - 1.0, 0.0), t), rel=2e-2, abs=1e-6)


@SETTINGS
@given(kv=st.floats(5.0, 40.0), lam=st.floats(10.0, 200.0), seed=st.integers(0, 2**16))
def test_transient_gain_bounds_the_response_to_any_bounded_acceleration(kv, lam, seed) -> None:
    """|T * a| <= ||h_T||_1 max|a| for piecewise-constant a with steps between +-1 (the plan's kind)."""
    poles = pole_family(lam)
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 2.0, 40_001)
    a = np.repeat(rng.choice([-1.0, 0.0, 1.0], size=40), 1000)
    a = np.concatenate((a, [a[-1]]))
    y = control.forced_response(closed_loop_tf(kv, poles), T=t, U=a).outputs
    assert np.max(np.abs(y)) <= transient_gain(kv, poles) * (1 + 1e-6)


@pytest.mark.parametrize(
    "servo",
    [dict(kp=(30.0,) * 3, kv=(30.0,) * 3), dict(ts=2.0e-3)],
    ids=["kp-kv-30", "ts-2ms"],
)
def test_stiffer_or_slower_servos_keep_the_constraints_on_the_chapters_path(servo) -> None:
    """With the fixed 10 % margin these servos saturated 4.6 % and 8.6 % of the periods under the
    analytical settings: the ripple Kp Kv |qd| ts / 2 outgrew it.  The derived headroom holds."""
    base = experiment_task()
    task = dataclasses.replace(base, servo=dataclasses.replace(base.servo, **servo))
    assert task.headroom.source == "physics" and task.headroom.feasible
    s, sel = analytic_settings(task)
    assert sel.feasible
    r = run_proposed(task, s.corner_velocity, poles=s.poles)
    assert all(r.metrics.satisfies.values()), r.metrics.satisfies
    # the premise: with the fixed margins of the first planner the same servo saturates
    fixed = dataclasses.replace(task, accel_margin=0.1, velocity_margin=0.01)
    s10, _ = analytic_settings(fixed)
    r10 = run_proposed(fixed, s10.corner_velocity, poles=s10.poles)
    assert not r10.metrics.satisfies["acceleration"]


def test_the_tasks_own_poles_keep_the_command_within_the_limit_in_the_linear_response() -> None:
    """The headroom is sized for the task's poles: their linear response never commands more
    than the joint limit, whatever the corner speeds within the planning limits."""
    task = experiment_task()
    from mk3s_gym.analytic import analytic_corner_velocity

    ref = reference_sample(task, analytic_corner_velocity(task))
    assert linear_check(task, ref, task.poles).command_ratio <= 1.0


def test_no_headroom_is_reported_with_its_reason() -> None:
    """kp = kv = 40 at 5 ms: the ripple alone exceeds the limits."""
    base = experiment_task()
    task = dataclasses.replace(base, servo=ServoParams(kp=(40.0,) * 3, kv=(40.0,) * 3, accel_limit=(0.72,) * 3,
                                                       ts=5e-3))  # fmt: skip
    h = task.headroom
    assert not h.feasible
    assert "ripple" in h.reason and "sample time" in h.reason
    assert min(a / b for a, b in zip(h.accel_limit, task.servo.accel_limit)) == pytest.approx(MIN_PLAN_FRACTION)


def test_fallback_pole_shape_keeps_the_constraints_where_the_chapters_shape_cannot() -> None:
    task = random_task(20, WIDE_TASK_PARAMS)
    s, sel = analytic_settings(task)
    ref = reference_sample(task, s.corner_velocity)
    # the premise: no lam of the chapter's shape passes on this servo
    assert not any(linear_check(task, ref, pole_family(lam)).ok for lam in np.geomspace(200.0, 1.0, 47))
    assert sel.feasible and sel.shape != (1.0, POLE_RATIO)
    r = run_proposed(task, s.corner_velocity, poles=s.poles)
    assert all(r.metrics.satisfies.values())


def _step_stats_recurrence(ad, bd, c, n, h):  # type: ignore[no-untyped-def]
    """The step response's total variation and overshoot area, state and output in one recurrence."""
    x = np.zeros(3)
    y_prev = tv = area = 0.0
    for _ in range(n):
        x = np.array([ad[i, 0] * x[0] + ad[i, 1] * x[1] + ad[i, 2] * x[2] + bd[i] for i in range(3)])
        y = c[0] * x[0] + c[1] * x[1] + c[2] * x[2]
        tv += abs(y - y_prev)
        area += max(y - 1.0, 0.0) * h
        y_prev = y
    return tv, area


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kv=st.floats(5.0, 40.0), m1=POLE, m2=POLE, g=POLE)
def test_step_characteristics_from_cached_states_equal_the_plain_recurrence(kv, m1, m2, g) -> None:
    """The states shared by every gain give each gain's numbers, bit for bit."""
    from mk3s_gym.headroom import q_coefficient, step_discretization

    poles = Poles(-m1, -m2, -g)
    ad, bd, n, h = step_discretization(poles)
    p1, p2, p3 = poles.as_tuple()
    c = np.array([-p1 * p2 * p3, q_coefficient(kv, poles), 0.0])
    tv, area = _step_stats_recurrence(ad, bd, c, n, h)
    assert step_characteristics(kv, poles) == (float(max(1.0, tv)), float(area))


# ----------------------------------------------------------------------------- acceleration traded for speed


def _arm_with(accel: float, trade: bool = True, **servo: object):  # type: ignore[no-untyped-def]
    task = experiment_task()
    sv = dataclasses.replace(task.servo, accel_limit=(accel,) * 3, **servo)
    return dataclasses.replace(task, servo=sv, trade_acceleration=trade)


def test_a_stronger_arm_never_plans_the_chapters_path_much_slower() -> None:
    """The servo's speed overshoot grows with the plan's acceleration: without the trade the
    chapter's path plans slower from about 5 rad/s^2 on, and is infeasible from about 25; with
    it, the planned duration never rises more than 1 % above a weaker arm's (the accuracy of the
    time estimate the trade is chosen by)."""
    from mk3s_gym import plan

    limits = [0.72, 1.5, 3.0, 6.0, 12.0, 25.0, 50.0, 100.0, 1000.0, 1.0e5]
    durations, untraded = [], []
    for a in limits:
        t = _arm_with(a)
        h = t.headroom
        assert h.feasible and h.velocity_margin <= 0.5, (a, h.reason)
        assert all(p <= a for p in h.accel_limit)
        v = (0.2 * t.planning_rated_velocity,) * len(t.corner_velocity)
        durations.append(plan(t.planner_input(v)).duration)
        old = _arm_with(a, trade=False)
        untraded.append(old.headroom)
    for k in range(1, len(durations)):  # never 1 % above the best of the weaker arms
        assert durations[k] <= min(durations[:k]) * 1.01, (limits[k], durations)
    assert not untraded[-1].feasible  # the environments' rule at 1e5 rad/s^2: no usable speed left
    assert untraded[0] == _arm_with(0.72).headroom  # the chapter's arm: nothing to trade


@SETTINGS
@given(accel=st.floats(0.3, 1.0e4), kv=st.floats(5.0, 40.0), kp=st.floats(5.0, 40.0),
       ts=st.floats(0.5e-3, 2.0e-3))  # fmt: skip
def test_a_traded_headroom_keeps_both_bounds_and_never_plans_faster_than_the_derived_limits(accel, kv, kp, ts) -> None:
    """Whatever it trades, the command's bound stays within the limit and the speed margin within
    half of v_r (the module's bounds, recomputed here from their parts)."""
    from mk3s_gym.headroom import joint_speed_bound, speed_margin

    t = _arm_with(accel, kp=(kp,) * 3, kv=(kv,) * 3, ts=ts)
    h, old = t.headroom, _arm_with(accel, trade=False, kp=(kp,) * 3, kv=(kv,) * 3, ts=ts).headroom
    assert all(a <= b for a, b in zip(h.accel_limit, old.accel_limit))
    for j in range(3):
        assert h.transient_gain[j] * h.accel_limit[j] + h.ripple[j] <= accel * (1 + 1e-12)
    if h.feasible:
        areas = [step_characteristics(kv, t.poles)[1]] * 3
        _, sigma = joint_speed_bound(*_points(t), t.arm, t.rated_velocity)
        m = speed_margin(1.0, h.accel_limit, (accel,) * 3, list(h.transient_gain), list(h.ripple), areas, ts,
                         sigma, t.rated_velocity)  # fmt: skip
        assert h.velocity_margin <= 0.5 and m <= h.velocity_margin * (1 + 1e-9)


def _points(task):  # type: ignore[no-untyped-def]
    from mk3s_gym.planner import path_points, polyline_corners

    return path_points(task.waypoints, polyline_corners(task.waypoints, task.tolerance, task.tolerance_margin))


@pytest.mark.parametrize("accel", [5.0, 30.0, 300.0])
def test_a_strong_arms_analytical_settings_keep_the_constraints_in_simulation(accel) -> None:
    """The traded plan is checked where it matters: the saturating servo's run at the analytical
    settings keeps (5)-(7), where the untraded plan of 30 rad/s^2 and more had no headroom."""
    t = _arm_with(accel)
    settings_, _ = analytic_settings(t)
    run = run_proposed(t, settings_.corner_velocity, poles=settings_.poles)
    assert all(run.metrics.satisfies.values()), run.metrics.satisfies


def test_a_fixed_margin_is_never_traded_and_its_speed_verdict_says_how_to_plan_slower() -> None:
    fixed = dataclasses.replace(_arm_with(100.0), accel_margin=0.1)
    h = fixed.headroom
    assert h.accel_limit == pytest.approx((90.0,) * 3) and not h.feasible
    assert h.constraint == "(6) speed" and "a larger accel_margin" in (h.reason or "")
