"""A tuning policy for any corner count: shared per-corner weights, poles from a pooled summary.

The network (numpy here; :mod:`mk3s_gym.agents.corner_net` is the same network in
torch, trained by Stable-Baselines3 and exported to this class) reads the
observation of :class:`~mk3s_gym.core.layout.ObservationLayout` with any K:

1. **Per-corner input** (``CORNER_INPUTS``, 28 values per corner): the corner's
   block (14), the task features (12: all but ``corner_fraction``, which depends
   on K, replaced by the corner count / :data:`COUNT_SCALE`) and the arc prior's
   v_t entry (:func:`mk3s_gym.policy.prior_action`), normalised by a fixed
   affine map measured on training tasks.
2. **Embedding**: ``h0_i = tanh(W x_i + b) m_i`` for each corner i (m_i: the mask,
   0 for padding), the same weights for every corner.
3. **Neighbours**: ``n_conv`` 1-D convolutions of width 3 over the corner sequence,
   ``h_i = tanh(W_l h_{i-1} + W_c h_i + W_r h_{i+1} + b) m_i``; neighbouring
   corners share a line, so each sees the ones up to ``n_conv`` corners away.
   Padding corners are zero, so a task gives the same output for every K >= its
   corner count.
4. **v_t**: ``w . h_i + b`` per corner, a residual on the prior (action units).
5. **Poles**: the masked mean and the masked maximum of the ``h_i`` (the poles answer
   to the path's worst corner or line as much as to its typical one) and the
   normalised task features, ``z = tanh(W [mean h, max h, g] + b)``, then three outputs.

The action is the network's output clipped to [-1, 1] (as SB3 clips PPO's
Gaussian mean), times ``residual_scale`` (one factor for the v_t entries, one for the poles),
plus the prior, clipped again.  The prior is the arc prior's v_t entries and ``pole_prior`` for the
poles.  With ``plannable`` the decoded v_t are then lowered where a line cannot join its two
corner speeds (:func:`mk3s_gym.analytic.plannable_corner_velocity`: the planner's own reach at
full joint acceleration; speeds that plan come back unchanged), so that every proposal runs its
corner speeds as requested.  Inference
needs neither torch nor SB3.

Format 1 files (no ``residual_scale``, ``pole_prior`` or ``plannable``) load with scale 1, pole
prior 0 and no projection: the first shipped corner policy's actions, unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import libm
from .config import Task
from .core import Settings
from .core.codec import ActionScaling, decode_action
from .core.layout import CORNER_FEATURES, TASK_FEATURES, ObservationLayout, corners_of, observe
from .policy import prior_action, write_policy_npz

FloatArray = NDArray[np.float64]

#: File format tag of :meth:`CornerPolicy.save`.
CORNER_POLICY_FORMAT = "mk3s-corner-policy-2"
#: Tags :func:`corner_policy_from_npz` reads (format 1: no residual scale, pole prior or projection).
CORNER_POLICY_FORMATS = ("mk3s-corner-policy-1", CORNER_POLICY_FORMAT)
#: The task features the network reads (``corner_fraction`` depends on K; the count replaces it).
GLOBAL_TASK_FEATURES = tuple(f for f in TASK_FEATURES if f != "corner_fraction")
#: The corner count enters as count / COUNT_SCALE (dimensionless).
COUNT_SCALE = 24.0
#: Names of the global inputs (per task).
GLOBAL_INPUTS = (*GLOBAL_TASK_FEATURES, "corner_count")
#: Names of the per-corner inputs: the corner's block, the global inputs, the prior's v_t entry.
CORNER_INPUTS = (*CORNER_FEATURES, *GLOBAL_INPUTS, "prior_vt")


def split_inputs(
    obs: NDArray[Any], prior_vt: NDArray[Any], max_corners: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The network's raw inputs from observations and the prior's v_t entries.

    Parameters
    ----------
    obs : ndarray, shape (B, 14 K + 13)
        Observations of layout K = ``max_corners``.
    prior_vt : ndarray, shape (B, K)
        The arc prior's v_t entries (action units).
    max_corners : int

    Returns
    -------
    corners : ndarray, shape (B, K, len(CORNER_INPUTS))
    glob : ndarray, shape (B, len(GLOBAL_INPUTS))
    mask : ndarray, shape (B, K)
        1 for a corner of the task, 0 for padding.
    """
    lay = ObservationLayout(max_corners)
    o = np.atleast_2d(np.asarray(obs, dtype=np.float64))
    blk = lay.corner_blocks(o)
    mask = blk[..., lay.corner_index("mask")]
    tv = lay.task_values(o)
    keep = [TASK_FEATURES.index(f) for f in GLOBAL_TASK_FEATURES]
    count = mask.sum(axis=1, keepdims=True) / COUNT_SCALE
    glob = np.concatenate([tv[:, keep], count], axis=1)
    b, k = blk.shape[:2]
    pv = np.asarray(prior_vt, dtype=np.float64)[..., None]
    corners = np.concatenate([blk, np.broadcast_to(glob[:, None, :], (b, k, glob.shape[1])), pv], axis=2)
    return corners, glob, mask


