"""Many input files, one command: files in parallel processes (``--jobs N``) or on a Dask
cluster (``--scheduler tcp://HOST:PORT``), one progress display, one summary table.

A command hands :func:`run_files` a picklable function of one file (a module-level function
taking the path and keyword arguments, returning a JSON-ready dict); each file is one task, run
in its own worker process (``spawn``: a fresh interpreter per worker, nothing inherited from the
CLI's threads), or by a Dask worker that reads its own file (the paths must be the same on the
workers: a shared file system). A file that fails with a softlab error (bad input, a device or
run failure) gives its one-line message in its row; the others still run. Results come back in
the order of the files.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from softlab.errors import BadInput, SoftlabError

CONNECT_TIMEOUT_S = 10.0   # how long to wait for a Dask scheduler to answer


class ClusterError(SoftlabError):
    """The Dask scheduler cannot be reached, or lost the work: a run failure, exit code 3."""

    exit_code = 3


@dataclass
class FileResult:
    """One file's outcome: ``value`` (the function's dict) or ``error`` and its exit code."""

    path: Path
    value: dict[str, Any] | None = None
    error: str | None = None
    exit_code: int = 0
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def _run_one(func: Callable[..., dict], path: str, kwargs: dict) -> tuple[dict | None, str | None,
                                                                         int, float]:
    """In a worker: the function on one file, a softlab error as (None, message, code)."""
    start = time.perf_counter()
    try:
        return func(Path(path), **kwargs), None, 0, time.perf_counter() - start
    except SoftlabError as exc:
        return None, str(exc), exc.exit_code, time.perf_counter() - start


def check_jobs(jobs: int | None, count: int) -> int:
    """Worker processes for ``count`` files: ``jobs`` (>= 1) or, when None, one per CPU."""
    if jobs is None:
        jobs = os.cpu_count() or 1
    if jobs < 1:
        raise BadInput(f"--jobs must be at least 1, got {jobs}")
    return max(1, min(jobs, count))


def run_files(func: Callable[..., dict], paths: Sequence[Path], *, jobs: int | None = None,
              scheduler: str | None = None, progress=None, **kwargs) -> list[FileResult]:
    """``func(path, **kwargs)`` for every path, in parallel; results in the paths' order.

    ``progress(done, total, result)`` is called in this process as each file finishes.
    ``scheduler``: a Dask scheduler address (``tcp://HOST:PORT``); needs ``dask.distributed``
    (the ``dask`` extra).
    """
    paths = [Path(p) for p in paths]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise BadInput(f"no such file: {', '.join(missing)}")
    results = [FileResult(p) for p in paths]

    def finished(i: int, outcome) -> None:
        value, error, code, seconds = outcome
        r = results[i]
        r.value, r.error, r.exit_code, r.seconds = value, error, code, seconds
        if progress is not None:
            progress(sum(1 for x in results if x.value is not None or x.error), len(paths), r)

    if scheduler is not None:
        _run_dask(func, paths, kwargs, scheduler, finished)
        return results
    workers = check_jobs(jobs, len(paths))
    if workers == 1:
        for i, p in enumerate(paths):
            finished(i, _run_one(func, str(p), kwargs))
        return results
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from softlab.numerics.threads import limit_threads, usable_cores

    context = multiprocessing.get_context("spawn")
    share = max(1, usable_cores() // workers)    # each worker's threads: its share of the cores
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=limit_threads,
                             initargs=(share,)) as pool:
        futures = {pool.submit(_run_one, func, str(p), kwargs): i for i, p in enumerate(paths)}
        for future in as_completed(futures):
            finished(futures[future], future.result())
    return results


def _run_dask(func, paths, kwargs, scheduler: str, finished) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise BadInput("--scheduler needs dask.distributed: pip install 'softlab[dask]'") \
            from None
    try:
        client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
    try:
        futures = {client.submit(_run_one, func, str(p), kwargs, pure=False,
                                 key=f"softlab-{i}-{p.name}"): i for i, p in enumerate(paths)}
        for future in as_completed(futures):
            finished(futures[future], future.result())
    finally:
        client.close()


def exit_code(results: Sequence[FileResult]) -> int:
    """The command's exit code: 0 when every file succeeded, else the largest file's code."""
    return max((r.exit_code for r in results if r.error), default=0)


def run_with_progress(verb: str, paths: Sequence[Path], func: Callable[..., dict], *,
                      jobs: int | None = None, scheduler: str | None = None,
                      **kwargs) -> list[FileResult]:
    """:func:`run_files` under one progress bar on stderr (``verb``, files done / total)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from softlab.commands.ui import err

    check_jobs(jobs, len(paths))
    with Progress(verb, BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  "{task.description}", console=err, transient=True) as bar:
        task = bar.add_task("", total=len(paths))

        def progress(done, total, result):
            bar.update(task, completed=done, description=result.path.name)

        return run_files(func, paths, jobs=jobs, scheduler=scheduler, progress=progress,
                         **kwargs)


def report_errors(results: Sequence[FileResult], console) -> None:
    """One line per failed file on ``console``; exit with the worst file's code if any failed."""
    for r in results:
        if r.error:
            console.print(f"softlab: error: {r.path}: {r.error}", highlight=False, markup=False,
                          soft_wrap=True)
    code = exit_code(results)
    if code:
        import typer

        raise typer.Exit(code)
