"""The report's figures, re-made from this run's analysis outputs (paper Figs. 6–10 and more).

Every figure reads the analysis outputs (``stats.json`` and ``tables/*.csv``) and, for the
example trial only, the replay run's frames; each shows every subject and its caption says what
the error bars are. Within-subject contrasts (assisted vs unassisted, per task) carry
Cousineau–Morey within-subject standard errors on the across-subject summary. Files are written
as PNG and PDF with fixed bytes (:mod:`analysis.style`); ``figures/figures.json`` lists them with
their captions for the report and the files behind each (``data``: the CSVs of the plotted
numbers). Figures of a synthetic study carry a "simulated subjects" mark. The forest plot marks
the paper's reported savings (display only: they enter no computation). Single-trial figures
(``figures/trials/<trial>.png``, the replay figure of :mod:`replay.figure`) are drawn for a
chosen few trials by default, for all on request.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from preshape.analysis.csv_tables import csv_text, read_csv
from preshape.analysis.errors import AnalysisError
from preshape.analysis.loading import read_frames
from preshape.analysis.manifest import MANIFEST, FigureInfo, read_manifest, trial_figure_name
from preshape.analysis.paper_reported import (
    PAPER_REPORTED_OVERALL_SAVING_PCT,
    PAPER_REPORTED_SAVING_PCT,
)
from preshape.analysis.style import (
    COLORS,
    MODE_COLORS,
    SIMULATED_MARK,
    figure_style,
    save_figure,
    task_label,
)
from preshape.analysis.within import cousineau_morey_se
from preshape.io import (
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    contained,
    remove_owned,
    safe_component,
)
from preshape.tables import obs_columns

if TYPE_CHECKING:
    from preshape.model import GraspConfigurations

__all__ = [
    "FigureInfo",
    "draw_all_figures",
    "draw_figures",
    "draw_trial_figures",
    "read_manifest",
    "select_trials",
    "trial_figure_name",
]

MODES = ("unassisted", "assisted")
#: the files of one trial under ``figures/trials/``: figure, its PDF, its frames and its page
TRIAL_FILE_SUFFIXES = (".png", ".pdf", ".csv", ".html")


def _offsets(n: int, width: float) -> np.ndarray:
    """Deterministic horizontal spread of n points within ±width/2 (no random jitter)."""
    return np.zeros(1) if n <= 1 else np.linspace(-width / 2, width / 2, n)


def _se(x: np.ndarray) -> float:
    return float(np.std(x, ddof=1) / np.sqrt(x.size)) if x.size > 1 else np.nan


def _fig_detection(
    stats: dict[str, Any], detection: pd.DataFrame, out: Path, mark: str | None
) -> FigureInfo:
    names = stats["study"]["configurations"]
    subjects = stats["study"]["subjects"]
    fig, axes = plt.subplots(1, 2, figsize=(7.2, 3.0), sharey=True)
    width = 0.8 / max(1, len(names))
    window = stats["detection"].get("window_frames")
    first = detection[["frames_to_detection", "censored"]].to_numpy()
    stable = detection[["frames_to_stable_detection", "stable_censored"]].to_numpy()
    same = bool(len(detection)) and bool((first == stable).all())
    for ax, col, cens, label in (
        (axes[0], "frames_to_detection", "censored", "first detection"),
        (axes[1], "frames_to_stable_detection", "stable_censored", "stable detection"),
    ):
        for j, name in enumerate(names):
            xs = np.arange(len(subjects)) + (j - (len(names) - 1) / 2) * width
            for x, subject in zip(xs, subjects, strict=True):
                g = detection[
                    (detection["subject"] == subject) & (detection["configuration"] == name)
                ]
                det_v = g.loc[~g[cens].astype(bool), col].to_numpy(float)
                cen_v = g.loc[g[cens].astype(bool), col].to_numpy(float)
                if det_v.size:
                    ax.bar(x, det_v.mean(), width * 0.9, color=COLORS[j], alpha=0.35,
                           label=name if subject == subjects[0] else None)  # fmt: skip
                    ax.errorbar(x, det_v.mean(), yerr=_se(det_v), color=COLORS[j], fmt="none")
                    ax.plot(x + _offsets(det_v.size, width * 0.6), det_v, ".", ms=2.5,
                            color=COLORS[j])  # fmt: skip
                if cen_v.size:
                    ax.plot(x + _offsets(cen_v.size, width * 0.6), cen_v, "^", ms=3.5,
                            mfc="none", color=COLORS[j],
                            label="never (at trial length)" if j == 0 else None)  # fmt: skip
        ax.set_xticks(np.arange(len(subjects)), subjects)
        ax.set_title(f"Frames to {label}")
        ax.set_xlabel("subject")
        if window:  # the window must fill before any intention is decided: the floor
            ax.axhline(window, color="#555555", lw=0.7, ls=":",
                       label=f"window W = {window} frames (earliest possible)")  # fmt: skip
    if same:  # the data, not the drawing: say so on the panel that repeats the other
        axes[1].text(0.5, 0.5, "equal to the first detection in every trial:\nno intention "
                     "was lost once it was right", transform=axes[1].transAxes, ha="center",
                     va="center", fontsize=6.5, color="#333333",
                     bbox={"facecolor": "white", "edgecolor": "#999999", "lw": 0.5})  # fmt: skip
    axes[0].set_ylabel("frames (online Viterbi runs)")
    handles, labels = axes[0].get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=True))
    fig.legend(uniq.values(), uniq.keys(), frameon=False, loc="upper center", ncol=4,
               bbox_to_anchor=(0.5, 1.0))  # fmt: skip
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.9))
    stem = out / "fig6_frames_to_detection"
    files = save_figure(fig, stem, mark)
    caption = (
        "Frames until the windowed intention equals the true target, per subject and "
        "configuration, test trials (the paper's Fig. 6). Left: first correct frame; right: "
        "first frame from which it stays correct. Bars: mean over the detected trials; error "
        "bars: ±1 standard error over those trials; dots: single trials; open triangles: trials "
        "never detected, drawn at their length (right-censored, not in the mean); dotted: the "
        "window W, the fewest frames any detection can take."
        + (
            " In this run the intention never left the target once it was right, so the two "
            "panels hold the same numbers (the right one says so)."
            if same
            else ""
        )
    )
    return FigureInfo(
        stem.name,
        "Frames to detection (Fig. 6)",
        caption,
        tuple(f.name for f in files),
        ("tables/detection.csv",),
    )


def _fig_task(
    stats: dict[str, Any],
    completion: pd.DataFrame,
    task: str,
    number: int,
    out: Path,
    mark: str | None,
) -> FigureInfo:
    subjects = stats["study"]["subjects"]
    g = completion[completion["task"] == task]
    subjects = [s for s in subjects if (g["subject"] == s).any()]
    fig, ax = plt.subplots(figsize=(6.0, 2.8))
    width = 0.38
    means = np.full((len(subjects), 2), np.nan)
    points: list[tuple[np.ndarray, np.ndarray]] = []  # every trial's (x, time), for the limits
    for j, mode in enumerate(MODES):
        xs = np.arange(len(subjects)) + (j - 0.5) * width
        for i, (x, subject) in enumerate(zip(xs, subjects, strict=True)):
            c = g[(g["subject"] == subject) & (g["mode"] == mode)]
            v = c["duration_s"].to_numpy(float)
            if not v.size:
                continue
            means[i, j] = v.mean()
            ax.bar(x, v.mean(), width * 0.9, color=MODE_COLORS[mode], alpha=0.45,
                   label=mode if i == 0 else None)  # fmt: skip
            ax.errorbar(x, v.mean(), yerr=_se(v), color="black", fmt="none", lw=0.8)
            done = c["completed"].astype(bool).to_numpy()
            offs = _offsets(v.size, width * 0.6)
            points.append((x + offs, v))
            ax.plot((x + offs)[done], v[done], ".", ms=2.5, color="black")
            if (~done).any():
                ax.plot((x + offs)[~done], v[~done], "x", ms=3.5, color="#D55E00",
                        label="did not complete (at time-out)")  # fmt: skip
    complete = means[np.isfinite(means).all(axis=1)]
    labelled = [s for s, row in zip(subjects, means, strict=True) if np.isfinite(row).all()]
    x_all = len(subjects) + 0.5
    summary_top = 0.0  # the top of the mean-of-subjects bars with their error bars
    if len(complete) >= 2:
        se_within = cousineau_morey_se(complete)
        summary_top = float(np.nanmax(complete.mean(axis=0) + np.nan_to_num(se_within)))
        for j, mode in enumerate(MODES):
            x = x_all + (j - 0.5) * width
            ax.bar(x, complete[:, j].mean(), width * 0.9, color=MODE_COLORS[mode], alpha=0.9)
            ax.errorbar(x, complete[:, j].mean(), yerr=se_within[j], color="black", fmt="none")
        # each subject: its two means as points joined by a thin line, labelled at the right
        xs = x_all + np.array([-0.5, 0.5]) * width
        for subject, row in zip(labelled, complete, strict=True):
            ax.plot(xs, row, "-o", color="#444444", lw=0.6, ms=2.2, zorder=3)
            ax.annotate(subject, (xs[1], row[1]), xytext=(4, 0), textcoords="offset points",
                        fontsize=5, va="center", color="#444444")  # fmt: skip
    _robust_limits(ax, points, summary_top)
    ax.set_xticks([*range(len(subjects)), x_all], [*subjects, "mean of\nsubjects"])
    ax.set_ylabel("completion time (s)")
    ax.set_title(f"Task {task_label(task)}")
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=True))
    ax.legend(uniq.values(), uniq.keys(), frameon=False, loc="upper left",
              bbox_to_anchor=(1.01, 1.0))  # fmt: skip
    fig.tight_layout()
    # task names come from logs: one path component, cut (with a hash) so the stem, its
    # ".png" and ".pdf" stay within safe_name's 128 characters
    prefix = f"fig{number}_"
    stem = contained(out, prefix + safe_component(task, max_len=128 - len(prefix) - len(".png")))
    files = save_figure(fig, stem, mark)
    caption = (
        f"Completion time of task {task_label(task)}, unassisted vs intention-based "
        "assistance, per subject "
        f"(the paper's Fig. {number} re-made). Per subject: bars are the mean over that "
        "subject's trials, error bars ±1 standard error over those trials, dots single trials "
        "(crosses: did not complete, drawn at the time-out). Right: mean of the subject means "
        "with Cousineau–Morey within-subject standard errors (the error relevant to the "
        "within-subject mode contrast); each subject's two means are points joined by a line, "
        "labelled with the subject. The axis ends above the bulk of the trials: a trial beyond "
        "Q3 + 3 IQR of the task's times is drawn as a triangle at the top edge, labelled with "
        "its time (robust limits, not a log axis, so the bars keep their zero)."
    )
    return FigureInfo(stem.name, f"Completion time: {task_label(task)} (Fig. {number})", caption,
                      tuple(f.name for f in files),
                      ("tables/completion_times.csv", "tables/savings.csv"))  # fmt: skip


def _robust_limits(
    ax: Any, points: list[tuple[np.ndarray, np.ndarray]], summary_top: float
) -> None:
    """A y axis set by the bulk of the trials, not by one outlier: trials above Q3 + 3 IQR of
    the task's times (and above the mean-of-subjects bars, ``summary_top``) are drawn as
    triangles at the top edge, where they stand, with their time written beside; a subject's
    bar they lift is cut at the edge."""
    if not points:
        return
    xs = np.concatenate([p[0] for p in points])
    v = np.concatenate([p[1] for p in points])
    if v.size < 4:
        return
    q1, q3 = np.quantile(v, (0.25, 0.75))
    fence = q3 + 3.0 * (q3 - q1)
    far = v > fence
    if not far.any():
        return
    top = 1.12 * float(max(v[~far].max(), summary_top))
    beyond = v > top  # an outlier the bars' means already reach sets no limit of its own
    if not beyond.any():
        return
    ax.set_ylim(0.0, top)
    for k, (x, value) in enumerate(zip(xs[beyond], v[beyond], strict=True)):
        ax.plot(x, top, "^", ms=5, color="#D55E00", clip_on=False, zorder=4,
                label="beyond the axis (time written)" if k == 0 else None)  # fmt: skip
        ax.annotate(f"{value:.1f} s", (x, top), xytext=(0, -9), textcoords="offset points",
                    ha="center", fontsize=5.5, color="#D55E00")  # fmt: skip


def _forest_rows(stats: dict[str, Any]) -> pd.DataFrame:
    """The forest plot's numbers, one row per (estimator, task): saved as its CSV."""
    tasks = stats["study"]["tasks"]
    prim = stats["completion"]["primary"]
    mm = prim["mixed_model"]
    sv = prim["savings"]
    rows = []
    for task in [*tasks, "overall"]:
        overall = task == "overall"
        m = mm.get("overall") if overall else (mm.get("tasks") or {}).get(task)
        t = prim.get("paired_t_overall") if overall else prim["paired_t"].get(task)
        sa = sv["overall"] if overall else sv["per_task"].get(task)
        for estimator, r, keys in (
            ("mixed model 1 - exp(beta)", m, ("saving", "saving_ci_low", "saving_ci_high")),
            (
                "paired t on subject mean log times",
                t,
                ("saving", "saving_ci_low", "saving_ci_high"),
            ),
            ("mean of subject % savings", sa, ("mean", "ci_low", "ci_high")),
        ):
            r = r or {}
            rows.append({
                "task": task, "estimator": estimator,
                "saving": r.get(keys[0]), "ci_low": r.get(keys[1]), "ci_high": r.get(keys[2]),
                "p": r.get("p"),
            })  # fmt: skip
        paper = (
            PAPER_REPORTED_OVERALL_SAVING_PCT if overall else PAPER_REPORTED_SAVING_PCT.get(task)
        )
        rows.append({
            "task": task, "estimator": "paper reported",
            "saving": None if paper is None else paper / 100.0, "ci_low": None, "ci_high": None,
            "p": None,
        })  # fmt: skip
    return pd.DataFrame(rows, columns=["task", "estimator", "saving", "ci_low", "ci_high", "p"])