def masked_pools(h: FloatArray, mask: FloatArray) -> FloatArray:
    """``[mean, max]`` over the real corners of features h (B, K, H) in (-1, 1): shape (B, 2 H).

    A task with no corner pools to zeros.
    """
    count = mask.sum(axis=1)[:, None]
    mean = h.sum(axis=1) / np.maximum(count, 1.0)
    # Padding sits at -2, below any tanh feature, so it never wins the maximum.
    top = np.where(count > 0, (h + 2.0 * (mask[..., None] - 1.0)).max(axis=1), 0.0)
    return np.concatenate([mean, top], axis=1)


def _conv3(h: FloatArray, w: FloatArray, b: FloatArray) -> FloatArray:
    """Width-3 convolution over axis 1 with zero padding: h (B, K, H), w (H_out, H, 3) as torch's Conv1d."""
    pad = np.zeros_like(h[:, :1])
    left = np.concatenate([pad, h[:, :-1]], axis=1)
    right = np.concatenate([h[:, 1:], pad], axis=1)
    return left @ w[:, :, 0].T + h @ w[:, :, 1].T + right @ w[:, :, 2].T + b


def residual_vector(max_corners: int, residual_scale: tuple[float, ...]) -> FloatArray:
    """The per-entry factor (K + 3,) of a residual scale ``(v_t entries, pole entries)``; raises
    ValueError unless it is two positive, finite numbers."""
    if len(residual_scale) != 2 or not all(math.isfinite(x) and x > 0 for x in residual_scale):
        raise ValueError(f"residual_scale = {tuple(residual_scale)!r} must be two positive numbers")
    return np.concatenate([np.full(max_corners, float(residual_scale[0])), np.full(3, float(residual_scale[1]))])


