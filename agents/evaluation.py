"""Running the four settings of ``mk3s evaluate`` on held-out tasks.

For every held-out task four settings are executed and scored with the
env's reward (:func:`mk3s_gym.envs.execute`):

``learned``
    The policy's proposal as it is (``policy.settings(task)``).
``verified``
    That proposal through :func:`mk3s_gym.verify.verify_settings`: simulated, and backed off
    toward the analytical settings where it breaks a constraint (what ``mk3s tune --method
    policy`` writes).
``analytic``
    :func:`mk3s_gym.analytic.analytic_settings`.
``search``
    :func:`mk3s_gym.search.search_settings` started from the analytical
    settings with the given budget: the numerical reference.  It never
    returns a setting worse than its start, so its regret is 0 by definition
    and the others' regret ``(r_search - r) / |r_search|`` is >= 0 unless
    they beat the search.

The held-out tasks come from the env id (:func:`held_out_tasks`): RandomPath-vN
task i is ``random_task(TEST_TASK_SEED + i, params)`` with that id's
distribution (:func:`mk3s_gym.tasks.env_task_params`; disjoint from training),
and ChapterPath-vN has one task, the env's own (v0 with its fixed margins).
The policy and its verification run in this process, one task after the other,
so that their timings do not include the workers' contention for the cores; the
analytical and search part (the expensive one, seconds per task) runs in the
workers, and is cacheable: a previous ``report.json``'s ``reference`` section is
reused per task when env id, task key, task digest and search budget match.
The results are :mod:`mk3s_gym.agents.records`.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import statistics
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium
import numpy as np

from mk3s_gym import ENV_IDS
from mk3s_gym.analytic import analytic_settings
from mk3s_gym.config import Task
from mk3s_gym.core import Settings
from mk3s_gym.envs import execute, reward_scales
from mk3s_gym.fleet import RAY_INSTALL_HINT, TaskError, run_map
from mk3s_gym.planner import path_geometry
from mk3s_gym.search import SearchBudget, search_settings
from mk3s_gym.tasks import TEST_TASK_SEED, env_task_params, random_task
from mk3s_gym.verify import STEP_UP, Verified, verify_settings

from .records import MethodResult, Reference, Report, Summary, TaskRecord, Verification, task_digest

CHAPTER_ENV = "mk3s_gym/ChapterPath-v0"
RANDOM_ENV = "mk3s_gym/RandomPath-v0"
#: Task key of a ChapterPath id's one task (RandomPath tasks are keyed by their seed, as a string:
#: JSON object keys are strings, and the key is what a cached reference is matched on, with the env id).
CHAPTER_KEY = "chapter"
#: Policy inference is timed over this many calls per task; the median is reported, so
#: one descheduled call on a loaded machine does not show up as the policy's cost.
INFERENCE_REPEATS = 20
#: Observation, network and verification are timed this many times per task (median) ...
VERIFY_REPEATS = 5
#: ... unless the first run took longer than this (ms): then once, as a back-off on a long path
#: costs up to a second and repeating it would add minutes to a 200-task run for little precision.
VERIFY_REPEAT_BELOW_MS = 100.0


class TuningPolicy(Protocol):
    """What :func:`evaluate` needs of a policy (:class:`mk3s_gym.policy.MlpPolicy`,
    :class:`mk3s_gym.corner_policy.CornerPolicy`, ...)."""

    @property
    def env_id(self) -> str:
        """The env it was trained on."""
        ...

    @property
    def n_parameters(self) -> int: ...

    @property
    def meta(self) -> dict[str, Any]:
        """How it was trained (JSON-serialisable)."""
        ...

    @property
    def max_corners(self) -> int | None:
        """The most corners it takes (None: any count)."""
        ...

    def settings(self, task: Task) -> Settings:
        """Its settings for ``task`` (v_t in m/s, poles in 1/s)."""
        ...


def is_chapter(env_id: str) -> bool:
    """A ChapterPath id: one fixed task rather than a distribution."""
    return "/ChapterPath-" in env_id


def task_of(env_id: str, seed: int | None) -> Task:
    """The held-out task of ``env_id``: ``random_task(seed, params)`` with the id's distribution,
    or, for None, the ChapterPath id's own task (``gymnasium.make(env_id).unwrapped.task``).

    Raises ValueError for an id not in :data:`mk3s_gym.ENV_IDS`, or a seed that does not fit the id.
    """
    if env_id not in ENV_IDS:
        raise ValueError(f"env id {env_id!r} is not one of {', '.join(ENV_IDS)}")
    if is_chapter(env_id) != (seed is None):
        raise ValueError(f"{env_id}: task seed {seed!r} (ChapterPath takes none, RandomPath needs one)")
    if seed is not None:
        return random_task(seed, env_task_params(env_id)[1])
    with warnings.catch_warnings():  # gymnasium's "out of date" warning for the v0 id: chosen on purpose
        warnings.simplefilter("ignore", DeprecationWarning)
        env = gymnasium.make(env_id)
    try:
        task: Task = env.unwrapped.task  # type: ignore[attr-defined]
    finally:
        env.close()
    return task


def held_out_tasks(env_id: str, episodes: int) -> list[tuple[str, int | None]]:
    """``(key, seed)`` of the held-out tasks of ``env_id``: RandomPath seeds ``TEST_TASK_SEED + i``,
    ``i < episodes``; ChapterPath's one task (whatever ``episodes``)."""
    if is_chapter(env_id):
        return [(CHAPTER_KEY, None)]
    return [(str(TEST_TASK_SEED + i), TEST_TASK_SEED + i) for i in range(episodes)]


