"""Wall time of the chapter's experiment pipeline and of its servo simulation.

What it measures
----------------
* ``pipeline_median_ms``: one full ``run_proposed(task, safe_corner_velocity(task),
  compensator=comp)`` on the chapter's experiment task: plan the realizable
  trajectory, run the pre-designed compensator over it, simulate the saturating
  servo and compute the metrics.
* ``pipeline_with_design_median_ms``: the same run with the compensator designed
  inside it (``run_proposed(task, vt)``, python-control ``sample_system`` per joint).
* ``servo_median_ms``: only ``simulate(res.u, task.servo, th0=res.q_ref[0])``
  (the numba kernel of ``mk3s_gym.servo``) over ``n_samples`` samples.
* ``python_control_median_ms``: the same servo as a python-control nonlinear
  system (``control.nlsys``; states th, thd of each joint, input u (3),
  ``thdd = clip(Kv (Kp (u - th) - thd), -lim, lim)``) run with
  ``control.input_output_response`` over the same time grid, with the time grid
  passed as is.  python-control then interpolates ``u`` *linearly* between the
  sample instants instead of holding it (ZOH): that is the same input advanced by
  about ts/2, so its joint angles lead by about ``max|thd| ts / 2``; the JSON
  reports that expected offset next to ``max_abs_theta_diff_rad``.
* ``stage_medians_ms``: the stages of ``run_proposed`` timed one by one (plan,
  sample, compensate, simulate, and the compensator design); the rest is the
  forward kinematics, the metrics and overhead.
* ``zoh_check`` (once, untimed repeats; skip with ``--no-zoh-check``): the same
  python-control system fed a staircase input (each sample held until 1 ns
  before the next instant) and tight solver tolerances, so it integrates the
  genuine zero-order hold.  Its max |th difference| from ``simulate`` checks
  the numba kernel itself.

How
---
``time.perf_counter`` around each call, after a warm-up that triggers the numba
JIT (or loads its cache) and python-control's imports.  Medians over
``--repeats`` runs (min and the interquartile range are reported too, since the
machine is shared and noisy).  The python-control run is slow, so it is timed
over ``--pc-repeats`` runs only.  Prints one JSON object on stdout; progress
goes to stderr.
"""

from __future__ import annotations

import argparse
import gc
import json
import statistics
import sys
import time

import numpy as np
from common import machine_info


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _stats_ms(samples_s: list[float]) -> dict[str, float]:
    ms = np.asarray(samples_s) * 1e3
    q1, q3 = np.percentile(ms, [25, 75])
    return {
        "median_ms": float(statistics.median(ms)),
        "min_ms": float(ms.min()),
        "q1_ms": float(q1),
        "q3_ms": float(q3),
        "n": int(ms.size),
    }


