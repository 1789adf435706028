"""The action codec: settings <-> actions in [-1, 1] (log-linear in both)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import libm
from ..compensator import Poles
from ..config import Task
from ..tasks import K_MAX
from .settings import Settings

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ActionScaling:
    """How an action in [-1, 1] maps to settings (log-linear in both).

    ``v_t = v_plan f`` with ``ln f`` linear in the action over
    ``vt_fraction``, where ``v_plan = v_r (1 - velocity_margin)``; each pole
    is ``-m`` with ``ln m`` linear over ``pole_magnitude`` (1/s).
    """

    vt_fraction: tuple[float, float] = (0.01, 1.0)
    pole_magnitude: tuple[float, float] = (1.0, 1000.0)

    def __post_init__(self) -> None:
        _check_range("vt_fraction", self.vt_fraction, "0 < low < high <= 1", 1.0)
        _check_range("pole_magnitude", self.pole_magnitude, "0 < low < high (1/s)", math.inf)


def _check_range(name: str, value: object, valid: str, top: float) -> None:
    """Reject an :class:`ActionScaling` range that is not (low, high) with 0 < low < high <= top."""
    ok = isinstance(value, (tuple, list)) and len(value) == 2
    ok = ok and all(isinstance(x, (int, float, np.floating, np.integer)) and not isinstance(x, bool) for x in value)  # type: ignore[union-attr]
    if ok:
        lo, hi = float(value[0]), float(value[1])  # type: ignore[index]
        ok = math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi <= top
    if not ok:
        raise ValueError(f"ActionScaling.{name} = {value!r} must be (low, high) with {valid}")


#: The v1 envs' codec: v_t down to 0.2 % of v_plan.  With v1's sharp corners, low limits and
#: fast v_r, about 3 % of RandomPath-v1 tasks need a corner below v0's 1 % (0.6-0.9 % seen).
V1_ACTION_SCALING = ActionScaling(vt_fraction=(0.002, 1.0))


def lerp_log(a: FloatArray, lo: float, hi: float) -> FloatArray:
    """``exp`` of the point of [ln lo, ln hi] that ``a`` in [-1, 1] maps to linearly."""
    return libm.exp(math.log(lo) + (np.asarray(a, dtype=float) + 1.0) * 0.5 * (math.log(hi) - math.log(lo)))


def unlerp_log(x: FloatArray, lo: float, hi: float) -> FloatArray:
    """The inverse of :func:`lerp_log`: where ``x`` in [lo, hi] lies in [-1, 1], log-linearly."""
    return 2.0 * (libm.log(np.asarray(x, dtype=float)) - math.log(lo)) / (math.log(hi) - math.log(lo)) - 1.0


#: At most this many corner-speed nudges in :func:`plannable_action`.
PLANNABLE_NUDGES = 64


def plannable_action(
    settings: Settings,
    task: Task,
    max_corners: int = K_MAX,
    scaling: ActionScaling = ActionScaling(),  # noqa: B008
    geometry: Any = None,
    clip: bool = False,
) -> tuple[NDArray[np.float32], int]:
    """The float32 action of ``settings`` that the planner accepts, and how many nudges it took.

    A tuner's v_t often sits exactly at what a short line can reach between two corners.
    float32 rounding (~2e-7 relative) can push such a pair past the line's limit, and the
    env would then reject the whole setting.  Starting from :func:`encode_settings`, each
    time the planner rejects a line this lowers the corner speed that the line could not
    reach (the end corner of a line too short to speed up, the start corner of one too short
    to slow down) by 1e-6 relative, doubling on each repeat at that corner, at most
    :data:`PLANNABLE_NUDGES` times.  Settings that plan after rounding come back unchanged
    (0 nudges).  ``geometry``: the task's :class:`~mk3s_gym.planner.PathGeometry`, if at hand
    (saves recomputing it).

    Raises ValueError if they still do not plan, or as :func:`encode_settings` does.
    """
    from ..planner import plan
    from ..planner.lines import LineTooShort

    vt = np.array(settings.corner_velocity, dtype=float)
    tries = np.zeros(vt.size, dtype=int)
    for nudges in range(PLANNABLE_NUDGES + 1):
        a = encode_settings(Settings(tuple(vt), settings.poles), task, max_corners, scaling, clip=clip)
        try:
            plan(task.planner_input(decode_action(a, task, scaling).corner_velocity), geometry)
        except LineTooShort as exc:
            # segment k joins corner k - 1 to corner k
            i = exc.segment - 1 if exc.slow else exc.segment
            if not 0 <= i < vt.size or nudges == PLANNABLE_NUDGES:
                raise ValueError(f"the corner speeds do not plan after {nudges} nudges: {exc}") from None
            vt[i] *= 1.0 - 1e-6 * 2.0 ** tries[i]
            tries[i] += 1
            continue
        return a.astype(np.float32), nudges
    raise AssertionError("unreachable")


def clip_action(action: ArrayLike) -> tuple[FloatArray, int]:
    """The action clipped to the box [-1, 1], and how many entries were outside it.

    The envs' rule for a finite entry outside the action space, as gymnasium's continuous
    envs clip theirs: it acts as the nearest bound.  Raises ValueError for a NaN or infinite
    entry, which has no nearest action.

    Parameters
    ----------
    action : array_like
        Any shape (the envs check theirs first).

    Returns
    -------
    clipped : ndarray of float64
        The same shape, each entry in [-1, 1]; entries inside are unchanged.
    n_clipped : int
        Entries that lay outside [-1, 1] (0 for any action of the box).

    Raises ValueError also for an action that is not real numbers (complex, objects, text).
    """
    raw = np.asarray(action)
    if raw.dtype.kind not in "iuf":  # complex, object (None), strings, booleans: no silent cast
        raise ValueError(f"action has dtype {raw.dtype}; actions must be real numbers (float32 as the space)")
    a = raw.astype(float)
    finite = np.isfinite(a)
    if not finite.all():
        i = int(np.flatnonzero(~finite.ravel())[0])
        raise ValueError(
            f"action entry {i} is {float(a.ravel()[i])!r}; actions must be finite "
            "(finite entries outside [-1, 1] are clipped to it)"
        )
    outside = int(np.count_nonzero(np.abs(a) > 1.0))
    return np.clip(a, -1.0, 1.0), outside


def decode_action(action: ArrayLike, task: Task, scaling: ActionScaling = ActionScaling()) -> Settings:
    """Settings from an action of shape (K + 3,): K corner entries then mu1, mu2, gamma.

    Entries past the task's corner count are ignored.  Raises ValueError for
    a wrong shape or an entry outside [-1, 1] or not finite (the envs clip an action with
    :func:`clip_action` first).
    """
    a = np.asarray(action, dtype=float)
    n = len(task.corner_velocity)
    if a.ndim != 1 or a.size < n + 3:
        raise ValueError(f"action has shape {a.shape}; expected (K + 3,) with K >= {n} corners")
    if not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0 + 1e-6):
        bad = float(a[~np.isfinite(a) | (np.abs(a) > 1.0 + 1e-6)][0])
        raise ValueError(f"action entry {bad!r} is outside [-1, 1]")
    return decode_clipped(np.clip(a, -1.0, 1.0), task, scaling)  # the clip: float32 rounding only (checked above)


def decode_clipped(action: FloatArray, task: Task, scaling: ActionScaling = ActionScaling()) -> Settings:  # noqa: B008
    """:func:`decode_action` of an action already checked and clipped (float64, finite, in [-1, 1],
    shape (K + 3,) with K at least the task's corners; :func:`clip_action`'s output), the same
    settings bit for bit: both maps in one array pass, for an env's step."""
    n = len(task.corner_velocity)
    k = action.size - 3
    if action.ndim != 1 or k < n:
        raise ValueError(f"action has shape {action.shape}; expected (K + 3,) with K >= {n} corners")
    lo, span = _log_ranges(n, tuple(scaling.vt_fraction), tuple(scaling.pole_magnitude))
    x = np.concatenate((action[:n], action[k:]))
    # lerp_log's expression, elementwise with each entry's own range: the same numbers.
    e = libm.exp(lo + (x + 1.0) * 0.5 * span)
    vt = (task.planning_rated_velocity * e[:n]).tolist()
    m = e[n:].tolist()
    return Settings(tuple(vt), Poles(-m[0], -m[1], -m[2]))


