"""``preshape analyze``: every estimand and statistic of a study, from replay outputs and tables.

Reads the ingest tables and one replay run (nothing else) and writes, under the output
directory, ``stats.json`` (every number the report shows, deterministic, keys named after the
tasks and tests) and ``tables/{completion_times,detection,change_detection,savings,pairs,
recognition,influence}.csv`` and ``stats.csv``, the tidy table of every estimate
(:data:`STATS_CSV_COLUMNS`, :func:`tidy_stats`). Where the comparison trials come in pairs
(synthetic studies), the paired saving is reported beside the paper's unpaired estimand, with
the start-error balance of the two modes. Each saving comes with its leave-one-pair-out influence
(:mod:`analysis.influence`) and each comparison run with its time damped near a singularity
(``damped_s``). The estimands are defined in :mod:`analysis.detection` and
:mod:`analysis.completion`, the tests in :mod:`analysis.mixed_model` and :mod:`analysis.paired`.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NotRequired

import numpy as np
import pandas as pd
from tqdm import tqdm

from preshape.analysis import completion as comp
from preshape.analysis import detection as det
from preshape.analysis import influence as infl
from preshape.analysis.csv_tables import csv_text
from preshape.analysis.errors import AnalysisError
from preshape.analysis.loading import (
    ReplayRun,
    StudyTables,
    configuration_names,
    frame_columns,
    load_replay,
    load_tables,
    read_frames,
)
from preshape.analysis.mixed_model import fit_mixed_model
from preshape.analysis.paired import (
    PairedTest,
    holm,
    overall_paired_test,
    paired_test,
    task_paired_tests,
    wilcoxon_floor,
)
from preshape.analysis.provenance import provenance
from preshape.io import atomic_write_json, atomic_write_text, contained, relative_to
from preshape.tables import MODES, PHASES, START_KINDS

__all__ = [
    "RECOGNITION_STEP_S",
    "RECOGNITION_TIMES_S",
    "STATS_CSV_COLUMNS",
    "STATS_VERSION",
    "analyze",
    "highlighted_trials",
    "json_ready",
    "tidy_stats",
    "train_report_path",
    "write_csv",
]

STATS_VERSION = 1
#: Grid step of the recognition-over-time curves.
RECOGNITION_STEP_S = 0.1
#: Times at which the report tabulates the recognition curves.
RECOGNITION_TIMES_S = (0.5, 1.0, 2.0, 5.0)


def json_ready(obj: Any) -> Any:
    """``obj`` with numpy scalars as Python numbers and NaN / ±inf as None (strict JSON)."""
    if isinstance(obj, Mapping):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [json_ready(v) for v in obj.tolist()]
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        f = float(obj)
        return f if math.isfinite(f) else None
    if obj is pd.NA or obj is pd.NaT:
        return None
    return obj


def write_csv(df: pd.DataFrame, path: Path) -> None:
    """Write ``df`` as CSV (:func:`csv_text`) atomically."""
    atomic_write_text(path, csv_text(df))


def train_report_path(model_path: Path) -> Path:
    """Where ``preshape train`` writes its report for the model file ``model_path``."""
    return model_path.with_name(model_path.stem + ".train.json")


#: What a trial that is missing from the replay (or failed in it) is left out of, by phase.
_REPLAY_USE = {
    "test": "detection and recognition",
    "compare": "change detection and recognition (its completion time comes from the log)",
    "train": "nothing the analysis uses (a training trial)",
}


def _exclusions(
    trials: pd.DataFrame, replay: ReplayRun
) -> tuple[list[dict[str, object]], set[str]]:
    """Trials excluded from the replay-based estimands, and the flagged/failed inputs."""
    status = replay.trials.set_index("trial_id")
    rows: list[dict[str, object]] = []
    usable: set[str] = set()
    for tr in trials.itertuples(index=False):
        tid = str(tr.trial_id)
        if tid not in status.index:
            rows.append(
                {"trial_id": tid, "phase": tr.phase,
                 "excluded_from": _REPLAY_USE.get(str(tr.phase), "replay-based estimands"),
                 "reason": "not in the replay run"}
            )  # fmt: skip
            continue
        st = status.loc[tid]
        if str(st["status"]) != "ok":
            err = st["error"] if isinstance(st["error"], str) and st["error"] else "no message"
            rows.append(
                {"trial_id": tid, "phase": tr.phase,
                 "excluded_from": _REPLAY_USE.get(str(tr.phase), "replay-based estimands"),
                 "reason": f"replay failed: {err}"}
            )  # fmt: skip
            continue
        usable.add(tid)
    return rows, usable


def _allowed(names: Sequence[str]) -> dict[str, tuple[tuple[str, ...], bool]]:
    """Per trials column, the values of the study's design and whether null is allowed
    (a recording may not say its start kind, nor the mode of a training or test trial)."""
    return {
        "phase": (PHASES, False),
        "mode": (MODES, True),  # but a comparison trial needs one (below)
        "start_kind": (START_KINDS, True),
        "target": (tuple(names), False),
        "change_to": (tuple(names), True),
    }


def _is_null(value: object) -> bool:
    return value is None or value == "" or (isinstance(value, float) and math.isnan(value))


def _out_of_design(
    trials: pd.DataFrame, names: Sequence[str]
) -> tuple[pd.DataFrame, list[dict[str, object]]]:
    """The trials whose phase, mode, start kind, target or change target is a value the study
    does not have (a ``holiday`` phase, a target that is not a configuration), left out of
    every estimand; one row per trial and field, naming the field and the value.

    Such a trial used to vanish without a word (a phase no estimand selects) or make the whole
    analysis refuse (a target with no state index): now it is left out and said so.
    """
    rows: list[dict[str, object]] = []
    bad: set[str] = set()
    allowed = _allowed(names)
    for tr in trials.itertuples(index=False):
        for column, (values, nullable) in allowed.items():
            value = getattr(tr, column)
            may_lack = nullable and not (column == "mode" and tr.phase == "compare")
            if (may_lack and _is_null(value)) or (isinstance(value, str) and value in values):
                continue
            shown = None if _is_null(value) else str(value)
            tid = str(tr.trial_id)
            bad.add(tid)
            rows.append(
                {"trial_id": tid, "phase": str(tr.phase), "field": column, "value": shown,
                 "excluded_from": "every estimand",
                 "reason": f"{column} {shown!r} is not one of the study's ({', '.join(values)})"}
            )  # fmt: skip
    return trials[~trials["trial_id"].astype(str).isin(bad)].reset_index(drop=True), rows


#: the most a training report (``hmm.train.json``, a few KiB) may hold
_MAX_TRAINING_BYTES = 16 << 20


def _model_training(model_path: str | Path | None, replay: ReplayRun) -> Any:
    """The training report of ``--model`` (``hmm.train.json`` beside it; ``None`` when there
    is none), once the model is checked to be the one the replay used: its sha256 (with the
    replay's ``--transmat-diag`` applied, as replay applies it) must be ``run.json``'s
    ``model_sha256``. Both files are read bounded, never a FIFO or a device; the report as
    strict JSON (a key given twice is refused).

    Raises:
        AnalysisError: another model than the replay's (naming both sha256s), or a model or
            training report that cannot be read.
    """
    if model_path is None:
        return None
    from preshape.jsonio import loads_strict
    from preshape.model import GaussianHMM, ModelError
    from preshape.small_files import SmallFileError, read_small_text

    path = Path(model_path)
    try:
        hmm = GaussianHMM.load(path)
    except ModelError as exc:
        raise AnalysisError(f"--model: {exc}") from None
    overrides = replay.run.get("overrides")
    diag = overrides.get("transmat_diag") if isinstance(overrides, dict) else None
    if isinstance(diag, float) and 0.0 < diag < 1.0 and hmm.n_states > 1:
        a = np.full((hmm.n_states, hmm.n_states), (1.0 - diag) / (hmm.n_states - 1))
        np.fill_diagonal(a, diag)
        hmm = hmm.replace(transmat=a, transmat_source="given")
    used, given = replay.run.get("model_sha256"), hmm.sha256()
    if isinstance(used, str) and used != given:
        raise AnalysisError(
            f"--model {path}: sha256 {given}, but the replay {replay.root} used another model "
            f"(run.json: model_sha256 {used}, model_file {replay.run.get('model_file')}): give "
            "the model the replay used, or replay again with this one"
        )
    report = train_report_path(path)
    if not report.exists():
        return None
    try:
        return loads_strict(read_small_text(report, "training report", limit=_MAX_TRAINING_BYTES))
    except SmallFileError as exc:
        raise AnalysisError(str(exc)) from None
    except ValueError as exc:
        raise AnalysisError(f"{report}: not a training report (JSON: {exc})") from None


def _run_studies(run: Mapping[str, object]) -> set[str]:
    """The studies a replay's ``run.json`` says it replayed (empty when it does not say)."""
    study = run.get("study")
    if isinstance(study, str) and study:
        return {study}
    if isinstance(study, list):
        return {str(s) for s in study if s}
    return set()


def _check_replay(tables: StudyTables, replay: ReplayRun) -> dict[str, object]:
    """The replay run checked against the tables given; what it covers of them.

    A replay of another study (``run.json``'s study, or trials the tables do not hold) is
    refused, naming both. A replay that covers only some of the tables' trials (a phase
    subset, one trial, trials that failed) is analysed with what it has, and the count of the
    trials it lacks is returned for stats.json, the report and the terminal: completion times
    come from the logs, only the replay-based estimands (detection, recognition, damping)
    lose those trials, and a replay of the test and comparison phases alone is a normal run.

    Raises:
        AnalysisError: the replay is of another study or of other tables.
    """
    studies = set(tables.trials["study"].dropna().astype(str))
    claimed = _run_studies(replay.run)
    if claimed and not claimed <= studies:
        raise AnalysisError(
            f"{replay.root / 'run.json'}: a replay of study {', '.join(sorted(claimed))}, but "
            f"the tables {tables.root} hold study {', '.join(sorted(studies)) or '(none)'}: "
            "give the replay of these tables"
        )
    ids = set(tables.trials["trial_id"].astype(str))
    replayed = set(replay.trials["trial_id"].astype(str))
    foreign = sorted(replayed - ids)
    if foreign:
        raise AnalysisError(
            f"{replay.root / 'trials.parquet'}: {len(foreign)} of the replay's "
            f"{len(replayed)} trials are not in the tables {tables.root} (e.g. {foreign[:3]}): "
            "a replay of other tables; give the replay of these tables"
        )
    missing = tables.trials[~tables.trials["trial_id"].astype(str).isin(replayed)]
    by_phase = missing["phase"].astype(str).value_counts().sort_index()
    return {
        "n_trials_in_tables": len(ids),
        "n_trials_replayed": len(replayed),
        "n_trials_missing": len(missing),
        "missing_per_phase": {str(k): int(v) for k, v in by_phase.items()},
        "run_trial_ids": replay.run.get("trial_ids"),
        "run_phases": replay.run.get("phases"),
        "run_tables": replay.run.get("tables"),
    }


def _incomplete(completion: pd.DataFrame) -> list[dict[str, object]]:
    inc = completion[~completion["completed"]]
    return [
        {
            "trial_id": str(r.trial_id),
            "phase": "compare",
            "excluded_from": "the robustness check only (incomplete trials excluded)",
            "reason": f"did not complete (time-out or abort); kept at its {r.duration_s:.3f} s "
            "duration in the primary analysis",
        }
        for r in inc.itertuples(index=False)
    ]


def _flagged(tables: StudyTables) -> list[dict[str, object]]:
    flagged = tables.trials[tables.trials["quality_flags"].fillna("") != ""]
    out: list[dict[str, object]] = [
        {"trial_id": str(r.trial_id), "phase": str(r.phase), "flags": str(r.quality_flags)}
        for r in flagged.itertuples(index=False)
    ]
    return out


def _failed_files(tables: StudyTables) -> list[dict[str, object]]:
    rep = tables.ingest_report
    if rep.empty:
        return []
    per_file = rep[rep["topic"].isna()] if "topic" in rep.columns else rep
    # "skipped" is a log the tables already hold from an earlier ingest (content-hash cache); it
    # keeps that ingest's error, so a skipped log without one was read completely.
    error = per_file["error"] if "error" in per_file.columns else pd.Series(None, per_file.index)
    skipped_ok = (per_file["status"] == "skipped") & error.isna()
    bad = per_file[(per_file["status"] != "ok") & ~skipped_ok]
    return [
        {
            "file": str(r.file),
            "status": str(r.status),
            "error": _relative_error(getattr(r, "error", None), str(r.file)),
        }
        for r in bad.sort_values("file").itertuples(index=False)
    ]


def _relative_error(error: object, file: str) -> str | None:
    """An ingest error with the log's absolute path shown relative to the input root.

    The ingest report's ``file`` is relative to the folder ingest read, but its messages name
    the log by its absolute path (``/home/me/study/S01.mcap: ...``): in the report (and in
    stats.json, whose paths are relative) the path reads as ``S01.mcap``, whatever folder the
    logs were in on the machine that ingested them.
    """
    if not isinstance(error, str):
        return None
    marker = "/" + file
    if error.startswith("/") and marker in error:  # the usual "<path>: what was wrong"
        root = error[: error.index(marker) + 1]
        error = error.replace(root, "")
    pattern = r"(?<![^\s'\"(])/[^\s'\"()]*/" + re.escape(file)
    return re.sub(pattern, lambda m: file, error)


def _recognition(
    trials: pd.DataFrame, frames: pd.DataFrame, names: Sequence[str], rate: float
) -> tuple[pd.DataFrame, dict[str, dict[str, object]]]:
    """Recognition curves: test trials since start (per target), change trials since the change."""
    info = trials.set_index("trial_id")
    intent = dict(det.iter_trials(frames, "intention"))
    times = dict(det.iter_trials(frames, "t_s"))
    groups: dict[tuple[str, str], tuple[list, list, list]] = {}
    for tid, intention in intent.items():
        tr = info.loc[tid]
        target = names.index(str(tr["target"]))
        change = tr["change_to"]
        has_change = isinstance(change, str) and change != ""
        change_idx = names.index(change) if has_change else None
        ct = tr["change_time_s"]
        truth = det.true_targets(times[tid], target, change_idx, None if pd.isna(ct) else float(ct))
        if str(tr["phase"]) == "test" and not has_change:
            keys = [("since_start", str(tr["target"])), ("since_start", "all")]
            start = 0
        elif str(tr["phase"]) == "compare" and has_change:
            after = np.flatnonzero(truth == change_idx)
            if after.size == 0:
                continue
            keys = [("since_change", str(tr["mode"])), ("since_change", "all")]
            start = int(after[0])
        else:
            continue
        for key in keys:
            g = groups.setdefault(key, ([], [], []))
            g[0].append(intention)
            g[1].append(truth)
            g[2].append(start)
    parts = []
    summary: dict[str, dict[str, object]] = {}
    for (curve, group), (ints, truths, starts) in sorted(groups.items()):
        df = det.recognition_curve(ints, truths, starts, rate, RECOGNITION_STEP_S)
        df.insert(0, "group", group)
        df.insert(0, "curve", curve)
        parts.append(df)
        at = {}
        for t in RECOGNITION_TIMES_S:
            row = df[np.isclose(df["t_s"], t)]
            at[f"{t:g}"] = (
                {"fraction_right": float(row["fraction_right"].iloc[0]),
                 "n_at_risk": int(row["n_at_risk"].iloc[0])}
                if len(row) else None
            )  # fmt: skip
        summary.setdefault(curve, {})[group] = {"n_trials": len(ints), "at_s": at}
    cols = ["curve", "group", "t_s", "n_at_risk", "n_right", "fraction_right"]
    table = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=cols)
    return table, summary


