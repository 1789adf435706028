"""The ``mk3s`` command line.

``mk3s reproduce [--out DIR]``
    The chapter's experiment (configs/experiment.yaml) for the four methods.
``mk3s simulate TASK.yaml [--out DIR]``
    The proposed pipeline (and the conventional baseline) on a user's task.
``mk3s tune [TASK.yaml] --method policy|analytic|search [--out DIR]``
    Corner velocities and poles for a task (default: the chapter's path).
``mk3s tune [TASK.yaml] --robust FRACTION [--out DIR]``
    Robust analytical settings for servo gains within +-FRACTION of the task's
    (:mod:`mk3s_gym.robust`), verified on 16 fixed plants (docs/robust.md).
``mk3s tune A.yaml B.yaml ... [--workers N | --ray ADDRESS] [--out DIR]``
    A fleet: each task tuned on its own (:func:`mk3s_gym.fleet.run_map`), into
    ``DIR/NAME/`` as a single ``tune`` writes it, with ``DIR/summary.csv``,
    ``DIR/summary.md`` (:data:`SUMMARY_COLUMNS`) and ``DIR/fleet.json``.

Exit codes (:data:`EXIT_OK`, :data:`EXIT_USAGE`, :data:`EXIT_CONSTRAINT`; README, "Exit codes"):
0, done and the written settings keep constraints (5)-(7) in the simulation;
2, bad input: one line ``mk3s: error: ...``, nothing written; 3, done and the
files written, but the result breaks a constraint: one line on stderr names
it, by how much, and what to change (:mod:`mk3s_gym.verdict`).  ``simulate``
is judged on its ``proposed`` run, ``tune`` on its ``tuned`` run (what
taught_data.csv holds); ``reproduce`` shows the chapter's violations on
purpose and exits 0.  A fleet exits 0 when every task keeps the constraints,
3 when any breaks one (one stderr line per such task), and 2, with nothing
written, when any task file is bad (all are checked before any is tuned).

``--out`` is checked before any work (an existing file, a path under a file, a
directory holding a directory named as one of the outputs or the manifest, or a
directory that cannot be created or written is bad input).  Outputs are
written only after every run succeeded, each file whole (temporary file, then
rename); the directory's manifest (``.mk3s-manifest.json``) lists what each
run wrote, and outputs of an earlier run that this one did not rewrite are
removed (a user's own files are never touched).

metrics.json
    ``command``; ``units``; ``kinematic_corner_limit_mps`` (per interior waypoint, null
    where collinear); ``headroom`` (the planning limits: ``source`` "physics"
    or "fixed", ``planning_accel_limit_radps2``, ``margin``,
    ``transient_gain``, ``ripple_radps2``, ``joint_speed_bound_radps``,
    ``feasible``, ``reason``); ``verdict`` (simulate and tune: ``run`` judged,
    ``ok``, ``broken``, ``message``, ``exit_code``); and ``methods``, per run:
    the metrics (:class:`~mk3s_gym.metrics.Metrics`), ``corner_velocity_mps``,
    ``corner_velocity_source`` (simulate and tune: "task file"; "analytic" for
    simulate on a task file without ``corner_velocity``; "defaults" for tune's
    hand-picked run then; the method for the tuned run) and, for planned runs,
    ``corners`` (per interior waypoint: ``index``,
    ``requested_vt_mps``, ``arc_speed_mps``, ``deviation_m``,
    ``max_contour_error_m`` over the samples of that corner's arc; null arc
    fields where collinear) and ``lines`` (per line between corners:
    ``index``, ``start``, ``end``, ``pieces``, ``profile`` (true: a
    time-optimal line whose speed the joints limit; false: the chapter's
    forward / middle / reverse), ``peak_planned_speed_mps``,
    ``peak_simulated_speed_mps``).
settings.json (tune)
    ``method``; ``task``; ``verified`` (the written settings' simulation keeps (5)-(7) on a
    task with planning headroom: exactly exit code 0); ``simulations`` (of that check: 1, or
    for a policy 1 + len(:data:`mk3s_gym.verify.STEP_UP`): the proposal and its step-ups, and
    :data:`mk3s_gym.verify.MAX_SIMULATIONS` - 1 more when its settings are backed off,
    :func:`mk3s_gym.verify.verify_settings`); policy only: ``seconds`` (observation, network
    and verification) and ``verification`` (``step``, ``weight``, ``proposal_broken``, the
    ``policy``'s own settings, ``seconds``); ``units``; ``corner_velocity`` and ``poles`` (as
    the taught data ran them); ``reward``, ``reward_terms``, ``metrics``, ``note``,
    ``hand_picked``, ``verdict``.  The analytic and search files hold no timing (their
    outputs are byte-identical from run to run).  ``--robust``: ``method`` "analytic",
    ``verified`` and ``simulations`` of the verification on the plants, ``seconds`` (rule and
    verification), and ``robust`` (``fraction``; ``verification_plants``, each ``kp_scale``,
    ``kv_scale``, ``delay_samples``; ``verified``, ``simulations``, ``seconds``, ``step``,
    ``proposal_broken``, ``failing_plants``, ``worst_plant``, ``vt_scale``,
    ``poles_feasible``, ``rule`` (the rule's settings before the back-off)); ``metrics`` and
    ``reward`` are the nominal servo's run, the taught data the same on every plant.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from .config import ConfigError, Task, experiment_task, load_task

if TYPE_CHECKING:  # the pipeline (numba, scipy) is imported only when a command runs
    from .core import Settings, TaskState
    from .core.codec import ActionScaling
    from .io import OutputDir
    from .pipeline import RunResult
    from .verdict import Verdict
    from .verify import Verified

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_CONSTRAINT = 3

_EXIT_CODES = """\
exit codes:
  0  done; the settings written keep constraints (5) no saturation, (6) speed <= v_r
     and (7) contour error <= rho in the simulation
  2  bad input: one line on stderr (mk3s: error: ...) names the bad value and what
     would be valid; nothing is written
  3  done and the files are written, but the result breaks a constraint: one line on
     stderr names the constraint, by how much it is broken, and what to change"""

_OUTPUTS = """\
metrics.json holds, besides each run's metrics: headroom (the planning limits and
whether any setting can keep the constraints), and per planned run 'corners'
(requested v_t, arc speed run, arc deviation, max contour error on the arc) and
'lines' (peak planned and simulated speed, profile or forward/middle/reverse);
keys: python -m pydoc mk3s_gym.cli.  Outputs of an earlier mk3s run in DIR that
this run does not rewrite are removed (listed in DIR/.mk3s-manifest.json); other
files are not touched, and a task file that the run would overwrite or remove
there is bad input."""


def progress_line(msg: str) -> None:
    """Print one progress line on stderr (a held-back compile notice first)."""
    _flush_notice()
    print(msg, file=sys.stderr, flush=True)


def _fmt_row(cells: Sequence[str], widths: Sequence[int]) -> str:
    return "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))


def metrics_table(runs: Mapping[str, RunResult]) -> str:
    """A plain-text table of the headline metrics (units in the header)."""
    head = ["method", "cycle s", "max contour mm", "rms contour mm", "max track mm", "max speed m/s",
            "saturated %", "(5) accel", "(6) speed", "(7) tol"]  # fmt: skip
    rows = []
    for name, r in runs.items():
        m = r.metrics
        ok = ["yes" if m.satisfies[k] else "NO" for k in ("acceleration", "velocity", "tolerance")]
        rows.append([
            name, f"{m.cycle_time_s:.3f}", f"{m.max_contour_error_m * 1e3:.3f}", f"{m.rms_contour_error_m * 1e3:.3f}",
            f"{m.max_tracking_error_m * 1e3:.3f}", f"{m.max_speed_mps:.4f}", f"{100 * m.saturated_fraction:.2f}", *ok,
        ])  # fmt: skip
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
    lines = [_fmt_row(head, widths), _fmt_row(["-" * w for w in widths], widths)]
    lines += [_fmt_row(r, widths) for r in rows]
    return "\n".join(lines)


def _output_names(runs: Sequence[str], extra: Sequence[str] = ()) -> tuple[str, ...]:
    """The files :func:`_render_outputs` makes for ``runs`` (and ``extra``), so that ``--out`` is checked
    for them before any work."""
    return ("metrics.json", "config.yaml", *(f"{r}.csv" for r in runs), "fig6_velocity_acceleration.png",
            "fig7_paths.png", *extra)  # fmt: skip


#: What a single ``mk3s tune`` writes (a fleet's task directory too).
_TUNE_OUTPUTS = _output_names(("conventional", "proposed", "tuned"), ("settings.json", "taught_data.csv"))


@contextlib.contextmanager
def _output_dir(
    path: str, outputs: Sequence[str] = (), inputs: Sequence[str | None] = ()
) -> Iterator[OutputDir]:
    """Check ``--out`` before any work (a bad one raises OutputDirError: exit 2; ``outputs``: the
    files the run writes there; ``inputs``: the files it reads, which it must not overwrite); if
    the run then fails, remove the directories the check created (only while they are still empty)."""
    from .io import prepare_output_dir

    out = prepare_output_dir(path, outputs=outputs, inputs=[f for f in inputs if f is not None])
    try:
        yield out
    except BaseException:
        out.discard()
        raise


def _run_doc(task: Task, r: RunResult, source: str | None) -> dict[str, Any]:
    from .metrics import segment_reports

    d: dict[str, Any] = {**r.metrics.to_dict(), "corner_velocity_mps": list(r.corner_velocity)}
    if source is not None:
        d["corner_velocity_source"] = source
    if r.trajectory is not None:
        corners, lines = segment_reports(r.trajectory, r.t, r.p, r.v, task.waypoints, r.corner_velocity)
        d["corners"] = [c.to_dict() for c in corners]
        d["lines"] = [ln.to_dict() for ln in lines]
    return d


def _write_outputs(
    out: OutputDir,
    task: Task,
    runs: Mapping[str, RunResult],
    command: str,
    extra: Mapping[str, bytes] | None = None,
    info: Mapping[str, Any] | None = None,
    sources: Mapping[str, str] | None = None,
    figures: Sequence[str] = ("conventional", "proposed", "proposed_safe", "tuned"),
) -> str:
    """Render and write every output; returns the summary line (files written, stale ones removed).

    ``figures``: the runs drawn in fig6 and fig7, of those in ``runs`` (each costs a column of
    four panels in fig6, the larger part of drawing).
    """
    files = _render_outputs(task, runs, command, extra, info, sources, figures)
    return _write_files(out.path, files, command)


def _write_files(directory: Path, files: Mapping[str, bytes], command: str) -> str:
    """Write rendered outputs (each whole, manifest kept); returns the summary line."""
    from .io import write_outputs

    rep = write_outputs(directory, files, command)
    line = f"wrote {len(rep.written)} files to {directory}/"
    if rep.removed:
        line += f"; removed {len(rep.removed)} outputs of an earlier run: " + ", ".join(p.name for p in rep.removed)
    return line


def _render_outputs(
    task: Task,
    runs: Mapping[str, RunResult],
    command: str,
    extra: Mapping[str, bytes] | None = None,
    info: Mapping[str, Any] | None = None,
    sources: Mapping[str, str] | None = None,
    figures: Sequence[str] = ("conventional", "proposed", "proposed_safe", "tuned"),
) -> dict[str, bytes]:
    """Every output file of a run, rendered (file name -> bytes); nothing is written."""
    from . import plots
    from .io import run_csv
    from .pipeline import kinematic_corner_limits

    doc = {
        "command": command,
        "units": {"time": "s", "length": "m", "angle": "rad", "speed": "m/s", "acceleration": "rad/s^2"},
        **(info or {}),
        # null where a waypoint is collinear (no corner, no limit)
        "kinematic_corner_limit_mps": [v if math.isfinite(v) else None for v in kinematic_corner_limits(task)],
        "headroom": task.headroom.to_dict(),
        "methods": {name: _run_doc(task, r, (sources or {}).get(name)) for name, r in runs.items()},
    }
    fig_runs = {k: runs[k] for k in figures if k in runs}
    # Everything is rendered before the first file is written: a failure leaves no partial output.
    files: dict[str, bytes] = {
        "metrics.json": (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode(),
        "config.yaml": (
            "# Resolved task of this run (m, s, rad).\n" + yaml.safe_dump(task.to_dict(), sort_keys=False)
        ).encode(),
        **{f"{name}.csv": run_csv(r).encode() for name, r in runs.items()},
        "fig6_velocity_acceleration.png": plots.fig_velocity_acceleration(fig_runs, task),
        "fig7_paths.png": plots.fig_paths(fig_runs, task),
        **(extra or {}),
    }
    return files


def _verdict_doc(run: str, v: Verdict) -> dict[str, Any]:
    return {
        "verdict": {
            "run": run, "ok": v.ok, "broken": list(v.broken), "message": v.message,
            "exit_code": EXIT_OK if v.ok else EXIT_CONSTRAINT,
        }
    }  # fmt: skip


def _finish(v: Verdict) -> int:
    """The exit code of a judged run; a broken one says why in one stderr line."""
    if v.ok:
        return EXIT_OK
    progress_line(f"mk3s: {v.message}")
    return EXIT_CONSTRAINT


def _check_path(task: Task, own_speeds: bool = True) -> Task:
    """Reject a path the planner cannot run (repeated, unreachable or reversal waypoints) before any
    output directory is made: these are bad input, found in milliseconds.  ``own_speeds``: the
    task's corner velocities will run (not only a tuner's), so they must plan and fit too."""
    from .planner import check_polyline, polyline_corners
    from .planner.geometry import check_axis_clearance

    check_polyline(task.waypoints, task.arm)  # repeated or unreachable waypoints
    check_axis_clearance(task.waypoints, task.arm)  # through the base axis but for a rounding error
    polyline_corners(task.waypoints, task.tolerance, task.tolerance_margin)  # reversals
    _check_length(task, own_speeds)
    task.geometry  # noqa: B018  (an unreachable point between waypoints: found now, not mid-fleet)
    task.headroom  # noqa: B018  (computed once here, used by every run)
    return task


def _check_length(task: Task, own_speeds: bool = True) -> None:
    """Reject, before any simulation, a task whose runs cannot fit the written outputs: even at
    v_r all the way its run has more than MAX_KEPT_SAMPLES samples (a tiny sample time, a crawl),
    or at the planned rated velocity v_plan, which every planned run's lines keep to."""
    from .core.reward import path_time_scale
    from .pipeline import MAX_KEPT_SAMPLES, SETTLE_TIME_S, grid_samples

    ts = task.servo.ts
    fastest = path_time_scale(task)  # the polyline's length over v_r
    n = grid_samples(fastest, ts, SETTLE_TIME_S)
    if n > MAX_KEPT_SAMPLES:
        raise ValueError(
            f"the path takes at least {fastest:.6g} s at rated_velocity = {task.rated_velocity!r} m/s: over "
            f"{_count(n)} samples at sample_time = {ts!r} s, more than the {MAX_KEPT_SAMPLES} the outputs may hold; "
            "raise sample_time or rated_velocity, or split the path"
        )
    # v_plan below v_r (the velocity margin) lengthens every planned run; checked second, as it needs the headroom.
    vplan = task.planning_rated_velocity
    planned = fastest * task.rated_velocity / vplan
    n = grid_samples(planned, ts, SETTLE_TIME_S)
    if n > MAX_KEPT_SAMPLES:
        margin = 1.0 - vplan / task.rated_velocity
        raise ValueError(
            f"the path takes at least {planned:.6g} s at the planned rated velocity {vplan:.6g} m/s "
            f"(rated_velocity = {task.rated_velocity!r} m/s less a velocity margin of {margin:.3g}): over {_count(n)} "
            f"samples at sample_time = {ts!r} s, more than the {MAX_KEPT_SAMPLES} the outputs may hold; raise "
            "sample_time or rated_velocity, or split the path"
        )
    # The baseline's run at conventional_velocity, and the plan at the file's corner velocities,
    # checked now too: found only after the first simulation, they would leave its output behind.
    slowest = fastest * task.rated_velocity / task.conventional_velocity
    n = grid_samples(slowest, ts, SETTLE_TIME_S)
    if n > MAX_KEPT_SAMPLES:
        raise ValueError(
            f"the baseline takes at least {slowest:.6g} s at conventional_velocity = {task.conventional_velocity!r} "
            f"m/s: over {_count(n)} samples at sample_time = {ts!r} s, more than the {MAX_KEPT_SAMPLES} the outputs "
            "may hold; raise conventional_velocity or sample_time"
        )
    if not own_speeds:
        return
    # The planner's own check of this prints v_plan unrounded; said here with 6 digits, rounded down so
    # that the bound given is one that passes.
    from .planner.input import round_down

    vplan = task.planning_rated_velocity
    for i, v in enumerate(task.corner_velocity):
        if v > vplan:
            top = round_down(vplan)  # as read back from the message: 0.15 passes where v_plan is 0.15
            raise ValueError(
                f"corner_velocity[{i}] = {v!r} m/s exceeds the planned rated velocity {top:.6g} m/s "
                f"(rated_velocity (1 - velocity_margin)); give a value in (0, {top:.6g}] m/s"
            )
    from .core.functional import pack, plan_status
    from .planner import plan
    from .planner.lines import LineTooShort

    status, _, duration = plan_status(pack(task, task.geometry), task.corner_velocity)
    if status != 0:
        try:
            plan(task.planner_input(), task.geometry)  # the planner's own reason (a line too short ...)
        except LineTooShort as exc:
            raise ValueError(_too_short_message(task, exc)) from None
        return
    n = grid_samples(duration, ts, SETTLE_TIME_S)
    if n > MAX_KEPT_SAMPLES:
        # The analytical v_t are the fastest the joints allow: only the limits or the path can change.
        given = task.corner_velocity_given
        raise ValueError(
            f"at corner_velocity = {min(task.corner_velocity):.6g} m/s (the slowest "
            f"{'given' if given else 'analytical'}) the run lasts {duration:.6g} s: {_count(n)} samples at sample_time "
            f"= {ts!r} s, more than the {MAX_KEPT_SAMPLES} the outputs may hold; raise "
            f"{'corner_velocity or ' if given else ''}max_joint_acceleration, or split the path"
        )


