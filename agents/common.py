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
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn
from torch import nn

from mk3s_gym.core.codec import ActionScaling
from mk3s_gym.core.layout import ObservationLayout
from mk3s_gym.corner_policy import residual_vector
from mk3s_gym.envs import observe
from mk3s_gym.policy import MlpPolicy, prior_action
from mk3s_gym.tasks import RandomTaskParams, random_task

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


class ArcPriorWrapper(gym.Wrapper):
    """Residual-policy glue: the agent sees the observation plus the ``"arc"`` prior's K v_t
    entries, and its action is added to the prior (then clipped to [-1, 1]) before the env.

    The prior (:func:`mk3s_gym.policy.prior_action`) puts each corner at the arc's
    kinematic speed limit, computed from the observation; the agent learns the
    poles and a per-corner correction.  :class:`~mk3s_gym.policy.MlpPolicy` with
    ``prior="arc"`` does the same at inference.  ``residual_scale`` (v_t entries, pole entries)
    multiplies the action before it is added, and ``pole_prior`` (action units) is the poles'
    prior, as :class:`~mk3s_gym.corner_policy.CornerPolicy` has them (defaults: the action as it
    is, poles' prior 0).
    """

    def __init__(
        self, env: gym.Env[Any, Any], accel_fraction: float = 0.8, velocity_margin: float = 0.01,
        residual_scale: tuple[float, float] = (1.0, 1.0), pole_prior: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:  # fmt: skip
        super().__init__(env)
        self.k = int(env.unwrapped.max_corners)  # type: ignore[attr-defined]
        self.accel_fraction, self.velocity_margin = accel_fraction, velocity_margin
        self.scale = residual_vector(self.k, residual_scale)
        self.pole_prior = np.asarray(pole_prior, dtype=np.float64)
        self.scaling = env.unwrapped.scaling  # type: ignore[attr-defined]  # the prior in the env's own codec
        base = env.observation_space
        assert isinstance(base, gym.spaces.Box)
        low = np.concatenate([base.low, -np.ones(self.k, np.float32)])
        high = np.concatenate([base.high, np.ones(self.k, np.float32)])
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self._prior = np.zeros(self.k + 3)

    def _augment(self, obs: NDArray[Any]) -> NDArray[np.float32]:
        self._prior = prior_action(obs, self.k, self.accel_fraction, self.velocity_margin, self.scaling)
        self._prior[self.k :] = self.pole_prior
        return np.concatenate([obs, self._prior[: self.k]]).astype(np.float32)

    def reset(self, **kwargs: Any) -> tuple[NDArray[np.float32], dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        return self._augment(obs), info

    def step(self, action: NDArray[Any]) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        full = np.clip(np.asarray(action, dtype=np.float64) * self.scale + self._prior, -1.0, 1.0).astype(np.float32)
        obs, reward, terminated, truncated, info = self.env.step(full)
        # Mk3sEnv's step returns the same task's observation as its reset, so the prior is
        # unchanged: reuse it rather than recompute it on every step.
        out = np.concatenate([obs, self._prior[: self.k]]).astype(np.float32)
        return out, float(reward), terminated, truncated, info


class VecArcPrior(VecEnvWrapper):
    """:class:`ArcPriorWrapper` for a whole ``VecEnv`` (the native vector env's adapter).

    Sub-env i's observation gets its ``"arc"`` prior's K v_t entries appended, and
    the action is added to that prior and clipped to [-1, 1], element for element as
    :class:`ArcPriorWrapper` does it on a single env, so both give the same
    observations, actions and rewards bit for bit.  The prior is computed once per
    task: after a reset, and for each sub-env that a step ended (SB3 hands back the
    next task's observation); a done sub-env's ``infos[i]["terminal_observation"]``
    carries the ended task's prior.

    Parameters
    ----------
    venv : VecEnv
        Sub-envs with a ``max_corners`` attribute (:class:`~mk3s_gym.envs.Mk3sEnv`).
    accel_fraction : float
        Share of each joint's acceleration limit the prior's arcs use (dimensionless).
    velocity_margin : float
        The prior's v_t stays below ``v_r (1 - velocity_margin)`` (dimensionless).
    residual_scale : (float, float)
        Action units per unit of the agent's action: v_t entries, pole entries.
    pole_prior : (float, float, float)
        The poles' prior (action units).
    """

    def __init__(
        self, venv: VecEnv, accel_fraction: float = 0.8, velocity_margin: float = 0.01,
        residual_scale: tuple[float, float] = (1.0, 1.0), pole_prior: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:  # fmt: skip
        self.k = int(venv.get_attr("max_corners", 0)[0])
        self.accel_fraction, self.velocity_margin = accel_fraction, velocity_margin
        self.scale = residual_vector(self.k, residual_scale)
        self.pole_prior = np.asarray(pole_prior, dtype=np.float64)
        self.scaling = venv.get_attr("scaling", 0)[0]  # the prior in the env's own codec
        base = venv.observation_space
        assert isinstance(base, gym.spaces.Box)
        low = np.concatenate([base.low, -np.ones(self.k, np.float32)])
        high = np.concatenate([base.high, np.ones(self.k, np.float32)])
        super().__init__(venv, observation_space=gym.spaces.Box(low, high, dtype=np.float32))
        self._prior = np.zeros((venv.num_envs, self.k + 3))

    def _prior_of(self, obs: NDArray[Any]) -> NDArray[np.float64]:
        prior = prior_action(obs, self.k, self.accel_fraction, self.velocity_margin, self.scaling)
        prior[self.k :] = self.pole_prior
        return prior

    def _augment(self, obs: NDArray[Any], prior: NDArray[np.float64]) -> NDArray[np.float32]:
        # float64 concatenation then float32, as ArcPriorWrapper: the observation entries stay exact.
        return np.concatenate([obs, prior[..., : self.k]], axis=-1).astype(np.float32)

    def reset(self) -> NDArray[np.float32]:
        obs = np.asarray(self.venv.reset())
        self._prior = np.stack([self._prior_of(row) for row in obs])
        return self._augment(obs, self._prior)

    def step_async(self, actions: NDArray[Any]) -> None:
        full = np.clip(np.asarray(actions, dtype=np.float64) * self.scale + self._prior, -1.0, 1.0).astype(np.float32)
        self.venv.step_async(full)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        obs = np.asarray(obs)
        for i in np.flatnonzero(dones):
            term = infos[i].get("terminal_observation")
            if term is not None:
                infos[i]["terminal_observation"] = self._augment(np.asarray(term), self._prior[i])
            # A new task: its own prior.  A running sub-env keeps its task, so its prior stands.
            self._prior[i] = self._prior_of(obs[i])
        return self._augment(obs, self._prior), rewards, dones, infos


def augment_observations(
    obs: NDArray[Any],
    max_corners: int,
    accel_fraction: float,
    scaling: ActionScaling = ActionScaling(),  # noqa: B008
) -> NDArray[np.float32]:
    """Observations (n, d) followed by the arc prior's K v_t entries, as :class:`ArcPriorWrapper` gives them."""
    o = np.atleast_2d(np.asarray(obs, dtype=np.float64))
    pr = np.stack([prior_action(row, max_corners, accel_fraction, 0.01, scaling)[:max_corners] for row in o])
    return np.concatenate([o, pr], axis=1).astype(np.float32)


def observation_stats(obs: NDArray[Any]) -> tuple[list[float], list[float]]:
    """Shift (mean) and scale (std, floored at 1e-2 so constant features stay finite) of observations (n, d)."""
    x = np.asarray(obs, dtype=np.float64).reshape(-1, np.shape(obs)[-1])
    return [float(v) for v in x.mean(axis=0)], [float(v) for v in np.maximum(x.std(axis=0), 1.0e-2)]


def random_observations(
    seeds: Sequence[int], max_corners: int, params: RandomTaskParams | None = None
) -> NDArray[np.float32]:
    """Observations of RandomPath tasks ``seeds`` of the distribution ``params`` (default: v0's),
    for :func:`observation_stats`."""
    return np.stack([observe(random_task(int(s), params), max_corners) for s in seeds])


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


def export_policy(
    model: BaseAlgorithm,
    env_id: str,
    max_corners: int,
    meta: dict[str, Any] | None = None,
    prior: str = "none",
    prior_accel_fraction: float = 0.8,
) -> MlpPolicy:
    """The deterministic actor of an SB3 PPO / SAC / TD3 model as a numpy :class:`MlpPolicy`.

    Its network output equals ``model.predict(obs, deterministic=True)`` (to float32
    rounding); with ``prior="arc"`` (a model trained through :class:`ArcPriorWrapper`)
    ``act`` adds the prior as the wrapper does.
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
        prior=prior,
        prior_accel_fraction=prior_accel_fraction,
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
        env_id, prior, frac = "mk3s_gym/RandomPath-v0", "none", 0.8
        from mk3s_gym.agents.corner_net import CornerActorCriticPolicy, export_corner_policy

        corner = isinstance(model.policy, CornerActorCriticPolicy)
        # the run's config: beside model.zip / best_model.zip, or one up from checkpoints/
        cfg = next((c for c in (path.parent / "config.yaml", path.parent.parent / "config.yaml") if c.is_file()),
                   path.parent / "config.yaml")  # fmt: skip
        if cfg.is_file():
            from mk3s_gym.agents.config import read_yaml

            doc = read_yaml(cfg, " the model's run config")
            hp = (doc.get("hyperparams") or {}) if isinstance(doc, dict) else None
            if not isinstance(hp, dict):
                raise ValueError(f"{cfg}: not a config.yaml written by mk3s train")
            env_id = str(doc.get("env", env_id))
            prior, frac = str(hp.get("prior", prior)), float(hp.get("prior_accel_fraction", frac))
        elif not corner and int(np.prod(model.observation_space.shape or (0,))) == ObservationLayout(n).size + n:
            # the observation plus the prior's K v_t entries: a residual model
            raise ValueError(f"{path}: a residual (prior 'arc') model needs its run's config.yaml beside it")
        meta = {"source": str(path), "algo": algo.__name__.lower()}
        if corner:  # its prior's fraction is saved with the model
            return export_corner_policy(model.policy, env_id, meta=meta)  # type: ignore[arg-type,return-value]
        return export_policy(model, env_id, n, meta, prior, frac)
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


def fit_mse(
    params: Sequence[nn.Parameter],
    fwd: Any,
    x: th.Tensor,
    y: th.Tensor,
    weight: th.Tensor | None,
    epochs: int,
    lr: float,
    batch_size: int,
    seed: int,
) -> list[float]:
    """Adam on ``params`` so that ``fwd(x)`` fits ``y`` by (``weight``-ed) mean-squared error.

    ``weight`` (the shape of y, or None for all ones) zeroes entries that must not count.
    The batches' order is drawn from ``seed``.  Returns the mean loss per epoch.
    """
    gen = th.Generator().manual_seed(seed)
    opt = th.optim.Adam(params, lr=lr)
    losses = []
    for _ in range(epochs):
        perm = th.randperm(len(x), generator=gen)
        total = 0.0
        for i in range(0, len(x), batch_size):
            idx = perm[i : i + batch_size]
            sq = (fwd(x[idx]) - y[idx]) ** 2
            loss = th.mean(sq) if weight is None else (sq * weight[idx]).sum() / weight[idx].sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.item()) * len(idx)
        losses.append(total / max(len(x), 1))
    return losses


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
    x = th.as_tensor(np.asarray(obs, dtype=np.float32))
    y = th.as_tensor(np.clip(np.asarray(actions, dtype=np.float32), -1.0, 1.0))
    losses = fit_mse(params, fwd, x, y, None, epochs, lr, batch_size, seed)
    if isinstance(model, TD3):
        model.policy.actor_target.load_state_dict(model.policy.actor.state_dict())
    return losses
