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


def _path_points_piece_by_piece(wp, corners, step):  # type: ignore[no-untyped-def]
    """``path_points`` as first written: each line and arc by its own ``np.linspace``."""
    import math

    pts, tans = [], []
    p_from = np.asarray(wp[0], dtype=float)

    def line(a, b):  # type: ignore[no-untyped-def]
        L = float(np.linalg.norm(b - a))
        if L <= 0.0:
            return
        n = max(1, int(math.ceil(L / step)))
        pts.append(a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a))
        tans.append(np.broadcast_to((b - a) / L, (n + 1, 3)))

    for g in (g for g in corners if g is not None):
        line(p_from, g.start)
        phi = np.linspace(0.0, g.angle, max(2, int(math.ceil(g.length / step)) + 1))
        pts.append(g.point(phi))
        tans.append(g.tangent(phi))
        p_from = g.end
    line(p_from, np.asarray(wp[-1], dtype=float))
    return np.concatenate(pts), np.concatenate(tans)


def _wide_or_v0(kind: str, k: int):  # type: ignore[no-untyped-def]
    if kind == "chapter":
        from mk3s_gym.envs import chapter_task_v0

        return chapter_task_v0()
    return random_task(k, WIDE_TASK_PARAMS) if kind == "wide" else random_task(k)


@SETTINGS
@given(kind=st.sampled_from(["chapter", "v0", "wide"]), k=st.integers(0, 10**6),
       tol=st.sampled_from([0.3, 1.0, 3.0]), step=st.sampled_from([7e-4, 2e-3, 0.05]))  # fmt: skip
def test_path_points_equal_a_piece_by_piece_construction(kind, k, tol, step) -> None:
    """All pieces at once give each piece's own np.linspace numbers, bit for bit."""
    from mk3s_gym.planner import path_points, polyline_corners

    task = _wide_or_v0(kind, k)
    corners = polyline_corners(task.waypoints, tol * task.tolerance, task.tolerance_margin)
    pts, tan = path_points(task.waypoints, corners, step)
    ref_pts, ref_tan = _path_points_piece_by_piece(task.waypoints, corners, step)
    np.testing.assert_array_equal(pts, ref_pts)
    np.testing.assert_array_equal(tan, ref_tan)
    assert tan.flags.c_contiguous


@SETTINGS
@given(kind=st.sampled_from(["chapter", "v0", "wide"]), k=st.integers(0, 10**6))
def test_speed_bounds_largest_singular_value_is_lapacks_over_every_point(kind, k) -> None:
    """LAPACK only where the estimate is near the largest: the maximum over every point, bit for bit."""
    from mk3s_gym import kinematics
    from mk3s_gym.headroom import joint_speed_bound
    from mk3s_gym.planner import path_points, polyline_corners

    task = _wide_or_v0(kind, k)
    pts, tan = path_points(task.waypoints, polyline_corners(task.waypoints, task.tolerance, task.tolerance_margin))
    _, J, bad = kinematics.ik_jac_batch(np.ascontiguousarray(pts), np.asarray(task.arm.links, dtype=float))
    n = pts.shape[0] if bad < 0 else bad
    _, sigma = joint_speed_bound(pts, tan, task.arm, task.rated_velocity)
    assert sigma == float(np.max(np.linalg.svd(J[:n], compute_uv=False)))


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), scale=st.sampled_from([1e-3, 1.0, 1e3]),
       rank=st.sampled_from([0, 1, 2, 3]), repeated=st.booleans())  # fmt: skip
def test_closed_form_largest_singular_values_are_near_lapacks(seed, scale, rank, repeated) -> None:
    from mk3s_gym import kinematics

    rng = np.random.default_rng(seed)
    u, _ = np.linalg.qr(rng.normal(size=(64, 3, 3)))
    v, _ = np.linalg.qr(rng.normal(size=(64, 3, 3)))
    s = rng.uniform(0.1, 1.0, size=(64, 3)) * scale
    s[:, rank:] = 0.0
    if repeated:  # equal singular values: the cubic's repeated-root corner
        s[:, 1:rank] = s[:, :1]
    J = u @ (s[:, :, None] * v)
    est = kinematics.largest_singular_value_estimates(J)
    ref = np.linalg.svd(J, compute_uv=False)[:, 0]
    # Repeated roots cost the cubic's solution accuracy (about sqrt(eps)); the speed bound looks within 1e-6.
    np.testing.assert_allclose(est, ref, rtol=1e-7, atol=1e-12 * scale)
