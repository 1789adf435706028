"""The mk3s command line: outputs, --help and bad input (exit code 2, one line, nothing written).

Exit code 3, --out, stale outputs, long paths: test_cli_verdict.py and test_cli_outputs.py.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from mk3s_gym.cli import main
from mk3s_gym.io import CSV_COLUMNS
from mk3s_gym.verify import MAX_SIMULATIONS, STEP_UP

METRIC_KEYS = {
    "cycle_time_s", "max_contour_error_m", "rms_contour_error_m", "max_tracking_error_m", "max_speed_mps",
    "max_joint_accel_radps2", "max_command_accel_radps2", "saturated_fraction", "satisfies",
}  # fmt: skip


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "--out", str(out)]) == 0
    return out


def test_reproduce_writes_metrics_csvs_and_figures(reproduced) -> None:
    doc = json.loads((reproduced / "metrics.json").read_text())
    assert set(doc["methods"]) == {"conventional", "proposed", "proposed_uncompensated", "proposed_safe"}
    for m in doc["methods"].values():
        assert METRIC_KEYS <= set(m)
        assert len(m["max_joint_accel_radps2"]) == 3 and len(m["max_command_accel_radps2"]) == 3
        assert set(m["satisfies"]) == {"acceleration", "velocity", "tolerance"}
    for name, m in doc["methods"].items():
        with open(reproduced / f"{name}.csv", newline="") as fh:
            rows = list(csv.reader(fh))
        assert tuple(rows[0]) == CSV_COLUMNS
        body = rows[1:]
        assert all(len(r) == len(CSV_COLUMNS) for r in body)
        sat = [int(r[-1]) for r in body]
        assert set(sat) <= {0, 1}
        assert sum(sat) / len(sat) == pytest.approx(m["saturated_fraction"])
        assert m["cycle_time_s"] is not None and float(body[-1][0]) >= m["cycle_time_s"]
    for fig in ("fig6_velocity_acceleration.png", "fig7_paths.png"):
        assert (reproduced / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "waypoints" in (reproduced / "config.yaml").read_text()
    assert not list(reproduced.glob(".*.tmp"))  # no temporary files left behind


def test_reproduce_prints_the_table(capsys, tmp_path) -> None:
    assert main(["reproduce", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for name in ("conventional", "proposed_safe", "max contour mm"):
        assert name in out


def test_simulate_a_user_task(tmp_path, capsys) -> None:
    task = tmp_path / "task.yaml"
    task.write_text(
        "waypoints: [[0.33, -0.05, 0.12], [0.38, 0.05, 0.16], [0.31, 0.06, 0.26]]\n"
        "rated_velocity: 0.1\ncorner_velocity: 0.01\ntolerance: 2.0e-3\n"
    )
    out = tmp_path / "out"
    assert main(["simulate", str(task), "--out", str(out)]) == 0  # exit 0: the proposed run keeps (5)-(7)
    err = capsys.readouterr().err
    assert not [ln for ln in err.splitlines() if ln.startswith("mk3s: ")]  # no error, no broken constraint
    doc = json.loads((out / "metrics.json").read_text())
    assert {"proposed", "conventional"} <= set(doc["methods"])
    assert all(doc["methods"]["proposed"]["satisfies"].values()) and doc["verdict"]["ok"]
    assert doc["methods"]["proposed"]["corner_velocity_source"] == "task file"
    assert (out / "proposed.csv").exists() and (out / "fig7_paths.png").exists()


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ("waypoints: [[0.35, 0, 0.1], [0.4, 0.05, 0.2]]\nspeed: 3\n", "unknown key 'speed'"),
        ("waypoints: [[0.35, 0, 0.1], [0.4, 0.05, 0.2]]\nrated_velocity: .nan\n", "rated_velocity"),
        ("waypoints: [[0.35, 0, 0.1], [0.4, 0.05, 0.2]]\ntolerance: -1.0\n", "tolerance"),
        ("waypoints: [[0.35, 0, 0.1], [0.4, 0.05, 0.2]]\nmax_joint_acceleration: 0\n", "max_joint_acceleration"),
        ("waypoints: [[0.35, 0, 0.1], [0.4, 0.05, 0.2]]\nsample_time: 1e-3\n", "sample_time"),
        ("waypoints: [[0.35, 0, 0.1], [0.95, 0.05, 0.2]]\n", "unreachable"),
        ("waypoints: [[0.35, 0, 0.1], [0.35, 0, 0.1]]\n", "repeat"),
        ("waypoints: [[0.35, 0, 0.1], [0.4, 0.05, 0.2]]\npoles: {mu1: 5.0}\n", "poles.mu1"),
    ],
)
@pytest.mark.parametrize("command", ["simulate", "tune"])
def test_bad_task_files_exit_2_with_one_line_and_write_nothing(tmp_path, capsys, body, needle, command) -> None:
    task = tmp_path / "bad.yaml"
    task.write_text(body)
    out = tmp_path / "out"
    assert main([command, str(task), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("mk3s: error:") and needle in err[-1]
    assert "Traceback" not in "\n".join(err)
    assert not out.exists()


def test_missing_task_file_exits_2(tmp_path, capsys) -> None:
    assert main(["simulate", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "o")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_console_script_help(capsys) -> None:
    res = subprocess.run([sys.executable, "-m", "mk3s_gym.cli", "--help"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "usage:" in res.stdout and "exit codes:" in res.stdout
    # The subcommands in-process: each python -m start costs seconds (imports), the parser is the same.
    for args in (["reproduce", "--help"], ["simulate", "--help"], ["tune", "--help"], ["fly"]):
        with pytest.raises(SystemExit) as exc:
            main(args)
        assert exc.value.code == (2 if args == ["fly"] else 0)
        assert "usage:" in capsys.readouterr().out or args == ["fly"]


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = {}
    for method, extra in (("analytic", []), ("search", ["--generations", "2", "--popsize", "2"]), ("policy", [])):
        d = tmp_path_factory.mktemp(method)
        assert main(["tune", "--method", method, "--out", str(d), *extra]) == 0
        out[method] = d
    return out


def test_tune_writes_settings_taught_data_and_the_simulate_outputs(tuned) -> None:
    from mk3s_gym import experiment_task
    from mk3s_gym.analytic import analytic_settings

    for method, d in tuned.items():
        doc = json.loads((d / "settings.json").read_text())
        assert doc["method"] == method
        assert set(doc["poles"]) == {"mu1", "mu2", "gamma"} and all(v < 0 for v in doc["poles"].values())
        assert len(doc["corner_velocity"]) == 2 and all(v > 0 for v in doc["corner_velocity"])
        assert METRIC_KEYS <= set(doc["metrics"])
        assert doc["reward"] == pytest.approx(doc["reward_terms"]["total"])
        # Verified: the written settings' simulation keeps (5)-(7) (exit 0).
        assert doc["verified"] is True
        if method == "policy":  # observation, network and verification
            assert type(doc["seconds"]) is float and doc["seconds"] > 0 and doc["units"]["seconds"] == "s"
            ver = doc["verification"]
            ups = len(STEP_UP)  # the step-ups that plan are simulated beside the proposal
            if ver["step"] == "proposed":
                assert 1 <= doc["simulations"] <= 1 + ups and ver["proposal_broken"] == []
                assert ver["policy"] == {k: doc[k] for k in ("corner_velocity", "poles")}
                assert "proposed settings kept the constraints (" in doc["note"]
            elif ver["step"].startswith("step-up"):  # kept, and a step-up of it scored higher
                assert 2 <= doc["simulations"] <= 1 + ups and ver["proposal_broken"] == []
                assert "scored best" in doc["note"]
            else:  # the shipped policy's own settings break one here: backed off, and the note says so
                assert MAX_SIMULATIONS <= doc["simulations"] <= MAX_SIMULATIONS + ups
                assert ver["proposal_broken"] and "backed off" in doc["note"]
        else:  # no timing: these outputs are byte-identical run to run
            assert doc["simulations"] == 1
            assert "seconds" not in doc and "verification" not in doc
        with open(d / "taught_data.csv", newline="") as fh:
            rows = list(csv.reader(fh))
        assert rows[0] == ["t_s", "u1_rad", "u2_rad", "u3_rad"]
        with open(d / "tuned.csv", newline="") as fh:
            full = list(csv.DictReader(fh))
        assert len(full) == len(rows) - 1
        k = len(full) // 2  # the taught data is the tuned run's u columns
        assert [float(x) for x in rows[1 + k][1:]] == pytest.approx([float(full[k][f"u{j}_rad"]) for j in (1, 2, 3)])
        for name in ("metrics.json", "config.yaml", "conventional.csv", "proposed.csv", "fig7_paths.png"):
            assert (d / name).exists()
        m = json.loads((d / "metrics.json").read_text())["methods"]
        assert m["tuned"]["saturated_fraction"] == doc["metrics"]["saturated_fraction"]
    a = json.loads((tuned["analytic"] / "settings.json").read_text())
    s = json.loads((tuned["search"] / "settings.json").read_text())
    assert s["reward"] >= a["reward"]  # the search starts from the analytical settings
    exact = analytic_settings(experiment_task())[0]
    assert a["corner_velocity"] == pytest.approx(list(exact.corner_velocity), rel=1e-12)
    assert all(a["metrics"]["satisfies"].values())


def test_tune_prints_the_comparison_with_the_hand_picked_settings(tmp_path, capsys) -> None:
    assert main(["tune", "--out", str(tmp_path)]) == 0  # the default method is the shipped policy
    out = capsys.readouterr().out
    assert "hand-picked" in out and "policy" in out and "0.02000 0.02000" in out
    doc = json.loads((tmp_path / "settings.json").read_text())
    assert doc["method"] == "policy"
    sims = doc["simulations"]
    assert f"(network and {sims} simulation{'' if sims == 1 else 's'} verifying its settings)" in out


@pytest.mark.parametrize(
    "args", [["--method", "learned"], ["--generations", "0"], ["--popsize", "x"], ["--seed", "-1"]]
)
def test_tune_bad_options_exit_2(tmp_path, capsys, args) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["tune", "--out", str(tmp_path / "o"), *args])
    assert exc.value.code == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_tune_is_byte_for_byte_deterministic(tmp_path) -> None:
    """The same input and seed give the same bytes out, search included."""
    for method, extra in (("analytic", []), ("search", ["--generations", "1", "--popsize", "2", "--seed", "3"])):
        a, b = tmp_path / f"{method}-a", tmp_path / f"{method}-b"
        for d in (a, b):
            assert main(["tune", "--method", method, "--out", str(d), *extra]) == 0
        names = sorted(p.name for p in a.iterdir())
        assert names == sorted(p.name for p in b.iterdir()) and "settings.json" in names
        for n in names:
            assert (a / n).read_bytes() == (b / n).read_bytes(), n
