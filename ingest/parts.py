"""Per-log table parts, written while the log is read (frames one record batch per slice).

A log's part is a folder holding its ``trials``, ``events``, ``configurations`` and ``report``
tables and its frames in segments ``frames-000.arrow``, ... (a new segment starts only if the
number of grasp configurations changes between trials); each trial's frames are record batches
of at most :data:`ingest.frames.ROWS_PER_GROUP` rows, each of which becomes one row group of
``frames.parquet``. The folder is built under a temporary name and renamed when the log is
done, so a failed or killed ingest leaves no part; the final tables are concatenated from parts
in a fixed order (:mod:`ingest.run`), reading them with :func:`read_part_table` and
:class:`PartFrames`.

Why Arrow IPC files and not Parquet: a part is written once and read once, by this package, and
a study of many small logs has many parts. Parquet's per-file cost (footer, statistics,
encodings, about a millisecond to write and another to open and read) was a third of the
ingest of 320 one-trial logs; an IPC file is the in-memory layout written out (frames with LZ4
buffers, as the Parquet parts were).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import pyarrow as pa

from preshape.arrow import table_from_rows
from preshape.ingest.frames import estimate_rate_hz, iter_frames
from preshape.tables import CONFIGURATIONS, EVENTS, TRIALS, design_fields

if TYPE_CHECKING:
    from collections.abc import Iterator, Sequence
    from pathlib import Path

    import numpy as np

    from preshape.ingest.frames import AlignedStream
    from preshape.model import GraspConfigurations

__all__ = ["PartFrames", "PartWriter", "TrialMeta", "is_complete_part", "read_part_table"]

#: the file a part writes last: a part folder without it is not a part
_REPORT = "report.arrow"
_FRAMES_OPTIONS = pa.ipc.IpcWriteOptions(compression="lz4")


@dataclass
class TrialMeta:
    """What the start event (or sidecar / file name) says about a trial.

    Built by :mod:`ingest.logfile` as it segments a log, written by :meth:`PartWriter.write_trial`
    (here, so that the writer need not import the module that reads the log).
    """

    trial_id: str
    study: str | None
    subject: str | None
    trial_index: int | None
    phase: str | None
    mode: str | None
    target: str | None
    change_to: str | None
    start_kind: str | None
    seed: int | None
    t_start_ns: int
    t_end_ns: int | None = None
    completed: bool | None = False  # None: a trial without a task (no target)
    change_time_ns: int | None = None
    events: list[tuple[int, str, str, str]] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)
    whole_log: bool = False
    #: events of a kind outside ``tables.EVENT_KINDS``: kind -> count (kept in the events table)
    unknown_kinds: dict[str, int] = field(default_factory=dict)


def _write_table(path: Path, table: pa.Table) -> None:
    """One small table as an (uncompressed) Arrow IPC file."""
    with pa.ipc.new_file(path, table.schema) as writer:
        writer.write_table(table)


def read_part_table(folder: Path, name: str) -> pa.Table:
    """The part's table ``name`` (``trials``, ``events``, ``configurations`` or ``report``)."""
    with pa.ipc.open_file(pa.OSFile(str(folder / f"{name}.arrow"))) as reader:
        return reader.read_all()


def is_complete_part(folder: Path) -> bool:
    """Whether ``folder`` holds a finished part (of this part format)."""
    return (folder / _REPORT).is_file()


