"""The search tuner, batched against one-by-one: seconds and reward per task at one budget.

What it measures
----------------
On the chapter's task (``mk3s_gym.experiment_task()``, id ``"chapter"``),
``--tasks`` seeded random tasks (``mk3s_gym.tasks.random_task(k)`` for k from
``--first-seed``) and ``--wide`` tasks of the wide distribution
(``random_task(k, WIDE_TASK_PARAMS)``, ids ``"wide-k"``, k from
``--first-seed``), two searches run at the same budget (``--generations``,
``--popsize``, ``--seed``, ``--polish-evals``) and from the same analytical
start:

* ``batched``: ``mk3s_gym.search.search_settings``, which prepares the task
  once and scores each differential-evolution generation and each
  compass-search sweep in one ``reward_batch`` call (parallel across the
  cores), each candidate's run stopping once its reward is certain to lose;
* ``batched_whole``: the same with ``early_stop=False`` (every run whole),
  which must give the same settings, reward and evaluations (``same_as_whole``);
* ``one_by_one``: :func:`one_by_one_search` below, the search as it was before
  it was batched, kept here as the reference: differential evolution with
  immediate updating and a sequential compass search (first improving move per
  coordinate), each candidate scored by its own ``mk3s_gym.envs.execute``;
* ``one_by_one_one_thread``: the same with each run on one thread
  (``mk3s_gym.core.functional.PAIR_THREADS = False``), as every run was when the
  search was one by one: a single run has shared its samples with a second
  thread since (``run_element_pair``), which the one-by-one search now gets too.
  It must give ``one_by_one``'s numbers bit for bit (``same_one_thread``).

Per task: corners, the 1-minute load average before it, and per search the
wall time (s; with ``--repeats R`` each search runs R times, alternating, and
the fastest run counts, ``seconds_each`` lists them all), the reward, the
rewards computed and whether all constraints hold; ``speedup`` is one-by-one
seconds over batched seconds, ``speedup_one_thread`` the one-thread one-by-one
seconds over batched seconds, ``speedup_early_stops`` whole-run seconds over
batched seconds, ``reward_gain`` batched minus one-by-one reward.  The
summary holds the medians of the seconds and of the speedup, its range, and
the median, minimum and maximum reward gain.

How
---
The searches run in this process, one after the other on each task (the
order alternating from task to task, so a change of machine load falls on
both), after a warm-up that compiles or loads the numba kernels.
``time.perf_counter`` around each call.  Prints one JSON object on stdout
(``--json PATH`` also writes it); progress goes to stderr.  The machine may be
shared: ``machine.loadavg_1_5_15`` records its load.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.optimize

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import code_version, machine_info  # noqa: E402


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def one_by_one_search(task: Any, budget: Any) -> tuple[Any, Any, int]:
    """The search before batching: ``(settings, outcome, evaluations)`` at ``budget``.

    Differential evolution (``updating="immediate"``, one cost call per candidate)
    from the analytical start, then the sequential compass search: each coordinate
    in turn moved by +-step, the first improving move kept, the step halving after a
    sweep without one.  Every candidate is scored by ``execute`` on its own.
    """
    from mk3s_gym.analytic import analytic_settings
    from mk3s_gym.envs import decode_action, encode_settings, execute, reward_scales
    from mk3s_gym.planner import path_geometry
    from mk3s_gym.search import COMPASS_STEP
    from mk3s_gym.tasks import K_MAX

    n = len(task.corner_velocity)
    start = analytic_settings(task)[0]
    geometry = path_geometry(task.planner_input())
    scales = reward_scales(task, geometry=geometry)
    k = max(K_MAX, n)
    x0 = encode_settings(start, task, k, dtype=np.float64, clip=True)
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
        return -execute(task, decode_action(full(x), task), geometry=geometry, scales=scales).reward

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
    )
    x, fx = _sequential_compass(cost, np.asarray(res.x, dtype=float), float(res.fun), budget.polish_evals, COMPASS_STEP)
    best = decode_action(full(x), task)
    out = execute(task, best, geometry=geometry, scales=scales)
    out_start = execute(task, start, geometry=geometry, scales=scales)
    if out_start.reward >= out.reward:
        best, out = start, out_start
    return best, out, count + 2


def _sequential_compass(
    cost: Callable[[np.ndarray], float], x: np.ndarray, fx: float, max_evals: int, steps: tuple[float, float]
) -> tuple[np.ndarray, float]:
    step, evals = steps[0], 0
    while step >= steps[1] and evals < max_evals:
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


def one_by_one_one_thread(task: Any, budget: Any) -> tuple[Any, Any, int]:
    """:func:`one_by_one_search` with every run on one thread (no shared runs)."""
    from mk3s_gym.core import functional

    before = functional.PAIR_THREADS
    functional.PAIR_THREADS = False
    try:
        return one_by_one_search(task, budget)
    finally:
        functional.PAIR_THREADS = before


def _batched(task: Any, budget: Any) -> tuple[Any, Any, int]:
    from mk3s_gym.search import search_settings

    res = search_settings(task, budget)
    return res.settings, res.outcome, res.evaluations


def _batched_whole(task: Any, budget: Any) -> tuple[Any, Any, int]:
    """The batched search with every candidate's run whole (``early_stop=False``)."""
    from mk3s_gym.search import search_settings

    res = search_settings(task, budget, early_stop=False)
    return res.settings, res.outcome, res.evaluations


