"""--out checked before any work (exit 2, one line, nothing written) and no stale outputs left behind."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from mk3s_gym.cli import COMPILE_NOTICE, main
from mk3s_gym.io import MANIFEST, prepare_output_dir, read_manifest, write_outputs

TASK = (
    "waypoints: [[0.33, -0.05, 0.12], [0.38, 0.05, 0.16], [0.31, 0.06, 0.26]]\n"
    "rated_velocity: 0.1\ncorner_velocity: 0.01\ntolerance: 2.0e-3\n"
)


@pytest.fixture
def task(tmp_path: Path) -> Path:
    p = tmp_path / "task.yaml"
    p.write_text(TASK)
    return p


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("mk3s: ") and ln != COMPILE_NOTICE]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


# ----------------------------------------------------------------------------- io, unit level


def test_prepare_output_dir_creates_the_directory_and_discard_removes_only_what_it_made(tmp_path) -> None:
    out = prepare_output_dir(tmp_path / "a" / "b")
    assert out.path.is_dir() and out.created == (tmp_path / "a", tmp_path / "a" / "b")
    out.discard()
    assert not (tmp_path / "a").exists()
    kept = prepare_output_dir(tmp_path / "c")
    (kept.path / "result.txt").write_text("x")
    kept.discard()  # not empty: left alone
    assert (tmp_path / "c" / "result.txt").exists()


def test_write_outputs_removes_what_the_previous_run_wrote_and_nothing_else(tmp_path) -> None:
    write_outputs(tmp_path, {"a.csv": b"1", "b.csv": b"2", "c.csv": b"3"}, "first")
    (tmp_path / "mine.txt").write_text("the user's own")
    (tmp_path / "c.csv").write_bytes(b"edited by the user")  # changed since: theirs now
    rep = write_outputs(tmp_path, {"a.csv": b"10"}, "second")
    assert [p.name for p in rep.removed] == ["b.csv"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [MANIFEST, "a.csv", "c.csv", "mine.txt"]
    assert set(read_manifest(tmp_path)) == {"a.csv"}
    assert not list(tmp_path.glob(".*.tmp"))


def test_outputs_of_a_run_that_stopped_half_way_are_removed_by_the_next(tmp_path, monkeypatch) -> None:
    import mk3s_gym.io

    write_outputs(tmp_path, {"a.csv": b"1"}, "first")
    real = mk3s_gym.io.atomic_write_bytes

    def dies_on_a(path: Path, data: bytes) -> None:
        if path.name == "a.csv":
            raise KeyboardInterrupt
        real(path, data)

    monkeypatch.setattr(mk3s_gym.io, "atomic_write_bytes", dies_on_a)
    with pytest.raises(KeyboardInterrupt):
        write_outputs(tmp_path, {"a.csv": b"2", "b.csv": b"3"}, "second")  # a.csv still holds b"1"
    monkeypatch.setattr(mk3s_gym.io, "atomic_write_bytes", real)
    write_outputs(tmp_path, {"c.csv": b"4"}, "third")
    assert sorted(p.name for p in tmp_path.iterdir()) == [MANIFEST, "c.csv"]


def test_a_manifest_cannot_reach_outside_its_directory(tmp_path) -> None:
    d = tmp_path / "out"
    d.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("x")
    doc = {"format": "mk3s-manifest-1", "command": "x", "files": {"../victim.txt": "0" * 64, "/etc/passwd": "0"}}
    (d / MANIFEST).write_text(json.dumps(doc))
    assert read_manifest(d) == {}
    write_outputs(d, {"a.csv": b"1"}, "run")
    assert victim.exists()


# ----------------------------------------------------------------------------- the CLI


def test_out_is_an_existing_file(tmp_path, capsys, task) -> None:
    out = tmp_path / "taken"
    out.write_text("not a directory")
    assert main(["simulate", str(task), "--out", str(out)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith("mk3s: error: --out") and "existing file" in line and "directory" in line
    assert out.read_text() == "not a directory"


def test_out_under_a_file(tmp_path, capsys, task) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["tune", str(task), "--method", "analytic", "--out", str(f / "sub" / "dir")]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "is a file" in line and str(f) in line
    assert f.read_text() == "x"


def test_out_cannot_be_created(capsys, task) -> None:
    # /proc takes no new directories, for root as well (chmod does not stop root).
    assert main(["simulate", str(task), "--out", "/proc/mk3s-test/out"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith("mk3s: error: --out /proc/mk3s-test/out: cannot create")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_out_in_a_read_only_directory(tmp_path, capsys, task) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert main(["simulate", str(task), "--out", str(ro / "out")]) == 2
        assert "cannot create" in _one_error_line(capsys.readouterr().err)
        ro.chmod(0o755)
        (ro / "out").mkdir()
        (ro / "out").chmod(0o555)
        assert main(["simulate", str(task), "--out", str(ro / "out")]) == 2
        assert "cannot write" in _one_error_line(capsys.readouterr().err)
    finally:
        ro.chmod(0o755)
        if (ro / "out").exists():
            (ro / "out").chmod(0o755)


def test_a_path_the_planner_rejects_is_bad_input_found_before_any_work(tmp_path, capsys) -> None:
    task = tmp_path / "reversal.yaml"  # parses, but no arc can round a reversal
    task.write_text("waypoints: [[0.35, 0.0, 0.1], [0.40, 0.05, 0.2], [0.35, 0.0, 0.1]]\n")
    assert main(["simulate", str(task), "--out", str(tmp_path / "new")]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if ln != COMPILE_NOTICE]
    assert lines == [_one_error_line(err)] and "reversal" in err  # nothing but the error
    assert not (tmp_path / "new").exists()


def test_a_run_that_fails_after_the_check_removes_the_directories_it_made(tmp_path, capsys, task, monkeypatch) -> None:
    import mk3s_gym.cli

    def fail(*args: object) -> None:
        raise ValueError("the planner rejects this path")

    monkeypatch.setattr(mk3s_gym.cli, "_run_methods", fail)
    (tmp_path / "kept").mkdir()
    assert main(["simulate", str(task), "--out", str(tmp_path / "kept" / "new" / "deeper")]) == 2
    assert "the planner rejects" in _one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "kept" / "new").exists() and (tmp_path / "kept").is_dir()


def test_simulate_over_a_tune_run_leaves_no_stale_outputs(tmp_path, task) -> None:
    out = tmp_path / "out"
    assert main(["tune", str(task), "--method", "analytic", "--out", str(out)]) == 0
    tuned = {"settings.json", "taught_data.csv", "tuned.csv"}
    assert tuned <= {p.name for p in out.iterdir()}
    (out / "notes.txt").write_text("my own notes")
    assert main(["simulate", str(task), "--out", str(out)]) == 0
    names = {p.name for p in out.iterdir()}
    assert not names & tuned  # the tune run's own outputs are gone
    assert {"notes.txt", "metrics.json", "proposed.csv", "conventional.csv", "fig7_paths.png", MANIFEST} <= names
    assert (out / "notes.txt").read_text() == "my own notes"
    assert json.loads((out / "metrics.json").read_text())["command"].startswith("simulate")
    assert set(read_manifest(out)) == names - {"notes.txt", MANIFEST}


@pytest.mark.parametrize("command", ["simulate", "tune"])
def test_a_task_file_the_run_would_overwrite_is_bad_input(tmp_path, capsys, command) -> None:
    """A task file named like an output (config.yaml) in its own --out stays the user's file."""
    out = tmp_path / "job"
    out.mkdir()
    mine = out / "config.yaml"
    mine.write_text(TASK + "# my comment\n")
    extra = ["--method", "analytic"] if command == "tune" else []
    assert main([command, str(mine), *extra, "--out", str(out)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"mk3s: error: --out {out}") and str(mine) in line and "another directory" in line
    assert mine.read_text() == TASK + "# my comment\n"
    assert [p.name for p in out.iterdir()] == ["config.yaml"]  # nothing written
    assert main([command, str(mine), *extra, "--out", str(tmp_path / "elsewhere")]) == 0


def test_an_earlier_output_the_run_would_remove_is_not_taken_as_input(tmp_path) -> None:
    from mk3s_gym.io import OutputDirError

    write_outputs(tmp_path, {"old.yaml": b"waypoints: []\n", "b.csv": b"2"}, "first")
    with pytest.raises(OutputDirError, match="old.yaml"):  # not rewritten, so removed as stale
        prepare_output_dir(tmp_path, outputs=("b.csv",), inputs=[tmp_path / "old.yaml"])
    other = tmp_path.parent / f"{tmp_path.name}-task.yaml"
    other.write_text("x")
    (tmp_path / "link.csv").symlink_to(other)  # a link is replaced by the rename, its target kept
    prepare_output_dir(tmp_path, outputs=("b.csv", "link.csv"), inputs=[other, tmp_path / "missing.yaml"])


@pytest.mark.parametrize("fail_at", [0, 3, 6])
def test_a_full_disk_is_one_line_and_leaves_no_output(tmp_path, capsys, task, monkeypatch, fail_at) -> None:
    """A write that fails part-way (ENOSPC on the manifest or on the k-th file): exit 2 with one
    line naming the file, and this run's files taken back, the fresh --out with them."""
    import errno

    import mk3s_gym.io

    real = mk3s_gym.io.atomic_write_bytes
    calls = []

    def full(path: Path, data: bytes) -> None:
        calls.append(path.name)
        if len(calls) > fail_at:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real(path, data)

    monkeypatch.setattr(mk3s_gym.io, "atomic_write_bytes", full)
    out = tmp_path / "out"
    assert main(["simulate", str(task), "--out", str(out)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "could not write" in line and "No space left on device" in line and calls[-1] in line
    assert not out.exists()


def test_a_full_disk_at_the_last_manifest_write_keeps_the_written_outputs(tmp_path, task, monkeypatch) -> None:
    """Every output written, then the narrowed manifest fails: the run is done (exit 0) and the
    widened manifest, a superset of the outputs, stays for the next run."""
    import errno

    import mk3s_gym.io

    real = mk3s_gym.io.atomic_write_bytes
    manifests = []

    def full_at_second_manifest(path: Path, data: bytes) -> None:
        if path.name == MANIFEST:
            manifests.append(path)
            if len(manifests) == 2:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real(path, data)

    monkeypatch.setattr(mk3s_gym.io, "atomic_write_bytes", full_at_second_manifest)
    out = tmp_path / "out"
    assert main(["simulate", str(task), "--out", str(out)]) == 0
    assert set(read_manifest(out)) <= {p.name for p in out.iterdir()}
