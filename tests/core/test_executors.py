"""The one executor layer (preshape.executors): the options' one rule, in-order streaming in a
bounded window, the one rule for a failed item on every executor, pinned worker threads.

The stages' own outputs across executors (the same bits) are tested where they live:
tests/replay/test_executors.py, tests/ingest/test_parallel.py, tests/sweeps/test_execute.py,
tests/datasets/test_synth.py and test_synth_dask.py.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from preshape.dask_client import PINNED_ENV
from preshape.executors import (
    DASK,
    EXECUTORS,
    PROCESSES,
    SEQUENTIAL,
    ExecutorOptions,
    Outcome,
    ProcessesExecutor,
    SequentialExecutor,
    executor_options,
    open_executor,
    pin_threads,
    stream,
)


class CallerError(Exception):
    """Stands for a stage's own error type (IngestError, ReplayError, SweepError)."""


@pytest.fixture(scope="module")
def processes() -> Iterator[ProcessesExecutor]:
    """Two local workers shared by the file's processes-executor tests."""
    with open_executor(ExecutorOptions(PROCESSES, 2), error=CallerError) as pool:
        assert isinstance(pool, ProcessesExecutor)
        yield pool


# ---- tasks (module level: the workers import them) -------------------------------------------


def square_unless_three(item: int) -> int:
    """A task whose item 3 raises."""
    if item == 3:
        raise ValueError(f"bad item {item}")
    return item * item


def sleep_then_return(item: tuple[int, float]) -> int:
    """A task that takes ``item[1]`` seconds and returns ``item[0]``."""
    time.sleep(item[1])
    return item[0]


def exit_on_two(item: int) -> int:
    """A task whose item 2 kills its worker process (a crash, not an exception)."""
    if item == 2:
        os._exit(3)
    time.sleep(0.05)
    return item


def offset(base: int, item: int) -> int:
    """A task with a shared leading argument."""
    return base + item


def worker_threads(_item: int) -> dict[str, Any]:
    """What the worker's environment and loaded thread pools say, after importing numpy."""
    import numpy as np

    np.dot(np.ones((64, 64)), np.ones((64, 64)))  # BLAS loaded and used
    report: dict[str, Any] = {"env": {k: os.environ.get(k) for k in PINNED_ENV}, "pools": None}
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return report
    report["pools"] = [(p["user_api"], p["num_threads"]) for p in threadpool_info()]
    return report


def _name(item: int) -> str:
    return f"item-{item}"


# ---- the options ------------------------------------------------------------------------------


def test_a_bad_executor_name_is_refused_naming_the_allowed_ones() -> None:
    allowed = r"\['sequential', 'processes', 'dask'\]"
    with pytest.raises(
        CallerError, match=rf"^--executor: expected one of {allowed}, got 'threads'"
    ):
        executor_options("threads", error=CallerError, prefix="--")
    with (
        pytest.raises(CallerError, match=rf"executor: expected one of {allowed}, got 'fork'"),
        open_executor(ExecutorOptions("fork"), error=CallerError),
    ):
        pytest.fail("an executor was made for an unknown name")
    assert EXECUTORS == (SEQUENTIAL, PROCESSES, DASK)


def test_the_options_follow_one_rule() -> None:
    assert executor_options(None, error=CallerError) == ExecutorOptions(SEQUENTIAL)
    assert executor_options(None, error=CallerError, default=DASK).name == DASK
    # a scheduler means Dask, and another executor named beside it is refused (it would be
    # ignored)
    got = executor_options(None, 3, "tcp://127.0.0.1:1", error=CallerError)
    assert got == ExecutorOptions(DASK, 3, "tcp://127.0.0.1:1")
    with pytest.raises(CallerError, match=r"^scheduler needs executor dask"):
        executor_options(PROCESSES, None, "tcp://127.0.0.1:1", error=CallerError)
    with pytest.raises(CallerError, match=r"^--workers: expected ≥ 1, got 0"):
        executor_options(SEQUENTIAL, 0, error=CallerError, prefix="--")
    assert not ExecutorOptions(SEQUENTIAL).parallel
    assert ExecutorOptions(PROCESSES).local_processes
    assert ExecutorOptions(DASK).parallel
    assert not ExecutorOptions(DASK).local_processes


def test_the_sequential_executor_runs_each_task_in_the_callers_thread() -> None:
    with open_executor(ExecutorOptions(SEQUENTIAL), error=CallerError) as ex:
        assert isinstance(ex, SequentialExecutor)
        done = ex.submit(threading.get_ident)
        assert done.done()
        assert done.result() == threading.get_ident()
        failed = ex.submit(square_unless_three, 3)
        assert isinstance(failed.exception(), ValueError)
    with pytest.raises(RuntimeError, match="after shutdown"):
        ex.submit(threading.get_ident)


# ---- the one rule for a failed item, on every executor ---------------------------------------


def _check_failure_rule(outcomes: list[Outcome[int, int]]) -> None:
    assert [o.item for o in outcomes] == list(range(6))
    assert [o.value for o in outcomes] == [0, 1, 4, None, 16, 25]
    bad = outcomes[3]
    assert (bad.ok, bad.lost, bad.name) == (False, False, "item-3")
    assert str(bad.error).startswith("ValueError: bad item 3 (at ")
    assert bad.failure().startswith("item-3: ValueError: bad item 3")
    assert all(o.ok and o.error is None for k, o in enumerate(outcomes) if k != 3)


