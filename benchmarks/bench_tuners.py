"""Analytical against search settings: reward, constraints, corner velocities and time per task.

What it measures
----------------
On the chapter's task (``mk3s_gym.experiment_task()``, id ``"chapter"``) and on
``--tasks`` seeded random tasks (``mk3s_gym.tasks.random_task(k)`` for k from
``--first-seed``), each tuner picks settings and ``mk3s_gym.envs.execute``
scores them (the env's reward):

* ``analytic``: ``analytic_settings(task)`` (kinematic corner velocities,
  then the fastest poles of the chapter's family that keep the linear
  response within the constraints), then ``execute``.
* ``search``: ``search_settings(task, SearchBudget(maxiter=--generations,
  popsize=--popsize, seed=--seed, polish_evals=--polish-evals))``, differential
  evolution then a compass search over the env's
  action space started from the analytical setting (it recomputes that
  setting itself, so its time includes it).

Per task: the number of corners; per method the reward, cycle time, max
contour error, saturated fraction, whether all constraints (5) acceleration,
(6) velocity, (7) tolerance hold (``constraints_kept``; a setting the planner
rejects keeps none), and the time; the per-corner ratio ``v_t(search) /
v_t(analytic)``; the relative regret of the analytical setting
``(r_search - r_analytic) / |r_search|`` (> 0: search found better).

The search starts from the analytical setting *as an action*: encoded to
float32 and decoded again.  ``analytic_f32_reward`` is the reward of that
round-tripped start, to tell a search that ended below the analytical reward
because of the round trip from one that lost it otherwise.

Summary (random tasks; the chapter is reported on its own): how many tasks
keep all constraints per method,
median / max regret, whether search >= analytic on every task (and which
did not), median and range of the v_t ratios, median seconds per task.

Other servos (``--servos N``, default 100): N tasks of the wide distribution
(``mk3s_gym.tasks.WIDE_TASK_PARAMS``: per-joint kp, kv in 5-40 1/s, per-joint limits
in 0.3-2 rad/s^2, sample times 0.5-2 ms, v_r up to 0.3 m/s, up to 15 corners, margins
from the physics).  On each, the analytical settings are executed and judged as
``mk3s tune --method analytic`` judges them (``mk3s_gym.verdict.judge``): kept
(exit 0) or broken (exit 3, with its one-line reason).  The counts of each and the
reasons are reported; no search runs there.

Workers
-------
``--workers N`` spreads the tasks over N local processes, ``--ray ADDRESS``
over a Ray cluster (``auto``, ``local`` or ``host:port``), both through
``mk3s_gym.fleet.run_map``.  Each task is seeded on its own, so the tuners'
numbers are the same as the serial run's (the default, ``--workers 1``); the
per-task seconds are measured in the worker, each warmed up first, and share the
machine with the other workers.  ``parallel`` in the JSON records the choice.

Output
------
One JSON object on stdout (``--json PATH`` also writes it, atomically); a
markdown table, one row per task plus the summary, to ``--markdown PATH``
(default: printed to stderr at the end).  One progress line per task on
stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from typing import Any

import numpy as np
from common import code_version, machine_info

#: Analytical constraint target: tasks keeping all constraints, per 100.
ANALYTIC_KEPT_TARGET_PER_100 = 95


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _write_atomic(path: str, text: str) -> None:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp_", suffix=os.path.basename(path), dir=d)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _outcome_record(out: Any, seconds: float) -> dict[str, Any]:  # out: mk3s_gym.envs.Outcome
    """The numbers of one executed setting.

    Works with both Outcome versions: ``run`` None on a planner rejection
    (older), or a run of the lowered speeds with ``error`` set (newer).
    """
    run = out.run
    rejected = run is None or out.error is not None
    rec: dict[str, Any] = {
        "reward": float(out.reward),
        "reward_terms": out.terms.to_dict(),
        "settings": out.settings.to_dict(),
        "planner_rejected": rejected,
        "error": out.error,
        "seconds": seconds,
    }
    if run is None:
        rec.update(
            cycle_time_s=None,
            max_contour_error_m=None,
            saturated_fraction=None,
            max_speed_mps=None,
            speed_over_rated=None,
            satisfies=None,
            constraints_kept=False,
            settled=False,
            n_samples=None,
        )
    else:
        m = run.metrics
        rec.update(
            cycle_time_s=_finite_or_none(m.cycle_time_s),
            max_contour_error_m=float(m.max_contour_error_m),
            saturated_fraction=float(m.saturated_fraction),
            max_speed_mps=float(m.max_speed_mps),
            satisfies=dict(m.satisfies),
            # (5)-(7) all hold, and the planner ran the requested speeds.
            constraints_kept=bool(all(m.satisfies.values()) and not rejected),
            settled=bool(math.isfinite(m.cycle_time_s)),
            n_samples=int(run.t.size),
        )
    return rec


def _roundtrip(a_set: Any, task: Any) -> Any:
    """The analytical setting as the search's start: encoded as an action and decoded again."""
    from mk3s_gym.envs import decode_action, encode_settings

    try:
        x = encode_settings(a_set, task, dtype=np.float64)  # what search_settings encodes with, if supported
    except TypeError:
        x = encode_settings(a_set, task).astype(float)
    return decode_action(x, task)


