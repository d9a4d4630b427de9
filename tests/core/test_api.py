"""The Python API (``preshape.read_tables``, ``read_run``, ``read_stats``, ``replay_trial``) on
the smoke study made by the pipeline's own commands: each reader gives the DataFrames pyarrow
reads from the same files, the statistics table is the analysis's ``stats.csv``, a trial
replayed with the paper's settings is the replay run's trial, a changed ``s_up`` changes it, and
every reader refuses a folder that is not a complete output, as the commands do."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from pandas.testing import assert_frame_equal

import preshape
from preshape.analysis.csv_tables import read_csv
from preshape.io import MARKER, OutputPathError, seal
from preshape.replay.errors import ReplayError

TABLES = ("trials", "frames", "events", "configurations", "ingest_report")


@pytest.fixture(scope="module")
def study(smoke_study: dict[str, Path]) -> dict[str, Path]:
    """The smoke study (synth -> ingest -> train -> replay --all -> analyze), made by the example
    notebook's own cells (tests/core/conftest.py); read only."""
    return smoke_study


def _assisted_trial(tables: Path) -> str:
    trials = pd.read_parquet(tables / "trials.parquet")
    assisted = trials[(trials["phase"] == "compare") & (trials["mode"] == "assisted")]
    return str(assisted["trial_id"].iloc[0])


def _incomplete_copy(folder: Path, to: Path) -> Path:
    """A copy of ``folder`` whose manifest says what a run killed while writing in place
    leaves: ``complete: false``."""
    shutil.copytree(folder, to)
    record = json.loads((to / MARKER).read_text(encoding="utf-8"))
    record["complete"] = False
    (to / MARKER).write_text(json.dumps(record), encoding="utf-8")
    return to


# ---- the readers ------------------------------------------------------------------------------


def test_read_tables_gives_the_dataframes_pyarrow_reads(study: dict[str, Path]) -> None:
    tables = preshape.read_tables(study["tables"])
    assert tables.root == study["tables"]
    for name in TABLES:
        expected = pq.read_table(study["tables"] / f"{name}.parquet").to_pandas()
        assert_frame_equal(getattr(tables, name), expected, check_exact=True)
    assert len(tables.trials) == 32
    assert tables.frames is not None
    assert int(tables.trials["n_frames"].sum()) == len(tables.frames)


def test_read_tables_of_some_trials_keeps_their_rows_of_each_table(
    study: dict[str, Path],
) -> None:
    every = preshape.read_tables(study["tables"])
    ids = sorted(every.trials["trial_id"])[3:5]
    some = preshape.read_tables(study["tables"], trial_ids=ids, frames=True)
    for name in ("trials", "frames", "events", "configurations"):
        whole = getattr(every, name)
        expected = whole[whole["trial_id"].isin(ids)].reset_index(drop=True)
        assert_frame_equal(getattr(some, name), expected, check_exact=True)
        assert set(getattr(some, name)["trial_id"]) == set(ids)
    assert_frame_equal(some.ingest_report, every.ingest_report)  # per log file: whole
    assert preshape.read_tables(study["tables"], frames=False).frames is None


def test_an_unknown_trial_id_is_named_with_the_nearest_ones(study: dict[str, Path]) -> None:
    with pytest.raises(OutputPathError, match=r"'S01-compare-0009'.*did you mean S01-compare"):
        preshape.read_tables(study["tables"], trial_ids=["S01-compare-0009"])
    with pytest.raises(OutputPathError, match="S01-compare-0009"):
        preshape.read_run(study["run"], trial_ids=["S01-compare-0009"])


def test_read_run_gives_the_run_dataframes_and_its_run_json(study: dict[str, Path]) -> None:
    run = preshape.read_run(study["run"])
    for name in ("trials", "frames"):
        expected = pq.read_table(study["run"] / f"{name}.parquet").to_pandas()
        assert_frame_equal(getattr(run, name), expected, check_exact=True)
    assert run.meta == json.loads((study["run"] / "run.json").read_text(encoding="utf-8"))
    assert run.meta["replay_mode"] == "fidelity"
    tid = _assisted_trial(study["tables"])
    one = preshape.read_run(study["run"], trial_ids=[tid])
    assert list(one.trials["trial_id"]) == [tid]
    assert one.frames is not None
    assert set(one.frames["trial_id"]) == {tid}
    assert preshape.read_run(study["run"], frames=False).frames is None


def test_read_stats_gives_stats_json_and_the_stats_csv_table(study: dict[str, Path]) -> None:
    stats = preshape.read_stats(study["report"])
    assert stats.stats == json.loads((study["report"] / "stats.json").read_text("utf-8"))
    assert stats.source == "stats.csv"
    assert_frame_equal(stats.table, read_csv(study["report"] / "stats.csv"))
    assert list(stats.table.columns[:4]) == ["section", "task", "estimator", "estimate"]
    # the primary estimate of each task, one estimator per row (issue 28 item 2)
    mm = stats.table.query("section == 'completion' and estimator == 'mixed_model'")
    overall = stats.stats["completion"]["primary"]["mixed_model"]["overall"]
    row = mm[mm["task"] == "overall"].iloc[0]
    assert row["estimate"] == pytest.approx(overall["saving"], rel=1e-11)
    assert row["p"] == pytest.approx(overall["p"], rel=1e-11)


def test_a_report_without_stats_csv_gets_the_same_table_from_stats_json(
    study: dict[str, Path], tmp_path: Path
) -> None:
    old = tmp_path / "report"
    shutil.copytree(study["report"], old)
    (old / "stats.csv").unlink()
    seal(old, "analysis-report")  # a complete report of a version before stats.csv
    stats = preshape.read_stats(old)
    assert stats.source == "stats.json"
    # the CSV holds 12 significant digits
    expected = read_csv(study["report"] / "stats.csv")
    assert_frame_equal(stats.table, expected, check_dtype=False, rtol=1e-11)