@dataclass(frozen=True)
class _Job:
    """One task's work for a worker process or a Ray task; picklable (the task travels whole,
    so a worker needs neither the env id's distribution nor gymnasium)."""

    key: str
    env_id: str
    task: Task
    learned: Settings
    budget: SearchBudget
    cached: Reference | None


def _run_job(job: _Job) -> tuple[MethodResult, Reference]:
    """Execute the learned settings; derive and execute the analytical and search ones
    unless ``job.cached`` holds them.  Module level, so that a worker process or Ray can import it."""
    task = job.task
    # One geometry and reward scale per task: the search derives the same ones, so the
    # analytic run here and the search's own run of its start score identically.
    geometry = path_geometry(task.planner_input())
    scales = reward_scales(task, geometry=geometry)
    learned = MethodResult.from_outcome(execute(task, job.learned, geometry=geometry, scales=scales))
    if job.cached is not None:
        return learned, job.cached
    return learned, reference_of(job.env_id, job.key, task, job.budget)


def reference_of(env_id: str, key: str, task: Task, budget: SearchBudget) -> Reference:
    """The analytical and search results of one task, as ``mk3s evaluate`` computes and caches them.

    The analytical settings (:func:`mk3s_gym.analytic.analytic_settings`) and a search from them
    (:func:`mk3s_gym.search.search_settings` with ``budget``, the default action scaling), each
    executed with the float64 pipeline and the default reward (:func:`mk3s_gym.envs.execute`).
    :mod:`mk3s_gym.reference` packages these records per env id, so that ``--reference packaged``
    reuses exactly what a run would compute.

    Parameters
    ----------
    env_id : str
        The env id the task belongs to (recorded, not checked).
    key : str
        Task key: the RandomPath seed as a string, or :data:`CHAPTER_KEY`.
    task : Task
    budget : SearchBudget

    Returns
    -------
    Reference
    """
    # One geometry and reward scale per task: the search derives the same ones, so the
    # analytic run here and the search's own run of its start score identically.
    geometry = path_geometry(task.planner_input())
    scales = reward_scales(task, geometry=geometry)
    t0 = time.perf_counter()
    a_settings, selection = analytic_settings(task)
    analytic_s = time.perf_counter() - t0
    analytic = MethodResult.from_outcome(execute(task, a_settings, geometry=geometry, scales=scales))
    res = search_settings(task, budget=budget, start=a_settings)
    return Reference(
        key=key,
        env_id=env_id,
        task_digest=task_digest(task),
        budget=budget,
        analytic=analytic,
        search=MethodResult.from_outcome(res.outcome),
        analytic_feasible=bool(selection.feasible),
        search_evaluations=int(res.evaluations),
        analytic_s=float(analytic_s),
        search_s=float(res.seconds),
    )


