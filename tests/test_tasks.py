"""Random tasks: a documented, deterministic function of the seed."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mk3s_gym import experiment_task
from mk3s_gym.arm import workspace_margin
from mk3s_gym.planner import interior_angle, plan
from mk3s_gym.tasks import K_MAX, V1_TASK_PARAMS, WIDE_TASK_PARAMS, RandomTaskParams, random_task

P = RandomTaskParams()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
def test_random_tasks_lie_in_the_documented_ranges(seed: int) -> None:
    task = random_task(seed)
    wp = task.waypoints
    n = len(wp) - 2
    assert 1 <= n <= K_MAX
    assert P.rated_velocity_mps[0] <= task.rated_velocity <= P.rated_velocity_mps[1]
    a = task.servo.accel_limit
    assert a[0] == a[1] == a[2] and P.accel_limit_radps2[0] <= a[0] <= P.accel_limit_radps2[1]
    assert P.tolerance_m[0] <= task.tolerance <= P.tolerance_m[1]
    seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    assert np.all(seg >= P.segment_length_m[0]) and np.all(seg <= P.segment_length_m[1] * (1 + 1e-12))
    for i in range(1, n + 1):
        beta = math.degrees(interior_angle(wp[i - 1], wp[i], wp[i + 1]))
        assert P.interior_angle_deg[0] - 1e-9 <= beta <= P.interior_angle_deg[1] + 1e-9
    pts = np.concatenate([wp[i] + np.linspace(0, 1, 50)[:, None] * (wp[i + 1] - wp[i]) for i in range(n + 1)])
    assert np.all(pts >= np.asarray(P.box_low_m) - 1e-12) and np.all(pts <= np.asarray(P.box_high_m) + 1e-12)
    assert np.all(workspace_margin(pts, task.arm) >= P.min_workspace_margin_m - 1e-3)
    assert task.accel_margin == P.accel_margin
    plan(task.planner_input())  # feasible: the planner accepts it


def test_the_same_seed_gives_the_same_task_and_others_differ() -> None:
    a, b = random_task(123), random_task(123)
    assert a.waypoints.tobytes() == b.waypoints.tobytes()
    assert (a.rated_velocity, a.servo, a.tolerance) == (b.rated_velocity, b.servo, b.tolerance)
    others = {random_task(k).waypoints.tobytes() for k in range(124, 134)}
    assert a.waypoints.tobytes() not in others and len(others) == 10


def test_the_ranges_contain_the_chapters_values() -> None:
    ch = experiment_task()
    assert P.rated_velocity_mps[0] <= ch.rated_velocity <= P.rated_velocity_mps[1]
    assert P.accel_limit_radps2[0] <= ch.servo.accel_limit[0] <= P.accel_limit_radps2[1]
    assert P.tolerance_m[0] <= ch.tolerance <= P.tolerance_m[1]
    assert all(P.segment_length_m[0] <= x <= P.segment_length_m[1]
               for x in np.linalg.norm(np.diff(ch.waypoints, axis=0), axis=1)[[0, 2]])  # fmt: skip


def test_corner_counts_cover_one_to_k_max() -> None:
    counts = {len(random_task(k).waypoints) - 2 for k in range(60)}
    assert counts == set(range(1, K_MAX + 1))


@pytest.mark.parametrize("seed", [-1, 1.5, True, "3"])
def test_bad_seeds_raise(seed) -> None:
    with pytest.raises(ValueError, match="task seed"):
        random_task(seed)


def task_digest(params: RandomTaskParams | None, seeds: range) -> str:
    """A digest of the tasks' bytes: waypoints, v_r, corner speeds, tolerance and servo."""
    h = hashlib.sha256()
    for s in seeds:
        t = random_task(s, params)
        h.update(t.waypoints.tobytes())
        h.update(repr((t.rated_velocity, t.corner_velocity, t.tolerance, t.servo.kp, t.servo.kv,
                       t.servo.accel_limit, t.servo.ts)).encode())  # fmt: skip
    return h.hexdigest()[:16]


@pytest.mark.parametrize(
    ("params", "want"),
    [(None, "406c4e57ddd0e509"), (V1_TASK_PARAMS, "f8d66fd464f0b676"), (WIDE_TASK_PARAMS, "ed67d6315fc26b28")],
    ids=["v0", "v1", "wide"],
)
def test_the_drafts_drawn_ahead_give_the_tasks_drawn_one_at_a_time(params, want) -> None:  # noqa: ANN001
    # Pinned at 4ec712a, where each draft was drawn by its own calls: drawing several drafts per
    # compiled call (DRAFTS_PER_CALL) and the compiled acceptance must not change a task.
    assert task_digest(params, range(0, 3000, 50)) == want
