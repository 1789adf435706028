"""The ``mk3s`` command line.

``mk3s reproduce [--out DIR]``
    The chapter's experiment (configs/experiment.yaml) for the four methods.
``mk3s simulate TASK.yaml [--out DIR]``
    The proposed pipeline (and the conventional baseline) on a user's task.
``mk3s tune [TASK.yaml] --method analytic|search [--out DIR]``
    Corner velocities and poles for a task (default: the chapter's path).

Bad input gets a one-line error and exit code 2; outputs are written only
after every run succeeded, each file whole (temporary file, then rename).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import yaml

from .config import ConfigError, Task, experiment_task, load_task

if TYPE_CHECKING:  # the pipeline (numba, scipy) is imported only when a command runs
    from .pipeline import RunResult

EXIT_USAGE = 2


def _progress(msg: str) -> None:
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


def _write_outputs(
    out: Path, task: Task, runs: Mapping[str, RunResult], command: str, extra: Mapping[str, bytes] | None = None
) -> list[Path]:
    from . import plots
    from .io import atomic_write_bytes, run_csv
    from .pipeline import kinematic_corner_limits

    doc = {
        "command": command,
        "units": {"time": "s", "length": "m", "angle": "rad", "speed": "m/s", "acceleration": "rad/s^2"},
        # null where a waypoint is collinear (no corner, no limit)
        "kinematic_corner_limit_mps": [v if math.isfinite(v) else None for v in kinematic_corner_limits(task)],
        "methods": {
            name: {**r.metrics.to_dict(), "corner_velocity_mps": list(r.corner_velocity)}
            for name, r in runs.items()
        },
    }
    fig_runs = {k: runs[k] for k in ("conventional", "proposed", "proposed_safe", "tuned") if k in runs}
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
    for name, data in files.items():
        atomic_write_bytes(out / name, data)
    return [out / name for name in files]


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
        _progress(f"[{i}/{len(names)}] {name}: {time.perf_counter() - t0:.2f} s")
    return runs


def cmd_reproduce(args: argparse.Namespace) -> int:
    task = experiment_task()
    _progress("mk3s reproduce: the chapter's experiment (first run compiles the numba kernels, ~30 s)")
    from .pipeline import METHODS

    runs = _run_methods(task, METHODS)
    written = _write_outputs(Path(args.out), task, runs, "reproduce")
    print(metrics_table(runs))
    print(f"\nwrote {len(written)} files to {args.out}/")
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    task = load_task(args.task)
    _progress(f"mk3s simulate: {args.task}")
    runs = _run_methods(task, ("conventional", "proposed"))
    written = _write_outputs(Path(args.out), task, runs, f"simulate {args.task}")
    print(metrics_table(runs))
    print(f"\nwrote {len(written)} files to {args.out}/")
    return 0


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


def cmd_tune(args: argparse.Namespace) -> int:
    from .analytic import Settings, analytic_settings
    from .envs import execute
    from .io import taught_data_csv
    from .pipeline import run_conventional
    from .search import SearchBudget, search_settings

    task = experiment_task() if args.task is None else load_task(args.task)
    where = "the chapter's path" if args.task is None else args.task
    budget = SearchBudget(maxiter=args.generations, popsize=args.popsize, seed=args.seed)
    if args.method == "policy":
        from .policy import load_policy

        policy = load_policy(args.model)  # ValueError (one line) for a bad file, before any output
    _progress(f"mk3s tune: {where}, method {args.method} (first run compiles the numba kernels, ~30 s)")
    t0 = time.perf_counter()
    note = ""
    if args.method == "analytic":
        settings, sel = analytic_settings(task)
        if not sel.feasible:
            note = "no pole of the family keeps the constraints in the linear response; the closest is used"
    elif args.method == "policy":
        t1 = time.perf_counter()
        settings = policy.settings(task)
        seconds = time.perf_counter() - t1
        src = "the shipped policy" if args.model is None else args.model
        note = f"{src} ({policy.meta.get('algo', '?')} on {policy.env_id}, {policy.n_parameters} parameters)"
    else:
        res = search_settings(
            task, budget, progress=lambda g, best: _bar(g, budget.maxiter + 1, f"stages, best reward {best:.4f}")
        )
        settings = res.settings
        note = f"{res.evaluations} evaluations from the analytical start"
    if args.method != "policy":
        seconds = time.perf_counter() - t0
    tuned = execute(task, settings)
    hand = execute(task, Settings(task.corner_velocity, task.poles))
    runs: dict[str, RunResult] = {"conventional": run_conventional(task), "proposed": hand.run, "tuned": tuned.run}
    doc = {
        "method": args.method,
        "task": where,
        "units": {"corner_velocity": "m/s", "poles": "1/s"},
        **tuned.executed.to_dict(),  # what the taught data was made with
        "reward": tuned.reward,
        "reward_terms": tuned.terms.to_dict(),
        "metrics": tuned.run.metrics.to_dict(),
        "note": note,
        "hand_picked": {**Settings(task.corner_velocity, task.poles).to_dict(), "reward": hand.reward},
    }
    extra = {
        "settings.json": (json.dumps(doc, indent=2, allow_nan=False) + "\n").encode(),
        "taught_data.csv": taught_data_csv(tuned.run).encode(),
    }
    written = _write_outputs(Path(args.out), task, runs, f"tune {where} --method {args.method}", extra)
    print(comparison_table({"hand-picked": hand, args.method: tuned}))
    if note:
        print(f"\nnote: {note}")
    print(f"\n{args.method} took {seconds:.2f} s; wrote {len(written)} files to {args.out}/")
    return 0


def _int_at_least(lo: int) -> Callable[[str], int]:
    """An argparse type: an integer >= lo (a bad value exits 2 with a one-line error)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"{v} must be an integer >= {lo}")
        return v

    return parse


