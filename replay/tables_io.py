"""Ingested tables → open-loop trials (what ``preshape replay`` reads).

Reads ``trials.parquet``, ``frames.parquet`` and ``configurations.parquet`` of a tables
directory (schemas in ``preshape.tables``) and turns each trial into an
:class:`~replay.types.OpenLoopTrial` with the log's own arm and intention attached for fidelity
comparison. Master-only trials (``has_arm`` False) start from the WMRA ready pose; a log with
device joints but no stylus orientation gets it through the Omni's URDF chain
(``replay.Omni``). Configurations come from the tables, or from a scene the caller supplies
(the CLI loads it; replay does not import ``datasets``).
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray

from preshape.arrow import to_numpy
from preshape.model import GraspConfigurations, ModelError, quat_to_matrix
from preshape.parquet import read_trial_rows
from preshape.replay.errors import ReplayError, ReplayUsageError
from preshape.replay.types import LoggedTrial, OpenLoopTrial

if TYPE_CHECKING:
    from preshape.replay.omni import Omni

__all__ = [
    "PlannedTrial",
    "TableTrial",
    "load_configurations",
    "load_planned",
    "load_trials",
    "plan_trials",
    "read_trials_table",
    "replay_rate",
    "to_control_rate",
    "unknown_trial",
]

_POSE_Q = [f"master_q{c}" for c in "xyzw"]
_POSE_P = [f"master_p{c}" for c in "xyz"]
_JOINTS = [f"master_joint_{i}" for i in range(6)]
_Q = [f"q_{i}" for i in range(7)]
_GRIPPER_Q = [f"gripper_q{c}" for c in "xyzw"]
_FRAME_COLUMNS = [
    "trial_id",
    "frame",
    *_POSE_P,
    *_POSE_Q,
    *_JOINTS,
    "clutch",
    "assist_enabled",
    *_Q,
    *_GRIPPER_Q,
    "logged_state",
    "logged_intention",
    "logged_assist_active",
]


@dataclass(frozen=True, eq=False)
class TableTrial:
    """One trial of an ingested tables directory, ready to replay.

    Attributes:
        trial: the open-loop trial (master stream, q0, the log's arm and intention).
        info: the trial's row of ``trials.parquet`` (study, subject, phase, mode, target, …).
        configurations: its grasp configurations (from the tables or the given scene).
        rate_hz: the control rate of its frames.
    """

    trial: OpenLoopTrial
    info: dict[str, Any]
    configurations: GraspConfigurations
    rate_hz: float


def _table_path(tables_dir: str | os.PathLike[str], name: str) -> Path:
    path = Path(tables_dir) / name
    if not path.is_file():
        raise ReplayError(f"{path}: not found (expected an ingested tables directory)")
    return path


def _read(
    path: Path, trial_ids: Sequence[str] | None = None, columns: Sequence[str] | None = None
) -> pa.Table:
    try:
        return read_trial_rows(path, trial_ids, columns)
    except (OSError, pa.ArrowInvalid) as exc:
        raise ReplayError(f"{path}: cannot read ({exc})") from exc


def read_trials_table(tables_dir: str | os.PathLike[str]) -> pa.Table:
    """``trials.parquet`` of a tables directory.

    Raises:
        ReplayError: missing or unreadable file, or missing columns (named).
    """
    path = _table_path(tables_dir, "trials.parquet")
    table = _read(path)
    need = {"trial_id", "phase", "mode", "n_frames", "rate_hz", "has_arm", "seed"}
    missing = sorted(need - set(table.column_names))
    if missing:
        raise ReplayError(f"{path}: missing column(s) {missing}")
    return table


def unknown_trial(trial_id: str, known: Sequence[str], tables_dir: str | os.PathLike[str]) -> str:
    """The error text for an unknown trial id, with the nearest known ids."""
    near = difflib.get_close_matches(trial_id, list(known), n=5, cutoff=0.5)
    hint = f"; did you mean {', '.join(near)}?" if near else f"; {len(known)} trials are known"
    return f"trial {trial_id!r} is not in {Path(tables_dir) / 'trials.parquet'}{hint}"


def load_configurations(
    tables_dir: str | os.PathLike[str], trial_ids: Sequence[str]
) -> dict[str, GraspConfigurations]:
    """Per trial, its configurations from ``configurations.parquet`` (trials without rows are
    left out).

    Raises:
        ReplayError: unreadable file or malformed rows (names the trial).
    """
    path = Path(tables_dir) / "configurations.parquet"
    if not path.is_file():
        return {}
    table = _read(path, list(trial_ids) if trial_ids else None)
    if table.num_rows == 0:
        return {}
    table = table.sort_by([("trial_id", "ascending"), ("index", "ascending")])
    cols = {name: to_numpy(table.column(name)) for name in table.column_names}
    out: dict[str, GraspConfigurations] = {}
    ids = cols["trial_id"]
    for tid in dict.fromkeys(ids.tolist()):
        sel = ids == tid
        idx = cols["index"][sel]
        if not np.array_equal(idx, np.arange(len(idx))):
            raise ReplayError(f"{path}: trial {tid!r} has configuration indices {idx.tolist()}")
        C = np.stack([cols[c][sel] for c in ("cx", "cy", "cz")], axis=1).astype(np.float64)
        p = np.stack([cols[c][sel] for c in ("px", "py", "pz")], axis=1).astype(np.float64)
        quat = np.stack([cols[c][sel] for c in ("qx", "qy", "qz", "qw")], axis=1)
        try:
            out[tid] = GraspConfigurations(
                tuple(str(n) for n in cols["name"][sel]),
                C,
                quat_to_matrix(quat.astype(np.float64)),
                p,
            )
        except ModelError as exc:
            raise ReplayError(f"{path}: trial {tid!r}: {exc}") from None
    return out


def _column(
    cols: dict[str, NDArray[Any]], name: str, sel: slice, tid: str, path: Path
) -> NDArray[Any]:
    values = cols[name][sel]
    if values.dtype == object:  # nulls present in a bool/int column
        raise ReplayError(f"{path}: trial {tid!r}: column {name!r} has null values")
    return values


def _floats(cols: dict[str, NDArray[Any]], names: list[str], sel: slice) -> NDArray[np.float64]:
    return np.stack([np.asarray(cols[n][sel], dtype=np.float64) for n in names], axis=1)


def _stylus_from_joints(
    omni: Omni | None, joints: NDArray[np.float64], tid: str, path: Path
) -> NDArray[np.float64]:
    if not np.isfinite(joints).all():
        raise ReplayError(
            f"{path}: trial {tid!r}: master_q* are null and master_joint_0..5 are incomplete; "
            "the stylus orientation cannot be derived"
        )
    if omni is None:
        from preshape.replay.omni import Omni

        omni = Omni()
    return np.asarray(omni.stylus_rotation(joints), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class PlannedTrial:
    """A trial chosen for replay, before its frames are read: its row of ``trials.parquet``
    and its grasp configurations."""

    info: dict[str, Any]
    configurations: GraspConfigurations

    @property
    def trial_id(self) -> str:
        return str(self.info["trial_id"])


def plan_trials(
    tables_dir: str | os.PathLike[str],
    trial_ids: Sequence[str] | None = None,
    *,
    phases: Sequence[str] | None = None,
    configurations: GraspConfigurations | None = None,
) -> list[PlannedTrial]:
    """The trials :func:`load_trials` would read, without their frames (arguments as there):
    what a replay of a whole study decides before it reads the study a part at a time.

    Raises:
        ReplayError: unknown trial ids (with near matches), missing tables, or no
            configurations for a trial.
    """
    trials_tab = read_trials_table(tables_dir)
    info_rows = trials_tab.to_pylist()
    by_id = {row["trial_id"]: row for row in info_rows}
    if trial_ids is None:
        selected = [row["trial_id"] for row in info_rows]
    else:
        selected = list(trial_ids)
        for tid in selected:
            if tid not in by_id:
                raise ReplayUsageError(unknown_trial(tid, list(by_id), tables_dir))
    if phases is not None:
        allowed = set(phases)
        selected = [tid for tid in selected if by_id[tid]["phase"] in allowed]
    if not selected:
        return []
    confs = {} if configurations is not None else load_configurations(tables_dir, selected)
    out = []
    for tid in selected:
        conf = configurations if configurations is not None else confs.get(tid)
        if conf is None:
            raise ReplayUsageError(
                f"{Path(tables_dir) / 'configurations.parquet'}: no grasp configurations for "
                f"trial {tid!r}; give a scene (--scene NAME)"
            )
        out.append(PlannedTrial(by_id[tid], conf))
    return out


def replay_rate(info: dict[str, Any], control_rate_hz: float) -> float:
    """The rate a trial is replayed at (:func:`to_control_rate`): a logged arm's own, else the
    control rate."""
    rate = float(info["rate_hz"])
    return rate if bool(info.get("has_arm", True)) else float(control_rate_hz)


def load_trials(
    tables_dir: str | os.PathLike[str],
    trial_ids: Sequence[str] | None = None,
    *,
    phases: Sequence[str] | None = None,
    configurations: GraspConfigurations | None = None,
    ready_pose: NDArray[np.float64] | None = None,
    omni: Omni | None = None,
) -> list[TableTrial]:
    """Read trials of an ingested tables directory as open-loop trials.

    Args:
        tables_dir: the directory with ``trials.parquet``, ``frames.parquet`` (and
            ``configurations.parquet``).
        trial_ids: the trials to read (in this order); None: all, in the table's order.
        phases: keep only these phases (``train``, ``test``, ``compare``).
        configurations: use these for every trial (``--scene``); otherwise each trial's rows
            of ``configurations.parquet``.
        ready_pose: q0 of master-only trials (default: the 2014 WMRA ready pose).
        omni: the master model for deriving stylus orientations from device joints.

    Returns:
        One :class:`TableTrial` per selected trial.

    Raises:
        ReplayError: unknown trial ids (with near matches), missing tables or columns, nulls
            where the replay needs values, or no configurations for a trial.
    """
    planned = plan_trials(tables_dir, trial_ids, phases=phases, configurations=configurations)
    return load_planned(tables_dir, planned, ready_pose=ready_pose, omni=omni)


def load_planned(
    tables_dir: str | os.PathLike[str],
    planned: Sequence[PlannedTrial],
    *,
    ready_pose: NDArray[np.float64] | None = None,
    omni: Omni | None = None,
) -> list[TableTrial]:
    """:func:`load_trials` of trials already chosen by :func:`plan_trials` (their frames only
    are read: a study replayed a part at a time reads its small tables once).

    Raises:
        ReplayError: missing frames or columns, or nulls where the replay needs values.
    """
    if not planned:
        return []
    selected = [p.trial_id for p in planned]
    path = _table_path(tables_dir, "frames.parquet")
    available = set(pq.read_schema(path).names)
    missing = [c for c in _FRAME_COLUMNS if c not in available]
    if missing:
        raise ReplayError(f"{path}: missing column(s) {missing}")
    frames = _read(path, selected, _FRAME_COLUMNS)
    order = pc.sort_indices(frames, [("trial_id", "ascending"), ("frame", "ascending")])
    frames = frames.take(order)
    cols = {n: to_numpy(frames.column(n)) for n in frames.column_names}
    ids = cols["trial_id"]
    bounds = {}
    if len(ids):
        change = np.flatnonzero(ids[1:] != ids[:-1]) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [len(ids)]])
        bounds = {ids[s]: slice(int(s), int(e)) for s, e in zip(starts, ends, strict=True)}
    if ready_pose is None:
        from preshape.replay.wmra import WMRA

        ready_pose = WMRA().ready_pose
    out = []
    for planned_trial in planned:
        tid, info = planned_trial.trial_id, planned_trial.info
        sel = bounds.get(tid)
        if sel is None:
            raise ReplayError(f"{path}: no frames for trial {tid!r}")
        out.append(
            TableTrial(
                _open_loop(cols, sel, info, tid, path, ready_pose, omni),
                info,
                planned_trial.configurations,
                float(info["rate_hz"]),
            )
        )
    return out


def _open_loop(
    cols: dict[str, NDArray[Any]],
    sel: slice,
    info: dict[str, Any],
    tid: str,
    path: Path,
    ready_pose: NDArray[np.float64],
    omni: Omni | None,
) -> OpenLoopTrial:
    frame = cols["frame"][sel]
    if not np.array_equal(frame, np.arange(len(frame))):
        raise ReplayError(f"{path}: trial {tid!r}: frames are not 0..{len(frame) - 1} without gaps")
    p = _floats(cols, _POSE_P, sel)
    if not np.isfinite(p).all():
        raise ReplayError(f"{path}: trial {tid!r}: master_p* has null or non-finite values")
    quat = _floats(cols, _POSE_Q, sel)
    has_quat = np.isfinite(quat).all(axis=1)
    if has_quat.all():
        master_quat: NDArray[np.float64] | None = quat
        R = quat_to_matrix(quat)
    elif not has_quat.any():
        master_quat = None
        R = _stylus_from_joints(omni, _floats(cols, _JOINTS, sel), tid, path)
    else:
        first = int(np.argmin(has_quat))
        raise ReplayError(f"{path}: trial {tid!r}: master_q* is null from frame {first} on")
    clutch = _column(cols, "clutch", sel, tid, path).astype(bool)
    toggle = _column(cols, "assist_enabled", sel, tid, path).astype(bool)
    has_arm = bool(info.get("has_arm", True))
    q = _floats(cols, _Q, sel)
    if has_arm:
        if not np.isfinite(q[0]).all():
            raise ReplayError(f"{path}: trial {tid!r}: q_0..q_6 are null at frame 0")
        q0 = q[0].copy()
        logged_q: NDArray[np.float64] | None = q
        gq = _floats(cols, _GRIPPER_Q, sel)
        logged_g: NDArray[np.float64] | None = gq if np.isfinite(gq).any() else None
    else:
        q0 = np.array(ready_pose, dtype=np.float64)
        logged_q = logged_g = None

    def ints(name: str) -> NDArray[np.int64]:
        v = cols[name][sel]
        if v.dtype == object:  # nulls in an int column: absent = −1
            return np.array([-1 if x is None else int(x) for x in v], dtype=np.int64)
        if v.dtype.kind == "f":
            return np.where(np.isnan(v), -1, v).astype(np.int64)
        return v.astype(np.int64)

    assist_log = cols["logged_assist_active"][sel]
    if assist_log.dtype == object:
        assist_log = np.array([bool(x) for x in assist_log])
    seed = info.get("seed")
    return OpenLoopTrial(
        trial_id=tid,
        q0=q0,
        master_R=R,
        master_p_m=p,
        clutch=clutch,
        assist_enabled=toggle,
        assist_available=info.get("mode") == "assisted",
        seed=None if seed is None else int(seed),
        logged=LoggedTrial(
            q=logged_q,
            gripper_quat=logged_g,
            state=ints("logged_state"),
            intention=ints("logged_intention"),
            assist_active=assist_log.astype(bool),
        ),
        master_quat=master_quat,
    )


def to_control_rate(tt: TableTrial, rate_hz: float) -> TableTrial:
    """A master-only trial resampled onto the control clock (issue 3: other master rates).

    A recorded master stream (e.g. the Geomagic driver's 100 Hz) drives the arm at the
    engine's control rate: positions linearly, orientations by slerp, the clutch and the
    toggle sample-and-hold (``replay.resample``). Trials with a logged arm are returned as they
    are — their frames are the log's own control frames, which fidelity replay compares with.

    Raises:
        ReplayError: the trial's timestamps do not increase (named by the stream).
    """
    from preshape.model import matrix_to_quat
    from preshape.replay.resample import (
        control_clock,
        resample_hold,
        resample_linear,
        resample_slerp,
    )

    if bool(tt.info.get("has_arm", True)) or rate_hz == tt.rate_hz:
        return tt
    tr = tt.trial
    t_src = np.arange(tr.n_frames) / tt.rate_hz
    t_dst = control_clock(0.0, float(t_src[-1]), rate_hz)
    name = f"trial {tr.trial_id!r}"
    quat = resample_slerp(t_src, matrix_to_quat(tr.master_R), t_dst, name=f"{name} master pose")
    trial = OpenLoopTrial(
        trial_id=tr.trial_id,
        q0=tr.q0,
        master_R=quat_to_matrix(quat),
        master_p_m=resample_linear(t_src, tr.master_p_m, t_dst, name=f"{name} master position"),
        clutch=resample_hold(t_src, tr.clutch, t_dst, name=f"{name} clutch"),
        assist_enabled=resample_hold(t_src, tr.assist_enabled, t_dst, name=f"{name} toggle"),
        assist_available=tr.assist_available,
        seed=tr.seed,
        logged=None,
        master_quat=quat,
    )
    info = dict(
        tt.info,
        n_frames=int(t_dst.size),
        rate_hz=float(rate_hz),
        recorded_rate_hz=float(tt.rate_hz),
    )
    return TableTrial(trial.validated(), info, tt.configurations, float(rate_hz))
