"""The compiled hot loops' shortcuts give the very numbers of their plain definitions."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mk3s_gym.analytic import analytic_corner_velocity
from mk3s_gym.metrics import PRUNE_MIN_LEGS, polyline_distance, polyline_distance_brute
from mk3s_gym.planner import plan
from mk3s_gym.tasks import WIDE_TASK_PARAMS, random_task

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    legs=st.integers(1, 30),
    scale=st.sampled_from([1e-3, 0.05, 1.0]),
    kind=st.sampled_from(["walk", "cloud", "on_path", "still", "revisit"]),
    n=st.integers(1, 1500),
)
def test_pruned_polyline_distance_equals_every_leg(seed, legs, scale, kind, n) -> None:
    """Skipping the legs that cannot be nearest never changes a distance, bit for bit, for
    trajectories, point clouds, points on the path and revisited legs alike."""
    rng = np.random.default_rng(seed)
    wp = rng.normal(size=(legs + 1, 3)) * scale
    if kind == "walk":
        pts = wp[0] + np.cumsum(rng.normal(size=(n, 3)), axis=0) * scale * 1e-2
    elif kind == "cloud":
        pts = rng.normal(size=(n, 3)) * scale
    elif kind == "on_path":  # ties between neighbouring legs at the waypoints
        i = rng.integers(0, legs, n)
        s = rng.choice([0.0, 1.0, 0.5, rng.random()], size=n)[:, None]
        pts = wp[i] + s * (wp[i + 1] - wp[i])
    elif kind == "still":
        pts = np.repeat(rng.normal(size=(1, 3)) * scale, n, axis=0)
    else:  # along the path and back again: legs far away become nearest again
        i = np.concatenate([np.arange(legs), np.arange(legs)[::-1]])
        pts = np.concatenate([np.linspace(wp[j], wp[j + 1], 40) for j in i])
    pts = np.ascontiguousarray(pts)
    wp = np.ascontiguousarray(wp)
    assert np.array_equal(polyline_distance(pts, wp), polyline_distance_brute(pts, wp))


def test_pruning_runs_on_the_envs_paths() -> None:
    """The wide tasks have paths long enough for the pruned branch (not only the brute one)."""
    task = random_task(3, WIDE_TASK_PARAMS)
    assert len(task.waypoints) - 1 >= PRUNE_MIN_LEGS
    traj = plan(task.planner_input(analytic_corner_velocity(task)))
    s = traj.sampled()
    p = np.ascontiguousarray(s.p)
    wp = np.ascontiguousarray(task.waypoints)
    assert np.array_equal(polyline_distance(p, wp), polyline_distance_brute(p, wp))


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), frac=st.floats(0.05, 1.0))
def test_sorted_sampling_equals_per_piece_sampling(seed, frac) -> None:
    """The one-pass sampler (sorted times, a forward search for each sample's interval) equals
    each piece's own evaluation (unsorted times), on paths with via and profiled lines."""
    base = random_task(seed, WIDE_TASK_PARAMS)
    task = dataclasses.replace(base, corner_velocity=tuple(frac * v for v in analytic_corner_velocity(base)))
    traj = plan(task.planner_input())
    t = np.linspace(0.0, traj.duration * 1.02, 4001)
    fast = traj.sample(t)
    order = np.random.default_rng(seed).permutation(t.size)
    slow = traj.sample(t[order])  # unsorted: every piece evaluates its own samples
    inv = np.argsort(order)
    for name in ("q", "qd", "qdd", "p"):
        np.testing.assert_allclose(getattr(fast, name), getattr(slow, name)[inv], rtol=1e-9, atol=1e-12, err_msg=name)
    assert np.array_equal(fast.piece, slow.piece[inv])


def _random_settings(env, rng, k):  # type: ignore[no-untyped-def]
    return [env.action_settings(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))[0] for _ in range(k)]


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    env_id=st.sampled_from(["mk3s_gym/ChapterPath-v1", "mk3s_gym/RandomPath-v0", "mk3s_gym/RandomPath-v1"]),
    seed=st.integers(0, 10_000),
    q=st.floats(0.0, 1.0),
)
def test_reward_batch_stops_only_runs_certain_to_lose(env_id, seed, q) -> None:
    """A run that stops early has a reward below its floor, and the value returned bounds it
    from above; every other run's reward is transition_batch's, bit for bit."""
    import gymnasium as gym

    from mk3s_gym.core.functional import reward_batch, transition_batch

    env = gym.make(env_id).unwrapped
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    sts = _random_settings(env, rng, 8)
    full = np.array([o.reward for o in transition_batch(env.state, sts, env.reward_params)])
    floors = np.full(8, np.quantile(full, q))
    floors[0] = -np.inf  # never stops
    got = reward_batch(env.state, sts, env.reward_params, floors)
    stopped = got != full
    assert not stopped[0]
    assert np.all(full[stopped] <= got[stopped]) and np.all(got[stopped] < floors[stopped])
    assert np.array_equal(reward_batch(env.state, sts, env.reward_params), full)
    one = reward_batch(env.state, sts[1:2], env.reward_params, floors[1:2])  # a batch of one: the same
    assert one[0] == got[1]


def test_reward_batch_stops_saturating_runs() -> None:
    """Runs that saturate cost more than any compliant run can lose: against a compliant floor
    they stop (this is what makes the search faster), and the stop is certain."""
    import gymnasium as gym

    from mk3s_gym.analytic import analytic_settings
    from mk3s_gym.core.functional import reward_batch, transition_batch

    env = gym.make("mk3s_gym/ChapterPath-v1").unwrapped
    env.reset(seed=0)
    good = analytic_settings(env.task)[0]
    fast = dataclasses.replace(good, corner_velocity=tuple(min(2.5 * v, env.task.planning_rated_velocity)
                                                          for v in good.corner_velocity))  # fmt: skip
    out = transition_batch(env.state, [good, fast], env.reward_params)
    assert all(out[0].metrics.satisfies.values()) and not out[1].metrics.satisfies["acceleration"]
    got = reward_batch(env.state, [good, fast], env.reward_params, [-np.inf, out[0].reward])
    assert got[0] == out[0].reward
    assert out[1].reward <= got[1] < out[0].reward


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 5000), extra=st.integers(0, 6), rows=st.integers(1, 40), v1=st.booleans())
def test_batch_decode_equals_row_by_row(seed, extra, rows, v1) -> None:
    """The search decodes its whole batch at once: each row's settings are decode_action's, bit for bit."""
    from mk3s_gym.core.codec import V1_ACTION_SCALING, ActionScaling, decode_action, decode_actions

    task = random_task(seed, WIDE_TASK_PARAMS)
    scaling = V1_ACTION_SCALING if v1 else ActionScaling()
    a = np.random.default_rng(seed).uniform(-1.0, 1.0, (rows, len(task.corner_velocity) + extra + 3))
    a[0, :] = np.sign(a[0, :])  # the box's corners
    got = decode_actions(a, task, scaling)
    assert got == [decode_action(row, task, scaling) for row in a]
