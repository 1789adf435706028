"""Gymnasium environments: tune the corner velocities and compensator poles of a task.

The physics is in pure functions (:func:`decode_action`, :func:`encode_settings`,
:func:`observe`, :func:`execute`, :func:`reward_terms`) with parameters in
frozen dataclasses; :class:`Mk3sEnv` only holds the task, the generator and
the last run, and calls them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .analytic import reachable_corner_velocity
from .arm import ik
from .compensator import Poles
from .config import ConfigError, Task, experiment_task, load_task, parse_task
from .core import Settings
from .metrics import SPEED_RTOL
from .pipeline import RunResult, _grid, run_proposed
from .planner import PathGeometry, path_geometry, plan, polyline_corners
from .tasks import K_MAX, V0_VELOCITY_MARGIN, RandomTaskParams, random_task

FloatArray = NDArray[np.float64]

#: Per-corner observation features, in order (each divided by its scale in CORNER_SCALES).
CORNER_FEATURES = (
    "beta_rad", "radius_m", "length_in_m", "length_out_m", "q1_rad", "q2_rad", "q3_rad",
    "dir_in_x", "dir_in_y", "dir_in_z", "dir_out_x", "dir_out_y", "dir_out_z", "mask",
)  # fmt: skip
CORNER_SCALES = (math.pi, 1.0e-2, 0.1, 0.1, math.pi, math.pi, math.pi, 1, 1, 1, 1, 1, 1, 1)
#: Task features after the corners, each divided by its scale.
TASK_FEATURES = (
    "rated_velocity_mps", "accel_limit1_radps2", "accel_limit2_radps2", "accel_limit3_radps2",
    "tolerance_m", "kp1", "kp2", "kp3", "kv1", "kv2", "kv3", "sample_time_s", "corner_fraction",
)  # fmt: skip
TASK_SCALES = (0.1, 1.0, 1.0, 1.0, 1.0e-3, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 1.0e-3, 1.0)
#: Every scaled feature lies in [-OBS_LIMIT, OBS_LIMIT]; a task outside it is rejected.
OBS_LIMIT = 1000.0
#: Radii above this (nearly straight corners) are observed as this value (m).
RADIUS_CAP_M = 1.0


@dataclass(frozen=True)
class ActionScaling:
    """How an action in [-1, 1] maps to settings (log-linear in both).

    ``v_t = v_plan f`` with ``ln f`` linear in the action over
    ``vt_fraction``, where ``v_plan = v_r (1 - velocity_margin)``; each pole
    is ``-m`` with ``ln m`` linear over ``pole_magnitude`` (1/s).
    """

    vt_fraction: tuple[float, float] = (0.01, 1.0)
    pole_magnitude: tuple[float, float] = (1.0, 1000.0)


@dataclass(frozen=True)
class RewardParams:
    """Weights of the reward (see :class:`Mk3sEnv`, Rewards).  Dimensionless."""

    contour_weight: float = 0.2
    violation_penalty: float = 10.0
    saturation_weight: float = 10.0
    overspeed_weight: float = 10.0
    tube_weight: float = 1.0
    unsettled_penalty: float = 10.0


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
        not settling together, so such a run always scores higher."""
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


def _lerp_log(a: FloatArray, lo: float, hi: float) -> FloatArray:
    return np.exp(math.log(lo) + (np.asarray(a, dtype=float) + 1.0) * 0.5 * (math.log(hi) - math.log(lo)))


def _unlerp_log(x: FloatArray, lo: float, hi: float) -> FloatArray:
    return 2.0 * (np.log(np.asarray(x, dtype=float)) - math.log(lo)) / (math.log(hi) - math.log(lo)) - 1.0


