"""Training throughput (env steps/s) of PPO, SAC and TD3 on the mk3s_gym environments.

What it measures
----------------
For each algorithm in ``--algos`` on ``--env``: ``mk3s train`` with the
hyperparameters of ``configs/agents.yaml`` (periodic evaluation and
checkpoints switched off, so only learning is timed) for ``--steps`` env
steps, ``--repeats`` times; ``env_steps_per_s`` is steps / wall time of
``model.learn`` (median over the repeats).  Each steps is one trajectory.

Reference: the machine is shared and noisy, so the bare env is timed in the
same process just before each training run (``--steps`` random actions,
``env.step`` only): ``ratio_to_env`` = training rate / bare env rate, the
share of time left to the env (1 = learning costs nothing).

Prints one JSON object on stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import code_version, machine_info  # noqa: E402
from mk3s_gym.agents.config import load_agents, resolve  # noqa: E402
from mk3s_gym.agents.train import RunSpec, _packaged_config, build_model, make_env  # noqa: E402

import mk3s_gym  # noqa: E402,F401


def env_rate(env_id: str, steps: int, seed: int) -> float:
    env = gym.make(env_id).unwrapped
    env.action_space.seed(seed)
    env.reset(seed=seed)
    t = 0.0
    for _ in range(steps):
        a = env.action_space.sample()
        t0 = time.perf_counter()
        env.step(a)
        t += time.perf_counter() - t0
        env.reset()
    return steps / t


def train_rate(env_id: str, algo: str, steps: int, seed: int) -> float:
    import torch as th

    th.set_num_threads(1)  # as mk3s train does
    hp = resolve(load_agents(_packaged_config()), env_id, algo)
    hp.update(eval_freq=0, pretrain_tasks=0, obs_stats_tasks=50)
    if algo != "ppo":
        hp["learning_starts"] = min(hp["learning_starts"], steps // 4)
    spec = RunSpec(algo, env_id, seed, steps, hp)
    with tempfile.TemporaryDirectory() as tmp:
        model = build_model(spec, make_env(spec), Path(tmp), lambda m: None)
        t0 = time.perf_counter()
        model.learn(steps)
        return model.num_timesteps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="mk3s_gym/RandomPath-v0")
    p.add_argument("--algos", nargs="+", default=["ppo", "sac"], choices=["ppo", "sac", "td3"])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    env_rate(a.env, 20, a.seed)  # numba warm-up
    out: dict[str, object] = {}
    for algo in a.algos:
        rates, refs = [], []
        for r in range(a.repeats):
            refs.append(env_rate(a.env, a.steps, a.seed + r))
            rates.append(train_rate(a.env, algo, a.steps, a.seed + r))
            print(f"{algo} repeat {r}: {rates[-1]:.0f} steps/s (bare env {refs[-1]:.0f})", file=sys.stderr)
        out[algo] = {
            "env_steps_per_s_median": statistics.median(rates),
            "env_steps_per_s": rates,
            "bare_env_steps_per_s_median": statistics.median(refs),
            "ratio_to_env_median": statistics.median(np.divide(rates, refs).tolist()),
        }
    import stable_baselines3
    import torch

    doc = {"benchmark": "bench_train", "env": a.env, "steps": a.steps, "repeats": a.repeats, "results": out,
           "code": code_version(), "machine": machine_info(torch=torch.__version__, sb3=stable_baselines3.__version__)}
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
