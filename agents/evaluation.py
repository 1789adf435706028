"""Running the three settings of ``mk3s evaluate`` on held-out tasks.

For every held-out task three settings are executed and scored with the
env's reward (:func:`mk3s_gym.envs.execute`):

``learned``
    The policy's (:meth:`mk3s_gym.policy.MlpPolicy.settings`).
``analytic``
    :func:`mk3s_gym.analytic.analytic_settings`.
``search``
    :func:`mk3s_gym.search.search_settings` started from the analytical
    settings with the given budget: the numerical reference.  It never
    returns a setting worse than its start, so its regret is 0 by definition
    and the others' regret ``(r_search - r) / |r_search|`` is >= 0 unless
    they beat the search.

Held-out tasks are ``RandomPath-v0`` seeds ``TEST_TASK_SEED + i``,
``i < episodes`` (disjoint from training), or the chapter's one task for
``ChapterPath-v0``.  The analytical and search part (the expensive one,
seconds per task) is cacheable: a previous ``report.json``'s ``reference``
section is reused per task when the task key and the search budget match.
The results are :mod:`mk3s_gym.agents.records`.
"""

from __future__ import annotations

import importlib.util
import statistics
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from mk3s_gym import ENV_IDS
from mk3s_gym.analytic import analytic_settings
from mk3s_gym.config import Task
from mk3s_gym.core import Settings
from mk3s_gym.envs import chapter_task_v0, execute, reward_scales
from mk3s_gym.fleet import RAY_INSTALL_HINT, TaskError, run_map
from mk3s_gym.planner import path_geometry
from mk3s_gym.policy import MlpPolicy
from mk3s_gym.search import SearchBudget, search_settings
from mk3s_gym.tasks import TEST_TASK_SEED, random_task

from .records import MethodResult, Reference, Report, Summary, TaskRecord

CHAPTER_ENV = "mk3s_gym/ChapterPath-v0"
RANDOM_ENV = "mk3s_gym/RandomPath-v0"
#: Task key of the chapter's one task (RandomPath tasks are keyed by their seed, as a string:
#: JSON object keys are strings, and the key is what a cached reference is matched on).
CHAPTER_KEY = "chapter"
#: Policy inference is timed over this many calls per task; the median is reported, so
#: one descheduled call on a loaded machine does not show up as the policy's cost.
INFERENCE_REPEATS = 20


def held_out_tasks(env_id: str, episodes: int) -> list[tuple[str, int | None]]:
    """``(key, seed)`` of the held-out tasks: RandomPath seeds ``TEST_TASK_SEED + i``,
    ``i < episodes``; ChapterPath's one task (whatever ``episodes``)."""
    if env_id == CHAPTER_ENV:
        return [(CHAPTER_KEY, None)]
    return [(str(TEST_TASK_SEED + i), TEST_TASK_SEED + i) for i in range(episodes)]


def task_of(seed: int | None) -> Task:
    """The held-out task: ``random_task(seed)``, or the chapter's for None."""
    return chapter_task_v0() if seed is None else random_task(seed)


@dataclass(frozen=True)
class _Job:
    """One task's work for a worker process or a Ray task; picklable."""

    key: str
    seed: int | None
    learned: Settings
    budget: SearchBudget
    cached: Reference | None


def _run_job(job: _Job) -> tuple[MethodResult, Reference]:
    """Execute the learned settings; derive and execute the analytical and search ones
    unless ``job.cached`` holds them.  Module level, so that a worker process or Ray can import it."""
    task = task_of(job.seed)
    # One geometry and reward scale per task: the search derives the same ones, so the
    # analytic run here and the search's own run of its start score identically.
    geometry = path_geometry(task.planner_input())
    scales = reward_scales(task, geometry=geometry)
    learned = MethodResult.from_outcome(execute(task, job.learned, geometry=geometry, scales=scales))
    if job.cached is not None:
        return learned, job.cached
    t0 = time.perf_counter()
    a_settings, selection = analytic_settings(task)
    analytic_s = time.perf_counter() - t0
    analytic = MethodResult.from_outcome(execute(task, a_settings, geometry=geometry, scales=scales))
    res = search_settings(task, budget=job.budget, start=a_settings)
    ref = Reference(
        key=job.key,
        budget=job.budget,
        analytic=analytic,
        search=MethodResult.from_outcome(res.outcome),
        analytic_feasible=bool(selection.feasible),
        search_evaluations=int(res.evaluations),
        analytic_s=float(analytic_s),
        search_s=float(res.seconds),
    )
    return learned, ref


def _cached(reference: Mapping[str, Any] | None, key: str, budget: SearchBudget, n_corners: int) -> Reference | None:
    """The cached entry for ``key`` if it was computed with ``budget`` (else None: recompute).

    Raises ValueError for an entry that is not a reference record.
    """
    if not reference or key not in reference:
        return None
    try:
        ref = Reference.from_dict(reference[key])
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ValueError(f"reference entry {key!r} is malformed: {exc!r}") from None
    if ref.key != key or ref.budget != budget or len(ref.analytic.corner_velocity_mps) != n_corners:
        return None
    return ref


def _inference_ms(policy: MlpPolicy, task: Task, repeats: int = INFERENCE_REPEATS) -> tuple[Settings, float]:
    """The policy's settings for ``task`` and the median wall time (ms) of producing them."""
    times = []
    settings = policy.settings(task)
    for _ in range(repeats):
        t0 = time.perf_counter()
        policy.settings(task)
        times.append(time.perf_counter() - t0)
    return settings, 1e3 * statistics.median(times)


def evaluate(
    policy: MlpPolicy,
    env_id: str,
    episodes: int,
    budget: SearchBudget,
    workers: int | None = None,
    reference: Mapping[str, Any] | None = None,
    progress: bool | str = False,
    *,
    ray_address: str | None = None,
) -> Report:
    """Score ``policy`` against the analytical and search settings on held-out tasks.

    Parameters
    ----------
    policy : MlpPolicy
    env_id : str
        One of :data:`mk3s_gym.ENV_IDS`.  RandomPath: tasks ``TEST_TASK_SEED + i``,
        ``i < episodes``.  ChapterPath: its one task (a note says so if ``episodes > 1``).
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
        A previous report.json's ``reference`` section (task key -> entry).
        An entry is reused when its task key and budget match; others are recomputed.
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
        entry, a task the policy cannot observe (more corners than its K),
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
    if env_id == CHAPTER_ENV and episodes != 1:
        notes.append(f"{CHAPTER_ENV} has one task; evaluated it once (episodes = {episodes} ignored)")
    if policy.env_id != env_id:
        notes.append(f"the policy was trained on {policy.env_id}, evaluated on {env_id}")
    jobs: list[_Job] = []
    timing: list[float] = []
    n_corners: list[int] = []
    # Policy inference runs here, not in the workers: it is cheap, and timing it in
    # one process avoids measuring the workers' contention for the cores.
    for key, seed in held_out_tasks(env_id, episodes):
        task = task_of(seed)
        learned, ms = _inference_ms(policy, task)
        n = len(task.corner_velocity)
        jobs.append(_Job(key, seed, learned, budget, _cached(reference, key, budget, n)))
        timing.append(ms)
        n_corners.append(n)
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
        TaskRecord(job.key, job.seed, n, learned, ref, job.cached is not None, ms)
        for job, n, (learned, ref), ms in zip(jobs, n_corners, results, timing)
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