def _fig_forest(stats: dict[str, Any], out: Path, mark: str | None) -> FigureInfo:
    data = _forest_rows(stats)
    csv_path = out / "forest_savings.csv"
    with atomic_path(csv_path) as tmp:
        tmp.write_text(csv_text(data), encoding="utf-8")
    tasks = [*stats["study"]["tasks"], "overall"]
    fig, ax = plt.subplots(figsize=(5.6, 0.5 * len(tasks) + 1.2))
    styles = {
        "mixed model 1 - exp(beta)": ("mixed model: 1 − exp(β)", COLORS[0], -0.24, "o"),
        "paired t on subject mean log times": (
            "paired t on subject mean log times (overall: per-subject mean over tasks)",
            COLORS[1], -0.08, "o",
        ),
        "mean of subject % savings": ("mean of subject % savings", COLORS[2], 0.08, "o"),
        "paper reported": ("paper reported (no CI published)", "black", 0.24, "D"),
    }  # fmt: skip
    for estimator, (label, color, dy, marker) in styles.items():
        first = True
        for i, task in enumerate(tasks):
            r = data[(data["task"] == task) & (data["estimator"] == estimator)]
            if r.empty or pd.isna(r["saving"].iloc[0]):
                continue
            est, lo, hi = (r[c].iloc[0] for c in ("saving", "ci_low", "ci_high"))
            y = len(tasks) - 1 - i + dy
            if not pd.isna(lo) and not pd.isna(hi):
                ax.plot([100 * lo, 100 * hi], [y, y], "-", color=color, lw=1.2)
            ax.plot(
                100 * est,
                y,
                marker,
                color=color,
                ms=4 if marker == "o" else 4.5,
                mfc=color if marker == "o" else "none",
                label=label if first else None,
            )
            first = False
    ax.axvline(0.0, color="black", lw=0.6)
    ax.set_yticks(range(len(tasks)), [task_label(t) for t in reversed(tasks)])
    ax.set_xlabel("time saving with assistance (%)")
    ax.grid(axis="x", color="#dddddd", lw=0.5)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(frameon=False, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=1)
    fig.tight_layout()
    stem = out / "forest_savings"
    files = save_figure(fig, stem, mark)
    caption = (
        "Time saving with assistance per task and overall, three estimators: the mixed model "
        "on log time (saving = 1 − exp(β), 95 % CI from the Wald statistic referred to t with "
        "n_subjects − 1 df), the paired t test on subject mean log times (95 % t CI; overall: "
        "the subject-level test on each subject's mean log ratio over the tasks), and the "
        "paper's estimand, the mean over subjects of the percentage saving (95 % t CI over "
        "subjects). Lines are 95 % confidence intervals. Open diamonds: the savings the paper "
        "reported (copied for comparison, no interval was published)."
    )
    return FigureInfo(stem.name, "Savings with confidence intervals", caption,
                      tuple(f.name for f in files),
                      ("figures/forest_savings.csv", "stats.json"))  # fmt: skip


