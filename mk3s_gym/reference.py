"""Reference scores of the registered envs, packaged with the library (as D4RL's are).

For each env id there is one JSON file in ``mk3s_gym/references/`` holding, per test task,
the env's reward for three policies:

``random``
    The mean reward of :data:`RANDOM_ACTIONS` actions drawn uniformly from the action space
    ``[-1, 1]^(K + 3)``: action ``j`` on test task ``i`` is row ``j`` of
    ``np.random.default_rng([RANDOM_SEED, i]).uniform(-1, 1, (RANDOM_ACTIONS, K + 3))``,
    cast to float32.  An action for which ``env.step`` raises ValueError (a few on RandomPath-v1:
    corner speeds the planner cannot join even when lowered) has no reward: it is left out of the
    mean and counted (``refused``).
``analytic``
    The analytical settings (:func:`mk3s_gym.analytic.analytic_settings`).
``search``
    The settings of the search tuner (:mod:`mk3s_gym.search`) with the budget ``mk3s evaluate``
    uses (:class:`~mk3s_gym.search.SearchBudget` defaults), started from the analytical ones.

Every reward is the env's own: the settings are encoded as the float32 action an agent would
send (:func:`~mk3s_gym.core.codec.plannable_action`: :func:`~mk3s_gym.core.codec.encode_settings`,
with a corner speed that rounding tipped over a short line's limit nudged back below it; a
setting outside the action's range is clipped to it, and the file says so), and the reward is
what ``env.step`` returns for it on the task ``env.reset`` set.  That is not quite the float64
pipeline's reward (:func:`mk3s_gym.envs.execute`, used by ``mk3s evaluate``): the float32 action
rounds the settings by about 2e-7 relative, a v1 env scales its penalties with its own action
range, and a setting that sits on a constraint's boundary (a joint at its limit) can cross it.
The test tasks are those of ``mk3s evaluate``: RandomPath task seeds
``TEST_TASK_SEED + i`` (:data:`mk3s_gym.tasks.TEST_TASK_SEED`), a ChapterPath id's one task.

Reading (:func:`reference_scores`, :func:`normalized_score`, :func:`reward_threshold`) costs a
JSON parse per id, once (cached), and imports nothing heavy.  The files are made by this
module's command line::

    python -m mk3s_gym.references --env mk3s_gym/RandomPath-v0 --tasks 50
    python -m mk3s_gym.references --env mk3s_gym/RandomPath-v1 --tasks 20 \\
        --from-report docs/policy_eval_v1/report.json

Where the search settings come from is a :class:`SettingsSource`: :class:`EvaluateSearch` runs
the search of ``mk3s evaluate``, :class:`ReportSettings` reuses a previous report's results
where they are still valid.  Whatever the source, the rewards are scored with the env, so an env
whose reward is not the nominal one (a worst case over servo models, say) is scored by its own
reward; a source that searches that reward can be plugged in without changing the scoring.
Each file also holds ``mk3s evaluate``'s cacheable records of the same tasks (its ``reference``
section), read by ``mk3s evaluate --reference packaged``.
"""

from __future__ import annotations

import argparse
import copy
import functools
import importlib.resources
import json
import math
import subprocess
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:  # imported where used: reading the scores needs none of them
    from .config import Task
    from .core.settings import Settings
    from .search import SearchBudget

__all__ = [
    "RANDOM_ACTIONS", "RANDOM_SEED", "REFERENCE_FORMAT", "EvaluateSearch", "ReferenceScores", "ReportSettings",
    "SettingsSource", "SourcedSettings", "TaskScores", "generate", "held_out_tasks", "main", "normalized_score",
    "packaged_ids", "packaged_reference", "reference_file", "reference_scores", "reward_threshold", "score_task",
    "write_reference",
]  # fmt: skip

