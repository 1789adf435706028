"""The report of ``mk3s evaluate``: Markdown tables, three figures, and the files they go to.

Renders a :class:`mk3s_gym.agents.records.Report`; the only computing here is
re-executing the median task's four settings for the speed-profile figure
(the report keeps no time series).  matplotlib is imported by the figure
functions, not at import, so that ``mk3s --help`` does not pay for it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import yaml

from mk3s_gym.envs import execute, reward_scales
from mk3s_gym.io import write_files
from mk3s_gym.planner import path_geometry
from mk3s_gym.verify import STEP_UP

from .evaluation import task_of
from .records import METHODS, Report, TaskRecord

#: The verification's step-up factors as the report names them ("x1.05").
STEP_UP_TEXT = " or ".join(f"x{f:g}" for f in STEP_UP)

#: v_t ratio band drawn around y = x in the scatter plot (relative).
VT_BAND = 0.10


def _f(x: float, fmt: str = ".4f") -> str:
    return "n/a" if x is None or not math.isfinite(x) else format(x, fmt)


def summary_table(report: Report) -> str:
    """The summary as a Markdown table (units in the row names)."""
    s = report.summary

    def row(name: str, *cells: str) -> str:
        return "| " + " | ".join((name, *cells)) + " |"

    def each(d: Mapping[str, float], fmt: str, scale: float = 1.0) -> list[str]:
        return [_f(d[m] * scale, fmt) for m in METHODS]

    def reg(m: str) -> str:
        r = s.regret[m]
        return f"{_f(r['median'])} / {_f(r['p90'])} / {_f(r['max'])}"

    v, ver = s.vt_ratio, s.verification
    cached = f" ({s.cached_tasks} cached)" if s.cached_tasks else ""
    lines = [
        row("", *METHODS),
        row("---", *["---:"] * len(METHODS)),
        row("tasks", *[str(s.tasks)] * len(METHODS)),
        row("constraints kept (%)", *each(s.constraints_kept_pct, ".1f")),
        row(
            "regret vs search, median / p90 / max",
            reg("learned"),
            reg("verified"),
            reg("analytic"),
            "0 (reference)",
        ),
        row("median reward", *each(s.median_reward, ".4f")),
        row("median cycle time (s)", *each(s.median_cycle_time_s, ".3f")),
        row("median max contour error (mm)", *each(s.median_max_contour_error_m, ".3f", 1e3)),
        row("mean saturated samples (%)", *each(s.mean_saturated_fraction, ".3f", 100.0)),
        row(
            "v_t learned / analytic, median (p10-p90)",
            f"{_f(v['median'], '.3f')} ({_f(v['p10'], '.3f')}-{_f(v['p90'], '.3f')})",
            "",
            "1",
            "",
        ),
        row(
            "backed off: tasks (%); simulations mean / max",
            "",
            f"{int(ver['backed_off_tasks'])} ({_f(ver['backed_off_pct'], '.1f')} %); "
            f"{_f(ver['simulations_mean'], '.2f')} / {int(ver['simulations_max'])}",
            "",
            "",
        ),
        row(
            "time per task, median",
            f"{_f(s.policy_ms_median, '.3f')} ms (inference)",
            f"{_f(s.verified_ms_median, '.2f')} ms (inference + verification)",
            f"{_f(s.analytic_s_median, '.3f')} s{cached}",
            f"{_f(s.search_s_median, '.2f')} s{cached}",
        ),
    ]
    return "\n".join(lines)


def task_table(report: Report) -> str:
    """One Markdown row per task: rewards, regrets, constraints, verification and v_t ratios."""
    head = (
        "task", "corners", "reward L / V / A / S", "regret L / V / A", "kept L V A S", "verified by",
        "v_t L/A min-max", "cycle s L / V / A / S",
    )  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for r in report.tasks:
        ms = [r.method(m) for m in METHODS]
        ratio = r.vt_ratio
        cells = (
            r.key,
            str(r.n_corners),
            " / ".join(_f(m.reward) for m in ms),
            f"{_f(r.regret_learned)} / {_f(r.regret_verified)} / {_f(r.regret_analytic)}",
            " ".join("y" if m.constraints_kept else "N" for m in ms),
            f"{r.verification.step} ({r.verification.simulations} sim)",
            f"{_f(min(ratio), '.3f')}-{_f(max(ratio), '.3f')}" if ratio else "n/a",
            " / ".join(_f(m.cycle_time_s, ".3f") for m in ms),
        )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report_markdown(report: Report) -> str:
    """report.md: what was run, the summary table and the per-task table."""
    b = report.budget
    src = report.policy_source or "(in memory)"
    parts = [
        "# mk3s evaluate",
        "",
        f"- env: `{report.env_id}`, {report.summary.tasks} held-out task(s)"
        + (f" (seeds {report.tasks[0].key}..{report.tasks[-1].key})" if report.tasks[0].seed is not None else ""),
        f"- policy: `{src}`, trained on `{report.policy_env_id}`, {report.policy_parameters} parameters",
        f"- search from the analytical settings: maxiter {b.maxiter}, popsize {b.popsize}, "
        f"polish_evals {b.polish_evals}, seed {b.seed}",
        "- regret vs search = (r_search - r) / |r_search|; constraints kept = no saturation, "
        "speed <= v_r, contour error <= rho, plannable",
        f"- verified = the policy's proposal simulated with its step-up (every v_t {STEP_UP_TEXT}), the better "
        "one that keeps the constraints winning, and, where the proposal breaks one, backed off toward "
        "the analytical settings (as `mk3s tune --method policy` does); its time is observation, "
        "network and verification",
        f"- verified runs that still broke a constraint: {int(report.summary.verification['not_kept_tasks'])} "
        f"of {report.summary.tasks}",
        *(f"- note: {n}" for n in report.notes),
        "",
        "## Summary",
        "",
        summary_table(report),
        "",
        "## Per task (L = learned, V = verified, A = analytic, S = search)",
        "",
        task_table(report),
        "",
        "Figures: `vt_learned_vs_analytic.png`, `regret.png`, `speed_profile.png`.",
        "",
    ]
    return "\n".join(parts)


COLORS = {"learned": "tab:blue", "verified": "tab:orange", "analytic": "tab:green", "search": "tab:purple"}
#: Line style per method in the figures: verified often coincides with learned or analytic, so dashed.
STYLES = {"learned": "-", "verified": "--", "analytic": "-", "search": "-"}
#: ... and drawn on top, so that it stays visible where it runs over another method's line.
ZORDER = {"learned": 2.0, "verified": 3.0, "analytic": 2.0, "search": 2.0}


def fig_vt(report: Report) -> bytes:
    """Scatter of per-corner v_t (m/s), learned and (where it backed off) verified against analytic,
    with y = x and +-10 % (PNG)."""
    from matplotlib.ticker import NullFormatter

    # pyplot through mk3s_gym.plots: importing that module first selects the Agg backend
    from mk3s_gym.plots import plt, png_bytes  # png_bytes: the package's figure rendering (dpi)

    a = np.array([v for r in report.tasks for v in r.analytic.corner_velocity_mps])
    lv = np.array([v for r in report.tasks for v in r.learned.corner_velocity_mps])
    kept = np.array([r.learned.constraints_kept for r in report.tasks for _ in r.analytic.corner_velocity_mps])
    # Verified v_t differ from the learned ones only where verification backed off: those alone are drawn.
    backed = [r for r in report.tasks if r.verification.backed_off]
    va = np.array([v for r in backed for v in r.analytic.corner_velocity_mps])
    vv = np.array([v for r in backed for v in r.verified.corner_velocity_mps])
    fig, ax = plt.subplots(figsize=(5.2, 4.8))
    if a.size:
        lo, hi = float(min(a.min(), lv.min())) * 0.8, float(max(a.max(), lv.max())) * 1.25
        x = np.geomspace(lo, hi, 2)
        ax.plot(x, x, "k-", lw=0.8, label="y = x")
        ax.plot(x, (1 + VT_BAND) * x, "k:", lw=0.7, label=f"+-{100 * VT_BAND:.0f} %")
        ax.plot(x, (1 - VT_BAND) * x, "k:", lw=0.7)
        for ok, lab, mk in ((True, "learned run kept constraints", "o"), (False, "learned run broke one", "x")):
            sel = kept == ok
            if sel.any():
                ax.scatter(a[sel], lv[sel], s=12, marker=mk, color=COLORS["learned"] if ok else "tab:red", label=lab)
        if vv.size:
            lab = f"verified, {len(backed)} backed-off task(s)"
            ax.scatter(va, vv, s=22, marker="s", facecolors="none", edgecolors=COLORS["verified"], label=lab)
        ax.set_xscale("log")
        ax.set_yscale("log")
        for axis in (ax.xaxis, ax.yaxis):  # labelled minor ticks of a narrow log range overlap
            axis.set_minor_formatter(NullFormatter())
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
    ax.set_xlabel("analytic $v_t$ (m/s)")
    ax.set_ylabel("learned / verified $v_t$ (m/s)")
    ax.set_title(f"corner velocities, {a.size} corners of {len(report.tasks)} task(s)", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return png_bytes(fig)


def fig_regret(report: Report) -> bytes:
    """Empirical distribution of the regret vs search, learned, verified and analytic (PNG).

    Symmetric-log x axis: regrets range from ~1e-4 (near-optimal) to > 10
    (a broken constraint costs about 20 reward units), and can be negative.
    """
    from mk3s_gym.plots import plt, png_bytes

    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for name, vals in (
        ("learned", [r.regret_learned for r in report.tasks]),
        ("verified", [r.regret_verified for r in report.tasks]),
        ("analytic", [r.regret_analytic for r in report.tasks]),
    ):
        x = np.sort(np.asarray(vals))
        # start the staircase at 0: the fraction of tasks with a regret below the smallest one
        x = np.concatenate((x[:1], x))
        y = np.arange(x.size) / (x.size - 1)
        ax.step(x, y, where="post", color=COLORS[name], ls=STYLES[name], zorder=ZORDER[name],
                label=f"{name} (median {np.median(vals):.3g})")  # fmt: skip
    ax.set_xscale("symlog", linthresh=1e-3)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("regret vs search, (r_search - r) / |r_search|")
    ax.set_ylabel("fraction of tasks")
    ax.set_title(f"regret distribution over {len(report.tasks)} task(s)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return png_bytes(fig)


def median_task(report: Report) -> TaskRecord:
    """The task with the median learned regret (the lower middle one for an even count)."""
    order = sorted(range(len(report.tasks)), key=lambda i: (report.tasks[i].regret_learned, i))
    return report.tasks[order[(len(order) - 1) // 2]]


def fig_speed_profile(report: Report) -> bytes:
    """End-effector speed (m/s) against time (s) on the median-regret task, four settings (PNG).

    Re-executes the four settings (deterministic, ~10 ms each on short paths): the report
    keeps no time series.
    """
    from mk3s_gym.plots import plt, png_bytes

    rec = median_task(report)
    task = task_of(report.env_id, rec.seed)
    geometry = path_geometry(task.planner_input())
    scales = reward_scales(task, geometry=geometry)
    fig, ax = plt.subplots(figsize=(7.0, 4.4))
    for name in METHODS:
        m = rec.method(name)
        run = execute(task, m.settings, geometry=geometry, scales=scales).run
        ax.plot(
            run.t,
            np.linalg.norm(run.v, axis=1),
            color=COLORS[name],
            ls=STYLES[name],
            zorder=ZORDER[name],
            lw=1.0,
            label=f"{name}: reward {m.reward:.4f}, cycle {_f(m.cycle_time_s, '.3f')} s",
        )
    ax.axhline(task.rated_velocity, color="gray", ls=":", lw=0.8, label="$v_r$")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("end-effector speed |v| (m/s)")
    what = f"{report.env_id}'s task" if rec.seed is None else f"task {rec.key}"
    ax.set_title(f"{what} (median learned regret, {rec.regret_learned:.3g})", fontsize=9)
    # below the axes: the speed profiles fill the whole plot area
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    fig.tight_layout()
    return png_bytes(fig)


REPORT_FILES = ("report.json", "report.md", "vt_learned_vs_analytic.png", "regret.png", "speed_profile.png")


def write_report(report: Report, out_dir: str | Path, config: Mapping[str, object] | None = None) -> list[Path]:
    """Write :data:`REPORT_FILES` to ``out_dir``, and with ``config`` (the run's resolved options)
    ``evaluate.yaml`` too (not config.yaml: an --out that is a training run keeps its own); each
    file whole or not at all.

    report.json holds: ``format``, ``env_id``, ``episodes``, ``task_seeds``,
    ``budget``, ``reward_params``, ``policy`` (source, env_id, max_corners,
    parameters, meta), ``versions``, ``units``, ``notes``, ``summary``,
    ``tasks`` (one :meth:`TaskRecord.to_dict` each: the four methods' results,
    ``verification``, regrets) and ``reference`` (task key ->
    :meth:`Reference.to_dict`, with its env id and task digest: the input of
    ``--reference``).  Every wall-time measurement is under a key named ``timing``.

    Returns
    -------
    list of Path
        The files written.
    """
    out = Path(out_dir)
    # Everything is rendered before the first file is written: a failure leaves no partial set.
    files = {
        "report.json": (json.dumps(report.to_dict(), indent=2, allow_nan=False) + "\n").encode(),
        "report.md": report_markdown(report).encode(),
        "vt_learned_vs_analytic.png": fig_vt(report),
        "regret.png": fig_regret(report),
        "speed_profile.png": fig_speed_profile(report),
    }
    if config is not None:
        header = "# mk3s evaluate: resolved options (units: m, s, rad; search budget in generations, evaluations)\n"
        files["evaluate.yaml"] = (header + yaml.safe_dump(dict(config), sort_keys=False)).encode()
    return write_files(out, files)  # each whole; a failed write takes back the others (one-line error)
