"""The reward: cycle time and contour error against the constraints (5)-(7)."""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

import numpy as np

from ..config import Task
from ..metrics import SPEED_RTOL
from ..pipeline import grid_samples
from ..planner import PathGeometry, plan
from .codec import ActionScaling


@dataclass(frozen=True)
class RewardParams:
    """Weights of the reward (see :class:`Mk3sEnv`, Rewards).  Dimensionless."""

    contour_weight: float = 0.2
    violation_penalty: float = 10.0
    saturation_weight: float = 10.0
    overspeed_weight: float = 10.0
    tube_weight: float = 1.0
    unsettled_penalty: float = 10.0

    def __post_init__(self) -> None:
        # A negative or non-finite weight would break the ordering the reward promises (a violating
        # run below every compliant one) or make it NaN; zero switches a term off.
        for f in dataclasses.fields(self):
            w = getattr(self, f.name)
            real = isinstance(w, numbers.Real) and not isinstance(w, (bool, np.bool_))
            if not (real and math.isfinite(w) and w >= 0.0):
                raise ValueError(f"RewardParams.{f.name} = {w!r} must be a finite number >= 0")
            if not isinstance(w, (int, float)):
                object.__setattr__(self, f.name, float(w))  # a numpy scalar (np.float32, ...) as the float it is

    @property
    def penalizes(self) -> bool:
        """Is any penalty weight non-zero?  With none (``violation_penalty``, the saturation,
        overspeed and tube weights and ``unsettled_penalty`` all 0) the reward has no
        penalty at all: the violation cost C is 0 too (:meth:`RewardScales.violation_cost`)."""
        return any(
            w != 0.0
            for w in (
                self.violation_penalty, self.saturation_weight, self.overspeed_weight, self.tube_weight,
                self.unsettled_penalty,
            )
        )  # fmt: skip


@dataclass(frozen=True)
class RewardScales:
    """Per-task time scales of the reward (s).

    Attributes
    ----------
    t_ref_s : float
        Path length / v_r.
    slowest_s : float
        The simulated horizon of the slowest setting the action space holds
        (every corner at the lowest v_t): no run's time term is below
        ``-slowest_s / t_ref_s``.
    """

    t_ref_s: float
    slowest_s: float

    def violation_cost(self, params: RewardParams) -> float:
        """What one broken constraint costs: more than a run that keeps them all can lose
        to time (at most t_slow / t_ref), contour error (at most the weight, e <= 1) and
        not settling together, so such a run always scores higher.

        0 for params with no penalty weight (:attr:`RewardParams.penalizes` False): the
        margin above exists to rank violations below compliant runs, which such params
        ask not to do, so their reward is the time and contour terms alone.
        """
        if not params.penalizes:
            return 0.0
        return (
            params.violation_penalty + params.unsettled_penalty + params.contour_weight
            + self.slowest_s / self.t_ref_s
        )  # fmt: skip


@dataclass(frozen=True)
class RewardTerms:
    """The reward's components (dimensionless); ``total`` is their sum."""

    time: float
    contour: float
    saturation: float
    overspeed: float
    tube: float
    unsettled: float
    unplannable: float
    total: float

    def to_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


def path_time_scale(task: Task) -> float:
    """t_ref (s): the polyline's length over v_r, the time scale of the reward."""
    return float(np.sum(np.linalg.norm(np.diff(task.waypoints, axis=0), axis=1)) / task.rated_velocity)


def reward_scales(
    task: Task,
    scaling: ActionScaling = ActionScaling(),  # noqa: B008
    geometry: PathGeometry | None = None,
) -> RewardScales:
    """The task's :class:`RewardScales` (plans the slowest setting once)."""
    vmin = task.planning_rated_velocity * scaling.vt_fraction[0]
    traj = plan(task.planner_input((vmin,) * len(task.corner_velocity)), geometry)
    # sample_grid's last time, float(n - 1) * ts, without the array (a slow horizon can be long).
    horizon = float(grid_samples(traj.duration, task.servo.ts) - 1) * task.servo.ts
    return RewardScales(path_time_scale(task), horizon)


def reward_terms(
    cycle_time_s: float,
    max_contour_error_m: float,
    saturated_fraction: float,
    max_speed_mps: float,
    horizon_s: float,
    task: Task,
    params: RewardParams = RewardParams(),  # noqa: B008
    scales: RewardScales | None = None,
    unplannable: bool = False,
) -> RewardTerms:
    """The reward of one executed trajectory (formula in :class:`Mk3sEnv`).

    ``scales`` defaults to :func:`reward_scales` of the task (one extra plan).
    """
    sc = scales or reward_scales(task)
    cost = sc.violation_cost(params)
    settled = math.isfinite(cycle_time_s)
    time = -(cycle_time_s if settled else horizon_s) / sc.t_ref_s
    unsettled = 0.0 if settled else -params.unsettled_penalty
    e = max_contour_error_m / task.tolerance
    contour = -params.contour_weight * e
    sat = -(cost + params.saturation_weight * saturated_fraction) if saturated_fraction > 0 else 0.0
    over = max_speed_mps / task.rated_velocity - 1.0
    overspeed = -(cost + params.overspeed_weight * over) if over > SPEED_RTOL else 0.0
    tube = -(cost + params.tube_weight * (e - 1.0)) if e > 1.0 else 0.0
    unplan = -cost if unplannable else 0.0
    total = time + contour + sat + overspeed + tube + unsettled + unplan
    return RewardTerms(time, contour, sat, overspeed, tube, unsettled, unplan, total)