def decode_action(action: ArrayLike, task: Task, scaling: ActionScaling = ActionScaling()) -> Settings:
    """Settings from an action of shape (K + 3,): K corner entries then mu1, mu2, gamma.

    Entries past the task's corner count are ignored.  Raises ValueError for
    a wrong shape or an entry outside [-1, 1] or not finite.
    """
    a = np.asarray(action, dtype=float)
    n = len(task.corner_velocity)
    if a.ndim != 1 or a.size < n + 3:
        raise ValueError(f"action has shape {a.shape}; expected (K + 3,) with K >= {n} corners")
    if not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0 + 1e-6):
        bad = float(a[~np.isfinite(a) | (np.abs(a) > 1.0 + 1e-6)][0])
        raise ValueError(f"action entry {bad!r} is outside [-1, 1]")
    a = np.clip(a, -1.0, 1.0)  # float32 rounding only (checked above)
    k = a.size - 3
    vt = task.planning_rated_velocity * _lerp_log(a[:n], *scaling.vt_fraction)
    m = _lerp_log(a[k:], *scaling.pole_magnitude)
    return Settings(tuple(float(v) for v in vt), Poles(-float(m[0]), -float(m[1]), -float(m[2])))


def encode_settings(
    settings: Settings,
    task: Task,
    max_corners: int = K_MAX,
    scaling: ActionScaling = ActionScaling(),  # noqa: B008
    dtype: type[np.floating[Any]] = np.float32,
    clip: bool = False,
) -> NDArray[Any]:
    """The action (shape (max_corners + 3,), float32 as the action space) that decodes to ``settings``.

    ``dtype=np.float64`` keeps the settings exact (float32 rounds them by ~6e-8
    relative).  Raises ValueError if a setting lies outside the action's range,
    unless ``clip`` is True: the nearest action in the range is returned then (the
    search tuner starts from it; it decodes to other settings).
    """
    n = len(task.corner_velocity)
    if len(settings.corner_velocity) != n:
        raise ValueError(f"{len(settings.corner_velocity)} corner velocities for a task with {n} corners")
    f = np.asarray(settings.corner_velocity, dtype=float) / task.planning_rated_velocity
    lo, hi = scaling.vt_fraction
    if clip:
        f = np.clip(f, lo, hi)
    for i, x in enumerate(f):
        if not lo * (1 - 1e-9) <= x <= hi * (1 + 1e-9):
            raise ValueError(
                f"corner_velocity[{i}] = {settings.corner_velocity[i]!r} m/s is outside the action range "
                f"[{lo * task.planning_rated_velocity:.6g}, {hi * task.planning_rated_velocity:.6g}] m/s"
            )
    m = -np.asarray(settings.poles.as_tuple())
    plo, phi = scaling.pole_magnitude
    if clip:
        m = np.clip(m, plo, phi)
    for name, x in zip(("mu1", "mu2", "gamma"), m):
        if not plo * (1 - 1e-9) <= x <= phi * (1 + 1e-9):
            raise ValueError(f"pole {name} = {-x!r} 1/s is outside the action range [{-phi:g}, {-plo:g}] 1/s")
    a = np.zeros(max_corners + 3)
    a[:n] = _unlerp_log(f, lo, hi)
    a[max_corners:] = _unlerp_log(m, plo, phi)
    return np.clip(a, -1.0, 1.0).astype(dtype)


def observe(task: Task, max_corners: int = K_MAX) -> NDArray[np.float32]:
    """The observation of a task (float32): ``max_corners`` blocks of CORNER_FEATURES, then TASK_FEATURES.

    A collinear interior waypoint (no arc) is a corner with beta = pi and radius 0.
    """
    wp = task.waypoints
    n = len(wp) - 2
    if n > max_corners:
        raise ValueError(f"the task has {n} corners; this env takes at most max_corners = {max_corners}")
    corners = polyline_corners(wp, task.tolerance, task.tolerance_margin)
    block = np.zeros((max_corners, len(CORNER_FEATURES)))
    q = ik(wp[1:-1], task.arm) if n else np.zeros((0, 3))
    for i, g in enumerate(corners):
        d_in, d_out = wp[i + 1] - wp[i], wp[i + 2] - wp[i + 1]
        L_in, L_out = float(np.linalg.norm(d_in)), float(np.linalg.norm(d_out))
        beta = math.pi if g is None else g.beta
        radius = 0.0 if g is None else min(g.radius, RADIUS_CAP_M)
        block[i] = (beta, radius, L_in, L_out, *q[i], *(d_in / L_in), *(d_out / L_out), 1.0)
    block /= np.asarray(CORNER_SCALES)
    a, kp, kv = task.servo.accel_limit, task.servo.kp, task.servo.kv
    glob = np.array([task.rated_velocity, *a, task.tolerance, *kp, *kv, task.servo.ts, n / max_corners])
    glob /= np.asarray(TASK_SCALES)
    big = np.flatnonzero(np.abs(glob) > OBS_LIMIT)
    if big.size:
        name = TASK_FEATURES[big[0]]
        raise ValueError(
            f"task feature {name} = {glob[big[0]] * TASK_SCALES[big[0]]!r} is outside the observation range "
            f"(|value| <= {OBS_LIMIT * TASK_SCALES[big[0]]:g})"
        )
    return np.concatenate([block.ravel(), glob]).astype(np.float32)


