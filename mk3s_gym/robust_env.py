"""``mk3s_gym/RobustPath-v0``: RandomPath-v1's tasks run on mismatched servos, scored on the worst plant.

:class:`RobustPathEnv` is :class:`~mk3s_gym.envs.Mk3sEnv` with RandomPath-v1's
arguments and tasks.  **Tasks:** RandomPath-v1's, planned with their own margins;
with ``robust_margins=True`` each is planned instead with the robust margins for
the id's fraction f (:func:`~mk3s_gym.robust_headroom.plan_robust`: fixed
``accel_margin`` and ``velocity_margin`` derived from the gain bounds, so that a
setting keeping (5)-(7) on every plant of the box exists, at the price of much
slower lines: cycle times of minutes, and steps as slow).  The observation keeps
RandomPath-v1's layout.  **Step:** the
decoded setting runs on the task's M plant draws (:func:`~mk3s_gym.mismatch.draw_plants`) in one
:func:`~mk3s_gym.core.transition_batch` call, and the reward is the lowest of the
M rewards.  :class:`RobustPathVectorEnv` steps N tasks times M draws in one call.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from .config import Task
from .core.codec import V1_ACTION_SCALING
from .core.functional import Outcome, TaskState, transition_batch
from .core.plant import Plant
from .envs import VECTOR_INFO_KEYS, VECTOR_SAFETY_KEYS, Mk3sEnv, Mk3sVectorEnv, step_info, vector_info_column
from .mismatch import ROBUST_V0_MISMATCH, MismatchParams, draw_plants
from .robust_headroom import robust_task
from .safety import outcome_cost_terms, unpenalized_reward
from .tasks import V1_TASK_PARAMS

__all__ = ["ROBUST_ENV_KWARGS", "RobustPathEnv", "RobustPathVectorEnv", "worst_draw"]

#: The Mk3sEnv arguments RobustPath-v0 fixes: RandomPath-v1's.
ROBUST_ENV_KWARGS: dict[str, Any] = {
    "random_tasks": True, "task_params": V1_TASK_PARAMS, "max_corners": None, "scaling": V1_ACTION_SCALING,
    "legacy_margins": False,
}  # fmt: skip


def worst_draw(outcomes: list[Outcome]) -> int:
    """Index of the lowest reward among one setting's draws (the first of equal ones)."""
    return int(np.argmin([o.reward for o in outcomes]))


def robust_info(
    outcomes: list[Outcome], plants: tuple[Plant, ...], task_seed: int | None, action_clipped: int = 0
) -> dict[str, Any]:
    """A step's ``info``: the worst draw's entries as :class:`~mk3s_gym.envs.Mk3sEnv` reports them
    (:func:`~mk3s_gym.envs.step_info`), the constrained view's worst case, and every draw's reward,
    constraints, cost and plant."""
    w = worst_draw(outcomes)
    costs = [outcome_cost_terms(o) for o in outcomes]
    return {
        **step_info(outcomes[w], task_seed, action_clipped),
        "worst_draw": w,
        "draw_rewards": [float(o.reward) for o in outcomes],
        "draw_satisfies": [dict(o.metrics.satisfies) for o in outcomes],
        "draw_plants": [p.to_dict() for p in plants],
        # The constrained view (mk3s_gym.safety) of the worst case: the largest cost of any draw (per
        # term, and in all), and the lowest unpenalised reward.
        "cost": max(c.total for c in costs),
        "cost_terms": {k: max(c.to_dict()[k] for c in costs) for k in costs[0].to_dict()},
        "reward_unpenalized": min(unpenalized_reward(o.terms) for o in outcomes),
        "draw_costs": [c.total for c in costs],
    }


