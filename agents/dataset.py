"""Analytical settings of RandomPath tasks as (observation, action) pairs.

They warm-start a policy by behaviour cloning (``--pretrain``): the analytical
settings are a feasible, near-optimal target (docs/analytic.md) that costs
~65 ms per task to derive, against < 1 ms for the policy that imitates them.
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mk3s_gym.analytic import analytic_settings
from mk3s_gym.compensator import Poles
from mk3s_gym.core import Settings
from mk3s_gym.core.layout import ObservationLayout
from mk3s_gym.envs import ActionScaling, encode_settings, observe
from mk3s_gym.tasks import K_MAX, RandomTaskParams, random_task


@dataclass(frozen=True)
class Dataset:
    """Behaviour-cloning data, one row per task.

    Attributes
    ----------
    obs : ndarray, shape (n, ObservationLayout(K).size), float32
        The tasks' observations (scaled features, dimensionless).
    actions : ndarray, shape (n, K + 3), float64
        Their analytical settings as actions in [-1, 1].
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
    out: list[tuple[NDArray[np.float32], NDArray[np.float64]]] = []
    if workers > 1:
        with mp.get_context("spawn").Pool(workers) as pool:
            for i, r in enumerate(pool.imap(_label, jobs, chunksize=8)):
                out.append(r)
                if progress is not None:
                    progress(i + 1, len(jobs))
    else:
        for i, job in enumerate(jobs):
            out.append(_label(job))
            if progress is not None:
                progress(i + 1, len(jobs))
    obs = np.stack([o for o, _ in out]) if out else np.zeros((0, ObservationLayout(max_corners).size), np.float32)
    act = np.stack([a for _, a in out]) if out else np.zeros((0, max_corners + 3))
    return Dataset(obs, act, np.asarray(list(seeds), dtype=np.int64))
