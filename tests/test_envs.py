"""Tests for mk3s_gym.envs: the Gymnasium envs and the pure functions behind them.

Property tests (hypothesis) check the action decoding, the reward's ordering (any run that
breaks a constraint scores below every run that keeps them all as planned, on the formula and on
simulated runs), planner-rejected settings and the observation layout; the env tests check
the Gymnasium / SB3 contracts (checkers, seeding, pickling, vector envs, rendering, task
arguments, argument errors).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pickle
import struct
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

import mk3s_gym
from mk3s_gym.analytic import analytic_settings, reachable_corner_velocity
from mk3s_gym.compensator import Poles
from mk3s_gym.config import ConfigError, Task, experiment_task, parse_task
from mk3s_gym.core import Settings
from mk3s_gym.envs import (
    CORNER_FEATURES,
    TASK_FEATURES,
    TASK_SCALES,
    ActionScaling,
    Mk3sEnv,
    RewardParams,
    RewardScales,
    RewardTerms,
    decode_action,
    encode_settings,
    execute,
    observe,
    path_time_scale,
    reward_scales,
    reward_terms,
)
from mk3s_gym.metrics import SPEED_RTOL
from mk3s_gym.planner import plan
from mk3s_gym.tasks import K_MAX, K_MAX_V1, RandomTaskParams, env_task_params, random_task

CHAPTER, RANDOM = mk3s_gym.ENV_IDS[:2]  # the v0 ids (tests/test_envs_v1.py: the v1 ones)
CHAPTER_V1 = "mk3s_gym/ChapterPath-v1"
CHAPTER_WAYPOINTS = [[0.35, 0.0, 0.1], [0.41, 0.1, 0.15], [0.28, -0.1, 0.3], [0.35, 0.0, 0.35]]
INFO_KEYS = {
    "reward_terms", "settings", "executed", "metrics", "error", "task_seed",
    "reward_unpenalized", "cost", "cost_terms", "action_clipped",
}  # fmt: skip
TERM_KEYS = {"time", "contour", "saturation", "overspeed", "tube", "unsettled", "unplannable", "total"}
#: The reward terms that charge a broken constraint (each at least C).
VIOLATION_TERMS = ("saturation", "overspeed", "tube", "unplannable")
N_CF = len(CORNER_FEATURES)
MASK = CORNER_FEATURES.index("mask")

# Each env step simulates a trajectory (a few ms); keep the example counts small.
FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@functools.cache
def task_of(k: int | None) -> Task:
    """The chapter's task (None) or random task k, built once."""
    return experiment_task() if k is None else random_task(k)


@functools.cache
def scales_of(k: int | None) -> RewardScales:
    """reward_scales of task_of(k), built once."""
    return reward_scales(task_of(k))


def cost_of(task: Task, params: RewardParams = RewardParams(), scaling: ActionScaling | None = None) -> float:  # noqa: B008
    """C, what one broken constraint costs on ``task`` (with the env's action codec ``scaling``)."""
    return reward_scales(task, scaling or ActionScaling()).violation_cost(params)


def keeps_all(info: dict) -> bool:
    """The step kept constraints (5)-(7) and its setting was plannable as requested."""
    return all(info["metrics"]["satisfies"].values()) and info["error"] is None


#: Random tasks with short (1-4 cm) segments: lines too short to join very different corner speeds.
SHORT = RandomTaskParams(segment_length_m=(0.01, 0.04))


# The chapter's task and random tasks of 1..6 corners.
TASK_KEYS = st.sampled_from([None, 0, 1, 2, 3, 4, 5, 6, 7])
ACTION_ENTRY = st.floats(-1.0, 1.0, allow_nan=False, width=32)
ACTIONS = st.lists(ACTION_ENTRY, min_size=K_MAX + 3, max_size=K_MAX + 3).map(lambda a: np.array(a, np.float32))
#: Actions for any registered id: K_MAX_V1 corner entries and three poles, cut to an env by :func:`fit`.
ANY_ACTIONS = st.lists(ACTION_ENTRY, min_size=K_MAX_V1 + 3, max_size=K_MAX_V1 + 3).map(
    lambda a: np.array(a, np.float32)
)


def fit(action: np.ndarray, env: gym.Env) -> np.ndarray:
    """``action``'s first K corner entries and its last three (the poles), for an env of K corners."""
    k = env.action_space.shape[0] - 3
    return np.concatenate([action[:k], action[-3:]])


def make(env_id: str, **kw) -> gym.Env:
    return gym.make(env_id, **kw)


def no_warnings(fn, *args) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args)
    return [f"{w.category.__name__}: {w.message}" for w in caught]


def reward_bytes(r: float) -> bytes:
    return struct.pack("d", r)


def metrics_text(info: dict) -> str:
    """Exact text of info['metrics'] (float repr round-trips, so equal text = equal bits; NaN == NaN)."""
    return json.dumps(info["metrics"], sort_keys=True)


def assert_one_line(exc: pytest.ExceptionInfo, *needles: str) -> str:
    msg = str(exc.value)
    assert isinstance(exc.value, ValueError)
    assert msg and "\n" not in msg and msg.strip() == msg
    for n in needles:
        assert n in msg, (n, msg)
    return msg


# --------------------------------------------------------------------------- registration, checkers


def test_env_ids_are_registered():
    # The v0 ids keep their places (agents index them); the v1 ids follow, then RobustPath.
    assert mk3s_gym.ENV_IDS == ("mk3s_gym/ChapterPath-v0", "mk3s_gym/RandomPath-v0",
                                "mk3s_gym/ChapterPath-v1", "mk3s_gym/RandomPath-v1",
                                "mk3s_gym/RobustPath-v0")  # fmt: skip
    for env_id in mk3s_gym.ENV_IDS:
        assert env_id in gym.registry
        env = gym.make(env_id)
        assert env.unwrapped.spec.id == env_id
        env.close()


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
def test_gymnasium_env_checker_passes_without_warnings(env_id):
    from gymnasium.utils.env_checker import check_env

    env = make(env_id)
    assert no_warnings(check_env, env.unwrapped) == []


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
def test_sb3_env_checker_passes_without_warnings(env_id):
    from stable_baselines3.common.env_checker import check_env

    env = make(env_id)
    assert no_warnings(check_env, env.unwrapped) == []


# --------------------------------------------------------------------------- determinism


def run_episodes(env_id: str, seed: int, actions: list[np.ndarray]) -> list[tuple[bytes, bytes, str, bytes]]:
    """reset(seed) then one episode per action (reset() between); each (obs, reward, metrics, reset obs)."""
    env = make(env_id)
    obs0, _ = env.reset(seed=seed)
    out = []
    for i, a in enumerate(actions):
        if i:
            obs0, _ = env.reset()
        obs, r, _, _, info = env.step(fit(a, env))
        out.append((obs.tobytes(), reward_bytes(r), metrics_text(info), obs0.tobytes()))
    env.close()
    return out


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
@SLOW
@given(seed=st.integers(0, 2**31 - 1), actions=st.lists(ANY_ACTIONS, min_size=1, max_size=3))
def test_same_seed_and_actions_give_identical_results(env_id, seed, actions):
    assert run_episodes(env_id, seed, actions) == run_episodes(env_id, seed, actions)


