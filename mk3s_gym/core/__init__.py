"""The simulation core: the types every tuner, env, policy and agent shares.

``Settings`` (what a tuner chooses), the action codec (settings <-> actions in
[-1, 1]), the observation layout (feature names, slices and scales), and the
functional form ``prepare(task) -> TaskState``, ``transition(state, settings) ->
Outcome`` with its batch form.
"""

from .settings import Settings

__all__ = ["Settings"]
