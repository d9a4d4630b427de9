"""Logs read in parallel: local worker processes, or the workers of a Dask cluster.

A study is often hundreds of small logs; each is read into its own part folder by one task
(``ingest.run._ingest_one``: read, decode, segment, align, write the part under a temporary
name, rename it), and the parent assembles the tables from the parts in the order of the logs'
paths once every task is done. The tables therefore do not depend on the executor, the number
of workers or the order in which the tasks finish: a part is a function of its log alone.

``processes`` forks the workers where the platform can (they inherit the imported modules and
the topic map instead of importing them again; about a second each otherwise); ``dask`` sends
the tasks to the cluster of :func:`preshape.dask_client.dask_client`, a new ``LocalCluster`` or
an existing scheduler, whose workers must see the logs and the table folder at the same paths
(a shared file system). A task that fails outside the reader (a worker killed, a lost
connection) is that log's failure, reported like a log that cannot be read.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import TYPE_CHECKING

from preshape.dask_client import bounded_workers
from preshape.ingest.errors import IngestError

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator, Sequence
    from pathlib import Path

    from preshape.ingest.detect import LogSource
    from preshape.ingest.run import FileOutcome
    from preshape.ingest.topicmap import TopicMap

__all__ = ["EXECUTORS", "IngestJob", "choose_executor", "ingest_jobs", "iter_jobs"]

EXECUTORS = ("sequential", "processes", "dask")

#: the arguments of one log's task: source, relative path, content hash, part folder, topic
#: map, study name
IngestJob = tuple["LogSource", str, str, "Path", "TopicMap", "str | None"]


def choose_executor(executor: str | None, workers: int | None, scheduler: str | None) -> str:
    """The executor the options ask for: ``dask`` with a scheduler address, the one named,
    else ``processes`` for more than one worker and ``sequential`` otherwise.

    Raises:
        IngestError: an unknown executor, a worker count below 1 or above
            :func:`preshape.dask_client.max_workers`, or a scheduler address with an executor
            other than ``dask``.
    """
    if executor is not None and executor not in EXECUTORS:
        raise IngestError(f"--executor: expected one of {list(EXECUTORS)}, got {executor!r}")
    if workers is not None:
        bounded_workers(workers, error=IngestError, name="--workers")
    if scheduler is not None:
        if executor not in (None, "dask"):
            raise IngestError(f"--scheduler needs --executor dask (got --executor {executor})")
        return "dask"
    if executor is not None:
        return executor
    return "processes" if (workers or 1) > 1 else "sequential"


def _run(job: IngestJob) -> FileOutcome:
    """One log's task (in a worker)."""
    from preshape.ingest.run import _ingest_one

    return _ingest_one(*job)


def _failed(job: IngestJob, exc: BaseException) -> FileOutcome:
    from preshape.ingest.run import FileOutcome

    source, rel = job[0], job[1]
    message = f"{source.path}: the worker reading it failed ({type(exc).__name__}: {exc})"
    return FileOutcome(rel, source.format, "failed", message)


def _context() -> multiprocessing.context.BaseContext:
    """Fork where available (the workers start with the parent's modules loaded)."""
    if "fork" in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("fork")
    return multiprocessing.get_context()


def ingest_jobs(
    jobs: Sequence[IngestJob],
    executor: str,
    workers: int | None = None,
    scheduler: str | None = None,
    on_done: Callable[[int], None] | None = None,
) -> dict[str, FileOutcome]:
    """Run every job; return each log's outcome by its relative path.

    Args:
        jobs: the logs to read (their parts are written by the tasks).
        executor: ``processes`` or ``dask`` (``sequential`` runs them here, in order).
        workers: worker processes (default: one per CPU; ignored with ``scheduler``).
        scheduler: address of an existing Dask scheduler.
        on_done: called with the job's index as each one finishes (progress).

    Raises:
        IngestError: the Dask cluster cannot be started or reached.
    """
    results: dict[str, FileOutcome] = {}
    for i, outcome in iter_jobs(jobs, executor, workers, scheduler):
        results[jobs[i][1]] = outcome
        if on_done is not None:
            on_done(i)
    return results


def iter_jobs(
    jobs: Sequence[IngestJob],
    executor: str,
    workers: int | None = None,
    scheduler: str | None = None,
) -> Iterator[tuple[int, FileOutcome]]:
    """Run every job; yield ``(job index, outcome)`` as each finishes (any order).

    The pool or cluster lives as long as the iterator: close it (or run it to the end) to
    shut it down. Arguments and errors as :func:`ingest_jobs`.
    """
    if executor == "sequential" or not jobs:
        for i, job in enumerate(jobs):
            yield i, _run(job)
        return
    if executor == "processes":
        n = bounded_workers(workers, len(jobs), error=IngestError, name="--workers")
        with ProcessPoolExecutor(max_workers=n, mp_context=_context()) as pool:
            futures = {pool.submit(_run, job): i for i, job in enumerate(jobs)}
            try:
                for future in as_completed(futures):
                    i = futures[future]
                    try:
                        outcome = future.result()
                    except Exception as exc:  # a worker died (BrokenProcessPool), or pickling
                        outcome = _failed(jobs[i], exc)
                    yield i, outcome
            finally:  # closed early (a --strict failure): the logs not started are not read
                for future in futures:
                    future.cancel()
        return
    if executor == "dask":
        yield from _dask(jobs, workers, scheduler)
        return
    raise IngestError(f"executor: expected one of {list(EXECUTORS)}, got {executor!r}")


def _dask(
    jobs: Sequence[IngestJob], workers: int | None, scheduler: str | None
) -> Iterator[tuple[int, FileOutcome]]:
    from dask.distributed import as_completed as dask_completed

    from preshape.dask_client import dask_client

    n = None if scheduler else bounded_workers(workers, len(jobs), error=IngestError)
    with dask_client(n, scheduler, error=IngestError) as client:
        # pure=False: two runs over the same logs are two computations, not a cached result
        futures = client.map(_run, list(jobs), pure=False)
        index = {future.key: i for i, future in enumerate(futures)}
        try:
            for future in dask_completed(futures):
                i = index[future.key]
                try:
                    outcome = future.result()
                except Exception as exc:  # a worker lost, or the task could not be sent
                    outcome = _failed(jobs[i], exc)
                yield i, outcome
        finally:
            client.cancel(futures)
