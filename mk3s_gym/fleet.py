"""Run one function over many independent items: in this process, on local worker processes, or on Ray.

The tuners work on one task at a time, and the tasks of a fleet (``mk3s tune
A.yaml B.yaml ...``, ``mk3s evaluate``, ``benchmarks/bench_tuners.py``) do not
depend on each other.  :func:`run_map` spreads them over

* this process (``workers=1``): no pool, the simplest to debug;
* ``workers`` local processes (:class:`concurrent.futures.ProcessPoolExecutor`,
  started by ``forkserver`` where the platform has it, else ``spawn``; never
  ``fork``, because the parent may already run threads (numba, BLAS,
  matplotlib) whose locks a forked child would inherit held);
* a Ray cluster (``ray_address``), through Ray's own API: ``ray.init``,
  ``ray.remote``, ``ray.wait`` and ``ray.get``.  Ray is an optional dependency:
  ``pip install 'mk3s-gym[cluster]'``.

The results come back in the order of the items, whichever worker finished
first, so a caller that seeds each item gets the same list for any worker
count.  A task that raises stops the map: the error names the item
(:class:`TaskError`).
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

__all__ = ["run_map", "TaskError", "RAY_INSTALL_HINT"]

T = TypeVar("T")
R = TypeVar("R")

#: How to get Ray when it is missing.
RAY_INSTALL_HINT = "pip install 'mk3s-gym[cluster]'"

_REPR_CHARS = 200


class TaskError(RuntimeError):
    """A task of :func:`run_map` raised.

    The message is one line: the item's position and ``repr``, then the
    original exception's type and message.  The original exception is
    ``__cause__`` (and :attr:`original`); from a worker process or Ray its
    traceback is kept in the cause's text.

    Attributes
    ----------
    index : int
        Position of the item in ``items`` (0-based).
    item : object
        The item the task was called with.
    original : BaseException
        What the task raised.
    """

    def __init__(self, index: int, item: Any, original: BaseException) -> None:
        self.index = index
        self.item = item
        self.original = original
        text = repr(item)
        if len(text) > _REPR_CHARS:
            text = text[: _REPR_CHARS - 3] + "..."
        detail = str(original).strip().splitlines()
        super().__init__(
            f"item {index} ({text}) failed: {type(original).__name__}" + (f": {detail[0]}" if detail else "")
        )

    def __reduce__(self) -> tuple[Any, ...]:  # picklable, e.g. across a Ray boundary
        return (TaskError, (self.index, self.item, self.original))


def run_map(
    fn: Callable[[T], R],
    items: Iterable[T],
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    progress: bool | str = False,
) -> list[R]:
    """Call ``fn(item)`` for every item and return the results in the order of ``items``.

    Parameters
    ----------
    fn : callable
        ``fn(item) -> result``.  With ``workers > 1`` or Ray it must be
        picklable: a function defined at the top level of an importable
        module (on a Ray cluster, importable on every node), and items and
        results must pickle too.
    items : iterable
        The inputs, one task each (consumed once, into a list).
    workers : int or None, optional
        How many tasks run at once.  None (the default): ``os.cpu_count()``.
        1: in this process, one after the other (no pool; with Ray, one task
        in flight at a time).  More than 1: that many worker processes (never
        more than there are items).  On Ray: at most that many tasks in
        flight, and the CPUs of the local instance that ``ray_address="local"``
        starts; None leaves both to Ray (every task submitted at once, one CPU
        each).
    ray_address : str or None, optional
        None (the default): no Ray.  Otherwise the tasks run as Ray tasks,
        and the string is the ``address`` of :func:`ray.init`: ``"auto"``
        connects to the running cluster (``ray start --head`` on this
        machine, or ``RAY_ADDRESS``), ``"host:port"`` or ``"ray://host:port"``
        to that one, and ``"local"`` starts a new Ray instance on this machine
        (with ``workers`` CPUs; no dashboard).  If this process is already
        connected to Ray (:func:`ray.is_initialized`), that connection is used
        whatever the address.  A connection made here stays open for later
        calls; Ray closes it when the process exits.
    progress : bool or str, optional
        A progress bar on stderr (tqdm when it is installed, else a one-line
        counter) when truthy; a string is the bar's label.  Default: none.

    Returns
    -------
    list
        ``[fn(item) for item in items]``, length ``len(items)``, in input
        order.

    Raises
    ------
    TaskError
        When a task raised: names the item; the remaining tasks are cancelled.
    ValueError
        ``workers`` below 1.
    ImportError
        ``ray_address`` given but Ray is not installed (the message says
        ``pip install 'mk3s-gym[cluster]'``).
    ConnectionError
        Ray could not be started or reached at ``ray_address``.

    Examples
    --------
    >>> run_map(abs, [-2, 3, -1], workers=1)
    [2, 3, 1]
    """
    todo = list(items)
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers={workers!r}: give an integer >= 1, or None for every core")
    if ray_address is not None:
        ray = _import_ray()  # before anything runs, even for no items: a missing Ray is reported at once
        if not todo:
            return []
        return _run_ray(ray, fn, todo, workers, ray_address, progress)
    if not todo:
        return []
    n = min(workers or os.cpu_count() or 1, len(todo))
    if n == 1:
        return _run_here(fn, todo, progress)
    return _run_pool(fn, todo, n, progress)


# --------------------------------------------------------------------------- back ends


def _run_here(fn: Callable[[T], R], todo: list[T], progress: bool | str) -> list[R]:
    out: list[R] = []
    with _bar(len(todo), progress) as tick:
        for i, item in enumerate(todo):
            try:
                out.append(fn(item))
            except Exception as exc:
                raise TaskError(i, item, exc) from exc
            tick()
    return out


def _start_method() -> str:
    """``forkserver`` where the platform has it (Linux, macOS), else ``spawn``; never ``fork``."""
    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"


def _run_pool(fn: Callable[[T], R], todo: list[T], n: int, progress: bool | str) -> list[R]:
    results: list[Any] = [None] * len(todo)
    ctx = multiprocessing.get_context(_start_method())
    pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx)
    try:
        with _bar(len(todo), progress) as tick:
            pending: dict[Future[R], int] = {pool.submit(fn, item): i for i, item in enumerate(todo)}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=pending.__getitem__):  # several at once: the first item first
                    i = pending.pop(fut)
                    exc = fut.exception()
                    if exc is not None:
                        raise TaskError(i, todo[i], exc) from exc
                    results[i] = fut.result()
                    tick()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # on an error: the queued tasks never start
    return results


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ImportError(f"Ray is not installed ({exc}); {RAY_INSTALL_HINT}") from None
    return ray


def _connect_ray(ray: Any, address: str, workers: int | None) -> None:
    if ray.is_initialized():
        return
    import logging

    kwargs: dict[str, Any] = {"logging_level": logging.WARNING}
    if address == "local":
        kwargs.update(num_cpus=workers, include_dashboard=False)
    _probe(address)
    try:
        ray.init(address=address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError, OSError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0].split(". ")[0].rstrip(".")
        raise ConnectionError(
            f"ray address {address!r}: cannot connect ({first}); give 'auto' (a running cluster: "
            "'ray start --head'), 'local' (start one here) or the host:port of a running cluster"
        ) from exc


#: Seconds a HOST:PORT Ray address gets to accept a TCP connection before it counts as unreachable.
RAY_PROBE_TIMEOUT_S = 5.0


def _auto_address() -> tuple[str, str] | None:
    """What ``"auto"`` resolves to, in Ray's order: ``RAY_ADDRESS``, else the cluster file the last
    ``ray start`` wrote (under ``RAY_TMPDIR``, ``TMPDIR`` or /tmp); (address, where it came from) or None."""
    env = os.environ.get("RAY_ADDRESS", "").strip()
    if env:
        return None if env in ("auto", "local") else (env, "RAY_ADDRESS")
    tmp = os.environ.get("RAY_TMPDIR") or (os.environ.get("TMPDIR") if sys.platform.startswith("linux") else None)
    path = Path(tmp or "/tmp") / "ray" / "ray_current_cluster"
    try:
        found = path.read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None  # no cluster file: ray.init says at once that no instance runs
    if not found:
        return None
    return found, f"the cluster file {path} of the last 'ray start'; 'ray stop' removes a stale one"


def _probe(address: str) -> None:
    """For a ``[ray://]HOST:PORT`` address, or the one ``"auto"`` resolves to, check that something
    listens there: ``ray.init`` itself retries an unreachable address for minutes, logging each try."""
    import socket

    target, via = address, ""
    if address == "auto" and (resolved := _auto_address()) is not None:
        target, source = resolved
        via = f" (from {source})"
    host, sep, port = target.removeprefix("ray://").rpartition(":")
    if target.startswith("ray://") and not (sep and host.strip("[]") and port.isdigit()):
        # Ray's client would retry such an address for half a minute, printing gRPC's errors.
        raise ConnectionError(
            f"ray address {address!r}{via}: a Ray client address is ray://HOST:PORT; give 'auto' (a running "
            "cluster: 'ray start --head'), 'local' (start one here) or the host:port of a running cluster"
        )
    if not sep or not port.isdigit():
        return  # 'local' or a form Ray parses itself
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=RAY_PROBE_TIMEOUT_S).close()
    except OSError as exc:
        raise ConnectionError(
            f"ray address {address!r}{via}: nothing answers at {host}:{port} ({exc.strerror or exc}); give 'auto' "
            "(a running cluster: 'ray start --head'), 'local' (start one here) or the host:port of a running cluster"
        ) from None


def connect_ray(address: str, workers: int | None = None) -> None:
    """Connect this process to Ray at ``address`` (``"auto"``, ``"local"`` or host:port), as :func:`run_map` does.

    Raises ImportError (with the install hint) without Ray, ConnectionError when it cannot connect;
    the CLI calls it before any work so that a bad address is reported at once.
    """
    _connect_ray(_import_ray(), address, workers)


def _run_ray(
    ray: Any, fn: Callable[[T], R], todo: list[T], workers: int | None, address: str, progress: bool | str
) -> list[R]:
    _connect_ray(ray, address, workers)
    remote = ray.remote(fn)
    limit = len(todo) if workers is None else workers
    results: list[Any] = [None] * len(todo)
    index: dict[Any, int] = {}
    queued = iter(enumerate(todo))

    def submit(k: int) -> None:
        for i, item in queued:
            index[remote.remote(item)] = i
            k -= 1
            if k == 0:
                return

    with _bar(len(todo), progress) as tick:
        submit(limit)
        try:
            while index:
                done, _ = ray.wait(list(index), num_returns=1)
                for ref in done:
                    i = index.pop(ref)
                    try:
                        results[i] = ray.get(ref)
                    except Exception as exc:
                        raise TaskError(i, todo[i], _ray_cause(ray, exc)) from exc
                    tick()
                submit(len(done))
        finally:
            for ref in index:  # after an error (or ^C): stop what is still queued or running
                try:
                    ray.cancel(ref)
                except Exception:  # noqa: BLE001  (already finished, or the connection is gone)
                    pass
    return results


def _ray_cause(ray: Any, exc: BaseException) -> BaseException:
    """The task's own exception inside Ray's wrapper (RayTaskError), when Ray could rebuild it."""
    if isinstance(exc, ray.exceptions.RayTaskError):
        cause = getattr(exc, "cause", None)
        if isinstance(cause, BaseException):
            return cause
    return exc


# --------------------------------------------------------------------------- progress


@contextmanager
def _bar(total: int, progress: bool | str) -> Iterator[Callable[[], None]]:
    """A progress bar on stderr; yields ``tick()``, called once per finished task."""
    if not progress:
        yield lambda: None
        return
    label = progress if isinstance(progress, str) else "tasks"
    try:
        from tqdm import tqdm
    except ImportError:
        tqdm = None
    if tqdm is not None:
        with tqdm(total=total, desc=label, unit="task", file=sys.stderr, dynamic_ncols=True) as bar:
            yield lambda: bar.update(1)
        return
    done = 0
    tty = sys.stderr.isatty()

    def tick() -> None:
        nonlocal done
        done += 1
        width = 24
        fill = round(width * done / max(total, 1))
        end = "\n" if done >= total or not tty else ""
        print(f"\r{label} [{'#' * fill}{'.' * (width - fill)}] {done}/{total}", end=end, file=sys.stderr, flush=True)

    yield tick
