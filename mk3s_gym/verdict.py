"""Does a run keep constraints (5)-(7)?  The judgement behind the CLI's exit code 3.

:func:`judge` turns a task and the metrics of the run whose settings are
written (``proposed`` for ``mk3s simulate``, ``tuned`` for ``mk3s tune``) into
a :class:`Verdict`: ``ok``, or one line that names each broken constraint, by
how much it is broken, and what to change.  It is pure: nothing is printed or
run here.

Constraints (chapter §2.3):

(5) acceleration
    No joint command beyond its limit (no saturated sample).
(6) velocity
    End-effector speed <= v_r.
(7) tolerance
    Contour error <= rho.

A task whose planning headroom is infeasible (``task.headroom.feasible`` is
False: the held taught data's ripple alone leaves no usable share of a joint
limit, or the servo's speed overshoot leaves too little of v_r) is judged
broken whatever the simulation shows, with the headroom's own reason: the bound
holds for every setting of v_t and poles up to v_r and the full limits, so a
run that happens to pass (one slower than that) says nothing about the next one.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from dataclasses import dataclass

from .compensator import Poles
from .config import Task
from .hold import HoldResponse, hold_message
from .metrics import Metrics

#: The constraints in the chapter's order, with their numbers.
CONSTRAINTS = (("acceleration", 5), ("velocity", 6), ("tolerance", 7))

#: What to change for each broken constraint after tuning (the settings are already the tuner's).
TUNE_ADVICE: Mapping[str, str] = {
    "acceleration": "a shorter sample_time or lower servo gains (kp, kv), or lower corner velocities",
    "velocity": "lower corner velocities or a higher rated_velocity",
    "tolerance": "a looser tolerance or lower corner velocities",
}

#: For ``mk3s simulate`` (``{task}``: the task file): the settings are the file's own, so tuning
#: them is the first step.
SIMULATE_ADVICE = "run `mk3s tune {task}` to choose the corner velocities and poles"


@dataclass(frozen=True)
class Verdict:
    """The judgement of one run.

    Attributes
    ----------
    ok : bool
        True when the run keeps (5)-(7) and the task's headroom is feasible.
    message : str or None
        None when ``ok``; otherwise one line (no newline): each broken
        constraint with its size, then what to change.
    broken : tuple of str
        Keys of the broken constraints (``acceleration``, ``velocity``,
        ``tolerance``), plus ``headroom`` for an infeasible task and ``hold``
        when the arm, holding the taught data's last sample, breaks one or
        comes to rest away from the path's end (:func:`with_hold`).
    """

    ok: bool
    message: str | None
    broken: tuple[str, ...] = ()


def _excess(value: float, limit: float) -> str:
    """How far ``value`` is above ``limit``, in per cent of the limit."""
    pct = 100.0 * (value / limit - 1.0)
    return f"+{pct:.0f} %" if pct >= 10.0 else f"+{pct:.2g} %"


def _acceleration(task: Task, m: Metrics) -> str:
    limit = task.servo.accel_limit
    over = [
        f"joint {j + 1} {c:.4g} vs {a:.4g} rad/s^2"
        for j, (c, a) in enumerate(zip(m.max_command_accel_radps2, limit))
        if c > a
    ]
    peak = "; peak command " + ", ".join(over) if over else ""
    return f"(5) joint acceleration: {100 * m.saturated_fraction:.2f} % of samples saturate{peak}"


def _velocity(task: Task, m: Metrics) -> str:
    vr = task.rated_velocity
    return f"(6) speed: peak {m.max_speed_mps:.5g} m/s vs v_r {vr:.5g} m/s ({_excess(m.max_speed_mps, vr)})"


def _tolerance(task: Task, m: Metrics) -> str:
    rho = task.tolerance
    e = m.max_contour_error_m
    return f"(7) tolerance: max contour error {1e3 * e:.4g} mm vs rho {1e3 * rho:.4g} mm ({_excess(e, rho)})"


_DESCRIBE = {"acceleration": _acceleration, "velocity": _velocity, "tolerance": _tolerance}


def _join_advice(texts: list[str]) -> str:
    """The advice of several broken constraints as one list of alternatives, each given once.

    The texts share alternatives (the CLI prefixes each with "--method search, or"; "lower corner
    velocities" helps every constraint), so they are split at their "or"s and the parts deduplicated
    in order; a single text is kept as written.
    """
    texts = list(dict.fromkeys(texts))
    if len(texts) <= 1:
        return texts[0] if texts else ""
    parts = dict.fromkeys(p.strip() for t in texts for p in re.split(r",? or ", t))
    return ", or ".join(p for p in parts if p)


def pole_headroom_advice(task: Task, poles: Poles) -> str | None:
    """What to change when ``poles`` need more planning headroom than the task's own poles leave.

    The planner leaves each joint the headroom of the task file's poles (its
    ``transient_gain``, :func:`~mk3s_gym.headroom.physics_headroom`), while the taught
    data is made with ``poles``, the tuner's.  Where their compensated transient
    overshoots more (a larger ``||h_T||_1`` on some joint), the plan may leave too
    little for it, and the file's poles set to the tuned ones give the plan their
    headroom.  None when the poles are the task's, the headroom is a fixed margin, or
    ``poles`` need no more than the task's on every joint.
    """
    h = task.headroom
    if h.source != "physics" or not h.feasible or poles.as_tuple() == task.poles.as_tuple():
        return None
    need = dataclasses.replace(task, poles=poles).headroom.transient_gain
    ratio = [n / g for n, g in zip(need, h.transient_gain)]
    j = max(range(3), key=lambda i: ratio[i])
    if ratio[j] <= 1.0 + 1e-9:
        return None
    m1, m2, g = poles.as_tuple()
    return (
        f"set the task file's poles to the tuned ones (mu1 = {m1:.6g}, mu2 = {m2:.6g}, gamma = {g:.6g} 1/s) "
        f"and tune again: the plan leaves joint {j + 1} the headroom of the file's poles (transient gain "
        f"x{h.transient_gain[j]:.3f}), and the tuned poles need x{need[j]:.3f}"
    )


def judge(task: Task, metrics: Metrics, advice: str | Mapping[str, str]) -> Verdict:
    """Judge the run whose settings are written.

    Parameters
    ----------
    task : Task
    metrics : Metrics
        Of the run whose settings are written.
    advice : str or mapping
        What to change: one text for any broken constraint, or one per
        constraint key (:data:`TUNE_ADVICE`); a mapping's texts for the broken
        constraints are joined, each alternative once.

    Returns
    -------
    Verdict
    """
    broken = tuple(k for k, _ in CONSTRAINTS if not metrics.satisfies[k])
    what = "; ".join(_DESCRIBE[k](task, metrics) for k in broken)
    h = task.headroom
    if not h.feasible:
        # The reason already says what to change (sample time, gains, rated velocity).  The bound is
        # for every setting up to v_r and the full limits, so a run that stays below them may pass.
        kept = "; this run kept (5)-(7), but the bound holds for any setting up to v_r, so the next need not"
        run = f"; this run: {what}" if broken else kept
        return Verdict(
            False,
            f"no setting is sure to keep the constraints ({h.constraint}): {h.reason}{run}",
            ("headroom", *broken),
        )
    if not broken:
        return Verdict(True, None)
    fix = advice if isinstance(advice, str) else _join_advice([advice[k] for k in broken if k in advice])
    head = "broken constraint" if len(broken) == 1 else "broken constraints"
    return Verdict(False, f"{head} {what}; to keep {'it' if len(broken) == 1 else 'them'}: {fix}", broken)


def with_hold(verdict: Verdict, task: Task, hold: HoldResponse) -> Verdict:
    """``verdict`` with what happens after the taught data ends (:mod:`mk3s_gym.hold`): a hold
    that breaks (5)-(7), or does not come to rest within the tolerance of the final waypoint,
    breaks the run too (``hold`` in ``broken``), its reason after the run's own."""
    message = hold_message(task, hold)
    if message is None:
        return verdict
    if verdict.ok:
        return Verdict(False, message, ("hold",))
    return Verdict(False, f"{verdict.message}; and {message}", (*verdict.broken, "hold"))
