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
comes from ``configs/experiment.yaml`` and ``configs/robot.yaml``.  Unknown
keys, wrong types, NaN and non-positive limits raise :class:`ConfigError`
with a one-line message.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from .arm import ArmParams
from .compensator import Poles
from .headroom import Headroom, fixed_headroom, physics_headroom
from .planner import PlannerInput, check_polyline, path_points, polyline_corners
from .servo import ServoParams

FloatArray = NDArray[np.float64]


class ConfigError(ValueError):
    """A task file or config is invalid; the message is one line."""


def config_text(name: str) -> str:
    """Text of a built-in config (``robot.yaml`` or ``experiment.yaml``)."""
    return resources.files("mk3s_gym.configs").joinpath(name).read_text(encoding="utf-8")


def _load_yaml(text: str, where: str) -> dict[str, Any]:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        at = f" at line {line + 1}" if line is not None else ""
        raise ConfigError(f"{where}: not valid YAML{at}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: the top level must be a mapping of keys, got {type(data).__name__}")
    return data


def _number(v: Any, key: str, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        # PyYAML reads 1e-3 (no dot) as a string: say so when the string is such a number.
        looks_numeric = isinstance(v, str) and re.fullmatch(r"[-+]?\d+(\.\d*)?[eE][-+]?\d+", v.strip())
        hint = " (write floats as 1.0e-3: YAML reads 1e-3 as a string)" if looks_numeric else ""
        raise ConfigError(f"{where}: {key} = {v!r} must be a number{hint}")
    f = float(v)
    if not math.isfinite(f):
        raise ConfigError(f"{where}: {key} = {v!r} must be finite")
    return f


def _positive(v: Any, key: str, where: str, unit: str) -> float:
    f = _number(v, key, where)
    if f <= 0.0:
        raise ConfigError(f"{where}: {key} = {v!r} {unit} must be positive")
    return f


def _per(v: Any, n: int, key: str, where: str, unit: str, what: str) -> tuple[float, ...]:
    """One positive number, or a list of n positive numbers."""
    if isinstance(v, list):
        if len(v) != n:
            raise ConfigError(f"{where}: {key} has {len(v)} values; give one number or {n} (one per {what})")
        return tuple(_positive(x, f"{key}[{i}]", where, unit) for i, x in enumerate(v))
    return (_positive(v, key, where, unit),) * n


def _check_keys(data: Mapping[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; valid keys: {', '.join(sorted(allowed))}")


def _mapping(v: Any, key: str, where: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ConfigError(f"{where}: {key} must be a mapping, got {v!r}")
    return v


@dataclass(frozen=True)
class Task:
    """One trajectory task: path, limits, servo and compensator settings.

    Attributes
    ----------
    waypoints : ndarray, shape (n, 3)
        Objective polyline (m).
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
        Speed (m/s) of the conventional baseline.
    corner_velocity_given : bool
        False when the task file gave no ``corner_velocity`` (``corner_velocity``
        then holds the defaults' placeholder; ``mk3s simulate`` uses each
        corner's analytical v_t instead).
    """

    waypoints: FloatArray
    rated_velocity: float
    corner_velocity: tuple[float, ...]
    tolerance: float
    servo: ServoParams = field(default_factory=ServoParams)
    poles: Poles = field(default_factory=Poles)
    arm: ArmParams = field(default_factory=ArmParams)
    tolerance_margin: float = 0.2
    accel_margin: float | None = None
    velocity_margin: float | None = None
    conventional_velocity: float = 0.05
    corner_velocity_given: bool = True

    @functools.cached_property
    def headroom(self) -> Headroom:
        """The planning limits and where they come from (computed once per task)."""
        if self.accel_margin is not None and self.velocity_margin is not None:
            return fixed_headroom(self.servo.accel_limit, self.accel_margin)
        check_polyline(self.waypoints, self.arm)  # repeated or unreachable waypoints: the planner's own errors
        pts, tan = path_points(self.waypoints, polyline_corners(self.waypoints, self.tolerance, self.tolerance_margin))
        return physics_headroom(
            self.servo.accel_limit, self.servo.kp, self.servo.kv, self.servo.ts, self.poles,
            pts, tan, self.arm, self.rated_velocity, self.accel_margin,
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


TASK_KEYS = {
    "waypoints", "rated_velocity", "corner_velocity", "max_joint_acceleration", "tolerance",
    "servo", "poles", "sample_time", "robot", "tolerance_margin", "accel_margin", "velocity_margin",
    "conventional_velocity",
}  # fmt: skip


def _robot_defaults() -> dict[str, Any]:
    data = _load_yaml(config_text("robot.yaml"), "configs/robot.yaml")
    _check_keys(data, {"links", "max_joint_acceleration", "servo", "sample_time"}, "configs/robot.yaml")
    return data


def parse_task(
    data: Mapping[str, Any],
    where: str,
    allowed: set[str] = TASK_KEYS,
    defaults: Mapping[str, Any] | None = None,
) -> Task:
    """Validate a task mapping (a parsed task file) and fill in the defaults.

    ``defaults`` (default: ``configs/experiment.yaml``) supplies missing
    top-level keys; ``configs/robot.yaml`` supplies the arm and servo.
    """
    _check_keys(data, allowed, where)
    robot = _robot_defaults()
    if defaults is None:
        defaults = _load_yaml(config_text("experiment.yaml"), "configs/experiment.yaml")
    # The path itself never defaults: a task file without waypoints is an error.
    merged: dict[str, Any] = {**{k: v for k, v in defaults.items() if k != "waypoints"}, **data}

    wp_raw = merged.get("waypoints")
    if wp_raw is None:
        raise ConfigError(f"{where}: waypoints is required: a list of [x, y, z] points in m")
    if not isinstance(wp_raw, list) or len(wp_raw) < 2 or not all(isinstance(w, list) and len(w) == 3 for w in wp_raw):
        raise ConfigError(f"{where}: waypoints must be a list of at least 2 [x, y, z] points (m)")
    wp = np.array(
        [[_number(x, f"waypoints[{i}][{k}]", where) for k, x in enumerate(w)] for i, w in enumerate(wp_raw)]
    )
    n_corners = len(wp) - 2

    rated = _positive(merged.get("rated_velocity", 0.15), "rated_velocity", where, "m/s")
    vt = _per(merged.get("corner_velocity", 0.02), n_corners, "corner_velocity", where, "m/s", "interior waypoint")
    for i, v in enumerate(vt):
        if v > rated:
            raise ConfigError(f"{where}: corner_velocity[{i}] = {v!r} m/s exceeds rated_velocity = {rated!r} m/s")
    amax = _per(
        merged.get("max_joint_acceleration", robot["max_joint_acceleration"]),
        3, "max_joint_acceleration", where, "rad/s^2", "joint",
    )  # fmt: skip
    tol = _positive(merged.get("tolerance", 1.0e-3), "tolerance", where, "m")
    ts = _positive(merged.get("sample_time", robot["sample_time"]), "sample_time", where, "s")

    servo_raw = _mapping(merged.get("servo", {}), "servo", where)
    _check_keys(servo_raw, {"kp", "kv"}, f"{where}: servo")
    kp = _per(servo_raw.get("kp", robot["servo"]["kp"]), 3, "servo.kp", where, "1/s", "joint")
    kv = _per(servo_raw.get("kv", robot["servo"]["kv"]), 3, "servo.kv", where, "1/s", "joint")

    poles_raw = _mapping(merged.get("poles", {}), "poles", where)
    _check_keys(poles_raw, {"mu1", "mu2", "gamma"}, f"{where}: poles")
    pole_defaults = (("mu1", -60.0), ("mu2", -60.0), ("gamma", -200.0))
    pv = {k: _number(poles_raw.get(k, d), f"poles.{k}", where) for k, d in pole_defaults}
    for k, v in pv.items():
        if v >= 0.0:
            raise ConfigError(f"{where}: poles.{k} = {v!r} 1/s must be negative (a stable real pole)")

    robot_raw = _mapping(merged.get("robot", {}), "robot", where)
    _check_keys(robot_raw, {"links"}, f"{where}: robot")
    links = _per(robot_raw.get("links", robot["links"]), 3, "robot.links", where, "m", "link")

    margins: dict[str, float | None] = {}
    for key, default in (("tolerance_margin", 0.2), ("accel_margin", "auto"), ("velocity_margin", "auto")):
        raw = merged.get(key, default)
        auto_ok = key != "tolerance_margin"
        if auto_ok and raw == "auto":
            margins[key] = None  # from the servo's physics (mk3s_gym.headroom)
            continue
        try:
            m = _number(raw, key, where)
        except ConfigError:
            if not auto_ok:
                raise
            raise ConfigError(f"{where}: {key} = {raw!r} must be 'auto' or a number in [0, 1)") from None
        if not 0.0 <= m < 1.0:
            raise ConfigError(f"{where}: {key} = {m!r} must lie in [0, 1)")
        margins[key] = m
    vplan = rated * (1.0 - float(margins["velocity_margin"] or 0.0))  # 'auto': checked by the planner
    for i, v in enumerate(vt):
        if v > vplan:
            raise ConfigError(
                f"{where}: corner_velocity[{i}] = {v!r} m/s exceeds the planned rated velocity "
                f"{vplan:.6g} m/s (rated_velocity * (1 - velocity_margin))"
            )
    conv = _positive(merged.get("conventional_velocity", 0.05), "conventional_velocity", where, "m/s")
    return Task(
        waypoints=wp,
        rated_velocity=rated,
        corner_velocity=vt,
        tolerance=tol,
        servo=ServoParams(kp=kp, kv=kv, accel_limit=amax, ts=ts),  # type: ignore[arg-type]
        poles=Poles(**pv),
        arm=ArmParams(links=links),  # type: ignore[arg-type]
        conventional_velocity=conv,
        corner_velocity_given="corner_velocity" in data,
        **margins,  # type: ignore[arg-type]
    )


def load_task(path: str | Path) -> Task:
    """Load and validate a user task file (YAML)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the task file ({exc.strerror})") from None
    return parse_task(_load_yaml(text, str(p)), str(p))


def experiment_task() -> Task:
    """The chapter's experiment (``configs/experiment.yaml``)."""
    data = _load_yaml(config_text("experiment.yaml"), "configs/experiment.yaml")
    return parse_task(data, "configs/experiment.yaml", defaults={})
