"""Completion times and percentage savings (paper Figs. 7–10, §V; DESIGN §7).

- Completion time of a comparison trial is its logged duration (start event to complete /
  abort event) from the ingest ``trials`` table.
- A trial that did not complete (time-out or abort) is, in the primary analysis, kept at its
  recorded duration: a lower bound on the time it would have taken (a right-censored value
  analysed at the time-out). The sensitivity analysis excludes those trials.
- Percentage saving of a subject in a task = (mean unassisted − mean assisted) / mean
  unassisted; the task figure is the mean over subjects; the overall figure the unweighted mean
  of the task figures (DESIGN §7: this is how the paper's overall figure follows from its four
  task figures).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
from scipy import stats as sps

from preshape.analysis.errors import AnalysisError

__all__ = [
    "COMPLETION_COLUMNS",
    "completion_table",
    "overall_saving",
    "subject_savings",
    "task_order",
    "task_savings",
]

COMPLETION_COLUMNS = ["subject", "task", "mode", "trial_id", "duration_s", "completed"]


def task_order(tasks: Sequence[str], names: Sequence[str]) -> list[str]:
    """Tasks in the paper's order: single targets in state order, then change tasks by final target.

    For the tripod (knob, plate) this is knob, plate, plate_to_knob, knob_to_plate: Figs. 7–10.
    Unknown task names sort last, alphabetically.
    """
    rank = {n: i for i, n in enumerate(names)}
    big = len(names) + 1

    def key(task: str) -> tuple[int, int, int, str]:
        if task in rank:
            return (0, rank[task], 0, task)
        start, sep, final = task.partition("_to_")
        if sep and start in rank and final in rank:
            return (1, rank[final], rank[start], task)
        return (2, big, big, task)

    return sorted(set(tasks), key=key)


def completion_table(trials: pd.DataFrame) -> pd.DataFrame:
    """The comparison-phase trials as (subject, task, mode, trial_id, duration_s, completed).

    Raises:
        AnalysisError: a comparison trial has no finite positive duration or an unknown mode.
    """
    compare = trials.loc[trials["phase"] == "compare", COMPLETION_COLUMNS].copy()
    bad_mode = ~compare["mode"].isin(["unassisted", "assisted"])
    if bad_mode.any():
        ex = compare.loc[bad_mode, ["trial_id", "mode"]].head(3).to_dict("records")
        raise AnalysisError(f"trials: comparison trial(s) with unknown mode, e.g. {ex}")
    d = compare["duration_s"].to_numpy(float)
    bad = ~(np.isfinite(d) & (d > 0))
    if bad.any():
        ex = compare.loc[bad, ["trial_id", "duration_s"]].head(3).to_dict("records")
        raise AnalysisError(f"trials: comparison trial(s) without a positive duration_s, e.g. {ex}")
    compare["completed"] = compare["completed"].fillna(False).astype(bool)
    return compare.sort_values(["subject", "task", "mode", "trial_id"]).reset_index(drop=True)


def subject_savings(completion: pd.DataFrame, tasks: Sequence[str]) -> pd.DataFrame:
    """Per subject and task: mean times per mode, trial counts and the percentage saving.

    A subject without trials in one of the two modes of a task gets a NaN saving (it cannot be
    computed) and is left out of that task's mean.
    """
    rows = []
    for subject in sorted(completion["subject"].unique()):
        for task in tasks:
            g = completion[(completion["subject"] == subject) & (completion["task"] == task)]
            u = g.loc[g["mode"] == "unassisted", "duration_s"].to_numpy(float)
            a = g.loc[g["mode"] == "assisted", "duration_s"].to_numpy(float)
            mu = float(u.mean()) if u.size else np.nan
            ma = float(a.mean()) if a.size else np.nan
            rows.append(
                {
                    "subject": str(subject),
                    "task": task,
                    "n_unassisted": int(u.size),
                    "n_assisted": int(a.size),
                    "mean_unassisted_s": mu,
                    "mean_assisted_s": ma,
                    "saving": (mu - ma) / mu if u.size and a.size else np.nan,
                }
            )
    columns = ["subject", "task", "n_unassisted", "n_assisted", "mean_unassisted_s",
               "mean_assisted_s", "saving"]  # fmt: skip
    return pd.DataFrame(rows, columns=columns)


def _mean_ci(x: np.ndarray, level: float = 0.95) -> dict[str, float | int | None]:
    x = x[np.isfinite(x)]
    n = int(x.size)
    if n == 0:
        return {"n_subjects": 0, "mean": None, "se": None, "ci_low": None, "ci_high": None}
    mean = float(x.mean())
    if n < 2:
        return {"n_subjects": n, "mean": mean, "se": None, "ci_low": None, "ci_high": None}
    se = float(x.std(ddof=1) / np.sqrt(n))
    q = float(sps.t.ppf(0.5 + level / 2, n - 1))
    return {
        "n_subjects": n,
        "mean": mean,
        "se": se,
        "ci_low": mean - q * se,
        "ci_high": mean + q * se,
    }


def task_savings(
    per_subject: pd.DataFrame, tasks: Sequence[str]
) -> dict[str, dict[str, float | int | None]]:
    """Per task: the mean saving over subjects with its t-based 95 % CI over subjects."""
    return {
        task: _mean_ci(per_subject.loc[per_subject["task"] == task, "saving"].to_numpy(float))
        for task in tasks
    }


def overall_saving(per_subject: pd.DataFrame, tasks: Sequence[str]) -> dict[str, object]:
    """The unweighted mean of the task savings, with a CI over the subjects' own task means.

    The point estimate is the mean of the per-task means (the paper's definition). The CI uses
    each subject's unweighted mean over the tasks where all tasks are available to them.
    """
    task_means = [
        per_subject.loc[per_subject["task"] == t, "saving"].to_numpy(float) for t in tasks
    ]
    means = [float(np.nanmean(m)) for m in task_means if np.isfinite(m).any()]
    wide = per_subject.pivot(index="subject", columns="task", values="saving").reindex(
        columns=list(tasks)
    )
    complete = wide.dropna()
    ci = _mean_ci(complete.mean(axis=1).to_numpy(float))
    return {
        "mean": float(np.mean(means)) if len(means) == len(tasks) and means else None,
        "n_tasks": len(tasks),
        "n_subjects_all_tasks": len(complete),
        "ci_low": ci["ci_low"],
        "ci_high": ci["ci_high"],
        "se": ci["se"],
    }
