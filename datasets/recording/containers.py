"""Container back ends of :class:`datasets.recording.LogWriter`: MCAP, ROS 1 bag, ROS 2 bags.

Every back end receives the buffered batches of serialised messages with one permutation that
puts them in log-time order (stable), and writes them in that order. MCAP uses this package's
vectorised container writer (:class:`~datasets.recording.mcap_file.McapFile`): its records are
built per batch as numpy structured rows and put in order by one compiled copy into a single
buffer that the chunks are slices of. ROS 1 bags use rosbags' ``rosbag1.Writer`` (one ``write``
per message, about 300 k messages/s of CPU on serialised bytes; bags are not the pipeline's
default format), ROS 2 bags rosbags' ``rosbag2.Writer`` with bulk storage plugins
(:mod:`datasets.recording.rosbag2_storage`).
"""

from __future__ import annotations

import json
import sqlite3
import struct
from dataclasses import dataclass
from io import StringIO
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
from rosbags.rosbag1 import Writer as Rosbag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from ruamel.yaml import YAML

from preshape.datasets.errors import DatasetError
from preshape.datasets.recording import msgs
from preshape.datasets.recording.mcap_file import McapFile
from preshape.datasets.recording.mcap_file import message_record_dtype as mcap_record_dtype
from preshape.datasets.recording.rosbag2_storage import Rosbag2Writer
from preshape.jit import gather_bytes

if TYPE_CHECKING:
    from numpy.typing import NDArray

__all__ = [
    "METADATA_TOPIC",
    "Backend",
    "Bag1Backend",
    "Bag2Backend",
    "Batch",
    "McapBackend",
]

#: Topic carrying the metadata records where the container has no metadata of its own (ROS 1
#: bags, pre-Iron ROS 2 bags): std_msgs/String, JSON ``{"name": ..., "metadata": {...}}``.
METADATA_TOPIC = "/preshape/metadata"


@dataclass
class Batch:
    """Serialised messages of one topic from one ``write_*`` call.

    Attributes:
        key: index of the topic in the writer's registration order.
        t_ns: (n,) log times (ns).
        sequence: first per-topic sequence number of the batch.
        rows: (n, length) uint8, one fixed-length message per row; or None.
        blobs: variable-length messages (when ``rows`` is None).
    """

    key: int
    t_ns: NDArray[np.int64]
    sequence: int
    rows: NDArray[np.uint8] | None = None
    blobs: list[bytes] | None = None

    def __len__(self) -> int:
        return len(self.t_ns)

    def messages(self) -> list[bytes]:
        """The messages as bytes objects (slow path of the bag back ends)."""
        if self.rows is None:
            assert self.blobs is not None
            return self.blobs
        if self.rows.shape[1] == 0:
            return [b""] * len(self.t_ns)
        return self.rows.view(f"V{self.rows.shape[1]}").ravel().tolist()


class Backend(Protocol):
    """What a container back end does for the writer."""

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Register a topic (called in key order)."""

    def write(self, batches: list[Batch], order: NDArray[np.int64]) -> None:
        """Write the concatenated messages of ``batches`` in the order ``order``."""

    def finish(
        self, metadata: dict[str, dict[str, str]], attachments: dict[str, bytes], t0_ns: int
    ) -> None:
        """Write metadata and attachments and close the container."""

    def abort(self) -> None:
        """Close without finishing (the writer deletes the temporary output)."""


def metadata_message(name: str, data: dict[str, str]) -> str:
    """The JSON text of one metadata record on :data:`METADATA_TOPIC`."""
    return json.dumps({"name": name, "metadata": data}, sort_keys=True, ensure_ascii=False)


def _concat(batches: list[Batch]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Concatenated log times and batch keys, in batch order."""
    t_all = np.concatenate([b.t_ns for b in batches])
    keys = np.concatenate([np.full(len(b), b.key, dtype=np.int64) for b in batches])
    return t_all, keys