def _count(n: int) -> str:
    """A sample count for a message: a tiny sample time can make it hundreds of digits long."""
    return str(n) if n < 10**15 else f"{float(n):.3g}"


def _too_short_message(task: Task, exc: Exception) -> str:
    """Why the task file's own corner velocities do not plan (a line too short to join them), the
    corners to lower and speeds that plan, rounded down (:func:`mk3s_gym.analytic.plannable_corner_velocity`)."""
    from .analytic import plannable_corner_velocity
    from .planner.input import round_down

    reason = str(exc).split("; lower the corner velocity")[0]  # the advice is given here, for the file's keys
    given = task.corner_velocity
    if not task.corner_velocity_given:  # pragma: no cover  (the analytical speeds are lowered until they plan)
        return f"the analytical corner velocities ({_vt_text(given)}) do not plan: {reason}; give corner_velocity"
    try:
        ok = plannable_corner_velocity(task, given)
    except ValueError:
        ok = given
    low = [i for i, (v, w) in enumerate(zip(given, ok)) if w < v]
    if not low:  # pragma: no cover  (the planner and its lowering rule agree on what plans)
        return f"{reason}; lower corner_velocity, or leave it out (each corner then runs at its analytical v_t)"
    names = ", ".join(f"corner_velocity[{i}] = {given[i]:.6g}" for i in low)
    speeds = ", ".join(f"{round_down(w, 4):.4g}" for w in ok)
    return (
        f"{names} m/s: {reason}; give corner_velocity: [{speeds}] (m/s, each corner at most this), or leave "
        "corner_velocity out (each corner then runs at its analytical v_t)"
    )