def cached_reference(
    reference: Mapping[str, Any] | None, env_id: str, key: str, task: Task, budget: SearchBudget
) -> Reference | None:
    """The cached entry for ``key`` if it was computed on this env id's task with ``budget``
    (else None: recompute).  An entry without a task digest (format 1) matches on the corner count.

    Raises ValueError for an entry that is not a reference record.
    """
    if not reference or key not in reference:
        return None
    try:
        ref = Reference.from_dict(reference[key])
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ValueError(f"reference entry {key!r} is malformed: {exc!r}") from None
    same_task = (
        len(ref.analytic.corner_velocity_mps) == len(task.corner_velocity)
        if ref.task_digest is None
        else ref.task_digest == task_digest(task)
    )
    if ref.key != key or ref.env_id != env_id or ref.budget != budget or not same_task:
        return None
    return ref


def _inference_ms(policy: TuningPolicy, task: Task, repeats: int = INFERENCE_REPEATS) -> tuple[Settings, float]:
    """The policy's settings for ``task`` and the median wall time (ms) of producing them."""
    times = []
    settings = policy.settings(task)
    for _ in range(repeats):
        t0 = time.perf_counter()
        policy.settings(task)
        times.append(time.perf_counter() - t0)
    return settings, 1e3 * statistics.median(times)


def _verified_ms(policy: TuningPolicy, task: Task) -> tuple[Verified, float, int]:
    """:func:`verify_settings` of the policy's proposal, and the median wall time (ms) of
    observation, network and verification with the number of runs timed (module constants).

    Each run starts from a fresh copy of the task, so that it pays the geometry and headroom
    a freshly loaded task costs ``mk3s tune`` (a Task caches them).  The runs are deterministic:
    the first one's result is returned.
    """
    times: list[float] = []
    first: Verified | None = None
    while len(times) < VERIFY_REPEATS:
        fresh = dataclasses.replace(task)
        t0 = time.perf_counter()
        ver = verify_settings(fresh, policy.settings(fresh), step_ups=STEP_UP)
        times.append(time.perf_counter() - t0)
        first = ver if first is None else first
        if 1e3 * times[0] > VERIFY_REPEAT_BELOW_MS:
            break
    assert first is not None
    return first, 1e3 * statistics.median(times), len(times)


def _check_corners(policy: TuningPolicy, env_id: str, key: str, task: Task) -> None:
    n = len(task.corner_velocity)
    if policy.max_corners is not None and n > policy.max_corners:
        raise ValueError(
            f"{env_id} task {key} has {n} corners, but the policy takes at most {policy.max_corners}; "
            "a corner policy (mk3s_gym.corner_policy) takes any corner count"
        )