#: Identifies the layout of a reference file (bump on an incompatible change).
REFERENCE_FORMAT = "mk3s-reference-1"
#: Uniform random actions per test task whose mean reward is the random policy's score.
RANDOM_ACTIONS = 100
#: Seed of the random actions (with the task's index: ``default_rng([RANDOM_SEED, i])``).
RANDOM_SEED = 0
#: Default number of RandomPath test tasks of the generator.
DEFAULT_TASKS = 50
#: The package directory of the reference files.
REFERENCES_PACKAGE = "mk3s_gym.references"
#: Task key of a ChapterPath id's one task (``mk3s evaluate``'s key, so that its records match).
CHAPTER_KEY = "chapter"
EXIT_USAGE = 2
EXIT_FAILED = 1


def _mean(x: Sequence[float]) -> float:
    """The mean, correctly rounded (fsum): the same value from a tuple, a list or an array."""
    return math.fsum(x) / len(x)


def reference_file(env_id: str) -> str:
    """The file name of ``env_id``'s reference scores: ``RandomPath-v1.json`` for
    ``mk3s_gym/RandomPath-v1`` (another namespace: ``ns__Name-v0.json``)."""
    return env_id.removeprefix("mk3s_gym/").replace("/", "__") + ".json"


def _package_dir() -> Path:
    """Where the reference files are written by default (the installed package directory)."""
    return Path(__file__).resolve().parent / "references"


@dataclass(frozen=True)
class ReferenceScores:
    """The packaged reference scores of one env id.

    Attributes
    ----------
    env_id : str
    task_seeds : tuple of (int or None)
        The test tasks, in order: RandomPath seeds ``TEST_TASK_SEED + i``; ``(None,)`` for a
        ChapterPath id.
    random, analytic, search : tuple of float
        Per task the env's reward (dimensionless) of the random policy (mean over
        ``random_actions`` actions), of the analytical settings and of the search's settings.
    random_actions : int
        Uniform random actions averaged per task.
    random_seed : int
        Their seed (module docstring).
    search_budget : mapping of str to int
        The search's :class:`~mk3s_gym.search.SearchBudget` (``maxiter``, ``popsize``, ``seed``,
        ``polish_evals``).
    search_source : str
        Where the search settings came from.
    version : str
        mk3s_gym's version the scores were made with.
    date : str
        When (UTC, ISO 8601).
    commit : str
        The git commit of the code (``"unknown"`` outside a git checkout).
    dirty : tuple of str
        Tracked files of the package that differed from ``commit`` then (empty: none).
    """

    env_id: str
    task_seeds: tuple[int | None, ...]
    random: tuple[float, ...]
    analytic: tuple[float, ...]
    search: tuple[float, ...]
    random_actions: int
    random_seed: int
    search_budget: Mapping[str, int] = field(hash=False)
    search_source: str
    version: str
    date: str
    commit: str
    dirty: tuple[str, ...] = ()

    @property
    def tasks(self) -> int:
        """The number of test tasks."""
        return len(self.task_seeds)

    @property
    def random_mean(self) -> float:
        """Mean over the test tasks of :attr:`random`."""
        return _mean(self.random)

    @property
    def analytic_mean(self) -> float:
        """Mean over the test tasks of :attr:`analytic`."""
        return _mean(self.analytic)

    @property
    def search_mean(self) -> float:
        """Mean over the test tasks of :attr:`search`."""
        return _mean(self.search)

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> ReferenceScores:
        """The scores of a reference document (the JSON of :func:`generate`).

        Raises ValueError for another format, or means or counts that do not agree with the
        per-task entries (a file edited by hand).
        """
        if not isinstance(doc, Mapping) or doc.get("format") != REFERENCE_FORMAT:
            raise ValueError(f"not a reference document of format {REFERENCE_FORMAT}")
        try:
            entries = doc["entries"]
            made = doc["created"]
            scores = cls(
                env_id=str(doc["env_id"]),
                task_seeds=tuple(None if e["task_seed"] is None else int(e["task_seed"]) for e in entries),
                random=tuple(float(e["random"]["reward"]) for e in entries),
                analytic=tuple(float(e["analytic"]["reward"]) for e in entries),
                search=tuple(float(e["search"]["reward"]) for e in entries),
                random_actions=int(doc["random"]["actions_per_task"]),
                random_seed=int(doc["random"]["seed"]),
                search_budget=MappingProxyType({str(k): int(v) for k, v in doc["search"]["budget"].items()}),
                search_source=str(doc["search"]["source"]),
                version=str(made["mk3s_gym"]),
                date=str(made["date"]),
                commit=str(made["commit"]),
                dirty=tuple(str(p) for p in made.get("dirty", ())),
            )
            means = doc["means"]
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"malformed reference document: {exc!r}") from None
        if not entries or int(doc["tasks"]) != len(entries):
            raise ValueError(f"reference document of {scores.env_id}: {doc['tasks']} tasks, {len(entries)} entries")
        for name in ("random", "analytic", "search"):
            if float(means[name]) != getattr(scores, f"{name}_mean"):
                raise ValueError(f"reference document of {scores.env_id}: its {name} mean is not its entries' mean")
        return scores


