"""ROS 1 bags and ROS 2 bags (sqlite3 or MCAP storage), through rosbags' readers.

The ROS 1 reader takes the declared counts from the bag index; a bag without a readable index
(cut short) is scanned record by record instead and declares nothing. A ROS 2 bag folder gives
its counts in ``metadata.yaml``. A ROS 2 folder without ``metadata.yaml`` is *recovered*: each
storage file is opened directly (rosbags reads a bare ``.db3`` or ``.mcap``), and the counts
the storage itself holds stand in for the declared ones. rosbags picks the storage plugin by
suffix, so a SQLite storage file found by its magic bytes under another name is linked as
``.db3`` in a temporary folder first.
"""

from __future__ import annotations

import os
import sqlite3
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rosbags.interfaces import MessageDefinitionFormat
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag2 import Reader as Reader2

from preshape.ingest.errors import IngestError
from preshape.ingest.readers.base import Channel, LogReader, library_errors
from preshape.ingest.readers.rosbag1_scan import BagScan, ChunkBoundError, bounded_chunks
from preshape.ingest.typestores import normalize_type

if TYPE_CHECKING:
    from collections.abc import Iterator, Mapping, Sequence

    from rosbags.interfaces import Connection

__all__ = ["Ros1Reader", "Ros2Reader", "ros2_metadata"]

_DEF_ENCODING = {
    MessageDefinitionFormat.MSG: "msg",
    MessageDefinitionFormat.IDL: "ros2idl",
    MessageDefinitionFormat.NONE: "",
}


def _channel(cid: int, conn: Connection, encoding: str) -> Channel:
    return Channel(
        cid,
        conn.topic,
        normalize_type(conn.msgtype),
        encoding,
        conn.msgdef.data if conn.msgdef.format != MessageDefinitionFormat.NONE else "",
        _DEF_ENCODING[conn.msgdef.format],
    )


class _RosbagsReader(LogReader):
    """Shared iteration over one or more rosbags readers, in order."""

    _readers: list[Reader1 | Reader2]
    _ids: dict[int, int]
    _encoding: str = "cdr"

    def _register(self, readers: Sequence[Reader1 | Reader2]) -> None:
        self._readers = list(readers)
        self._ids = {}
        declared: dict[str, int] = {}
        for reader in self._readers:
            for conn in reader.connections:
                cid = len(self._ids) + 1
                self._ids[id(conn)] = cid
                self.channels[cid] = _channel(cid, conn, self._encoding)
                declared[conn.topic] = declared.get(conn.topic, 0) + conn.msgcount
        self._declared = declared

    def messages(self) -> Iterator[tuple[int, int, bytes]]:
        """Messages of every storage in order (ROS bags have no publish time).

        Raises:
            IngestError: a chunk over the limits or that does not decompress (named by its
                offset), or a message row without serialized bytes or an integer log time
                (named by its topic and type).
        """
        ids = self._ids
        for reader in self._readers:
            with library_errors(self.path, "cannot read messages"):
                try:
                    for conn, t, data in reader.messages():
                        _check_row(self.path, conn.topic, conn.msgtype, t, data)
                        yield ids[id(conn)], t, data
                except ChunkBoundError as exc:
                    raise IngestError(f"{self.path}: {exc}") from None