def path_time_scale(task: Task) -> float:
    """t_ref (s): the polyline's length over v_r, the time scale of the reward."""
    return float(np.sum(np.linalg.norm(np.diff(task.waypoints, axis=0), axis=1)) / task.rated_velocity)


def reward_scales(
    task: Task, scaling: ActionScaling = ActionScaling(), geometry: PathGeometry | None = None  # noqa: B008
) -> RewardScales:
    """The task's :class:`RewardScales` (plans the slowest setting once)."""
    vmin = task.planning_rated_velocity * scaling.vt_fraction[0]
    traj = plan(task.planner_input((vmin,) * len(task.corner_velocity)), geometry)
    horizon = float(_grid(traj.duration, task.servo.ts)[-1])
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


@dataclass(frozen=True)
class Outcome:
    """One executed setting.

    Attributes
    ----------
    settings : Settings
        As requested.
    executed : Settings
        As run: equal to ``settings`` unless the planner rejected its corner
        speeds, which are then lowered to what the lines can reach.
    run : RunResult
    terms : RewardTerms
    error : str or None
        The planner's reason when it rejected ``settings``.
    """

    settings: Settings
    executed: Settings
    run: RunResult
    terms: RewardTerms
    error: str | None = None

    @property
    def reward(self) -> float:
        return self.terms.total


def execute(
    task: Task,
    settings: Settings,
    params: RewardParams = RewardParams(),  # noqa: B008
    geometry: PathGeometry | None = None,
    scales: RewardScales | None = None,
) -> Outcome:
    """Plan, compensate, simulate and score ``settings`` on ``task``.

    A setting the planner rejects (a line too short to join its two corner
    speeds) runs with those speeds lowered by
    :func:`~mk3s_gym.analytic.reachable_corner_velocity` and is charged one
    violation (``unplannable``).  ``geometry`` and ``scales`` (per task) save
    re-deriving them per call.
    """
    error = None
    executed = settings
    try:
        run = run_proposed(task, settings.corner_velocity, poles=settings.poles, geometry=geometry)
    except ValueError as exc:
        error = str(exc)
        executed = Settings(reachable_corner_velocity(task, settings.corner_velocity), settings.poles)
        run = run_proposed(task, executed.corner_velocity, poles=settings.poles, geometry=geometry)
    m = run.metrics
    terms = reward_terms(
        m.cycle_time_s, m.max_contour_error_m, m.saturated_fraction, m.max_speed_mps, float(run.t[-1]), task,
        params, scales or reward_scales(task, geometry=geometry), unplannable=error is not None,
    )  # fmt: skip
    return Outcome(settings, executed, run, terms, error)


#: The fixed planning margins of the v0 envs (the first planner's defaults): a v0 task that
#: leaves a margin to the physics gets these instead, so the v0 ids keep their behaviour.
V0_ACCEL_MARGIN = 0.1


