"""The results dataset of a sweep: one Parquet file per finished task, keyed by (point, trial).

Layout of a sweep's output directory::

    <out>/sweep.json        the effective sweep configuration, its base and the plan size
    <out>/points.json       every point: hash, parameters, population overrides
    <out>/results/part-<hash[:20]>-<first trial>-<last trial>.parquet

Each task's rows are written atomically the moment the task finishes (temporary file, then
rename), so a killed run leaves only whole files; a re-run reads the (point hash, trial) keys
already present and plans only the rest. Rows of failed trials are results too (``status =
"failed"`` with the error), so a re-run does not retry them unless asked to
(:func:`drop_failed`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from preshape.io import atomic_write_json, atomic_write_parquet, contained
from preshape.sweeps.errors import SweepError

__all__ = [
    "RESULTS",
    "SweepStatus",
    "done_keys",
    "drop_failed",
    "failed_rows",
    "load_results",
    "read_manifest",
    "results_dir",
    "rows_table",
    "sweep_status",
    "task_file_name",
    "write_manifest",
    "write_task_result",
]

#: One row per (point, trial). Closed loop fills the assisted / unassisted columns; open loop
#: leaves them null and fills ``trial_id`` from the tables. Detection columns refer to the
#: assisted run in closed loop and to the counterfactual replay in open loop.
RESULTS = pa.schema(
    [
        ("point_hash", pa.string()),
        ("trial", pa.int64()),  # trial index within the point (the seed's spawn key)
        ("kind", pa.string()),  # closed-loop | open-loop
        ("trial_id", pa.string()),
        ("subject", pa.int64()),  # simulated subject index (closed loop), null in open loop
        ("seed", pa.int64()),  # the sweep seed; the trial's stream is (seed, trial)
        ("task", pa.string()),  # knob, plate, plate_to_knob, ...
        ("status", pa.string()),  # ok | failed
        ("error", pa.string()),  # null when ok
        ("completed_assisted", pa.bool_()),
        ("duration_assisted_s", pa.float64()),
        ("completed_unassisted", pa.bool_()),
        ("duration_unassisted_s", pa.float64()),
        ("saving", pa.float64()),  # 1 - assisted / unassisted duration of the same trial
        ("overshoot_rad", pa.float64()),
        ("wrong_assist_s", pa.float64()),  # assistance on toward a configuration not asked for
        ("toggles", pa.int64()),  # changes of the user's assistance key
        ("n_frames", pa.int64()),
        ("frames_to_detection", pa.int64()),  # null when never detected (right-censored)
        ("detected", pa.bool_()),
        ("false_switches", pa.int64()),  # windowed intention changes to a wrong configuration
    ]
)

_FILE_PREFIX = "part-"


@dataclass(frozen=True)
class SweepStatus:
    """Progress of a sweep's output directory.

    Attributes:
        name: the sweep's name.
        points: number of points planned.
        trials_planned: points × trials per point.
        trials_done: trials with a result row (ok or failed) for a planned point.
        trials_failed: of those, failed ones.
        files: result files present.
        stale_files: result files whose point is not in the current plan (an edited sweep).
    """

    name: str
    points: int
    trials_planned: int
    trials_done: int
    trials_failed: int
    files: int
    stale_files: int

    @property
    def complete(self) -> bool:
        """Whether every planned trial has a result row."""
        return self.trials_done >= self.trials_planned

    def summary(self) -> str:
        """One line for the terminal."""
        pct = 100.0 * self.trials_done / self.trials_planned if self.trials_planned else 100.0
        stale = f", {self.stale_files} stale file(s)" if self.stale_files else ""
        return (
            f"sweep {self.name}: {self.trials_done}/{self.trials_planned} trials ({pct:.1f}%) "
            f"over {self.points} points, {self.trials_failed} failed, {self.files} files{stale}"
        )


def results_dir(out: str | Path) -> Path:
    """The ``results/`` folder of a sweep output directory."""
    return contained(out, "results")


def task_file_name(point_hash: str, trials: Iterable[int]) -> str:
    """File name of one task's rows; unique because a task holds only trials not yet done."""
    t = sorted(trials)
    return f"{_FILE_PREFIX}{point_hash[:20]}-{t[0]:06d}-{t[-1]:06d}.parquet"


def _conform(table: pa.Table) -> pa.Table:
    missing = [f.name for f in RESULTS if f.name not in table.column_names]
    if missing:
        raise SweepError(f"task result lacks column(s) {missing}")
    extra = sorted(set(table.column_names) - set(RESULTS.names))
    if extra:
        raise SweepError(f"task result has unknown column(s) {extra}")
    return table.select(RESULTS.names).cast(RESULTS)


def write_task_result(
    out: str | Path, point_hash: str, trials: Iterable[int], table: pa.Table
) -> Path:
    """Write one task's rows atomically and return the file.

    Raises:
        SweepError: the rows do not conform to :data:`RESULTS` or are not exactly the task's
            (point, trial) keys.
    """
    trials = sorted(trials)
    table = _conform(table)
    keys = list(
        zip(table.column("point_hash").to_pylist(), table.column("trial").to_pylist(), strict=True)
    )
    expected = [(point_hash, t) for t in trials]
    if sorted(keys) != expected:
        raise SweepError(
            f"task result for point {point_hash[:12]} has keys that are not its trials {trials}"
        )
    table = table.sort_by([("trial", "ascending")])
    path = results_dir(out) / task_file_name(point_hash, trials)
    atomic_write_parquet(path, table)
    return path


