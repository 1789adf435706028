"""Figures after the chapter's Fig. 6 (speed and joint accelerations) and Fig. 7 (paths).

Drawing is most of a CLI run's own time, so the figures are built for speed
without losing what a reader checks: long signals are decimated to a min/max
envelope (every peak and every saturation spike stays visible), the layout is
fixed rather than computed (``tight_layout`` measures every tick label, and cost
as much as drawing), titles sit at a fixed height, and legends have fixed
places (``loc="best"`` searches).  Each panel still costs some 60 ms here, so
the CLI draws only the runs it compares.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; no display is assumed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.ticker import FormatStrFormatter, MaxNLocator  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from .config import Task  # noqa: E402
from .pipeline import RunResult  # noqa: E402
from .planner import CornerGeometry, polyline_corners  # noqa: E402

FloatArray = NDArray[np.float64]

COLORS = {
    "conventional": "tab:red",
    "proposed": "tab:blue",
    "proposed_uncompensated": "tab:orange",
    "proposed_safe": "tab:green",
    "tuned": "tab:purple",
}
#: Resolution of the CLI's figures (dots per inch).
FIG_DPI = 100
#: Samples of a plotted signal above which it is drawn as a min/max envelope of this many buckets.
ENVELOPE_BUCKETS = 1200
#: Largest width / height of a corner window still drawn to scale.
MAX_TRUE_ASPECT = 4.0


def png_bytes(fig: Figure, dpi: int = 120) -> bytes:
    """Render ``fig`` as PNG and close it.

    The one place the package's figures become bytes, so that every figure
    file is rendered the same way (format, resolution, closing).

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure, sized in inches.
    dpi : int, optional
        Resolution (dots per inch); the CLI's Fig. 6 and 7 use :data:`FIG_DPI`.

    Returns
    -------
    bytes
        The PNG file's content.
    """
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)  # a no-op for a Figure that pyplot does not manage
    return buf.getvalue()


def _color(name: str) -> str:
    return COLORS.get(name, "tab:purple")


def envelope(t: FloatArray, *ys: FloatArray, buckets: int = ENVELOPE_BUCKETS) -> NDArray[np.intp]:
    """Indices of the samples to draw: per bucket, the first, last, min and max of each signal.

    Drawn through these, a line looks as the full one at figure resolution (each
    bucket is under a pixel wide) and keeps every extreme.  All samples when
    there are few.
    """
    n = t.size
    if n <= 4 * buckets:
        return np.arange(n)
    size = -(-n // buckets)  # samples per bucket
    nb = -(-n // size)
    start = np.arange(nb) * size
    keep = [start, np.minimum(start + size, n) - 1]
    for y in ys:
        y2 = np.asarray(y, dtype=float).reshape(n, -1)
        padded = np.concatenate([y2, np.repeat(y2[-1:], nb * size - n, axis=0)])  # the last bucket, filled up
        blocks = padded.reshape(nb, size, -1)
        keep += [start[:, None] + np.argmin(blocks, axis=1), start[:, None] + np.argmax(blocks, axis=1)]
    return np.unique(np.minimum(np.concatenate([k.ravel() for k in keep]), n - 1))


def fig_velocity_acceleration(runs: Mapping[str, RunResult], task: Task) -> bytes:
    """End-effector speed (m/s) and joint accelerations (rad/s^2) against time (s), as in Fig. 6 (PNG)."""
    names = list(runs)
    ncol = len(names)
    fig = Figure(figsize=(3.6 * ncol + 0.6, 8.4))
    axes = fig.subplots(4, ncol, sharex="col", squeeze=False)
    fig.subplots_adjust(left=0.32 / ncol + 0.04, right=0.99, bottom=0.06, top=0.9, wspace=0.32, hspace=0.12)
    amax = np.asarray(task.servo.accel_limit)
    for c, name in enumerate(names):
        r = runs[name]
        speed = np.linalg.norm(r.v, axis=1)
        ref_speed = np.linalg.norm(np.gradient(r.p_ref, r.t, axis=0), axis=1)
        k = envelope(r.t, speed, ref_speed)
        ax = axes[0, c]
        ax.plot(r.t[k], speed[k], color=_color(name), lw=1.0, label="simulated")
        ax.plot(r.t[k], ref_speed[k], "k--", lw=0.7, label="reference")
        ax.axhline(task.rated_velocity, color="gray", lw=0.7, ls=":", label="$v_r$")
        # A fixed title height (y=1) skips matplotlib's search for clashing tick labels.
        ax.set_title(f"{name}\nsaturated {100 * r.metrics.saturated_fraction:.1f} % of samples", fontsize=9, y=1.0)
        if c == 0:
            ax.set_ylabel("speed (m/s)")
        ax.legend(fontsize=7, loc="lower center")
        k = envelope(r.t, r.response.z, r.response.thdd)
        for j in range(3):
            ax = axes[j + 1, c]
            ax.plot(r.t[k], r.response.z[k, j], color="0.7", lw=0.6, label="commanded z")
            ax.plot(r.t[k], r.response.thdd[k, j], color=_color(name), lw=0.8, label="actual")
            ax.axhline(amax[j], color="k", lw=0.6, ls=":")
            ax.axhline(-amax[j], color="k", lw=0.6, ls=":")
            lim = 2.5 * amax[j]
            ax.set_ylim(-lim, lim)
            ax.set_yticks([-2.0 * amax[j], -amax[j], 0.0, amax[j], 2.0 * amax[j]])
            ax.yaxis.set_major_formatter(FormatStrFormatter("%.2g"))
            if c == 0:
                ax.set_ylabel(f"joint {j + 1} accel (rad/s$^2$)")
            if j == 0:
                ax.legend(fontsize=7, loc="upper right")
        axes[-1, c].set_xlabel("t (s)")
    for ax in axes.flat:  # few ticks: each is a handful of artists to build and lay out (most of the time)
        ax.xaxis.set_major_locator(MaxNLocator(4))
    for ax in axes[0]:
        ax.yaxis.set_major_locator(MaxNLocator(4))
    fig.suptitle("End-effector speed and joint accelerations (cf. chapter Fig. 6); dotted: limits", fontsize=10)
    return png_bytes(fig, FIG_DPI)


def _plan_run(runs: Mapping[str, RunResult]) -> str | None:
    """The run whose plan is drawn dashed: the tuned one, else the safe one, else any planned run."""
    for name in ("tuned", "proposed_safe", "proposed"):
        if name in runs and runs[name].trajectory is not None:
            return name
    return next((n for n, r in runs.items() if r.trajectory is not None), None)


def _real_corners(runs: Mapping[str, RunResult], task: Task) -> list[CornerGeometry]:
    """The arcs as planned (a run's trajectory), or as the planner builds them from the task."""
    for r in runs.values():
        if r.trajectory is not None:
            return list(r.trajectory.corners)
    return [g for g in polyline_corners(task.waypoints, task.tolerance, task.tolerance_margin) if g is not None]


def fig_paths(runs: Mapping[str, RunResult], task: Task) -> bytes:
    """The 3-D path and a zoom on every corner with the tolerance tube, as in Fig. 7 (PNG).

    One overview panel (the objective polyline with its waypoint numbers and
    each run's path), then one panel per real corner (collinear waypoints
    have no arc), each window sized to that corner's arc and the tube
    (:func:`corner_window`), four panels to a row.
    """
    return png_bytes(paths_figure(runs, task), FIG_DPI)


def paths_figure(runs: Mapping[str, RunResult], task: Task) -> Figure:
    """The figure of :func:`fig_paths`, not yet rendered."""
    wp = task.waypoints
    corners = _real_corners(runs, task)
    n_panels = 1 + len(corners)
    ncol = min(4, n_panels)
    nrow = math.ceil(n_panels / ncol)
    height = 3.3 * nrow + 0.5
    fig = Figure(figsize=(3.5 * ncol, height))
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.45 / height, top=1 - 0.75 / height, wspace=0.4, hspace=0.5)
    ax3 = fig.add_subplot(nrow, ncol, 1, projection="3d")
    ax3.plot(wp[:, 0], wp[:, 1], wp[:, 2], "k-", lw=1.2, label="objective")
    for name, r in runs.items():
        k = envelope(r.t, r.p, buckets=600)
        ax3.plot(r.p[k, 0], r.p[k, 1], r.p[k, 2], color=_color(name), lw=0.9, label=name)
    for i in range(1, len(wp) - 1):
        ax3.text(wp[i, 0], wp[i, 1], wp[i, 2], f" {i}", fontsize=7)
    ax3.set_xlabel("x (m)", fontsize=8, labelpad=-2)
    ax3.set_ylabel("y (m)", fontsize=8, labelpad=-2)
    ax3.set_zlabel("z (m)", fontsize=8, labelpad=-2)
    ax3.tick_params(labelsize=6, pad=0)
    ax3.set_title("path; numbers: corner waypoints", fontsize=9)
    ax3.legend(fontsize=6, loc="upper left", bbox_to_anchor=(-0.15, 1.02))
    plan = _plan_run(runs)
    legs = {name: nearest_leg(r.p_ref, wp) for name, r in runs.items()} if corners else {}
    for c, g in enumerate(corners):
        _corner_zoom(fig.add_subplot(nrow, ncol, 2 + c), runs, legs, task, g, plan)
    fig.suptitle(
        f"Paths and every corner (cf. chapter Fig. 7); grey: tolerance tube rho = {1e3 * task.tolerance:g} mm"
        + (f"; dashed: {plan}'s plan" if plan else ""),
        fontsize=10,
    )
    return fig


