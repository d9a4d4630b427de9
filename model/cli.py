"""``preshape train``: fit the HMM from the training trials of ingested tables (paper §IV-A-1).

The training-phase trials' frames (the observation columns ``obs_0..obs_{N-1}``, eq. 1) are
labelled with the trial's target (per frame: ``change_to`` from the change time on, should a
training trial have a change) and pooled over subjects, as the paper did; ``--holdout-subject``
leaves one subject out (leave-one-subject-out evaluation). μ_j and Σ_j follow eqs. 7–8, A is
eq. 6 unless ``--transmat counted``. State names and order come from ``configurations.parquet``.

Besides the model file, a training report ``<out stem>.train.json`` records what was used and,
when the logs came with the model the online system used (the raw directory's sidecar
``hmm.json``, given by ``--recorded`` or found as ``recorded_hmm.json`` in the tables), whether
the two agree: the largest absolute difference of every parameter.

This module is a composition root: it may read Parquet (pyarrow) and use ``preshape.io``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from preshape.cli import check_inputs, input_path
from preshape.model.errors import ModelError
from preshape.model.hmm import GaussianHMM
from preshape.text import for_terminal

__all__ = ["AGREEMENT_TOL", "add_arguments", "compare_models", "run", "train"]


class _UsageError(ModelError):
    """A command-line value the tables contradict (``--holdout-subject`` of no subject): exit 2."""


#: Largest absolute parameter difference at which a trained and a recorded model "agree".
AGREEMENT_TOL = 1e-6


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape train``."""
    parser.add_argument(
        "--tables", required=True, type=input_path, help="ingested tables folder (ingest's --out)"
    )
    parser.add_argument(
        "--out",
        required=True,
        type=Path,
        help="model file to write, with its training report beside it (make's "
        "data/models/<study>/hmm.json)",
    )
    parser.add_argument(
        "--holdout-subject", default=None, help="leave this subject's training trials out"
    )
    parser.add_argument(
        "--transmat",
        choices=("paper", "counted"),
        default="paper",
        help="A of eq. 6 (paper, default) or counted from labelled transitions",
    )
    parser.add_argument(
        "--ridge", type=float, default=1e-6, help="λ added to every Σ_j (default 1e-6)"
    )
    parser.add_argument(
        "--recorded",
        type=input_path,
        default=None,
        help="the model the logs were recorded with (the raw directory's hmm.json), to compare",
    )


def _read(path: Path, columns: list[str], filters: Any = None) -> Any:
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise ModelError(f"{path}: file not found (run `preshape ingest` first)")
    try:
        names = pq.read_schema(path).names
        missing = [c for c in columns if c not in names]
        if missing:
            raise ModelError(f"{path}: missing column(s) {missing}")
        return pq.read_table(path, columns=columns, filters=filters).to_pandas()
    except (OSError, pa.ArrowException) as exc:
        raise ModelError(f"{path}: not a readable Parquet file ({exc})") from None


def _configuration_names(conf: Any, trial_ids: list[str], path: Path) -> tuple[str, ...]:
    conf = conf[conf["trial_id"].isin(set(trial_ids))]
    per_trial = conf.sort_values(["trial_id", "index"]).groupby("trial_id")["name"].agg(tuple)
    distinct = sorted(set(per_trial))
    if len(distinct) != 1:
        raise ModelError(
            f"{path}: the training trials must share one list of grasp configurations, "
            f"found {distinct[:3]}"
        )
    missing = sorted(set(trial_ids) - set(per_trial.index))
    if missing:
        raise ModelError(f"{path}: no configurations for training trial(s) {missing[:5]}")
    return distinct[0]