def _run_methods(task: Task, names: Sequence[str]) -> dict[str, RunResult]:
    from .compensator import design
    from .pipeline import run_conventional, run_proposed, safe_corner_velocity

    comp = design(task.servo.kp, task.servo.kv, task.poles, task.servo.ts)
    makers = {
        "conventional": lambda: run_conventional(task),
        "proposed": lambda: run_proposed(task, compensator=comp),
        "proposed_uncompensated": lambda: run_proposed(task, compensate=False, name="proposed_uncompensated"),
        "proposed_safe": lambda: run_proposed(task, safe_corner_velocity(task), compensator=comp, name="proposed_safe"),
    }
    runs: dict[str, RunResult] = {}
    for i, name in enumerate(names, 1):
        t0 = time.perf_counter()
        runs[name] = makers[name]()
        progress_line(f"[{i}/{len(names)}] {name}: {time.perf_counter() - t0:.2f} s")
    return runs


def cmd_reproduce(args: argparse.Namespace) -> int:
    from .pipeline import METHODS

    task = experiment_task()
    with _output_dir(args.out, _output_names(METHODS)) as out:
        progress_line("mk3s reproduce: the chapter's experiment")
        runs = _run_methods(task, METHODS)
        summary = _write_outputs(out, task, runs, "reproduce")
    print(metrics_table(runs))
    print(f"\n{summary}")
    return EXIT_OK  # the chapter's violations are the point of this command, not a failure


def _vt_text(vt: Sequence[float]) -> str:
    return ", ".join(f"{v:.5g}" for v in vt) + " m/s"


def cmd_simulate(args: argparse.Namespace) -> int:
    from .hold import hold_response
    from .verdict import SIMULATE_ADVICE, judge, with_hold

    if args.task is None:  # no file: the chapter's experiment, as the other commands default to
        args.task = "configs/experiment.yaml"
        task = experiment_task()
    else:
        task = load_task(args.task)
    source = "task file"
    # The defaults' placeholder (the chapter's 0.02 m/s) does not run without a corner_velocity, so it
    # is not checked: each corner's analytical v_t is, as the file's own speeds would be.
    task = _check_path(task, own_speeds=task.corner_velocity_given)
    if not task.corner_velocity_given:
        from .analytic import analytic_corner_velocity

        # The defaults' placeholder is meaningless on another path: each corner's own analytical
        # v_t is a setting the arc can actually run.
        task = dataclasses.replace(task, corner_velocity=analytic_corner_velocity(task))
        source = "analytic"
        _check_length(task)  # the analytical speeds plan, but a crawl may still not fit the outputs
    with _output_dir(args.out, _output_names(("conventional", "proposed")), [args.task]) as out:
        progress_line(f"mk3s simulate: {args.task}")
        if source == "analytic" and task.corner_velocity:  # a straight line has no corner to speak of
            progress_line(
                f"mk3s simulate: {args.task} gives no corner_velocity; using each corner's analytical v_t "
                f"({_vt_text(task.corner_velocity)})"
            )
        runs = _run_methods(task, ("conventional", "proposed"))
        proposed = runs["proposed"]
        verdict = with_hold(judge(task, proposed.metrics, SIMULATE_ADVICE.format(task=args.task)), task,
                            hold_response(task, proposed.u, proposed.response.th, proposed.response.thd))  # fmt: skip
        summary = _write_outputs(
            out, task, runs, f"simulate {args.task}",
            info=_verdict_doc("proposed", verdict), sources={"proposed": source},
        )  # fmt: skip
    print(metrics_table(runs))
    print(f"\n{summary}")
    return _finish(verdict)


def _bar(done: int, total: int, text: str) -> None:
    """A one-line progress bar on stderr (redrawn in place on a terminal)."""
    width = 24
    fill = int(round(width * done / max(total, 1)))
    end = "\n" if done >= total or not sys.stderr.isatty() else ""
    print(f"\r[{'#' * fill}{'.' * (width - fill)}] {done}/{total} {text}", end=end, file=sys.stderr, flush=True)


def comparison_table(rows: Mapping[str, object]) -> str:
    """Hand-picked against tuned settings: v_t, poles, reward and the headline metrics."""
    from .envs import Outcome

    head = ["settings", "v_t m/s", "poles 1/s", "reward", "cycle s", "max contour mm", "saturated %", "(5)(6)(7)"]
    body = []
    for name, o in rows.items():
        assert isinstance(o, Outcome)
        vt = " ".join(f"{v:.5f}" for v in o.settings.corner_velocity)
        poles = " ".join(f"{p:.1f}" for p in o.settings.poles.as_tuple())
        m = o.run.metrics
        ok = "".join("y" if m.satisfies[k] else "N" for k in ("acceleration", "velocity", "tolerance"))
        if o.error is not None:
            ok += " (v_t lowered: planner rejected them)"
        body.append([
            name, vt, poles, f"{o.reward:.4f}", f"{m.cycle_time_s:.3f}", f"{1e3 * m.max_contour_error_m:.3f}",
            f"{100 * m.saturated_fraction:.2f}", ok,
        ])  # fmt: skip
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body)]
    lines = [_fmt_row(head, widths), _fmt_row(["-" * w for w in widths], widths)]
    return "\n".join(lines + [_fmt_row(r, widths) for r in body])


