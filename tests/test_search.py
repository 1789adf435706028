"""The search tuner: never worse than its analytical start, deterministic for a seed."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from mk3s_gym import experiment_task
from mk3s_gym.analytic import analytic_settings
from mk3s_gym.compensator import Poles
from mk3s_gym.core import Settings
from mk3s_gym.envs import execute
from mk3s_gym.search import SearchBudget, compass_search, search_settings
from mk3s_gym.tasks import WIDE_TASK_PARAMS, random_task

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
    """The same seed gives the same settings, however many threads the batches run on."""
    import numba

    task = experiment_task()
    a, b = search_settings(task, SMALL), search_settings(task, SMALL)
    assert a.settings == b.settings and a.reward == b.reward and a.evaluations == b.evaluations
    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        c = search_settings(task, SMALL)
    finally:
        numba.set_num_threads(threads)
    assert c.settings == a.settings and c.reward == a.reward


def test_each_generation_is_one_batch(monkeypatch) -> None:
    """Differential evolution scores each population in one reward_batch call; the compass
    search one sweep per call; the result and the start in one last transition_batch call."""
    import mk3s_gym.search as search

    sizes: list[int] = []
    batch, rewards = search.transition_batch, search.reward_batch

    def counting(state, settings, params):  # type: ignore[no-untyped-def]
        sizes.append(len(settings))
        return batch(state, settings, params)

    def counting_rewards(state, settings, params, floors):  # type: ignore[no-untyped-def]
        sizes.append(len(settings))
        return rewards(state, settings, params, floors)

    monkeypatch.setattr(search, "transition_batch", counting)
    monkeypatch.setattr(search, "reward_batch", counting_rewards)
    task = experiment_task()
    dims = len(task.corner_velocity) + 3
    res = search_settings(task, SMALL)
    pop = SMALL.popsize * dims
    assert sizes[: SMALL.maxiter + 1] == [pop] * (SMALL.maxiter + 1)
    assert sizes[-1] == 2
    assert all(1 <= s <= 2 * dims for s in sizes[SMALL.maxiter + 1 : -1])
    assert res.evaluations == sum(sizes)


def test_a_setting_the_planner_cannot_run_is_never_chosen(monkeypatch) -> None:
    """reward_batch raises for a batch holding a setting the planner rejects even with its
    corners lowered: the search scores that setting alone, -inf, and goes on with the others."""
    import mk3s_gym.search as search

    batch = search.reward_batch
    refused = 0

    def refusing(state, settings, params, floors):  # type: ignore[no-untyped-def]
        nonlocal refused
        if any(20.0 < -s.poles.mu1 < 100.0 for s in settings):  # stands in for an unplannable setting
            refused += 1
            raise ValueError("segment 1 is too short")
        return batch(state, settings, params, floors)

    monkeypatch.setattr(search, "reward_batch", refusing)
    task = experiment_task()
    a, b = search_settings(task, SMALL), search_settings(task, SMALL)
    assert refused > 0
    assert not 20.0 < -a.settings.poles.mu1 < 100.0
    assert a.settings == b.settings and a.reward == execute(task, a.settings).reward


def test_progress_reports_each_generation_and_the_polish() -> None:
    seen: list[tuple[int, float]] = []
    res = search_settings(experiment_task(), SMALL, progress=lambda g, r: seen.append((g, r)))
    assert [g for g, _ in seen] == list(range(1, SMALL.maxiter + 2))
    rewards = [r for _, r in seen]
    assert rewards == sorted(rewards) and rewards[-1] <= res.reward


def test_search_improves_a_poor_start() -> None:
    """From the chapter's hand-picked (saturating) settings the search finds a better reward."""
    task = experiment_task()
    poor = Settings(task.corner_velocity, Poles(-60.0, -60.0, -200.0))
    res = search_settings(task, SearchBudget(maxiter=4, popsize=4, seed=0), start=poor)
    assert res.reward > execute(task, poor).reward


@pytest.mark.parametrize("kw", [{"maxiter": 0}, {"popsize": -1}, {"seed": -2}, {"maxiter": 1.5}, {"polish_evals": -1}])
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