def test_random_path_seeds_give_different_tasks():
    env = make(RANDOM)
    obs, seeds = set(), set()
    for s in range(6):
        o, info = env.reset(seed=s)
        obs.add(o.tobytes())
        seeds.add(info["task_seed"])
    assert len(obs) == 6 and len(seeds) == 6


def test_chapter_path_reset_is_the_same_task_for_any_seed():
    env = make(CHAPTER)
    first, info = env.reset(seed=0)
    assert info["task_seed"] is None
    for s in (1, 2, 12345):
        o, _ = env.reset(seed=s)
        assert o.tobytes() == first.tobytes()


# --------------------------------------------------------------------------- pickling


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
def test_pickled_env_steps_like_the_original(env_id):
    rng = np.random.default_rng(7)
    env = make(env_id).unwrapped
    a1, a2 = (rng.uniform(-1, 1, env.action_space.shape).astype(np.float32) for _ in range(2))
    env.reset(seed=3)
    before = pickle.loads(pickle.dumps(env))  # after reset, before any step
    r_orig = env.step(a1)
    after = pickle.loads(pickle.dumps(env))  # after a step (holds the last run)
    r_before = before.step(a1)
    assert r_before[0].tobytes() == r_orig[0].tobytes()
    assert reward_bytes(r_before[1]) == reward_bytes(r_orig[1])
    assert metrics_text(r_before[4]) == metrics_text(r_orig[4])
    # The unpickled-after-step env and the original carry on identically, RNG included.
    for e in (env, after):
        assert e.last is not None
    o_a, _ = after.reset()
    o_e, _ = env.reset()
    assert o_a.tobytes() == o_e.tobytes()
    s_a, s_e = after.step(a2), env.step(a2)
    assert reward_bytes(s_a[1]) == reward_bytes(s_e[1]) and metrics_text(s_a[4]) == metrics_text(s_e[4])


# --------------------------------------------------------------------------- vector envs


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
def test_sync_and_async_vector_envs_agree(env_id):
    shape = make(env_id).action_space.shape
    actions = np.stack([np.zeros(shape, np.float32), np.full(shape, 0.3, np.float32)])
    results = {}
    for mode in ("sync", "async"):
        venv = gym.make_vec(env_id, num_envs=2, vectorization_mode=mode)
        try:
            obs, _ = venv.reset(seed=[11, 12])
            assert obs.shape == (2, *venv.single_observation_space.shape)
            assert obs.dtype == np.float32
            obs, r, term, trunc, info = venv.step(actions)
            assert obs.shape == (2, *venv.single_observation_space.shape)
            assert r.shape == (2,) and np.all(np.isfinite(r))
            assert term.shape == (2,) and term.all()
            assert trunc.shape == (2,) and not trunc.any()
            assert INFO_KEYS <= set(info)
            results[mode] = (obs.tobytes(), r.tobytes())
        finally:
            venv.close()
    assert results["sync"] == results["async"]


# --------------------------------------------------------------------------- one step, info


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
@FAST
@given(seed=st.integers(0, 2**31 - 1), action=ANY_ACTIONS)
# The slowest corners at the fastest observer pole: on RandomPath-v1 a 143 s run whose filter once
# differed from the reference design's by one ulp of a denominator coefficient (summed by BLAS).
@example(seed=15459, action=np.r_[np.zeros(K_MAX_V1 + 2), 1.0].astype(np.float32))
def test_one_step_episode_and_info(env_id, seed, action):
    env = make(env_id).unwrapped
    action = fit(action, env)
    obs0, info0 = env.reset(seed=seed)
    assert set(info0) == {"task_seed"}
    obs0[:] = 7.0  # the returned observation is a copy
    obs, r, terminated, truncated, info = env.step(action)
    assert terminated is True and truncated is False
    assert isinstance(r, float) and math.isfinite(r)
    assert obs.tobytes() == observe(env.task, env.max_corners).tobytes()  # the task, unchanged by the step
    # RobustPath adds its per-draw entries to the same keys
    assert set(info) == INFO_KEYS if "Robust" not in env_id else set(info) >= INFO_KEYS
    assert info["task_seed"] == info0["task_seed"] == env.task_seed
    terms = info["reward_terms"]
    assert set(terms) == TERM_KEYS
    assert terms["total"] == r
    parts = [v for k, v in terms.items() if k != "total"]
    assert math.fsum(parts) == pytest.approx(r, rel=0, abs=1e-12 * max(1.0, abs(r)))
    requested = decode_action(action, env.task, env.scaling)
    assert info["settings"] == requested.to_dict()
    # Every step runs: metrics is always the run's dict, the Outcome holds the run.
    out = env.last
    assert out is not None and out.run is not None
    assert isinstance(info["metrics"], dict) and metrics_text(info) == json.dumps(
        out.run.metrics.to_dict(), sort_keys=True
    )
    assert out.settings == requested and info["executed"] == out.executed.to_dict()
    assert out.terms.to_dict() == terms and out.error == info["error"]
    C = cost_of(env.task, scaling=env.scaling)
    if info["error"] is None:
        assert out.executed == requested and terms["unplannable"] == 0.0
    else:
        assert isinstance(info["error"], str) and info["error"]
        assert terms["unplannable"] == -C
        assert out.executed.poles == requested.poles
        assert out.executed.corner_velocity == reachable_corner_velocity(env.task, requested.corner_velocity)
    assert out.run.corner_velocity == out.executed.corner_velocity  # the run is of the executed settings
    # Each violation term is zero exactly when its constraint holds, and at least C otherwise.
    sat = info["metrics"]["satisfies"]
    for term, ok in (("saturation", sat["acceleration"]), ("overspeed", sat["velocity"]),
                     ("tube", sat["tolerance"]), ("unplannable", info["error"] is None)):  # fmt: skip
        assert (terms[term] == 0.0) == ok, (term, terms[term], ok)
        assert ok or terms[term] <= -C


def check_rejected_step(env: Mk3sEnv, action: np.ndarray) -> dict:
    """Step a setting the planner rejects; check it ran lowered and paid exactly one C. Returns info."""
    task = env.task
    requested = decode_action(action, task, env.scaling)
    with pytest.raises(ValueError):  # the premise: the planner rejects it as requested
        plan(task.planner_input(requested.corner_velocity))
    _, r, term, trunc, info = env.step(action)
    assert term is True and trunc is False and math.isfinite(r)
    assert isinstance(info["error"], str) and info["error"]
    assert isinstance(info["metrics"], dict)
    assert info["settings"] == requested.to_dict()
    ex, req = info["executed"]["corner_velocity"], info["settings"]["corner_velocity"]
    assert len(ex) == len(req)
    assert all(0.0 < e <= q for e, q in zip(ex, req)), (ex, req)
    assert any(e < q for e, q in zip(ex, req)), (ex, req)
    assert info["executed"]["poles"] == info["settings"]["poles"]
    assert tuple(ex) == reachable_corner_velocity(task, requested.corner_velocity)
    # The executed settings are plannable; run directly they score the same run, less the one C.
    executed = Settings(tuple(ex), requested.poles)
    direct = execute(task, executed)
    assert direct.error is None and direct.executed == executed
    assert json.dumps(direct.run.metrics.to_dict(), sort_keys=True) == metrics_text(info)
    C = cost_of(task, scaling=env.scaling)
    terms = info["reward_terms"]
    assert terms["unplannable"] == -C
    assert direct.terms.unplannable == 0.0
    for k, v in direct.terms.to_dict().items():
        if k not in ("unplannable", "total"):
            assert terms[k] == v, k
    assert r == pytest.approx(direct.reward - C, rel=0, abs=1e-9)
    return info


