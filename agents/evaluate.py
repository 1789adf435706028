"""Score a tuning policy on held-out tasks against the analytical and the search settings.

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

Run as ``python agents/evaluate.py --help`` or ``mk3s evaluate --help``.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import platform
import statistics
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

import mk3s_gym
from mk3s_gym import ENV_IDS
from mk3s_gym.analytic import analytic_settings
from mk3s_gym.cli import int_at_least as _int_at_least
from mk3s_gym.compensator import Poles
from mk3s_gym.config import Task
from mk3s_gym.core import Settings
from mk3s_gym.envs import Outcome, RewardParams, chapter_task_v0, execute, reward_scales
from mk3s_gym.io import atomic_write_bytes
from mk3s_gym.planner import path_geometry
from mk3s_gym.policy import SHIPPED_POLICY, MlpPolicy, load_policy
from mk3s_gym.search import SearchBudget, search_settings
from mk3s_gym.tasks import TEST_TASK_SEED, random_task

#: Identifies the layout of report.json (bump on an incompatible change).
REPORT_FORMAT = "mk3s-evaluate-1"
CHAPTER_ENV = "mk3s_gym/ChapterPath-v0"
RANDOM_ENV = "mk3s_gym/RandomPath-v0"
#: Task key of the chapter's one task (RandomPath tasks are keyed by their seed, as a string:
#: JSON object keys are strings, and the key is what a cached reference is matched on).
CHAPTER_KEY = "chapter"
METHODS = ("learned", "analytic", "search")
#: Policy inference is timed over this many calls per task; the median is reported, so
#: one descheduled call on a loaded machine does not show up as the policy's cost.
INFERENCE_REPEATS = 20
#: v_t ratio band drawn around y = x in the scatter plot (relative).
VT_BAND = 0.10
EXIT_USAGE = 2

# --------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------


def constraints_kept(outcome: Outcome) -> bool:
    """True when the run kept constraints (5)-(7) and was plannable.

    That is: the reward terms ``saturation``, ``overspeed``, ``tube`` and
    ``unplannable`` (see :class:`mk3s_gym.envs.RewardTerms`) are all 0.
    Not settling is not a constraint (it costs time only).
    """
    t = outcome.terms
    return t.saturation == 0.0 and t.overspeed == 0.0 and t.tube == 0.0 and t.unplannable == 0.0


def _none_if_inf(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _inf_if_none(x: float | None) -> float:
    return math.inf if x is None else float(x)


@dataclass(frozen=True)
class MethodResult:
    """One setting executed on one task.

    Attributes
    ----------
    corner_velocity_mps : tuple of float, shape (n_corners,)
        Requested v_t per corner (m/s).
    poles_per_s : tuple of float, shape (3,)
        Compensator poles (mu1, mu2, gamma) (1/s).
    executed_corner_velocity_mps : tuple of float, shape (n_corners,)
        v_t as run (m/s): the requested ones unless the planner rejected
        them (``planner_error``), then lowered to what the lines can reach.
    reward : float
        The env's reward (dimensionless).
    reward_terms : dict of str to float
        Its components (:class:`mk3s_gym.envs.RewardTerms`).
    cycle_time_s : float
        Cycle time (s); inf if the run never settled.
    max_contour_error_m : float
        Largest distance from the objective polyline (m).
    saturated_fraction : float
        Fraction of samples with a saturated joint (0..1).
    max_speed_mps : float
        Peak end-effector speed (m/s).
    constraints_kept : bool
        :func:`constraints_kept` of the run.
    planner_error : str or None
        Why the planner rejected the requested v_t, if it did.
    """

    corner_velocity_mps: tuple[float, ...]
    poles_per_s: tuple[float, float, float]
    executed_corner_velocity_mps: tuple[float, ...]
    reward: float
    reward_terms: dict[str, float]
    cycle_time_s: float
    max_contour_error_m: float
    saturated_fraction: float
    max_speed_mps: float
    constraints_kept: bool
    planner_error: str | None = None

    @classmethod
    def from_outcome(cls, out: Outcome) -> MethodResult:
        m = out.run.metrics
        p = out.settings.poles
        return cls(
            corner_velocity_mps=tuple(float(v) for v in out.settings.corner_velocity),
            poles_per_s=(float(p.mu1), float(p.mu2), float(p.gamma)),
            executed_corner_velocity_mps=tuple(float(v) for v in out.executed.corner_velocity),
            reward=float(out.reward),
            reward_terms=out.terms.to_dict(),
            cycle_time_s=float(m.cycle_time_s),
            max_contour_error_m=float(m.max_contour_error_m),
            saturated_fraction=float(m.saturated_fraction),
            max_speed_mps=float(m.max_speed_mps),
            constraints_kept=constraints_kept(out),
            planner_error=out.error,
        )

    @property
    def settings(self) -> Settings:
        """The requested settings (v_t m/s, poles 1/s)."""
        return Settings(tuple(self.corner_velocity_mps), Poles(*self.poles_per_s))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data; an unsettled cycle time (inf) becomes None."""
        return {
            "corner_velocity_mps": list(self.corner_velocity_mps),
            "poles_per_s": dict(zip(("mu1", "mu2", "gamma"), self.poles_per_s)),
            "executed_corner_velocity_mps": list(self.executed_corner_velocity_mps),
            "reward": self.reward,
            "reward_terms": dict(self.reward_terms),
            "cycle_time_s": _none_if_inf(self.cycle_time_s),
            "max_contour_error_m": self.max_contour_error_m,
            "saturated_fraction": self.saturated_fraction,
            "max_speed_mps": self.max_speed_mps,
            "constraints_kept": self.constraints_kept,
            "planner_error": self.planner_error,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MethodResult:
        """Inverse of :meth:`to_dict` (KeyError / TypeError / ValueError on a malformed entry)."""
        p = d["poles_per_s"]
        return cls(
            corner_velocity_mps=tuple(float(v) for v in d["corner_velocity_mps"]),
            poles_per_s=(float(p["mu1"]), float(p["mu2"]), float(p["gamma"])),
            executed_corner_velocity_mps=tuple(float(v) for v in d["executed_corner_velocity_mps"]),
            reward=float(d["reward"]),
            reward_terms={str(k): float(v) for k, v in d["reward_terms"].items()},
            cycle_time_s=_inf_if_none(d["cycle_time_s"]),
            max_contour_error_m=float(d["max_contour_error_m"]),
            saturated_fraction=float(d["saturated_fraction"]),
            max_speed_mps=float(d["max_speed_mps"]),
            constraints_kept=bool(d["constraints_kept"]),
            planner_error=None if d.get("planner_error") is None else str(d["planner_error"]),
        )


@dataclass(frozen=True)
class Reference:
    """The analytical and search results of one task: the cacheable part of a report.

    Attributes
    ----------
    key : str
        Task key: the RandomPath seed as a string, or ``"chapter"``.
    budget : SearchBudget
        The search budget (seed included) it was computed with.
    analytic, search : MethodResult
    analytic_feasible : bool
        :attr:`mk3s_gym.analytic.PoleSelection.feasible`.
    search_evaluations : int
        Rewards the search computed.
    analytic_s, search_s : float
        Wall time (s) of deriving the analytical settings and of the search.
    """

    key: str
    budget: SearchBudget
    analytic: MethodResult
    search: MethodResult
    analytic_feasible: bool
    search_evaluations: int
    analytic_s: float
    search_s: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "budget": asdict(self.budget),
            "analytic": self.analytic.to_dict(),
            "search": self.search.to_dict(),
            "analytic_feasible": self.analytic_feasible,
            "search_evaluations": self.search_evaluations,
            "timing": {"analytic_s": self.analytic_s, "search_s": self.search_s},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Reference:
        return cls(
            key=str(d["key"]),
            budget=SearchBudget(**d["budget"]),
            analytic=MethodResult.from_dict(d["analytic"]),
            search=MethodResult.from_dict(d["search"]),
            analytic_feasible=bool(d["analytic_feasible"]),
            search_evaluations=int(d["search_evaluations"]),
            analytic_s=float(d["timing"]["analytic_s"]),
            search_s=float(d["timing"]["search_s"]),
        )


def regret(r_search: float, r: float) -> float:
    """``(r_search - r) / |r_search|`` (dimensionless; 0 = as good as the search).

    The reward has a strictly negative time term, so ``r_search`` is never 0
    in practice; the floor only keeps the division defined.
    """
    return (r_search - r) / max(abs(r_search), 1e-300)


@dataclass(frozen=True)
class TaskRecord:
    """Everything measured on one held-out task.

    Attributes
    ----------
    key : str
        RandomPath seed as a string, or ``"chapter"``.
    seed : int or None
        RandomPath task seed (None for the chapter's task).
    n_corners : int
    learned : MethodResult
    reference : Reference
        The analytical and search results.
    reference_cached : bool
        ``reference`` was reused from a previous report rather than computed.
    policy_ms : float
        Median wall time (ms) of one policy inference (observation, forward
        pass, decoding) over :data:`INFERENCE_REPEATS` calls.
    """

    key: str
    seed: int | None
    n_corners: int
    learned: MethodResult
    reference: Reference
    reference_cached: bool
    policy_ms: float

    @property
    def analytic(self) -> MethodResult:
        return self.reference.analytic

    @property
    def search(self) -> MethodResult:
        return self.reference.search

    def method(self, name: str) -> MethodResult:
        """The result of ``name`` in :data:`METHODS`."""
        return {"learned": self.learned, "analytic": self.analytic, "search": self.search}[name]

    @property
    def regret_learned(self) -> float:
        return regret(self.search.reward, self.learned.reward)

    @property
    def regret_analytic(self) -> float:
        return regret(self.search.reward, self.analytic.reward)

    @property
    def vt_ratio(self) -> tuple[float, ...]:
        """Requested v_t learned / analytic per corner, shape (n_corners,)."""
        return tuple(a / b for a, b in zip(self.learned.corner_velocity_mps, self.analytic.corner_velocity_mps))

    def to_dict(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "seed": self.seed,
            "n_corners": self.n_corners,
            **{name: self.method(name).to_dict() for name in METHODS},
            "analytic_feasible": self.reference.analytic_feasible,
            "search_evaluations": self.reference.search_evaluations,
            "regret_vs_search": {"learned": self.regret_learned, "analytic": self.regret_analytic},
            "vt_ratio_learned_over_analytic": list(self.vt_ratio),
            "reference_cached": self.reference_cached,
            "timing": {
                "policy_ms": self.policy_ms,
                "analytic_s": self.reference.analytic_s,
                "search_s": self.reference.search_s,
            },
        }


def _q(x: Sequence[float], p: float) -> float:
    return float(np.percentile(np.asarray(x, dtype=float), p))


@dataclass(frozen=True)
class Summary:
    """Aggregates over the tasks of a report.  Dict keys are :data:`METHODS` unless noted.

    Attributes
    ----------
    tasks : int
    constraints_kept_pct : dict of str to float
        Share of tasks (%) whose run kept every constraint.
    regret : dict of str to dict
        ``learned`` and ``analytic``: ``median``, ``p90`` and ``max`` of the regret vs search.
    median_reward : dict of str to float
    median_cycle_time_s : dict of str to float
        (inf when at least half the runs never settled.)
    median_max_contour_error_m : dict of str to float
    mean_saturated_fraction : dict of str to float
    vt_ratio : dict of str to float
        Learned / analytic v_t over all corners of all tasks: ``median``,
        ``p10``, ``p90``, ``min``, ``max``.
    policy_ms_median : float
        Median over tasks of the per-task median inference time (ms).
    analytic_s_median, search_s_median : float
        Median per-task wall time (s) of the analytical derivation and of the search
        (cached references report the time they took when computed).
    cached_tasks : int
        Tasks whose reference was reused.
    """

    tasks: int
    constraints_kept_pct: dict[str, float]
    regret: dict[str, dict[str, float]]
    median_reward: dict[str, float]
    median_cycle_time_s: dict[str, float]
    median_max_contour_error_m: dict[str, float]
    mean_saturated_fraction: dict[str, float]
    vt_ratio: dict[str, float]
    policy_ms_median: float
    analytic_s_median: float
    search_s_median: float
    cached_tasks: int

    @classmethod
    def of(cls, records: Sequence[TaskRecord]) -> Summary:
        """Summarise ``records`` (at least one)."""
        if not records:
            raise ValueError("no task records to summarise")

        def per(f: Callable[[MethodResult], float], agg: Callable[[list[float]], float]) -> dict[str, float]:
            return {m: float(agg([f(r.method(m)) for r in records])) for m in METHODS}

        def stats(x: list[float]) -> dict[str, float]:
            return {"median": _q(x, 50), "p90": _q(x, 90), "max": float(max(x))}

        ratios = [v for r in records for v in r.vt_ratio]
        return cls(
            tasks=len(records),
            constraints_kept_pct=per(lambda m: 100.0 * m.constraints_kept, statistics.fmean),
            regret={
                "learned": stats([r.regret_learned for r in records]),
                "analytic": stats([r.regret_analytic for r in records]),
            },
            median_reward=per(lambda m: m.reward, statistics.median),
            # np.median: statistics.median of [1, inf] is inf too, but np is explicit about it
            median_cycle_time_s=per(lambda m: m.cycle_time_s, lambda x: float(np.median(x))),
            median_max_contour_error_m=per(lambda m: m.max_contour_error_m, statistics.median),
            mean_saturated_fraction=per(lambda m: m.saturated_fraction, statistics.fmean),
            vt_ratio=(
                {
                    "median": _q(ratios, 50),
                    "p10": _q(ratios, 10),
                    "p90": _q(ratios, 90),
                    "min": float(min(ratios)),
                    "max": float(max(ratios)),
                }
                if ratios
                else {k: math.nan for k in ("median", "p10", "p90", "min", "max")}
            ),
            policy_ms_median=float(statistics.median(r.policy_ms for r in records)),
            analytic_s_median=float(statistics.median(r.reference.analytic_s for r in records)),
            search_s_median=float(statistics.median(r.reference.search_s for r in records)),
            cached_tasks=sum(r.reference_cached for r in records),
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data; timings under ``timing``, inf/nan as None."""

        def clean(d: Mapping[str, Any]) -> dict[str, Any]:
            return {k: clean(v) if isinstance(v, Mapping) else _none_if_inf(v) for k, v in d.items()}

        return {
            "tasks": self.tasks,
            "constraints_kept_pct": dict(self.constraints_kept_pct),
            "regret_vs_search": clean(self.regret),
            "median_reward": dict(self.median_reward),
            "median_cycle_time_s": clean(self.median_cycle_time_s),
            "median_max_contour_error_m": dict(self.median_max_contour_error_m),
            "mean_saturated_fraction": dict(self.mean_saturated_fraction),
            "vt_ratio_learned_over_analytic": clean(self.vt_ratio),
            "cached_tasks": self.cached_tasks,
            "timing": {
                "policy_ms_median": self.policy_ms_median,
                "analytic_s_median": self.analytic_s_median,
                "search_s_median": self.search_s_median,
            },
        }


@dataclass(frozen=True)
class Report:
    """The result of :func:`evaluate`.

    Attributes
    ----------
    env_id : str
    episodes : int
        As requested (ChapterPath evaluates its one task whatever this is; see ``notes``).
    budget : SearchBudget
    policy_env_id : str
        The env the policy was trained on.
    policy_max_corners : int
    policy_parameters : int
    policy_meta : dict
        How the policy was trained (:attr:`mk3s_gym.policy.MlpPolicy.meta`).
    tasks : tuple of TaskRecord
        Ordered by task seed.
    summary : Summary
    notes : tuple of str
    policy_source : str or None
        Where the policy was loaded from (set by the CLI).
    """

    env_id: str
    episodes: int
    budget: SearchBudget
    policy_env_id: str
    policy_max_corners: int
    policy_parameters: int
    policy_meta: dict[str, Any]
    tasks: tuple[TaskRecord, ...]
    summary: Summary
    notes: tuple[str, ...] = ()
    policy_source: str | None = None
    reward_params: RewardParams = field(default_factory=RewardParams)

    def to_dict(self) -> dict[str, Any]:
        """The report.json document (see :func:`write_report`)."""
        return {
            "format": REPORT_FORMAT,
            "env_id": self.env_id,
            "episodes": self.episodes,
            "task_seeds": [r.seed for r in self.tasks],
            "budget": asdict(self.budget),
            "reward_params": asdict(self.reward_params),
            "policy": {
                "source": self.policy_source,
                "env_id": self.policy_env_id,
                "max_corners": self.policy_max_corners,
                "parameters": self.policy_parameters,
                "meta": self.policy_meta,
            },
            "versions": _versions(),
            "units": {
                "corner_velocity": "m/s",
                "poles": "1/s",
                "time": "s",
                "length": "m",
                "speed": "m/s",
                "reward": "dimensionless",
                "regret": "(r_search - r) / |r_search|",
                "policy_ms": "ms",
            },
            "notes": list(self.notes),
            "summary": self.summary.to_dict(),
            "tasks": [r.to_dict() for r in self.tasks],
            "reference": {r.key: r.reference.to_dict() for r in self.tasks},
        }


def _versions() -> dict[str, str]:
    import gymnasium
    import scipy

    return {
        "mk3s_gym": mk3s_gym.__version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "gymnasium": gymnasium.__version__,
    }


# --------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------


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
    """One task's work for a (possibly spawned) worker; picklable."""

    key: str
    seed: int | None
    learned: Settings
    budget: SearchBudget
    cached: Reference | None


def _run_job(job: _Job) -> tuple[MethodResult, Reference]:
    """Execute the learned settings; derive and execute the analytical and search ones
    unless ``job.cached`` holds them.  Module level, so a spawned pool can pickle it."""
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
    workers: int = 1,
    reference: Mapping[str, Any] | None = None,
    progress: Callable[[int, int], None] | None = None,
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
    workers : int
        Processes (spawn context) for the analytical and search part; the
        report is the same for any count but for its timings.
    reference : dict, optional
        A previous report.json's ``reference`` section (task key -> entry).
        An entry is reused when its task key and budget match; others are recomputed.
    progress : callable, optional
        ``progress(done, total)`` after each task.

    Returns
    -------
    Report

    Raises
    ------
    ValueError
        For a bad env id, episode or worker count, a malformed reference
        entry, or a task the policy cannot observe (more corners than its K).
    """
    if env_id not in ENV_IDS:
        raise ValueError(f"env id {env_id!r} is not one of {', '.join(ENV_IDS)}")
    for name, v in (("episodes", episodes), ("workers", workers)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} = {v!r} must be an integer >= 1")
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
    results: list[tuple[MethodResult, Reference]] = []
    pending = sum(j.cached is None for j in jobs)
    if workers > 1 and pending > 1:
        with mp.get_context("spawn").Pool(min(workers, pending)) as pool:
            # imap keeps the job order, so the report is ordered by seed for any worker count.
            for r in pool.imap(_run_job, jobs, chunksize=1):
                results.append(r)
                if progress is not None:
                    progress(len(results), len(jobs))
    else:
        for job in jobs:
            results.append(_run_job(job))
            if progress is not None:
                progress(len(results), len(jobs))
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


def load_reference(path: str | Path) -> dict[str, Any]:
    """The ``reference`` section of a previous report.json (ValueError naming the file if it has none)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read reference report {str(p)!r}: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != REPORT_FORMAT or not isinstance(doc.get("reference"), dict):
        raise ValueError(f"{p}: not a report.json of mk3s evaluate (format {REPORT_FORMAT})")
    return dict(doc["reference"])


# --------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------


def _f(x: float, fmt: str = ".4f") -> str:
    return "n/a" if x is None or not math.isfinite(x) else format(x, fmt)


def summary_table(report: Report) -> str:
    """The summary as a Markdown table (units in the row names)."""
    s = report.summary

    def row(name: str, *cells: str) -> str:
        return "| " + " | ".join((name, *cells)) + " |"

    def three(d: Mapping[str, float], fmt: str, scale: float = 1.0) -> list[str]:
        return [_f(d[m] * scale, fmt) for m in METHODS]

    def reg(m: str) -> str:
        r = s.regret[m]
        return f"{_f(r['median'])} / {_f(r['p90'])} / {_f(r['max'])}"

    v = s.vt_ratio
    cached = f" ({s.cached_tasks} cached)" if s.cached_tasks else ""
    lines = [
        row("", *METHODS),
        row("---", "---:", "---:", "---:"),
        row("tasks", str(s.tasks), str(s.tasks), str(s.tasks)),
        row("constraints kept (%)", *three(s.constraints_kept_pct, ".1f")),
        row("regret vs search, median / p90 / max", reg("learned"), reg("analytic"), "0 (reference)"),
        row("median reward", *three(s.median_reward, ".4f")),
        row("median cycle time (s)", *three(s.median_cycle_time_s, ".3f")),
        row("median max contour error (mm)", *three(s.median_max_contour_error_m, ".3f", 1e3)),
        row("mean saturated samples (%)", *three(s.mean_saturated_fraction, ".3f", 100.0)),
        row(
            "v_t learned / analytic, median (p10-p90)",
            f"{_f(v['median'], '.3f')} ({_f(v['p10'], '.3f')}-{_f(v['p90'], '.3f')})",
            "1",
            "n/a",
        ),
        row(
            "time per task, median",
            f"{_f(s.policy_ms_median, '.3f')} ms (inference)",
            f"{_f(s.analytic_s_median, '.3f')} s{cached}",
            f"{_f(s.search_s_median, '.2f')} s{cached}",
        ),
    ]
    return "\n".join(lines)


def task_table(report: Report) -> str:
    """One Markdown row per task: rewards, regrets, constraints and v_t ratios."""
    head = ("task", "corners", "reward L / A / S", "regret L / A", "kept L A S", "v_t L/A min-max", "cycle s L / A / S")
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for r in report.tasks:
        ms = [r.method(m) for m in METHODS]
        ratio = r.vt_ratio
        cells = (
            r.key,
            str(r.n_corners),
            " / ".join(_f(m.reward) for m in ms),
            f"{_f(r.regret_learned)} / {_f(r.regret_analytic)}",
            " ".join("y" if m.constraints_kept else "N" for m in ms),
            f"{_f(min(ratio), '.3f')}-{_f(max(ratio), '.3f')}" if ratio else "n/a",
            " / ".join(_f(m.cycle_time_s, ".3f") for m in ms),
        )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report_markdown(report: Report) -> str:
    """report.md: what was run, the summary table and the per-task table."""
    b = report.budget
    src = report.policy_source or "(in memory)"
    parts = [
        "# mk3s evaluate",
        "",
        f"- env: `{report.env_id}`, {report.summary.tasks} held-out task(s)"
        + (f" (seeds {report.tasks[0].key}..{report.tasks[-1].key})" if report.tasks[0].seed is not None else ""),
        f"- policy: `{src}`, trained on `{report.policy_env_id}`, {report.policy_parameters} parameters",
        f"- search from the analytical settings: maxiter {b.maxiter}, popsize {b.popsize}, "
        f"polish_evals {b.polish_evals}, seed {b.seed}",
        "- regret vs search = (r_search - r) / |r_search|; constraints kept = no saturation, "
        "speed <= v_r, contour error <= rho, plannable",
        *(f"- note: {n}" for n in report.notes),
        "",
        "## Summary",
        "",
        summary_table(report),
        "",
        "## Per task (L = learned, A = analytic, S = search)",
        "",
        task_table(report),
        "",
        "Figures: `vt_learned_vs_analytic.png`, `regret.png`, `speed_profile.png`.",
        "",
    ]
    return "\n".join(parts)


COLORS = {"learned": "tab:blue", "analytic": "tab:green", "search": "tab:purple"}


def fig_vt(report: Report) -> bytes:
    """Scatter of per-corner v_t (m/s), learned against analytic, with y = x and +-10 % (PNG)."""
    from matplotlib.ticker import NullFormatter

    # pyplot through mk3s_gym.plots: importing that module first selects the Agg backend
    from mk3s_gym.plots import _png, plt  # _png: the package's figure style (dpi)

    a = np.array([v for r in report.tasks for v in r.analytic.corner_velocity_mps])
    lv = np.array([v for r in report.tasks for v in r.learned.corner_velocity_mps])
    kept = np.array([r.learned.constraints_kept for r in report.tasks for _ in r.analytic.corner_velocity_mps])
    fig, ax = plt.subplots(figsize=(5.2, 4.8))
    if a.size:
        lo, hi = float(min(a.min(), lv.min())) * 0.8, float(max(a.max(), lv.max())) * 1.25
        x = np.geomspace(lo, hi, 2)
        ax.plot(x, x, "k-", lw=0.8, label="y = x")
        ax.plot(x, (1 + VT_BAND) * x, "k:", lw=0.7, label=f"+-{100 * VT_BAND:.0f} %")
        ax.plot(x, (1 - VT_BAND) * x, "k:", lw=0.7)
        for ok, lab, mk in ((True, "learned run kept constraints", "o"), (False, "learned run broke one", "x")):
            sel = kept == ok
            if sel.any():
                ax.scatter(a[sel], lv[sel], s=12, marker=mk, color=COLORS["learned"] if ok else "tab:red", label=lab)
        ax.set_xscale("log")
        ax.set_yscale("log")
        for axis in (ax.xaxis, ax.yaxis):  # labelled minor ticks of a narrow log range overlap
            axis.set_minor_formatter(NullFormatter())
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
    ax.set_xlabel("analytic $v_t$ (m/s)")
    ax.set_ylabel("learned $v_t$ (m/s)")
    ax.set_title(f"corner velocities, {a.size} corners of {len(report.tasks)} task(s)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return _png(fig)


def fig_regret(report: Report) -> bytes:
    """Empirical distribution of the regret vs search, learned and analytic (PNG).

    Symmetric-log x axis: regrets range from ~1e-4 (near-optimal) to > 10
    (a broken constraint costs about 20 reward units), and can be negative.
    """
    from mk3s_gym.plots import _png, plt

    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for name, vals in (
        ("learned", [r.regret_learned for r in report.tasks]),
        ("analytic", [r.regret_analytic for r in report.tasks]),
    ):
        x = np.sort(np.asarray(vals))
        # start the staircase at 0: the fraction of tasks with a regret below the smallest one
        x = np.concatenate((x[:1], x))
        y = np.arange(x.size) / (x.size - 1)
        ax.step(x, y, where="post", color=COLORS[name], label=f"{name} (median {np.median(x):.3g})")
    ax.set_xscale("symlog", linthresh=1e-3)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("regret vs search, (r_search - r) / |r_search|")
    ax.set_ylabel("fraction of tasks")
    ax.set_title(f"regret distribution over {len(report.tasks)} task(s)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return _png(fig)


def median_task(report: Report) -> TaskRecord:
    """The task with the median learned regret (the lower middle one for an even count)."""
    order = sorted(range(len(report.tasks)), key=lambda i: (report.tasks[i].regret_learned, i))
    return report.tasks[order[(len(order) - 1) // 2]]


def fig_speed_profile(report: Report) -> bytes:
    """End-effector speed (m/s) against time (s) on the median-regret task, three settings (PNG).

    Re-executes the three settings (deterministic, ~10 ms each): the report
    keeps no time series.
    """
    from mk3s_gym.plots import _png, plt

    rec = median_task(report)
    task = task_of(rec.seed)
    geometry = path_geometry(task.planner_input())
    scales = reward_scales(task, geometry=geometry)
    fig, ax = plt.subplots(figsize=(7.0, 4.4))
    for name in METHODS:
        m = rec.method(name)
        run = execute(task, m.settings, geometry=geometry, scales=scales).run
        ax.plot(
            run.t,
            np.linalg.norm(run.v, axis=1),
            color=COLORS[name],
            lw=1.0,
            label=f"{name}: reward {m.reward:.4f}, cycle {_f(m.cycle_time_s, '.3f')} s",
        )
    ax.axhline(task.rated_velocity, color="gray", ls=":", lw=0.8, label="$v_r$")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("end-effector speed |v| (m/s)")
    what = "the chapter's task" if rec.seed is None else f"task {rec.key}"
    ax.set_title(f"{what} (median learned regret, {rec.regret_learned:.3g})", fontsize=9)
    # below the axes: the speed profiles fill the whole plot area
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    fig.tight_layout()
    return _png(fig)


REPORT_FILES = ("report.json", "report.md", "vt_learned_vs_analytic.png", "regret.png", "speed_profile.png")


def write_report(report: Report, out_dir: str | Path) -> list[Path]:
    """Write :data:`REPORT_FILES` to ``out_dir``; each file whole or not at all.

    report.json holds: ``format``, ``env_id``, ``episodes``, ``task_seeds``,
    ``budget``, ``reward_params``, ``policy`` (source, env_id, max_corners,
    parameters, meta), ``versions``, ``units``, ``notes``, ``summary``,
    ``tasks`` (one :meth:`TaskRecord.to_dict` each) and ``reference`` (task key
    -> :meth:`Reference.to_dict`, the input of ``--reference``).  Every
    wall-time measurement is under a key named ``timing``.

    Returns
    -------
    list of Path
        The files written.
    """
    out = Path(out_dir)
    # Everything is rendered before the first file is written: a failure leaves no partial set.
    files = {
        "report.json": (json.dumps(report.to_dict(), indent=2, allow_nan=False) + "\n").encode(),
        "report.md": report_markdown(report).encode(),
        "vt_learned_vs_analytic.png": fig_vt(report),
        "regret.png": fig_regret(report),
        "speed_profile.png": fig_speed_profile(report),
    }
    for name, data in files.items():
        atomic_write_bytes(out / name, data)  # temporary file in out/, then os.replace
    return [out / name for name in files]


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line: ``<prog>: error: <message>``."""

    def error(self, message: str) -> Any:  # type: ignore[override]
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``mk3s evaluate`` to ``parser``."""
    d = SearchBudget()
    pos, nonneg = _int_at_least(1), _int_at_least(0)
    parser.add_argument(
        "--model",
        metavar="PATH",
        default=None,
        help=f"policy: .npz from mk3s train, or an SB3 .zip (default: the shipped {SHIPPED_POLICY})",
    )
    parser.add_argument(
        "--env",
        metavar="ID",
        default=RANDOM_ENV,
        choices=ENV_IDS,
        help=f"env whose held-out tasks are scored: {', '.join(ENV_IDS)} (default: %(default)s)",
    )
    parser.add_argument(
        "--episodes",
        type=pos,
        default=200,
        metavar="N",
        help=f"held-out tasks, RandomPath seeds {TEST_TASK_SEED}.. (ChapterPath has one) (default: %(default)s)",
    )
    parser.add_argument("--out", default="out/evaluate", metavar="DIR", help="output directory (default: %(default)s)")
    parser.add_argument(
        "--workers",
        type=pos,
        default=1,
        metavar="N",
        help="processes for the analytical + search part (default: %(default)s)",
    )
    parser.add_argument(
        "--search-generations",
        type=pos,
        default=d.maxiter,
        metavar="N",
        help="search: differential-evolution generations (default: %(default)s)",
    )
    parser.add_argument(
        "--search-popsize",
        type=pos,
        default=d.popsize,
        metavar="N",
        help="search: population per dimension (default: %(default)s)",
    )
    parser.add_argument(
        "--search-polish",
        type=nonneg,
        default=d.polish_evals,
        metavar="N",
        help="search: compass-search evaluations after it (default: %(default)s)",
    )
    parser.add_argument(
        "--seed", type=nonneg, default=d.seed, metavar="N", help="search: random seed (default: %(default)s)"
    )
    parser.add_argument(
        "--reference",
        metavar="REPORT.json",
        default=None,
        help="reuse the analytical + search results of a previous report where task and budget match",
    )


class _PlainBar:
    """The two methods of tqdm that ``run`` uses, drawn as a plain text bar on stderr."""

    def __init__(self, total: int, desc: str) -> None:
        self.total, self.desc, self.n = total, desc, 0

    def update(self, k: int) -> None:
        self.n += k
        w = 30 * self.n // max(self.total, 1)
        sys.stderr.write(f"\r{self.desc}: [{'#' * w}{'.' * (30 - w)}] {self.n}/{self.total} tasks")
        sys.stderr.flush()

    def close(self) -> None:
        sys.stderr.write("\n")


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``mk3s evaluate`` (one-line usage errors, exit code 2)."""
    p = _Parser(
        prog="mk3s evaluate",
        description="Score a tuning policy on held-out tasks against the analytical settings and a search "
        "from them: per task v_t (m/s), poles (1/s), reward, cycle time (s), max contour error (m), "
        "saturation, constraints and regret vs search.  Writes report.json, report.md and three PNGs.",
    )
    add_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``mk3s evaluate`` with parsed ``args``; 0 on success, 2 on bad input (one line on stderr)."""
    prog = "mk3s evaluate"
    try:
        policy = load_policy(args.model)
        reference = None if args.reference is None else load_reference(args.reference)
        budget = SearchBudget(
            maxiter=args.search_generations,
            popsize=args.search_popsize,
            seed=args.seed,
            polish_evals=args.search_polish,
        )
        if args.env not in ENV_IDS:
            raise ValueError(f"env id {args.env!r} is not one of {', '.join(ENV_IDS)}")
        n = 1 if args.env == CHAPTER_ENV else args.episodes
        try:
            from tqdm import tqdm
        except ImportError:  # the core install (no rl extra) has no tqdm: a plain bar instead
            bar: Any = _PlainBar(n, prog)
        else:
            bar = tqdm(total=n, desc=prog, unit="task", file=sys.stderr, dynamic_ncols=True)
        t0 = time.perf_counter()
        try:
            report = evaluate(
                policy,
                args.env,
                args.episodes,
                budget,
                args.workers,
                reference,
                progress=lambda done, _total: bar.update(done - bar.n),
            )
        finally:
            bar.close()
        src = str(SHIPPED_POLICY if args.model is None else args.model)
        report = replace(report, policy_source=src)
        written = write_report(report, args.out)
    except ValueError as exc:  # bad model or reference file, a task the policy cannot take
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    for note in report.notes:
        print(f"note: {note}", file=sys.stderr)
    print(summary_table(report))
    print(
        f"\n{report.summary.tasks} task(s) in {time.perf_counter() - t0:.1f} s; "
        f"wrote {len(written)} files to {args.out}/"
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``mk3s evaluate`` as a program: parse ``argv`` and :func:`run`."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2, already reported in one line)
        return exc.code if isinstance(exc.code, int) else 0
    return run(args)


if __name__ == "__main__":
    raise SystemExit(main())