def test_a_failing_item_is_recorded_by_name_and_the_others_finish_sequentially() -> None:
    with open_executor(ExecutorOptions(SEQUENTIAL), error=CallerError) as ex:
        _check_failure_rule(list(stream(ex, square_unless_three, range(6), name=_name)))


def test_a_failing_item_is_recorded_by_name_and_the_others_finish_in_processes(
    processes: ProcessesExecutor,
) -> None:
    _check_failure_rule(list(stream(processes, square_unless_three, range(6), name=_name)))


def test_a_failing_item_is_recorded_by_name_and_the_others_finish_on_dask(
    dask_scheduler: str,
) -> None:
    options = executor_options(None, None, dask_scheduler, error=CallerError)
    with open_executor(options, error=CallerError) as ex:
        _check_failure_rule(list(stream(ex, square_unless_three, range(6), name=_name)))
        # shared arguments are sent once (scatter) and reach every task
        got = list(stream(ex, offset, range(4), shared=(ex.share(100),)))
        assert [o.value for o in got] == [100, 101, 102, 103]


def test_a_crashed_worker_is_an_error_for_each_item_it_held_named() -> None:
    """A worker that dies (not an exception: the process exits) loses the items in flight;
    each still yields its outcome, ``lost``, named, with the pool's error; none is skipped."""
    with open_executor(ExecutorOptions(PROCESSES, 1), error=CallerError) as pool:
        outcomes = list(stream(pool, exit_on_two, range(5), window=2, name=_name))
    assert [o.item for o in outcomes] == list(range(5))
    assert [o.value for o in outcomes[:2]] == [0, 1]
    lost = outcomes[2:]
    assert all(o.lost and not o.ok for o in lost)
    assert lost[0].failure().startswith("item-2: worker lost: BrokenProcessPool")
    assert [o.name for o in lost] == ["item-2", "item-3", "item-4"]


# ---- in-order streaming in a bounded window ---------------------------------------------------


class _Counting(Executor):
    """Passes tasks on to ``inner``, recording how many were submitted and not yet yielded."""

    def __init__(self, inner: Executor, yielded: Callable[[], int]) -> None:
        self.inner, self.yielded = inner, yielded
        self.window = getattr(inner, "window", 1)
        self.ahead: list[int] = []
        self.submitted = 0

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        self.submitted += 1
        self.ahead.append(self.submitted - self.yielded())
        return self.inner.submit(fn, *args, **kwargs)


def _check_streaming(inner: Executor, durations: list[float], window: int) -> None:
    yielded = 0
    drawn: list[int] = []
    counting = _Counting(inner, lambda: yielded)

    def items() -> Iterator[tuple[int, float]]:
        for k, d in enumerate(durations):
            drawn.append(k)
            yield k, d

    got = []
    for outcome in stream(counting, sleep_then_return, items(), window=window):
        # no item drawn further ahead than the window
        assert len(drawn) - yielded <= window
        got.append(outcome.value)
        yielded += 1
    assert got == list(range(len(durations)))  # in submission order, whatever finished first
    assert counting.submitted == len(durations)
    assert max(counting.ahead, default=0) <= window
    if len(durations) > window:  # the window is filled, not one task at a time
        assert max(counting.ahead) == window


durations = st.lists(st.sampled_from([0.0, 0.0005, 0.002, 0.005]), min_size=0, max_size=9)


@settings(max_examples=25, deadline=None)
@given(durations=durations, window=st.integers(1, 4))
def test_sequential_streams_in_order_within_the_window(durations: list[float], window: int):
    _check_streaming(SequentialExecutor(), durations, window)


@settings(
    max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(durations=durations, window=st.integers(1, 4))
def test_processes_stream_in_order_within_the_window(
    processes: ProcessesExecutor, durations: list[float], window: int
) -> None:
    _check_streaming(processes, durations, window)


def test_the_default_window_is_twice_the_slots_and_one_sequentially(
    processes: ProcessesExecutor,
) -> None:
    for ex, window in ((SequentialExecutor(), 1), (processes, 4)):
        yielded = [0]
        counting = _Counting(ex, lambda n=yielded: n[0])  # type: ignore[misc]
        for _ in stream(counting, sleep_then_return, [(k, 0.0) for k in range(8)]):
            yielded[0] += 1
        assert max(counting.ahead) == window


# ---- pinned threads ---------------------------------------------------------------------------


def test_a_processes_worker_runs_with_its_thread_pools_pinned(
    processes: ProcessesExecutor,
) -> None:
    """The worker initialiser sets the Dask workers' variables before the task imports numpy;
    where threadpoolctl is installed, every BLAS and OpenMP pool the worker loaded has one
    thread."""
    assert processes._initializer is pin_threads  # type: ignore[attr-defined]
    (outcome,) = stream(processes, worker_threads, [0])
    assert outcome.ok, outcome.error
    report = outcome.value
    assert report is not None
    assert report["env"] == PINNED_ENV
    assert {"OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"} <= set(report["env"])
    assert report["env"]["NUMBA_NUM_THREADS"] == "1"
    if report["pools"] is not None:
        assert report["pools"], "numpy's BLAS was not found by threadpoolctl"
        assert all(n == 1 for _, n in report["pools"]), report["pools"]
