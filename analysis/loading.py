"""Read the persisted outputs of the earlier stages (ingest tables, a replay run) for analysis.

Only the columns the analysis needs are read, and they are checked here, once, so that every
later function can rely on them; a missing file or column raises :class:`AnalysisError` naming
the file and what was expected. Frames tables can be large (one row per 450 Hz control frame),
so they are read column-selectively and, where possible, for a subset of trials.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from preshape.analysis.errors import AnalysisError
from preshape.jsonio import loads_strict

__all__ = [
    "ReplayRun",
    "StudyTables",
    "configuration_names",
    "frame_columns",
    "load_replay",
    "load_tables",
    "read_frames",
]

TRIAL_COLUMNS = (
    "trial_id",
    "study",
    "subject",
    "trial_index",
    "phase",
    "mode",
    "target",
    "change_to",
    "change_time_s",
    "task",
    "start_kind",
    "duration_s",
    "completed",
    "n_frames",
    "rate_hz",
    "seed",
    "quality_flags",
)
#: Read when present (synthetic design fields, ``preshape.tables.TRIAL_DESIGN_FIELDS``); tables
#: of recordings, or from before these columns existed, get them as nulls.
TRIAL_OPTIONAL_COLUMNS = ("pair_id", "start_error_deg", "start_error_other_deg", "onset_s")
CONFIGURATION_COLUMNS = ("trial_id", "index", "name")
REPLAY_TRIAL_COLUMNS = ("trial_id", "replay_mode", "status", "error", "n_frames", "duration_s")


@dataclass(frozen=True)
class StudyTables:
    """The ingest tables of one study.

    Attributes:
        root: the tables directory.
        trials: one row per trial (the columns of :data:`TRIAL_COLUMNS` and
            :data:`TRIAL_OPTIONAL_COLUMNS`, the latter null when the tables lack them).
        configurations: one row per trial and configuration (trial_id, index, name, ...).
        ingest_report: the ingest report, or an empty frame when the file is absent.
        frames_path: path of ``frames.parquet`` (read lazily with :func:`read_frames`).
    """

    root: Path
    trials: pd.DataFrame
    configurations: pd.DataFrame
    ingest_report: pd.DataFrame
    frames_path: Path


@dataclass(frozen=True)
class ReplayRun:
    """One replay run.

    Attributes:
        root: the run directory.
        trials: one row per replayed trial (``preshape.tables.REPLAY_TRIALS``).
        run: the content of ``run.json`` (empty when absent).
        frames_path: path of the run's ``frames.parquet``.
    """

    root: Path
    trials: pd.DataFrame
    run: dict[str, object]
    frames_path: Path


def _read_parquet(
    path: Path, required: Sequence[str], optional: Sequence[str] = ()
) -> pd.DataFrame:
    if not path.is_file():
        raise AnalysisError(f"{path}: file not found (run the stage that writes it first)")
    try:
        schema = pq.read_schema(path)
    except (OSError, pa.ArrowException) as exc:
        raise AnalysisError(f"{path}: not a readable Parquet file ({exc})") from None
    missing = [c for c in required if c not in schema.names]
    if missing:
        raise AnalysisError(f"{path}: missing column(s) {missing}; has {schema.names}")
    columns = list(required) + [c for c in optional if c in schema.names]
    return pq.read_table(path, columns=columns).to_pandas()


def load_tables(root: str | Path) -> StudyTables:
    """Read ``trials``, ``configurations`` and (if present) ``ingest_report`` of a tables dir.

    Raises:
        AnalysisError: a file or a required column is missing, or trial ids repeat.
    """
    root = Path(root)
    trials = _read_parquet(root / "trials.parquet", TRIAL_COLUMNS, TRIAL_OPTIONAL_COLUMNS)
    for column in TRIAL_OPTIONAL_COLUMNS:
        if column not in trials.columns:
            trials[column] = None if column == "pair_id" else float("nan")
    if trials["trial_id"].duplicated().any():
        dup = sorted(trials.loc[trials["trial_id"].duplicated(), "trial_id"].unique())[:5]
        raise AnalysisError(f"{root / 'trials.parquet'}: trial_id repeats, e.g. {dup}")
    configurations = _read_parquet(root / "configurations.parquet", CONFIGURATION_COLUMNS)
    report_path = root / "ingest_report.parquet"
    ingest_report = (
        _read_parquet(report_path, ("file", "status"), ("error", "topic", "flags"))
        if report_path.is_file()
        else pd.DataFrame(columns=["file", "status", "error", "topic", "flags"])
    )
    trials = trials.sort_values("trial_id", kind="stable").reset_index(drop=True)
    return StudyTables(root, trials, configurations, ingest_report, root / "frames.parquet")


def load_replay(root: str | Path) -> ReplayRun:
    """Read a replay run's ``trials.parquet`` and ``run.json``.

    Raises:
        AnalysisError: ``trials.parquet`` or a required column is missing, or ``run.json`` is
            not a JSON object.
    """
    root = Path(root)
    trials = _read_parquet(
        root / "trials.parquet",
        REPLAY_TRIAL_COLUMNS,
        ("completed", "intention_agreement", "max_q_divergence_rad", "seed"),
    )
    run: dict[str, object] = {}
    run_path = root / "run.json"
    if run_path.is_file():
        try:
            loaded = loads_strict(run_path.read_text(encoding="utf-8"))  # no repeated key
        except (OSError, ValueError) as exc:
            raise AnalysisError(f"{run_path}: not valid JSON ({exc})") from None
        if not isinstance(loaded, dict):
            raise AnalysisError(f"{run_path}: expected a JSON object, got {type(loaded).__name__}")
        run = loaded
    trials = trials.sort_values("trial_id", kind="stable").reset_index(drop=True)
    return ReplayRun(root, trials, run, root / "frames.parquet")


def frame_columns(path: str | Path) -> list[str]:
    """The column names of a frames table (empty when the file is absent or unreadable)."""
    try:
        return list(pq.read_schema(Path(path)).names)
    except (OSError, pa.ArrowException):
        return []


def read_frames(
    path: str | Path, columns: Sequence[str], trial_ids: Sequence[str] | None = None
) -> pd.DataFrame:
    """Read ``columns`` of a frames table (only ``trial_ids`` when given), sorted by trial, frame.

    ``trial_id`` is a categorical column whose categories are the trials read, in sorted order
    (so it sorts as the strings do): a study's frames are millions of rows, and one Python
    string per row was most of the analysis's memory (2.1 GB for 11 M frames).

    Raises:
        AnalysisError: the file or a column is missing.
    """
    path = Path(path)
    if not path.is_file():
        raise AnalysisError(f"{path}: file not found (run the stage that writes it first)")
    wanted = list(dict.fromkeys(["trial_id", "frame", *columns]))
    schema = pq.read_schema(path)
    missing = [c for c in wanted if c not in schema.names]
    if missing:
        raise AnalysisError(f"{path}: missing column(s) {missing}")
    filters = None
    if trial_ids is not None:
        filters = pc.field("trial_id").isin(pa.array(list(trial_ids), pa.string()))
    table = pq.read_table(path, columns=wanted, filters=filters)
    # encoded after the read: asking the reader for a dictionary column (read_dictionary) loses
    # the row-group pruning of the filter (one trial of 5120: 0.36 s -> 5.4 s)
    k = table.schema.get_field_index("trial_id")
    table = table.set_column(k, "trial_id", pc.dictionary_encode(table.column(k)))
    df = table.to_pandas()
    ids = df["trial_id"].cat.remove_unused_categories()
    df["trial_id"] = ids.cat.reorder_categories(sorted(ids.cat.categories))
    return df.sort_values(["trial_id", "frame"], kind="stable").reset_index(drop=True)


def configuration_names(
    configurations: pd.DataFrame, source: str = "configurations"
) -> tuple[str, ...]:
    """The configuration names in state order, checked to be the same for every trial.

    Raises:
        AnalysisError: the table is empty, or trials disagree on the names or their order.
    """
    if configurations.empty:
        raise AnalysisError(f"{source}: no grasp configurations")
    per_trial = (
        configurations.sort_values(["trial_id", "index"], kind="stable")
        .groupby("trial_id", sort=True)["name"]
        .agg(tuple)
    )
    distinct = sorted(set(per_trial))
    if len(distinct) != 1:
        raise AnalysisError(
            f"{source}: trials disagree on the grasp configurations: {distinct[:3]}; "
            "the analysis needs one state order for the whole study"
        )
    return distinct[0]
