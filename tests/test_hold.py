"""Tests for mk3s_gym.hold: the arm after the taught data ends, holding its last sample.

Cross-checks: the linear hold against python-control's continuous response of the servo loop;
properties: a run that ends settled holds still, an offset from the held value is reported by
size and a long-sample-time task whose Tustin filter still rings makes `mk3s tune` exit 3.
"""

from __future__ import annotations

import dataclasses
import json

import control
import numpy as np
import pytest
from clitools import write_task
from hypothesis import given, settings
from hypothesis import strategies as st

from mk3s_gym.arm import fk
from mk3s_gym.cli import main
from mk3s_gym.config import experiment_task
from mk3s_gym.hold import hold_response
from mk3s_gym.metrics import polyline_distance
from mk3s_gym.pipeline import run_proposed


@pytest.fixture(scope="module")
def chapter_run():
    task = experiment_task()
    return task, run_proposed(task)


def test_the_chapters_run_ends_settled_and_its_hold_keeps_everything(chapter_run) -> None:
    task, run = chapter_run
    h = hold_response(task, run.u, run.response.th, run.response.thd)
    assert h.ok and h.at_rest and not h.saturated
    # At rest at fk(u[-1]): the held value is where the joints end.
    assert h.rest_error_m == pytest.approx(float(np.linalg.norm(fk(run.u[-1], task.arm) - task.waypoints[-1])))
    assert h.rest_error_m < 1e-6 and h.max_contour_error_m <= run.metrics.max_contour_error_m + 1e-9


@settings(max_examples=20, deadline=None)
@given(
    offset=st.lists(st.floats(-2e-3, 2e-3), min_size=3, max_size=3),
    kp=st.floats(2.0, 40.0),
    kv=st.floats(2.0, 40.0),
)
def test_the_linear_hold_matches_python_control(chapter_run, offset, kp, kv) -> None:
    """Joints offset from the held value, at rest, on a servo that does not saturate: each joint is
    the step response of Kp Kv / (s^2 + Kv s + Kp Kv) (python-control, continuous); the hold's
    largest contour error equals the one of that response, sampled at the same instants."""
    base, run = chapter_run
    servo = dataclasses.replace(base.servo, kp=(kp,) * 3, kv=(kv,) * 3, accel_limit=(1e3,) * 3)
    task = dataclasses.replace(base, servo=servo)
    u_end = run.u[-1]
    th0 = u_end + np.asarray(offset)
    h = hold_response(task, run.u, np.vstack([run.response.th[:-1], th0]), np.vstack([run.response.thd[:-1], 0 * th0]))
    assert h.at_rest and not h.saturated
    loop = control.tf([kp * kv], [1.0, kv, kp * kv])
    t = np.arange(int(round(h.seconds / servo.ts)) + 1) * servo.ts
    _, step = control.step_response(loop, t)
    q = th0[None, :] + np.outer(step, u_end - th0)
    e = float(np.max(polyline_distance(fk(q, task.arm), np.asarray(task.waypoints))))
    assert h.max_contour_error_m == pytest.approx(e, rel=1e-6, abs=1e-9)


def test_a_joint_left_away_from_the_held_value_is_reported_by_its_rest_distance(chapter_run) -> None:
    """The hold ends where u[-1] puts the arm, not at th[-1]: a last taught value 10 mrad off the
    end pose leaves the arm millimetres from the final waypoint, beyond the tolerance."""
    task, run = chapter_run
    u = run.u.copy()
    u[-1] += 1e-2
    h = hold_response(task, u, run.response.th, run.response.thd)
    assert h.at_rest and not h.satisfies["end"] and not h.ok
    assert h.rest_error_m == pytest.approx(float(np.linalg.norm(fk(u[-1], task.arm) - task.waypoints[-1])))
    assert h.rest_error_m > task.tolerance


RINGING = """waypoints: [[0.3, -0.15, 0.15], [0.3, 0.15, 0.15]]
rated_velocity: 0.1
servo: {kp: 5.0, kv: 5.0}
sample_time: 0.05
max_joint_acceleration: 5.0
"""


def test_tune_exits_3_when_the_taught_data_ends_still_ringing(tmp_path, capsys) -> None:
    """At a 50 ms sample time the tuned poles' Tustin filter rings near z = -1 past the settling
    time: the written data would leave the arm centimetres short of the end (exit 3, files written)."""
    task = write_task(tmp_path, RINGING)
    out = tmp_path / "out"
    assert main(["tune", str(task), "--method", "analytic", "--out", str(out)]) == 3
    err = capsys.readouterr().err
    line = err.strip().splitlines()[-1]  # after the progress lines ('mk3s tune: ...'), the verdict's one line
    assert [ln for ln in err.splitlines() if ln.startswith("mk3s: ")] == [line] and "Traceback" not in err
    assert "taught data ends before the compensator's output has settled" in line and "final waypoint" in line
    doc = json.loads((out / "settings.json").read_text())
    assert "hold" in doc["verdict"]["broken"] and doc["verdict"]["exit_code"] == 3
    assert (out / "taught_data.csv").is_file()