def _record(fn: Callable[[Any, Any], tuple[Any, Any, int]], task: Any, budget: Any) -> dict[str, Any]:
    t0 = time.perf_counter()
    try:
        settings, out, evals = fn(task, budget)
    except ValueError as exc:  # e.g. a candidate the planner cannot run, in the one-by-one search
        return {"seconds": time.perf_counter() - t0, "exception": f"{type(exc).__name__}: {exc}"}
    seconds = time.perf_counter() - t0
    return {
        "seconds": seconds,
        "settings": [*map(float, settings.corner_velocity), *map(float, settings.poles.as_tuple())],
        "reward": float(out.reward),
        "evaluations": int(evals),
        "constraints_kept": bool(out.error is None and all(out.metrics.satisfies.values())),
    }


def _tasks(n_random: int, n_wide: int, first: int, chapter: bool) -> list[tuple[str, Any]]:
    from mk3s_gym import experiment_task
    from mk3s_gym.tasks import WIDE_TASK_PARAMS, random_task

    out: list[tuple[str, Any]] = [("chapter", experiment_task())] if chapter else []
    out += [(str(k), random_task(k)) for k in range(first, first + n_random)]
    out += [(f"wide-{k}", random_task(k, WIDE_TASK_PARAMS)) for k in range(first, first + n_wide)]
    return out