def test_planner_rejected_setting_runs_lowered_and_pays_one_violation():
    """A 3 cm first segment cannot bring the arm from rest to a near-v_r corner speed: the planner
    rejects the setting; the step runs it with the corner speed lowered and charges -C."""
    assert not hasattr(RewardParams(), "failure_reward")
    task = {"waypoints": [[0.35, 0.0, 0.1], [0.35, 0.0, 0.13], [0.40, 0.0, 0.13]]}
    env = make(CHAPTER, task=task).unwrapped
    env.reset(seed=0)
    info = check_rejected_step(env, np.ones(K_MAX + 3, np.float32))
    assert "segment 0" in info["error"]
    assert env.last is not None and env.last.error == info["error"]
    # A slow corner on the same path is plannable: it runs as requested and pays no -C.
    _, r_slow, _, _, info_slow = env.step(-np.ones(K_MAX + 3, np.float32))
    assert info_slow["error"] is None and info_slow["executed"] == info_slow["settings"]
    assert info_slow["reward_terms"]["unplannable"] == 0.0


def rejected_corner_entries(task: Task) -> list[float] | None:
    """Corner entries (each +-1) whose speeds the planner rejects on ``task``, or None: all corners
    fast, fast/slow alternating, or one fast corner among slow ones."""
    n = len(task.corner_velocity)
    candidates = [[1.0] * n, [(-1.0) ** i for i in range(n)], [-((-1.0) ** i) for i in range(n)]]
    candidates += [[1.0 if j == i else -1.0 for j in range(n)] for i in range(n)]
    a = np.zeros(K_MAX + 3)
    for c in candidates:
        a[:n] = c
        try:
            plan(task.planner_input(decode_action(a, task).corner_velocity))
        except ValueError:
            return c
    return None


@SLOW
@given(k=st.integers(0, 10**6 - 1), poles=st.lists(ACTION_ENTRY, min_size=3, max_size=3))
def test_rejected_settings_on_random_short_segment_tasks(k, poles):
    """Random tasks with 1-4 cm segments and very different adjacent corner speeds (about 95 % of
    these tasks have such a rejected setting)."""
    env = make(RANDOM, task_params=SHORT).unwrapped
    env.reset(options={"task_seed": k})
    corners = rejected_corner_entries(env.task)
    assume(corners is not None)
    action = np.zeros(K_MAX + 3, np.float32)
    action[: len(corners)] = corners
    action[K_MAX:] = poles
    check_rejected_step(env, action)


# --------------------------------------------------------------------------- action decoding


@FAST
@given(
    k=TASK_KEYS,
    fractions=st.lists(st.floats(0.0, 1.0), min_size=K_MAX, max_size=K_MAX),
    mags=st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3),
)
def test_encode_then_decode_round_trips(k, fractions, mags):
    task = task_of(k)
    sc = ActionScaling()
    n = len(task.corner_velocity)
    lo, hi = sc.vt_fraction
    plo, phi = sc.pole_magnitude
    vt = tuple(task.planning_rated_velocity * lo * (hi / lo) ** u for u in fractions[:n])
    m = [plo * (phi / plo) ** u for u in mags]
    s = Settings(vt, Poles(-m[0], -m[1], -m[2]))
    a = encode_settings(s, task)
    assert a.dtype == np.float32 and a.shape == (K_MAX + 3,)
    assert np.all(np.abs(a) <= 1.0)
    assert np.all(a[n:K_MAX] == 0.0)  # padding
    d = decode_action(a, task)
    np.testing.assert_allclose(d.corner_velocity, vt, rtol=1e-5)
    np.testing.assert_allclose(d.poles.as_tuple(), s.poles.as_tuple(), rtol=1e-5)


@FAST
@given(k=TASK_KEYS, action=ACTIONS)
def test_decoded_settings_are_in_range_and_poles_real_negative(k, action):
    task = task_of(k)
    d = decode_action(action, task)
    assert len(d.corner_velocity) == len(task.corner_velocity)
    vp = task.planning_rated_velocity
    for v in d.corner_velocity:
        assert isinstance(v, float)
        assert 0.01 * vp * (1 - 1e-12) <= v <= vp * (1 + 1e-12)
    for p in d.poles.as_tuple():
        assert isinstance(p, float) and not isinstance(p, complex)
        assert math.isfinite(p) and p < 0.0
        assert 1.0 * (1 - 1e-12) <= -p <= 1000.0 * (1 + 1e-12)


@given(k=TASK_KEYS, a=ACTION_ENTRY, b=ACTION_ENTRY)
@FAST
def test_decoding_is_monotone_per_entry(k, a, b):
    """Raising a corner entry raises its v_t; raising a pole entry makes that pole faster (more negative)."""
    task = task_of(k)
    lo, hi = sorted((a, b))
    x, y = np.zeros(K_MAX + 3), np.zeros(K_MAX + 3)
    x[0], y[0] = lo, hi
    x[K_MAX:], y[K_MAX:] = lo, hi
    dx, dy = decode_action(x, task), decode_action(y, task)
    assert dx.corner_velocity[0] <= dy.corner_velocity[0]
    assert all(px >= py for px, py in zip(dx.poles.as_tuple(), dy.poles.as_tuple()))
    if hi - lo >= 1e-6:  # strict beyond float rounding
        assert dx.corner_velocity[0] < dy.corner_velocity[0]
        assert all(px > py for px, py in zip(dx.poles.as_tuple(), dy.poles.as_tuple()))


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
@SLOW
@given(seed=st.integers(0, 2**31 - 1), action=ANY_ACTIONS,
       padding=st.lists(ACTION_ENTRY, min_size=K_MAX_V1, max_size=K_MAX_V1))  # fmt: skip
def test_entries_past_the_corner_count_are_ignored(env_id, seed, action, padding):
    env = make(env_id).unwrapped
    env.reset(seed=seed)
    action, k = fit(action, env), env.max_corners
    n = len(env.task.corner_velocity)
    other = action.copy()
    other[n:k] = np.asarray(padding[: k - n], np.float32)
    assert decode_action(other, env.task, env.scaling) == decode_action(action, env.task, env.scaling)
    r1 = env.step(action)[1]
    r2 = env.step(other)[1]
    assert reward_bytes(r1) == reward_bytes(r2)


BAD_ENTRIES = st.one_of(
    st.floats(1.0 + 1e-4, 1e6),
    st.floats(-1e6, -1.0 - 1e-4),
    st.sampled_from([math.nan, math.inf, -math.inf]),
)


def action_entry_message(bad: float) -> str:
    return f"action entry {float(bad)!r} is outside [-1, 1]"