def _run_task(task_id: str | int, task: Any, budget: Any) -> dict[str, Any]:
    from mk3s_gym.analytic import analytic_settings
    from mk3s_gym.envs import execute
    from mk3s_gym.search import search_settings

    n = len(task.corner_velocity)
    t0 = time.perf_counter()
    a_set, sel = analytic_settings(task)
    t_settings = time.perf_counter() - t0
    a_out = execute(task, a_set)
    a_s = time.perf_counter() - t0
    analytic = _outcome_record(a_out, a_s)
    analytic.update(
        settings_seconds=t_settings,
        lam=float(sel.lam),
        poles_feasible=bool(sel.feasible),
        speed_margin=float(a_out.run.metrics.max_speed_mps / task.rated_velocity - 1.0) if a_out.run else None,
        vt_ratio=[1.0] * n,
    )
    # Diagnostic, untimed: the reward of the start the search actually evaluates.
    try:
        rt = execute(task, _roundtrip(a_set, task))
        kept = _outcome_record(rt, 0.0)["constraints_kept"]
        analytic.update(roundtrip_reward=float(rt.reward), roundtrip_constraints_kept=kept, roundtrip_error=None)
    except ValueError as exc:  # e.g. a pole outside the action range
        analytic.update(roundtrip_reward=None, roundtrip_constraints_kept=None, roundtrip_error=str(exc))

    rec: dict[str, Any] = {"task_id": task_id, "n_corners": n, "analytic": analytic}
    t0 = time.perf_counter()
    try:
        res = search_settings(task, budget)
    except Exception as exc:  # the analytical numbers stand on their own
        rec["search"] = {"exception": f"{type(exc).__name__}: {exc}", "seconds": time.perf_counter() - t0}
        return rec
    s_wall = time.perf_counter() - t0
    ra, rs = float(a_out.reward), float(res.reward)
    search = _outcome_record(res.outcome, float(res.seconds))
    search.update(
        wall_seconds=s_wall,
        evaluations=int(res.evaluations),
        start_is_analytic=bool(res.start == a_set),
        returned_start=bool(res.settings == a_set),
        vt_ratio=[float(v / a) for v, a in zip(res.settings.corner_velocity, a_set.corner_velocity)],
    )
    rec["search"] = search
    rec.update(
        regret=(rs - ra) / abs(rs) if rs != 0 else (0.0 if rs == ra else math.copysign(math.inf, rs - ra)),
        search_ge_analytic=bool(rs >= ra),
        search_minus_analytic=rs - ra,
    )
    return rec