@dataclass(frozen=True)
class CornerWindow:
    """The zoom window of one corner, in the corner's plane, in mm from its waypoint.

    Attributes
    ----------
    vertex : ndarray, shape (3,)
        The corner's waypoint (m).
    ex, ey : ndarray, shape (3,)
        In-plane unit vectors: x along the chord (``u_in + u_out``), y into the corner.
    lo, hi : ndarray, shape (2,)
        Lower-left and upper-right corners of the window (mm): the arc, the waypoint
        and the tube of radius rho around both, with a margin.
    to_scale : bool
        False when the window is more than MAX_TRUE_ASPECT times wider than tall (or
        taller than wide), as a nearly straight corner's long, shallow arc is: the axes
        then have their own scales.
    """

    vertex: FloatArray
    ex: FloatArray
    ey: FloatArray
    lo: FloatArray
    hi: FloatArray
    to_scale: bool

    def project(self, p: FloatArray) -> FloatArray:
        """Points (N, 3) in m to window coordinates (N, 2) in mm."""
        d = np.atleast_2d(p) - self.vertex
        return np.stack((d @ self.ex, d @ self.ey), axis=-1) * 1e3


def corner_window(g: CornerGeometry, waypoints: FloatArray, tolerance: float) -> CornerWindow:
    """The window of corner ``g`` (:class:`CornerWindow`), sized to its arc and the tube."""
    i = g.index
    b = waypoints[i]
    u_in = (b - waypoints[i - 1]) / np.linalg.norm(b - waypoints[i - 1])
    u_out = (waypoints[i + 1] - b) / np.linalg.norm(waypoints[i + 1] - b)
    ex, ey = u_in + u_out, u_out - u_in
    if np.linalg.norm(ex) < 1e-9 or np.linalg.norm(ey) < 1e-9:  # (near) reversal or straight: the arc's frame
        ex, ey = g.e1, g.e2
    else:
        ex, ey = ex / np.linalg.norm(ex), ey / np.linalg.norm(ey)
    win = CornerWindow(b, ex, ey, np.zeros(2), np.zeros(2), True)
    rho = 1e3 * tolerance
    arc = win.project(g.point(np.linspace(0.0, g.angle, 65)))
    lo = np.minimum(arc.min(axis=0), 0.0) - 1.6 * rho  # the waypoint and the tube around it are in view
    hi = np.maximum(arc.max(axis=0), 0.0) + 1.6 * rho
    pad = 0.08 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    w, h = hi - lo
    return CornerWindow(b, ex, ey, lo, hi, bool(1.0 / MAX_TRUE_ASPECT <= w / h <= MAX_TRUE_ASPECT))


