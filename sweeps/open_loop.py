"""Open-loop sweeps on ingested tables: a labelled counterfactual replay of recorded trials.

The logged master inputs are replayed against other settings of the online system; the user
could not have reacted to them, so only the recognition metrics are meaningful (frames to
detection, false switches, time the scaling would have pulled toward a wrong configuration).
Completion time and saving need closed loop. Trial ``i`` of every point is the ``i``-th of the
selected phases' trials in trial-id order.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from preshape.io import file_sha256
from preshape.model.configurations import GraspConfigurations
from preshape.model.errors import ModelError
from preshape.model.hmm import GaussianHMM
from preshape.replay.engine import Engine
from preshape.replay.errors import ReplayError
from preshape.replay.tables_io import TableTrial, load_trials
from preshape.sweeps.errors import SweepError
from preshape.sweeps.metrics import (
    false_switches,
    frames_to_detection,
    target_per_frame,
    wrong_assist_s,
)
from preshape.sweeps.results import rows_table
from preshape.sweeps.setting import code_fingerprint, engine_config, hmm_for_point, parse_hmm
from preshape.sweeps.spec import SweepSpec
from preshape.sweeps.tasks import Task

__all__ = ["prepare_open_loop", "run_open_loop_task"]

_TABLES = ("trials.parquet", "frames.parquet", "configurations.parquet")


def _read(path: Path, columns: list[str] | None = None, filters: Any = None) -> pd.DataFrame:
    if not path.is_file():
        raise SweepError(f"{path}: not found (run `preshape ingest` first)")
    try:
        return pq.read_table(path, columns=columns, filters=filters).to_pandas()
    except (OSError, pa.ArrowException) as exc:
        raise SweepError(f"{path}: unreadable Parquet ({exc})") from exc


def prepare_open_loop(spec: SweepSpec) -> tuple[dict[str, Any], dict[str, Any], int, list[int]]:
    """Base (for the hashes), task context, trials per point and task order of an open-loop
    sweep (by length: a lockstep batch runs as long as its longest trial).

    Raises:
        SweepError: the tables or the model are missing, or no trial is in the phases.
    """
    if spec.tables is None or spec.model is None:
        raise SweepError(f"{spec.path}: an open-loop sweep needs [sweep] tables and model")
    tables = Path(spec.tables).resolve()
    model_path = Path(spec.model)
    try:
        hmm_text = model_path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SweepError(f"{spec.path}: [sweep] model {model_path}: cannot read ({exc})") from exc
    try:
        hmm = GaussianHMM.from_json(hmm_text, source=str(model_path))
    except ModelError as exc:
        raise SweepError(f"{spec.path}: [sweep] model {model_path}: {exc}") from exc
    trials = _read(tables / "trials.parquet", ["trial_id", "phase", "n_frames"])
    chosen = trials[trials["phase"].isin(spec.phases)].sort_values("trial_id")
    ids = chosen["trial_id"].tolist()
    if not ids:
        raise SweepError(f"{tables / 'trials.parquet'}: no trial in the phases {list(spec.phases)}")
    base = {
        "kind": "open-loop",
        "seed": spec.seed,
        "phases": list(spec.phases),
        "tables": {name: file_sha256(tables / name) for name in _TABLES},
        "hmm": hmm.sha256(),
        "code": code_fingerprint("open-loop"),
    }
    context = {
        "kind": "open-loop",
        "seed": spec.seed,
        "tables": str(tables),
        "hmm_json": hmm.to_json(),
        "trial_ids": ids,
    }
    lengths = chosen["n_frames"].fillna(0).astype("int64").tolist()
    order = sorted(range(len(ids)), key=lambda i: (lengths[i], i))
    return base, context, len(ids), order


def _load(tables: Path, ids: list[str]) -> tuple[dict[str, TableTrial], dict[str, str]]:
    """The task's trials through ``replay.tables_io.load_trials`` (as ``preshape replay`` reads
    them, master-only logs included); a trial that cannot be read fails alone."""
    try:
        return {t.trial.trial_id: t for t in load_trials(tables, ids)}, {}
    except ReplayError:
        loaded: dict[str, TableTrial] = {}
        errors: dict[str, str] = {}
        for tid in ids:
            try:
                loaded[tid] = load_trials(tables, [tid])[0]
            except ReplayError as exc:
                errors[tid] = str(exc)
        return loaded, errors


def _conf_key(conf: GraspConfigurations) -> tuple[Any, ...]:
    return (
        conf.names,
        conf.alignment_vectors.tobytes(),
        conf.desired_rotations.tobytes(),
        conf.desired_positions_m.tobytes(),
    )


def run_open_loop_task(context: Mapping[str, Any], task: Task) -> pa.Table:
    """Replay one task's recorded trials counterfactually with the point's setting."""
    tables = Path(context["tables"])
    ids = [context["trial_ids"][t] for t in task.trials]
    hmm = hmm_for_point(parse_hmm(context["hmm_json"]), task.point.params)
    loaded, errors = _load(tables, ids)
    row_of: dict[str, dict[str, Any]] = {}
    groups: dict[tuple[Any, ...], list[str]] = {}
    for tid, t in zip(ids, task.trials, strict=True):
        row: dict[str, Any] = {
            "point_hash": task.point.hash,
            "trial": t,
            "kind": "open-loop",
            "trial_id": tid,
            "seed": int(context["seed"]),
            "status": "ok",
        }
        row_of[tid] = row
        if tid in errors:
            row.update(status="failed", error=errors[tid])
            continue
        tt = loaded[tid]
        row["task"] = tt.info.get("task")
        if tt.configurations.names != hmm.names:
            row.update(
                status="failed",
                error=f"configurations {list(tt.configurations.names)} are not the model's "
                f"states {list(hmm.names)}",
            )
            continue
        groups.setdefault((*_conf_key(tt.configurations), tt.rate_hz), []).append(tid)
    for group in groups.values():
        first = loaded[group[0]]
        rate, conf = first.rate_hz, first.configurations
        cfg = engine_config(task.point.params, rate_hz=rate, max_duration_s=None)
        results = Engine(hmm, conf, cfg).run_open_loop(
            [loaded[tid].trial for tid in group], "counterfactual"
        )
        for tid, res in zip(group, results, strict=True):
            row = row_of[tid]
            if res.status != "ok":
                row.update(status="failed", error=res.error)
                continue
            info = loaded[tid].info
            changes = []
            if info.get("change_to"):
                changes = [(float(info["change_time_s"]), conf.index(info["change_to"]))]
            target = target_per_frame(res.n_frames, rate, conf.index(info["target"]), changes)
            intention = res.frames["intention"]
            ftd = frames_to_detection(intention, target)
            row.update(
                n_frames=res.n_frames,
                frames_to_detection=ftd,
                detected=ftd is not None,
                false_switches=false_switches(intention, target),
                wrong_assist_s=wrong_assist_s(res.frames["assist_active"], intention, target, rate),
            )
    return rows_table([row_of[tid] for tid in ids])