def _run_servo_task(seed: int) -> dict[str, Any]:
    """The analytical settings on one wide-distribution task, judged as ``mk3s tune`` does."""
    from mk3s_gym.analytic import analytic_settings
    from mk3s_gym.envs import execute
    from mk3s_gym.tasks import WIDE_TASK_PARAMS, random_task
    from mk3s_gym.verdict import TUNE_ADVICE, judge

    task = random_task(seed, WIDE_TASK_PARAMS)
    t0 = time.perf_counter()
    settings, sel = analytic_settings(task)
    seconds = time.perf_counter() - t0
    out = execute(task, settings)
    m = out.run.metrics
    verdict = judge(task, m, TUNE_ADVICE)
    return {
        "seed": seed,
        "corners": len(task.waypoints) - 2,
        "kp": list(task.servo.kp),
        "kv": list(task.servo.kv),
        "sample_time_s": task.servo.ts,
        "accel_limit_radps2": list(task.servo.accel_limit),
        "rated_velocity_mps": task.rated_velocity,
        "headroom": task.headroom.to_dict(),
        "lam": sel.lam,
        "pole_family_feasible": sel.feasible,
        "pole_shape": list(sel.shape),
        "satisfies": dict(m.satisfies),
        "saturated_fraction": m.saturated_fraction,
        "max_command_over_limit": max(c / a for c, a in zip(m.max_command_accel_radps2, task.servo.accel_limit)),
        "max_speed_over_vr": m.max_speed_mps / task.rated_velocity,
        "max_contour_over_rho": m.max_contour_error_m / task.tolerance,
        "exit_code": 0 if verdict.ok else 3,
        "reason": verdict.message,
        "analytic_seconds": seconds,
    }


_WARM = False


def _warm_up() -> None:
    """Load (or compile) the numba kernels in this process before anything is timed."""
    global _WARM
    if _WARM:
        return
    import mk3s_gym
    from mk3s_gym.analytic import analytic_settings
    from mk3s_gym.envs import execute

    task = mk3s_gym.experiment_task()
    execute(task, analytic_settings(task)[0])
    _WARM = True


def _tuner_job(item: tuple[int, int, str | int, Any]) -> dict[str, Any]:
    """One task of the comparison, ``(i, total, task_id, budget)``; an exception becomes the record."""
    import mk3s_gym
    from mk3s_gym.tasks import random_task

    i, total, task_id, budget = item
    _warm_up()
    try:
        task = mk3s_gym.experiment_task() if task_id == "chapter" else random_task(int(task_id))
        rec = _run_task(task_id, task, budget)
    except Exception as exc:  # keep the other tasks' results
        _log(f"[{i:>3}/{total}] task {task_id!s:>7} ERROR {type(exc).__name__}: {exc}")
        return {"task_id": task_id, "error": f"{type(exc).__name__}: {exc}"}
    _log(_progress(i, total, rec))
    return rec


def _servo_job(item: tuple[int, int, int]) -> dict[str, Any]:
    """One wide-distribution task, ``(i, total, seed)``; an exception becomes the record."""
    i, total, k = item
    _warm_up()
    try:
        r = _run_servo_task(k)
    except Exception as exc:  # keep the other tasks' results
        r = {"seed": k, "error": f"{type(exc).__name__}: {exc}"}
    _log(f"[servos {i}/{total}] seed {k}: "
         + (f"ERROR {r['error']}" if "error" in r else f"exit {r['exit_code']}"
            + (f" ({r['reason']})" if r["exit_code"] else "")))  # fmt: skip
    return r


