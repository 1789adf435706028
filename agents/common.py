"""SB3 glue shared by train.py and evaluate.py: the observation normaliser, export to numpy, cloning.

torch and SB3 are imported here, never in the physics core.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from numpy.typing import NDArray
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from mk3s_gym.envs import observe
from mk3s_gym.policy import MlpPolicy
from mk3s_gym.tasks import random_task

ALGOS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC, "td3": TD3}
ACTIVATION_FNS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}


class AffineExtractor(BaseFeaturesExtractor):
    """Fixed normalisation ``(obs - shift) / scale`` of the observation (no parameters to learn).

    The env's features are already scaled to O(1) by physical units, but their spread
    differs by orders of magnitude (radii of shallow corners reach 100 units); a fixed
    affine map, measured once on training tasks, keeps the first layer well conditioned
    and is exported with the policy.
    """

    def __init__(self, observation_space: gym.spaces.Box, shift: Sequence[float], scale: Sequence[float]) -> None:
        super().__init__(observation_space, int(np.prod(observation_space.shape)))
        self.register_buffer("shift", th.as_tensor(np.asarray(shift, dtype=np.float32)))
        self.register_buffer("scale", th.as_tensor(np.asarray(scale, dtype=np.float32)))

    def forward(self, observations: th.Tensor) -> th.Tensor:
        shift: th.Tensor = self.shift  # type: ignore[assignment]  # buffers, not Modules
        scale: th.Tensor = self.scale  # type: ignore[assignment]
        return (observations.flatten(1) - shift) / scale


def observation_stats(obs: NDArray[Any]) -> tuple[list[float], list[float]]:
    """Shift (mean) and scale (std, floored at 1e-2 so constant features stay finite) of observations (n, d)."""
    x = np.asarray(obs, dtype=np.float64).reshape(-1, np.shape(obs)[-1])
    return [float(v) for v in x.mean(axis=0)], [float(v) for v in np.maximum(x.std(axis=0), 1.0e-2)]


def random_observations(seeds: Sequence[int], max_corners: int) -> NDArray[np.float32]:
    """Observations of RandomPath tasks ``seeds`` (for :func:`observation_stats`)."""
    return np.stack([observe(random_task(int(s)), max_corners) for s in seeds])


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


def _actor_parts(model: BaseAlgorithm) -> tuple[nn.Module, list[nn.Linear], str, str]:
    """(features extractor, linear layers in order, activation, squash) of the deterministic actor."""
    pol: Any = model.policy
    if isinstance(model, PPO):
        layers = _linears(pol.mlp_extractor.policy_net) + [pol.action_net]
        return pol.pi_features_extractor, layers, _act_name(pol.activation_fn), "clip"
    actor = pol.actor
    if isinstance(model, SAC):
        return actor.features_extractor, _linears(actor.latent_pi) + [actor.mu], _act_name(pol.activation_fn), "tanh"
    return actor.features_extractor, _linears(actor.mu), _act_name(pol.activation_fn), "tanh"  # TD3: mu ends in Tanh


def _act_name(fn: type[nn.Module]) -> str:
    for name, cls in ACTIVATION_FNS.items():
        if fn is cls:
            return name
    raise ValueError(f"activation {fn!r} cannot be exported; valid: {sorted(ACTIVATION_FNS)}")


def export_policy(model: BaseAlgorithm, env_id: str, max_corners: int, meta: dict[str, Any] | None = None) -> MlpPolicy:
    """The deterministic actor of an SB3 PPO / SAC / TD3 model as a numpy :class:`MlpPolicy`.

    Its ``act`` equals ``model.predict(obs, deterministic=True)`` (to float32 rounding).
    """
    fx, layers, act, squash = _actor_parts(model)
    if isinstance(fx, AffineExtractor):
        shift = th.as_tensor(fx.shift).detach().cpu().numpy().astype(float)
        scale = th.as_tensor(fx.scale).detach().cpu().numpy().astype(float)
    else:
        n = layers[0].in_features
        shift, scale = np.zeros(n), np.ones(n)
    return MlpPolicy(
        env_id=env_id,
        max_corners=max_corners,
        obs_shift=shift,
        obs_scale=scale,
        weights=tuple(lin.weight.detach().cpu().numpy().astype(float) for lin in layers),
        biases=tuple(lin.bias.detach().cpu().numpy().astype(float) for lin in layers),
        activation=act,
        squash=squash,
        meta=dict(meta or {}),
    )


def load_sb3_policy(path: str | Path) -> MlpPolicy:
    """Export the actor of an SB3 model file (``model.zip`` of ``mk3s train``)."""
    path = Path(path)
    errors = []
    for algo in ALGOS.values():
        try:
            model = algo.load(path, device="cpu")
        except Exception as exc:  # noqa: BLE001 - SB3 raises many kinds for the wrong class
            errors.append(f"{algo.__name__}: {exc}")
            continue
        n = int(np.prod(model.action_space.shape or (3,))) - 3
        env_id = "mk3s_gym/RandomPath-v0"
        cfg = path.parent / "config.yaml"
        if cfg.is_file():
            import yaml

            env_id = str((yaml.safe_load(cfg.read_text()) or {}).get("env", env_id))
        return export_policy(model, env_id, n, {"source": str(path), "algo": algo.__name__.lower()})
    raise ValueError(f"{path}: not a PPO, SAC or TD3 model ({'; '.join(errors)[:200]})")


def _actor_forward(model: BaseAlgorithm) -> tuple[list[nn.Parameter], Any]:
    """Parameters of the deterministic actor and a function obs -> action in [-1, 1] (differentiable)."""
    pol: Any = model.policy
    if isinstance(model, PPO):

        def fwd(obs: th.Tensor) -> th.Tensor:
            feats = pol.pi_features_extractor(obs)
            return th.as_tensor(pol.action_net(pol.mlp_extractor.forward_actor(feats)))

        params = list(pol.mlp_extractor.policy_net.parameters()) + list(pol.action_net.parameters())
        return params, fwd
    actor = pol.actor
    if isinstance(model, SAC):

        def fwd_sac(obs: th.Tensor) -> th.Tensor:
            return th.tanh(actor.mu(actor.latent_pi(actor.features_extractor(obs))))

        return list(actor.latent_pi.parameters()) + list(actor.mu.parameters()), fwd_sac

    def fwd_td3(obs: th.Tensor) -> th.Tensor:
        return th.as_tensor(actor.mu(actor.features_extractor(obs)))

    return list(actor.mu.parameters()), fwd_td3


def behaviour_clone(
    model: BaseAlgorithm,
    obs: NDArray[Any],
    actions: NDArray[Any],
    epochs: int,
    lr: float,
    batch_size: int,
    seed: int,
) -> list[float]:
    """Fit the deterministic actor to (obs, action) pairs by mean-squared error (in place).

    Returns the mean training loss per epoch.  For TD3 the target actor is
    synchronised afterwards.  Deterministic for a seed (torch CPU).
    """
    params, fwd = _actor_forward(model)
    gen = th.Generator().manual_seed(seed)
    x = th.as_tensor(np.asarray(obs, dtype=np.float32))
    y = th.as_tensor(np.clip(np.asarray(actions, dtype=np.float32), -1.0, 1.0))
    opt = th.optim.Adam(params, lr=lr)
    losses = []
    for _ in range(epochs):
        perm = th.randperm(len(x), generator=gen)
        total = 0.0
        for i in range(0, len(x), batch_size):
            idx = perm[i : i + batch_size]
            loss = th.mean((fwd(x[idx]) - y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.item()) * len(idx)
        losses.append(total / max(len(x), 1))
    if isinstance(model, TD3):
        model.policy.actor_target.load_state_dict(model.policy.actor.state_dict())
    return losses
