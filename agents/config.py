"""Agent hyperparameters: rl-baselines3-zoo's files ``configs/{ppo,sac,td3}.yml`` plus ``configs/mk3s_train.yaml``.

``python -m rl_zoo3.train --conf-file configs/ppo.yml`` and ``mk3s train`` read
the same zoo files: one per algorithm, keyed by env id, in zoo's own keys
(``n_timesteps``, ``policy``, ``n_envs``, ``policy_kwargs`` as zoo's string,
``env_wrapper``, ``noise_type`` / ``noise_std`` and the SB3 constructor's
keywords).  What zoo's format cannot hold (zoo passes every key it does not
consume to the algorithm's constructor) is in ``configs/mk3s_train.yaml``, keyed
by env id then algorithm: the held-out evaluation, the fixed observation
normaliser, behaviour cloning, the per-corner policy and the poles' own
exploration std.

Both loaders reject unknown keys and check every value's type and range (:data:`LOG_STD_RANGE`,
:data:`MAX_SAMPLES`, :data:`MAX_ENVS`, ...; docs/training.md), and PPO's ``batch_size`` against its
rollout, with a one-line :class:`~mk3s_gym.config.ConfigError`, before ``mk3s train`` writes anything.
:func:`resolve` turns an entry into the flat mapping that ``mk3s train`` runs with and saves as its run's
``config.yaml`` (keys of :func:`keys`).  A key that an entry leaves out takes
SB3's default for the SB3 keys, as in zoo, or the project default of
``_PROJECT`` for the keys of ``mk3s_train.yaml``; ``n_timesteps``, ``policy``
and ``policy_kwargs``' ``net_arch`` are required.
"""

from __future__ import annotations

import ast
import functools
import inspect
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from mk3s_gym import ENV_IDS
from mk3s_gym.config import ConfigError
from mk3s_gym.tasks import TRAIN_TASK_SEEDS

ALGO_NAMES = ("ppo", "sac", "td3")
#: File names of the built-in configs (package ``mk3s_gym.configs``, the repository's ``configs/``).
ZOO_FILES = {algo: f"{algo}.yml" for algo in ALGO_NAMES}
EXTRAS_FILE = "mk3s_train.yaml"
#: The zoo ``env_wrapper`` that is the ``"arc"`` prior (a residual policy on the arc-speed limit).
ARC_WRAPPER = "mk3s_gym.agents.common.ArcPriorWrapper"
#: The only ``policy`` of a zoo entry that mk3s train takes (``policy: corner`` of mk3s_train.yaml swaps it).
ZOO_POLICY = "MlpPolicy"

# Value kinds: "pos" int >= 1, "int" int >= 0, "float" finite >= 0, "unit" in (0, 1], "frac" in [0, 1],
# "log_std" in [LOG_STD_RANGE], "arch" non-empty list of positive ints (at most MAX_LAYERS of at most
# MAX_WIDTH); the rest are choices or special cases of _check.  Ints may also have an upper bound (_MAX).
_HEAD = (("n_envs", "pos"), ("total_timesteps", "pos"), ("net_arch", "arch"), ("activation", "activation"),
         ("eval_freq", "int"), ("eval_tasks", "pos"), ("checkpoint_freq", "pos"), ("obs_stats_tasks", "pos"),
         ("pretrain_tasks", "int"), ("pretrain_epochs", "pos"), ("pretrain_lr", "float"),
         ("pretrain_workers", "pos"), ("prior", "prior"), ("prior_accel_fraction", "unit"))  # fmt: skip
_OFF_POLICY = (("learning_rate", "float"), ("buffer_size", "pos"), ("learning_starts", "int"),
               ("batch_size", "pos"), ("tau", "unit"), ("gamma", "frac"), ("train_freq", "pos"),
               ("gradient_steps", "pos"))  # fmt: skip