def _servo_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r.get("exit_code") == 0]
    three = [r for r in rows if r.get("exit_code") == 3]
    errors = [r for r in rows if "error" in r]
    broken: dict[str, int] = {}
    for r in three:
        for k, v in r["satisfies"].items():
            broken[k] = broken.get(k, 0) + (not v)
        if not r["headroom"]["feasible"]:
            broken["headroom"] = broken.get("headroom", 0) + 1
    return {
        "tasks": len(rows),
        "kept_exit_0": len(ok),
        "exit_3": len(three),
        "errors": len(errors),
        "exit_3_seeds": [r["seed"] for r in three],
        "exit_3_by_constraint": broken,
        "analytic_seconds_median": statistics.median(r["analytic_seconds"] for r in rows if "error" not in r)
        if len(errors) < len(rows) else None,
    }  # fmt: skip


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _mm(x: float | None) -> float | None:
    return None if x is None else x * 1e3


def _ids(xs: list[dict[str, Any]]) -> str:
    return ", ".join(str(x["task_id"]) for x in xs) or "none"


def _has_search(r: dict[str, Any]) -> bool:
    return "error" not in r and "exception" not in r["search"]


def _progress(i: int, total: int, rec: dict[str, Any]) -> str:
    a = rec["analytic"]
    ok = {True: "ok", False: "FAIL"}
    head = (
        f"[{i:>3}/{total}] task {rec['task_id']!s:>7} K={rec['n_corners']}  "
        f"analytic {a['reward']:.4f} ({ok[a['constraints_kept']]}, lam {a['lam']:.1f}, {a['seconds']:.2f} s)  "
    )
    if not _has_search(rec):
        return head + f"search ERROR {rec['search']['exception']}"
    s = rec["search"]
    vr = s["vt_ratio"]
    flag = "" if rec["search_ge_analytic"] else f"  SEARCH < ANALYTIC by {-rec['search_minus_analytic']:.3g}"
    if a["roundtrip_reward"] is not None and a["roundtrip_reward"] < a["reward"] - 1e-6:
        flag += f"  (round-tripped start scores {a['roundtrip_reward']:.4f})"
    return head + (
        f"search {s['reward']:.4f} ({ok[s['constraints_kept']]}, {s['seconds']:.2f} s, {s['evaluations']} evals)  "
        f"regret {rec['regret'] * 100:.2f}%  v_t ratio {min(vr):.3f}..{max(vr):.3f}{flag}"
    )


#: A search reward below the analytical one by more than this (relative) counts as worse beyond rounding.
ROUNDING_RTOL = 1e-9


