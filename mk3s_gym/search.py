"""The search tuner: derivative-free maximisation of the env's own reward.

Two stages over the env's action space (the entries of the task's corners
and the three poles, each in [-1, 1]), with a fixed budget and seed.  The task
is prepared once (:func:`mk3s_gym.core.functional.prepare`), and every stage
hands its candidates to :func:`~mk3s_gym.core.functional.reward_batch` as
one batch, which runs them in parallel across the cores and scores each
exactly as a single run would, except that a candidate's run stops as soon as its
reward is certain to lose the one comparison it enters (its member's cost in
differential evolution, the current best in the compass search).  A loser's cost is
never looked at again, so the search takes the same steps as with every run whole;
most of the candidates that lose are runs that saturate, overshoot v_r or leave the
tolerance tube, whose violation costs more than any compliant run can lose.

1. scipy's differential evolution (global), one batch per generation
   (``vectorized=True``, ``updating="deferred"``: the classic form, in which a
   generation's trials are all built from the previous generation).  The first
   member of the initial population is the analytical setting (``x0``); the
   rest is a seeded Latin hypercube.  Differential evolution never replaces a
   member by a worse one, so its best is never worse than the analytical
   setting.
2. A compass search from that best (local), :func:`compass_search`: one sweep
   scores the moves ``x +- step e_i`` of every coordinate i (those inside
   [-1, 1]) as one batch.  If none lowers the cost, the step halves.  Otherwise the candidates
   are the best single move and, when two or more coordinates improved, the
   point that takes every coordinate's better improving move at once (one more
   evaluation); the better of the two is kept, a tie going to the single move.
   Ties within a batch go to the lowest coordinate, + before -.  The step runs
   from 0.1 down to 1e-4 (action units), or until ``polish_evals`` rewards have
   been computed (a sweep that would exceed it evaluates only its first moves,
   in that order).  A point the compass search has scored is not scored again.
   It finds what the population misses in many dimensions: each corner's v_t
   pushed up to where that corner starts to saturate.

A setting the planner cannot run even with its corners lowered makes
``reward_batch`` raise for its whole batch; the batch is halved until that
setting stands alone, and it scores -inf (never chosen).

Every choice is a function of the costs alone and the batches are exact, so
the result depends on the seed only: the same seed gives the same settings,
whatever the number of threads.

It is the numerical reference that the analytical and the learned settings
are scored against.
"""

from __future__ import annotations

import inspect
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize
from numpy.typing import NDArray

from .analytic import analytic_settings
from .config import Task
from .core import Settings
from .core.codec import ActionScaling, decode_actions, encode_settings
from .core.functional import Outcome, prepare, reward_batch, transition_batch
from .core.reward import RewardParams, reward_scales
from .planner import path_geometry
from .tasks import K_MAX

FloatArray = NDArray[np.float64]

__all__ = ["COMPASS_STEP", "SearchBudget", "SearchResult", "compass_search", "search_settings"]


@dataclass(frozen=True)
class SearchBudget:
    """At most ``(maxiter + 1) * popsize * dims`` differential-evolution evaluations, then
    ``polish_evals`` compass-search evaluations (0: none).

    Attributes
    ----------
    maxiter : int
        Generations after the initial population.
    popsize : int
        Population members per dimension (dims = corners + 3).
    seed : int
        Seed of the initial population and of the mutations.
    polish_evals : int
        Compass-search evaluations at most.
    """

    maxiter: int = 20
    popsize: int = 10
    seed: int = 0
    polish_evals: int = 600

    def __post_init__(self) -> None:
        p = self.polish_evals
        if isinstance(p, bool) or not isinstance(p, int) or p < 0:
            raise ValueError(f"search polish_evals = {p!r} must be a non-negative integer")
        for name in ("maxiter", "popsize"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"search {name} = {v!r} must be a positive integer")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"search seed = {self.seed!r} must be a non-negative integer")