def _check_id(env_id: object) -> str:
    if not isinstance(env_id, str):
        raise ValueError(f"env id {env_id!r} must be a string")
    return env_id


@functools.cache
def _document_text(env_id: str) -> str:
    resource = importlib.resources.files(REFERENCES_PACKAGE).joinpath(reference_file(env_id))
    try:
        return resource.read_text(encoding="utf-8")
    except (FileNotFoundError, IsADirectoryError):
        # the files' names, not their contents: a missing id costs no parse of the others
        have = ", ".join(sorted(n.removesuffix(".json") for n in _packaged_files() if n.endswith(".json"))) or "none"
        raise ValueError(
            f"no packaged reference scores for env id {env_id!r} (packaged: {have}); make them with "
            f"python -m mk3s_gym.references --env {env_id}"
        ) from None


def _document(env_id: str) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(_document_text(_check_id(env_id)))
    if doc.get("env_id") != env_id:
        raise ValueError(f"{reference_file(env_id)} holds the scores of {doc.get('env_id')!r}, not {env_id!r}")
    return doc


def packaged_ids() -> tuple[str, ...]:
    """The env ids that have packaged reference scores, sorted."""
    ids = []
    for res in importlib.resources.files(REFERENCES_PACKAGE).iterdir():
        if res.name.endswith(".json"):
            try:
                ids.append(str(json.loads(res.read_text(encoding="utf-8"))["env_id"]))
            except (ValueError, KeyError, TypeError):
                continue  # not a reference file
    return tuple(sorted(ids))


def reference_scores(env_id: str) -> ReferenceScores:
    """The packaged reference scores of ``env_id`` (read once, then cached).

    Parameters
    ----------
    env_id : str
        A registered env id, e.g. ``"mk3s_gym/RandomPath-v1"``.

    Returns
    -------
    ReferenceScores

    Raises
    ------
    ValueError
        For an id without packaged scores, or a malformed file.
    """
    return _scores(_check_id(env_id))


@functools.cache
def _scores(env_id: str) -> ReferenceScores:
    return ReferenceScores.from_dict(_document(env_id))


def normalized_score(env_id: str, returns: ArrayLike) -> float:
    """The D4RL-style normalized score of ``returns`` on ``env_id``.

    ``100 (mean(returns) - random) / (search - random)``, with ``random`` and ``search`` the
    means over the test tasks of :func:`reference_scores`: 0 is the random policy's score and
    100 the search tuner's.  The references are means over the test tasks, so the score compares
    like with like when ``returns`` are a policy's rewards on those tasks (or on many tasks of
    the same distribution).

    Parameters
    ----------
    env_id : str
    returns : float or array_like
        Episode returns (dimensionless; one step per episode, so the step rewards); any shape,
        at least one, all finite.

    Returns
    -------
    float

    Raises
    ------
    ValueError
        For an id without packaged scores, no returns, or a return that is not a finite number.
    """
    ref = reference_scores(env_id)
    try:
        r = np.asarray(returns, dtype=float).ravel()
    except (TypeError, ValueError):
        raise ValueError(f"returns {returns!r} are not numbers") from None
    if r.size == 0:
        raise ValueError("no returns to normalize")
    if not np.all(np.isfinite(r)):
        raise ValueError(f"returns must be finite; got {r[~np.isfinite(r)][0]!r}")
    lo, hi = ref.random_mean, ref.search_mean
    return 100.0 * (_mean(r.tolist()) - lo) / (hi - lo)