@functools.lru_cache(maxsize=64)
def _log_ranges(n: int, vt_fraction: tuple[float, float], poles: tuple[float, float]) -> tuple[FloatArray, FloatArray]:
    """Per entry of an n-corner action's corner and pole parts: ln(low) and ln(high) - ln(low)."""
    lo = np.array([math.log(vt_fraction[0])] * n + [math.log(poles[0])] * 3)
    span = np.array([math.log(vt_fraction[1]) - math.log(vt_fraction[0])] * n
                    + [math.log(poles[1]) - math.log(poles[0])] * 3)  # fmt: skip
    lo.flags.writeable = False
    span.flags.writeable = False
    return lo, span


def decode_actions(actions: ArrayLike, task: Task, scaling: ActionScaling = ActionScaling()) -> list[Settings]:  # noqa: B008
    """:func:`decode_action` of each row of ``actions`` (shape (S, K + 3)), in one pass: the same
    settings, bit for bit (every step is elementwise), for a search's whole batch."""
    a = np.asarray(actions, dtype=float)
    n = len(task.corner_velocity)
    if a.ndim != 2 or a.shape[1] < n + 3:
        raise ValueError(f"actions have shape {a.shape}; expected (S, K + 3) with K >= {n} corners")
    if not np.all(np.isfinite(a)) or np.any(np.abs(a) > 1.0 + 1e-6):
        bad = float(a[~np.isfinite(a) | (np.abs(a) > 1.0 + 1e-6)][0])
        raise ValueError(f"action entry {bad!r} is outside [-1, 1]")
    a = np.clip(a, -1.0, 1.0)  # float32 rounding only (checked above)
    k = a.shape[1] - 3
    vt = task.planning_rated_velocity * lerp_log(a[:, :n], *scaling.vt_fraction)
    m = lerp_log(a[:, k:], *scaling.pole_magnitude)
    return [
        Settings(tuple(float(v) for v in vt[i]), Poles(-float(m[i, 0]), -float(m[i, 1]), -float(m[i, 2])))
        for i in range(a.shape[0])
    ]


