"""A small closed-loop sweep through the real engine and operators: bit-identical sequentially,
with 1 and 2 Dask workers, with other batch sizes, and after an interrupted run is resumed."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from preshape.cli import main
from preshape.datasets.errors import DatasetError
from preshape.datasets.study import load_study
from preshape.datasets.synth import prepare as synth_prepare
from preshape.sweeps import SweepError, load_results, parse_sweep, sweep_status
from preshape.sweeps.cli import population_fields
from preshape.sweeps.runner import SweepPlan, prepare, run_sweep

SWEEP = """
[sweep]
name = "tiny"
study = "smoke"
subjects = 2
trials_per_subject = 1
seed = 3
batch_size = 2
max_duration_s = 1.5

[grid]
s_up = [1.0, 3.0]
[grid.population]
peak_speed = [1.0]
"""


@pytest.fixture(scope="module")
def plan(tmp_path_factory: pytest.TempPathFactory) -> SweepPlan:
    spec = parse_sweep(SWEEP, population_fields=population_fields())
    return prepare(spec, out=tmp_path_factory.mktemp("hmm"))


@pytest.fixture(scope="module")
def sequential(plan: SweepPlan, tmp_path_factory: pytest.TempPathFactory) -> pd.DataFrame:
    out = tmp_path_factory.mktemp("seq")
    summary = run_sweep(plan, out, executor="sequential", progress=False)
    assert summary.trials_failed == 0
    return load_results(out)


def _with_batch(plan: SweepPlan, batch_size: int) -> SweepPlan:
    return dataclasses.replace(plan, spec=dataclasses.replace(plan.spec, batch_size=batch_size))


def test_rows_are_the_assisted_and_unassisted_twins(plan: SweepPlan, sequential: pd.DataFrame):
    assert len(sequential) == 4
    assert (sequential["status"] == "ok").all()
    np.testing.assert_array_equal(
        sequential["saving"],
        1.0 - sequential["duration_assisted_s"] / sequential["duration_unassisted_s"],
    )
    # the unassisted twin does not depend on the assistance setting: same trial, same run
    by_trial = sequential.groupby("trial")["duration_unassisted_s"].nunique()
    assert (by_trial == 1).all()
    assert set(sequential["task"]) <= {"knob", "plate", "knob_to_plate", "plate_to_knob"}
    # time-outs are durations of the time-out, never longer
    assert (sequential["duration_assisted_s"] <= 1.5 + 1e-9).all()


@pytest.mark.parametrize("batch", [1, 3])
def test_dask_and_other_batches_are_bit_identical(
    plan: SweepPlan, sequential: pd.DataFrame, tmp_path: Path, dask_scheduler: str, batch: int
):
    """On two Dask workers, in batches other than the sequential run's."""
    small = _with_batch(plan, batch)
    run_sweep(small, tmp_path, executor="dask", scheduler=dask_scheduler, progress=False)
    pd.testing.assert_frame_equal(load_results(tmp_path), sequential)


def test_interrupted_sweep_resumes_to_the_same_results(
    plan: SweepPlan, sequential: pd.DataFrame, tmp_path: Path
):
    small = _with_batch(plan, 1)
    first = run_sweep(small, tmp_path, executor="sequential", stop_after=3, progress=False)
    assert first.interrupted
    status = sweep_status(tmp_path)
    assert (status.trials_done, status.trials_planned) == (3, 4)
    sorted((tmp_path / "results").glob("part-*.parquet"))[0].unlink()
    rest = run_sweep(small, tmp_path, executor="sequential", progress=False)
    assert rest.tasks == 2  # the missing task and the deleted one, nothing else
    pd.testing.assert_frame_equal(load_results(tmp_path), sequential)


