"""run_map (in process, worker processes, Ray) and `mk3s tune A.yaml B.yaml ...` (a fleet)."""

from __future__ import annotations

import csv
import json
import os
import sys

import pytest

from mk3s_gym.cli import COMPILE_NOTICE, fleet_names, main
from mk3s_gym.fleet import TaskError, run_map

ray = pytest.importorskip("ray", reason="Ray is in the dev extra; pip install 'mk3s-gym[cluster]'")


def _square(x: int) -> tuple[int, int]:
    """x**2 and the worker's pid; the early items sleep longest, so they finish last."""
    import time

    if x == 3:
        raise ValueError("three is not allowed")
    time.sleep(0.02 * max(0, 4 - x))
    return x * x, os.getpid()


ITEMS = [0, 1, 2, 4, 5, 6]
SQUARES = [x * x for x in ITEMS]

#: A corner, a straight line, a path whose servo no setting can run (exit 3), and a repeated stem.
TASKS = {
    "a.yaml": "waypoints: [[0.33, -0.05, 0.12], [0.38, 0.05, 0.16], [0.31, 0.06, 0.26]]\nrated_velocity: 0.1\n",
    "sub/a.yaml": "waypoints: [[0.35, 0.0, 0.10], [0.40, 0.05, 0.20]]\n",
    "slow.yaml": "waypoints: [[0.33, -0.05, 0.12], [0.38, 0.05, 0.16], [0.31, 0.06, 0.26]]\n"
    "servo: {kp: 40.0, kv: 40.0}\nsample_time: 2.0e-3\n",
}
NAMES = ["a", "a-2", "slow"]
#: What each task's result is compared on across worker counts (the figures are left out).
COMPARED = ("settings.json", "metrics.json", "config.yaml", "taught_data.csv", "tuned.csv", ".mk3s-manifest.json")


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance for the module (2 CPUs, no dashboard); run_map and --ray reuse it.

    Its workers import this file's functions (``_square``), so they get its directory on their path.
    """
    started = not ray.is_initialized()
    if started:
        path = os.pathsep.join(filter(None, [os.path.dirname(os.path.abspath(__file__)), os.environ.get("PYTHONPATH")]))
        ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING",
                 runtime_env={"env_vars": {"PYTHONPATH": path}})  # fmt: skip
    yield ray
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def task_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("tasks")
    paths = []
    for name, text in TASKS.items():
        p = d / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
        paths.append(str(p))
    return paths


def _fleet(files, out, *extra):
    return main(["tune", *files, "--method", "analytic", "--out", str(out), *extra])


def _contents(d):
    return {name: (d / name).read_bytes() for name in COMPARED}


# --------------------------------------------------------------------------- run_map


@pytest.mark.parametrize("workers", [1, 2])
def test_run_map_keeps_the_input_order(workers) -> None:
    out = run_map(_square, ITEMS, workers=workers)
    assert [r[0] for r in out] == SQUARES
    pids = {r[1] for r in out}
    assert (pids == {os.getpid()}) if workers == 1 else (os.getpid() not in pids)


def test_run_map_on_nothing_and_bad_workers() -> None:
    assert run_map(_square, [], workers=2) == []
    with pytest.raises(ValueError, match="workers=0"):
        run_map(_square, ITEMS, workers=0)


@pytest.mark.parametrize("workers", [1, 2])
def test_run_map_names_the_item_that_raised(workers) -> None:
    with pytest.raises(TaskError, match=r"item 3 \(3\) failed: ValueError: three is not allowed") as info:
        run_map(_square, [0, 1, 2, 3, 4], workers=workers)
    assert info.value.index == 3 and info.value.item == 3 and isinstance(info.value.original, ValueError)


def test_run_map_draws_a_progress_bar_on_stderr(capsys) -> None:
    run_map(_square, [0, 1], workers=1, progress="squares")
    cap = capsys.readouterr()
    assert "squares" in cap.err and "2/2" in cap.err and cap.out == ""


def test_run_map_on_ray(local_ray) -> None:
    assert [r[0] for r in run_map(_square, ITEMS, ray_address="local")] == SQUARES
    assert [r[0] for r in run_map(_square, ITEMS, ray_address="local", workers=2, progress=True)] == SQUARES
    with pytest.raises(TaskError, match=r"item 3 \(3\) failed: ValueError: three is not allowed") as info:
        run_map(_square, [0, 1, 2, 3, 4], ray_address="auto", workers=2)
    assert isinstance(info.value.original, ValueError)


def test_without_ray_the_error_says_what_to_install(monkeypatch, task_files, tmp_path, capsys) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'mk3s-gym\[cluster\]'"):
        run_map(_square, ITEMS, ray_address="auto")
    out = tmp_path / "out"
    assert _fleet(task_files, out, "--ray", "auto") == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln != COMPILE_NOTICE]
    assert err == ["mk3s: error: --ray auto: Ray is not installed; pip install 'mk3s-gym[cluster]'"]
    assert not out.exists()


# --------------------------------------------------------------------------- mk3s tune, a fleet


def test_fleet_names_are_stems_and_repeats_are_numbered() -> None:
    assert fleet_names(["a/path.yaml", "b/path.yaml", "c/path-2.yaml", "line.yml"]) == [
        "path", "path-3", "path-2", "line",
    ]  # fmt: skip
    assert fleet_names(["x/Path.yaml", "y/path.yaml", "summary.csv.yaml", "..yaml"]) == [
        "Path", "path-2", "summary.csv-2", ".-2",
    ]  # fmt: skip


def test_fleet_results_do_not_depend_on_the_workers(task_files, tmp_path, capsys, local_ray) -> None:
    results = {}
    for label, extra in {"1": ["--workers", "1"], "2": ["--workers", "2"], "ray": ["--ray", "local"]}.items():
        out = tmp_path / f"out-{label}"
        # the slow task: no setting can run its servo, so the fleet is done but exits 3
        assert _fleet(task_files, out, *extra) == 3
        cap = capsys.readouterr()
        broken = [ln for ln in cap.err.splitlines() if ln.startswith("mk3s: slow (")]
        assert len(broken) == 1 and "no setting is sure to keep the constraints" in broken[0], cap.err
        assert "Traceback" not in cap.err
        assert sorted(p.name for p in out.iterdir()) == sorted([*NAMES, "summary.csv", "summary.md", "fleet.json",
                                                                ".mk3s-manifest.json"])  # fmt: skip
        with open(out / "summary.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert [r["name"] for r in rows] == NAMES and [r["file"] for r in rows] == task_files
        assert [r["exit_code"] for r in rows] == ["0", "0", "3"]
        assert [r["constraints_kept"] for r in rows] == ["yes", "yes", "no"]
        assert {r["method"] for r in rows} == {"analytic"} and all(float(r["seconds"]) >= 0 for r in rows)
        assert float(rows[0]["max_contour_error_m"]) < 2e-3 and float(rows[0]["cycle_time_s"]) > 0
        assert "| a-2 |" in (out / "summary.md").read_text()
        fleet = json.loads((out / "fleet.json").read_text())
        assert fleet["method"] == "analytic" and fleet["seed"] == 0 and fleet["exit_code"] == 3
        assert [t["name"] for t in fleet["tasks"]] == NAMES
        results[label] = {n: _contents(out / n) for n in NAMES}
        for n, f in zip(NAMES, task_files):
            assert json.loads(results[label][n]["settings.json"])["task"] == f
    assert results["1"] == results["2"] == results["ray"]
    # A fleet's task directory holds exactly what `mk3s tune FILE --out DIR` writes there.
    single = tmp_path / "single"
    assert main(["tune", task_files[0], "--method", "analytic", "--out", str(single)]) == 0
    fleet_dir = tmp_path / "out-1" / "a"
    assert sorted(p.name for p in single.iterdir()) == sorted(p.name for p in fleet_dir.iterdir())
    assert all((single / p.name).read_bytes() == p.read_bytes() for p in fleet_dir.iterdir())


def test_fleet_that_keeps_the_constraints_exits_0(task_files, tmp_path, capsys) -> None:
    out = tmp_path / "out"
    assert _fleet(task_files[:2], out, "--workers", "1") == 0
    cap = capsys.readouterr()
    assert not [ln for ln in cap.err.splitlines() if ln.startswith(("mk3s: a", "mk3s: error"))] and "a-2" in cap.out
    assert (out / "a" / "taught_data.csv").exists() and (out / "a-2" / "settings.json").exists()


@pytest.mark.parametrize(
    "bad, expect",
    [
        ("waypoints: [[0.35, 0, 0.1], [0.4, 0.05, 0.2]]\nspeed: 3\n", "unknown key 'speed'"),
        ("waypoints: [[0.35, 0, 0.1], [0.95, 0.05, 0.2]]\n", "unreachable"),
    ],
)
def test_fleet_with_a_bad_second_file_writes_nothing(task_files, tmp_path, capsys, bad, expect) -> None:
    bad_file = tmp_path / "bad.yaml"
    bad_file.write_text(bad)
    out = tmp_path / "out"
    assert _fleet([task_files[0], str(bad_file), task_files[1]], out, "--workers", "2") == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln != COMPILE_NOTICE]
    assert len(err) == 1 and err[0].startswith(f"mk3s: error: {bad_file}") and expect in err[0], err
    assert not out.exists()


def test_fleet_with_a_task_directory_that_is_a_file_writes_nothing(task_files, tmp_path, capsys) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "a-2").write_text("mine")
    assert _fleet(task_files, out) == 2
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln != COMPILE_NOTICE]
    assert len(err) == 1 and "a-2: is an existing file" in err[0]
    assert sorted(p.name for p in out.iterdir()) == ["a-2"]


def test_tune_help_documents_fleets(capsys) -> None:
    with pytest.raises(SystemExit) as info:
        main(["tune", "--help"])
    assert info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for word in ("--workers", "--ray", "summary.csv", "summary.md", "fleet.json", "NAME-2", "exit_code", "'local'"):
        assert word in text, word