class Ros1Reader(_RosbagsReader):
    """A ROS 1 bag (v2.0); without a readable index (recording cut short) its records are
    scanned from the start instead (:mod:`ingest.readers.rosbag1_scan`) and nothing is
    declared."""

    _encoding = "ros1"
    _scan: BagScan | None = None

    def open(self) -> None:
        """Open the bag and its index, or fall back to scanning it."""
        assert self._stack is not None
        try:
            reader = Reader1(self.path)
            reader.open()
        except Exception as exc:
            self._open_scan(exc)
            return
        self._stack.callback(reader.close)
        try:
            fh = self._stack.enter_context(open(self.path, "rb"))  # noqa: SIM115
            reader.chunks = bounded_chunks(fh, self.path.stat().st_size, reader.chunks)
        except ChunkBoundError as exc:
            raise IngestError(f"{self.path}: {exc}") from None
        except OSError as exc:
            raise IngestError(f"{self.path}: cannot open ({exc})") from exc
        self._register([reader])

    def _open_scan(self, cause: Exception) -> None:
        assert self._stack is not None
        try:
            fh = self._stack.enter_context(open(self.path, "rb"))  # noqa: SIM115
            size = self.path.stat().st_size
        except OSError as exc:
            raise IngestError(f"{self.path}: cannot open ({exc})") from exc
        if fh.readline() != b"#ROSBAG V2.0\n":
            raise IngestError(
                f"{self.path}: not a ROS 1 bag v2.0 ({type(cause).__name__}: {cause})"
            )
        self.note_damage(
            f"bag index unreadable ({type(cause).__name__}: {cause}); records scanned instead",
            "unindexed",
        )

        def on_connection(cid: int, topic: str, msgtype: str, definition: str) -> None:
            self.channels[cid] = Channel(cid, topic, msgtype, "ros1", definition, "msg")

        self._scan = BagScan(fh, size, on_connection)

    def messages(self) -> Iterator[tuple[int, int, bytes]]:
        """Messages in file order (indexed), or as scanned."""
        if self._scan is None:
            yield from super().messages()
            return
        yield from self._scan.messages()
        for message, flag in self._scan.damage:
            self.note_damage(message, flag)


class Ros2Reader(_RosbagsReader):
    """A ROS 2 bag: a folder with ``metadata.yaml``, or storage files without it (recovered).

    Args:
        path: the bag folder.
        storage: the storage files to read directly when the folder has no ``metadata.yaml``
            (their order is the split order); empty for a regular bag.
        sqlite: which of ``storage`` are SQLite files (may need a ``.db3`` link).
    """

    def __init__(
        self, path: Path, storage: Sequence[Path] = (), sqlite: Sequence[bool] = ()
    ) -> None:
        super().__init__(path)
        self._storage = list(storage)
        self._sqlite = list(sqlite) or [False] * len(self._storage)

    def open(self) -> None:
        """Open the bag (or each storage file of a recovered one)."""
        assert self._stack is not None
        readers: list[Reader1 | Reader2] = []
        if not self._storage:
            ros2_metadata(self.path)  # its counts checked before rosbags takes them (issue 29)
            with library_errors(self.path, "not a readable ROS 2 bag folder"):
                reader = Reader2(self.path)
                try:
                    reader.open()
                except KeyError as exc:
                    # rosbags knows only ros2msg/ros2idl definition rows; newer rosbag2
                    # writes encoding 'unknown' when it had none: read the storage directly
                    # and decode with the built-in types, as for a bag without definitions
                    if self._open_direct(exc):
                        return
                    raise
                self._stack.callback(reader.close)
            readers.append(reader)
        else:
            self.flags.append("recovered")
            for file, is_sqlite in zip(self._storage, self._sqlite, strict=True):
                target = file
                if is_sqlite and file.suffix != ".db3":
                    tmp = self._stack.enter_context(tempfile.TemporaryDirectory())
                    target = Path(tmp) / f"{file.stem}.db3"
                    os.symlink(file.resolve(), target)
                with library_errors(file, "not a readable ROS 2 storage file"):
                    reader = Reader2(target)
                    reader.open()
                    self._stack.callback(reader.close)
                readers.append(reader)
        self._register(readers)

    _direct: list[Path] | None = None

    def _open_direct(self, cause: KeyError) -> bool:
        """Read the SQLite storage of a bag whose definition rows rosbags refuses; False when
        the bag is not SQLite (the cause is then reported)."""
        files, declared, _ = ros2_metadata(self.path)
        if not files or not all(f.suffix == ".db3" and f.is_file() for f in files):
            return False
        topics: dict[str, int] = {}
        for file in files:
            with library_errors(file, "not a readable ROS 2 storage file"):
                con = sqlite3.connect(f"file:{file}?mode=ro", uri=True)
                try:
                    rows = con.execute("SELECT name, type, serialization_format FROM topics")
                    for name, msgtype, fmt in rows.fetchall():
                        if name not in topics:
                            cid = topics[name] = len(topics) + 1
                            encoding = "cdr" if str(fmt) == "cdr" else str(fmt)
                            self.channels[cid] = Channel(
                                cid, str(name), normalize_type(str(msgtype)), encoding
                            )
                finally:
                    con.close()
        self._direct = list(files)
        self._declared = declared
        self.flags.append("definitions_unknown")
        self.metadata["rosbags"] = {"direct_read": f"definition rows refused ({cause})"}
        return True

    def messages(self) -> Iterator[tuple[int, int, bytes]]:
        """Messages of every storage in order (read directly when rosbags could not)."""
        if self._direct is None:
            yield from super().messages()
            return
        cid_of = {c.topic: c.id for c in self.channels.values()}
        for file in self._direct:
            with library_errors(file, "cannot read messages"):
                con = sqlite3.connect(f"file:{file}?mode=ro", uri=True)
                try:
                    ids = {int(i): str(n) for i, n in con.execute("SELECT id, name FROM topics")}
                    rows = con.execute(
                        "SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id"
                    )
                    for topic_id, t, data in rows:
                        channel = self.channels[cid_of[ids[int(topic_id)]]]
                        _check_row(file, channel.topic, channel.msgtype, t, data)
                        yield channel.id, t, bytes(data)
                finally:
                    con.close()


