"""Labelled RandomPath tasks as (observation, action) pairs, for behaviour cloning.

Two labels warm-start a policy (``pretrain_labels`` of ``configs/mk3s_train.yaml``):

``analytic`` (:func:`analytic_dataset`)
    The analytical settings: a feasible target (docs/analytic.md) that costs ~65 ms per
    task to derive, against < 1 ms for the policy that imitates them.
``family`` (:func:`family_dataset`)
    The best simulated member of a two-parameter family around the policy's own priors:
    every v_t at the arc prior times one factor c (:data:`FAMILY_VT_FACTORS`), the poles
    at the pole prior with mu2 from :data:`FAMILY_MU2`, each candidate as the policy would
    propose it (its codec, float32, the plannable projection).  Of the candidates that keep
    (5)-(7) and plan as requested, the highest reward's c is lowered by
    :data:`FAMILY_MARGIN_STEPS` grid steps (to the nearest lower candidate that keeps them
    at that mu2): a label on a constraint's boundary would teach the network to sit on it,
    and its misses would then break the constraint half of the time.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mk3s_gym.analytic import analytic_settings, plannable_corner_velocity
from mk3s_gym.compensator import Poles
from mk3s_gym.config import Task
from mk3s_gym.core import Settings
from mk3s_gym.core.codec import decode_action, lerp_log, unlerp_log
from mk3s_gym.core.functional import prepare, transition_batch
from mk3s_gym.core.layout import ObservationLayout
from mk3s_gym.envs import ActionScaling, encode_settings, observe
from mk3s_gym.policy import prior_action
from mk3s_gym.tasks import K_MAX, RandomTaskParams, random_task
from mk3s_gym.verify import failed_checks


@dataclass(frozen=True)
class Dataset:
    """Behaviour-cloning data, one row per task.

    Attributes
    ----------
    obs : ndarray, shape (n, ObservationLayout(K).size), float32
        The tasks' observations (scaled features, dimensionless).
    actions : ndarray, shape (n, K + 3), float64
        Their labels as actions in [-1, 1] (the analytical settings, or the family's label).
    seeds : ndarray, shape (n,), int64
        Their RandomPath task numbers.
    """

    obs: NDArray[np.float32]
    actions: NDArray[np.float64]
    seeds: NDArray[np.int64]


def _label(
    args: tuple[int, RandomTaskParams, int, ActionScaling, float, float],
) -> tuple[NDArray[np.float32], NDArray[np.float64]]:
    seed, params, max_corners, scaling, vt_scale, pole_scale = args
    task = random_task(seed, params)
    settings, _ = analytic_settings(task)
    if vt_scale != 1.0 or pole_scale != 1.0:
        settings = Settings(tuple(vt_scale * v for v in settings.corner_velocity),
                            Poles(*(pole_scale * p for p in settings.poles.as_tuple())))  # fmt: skip
    # clip: a very sharp corner's analytical v_t can lie below the action range (1 % of v_r).
    return observe(task, max_corners), encode_settings(settings, task, max_corners, scaling, np.float64, clip=True)


def analytic_dataset(
    seeds: Sequence[int],
    params: RandomTaskParams = RandomTaskParams(),  # noqa: B008
    max_corners: int = K_MAX,
    scaling: ActionScaling = ActionScaling(),  # noqa: B008
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
    vt_scale: float = 1.0,
    pole_scale: float = 1.0,
) -> Dataset:
    """Label ``seeds`` with their analytical settings (``workers`` processes; same result for any count).

    ``vt_scale`` and ``pole_scale`` multiply the analytical v_t (m/s) and pole magnitudes before encoding.
    """
    jobs = [(int(s), params, max_corners, scaling, float(vt_scale), float(pole_scale)) for s in seeds]
    return _collect(_label, jobs, max_corners, workers, progress, seeds)


def _collect(
    fn: Callable[[Any], tuple[NDArray[np.float32], NDArray[np.float64]]],
    jobs: Sequence[Any],
    max_corners: int,
    workers: int,
    progress: Callable[[int, int], None] | None,
    seeds: Sequence[int],
) -> Dataset:
    out: list[tuple[NDArray[np.float32], NDArray[np.float64]]] = []
    if workers > 1:
        with mp.get_context("spawn").Pool(workers) as pool:
            for i, r in enumerate(pool.imap(fn, jobs, chunksize=8)):
                out.append(r)
                if progress is not None:
                    progress(i + 1, len(jobs))
    else:
        for i, job in enumerate(jobs):
            out.append(fn(job))
            if progress is not None:
                progress(i + 1, len(jobs))
    obs = np.stack([o for o, _ in out]) if out else np.zeros((0, ObservationLayout(max_corners).size), np.float32)
    act = np.stack([a for _, a in out]) if out else np.zeros((0, max_corners + 3))
    return Dataset(obs, act, np.asarray(list(seeds), dtype=np.int64))


#: The family's v_t factors c on the arc prior (dimensionless): 0.8 to 1.2, about 3.4 % apart.
FAMILY_VT_FACTORS = tuple(float(x) for x in np.exp(np.linspace(np.log(0.8), np.log(1.2), 13)))
#: The family's mu2 magnitudes (1/s); mu1 and gamma stay at the pole prior's.
FAMILY_MU2 = (25.0, 35.0, 50.0, 70.0)
#: Grid steps of c the label stays below the best candidate.
FAMILY_MARGIN_STEPS = 2


@dataclass(frozen=True)
class FamilyPrior:
    """What the family is built on: the policy's priors and residual scale.

    Attributes
    ----------
    accel_fraction, velocity_margin : float
        The arc prior's (:func:`mk3s_gym.policy.prior_action`).
    pole_prior : tuple of float
        The poles' prior (action units).
    residual_scale : tuple of float
        The policy's (v_t entries, pole entries) action units per unit of output.
    """

    accel_fraction: float
    velocity_margin: float
    pole_prior: tuple[float, float, float]
    residual_scale: tuple[float, float]


def family_label(task: Task, prior: FamilyPrior, max_corners: int, scaling: ActionScaling) -> tuple[
    NDArray[np.float32], NDArray[np.float64], dict[str, float]
]:  # fmt: skip
    """One task's observation, family label (module docstring) and what was chosen.

    Returns ``(obs, action, info)``: info has the label's ``c`` and ``mu2`` (1/s), the best
    candidate's ``best_c``, and ``kept`` (candidates that keep the constraints).
    """
    obs = observe(task, max_corners)
    base = prior_action(obs, max_corners, prior.accel_fraction, prior.velocity_margin, scaling)
    base[max_corners:] = prior.pole_prior
    half_log = 0.5 * (np.log(scaling.vt_fraction[1]) - np.log(scaling.vt_fraction[0]))
    lo, hi = scaling.pole_magnitude
    actions, cands = [], []
    for c in FAMILY_VT_FACTORS:
        a = base.copy()
        a[:max_corners] = np.clip(base[:max_corners] + np.log(c) / half_log, -1.0, 1.0)
        vt = None
        for m2 in FAMILY_MU2:
            a2 = a.copy()
            a2[max_corners + 1] = float(unlerp_log(m2, lo, hi))
            a2 = a2.astype(np.float32).astype(np.float64)
            st = decode_action(a2, task, scaling)
            if vt is None:  # the projection depends on v_t only: once per c
                vt = plannable_corner_velocity(task, st.corner_velocity)
            actions.append(a2)
            cands.append(Settings(vt, st.poles))
    outs = transition_batch(prepare(task), cands)
    nm = len(FAMILY_MU2)
    ok = np.array([not failed_checks(o) for o in outs]).reshape(len(FAMILY_VT_FACTORS), nm)
    rew = np.array([o.reward for o in outs]).reshape(ok.shape)
    if not ok.any():  # nothing keeps them: the slowest corners at the pole prior's mu2
        prior_mu2 = float(lerp_log(prior.pole_prior[1], *scaling.pole_magnitude))
        ci, mi = 0, int(np.argmin([abs(m - prior_mu2) for m in FAMILY_MU2]))
        best_c = float("nan")
    else:
        ci, mi = np.unravel_index(int(np.argmax(np.where(ok, rew, -np.inf))), ok.shape)
        best_c = FAMILY_VT_FACTORS[ci]
        target = max(0, int(ci) - FAMILY_MARGIN_STEPS)
        below = [j for j in range(target, -1, -1) if ok[j, mi]]
        ci = below[0] if below else int(ci)
    label = actions[int(ci) * nm + int(mi)]
    info = {"c": FAMILY_VT_FACTORS[int(ci)], "mu2": FAMILY_MU2[int(mi)], "best_c": best_c, "kept": int(ok.sum())}
    return obs, label, info


def _family_job(args: tuple[int, RandomTaskParams, int, ActionScaling, FamilyPrior]) -> tuple[
    NDArray[np.float32], NDArray[np.float64]
]:  # fmt: skip
    seed, params, max_corners, scaling, prior = args
    obs, label, _ = family_label(random_task(seed, params), prior, max_corners, scaling)
    return obs, label


def family_dataset(
    seeds: Sequence[int],
    prior: FamilyPrior,
    params: RandomTaskParams = RandomTaskParams(),  # noqa: B008
    max_corners: int = K_MAX,
    scaling: ActionScaling = ActionScaling(),  # noqa: B008
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> Dataset:
    """Label ``seeds`` with their family labels (module docstring; ``workers`` processes, the
    same result for any count)."""
    jobs = [(int(s), params, max_corners, scaling, prior) for s in seeds]
    return _collect(_family_job, jobs, max_corners, workers, progress, seeds)
