"""Unusual task files, continued: a fast rated velocity on short lines, corner speeds a line is too
short for, a segment through the base axis but for its decimals, bounds that hold when read back,
an unusable output path, and the compile notice that never precedes a bad input's error."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from clitools import one_line, write_task
from hypothesis import given, settings
from hypothesis import strategies as st

from mk3s_gym import cli
from mk3s_gym.cli import COMPILE_NOTICE, main
from mk3s_gym.config import experiment_task
from mk3s_gym.planner.geometry import AXIS_CLEARANCE_M, near_axis_crossing
from mk3s_gym.planner.input import round_down

CHAPTER = "waypoints: [[0.35, 0.0, 0.10], [0.41, 0.1, 0.15], [0.28, -0.1, 0.30], [0.35, 0.0, 0.35]]\n"
SHORT = "waypoints: [[0.35, 0.0, 0.10], [0.36, 0.0, 0.10], [0.36, 0.01, 0.10], [0.35, 0.01, 0.11]]\n"


# ----------------------------------------------------------------------------- a fast rated velocity


def test_tune_runs_where_the_default_action_range_has_no_slowest_plan(tmp_path, capsys) -> None:
    """At v_r = 5 m/s the chapter's lines cannot reach or leave 1 % of v_plan: the tuner's range
    starts lower (and says so) instead of refusing the path."""
    task = write_task(tmp_path, CHAPTER + "rated_velocity: 5.0\n")
    out = tmp_path / "o"
    rc = main(["tune", str(task), "--out", str(out), "--method", "analytic"])
    err = capsys.readouterr().err
    assert rc in (0, 3), err
    doc = json.loads((out / "settings.json").read_text())
    m = re.search(r"v_t ranges from ([0-9.e-]+) of v_plan", doc["note"])
    assert m is not None, doc["note"]
    assert 0.0 < float(m.group(1)) < 0.01
    assert all(v > 0.0 for v in doc["corner_velocity"])


def test_tune_scaling_keeps_the_default_range_where_it_plans() -> None:
    from mk3s_gym.core.codec import ActionScaling

    scaling, note = cli.tune_scaling(experiment_task())
    assert scaling == ActionScaling() and note == ""


# ----------------------------------------------------------------------------- corner speeds too fast


@pytest.mark.parametrize("vt", [0.4, 0.2])
def test_corner_speeds_a_line_cannot_reach_name_speeds_that_plan(tmp_path, capsys, vt) -> None:
    task = write_task(tmp_path, SHORT + f"rated_velocity: 0.5\ncorner_velocity: {vt}\n")
    out = tmp_path / "o"
    assert main(["simulate", str(task), "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith("mk3s: error: corner_velocity[")
    assert "lower the corner velocity" not in line  # the advice names the file's own key instead
    assert not out.exists()
    m = re.search(r"give corner_velocity: \[([^\]]+)\]", line)
    assert m is not None, line
    speeds = [float(x) for x in m.group(1).split(",")]
    assert len(speeds) == 2 and all(0.0 < s <= vt for s in speeds)
    # The speeds the message gives, read back from it, plan: the run is not bad input any more.
    fixed = write_task(tmp_path, SHORT + f"rated_velocity: 0.5\ncorner_velocity: [{m.group(1)}]\n", "fixed.yaml")
    assert main(["simulate", str(fixed), "--out", str(tmp_path / "o2")]) in (0, 3)


# ----------------------------------------------------------------------------- the base axis


def test_a_segment_through_the_shoulder_point_by_its_decimals_is_named(tmp_path, capsys) -> None:
    """0.33/0.11 = 0.12/0.04 = 3: the segment is meant through x = y = 0, and misses it by 1e-18 m."""
    a, b = np.array([0.33, 0.11]), np.array([-0.12, -0.04])
    assert a[0] * b[1] - a[1] * b[0] != 0.0  # not exactly through: the exact test would pass it
    task = write_task(tmp_path, "waypoints: [[0.33, 0.11, 0.1], [-0.12, -0.04, 0.1]]\n")
    out = tmp_path / "o"
    assert main(["simulate", str(task), "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert "segment 0 (waypoints 0-1) passes through the base axis" in line
    assert "the shoulder point" in line
    assert not out.exists()


@settings(max_examples=200, deadline=None)
@given(
    st.floats(0.05, 0.4), st.floats(0.05, 0.4), st.floats(-np.pi, np.pi), st.floats(-1e-3, 1e-3),
    st.floats(0.05, 0.95),
)  # fmt: skip
def test_near_axis_crossing_matches_the_distance_of_a_line(r0, r1, phi, offset, _t) -> None:
    """A segment from radius r0 at angle phi to radius r1 on the far side, moved sideways by
    ``offset``: caught exactly when its closest approach to the axis is under the clearance."""
    u = np.array([np.cos(phi), np.sin(phi)])
    n = np.array([-u[1], u[0]])
    a = r0 * u + offset * n
    b = -r1 * u + offset * n
    wp = np.array([[*a, 0.2], [*b, 0.2]])
    dist = abs(offset)  # the segment's line passes the axis at its perpendicular offset
    hit = near_axis_crossing(wp)
    if dist < 0.5 * AXIS_CLEARANCE_M:
        assert hit == 0
    elif dist > 2.0 * AXIS_CLEARANCE_M:
        assert hit == -1


def test_near_axis_crossing_ignores_segments_that_end_before_the_axis() -> None:
    # On the line through the axis, but both ends on one side: the segment never reaches it.
    wp = np.array([[0.3, 0.1, 0.2], [0.15, 0.05, 0.2]])
    assert near_axis_crossing(wp) == -1


# ----------------------------------------------------------------------------- bounds read back


@settings(max_examples=300, deadline=None)
@given(st.floats(1e-9, 1e6, allow_nan=False, allow_infinity=False))
def test_round_down_prints_a_bound_that_holds(x) -> None:
    r = round_down(x)
    assert r <= x
    assert float(f"{r:.6g}") <= x
    assert x - r <= 1e-5 * x  # six significant digits


def test_a_corner_speed_above_the_plan_gives_a_bound_that_passes(tmp_path, capsys) -> None:
    task = write_task(tmp_path, CHAPTER + "rated_velocity: 0.15\ncorner_velocity: 0.149999999\n")
    assert main(["simulate", str(task), "--out", str(tmp_path / "o")]) == 2
    line = one_line(capsys.readouterr().err)
    m = re.search(r"\(0, ([0-9.e-]+)\]", line)
    assert m is not None, line
    ok = write_task(tmp_path, CHAPTER + f"rated_velocity: 0.15\ncorner_velocity: {m.group(1)}\n", "ok.yaml")
    assert main(["simulate", str(ok), "--out", str(tmp_path / "o2")]) in (0, 3)


# ----------------------------------------------------------------------------- the output path


def test_an_output_path_too_long_to_use_is_one_short_line(tmp_path, capsys) -> None:
    task = write_task(tmp_path, CHAPTER)
    out = tmp_path / ("a" * 300)  # over NAME_MAX (255) on the usual file systems
    assert main(["simulate", str(task), "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith("mk3s: error: --out ") and "cannot use this path" in line
    assert "..." in line and len(line) < 300
    assert sorted(p.name for p in tmp_path.iterdir()) == ["task.yaml"]  # nothing made


# ----------------------------------------------------------------------------- the compile notice


def _fresh_kernel():
    import numba

    @numba.njit(cache=False)
    def f(x):
        return x + 1.0

    return f


def test_a_deferred_compile_notice_waits_for_the_first_progress_line(capsys) -> None:
    with cli.compile_notice(defer=True):
        _fresh_kernel()(1.0)  # compiles: numba fires its compile event
        assert capsys.readouterr().err == ""  # held back (stderr is captured: not a terminal)
        cli.progress_line("mk3s simulate: task.yaml")
    assert capsys.readouterr().err.splitlines() == [COMPILE_NOTICE, "mk3s simulate: task.yaml"]


def test_a_deferred_compile_notice_is_dropped_when_no_progress_follows(capsys) -> None:
    with cli.compile_notice(defer=True):
        _fresh_kernel()(1.0)
    assert capsys.readouterr().err == ""
    with cli.compile_notice(defer=True):  # and does not leak into the next command
        cli.progress_line("x")
    assert capsys.readouterr().err.splitlines() == ["x"]


# ----------------------------------------------------------------------------- beyond the policy's observation


@pytest.mark.parametrize(
    ("text", "key"),
    [("max_joint_acceleration: [0.72, 2000.0, 0.72]\n", "max_joint_acceleration[1]"),
     ("servo: {kp: 15.0, kv: [15.0, 15.0, 20000.0]}\n", "servo.kv[2]"),
     ("rated_velocity: 150.0\n", "rated_velocity")],
)  # fmt: skip
def test_a_task_the_policy_cannot_observe_is_one_line_of_bad_input_naming_the_files_key(
    tmp_path, capsys, text, key
) -> None:
    """The analytical tuner takes it; the default method says which key and what to use instead,
    in one line (before the progress line), and writes nothing."""
    from mk3s_gym.config import load_task
    from mk3s_gym.core.layout import unobservable_feature

    task = write_task(tmp_path, CHAPTER + text)
    bad = unobservable_feature(load_task(str(task)))
    assert bad is not None and bad.key == key and abs(bad.value) > bad.limit
    out = tmp_path / "o"
    assert main(["tune", str(task), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    line = one_line(err)
    assert [ln for ln in err.strip().splitlines() if ln != COMPILE_NOTICE] == [line]
    assert f"{key} = " in line and "--method analytic" in line and not out.exists()
    assert unobservable_feature(experiment_task()) is None


def test_gymnasiums_out_of_date_notice_does_not_break_the_one_line_error(monkeypatch, capsys) -> None:
    """A command that makes a v0 env (train's default) and then finds a bad value: gymnasium's
    two-line deprecation notice must not come before the one-line error."""
    import warnings

    import gymnasium

    from mk3s_gym import cli

    def command(args) -> int:
        gymnasium.make("mk3s_gym/ChapterPath-v0")
        raise ValueError("x = 1 must be 2")

    monkeypatch.setattr(cli, "cmd_reproduce", command)
    with warnings.catch_warnings(record=True) as shown:  # what would go to stderr
        warnings.simplefilter("always")
        gymnasium.make("mk3s_gym/ChapterPath-v0")
        assert any("out of date" in str(w.message) for w in shown)  # the notice exists outside the CLI
        shown.clear()
        assert cli.main(["reproduce"]) == 2
    assert not [w for w in shown if "out of date" in str(w.message)]
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert err == ["mk3s: error: x = 1 must be 2"]


@pytest.mark.parametrize("ts", ["1.0e-300", "1.0e-30", "1.0e-9"])
def test_a_tiny_sample_time_is_refused_with_a_readable_sample_count(tmp_path, capsys, ts) -> None:
    """The refusal names the sample count; at 1e-300 s it has some 300 digits, written in
    scientific notation instead, so the line stays readable."""
    task = write_task(tmp_path, f"waypoints: [[0.35, 0.0, 0.1], [0.41, 0.1, 0.15]]\nsample_time: {ts}\n")
    out = tmp_path / "out"
    assert main(["simulate", str(task), "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert "sample_time" in line and len(line) < 300, line
    assert not out.exists()


@pytest.mark.parametrize("z", ["1.0e+200", "-1.0e+300", "1.0e+154"])
def test_a_coordinate_whose_square_overflows_is_one_line(tmp_path, capsys, z) -> None:
    """numpy's overflow warnings (from squaring the coordinate) must not come before the error."""
    import warnings

    task = write_task(tmp_path, f"waypoints: [[0.38, 0.05, {z}], [0.33, -0.05, 0.12]]\n")
    out = tmp_path / "out"
    with warnings.catch_warnings(record=True) as shown:  # what would go to stderr
        warnings.simplefilter("always")
        assert main(["simulate", str(task), "--out", str(out)]) == 2
    assert not [w for w in shown if issubclass(w.category, RuntimeWarning)]
    assert "unreachable" in one_line(capsys.readouterr().err)
    assert not out.exists()
