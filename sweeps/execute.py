"""Run a sweep's tasks on any executor of :mod:`preshape.executors`, writing each task's rows
as it finishes (in the plan's order: :func:`preshape.executors.stream`).

The task function is pluggable: any importable ``fn(context, task) -> pyarrow.Table`` whose
rows conform to :data:`~preshape.sweeps.results.RESULTS` (the closed- and open-loop runners, or
a toy function in the tests). ``context`` is shipped to every Dask worker once (``scatter``,
not once per task). A task that raises, or whose worker dies, is recorded as failed rows
carrying the error (the one rule of :mod:`preshape.executors`), so one bad point never stops
the others.

Results do not depend on the executor, the number of workers or the completion order: rows are
keyed by (point hash, trial) and each trial's randomness by its trial index.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
from tqdm import tqdm

from preshape.executors import SEQUENTIAL, Outcome, executor_options, open_executor, stream
from preshape.sweeps.errors import SweepError
from preshape.sweeps.results import failed_rows, write_task_result
from preshape.sweeps.tasks import Task

__all__ = ["ExecSummary", "TaskFn", "execute"]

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
        workers: number of parallel workers used (0 when sequential).
        startup_s: of ``elapsed_s``, the time to start (or connect to) the pool or cluster and
            ship the context, before the first task was submitted.
        worker_cpu_s: CPU seconds the Dask workers spent after start-up (NaN where not
            measured: sequential, local processes); compared with ``workers × (elapsed_s −
            startup_s)`` it shows how much of the machine the workers actually got.
    """

    tasks: int
    trials_ok: int
    trials_failed: int
    interrupted: bool
    elapsed_s: float
    workers: int
    startup_s: float = 0.0
    worker_cpu_s: float = float("nan")

    @property
    def worker_utilisation(self) -> float:
        """Share of the workers' wall time they spent on a CPU (NaN where not measured)."""
        wall = self.workers * (self.elapsed_s - self.startup_s)
        return self.worker_cpu_s / wall if self.workers and wall > 0 else float("nan")

    def summary(self, name: str) -> str:
        """One line for the terminal."""
        rate = (self.trials_ok + self.trials_failed) / self.elapsed_s if self.elapsed_s else 0.0
        busy = self.worker_utilisation
        where = f"{self.workers} worker(s)" if self.workers else "one process"
        where += f", {100 * busy:.0f}% busy" if math.isfinite(busy) else ""
        stop = ", interrupted (re-run to resume)" if self.interrupted else ""
        return (
            f"sweep {name}: {self.tasks} task(s), {self.trials_ok} ok, {self.trials_failed} "
            f"failed in {self.elapsed_s:.1f} s ({rate:.1f} trials/s, {where}){stop}"
        )


def _record(out: Path, task: Task, table: pa.Table, kind: str, seed: int) -> tuple[int, int]:
    try:
        write_task_result(out, task.point.hash, task.trials, table)
    except SweepError as exc:
        table = failed_rows(task.point.hash, task.trials, kind=kind, seed=seed, error=str(exc))
        write_task_result(out, task.point.hash, task.trials, table)
    status = table.column("status").to_pylist()
    ok = sum(s == "ok" for s in status)
    return ok, len(status) - ok


def _table(outcome: Outcome[Task, pa.Table], kind: str, seed: int) -> pa.Table:
    """A task's rows: its function's, or failed rows carrying the error."""
    if outcome.ok and outcome.value is not None:
        return outcome.value
    task = outcome.item
    error = f"worker lost: {outcome.error}" if outcome.lost else str(outcome.error)
    return failed_rows(task.point.hash, task.trials, kind=kind, seed=seed, error=error)


def _task_name(task: Task) -> str:
    return str(task.key)


def execute(
    tasks: Sequence[Task],
    fn: TaskFn,
    context: Mapping[str, Any],
    out: str | Path,
    *,
    executor: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    stop_after: int | None = None,
    progress: bool = True,
    name: str = "sweep",
    default: str = SEQUENTIAL,
) -> ExecSummary:
    """Run ``tasks`` and write each one's rows under ``out/results`` as soon as it finishes.

    Args:
        tasks: the plan (see :func:`~preshape.sweeps.tasks.plan_tasks`).
        fn: the task function, importable by the workers (module-level).
        context: what every task needs besides its own point and trials; JSON-like values.
        out: the sweep's output directory.
        executor: one of :data:`preshape.executors.EXECUTORS` (default: ``dask`` with a
            ``scheduler``, else ``default``).
        workers: worker processes (default: one per CPU, no more than the tasks); ignored
            with ``scheduler``.
        scheduler: address of an existing Dask scheduler (``tcp://HOST:PORT``).
        stop_after: stop after this many tasks have been written (a deliberate interruption,
            for tests and for splitting a long sweep over sessions).
        progress: show a progress bar (trials).
        name: the sweep's name, for the bar and the summary.
        default: the executor when none is named.

    Raises:
        SweepError: unknown executor, ``workers`` < 1 or above
            :func:`preshape.dask_client.max_workers`, or the pool or Dask cluster could not
            be started or reached (names the scheduler's address).
    """
    options = executor_options(executor, workers, scheduler, error=SweepError, default=default)
    out = Path(out)
    kind = str(context.get("kind", ""))
    seed = int(context.get("seed", 0))
    todo = list(tasks) if stop_after is None else list(tasks[: max(0, stop_after)])
    start = time.perf_counter()
    written = ok = failed = 0
    n_workers = 0
    startup_s = 0.0
    cpu_s = float("nan")
    interrupted = len(todo) < len(tasks)
    bar = tqdm(
        total=sum(len(t.trials) for t in todo),
        unit="trial",
        desc=f"sweep {name}",
        disable=not progress,
        leave=False,
    )
    try:
        if todo:
            with open_executor(options, error=SweepError, tasks=len(todo)) as pool:
                n_workers = pool.slots if options.parallel else 0
                ctx = pool.share(dict(context))
                cpu0 = pool.worker_cpu_s()
                startup_s = time.perf_counter() - start
                for outcome in stream(pool, fn, todo, shared=(ctx,), name=_task_name):
                    a, b = _record(out, outcome.item, _table(outcome, kind, seed), kind, seed)
                    written, ok, failed = written + 1, ok + a, failed + b
                    bar.update(len(outcome.item.trials))
                cpu1 = pool.worker_cpu_s()
                if cpu0 is not None and cpu1 is not None:
                    cpu_s = cpu1 - cpu0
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