def evaluate(
    policy: TuningPolicy,
    env_id: str,
    episodes: int,
    budget: SearchBudget,
    workers: int | None = None,
    reference: Mapping[str, Any] | None = None,
    progress: bool | str = False,
    *,
    ray_address: str | None = None,
) -> Report:
    """Score ``policy``, as proposed and verified, against the analytical and search settings
    on held-out tasks.

    Parameters
    ----------
    policy : TuningPolicy
        Anything with ``settings(task)``, ``env_id``, ``n_parameters``, ``meta`` and
        ``max_corners`` (None: any corner count).
    env_id : str
        One of :data:`mk3s_gym.ENV_IDS`.  RandomPath-vN: tasks ``random_task(TEST_TASK_SEED + i,
        params)``, ``i < episodes``, with the id's distribution.  ChapterPath-vN: the env's one
        task (a note says so if ``episodes > 1``).
    episodes : int
        Number of held-out tasks (>= 1).
    budget : SearchBudget
        Budget (and seed) of the search from the analytical settings.
    workers : int or None, optional
        Tasks run at once for the analytical and search part, through
        :func:`mk3s_gym.fleet.run_map`: None (the default) one worker process
        per core, 1 in this process; with ``ray_address``, at most that many
        Ray tasks in flight.  The report is the same for any count but for its
        timings.
    reference : dict, optional
        A previous report.json's ``reference`` section (task key -> entry,
        :func:`mk3s_gym.agents.records.load_reference`).  An entry is reused when its env id,
        task key, task digest and budget match; others are recomputed.
    progress : bool or str, optional
        A progress bar on stderr, one tick per task; a string is its label.
    ray_address : str or None, optional
        Run the tasks on Ray at this address (``"auto"``, ``"local"``,
        ``"host:port"``; see :func:`mk3s_gym.fleet.run_map`).  None: local.

    Returns
    -------
    Report

    Raises
    ------
    ValueError
        For a bad env id, episode or worker count, a malformed reference
        entry, a task with more corners than the policy's ``max_corners``,
        or ``ray_address`` without Ray installed.
    ConnectionError
        Ray could not be reached at ``ray_address``.
    """
    if env_id not in ENV_IDS:
        raise ValueError(f"env id {env_id!r} is not one of {', '.join(ENV_IDS)}")
    for name, v in (("episodes", episodes), ("workers", 1 if workers is None else workers)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} = {v!r} must be an integer >= 1")
    # Checked before any work, so that a missing Ray costs nothing.
    if ray_address is not None and importlib.util.find_spec("ray") is None:
        raise ValueError(f"ray address {ray_address!r}: Ray is not installed; {RAY_INSTALL_HINT}")
    notes = []
    if is_chapter(env_id) and episodes != 1:
        notes.append(f"{env_id} has one task; evaluated it once (episodes = {episodes} ignored)")
    if policy.env_id != env_id:
        notes.append(f"the policy was trained on {policy.env_id}, evaluated on {env_id}")
    jobs: list[_Job] = []
    seeds: list[int | None] = []
    timing: list[float] = []
    verified: list[tuple[MethodResult, Verification]] = []
    # Policy inference and verification run here, not in the workers: they are cheap next to the
    # search, and timing them in one process avoids measuring the workers' contention for the cores
    # (verification's batched simulations use every core themselves).
    for key, seed in held_out_tasks(env_id, episodes):
        task = task_of(env_id, seed)
        _check_corners(policy, env_id, key, task)
        learned, ms = _inference_ms(policy, task)
        ver, ver_ms, repeats = _verified_ms(policy, task)
        record = Verification(
            verified=bool(ver.verified),
            simulations=int(ver.simulations),
            step=ver.step,
            weight=float(ver.weight),
            proposal_broken=tuple(ver.proposal_broken),
            ms=ver_ms,
            repeats=repeats,
        )
        verified.append((MethodResult.from_outcome(ver.outcome), record))
        cached = cached_reference(reference, env_id, key, task, budget)
        jobs.append(_Job(key, env_id, task, learned, budget, cached))
        seeds.append(seed)
        timing.append(ms)
    if reference is not None and any(j.cached is None for j in jobs):
        reused = sum(j.cached is not None for j in jobs)
        notes.append(
            f"reference: reused {reused} of {len(jobs)} tasks; computed the others (not in it, or another "
            "task or search budget)"
        )
    n_workers = None if workers is None else int(workers)
    if ray_address is None and sum(j.cached is None for j in jobs) <= 1:
        n_workers = 1  # at most one search to run: starting worker processes costs more than it saves
    try:
        # run_map returns the results in job order, so the report is ordered by seed for any worker count.
        results = run_map(_run_job, jobs, workers=n_workers, ray_address=ray_address, progress=progress)
    except TaskError as exc:
        if isinstance(exc.original, ValueError):
            raise ValueError(f"task {exc.item.key}: {exc.original}") from exc
        raise
    records = tuple(
        TaskRecord(job.key, seed, len(job.task.corner_velocity), learned, v, vrec, ref, job.cached is not None, ms)
        for job, seed, (learned, ref), (v, vrec), ms in zip(jobs, seeds, results, verified, timing)
    )
    return Report(
        env_id=env_id,
        episodes=int(episodes),
        budget=budget,
        policy_env_id=policy.env_id,
        policy_max_corners=policy.max_corners,
        policy_parameters=policy.n_parameters,
        policy_meta=dict(policy.meta),
        tasks=records,
        summary=Summary.of(records),
        notes=tuple(notes),
    )
