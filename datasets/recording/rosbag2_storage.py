"""rosbags' ROS 2 bag writer with bulk-writing storage plugins.

``rosbags.rosbag2.Writer`` owns the bag folder, the connections and ``metadata.yaml``; its
storage plugins write one message per call (about 50 k/s for mcap storage, 150 k/s for sqlite3
here). :class:`Rosbag2Writer` keeps rosbags' writer and replaces the plugins with two that also
accept a whole flush at once: sqlite3 through one ``executemany``, mcap through this package's
vectorised :class:`~datasets.recording.mcap_file.McapFile` (a rosbag2 mcap file is a ros2-profile
MCAP whose channels carry ``offered_qos_profiles`` and which ends with a ``rosbag2`` metadata
record holding the bag's metadata, as rosbags' own mcap storage writes it).
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING

import numpy as np
from rosbags.interfaces import ConnectionExtRosbag2, MessageDefinitionFormat
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.rosbag2.enums import CompressionMode
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer

from preshape.datasets.errors import DatasetError
from preshape.datasets.recording.mcap_file import McapFile

if TYPE_CHECKING:
    from pathlib import Path

    from numpy.typing import NDArray
    from rosbags.interfaces import Connection

__all__ = ["BulkMcapStorage", "BulkSqlite3Storage", "Rosbag2Writer"]


class BulkSqlite3Storage(Sqlite3Writer):
    """rosbags' sqlite3 storage plus :meth:`write_many` (one ``executemany``).

    The database is a temporary file until the bag is published (the writer renames it into
    place only after a clean close), so it is written without a rollback journal or fsyncs, and
    the timestamp index is built once at close instead of row by row.
    """

    def __init__(self, path: Path, compression: CompressionMode) -> None:
        super().__init__(path, compression)
        self.conn.execute("PRAGMA journal_mode = OFF")
        self.conn.execute("PRAGMA synchronous = OFF")
        self.conn.execute("DROP INDEX timestamp_idx")

    def close(self, version: int, metadata: str) -> None:
        """Build the timestamp index, then close as rosbags does."""
        self.conn.execute("CREATE INDEX timestamp_idx ON messages (timestamp ASC)")
        super().close(version, metadata)

    def write_many(
        self,
        connection_ids: list[int],
        timestamps: list[int],
        records: list[bytes] | NDArray[np.uint8],
        record_length: NDArray[np.int64],
    ) -> None:
        """Insert messages (connection id, log time, CDR bytes) in the given order."""
        del record_length
        if not isinstance(records, list):
            raise DatasetError("sqlite3 storage takes one bytes object per message")
        self.cursor.executemany(
            "INSERT INTO messages (topic_id, timestamp, data) VALUES(?, ?, ?)",
            zip(connection_ids, timestamps, records, strict=True),
        )


class BulkMcapStorage:
    """rosbag2 mcap storage written by :class:`McapFile`; channel id = connection id."""

    def __init__(self, path: Path, compression: CompressionMode) -> None:
        self.path = path / f"{path.name}.mcap"
        self._fh = self.path.open("xb")
        self._file = McapFile(
            self._fh,
            path=str(self.path),
            compression="zstd" if compression == CompressionMode.STORAGE else None,
        )
        self._schema_ids: dict[str, int] = {}

    def add_msgtype(self, connection: Connection) -> None:
        """Register the schema of a connection's type."""
        fmt = "ros2msg" if connection.msgdef.format == MessageDefinitionFormat.MSG else "ros2idl"
        self._schema_ids[connection.msgtype] = self._file.add_schema(
            connection.msgtype, fmt, connection.msgdef.data.encode("utf-8")
        )

    def add_connection(self, connection: Connection, offered_qos_profiles: str) -> None:
        """Register a channel for the connection (ids agree: both count from 1)."""
        if not isinstance(connection.ext, ConnectionExtRosbag2):
            raise DatasetError(f"{connection.topic}: not a ROS 2 connection ({connection.ext})")
        channel_id = self._file.add_channel(
            connection.topic,
            connection.ext.serialization_format,
            self._schema_ids[connection.msgtype],
            {"offered_qos_profiles": offered_qos_profiles},
        )
        if channel_id != connection.id:  # a check, not an assert: it must survive ``python -O``
            raise DatasetError(
                f"{connection.topic}: MCAP channel id {channel_id} differs from rosbags' "
                f"connection id {connection.id}; expected both to count from 1"
            )

    def write(self, connection: Connection, timestamp: int, data: bytes | memoryview) -> None:
        """One message (rosbags' protocol)."""
        raw = bytes(data)
        head = struct.pack("<BQHIQQ", 0x05, 22 + len(raw), connection.id, 0, timestamp, timestamp)
        record = head + raw
        self._file.write_messages(
            [record],
            np.array([len(record)]),
            np.array([connection.id]),
            np.array([timestamp], dtype=np.int64),
        )

    def write_many(
        self,
        connection_ids: list[int],
        timestamps: list[int],
        records: list[bytes] | NDArray[np.uint8],
        record_length: NDArray[np.int64],
    ) -> None:
        """Append complete MCAP Message records in the given order (a list, or one buffer)."""
        self._file.write_messages(
            records,
            record_length,
            np.asarray(connection_ids, dtype=np.int64),
            np.asarray(timestamps, dtype=np.int64),
        )

    def close(self, version: int, metadata: str) -> None:
        """The ``rosbag2`` metadata record, then the summary and footer."""
        del version
        self._file.add_metadata("rosbag2", {"serialized_metadata": metadata})
        self._file.finish()
        self._fh.close()

    def abort(self) -> None:
        """Close without a summary (the caller deletes the folder)."""
        self._fh.close()


class Rosbag2Writer(Bag2Writer):
    """rosbags' ROS 2 writer with the bulk storage plugins and :meth:`write_many`."""

    STORAGE_PLUGINS = {  # noqa: RUF012 (the base class declares it a class-level mapping)
        StoragePlugin.SQLITE3: BulkSqlite3Storage,
        StoragePlugin.MCAP: BulkMcapStorage,
    }

    def write_many(
        self,
        connections: list[Connection],
        keys: NDArray[np.int64],
        timestamps: NDArray[np.int64],
        records: list[bytes] | NDArray[np.uint8],
        record_length: NDArray[np.int64],
    ) -> None:
        """Write messages in order, keeping the counts and time range ``metadata.yaml`` declares.

        Args:
            connections: the bag's connections, indexed by ``keys``.
            keys: (m,) connection index of each message.
            timestamps: (m,) log times (ns).
            records: the stored bytes of each message (CDR for sqlite3, a list), or MCAP
                Message records for mcap storage (a list, or one buffer in order).
            record_length: (m,) byte length of each record.
        """
        if not len(keys):
            return
        storage = self.storage
        if not isinstance(storage, BulkSqlite3Storage | BulkMcapStorage):
            raise DatasetError(f"{self.path}: the bag is not open with a bulk storage plugin")
        uniq, counts = np.unique(keys, return_counts=True)
        for key, count in zip(uniq.tolist(), counts.tolist(), strict=True):
            self.counts[connections[key].id] += count
        self.min_timestamp = min(self.min_timestamp, int(timestamps.min()))
        self.max_timestamp = max(self.max_timestamp, int(timestamps.max()))
        ids = np.asarray([c.id for c in connections], dtype=np.int64)[keys].tolist()
        storage.write_many(ids, timestamps.tolist(), records, record_length)
