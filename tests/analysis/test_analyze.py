"""``preshape analyze`` on a hand-built study: outputs, exclusions, time-outs, determinism."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from preshape.analysis.analyze import analyze
from preshape.cli import main
from tests.analysis.fixtures import random_study_specs, write_study


@pytest.fixture(scope="module")
def analysed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, list[str]]:
    root = tmp_path_factory.mktemp("analyze")
    specs = random_study_specs(n_subjects=4)
    test_idx = [i for i, s in enumerate(specs) if s.phase == "test"]
    cmp_idx = [i for i, s in enumerate(specs) if s.phase == "compare"]
    specs[test_idx[0]] = dataclasses.replace(
        specs[test_idx[0]], replay_status="failed", replay_error="arm left its joint limits"
    )
    specs[test_idx[1]] = dataclasses.replace(
        specs[test_idx[1]], intention=[1 - specs[test_idx[1]].intention[-1]] * 40
    )  # never detected
    specs[cmp_idx[0]] = dataclasses.replace(
        specs[cmp_idx[0]], completed=False, duration_s=60.0, quality_flags="timeout"
    )
    w = write_study(root, specs)
    out = root / "reports"
    argv = ["analyze", "--tables", str(w.tables), "--replay", str(w.replay), "--out", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    return out, json.loads((out / "stats.json").read_text()), w.trial_ids


def test_outputs_exist_with_the_documented_columns(analysed: tuple[Path, dict, list[str]]) -> None:
    out, _, _ = analysed
    ct = pd.read_csv(out / "tables" / "completion_times.csv")
    assert list(ct.columns) == [
        "subject", "task", "mode", "trial_id", "duration_s", "completed", "pair_id",
        "start_error_deg", "start_error_other_deg", "damped_s",
    ]  # fmt: skip
    assert ct["pair_id"].isna().all()  # a study without pairs (as recordings of people)
    dt = pd.read_csv(out / "tables" / "detection.csv")
    for c in ["subject", "configuration", "trial_id", "frames_to_detection",
              "frames_to_stable_detection", "censored", "frames_to_state_detection",
              "onset_frame"]:  # fmt: skip
        assert c in dt.columns
    sv = pd.read_csv(out / "tables" / "savings.csv")
    assert set(sv["analysis"]) == {"primary", "excluding_incomplete"}


def test_failed_replays_are_excluded_and_listed_never_detected_are_censored(
    analysed: tuple[Path, dict, list[str]],
) -> None:
    out, stats, ids = analysed
    dt = pd.read_csv(out / "tables" / "detection.csv")
    test_ids = [t for t in ids if "-test-" in t]
    assert test_ids[0] not in set(dt["trial_id"])
    listed = {r["trial_id"]: r["reason"] for r in stats["excluded_trials"]}
    assert "arm left its joint limits" in listed[test_ids[0]]
    row = dt.set_index("trial_id").loc[test_ids[1]]
    assert bool(row["censored"])
    assert row["frames_to_detection"] == 40
    assert stats["detection"]["n_censored"] == 1
    assert stats["detection"]["n_trials"] == len(test_ids) - 1


def test_timed_out_trials_stay_in_the_primary_and_leave_the_sensitivity_analysis(
    analysed: tuple[Path, dict, list[str]],
) -> None:
    out, stats, ids = analysed
    ct = pd.read_csv(out / "tables" / "completion_times.csv")
    first_compare = next(t for t in ids if "-compare-" in t)
    assert not ct.set_index("trial_id").loc[first_compare, "completed"]
    prim, sens = stats["completion"]["primary"], stats["completion"]["excluding_incomplete"]
    assert prim["n_trials"] == sens["n_trials"] + 1
    assert prim["n_incomplete"] == 1
    # Recompute the primary savings from the CSV by the paper's rule.
    tasks = stats["study"]["tasks"]
    m = ct.groupby(["task", "subject", "mode"])["duration_s"].mean().unstack()
    per_task = ((m["unassisted"] - m["assisted"]) / m["unassisted"]).groupby("task").mean()
    for t in tasks:
        assert prim["savings"]["per_task"][t]["mean"] == pytest.approx(per_task[t], rel=1e-12)
    assert prim["savings"]["overall"]["mean"] == pytest.approx(per_task[tasks].mean(), rel=1e-12)
    assert any(r["trial_id"] == first_compare for r in stats["flagged_trials"])
    assert stats["completion"]["wilcoxon_p_floor"] == pytest.approx(2 / 2**4)


def test_stats_json_keys_are_named_after_tasks_and_tests(
    analysed: tuple[Path, dict, list[str]],
) -> None:
    _, stats, _ = analysed
    prim = stats["completion"]["primary"]
    tasks = ["knob", "plate", "plate_to_knob", "knob_to_plate"]
    assert stats["study"]["tasks"] == tasks
    assert set(prim["mixed_model"]["tasks"]) == set(tasks)
    assert set(prim["paired_t"]) == set(tasks)
    assert prim["paired_t"]["knob"]["df"] == 3
    assert "knob_vs_plate" in stats["detection"]["comparison"]
    assert stats["detection"]["window_frames"] == 100  # from run.json's engine config
    assert stats["study"]["synthetic"] is True
    assert stats["provenance"]["config_sha256"]
    assert np.isfinite(prim["mixed_model"]["overall"]["saving"])


def test_analysis_is_byte_identical_on_a_second_run(
    analysed: tuple[Path, dict, list[str]], tmp_path: Path
) -> None:
    out, stats, _ = analysed
    tables = out.parent / "tables"
    replay = out.parent / "replay"
    again = tmp_path / "again"
    argv = ["analyze", "--tables", str(tables), "--replay", str(replay), "--out", str(again)]
    assert main([*argv, "--no-progress"]) == 0
    # Paths stored in stats.json are relative to the output directory, so compare the rest.
    a = json.loads((again / "stats.json").read_text())
    for s in (a, stats):
        s["study"].pop("tables")
        s["study"].pop("replay")
    assert a == stats
    for name in ["completion_times", "detection", "savings", "recognition", "change_detection"]:
        assert (again / "tables" / f"{name}.csv").read_bytes() == (
            out / "tables" / f"{name}.csv"
        ).read_bytes()


@pytest.mark.parametrize("drop", ["compare", "test"])
def test_a_study_without_a_phase_is_analysed_with_what_it_has(tmp_path: Path, drop: str) -> None:
    specs = [s for s in random_study_specs(n_subjects=2) if s.phase != drop]
    w = write_study(tmp_path, specs)
    out = tmp_path / "reports"
    argv = ["analyze", "--tables", str(w.tables), "--replay", str(w.replay), "--out", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    stats = json.loads((out / "stats.json").read_text())
    if drop == "compare":
        assert stats["study"]["tasks"] == []
        assert stats["completion"]["primary"]["n_trials"] == 0
        assert stats["detection"]["n_trials"] > 0
    else:
        assert stats["detection"]["n_trials"] == 0
        assert stats["detection"]["comparison"] == {}
        assert stats["completion"]["primary"]["n_trials"] > 0


def test_failed_logs_are_listed_and_cached_ones_are_not(tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from preshape import tables as T
    from preshape.io import seal

    w = write_study(tmp_path, random_study_specs(n_subjects=2))
    rows = {
        "file": ["a.mcap", "b.mcap", "c.mcap", "d.mcap"],
        "format": ["mcap"] * 4,
        "status": ["ok", "skipped", "failed", "skipped"],
        "error": [None, None, "truncated chunk", "truncated chunk"],
        "topic": [None] * 4, "declared": [None] * 4, "read": [None] * 4,
        "flags": [""] * 4, "sha256": ["0" * 64] * 4,
    }  # fmt: skip
    pq.write_table(
        pa.Table.from_pydict(rows, schema=T.INGEST_REPORT), w.tables / "ingest_report.parquet"
    )
    seal(w.tables, "ingest-tables")  # the tables as an ingest with these logs left them
    out = tmp_path / "reports"
    argv = ["analyze", "--tables", str(w.tables), "--replay", str(w.replay), "--out", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    failed = json.loads((out / "stats.json").read_text())["failed_files"]
    assert [f["file"] for f in failed] == ["c.mcap", "d.mcap"]
    assert failed[0]["error"] == "truncated chunk"


def _paired(specs: list) -> list:
    """The comparison trials of ``specs`` in pairs: the k-th unassisted and the k-th assisted
    trial of a subject and task share a pair id and a start error; test trials get an onset."""
    seen: dict[tuple[str, str, str], int] = {}
    out = []
    for s in specs:
        if s.phase == "compare":
            key = (s.subject, s.task, s.mode)
            k = seen.get(key, 0)
            seen[key] = k + 1
            pair = f"{s.subject}-{s.task}-{k}"
            s = dataclasses.replace(
                s, pair_id=pair, start_error_deg=30.0 + k, start_error_other_deg=50.0 - k
            )
        elif s.phase == "test":
            s = dataclasses.replace(s, onset_s=0.1)  # 5 frames at 50 Hz
        out.append(s)
    return out


def test_paired_estimates_sit_beside_the_unpaired_ones(tmp_path: Path) -> None:
    w = write_study(tmp_path, _paired(random_study_specs(n_subjects=3)))
    stats = analyze(w.tables, w.replay, tmp_path / "out", progress=False)
    ct = pd.read_csv(tmp_path / "out" / "tables" / "completion_times.csv")
    pairs = pd.read_csv(tmp_path / "out" / "tables" / "pairs.csv")
    assert ct["pair_id"].notna().all()
    assert len(pairs) == len(ct) // 2
    # a pair's saving from its two rows of completion_times.csv
    row = pairs.iloc[0]
    g = ct[ct["pair_id"] == row["pair_id"]].set_index("mode")["duration_s"]
    assert row["saving"] == pytest.approx(1 - g["assisted"] / g["unassisted"])
    paired = stats["completion"]["paired"]
    assert paired["n_pairs"] == len(pairs)
    for task, block in paired["per_task"].items():
        by_subject = pairs[pairs["task"] == task].groupby("subject")["saving"].mean()
        assert block["mean"] == pytest.approx(by_subject.mean())
    means = [b["mean"] for b in paired["per_task"].values()]
    assert paired["overall"]["mean"] == pytest.approx(np.mean(means))
    assert "per_task" in stats["completion"]["primary"]["savings"]  # the unpaired one stays
    balance = stats["completion"]["start_balance"]["knob"]
    assert (
        balance["unassisted"]["mean_start_error_deg"] == balance["assisted"]["mean_start_error_deg"]
    )
    design = {(r["phase"], r["mode"]): r for r in stats["design"]["start_errors"]}
    assert set(design) == {("compare", "unassisted"), ("compare", "assisted")}  # only they have
    u, a = design[("compare", "unassisted")], design[("compare", "assisted")]
    assert u["n"] == a["n"] == len(pairs)
    assert u["start_error_deg"] == a["start_error_deg"]  # paired starts: the modes match
    dt = pd.read_csv(tmp_path / "out" / "tables" / "detection.csv")
    assert (dt["onset_frame"] == 5).all()
    np.testing.assert_array_equal(
        dt["frames_to_detection_from_onset"], dt["frames_to_detection"] - 5
    )
    # the fixture's replay records the same raw state as intention
    np.testing.assert_array_equal(dt["frames_to_state_detection"], dt["frames_to_detection"])
    by_kind = stats["detection"]["per_start_kind"]
    assert set(by_kind) == {"random"}  # the fixture's test trials start "random"
    assert (
        by_kind["random"]["knob"]["first"]
        == stats["detection"]["per_configuration"]["knob"]["first"]
    )
    knob = stats["detection"]["per_configuration"]["knob"]
    assert knob["first_from_onset"]["median_frames"] == pytest.approx(
        knob["first"]["median_frames"] - 5
    )


def test_stats_csv_is_one_row_per_estimate_from_stats_json(
    analysed: tuple[Path, dict, list[str]],
) -> None:
    """Issue 28: the tidy table beside stats.json, its numbers those of stats.json, each row
    with its own estimator's p (none for the paper's mean of ratios), listed in the manifest."""
    from preshape.io import read_manifest

    out, stats, _ = analysed
    df = pd.read_csv(out / "stats.csv")
    assert list(df.columns) == [
        "section", "task", "estimator", "estimate", "ci_low", "ci_high", "p", "n",
    ]  # fmt: skip
    assert not df.duplicated(["section", "task", "estimator"]).any()
    rows = df.set_index(["section", "task", "estimator"])
    prim = stats["completion"]["primary"]
    for task in [*stats["study"]["tasks"], "overall"]:
        mm = prim["mixed_model"]["overall" if task == "overall" else "tasks"]
        m = mm if task == "overall" else mm[task]
        r = rows.loc[("completion", task, "mixed_model")]
        assert r["estimate"] == pytest.approx(m["saving"], rel=1e-9)
        assert (r["ci_low"], r["ci_high"]) == pytest.approx(
            (m["saving_ci_low"], m["saving_ci_high"]), rel=1e-9
        )
        assert r["p"] == pytest.approx(m["p"], rel=1e-9)
        assert r["n"] == 4
        ratio = rows.loc[("completion", task, "mean_of_ratios")]
        sv = prim["savings"]["overall" if task == "overall" else "per_task"]
        assert ratio["estimate"] == pytest.approx((sv if task == "overall" else sv[task])["mean"])
        assert np.isnan(ratio["p"])  # the paper's estimand has no test of its own
    # Holm rows only for the tasks (4 tests adjusted), never for the single overall test
    holm = df[df["estimator"].str.endswith("_holm")]
    assert set(holm["task"]) == set(stats["study"]["tasks"])
    assert (holm["p"].to_numpy() >= df.loc[holm.index - 1, "p"].to_numpy() - 1e-12).all()
    # the robustness check has its own rows (one trial timed out)
    assert (df["section"] == "completion_excluding_incomplete").any()
    manifest = read_manifest(out)
    assert manifest is not None
    assert "stats.csv" in manifest.files