@FAST
@given(k=TASK_KEYS, bad=BAD_ENTRIES, where=st.integers(0, K_MAX + 2))
def test_bad_action_entry_raises_value_error_naming_it(k, bad, where):
    task = task_of(k)
    a = np.zeros(K_MAX + 3)
    a[where] = bad
    with pytest.raises(ValueError) as exc:
        decode_action(a, task)
    assert assert_one_line(exc) == action_entry_message(bad)


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS[:4])  # the Mk3sEnv ids
@pytest.mark.parametrize("bad", [math.nan, -math.inf, math.inf])
@pytest.mark.parametrize("where", [0, -1])
def test_env_step_rejects_a_non_finite_action(env_id, bad, where):
    """The message names the entry and prints it as a plain float (nan, not np.float32(nan)).
    Finite entries outside the box are clipped instead (tests/test_safety.py)."""
    env = make(env_id).unwrapped
    env.reset(seed=0)
    a = np.zeros(env.action_space.shape, np.float32)
    a[where] = bad
    with pytest.raises(ValueError) as exc:
        env.step(a)
    msg = assert_one_line(exc, f"action entry {where % a.size} is {bad!r}", "finite")
    assert "np." not in msg and "float32" not in msg
    assert env.last is None


#: Wrong action shapes for an env of K corners (K + 3 entries).
WRONG_SHAPES = {
    "short": lambda k: (k + 2,), "long": lambda k: (k + 4,), "double": lambda k: (2 * k + 6,),
    "row": lambda k: (1, k + 3), "column": lambda k: (k + 3, 1), "scalar": lambda k: (), "empty": lambda k: (0,),
}  # fmt: skip


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
@pytest.mark.parametrize("kind", list(WRONG_SHAPES))
def test_env_step_rejects_an_action_of_the_wrong_shape(env_id, kind):
    """Only action_space.shape: longer actions, which decode_action would take, are rejected too."""
    env = make(env_id).unwrapped
    env.reset(seed=0)
    k = env_task_params(env_id)[0]
    assert env.max_corners == k and env.action_space.shape == (k + 3,)
    shape = WRONG_SHAPES[kind](k)
    with pytest.raises(ValueError) as exc:
        env.step(np.zeros(shape, np.float32))
    assert_one_line(exc, f"shape {shape}", str(env.action_space.shape))
    assert env.last is None


def test_env_step_shape_check_follows_max_corners():
    """With max_corners = 3 the chapter's (2-corner) task takes shape (6,) only; the default
    K_MAX + 3 = 9 entries, which decode_action accepts for this task, are refused."""
    env = make(CHAPTER, max_corners=3).unwrapped
    env.reset(seed=0)
    decode_action(np.zeros(K_MAX + 3), env.task)  # the decoder alone takes it
    with pytest.raises(ValueError) as exc:
        env.step(np.zeros(K_MAX + 3, np.float32))
    assert_one_line(exc, f"({K_MAX + 3},)", "(6,)")
    # The right shape as a list or as float64 steps as the float32 array does.
    r32 = env.step(np.full(6, 0.25, np.float32))[1]
    assert reward_bytes(env.step([0.25] * 6)[1]) == reward_bytes(r32)
    assert reward_bytes(env.step(np.full(6, 0.25))[1]) == reward_bytes(r32)


def test_too_short_action_raises():
    task = task_of(None)
    with pytest.raises(ValueError) as exc:
        decode_action(np.zeros(len(task.corner_velocity) + 2), task)
    assert_one_line(exc, "shape")
    with pytest.raises(ValueError):
        decode_action(np.zeros((3, K_MAX + 3)), task)


def test_encode_rejects_settings_outside_the_action_range():
    task = task_of(None)
    vp = task.planning_rated_velocity
    with pytest.raises(ValueError) as exc:
        encode_settings(Settings((0.001 * vp, 0.5 * vp), task.poles), task)
    assert_one_line(exc, "corner_velocity[0]")
    with pytest.raises(ValueError) as exc:
        encode_settings(Settings(task.corner_velocity, Poles(-60.0, -60.0, -5000.0)), task)
    assert_one_line(exc, "gamma", "-5000")
    with pytest.raises(ValueError):
        encode_settings(Settings((0.5 * vp,), task.poles), task)  # one velocity for two corners


def test_chapter_and_analytic_settings_encode_well_inside_the_box():
    task = task_of(None)
    chapter = Settings((0.02, 0.02), Poles(-60.0, -60.0, -200.0))
    assert chapter.corner_velocity == task.corner_velocity and chapter.poles == task.poles
    analytic, _ = analytic_settings(task)
    for s in (chapter, analytic):
        a = encode_settings(s, task)
        assert np.all(np.abs(a) < 0.95), a
        d = decode_action(a, task)
        np.testing.assert_allclose(d.corner_velocity, s.corner_velocity, rtol=1e-5)
        np.testing.assert_allclose(d.poles.as_tuple(), s.poles.as_tuple(), rtol=1e-5)


# --------------------------------------------------------------------------- reward ordering

METRIC = dict(
    e=st.floats(0.0, 3.0),  # contour error / rho
    s=st.floats(0.0, 1.0),  # saturated fraction
    u=st.floats(0.0, 2.0),  # max speed / v_r
)


def horizon_of(k: int | None) -> float:
    return 4.0 * path_time_scale(task_of(k))


def terms_of(
    k: int | None, c: float, e: float, s: float, u: float, h: float | None = None, unplannable: bool = False
) -> RewardTerms:
    """reward_terms on task_of(k) with the contour error and speed given relative to rho and v_r."""
    task = task_of(k)
    h = horizon_of(k) if h is None else h
    return reward_terms(
        c, e * task.tolerance, s, u * task.rated_velocity, h, task, scales=scales_of(k), unplannable=unplannable
    )


def R(k: int | None, c: float, e: float, s: float, u: float, h: float | None = None) -> float:
    """Total reward (see terms_of)."""
    return terms_of(k, c, e, s, u, h).total


def C_of(k: int | None) -> float:
    return scales_of(k).violation_cost(RewardParams())


@pytest.mark.parametrize("k", [None, 0, 3])
def test_reward_scales(k):
    """t_ref = length / v_r; slowest_s is the horizon of the slowest action (every corner entry -1,
    any poles); C = violation_penalty + unsettled_penalty + contour_weight + slowest_s / t_ref (what a
    run keeping every constraint can lose at most); scales=None is reward_scales(task)."""
    task = task_of(k)
    sc = reward_scales(task)
    assert sc == scales_of(k)
    assert sc.t_ref_s == path_time_scale(task) > 0.0
    for poles in (-1.0, 0.3):
        a = np.full(K_MAX + 3, poles)
        a[:K_MAX] = -1.0
        out = execute(task, decode_action(a, task))
        assert out.error is None and float(out.run.t[-1]) == sc.slowest_s
        assert out.terms.time >= -sc.slowest_s / sc.t_ref_s
    for prm in (RewardParams(), RewardParams(violation_penalty=3.0, unsettled_penalty=2.0, contour_weight=0.5)):
        expected = prm.violation_penalty + prm.unsettled_penalty + prm.contour_weight + sc.slowest_s / sc.t_ref_s
        assert sc.violation_cost(prm) == pytest.approx(expected, rel=1e-15)
    args = (0.5 * sc.t_ref_s, 2.0 * task.tolerance, 0.1, 1.5 * task.rated_velocity, sc.slowest_s, task)
    assert reward_terms(*args) == reward_terms(*args, scales=sc)


