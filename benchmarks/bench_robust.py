"""Settings under gain mismatch: the nominal analytical rule against the robust one, on RobustPath-v0's draws.

What it measures
----------------
On held-out RandomPath-v1 test tasks ``random_task(TEST_TASK_SEED + i, V1_TASK_PARAMS)``,
i < ``--tasks`` (default 100), each setting runs on the task's M = 8 plant draws of
``mk3s_gym/RobustPath-v0`` (:func:`mk3s_gym.mismatch.draw_plants`: Kp and Kv within
+-f, f = ``--fraction``, default the env's 0.2; delays 0-2 samples), the saturating
servo.  Per setting:

* ``kept_rate``: the share of the task x draw runs that keep (5), (6) and (7);
* ``tasks_all_kept_rate``: the share of tasks whose 8 runs all keep them (the env's
  reward then pays no penalty);
* ``median_cycle_time_s``: the median over the task x draw runs (null if most never settle);
* ``cycle_ratio_vs_nominal``: the median over task x draws where both settle of its
  cycle time over the nominal analytical settings' on the same run.

Settings compared:

* ``nominal``: :func:`mk3s_gym.analytic.analytic_settings` (designed for the nominal servo);
* ``robust``: ``mk3s tune --robust f``'s settings (:func:`mk3s_gym.robust.robust_tune`: the
  robust rule, then :func:`mk3s_gym.robust.verify_robust` on its own 16 box-corner plants at a
  2-sample delay, the nominal analytical settings a back-off candidate; it never sees the env's
  draws), with ``verified_rate`` (tune's exit 0);
* ``policy_raw`` and ``policy_verified``: the shipped RandomPath-v1 corner policy's
  settings as proposed, and after :func:`~mk3s_gym.robust.verify_robust`'s back-off on
  the box corners (a learned policy trained on the nominal servo, made robust by
  verification only; no policy was trained on RobustPath-v0).

``robust_failures``: of the robust settings' failing runs, how many break (7) with
the largest contour error where the plan runs at >= 95 % of v_plan (a line at full
speed, which the planner runs there whatever the setting: no corner velocity
reaches it).

Prints one JSON object on stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from typing import Any

import numpy as np
from common import code_version, machine_info


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _kept(o: Any) -> bool:
    return all(o.metrics.satisfies.values())


def _median(xs: list[float]) -> float | None:
    if not xs:
        return None
    m = float(statistics.median(xs))
    return m if math.isfinite(m) else None


def _line_share(state: Any, settings: Any, plant: Any) -> bool:
    """Does this run's largest contour error sit where the plan runs at >= 95 % of v_plan?"""
    from mk3s_gym.core.functional import run_arrays
    from mk3s_gym.metrics import polyline_distance

    run = run_arrays(state, settings, plant=plant)
    task = state.task
    err = polyline_distance(run.p, np.ascontiguousarray(task.waypoints))
    i = int(np.argmax(err))
    planned = np.linalg.norm(np.diff(run.p_ref, axis=0), axis=1) / task.servo.ts
    v = float(planned[min(i, planned.size - 1)])
    return v >= 0.95 * task.planning_rated_velocity


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", type=int, default=100, help="held-out test tasks (default: %(default)s)")
    ap.add_argument("--start", type=int, default=0, help="first test task index (default: %(default)s)")
    ap.add_argument("--log", default=None, help="append one JSON line per task to this file")
    ap.add_argument("--fraction", type=float, default=0.2, help="gain uncertainty f of draws and rule")
    ap.add_argument("--no-policy", action="store_true", help="skip the shipped corner policy")
    args = ap.parse_args()

    import numba

    from mk3s_gym.analytic import analytic_settings
    from mk3s_gym.core import prepare, transition_batch
    from mk3s_gym.mismatch import ROBUST_V0_MISMATCH, MismatchParams, draw_plants
    from mk3s_gym.robust import robust_tune, verification_plants, verify_robust
    from mk3s_gym.robust_headroom import robust_task
    from mk3s_gym.tasks import TEST_TASK_SEED, V1_TASK_PARAMS, random_task

    policy = None
    if not args.no_policy:
        from mk3s_gym.policy import load_policy

        policy = load_policy(None)
    mm = MismatchParams(args.fraction, ROBUST_V0_MISMATCH.delays, ROBUST_V0_MISMATCH.draws)
    vplants = verification_plants(args.fraction)
    names = ["nominal", "robust"] + ([] if policy is None else ["policy_raw", "policy_verified"])
    runs: dict[str, list[list[Any]]] = {n: [] for n in names}
    verified = {"robust": 0, "policy_verified": 0}
    seconds: dict[str, list[float]] = {"nominal": [], "robust": [], "policy_verified": []}
    sims: list[int] = []
    line_fail = fail7 = 0
    t_all = time.perf_counter()
    for i in range(args.start, args.start + args.tasks):
        k = TEST_TASK_SEED + i
        task = random_task(k, V1_TASK_PARAMS)
        state = prepare(task)
        t0 = time.perf_counter()
        nominal = analytic_settings(task)[0]
        seconds["nominal"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        # tune --robust plans the task with the robust margins (mk3s_gym.robust_headroom) first.
        rtask = robust_task(task, args.fraction)
        rstate = prepare(rtask)
        _, ver = robust_tune(rtask, args.fraction, rstate)
        seconds["robust"].append(time.perf_counter() - t0)
        verified["robust"] += ver.verified
        sims.append(ver.simulations)
        chosen = {"nominal": nominal, "robust": ver.settings}
        if policy is not None:
            raw = policy.settings(task)
            t0 = time.perf_counter()
            pv = verify_robust(task, raw, vplants, state)
            seconds["policy_verified"].append(time.perf_counter() - t0)
            verified["policy_verified"] += pv.verified
            chosen.update(policy_raw=raw, policy_verified=pv.settings)
        plants = draw_plants(k, mm)
        m = len(plants)
        sets = [chosen[n] for n in names]
        states = [rstate if n == "robust" else state for n in names]
        outs = transition_batch(
            [st for st in states for _ in plants], [s for s in sets for _ in plants], plants=list(plants) * len(sets)
        )
        for j, n in enumerate(names):
            runs[n].append(outs[j * m : (j + 1) * m])
        for o, p in zip(runs["robust"][-1], plants):
            if not o.metrics.satisfies["tolerance"]:
                fail7 += 1
                line_fail += _line_share(rstate, o.executed, p)
        if args.log is not None:
            row = {n: {"kept": sum(map(_kept, runs[n][-1])), "cycles": [o.metrics.cycle_time_s for o in runs[n][-1]],
                       "satisfies": [dict(o.metrics.satisfies) for o in runs[n][-1]]} for n in names}  # fmt: skip
            row.update(task_seed=k, verified=bool(ver.verified), seconds=seconds["robust"][-1])
            with open(args.log, "a") as fh:
                fh.write(json.dumps(row) + "\n")
        _log(
            f"task {k}: kept " + ", ".join(f"{n} {sum(map(_kept, runs[n][-1]))}/{m}" for n in names)
            + f"; robust verified {ver.verified} ({ver.step}, {ver.simulations} sims, {seconds['robust'][-1]:.1f} s)"
        )  # fmt: skip
    wall = time.perf_counter() - t_all
    nominal_cycles = [o.metrics.cycle_time_s for task_runs in runs["nominal"] for o in task_runs]
    result: dict[str, Any] = {}
    for n in names:
        flat = [o for task_runs in runs[n] for o in task_runs]
        cycles = [o.metrics.cycle_time_s for o in flat]
        ratios = [c / c0 for c, c0 in zip(cycles, nominal_cycles) if math.isfinite(c) and math.isfinite(c0)]
        result[n] = {
            "kept_rate": sum(map(_kept, flat)) / len(flat),
            "tasks_all_kept_rate": sum(all(map(_kept, r)) for r in runs[n]) / len(runs[n]),
            "kept_by_constraint": {
                c: sum(o.metrics.satisfies[c] for o in flat) / len(flat)
                for c in ("acceleration", "velocity", "tolerance")
            },
            "median_cycle_time_s": _median(cycles),
            "cycle_ratio_vs_nominal": _median(ratios),
            "settled_runs": sum(math.isfinite(c) for c in cycles),
        }
    result["robust"]["verified_rate"] = verified["robust"] / args.tasks
    result["robust"]["median_simulations"] = statistics.median(sims)
    result["robust"]["median_seconds"] = statistics.median(seconds["robust"])
    result["nominal"]["median_seconds"] = statistics.median(seconds["nominal"])
    if policy is not None:
        result["policy_verified"]["verified_rate"] = verified["policy_verified"] / args.tasks
        result["policy_verified"]["median_seconds"] = statistics.median(seconds["policy_verified"])
    doc = {
        "benchmark": "bench_robust",
        "command": "python benchmarks/bench_robust.py " + " ".join(sys.argv[1:]),
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
        "tasks": args.tasks,
        "task_seeds": [TEST_TASK_SEED + args.start, TEST_TASK_SEED + args.start + args.tasks - 1],
        "mismatch": {"fraction": mm.fraction, "delays": list(mm.delays), "draws": mm.draws},
        "task_draws": args.tasks * mm.draws,
        "settings": result,
        "robust_failures": {"tolerance_broken": fail7, "at_line_speed": line_fail},
        "wall_seconds": wall,
        "code": code_version(),
        "machine": machine_info(numba=numba.__version__, threads=str(numba.get_num_threads())),
    }
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
