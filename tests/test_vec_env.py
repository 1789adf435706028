"""agents/vec_env.py: the SB3 VecEnv adapter over the native vector env (and VecArcPrior over it)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

import gymnasium as gym  # noqa: E402
from mk3s_gym.agents import train as tr  # noqa: E402
from mk3s_gym.agents.common import ArcPriorWrapper, VecArcPrior  # noqa: E402
from mk3s_gym.agents.config import load_agents, resolve  # noqa: E402
from mk3s_gym.agents.vec_env import VectorEnvAdapter, make_native_vec_env  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402
from stable_baselines3.common.monitor import Monitor  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecCheckNan  # noqa: E402

import mk3s_gym  # noqa: E402,F401  (registers the env ids)
from mk3s_gym.envs import Mk3sEnv, Mk3sVectorEnv  # noqa: E402
from mk3s_gym.tasks import TRAIN_TASK_SEEDS  # noqa: E402

CHAPTER, RANDOM = "mk3s_gym/ChapterPath-v0", "mk3s_gym/RandomPath-v0"
KW = {RANDOM: {"task_seeds": TRAIN_TASK_SEEDS}, CHAPTER: {}}


def native(env_id: str, n: int, seed: int, prior: bool = False):
    env = make_native_vec_env(env_id, n, seed, KW[env_id])
    return VecArcPrior(env) if prior else env


def dummy(env_id: str, n: int, seed: int, prior: bool = False):
    return make_vec_env(env_id, n_envs=n, seed=seed, env_kwargs=KW[env_id],
                        wrapper_class=ArcPriorWrapper if prior else None)  # fmt: skip


def actions(rng: np.random.Generator, n: int, spread: float = 0.4) -> np.ndarray:
    return rng.uniform(-spread, spread, (n, 9)).astype(np.float32)


def test_the_adapter_speaks_sb3s_vec_env_api() -> None:
    n = 3
    venv = gym.make_vec(RANDOM, num_envs=n, vectorization_mode="vector_entry_point")
    assert isinstance(venv, Mk3sVectorEnv)
    env = VectorEnvAdapter(venv)
    assert env.num_envs == n and env.observation_space == venv.single_observation_space
    assert env.action_space == venv.single_action_space and env.render_mode is None
    env.seed(5)
    obs = env.reset()
    assert obs.shape == (n, *env.observation_space.shape) and obs.dtype == np.float32
    assert all(obs[i] in env.observation_space for i in range(n))
    assert [r["task_seed"] for r in env.reset_infos] == [e.task_seed for e in venv.envs]
    first_tasks = [r["task_seed"] for r in env.reset_infos]
    checked = VecCheckNan(env, raise_exception=True)  # SB3's check of every observation and action
    rng = np.random.default_rng(0)
    for _ in range(2):
        a = actions(rng, n)
        new_obs, rewards, dones, infos = checked.step(a)
        assert rewards.shape == (n,) and rewards.dtype == np.float32 and np.all(np.isfinite(rewards))
        assert dones.dtype == np.bool_ and dones.all()  # every episode is one step
        assert isinstance(infos, list) and len(infos) == n
        for i, info in enumerate(infos):
            assert info["TimeLimit.truncated"] is False
            assert info["terminal_observation"] in env.observation_space
            # the stepped run's scalars, as numpy scalars: the dict stays small
            assert set(info) == {
                "terminal_observation",
                "TimeLimit.truncated",
                "reward",
                "cycle_time_s",
                "max_contour_error_m",
                "saturated_fraction",
                "max_speed_mps",
                "unplannable",
                "reward_unpenalized",
                "cost",
                "action_clipped",
            }
            assert np.float32(info["reward"]) == rewards[i]
        # SAME_STEP: the returned observation is the next task's; the stepped one is the terminal observation
        assert np.array_equal(np.stack([info["terminal_observation"] for info in infos]), obs)
        assert not np.array_equal(new_obs, obs)
        obs = new_obs
    assert [r["task_seed"] for r in env.reset_infos] != first_tasks
    env.close()


@pytest.mark.parametrize("env_id, n, prior", [(RANDOM, 3, False), (RANDOM, 2, True), (CHAPTER, 2, False)])
def test_rollouts_equal_dummy_vec_env_of_single_envs_bit_for_bit(env_id, n, prior) -> None:
    nat, dum = native(env_id, n, 11, prior), dummy(env_id, n, 11, prior)
    assert nat.observation_space == dum.observation_space and nat.action_space == dum.action_space
    o1, o2 = nat.reset(), dum.reset()
    assert o1.dtype == o2.dtype and np.array_equal(o1, o2)
    rng = np.random.default_rng(1)
    for step in range(4):
        if step == 2:  # a second reset, re-seeded through SB3's seed()
            nat.seed(99)
            dum.seed(99)
            assert np.array_equal(nat.reset(), dum.reset())
        a = actions(rng, n)
        (obs1, rew1, done1, info1), (obs2, rew2, done2, info2) = nat.step(a), dum.step(a)
        assert np.array_equal(obs1, obs2) and obs1.dtype == obs2.dtype
        assert np.array_equal(rew1, rew2) and rew1.dtype == rew2.dtype
        assert np.array_equal(done1, done2)
        for i1, i2 in zip(info1, info2):
            assert np.array_equal(i1["terminal_observation"], i2["terminal_observation"])
            assert i1["TimeLimit.truncated"] == i2["TimeLimit.truncated"]
            # episode statistics for SB3's logger: VecMonitor's (float32) against Monitor's (rounded to 1e-6)
            assert i1["episode"]["l"] == i2["episode"]["l"] == 1
            assert i1["episode"]["r"] == pytest.approx(i2["episode"]["r"], rel=1e-6, abs=1e-6)


def test_sub_env_i_is_a_single_env_seeded_seed_plus_i() -> None:
    env = native(RANDOM, 3, 40)
    obs = env.reset()
    for i in range(3):
        single = Mk3sEnv(random_tasks=True, task_seeds=TRAIN_TASK_SEEDS)
        assert np.array_equal(single.reset(seed=40 + i)[0], obs[i])
    assert np.array_equal(native(RANDOM, 3, 40).reset(), obs)
    assert not np.array_equal(native(RANDOM, 3, 41).reset()[0], obs[0])


def test_sub_env_access() -> None:
    env = VectorEnvAdapter(gym.make_vec(RANDOM, num_envs=3, vectorization_mode="vector_entry_point"))
    env.reset()
    assert env.get_attr("max_corners") == [6, 6, 6]
    env.set_attr("marker", "x", indices=[1])
    assert env.get_attr("marker", 1) == ["x"] and not hasattr(env.venv.envs[0], "marker")
    seeds = env.env_method("reset", indices=[0, 2], options={"task_seed": 7})
    assert [info["task_seed"] for _, info in seeds] == [7, 7]
    assert env.get_attr("task_seed") == [7, env.venv.envs[1].task_seed, 7]
    assert env.env_is_wrapped(Monitor) == [False] * 3
    assert env.has_attr("max_corners")


def test_only_same_step_autoreset_is_taken() -> None:
    venv = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")] * 2)  # NEXT_STEP by default
    with pytest.raises(ValueError, match="SAME_STEP"):
        VectorEnvAdapter(venv)


def test_gymnasiums_own_vector_env_with_same_step_equals_dummy_vec_env() -> None:
    """The adapter is not specific to Mk3sVectorEnv: CartPole's multi-step episodes, through SyncVectorEnv."""
    n = 2
    sync = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")] * n,
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)  # fmt: skip
    nat = VectorEnvAdapter(sync)
    dum = DummyVecEnv([lambda: gym.make("CartPole-v1")] * n)
    nat.seed(3)
    dum.seed(3)
    assert np.array_equal(nat.reset(), dum.reset())
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(120):
        a = rng.integers(0, 2, n)
        (o1, r1, d1, i1), (o2, r2, d2, i2) = nat.step(a), dum.step(a)
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2) and np.array_equal(d1, d2)
        for x, y, d in zip(i1, i2, d1):
            assert x["TimeLimit.truncated"] == y["TimeLimit.truncated"]
            if d:
                ends += 1
                assert np.array_equal(x["terminal_observation"], y["terminal_observation"])
    assert ends >= 4
    assert nat.get_attr("spec")[0].id == "CartPole-v1"


