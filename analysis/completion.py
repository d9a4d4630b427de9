"""Completion times and percentage savings (paper Figs. 7–10, §V; DESIGN §7).

- Completion time of a comparison trial is its logged duration (start event to complete /
  abort event) from the ingest ``trials`` table.
- A trial that did not complete (time-out or abort) is, in the primary analysis, kept at its
  recorded duration: a lower bound on the time it would have taken (a right-censored value
  analysed at the time-out). The sensitivity analysis excludes those trials.
- Percentage saving of a subject in a task = (mean unassisted − mean assisted) / mean
  unassisted; the task figure is the mean over subjects; the overall figure the unweighted mean
  of the task figures (DESIGN §7: this is how the paper's overall figure follows from its four
  task figures). This is the paper's *unpaired* estimand: it compares the two modes' means.
- *Paired* saving (DESIGN §8), where the comparison trials come in pairs (``pair_id``: the
  same start pose and operator random streams in both modes, synthetic studies only): the saving
  of a pair is (unassisted − assisted) / unassisted of its two runs; a subject's figure in a
  task is the mean over its pairs, the task figure the mean over subjects and the overall figure
  the unweighted mean of the task figures, as above. Pairs missing a member are left out.
- *Damped time* of a run (DESIGN §3.3): the seconds its replay spent with the WMRA's weighted
  manipulability w = sqrt(det(J W⁻¹ Jᵀ)) below w0, where the USF damping λ² = k0 (1 − w/w0)²
  is on and passes little of the commanded rotation near a singularity. It is read from the
  replay frames' ``damping`` column (λ² > 0 exactly when w < w0, so the threshold the replay
  ran with is the one counted, without the analysis restating w0), one frame = 1 / rate_hz.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from preshape.analysis.errors import AnalysisError

__all__ = [
    "COMPLETION_COLUMNS",
    "DESIGN_COLUMNS",
    "completion_table",
    "damped_seconds",
    "damped_summary",
    "overall_saving",
    "pair_table",
    "paired_savings",
    "start_balance",
    "subject_savings",
    "task_order",
    "task_savings",
]

#: The design columns of a synthetic study (null for recordings of people, or older tables).
DESIGN_COLUMNS = ["pair_id", "start_error_deg", "start_error_other_deg"]
COMPLETION_COLUMNS = [
    "subject", "task", "mode", "trial_id", "duration_s", "completed", *DESIGN_COLUMNS,
]  # fmt: skip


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
    trials = trials.assign(**{c: None for c in DESIGN_COLUMNS if c not in trials.columns})
    compare = trials.loc[trials["phase"] == "compare", COMPLETION_COLUMNS].copy()
    compare["pair_id"] = compare["pair_id"].astype(object).where(compare["pair_id"].notna(), None)
    for c in DESIGN_COLUMNS[1:]:
        compare[c] = pd.to_numeric(compare[c], errors="coerce").astype(float)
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


def damped_seconds(frames: pd.DataFrame, rate_hz: float) -> pd.Series:
    """Per trial, the seconds its replay spent damped near a singularity (module docstring).

    Args:
        frames: replay frames with ``trial_id`` and ``damping`` (λ² per frame).
        rate_hz: the control rate: each frame lasts 1 / rate_hz.

    Returns:
        damped_s indexed by trial_id (sorted); NaN damping counts as not damped.

    Raises:
        AnalysisError: the rate is not finite and positive.
    """
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise AnalysisError(f"replay frames: damped time needs a positive rate_hz, got {rate_hz}")
    damped = pd.to_numeric(frames["damping"], errors="coerce").to_numpy(float) > 0
    ids = frames["trial_id"]
    if isinstance(ids.dtype, pd.CategoricalDtype):  # read_frames: sorted categories, no strings
        present = ids.cat.remove_unused_categories()
        names = present.cat.categories.astype(str)
        codes = present.cat.codes.to_numpy()
        n = np.bincount(codes[damped], minlength=len(names)).astype(np.int64)
        per_trial = pd.Series(n, index=pd.Index(names))
    else:
        counts = pd.Series(damped.astype(np.int64), index=ids.astype(str).to_numpy())
        per_trial = counts.groupby(level=0, sort=True).sum()
    return (per_trial / float(rate_hz)).rename("damped_s").rename_axis("trial_id")


def damped_summary(completion: pd.DataFrame, tasks: Sequence[str]) -> dict[str, object]:
    """Damped time (column ``damped_s``) per mode, per task and mode, and the longest run.

    Runs without a replay (NaN damped_s) are left out of the means and counted apart.
    """

    def block(g: pd.DataFrame) -> dict[str, object]:
        x = g["damped_s"].to_numpy(float)
        x = x[np.isfinite(x)]
        return {
            "n_runs": int(x.size),
            "n_damped_runs": int((x > 0).sum()),
            "mean_s": float(x.mean()) if x.size else None,
            "max_s": float(x.max()) if x.size else None,
            "total_s": float(x.sum()),
        }

    modes = ("unassisted", "assisted")
    have = completion[np.isfinite(completion["damped_s"].to_numpy(float))]
    longest = None
    if len(have):
        r = have.sort_values(["damped_s", "trial_id"], ascending=[False, True]).iloc[0]
        longest = {
            "trial_id": str(r["trial_id"]),
            "subject": str(r["subject"]),
            "task": str(r["task"]),
            "mode": str(r["mode"]),
            "pair_id": r["pair_id"] if isinstance(r["pair_id"], str) else None,
            "damped_s": float(r["damped_s"]),
            "duration_s": float(r["duration_s"]),
        }
    return {
        "n_without_replay": int(len(completion) - len(have)),
        "per_mode": {m: block(completion[completion["mode"] == m]) for m in modes},
        "per_task": {
            t: {
                m: block(completion[(completion["task"] == t) & (completion["mode"] == m)])
                for m in modes
            }
            for t in tasks
        },
        "longest": longest,
    }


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
    # imported here: the report page reads this module's tables without scipy.stats (~1.3 s)
    from scipy import stats as sps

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


def pair_table(completion: pd.DataFrame) -> pd.DataFrame:
    """One row per complete pair: subject, task, pair_id, both durations, completion, saving.

    A pair needs exactly one unassisted and one assisted run of the same subject and task; other
    groups of a ``pair_id`` (a member missing, or ids repeated) are left out.
    """
    columns = [
        "subject", "task", "pair_id", "duration_unassisted_s", "duration_assisted_s",
        "completed_unassisted", "completed_assisted", "start_error_deg", "saving",
    ]  # fmt: skip
    paired = completion[completion["pair_id"].notna()]
    rows = []
    for (subject, task, pair), g in paired.groupby(["subject", "task", "pair_id"], sort=True):
        u, a = g[g["mode"] == "unassisted"], g[g["mode"] == "assisted"]
        if len(u) != 1 or len(a) != 1:
            continue
        du, da = float(u["duration_s"].iloc[0]), float(a["duration_s"].iloc[0])
        rows.append(
            {
                "subject": str(subject),
                "task": str(task),
                "pair_id": str(pair),
                "duration_unassisted_s": du,
                "duration_assisted_s": da,
                "completed_unassisted": bool(u["completed"].iloc[0]),
                "completed_assisted": bool(a["completed"].iloc[0]),
                "start_error_deg": float(u["start_error_deg"].iloc[0]),
                "saving": (du - da) / du,
            }
        )
    return pd.DataFrame(rows, columns=columns)


def paired_savings(completion: pd.DataFrame, tasks: Sequence[str]) -> dict[str, object]:
    """The paired saving per task and overall (module docstring), with t-based 95 % CIs.

    Returns:
        ``{"n_pairs", "per_task": {task: {n_pairs, n_subjects, mean, se, ci_low, ci_high}},
        "overall": {...}}``; empty counts and None estimates when the study has no pairs.
    """
    pairs = pair_table(completion)
    per_subject = (
        pairs.groupby(["subject", "task"], sort=True)["saving"]
        .mean()
        .rename("saving")
        .reset_index()
        if len(pairs)
        else pd.DataFrame(columns=["subject", "task", "saving"])
    )
    per_task: dict[str, dict[str, float | int | None]] = {}
    for task in tasks:
        ci = _mean_ci(per_subject.loc[per_subject["task"] == task, "saving"].to_numpy(float))
        per_task[task] = {"n_pairs": int((pairs["task"] == task).sum()), **ci}
    means = [v["mean"] for v in per_task.values() if v["mean"] is not None]
    wide = per_subject.pivot(index="subject", columns="task", values="saving").reindex(
        columns=list(tasks)
    )
    complete = wide.dropna()
    ci = _mean_ci(complete.mean(axis=1).to_numpy(float))
    overall = {
        "mean": float(np.mean(means)) if means and len(means) == len(tasks) else None,
        "n_subjects_all_tasks": len(complete),
        "ci_low": ci["ci_low"],
        "ci_high": ci["ci_high"],
        "se": ci["se"],
    }
    return {"n_pairs": len(pairs), "per_task": per_task, "overall": overall}


def start_balance(completion: pd.DataFrame, tasks: Sequence[str]) -> dict[str, object]:
    """Mean start error (to the task's first target, and to the nearest other configuration)
    per task and mode: with paired starts the two modes' means are equal by design."""
    out: dict[str, object] = {}
    for task in tasks:
        g = completion[completion["task"] == task]
        out[task] = {
            mode: {
                "n": int((g["mode"] == mode).sum()),
                "mean_start_error_deg": _finite_mean(g.loc[g["mode"] == mode, "start_error_deg"]),
                "mean_start_error_other_deg": _finite_mean(
                    g.loc[g["mode"] == mode, "start_error_other_deg"]
                ),
            }
            for mode in ("unassisted", "assisted")
        }
    return out


def _finite_mean(values: pd.Series) -> float | None:
    x = pd.to_numeric(values, errors="coerce").to_numpy(float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None