#: Every resolved key and its kind, in the order of a run's config.yaml.
_KINDS: dict[str, dict[str, str]] = {
    "ppo": dict(_HEAD + (
        ("learning_rate", "float"), ("n_steps", "pos"), ("batch_size", "pos"), ("n_epochs", "pos"),
        ("gamma", "frac"), ("gae_lambda", "frac"), ("clip_range", "float"), ("ent_coef", "float"),
        ("vf_coef", "float"), ("max_grad_norm", "float"), ("log_std_init", "log_std"),
        ("pole_log_std_init", "log_std"),
        ("policy", "policy"), ("corner_hidden", "pos"), ("corner_convs", "int"), ("pretrain_vt_scale", "unit"),
        ("pretrain_pole_scale", "unit"), ("pretrain_labels", "labels"), ("residual_log_range", "log_range"),
        ("pole_prior", "pole_prior"), ("plannable", "bool"),
    )),
    "sac": dict(_HEAD + _OFF_POLICY + (("ent_coef", "ent_coef"), ("log_std_init", "log_std"))),
    "td3": dict(_HEAD + _OFF_POLICY + (("policy_delay", "pos"), ("target_policy_noise", "float"),
                                       ("target_noise_clip", "float"), ("action_noise_sigma", "float"))),
}  # fmt: skip
#: Initial log std of the Gaussian policies (action units): SB3's SAC clamps its log std to this range,
#: std 2e-9 to 7.4; beyond e^2 the actions of [-1, 1] are noise, and exp(1000) is inf (NaN actions).
LOG_STD_RANGE = (-20.0, 2.0)
#: Samples a buffer may hold: PPO's rollout (n_steps * n_envs) and SAC's and TD3's replay buffer
#: (buffer_size) and mini-batch.  About 1.5 kB a sample on the v1 observation (349 float32), 3 kB in
#: a replay buffer (obs and next obs): 1.5 to 3 GB; SB3's default replay buffer (1e6) fits.
MAX_SAMPLES = 2**20
MAX_ENVS = 1024  # sub-envs, stepped in this one process
MAX_WIDTH, MAX_LAYERS = 4096, 16  # hidden layers (net_arch, corner_hidden): a 4096 x 4096 layer is 64 MB
#: Upper bounds of int keys, with why: beyond them a run dies of memory or of a numpy error after
#: writing its run directory (the task seeds), so the loader says so first.
_MAX: dict[str, tuple[int, str]] = {
    "n_envs": (MAX_ENVS, "sub-envs stepped in one process"),
    "n_steps": (MAX_SAMPLES, "the rollout buffer holds n_steps * n_envs samples"),
    "buffer_size": (MAX_SAMPLES, "replay buffer samples held in memory"),
    "batch_size": (MAX_SAMPLES, "samples per mini-batch"),
    "obs_stats_tasks": (TRAIN_TASK_SEEDS[1] - TRAIN_TASK_SEEDS[0], "distinct training tasks"),
    "pretrain_tasks": (TRAIN_TASK_SEEDS[1] - TRAIN_TASK_SEEDS[0], "distinct training tasks"),
    "eval_tasks": (10_000, "validation tasks solved and simulated at every evaluation"),
    "pretrain_workers": (64, "worker processes started at once"),
    "corner_hidden": (MAX_WIDTH, "feature width"),
    "corner_convs": (MAX_LAYERS, "convolution layers"),
}
#: Keys that are SB3 constructor keywords under the same name in a zoo entry.
SB3_KEYS: dict[str, tuple[str, ...]] = {
    "ppo": ("learning_rate", "n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "clip_range", "ent_coef",
            "vf_coef", "max_grad_norm"),
    "sac": tuple(k for k, _ in _OFF_POLICY) + ("ent_coef",),
    "td3": tuple(k for k, _ in _OFF_POLICY) + ("policy_delay", "target_policy_noise", "target_noise_clip"),
}  # fmt: skip
# Project-only settings (mk3s_train.yaml) and their defaults: zoo has no key for them.
_PROJECT_COMMON: dict[str, Any] = {
    "eval_freq": 2_000,  # env steps between held-out evaluations (0: none); zoo: --eval-freq
    "eval_tasks": 50,  # held-out validation tasks per evaluation (RandomPath); zoo: --eval-episodes
    "checkpoint_freq": 5_000,  # env steps between checkpoints; zoo: --save-freq
    "obs_stats_tasks": 2_000,  # training tasks that fix the observation normaliser
    "pretrain_tasks": 0,  # training tasks labelled with analytical settings for cloning (0: none)
    "pretrain_epochs": 100,
    "pretrain_lr": 1.0e-3,
    "pretrain_workers": 2,
}
_PROJECT: dict[str, dict[str, Any]] = {
    "ppo": {
        **_PROJECT_COMMON,
        # Initial log std of the three pole entries (the v_t entries use policy_kwargs' log_std_init):
        # the reward falls off a cliff just above the best v_t, but the poles need a wide search.
        "pole_log_std_init": -1.0,
        # "mlp": one MLP on the whole observation (fixed K); "corner": the per-corner network
        # (mk3s_gym.corner_policy: any corner count; needs the arc prior).  net_arch is then the critic's.
        "policy": "mlp",
        "corner_hidden": 64,  # H: per-corner and pooled feature width
        "corner_convs": 2,  # width-3 convolutions over the corner sequence
        # The corner policy clones the analytical settings scaled by these (v_t in m/s, pole
        # magnitudes): the analytical poles sit on a constraint's boundary, and a clone that
        # misses them by a few per cent on the fast side saturates; slightly slower poles
        # and corners keep it inside (docs/training.md).
        "pretrain_vt_scale": 1.0,
        "pretrain_pole_scale": 1.0,
        # "analytic": clone the analytical settings; "family": the best simulated member of the
        # family around the priors (agents/dataset.py; corner policy only).
        "pretrain_labels": "analytic",
        # The corner policy's output range [-1, 1] spans v_t x exp(+-a) and each pole x exp(+-b)
        # for [a, b]; null: the action itself (the network's output is added in action units).
        "residual_log_range": None,
        # The poles' prior (mu1, mu2, gamma magnitudes, 1/s) that their output is relative to;
        # null: action 0 (about 32 1/s).
        "pole_prior": None,
        # Lower the corner policy's v_t where a line cannot join two corner speeds (at inference).
        "plannable": False,
    },
    "sac": dict(_PROJECT_COMMON),
    "td3": dict(_PROJECT_COMMON),
}
# Where a resolved key that is not a project setting is written in a zoo entry (for the hints).
_ZOO_SPELLING = {"total_timesteps": "n_timesteps", "net_arch": "policy_kwargs' net_arch",
                 "activation": "policy_kwargs' activation_fn", "log_std_init": "policy_kwargs' log_std_init",
                 "prior": f"env_wrapper: {ARC_WRAPPER}", "prior_accel_fraction": "env_wrapper's accel_fraction",
                 "action_noise_sigma": "noise_type: normal with noise_std"}  # fmt: skip
