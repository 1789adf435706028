"""The constrained view of the envs: a graded cost of constraints (5)-(7) and the unpenalised reward.

Safe-RL libraries (safety-gymnasium, OmniSafe) pose a constrained MDP: maximise the expected
reward subject to a bound on the expected cost, with reward and cost reported apart.  This
module defines that cost from a run's :class:`~mk3s_gym.metrics.Metrics` as pure functions,
the reward without penalties from its :class:`~mk3s_gym.core.reward.RewardTerms`, and
:class:`SafetyStepWrapper`, which returns safety-gymnasium's six-tuple from ``step``.

The cost is a sum over the three constraints of a normalised, dimensionless violation:

=============== ======================================= ===================================
constraint      broken when (``Metrics.satisfies``)      term when broken
=============== ======================================= ===================================
acceleration    a joint saturated on any sample          saturated fraction s, in (0, 1]
velocity        v_max > v_r (1 + SPEED_RTOL)             v_max / v_r - 1
tolerance       max contour error > rho                  e - 1, e = max contour error / rho
=============== ======================================= ===================================

A kept constraint's term is exactly 0 (inside the SPEED_RTOL slack the velocity constraint is
kept, so its term is 0 there too); a broken one's is at least :data:`MIN_COST_TERM`, so the
cost is 0 exactly when every entry of ``satisfies`` is true.  The magnitudes are those the
reward's graded penalties weigh (P5, P6, P7 in :class:`~mk3s_gym.envs.Mk3sEnv`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from .core.functional import Outcome
from .core.reward import RewardTerms
from .metrics import Metrics

__all__ = [
    "MIN_COST_TERM", "CostTerms", "SafetyStepWrapper", "acceleration_cost", "cost_terms", "outcome_cost_terms",
    "tolerance_cost", "unpenalized_reward", "velocity_cost",
]  # fmt: skip

#: The smallest cost term of a broken constraint (dimensionless).  The ratios above are positive
#: for any broken constraint of finite scores, but the contract "0 exactly when kept" rests on this
#: floor, not on rounding: a tiny saturated fraction, or a NaN score (which keeps no constraint),
#: still costs.
MIN_COST_TERM = 2.0**-52


def _broken(magnitude: float) -> float:
    """A broken constraint's term: ``magnitude``, raised to :data:`MIN_COST_TERM` (NaN too)."""
    return magnitude if magnitude > MIN_COST_TERM else MIN_COST_TERM


def acceleration_cost(metrics: Metrics) -> float:
    """Constraint (5)'s term: the fraction of samples with a saturated joint (0 if none).

    Parameters
    ----------
    metrics : Metrics
        The run's scores.

    Returns
    -------
    float
        0 if ``metrics.satisfies["acceleration"]``, else the saturated fraction, in (0, 1].
    """
    return 0.0 if metrics.satisfies["acceleration"] else _broken(metrics.saturated_fraction)


def velocity_cost(metrics: Metrics, rated_velocity: float) -> float:
    """Constraint (6)'s term: the peak speed's relative excess over v_r (0 if within the slack).

    Parameters
    ----------
    metrics : Metrics
        The run's scores.
    rated_velocity : float
        The task's v_r (m/s).

    Returns
    -------
    float
        0 if ``metrics.satisfies["velocity"]`` (peak speed <= v_r (1 + SPEED_RTOL)), else
        ``v_max / v_r - 1`` (at least SPEED_RTOL, about 1e-6, by the slack).
    """
    if metrics.satisfies["velocity"]:
        return 0.0
    return _broken(metrics.max_speed_mps / rated_velocity - 1.0)


def tolerance_cost(metrics: Metrics, tolerance: float) -> float:
    """Constraint (7)'s term: how far the worst contour error leaves the tube, relative to rho.

    Parameters
    ----------
    metrics : Metrics
        The run's scores.
    tolerance : float
        The task's rho (m).

    Returns
    -------
    float
        0 if ``metrics.satisfies["tolerance"]``, else ``e - 1`` with e = max contour error / rho.
    """
    if metrics.satisfies["tolerance"]:
        return 0.0
    return _broken(metrics.max_contour_error_m / tolerance - 1.0)


