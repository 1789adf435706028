"""The records of ``mk3s evaluate``: typed results per method and task, the summary, the report.

Small frozen dataclasses, each with ``to_dict`` (plain JSON data, units in the
key names, an unsettled cycle time as None) and, for the parts a later run
reads back from report.json (the cacheable analytical and search results),
``from_dict``.

The four methods (:data:`METHODS`): ``learned`` (the policy's proposal as it
is), ``verified`` (that proposal through :func:`mk3s_gym.verify.verify_settings`,
what ``mk3s tune --method policy`` writes), ``analytic`` and ``search``.
Nothing here runs a task: :mod:`mk3s_gym.agents.evaluation` fills them,
:mod:`mk3s_gym.agents.report` renders them.
"""

from __future__ import annotations

import hashlib
import json
import math
import platform
import statistics
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import mk3s_gym
from mk3s_gym.compensator import Poles
from mk3s_gym.config import Task
from mk3s_gym.core import Settings
from mk3s_gym.envs import Outcome, RewardParams
from mk3s_gym.search import SearchBudget

#: Identifies the layout of report.json (bump on an incompatible change).  2: the ``verified``
#: method and ``verification`` records, ``env_id`` and ``task_digest`` in each reference entry.
REPORT_FORMAT = "mk3s-evaluate-2"
#: Earlier layouts whose ``reference`` section :func:`load_reference` still reads (their
#: analytical and search results have the same fields; the entries lack env id and digest).
READABLE_REFERENCE_FORMATS = ("mk3s-evaluate-1", REPORT_FORMAT)
METHODS = ("learned", "verified", "analytic", "search")


