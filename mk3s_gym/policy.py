"""A trained tuning policy as plain numpy: observation in, action (settings) out.

Inference needs neither torch nor Stable-Baselines3: :func:`mk3s_gym.agents.common.export_policy`
copies the deterministic actor of an SB3 model (PPO, SAC or TD3) into an
:class:`MlpPolicy`, saved as a small ``.npz``; the per-corner network of
:mod:`mk3s_gym.corner_policy` (any corner count) is saved the same way.  The package ships
:data:`SHIPPED_POLICY`, a corner policy trained on ``mk3s_gym/RandomPath-v1``, and keeps
:data:`SHIPPED_POLICY_V0`, the fixed-K MLP of ``mk3s_gym/RandomPath-v0`` that earlier
results refer to (docs/training.md gives both training commands).
"""

from __future__ import annotations

import functools
import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from . import libm
from .arm import ArmParams, jacobian, jdot_qd
from .config import Task, experiment_task
from .core import Settings
from .core.codec import ActionScaling, decode_action, unlerp_log
from .core.layout import ObservationLayout, observe
from .io import atomic_write_bytes

if TYPE_CHECKING:
    from .corner_policy import CornerPolicy

#: The policy ``mk3s tune`` runs by default: a corner policy (any corner count) trained on RandomPath-v1.
SHIPPED_POLICY = Path(__file__).with_name("policies") / "randompath_v1.npz"
#: The first shipped policy: an MLP of RandomPath-v0 (at most 6 corners), kept for its published results.
SHIPPED_POLICY_V0 = Path(__file__).with_name("policies") / "randompath_v0.npz"
ACTIVATIONS = ("tanh", "relu")
SQUASHES = ("clip", "tanh")
PRIORS = ("none", "arc")
#: Arc points per corner at which the prior evaluates the joint demand (ends included).
PRIOR_ARC_POINTS = 9


@functools.lru_cache(maxsize=1)
def _default_arm() -> ArmParams:
    """The chapter's arm (frozen), which every env task uses; read once."""
    return experiment_task().arm


def arc_speed_limit(obs: NDArray[Any], max_corners: int, accel_fraction: float, arm: ArmParams) -> NDArray[np.float64]:
    """Per corner, the largest arc speed (m/s) keeping every joint within ``accel_fraction`` of its limit.

    Computed from the observation alone (the physics of deviations §5, as in
    :func:`mk3s_gym.pipeline.kinematic_corner_limits`, but cheap): on the arc of
    radius r from the incoming to the outgoing direction, at speed v, the joints
    need ``qdd = v^2 J^-1 (n(phi) / r - Jdot(q, J^-1 t(phi)) J^-1 t(phi))``, with
    J taken at the corner waypoint (the arc is millimetres long).  The minimum over
    ``PRIOR_ARC_POINTS`` points and the joints of ``sqrt(a_j / |c_j|)`` is within
    1 % of the exact limit on 98 % of RandomPath corners (-1.6 % to +3.3 % on all
    1402 corners of 400 tasks; the exact one refines a 257-point grid and takes ~25 ms).
    Padding corners and straight ones get ``inf``.

    Parameters
    ----------
    obs : ndarray, shape (14 K + 13,)
    max_corners : int
        K.
    accel_fraction : float
        Share of each joint limit the arc may use (a task's ``1 - accel_margin``).
    arm : ArmParams

    Returns
    -------
    ndarray, shape (K,)
    """
    lay = ObservationLayout(max_corners)
    o = np.asarray(obs, dtype=float)
    blk = lay.corner_blocks(o, physical=True)
    a = lay.task_values(o, physical=True)[lay.task_slice("accel_limit1_radps2", "accel_limit3_radps2")] * accel_fraction
    out = np.full(max_corners, np.inf)
    din = blk[:, lay.corner_slice("dir_in_x", "dir_in_z")]
    dout = blk[:, lay.corner_slice("dir_out_x", "dir_out_z")]
    e = dout - np.sum(dout * din, axis=1, keepdims=True) * din
    ne = np.linalg.norm(e, axis=1)
    radius = blk[:, lay.corner_index("radius_m")]
    live = np.flatnonzero((blk[:, lay.corner_index("mask")] > 0.5) & (radius > 0) & (ne > 1e-9))
    if live.size == 0:
        return out
    din, e, r, q = din[live], e[live] / ne[live, None], radius[live], blk[live, lay.corner_slice("q1_rad", "q3_rad")]
    turn = np.pi - blk[live, lay.corner_index("beta_rad")]
    phi = np.linspace(0.0, 1.0, PRIOR_ARC_POINTS)[None, :, None] * turn[:, None, None]  # (n, P, 1)
    t = np.cos(phi) * din[:, None] + np.sin(phi) * e[:, None]
    nrm = -np.sin(phi) * din[:, None] + np.cos(phi) * e[:, None]
    jinv = np.linalg.inv(jacobian(q, arm))  # (n, 3, 3)
    qd = np.einsum("nij,npj->npi", jinv, t)  # per unit speed
    qq = np.broadcast_to(q[:, None], qd.shape)
    c = np.einsum("nij,npj->npi", jinv, nrm / r[:, None, None] - jdot_qd(qq, qd, arm))
    demand = np.max(np.abs(c), axis=1)  # (n, 3)
    out[live] = np.sqrt(np.min(a / np.maximum(demand, 1e-300), axis=1))
    return out


