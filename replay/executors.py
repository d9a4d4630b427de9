"""Run many trials on any executor of :mod:`preshape.executors` (DESIGN §6).

Trials are cut into chunks (default 32) that advance in lockstep inside one task
(:func:`run_chunk`), streamed in order by :func:`preshape.executors.stream`; results come back
in input order whatever the executor and worker count, and are bit-identical across them,
because each trial's numbers do not depend on the batch it ran in (see ``replay.engine``).
A chunk that raises is retried trial by trial, so a bad trial is recorded as ``failed`` with
its error while the others finish; a chunk whose worker was lost is recorded as ``failed`` for
each of its trials, with the executor's error (the one rule of :mod:`preshape.executors`).

Everything sent to a worker is picklable by construction: the engine travels as an
:class:`EngineFactory` (the HMM as its canonical JSON, the configurations and config as plain
dicts), and closed-loop operators are built inside the task by ``operator_factory(trials)``.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from preshape.dask_client import bounded_workers, error_text
from preshape.executors import AnyExecutor, Outcome, executor_options, open_executor, stream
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
    "EngineFactory",
    "iter_trial_batches",
    "iter_trials",
    "run_chunk",
    "run_trials",
]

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

    def __init__(self, chunk_size: int, replay_mode: str, operator_factory: Any) -> None:
        self.args = (chunk_size, replay_mode, operator_factory)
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
            yield from _chunks(batch, int(self.args[0]))


def _check(
    trials: Sequence[Trial],
    chunk_size: int,
    replay_mode: str,
    operator_factory: OperatorFactory | None,
) -> None:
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
    executor: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    chunk_size: int = 32,
    operator_factory: OperatorFactory | None = None,
    replay_mode: str = "fidelity",
    progress: Callable[[int], None] | None = None,
    finish: Finish | None = None,
    pool: AnyExecutor | None = None,
) -> Iterator[TrialResult]:
    """Run trials and yield their results in input order, as soon as each is ready in order.

    Args:
        engine_factory: a picklable zero-argument callable returning the engine (e.g. an
            :class:`EngineFactory`).
        trials: all open-loop or all closed-loop trials.
        executor: one of :data:`preshape.executors.EXECUTORS` (default: ``dask`` with a
            ``scheduler``, else ``sequential``).
        workers: number of worker processes (default: the CPU count).
        scheduler: Dask scheduler address (``tcp://host:8786``).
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
            A trial whose worker was lost comes back failed, without ``finish``.
        pool: an executor of :func:`preshape.executors.open_executor` to run on, kept up
            after the run (a study's phases share one), instead of one made for this run
            alone from ``executor``, ``workers`` and ``scheduler`` (then only checked).

    Yields:
        One :class:`TrialResult` per trial (``finish``'s, when given), in input order.

    Raises:
        ReplayError: invalid arguments, or the executor could not start (pool or cluster).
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
    executor: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    chunk_size: int = 32,
    operator_factory: OperatorFactory | None = None,
    replay_mode: str = "fidelity",
    progress: Callable[[int], None] | None = None,
    finish: Finish | None = None,
    pool: AnyExecutor | None = None,
) -> Iterator[TrialResult]:
    """:func:`iter_trials` over trials that come in batches, drawn only as the run needs them.

    ``batches`` may be a generator that loads each batch from disk: a batch is drawn when its
    first chunk is about to be submitted, so the trials in memory are a batch and the chunks
    in flight, whatever the study's size; the pool or cluster stays up for the whole run. Each
    batch is cut into chunks of ``chunk_size`` on its own (the results do not depend on the
    chunks). Arguments and errors as :func:`iter_trials`.
    """
    options = executor_options(executor, workers, scheduler, error=ReplayError)
    chunks = _Checked(chunk_size, replay_mode, operator_factory).chunks(batches)
    task = functools.partial(
        run_chunk, engine_factory, replay_mode=replay_mode,
        operator_factory=operator_factory, finish=finish,
    )  # fmt: skip
    with contextlib.ExitStack() as stack:
        if pool is None:
            tasks = None
            if options.parallel:
                # a pool or cluster no larger than the work: the first chunks tell whether the
                # work is smaller (0 workers is refused, not read as "the default")
                n = bounded_workers(workers, error=ReplayError, below_one="≥ 1")
                first = list(itertools.islice(chunks, n))
                if not first:
                    return
                tasks = len(first) if len(first) < n else None
                chunks = itertools.chain(first, chunks)
            pool = stack.enter_context(open_executor(options, error=ReplayError, tasks=tasks))
        for outcome in stream(pool, task, chunks, name=_chunk_name):
            results = _results(outcome, replay_mode)
            if progress is not None:
                progress(len(results))
            yield from results


def _chunk_name(chunk: list[Trial]) -> str:
    return f"trials {chunk[0].trial_id}..{chunk[-1].trial_id}"


def _results(
    outcome: Outcome[list[Trial], list[TrialResult]], replay_mode: str
) -> list[TrialResult]:
    """A chunk's results; each of its trials ``failed`` with the error when its task failed."""
    if outcome.ok and outcome.value is not None:
        return outcome.value
    chunk = outcome.item
    mode = "closed-loop" if isinstance(chunk[0], ClosedLoopTrial) else replay_mode
    error = f"worker lost: {outcome.error}" if outcome.lost else str(outcome.error)
    return [TrialResult.failed(t.trial_id, mode, error, t.seed) for t in chunk]


def run_trials(
    engine_factory: Callable[[], Engine],
    trials: Sequence[Trial],
    *,
    executor: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    chunk_size: int = 32,
    operator_factory: OperatorFactory | None = None,
    replay_mode: str = "fidelity",
    progress: Callable[[int], None] | None = None,
    pool: AnyExecutor | None = None,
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
