"""Training throughput: PPO on mk3s_gym/RandomPath-v0 (native vector env) against PPO on CartPole-v1.

What it measures
----------------
Env steps per second of ``model.learn`` (wall time) for two SB3 PPO runs with
the same ``n_envs``, ``n_steps``, ``batch_size``, ``n_epochs``, learning rate,
network (``net_arch``, activation) and total timesteps, on the CPU with one
torch thread (as ``mk3s train`` runs):

* ``mk3s``: the model ``mk3s train`` builds for ``--env`` (its entry of
  ``configs/ppo.yml`` and ``configs/mk3s_train.yaml``: residual policy on the arc
  prior, fixed observation normaliser) on the env's native vector env through
  :class:`mk3s_gym.agents.vec_env.VectorEnvAdapter`; periodic evaluation,
  checkpoints and TensorBoard off, so only learning is timed;
* ``cartpole``: SB3's ``MlpPolicy`` on ``CartPole-v1`` in SB3's
  ``make_vec_env`` (a ``DummyVecEnv`` of ``Monitor``-wrapped envs), the
  reference of an env that costs next to nothing.

The two alternate within each repeat (the order flips every repeat) so that the
load of a shared machine falls on both alike; the medians over ``--repeats`` are
reported with ``ratio`` = mk3s rate / CartPole rate (median of the per-repeat
ratios).  One untimed rollout of each warms up numba and torch first.

Where the time goes: each run times its VecEnv's ``step`` (everything below
SB3); for mk3s also the vector env's own ``step`` and the sub-envs' resets
inside it.  Per env step (ms): ``sb3`` (rollout collection outside the env, and
the PPO updates), ``wrappers`` (VecArcPrior's prior, VecMonitor, the adapter),
``vector_step`` (decoding, the batched compiled run and the resets) and
``resets_alongside`` (drawing and preparing the next tasks on a second thread
while the batch runs: that thread's wall time, not a share of ``vector_step``); with ``--vec dummy`` (``mk3s train``'s
DummyVecEnv path) and for CartPole, ``env`` is all of the VecEnv's step.  The parts are timed in the same runs as the
rates (two ``perf_counter`` calls per timed call).

Prints one JSON object on stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import code_version, machine_info  # noqa: E402
from mk3s_gym.agents.config import load_config, resolve  # noqa: E402
from mk3s_gym.agents.train import VEC_BACKENDS, RunSpec, build_model, make_env  # noqa: E402

import mk3s_gym  # noqa: E402,F401

#: The hyperparameters both runs share (the rest of the mk3s entry is mk3s-specific).
SHARED = ("n_envs", "n_steps", "batch_size", "n_epochs", "learning_rate", "net_arch", "activation")


class Clock:
    """Accumulated wall time (s) of the calls of the functions it wraps."""

    def __init__(self) -> None:
        self.seconds = 0.0

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - t0

        return timed


def _learn(model: Any, steps: int, clocks: dict[str, Clock]) -> dict[str, Any]:
    """Time ``model.learn(steps)``; the env steps/s and the parts (ms per env step) of ``clocks``."""
    model.tensorboard_log = None  # as the CartPole run: no event files
    t0 = time.perf_counter()
    model.learn(steps, progress_bar=False)
    wall = time.perf_counter() - t0
    n = model.num_timesteps
    return {"env_steps_per_s": n / wall, "wall_s": wall, "steps": n,
            "clock_ms_per_step": {k: 1e3 * c.seconds / n for k, c in clocks.items()}}  # fmt: skip


def mk3s_run(env_id: str, hp: dict[str, Any], steps: int, seed: int, vec: str = "native") -> dict[str, Any]:
    """PPO as ``mk3s train --vec VEC`` builds it, timed."""
    import torch as th

    th.set_num_threads(1)  # as mk3s train does
    spec = RunSpec("ppo", env_id, seed, steps, hp)
    env = make_env(spec, vec)
    clocks = {"vec_env_step": Clock()}
    if vec == "native":
        clocks.update(vector_env_step=Clock(), reset=Clock())
        inner = env.unwrapped.venv  # VecArcPrior / VecMonitor / VectorEnvAdapter -> Mk3sVectorEnv
        # Instance attributes shadow the methods, so the calls below SB3 are timed without a wrapper layer.
        inner.step = clocks["vector_env_step"].wrap(inner.step)
        for sub in inner.envs:
            sub.reset = clocks["reset"].wrap(sub.reset)
    with tempfile.TemporaryDirectory() as tmp:
        model = build_model(spec, env, Path(tmp), lambda m: None)
        env.step = clocks["vec_env_step"].wrap(env.step)
        out = _learn(model, steps, clocks)
    c = out.pop("clock_ms_per_step")
    per_step = 1e3 / out["env_steps_per_s"]
    out["ms_per_step"] = {"total": per_step, "sb3": per_step - c["vec_env_step"]}
    if vec == "native":
        # The sub-envs' resets run on a second thread alongside the batch (Mk3sVectorEnv.run_and_reset),
        # so they are part of the vector step's wall time only where they outlast it.
        out["ms_per_step"].update(
            wrappers=c["vec_env_step"] - c["vector_env_step"],
            vector_step=c["vector_env_step"],
            resets_alongside=c["reset"],
        )
    else:
        out["ms_per_step"]["env"] = c["vec_env_step"]
    return out


def cartpole_run(hp: dict[str, Any], steps: int, seed: int) -> dict[str, Any]:
    """SB3 PPO on CartPole-v1 (make_vec_env), with the same shared hyperparameters, timed."""
    import torch as th
    from mk3s_gym.agents.common import ACTIVATION_FNS
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    th.set_num_threads(1)
    th.manual_seed(seed)
    env = make_vec_env("CartPole-v1", n_envs=hp["n_envs"], seed=seed)
    clocks = {"vec_env_step": Clock()}
    arch = list(hp["net_arch"])
    model = PPO(
        "MlpPolicy", env, n_steps=hp["n_steps"], batch_size=hp["batch_size"], n_epochs=hp["n_epochs"],
        learning_rate=hp["learning_rate"], seed=seed, device="cpu", verbose=0,
        policy_kwargs={"net_arch": {"pi": arch, "vf": arch}, "activation_fn": ACTIVATION_FNS[hp["activation"]]},
    )  # fmt: skip
    env.step = clocks["vec_env_step"].wrap(env.step)  # type: ignore[method-assign]
    out = _learn(model, steps, clocks)
    c = out.pop("clock_ms_per_step")
    per_step = 1e3 / out["env_steps_per_s"]
    out["ms_per_step"] = {"total": per_step, "sb3": per_step - c["vec_env_step"], "env": c["vec_env_step"]}
    return out


def _median_parts(runs: list[dict[str, Any]]) -> dict[str, float]:
    return {k: statistics.median(r["ms_per_step"][k] for r in runs) for k in runs[0]["ms_per_step"]}


def main() -> None:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--env", default="mk3s_gym/RandomPath-v0")
    p.add_argument("--steps", type=int, default=2048, help="total timesteps of each timed run (default: 2048)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--n-envs", type=int, default=None, help="default: the config's n_envs")
    p.add_argument("--n-steps", type=int, default=None, help="default: the config's n_steps")
    p.add_argument("--vec", choices=VEC_BACKENDS, default="native",
                   help="the mk3s run's vector env (mk3s train --vec; default: native)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    hp = resolve(load_config("ppo"), a.env, "ppo")
    hp.update(eval_freq=0, pretrain_tasks=0, obs_stats_tasks=50)  # the normaliser's setup is not timed
    if a.n_envs is not None:
        hp["n_envs"] = a.n_envs
    if a.n_steps is not None:
        hp["n_steps"] = a.n_steps
    shared = {k: hp[k] for k in SHARED}
    rollout = hp["n_envs"] * hp["n_steps"]
    print(f"warm-up: one rollout of {rollout} steps each", file=sys.stderr)
    mk3s_run(a.env, hp, rollout, a.seed, a.vec)
    cartpole_run(hp, rollout, a.seed)
    mk3s, cart = [], []
    for r in range(a.repeats):
        order = ("mk3s", "cartpole") if r % 2 == 0 else ("cartpole", "mk3s")
        for which in order:
            if which == "mk3s":
                mk3s.append(mk3s_run(a.env, hp, a.steps, a.seed + r, a.vec))
            else:
                cart.append(cartpole_run(hp, a.steps, a.seed + r))
        print(f"repeat {r}: {a.env} {mk3s[-1]['env_steps_per_s']:.0f} steps/s, "
              f"CartPole-v1 {cart[-1]['env_steps_per_s']:.0f} steps/s", file=sys.stderr)  # fmt: skip
    rates_m = [x["env_steps_per_s"] for x in mk3s]
    rates_c = [x["env_steps_per_s"] for x in cart]
    import stable_baselines3
    import torch

    doc = {
        "benchmark": "bench_train", "command": "python benchmarks/bench_train.py " + " ".join(sys.argv[1:]),
        "steps": a.steps, "repeats": a.repeats, "shared_hyperparams": shared,
        "mk3s": {"env": a.env, "vec": a.vec, "prior": hp["prior"],
                 "env_steps_per_s_median": statistics.median(rates_m), "env_steps_per_s": rates_m,
                 "ms_per_step_median": _median_parts(mk3s)},
        "cartpole": {"env": "CartPole-v1", "vec": "DummyVecEnv (make_vec_env)",
                     "env_steps_per_s_median": statistics.median(rates_c), "env_steps_per_s": rates_c,
                     "ms_per_step_median": _median_parts(cart)},
        "ratio_median": statistics.median(m / c for m, c in zip(rates_m, rates_c)),
        "code": code_version(), "machine": machine_info(torch=torch.__version__, sb3=stable_baselines3.__version__),
    }  # fmt: skip
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