class RobustPathEnv(Mk3sEnv):
    """Choose settings that hold when the servo is not the one the compensator is designed for.

    ## Description

    RandomPath-v1 (:class:`~mk3s_gym.envs.Mk3sEnv`) with a mismatched servo.  The
    tasks are RandomPath-v1's, planned with their own (nominal) margins.  On many of
    them no setting keeps (5)-(7) on every plant: the lines run at the task's plan
    speed whatever the action, and the joints' differing lags bend them off the path
    (docs/robust.md).  ``robust_margins=True`` plans each task instead with the robust
    margins for the id's f (:func:`~mk3s_gym.robust_headroom.plan_robust`): planning
    acceleration limits low enough that no plant of the gain box saturates, and a plan
    speed v_plan low enough that the joints' differing lags keep the path within half
    the tolerance; a feasible setting then exists, but cycle times (and the time of a
    step) grow about tenfold (median), to minutes on some tasks.
    The compensator is designed for the task's nominal gains, which the observation
    shows; the taught data then runs on M = 8 *plants*, servos whose per-joint Kp
    and Kv are each the nominal value times ``(1 + delta)``, delta uniform in
    [-0.2, 0.2] and drawn on its own for every gain, with a transport delay of
    0, 1 or 2 samples on the taught data (:mod:`mk3s_gym.mismatch`).  The M plants
    are drawn from the task seed (``np.random.default_rng([task_seed,
    MISMATCH_STREAM])``), so the reward is a function of the task and the action
    alone.  The setting is scored on its worst plant.

    The delay only shifts the response (cycle time + d ts); the gains are what
    break constraints: a plant's ramp lag ``1 / Kp'`` differs from the
    ``1 / Kp`` the compensator cancels, by a different amount on each joint, which
    bends the end effector off the path, also on the lines, which run at v_r
    whatever the setting (docs/robust.md).

    ## Action Space

    RandomPath-v1's: ``Box(-1, 1, (27,), float32)``, 24 corner velocities then mu1, mu2 and
    gamma, decoded by ``V1_ACTION_SCALING`` (see :class:`~mk3s_gym.envs.Mk3sEnv`).

    ## Observation Space

    RandomPath-v1's: ``Box(-1000, 1000, (349,), float32)``, with the nominal gains.  The
    mismatch fraction is not observed: it is fixed for the id, and the plants are unknown to
    the agent, as they would be on a real arm.

    ## Rewards

    ``r = min over the M plants of r_v1(task, action, plant)``, where ``r_v1`` is
    RandomPath-v1's reward of the run on that plant (penalties P5-P7, P_settle and
    P_plan included).  So ``r`` keeps every constraint only if all M runs do.

    ## Starting State

    RandomPath-v1's: task ``k = np_random.integers(*task_seeds)`` of
    ``random_task(k, V1_TASK_PARAMS)``, or ``options={"task_seed": k}``; the same
    seeds, test set (``TEST_TASK_SEED + i``) and validation set.

    ## Episode End

    One step per episode: terminated after the M runs; never truncated.

    ## Arguments

    ``mismatch`` (:class:`~mk3s_gym.mismatch.MismatchParams`; default f = 0.2, delays
    (0, 1, 2), M = 8), and those of :class:`~mk3s_gym.envs.Mk3sEnv` but ``task``
    (``task_seeds``, ``reward``, ``render_mode``; the others are RandomPath-v1's by
    default).  ``MismatchParams(0.0, (0,), M)`` is RandomPath-v1 exactly.

    Actions outside the box are clipped to it as in RandomPath-v1 (``info["action_clipped"]``).

    ``info`` holds RandomPath-v1's keys for the worst plant's run (``reward_terms``,
    ``settings``, ``executed``, ``metrics``, ``error``, ``task_seed``, ``action_clipped``), and
    ``worst_draw`` (its index), ``draw_rewards`` (M floats), ``draw_satisfies``
    (M dicts of (5)-(7)) and ``draw_plants`` (M dicts: ``kp_scale``, ``kv_scale``,
    ``delay_samples``).  The constrained view (:mod:`mk3s_gym.safety`) is the worst
    case's: ``cost`` is the largest cost of the M runs (0 exactly when all keep
    (5)-(7)), ``cost_terms`` each term's largest, ``reward_unpenalized`` the lowest
    unpenalised reward, ``draw_costs`` the M costs.  ``render`` draws the worst plant's run.

    ## Version History

    * v0: initial version: RandomPath-v1's tasks (``robust_margins=False``), observation
      layout and action; gains within +-20 %, delays 0-2 samples, 8 plants per task, the
      worst one scored.
    """

    def __init__(
        self, mismatch: MismatchParams = ROBUST_V0_MISMATCH, robust_margins: bool = False, **kwargs: Any
    ) -> None:
        if "task" in kwargs:
            raise ValueError("RobustPath draws its own tasks (RandomPath-v1's); task= is not taken")
        if not isinstance(mismatch, MismatchParams):
            raise ValueError(f"mismatch = {mismatch!r} must be a MismatchParams")
        if not isinstance(robust_margins, (bool, np.bool_)):
            raise ValueError(f"robust_margins = {robust_margins!r} must be True or False")
        self.mismatch = mismatch  # before Mk3sEnv prepares its first task with it
        self.robust_margins = bool(robust_margins)
        super().__init__(**{**ROBUST_ENV_KWARGS, **kwargs})
        self.plants: tuple[Plant, ...] = draw_plants(self.task_seed, mismatch)

    def _prepare(self, task: Task) -> TaskState:
        # With robust_margins, every task (the first and each reset's) is planned for the id's f.
        return super()._prepare(robust_task(task, self.mismatch.fraction) if self.robust_margins else task)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        obs, info = super().reset(seed=seed, options=options)
        self.plants = draw_plants(self.task_seed, self.mismatch)
        return obs, info

    def step(self, action: NDArray[np.float32]) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        a = np.asarray(action)
        settings, clipped = self.action_settings(a)  # RandomPath-v1's shape check and clipping
        outs = transition_batch(self.state, [settings] * len(self.plants), self.reward_params, plants=self.plants)
        info = robust_info(outs, self.plants, self.task_seed, clipped)
        self.last = outs[info["worst_draw"]]
        assert self.state.observation is not None
        return self.state.observation.copy(), float(self.last.reward), True, False, info


