"""Helpers of the CLI tests: a task file written to a temporary directory, and the one line a bad
input prints on stderr (the compile notice of a fresh numba cache aside)."""

from __future__ import annotations

from pathlib import Path

from mk3s_gym.cli import COMPILE_NOTICE


def error_lines(err: str) -> list[str]:
    """The non-empty lines of ``err`` other than the compile notice."""
    return [ln for ln in err.strip().splitlines() if ln.strip() and ln != COMPILE_NOTICE]


def one_line(err: str) -> str:
    """The one line of ``err`` (asserted: one, and no traceback)."""
    lines = error_lines(err)
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def write_task(tmp_path: Path, text: str, name: str = "task.yaml") -> Path:
    """``text`` written to ``tmp_path / name``; its path."""
    p = tmp_path / name
    p.write_text(text)
    return p