def reward_threshold(env_id: str, *, required: bool = True) -> float | None:
    """The ``reward_threshold`` to register ``env_id`` with: the analytical settings' mean reward
    over the test tasks.

    gymnasium reads the threshold as the mean return at which the task is solved.  The analytical
    settings are what the closed-form tuner derives from the task in milliseconds, without a
    simulation: a policy below them on average does worse than the tuner it would replace.  The
    search's mean (normalized score 100) would not do: the search maximises each task's reward,
    so a policy matches it on average only where it matches it on every task.

    Parameters
    ----------
    env_id : str
    required : bool, optional
        False: None for an id without packaged scores (e.g. while its file is being made)
        rather than ValueError.

    Returns
    -------
    float or None
    """
    try:
        return reference_scores(env_id).analytic_mean
    except ValueError:
        if required or (isinstance(env_id, str) and reference_file(env_id) in _packaged_files()):
            raise  # a missing file may be None; a broken one is an error either way
        return None


def _packaged_files() -> set[str]:
    return {r.name for r in importlib.resources.files(REFERENCES_PACKAGE).iterdir()}


def packaged_reference(env_id: str) -> dict[str, Any]:
    """``mk3s evaluate``'s records of ``env_id``'s test tasks (task key -> entry), as a report.json's
    ``reference`` section holds them: the input of ``mk3s evaluate --reference packaged``.

    A fresh copy on every call.  Raises ValueError for an id without packaged scores.
    """
    section = _document(env_id).get("reference") or {}
    return copy.deepcopy(dict(section))


# --------------------------------------------------------------------------- making the files


@dataclass(frozen=True)
class SourcedSettings:
    """The analytical and search settings of one task, from a :class:`SettingsSource`.

    Attributes
    ----------
    analytic, search : Settings
        v_t (m/s) and poles (1/s).
    origin : str
        Where the search settings came from (``"search"``, ``"report"``, ...).
    record : dict or None
        ``mk3s evaluate``'s reference entry of the task (:meth:`Reference.to_dict`), if the
        source has one: packaged for ``mk3s evaluate --reference packaged``.
    seconds : float
        Wall time (s) the search took when it was run.
    """

    analytic: Settings
    search: Settings
    origin: str
    record: dict[str, Any] | None = None
    seconds: float = 0.0


class SettingsSource(Protocol):
    """Where the generator gets a task's analytical and search settings (picklable, to run in workers)."""

    @property
    def description(self) -> str:
        """One line for the reference file: what the settings are."""
        ...

    @property
    def budget(self) -> SearchBudget:
        """The search budget recorded in the file."""
        ...

    def __call__(self, env_id: str, key: str, task: Task) -> SourcedSettings:
        """The settings of ``task`` (key: the RandomPath seed as a string, or ``"chapter"``)."""
        ...


def _default_budget() -> SearchBudget:
    from .search import SearchBudget

    return SearchBudget()


@dataclass(frozen=True)
class EvaluateSearch:
    """The search of ``mk3s evaluate``: :func:`mk3s_gym.agents.evaluation.reference_of`, i.e.
    :func:`mk3s_gym.search.search_settings` from the analytical settings with ``budget`` (default:
    :class:`~mk3s_gym.search.SearchBudget`'s, which ``mk3s evaluate`` uses) on the nominal reward."""

    budget: SearchBudget = field(default_factory=_default_budget)

    @property
    def description(self) -> str:
        return "mk3s evaluate's search (mk3s_gym.search.search_settings from the analytical settings)"

    def __call__(self, env_id: str, key: str, task: Task) -> SourcedSettings:
        from .agents.evaluation import reference_of

        ref = reference_of(env_id, key, task, self.budget)
        return SourcedSettings(ref.analytic.settings, ref.search.settings, "search", ref.to_dict(), ref.search_s)


