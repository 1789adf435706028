"""A trained tuning policy as plain numpy: observation in, action (settings) out.

Inference needs neither torch nor Stable-Baselines3: :func:`mk3s_gym.agents.common.export_policy`
copies the deterministic actor of an SB3 model (PPO, SAC or TD3) into an
:class:`MlpPolicy`, saved as a small ``.npz``.  The package ships one, trained on
``mk3s_gym/RandomPath-v0`` (:data:`SHIPPED_POLICY`; the README gives its training command).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .analytic import Settings
from .config import Task
from .envs import ActionScaling, decode_action, observe

#: The policy shipped inside the package (trained on RandomPath-v0; see the README).
SHIPPED_POLICY = Path(__file__).with_name("policies") / "randompath_v0.npz"
ACTIVATIONS = ("tanh", "relu")
SQUASHES = ("clip", "tanh")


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
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation = {self.activation!r}; valid: {ACTIVATIONS}")
        if self.squash not in SQUASHES:
            raise ValueError(f"squash = {self.squash!r}; valid: {SQUASHES}")
        n_obs = 14 * self.max_corners + 13
        if self.weights[0].shape[1] != n_obs or self.weights[-1].shape[0] != self.max_corners + 3:
            raise ValueError(
                f"layer shapes {[w.shape for w in self.weights]} do not map {n_obs} observations "
                f"to {self.max_corners + 3} actions"
            )

    @property
    def n_parameters(self) -> int:
        return int(sum(w.size + b.size for w, b in zip(self.weights, self.biases)))

    def act(self, obs: NDArray[Any]) -> NDArray[np.float32]:
        """Actions in [-1, 1], shape (..., K + 3) float32, for observations of shape (..., 14 K + 13)."""
        x = (np.asarray(obs, dtype=np.float64) - self.obs_shift) / self.obs_scale
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = x @ w.T + b
            if i < last:
                x = np.tanh(x) if self.activation == "tanh" else np.maximum(x, 0.0)
        x = np.tanh(x) if self.squash == "tanh" else np.clip(x, -1.0, 1.0)
        return x.astype(np.float32)

    def settings(self, task: Task, scaling: ActionScaling = ActionScaling()) -> Settings:  # noqa: B008
        """The policy's settings for ``task`` (v_t in m/s, poles in 1/s)."""
        return decode_action(self.act(observe(task, self.max_corners)), task, scaling)

    def save(self, path: str | Path) -> Path:
        """Write the policy as ``.npz``, whole or not at all (temporary file, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, Any] = {"obs_shift": self.obs_shift, "obs_scale": self.obs_scale}
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            arrays[f"w{i}"], arrays[f"b{i}"] = w, b
        header = {
            "format": "mk3s-policy-1", "env_id": self.env_id, "max_corners": self.max_corners,
            "layers": len(self.weights), "activation": self.activation, "squash": self.squash, "meta": self.meta,
        }  # fmt: skip
        arrays["header"] = np.frombuffer(json.dumps(header, sort_keys=True).encode(), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(buf.getvalue())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path


def load_policy(path: str | Path | None = None) -> MlpPolicy:
    """Load a policy: an ``.npz`` from :meth:`MlpPolicy.save`, or an SB3 model ``.zip``
    (needs the ``rl`` extra).  ``None`` loads :data:`SHIPPED_POLICY`.

    Raises ValueError (naming the file) for a file that is neither.
    """
    p = SHIPPED_POLICY if path is None else Path(path)
    if not p.is_file():
        raise ValueError(f"policy file {str(p)!r} does not exist")
    if p.suffix == ".zip":
        try:
            from .agents.common import load_sb3_policy
        except ImportError as exc:  # torch / SB3 missing
            raise ValueError(f"{p}: loading an SB3 model needs the rl extra (pip install -e '.[rl]'): {exc}") from None
        return load_sb3_policy(p)
    try:
        with np.load(p, allow_pickle=False) as z:
            header = json.loads(bytes(z["header"]).decode())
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
                meta=dict(header.get("meta", {})),
            )
    except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: not a policy file (.npz from mk3s train, or an SB3 .zip): {exc}") from None
