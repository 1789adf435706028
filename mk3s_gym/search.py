"""The search tuner: derivative-free maximisation of the env's own reward.

Two stages over the env's action space (the entries of the task's corners
and the three poles, each in [-1, 1]), with a fixed budget and seed:

1. scipy's differential evolution (global).  The first member of the initial
   population is the analytical setting (``x0``); the rest is a seeded Latin
   hypercube.  Differential evolution only ever replaces a member by a better
   one, so its best is never worse than the analytical setting.
2. A compass search from that best (local): each coordinate in turn is moved
   by +-step, a move is kept when it raises the reward, and the step halves
   when a full sweep finds none, from 0.1 down to 1e-4 (action units) or until
   ``polish_evals`` rewards have been computed.  It finds what the population
   misses in many dimensions: each corner's v_t pushed up to where that corner
   starts to saturate.

It is the numerical reference that the analytical and the learned settings
are scored against.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from .analytic import analytic_settings
from .config import Task
from .core import Settings
from .envs import ActionScaling, Outcome, RewardParams, decode_action, encode_settings, execute, reward_scales
from .planner import path_geometry
from .tasks import K_MAX


@dataclass(frozen=True)
class SearchBudget:
    """At most ``(maxiter + 1) * popsize * dims`` differential-evolution evaluations, then
    ``polish_evals`` compass-search evaluations (0: none)."""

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


def search_settings(
    task: Task,
    budget: SearchBudget = SearchBudget(),  # noqa: B008
    reward: RewardParams = RewardParams(),  # noqa: B008
    scaling: ActionScaling = ActionScaling(),  # noqa: B008
    start: Settings | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> SearchResult:
    """Maximise the reward of ``task`` over the action space (module docstring).

    Parameters
    ----------
    start : Settings, optional
        Initial best member; default the analytical settings.
    progress : callable, optional
        Called after each generation with (generation, best reward so far), and
        once more, as generation ``maxiter + 1``, after the compass search.
    """
    t0 = time.perf_counter()
    n = len(task.corner_velocity)
    if start is None:
        start = analytic_settings(task)[0]
    geometry = path_geometry(task.planner_input())
    scales = reward_scales(task, scaling, geometry)
    # The envs' action holds K_MAX corners; the search is not bound to the envs, so a longer
    # path gets an action of its own size (decode_action reads the poles from the end).
    k = max(K_MAX, n)
    # A start outside the action range (a corner slower than 1 % of v_r) enters at the range's
    # edge; the start itself is still kept if nothing beats it (below).
    x0 = encode_settings(start, task, k, scaling, dtype=np.float64, clip=True)
    x0 = np.concatenate([x0[:n], x0[k:]])
    count = 0

    def full(x: np.ndarray) -> np.ndarray:
        a = np.zeros(k + 3)
        a[:n] = x[:n]
        a[k:] = x[n:]
        return a

    def cost(x: np.ndarray) -> float:
        nonlocal count
        count += 1
        return -execute(task, decode_action(full(x), task, scaling), reward, geometry, scales).reward

    gen = 0

    def callback(intermediate_result: scipy.optimize.OptimizeResult) -> None:
        nonlocal gen
        gen += 1
        if progress is not None:
            progress(gen, -float(intermediate_result.fun))

    res = scipy.optimize.differential_evolution(
        cost,
        bounds=[(-1.0, 1.0)] * (n + 3),
        maxiter=budget.maxiter,
        popsize=budget.popsize,
        seed=budget.seed,
        x0=x0,
        polish=False,
        tol=0.0,
        init="latinhypercube",
        callback=callback,
    )
    x, fx = _compass(cost, np.asarray(res.x, dtype=float), float(res.fun), budget.polish_evals)
    if progress is not None:
        progress(budget.maxiter + 1, -fx)
    best = decode_action(full(x), task, scaling)
    out = execute(task, best, reward, geometry, scales)
    # The start went in through the action encoding, which rounds it by ~1e-16; keep the
    # start itself if nothing beat it, so the result is never below it, even by rounding.
    out_start = execute(task, start, reward, geometry, scales)
    if out_start.reward >= out.reward:
        best, out = start, out_start
    return SearchResult(best, out, count + 2, time.perf_counter() - t0, start)


#: Compass-search steps (action units): start, and the smallest before it stops.
COMPASS_STEP = (0.1, 1.0e-4)


def _compass(cost: Callable[[np.ndarray], float], x: np.ndarray, fx: float, max_evals: int) -> tuple[np.ndarray, float]:
    """Minimise ``cost`` from x within [-1, 1]^d by compass search (module docstring)."""
    step, evals = COMPASS_STEP[0], 0
    while step >= COMPASS_STEP[1] and evals < max_evals:
        improved = False
        for i in range(x.size):
            for sign in (1.0, -1.0):
                if evals >= max_evals:
                    break
                y = x.copy()
                y[i] = min(1.0, max(-1.0, x[i] + sign * step))
                if y[i] == x[i]:
                    continue
                fy = cost(y)
                evals += 1
                if fy < fx:
                    x, fx, improved = y, fy, True
                    break
        if not improved:
            step *= 0.5
    return x, fx
