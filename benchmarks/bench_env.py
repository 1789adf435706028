"""Wall time of one ``env.step`` of each registered environment.

What it measures
----------------
For each id in ``mk3s_gym.ENV_IDS`` (``--ids`` to choose), on
``gymnasium.make(id).unwrapped`` (no wrappers, so no checker or time-limit
overhead):

* ``median_ms``, ``p10_ms``, ``p90_ms``, ``min_ms``: ``env.step(a)`` over
  ``--steps`` steps.  Before each step, untimed: ``env.reset(seed=seed + k)``
  (RandomPath draws a new task there) and ``a = env.action_space.sample()``,
  the action space seeded once with ``--seed``.  A sampled action is
  uniform over the whole box, so some settings are rejected by the planner
  (a line too short for its corner speeds; depending on the env version
  that step either skips the simulation or re-plans with lowered speeds);
  ``rejected_fraction`` says how many, and ``executed_median_ms`` is the
  median over the other steps only.
* ``target_ms`` / ``meets_target``: the median against the target
  (2 ms ChapterPath-v0, 5 ms RandomPath-v0).
* ``median_samples``: median number of simulated servo samples per simulated
  step (``env.last.run.t.size``; ``info["metrics"]`` does not hold it).
* ``reference``: the machine is shared and noisy, so a fixed workload is timed
  in the same process, interleaved with the steps (one reference run after
  each step): the chapter pipeline ``run_proposed(experiment_task(),
  safe_corner_velocity(task), compensator=comp)`` with a pre-designed
  compensator, as in ``bench_pipeline.py``.  ``ratio_to_reference`` is
  median(step) / median(reference), a load-independent number to compare
  across runs.

How
---
``time.perf_counter`` around each call, after a warm-up that triggers the
numba JIT (or loads its cache) on every kernel of the step.  Prints one JSON
object on stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import sys
import time

import numpy as np
from _common import code_version, machine_info

#: Target median step time (ms) per id.
TARGETS_MS = {"mk3s_gym/ChapterPath-v0": 2.0, "mk3s_gym/RandomPath-v0": 5.0}


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _stats_ms(samples_s: list[float]) -> dict[str, float]:
    ms = np.asarray(samples_s) * 1e3
    if ms.size == 0:
        nan = float("nan")
        return {"median_ms": nan, "p10_ms": nan, "p90_ms": nan, "min_ms": nan, "n": 0}
    p10, p90 = np.percentile(ms, [10, 90])
    return {
        "median_ms": float(statistics.median(ms)),
        "p10_ms": float(p10),
        "p90_ms": float(p90),
        "min_ms": float(ms.min()),
        "n": int(ms.size),
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--steps", type=int, default=500, help="timed steps per id (default 500)")
    ap.add_argument("--seed", type=int, default=0, help="action-space seed; reset k uses seed + k (default 0)")
    ap.add_argument(
        "--ids", nargs="+", default=None, metavar="ID", help="env ids to time (default: all of mk3s_gym.ENV_IDS)"
    )
    ap.add_argument("--warmup", type=int, default=20, help="untimed warm-up steps per id (default 20)")
    args = ap.parse_args()
    if args.steps < 1 or args.warmup < 1:
        ap.error("--steps and --warmup must be >= 1")
    if args.seed < 0:
        ap.error("--seed must be >= 0")

    t_import = time.perf_counter()
    import gymnasium as gym
    import numba

    import mk3s_gym
    from mk3s_gym.compensator import design
    from mk3s_gym.config import experiment_task
    from mk3s_gym.pipeline import run_proposed, safe_corner_velocity

    import_s = time.perf_counter() - t_import
    code = code_version()

    ids = list(args.ids) if args.ids else list(mk3s_gym.ENV_IDS)
    unknown = [i for i in ids if i not in mk3s_gym.ENV_IDS]
    if unknown:
        ap.error(f"unknown id {unknown[0]!r}; valid: {', '.join(mk3s_gym.ENV_IDS)}")

    ref_task = experiment_task()
    ref_vt = safe_corner_velocity(ref_task)
    ref_comp = design(ref_task.servo.kp, ref_task.servo.kv, ref_task.poles, ref_task.servo.ts)

    def reference() -> None:
        run_proposed(ref_task, ref_vt, compensator=ref_comp, name="proposed_safe")

    _log("warming up the reference workload ...")
    t0 = time.perf_counter()
    reference()
    first_ref_s = time.perf_counter() - t0
    for _ in range(5):
        reference()

    results: dict[str, dict[str, object]] = {}
    ref_all: list[float] = []
    for env_id in ids:
        env = gym.make(env_id).unwrapped
        # Warm-up: sampled actions from a different stream, so every kernel (planner, design,
        # servo, metrics) is compiled or loaded from the cache before timing.
        _log(f"{env_id}: warming up ({args.warmup} steps) ...")
        env.action_space.seed(args.seed + 1_000_003)
        t0 = time.perf_counter()
        env.reset(seed=args.seed + 1_000_003)
        env.step(env.action_space.sample())
        first_step_s = time.perf_counter() - t0
        for k in range(args.warmup):
            env.reset(seed=args.seed + 1_000_004 + k)
            env.step(env.action_space.sample())

        env.action_space.seed(args.seed)
        step_s: list[float] = []
        ref_s: list[float] = []
        executed_s: list[float] = []
        samples: list[int] = []
        rewards: list[float] = []
        rejected = 0
        gc.collect()
        _log(f"{env_id}: timing {args.steps} steps (interleaved with the reference) ...")
        tick = time.perf_counter()
        for k in range(args.steps):
            env.reset(seed=args.seed + k)
            a = env.action_space.sample()
            t0 = time.perf_counter()
            _, r, _, _, _ = env.step(a)
            dt = time.perf_counter() - t0
            step_s.append(dt)
            t0 = time.perf_counter()
            reference()
            ref_s.append(time.perf_counter() - t0)
            rewards.append(float(r))
            last = env.last
            run = None if last is None else last.run
            # A planner rejection: no run (older envs), or a run of the lowered speeds with an error.
            if run is None or getattr(last, "error", None) is not None:
                rejected += 1
            else:
                executed_s.append(dt)
            if run is not None:
                samples.append(int(run.t.size))
            if time.perf_counter() - tick > 5.0 or k + 1 == args.steps:
                tick = time.perf_counter()
                _log(f"  {k + 1}/{args.steps}: median so far {statistics.median(step_s) * 1e3:.3f} ms")
        env.close()

        st, rs, ex = _stats_ms(step_s), _stats_ms(ref_s), _stats_ms(executed_s)
        ref_all.extend(ref_s)
        target = TARGETS_MS.get(env_id)
        results[env_id] = {
            "median_ms": st["median_ms"],
            "p10_ms": st["p10_ms"],
            "p90_ms": st["p90_ms"],
            "min_ms": st["min_ms"],
            "target_ms": target,
            "meets_target": None if target is None else bool(st["median_ms"] <= target),
            "steps": args.steps,
            "rejected_fraction": rejected / args.steps,
            "executed_median_ms": ex["median_ms"],
            "executed_p90_ms": ex["p90_ms"],
            "median_samples": float(statistics.median(samples)) if samples else None,
            "median_reward": float(statistics.median(rewards)),
            "reference": rs,
            "ratio_to_reference": st["median_ms"] / rs["median_ms"],
            "first_step_including_jit_ms": first_step_s * 1e3,
        }
        _log(
            f"{env_id}: median {st['median_ms']:.3f} ms (p10 {st['p10_ms']:.3f}, p90 {st['p90_ms']:.3f}; "
            f"target {target} ms), reference {rs['median_ms']:.3f} ms, ratio {st['median_ms'] / rs['median_ms']:.3f}"
        )

    result = {
        "benchmark": "bench_env",
        "timed": "env.step(a) only, on gymnasium.make(id).unwrapped; reset and action sampling untimed",
        "reference_workload": (
            "run_proposed(experiment_task(), safe_corner_velocity(task), compensator=pre-designed), "
            "one run after each timed step"
        ),
        "code": code,
        "seed": args.seed,
        "steps": args.steps,
        "warmup": args.warmup,
        "envs": results,
        "summary": {
            env_id: {
                "median_ms": r["median_ms"],
                "target_ms": r["target_ms"],
                "meets_target": r["meets_target"],
                "ratio_to_reference": r["ratio_to_reference"],
            }
            for env_id, r in results.items()
        },
        "reference_overall": _stats_ms(ref_all),
        "reference_n_samples": int(run_proposed(ref_task, ref_vt, compensator=ref_comp).t.size),
        "first_reference_including_jit_ms": first_ref_s * 1e3,
        "import_s": import_s,
        "machine": machine_info(numpy=np.__version__, numba=numba.__version__, gymnasium=gym.__version__),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
