"""The v1 envs: RandomPath-v1's task distribution and K, ChapterPath-v1 on any task, each task's own margins.

The v0 ids' bytes are pinned elsewhere (tests/test_envs.py, tests/test_core.py run every id);
here: the documented ranges of ``V1_TASK_PARAMS``, determinism per seed, task files of more
corners than K_MAX_V1, the vector env against single envs, and the constructor's errors.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mk3s_gym
from mk3s_gym.arm import workspace_margin
from mk3s_gym.config import experiment_task, parse_task
from mk3s_gym.core.layout import OBS_LIMIT, ObservationLayout, observe
from mk3s_gym.envs import Mk3sEnv, env_task
from mk3s_gym.planner import interior_angle, plan
from mk3s_gym.tasks import (
    K_MAX,
    K_MAX_V1,
    TEST_TASK_SEED,
    V1_TASK_PARAMS,
    WIDE_TASK_PARAMS,
    env_task_params,
    random_task,
)

CHAPTER_V1, RANDOM_V1 = "mk3s_gym/ChapterPath-v1", "mk3s_gym/RandomPath-v1"
V1_IDS = (CHAPTER_V1, RANDOM_V1)
P = V1_TASK_PARAMS
#: Relative slack for ranges of values drawn as exp(uniform(log lo, log hi)).
REL = 1e-12


def zigzag(n_corners: int) -> list[list[float]]:
    """A zig-zag of ``n_corners`` corners (2 cm legs in the box, ~64 deg corners)."""
    return [[0.30 + 0.004 * i, -0.16 + 0.011 * i, 0.19 if i % 2 else 0.15] for i in range(n_corners + 2)]


@pytest.fixture(scope="module")
def big_task_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A task file of 30 corners (more than K_MAX_V1)."""
    path = tmp_path_factory.mktemp("v1") / "zigzag30.yaml"
    path.write_text(yaml.safe_dump({"waypoints": zigzag(30), "rated_velocity": 0.1, "tolerance": 1.0e-3}))
    return path


def test_v1_ids_are_registered_after_the_v0_ids() -> None:
    assert mk3s_gym.ENV_IDS[:2] == ("mk3s_gym/ChapterPath-v0", "mk3s_gym/RandomPath-v0")
    assert mk3s_gym.ENV_IDS[2:4] == V1_IDS
    for env_id in V1_IDS:
        spec = gym.registry[env_id]
        assert spec.entry_point == "mk3s_gym.envs:Mk3sEnv"
        assert spec.vector_entry_point == "mk3s_gym.envs:Mk3sVectorEnv"


@pytest.mark.parametrize("env_id", V1_IDS)
def test_gymnasium_env_checker_passes_on_v1(env_id: str) -> None:
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id).unwrapped
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("env_id", V1_IDS)
def test_v1_spaces_are_k_max_v1(env_id: str) -> None:
    env = gym.make(env_id)
    assert env.unwrapped.max_corners == K_MAX_V1 == 24
    assert env.action_space.shape == (K_MAX_V1 + 3,)
    assert env.observation_space.shape == (ObservationLayout(K_MAX_V1).size,)
    assert env_task_params(env_id) == (K_MAX_V1, V1_TASK_PARAMS)


def test_env_task_params_of_the_v0_ids_and_unknown_ids() -> None:
    assert env_task_params("mk3s_gym/RandomPath-v0")[0] == K_MAX
    assert env_task_params("mk3s_gym/RandomPath-v0")[1].acceptance == "v0"
    with pytest.raises(ValueError, match="not one of"):
        env_task_params("mk3s_gym/RandomPath-v9")


# --------------------------------------------------------------------------- the distribution


def test_v1_params_are_the_documented_ones() -> None:
    assert P.max_corners == K_MAX_V1
    assert P.rated_velocity_mps == (0.03, 0.30)
    assert P.accel_limit_radps2 == (0.3, 2.0) and P.per_joint_limits
    assert P.gain_range_per_s == (5.0, 40.0)
    assert P.sample_time_s == (0.5e-3, 2.0e-3)
    assert P.tolerance_m == (0.2e-3, 5.0e-3)
    assert P.interior_angle_deg == (10.0, 178.0)
    assert P.segment_length_m == (0.01, 0.15)
    assert P.accel_margin is None and P.velocity_margin is None
    assert P.acceptance == "reachable"
    # The rest of the path's rules are the v0 / WIDE ones.
    assert (P.box_low_m, P.box_high_m) == (WIDE_TASK_PARAMS.box_low_m, WIDE_TASK_PARAMS.box_high_m)
    assert (P.min_workspace_margin_m, P.min_radius_m) == (WIDE_TASK_PARAMS.min_workspace_margin_m,
                                                          WIDE_TASK_PARAMS.min_radius_m)  # fmt: skip