class PartWriter:
    """Collects one log's tables in ``folder`` (which the caller renames when done)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.trials: list[dict[str, object]] = []
        self.events: list[dict[str, object]] = []
        self.configurations: list[dict[str, object]] = []
        self.n_frames = 0
        self.problems: list[str] = []
        self._writer: pa.ipc.RecordBatchFileWriter | None = None
        self._n_conf: int | None = None
        self._segment = 0

    @property
    def n_trials(self) -> int:
        """Trials written so far."""
        return len(self.trials)

    def _frames_writer(
        self, n_configurations: int, schema: pa.Schema
    ) -> pa.ipc.RecordBatchFileWriter:
        if self._writer is not None and self._n_conf == n_configurations:
            return self._writer
        if self._writer is not None:
            self._writer.close()
            self._segment += 1
        path = self.folder / f"frames-{self._segment:03d}.arrow"
        self._writer = pa.ipc.new_file(path, schema, options=_FRAMES_OPTIONS)
        self._n_conf = n_configurations
        return self._writer

    def write_trial(
        self,
        trial: TrialMeta,
        t_end_ns: int,
        clock_t: np.ndarray,
        streams: dict[str, tuple[str, AlignedStream]],
        flags: list[str],
        *,
        source: str,
        source_format: str,
        scene: GraspConfigurations | None,
        scene_quats: np.ndarray | None,
    ) -> None:
        """Append one trial: its frames row groups and its trials/events/configuration rows.

        A trial id the log already used is not written twice: it is noted in ``problems``.

        Args:
            trial: what the log says about the trial.
            t_end_ns: its end (log time).
            clock_t: (T,) the frame times.
            streams: the aligned streams, by role.
            flags: the trial's quality flags.
            source: the log's path relative to the ingested folder (the ``source`` column).
            source_format: the log's format (``source_format``).
            scene: the grasp configurations in hand, if the log published them.
            scene_quats: (N, 4) their desired orientations as logged (set with ``scene``).
        """
        if any(t["trial_id"] == trial.trial_id for t in self.trials):
            self.problems.append(
                f"trial id {trial.trial_id} repeats in the log: later one left out"
            )
            return
        n_conf = scene.n if scene is not None else 0
        rate_hz = estimate_rate_hz(clock_t)
        for table in iter_frames(trial.trial_id, clock_t, streams, scene, n_conf):
            # one record batch per slice: the slice's row group in frames.parquet
            batch = table.combine_chunks().to_batches()[0]
            self._frames_writer(n_conf, table.schema).write_batch(batch)
        self.n_frames += len(clock_t)
        target, change_to = trial.target, trial.change_to
        task = None if target is None else (f"{target}_to_{change_to}" if change_to else target)
        change_time = (
            None
            if trial.change_time_ns is None
            else (trial.change_time_ns - trial.t_start_ns) / 1e9
        )
        self.trials.append(
            {
                "trial_id": trial.trial_id,
                "study": trial.study,
                "subject": trial.subject,
                "trial_index": trial.trial_index,
                "phase": trial.phase,
                "mode": trial.mode,
                "target": target,
                "change_to": change_to,
                "change_time_s": change_time,
                "task": task,
                "start_kind": trial.start_kind,
                "t_start_ns": trial.t_start_ns,
                "t_end_ns": t_end_ns,
                "duration_s": (t_end_ns - trial.t_start_ns) / 1e9,
                "completed": trial.completed,
                "n_frames": len(clock_t),
                "rate_hz": None if rate_hz != rate_hz else rate_hz,
                "source": source,
                "source_format": source_format,
                "seed": trial.seed,
                "has_arm": "arm_joints" in streams or "gripper_pose" in streams,
                "quality_flags": ",".join(sorted(set(flags))),
                # pair, start errors and onset of a synthetic trial (None for other logs)
                **design_fields(next((d for _, e, _, d in trial.events if e == "start"), "")),
            }
        )
        for t_ns, event, ev_target, detail in trial.events:
            self.events.append(
                {
                    "trial_id": trial.trial_id,
                    "t_ns": t_ns,
                    "t_s": (t_ns - trial.t_start_ns) / 1e9,
                    "event": event,
                    "target": ev_target,
                    "detail": detail,
                }
            )
        quats = scene_quats
        if scene is not None and quats is not None:  # the /scene sink sets the two together
            for j, name in enumerate(scene.names):
                c, p, q = scene.alignment_vectors[j], scene.desired_positions_m[j], quats[j]
                self.configurations.append(
                    {
                        "trial_id": trial.trial_id,
                        "index": j,
                        "name": name,
                        **dict(zip(("cx", "cy", "cz"), map(float, c), strict=True)),
                        **dict(zip(("px", "py", "pz"), map(float, p), strict=True)),
                        **dict(zip(("qx", "qy", "qz", "qw"), map(float, q), strict=True)),
                    }
                )

    def close(self, report: pa.Table) -> None:
        """Finish the frames segment and write the small tables and the report rows."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        for name, rows, schema in (
            ("trials", self.trials, TRIALS),
            ("events", self.events, EVENTS),
            ("configurations", self.configurations, CONFIGURATIONS),
        ):
            _write_table(self.folder / f"{name}.arrow", table_from_rows(rows, schema))
        _write_table(self.folder / _REPORT, report)

    def abort(self) -> None:
        """Close open files after a failure (the caller removes the folder)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def reset(self) -> None:
        """Forget every trial written, as if new (the log is read again in time order)."""
        self.abort()
        for segment in self.folder.glob("frames-*"):
            segment.unlink()
        self.__init__(self.folder)  # type: ignore[misc]


class PartFrames:
    """The frames of several parts, found by (part, trial) and read one part at a time.

    Scanning reads only the trial id of each record batch: that column alone is read and
    decompressed (reading the whole batches took 0.9-1.3 s of a 320-log ingest). A part's file
    is opened again when its batches are wanted, and only the last one opened is kept open
    (the assembly reads the parts mostly in order), so a study of thousands of logs never holds
    thousands of files.
    A batch is read from the file, not memory-mapped: the pages of a mapped file stay resident
    while it is open, and the batches are LZ4-compressed (decompressed into new buffers
    anyway), so mapping only added the file's size to the process's memory (one 1 M-message
    log: peak 315 MB mapped, 278 MB read).

    Args:
        parts: the part folders, indexed by position.
    """

    def __init__(self, parts: Sequence[Path]) -> None:
        self._where: dict[tuple[int, str], list[tuple[Path, int]]] = {}
        self.n_configurations = 0
        for part, folder in enumerate(parts):
            for path in sorted(folder.glob("frames-*.arrow")):
                with pa.ipc.open_file(pa.OSFile(str(path))) as reader:  # the schema only
                    names = reader.schema.names
                n_conf = sum(1 for n in names if n.startswith("obs_"))
                self.n_configurations = max(self.n_configurations, n_conf)
                # each batch's trial id: only that column is read and decompressed
                only_id = pa.ipc.IpcReadOptions(included_fields=[names.index("trial_id")])
                with pa.ipc.open_file(pa.OSFile(str(path)), options=only_id) as reader:
                    for i in range(reader.num_record_batches):
                        trial_id = reader.get_batch(i).column(0)[0].as_py()
                        self._where.setdefault((part, trial_id), []).append((path, i))
        self._open: tuple[Path, pa.ipc.RecordBatchFileReader] | None = None

    def batches(self, part: int, trial_id: str) -> Iterator[pa.RecordBatch]:
        """The record batches of one trial of one part, in the order they were written."""
        for path, i in self._where.get((part, trial_id), []):
            if self._open is None or self._open[0] != path:
                self.close()
                self._open = (path, pa.ipc.open_file(pa.OSFile(str(path))))
            yield self._open[1].get_batch(i)

    def close(self) -> None:
        """Release the file kept open."""
        self._open = None