class ConfigurationComparison(PairedTest):
    """Two replay configurations compared: the paired test on subject mean frames to detection."""

    subjects: list[str]
    mean_a_frames: float | None
    mean_b_frames: float | None
    p_holm: NotRequired[float | None]  # set once every pair's p is known


def _detection_comparison(
    table: pd.DataFrame, names: Sequence[str]
) -> dict[str, ConfigurationComparison]:
    """Configurations compared across subjects: paired tests on subject mean frames (detected)."""
    if table.empty:
        return {}
    means = (
        table[~table["censored"]]
        .groupby(["subject", "configuration"])["frames_to_detection"]
        .mean()
        .unstack("configuration")
    )
    out: dict[str, ConfigurationComparison] = {}
    present = [n for n in names if n in means.columns]
    for i, a in enumerate(present):
        for b in present[i + 1 :]:
            pair = means[[a, b]].dropna().sort_index()
            out[f"{a}_vs_{b}"] = {
                **paired_test(pair[a].to_numpy(float), pair[b].to_numpy(float)),
                "subjects": [str(s) for s in pair.index],
                "mean_a_frames": float(pair[a].mean()) if len(pair) else None,
                "mean_b_frames": float(pair[b].mean()) if len(pair) else None,
            }
    for key, p in zip(out, holm([out[k]["p"] for k in out]), strict=True):
        out[key]["p_holm"] = p
    return out


