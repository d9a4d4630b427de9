"""One log into its trials: bind topics, stream, segment by ``/trial/event``, align, write.

Messages are read in file order and never decoded one by one on the hot path: each bound
stream keeps raw bytes and decodes them in batches (:mod:`ingest.fastpath`) of
:data:`CHUNK` messages. ``/trial/event`` messages drive segmentation: ``start`` opens a trial
(stream data before it is dropped), ``intention_change`` records the change, ``complete`` /
``abort`` fix its end; the trial is finished as soon as a message later than its end arrives
(or at the end of the file), so data stamped exactly at the end still belongs to it. Only the
current trial's decoded columns are held in memory; its frames go to the part writer as one
row group. A log without events is one trial (metadata from a sidecar ``<file>.toml`` or the
file name: :func:`_sidecar_meta`), or the trials the folder's ``trials.csv`` cuts out of it
(:mod:`ingest.labels`: its rows become the start, change and complete events the log lacks).
A trial without a target has no task, so its ``completed`` is null (never "completed").
Stream data outside every trial is not tabled (it is counted in the report).

Storage order (issue 12): MCAP allows messages in any order, and the trials must not depend
on it. Streaming is exact whenever no message arrives after the trial it belongs to was
written, trial events come in log-time order, a required stream has been seen when the first
trial is finished (events stored ahead of the data, topic by topic, are not: issue 29 class
15), and the scene in hand when a trial is finished is not a later trial's; otherwise the
log is read again, every message held in memory (:data:`MAX_SORT_BYTES`,
``PRESHAPE_MAX_SORT_BYTES``) and sorted by log time (stable), and the file is flagged
``storage_not_in_time_order``. Logs stored trial by trial, as recorders and
the synthetic writer store them, take the one pass.

Clocks that make no sense are not quietly wrong trials: negative log times fail the log;
a message at the int64 maximum is left out and said; an event outside every trial (a
``complete`` before its ``start`` in log time, or with none) makes the log partial; a jump
longer than the map's ``quality.max_gap_s`` inside a trial leaves the trial out, said; messages
dropped for a repeated log time make the log partial.
"""

from __future__ import annotations

import os
import re
import tomllib
from collections import Counter, deque
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, NotRequired, TypedDict, cast

import numpy as np

from preshape.ingest.errors import IngestError
from preshape.ingest.fastpath import FieldPath, decode_fields, is_string_array, resolve_path
from preshape.ingest.frames import AlignedStream
from preshape.ingest.labels import LABELS_FILE, TrialWindow, sidecar_path, windows_for
from preshape.ingest.parts import TrialMeta
from preshape.ingest.quality import index_flags, order_and_flag, quaternion_norm, value_flags
from preshape.ingest.readers.base import library_errors
from preshape.ingest.readers.mcap_reader import McapReader
from preshape.ingest.readers.raws import Raws
from preshape.ingest.readers.rosbag_readers import Ros1Reader, Ros2Reader, ros2_metadata
from preshape.ingest.typestores import TypeRegistry, normalize_type
from preshape.io import safe_component
from preshape.model import GraspConfigurations
from preshape.model.errors import ModelError
from preshape.model.rotations import quat_to_matrix
from preshape.tables import MODES, PHASES, START_KINDS

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator
    from pathlib import Path

    from preshape.ingest.detect import LogSource
    from preshape.ingest.parts import PartWriter
    from preshape.ingest.readers.base import Batch, Channel, LogReader
    from preshape.ingest.topicmap import StreamSpec, TopicMap

__all__ = ["CHUNK", "LogResult", "TrialMeta", "ingest_log", "open_reader"]

CHUNK = 4096
#: messages (bytes) a log stored out of log-time order may hold to be sorted in memory
MAX_SORT_BYTES = 1 << 30
_END = 2**63 - 1
#: the channel id of the trial events made from ``trials.csv`` rows (no reader's id is negative)
_LABEL_CID = -1
_STAMP = (FieldPath(("header", "stamp", "sec")), FieldPath(("header", "stamp", "nanosec")))
_COLUMN_ORDER: tuple[str, ...] = ("px", "py", "pz", "qx", "qy", "qz", "qw", "value")
_COLUMN_ORDER += (*(f"j{i}" for i in range(7)), "online_state", "intention", "assist_active")


def open_reader(source: LogSource) -> LogReader:
    """The reader of a detected log (not yet opened).

    A ROS 2 bag with uncompressed MCAP storage is streamed by the MCAP reader (faster, and it
    salvages damaged storage) with the counts its ``metadata.yaml`` declares; other ROS 2 bags
    go through rosbags.
    """
    if source.format == "mcap":
        return McapReader(source.path)
    if source.format == "ros1":
        return Ros1Reader(source.path)
    if source.format == "ros2-mcap" and source.recovered:
        reader = McapReader(source.path, source.storage)
        reader.flags.append("recovered")
        return reader
    if source.format == "ros2-mcap":
        files, declared, compression = ros2_metadata(source.path)
        if not compression and all(f.is_file() for f in files):
            return McapReader(source.path, tuple(files), declared)
    return Ros2Reader(source.path, source.storage, source.sqlite)


def safe_id(text: str) -> str:
    """A trial id that is one safe path component (:func:`preshape.io.safe_component`): only
    ``[A-Za-z0-9_.-]`` (others become ``_``), never ``.``/``..`` or a leading ``.``/``-``,
    at most 128 characters; it names replay figures and ``make replay-trial`` targets."""
    return safe_component(text, "trial")