@FAST
@given(k=TASK_KEYS, c=st.floats(0.0, 1.0), gap=st.floats(1e-6, 1.0), **METRIC)
def test_reward_strictly_decreases_with_cycle_time(k, c, gap, e, s, u):
    h = horizon_of(k)
    c1 = c * h
    c2 = c1 + gap * h
    assert R(k, c1, e, s, u) > R(k, c2, e, s, u)


@FAST
@given(
    k=TASK_KEYS, c=st.floats(0.0, 1.0), e=st.floats(0.0, 3.0), gap=st.floats(1e-6, 2.0), s=METRIC["s"], u=METRIC["u"]
)
def test_reward_strictly_decreases_with_contour_error(k, c, e, gap, s, u):
    c = c * horizon_of(k)
    assert R(k, c, e, s, u) > R(k, c, e + gap, s, u)


@FAST
@given(k=TASK_KEYS, c=st.floats(0.0, 1.0), below=st.floats(0.0, 1.0), above=st.floats(1e-9, 2.0))
def test_reward_drops_across_the_tube(k, c, below, above):
    """Any error inside the tube (e <= rho) beats any error outside it, by more than C."""
    c = c * horizon_of(k)
    inside, outside = R(k, c, below, 0.0, 0.5), R(k, c, 1.0 + above, 0.0, 0.5)
    assert inside - outside >= C_of(k) * (1 - 1e-12)
    assert terms_of(k, c, 1.0, 0.0, 0.5).tube == 0.0  # e == rho exactly is inside
    t = terms_of(k, c, 1.0 + above, 0.0, 0.5)
    assert t.tube == pytest.approx(-(C_of(k) + above), rel=1e-9)


@FAST
@given(k=TASK_KEYS, c=st.floats(0.0, 1.0), s1=st.floats(0.0, 1.0), s2=st.floats(0.0, 1.0), e=METRIC["e"], u=METRIC["u"])
def test_reward_does_not_increase_with_saturation(k, c, s1, s2, e, u):
    c = c * horizon_of(k)
    lo, hi = sorted((s1, s2))
    assert R(k, c, e, lo, u) >= R(k, c, e, hi, u)
    if lo == 0.0 < hi:
        assert R(k, c, e, lo, u) - R(k, c, e, hi, u) >= C_of(k) * (1 - 1e-12)  # > C but for rounding at tiny s
        assert terms_of(k, c, e, hi, u).saturation == -(C_of(k) + 10.0 * hi)


@FAST
@given(k=TASK_KEYS, c=st.floats(0.0, 1.0), u1=st.floats(0.0, 3.0), u2=st.floats(0.0, 3.0), e=METRIC["e"], s=METRIC["s"])
def test_reward_does_not_increase_with_speed(k, c, u1, u2, e, s):
    c = c * horizon_of(k)
    lo, hi = sorted((u1, u2))
    assert R(k, c, e, s, lo) >= R(k, c, e, s, hi)
    if lo <= 1.0 and hi > 1.0 + 2 * SPEED_RTOL:
        assert R(k, c, e, s, lo) - R(k, c, e, s, hi) > C_of(k)
        assert terms_of(k, c, e, s, hi).overspeed == pytest.approx(-(C_of(k) + 10.0 * (hi - 1.0)), rel=1e-9)


@FAST
@given(k=TASK_KEYS, c=st.floats(0.0, 1.0), settled=st.booleans(), **METRIC)
def test_unplannable_costs_exactly_c_and_nothing_else(k, c, settled, e, s, u):
    h = horizon_of(k)
    cyc = c * h if settled else math.inf
    plain, charged = terms_of(k, cyc, e, s, u, h), terms_of(k, cyc, e, s, u, h, unplannable=True)
    assert plain.unplannable == 0.0 and charged.unplannable == -C_of(k)
    d_plain, d_charged = plain.to_dict(), charged.to_dict()
    for key in TERM_KEYS - {"unplannable", "total"}:
        assert d_plain[key] == d_charged[key], key
    assert charged.total == pytest.approx(plain.total - C_of(k), rel=0, abs=1e-9)


BROKEN = st.sets(st.sampled_from(VIOLATION_TERMS), min_size=1)


@FAST
@given(
    k=TASK_KEYS,
    broken=BROKEN,
    c_good=st.floats(0.0, 1.0),
    h_good=st.floats(0.0, 1.0),
    e_good=st.floats(0.0, 1.0),
    u_good=st.floats(0.0, 1.0),
    c_bad=st.floats(0.0, 1.0),
    bad_settles=st.booleans(),
    e_bad=st.floats(0.0, 1.0),
    u_bad=st.floats(0.0, 1.0),
    s_bad=st.floats(0.0, 1.0, exclude_min=True),
    over=st.floats(0.0, 10.0),
    out=st.floats(0.0, 10.0),
)
def test_any_broken_constraint_scores_below_any_kept_run_formula(
    k, broken, c_good, h_good, e_good, u_good, c_bad, bad_settles, e_bad, u_bad, s_bad, over, out
):
    """The formula: with both runs within the slowest setting's horizon (as every run of the
    action space is), a settled run keeping (5)-(7) beats a run breaking any of them (or
    unplannable), whatever the two cycle times, errors and violation sizes."""
    slowest = scales_of(k).slowest_s
    cg = c_good * slowest
    good = terms_of(k, cg, e_good, 0.0, u_good, cg + h_good * (slowest - cg))
    cb = c_bad * slowest
    bad = terms_of(
        k,
        cb if bad_settles else math.inf,
        1.0 + 1e-9 + out if "tube" in broken else e_bad,
        s_bad if "saturation" in broken else 0.0,
        1.0 + 2 * SPEED_RTOL + over if "overspeed" in broken else u_bad,
        cb,
        unplannable="unplannable" in broken,
    )
    assert all(getattr(good, t) == 0.0 for t in VIOLATION_TERMS)
    for t in VIOLATION_TERMS:
        assert (getattr(bad, t) <= -C_of(k)) if t in broken else getattr(bad, t) == 0.0
    assert bad.total < good.total


@FAST
@given(
    k=TASK_KEYS,
    broken=BROKEN,
    h_good=st.floats(0.0, 1.0),
    e_good=st.floats(0.0, 1.0),
    c_bad=st.floats(0.0, 1.0),
    s_bad=st.floats(0.0, 1.0, exclude_min=True),
)
def test_a_kept_run_that_never_settles_beats_a_broken_run_of_a_fifth_of_t_ref(k, broken, h_good, e_good, c_bad, s_bad):
    """A never-settling run pays P_settle = -10 on top of its (worst) time term; it still beats a
    broken run whose cycle time is at least contour_weight t_ref (every real run takes longer:
    the end-effector crosses the path at about v_r at most, or pays the overspeed term)."""
    sc, prm = scales_of(k), RewardParams()
    t_min = prm.contour_weight * sc.t_ref_s * (1 + 1e-9)
    never = terms_of(k, math.inf, e_good, 0.0, 1.0, h_good * sc.slowest_s)
    cb = t_min + c_bad * (sc.slowest_s - t_min)
    bad = terms_of(
        k, cb, 1.0 + 1e-9 if "tube" in broken else e_good, s_bad if "saturation" in broken else 0.0,
        1.0 + 2 * SPEED_RTOL if "overspeed" in broken else 1.0, cb, unplannable="unplannable" in broken,
    )  # fmt: skip
    assert never.unsettled == -prm.unsettled_penalty
    assert bad.total < never.total