@dataclass(frozen=True)
class ReportSettings:
    """A previous ``mk3s evaluate`` report's analytical and search settings, where they still hold;
    ``fallback`` for the other tasks.

    An entry is reused when ``mk3s evaluate`` would reuse it (env id, task key, task digest and
    budget match: :func:`mk3s_gym.agents.evaluation.cached_reference`) and, so that a report made
    with other code is not taken for this code's, the analytical settings derived now are the
    entry's and the float64 pipeline reproduces the entry's search reward within :attr:`rtol`.

    Attributes
    ----------
    entries : dict
        The report's ``reference`` section (:func:`mk3s_gym.agents.records.load_reference`).
    origin : str
        Where it was read from (recorded in the file).
    fallback : SettingsSource
    rtol : float
        Relative tolerance on the reproduced search reward.
    """

    entries: Mapping[str, Any]
    origin: str
    fallback: SettingsSource = field(default_factory=EvaluateSearch)
    rtol: float = 1e-9

    @property
    def budget(self) -> SearchBudget:
        return self.fallback.budget

    @property
    def description(self) -> str:
        return f"{self.fallback.description}; reused from {self.origin} where it still holds"

    def __call__(self, env_id: str, key: str, task: Task) -> SourcedSettings:
        from .agents.evaluation import cached_reference
        from .analytic import analytic_settings
        from .envs import execute

        ref = cached_reference(self.entries, env_id, key, task, self.budget)
        if ref is not None and analytic_settings(task)[0] == ref.analytic.settings:
            r = execute(task, ref.search.settings).reward
            if abs(r - ref.search.reward) <= self.rtol * abs(ref.search.reward):
                record = copy.deepcopy(dict(self.entries[key]))
                return SourcedSettings(ref.analytic.settings, ref.search.settings, "report", record, ref.search_s)
        return self.fallback(env_id, key, task)


@dataclass(frozen=True)
class TaskScores:
    """The reference scores of one test task.

    Attributes
    ----------
    key : str
        RandomPath seed as a string, or ``"chapter"``.
    task_seed : int or None
    index : int
        Position among the test tasks (seeds the random actions).
    n_corners : int
    task_digest : str
        :func:`mk3s_gym.agents.records.task_digest` of the task.
    random : dict
        ``reward`` (mean), ``min``, ``max`` and ``constraints_kept_pct`` over the random actions
        the env ran, and ``refused``: those for which ``env.step`` raised ValueError (not scored).
    analytic, search : dict
        ``reward`` (the env's), ``constraints_kept``, ``clipped`` (the settings lay outside the
        action range and were clipped into it), ``nudges`` (corner-speed nudges of
        :func:`~mk3s_gym.core.codec.plannable_action` that float32 rounding needed; 0 for most),
        ``settings`` (v_t m/s, poles 1/s).
    search_origin : str
    record : dict or None
        ``mk3s evaluate``'s reference entry.
    seconds : float
        Wall time (s) of this task: the search if it ran, plus the env steps.
    """

    key: str
    task_seed: int | None
    index: int
    n_corners: int
    task_digest: str
    random: dict[str, float]
    analytic: dict[str, Any]
    search: dict[str, Any]
    search_origin: str
    record: dict[str, Any] | None
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        """The task's entry in the reference file (without the record and the timing)."""
        return {
            "key": self.key,
            "task_seed": self.task_seed,
            "n_corners": self.n_corners,
            "task_digest": self.task_digest,
            "random": dict(self.random),
            "analytic": dict(self.analytic),
            "search": dict(self.search),
            "search_origin": self.search_origin,
        }


@dataclass(frozen=True)
class _Job:
    env_id: str
    key: str
    task_seed: int | None
    index: int
    source: SettingsSource
    random_actions: int


def _make_env(env_id: str) -> Any:
    import gymnasium

    with warnings.catch_warnings():  # gymnasium's "out of date" warning for a v0 id: chosen on purpose
        warnings.simplefilter("ignore", DeprecationWarning)
        return gymnasium.make(env_id)