_positive_int = _int_at_least(1)
_seed = _int_at_least(0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mk3s",
        description="Realizable trajectories, feed-forward compensation and a saturating servo "
        "for the Performer MK-3s arm (Munasinghe & Nakamura). Units: m, s, rad.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser(
        "reproduce",
        help="run the chapter's experiment for the four methods",
        description="Run the chapter's experiment (configs/experiment.yaml) for conventional, proposed, "
        "proposed_uncompensated and proposed_safe; print a table; write metrics.json, one CSV per method, "
        "config.yaml and the figures fig6_velocity_acceleration.png and fig7_paths.png.",
    )
    r.add_argument("--out", default="out/reproduce", metavar="DIR", help="output directory (default: %(default)s)")
    r.set_defaults(func=cmd_reproduce)
    s = sub.add_parser(
        "simulate",
        help="run the proposed pipeline on your own task file",
        description="Plan, compensate and simulate a task file (YAML: waypoints (m), rated_velocity (m/s), "
        "corner_velocity (m/s, one or per corner), max_joint_acceleration (rad/s^2, one or per joint), "
        "tolerance (m), servo {kp, kv} (1/s), poles {mu1, mu2, gamma} (1/s), sample_time (s), robot {links} (m)). "
        "Missing keys default to the chapter's experiment.",
    )
    s.add_argument("task", metavar="TASK.yaml", help="task file")
    s.add_argument("--out", default="out/simulate", metavar="DIR", help="output directory (default: %(default)s)")
    s.set_defaults(func=cmd_simulate)
    t = sub.add_parser(
        "tune",
        help="choose the corner velocities and compensator poles of a task (default: the chapter's path)",
        description="Tune the corner tangential velocities v_t (m/s) and the compensator poles (1/s) of a task "
        "file, or of the chapter's path when none is given. 'policy' (the default) runs the policy shipped in the "
        "package (PPO on RandomPath-v0; well under 1 ms); 'analytic' derives them (docs/analytic.md); 'search' "
        "maximises the env's reward by differential evolution from the analytical start. Writes settings.json, "
        "taught_data.csv (t, u1, u2, u3: s, rad) and the outputs of 'mk3s simulate', and prints the tuned "
        "settings against the task's hand-picked ones (the chapter's 0.02 m/s and -60, -60, -200 by default).",
    )
    t.add_argument("task", nargs="?", default=None, metavar="TASK.yaml", help="task file (default: the chapter's)")
    t.add_argument("--method", choices=("policy", "analytic", "search"), default="policy",
                   help="default: %(default)s (the shipped policy: it meets the issue-4 targets on 200 held-out "
                        "RandomPath tasks)")  # fmt: skip
    t.add_argument("--model", default=None, metavar="PATH",
                   help="policy: a policy.npz or model.zip of 'mk3s train' (default: the shipped policy)")  # fmt: skip
    t.add_argument("--out", default="out/tune", metavar="DIR", help="output directory (default: %(default)s)")
    t.add_argument("--generations", type=_positive_int, default=20, metavar="N",
                   help="search: differential-evolution generations (default: %(default)s)")  # fmt: skip
    t.add_argument("--popsize", type=_positive_int, default=10, metavar="N",
                   help="search: population per dimension (default: %(default)s)")  # fmt: skip
    t.add_argument("--seed", type=_seed, default=0, help="search: random seed (default: %(default)s)")
    t.set_defaults(func=cmd_tune)
    from .agents import evaluate as _evaluate
    from .agents import train as _train

    tr = sub.add_parser(
        "train",
        help="train an SB3 agent (PPO, SAC, TD3) to choose the settings (needs the rl extra)",
        description=(_train.__doc__ or "").split("\n\n")[0] + " Hyperparameters: configs/agents.yaml.",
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


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if argv is not None:
        args.argv = list(argv)[1:]  # the subcommand's own arguments (mk3s train records them)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args.func(args))
    except (ConfigError, ValueError) as exc:
        # User mistakes (bad task file, infeasible path): one line, no traceback.
        print(f"mk3s: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
