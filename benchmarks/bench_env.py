"""Wall time of the environments against a fixed python-control workload, in one process.

What it measures
----------------
* ``reference``: python-control's ``input_output_response`` of **one saturating
  joint** (``control.nlsys``; states theta (rad), theta' (rad/s); input u (rad);
  ``theta'' = sat(Kv (Kp (u - theta) - theta'))`` with the chapter's Kp = Kv = 15 1/s
  and 0.72 rad/s^2) over **6 s at 1 kHz** (6001 points, solve_ivp's defaults) for a
  smooth 0.5 rad move.  The env calls are timed in bursts of ``--burst`` consecutive
  calls (default 4), as a loop of steps runs them, and one reference run is timed
  after every burst, interleaved, so machine load affects both alike; ratios use the
  medians over all timed calls.  The first call of a burst follows the reference's
  quarter second, with the caches and the second core gone cold: its median is
  reported too (``*_cold``); ``--burst 1`` times only such calls.
* ``single``: for each id, on ``gymnasium.make(id).unwrapped``, ``env.reset(seed=s+k)``
  and ``env.step(a)`` timed separately (a seeded uniform action).  Reported:
  median step, median reset, median reset + step, and ``reference / step`` and
  ``reference / (reset + step)``, and ``reset / step``; ``step_ms_cold`` and
  ``reset_plus_step_ms_cold``: the medians of the bursts' first calls.
* ``vector``: for each id, ``gymnasium.make_vec(id, num_envs=N,
  vectorization_mode="vector_entry_point")`` (default N = 16): the median time of
  one ``step`` of all N sub-envs (it autoresets each, SAME_STEP), divided by N,
  and ``reference / per-sub-env step`` (``per_sub_env_step_ms_cold``: the bursts'
  first steps).

Prints one JSON object on stdout; progress goes to stderr.
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
from common import code_version, machine_info


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _med_ms(xs: list[float]) -> float:
    return float(statistics.median(xs)) * 1e3


def reference_workload() -> Callable[[], object]:
    """One saturating joint under python-control, 6 s at 1 kHz (the module docstring's reference)."""
    import control

    kp, kv, lim = 15.0, 15.0, 0.72

    def upd(t: float, x: np.ndarray, u: np.ndarray, params: dict[str, float]) -> np.ndarray:
        return np.array([x[1], min(max(kv * (kp * (u[0] - x[0]) - x[1]), -lim), lim)])

    joint = control.nlsys(upd, None, inputs=1, outputs=2, states=2, name="joint")
    T = np.arange(6001) * 1.0e-3
    u = 0.5 * 0.5 * (1.0 - np.cos(np.pi * np.minimum(T / 3.0, 1.0)))  # a smooth 0.5 rad move in 3 s, then held

    def run() -> object:
        return control.input_output_response(joint, T, u, [0.0, 0.0])

    return run


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--steps", type=int, default=200, help="timed single-env steps per id (default 200)")
    ap.add_argument("--vector-steps", type=int, default=40, help="timed vector steps per id (default 40)")
    ap.add_argument("--num-envs", type=int, default=16, help="sub-envs of the vector env (default 16)")
    ap.add_argument("--burst", type=int, default=4, help="consecutive timed env calls per reference run (default 4)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the actions and resets (default 0)")
    ap.add_argument("--ids", nargs="+", default=None, metavar="ID", help="env ids (default: all of mk3s_gym.ENV_IDS)")
    args = ap.parse_args()
    if min(args.steps, args.vector_steps, args.num_envs, args.burst) < 1 or args.seed < 0:
        ap.error("--steps, --vector-steps, --num-envs and --burst must be >= 1, --seed >= 0")

    import gymnasium as gym
    import numba

    import mk3s_gym

    ids = list(args.ids) if args.ids else list(mk3s_gym.ENV_IDS)
    unknown = [i for i in ids if i not in mk3s_gym.ENV_IDS]
    if unknown:
        ap.error(f"unknown id {unknown[0]!r}; valid: {', '.join(mk3s_gym.ENV_IDS)}")

    ref = reference_workload()
    _log("warming up the python-control reference ...")
    for _ in range(2):
        ref()
    ref_all: list[float] = []

    def timed_ref() -> None:
        t0 = time.perf_counter()
        ref()
        ref_all.append(time.perf_counter() - t0)

    single: dict[str, dict[str, float]] = {}
    vector: dict[str, dict[str, float]] = {}
    rng = np.random.default_rng(args.seed)
    for env_id in ids:
        env = gym.make(env_id).unwrapped
        shape = env.action_space.shape
        _log(f"{env_id}: warm-up ...")
        for k in range(5):
            env.reset(seed=10_000_000 + k)
            env.step(rng.uniform(-1, 1, shape).astype(np.float32))
        steps: list[float] = []
        resets: list[float] = []
        refs0 = len(ref_all)
        gc.collect()
        _log(f"{env_id}: timing {args.steps} single steps (a reference run after every {args.burst}) ...")
        for k in range(args.steps):
            a = rng.uniform(-1, 1, shape).astype(np.float32)
            t0 = time.perf_counter()
            env.reset(seed=args.seed + k)
            t1 = time.perf_counter()
            env.step(a)
            t2 = time.perf_counter()
            resets.append(t1 - t0)
            steps.append(t2 - t1)
            if (k + 1) % args.burst == 0 or k + 1 == args.steps:
                timed_ref()
        both = [a + b for a, b in zip(resets, steps)]
        r_ms = _med_ms(ref_all[refs0:])
        single[env_id] = {
            "step_ms": _med_ms(steps),
            "reset_ms": _med_ms(resets),
            "reset_plus_step_ms": _med_ms(both),
            "reference_ms": r_ms,
            "speedup_step": r_ms / _med_ms(steps),
            "speedup_reset_plus_step": r_ms / _med_ms(both),
            "reset_over_step": _med_ms(resets) / _med_ms(steps),
            "step_ms_cold": _med_ms(steps[:: args.burst]),
            "reset_plus_step_ms_cold": _med_ms(both[:: args.burst]),
        }
        _log(f"  {json.dumps(single[env_id])}")
        env.close()

        venv = gym.make_vec(env_id, num_envs=args.num_envs, vectorization_mode="vector_entry_point")
        vshape = venv.action_space.shape
        venv.reset(seed=args.seed)
        for _ in range(3):
            venv.step(rng.uniform(-1, 1, vshape).astype(np.float32))
        vsteps: list[float] = []
        refs0 = len(ref_all)
        gc.collect()
        _log(f"{env_id}: timing {args.vector_steps} steps of {args.num_envs} sub-envs ...")
        for k in range(args.vector_steps):
            a = rng.uniform(-1, 1, vshape).astype(np.float32)
            t0 = time.perf_counter()
            venv.step(a)
            vsteps.append((time.perf_counter() - t0) / args.num_envs)
            if (k + 1) % args.burst == 0 or k + 1 == args.vector_steps:
                timed_ref()
        r_ms = _med_ms(ref_all[refs0:])
        vector[env_id] = {
            "num_envs": args.num_envs,
            "per_sub_env_step_ms": _med_ms(vsteps),
            "reference_ms": r_ms,
            "speedup_per_sub_env_step": r_ms / _med_ms(vsteps),
            "per_sub_env_step_ms_cold": _med_ms(vsteps[:: args.burst]),
        }
        _log(f"  {json.dumps(vector[env_id])}")
        venv.close()

    print(json.dumps({
        "benchmark": "bench_env",
        "reference": "control.input_output_response of one saturating joint (nlsys), 6 s at 1 kHz, solve_ivp defaults",
        "reference_median_ms": _med_ms(ref_all),
        "single": single,
        "vector": vector,
        "seed": args.seed,
        "burst": args.burst,
        "code": code_version(),
        "numba_threads": numba.get_num_threads(),
        "machine": machine_info(numpy=np.__version__, numba=numba.__version__, gymnasium=gym.__version__),
    }, indent=2))  # fmt: skip


if __name__ == "__main__":
    main()
