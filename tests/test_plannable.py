"""Tuned settings through the env's float32 action, and settings the planner cannot join even lowered."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

import mk3s_gym  # noqa: F401  (registers the ids)
from mk3s_gym.analytic import analytic_settings, reachable_corner_velocity
from mk3s_gym.core.codec import decode_action, encode_settings, plannable_action
from mk3s_gym.planner import plan
from mk3s_gym.planner.lines import LineTooShort
from mk3s_gym.tasks import TEST_TASK_SEED

V1 = "mk3s_gym/RandomPath-v1"


def make(env_id: str = V1) -> gym.Env:
    return gym.make(env_id, disable_env_checker=True)


def test_float32_rounding_can_break_a_tuned_setting_and_plannable_action_mends_it() -> None:
    # Test task 12 of RandomPath-v1: its analytical v_t put a corner at exactly what a short line
    # can reach; the float32 action of encode_settings no longer plans there.
    env = make()
    env.reset(options={"task_seed": TEST_TASK_SEED + 12})
    u = env.unwrapped
    s = analytic_settings(u.task)[0]
    plan(u.task.planner_input(s.corner_velocity), u.state.geometry)  # float64: plans
    raw = encode_settings(s, u.task, u.max_corners, u.scaling)
    _, _, _, _, info = env.step(raw)
    assert info["error"] is not None and "too short" in info["error"]
    a, nudges = plannable_action(s, u.task, u.max_corners, u.scaling, u.state.geometry)
    assert a.dtype == np.float32 and nudges > 0
    vt = np.array(decode_action(a, u.task, u.scaling).corner_velocity)
    assert np.all(vt <= np.array(s.corner_velocity) * (1 + 1e-6))
    assert np.allclose(vt, s.corner_velocity, rtol=1e-3)  # nudged, not retuned
    env.reset(options={"task_seed": TEST_TASK_SEED + 12})
    _, r, _, _, info = env.step(a)
    assert info["error"] is None and all(info["metrics"]["satisfies"].values()) and r > -10


@settings(max_examples=6, deadline=None)
@given(i=st.integers(0, 199))
@example(i=188)  # ten nudges at one corner
def test_plannable_action_of_analytical_settings_plans_and_keeps_them(i: int) -> None:
    env = make()
    env.reset(options={"task_seed": TEST_TASK_SEED + i})
    u = env.unwrapped
    s = analytic_settings(u.task)[0]
    a, nudges = plannable_action(s, u.task, u.max_corners, u.scaling, u.state.geometry)
    vt = decode_action(a, u.task, u.scaling).corner_velocity
    plan(u.task.planner_input(vt), u.state.geometry)  # raises if not
    if nudges == 0:  # nothing to mend: exactly encode_settings' action
        assert np.array_equal(a, encode_settings(s, u.task, u.max_corners, u.scaling))
    # Nudged, not retuned: n nudges of 1e-6 relative, doubling at a corner, lower a v_t by at most
    # 1e-6 (2^n - 1), plus float32's rounding (task 188: 10 nudges at one corner, 0.1 %).
    ratio = np.array(vt) / np.array(s.corner_velocity)
    assert np.all(ratio <= 1 + 1e-6) and np.all(ratio >= 1 - 1e-6 * 2.0**nudges - 1e-6)


def test_line_too_short_names_the_line() -> None:
    exc = LineTooShort(5, 0.05, 0.08, slow=False)
    assert isinstance(exc, ValueError)
    assert (exc.segment, exc.v_start, exc.v_end, exc.slow) == (5, 0.05, 0.08, False)
    assert "segment 5 (waypoints 5-6)" in str(exc) and "speed up" in str(exc)


def test_an_action_whose_lowered_speeds_still_do_not_plan_is_scored_not_raised() -> None:
    # A random action on test task 5 whose speeds, lowered once by reachable_corner_velocity,
    # still leave a line that cannot join its corners: the env halves them until they plan.
    env = make()
    k = env.action_space.shape[0]
    a = np.random.default_rng([0, 5]).uniform(-1.0, 1.0, (100, k)).astype(np.float32)[96]
    env.reset(options={"task_seed": TEST_TASK_SEED + 5})
    u = env.unwrapped
    once = reachable_corner_velocity(u.task, decode_action(a, u.task, u.scaling).corner_velocity)
    with pytest.raises(ValueError):
        plan(u.task.planner_input(once), u.state.geometry)
    _, r, _, _, info = env.step(a)
    assert info["error"] is not None and np.isfinite(r)
    ex = np.array(info["executed"]["corner_velocity"])
    plan(u.task.planner_input(tuple(ex)), u.state.geometry)
    ratio = ex / np.array(once)
    assert np.allclose(ratio, ratio[0]) and ratio[0] < 1.0  # the same halving for every corner
    assert r <= -u.state.scales.violation_cost(u.reward_params)  # charged as unplannable
