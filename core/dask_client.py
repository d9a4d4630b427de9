"""One way to get a Dask client: the Dask executor of :mod:`preshape.executors` (every stage).

:func:`dask_client` either starts a ``LocalCluster`` of single-threaded worker processes or
connects, with a time-out, to an existing scheduler by address; a failure to do either is raised
as the caller's own error type, naming the cluster or the address. :func:`error_text` is how an
exception becomes the one line a failed trial or task records.

Why the workers are pinned: each worker is one process running one task at a time, and the
machine's cores are shared out by the number of workers. A BLAS, OpenMP or numba thread pool
inside a worker would oversubscribe the cores the other workers use (the engine's work is many
small matrix products, which threads slow down rather than speed up). BLAS reads its variable
when numpy loads, so the variables are set before a worker process is spawned (Dask's
``distributed.nanny.pre-spawn-environ``, which sets them in this process too, as Dask already
does by default for the three BLAS ones) and again in the worker's environment. Workers of an
existing cluster are started by someone else: start them with ``--nthreads 1`` and the variables
of :data:`PINNED_ENV`.

Why not ``distributed.Client(...)`` at each call site: a bare ``Client()`` starts a
``LocalCluster`` with the threads per worker it derives from the core count (2 per worker on 8
cores) and no pinned thread pools (the oversubscription above); ``Client(address)`` waits for
an unreachable scheduler as long as ``distributed.comm.timeouts.connect`` says (30 s by
default) and raises Dask's own errors, which name neither the address nor the stage. This
helper is the one place the workers are pinned, the time-out is applied
(:data:`CONNECT_TIMEOUT_S`) and a failure becomes the caller's error.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import traceback
import warnings
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dask.distributed import Client

__all__ = [
    "CONNECT_TIMEOUT_S",
    "PINNED_ENV",
    "bounded_workers",
    "connect_timeout_s",
    "dask_client",
    "error_text",
    "max_workers",
]

#: the thread pools of a worker process, each pinned to one thread (see the module docstring)
PINNED_ENV: dict[str, str] = {
    # (numpy's and Arrow's memory settings are not pinned: a local worker inherits what
    # PRESHAPE_HUGEPAGES chose for the command, preshape.pages)
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}

#: how long to wait for an existing scheduler before giving up (a scheduler on the same network
#: answers in milliseconds; PRESHAPE_DASK_CONNECT_TIMEOUT_S sets another)
CONNECT_TIMEOUT_S = 5.0
#: the environment variable that sets the connect time-out (seconds)
CONNECT_TIMEOUT_ENV = "PRESHAPE_DASK_CONNECT_TIMEOUT_S"
#: worker processes per CPU a run may ask for (more only wait for a core and cost memory)
WORKERS_PER_CPU = 4
#: the environment variable that sets another most worker processes
MAX_WORKERS_ENV = "PRESHAPE_MAX_WORKERS"


def _env_number(name: str, kind: type[int] | type[float], error: type[Exception]) -> float | None:
    """The positive finite number in the environment variable ``name``, or None when unset."""
    raw = os.environ.get(name, "").strip()
    if not raw:
        return None
    try:
        value = kind(raw)
    except ValueError:
        value = None
    if value is None or not (math.isfinite(value) and value > 0):
        what = "a whole number >= 1" if kind is int else "a number of seconds > 0"
        raise error(f"{name}={raw!r}: expected {what}")
    return value


def max_workers(error: type[Exception] = ValueError) -> int:
    """The most worker processes one run may ask for: ``PRESHAPE_MAX_WORKERS``, else
    :data:`WORKERS_PER_CPU` × the CPU count.

    Raises:
        error: the variable is set to something other than a whole number >= 1.
    """
    value = _env_number(MAX_WORKERS_ENV, int, error)
    return int(value) if value is not None else WORKERS_PER_CPU * (os.cpu_count() or 1)


def bounded_workers(
    workers: int | None,
    tasks: int | None = None,
    *,
    error: type[Exception],
    name: str = "workers",
    below_one: str = ">= 1",
) -> int:
    """The worker processes to start: ``workers`` (default: one per CPU) checked, then no more
    than ``tasks`` (a pool larger than the work only starts idle processes).

    The one rule of every executor (ingest, replay, sweeps): at least one worker, and at most
    :func:`max_workers`, so ``--workers 100000`` is refused instead of starting a process per
    task.

    Args:
        workers: the count asked for, or None.
        tasks: the number of tasks (chunks, logs, batches) the pool will run, if known.
        error: the caller's error type.
        name: how the caller names the count in messages (``--workers``; ``""``: not named,
            as argparse names the option itself).
        below_one: the words of the lower bound in the caller's message (``>= 1``).

    Raises:
        error: fewer than 1, or more than :func:`max_workers`.
    """
    prefix = f"{name}: " if name else ""
    n = (os.cpu_count() or 1) if workers is None else workers
    if int(n) != n or n < 1:
        raise error(f"{prefix}expected {below_one}, got {workers!r}")
    most = max_workers(error)
    if n > most:
        raise error(
            f"{prefix}{n} worker processes is more than the {most} this machine runs "
            f"({WORKERS_PER_CPU} per CPU; set {MAX_WORKERS_ENV} to allow more)"
        )
    n = int(n)
    return max(1, min(n, tasks)) if tasks is not None else n


def connect_timeout_s(error: type[Exception] = ValueError) -> float:
    """The time-out for connecting to a scheduler: ``PRESHAPE_DASK_CONNECT_TIMEOUT_S``, else
    :data:`CONNECT_TIMEOUT_S`.

    Raises:
        error: the variable is set to something other than a positive number of seconds.
    """
    value = _env_number(CONNECT_TIMEOUT_ENV, float, error)
    return float(value) if value is not None else CONNECT_TIMEOUT_S


def error_text(exc: BaseException) -> str:
    """``"Type: message (at file.py:line)"``: an exception as one line, with where it was raised.

    The location is the innermost frame of the traceback (file name only, so the text does not
    depend on where the code is installed); it is what is left of the traceback once the error
    has crossed from a worker into a results table.
    """
    last = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
    where = f" (at {Path(last[0].filename).name}:{last[0].lineno})" if last else ""
    return f"{type(exc).__name__}: {exc}{where}"


async def _handshake(address: str, timeout_s: float) -> None:
    """Open a comm to ``address`` and complete Dask's handshake, or raise.

    ``distributed.comm.connect`` retries the TCP connection until its time-out, then waits for
    the peer's handshake without one, so a ``Client`` of an address that accepts connections
    and says nothing (a wrong port, a tunnel to a dead host) would wait forever. Here the
    handshake gets as long again as the connection.

    Raises:
        OSError: no connection within ``timeout_s`` (Dask's own message).
        TimeoutError: connected, but no handshake came back.
    """
    from distributed.comm import connect

    try:
        comm = await asyncio.wait_for(connect(address, timeout=timeout_s), 2 * timeout_s)
    except TimeoutError:
        raise TimeoutError(
            f"{address} accepts connections but sent no Dask handshake within {timeout_s:g} s"
        ) from None
    await comm.close()


@contextlib.contextmanager
def dask_client(
    workers: int | None,
    scheduler: str | None,
    *,
    error: type[Exception],
    timeout_s: float | None = None,
) -> Iterator[Client]:
    """A Dask client: of a new ``LocalCluster``, or of the scheduler at ``scheduler``.

    The local cluster has ``workers`` processes (default: one per CPU) of one thread each, the
    thread pools of :data:`PINNED_ENV` pinned to one thread, no dashboard and only errors
    logged. Client and cluster are closed when the block ends, however it ends.

    Args:
        workers: ``LocalCluster`` worker processes (ignored with ``scheduler``).
        scheduler: address of an existing scheduler (``tcp://HOST:PORT``), or None.
        error: the caller's error type, raised when the cluster cannot be started or reached.
        timeout_s: how long to wait for the scheduler at ``scheduler`` (default:
            :func:`connect_timeout_s`); Dask's own ``distributed.comm.timeouts.connect`` is
            set to it while the client connects.

    Yields:
        The connected client.

    Raises:
        error: ``workers`` < 1 or above :func:`max_workers`, the cluster could not start, or
            no scheduler answered at ``scheduler`` within ``timeout_s`` (the message names the
            address and the cause).
            Errors raised inside the block are not wrapped.
    """
    # dask.distributed takes a good fraction of a second to import: paid only when a cluster is
    # wanted, not by every importer of the executors (the sequential ones, `preshape --help`)
    import dask
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        timeout_s = connect_timeout_s(error) if timeout_s is None else timeout_s
        try:
            # in a thread of its own, whether or not this one runs an event loop
            with ThreadPoolExecutor(max_workers=1) as pool:
                pool.submit(asyncio.run, _handshake(scheduler, timeout_s)).result()
            with dask.config.set({"distributed.comm.timeouts.connect": f"{timeout_s:g}s"}):
                client = Client(scheduler, timeout=f"{timeout_s:g}s")
        except Exception as exc:
            where = f"the Dask scheduler at {scheduler} (time-out {timeout_s:g} s)"
            raise error(f"could not connect to {where}: {error_text(exc)}") from exc
        try:
            yield client
        finally:
            client.close()
        return

    n = bounded_workers(workers, error=error)
    pre_spawn = {**dask.config.get("distributed.nanny.pre-spawn-environ", {}), **PINNED_ENV}
    cluster = None
    try:
        with (
            warnings.catch_warnings(),
            dask.config.set({"distributed.nanny.pre-spawn-environ": pre_spawn}),
        ):
            # with the dashboard off the scheduler still serves /health over HTTP, on another
            # port when 8787 is taken: harmless
            warnings.filterwarnings("ignore", message=r"Port \d+ is already in use")
            cluster = LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
                silence_logs=logging.ERROR,
                env=dict(PINNED_ENV),
            )
        client = Client(cluster)
    except Exception as exc:
        if cluster is not None:
            cluster.close()
        raise error(
            f"could not start a Dask LocalCluster of {n} worker(s) ({error_text(exc)})"
        ) from exc
    try:
        yield client
    finally:
        client.close()
        cluster.close()
