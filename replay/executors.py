"""Run many trials: sequentially, on local processes, or on Dask (DESIGN §6).

Trials are cut into chunks (default 32) that advance in lockstep inside one task; results come
back in input order whatever the executor and worker count, and are bit-identical across them,
because each trial's numbers do not depend on the batch it ran in (see ``replay.engine``).
A chunk that raises is retried trial by trial, so a bad trial is recorded as ``failed`` with
its error while the others finish.

Everything sent to a worker is picklable by construction: the engine travels as an
:class:`EngineFactory` (the HMM as its canonical JSON, the configurations and config as plain
dicts), and closed-loop operators are built inside the task by ``operator_factory(trials)``.
"""

from __future__ import annotations

import itertools
import multiprocessing
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from preshape.dask_client import bounded_workers, dask_client, error_text
from preshape.replay.errors import ReplayError
from preshape.replay.types import (
    BatchOperator,
    ClosedLoopTrial,
    EngineConfig,
    OpenLoopTrial,
    TrialResult,
)

if TYPE_CHECKING:
    from preshape.model import GaussianHMM, GraspConfigurations
    from preshape.replay.engine import Engine

__all__ = [
    "EXECUTORS",
    "EngineFactory",
    "ProcessPool",
    "iter_trial_batches",
    "iter_trials",
    "run_chunk",
    "run_trials",
]

EXECUTORS = ("sequential", "processes", "dask")

Trial = OpenLoopTrial | ClosedLoopTrial
OperatorFactory = Callable[[list[ClosedLoopTrial]], BatchOperator]
#: applied to each result where it was computed (``iter_trials(finish=...)``)
Finish = Callable[[TrialResult], TrialResult]


@dataclass(frozen=True)
class EngineFactory:
    """A picklable recipe for an :class:`~replay.engine.Engine` (what workers receive).

    Attributes:
        hmm_json: the model's canonical JSON (``GaussianHMM.to_json()``), or None for no
            recognition.
        configurations: ``GraspConfigurations.to_dict()``.
        config: ``EngineConfig.to_dict()``.
    """

    hmm_json: str | None
    configurations: dict[str, Any]
    config: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_parts(
        cls,
        hmm: GaussianHMM | None,
        configurations: GraspConfigurations,
        config: EngineConfig | None = None,
    ) -> EngineFactory:
        """The factory of ``Engine(hmm, configurations, config)``."""
        return cls(
            None if hmm is None else hmm.to_json(),
            configurations.to_dict(),
            (config or EngineConfig()).to_dict(),
        )

    def __call__(self) -> Engine:
        """Build the engine (the model re-read from JSON, as every worker does)."""
        from preshape.model import GaussianHMM, GraspConfigurations
        from preshape.replay.engine import Engine

        hmm = None if self.hmm_json is None else GaussianHMM.from_json(self.hmm_json)
        return Engine(
            hmm,
            GraspConfigurations.from_dict(self.configurations),
            EngineConfig.from_dict(self.config),
        )


def _run_batch(
    engine: Engine,
    trials: list[Trial],
    replay_mode: str,
    operator_factory: OperatorFactory | None,
) -> list[TrialResult]:
    if isinstance(trials[0], ClosedLoopTrial):
        if operator_factory is None:
            raise ReplayError("closed-loop trials need an operator_factory")
        closed = [t for t in trials if isinstance(t, ClosedLoopTrial)]
        return engine.run_closed_loop(closed, operator_factory(closed))
    opened = [t for t in trials if isinstance(t, OpenLoopTrial)]
    return engine.run_open_loop(opened, replay_mode)


def run_chunk(
    engine_factory: Callable[[], Engine],
    trials: list[Trial],
    replay_mode: str = "fidelity",
    operator_factory: OperatorFactory | None = None,
    finish: Finish | None = None,
) -> list[TrialResult]:
    """Run one chunk in lockstep; on an error, retry each trial alone to isolate it.

    Args:
        engine_factory: builds the engine (called once per chunk, in the worker).
        trials: the chunk, all open-loop or all closed-loop.
        replay_mode: open loop: ``"fidelity"`` or ``"counterfactual"``.
        operator_factory: closed loop: builds the operator for a list of trials.
        finish: called on every result, in trial order, in the process that ran the chunk
            (see :func:`iter_trials`); its return values are the chunk's results.

    Returns:
        One result per trial, in order; a trial that fails alone is ``status="failed"``.
    """
    results = _run_chunk(engine_factory, trials, replay_mode, operator_factory)
    return results if finish is None else [finish(r) for r in results]