def v0_task(task: Task) -> Task:
    """``task`` with the v0 envs' fixed planning margins where it has none of its own."""
    am = V0_ACCEL_MARGIN if task.accel_margin is None else task.accel_margin
    vm = V0_VELOCITY_MARGIN if task.velocity_margin is None else task.velocity_margin
    return dataclasses.replace(task, accel_margin=am, velocity_margin=vm)


def chapter_task_v0() -> Task:
    """The task of ``ChapterPath-v0``: the chapter's experiment with the v0 margin."""
    return v0_task(experiment_task())


def resolve_task(task: str | Path | Mapping[str, Any] | Task | None) -> Task:
    """A Task from a task file path, a task mapping (the task file's schema), a Task or None (the chapter's)."""
    if task is None:
        return experiment_task()
    if isinstance(task, Task):
        return task
    if isinstance(task, (str, Path)):
        return load_task(task)
    if isinstance(task, Mapping):
        return parse_task(task, "task")
    raise ConfigError(f"task = {task!r} must be a task file path, a mapping or None")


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
    :func:`mk3s_gym.tasks.random_task` at each reset.

    ## Action Space

    ``Box(-1, 1, (K + 3,), float32)`` with K = ``max_corners`` (default 6):

    | Index   | Setting                    | Decoded (log-linear in the action)           | Unit |
    |---------|----------------------------|----------------------------------------------|------|
    | 0..K-1  | v_t of corner i (*)        | ``v_plan * f``, f in [0.01, 1]               | m/s  |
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
    about (+0.13; 0.19, 0.19, 0.53).  See :class:`ActionScaling`.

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
    scores below every run that keeps them all:

    * ``P5 = -(C + 10 s)`` if the fraction s of saturated samples is > 0;
    * ``P6 = -(C + 10 (v_max / v_r - 1))`` if the peak speed v_max exceeds v_r;
    * ``P7 = -(C + (e - 1))`` if e > 1 (the path left the tube);
    * ``P_settle = -10`` if the end-effector never settles within rho of the
      end in the simulated time; t_cycle is then the simulated horizon;
    * ``P_plan = -C`` if the planner rejects the corner speeds (a line too
      short to join them): the run then uses them lowered to what the lines
      can reach (``info["executed"]``).

    Weights: :class:`RewardParams`; scales: :func:`reward_scales`.

    ## Starting State

    ChapterPath-v0: the one fixed task; ``reset`` is deterministic.
    RandomPath-v0: task number ``k = np_random.integers(*task_seeds)`` from
    :func:`~mk3s_gym.tasks.random_task`, or ``options={"task_seed": k}``.

    ## Episode End

    One step per episode: ``terminated=True`` after the trajectory has run;
    never truncated.

    ## Arguments

    * ``task``: a task file path, a task mapping (the schema of ``mk3s
      simulate``) or None for the chapter's experiment (ChapterPath only);
    * ``random_tasks``: True for RandomPath (set by its registration);
    * ``task_seeds``: ``(low, high)`` range of RandomPath task numbers
      (default ``(0, 1_000_000)``; held-out sets use other ranges);
    * ``task_params``: the random task distribution
      (:class:`~mk3s_gym.tasks.RandomTaskParams`);
    * ``max_corners`` (6), ``reward`` (:class:`RewardParams`),
      ``scaling`` (:class:`ActionScaling`), ``render_mode`` (``"rgb_array"``).

    ``info`` after a step holds ``reward_terms``, ``settings`` (decoded: v_t
    m/s, poles 1/s), ``executed`` (the settings run; see P_plan),
    ``metrics`` (the dict of ``mk3s simulate``'s metrics.json), ``error``
    (the planner's reason for P_plan, else None) and ``task_seed``.

    ## Version History

    * v0: initial version.  It keeps the first planner's fixed planning margins
      (``accel_margin`` 0.1, RandomPath tasks 0.2; ``velocity_margin`` 0.01) where
      a task leaves them to the physics (:func:`v0_task`), and RandomPath-v0 draws
      only paths whose arcs fit at the full tolerance and whose lines hold v_r
      (:func:`~mk3s_gym.tasks.plannable_as_v0`), so its tasks, observations and
      rewards are those it shipped with.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 1}

    def __init__(
        self,
        task: str | Path | Mapping[str, Any] | Task | None = None,
        random_tasks: bool = False,
        task_seeds: tuple[int, int] = (0, 1_000_000),
        max_corners: int = K_MAX,
        reward: RewardParams = RewardParams(),  # noqa: B008
        scaling: ActionScaling = ActionScaling(),  # noqa: B008
        task_params: RandomTaskParams = RandomTaskParams(),  # noqa: B008
        render_mode: str | None = None,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode = {render_mode!r}; valid: None, 'rgb_array'")
        if random_tasks and task is not None:
            raise ValueError("RandomPath draws its own tasks; pass task= to ChapterPath-v0 instead")
        lo, hi = task_seeds
        if not (isinstance(lo, (int, np.integer)) and isinstance(hi, (int, np.integer)) and 0 <= lo < hi):
            raise ValueError(f"task_seeds = {task_seeds!r} must be (low, high) integers with 0 <= low < high")
        if not isinstance(max_corners, int) or max_corners < 1:
            raise ValueError(f"max_corners = {max_corners!r} must be a positive integer")
        self.random_tasks = random_tasks
        self.task_seeds = (int(lo), int(hi))
        self.max_corners = max_corners
        self.reward_params = reward
        self.scaling = scaling
        self.task_params = task_params
        self.render_mode = render_mode
        self.action_space = gym.spaces.Box(-1.0, 1.0, (max_corners + 3,), np.float32)
        n_obs = len(CORNER_FEATURES) * max_corners + len(TASK_FEATURES)
        self.observation_space = gym.spaces.Box(-OBS_LIMIT, OBS_LIMIT, (n_obs,), np.float32)
        self.task_seed: int | None = None
        self._where = str(task) if isinstance(task, (str, Path)) else ("RandomPath task" if random_tasks else "task")
        self.task: Task = experiment_task() if random_tasks else v0_task(resolve_task(task))
        self.last: Outcome | None = None
        self._set_task(self.task, None)

    def _set_task(self, task: Task, seed: int | None) -> None:
        self.task, self.task_seed = task, seed
        try:
            self._obs = observe(task, self.max_corners)
            self._geometry = path_geometry(task.planner_input())
        except ValueError as exc:  # name the task, as the config errors do
            raise ValueError(f"{self._where}: {exc}") from None
        self._scales = reward_scales(task, self.scaling, self._geometry)
        self.last = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        opts = options or {}
        unknown = set(opts) - {"task_seed"}
        if unknown:
            raise ValueError(f"unknown reset option {sorted(unknown)[0]!r}; valid: 'task_seed'")
        if self.random_tasks:
            k = opts.get("task_seed")
            if k is None:
                k = int(self.np_random.integers(*self.task_seeds))
            elif isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
                raise ValueError(f"task_seed = {k!r} must be a non-negative integer")
            self._where = f"RandomPath task {int(k)}"
            self._set_task(random_task(int(k), self.task_params), int(k))
        elif "task_seed" in opts:
            raise ValueError("task_seed applies to RandomPath-v0 only")
        else:
            self.last = None
        return self._obs.copy(), {"task_seed": self.task_seed}

    def step(
        self, action: NDArray[np.float32]
    ) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        a = np.asarray(action)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action has shape {a.shape}; this env takes {self.action_space.shape}")
        settings = decode_action(a, self.task, self.scaling)
        out = execute(self.task, settings, self.reward_params, self._geometry, self._scales)
        self.last = out
        info = {
            "reward_terms": out.terms.to_dict(),
            "settings": settings.to_dict(),
            "executed": out.executed.to_dict(),
            "metrics": out.run.metrics.to_dict(),
            "error": out.error,
            "task_seed": self.task_seed,
        }
        return self._obs.copy(), float(out.reward), True, False, info

    def render(self) -> NDArray[np.uint8] | None:  # type: ignore[override]
        if self.render_mode != "rgb_array":
            return None
        from .plots import env_frame

        return env_frame(self.task, None if self.last is None else self.last.run)
