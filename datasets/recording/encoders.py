"""Vectorised serialisers of the fixed-layout messages of the log contract (CDR and ROS 1).

Each function serialises ``n`` messages of one type at once into an ``(n, length)`` uint8
array (see :mod:`datasets.recording.rows`); the rows are byte-for-byte what rosbags'
``serialize_cdr`` / ``serialize_ros1`` give for the same message (the tests check this with
random messages). Field order follows the message definitions of ROS 2 Humble and ROS 1 Noetic.

Why not rosbags' ``serialize_cdr`` / ``serialize_ros1`` per message: building a message
object and serialising it one at a time costs microseconds per message. ``bench/bench_write.py``
(4 trials of 10 s, 109 k messages, on a shared two-core machine, issue 30): the ``bag`` format,
these encoders with rosbags' own ``rosbag1.Writer``, wrote 197 k messages/s of CPU against
41 k/s for rosbags' per-message serialise and the same writer (4.8×); MCAP 323 k/s against
37 k/s.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.datasets.errors import DatasetError
from preshape.datasets.recording.rows import Encoding, RowBuilder, numeric

__all__ = [
    "encode_bool",
    "encode_float64",
    "encode_intention",
    "encode_joint_state",
    "encode_joy",
    "encode_pose_stamped",
    "encode_tf",
]


def _matrix(
    values: ArrayLike | None, n: int, field: str, dtype: type[np.floating] = np.float64
) -> NDArray[np.floating]:
    """``values`` as an (n, k) array; None is an empty sequence (k = 0)."""
    if values is None:
        return np.zeros((n, 0), dtype=dtype)
    arr = numeric(values, field).astype(dtype, copy=False)
    if arr.ndim != 2 or arr.shape[0] != n:
        raise DatasetError(f"{field}: expected shape ({n}, k), got {arr.shape}")
    return arr


def _pose(b: RowBuilder, p_m: NDArray, q_xyzw: NDArray, field: str) -> None:
    """``geometry_msgs/Pose`` (or ``Transform``): a Point/Vector3 then a Quaternion."""
    b.column(p_m, "<f8", f"{field}.position", 3)
    b.column(q_xyzw, "<f8", f"{field}.orientation", 4)


def encode_pose_stamped(
    encoding: Encoding,
    stamp_ns: NDArray[np.int64],
    frame_id: str,
    p_m: ArrayLike,
    q_xyzw: ArrayLike,
    seq: ArrayLike | None = None,
) -> NDArray[np.uint8]:
    """``geometry_msgs/PoseStamped`` for ``n`` stamps: positions (n, 3) m, quaternions (n, 4)."""
    n = len(stamp_ns)
    b = RowBuilder(n, encoding)
    b.header(stamp_ns, frame_id, seq)
    _pose(b, np.asarray(p_m), np.asarray(q_xyzw), "pose")
    return b.build()


def encode_joint_state(
    encoding: Encoding,
    stamp_ns: NDArray[np.int64],
    frame_id: str,
    names: Sequence[str],
    position: ArrayLike | None,
    velocity: ArrayLike | None = None,
    effort: ArrayLike | None = None,
    seq: ArrayLike | None = None,
) -> NDArray[np.uint8]:
    """``sensor_msgs/JointState`` with fixed joint names; absent arrays are empty sequences."""
    n = len(stamp_ns)
    b = RowBuilder(n, encoding)
    b.header(stamp_ns, frame_id, seq)
    b.string_sequence(list(names))
    for field, values in (("position", position), ("velocity", velocity), ("effort", effort)):
        b.primitive_sequence(_matrix(values, n, field), "<f8", field)
    return b.build()


def encode_bool(encoding: Encoding, values: ArrayLike) -> NDArray[np.uint8]:
    """``std_msgs/Bool`` for each value."""
    arr = numeric(values, "data")
    if arr.ndim != 1:
        raise DatasetError(f"data: expected a 1-d array of bools, got shape {arr.shape}")
    b = RowBuilder(len(arr), encoding)
    b.column(arr.astype(bool), "u1", "data")
    return b.build()


def encode_float64(encoding: Encoding, values: ArrayLike) -> NDArray[np.uint8]:
    """``std_msgs/Float64`` for each value (a signal for a plot)."""
    arr = numeric(values, "data")
    if arr.ndim != 1:
        raise DatasetError(f"data: expected a 1-d array of numbers, got shape {arr.shape}")
    b = RowBuilder(len(arr), encoding)
    b.column(arr.astype(np.float64), "<f8", "data")
    return b.build()


def encode_joy(
    encoding: Encoding,
    stamp_ns: NDArray[np.int64],
    frame_id: str,
    buttons: ArrayLike,
    axes: ArrayLike | None = None,
    seq: ArrayLike | None = None,
) -> NDArray[np.uint8]:
    """``sensor_msgs/Joy``: ``float32[] axes`` then ``int32[] buttons``, fixed counts."""
    n = len(stamp_ns)
    b = RowBuilder(n, encoding)
    b.header(stamp_ns, frame_id, seq)
    b.primitive_sequence(_matrix(axes, n, "axes", np.float32), "<f4", "axes")
    bt = numeric(buttons, "buttons")  # RowBuilder.column refuses values that do not fit int32
    if bt.ndim != 2 or bt.shape[0] != n:
        raise DatasetError(f"buttons: expected shape ({n}, k), got {bt.shape}")
    b.primitive_sequence(bt, "<i4", "buttons")
    return b.build()


def encode_intention(
    encoding: Encoding,
    stamp_ns: NDArray[np.int64],
    frame_id: str,
    online_state: ArrayLike,
    intention: ArrayLike,
    assist_active: ArrayLike,
    log_scores: ArrayLike,
    seq: ArrayLike | None = None,
) -> NDArray[np.uint8]:
    """``preshape_msgs/Intention``: online state, windowed intention, flag, N log scores."""
    n = len(stamp_ns)
    b = RowBuilder(n, encoding)
    b.header(stamp_ns, frame_id, seq)
    b.column(np.asarray(online_state), "<i4", "online_state")
    b.column(np.asarray(intention), "<i4", "intention")
    b.column(np.asarray(assist_active).astype(bool), "u1", "assist_active")
    b.primitive_sequence(_matrix(log_scores, n, "log_scores"), "<f8", "log_scores")
    return b.build()


def encode_tf(
    encoding: Encoding,
    stamp_ns: NDArray[np.int64],
    parent_ids: Sequence[str],
    child_ids: Sequence[str],
    p_m: ArrayLike,
    q_xyzw: ArrayLike,
) -> NDArray[np.uint8]:
    """``tf2_msgs/TFMessage`` with L transforms per message, fixed frame names.

    Every transform carries the message's stamp; ROS 1 header ``seq`` is 0 as tf publishers
    leave it.
    """
    n = len(stamp_ns)
    p = numeric(p_m, "p_m").astype(np.float64, copy=False)
    q = numeric(q_xyzw, "q_xyzw").astype(np.float64, copy=False)
    n_links = len(child_ids)
    if len(parent_ids) != n_links:
        raise DatasetError(
            f"parent_ids: expected {n_links} names (one per child frame), got {len(parent_ids)}"
        )
    if p.shape != (n, n_links, 3) or q.shape != (n, n_links, 4):
        raise DatasetError(
            f"p_m/q: expected shapes ({n}, {n_links}, 3) and ({n}, {n_links}, 4), "
            f"got {p.shape} and {q.shape}"
        )
    b = RowBuilder(n, encoding)
    b.sequence(n_links, 4)
    for j in range(n_links):
        b.header(stamp_ns, parent_ids[j], None)
        b.string(child_ids[j])
        _pose(b, p[:, j], q[:, j], f"transforms[{j}].transform")
    return b.build()
