"""Executors: the same bits from every executor and worker count, failures isolated."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from preshape.executors import PROCESSES, ExecutorOptions, open_executor
from preshape.replay import (
    EngineConfig,
    EngineFactory,
    ReplayError,
    iter_trial_batches,
    iter_trials,
    run_trials,
    trial_rng,
    trial_seed_sequence,
)
from tests.replay import kit


@pytest.fixture(scope="module")
def factory():
    conf = kit.configurations()
    return EngineFactory.from_parts(kit.hmm(conf), conf, EngineConfig())


@pytest.fixture(scope="module")
def trials():
    axes = [[1.0, 0.2, -0.3], [-0.5, 1.0, 0.1], [0.2, -0.3, 1.0], [0.7, 0.7, 0.0], [0, 1.0, 1.0]]
    out = [
        kit.open_loop_trial(f"S02-test-{i:03d}", 90 + 25 * i, axes[i], clutch_every=30 * (i % 2))
        for i in range(5)
    ]
    R = out[2].master_R.copy()
    R[40] = np.nan  # a broken log: this trial must fail alone
    out[2] = dataclasses.replace(out[2], master_R=R)
    return out


def _same(a, b):
    assert [r.trial_id for r in a] == [r.trial_id for r in b]
    for x, y in zip(a, b, strict=True):
        assert (x.status, x.error, x.n_frames, x.divergence) == (
            y.status,
            y.error,
            y.n_frames,
            y.divergence,
        )
        assert kit.frames_equal_bitwise(x.frames, y.frames) == []


@pytest.fixture(scope="module")
def sequential(factory, trials):
    return run_trials(factory, trials, chunk_size=2)


@pytest.fixture(scope="module")
def pool():
    """Two local workers kept up for the file's processes-executor tests, as synth keeps them
    for a study's phases (a pool made per run has its own test)."""
    with open_executor(ExecutorOptions(PROCESSES, 2), error=ReplayError) as shared:
        yield shared


def test_failing_trial_is_recorded_and_the_others_finish(sequential, factory, trials):
    assert [r.status for r in sequential] == ["ok", "ok", "failed", "ok", "ok"]
    bad = sequential[2]
    assert bad.trial_id == "S02-test-002"
    assert "ReplayError" in bad.error
    assert "master_R" in bad.error
    assert "frame 40" in bad.error
    assert bad.n_frames == 0
    assert bad.frames == {}
    # the chunk mate of the bad trial gives the numbers it gives in any other batch
    good = run_trials(factory, [trials[3]], chunk_size=1)
    _same([sequential[3]], good)
    assert sequential[3].n_frames == trials[3].n_frames


def test_chunk_size_and_order_do_not_change_results(sequential, factory, trials):
    _same(run_trials(factory, trials, chunk_size=32), sequential)
    reordered = run_trials(factory, trials[::-1], chunk_size=3)
    _same(reordered[::-1], sequential)


def test_processes_executor_gives_the_same_bits(sequential, factory, trials):
    seen = []
    res = run_trials(
        factory, trials, executor="processes", workers=2, chunk_size=2, progress=seen.append
    )
    _same(res, sequential)
    assert sum(seen) == len(trials)


@pytest.mark.parametrize("chunk_size", [1, 3])
def test_dask_executor_gives_the_same_bits(sequential, factory, trials, dask_scheduler, chunk_size):
    """On two Dask workers, whichever trials each chunk holds and whichever worker runs it."""
    res = run_trials(
        factory, trials, executor="dask", scheduler=dask_scheduler, chunk_size=chunk_size
    )
    _same(res, sequential)


@dataclasses.dataclass(frozen=True)
class _Summarise:
    """A finish hook: the result without its frames, their q_0 sum and the process it ran in."""

    def __call__(self, r):
        q0 = float(r.frames["q_0"].sum()) if r.status == "ok" else None
        return dataclasses.replace(r, frames={}, outputs={"q0_sum": q0, "pid": os.getpid()})


@pytest.mark.parametrize("executor", ["sequential", "dask"])
def test_the_finish_hook_runs_where_each_trial_ran(
    sequential, factory, trials, executor, dask_scheduler
):
    """``finish`` sees every result, in the worker that computed it, and only what it returns
    comes back: the same values from every executor. (Through a process pool it is run by
    synth's processes executor, whose logs tests/datasets/test_synth.py compares byte for byte
    with those written in one process.)"""
    # (the shared cluster is asked for by both cases: the file's tests keep it up between them)
    kw = {"scheduler": dask_scheduler} if executor == "dask" else {}
    got = list(
        iter_trials(factory, trials, executor=executor, chunk_size=2, finish=_Summarise(), **kw)
    )
    assert [r.trial_id for r in got] == [r.trial_id for r in sequential]
    for r, ref in zip(got, sequential, strict=True):
        assert r.frames == {}
        assert (r.status, r.n_frames, r.error) == (ref.status, ref.n_frames, ref.error)
        want = float(ref.frames["q_0"].sum()) if ref.status == "ok" else None
        assert r.outputs["q0_sum"] == want
    pids = {r.outputs["pid"] for r in got}
    assert pids == {os.getpid()} if executor == "sequential" else os.getpid() not in pids


