"""Robust analytical settings: the analytical rule planned against every servo within +-f, then verified.

The compensator is designed for the task's nominal gains; the servo that runs
may have each Kp and Kv off by up to a fraction f (:mod:`mk3s_gym.mismatch`).
:func:`robust_settings` is the analytical rule (:mod:`mk3s_gym.analytic`) with
its headroom taken from the gain bounds:

1. **Corner velocities.**  The analytical v_t (the arc's own limit at the task's
   planning limits, lowered where a line cannot join two corners), scaled by
   ``sqrt(min_j (a_j - (1 + f)^2 r_j) / (a_j - r_j))``: ``r_j`` is the held taught
   data's ripple ``Kp_j Kv_j |thd_j| ts / 2`` of the nominal servo (docs/analytic.md
   §2.2), which grows with ``Kp Kv`` to ``(1 + f)^2 r_j`` on the fastest servo, and
   the arc's joint demand grows with ``v_t^2``; so the arcs leave that servo the
   budget they left the nominal one.  Then rounded to whole samples and lowered
   where a line cannot join them (:func:`~mk3s_gym.analytic.reachable_corner_velocity`).
2. **Poles.**  :func:`~mk3s_gym.analytic.select_poles`'s search (the fastest lam of
   the chapter's shape, then the fallback shapes), with its linear check run on
   every plant of :func:`~mk3s_gym.mismatch.box_corners`: the taught data the
   nominal compensator makes, through each plant's linear loop (shapes: the
   chapter's, then :data:`ROBUST_SHAPES`).  When no lam keeps every plant, the
   chapter-shape lam whose worst plant exceeds the limits least (:func:`closest_poles`).  The slowest
   loop (Kp low) lags most, the fastest (Kp Kv high) commands the most
   acceleration; a corner of the box is the worst case for both.

:func:`verify_robust` then simulates the settings on those plants at the
largest delay (the saturating servo; 16 runs in one batch) and backs off toward
a slower fallback as :func:`mk3s_gym.verify.verify_settings` does: candidates
``proposed^(1 - w) fallback^w`` for w = 1/3, 2/3, 1, and the nominal analytical
settings (64 runs in one batch), the best worst-plant reward of those that keep
(5)-(7) on every plant winning; when none does, the fallback, the proposal with
every corner velocity times :data:`FALLBACK_VT_SCALE`.  At most 80 simulations
(:func:`robust_tune`).

What no setting can fix, the plan fixes: the lines run at the planned v_plan whatever
the setting, and a plant's ramp lag ``1 / Kp'`` differs from the nominal ``1 / Kp``
the compensator cancels by a different amount on each joint, which bends the
path off a line by about ``v (1/Kp'_i - 1/Kp_i - 1/Kp'_j + 1/Kp_j)``; and the lines
plan at the task's planning limits, which the mismatched loops' transients
exceed.  ``mk3s tune --robust`` and RobustPath-v0 therefore run these functions on
the task planned with the robust margins
(:func:`mk3s_gym.robust_headroom.plan_robust`: fixed margins, so its ``ripple`` is
0 and the v_t scale 1, the ripple being in the margins already).  Where even those
plans break a plant, the verification fails and ``mk3s tune --robust`` exits 3
(docs/robust.md).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from . import libm
from .analytic import (
    FALLBACK_SHAPES,
    LAMBDA_RANGE,
    LinearCheck,
    PoleSelection,
    analytic_corner_velocity,
    linear_check,
    pole_family,
    reachable_corner_velocity,
    reference_sample,
    select_poles_by,
)
from .compensator import Poles
from .config import Task
from .core.functional import Outcome, TaskState, prepare, transition_batch
from .core.plant import Plant
from .core.settings import Settings
from .mismatch import box_corners
from .verify import backoff, backoff_weights, failed_checks

#: The delay (samples) of every verification plant: the largest of the env's model.
VERIFY_DELAY_SAMPLES = 2
#: The fallback's corner velocities: the proposal's times this.
FALLBACK_VT_SCALE = 0.5
#: Simulations per plant of the verification: the proposal, then w = 1/3, 2/3, 1.
ROBUST_ROUNDS = 4
#: Pole shapes tried after the chapter's (:data:`~mk3s_gym.analytic.FALLBACK_SHAPES`' first two: a faster
#: observer pole, which lags less).  The slower second regulator poles of the others lag more, and a
#: plant's lag is what breaks the constraints; each shape costs up to 47 checks per plant.
ROBUST_SHAPES = FALLBACK_SHAPES[:2]
#: Bisection steps of the robust pole search (fewer than the nominal rule's 24: the plants'
#: spread dwarfs the last digits of lam).
ROBUST_BISECTION_STEPS = 12


def check_fraction(fraction: float) -> float:
    """``fraction`` as a float when it is a number in [0, 1); ValueError naming it otherwise."""
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float)):
        raise ValueError(f"robust fraction {fraction!r} must be a number in [0, 1)")
    f = float(fraction)
    if not (math.isfinite(f) and 0.0 <= f < 1.0):
        raise ValueError(f"robust fraction {fraction!r} must lie in [0, 1) (a share of each gain)")
    return f


def verification_plants(fraction: float) -> tuple[Plant, ...]:
    """The plants ``mk3s tune --robust`` verifies on: :func:`~mk3s_gym.mismatch.box_corners` at
    :data:`VERIFY_DELAY_SAMPLES`."""
    return box_corners(check_fraction(fraction), VERIFY_DELAY_SAMPLES)


@dataclass(frozen=True)
class RobustSelection:
    """Result of :func:`robust_settings`.

    Attributes
    ----------
    settings : Settings
        v_t (m/s) and poles (1/s).
    fraction : float
        f.
    vt_scale : float
        The factor on the analytical v_t before the planner's rounding (<= 1).
    poles : PoleSelection
        The pole search on the plants (``feasible`` False: no lam kept (5)-(7) on all of them
        in the linear response).
    """

    settings: Settings
    fraction: float
    vt_scale: float
    poles: PoleSelection


def ripple_vt_scale(task: Task, fraction: float) -> float:
    """``sqrt(min_j (a_j - (1 + f)^2 r_j) / (a_j - r_j))`` (module docstring, step 1), in (0, 1]."""
    h = task.headroom
    worst = 1.0
    for a, r in zip(task.servo.accel_limit, h.ripple):
        nominal = a - r
        if nominal > 0.0:
            worst = min(worst, max(a - (1.0 + fraction) ** 2 * r, 0.05 * nominal) / nominal)
    return math.sqrt(worst)


def plants_check(task: Task, corner_velocity: tuple[float, ...], plants: tuple[Plant, ...]):  # type: ignore[no-untyped-def]
    """A pole check (:data:`mk3s_gym.analytic.PoleCheck`): :func:`~mk3s_gym.analytic.linear_check` on
    every plant, stopping at the first that fails (which is tried first next time)."""
    ref = reference_sample(task, corner_velocity)
    servos = [p.servo(task.servo) for p in plants]
    order = list(range(len(servos)))

    def check(poles: Poles) -> LinearCheck:
        ratio = speed = contour = 0.0
        for i in list(order):
            c = linear_check(task, ref, poles, servos[i])
            ratio, speed, contour = (
                max(ratio, c.command_ratio),
                max(speed, c.max_speed_mps),
                max(contour, c.max_contour_error_m),
            )
            if not c.ok:
                order.remove(i)
                order.insert(0, i)
                return LinearCheck(ratio, speed, contour, False)
        return LinearCheck(ratio, speed, contour, True)

    return check


def robust_settings(task: Task, fraction: float) -> RobustSelection:
    """The robust analytical settings of ``task`` for gains within ``+-fraction`` (module docstring).

    Raises ValueError for a fraction outside [0, 1).
    """
    f = check_fraction(fraction)
    scale = ripple_vt_scale(task, f)
    vt = analytic_corner_velocity(task)
    if scale < 1.0:
        vt = reachable_corner_velocity(task, tuple(v * scale for v in vt))
    # The delay only shifts the linear response; the linear check runs on the gains.
    plants = box_corners(f, 0)
    sel = select_poles_by(task, plants_check(task, vt, plants), ROBUST_BISECTION_STEPS, ROBUST_SHAPES)
    if not sel.feasible:
        # No lam keeps every plant: the search's "closest" lam is judged on the plants checked
        # before the first failure only; take the lam whose worst plant exceeds the limits least.
        sel = closest_poles(task, vt, plants)
    return RobustSelection(Settings(vt, sel.poles), f, scale, sel)


#: Grid of lam (1/s) over which :func:`closest_poles` compares every plant (log-spaced, LAMBDA_RANGE).
CLOSEST_GRID = 12


def closest_poles(task: Task, corner_velocity: tuple[float, ...], plants: tuple[Plant, ...]) -> PoleSelection:
    """The chapter-shape poles whose worst plant's linear response exceeds (5)-(7) least.

    ``CLOSEST_GRID`` log-spaced lam over ``LAMBDA_RANGE``, each checked on every plant; the
    excess of a lam is the largest :meth:`~mk3s_gym.analytic.LinearCheck.excess` over the plants
    (the sum of the relative excesses over the three limits).  ``feasible`` is False.
    """
    ref = reference_sample(task, corner_velocity)
    servos = [p.servo(task.servo) for p in plants]
    best: tuple[float, float, LinearCheck] | None = None
    for lam in libm.geomspace(LAMBDA_RANGE[1], LAMBDA_RANGE[0], CLOSEST_GRID):
        checks = [linear_check(task, ref, pole_family(float(lam)), sv) for sv in servos]
        worst = max(c.excess(task) for c in checks)
        if best is None or worst < best[0]:
            c = LinearCheck(max(c.command_ratio for c in checks), max(c.max_speed_mps for c in checks),
                            max(c.max_contour_error_m for c in checks), False)  # fmt: skip
            best = (worst, float(lam), c)
    assert best is not None
    return PoleSelection(pole_family(best[1]), best[1], False, best[2])


@dataclass(frozen=True)
class RobustVerified:
    """The settings :func:`verify_robust` chose and their runs on the verification plants.

    Attributes
    ----------
    settings : Settings
        As run (the executed settings of the chosen candidate).
    outcomes : tuple of Outcome
        The chosen candidate's run on each plant, in the order of ``plants``.
    plants : tuple of Plant
    verified : bool
        Every run keeps (5)-(7) and plans as requested, on a task with planning headroom.
    simulations : int
        Runs simulated (``len(plants)``, or ``ROBUST_ROUNDS * len(plants)`` after a back-off, plus
        ``len(plants)`` with an alternative).
    seconds : float
        Wall time (s) of the verification.
    step : str
        "proposed", "back-off w=0.33", ..., "fallback" (w = 1) or "alternative".
    proposal_broken : tuple of str
        What the proposal failed on some plant (:func:`~mk3s_gym.verify.failed_checks` keys).
    worst : int
        Index of the chosen candidate's lowest-reward plant.
    """

    settings: Settings
    outcomes: tuple[Outcome, ...]
    plants: tuple[Plant, ...]
    verified: bool
    simulations: int
    seconds: float
    step: str
    proposal_broken: tuple[str, ...]
    worst: int

    @property
    def worst_outcome(self) -> Outcome:
        return self.outcomes[self.worst]

    @property
    def failing_plants(self) -> tuple[int, ...]:
        """Indices of the plants whose run fails a check."""
        return tuple(i for i, o in enumerate(self.outcomes) if failed_checks(o))


def _worst(outs: list[Outcome]) -> int:
    return min(range(len(outs)), key=lambda i: (outs[i].reward, i))


def verify_robust(
    task: Task,
    proposed: Settings,
    plants: tuple[Plant, ...],
    state: TaskState | None = None,
    rounds: int = ROBUST_ROUNDS,
    alternative: Callable[[], Settings] | None = None,
) -> RobustVerified:
    """Simulate ``proposed`` on every plant and back off toward slower corners until all keep (5)-(7).

    Parameters
    ----------
    task : Task
    proposed : Settings
        v_t (m/s) and poles (1/s).
    plants : tuple of Plant
        The verification plants (e.g. :func:`verification_plants`).
    state : TaskState, optional
        ``prepare(task)`` when at hand.
    rounds : int
        Simulations per plant at most (>= 1; 1: the proposal is only checked), ``alternative``'s
        not counted.
    alternative : callable, optional
        Returns one more candidate of the back-off (step "alternative"; called only when the
        proposal fails a plant), e.g. the nominal analytical settings: the result is then never
        worse on the plants than it.

    Returns
    -------
    RobustVerified
    """
    weights = backoff_weights(rounds)
    t0 = time.perf_counter()
    st = state if state is not None else prepare(task)
    m = len(plants)
    first = transition_batch(st, [proposed] * m, plants=plants)
    broken = tuple(dict.fromkeys(k for o in first for k in failed_checks(o)))
    chosen, step, sims = first, "proposed", m
    if broken and weights:
        vt = reachable_corner_velocity(task, tuple(v * FALLBACK_VT_SCALE for v in proposed.corner_velocity))
        last = Settings(vt, proposed.poles)
        cands = [backoff(proposed, last, w) for w in weights]
        names = ["fallback" if w == 1.0 else f"back-off w={w:.2f}" for w in weights]
        if alternative is not None:
            cands.append(alternative())
            names.append("alternative")
        outs = transition_batch(st, [c for c in cands for _ in plants], plants=list(plants) * len(cands))
        sims += len(outs)
        groups = [first, *(outs[j * m : (j + 1) * m] for j in range(len(cands)))]
        names.insert(0, "proposed")
        # The best worst-plant reward of the candidates that hold on every plant; when none does, the
        # fallback, the slowest: on the plants inside the box it holds most often (docs/robust.md).
        kept = [(g[_worst(g)].reward, -j) for j, g in enumerate(groups) if not any(failed_checks(o) for o in g)]
        j = -max(kept)[1] if kept else names.index("fallback")
        chosen, step = groups[j], names[j]
    ok = not any(failed_checks(o) for o in chosen) and task.headroom.feasible
    w = _worst(chosen)
    return RobustVerified(
        chosen[w].executed, tuple(chosen), tuple(plants), ok, sims, time.perf_counter() - t0, step, broken, w
    )


def robust_tune(task: Task, fraction: float, state: TaskState | None = None) -> tuple[RobustSelection, RobustVerified]:
    """``mk3s tune --robust``: :func:`robust_settings`, then :func:`verify_robust` on
    :func:`verification_plants` with the nominal analytical settings as the alternative (computed
    only when the proposal fails a plant).

    ``task`` is the one to run: ``mk3s tune --robust`` passes the user's task planned with the
    robust margins (:func:`mk3s_gym.robust_headroom.plan_robust`).
    """
    from .analytic import analytic_settings

    sel = robust_settings(task, fraction)
    ver = verify_robust(task, sel.settings, verification_plants(fraction), state,
                        alternative=lambda: analytic_settings(task)[0])  # fmt: skip
    return sel, ver
