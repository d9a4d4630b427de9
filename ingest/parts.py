"""Per-log table parts, written while the log is read (frames one row group per trial).

A log's part is a folder holding its ``trials``, ``events``, ``configurations`` and ``report``
tables and its frames in segments ``frames-000.parquet``, ... (a new segment starts only if the
number of grasp configurations changes between trials); each trial's frames are row groups of
at most :data:`ingest.frames.ROWS_PER_GROUP` rows. The folder is built under a temporary
name and renamed when the log is done, so a failed or killed ingest leaves no part; the final
tables are concatenated from parts in a fixed order (:mod:`ingest.run`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pyarrow as pa
import pyarrow.parquet as pq

from preshape.ingest.frames import estimate_rate_hz, iter_frames
from preshape.tables import CONFIGURATIONS, EVENTS, TRIALS, design_fields

if TYPE_CHECKING:
    from pathlib import Path

    import numpy as np

    from preshape.ingest.frames import AlignedStream
    from preshape.ingest.logfile import TrialMeta, _LogIngest

__all__ = ["PartWriter"]


class PartWriter:
    """Collects one log's tables in ``folder`` (which the caller renames when done)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.trials: list[dict[str, object]] = []
        self.events: list[dict[str, object]] = []
        self.configurations: list[dict[str, object]] = []
        self.n_frames = 0
        self.problems: list[str] = []
        self._writer: pq.ParquetWriter | None = None
        self._n_conf: int | None = None
        self._segment = 0

    @property
    def n_trials(self) -> int:
        """Trials written so far."""
        return len(self.trials)

    def _frames_writer(self, n_configurations: int, schema: pa.Schema) -> pq.ParquetWriter:
        if self._writer is not None and self._n_conf == n_configurations:
            return self._writer
        if self._writer is not None:
            self._writer.close()
            self._segment += 1
        path = self.folder / f"frames-{self._segment:03d}.parquet"
        self._writer = pq.ParquetWriter(
            path, schema, compression="lz4", use_dictionary=["trial_id"]
        )
        self._n_conf = n_configurations
        return self._writer

    def write_trial(
        self,
        log: _LogIngest,
        trial: TrialMeta,
        t_end_ns: int,
        clock_t: np.ndarray,
        streams: dict[str, tuple[str, AlignedStream]],
        flags: list[str],
    ) -> None:
        """Append one trial: its frames row groups and its trials/events/configuration rows.

        A trial id the log already used is not written twice: it is noted in ``problems``.
        """
        if any(t["trial_id"] == trial.trial_id for t in self.trials):
            self.problems.append(
                f"trial id {trial.trial_id} repeats in the log: later one left out"
            )
            return
        scene = log.scene
        n_conf = scene.n if scene is not None else 0
        rate_hz = estimate_rate_hz(clock_t)
        for table in iter_frames(trial.trial_id, clock_t, streams, scene, n_conf):
            self._frames_writer(n_conf, table.schema).write_table(table)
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
                "source": log.rel_source,
                "source_format": log.source.format,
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
        quats = log.scene_quats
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
            pq.write_table(
                pa.Table.from_pylist(rows, schema=schema), self.folder / f"{name}.parquet"
            )
        pq.write_table(report, self.folder / "report.parquet")

    def abort(self) -> None:
        """Close open files after a failure (the caller removes the folder)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
