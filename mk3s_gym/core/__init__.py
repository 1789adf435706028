"""The simulation core: the types every tuner, env, policy and agent shares.

``Settings`` (what a tuner chooses), the action codec (:mod:`~mk3s_gym.core.codec`:
settings <-> actions in [-1, 1]), the observation layout
(:mod:`~mk3s_gym.core.layout`: feature names, slices and scales), the reward
(:mod:`~mk3s_gym.core.reward`), and the functional form
(:mod:`~mk3s_gym.core.functional`): ``prepare(task) -> TaskState``,
``transition(state, settings) -> Outcome`` and ``transition_batch``, which runs
many settings in one compiled, parallel call (:mod:`~mk3s_gym.core.kernel`), and
``reward_batch``, their rewards alone, each run stopping once it is certain to fall
below a given floor (what a search needs).
"""

from __future__ import annotations

from typing import Any

from .settings import Settings

# The rest imports the planner and numba kernels: loaded on first use, so that
# modules low in the import graph (the analytical tuner) can take Settings from here.
_LAZY = {
    "ActionScaling": "codec", "decode_action": "codec", "encode_settings": "codec",
    "ObservationLayout": "layout", "observe": "layout",
    "RewardParams": "reward", "RewardScales": "reward", "RewardTerms": "reward", "reward_terms": "reward",
    "Outcome": "functional", "TaskState": "functional", "prepare": "functional", "transition": "functional",
    "transition_batch": "functional", "reward_batch": "functional", "Plant": "plant", "NOMINAL_PLANT": "plant",
}  # fmt: skip

__all__ = ["Settings", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