def _check_row(path: Path, topic: str, msgtype: str, t: object, data: object) -> None:
    """A storage row must hold an integer log time and the message's serialized bytes (a
    SQLite column may hold NULL, a number or text whatever its declared type).

    Raises:
        IngestError: naming the file, the topic, the type and what the row holds instead.
    """
    where = f"{path}, topic {topic}"
    if not isinstance(t, int) or isinstance(t, bool):
        raise IngestError(
            f"{where}: a message of {msgtype or 'unknown type'} has log time {t!r} "
            "(expected an integer of nanoseconds)"
        )
    if not isinstance(data, bytes | bytearray | memoryview):
        held = "no data (NULL)" if data is None else f"a {type(data).__name__} ({data!r:.40})"
        raise IngestError(
            f"{where}: the message at log time {t} ({msgtype or 'unknown type'}) holds {held} "
            "instead of its serialized bytes"
        )


def _message_count(path: Path, topic: str, value: object) -> int:
    """One ``topics_with_message_count`` entry's ``message_count``, a count ingest can hold.

    Raises:
        IngestError: naming the file, the topic and the field, when it is not a whole number
            from 0 to 2**63 - 1 (the tables hold counts as int64).
    """
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < 2**63:
        return value
    raise IngestError(
        f"{path}: topic {topic}: message_count {value!r:.40} is not a message count "
        "(expected a whole number from 0 to 2**63 - 1)"
    )


_INFO = "rosbag2_bagfile_information"
#: (field, expected type(s), words, required) of ``rosbag2_bagfile_information`` that this
#: reader or rosbags' reads (a whole number is never a bool)
_INFO_FIELDS: tuple[tuple[str, tuple[type, ...], str, bool], ...] = (
    ("version", (int,), "a whole number", False),
    ("storage_identifier", (str,), "a string (sqlite3 or mcap)", False),
    ("relative_file_paths", (list,), "a list of file names", True),
    ("topics_with_message_count", (list,), "a list of {topic_metadata, message_count}", True),
    ("compression_mode", (str, type(None)), "a string (none, file or message)", False),
    ("compression_format", (str, type(None)), "a string (zstd)", False),
    ("duration", (dict,), "a mapping {nanoseconds: ...}", False),
    ("starting_time", (dict,), "a mapping {nanoseconds_since_epoch: ...}", False),
    ("message_count", (int,), "a whole number", False),
    ("files", (list,), "a list", False),
)
#: (field, expected type(s), words, required) of each ``topic_metadata``
_TOPIC_FIELDS: tuple[tuple[str, tuple[type, ...], str, bool], ...] = (
    ("name", (str,), "a topic name (a string)", True),
    ("type", (str,), "a message type name (a string)", False),
    ("serialization_format", (str,), "a string (cdr)", False),
    ("offered_qos_profiles", (str, list), "a string or a list", False),
    ("type_description_hash", (str,), "a string", False),
)


