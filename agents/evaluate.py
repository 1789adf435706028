"""Score a tuning policy, as proposed and verified, on held-out tasks against the analytical and the search settings.

The command line of ``mk3s evaluate`` (and ``python agents/evaluate.py``):
options, progress bar, exit codes.  The work is in three modules, one concept
each:

:mod:`mk3s_gym.agents.records`
    The typed results (per method, per task, summary, report) and their JSON form.
:mod:`mk3s_gym.agents.evaluation`
    Running the learned, verified, analytical and search settings on the held-out tasks.
:mod:`mk3s_gym.agents.report`
    report.md's tables, the three figures, and writing the report files.

Run as ``python agents/evaluate.py --help`` or ``mk3s evaluate --help``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import replace

from mk3s_gym.agents.evaluation import evaluate
from mk3s_gym.agents.records import PACKAGED_REFERENCE, load_reference
from mk3s_gym.agents.report import summary_table, write_report

from mk3s_gym import ENV_IDS
from mk3s_gym.cli import OneLineParser
from mk3s_gym.cli import int_at_least as _int_at_least
from mk3s_gym.io import prepare_output_dir
from mk3s_gym.policy import SHIPPED_POLICY, load_policy
from mk3s_gym.search import SearchBudget
from mk3s_gym.tasks import TEST_TASK_SEED, VALIDATION_TASK_SEED

EXIT_USAGE = 2
#: The most held-out tasks of one evaluation: the test seeds end where the validation seeds begin.
MAX_EPISODES = VALIDATION_TASK_SEED - TEST_TASK_SEED


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``mk3s evaluate`` to ``parser``."""
    d = SearchBudget()
    pos, nonneg = _int_at_least(1), _int_at_least(0)
    parser.add_argument(
        "--model",
        metavar="PATH",
        default=None,
        help=f"policy: .npz from mk3s train, or an SB3 .zip (default: the shipped {SHIPPED_POLICY})",
    )
    parser.add_argument(
        "--env",
        metavar="ID",
        default="mk3s_gym/RandomPath-v1",  # the shipped policy's env
        choices=ENV_IDS,
        help=f"env whose held-out tasks are scored, one of: {', '.join(ENV_IDS)}; RandomPath-vN: its test "
        f"tasks, ChapterPath-vN: the env's one task (default: %(default)s)",
    )
    parser.add_argument(
        "--episodes",
        # At most the test seeds' block: the validation seeds of training start right after it.
        type=_int_at_least(1, MAX_EPISODES),
        default=200,
        metavar="N",
        help=f"held-out tasks, RandomPath seeds {TEST_TASK_SEED}.., 1 to {MAX_EPISODES} (ChapterPath has one) "
        "(default: %(default)s)",
    )
    parser.add_argument("--out", default="out/evaluate", metavar="DIR", help="output directory (default: %(default)s)")
    parser.add_argument(
        "--workers",
        type=pos,
        default=None,
        metavar="N",
        help="tasks evaluated at once, each in a worker process (default: every core); 1 evaluates them "
        "one by one in this process; with --ray: at most N tasks at once (default: as many as Ray schedules); "
        "the report is the same for any N but for its timings",
    )
    parser.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="evaluate on Ray instead of local processes; 'auto' connects to the running cluster "
        "('ray start --head', or RAY_ADDRESS), HOST:PORT or ray://HOST:PORT to that one, 'local' starts "
        "Ray on this machine for this run (needs: pip install 'mk3s-gym[cluster]')",
    )
    parser.add_argument(
        "--search-generations",
        type=pos,
        default=d.maxiter,
        metavar="N",
        help="search: differential-evolution generations (default: %(default)s)",
    )
    parser.add_argument(
        "--search-popsize",
        type=pos,
        default=d.popsize,
        metavar="N",
        help="search: population per dimension (default: %(default)s)",
    )
    parser.add_argument(
        "--search-polish",
        type=nonneg,
        default=d.polish_evals,
        metavar="N",
        help="search: compass-search evaluations after it (default: %(default)s)",
    )
    parser.add_argument(
        "--seed", type=nonneg, default=d.seed, metavar="N", help="search: random seed (default: %(default)s)"
    )
    parser.add_argument(
        "--reference",
        metavar="REPORT.json",
        default=None,
        help="reuse the analytical + search results of a previous report where env, task and budget match; "
        f"'{PACKAGED_REFERENCE}': those shipped with mk3s_gym for --env (its test tasks, the default budget: "
        "docs/reference.md)",
    )


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``mk3s evaluate`` (one-line usage errors, exit code 2)."""
    p = OneLineParser(
        prog="mk3s evaluate",
        description="Score a tuning policy on held-out tasks, its proposal as it is (learned) and verified "
        "(simulated, backed off toward the analytical settings where it breaks a constraint, as mk3s tune "
        "--method policy does), against the analytical settings and a search from them: per task v_t (m/s), "
        "poles (1/s), reward, cycle time (s), max contour error (m), saturation, constraints, regret vs search "
        "and times.  Writes report.json, report.md, evaluate.yaml (the resolved options) and three PNGs.",
    )
    add_arguments(p)
    return p


def resolved_config(args: argparse.Namespace, model: str) -> dict[str, object]:
    """The run's options with their defaults filled in, as ``evaluate.yaml`` records them.

    ``workers``: None is every core (or, with ``ray``, as many tasks as Ray schedules); the
    report does not depend on it but for its timings."""
    return {
        "model": model,
        "env": args.env,
        "episodes": args.episodes,
        "out": str(args.out),
        "workers": args.workers,
        "ray": args.ray,
        "reference": args.reference,
        "search": {
            "generations": args.search_generations,
            "popsize": args.search_popsize,
            "polish_evals": args.search_polish,
            "seed": args.seed,
        },
    }


def run(args: argparse.Namespace) -> int:
    """Run ``mk3s evaluate`` with parsed ``args``; 0 on success, 2 on bad input (one line on stderr)."""
    prog = "mk3s evaluate"
    out = None
    try:
        out = prepare_output_dir(args.out)  # before any work: a bad --out is exit 2 at once
        policy = load_policy(args.model)
        reference = None if args.reference is None else load_reference(args.reference, args.env)
        budget = SearchBudget(
            maxiter=args.search_generations,
            popsize=args.search_popsize,
            seed=args.seed,
            polish_evals=args.search_polish,
        )
        if args.env not in ENV_IDS:
            raise ValueError(f"env id {args.env!r} is not one of {', '.join(ENV_IDS)}")
        t0 = time.perf_counter()
        report = evaluate(
            policy,
            args.env,
            args.episodes,
            budget,
            args.workers,
            reference,
            progress=prog,
            ray_address=args.ray,
        )
        src = str(SHIPPED_POLICY if args.model is None else args.model)
        report = replace(report, policy_source=src)
        written = write_report(report, args.out, config=resolved_config(args, src))
    except (ValueError, ConnectionError) as exc:  # bad model, reference, task or --ray; Ray unreachable
        if out is not None:
            out.discard()
        message = str(exc)
        if args.ray is not None:  # the fleet names the address as run_map's argument: name the option
            message = message.replace(f"ray address {args.ray!r}", f"--ray {args.ray}", 1)
        print(f"{prog}: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except BaseException:  # interrupted, or out of memory: leave no half-made --out behind
        if out is not None:
            out.discard()
        raise
    for note in report.notes:
        print(f"note: {note}", file=sys.stderr)
    print(summary_table(report))
    print(
        f"\n{report.summary.tasks} task(s) in {time.perf_counter() - t0:.1f} s; "
        f"wrote {len(written)} files to {args.out}/"
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``mk3s evaluate`` as a program: parse ``argv`` and :func:`run`."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2, already reported in one line)
        return exc.code if isinstance(exc.code, int) else 0
    return run(args)


if __name__ == "__main__":
    raise SystemExit(main())