def mcap_records(
    batches: list[Batch], order: NDArray[np.int64], channel_ids: list[int]
) -> tuple[NDArray[np.uint8], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """MCAP Message records of ``batches`` in output order, with lengths, channels, times.

    The records are one byte array, back to back in output order: each batch's records are
    built as numpy structured rows in one source array, then put in order by a compiled copy
    per record (one Python ``bytes`` per message, then a list reorder and a join, cost a
    second per 4 M messages). ``channel_ids[key]`` is the MCAP channel of a batch key;
    publish time = log time.
    """
    lengths: list[NDArray[np.int64]] = []
    blobs: list[bytes | None] = []
    for batch in batches:
        if batch.rows is not None:
            itemsize = mcap_record_dtype(batch.rows.shape[1]).itemsize
            lengths.append(np.full(len(batch), itemsize, dtype=np.int64))
            blobs.append(None)
        else:
            assert batch.blobs is not None
            seq = (batch.sequence + np.arange(len(batch), dtype=np.int64)) % 2**32
            cid = channel_ids[batch.key]
            blobs.append(
                b"".join(
                    struct.pack("<BQHIQQ", 0x05, 22 + len(data), cid, s, t, t) + data
                    for data, s, t in zip(
                        batch.blobs, seq.tolist(), batch.t_ns.tolist(), strict=True
                    )
                )
            )
            lengths.append(np.array([31 + len(d) for d in batch.blobs], dtype=np.int64))
    length = np.concatenate(lengths)
    src = np.empty(int(length.sum()), dtype=np.uint8)
    pos = 0
    for batch, blob in zip(batches, blobs, strict=True):
        n = len(batch)
        if blob is not None:
            src[pos : pos + len(blob)] = np.frombuffer(blob, dtype=np.uint8)
            pos += len(blob)
            continue
        assert batch.rows is not None
        data_len = batch.rows.shape[1]
        dtype = mcap_record_dtype(data_len)
        rec = np.ndarray(n, dtype=dtype, buffer=src, offset=pos)
        rec["opcode"] = 0x05
        rec["length"] = 2 + 4 + 8 + 8 + data_len
        rec["channel_id"] = channel_ids[batch.key]
        rec["sequence"] = (batch.sequence + np.arange(n, dtype=np.int64)) % 2**32
        rec["log_time"] = batch.t_ns
        rec["publish_time"] = batch.t_ns
        rec["data"] = batch.rows
        batch.rows = None  # the flush owns the batches: free each one once copied
        pos += n * dtype.itemsize
    starts = np.cumsum(length) - length
    records = np.empty_like(src)
    gather_bytes(src, starts[order], length[order], records, 0)
    del src
    t_all, keys = _concat(batches)
    channel_of_key = np.asarray(channel_ids, dtype=np.int64)
    return records, length[order], channel_of_key[keys[order]], t_all[order]


class McapBackend:
    """ros2-profile MCAP with CDR messages and ``ros2msg`` schemas."""

    def __init__(
        self, path: Path, *, compression: str | None, chunk_size: int, summary: bool = True
    ) -> None:
        self._path = path
        self._summary = summary
        self._fh = path.open("xb")
        self._file = McapFile(
            self._fh, path=str(path), compression=compression, chunk_size=chunk_size
        )
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: list[int] = []

    def add_topic(self, topic: str, msgtype: str) -> None:
        if msgtype not in self._schema_ids:
            text, _ = msgs.ros2_definition(msgtype)
            self._schema_ids[msgtype] = self._file.add_schema(
                msgtype, "ros2msg", text.encode("utf-8")
            )
        schema_id = self._schema_ids[msgtype]
        self._channel_ids.append(self._file.add_channel(topic, "cdr", schema_id, {}))

    def write(self, batches: list[Batch], order: NDArray[np.int64]) -> None:
        self._file.write_messages(*mcap_records(batches, order, self._channel_ids))

    def finish(
        self, metadata: dict[str, dict[str, str]], attachments: dict[str, bytes], t0_ns: int
    ) -> None:
        for name, fields in metadata.items():
            self._file.add_metadata(name, fields)
        for name, data in attachments.items():
            media = "application/json" if name.endswith(".json") else "application/octet-stream"
            self._file.add_attachment(name, media, data, t0_ns)
        self._file.finish(summary=self._summary)
        self._fh.close()

    def abort(self) -> None:
        self._fh.close()


class Bag1Backend:
    """ROS 1 bag v2.0 through rosbags' ``rosbag1.Writer``.

    Each connection carries the full ROS 1 text and md5 of its type from the project's Noetic
    typestore (:func:`datasets.recording.msgs.ros1_definition`, which registers the
    ``preshape_msgs`` types), so tools without the project's ``.msg`` files decode the custom
    types. Chunks are uncompressed, bz2 or lz4 (rosbags' choices), closed after the message
    that takes them past ``chunk_size`` bytes.
    """

    def __init__(self, path: Path, *, compression: str | None, chunk_size: int) -> None:
        if compression not in (None, "bz2", "lz4"):
            raise DatasetError(
                f"{path}: ROS 1 bags compress with 'bz2' or 'lz4', not {compression!r}"
            )
        self._writer = Rosbag1Writer(path)
        if compression is not None:
            self._writer.set_compression(Rosbag1Writer.CompressionFormat[compression.upper()])
        self._writer.chunk_threshold = int(chunk_size)
        self._writer.open()
        self._connections: list = []

    def add_topic(self, topic: str, msgtype: str) -> None:
        text, md5 = msgs.ros1_definition(msgtype)
        self._connections.append(
            self._writer.add_connection(topic, msgtype, msgdef=text, md5sum=md5)
        )

    def write(self, batches: list[Batch], order: NDArray[np.int64]) -> None:
        t_all, keys = _concat(batches)
        data: list[bytes] = []
        for batch in batches:
            data.extend(batch.messages())
            batch.rows = batch.blobs = None  # the flush owns the batches: free each one
        write, connections = self._writer.write, self._connections
        for i, key, t in zip(
            order.tolist(), keys[order].tolist(), t_all[order].tolist(), strict=True
        ):
            write(connections[key], t, data[i])

    def finish(
        self, metadata: dict[str, dict[str, str]], attachments: dict[str, bytes], t0_ns: int
    ) -> None:
        del metadata, attachments, t0_ns  # written as METADATA_TOPIC messages by the writer
        self._writer.close()

    def abort(self) -> None:
        if self._writer.bio is not None:
            self._writer.bio.close()


class Bag2Backend:
    """ROS 2 bag (rosbag2 format 9) via rosbags' writer with bulk storage plugins.

    With ``embed_definitions=False`` (sqlite3 only) the bag is rewritten after closing into the
    layout of ROS 2 Humble and earlier: database schema 3 without ``message_definitions`` and
    type hashes, ``metadata.yaml`` version 5 without ``custom_data``. Such bags carry no type
    definitions, which is what readers must cope with for pre-Iron recordings.
    """

    def __init__(
        self,
        path: Path,
        *,
        storage: str,
        compression: str | None,
        embed_definitions: bool,
    ) -> None:
        plugin = StoragePlugin.SQLITE3 if storage == "sqlite3" else StoragePlugin.MCAP
        self._path = path
        self._embed = embed_definitions
        self._mcap = storage == "mcap"
        self._writer = Rosbag2Writer(path, version=9, storage_plugin=plugin)
        if compression not in (None, "zstd"):
            raise DatasetError(f"{path}: ROS 2 bags compress with 'zstd' only, not {compression!r}")
        if compression == "zstd":
            mode = CompressionMode.FILE if storage == "sqlite3" else CompressionMode.STORAGE
            self._writer.set_compression(mode, CompressionFormat.ZSTD)
        self._writer.open()
        self._connections: list = []

    def add_topic(self, topic: str, msgtype: str) -> None:
        text, rihs01 = msgs.ros2_definition(msgtype)
        self._connections.append(
            self._writer.add_connection(topic, msgtype, msgdef=text, rihs01=rihs01)
        )

    def write(self, batches: list[Batch], order: NDArray[np.int64]) -> None:
        t_all, keys = _concat(batches)
        records: list[bytes] | NDArray[np.uint8]
        if self._mcap:
            channel_ids = [c.id for c in self._connections]
            records, lengths, _, _ = mcap_records(batches, order, channel_ids)
        else:
            data: list[bytes] = []
            for batch in batches:
                data.extend(batch.messages())
            records = [data[i] for i in order.tolist()]
            lengths = np.zeros(len(records), dtype=np.int64)
        self._writer.write_many(self._connections, keys[order], t_all[order], records, lengths)

    def finish(
        self, metadata: dict[str, dict[str, str]], attachments: dict[str, bytes], t0_ns: int
    ) -> None:
        del attachments, t0_ns  # no attachments in rosbag2; the synth sidecar hmm.json covers it
        if self._embed:
            for name, data in metadata.items():
                self._writer.set_custom_data(name, json.dumps(data, sort_keys=True))
        self._writer.close()
        if not self._embed:
            self._strip_definitions()

    def _strip_definitions(self) -> None:
        yaml = YAML(typ="safe")
        yaml.default_flow_style = False
        meta_path = self._path / "metadata.yaml"
        meta = yaml.load(meta_path.read_text(encoding="utf-8"))
        info = meta["rosbag2_bagfile_information"]
        info["version"] = 5
        for key in ("custom_data", "ros_distro"):
            info.pop(key, None)
        for entry in info["topics_with_message_count"]:
            entry["topic_metadata"].pop("type_description_hash", None)
        stream = StringIO()
        yaml.dump(meta, stream)
        meta_path.write_text(stream.getvalue(), encoding="utf-8")
        stream = StringIO()
        yaml.dump(info, stream)
        (db,) = [self._path / f for f in info["relative_file_paths"]]
        conn = sqlite3.connect(db)
        try:
            conn.executescript(
                "DROP TABLE message_definitions;"
                "ALTER TABLE topics DROP COLUMN type_description_hash;"
                "UPDATE schema SET schema_version = 3, ros_distro = 'humble';"
            )
            conn.execute(
                "UPDATE metadata SET metadata_version = 5, metadata = ?", (stream.getvalue(),)
            )
            conn.commit()
            conn.execute("VACUUM")
        finally:
            conn.close()

    def abort(self) -> None:
        self._writer.abort()