@dataclasses.dataclass(frozen=True, repr=False)
class TuneJob:
    """One task of ``mk3s tune``: everything a worker needs to tune it (picklable).

    Attributes
    ----------
    task : Task
        The validated task (:func:`_check_path` ran on it).
    where : str
        The task file as given, or "the chapter's path".
    method : str
        "policy", "analytic" or "search".
    model : str or None
        ``--model`` (policy only; None: the shipped policy).
    generations, popsize, seed : int
        The search budget (``--generations``, ``--popsize``, ``--seed``).
    policy : object or None
        The loaded policy (method "policy"), so that a worker need not read ``--model``.
    name : str
        The task's directory name in a fleet ("" for a single task).
    robust : float or None
        ``--robust``: the gain uncertainty of the robust analytical rule (method "analytic").
    """

    task: Task
    where: str
    method: str
    model: str | None
    generations: int
    popsize: int
    seed: int
    policy: Any = None
    name: str = ""
    robust: float | None = None

    def __repr__(self) -> str:
        return f"task {self.name} ({self.where})" if self.name else f"task {self.where}"


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What tuning one task produced, rendered but not yet written.

    Attributes
    ----------
    files : dict of str to bytes
        Every output file of the task's directory.
    command : str
        The run's command (metrics.json and the manifest).
    table : str
        The comparison table ``mk3s tune`` prints (hand-picked against tuned).
    note : str
        A note on the method's result ("" when none).
    seconds : float
        Time the method took to choose the settings (s); for "policy", observation, network and
        verification (:func:`mk3s_gym.verify.verify_settings`).
    task_seconds : float
        Time of the whole task: tuning, simulating, rendering (s).
    verdict : Verdict
        The judgement of the tuned run.
    cycle_time_s, max_contour_error_m, saturated_fraction : float
        The tuned run's cycle time (s), maximum contour error (m) and saturated fraction of the samples.
    verified : bool
        The tuned run keeps (5)-(7) on a task with planning headroom (exactly when ``verdict.ok``).
    simulations : int
        Simulations of the verification (policy: 1, or the back-off's count; the others: 1).
    """

    files: dict[str, bytes]
    command: str
    table: str
    note: str
    seconds: float
    task_seconds: float
    verdict: Verdict
    cycle_time_s: float
    max_contour_error_m: float
    saturated_fraction: float
    verified: bool
    simulations: int


def _prepare_tune(args: argparse.Namespace, file: str | None, policy: Any) -> TuneJob:
    """Load and check one task of ``mk3s tune`` (bad input raises ConfigError / ValueError)."""
    task = experiment_task() if file is None else load_task(file)
    _check_path(task, own_speeds=task.corner_velocity_given)  # a tuner replaces the placeholder speeds
    where = "the chapter's path" if file is None else file
    if args.method == "policy":
        n = len(task.corner_velocity)
        limit = getattr(policy, "max_corners", None)  # None: a policy that takes any corner count
        if limit is not None and n > limit:
            raise ConfigError(
                f"{where}: {n} corners, but the policy takes at most {limit}; "
                "use --method analytic (or --method search) for this path"
            )
        from .core.layout import unobservable_feature

        bad = unobservable_feature(task)
        if bad is not None:  # found here, before the progress line: one line of bad input
            raise ConfigError(
                f"{where}: {bad.key} = {bad.value:g} {bad.unit} is beyond what the policy observes "
                f"(at most {bad.limit:g} {bad.unit}); use --method analytic (or --method search) for this task"
            )
    return TuneJob(task, where, args.method, args.model, args.generations, args.popsize, args.seed,
                   policy if args.method == "policy" else None, robust=args.robust)  # fmt: skip


#: The lowest fraction of v_plan :func:`tune_scaling` lowers the action range's slowest corner speed to.
MIN_VT_FRACTION = 1.0e-6


def tune_scaling(task: Task) -> tuple[ActionScaling, str]:
    """The action range ``mk3s tune`` scales the reward with (and searches), and a note on it.

    The default range (:class:`~mk3s_gym.core.codec.ActionScaling`, v_t down to 1 % of v_plan),
    unless its slowest setting (every corner at its lowest v_t), which sets the reward's time
    scale, does not plan on this path (a fast v_r on short lines: a line cannot reach or leave
    1 % of it).  Then the range starts lower, at the v1 envs' 0.2 % or a tenth of it, and so
    on, down to :data:`MIN_VT_FRACTION`, at the first that plans: the path can be tuned, where
    the default range has no reward scale at all.  A task the default range plans gets it
    unchanged (and the note is "").
    """
    from .core.codec import V1_ACTION_SCALING, ActionScaling
    from .core.functional import pack, planned_duration

    default = ActionScaling()
    try:
        packed = pack(task, task.geometry)
    except ValueError:  # the path does not plan at any speed: the tuner says why
        return default, ""
    vplan, n = task.planning_rated_velocity, packed.n_vt

    def plans(f: float) -> bool:
        return planned_duration(packed, (vplan * f,) * n) is not None

    if plans(default.vt_fraction[0]):
        return default, ""
    f = V1_ACTION_SCALING.vt_fraction[0]
    while f >= MIN_VT_FRACTION:
        if plans(f):
            note = (f"v_t ranges from {f:.3g} of v_plan ({vplan * f:.4g} m/s), not "
                    f"{default.vt_fraction[0]:g}: lines too short to reach or leave that speed on this path")
            return dataclasses.replace(default, vt_fraction=(f, default.vt_fraction[1])), note
        f /= 10.0
    return default, ""  # nothing plans: the reward scales raise their reason


def _tune_range(task: Task) -> tuple[ActionScaling, TaskState | None, str]:
    """:func:`tune_scaling`'s range, the task's state prepared for it (None for the default range:
    the tuners prepare that one where they use it) and the note on it."""
    from .core import prepare

    scaling, note = tune_scaling(task)
    return scaling, (prepare(task, scaling=scaling) if note else None), note


def tune_task(job: TuneJob, progress: bool = False) -> TuneResult:
    """Tune, simulate, judge and render one task (the work of ``mk3s tune``, one task; writes nothing).

    A top-level function, so that :func:`mk3s_gym.fleet.run_map` can run it in a worker process
    or on Ray.  ``progress``: the search's progress bar on stderr.
    """
    from .analytic import analytic_settings
    from .core import Settings, transition
    from .hold import hold_response
    from .io import taught_data_csv
    from .pipeline import run_conventional
    from .search import SearchBudget, search_settings
    from .verdict import TUNE_ADVICE, judge, pole_headroom_advice, with_hold
    from .verify import STEP_UP, verify_settings

    task, method = job.task, job.method
    t_task = t0 = time.perf_counter()
    note = ""
    rob: dict[str, Any] | None = None
    verdict_rob: Verdict | None = None
    if job.robust is not None:
        # The task is planned with the robust margins: the lines run slower, and every run below
        # (the nominal servo's, the figures, taught_data.csv) is of that plan.
        task, settings, rob, verdict_rob, state, range_note = _robust_tune(task, job.robust)
    else:
        scaling, state, range_note = _tune_range(task)
        if method == "analytic":
            settings, sel = analytic_settings(task)
            if not sel.feasible:
                note = "no pole of the family keeps the constraints in the linear response; the closest is used"
        elif method == "policy":
            t1 = time.perf_counter()
            settings = job.policy.settings(task)  # the one interface a policy is relied on for
            chose = time.perf_counter() - t1
        else:
            budget = SearchBudget(maxiter=job.generations, popsize=job.popsize, seed=job.seed)
            bar = (lambda g, best: _bar(g, budget.maxiter + 1, f"stages, best reward {best:.4f}")) if progress else None
            res = search_settings(task, budget, scaling=scaling, progress=bar)
            settings = res.settings
            note = f"{res.evaluations} evaluations from the analytical start"
    if rob is not None:
        seconds = time.perf_counter() - t0
        rob["seconds"] = seconds
        ver = verify_settings(task, settings, max_simulations=1, state=state)  # the nominal servo's run
        note = rob.pop("note")
    elif method == "policy":
        # Simulated, and backed off toward the analytical settings where they break a constraint.
        ver = verify_settings(task, settings, step_ups=STEP_UP, state=state)
        seconds = chose + ver.seconds
        note = f"{_policy_text(job)}; {_verification_text(ver)}"
    else:
        seconds = time.perf_counter() - t0
        ver = verify_settings(task, settings, max_simulations=1, state=state)  # judged as they are
    if range_note:
        note = f"{note}; {range_note}" if note else range_note
    tuned = ver.outcome
    hand = transition(tuned.state, Settings(task.corner_velocity, task.poles))
    runs: dict[str, RunResult] = {"conventional": run_conventional(task), "proposed": hand.run, "tuned": tuned.run}
    # The tuned run is what taught_data.csv holds, so it is what the exit code speaks for; judged on
    # the verification's own numbers (the reference run's agree to ~1e-12), so exit 0 iff verified.
    advice = dict(TUNE_ADVICE) if method == "search" else {
        k: f"--method search, or {v}" for k, v in TUNE_ADVICE.items()
    }  # fmt: skip
    saturates = rob is None and not tuned.metrics.satisfies["acceleration"]
    poles_fix = pole_headroom_advice(task, tuned.executed.poles) if saturates else None
    if poles_fix is not None:
        # The plan's headroom is the file's poles' (5); the tuned poles may need more than that.
        advice["acceleration"] = f"{poles_fix}, or {advice['acceleration']}"
    verdict = judge(task, tuned.metrics, advice) if verdict_rob is None else verdict_rob
    # The taught data ends a fixed settling time after the plan; the servo then holds its last sample.
    hold = hold_response(task, tuned.run.u, tuned.run.response.th, tuned.run.response.thd)
    verdict = with_hold(verdict, task, hold)
    # Verified: the written data keeps the constraints, the hold after its last sample included.
    verified = (ver.verified if rob is None else bool(rob["verified"])) and hold.ok
    simulations = ver.simulations if rob is None else int(rob["simulations"])
    timed = method == "policy" or rob is not None
    doc = {
        "method": method,
        "task": job.where,
        "verified": verified,
        "simulations": simulations,
        # The policy's time, simulations included; the other methods' outputs stay byte-identical.
        **({"seconds": seconds} if timed else {}),
        "units": {"corner_velocity": "m/s", "poles": "1/s", **({"seconds": "s"} if timed else {})},
        **tuned.executed.to_dict(),  # what the taught data was made with
        "reward": tuned.reward,
        "reward_terms": tuned.terms.to_dict(),
        "metrics": tuned.run.metrics.to_dict(),
        "note": note,
        **({"verification": _verification_doc(settings, ver)} if method == "policy" else {}),
        **({"robust": rob} if rob is not None else {}),
        "hand_picked": {**Settings(task.corner_velocity, task.poles).to_dict(), "reward": hand.reward},
        **_verdict_doc("tuned", verdict),
    }
    extra = {
        "settings.json": (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode(),
        "taught_data.csv": taught_data_csv(tuned.run).encode(),
    }
    command = f"tune {job.where} --method {method}" + ("" if job.robust is None else f" --robust {job.robust:g}")
    files = _render_outputs(
        task, runs, command, extra,
        info=_verdict_doc("tuned", verdict),
        sources={"proposed": "task file" if task.corner_velocity_given else "defaults", "tuned": method},
        figures=("proposed", "tuned"),  # the comparison tune prints; conventional.csv still has the baseline
    )  # fmt: skip
    m = tuned.run.metrics
    return TuneResult(
        files, command, comparison_table({"hand-picked": hand, method: tuned}), note, seconds,
        time.perf_counter() - t_task, verdict, m.cycle_time_s, m.max_contour_error_m, m.saturated_fraction,
        verified, simulations,
    )  # fmt: skip


def _robust_tune(
    task: Task, fraction: float
) -> tuple[Task, Settings, dict[str, Any], Verdict, TaskState | None, str]:
    """``--robust``: the task planned with the robust margins, the robust rule on it, its verification
    on the fixed plants, and the verdict on them; the state of another action range than the
    default one, and the note on it (:func:`tune_scaling`; None and "" for the default)."""
    from .robust import robust_tune
    from .robust_headroom import plan_robust
    from .verdict import TUNE_ADVICE, Verdict, judge

    nominal_vplan = task.planning_rated_velocity
    own = task.corner_velocity
    task, margins = plan_robust(task, fraction)
    capped = task.corner_velocity_given and task.corner_velocity != own
    _, state, range_note = _tune_range(task)
    sel, rv = robust_tune(task, fraction, state)
    plants = rv.plants
    failing = rv.failing_plants
    doc: dict[str, Any] = {
        "fraction": fraction,
        "verification_plants": [p.to_dict() for p in plants],
        "verified": rv.verified, "simulations": rv.simulations, "step": rv.step,
        "proposal_broken": list(rv.proposal_broken), "failing_plants": list(failing), "worst_plant": rv.worst,
        "vt_scale": sel.vt_scale, "poles_feasible": sel.poles.feasible, "rule": sel.settings.to_dict(),
        "margins": None if margins is None else margins.to_dict(),
        "planning_rated_velocity_mps": task.planning_rated_velocity,
        "nominal_planning_rated_velocity_mps": nominal_vplan,
    }  # fmt: skip
    bad = rv.outcomes[failing[0]] if failing else rv.worst_outcome
    v = judge(task, bad.metrics, {k: f"a smaller --robust, or {a}" for k, a in TUNE_ADVICE.items()})
    where = f"on {len(failing)} of {len(plants)} verification plants"
    if rv.verified:
        verdict = Verdict(True, None)
    elif v.ok:  # only the corner speeds: a line too short to join them on some plant's run
        verdict = Verdict(
            False, f"{where} the planner lowered corner speeds a line is too short to join", ("plannable",)
        )
    else:
        p = plants[failing[0]] if failing else plants[rv.worst]
        kp, kv = (", ".join(f"{x:.3g}" for x in scales) for scales in (p.kp_scale, p.kv_scale))
        which = f"first: Kp x({kp}), Kv x({kv}), delay {p.delay_samples}"
        verdict = Verdict(False, f"{where} ({which}): {v.message}", v.broken)
    note = (f"robust margins for gains within +-{fraction:g}: lines planned at "
            f"{task.planning_rated_velocity:.4g} m/s (nominal {nominal_vplan:.4g} m/s), planning limits "
            f"{1 - max(task.headroom.margin):.3g} of the joint limits; robust rule: poles "
            f"{'kept' if sel.poles.feasible else 'closest to keeping'} (5)-(7) on the plants' linear response; "
            f"{rv.simulations} simulations on {len(plants)} plants, {rv.step}"
            + ("" if rv.verified else f", {len(failing)} plants break a constraint"))  # fmt: skip
    if capped:  # said, not done silently: the hand-picked run is not the file's own speeds then
        note += (f"; the task file's corner_velocity above the robust plan's {task.planning_rated_velocity:.4g} m/s "
                 "runs at that speed in the hand-picked row")  # fmt: skip
    doc["note"] = note
    return task, rv.settings, doc, verdict, state, range_note


def _policy_text(job: TuneJob) -> str:
    """Which policy chose the settings; what it says of itself, when it says it."""
    p = job.policy
    src = "the shipped policy" if job.model is None else job.model
    meta = getattr(p, "meta", None)
    algo = meta.get("algo", "?") if isinstance(meta, Mapping) else "?"
    env_id, n = getattr(p, "env_id", None), getattr(p, "n_parameters", None)
    if env_id is None or n is None:
        return src
    return f"{src} ({algo} on {env_id}, {n} parameters)"


def _constraint_text(keys: Sequence[str]) -> str:
    from .verdict import CONSTRAINTS

    number = dict(CONSTRAINTS)
    return ", ".join(f"({number[k]}) {k}" if k in number else "the corner speeds (a line too short to join them)"
                     for k in keys)  # fmt: skip


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def _verification_text(ver: Verified) -> str:
    """What the verification did, in one clause of the note."""
    sims = _plural(ver.simulations, "simulation")
    if not ver.proposal_broken:
        kept = "kept the constraints" if ver.verified else "kept (5)-(7) in the simulation"
        won = "" if ver.step == "proposed" else f"; its corner speeds' {ver.step}, which kept them too, scored best"
        return f"proposed settings {kept}{won} ({sims})"
    head = f"proposed settings broke {_constraint_text(ver.proposal_broken)}; backed off"
    if ver.step == "analytical":
        tail = "to the analytical settings" + ("" if ver.verified else ", which break a constraint too")
    else:
        tail = f"toward the analytical settings ({ver.step}), which keep the constraints"
    return f"{head} {tail} ({sims})"


def _verification_doc(proposed: Settings, ver: Verified) -> dict[str, Any]:
    """settings.json's ``verification``: the policy's settings, what they broke, which back-off step won."""
    return {
        "step": ver.step, "weight": ver.weight, "proposal_broken": list(ver.proposal_broken),
        "policy": proposed.to_dict(), "seconds": ver.seconds,
    }  # fmt: skip


def _load_policy(args: argparse.Namespace) -> Any:
    if args.method != "policy":
        return None
    from .policy import load_policy

    return load_policy(args.model)  # ValueError (one line) for a bad file, before any output


def _resolve_method(args: argparse.Namespace) -> None:
    """``--method``'s default: "analytic" with ``--robust``, else "policy"; ``--robust`` takes no other."""
    robust = getattr(args, "robust", None)
    if args.method is None:
        args.method = "policy" if robust is None else "analytic"
    elif robust is not None and args.method != "analytic":
        raise ConfigError(f"--robust is an analytical rule; drop --method {args.method} (or give --method analytic)")
    if getattr(args, "model", None) is not None and args.method != "policy":
        raise ConfigError(f"--model runs with --method policy only; drop it for --method {args.method}")
    given = [k for k in SEARCH_DEFAULTS if getattr(args, k, None) is not None]
    if given and args.method != "search":
        raise ConfigError(
            f"--{given[0]} is a search option; drop it for --method {args.method} (or give --method search)"
        )
    for k, v in SEARCH_DEFAULTS.items():
        if getattr(args, k, None) is None:
            setattr(args, k, v)
    args.robust = robust


def cmd_tune(args: argparse.Namespace) -> int:
    _resolve_method(args)
    files: list[str] = list(args.task or [])
    if len(files) > 1:
        return _tune_fleet(args, files)
    if args.ray is not None:
        raise ConfigError("--ray runs a fleet (two or more task files); drop it to tune one task here")
    if args.workers is not None:
        raise ConfigError(
            f"--workers {args.workers} runs a fleet (two or more task files) on worker processes; "
            "drop it to tune one task here"
        )
    policy = _load_policy(args)
    job = _prepare_tune(args, files[0] if files else None, policy)
    with _output_dir(args.out, _TUNE_OUTPUTS, [*files, args.model]) as out:
        progress_line(f"mk3s tune: {job.where}, method {args.method}")
        res = tune_task(job, progress=True)
        summary = _write_files(out.path, res.files, res.command)
    print(res.table)
    if res.note:
        print(f"\nnote: {res.note}")
    took = f"{args.method} took {res.seconds:.2f} s"
    if args.method == "policy":
        took += f" (network and {_plural(res.simulations, 'simulation')} verifying its settings)"
    print(f"\n{took}; {summary}")
    return _finish(res.verdict)


# --------------------------------------------------------------------------- fleets

#: Files of a fleet's own directory; a task is never given one of these names.
FLEET_FILES = ("summary.csv", "summary.md", "fleet.json")

#: Columns of summary.csv (and summary.md), one row per task.
SUMMARY_COLUMNS = (
    "name", "file", "method", "cycle_time_s", "max_contour_error_m", "saturated_fraction",
    "constraints_kept", "verified", "simulations", "broken", "exit_code", "seconds", "task_seconds",
)  # fmt: skip

#: At most this many tasks' outputs (a few MB each) are held before they are written.
FLEET_BATCH = 64


def fleet_names(files: Sequence[str]) -> list[str]:
    """Directory names of a fleet's tasks: each file's stem, a repeated one numbered.

    The first file with a stem keeps it; a later file with the same stem (compared
    without case, for case-insensitive file systems) gets ``stem-2``, ``stem-3``, ...:
    the smallest number that no other file's stem and no name given so far takes.
    The fleet's own files (:data:`FLEET_FILES`, the manifest) are never a name.

    Examples
    --------
    >>> fleet_names(["a/path.yaml", "b/path.yaml", "c/path-2.yaml", "line.yml"])
    ['path', 'path-3', 'path-2', 'line']
    """
    from .io import MANIFEST

    stems = [Path(f).stem for f in files]
    reserved = {n.casefold() for n in (*FLEET_FILES, MANIFEST, "", ".", "..")}
    taken = {s.casefold() for s in stems} | reserved
    given = set(reserved)
    names = []
    for stem in stems:
        name = stem
        if name.casefold() in given:
            k = 2
            while f"{stem}-{k}".casefold() in taken | given:
                k += 1
            name = f"{stem}-{k}"
        given.add(name.casefold())
        names.append(name)
    return names


def _csv_cell(v: Any) -> str:
    text = f"{v:.6g}" if isinstance(v, float) else "yes" if v is True else "no" if v is False else str(v)
    if any(c in text for c in ',"\n'):
        text = '"' + text.replace('"', '""') + '"'
    return text


def _fleet_rows(jobs: Sequence[TuneJob], results: Sequence[TuneResult]) -> list[dict[str, Any]]:
    return [
        {
            "name": j.name,
            "file": j.where,
            "method": j.method,
            "cycle_time_s": r.cycle_time_s,
            "max_contour_error_m": r.max_contour_error_m,
            "saturated_fraction": r.saturated_fraction,
            "constraints_kept": r.verdict.ok,
            "verified": r.verified,
            "simulations": r.simulations,
            "broken": ";".join(r.verdict.broken),
            "exit_code": EXIT_OK if r.verdict.ok else EXIT_CONSTRAINT,
            "seconds": r.seconds,
            "task_seconds": r.task_seconds,
        }  # fmt: skip
        for j, r in zip(jobs, results)
    ]


def fleet_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The fleet's summary as a plain-text table (units in the header)."""
    head = ["task", "cycle s", "max contour mm", "saturated %", "kept", "verified", "sims", "exit", "tune s",
            "task s"]  # fmt: skip
    body = [
        [
            r["name"],
            f"{r['cycle_time_s']:.3f}",
            f"{1e3 * r['max_contour_error_m']:.3f}",
            f"{100 * r['saturated_fraction']:.2f}",
            "yes" if r["constraints_kept"] else "NO (" + r["broken"] + ")",
            "yes" if r["verified"] else "no",
            str(r["simulations"]),
            str(r["exit_code"]),
            f"{r['seconds']:.2f}",
            f"{r['task_seconds']:.2f}",
        ]  # fmt: skip
        for r in rows
    ]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body)]
    lines = [_fmt_row(head, widths), _fmt_row(["-" * w for w in widths], widths)]
    return "\n".join(lines + [_fmt_row(r, widths) for r in body])


