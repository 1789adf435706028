"""An SB3 ``VecEnv`` over a gymnasium ``VectorEnv``: ``mk3s train`` on the native vector env.

``gymnasium.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")``
builds :class:`mk3s_gym.envs.Mk3sVectorEnv`, which steps its N sub-envs with one
batched compiled call.  SB3 speaks its own vector API (``reset() -> obs``,
``step() -> (obs, rewards, dones, infos)`` with one info dict per sub-env);
:class:`VectorEnvAdapter` translates, so SB3 trains on it as it does on a
``DummyVecEnv`` of single envs, with the same observations and rewards bit for bit.

Only vector envs whose ``metadata["autoreset_mode"]`` is ``SAME_STEP`` are taken:
SB3 expects a done sub-env's returned observation to be the *next* episode's first
one, with the final observation in ``infos[i]["terminal_observation"]``, which is
what ``SAME_STEP`` gives.  (``NEXT_STEP`` would return the final observation and
spend the next call on a reset-only transition.)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.vec_env import VecEnv, VecMonitor
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

__all__ = ["VectorEnvAdapter", "make_native_vec_env"]

# Keys of a gymnasium vector info that are not per-step values of a sub-env.
_FINAL_KEYS = ("final_obs", "final_info")


def _row(info: Mapping[str, Any], i: int, skip: Sequence[str] = ()) -> dict[str, Any]:
    """Sub-env ``i``'s entries of a gymnasium vector info dict (arrays with ``_key`` masks).

    Only array-valued keys are taken (one element each, so the dict stays cheap:
    a handful of numpy scalars); nested dicts other than ``final_info`` are skipped.
    """
    out: dict[str, Any] = {}
    for key, value in info.items():
        if key.startswith("_") or key in skip or not isinstance(value, np.ndarray):
            continue
        mask = info.get("_" + key)
        if mask is None or mask[i]:
            out[key] = value[i]
    return out


class VectorEnvAdapter(VecEnv):
    """SB3 ``VecEnv`` view of a gymnasium ``VectorEnv`` with ``SAME_STEP`` autoreset.

    Parameters
    ----------
    venv : gymnasium.vector.VectorEnv
        E.g. ``gymnasium.make_vec("mk3s_gym/RandomPath-v0", num_envs=N,
        vectorization_mode="vector_entry_point")``.

    Notes
    -----
    The conversion follows ``DummyVecEnv``:

    * ``rewards`` are float32 and ``dones = terminated | truncated``;
    * for a done sub-env, ``infos[i]`` holds the ended step's info (from the vector
      info's ``final_info``), ``"terminal_observation"`` (its final observation) and
      ``"TimeLimit.truncated"`` (truncated and not terminated); the returned
      observation is the next episode's first one and that reset's info goes to
      ``reset_infos[i]``;
    * for a running sub-env, ``infos[i]`` holds the step's info.

    Only array-valued info entries are copied (numpy scalars), so the per-sub-env
    dicts stay small; ``Mk3sVectorEnv`` reports ``task_seed`` and the scalars of
    :data:`mk3s_gym.envs.VECTOR_INFO_KEYS` plus ``reward``.

    Seeding: :meth:`seed` (SB3's) stores ``seed + i`` for sub-env i and the next
    :meth:`reset` passes that list to the vector env, as ``DummyVecEnv`` passes
    ``seed + i`` to its env i.

    ``get_attr``, ``set_attr``, ``env_method`` and ``env_is_wrapped`` act on the
    vector env's sub-envs when it exposes them as ``envs`` (``Mk3sVectorEnv`` and
    gymnasium's ``SyncVectorEnv`` do); otherwise the first three use gymnasium's
    ``get_attr`` / ``set_attr`` / ``call`` on all sub-envs (no ``indices``), and
    ``env_is_wrapped`` says False.
    """

    def __init__(self, venv: gym.vector.VectorEnv) -> None:
        mode = venv.metadata.get("autoreset_mode")
        if mode != gym.vector.AutoresetMode.SAME_STEP:
            raise ValueError(
                f"the vector env's autoreset mode is {mode!r}; VectorEnvAdapter needs AutoresetMode.SAME_STEP"
            )
        self.venv = venv
        self._actions: NDArray[Any] | None = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

    # ---------------------------------------------------------------- reset / step

    def reset(self) -> VecEnvObs:
        """Reset every sub-env (with the seeds and options set since the last reset); the observations (N, ...)."""
        seed: list[int | None] | None = None if all(s is None for s in self._seeds) else list(self._seeds)
        options: dict[str, Any] | None = None
        if any(self._options):
            if any(o != self._options[0] for o in self._options):
                raise ValueError("the vector env takes one options dict for every sub-env; set the same for all")
            options = dict(self._options[0])
        # A list of per-sub-env seeds: Mk3sVectorEnv and gymnasium's own vector envs take one.
        obs, info = self.venv.reset(seed=seed, options=options)  # type: ignore[arg-type]
        self.reset_infos = [_row(info, i) for i in range(self.num_envs)]
        # Seeds and options apply to one reset, as in DummyVecEnv.
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        assert self._actions is not None, "step_async first"
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        self._actions = None
        term = np.asarray(terminated, dtype=bool)
        trunc = np.asarray(truncated, dtype=bool)
        dones = term | trunc
        final_obs = info.get("final_obs")
        final_info = info.get("final_info", {})
        final_mask = info.get("_final_info")
        infos: list[dict[str, Any]] = []
        for i in range(self.num_envs):
            if dones[i]:
                step_info = _row(final_info, i) if final_mask is None or final_mask[i] else {}
                # A view of this step's fresh final_obs array: nothing else writes to it.
                step_info["terminal_observation"] = final_obs[i] if final_obs is not None else None
                self.reset_infos[i] = _row(info, i, _FINAL_KEYS)
            else:
                step_info = _row(info, i, _FINAL_KEYS)
            step_info["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
            infos.append(step_info)
        # float32 rewards, as DummyVecEnv's buffer holds them (SB3's rollout buffers are float32 too).
        return obs, np.asarray(rewards, dtype=np.float32), dones, infos

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seeds ``seed + i`` for sub-env i, used by the next :meth:`reset` (SB3's convention).

        Parameters
        ----------
        seed : int or None
            None draws one, as SB3 does.
        """
        return super().seed(seed)

    def close(self) -> None:
        self.venv.close()

    # ---------------------------------------------------------------- sub-env access

    def _sub_envs(self) -> list[gym.Env[Any, Any]] | None:
        envs = getattr(self.venv, "envs", None)
        return list(envs) if isinstance(envs, (list, tuple)) and len(envs) == self.num_envs else None

    def _targets(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, (int, np.integer)):
            return [int(indices)]
        return [int(i) for i in indices]

    def _no_indices(self, what: str, indices: VecEnvIndices) -> None:
        if indices is not None and self._targets(indices) != list(range(self.num_envs)):
            raise NotImplementedError(f"{what} with indices needs a vector env that exposes its sub-envs as .envs")

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Attribute ``attr_name`` of each target sub-env."""
        envs = self._sub_envs()
        if envs is not None:
            return [envs[i].get_wrapper_attr(attr_name) for i in self._targets(indices)]
        values = list(self.venv.get_attr(attr_name))  # type: ignore[attr-defined]
        return [values[i] for i in self._targets(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set attribute ``attr_name`` to ``value`` on each target sub-env."""
        envs = self._sub_envs()
        if envs is not None:
            for i in self._targets(indices):
                setattr(envs[i], attr_name, value)
            return
        self._no_indices("set_attr", indices)
        self.venv.set_attr(attr_name, value)  # type: ignore[attr-defined]

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call ``method_name(*method_args, **method_kwargs)`` on each target sub-env; their results."""
        envs = self._sub_envs()
        if envs is not None:
            return [
                envs[i].get_wrapper_attr(method_name)(*method_args, **method_kwargs) for i in self._targets(indices)
            ]
        self._no_indices("env_method", indices)
        return list(self.venv.call(method_name, *method_args, **method_kwargs))  # type: ignore[attr-defined]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """Whether each target sub-env is wrapped in ``wrapper_class`` (False when the sub-envs are hidden)."""
        envs = self._sub_envs()
        targets = self._targets(indices)
        return [is_wrapped(envs[i], wrapper_class) for i in targets] if envs is not None else [False] * len(targets)


def make_native_vec_env(
    env_id: str, n_envs: int, seed: int | None = None, env_kwargs: Mapping[str, Any] | None = None
) -> VecMonitor:
    """``env_id``'s native vector env for SB3: :class:`VectorEnvAdapter` in a ``VecMonitor``.

    The SB3 counterpart of ``make_vec_env(env_id, n_envs, seed, env_kwargs=...)``:
    the same sub-env seeds (``seed + i`` at the first reset) and the episode
    statistics SB3 logs (``info["episode"]``: return, length 1, wall time s), which
    ``make_vec_env`` gets from a ``Monitor`` per env.

    Parameters
    ----------
    env_id : str
        A registered id with a ``vector_entry_point`` (every id of ``mk3s_gym.ENV_IDS``).
    n_envs : int
        Sub-envs N.
    seed : int or None
        Seed of sub-env 0 at the first reset (None: drawn by SB3).
    env_kwargs : mapping, optional
        Keyword arguments of each sub-env (those of :class:`mk3s_gym.envs.Mk3sEnv`).
    """
    import mk3s_gym  # noqa: F401  (registers the ids)

    venv = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point", **dict(env_kwargs or {}))
    adapter = VectorEnvAdapter(venv)
    adapter.seed(seed)
    return VecMonitor(adapter)
