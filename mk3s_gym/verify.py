"""Verified settings: simulate a proposal and back off toward a safe fallback until (5)-(7) hold.

A learned policy's settings are a guess: on a task unlike its training tasks
it can propose corner velocities or poles that saturate the servo, overshoot
v_r or leave the tolerance tube.  :func:`verify_settings` simulates the
proposal on the task (the functional core, the same run ``mk3s tune`` writes)
and, when it breaks a constraint, backs off by this rule:

1. Simulate the proposal P.  If it keeps (5) no saturation, (6) speed <= v_r
   and (7) contour error <= rho (``Outcome.metrics.satisfies``) and runs its
   corner speeds as requested (:data:`PLANNABLE`: no line too short to join
   them, which the planner would lower and the reward charge P_plan), it is the
   result: one simulation.
2. Otherwise compute the fallback A (by default the analytical settings,
   :func:`mk3s_gym.analytic.analytic_settings`; only now, as they take 10-500 ms
   on long paths) and form the back-off candidates
   ``S_w = P^(1 - w) A^w``, geometric interpolation in log space of each
   corner's v_t and of each pole's magnitude (the poles stay negative), for
   ``w = j / (N - 1)``, ``j = 1 .. N - 1``, with N = ``max_simulations``
   (default :data:`MAX_SIMULATIONS` = 4: w = 1/3, 2/3, 1).  ``S_1`` is A
   itself, exactly.
3. Simulate all candidates in one batched call (:func:`~mk3s_gym.core.transition_batch`,
   parallel across cores).  Of those that keep the constraints (and plan as
   requested), the one with
   the highest reward (the envs' reward, :mod:`mk3s_gym.core.reward`) is the
   result.  When none does, A is: the last resort, and the result is not
   verified.

With ``step_ups`` (``mk3s tune --method policy`` and ``mk3s evaluate`` pass
:data:`STEP_UP`), step 1 simulates, in the same batched call as P, the
step-ups ``P x f``: every corner's v_t times f (at most v_plan), the poles
unchanged.  When P keeps the checks, the one of P and its step-ups with the
highest reward that keeps them too is the result; when P breaks one, the
step-ups are dropped and step 2 follows.  A step-up whose corner speeds some
line is too short to join is not simulated: the planner would lower it and
the reward charge it, so it could not win; nor is one that v_plan caps back
to the proposal or to an earlier step-up.  A policy trained to stay clear of
the constraints leaves some cycle time unused, and one batch takes part of
it back.  On 50 validation RandomPath-v1 tasks with the shipped policy (every
proposal kept the constraints), the one step-up x1.05 raised the median
reward gain over the analytical settings from 1.09 % to 1.70 % (x1.07: 1.71 %;
x1.035 and x1.07 together: 1.80 %; but on two cores, three runs took about
6 ms more than the proposal's alone, and two runs about 2.5 ms more).

So a result costs 1 simulation (up to ``1 + len(step_ups)`` with step-ups), and N - 1 more
when the proposal breaks a constraint.  Log space because both the action
codec and the physics are multiplicative in these settings: the joint demand
on an arc grows with v_t^2 and a pole's effect with its magnitude, so equal
steps of w are equal ratios.  The candidates are batched rather than
simulated one by one until one passes: three runs in one parallel call cost
little more than one on two cores, and every run is counted
(``simulations``) all the same.

Why the best reward and not the first candidate (in the order of w) that
keeps the constraints: with the shipped policy on 80 tasks of
:data:`~mk3s_gym.tasks.WIDE_TASK_PARAMS` (other servos and sample times, at
most 6 corners; seeds from 1,000,000), 61 proposals broke a constraint, most
of them (7).  On the 60 of those where the analytical settings keep the
constraints, the first candidate that kept them scored below the analytical
settings on 39 (median -0.4 % of reward), on 15 of them by more than 5 (a
run that keeps (5)-(7) but that the reward charges as unplannable or
unsettled).  The best-reward candidate is never below the analytical
settings when they keep the constraints (they are a candidate) and was above
them on 19 of the 60 (w = 1/3 or 2/3; up to 3.3 %).  A finer grid (w = 1/6,
1/2 and 5/6 as well) kept the constraints on none of the tasks the three
steps missed.  On 100 held-out RandomPath-v0 tasks 99 proposals kept the
constraints (one simulation, 3 ms median); a proposal that breaks one costs
4 simulations and 0.28 s median (0.9 s at most; the analytical settings
included).  With random network weights (180 proposals on 9 tasks) 179
broke a constraint, and every one ended at the analytical settings.

The result holds exactly the run that was simulated: its ``outcome`` is the
chosen candidate's, and its ``settings`` are those the run executed
(``outcome.executed``: the planner lowers corner speeds that a line is too
short to join), so taught data made from it is the verified run's.

``verified`` is True when the chosen run keeps (5)-(7) *and* the task has
planning headroom (``task.headroom.feasible``): on a task without it
:func:`mk3s_gym.verdict.judge` fails every run, since no setting is sure to keep the
constraints there and a run that passes says nothing about the next.  So
``verified`` is exactly the CLI's exit code 0.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from .compensator import Poles
from .config import Task
from .core.functional import Outcome, TaskState, corner_speeds_plan, prepare, transition, transition_batch
from .core.settings import Settings
from .verdict import CONSTRAINTS

#: Simulations of :func:`verify_settings` by default: the proposal, then w = 1/3, 2/3 and 1.
MAX_SIMULATIONS = 4
#: The v_t factors of the step-ups that ``mk3s tune --method policy`` simulates beside the proposal.
STEP_UP = (1.05,)


@dataclass(frozen=True)
class Verified:
    """The settings :func:`verify_settings` chose and the run that verified them.

    Attributes
    ----------
    settings : Settings
        As simulated: ``outcome.executed`` (v_t in m/s, poles in 1/s).
    outcome : Outcome
        The chosen run (its ``run`` is the taught data's).
    verified : bool
        The chosen run keeps (5)-(7) and the task has planning headroom.
    simulations : int
        Simulations run, the proposal's included (1 .. ``max_simulations + len(step_ups)``).
    seconds : float
        Wall time of the verification (s): preparing the task, the fallback and the simulations.
    step : str
        Which candidate won: "proposed", "step-up x1.050" (its factor), "back-off w=0.33"
        (its w), or at w = 1 "analytical" (the default fallback) or "fallback" (one given).
    proposal_broken : tuple of str
        What the proposal failed (:func:`failed_checks`: keys of :data:`mk3s_gym.verdict.CONSTRAINTS`,
        and :data:`PLANNABLE`); empty when it kept them all.
    weight : float
        w of the chosen candidate: 0 for the proposal and its step-ups, 1 for the fallback.
    """

    settings: Settings
    outcome: Outcome
    verified: bool
    simulations: int
    seconds: float
    step: str
    proposal_broken: tuple[str, ...]
    weight: float


def broken_constraints(outcome: Outcome) -> tuple[str, ...]:
    """The constraints (5)-(7) the run breaks, in the chapter's order ("acceleration", "velocity",
    "tolerance"); empty when it keeps them all."""
    return tuple(k for k, _ in CONSTRAINTS if not outcome.metrics.satisfies[k])


#: The check of :func:`failed_checks` beside (5)-(7): the corner speeds ran as requested.
PLANNABLE = "plannable"


def failed_checks(outcome: Outcome) -> tuple[str, ...]:
    """:func:`broken_constraints`, then :data:`PLANNABLE` when the planner had to lower corner
    speeds that a line is too short to join (the run used other settings than requested, and the
    reward charges it the penalty P_plan).  Empty when the run is a verified one."""
    return broken_constraints(outcome) + ((PLANNABLE,) if outcome.error is not None else ())


def backoff_weights(max_simulations: int = MAX_SIMULATIONS) -> tuple[float, ...]:
    """The w of each back-off candidate, in the order they are preferred: ``j / (N - 1)``, j = 1 .. N - 1.

    Empty for N = 1 (the proposal only).  The last is 1.0 exactly (the fallback itself).
    Raises ValueError for N < 1.
    """
    if isinstance(max_simulations, bool) or not isinstance(max_simulations, int) or max_simulations < 1:
        raise ValueError(f"max_simulations = {max_simulations!r} must be an integer >= 1")
    n = max_simulations - 1
    return tuple(j / n for j in range(1, n + 1))


def _geometric(p: float, a: float, w: float) -> float:
    """``p^(1 - w) a^w`` for positive p and a, kept within [min, max] of them (float rounding)."""
    if w == 0.0:
        return p
    if w == 1.0:
        return a
    x = math.exp((1.0 - w) * math.log(p) + w * math.log(a))
    return min(max(x, min(p, a)), max(p, a))


def backoff(proposed: Settings, fallback: Settings, w: float) -> Settings:
    """``proposed^(1 - w) fallback^w``: each corner's v_t and each pole's magnitude, in log space.

    ``w = 0`` gives ``proposed`` and ``w = 1`` ``fallback``, exactly.  The result lies between
    the two in every entry, so it is as valid as they are (v_t in (0, v_plan], poles negative).
    """
    if len(proposed.corner_velocity) != len(fallback.corner_velocity):
        raise ValueError(
            f"{len(proposed.corner_velocity)} proposed corner velocities but {len(fallback.corner_velocity)} "
            "in the fallback"
        )
    if w == 0.0:
        return proposed
    if w == 1.0:
        return fallback
    vt = tuple(_geometric(p, a, w) for p, a in zip(proposed.corner_velocity, fallback.corner_velocity))
    poles = [-_geometric(-p, -a, w) for p, a in zip(proposed.poles.as_tuple(), fallback.poles.as_tuple())]
    return Settings(vt, Poles(*poles))


def _step_name(w: float, last: str) -> str:
    return "proposed" if w == 0.0 else last if w == 1.0 else f"back-off w={w:.2f}"


def step_up(proposed: Settings, factor: float, v_plan: float) -> Settings:
    """``proposed`` with every corner's v_t times ``factor``, at most ``v_plan`` (m/s); the poles unchanged."""
    return Settings(tuple(min(v_plan, v * factor) for v in proposed.corner_velocity), proposed.poles)


