"""Exit codes 0 / 2 / 3 and their one-line reasons, analytical v_t in simulate, long paths, the
per-corner report, the compile notice and the corner zooms."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mk3s_gym.cli import COMPILE_NOTICE, build_parser, compile_notice, main
from mk3s_gym.config import experiment_task, load_task
from mk3s_gym.metrics import Metrics
from mk3s_gym.servo import ServoParams
from mk3s_gym.verdict import SIMULATE_ADVICE, TUNE_ADVICE, judge

PATH = "waypoints: [[0.33, -0.05, 0.12], [0.38, 0.05, 0.16], [0.31, 0.06, 0.26]]\n"
#: 9 waypoints, 7 corners: more than the envs' (and the shipped policy's) 6.
ZIGZAG = "waypoints: [" + ", ".join(
    f"[{0.30 + 0.01 * i:.2f}, {-0.12 + 0.03 * i:.2f}, {0.19 if i % 2 else 0.15:.2f}]" for i in range(9)
) + "]\nrated_velocity: 0.1\ntolerance: 1.0e-3\n"  # fmt: skip


def _write(tmp_path: Path, name: str, body: str) -> Path:
    p = tmp_path / name
    p.write_text(body)
    return p


def _verdict_line(err: str) -> str:
    """The one stderr line of an exit 3 (progress lines are 'mk3s <command>: ...')."""
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("mk3s: ") and ln != COMPILE_NOTICE]
    assert len(lines) == 1, err
    assert lines[0] == err.strip().splitlines()[-1] and "Traceback" not in err
    return lines[0]


# ----------------------------------------------------------------------------- judge, unit level


def _metrics(**kw: object) -> Metrics:
    base = {
        "cycle_time_s": 5.0, "planned_duration_s": 4.8, "max_contour_error_m": 0.5e-3, "rms_contour_error_m": 0.1e-3,
        "max_tracking_error_m": 0.4e-3, "max_speed_mps": 0.1, "max_joint_accel_radps2": [0.5, 0.5, 0.5],
        "max_command_accel_radps2": [0.5, 0.5, 0.5], "saturated_fraction": 0.0,
        "satisfies": {"acceleration": True, "velocity": True, "tolerance": True},
    }  # fmt: skip
    base.update(kw)
    return Metrics(**base)  # type: ignore[arg-type]


def test_judge_passes_a_run_that_keeps_the_constraints() -> None:
    v = judge(experiment_task(), _metrics(), TUNE_ADVICE)
    assert v.ok and v.message is None and v.broken == ()


def test_judge_names_each_broken_constraint_its_size_and_the_fix() -> None:
    task = experiment_task()  # limits 0.72 rad/s^2, v_r 0.15 m/s, rho 1 mm
    v = judge(task, _metrics(max_contour_error_m=1.5e-3, satisfies={"acceleration": True, "velocity": True,
                                                                    "tolerance": False}), TUNE_ADVICE)  # fmt: skip
    assert not v.ok and v.broken == ("tolerance",)
    assert "(7) tolerance" in v.message and "1.5 mm vs rho 1 mm (+50 %)" in v.message
    assert TUNE_ADVICE["tolerance"] in v.message and "\n" not in v.message
    sat = _metrics(saturated_fraction=0.0653, max_command_accel_radps2=[0.9, 0.5, 0.8],
                   satisfies={"acceleration": False, "velocity": True, "tolerance": True})  # fmt: skip
    v = judge(task, sat, SIMULATE_ADVICE.format(task="t.yaml"))
    assert "(5) joint acceleration: 6.53 % of samples saturate" in v.message
    assert "joint 1 0.9 vs 0.72 rad/s^2" in v.message and "joint 3 0.8 vs 0.72" in v.message
    assert "joint 2" not in v.message and "mk3s tune t.yaml" in v.message


def test_judge_fails_a_task_without_headroom_even_when_the_run_passes() -> None:
    task = experiment_task()
    servo = ServoParams(kp=(40.0,) * 3, kv=(40.0,) * 3, accel_limit=task.servo.accel_limit, ts=2.0e-3)
    slow = dataclasses.replace(task, servo=servo)
    assert not slow.headroom.feasible
    v = judge(slow, _metrics(), TUNE_ADVICE)
    assert not v.ok and v.broken == ("headroom",)
    assert v.message.startswith("no setting is sure to keep the constraints ((5) joint acceleration)")
    assert slow.headroom.reason in v.message and "this run kept (5)-(7)" in v.message


def test_a_headroom_the_speed_overshoot_rules_out_is_labelled_as_speed() -> None:
    from mk3s_gym.headroom import SPEED_OVERSHOOT_REASON

    task = experiment_task()
    servo = ServoParams(kp=task.servo.kp, kv=task.servo.kv, accel_limit=(100.0,) * 3, ts=task.servo.ts)
    # The environments' rule: a task file's would trade some of that acceleration for speed.
    fast = dataclasses.replace(task, servo=servo, trade_acceleration=False)
    h = fast.headroom
    assert not h.feasible and h.reason.startswith(SPEED_OVERSHOOT_REASON) and h.constraint == "(6) speed"
    message = judge(fast, _metrics(), TUNE_ADVICE).message
    assert message.startswith("no setting is sure to keep the constraints ((6) speed)")
    assert task.headroom.constraint is None


# ----------------------------------------------------------------------------- exit codes of the CLI


def test_exit_3_simulate_breaks_a_constraint(tmp_path, capsys) -> None:
    task = _write(tmp_path, "fast.yaml", PATH + "rated_velocity: 0.1\ncorner_velocity: 0.09\ntolerance: 2.0e-3\n")
    out = tmp_path / "out"
    assert main(["simulate", str(task), "--out", str(out)]) == 3
    line = _verdict_line(capsys.readouterr().err)
    assert line.startswith("mk3s: broken constraint") and "(5) joint acceleration" in line
    assert "% of samples saturate" in line and "vs 0.72 rad/s^2" in line and f"mk3s tune {task}" in line
    doc = json.loads((out / "metrics.json").read_text())  # the files are written all the same
    assert doc["verdict"]["exit_code"] == 3 and doc["verdict"]["run"] == "proposed"
    assert doc["verdict"]["message"] == line.removeprefix("mk3s: ")
    assert (out / "proposed.csv").exists() and (out / "fig7_paths.png").exists()


def test_exit_3_tune_on_a_task_no_setting_can_run(tmp_path, capsys) -> None:
    task = _write(tmp_path, "slow.yaml", PATH + "servo: {kp: 40.0, kv: 40.0}\nsample_time: 2.0e-3\n")
    out = tmp_path / "out"
    assert main(["tune", str(task), "--method", "analytic", "--out", str(out)]) == 3
    line = _verdict_line(capsys.readouterr().err)
    assert line.startswith("mk3s: no setting is sure to keep the constraints") and "shorter sample time" in line
    doc = json.loads((out / "settings.json").read_text())
    assert doc["verdict"]["broken"][0] == "headroom" and (out / "taught_data.csv").exists()
    assert json.loads((out / "metrics.json").read_text())["headroom"]["feasible"] is False


def test_exit_3_policy_on_a_task_no_setting_can_run(tmp_path, capsys) -> None:
    task = _write(tmp_path, "slow.yaml", PATH + "servo: {kp: 40.0, kv: 40.0}\nsample_time: 2.0e-3\n")
    out = tmp_path / "out"
    assert main(["tune", str(task), "--method", "policy", "--out", str(out)]) == 3
    line = _verdict_line(capsys.readouterr().err)
    assert line.startswith("mk3s: no setting is sure to keep the constraints")
    doc = json.loads((out / "settings.json").read_text())
    # 1 or 4 simulations, or one more for the proposal's step-up
    assert doc["verified"] is False and doc["simulations"] in (1, 2, 4, 5) and doc["verdict"]["exit_code"] == 3
    assert (out / "taught_data.csv").exists()


def test_exit_2_policy_on_more_corners_than_it_takes(tmp_path, capsys) -> None:
    from mk3s_gym.policy import SHIPPED_POLICY_V0  # a fixed-K policy: at most 6 corners

    task = _write(tmp_path, "zigzag.yaml", ZIGZAG)
    out = tmp_path / "out"
    assert main(["tune", str(task), "--method", "policy", "--model", str(SHIPPED_POLICY_V0), "--out", str(out)]) == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln != COMPILE_NOTICE]
    assert len(err) == 1 and err[0].startswith("mk3s: error:")
    assert "7 corners" in err[0] and "at most 6" in err[0] and "--method analytic" in err[0]
    assert not out.exists()


def test_the_shipped_policy_tunes_a_path_of_seven_corners(tmp_path, capsys) -> None:
    task = _write(tmp_path, "zigzag.yaml", ZIGZAG)
    out = tmp_path / "out"
    code = main(["tune", str(task), "--out", str(out)])
    assert code in (0, 3) and "Traceback" not in capsys.readouterr().err
    doc = json.loads((out / "settings.json").read_text())
    assert len(doc["corner_velocity"]) == 7 and doc["verdict"]["exit_code"] == code == (0 if doc["verified"] else 3)


def test_search_tunes_a_path_of_seven_corners(tmp_path, capsys) -> None:
    task = _write(tmp_path, "zigzag.yaml", ZIGZAG)
    out = tmp_path / "out"
    code = main(["tune", str(task), "--method", "search", "--generations", "1", "--popsize", "1", "--out", str(out)])
    err = capsys.readouterr().err
    assert code in (0, 3) and "Traceback" not in err
    doc = json.loads((out / "settings.json").read_text())
    assert len(doc["corner_velocity"]) == 7 and all(v > 0 for v in doc["corner_velocity"])
    assert doc["verdict"]["exit_code"] == code


def test_simulate_without_corner_velocity_runs_the_analytical_vt(tmp_path, capsys) -> None:
    from mk3s_gym.analytic import analytic_corner_velocity

    task_file = _write(tmp_path, "nocv.yaml", PATH + "rated_velocity: 0.1\ntolerance: 2.0e-3\n")
    out = tmp_path / "out"
    assert main(["simulate", str(task_file), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "gives no corner_velocity; using each corner's analytical v_t" in err
    task = load_task(task_file)
    assert not task.corner_velocity_given
    vt = analytic_corner_velocity(task)
    doc = json.loads((out / "metrics.json").read_text())
    proposed = doc["methods"]["proposed"]
    assert proposed["corner_velocity_source"] == "analytic"
    assert proposed["corner_velocity_mps"] == pytest.approx(list(vt), rel=1e-15)
    assert vt[0] != pytest.approx(task.corner_velocity[0])  # not the placeholder
    assert doc["verdict"] == {"run": "proposed", "ok": True, "broken": [], "message": None, "exit_code": 0}
    # The per-corner and per-line report, and the headroom.
    assert doc["headroom"] == json.loads(json.dumps(task.headroom.to_dict()))
    (corner,) = proposed["corners"]
    assert corner["index"] == 1 and corner["requested_vt_mps"] == pytest.approx(vt[0])
    assert 0 < corner["arc_speed_mps"] <= corner["requested_vt_mps"] * (1 + 1e-12)
    assert 0 < corner["deviation_m"] <= task.tolerance
    assert 0 < corner["max_contour_error_m"] <= proposed["max_contour_error_m"]
    lines = proposed["lines"]
    assert [(ln["start"], ln["end"]) for ln in lines] == [("start", "corner-1"), ("corner-1", "end")]
    for ln in lines:
        assert ln["profile"] == ("profile" in ln["pieces"])
        assert set(ln["pieces"]) <= {"forward", "middle", "reverse", "profile"}
        assert 0 < ln["peak_planned_speed_mps"] <= task.rated_velocity
        assert 0 < ln["peak_simulated_speed_mps"] <= proposed["max_speed_mps"]
    assert "corners" not in doc["methods"]["conventional"]  # no plan, no arcs


# ----------------------------------------------------------------------------- help texts


@pytest.mark.parametrize("command", ["reproduce", "simulate", "tune"])
def test_help_documents_the_exit_codes_and_states_figures_not_targets(command, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([command, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "exit codes:" in text and "  0  done" in text and "  2  bad input" in text
    if command != "reproduce":
        assert "  3  done and the files are written, but the result breaks a constraint" in text
    low = text.lower()
    assert "issue" not in low and "target" not in low
    if command == "tune":
        assert "backed off toward the analytical" in " ".join(text.split()) and "verified" in text


# ----------------------------------------------------------------------------- the compile notice


def test_the_compile_notice_is_printed_when_numba_compiles(capsys) -> None:
    import numba

    with compile_notice():
        numba.njit(lambda x: x + 1)(1)  # a new function: a real compilation
        numba.njit(lambda x: x + 2)(1)
    assert capsys.readouterr().err.count(COMPILE_NOTICE) == 1  # once per run


def test_no_compile_notice_on_a_warm_run(tmp_path) -> None:
    task = _write(tmp_path, "task.yaml", PATH + "rated_velocity: 0.1\ncorner_velocity: 0.01\ntolerance: 2.0e-3\n")
    args = ["simulate", str(task), "--out", str(tmp_path / "out")]
    assert main(args) == 0  # compiles and caches whatever is not in numba's cache yet
    res = subprocess.run([sys.executable, "-m", "mk3s_gym.cli", *args], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert COMPILE_NOTICE not in res.stderr and "numba" not in res.stderr  # the path itself may say "compile"


# ----------------------------------------------------------------------------- the corner zooms


def _corner_path(beta_deg: float) -> np.ndarray:
    b = np.array([0.35, 0.0, 0.15])
    turn = math.radians(180.0 - beta_deg)
    return np.array([b - [0.08, 0.0, 0.0], b, b + 0.08 * np.array([math.cos(turn), math.sin(turn), 0.0])])


@pytest.mark.parametrize(("beta_deg", "to_scale"), [(15.0, True), (90.0, True), (179.0, False)])
def test_each_corner_window_holds_its_arc_and_the_tube(beta_deg, to_scale) -> None:
    from mk3s_gym.planner import polyline_corners
    from mk3s_gym.plots import corner_window

    wp, rho = _corner_path(beta_deg), 1.0e-3
    (g,) = polyline_corners(wp, rho, 0.2)
    win = corner_window(g, wp, rho)
    arc = win.project(g.point(np.linspace(0.0, g.angle, 401)))
    assert np.all(arc >= win.lo) and np.all(arc <= win.hi)  # the whole arc is in view
    assert np.all(win.lo <= -1e3 * rho) and np.all(win.hi >= 1e3 * rho)  # and the tube at the waypoint
    assert win.to_scale == to_scale
    extent = np.ptp(np.vstack([arc, [0.0, 0.0]]), axis=0)  # the arc and the waypoint (mm)
    assert np.all(win.hi - win.lo <= 1.2 * (extent + 4e3 * rho))  # sized to them, not a fixed span


def test_fig7_has_the_overview_and_one_panel_per_real_corner(tmp_path) -> None:
    from mk3s_gym.pipeline import run_proposed
    from mk3s_gym.plots import paths_figure

    wp = np.array([[0.30 + 0.01 * i, -0.12 + 0.03 * i, 0.19 if i % 2 else 0.15] for i in range(9)])
    wp = np.insert(wp, 1, 0.5 * (wp[0] + wp[1]), axis=0)  # a collinear waypoint: no arc, no panel
    task = dataclasses.replace(experiment_task(), waypoints=wp, corner_velocity=(0.01,) * 8, rated_velocity=0.1)
    fig = paths_figure({"proposed": run_proposed(task)}, task)
    assert len(fig.axes) == 1 + 7
    titles = [ax.get_title() for ax in fig.axes[1:]]
    assert [t.split(":")[0] for t in titles] == [f"corner {k}" for k in range(2, 9)]


def test_tune_without_corner_velocity_where_the_servo_lowers_v_plan_below_the_placeholder(tmp_path, capsys) -> None:
    # v_r = 0.021 m/s is above the placeholder's 0.02 m/s, but the held taught data of a 4 ms servo
    # leaves v_plan = 0.0196 m/s: the file gave no speeds, so tune must still run (not exit 2).
    task_file = _write(tmp_path, "slow.yaml", PATH + "rated_velocity: 0.021\nsample_time: 4.0e-3\n"
                       "servo: {kp: [40.0, 40.0, 40.0], kv: [40.0, 40.0, 40.0]}\n")  # fmt: skip
    task = load_task(task_file)
    assert task.planning_rated_velocity < 0.02 < task.rated_velocity
    out = tmp_path / "out"
    code = main(["tune", str(task_file), "--method", "analytic", "--out", str(out)])
    err = capsys.readouterr().err
    assert code in (0, 3) and "Traceback" not in err, err
    doc = json.loads((out / "settings.json").read_text())
    assert all(0 < v <= task.planning_rated_velocity for v in doc["corner_velocity"])
    assert all(0 < v <= task.planning_rated_velocity for v in doc["hand_picked"]["corner_velocity"])


def test_a_strong_arms_task_file_tunes_within_the_constraints(tmp_path, capsys) -> None:
    """At 30 rad/s^2 the full derived limits leave no usable speed (exit 3 before the trade); the
    task file's plan trades acceleration for speed and keeps (5)-(7), faster than at 10 rad/s^2."""
    times = {}
    for a in (10.0, 30.0):
        task = _write(tmp_path, f"a{a:g}.yaml", PATH + f"max_joint_acceleration: {a}\n")
        out = tmp_path / f"out{a:g}"
        assert main(["tune", str(task), "--method", "analytic", "--out", str(out)]) == 0, capsys.readouterr().err
        doc = json.loads((out / "metrics.json").read_text())
        assert doc["headroom"]["feasible"] and doc["headroom"]["velocity_margin"] <= 0.5
        times[a] = json.loads((out / "settings.json").read_text())["metrics"]["cycle_time_s"]
    assert times[30.0] <= times[10.0] * 1.01