# How errors name a resolved key in a zoo entry.
_SHOWN = {"total_timesteps": "n_timesteps", "net_arch": "policy_kwargs.net_arch",
          "activation": "policy_kwargs.activation_fn", "log_std_init": "policy_kwargs.log_std_init",
          "prior_accel_fraction": "env_wrapper.accel_fraction", "action_noise_sigma": "noise_std"}  # fmt: skip
# Zoo keys that mk3s train cannot honour, with the reason.
_ZOO_UNSUPPORTED = {
    "normalize": "mk3s train fixes its observation normaliser on training tasks (obs_stats_tasks in "
    "mk3s_train.yaml) and exports it with the policy; VecNormalize's running statistics are not",
    "frame_stack": "episodes are one step long: there is nothing to stack",
    "callback": "mk3s train has its own callbacks (held-out evaluation, checkpoints, Ctrl-C)",
    "vec_env_wrapper": "mk3s train builds its vector env itself (--vec)",
    "env_kwargs": "mk3s train builds the env id as registered (RandomPath: on the training task range)",
    "monitor_kwargs": "mk3s train logs its own episode statistics",
    "replay_buffer_class": "mk3s train uses SB3's default replay buffer",
    "replay_buffer_kwargs": "mk3s train uses SB3's default replay buffer",
    "normalize_kwargs": "see normalize",
}
_ACTIVATIONS = {"Tanh": "tanh", "ReLU": "relu"}  # torch.nn class names (as in zoo's policy_kwargs) -> ours


def keys(algo: str) -> tuple[str, ...]:
    """The keys of a resolved entry of ``algo`` (a run's ``config.yaml`` hyperparams), in order."""
    _algo(algo)
    return tuple(_KINDS[algo])


def _algo(algo: str) -> None:
    if algo not in ALGO_NAMES:
        raise ConfigError(f"algo = {algo!r}; valid: {', '.join(ALGO_NAMES)}")


@functools.cache
def _sb3_defaults(algo: str) -> dict[str, Any]:
    """SB3's own defaults of the keys a zoo entry may leave out, as zoo gets them: from the constructors."""
    import torch.nn as nn
    from mk3s_gym.agents.common import ALGOS, ArcPriorWrapper

    cls = ALGOS[algo]
    sig = inspect.signature(cls.__init__).parameters
    out = {k: sig[k].default for k in SB3_KEYS[algo]}
    pol = inspect.signature(cls.policy_aliases[ZOO_POLICY].__init__).parameters
    act = pol["activation_fn"].default
    names = {nn.Tanh: "tanh", nn.ReLU: "relu"}
    assert act in names, act
    out["activation"] = names[act]
    if "log_std_init" in _KINDS[algo]:
        out["log_std_init"] = pol["log_std_init"].default
    if algo == "td3":
        out["action_noise_sigma"] = 0.0  # SB3's TD3 explores without noise unless it is given some
    out["n_envs"] = 1  # zoo's default
    out["prior"] = "none"
    out["prior_accel_fraction"] = inspect.signature(ArcPriorWrapper.__init__).parameters["accel_fraction"].default
    return out


def defaults(algo: str) -> dict[str, Any]:
    """A copy of the defaults of ``algo``'s keys: SB3's (zoo entries) and the project's (mk3s_train.yaml).

    ``total_timesteps`` and ``net_arch`` have none: a zoo entry must give them.
    """
    _algo(algo)
    merged = {**_sb3_defaults(algo), **_PROJECT[algo]}
    return {k: _check(k, merged[k], _KINDS[algo][k], "defaults") for k in _KINDS[algo] if k in merged}


# --------------------------------------------------------------------------------------------
# Values