def _summary(recs: list[dict[str, Any]], requested: int) -> dict[str, Any]:
    ran = [r for r in recs if "error" not in r]
    both = [r for r in ran if _has_search(r)]
    target = math.ceil(ANALYTIC_KEPT_TARGET_PER_100 * requested / 100)
    out: dict[str, Any] = {
        "n_tasks": requested,
        "task_errors": [{"task_id": r["task_id"], "error": r["error"]} for r in recs if "error" in r],
        "analytic_ran": len(ran),
        "analytic_constraints_kept": sum(r["analytic"]["constraints_kept"] for r in ran),
        "analytic_constraints_kept_target": target,
        "analytic_failures": [
            {
                "task_id": r["task_id"],
                "satisfies": r["analytic"]["satisfies"],
                "planner_rejected": r["analytic"]["planner_rejected"],
                "poles_feasible": r["analytic"]["poles_feasible"],
            }
            for r in ran
            if not r["analytic"]["constraints_kept"]
        ],
        "analytic_poles_infeasible": sum(not r["analytic"]["poles_feasible"] for r in ran),
        "analytic_unsettled": sum(not r["analytic"]["settled"] for r in ran),
        "analytic_lam_max": max((r["analytic"]["lam"] for r in ran), default=None),
        "analytic_roundtrip_breaks": [
            {
                "task_id": r["task_id"],
                "analytic_reward": r["analytic"]["reward"],
                "roundtrip_reward": r["analytic"]["roundtrip_reward"],
                "speed_margin": r["analytic"]["speed_margin"],
            }
            for r in ran
            if r["analytic"]["roundtrip_reward"] is not None
            and r["analytic"]["roundtrip_reward"] < r["analytic"]["reward"] - 1e-6
        ],
        "search_ran": len(both),
        "search_errors": [
            {"task_id": r["task_id"], "error": r["search"]["exception"], "analytic_lam": r["analytic"]["lam"]}
            for r in ran
            if not _has_search(r)
        ],
        "search_constraints_kept": sum(r["search"]["constraints_kept"] for r in both),
        "search_failures": [
            {"task_id": r["task_id"], "satisfies": r["search"]["satisfies"]}
            for r in both
            if not r["search"]["constraints_kept"]
        ],
    }
    out["analytic_meets_target"] = bool(out["analytic_constraints_kept"] >= target)
    out["search_unsettled"] = sum(not r["search"]["settled"] for r in both)
    if not both:
        return out
    regrets = [r["regret"] for r in both]
    ratios = [x for r in both for x in r["search"]["vt_ratio"]]
    worse = [
        {
            "task_id": r["task_id"],
            "search_minus_analytic": r["search_minus_analytic"],
            "analytic_reward": r["analytic"]["reward"],
            "search_reward": r["search"]["reward"],
            "roundtrip_reward": r["analytic"]["roundtrip_reward"],
        }
        for r in both
        if not r["search_ge_analytic"]
    ]
    a_sec = [r["analytic"]["seconds"] for r in ran]
    s_sec = [r["search"]["seconds"] for r in both]
    out.update(
        regret_median=float(statistics.median(regrets)),
        regret_max=float(max(regrets)),
        regret_min=float(min(regrets)),
        regret_mean=float(statistics.fmean(regrets)),
        search_ge_analytic_all=not worse,
        search_lt_analytic=worse,
        search_lt_analytic_count=len(worse),
        search_lt_analytic_beyond_rounding=sum(
            -w["search_minus_analytic"] > ROUNDING_RTOL * abs(w["analytic_reward"]) for w in worse
        ),
        search_returned_start=sum(r["search"]["returned_start"] for r in both),
        vt_ratio_median=float(statistics.median(ratios)),
        vt_ratio_min=float(min(ratios)),
        vt_ratio_max=float(max(ratios)),
        vt_ratio_p10=float(np.percentile(ratios, 10)),
        vt_ratio_p90=float(np.percentile(ratios, 90)),
        n_corners_compared=len(ratios),
        analytic_seconds_median=float(statistics.median(a_sec)),
        analytic_seconds_max=float(max(a_sec)),
        search_seconds_median=float(statistics.median(s_sec)),
        search_seconds_max=float(max(s_sec)),
        search_seconds_total=float(sum(s_sec)),
        search_evaluations_median=float(statistics.median(r["search"]["evaluations"] for r in both)),
    )
    return out


