"""Agent hyperparameters: ``configs/agents.yaml``, keyed by env id then algorithm (rl-baselines3-zoo style).

The loader rejects unknown keys and checks every value's type; an entry's
missing keys take the defaults below.  :func:`resolve` gives the complete
mapping that ``mk3s train`` saves next to its model.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from mk3s_gym import ENV_IDS
from mk3s_gym.config import ConfigError

ALGO_NAMES = ("ppo", "sac", "td3")

# Keys of ours (not SB3 constructor arguments), for every algorithm.
_COMMON: dict[str, Any] = {
    "n_envs": 1,  # sub-envs of the native vector env (or DummyVecEnv with --vec dummy)
    "total_timesteps": 20_000,  # the default of --total-timesteps
    "net_arch": [64, 64],  # hidden layers of the actor (and of the critic)
    "activation": "tanh",  # tanh | relu
    "eval_freq": 2_000,  # env steps between held-out evaluations (0: none)
    "eval_tasks": 50,  # held-out validation tasks per evaluation (RandomPath)
    "checkpoint_freq": 5_000,  # env steps between checkpoints
    "obs_stats_tasks": 2_000,  # training tasks that fix the observation normaliser
    "pretrain_tasks": 0,  # training tasks labelled with analytical settings for cloning (0: none)
    "pretrain_epochs": 100,
    "pretrain_lr": 1.0e-3,
    "pretrain_workers": 2,
    # "arc": residual policy on the arc-speed prior (mk3s_gym.policy.prior_action); "none": plain
    "prior": "none",
    "prior_accel_fraction": 0.8,  # share of the joint limits the prior's arcs use (RandomPath plans with 0.8)
}
_DEFAULTS: dict[str, dict[str, Any]] = {
    "ppo": {
        **_COMMON,
        "learning_rate": 3.0e-4,
        "n_steps": 256,
        "batch_size": 64,
        "n_epochs": 10,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "clip_range": 0.2,
        "ent_coef": 0.0,
        "vf_coef": 0.5,
        "max_grad_norm": 0.5,
        "log_std_init": -1.0,
        # Initial log std of the three pole entries (the v_t entries use log_std_init): the
        # reward falls off a cliff just above the best v_t, but the poles need a wide search.
        "pole_log_std_init": -1.0,
        # "mlp": one MLP on the whole observation (fixed K); "corner": the per-corner network
        # (mk3s_gym.corner_policy: any corner count; needs prior "arc").  net_arch is then the critic's.
        "policy": "mlp",
        "corner_hidden": 64,  # H: per-corner and pooled feature width
        "corner_convs": 2,  # width-3 convolutions over the corner sequence
        # The corner policy clones the analytical settings scaled by these (v_t in m/s, pole
        # magnitudes): the analytical poles sit on a constraint's boundary, and a clone that
        # misses them by a few per cent on the fast side saturates; slightly slower poles
        # and corners keep it inside (docs/training.md).
        "pretrain_vt_scale": 1.0,
        "pretrain_pole_scale": 1.0,
    },
    "sac": {
        **_COMMON,
        "activation": "relu",
        "learning_rate": 3.0e-4,
        "buffer_size": 100_000,
        "learning_starts": 500,
        "batch_size": 256,
        "tau": 0.005,
        "gamma": 0.99,
        "train_freq": 1,
        "gradient_steps": 1,
        "ent_coef": "auto",
        "log_std_init": -3.0,
    },
    "td3": {
        **_COMMON,
        "activation": "relu",
        "learning_rate": 1.0e-3,
        "buffer_size": 100_000,
        "learning_starts": 500,
        "batch_size": 256,
        "tau": 0.005,
        "gamma": 0.99,
        "train_freq": 1,
        "gradient_steps": 1,
        "policy_delay": 2,
        "target_policy_noise": 0.2,
        "target_noise_clip": 0.5,
        "action_noise_sigma": 0.1,
    },
}
# Keys whose value must be a positive integer (the rest of the ints may be 0).
_POSITIVE = {"n_envs", "total_timesteps", "eval_tasks", "checkpoint_freq", "n_steps", "batch_size", "n_epochs",
             "buffer_size", "train_freq", "gradient_steps", "policy_delay", "pretrain_epochs", "obs_stats_tasks",
             "pretrain_workers", "corner_hidden"}  # fmt: skip


def defaults(algo: str) -> dict[str, Any]:
    """A copy of the default hyperparameters of ``algo``."""
    if algo not in _DEFAULTS:
        raise ConfigError(f"algo = {algo!r}; valid: {', '.join(ALGO_NAMES)}")
    return {k: (list(v) if isinstance(v, list) else v) for k, v in _DEFAULTS[algo].items()}


def _check(key: str, value: Any, default: Any, where: str) -> Any:
    if isinstance(default, bool) or isinstance(value, bool):
        raise ConfigError(f"{where}.{key} = {value!r}: booleans are not hyperparameters here")
    if key == "ent_coef" and isinstance(default, str) and isinstance(value, str):
        if value == "auto" or value.startswith("auto_"):
            return value
        raise ConfigError(f"{where}.{key} = {value!r} must be a number, 'auto' or 'auto_<init>'")
    if isinstance(default, int) and not isinstance(default, bool):
        if not isinstance(value, int):
            raise ConfigError(f"{where}.{key} = {value!r} must be an integer")
        if value < (1 if key in _POSITIVE else 0):
            raise ConfigError(f"{where}.{key} = {value} must be >= {1 if key in _POSITIVE else 0}")
        return value
    if isinstance(default, float):
        if not isinstance(value, (int, float)):
            hint = " (write floats as 1.0e-3: PyYAML reads 1e-3 as a string)" if isinstance(value, str) else ""
            raise ConfigError(f"{where}.{key} = {value!r} must be a number{hint}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}.{key} = {value!r} must be finite")
        if key in ("prior_accel_fraction", "pretrain_vt_scale", "pretrain_pole_scale") and not 0 < value <= 1:
            raise ConfigError(f"{where}.{key} = {value} must be in (0, 1]")
        if key not in ("log_std_init", "pole_log_std_init") and value < 0:
            raise ConfigError(f"{where}.{key} = {value} must be >= 0")
        return float(value)
    if isinstance(default, list):
        if not (isinstance(value, list) and value and all(isinstance(x, int) and not isinstance(x, bool) and x > 0
                                                         for x in value)):  # fmt: skip
            raise ConfigError(f"{where}.{key} = {value!r} must be a non-empty list of positive integers")
        return list(value)
    if key == "prior":
        if value not in ("none", "arc"):
            raise ConfigError(f"{where}.{key} = {value!r}; valid: 'none', 'arc'")
        return value
    if key == "policy":
        if value not in ("mlp", "corner"):
            raise ConfigError(f"{where}.{key} = {value!r}; valid: 'mlp', 'corner'")
        return value
    if key == "activation":
        if value not in ("tanh", "relu"):
            raise ConfigError(f"{where}.{key} = {value!r}; valid: 'tanh', 'relu'")
        return value
    if isinstance(default, str):
        if not isinstance(value, (str, int, float)):
            raise ConfigError(f"{where}.{key} = {value!r} must be a string or a number")
        return value
    raise ConfigError(f"{where}.{key}: no type known")  # pragma: no cover


def parse_agents(doc: Any, where: str) -> dict[str, dict[str, dict[str, Any]]]:
    """Validate a whole agents config mapping ``{env_id: {algo: {key: value}}}``."""
    if not isinstance(doc, Mapping):
        raise ConfigError(f"{where}: expected a mapping of env ids, got {type(doc).__name__}")
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for env_id, algos in doc.items():
        if env_id not in ENV_IDS:
            raise ConfigError(f"{where}: unknown env id {env_id!r}; valid: {', '.join(ENV_IDS)}")
        if not isinstance(algos, Mapping):
            raise ConfigError(f"{where}.{env_id}: expected a mapping of algorithms")
        out[env_id] = {}
        for algo, hp in algos.items():
            if algo not in ALGO_NAMES:
                raise ConfigError(f"{where}.{env_id}: unknown algorithm {algo!r}; valid: {', '.join(ALGO_NAMES)}")
            hp = hp or {}
            if not isinstance(hp, Mapping):
                raise ConfigError(f"{where}.{env_id}.{algo}: expected a mapping of hyperparameters")
            base = _DEFAULTS[algo]
            entry = {}
            for key, value in hp.items():
                if key not in base:
                    raise ConfigError(
                        f"{where}.{env_id}.{algo}: unknown key {key!r}; valid: {', '.join(sorted(base))}"
                    )
                entry[key] = _check(key, value, base[key], f"{where}.{env_id}.{algo}")
            out[env_id][algo] = entry
    return out


def load_agents(path: str | Path) -> dict[str, dict[str, dict[str, Any]]]:
    """Load and validate ``configs/agents.yaml`` (or another file of its schema)."""
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML: {str(exc).splitlines()[0]}") from None
    return parse_agents(doc or {}, str(p))


def resolve(config: Mapping[str, Mapping[str, Mapping[str, Any]]], env_id: str, algo: str) -> dict[str, Any]:
    """Defaults of ``algo`` updated with the config's entry for (env_id, algo), if any."""
    hp = defaults(algo)
    hp.update(config.get(env_id, {}).get(algo, {}))
    return hp
