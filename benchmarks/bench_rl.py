"""Score agents on an env's test tasks: SB3 agents trained by rl-baselines3-zoo, or the shipped policy.

    python benchmarks/bench_rl.py --env mk3s_gym/ChapterPath-v1 --agent ppo --seeds 0 1 2
    python benchmarks/bench_rl.py --env mk3s_gym/RandomPath-v1 --agent shipped

For ``--agent ppo|sac|td3`` each seed trains with rl-baselines3-zoo and the project's zoo
file, exactly as a user would::

    python -m rl_zoo3.train --algo ALGO --env ID --gym-packages mk3s_gym \\
        --conf-file configs/ALGO.yml --seed S -f DIR/seed_S --eval-freq -1 [-n N]

then the trained model acts deterministically, through the zoo run's own env wrapper, on the
test tasks of :func:`mk3s_gym.reference.reference_scores` (the tasks whose random, analytical and
search rewards are packaged).  ``--agent shipped`` runs the shipped numpy policy on the same
tasks (no verification: the raw proposal, as an RL agent would act).

Prints JSON: per seed the mean reward, the share of tasks that keep (5)-(7) (``info["cost"] == 0``)
and :func:`mk3s_gym.normalized_score` (0 = random, 100 = search), then their mean and sample std
over seeds.  ``--out FILE`` also writes it (temporary file, then rename).  Exit 2 on bad input.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import code_version, machine_info  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
ZOO_ALGOS = ("ppo", "sac", "td3")


def test_tasks(env_id: str) -> list[int | None]:
    """The task seeds of the packaged reference scores (None: ChapterPath's one task)."""
    from mk3s_gym.reference import reference_scores

    seeds = reference_scores(env_id).task_seeds
    return [None if s is None or s < 0 else int(s) for s in seeds]


def rollout(env: Any, act: Any, seeds: list[int | None]) -> dict[str, Any]:
    """One step per test task with ``act(obs) -> action``: rewards and whether each keeps (5)-(7)."""
    rewards, kept = [], []
    for s in seeds:
        obs, _ = env.reset(seed=0, options=None if s is None else {"task_seed": s})
        _, r, _, _, info = env.step(act(obs))
        rewards.append(float(r))
        kept.append(bool(all(info["metrics"]["satisfies"].values())))
    return {"rewards": rewards, "kept": kept}


def summary(env_id: str, runs: list[dict[str, Any]]) -> dict[str, Any]:
    from mk3s_gym.reference import normalized_score

    for r in runs:
        r["mean_reward"] = float(np.mean(r["rewards"]))
        r["constraints_kept_pct"] = 100.0 * float(np.mean(r["kept"]))
        r["normalized_score"] = float(normalized_score(env_id, r["mean_reward"]))
    out: dict[str, Any] = {}
    for key in ("mean_reward", "constraints_kept_pct", "normalized_score"):
        v = np.array([r[key] for r in runs])
        out[key] = {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0}
    return out


def train_zoo(env_id: str, algo: str, seed: int, folder: Path, n_timesteps: int | None, conf: Path) -> Path:
    """Train with rl_zoo3's own command line; the run's folder (holding the model and its config)."""
    cmd = [sys.executable, "-m", "rl_zoo3.train", "--algo", algo, "--env", env_id, "--gym-packages", "mk3s_gym",
           "--conf-file", str(conf), "--seed", str(seed), "-f", str(folder), "--eval-freq", "-1",
           "--log-interval", "-1", "--no-optim-plots"]  # fmt: skip
    if n_timesteps is not None:
        cmd += ["-n", str(n_timesteps)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"rl_zoo3.train failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    runs = sorted(glob.glob(str(folder / algo / "*_1")))
    if not runs:
        raise RuntimeError(f"no zoo run folder under {folder / algo}")
    return Path(runs[-1])


def zoo_agent(env_id: str, algo: str, run: Path) -> tuple[Any, Any]:
    """The env (with the run's wrapper) and a deterministic act function of a zoo run."""
    import gymnasium as gym
    from rl_zoo3.utils import ALGOS, get_saved_hyperparams, get_wrapper_class

    import mk3s_gym  # noqa: F401  (registers the ids)

    model_file = next(iter(sorted(run.glob("*.zip"))))
    stats = next(iter(p for p in run.iterdir() if p.is_dir()))
    hyperparams, stats_path = get_saved_hyperparams(str(stats), test_mode=True)
    if hyperparams.get("normalize"):
        raise ValueError(f"{run}: a VecNormalize run is not supported here")
    env = gym.make(env_id)
    wrapper = get_wrapper_class(hyperparams)
    if wrapper is not None:
        env = wrapper(env)
    model = ALGOS[algo].load(model_file, device="cpu")

    def act(obs: Any) -> Any:
        return model.predict(obs, deterministic=True)[0]

    return env, act


def shipped_agent(env_id: str) -> tuple[Any, Any]:
    import gymnasium as gym

    from mk3s_gym.policy import SHIPPED_POLICY, SHIPPED_POLICY_V0, load_policy

    env = gym.make(env_id)
    k = env.unwrapped.max_corners
    policy = load_policy(SHIPPED_POLICY_V0 if env_id.endswith("Path-v0") and "Robust" not in env_id else SHIPPED_POLICY)
    if getattr(policy, "plannable", False):
        # Its proposal is more than its action: the v_t are lowered where a line cannot join them
        # (what mk3s tune simulates), then sent as the env's float32 action that plans as they do.
        from mk3s_gym.core.codec import plannable_action

        u = env.unwrapped
        return env, lambda obs: plannable_action(policy.settings(u.task), u.task, k, u.scaling)[0]
    return env, lambda obs: policy.act(obs, k)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--env", default="mk3s_gym/ChapterPath-v1", help="a registered id (default: %(default)s)")
    p.add_argument("--agent", default="ppo", choices=(*ZOO_ALGOS, "shipped"), help="default: %(default)s")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds (default: 0 1 2)")
    p.add_argument("-n", "--n-timesteps", type=int, default=None,
                   help="override the zoo file's n_timesteps (default: the file's)")  # fmt: skip
    p.add_argument("--conf-dir", default=str(ROOT / "configs"), help="folder of ALGO.yml (default: configs/)")
    p.add_argument("--folder", default=None, help="zoo log folder (default: a temporary one)")
    p.add_argument("--out", default=None, help="also write the JSON here")
    args = p.parse_args(argv)

    import gymnasium as gym

    import mk3s_gym

    if args.env not in mk3s_gym.ENV_IDS:
        print(f"--env {args.env!r} is not registered; valid: {', '.join(mk3s_gym.ENV_IDS)}", file=sys.stderr)
        return 2
    if args.n_timesteps is not None and args.n_timesteps < 1:
        print(f"-n {args.n_timesteps} must be a positive number of env steps", file=sys.stderr)
        return 2
    conf = Path(args.conf_dir) / f"{args.agent}.yml"
    if args.agent != "shipped" and not conf.is_file():
        print(f"--conf-dir {args.conf_dir!r} has no {conf.name}", file=sys.stderr)
        return 2
    gym.logger.min_level = 40  # the v0 ids' out-of-date warning is expected here
    seeds = test_tasks(args.env)
    runs: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    if args.agent == "shipped":
        env, act = shipped_agent(args.env)
        runs.append({"seed": None, **rollout(env, act, seeds)})
    else:
        with tempfile.TemporaryDirectory() as tmp:
            base = Path(args.folder or tmp)
            for s in args.seeds:
                ts = time.perf_counter()
                run = train_zoo(args.env, args.agent, s, base / f"seed_{s}", args.n_timesteps, conf)
                train_s = time.perf_counter() - ts
                env, act = zoo_agent(args.env, args.agent, run)
                runs.append({"seed": s, "train_s": train_s, **rollout(env, act, seeds)})
                print(f"seed {s}: {train_s:.0f} s", file=sys.stderr)
    result = {
        "env_id": args.env,
        "agent": args.agent,
        "n_timesteps": args.n_timesteps,
        "tasks": len(seeds),
        "summary": summary(args.env, runs),
        "runs": runs,
        "seconds": time.perf_counter() - t0,
        "code": code_version(),
        "machine": machine_info(),
        "date": time.strftime("%Y-%m-%d", time.gmtime()),
    }
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(out.suffix + ".tmp")
        tmp.write_text(text + "\n")
        os.replace(tmp, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