def test_one_pool_serves_several_runs_with_the_same_workers(sequential, factory, trials, pool):
    """A pool of :func:`preshape.executors.open_executor` kept up across runs (synth's two
    phases): each run gives the sequential bits, the second in the workers the first
    started, and a closed pool takes no more work."""
    first = list(iter_trials(factory, trials, chunk_size=2, finish=_Summarise(), pool=pool))
    second = list(iter_trials(factory, trials, chunk_size=3, finish=_Summarise(), pool=pool))
    workers = {p.pid for p in pool._processes.values()}
    for got in (first, second):
        assert [r.trial_id for r in got] == [r.trial_id for r in sequential]
        for r, ref in zip(got, sequential, strict=True):
            want = float(ref.frames["q_0"].sum()) if ref.status == "ok" else None
            assert (r.status, r.n_frames, r.outputs["q0_sum"]) == (ref.status, ref.n_frames, want)
    pids = {r.outputs["pid"] for r in first + second}
    assert os.getpid() not in pids
    assert pids <= workers  # both runs ran in the pool's workers, none started anew
    assert len(workers) <= 2
    with open_executor(ExecutorOptions(PROCESSES, 1), error=ReplayError) as closed:
        pass
    with pytest.raises(RuntimeError):  # closed: it takes no more work
        closed.submit(os.getpid)
    with (
        pytest.raises(ReplayError, match=r"workers: expected ≥ 1, got 0"),
        open_executor(ExecutorOptions(PROCESSES, 0), error=ReplayError),
    ):
        pass


def test_closed_loop_through_processes_equals_sequential(factory, pool):
    trials = kit.closed_loop_trials(3, max_duration_s=1.0)
    kw = {"operator_factory": kit.proportional_operator_factory, "chunk_size": 2}
    seq = run_trials(factory, trials, **kw)
    par = run_trials(factory, trials, pool=pool, **kw)
    _same(par, seq)
    assert all(r.replay_mode == "closed-loop" and r.status == "ok" for r in seq)
    assert seq[0].events[0] == (0.0, "start", "knob")
    assert seq[1].events[0] == (0.0, "start", "plate")


def test_iter_trials_streams_in_input_order(factory, trials):
    ids = [r.trial_id for r in iter_trials(factory, trials, chunk_size=1)]
    assert ids == [t.trial_id for t in trials]


def test_invalid_arguments_are_refused(factory, trials):
    with pytest.raises(ReplayError, match="executor"):
        run_trials(factory, trials, executor="threads")
    with pytest.raises(ReplayError, match="operator_factory"):
        run_trials(factory, kit.closed_loop_trials(1))
    with pytest.raises(ReplayError, match="duplicate"):
        run_trials(factory, [trials[0], trials[0]])
    with pytest.raises(ReplayError, match="all open-loop or all closed-loop"):
        run_trials(factory, [trials[0], *kit.closed_loop_trials(1)])
    with pytest.raises(ReplayError, match="could not connect to the Dask scheduler at nowhere"):
        run_trials(factory, trials, scheduler="nowhere")
    for executor in ("sequential", "processes"):
        with pytest.raises(ReplayError, match="workers: expected ≥ 1, got 0"):
            run_trials(factory, trials, executor=executor, workers=0)


def test_engine_factory_rebuilds_the_same_engine(factory):
    eng = factory()
    assert eng.hmm.sha256() == factory().hmm.sha256()
    assert eng.config == EngineConfig()


def test_trial_seeds_are_spawned_from_the_study_seed():
    ss = trial_seed_sequence(2026, 17)
    assert ss.entropy == 2026
    assert ss.spawn_key == (17,)
    ref = np.random.default_rng(np.random.SeedSequence(2026, spawn_key=(17,))).normal(size=4)
    np.testing.assert_array_equal(trial_rng(2026, 17).normal(size=4), ref)
    assert not np.array_equal(trial_rng(2026, 18).normal(size=4), ref)
    with pytest.raises(ReplayError, match="trial_index"):
        trial_seed_sequence(1, -1)


def test_batches_are_drawn_only_as_the_run_needs_them(sequential, factory, trials, pool):
    """A generator of batches (a study read from disk a part at a time) is advanced only when
    its next chunk is due; the results are those of one batch."""
    drawn: list[int] = []

    def batches():
        for k in range(0, len(trials), 3):
            drawn.append(k)
            yield trials[k : k + 3]

    it = iter_trial_batches(factory, batches(), chunk_size=2)
    first = [next(it) for _ in range(3)]
    assert drawn == [0]  # three results: the first batch only
    _same(first + list(it), sequential)
    assert drawn == list(range(0, len(trials), 3))
    par = list(iter_trial_batches(factory, batches(), pool=pool))
    _same(par, sequential)


def test_batches_are_checked_across_batches(factory, trials):
    with pytest.raises(ReplayError, match="duplicate trial ids"):
        list(iter_trial_batches(factory, [trials[:2], trials[1:3]]))
    closed = kit.closed_loop_trials(1, max_duration_s=0.5)
    with pytest.raises(ReplayError, match="either all open-loop or all closed-loop"):
        list(
            iter_trial_batches(
                factory, [trials[:1], closed], operator_factory=kit.proportional_operator_factory
            )
        )
