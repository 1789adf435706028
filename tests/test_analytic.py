"""Analytical settings: v_t against finite differences, poles against python-control's linear response."""

from __future__ import annotations

import dataclasses

import control
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mk3s_gym.analytic import (
    analytic_corner_velocity,
    analytic_settings,
    kinematic_corner_velocity,
    linear_check,
    pole_family,
    reference_sample,
    select_poles,
)
from mk3s_gym.compensator import compensator_tf, q_coefficient
from mk3s_gym.envs import chapter_task_v0
from mk3s_gym.pipeline import run_proposed
from mk3s_gym.planner import plan
from mk3s_gym.tasks import random_task

# The analytical selection on the chapter's path with the fixed 0.1 margin of ChapterPath-v0.
TASK = chapter_task_v0()


@pytest.fixture(scope="module")
def chapter():
    s, sel = analytic_settings(TASK)
    return s, sel


def _arc_fd_peak(task, vt, h=2e-5):
    """Per corner: (peak |qdd_j| / a_j over the arc by central differences of the planned q,
    planned arc speed).  The stencil stays on the arc, down to h from its ends, where the
    peak often is (entry and exit: ERRATA §5); h is small enough that the part left out
    changes the demand by < 1e-4."""
    traj = plan(task.planner_input(vt))
    amax = np.asarray(task.planning_accel_limit)
    out = {}
    for pc in traj.pieces:
        if not pc.label.startswith("corner-"):
            continue
        t = pc.t0 + np.linspace(h, pc.duration - h, 4001)
        q0 = traj.sample(t - h).q
        q1 = traj.sample(t).q
        q2 = traj.sample(t + h).q
        qdd = (q2 - 2 * q1 + q0) / h**2
        out[pc.corner.index] = (float(np.max(np.abs(qdd) / amax)), pc.speed)
    return out


def test_chapter_corner_velocity_meets_the_limit_by_finite_differences() -> None:
    """ERRATA §5: at the analytical v_t the arc's peak joint acceleration is the limit, to 1e-3.

    The planner runs the arc at a whole number of samples (eq. 9), so the value is the
    kinematic limit rounded down by < 1/N_samples; the scaled peak removes that rounding.
    """
    vt = analytic_corner_velocity(TASK)
    kin = kinematic_corner_velocity(TASK)
    peaks = _arc_fd_peak(TASK, vt)
    assert set(peaks) == {1, 2}
    for i, (peak, v_arc) in peaks.items():
        assert v_arc == pytest.approx(vt[i - 1], rel=1e-12)
        assert peak <= 1.0 + 1e-3
        assert peak * (kin[i - 1] / v_arc) ** 2 == pytest.approx(1.0, abs=1e-3)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6))
def test_random_corner_velocities_by_finite_differences(seed: int) -> None:
    """On random tasks: never above the limit; at the limit (to 1e-3) wherever the arc's own
    limit binds; below it only where a line is too short to connect the corner speeds."""
    task = random_task(seed)
    vt = analytic_corner_velocity(task)
    kin = kinematic_corner_velocity(task)
    peaks = _arc_fd_peak(task, vt)
    for i, (peak, v_arc) in peaks.items():
        assert peak <= 1.0 + 1e-3
        assert v_arc <= kin[i - 1] * (1 + 1e-12)
        binds = v_arc >= kin[i - 1] * (1 - 0.02) and kin[i - 1] < task.planning_rated_velocity
        if binds:
            assert peak * (kin[i - 1] / v_arc) ** 2 == pytest.approx(1.0, abs=1e-3)


def _python_control_command(task, ref_q, poles):
    """The command z = Kv (Kp (u - th) - thd) at both ends of every period, by python-control:
    the Tustin compensator C_d in series with the ZOH-sampled servo, as a forced response."""
    kp, kv, ts = task.servo.kp[0], task.servo.kv[0], task.servo.ts
    assert len(set(task.servo.kp)) == len(set(task.servo.kv)) == 1
    Cd = control.sample_system(compensator_tf(kp, kv, poles), ts, "tustin")
    A = np.array([[0.0, 1.0], [-kp * kv, -kv]])
    B = np.array([[0.0], [kp * kv]])
    Gd = control.sample_system(control.ss(A, B, np.eye(2), np.zeros((2, 1))), ts, "zoh")
    z0, z1 = [], []
    for j in range(3):
        dq = ref_q[:, j] - ref_q[0, j]  # the filter starts in steady state at the start (C(0) = 1)
        u = control.forced_response(Cd, U=dq).outputs
        x = control.forced_response(Gd, U=u).states  # (2, N): th - q0, thd at period starts
        x_next = np.asarray(Gd.A) @ x + np.asarray(Gd.B) @ u[None, :]
        z0.append(kv * (kp * (u - x[0]) - x[1]))
        z1.append(kv * (kp * (u - x_next[0]) - x_next[1]))
    return np.array(z0).T, np.array(z1).T