@dataclass(frozen=True)
class CostTerms:
    """The cost of one run per constraint (dimensionless, each >= 0); keys as ``Metrics.satisfies``.

    Attributes
    ----------
    acceleration : float
        (5): the saturated fraction (:func:`acceleration_cost`).
    velocity : float
        (6): ``v_max / v_r - 1`` (:func:`velocity_cost`).
    tolerance : float
        (7): ``e - 1`` (:func:`tolerance_cost`).
    """

    acceleration: float
    velocity: float
    tolerance: float

    @property
    def total(self) -> float:
        """The cost: the sum of the terms, 0 exactly when every constraint is kept (a sum of
        non-negative floats is 0 only if each is)."""
        return self.acceleration + self.velocity + self.tolerance

    def to_dict(self) -> dict[str, float]:
        return {"acceleration": self.acceleration, "velocity": self.velocity, "tolerance": self.tolerance}


def cost_terms(metrics: Metrics, rated_velocity: float, tolerance: float) -> CostTerms:
    """The :class:`CostTerms` of a run.

    Parameters
    ----------
    metrics : Metrics
        The run's scores.
    rated_velocity : float
        The task's v_r (m/s).
    tolerance : float
        The task's rho (m).
    """
    return CostTerms(
        acceleration_cost(metrics), velocity_cost(metrics, rated_velocity), tolerance_cost(metrics, tolerance)
    )


def outcome_cost_terms(outcome: Outcome) -> CostTerms:
    """The :class:`CostTerms` of an executed setting, with its task's v_r and rho.

    The constraints are those of the run executed: for a setting the planner rejected, the
    run at the lowered corner speeds (``outcome.executed``); being unplannable is no
    constraint of its own (see :class:`~mk3s_gym.envs.Mk3sEnv`, Rewards).
    """
    task = outcome.state.task
    return cost_terms(outcome.metrics, task.rated_velocity, task.tolerance)


def unpenalized_reward(terms: RewardTerms) -> float:
    """The reward without its penalties: the time and contour terms (dimensionless).

    ``-t_cycle / t_ref - w e`` of the run executed (a run that never settles is charged its
    whole simulated horizon by the time term); the constraint penalties P5-P7, the settling
    penalty and P_plan are left out.
    """
    return terms.time + terms.contour


class SafetyStepWrapper(gym.Wrapper):  # type: ignore[type-arg]
    """safety-gymnasium's step: ``(obs, reward, cost, terminated, truncated, info)``.

    The cost is ``info["cost"]`` (see the module docstring).  The reward is the unpenalised
    ``info["reward_unpenalized"]`` by default, as safety-gymnasium's rewards leave the cost
    out; ``penalized=True`` passes the env's own reward (penalties included) instead, which is
    what safety-gymnasium's ``Gymnasium2SafetyGymnasium`` would give.

    Parameters
    ----------
    env : gymnasium.Env
        An mk3s env (e.g. ``gymnasium.make("mk3s_gym/RandomPath-v1")``), or any env whose
        step info holds ``cost`` (and ``reward_unpenalized`` unless ``penalized``).
    penalized : bool
        Return the penalised reward rather than the unpenalised one.
    """

    def __init__(self, env: gym.Env, penalized: bool = False) -> None:  # type: ignore[type-arg]
        if not isinstance(penalized, (bool, np.bool_)):  # "no" would be true
            raise ValueError(f"penalized = {penalized!r} must be True or False")
        super().__init__(env)
        self.penalized = bool(penalized)

    def step(  # type: ignore[override]
        self, action: Any
    ) -> tuple[Any, float, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        missing = [k for k in ("cost",) + (() if self.penalized else ("reward_unpenalized",)) if k not in info]
        if missing:
            raise ValueError(f"the wrapped env's step info has no {missing[0]!r}; SafetyStepWrapper needs it")
        r: SupportsFloat = reward if self.penalized else info["reward_unpenalized"]
        return obs, float(r), float(info["cost"]), terminated, truncated, info