def prior_action(
    obs: NDArray[Any],
    max_corners: int,
    accel_fraction: float,
    velocity_margin: float,
    scaling: ActionScaling = ActionScaling(),  # noqa: B008
    arm: ArmParams | None = None,
) -> NDArray[np.float64]:
    """The ``"arc"`` prior: v_t at :func:`arc_speed_limit` (capped at v_plan) in action units; poles 0.

    Shape (K + 3,).  A residual policy adds its output to this and clips to [-1, 1].
    """
    arm = arm or _default_arm()
    vr = float(ObservationLayout(max_corners).task_value(obs, "rated_velocity_mps"))
    v_plan = vr * (1.0 - velocity_margin)
    lo, hi = scaling.vt_fraction
    f = np.clip(arc_speed_limit(obs, max_corners, accel_fraction, arm) / v_plan, lo, hi)
    prior = np.zeros(max_corners + 3)
    prior[:max_corners] = unlerp_log(f, lo, hi)
    return prior


@dataclass(frozen=True)
class MlpPolicy:
    """A deterministic multilayer-perceptron policy.

    ``x = (obs - obs_shift) / obs_scale``, then hidden layers
    ``x = act(W x + b)`` and a linear output layer, squashed into [-1, 1] by
    ``squash`` ("clip": PPO's Gaussian mean clipped as SB3 clips it; "tanh":
    SAC and TD3).

    Attributes
    ----------
    env_id : str
        The environment it was trained on.
    max_corners : int
        K of that environment: observations have 14 K + 13 entries, actions K + 3.
    obs_shift, obs_scale : ndarray, shape (14 K + 13,)
    weights, biases : tuple of ndarray
        Layer i maps ``weights[i].shape[1]`` inputs to ``weights[i].shape[0]`` outputs.
    activation : {"tanh", "relu"}
    squash : {"clip", "tanh"}
    prior : {"none", "arc"}
        "arc": a residual policy.  The network sees the observation followed by the
        prior's K v_t entries (:func:`prior_action`) and its output is added to
        the prior, then clipped to [-1, 1].
    prior_accel_fraction, prior_velocity_margin : float
        The prior's share of the joint limits and v_r margin (RandomPath's 0.8 and 0.01).
    meta : dict
        How it was trained (algorithm, steps, command, wall time); JSON-serialisable.
    """

    env_id: str
    max_corners: int
    obs_shift: NDArray[np.float64]
    obs_scale: NDArray[np.float64]
    weights: tuple[NDArray[np.float64], ...]
    biases: tuple[NDArray[np.float64], ...]
    activation: str = "tanh"
    squash: str = "clip"
    prior: str = "none"
    prior_accel_fraction: float = 0.8
    prior_velocity_margin: float = 0.01
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation = {self.activation!r}; valid: {ACTIVATIONS}")
        if self.squash not in SQUASHES:
            raise ValueError(f"squash = {self.squash!r}; valid: {SQUASHES}")
        if self.prior not in PRIORS:
            raise ValueError(f"prior = {self.prior!r}; valid: {PRIORS}")
        n_obs = ObservationLayout(self.max_corners).size + (self.max_corners if self.prior == "arc" else 0)
        if self.weights[0].shape[1] != n_obs or self.weights[-1].shape[0] != self.max_corners + 3:
            raise ValueError(
                f"layer shapes {[w.shape for w in self.weights]} do not map {n_obs} observations "
                f"to {self.max_corners + 3} actions"
            )

    @property
    def n_parameters(self) -> int:
        return int(sum(w.size + b.size for w, b in zip(self.weights, self.biases)))

    def prior_of(self, obs: NDArray[Any]) -> NDArray[np.float64]:
        """The prior actions, shape (n, K + 3), of observations (n, 14 K + 13); zeros for ``prior="none"``."""
        o = np.atleast_2d(np.asarray(obs, dtype=np.float64))
        if self.prior == "none":
            return np.zeros((o.shape[0], self.max_corners + 3))
        return np.stack([
            prior_action(row, self.max_corners, self.prior_accel_fraction, self.prior_velocity_margin) for row in o
        ])  # fmt: skip

    def network_input(self, obs: NDArray[Any], prior: NDArray[Any] | None = None) -> NDArray[np.float64]:
        """What the network sees: the observation, then (residual policies) the prior's v_t entries."""
        o = np.asarray(obs, dtype=np.float64)
        if self.prior == "none":
            return o
        pr = self.prior_of(o) if prior is None else np.atleast_2d(prior)
        x = np.concatenate([np.atleast_2d(o), pr[:, : self.max_corners]], axis=1)
        return x if o.ndim == 2 else x[0]

    def act(self, obs: NDArray[Any], max_corners: int | None = None) -> NDArray[np.float32]:
        """Actions in [-1, 1], shape (..., K + 3) float32, for observations of shape (..., 14 K + 13).

        ``max_corners``: the observations' K, if given (as :meth:`CornerPolicy.act` takes it); it must be
        the policy's own.
        """
        if max_corners is not None and max_corners != self.max_corners:
            raise ValueError(f"this policy takes observations of max_corners = {self.max_corners}, not {max_corners}")
        o = np.asarray(obs, dtype=np.float64)
        prior = self.prior_of(o)
        raw = self.network_output(self.network_input(o, prior))
        if self.prior == "none":
            return raw.astype(np.float32)
        out = np.clip(np.atleast_2d(raw) + prior, -1.0, 1.0)
        return (out if o.ndim == 2 else out[0]).astype(np.float32)

    def network_output(self, x: NDArray[Any]) -> NDArray[np.float64]:
        """The network's squashed output (in [-1, 1]) for its input x (normalised here)."""
        x = (np.asarray(x, dtype=np.float64) - self.obs_shift) / self.obs_scale
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = x @ w.T + b
            if i < last:
                x = libm.tanh(x) if self.activation == "tanh" else np.maximum(x, 0.0)
        return libm.tanh(x) if self.squash == "tanh" else np.clip(x, -1.0, 1.0)

    def settings(self, task: Task, scaling: ActionScaling = ActionScaling()) -> Settings:  # noqa: B008
        """The policy's settings for ``task`` (v_t in m/s, poles in 1/s)."""
        return decode_action(self.act(observe(task, self.max_corners)), task, scaling)

    def save(self, path: str | Path) -> Path:
        """Write the policy as ``.npz``, whole or not at all (temporary file, then rename)."""
        path = Path(path)
        arrays: dict[str, Any] = {"obs_shift": self.obs_shift, "obs_scale": self.obs_scale}
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            arrays[f"w{i}"], arrays[f"b{i}"] = w, b
        header = {
            "format": "mk3s-policy-1", "env_id": self.env_id, "max_corners": self.max_corners,
            "layers": len(self.weights), "activation": self.activation, "squash": self.squash, "meta": self.meta,
            "prior": self.prior, "prior_accel_fraction": self.prior_accel_fraction,
            "prior_velocity_margin": self.prior_velocity_margin,
        }  # fmt: skip
        return write_policy_npz(path, arrays, header)


