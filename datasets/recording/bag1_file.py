"""A vectorised ROS 1 bag v2.0 writer, byte-identical to ``rosbags.rosbag1.Writer``.

rosbags' writer builds a header dictionary and packs it for every message and every index
entry (about 80 k messages/s here). This writer produces exactly the same file (same record
layout, field order, chunking rule, index order, compression settings; the tests compare the
bytes) but builds the message records of a whole flush as numpy structured rows and the index
entries as numpy arrays.

Layout (ROS bag format 2.0): ``#ROSBAG V2.0\\n``, a bag header record padded to 4096 bytes
(rewritten on close with the index position and counts), chunk records (connection records and
message records, optionally bz2/lz4-compressed) each followed by one index-data record per
connection, then the connection records and one chunk-info record per chunk.
"""

from __future__ import annotations

import bz2
import struct
from typing import TYPE_CHECKING

import lz4.frame
import numpy as np

from preshape.datasets.errors import DatasetError

if TYPE_CHECKING:
    from collections.abc import Callable
    from pathlib import Path

    from numpy.typing import NDArray

__all__ = ["Bag1File", "message_record_dtype"]

_MAGIC = b"#ROSBAG V2.0\n"
_OP_MSGDATA, _OP_BAGHEADER, _OP_IDXDATA, _OP_CHUNK, _OP_CHUNK_INFO, _OP_CONNECTION = (
    2,
    3,
    4,
    5,
    6,
    7,
)
_MAXSIZE = 2**63 - 1
_NS = 1_000_000_000
_INDEX_ENTRY = np.dtype([("sec", "<u4"), ("nsec", "<u4"), ("offset", "<u4")])


def _u32(value: int) -> bytes:
    return struct.pack("<L", value)