def verify_settings(
    task: Task,
    proposed: Settings,
    fallback: Callable[[], Settings] | None = None,
    max_simulations: int = MAX_SIMULATIONS,
    state: TaskState | None = None,
    step_ups: Sequence[float] = (),
) -> Verified:
    """Simulate ``proposed`` and back off toward ``fallback()`` until constraints (5)-(7) hold.

    The rule is the module's: the proposal, then ``backoff(proposed, fallback(), w)`` for
    :func:`backoff_weights` in one batch, the highest reward of those that keep the constraints
    winning and the fallback the last resort.

    Parameters
    ----------
    task : Task
    proposed : Settings
        The settings to verify (v_t in m/s, poles in 1/s), e.g. a policy's.
    fallback : callable, optional
        Returns the last resort's settings; called only when the proposal breaks a constraint.
        Default: the analytical settings (:func:`mk3s_gym.analytic.analytic_settings`).
    max_simulations : int
        The most simulations of the proposal and its back-off (>= 1; 1: the proposal is only
        checked, never backed off); the step-ups add theirs.
    state : TaskState, optional
        ``prepare(task)``, when at hand; prepared here otherwise (once, for every simulation).
    step_ups : sequence of float
        The factors (> 1) of the step-ups simulated beside the proposal (:data:`STEP_UP`, or
        none); each adds a simulation, but for one that the planner would have to lower.

    Returns
    -------
    Verified

    Raises
    ------
    ValueError
        For settings the planner's input rejects (a wrong corner count, v_t outside (0, v_plan]),
        ``max_simulations`` < 1, or a step-up factor that is not a finite number > 1.
    """
    weights = backoff_weights(max_simulations)
    ups = tuple(step_ups)
    for f in ups:
        if not (isinstance(f, (int, float)) and math.isfinite(f) and f > 1.0):
            raise ValueError(f"step-up factor {f!r} must be a finite number > 1")
    t0 = time.perf_counter()
    st = state if state is not None else prepare(task)
    if ups:
        v_plan = task.planning_rated_velocity
        # A step-up that a line is too short to join would run lowered and never win: not simulated.
        # Nor is one that v_plan caps back to the proposal, or to an earlier step-up.
        cands = [step_up(proposed, f, v_plan) for f in ups]
        kept_ups: list[tuple[float, Settings]] = []
        for f, c in zip(ups, cands):
            if c != proposed and all(c != k for _, k in kept_ups) and corner_speeds_plan(task, c.corner_velocity):
                kept_ups.append((f, c))
        ups = tuple(f for f, _ in kept_ups)
        runs = transition_batch(st, [proposed] + [c for _, c in kept_ups])
        first = runs[0]
    else:
        first = transition(st, proposed)
    broken = failed_checks(first)
    chosen, w_chosen, sims, step = first, 0.0, 1 + len(ups), "proposed"
    if ups and not broken:
        # The highest reward among the proposal and its step-ups that keep the checks (the proposal on a tie).
        best = max((runs[i].reward, -i) for i in range(len(runs)) if not failed_checks(runs[i]))
        j = -best[1]
        chosen = runs[j]
        step = "proposed" if j == 0 else f"step-up x{ups[j - 1]:.3f}"
    if broken and weights:
        if fallback is None:
            from .analytic import analytic_settings

            last = analytic_settings(task)[0]
        else:
            last = fallback()
        outcomes = transition_batch(st, [backoff(proposed, last, w) for w in weights])
        sims += len(outcomes)
        kept = [(o.reward, -j) for j, o in enumerate(outcomes) if not failed_checks(o)]
        j = -max(kept)[1] if kept else len(outcomes) - 1  # the last resort when none keeps them
        chosen, w_chosen = outcomes[j], weights[j]
        step = _step_name(w_chosen, "analytical" if fallback is None else "fallback")
    ok = not failed_checks(chosen) and task.headroom.feasible
    return Verified(chosen.executed, chosen, ok, sims, time.perf_counter() - t0, step, broken, w_chosen)