TAME = st.tuples(
    st.lists(st.floats(-1.0, -0.25, width=32), min_size=K_MAX, max_size=K_MAX),
    st.lists(st.floats(-0.5, 0.25, width=32), min_size=3, max_size=3),
).map(lambda t: np.array(t[0] + t[1], np.float32))


def step_and_check_terms(env: Mk3sEnv, action: np.ndarray, sc: RewardScales) -> tuple[bool, float]:
    """Step; check the time term is within the slowest horizon and each violation term is 0 or <= -C.
    Returns (kept every constraint, reward)."""
    _, r, _, _, info = env.step(action)
    terms = info["reward_terms"]
    assert env.last is not None and float(env.last.run.t[-1]) <= sc.slowest_s
    assert terms["time"] >= -sc.slowest_s / sc.t_ref_s
    ok = keeps_all(info)
    C = sc.violation_cost(env.reward_params)
    charged = [terms[t] for t in VIOLATION_TERMS if terms[t] != 0.0]
    assert bool(charged) != ok and all(x <= -C for x in charged)
    return ok, r


@settings(FAST, max_examples=60)  # about half the pairs are one kept, one broken run
@given(k=st.integers(0, 10**6 - 1), short=st.booleans(), a1=st.one_of(TAME, ACTIONS), a2=ACTIONS)
def test_any_run_keeping_the_constraints_beats_any_run_breaking_one(k, short, a1, a2):
    """Simulated runs on random tasks (short-segment ones too, where settings get rejected): if one
    run keeps (5)-(7) and was plannable, and the other breaks a constraint or was not, the first
    scores higher."""
    env = make(RANDOM, task_params=SHORT if short else RandomTaskParams()).unwrapped
    env.reset(options={"task_seed": k})
    sc = reward_scales(env.task)
    (ok1, r1), (ok2, r2) = (step_and_check_terms(env, a, sc) for a in (a1, a2))
    if ok1 and not ok2:
        assert r1 > r2
    if ok2 and not ok1:
        assert r2 > r1


@pytest.mark.parametrize("k", [None, 0, 1, 2, 3])
def test_slow_kept_runs_beat_the_fastest_broken_one(k):
    """Non-vacuous instances of the property: the slowest setting and a moderate one keep every
    constraint; all corners at the top speed with fast poles breaks some; both kept runs score higher."""
    env = make(CHAPTER).unwrapped if k is None else make(RANDOM).unwrapped
    env.reset(options=None if k is None else {"task_seed": k})
    assert env.task.waypoints.tobytes() == task_of(k).waypoints.tobytes()
    sc = reward_scales(env.task)
    slowest, moderate = np.r_[np.full(K_MAX, -1.0), np.full(3, -0.1)], np.r_[np.full(K_MAX, -0.6), np.full(3, -0.1)]
    ok_bad, r_bad = step_and_check_terms(env, np.ones(K_MAX + 3, np.float32), sc)
    assert not ok_bad
    for a in (slowest, moderate):
        ok, r = step_and_check_terms(env, a.astype(np.float32), sc)
        assert ok and r > r_bad


@FAST
@given(k=TASK_KEYS, c=st.floats(0.0, 1.0), h=st.floats(0.5, 20.0), **METRIC)
def test_never_settled_scores_below_any_settled_run(k, c, h, e, s, u):
    h = h * path_time_scale(task_of(k))
    settled = terms_of(k, c * h, e, s, u, h)
    never = terms_of(k, math.inf, e, s, u, h)
    assert math.isfinite(never.total)
    assert never.total < settled.total
    assert never.unsettled < 0.0 == settled.unsettled
    assert never.time == pytest.approx(-h / path_time_scale(task_of(k)))


# --------------------------------------------------------------------------- observation


def check_observation(obs: np.ndarray, task: Task, space: gym.spaces.Box, max_corners: int = K_MAX) -> None:
    assert obs.shape == space.shape and obs.dtype == np.float32
    assert space.contains(obs)
    assert np.all(np.isfinite(obs))
    n = len(task.waypoints) - 2
    block = obs[: max_corners * N_CF].reshape(max_corners, N_CF)
    assert np.all(block[:n, MASK] == 1.0)
    assert np.all(block[n:] == 0.0)  # padding: every feature zero, mask 0
    glob = obs[max_corners * N_CF :]
    assert glob.shape == (len(TASK_FEATURES),)
    i = TASK_FEATURES.index
    assert glob[i("corner_fraction")] == pytest.approx(n / max_corners)
    assert glob[i("rated_velocity_mps")] * TASK_SCALES[i("rated_velocity_mps")] == pytest.approx(
        task.rated_velocity, rel=1e-6
    )
    assert glob[i("tolerance_m")] * TASK_SCALES[i("tolerance_m")] == pytest.approx(task.tolerance, rel=1e-6)


def test_chapter_observation_layout():
    env = make(CHAPTER)
    obs, _ = env.reset(seed=0)
    check_observation(obs, env.unwrapped.task, env.observation_space)
    assert env.observation_space.shape == (N_CF * K_MAX + len(TASK_FEATURES),)


@SLOW
@given(task_seed=st.integers(0, 10**6 - 1))
def test_random_observation_layout(task_seed):
    env = make(RANDOM)
    obs, info = env.reset(seed=0, options={"task_seed": task_seed})
    check_observation(obs, env.unwrapped.task, env.observation_space)


@pytest.mark.parametrize("k", [None, 0, 1])
def test_observation_does_not_carry_the_analytic_settings(k):
    """Neither the analytic v_t / poles (in SI, in the feature scales or in the pole range's
    scales) nor their encoded action appear among the observation's entries."""
    task = task_of(k)
    obs = observe(task).astype(float)
    s, _ = analytic_settings(task)
    vt = np.asarray(s.corner_velocity)
    mags = -np.asarray(s.poles.as_tuple())
    candidates = np.concatenate(
        [vt, vt / 0.1, vt / task.rated_velocity, vt / task.planning_rated_velocity, mags, mags / 10, mags / 100,
         mags / 1000, encode_settings(s, task)[np.r_[: len(vt), K_MAX : K_MAX + 3]].astype(float)]
    )  # fmt: skip
    candidates = candidates[candidates != 0.0]
    hits = np.isclose(obs[:, None], candidates[None, :], rtol=1e-5, atol=0.0)
    assert not hits.any(), (np.argwhere(hits), candidates)


def test_max_corners_sizes_the_spaces():
    env = make(CHAPTER, max_corners=3)
    assert env.action_space.shape == (3 + 3,)
    assert env.observation_space.shape == (3 * N_CF + len(TASK_FEATURES),)
    obs, _ = env.reset(seed=0)
    check_observation(obs, env.unwrapped.task, env.observation_space, max_corners=3)
    _, r, term, _, info = env.step(np.zeros(6, np.float32))
    assert term and math.isfinite(r) and len(info["settings"]["corner_velocity"]) == 2


# --------------------------------------------------------------------------- task argument