@dataclass
class LogResult:
    """What one log gave: counts per topic, flags, trials written."""

    read: dict[str, int]
    declared: dict[str, int] | None
    flags: list[str]
    topic_flags: dict[str, set[str]]
    damage: str | None
    n_trials: int
    metadata: dict[str, dict[str, str]]
    problems: list[str] = field(default_factory=list)


class _Stream:
    """Raw messages of one logical stream, decoded in batches."""

    def __init__(self, spec: StreamSpec, log: _LogIngest) -> None:
        self.spec = spec
        self.log = log
        self.names = [c for c in _COLUMN_ORDER if c in spec.columns]
        self.paths = [spec.columns[c] for c in self.names]
        self.channels: list[Channel] = []
        self.times: list[np.ndarray] = []
        self.raws = Raws()
        self.chunk_t: list[np.ndarray] = []
        self.chunk_v: list[np.ndarray] = []
        self.has_stamp = False
        self.msgtype = ""
        self.encoding = ""

    @property
    def topic(self) -> str:
        return self.channels[0].topic if self.channels else self.spec.topic

    def extend(self, t: np.ndarray, raws: Raws) -> None:
        self.times.append(t)
        self.raws.extend(raws)
        if len(self.raws) >= CHUNK:
            self.flush()

    def flush(self) -> None:
        if not self.raws:
            return
        store = self.log.registry.store(self.encoding)
        paths = self.paths + list(_STAMP) if self.has_stamp else self.paths
        if self.encoding == "cdr":

            def deserialize(raw: bytes) -> object:
                return store.deserialize_cdr(raw, self.msgtype)
        else:

            def deserialize(raw: bytes) -> object:
                return store.deserialize_ros1(raw, self.msgtype)

        resolve = self._by_name if self.spec.joint_names else None
        with library_errors(self.log.path, f"cannot decode {self.msgtype}", self.topic):
            values, _ = decode_fields(
                self.raws, store, self.msgtype, self.encoding, paths, deserialize, resolve
            )
        self.chunk_t.append(np.concatenate(self.times))
        self.chunk_v.append(values)
        self.times, self.raws = [], Raws()

    def _by_name(self, msg: object) -> list[FieldPath]:
        """The joint fields of one message, picked by name (``names`` in the topic map).

        ROS lets a JointState list its joints in any order, so the map's names, not the
        positions, say which value is which joint (issue 29 class 8). A message without names
        is taken by position, but only when it carries exactly the map's count of values.

        Raises:
            IngestError: names repeated, unknown to the map (more names than the map's are
                unknown ones), missing, or not one per value; or no names and another count.
        """
        spec = self.spec
        names = [str(n) for n in getattr(msg, spec.names_field)]
        values_attr = spec.columns["j0"].attrs
        values: Any = msg
        for attr in values_attr:
            values = getattr(values, attr)
        n_values = len(values)
        where = f"{self.log.path}, topic {self.topic}"
        expected = list(spec.joint_names)
        if not names:
            if n_values != len(expected):
                raise IngestError(
                    f"{where}: a message names no joints and carries {n_values} "
                    f"{'.'.join(values_attr)} values; topic map {self.log.map.name!r} expects "
                    f"{len(expected)} ({expected}) to take them by position"
                )
            paths = [FieldPath(values_attr, i) for i in range(len(expected))]
            return paths + list(_STAMP) if self.has_stamp else paths
        shown = _shown(names)
        if repeated := sorted(n for n, k in Counter(names).items() if k > 1):
            raise IngestError(
                f"{where}: joint name(s) {_shown(repeated)} repeat in {spec.names_field} {shown}"
            )
        missing = [n for n in expected if n not in names]
        unknown = [n for n in names if n not in expected]
        if missing or unknown:
            said = [f"unknown {_shown(unknown)}"] if unknown else []
            said += [f"missing {missing}"] if missing else []
            raise IngestError(
                f"{where}: joint names {shown} are not the {len(expected)} joints topic map "
                f"{self.log.map.name!r} expects for stream {spec.name} ({expected}): "
                f"{', '.join(said)}; a topic map with names = [...] in the log's terms reads them"
            )
        if n_values != len(names):
            raise IngestError(
                f"{where}: {len(names)} joint names {shown} but {n_values} "
                f"{'.'.join(values_attr)} values (one per name expected)"
            )
        paths = [FieldPath(values_attr, names.index(n)) for n in spec.joint_names]
        return paths + list(_STAMP) if self.has_stamp else paths

    def take(self, t_lo: int, t_hi: int) -> tuple[np.ndarray, np.ndarray]:
        """Samples with ``t_lo <= t <= t_hi`` (file order); later ones stay buffered."""
        self.flush()
        width = len(self.paths) + (2 if self.has_stamp else 0)
        if not self.chunk_t:
            return np.zeros(0, np.int64), np.zeros((0, width))
        t = np.concatenate(self.chunk_t)
        v = np.concatenate(self.chunk_v)
        inside = (t >= t_lo) & (t <= t_hi)
        later = t > t_hi
        self.chunk_t, self.chunk_v = ([t[later]], [v[later]]) if later.any() else ([], [])
        return t[inside], v[inside]

    def drop_before(self, t0: int) -> None:
        self.flush()
        if self.chunk_t:
            t = np.concatenate(self.chunk_t)
            v = np.concatenate(self.chunk_v)
            keep = t >= t0
            self.chunk_t, self.chunk_v = [t[keep]], [v[keep]]


def _flag_value(value: str) -> str:
    """A value from the log as part of a flag: one safe component (no comma, the flags'
    separator; no control character), as :func:`safe_id` makes trial ids."""
    return safe_component(value, "value")


