"""Run a sweep's tasks sequentially or on Dask, writing each task's rows as it finishes.

The task function is pluggable: any importable ``fn(context, task) -> pyarrow.Table`` whose
rows conform to :data:`~preshape.sweeps.results.RESULTS` (the closed- and open-loop runners, or
a toy function in the tests). ``context`` is shipped to every worker once (``scatter``, not
once per task). A task that raises is recorded as failed rows carrying the error, on the worker
itself, so one bad point never stops the others; a worker that dies mid-task is recorded the
same way by the client.

Results do not depend on the executor, the number of workers or the completion order: rows are
keyed by (point hash, trial) and each trial's randomness by its trial index.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
from tqdm import tqdm

from preshape.dask_client import bounded_workers, dask_client, error_text
from preshape.sweeps.errors import SweepError
from preshape.sweeps.results import failed_rows, write_task_result
from preshape.sweeps.tasks import Task

if TYPE_CHECKING:
    from dask.distributed import Client

__all__ = ["EXECUTORS", "ExecSummary", "TaskFn", "execute", "run_guarded"]

EXECUTORS = ("sequential", "dask")

TaskFn = Callable[[Mapping[str, Any], Task], pa.Table]


@dataclass(frozen=True)
class ExecSummary:
    """What one invocation ran.

    Attributes:
        tasks: tasks whose rows were written.
        trials_ok: trials with status ``ok``.
        trials_failed: trials with status ``failed``.
        interrupted: stopped before every task was written (``stop_after`` or Ctrl-C).
        elapsed_s: wall time of the execution, including cluster start-up.
        workers: number of Dask workers used (0 when sequential).
        startup_s: of ``elapsed_s``, the time to start (or connect to) the cluster and ship
            the context, before the first task was submitted.
        worker_cpu_s: CPU seconds the Dask workers spent after start-up (0 when sequential);
            compared with ``workers × (elapsed_s − startup_s)`` it shows how much of the
            machine the workers actually got.
    """

    tasks: int
    trials_ok: int
    trials_failed: int
    interrupted: bool
    elapsed_s: float
    workers: int
    startup_s: float = 0.0
    worker_cpu_s: float = 0.0

    @property
    def worker_utilisation(self) -> float:
        """Share of the workers' wall time they spent on a CPU (NaN when sequential)."""
        wall = self.workers * (self.elapsed_s - self.startup_s)
        return self.worker_cpu_s / wall if self.workers and wall > 0 else float("nan")

    def summary(self, name: str) -> str:
        """One line for the terminal."""
        rate = (self.trials_ok + self.trials_failed) / self.elapsed_s if self.elapsed_s else 0.0
        where = (
            f"{self.workers} Dask worker(s), {100 * self.worker_utilisation:.0f}% busy"
            if self.workers
            else "sequential"
        )
        stop = ", interrupted (re-run to resume)" if self.interrupted else ""
        return (
            f"sweep {name}: {self.tasks} task(s), {self.trials_ok} ok, {self.trials_failed} "
            f"failed in {self.elapsed_s:.1f} s ({rate:.1f} trials/s, {where}){stop}"
        )


def run_guarded(fn: TaskFn, context: Mapping[str, Any], task: Task) -> pa.Table:
    """Run ``fn`` on one task; if it raises, return failed rows that carry the error.

    This runs on the worker, so the error text is all that crosses the network.
    """
    kind = str(context.get("kind", ""))
    seed = int(context.get("seed", 0))
    try:
        table = fn(context, task)
    except Exception as exc:
        return failed_rows(
            task.point.hash, task.trials, kind=kind, seed=seed, error=error_text(exc)
        )
    return table


def _worker_cpu_s(client: Client) -> float:
    """Total CPU seconds the workers' processes have used so far."""
    return float(sum(client.run(time.process_time).values()))


def _record(out: Path, task: Task, table: pa.Table, kind: str, seed: int) -> tuple[int, int]:
    try:
        write_task_result(out, task.point.hash, task.trials, table)
    except SweepError as exc:
        table = failed_rows(task.point.hash, task.trials, kind=kind, seed=seed, error=str(exc))
        write_task_result(out, task.point.hash, task.trials, table)
    status = table.column("status").to_pylist()
    ok = sum(s == "ok" for s in status)
    return ok, len(status) - ok