def _is_random(env: Any, env_id: str) -> bool:
    """A RandomPath-like id (tasks by seed) rather than one fixed task."""
    return bool(getattr(env.unwrapped, "random_tasks", "ChapterPath" not in env_id))


def _kept(terms: Mapping[str, float]) -> bool:
    """Constraints (5)-(7) kept and plannable (:func:`mk3s_gym.agents.records.constraints_kept`)."""
    return all(terms.get(k, 0.0) == 0.0 for k in ("saturation", "overspeed", "tube", "unplannable"))


def in_range(settings: Settings, task: Any, k: int, scaling: Any) -> bool:
    """Whether ``settings`` lie inside the action's range (else they are clipped into it)."""
    from .core.codec import encode_settings

    try:
        encode_settings(settings, task, k, scaling)
    except ValueError:
        return False
    return True


def score_task(job: _Job) -> TaskScores:
    """Score the random actions and the source's settings on one test task with the env.

    Module level, so that a worker process can run it (:func:`mk3s_gym.fleet.run_map`).
    """
    from .agents.records import task_digest
    from .core.codec import encode_settings, plannable_action

    t0 = time.perf_counter()
    env = _make_env(job.env_id)
    options = None if job.task_seed is None else {"task_seed": job.task_seed}

    def step(action: np.ndarray) -> tuple[float, bool]:
        # Every step on a fresh episode of the task: one-step episodes, as an agent sees them.
        env.reset(options=options)
        _, r, _, _, info = env.step(action)
        return float(r), _kept(info["reward_terms"])

    try:
        env.reset(options=options)
        u = env.unwrapped
        task = u.task
        k = int(env.action_space.shape[0]) - 3
        sourced = job.source(job.env_id, job.key, task)

        def run(settings: Settings) -> dict[str, Any]:
            clipped = not in_range(settings, task, k, u.scaling)
            try:  # float32 rounding can tip a corner speed at a short line's limit over it
                a, nudges = plannable_action(settings, task, k, u.scaling, u.state.geometry, clip=clipped)
            except ValueError:  # they do not plan at all: the env scores them as sent
                a, nudges = encode_settings(settings, task, k, u.scaling, clip=clipped), 0
            r, kept = step(a)
            return {"reward": r, "constraints_kept": kept, "clipped": clipped, "nudges": nudges,
                    "settings": settings.to_dict()}  # fmt: skip

        analytic, search = run(sourced.analytic), run(sourced.search)
        rng = np.random.default_rng([RANDOM_SEED, job.index])
        actions = rng.uniform(-1.0, 1.0, (job.random_actions, k + 3)).astype(np.float32)
        runs, raised = [], 0
        for a in actions:
            try:
                runs.append(step(a))
            except ValueError:
                # The env refuses a few actions outright (RandomPath-v1: corner speeds that a short
                # line cannot join even lowered): no reward to average; counted, not scored.
                raised += 1
    finally:
        env.close()
    if not runs:
        raise ValueError(f"the env refused all {len(actions)} random actions")
    rewards = [r for r, _ in runs]
    random = {
        "reward": _mean(rewards),
        "min": min(rewards),
        "max": max(rewards),
        "constraints_kept_pct": 100.0 * sum(kept for _, kept in runs) / len(runs),
        "refused": raised,
    }
    return TaskScores(
        key=job.key,
        task_seed=job.task_seed,
        index=job.index,
        n_corners=len(task.corner_velocity),
        task_digest=task_digest(task),
        random=random,
        analytic=analytic,
        search=search,
        search_origin=sourced.origin,
        record=sourced.record,
        seconds=time.perf_counter() - t0,
    )


