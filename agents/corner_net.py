"""The per-corner network of :mod:`mk3s_gym.corner_policy` in torch, as an SB3 policy.

:class:`CornerExtractor` (an SB3 features extractor) computes the per-corner
features ``h`` (B, K, H) and the pooled summary ``z`` (B, H) from the observation
followed by the arc prior's K v_t entries (what :class:`~mk3s_gym.agents.common.VecArcPrior`
hands the agent).  :class:`CornerActorCriticPolicy` is PPO's ``ActorCriticPolicy``
with an identity actor trunk and :class:`CornerActionNet` as its action net: one
shared ``Linear(H, 1)`` per corner for v_t and ``Linear(H, 3)`` on ``z`` for the
poles.  The critic is an MLP on the same features.  :func:`export_corner_policy`
copies the actor into the numpy :class:`~mk3s_gym.corner_policy.CornerPolicy`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from mk3s_gym.agents.common import fit_mse
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from mk3s_gym.core.codec import ActionScaling
from mk3s_gym.core.layout import TASK_FEATURES, ObservationLayout
from mk3s_gym.corner_policy import (
    CORNER_INPUTS,
    COUNT_SCALE,
    GLOBAL_INPUTS,
    GLOBAL_TASK_FEATURES,
    CornerPolicy,
    split_inputs,
)


def _buffer(values: Sequence[float], n: int) -> th.Tensor:
    t = th.as_tensor(np.asarray(values, dtype=np.float32))
    if t.shape != (n,):
        raise ValueError(f"normaliser of shape {tuple(t.shape)}; expected ({n},)")
    return t


class CornerExtractor(BaseFeaturesExtractor):
    """Per-corner embedding, ``n_conv`` width-3 convolutions over the corners, and the pooled summary
    (masked mean and maximum, then the task features).

    Parameters
    ----------
    observation_space : gymnasium.spaces.Box
        Shape (14 K + 13 + K,): the observation of layout K, then the prior's v_t entries.
    max_corners : int
        K.
    hidden : int
        H.
    n_conv : int
    corner_shift, corner_scale : sequence of float, length len(CORNER_INPUTS)
    global_shift, global_scale : sequence of float, length len(GLOBAL_INPUTS)

    The features are ``[h.flatten(1), z]``: K H + H values.
    """

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        max_corners: int,
        hidden: int,
        n_conv: int,
        corner_shift: Sequence[float],
        corner_scale: Sequence[float],
        global_shift: Sequence[float],
        global_scale: Sequence[float],
    ) -> None:
        super().__init__(observation_space, max_corners * hidden + hidden)
        self.k, self.h = max_corners, hidden
        self.layout = ObservationLayout(max_corners)
        if observation_space.shape != (self.layout.size + max_corners,):
            raise ValueError(
                f"observation shape {observation_space.shape}; K = {max_corners} needs "
                f"({self.layout.size + max_corners},) (the observation and the prior's v_t entries)"
            )
        nc, ng = len(CORNER_INPUTS), len(GLOBAL_INPUTS)
        self.register_buffer("corner_shift", _buffer(corner_shift, nc))
        self.register_buffer("corner_scale", _buffer(corner_scale, nc))
        self.register_buffer("global_shift", _buffer(global_shift, ng))
        self.register_buffer("global_scale", _buffer(global_scale, ng))
        self.register_buffer("keep", th.as_tensor([TASK_FEATURES.index(f) for f in GLOBAL_TASK_FEATURES]))
        self.embed = nn.Linear(nc, hidden)
        self.convs = nn.ModuleList(nn.Conv1d(hidden, hidden, 3, padding=1) for _ in range(n_conv))
        self.pool = nn.Linear(2 * hidden + ng, hidden)

    def corners_and_summary(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """``h`` (B, K, H) and ``z`` (B, H) of observations (B, 14 K + 13 + K)."""
        lay, k = self.layout, self.k
        b = obs.shape[0]
        blk = obs[:, : lay.corners_end].reshape(b, k, lay.n_corner_features)
        mask = blk[..., lay.corner_index("mask")]
        tv = obs[:, lay.corners_end : lay.size]
        keep: th.Tensor = self.keep  # type: ignore[assignment]  # a buffer
        count = mask.sum(dim=1, keepdim=True)
        glob = th.cat([tv[:, keep], count / COUNT_SCALE], dim=1)
        prior = obs[:, lay.size : lay.size + k, None]
        x = th.cat([blk, glob[:, None, :].expand(b, k, glob.shape[1]), prior], dim=2)
        cs: th.Tensor = self.corner_shift  # type: ignore[assignment]
        cc: th.Tensor = self.corner_scale  # type: ignore[assignment]
        x = (x - cs) / cc
        m = mask[..., None]
        h = th.tanh(self.embed(x)) * m
        for conv in self.convs:
            h = th.tanh(conv(h.transpose(1, 2)).transpose(1, 2)) * m
        mean = h.sum(dim=1) / th.clamp(count, min=1.0)
        # as mk3s_gym.corner_policy.masked_pools: padding at -2 never wins the maximum
        top = th.where(count > 0, (h + 2.0 * (m - 1.0)).amax(dim=1), th.zeros_like(mean))
        pooled = th.cat([mean, top], dim=1)
        gs: th.Tensor = self.global_shift  # type: ignore[assignment]
        gc: th.Tensor = self.global_scale  # type: ignore[assignment]
        g = (glob - gs) / gc
        z = th.tanh(self.pool(th.cat([pooled, g], dim=1)))
        return h, z

    def forward(self, observations: th.Tensor) -> th.Tensor:
        h, z = self.corners_and_summary(observations)
        return th.cat([h.flatten(1), z], dim=1)


class CornerActionNet(nn.Module):
    """The actor's heads: v_t per corner from its own features (shared weights), the poles from the summary."""

    def __init__(self, max_corners: int, hidden: int, pole_bias: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        super().__init__()
        self.k, self.h = max_corners, hidden
        self.vt = nn.Linear(hidden, 1)
        self.poles = nn.Linear(hidden, 3)
        # As SB3 initialises PPO's action net: small weights, so the first actions are the prior's
        # v_t and the pole bias.
        for lin in (self.vt, self.poles):
            nn.init.orthogonal_(lin.weight, gain=0.01)
            nn.init.zeros_(lin.bias)
        with th.no_grad():
            self.poles.bias.copy_(th.as_tensor(np.asarray(pole_bias, dtype=np.float32)))

    def forward(self, latent: th.Tensor) -> th.Tensor:
        b = latent.shape[0]
        h = latent[:, : self.k * self.h].reshape(b, self.k, self.h)
        z = latent[:, self.k * self.h :]
        return th.cat([self.vt(h)[..., 0], self.poles(z)], dim=1)


class CornerActorCriticPolicy(ActorCriticPolicy):
    """PPO's actor-critic with the per-corner actor (module docstring).

    Extra keywords: ``pole_bias`` (3 floats, action units): the pole head's initial output;
    ``prior_accel_fraction``: the arc prior's share of the joint limits that the agent's
    observations and actions are built with, and ``vt_fraction``: the env's action codec
    (:class:`~mk3s_gym.core.codec.ActionScaling`); ``residual_scale``, ``pole_prior`` and
    ``plannable``: the exported policy's (:class:`~mk3s_gym.corner_policy.CornerPolicy`; the env
    wrapper must scale and add the same).  All are saved with the model, so an exported model
    needs no other file.
    ``features_extractor_class`` must be :class:`CornerExtractor` and ``net_arch``
    ``{"pi": [], "vf": [...]}`` (the actor's trunk is the extractor itself).
    """

    def __init__(
        self, *args: Any, pole_bias: Sequence[float] = (0.0, 0.0, 0.0), prior_accel_fraction: float = 0.8,
        vt_fraction: Sequence[float] = ActionScaling().vt_fraction,
        residual_scale: Sequence[float] = (1.0, 1.0), pole_prior: Sequence[float] = (0.0, 0.0, 0.0),
        plannable: bool = False, **kwargs: Any,
    ) -> None:  # fmt: skip
        self.pole_bias = tuple(float(x) for x in pole_bias)
        self.residual_scale = (float(residual_scale[0]), float(residual_scale[1]))
        self.pole_prior = tuple(float(x) for x in pole_prior)
        self.plannable = bool(plannable)
        self.prior_accel_fraction = float(prior_accel_fraction)
        self.vt_fraction = (float(vt_fraction[0]), float(vt_fraction[1]))
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        fx = self.features_extractor
        if not isinstance(fx, CornerExtractor):
            raise TypeError("CornerActorCriticPolicy needs features_extractor_class=CornerExtractor")
        if self.mlp_extractor.latent_dim_pi != fx.features_dim:
            raise ValueError("CornerActorCriticPolicy needs net_arch pi = [] (the extractor is the actor's trunk)")
        self.action_net = CornerActionNet(fx.k, fx.h, self.pole_bias)
        # The optimizer was built over the replaced action net's parameters: build it again.
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["pole_bias"] = self.pole_bias
        data["prior_accel_fraction"] = self.prior_accel_fraction
        data["vt_fraction"] = self.vt_fraction
        data["residual_scale"] = self.residual_scale
        data["pole_prior"] = self.pole_prior
        data["plannable"] = self.plannable
        return data


def corner_input_stats(obs_with_prior: np.ndarray, max_corners: int) -> dict[str, list[float]]:
    """The extractor's fixed normaliser, measured on observations followed by the prior's v_t entries.

    Per-corner inputs are measured over real corners only (padding is masked out anyway);
    scales are floored at 1e-2 so a constant input stays finite.
    """
    lay = ObservationLayout(max_corners)
    o = np.atleast_2d(np.asarray(obs_with_prior, dtype=np.float64))
    corners, glob, mask = split_inputs(o[:, : lay.size], o[:, lay.size : lay.size + max_corners], max_corners)
    live = corners[mask > 0.5]
    if live.shape[0] == 0:
        raise ValueError("no corner in the observations: the normaliser needs tasks with corners")

    def stats(x: np.ndarray) -> tuple[list[float], list[float]]:
        return [float(v) for v in x.mean(axis=0)], [float(v) for v in np.maximum(x.std(axis=0), 1.0e-2)]

    cs, cc = stats(live)
    gs, gc = stats(glob)
    return {"corner_shift": cs, "corner_scale": cc, "global_shift": gs, "global_scale": gc}


def clone_corner_policy(
    policy: CornerActorCriticPolicy,
    obs_with_prior: np.ndarray,
    target: np.ndarray,
    epochs: int,
    lr: float,
    batch_size: int,
    seed: int,
) -> list[float]:
    """Fit the actor's raw output (before the prior is added) to ``target`` by masked mean-squared error.

    Parameters
    ----------
    obs_with_prior : ndarray, shape (n, 14 K + 13 + K)
    target : ndarray, shape (n, K + 3)
        The wanted raw outputs (action units): v_t entries relative to the prior, then the poles.
        Padding corners' entries are ignored.
    epochs, lr, batch_size, seed
        Adam on the extractor and the heads; the order of the batches is drawn from ``seed``.

    Returns the mean loss per epoch.  Deterministic for a seed (torch CPU).
    """
    fx = policy.features_extractor
    head = policy.action_net
    assert isinstance(fx, CornerExtractor) and isinstance(head, CornerActionNet)
    k, lay = fx.k, fx.layout
    x = th.as_tensor(np.asarray(obs_with_prior, dtype=np.float32))
    y = th.as_tensor(np.clip(np.asarray(target, dtype=np.float32), -1.0, 1.0))
    corner_mask = x[:, : lay.corners_end].reshape(-1, k, lay.n_corner_features)[..., lay.corner_index("mask")]
    w = th.cat([corner_mask, th.ones(len(x), 3)], dim=1)  # padding entries weigh 0
    params = list(fx.parameters()) + list(head.parameters())
    return fit_mse(params, lambda obs: head(fx(obs)), x, y, w, epochs, lr, batch_size, seed)


def _np(t: th.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float64)


def export_corner_policy(
    policy: CornerActorCriticPolicy,
    env_id: str,
    prior_velocity_margin: float = 0.01,
    meta: dict[str, Any] | None = None,
) -> CornerPolicy:
    """The deterministic actor of a :class:`CornerActorCriticPolicy` as a numpy :class:`CornerPolicy`
    (with the policy's own ``prior_accel_fraction``)."""
    fx = policy.pi_features_extractor
    assert isinstance(fx, CornerExtractor)
    head = policy.action_net
    assert isinstance(head, CornerActionNet)
    return CornerPolicy(
        env_id=env_id,
        corner_shift=_np(fx.corner_shift), corner_scale=_np(fx.corner_scale),  # type: ignore[arg-type]
        global_shift=_np(fx.global_shift), global_scale=_np(fx.global_scale),  # type: ignore[arg-type]
        embed_w=_np(fx.embed.weight), embed_b=_np(fx.embed.bias),
        conv_w=tuple(_np(c.weight) for c in fx.convs), conv_b=tuple(_np(c.bias) for c in fx.convs),  # type: ignore[arg-type]
        vt_w=_np(head.vt.weight), vt_b=_np(head.vt.bias), pool_w=_np(fx.pool.weight), pool_b=_np(fx.pool.bias),
        pole_w=_np(head.poles.weight), pole_b=_np(head.poles.bias),
        prior_accel_fraction=policy.prior_accel_fraction, vt_fraction=policy.vt_fraction,
        prior_velocity_margin=float(prior_velocity_margin),
        residual_scale=policy.residual_scale, pole_prior=policy.pole_prior, plannable=policy.plannable,  # type: ignore[arg-type]
        meta=dict(meta or {}),
    )  # fmt: skip