@dataclass(frozen=True)
class CornerPolicy:
    """The per-corner network as numpy arrays (module docstring), for any corner count.

    Attributes
    ----------
    env_id : str
        The environment it was trained on.
    corner_shift, corner_scale : ndarray, shape (len(CORNER_INPUTS),)
        Per-corner input normalisation ``(x - shift) / scale``.
    global_shift, global_scale : ndarray, shape (len(GLOBAL_INPUTS),)
    embed_w : ndarray, shape (H, len(CORNER_INPUTS)); embed_b : (H,)
    conv_w : tuple of ndarray, each (H, H, 3); conv_b : tuple of (H,)
    vt_w : ndarray, shape (1, H); vt_b : (1,)
    pool_w : ndarray, shape (H, 2 H + len(GLOBAL_INPUTS)); pool_b : (H,)
    pole_w : ndarray, shape (3, H); pole_b : (3,)
    prior_accel_fraction, prior_velocity_margin : float
        The arc prior's share of the joint limits and v_r margin (dimensionless).
    vt_fraction : tuple of float
        The action codec's v_t range as fractions of v_plan (:class:`~mk3s_gym.core.codec.ActionScaling`)
        of the env it was trained on: its actions decode with it.
    residual_scale : tuple of float
        Action units per unit of the clipped network output: (v_t entries, pole entries).
    pole_prior : tuple of float
        The poles' prior (mu1, mu2, gamma) in action units, to which their residual is added.
    plannable : bool
        Lower decoded v_t that a line cannot join (module docstring) in :meth:`settings`.
    meta : dict
        How it was trained (algorithm, steps, command); JSON-serialisable.
    """

    env_id: str
    corner_shift: FloatArray
    corner_scale: FloatArray
    global_shift: FloatArray
    global_scale: FloatArray
    embed_w: FloatArray
    embed_b: FloatArray
    conv_w: tuple[FloatArray, ...]
    conv_b: tuple[FloatArray, ...]
    vt_w: FloatArray
    vt_b: FloatArray
    pool_w: FloatArray
    pool_b: FloatArray
    pole_w: FloatArray
    pole_b: FloatArray
    prior_accel_fraction: float = 0.8
    prior_velocity_margin: float = 0.01
    vt_fraction: tuple[float, float] = ActionScaling().vt_fraction
    residual_scale: tuple[float, float] = (1.0, 1.0)
    pole_prior: tuple[float, float, float] = (0.0, 0.0, 0.0)
    plannable: bool = False
    meta: dict[str, Any] = field(default_factory=dict)

    #: No limit on the corner count (``mk3s tune`` checks policies that have one).
    max_corners: None = None
    prior: str = "arc"

    def __post_init__(self) -> None:
        h = self.embed_w.shape[0]
        shapes = {
            "corner_shift": (self.corner_shift.shape, (len(CORNER_INPUTS),)),
            "corner_scale": (self.corner_scale.shape, (len(CORNER_INPUTS),)),
            "global_shift": (self.global_shift.shape, (len(GLOBAL_INPUTS),)),
            "global_scale": (self.global_scale.shape, (len(GLOBAL_INPUTS),)),
            "embed_w": (self.embed_w.shape, (h, len(CORNER_INPUTS))),
            "vt_w": (self.vt_w.shape, (1, h)),
            "pool_w": (self.pool_w.shape, (h, 2 * h + len(GLOBAL_INPUTS))),
            "pole_w": (self.pole_w.shape, (3, h)),
        }
        for i, w in enumerate(self.conv_w):
            shapes[f"conv_w[{i}]"] = (w.shape, (h, h, 3))
        for name, (got, want) in shapes.items():
            if got != want:
                raise ValueError(f"{name} has shape {got}; a hidden width of {h} needs {want}")
        residual_vector(1, self.residual_scale)  # raises for a bad scale
        if len(self.pole_prior) != 3 or not all(-1.0 <= x <= 1.0 for x in self.pole_prior):
            raise ValueError(f"pole_prior = {self.pole_prior!r} must be three actions in [-1, 1]")

    @property
    def scaling(self) -> ActionScaling:
        """The action codec its actions are decoded with."""
        return ActionScaling(vt_fraction=self.vt_fraction)

    @property
    def hidden(self) -> int:
        """H: the width of the per-corner and pooled features."""
        return int(self.embed_w.shape[0])

    @property
    def n_parameters(self) -> int:
        arrays = [self.embed_w, self.embed_b, *self.conv_w, *self.conv_b, self.vt_w, self.vt_b, self.pool_w,
                  self.pool_b, self.pole_w, self.pole_b]  # fmt: skip
        return int(sum(a.size for a in arrays))

    def network_output(self, obs: NDArray[Any], prior_vt: NDArray[Any], max_corners: int) -> FloatArray:
        """The raw network output, shape (B, K + 3), before the prior is added and the clip."""
        corners, glob, mask = split_inputs(obs, prior_vt, max_corners)
        x = (corners - self.corner_shift) / self.corner_scale
        m = mask[..., None]
        h = libm.tanh(x @ self.embed_w.T + self.embed_b) * m
        for w, b in zip(self.conv_w, self.conv_b):
            h = libm.tanh(_conv3(h, w, b)) * m
        vt = (h @ self.vt_w.T + self.vt_b)[..., 0]
        pooled = masked_pools(h, mask)
        g = (glob - self.global_shift) / self.global_scale
        z = libm.tanh(np.concatenate([pooled, g], axis=1) @ self.pool_w.T + self.pool_b)
        poles = z @ self.pole_w.T + self.pole_b
        return np.concatenate([vt, poles], axis=1)

    def act(self, obs: NDArray[Any], max_corners: int) -> NDArray[np.float32]:
        """Actions in [-1, 1], shape (..., K + 3) float32, for observations (..., 14 K + 13) of layout K."""
        o = np.asarray(obs, dtype=np.float64)
        o2 = np.atleast_2d(o)
        prior = np.stack([prior_action(r, max_corners, self.prior_accel_fraction, self.prior_velocity_margin,
                                       self.scaling) for r in o2])  # fmt: skip
        prior[:, max_corners:] = self.pole_prior
        # SB3 clips PPO's action to the action space before the prior wrapper scales it and adds the prior.
        raw = np.clip(self.network_output(o2, prior[:, :max_corners], max_corners), -1.0, 1.0)
        out = np.clip(raw * self.output_scale(max_corners) + prior, -1.0, 1.0)
        return (out if o.ndim == 2 else out[0]).astype(np.float32)

    def output_scale(self, max_corners: int) -> FloatArray:
        """``residual_scale`` per action entry, shape (K + 3,)."""
        return residual_vector(max_corners, self.residual_scale)

    def settings(self, task: Task) -> Settings:
        """The policy's settings for ``task``, any corner count (v_t in m/s, poles in 1/s)."""
        n = len(task.waypoints) - 2
        k = max(n, 1)
        corners = None
        if n >= 1:
            try:  # the task's cached geometry has the observation's corners: no second derivation
                corners = corners_of(task.geometry, n)
            except ValueError:
                corners = None  # observe derives them, and raises as the planner does
        st = decode_action(self.act(observe(task, k, corners), k), task, self.scaling)
        if not self.plannable:
            return st
        from .analytic import plannable_corner_velocity

        return Settings(plannable_corner_velocity(task, st.corner_velocity), st.poles)

    def save(self, path: str | Path) -> Path:
        """Write the policy as ``.npz``, whole or not at all (temporary file, then rename)."""
        path = Path(path)
        arrays: dict[str, Any] = {
            "corner_shift": self.corner_shift, "corner_scale": self.corner_scale,
            "global_shift": self.global_shift, "global_scale": self.global_scale,
            "embed_w": self.embed_w, "embed_b": self.embed_b, "vt_w": self.vt_w, "vt_b": self.vt_b,
            "pool_w": self.pool_w, "pool_b": self.pool_b, "pole_w": self.pole_w, "pole_b": self.pole_b,
        }  # fmt: skip
        for i, (w, b) in enumerate(zip(self.conv_w, self.conv_b)):
            arrays[f"conv_w{i}"], arrays[f"conv_b{i}"] = w, b
        header = {
            "format": CORNER_POLICY_FORMAT, "env_id": self.env_id, "n_conv": len(self.conv_w),
            "prior_accel_fraction": self.prior_accel_fraction, "prior_velocity_margin": self.prior_velocity_margin,
            "vt_fraction": list(self.vt_fraction), "residual_scale": list(self.residual_scale),
            "pole_prior": list(self.pole_prior), "plannable": self.plannable, "meta": self.meta,
        }  # fmt: skip
        return write_policy_npz(path, arrays, header)