@dataclass(frozen=True)
class SearchResult:
    """Best setting found.

    Attributes
    ----------
    settings : Settings
    outcome : Outcome
        Its executed run and reward terms.
    evaluations : int
        Rewards computed.
    seconds : float
        Wall time (s).
    start : Settings
        The analytical setting the search started from.
    """

    settings: Settings
    outcome: Outcome
    evaluations: int
    seconds: float
    start: Settings

    @property
    def reward(self) -> float:
        return self.outcome.reward


def _seed_keyword(seed: int) -> dict[str, Any]:
    """``differential_evolution``'s random-state keyword for ``seed``.

    One ``numpy.random.Generator`` under whichever name this scipy takes (``rng`` from 1.15,
    ``seed`` before): the same random stream, and so the same result, on every version.
    """
    name = "rng" if "rng" in inspect.signature(scipy.optimize.differential_evolution).parameters else "seed"
    return {name: np.random.default_rng(seed)}


class _DeferredParents:
    """A record of differential evolution's population costs (``updating="deferred"``), kept
    from the costs it is given, so that each trial is scored against the member it may replace.

    scipy's rule: the first batch is the initial population; in each later batch trial i
    replaces member i if its cost is lower or equal; after each batch the lowest-cost member
    (the first of equals) is swapped to the front.  A trial whose cost exceeds its member's
    is never used again, so its run may stop as soon as that is certain.
    """

    def __init__(self) -> None:
        self.costs: FloatArray | None = None
        self.broken = False

    def ceilings(self, size: int) -> FloatArray | None:
        if self.costs is None or self.broken:
            return None
        if size != self.costs.size:
            self.broken = True  # not the deferred form assumed: score everything whole
            return None
        return self.costs.copy()

    def update(self, f: FloatArray) -> None:
        if self.broken:
            return
        if self.costs is None:
            self.costs = np.array(f, dtype=float)
        else:
            self.costs = np.where(f <= self.costs, f, self.costs)
        best = int(np.argmin(self.costs))
        self.costs[[0, best]] = self.costs[[best, 0]]

    def agrees(self, res: scipy.optimize.OptimizeResult) -> bool:
        """Does the record equal the final population's costs (bit for bit)?"""
        energies = getattr(res, "population_energies", None)
        return (
            not self.broken and self.costs is not None and energies is not None
            and np.array_equal(np.asarray(energies, dtype=float), self.costs, equal_nan=True)
        )  # fmt: skip


