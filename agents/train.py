"""Train an SB3 agent (PPO, SAC or TD3) to choose the corner velocities and poles (``mk3s train``).

A run directory ``runs/NAME`` gets:

* ``config.yaml``: the resolved hyperparameters (of the rl-baselines3-zoo file ``configs/<algo>.yml``
  and the project-only ``configs/mk3s_train.yaml``; :mod:`mk3s_gym.agents.config`), env id,
  algorithm, seed and step count;
* ``model.zip`` (SB3) and ``policy.npz`` (the numpy actor that ``mk3s tune --method policy`` loads);
* ``best_policy.npz`` / ``best_model.zip`` / ``best.json``: the periodic evaluation with the highest
  held-out mean reward;
* ``checkpoints/``: every ``checkpoint_freq`` steps, and on Ctrl-C (``interrupted_*``);
* ``evaluations.csv`` and ``training_curve.png``: the periodic held-out evaluation;
* ``tb/``: TensorBoard logs; ``summary.json``: wall time and throughput (env steps/s).

``--resume runs/NAME`` continues from the newest checkpoint to the same total step count.

The agent steps the env id's native vector env (``n_envs`` sub-envs, one batched
call per step) through :class:`~mk3s_gym.agents.vec_env.VectorEnvAdapter`;
``--vec dummy`` uses SB3's ``DummyVecEnv`` of single envs instead, with the same
observations and rewards, hence the same policy.
"""

from __future__ import annotations

import argparse
import csv
import functools
import io
import json
import math
import re
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mk3s_gym import ENV_IDS
from mk3s_gym.config import ConfigError
from mk3s_gym.io import OutputDirError, atomic_write_bytes, prepare_output_dir
from mk3s_gym.tasks import TRAIN_TASK_SEEDS, VALIDATION_TASK_SEED

#: The built-in configs in a source tree (else the package ``mk3s_gym.configs``).
CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
RANDOM_ENV = "mk3s_gym/RandomPath-v0"
CHAPTER_ENV = "mk3s_gym/ChapterPath-v0"
#: Initial pole outputs of the corner policy (action units): the analytical family
#: (-lam, -lam, -10/3 lam) at its fast end, lam = 200 1/s, where most random tasks' analytical poles lie.
POLE_BIAS = (0.5340, 0.5340, 0.8826)
#: Exit code after Ctrl-C (128 + SIGINT), as a shell reports it.
EXIT_INTERRUPTED = 130
ALGO_CHOICES = ("ppo", "sac", "td3")
#: The largest --seed: SB3 seeds numpy's legacy generator with it, which takes 32 bits.
MAX_SEED = 2**32 - 1


def packaged_config() -> Path:
    """The directory of the built-in configs (``ppo.yml``, ``sac.yml``, ``td3.yml``, ``mk3s_train.yaml``):
    configs/ in a source tree, else the package data, for :func:`mk3s_gym.agents.config.load_agents`."""
    if (CONFIG_DIR / "mk3s_train.yaml").is_file():
        return CONFIG_DIR
    from importlib.resources import files

    return Path(str(files("mk3s_gym.configs")))


@dataclass(frozen=True)
class RunSpec:
    """Everything that defines a training run (saved as ``config.yaml``)."""

    algo: str
    env: str
    seed: int
    total_timesteps: int
    hyperparams: dict[str, Any]

    def to_yaml(self) -> str:
        doc = {"algo": self.algo, "env": self.env, "seed": self.seed, "total_timesteps": self.total_timesteps,
               "hyperparams": self.hyperparams}  # fmt: skip
        return "# mk3s train: resolved config (units: steps are env steps = trajectories)\n" + yaml.safe_dump(
            doc, sort_keys=False
        )

    @staticmethod
    def from_yaml(path: Path) -> RunSpec:
        from mk3s_gym.agents.config import check_resolved, read_yaml

        doc = read_yaml(path, " the run's config")
        if not isinstance(doc, dict) or set(doc) != {"algo", "env", "seed", "total_timesteps", "hyperparams"}:
            raise ConfigError(f"{path}: not a config.yaml written by mk3s train")
        if doc["algo"] not in ALGO_CHOICES or doc["env"] not in ENV_IDS:
            raise ConfigError(f"{path}: algo {doc['algo']!r} on env {doc['env']!r} is not a run of mk3s train")
        for key, lo, hi in (("seed", 0, MAX_SEED), ("total_timesteps", 1, None)):
            v = doc[key]
            if not isinstance(v, int) or isinstance(v, bool) or v < lo or (hi is not None and v > hi):
                valid = f"an integer in [{lo}, {hi}]" if hi is not None else f"an integer >= {lo}"
                raise ConfigError(f"{path}: {key} = {v!r} must be {valid}")
        hp = check_resolved(doc["hyperparams"], doc["algo"], f"{path}: hyperparams")
        return RunSpec(doc["algo"], doc["env"], doc["seed"], doc["total_timesteps"], hp)


# --------------------------------------------------------------------------------------------
# The env id's tasks


