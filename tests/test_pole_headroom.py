"""The plan's headroom is the task file's poles'; tuned poles that need more are named in the advice."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from mk3s_gym.cli import main
from mk3s_gym.compensator import Poles
from mk3s_gym.config import experiment_task
from mk3s_gym.headroom import physics_headroom
from mk3s_gym.tasks import V1_TASK_PARAMS, random_task
from mk3s_gym.verdict import pole_headroom_advice

POLES = st.builds(Poles, st.floats(-900.0, -5.0), st.floats(-900.0, -5.0), st.floats(-1000.0, -5.0))


@settings(max_examples=30, deadline=None)
@given(poles=POLES)
def test_advice_iff_the_poles_need_a_larger_transient_gain_on_some_joint(poles: Poles) -> None:
    task = experiment_task()
    own = task.headroom.transient_gain
    # Their gain, from the headroom function itself on the task's path, not through the Task.
    need = dataclasses.replace(task, poles=poles).headroom.transient_gain
    direct = physics_headroom(
        task.servo.accel_limit, task.servo.kp, task.servo.kv, task.servo.ts, poles,
        *_points(task), task.arm, task.rated_velocity,
    ).transient_gain  # fmt: skip
    assert direct == need
    advice = pole_headroom_advice(task, poles)
    larger = [j for j in range(3) if need[j] > own[j] * (1 + 1e-9)]
    assert (advice is not None) == bool(larger)
    if advice is not None:
        worst = max(range(3), key=lambda j: need[j] / own[j])
        assert f"joint {worst + 1} " in advice and f"x{need[worst]:.3f}" in advice and f"x{own[worst]:.3f}" in advice
        assert f"mu1 = {poles.mu1:.6g}," in advice and f"gamma = {poles.gamma:.6g} 1/s" in advice
        assert " or " not in advice  # one alternative of the advice list, which splits at "or"


def _points(task):  # noqa: ANN001, ANN202
    from mk3s_gym.planner import path_points, polyline_corners

    return path_points(task.waypoints, polyline_corners(task.waypoints, task.tolerance, task.tolerance_margin))


def test_no_advice_for_the_task_s_own_poles_or_a_fixed_margin() -> None:
    task = experiment_task()
    assert pole_headroom_advice(task, task.poles) is None
    fast = Poles(-900.0, -900.0, -1000.0)
    assert pole_headroom_advice(task, fast) is not None
    fixed = dataclasses.replace(task, accel_margin=0.2, velocity_margin=0.05)
    assert fixed.headroom.source == "fixed" and pole_headroom_advice(fixed, fast) is None


def _task_file(path: Path, seed: int, poles: dict[str, float] | None = None) -> Path:
    t = random_task(seed, V1_TASK_PARAMS)
    doc = {
        "waypoints": t.waypoints.tolist(), "rated_velocity": t.rated_velocity, "tolerance": t.tolerance,
        "servo": {"kp": list(t.servo.kp), "kv": list(t.servo.kv)},
        "max_joint_acceleration": list(t.servo.accel_limit), "sample_time": t.servo.ts,
        **({"poles": poles} if poles else {}),
    }  # fmt: skip
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize("method", ["analytic", "policy"])
def test_following_the_pole_advice_keeps_the_constraints(tmp_path: Path, capsys, method: str) -> None:  # noqa: ANN001
    # A RandomPath-v1 task (22 corners) whose tuned poles overshoot more than the default ones the
    # plan leaves headroom for: (5) breaks, and the advice names the poles that fix it here.
    task = _task_file(tmp_path / "task.yaml", 7_000_000)
    assert main(["tune", str(task), "--method", method, "--out", str(tmp_path / "a")]) == 3
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("mk3s: broken constraint (5) joint acceleration") and "set the task file's poles" in err
    doc = json.loads((tmp_path / "a" / "settings.json").read_text())
    tuned = Poles(**doc["poles"])
    assert f"mu1 = {tuned.mu1:.6g}, mu2 = {tuned.mu2:.6g}, gamma = {tuned.gamma:.6g} 1/s" in err
    # As the advice says: the file's poles set to the tuned ones (as printed), tuned again.
    printed = {k: float(f"{v:.6g}") for k, v in doc["poles"].items()}
    fixed = _task_file(tmp_path / "fixed.yaml", 7_000_000, printed)
    assert main(["tune", str(fixed), "--method", method, "--out", str(tmp_path / "b")]) == 0
    again = json.loads((tmp_path / "b" / "settings.json").read_text())
    assert again["verified"] is True and all(again["metrics"]["satisfies"].values())
