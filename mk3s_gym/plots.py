"""Figures after the chapter's Fig. 6 (speed and joint accelerations) and Fig. 7 (paths)."""

from __future__ import annotations

import io
from collections.abc import Mapping

import matplotlib

matplotlib.use("Agg")  # files only; no display is assumed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .config import Task  # noqa: E402
from .pipeline import RunResult  # noqa: E402

COLORS = {
    "conventional": "tab:red",
    "proposed": "tab:blue",
    "proposed_uncompensated": "tab:orange",
    "proposed_safe": "tab:green",
    "tuned": "tab:purple",
}


def _png(fig: plt.Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    return buf.getvalue()


def _color(name: str) -> str:
    return COLORS.get(name, "tab:purple")


def fig_velocity_acceleration(runs: Mapping[str, RunResult], task: Task) -> bytes:
    """End-effector speed (m/s) and joint accelerations (rad/s^2) against time (s), as in Fig. 6 (PNG)."""
    names = list(runs)
    fig, axes = plt.subplots(4, len(names), figsize=(4.2 * len(names), 9.0), sharex="col", squeeze=False)
    amax = np.asarray(task.servo.accel_limit)
    for c, name in enumerate(names):
        r = runs[name]
        speed = np.linalg.norm(r.v, axis=1)
        ax = axes[0, c]
        ax.plot(r.t, speed, color=_color(name), lw=1.0, label="simulated")
        ax.plot(r.t, np.linalg.norm(np.gradient(r.p_ref, r.t, axis=0), axis=1), "k--", lw=0.7, label="reference")
        ax.axhline(task.rated_velocity, color="gray", lw=0.7, ls=":", label="$v_r$")
        ax.set_title(f"{name}\nsaturated {100 * r.metrics.saturated_fraction:.1f} % of samples", fontsize=9)
        ax.set_ylabel("speed (m/s)")
        ax.legend(fontsize=7, loc="lower center")
        for j in range(3):
            ax = axes[j + 1, c]
            ax.plot(r.t, r.response.z[:, j], color="0.7", lw=0.6, label="commanded z")
            ax.plot(r.t, r.response.thdd[:, j], color=_color(name), lw=0.8, label="actual")
            ax.axhline(amax[j], color="k", lw=0.6, ls=":")
            ax.axhline(-amax[j], color="k", lw=0.6, ls=":")
            lim = 2.5 * amax[j]
            ax.set_ylim(-lim, lim)
            ax.set_ylabel(f"joint {j + 1} accel (rad/s$^2$)")
            if j == 0:
                ax.legend(fontsize=7, loc="upper right")
        axes[-1, c].set_xlabel("t (s)")
    fig.suptitle("End-effector speed and joint accelerations (cf. chapter Fig. 6); dotted: limits", fontsize=10)
    fig.tight_layout()
    return _png(fig)


def fig_paths(runs: Mapping[str, RunResult], task: Task) -> bytes:
    """3-D path, XY / YZ / ZX projections and corner zooms with the tolerance, as in Fig. 7 (PNG)."""
    wp = task.waypoints
    fig = plt.figure(figsize=(13.0, 8.5))
    ax3 = fig.add_subplot(2, 3, 1, projection="3d")
    ax3.plot(wp[:, 0], wp[:, 1], wp[:, 2], "k-", lw=1.2, label="objective")
    for name, r in runs.items():
        ax3.plot(r.p[:, 0], r.p[:, 1], r.p[:, 2], color=_color(name), lw=0.9, label=name)
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    ax3.legend(fontsize=7)
    for k, (i, j, lab) in enumerate(((0, 1, "XY"), (1, 2, "YZ"), (2, 0, "ZX"))):
        ax = fig.add_subplot(2, 3, 2 + k)
        ax.plot(wp[:, i], wp[:, j], "k-", lw=1.2)
        for name, r in runs.items():
            ax.plot(r.p[:, i], r.p[:, j], color=_color(name), lw=0.9)
        ax.set_title(f"{lab} projection", fontsize=9)
        ax.set_xlabel(f"{'xyz'[i]} (m)")
        ax.set_ylabel(f"{'xyz'[j]} (m)")
        ax.set_aspect("equal", adjustable="datalim")
    # Corner zooms: each corner in its own plane, the legs with their +-rho tube.
    for c in range(min(2, len(wp) - 2)):
        ax = fig.add_subplot(2, 3, 5 + c)
        _corner_zoom(ax, runs, task, c + 1)
    fig.tight_layout()
    return _png(fig)


def _corner_zoom(ax: plt.Axes, runs: Mapping[str, RunResult], task: Task, i: int) -> None:
    wp = task.waypoints
    a, b, c = wp[i - 1], wp[i], wp[i + 1]
    u_in = (b - a) / np.linalg.norm(b - a)
    u_out = (c - b) / np.linalg.norm(c - b)
    e1 = u_in
    n = np.cross(u_in, u_out)
    if np.linalg.norm(n) < 1e-12:
        ax.set_title(f"waypoint {i}: collinear, no corner", fontsize=9)
        return
    e2 = np.cross(n / np.linalg.norm(n), e1)
    rho = task.tolerance
    span = 5.0 * rho

    def proj(p: np.ndarray) -> np.ndarray:
        d = p - b
        return np.stack((d @ e1, d @ e2), axis=-1) * 1e3  # mm

    rho, span = rho * 1e3, span * 1e3

    for leg_dir in (-u_in, u_out):
        end = proj(b + leg_dir * 4.0 * span * 1e-3)
        ax.plot([0.0, end[0]], [0.0, end[1]], "k-", lw=1.2)
        nrm = np.array([-end[1], end[0]]) / np.hypot(*end)
        for sgn in (1.0, -1.0):
            ax.plot([sgn * rho * nrm[0], end[0] + sgn * rho * nrm[0]],
                    [sgn * rho * nrm[1], end[1] + sgn * rho * nrm[1]], "k:", lw=0.7)  # fmt: skip
    th = np.linspace(0, 2 * np.pi, 100)
    ax.plot(rho * np.cos(th), rho * np.sin(th), "k:", lw=0.7)
    for name, r in runs.items():
        q = proj(r.p)
        near = np.all(np.abs(q) < 3.0 * span, axis=1)
        ax.plot(q[near, 0], q[near, 1], color=_color(name), lw=1.0, label=name)
        if r.trajectory is not None and name in ("proposed_safe", "tuned"):
            qr = proj(r.p_ref)
            near = np.all(np.abs(qr) < 3.0 * span, axis=1)
            ax.plot(qr[near, 0], qr[near, 1], "k--", lw=0.7, label="realizable (plan)")
    ax.set_xlim(-span, span)
    ax.set_ylim(-span, span)
    ax.set_aspect("equal")
    ax.set_title(f"corner {i} zoom; dotted: tolerance tube, rho = {rho:g} mm", fontsize=9)
    ax.set_xlabel("along incoming leg (mm)")
    ax.set_ylabel("in corner plane (mm)")
    ax.legend(fontsize=6, loc="lower left")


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