def _time(value: int) -> bytes:
    return struct.pack("<LL", value // _NS, value % _NS)


def _header(fields: list[tuple[str, bytes]], op: int | None = None) -> bytes:
    """A record header: u32 size, then ``u32 len + name=value`` per field (``op`` first)."""
    data = b""
    if op is not None:
        keqv = b"op=" + struct.pack("<B", op)
        data += _u32(len(keqv)) + keqv
    for name, value in fields:
        keqv = name.encode() + b"=" + value
        data += _u32(len(keqv)) + keqv
    return _u32(len(data)) + data


def message_record_dtype(data_len: int) -> np.dtype:
    """Packed dtype of one message-data record (header op, conn, time; then the data)."""
    return np.dtype(
        [
            ("header_len", "<u4"),
            ("op_len", "<u4"),
            ("op", "S4"),
            ("conn_len", "<u4"),
            ("conn_key", "S5"),
            ("conn", "<u4"),
            ("time_len", "<u4"),
            ("time_key", "S5"),
            ("sec", "<u4"),
            ("nsec", "<u4"),
            ("data_len", "<u4"),
            ("data", "u1", (data_len,)),
        ]
    )


class Bag1File:
    """Write a ROS 1 bag from records built in bulk; see the module docstring."""

    def __init__(
        self, path: Path, *, compression: str | None = None, chunk_threshold: int = 1 << 20
    ) -> None:
        if compression not in (None, "bz2", "lz4"):
            raise DatasetError(
                f"{path}: ROS 1 bags compress with 'bz2' or 'lz4', not {compression!r}"
            )
        self._compression = compression or "none"
        self._compress: Callable[[bytes], bytes]
        if compression == "bz2":
            self._compress = lambda data: bz2.compress(data, 9)
        elif compression == "lz4":
            self._compress = lambda data: lz4.frame.compress(data, 0)
        else:
            self._compress = bytes
        self._threshold = int(chunk_threshold)
        self._fh = path.open("xb")
        self._connections: list[bytes] = []
        self._chunk = bytearray()
        self._chunk_index: list[tuple[NDArray, NDArray, NDArray]] = []  # (cid, time, offset)
        self._chunk_infos: list[tuple[int, int, int, list[tuple[int, int]]]] = []
        self._fh.write(_MAGIC)
        self._write_bag_header(0, 0, 0)

    def _write_bag_header(self, index_pos: int, conn_count: int, chunk_count: int) -> None:
        header = _header(
            [
                ("index_pos", struct.pack("<Q", index_pos)),
                ("conn_count", _u32(conn_count)),
                ("chunk_count", _u32(chunk_count)),
            ],
            _OP_BAGHEADER,
        )
        pad = 4096 - 4 - len(header)
        self._fh.write(header + _u32(pad) + b" " * pad)

    def add_connection(self, topic: str, msgtype_ros1: str, msgdef: str, md5sum: str) -> int:
        """Register a connection (written into the current chunk, as rosbags does)."""
        cid = len(self._connections)
        record = _header([("conn", _u32(cid)), ("topic", topic.encode())], _OP_CONNECTION)
        record += _header(
            [
                ("topic", topic.encode()),
                ("type", msgtype_ros1.encode()),
                ("md5sum", md5sum.encode()),
                ("message_definition", msgdef.encode()),
            ]
        )
        self._connections.append(record)
        self._chunk += record
        return cid

    def write_messages(
        self,
        records: list[bytes],
        record_length: NDArray[np.int64],
        conn: NDArray[np.int64],
        log_time: NDArray[np.int64],
    ) -> None:
        """Append complete message-data records in their final (log-time) order.

        A chunk closes after the first message that takes it past the threshold (rosbags'
        rule), so chunk boundaries match rosbags' for the same messages.
        """
        m = len(records)
        end_csum = np.cumsum(record_length)
        start_csum = end_csum - record_length
        first = 0
        while first < m:
            base = len(self._chunk)
            # first message whose end takes the chunk past the threshold closes it
            limit = self._threshold - base + int(start_csum[first])
            over = max(int(np.searchsorted(end_csum, limit, side="right")), first)
            last = min(over + 1, m)
            offsets = base + start_csum[first:last] - start_csum[first]
            self._chunk += b"".join(records[first:last])
            self._chunk_index.append((conn[first:last], log_time[first:last], offsets))
            if over < m:
                self._close_chunk()
            first = last

    def _close_chunk(self) -> None:
        size = len(self._chunk)
        if size == 0:
            return
        none = np.empty(0, dtype=np.int64)
        cids = np.concatenate([x[0] for x in self._chunk_index]) if self._chunk_index else none
        times = np.concatenate([x[1] for x in self._chunk_index]) if self._chunk_index else none
        offs = np.concatenate([x[2] for x in self._chunk_index]) if self._chunk_index else none
        pos = self._fh.tell()
        data = self._compress(bytes(self._chunk))
        self._fh.write(
            _header([("compression", self._compression.encode()), ("size", _u32(size))], _OP_CHUNK)
        )
        self._fh.write(_u32(len(data)) + data)
        per_conn: list[tuple[int, int]] = []
        if len(cids):
            # rosbags keeps the connections of a chunk in order of first appearance
            uniq, first_at = np.unique(cids, return_index=True)
            for cid in uniq[np.argsort(first_at)].tolist():
                mask = cids == cid
                entries = np.empty(int(mask.sum()), dtype=_INDEX_ENTRY)
                t = times[mask]
                entries["sec"], entries["nsec"] = np.divmod(t, _NS)
                entries["offset"] = offs[mask]
                header = _header(
                    [("ver", _u32(1)), ("conn", _u32(cid)), ("count", _u32(len(entries)))],
                    _OP_IDXDATA,
                )
                self._fh.write(header + _u32(len(entries) * 12) + entries.tobytes())
                per_conn.append((cid, len(entries)))
            start, end = int(np.min(times)), int(np.max(times))
        else:
            start, end = 0, 0
        self._chunk_infos.append((pos, start, end, per_conn))
        self._chunk = bytearray()
        self._chunk_index = []

    def close(self) -> None:
        """Close the last chunk, write the connection and chunk-info index, fix the header."""
        self._close_chunk()
        index_pos = self._fh.tell()
        for record in self._connections:
            self._fh.write(record)
        for pos, start, end, per_conn in self._chunk_infos:
            header = _header(
                [
                    ("ver", _u32(1)),
                    ("chunk_pos", struct.pack("<Q", pos)),
                    ("start_time", _time(start)),
                    ("end_time", _time(end)),
                    ("count", _u32(len(per_conn))),
                ],
                _OP_CHUNK_INFO,
            )
            body = b"".join(_u32(cid) + _u32(n) for cid, n in per_conn)
            self._fh.write(header + _u32(len(body)) + body)
        self._fh.seek(len(_MAGIC))
        self._write_bag_header(index_pos, len(self._connections), len(self._chunk_infos))
        self._fh.close()

    def abort(self) -> None:
        """Close the file without an index (the caller deletes it)."""
        self._fh.close()
