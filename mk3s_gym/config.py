"""Task files and configs: strict YAML loading into frozen dataclasses.

A task file holds ``waypoints`` (m) and, optionally, ``rated_velocity``
(m/s), ``corner_velocity`` (m/s, one number or one per interior waypoint),
``max_joint_acceleration`` (rad/s^2, one number or one per joint),
``tolerance`` (m), ``servo: {kp, kv}`` (1/s), ``poles: {mu1, mu2, gamma}``
(1/s), ``sample_time`` (s), ``robot: {links}`` (m) and ``tolerance_margin``
(fraction of the tolerance kept for the servo's error), ``accel_margin`` and
``velocity_margin`` (fractions of the joint limits and of v_r the planner
leaves for the servo) and ``conventional_velocity`` (m/s, the baseline's
speed).  What is missing
comes from ``configs/experiment.yaml`` and ``configs/robot.yaml``
(:mod:`mk3s_gym.defaults`, parsed once per process; no default lives in the
code).  Unknown keys, wrong types, NaN and non-positive limits raise
:class:`ConfigError` with a one-line message.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .arm import ArmParams
from .compensator import Poles
from .defaults import (
    EXPERIMENT_YAML,
    TASK_KEYS,
    ConfigError,
    config_text,
    margin,
    packaged,
    parsed_file,
    shared_task_file_defaults,
    task_file_defaults,
)
from .defaults import check_keys as _check_keys
from .defaults import load_yaml as _load_yaml
from .defaults import mapping as _mapping
from .defaults import number as _number
from .defaults import per as _per
from .defaults import positive as _positive
from .headroom import Headroom, fixed_headroom, physics_headroom
from .planner import PathGeometry, PlannerInput, check_polyline, path_geometry, path_points, polyline_corners
from .servo import ServoParams

FloatArray = NDArray[np.float64]


__all__ = [
    "TASK_KEYS", "ConfigError", "Task", "config_text", "experiment_task", "load_task", "parse_task",
    "task_file_defaults",
]  # fmt: skip


@dataclass(frozen=True)
class Task:
    """One trajectory task: path, limits, servo and compensator settings.

    Attributes
    ----------
    waypoints : ndarray, shape (n, 3)
        Objective polyline (m).  Read-only in every task :func:`parse_task` makes
        (so :func:`experiment_task`'s shared task cannot be changed).
    rated_velocity : float
        v_r (m/s).
    corner_velocity : tuple of float
        v_t (m/s) per interior waypoint.
    tolerance : float
        rho (m).
    servo : ServoParams
        Gains (1/s), joint acceleration limits (rad/s^2) and sample time (s).
    poles : Poles
        Compensator poles (1/s).
    arm : ArmParams
    tolerance_margin : float
        Fraction of rho kept free for the servo's own error (arcs use
        ``rho (1 - tolerance_margin)``).
    accel_margin : float or None
        None (the default, ``accel_margin: auto`` in a task file): the planning
        limits follow from the servo's physics (:func:`~mk3s_gym.headroom.physics_headroom`:
        the compensator's transient gain and the ripple of the held taught data).
        A number: a fixed fraction of each joint limit left free; the planner then
        uses ``a (1 - accel_margin)``.
    velocity_margin : float or None
        Fraction of v_r left free for the servo's speed overshoot at the end of a
        forward piece; the planner uses ``v_r (1 - velocity_margin)``.  None (the
        default, ``velocity_margin: auto``): derived from the servo's physics with
        the planning limits (:func:`~mk3s_gym.headroom.physics_headroom`).
    conventional_velocity : float
        Speed (m/s) of the conventional baseline, at most v_r (from a task file
        without one: the defaults', or v_r where that is slower).
    corner_velocity_given : bool
        False when the task file gave no ``corner_velocity`` (``corner_velocity``
        then holds the defaults' placeholder, or half of v_plan where that is
        faster than v_plan; ``mk3s simulate`` uses each corner's analytical v_t
        instead).
    trade_acceleration : bool
        Where the planning limits are derived, plan a strong arm with less acceleration when that
        runs the path faster (:func:`~mk3s_gym.headroom.physics_headroom`'s ``trade``).  True for
        task files; the environments' tasks keep the rule they shipped with (False).  Not a task
        file key.
    """

    waypoints: FloatArray
    rated_velocity: float
    corner_velocity: tuple[float, ...]
    tolerance: float
    servo: ServoParams = field(default_factory=ServoParams)
    poles: Poles = field(default_factory=Poles)
    arm: ArmParams = field(default_factory=ArmParams)
    # Defaults: configs/experiment.yaml (mk3s_gym.defaults), so each number lives in one place.
    tolerance_margin: float = field(default_factory=lambda: packaged().tolerance_margin)
    accel_margin: float | None = field(default_factory=lambda: packaged().accel_margin)
    velocity_margin: float | None = field(default_factory=lambda: packaged().velocity_margin)
    conventional_velocity: float = field(default_factory=lambda: packaged().conventional_velocity)
    corner_velocity_given: bool = True
    trade_acceleration: bool = True

    def __eq__(self, other: object) -> bool:
        # The generated __eq__ compares the waypoint arrays with ==, whose truth is ambiguous.
        if not isinstance(other, Task):
            return NotImplemented
        if self is other:
            return True
        mine, theirs = self.__dict__, other.__dict__
        names = [f.name for f in dataclasses.fields(self)]
        return bool(np.array_equal(self.waypoints, other.waypoints)) and all(
            mine[n] == theirs[n] for n in names if n != "waypoints"
        )

    @functools.cached_property
    def geometry(self) -> PathGeometry:
        """The planner's speed-independent geometry of this task (:func:`~mk3s_gym.planner.path_geometry`
        of :meth:`planner_input`), computed once per task; raises ValueError as the planner does."""
        return path_geometry(self.planner_input())

    @functools.cached_property
    def headroom(self) -> Headroom:
        """The planning limits and where they come from (computed once per task)."""
        if self.accel_margin is not None and self.velocity_margin is not None:
            return fixed_headroom(self.servo.accel_limit, self.accel_margin)
        check_polyline(self.waypoints, self.arm)  # repeated or unreachable waypoints: the planner's own errors
        pts, tan = path_points(self.waypoints, polyline_corners(self.waypoints, self.tolerance, self.tolerance_margin))
        return physics_headroom(
            self.servo.accel_limit, self.servo.kp, self.servo.kv, self.servo.ts, self.poles,
            pts, tan, self.arm, self.rated_velocity, self.accel_margin, trade=self.trade_acceleration,
            path_length=float(np.sum(np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1))),
            lines=len(self.waypoints) - 1,
        )  # fmt: skip

    @property
    def planning_accel_limit(self) -> tuple[float, float, float]:
        """Joint acceleration limits the planner uses (rad/s^2)."""
        return self.headroom.accel_limit

    @property
    def planning_rated_velocity(self) -> float:
        """Rated velocity the planner uses (m/s)."""
        vm = self.velocity_margin if self.velocity_margin is not None else self.headroom.velocity_margin
        return self.rated_velocity * (1.0 - float(vm or 0.0))

    def planner_input(self, corner_velocity: tuple[float, ...] | None = None, **kw: Any) -> PlannerInput:
        """The planner's input for this task, optionally with other corner velocities (m/s)."""
        if corner_velocity is None and not kw:
            return self._own_planner_input
        return self._make_planner_input(corner_velocity, **kw)

    @functools.cached_property
    def _own_planner_input(self) -> PlannerInput:
        # Frozen, so one per task serves every caller (the geometry, the acceptance, the packing).
        return self._make_planner_input(None)

    def _make_planner_input(self, corner_velocity: tuple[float, ...] | None, **kw: Any) -> PlannerInput:
        return PlannerInput(
            waypoints=self.waypoints,
            rated_velocity=self.planning_rated_velocity,
            corner_velocity=self.corner_velocity if corner_velocity is None else corner_velocity,
            accel_limit=self.planning_accel_limit,
            tolerance=self.tolerance,
            ts=self.servo.ts,
            arm=self.arm,
            tolerance_margin=self.tolerance_margin,
            **kw,
        )

    def to_dict(self) -> dict[str, Any]:
        """The resolved task as plain data (the schema of a task file)."""
        return {
            "waypoints": self.waypoints.tolist(),
            "rated_velocity": self.rated_velocity,
            "corner_velocity": list(self.corner_velocity),
            "max_joint_acceleration": list(self.servo.accel_limit),
            "tolerance": self.tolerance,
            "servo": {"kp": list(self.servo.kp), "kv": list(self.servo.kv)},
            "poles": {"mu1": self.poles.mu1, "mu2": self.poles.mu2, "gamma": self.poles.gamma},
            "sample_time": self.servo.ts,
            "robot": {"links": list(self.arm.links)},
            "tolerance_margin": self.tolerance_margin,
            "accel_margin": "auto" if self.accel_margin is None else self.accel_margin,
            "velocity_margin": "auto" if self.velocity_margin is None else self.velocity_margin,
            "conventional_velocity": self.conventional_velocity,
        }


#: Upper bounds (SI units) on a task file's physical values: far beyond any arm of this size, and
#: far below the magnitudes at which the derived limits overflow, so a wild value is named rather
#: than turning into an overflow or a NaN deep in the planning.
TASK_MAXIMA: dict[str, tuple[float, str]] = {
    "rated_velocity": (1.0e3, "m/s"),
    "max_joint_acceleration": (1.0e6, "rad/s^2"),
    "tolerance": (0.1, "m"),
    "sample_time": (1.0, "s"),
    "servo.kp": (1.0e6, "1/s"),
    "servo.kv": (1.0e6, "1/s"),
    "robot.links": (100.0, "m"),
    "conventional_velocity": (1.0e3, "m/s"),
}
#: Lower bounds (SI units) where positive is not enough: a servo gain of 1e-9 1/s is no servo (its
#: loop would take years to settle, and the compensator's taught data grows to ~1e17 rad).
TASK_MINIMA: dict[str, tuple[float, str]] = {
    "servo.kp": (1.0e-2, "1/s"),
    "servo.kv": (1.0e-2, "1/s"),
}
#: The magnitudes (1/s) a compensator pole may have.
POLE_MAGNITUDE_RANGE = (1.0e-6, 1.0e9)


def _check_maxima(values: Mapping[str, float | tuple[float, ...]], where: str) -> None:
    """Each value within :data:`TASK_MAXIMA` (and :data:`TASK_MINIMA` where it has a bound)."""
    for key, v in values.items():
        top, unit = TASK_MAXIMA[key]
        low = TASK_MINIMA.get(key)
        for i, x in enumerate(v if isinstance(v, tuple) else (v,)):
            name = f"{key}[{i}]" if isinstance(v, tuple) else key
            if x > top:
                raise ConfigError(f"{where}: {name} = {x!r} {unit} is out of range; give at most {top:g} {unit}")
            if low is not None and x < low[0]:
                raise ConfigError(
                    f"{where}: {name} = {x!r} {unit} is out of range; give a value in [{low[0]:g}, {top:g}] {unit}"
                )


def parse_task(
    data: Mapping[str, Any],
    where: str,
    allowed: set[str] | frozenset[str] = TASK_KEYS,
    defaults: Mapping[str, Any] | None = None,
) -> Task:
    """Validate a task mapping (a parsed task file) and fill in the defaults.

    Parameters
    ----------
    data : mapping
        The task file's keys (see the module docstring; lengths in m, times in s).
    where : str
        Names the source in error messages (a path, or e.g. ``"inline"``).
    allowed : set of str
        The keys ``data`` may hold.
    defaults : mapping, optional
        Top-level keys that override the packaged defaults where ``data`` has none
        (a nested mapping replaces the packaged one whole; its missing keys then come
        from the packaged defaults).  The packaged defaults
        (:func:`~mk3s_gym.defaults.task_file_defaults`: ``configs/experiment.yaml``
        over ``configs/robot.yaml``) supply every other key.

    Returns
    -------
    Task
        Its ``waypoints`` array is read-only.

    Raises
    ------
    ConfigError
        On an unknown key, a wrong type or a value out of range (one line, naming ``where``).
    """
    _check_keys(data, allowed, where)
    base = shared_task_file_defaults()  # shared and parsed once: read here, never written
    # The path itself never defaults: a task file without waypoints is an error.
    merged: dict[str, Any] = {**base, **{k: v for k, v in (defaults or {}).items() if k != "waypoints"}, **data}

    wp_raw = merged.get("waypoints")
    if wp_raw is None:
        raise ConfigError(f"{where}: waypoints is required: a list of [x, y, z] points in m")
    if not isinstance(wp_raw, list) or len(wp_raw) < 2 or not all(isinstance(w, list) and len(w) == 3 for w in wp_raw):
        raise ConfigError(f"{where}: waypoints must be a list of at least 2 [x, y, z] points (m)")
    wp = np.array(
        [[_number(x, f"waypoints[{i}][{k}]", where) for k, x in enumerate(w)] for i, w in enumerate(wp_raw)]
    )
    wp.flags.writeable = False  # a Task is frozen; experiment_task() shares its array with every caller
    n_corners = len(wp) - 2

    rated = _positive(merged["rated_velocity"], "rated_velocity", where, "m/s")
    vt = _per(merged["corner_velocity"], n_corners, "corner_velocity", where, "m/s", "interior waypoint")
    given = "corner_velocity" in data
    for i, v in enumerate(vt if given else ()):
        if v > rated:
            raise ConfigError(f"{where}: corner_velocity[{i}] = {v!r} m/s exceeds rated_velocity = {rated!r} m/s")
    amax = _per(merged["max_joint_acceleration"], 3, "max_joint_acceleration", where, "rad/s^2", "joint")
    tol = _positive(merged["tolerance"], "tolerance", where, "m")
    ts = _positive(merged["sample_time"], "sample_time", where, "s")

    # A nested mapping in data replaces the default one whole; its missing keys come from the base.
    servo_raw = _mapping(merged["servo"], "servo", where)
    _check_keys(servo_raw, {"kp", "kv"}, f"{where}: servo")
    kp = _per(servo_raw.get("kp", base["servo"]["kp"]), 3, "servo.kp", where, "1/s", "joint")
    kv = _per(servo_raw.get("kv", base["servo"]["kv"]), 3, "servo.kv", where, "1/s", "joint")

    poles_raw = _mapping(merged["poles"], "poles", where)
    _check_keys(poles_raw, {"mu1", "mu2", "gamma"}, f"{where}: poles")
    pv = {k: _number(poles_raw.get(k, base["poles"][k]), f"poles.{k}", where) for k in ("mu1", "mu2", "gamma")}
    lo, hi = POLE_MAGNITUDE_RANGE
    for k, v in pv.items():
        if v >= 0.0:
            raise ConfigError(f"{where}: poles.{k} = {v!r} 1/s must be negative (a stable real pole)")
        if not lo <= -v <= hi:
            raise ConfigError(f"{where}: poles.{k} = {v!r} 1/s is out of range; give a value in [{-hi:g}, {-lo:g}] 1/s")

    robot_raw = _mapping(merged["robot"], "robot", where)
    _check_keys(robot_raw, {"links"}, f"{where}: robot")
    links = _per(robot_raw.get("links", base["robot"]["links"]), 3, "robot.links", where, "m", "link")
    _check_maxima({"rated_velocity": rated, "max_joint_acceleration": amax, "tolerance": tol, "sample_time": ts,
                   "servo.kp": kp, "servo.kv": kv, "robot.links": links}, where)  # fmt: skip

    # 'auto' (None): from the servo's physics (mk3s_gym.headroom).
    margins: dict[str, float | None] = {
        key: margin(merged[key], key, where, auto_ok=key != "tolerance_margin")
        for key in ("tolerance_margin", "accel_margin", "velocity_margin")
    }
    vplan = rated * (1.0 - float(margins["velocity_margin"] or 0.0))  # 'auto': checked by the planner
    if not given:  # the defaults' placeholder, not the user's value: where it is too fast, half of v_plan
        vt = tuple(v if v <= vplan else 0.5 * vplan for v in vt)
    for i, v in enumerate(vt):
        if v > vplan:
            raise ConfigError(
                f"{where}: corner_velocity[{i}] = {v!r} m/s exceeds the planned rated velocity "
                f"{vplan:.6g} m/s (rated_velocity * (1 - velocity_margin))"
            )
    conv = _positive(merged["conventional_velocity"], "conventional_velocity", where, "m/s")
    _check_maxima({"conventional_velocity": conv}, where)
    if "conventional_velocity" not in data:
        conv = min(conv, rated)  # the defaults' 0.05 m/s is not the user's: the baseline runs at most at v_r
    elif conv > rated:
        raise ConfigError(
            f"{where}: conventional_velocity = {conv!r} m/s exceeds rated_velocity = {rated!r} m/s; "
            "the baseline runs at most at v_r"
        )
    task = Task(
        waypoints=wp,
        rated_velocity=rated,
        corner_velocity=vt,
        tolerance=tol,
        servo=ServoParams(kp=kp, kv=kv, accel_limit=amax, ts=ts),  # type: ignore[arg-type]
        poles=Poles(**pv),
        arm=ArmParams(links=links),  # type: ignore[arg-type]
        conventional_velocity=conv,
        corner_velocity_given=given,
        **margins,  # type: ignore[arg-type]
    )
    return task if given or margins["velocity_margin"] is not None else _placeholder_within_plan(task)


def _placeholder_within_plan(task: Task) -> Task:
    """``task`` with each placeholder corner speed above its planned rated velocity (``velocity_margin:
    auto``, known only from the servo's physics) lowered to half of it, as parse_task does for a fixed
    margin: the file gave no speeds, so none of the defaults' may stop a tuner from running."""
    try:
        vplan = task.planning_rated_velocity
    except ValueError:  # a path the planner rejects: its own error comes where it always did
        return task
    if all(v <= vplan for v in task.corner_velocity):
        return task
    lowered = tuple(v if v <= vplan else 0.5 * vplan for v in task.corner_velocity)
    return dataclasses.replace(task, corner_velocity=lowered)


def load_task(path: str | Path) -> Task:
    """Load and validate a user task file (YAML)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the task file ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not a UTF-8 text file (byte {exc.start}); give a YAML task file") from None
    return parse_task(_load_yaml(text, str(p)), str(p))


@functools.lru_cache(maxsize=1)
def experiment_task() -> Task:
    """The chapter's experiment (``configs/experiment.yaml``), parsed once per process.

    Returns
    -------
    Task
        One shared instance (the RandomPath env asks for it on every reset).  It cannot
        be changed: a Task is frozen, its tuples and parameter dataclasses are immutable
        and its ``waypoints`` array is read-only; ``dataclasses.replace`` gives a variant.
    """
    return parse_task(parsed_file(EXPERIMENT_YAML), f"configs/{EXPERIMENT_YAML}")