def search_settings(
    task: Task,
    budget: SearchBudget = SearchBudget(),  # noqa: B008
    reward: RewardParams = RewardParams(),  # noqa: B008
    scaling: ActionScaling = ActionScaling(),  # noqa: B008
    start: Settings | None = None,
    progress: Callable[[int, float], None] | None = None,
    early_stop: bool = True,
) -> SearchResult:
    """Maximise the reward of ``task`` over the action space (module docstring).

    Parameters
    ----------
    task : Task
    budget : SearchBudget
    reward : RewardParams
        The reward maximised.
    scaling : ActionScaling
        The action space searched.
    start : Settings, optional
        Initial best member; default the analytical settings.
    progress : callable, optional
        Called after each generation with (generation, best reward so far), and
        once more, as generation ``maxiter + 1``, after the compass search.
    early_stop : bool
        Stop a candidate's run once its reward is certain to lose its comparison
        (:func:`~mk3s_gym.core.functional.reward_batch`): the same result, found faster.
        False runs every candidate whole.

    Returns
    -------
    SearchResult
        Never below ``start``'s reward; a function of ``budget`` (its seed included) alone.
    """
    t0 = time.perf_counter()
    n = len(task.corner_velocity)
    if start is None:
        start = analytic_settings(task)[0]
    geometry = path_geometry(task.planner_input())
    scales = reward_scales(task, scaling, geometry)
    # Once per task: the geometry, reward scales and the kernel's packed arrays.
    state = prepare(task, scaling=scaling, geometry=geometry, scales=scales)
    # The envs' action holds K_MAX corners; the search is not bound to the envs, so a longer
    # path gets an action of its own size (decode_action reads the poles from the end).
    k = max(K_MAX, n)
    # A start outside the action range (a corner slower than 1 % of v_r) enters at the range's
    # edge; the start itself is still kept if nothing beats it (below).
    x0 = encode_settings(start, task, k, scaling, dtype=np.float64, clip=True)
    x0 = np.concatenate([x0[:n], x0[k:]])
    count = 0

    def decode(xs: FloatArray) -> list[Settings]:
        """The settings of each row of ``xs`` (shape (S, dims)): corners first, the poles last."""
        a = np.zeros((xs.shape[0], k + 3))
        a[:, :n] = xs[:, :n]
        a[:, k:] = xs[:, n:]
        return decode_actions(a, task, scaling)

    def rewards(settings: list[Settings], floors: FloatArray | None) -> list[float]:
        try:
            return [float(r) for r in reward_batch(state, settings, reward, floors)]
        except ValueError:
            # A setting the planner cannot run even with its corners lowered fails the whole
            # batch: halve it until that setting stands alone, and score it -inf (never chosen).
            if len(settings) == 1:
                return [-math.inf]
            h = len(settings) // 2
            lo, hi = (None, None) if floors is None else (floors[:h], floors[h:])
            return rewards(settings[:h], lo) + rewards(settings[h:], hi)

    def costs(xs: FloatArray, ceilings: FloatArray | None = None) -> FloatArray:
        """Minus the reward of each row of ``xs`` (shape (S, dims)), in one batch; where a row's
        cost is certain to exceed its ``ceilings`` entry, its run stops early and the value
        returned is only known to exceed it (a lower bound on the cost)."""
        nonlocal count
        count += xs.shape[0]
        floors = None
        if ceilings is not None:
            floors = -np.asarray(ceilings, dtype=float)
            floors[np.isnan(floors)] = -math.inf  # a NaN cost stops nothing
        return -np.array(rewards(decode(xs), floors))

    parents = _DeferredParents()

    def population_costs(xs: FloatArray) -> FloatArray:
        """One generation's batch: each trial against the member it may replace."""
        f = costs(xs, parents.ceilings(xs.shape[0]) if early_stop else None)
        parents.update(f)
        return f

    gen = 0

    def callback(intermediate_result: scipy.optimize.OptimizeResult) -> None:
        nonlocal gen
        gen += 1
        if progress is not None:
            progress(gen, -float(intermediate_result.fun))

    # An infinite cost makes scipy's convergence statistics (std, mean) nan; with tol = 0 they
    # stop nothing, so their warnings are silenced.
    def evolve(objective: Callable[[FloatArray], FloatArray]) -> scipy.optimize.OptimizeResult:
        with np.errstate(invalid="ignore", over="ignore"):
            return scipy.optimize.differential_evolution(
                lambda xt: objective(np.asarray(xt, dtype=float).T),  # scipy passes shape (dims, S)
                bounds=[(-1.0, 1.0)] * (n + 3),
                maxiter=budget.maxiter,
                popsize=budget.popsize,
                x0=x0,
                polish=False,
                tol=0.0,
                init="latinhypercube",
                callback=callback,
                vectorized=True,
                updating="deferred",
                workers=1,
                **_seed_keyword(budget.seed),
            )

    res = evolve(population_costs)
    if early_stop and not parents.agrees(res):
        # The mirror of scipy's selection went astray (another scipy?): a trial may have stopped
        # early against the wrong member.  Run the evolution again with every trial run whole.
        warnings.warn(
            "differential evolution's population differs from the search's record of it; "
            "scoring it again without early stops",
            RuntimeWarning,
            stacklevel=2,
        )
        count, gen = 0, 0
        res = evolve(costs)
    x, fx, _ = compass_search(costs, np.asarray(res.x, dtype=float), float(res.fun), budget.polish_evals,
                              ceilings=early_stop)  # fmt: skip
    if progress is not None:
        progress(budget.maxiter + 1, -fx)
    best = decode(x[None, :])[0]
    out, out_start = transition_batch(state, [best, start], reward)
    # The start went in through the action encoding, which rounds it by ~1e-16; keep the
    # start itself if nothing beat it, so the result is never below it, even by rounding.
    if out_start.reward >= out.reward:
        best, out = start, out_start
    return SearchResult(best, out, count + 2, time.perf_counter() - t0, start)