def _fig_recognition(recognition: pd.DataFrame, out: Path, mark: str | None) -> FigureInfo:
    fig, axes = plt.subplots(1, 2, figsize=(7.2, 3.0), sharey=True)
    for ax, curve, title in (
        (axes[0], "since_start", "Test trials: time since the start"),
        (axes[1], "since_change", "Change trials: time since the change"),
    ):
        r = recognition[recognition["curve"] == curve]
        groups = sorted(set(r["group"]) - {"all"})
        for k, group in enumerate([*groups, "all"]):
            g = r[r["group"] == group]
            if g.empty:
                continue
            # A fraction of one or two running trials says little: stop where few remain.
            g = g[g["n_at_risk"] >= max(3, 0.1 * int(g["n_at_risk"].max()))]
            color = "black" if group == "all" else MODE_COLORS.get(group, COLORS[k % len(COLORS)])
            ax.step(g["t_s"], g["fraction_right"], where="post", color=color,
                    lw=1.6 if group == "all" else 1.0, label=group)  # fmt: skip
        ax.set_title(title)
        ax.set_xlabel("time (s)")
        ax.set_ylim(-0.02, 1.02)
        if not r.empty:  # below the panel: never over a curve
            ax.legend(frameon=False, loc="upper center", bbox_to_anchor=(0.5, -0.25), ncol=4)
    axes[0].set_ylabel("fraction of running trials\nwith the right intention")
    fig.tight_layout()
    stem = out / "recognition_over_time"
    files = save_figure(fig, stem, mark)
    caption = (
        "Recognition over time: among the trials still running at each time, the fraction whose "
        "decided (windowed) intention equals the true target; undecided counts as not right. "
        "Left: test trials by target, from the trial start; right: comparison trials with a "
        "change of target, from the change, by mode. Each curve is drawn while at least 10 % of "
        "its trials (and at least 3) are still running. No error bars: every trial is counted "
        "in the fraction."
    )
    return FigureInfo(
        stem.name,
        "Recognition over time",
        caption,
        tuple(f.name for f in files),
        ("tables/recognition.csv",),
    )