def _markdown(result: dict[str, Any]) -> str:
    b = result["budget"]
    lines = [
        "# Analytical vs search settings",
        "",
        f"Budget: maxiter (generations) {b['maxiter']}, popsize {b['popsize']}, seed {b['seed']}, "
        f"compass polish {b.get('polish_evals', 0)} evaluations.  "
        f"Random tasks: seeds {result['first_seed']}..{result['first_seed'] + result['n_tasks'] - 1}.  "
        "Regret = (r_search - r_analytic) / |r_search|; ok = constraints (5)-(7) all kept; "
        "e = max contour error; sat = saturated fraction; v_t ratio = search / analytic per corner; "
        "(<) = search below analytic.",
        "",
        "| task | K | r analytic | r search | regret % | T analytic (s) | T search (s) | e analytic (mm) "
        "| e search (mm) | sat a | sat s | ok a | ok s | v_t ratio min..max | t analytic (s) | t search (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    yes = {True: "yes", False: "**no**"}
    tasks = ([result["chapter"]] if result.get("chapter") else []) + result["tasks"]
    for r in tasks:
        if "error" in r:
            lines.append(f"| {r['task_id']} | error: {r['error']} |" + " |" * 14)
            continue
        a = r["analytic"]
        row_a = (
            f"| {r['task_id']} | {r['n_corners']} | {a['reward']:.4f} |",
            f"{_fmt(a['cycle_time_s'], '.3f')}",
            f"{_fmt(_mm(a['max_contour_error_m']), '.4f')}",
            f"{_fmt(a['saturated_fraction'], '.3g')}",
            yes[a["constraints_kept"]],
        )
        if not _has_search(r):
            err = r["search"]["exception"].replace("|", "/")
            lines.append(
                f"{row_a[0]} error | - | {row_a[1]} | - | {row_a[2]} | - | {row_a[3]} | - | {row_a[4]} | - | "
                f"search: {err} | {a['seconds']:.3f} | - |"
            )
            continue
        s = r["search"]
        vr = s["vt_ratio"]
        mark = "" if r["search_ge_analytic"] else " **(<)**"
        lines.append(
            f"{row_a[0]} {s['reward']:.4f}{mark} | {r['regret'] * 100:.2f} | {row_a[1]} | "
            f"{_fmt(s['cycle_time_s'], '.3f')} | {row_a[2]} | {_fmt(_mm(s['max_contour_error_m']), '.4f')} | "
            f"{row_a[3]} | {_fmt(s['saturated_fraction'], '.3g')} | {row_a[4]} | {yes[s['constraints_kept']]} | "
            f"{min(vr):.3f}..{max(vr):.3f} | {a['seconds']:.3f} | {s['seconds']:.2f} |"
        )
    sm = result["summary"]
    n = sm["n_tasks"]
    lines += ["", f"## Summary ({n} random tasks)", ""]
    rows = [
        ("analytic keeps all constraints", f"{sm['analytic_constraints_kept']} / {n}"),
        ("analytic failures (seeds)", _ids(sm["analytic_failures"])),
        ("search ran / errors (seeds)", f"{sm['search_ran']} / {len(sm['search_errors'])} "
         f"({_ids(sm['search_errors'])})"),
        ("search keeps all constraints", f"{sm['search_constraints_kept']} / {sm['search_ran']} that ran"),
        ("search failures (seeds)", _ids(sm["search_failures"])),
    ]  # fmt: skip
    if sm["search_ran"]:
        worse = ", ".join(f"{w['task_id']} ({w['search_minus_analytic']:.3g})" for w in sm["search_lt_analytic"])
        rows += [
            ("regret median / max / min", f"{sm['regret_median'] * 100:.3f}% / {sm['regret_max'] * 100:.3f}% / "
             f"{sm['regret_min'] * 100:.3f}%"),
            ("search >= analytic on every task that ran", "yes" if sm["search_ge_analytic_all"] else
             f"no, {sm['search_lt_analytic_count']} ({sm['search_lt_analytic_beyond_rounding']} beyond "
             f"{ROUNDING_RTOL:g} relative): {worse}"),
            ("search returned the analytical setting itself", f"{sm['search_returned_start']} / {sm['search_ran']}"),
            ("v_t ratio median (p10, p90; min..max)", f"{sm['vt_ratio_median']:.3f} ({sm['vt_ratio_p10']:.3f}, "
             f"{sm['vt_ratio_p90']:.3f}; {sm['vt_ratio_min']:.3f}..{sm['vt_ratio_max']:.3f}), "
             f"{sm['n_corners_compared']} corners"),
            ("seconds per task, analytic (median / max)", f"{sm['analytic_seconds_median']:.3f} / "
             f"{sm['analytic_seconds_max']:.3f}"),
            ("seconds per task, search (median / max)", f"{sm['search_seconds_median']:.2f} / "
             f"{sm['search_seconds_max']:.2f}"),
        ]  # fmt: skip
    rows += [
        ("analytic poles infeasible / unsettled", f"{sm['analytic_poles_infeasible']} / {sm['analytic_unsettled']}"),
        ("analytic start broken by the action round trip (seeds)", _ids(sm["analytic_roundtrip_breaks"])),
        ("task errors", _ids(sm["task_errors"])),
    ]
    lines += ["| quantity | value |", "|---|---|"] + [f"| {k} | {v} |" for k, v in rows]
    ch = result.get("chapter")
    if ch and "error" not in ch and _has_search(ch):
        lines += [
            "",
            f"Chapter task: analytic {ch['analytic']['reward']:.4f}, search {ch['search']['reward']:.4f}, "
            f"regret {ch['regret'] * 100:.2f}%, v_t ratio " + ", ".join(f"{x:.3f}" for x in ch["search"]["vt_ratio"]),
        ]
    ss = result.get("servo_summary")
    if ss:
        lines += [
            "", f"## Other servos ({ss['tasks']} wide-distribution tasks, analytical settings)", "",
            "| seed | K | kp (1/s) | kv (1/s) | ts (ms) | limits (rad/s^2) | v_r (m/s) | exit | reason |",
            "|---|---|---|---|---|---|---|---|---|",
        ]  # fmt: skip
        for r in result["servo_tasks"]:
            if "error" in r:
                lines.append(f"| {r['seed']} | error: {r['error']} |" + " |" * 7)
                continue
            fmt3 = (lambda xs: ", ".join(f"{x:.3g}" for x in xs))  # noqa: E731
            lines.append(
                f"| {r['seed']} | {r['corners']} | {fmt3(r['kp'])} | {fmt3(r['kv'])} | {1e3 * r['sample_time_s']:.3g} "
                f"| {fmt3(r['accel_limit_radps2'])} | {r['rated_velocity_mps']:.3f} | {r['exit_code']} "
                f"| {r['reason'] or ''} |"
            )
        lines += ["", f"Kept (exit 0): {ss['kept_exit_0']} / {ss['tasks']}; exit 3: {ss['exit_3']} "
                  f"(seeds {', '.join(map(str, ss['exit_3_seeds'])) or 'none'}); errors: {ss['errors']}."]  # fmt: skip
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--tasks", type=int, default=100, help="number of random tasks (default 100)")
    ap.add_argument("--first-seed", type=int, default=0, help="seed of the first random task (default 0)")
    ap.add_argument("--generations", type=int, default=20, help="SearchBudget.maxiter (default 20)")
    ap.add_argument("--popsize", type=int, default=10, help="SearchBudget.popsize (default 10)")
    ap.add_argument("--seed", type=int, default=0, help="SearchBudget.seed (default 0)")
    ap.add_argument("--polish-evals", type=int, default=600, help="SearchBudget.polish_evals (default 600)")
    ap.add_argument("--no-chapter", action="store_true", help="skip the chapter's task")
    ap.add_argument("--servos", type=int, default=100,
                    help="wide-distribution tasks (other servos), analytical settings only (default 100)")  # fmt: skip
    ap.add_argument("--json", metavar="PATH", help="also write the JSON to PATH (atomically)")
    ap.add_argument("--markdown", metavar="PATH", help="write the markdown table to PATH (default: stderr at the end)")
    ap.add_argument("--workers", type=int, default=1,
                    help="tasks at once, each in a worker process (default 1: one by one in this process)")  # fmt: skip
    ap.add_argument("--ray", metavar="ADDRESS", default=None,
                    help="run the tasks on Ray: 'auto' (a running cluster), 'local' (start one) or host:port")
    args = ap.parse_args()
    if args.workers < 1:
        ap.error(f"--workers {args.workers}: give an integer >= 1")
    if args.tasks < 0 or args.first_seed < 0 or args.servos < 0:
        ap.error("--tasks, --first-seed and --servos must be >= 0")
    if args.tasks == 0 and args.no_chapter and args.servos == 0:
        ap.error("nothing to run: --tasks 0 with --no-chapter")

    t_import = time.perf_counter()
    import numba
    import scipy

    import mk3s_gym  # noqa: F401  (timed: the package's own import)
    from mk3s_gym.search import SearchBudget

    import_s = time.perf_counter() - t_import
    code = code_version()
    try:
        budget = SearchBudget(
            maxiter=args.generations, popsize=args.popsize, seed=args.seed, polish_evals=args.polish_evals
        )
    except ValueError as exc:
        ap.error(str(exc))

    # Warm-up (numba JIT / cache load): one analytic setting and one execute on the chapter's task.
    _log("warming up (numba JIT) ...")
    t0 = time.perf_counter()
    _warm_up()
    warmup_s = time.perf_counter() - t0

    from mk3s_gym.fleet import run_map

    ids: list[str | int] = ([] if args.no_chapter else ["chapter"]) + list(
        range(args.first_seed, args.first_seed + args.tasks)
    )
    total = len(ids)
    t_start = time.perf_counter()
    try:
        done = run_map(_tuner_job, [(i, total, k, budget) for i, k in enumerate(ids, 1)],
                       workers=args.workers, ray_address=args.ray)  # fmt: skip
        seeds = range(args.first_seed, args.first_seed + args.servos)
        servo_rows: list[dict[str, Any]] = run_map(
            _servo_job, [(i, args.servos, k) for i, k in enumerate(seeds, 1)],
            workers=args.workers, ray_address=args.ray,
        )  # fmt: skip
    except (ImportError, ConnectionError) as exc:
        ap.error(str(exc))
    wall = time.perf_counter() - t_start
    chapter = None if args.no_chapter else done[0]
    recs = done[0 if args.no_chapter else 1 :]

    summary = _summary(recs, args.tasks)
    every = [r for r in ([chapter] if chapter else []) + recs if _has_search(r)]
    chapter_summary = None
    if chapter is not None and "error" not in chapter:
        chapter_summary = {
            "analytic_reward": chapter["analytic"]["reward"],
            "analytic_constraints_kept": chapter["analytic"]["constraints_kept"],
            "analytic_seconds": chapter["analytic"]["seconds"],
            "analytic_lam": chapter["analytic"]["lam"],
        }
        if _has_search(chapter):
            chapter_summary.update(
                search_reward=chapter["search"]["reward"],
                search_constraints_kept=chapter["search"]["constraints_kept"],
                search_seconds=chapter["search"]["seconds"],
                regret=chapter["regret"],
                vt_ratio=chapter["search"]["vt_ratio"],
            )
        else:
            chapter_summary["search_error"] = chapter["search"]["exception"]
    result: dict[str, Any] = {
        "benchmark": "bench_tuners",
        "budget": {
            "maxiter": budget.maxiter, "popsize": budget.popsize, "seed": budget.seed,
            "polish_evals": budget.polish_evals,
        },  # fmt: skip
        "first_seed": args.first_seed,
        "n_tasks": args.tasks,
        "regret_definition": "(r_search - r_analytic) / |r_search|",
        "summary": summary,
        "chapter_summary": chapter_summary,
        "servo_summary": _servo_summary(servo_rows) if servo_rows else None,
        "servo_tasks": servo_rows,
        "search_ge_analytic_all_including_chapter": all(r["search_ge_analytic"] for r in every),
        "code": code,
        "chapter": chapter,
        "tasks": recs,
        "wall_time_s": wall,
        "parallel": {"workers": args.workers, "ray": args.ray, "backend": "ray" if args.ray else
                     "processes" if args.workers > 1 else "this process"},  # fmt: skip
        "warmup_s": warmup_s,
        "import_s": import_s,
        "machine": machine_info(numpy=np.__version__, scipy=scipy.__version__, numba=numba.__version__),
    }
    text = json.dumps(result, indent=2)
    if args.json:
        _write_atomic(args.json, text + "\n")
        _log(f"wrote {args.json}")
    md = _markdown(result)
    if args.markdown:
        _write_atomic(args.markdown, md)
        _log(f"wrote {args.markdown}")
    print(text)
    if not args.markdown:
        _log("")
        _log(md)


if __name__ == "__main__":
    main()