def _start_errors(trials: pd.DataFrame) -> list[dict[str, object]]:
    """The start-pose design as run: per phase, mode and start kind, the start error to the
    trial's first target and to the nearest other configuration (mean and 5/50/95 %)."""
    have = trials[np.isfinite(trials["start_error_deg"].to_numpy(float, na_value=np.nan))]
    out: list[dict[str, object]] = []
    for (phase, mode, kind), g in have.groupby(["phase", "mode", "start_kind"], sort=True):
        row: dict[str, object] = {"phase": phase, "mode": mode, "start_kind": kind, "n": len(g)}
        for column in ("start_error_deg", "start_error_other_deg"):
            x = g[column].to_numpy(float, na_value=np.nan)
            x = x[np.isfinite(x)]
            q = np.quantile(x, (0.05, 0.5, 0.95)) if x.size else (None, None, None)
            row[column] = {
                "mean": float(x.mean()) if x.size else None,
                "q05": q[0], "median": q[1], "q95": q[2],
            }  # fmt: skip
        out.append(row)
    return out


def _per_start_kind(
    test: pd.DataFrame, detection: pd.DataFrame
) -> dict[str, dict[str, dict[str, object]]]:
    """Detection summaries per start kind (near, far) and configuration: a near start decides
    the intention before the operator moves (the protocol's, §IV-A2), a far one need not."""
    if detection.empty:
        return {}
    kind = test.set_index("trial_id")["start_kind"].astype(str)
    table = detection.assign(subject=detection["trial_id"].map(kind).fillna("unknown"))
    return det.detection_summary(table)


