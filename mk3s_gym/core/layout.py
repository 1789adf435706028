"""The observation layout: feature names, slices and scales, defined once.

An observation is ``max_corners`` blocks of :data:`CORNER_FEATURES` (one per
corner, padding all zero) followed by :data:`TASK_FEATURES`, each feature
divided by its scale.  :class:`ObservationLayout` is the only place that knows
where a feature sits: the envs, the policy and the agents read features
through it, never through bare offsets.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..arm import ik
from ..config import Task
from ..planner import CornerGeometry, PathGeometry, check_polyline, polyline_corners
from ..tasks import K_MAX

#: Per-corner observation features, in order (each divided by its scale in CORNER_SCALES).
CORNER_FEATURES = (
    "beta_rad", "radius_m", "length_in_m", "length_out_m", "q1_rad", "q2_rad", "q3_rad",
    "dir_in_x", "dir_in_y", "dir_in_z", "dir_out_x", "dir_out_y", "dir_out_z", "mask",
)  # fmt: skip
CORNER_SCALES = (math.pi, 1.0e-2, 0.1, 0.1, math.pi, math.pi, math.pi, 1, 1, 1, 1, 1, 1, 1)
#: Task features after the corners, each divided by its scale.
TASK_FEATURES = (
    "rated_velocity_mps", "accel_limit1_radps2", "accel_limit2_radps2", "accel_limit3_radps2",
    "tolerance_m", "kp1", "kp2", "kp3", "kv1", "kv2", "kv3", "sample_time_s", "corner_fraction",
)  # fmt: skip
TASK_SCALES = (0.1, 1.0, 1.0, 1.0, 1.0e-3, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 1.0e-3, 1.0)
#: Every scaled feature lies in [-OBS_LIMIT, OBS_LIMIT]; a task outside it is rejected.
OBS_LIMIT = 1000.0
#: Radii above this (nearly straight corners) are observed as this value (m).
RADIUS_CAP_M = 1.0




@dataclass(frozen=True)
class ObservationLayout:
    """Where each feature of an observation sits, and its scale.

    Parameters
    ----------
    max_corners : int
        K: the number of corner blocks.

    The arrays taken and returned have any leading batch shape ``(...)``.
    """

    max_corners: int = K_MAX

    corner_features: tuple[str, ...] = CORNER_FEATURES
    corner_scales: tuple[float, ...] = CORNER_SCALES
    task_features: tuple[str, ...] = TASK_FEATURES
    task_scales: tuple[float, ...] = TASK_SCALES

    @property
    def n_corner_features(self) -> int:
        """Features per corner block."""
        return len(self.corner_features)

    @property
    def corners_end(self) -> int:
        """Index where the task features start (the corner blocks' total size)."""
        return self.n_corner_features * self.max_corners

    @property
    def size(self) -> int:
        """Length of an observation: ``14 K + 13``."""
        return self.corners_end + len(self.task_features)

    def corner_index(self, name: str) -> int:
        """Column of corner feature ``name`` within a corner block."""
        return self.corner_features.index(name)

    def corner_slice(self, first: str, last: str | None = None) -> slice:
        """Columns ``first`` .. ``last`` (inclusive) of a corner block, e.g. ``("dir_in_x", "dir_in_z")``."""
        i = self.corner_index(first)
        return slice(i, self.corner_index(last or first) + 1)

    def task_index(self, name: str) -> int:
        """Index of task feature ``name`` in the observation."""
        return self.corners_end + self.task_features.index(name)

    def task_slice(self, first: str, last: str | None = None) -> slice:
        """Indices of task features ``first`` .. ``last`` (inclusive) within :meth:`task_values`."""
        i = self.task_features.index(first)
        return slice(i, self.task_features.index(last or first) + 1)

    def corner_blocks(self, obs: NDArray[Any], physical: bool = False) -> NDArray[Any]:
        """The corner blocks, shape (..., K, 14); ``physical`` multiplies by the scales (SI units)."""
        o = np.asarray(obs)
        blk = o[..., : self.corners_end].reshape(*o.shape[:-1], self.max_corners, self.n_corner_features)
        return blk * np.asarray(self.corner_scales) if physical else blk

    def task_values(self, obs: NDArray[Any], physical: bool = False) -> NDArray[Any]:
        """The task features, shape (..., 13); ``physical`` multiplies by the scales (SI units)."""
        o = np.asarray(obs)[..., self.corners_end :]
        return o * np.asarray(self.task_scales) if physical else o

    def task_value(self, obs: NDArray[Any], name: str) -> NDArray[np.float64]:
        """One task feature in SI units (float64: the float32 entry is widened first), shape (...)."""
        i = self.task_features.index(name)
        return np.asarray(obs, dtype=np.float64)[..., self.corners_end + i] * self.task_scales[i]

    def observe(self, task: Task) -> NDArray[np.float32]:
        """The observation of ``task`` (:func:`observe`)."""
        return observe(task, self.max_corners)


def corners_of(geometry: PathGeometry, n_corners: int) -> list[CornerGeometry | None]:
    """Per interior waypoint (``n_corners`` of them), the arc of a :class:`~mk3s_gym.planner.PathGeometry`
    (None where collinear): its :func:`~mk3s_gym.planner.polyline_corners`, for :func:`observe`."""
    out: list[CornerGeometry | None] = [None] * n_corners
    for g in geometry.corners:
        out[g.index - 1] = g
    return out


def observe(
    task: Task, max_corners: int = K_MAX, corners: Sequence[CornerGeometry | None] | None = None
) -> NDArray[np.float32]:
    """The observation of a task (float32): ``max_corners`` blocks of CORNER_FEATURES, then TASK_FEATURES.

    A collinear interior waypoint (no arc) is a corner with beta = pi and radius 0.  ``corners``:
    the task's :func:`~mk3s_gym.planner.polyline_corners` (errata rule) when at hand, e.g. from its
    geometry (:func:`corners_of`); derived when None.
    """
    wp = task.waypoints
    n = len(wp) - 2
    if n > max_corners:
        raise ValueError(f"the task has {n} corners; this env takes at most max_corners = {max_corners}")
    if corners is None:  # no geometry yet: the planner's errors for repeated or unreachable points first
        check_polyline(wp, task.arm)
        corners = polyline_corners(wp, task.tolerance, task.tolerance_margin)
    block = np.zeros((max_corners, len(CORNER_FEATURES)))
    q = ik(wp[1:-1], task.arm) if n else np.zeros((0, 3))
    legs = np.diff(wp, axis=0)
    # Each leg's norm as np.linalg.norm takes it (the dot product, then its square root).
    length = np.array([math.sqrt(v.dot(v)) for v in legs])
    unit = legs / length[:, None]
    for i, g in enumerate(corners):
        block[i, 0] = math.pi if g is None else g.beta
        block[i, 1] = 0.0 if g is None else min(g.radius, RADIUS_CAP_M)
    block[:n, 2] = length[:-1]
    block[:n, 3] = length[1:]
    block[:n, 4:7] = q
    block[:n, 7:10] = unit[:-1]
    block[:n, 10:13] = unit[1:]
    block[:n, 13] = 1.0
    block /= np.asarray(CORNER_SCALES)
    glob = _task_features(task, n / max_corners)
    bad = _first_unobservable(glob)
    if bad is not None:
        i = TASK_FEATURES.index(bad.feature)
        raise ValueError(
            f"task feature {bad.feature} = {float(glob[i] * TASK_SCALES[i])!r} is outside the observation range "
            f"(|value| <= {bad.limit:g})"
        )
    return np.concatenate([block.ravel(), glob]).astype(np.float32)


def _task_features(task: Task, corner_fraction: float) -> NDArray[np.float64]:
    """The scaled task features (TASK_FEATURES' order)."""
    a, kp, kv = task.servo.accel_limit, task.servo.kp, task.servo.kv
    glob = np.array([task.rated_velocity, *a, task.tolerance, *kp, *kv, task.servo.ts, corner_fraction])
    return glob / np.asarray(TASK_SCALES)


#: The task file's key of each task feature but the corner fraction (``kp[0]``: joint 1's).
TASK_FEATURE_KEYS = (
    "rated_velocity", "max_joint_acceleration[0]", "max_joint_acceleration[1]", "max_joint_acceleration[2]",
    "tolerance", "servo.kp[0]", "servo.kp[1]", "servo.kp[2]", "servo.kv[0]", "servo.kv[1]", "servo.kv[2]",
    "sample_time",
)  # fmt: skip
#: The unit of each of TASK_FEATURE_KEYS.
TASK_FEATURE_UNITS = ("m/s", "rad/s^2", "rad/s^2", "rad/s^2", "m", "1/s", "1/s", "1/s", "1/s", "1/s", "1/s", "s")


@dataclass(frozen=True)
class UnobservableFeature:
    """A task feature beyond the observation range (:func:`unobservable_feature`).

    Attributes
    ----------
    feature : str
        Its name in TASK_FEATURES (SI units in the name).
    key : str
        The task file's key it comes from (TASK_FEATURE_KEYS).
    value : float
        The task's value (in ``unit``).
    limit : float
        The largest value observed, ``OBS_LIMIT`` times the feature's scale (in ``unit``).
    unit : str
        The SI unit of ``value`` and ``limit``.
    """

    feature: str
    key: str
    value: float
    limit: float
    unit: str


def unobservable_feature(task: Task) -> UnobservableFeature | None:
    """The first task feature an observation cannot hold (scaled beyond ``OBS_LIMIT``), or None.

    Only the task features can be: the corner features are bounded by the planner's own checks."""
    return _first_unobservable(_task_features(task, 0.0))


def _first_unobservable(glob: NDArray[np.float64]) -> UnobservableFeature | None:
    """:func:`unobservable_feature` of the scaled task features ``glob``."""
    big = np.flatnonzero(np.abs(glob) > OBS_LIMIT)
    if not big.size:
        return None
    i = int(big[0])
    return UnobservableFeature(TASK_FEATURES[i], TASK_FEATURE_KEYS[i], float(glob[i] * TASK_SCALES[i]),
                               OBS_LIMIT * TASK_SCALES[i], TASK_FEATURE_UNITS[i])  # fmt: skip
