"""Bad command lines and task files: exit 2, one stderr line naming the value and what is valid,
before any work, nothing written; and the defaults that need no argument."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from mk3s_gym.cli import COMPILE_NOTICE, main
from mk3s_gym.config import ConfigError, load_task, parse_task
from mk3s_gym.pipeline import MAX_KEPT_SAMPLES

WAYPOINTS = "waypoints: [[0.33, -0.05, 0.12], [0.38, 0.05, 0.16], [0.31, 0.06, 0.26]]\n"


def _one_line(err: str) -> str:
    # The one-time notice that numba is compiling (a fresh cache) is not the error.
    lines = [ln for ln in err.strip().splitlines() if ln.strip() and ln != COMPILE_NOTICE]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def _task(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "task.yaml"
    p.write_text(WAYPOINTS + text)
    return p


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["tune", "--method", "search", "--generations", "0"], "--generations"),
        (["tune", "--method", "search", "--popsize", "100000000"], "--popsize"),
        (["tune", "--method", "bogus"], "--method"),
        (["tune", "--seed", "1.5"], "--seed"),
        (["tune", "--method", "analytic", "--robust", "1.0"], "--robust"),
        (["evaluate", "--episodes", "0"], "--episodes"),
        (["train", "--total-timesteps", "0"], "--total-timesteps"),
    ],
)
def test_a_usage_error_is_one_line(capsys, argv, needle) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"mk3s {argv[0]}: error:") and needle in line


def test_mk3s_alone_shows_the_commands(capsys) -> None:
    assert main([]) == 0
    out = capsys.readouterr().out
    assert "tune" in out and "simulate" in out


@pytest.mark.parametrize("text, needle", [
    ("sample_time: 1.0e-9\n", "sample_time"),
    ("rated_velocity: 1.0e-5\ncorner_velocity: 5.0e-6\n", "rated_velocity"),
])  # fmt: skip
@pytest.mark.parametrize("method", ["policy", "analytic", "search"])
def test_a_run_too_long_to_write_is_bad_input_found_at_once(tmp_path, capsys, text, needle, method) -> None:
    out = tmp_path / "out"
    t0 = time.perf_counter()
    assert main(["tune", str(_task(tmp_path, text)), "--method", method, "--out", str(out)]) == 2
    assert time.perf_counter() - t0 < 30  # checked before any simulation
    line = _one_line(capsys.readouterr().err)
    assert str(MAX_KEPT_SAMPLES) in line and needle in line
    assert not out.exists()


@pytest.mark.parametrize("command", ["tune", "simulate"])
def test_a_run_that_fits_at_v_r_but_not_at_the_planned_speed_is_found_before_any_run(
    tmp_path, capsys, monkeypatch, command
) -> None:
    # The lines run at v_plan = v_r (1 - velocity_margin), not at v_r: a check at v_r alone lets a fleet
    # tune its other tasks before this one fails (and a file without corner speeds is told to raise them).
    import mk3s_gym.cli as cli

    wp = np.array(yaml.safe_load(WAYPOINTS)["waypoints"])
    length = float(np.linalg.norm(np.diff(wp, axis=0), axis=1).sum())
    v_r = length / (0.75 * MAX_KEPT_SAMPLES * 1.0e-3)  # 3/4 of the samples at v_r; 3/2 at v_plan = v_r / 2
    bad = _task(tmp_path, f"rated_velocity: {v_r!r}\nvelocity_margin: 0.5\nsample_time: 1.0e-3\n")
    called = []
    monkeypatch.setattr(cli, "tune_task", lambda job: called.append(job))
    monkeypatch.setattr(cli, "_run_methods", lambda *a, **k: called.append(a))
    out = tmp_path / "out"
    if command == "tune":
        good = tmp_path / "good.yaml"
        good.write_text(WAYPOINTS)
        argv = ["tune", str(good), str(bad), "--method", "analytic", "--workers", "1", "--out", str(out)]
    else:
        argv = ["simulate", str(bad), "--out", str(out)]
    assert main(argv) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(MAX_KEPT_SAMPLES) in line and "planned rated velocity" in line and "given" not in line, line
    assert not called and not out.exists()


def test_an_unreachable_ray_address_is_bad_input(tmp_path, capsys) -> None:
    pytest.importorskip("ray")
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    a, b = _task(tmp_path, ""), tmp_path / "b.yaml"
    b.write_text(a.read_text())
    out = tmp_path / "fleet"
    t0 = time.perf_counter()
    rc = main(["tune", str(a), str(b), "--method", "analytic", "--ray", f"127.0.0.1:{port}", "--out", str(out)])
    assert rc == 2 and time.perf_counter() - t0 < 60
    assert f"127.0.0.1:{port}" in _one_line(capsys.readouterr().err)
    assert not out.exists()


@pytest.mark.parametrize("address", ["ray://", "ray://:10001", "ray://host", "ray://host:port"])
def test_a_ray_client_address_without_host_and_port_is_bad_input_at_once(tmp_path, capsys, address) -> None:
    # Ray's client would retry such an address for half a minute, printing gRPC's resolver errors.
    pytest.importorskip("ray")
    a, b = _task(tmp_path, ""), tmp_path / "b.yaml"
    b.write_text(a.read_text())
    out = tmp_path / "fleet"
    t0 = time.perf_counter()
    rc = main(["tune", str(a), str(b), "--method", "analytic", "--ray", address, "--out", str(out)])
    assert rc == 2 and time.perf_counter() - t0 < 10
    assert "ray://HOST:PORT" in _one_line(capsys.readouterr().err)
    assert not out.exists()


@pytest.mark.parametrize("via", ["cluster file", "RAY_ADDRESS"])
def test_ray_auto_at_a_dead_cluster_is_bad_input_at_once(tmp_path, capsys, monkeypatch, via) -> None:
    # 'auto' resolves to RAY_ADDRESS or the cluster file the last 'ray start' left; when that head is
    # gone, ray.init retries for minutes (then aborts in C++): the address must be probed first.
    pytest.importorskip("ray")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("RAY_TMPDIR", str(tmp_path))
    if via == "RAY_ADDRESS":
        monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{port}")
    else:
        (tmp_path / "ray").mkdir()
        (tmp_path / "ray" / "ray_current_cluster").write_text(f"127.0.0.1:{port}\n")
    a, b = _task(tmp_path, ""), tmp_path / "b.yaml"
    b.write_text(a.read_text())
    out = tmp_path / "fleet"
    t0 = time.perf_counter()
    rc = main(["tune", str(a), str(b), "--method", "analytic", "--ray", "auto", "--out", str(out)])
    assert rc == 2 and time.perf_counter() - t0 < 60
    line = _one_line(capsys.readouterr().err)
    assert "auto" in line and f"127.0.0.1:{port}" in line and via in line
    assert not out.exists()


@pytest.mark.parametrize("command", [["evaluate", "--episodes", "1"], ["train", "--total-timesteps", "8"]])
def test_evaluate_and_train_check_out_before_any_work(tmp_path, capsys, command) -> None:
    pytest.importorskip("stable_baselines3")
    f = tmp_path / "afile"
    f.write_text("taken")
    t0 = time.perf_counter()
    assert main([*command, "--out", str(f)]) == 2
    assert time.perf_counter() - t0 < 30
    assert "existing file" in _one_line(capsys.readouterr().err)
    assert f.read_text() == "taken"


@pytest.mark.parametrize("out", ["", "   "])
def test_an_empty_out_is_bad_input(tmp_path, capsys, monkeypatch, out) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["tune", "--method", "analytic", "--out", out]) == 2
    assert "empty" in _one_line(capsys.readouterr().err)
    assert list(tmp_path.iterdir()) == []


def test_model_without_the_policy_method_is_bad_input(tmp_path, capsys) -> None:
    assert main(["tune", "--method", "analytic", "--model", "x.npz", "--out", str(tmp_path / "o")]) == 2
    assert "--model" in _one_line(capsys.readouterr().err)


def test_a_key_given_twice_is_an_error(tmp_path) -> None:
    p = _task(tmp_path, "tolerance: 1.0e-3\ntolerance: 2.0e-3\n")
    with pytest.raises(ConfigError, match="'tolerance' is given twice at line 3"):
        load_task(p)


def test_a_file_that_is_not_text_names_itself(tmp_path) -> None:
    p = tmp_path / "binary.yaml"
    p.write_bytes(b"\xff\xfe\x00waypoints")
    with pytest.raises(ConfigError, match="binary.yaml: not a UTF-8 text file"):
        load_task(p)


def test_conventional_velocity_above_rated_is_rejected_only_when_given() -> None:
    base = {"waypoints": [[0.33, -0.05, 0.12], [0.38, 0.05, 0.16], [0.31, 0.06, 0.26]]}
    with pytest.raises(ConfigError, match="conventional_velocity = 5.0 m/s exceeds rated_velocity"):
        parse_task({**base, "conventional_velocity": 5.0}, "task")
    slow = parse_task({**base, "rated_velocity": 0.01}, "task")  # the defaults' 0.02 and 0.05 m/s are not the user's
    assert slow.rated_velocity == 0.01 and all(v <= 0.01 for v in slow.corner_velocity)
    assert slow.conventional_velocity == 0.01  # the baseline never runs above v_r
    assert parse_task({**base, "rated_velocity": 0.2}, "task").conventional_velocity == 0.05


def test_simulate_runs_with_no_task(tmp_path, capsys) -> None:
    out = tmp_path / "sim"
    assert main(["simulate", "--out", str(out)]) in (0, 3)  # the chapter's hand-picked settings saturate
    assert (out / "metrics.json").is_file()


@pytest.mark.parametrize("kind", ["directory", "yaml"])
def test_a_model_that_is_not_a_policy_file_says_so(tmp_path, capsys, kind) -> None:
    model = tmp_path / "m"
    if kind == "directory":
        model.mkdir()
    else:
        model = tmp_path / "m.yaml"
        model.write_text(WAYPOINTS)
    assert main(["tune", "--model", str(model), "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(model) in line and ("is a directory" if kind == "directory" else "not a policy file") in line
    assert "pickle" not in line


@pytest.mark.parametrize("option", ["--generations", "--popsize", "--seed"])
def test_a_search_option_with_another_method_is_bad_input(tmp_path, capsys, option) -> None:
    assert main(["tune", "--method", "analytic", option, "3", "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert option in line and "--method search" in line
    assert not (tmp_path / "o").exists()


def test_ray_with_one_task_is_bad_input(tmp_path, capsys) -> None:
    assert main(["tune", str(_task(tmp_path, "")), "--ray", "auto", "--out", str(tmp_path / "o")]) == 2
    assert "--ray runs a fleet" in _one_line(capsys.readouterr().err)


@pytest.mark.parametrize("text, needle", [
    ("max_joint_acceleration: 1.0e+300\n", "max_joint_acceleration"),
    ("sample_time: 1.0e+300\n", "sample_time"),
    ("poles: {gamma: -1.0e+300}\n", "poles.gamma"),
    ("poles: {mu1: -1.0e-300}\n", "poles.mu1"),
    ("robot: {links: [1.0e+300, 0.25, 0.25]}\n", "robot.links"),
    ("tolerance: 1.0e+6\n", "tolerance"),
    ("servo: {kp: 15.0, kv: 1.0e+300}\n", "servo.kv"),
    ("rated_velocity: 1.0e+300\n", "rated_velocity"),
])  # fmt: skip
def test_a_wild_magnitude_is_named_not_an_overflow(tmp_path, capsys, text, needle) -> None:
    out = tmp_path / "out"
    assert main(["simulate", str(_task(tmp_path, text)), "--out", str(out)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert needle in line and "out of range" in line
    assert not out.exists()


@pytest.mark.parametrize("text, needle", [
    ("corner_velocity: [1.0e-12]\n", "corner_velocity"),
    ("conventional_velocity: 1.0e-9\n", "conventional_velocity"),
    ("rated_velocity: 1.0e+3\ncorner_velocity: [1.0e+2]\n", "too short"),
])  # fmt: skip
@pytest.mark.parametrize("command", ["simulate", "tune"])
def test_speeds_that_cannot_run_are_found_before_anything_runs_and_the_directory_is_untouched(
    tmp_path, capsys, text, needle, command
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("an earlier file")
    stamp = 1_577_836_800_000_000_000  # 2020-01-01
    import os

    os.utime(out, ns=(stamp, stamp))
    argv = [command, str(_task(tmp_path, text)), "--out", str(out)]
    argv += ["--method", "analytic"] if command == "tune" else []
    assert main(argv) == 2
    assert needle in _one_line(capsys.readouterr().err)
    assert os.stat(out).st_mtime_ns == stamp and sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_workers_without_a_fleet_is_bad_input(tmp_path, capsys) -> None:
    out = tmp_path / "out"
    assert main(["tune", str(_task(tmp_path, "")), "--method", "analytic", "--workers", "2", "--out", str(out)]) == 2
    assert "--workers" in _one_line(capsys.readouterr().err)
    assert not out.exists()


def test_train_rejects_an_empty_out(tmp_path, capsys, monkeypatch) -> None:
    pytest.importorskip("stable_baselines3")
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--out", ""]) == 2
    assert "--out" in _one_line(capsys.readouterr().err)
    assert list(tmp_path.iterdir()) == []
