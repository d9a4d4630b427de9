"""Completion-time table, task order and the paper's percentage savings, on hand-made numbers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from preshape.analysis.completion import (
    COMPLETION_COLUMNS,
    completion_table,
    overall_saving,
    pair_table,
    paired_savings,
    start_balance,
    subject_savings,
    task_order,
    task_savings,
)
from preshape.analysis.errors import AnalysisError

NAMES = ("knob", "plate")


def _compare(rows: list[tuple[str, str, str, float]]) -> pd.DataFrame:
    out = []
    for i, (subject, task, mode, d) in enumerate(rows):
        out.append(
            {"trial_id": f"{subject}-compare-{i:03d}", "subject": subject, "task": task,
             "mode": mode, "duration_s": d, "completed": True, "phase": "compare"}
        )  # fmt: skip
    return pd.DataFrame(out)


def test_task_order_is_the_papers_figure_order() -> None:
    tasks = ["knob_to_plate", "plate", "plate_to_knob", "knob"]
    assert task_order(tasks, NAMES) == ["knob", "plate", "plate_to_knob", "knob_to_plate"]
    assert task_order(["zz", "knob"], NAMES) == ["knob", "zz"]


def test_savings_by_hand() -> None:
    # S01 knob: unassisted 10, 14 (mean 12); assisted 6, 6 (mean 6): saving 0.5
    # S02 knob: unassisted 20; assisted 15: saving 0.25
    # S01 plate: unassisted 8; assisted 6: 0.25;  S02 plate: unassisted 10; assisted 9: 0.1
    table = _compare(
        [
            ("S01", "knob", "unassisted", 10.0), ("S01", "knob", "unassisted", 14.0),
            ("S01", "knob", "assisted", 6.0), ("S01", "knob", "assisted", 6.0),
            ("S02", "knob", "unassisted", 20.0), ("S02", "knob", "assisted", 15.0),
            ("S01", "plate", "unassisted", 8.0), ("S01", "plate", "assisted", 6.0),
            ("S02", "plate", "unassisted", 10.0), ("S02", "plate", "assisted", 9.0),
        ]
    )  # fmt: skip
    tasks = ["knob", "plate"]
    per = subject_savings(table, tasks)
    got = per.set_index(["subject", "task"])["saving"]
    assert got[("S01", "knob")] == pytest.approx(0.5)
    assert got[("S02", "knob")] == pytest.approx(0.25)
    assert got[("S01", "plate")] == pytest.approx(0.25)
    assert got[("S02", "plate")] == pytest.approx(0.1)
    by_task = task_savings(per, tasks)
    assert by_task["knob"]["mean"] == pytest.approx(0.375)
    assert by_task["plate"]["mean"] == pytest.approx(0.175)
    se = np.std([0.5, 0.25], ddof=1) / np.sqrt(2)
    assert by_task["knob"]["ci_high"] == pytest.approx(0.375 + sps.t.ppf(0.975, 1) * se)
    overall = overall_saving(per, tasks)
    assert overall["mean"] == pytest.approx((0.375 + 0.175) / 2)  # unweighted mean of tasks
    subject_overall = [(0.5 + 0.25) / 2, (0.25 + 0.1) / 2]
    se_o = np.std(subject_overall, ddof=1) / np.sqrt(2)
    assert overall["ci_low"] == pytest.approx(np.mean(subject_overall) - sps.t.ppf(0.975, 1) * se_o)


def test_overall_is_unweighted_even_with_unequal_trial_counts() -> None:
    rows = [("S01", "knob", "unassisted", 10.0), ("S01", "knob", "assisted", 5.0)]
    rows += [("S01", "plate", "unassisted", 10.0)] * 5 + [("S01", "plate", "assisted", 9.0)] * 5
    per = subject_savings(_compare(rows), ["knob", "plate"])
    assert overall_saving(per, ["knob", "plate"])["mean"] == pytest.approx((0.5 + 0.1) / 2)


def test_a_subject_missing_a_mode_has_no_saving_and_is_left_out() -> None:
    table = _compare(
        [("S01", "knob", "unassisted", 10.0), ("S01", "knob", "assisted", 5.0),
         ("S02", "knob", "unassisted", 10.0)]
    )  # fmt: skip
    per = subject_savings(table, ["knob"])
    assert np.isnan(per.set_index("subject").loc["S02", "saving"])
    assert task_savings(per, ["knob"])["knob"] == {
        "n_subjects": 1, "mean": 0.5, "se": None, "ci_low": None, "ci_high": None
    }  # fmt: skip


def test_completion_table_keeps_the_compare_phase_and_checks_durations() -> None:
    trials = _compare([("S01", "knob", "unassisted", 10.0), ("S01", "knob", "assisted", 5.0)])
    trials = pd.concat([trials, trials.assign(trial_id="S01-test-000", phase="test")])
    table = completion_table(trials)
    assert list(table.columns) == COMPLETION_COLUMNS
    assert table["pair_id"].isna().all()  # recordings of people: no pairs
    assert len(table) == 2
    bad = trials.assign(duration_s=[10.0, np.nan, 1.0, 1.0])
    with pytest.raises(AnalysisError, match="duration_s"):
        completion_table(bad)


def test_paired_savings_by_hand() -> None:
    rows = [
        # S01 knob: pair a 10 -> 5 (0.5), pair b 20 -> 15 (0.25): subject 0.375
        ("S01", "knob", "unassisted", 10.0, "a", 30.0), ("S01", "knob", "assisted", 5.0, "a", 30.0),
        ("S01", "knob", "unassisted", 20.0, "b", 40.0),
        ("S01", "knob", "assisted", 15.0, "b", 40.0),
        # S02 knob: one pair 8 -> 6 (0.25), and an assisted run without its twin (left out)
        ("S02", "knob", "unassisted", 8.0, "c", 20.0), ("S02", "knob", "assisted", 6.0, "c", 20.0),
        ("S02", "knob", "assisted", 1.0, "d", 25.0),
    ]  # fmt: skip
    trials = _compare([r[:4] for r in rows]).assign(
        pair_id=[r[4] for r in rows],
        start_error_deg=[r[5] for r in rows],
        start_error_other_deg=[60.0 - r[5] for r in rows],
    )
    completion = completion_table(trials)
    pairs = pair_table(completion)
    assert sorted(pairs["pair_id"]) == ["a", "b", "c"]
    got = paired_savings(completion, ["knob"])
    assert got["n_pairs"] == 3
    knob = got["per_task"]["knob"]
    assert knob["mean"] == pytest.approx((0.375 + 0.25) / 2)
    assert knob["n_subjects"] == 2
    assert got["overall"]["mean"] == pytest.approx(knob["mean"])
    # the unpaired estimand of the same trials differs: S02's stray assisted run counts there
    unpaired = task_savings(subject_savings(completion, ["knob"]), ["knob"])["knob"]["mean"]
    assert unpaired != pytest.approx(knob["mean"])
    balance = start_balance(completion, ["knob"])["knob"]
    assert balance["unassisted"]["mean_start_error_deg"] == pytest.approx(30.0)
    assert balance["assisted"]["mean_start_error_deg"] == pytest.approx(115.0 / 4)