def _check(key: str, value: Any, kind: str, where: str) -> Any:
    """``value`` of ``key`` validated against ``kind``, normalised (ints of float keys become floats)."""
    w = f"{where}.{key}"
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{w} = {value!r} must be true or false")
        return value
    if kind in ("log_range", "pole_prior"):
        n, lo, hi, what = (2, 0.0, 5.0, "ln ratios in (0, 5]") if kind == "log_range" else (
            3, 1.0, 1000.0, "pole magnitudes in [1, 1000] 1/s")  # fmt: skip
        if value is None:
            return None
        ok = isinstance(value, list) and len(value) == n and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and
            (lo < x <= hi if kind == "log_range" else lo <= x <= hi) for x in value)  # fmt: skip
        if not ok:
            raise ConfigError(f"{w} = {value!r} must be null or a list of {n} {what}")
        return [float(x) for x in value]
    if isinstance(value, bool):
        raise ConfigError(f"{w} = {value!r}: booleans are not hyperparameters here")
    if kind == "ent_coef" and isinstance(value, str):
        if value == "auto":
            return value
        # SB3 asserts on an initial value <= 0 and float()s the rest bare: say so here, before the run
        init = value.removeprefix("auto_") if value.startswith("auto_") else None
        try:
            ok = init is not None and math.isfinite(float(init)) and float(init) > 0
        except ValueError:
            ok = False
        if ok:
            return value
        raise ConfigError(f"{w} = {value!r} must be a number >= 0, 'auto' or 'auto_<init>' with an init > 0")
    if kind in ("pos", "int"):
        least = 1 if kind == "pos" else 0
        if not isinstance(value, int):
            raise ConfigError(f"{w} = {value!r} must be an integer")
        most, why = _MAX.get(key.rsplit(".", 1)[-1], (None, ""))
        if value < least or (most is not None and value > most):
            valid = f">= {least}" if most is None else f"in [{least}, {most}] ({why})"
            raise ConfigError(f"{w} = {value} must be {valid}")
        return value
    if kind in ("float", "log_std", "unit", "frac", "ent_coef"):
        if not isinstance(value, (int, float)):
            hint = ""
            if isinstance(value, str):
                hint = " (write floats as 1.0e-3: PyYAML reads 1e-3 as a string)"
                if value.startswith("lin_"):
                    hint = " (mk3s train takes constant values, not rl-zoo3's lin_<value> schedules)"
            raise ConfigError(f"{w} = {value!r} must be a number{hint}")
        if not math.isfinite(value):
            raise ConfigError(f"{w} = {value!r} must be finite")
        if kind == "unit" and not 0 < value <= 1:
            raise ConfigError(f"{w} = {value} must be in (0, 1]")
        if kind == "frac" and not 0 <= value <= 1:
            raise ConfigError(f"{w} = {value} must be in [0, 1]")
        lo, hi = LOG_STD_RANGE
        if kind == "log_std" and not lo <= value <= hi:
            raise ConfigError(f"{w} = {value} must be in [{lo:g}, {hi:g}] (a std from {math.exp(lo):.0e} to "
                              f"{math.exp(hi):.1f} action units)")  # fmt: skip
        if kind in ("float", "ent_coef") and value < 0:
            raise ConfigError(f"{w} = {value} must be >= 0")
        return float(value)
    if kind == "arch":
        if not (isinstance(value, list) and 0 < len(value) <= MAX_LAYERS and all(
                isinstance(x, int) and not isinstance(x, bool) and 0 < x <= MAX_WIDTH for x in value)):  # fmt: skip
            raise ConfigError(f"{w} = {value!r} must be a list of 1 to {MAX_LAYERS} layer widths in [1, {MAX_WIDTH}]")
        return list(value)
    choices = {"prior": ("none", "arc"), "policy": ("mlp", "corner"), "activation": ("tanh", "relu"),
               "labels": ("analytic", "family")}[kind]  # fmt: skip
    if value not in choices:
        raise ConfigError(f"{w} = {value!r}; valid: {', '.join(repr(c) for c in choices)}")
    return value


def check_resolved(hp: Any, algo: str, where: str) -> dict[str, Any]:
    """Validate a resolved mapping (a run's ``config.yaml`` hyperparams); missing keys take :func:`defaults`."""
    _algo(algo)
    if not isinstance(hp, Mapping):
        raise ConfigError(f"{where}: expected a mapping of hyperparameters")
    kinds = _KINDS[algo]
    for key in hp:
        if key not in kinds:
            raise ConfigError(f"{where}: unknown key {key!r}; valid: {', '.join(kinds)}")
    merged = {**defaults(algo), **hp}
    missing = [k for k in kinds if k not in merged]
    if missing:
        raise ConfigError(f"{where}: missing {', '.join(missing)}")
    out = {k: _check(k, merged[k], kinds[k], where) for k in kinds}
    _check_together(out, algo, where)
    return out


