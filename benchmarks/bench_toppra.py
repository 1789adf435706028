"""Duration of the realizable trajectory against the time optimum (toppra) on the same path.

What it measures
----------------
On ``--tasks`` random tasks of the wide distribution (``mk3s_gym.tasks.WIDE_TASK_PARAMS``:
1-15 corners of 10-179 deg, segments of 1-25 cm, v_r 0.05-0.3 m/s, per-joint limits
0.3-2 rad/s^2, so many lines the joints cannot hold at v_r and arcs that must shrink),
each at its analytical corner velocities: does it plan, and how does its duration compare
with toppra's time-optimal retiming of the same rounded path under the same limits?
Median and maximum of ``ratio = realizable / toppra`` are reported, with each task's
own limit checks.

For the chapter's experiment task, in more detail, two corner-velocity settings:

* ``safe``: ``safe_corner_velocity(task)`` (each v_t lowered to its kinematic limit);
* ``chapter``: ``task.corner_velocity`` (0.02 m/s, above the kinematic limit).

For each, ``traj = plan(task.planner_input(vt))`` gives ``realizable_duration_s``.
The same rounded geometric path is rebuilt: line from the start to the first arc
entry, the arcs of ``traj.corners``, lines from each arc exit to the next arc
entry, and the last line to the end.  It is parameterised by Cartesian arc
length s (m), and toppra computes the time-optimal motion along it under the
planner's constraints:

* joint acceleration ``|qdd_j| <= task.planning_accel_limit[j]``
  (``JointAccelerationConstraint``, interpolation discretisation);
* Cartesian speed ``ds/dt <= task.planning_rated_velocity`` on lines and ``<=``
  the arc's ``CartesianPiece.speed`` on each arc.  s is appended to the path as
  a 4th coordinate (``[q1, q2, q3, s]``) and ``JointVelocityConstraintVarying``
  bounds its rate (huge bounds on q1..q3); the acceleration limit of the 4th
  coordinate is huge.  Arc boundaries are gridpoints and take the lower
  (arc) limit;
* at rest at both ends (``compute_trajectory(0, 0)``), ``ParametrizeConstAccel``.

Path representation.  The primary toppra path is *exact*: q(s), q'(s), q''(s)
come from the analytic Cartesian geometry through the package's
``joint_motion`` (IK, ``q' = J^-1 p'``, ``q'' = J^-1 (p'' - Jdot q')``), so the
curvature jump at each arc boundary is represented exactly.  A cross-check uses
``toppra.SplineInterpolator`` on dense IK samples (every 0.5 mm on lines, about
0.05 mm on arcs), which is what one would do without the analytic path; its
cubic spline smooths the curvature jumps.

Verification.  Each toppra result is sampled every 0.1 ms.  s, ds/dt, d2s/dt2
are read from the 4th coordinate and the joint accelerations are recomputed on
the exact path (``q' sdd + q'' sd^2``); the Cartesian speed is ``|J qd|`` from
the output joint trajectory.  Both are reported against the limits, as are the
realizable trajectory's own.  ``within_10_percent`` is ``ratio <= 1.10`` with
``ratio = realizable / toppra``.  A convergence check repeats the exact solve
with half, twice and four times the uniform gridpoints.

Prints one JSON object on stdout; progress goes to stderr.  ``--repeats`` sets
how many times the primary toppra solve is timed (median reported).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import math
import os
import platform
import statistics
import sys
import time

import numpy as np


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


BIG = 1.0e6  # "unbounded" limits for the coordinates a constraint should not touch


class RoundedPath:
    """The realizable trajectory's geometric path, by Cartesian arc length s (m)."""

    def __init__(self, traj, waypoints, arm, v_line: float) -> None:  # type: ignore[no-untyped-def]
        self.arm = arm
        arc_speed = {pc.label: float(pc.speed) for pc in traj.pieces if pc.label.startswith("corner-")}
        self.segs: list[dict] = []
        s = 0.0
        p_from = np.asarray(waypoints[0], dtype=float)

        def add_line(a, b):  # type: ignore[no-untyped-def]
            nonlocal s
            L = float(np.linalg.norm(b - a))
            self.segs.append({"kind": "line", "s0": s, "L": L, "a": a.copy(), "d": (b - a) / L, "vmax": v_line})
            s += L

        for g in traj.corners:
            add_line(p_from, g.start)
            self.segs.append({"kind": "arc", "s0": s, "L": float(g.length), "g": g,
                              "vmax": arc_speed[f"corner-{g.index}"]})  # fmt: skip
            s += float(g.length)
            p_from = g.end
        add_line(p_from, np.asarray(waypoints[-1], dtype=float))
        self.length = s
        self.s0 = np.array([sg["s0"] for sg in self.segs])
        self.bounds = np.concatenate((self.s0, [s]))
        self.vmax = np.array([sg["vmax"] for sg in self.segs])
        self.is_arc = np.array([sg["kind"] == "arc" for sg in self.segs])

    def seg_index(self, s):  # type: ignore[no-untyped-def]
        return np.clip(np.searchsorted(self.s0, s, side="right") - 1, 0, len(self.segs) - 1)

    def eval_index(self, s, tol: float = 1e-12):  # type: ignore[no-untyped-def]
        """Segment used to evaluate s: at a line/arc boundary always the arc.

        p'' jumps at each arc boundary and toppra evaluates the path once per
        gridpoint, so a boundary gridpoint takes the arc's (binding) side, and
        :meth:`gridpoints` adds a point just outside the arc for the line's side.
        """
        idx = self.seg_index(s)
        prev = np.maximum(idx - 1, 0)
        at_exit = (np.abs(s - self.s0[idx]) <= tol) & (idx > 0) & self.is_arc[prev] & ~self.is_arc[idx]
        return np.where(at_exit, prev, idx)

    def cartesian(self, s):  # type: ignore[no-untyped-def]
        """p(s), p'(s) (unit tangent) and p''(s) (curvature vector), each (N, 3)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        idx = self.eval_index(s)
        p, t, k = np.empty((s.size, 3)), np.empty((s.size, 3)), np.zeros((s.size, 3))
        for i, sg in enumerate(self.segs):
            m = idx == i
            if not np.any(m):
                continue
            u = np.clip(s[m] - sg["s0"], 0.0, sg["L"])
            if sg["kind"] == "line":
                p[m] = sg["a"] + u[:, None] * sg["d"]
                t[m] = sg["d"]
            else:
                g = sg["g"]
                phi = u / g.radius
                p[m] = g.point(phi)
                t[m] = g.tangent(phi)
                k[m] = (g.center - p[m]) / g.radius**2
        return p, t, k

    def joint(self, s):  # type: ignore[no-untyped-def]
        """q(s), q'(s), q''(s) (rad, rad/m, rad/m^2), each (N, 3), exact."""
        from mk3s_gym.planner import joint_motion

        p, t, k = self.cartesian(s)
        return joint_motion(p, t, k, self.arm)

    def speed_limit(self, s, tol: float = 1e-12):  # type: ignore[no-untyped-def]
        """Cartesian speed limit (m/s) at s; at a segment boundary the lower of the two sides."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        lo = self.seg_index(s - tol)
        hi = self.seg_index(s + tol)
        return np.minimum(self.vmax[lo], self.vmax[hi])

    def gridpoints(self, n: int, min_per_arc: int = 64, delta: float = 1e-6):  # type: ignore[no-untyped-def]
        """Uniform grid, plus >= min_per_arc intervals per arc, the boundaries, and a
        point ``delta`` (m) outside each arc boundary (the line's side of the jump)."""
        g = [np.linspace(0.0, self.length, n)]
        side = []
        for sg in self.segs:
            if sg["kind"] == "arc":
                a, b = sg["s0"], sg["s0"] + sg["L"]
                g.append(np.linspace(a, b, min_per_arc + 1))
                side += [a - delta, b + delta]
        g.append(self.bounds)
        grid = np.unique(np.concatenate(g))
        # Drop uniform points within 2 delta of a boundary, then add the side points.
        near = np.min(np.abs(grid[:, None] - self.bounds[None, :]), axis=1)
        isb = np.isin(grid, self.bounds)
        grid = np.unique(np.concatenate((grid[(near > 2 * delta) | isb], side)))
        keep = np.concatenate(([True], np.diff(grid) > 1e-12))
        grid = grid[keep]
        grid[0], grid[-1] = 0.0, self.length
        return grid

    def dense_samples(self, line_step: float = 5e-4, arc_step: float = 5e-5):  # type: ignore[no-untyped-def]
        out = []
        for sg in self.segs:
            step = line_step if sg["kind"] == "line" else arc_step
            m = max(4 if sg["kind"] == "arc" else 1, int(np.ceil(sg["L"] / step)))
            out.append(sg["s0"] + np.linspace(0.0, sg["L"], m + 1))
        s = np.unique(np.concatenate(out))
        keep = np.concatenate(([True], np.diff(s) > 1e-12))
        return s[keep]


def make_exact_path(rp: RoundedPath):  # type: ignore[no-untyped-def]
    from toppra.interpolator import AbstractGeometricPath

    class ExactPath(AbstractGeometricPath):
        """[q1, q2, q3, s] as functions of s, from the analytic geometry."""

        def __call__(self, path_positions, order: int = 0):  # type: ignore[no-untyped-def]
            scalar = np.ndim(path_positions) == 0
            s = np.atleast_1d(np.asarray(path_positions, dtype=float))
            q, q1, q2 = rp.joint(s)
            if order == 0:
                out = np.column_stack((q, s))
            elif order == 1:
                out = np.column_stack((q1, np.ones_like(s)))
            elif order == 2:
                out = np.column_stack((q2, np.zeros_like(s)))
            else:
                raise ValueError(f"order {order} not supported")
            return out[0] if scalar else out

        @property
        def dof(self) -> int:
            return 4

        @property
        def path_interval(self):  # type: ignore[no-untyped-def]
            return np.array([0.0, rp.length])

    return ExactPath()


def make_spline_path(rp: RoundedPath):  # type: ignore[no-untyped-def]
    import toppra

    from mk3s_gym.arm import ik

    s = rp.dense_samples()
    p, _, _ = rp.cartesian(s)
    q = ik(p, rp.arm)
    path = toppra.SplineInterpolator(s, np.column_stack((q, s)))
    path._n_samples = int(s.size)  # for the report only
    return path


def solve(path, rp: RoundedPath, alim, grid):  # type: ignore[no-untyped-def]
    import toppra.algorithm as ta
    import toppra.constraint as constraint

    a = np.array([[-alim[0], alim[0]], [-alim[1], alim[1]], [-alim[2], alim[2]], [-BIG, BIG]])
    pc_acc = constraint.JointAccelerationConstraint(
        a, discretization_scheme=constraint.DiscretizationType.Interpolation
    )

    def vlim(s):  # type: ignore[no-untyped-def]
        v = float(rp.speed_limit(s)[0])
        return np.array([[-BIG, BIG], [-BIG, BIG], [-BIG, BIG], [-v, v]])

    pc_vel = constraint.JointVelocityConstraintVarying(vlim)
    inst = ta.TOPPRA([pc_vel, pc_acc], path, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    t0 = time.perf_counter()
    out = inst.compute_trajectory(0, 0)
    el = time.perf_counter() - t0
    if out is None:
        raise RuntimeError("toppra failed to parametrize the path")
    return out, el


def verify_toppra(out, rp: RoundedPath, alim, dt: float = 1e-4) -> dict:  # type: ignore[no-untyped-def]
    """Check a toppra trajectory against the exact path and the limits."""
    from mk3s_gym import kinematics

    T = float(out.duration)
    t = np.linspace(0.0, T, int(np.ceil(T / dt)) + 1)
    x, xd, xdd = out(t, 0), out(t, 1), out(t, 2)
    s, sd, sdd = x[:, 3], xd[:, 3], xdd[:, 3]
    s = np.clip(s, 0.0, rp.length)
    _, q1, q2 = rp.joint(s)
    qdd_exact = q1 * sdd[:, None] + q2 * (sd**2)[:, None]
    a = np.asarray(alim)
    ratio_exact = np.max(np.abs(qdd_exact), axis=0) / a
    ratio_self = np.max(np.abs(xdd[:, :3]), axis=0) / a
    _, v = kinematics.fk_velocity(
        np.ascontiguousarray(x[:, :3]), np.ascontiguousarray(xd[:, :3]), np.asarray(rp.arm.links, float)
    )
    speed = np.linalg.norm(v, axis=1)
    vl = rp.speed_limit(s)
    on_arc = np.array([rp.segs[i]["kind"] == "arc" for i in rp.seg_index(s)])
    # Positions: how far the output joint path strays from the exact path (matters for the spline).
    q_exact, _, _ = rp.joint(s)
    return {
        "max_abs_qdd_over_limit_per_joint": ratio_exact.tolist(),
        "max_abs_qdd_over_limit": float(ratio_exact.max()),
        "max_abs_qdd_over_limit_own_path_per_joint": ratio_self.tolist(),
        "max_cartesian_speed_mps": float(speed.max()),
        "max_speed_over_limit": float(np.max(speed / vl)),
        "max_speed_on_arcs_mps": float(speed[on_arc].max()) if on_arc.any() else None,
        "max_ds_dt_over_limit": float(np.max(sd / vl)),
        "max_abs_q_minus_exact_path_rad": float(np.max(np.abs(x[:, :3] - q_exact))),
        "final_s_m": float(x[-1, 3]),
        "start_end_speed_mps": [float(speed[0]), float(speed[-1])],
        "sample_dt_s": dt,
    }


def verify_realizable(traj, rp: RoundedPath, alim, dt: float = 1e-4) -> dict:  # type: ignore[no-untyped-def]
    t = np.linspace(0.0, traj.duration, int(np.ceil(traj.duration / dt)) + 1)
    smp = traj.sample(t)
    a = np.asarray(alim)
    ratio = np.max(np.abs(smp.qdd), axis=0) / a
    labels = smp.labels
    arc = np.char.startswith(labels.astype(str), "corner-")
    lim = np.where(arc, 0.0, rp.segs[0]["vmax"])
    arc_v = {f"corner-{sg['g'].index}": sg["vmax"] for sg in rp.segs if sg["kind"] == "arc"}
    for lab, v in arc_v.items():
        lim[labels == lab] = v
    by_piece = {lab: float(np.max(np.abs(smp.qdd[labels == lab]) / a)) for lab in dict.fromkeys(labels.tolist())}
    return {
        "max_abs_qdd_over_limit_per_joint": ratio.tolist(),
        "max_abs_qdd_over_limit": float(ratio.max()),
        "max_abs_qdd_over_limit_by_piece_label": by_piece,
        "max_cartesian_speed_mps": float(smp.speed.max()),
        "max_speed_over_limit": float(np.max(smp.speed / lim)),
        "path_length_from_speed_m": float(np.trapezoid(smp.speed, t)),
        "sample_dt_s": dt,
    }


def run_case(name: str, task, vt, n_grid: int, repeats: int) -> dict:  # type: ignore[no-untyped-def]
    from mk3s_gym.planner import plan

    traj = plan(task.planner_input(tuple(vt)))
    alim = task.planning_accel_limit
    rp = RoundedPath(traj, task.waypoints, task.arm, task.planning_rated_velocity)
    grid = rp.gridpoints(n_grid)
    exact = make_exact_path(rp)
    _log(f"[{name}] toppra, exact path, {grid.size} gridpoints ...")
    out, el = solve(exact, rp, alim, grid)
    times = [el]
    for _ in range(repeats - 1):
        times.append(solve(exact, rp, alim, grid)[1])
    T_opt = float(out.duration)
    conv = []
    for n in (n_grid // 2, 2 * n_grid, 4 * n_grid):
        _log(f"[{name}] convergence run with {n} uniform gridpoints ...")
        g = rp.gridpoints(n)
        o, _ = solve(exact, rp, alim, g)
        conv.append({"gridpoints": int(g.size), "toppra_duration_s": float(o.duration),
                     "ratio": traj.duration / float(o.duration)})  # fmt: skip
    _log(f"[{name}] cross-check: SplineInterpolator on dense IK samples ...")
    spath = make_spline_path(rp)
    out_sp, _ = solve(spath, rp, alim, grid)
    _log(f"[{name}] verifying ...")
    real = traj.duration
    # Time spent on each geometric segment (line, arc, ...) by both motions.
    tt = np.linspace(0.0, float(out.duration), 200001)
    ss = np.maximum.accumulate(out(tt)[:, 3])
    t_b_opt = np.interp(rp.bounds, ss, tt)
    t_b_opt[0], t_b_opt[-1] = 0.0, float(out.duration)
    arcs = [pc for pc in traj.pieces if pc.label.startswith("corner-")]
    t_b_real = [0.0]
    for pc in arcs:
        t_b_real += [pc.t0, pc.t0 + pc.duration]
    t_b_real.append(real)
    seg_times = {
        "kinds": [sg["kind"] for sg in rp.segs],
        "realizable_s": np.diff(t_b_real).tolist(),
        "toppra_s": np.diff(t_b_opt).tolist(),
    }
    ratio = real / T_opt
    return {
        "corner_velocity_requested_mps": [float(v) for v in vt],
        "arc_speed_mps": [float(sg["vmax"]) for sg in rp.segs if sg["kind"] == "arc"],
        "line_speed_limit_mps": float(task.planning_rated_velocity),
        "accel_limit_radps2": list(alim),
        "path_length_m": rp.length,
        "segments": [{"kind": sg["kind"], "s0_m": sg["s0"], "length_m": sg["L"]} for sg in rp.segs],
        "realizable_duration_s": real,
        "toppra_duration_s": T_opt,
        "ratio": ratio,
        "within_10_percent": bool(ratio <= 1.10),
        "segment_durations": seg_times,
        "toppra_gridpoints": int(grid.size),
        "toppra_solve_median_ms": statistics.median(times) * 1e3,
        "toppra_checks": verify_toppra(out, rp, alim),
        "realizable_checks": verify_realizable(traj, rp, alim),
        "convergence": conv,
        "spline_cross_check": {
            "spline_samples": spath._n_samples,
            "gridpoints": int(grid.size),
            "toppra_duration_s": float(out_sp.duration),
            "ratio": real / float(out_sp.duration),
            "checks_on_exact_path": verify_toppra(out_sp, rp, alim),
        },
    }


def run_random_task(seed: int, n_grid: int) -> dict:  # type: ignore[type-arg]
    """One task of the wide distribution at its analytical corner velocities against toppra."""
    from mk3s_gym.analytic import analytic_corner_velocity
    from mk3s_gym.planner import ProfiledLinePiece, path_geometry, plan
    from mk3s_gym.tasks import WIDE_TASK_PARAMS, random_task

    task = random_task(seed, WIDE_TASK_PARAMS)
    row: dict = {"seed": seed, "corners": len(task.waypoints) - 2}  # type: ignore[type-arg]
    try:
        vt = analytic_corner_velocity(task)
        geometry = path_geometry(task.planner_input())
        traj = plan(task.planner_input(vt), geometry)
    except ValueError as exc:
        row.update(planned=False, error=str(exc))
        return row
    alim = task.planning_accel_limit
    rp = RoundedPath(traj, task.waypoints, task.arm, task.planning_rated_velocity)
    grid = rp.gridpoints(max(n_grid, int(rp.length / 5e-4)))
    out, el = solve(make_exact_path(rp), rp, alim, grid)
    real = verify_realizable(traj, rp, alim)
    top = verify_toppra(out, rp, alim)
    betas = [math.degrees(g.beta) for g in traj.corners]
    row.update(
        planned=True,
        rated_velocity_mps=task.rated_velocity,
        accel_limit_radps2=list(task.servo.accel_limit),
        interior_angle_deg_range=[min(betas), max(betas)] if betas else None,
        shrunk_arcs=sum(g.deviation < task.tolerance * (1 - task.tolerance_margin) * (1 - 1e-9) for g in traj.corners),
        profile_lines=sum(not line.holds_rated for line in geometry.lines),
        lines=len(geometry.lines),
        profile_pieces=sum(isinstance(pc, ProfiledLinePiece) for pc in traj.pieces),
        realizable_duration_s=traj.duration,
        toppra_duration_s=float(out.duration),
        ratio=traj.duration / float(out.duration),
        realizable_max_qdd_over_limit=real["max_abs_qdd_over_limit"],
        realizable_max_speed_over_limit=real["max_speed_over_limit"],
        toppra_max_qdd_over_limit=top["max_abs_qdd_over_limit"],
        toppra_gridpoints=int(grid.size),
        toppra_solve_s=el,
    )
    return row


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--repeats", type=int, default=3, help="timed runs of the primary toppra solve per case (default 3)"
    )
    ap.add_argument(
        "--gridpoints", type=int, default=3000, help="uniform toppra gridpoints before adding arc points (default 3000)"
    )
    ap.add_argument("--tasks", type=int, default=100, help="random tasks of the wide distribution (default 100)")
    ap.add_argument("--seed", type=int, default=0, help="first task seed (default 0)")
    args = ap.parse_args()
    if args.repeats < 1 or args.gridpoints < 10 or args.tasks < 0 or args.seed < 0:
        ap.error("--repeats must be >= 1, --gridpoints >= 10, --tasks and --seed >= 0")
    logging.getLogger("toppra").setLevel(logging.ERROR)

    from mk3s_gym.config import experiment_task
    from mk3s_gym.pipeline import kinematic_corner_limits, safe_corner_velocity
    from mk3s_gym.planner import plan

    task = experiment_task()
    plan(task.planner_input(safe_corner_velocity(task)))  # warm-up (numba JIT)
    cases = {
        "safe": run_case("safe", task, safe_corner_velocity(task), args.gridpoints, args.repeats),
        "chapter": run_case("chapter", task, task.corner_velocity, args.gridpoints, args.repeats),
    }
    rows = []
    for i in range(args.tasks):
        rows.append(run_random_task(args.seed + i, args.gridpoints))
        r = rows[-1]
        _log(f"[random {i + 1}/{args.tasks}] seed {r['seed']}: "
             + (f"ratio {r['ratio']:.4f}" if r["planned"] else f"NOT PLANNED: {r['error']}"))  # fmt: skip
    planned = [r for r in rows if r["planned"]]
    ratios = [r["ratio"] for r in planned]
    summary = {
        "tasks": len(rows),
        "planned": len(planned),
        "ratio_median": statistics.median(ratios) if ratios else None,
        "ratio_max": max(ratios) if ratios else None,
        "ratio_min": min(ratios) if ratios else None,
        "tasks_with_profile_lines": sum(r["profile_lines"] > 0 for r in planned),
        "profile_lines": sum(r["profile_lines"] for r in planned),
        "lines": sum(r["lines"] for r in planned),
        "tasks_with_shrunk_arcs": sum(r["shrunk_arcs"] > 0 for r in planned),
        "interior_angle_deg_range": [
            min(r["interior_angle_deg_range"][0] for r in planned if r["interior_angle_deg_range"]),
            max(r["interior_angle_deg_range"][1] for r in planned if r["interior_angle_deg_range"]),
        ] if planned else None,
        "realizable_max_qdd_over_limit": max((r["realizable_max_qdd_over_limit"] for r in planned), default=None),
        "realizable_max_speed_over_limit": max((r["realizable_max_speed_over_limit"] for r in planned), default=None),
    }  # fmt: skip
    result = {
        "benchmark": "bench_toppra",
        "task": "experiment_task() (configs/experiment.yaml)",
        "kinematic_corner_limits_mps": [float(v) for v in kinematic_corner_limits(task)],
        "repeats": args.repeats,
        "cases": cases,
        "random_tasks": {"distribution": "mk3s_gym.tasks.WIDE_TASK_PARAMS", "first_seed": args.seed,
                         "summary": summary, "rows": rows},  # fmt: skip
        "toppra_settings": {
            "algorithm": "TOPPRA, parametrizer=ParametrizeConstAccel, compute_trajectory(0, 0)",
            "path": "exact analytic [q1,q2,q3,s](s) via mk3s_gym.planner.joint_motion; spline cross-check",
            "constraints": "JointAccelerationConstraint (Interpolation) on q1..q3 (4th: +-1e6); "
            "JointVelocityConstraintVarying: +-1e6 on q1..q3, ds/dt <= line/arc speed on the 4th",
        },  # fmt: skip
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "toppra": importlib.metadata.version("toppra"),
        },
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
