"""Tests for mk3s_gym.config: strict task files with defaults from configs/*.yaml.

The expected experiment values come from the chapter's §4.1 text (and ERRATA
§5 for the link lengths and sample time the chapter does not give).
"""

from __future__ import annotations

import dataclasses
import math
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from mk3s_gym import defaults
from mk3s_gym.arm import ArmParams
from mk3s_gym.compensator import Poles
from mk3s_gym.config import TASK_KEYS, ConfigError, Task, experiment_task, load_task, parse_task
from mk3s_gym.servo import ServoParams

CHAPTER_WAYPOINTS = [[0.35, 0.0, 0.1], [0.41, 0.1, 0.15], [0.28, -0.1, 0.3], [0.35, 0.0, 0.35]]
WAYPOINTS_YAML = "waypoints:\n" + "".join(f"  - [{x}, {y}, {z}]\n" for x, y, z in CHAPTER_WAYPOINTS)


def write(tmp_path: Path, text: str, name: str = "task.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def assert_one_line_error(exc: pytest.ExceptionInfo, *needles: str) -> str:
    msg = str(exc.value)
    assert isinstance(exc.value, ConfigError)
    assert "\n" not in msg and msg.strip() == msg and msg
    for n in needles:
        assert n in msg, (n, msg)
    return msg


# --------------------------------------------------------------------------- good files


def test_config_error_is_value_error():
    assert issubclass(ConfigError, ValueError)


def test_experiment_task_matches_chapter_section_4_1():
    t = experiment_task()
    np.testing.assert_array_equal(t.waypoints, CHAPTER_WAYPOINTS)
    assert t.waypoints.shape == (4, 3)
    assert t.rated_velocity == 0.15  # v_r (m/s, ERRATA §4)
    assert t.corner_velocity == (0.02, 0.02)  # v_t at both corners
    assert t.servo.accel_limit == (0.72, 0.72, 0.72)
    assert t.tolerance == 0.001
    assert t.servo.kp == (15.0, 15.0, 15.0) and t.servo.kv == (15.0, 15.0, 15.0)
    assert t.poles.as_tuple() == (-60.0, -60.0, -200.0)
    assert t.conventional_velocity == 0.05
    # Not in the chapter; ERRATA §5 fixes them.
    assert t.servo.ts == 1e-3
    assert t.arm.links == (0.10, 0.25, 0.25)


def test_minimal_file_loads_with_defaults(tmp_path):
    path = write(tmp_path, "waypoints:\n  - [0.35, 0.0, 0.1]\n  - [0.41, 0.1, 0.15]\n  - [0.30, 0.0, 0.3]\n")
    t = load_task(path)
    ref = experiment_task()
    np.testing.assert_array_equal(t.waypoints, [[0.35, 0.0, 0.1], [0.41, 0.1, 0.15], [0.30, 0.0, 0.3]])
    assert t.corner_velocity == (0.02,)  # one interior waypoint
    assert t.rated_velocity == ref.rated_velocity
    assert t.tolerance == ref.tolerance
    assert t.servo == ref.servo
    assert t.poles == ref.poles
    assert t.arm == ref.arm
    assert (t.tolerance_margin, t.accel_margin, t.velocity_margin) == (
        ref.tolerance_margin,
        ref.accel_margin,
        ref.velocity_margin,
    )


def test_margins_default_to_the_physics_and_a_number_fixes_them(tmp_path):
    """accel_margin / velocity_margin: 'auto' (the default) derives the planning limits from the
    servo (docs/analytic.md); a number is a fixed share, as before."""
    auto = load_task(write(tmp_path, WAYPOINTS_YAML))
    assert (auto.accel_margin, auto.velocity_margin) == (None, None)
    assert auto.headroom.source == "physics"
    a = np.asarray(auto.servo.accel_limit)
    h = auto.headroom
    # a_plan = (a - ripple) / gain, each factor reported
    assert np.asarray(h.accel_limit) == pytest.approx((a - np.asarray(h.ripple)) / np.asarray(h.transient_gain))
    assert 0.0 < h.velocity_margin < 0.5
    assert auto.planning_rated_velocity == pytest.approx(auto.rated_velocity * (1 - h.velocity_margin))
    fixed = load_task(write(tmp_path, WAYPOINTS_YAML + "accel_margin: 0.1\nvelocity_margin: 0.01\n"))
    assert fixed.headroom.source == "fixed"
    assert fixed.planning_accel_limit == pytest.approx(tuple(0.9 * x for x in fixed.servo.accel_limit))
    assert fixed.to_dict()["accel_margin"] == 0.1 and auto.to_dict()["accel_margin"] == "auto"


def test_two_waypoints_have_no_corners(tmp_path):
    t = load_task(write(tmp_path, "waypoints: [[0.35, 0, 0.1], [0.35, 0, 0.3]]\n"))
    assert t.corner_velocity == ()


def test_full_file_with_every_key(tmp_path):
    text = WAYPOINTS_YAML + (
        "rated_velocity: 0.1\n"
        "corner_velocity: [0.01, 0.015]\n"
        "max_joint_acceleration: [0.5, 0.6, 0.7]\n"
        "tolerance: 2.0e-3\n"
        "servo: {kp: [10, 12, 14], kv: 20}\n"
        "poles: {mu1: -30, mu2: -40.5, gamma: -100}\n"
        "sample_time: 2.0e-3\n"
        "robot: {links: [0.12, 0.3, 0.28]}\n"
        "tolerance_margin: 0.0\n"
        "accel_margin: 0.25\n"
        "velocity_margin: 0.5\n"
    )
    t = load_task(write(tmp_path, text))
    assert t.rated_velocity == 0.1
    assert t.corner_velocity == (0.01, 0.015)
    assert t.servo.accel_limit == (0.5, 0.6, 0.7)
    assert t.tolerance == 2e-3
    assert t.servo.kp == (10.0, 12.0, 14.0) and t.servo.kv == (20.0, 20.0, 20.0)
    assert t.poles.as_tuple() == (-30.0, -40.5, -100.0)
    assert t.servo.ts == 2e-3
    assert t.arm.links == (0.12, 0.3, 0.28)
    assert (t.tolerance_margin, t.accel_margin, t.velocity_margin) == (0.0, 0.25, 0.5)
    assert t.planning_accel_limit == pytest.approx((0.375, 0.45, 0.525))
    assert t.planning_rated_velocity == pytest.approx(0.05)


def test_partial_nested_mappings_fill_from_defaults(tmp_path):
    t = load_task(write(tmp_path, WAYPOINTS_YAML + "servo: {kp: 20.0}\npoles: {gamma: -150}\n"))
    assert t.servo.kp == (20.0,) * 3 and t.servo.kv == (15.0,) * 3
    assert t.poles.as_tuple() == (-60.0, -60.0, -150.0)


def test_to_dict_reloads_to_the_same_task(tmp_path):
    """Task.to_dict() is the schema of a task file: written out and loaded, it gives the task back."""
    ref = experiment_task()
    t = load_task(write(tmp_path, yaml.safe_dump(ref.to_dict())))
    np.testing.assert_array_equal(t.waypoints, ref.waypoints)
    for name in (
        "rated_velocity", "corner_velocity", "tolerance", "servo", "poles", "arm",
        "tolerance_margin", "accel_margin", "velocity_margin", "conventional_velocity",
    ):  # fmt: skip
        assert getattr(t, name) == getattr(ref, name), name


def test_conventional_velocity_is_a_task_key(tmp_path):
    t = load_task(write(tmp_path, WAYPOINTS_YAML + "conventional_velocity: 0.08\n"))
    assert t.conventional_velocity == 0.08
    assert load_task(write(tmp_path, WAYPOINTS_YAML, "b.yaml")).conventional_velocity == 0.05


def test_parse_task_accepts_a_mapping_and_names_where():
    t = parse_task({"waypoints": CHAPTER_WAYPOINTS, "rated_velocity": 0.12}, "inline")
    assert t.rated_velocity == 0.12 and t.corner_velocity == (0.02, 0.02)
    with pytest.raises(ConfigError) as exc:
        parse_task({"waypoints": CHAPTER_WAYPOINTS, "rated_velocity": -1}, "my-inline-task")
    assert_one_line_error(exc, "my-inline-task", "rated_velocity")


def test_float_written_with_dot_parses(tmp_path):
    t = load_task(write(tmp_path, WAYPOINTS_YAML + "sample_time: 1.0e-3\ntolerance: 5.0e-4\n"))
    assert t.servo.ts == 1e-3 and t.tolerance == 5e-4


# --------------------------------------------------------------------------- bad files

BAD = [
    # (id, extra YAML after the waypoints, substrings the message must contain)
    ("unknown-top-level", "speed: 0.1\n", ["speed"]),
    ("unknown-servo-key", "servo: {kp: 15, kd: 1}\n", ["kd"]),
    ("unknown-poles-key", "poles: {mu1: -60, mu3: -10}\n", ["mu3"]),
    ("unknown-robot-key", "robot: {links: [0.1, 0.25, 0.25], foo: 1}\n", ["foo"]),
    ("string-rated", "rated_velocity: fast\n", ["rated_velocity", "fast"]),
    ("bool-rated", "rated_velocity: true\n", ["rated_velocity"]),
    ("1e-3-sample-time", "sample_time: 1e-3\n", ["sample_time", "1e-3", "1.0e-3"]),
    ("1e-3-tolerance", "tolerance: 1e-3\n", ["tolerance", "1e-3", "1.0e-3"]),
    ("nan-rated", "rated_velocity: .nan\n", ["rated_velocity", "nan"]),
    ("nan-tolerance", "tolerance: .nan\n", ["tolerance", "nan"]),
    ("inf-sample-time", "sample_time: .inf\n", ["sample_time", "inf"]),
    ("nan-pole", "poles: {gamma: .nan}\n", ["gamma", "nan"]),
    ("nan-waypoint", "waypoints: [[0.35, 0, .nan], [0.4, 0, 0.2]]\n", ["waypoints", "nan"]),
    ("zero-rated", "rated_velocity: 0\n", ["rated_velocity", "0"]),
    ("negative-rated", "rated_velocity: -0.15\n", ["rated_velocity", "-0.15"]),
    ("zero-tolerance", "tolerance: 0.0\n", ["tolerance", "0.0"]),
    ("negative-tolerance", "tolerance: -1.0e-3\n", ["tolerance", "-0.001"]),
    ("zero-sample-time", "sample_time: 0\n", ["sample_time", "0"]),
    ("negative-sample-time", "sample_time: -1.0e-3\n", ["sample_time", "-0.001"]),
    ("zero-accel", "max_joint_acceleration: 0\n", ["max_joint_acceleration", "0"]),
    ("negative-accel", "max_joint_acceleration: -0.72\n", ["max_joint_acceleration", "-0.72"]),
    ("zero-accel-in-list", "max_joint_acceleration: [0.72, 0.0, 0.72]\n", ["max_joint_acceleration", "0.0"]),
    ("zero-kp", "servo: {kp: 0}\n", ["kp", "0"]),
    ("negative-kp", "servo: {kp: [15, -15, 15]}\n", ["kp", "-15"]),
    ("zero-kv", "servo: {kv: 0.0}\n", ["kv", "0.0"]),
    ("zero-link", "robot: {links: [0.1, 0.0, 0.25]}\n", ["links", "0.0"]),
    ("negative-link", "robot: {links: [0.1, 0.25, -0.25]}\n", ["links", "-0.25"]),
    ("positive-pole", "poles: {mu1: 60}\n", ["mu1", "60"]),
    ("zero-pole", "poles: {gamma: 0}\n", ["gamma", "0"]),
    ("string-pole", "poles: {mu2: fast}\n", ["mu2", "fast"]),
    ("corner-count-1", "corner_velocity: [0.02]\n", ["corner_velocity", "1"]),
    ("corner-count-3", "corner_velocity: [0.02, 0.02, 0.02]\n", ["corner_velocity", "3"]),
    ("two-accelerations", "max_joint_acceleration: [0.72, 0.72]\n", ["max_joint_acceleration", "2"]),
    ("two-links", "robot: {links: [0.1, 0.25]}\n", ["links", "2"]),
    ("two-kp", "servo: {kp: [15, 15]}\n", ["kp", "2"]),
    ("corner-above-rated", "corner_velocity: 0.2\n", ["corner_velocity", "0.2", "rated_velocity"]),
    ("corner-above-rated-list", "rated_velocity: 0.1\ncorner_velocity: [0.02, 0.11]\n", ["corner_velocity", "0.11"]),
    (
        "corner-above-rated-no-margin",
        "velocity_margin: 0.0\ncorner_velocity: 0.2\n",
        ["corner_velocity", "0.2", "rated_velocity"],
    ),
    # Between the planned rated velocity v_r (1 - velocity_margin) = 0.1485 m/s and v_r.
    ("corner-above-planned-rated", "velocity_margin: 0.01\ncorner_velocity: 0.149\n",
     ["corner_velocity", "0.149", "velocity_margin"]),  # fmt: skip
    ("accel-margin-word", "accel_margin: big\n", ["accel_margin", "big", "auto"]),
    ("velocity-margin-word", "velocity_margin: fixed\n", ["velocity_margin", "fixed", "auto"]),
    ("servo-not-mapping", "servo: 15\n", ["servo"]),
    ("poles-not-mapping", "poles: [-60, -60, -200]\n", ["poles"]),
    ("robot-not-mapping", "robot: [0.1, 0.25, 0.25]\n", ["robot"]),
    ("tolerance-margin-1", "tolerance_margin: 1.0\n", ["tolerance_margin", "1.0"]),
    ("tolerance-margin-negative", "tolerance_margin: -0.1\n", ["tolerance_margin", "-0.1"]),
    ("accel-margin-above-1", "accel_margin: 1.5\n", ["accel_margin", "1.5"]),
    ("velocity-margin-negative", "velocity_margin: -0.01\n", ["velocity_margin", "-0.01"]),
    ("velocity-margin-string", "velocity_margin: lots\n", ["velocity_margin", "lots"]),
    ("waypoints-not-list", "waypoints: here\n", ["waypoints"]),
    ("waypoints-one-point", "waypoints: [[0.35, 0, 0.1]]\n", ["waypoints"]),
    ("waypoints-two-coords", "waypoints: [[0.35, 0], [0.4, 0, 0.2]]\n", ["waypoints"]),
    ("waypoints-four-coords", "waypoints: [[0.35, 0, 0.1, 0], [0.4, 0, 0.2, 0]]\n", ["waypoints"]),
    ("waypoints-flat", "waypoints: [0.35, 0, 0.1]\n", ["waypoints"]),
    ("waypoints-string-coord", "waypoints: [[0.35, 0, 0.1], [0.4, zero, 0.2]]\n", ["waypoints", "zero"]),
    ("waypoints-mapping", "waypoints: {start: [0.35, 0, 0.1]}\n", ["waypoints"]),
    ("waypoints-null", "waypoints: null\n", ["waypoints"]),
    ("zero-conventional-velocity", "conventional_velocity: 0\n", ["conventional_velocity"]),
    ("negative-conventional-velocity", "conventional_velocity: -0.05\n", ["conventional_velocity", "-0.05"]),
]


@pytest.mark.parametrize("extra, needles", [pytest.param(e, n, id=i) for i, e, n in BAD])
def test_bad_task_file_raises_one_line_config_error(tmp_path, extra, needles):
    # The chapter's (valid) waypoints plus the bad entry, or the bad waypoints alone.
    path = write(tmp_path, extra if extra.startswith("waypoints:") else WAYPOINTS_YAML + extra)
    with pytest.raises(ConfigError) as exc:
        load_task(path)
    assert_one_line_error(exc, str(path), *needles)


def test_1e3_hint_is_given_for_yaml_string(tmp_path):
    """PyYAML (YAML 1.1) reads 1e-3 as a string; the message says how to write it."""
    assert yaml.safe_load("x: 1e-3")["x"] == "1e-3"  # the premise of the hint
    with pytest.raises(ConfigError) as exc:
        load_task(write(tmp_path, WAYPOINTS_YAML + "sample_time: 1e-3\n"))
    msg = assert_one_line_error(exc, "sample_time")
    assert "1.0e-3" in msg and "string" in msg


@pytest.mark.parametrize("text", ["rated_velocity: 0.1\n", "", "# only a comment\n"])
def test_missing_waypoints_raises(tmp_path, text):
    """The path never defaults to the experiment's: a task file without waypoints is an error."""
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_task(path)
    assert_one_line_error(exc, "waypoints")


def test_missing_waypoints_raises_for_parse_task_without_defaults():
    with pytest.raises(ConfigError) as exc:
        parse_task({"rated_velocity": 0.1}, "inline", defaults={})
    assert_one_line_error(exc, "inline", "waypoints")


def test_file_not_found(tmp_path):
    path = tmp_path / "does-not-exist.yaml"
    with pytest.raises(ConfigError) as exc:
        load_task(path)
    assert_one_line_error(exc, str(path))


def test_directory_instead_of_file(tmp_path):
    with pytest.raises(ConfigError) as exc:
        load_task(tmp_path)
    assert_one_line_error(exc, str(tmp_path))


@pytest.mark.parametrize(
    "text",
    ["waypoints: [[0.35, 0, 0.1], [0.4, 0, 0.2]\n", "waypoints:\n  - [0.35, 0, 0.1]\n - : :\n", "a: b: c\n", "\t- x\n"],
)
def test_invalid_yaml(tmp_path, text):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_task(path)
    assert_one_line_error(exc, str(path), "YAML")


@pytest.mark.parametrize("text", ["- [0.35, 0, 0.1]\n- [0.4, 0, 0.2]\n", "just a string\n", "42\n"])
def test_top_level_not_a_mapping(tmp_path, text):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_task(path)
    assert_one_line_error(exc, str(path), "mapping")


@pytest.mark.parametrize("m", [0.0, 0.5, 0.999])
@pytest.mark.parametrize("key", ["tolerance_margin", "accel_margin", "velocity_margin"])
def test_margins_inside_unit_interval_are_accepted(tmp_path, key, m):
    t = load_task(write(tmp_path, WAYPOINTS_YAML + f"rated_velocity: 100.0\n{key}: {m}\n"))
    assert math.isclose(getattr(t, key), m)


# --------------------------------------------------------------------------- one source of defaults
# The oracle below reads the packaged YAML with PyYAML directly, not through mk3s_gym.defaults.


def packaged_yaml(name: str) -> dict:
    return yaml.safe_load(resources.files("mk3s_gym.configs").joinpath(name).read_text(encoding="utf-8"))


def yaml_task_defaults() -> dict:
    """Every task-file key a task file may omit, with its packaged value (robot keys from robot.yaml)."""
    robot, exp = packaged_yaml("robot.yaml"), packaged_yaml("experiment.yaml")
    robot_as_task = {**{k: v for k, v in robot.items() if k != "links"}, "robot": {"links": robot["links"]}}
    assert not set(robot_as_task) & set(exp), "a default in both files: each number lives in one place"
    return {**{k: v for k, v in exp.items() if k != "waypoints"}, **robot_as_task}


# A task file with every key set to a valid value other than the default.
OTHER = {
    "rated_velocity": 0.1,
    "corner_velocity": [0.01, 0.015],
    "max_joint_acceleration": [0.5, 0.6, 0.7],
    "tolerance": 2.0e-3,
    "servo": {"kp": [10.0, 12.0, 14.0], "kv": 20.0},
    "poles": {"mu1": -30.0, "mu2": -40.5, "gamma": -100.0},
    "sample_time": 2.0e-3,
    "robot": {"links": [0.12, 0.3, 0.28]},
    "tolerance_margin": 0.0,
    "accel_margin": 0.25,
    "velocity_margin": 0.5,
    "conventional_velocity": 0.08,
}
NESTED = ("servo", "poles", "robot")
OMITTABLE = sorted([k for k in OTHER if k not in NESTED] + [f"{k}.{sub}" for k in NESTED for sub in OTHER[k]])


@pytest.fixture
def fresh_defaults():
    """Empty the parse-once caches before and after (the test may swap a packaged file)."""
    defaults.cache_clear()
    experiment_task.cache_clear()
    yield
    defaults.cache_clear()
    experiment_task.cache_clear()


def test_every_omittable_key_has_a_packaged_default():
    assert set(yaml_task_defaults()) == set(TASK_KEYS) - {"waypoints"} == set(OTHER)
    assert defaults.task_file_defaults() == yaml_task_defaults()


@settings(max_examples=60, deadline=None)
@given(omit=st.sets(st.sampled_from(OMITTABLE)), drop_empty=st.booleans())
def test_an_omitted_key_takes_the_packaged_yaml_value(omit, drop_empty):
    """Property: whatever subset of keys a task file omits, each omitted key gets the YAML's value
    and each given key keeps its own (compared with the same task written out in full)."""
    base = yaml_task_defaults()
    given_data: dict = {"waypoints": CHAPTER_WAYPOINTS}
    full: dict = {"waypoints": CHAPTER_WAYPOINTS}
    for key, value in OTHER.items():
        if key in NESTED:
            kept = {sub: v for sub, v in value.items() if f"{key}.{sub}" not in omit}
            if kept or not drop_empty:
                given_data[key] = kept
            full[key] = {sub: kept.get(sub, base[key][sub]) for sub in value}
        else:
            if key not in omit:
                given_data[key] = value
            full[key] = base[key] if key in omit else value
    t, want = parse_task(given_data, "partial"), parse_task(full, "full")
    assert t.to_dict() == want.to_dict()
    assert t.corner_velocity_given == ("corner_velocity" not in omit)


def test_dataclass_defaults_are_the_packaged_yaml():
    robot, exp = packaged_yaml("robot.yaml"), packaged_yaml("experiment.yaml")
    assert ServoParams() == ServoParams(
        kp=tuple(robot["servo"]["kp"]), kv=tuple(robot["servo"]["kv"]),
        accel_limit=tuple(robot["max_joint_acceleration"]), ts=robot["sample_time"],
    )  # fmt: skip
    assert ArmParams() == ArmParams(links=tuple(robot["links"]))
    assert Poles() == Poles(**exp["poles"])
    t = Task(waypoints=np.array(CHAPTER_WAYPOINTS), rated_velocity=0.1, corner_velocity=(0.01, 0.01), tolerance=1e-3)
    assert (t.tolerance_margin, t.conventional_velocity) == (exp["tolerance_margin"], exp["conventional_velocity"])
    assert (exp["accel_margin"], exp["velocity_margin"]) == ("auto", "auto")
    assert (t.accel_margin, t.velocity_margin) == (None, None)
    # ... and a task file that gives none of them gets the same.
    ref = experiment_task()
    assert (ref.servo, ref.arm, ref.poles) == (ServoParams(), ArmParams(), Poles())
    assert (ref.tolerance_margin, ref.conventional_velocity) == (t.tolerance_margin, t.conventional_velocity)


def test_experiment_task_is_shared_and_cannot_be_changed():
    t = experiment_task()
    assert experiment_task() is t
    with pytest.raises(ValueError, match="read-only"):
        t.waypoints[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        t.waypoints += 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.rated_velocity = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.servo.kp = (1.0, 1.0, 1.0)  # type: ignore[misc]
    assert isinstance(t.corner_velocity, tuple) and isinstance(t.servo.kp, tuple)
    other = dataclasses.replace(t, waypoints=np.array(CHAPTER_WAYPOINTS) + 0.01)  # a variant is a new task
    other.waypoints[0, 0] = 0.3
    np.testing.assert_array_equal(experiment_task().waypoints, CHAPTER_WAYPOINTS)
    assert experiment_task().to_dict() == load_task(resources.files("mk3s_gym.configs") / "experiment.yaml").to_dict()


def test_parsed_task_waypoints_are_read_only(tmp_path):
    t = load_task(write(tmp_path, WAYPOINTS_YAML))
    assert not t.waypoints.flags.writeable
    assert t.planner_input().waypoints is not None  # the planner only reads them


def test_task_file_defaults_is_a_copy():
    d = defaults.task_file_defaults()
    d["rated_velocity"] = 99.0
    d["servo"]["kp"] = 1.0
    t = parse_task({"waypoints": CHAPTER_WAYPOINTS}, "inline")
    assert t.rated_velocity == yaml_task_defaults()["rated_velocity"]
    assert t.servo.kp == tuple(yaml_task_defaults()["servo"]["kp"])


def test_defaults_argument_overrides_the_packaged_ones():
    t = parse_task({"waypoints": CHAPTER_WAYPOINTS, "servo": {"kv": 9.0}}, "inline",
                   defaults={"rated_velocity": 0.1, "servo": {"kp": 7.0}, "waypoints": [[0, 0, 0]]})  # fmt: skip
    assert t.rated_velocity == 0.1
    # data's servo replaces the defaults' servo whole; its missing kp is the packaged one
    assert t.servo.kv == (9.0,) * 3 and t.servo.kp == ServoParams().kp
    np.testing.assert_array_equal(t.waypoints, CHAPTER_WAYPOINTS)  # the path never defaults


def test_packaged_yaml_is_parsed_once_per_process(fresh_defaults, monkeypatch, tmp_path):
    reads: list[str] = []
    real = defaults.config_text

    def counting(name: str) -> str:
        reads.append(name)
        return real(name)

    monkeypatch.setattr(defaults, "config_text", counting)
    path = write(tmp_path, WAYPOINTS_YAML + "rated_velocity: 0.12\n")
    for _ in range(50):
        experiment_task()
        parse_task({"waypoints": CHAPTER_WAYPOINTS}, "inline")
        load_task(path)
        ServoParams(), ArmParams(), Poles()
        Task(waypoints=np.array(CHAPTER_WAYPOINTS), rated_velocity=0.1, corner_velocity=(0.01, 0.01), tolerance=1e-3)
        defaults.packaged(), defaults.task_file_defaults()
    assert sorted(reads) == ["experiment.yaml", "robot.yaml"]


def _without(name: str, dotted: str) -> str:
    data = packaged_yaml(name)
    head, _, tail = dotted.partition(".")
    del (data[head] if tail else data)[tail or head]
    return yaml.safe_dump(data)


def _swap(monkeypatch, name: str, text: str) -> None:
    real = defaults.config_text
    monkeypatch.setattr(defaults, "config_text", lambda n: text if n == name else real(n))


MISSING = [("robot.yaml", k) for k in ("links", "max_joint_acceleration", "servo.kp", "servo.kv", "sample_time")] + [
    ("experiment.yaml", k)
    for k in ("waypoints", "rated_velocity", "corner_velocity", "tolerance", "poles.mu1", "poles.gamma",
              "tolerance_margin", "accel_margin", "velocity_margin", "conventional_velocity")
]  # fmt: skip


@pytest.mark.parametrize("name, key", MISSING)
def test_packaged_yaml_missing_a_key_names_the_file_and_key(fresh_defaults, monkeypatch, name, key):
    _swap(monkeypatch, name, _without(name, key))
    uses = (defaults.packaged, ServoParams, experiment_task, lambda: parse_task({"waypoints": CHAPTER_WAYPOINTS}, "x"))
    for use in uses:
        with pytest.raises(ConfigError) as exc:
            use()
        msg = assert_one_line_error(exc, f"configs/{name}", repr(key), "missing")
        assert "x:" not in msg  # a packaged file's fault, not the task file's


@pytest.mark.parametrize(
    "name, old, new, needles",
    [
        ("robot.yaml", "kp: [15.0, 15.0, 15.0]", "kp: [15.0, -15.0, 15.0]", ["servo.kp[1]", "-15.0"]),
        ("robot.yaml", "sample_time: 1.0e-3", "sample_time: 1e-3", ["sample_time", "1.0e-3"]),
        ("robot.yaml", "links:", "lengths:", ["unknown key 'lengths'"]),
        ("experiment.yaml", "gamma: -200.0", "gamma: 200.0", ["poles.gamma", "negative"]),
        ("experiment.yaml", "tolerance_margin: 0.2", "tolerance_margin: 1.5", ["tolerance_margin", "[0, 1)"]),
        ("experiment.yaml", "accel_margin: auto", "accel_margin: big", ["accel_margin", "auto"]),
        ("experiment.yaml", "rated_velocity:", "speed:", ["unknown key 'speed'"]),
        ("experiment.yaml", "  mu1: -60.0\n  mu2: -60.0\n  gamma: -200.0", "", ["poles must be a mapping", "None"]),
        ("experiment.yaml", "corner_velocity: 0.02", "corner_velocity: [0.02]", ["corner_velocity", "1 values"]),
    ],
)
def test_packaged_yaml_bad_value_names_the_file(fresh_defaults, monkeypatch, name, old, new, needles):
    raw = resources.files("mk3s_gym.configs").joinpath(name).read_text(encoding="utf-8")
    assert old in raw
    _swap(monkeypatch, name, raw.replace(old, new, 1))
    with pytest.raises(ConfigError) as exc:
        defaults.packaged()
    assert_one_line_error(exc, f"configs/{name}", *needles)


def test_a_robot_key_in_experiment_yaml_wins_everywhere(fresh_defaults, monkeypatch):
    """experiment.yaml is a task file: a robot key set there overrides robot.yaml for task files
    and for the dataclass defaults alike, so ServoParams() stays the task files' servo."""
    raw = resources.files("mk3s_gym.configs").joinpath("experiment.yaml").read_text(encoding="utf-8")
    _swap(monkeypatch, "experiment.yaml", raw + "servo: {kv: 20.0}\nsample_time: 2.0e-3\nrobot: {links: 0.3}\n")
    t = parse_task({"waypoints": CHAPTER_WAYPOINTS}, "inline")
    assert ServoParams() == t.servo == experiment_task().servo
    assert t.servo.kv == (20.0,) * 3 and t.servo.kp == tuple(packaged_yaml("robot.yaml")["servo"]["kp"])
    assert t.servo.ts == 2.0e-3 and ArmParams() == t.arm == ArmParams(links=(0.3, 0.3, 0.3))


@settings(max_examples=25, deadline=None)
@given(
    ts=st.floats(1e-3, 1e-2),
    gain=st.floats(5.0, 150.0),
    rated=st.floats(0.0201, 0.05),
)
def test_the_placeholder_corner_speeds_plan_under_an_auto_velocity_margin(ts, gain, rated):
    """Property: a file without corner_velocity always gives speeds within the planned rated velocity,
    also where only the servo's physics (velocity_margin: auto) puts v_plan below the placeholder's
    0.02 m/s, so the planner takes the task and a tuner can replace them."""
    data = {"waypoints": CHAPTER_WAYPOINTS, "rated_velocity": rated, "sample_time": ts,
            "servo": {"kp": [gain] * 3, "kv": [gain] * 3}}  # fmt: skip
    t = parse_task(data, "nocv")
    vplan = t.planning_rated_velocity
    assert not t.corner_velocity_given
    assert all(0.0 < v <= vplan for v in t.corner_velocity)
    # Lowered only where too fast, and then to half of v_plan (as for a fixed margin).
    assert all(v == 0.02 or v == 0.5 * vplan for v in t.corner_velocity)
    assert (t.corner_velocity[0] == 0.02) == (vplan >= 0.02)
    t.geometry  # noqa: B018  (the planner's input accepts them)
    # A given speed is the user's and is never lowered.
    g = parse_task({**data, "corner_velocity": 0.5 * vplan}, "cv")
    assert g.corner_velocity == (0.5 * vplan,) * 2 and g.corner_velocity_given


@settings(max_examples=25, deadline=None)
@given(
    key=st.sampled_from(["rated_velocity", "tolerance", "sample_time", "waypoint", "kp"]),
    digits=st.integers(310, 2000),
    sign=st.sampled_from([1, -1]),
)
def test_an_integer_past_float_range_is_a_short_one_line_error(key, digits, sign):
    """YAML reads a long digit string as a Python int that float() cannot hold: a ConfigError
    naming the key, short (not the digits themselves), rather than an OverflowError."""
    huge = sign * 10 ** (digits - 1)
    doc = {"waypoints": [list(p) for p in CHAPTER_WAYPOINTS]}
    if key == "waypoint":
        doc["waypoints"][1][2], needle = huge, "waypoints"
    elif key == "kp":
        doc["servo"], needle = {"kp": huge}, "kp"
    else:
        doc[key], needle = huge, key
    with pytest.raises(ConfigError) as exc:
        parse_task(doc, "inline")
    assert_one_line_error(exc, "inline", needle)
    assert len(str(exc.value)) < 200