def _schema_error(path: Path, where: str, value: object, expected: str) -> IngestError:
    found = "missing" if value is _MISSING else f"{type(value).__name__} {value!r:.40}"
    return IngestError(f"{path}: {where} is {found}, expected {expected}")


_MISSING = object()


def _check_fields(
    path: Path,
    record: Mapping[str, Any],
    where: str,
    fields: tuple[tuple[str, tuple[type, ...], str, bool], ...],
) -> None:
    for name, types, words, required in fields:
        value = record.get(name, _MISSING)
        if value is _MISSING and not required:
            continue
        if value is _MISSING or isinstance(value, bool) or not isinstance(value, types):
            raise _schema_error(path, f"{where}.{name}", value, words)


def _check_metadata(path: Path, doc: object) -> dict[str, Any]:
    """The ``rosbag2_bagfile_information`` mapping of a parsed ``metadata.yaml``, each field
    this reader and rosbags read checked for its type (a count given as a list, a list given
    as a number) so a malformed file is refused naming the field and what was expected, not
    with a ``TypeError`` from deep inside a reader.

    Raises:
        IngestError: naming the file, the field (dotted, with list indices) and its type.
    """
    if not isinstance(doc, dict) or not isinstance(doc.get(_INFO, _MISSING), dict):
        value = doc.get(_INFO, _MISSING) if isinstance(doc, dict) else doc
        raise _schema_error(path, _INFO, value, "a mapping (the bag's information)")
    info: dict[str, Any] = doc[_INFO]
    _check_fields(path, info, _INFO, _INFO_FIELDS)
    for key in ("duration", "starting_time"):
        sub = info.get(key)
        inner = "nanoseconds" if key == "duration" else "nanoseconds_since_epoch"
        if isinstance(sub, dict) and inner in sub:
            value = sub[inner]
            if isinstance(value, bool) or not isinstance(value, int):
                raise _schema_error(path, f"{_INFO}.{key}.{inner}", value, "a whole number")
    names = info["relative_file_paths"]
    assert isinstance(names, list)
    for i, name in enumerate(names):
        if not isinstance(name, str):
            raise _schema_error(path, f"{_INFO}.relative_file_paths[{i}]", name, "a file name")
    topics = info["topics_with_message_count"]
    assert isinstance(topics, list)
    for i, entry in enumerate(topics):
        where = f"{_INFO}.topics_with_message_count[{i}]"
        if not isinstance(entry, dict):
            raise _schema_error(path, where, entry, "a mapping {topic_metadata, message_count}")
        meta = entry.get("topic_metadata", _MISSING)
        if not isinstance(meta, dict):
            raise _schema_error(path, f"{where}.topic_metadata", meta, "a mapping {name, type}")
        _check_fields(path, meta, f"{where}.topic_metadata", _TOPIC_FIELDS)
        if "message_count" not in entry:
            raise _schema_error(path, f"{where}.message_count", _MISSING, "a message count")
    return info


def ros2_metadata(folder: Path) -> tuple[list[Path], dict[str, int], str]:
    """Storage files (in split order), declared counts per topic and compression mode of a
    ROS 2 bag folder, from its ``metadata.yaml``.

    Raises:
        IngestError: the file is not valid YAML, lacks the keys every rosbag2 version has,
            or a field has another type than rosbag2 writes (:func:`_check_metadata`).
    """
    from ruamel.yaml import YAML

    path = folder / "metadata.yaml"
    with library_errors(path, "not a rosbag2 metadata.yaml"):
        doc = YAML(typ="safe").load(path.read_text(encoding="utf-8"))
    info = _check_metadata(path, doc)
    with library_errors(path, "not a rosbag2 metadata.yaml"):
        files = [folder / Path(str(p)).name for p in info["relative_file_paths"]]
        declared: dict[str, int] = {}
        counts = [
            (str(entry["topic_metadata"]["name"]), entry["message_count"])
            for entry in info["topics_with_message_count"]
        ]
        mode = str(info.get("compression_mode", "") or "").lower()
    for topic, count in counts:
        total = declared.get(topic, 0) + _message_count(path, topic, count)
        declared[topic] = _message_count(path, topic, total)
    return files, declared, "" if mode == "none" else mode