def _true_target(t: np.ndarray, names: list[str], ex: dict[str, Any]) -> np.ndarray | None:
    """The true target's index at each time of the example trial: its target, then the target
    it changed to from the change time on (None when the target is not a configuration)."""
    if ex.get("target") not in names:
        return None
    truth = np.full(t.shape, float(names.index(ex["target"])))
    change, ct = ex.get("change_to"), ex.get("change_time_s")
    if change in names and ct is not None:
        truth[t >= float(ct)] = float(names.index(change))
    return truth


def _fig_example(
    stats: dict[str, Any], replay_frames: Path, out: Path, mark: str | None
) -> FigureInfo | None:
    ex = stats.get("example_trial")
    if not ex:
        return None
    names = stats["study"]["configurations"]
    cols = ["t_s", *obs_columns(len(names)), "online_state", "intention", "assist_active"]
    f = read_frames(replay_frames, cols, [ex["trial_id"]])
    if f.empty:
        raise AnalysisError(f"{replay_frames}: no frames for the example trial {ex['trial_id']}")
    with atomic_path(out / "example_trial.csv") as tmp:
        tmp.write_text(csv_text(f[["trial_id", *cols]]), encoding="utf-8")
    t = f["t_s"].to_numpy(float)
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(7.2, 3.6), sharex=True)
    for j, name in enumerate(names):
        ax0.plot(t, f[f"obs_{j}"], color=COLORS[j], label=f"z · C ({name})")
    ax0.set_ylabel("observation (eq. 1)")
    ax0.legend(frameon=False, loc="upper left", fontsize=6, bbox_to_anchor=(1.01, 1.0))
    ax1.step(t, f["online_state"], where="post", color="#999999", lw=0.8, label="online state")
    ax1.step(t, f["intention"], where="post", color="black", lw=1.2, label="windowed intention")
    active = f["assist_active"].fillna(False).astype(bool).to_numpy()
    if active.any():
        ax1.fill_between(t, -1.4, len(names) - 0.6, where=active, step="post", color=COLORS[0],
                         alpha=0.12, lw=0, label="assistance active")  # fmt: skip
    ct = ex.get("change_time_s")
    truth = _true_target(t, names, ex)
    if truth is not None:
        ax1.step(t, truth, where="post", color=COLORS[2], lw=1.0, ls="--", label="true target")
    for ax in (ax0, ax1):
        if ct is not None:
            ax.axvline(ct, color=COLORS[3], lw=0.8, ls="--")
    ax1.set_yticks([-1, *range(len(names))], ["undecided", *names])
    ax1.set_xlabel("time since the trial start (s)")
    ax1.legend(frameon=False, loc="upper left", fontsize=6, bbox_to_anchor=(1.01, 1.0))
    ax0.set_title(f"Example trial {ex['trial_id']} ({task_label(ex['task'])}, {ex['mode']})")
    fig.tight_layout()
    stem = out / "example_trial"
    files = save_figure(fig, stem, mark)
    caption = (
        f"One replayed trial ({ex['why']}): the observations z·C_j of eq. 1 (top), the online "
        "Viterbi state and the windowed intention (bottom), shaded where the scaling was "
        "applied; green dashed: the true target (after the change, the new one); the vertical "
        "dashed line marks the requested change of target, if any."
    )
    return FigureInfo(
        stem.name,
        "An example trial",
        caption,
        tuple(f.name for f in files),
        ("figures/example_trial.csv",),
    )