def _summary_md(rows: Sequence[Mapping[str, Any]], settings: Mapping[str, Any]) -> str:
    lines = [
        "# mk3s tune: fleet summary",
        "",
        f"{len(rows)} tasks, method `{settings['method']}`"
        + (
            f", search budget: {settings['generations']} generations, popsize {settings['popsize']}"
            if settings["method"] == "search"
            else ""
        )  # fmt: skip
        + f", seed {settings['seed']}"
        + (f", model `{settings['model']}`" if settings["method"] == "policy" and settings["model"] else "")
        + f"; ran on {settings['ran_on']}; exit code {settings['exit_code']}.",
        "",
        "Units: cycle time s, max contour error m, saturated fraction of the samples (0-1), seconds s "
        "(`seconds`: choosing the settings, a policy's verification included; `task_seconds`: the whole "
        "task). `verified`: the written settings' simulation keeps the constraints; `simulations`: runs of "
        "that verification. Each task's files are in its own directory, `NAME/`.",
        "",
        "| " + " | ".join(SUMMARY_COLUMNS) + " |",
        "|" + "|".join("---" if c in ("name", "file", "method", "broken") else "---:" for c in SUMMARY_COLUMNS) + "|",
    ]
    for r in rows:
        lines.append("| " + " | ".join(_csv_cell(r[c]).replace("|", "\\|") for c in SUMMARY_COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def _ray_text(exc: BaseException, address: str) -> str:
    from .fleet import RAY_INSTALL_HINT

    if isinstance(exc, ImportError):
        return f"--ray {address}: Ray is not installed; {RAY_INSTALL_HINT}"
    return str(exc).replace(f"ray address {address!r}", f"--ray {address}", 1)


def _tune_fleet(args: argparse.Namespace, files: list[str]) -> int:
    """``mk3s tune A.yaml B.yaml ...``: every task checked, then tuned on workers or Ray, then written."""
    from .fleet import TaskError, run_map

    # Bad input of any kind is found before any task is tuned or anything is written.
    policy = _load_policy(args)
    names = fleet_names(files)
    jobs = []
    for f, n in zip(files, names):
        try:
            jobs.append(dataclasses.replace(_prepare_tune(args, f, policy), name=n))
        except (ConfigError, ValueError) as exc:  # say which file, when the message does not
            msg = str(exc)
            raise ConfigError(msg if msg.startswith(f"{f}:") else f"{f}: {msg}") from None
    if args.ray is not None:  # connect now: a missing Ray or a wrong address is bad input too
        from .fleet import connect_ray

        try:
            connect_ray(args.ray, args.workers)
        except (ImportError, ConnectionError) as exc:
            raise ConfigError(_ray_text(exc, args.ray)) from None
    workers = args.workers
    n_local = min(workers or os.cpu_count() or 1, len(jobs))
    if args.ray is not None:
        ran_on = f"Ray ({args.ray}" + (f", at most {workers} tasks at once)" if workers else ")")
    else:
        ran_on = f"{n_local} local worker processes" if n_local > 1 else "this process"
    with contextlib.ExitStack() as stack:
        inputs = [*files, args.model]
        out = stack.enter_context(_output_dir(args.out, FLEET_FILES, inputs))
        task_dirs = [stack.enter_context(_output_dir(str(out.path / n), _TUNE_OUTPUTS, inputs)) for n in names]
        progress_line(f"mk3s tune: {len(jobs)} tasks, method {args.method}, on {ran_on}")
        t0 = time.perf_counter()
        results: list[TuneResult] = []
        n_files = 0
        batch = max(FLEET_BATCH, 4 * (workers or os.cpu_count() or 1))
        for lo in range(0, len(jobs), batch):
            part = jobs[lo : lo + batch]
            label = "mk3s tune" if len(jobs) <= batch else f"mk3s tune {lo + 1}-{lo + len(part)}/{len(jobs)}"
            try:
                done = run_map(tune_task, part, workers=workers, ray_address=args.ray, progress=label)
            except TaskError as exc:
                if isinstance(exc.original, (ConfigError, ValueError)):
                    raise ConfigError(f"{exc.item!r}: {exc.original}") from None
                raise
            except (ImportError, ConnectionError) as exc:  # Ray missing or not reachable: nothing ran yet
                raise ConfigError(_ray_text(exc, args.ray)) from None
            for res, d in zip(done, task_dirs[lo : lo + batch]):
                _write_files(d.path, res.files, res.command)
                n_files += len(res.files)
            results += [dataclasses.replace(r, files={}) for r in done]  # the bytes are written: let them go
        wall = time.perf_counter() - t0
        rows = _fleet_rows(jobs, results)
        broken = [(j, r) for j, r in zip(jobs, results) if not r.verdict.ok]
        code = EXIT_CONSTRAINT if broken else EXIT_OK
        settings = {
            "command": "tune " + " ".join(files) + f" --method {args.method}",
            "method": args.method, "model": args.model if args.method == "policy" else None,
            "generations": args.generations, "popsize": args.popsize, "seed": args.seed,
            "workers": workers if args.ray is not None else n_local, "ray": args.ray, "ran_on": ran_on,
            "units": {"cycle_time_s": "s", "max_contour_error_m": "m", "saturated_fraction": "fraction of samples",
                      "seconds": "s", "task_seconds": "s"},
            "tasks": [{"name": j.name, "file": j.where, "dir": f"{j.name}/"} for j in jobs],
            "exit_code": code, "wall_seconds": wall,
        }  # fmt: skip
        csv_text = (
            ",".join(SUMMARY_COLUMNS)
            + "\n"
            + "".join(",".join(_csv_cell(r[c]) for c in SUMMARY_COLUMNS) + "\n" for r in rows)
        )
        summary = _write_files(out.path, {
            "summary.csv": csv_text.encode(),
            "summary.md": _summary_md(rows, settings).encode(),
            "fleet.json": (json.dumps(settings, indent=2, allow_nan=False) + "\n").encode(),
        }, settings["command"])  # fmt: skip
    print(fleet_table(rows))
    print(f"\n{len(jobs)} tasks in {wall:.1f} s on {ran_on}; wrote {n_files} files to {len(jobs)} task "
          f"directories in {out.path}/ (NAME/); {summary}")  # fmt: skip
    for j, r in broken:
        progress_line(f"mk3s: {j.name} ({j.where}): {r.verdict.message}")
    return code


def int_at_least(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """An argparse ``type``: parse an integer that is at least ``lo`` (and at most ``hi``).

    Parameters
    ----------
    lo : int
        The smallest value accepted.
    hi : int, optional
        The largest value accepted (None: no bound).

    Returns
    -------
    callable
        ``parse(text: str) -> int``; it raises :class:`argparse.ArgumentTypeError`
        (argparse then exits 2 with a one-line error naming the value) for text
        that is not an integer or is below ``lo``.

    Examples
    --------
    >>> parser.add_argument("--workers", type=int_at_least(1))  # doctest: +SKIP
    """

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"{v} must be an integer >= {lo}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"{v} must be an integer in [{lo}, {hi}]")
        return v

    return parse


def fraction_below_one(text: str) -> float:
    """An argparse ``type``: a number in [0, 1) (``--robust``); ArgumentTypeError (exit 2) otherwise."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and 0.0 <= v < 1.0):
        raise argparse.ArgumentTypeError(f"{text} must be a fraction in [0, 1) (0.2: gains within +-20 %)")
    return v


_positive_int = int_at_least(1)
_seed = int_at_least(0)
#: Budgets far past any useful search, whose candidate arrays would exhaust the memory.
MAX_GENERATIONS, MAX_POPSIZE = 100_000, 1_000


class _HelpFormatter(argparse.HelpFormatter):
    """Wraps one-line paragraphs as argparse does; keeps paragraphs written on several lines
    (the exit-code tables) as they are."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        out = []
        for para in text.split("\n\n"):
            if "\n" in para:
                out.append("\n".join(indent + ln for ln in para.splitlines()))
            else:
                out.append(super()._fill_text(para, width, indent))
        return "\n\n".join(out)


_FLEET_HELP = (
    "Several task files tune a fleet: every file is checked first (a bad one exits 2 before anything is "
    "tuned or written), then each task is tuned on its own, with the same --method, budget and --seed, "
    "on --workers local processes or on Ray (--ray); its result does not depend on how many run at once. "
    "DIR/NAME/ (NAME: the file's stem; a repeated stem becomes NAME-2, NAME-3, ... in the order given) gets "
    "exactly what 'mk3s tune FILE --out DIR/NAME' writes. DIR/summary.csv and DIR/summary.md have one "
    "row per task: name, file, method, cycle_time_s, max_contour_error_m, saturated_fraction (of the "
    "samples), constraints_kept, verified (the written settings' simulation keeps them: exit code 0), "
    "simulations (of that verification: 1 to 5 for a policy: its settings, a step-up, and up to 3 backed-off "
    "ones), broken (the "
    "constraints broken), exit_code (0 or 3, as the task alone would exit), seconds (choosing the settings; "
    "policy: its verification included) and task_seconds (the whole task); DIR/fleet.json has "
    "the fleet's settings. --workers and --ray apply to fleets only."
)

_FLEET_EXIT_CODES = """\
exit codes:
  0  done; the settings written keep constraints (5) no saturation, (6) speed <= v_r
     and (7) contour error <= rho in the simulation (a fleet: for every task)
  2  bad input: one line on stderr (mk3s: error: ...) names the bad value (a fleet:
     in which task file) and what would be valid; nothing is written
  3  done and the files are written, but the result breaks a constraint: one line on
     stderr names the constraint, by how much it is broken, and what to change
     (a fleet: one such line per task that breaks one, starting with the task)"""

_REPRODUCE_EXIT = """\
exit codes:
  0  done (the chapter's violations are shown on purpose, not judged)
  2  bad input (--out): one line on stderr (mk3s: error: ...); nothing is written"""


#: ``mk3s tune``'s search options and their defaults (given with another method, they are an error).
SEARCH_DEFAULTS = {"generations": 20, "popsize": 10, "seed": 0}


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr, ``<prog>: error: <message>``,
    with exit code 2 (``--help`` shows the usage); its subcommands' parsers are of this class too."""

    def error(self, message: str) -> Any:  # type: ignore[override]
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog="mk3s",
        description="Realizable trajectories, feed-forward compensation and a saturating servo "
        "for the Performer MK-3s arm (Munasinghe & Nakamura). Units: m, s, rad.",
        epilog=_EXIT_CODES,
        formatter_class=_HelpFormatter,
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser(
        "reproduce",
        help="run the chapter's experiment for the four methods",
        description="Run the chapter's experiment (configs/experiment.yaml) for conventional, proposed, "
        "proposed_uncompensated and proposed_safe; print a table; write metrics.json, one CSV per method, "
        "config.yaml and the figures fig6_velocity_acceleration.png and fig7_paths.png (a zoom on every corner).",
        epilog=_REPRODUCE_EXIT + "\n\n" + _OUTPUTS,
        formatter_class=_HelpFormatter,
    )
    r.add_argument("--out", default="out/reproduce", metavar="DIR", help="output directory (default: %(default)s)")
    r.set_defaults(func=cmd_reproduce)
    s = sub.add_parser(
        "simulate",
        help="run the proposed pipeline on your own task file",
        description="Plan, compensate and simulate a task file (YAML: waypoints (m), rated_velocity (m/s), "
        "corner_velocity (m/s, one or per corner), max_joint_acceleration (rad/s^2, one or per joint), "
        "tolerance (m), servo {kp, kv} (1/s), poles {mu1, mu2, gamma} (1/s), sample_time (s), robot {links} (m)). "
        "Missing keys default to the chapter's experiment, except corner_velocity: without it each corner "
        "runs at its analytical v_t (the largest arc speed the joints allow; 'mk3s tune --method analytic'). "
        "The exit code judges the proposed run.",
        epilog=_EXIT_CODES + "\n\n" + _OUTPUTS,
        formatter_class=_HelpFormatter,
    )
    s.add_argument("task", nargs="?", default=None, metavar="TASK.yaml",
                   help="task file (default: the chapter's experiment, configs/experiment.yaml)")  # fmt: skip
    s.add_argument("--out", default="out/simulate", metavar="DIR", help="output directory (default: %(default)s)")
    s.set_defaults(func=cmd_simulate)
    t = sub.add_parser(
        "tune",
        help="choose the corner velocities and compensator poles of a task, or of many (default: the chapter's path)",
        description="Tune the corner tangential velocities v_t (m/s) and the compensator poles (1/s) of a task "
        "file, or of the chapter's path when none is given. 'policy' (the default) runs the policy shipped in the "
        "package (a per-corner network trained with PPO on RandomPath-v1: any corner count and servo) and "
        "simulates its settings and one step-up: where they break a "
        "constraint they are backed off toward the analytical ones, which are the last resort (at most 5 "
        "simulations; docs/tuning.md); 'analytic' derives them (docs/analytic.md); 'search' "
        "maximises the env's reward by differential evolution from the analytical start. Writes settings.json "
        "(with verified, simulations and, for 'policy', seconds), "
        "taught_data.csv (t_s, u1_rad, u2_rad, u3_rad) and the outputs of 'mk3s simulate', and prints the tuned "
        "settings against the task's hand-picked ones (the chapter's 0.02 m/s and -60, -60, -200 by default). "
        "The exit code judges the tuned run (what taught_data.csv holds).\n\n" + _FLEET_HELP,
        epilog=_FLEET_EXIT_CODES + "\n\n" + _OUTPUTS,
        formatter_class=_HelpFormatter,
    )
    t.add_argument("task", nargs="*", default=[], metavar="TASK.yaml",
                   help="task files: none (the chapter's path), one, or several (a fleet, below)")  # fmt: skip
    t.add_argument("--method", choices=("policy", "analytic", "search"), default=None,
                   help="default: policy (the shipped per-corner policy, any corner count and servo; its "
                        "settings are simulated and, where they break a constraint, backed off toward the "
                        "analytical ones, so exit 0 means verified; docs/tuning.md)")  # fmt: skip
    t.add_argument("--robust", type=fraction_below_one, default=None, metavar="FRACTION",
                   help="robust analytical settings for servo gains (Kp, Kv per joint) anywhere within "
                        "+-FRACTION of the task's (0 <= FRACTION < 1), verified on 16 fixed corner plants at a "
                        "2-sample delay; exit 3 if they break a constraint on one (docs/robust.md); takes "
                        "--method analytic only")  # fmt: skip
    t.add_argument("--model", default=None, metavar="PATH",
                   help="policy: a policy.npz or model.zip of 'mk3s train' (default: the shipped policy)")  # fmt: skip
    t.add_argument("--out", default="out/tune", metavar="DIR", help="output directory (default: %(default)s)")
    t.add_argument("--generations", type=int_at_least(1, MAX_GENERATIONS), default=None, metavar="N",
                   help="search: differential-evolution generations "
                        f"(default: {SEARCH_DEFAULTS['generations']})")  # fmt: skip
    t.add_argument("--popsize", type=int_at_least(1, MAX_POPSIZE), default=None, metavar="N",
                   help=f"search: population per dimension (default: {SEARCH_DEFAULTS['popsize']})")  # fmt: skip
    t.add_argument("--seed", type=_seed, default=None,
                   help="search: random seed, the same for every task of a fleet "
                        f"(default: {SEARCH_DEFAULTS['seed']})")  # fmt: skip
    t.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                   help="a fleet: tasks tuned at once, each in a worker process (default: every core); "
                        "1 tunes them one by one in this process; with --ray: at most N tasks at once "
                        "(default: as many as Ray schedules)")  # fmt: skip
    t.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="a fleet: tune on Ray instead of local processes; 'auto' connects to the running "
                        "cluster ('ray start --head', or RAY_ADDRESS), HOST:PORT or ray://HOST:PORT to that "
                        "one, 'local' starts Ray on this machine for this run (needs: pip install "
                        "'mk3s-gym[cluster]')")  # fmt: skip
    t.set_defaults(func=cmd_tune)
    from .agents import evaluate as _evaluate
    from .agents import train as _train

    tr = sub.add_parser(
        "train",
        help="train an SB3 agent (PPO, SAC, TD3) to choose the settings (needs the rl extra)",
        description=(_train.__doc__ or "").split("\n\n")[0]
        + " Hyperparameters: configs/<algo>.yml (rl-baselines3-zoo's format) and configs/mk3s_train.yaml.",
    )
    _train.add_arguments(tr)
    tr.set_defaults(func=_needs_rl(_train.run))
    ev = sub.add_parser(
        "evaluate",
        help="set a policy's settings against the analytical and the search tuner's on held-out tasks",
        description=(_evaluate.__doc__ or "").split("\n\n")[0],
    )
    _evaluate.add_arguments(ev)
    ev.set_defaults(func=_evaluate.run)
    return p


def _needs_rl(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Run ``fn``, or say in one line how to install torch and SB3 when they are missing."""

    def wrapped(args: argparse.Namespace) -> int:
        try:
            import stable_baselines3  # noqa: F401
            import torch  # noqa: F401
        except ImportError as exc:
            print(f"mk3s: error: {exc.name} is not installed; pip install -e '.[rl]' (CPU torch 2.13.0)",
                  file=sys.stderr)  # fmt: skip
            return EXIT_USAGE
        return fn(args)

    return wrapped


#: Printed once when numba compiles a kernel (a fresh cache).  Not an ``mk3s: `` line: those are
#: the errors (exit 2) and the verdicts (exit 3).
COMPILE_NOTICE = "note: compiling the numba kernels (first run only: about 2 min; later runs load them from the cache)"

#: A compile notice held back (:func:`compile_notice` with ``defer``): printed before the next progress
#: line, or never, when the command ends first (bad input: its error stays the only line on stderr).
_PENDING_NOTICE: list[str] = []


def _flush_notice() -> None:
    while _PENDING_NOTICE:
        print(_PENDING_NOTICE.pop(0), file=sys.stderr, flush=True)


@contextlib.contextmanager
def compile_notice(defer: bool = False) -> Iterator[None]:
    """Print :data:`COMPILE_NOTICE` once if, and when, numba actually compiles a kernel.

    numba fires its ``numba:compile`` event only on a real compilation, not when it
    loads a kernel from its on-disk cache, so a warm run prints nothing.  ``defer``
    (``main``): where stderr is not a terminal, the notice waits for the command's first
    progress line and is dropped if the command ends before one (its checks of the input
    compiled a kernel, and found the input bad: the error is then the one line on stderr).
    """
    from numba.core import event

    class Notice(event.Listener):
        shown = False

        def on_start(self, ev: event.Event) -> None:
            if not self.shown:
                self.shown = True
                if defer and not _isatty(sys.stderr):
                    _PENDING_NOTICE[:] = [COMPILE_NOTICE]
                else:
                    progress_line(COMPILE_NOTICE)

        def on_end(self, ev: event.Event) -> None:
            pass

    try:
        with event.install_listener("numba:compile", Notice()):
            yield
    finally:
        _PENDING_NOTICE.clear()


def _isatty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if argv is not None:
        args.argv = list(argv)[1:]  # the subcommand's own arguments (mk3s train records them)
    if args.command is None:  # nothing asked: the overview of the commands
        parser.print_help()
        return 0
    try:
        # errstate: a coordinate such as 1e+200 m overflows numpy's squares before the check that
        # rejects it in one line; the warnings would come first.
        with compile_notice(defer=True), warnings.catch_warnings(), np.errstate(over="ignore"):
            # gymnasium's two-line "out of date" notice for a v0 id the user chose (or train's
            # default) would break the one-line rule of every error after it; the ids are kept on purpose.
            warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"gymnasium\.envs\.registration")
            return int(args.func(args))
    except (ConfigError, ValueError) as exc:
        # User mistakes (bad task file, bad --out, infeasible path): one line, no traceback.
        print(f"mk3s: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