def _run_chunk(
    engine_factory: Callable[[], Engine],
    trials: list[Trial],
    replay_mode: str,
    operator_factory: OperatorFactory | None,
) -> list[TrialResult]:
    mode = "closed-loop" if isinstance(trials[0], ClosedLoopTrial) else replay_mode
    try:
        engine = engine_factory()
    except Exception as exc:  # every trial of the chunk fails the same way
        return [TrialResult.failed(t.trial_id, mode, error_text(exc), t.seed) for t in trials]
    try:
        return _run_batch(engine, trials, replay_mode, operator_factory)
    except Exception as exc:
        if len(trials) == 1:
            return [TrialResult.failed(trials[0].trial_id, mode, error_text(exc), trials[0].seed)]
    # isolate the failing trial(s): alone, each gives the numbers it would give in the batch
    results = []
    for t in trials:
        try:
            results.extend(_run_batch(engine, [t], replay_mode, operator_factory))
        except Exception as exc:  # recorded, the run goes on
            results.append(TrialResult.failed(t.trial_id, mode, error_text(exc), t.seed))
    return results


def _chunks(trials: Sequence[Trial], chunk_size: int) -> list[list[Trial]]:
    return [list(trials[i : i + chunk_size]) for i in range(0, len(trials), chunk_size)]


class _Checked:
    """The trials of every batch checked as a batch is drawn (:func:`_check`), and across
    batches: one kind of trial, and no trial id twice."""

    def __init__(
        self, executor: str, chunk_size: int, replay_mode: str, operator_factory: Any
    ) -> None:
        self.args = (executor, chunk_size, replay_mode, operator_factory)
        self.kind: type | None = None
        self.seen: set[str] = set()

    def chunks(self, batches: Iterable[Sequence[Trial]]) -> Iterator[list[Trial]]:
        """The chunks of every batch, in order (a batch's last chunk may be short)."""
        for batch in batches:
            _check(batch, *self.args)
            for t in batch:
                if self.kind is None:
                    self.kind = type(t)
                elif type(t) is not self.kind:
                    raise ReplayError("trials: a run is either all open-loop or all closed-loop")
                if t.trial_id in self.seen:
                    raise ReplayError(f"trials: duplicate trial ids {[t.trial_id]}")
                self.seen.add(t.trial_id)
            yield from _chunks(batch, int(self.args[1]))


def _check(
    trials: Sequence[Trial],
    executor: str,
    chunk_size: int,
    replay_mode: str,
    operator_factory: OperatorFactory | None,
) -> None:
    if executor not in EXECUTORS:
        raise ReplayError(f"executor: expected one of {EXECUTORS}, got {executor!r}")
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ReplayError(f"chunk_size: expected an integer ≥ 1, got {chunk_size!r}")
    kinds = {type(t) for t in trials}
    if kinds - {OpenLoopTrial, ClosedLoopTrial}:
        raise ReplayError(f"trials: expected OpenLoopTrial or ClosedLoopTrial, got {kinds}")
    if len(kinds) > 1:
        raise ReplayError("trials: a run is either all open-loop or all closed-loop")
    if kinds == {ClosedLoopTrial} and operator_factory is None:
        raise ReplayError("closed-loop trials need an operator_factory")
    if kinds == {OpenLoopTrial} and replay_mode not in ("fidelity", "counterfactual"):
        raise ReplayError(
            f"replay_mode: open loop is 'fidelity' or 'counterfactual', got {replay_mode!r}"
        )
    ids = [t.trial_id for t in trials]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise ReplayError(f"trials: duplicate trial ids {dup[:5]}")


