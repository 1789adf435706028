"""Output files: written whole or not at all (temporary file, then rename)."""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path

import numpy as np

from .pipeline import RunResult

CSV_COLUMNS = (
    "t", "q_ref1", "q_ref2", "q_ref3", "u1", "u2", "u3", "theta1", "theta2", "theta3",
    "x", "y", "z", "x_ref", "y_ref", "z_ref", "saturated",
)  # fmt: skip


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same directory and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def run_csv(run: RunResult) -> str:
    """The CSV of one run (header row, then one row per sample).

    Units: t in s; q_ref, u, theta in rad; x, y, z (simulated end-effector) and
    x_ref, y_ref, z_ref (realizable end-effector) in m; saturated 0/1.
    """
    cols = np.column_stack(
        (run.t, run.q_ref, run.u, run.response.th, run.p, run.p_ref, run.response.saturated.astype(float))
    )
    buf = io.StringIO()
    buf.write(",".join(CSV_COLUMNS) + "\n")
    fmt = ["%.6f"] + ["%.10e"] * 15 + ["%d"]
    np.savetxt(buf, cols, delimiter=",", fmt=fmt)
    return buf.getvalue()


def taught_data_csv(run: RunResult) -> str:
    """Columns t (s), u1, u2, u3 (rad): what is sent to the servo."""
    buf = io.StringIO()
    buf.write("t,u1,u2,u3\n")
    np.savetxt(buf, np.column_stack((run.t, run.u)), delimiter=",", fmt=["%.6f"] + ["%.10e"] * 3)
    return buf.getvalue()
