"""``LogWriter``: record a run as MCAP, ROS 1 bag, or ROS 2 bag (sqlite3 or mcap storage).

The writers take whole arrays for one topic (a trial's 450 Hz poses at once) and serialise them
with the vectorised encoders of :mod:`datasets.recording.encoders`; :meth:`LogWriter.flush`
merges everything buffered across topics into log-time order (stable: equal times keep the
order of the ``write_*`` calls) and hands it to the container. Call ``flush`` only where no
later message is earlier than a buffered one (e.g. at the end of a trial), or not at all
(``close`` flushes).

Per format (``fmt``):

- ``"mcap"``: ros2 profile, CDR messages, ``ros2msg`` schemas with every dependency embedded,
  chunked (``compression`` zstd by default, or lz4 or None), message indexes and summary;
  ``metadata`` as MCAP metadata records, ``attachments`` as MCAP attachments.
- ``"bag"``: ROS 1 bag v2.0; connections carry the full ROS 1 text and md5 of each type; chunks
  uncompressed by default, ``compression`` "bz2" or "lz4"; ``metadata`` as std_msgs/String
  messages on ``/preshape/metadata`` (JSON ``{"name", "metadata"}``) at the first log time;
  attachments are not stored (the synth sidecar files hold them).
- ``"ros2-sqlite"`` / ``"ros2-mcap"``: rosbag2 format 9 folders; ``metadata`` in
  ``metadata.yaml`` ``custom_data`` (record name → JSON object text); ``compression`` "zstd"
  (file mode for sqlite3, chunk mode for mcap) or None (default). ``embed_definitions=False``
  (sqlite3 only) writes a pre-Iron bag without type definitions; its metadata then goes to
  ``/preshape/metadata`` as for ROS 1.

``header.stamp`` is the log time unless ``stamp_ns`` is given; MCAP publish time = log time;
ROS 1 ``header.seq`` and MCAP ``sequence`` count the messages of each topic from 0. The output
appears atomically at ``path`` on a successful close (temporary sibling, then rename); a failure
or an exception inside the ``with`` block leaves nothing. No wall-clock time enters a file.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from preshape.datasets.errors import DatasetError
from preshape.datasets.recording import encoders, msgs
from preshape.datasets.recording.containers import (
    METADATA_TOPIC,
    Bag1Backend,
    Bag2Backend,
    Batch,
    McapBackend,
    metadata_message,
)
from preshape.datasets.recording.rows import numeric

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping, Sequence
    from types import TracebackType

    from numpy.typing import ArrayLike, NDArray

    from preshape.datasets.recording.containers import Backend
    from preshape.model import GraspConfigurations

__all__ = ["FORMATS", "LogWriter"]

FORMATS = ("mcap", "bag", "ros2-sqlite", "ros2-mcap")
_DEFAULT_COMPRESSION = {"mcap": "zstd", "bag": None, "ros2-sqlite": None, "ros2-mcap": None}
_NS_PER_S = 1_000_000_000


class LogWriter:
    """Write one log file (or ROS 2 bag folder) from vectorised per-topic arrays.

    Args:
        path: the output file (``.mcap``, ``.bag``) or folder (ROS 2 bags).
        fmt: ``"mcap"``, ``"bag"``, ``"ros2-sqlite"`` or ``"ros2-mcap"``.
        metadata: named string maps (e.g. ``{"study": {...}, "trial:S1-train-000": {...}}``).
        attachments: named blobs (MCAP only, e.g. ``{"hmm.json": b"..."}``).
        compression: ``"auto"`` (zstd for MCAP, none for bags), ``"zstd"``, ``"lz4"``, ``"bz2"``
            (ROS 1) or None; what each format accepts is in the module docstring.
        chunk_size: uncompressed chunk size in bytes (MCAP and ROS 1 bags).
        embed_definitions: store type definitions (False only for ``"ros2-sqlite"``).
        summary: write the MCAP summary section (False only for ``"mcap"``: a file without
            summary, statistics or indexes, as a recorder killed before closing leaves it).

    Raises:
        DatasetError: unknown format, or an option the format does not support.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        fmt: str = "mcap",
        *,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        attachments: Mapping[str, bytes] | None = None,
        compression: str | None = "auto",
        chunk_size: int = 1 << 20,
        embed_definitions: bool = True,
        summary: bool = True,
    ) -> None:
        if fmt not in FORMATS:
            raise DatasetError(f"{path}: format must be one of {FORMATS}, got {fmt!r}")
        if not embed_definitions and fmt != "ros2-sqlite":
            raise DatasetError(
                f"{path}: embed_definitions=False is only meaningful for 'ros2-sqlite' "
                f"(pre-Iron bags); {fmt!r} always embeds definitions"
            )
        if not summary and fmt != "mcap":
            raise DatasetError(f"{path}: summary=False is only meaningful for 'mcap'")
        self.summary = summary
        self.path = Path(path)
        self.fmt = fmt
        self.encoding: encoders.Encoding = "ros1" if fmt == "bag" else "cdr"
        self.typestore = msgs.typestore(1 if fmt == "bag" else 2)
        self.compression = _DEFAULT_COMPRESSION[fmt] if compression == "auto" else compression
        self.chunk_size = int(chunk_size)
        self.embed_definitions = embed_definitions
        self.metadata: dict[str, dict[str, str]] = {}
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)
        self.attachments: dict[str, bytes] = {}
        for name, blob in (attachments or {}).items():
            self.add_attachment(name, blob)
        #: messages written per topic (the counts the container declares)
        self.counts: dict[str, int] = {}
        self._topics: dict[str, tuple[int, str]] = {}
        self._buffer: list[Batch] = []
        self._t0_ns: int | None = None
        self._tmpdir: Path | None = None
        self._backend: Backend | None = None
        self._closed = False

    # -- lifecycle ------------------------------------------------------------------------------
    def open(self) -> LogWriter:
        """Create the temporary output (done by ``with`` or the first write)."""
        if self._closed:
            raise DatasetError(f"{self.path}: writer already closed")
        if self._backend is not None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmpdir = Path(
            tempfile.mkdtemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        )
        target = self._tmpdir / self.path.name
        try:
            if self.fmt == "mcap":
                self._backend = McapBackend(
                    target,
                    compression=self.compression,
                    chunk_size=self.chunk_size,
                    summary=self.summary,
                )
            elif self.fmt == "bag":
                self._backend = Bag1Backend(
                    target, compression=self.compression, chunk_size=self.chunk_size
                )
            else:
                self._backend = Bag2Backend(
                    target,
                    storage="sqlite3" if self.fmt == "ros2-sqlite" else "mcap",
                    compression=self.compression,
                    embed_definitions=self.embed_definitions,
                )
        except DatasetError:
            self._discard()
            raise
        except Exception as exc:
            self._discard()
            raise DatasetError(f"{self.path}: cannot create the {self.fmt} writer ({exc})") from exc
        for topic, (_, msgtype) in sorted(self._topics.items(), key=lambda kv: kv[1][0]):
            self._backend.add_topic(topic, msgtype)
        return self

    def __enter__(self) -> LogWriter:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def abort(self) -> None:
        """Drop everything: no output appears at ``path``."""
        self._closed = True
        if self._backend is not None:
            with contextlib.suppress(Exception):
                self._backend.abort()
        self._backend = None
        self._buffer.clear()
        self._discard()

    def _discard(self) -> None:
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None

    def close(self) -> None:
        """Flush, finish the container and move it to ``path`` (replacing an older one)."""
        if self._closed:
            return
        try:
            self.open()
            if self.metadata and (self.fmt == "bag" or not self.embed_definitions):
                t0 = self._t0_ns if self._t0_ns is not None else 0
                self._write_metadata_topic(t0)
            self.flush()
            assert self._backend is not None
            t0 = self._t0_ns if self._t0_ns is not None else 0
            self._backend.finish(self.metadata, self.attachments, t0)
            self._backend = None
            self._publish()
        except BaseException:
            self.abort()
            raise
        self._closed = True

    def _publish(self) -> None:
        assert self._tmpdir is not None
        built = self._tmpdir / self.path.name
        if built.is_file():
            with open(built, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(built, self.path)
        else:
            if self.path.exists():
                old = self._tmpdir / ".old"
                os.replace(self.path, old)
            os.replace(built, self.path)
        self._discard()

    # -- metadata -------------------------------------------------------------------------------
    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add (or replace) a named metadata record; values must be strings."""
        if not isinstance(name, str) or not name:
            raise DatasetError(f"{self.path}: metadata name must be a non-empty string")
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise DatasetError(
                f"{self.path}: metadata {name!r}: keys and values must be strings ({bad[:3]})"
            )
        self.metadata[name] = dict(data)

    def add_attachment(self, name: str, data: bytes) -> None:
        """Add (or replace) a named attachment (stored in MCAP files only)."""
        if not isinstance(data, bytes | bytearray | memoryview):
            raise DatasetError(f"{self.path}: attachment {name!r} must be bytes")
        self.attachments[name] = bytes(data)

    def _write_metadata_topic(self, t_ns: int) -> None:
        msg_type = self.typestore.types["std_msgs/msg/String"]
        for name, data in self.metadata.items():
            msg = msg_type(data=metadata_message(name, data))
            self.write_message(METADATA_TOPIC, "std_msgs/msg/String", t_ns, msg)

    # -- buffering ------------------------------------------------------------------------------
    def _key(self, topic: str, msgtype: str) -> int:
        if not isinstance(topic, str) or not topic.startswith("/"):
            raise DatasetError(f"{self.path}: topic must be an absolute name, got {topic!r}")
        if topic in self._topics:
            key, have = self._topics[topic]
            if have != msgtype:
                raise DatasetError(
                    f"{self.path}: topic {topic} was written as {have}, now as {msgtype}"
                )
            return key
        key = len(self._topics)
        if msgtype not in self.typestore.types:
            raise DatasetError(f"{self.path}: topic {topic}: unknown message type {msgtype!r}")
        self._topics[topic] = (key, msgtype)
        self.counts[topic] = 0
        if self._backend is not None:
            self._backend.add_topic(topic, msgtype)
        return key

    def _times(self, topic: str, t_ns: ArrayLike, name: str = "t_ns") -> NDArray[np.int64]:
        arr = numeric(t_ns, f"{self.path}: topic {topic}: {name}")
        if arr.ndim == 0:
            arr = arr.reshape(1)
        if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
            raise DatasetError(
                f"{self.path}: topic {topic}: {name} must be a 1-d array of integer nanoseconds, "
                f"got dtype {arr.dtype} shape {arr.shape}"
            )
        arr = arr.astype(np.int64)
        if arr.size and (arr.min() < 0 or arr.max() >= 2**63 - 1):
            raise DatasetError(f"{self.path}: topic {topic}: {name} must be >= 0 ns")
        return arr

    def _stamp(self, topic: str, t: NDArray[np.int64], stamp_ns: ArrayLike | None) -> NDArray:
        if stamp_ns is None:
            return t
        stamp = self._times(topic, stamp_ns, "stamp_ns")
        if stamp.shape != t.shape:
            raise DatasetError(
                f"{self.path}: topic {topic}: stamp_ns has {stamp.size} values for {t.size} times"
            )
        return stamp

    def _seq(self, topic: str, n: int) -> NDArray[np.int64]:
        return (self.counts[topic] + np.arange(n, dtype=np.int64)) % 2**32

    def _push(
        self,
        topic: str,
        msgtype: str,
        t: NDArray[np.int64],
        rows: NDArray[np.uint8] | None = None,
        blobs: list[bytes] | None = None,
    ) -> None:
        if self._closed:
            raise DatasetError(f"{self.path}: writer already closed")
        key = self._key(topic, msgtype)
        if len(t) == 0:
            return
        self._buffer.append(Batch(key, t, self.counts[topic], rows=rows, blobs=blobs))
        self.counts[topic] += len(t)
        first = int(t.min())
        self._t0_ns = first if self._t0_ns is None else min(self._t0_ns, first)

    def flush(self) -> None:
        """Write everything buffered, merged across topics in log-time order (stable)."""
        if not self._buffer:
            return
        self.open()
        assert self._backend is not None
        batches, self._buffer = self._buffer, []
        t_all = np.concatenate([b.t_ns for b in batches])
        order = np.argsort(t_all, kind="stable")
        try:
            self._backend.write(batches, order)
        except DatasetError:
            raise
        except Exception as exc:
            raise DatasetError(f"{self.path}: writing {self.fmt} failed ({exc})") from exc

    # -- fixed-layout writers -------------------------------------------------------------------
    def write_pose_stamped(
        self,
        topic: str,
        t_ns: ArrayLike,
        frame_id: str,
        p_m: ArrayLike,
        q_xyzw: ArrayLike,
        *,
        stamp_ns: ArrayLike | None = None,
    ) -> None:
        """``geometry_msgs/PoseStamped`` at each time: positions (T, 3) m, quaternions (T, 4)."""
        msgtype = "geometry_msgs/msg/PoseStamped"
        t = self._times(topic, t_ns)
        self._key(topic, msgtype)
        rows = self._encode(
            topic,
            encoders.encode_pose_stamped,
            self._stamp(topic, t, stamp_ns),
            frame_id,
            p_m,
            q_xyzw,
            seq=self._seq(topic, len(t)),
        )
        self._push(topic, msgtype, t, rows)

    def write_joint_states(
        self,
        topic: str,
        t_ns: ArrayLike,
        names: Sequence[str],
        position: ArrayLike,
        velocity: ArrayLike | None = None,
        effort: ArrayLike | None = None,
        *,
        frame_id: str = "",
        stamp_ns: ArrayLike | None = None,
    ) -> None:
        """``sensor_msgs/JointState`` with fixed names: position (T, k); velocity, effort
        (T, k) or None (empty)."""
        msgtype = "sensor_msgs/msg/JointState"
        t = self._times(topic, t_ns)
        self._key(topic, msgtype)
        rows = self._encode(
            topic,
            encoders.encode_joint_state,
            self._stamp(topic, t, stamp_ns),
            frame_id,
            list(names),
            position,
            velocity,
            effort,
            seq=self._seq(topic, len(t)),
        )
        self._push(topic, msgtype, t, rows)

    def write_bool(self, topic: str, t_ns: ArrayLike, values: ArrayLike) -> None:
        """``std_msgs/Bool`` at each time."""
        self._write_scalar(topic, "std_msgs/msg/Bool", t_ns, values, encoders.encode_bool)

    def write_float64(self, topic: str, t_ns: ArrayLike, values: ArrayLike) -> None:
        """``std_msgs/Float64`` at each time (a plotted signal, e.g. ``/signals/omega_i``)."""
        self._write_scalar(topic, "std_msgs/msg/Float64", t_ns, values, encoders.encode_float64)

    def _write_scalar(
        self,
        topic: str,
        msgtype: str,
        t_ns: ArrayLike,
        values: ArrayLike,
        encode: Callable[..., Any],
    ) -> None:
        """One scalar message type at each time: the values checked against the times."""
        t = self._times(topic, t_ns)
        self._key(topic, msgtype)
        values = numeric(values, f"{self.path}: topic {topic}: values")
        if values.shape != t.shape:
            raise DatasetError(
                f"{self.path}: topic {topic}: values: expected shape {t.shape}, got {values.shape}"
            )
        self._push(topic, msgtype, t, self._encode(topic, encode, values))

    def write_joy(
        self,
        topic: str,
        t_ns: ArrayLike,
        buttons: ArrayLike,
        axes: ArrayLike | None = None,
        *,
        frame_id: str = "",
        stamp_ns: ArrayLike | None = None,
    ) -> None:
        """``sensor_msgs/Joy``: buttons (T, k) int32, axes (T, a) float32 or None (empty)."""
        msgtype = "sensor_msgs/msg/Joy"
        t = self._times(topic, t_ns)
        self._key(topic, msgtype)
        rows = self._encode(
            topic,
            encoders.encode_joy,
            self._stamp(topic, t, stamp_ns),
            frame_id,
            buttons,
            axes,
            seq=self._seq(topic, len(t)),
        )
        self._push(topic, msgtype, t, rows)

    def write_intention(
        self,
        topic: str,
        t_ns: ArrayLike,
        online_state: ArrayLike,
        intention: ArrayLike,
        assist_active: ArrayLike,
        log_scores: ArrayLike,
        *,
        frame_id: str = "",
        stamp_ns: ArrayLike | None = None,
    ) -> None:
        """``preshape_msgs/Intention``: online state, windowed intention (−1 undecided),
        assistance flag, log scores (T, N)."""
        msgtype = "preshape_msgs/msg/Intention"
        t = self._times(topic, t_ns)
        self._key(topic, msgtype)
        rows = self._encode(
            topic,
            encoders.encode_intention,
            self._stamp(topic, t, stamp_ns),
            frame_id,
            online_state,
            intention,
            assist_active,
            log_scores,
            seq=self._seq(topic, len(t)),
        )
        self._push(topic, msgtype, t, rows)

    def write_tf(
        self,
        topic: str,
        t_ns: ArrayLike,
        parent_ids: Sequence[str],
        child_ids: Sequence[str],
        p_m: ArrayLike,
        q: ArrayLike,
    ) -> None:
        """``tf2_msgs/TFMessage`` with L transforms per time: p_m (T, L, 3), q (T, L, 4) xyzw."""
        msgtype = "tf2_msgs/msg/TFMessage"
        t = self._times(topic, t_ns)
        self._key(topic, msgtype)
        rows = self._encode(topic, encoders.encode_tf, t, list(parent_ids), list(child_ids), p_m, q)
        self._push(topic, msgtype, t, rows)

    def _encode(self, topic: str, fn: Any, *args: Any, **kwargs: Any) -> NDArray[np.uint8]:
        if self.encoding == "cdr":
            kwargs.pop("seq", None)
        try:
            return fn(self.encoding, *args, **kwargs)
        except DatasetError as exc:
            raise DatasetError(f"{self.path}: topic {topic}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"{self.path}: topic {topic}: bad field values ({exc})") from None

    # -- variable-layout (slow path) writers ----------------------------------------------------
    def _header(self, topic: str, stamp_ns: int, frame_id: str) -> Any:
        types = self.typestore.types
        sec, nsec = divmod(int(stamp_ns), _NS_PER_S)
        stamp = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        if self.encoding == "ros1":
            seq = int(self.counts.get(topic, 0)) % 2**32
            return types["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)
        return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def write_message(self, topic: str, msgtype: str, t_ns: int, msg: object) -> None:
        """One message of any type known to :attr:`typestore` (slow path: rosbags serialises).

        ``msg`` is an instance of ``writer.typestore.types[msgtype]``.
        """
        t = self._times(topic, t_ns)
        if t.size != 1:
            raise DatasetError(f"{self.path}: topic {topic}: write_message takes one time")
        self._key(topic, msgtype)
        store = self.typestore
        serialize = store.serialize_ros1 if self.encoding == "ros1" else store.serialize_cdr
        try:
            raw = bytes(serialize(msg, msgtype))
        except Exception as exc:
            raise DatasetError(
                f"{self.path}: topic {topic}: cannot serialise {msgtype} ({exc})"
            ) from exc
        self._push(topic, msgtype, t, blobs=[raw])

    def write_grasp_configurations(
        self,
        topic: str,
        t_ns: int,
        object_name: str,
        configurations: GraspConfigurations,
        frame_id: str,
    ) -> None:
        """``preshape_msgs/GraspConfigurations``: names, alignment vectors C and desired frames."""
        types = self.typestore.types
        msgtype = "preshape_msgs/msg/GraspConfigurations"
        self._key(topic, msgtype)
        quats = np.asarray(configurations.desired_quaternions)
        vec, point, quat, pose = (
            types["geometry_msgs/msg/Vector3"],
            types["geometry_msgs/msg/Point"],
            types["geometry_msgs/msg/Quaternion"],
            types["geometry_msgs/msg/Pose"],
        )
        msg = types[msgtype](
            header=self._header(topic, int(t_ns), frame_id),
            object_name=object_name,
            names=list(configurations.names),
            alignment_vectors=[vec(*map(float, c)) for c in configurations.alignment_vectors],
            desired_frames=[
                pose(position=point(*map(float, p)), orientation=quat(*map(float, q)))
                for p, q in zip(configurations.desired_positions_m, quats, strict=True)
            ],
        )
        self.write_message(topic, msgtype, int(t_ns), msg)

    def write_trial_event(
        self,
        topic: str,
        t_ns: int,
        *,
        event: str,
        trial_id: str,
        study: str,
        subject: str,
        phase: str,
        mode: str,
        target: str,
        change_to: str = "",
        start_kind: str = "",
        trial_index: int = 0,
        seed: int = 0,
        detail: str = "",
        frame_id: str = "",
    ) -> None:
        """``preshape_msgs/TrialEvent`` (start | intention_change | complete | abort)."""
        msgtype = "preshape_msgs/msg/TrialEvent"
        self._key(topic, msgtype)
        fields = {
            "event": event,
            "trial_id": trial_id,
            "study": study,
            "subject": subject,
            "phase": phase,
            "mode": mode,
            "target": target,
            "change_to": change_to,
            "start_kind": start_kind,
            "detail": detail,
        }
        bad = [k for k, v in fields.items() if not isinstance(v, str)]
        if bad:
            raise DatasetError(f"{self.path}: topic {topic}: fields {bad} must be strings")
        for name, value in (("trial_index", trial_index), ("seed", seed)):
            if not -(2**63) <= int(value) < 2**63:
                raise DatasetError(f"{self.path}: topic {topic}: {name} must fit int64")
        msg = self.typestore.types[msgtype](
            header=self._header(topic, int(t_ns), frame_id),
            trial_index=int(trial_index),
            seed=int(seed),
            **fields,
        )
        self.write_message(topic, msgtype, int(t_ns), msg)
