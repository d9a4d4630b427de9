"""Streams onto the control-frame clock, and the observations of eq. 1.

The clock stream (the map's first present ``clock`` stream, normally the master pose) gives one
frame per message. The synthetic logs publish every stream at every frame with the same log
time, so each stream lines up exactly (checked, then copied). For other rates:

- booleans and integers (clutch, assist toggle, logged state/intention/assist flag):
  sample-and-hold, the last value at or before the frame; before the first sample (or when the
  log has no such stream) the clutch is not pressed and the toggle is off (False: replay needs
  a value at every frame, and a button that never reported was not pressed; the trial is
  flagged ``absent:<stream>`` when the stream is missing altogether), the logged assist flag is
  null, and state and intention are -1 ("absent" in the frames contract);
- positions and joints: linear interpolation in log time between the bracketing samples;
- quaternions: the nearest sample (interpolating quaternions component-wise would leave the
  unit sphere; replay only needs orientation at the frame to the stream's own resolution).

Interpolated and nearest values are only taken within 1.5 × the stream's median step of a
sample (otherwise null), so a stream that starts late or stops early is not extrapolated.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from preshape.arrow import bool_column, float64_column, int64_column, repeated_string
from preshape.model import GraspConfigurations
from preshape.model.observations import observations
from preshape.model.rotations import quat_to_matrix
from preshape.tables import frames_schema, obs_columns

if TYPE_CHECKING:
    from collections.abc import Iterator

    from numpy.typing import NDArray

__all__ = ["ROWS_PER_GROUP", "AlignedStream", "estimate_rate_hz", "iter_frames"]

#: frames per Parquet row group (and per table in memory) within a trial
ROWS_PER_GROUP = 65_536


@dataclass
class AlignedStream:
    """One stream of a trial, time-sorted with repeated times removed.

    ``cut_short``: the log ends (damaged) inside the trial, so nothing is known after the
    stream's last sample: later frames are null rather than held from it (issue 12).
    """

    t: NDArray[np.int64]
    columns: dict[str, NDArray[np.float64]]
    cut_short: bool = False


def estimate_rate_hz(t: NDArray[np.int64]) -> float:
    """Recorded frame rate from the clock's log times, rounded to 1 mHz (NaN below 2 frames)."""
    if len(t) < 2 or t[-1] == t[0]:
        return float("nan")
    return round((len(t) - 1) * 1e9 / float(t[-1] - t[0]), 3)


def _tolerance(t: NDArray[np.int64], fallback: float) -> float:
    if len(t) >= 2:
        return 1.5 * float(np.median(np.diff(t)))
    return fallback


def _hold(
    src: AlignedStream, clock: NDArray[np.int64], column: str
) -> tuple[np.ndarray, np.ndarray]:
    idx = np.searchsorted(src.t, clock, side="right") - 1
    valid = idx >= 0
    return src.columns[column][np.maximum(idx, 0)], valid


def _linear(
    src: AlignedStream, clock: NDArray[np.int64], column: str, tol: float
) -> tuple[np.ndarray, np.ndarray]:
    x = src.t.astype(np.float64)
    c = clock.astype(np.float64)
    values = np.interp(c, x, src.columns[column])
    valid = (c >= x[0] - tol) & (c <= x[-1] + tol)
    return values, valid


def _nearest_index(
    src: AlignedStream, clock: NDArray[np.int64], tol: float
) -> tuple[np.ndarray, np.ndarray]:
    right = np.clip(np.searchsorted(src.t, clock, side="left"), 0, len(src.t) - 1)
    left = np.maximum(right - 1, 0)
    pick_left = np.abs(clock - src.t[left]) < np.abs(src.t[right] - clock)
    idx = np.where(pick_left, left, right)
    valid = np.abs(src.t[idx] - clock).astype(np.float64) <= tol
    return idx, valid