def test_the_v1_draw_is_deterministic_per_seed() -> None:
    for k in (0, 17, TEST_TASK_SEED):
        a, b = random_task(k, V1_TASK_PARAMS), random_task(k, V1_TASK_PARAMS)
        assert a.waypoints.tobytes() == b.waypoints.tobytes()
        assert (a.rated_velocity, a.servo, a.tolerance, a.accel_margin) == (b.rated_velocity, b.servo, b.tolerance,
                                                                            b.accel_margin)  # fmt: skip
    others = {random_task(k, V1_TASK_PARAMS).waypoints.tobytes() for k in range(1, 6)}
    assert len(others) == 5 and random_task(0, V1_TASK_PARAMS).waypoints.tobytes() not in others


def within(x: float, lo: float, hi: float) -> bool:
    return lo * (1 - REL) <= x <= hi * (1 + REL)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
def test_v1_tasks_lie_in_the_documented_ranges_and_plan(seed: int) -> None:
    task = random_task(seed, V1_TASK_PARAMS)
    wp = task.waypoints
    n = len(wp) - 2
    assert 1 <= n <= K_MAX_V1
    assert len(task.corner_velocity) == n
    assert within(task.rated_velocity, *P.rated_velocity_mps)
    sv = task.servo
    assert all(within(a, *P.accel_limit_radps2) for a in sv.accel_limit)
    assert all(within(g, *P.gain_range_per_s) for g in (*sv.kp, *sv.kv))
    assert within(sv.ts, *P.sample_time_s)
    assert within(task.tolerance, *P.tolerance_m)
    seg = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    assert np.all(seg >= P.segment_length_m[0] * (1 - REL)) and np.all(seg <= P.segment_length_m[1] * (1 + REL))
    for i in range(1, n + 1):
        beta = math.degrees(interior_angle(wp[i - 1], wp[i], wp[i + 1]))
        assert P.interior_angle_deg[0] - 1e-9 <= beta <= P.interior_angle_deg[1] + 1e-9
    pts = np.concatenate([wp[i] + np.linspace(0, 1, 30)[:, None] * (wp[i + 1] - wp[i]) for i in range(n + 1)])
    assert np.all(pts >= np.asarray(P.box_low_m) - 1e-12) and np.all(pts <= np.asarray(P.box_high_m) + 1e-12)
    assert np.all(workspace_margin(pts, task.arm) >= P.min_workspace_margin_m - 1e-3)
    assert task.accel_margin is None and task.velocity_margin is None  # the physics' margins
    plan(task.planner_input())  # the planner accepts it
    # Every parameter is in the observation, inside its range.
    layout = ObservationLayout(K_MAX_V1)
    obs = observe(task, K_MAX_V1)
    assert np.all(np.abs(obs) <= OBS_LIMIT)
    vals = {name: float(layout.task_value(obs, name)) for name in layout.task_features}
    assert vals["rated_velocity_mps"] == pytest.approx(task.rated_velocity, rel=1e-6)
    assert [vals[f"accel_limit{j}_radps2"] for j in (1, 2, 3)] == pytest.approx(sv.accel_limit, rel=1e-6)
    assert [vals[f"kp{j}"] for j in (1, 2, 3)] == pytest.approx(sv.kp, rel=1e-6)
    assert [vals[f"kv{j}"] for j in (1, 2, 3)] == pytest.approx(sv.kv, rel=1e-6)
    assert vals["tolerance_m"] == pytest.approx(task.tolerance, rel=1e-6)
    assert vals["sample_time_s"] == pytest.approx(sv.ts, rel=1e-6)
    assert vals["corner_fraction"] == pytest.approx(n / K_MAX_V1, rel=1e-6)


# --------------------------------------------------------------------------- the envs


def test_random_path_v1_resets_to_random_task_k_with_its_own_margins() -> None:
    env = gym.make(RANDOM_V1).unwrapped
    for k in (3, TEST_TASK_SEED + 1):
        obs, info = env.reset(options={"task_seed": k})
        ref = random_task(k, V1_TASK_PARAMS)
        assert info["task_seed"] == k
        assert env.task.accel_margin is None and env.task.velocity_margin is None
        assert obs.tobytes() == observe(ref, K_MAX_V1).tobytes()
        assert obs.tobytes() == observe(env_task(RANDOM_V1, k), K_MAX_V1).tobytes()
    o1 = env.reset(seed=11)[0]
    o2 = gym.make(RANDOM_V1).reset(seed=11)[0]
    assert o1.tobytes() == o2.tobytes()


def test_chapter_path_v1_keeps_the_chapters_margins_and_v0_fixes_them() -> None:
    v1, v0 = gym.make(CHAPTER_V1).unwrapped, gym.make("mk3s_gym/ChapterPath-v0").unwrapped
    ch = experiment_task()
    # Derived from the physics, by the rule the environments shipped with (no acceleration traded).
    env_rule = dataclasses.replace(ch, trade_acceleration=False)
    assert v1.task == env_rule and v1.task.accel_margin is None
    assert v1.task.headroom == ch.headroom  # the chapter's arm has nothing to trade
    assert (v0.task.accel_margin, v0.task.velocity_margin) == (0.1, 0.01)
    assert env_task(CHAPTER_V1) == env_rule and env_task("mk3s_gym/ChapterPath-v0") == v0.task
    with pytest.raises(ValueError, match="task_seed"):
        env_task(CHAPTER_V1, 3)
    with pytest.raises(ValueError, match="task_seed"):
        env_task(RANDOM_V1)
    # A task's own fixed margins are kept too.
    data = {"waypoints": zigzag(3), "rated_velocity": 0.1, "accel_margin": 0.3, "velocity_margin": 0.05}
    assert gym.make(CHAPTER_V1, task=data).unwrapped.task.accel_margin == 0.3


