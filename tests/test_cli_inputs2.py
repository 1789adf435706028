"""More bad input (exit 2, one line, nothing written) and the messages around it: keys that are lists,
nesting too deep to parse, a directory where an output goes, tiny servo gains; the time column of
a fine sample time; advice given once."""

from __future__ import annotations

import os
import re
from types import SimpleNamespace

import numpy as np
import pytest
from clitools import one_line, write_task

from mk3s_gym.cli import main
from mk3s_gym.config import TASK_MINIMA, ConfigError, experiment_task, load_task, parse_task
from mk3s_gym.defaults import load_yaml
from mk3s_gym.io import MANIFEST, OutputDirError, taught_data_csv, time_format, write_outputs
from mk3s_gym.metrics import Metrics
from mk3s_gym.verdict import TUNE_ADVICE, judge

WAYPOINTS = "waypoints: [[0.33, -0.05, 0.12], [0.38, 0.05, 0.16], [0.31, 0.06, 0.26]]\n"
STAMP = 1_577_836_800_000_000_000  # 2020-01-01, to see that a refused run leaves a directory's times


# ----------------------------------------------------------------------------- 1. keys and nesting


@pytest.mark.parametrize("text, needle", [
    ("waypoints: {[0.33, -0.05, 0.12], [0.38, 0.05, 0.16], [0.31, 0.06, 0.26]}\n",
     "a key is a list ([0.33, -0.05, 0.12]) at line 1"),
    (WAYPOINTS + "? [a, b]\n: 3\n", "a key is a list (['a', 'b']) at line 2"),
    (WAYPOINTS + "servo: {? [a]: 1}\n", "a key is a list (['a']) at line 2"),
    (WAYPOINTS + "? {a: 1}\n: 3\n", "a key is a mapping ({'a': 1}) at line 2"),
])  # fmt: skip
def test_a_key_that_is_a_list_or_mapping_is_bad_input(tmp_path, capsys, text, needle) -> None:
    out = tmp_path / "o" / "x"
    assert main(["simulate", str(write_task(tmp_path, text)), "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith("mk3s: error: ") and needle in line and "keys are names such as waypoints" in line
    assert not (tmp_path / "o").exists()


def test_braces_for_a_list_say_to_use_brackets(tmp_path) -> None:
    with pytest.raises(ConfigError, match=re.escape("did you write {...} for a list? use [...]")):
        load_yaml("waypoints: {[0.33, -0.05, 0.12], [0.38, 0.05, 0.16]}\n", "t.yaml")


def test_a_fleet_with_a_list_key_is_bad_input_before_anything_runs(tmp_path, capsys) -> None:
    bad = write_task(tmp_path, "waypoints: {[0.33, -0.05, 0.12], [0.38, 0.05, 0.16], [0.31, 0.06, 0.26]}\n", "bad.yaml")
    good = write_task(tmp_path, WAYPOINTS, "good.yaml")
    out = tmp_path / "fleet"
    assert main(["tune", str(bad), str(good), "--method", "analytic", "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert str(bad) in line and "a key is a list" in line
    assert not out.exists()


@pytest.mark.parametrize("text", [
    "[" * 5000 + "]" * 5000 + "\n",
    "a: " + "{a: " * 3000 + "}" * 3000 + "\n",
    "- " * 3000 + "1\n",
])  # fmt: skip
def test_nesting_too_deep_to_parse_is_bad_input(tmp_path, capsys, text) -> None:
    out = tmp_path / "o"
    assert main(["simulate", str(write_task(tmp_path, text)), "--out", str(out)]) == 2
    assert "nested too deeply" in one_line(capsys.readouterr().err)
    assert not out.exists()


def test_a_tag_is_refused_as_a_tag_not_as_a_repeated_key() -> None:
    with pytest.raises(ConfigError) as exc:
        load_yaml('waypoints: !!python/object/apply:os.system ["echo hi"]\n', "t.yaml")
    msg = str(exc.value)
    assert "the tag !!python/object/apply:os.system at line 1 is not allowed" in msg
    assert "give each key once" not in msg and "plain YAML" in msg
    # A tagged value its constructor cannot convert is one line too, not a bare ValueError.
    with pytest.raises(ConfigError, match="t.yaml: a tagged value cannot be read"):
        load_yaml("waypoints: !!int abc\n", "t.yaml")
    with pytest.raises(ConfigError, match="given twice at line 2; give each key once"):
        load_yaml("a: 1\na: 2\n", "t.yaml")


def test_unknown_keys_of_several_types_are_named(tmp_path) -> None:
    data = load_yaml(WAYPOINTS + "1: 2\nfoo: 3\n", "t.yaml")
    with pytest.raises(ConfigError, match="unknown key 'foo'"):  # str and int keys do not sort together
        parse_task(data, "t.yaml")


# ----------------------------------------------------------------------------- 2. a directory where a file goes


@pytest.mark.parametrize("command, name", [
    (["simulate"], MANIFEST),
    (["simulate"], "metrics.json"),
    (["tune", "--method", "analytic"], "taught_data.csv"),
])  # fmt: skip
def test_a_directory_named_as_an_output_is_found_before_any_work(tmp_path, capsys, command, name) -> None:
    out = tmp_path / "man"
    (out / name).mkdir(parents=True)
    os.utime(out, ns=(STAMP, STAMP))
    task = write_task(tmp_path, WAYPOINTS)
    assert main([command[0], str(task), *command[1:], "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)  # no progress line: nothing ran
    assert f"{out / name} is a directory" in line and "give another directory" in line
    assert [p.name for p in out.iterdir()] == [name] and not any((out / name).iterdir())
    assert os.stat(out).st_mtime_ns == STAMP


def test_a_fleets_task_directory_holding_a_directory_output_leaves_nothing(tmp_path, capsys) -> None:
    a, b = write_task(tmp_path, WAYPOINTS, "a.yaml"), write_task(tmp_path, WAYPOINTS, "b.yaml")
    out = tmp_path / "fleet"
    (out / "b" / "tuned.csv").mkdir(parents=True)
    assert main(["tune", str(a), str(b), "--method", "analytic", "--out", str(out)]) == 2
    assert "tuned.csv is a directory" in one_line(capsys.readouterr().err)
    assert sorted(p.name for p in out.iterdir()) == ["b"]  # a/ was made by the check and removed again


def test_write_outputs_writes_nothing_when_a_target_is_a_directory(tmp_path) -> None:
    (tmp_path / "b.csv").mkdir()
    with pytest.raises(OutputDirError, match="b.csv is a directory"):
        write_outputs(tmp_path, {"a.csv": b"1\n", "b.csv": b"2\n"}, "test")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.csv"]  # neither a.csv nor the manifest


# ----------------------------------------------------------------------------- 3. the time column


def _times(ts: float, n: int = 2000) -> list[str]:
    t = np.arange(n, dtype=np.float64) * ts  # as pipeline's time grid
    run = SimpleNamespace(t=t, u=np.zeros((n, 3)))
    rows = taught_data_csv(run).splitlines()[1:]  # type: ignore[arg-type]
    return [r.split(",")[0] for r in rows]


@pytest.mark.parametrize("ts, first", [(1.5e-6, "0.0000015"), (1.0e-7, "0.0000001"), (2.5e-9, "0.0000000025")])
def test_a_fine_sample_time_gets_distinct_exact_times(ts, first) -> None:
    col = _times(ts)
    assert col[1] == first
    assert len(set(col)) == len(col)  # consecutive samples differ
    k = np.arange(len(col))
    assert np.array_equal(np.array([float(c) for c in col]), np.round(k * ts, len(first) - 2))


def test_the_default_sample_time_keeps_its_bytes() -> None:
    col = _times(1.0e-3, 5)
    assert col == ["0.000000", "0.001000", "0.002000", "0.003000", "0.004000"]
    assert time_format(np.arange(3) * 2.0e-3) == "%.6f" and time_format(np.zeros(1)) == "%.6f"


def test_a_sample_time_without_a_short_decimal_resolves_it() -> None:
    ts = 1.0e-3 / 3.0
    col = _times(ts, 50)
    assert len(set(col)) == 50
    assert max(abs(float(c) - i * ts) for i, c in enumerate(col)) <= 1e-6 * ts


# ----------------------------------------------------------------------------- 4. servo gains' lower bound


@pytest.mark.parametrize("servo, needle", [
    ("{kp: 1.0e-9, kv: 1.0e-9}", "servo.kp[0] = 1e-09 1/s"),
    ("{kp: 15.0, kv: [20.0, 0.005, 20.0]}", "servo.kv[1] = 0.005 1/s"),
])  # fmt: skip
def test_a_servo_gain_below_the_minimum_is_bad_input(tmp_path, capsys, servo, needle) -> None:
    out = tmp_path / "o"
    assert main(["simulate", str(write_task(tmp_path, WAYPOINTS + f"servo: {servo}\n")), "--out", str(out)]) == 2
    line = one_line(capsys.readouterr().err)
    assert needle in line and "out of range; give a value in [0.01, 1e+06] 1/s" in line
    assert not out.exists()


def test_the_minimum_gain_itself_is_accepted() -> None:
    assert TASK_MINIMA["servo.kp"] == TASK_MINIMA["servo.kv"] == (1.0e-2, "1/s")
    wp = [[0.33, -0.05, 0.12], [0.38, 0.05, 0.16], [0.31, 0.06, 0.26]]
    task = parse_task({"waypoints": wp, "servo": {"kp": 1.0e-2, "kv": 1.0e-2}}, "t")
    assert task.servo.kp == (1.0e-2,) * 3 and task.servo.kv == (1.0e-2,) * 3


# ----------------------------------------------------------------------------- 5. advice given once


def _metrics(**satisfies: bool) -> Metrics:
    return Metrics(
        cycle_time_s=5.0, planned_duration_s=4.8, max_contour_error_m=1.5e-3, rms_contour_error_m=0.1e-3,
        max_tracking_error_m=0.4e-3, max_speed_mps=0.2, max_joint_accel_radps2=[0.5, 0.5, 0.5],
        max_command_accel_radps2=[0.9, 0.5, 0.5], saturated_fraction=0.01,
        satisfies={"acceleration": True, "velocity": True, "tolerance": True, **satisfies},
    )  # fmt: skip


def test_advice_of_several_broken_constraints_names_each_alternative_once() -> None:
    cli_advice = {k: f"--method search, or {v}" for k, v in TUNE_ADVICE.items()}  # as mk3s tune builds it
    task = experiment_task()
    v = judge(task, _metrics(acceleration=False, velocity=False, tolerance=False), cli_advice)
    fix = v.message.split("to keep them: ", 1)[1]
    assert fix.count("--method search") == 1 and fix.count("lower corner velocities") == 1
    assert fix.startswith("--method search, or ") and "a looser tolerance" in fix and "(kp, kv)" in fix
    assert "higher rated_velocity" in fix and "; or" not in fix
    one = judge(task, _metrics(tolerance=False), cli_advice)  # one constraint: its text as written
    assert one.message.endswith(f"to keep it: {cli_advice['tolerance']}")


def test_tune_exit_3_says_each_fix_once(tmp_path, capsys) -> None:
    task = write_task(tmp_path, "waypoints: [[0.33,-0.05,0.12],[0.38,0.05,0.16],[0.31,0.06,0.26],[0.35,0.0,0.30]]\n"
                            "tolerance: 1.0e-6\n")  # fmt: skip
    assert main(["tune", str(task), "--method", "analytic", "--out", str(tmp_path / "o")]) == 3
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert "broken constraints" in line and "to keep them:" in line
    fix = line.split("to keep them: ", 1)[1]
    parts = fix.split(", or ")
    assert len(parts) == len(set(parts)) and fix.count("--method search") == 1


# ----------------------------------------------------------------------------- 6. messages


def test_a_straight_line_prints_no_empty_corner_list(tmp_path, capsys) -> None:
    task = write_task(tmp_path, "waypoints: [[0.33, -0.05, 0.12], [0.38, 0.05, 0.16]]\n")
    assert main(["simulate", str(task), "--out", str(tmp_path / "o")]) in (0, 3)
    err = capsys.readouterr().err
    assert "( m/s)" not in err and "analytical v_t" not in err


def test_a_corner_velocity_above_the_planned_speed_is_said_with_6_digits(tmp_path, capsys) -> None:
    task = write_task(tmp_path, WAYPOINTS + "corner_velocity: 0.149\n")
    assert main(["simulate", str(task), "--out", str(tmp_path / "o")]) == 2
    line = one_line(capsys.readouterr().err)
    assert "corner_velocity[0] = 0.149 m/s exceeds the planned rated velocity" in line
    bound = re.search(r"give a value in \(0, ([0-9.e+-]+)\] m/s", line)
    assert bound and len(bound.group(1).replace("0.", "", 1)) <= 6
    assert not re.search(r"\d\.\d{8,}", line)  # no unrounded float
    assert not (tmp_path / "o").exists()
    # The bound is rounded down: the value it names is one that passes, and it is within 6 digits.
    vplan = load_task(task).planning_rated_velocity
    assert float(bound.group(1)) <= vplan and vplan - float(bound.group(1)) <= 1e-5 * vplan


# ----------------------------------------------------------------------------- paths refused up front


@pytest.mark.parametrize("bad, needle", [
    ("waypoints: [[0.2, 0.0, 0.1], [-0.2, 0.0, 0.1], [-0.2, 0.1, 0.1]]\n", "passes through the base axis"),
    ("waypoints: [[-0.33, -0.05, 0.12], [-0.38, 0.05, 0.16], [-0.31, 0.06, 0.26]]\n", "joint 1's limit of +-180 deg"),
])  # fmt: skip
def test_a_fleet_refuses_a_path_through_the_base_axis_or_behind_it_before_tuning_any(tmp_path, capsys, bad,
                                                                                   needle) -> None:  # fmt: skip
    good = write_task(tmp_path, WAYPOINTS, "good.yaml")
    worse = write_task(tmp_path, bad, "bad.yaml")
    out = tmp_path / "fleet"
    assert main(["tune", str(good), str(worse), "--method", "analytic", "--workers", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    line = one_line(err)
    assert line.startswith(f"mk3s: error: {worse}: segment 0 (waypoints 0-1)") and needle in line
    assert not out.exists()
    assert main(["simulate", str(worse), "--out", str(out)]) == 2  # and alone, before any progress line
    assert needle in one_line(capsys.readouterr().err) and not out.exists()