def encode_settings(
    settings: Settings,
    task: Task,
    max_corners: int = K_MAX,
    scaling: ActionScaling = ActionScaling(),  # noqa: B008
    dtype: type[np.floating[Any]] = np.float32,
    clip: bool = False,
) -> NDArray[Any]:
    """The action (shape (max_corners + 3,), float32 as the action space) that decodes to ``settings``.

    ``dtype=np.float64`` keeps the settings exact; float32 rounds them by ~2e-7 relative, which
    can tip a corner speed that sits at a short line's limit over it (:func:`plannable_action`
    nudges those back).  Raises ValueError if a setting lies outside the action's range, unless ``clip`` is True: the
    nearest action in the range is returned then (the search tuner starts from it; it
    decodes to other settings).
    """
    n = len(task.corner_velocity)
    if len(settings.corner_velocity) != n:
        raise ValueError(f"{len(settings.corner_velocity)} corner velocities for a task with {n} corners")
    f = np.asarray(settings.corner_velocity, dtype=float) / task.planning_rated_velocity
    lo, hi = scaling.vt_fraction
    if clip:
        f = np.clip(f, lo, hi)
    for i, x in enumerate(f):
        if not lo * (1 - 1e-9) <= x <= hi * (1 + 1e-9):
            raise ValueError(
                f"corner_velocity[{i}] = {settings.corner_velocity[i]!r} m/s is outside the action range "
                f"[{lo * task.planning_rated_velocity:.6g}, {hi * task.planning_rated_velocity:.6g}] m/s"
            )
    m = -np.asarray(settings.poles.as_tuple())
    plo, phi = scaling.pole_magnitude
    if clip:
        m = np.clip(m, plo, phi)
    for name, x in zip(("mu1", "mu2", "gamma"), m):
        if not plo * (1 - 1e-9) <= x <= phi * (1 + 1e-9):
            raise ValueError(f"pole {name} = {-x!r} 1/s is outside the action range [{-phi:g}, {-plo:g}] 1/s")
    a = np.zeros(max_corners + 3)
    a[:n] = unlerp_log(f, lo, hi)
    a[max_corners:] = unlerp_log(m, plo, phi)
    return np.clip(a, -1.0, 1.0).astype(dtype)
