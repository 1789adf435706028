"""The package's defaults: ``configs/robot.yaml`` and ``configs/experiment.yaml``, read once.

Every default number lives in those two files and nowhere in the code:
:class:`~mk3s_gym.servo.ServoParams`, :class:`~mk3s_gym.arm.ArmParams`,
:class:`~mk3s_gym.compensator.Poles` and :class:`~mk3s_gym.config.Task` take
their field defaults from :func:`packaged`, and
:func:`~mk3s_gym.config.parse_task` fills a task file's missing keys from
:func:`task_file_defaults`.

``robot.yaml`` holds the arm and its servo (``links``, ``max_joint_acceleration``,
``servo: {kp, kv}``, ``sample_time``); ``experiment.yaml`` is the chapter's task
(§4.1) and holds every other task-file key.  ``experiment.yaml`` is a task file,
so it may also set a robot key; it then wins over ``robot.yaml``, for task files
and for the dataclass defaults alike.  Each file is parsed once per process
(:func:`functools.lru_cache`); a missing key, an unknown key or a bad value in a
packaged file raises :class:`ConfigError` naming the file and the key.

This module imports nothing from the rest of the package, so that any module
can import it.
"""

from __future__ import annotations

import copy
import functools
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from typing import Any

import yaml

__all__ = [
    "EXPERIMENT_YAML", "ROBOT_YAML", "TASK_KEYS", "ConfigError", "Defaults", "config_text", "load_yaml",
    "packaged", "task_file_defaults",
]  # fmt: skip

Triple = tuple[float, float, float]

#: File names inside the ``mk3s_gym.configs`` package (the repository's ``configs/``).
ROBOT_YAML = "robot.yaml"
EXPERIMENT_YAML = "experiment.yaml"

#: The keys of a task file (and of ``experiment.yaml``).
TASK_KEYS = frozenset({
    "waypoints", "rated_velocity", "corner_velocity", "max_joint_acceleration", "tolerance",
    "servo", "poles", "sample_time", "robot", "tolerance_margin", "accel_margin", "velocity_margin",
    "conventional_velocity",
})  # fmt: skip

# Keys each packaged file must give (nested keys dotted).  The robot keys are not required
# in experiment.yaml: robot.yaml supplies them.
_ROBOT_REQUIRED: tuple[str, ...] = ("links", "max_joint_acceleration", "servo.kp", "servo.kv", "sample_time")
_EXPERIMENT_REQUIRED: tuple[str, ...] = (
    "waypoints", "rated_velocity", "corner_velocity", "tolerance", "poles.mu1", "poles.mu2", "poles.gamma",
    "tolerance_margin", "accel_margin", "velocity_margin", "conventional_velocity",
)  # fmt: skip


class ConfigError(ValueError):
    """A task file or config is invalid; the message is one line."""


# --------------------------------------------------------------------------- shared validators
# config.py validates task files with these too, so a packaged file and a user's file get the
# same one-line messages.


def config_text(name: str) -> str:
    """Text of a built-in config: ``robot.yaml``, ``experiment.yaml``, or the training hyperparameters
    (rl-baselines3-zoo's ``ppo.yml``, ``sac.yml``, ``td3.yml`` and the project-only ``mk3s_train.yaml``)."""
    return resources.files("mk3s_gym.configs").joinpath(name).read_text(encoding="utf-8")


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml's SafeLoader, but a key given twice in one mapping is an error (PyYAML keeps the last)."""


class _KeyProblem(yaml.YAMLError):
    """A key a task file cannot have (a list or a mapping); ``str()`` is the message, line included."""


def _short(v: Any, limit: int = 60) -> str:
    text = repr(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _unique_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)  # as construct_mapping builds keys: whole
        if isinstance(key, (list, dict)):  # unhashable: `{[x, y, z], ...}` (braces for a list) makes these
            kind, hint = (
                ("list", "did you write {...} for a list? use [...]")
                if isinstance(key, list)
                else ("mapping", "a key is a plain name and a colon, as waypoints: [...]")
            )
            raise _KeyProblem(
                f"a key is a {kind} ({_short(key)}) at line {key_node.start_mark.line + 1}; "
                f"keys are names such as waypoints ({hint})"
            )
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"the key {key!r} is given twice", key_node.start_mark
            )
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)

_PLAIN_YAML = "write plain YAML (mappings, lists, numbers, strings), no tags"