class RobustPathVectorEnv(Mk3sVectorEnv):
    """N :class:`RobustPathEnv` tasks, N x M runs in one :func:`~mk3s_gym.core.transition_batch` call.

    As :class:`~mk3s_gym.envs.Mk3sVectorEnv` (SAME_STEP autoreset, ``reset(seed=s)`` seeds
    sub-env i with ``s + i``), with each sub-env's reward its worst plant's; the
    ``final_info`` scalars (:data:`~mk3s_gym.envs.VECTOR_INFO_KEYS`,
    :data:`~mk3s_gym.envs.VECTOR_SAFETY_KEYS`) are the worst plant's run's, but ``cost`` (the
    largest of the M runs) and ``reward_unpenalized`` (the lowest), as in the single env's info.
    Its results equal N single :class:`RobustPathEnv` steps bit for bit.
    """

    env_class = RobustPathEnv

    def step(  # type: ignore[override]
        self, actions: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]]:
        self.check_reset()
        a = np.asarray(actions)
        if a.shape != self.action_space.shape:
            raise ValueError(f"actions have shape {a.shape}; this vector env takes {self.action_space.shape}")
        envs: list[RobustPathEnv] = self.envs  # type: ignore[assignment]
        states, settings, plants, spans, clipped = [], [], [], [], []
        for e, (s, n_clipped) in zip(envs, self.decode_actions(a)):
            clipped.append(n_clipped)
            lo = len(settings)
            states += [e.state] * len(e.plants)
            settings += [s] * len(e.plants)
            plants += list(e.plants)
            spans.append((lo, len(settings)))
        final_obs = self._obs()
        outs = self.run_and_reset(
            lambda m: transition_batch(states, settings, self.reward_params, plants=plants, meanwhile=m)
        )
        worst = [outs[lo:hi][worst_draw(outs[lo:hi])] for lo, hi in spans]
        rewards = np.array([o.reward for o in worst], dtype=np.float64)
        final_info: dict[str, Any] = {"reward": rewards.copy()}
        for key in (*VECTOR_INFO_KEYS, *VECTOR_SAFETY_KEYS):
            final_info[key] = vector_info_column(key, worst, clipped)
        # The constrained view's worst case, as the single env's info: the largest cost, the lowest r_u.
        final_info["cost"] = np.array([max(outcome_cost_terms(o).total for o in outs[lo:hi]) for lo, hi in spans])
        final_info["reward_unpenalized"] = np.array(
            [min(unpenalized_reward(o.terms) for o in outs[lo:hi]) for lo, hi in spans], dtype=np.float64
        )
        return self.finish_step(final_obs, rewards, final_info)