def test_chapter_path_v1_takes_a_task_file_of_more_corners_than_k_max_v1(big_task_file: Path) -> None:
    env = gym.make(CHAPTER_V1, task=str(big_task_file))
    assert env.unwrapped.max_corners == 30
    assert env.action_space.shape == (33,) and env.observation_space.shape == (ObservationLayout(30).size,)
    obs, info = env.reset(seed=0)
    assert info["task_seed"] is None and env.observation_space.contains(obs)
    rng = np.random.default_rng(0)
    for _ in range(2):
        a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs2, r, term, trunc, info = env.step(a)
        assert term and not trunc and math.isfinite(r) and obs2.tobytes() == obs.tobytes()
    # The same path as a mapping, a Path and a Task; an explicit larger K too.
    data = yaml.safe_load(big_task_file.read_text())
    task = parse_task(data, "zigzag")
    for src in (data, big_task_file, task):
        assert gym.make(CHAPTER_V1, task=src).reset(seed=0)[0].tobytes() == obs.tobytes()
    assert gym.make(CHAPTER_V1, task=task, max_corners=40).action_space.shape == (43,)


@pytest.mark.parametrize(
    "env_id, kw, needles",
    [
        (CHAPTER_V1, {"max_corners": 24}, ["30 corners", "max_corners = 24", "max_corners >= 30"]),
        (CHAPTER_V1, {"max_corners": 0}, ["max_corners = 0", "positive integer"]),
        (RANDOM_V1, {"max_corners": 6}, ["max_corners = 6", "task_params.max_corners = 24", ">= 24"]),
        (RANDOM_V1, {"max_corners": 2.5}, ["max_corners = 2.5"]),
    ],
)
def test_bad_max_corners_raises_a_clear_value_error(big_task_file, env_id, kw, needles) -> None:
    extra = {"task": big_task_file} if env_id == CHAPTER_V1 else {}
    with pytest.raises(ValueError) as exc:
        Mk3sEnv(**{**gym.registry[env_id].kwargs, **extra, **kw})  # the env itself, as registered
    msg = str(exc.value)
    assert "\n" not in msg and all(s in msg for s in needles), msg
    with pytest.raises(ValueError):  # gym.make too
        gym.make(env_id, **extra, **kw)


@pytest.mark.parametrize("env_id", V1_IDS)
def test_make_vec_v1_equals_single_envs(env_id: str, big_task_file: Path) -> None:
    kw = {"task": str(big_task_file)} if env_id == CHAPTER_V1 else {}
    n, seed = 3, 5
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", **kw)
    singles = [gym.make(env_id, **kw).unwrapped for _ in range(n)]
    assert venv.single_action_space == singles[0].action_space
    obs, info = venv.reset(seed=seed)
    np.testing.assert_array_equal(obs, np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]))
    rng = np.random.default_rng(2)
    for _ in range(2):
        a = rng.uniform(-1, 1, venv.action_space.shape).astype(np.float32)
        obs, r, term, trunc, info = venv.step(a)
        assert term.all() and not trunc.any()
        for i, e in enumerate(singles):
            o1, r1, *_ = e.step(a[i])
            assert r[i] == r1  # bit for bit
            np.testing.assert_array_equal(info["final_obs"][i], o1)
            np.testing.assert_array_equal(obs[i], e.reset()[0])
    venv.close()


@pytest.mark.parametrize("i", [27, 57, 93])
def test_v1_action_range_holds_the_analytical_corner_speeds_of_sharp_corners(i: int) -> None:
    # These test tasks need a corner below v0's lowest v_t (1 % of v_plan); v1's codec reaches 0.2 %.
    from mk3s_gym.analytic import analytic_settings
    from mk3s_gym.core.codec import ActionScaling, decode_action, encode_settings
    from mk3s_gym.tasks import TEST_TASK_SEED, V1_TASK_PARAMS, random_task

    task = random_task(TEST_TASK_SEED + i, V1_TASK_PARAMS)
    settings, _ = analytic_settings(task)
    env = gym.make("mk3s_gym/RandomPath-v1").unwrapped
    with pytest.raises(ValueError, match="outside the action range"):
        encode_settings(settings, task, 24, ActionScaling(), np.float64)
    a = encode_settings(settings, task, 24, env.scaling, np.float64)
    back = decode_action(a, task, env.scaling)
    np.testing.assert_allclose(back.corner_velocity, settings.corner_velocity, rtol=1e-12)