def iter_trials(
    engine_factory: Callable[[], Engine],
    trials: Sequence[Trial],
    *,
    executor: str = "sequential",
    workers: int | None = None,
    scheduler: str | None = None,
    chunk_size: int = 32,
    operator_factory: OperatorFactory | None = None,
    replay_mode: str = "fidelity",
    progress: Callable[[int], None] | None = None,
    finish: Finish | None = None,
    pool: ProcessPool | None = None,
) -> Iterator[TrialResult]:
    """Run trials and yield their results in input order, as soon as each is ready in order.

    Args:
        engine_factory: a picklable zero-argument callable returning the engine (e.g. an
            :class:`EngineFactory`).
        trials: all open-loop or all closed-loop trials.
        executor: ``"sequential"``, ``"processes"`` (a local process pool, forkserver start)
            or ``"dask"`` (a ``LocalCluster`` of ``workers`` single-threaded processes, or the
            cluster at ``scheduler``).
        workers: number of worker processes (default: the CPU count).
        scheduler: Dask scheduler address (``tcp://host:8786``); implies ``executor="dask"``.
        chunk_size: trials per task (advanced in lockstep).
        operator_factory: closed loop: ``operator_factory(chunk_trials) -> BatchOperator``,
            picklable for the parallel executors.
        replay_mode: open loop: ``"fidelity"`` or ``"counterfactual"``.
        progress: called with the number of trials each finished chunk adds.
        finish: ``finish(result) -> result``, called on every result in the process that
            ran it (a worker's, with the parallel executors) before it is returned: e.g. to
            write a trial's log there and return the result without its frames, so that they
            never cross a process boundary. Picklable for the parallel executors; it must not
            depend on which process calls it, or the outputs would depend on the executor.
        pool: with ``executor="processes"``, a :class:`ProcessPool` to run on (kept up
            after the run; ``workers`` is then its size) instead of a pool made for this
            run alone. Ignored by the other executors.

    Yields:
        One :class:`TrialResult` per trial (``finish``'s, when given), in input order.

    Raises:
        ReplayError: invalid arguments, or the executor itself failed (pool or cluster).
    """
    yield from iter_trial_batches(
        engine_factory,
        [trials],
        executor=executor,
        workers=workers,
        scheduler=scheduler,
        chunk_size=chunk_size,
        operator_factory=operator_factory,
        replay_mode=replay_mode,
        progress=progress,
        finish=finish,
        pool=pool,
    )


def iter_trial_batches(
    engine_factory: Callable[[], Engine],
    batches: Iterable[Sequence[Trial]],
    *,
    executor: str = "sequential",
    workers: int | None = None,
    scheduler: str | None = None,
    chunk_size: int = 32,
    operator_factory: OperatorFactory | None = None,
    replay_mode: str = "fidelity",
    progress: Callable[[int], None] | None = None,
    finish: Finish | None = None,
    pool: ProcessPool | None = None,
) -> Iterator[TrialResult]:
    """:func:`iter_trials` over trials that come in batches, drawn only as the run needs them.

    ``batches`` may be a generator that loads each batch from disk: a batch is drawn when its
    first chunk is about to be submitted, so the trials in memory are a batch and the chunks
    in flight, whatever the study's size; the pool or cluster stays up for the whole run. Each
    batch is cut into chunks of ``chunk_size`` on its own (the results do not depend on the
    chunks). Arguments and errors as :func:`iter_trials`.
    """
    if scheduler is not None:
        executor = "dask"
    checked = _Checked(executor, chunk_size, replay_mode, operator_factory)
    chunks = checked.chunks(batches)
    # 0 is refused, not read as "the default" (None); so is more than the machine runs
    n_workers = bounded_workers(workers, error=ReplayError, below_one="≥ 1")
    args = (replay_mode, operator_factory, finish)
    if executor == "sequential":
        for chunk in chunks:
            results = run_chunk(engine_factory, chunk, *args)
            if progress is not None:
                progress(len(results))
            yield from results
        return
    # a pool or cluster no larger than the work: the first chunks tell whether it is smaller
    first = list(itertools.islice(chunks, n_workers))
    if not first:
        return
    todo = itertools.chain(first, chunks)
    if executor == "processes":
        size = min(n_workers, len(first))
        yield from _iter_processes(engine_factory, todo, args, size, progress, pool)
        return
    size = min(n_workers, len(first))
    yield from _iter_dask(engine_factory, todo, args, size, scheduler, progress)