#: Compass-search steps (action units): start, and the smallest before it stops.
COMPASS_STEP = (0.1, 1.0e-4)


def compass_search(
    costs: Callable[[FloatArray], FloatArray],
    x: FloatArray,
    fx: float,
    max_evals: int,
    steps: tuple[float, float] = COMPASS_STEP,
    ceilings: bool = False,
) -> tuple[FloatArray, float, int]:
    """Minimise a batched cost from ``x`` within [-1, 1]^d by compass search (module docstring).

    Parameters
    ----------
    costs : callable
        Maps points, shape (m, d), to their costs, shape (m,); called once per sweep
        (plus once with m = 1 for a combined move).
    x : ndarray, shape (d,)
        Start, inside [-1, 1]^d.
    fx : float
        Its cost.
    max_evals : int
        Points scored at most.
    steps : (float, float)
        First step, and the smallest step tried (units of ``x``).
    ceilings : bool
        Call ``costs(points, ceilings)`` with, per point, the cost it must beat to be
        chosen (the current best), so that a cost certain to exceed it may be returned as
        any value above it: the search takes the same steps.

    Returns
    -------
    x : ndarray, shape (d,)
        Best point found; ``x`` itself unless some point costs strictly less.
    fx : float
        Its cost.
    evaluations : int
        Points scored (at most ``max_evals``).
    """
    x = np.array(x, dtype=float)
    d = x.size
    step, evals = steps[0], 0
    # Every scored point costs at least the current fx (the best of each batch is kept), so a
    # point scored before can never improve: skipping it saves evaluations and changes nothing.
    seen = {x.tobytes()}
    while step >= steps[1] and evals < max_evals:
        moves, coord = [], []
        for i in range(d):
            for sign in (1.0, -1.0):
                y = x.copy()
                y[i] = min(1.0, max(-1.0, x[i] + sign * step))
                if y[i] != x[i] and y.tobytes() not in seen:
                    moves.append(y)
                    coord.append(i)
        moves, coord = moves[: max_evals - evals], coord[: max_evals - evals]
        if not moves:
            step *= 0.5
            continue
        ys = np.array(moves)
        f = np.asarray(costs(ys, np.full(len(moves), fx)) if ceilings else costs(ys), dtype=float).reshape(len(moves))
        evals += len(moves)
        seen.update(y.tobytes() for y in moves)
        if not np.any(f < fx):
            step *= 0.5
            continue
        j = int(np.argmin(f))  # first minimum: lowest coordinate, + before -
        bx, bf = ys[j], float(f[j])
        # Each improving coordinate's better move (its + move on a tie), all at once.
        z, moved = x.copy(), 0
        for i in range(d):
            idx = [m for m in range(len(moves)) if coord[m] == i and f[m] < fx]
            if idx:
                m = min(idx, key=lambda m: (f[m], m))
                z[i] = ys[m, i]
                moved += 1
        if moved >= 2 and evals < max_evals and z.tobytes() not in seen:
            zs = z[None, :]
            fz = float(np.asarray(costs(zs, np.array([bf])) if ceilings else costs(zs), dtype=float).reshape(1)[0])
            evals += 1
            seen.add(z.tobytes())
            if fz < bf:
                bx, bf = z, fz
        x, fx = bx, bf
    return x, fx, evals