def _warm_up() -> None:
    from mk3s_gym import experiment_task
    from mk3s_gym.search import SearchBudget

    tiny = SearchBudget(maxiter=1, popsize=1, seed=0, polish_evals=4)
    one_by_one_search(experiment_task(), tiny)
    _batched(experiment_task(), tiny)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--tasks", type=int, default=6, help="random tasks (default 6)")
    ap.add_argument("--wide", type=int, default=2, help="wide-distribution tasks (default 2)")
    ap.add_argument("--first-seed", type=int, default=0, help="seed of the first random / wide task (default 0)")
    ap.add_argument("--no-chapter", action="store_true", help="skip the chapter's task")
    ap.add_argument("--generations", type=int, default=20, help="SearchBudget.maxiter (default 20)")
    ap.add_argument("--popsize", type=int, default=10, help="SearchBudget.popsize (default 10)")
    ap.add_argument("--seed", type=int, default=0, help="SearchBudget.seed (default 0)")
    ap.add_argument("--polish-evals", type=int, default=600, help="SearchBudget.polish_evals (default 600)")
    ap.add_argument(
        "--repeats", type=int, default=1, help="runs of each search per task; the fastest counts (default 1)"
    )
    ap.add_argument("--json", metavar="PATH", help="also write the JSON to PATH")
    args = ap.parse_args()
    if min(args.tasks, args.wide, args.first_seed) < 0 or args.repeats < 1:
        ap.error("--tasks, --wide and --first-seed must be >= 0, --repeats >= 1")

    import numba

    from mk3s_gym.search import SearchBudget

    try:
        budget = SearchBudget(
            maxiter=args.generations, popsize=args.popsize, seed=args.seed, polish_evals=args.polish_evals
        )
    except ValueError as exc:
        ap.error(str(exc))
    tasks = _tasks(args.tasks, args.wide, args.first_seed, not args.no_chapter)
    if not tasks:
        ap.error("no tasks")
    _log("warming up (numba JIT) ...")
    _warm_up()
    rows: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []  # a search raised: not in the summary
    for i, (tid, task) in enumerate(tasks):
        order = [("one_by_one", one_by_one_search), ("batched", _batched), ("batched_whole", _batched_whole),
                 ("one_by_one_one_thread", one_by_one_one_thread)]  # fmt: skip
        if i % 2:
            order.reverse()
        row: dict[str, Any] = {"task_id": tid, "n_corners": len(task.corner_velocity), "loadavg_1": os.getloadavg()[0]}
        runs: dict[str, list[dict[str, Any]]] = {name: [] for name, _ in order}
        for _ in range(args.repeats):
            for name, fn in order:
                runs[name].append(_record(fn, task, budget))
        for name, rs in runs.items():
            # Each repeat gives the same settings (both are deterministic); the fastest repeat is
            # the one least slowed by other processes on a shared machine.
            row[name] = {**min(rs, key=lambda r: r["seconds"]), "seconds_each": [r["seconds"] for r in rs]}
            if any(r.get("reward") != rs[0].get("reward") for r in rs):
                row[name]["exception"] = "repeats gave different rewards"
        if any("exception" in row[name] for name, _ in order):
            failed.append(row)
            _log(f"[{i + 1}/{len(tasks)}] {tid}: {row}")
            continue
        row["speedup"] = row["one_by_one"]["seconds"] / row["batched"]["seconds"]
        row["speedup_one_thread"] = row["one_by_one_one_thread"]["seconds"] / row["batched"]["seconds"]
        row["speedup_early_stops"] = row["batched_whole"]["seconds"] / row["batched"]["seconds"]
        row["same_one_thread"] = all(
            row["one_by_one"][k] == row["one_by_one_one_thread"][k] for k in ("settings", "reward", "evaluations")
        )
        # Early stops change nothing: the same settings, reward and evaluations as whole runs.
        row["same_as_whole"] = all(
            row["batched"][k] == row["batched_whole"][k] for k in ("settings", "reward", "evaluations")
        )
        row["reward_gain"] = row["batched"]["reward"] - row["one_by_one"]["reward"]
        rows.append(row)
        _log(
            f"[{i + 1}/{len(tasks)}] {tid}: one-by-one {row['one_by_one']['seconds']:.2f} s "
            f"r={row['one_by_one']['reward']:.5f}, batched {row['batched']['seconds']:.2f} s "
            f"r={row['batched']['reward']:.5f}, x{row['speedup']:.2f}; one by one on one thread "
            f"{row['one_by_one_one_thread']['seconds']:.2f} s (x{row['speedup_one_thread']:.2f}); whole runs "
            f"{row['batched_whole']['seconds']:.2f} s (x{row['speedup_early_stops']:.2f}), "
            f"same result: {row['same_as_whole']}"
        )
    if not rows:
        sys.exit(f"every task failed: {failed}")
    med = statistics.median
    gains = [r["reward_gain"] for r in rows]
    summary = {
        "tasks": len(rows),
        "failed": [r["task_id"] for r in failed],
        "median_seconds_one_by_one": med(r["one_by_one"]["seconds"] for r in rows),
        "median_seconds_batched": med(r["batched"]["seconds"] for r in rows),
        "median_seconds_batched_whole": med(r["batched_whole"]["seconds"] for r in rows),
        "median_speedup": med(r["speedup"] for r in rows),
        "median_seconds_one_by_one_one_thread": med(r["one_by_one_one_thread"]["seconds"] for r in rows),
        "median_speedup_one_thread": med(r["speedup_one_thread"] for r in rows),
        "min_speedup_one_thread": min(r["speedup_one_thread"] for r in rows),
        "max_speedup_one_thread": max(r["speedup_one_thread"] for r in rows),
        "same_one_thread": sum(r["same_one_thread"] for r in rows),
        "median_speedup_early_stops": med(r["speedup_early_stops"] for r in rows),
        "same_as_whole": sum(r["same_as_whole"] for r in rows),
        "min_speedup": min(r["speedup"] for r in rows),
        "max_speedup": max(r["speedup"] for r in rows),
        "median_reward_one_by_one": med(r["one_by_one"]["reward"] for r in rows),
        "median_reward_batched": med(r["batched"]["reward"] for r in rows),
        "median_reward_gain": med(gains),
        "min_reward_gain": min(gains),
        "max_reward_gain": max(gains),
        "batched_not_below": sum(g >= 0.0 for g in gains),
        "constraints_kept_one_by_one": sum(r["one_by_one"]["constraints_kept"] for r in rows),
        "constraints_kept_batched": sum(r["batched"]["constraints_kept"] for r in rows),
    }
    result = {
        "benchmark": "bench_search",
        "repeats": args.repeats,
        "budget": {
            "maxiter": budget.maxiter,
            "popsize": budget.popsize,
            "seed": budget.seed,
            "polish_evals": budget.polish_evals,
        },
        "summary": summary,
        "tasks": rows,
        "failed": failed,
        "code": code_version(),
        "machine": machine_info(
            numpy=np.__version__,
            scipy=scipy.__version__,
            numba=numba.__version__,
            numba_threads=str(numba.get_num_threads()),
        ),
        "date": time.strftime("%Y-%m-%d"),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    _log(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
