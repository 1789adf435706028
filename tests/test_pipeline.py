"""End-to-end: the chapter's experiment, cross-checks of the chain against python-control."""

from __future__ import annotations

import dataclasses

import control
import numpy as np
import pytest

from mk3s_gym.compensator import Poles, design
from mk3s_gym.config import experiment_task
from mk3s_gym.io import run_csv
from mk3s_gym.pipeline import (
    kinematic_corner_limits,
    reproduce,
    run_conventional,
    run_proposed,
    safe_corner_velocity,
)
from mk3s_gym.servo import servo_tf


@pytest.fixture(scope="module")
def task():
    return experiment_task()


@pytest.fixture(scope="module")
def runs(task):
    return reproduce(task)


def test_proposed_safe_meets_the_tolerance_and_the_rated_velocity(runs, task) -> None:
    m = runs["proposed_safe"].metrics
    assert m.max_contour_error_m <= task.tolerance
    assert m.max_speed_mps <= task.rated_velocity * (1 + 1e-6)
    assert m.satisfies["tolerance"] and m.satisfies["velocity"]


def test_conventional_saturates_and_is_far_less_accurate(runs) -> None:
    conv, safe = runs["conventional"].metrics, runs["proposed_safe"].metrics
    assert conv.saturated_fraction > 0
    assert conv.max_contour_error_m >= 5 * safe.max_contour_error_m
    assert not conv.satisfies["acceleration"]


def test_chapter_corner_velocity_breaks_constraint_5_in_the_plan(runs, task) -> None:
    """ERRATA §5: at 0.02 m/s the arcs need more than the joints' limit."""
    s = runs["proposed"].trajectory.sampled()
    on_arcs = np.char.startswith(s.labels.astype(str), "corner")
    assert np.max(np.abs(s.qdd[on_arcs]) / np.asarray(task.servo.accel_limit)) > 1.0
    assert runs["proposed"].metrics.saturated_fraction > runs["proposed_safe"].metrics.saturated_fraction


def test_safe_corner_velocity_is_the_kinematic_limit(task) -> None:
    lims = kinematic_corner_limits(task)
    vt = safe_corner_velocity(task)
    assert all(v <= 0.02 for v in vt)
    np.testing.assert_allclose(vt, np.minimum(lims, task.corner_velocity))
    s = run_proposed(task, vt).trajectory.sampled()
    assert np.all(np.abs(s.qdd) <= np.asarray(task.planning_accel_limit) * (1 + 1e-9))


def test_compensator_cuts_the_tracking_error(runs) -> None:
    comp = runs["proposed"].metrics.max_tracking_error_m
    raw = runs["proposed_uncompensated"].metrics.max_tracking_error_m
    assert raw > 5 * comp


def test_unsaturated_chain_equals_python_control(task) -> None:
    """With slow poles and a low corner speed nothing saturates; then each simulated joint is the
    discretised C followed by the exact ZOH servo, which python-control computes independently."""
    poles = Poles(-20.0, -20.0, -60.0)
    slow = dataclasses.replace(task, accel_margin=0.25, rated_velocity=0.12)
    vt = tuple(0.7 * v for v in safe_corner_velocity(slow))
    r = run_proposed(slow, vt, poles=poles)
    assert r.metrics.saturated_fraction == 0.0
    comp = design(task.servo.kp, task.servo.kv, poles, task.servo.ts)
    ts = task.servo.ts
    for j in range(3):
        cd = control.tf(comp.num[j], comp.den[j], ts)
        gd = control.sample_system(servo_tf(task.servo.kp[j], task.servo.kv[j]), ts, "zoh")
        chain = control.ss(gd * cd)
        x0 = np.linalg.solve(np.eye(chain.nstates) - chain.A, chain.B[:, 0] * r.q_ref[0, j])  # steady state
        resp = control.forced_response(chain, T=r.t, U=r.q_ref[:, j], X0=x0)
        np.testing.assert_allclose(resp.outputs, r.response.th[:, j], atol=1e-6)


def test_conventional_reference_runs_the_polyline_at_uniform_speed(task) -> None:
    r = run_conventional(task)
    v = np.linalg.norm(np.diff(r.p_ref, axis=0), axis=1) / task.servo.ts
    moving = v > 0
    # Uniform 0.05 m/s except across a vertex, where the chord is shorter.
    assert np.median(v[moving]) == pytest.approx(task.conventional_velocity, rel=1e-9)
    assert v.max() <= task.conventional_velocity * (1 + 1e-9)
    np.testing.assert_allclose(r.u, r.q_ref)  # no compensator


def test_runs_are_deterministic_byte_for_byte(task) -> None:
    a = run_csv(run_proposed(task, safe_corner_velocity(task)))
    b = run_csv(run_proposed(task, safe_corner_velocity(task)))
    assert a == b