def rows_table(rows: Sequence[Mapping[str, Any]]) -> pa.Table:
    """Rows (dicts keyed by :data:`RESULTS` column names; absent columns are null) as a table.

    Raises:
        SweepError: a row has a key that is not a results column.
    """
    for row in rows:
        extra = sorted(set(row) - set(RESULTS.names))
        if extra:
            raise SweepError(f"result row has unknown column(s) {extra}")
    cols = {name: [row.get(name) for row in rows] for name in RESULTS.names}
    return pa.table(cols, schema=RESULTS)


def failed_rows(
    point_hash: str, trials: Iterable[int], *, kind: str, seed: int, error: str
) -> pa.Table:
    """Rows recording that every trial of a task failed with ``error``."""
    trials = sorted(trials)
    n = len(trials)
    cols: dict[str, list[Any]] = {name: [None] * n for name in RESULTS.names}
    cols["point_hash"] = [point_hash] * n
    cols["trial"] = trials
    cols["kind"] = [kind] * n
    cols["seed"] = [seed] * n
    cols["status"] = ["failed"] * n
    cols["error"] = [error] * n
    return pa.table(cols, schema=RESULTS)


def _files(out: str | Path) -> list[Path]:
    d = results_dir(out)
    if not d.is_dir():
        return []
    return sorted(p for p in d.glob(f"{_FILE_PREFIX}*.parquet") if p.is_file())


def _read(path: Path, columns: list[str] | None = None) -> pa.Table:
    try:
        return pq.read_table(path, columns=columns)
    except (OSError, pa.ArrowException) as exc:
        raise SweepError(
            f"{path}: unreadable results file ({exc}); delete it to redo its task"
        ) from exc


def done_keys(out: str | Path) -> dict[str, set[int]]:
    """Trials that have a result row, by point hash."""
    done: dict[str, set[int]] = {}
    for path in _files(out):
        t = _read(path, ["point_hash", "trial"])
        for h, trial in zip(
            t.column("point_hash").to_pylist(), t.column("trial").to_pylist(), strict=True
        ):
            done.setdefault(h, set()).add(int(trial))
    return done


def drop_failed(out: str | Path) -> int:
    """Delete every results file that holds a failed trial, so a re-run redoes those tasks.

    Returns:
        The number of files deleted.
    """
    n = 0
    for path in _files(out):
        status = _read(path, ["status"]).column("status").to_pylist()
        if any(s != "ok" for s in status):
            path.unlink()
            n += 1
    return n


def load_results(out: str | Path, *, points: Iterable[str] | None = None) -> pd.DataFrame:
    """Every result row (of ``points`` when given), sorted by (point hash, trial).

    Raises:
        SweepError: two files hold the same (point, trial) key.
    """
    wanted = set(points) if points is not None else None
    tables = [_read(p) for p in _files(out)]
    table = pa.concat_tables(tables) if tables else RESULTS.empty_table()
    df = table.to_pandas()
    if wanted is not None:
        df = df[df["point_hash"].isin(wanted)]
    dup = df.duplicated(["point_hash", "trial"], keep=False)
    if dup.any():
        first = df[dup].iloc[0]
        raise SweepError(
            f"{results_dir(out)}: (point {first['point_hash'][:12]}, trial {first['trial']}) "
            "appears in more than one results file"
        )
    return df.sort_values(["point_hash", "trial"], kind="stable").reset_index(drop=True)


def write_manifest(
    out: str | Path, sweep: Mapping[str, Any], points: Iterable[Mapping[str, Any]]
) -> None:
    """Write ``sweep.json`` (configuration, base, plan size) and ``points.json``."""
    atomic_write_json(contained(out, "sweep.json"), dict(sweep))
    atomic_write_json(contained(out, "points.json"), list(points))


def read_manifest(out: str | Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Read ``sweep.json`` and ``points.json`` of a sweep output directory.

    Raises:
        SweepError: they are missing or not valid JSON.
    """
    try:
        sweep = json.loads(contained(out, "sweep.json").read_text(encoding="utf-8"))
        points = json.loads(contained(out, "points.json").read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise SweepError(
            f"{out}: not a sweep output directory (no {Path(exc.filename).name})"
        ) from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise SweepError(f"{out}: unreadable sweep manifest ({exc})") from exc
    return sweep, points


def sweep_status(out: str | Path) -> SweepStatus:
    """Progress of the sweep in ``out``, from its manifest and the result files present."""
    sweep, points = read_manifest(out)
    planned = {p["hash"] for p in points}
    per_point = int(sweep["trials_per_point"])
    done = failed = files = stale = 0
    for path in _files(out):
        t = _read(path, ["point_hash", "status"])
        hashes = t.column("point_hash").to_pylist()
        files += 1
        if not hashes or hashes[0] not in planned:
            stale += 1
            continue
        status = t.column("status").to_pylist()
        done += len(status)
        failed += sum(s != "ok" for s in status)
    return SweepStatus(
        name=str(sweep["name"]),
        points=len(planned),
        trials_planned=len(planned) * per_point,
        trials_done=done,
        trials_failed=failed,
        files=files,
        stale_files=stale,
    )
