"""The one executor layer: where every stage's many small tasks run (DESIGN §6).

Ingest (a log per task), synth and replay (a chunk of trials per task), the sweeps and the
sensitivity analysis (a batch of trials of one point per task) all run through here:

- :data:`EXECUTORS` names the three executors; :func:`executor_options` turns the command-line
  options (``--executor``, ``--workers``, ``--scheduler``) into checked
  :class:`ExecutorOptions`, and :func:`open_executor` makes the executor they ask for, a
  :class:`concurrent.futures.Executor`:

  - ``sequential``: :class:`SequentialExecutor`, each task run in the caller's thread when it
    is submitted (no process, no pickling);
  - ``processes``: :class:`ProcessesExecutor`, a :class:`~concurrent.futures.ProcessPoolExecutor`
    of local workers whose thread pools are pinned (:func:`pin_threads`);
  - ``dask``: :class:`DaskExecutor`, ``distributed.Client.get_executor()`` on the client of
    :func:`preshape.dask_client.dask_client` (a new ``LocalCluster``, or the scheduler at an
    address).

- :func:`stream` is the one way tasks are run: a bounded window submitted ahead, the results
  yielded in submission order. Outputs therefore never depend on the executor, the number of
  workers or the order the tasks finish in.

- The one rule for a failed item (DESIGN §6, "a failed trial is recorded with its error; the run
  goes on"): an exception raised by a task is caught in the worker and comes back as an
  :class:`Outcome` whose ``error`` is :func:`~preshape.dask_client.error_text` of it; a task
  that never returned (its worker crashed: ``BrokenProcessPool``, a Dask worker killed, an
  argument that cannot be pickled) comes back the same way with ``lost=True``, for each item the
  worker held. Every item yields one outcome, named by the caller's ``name(item)``; nothing
  stops the run but the caller.

The start method of the local processes is **forkserver**, for the whole project (spawn where
the platform has no forkserver, i.e. Windows). Not fork: a forked worker copies the parent's
threads' locks (Dask's event loop, tqdm's monitor, Arrow's pools), which may be held at the fork
and are never released in the child (Python 3.12 warns about forking a process with threads,
and 3.14 makes forkserver the POSIX default). Not spawn: a spawned worker is a fresh interpreter
that imports the caller's ``__main__`` again; forkserver forks each worker from one small
server process started once, so a pool costs a fork per worker. Either way a worker imports the
pipeline on its first task, after :func:`pin_threads` has set the thread variables.

Why the threads are pinned: each worker runs one task at a time and the machine's cores are
shared out by the number of workers. A BLAS, OpenMP or numba thread pool inside a worker would
oversubscribe the cores the other workers use (the engine's work is many small matrix
products, which threads slow down rather than speed up). The variables are those of the Dask
workers (:data:`preshape.dask_client.PINNED_ENV`).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from preshape.dask_client import PINNED_ENV, bounded_workers, dask_client, error_text

if TYPE_CHECKING:
    from dask.distributed import Client

__all__ = [
    "DASK",
    "EXECUTORS",
    "PROCESSES",
    "SEQUENTIAL",
    "START_METHOD",
    "AnyExecutor",
    "DaskExecutor",
    "ExecutorOptions",
    "Outcome",
    "ProcessesExecutor",
    "SequentialExecutor",
    "executor_options",
    "open_executor",
    "pin_threads",
    "stream",
]

SEQUENTIAL = "sequential"
PROCESSES = "processes"
DASK = "dask"
#: the executors, in the order the command lines offer them (argparse ``choices=``)
EXECUTORS = (SEQUENTIAL, PROCESSES, DASK)

#: the start method of every local worker process (module docstring)
START_METHOD = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"

I = TypeVar("I")  # noqa: E741  (an item)
R = TypeVar("R")  # a task's return value


@dataclass(frozen=True)
class ExecutorOptions:
    """Where a run's tasks go: checked by :func:`executor_options`.

    Attributes:
        name: one of :data:`EXECUTORS`.
        workers: worker processes asked for (None: one per CPU); ignored by an existing Dask
            cluster, and by ``sequential`` (where a stage may use it for a helper process).
        scheduler: the address of an existing Dask scheduler (``name`` is then ``dask``).
    """

    name: str = SEQUENTIAL
    workers: int | None = None
    scheduler: str | None = None

    @property
    def parallel(self) -> bool:
        """Whether tasks run in other processes (their arguments and results are pickled)."""
        return self.name != SEQUENTIAL

    @property
    def local_processes(self) -> bool:
        """Whether tasks run in worker processes this run starts on this machine, which see
        its files and write them where the caller would."""
        return self.name == PROCESSES


def executor_options(
    executor: str | None,
    workers: int | None = None,
    scheduler: str | None = None,
    *,
    error: type[Exception],
    default: str = SEQUENTIAL,
    prefix: str = "",
) -> ExecutorOptions:
    """The options of a run, checked: the one rule of every command.

    ``executor`` None means ``dask`` with a scheduler address, else ``default``. A scheduler
    address with another executor named is refused (it would be ignored).

    Args:
        executor: the name asked for, or None.
        workers: worker processes asked for, or None.
        scheduler: a Dask scheduler's address, or None.
        error: the caller's error type.
        default: the executor when none is named and no scheduler given.
        prefix: how the caller's options are spelt in messages (``"--"`` on a command line).

    Raises:
        error: an executor not in :data:`EXECUTORS` (the message names the allowed ones), a
            worker count below 1 or above :func:`preshape.dask_client.max_workers`, or a
            scheduler with an executor other than ``dask``.
    """
    name = executor if executor is not None else (DASK if scheduler is not None else default)
    if name not in EXECUTORS:
        raise error(f"{prefix}executor: expected one of {list(EXECUTORS)}, got {name!r}")
    if scheduler is not None and name != DASK:
        raise error(f"{prefix}scheduler needs {prefix}executor dask (got {prefix}executor {name})")
    if workers is not None:
        bounded_workers(workers, error=error, name=f"{prefix}workers", below_one="≥ 1")
    return ExecutorOptions(name, workers, scheduler)


def pin_threads() -> None:
    """Pin a worker's BLAS, OpenMP and numba thread pools to one thread (module docstring).

    The worker initialiser of :class:`ProcessesExecutor`: it sets :data:`PINNED_ENV` before
    the worker's first task imports numpy, and, should numpy already be loaded (a ``__main__``
    that imports it, preloaded by the start method), limits the loaded pools through
    ``threadpoolctl`` where it is installed.
    """
    os.environ.update(PINNED_ENV)
    if "numpy" in sys.modules:
        with contextlib.suppress(ImportError):
            from threadpoolctl import threadpool_limits  # type: ignore[import-untyped]

            threadpool_limits(limits=1)


class SequentialExecutor(Executor):
    """An executor that runs each task in the caller's thread, as it is submitted.

    The future it returns is done: its result, or the exception the task raised
    (``KeyboardInterrupt`` and other ``BaseException`` propagate from :meth:`submit`).
    """

    #: tasks that run at once
    slots = 1
    #: tasks :func:`stream` keeps submitted ahead by default: each runs when it is wanted
    window = 1

    def __init__(self) -> None:
        self._shutdown = False

    def submit(self, fn: Callable[..., R], /, *args: Any, **kwargs: Any) -> Future[R]:
        """Run ``fn(*args, **kwargs)`` now; its outcome is the returned future's."""
        if self._shutdown:
            raise RuntimeError("cannot schedule new futures after shutdown")
        future: Future[R] = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as exc:
            future.set_exception(exc)
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Take no more tasks (none is ever pending)."""
        self._shutdown = True

    def share(self, value: Any) -> Any:
        """``value``, as every task receives it (see :meth:`DaskExecutor.share`)."""
        return value

    def worker_cpu_s(self) -> float | None:
        """None: no worker processes."""
        return None


class ProcessesExecutor(ProcessPoolExecutor):
    """A pool of ``workers`` local processes (:data:`START_METHOD`), pinned by
    :func:`pin_threads`; they start as the first tasks are submitted."""

    def __init__(self, workers: int) -> None:
        super().__init__(
            max_workers=workers,
            mp_context=multiprocessing.get_context(START_METHOD),
            initializer=pin_threads,
        )
        #: tasks that run at once
        self.slots = workers
        #: tasks :func:`stream` keeps submitted ahead by default: one waiting per worker
        self.window = 2 * workers

    def share(self, value: Any) -> Any:
        """``value`` (pickled with each task)."""
        return value

    def worker_cpu_s(self) -> float | None:
        """None: not measured for local processes."""
        return None


class DaskExecutor(Executor):
    """``client.get_executor(pure=False)``: each submission is a computation of its own, never a
    cached result of an earlier run's."""

    def __init__(self, client: Client) -> None:
        self.client = client
        self._inner = client.get_executor(pure=False)
        #: tasks that run at once (the cluster's threads)
        self.slots = max(1, sum(client.nthreads().values()))
        #: tasks :func:`stream` keeps submitted ahead by default: one waiting per thread
        self.window = 2 * self.slots

    def submit(self, fn: Callable[..., R], /, *args: Any, **kwargs: Any) -> Future[R]:
        """Send ``fn(*args, **kwargs)`` to the cluster."""
        return self._inner.submit(fn, *args, **kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Take no more tasks; with ``cancel_futures`` the pending ones are cancelled."""
        if cancel_futures:
            self.client.cancel(list(self._inner._futures))
        self._inner.shutdown(wait=wait and not cancel_futures)

    def share(self, value: Any) -> Any:
        """``value`` sent to every worker once (``scatter``), not once per task: pass what this
        returns as one of :func:`stream`'s ``shared`` arguments."""
        return self.client.scatter(value, broadcast=True, hash=False)

    def worker_cpu_s(self) -> float | None:
        """CPU seconds the workers' processes have used so far."""
        return float(sum(self.client.run(time.process_time).values()))


AnyExecutor = SequentialExecutor | ProcessesExecutor | DaskExecutor


@contextlib.contextmanager
def open_executor(
    options: ExecutorOptions, *, error: type[Exception], tasks: int | None = None
) -> Iterator[AnyExecutor]:
    """The executor ``options`` ask for, shut down when the block ends (the tasks still pending
    then are cancelled: a run stopped early reads nothing more).

    Args:
        options: from :func:`executor_options`.
        error: the caller's error type.
        tasks: the number of tasks, if known: a pool or local cluster is no larger.

    Raises:
        error: an unknown executor name, a worker count out of range, a pool that could not
            start, or a Dask cluster that could not be started or reached (names its address).
    """
    if options.name not in EXECUTORS:
        raise error(f"executor: expected one of {list(EXECUTORS)}, got {options.name!r}")
    executor: AnyExecutor
    if options.name == SEQUENTIAL:
        executor = SequentialExecutor()
        yield executor
        executor.shutdown()
        return
    if options.name == PROCESSES:
        n = bounded_workers(options.workers, tasks, error=error, below_one="≥ 1")
        try:
            executor = ProcessesExecutor(n)
        except (OSError, ValueError) as exc:
            raise error(f"processes executor: could not start the pool ({exc})") from exc
        try:
            yield executor
        finally:
            executor.shutdown(wait=True, cancel_futures=True)
        return
    local = None if options.scheduler else bounded_workers(options.workers, tasks, error=error)
    with dask_client(local, options.scheduler, error=error) as client:
        executor = DaskExecutor(client)
        try:
            yield executor
        finally:
            executor.shutdown(wait=False, cancel_futures=True)


@dataclass(frozen=True)
class Outcome(Generic[I, R]):
    """What became of one item: its task's value, or the error that is its failure record.

    Attributes:
        item: the item submitted (it never crosses back from the worker).
        name: the caller's name of the item (``name(item)``), for its failure record.
        value: the task's return value (None when it failed).
        error: None, or the failure as one line (``"Type: message (at file.py:line)"``).
        lost: the task never returned: its worker crashed or was lost, or its arguments or
            result could not be sent (``error`` says which).
    """

    item: I
    name: str
    value: R | None = None
    error: str | None = None
    lost: bool = False

    @property
    def ok(self) -> bool:
        """Whether the task returned."""
        return self.error is None

    def failure(self) -> str:
        """The failure record's text: the item's name and the error."""
        return f"{self.name}: {'worker lost: ' if self.lost else ''}{self.error}"


#: the end of ``items`` (:func:`stream`)
_END: Any = object()


@dataclass(frozen=True)
class _Returned:
    """What a task sends back: its value, or its exception as text (:func:`_guarded`)."""

    value: Any = None
    error: str | None = None


def _guarded(fn: Callable[..., Any], *args: Any) -> _Returned:
    """``fn(*args)`` in the worker; an exception it raises is returned as text (the one rule)."""
    try:
        return _Returned(fn(*args))
    except Exception as exc:  # recorded with the item, the run goes on
        return _Returned(error=error_text(exc))


def stream(
    executor: Executor,
    fn: Callable[..., R],
    items: Iterable[I],
    *,
    window: int | None = None,
    shared: tuple[Any, ...] = (),
    name: Callable[[I], str] = str,
) -> Iterator[Outcome[I, R]]:
    """Run ``fn(*shared, item)`` for every item; yield the outcomes in the items' order.

    At most ``window`` items are submitted and not yet yielded: an item is drawn from
    ``items`` only when it is about to be submitted (a generator that loads data from disk is
    advanced as the run needs it), and the next is submitted after the consumer has taken the
    previous outcome (with :class:`SequentialExecutor` each task runs when its outcome is
    about to be wanted). A failed item is an :class:`Outcome` with an ``error`` (module
    docstring); the stream goes on.

    Args:
        executor: from :func:`open_executor` (or any ``concurrent.futures.Executor``).
        fn: the task, picklable for the parallel executors (a module-level function).
        items: the tasks' items, each picklable.
        window: items in flight (default: the executor's ``window``, twice its workers, 1
            when sequential, and 1 for an executor without one); at least 1.
        shared: leading arguments of every call (see :meth:`DaskExecutor.share`).
        name: an item's name in its failure record.

    Yields:
        One outcome per item, in order.
    """
    if window is None:
        window = int(getattr(executor, "window", 1))
    if window < 1:
        raise ValueError(f"window: expected ≥ 1, got {window}")
    pending: deque[tuple[I, Future[_Returned] | BaseException]] = deque()
    todo = iter(items)

    def fill() -> None:
        while len(pending) < window:
            item = next(todo, _END)
            if item is _END:
                return
            try:
                pending.append((item, executor.submit(_guarded, fn, *shared, item)))
            except Exception as exc:  # refused: a broken pool, an argument Dask cannot send
                pending.append((item, exc))

    try:
        fill()
        while pending:
            item, future = pending.popleft()
            yield _collect(item, future, name)
            fill()
    finally:  # closed early: the tasks not yet running are not run
        for _, future in pending:
            if isinstance(future, Future):
                future.cancel()


def _collect(
    item: I, future: Future[_Returned] | BaseException, name: Callable[[I], str]
) -> Outcome[I, Any]:
    """The outcome of ``item``: its task's, or the worker's failure to run it."""
    try:
        if isinstance(future, BaseException):
            raise future
        returned = future.result()
    except Exception as exc:  # a worker crashed or was lost, or the task could not be sent
        return Outcome(item, name(item), error=error_text(exc), lost=True)
    if returned.error is not None:
        return Outcome(item, name(item), error=returned.error)
    return Outcome(item, name(item), value=returned.value)
