"""Gymnasium environments: tune the corner velocities and compensator poles of a task.

The physics is the functional core (:mod:`mk3s_gym.core`): :func:`~mk3s_gym.core.prepare`
once per task and :func:`~mk3s_gym.core.transition` per step, with the action codec,
the observation layout and the reward defined there.  :class:`Mk3sEnv` only holds
the task, the generator and the last outcome; :class:`Mk3sVectorEnv` steps N sub-envs
with one batched call.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from .config import ConfigError, Task, experiment_task, load_task, parse_task
from .core.codec import (
    ActionScaling,
    clip_action,
    decode_action,
    decode_clipped,
    encode_settings,
    lerp_log,
    unlerp_log,
)
from .core.functional import Outcome, TaskState, prepare, transition, transition_batch
from .core.layout import (
    CORNER_FEATURES,
    CORNER_SCALES,
    OBS_LIMIT,
    RADIUS_CAP_M,
    TASK_FEATURES,
    TASK_SCALES,
    ObservationLayout,
    observe,
)
from .core.reward import RewardParams, RewardScales, RewardTerms, path_time_scale, reward_scales, reward_terms
from .core.settings import Settings
from .planner import PathGeometry
from .safety import outcome_cost_terms, unpenalized_reward
from .tasks import K_MAX, K_MAX_V1, V0_VELOCITY_MARGIN, RandomTaskParams, env_task_params, random_task

__all__ = [
    "CORNER_FEATURES", "CORNER_SCALES", "OBS_LIMIT", "RADIUS_CAP_M", "TASK_FEATURES", "TASK_SCALES",
    "ActionScaling", "Mk3sEnv", "Mk3sVectorEnv", "ObservationLayout", "Outcome", "RewardParams", "RewardScales",
    "RewardTerms", "Settings", "TaskState", "V0_ACCEL_MARGIN", "VECTOR_INFO_KEYS", "VECTOR_SAFETY_KEYS",
    "chapter_task_v0", "clip_action", "decode_action", "encode_settings", "env_task", "execute", "lerp_log",
    "observe", "path_time_scale", "resolve_task", "reward_scales", "reward_terms", "step_info", "unlerp_log",
    "v0_task", "vector_info_column",
]  # fmt: skip

_T = TypeVar("_T")

#: The largest task number (exclusive high end of ``task_seeds``): numpy draws int64.
MAX_TASK_SEED = 2**63 - 1


def execute(
    task: Task,
    settings: Settings,
    params: RewardParams = RewardParams(),  # noqa: B008
    geometry: PathGeometry | None = None,
    scales: RewardScales | None = None,
) -> Outcome:
    """Plan, compensate, simulate and score ``settings`` on ``task``: :func:`~mk3s_gym.core.transition`
    on the task prepared with the given ``geometry`` and ``scales`` (each derived when None)."""
    return transition(prepare(task, geometry=geometry, scales=scales), settings, params)


#: The fixed planning margins of the v0 envs (the first planner's defaults): a v0 task that
#: leaves a margin to the physics gets these instead, so the v0 ids keep their behaviour.
V0_ACCEL_MARGIN = 0.1


def v0_task(task: Task) -> Task:
    """``task`` with the v0 envs' fixed planning margins where it has none of its own."""
    am = V0_ACCEL_MARGIN if task.accel_margin is None else task.accel_margin
    vm = V0_VELOCITY_MARGIN if task.velocity_margin is None else task.velocity_margin
    return dataclasses.replace(task, accel_margin=am, velocity_margin=vm, trade_acceleration=False)


def chapter_task_v0() -> Task:
    """The task of ``ChapterPath-v0``: the chapter's experiment with the v0 margin."""
    return v0_task(experiment_task())


def env_task(env_id: str, task_seed: int | None = None) -> Task:
    """The task a registered env steps: RandomPath task ``task_seed`` of that id's distribution,
    or the ChapterPath task (the chapter's, with the v0 margins for a v0 id) for None.

    The held-out tasks of an id are ``env_task(env_id, TEST_TASK_SEED + i)``; observe them with
    ``ObservationLayout(env_task_params(env_id)[0])`` (ChapterPath-v1: at least the task's corner
    count).  Raises ValueError for an unknown id, or a task seed on a ChapterPath id.
    """
    _, params = env_task_params(env_id)
    if "ChapterPath" in env_id:
        if task_seed is not None:
            raise ValueError(f"task_seed applies to RandomPath only, not {env_id}")
        return chapter_task_v0() if env_id.endswith("-v0") else dataclasses.replace(
            experiment_task(), trade_acceleration=False  # the environments' rule, as shipped
        )
    if task_seed is None:
        raise ValueError(f"{env_id} needs a task_seed")
    return random_task(task_seed, params)