def _run_config(run: Mapping[str, object]) -> dict[str, Any]:
    """The replay's effective engine configuration from ``run.json`` (empty when absent)."""
    config = run.get("config")
    if isinstance(config, str):  # some writers store it as canonical JSON text
        try:
            config = json.loads(config)
        except ValueError:
            return {}
    return dict(config) if isinstance(config, Mapping) else {}


def _example_trial(trials: pd.DataFrame, usable: set[str]) -> dict[str, object] | None:
    """The trial drawn as the example: the median-duration assisted change trial, else a test one.

    A change trial with assistance shows everything at once (the intention switching to the new
    target, the user's toggle and the scaling); ties are broken by trial id.
    """
    ok = trials[trials["trial_id"].isin(usable)]
    is_change = ok["change_to"].fillna("").astype(str) != ""
    for kind, cand in (
        ("median-duration assisted change trial", ok[(ok["phase"] == "compare") & is_change
                                                    & (ok["mode"] == "assisted")]),
        ("median-duration test trial", ok[ok["phase"] == "test"]),
        ("median-duration trial", ok),
    ):  # fmt: skip
        if len(cand):
            cand = cand.sort_values(["duration_s", "trial_id"], kind="stable")
            row = cand.iloc[(len(cand) - 1) // 2]
            change = row["change_to"]
            return {
                "trial_id": str(row["trial_id"]),
                "why": kind,
                "subject": str(row["subject"]),
                "phase": str(row["phase"]),
                "mode": str(row["mode"]),
                "task": str(row["task"]),
                "target": str(row["target"]),
                "change_to": str(change) if isinstance(change, str) and change else None,
                "change_time_s": row["change_time_s"],
                "duration_s": float(row["duration_s"]),
            }
    return None


def _completion_stats(
    completion: pd.DataFrame, tasks: Sequence[str]
) -> tuple[pd.DataFrame, dict[str, object]]:
    per_subject = comp.subject_savings(completion, tasks)
    block = {
        "n_trials": len(completion),
        "n_incomplete": int((~completion["completed"]).sum()),
        "savings": {
            "per_task": comp.task_savings(per_subject, tasks),
            "overall": comp.overall_saving(per_subject, tasks),
            "per_subject": {
                t: {
                    str(r.subject): r.saving
                    for r in per_subject[per_subject["task"] == t].itertuples(index=False)
                }
                for t in tasks
            },
        },
        "mean_time_s": {
            t: {
                m: {
                    str(s): float(v)
                    for s, v in completion[(completion["task"] == t) & (completion["mode"] == m)]
                    .groupby("subject")["duration_s"]
                    .mean()
                    .items()
                }
                for m in ("unassisted", "assisted")
            }
            for t in tasks
        },
        "mixed_model": fit_mixed_model(completion, tasks),
        "paired_t": task_paired_tests(completion, tasks),
        "paired_t_overall": overall_paired_test(completion, tasks),  # issue 13
    }
    return per_subject, block


#: The columns of ``stats.csv``: one row per estimate (:func:`tidy_stats`).
STATS_CSV_COLUMNS = ["section", "task", "estimator", "estimate", "ci_low", "ci_high", "p", "n"]


def _tidy_row(
    section: str, task: str, estimator: str, r: Mapping[str, Any] | None, keys: Sequence[str]
) -> dict[str, object] | None:
    """One row of ``stats.csv`` from a block of stats.json (keys: estimate, ci low, ci high,
    p, n; "" for a column the estimator has none of); None when the block is absent."""
    if not r:
        return None
    values = [r.get(k) if k else None for k in keys]
    return dict(zip(STATS_CSV_COLUMNS, [section, task, estimator, *values], strict=True))


def tidy_stats(stats: Mapping[str, Any]) -> pd.DataFrame:
    """Every estimate of ``stats.json`` that has an estimate, interval or p, one row each.

    Savings are fractions (0.2 = 20 % less time), the mixed model's ``log_ratio`` is β on log
    time; ``p`` is the estimator's own (None where it has no test: the paper's mean of ratios);
    the ``*_holm`` rows repeat the task estimate with the Holm-adjusted p (only where more than
    one task is adjusted); ``n`` is the number of subjects (trials for detection). Sections:
    ``completion`` (the primary analysis), ``completion_excluding_incomplete`` (the robustness
    check), ``detection``. Rows are in a fixed order, so the bytes are a function of stats.json.
    """
    rows: list[dict[str, object] | None] = []
    tasks = list(stats["study"]["tasks"])
    comp = stats["completion"]
    blocks = [("completion", comp["primary"])]
    if comp["primary"]["n_incomplete"]:
        blocks.append(("completion_excluding_incomplete", comp["excluding_incomplete"]))
    for section, block in blocks:
        mm = block["mixed_model"]
        n_mm = mm.get("n_subjects")
        mm_tasks = mm.get("tasks") or {}
        savings = block["savings"]
        for task in [*tasks, "overall"]:
            overall = task == "overall"
            m = mm.get("overall") if overall else mm_tasks.get(task)
            m = {**m, "n": n_mm} if m else None
            saving_keys = ("saving", "saving_ci_low", "saving_ci_high", "p", "n")
            rows.append(_tidy_row(section, task, "mixed_model", m, saving_keys))
            rows.append(
                _tidy_row(section, task, "mixed_model_log_ratio", m,
                          ("beta", "ci_low", "ci_high", "p", "n"))
            )  # fmt: skip
            if m and m.get("p_holm") is not None:
                rows.append(
                    _tidy_row(section, task, "mixed_model_holm", m,
                              ("saving", "saving_ci_low", "saving_ci_high", "p_holm", "n"))
                )  # fmt: skip
            t = block.get("paired_t_overall") if overall else block["paired_t"].get(task)
            rows.append(_tidy_row(section, task, "paired_t", t, saving_keys))
            if t and not overall and len(tasks) > 1 and t.get("p_holm") is not None:
                rows.append(
                    _tidy_row(section, task, "paired_t_holm", t,
                              ("saving", "saving_ci_low", "saving_ci_high", "p_holm", "n"))
                )  # fmt: skip
            sv = savings["overall"] if overall else savings["per_task"].get(task)
            n_key = "n_subjects_all_tasks" if overall else "n_subjects"
            ratio_keys = ("mean", "ci_low", "ci_high", "", n_key)
            rows.append(_tidy_row(section, task, "mean_of_ratios", sv, ratio_keys))
            if section == "completion":
                paired = comp.get("paired") or {}
                pv = paired.get("overall") if overall else (paired.get("per_task") or {}).get(task)
                if pv and pv.get("mean") is not None:
                    rows.append(_tidy_row(section, task, "paired_mean_of_ratios", pv, ratio_keys))
        inter = mm.get("interaction")
        if inter:
            rows.append(
                _tidy_row(section, "all", "mixed_model_interaction_F", {**inter, "n": n_mm},
                          ("F", "", "", "p", "n"))
            )  # fmt: skip
    for conf, c in (stats["detection"].get("per_configuration") or {}).items():
        first = c.get("first") or {}
        rows.append(
            _tidy_row("detection", conf, "median_frames_to_first_detection", first,
                      ("median_frames", "q1_frames", "q3_frames", "", "n_trials"))
        )  # fmt: skip
    for pair, r in (stats["detection"].get("comparison") or {}).items():
        diff = None
        if r.get("mean_a_frames") is not None and r.get("mean_b_frames") is not None:
            diff = float(r["mean_a_frames"]) - float(r["mean_b_frames"])
        rows.append(
            _tidy_row("detection", pair, "paired_t_frames_difference",
                      {**r, "difference": diff}, ("difference", "", "", "p", "n"))
        )  # fmt: skip
    return pd.DataFrame([r for r in rows if r is not None], columns=STATS_CSV_COLUMNS)


def _pair_trials(completion: pd.DataFrame, unit: str) -> list[str]:
    """The comparison trials of one influence unit: a pair's two runs, or the trial itself."""
    ids = completion.loc[completion["pair_id"].astype(str) == unit, "trial_id"]
    if ids.empty:
        ids = completion.loc[completion["trial_id"].astype(str) == unit, "trial_id"]
    return sorted(ids.astype(str))


def highlighted_trials(
    completion: pd.DataFrame, influence: Mapping[str, Any], tasks: Sequence[str]
) -> list[dict[str, object]]:
    """The trials a reader opens first, each with why (issue 28): the trials of the most
    influential unit of each estimand (the largest |shift| over the tasks; ties: task order),
    the longest comparison trial and the one with the most damped time (when any is damped).

    Returns:
        One entry per trial, sorted by id: ``trial_id``, ``why`` (the reasons, in words),
        ``pair_id`` and ``partner`` (the pair's other run, None without pairs).
    """
    why: dict[str, list[str]] = {}
    names = {"unpaired": "the paper's estimand", "paired": "the paired estimand"}
    for estimand in ("unpaired", "paired"):
        best: tuple[float, str, Mapping[str, Any]] | None = None
        for task in tasks:
            s = (influence.get(estimand) or {}).get(task) or {}
            top = s.get("most_influential")
            if top and (best is None or abs(float(top["shift"])) > best[0]):
                best = (abs(float(top["shift"])), task, top)
        if best is not None:
            _, task, top = best
            decides = "; leaving it out flips the sign" if top["flips_sign"] else ""
            for tid in _pair_trials(completion, str(top["left_out"])):
                why.setdefault(tid, []).append(
                    f"most influential {'pair' if tid != top['left_out'] else 'trial'} of "
                    f"{names[estimand]} ({task}: the saving moves by "
                    f"{100 * float(top['shift']):+.1f} points without it{decides})"
                )
    if len(completion):
        c = completion.sort_values(["duration_s", "trial_id"], ascending=[False, True])
        r = c.iloc[0]
        why.setdefault(str(r["trial_id"]), []).append(
            f"the longest comparison trial ({float(r['duration_s']):.1f} s)"
        )
        d = completion[completion["damped_s"].fillna(0.0) > 0]
        if len(d):
            r = d.sort_values(["damped_s", "trial_id"], ascending=[False, True]).iloc[0]
            why.setdefault(str(r["trial_id"]), []).append(
                f"the most time damped near a singularity ({float(r['damped_s']):.1f} s of "
                f"{float(r['duration_s']):.1f} s)"
            )
    pair_of = {
        str(t): (str(p) if isinstance(p, str) and p else None)
        for t, p in zip(completion["trial_id"], completion["pair_id"], strict=True)
    }
    out: list[dict[str, object]] = []
    for tid in sorted(why):
        pair = pair_of.get(tid)
        partner = [t for t in _pair_trials(completion, pair) if t != tid] if pair else []
        out.append(
            {"trial_id": tid, "why": why[tid], "pair_id": pair,
             "partner": partner[0] if partner else None}
        )  # fmt: skip
    return out


def analyze(
    tables_dir: str | Path,
    replay_dir: str | Path,
    out_dir: str | Path,
    *,
    model_path: str | Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Compute everything and write ``stats.json`` and the CSV tables under ``out_dir``.

    Args:
        tables_dir: the ingest tables of the study.
        replay_dir: one replay run of those tables.
        out_dir: ``reports/<study>``.
        model_path: the model the replay used; its training report (written by
            ``preshape train`` next to it) is folded into ``stats.json`` when present.
        progress: show a progress bar.

    Returns:
        The content of ``stats.json``.

    Raises:
        AnalysisError: an input is missing or inconsistent.
    """
    tables_dir, replay_dir, out_dir = Path(tables_dir), Path(replay_dir), Path(out_dir)
    steps = tqdm(total=5, desc="analyze", unit="step", disable=not progress, leave=False)
    tables = load_tables(tables_dir)
    replay = load_replay(replay_dir)
    names = configuration_names(tables.configurations, str(tables_dir / "configurations.parquet"))
    trials = tables.trials
    rates = sorted(set(trials["rate_hz"].dropna().astype(float)))
    if len(rates) != 1:
        raise AnalysisError(
            f"{tables_dir / 'trials.parquet'}: expected one rate_hz for the study, got {rates}"
        )
    rate = rates[0]
    coverage = _check_replay(tables, replay)
    training = _model_training(model_path, replay)  # the replay's model, or refused
    trials, out_of_design = _out_of_design(trials, names)
    steps.update()

    excluded, usable = _exclusions(trials, replay)
    is_change = trials["change_to"].fillna("").astype(str) != ""
    test = trials[(trials["phase"] == "test") & trials["trial_id"].isin(usable)]
    change = trials[(trials["phase"] == "compare") & is_change & trials["trial_id"].isin(usable)]
    wanted = sorted(set(test["trial_id"]) | set(change["trial_id"]))
    # the raw online Viterbi state too, where the replay recorded it
    state = ["online_state"] if "online_state" in frame_columns(replay.frames_path) else []
    frames = read_frames(replay.frames_path, ["t_s", "intention", *state], wanted)
    test_frames = frames[frames["trial_id"].isin(set(test["trial_id"]))]
    change_frames = frames[frames["trial_id"].isin(set(change["trial_id"]))]
    detection = det.detection_table(test, test_frames, names)
    change_detection = det.detection_table(change, change_frames, names)
    recognition, recognition_summary = _recognition(trials, frames, names, rate)
    steps.update()

    completion = comp.completion_table(trials)
    tasks = comp.task_order(completion["task"].unique().tolist(), names)
    has_damping = "damping" in frame_columns(replay.frames_path)
    replayed = sorted(set(completion["trial_id"]) & usable)
    damped = (
        comp.damped_seconds(read_frames(replay.frames_path, ["damping"], replayed), rate)
        if has_damping and replayed
        else pd.Series(dtype=float)
    )
    completion["damped_s"] = completion["trial_id"].map(damped).astype(float)
    influence = infl.influence_table(completion, tasks)
    per_subject, primary = _completion_stats(completion, tasks)
    paired = comp.paired_savings(completion, tasks)
    pairs = comp.pair_table(completion)
    steps.update()
    complete_only = completion[completion["completed"]]
    if len(complete_only) == len(completion):  # the same trials: the same fit, warned once
        per_subject_c, sensitivity = per_subject, primary
    else:
        per_subject_c, sensitivity = _completion_stats(complete_only, tasks)
    steps.update()

    subjects = sorted(trials["subject"].astype(str).unique())
    n_subjects_compare = int(completion["subject"].nunique())
    seeds = [int(s) for s in trials["seed"].dropna().unique()]
    studies = sorted(trials["study"].astype(str).unique())
    stats: dict[str, Any] = {
        "stats_version": STATS_VERSION,
        "study": {
            "name": studies[0] if len(studies) == 1 else ",".join(studies),
            "synthetic": bool(seeds),
            "subjects": subjects,
            "n_subjects": len(subjects),
            "configurations": list(names),
            "tasks": tasks,
            "rate_hz": rate,
            "trials_per_phase": {
                p: int((trials["phase"] == p).sum()) for p in ("train", "test", "compare")
            },
            "tables": relative_to(tables_dir, out_dir),
            "replay": relative_to(replay_dir, out_dir),
            "replay_mode": sorted(replay.trials["replay_mode"].astype(str).unique()),
        },
        "provenance": provenance(
            {
                "tables/trials.parquet": tables_dir / "trials.parquet",
                "tables/frames.parquet": tables.frames_path,
                "replay/trials.parquet": replay_dir / "trials.parquet",
                "replay/frames.parquet": replay.frames_path,
            },
            replay.run,
            seeds,
        ),
        "training": training,
        "design": {
            "start_errors": _start_errors(trials),
            "definition": (
                "start error: orientation error of the start pose to the trial's first target, "
                "and to the nearest other configuration (deg); synthetic studies only"
            ),
        },
        "detection": {
            "definition": (
                "frames (online Viterbi runs) up to and including the first frame whose windowed "
                "intention equals the true target; stable: from which it stays equal until the "
                "trial ends; never = right-censored at the trial length; test phase"
            ),
            "state_definition": (
                "the same count on the raw online Viterbi state (before the window)"
            ),
            "onset_definition": (
                "from_onset: the count minus onset_frame, the frame of the operator's first "
                "action after the start signal (synthetic studies); <= 0 when the intention "
                "was right before the operator moved"
            ),
            "window_frames": _run_config(replay.run).get("window"),
            "n_trials": len(detection),
            "n_censored": int(detection["censored"].sum()),
            "n_stable_censored": int(detection["stable_censored"].sum()),
            "per_subject": det.detection_summary(detection),
            "per_configuration": det.detection_summary(detection.assign(subject="all"))["all"]
            if len(detection)
            else {},
            "per_start_kind": _per_start_kind(test, detection),
            "comparison": _detection_comparison(detection, names),
            "false_switches_per_trial": float(detection["false_switches"].mean())
            if len(detection)
            else None,
            "change_trials": {
                "n_trials": len(change_detection),
                "n_censored": int(change_detection["censored"].sum()),
                "per_configuration": det.detection_summary(change_detection.assign(subject="all"))[
                    "all"
                ]
                if len(change_detection)
                else {},
                "false_switches_per_trial": float(change_detection["false_switches"].mean())
                if len(change_detection)
                else None,
            },
        },
        "recognition": {"step_s": RECOGNITION_STEP_S, "curves": recognition_summary},
        "completion": {
            "rule": (
                "completion time = logged duration of a comparison trial; a trial that did not "
                "complete is kept at its time-out duration (right-censored) in the primary "
                "analysis and left out in the robustness check (incomplete trials excluded)"
            ),
            "n_subjects": n_subjects_compare,
            "primary": primary,
            "excluding_incomplete": sensitivity,
            "paired": {
                "definition": (
                    "pairs share the start pose and the operator's random streams; saving of a "
                    "pair = (unassisted - assisted) / unassisted; subject = mean over its pairs; "
                    "task = mean over subjects; overall = unweighted mean of the tasks"
                ),
                **paired,
            },
            "start_balance": comp.start_balance(completion, tasks),
            "influence": {
                "definition": (
                    "each task's saving recomputed with one unit left out: a pair (both runs) "
                    "where the comparison trials come in pairs, else one trial; shift = saving "
                    "without it - saving; most influential = largest |shift|; a sign flip = "
                    "the saving without it on the other side of zero"
                ),
                **infl.influence_summary(influence, tasks),
            },
            "damped": {
                "definition": (
                    "seconds of a run's replay with the WMRA's weighted manipulability below "
                    "w0 (damping lambda^2 > 0, DESIGN 3.3), one frame = 1 / rate_hz"
                ),
                "available": has_damping,
                **comp.damped_summary(completion, tasks),
            },
            "wilcoxon_p_floor": wilcoxon_floor(n_subjects_compare) if n_subjects_compare else None,
        },
        "example_trial": _example_trial(trials, usable),
        "highlighted_trials": highlighted_trials(
            completion, infl.influence_summary(influence, tasks), tasks
        ),
        "replay_coverage": coverage,
        "out_of_design_trials": out_of_design,
        "excluded_trials": sorted(
            excluded + _incomplete(completion) + out_of_design, key=lambda r: str(r["trial_id"])
        ),
        "flagged_trials": _flagged(tables),
        "failed_files": _failed_files(tables),
    }
    stats = json_ready(stats)
    tables_out = contained(out_dir, "tables")
    write_csv(
        completion[[*comp.COMPLETION_COLUMNS, "damped_s"]], tables_out / "completion_times.csv"
    )
    write_csv(influence, tables_out / "influence.csv")
    write_csv(detection, tables_out / "detection.csv")
    write_csv(change_detection, tables_out / "change_detection.csv")
    write_csv(pairs, tables_out / "pairs.csv")
    savings = pd.concat(
        [
            per_subject.assign(analysis="primary"),
            per_subject_c.assign(analysis="excluding_incomplete"),
        ],
        ignore_index=True,
    )
    write_csv(savings[["analysis", *per_subject.columns]], tables_out / "savings.csv")
    write_csv(recognition, tables_out / "recognition.csv")
    write_csv(tidy_stats(stats), contained(out_dir, "stats.csv"))
    atomic_write_json(contained(out_dir, "stats.json"), stats)
    steps.update()
    steps.close()
    return stats