def test_task_file_path_and_mapping(tmp_path: Path):
    data = {"waypoints": [[0.35, 0.0, 0.1], [0.41, 0.1, 0.15], [0.30, 0.0, 0.3]], "rated_velocity": 0.1}
    p = tmp_path / "task.yaml"
    p.write_text(yaml.safe_dump(data), encoding="utf-8")
    for task in (p, str(p), data):
        env = make(CHAPTER, task=task)
        t = env.unwrapped.task
        np.testing.assert_array_equal(t.waypoints, data["waypoints"])
        assert t.rated_velocity == 0.1 and len(t.corner_velocity) == 1
        obs, _ = env.reset(seed=0)
        check_observation(obs, t, env.observation_space)
        _, r, term, _, info = env.step(np.zeros(K_MAX + 3, np.float32))
        assert term and math.isfinite(r) and len(info["settings"]["corner_velocity"]) == 1
    a = make(CHAPTER, task=p).reset(seed=0)[0]
    b = make(CHAPTER, task=data).reset(seed=0)[0]
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != make(CHAPTER).reset(seed=0)[0].tobytes()


BAD_TASKS = [
    # (id, task mapping, max_corners, substrings the message must contain)
    ("unknown-key", {"waypoints": CHAPTER_WAYPOINTS, "speed": 0.1}, K_MAX, ["speed"]),
    ("positive-pole", {"waypoints": CHAPTER_WAYPOINTS, "poles": {"mu1": 60}}, K_MAX, ["mu1", "60"]),
    (
        "unreachable-waypoint",
        {"waypoints": [[0.35, 0.0, 0.1], [2.0, 0.0, 0.1], [0.3, 0.0, 0.3]]},
        K_MAX,
        ["unreachable", "(2, 0, 0.1)"],
    ),
    ("too-many-corners", {"waypoints": CHAPTER_WAYPOINTS}, 1, ["2 corners", "max_corners"]),
    (
        "repeated-waypoint",
        {"waypoints": [CHAPTER_WAYPOINTS[0], CHAPTER_WAYPOINTS[0], CHAPTER_WAYPOINTS[2]]},
        K_MAX,
        ["waypoints 0 and 1 repeat", "remove one"],
    ),
]


@pytest.mark.parametrize("as_file", [False, True], ids=["mapping", "file"])
@pytest.mark.parametrize("data, max_corners, needles", [pytest.param(d, m, n, id=i) for i, d, m, n in BAD_TASKS])
def test_bad_task_raises_one_line_value_error(tmp_path, as_file, data, max_corners, needles):
    task = data
    if as_file:
        task = tmp_path / "bad.yaml"
        task.write_text(yaml.safe_dump(data), encoding="utf-8")
    with pytest.raises(ValueError) as exc:
        make(CHAPTER, task=task, max_corners=max_corners)
    assert_one_line(exc, *needles)
    if as_file and isinstance(exc.value, ConfigError):
        assert str(task) in str(exc.value)


UNREACHABLE = [2.0, 0.0, 0.1]
UNREACHABLE_PATHS = {
    "first": [UNREACHABLE, [0.35, 0.0, 0.1], [0.3, 0.0, 0.3]],
    "interior": [[0.35, 0.0, 0.1], UNREACHABLE, [0.3, 0.0, 0.3]],
    "last": [[0.35, 0.0, 0.1], [0.3, 0.0, 0.3], UNREACHABLE],
}


@pytest.mark.parametrize("source", ["mapping", "task", "str", "path"])
@pytest.mark.parametrize("where", list(UNREACHABLE_PATHS))
def test_unreachable_waypoint_error_names_the_task_source(tmp_path, source, where):
    """'<file path>: point (2, 0, 0.1) m is unreachable ...'; 'task: ...' for a mapping or a Task."""
    data = {"waypoints": UNREACHABLE_PATHS[where]}
    p = tmp_path / "unreachable.yaml"
    p.write_text(yaml.safe_dump(data), encoding="utf-8")
    task = {"mapping": data, "task": parse_task(data, "task"), "str": str(p), "path": p}[source]
    prefix = str(p) if source in ("str", "path") else "task"
    with pytest.raises(ValueError) as exc:
        make(CHAPTER, task=task)
    msg = assert_one_line(exc, "unreachable", "(2, 0, 0.1)")
    assert msg.startswith(f"{prefix}: point (2, 0, 0.1) m is unreachable"), msg
    assert msg.count(prefix) == 1


def test_bad_task_file_not_found(tmp_path):
    p = tmp_path / "missing.yaml"
    with pytest.raises(ValueError) as exc:
        make(CHAPTER, task=p)
    assert_one_line(exc, str(p))


@pytest.mark.parametrize("kw", [{"vt_fraction": (0.0, 1.0)}, {"vt_fraction": (0.01, 3.0)}, {"vt_fraction": (1.0, 0.01)},
                                {"vt_fraction": (0.01,)}, {"pole_magnitude": (-1.0, 10.0)},
                                {"pole_magnitude": (1.0, math.inf)}, {"pole_magnitude": ("1", 10.0)}])  # fmt: skip
def test_action_scaling_rejects_a_bad_range(kw):
    with pytest.raises(ValueError) as exc:
        ActionScaling(**kw)
    assert_one_line(exc, next(iter(kw)), "0 < low < high")


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(RewardParams)])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -1.0, True, "1"])
def test_reward_params_reject_a_weight_that_is_not_finite_and_non_negative(name, bad):
    with pytest.raises(ValueError) as exc:
        RewardParams(**{name: bad})
    assert_one_line(exc, name, "finite number >= 0")


def test_robust_margins_must_be_a_bool():
    with pytest.raises(ValueError) as exc:
        make("mk3s_gym/RobustPath-v0", robust_margins="no")
    assert_one_line(exc, "robust_margins", "'no'")


def test_a_slow_task_without_corner_velocity_is_taken():
    # The defaults' placeholder corner speed is not the user's: a task slower than it still loads.
    env = make(CHAPTER_V1, task={"waypoints": CHAPTER_WAYPOINTS, "rated_velocity": 0.015})
    vt = env.unwrapped.task.corner_velocity
    assert all(0.0 < v < 0.015 for v in vt)
    env.reset(seed=0)
    assert np.isfinite(env.step(np.zeros(env.action_space.shape, np.float32))[1])
    with pytest.raises(ValueError, match="exceeds rated_velocity"):  # a given one is still checked
        make(CHAPTER_V1, task={"waypoints": CHAPTER_WAYPOINTS, "rated_velocity": 0.015, "corner_velocity": 0.02})


@pytest.mark.parametrize(
    "bad", [np.array([None]), np.zeros(1, complex), np.array(["0.1"])], ids=["none", "complex", "text"]
)
def test_env_step_rejects_an_action_that_is_not_real_numbers(bad):
    env = make(CHAPTER_V1)
    env.reset(seed=0)
    a = np.resize(bad, env.action_space.shape)
    with pytest.raises(ValueError) as exc:
        env.step(a)
    assert_one_line(exc, "real numbers", str(a.dtype))


