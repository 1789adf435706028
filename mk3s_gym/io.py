"""Output files: written whole or not at all (temporary file, then rename).

An output directory is checked before any work (:func:`prepare_output_dir`)
and keeps a manifest of the files each run wrote (:func:`write_outputs`), so
that after a run it holds no output of an earlier run that this one did not
rewrite.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .pipeline import RunResult

#: The columns of a run's CSV, each name ending in its SI unit (``saturated``: 0 or 1).
CSV_COLUMNS = (
    "t_s", "q_ref1_rad", "q_ref2_rad", "q_ref3_rad", "u1_rad", "u2_rad", "u3_rad",
    "theta1_rad", "theta2_rad", "theta3_rad", "x_m", "y_m", "z_m", "x_ref_m", "y_ref_m", "z_ref_m", "saturated",
)  # fmt: skip
#: The columns of ``taught_data.csv``: time (s) and the joint commands sent to the servo (rad).
TAUGHT_DATA_COLUMNS = ("t_s", "u1_rad", "u2_rad", "u3_rad")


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


def time_format(t: np.ndarray) -> str:
    """The ``%`` format of a t_s column sampled every ``t[1] - t[0]`` s: fixed-point, with at least
    6 decimals (so the default 1 ms files keep their bytes) and as many as the sample time needs to
    be written exactly (1.5e-6 s: 7), so that consecutive times differ; where no decimal count is
    exact within 9 significant digits (1/3 ms), enough to resolve it to 1e-6 of itself."""
    ts = float(t[1] - t[0]) if len(t) > 1 else 0.0
    if not (math.isfinite(ts) and ts > 0.0):
        return "%.6f"
    lead = math.ceil(-math.log10(ts))  # decimals before ts's first significant digit
    exact = (d for d in range(6, max(6, lead + 9) + 1) if abs(round(ts, d) - ts) <= 1e-12 * ts)
    return f"%.{next(exact, max(6, lead + 6))}f"


def run_csv(run: RunResult) -> str:
    """The CSV of one run (header row, then one row per sample).

    Units: t in s; q_ref, u, theta in rad; x, y, z (simulated end-effector) and
    x_ref, y_ref, z_ref (realizable end-effector) in m; saturated 0/1.
    """
    cols = np.column_stack(
        (run.t, run.q_ref, run.u, run.response.th, run.p, run.p_ref, run.response.saturated.astype(float))
    )
    return _csv(CSV_COLUMNS, cols, [time_format(run.t)] + ["%.10e"] * 15 + ["%d"])


def _csv(header: tuple[str, ...], cols: np.ndarray, fmt: list[str]) -> str:
    """The text np.savetxt writes (header row first), byte for byte, formatted by one ``%``
    over all the rows at once rather than row by row (a quarter faster; the CSVs are a tenth of
    a CLI run)."""
    row = ",".join(fmt) + "\n"
    return ",".join(header) + "\n" + (row * cols.shape[0]) % tuple(cols.ravel().tolist())


def taught_data_csv(run: RunResult) -> str:
    """Columns :data:`TAUGHT_DATA_COLUMNS`, t (s), u1, u2, u3 (rad): what is sent to the servo."""
    return _csv(TAUGHT_DATA_COLUMNS, np.column_stack((run.t, run.u)), [time_format(run.t)] + ["%.10e"] * 3)


# --------------------------------------------------------------------------- output directories

#: The manifest of an output directory: the files the last mk3s run wrote there.
MANIFEST = ".mk3s-manifest.json"
_MANIFEST_FORMAT = "mk3s-manifest-1"


class OutputDirError(ValueError):
    """``--out`` cannot hold the outputs; the message is one line naming the path and why."""


@dataclass(frozen=True)
class OutputDir:
    """An output directory checked before any work (:func:`prepare_output_dir`).

    Attributes
    ----------
    path : Path
    created : tuple of Path
        Directories the check created, outermost first (removed again by
        :meth:`discard` when the run fails before writing).
    """

    path: Path
    created: tuple[Path, ...] = ()

    def discard(self) -> None:
        """Remove the directories the check created, if they are still empty (never anything else)."""
        for d in reversed(self.created):
            try:
                d.rmdir()  # rmdir only removes an empty directory: nothing written is lost
            except OSError:
                return


def prepare_output_dir(
    path: str | Path, option: str = "--out", outputs: Iterable[str] = (), inputs: Iterable[str | Path] = ()
) -> OutputDir:
    """Check that ``path`` is, or can be made, a writable directory; create it.

    ``outputs``: names of the files the run will write there (none of them may be a directory).
    ``inputs``: the files the run reads; none may be a file the run would overwrite or remove
    there (one of ``outputs``, or an earlier run's output listed in the manifest).

    Raises :class:`OutputDirError` (one line, naming the path and what would
    be valid) when it is an existing file, lies under a file, holds a directory
    named :data:`MANIFEST` or as one of ``outputs``, would overwrite one of ``inputs``, or cannot be
    created or written; anything it created is removed again before raising.
    """
    if not str(path).strip():  # Path("") is the working directory: never meant
        raise OutputDirError(f"{option} {str(path)!r}: is empty; give a directory (existing or new)")
    p = Path(path)
    try:
        outputs = tuple(outputs)
        missing = _inspect_output_dir(p, option, outputs)
        if not missing:  # a directory made now holds no inputs
            _check_inputs(p, outputs, inputs, option)
    except OSError as exc:  # a name too long, a loop of symlinks: the path itself cannot be used
        raise OutputDirError(
            f"{option} {_short_path(p)}: cannot use this path ({exc.strerror}); give a writable directory"
        ) from None
    created: list[Path] = []
    for d in reversed(missing):
        try:
            d.mkdir()
        except FileExistsError:
            continue  # made meanwhile by someone else: not ours to remove
        except OSError as exc:
            OutputDir(p, tuple(created)).discard()
            raise OutputDirError(
                f"{option} {p}: cannot create {d} ({exc.strerror}); give a writable directory"
            ) from None
        created.append(d)
    out = OutputDir(p, tuple(created))
    try:
        before = p.stat()
        fd, tmp = tempfile.mkstemp(dir=p, prefix=".mk3s-write-test.", suffix=".tmp")
        os.close(fd)
        os.unlink(tmp)
        # The test file came and went: leave the directory's times as they were, so that a run
        # that then fails on bad input has changed nothing.
        os.utime(p, ns=(before.st_atime_ns, before.st_mtime_ns))
    except OSError as exc:
        out.discard()
        raise OutputDirError(f"{option} {p}: cannot write in it ({exc.strerror}); give a writable directory") from None
    return out


def _inspect_output_dir(p: Path, option: str, outputs: Iterable[str]) -> list[Path]:
    """:func:`prepare_output_dir`'s checks before it creates anything: the directories to make,
    innermost first.  An OSError (not one of a missing path) is the caller's to report."""
    if p.exists() and not p.is_dir():
        raise OutputDirError(f"{option} {p}: is an existing file; give a directory (existing or new)")
    missing: list[Path] = []
    q = p
    while not q.exists():  # exists() is False under a file (ENOTDIR) as for a missing path
        missing.append(q)
        if q.parent == q:
            break
        q = q.parent
    if q.exists() and not q.is_dir():
        raise OutputDirError(f"{option} {p}: {q} is a file, so no directory can be made under it; give another path")
    _check_targets(p, (MANIFEST, *outputs), option)  # found now, not after the work
    return missing


def _check_inputs(p: Path, outputs: Iterable[str], inputs: Iterable[str | Path], option: str) -> None:
    """Raise :class:`OutputDirError` if a file the run reads is one it would overwrite or remove in
    ``p`` (a task file named ``config.yaml`` in its own ``--out``, say): the user's file is not ours."""
    names = (MANIFEST, *outputs, *read_manifest(p))
    for inp in inputs:
        src = Path(inp)
        if not src.is_file():
            continue
        for name in names:
            f = p / name
            # A symlink there is replaced, not written through: its target is safe.
            if f.exists() and not f.is_symlink() and os.path.samefile(f, src):
                raise OutputDirError(
                    f"{option} {p}: the run would overwrite or remove {f}, which is the input file {inp}; "
                    "give another directory, or move the file out of it"
                )


def _short_path(p: Path, keep: int = 60) -> str:
    """``p`` as text, its middle elided when it is longer than ``2 keep`` characters (a path too
    long to use is named, not printed whole)."""
    text = str(p)
    return text if len(text) <= 2 * keep else f"{text[:keep]}...{text[-keep:]}"


def _check_targets(directory: Path, names: Iterable[str], option: str = "--out") -> None:
    """Raise :class:`OutputDirError` if an output's path in ``directory`` is a directory: a file
    cannot be renamed over one (a symlink can: the rename replaces the link)."""
    for name in names:
        f = directory / name
        if f.is_dir() and not f.is_symlink():
            what = "its manifest" if name == MANIFEST else "an output"
            raise OutputDirError(
                f"{option} {directory}: {f} is a directory, where mk3s writes {what} (a file); "
                "remove it or give another directory"
            )


@dataclass(frozen=True)
class WriteReport:
    """What :func:`write_outputs` did.

    Attributes
    ----------
    written : tuple of Path
        The files of this run.
    removed : tuple of Path
        Outputs of an earlier mk3s run that this run did not rewrite, deleted.
    """

    written: tuple[Path, ...]
    removed: tuple[Path, ...]


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def read_manifest(directory: Path) -> dict[str, tuple[str, ...]]:
    """File name -> sha256 digests of the outputs the last mk3s run wrote into ``directory`` ({} if none).

    A name has two digests while a run is under way (its earlier and its new content).
    """
    try:
        doc = json.loads((Path(directory) / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    files = doc.get("files") if isinstance(doc, dict) and doc.get("format") == _MANIFEST_FORMAT else None
    if not isinstance(files, dict):
        return {}
    # Plain names in this directory only: a damaged or hand-edited manifest must not reach elsewhere.
    out: dict[str, tuple[str, ...]] = {}
    for k, v in files.items():
        digests = (v,) if isinstance(v, str) else tuple(v) if isinstance(v, list) else ()
        if isinstance(k, str) and k == Path(k).name and k not in ("", ".", "..", MANIFEST) and digests:
            out[k] = tuple(str(x) for x in digests)
    return out


def _write_manifest(directory: Path, files: Mapping[str, tuple[str, ...]], command: str) -> None:
    entries = {k: v[0] if len(v) == 1 else list(v) for k, v in sorted(files.items())}
    doc = {"format": _MANIFEST_FORMAT, "command": command, "files": entries}
    atomic_write_bytes(directory / MANIFEST, (json.dumps(doc, indent=2) + "\n").encode())


def _write_error(exc: OSError, directory: Path, written: int) -> OutputDirError:
    return OutputDirError(
        f"could not write {exc.filename or directory}: {exc.strerror or exc}; this run's {written} files written "
        "so far were removed; free space there or choose another --out"
    )


def write_files(directory: str | Path, files: Mapping[str, bytes]) -> list[Path]:
    """Write ``files`` (name -> bytes) into ``directory``, each whole (:func:`atomic_write_bytes`); the
    paths written.  If a write fails (a full disk, a quota, a directory made read-only meanwhile),
    the files this call wrote are removed (an earlier run's outputs they replaced are gone already)
    and :class:`OutputDirError` says so in one line."""
    d = Path(directory)
    written: list[Path] = []
    try:
        for name, data in files.items():
            atomic_write_bytes(d / name, data)
            written.append(d / name)
    except OSError as exc:
        for f in written:
            f.unlink(missing_ok=True)
        raise _write_error(exc, d, len(written)) from None
    return written


def write_outputs(directory: str | Path, files: Mapping[str, bytes], command: str) -> WriteReport:
    """Write ``files`` (name -> bytes) into ``directory``, each whole, and remove stale outputs.

    The directory's manifest (:data:`MANIFEST`) lists the files each mk3s run
    wrote, with their sha256.  Files the previous manifest lists that this
    run does not write are deleted, unless they changed since (then they are
    someone's own now); files the manifest never listed are not touched.  The
    manifest is first widened to the union of both runs, so that a run that
    stops half-way still leaves every mk3s output listed for the next one.
    An output name that is a directory there raises :class:`OutputDirError`
    before anything is written.
    """
    d = Path(directory)
    _check_targets(d, (MANIFEST, *files))  # before the first write: all of them, or nothing
    new = {name: (_digest(data),) for name, data in files.items()}
    old = read_manifest(d)
    both = {k: tuple(dict.fromkeys(old.get(k, ()) + new.get(k, ()))) for k in {**old, **new}}
    try:
        _write_manifest(d, both, command)
    except OSError as exc:
        raise _write_error(exc, d, 0) from None
    try:
        write_files(d, files)
    except OutputDirError:
        # The widened manifest stays, so the next run still knows every mk3s output here; with no
        # earlier mk3s run here, nothing of this one is left.
        if not old:
            (d / MANIFEST).unlink(missing_ok=True)
        raise
    removed = []
    for name in sorted(set(old) - set(new)):
        f = d / name
        try:
            if not f.is_file() or f.is_symlink() or _digest(f.read_bytes()) not in old[name]:
                continue
            f.unlink()
        except OSError:
            continue  # a stale file that cannot be removed is left, not an error of this run
        removed.append(f)
    try:
        _write_manifest(d, new, command)
    except OSError:
        pass  # every output is written; the widened manifest stays, a superset the next run reads as well
    return WriteReport(tuple(d / name for name in files), tuple(removed))