@dataclass(frozen=True)
class EnvTasks:
    """What an env id's tasks are, read off one instance of it (so every registered id works).

    Attributes
    ----------
    max_corners : int
        K of its observation and action.
    random_tasks : bool
        RandomPath: a task drawn per reset from ``task_params``.
    task_params : RandomTaskParams
    task : Task
        Its fixed task (ChapterPath) or a placeholder (RandomPath).
    scaling : ActionScaling
        Its action codec.
    """

    max_corners: int
    random_tasks: bool
    task_params: Any
    task: Any
    scaling: Any

    @staticmethod
    @functools.cache
    def of(env_id: str) -> EnvTasks:
        """Read once per env id: building the env prepares its task."""
        import gymnasium as gym

        import mk3s_gym  # noqa: F401  (registers the ids)

        env: Any = gym.make(env_id).unwrapped
        return EnvTasks(int(env.max_corners), bool(env.random_tasks), env.task_params, env.task, env.scaling)

    def random_task(self, seed: int) -> Any:
        from mk3s_gym.tasks import random_task

        return random_task(int(seed), self.task_params)


# --------------------------------------------------------------------------------------------
# Held-out evaluation


class HeldOut:
    """Fixed held-out tasks with their analytical reference, scored by one batched policy call.

    RandomPath: validation seeds ``VALIDATION_TASK_SEED + i`` (disjoint from the training
    range ``TRAIN_TASK_SEEDS`` and from ``mk3s evaluate``'s test seeds); ChapterPath: its task.
    """

    def __init__(self, env_id: str, n_tasks: int, max_corners: int) -> None:
        from mk3s_gym.analytic import analytic_settings
        from mk3s_gym.envs import execute, observe, reward_scales
        from mk3s_gym.planner import path_geometry

        info = EnvTasks.of(env_id)
        self.scaling = info.scaling
        if info.random_tasks:
            self.seeds: list[int | None] = [VALIDATION_TASK_SEED + i for i in range(n_tasks)]
            self.tasks = [info.random_task(s) for s in self.seeds if s is not None]
        else:
            self.seeds, self.tasks = [None], [info.task]
        self.geometry = [path_geometry(t.planner_input()) for t in self.tasks]
        self.scales = [reward_scales(t, geometry=g) for t, g in zip(self.tasks, self.geometry)]
        self.max_corners = max_corners
        self.obs = np.stack([observe(t, max_corners) for t in self.tasks])
        self.analytic_reward = [
            execute(t, analytic_settings(t)[0], geometry=g, scales=s).reward
            for t, g, s in zip(self.tasks, self.geometry, self.scales)
        ]

    def score(self, actions: np.ndarray) -> dict[str, float]:
        """Mean reward, constraints-kept fraction and median regret vs analytical of ``actions`` (n, K+3)."""
        from mk3s_gym.envs import decode_action

        return self.score_settings([decode_action(a, t, self.scaling) for t, a in zip(self.tasks, actions)])

    def score_settings(self, settings: list[Any]) -> dict[str, float]:
        """:meth:`score` of one :class:`~mk3s_gym.core.Settings` per task."""
        from mk3s_gym.envs import execute

        rewards, kept, regret = [], [], []
        for t, g, s, st, ra in zip(self.tasks, self.geometry, self.scales, settings, self.analytic_reward):
            out = execute(t, st, geometry=g, scales=s)
            tr = out.terms
            rewards.append(out.reward)
            kept.append(tr.saturation == 0 and tr.overspeed == 0 and tr.tube == 0 and tr.unplannable == 0)
            regret.append((ra - out.reward) / abs(ra))
        return {
            "mean_reward": float(np.mean(rewards)),
            "constraints_kept": float(np.mean(kept)),
            "median_regret_vs_analytic": float(np.median(regret)),
        }