def execute(
    tasks: Sequence[Task],
    fn: TaskFn,
    context: Mapping[str, Any],
    out: str | Path,
    *,
    executor: str = "sequential",
    workers: int | None = None,
    scheduler: str | None = None,
    stop_after: int | None = None,
    progress: bool = True,
    name: str = "sweep",
) -> ExecSummary:
    """Run ``tasks`` and write each one's rows under ``out/results`` as soon as it finishes.

    Args:
        tasks: the plan (see :func:`~preshape.sweeps.tasks.plan_tasks`).
        fn: the task function, importable by the workers (module-level).
        context: what every task needs besides its own point and trials; JSON-like values.
        out: the sweep's output directory.
        executor: ``sequential`` (in this process) or ``dask``.
        workers: Dask ``LocalCluster`` workers (default: one per CPU); ignored with
            ``scheduler``.
        scheduler: address of an existing Dask scheduler (``tcp://HOST:PORT``).
        stop_after: stop after this many tasks have been written (a deliberate interruption,
            for tests and for splitting a long sweep over sessions).
        progress: show a progress bar (trials).
        name: the sweep's name, for the bar and the summary.

    Raises:
        SweepError: unknown executor, ``workers`` < 1 or above
            :func:`preshape.dask_client.max_workers`, or the Dask cluster could not be
            started or reached (names the scheduler's address).
    """
    if executor not in EXECUTORS:
        raise SweepError(f"executor must be one of {list(EXECUTORS)}, got {executor!r}")
    out = Path(out)
    kind = str(context.get("kind", ""))
    seed = int(context.get("seed", 0))
    limit = len(tasks) if stop_after is None else min(stop_after, len(tasks))
    total = (
        sum(len(t.trials) for t in tasks[:limit])
        if stop_after is not None
        else sum(len(t.trials) for t in tasks)
    )
    start = time.perf_counter()
    written = ok = failed = 0
    n_workers = 0
    startup_s = 0.0
    cpu_s = 0.0
    interrupted = False
    bar = tqdm(total=total, unit="trial", desc=f"sweep {name}", disable=not progress, leave=False)
    try:
        if executor == "sequential":
            for task in tasks:
                if written >= limit:
                    interrupted = True
                    break
                a, b = _record(out, task, run_guarded(fn, context, task), kind, seed)
                written, ok, failed = written + 1, ok + a, failed + b
                bar.update(len(task.trials))
        elif tasks:
            # no more local workers than tasks, and none beyond what the machine runs
            n = None if scheduler else bounded_workers(workers, len(tasks), error=SweepError)
            with dask_client(n, scheduler, error=SweepError) as client:
                # lazy, as in preshape.dask_client: only the dask executor needs the library
                from dask.distributed import as_completed

                n_workers = len(client.scheduler_info()["workers"])
                ctx = client.scatter(dict(context), broadcast=True, hash=False)
                cpu0 = _worker_cpu_s(client)
                startup_s = time.perf_counter() - start
                futures = {
                    client.submit(run_guarded, fn, ctx, task, key=task.key, pure=False): task
                    for task in tasks
                }
                for fut in as_completed(futures):
                    task = futures.pop(fut)
                    try:
                        table = fut.result()
                    except Exception as exc:
                        table = failed_rows(
                            task.point.hash,
                            task.trials,
                            kind=kind,
                            seed=seed,
                            error=f"worker lost: {error_text(exc)}",
                        )
                    a, b = _record(out, task, table, kind, seed)
                    fut.release()  # the rows are on disk: let the cluster forget them
                    written, ok, failed = written + 1, ok + a, failed + b
                    bar.update(len(task.trials))
                    if written >= limit and written < len(tasks):
                        interrupted = True
                        client.cancel(list(futures))
                        break
                cpu_s = _worker_cpu_s(client) - cpu0
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    return ExecSummary(
        tasks=written,
        trials_ok=ok,
        trials_failed=failed,
        interrupted=interrupted,
        elapsed_s=time.perf_counter() - start,
        workers=n_workers,
        startup_s=startup_s,
        worker_cpu_s=cpu_s,
    )