def _time(fn, repeats: int) -> list[float]:  # type: ignore[no-untyped-def]
    out = []
    gc.collect()
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--repeats", type=int, default=100, help="timed runs of the pipeline and of the servo (default 100)"
    )
    ap.add_argument("--pc-repeats", type=int, default=3, help="timed runs of the python-control simulation (default 3)")
    ap.add_argument(
        "--rtol", type=float, default=1e-6, help="solve_ivp rtol of the timed python-control run (default 1e-6)"
    )
    ap.add_argument(
        "--atol", type=float, default=1e-9, help="solve_ivp atol of the timed python-control run (default 1e-9)"
    )
    ap.add_argument(
        "--no-zoh-check",
        action="store_true",
        help="skip the one-off staircase (true ZOH) python-control run (~10-20 s)",
    )
    args = ap.parse_args()
    if args.repeats < 1 or args.pc_repeats < 1:
        ap.error("--repeats and --pc-repeats must be >= 1")

    t_import = time.perf_counter()
    import control
    import numba

    from mk3s_gym.compensator import design
    from mk3s_gym.config import experiment_task
    from mk3s_gym.pipeline import run_proposed, safe_corner_velocity, sample_grid
    from mk3s_gym.planner import plan
    from mk3s_gym.servo import simulate

    import_s = time.perf_counter() - t_import

    task = experiment_task()
    vt = safe_corner_velocity(task)
    comp = design(task.servo.kp, task.servo.kv, task.poles, task.servo.ts)

    # Warm-up: numba JIT / cache load of every kernel on the path.
    _log("warming up (numba JIT) ...")
    t0 = time.perf_counter()
    res = run_proposed(task, vt, compensator=comp, name="proposed_safe")
    first_run_s = time.perf_counter() - t0
    for _ in range(3):
        res = run_proposed(task, vt, compensator=comp, name="proposed_safe")
        run_proposed(task, vt)
        simulate(res.u, task.servo, th0=res.q_ref[0])

    _log(f"timing the pipeline x{args.repeats} ...")
    pipe = _time(lambda: run_proposed(task, vt, compensator=comp, name="proposed_safe"), args.repeats)
    _log(f"timing the pipeline with design x{args.repeats} ...")
    pipe_d = _time(lambda: run_proposed(task, vt, name="proposed_safe"), args.repeats)

    # Where the pipeline's time goes (same calls as run_proposed; "rest" is FK + metrics + overhead).
    _log(f"timing the stages x{args.repeats} ...")
    pin = task.planner_input(vt)
    traj = plan(pin)
    tgrid = sample_grid(traj.duration, task.servo.ts)
    smp = traj.sample(tgrid)
    u_st = comp.apply(smp.q)
    stages = {
        "plan": _stats_ms(_time(lambda: plan(task.planner_input(vt)), args.repeats))["median_ms"],
        "sample": _stats_ms(_time(lambda: traj.sample(tgrid), args.repeats))["median_ms"],
        "compensate": _stats_ms(_time(lambda: comp.apply(smp.q), args.repeats))["median_ms"],
        "simulate": _stats_ms(_time(lambda: simulate(u_st, task.servo, th0=smp.q[0]), args.repeats))["median_ms"],
        "design": _stats_ms(
            _time(lambda: design(task.servo.kp, task.servo.kv, task.poles, task.servo.ts), args.repeats)
        )["median_ms"],
    }

    u = res.u
    th0 = res.q_ref[0]
    T = res.t
    n = int(u.shape[0])
    _log(f"timing the servo simulation x{args.repeats} ({n} samples) ...")
    serv = _time(lambda: simulate(u, task.servo, th0=th0), args.repeats)
    ref = simulate(u, task.servo, th0=th0)

    # python-control: the same saturating servo as a nonlinear I/O system.
    kp = np.asarray(task.servo.kp, dtype=float)
    kv = np.asarray(task.servo.kv, dtype=float)
    lim = np.asarray(task.servo.accel_limit, dtype=float)

    def updfcn(t, x, uu, params):  # type: ignore[no-untyped-def]
        th, thd = x[:3], x[3:]
        return np.concatenate((thd, np.clip(kv * (kp * (uu - th) - thd), -lim, lim)))

    servo_sys = control.nlsys(
        updfcn, None, inputs=["u1", "u2", "u3"], outputs=6,
        states=["th1", "th2", "th3", "thd1", "thd2", "thd3"], name="servo",
    )  # fmt: skip
    X0 = np.concatenate((th0, np.zeros(3)))
    ivp = {"rtol": args.rtol, "atol": args.atol}

    def run_pc():  # type: ignore[no-untyped-def]
        return control.input_output_response(servo_sys, T, u.T, X0, solve_ivp_kwargs=ivp)

    _log("python-control warm-up ...")
    out = run_pc()
    _log(f"timing python-control x{args.pc_repeats} ...")
    pc = _time(run_pc, args.pc_repeats)
    th_pc = np.asarray(out.states[:3]).T
    diff = float(np.max(np.abs(th_pc - ref.th)))
    expected_offset = float(np.max(np.abs(ref.thd)) * task.servo.ts / 2.0)

    zoh = None
    if not args.no_zoh_check:
        _log("python-control staircase (true ZOH) check, once ...")
        eps = 1e-9
        T2 = np.empty(2 * n - 1)
        T2[0::2] = T
        T2[1::2] = T[1:] - eps
        U2 = np.empty((2 * n - 1, 3))
        U2[0::2] = u
        U2[1::2] = u[:-1]
        ivp_z = {"rtol": 1e-8, "atol": 1e-11}
        t0 = time.perf_counter()
        outz = control.input_output_response(servo_sys, T2, U2.T, X0, solve_ivp_kwargs=ivp_z, evaluation_times=T)
        zs = time.perf_counter() - t0
        th_z = np.asarray(outz.states[:3]).T
        zoh = {
            "input": "staircase: each u[k] held until 1 ns before t[k+1] (T doubled), evaluated at the original T",
            "solve_ivp": {"method": "RK45", **ivp_z},
            "wall_time_ms_single_run": zs * 1e3,
            "max_abs_theta_diff_rad": float(np.max(np.abs(th_z - ref.th))),
        }

    pipe_s, pipe_d_s, serv_s, pc_s = _stats_ms(pipe), _stats_ms(pipe_d), _stats_ms(serv), _stats_ms(pc)
    result = {
        "benchmark": "bench_pipeline",
        "task": "experiment_task() (configs/experiment.yaml), corner velocity = safe_corner_velocity(task)",
        "corner_velocity_mps": list(vt),
        "n_samples": n,
        "sample_time_s": task.servo.ts,
        "simulated_time_s": float(T[-1]),
        "repeats": args.repeats,
        "pc_repeats": args.pc_repeats,
        "pipeline_median_ms": pipe_s["median_ms"],
        "pipeline_with_design_median_ms": pipe_d_s["median_ms"],
        "servo_median_ms": serv_s["median_ms"],
        "python_control_median_ms": pc_s["median_ms"],
        "speedup": pc_s["median_ms"] / serv_s["median_ms"],
        "max_abs_theta_diff_rad": diff,
        "input_interpolation": (
            "linear: time grid passed as is, python-control interpolates U linearly between samples "
            "(not a ZOH; equals the held input advanced by ~ts/2)"
        ),
        "expected_linear_vs_zoh_offset_rad": expected_offset,
        "python_control_solver": {"method": "RK45", **ivp},
        "zoh_check": zoh,
        "stage_medians_ms": {
            **stages,
            "rest_fk_metrics_overhead": pipe_s["median_ms"]
            - (stages["plan"] + stages["sample"] + stages["compensate"] + stages["simulate"]),
        },
        "stats": {
            "pipeline": pipe_s,
            "pipeline_with_design": pipe_d_s,
            "servo": serv_s,
            "python_control": pc_s,
        },
        "first_run_including_jit_ms": first_run_s * 1e3,
        "import_s": import_s,
        "run_metrics": {
            "saturated_fraction": float(res.metrics.saturated_fraction),
            "max_contour_error_m": float(res.metrics.max_contour_error_m),
            "cycle_time_s": float(res.metrics.cycle_time_s),
        },
        "machine": machine_info(numpy=np.__version__, numba=numba.__version__, control=control.__version__),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