def _iter_in_order(
    submit: Callable[[list[Trial]], Any],
    result: Callable[[Any], list[TrialResult]],
    chunks: Iterable[list[Trial]],
    in_flight: int,
    progress: Callable[[int], None] | None,
) -> Iterator[TrialResult]:
    """Keep ``in_flight`` chunks submitted; yield results in chunk order."""
    pending: deque[Any] = deque()
    todo = iter(chunks)
    for chunk in todo:
        pending.append(submit(chunk))
        if len(pending) >= in_flight:
            break
    while pending:
        results = result(pending.popleft())
        nxt = next(todo, None)
        if nxt is not None:
            pending.append(submit(nxt))
        if progress is not None:
            progress(len(results))
        yield from results


class ProcessPool:
    """The processes executor's pool of local worker processes (forkserver start), to keep up
    across several runs: a study's phases, each a run of :func:`iter_trials`, then share
    one pool instead of starting (and importing the pipeline in) new workers for each.

    Workers start as the first tasks are submitted, at most ``workers`` of them. Results do
    not depend on the pool: a task carries its engine, trials and operator.

    Use as a context manager (the workers stop on exit), and pass it as ``pool=`` to
    :func:`iter_trials` with ``executor="processes"``.

    Args:
        workers: the most worker processes (≥ 1 and at most
            :func:`preshape.dask_client.max_workers`; default: the CPU count).

    Raises:
        ReplayError: a worker count out of range, or the pool could not be made.
    """

    def __init__(self, workers: int | None = None) -> None:
        self.workers = bounded_workers(workers, error=ReplayError, below_one="≥ 1")
        method = (
            "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
        )
        try:
            self.pool = ProcessPoolExecutor(
                max_workers=self.workers, mp_context=multiprocessing.get_context(method)
            )
        except (OSError, ValueError) as exc:
            raise ReplayError(f"processes executor: could not start the pool ({exc})") from exc

    def __enter__(self) -> ProcessPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


def _iter_processes(
    engine_factory: Callable[[], Engine],
    chunks: Iterable[list[Trial]],
    args: tuple[str, OperatorFactory | None, Finish | None],
    n_workers: int,
    progress: Callable[[int], None] | None,
    shared: ProcessPool | None = None,
) -> Iterator[TrialResult]:
    """The results of ``chunks`` run on ``shared``, or on a pool of ``n_workers`` made (and
    stopped) here."""

    def get(fut: Future[list[TrialResult]]) -> list[TrialResult]:
        try:
            return fut.result()
        except Exception as exc:
            raise ReplayError(f"processes executor: a worker failed ({error_text(exc)})") from exc

    def run(pool: ProcessPool) -> Iterator[TrialResult]:
        yield from _iter_in_order(
            lambda c: pool.pool.submit(run_chunk, engine_factory, c, *args),
            get,
            chunks,
            2 * pool.workers,
            progress,
        )

    if shared is not None:
        yield from run(shared)
        return
    with ProcessPool(n_workers) as pool:
        yield from run(pool)


def _iter_dask(
    engine_factory: Callable[[], Engine],
    chunks: Iterable[list[Trial]],
    args: tuple[str, OperatorFactory | None, Finish | None],
    n_workers: int,
    scheduler: str | None,
    progress: Callable[[int], None] | None,
) -> Iterator[TrialResult]:
    def get(fut: Any) -> list[TrialResult]:
        try:
            return fut.result()
        except Exception as exc:
            raise ReplayError(f"dask executor: a task failed ({error_text(exc)})") from exc

    with dask_client(n_workers, scheduler, error=ReplayError) as client:
        n_slots = sum(client.nthreads().values()) or n_workers
        yield from _iter_in_order(
            lambda c: client.submit(run_chunk, engine_factory, c, *args, pure=False),
            get,
            chunks,
            2 * n_slots,
            progress,
        )


def run_trials(
    engine_factory: Callable[[], Engine],
    trials: Sequence[Trial],
    *,
    executor: str = "sequential",
    workers: int | None = None,
    scheduler: str | None = None,
    chunk_size: int = 32,
    operator_factory: OperatorFactory | None = None,
    replay_mode: str = "fidelity",
    progress: Callable[[int], None] | None = None,
    pool: ProcessPool | None = None,
) -> list[TrialResult]:
    """All results of :func:`iter_trials` as a list, in input order."""
    return list(
        iter_trials(
            engine_factory,
            trials,
            executor=executor,
            workers=workers,
            scheduler=scheduler,
            chunk_size=chunk_size,
            operator_factory=operator_factory,
            replay_mode=replay_mode,
            progress=progress,
            pool=pool,
        )
    )