def load_yaml(text: str, where: str) -> dict[str, Any]:
    """Parse YAML whose top level must be a mapping (an empty document is ``{}``); a key given
    twice in a mapping, a key that is a list or a mapping, a tag SafeLoader does not know and
    nesting too deep to parse are errors (:class:`ConfigError`, one line)."""
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506  (a SafeLoader)
    except _KeyProblem as exc:
        raise ConfigError(f"{where}: {exc}") from None
    except yaml.constructor.ConstructorError as exc:
        line = getattr(exc.problem_mark, "line", None)
        at = f" at line {line + 1}" if line is not None else ""
        problem = str(exc.problem)
        tag = re.search(r"constructor for the tag '([^']*)'", problem)
        if tag:  # e.g. !!python/object/apply: only SafeLoader's plain types are read
            name = tag.group(1).replace("tag:yaml.org,2002:", "!!")
            raise ConfigError(f"{where}: the tag {name}{at} is not allowed; {_PLAIN_YAML}") from None
        if "given twice" in problem:
            raise ConfigError(f"{where}: {problem}{at}; give each key once") from None
        # The others come from explicit tags (!!str [1], !!omap, !!set) or merge keys (<<).
        raise ConfigError(f"{where}: {problem}{at}; {_PLAIN_YAML}") from None
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        at = f" at line {line + 1}" if line is not None else ""
        raise ConfigError(f"{where}: not valid YAML{at}") from None
    except RecursionError:  # PyYAML composes nested nodes recursively: thousands of [ exhaust the stack
        raise ConfigError(
            f"{where}: lists or mappings nested too deeply to read; a task file nests at most 3 levels "
            "(waypoints: [[x, y, z], ...])"
        ) from None
    except (ValueError, TypeError, AttributeError, OverflowError) as exc:
        # SafeLoader's constructors raise these bare on a tagged value they cannot convert
        # (!!int abc, !!timestamp x, !!map [1]): the text is at fault.
        why = f" ({_short(str(exc))})" if isinstance(exc, (ValueError, OverflowError)) else ""
        raise ConfigError(f"{where}: a tagged value cannot be read{why}; {_PLAIN_YAML}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: the top level must be a mapping of keys, got {type(data).__name__}")
    return data


