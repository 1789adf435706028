"""The search tuner: never worse than its analytical start, deterministic for a seed."""

from __future__ import annotations

import pytest

from mk3s_gym import experiment_task
from mk3s_gym.analytic import analytic_settings
from mk3s_gym.compensator import Poles
from mk3s_gym.core import Settings
from mk3s_gym.envs import execute
from mk3s_gym.search import SearchBudget, search_settings
from mk3s_gym.tasks import random_task

SMALL = SearchBudget(maxiter=3, popsize=3, seed=7, polish_evals=50)


@pytest.mark.parametrize("task", [experiment_task(), random_task(5)], ids=["chapter", "random-5"])
def test_search_is_at_least_the_analytical_reward(task) -> None:
    start = analytic_settings(task)[0]
    res = search_settings(task, SMALL)
    assert res.start == start
    assert res.reward >= execute(task, start).reward
    assert res.reward == execute(task, res.settings).reward  # the reported outcome is the settings'
    dims = len(task.corner_velocity) + 3
    assert res.evaluations <= (SMALL.maxiter + 1) * SMALL.popsize * dims + SMALL.polish_evals + 2


def test_search_is_deterministic_for_a_seed() -> None:
    task = experiment_task()
    a, b = search_settings(task, SMALL), search_settings(task, SMALL)
    assert a.settings == b.settings and a.reward == b.reward


def test_search_improves_a_poor_start() -> None:
    """From the chapter's hand-picked (saturating) settings the search finds a better reward."""
    task = experiment_task()
    poor = Settings(task.corner_velocity, Poles(-60.0, -60.0, -200.0))
    res = search_settings(task, SearchBudget(maxiter=4, popsize=4, seed=0), start=poor)
    assert res.reward > execute(task, poor).reward


@pytest.mark.parametrize(
    "kw", [{"maxiter": 0}, {"popsize": -1}, {"seed": -2}, {"maxiter": 1.5}, {"polish_evals": -1}]
)
def test_bad_budgets_raise(kw) -> None:
    with pytest.raises(ValueError, match="search"):
        SearchBudget(**kw)


def test_compass_polish_finds_what_the_population_misses() -> None:
    """On a 6-corner task the population alone keeps the analytical start; the compass search
    raises the reward further, and never below the population's best."""
    task = random_task(66)
    pop = search_settings(task, SearchBudget(maxiter=2, popsize=2, seed=0, polish_evals=0))
    pol = search_settings(task, SearchBudget(maxiter=2, popsize=2, seed=0, polish_evals=300))
    assert pol.reward > pop.reward
    assert all(pol.outcome.run.metrics.satisfies.values())


def test_compass_search_minimises_a_quadratic_within_the_box() -> None:
    import numpy as np

    from mk3s_gym.search import _compass

    target = np.array([0.3, -0.7, 1.5])  # the last coordinate's optimum lies outside [-1, 1]
    x, fx = _compass(lambda y: float(np.sum((y - target) ** 2)), np.zeros(3), float(np.sum(target**2)), 2000)
    assert x == pytest.approx([0.3, -0.7, 1.0], abs=2e-4)
    assert fx == pytest.approx(0.25, abs=1e-3)


def test_an_analytical_start_below_the_action_range_still_searches() -> None:
    """At rho = 1 um the arcs are tiny and their analytical v_t lies below 1 % of v_r, the bottom of
    the action range: the search enters at the range's edge and never returns worse than the start."""
    import dataclasses

    task = dataclasses.replace(experiment_task(), tolerance=1.0e-6)
    start, _ = analytic_settings(task)
    assert min(start.corner_velocity) < 0.01 * task.planning_rated_velocity  # the premise
    res = search_settings(task, SearchBudget(maxiter=1, popsize=1, seed=0, polish_evals=10))
    assert res.reward >= execute(task, start).reward
