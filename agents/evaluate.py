"""Score a tuning policy on held-out tasks against the analytical and the search settings.

The command line of ``mk3s evaluate`` (and ``python agents/evaluate.py``):
options, progress bar, exit codes.  The work is in three modules, one concept
each:

:mod:`mk3s_gym.agents.records`
    The typed results (per method, per task, summary, report) and their JSON form.
:mod:`mk3s_gym.agents.evaluation`
    Running the learned, analytical and search settings on the held-out tasks.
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
from typing import Any

from mk3s_gym.agents.evaluation import CHAPTER_ENV, RANDOM_ENV, evaluate
from mk3s_gym.agents.records import load_reference
from mk3s_gym.agents.report import summary_table, write_report

from mk3s_gym import ENV_IDS
from mk3s_gym.cli import int_at_least as _int_at_least
from mk3s_gym.policy import SHIPPED_POLICY, load_policy
from mk3s_gym.search import SearchBudget
from mk3s_gym.tasks import TEST_TASK_SEED

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line: ``<prog>: error: <message>``."""

    def error(self, message: str) -> Any:  # type: ignore[override]
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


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
        default=RANDOM_ENV,
        choices=ENV_IDS,
        help=f"env whose held-out tasks are scored: {', '.join(ENV_IDS)} (default: %(default)s)",
    )
    parser.add_argument(
        "--episodes",
        type=pos,
        default=200,
        metavar="N",
        help=f"held-out tasks, RandomPath seeds {TEST_TASK_SEED}.. (ChapterPath has one) (default: %(default)s)",
    )
    parser.add_argument("--out", default="out/evaluate", metavar="DIR", help="output directory (default: %(default)s)")
    parser.add_argument(
        "--workers",
        type=pos,
        default=1,
        metavar="N",
        help="processes for the analytical + search part (default: %(default)s)",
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
        help="reuse the analytical + search results of a previous report where task and budget match",
    )


class _PlainBar:
    """The two methods of tqdm that ``run`` uses, drawn as a plain text bar on stderr."""

    def __init__(self, total: int, desc: str) -> None:
        self.total, self.desc, self.n = total, desc, 0

    def update(self, k: int) -> None:
        self.n += k
        w = 30 * self.n // max(self.total, 1)
        sys.stderr.write(f"\r{self.desc}: [{'#' * w}{'.' * (30 - w)}] {self.n}/{self.total} tasks")
        sys.stderr.flush()

    def close(self) -> None:
        sys.stderr.write("\n")


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``mk3s evaluate`` (one-line usage errors, exit code 2)."""
    p = _Parser(
        prog="mk3s evaluate",
        description="Score a tuning policy on held-out tasks against the analytical settings and a search "
        "from them: per task v_t (m/s), poles (1/s), reward, cycle time (s), max contour error (m), "
        "saturation, constraints and regret vs search.  Writes report.json, report.md and three PNGs.",
    )
    add_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``mk3s evaluate`` with parsed ``args``; 0 on success, 2 on bad input (one line on stderr)."""
    prog = "mk3s evaluate"
    try:
        policy = load_policy(args.model)
        reference = None if args.reference is None else load_reference(args.reference)
        budget = SearchBudget(
            maxiter=args.search_generations,
            popsize=args.search_popsize,
            seed=args.seed,
            polish_evals=args.search_polish,
        )
        if args.env not in ENV_IDS:
            raise ValueError(f"env id {args.env!r} is not one of {', '.join(ENV_IDS)}")
        n = 1 if args.env == CHAPTER_ENV else args.episodes
        try:
            from tqdm import tqdm
        except ImportError:  # the core install (no rl extra) has no tqdm: a plain bar instead
            bar: Any = _PlainBar(n, prog)
        else:
            bar = tqdm(total=n, desc=prog, unit="task", file=sys.stderr, dynamic_ncols=True)
        t0 = time.perf_counter()
        try:
            report = evaluate(
                policy,
                args.env,
                args.episodes,
                budget,
                args.workers,
                reference,
                progress=lambda done, _total: bar.update(done - bar.n),
            )
        finally:
            bar.close()
        src = str(SHIPPED_POLICY if args.model is None else args.model)
        report = replace(report, policy_source=src)
        written = write_report(report, args.out)
    except ValueError as exc:  # bad model or reference file, a task the policy cannot take
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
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
