"""Sweep execution with a toy task function: identical results whatever the executor, the number
of Dask workers or an interruption; failures recorded per task while the rest finish."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest

from preshape.sweeps import (
    SweepError,
    Task,
    execute,
    expand_points,
    load_results,
    parse_sweep,
    plan_tasks,
    sweep_status,
)
from preshape.sweeps.results import done_keys, drop_failed, rows_table, write_manifest

SPEC = parse_sweep(
    """
[sweep]
name = "toy"
study = "smoke"
seed = 5
[grid]
s_up = [1.0, 13.0, 3.0]
s_down = [0.2, 0.5]
"""
)
BASE = {"kind": "closed-loop", "seed": SPEC.seed}
POINTS = expand_points(SPEC, BASE)
TRIALS = 7
CONTEXT = {"kind": "closed-loop", "seed": SPEC.seed}


def toy_task(context: Mapping[str, Any], task: Task) -> pa.Table:
    """A deterministic stand-in for the engine: per-trial streams keyed by the trial index."""
    if task.point.params["s_up"] == 13.0 and task.point.params["s_down"] == 0.5:
        raise ValueError("toy failure at s_up = 13, s_down = 0.5")
    rows = []
    for t in task.trials:
        rng = np.random.default_rng(np.random.SeedSequence(context["seed"], spawn_key=(t,)))
        u = 10.0 + rng.exponential()
        a = u / task.point.params["s_up"] + task.point.params["s_down"]
        rows.append(
            {
                "point_hash": task.point.hash,
                "trial": t,
                "kind": "closed-loop",
                "seed": context["seed"],
                "status": "ok",
                "duration_assisted_s": a,
                "duration_unassisted_s": u,
                "saving": 1.0 - a / u,
                "toggles": int(rng.integers(0, 4)),
            }
        )
    return rows_table(rows)


def _run(out: Path, **kwargs: Any) -> pd.DataFrame:
    write_manifest(out, {"name": "toy", "trials_per_point": TRIALS}, [p.to_dict() for p in POINTS])
    tasks = plan_tasks(POINTS, TRIALS, done_keys(out), batch_size=3)
    execute(tasks, toy_task, CONTEXT, out, progress=False, **kwargs)
    return load_results(out)


def _reference() -> pd.DataFrame:
    rows = []
    for p in POINTS:
        failing = p.params["s_up"] == 13.0 and p.params["s_down"] == 0.5
        for t in range(TRIALS):
            rng = np.random.default_rng(np.random.SeedSequence(SPEC.seed, spawn_key=(t,)))
            u = 10.0 + rng.exponential()
            a = u / p.params["s_up"] + p.params["s_down"]
            rows.append((p.hash, t, "failed" if failing else "ok", None if failing else a))
    return pd.DataFrame(rows, columns=["point_hash", "trial", "status", "a"]).sort_values(
        ["point_hash", "trial"], ignore_index=True
    )


@pytest.fixture(scope="module")
def sequential(tmp_path_factory: pytest.TempPathFactory) -> pd.DataFrame:
    return _run(tmp_path_factory.mktemp("seq"))


def test_sequential_matches_an_independent_computation(sequential: pd.DataFrame):
    ref = _reference()
    assert sequential["point_hash"].tolist() == ref["point_hash"].tolist()
    assert sequential["trial"].tolist() == ref["trial"].tolist()
    assert sequential["status"].tolist() == ref["status"].tolist()
    ok = ref["status"] == "ok"
    np.testing.assert_array_equal(
        sequential.loc[ok, "duration_assisted_s"].to_numpy(), ref.loc[ok, "a"].to_numpy()
    )


def test_a_failing_point_is_recorded_and_the_others_finish(sequential: pd.DataFrame):
    failed = sequential[sequential["status"] == "failed"]
    assert len(failed) == TRIALS  # the one failing point, every trial
    assert failed["point_hash"].nunique() == 1
    assert failed["error"].str.contains("ValueError: toy failure at s_up = 13").all()
    assert (sequential["status"] == "ok").sum() == TRIALS * (len(POINTS) - 1)


def test_interrupted_then_resumed_is_bit_identical(tmp_path: Path, sequential: pd.DataFrame):
    write_manifest(
        tmp_path, {"name": "toy", "trials_per_point": TRIALS}, [p.to_dict() for p in POINTS]
    )
    tasks = plan_tasks(POINTS, TRIALS, {}, batch_size=3)
    summary = execute(tasks, toy_task, CONTEXT, tmp_path, progress=False, stop_after=4)
    assert summary.interrupted
    assert summary.tasks == 4
    status = sweep_status(tmp_path)
    assert status.trials_planned == TRIALS * len(POINTS)
    assert 0 < status.trials_done < status.trials_planned
    files = sorted((tmp_path / "results").glob("part-*.parquet"))
    files[1].unlink()  # a lost file is redone too
    resumed = _run(tmp_path)
    pd.testing.assert_frame_equal(resumed, sequential)
    assert sweep_status(tmp_path).complete


def test_resume_runs_only_what_is_missing(tmp_path: Path):
    _run(tmp_path)
    done = done_keys(tmp_path)
    assert plan_tasks(POINTS, TRIALS, done, batch_size=3) == []
    assert drop_failed(tmp_path) == 3  # the failing point's 7 trials in tasks of 3
    again = plan_tasks(POINTS, TRIALS, done_keys(tmp_path), batch_size=3)
    assert sum(len(t.trials) for t in again) == TRIALS


def test_duplicate_keys_are_refused(tmp_path: Path):
    _run(tmp_path)
    files = sorted((tmp_path / "results").glob("part-*.parquet"))
    (files[0].parent / ("part-zz" + files[0].name[7:])).write_bytes(files[0].read_bytes())
    with pytest.raises(SweepError, match="appears in more than one results file"):
        load_results(tmp_path)


def test_dask_records_the_failing_point_the_same(
    tmp_path: Path, sequential: pd.DataFrame, dask_scheduler: str
):
    got = _run(tmp_path, executor="dask", scheduler=dask_scheduler)
    pd.testing.assert_frame_equal(got, sequential)  # failed rows and error texts included


def test_a_scheduler_that_is_not_one_is_a_sweep_error_naming_it(tmp_path: Path):
    tasks = plan_tasks(POINTS[:1], TRIALS, {}, batch_size=3)
    with pytest.raises(SweepError, match="could not connect to the Dask scheduler at nowhere"):
        execute(tasks, toy_task, CONTEXT, tmp_path, executor="dask", scheduler="nowhere")
    assert not (tmp_path / "results").exists()


def test_plan_batches_in_the_given_order_and_skips_what_is_done():
    order = [6, 0, 5, 1, 4, 2, 3]
    tasks = plan_tasks(POINTS[:1], TRIALS, {POINTS[0].hash: {5}}, batch_size=2, order=order)
    assert [t.trials for t in tasks] == [(0, 6), (1, 4), (2, 3)]
    with pytest.raises(ValueError, match="permutation"):
        plan_tasks(POINTS, TRIALS, {}, batch_size=2, order=[0, 1])
