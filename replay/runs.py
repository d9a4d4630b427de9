"""A replay run on disk: ``{trials,frames}.parquet`` and ``run.json`` (DESIGN §1, §6).

The run directory is written into a temporary sibling and renamed into place only when
complete (``preshape.io.atomic_dir``), so a killed run never leaves a half-written directory.
Frames are streamed through a ``ParquetWriter`` in input order, whole trials gathered into row
groups of about :data:`_GROUP_ROWS` frames, so a big run never holds more than a row group of
its frames, and equal results give equal bytes.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from preshape import __version__
from preshape.arrow import (
    bool_column,
    float64_column,
    int64_column,
    repeated_string,
    table_from_rows,
)
from preshape.io import atomic_dir
from preshape.jsonio import loads_strict
from preshape.replay.errors import ReplayError
from preshape.replay.types import TrialResult
from preshape.tables import REPLAY_TRIALS, replay_frames_schema

__all__ = ["RunSummary", "frames_table", "git_revision", "read_run_meta", "write_run"]

_DIVERGENCE = ("max_q_divergence_rad", "max_gripper_divergence_rad", "intention_agreement")
#: columns whose NaN means "not defined this frame" (no intention decided): written as null
_NULL_WHEN_NAN = ("omega_d_x", "omega_d_y", "omega_d_z")
#: per column type of the replay frames: the numpy kinds accepted and the column builder
_COLUMN_BUILDERS = {
    "double": ("fiu", float64_column),
    "int64": ("iu", int64_column),
    "bool": ("b", bool_column),
}


@dataclass(frozen=True)
class RunSummary:
    """Counts of a written run, for the command's one-line summary."""

    n_trials: int
    n_ok: int
    n_failed: int
    n_frames: int
    max_q_divergence_rad: float
    min_intention_agreement: float
    #: trials per master estimator (run.json's ``master_estimator.used``), when recorded
    master_estimators: dict[str, int] = field(default_factory=dict)

    def line(self) -> str:
        """One line: trials, failures, frames, worst fidelity divergence, master estimators."""
        parts = [f"{self.n_trials} trials ({self.n_failed} failed)", f"{self.n_frames} frames"]
        if not math.isnan(self.max_q_divergence_rad):
            parts.append(f"max |Δq| {self.max_q_divergence_rad:.3g} rad")
        if not math.isnan(self.min_intention_agreement):
            parts.append(f"min intention agreement {self.min_intention_agreement:.3f}")
        if self.master_estimators:
            used = ", ".join(f"{name} {n}" for name, n in sorted(self.master_estimators.items()))
            parts.append(f"master estimator: {used}")
        return ", ".join(parts)


def frames_table(result: TrialResult, n_configurations: int) -> pa.Table:
    """One trial's frames as a table of ``replay_frames_schema(N)``.

    Raises:
        ReplayError: a frame column is missing or of the wrong length (names the trial).
    """
    schema = replay_frames_schema(n_configurations)
    n = result.n_frames
    columns: list[pa.Array] = []
    for fld in schema:
        if fld.name == "trial_id":
            columns.append(repeated_string(result.trial_id, n))
            continue
        values = result.frames.get(fld.name)
        if values is None or len(values) != n:
            raise ReplayError(
                f"trial {result.trial_id!r}: frame column {fld.name!r} missing or not {n} long"
            )
        arr = np.asarray(values)
        kinds, build = _COLUMN_BUILDERS[str(fld.type)]
        if arr.dtype.kind not in kinds:
            raise ReplayError(
                f"trial {result.trial_id!r}: frame column {fld.name!r} holds {arr.dtype}, "
                f"expected {fld.type}"
            )
        valid = ~np.isnan(arr) if fld.name in _NULL_WHEN_NAN else None
        columns.append(build(arr, valid))
    return pa.Table.from_arrays(columns, schema=schema)


def _nan_to_none(x: float | None) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def _trials_table(rows: list[TrialResult]) -> pa.Table:
    records: list[dict[str, object]] = []
    for r in rows:
        record: dict[str, object] = {
            "trial_id": r.trial_id,
            "replay_mode": r.replay_mode,
            "status": r.status,
            "error": r.error,
            "n_frames": int(r.n_frames),
            "duration_s": float(r.duration_s),
            "completed": None if r.completed is None else bool(r.completed),
            "seed": None if r.seed is None else int(r.seed),
        }
        for key in _DIVERGENCE:
            record[key] = _nan_to_none(r.divergence.get(key))
        records.append(record)
    return table_from_rows(records, REPLAY_TRIALS)


def git_revision(start: str | os.PathLike[str] | None = None) -> str | None:
    """The git commit of the code, when it runs from a git work tree (else None)."""
    where = Path(start) if start is not None else Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    rev = out.stdout.strip()
    return rev if out.returncode == 0 and len(rev) == 40 else None


