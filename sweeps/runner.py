"""Run a sweep end to end: prepare its source, expand its points, resume, execute.

The source of a closed-loop sweep is a study (its scene, protocol counts and the HMM fitted on
its training trials, or a given model file); of an open-loop sweep, ingested tables and a model.
Preparation happens once, in the client; the workers get only a small JSON-like context (the
model as JSON text, paths, counts), never data arrays.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from preshape.executors import DASK
from preshape.sweeps.closed_loop import prepare_closed_loop, run_closed_loop_task
from preshape.sweeps.execute import ExecSummary, TaskFn, execute
from preshape.sweeps.open_loop import prepare_open_loop, run_open_loop_task
from preshape.sweeps.points import Point, expand_points
from preshape.sweeps.results import done_keys, drop_failed, write_manifest
from preshape.sweeps.spec import PAPER_SETTING, SweepSpec
from preshape.sweeps.tasks import plan_tasks

__all__ = ["SweepPlan", "prepare", "run_sweep"]


@dataclass(frozen=True)
class SweepPlan:
    """A prepared sweep.

    Attributes:
        spec: the sweep file.
        base: what the points' hashes include besides their parameters.
        points: the points, in expansion order.
        trials_per_point: trials every point runs (the same trial indices everywhere).
        context: what every task receives (JSON-like).
        task_fn: the per-task function (closed or open loop).
        order: the order trials are batched in (results do not depend on it).
    """

    spec: SweepSpec
    base: Mapping[str, Any]
    points: list[Point]
    trials_per_point: int
    context: Mapping[str, Any]
    task_fn: TaskFn
    order: tuple[int, ...] | None = None

    def manifest(self) -> dict[str, Any]:
        """The content of ``sweep.json``."""
        return {
            **self.spec.to_dict(),
            "base": dict(self.base),
            "trials_per_point": self.trials_per_point,
            "paper_setting": {k: v for k, v in PAPER_SETTING.items() if k != "filter_threshold"},
        }


def prepare(
    spec: SweepSpec,
    *,
    out: str | Path | None = None,
    log: Callable[[str], None] | None = None,
) -> SweepPlan:
    """Prepare a sweep's source and points (closed loop may fit the study's HMM here).

    Args:
        spec: the sweep file.
        out: the sweep's output directory (closed loop caches the study's fitted HMM there).
        log: where to say what takes a while.

    Raises:
        SweepError: the source (study, tables, model) cannot be prepared; names the file and
            what is missing or invalid.
    """
    if spec.kind == "closed-loop":
        base, context, n, order = prepare_closed_loop(spec, out=out, log=log)
        fn: TaskFn = run_closed_loop_task
    else:
        base, context, n, order = prepare_open_loop(spec)
        fn = run_open_loop_task
    return SweepPlan(spec, base, expand_points(spec, base), n, context, fn, tuple(order))


def run_sweep(
    plan: SweepPlan,
    out: str | Path,
    *,
    executor: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    stop_after: int | None = None,
    retry_failed: bool = False,
    progress: bool = True,
) -> ExecSummary:
    """Run (or resume) a prepared sweep into ``out``; finished trials are skipped.

    Args:
        plan: from :func:`prepare`.
        out: the sweep's output directory.
        executor: one of :data:`preshape.executors.EXECUTORS` (default: ``dask``).
        workers: worker processes (default: one per CPU).
        scheduler: an existing Dask scheduler's address instead of a local cluster.
        stop_after: stop after this many tasks (resumable).
        retry_failed: redo the tasks that recorded a failed trial.
        progress: show the progress bar.
    """
    write_manifest(out, plan.manifest(), [p.to_dict() for p in plan.points])
    if retry_failed:
        drop_failed(out)
    tasks = plan_tasks(
        plan.points, plan.trials_per_point, done_keys(out), plan.spec.batch_size, plan.order
    )
    return execute(
        tasks,
        plan.task_fn,
        plan.context,
        out,
        executor=executor,
        default=DASK,
        workers=workers,
        scheduler=scheduler,
        stop_after=stop_after,
        progress=progress,
        name=plan.spec.name,
    )