def resolve_task(task: str | Path | Mapping[str, Any] | Task | None) -> Task:
    """A Task from a task file path, a task mapping (the task file's schema), a Task or None (the chapter's)."""
    if task is None:
        return experiment_task()
    if isinstance(task, Task):
        return task
    if isinstance(task, (str, Path)):
        return load_task(task)
    if isinstance(task, Mapping):
        return parse_task(_as_parsed_yaml(task), "task")  # type: ignore[arg-type]
    raise ConfigError(f"task = {task!r} must be a task file path, a mapping or None")


def _as_parsed_yaml(value: Any) -> Any:
    """A task mapping built in Python as YAML would have parsed it: tuples and arrays as lists,
    numpy scalars as Python numbers (the task file's schema holds only those)."""
    if isinstance(value, Mapping):
        return {k: _as_parsed_yaml(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_as_parsed_yaml(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def draw_task_seed(
    np_random: np.random.Generator, requested: int | None, random_tasks: bool, task_seeds: tuple[int, int]
) -> int | None:
    """The RandomPath task number of a reset: ``requested`` (:func:`check_reset_options`'s answer)
    or drawn from ``np_random`` in ``task_seeds``; None for ChapterPath."""
    if requested is None and random_tasks:
        return int(np_random.integers(*task_seeds))
    return requested


def check_reset_options(options: dict[str, Any] | None, random_tasks: bool) -> int | None:
    """The ``task_seed`` that reset ``options`` ask for (None: none), checked before a reset
    changes anything.  Raises ValueError for an unknown option or a bad task seed."""
    if options is not None and not isinstance(options, Mapping):
        raise ValueError(f"options = {options!r} must be a dict (valid key: 'task_seed')")
    opts = options or {}
    unknown = set(opts) - {"task_seed"}
    if unknown:
        raise ValueError(f"unknown reset option {sorted(unknown, key=repr)[0]!r}; valid: 'task_seed'")
    if not random_tasks:
        if "task_seed" in opts:
            raise ValueError("task_seed applies to RandomPath only")
        return None
    k = opts.get("task_seed")
    if k is None:
        return None
    if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)) or not 0 <= k <= MAX_TASK_SEED:
        raise ValueError(f"task_seed = {k!r} must be an integer in [0, {MAX_TASK_SEED}]")
    return int(k)


def step_info(outcome: Outcome, task_seed: int | None, action_clipped: int = 0) -> dict[str, Any]:
    """The ``info`` of an env step that ran ``outcome`` (the keys listed in :class:`Mk3sEnv`).

    Parameters
    ----------
    outcome : Outcome
        The executed setting.
    task_seed : int or None
        The RandomPath task number (None for ChapterPath).
    action_clipped : int
        How many action entries were clipped to the box (:func:`~mk3s_gym.core.codec.clip_action`).
    """
    costs = outcome_cost_terms(outcome)
    return {
        "reward_terms": outcome.terms.to_dict(),
        "settings": outcome.settings.to_dict(),
        "executed": outcome.executed.to_dict(),
        "metrics": outcome.metrics.to_dict(),
        "error": outcome.error,
        "task_seed": task_seed,
        "reward_unpenalized": unpenalized_reward(outcome.terms),
        "cost": costs.total,
        "cost_terms": costs.to_dict(),
        "action_clipped": int(action_clipped),
    }


class Mk3sEnv(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """Choose the corner velocities and compensator poles of one trajectory task.

    ## Description

    One step executes one trajectory of the Performer MK-3s arm: the planner
    rounds the task's polyline with arcs inside the tolerance rho and runs
    each corner at the chosen tangential velocity v_t, the feed-forward
    compensator with the chosen poles (mu1, mu2, gamma) turns the realizable
    trajectory into taught data, and the saturating servo executes it
    (Munasinghe & Nakamura, read with docs/deviations.md).  The reward trades cycle
    time and contour error against constraints (5) no saturation, (6) speed
    <= v_r and (7) contour error <= rho.

    ``mk3s_gym/ChapterPath-v0`` is the chapter's experiment (or the task
    given by ``task=``); ``mk3s_gym/RandomPath-v0`` draws a task from
    :func:`mk3s_gym.tasks.random_task` at each reset.  The v1 ids are the
    same envs with the v1 task distribution
    (:data:`~mk3s_gym.tasks.V1_TASK_PARAMS`), K = 24 and each task's own
    planning margins (see Version History).

    ## Action Space

    ``Box(-1, 1, (K + 3,), float32)`` with K = ``max_corners`` (v0: 6; RandomPath-v1: 24;
    ChapterPath-v1: 24, or the task's corner count if more):

    | Index   | Setting                    | Decoded (log-linear in the action)           | Unit |
    |---------|----------------------------|----------------------------------------------|------|
    | 0..K-1  | v_t of corner i (*)        | ``v_plan * f``, f in [0.01, 1] (v1: [0.002, 1]) | m/s |
    | K       | mu1                        | ``-m``, m in [1, 1000]                       | 1/s  |
    | K+1     | mu2                        | ``-m``, m in [1, 1000]                       | 1/s  |
    | K+2     | gamma                      | ``-m``, m in [1, 1000]                       | 1/s  |

    (*) Entries past the task's corner count are ignored.
    ``v_plan = v_r (1 - velocity_margin)`` is the top of the range: no corner
    may run faster than v_r (constraint 6), so at a shallow corner whose arc
    allows more, the analytical v_t is the range's edge, f = 1.  The poles are real and negative
    by construction.  Repeated poles need no special case: the filter is
    built from the polynomial ``(s - mu1)(s - mu2)(s - gamma)``; mu1 and mu2
    enter symmetrically, so swapping them gives the same filter.  The
    chapter's settings (0.02 m/s = f 0.135; -60, -60, -200) decode from
    about (+0.13; 0.19, 0.19, 0.53) with v0's codec and (+0.36; 0.19, 0.19, 0.53) with
    v1's (``V1_ACTION_SCALING``, f from 0.002).  See :class:`ActionScaling`.

    Actions outside the box are clipped to it, as gymnasium's continuous envs
    clip theirs: a finite entry outside [-1, 1] acts as the nearest bound, and
    ``info["action_clipped"]`` counts such entries (0 for an action of the box;
    padding entries count too).  A NaN or infinite entry raises ValueError.

    ## Observation Space

    ``Box(-1000, 1000, (14 K + 13,), float32)``: per corner (padding corners are
    all zero) the features ``CORNER_FEATURES`` divided by ``CORNER_SCALES``:

    | Feature          | Meaning                                          | Scale |
    |------------------|--------------------------------------------------|-------|
    | beta_rad         | interior angle at the corner (pi = straight)     | pi    |
    | radius_m         | arc radius ``rho_c / (1 - sin(beta/2))``, capped at 1 m | 0.01 m|
    | length_in_m, length_out_m | adjacent segment lengths                | 0.1 m |
    | q1..q3_rad       | joint angles (IK) at the corner waypoint         | pi    |
    | dir_in, dir_out  | unit directions of the two segments (x, y, z)    | 1     |
    | mask             | 1 for a corner of the task, 0 for padding        | 1     |

    then ``TASK_FEATURES`` / ``TASK_SCALES``: v_r (0.1 m/s), the three joint
    acceleration limits (1 rad/s^2), rho (1 mm), Kp and Kv per joint (10 1/s),
    the sample time (1 ms) and the corner count / K.  A task whose scaled
    features leave [-1000, 1000] is rejected with ValueError.  The analytical
    settings are not part of the observation.

    ## Rewards

    With t_ref = path length / v_r (s) and e = max contour error / rho:

    ``r = -t_cycle / t_ref - 0.2 e + P5 + P6 + P7 + P_settle + P_plan``

    Each broken constraint costs ``C = 10 + 10 + 0.2 + t_slow / t_ref``, where
    t_slow is the simulated horizon of the slowest setting the action space
    holds (every corner at the lowest v_t).  A run that keeps every
    constraint loses at most ``t_slow / t_ref`` to time, 0.2 to contour error
    (e <= 1) and 10 to not settling, so any run that breaks a constraint
    scores below every run that keeps them all at the corner speeds it asked
    for (a run charged ``P_plan`` ranks with the violating runs, whatever its
    constraints):

    * ``P5 = -(C + 10 s)`` if the fraction s of saturated samples is > 0;
    * ``P6 = -(C + 10 (v_max / v_r - 1))`` if the peak speed v_max exceeds v_r;
    * ``P7 = -(C + (e - 1))`` if e > 1 (the path left the tube);
    * ``P_settle = -10`` if the end-effector never settles within rho of the
      end in the simulated time; t_cycle is then the simulated horizon;
    * ``P_plan = -C`` if the planner rejects the corner speeds (a line too
      short to join them): the run then uses them lowered to what the lines
      can reach (``info["executed"]``; in the rare case that one lowering pass
      still leaves a line that cannot join its corners, every speed is halved
      until the path plans).

    Weights: :class:`RewardParams`; scales: :func:`reward_scales`.  With every
    penalty weight 0 (``violation_penalty``, ``saturation_weight``,
    ``overspeed_weight``, ``tube_weight``, ``unsettled_penalty``) C is 0 as
    well, and r is the time and contour terms alone.

    **Constrained formulation (safe RL).**  The same task as a constrained MDP
    of one-step episodes:

    ``maximise E[r_u]  subject to  E[c] <= 0``  (equivalently c = 0 in every episode)

    with ``r_u = -t_cycle / t_ref - 0.2 e`` (``info["reward_unpenalized"]``)
    and the cost ``c`` (``info["cost"]``, dimensionless, >= 0) the sum over
    the broken constraints of their violations: the saturated fraction s for
    (5), ``v_max / v_r - 1`` for (6) and ``e - 1`` for (7)
    (``info["cost_terms"]``, keys as ``info["metrics"]["satisfies"]``; each at
    least :data:`~mk3s_gym.safety.MIN_COST_TERM` when broken).  c is 0
    exactly when every entry of ``satisfies`` is true; inside the 1e-6
    slack of (6) the speed is within v_r and costs nothing.  The penalised
    reward is

    ``r = r_u - sum over broken constraints of (C + w_i c_i) + P_settle + P_plan``

    with w = (10, 10, 1): a Lagrangian with fixed multipliers w_i plus the
    fixed C that ranks every violating run below every compliant one that
    plans as asked.  So on each task r's best setting keeps every constraint
    when some setting plans as asked and keeps them,
    and among the compliant runs r and r_u differ only by P_settle and P_plan
    (up to rounding at the constraints' boundaries).  A constrained learner (a Lagrangian
    or a CPO-style method) reads r_u and c instead; a cost budget above 0
    admits runs that break a constraint by that much on average.  Two cases
    are not constraints and cost nothing: a run that never settles (its time
    term is already the whole simulated horizon; P_settle is a penalty of r
    only), and a setting the planner rejects.  Such a setting runs at the
    lowered corner speeds, and r_u and c are those of that run: the same as
    requesting the lowered speeds directly, like a clipped action.  P_plan,
    which discourages the request, is in r only, and ``info["error"]`` says
    that it happened.  :class:`~mk3s_gym.safety.SafetyStepWrapper` returns
    safety-gymnasium's ``(obs, r_u, c, terminated, truncated, info)``.

    ## Starting State

    ChapterPath: the one fixed task; ``reset`` is deterministic.
    RandomPath: task number ``k = np_random.integers(*task_seeds)`` from
    :func:`~mk3s_gym.tasks.random_task` (with ``task_params``), or
    ``options={"task_seed": k}``.

    ## Episode End

    One step per episode: ``terminated=True`` after the trajectory has run;
    never truncated.

    ## Arguments

    * ``task``: a task file path, a task mapping (the schema of ``mk3s
      simulate``), a :class:`~mk3s_gym.config.Task` or None for the chapter's
      experiment (ChapterPath only);
    * ``random_tasks``: True for RandomPath (set by its registration);
    * ``task_seeds``: ``(low, high)`` range of RandomPath task numbers
      (default ``(0, 1_000_000)``; held-out sets use other ranges);
    * ``task_params``: the random task distribution
      (:class:`~mk3s_gym.tasks.RandomTaskParams`; RandomPath-v1 registers
      :data:`~mk3s_gym.tasks.V1_TASK_PARAMS`);
    * ``max_corners``: K, the corner blocks of the action and observation
      (default 6; the v1 ids register None).  None sizes them to the tasks:
      ``max(24, task_params.max_corners)`` for RandomPath, ``max(24, the task's
      corner count)`` for ChapterPath.  A task with more corners than an explicit
      ``max_corners``, or a RandomPath ``task_params.max_corners`` above it,
      raises ValueError;
    * ``legacy_margins``: True (default; the v0 ids) gives a ChapterPath task that
      leaves a planning margin to the physics the v0 envs' fixed one
      (:func:`v0_task`); False (the v1 ids) keeps every task's own margins
      (physics-derived where None).  RandomPath tasks keep their distribution's
      margins either way;
    * ``reward`` (:class:`RewardParams`), ``scaling`` (:class:`ActionScaling`),
      ``render_mode`` (``"rgb_array"``).

    ``info`` after a step holds ``reward_terms``, ``settings`` (decoded: v_t
    m/s, poles 1/s), ``executed`` (the settings run; see P_plan),
    ``metrics`` (the dict of ``mk3s simulate``'s metrics.json), ``error``
    (the planner's reason for P_plan, else None), ``task_seed``,
    ``reward_unpenalized``, ``cost`` and ``cost_terms`` (see Rewards) and
    ``action_clipped`` (see Action Space); :func:`step_info` builds it.

    ## Version History

    * v0: initial version.  It keeps the first planner's fixed planning margins
      (``accel_margin`` 0.1, RandomPath tasks 0.2; ``velocity_margin`` 0.01) where
      a task leaves them to the physics (:func:`v0_task`), and RandomPath-v0 draws
      only paths whose arcs fit at the full tolerance and whose lines hold v_r
      (:func:`~mk3s_gym.tasks.plannable_as_v0`), so its tasks, observations and
      rewards are those it shipped with.  Since 0.5.0 it runs on the compiled core
      (:mod:`mk3s_gym.core`) and has a native vector env (:class:`Mk3sVectorEnv`):
      the same bytes for a seed, faster.
    * v1: a wider task distribution, more corners and the physics' margins; the
      reward and the observation features are v0's, and the action codec reaches
      v_t down to 0.2 % of v_plan (``V1_ACTION_SCALING``; v0: 1 %), since about 3 %
      of v1 tasks need a corner below 1 %.
      RandomPath-v1 draws ``random_task(k, V1_TASK_PARAMS)``: 1-24 corners of
      10-178 deg on 1-15 cm legs, v_r 0.03-0.3 m/s, per-joint acceleration limits
      0.3-2 rad/s^2, per-joint Kp and Kv 5-40 1/s, sample times 0.5-2 ms and
      tolerances 0.2-5 mm, keeping every path the planner plans (shrunk arcs, lines
      the joints cannot hold at v_r).  K is 24 (``max_corners=None``), and
      ChapterPath-v1 takes a task file of any corner count (K = max(24, its
      corners)).  No fixed margins (``legacy_margins=False``): a task plans with its
      own ``accel_margin`` and ``velocity_margin``, derived from its servo's
      physics where it leaves them out (the chapter's task does).  Task seeds as
      v0 (train ``[0, 1_000_000)``, test ``TEST_TASK_SEED + i``, validation
      ``VALIDATION_TASK_SEED + i``).
    * Later additions to both versions, which change no result of an action of
      the box (so no new version): finite actions outside the box are clipped
      to it (``info["action_clipped"]``) rather than rejected; the step info
      carries ``cost``, ``cost_terms`` and ``reward_unpenalized``; reward
      params with every penalty weight 0 have C = 0 (the default weights' C is
      unchanged); and an action whose lowered corner speeds still did not plan,
      which raised ValueError, now runs them halved until they plan and pays P_plan.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}

    def __init__(
        self,
        task: str | Path | Mapping[str, Any] | Task | None = None,
        random_tasks: bool = False,
        task_seeds: tuple[int, int] = (0, 1_000_000),
        max_corners: int | None = K_MAX,
        reward: RewardParams = RewardParams(),  # noqa: B008
        scaling: ActionScaling = ActionScaling(),  # noqa: B008
        task_params: RandomTaskParams = RandomTaskParams(),  # noqa: B008
        render_mode: str | None = None,
        legacy_margins: bool = True,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode = {render_mode!r}; valid: None, 'rgb_array'")
        for name, flag in (("random_tasks", random_tasks), ("legacy_margins", legacy_margins)):
            if not isinstance(flag, (bool, np.bool_)):  # "no" would be true
                raise ValueError(f"{name} = {flag!r} must be True or False")
        random_tasks = bool(random_tasks)
        if random_tasks and task is not None:
            raise ValueError("RandomPath draws its own tasks; pass task= to ChapterPath instead")
        seeds_ok = isinstance(task_seeds, (tuple, list)) and len(task_seeds) == 2
        seeds_ok = seeds_ok and all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) for x in task_seeds)
        if not (seeds_ok and 0 <= task_seeds[0] < task_seeds[1] <= MAX_TASK_SEED):
            raise ValueError(
                f"task_seeds = {task_seeds!r} must be (low, high) integers with 0 <= low < high <= {MAX_TASK_SEED}"
            )
        lo, hi = task_seeds
        if max_corners is not None and (
            isinstance(max_corners, bool) or not isinstance(max_corners, (int, np.integer)) or max_corners < 1
        ):
            raise ValueError(f"max_corners = {max_corners!r} must be a positive integer or None")
        max_corners = None if max_corners is None else int(max_corners)
        for name, value, kind in (("reward", reward, RewardParams), ("scaling", scaling, ActionScaling),
                                  ("task_params", task_params, RandomTaskParams)):  # fmt: skip
            if not isinstance(value, kind):
                raise ValueError(f"{name} = {value!r} must be a {kind.__name__}")
        self._where = str(task) if isinstance(task, (str, Path)) else ("RandomPath task" if random_tasks else "task")
        if random_tasks:
            first = experiment_task()  # observed until the first reset draws a task
            most = task_params.max_corners
            if max_corners is not None and most > max_corners:  # some resets would fail; say so now
                raise ValueError(
                    f"max_corners = {max_corners} is below task_params.max_corners = {most}: RandomPath tasks "
                    f"of up to {most} corners would not fit; pass max_corners >= {most} or None"
                )
        else:
            # The environments plan with the rule they shipped with (no acceleration traded for speed).
            first = dataclasses.replace(resolve_task(task), trade_acceleration=False)
            first = v0_task(first) if legacy_margins else first
            most = len(first.waypoints) - 2
            if max_corners is not None and most > max_corners:
                raise ValueError(
                    f"{self._where}: the task has {most} corners but max_corners = {max_corners}; "
                    f"pass max_corners >= {most} or None"
                )
        k = max(K_MAX_V1, most) if max_corners is None else max_corners
        self.random_tasks = random_tasks
        self.task_seeds = (int(lo), int(hi))
        self.max_corners = k
        self.reward_params = reward
        self.scaling = scaling
        self.task_params = task_params
        self.legacy_margins = bool(legacy_margins)
        self.render_mode = render_mode
        self.layout = ObservationLayout(k)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (k + 3,), np.float32)
        self.observation_space = gym.spaces.Box(-OBS_LIMIT, OBS_LIMIT, (self.layout.size,), np.float32)
        self.task_seed: int | None = None
        self.last: Outcome | None = None
        self.state: TaskState = self._prepare(first)

    @property
    def task(self) -> Task:
        """The current task."""
        return self.state.task

    def _prepare(self, task: Task) -> TaskState:
        try:
            return prepare(task, self.layout, self.scaling)
        except ValueError as exc:  # name the task, as the config errors do
            raise ValueError(f"{self._where}: {exc}") from None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        requested = check_reset_options(options, self.random_tasks)  # before the generator is reseeded
        super().reset(seed=seed)
        k = draw_task_seed(self.np_random, requested, self.random_tasks, self.task_seeds)
        if k is not None:
            self._where = f"RandomPath task {k}"
            self.state = self._prepare(random_task(k, self.task_params))
            self.task_seed = k
        self.last = None
        assert self.state.observation is not None
        return self.state.observation.copy(), {"task_seed": self.task_seed}

    def action_settings(self, action: NDArray[np.float32]) -> tuple[Settings, int]:
        """The settings an action decodes to on the current task, clipped to the box first, and
        the number of entries clipped.  Raises ValueError for a shape other than the action
        space's or a NaN or infinite entry, and gymnasium's ResetNeeded on a RandomPath env that
        has not been reset (it has no task yet; without the check it would run the placeholder)."""
        if self.random_tasks and self.task_seed is None:
            raise gym.error.ResetNeeded("call reset() before step(): this env draws its task at reset")
        a = np.asarray(action)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action has shape {a.shape}; this env takes {self.action_space.shape}")
        clipped, n = clip_action(a)
        return decode_clipped(clipped, self.task, self.scaling), n

    def step(self, action: NDArray[np.float32]) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        settings, clipped = self.action_settings(action)
        out = transition(self.state, settings, self.reward_params)
        self.last = out
        assert self.state.observation is not None
        return self.state.observation.copy(), float(out.reward), True, False, step_info(out, self.task_seed, clipped)

    def render(self) -> NDArray[np.uint8] | None:  # type: ignore[override]
        if self.render_mode != "rgb_array":
            return None
        from .plots import env_frame

        return env_frame(self.task, None if self.last is None else self.last.run)


#: Per-sub-env scalars a vector step reports in ``info["final_info"]`` (arrays of shape (N,)): the
#: metrics of those names and ``unplannable`` (bool: ``info["error"]`` is not None).
VECTOR_INFO_KEYS = (
    "cycle_time_s", "max_contour_error_m", "saturated_fraction", "max_speed_mps", "unplannable",
)  # fmt: skip

#: The constrained view's scalars a vector step adds to ``info["final_info"]``, as the single env's
#: ``info`` has them: ``reward_unpenalized``, ``cost`` (float64) and ``action_clipped`` (int64).
#: Apart from :data:`VECTOR_INFO_KEYS`, whose entries are all metrics or ``unplannable``.
VECTOR_SAFETY_KEYS = ("reward_unpenalized", "cost", "action_clipped")


def vector_info_column(key: str, outcomes: list[Outcome], clipped: list[int]) -> NDArray[Any]:
    """``final_info[key]`` of a vector step (a key of :data:`VECTOR_INFO_KEYS` or
    :data:`VECTOR_SAFETY_KEYS`), one entry per outcome, each as :func:`step_info` computes it for
    a single env (``clipped``: each sub-env's count of clipped action entries)."""
    if key == "unplannable":
        return np.array([o.error is not None for o in outcomes])
    if key == "action_clipped":
        return np.array(clipped, dtype=np.int64)
    if key == "reward_unpenalized":
        return np.array([unpenalized_reward(o.terms) for o in outcomes], dtype=np.float64)
    if key == "cost":
        return np.array([outcome_cost_terms(o).total for o in outcomes], dtype=np.float64)
    return np.array([getattr(o.metrics, key) for o in outcomes], dtype=np.float64)


class Mk3sVectorEnv(gym.vector.VectorEnv[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]):
    """N :class:`Mk3sEnv` tasks stepped by one batched call of the core.

    ``gymnasium.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")``
    builds it for every registered id.  Sub-env i has its own task and its own
    generator: ``reset(seed=s)`` seeds sub-env i with ``s + i``, as gymnasium's
    ``SyncVectorEnv`` does, and each step runs all N settings through
    :func:`~mk3s_gym.core.transition_batch` (one compiled call, parallel across
    cores).  Its results equal N single :class:`Mk3sEnv` steps bit for bit.

    Autoreset: ``SAME_STEP``.  Every episode is one step, so with gymnasium's
    default ``NEXT_STEP`` every other call would be a reset-only transition with
    reward 0.  Here a step terminates every sub-env, resets it at once (drawing
    its next task) and returns the *new* tasks' observations; the stepped
    observations are in ``info["final_obs"]`` and the stepped runs' scalars in
    ``info["final_info"]`` (keys :data:`VECTOR_INFO_KEYS`, :data:`VECTOR_SAFETY_KEYS`
    and ``reward``), with
    ``info["task_seed"]`` the new tasks' numbers (-1 for ChapterPath).

    Gymnasium's vector wrappers that need ``NEXT_STEP`` (``NormalizeObservation``, say) take
    ``make_vec(..., vectorization_mode="sync")`` instead: the same sub-envs, one at a time.
    A step before the first :meth:`reset` raises ``gymnasium.error.ResetNeeded``.

    Arguments: ``num_envs``, ``autoreset_mode`` (None or ``SAME_STEP``; anything else is refused)
    and those of :class:`Mk3sEnv`.
    """

    metadata = {"render_modes": [], "autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}
    #: The class of the sub-envs (a subclass's vector env sets its own).
    env_class: type[Mk3sEnv] = Mk3sEnv

    def __init__(self, num_envs: int = 1, autoreset_mode: gym.vector.AutoresetMode | str | None = None,
                 **kwargs: Any) -> None:  # fmt: skip
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs = {num_envs!r} must be a positive integer")
        same = gym.vector.AutoresetMode.SAME_STEP
        if autoreset_mode is not None and autoreset_mode not in (same, same.value):
            raise ValueError(
                f"autoreset_mode = {autoreset_mode!r}: this vector env autoresets in the same step (SAME_STEP), "
                "as its episodes are one step long; for NEXT_STEP or DISABLED use "
                "gymnasium.make_vec(..., vectorization_mode='sync') or 'async'"
            )
        if kwargs.get("render_mode") is not None:
            raise ValueError(f"the vector env does not render; render a single {self.env_class.__name__} instead")
        self.num_envs = int(num_envs)
        self.envs = [self.env_class(**kwargs) for _ in range(self.num_envs)]
        e0 = self.envs[0]
        self.single_observation_space = e0.observation_space
        self.single_action_space = e0.action_space
        self.observation_space = gym.vector.utils.batch_space(e0.observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(e0.action_space, self.num_envs)
        self.random_tasks = e0.random_tasks
        self.reward_params = e0.reward_params
        self.was_reset = False  # a step before the first reset would run the placeholder task

    def check_reset(self) -> None:
        """Raise gymnasium's ResetNeeded until :meth:`reset` has been called (as the single env's
        OrderEnforcing wrapper does)."""
        if not self.was_reset:
            raise gym.error.ResetNeeded("call reset() before step(): the sub-envs have no tasks yet")

    def _obs(self) -> NDArray[np.float32]:
        return np.stack([e.state.observation for e in self.envs]).astype(np.float32, copy=False)  # type: ignore[misc]

    def _seeds(self) -> NDArray[np.int64]:
        return np.array([-1 if e.task_seed is None else e.task_seed for e in self.envs], dtype=np.int64)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            if not isinstance(seed, (list, tuple)):
                raise ValueError(f"seed = {seed!r} must be an integer, None or a list of one per sub-env")
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for num_envs = {self.num_envs}; give one per sub-env")
        # Every argument is checked before any sub-env resets, so a bad one changes nothing.
        for i, s in enumerate(seeds):
            if s is not None and (isinstance(s, (bool, np.bool_)) or not isinstance(s, (int, np.integer)) or s < 0):
                raise ValueError(f"seed {s!r} of sub-env {i} must be a non-negative integer or None")
        seeds = [None if s is None else int(s) for s in seeds]  # gymnasium's reset takes Python ints only
        check_reset_options(options, self.random_tasks)
        for e, s in zip(self.envs, seeds):
            e.reset(seed=s, options=options)
        self.was_reset = True
        return self._obs(), {"task_seed": self._seeds(), "_task_seed": np.ones(self.num_envs, dtype=np.bool_)}

    def step(  # type: ignore[override]  # rewards float64 and flags bool, as SyncVectorEnv returns them
        self, actions: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]]:
        self.check_reset()
        a = np.asarray(actions)
        if a.shape != self.action_space.shape:
            raise ValueError(f"actions have shape {a.shape}; this vector env takes {self.action_space.shape}")
        decoded = self.decode_actions(a)
        clipped = [n for _, n in decoded]
        states = [e.state for e in self.envs]
        final_obs = self._obs()
        settings = [s for s, _ in decoded]
        outs = self.run_and_reset(lambda m: transition_batch(states, settings, self.reward_params, meanwhile=m))
        rewards = np.array([o.reward for o in outs], dtype=np.float64)
        final_info: dict[str, Any] = {"reward": rewards.copy()}
        for key in VECTOR_INFO_KEYS + VECTOR_SAFETY_KEYS:
            final_info[key] = vector_info_column(key, outs, clipped)
        return self.finish_step(final_obs, rewards, final_info)

    def decode_actions(self, actions: NDArray[Any]) -> list[tuple[Settings, int]]:
        """Each sub-env's :meth:`Mk3sEnv.action_settings` of its row of ``actions``; a bad row's
        ValueError names the sub-env."""
        out = []
        for i, e in enumerate(self.envs):
            try:
                out.append(e.action_settings(actions[i]))
            except ValueError as exc:
                raise ValueError(f"sub-env {i}: {exc}") from None
        return out

    def run_and_reset(self, batch: Callable[[Callable[[], None] | None], _T]) -> _T:
        """``batch(meanwhile)``, this step's batched run, and the reset of every sub-env (SAME_STEP
        autoreset: each episode ends with the step), drawing and preparing its next task.

        Where the sub-envs draw random tasks, ``batch`` passes ``meanwhile`` (the resets) on
        to :func:`~mk3s_gym.core.transition_batch`, which runs it on a second thread while its
        compiled call releases the GIL: the resets' Python work fills the cores the batch
        leaves idle.  ``batch`` must use the states taken before this call; the resets touch
        only each sub-env's own generator and state, so the results are those of running one
        after the other.  A fixed task's reset only clears the last run, and gets no thread.
        """
        if not self.random_tasks:
            out = batch(None)
            self._reset_all()
            return out
        return batch(self._reset_all)

    def _reset_all(self) -> None:
        for e in self.envs:
            e.reset()

    def finish_step(
        self, final_obs: NDArray[np.float32], rewards: NDArray[np.float64], final_info: dict[str, Any]
    ) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]]:
        """The step's tuple once :meth:`run_and_reset` has run: the new tasks' observations,
        ``rewards``, all terminated, and ``info`` holding ``final_obs``, ``final_info`` and the new
        task seeds.  Shared by the subclasses' steps."""
        n = self.num_envs
        every = np.ones(n, dtype=np.bool_)
        info = {
            "task_seed": self._seeds(), "_task_seed": every.copy(),
            "final_obs": final_obs, "_final_obs": every.copy(),
            "final_info": final_info, "_final_info": every.copy(),
        }  # fmt: skip
        return self._obs(), rewards, every.copy(), np.zeros(n, dtype=np.bool_), info
