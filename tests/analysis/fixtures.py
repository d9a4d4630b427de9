"""Small hand-built studies with exactly the stage schemas, for the analysis and report tests.

``write_study`` writes an ingest tables directory (``preshape.tables`` schemas) and a replay run
directory (``REPLAY_TRIALS``, ``replay_frames_schema``) from a list of :class:`TrialSpec`, so a
test states the durations and per-frame intentions it needs and computes the expected numbers by
hand. The tests at the bottom check that the builder really produces the contract's schemas.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from preshape import tables as T
from preshape.io import seal

NAMES = ("knob", "plate")
C = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


@dataclass
class TrialSpec:
    """One trial of a hand-built study; ``intention`` (per frame) sets the replay's output."""

    subject: str
    phase: str
    mode: str
    target: str
    duration_s: float
    intention: Sequence[int] | None = None
    change_to: str | None = None
    change_time_s: float | None = None
    completed: bool = True
    replay_status: str = "ok"
    replay_error: str | None = None
    quality_flags: str = ""
    start_kind: str = "random"
    obs: np.ndarray | None = field(default=None, repr=False)
    # the synthetic design fields of the trials table (None: a recording of people)
    pair_id: str | None = None
    start_error_deg: float | None = None
    start_error_other_deg: float | None = None
    onset_s: float | None = None
    # the replay's per-frame damping λ² (None: zeros, never damped)
    damping: Sequence[float] | None = None

    @property
    def task(self) -> str:
        return self.target if self.change_to is None else f"{self.target}_to_{self.change_to}"


@dataclass(frozen=True)
class WrittenStudy:
    tables: Path
    replay: Path
    trial_ids: list[str]


def _columns(schema: pa.Schema, data: dict[str, object], n: int) -> pa.Table:
    arrays = []
    for f in schema:
        if f.name in data:
            arrays.append(pa.array(data[f.name], type=f.type))
        elif pa.types.is_floating(f.type):
            arrays.append(pa.array(np.zeros(n), type=f.type))
        elif pa.types.is_boolean(f.type):
            arrays.append(pa.array(np.zeros(n, bool), type=f.type))
        elif pa.types.is_integer(f.type):
            arrays.append(pa.array(np.full(n, -1), type=f.type))
        else:
            arrays.append(pa.array([""] * n, type=f.type))
    return pa.Table.from_arrays(arrays, schema=schema)


def write_study(
    root: Path,
    specs: Sequence[TrialSpec],
    *,
    rate_hz: float = 50.0,
    study: str = "fixture",
    seed: int | None = 7,
    replay_mode: str = "fidelity",
) -> WrittenStudy:
    """Write ``root/tables`` and ``root/replay`` for ``specs`` (trial ids in protocol order)."""
    tables, replay = root / "tables", root / "replay"
    tables.mkdir(parents=True, exist_ok=True)
    replay.mkdir(parents=True, exist_ok=True)
    counters: dict[tuple[str, str], int] = {}
    trial_rows: dict[str, list[object]] = {f.name: [] for f in T.TRIALS}
    frames_parts, replay_parts, conf_parts, event_parts = [], [], [], []
    replay_rows: dict[str, list[object]] = {f.name: [] for f in T.REPLAY_TRIALS}
    ids = []
    for index, s in enumerate(specs):
        k = counters.get((s.subject, s.phase), 0)
        counters[(s.subject, s.phase)] = k + 1
        tid = f"{s.subject}-{s.phase}-{k:03d}"
        ids.append(tid)
        n = len(s.intention) if s.intention is not None else max(1, round(s.duration_s * rate_hz))
        row = {
            "trial_id": tid, "study": study, "subject": s.subject, "trial_index": index,
            "phase": s.phase, "mode": s.mode, "target": s.target, "change_to": s.change_to,
            "change_time_s": s.change_time_s, "task": s.task, "start_kind": s.start_kind,
            "t_start_ns": index * 10**11, "t_end_ns": index * 10**11 + int(s.duration_s * 1e9),
            "duration_s": s.duration_s, "completed": s.completed, "n_frames": n,
            "rate_hz": rate_hz, "source": f"{tid}.mcap", "source_format": "mcap", "seed": seed,
            "has_arm": True, "quality_flags": s.quality_flags, "pair_id": s.pair_id,
            "start_error_deg": s.start_error_deg, "start_error_other_deg": s.start_error_other_deg,
            "onset_s": s.onset_s,
        }  # fmt: skip
        for key, value in row.items():
            trial_rows[key].append(value)
        frame = np.arange(n)
        t_s = frame / rate_hz
        intention = np.asarray(s.intention if s.intention is not None else np.full(n, -1))
        obs = s.obs if s.obs is not None else np.zeros((n, len(NAMES)))
        data: dict[str, object] = {"trial_id": [tid] * n, "frame": frame, "t_s": t_s}
        data.update({f"obs_{j}": obs[:, j] for j in range(len(NAMES))})
        data["logged_intention"] = intention
        data["gripper_qw"] = np.ones(n)
        frames_parts.append(_columns(T.frames_schema(len(NAMES)), data, n))
        rdata = dict(data)
        rdata.update(intention=intention, online_state=intention, gripper_qw=np.ones(n))
        if s.damping is not None:
            rdata["damping"] = np.asarray(s.damping, dtype=float)  # one value per frame
        replay_parts.append(_columns(T.replay_frames_schema(len(NAMES)), rdata, n))
        conf_parts.append(
            {
                "trial_id": [tid] * len(NAMES), "index": list(range(len(NAMES))),
                "name": list(NAMES), "cx": C[:, 0], "cy": C[:, 1], "cz": C[:, 2],
                "px": [0.5, 0.6], "py": [0.0, 0.1], "pz": [0.3, 0.2],
                "qx": [0.0, 0.0], "qy": [0.0, 0.0], "qz": [0.0, 0.0], "qw": [1.0, 1.0],
            }
        )  # fmt: skip
        event_parts.append(
            {
                "trial_id": [tid, tid], "t_ns": [row["t_start_ns"], row["t_end_ns"]],
                "t_s": [0.0, s.duration_s],
                "event": ["start", "complete" if s.completed else "abort"],
                "target": [s.target, s.change_to or s.target], "detail": ["", ""],
            }
        )  # fmt: skip
        rrow = {
            "trial_id": tid, "replay_mode": replay_mode, "status": s.replay_status,
            "error": s.replay_error, "n_frames": n, "duration_s": s.duration_s,
            "completed": s.completed, "max_q_divergence_rad": 0.0,
            "max_gripper_divergence_rad": 0.0, "intention_agreement": 1.0, "seed": seed,
        }  # fmt: skip
        for key, value in rrow.items():
            replay_rows[key].append(value)
    pq.write_table(pa.Table.from_pydict(trial_rows, schema=T.TRIALS), tables / "trials.parquet")
    pq.write_table(pa.concat_tables(frames_parts), tables / "frames.parquet")
    conf = {f.name: [v for p in conf_parts for v in p[f.name]] for f in T.CONFIGURATIONS}
    pq.write_table(
        pa.Table.from_pydict(conf, schema=T.CONFIGURATIONS), tables / "configurations.parquet"
    )
    ev = {f.name: [v for p in event_parts for v in p[f.name]] for f in T.EVENTS}
    pq.write_table(pa.Table.from_pydict(ev, schema=T.EVENTS), tables / "events.parquet")
    report = {
        "file": [f"{t}.mcap" for t in ids], "format": ["mcap"] * len(ids),
        "status": ["ok"] * len(ids), "error": [None] * len(ids), "topic": [None] * len(ids),
        "declared": [None] * len(ids), "read": [None] * len(ids), "flags": [""] * len(ids),
        "sha256": ["0" * 64] * len(ids),
    }  # fmt: skip
    pq.write_table(
        pa.Table.from_pydict(report, schema=T.INGEST_REPORT), tables / "ingest_report.parquet"
    )
    pq.write_table(
        pa.Table.from_pydict(replay_rows, schema=T.REPLAY_TRIALS), replay / "trials.parquet"
    )
    pq.write_table(pa.concat_tables(replay_parts), replay / "frames.parquet")
    (replay / "run.json").write_text(
        json.dumps({"replay_mode": replay_mode, "config": {"window": 100, "s_up": 3.0}}),
        encoding="utf-8",
    )
    seal(tables, "ingest-tables")  # complete outputs, as ingest and replay leave them (issue 29)
    seal(replay, "replay-run")
    return WrittenStudy(tables, replay, ids)