def _with_gaps(q: FloatArray, keep: NDArray[np.bool_]) -> FloatArray:
    """The rows of q where ``keep``, with a NaN row wherever the kept samples are not contiguous
    (so a path leaving the window and coming back is not joined by a straight line)."""
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return np.zeros((0, q.shape[1]))
    breaks = np.flatnonzero(np.diff(idx) > 1) + 1
    parts = np.split(q[idx], breaks)
    nan = np.full((1, q.shape[1]), np.nan)
    return np.concatenate([x for part in parts for x in (part, nan)][:-1])


def nearest_leg(p: FloatArray, wp: FloatArray) -> NDArray[np.intp]:
    """Index of the polyline segment (leg) of ``wp`` nearest to each point of p (N, 3)."""
    a, d = wp[:-1], np.diff(wp, axis=0)  # (m, 3)
    w = p[:, None, :] - a[None]  # (N, m, 3)
    s = np.clip(np.einsum("nmi,mi->nm", w, d) / np.einsum("mi,mi->m", d, d), 0.0, 1.0)
    e = w - s[..., None] * d[None]
    return np.argmin(np.einsum("nmi,nmi->nm", e, e), axis=1)


def _corner_zoom(
    ax: Axes, runs: Mapping[str, RunResult], legs: Mapping[str, NDArray[np.intp]], task: Task,
    g: CornerGeometry, plan: str | None,
) -> None:  # fmt: skip
    """One corner in its own plane (mm from the waypoint): the legs, the +-rho tube, the runs."""
    wp = task.waypoints
    i = g.index
    win = corner_window(g, wp, task.tolerance)
    lo, hi = win.lo, win.hi
    rho = 1e3 * task.tolerance
    reach = 3e-3 * float(np.max(hi - lo))  # m: legs and tube drawn well past the window
    tube_kw: dict[str, Any] = {"color": "0.85", "lw": 0, "zorder": 0}
    for leg in (wp[i - 1] - wp[i], wp[i + 1] - wp[i]):
        end = win.project(wp[i] + leg / np.linalg.norm(leg) * reach)[0]
        nrm = np.array([-end[1], end[0]]) / np.hypot(*end)
        ax.fill(
            [rho * nrm[0], end[0] + rho * nrm[0], end[0] - rho * nrm[0], -rho * nrm[0]],
            [rho * nrm[1], end[1] + rho * nrm[1], end[1] - rho * nrm[1], -rho * nrm[1]], **tube_kw,
        )  # fmt: skip
        ax.plot([0.0, end[0]], [0.0, end[1]], "k-", lw=1.1)
    th = np.linspace(0.0, 2.0 * np.pi, 60)
    ax.fill(rho * np.cos(th), rho * np.sin(th), **tube_kw)

    # The samples whose reference is on this corner's two legs and within the window's reach in
    # 3-D: other parts of the path can project into the window (out of the corner's plane, or
    # an earlier leg that passes close by).
    reach_m = 0.75e-3 * float(np.hypot(*(hi - lo)))
    for name, r in runs.items():
        here = (legs[name] == i - 1) | (legs[name] == i)
        q = _with_gaps(win.project(r.p), here & (np.linalg.norm(r.p - wp[i], axis=1) <= reach_m))
        ax.plot(q[:, 0], q[:, 1], color=_color(name), lw=1.0)
        if name == plan:
            qr = _with_gaps(win.project(r.p_ref), here & (np.linalg.norm(r.p_ref - wp[i], axis=1) <= reach_m))
            ax.plot(qr[:, 0], qr[:, 1], "k--", lw=0.7)
    if win.to_scale:
        # Equal scales by widening the shorter range to the panel's own shape (set_aspect with
        # fixed limits would move them and warn); the window only grows, so the arc stays in it.
        box = ax.get_position()
        fw, fh = ax.get_figure().get_size_inches()  # type: ignore[union-attr]
        shape = (box.width * fw) / (box.height * fh)
        w, h = hi - lo
        mid = 0.5 * (lo + hi)
        w, h = max(w, h * shape), max(h, w / shape)
        lo, hi = mid - 0.5 * np.array([w, h]), mid + 0.5 * np.array([w, h])
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_title(
        f"corner {i}: {math.degrees(g.beta):.0f} deg, arc {1e3 * g.deviation:.3g} mm off the legs"
        + ("" if win.to_scale else "\n(not to scale)"),
        fontsize=8, y=1.0,
    )  # fmt: skip
    ax.set_xlabel("along the chord (mm)", fontsize=7)
    ax.set_ylabel("into the corner (mm)", fontsize=7)
    ax.tick_params(labelsize=6)