def _vocabulary_flags(trial: TrialMeta) -> list[str]:
    """``unknown_phase:<value>``, ``unknown_mode:<value>``, ``unknown_start_kind:<value>``
    for trial metadata outside the schema's vocabulary (:mod:`preshape.tables`, DESIGN §5), and
    ``unknown_event_kind:<kind>`` per event kind outside it (issue 29 class 11): such a trial is
    still tabled, but no stage can place it without being told."""
    flags = [
        f"unknown_{name}:{_flag_value(value)}"
        for name, value, vocabulary in (
            ("phase", trial.phase, PHASES),
            ("mode", trial.mode, MODES),
            ("start_kind", trial.start_kind, START_KINDS),
        )
        if value is not None and value not in vocabulary
    ]
    return flags + [f"unknown_event_kind:{_flag_value(k)}" for k in sorted(trial.unknown_kinds)]


def _shown(names: list[str], most: int = 10) -> str:
    """At most ``most`` names of a list, for a message (a hostile log may carry millions)."""
    if len(names) <= most:
        return repr(names)
    return f"{names[:most]!r} and {len(names) - most} more"


class _SidecarMeta(TypedDict):
    """A trial's metadata from its sidecar ``<log>.toml`` over what the file name says."""

    trial_id: str
    study: str | None
    subject: NotRequired[str]
    trial_index: NotRequired[int]
    phase: NotRequired[str]
    mode: NotRequired[str]
    target: NotRequired[str]
    change_to: NotRequired[str]
    start_kind: NotRequired[str]
    seed: NotRequired[int]


#: the sidecar's keys and their types (docs/own-logs.md lists their meaning)
SIDECAR_KEYS: dict[str, type] = {
    "trial_id": str,
    "study": str,
    "subject": str,
    "trial_index": int,
    "phase": str,
    "mode": str,
    "target": str,
    "change_to": str,
    "start_kind": str,
    "seed": int,
}