def test_vector_env_error_names_the_sub_env():
    venv = gym.make_vec(CHAPTER_V1, num_envs=3, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    a = np.zeros(venv.action_space.shape, np.float32)
    a[1, 2] = np.nan
    with pytest.raises(ValueError) as exc:
        venv.step(a)
    assert_one_line(exc, "sub-env 1", "entry 2 is nan")


def test_random_path_rejects_a_task():
    with pytest.raises(ValueError) as exc:
        make(RANDOM, task={"waypoints": CHAPTER_WAYPOINTS})
    assert_one_line(exc, "ChapterPath")


@pytest.mark.parametrize("kw", [{"render_mode": "human"}, {"task_seeds": (5, 5)}, {"task_seeds": (-1, 3)},
                                {"task_seeds": (3,)}, {"task_seeds": (0, 2**70)}, {"max_corners": 0},
                                {"max_corners": True}, {"task": 3.5}, {"legacy_margins": "no"},
                                {"reward": {"contour_weight": 1.0}}, {"scaling": (0.01, 1.0)}])  # fmt: skip
def test_bad_constructor_arguments_raise(kw):
    # Mk3sEnv itself: gym.make would wrap render_mode="human" in HumanRendering before the env sees it.
    with pytest.raises(ValueError) as exc:
        Mk3sEnv(random_tasks="task_seeds" in kw, **kw)
    assert_one_line(exc, str(next(iter(kw.values()))))


@pytest.mark.parametrize("flag", ["no", "", 1, None, [True]], ids=repr)
def test_boolean_arguments_take_booleans_only(flag):
    # A truthy string must not turn ChapterPath into a random-task env, nor a wrapper penalise.
    from mk3s_gym.safety import SafetyStepWrapper

    with pytest.raises(ValueError) as exc:
        Mk3sEnv(random_tasks=flag)
    assert_one_line(exc, "random_tasks", repr(flag), "True or False")
    with pytest.raises(ValueError) as exc:
        SafetyStepWrapper(make(CHAPTER_V1), penalized=flag)
    assert_one_line(exc, "penalized", repr(flag), "True or False")
    assert Mk3sEnv(random_tasks=np.bool_(True)).random_tasks is True


def test_python_built_task_mappings_and_numpy_numbers_are_taken():
    as_yaml = {"waypoints": CHAPTER_WAYPOINTS, "tolerance": 0.002, "servo": {"kp": [15.0, 14.0, 13.0]}}
    built = {"waypoints": np.array(CHAPTER_WAYPOINTS), "tolerance": np.float32(0.002),
             "servo": {"kp": (np.float64(15.0), 14, np.int64(13))}}  # fmt: skip
    tuples = {**as_yaml, "waypoints": tuple(tuple(w) for w in CHAPTER_WAYPOINTS)}
    want = make(CHAPTER_V1, task=as_yaml).unwrapped.task
    for task in (built, tuples):
        got = make(CHAPTER_V1, task=task).unwrapped.task
        assert got.waypoints.tobytes() == want.waypoints.tobytes() and got.servo.kp == want.servo.kp
        assert got.tolerance == float(np.float32(0.002)) if task is built else got == want
    w = RewardParams(contour_weight=np.float32(0.25), tube_weight=np.int64(2))
    assert w.contour_weight == 0.25 and type(w.contour_weight) is float and type(w.tube_weight) is float
    with pytest.raises(ValueError, match="finite number"):
        RewardParams(contour_weight=np.float32("nan"))


def test_tasks_compare_by_value():
    V1 = env_task_params("mk3s_gym/RandomPath-v1")[1]
    a, b = random_task(5, V1), random_task(5, V1)
    assert a is not b and a == b and not (a != b)
    assert a != random_task(6, V1)
    assert a != dataclasses.replace(a, waypoints=a.waypoints + 1e-9)
    assert a != dataclasses.replace(a, tolerance=2 * a.tolerance) and a != "a task"


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
def test_unknown_reset_option_raises(env_id):
    env = make(env_id)
    with pytest.raises(ValueError) as exc:
        env.reset(seed=0, options={"task_sed": 3})
    assert_one_line(exc, "task_sed")


def test_task_seed_option_is_random_path_only():
    with pytest.raises(ValueError) as exc:
        make(CHAPTER).reset(options={"task_seed": 3})
    assert_one_line(exc, "task_seed")


@pytest.mark.parametrize(
    "k", [True, False, np.bool_(True), 3.0, np.float64(3.0), 1e3, "3", -1, np.int64(-2), [3], 2**63], ids=repr
)
def test_bad_task_seed_option_raises(k):
    env = make(RANDOM).unwrapped
    obs, info = env.reset(seed=0, options={"task_seed": 5})
    with pytest.raises(ValueError) as exc:
        env.reset(options={"task_seed": k})
    assert_one_line(exc, "task_seed", repr(k), "an integer in [0, 9223372036854775807]")
    # The env keeps its task.
    assert env.task_seed == info["task_seed"] == 5
    assert observe(env.task).tobytes() == obs.tobytes()


@pytest.mark.parametrize("k", [0, 7, np.int64(7), np.uint16(7), 10**6 + 3], ids=repr)
def test_integer_task_seed_options_are_accepted(k):
    """Any non-negative integer, numpy integers included (even outside task_seeds)."""
    env = make(RANDOM, task_seeds=(10, 20))
    obs, info = env.reset(options={"task_seed": k})
    assert info["task_seed"] == int(k) and type(info["task_seed"]) is int
    assert obs.tobytes() == observe(task_of(int(k)) if int(k) < 8 else random_task(int(k))).tobytes()


# --------------------------------------------------------------------------- rendering


@pytest.mark.parametrize("env_id", mk3s_gym.ENV_IDS)
def test_rgb_array_frames(env_id):
    env = make(env_id, render_mode="rgb_array")
    env.reset(seed=1)
    before = env.render()
    env.step(np.zeros(env.action_space.shape, np.float32))
    after = env.render()
    for f in (before, after):
        assert isinstance(f, np.ndarray) and f.dtype == np.uint8
        assert f.ndim == 3 and f.shape[2] == 3 and f.shape[0] > 0 and f.shape[1] > 0
    assert before.shape == after.shape
    assert not np.array_equal(before, after)
    env.reset(seed=1)
    assert np.array_equal(env.render(), before)  # reset forgets the run


def test_no_render_mode_renders_nothing():
    env = make(CHAPTER).unwrapped
    env.reset(seed=0)
    assert env.render() is None


# --------------------------------------------------------------------------- RandomPath tasks


@SLOW
@given(k=st.integers(0, 10**6 - 1))
def test_task_seed_option_gives_random_task_k(k):
    env = make(RANDOM)
    obs, info = env.reset(seed=0, options={"task_seed": k})
    ref = random_task(k)
    assert info["task_seed"] == k
    np.testing.assert_array_equal(env.unwrapped.task.waypoints, ref.waypoints)
    assert env.unwrapped.task.rated_velocity == ref.rated_velocity
    assert obs.tobytes() == observe(ref).tobytes()
    _, _, _, _, step_info = env.step(np.zeros(K_MAX + 3, np.float32))
    assert step_info["task_seed"] == k


def test_task_seeds_range_is_honoured():
    env = make(RANDOM, task_seeds=(10, 12))
    refs = {k: random_task(k).waypoints for k in (10, 11)}
    seen = set()
    for s in range(16):
        _, info = env.reset(seed=s)
        k = info["task_seed"]
        assert k in refs
        np.testing.assert_array_equal(env.unwrapped.task.waypoints, refs[k])
        seen.add(k)
    assert seen == {10, 11}
    # Unseeded resets continue the generator and stay in the range.
    for _ in range(4):
        assert env.reset()[1]["task_seed"] in refs