def _stream_columns(
    src: AlignedStream | None, clock: NDArray[np.int64], tol_clock: float, kind: str
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every column of a stream at the clock times, with a validity mask."""
    n = len(clock)
    if src is None or len(src.t) == 0:
        return {}
    idx = np.minimum(np.searchsorted(src.t, clock), len(src.t) - 1)
    if np.array_equal(src.t[idx], clock):  # a sample at every frame time: take it as it is
        ones = np.ones(n, dtype=bool)
        return {name: (v[idx], ones) for name, v in src.columns.items()}
    tol = _tolerance(src.t, tol_clock)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if kind in {"bool", "intention"}:
        for name in src.columns:
            out[name] = _hold(src, clock, name)
        return out
    quat = [c for c in ("qx", "qy", "qz", "qw") if c in src.columns]
    if quat:
        idx, valid = _nearest_index(src, clock, tol)
        for name in quat:
            out[name] = (src.columns[name][idx], valid)
    for name in src.columns:
        if name not in out:
            out[name] = _linear(src, clock, name, tol)
    if src.cut_short:
        known = clock <= src.t[-1]
        out = {name: (values, valid & known) for name, (values, valid) in out.items()}
    return out


#: A stream's column at the frames: (values, valid); None where the stream lacks the column.
_Aligned = tuple[np.ndarray, np.ndarray]


def _float_column(column: _Aligned | None, n: int) -> pa.Array:
    if column is None:
        return pa.nulls(n, pa.float64())
    values, valid = column
    return float64_column(values, valid)


def _bool_column(column: _Aligned | None, n: int, *, default: bool | None = None) -> pa.Array:
    """A boolean column; where the stream has no value: ``default``, or null when None."""
    if column is None:
        if default is None:
            return pa.nulls(n, pa.bool_())
        return bool_column(np.full(n, default))
    values, valid = column
    truth = np.nan_to_num(np.asarray(values, dtype=np.float64)) != 0.0
    if default is None:
        return bool_column(truth, valid)
    return bool_column(np.where(valid, truth, default))


def _int_column(column: _Aligned | None, n: int) -> pa.Array:
    if column is None:
        return int64_column(np.full(n, -1, dtype=np.int64))
    values, valid = column
    v = np.asarray(values, dtype=np.float64)
    ok = valid & np.isfinite(v)
    return int64_column(np.where(ok, v, -1).astype(np.int64))


def iter_frames(
    trial_id: str,
    clock_t: NDArray[np.int64],
    streams: dict[str, tuple[str, AlignedStream]],
    configurations: GraspConfigurations | None,
    n_configurations: int,
    rows_per_group: int = ROWS_PER_GROUP,
) -> Iterator[pa.Table]:
    """The trial's rows of ``frames.parquet`` (schema ``frames_schema(n_configurations)``), in
    slices of at most ``rows_per_group`` frames, so a long trial is never one big table.

    Args:
        trial_id: the trial.
        clock_t: log times (ns) of the frames, strictly increasing.
        streams: logical stream name -> (kind, time-sorted stream, positions in m).
        configurations: the trial's grasp configurations (None: obs columns null).
        n_configurations: N of the schema (>= the trial's N).
        rows_per_group: frames per table yielded.

    Yields:
        Tables of consecutive frames; ``t_s = frame / rate_hz`` with the recorded rate of the
        whole trial (:func:`estimate_rate_hz`).
    """
    rate_hz = estimate_rate_hz(clock_t)
    tol_clock = _tolerance(clock_t, 0.0)
    schema = frames_schema(n_configurations)
    for start in range(0, len(clock_t), rows_per_group):
        clock = clock_t[start : start + rows_per_group]
        cols = _frame_columns(trial_id, start, clock, rate_hz, tol_clock, streams, configurations)
        for name in obs_columns(n_configurations):
            cols.setdefault(name, pa.nulls(len(clock), pa.float64()))
        yield pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)


def _frame_columns(
    trial_id: str,
    start: int,
    clock: NDArray[np.int64],
    rate_hz: float,
    tol_clock: float,
    streams: dict[str, tuple[str, AlignedStream]],
    configurations: GraspConfigurations | None,
) -> dict[str, pa.Array]:
    n = len(clock)
    aligned = {
        name: _stream_columns(stream, clock, tol_clock, kind)
        for name, (kind, stream) in streams.items()
    }

    def get(stream: str, column: str) -> _Aligned | None:
        return aligned.get(stream, {}).get(column)

    frame = start + np.arange(n, dtype=np.int64)
    cols: dict[str, pa.Array] = {
        "trial_id": repeated_string(trial_id, n),
        "frame": int64_column(frame),
        "t_s": float64_column(frame / rate_hz if np.isfinite(rate_hz) else np.zeros(n)),
    }
    for c in ("px", "py", "pz", "qx", "qy", "qz", "qw"):
        cols[f"master_{c}"] = _float_column(get("master_pose", c), n)
    for i in range(6):
        cols[f"master_joint_{i}"] = _float_column(get("master_joints", f"j{i}"), n)
    # a button that never reported is not pressed; the assistance toggle starts off
    cols["clutch"] = _bool_column(get("clutch", "value"), n, default=False)
    cols["assist_enabled"] = _bool_column(get("assist_enabled", "value"), n, default=False)
    for i in range(7):
        cols[f"q_{i}"] = _float_column(get("arm_joints", f"j{i}"), n)
    gripper = {c: get("gripper_pose", c) for c in ("px", "py", "pz", "qx", "qy", "qz", "qw")}
    for c, column in gripper.items():
        cols[f"gripper_{c}"] = _float_column(column, n)
    obs = _observations(gripper, configurations, n)
    if obs is not None:
        for j in range(obs[0].shape[1]):
            cols[f"obs_{j}"] = _float_column((obs[0][:, j], obs[1]), n)
    cols["logged_state"] = _int_column(get("intention", "online_state"), n)
    cols["logged_intention"] = _int_column(get("intention", "intention"), n)
    cols["logged_assist_active"] = _bool_column(get("intention", "assist_active"), n)
    return cols


def _observations(
    gripper: dict[str, _Aligned | None],
    configurations: GraspConfigurations | None,
    n: int,
) -> tuple[np.ndarray, np.ndarray] | None:
    """O_t = [z_t·C_1, …, z_t·C_N] from the gripper quaternion (eq. 1); null where undefined."""
    quat = [gripper[c] for c in ("qx", "qy", "qz", "qw")]
    parts = [c for c in quat if c is not None]
    if configurations is None or len(parts) < len(quat):
        return None
    q = np.stack([values for values, _ in parts], axis=1)
    valid = np.logical_and.reduce([ok for _, ok in parts])
    with np.errstate(over="ignore", invalid="ignore"):
        # components of 1e155 and more overflow in the squares: no rotation from them here
        # (quat_to_matrix squares them too); the stream is flagged non_unit_quaternion
        norm = np.linalg.norm(q, axis=1)
    valid = valid & np.isfinite(norm) & (norm > 0)
    q_safe = np.where(valid[:, None], q, np.array([0.0, 0.0, 0.0, 1.0]))
    z = quat_to_matrix(q_safe)[:, :, 2]
    return observations(z, configurations.alignment_vectors), valid  # eq. 1