def task_digest(task: Task) -> str:
    """A short fingerprint of a task (its resolved task-file data): a cached reference is reused
    only for the very task it was computed on, even if a task distribution changed since."""
    text = json.dumps(task.to_dict(), sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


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
    env_id : str
        The env id whose task it is (keys repeat across ids: every ChapterPath is ``"chapter"``).
    task_digest : str or None
        :func:`task_digest` of the task; None in an entry read from a format-1 report.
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
    env_id: str
    task_digest: str | None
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
            "env_id": self.env_id,
            "task_digest": self.task_digest,
            "budget": asdict(self.budget),
            "analytic": self.analytic.to_dict(),
            "search": self.search.to_dict(),
            "analytic_feasible": self.analytic_feasible,
            "search_evaluations": self.search_evaluations,
            "timing": {"analytic_s": self.analytic_s, "search_s": self.search_s},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Reference:
        digest = d.get("task_digest")
        return cls(
            key=str(d["key"]),
            env_id=str(d["env_id"]),
            task_digest=None if digest is None else str(digest),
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
class Verification:
    """What :func:`mk3s_gym.verify.verify_settings` did with the policy's proposal on one task.

    Attributes
    ----------
    verified : bool
        :attr:`mk3s_gym.verify.Verified.verified`: the chosen run keeps (5)-(7) and the task
        has planning headroom (``mk3s tune``'s exit code 0).
    simulations : int
        Simulations run, the proposal's included (1, or 4 after a back-off).
    step : str
        Which candidate won: "proposed", "back-off w=0.33", ... or "analytical".
    weight : float
        Its w: 0 for the proposal, 1 for the analytical settings.
    proposal_broken : tuple of str
        The constraints the proposal broke ("acceleration", "velocity", "tolerance"); empty
        when it kept them.
    ms : float
        Wall time (ms) of observation, network, decoding and verification on a fresh copy of
        the task (its geometry and headroom recomputed, as ``mk3s tune`` pays them): the
        median of ``repeats`` runs.
    repeats : int
        Runs timed: :data:`mk3s_gym.agents.evaluation.VERIFY_REPEATS`, or 1 when the first
        took longer than :data:`mk3s_gym.agents.evaluation.VERIFY_REPEAT_BELOW_MS`.
    """

    verified: bool
    simulations: int
    step: str
    weight: float
    proposal_broken: tuple[str, ...]
    ms: float
    repeats: int

    @property
    def backed_off(self) -> bool:
        """The proposal broke a constraint, so the back-off candidates were simulated."""
        return bool(self.proposal_broken)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON data without the timing (:meth:`TaskRecord.to_dict` puts that under ``timing``)."""
        return {
            "verified": self.verified,
            "simulations": self.simulations,
            "step": self.step,
            "weight": self.weight,
            "proposal_broken": list(self.proposal_broken),
            "backed_off": self.backed_off,
        }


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
        The policy's proposal, executed as it is.
    verified : MethodResult
        The run :func:`mk3s_gym.verify.verify_settings` chose (the proposal, a back-off
        candidate or the analytical settings).
    verification : Verification
        How it was chosen, and what it cost.
    reference : Reference
        The analytical and search results.
    reference_cached : bool
        ``reference`` was reused from a previous report rather than computed.
    policy_ms : float
        Median wall time (ms) of one policy inference (observation, forward
        pass, decoding) over :data:`mk3s_gym.agents.evaluation.INFERENCE_REPEATS` calls.
    """

    key: str
    seed: int | None
    n_corners: int
    learned: MethodResult
    verified: MethodResult
    verification: Verification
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
        return {"learned": self.learned, "verified": self.verified, "analytic": self.analytic, "search": self.search}[
            name
        ]

    @property
    def regret_learned(self) -> float:
        return regret(self.search.reward, self.learned.reward)

    @property
    def regret_verified(self) -> float:
        return regret(self.search.reward, self.verified.reward)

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
            "verification": self.verification.to_dict(),
            "analytic_feasible": self.reference.analytic_feasible,
            "search_evaluations": self.reference.search_evaluations,
            "regret_vs_search": {
                "learned": self.regret_learned,
                "verified": self.regret_verified,
                "analytic": self.regret_analytic,
            },
            "vt_ratio_learned_over_analytic": list(self.vt_ratio),
            "reference_cached": self.reference_cached,
            "timing": {
                "policy_ms": self.policy_ms,
                "verified_ms": self.verification.ms,
                "verified_repeats": self.verification.repeats,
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
        ``learned``, ``verified`` and ``analytic``: ``median``, ``p90`` and ``max`` of the regret vs search.
    median_reward : dict of str to float
    median_cycle_time_s : dict of str to float
        (inf when at least half the runs never settled.)
    median_max_contour_error_m : dict of str to float
    mean_saturated_fraction : dict of str to float
    vt_ratio : dict of str to float
        Learned / analytic v_t over all corners of all tasks: ``median``,
        ``p10``, ``p90``, ``min``, ``max``.
    verification : dict of str to float
        ``backed_off_tasks`` and ``backed_off_pct`` (the proposal broke a constraint, so
        verification backed off), ``not_kept_tasks`` (the verified run still broke one: every
        candidate did), ``verified_pct`` (:attr:`Verification.verified`: kept and planning
        headroom), ``simulations_mean`` and ``simulations_max``.
    policy_ms_median : float
        Median over tasks of the per-task median inference time (ms).
    verified_ms_median, verified_ms_max : float
        Median and largest per-task time (ms) of observation, network and verification
        (:attr:`Verification.ms`).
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
    verification: dict[str, float]
    policy_ms_median: float
    verified_ms_median: float
    verified_ms_max: float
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
        ver = [r.verification for r in records]
        backed = sum(v.backed_off for v in ver)
        return cls(
            tasks=len(records),
            constraints_kept_pct=per(lambda m: 100.0 * m.constraints_kept, statistics.fmean),
            regret={
                "learned": stats([r.regret_learned for r in records]),
                "verified": stats([r.regret_verified for r in records]),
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
            verification={
                "backed_off_tasks": backed,
                "backed_off_pct": 100.0 * backed / len(records),
                "not_kept_tasks": sum(not r.verified.constraints_kept for r in records),
                "verified_pct": 100.0 * statistics.fmean(v.verified for v in ver),
                "simulations_mean": statistics.fmean(v.simulations for v in ver),
                "simulations_max": max(v.simulations for v in ver),
            },
            policy_ms_median=float(statistics.median(r.policy_ms for r in records)),
            verified_ms_median=float(statistics.median(v.ms for v in ver)),
            verified_ms_max=float(max(v.ms for v in ver)),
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
            "verification": dict(self.verification),
            "cached_tasks": self.cached_tasks,
            "timing": {
                "policy_ms_median": self.policy_ms_median,
                "verified_ms_median": self.verified_ms_median,
                "verified_ms_max": self.verified_ms_max,
                "analytic_s_median": self.analytic_s_median,
                "search_s_median": self.search_s_median,
            },
        }


@dataclass(frozen=True)
class Report:
    """The result of :func:`mk3s_gym.agents.evaluation.evaluate`.

    Attributes
    ----------
    env_id : str
    episodes : int
        As requested (ChapterPath evaluates its one task whatever this is; see ``notes``).
    budget : SearchBudget
    policy_env_id : str
        The env the policy was trained on.
    policy_max_corners : int or None
        The most corners the policy takes (None: any count).
    policy_parameters : int
    policy_meta : dict
        How the policy was trained (its ``meta``).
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
    policy_max_corners: int | None
    policy_parameters: int
    policy_meta: dict[str, Any]
    tasks: tuple[TaskRecord, ...]
    summary: Summary
    notes: tuple[str, ...] = ()
    policy_source: str | None = None
    reward_params: RewardParams = field(default_factory=RewardParams)

    def to_dict(self) -> dict[str, Any]:
        """The report.json document (see :func:`mk3s_gym.agents.report.write_report`)."""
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
                "verified_ms": "ms",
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


#: The ``--reference`` value that reads the env's packaged records (:func:`load_reference`).
PACKAGED_REFERENCE = "packaged"


def load_reference(path: str | Path, env_id: str | None = None) -> dict[str, Any]:
    """The ``reference`` section (task key -> :meth:`Reference.to_dict`) of a previous report.json,
    of a reference file of :mod:`mk3s_gym.reference`, or, for ``path`` = :data:`PACKAGED_REFERENCE`,
    the one packaged for ``env_id`` (:func:`mk3s_gym.reference.packaged_reference`).

    A format-1 report's entries (before the verified method) are read too: they get the
    report's ``env_id`` and no task digest, so they match on env id, key, budget and corner count.

    Raises
    ------
    ValueError
        Naming the file if it cannot be read or has no reference section; for
        ``"packaged"`` without an env id or for an id that has no packaged records.
    """
    if str(path) == PACKAGED_REFERENCE:  # a file of that name: pass ./packaged
        if env_id is None:
            raise ValueError(f"reference {PACKAGED_REFERENCE!r} needs the env id")
        from mk3s_gym.reference import packaged_reference

        section = packaged_reference(env_id)
        if not section:
            raise ValueError(f"{env_id} has no packaged mk3s evaluate records")
        return section
    from mk3s_gym.reference import REFERENCE_FORMAT

    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read reference report {str(p)!r}: {exc}") from None
    if (
        not isinstance(doc, dict)
        or doc.get("format") not in (*READABLE_REFERENCE_FORMATS, REFERENCE_FORMAT)
        or not isinstance(doc.get("reference"), dict)
    ):
        raise ValueError(
            f"{p}: not a report.json of mk3s evaluate (format {REPORT_FORMAT}) or a reference file "
            f"(format {REFERENCE_FORMAT})"
        )
    env_id = doc.get("env_id")
    return {
        k: ({"env_id": env_id, **v} if isinstance(v, dict) and "env_id" not in v else v)
        for k, v in doc["reference"].items()
    }
