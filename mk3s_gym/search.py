"""The search tuner: derivative-free maximisation of the env's own reward.

scipy's differential evolution over the env's action space (the entries of
the task's corners and the three poles, each in [-1, 1]), with a fixed
budget and seed.  The first member of the initial population is the
analytical setting (``x0``), and differential evolution only ever replaces a
member by a better one, so the result is never worse than the analytical
setting; the rest of the population is a seeded Latin hypercube.  It is the
numerical reference that the analytical and the learned settings are scored
against.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from .analytic import Settings, analytic_settings
from .config import Task
from .envs import ActionScaling, Outcome, RewardParams, decode_action, encode_settings, execute, reward_scales
from .planner import path_geometry
from .tasks import K_MAX


@dataclass(frozen=True)
class SearchBudget:
    """Differential-evolution budget: ``(maxiter + 1) * popsize * dims`` evaluations at most."""

    maxiter: int = 20
    popsize: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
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
        Called after each generation with (generation, best reward so far).
    """
    t0 = time.perf_counter()
    n = len(task.corner_velocity)
    if start is None:
        start = analytic_settings(task)[0]
    geometry = path_geometry(task.planner_input())
    scales = reward_scales(task, scaling, geometry)
    x0 = encode_settings(start, task, K_MAX, scaling, dtype=np.float64)
    x0 = np.concatenate([x0[:n], x0[K_MAX:]])
    count = 0

    def full(x: np.ndarray) -> np.ndarray:
        a = np.zeros(K_MAX + 3)
        a[:n] = x[:n]
        a[K_MAX:] = x[n:]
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
    best = decode_action(full(res.x), task, scaling)
    out = execute(task, best, reward, geometry, scales)
    # The start went in through the action encoding, which rounds it by ~1e-16; keep the
    # start itself if nothing beat it, so the result is never below it, even by rounding.
    out_start = execute(task, start, reward, geometry, scales)
    if out_start.reward >= out.reward:
        best, out = start, out_start
    return SearchResult(best, out, count + 2, time.perf_counter() - t0, start)