def number(v: Any, key: str, where: str) -> float:
    """``v`` as a finite float (YAML's booleans are not numbers)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        # PyYAML reads 1e-3 (no dot) as a string: say so when the string is such a number.
        looks_numeric = isinstance(v, str) and re.fullmatch(r"[-+]?\d+(\.\d*)?[eE][-+]?\d+", v.strip())
        hint = (" (write exponents with a dot and a sign, as 1.0e-3 or 1.0e+6: YAML reads 1e-3 and 1.0e6 "
                "as strings)" if looks_numeric else "")  # fmt: skip
        raise ConfigError(f"{where}: {key} = {v!r} must be a number{hint}")
    try:
        f = float(v)
    except OverflowError:  # an integer past float's range; its digits would swamp the message
        digits = len(str(abs(v)))
        raise ConfigError(f"{where}: {key} = an integer of {digits} digits must be a finite number "
                          "(at most about 1.8e+308 in size)") from None  # fmt: skip
    if not math.isfinite(f):
        raise ConfigError(f"{where}: {key} = {v!r} must be finite")
    return f


def positive(v: Any, key: str, where: str, unit: str) -> float:
    """``v`` as a finite, positive float (``unit`` only names it in the message)."""
    f = number(v, key, where)
    if f <= 0.0:
        raise ConfigError(f"{where}: {key} = {v!r} {unit} must be positive")
    return f


def per(v: Any, n: int, key: str, where: str, unit: str, what: str) -> tuple[float, ...]:
    """One positive number, or a list of n positive numbers, as n floats."""
    if isinstance(v, list):
        if len(v) != n:
            raise ConfigError(f"{where}: {key} has {len(v)} values; give one number or {n} (one per {what})")
        return tuple(positive(x, f"{key}[{i}]", where, unit) for i, x in enumerate(v))
    return (positive(v, key, where, unit),) * n


def check_keys(data: Mapping[str, Any], allowed: set[str] | frozenset[str], where: str) -> None:
    """Reject the first unknown key (sorted), listing the valid ones."""
    # Names first, then other keys YAML allows (1, null, true), which do not sort with strings.
    unknown = sorted(set(data) - allowed, key=lambda k: (not isinstance(k, str), str(k)))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; valid keys: {', '.join(sorted(allowed))}")


def mapping(v: Any, key: str, where: str) -> dict[str, Any]:
    """``v`` if it is a mapping."""
    if not isinstance(v, dict):
        raise ConfigError(f"{where}: {key} must be a mapping, got {v!r}")
    return v


def margin(v: Any, key: str, where: str, auto_ok: bool) -> float | None:
    """A margin: a number in [0, 1), or ``'auto'`` (None: from the servo's physics) when ``auto_ok``."""
    if auto_ok and v == "auto":
        return None
    try:
        m = number(v, key, where)
    except ConfigError:
        if not auto_ok:
            raise
        raise ConfigError(f"{where}: {key} = {v!r} must be 'auto' or a number in [0, 1)") from None
    if not 0.0 <= m < 1.0:
        raise ConfigError(f"{where}: {key} = {m!r} must lie in [0, 1)")
    return m


# --------------------------------------------------------------------------- the packaged files


def _where(name: str) -> str:
    return f"configs/{name}"


@functools.cache
def parsed_file(name: str) -> dict[str, Any]:
    """The packaged file ``name`` (``ROBOT_YAML`` or ``EXPERIMENT_YAML``), parsed once and checked.

    Shared: read it, never change it (:func:`task_file_defaults` hands out copies).
    """
    where = _where(name)
    data = load_yaml(config_text(name), where)
    if name == ROBOT_YAML:
        check_keys(data, {"links", "max_joint_acceleration", "servo", "sample_time"}, where)
        required = _ROBOT_REQUIRED
    else:
        check_keys(data, TASK_KEYS, where)
        required = _EXPERIMENT_REQUIRED
    for sub in ("servo", "poles", "robot"):
        if sub in data:
            mapping(data[sub], sub, where)
    check_keys(data.get("servo", {}), {"kp", "kv"}, f"{where}: servo")
    check_keys(data.get("poles", {}), {"mu1", "mu2", "gamma"}, f"{where}: poles")
    check_keys(data.get("robot", {}), {"links"}, f"{where}: robot")
    for dotted in required:
        head, _, tail = dotted.partition(".")
        if head not in data or (tail and tail not in data[head]):
            raise ConfigError(f"{where}: missing key {dotted!r} (a packaged default; the package is broken)")
    return data


@functools.lru_cache(maxsize=1)
def shared_task_file_defaults() -> dict[str, Any]:
    """:func:`task_file_defaults` itself, shared: read it, never change it (the loader's hot path)."""
    # robot.yaml in the task-file schema, overlaid key by key with experiment.yaml (its path aside).
    robot, exp = parsed_file(ROBOT_YAML), parsed_file(EXPERIMENT_YAML)
    out = {k: v for k, v in exp.items() if k not in ("waypoints", "servo", "poles", "robot")}
    for k in ("max_joint_acceleration", "sample_time"):
        out.setdefault(k, robot[k])
    out["servo"] = {**robot["servo"], **exp.get("servo", {})}
    out["poles"] = dict(exp["poles"])
    out["robot"] = {"links": robot["links"], **exp.get("robot", {})}
    packaged()  # every value checked once, against the file it comes from
    return out


def task_file_defaults() -> dict[str, Any]:
    """The value of every task-file key a task file may omit, as the task file would write it.

    Returns
    -------
    dict
        Top-level keys as in :data:`TASK_KEYS` without ``waypoints`` (a task's path never
        defaults); ``servo``, ``poles`` and ``robot`` are complete mappings.  A fresh copy:
        the caller may change it.
    """
    return copy.deepcopy(shared_task_file_defaults())


def _source(dotted: str) -> tuple[Any, str]:
    """The value of a task-file key (dotted for nested ones) and the file it comes from."""
    head, _, tail = dotted.partition(".")
    exp = parsed_file(EXPERIMENT_YAML)
    if head in exp and (not tail or tail in exp[head]):
        return (exp[head][tail] if tail else exp[head]), _where(EXPERIMENT_YAML)
    robot = parsed_file(ROBOT_YAML)
    if head == "robot":  # robot.yaml keeps the links at its top level
        head, tail = tail, ""
    return (robot[head][tail] if tail else robot[head]), _where(ROBOT_YAML)


def _triple(dotted: str, unit: str, what: str) -> Triple:
    v, where = _source(dotted)
    a, b, c = per(v, 3, dotted, where, unit, what)
    return (a, b, c)


def _positive(dotted: str, unit: str) -> float:
    v, where = _source(dotted)
    return positive(v, dotted, where, unit)


def _pole(dotted: str) -> float:
    v, where = _source(dotted)
    f = number(v, dotted, where)
    if f >= 0.0:
        raise ConfigError(f"{where}: {dotted} = {v!r} 1/s must be negative (a stable real pole)")
    return f


def _margin(key: str) -> float | None:
    v, where = _source(key)
    return margin(v, key, where, auto_ok=True)


@dataclass(frozen=True)
class Defaults:
    """The packaged defaults, typed (see :func:`packaged`).

    Attributes
    ----------
    links : tuple of float
        Link lengths ``(L1, L2, L3)`` (m).
    max_joint_acceleration : tuple of float
        Joint acceleration limits (rad/s^2), one per joint.
    kp, kv : tuple of float
        Position- and velocity-loop gains (1/s), one per joint.
    sample_time : float
        Servo sample time (s).
    waypoints : tuple of tuple of float
        The chapter experiment's polyline (m); never a default for a task file.
    rated_velocity : float
        v_r (m/s).
    corner_velocity : float or tuple of float
        v_t (m/s): one number for every corner, or one per interior waypoint of ``waypoints``.
    tolerance : float
        rho (m).
    mu1, mu2, gamma : float
        Compensator poles (1/s, negative).
    tolerance_margin : float
        Fraction of rho kept free for the servo's own error, in [0, 1).
    accel_margin, velocity_margin : float or None
        Fractions of the joint limits and of v_r left for the servo, in [0, 1);
        None for ``auto`` (derived from the servo's physics).
    conventional_velocity : float
        Speed of the conventional baseline (m/s).
    """

    links: Triple
    max_joint_acceleration: Triple
    kp: Triple
    kv: Triple
    sample_time: float
    waypoints: tuple[Triple, ...]
    rated_velocity: float
    corner_velocity: float | tuple[float, ...]
    tolerance: float
    mu1: float
    mu2: float
    gamma: float
    tolerance_margin: float
    accel_margin: float | None
    velocity_margin: float | None
    conventional_velocity: float


@functools.lru_cache(maxsize=1)
def packaged() -> Defaults:
    """The packaged defaults, parsed and checked once per process.

    Returns
    -------
    Defaults
        Shared and frozen (every sequence is a tuple).

    Raises
    ------
    ConfigError
        If a packaged file is not valid YAML, misses a key, has an unknown key or a
        bad value; the message names the file and the key.
    """
    wp_raw, where = _source("waypoints")
    if not isinstance(wp_raw, list) or len(wp_raw) < 2 or not all(isinstance(w, list) and len(w) == 3 for w in wp_raw):
        raise ConfigError(f"{where}: waypoints must be a list of at least 2 [x, y, z] points (m)")
    waypoints = tuple(
        (number(w[0], f"waypoints[{i}][0]", where), number(w[1], f"waypoints[{i}][1]", where),
         number(w[2], f"waypoints[{i}][2]", where))
        for i, w in enumerate(wp_raw)
    )  # fmt: skip
    vt_raw, where = _source("corner_velocity")
    vt: float | tuple[float, ...] = (
        per(vt_raw, len(waypoints) - 2, "corner_velocity", where, "m/s", "interior waypoint")
        if isinstance(vt_raw, list)
        else positive(vt_raw, "corner_velocity", where, "m/s")
    )
    tm_raw, where = _source("tolerance_margin")
    tolerance_margin = number(tm_raw, "tolerance_margin", where)
    margin(tolerance_margin, "tolerance_margin", where, auto_ok=False)  # the range
    return Defaults(
        links=_triple("robot.links", "m", "link"),
        max_joint_acceleration=_triple("max_joint_acceleration", "rad/s^2", "joint"),
        kp=_triple("servo.kp", "1/s", "joint"),
        kv=_triple("servo.kv", "1/s", "joint"),
        sample_time=_positive("sample_time", "s"),
        waypoints=waypoints,
        rated_velocity=_positive("rated_velocity", "m/s"),
        corner_velocity=vt,
        tolerance=_positive("tolerance", "m"),
        mu1=_pole("poles.mu1"),
        mu2=_pole("poles.mu2"),
        gamma=_pole("poles.gamma"),
        tolerance_margin=tolerance_margin,
        accel_margin=_margin("accel_margin"),
        velocity_margin=_margin("velocity_margin"),
        conventional_velocity=_positive("conventional_velocity", "m/s"),
    )


def cache_clear() -> None:
    """Forget the parsed files (tests that swap a packaged file use this)."""
    parsed_file.cache_clear()
    shared_task_file_defaults.cache_clear()
    packaged.cache_clear()