def _ppo_spec(steps: int) -> tr.RunSpec:
    hp = resolve(load_agents(tr.packaged_config()), RANDOM, "ppo")  # residual PPO on the arc prior
    hp.update(n_envs=2, n_steps=64, batch_size=64, n_epochs=10, learning_rate=1.0e-3, net_arch=[32, 32],
              eval_freq=0, obs_stats_tasks=50)  # fmt: skip
    return tr.RunSpec("ppo", RANDOM, 0, steps, hp)


def test_ppo_learns_on_the_native_vector_env_as_on_dummy_vec_env() -> None:
    import torch as th

    th.set_num_threads(1)
    spec = _ppo_spec(384)
    held = tr.HeldOut(RANDOM, 16, 6)
    params = {}
    with tempfile.TemporaryDirectory() as tmp:
        for vec in ("native", "dummy"):
            model = tr.build_model(spec, tr.make_env(spec, vec), Path(tmp), lambda m: None)
            assert isinstance(model, PPO)
            before = held.score(np.asarray(tr.to_policy(model, spec).act(held.obs)))
            model.learn(spec.total_timesteps)
            after = held.score(np.asarray(tr.to_policy(model, spec).act(held.obs)))
            assert model.num_timesteps == 384 and len(model.ep_info_buffer) == 100
            params[vec] = [p.detach().numpy().copy() for p in model.policy.parameters()]
            if vec == "native":
                # 384 steps lift the held-out mean reward (16 validation tasks) by keeping more constraints
                assert after["mean_reward"] > before["mean_reward"] + 1.0, (before, after)
                assert after["constraints_kept"] >= before["constraints_kept"]
                # SB3's evaluation helper takes the adapter and reads VecMonitor's episodes
                rewards, lengths = evaluate_policy(model, native(RANDOM, 2, 5, prior=True), n_eval_episodes=4,
                                                   return_episode_rewards=True)  # fmt: skip
                assert lengths == [1, 1, 1, 1] and np.all(np.isfinite(rewards))
    # the same rollouts give the same gradient steps: identical parameters
    assert all(np.array_equal(a, b) for a, b in zip(params["native"], params["dummy"]))