def test_a_study_that_cannot_be_loaded_is_a_sweep_error_naming_the_sweep_file():
    spec = parse_sweep(
        SWEEP.replace('study = "smoke"', 'study = "no_such_study"'),
        path="tiny.toml",
        population_fields=population_fields(),
    )
    with pytest.raises(SweepError, match=r"tiny.toml: \[sweep\] study 'no_such_study': ") as info:
        prepare(spec)
    assert isinstance(info.value.__cause__, DatasetError)  # what the study's code said, kept


def test_cli_status_and_errors(plan: SweepPlan, tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    sweep_file = tmp_path / "tiny.toml"
    sweep_file.write_text(SWEEP)
    out = tmp_path / "out"
    run_sweep(plan, out, executor="sequential", stop_after=1, progress=False)
    assert main(["sweep", str(sweep_file), "--out", str(out), "--status"]) == 0
    assert "sweep tiny: 2/4 trials (50.0%) over 2 points, 0 failed" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text(SWEEP.replace("s_up = [1.0, 3.0]", "s_upp = [1.0]"))
    assert main(["sweep", str(bad), "--status"]) == 2
    assert "unknown parameter 's_upp'" in capsys.readouterr().err


def test_cli_runs_resumes_and_reports(
    plan: SweepPlan,
    sequential: pd.DataFrame,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
):
    model = tmp_path / "hmm.json"
    model.write_text(plan.context["hmm_json"])
    sweep_file = tmp_path / "tiny.toml"
    sweep_file.write_text(SWEEP.replace('study = "smoke"', f'study = "smoke"\nmodel = "{model}"'))
    out, rep = tmp_path / "out", tmp_path / "rep"
    args = ["sweep", str(sweep_file), "--out", str(out), "--report-dir", str(rep)]
    assert main([*args, "--executor", "sequential", "--stop-after", "1", "--no-progress"]) == 0
    assert not (rep / "report.md").exists()  # no report before the sweep is complete
    assert main([*args, "--executor", "sequential", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "sweep tiny: 4/4 trials (100.0%)" in printed
    assert f"report: {rep / 'report.md'}" in printed
    assert "(paper)" in (rep / "report.md").read_text()  # s_up = 3 with the study's population
    got = load_results(out)
    # the same HMM given as a file: the same results as the fitted one
    cols = ["trial", "status", "duration_assisted_s", "duration_unassisted_s", "saving"]
    pd.testing.assert_frame_equal(got[cols], sequential[cols])


def test_a_sweeps_start_poses_are_synths_for_the_same_study_and_seed(
    plan: SweepPlan, tmp_path: Path
):
    """Sweep trial i starts where ``preshape synth`` starts the study's trial with stream index
    i (the target-independent design, DESIGN §8), both runs of a pair included: a sweep and the
    study run the same design. (The sweep drew starts about each trial's own goal before.)"""
    study = load_study("smoke")
    model = tmp_path / "hmm.json"
    model.write_text(plan.context["hmm_json"])  # a given model: no training run needed here
    text = (
        SWEEP.replace('study = "smoke"', f'study = "smoke"\nmodel = "{model}"')
        .replace("seed = 3", f"seed = {study.seed}")
        .replace("trials_per_subject = 1", "trials_per_subject = 8")
    )
    sweep = prepare(parse_sweep(text, population_fields=population_fields()))
    q0 = np.asarray(sweep.context["q0"], dtype=np.float64)
    assert q0.shape == (16, 7)
    synth = synth_prepare(study)
    compared = [s for s in synth.specs if s.start_kind == "random" and s.streams < len(q0)]
    # S01's training trials (own streams) and both members of S01's comparison pairs
    assert {s.phase for s in compared} == {"train", "compare"}
    assert sum(s.mode == "assisted" for s in compared) >= 2
    for s in compared:
        np.testing.assert_array_equal(q0[s.streams], synth.q0[s.trial_id], err_msg=s.trial_id)
    # and a sweep's starts follow its own seed
    other = prepare(
        parse_sweep(
            text.replace(f"seed = {study.seed}", "seed = 4"), population_fields=population_fields()
        )
    )
    assert not np.array_equal(np.asarray(other.context["q0"]), q0)
