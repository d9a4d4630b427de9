"""Write-behind: files written by one worker process while this one goes on computing.

``preshape synth`` simulates a study and writes each trial's log as its batch ends; the two
take about 11 s and 7 s on the paper study, and both are CPU-bound Python. With a second core
the logs can be written by a worker process while the next batch runs (``synth --workers 2``
with the sequential executor). :class:`WriteBehind` is that worker: it is given the writer
object once (sent when the process starts), then jobs, which it runs one at a time in the
order they were submitted. Each job's return value comes back in that order, so what the
caller merges from them does not depend on timing.

The worker is spawned, not forked (the caller holds Arrow's and numba's threads), and at most
``max_pending`` jobs are in flight: the caller waits for the oldest before submitting more, so
the results waiting to be written stay a bounded few batches, whatever the study's size.
A job's exception is raised in the caller when its result is collected; the remaining jobs are
then cancelled and the process is shut down. A job's arguments are sent when the executor gets
to them, so the caller must not change them after :meth:`WriteBehind.submit` (synth's results
are fresh arrays per trial).
"""

from __future__ import annotations

import multiprocessing
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any, Generic, TypeVar

__all__ = ["WriteBehind"]

R = TypeVar("R")

#: the writer object of this worker process (set once by :func:`_start`)
_WRITER: Any = None


def _start(writer: Any) -> None:
    global _WRITER
    _WRITER = writer


def _run(method: str, args: tuple[Any, ...]) -> Any:
    return getattr(_WRITER, method)(*args)


class WriteBehind(Generic[R]):
    """Calls ``writer.<method>(*args)`` in one worker process, in submission order.

    Use as a context manager; :meth:`submit` returns the results of the jobs that finished
    meanwhile (oldest first), :meth:`drain` the rest.

    Args:
        writer: the object whose method the jobs call (sent to the worker once; picklable).
        method: the name of that method.
        max_pending: jobs in flight at most before :meth:`submit` waits for the oldest.
    """

    def __init__(self, writer: Any, method: str, *, max_pending: int = 128) -> None:
        if max_pending < 1:
            raise ValueError(f"max_pending: expected at least 1, got {max_pending}")
        self._method = method
        self._max = max_pending
        self._pending: deque[Future[R]] = deque()
        self._pool = ProcessPoolExecutor(
            max_workers=1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_start,
            initargs=(writer,),
        )

    def __enter__(self) -> WriteBehind[R]:
        return self

    def __exit__(self, *exc: object) -> None:
        for fut in self._pending:
            fut.cancel()
        self._pool.shutdown(wait=True, cancel_futures=True)

    def submit(self, *args: Any) -> list[R]:
        """Queue one job; the results of the oldest jobs that are done (or waited for)."""
        self._pending.append(self._pool.submit(_run, self._method, args))
        out = []
        while self._pending and (len(self._pending) > self._max or self._pending[0].done()):
            out.append(self._pending.popleft().result())
        return out

    def drain(self) -> Iterator[R]:
        """The results of every job still pending, oldest first (waiting for each)."""
        while self._pending:
            yield self._pending.popleft().result()