def test_selected_poles_are_the_fastest_keeping_the_command_in_python_controls_response(chapter) -> None:
    s, sel = chapter
    assert sel.feasible
    ref = reference_sample(TASK, s.corner_velocity)
    amax = np.asarray(TASK.servo.accel_limit)

    def ratio(poles):
        z0, z1 = _python_control_command(TASK, ref.q, poles)
        return float(max(np.max(np.abs(z0) / amax), np.max(np.abs(z1) / amax)))

    at = ratio(sel.poles)
    assert at <= 1.0 + 1e-6  # within the limit ...
    assert at == pytest.approx(sel.check.command_ratio, abs=1e-6)  # ... as the package computed it
    faster = pole_family(sel.lam * 1.02)
    assert ratio(faster) > 1.0 or not linear_check(TASK, ref, faster).ok  # ... and the fastest such


def test_command_is_T_applied_to_the_planned_acceleration_plus_the_hold_ripple(chapter) -> None:
    """ERRATA §2: in the linear region the joint acceleration is T(s) applied to the planned one.

    The sampled-data command z (python-control, above) over each period is T's continuous
    response to the planned acceleration at mid-period (to 3 % of the peak: Tustin's warping
    and acceleration steps between samples), plus a ripple of the held taught data of
    half-amplitude Kp Kv |qd| ts / 2 about it."""
    s, sel = chapter
    ref = reference_sample(TASK, s.corner_velocity)
    kp, kv, ts = TASK.servo.kp[0], TASK.servo.kv[0], TASK.servo.ts
    m1, m2, g = sel.poles.as_tuple()
    T = control.tf([q_coefficient(kv, sel.poles), -m1 * m2 * g], np.poly([m1, m2, g]))
    z0, z1 = _python_control_command(TASK, ref.q, sel.poles)
    t_fine = np.arange(0.0, ref.t[-1], ts / 20)
    qdd_fine = plan(TASK.planner_input(s.corner_velocity)).sample(t_fine).qdd
    for j in range(3):
        y = control.forced_response(T, T=t_fine, U=qdd_fine[:, j]).outputs
        mid = np.interp(ref.t + ts / 2, t_fine, y)
        peak = np.max(np.abs(qdd_fine[:, j]))
        inside = ref.t + ts < t_fine[-1]
        assert np.max(np.abs((z0[:, j] + z1[:, j]) / 2 - mid)[inside]) <= 0.03 * peak
        ripple = kp * kv * np.abs(ref.qd[:, j]) * ts / 2
        assert np.max(np.abs(z0[:, j] - z1[:, j]) / 2 - ripple) <= 0.01 * peak


def test_analytical_settings_keep_constraints_5_to_7_in_the_saturating_simulation(chapter) -> None:
    s, sel = chapter
    r = run_proposed(TASK, s.corner_velocity, poles=s.poles)
    m = r.metrics
    assert m.saturated_fraction == 0.0
    assert m.max_contour_error_m <= TASK.tolerance
    assert m.max_speed_mps <= TASK.rated_velocity
    # Unsaturated, the saturating servo is exactly the linear response the selection used.
    assert m.max_speed_mps == pytest.approx(sel.check.max_speed_mps, rel=1e-12)
    assert m.max_contour_error_m == pytest.approx(sel.check.max_contour_error_m, rel=1e-12)


def test_chapter_poles_are_not_feasible_but_the_selection_is(chapter) -> None:
    """The chapter's -60, -60, -200 overshoot (10.6 %) and break (5) at the analytical v_t."""
    s, _ = chapter
    ref = reference_sample(TASK, s.corner_velocity)
    assert not linear_check(TASK, ref, TASK.poles).ok


def test_no_feasible_pole_is_reported_not_hidden() -> None:
    """Planning at the full limit leaves no room for the hold ripple: fast poles break (5),
    poles slow enough to smooth the steps lag out of the tube (7)."""
    task = dataclasses.replace(TASK, accel_margin=0.0)
    sel = select_poles(task, analytic_corner_velocity(task))
    assert not sel.feasible
    assert not sel.check.ok and sel.check.excess(task) > 0.0
    ref = reference_sample(task, analytic_corner_velocity(task))
    for lam in np.geomspace(1.0, 1000.0, 13):  # the grid's neighbours are no better
        assert linear_check(task, ref, pole_family(float(lam))).excess(task) >= sel.check.excess(task) * (1 - 1e-9)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10**6))
def test_random_analytical_settings_plan_and_respect_their_definitions(seed: int) -> None:
    task = random_task(seed)
    s, sel = analytic_settings(task)
    kin = kinematic_corner_velocity(task)
    assert len(s.corner_velocity) == len(task.waypoints) - 2
    for v, k in zip(s.corner_velocity, kin):
        assert 0 < v <= min(k, task.planning_rated_velocity) * (1 + 1e-12)
    plan(task.planner_input(s.corner_velocity))  # the planner accepts them
    if sel.feasible:
        assert sel.check.ok
        r = run_proposed(task, s.corner_velocity, poles=s.poles)
        assert all(r.metrics.satisfies.values())


def test_analytical_settings_survive_a_float32_action(chapter) -> None:
    """Through the env's float32 action the analytical settings still keep (5)-(7)."""
    import gymnasium as gym

    from mk3s_gym.envs import encode_settings

    s, _ = chapter
    env = gym.make("mk3s_gym/ChapterPath-v0")
    env.reset(seed=0)
    _, reward, _, _, info = env.step(encode_settings(s, TASK))
    assert all(info["metrics"]["satisfies"].values())
    assert info["reward_terms"]["saturation"] == 0.0
