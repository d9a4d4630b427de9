"""What ``analyze`` leaves out, it says: trials outside the study's design (issue 29 class 11)
and a replay that is not of these tables, or covers only some of them (issue 29 class 12)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest

from preshape.analysis.analyze import analyze
from preshape.analysis.cli_analyze import left_out_lines
from preshape.analysis.document import to_markdown
from preshape.analysis.errors import AnalysisError
from preshape.analysis.report import build_blocks
from tests.analysis.fixtures import WrittenStudy, random_study_specs, write_study


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> WrittenStudy:
    """A small study (read only: copy it with :func:`_copy` before changing a table)."""
    return write_study(tmp_path_factory.mktemp("design"), random_study_specs(n_subjects=2))


def _copy(study: WrittenStudy, to: Path) -> WrittenStudy:
    shutil.copytree(study.tables, to / "tables")
    shutil.copytree(study.replay, to / "replay")
    return WrittenStudy(to / "tables", to / "replay", study.trial_ids)


def _set(path: Path, trial_id: str, **values: object) -> None:
    df = pd.read_parquet(path)
    for column, value in values.items():
        df[column] = df[column].astype(object)
        df.loc[df["trial_id"] == trial_id, column] = value
    df.to_parquet(path, index=False)


def _drop(path: Path, trial_ids: set[str]) -> None:
    df = pd.read_parquet(path)
    df[~df["trial_id"].isin(trial_ids)].to_parquet(path, index=False)


def _ids(study: WrittenStudy, phase: str) -> list[str]:
    trials = pd.read_parquet(study.tables / "trials.parquet")
    return sorted(trials.loc[trials["phase"] == phase, "trial_id"])


def test_trials_outside_the_design_are_left_out_and_said_so(
    study: WrittenStudy, tmp_path: Path
) -> None:
    """Issue 29 class 11: a trial whose phase is `holiday` vanished from the analysis without a
    word, and an unknown target made analyze refuse the whole study. Both are left out of
    every estimand, exactly as if they were not in the tables, and stats.json, the report and
    the terminal name the trial, the field and the value."""
    w = _copy(study, tmp_path / "odd")
    holiday, other_mode = _ids(study, "compare")[:2]
    mug = _ids(study, "test")[0]
    _set(w.tables / "trials.parquet", holiday, phase="holiday")
    _set(w.tables / "trials.parquet", mug, target="mug", task="mug")
    _set(w.tables / "trials.parquet", other_mode, mode="teleport")
    stats = analyze(w.tables, w.replay, tmp_path / "out", progress=False)

    assert stats["out_of_design_trials"] == [
        {"trial_id": holiday, "phase": "holiday", "field": "phase", "value": "holiday",
         "excluded_from": "every estimand",
         "reason": "phase 'holiday' is not one of the study's (train, test, compare)"},
        {"trial_id": other_mode, "phase": "compare", "field": "mode", "value": "teleport",
         "excluded_from": "every estimand",
         "reason": "mode 'teleport' is not one of the study's (unassisted, assisted)"},
        {"trial_id": mug, "phase": "test", "field": "target", "value": "mug",
         "excluded_from": "every estimand",
         "reason": "target 'mug' is not one of the study's (knob, plate)"},
    ]  # fmt: skip
    excluded = {r["trial_id"] for r in stats["excluded_trials"]}
    assert {holiday, other_mode, mug} <= excluded

    # left out exactly: the same numbers as the tables without those three trials
    without = _copy(study, tmp_path / "without")
    _drop(without.tables / "trials.parquet", {holiday, other_mode, mug})
    _drop(without.replay / "trials.parquet", {holiday, other_mode, mug})
    base = analyze(without.tables, without.replay, tmp_path / "out-base", progress=False)
    assert stats["completion"]["primary"]["savings"] == base["completion"]["primary"]["savings"]
    assert stats["detection"]["n_trials"] == base["detection"]["n_trials"]

    md = to_markdown(build_blocks(stats, []))
    assert "3 trial(s) left out of every estimand" in md
    assert f"{holiday}: phase 'holiday'" in md
    lines = left_out_lines(stats)
    assert len(lines) == 1
    assert f"{mug} (target 'mug')" in lines[0]


def test_a_replay_of_another_study_is_refused_naming_both(
    study: WrittenStudy, tmp_path: Path
) -> None:
    """Issue 29 class 12: `analyze --replay` of another study's replay analysed the
    intersection silently, though run.json says which study it replayed."""
    w = _copy(study, tmp_path / "s")
    run = json.loads((w.replay / "run.json").read_text())
    (w.replay / "run.json").write_text(json.dumps({**run, "study": "another-study"}))
    with pytest.raises(AnalysisError, match=r"study another-study.*hold study fixture"):
        analyze(w.tables, w.replay, tmp_path / "out", progress=False)


def test_a_replay_with_trials_the_tables_lack_is_refused(
    study: WrittenStudy, tmp_path: Path
) -> None:
    """Issue 29 class 12: a replay of other tables (trials these tables do not hold) is
    refused, not cut down to the trials both have."""
    w = _copy(study, tmp_path / "s")
    gone = _ids(study, "test")[0]
    _drop(w.tables / "trials.parquet", {gone})
    with pytest.raises(AnalysisError, match=rf"1 of the replay's .* not in the tables .*{gone}"):
        analyze(w.tables, w.replay, tmp_path / "out", progress=False)


def test_a_replay_of_some_trials_is_analysed_and_says_how_many_are_missing(
    study: WrittenStudy, tmp_path: Path
) -> None:
    """Issue 29 class 12: a replay of one trial (or some) is analysed with what it has, and
    stats.json, the report and the terminal say how many trials it lacks, per phase."""
    w = _copy(study, tmp_path / "s")
    test_ids = _ids(study, "test")
    keep = set(test_ids[:1])
    replayed = pd.read_parquet(w.replay / "trials.parquet")
    missing = set(replayed["trial_id"]) - keep
    _drop(w.replay / "trials.parquet", missing)
    run = json.loads((w.replay / "run.json").read_text())
    (w.replay / "run.json").write_text(json.dumps({**run, "trial_ids": sorted(keep)}))
    stats = analyze(w.tables, w.replay, tmp_path / "out", progress=False)
    cov = stats["replay_coverage"]
    n = len(study.trial_ids)
    assert cov["n_trials_in_tables"] == n
    assert cov["n_trials_replayed"] == 1
    assert cov["n_trials_missing"] == n - 1
    assert cov["missing_per_phase"]["test"] == len(test_ids) - 1
    assert cov["run_trial_ids"] == sorted(keep)
    assert stats["detection"]["n_trials"] == 1
    md = to_markdown(build_blocks(stats, []))
    assert f"The replay holds 1 of the tables' {n} trials" in md
    assert any(f"holds 1 of the tables' {n} trials" in line for line in left_out_lines(stats))