def _git(*args: str, cwd: Path | None = None) -> str | None:
    """git's output (None if git or the checkout is missing)."""
    try:
        res = subprocess.run(
            ["git", *args], cwd=cwd or Path(__file__).resolve().parent, capture_output=True, text=True, timeout=30
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return res.stdout if res.returncode == 0 else None


def _provenance() -> dict[str, Any]:
    """Version, date, commit and the tracked files of the code that differ from it."""
    import gymnasium
    import scipy

    from . import __version__

    root = (_git("rev-parse", "--show-toplevel") or "").strip()
    commit, dirty = "unknown", []
    if root:
        commit = (_git("rev-parse", "HEAD", cwd=Path(root)) or "unknown").strip()
        status = _git("status", "--porcelain", "--untracked-files=no", "--", "mk3s_gym", "agents", cwd=Path(root))
        dirty = sorted(line[3:] for line in (status or "").splitlines() if line.strip())
    return {
        "mk3s_gym": __version__,
        "date": datetime.now(timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z"),
        "commit": commit,
        "dirty": dirty,
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "gymnasium": gymnasium.__version__,
    }


def held_out_tasks(env_id: str, tasks: int) -> list[tuple[str, int | None]]:
    """``(key, seed)`` of the first ``tasks`` test tasks of ``env_id``: RandomPath seeds
    ``TEST_TASK_SEED + i``; a fixed-task id's one task whatever ``tasks``."""
    from .tasks import TEST_TASK_SEED

    env = _make_env(env_id)
    try:
        random_tasks = _is_random(env, env_id)
    finally:
        env.close()
    if not random_tasks:
        return [(CHAPTER_KEY, None)]
    return [(str(TEST_TASK_SEED + i), TEST_TASK_SEED + i) for i in range(tasks)]


def generate(
    env_id: str,
    tasks: int = DEFAULT_TASKS,
    source: SettingsSource | None = None,
    *,
    workers: int = 1,
    random_actions: int = RANDOM_ACTIONS,
    progress: bool | str = False,
) -> dict[str, Any]:
    """The reference document of ``env_id``: every test task scored with the env.

    Parameters
    ----------
    env_id : str
        Any registered env id.
    tasks : int
        RandomPath test tasks (a fixed-task id has one).
    source : SettingsSource, optional
        The analytical and search settings; default :class:`EvaluateSearch`.
    workers : int
        Tasks scored at once (:func:`mk3s_gym.fleet.run_map`; 1: in this process).  The document
        is the same for any count but for its timings.
    random_actions : int
        Uniform random actions per task.
    progress : bool or str
        A progress bar on stderr (tqdm if installed); a string is its label.

    Returns
    -------
    dict
        The JSON document (:data:`REFERENCE_FORMAT`), to :func:`write_reference`.
    """
    from .fleet import TaskError, run_map

    for name, v in (("tasks", tasks), ("workers", workers), ("random_actions", random_actions)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} = {v!r} must be an integer >= 1")
    src: SettingsSource = EvaluateSearch() if source is None else source
    notes = []
    seeds = held_out_tasks(env_id, int(tasks))
    if seeds == [(CHAPTER_KEY, None)] and tasks != 1:
        notes.append(f"{env_id} has one task; scored it once (tasks = {tasks} ignored)")
    jobs = [_Job(env_id, key, seed, i, src, int(random_actions)) for i, (key, seed) in enumerate(seeds)]
    t0 = time.perf_counter()
    try:
        results: list[TaskScores] = run_map(score_task, jobs, workers=min(int(workers), len(jobs)), progress=progress)
    except TaskError as exc:
        raise RuntimeError(f"{env_id} task {exc.item.key}: {exc.original!r}") from exc
    origins = [r.search_origin for r in results]
    doc: dict[str, Any] = {
        "format": REFERENCE_FORMAT,
        "env_id": env_id,
        "tasks": len(results),
        "task_seeds": [r.task_seed for r in results],
        "created": _provenance(),
        "units": {"reward": "dimensionless (the env's step reward)", "corner_velocity": "m/s", "poles": "1/s"},
        "means": {
            "random": _mean([r.random["reward"] for r in results]),
            "analytic": _mean([r.analytic["reward"] for r in results]),
            "search": _mean([r.search["reward"] for r in results]),
        },
        "random": {
            "actions_per_task": int(random_actions),
            "seed": RANDOM_SEED,
            "distribution": "uniform in [-1, 1]^(K+3), float32; task i: np.random.default_rng([seed, i])",
            "refused": sum(int(r.random["refused"]) for r in results),
        },
        "search": {
            "source": src.description,
            "budget": asdict(src.budget),
            "origins": {o: origins.count(o) for o in sorted(set(origins))},
        },
        "scoring": "settings -> plannable_action (float32 action) -> env.reset(task) -> env.step -> reward",
        "notes": notes,
        "timing": {"seconds": time.perf_counter() - t0, "per_task_s": [r.seconds for r in results]},
        "entries": [r.to_dict() for r in results],
        "reference": {r.key: r.record for r in results if r.record is not None},
    }
    ReferenceScores.from_dict(doc)  # the document reads back
    return doc


def write_reference(doc: Mapping[str, Any], path: str | Path) -> Path:
    """Write ``doc`` as JSON to ``path``, whole or not at all (temporary file, then rename)."""
    from .io import atomic_write_bytes

    p = Path(path)
    atomic_write_bytes(p, (json.dumps(doc, indent=1, allow_nan=False) + "\n").encode())
    return p


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line, exit code 2."""

    def error(self, message: str) -> Any:  # type: ignore[override]
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``python -m mk3s_gym.references``."""
    from .cli import int_at_least as _at_least  # the CLI's own integer check (imported late: cli is heavy)

    p = _Parser(
        prog="python -m mk3s_gym.references",
        description="Make the packaged reference scores of an env id: per test task the env's reward of "
        "uniform random actions (mean), of the analytical settings and of the search's settings, each sent "
        "through the env as a float32 action.  The search is mk3s evaluate's (its default budget); "
        "--from-report reuses a previous report's results where they still hold.",
    )
    p.add_argument("--env", required=True, metavar="ID", help="a registered env id, e.g. mk3s_gym/RandomPath-v0")
    p.add_argument(
        "--tasks",
        type=_at_least(1),
        default=DEFAULT_TASKS,
        metavar="N",
        help="test tasks, RandomPath seeds TEST_TASK_SEED + i (a ChapterPath id has one) (default: %(default)s)",
    )
    p.add_argument(
        "--workers", type=_at_least(1), default=1, metavar="W", help="tasks scored at once (default: %(default)s)"
    )
    p.add_argument(
        "--from-report",
        metavar="REPORT.json",
        default=None,
        help="reuse this mk3s evaluate report's analytical and search settings where env, task and budget "
        "match and this code reproduces them; search the other tasks",
    )
    p.add_argument(
        "--random-actions",
        type=_at_least(1),
        default=RANDOM_ACTIONS,
        metavar="N",
        help="uniform random actions per task (default: %(default)s)",
    )
    p.add_argument(
        "--out",
        metavar="PATH",
        default=None,
        help="the file to write (default: the package's mk3s_gym/references/<Name-vN>.json)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """The generator's command line; 0 on success, 2 on bad input (one line on stderr, nothing written)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2, already reported in one line)
        return exc.code if isinstance(exc.code, int) else 0
    prog = parser.prog
    import gymnasium

    from . import ENV_IDS

    try:
        if args.env not in gymnasium.registry:
            raise ValueError(f"--env {args.env!r} is not a registered env id (registered here: {', '.join(ENV_IDS)})")
        source: SettingsSource = EvaluateSearch()
        if args.from_report is not None:
            from .agents.records import load_reference

            source = ReportSettings(load_reference(args.from_report, args.env), str(args.from_report))
        out = _package_dir() / reference_file(args.env) if args.out is None else Path(args.out)
        if out.is_dir() or (out.parent.exists() and not out.parent.is_dir()):
            raise ValueError(f"--out {str(out)!r} is not a file path")
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        doc = generate(
            args.env, args.tasks, source, workers=args.workers, random_actions=args.random_actions, progress=args.env
        )
    except RuntimeError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    write_reference(doc, out)
    for note in doc["notes"]:
        print(f"note: {note}", file=sys.stderr)
    m = doc["means"]
    print(
        f"{args.env}: {doc['tasks']} task(s), mean reward random {m['random']:.6g}, analytic {m['analytic']:.6g}, "
        f"search {m['search']:.6g} (search settings: {doc['search']['origins']}); wrote {out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