#: frames per row group of ``frames.parquet`` at least (whole trials; the last group may be less)
_GROUP_ROWS = 16_384


def write_run(
    out_dir: str | os.PathLike[str],
    results: Iterable[TrialResult],
    *,
    n_configurations: int,
    meta: dict[str, Any],
    extra: Callable[[Path, list[TrialResult]], None] | None = None,
) -> RunSummary:
    """Write a run directory atomically from results as they arrive.

    Args:
        out_dir: the run directory (``data/replay/<study>/<run>``); replaced when complete.
        results: trial results in the order they should appear (consumed once).
        n_configurations: N, for the ``obs_*`` columns of the frames schema.
        meta: what ``run.json`` records (effective config, model sha256, replay mode,
            executor, …); code version, git revision and the counts are added here.
        extra: called with the temporary directory and the results (frames dropped) before
            it is renamed into place, to add files that belong to the run (a figure).

    Returns:
        The run's counts.

    Raises:
        ReplayError: a result that does not fit the schema (the directory is not replaced).
    """
    schema = replay_frames_schema(n_configurations)
    rows: list[TrialResult] = []
    n_frames = 0
    with atomic_dir(out_dir, "replay-run") as tmp:  # only a replay run is replaced
        # dictionary encoding only where values repeat (ids, states, flags): on the float
        # columns it costs as much as the rest of the write and gives larger files
        repeat = [f.name for f in schema if not pa.types.is_floating(f.type)]
        with pq.ParquetWriter(
            tmp / "frames.parquet", schema, compression="zstd", use_dictionary=repeat
        ) as writer:
            # trials are gathered into row groups of at least _GROUP_ROWS frames: a row group
            # per trial (~2,000 rows) spent more time on per-group bookkeeping than on the data
            pending: list[pa.Table] = []
            rows_pending = 0
            for res in results:
                if res.status == "ok" and res.n_frames > 0:
                    pending.append(frames_table(res, n_configurations))
                    rows_pending += res.n_frames
                    n_frames += res.n_frames
                    if rows_pending >= _GROUP_ROWS:
                        writer.write_table(pa.concat_tables(pending))
                        pending, rows_pending = [], 0
                rows.append(
                    TrialResult(
                        res.trial_id,
                        res.status,
                        res.error,
                        res.replay_mode,
                        res.completed,
                        res.duration_s,
                        res.n_frames,
                        divergence=dict(res.divergence),
                        seed=res.seed,
                    )
                )
            if pending:
                writer.write_table(pa.concat_tables(pending))
        pq.write_table(_trials_table(rows), tmp / "trials.parquet", compression="zstd")
        q_div = [r.divergence.get("max_q_divergence_rad", math.nan) for r in rows]
        agree = [r.divergence.get("intention_agreement", math.nan) for r in rows]
        summary = RunSummary(
            n_trials=len(rows),
            n_ok=sum(r.status == "ok" for r in rows),
            n_failed=sum(r.status != "ok" for r in rows),
            n_frames=n_frames,
            max_q_divergence_rad=_nanmax(q_div),
            min_intention_agreement=-_nanmax([-a for a in agree]),
            master_estimators=_estimators_used(meta),
        )
        record = {
            **meta,
            "code_version": __version__,
            "git_revision": meta.get("git_revision", git_revision()),
            "n_configurations": int(n_configurations),
            "n_trials": summary.n_trials,
            "n_ok": summary.n_ok,
            "n_failed": summary.n_failed,
            "n_frames": summary.n_frames,
            "failed": [
                {"trial_id": r.trial_id, "error": r.error} for r in rows if r.status != "ok"
            ],
        }
        text = json.dumps(record, indent=2, sort_keys=True, allow_nan=False) + "\n"
        (tmp / "run.json").write_text(text, encoding="utf-8")
        if extra is not None:
            extra(tmp, rows)
        # the temporary directory is private (mkdtemp); the run is not
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)
    return summary


def _estimators_used(meta: dict[str, Any]) -> dict[str, int]:
    """Trials per master estimator from the run's meta (``replay.master_estimate`` record)."""
    record = meta.get("master_estimator")
    used = record.get("used") if isinstance(record, dict) else None
    return {str(k): int(v) for k, v in used.items()} if isinstance(used, dict) else {}


def _nanmax(values: list[float]) -> float:
    finite = [v for v in values if v is not None and not math.isnan(v)]
    return max(finite) if finite else math.nan


def read_run_meta(run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """``run.json`` of a run directory.

    Raises:
        ReplayError: missing or not JSON (names the file).
    """
    path = Path(run_dir) / "run.json"
    try:
        return loads_strict(path.read_text(encoding="utf-8"))  # a repeated key is refused
    except FileNotFoundError:
        raise ReplayError(f"{path}: no run.json (not a replay run directory?)") from None
    except json.JSONDecodeError as exc:
        raise ReplayError(f"{path}: not valid JSON ({exc})") from None