def env_frame(task: Task, run: RunResult | None) -> np.ndarray:
    """The env's ``rgb_array`` frame (H, W, 3) uint8: the XY path and the speed profile.

    Before a step (``run`` None) only the objective polyline is drawn.
    """
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(8.0, 3.2), dpi=80)
    wp = task.waypoints
    ax0.plot(wp[:, 0], wp[:, 1], "k.-", lw=0.8, label="objective")
    if run is not None:
        ax0.plot(run.p[:, 0], run.p[:, 1], color="tab:blue", lw=1.0, label="simulated")
        ax1.plot(run.t, np.linalg.norm(run.v, axis=1), color="tab:blue", lw=1.0, label="simulated")
        m = run.metrics
        ax1.set_title(
            f"cycle {m.cycle_time_s:.2f} s, contour {1e3 * m.max_contour_error_m:.2f} mm, "
            f"saturated {100 * m.saturated_fraction:.1f} %",
            fontsize=8,
        )
    ax1.axhline(task.rated_velocity, color="gray", ls=":", lw=0.8, label="$v_r$")
    ax0.set_xlabel("x (m)")
    ax0.set_ylabel("y (m)")
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.legend(fontsize=7)
    ax1.set_xlabel("time (s)")
    ax1.set_ylabel("speed (m/s)")
    fig.tight_layout()
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())  # type: ignore[attr-defined]
    plt.close(fig)
    return np.ascontiguousarray(rgba[:, :, :3])