def _divisors_near(n: int, b: int) -> list[int]:
    """The divisors of ``n`` (>= 2) just below and just above ``b``."""
    divs = sorted({d for i in range(1, math.isqrt(n) + 1) if n % i == 0 for d in (i, n // i)} - {1})
    below, above = [d for d in divs if d < b], [d for d in divs if d > b]
    return below[-1:] + above[:1]


def _check_together(hp: Mapping[str, Any], algo: str, where: str, given: Any = None) -> None:
    """The checks of several keys at once (``hp``: checked values, PPO's rollout keys all present;
    ``given``: the keys the entry sets, the others named as defaults)."""
    if algo != "ppo":
        return

    def shown(k: str) -> str:
        return f"{hp[k]}" if given is None or k in given else f"{hp[k]} (the default)"

    rollout = hp["n_steps"] * hp["n_envs"]
    what = f"n_steps * n_envs = {shown('n_steps')} * {shown('n_envs')} = {rollout}"
    if rollout > MAX_SAMPLES:
        raise ConfigError(f"{where}: {what} must be <= {MAX_SAMPLES} (2**20 samples of PPO's rollout buffer, "
                          "held in memory)")  # fmt: skip
    # SB3 asserts batch_size > 1 (advantage normalisation) and silently shrinks one larger than the
    # rollout; one that does not divide it trains with a shorter last mini-batch, as in rl-zoo (SB3 warns).
    b = hp["batch_size"]
    if b < 2 or b > rollout:
        near = [d for d in _divisors_near(rollout, b) if d <= rollout]
        hint = f"e.g. {' or '.join(map(str, near))}" if near else "n_steps * n_envs must be at least 2 for one"
        raise ConfigError(f"{where}.batch_size = {shown('batch_size')} must be in [2, {what}] ({hint})")


# --------------------------------------------------------------------------------------------
# rl-zoo3's files


def _literal(node: ast.expr, where: str) -> Any:
    try:
        return ast.literal_eval(node)
    except ValueError:
        raise ConfigError(f"{where} = {ast.unparse(node)!r} must be a literal (a number or a list)") from None


def _policy_kwargs(value: Any, algo: str, where: str) -> dict[str, Any]:
    """zoo's ``policy_kwargs`` (the string ``"dict(net_arch=[64, 64], ...)"`` or a mapping) -> resolved keys.

    The string is parsed, not evaluated: ``dict(...)`` of literals, and ``activation_fn=nn.Tanh``
    or ``nn.ReLU``, which is what zoo's ``eval`` of it can see as ``nn``.
    """
    valid = ("net_arch", "activation_fn") + (("log_std_init",) if "log_std_init" in _KINDS[algo] else ())
    items: dict[str, Any] = {}
    if isinstance(value, str):
        try:
            node = ast.parse(value.strip(), mode="eval").body
        except SyntaxError:
            raise ConfigError(f"{where} = {value!r} is not a Python expression") from None
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict"
                and not node.args and all(kw.arg for kw in node.keywords)):  # fmt: skip
            raise ConfigError(f"{where} = {value!r} must be written dict(key=value, ...)")
        for kw in node.keywords:
            assert kw.arg is not None
            v = kw.value
            if kw.arg == "activation_fn":
                if not (isinstance(v, ast.Attribute) and isinstance(v.value, ast.Name) and v.value.id == "nn"
                        and v.attr in _ACTIVATIONS):  # fmt: skip
                    raise ConfigError(f"{where}.activation_fn = {ast.unparse(v)}; valid: nn.Tanh, nn.ReLU")
                items[kw.arg] = _ACTIVATIONS[v.attr]
            else:
                items[kw.arg] = _literal(v, f"{where}.{kw.arg}")
    elif isinstance(value, Mapping):
        items = dict(value)
        if "activation_fn" in items:
            raise ConfigError(f'{where}: activation_fn needs the string form, e.g. "dict(activation_fn=nn.ReLU)"')
    else:
        raise ConfigError(f'{where} = {value!r} must be a string such as "dict(net_arch=[64, 64])"')
    out: dict[str, Any] = {}
    for key, v in items.items():
        if key not in valid:
            raise ConfigError(f"{where}: key {key!r} is not supported by mk3s train; valid: {', '.join(valid)}")
        if key == "net_arch" and isinstance(v, dict):
            raise ConfigError(f"{where}.net_arch = {v!r}: write one list, the actor's and the critic's layers")
        out["activation" if key == "activation_fn" else key] = v
    if "net_arch" not in out:
        raise ConfigError(f"{where}: net_arch is missing (mk3s train needs the layer sizes)")
    return out


def _env_wrapper(value: Any, where: str) -> dict[str, Any]:
    """zoo's ``env_wrapper`` -> ``prior`` (and ``prior_accel_fraction``): the arc prior is the only wrapper."""
    if value is None:
        return {"prior": "none"}
    items = value if isinstance(value, list) else [value]
    if len(items) != 1:
        raise ConfigError(f"{where}: mk3s train takes one wrapper, {ARC_WRAPPER}")
    item = items[0]
    kwargs: Any = {}
    if isinstance(item, Mapping):
        if len(item) != 1:
            raise ConfigError(f"{where}: a wrapper with keyword arguments is {{name: {{key: value}}}}")
        item, kwargs = next(iter(item.items()))
        kwargs = kwargs or {}
    if item != ARC_WRAPPER:
        raise ConfigError(f"{where} = {item!r}: mk3s train takes only {ARC_WRAPPER} (the arc prior)")
    if not isinstance(kwargs, Mapping) or set(kwargs) - {"accel_fraction"}:
        raise ConfigError(f"{where}: {ARC_WRAPPER}'s keyword for mk3s train is accel_fraction only, got {kwargs!r}")
    out: dict[str, Any] = {"prior": "arc"}
    if "accel_fraction" in kwargs:
        out["prior_accel_fraction"] = kwargs["accel_fraction"]
    return out


def parse_zoo_entry(entry: Any, algo: str, where: str) -> dict[str, Any]:
    """One env's entry of ``algo``'s zoo file -> the resolved keys it sets, validated.

    Raises
    ------
    ConfigError
        Unknown or unsupported keys, wrong types, or a missing ``n_timesteps``, ``policy``
        or ``policy_kwargs`` (its ``net_arch``).
    """
    _algo(algo)
    if not isinstance(entry, Mapping):
        raise ConfigError(f"{where}: expected a mapping of hyperparameters")
    if entry and set(entry) <= set(ALGO_NAMES):
        raise ConfigError(f"{where}: keyed by algorithm as the old agents.yaml was; an rl-zoo3 file is one "
                          f"algorithm's, keyed by env id (configs/{algo}.yml)")  # fmt: skip
    kinds = _KINDS[algo]
    extras = set(_PROJECT[algo])
    valid = ["n_timesteps", "policy", "n_envs", "policy_kwargs", "env_wrapper", *SB3_KEYS[algo]]
    if algo == "td3":
        valid += ["noise_type", "noise_std"]
    out: dict[str, Any] = {}
    for key, value in entry.items():
        w = f"{where}.{key}"
        if key == "n_timesteps":
            out["total_timesteps"] = value
        elif key == "policy":
            if value != ZOO_POLICY:
                raise ConfigError(f"{w} = {value!r}: mk3s train takes {ZOO_POLICY} (the per-corner "
                                  f"network is policy: corner in {EXTRAS_FILE})")  # fmt: skip
        elif key == "policy_kwargs":
            out.update(_policy_kwargs(value, algo, w))
        elif key == "env_wrapper":
            out.update(_env_wrapper(value, w))
        elif key in ("n_envs", *SB3_KEYS[algo]):
            out[key] = value
        elif key in ("noise_type", "noise_std") and algo == "td3":
            pass  # below, as a pair
        elif key in _ZOO_UNSUPPORTED:
            raise ConfigError(f"{w}: not supported by mk3s train: {_ZOO_UNSUPPORTED[key]}")
        elif key in extras:
            raise ConfigError(f"{w}: not an rl-zoo3 key (zoo would pass it to {algo.upper()}); "
                              f"it belongs in {EXTRAS_FILE}")  # fmt: skip
        else:
            hint = f" (write it as {_ZOO_SPELLING[key]})" if key in _ZOO_SPELLING else ""
            raise ConfigError(f"{where}: unknown key {key!r}{hint}; valid: {', '.join(valid)}")
    if algo == "td3" and ("noise_type" in entry or "noise_std" in entry):
        kind, std = entry.get("noise_type"), entry.get("noise_std")
        if kind != "normal" or std is None:
            raise ConfigError(f"{where}: mk3s train's TD3 noise is noise_type: normal with a noise_std, "
                              f"got noise_type {kind!r}, noise_std {std!r}")  # fmt: skip
        out["action_noise_sigma"] = std
    checked = {k: _check(_SHOWN.get(k, k), v, kinds[k], where) for k, v in out.items()}
    for zoo_key, why in (("n_timesteps", "rl-zoo3 needs it too"), ("policy", "rl-zoo3 needs it too"),
                         ("policy_kwargs", "mk3s train needs its net_arch")):  # fmt: skip
        if zoo_key not in entry:
            raise ConfigError(f"{where}: {zoo_key} is missing ({why})")
    if algo == "ppo" and {"n_steps", "batch_size", "n_envs"} & set(checked):  # SB3's defaults agree together
        _check_together({**_sb3_defaults(algo), **checked}, algo, where, checked)
    return checked


def parse_zoo(doc: Any, algo: str, where: str) -> dict[str, dict[str, Any]]:
    """A whole zoo file of ``algo`` ``{env_id: entry}`` -> ``{env_id: resolved keys it sets}``."""
    if not isinstance(doc, Mapping):
        raise ConfigError(f"{where}: expected a mapping of env ids, got {type(doc).__name__}")
    out = {}
    for env_id, entry in doc.items():
        if env_id not in ENV_IDS:
            raise ConfigError(f"{where}: unknown env id {env_id!r}; valid: {', '.join(ENV_IDS)}")
        out[env_id] = parse_zoo_entry(entry, algo, f"{where}: {env_id}")
    return out


def parse_extras(doc: Any, where: str) -> dict[str, dict[str, dict[str, Any]]]:
    """``mk3s_train.yaml`` ``{env_id: {algo: {key: value}}}``, validated (project settings only)."""
    if not isinstance(doc, Mapping):
        raise ConfigError(f"{where}: expected a mapping of env ids, got {type(doc).__name__}")
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for env_id, algos in doc.items():
        if env_id not in ENV_IDS:
            raise ConfigError(f"{where}: unknown env id {env_id!r}; valid: {', '.join(ENV_IDS)}")
        if not isinstance(algos, Mapping):
            raise ConfigError(f"{where}: {env_id}: expected a mapping of algorithms")
        out[env_id] = {}
        for algo, hp in algos.items():
            if algo not in ALGO_NAMES:
                raise ConfigError(f"{where}: {env_id}: unknown algorithm {algo!r}; valid: {', '.join(ALGO_NAMES)}")
            hp = hp or {}
            w = f"{where}: {env_id}.{algo}"
            if not isinstance(hp, Mapping):
                raise ConfigError(f"{w}: expected a mapping of settings")
            valid = _PROJECT[algo]
            entry = {}
            for key, value in hp.items():
                if key not in valid:
                    zoo = _ZOO_SPELLING.get(key, key if key in _KINDS[algo] else None)
                    hint = f" (an rl-zoo3 key: {zoo} in configs/{algo}.yml)" if zoo else ""
                    raise ConfigError(f"{w}: unknown key {key!r}{hint}; valid: {', '.join(valid)}")
                entry[key] = _check(key, value, _KINDS[algo][key], w)
            out[env_id][algo] = entry
    return out


class _YamlLoader(yaml.SafeLoader):
    """SafeLoader, but a key given twice in one mapping is an error: PyYAML silently keeps the last."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # <<: merged keys may be overridden
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                again = key in seen
                seen.add(key)
            except TypeError:  # unhashable: SafeLoader's own error says so
                continue
            if again:
                raise yaml.constructor.ConstructorError(None, None, f"the key {key!r} is given twice",
                                                        key_node.start_mark)  # fmt: skip
        return super().construct_mapping(node, deep=deep)


def _one_line(text: Any) -> str:
    return " ".join(str(text).split())


def _at(mark: Any) -> str:
    return f"line {mark.line + 1}, column {mark.column + 1}"


def parse_yaml(text: str, where: str) -> Any:
    """``text`` as YAML (plain types; an empty document is ``{}``), every error one line naming ``where``.

    PyYAML's own messages span 5 lines (a context, a problem and the text under a caret):
    this keeps the problem and both positions.
    """
    try:
        doc = yaml.load(text, Loader=_YamlLoader)  # noqa: S506  (a SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        head = f" at {_at(mark)}" if mark is not None else ""
        ctx = ""
        if exc.problem and exc.context and exc.context_mark is not None:
            ctx = f" ({_one_line(exc.context)} at {_at(exc.context_mark)})"
        problem = _one_line(exc.problem or exc.context or "unreadable")
        raise ConfigError(f"{where}: not valid YAML{head}: {problem}{ctx}") from None
    except yaml.YAMLError as exc:  # unmarked: the reader's (a control character, at a position)
        raise ConfigError(f"{where}: not valid YAML: {_one_line(exc)}") from None
    except RecursionError:  # PyYAML composes nested nodes recursively
        raise ConfigError(f"{where}: not valid YAML: lists or mappings nested too deeply to read") from None
    except (ValueError, TypeError, AttributeError, OverflowError) as exc:
        # SafeLoader's constructors raise these bare on a tagged value they cannot convert (!!int abc,
        # !!timestamp x, !!map [1])
        raise ConfigError(f"{where}: not valid YAML: a tagged value cannot be read ({_one_line(exc)[:80]})") from None
    return {} if doc is None else doc


def read_yaml(path: str | Path, what: str = "") -> Any:
    """The YAML document of the file ``path`` (:func:`parse_yaml`); a file that cannot be read is one line too."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read{what}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: cannot read{what}: not UTF-8 text (byte {exc.start})") from None
    return parse_yaml(text, str(path))


def _read(path: str | Path | None, name: str) -> tuple[Any, str]:
    """The YAML document of ``path`` (None: the built-in ``name``) and how errors name it."""
    from mk3s_gym.defaults import config_text

    if path is None:
        return parse_yaml(config_text(name), f"configs/{name}"), f"configs/{name}"
    return read_yaml(path), str(path)


def load_zoo(path: str | Path | None, algo: str) -> dict[str, dict[str, Any]]:
    """Load and validate a zoo file of ``algo`` (None: the built-in ``configs/<algo>.yml``)."""
    _algo(algo)
    doc, where = _read(path, ZOO_FILES[algo])
    return parse_zoo(doc, algo, where)


def load_extras(path: str | Path | None = None) -> dict[str, dict[str, dict[str, Any]]]:
    """Load and validate a project-settings file (None: the built-in ``configs/mk3s_train.yaml``)."""
    doc, where = _read(path, EXTRAS_FILE)
    return parse_extras(doc, where)


def load_config(
    algo: str, conf_file: str | Path | None = None, extras: str | Path | None = None
) -> dict[str, dict[str, dict[str, Any]]]:
    """``{env_id: {algo: entry}}`` of one zoo file and a project-settings file (None: the built-in ones).

    Only the env ids of the zoo file get an entry: as zoo, mk3s train has no hyperparameters for the others.
    """
    zoo = load_zoo(conf_file, algo)
    more = load_extras(extras)
    return {env_id: {algo: {**hp, **more.get(env_id, {}).get(algo, {})}} for env_id, hp in zoo.items()}


def zoo_values(path: str | Path | None, algo: str, env_id: str) -> dict[str, Any] | None:
    """Every resolved key that a zoo file decides for (env_id, algo): its entry's, SB3's defaults for the
    rest (the keys of ``mk3s_train.yaml`` aside); None: the file has no entry for env_id."""
    entry = load_zoo(path, algo).get(env_id)
    if entry is None:
        return None
    d = defaults(algo)
    return {k: entry[k] if k in entry else d[k] for k in _KINDS[algo] if k not in _PROJECT[algo]}


def extras_values(path: str | Path | None, algo: str, env_id: str) -> dict[str, Any]:
    """Every key of ``mk3s_train.yaml`` for (env_id, algo) in the file ``path``, the project defaults filling in."""
    _algo(algo)
    return {**{k: v for k, v in defaults(algo).items() if k in _PROJECT[algo]},
            **load_extras(path).get(env_id, {}).get(algo, {})}  # fmt: skip


def load_agents(directory: str | Path | None = None) -> dict[str, dict[str, dict[str, Any]]]:
    """``{env_id: {algo: entry}}`` of every algorithm: ``ppo.yml``, ``sac.yml``, ``td3.yml`` and
    ``mk3s_train.yaml`` of ``directory`` (None: the built-in configs)."""
    d = Path(directory) if directory is not None else None
    out: dict[str, dict[str, dict[str, Any]]] = {}
    extras = d / EXTRAS_FILE if d is not None else None
    for algo in ALGO_NAMES:
        for env_id, entry in load_config(algo, d / ZOO_FILES[algo] if d is not None else None, extras).items():
            out.setdefault(env_id, {}).update(entry)
    return out


def to_zoo(hp: Mapping[str, Any], algo: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """Resolved keys ``hp`` (all or some) as a zoo entry of ``algo`` and a ``mk3s_train.yaml`` entry.

    The inverse of :func:`parse_zoo_entry` and :func:`parse_extras`: e.g. to turn a run's
    ``config.yaml`` hyperparams into files that zoo and mk3s train read.  The zoo entry always
    gets ``policy: MlpPolicy``; it needs ``total_timesteps`` and ``net_arch`` in ``hp`` to be complete.
    """
    _algo(algo)
    zoo: dict[str, Any] = {"policy": ZOO_POLICY}
    extras: dict[str, Any] = {}
    kwargs: list[str] = []
    for key, value in hp.items():
        if key in _PROJECT[algo]:
            extras[key] = value
        elif key == "total_timesteps":
            zoo["n_timesteps"] = value
        elif key == "n_envs" or key in SB3_KEYS[algo]:
            zoo[key] = value
        elif key == "net_arch":
            kwargs.insert(0, f"net_arch={list(value)!r}")
        elif key == "activation":
            kwargs.append(f"activation_fn=nn.{dict(zip(_ACTIVATIONS.values(), _ACTIVATIONS))[value]}")
        elif key == "log_std_init":
            kwargs.append(f"log_std_init={float(value)!r}")
        elif key == "prior":
            if value == "arc" and "prior_accel_fraction" in hp:
                zoo["env_wrapper"] = [{ARC_WRAPPER: {"accel_fraction": hp["prior_accel_fraction"]}}]
            elif value == "arc":
                zoo["env_wrapper"] = ARC_WRAPPER
        elif key == "action_noise_sigma":
            zoo["noise_type"], zoo["noise_std"] = "normal", value
        elif key != "prior_accel_fraction":
            raise ConfigError(f"{key!r} is not a key of {algo}; valid: {', '.join(_KINDS[algo])}")
    if kwargs:
        zoo["policy_kwargs"] = f"dict({', '.join(kwargs)})"
    return zoo, extras


def resolve(config: Mapping[str, Mapping[str, Mapping[str, Any]]], env_id: str, algo: str) -> dict[str, Any]:
    """The complete hyperparameters of (env_id, algo): the config's entry over :func:`defaults`.

    Raises
    ------
    ConfigError
        The config has no entry for them (zoo would have none either).
    """
    entry = config.get(env_id, {}).get(algo)
    if entry is None:
        raise ConfigError(f"no {algo} hyperparameters for {env_id} (add its entry to configs/{ZOO_FILES[algo]})")
    return check_resolved(entry, algo, f"{env_id}.{algo}")