def compare_models(trained: GaussianHMM, recorded: GaussianHMM) -> dict[str, Any]:
    """Largest absolute difference of every parameter of two models with the same states."""
    if (
        tuple(trained.names) != tuple(recorded.names)
        or trained.means_.shape != recorded.means_.shape
    ):
        return {
            "comparable": False,
            "reason": f"states differ: {list(trained.names)} vs {list(recorded.names)}",
            "agree": False,
        }
    diffs = {
        name: float(np.max(np.abs(getattr(trained, attr) - getattr(recorded, attr))))
        for name, attr in (
            ("startprob", "startprob_"),
            ("transmat", "transmat_"),
            ("means", "means_"),
            ("covars", "covars_"),
        )
    }
    worst = max(diffs.values())
    return {
        "comparable": True,
        "max_abs_diff": diffs,
        "max_abs_diff_all": worst,
        "tolerance": AGREEMENT_TOL,
        "agree": worst <= AGREEMENT_TOL,
        "ridge_trained": trained.ridge_,
        "ridge_recorded": recorded.ridge_,
    }


def train(
    tables: Path,
    out: Path,
    *,
    holdout_subject: str | None = None,
    transmat: str = "paper",
    ridge: float = 1e-6,
    recorded: Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Fit, save the model atomically and write the training report; return the report.

    Raises:
        ModelError: missing tables or columns, no training trials, inconsistent
            configurations, or a fit problem (the message names the file or state).
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    from tqdm import tqdm

    from preshape.io import (
        OutputPathError,
        atomic_write_json,
        check_output_file,
        file_output,
        relative_to,
    )
    from preshape.tables import obs_columns

    report_path = out.with_name(out.stem + ".train.json")
    try:  # before the fit: a FIFO, a device, a folder or a user's file is never written over
        check_output_file(out)
        check_output_file(report_path)
    except OutputPathError as exc:
        raise ModelError(str(exc)) from None
    trials_path = tables / "trials.parquet"
    trials = _read(
        trials_path,
        ["trial_id", "subject", "phase", "target", "change_to", "change_time_s"],
    )
    train_trials = trials[trials["phase"] == "train"]
    if holdout_subject is not None:
        if holdout_subject not in set(trials["subject"]):
            raise _UsageError(
                f"{trials_path}: --holdout-subject {holdout_subject!r} is not a subject of the "
                f"study ({sorted(set(trials['subject']))})"
            )
        train_trials = train_trials[train_trials["subject"] != holdout_subject]
    train_trials = train_trials.sort_values("trial_id")
    ids = [str(t) for t in train_trials["trial_id"]]
    if not ids:
        phases = sorted(str(p) for p in set(trials["phase"].dropna()))
        raise ModelError(
            f"{trials_path}: no training-phase trials to fit the model from (phases present: "
            f"{phases or 'none'}; logs without trial events carry no phase)"
        )
    conf_path = tables / "configurations.parquet"
    names = _configuration_names(_read(conf_path, ["trial_id", "index", "name"]), ids, conf_path)
    frames_path = tables / "frames.parquet"
    obs_cols = obs_columns(len(names))
    frames = _read(
        frames_path,
        ["trial_id", "frame", "t_s", *obs_cols],
        pc.field("trial_id").isin(pa.array(ids, pa.string())),
    ).sort_values(["trial_id", "frame"], kind="stable")
    by_trial = dict(iter(frames.groupby("trial_id", sort=True)))
    sequences, labels = [], []
    dropped_frames, skipped = 0, []
    for tr in tqdm(
        train_trials.itertuples(index=False), total=len(ids), desc="train", disable=not progress
    ):
        g = by_trial.get(tr.trial_id)
        if g is None or g.empty:
            skipped.append(str(tr.trial_id))
            continue
        X = g[obs_cols].to_numpy(np.float64)
        finite = np.isfinite(X).all(axis=1)
        dropped_frames += int((~finite).sum())
        if not finite.any():
            skipped.append(str(tr.trial_id))
            continue
        if str(tr.target) not in names:
            raise ModelError(
                f"{trials_path}: trial {tr.trial_id} has target {tr.target!r}, not one of "
                f"{list(names)}"
            )
        lab = np.full(len(g), names.index(str(tr.target)), dtype=np.int64)
        if isinstance(tr.change_to, str) and tr.change_to and np.isfinite(tr.change_time_s):
            lab[g["t_s"].to_numpy() >= tr.change_time_s] = names.index(tr.change_to)
        sequences.append(X[finite])
        labels.append(lab[finite])
    if not sequences:
        raise ModelError(f"{frames_path}: the training trials have no finite observation frames")
    hmm = GaussianHMM.fit_labelled(
        sequences,
        labels,
        transmat=transmat,
        ridge=ridge,
        names=names,
    )
    report: dict[str, Any] = {
        "model": out.name,
        "model_sha256": hmm.sha256(),
        "tables": relative_to(tables, out.parent),
        "holdout_subject": holdout_subject,
        "transmat": transmat,
        "ridge": ridge,
        "names": list(names),
        "n_trials": len(sequences),
        "n_train_frames": [int(n) for n in (hmm.n_train_ or [])],
        "subjects": sorted(set(train_trials["subject"].astype(str))),
        "dropped_nonfinite_frames": dropped_frames,
        "skipped_trials": skipped,
        "recorded": None,
    }
    if recorded is None and (tables / "recorded_hmm.json").is_file():
        recorded = tables / "recorded_hmm.json"
    if recorded is not None:
        try:
            rec = GaussianHMM.load(recorded)
        except RecursionError:  # JSON nested deeper than any model file
            raise ModelError(f"{recorded}: not a model file (JSON nested too deeply)") from None
        report["recorded"] = {"path": relative_to(recorded, out.parent), **compare_models(hmm, rec)}
    try:  # the model's folder is a `model` output (made now, or by an earlier train)
        with file_output(out, "model"):
            hmm.save(out)
            atomic_write_json(report_path, report)
    except OutputPathError as exc:
        raise ModelError(str(exc)) from None
    return report


def run(args: argparse.Namespace) -> int:
    """Run ``preshape train``; print a one-line summary. Exit 2 for a usage error (an output
    refused, an input that does not exist, a ``--holdout-subject`` of no subject), 1 when the
    tables cannot give a model (``preshape.cli``'s rule)."""
    from preshape.io import OutputPathError, check_output_file, require_complete

    try:  # before anything is read: a FIFO, a folder or a user's file is never written over
        check_output_file(args.out)
        check_output_file(args.out.with_name(args.out.stem + ".train.json"))
    except OutputPathError as exc:
        print(f"preshape train: {for_terminal(str(exc))}", file=sys.stderr)
        return 2
    check_inputs(args)
    try:
        try:  # tables a killed or unfinished ingest left are refused, not read
            require_complete(args.tables, "ingest-tables")
        except OutputPathError as exc:
            raise ModelError(str(exc)) from None
        report = train(
            args.tables,
            args.out,
            holdout_subject=args.holdout_subject,
            transmat=args.transmat,
            ridge=args.ridge,
            recorded=args.recorded,
            progress=not getattr(args, "quiet", False),  # the shared --quiet (preshape.cli)
        )
    except ModelError as exc:
        print(f"preshape train: {for_terminal(str(exc))}", file=sys.stderr)
        return 2 if isinstance(exc, _UsageError) else 1
    frames = ", ".join(
        f"{n}={k}" for n, k in zip(report["names"], report["n_train_frames"], strict=True)
    )
    line = (
        f"train: {report['n_trials']} trials ({frames} frames) -> {args.out} "
        f"(sha256 {report['model_sha256'][:12]})"
    )
    rec = report["recorded"]
    if rec is not None:
        if rec["comparable"]:
            verdict = "agrees" if rec["agree"] else "differs"
            line += f"; recorded model {verdict}: max |diff| = {rec['max_abs_diff_all']:.3g}"
        else:
            line += f"; recorded model not comparable: {rec['reason']}"
    print(for_terminal(line))  # configuration names come from the logs (issue 29 class 23)
    return 0