def corner_policy_from_npz(z: Any, header: dict[str, Any]) -> CornerPolicy:
    """A :class:`CornerPolicy` from an open ``.npz`` and its decoded header (``load_policy`` reads the file)."""
    n = int(header["n_conv"])

    def arr(key: str) -> FloatArray:
        return np.asarray(z[key], dtype=np.float64)

    return CornerPolicy(
        env_id=str(header["env_id"]),
        corner_shift=arr("corner_shift"), corner_scale=arr("corner_scale"),
        global_shift=arr("global_shift"), global_scale=arr("global_scale"),
        embed_w=arr("embed_w"), embed_b=arr("embed_b"),
        conv_w=tuple(arr(f"conv_w{i}") for i in range(n)), conv_b=tuple(arr(f"conv_b{i}") for i in range(n)),
        vt_w=arr("vt_w"), vt_b=arr("vt_b"), pool_w=arr("pool_w"), pool_b=arr("pool_b"),
        pole_w=arr("pole_w"), pole_b=arr("pole_b"),
        prior_accel_fraction=float(header["prior_accel_fraction"]),
        prior_velocity_margin=float(header["prior_velocity_margin"]),
        vt_fraction=(float(header["vt_fraction"][0]), float(header["vt_fraction"][1])),
        residual_scale=tuple(float(x) for x in header.get("residual_scale", (1.0, 1.0))),  # type: ignore[arg-type]
        pole_prior=tuple(float(x) for x in header.get("pole_prior", (0.0, 0.0, 0.0))),  # type: ignore[arg-type]
        plannable=bool(header.get("plannable", False)),
        meta=dict(header.get("meta", {})),
    )  # fmt: skip


def random_corner_policy(seed: int, hidden: int = 32, n_conv: int = 2, scale: float = 1.0) -> CornerPolicy:
    """A policy with random weights (normal, std ``scale / sqrt(fan_in)``) and unit normalisation: for tests
    and for checking that verification catches whatever a network proposes."""
    rng = np.random.default_rng(seed)
    nc, ng = len(CORNER_INPUTS), len(GLOBAL_INPUTS)

    def w(*shape: int) -> FloatArray:
        fan_in = int(np.prod(shape[1:]))
        return rng.normal(0.0, scale / np.sqrt(fan_in), size=shape)

    return CornerPolicy(
        env_id="random", corner_shift=np.zeros(nc), corner_scale=np.ones(nc), global_shift=np.zeros(ng),
        global_scale=np.ones(ng), embed_w=w(hidden, nc), embed_b=w(hidden, 1)[:, 0],
        conv_w=tuple(w(hidden, hidden, 3) for _ in range(n_conv)),
        conv_b=tuple(w(hidden, 1)[:, 0] for _ in range(n_conv)),
        vt_w=w(1, hidden), vt_b=w(1, 1)[:, 0], pool_w=w(hidden, 2 * hidden + ng), pool_b=w(hidden, 1)[:, 0],
        pole_w=w(3, hidden), pole_b=w(3, 1)[:, 0], meta={"random_seed": seed, "scale": scale},
    )  # fmt: skip