def detection_intention(
    n: int, target: int, first: int, wrong_until: int | None = None
) -> list[int]:
    """Undecided (−1) before ``first``; right from ``first``; wrong in [first+5, wrong_until)."""
    x = np.full(n, -1, dtype=np.int64)
    x[first:] = target
    if wrong_until is not None:
        x[first + 5 : wrong_until] = 1 - target
    return x.tolist()


def random_study_specs(
    n_subjects: int = 4, seed: int = 3, rate_hz: float = 50.0, n_compare: int = 4
) -> list[TrialSpec]:
    """A whole small study: train, test and compare trials with plausible random outcomes."""
    rng = np.random.default_rng(seed)
    specs: list[TrialSpec] = []
    for i in range(n_subjects):
        subject = f"S{i + 1:02d}"
        level = rng.normal(0.0, 0.3)
        gain = rng.normal(-0.4, 0.1)
        for j, target in enumerate(NAMES):
            for _ in range(2):
                n = int(rng.integers(60, 120))
                obs = np.column_stack(
                    [
                        rng.normal(0.8 if j == 0 else 0.1, 0.1, n),
                        rng.normal(0.1 if j == 0 else 0.8, 0.1, n),
                    ]
                )
                specs.append(
                    TrialSpec(subject, "train", "unassisted", target, n / rate_hz, obs=obs)
                )
            for _ in range(3):
                n = int(rng.integers(80, 160))
                first = int(rng.integers(5, 60))
                wrong = int(first + rng.integers(6, 15)) if rng.random() < 0.3 else None
                specs.append(
                    TrialSpec(subject, "test", "unassisted", target, n / rate_hz,
                              intention=detection_intention(n, j, first, wrong))
                )  # fmt: skip
        for mode in ("unassisted", "assisted"):
            for target, change in (
                ("knob", None),
                ("plate", None),
                ("plate", "knob"),
                ("knob", "plate"),
            ):
                for _ in range(n_compare // 2):
                    d = float(
                        np.exp(
                            2.3 + level + (gain if mode == "assisted" else 0) + rng.normal(0, 0.1)
                        )
                    )
                    n = max(2, round(d * rate_hz))
                    tgt = NAMES.index(target)
                    intention = np.full(n, tgt)
                    intention[: min(n, 20)] = -1
                    ct = None
                    if change is not None:
                        ct = round(d * 0.4, 2)
                        cf = int(np.ceil(ct * rate_hz))
                        intention[cf : cf + 30] = tgt
                        intention[cf + 30 :] = NAMES.index(change)
                    specs.append(
                        TrialSpec(subject, "compare", mode, target, d, intention=intention.tolist(),
                                  change_to=change, change_time_s=ct)
                    )  # fmt: skip
    return specs