def write_policy_npz(path: Path, arrays: dict[str, Any], header: dict[str, Any]) -> Path:
    """A policy file: ``arrays`` plus the JSON ``header`` (its ``format`` tells :func:`load_policy`
    the kind), written whole or not at all (temporary file, then rename)."""
    arrays = {**arrays, "header": np.frombuffer(json.dumps(header, sort_keys=True).encode(), dtype=np.uint8)}
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_policy(path: str | Path | None = None) -> MlpPolicy | CornerPolicy:
    """Load a policy: an ``.npz`` from :meth:`MlpPolicy.save`, or an SB3 model ``.zip``
    (needs the ``rl`` extra).  ``None`` loads :data:`SHIPPED_POLICY`.

    Raises ValueError (naming the file) for a file that is neither.
    """
    p = SHIPPED_POLICY if path is None else Path(path)
    if p.is_dir():
        raise ValueError(f"policy file {str(p)!r} is a directory; give a policy.npz or an SB3 model.zip")
    if not p.is_file():
        raise ValueError(
            f"policy file {str(p)!r} does not exist; give a policy .npz (mk3s train writes one) or an SB3 "
            "model .zip, or leave the option out for the shipped policy"
        )
    if p.suffix == ".zip":
        try:
            from .agents.common import load_sb3_policy
        except ImportError as exc:  # torch / SB3 missing
            raise ValueError(f"{p}: loading an SB3 model needs the rl extra (pip install -e '.[rl]'): {exc}") from None
        return load_sb3_policy(p)
    if not zipfile.is_zipfile(p):  # an .npz is a zip archive; np.load would talk of pickles
        raise ValueError(f"{p}: not a policy file (.npz from mk3s train, or an SB3 .zip)")
    try:
        with np.load(p, allow_pickle=False) as z:
            header = json.loads(bytes(z["header"]).decode())
            from .corner_policy import CORNER_POLICY_FORMATS, corner_policy_from_npz

            if header.get("format") in CORNER_POLICY_FORMATS:
                return corner_policy_from_npz(z, header)
            if header.get("format") != "mk3s-policy-1":
                raise ValueError("not an mk3s policy")
            n = int(header["layers"])
            return MlpPolicy(
                env_id=str(header["env_id"]),
                max_corners=int(header["max_corners"]),
                obs_shift=np.asarray(z["obs_shift"], dtype=float),
                obs_scale=np.asarray(z["obs_scale"], dtype=float),
                weights=tuple(np.asarray(z[f"w{i}"], dtype=float) for i in range(n)),
                biases=tuple(np.asarray(z[f"b{i}"], dtype=float) for i in range(n)),
                activation=str(header["activation"]),
                squash=str(header["squash"]),
                prior=str(header.get("prior", "none")),
                prior_accel_fraction=float(header.get("prior_accel_fraction", 0.8)),
                prior_velocity_margin=float(header.get("prior_velocity_margin", 0.01)),
                meta=dict(header.get("meta", {})),
            )
    except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: not a policy file (.npz from mk3s train, or an SB3 .zip): {exc}") from None