def _quadratic(target: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """A batched cost: the squared distance of each row to ``target``."""
    return lambda ys: np.sum((ys - target) ** 2, axis=1)


def test_compass_search_minimises_a_quadratic_within_the_box() -> None:
    target = np.array([0.3, -0.7, 1.5])  # the last coordinate's optimum lies outside [-1, 1]
    x, fx, evals = compass_search(_quadratic(target), np.zeros(3), float(np.sum(target**2)), 2000)
    assert x == pytest.approx([0.3, -0.7, 1.0], abs=2e-4)
    assert fx == pytest.approx(0.25, abs=1e-3)
    assert evals <= 2000


def test_compass_search_scores_a_sweep_in_one_batch_within_its_budget() -> None:
    """One call per sweep with every +-step move (a combined move as a batch of one), never
    more points than the budget, and no point scored twice."""
    target = np.array([0.3, -0.7, 1.5])
    batches: list[np.ndarray] = []

    def costs(ys: np.ndarray) -> np.ndarray:
        batches.append(ys.copy())
        return _quadratic(target)(ys)

    x, fx, evals = compass_search(costs, np.zeros(3), float(np.sum(target**2)), 25)
    assert evals == sum(len(b) for b in batches) <= 25
    assert [len(b) for b in batches[:2]] == [6, 1]  # the first sweep, then its combined move
    rows = [tuple(r) for b in batches for r in b]
    assert len(rows) == len(set(rows))
    assert all(np.all(np.abs(b) <= 1.0) for b in batches)
    assert fx == pytest.approx(float(np.sum((x - target) ** 2)))


def test_compass_search_takes_every_improving_coordinate_at_once() -> None:
    """A separable cost: the first sweep moves each coordinate towards its optimum together."""
    target = np.array([0.5, -0.5, 0.5])
    x, _, evals = compass_search(_quadratic(target), np.zeros(3), 0.75, 7)
    assert x == pytest.approx([0.1, -0.1, 0.1])
    assert evals == 7


def test_compass_search_breaks_ties_by_the_lowest_coordinate_plus_first() -> None:
    """Coordinates 0 and 1 are interchangeable and only one may move: coordinate 0, + move."""
    cost = lambda ys: -np.maximum(np.abs(ys[:, 0]), np.abs(ys[:, 1]))  # noqa: E731
    x, fx, _ = compass_search(cost, np.zeros(2), 0.0, 4)
    assert x.tolist() == [0.1, 0.0] and fx == pytest.approx(-0.1)


def test_compass_search_keeps_the_start_when_nothing_is_better() -> None:
    x0 = np.array([0.2, -0.4])
    x, fx, evals = compass_search(lambda ys: np.zeros(len(ys)), x0, 0.0, 100)
    assert x.tolist() == x0.tolist() and fx == 0.0 and 0 < evals <= 100


def test_an_analytical_start_below_the_action_range_still_searches() -> None:
    """At rho = 1 um the arcs are tiny and their analytical v_t lies below 1 % of v_r, the bottom of
    the action range: the search enters at the range's edge and never returns worse than the start."""
    import dataclasses

    task = dataclasses.replace(experiment_task(), tolerance=1.0e-6)
    start, _ = analytic_settings(task)
    assert min(start.corner_velocity) < 0.01 * task.planning_rated_velocity  # the premise
    res = search_settings(task, SearchBudget(maxiter=1, popsize=1, seed=0, polish_evals=10))
    assert res.reward >= execute(task, start).reward


@pytest.mark.parametrize(
    ("task", "budget"),
    [
        (experiment_task(), SearchBudget(maxiter=4, popsize=4, seed=1, polish_evals=80)),
        (random_task(5), SearchBudget(maxiter=4, popsize=3, seed=3, polish_evals=60)),
        (random_task(2, WIDE_TASK_PARAMS), SearchBudget(maxiter=3, popsize=3, seed=0, polish_evals=40)),
    ],
    ids=["chapter", "random-5", "wide-2"],
)
def test_early_stops_change_nothing(task, budget) -> None:
    """Stopping the runs of candidates that cannot win gives the very result of scoring every
    candidate whole: settings, reward and number of evaluations, bit for bit."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # the record of the population must hold
        fast = search_settings(task, budget)
    whole = search_settings(task, budget, early_stop=False)
    assert fast.settings == whole.settings
    assert fast.reward == whole.reward
    assert fast.evaluations == whole.evaluations


def test_compass_search_with_ceilings_takes_the_same_steps() -> None:
    """A cost function that answers every point above its ceiling with a mere lower bound
    (ceiling + 1) leads the compass search along the same path to the same point."""
    target = np.array([0.3, -0.55, 0.8])
    cost = _quadratic(target)

    def bounded(ys: np.ndarray, ceilings: np.ndarray) -> np.ndarray:
        f = cost(ys)
        return np.where(f > ceilings, ceilings + 1.0, f)

    a = compass_search(cost, np.zeros(3), float(np.sum(target**2)), 400)
    b = compass_search(bounded, np.zeros(3), float(np.sum(target**2)), 400, ceilings=True)
    assert np.array_equal(a[0], b[0]) and a[1] == b[1] and a[2] == b[2]