# ---- one trial replayed -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def paper(study: dict[str, Path]) -> preshape.ReplayedTrial:
    """The first assisted comparison trial replayed with the paper's settings."""
    return preshape.replay_trial(study["tables"], study["model"], _assisted_trial(study["tables"]))


def test_a_trial_replayed_with_the_paper_settings_is_the_run_s_trial(
    study: dict[str, Path], paper: preshape.ReplayedTrial
) -> None:
    run = preshape.read_run(study["run"], trial_ids=[paper.trial_id])
    assert paper.replay_mode == "fidelity"
    assert run.frames is not None
    assert_frame_equal(paper.frames, run.frames, check_exact=True)
    row = run.trials.iloc[0]
    summary = paper.summary
    assert summary["status"] == "ok" == row["status"]
    assert summary["n_frames"] == row["n_frames"] == len(paper.frames)
    assert summary["divergence"]["intention_agreement"] == row["intention_agreement"]
    assert summary["settings"] == {}
    assert summary["config"] == {**run.meta["config"], "rate_hz": summary["rate_hz"]}


def test_a_changed_s_up_gives_another_trajectory(
    study: dict[str, Path], paper: preshape.ReplayedTrial
) -> None:
    changed = preshape.replay_trial(study["tables"], study["model"], paper.trial_id, s_up=2.0)
    assert changed.replay_mode == "counterfactual"
    assert changed.summary["settings"] == {"s_up": 2.0}
    assert changed.summary["config"]["s_up"] == 2.0 != paper.summary["config"]["s_up"]
    assert list(changed.frames.columns) == list(paper.frames.columns)
    assert len(changed.frames) == len(paper.frames)  # open loop: the logged stylus
    assert_frame_equal(changed.frames[["t_s"]], paper.frames[["t_s"]])
    q = [f"q_{j}" for j in range(7)]
    gap = np.abs(changed.frames[q].to_numpy() - paper.frames[q].to_numpy()).max()
    assert gap > 1e-3  # rad: eq. 12's factor along omega_d moved the arm elsewhere
    assert changed.summary["detection"][0]["target"] == paper.summary["detection"][0]["target"]


def test_replay_settings_are_checked_as_the_command_checks_them(study: dict[str, Path]) -> None:
    tid = _assisted_trial(study["tables"])
    args = (study["tables"], study["model"], tid)
    with pytest.raises(ReplayError, match=r"--s-up: expected a factor in \(0, "):
        preshape.replay_trial(*args, s_up=-1.0)
    with pytest.raises(ReplayError, match=r"unknown setting\(s\) \['sup'\]"):
        preshape.replay_trial(*args, sup=2.0)
    with pytest.raises(ReplayError, match="invalid choice: 'modal'"):
        preshape.replay_trial(*args, rule="modal")
    with pytest.raises(ReplayError, match="S01-compare-0009"):
        preshape.replay_trial(study["tables"], study["model"], "S01-compare-0009")


# ---- incomplete folders -----------------------------------------------------------------------


def test_every_reader_refuses_an_incomplete_folder(study: dict[str, Path], tmp_path: Path) -> None:
    tables = _incomplete_copy(study["tables"], tmp_path / "tables")
    run = _incomplete_copy(study["run"], tmp_path / "run")
    report = _incomplete_copy(study["report"], tmp_path / "report")
    for read, folder in (
        (preshape.read_tables, tables),
        (preshape.read_run, run),
        (preshape.read_stats, report),
    ):
        with pytest.raises(OutputPathError, match=f"{re.escape(str(folder))}: incomplete"):
            read(folder)
    with pytest.raises(OutputPathError, match=f"{re.escape(str(tables))}: incomplete"):
        preshape.replay_trial(tables, study["model"], _assisted_trial(study["tables"]))


def test_a_reader_refuses_a_folder_preshape_did_not_write_and_a_changed_file(
    study: dict[str, Path], tmp_path: Path
) -> None:
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(study["tables"] / "trials.parquet", bare)
    with pytest.raises(OutputPathError, match=re.escape(f"{bare}: no {MARKER} manifest")):
        preshape.read_tables(bare)
    changed = tmp_path / "run"
    shutil.copytree(study["run"], changed)
    with (changed / "trials.parquet").open("ab") as f:
        f.write(b"\0")
    with pytest.raises(OutputPathError, match=r"trials\.parquet: does not match"):
        preshape.read_run(changed)
    with pytest.raises(OutputPathError, match="holds a replay-run output, expected a ingest"):
        preshape.read_tables(study["run"])


# ---- the package ------------------------------------------------------------------------------


def test_import_preshape_does_not_import_the_api_or_a_stage() -> None:
    probe = (
        "import sys, preshape\n"
        "print(sorted(m for m in sys.modules if m.startswith('preshape')))\n"
        "preshape.read_tables\n"
        "print('preshape.api' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    first, second = done.stdout.splitlines()
    assert first == "['preshape']"
    assert second == "True"


def test_the_package_lists_the_api_and_points_to_its_documents() -> None:
    import preshape.api as api

    assert set(api.__all__) <= set(preshape.__all__)
    assert set(dir(preshape)) >= set(api.__all__)
    assert all(getattr(preshape, name) is getattr(api, name) for name in api.__all__)
    doc = preshape.__doc__ or ""
    assert "DESIGN.md" not in doc  # not in the repository
    for name in ("README", "docs/api.md", *api.__all__[4:]):
        assert name in doc, name
    with pytest.raises(AttributeError, match="no attribute 'read_table'"):
        _ = preshape.read_table