def _sidecar_meta(path: Path, study: str | None) -> _SidecarMeta:
    """A whole-log trial's metadata: the sidecar's keys (:data:`SIDECAR_KEYS`) over what the
    file name ``<subject>-<phase>-<index>`` says (phase one of train, test, compare), over the
    trial id = the file's stem and the study ingest was given.

    Raises:
        IngestError: the sidecar is not TOML, has an unknown key or a value of another type.
    """
    sidecar = sidecar_path(path)
    meta: dict[str, object] = {}
    if sidecar.is_file():
        try:
            meta = tomllib.loads(sidecar.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise IngestError(f"{sidecar}: sidecar metadata is not valid TOML ({exc})") from exc
        allowed = set(SIDECAR_KEYS)
        if unknown := sorted(set(meta) - allowed):
            raise IngestError(f"{sidecar}: unknown key(s) {unknown}; allowed {sorted(allowed)}")
        for key, value in meta.items():
            expected = SIDECAR_KEYS[key]
            if not isinstance(value, expected) or isinstance(value, bool):
                raise IngestError(
                    f"{sidecar}: {key} must be {'an integer' if expected is int else 'a string'}"
                    f", got {value!r}"
                )
    stem = path.name.split(".")[0] if path.is_file() else path.name
    match = re.fullmatch(
        r"(?P<subject>[A-Za-z0-9_.]+)-(?P<phase>train|test|compare)-(?P<i>\d+)", stem
    )
    defaults: _SidecarMeta = {"trial_id": safe_id(stem), "study": study}
    if match:
        defaults["subject"] = match["subject"]
        defaults["phase"] = match["phase"]
        defaults["trial_index"] = int(match["i"])
    # every key and value type of the sidecar was checked above
    return {**defaults, **cast("_SidecarMeta", meta)}


class _LogIngest:
    """The state of one log's ingest (see the module docstring)."""

    def __init__(
        self,
        source: LogSource,
        topic_map: TopicMap,
        writer: PartWriter,
        rel_source: str,
        study: str | None,
        in_time_order: bool = False,
        windows: list[TrialWindow] | None = None,
    ) -> None:
        self.source = source
        self.path = source.path
        self.map = topic_map
        self.writer = writer
        self.rel_source = rel_source
        self.study = study
        self.registry = TypeRegistry()
        self.by_topic = topic_map.by_topic()
        self.streams: dict[str, _Stream] = {}
        self.routes: dict[int, _Stream | Callable[[int, bytes], None] | None] = {}
        self.open_trial: TrialMeta | None = None
        self.closing = _END
        self.trials_seen = 0
        self.scene: GraspConfigurations | None = None
        self.scene_quats: np.ndarray | None = None
        self.topic_flags: dict[str, set[str]] = {}
        self.flags: list[str] = []
        self.first_t: int | None = None
        self.last_t: int | None = None
        #: read sorted by log time (after streaming found the storage out of order)
        self.in_time_order = in_time_order
        #: end of the last trial written, and whether a message at exactly that time was its
        self.floor: int | None = None
        self.floor_closed = False
        #: log time of the last trial event, the channels events come on, the scene's time
        self.handler_t: int | None = None
        self.event_cids: set[int] = set()
        self.scene_t: int | None = None
        #: events no trial was open for; what made the log's data incomplete
        self.outside_events: list[str] = []
        self.problems: list[str] = []
        self.sentinel_messages = 0
        self.reader: LogReader | None = None
        #: (events topic, event kind outside tables.EVENT_KINDS) -> events of it in the log
        self.unknown_kinds: dict[tuple[str, str], int] = {}
        #: the trials ``trials.csv`` cuts out of this log, and the events made of them that
        #: were given to the loop and not yet handled (:meth:`_with_windows`)
        self.windows = windows
        self.label_events: deque[tuple[int, str, TrialWindow]] = deque()

    # ---- binding -------------------------------------------------------------------------
    def _bind(self, cid: int) -> _Stream | Callable[[int, bytes], None] | None:
        """What a channel's messages go to: a stream, a per-message handler, or nothing."""
        assert self.reader is not None
        channel = self.reader.channels.get(cid)
        if channel is None:
            return None
        topic = "/" + channel.topic.lstrip("/")
        spec = self.by_topic.get(topic)
        if spec is None:  # not decoded: only say whether it could be
            if not self.registry.could_decode(
                channel.msgtype, channel.encoding, channel.definition
            ):
                self.topic_flags.setdefault(channel.topic, set()).add("unknown_type")
            return None
        where = f"{self.path}, topic {channel.topic}"
        try:
            known = bool(channel.msgtype) and self.registry.add(
                channel.msgtype, channel.encoding, channel.definition, channel.definition_encoding
            )
        except IngestError as exc:
            raise IngestError(f"{where}: {exc}") from None
        if channel.encoding not in ("cdr", "ros1"):
            raise IngestError(
                f"{where}: message encoding {channel.encoding!r} (expected cdr or ros1)"
            )
        if spec.msgtype and normalize_type(channel.msgtype) != spec.msgtype:
            raise IngestError(
                f"{where}: type {channel.msgtype or '(none)'}, but topic map "
                f"{self.map.name!r} expects {spec.msgtype} for stream {spec.name}"
            )
        if not known:
            raise IngestError(
                f"{where}: unknown message type {channel.msgtype or '(none)'}: the log carries "
                "no definition and it is neither a ROS 2 Humble nor a project type"
            )
        store = self.registry.store(channel.encoding)
        if spec.kind in ("scene", "events"):
            return self._scene_sink(channel) if spec.kind == "scene" else self._event_sink(channel)
        stream = self.streams.get(spec.name)
        if stream is None:
            for column, path in spec.columns.items():
                try:
                    resolve_path(store, channel.msgtype, path)
                except IngestError as exc:
                    raise IngestError(
                        f"{where}: topic map {self.map.name!r} stream {spec.name}.{column} "
                        f"names a missing field: {exc}"
                    ) from None
            if spec.joint_names and not is_string_array(store, channel.msgtype, spec.names_field):
                raise IngestError(
                    f"{where}: topic map {self.map.name!r} stream {spec.name} picks joints by "
                    f"name, but {channel.msgtype} has no string array {spec.names_field!r}"
                )
            stream = _Stream(spec, self)
            stream.msgtype = channel.msgtype
            stream.encoding = channel.encoding
            try:
                resolve_path(store, channel.msgtype, _STAMP[0])
                stream.has_stamp = True
            except IngestError:
                stream.has_stamp = False
            self.streams[spec.name] = stream
        elif channel.msgtype != stream.msgtype or channel.encoding != stream.encoding:
            raise IngestError(f"{where}: a second connection with a different type or encoding")
        stream.channels.append(channel)
        return stream

    def _decode(self, channel: Channel, raw: bytes) -> Any:
        """One message, decoded by the library.

        Its class depends on ``channel.msgtype`` (rosbags types it ``object``), so its fields
        are reached dynamically; a message of another type than expected raises
        ``AttributeError``, which the sinks report as an :class:`IngestError`.
        """
        store = self.registry.store(channel.encoding)
        with library_errors(self.path, f"cannot decode {channel.msgtype}", channel.topic):
            if channel.encoding == "cdr":
                return store.deserialize_cdr(raw, channel.msgtype)
            return store.deserialize_ros1(raw, channel.msgtype)

    def _scene_sink(self, channel: Channel) -> Callable[[int, bytes], None]:
        def sink(t: int, raw: bytes) -> None:
            msg = self._decode(channel, raw)
            try:
                names = tuple(str(n) for n in msg.names)
                C = np.array([[v.x, v.y, v.z] for v in msg.alignment_vectors], dtype=np.float64)
                frames = msg.desired_frames
                p = np.array([[f.position.x, f.position.y, f.position.z] for f in frames], float)
                q = np.array(
                    [
                        [f.orientation.x, f.orientation.y, f.orientation.z, f.orientation.w]
                        for f in frames
                    ],
                    dtype=float,
                )
                R = quat_to_matrix(q) if len(q) else np.zeros((0, 3, 3))
                norm = quaternion_norm(q)
                if (~(np.abs(norm - 1.0) <= self.map.quality.quaternion_tolerance)).any():
                    # normalised for the desired frames, but not what a unit check passes
                    self.topic_flags.setdefault(channel.topic, set()).add("non_unit_quaternion")
                self.scene = GraspConfigurations(names, C, R, p)
                self.scene_t = t
                self.scene_quats = q
            except (ModelError, AttributeError, ValueError) as exc:
                raise IngestError(
                    f"{self.path}, topic {channel.topic}: grasp configurations invalid ({exc})"
                ) from exc

        return sink

    def _event_sink(self, channel: Channel) -> Callable[[int, bytes], None]:
        if self.windows is not None:
            raise IngestError(
                f"{self.path}, topic {channel.topic}: the log has trial events and "
                f"{LABELS_FILE} cuts trials out of it too: label it one way (drop its rows)"
            )
        self.event_cids.add(channel.id)

        def sink(t: int, raw: bytes) -> None:
            msg = self._decode(channel, raw)
            try:
                self._on_event(t, msg, channel.topic)
            except AttributeError as exc:
                raise IngestError(
                    f"{self.path}, topic {channel.topic}: not a TrialEvent ({exc})"
                ) from exc

        return sink

    # ---- segmentation -------------------------------------------------------------------
    def _on_event(self, t: int, msg: Any, topic: str) -> None:
        kind = str(msg.event)
        target = str(msg.target)
        detail = str(msg.detail)
        if kind == "start":
            if self.open_trial is not None:
                if self.open_trial.t_end_ns is None:
                    self.open_trial.t_end_ns = t
                    self.open_trial.flags.append("no_end_event")
                self._finish()
            trial_id = str(msg.trial_id)
            meta = TrialMeta(
                trial_id=safe_id(trial_id),
                study=str(msg.study) or self.study,
                subject=str(msg.subject) or None,
                trial_index=int(msg.trial_index),
                phase=str(msg.phase) or None,
                mode=str(msg.mode) or None,
                target=target or None,
                change_to=str(msg.change_to) or None,
                start_kind=str(msg.start_kind) or None,
                seed=int(msg.seed),
                t_start_ns=t,
            )
            if meta.trial_id != trial_id:
                meta.flags.append("trial_id_sanitised")
            meta.events.append((t, kind, target, detail))
            for stream in self.streams.values():
                stream.drop_before(t)
            self.open_trial = meta
            self.trials_seen += 1
            return
        trial = self.open_trial
        if trial is None or trial.t_end_ns is not None:
            # e.g. a complete before (in log time) its start, or one with no start at all
            self.topic_flags.setdefault(topic, set()).add("event_outside_trial")
            self.outside_events.append(f"{kind} at {t} ns")
            return
        trial.events.append((t, kind, target, detail))
        if kind == "intention_change":
            if trial.change_time_ns is None:
                trial.change_time_ns = t
            trial.change_to = target or trial.change_to
        elif kind in ("complete", "abort"):
            trial.t_end_ns = t
            trial.completed = kind == "complete"
            self.closing = t
        else:
            # kept in the events table, but no stage reads it: said on the trial and topic
            trial.unknown_kinds[kind] = trial.unknown_kinds.get(kind, 0) + 1
            key = (topic, kind)
            self.unknown_kinds[key] = self.unknown_kinds.get(key, 0) + 1

    # ---- finishing a trial ----------------------------------------------------------------
    def _check_required(self) -> None:
        assert self.reader is not None
        for group in self.map.required_any:
            if not any(name in self.streams for name in group):
                tried = ", ".join(f"{n}: {self.map.streams[n].topic}" for n in group)
                have = sorted(
                    {f"{c.topic} ({c.msgtype or '?'})" for c in self.reader.channels.values()}
                )
                raise IngestError(
                    f"{self.path}: missing required stream; topic map {self.map.name!r} tried "
                    f"[{tried}]; the log has topics {have}"
                )

    def _finish(self) -> None:
        trial = self.open_trial
        assert trial is not None
        try:
            self._check_required()
        except IngestError as exc:
            if self.in_time_order:
                raise
            # trial events stored ahead of the data (topic-block order): the stream may come
            # later in the file, so the order, not the log, is what streaming cannot take
            raise _UnorderedError(exc) from None
        t_end = trial.t_end_ns if trial.t_end_ns is not None else (self.last_t or trial.t_start_ns)
        if not self.in_time_order and self.scene_t is not None and self.scene_t > t_end:
            raise _UnorderedError  # the scene in hand is a later trial's: stored ahead of time
        streams: dict[str, tuple[str, AlignedStream]] = {}
        flags = list(trial.flags) + _vocabulary_flags(trial)
        q = self.map.quality
        for name, stream in self.streams.items():
            t, v = stream.take(trial.t_start_ns, t_end)
            if len(t) == 0:
                continue
            n_read = len(t)
            t, v, timing = order_and_flag(t, v, q.gap_factor)
            if len(t) < n_read:
                self.problems.append(
                    f"trial {trial.trial_id}, topic {stream.topic}: {n_read - len(t)} of {n_read} "
                    "messages share a log time with an earlier one (dropped, first kept)"
                )
            columns = {c: v[:, j] for j, c in enumerate(stream.names)}
            for c in ("px", "py", "pz"):
                if c in columns and stream.spec.scale != 1.0:
                    columns[c] = columns[c] * stream.spec.scale
            stamps = (
                v[:, -2].astype(np.int64) * 1_000_000_000 + v[:, -1].astype(np.int64)
                if stream.has_stamp
                else None
            )
            stream_flags = timing + value_flags(stream.spec, columns, stamps, q)
            if self.scene is not None:
                stream_flags += index_flags(columns, self.scene.n)
            for f in stream_flags:
                flags.append(f"{f}:{stream.topic}")
                self.topic_flags.setdefault(stream.topic, set()).add(f)
            cut_short = "truncated" in trial.flags
            streams[name] = (stream.spec.kind, AlignedStream(t, columns, cut_short))
        flags.extend(
            f"absent:{name}"
            for name in ("clutch", "assist_enabled")
            if name in self.map.streams and name not in streams
        )
        clock_name = next((c for c in self.map.clock if c in streams), None)
        if clock_name is None:
            flags.append("no_clock_samples")
            clock_t = np.zeros(0, dtype=np.int64)
            self.problems.append(f"trial {trial.trial_id}: no clock stream samples (0 frames)")
        else:
            clock_t = streams[clock_name][1].t
            steps = np.diff(clock_t)
            if len(steps) and float(steps.max()) > q.max_gap_s * 1e9:
                # a day or a century inside one trial: the clock, not the recording, jumped
                self.problems.append(
                    f"trial {trial.trial_id}: log time jumps by {float(steps.max()) / 1e9:.6g} s "
                    f"inside the trial (topic map quality.max_gap_s = {q.max_gap_s:g}): left out"
                )
                self._done(trial, t_end)
                return
        if self.reader is not None and self.reader.damage and "truncated" in trial.flags:
            flags.append("partial")
        if trial.whole_log and len(clock_t):
            # a log without events: the trial spans the clock stream, not stray early messages
            trial.t_start_ns, t_end = int(clock_t[0]), int(clock_t[-1])
        self.writer.write_trial(
            trial,
            t_end,
            clock_t,
            streams,
            flags,
            source=self.rel_source,
            source_format=self.source.format,
            scene=self.scene,
            scene_quats=self.scene_quats,
        )
        self._done(trial, t_end)

    def _done(self, trial: TrialMeta, t_end: int) -> None:
        """The trial is written (or left out): later messages up to ``t_end`` are late."""
        # messages up to t_end belong to this trial (at t_end itself only when an end event
        # closed it: a trial cut by the next start leaves that instant to the next trial)
        if self.floor is None or t_end >= self.floor:
            self.floor = t_end
            self.floor_closed = trial.t_end_ns is not None and "no_end_event" not in trial.flags
        self.open_trial = None
        self.closing = _END

    def whole_log_trial(self) -> TrialMeta:
        meta = _sidecar_meta(self.path, self.study)
        return TrialMeta(
            trial_id=safe_id(meta["trial_id"]),
            study=meta.get("study"),
            subject=meta.get("subject"),
            trial_index=meta.get("trial_index"),
            phase=meta.get("phase"),
            mode=meta.get("mode"),
            target=meta.get("target"),
            change_to=meta.get("change_to"),
            start_kind=meta.get("start_kind"),
            seed=meta.get("seed"),
            t_start_ns=self.first_t or 0,
            t_end_ns=self.last_t or 0,
            # the recording ended; a task it completed needs a target (else: no task, null)
            completed=True if meta.get("target") else None,
            whole_log=True,
        )

    # ---- trials.csv ----------------------------------------------------------------------
    def _with_windows(self, batches: Iterator[Batch]) -> Iterator[Batch]:
        """``batches`` (sorted by log time) with the events of :attr:`windows` put in: each
        just before the first message at or after its time, so data stamped at a window's
        start or end belongs to its trial, as with a log's own events. The windows' times
        count from the log's first message."""
        assert self.windows is not None
        events: deque[tuple[int, str, TrialWindow]] | None = None

        def one(t: int) -> Batch:
            return np.array([_LABEL_CID], np.int64), np.array([t], np.int64), Raws.from_list([b""])

        for cids, times, datas in batches:
            if len(cids) == 0:
                continue
            if events is None:
                events = _window_events(self.windows, int(times[0]))
            lo = 0
            while events and events[0][0] <= int(times[-1]):
                cut = max(lo, int(np.searchsorted(times, events[0][0], side="left")))
                if cut > lo:
                    yield cids[lo:cut], times[lo:cut], datas.take(np.arange(lo, cut))
                self.label_events.append(events.popleft())
                yield one(self.label_events[-1][0])
                lo = cut
            if lo < len(cids):
                yield (cids[lo:], times[lo:], datas.take(np.arange(lo, len(cids))))
        while events:  # windows that end after the log's last message
            self.label_events.append(events.popleft())
            yield one(self.label_events[-1][0])

    def _label_sink(self, t: int, _raw: bytes) -> None:
        """A ``trials.csv`` event (see :meth:`_with_windows`), handled as a log's own."""
        _, kind, w = self.label_events.popleft()
        target = (w.change_to if kind == "intention_change" else w.target) or ""
        msg = SimpleNamespace(
            event=kind, target=target, detail=f"{LABELS_FILE} row {w.line}",
            trial_id=w.trial_id, study="", subject=w.subject or "", trial_index=0,
            phase=w.phase or "", mode=w.mode or "", change_to=w.change_to or "",
            start_kind="", seed=0,
        )  # fmt: skip
        self._on_event(t, msg, LABELS_FILE)
        trial = self.open_trial
        assert trial is not None
        if kind == "start":  # what the CSV does not say is unknown, not 0
            trial.trial_index, trial.seed = w.trial_index, None
        elif kind == "complete" and not w.target:
            trial.completed = None  # a window without a target has no task to complete

    # ---- the loop -----------------------------------------------------------------------
    def _route(self, cids: np.ndarray, times: np.ndarray, datas: Raws, lo: int, hi: int) -> None:
        """Give messages ``lo:hi`` (no handler messages among them) to their streams, finishing
        a trial whose end the messages pass."""
        while lo < hi:
            seg_t = times[lo:hi]
            cut = hi
            if self.closing != _END:
                past = seg_t > self.closing
                if past.any():
                    cut = lo + int(np.argmax(past))
            if cut > lo and self._late(int(times[lo:cut].min())):
                raise _UnorderedError  # a message of a trial already written
            seg_c = cids[lo:cut]
            # per stream, not per channel: a stream fed by several channels (or connections)
            # on one topic keeps the messages in their order, merged
            fed: dict[int, tuple[_Stream, list[int]]] = {}
            for cid in np.unique(seg_c).tolist():
                route = self.routes.get(cid)
                if isinstance(route, _Stream):
                    fed.setdefault(id(route), (route, []))[1].append(cid)
            for stream, stream_cids in fed.values():
                mask = (
                    seg_c == stream_cids[0]
                    if len(stream_cids) == 1
                    else np.isin(seg_c, stream_cids)
                )
                idx = np.flatnonzero(mask) + lo
                stream.extend(times[idx], datas.take(idx))
            if cut < hi:
                if cut > lo:
                    t_max = int(times[lo:cut].max())
                    self.last_t = t_max if self.last_t is None else max(self.last_t, t_max)
                self._finish()
            lo = cut

    def _flag_empty_streams(self, read: dict[str, int]) -> None:
        """A mapped topic the log declares but holds no message of (issue 29 class 13): its
        columns are null in every trial; say so (``empty_stream`` on the topic and the file,
        and the log is partial) rather than pass it as a log without that stream."""
        for topic in sorted(t for t, n in read.items() if n == 0):
            spec = self.by_topic.get("/" + topic.lstrip("/"))
            if spec is None or spec.kind == "events":  # no events: one whole-log trial
                continue
            self.topic_flags.setdefault(topic, set()).add("empty_stream")
            self.flags.append(f"empty_stream:{topic}")
            self.problems.append(
                f"topic {topic} (stream {spec.name}) is in the log but holds no message: "
                "its columns are null"
            )

    def _late(self, t: int) -> bool:
        """Whether a message at ``t`` arrives after the trial it would belong to was written
        (the storage is then not in an order streaming can segment: read it sorted)."""
        if self.in_time_order or self.floor is None:
            return False
        return t < self.floor or (t == self.floor and self.floor_closed)

    def run(self) -> LogResult:
        """Read the log and write its trials.

        Raises:
            _UnorderedError: (streaming only) the storage order would mis-segment; read it again
                with ``in_time_order``.
        """
        counts: dict[int, int] = {}
        with open_reader(self.source) as reader:
            self.reader = reader
            # bodies of topics the map does not bind may be skipped unread (issue 29 class 17)
            reader.wanted = lambda channel: "/" + channel.topic.lstrip("/") in self.by_topic
            routes = self.routes
            first: int | None = None
            last: int | None = None
            batches = _in_time_order(reader) if self.in_time_order else reader.batches()
            if self.windows is not None:
                routes[_LABEL_CID] = self._label_sink
                self.event_cids.add(_LABEL_CID)
                batches = self._with_windows(batches)
            for cids, times, datas in batches:
                if len(cids) == 0:
                    continue
                if int(times.min()) < 0:
                    raise IngestError(
                        f"{self.path}: log time {int(times.min())} ns is negative (before 1970): "
                        "the recorder's clock cannot be right"
                    )
                if int(times.max()) >= _END:
                    # the int64 maximum is a sentinel, not a time: such a message would be
                    # dropped past every trial, and its frame filled from the next, unsaid
                    sentinel = times >= _END
                    for cid in cids[sentinel].tolist():
                        counts[cid] = counts.get(cid, 0) + 1
                    self.sentinel_messages += int(sentinel.sum())
                    keep = np.flatnonzero(~sentinel)
                    cids, times, datas = cids[keep], times[keep], datas.take(keep)
                    if len(cids) == 0:
                        continue
                present, per = np.unique(cids, return_counts=True)
                handlers: dict[int, Callable[[int, bytes], None]] = {}
                for cid, k in zip(present.tolist(), per.tolist(), strict=True):
                    counts[cid] = counts.get(cid, 0) + k
                    if cid not in routes:
                        routes[cid] = self._bind(cid)
                    route = routes[cid]
                    if route is not None and not isinstance(route, _Stream):
                        handlers[cid] = route
                t_min = int(times.min())
                first = t_min if first is None else min(first, t_min)
                stops = np.flatnonzero(np.isin(cids, list(handlers))).tolist() if handlers else []
                lo = 0
                for stop in [*stops, len(cids)]:
                    self._route(cids, times, datas, lo, stop)
                    if stop < len(cids):
                        t = int(times[stop])
                        cid = int(cids[stop])
                        if self._late(t) or (
                            cid in self.event_cids
                            and self.handler_t is not None
                            and t < self.handler_t
                        ):
                            raise _UnorderedError  # events out of time order, or after their trial
                        if cid in self.event_cids:
                            self.handler_t = t
                        if t > self.closing:
                            self._finish()
                        self.last_t = t if self.last_t is None else max(self.last_t, t)
                        handlers[cid](t, datas[stop])
                    lo = stop + 1
                t_max = int(times.max())
                last = t_max if last is None else max(last, t_max)
                self.last_t = last
            self.first_t, self.last_t = first, last
            if self.in_time_order and self.windows is None:  # labelled logs are read sorted
                self.flags.append("storage_not_in_time_order")
            if self.open_trial is not None:
                if self.open_trial.t_end_ns is None:
                    self.open_trial.flags.append("truncated" if reader.damage else "no_end_event")
                self._finish()
            elif self.trials_seen == 0:
                if reader.damage and first is None:
                    raise IngestError(f"{self.path}: no message readable ({reader.damage})")
                self._check_required()
                self.open_trial = self.whole_log_trial()
                if reader.damage:
                    self.open_trial.flags.append("truncated")
                    self.open_trial.completed = False
                if self.outside_events:
                    # events but no start: the trial's id, subject and phase are unknown
                    self.open_trial.flags.append("no_start_event")
                    self.open_trial.completed = False
                self._finish()
            if self.sentinel_messages:
                self.problems.append(
                    f"{self.sentinel_messages} message(s) stamped at the int64 maximum (not a "
                    "time): left out"
                )
            if self.outside_events:
                shown = ", ".join(self.outside_events[:3])
                more = len(self.outside_events) - 3
                self.problems.append(
                    f"{len(self.outside_events)} trial event(s) outside any trial (no start "
                    f"before them in log time): {shown}" + (f" and {more} more" if more > 0 else "")
                )
            read: dict[str, int] = {}
            for cid, channel in reader.channels.items():
                read[channel.topic] = read.get(channel.topic, 0) + counts.get(cid, 0)
            for cid, n in counts.items():
                if cid not in reader.channels and cid != _LABEL_CID:
                    read[f"<channel {cid}>"] = read.get(f"<channel {cid}>", 0) + n
            self._flag_empty_streams(read)
            for (topic, kind), n in sorted(self.unknown_kinds.items()):
                self.topic_flags.setdefault(topic, set()).add(
                    f"unknown_event_kind:{_flag_value(kind)}:{n}"
                )
            return LogResult(
                read=read,
                declared=reader.declared,
                flags=list(dict.fromkeys(reader.flags + self.flags)),
                topic_flags=self.topic_flags,
                damage=reader.damage,
                n_trials=self.writer.n_trials,
                metadata=reader.metadata,
                problems=list(self.writer.problems) + self.problems,
            )


def ingest_log(
    source: LogSource,
    topic_map: TopicMap,
    writer: PartWriter,
    rel_source: str,
    study: str | None = None,
) -> LogResult:
    """Ingest one log into ``writer`` (see the module docstring).

    Raises:
        IngestError: the log cannot be read, lacks a required stream, has a bound topic of
            the wrong or an unknown type, or the map names a field the type lacks.
    """
    windows = windows_for(source.path, rel_source)
    if windows is not None:
        # labelled by trials.csv: read sorted by log time, so its times count from the log's
        # first message and its events fall among the messages where they belong
        if sidecar_path(source.path).is_file():
            raise IngestError(
                f"{source.path}: labelled twice, by {sidecar_path(source.path).name} and by "
                f"{LABELS_FILE}: keep one"
            )
        return _LogIngest(
            source, topic_map, writer, rel_source, study, in_time_order=True, windows=windows
        ).run()
    try:
        return _LogIngest(source, topic_map, writer, rel_source, study).run()
    except _UnorderedError as unordered:
        # MCAP allows any storage order: segment the messages sorted by log time instead
        writer.reset()
        try:
            return _LogIngest(
                source, topic_map, writer, rel_source, study, in_time_order=True
            ).run()
        except _SortLimitError as exc:
            if unordered.missing is None:
                raise
            # the stream was missing when the first trial ended; whether it comes later
            # cannot be known without the sort: say both
            raise IngestError(f"{unordered.missing} (by the first trial's end; {exc})") from None


def _window_events(windows: list[TrialWindow], t0: int) -> deque[tuple[int, str, TrialWindow]]:
    """The start, intention-change and complete events of ``windows`` (times since the log's
    first message ``t0``), in log-time order (a start before an end at the same time)."""
    events: list[tuple[int, int, str, TrialWindow]] = []
    for w in windows:
        events.append((t0 + w.start_ns, 1, "start", w))
        if w.change_ns is not None:
            events.append((t0 + w.start_ns + w.change_ns, 2, "intention_change", w))
        events.append((t0 + w.end_ns, 0, "complete", w))
    events.sort(key=lambda e: (e[0], e[1]))
    return deque((t, kind, w) for t, _, kind, w in events)


class _UnorderedError(Exception):
    """Streaming segmentation met a message of a trial it already wrote, or a trial ended
    before any message of a required stream (``missing``: that error), as when trial events
    are stored ahead of the data."""

    def __init__(self, missing: IngestError | None = None) -> None:
        super().__init__(str(missing or "storage not in log-time order"))
        self.missing = missing


class _SortLimitError(IngestError):
    """The messages of a log not stored in log-time order exceed the memory to sort them."""


def _max_sort_bytes() -> int:
    raw = os.environ.get("PRESHAPE_MAX_SORT_BYTES", "")
    try:
        value = int(raw) if raw else MAX_SORT_BYTES
    except ValueError:
        raise IngestError(f"PRESHAPE_MAX_SORT_BYTES={raw!r}: expected a number of bytes") from None
    return value


def _in_time_order(reader: LogReader) -> Iterator[Batch]:
    """Every message of ``reader``, held in memory and given back sorted by log time (stable:
    equal times keep their storage order), in batches of :data:`CHUNK`.

    Raises:
        IngestError: the messages exceed :data:`MAX_SORT_BYTES` (``PRESHAPE_MAX_SORT_BYTES``).
    """
    limit = _max_sort_bytes()
    cids: list[np.ndarray] = []
    times: list[np.ndarray] = []
    raws = Raws()
    size = 0
    for c, t, d in reader.batches():
        size += int(d.lengths.sum()) if len(d) else 0
        if size > limit:
            raise _SortLimitError(
                f"{reader.path}: messages are not stored in log-time order and hold more than "
                f"{limit} bytes, too many to sort in memory; set PRESHAPE_MAX_SORT_BYTES to "
                "allow more"
            )
        cids.append(c)
        times.append(t)
        raws.extend(d)
    if not cids:
        return
    all_c, all_t = np.concatenate(cids), np.concatenate(times)
    order = np.argsort(all_t, kind="stable")
    for lo in range(0, len(order), CHUNK):
        idx = order[lo : lo + CHUNK]
        yield all_c[idx], all_t[idx], raws.take(idx)