def _default_trials(stats: dict[str, Any], comp: pd.DataFrame, det: pd.DataFrame) -> set[str]:
    """The default selection: the trials a reader opens first (analyze's
    ``highlighted_trials``: the most influential pair, the longest trial, the most damped one,
    with their pair partners), the example trial, per task and mode the trial of median
    completion time, and up to two trials each that never detected the target or did not
    complete."""
    chosen: set[str] = set()
    for h in stats.get("highlighted_trials") or []:
        chosen.add(str(h["trial_id"]))
        if h.get("partner"):
            chosen.add(str(h["partner"]))
    ex = (stats.get("example_trial") or {}).get("trial_id")
    if ex:
        chosen.add(str(ex))
    for _, g in comp.groupby(["task", "mode"], sort=True):
        g = g.sort_values(["duration_s", "trial_id"])
        chosen.add(str(g["trial_id"].iloc[(len(g) - 1) // 2]))
    chosen.update(sorted(det.loc[det["censored"].astype(bool), "trial_id"])[:2])
    chosen.update(sorted(comp.loc[~comp["completed"].astype(bool), "trial_id"])[:2])
    return chosen


def select_trials(stats: dict[str, Any], out_dir: Path, which: str) -> list[str]:
    """The trials whose single-trial figures are drawn.

    ``which``: ``"default"`` (:func:`_default_trials`); ``"all"`` — every test and comparison
    trial; ``"none"``; or a comma-separated list of trial ids, drawn beside the default ones
    (``make report TRIALS=ID`` adds a figure, it does not take the default ones away). The
    result is sorted and deterministic.
    """
    tables = out_dir / "tables"
    comp = read_csv(tables / "completion_times.csv")
    det = read_csv(tables / "detection.csv")
    known = sorted(set(comp["trial_id"]) | set(det["trial_id"]))
    if which == "none":
        return []
    if which == "all":
        return known
    chosen = _default_trials(stats, comp, det)
    if which != "default":
        wanted = [w.strip() for w in which.split(",") if w.strip()]
        unknown = [w for w in wanted if w not in set(known)]
        if unknown:
            raise AnalysisError(
                f"--trials: {', '.join(unknown)} not among the {len(known)} test and comparison "
                "trials of this report"
            )
        chosen.update(wanted)
    return sorted(chosen & set(known))


def _study_tolerance(stats: dict[str, Any]) -> float | None:
    """The orientation tolerance of a synthetic study, from its study file (None otherwise)."""
    if not stats["study"]["synthetic"]:
        return None
    from preshape.datasets import DatasetError, load_study

    try:
        return float(load_study(str(stats["study"]["name"]), bundled=True).tolerance_deg)
    except DatasetError:  # a study not among datasets/studies: no tolerance line
        return None


@dataclass(frozen=True)
class _TrialFigure:
    """What drawing one trial's figure reads: everything but its frames, which the drawing
    process reads itself (a worker process is sent this, not the frames)."""

    trial_id: str
    frames_path: Path
    columns: tuple[str, ...]
    configurations: GraspConfigurations
    info: dict[str, Any]
    replay_mode: str
    rate_hz: float
    mark: str | None
    tolerance_deg: float | None
    path: Path


def _draw_trial_figure(job: _TrialFigure) -> bool:
    """Draw one trial's figure (atomically); False when the run holds no frames of it."""
    from preshape.replay.figure import trial_figure
    from preshape.replay.types import TrialResult
    from preshape.replay.wmra import W0

    f = read_frames(job.frames_path, list(job.columns), [job.trial_id])
    if f.empty:
        return False
    frames = {c: f[c].to_numpy() for c in f.columns if c != "trial_id"}
    duration = float(len(f)) / job.rate_hz
    res = TrialResult(job.trial_id, "ok", None, job.replay_mode, None, duration, len(f), frames)
    pdf = job.path.with_suffix(".pdf")
    with atomic_path(job.path, suffix=".png") as tmp, atomic_path(pdf, suffix=".pdf") as tmp_pdf:
        trial_figure(
            res, job.configurations, job.info, tmp, w0=W0, mark=job.mark,
            tolerance_deg=job.tolerance_deg, pdf_path=tmp_pdf,
        )  # fmt: skip
    # the frames behind the figure, for the trial's page
    atomic_write_text(job.path.with_suffix(".csv"), csv_text(f))
    return True


def _trial_figure_jobs(
    out_dir: Path, replay_dir: Path, tables_dir: Path, which: str
) -> tuple[list[str], list[_TrialFigure]]:
    """The trials selected (:func:`select_trials`) and the figures to draw of them, in order.

    Figures of trials not selected are removed, so the report links exactly those drawn.
    """
    from preshape.replay.errors import ReplayError
    from preshape.replay.tables_io import load_configurations

    stats = json.loads((out_dir / "stats.json").read_text(encoding="utf-8"))
    ids = select_trials(stats, out_dir, which)
    folder = contained(out_dir, "figures", "trials")
    folder.mkdir(parents=True, exist_ok=True)
    keep = {trial_figure_name(t)[: -len(".png")] for t in ids}
    remove_owned(  # a trial's figure, PDF, frames and page: only those the manifest lists
        old
        for old in sorted(folder.iterdir())
        if old.suffix in TRIAL_FILE_SUFFIXES and old.is_file() and old.stem not in keep
    )
    if not ids:
        return ids, []
    trials = pd.read_parquet(tables_dir / "trials.parquet")
    trials = trials[trials["trial_id"].isin(ids)]
    info = {str(r["trial_id"]): r for r in trials.to_dict("records")}
    try:
        confs = load_configurations(tables_dir, ids)
    except ReplayError as exc:
        raise AnalysisError(str(exc)) from None
    run = pd.read_parquet(replay_dir / "trials.parquet", columns=["trial_id", "replay_mode"])
    modes = dict(zip(run["trial_id"].astype(str), run["replay_mode"].astype(str), strict=True))
    mark = SIMULATED_MARK if stats["study"]["synthetic"] else None
    tolerance = _study_tolerance(stats)
    frames_path = replay_dir / "frames.parquet"
    if not frames_path.is_file():
        raise AnalysisError(f"{frames_path}: file not found (run the replay first)")
    columns = tuple(c for c in pq.read_schema(frames_path).names if c not in {"trial_id", "frame"})
    rate_hz = float(stats["study"]["rate_hz"])
    jobs = []
    for tid in ids:
        if tid in confs and tid in info:
            mode = modes.get(tid, "fidelity")
            path = folder / trial_figure_name(tid)
            job = _TrialFigure(
                tid, frames_path, columns, confs[tid], info[tid], mode, rate_hz, mark,
                tolerance, path,
            )  # fmt: skip
            jobs.append(job)
    return ids, jobs


def draw_trial_figures(
    out_dir: str | Path,
    replay_dir: str | Path,
    tables_dir: str | Path,
    which: str = "default",
) -> list[str]:
    """Draw single-trial figures into ``figures/trials/`` (see :func:`select_trials`).

    Figures of trials not selected are removed, so the report links exactly those drawn.
    Returns the trial ids drawn.

    Raises:
        AnalysisError: missing inputs or an unknown trial id.
    """
    _, jobs = _trial_figure_jobs(Path(out_dir), Path(replay_dir), Path(tables_dir), which)
    return [job.trial_id for job in jobs if _draw_trial_figure(job)]


def draw_all_figures(
    out_dir: str | Path,
    replay_dir: str | Path,
    tables_dir: str | Path,
    which: str = "default",
    workers: int = 1,
) -> tuple[list[FigureInfo], list[str]]:
    """The study figures (:func:`draw_figures`) and the single-trial figures
    (:func:`draw_trial_figures`), drawn by ``workers`` processes: this one and ``workers − 1``
    worker processes.

    With workers, the trial figures are handed to the worker processes first (which take them
    from the first) and this process draws the study figures meanwhile, then draws itself,
    from the last, each trial figure no worker has started. Each figure is drawn by the same
    function from the same inputs in whichever process, so the files are the same bytes
    whatever ``workers`` is.

    Returns:
        The study figures' manifest entries and the trial ids whose figures were drawn.

    Raises:
        AnalysisError: missing inputs, an unknown trial id, or ``workers`` < 1.
    """
    if workers < 1:
        raise AnalysisError(f"--workers: expected at least 1, got {workers}")
    out_dir, replay_dir, tables_dir = Path(out_dir), Path(replay_dir), Path(tables_dir)
    if not (out_dir / "stats.json").is_file():
        raise AnalysisError(f"{out_dir / 'stats.json'}: not found (run `preshape analyze` first)")
    _, jobs = _trial_figure_jobs(out_dir, replay_dir, tables_dir, which)
    if workers == 1 or len(jobs) < 2:
        infos = draw_figures(out_dir, replay_dir, reuse=True)
        return infos, [job.trial_id for job in jobs if _draw_trial_figure(job)]
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawned, not forked: this process holds Arrow's thread pools
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers - 1, mp_context=context) as pool:
        futures = [pool.submit(_draw_trial_figure, job) for job in jobs]
        try:
            infos = draw_figures(out_dir, replay_dir, reuse=True)
            done: dict[int, bool] = {}
            for k in reversed(range(len(jobs))):
                if futures[k].cancel():  # not started by a worker: drawn here
                    done[k] = _draw_trial_figure(jobs[k])
            for k, fut in enumerate(futures):
                if k not in done:
                    done[k] = fut.result()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
    return infos, [job.trial_id for k, job in enumerate(jobs) if done[k]]


#: the code the study figures are drawn by: part of what decides whether they are current
_FIGURE_CODE = ("figures.py", "style.py", "within.py", "manifest.py", "paper_reported.py")
#: the analysis outputs the study figures read (besides the replay's frames of the example)
_FIGURE_INPUTS = (
    "stats.json", "tables/detection.csv", "tables/completion_times.csv", "tables/recognition.csv",
)  # fmt: skip


def _figures_key(out_dir: Path) -> str:
    """A digest of everything the study figures are a function of: the analysis outputs they
    read (stats.json names the replay's frames by their sha256), the drawing code and
    matplotlib's version. Equal keys: the figures on disk are the ones a redraw would make."""
    import hashlib

    import matplotlib

    h = hashlib.sha256(matplotlib.__version__.encode())
    for name in _FIGURE_INPUTS:
        path = out_dir / name
        h.update(name.encode() + b"\0" + (path.read_bytes() if path.is_file() else b"-"))
    for name in _FIGURE_CODE:
        h.update(name.encode() + b"\0" + (Path(__file__).parent / name).read_bytes())
    return h.hexdigest()


def _current_figures(out_dir: Path, key: str) -> list[FigureInfo] | None:
    """The study figures of ``figures/figures.json`` when they were drawn from ``key``'s inputs
    and every file is there (None: they must be drawn)."""
    path = out_dir / MANIFEST
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(doc, dict) or doc.get("inputs") != key:
            return None
        return list(read_manifest(out_dir))
    except (OSError, ValueError, KeyError, TypeError, AnalysisError):
        return None


def draw_figures(
    out_dir: str | Path, replay_dir: str | Path, *, reuse: bool = False
) -> list[FigureInfo]:
    """Draw every report figure into ``out_dir/figures`` and write ``figures/figures.json``
    (single-trial figures: :func:`draw_trial_figures`).

    Args:
        out_dir: the report directory written by ``preshape analyze``.
        replay_dir: the replay run (for the example trial's frames).
        reuse: keep the figures on disk when ``figures.json`` says they were drawn from the
            same inputs and code (:func:`_figures_key`): ``make report TRIALS=ID`` draws the
            trial's figure without redrawing the study's.

    Raises:
        AnalysisError: the analysis outputs are missing.
    """
    out_dir = Path(out_dir)
    stats_path = out_dir / "stats.json"
    if not stats_path.is_file():
        raise AnalysisError(f"{stats_path}: not found (run `preshape analyze` first)")
    key = _figures_key(out_dir)
    if reuse and (current := _current_figures(out_dir, key)) is not None:
        return current
    stats = json.loads(stats_path.read_text(encoding="utf-8"))
    tables = out_dir / "tables"

    def csv(name: str) -> pd.DataFrame:
        path = tables / f"{name}.csv"
        if not path.is_file():
            raise AnalysisError(f"{path}: not found (run `preshape analyze` first)")
        return read_csv(path)

    fig_dir = contained(out_dir, "figures")
    fig_dir.mkdir(parents=True, exist_ok=True)
    infos: list[FigureInfo] = []
    mark = SIMULATED_MARK if stats["study"]["synthetic"] else None
    with figure_style():
        infos.append(_fig_detection(stats, csv("detection"), fig_dir, mark))
        completion = csv("completion_times")
        for k, task in enumerate(stats["study"]["tasks"]):
            infos.append(_fig_task(stats, completion, task, 7 + k, fig_dir, mark))
        infos.append(_fig_forest(stats, fig_dir, mark))
        infos.append(_fig_recognition(csv("recognition"), fig_dir, mark))
        example = _fig_example(stats, Path(replay_dir) / "frames.parquet", fig_dir, mark)
        if example is not None:
            infos.append(example)
    doc = {"figures": [asdict(i) for i in infos], "inputs": key}
    atomic_write_json(fig_dir / "figures.json", doc)
    return infos