def _callbacks(run: Path, spec: RunSpec, held: HeldOut | None, progress: bool) -> list[Any]:
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, ProgressBarCallback

    hp = spec.hyperparams
    n_envs = hp["n_envs"]

    class HeldOutEval(BaseCallback):
        """Every eval_freq steps: score the deterministic policy on the held-out tasks (CSV + TensorBoard)."""

        def __init__(self) -> None:
            super().__init__()
            self.next_at: float = 0.0

        def _on_training_start(self) -> None:
            freq = hp["eval_freq"]
            self.next_at = (self.num_timesteps // freq + 1) * freq if freq else math.inf

        def _on_step(self) -> bool:
            if held is not None and self.num_timesteps >= self.next_at:
                self.next_at += hp["eval_freq"]
                evaluate_now(self.model, spec, self.num_timesteps, held, run, self.logger)
            return True

    class Throughput(BaseCallback):
        """Wall time and env steps of this session, for summary.json."""

        def _on_training_start(self) -> None:
            self.t0, self.n0 = time.perf_counter(), self.num_timesteps

        def _on_step(self) -> bool:
            return True

    cbs: list[Any] = [
        CheckpointCallback(
            save_freq=max(hp["checkpoint_freq"] // n_envs, 1),
            save_path=str(run / "checkpoints"),
            save_replay_buffer=spec.algo != "ppo",
        ),
        HeldOutEval(),
        Throughput(),
    ]
    if progress:
        cbs.append(ProgressBarCallback())
    return cbs


def evaluate_now(
    model: Any, spec: RunSpec, steps: int, held: HeldOut, run: Path, logger: Any = None
) -> dict[str, float]:
    """Score ``model`` on ``held``, append a row to evaluations.csv and log it to TensorBoard.

    The actions come from the exported numpy policy, prior included: what ships is what is scored.
    """
    policy = to_policy(model, spec)
    if getattr(policy, "plannable", False):  # its settings are more than its decoded action
        scores = held.score_settings([policy.settings(t) for t in held.tasks])
    else:
        scores = held.score(np.asarray(policy.act(held.obs, held.max_corners)))
    row = {"timesteps": int(steps), **scores}
    # Keep the best evaluation's policy (validation tasks, disjoint from the test tasks):
    # PPO's mean drifts back from the constraints as it keeps exploring near them.
    best_path = run / "best.json"
    best = json.loads(best_path.read_text()) if best_path.is_file() else None
    if best is None or row["mean_reward"] > best["mean_reward"]:
        meta = {"algo": spec.algo, "env": spec.env, "seed": spec.seed, "timesteps": int(steps),
                "selected": "best held-out mean reward"}  # fmt: skip
        to_policy(model, spec, meta).save(run / "best_policy.npz")
        model.save(run / "best_model.zip")
        atomic_write_bytes(best_path, (json.dumps(row, indent=2) + "\n").encode())
    path = run / "evaluations.csv"
    new = not path.is_file()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)
    if logger is not None:
        for k, v in row.items():
            if k != "timesteps":
                logger.record(f"eval/{k}", v)
        logger.dump(steps)
    return row


def training_curve(run: Path) -> bytes | None:
    """PNG of the held-out evaluations against env steps, or None before the first one."""
    path = run / "evaluations.csv"
    if not path.is_file():
        return None
    with open(path) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [int(r["timesteps"]) for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, key, label in zip(
        axes,
        ("mean_reward", "constraints_kept", "median_regret_vs_analytic"),
        ("mean reward (held-out)", "constraints kept (fraction)", "median regret vs analytical"),
    ):
        ax.plot(x, [float(r[key]) for r in rows], "o-", ms=3)
        ax.set_xlabel("env steps")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
    axes[2].axhline(0.0, color="k", lw=0.6)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


# --------------------------------------------------------------------------------------------
# Model construction


def _env_kwargs(env_id: str) -> dict[str, Any]:
    return {"task_seeds": TRAIN_TASK_SEEDS} if EnvTasks.of(env_id).random_tasks else {}


#: Vector env backends of :func:`make_env` (``mk3s train --vec``).
VEC_BACKENDS = ("native", "dummy")


def make_env(spec: RunSpec, vec: str = "native") -> Any:
    """The run's SB3 ``VecEnv``: ``hyperparams["n_envs"]`` sub-envs, sub-env i seeded ``seed + i``.

    Parameters
    ----------
    spec : RunSpec
    vec : {"native", "dummy"}
        ``"native"``: the env id's vector env (one batched call per step) through
        :class:`~mk3s_gym.agents.vec_env.VectorEnvAdapter`, with a ``VecMonitor``;
        ``"dummy"``: SB3's ``make_vec_env``, a ``DummyVecEnv`` of single envs, each
        in a ``Monitor``.  Both give the same observations and rewards bit for bit,
        so a run trains the same policy on either.  With ``prior: arc`` the prior
        wraps the vector env (:class:`~mk3s_gym.agents.common.VecArcPrior`) or each
        single env (:class:`~mk3s_gym.agents.common.ArcPriorWrapper`).
    """
    import mk3s_gym  # noqa: F401  (registers the ids)

    hp = spec.hyperparams
    if vec == "native":
        from mk3s_gym.agents.vec_env import make_native_vec_env

        env = make_native_vec_env(spec.env, hp["n_envs"], spec.seed, _env_kwargs(spec.env))
        if hp["prior"] == "arc":
            from mk3s_gym.agents.common import VecArcPrior

            env = VecArcPrior(env, accel_fraction=hp["prior_accel_fraction"], **residual_kwargs(spec))
        return env
    if vec != "dummy":
        raise ValueError(f"vec = {vec!r}; valid: {', '.join(VEC_BACKENDS)}")
    from stable_baselines3.common.env_util import make_vec_env

    wrapper: Any = None
    if hp["prior"] == "arc":
        from mk3s_gym.agents.common import ArcPriorWrapper

        wrapper = ArcPriorWrapper
    return make_vec_env(
        spec.env, n_envs=hp["n_envs"], seed=spec.seed, env_kwargs=_env_kwargs(spec.env), wrapper_class=wrapper,
        wrapper_kwargs={"accel_fraction": hp["prior_accel_fraction"], **residual_kwargs(spec)} if wrapper else None,
    )  # fmt: skip


def residual_kwargs(spec: RunSpec) -> dict[str, tuple[float, ...]]:
    """The prior wrappers' and the corner policy's ``residual_scale`` and ``pole_prior`` (action units)
    from ``residual_log_range`` and ``pole_prior`` (1/s) of the run's hyperparameters, in the env's codec."""
    from mk3s_gym.core.codec import unlerp_log

    hp, scaling = spec.hyperparams, EnvTasks.of(spec.env).scaling
    out: dict[str, tuple[float, ...]] = {}
    if hp.get("residual_log_range") is not None:
        a, b = hp["residual_log_range"]
        half_vt = 0.5 * (math.log(scaling.vt_fraction[1]) - math.log(scaling.vt_fraction[0]))
        half_pole = 0.5 * (math.log(scaling.pole_magnitude[1]) - math.log(scaling.pole_magnitude[0]))
        out["residual_scale"] = (a / half_vt, b / half_pole)
    if hp.get("pole_prior") is not None:
        out["pole_prior"] = tuple(float(unlerp_log(m, *scaling.pole_magnitude)) for m in hp["pole_prior"])
    return out


def to_policy(model: Any, spec: RunSpec, meta: dict[str, Any] | None = None) -> Any:
    """The run's model as a numpy :class:`~mk3s_gym.policy.MlpPolicy` or
    :class:`~mk3s_gym.corner_policy.CornerPolicy` (with its prior)."""
    hp = spec.hyperparams
    if hp.get("policy") == "corner":
        from mk3s_gym.agents.corner_net import export_corner_policy

        return export_corner_policy(model.policy, spec.env, meta=meta)
    from mk3s_gym.agents.common import export_policy

    return export_policy(model, spec.env, EnvTasks.of(spec.env).max_corners, meta, hp["prior"],
                         hp["prior_accel_fraction"])  # fmt: skip


def _training_seeds(spec: RunSpec, n: int, salt: int) -> list[int]:
    rng = np.random.default_rng([spec.seed, salt])
    return [int(s) for s in rng.choice(TRAIN_TASK_SEEDS[1] - TRAIN_TASK_SEEDS[0], n, replace=False)]


def build_model(spec: RunSpec, env: Any, run: Path, log: Any) -> Any:
    """A fresh SB3 model with the observation normaliser fixed on training tasks (and cloned if asked)."""
    import torch as th
    from mk3s_gym.agents.common import (
        ACTIVATION_FNS,
        ALGOS,
        AffineExtractor,
        augment_observations,
        behaviour_clone,
        observation_stats,
        random_observations,
    )
    from mk3s_gym.agents.dataset import analytic_dataset
    from stable_baselines3.common.noise import NormalActionNoise

    from mk3s_gym.envs import observe

    hp = spec.hyperparams
    th.manual_seed(spec.seed)
    info = EnvTasks.of(spec.env)
    k = info.max_corners
    corner = hp.get("policy") == "corner"
    if corner and (spec.algo != "ppo" or hp["prior"] != "arc"):
        raise ConfigError("policy 'corner' is a PPO policy on the arc prior: it needs algo ppo and prior 'arc'")
    data = None
    if hp["pretrain_tasks"] and hp["prior"] != "none" and not corner:
        raise ConfigError("pretrain_tasks clones absolute actions; it cannot be combined with prior 'arc'")
    residual = residual_kwargs(spec)
    family = hp.get("pretrain_labels") == "family"
    if (family or residual or hp.get("plannable")) and not corner:
        raise ConfigError("pretrain_labels 'family', residual_log_range, pole_prior and plannable are "
                          "settings of policy 'corner'")  # fmt: skip
    if hp["pretrain_tasks"] and info.random_tasks and family:
        from mk3s_gym.agents.dataset import FamilyPrior, family_dataset

        seeds = _training_seeds(spec, hp["pretrain_tasks"], 1)
        log(f"labelling {len(seeds)} training tasks with the family's best settings ({hp['pretrain_workers']} workers)")
        prior = FamilyPrior(hp["prior_accel_fraction"], 0.01, residual.get("pole_prior", (0.0, 0.0, 0.0)),  # type: ignore[arg-type]
                            residual.get("residual_scale", (1.0, 1.0)))  # type: ignore[arg-type]  # fmt: skip
        data = family_dataset(seeds, prior, params=info.task_params, max_corners=k, scaling=info.scaling,
                              workers=hp["pretrain_workers"], progress=_bar_fn("labelled"))  # fmt: skip
        obs = data.obs
    elif hp["pretrain_tasks"] and info.random_tasks:
        seeds = _training_seeds(spec, hp["pretrain_tasks"], 1)
        log(f"labelling {len(seeds)} training tasks with their analytical settings ({hp['pretrain_workers']} workers)")
        data = analytic_dataset(seeds, params=info.task_params, max_corners=k, scaling=info.scaling,
                                workers=hp["pretrain_workers"], progress=_bar_fn("labelled"),
                                vt_scale=hp.get("pretrain_vt_scale", 1.0),
                                pole_scale=hp.get("pretrain_pole_scale", 1.0))  # fmt: skip
        obs = data.obs
    elif info.random_tasks:
        obs = random_observations(_training_seeds(spec, hp["obs_stats_tasks"], 0), k, info.task_params)
    else:
        obs = observe(info.task, k)[None]
    if hp["prior"] == "arc":
        obs = augment_observations(obs, k, hp["prior_accel_fraction"], info.scaling)
    arch = list(hp["net_arch"])
    policy_kwargs: dict[str, Any] = {"activation_fn": ACTIVATION_FNS[hp["activation"]]}
    if corner:
        from mk3s_gym.agents.corner_net import CornerExtractor, corner_input_stats

        stats = corner_input_stats(obs, k)
        policy_kwargs["features_extractor_class"] = CornerExtractor
        policy_kwargs["features_extractor_kwargs"] = {
            "max_corners": k, "hidden": hp["corner_hidden"], "n_conv": hp["corner_convs"], **stats,
        }  # fmt: skip
        # With a pole prior the head starts at it (output 0); without, at the analytical family's fast end.
        policy_kwargs["pole_bias"] = (0.0, 0.0, 0.0) if "pole_prior" in residual else POLE_BIAS
        policy_kwargs["prior_accel_fraction"] = hp["prior_accel_fraction"]
        policy_kwargs["vt_fraction"] = info.scaling.vt_fraction
        policy_kwargs["plannable"] = bool(hp.get("plannable", False))
        policy_kwargs.update(residual)
    else:
        shift, scale = observation_stats(obs)
        policy_kwargs["features_extractor_class"] = AffineExtractor
        policy_kwargs["features_extractor_kwargs"] = {"shift": shift, "scale": scale}
    skip = {"n_envs", "total_timesteps", "net_arch", "activation", "eval_freq", "eval_tasks", "checkpoint_freq",
            "obs_stats_tasks", "pretrain_tasks", "pretrain_epochs", "pretrain_lr", "pretrain_workers",
            "log_std_init", "action_noise_sigma", "prior", "prior_accel_fraction", "pole_log_std_init",
            "policy", "corner_hidden", "corner_convs", "pretrain_vt_scale", "pretrain_pole_scale",
            "pretrain_labels", "residual_log_range", "pole_prior", "plannable"}  # fmt: skip
    kwargs = {k: v for k, v in hp.items() if k not in skip}
    if spec.algo == "ppo":
        policy_kwargs["net_arch"] = {"pi": [] if corner else arch, "vf": arch}
        policy_kwargs["log_std_init"] = hp["log_std_init"]
    elif spec.algo == "sac":
        policy_kwargs["net_arch"] = arch
        policy_kwargs["log_std_init"] = hp["log_std_init"]
    else:
        policy_kwargs["net_arch"] = arch
        n_act = env.action_space.shape[0]
        kwargs["action_noise"] = NormalActionNoise(np.zeros(n_act), hp["action_noise_sigma"] * np.ones(n_act))
    if corner:
        from mk3s_gym.agents.corner_net import CornerActorCriticPolicy

        policy_cls: Any = CornerActorCriticPolicy
    else:
        policy_cls = "MlpPolicy"
    model = ALGOS[spec.algo](
        policy_cls, env, seed=spec.seed, device="cpu", verbose=0, tensorboard_log=str(run / "tb"),
        policy_kwargs=policy_kwargs, **kwargs,
    )  # fmt: skip
    if spec.algo == "ppo":
        with th.no_grad():
            model.policy.log_std[-3:] = hp["pole_log_std_init"]
    if data is not None and corner:
        from mk3s_gym.agents.corner_net import clone_corner_policy

        # The corner policy's output is a residual on the prior: clone the labels' v_t relative to it
        # (and the poles relative to the pole prior), in units of the residual scale.
        target = np.array(data.actions, dtype=np.float64)
        target[:, :k] -= obs[:, -k:]
        target[:, k:] -= np.asarray(residual.get("pole_prior", (0.0, 0.0, 0.0)))
        vt_s, pole_s = residual.get("residual_scale", (1.0, 1.0))
        target[:, :k] /= vt_s
        target[:, k:] /= pole_s
        losses = clone_corner_policy(model.policy, obs, target, hp["pretrain_epochs"], hp["pretrain_lr"], 64, spec.seed)
        log(f"behaviour cloning: {hp['pretrain_epochs']} epochs, final loss {losses[-1]:.5f}")
    elif data is not None:
        losses = behaviour_clone(model, data.obs, data.actions, hp["pretrain_epochs"], hp["pretrain_lr"], 64, spec.seed)
        log(f"behaviour cloning: {hp['pretrain_epochs']} epochs, final loss {losses[-1]:.5f}")
    return model


def _bar_fn(text: str) -> Any:
    def bar(done: int, total: int) -> None:
        if sys.stderr.isatty() or done == total or done % max(total // 20, 1) == 0:
            n = 30 * done // max(total, 1)
            sys.stderr.write(f"\r  [{'#' * n}{'.' * (30 - n)}] {done}/{total} {text}")
            if done == total:
                sys.stderr.write("\n")
            sys.stderr.flush()

    return bar


_CKPT = re.compile(r"(?:rl_model|interrupted)_(\d+)_steps\.zip$")


def latest_checkpoint(run: Path) -> tuple[Path, int] | None:
    """The checkpoint with the most steps (periodic or interrupted), or None."""
    found = []
    for p in (run / "checkpoints").glob("*.zip"):
        m = _CKPT.search(p.name)
        if m:
            # On equal steps prefer the interrupted one: a periodic save may be the file cut short.
            found.append((int(m.group(1)), p.name.startswith("interrupted"), p.stat().st_mtime, p))
    if not found:
        return None
    steps, _, _, path = max(found)
    return path, steps


def _replay_buffer_of(ckpt: Path) -> Path:
    m = _CKPT.search(ckpt.name)
    assert m is not None
    prefix = "interrupted" if ckpt.name.startswith("interrupted") else "rl_model"
    return ckpt.with_name(f"{prefix}_replay_buffer_{m.group(1)}_steps.pkl")


# --------------------------------------------------------------------------------------------
# The run


def train(
    spec: RunSpec, run: Path, resume: bool = False, progress: bool = True, command: str = "", vec: str = "native"
) -> dict[str, Any]:
    """Train (or resume) the run in ``run``; returns the summary that summary.json holds.

    ``vec`` picks the vector env (:func:`make_env`); each session records it.
    Raises KeyboardInterrupt after saving an ``interrupted_<steps>_steps`` checkpoint.
    """
    from mk3s_gym.agents.common import ALGOS

    def log(msg: str) -> None:
        print(f"mk3s train: {msg}", file=sys.stderr, flush=True)

    import torch as th

    # The nets are small and the env is the bottleneck: more torch threads only contend
    # with it (SAC ran at 18 env steps/s with the default threads beside another run).
    th.set_num_threads(1)
    t_setup = time.perf_counter()
    run.mkdir(parents=True, exist_ok=True)
    env = make_env(spec, vec)
    k = EnvTasks.of(spec.env).max_corners
    held = HeldOut(spec.env, spec.hyperparams["eval_tasks"], k) if spec.hyperparams["eval_freq"] else None
    state_path = run / "state.json"
    state: dict[str, Any] = (
        json.loads(state_path.read_text()) if resume and state_path.is_file() else {"wall_s": 0.0, "sessions": []}
    )
    if resume:
        found = latest_checkpoint(run)
        if found is None:
            raise ConfigError(f"--resume {run}: no checkpoint in {run / 'checkpoints'}; start a new run instead")
        ckpt, steps = found
        log(f"resuming from {ckpt.name} ({steps} of {spec.total_timesteps} steps)")
        model = ALGOS[spec.algo].load(ckpt, env=env, device="cpu", tensorboard_log=str(run / "tb"))
        rb = _replay_buffer_of(ckpt)
        if spec.algo != "ppo" and rb.is_file():
            model.load_replay_buffer(rb)
    else:
        atomic_write_bytes(run / "config.yaml", spec.to_yaml().encode())
        model = build_model(spec, env, run, log)
        if held is not None:
            evaluate_now(model, spec, 0, held, run)
    # Labelling, the normaliser and the held-out reference: part of the command's wall time.
    state["setup_s"] = float(state.get("setup_s", 0.0)) + time.perf_counter() - t_setup
    remaining = spec.total_timesteps - model.num_timesteps
    cbs = _callbacks(run, spec, held, progress)
    # Ctrl-C sets a flag that a callback turns into a clean stop after the current env step.
    # A KeyboardInterrupt raised wherever the signal lands can come out of numba's dispatcher
    # as a SystemError, and would leave no checkpoint.  A second Ctrl-C aborts at once.
    from stable_baselines3.common.callbacks import BaseCallback

    stop = {"requested": False}

    def on_sigint(signum: int, frame: Any) -> None:
        if stop["requested"]:
            raise KeyboardInterrupt
        stop["requested"] = True
        log("Ctrl-C: stopping after this step to save a checkpoint (Ctrl-C again aborts without one)")

    class StopOnRequest(BaseCallback):
        def _on_step(self) -> bool:
            return not stop["requested"]

    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, on_sigint) if in_main else None
    t0, n0 = time.perf_counter(), model.num_timesteps
    try:
        if remaining > 0:
            model.learn(remaining, callback=[*cbs, StopOnRequest()], reset_num_timesteps=not resume,
                        tb_log_name="run", progress_bar=False)  # fmt: skip
    except ValueError as exc:
        # torch's distributions refuse a NaN or inf mean or std with the whole tensor in the message
        # (dozens of lines): a diverged run, from hyperparameters no single bound can rule out.
        if "invalid values" not in str(exc):
            raise
        raise ConfigError(f"training diverged by step {model.num_timesteps}: the policy's actions are NaN or "
                          f"infinite; lower learning_rate ({spec.hyperparams['learning_rate']:g}) or "
                          "log_std_init") from None  # fmt: skip
    finally:
        if in_main and previous is not None:
            signal.signal(signal.SIGINT, previous)
    interrupted = stop["requested"]
    wall = time.perf_counter() - t0
    done = model.num_timesteps - n0
    state["wall_s"] = float(state["wall_s"]) + wall
    state["sessions"].append(
        {"steps": int(done), "wall_s": wall, "interrupted": interrupted, "command": command, "vec": vec}
    )
    if interrupted:
        path = run / "checkpoints" / f"interrupted_{model.num_timesteps}_steps.zip"
        model.save(path)
        if spec.algo != "ppo":
            model.save_replay_buffer(_replay_buffer_of(path))
        atomic_write_bytes(state_path, (json.dumps(state, indent=2) + "\n").encode())
        log(f"interrupted at {model.num_timesteps} steps; saved {path}; continue with --resume {run}")
        raise KeyboardInterrupt
    final = evaluate_now(model, spec, model.num_timesteps, held, run) if held is not None else {}
    model.save(run / "model.zip")
    # No wall time in the policy (summary.json has it): the same command and seed give the same file.
    meta = {"algo": spec.algo, "env": spec.env, "seed": spec.seed, "timesteps": int(model.num_timesteps),
            "command": command}  # fmt: skip
    to_policy(model, spec, meta).save(run / "policy.npz")
    curve = training_curve(run)
    if curve is not None:
        atomic_write_bytes(run / "training_curve.png", curve)
    steps_total = sum(s["steps"] for s in state["sessions"])
    summary = {
        "algo": spec.algo, "env": spec.env, "seed": spec.seed, "timesteps": int(model.num_timesteps),
        "wall_s": state["wall_s"], "env_steps_per_s": steps_total / state["wall_s"] if state["wall_s"] else None,
        "setup_s": state["setup_s"], "total_wall_s": state["wall_s"] + state["setup_s"],
        "sessions": state["sessions"], "final_eval": final,
        "best_eval": json.loads((run / "best.json").read_text()) if (run / "best.json").is_file() else None,
    }  # fmt: skip
    atomic_write_bytes(state_path, (json.dumps(state, indent=2) + "\n").encode())
    atomic_write_bytes(run / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    return summary


# --------------------------------------------------------------------------------------------
# CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    from mk3s_gym.cli import int_at_least as _int_at_least

    # The defaults of --algo, --env and --seed are None here and filled in by run(): with --resume a
    # flag that was given must match the run, and one left out must not be taken for a value.
    p.add_argument("--algo", choices=ALGO_CHOICES, default=None, help="algorithm (default: ppo)")
    p.add_argument(
        "--env", default=None, metavar="ID", help=f"env id (default: {CHAPTER_ENV}); one of {', '.join(ENV_IDS)}"
    )  # noqa: E501
    p.add_argument("--seed", type=_int_at_least(0, MAX_SEED), default=None,
                   help=f"seed of the agent and the env, at most {MAX_SEED} (default: 0)")  # fmt: skip
    p.add_argument("--total-timesteps", type=_int_at_least(1), default=None, metavar="N",
                   help="env steps (one trajectory each); default: the zoo entry's n_timesteps")  # fmt: skip
    p.add_argument("--conf-file", type=Path, default=None, metavar="YML",
                   help="rl-baselines3-zoo hyperparameters of --algo, keyed by env id, as "
                        "python -m rl_zoo3.train --conf-file reads them (default: configs/<algo>.yml)")  # fmt: skip
    p.add_argument("--mk3s-config", type=Path, default=None, metavar="YAML",
                   help="project-only settings keyed by env id and algorithm, which zoo's format cannot hold "
                        "(default: configs/mk3s_train.yaml)")  # fmt: skip
    # Renamed: the old file (env id -> algorithm) is split into zoo's files and mk3s_train.yaml.
    p.add_argument("--config", type=Path, default=None, help=argparse.SUPPRESS)
    p.add_argument(
        "--out", type=str, default=None, metavar="DIR", help="run directory (default: runs/<env>-<algo>-<seed>)"
    )  # noqa: E501
    p.add_argument(
        "--resume", type=Path, default=None, metavar="DIR",
        help="continue the run in DIR to its total step count, with its config.yaml; --algo, --env, --seed, "
             "--total-timesteps, --conf-file, --mk3s-config and --out may be given only as the run has them",
    )  # fmt: skip
    p.add_argument("--vec", choices=VEC_BACKENDS, default="native",
                   help="vector env: the env's native one, one batched call per step (default), or SB3's "
                        "DummyVecEnv of single envs (same observations and rewards)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def check_resume_flags(args: argparse.Namespace, spec: RunSpec, run_dir: Path) -> None:
    """Refuse a flag given with ``--resume`` whose value differs from the resumed run's.

    The run continues as its config.yaml has it; before, such flags were silently ignored.
    ``--vec`` may differ: both vector envs give the same steps, and each session records its own.
    """
    from mk3s_gym.agents.config import extras_values, zoo_values

    for flag, given, was in (("--algo", args.algo, spec.algo), ("--env", args.env, spec.env),
                             ("--seed", args.seed, spec.seed),
                             ("--total-timesteps", args.total_timesteps, spec.total_timesteps)):  # fmt: skip
        if given is not None and given != was:
            raise ConfigError(f"{flag} {given} conflicts with the resumed run's {was}; drop it or start a new run")
    if args.out is not None and Path(args.out).resolve() != run_dir.resolve():
        raise ConfigError(f"--out {args.out} conflicts with --resume {run_dir}: a run resumes in its own directory; "
                          "drop --out")  # fmt: skip
    for flag, path, values in (("--conf-file", args.conf_file, zoo_values),
                               ("--mk3s-config", args.mk3s_config, extras_values)):  # fmt: skip
        if path is None:
            continue
        got = values(path, spec.algo, spec.env)
        if got is None:
            raise ConfigError(f"{flag} {path} has no entry for the resumed run's {spec.env}; "
                              "drop it or start a new run")  # fmt: skip
        for key, value in got.items():
            if spec.hyperparams[key] != value:
                raise ConfigError(f"{flag} {path} conflicts with the resumed run's {key} = {spec.hyperparams[key]!r} "
                                  f"(the file gives {value!r}); drop it or start a new run")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from mk3s_gym.agents.config import load_config, resolve

    argv = getattr(args, "argv", None)
    if argv is None:
        argv = sys.argv[2:] if sys.argv[1:2] == ["train"] else sys.argv[1:]
    command = "mk3s train " + " ".join(argv)
    try:
        if getattr(args, "config", None) is not None:
            raise ConfigError(
                f"--config {args.config} is gone: the hyperparameters are rl-baselines3-zoo files now; pass "
                f"--conf-file configs/{args.algo or 'ppo'}.yml (zoo's format) and --mk3s-config "
                "configs/mk3s_train.yaml (the project-only settings); docs/training.md"
            )
        if args.resume is not None:
            run_dir = args.resume
            if not (run_dir / "config.yaml").is_file():
                raise ConfigError(f"--resume {run_dir}: no config.yaml there (not a run directory of mk3s train)")
            spec = RunSpec.from_yaml(run_dir / "config.yaml")
            check_resume_flags(args, spec, run_dir)
            if latest_checkpoint(run_dir) is None:  # before the env is built: nothing to continue from
                raise ConfigError(f"--resume {run_dir}: no checkpoint in {run_dir / 'checkpoints'}; "
                                  "start a new run instead")  # fmt: skip
            if not args.no_progress:
                print(f"mk3s train: {spec.algo} on {spec.env}, {spec.total_timesteps} steps", file=sys.stderr)
            summary = train(spec, run_dir, resume=True, progress=not args.no_progress, command=command, vec=args.vec)
        else:
            algo = args.algo or "ppo"
            env_id = args.env or CHAPTER_ENV
            seed = 0 if args.seed is None else args.seed
            if env_id not in ENV_IDS:
                raise ConfigError(f"--env {env_id!r} is not an env id; valid: {', '.join(ENV_IDS)}")
            cfg = load_config(algo, args.conf_file, args.mk3s_config)
            if env_id not in cfg:
                where = args.conf_file or f"configs/{algo}.yml"
                raise ConfigError(f"{where}: no entry for {env_id} (rl-zoo3 needs one too)")
            hp = resolve(cfg, env_id, algo)
            total = args.total_timesteps or hp["total_timesteps"]
            spec = RunSpec(algo, env_id, seed, total, hp)
            short = env_id.split("/")[-1].split("-")[0].lower()
            run_dir = Path("runs") / f"{short}-{algo}-{seed}" if args.out is None else Path(args.out)
            try:  # before any work: a file, an empty path or an unwritable place is exit 2 at once
                prepare_output_dir(args.out if args.out is not None else run_dir)
            except OutputDirError as exc:
                raise ConfigError(str(exc)) from None
            if (run_dir / "model.zip").exists() or latest_checkpoint(run_dir) is not None:
                raise ConfigError(f"--out {run_dir} already holds a run; use --resume {run_dir} or another --out")
            print(f"mk3s train: {spec.algo} on {spec.env}, {total} steps -> {run_dir}/", file=sys.stderr)
            summary = train(spec, run_dir, progress=not args.no_progress, command=command, vec=args.vec)
    except ConfigError as exc:
        print(f"mk3s train: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    ev = summary["final_eval"]
    print(
        f"trained {summary['timesteps']} steps in {summary['wall_s']:.1f} s "
        f"({summary['env_steps_per_s']:.0f} env steps/s)"
        + (f"; held-out: mean reward {ev['mean_reward']:.4f}, constraints kept {100 * ev['constraints_kept']:.0f} %, "
           f"median regret vs analytical {100 * ev['median_regret_vs_analytic']:.2f} %" if ev else "")
        + f"\nwrote {run_dir}/model.zip and policy.npz"
    )  # fmt: skip
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from mk3s_gym.cli import OneLineParser  # the cli imports this module

    p = OneLineParser(prog="mk3s train", description=(__doc__ or "").splitlines()[0])
    add_arguments(p)
    args = p.parse_args(argv)
    args.argv = list(argv) if argv is not None else sys.argv[1:]
    return run(args)


if __name__ == "__main__":
    raise SystemExit(main())
