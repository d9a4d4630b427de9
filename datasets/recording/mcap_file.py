"""A vectorised MCAP container writer (ros2 profile), for millions of small messages.

``mcap.writer.Writer.add_message`` builds a record object and packs it field by field for every
message: about 250 k messages/s on this machine (measured in ``bench/bench_write.py``), i.e.
~40 s for the paper study's ~10 M messages before any serialisation. Here the message records of
a whole flush are built as numpy structured rows (opcode, length, channel, sequence, log time,
publish time, data) and put in log-time order by a compiled copy per record into one buffer
whose slices are the chunks (``containers.mcap_records``; one bytes object per record and a
join per chunk cost a second per 4 M messages); message index records are numpy arrays too.
The small records (header, schemas, channels, chunk, chunk index, metadata, attachments,
statistics, summary offsets, footer) are written with the ``mcap`` package's own record
classes, so their layout is the library's.

The output is deterministic: the header's library string is fixed (no version, no clock),
attachments carry ``create_time = 0``, and every time in the file is a message time.
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from typing import TYPE_CHECKING, BinaryIO

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from preshape.datasets.errors import DatasetError

if TYPE_CHECKING:
    from collections.abc import Callable

    from numpy.typing import NDArray

__all__ = ["LIBRARY", "MAGIC", "McapFile", "message_record_dtype"]

MAGIC = b"\x89MCAP0\r\n"
#: The header's library field: fixed, so equal content gives equal bytes.
LIBRARY = "preshape.recording"

_MESSAGE_HEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, record length, channel, sequence, log, publish
_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])


def message_record_dtype(data_len: int) -> np.dtype:
    """Packed dtype of one MCAP Message record whose data is ``data_len`` bytes."""
    return np.dtype(
        [
            ("opcode", "u1"),
            ("length", "<u8"),
            ("channel_id", "<u2"),
            ("sequence", "<u4"),
            ("log_time", "<u8"),
            ("publish_time", "<u8"),
            ("data", "u1", (data_len,)),
        ]
    )


def _compressor(
    compression: str | None, path: str
) -> tuple[str, Callable[[bytes | memoryview], bytes]]:
    if compression in (None, ""):
        return "", bytes
    if compression == "zstd":
        import zstandard

        cctx = zstandard.ZstdCompressor(level=1)  # ~ratio of level 3, faster
        return "zstd", cctx.compress
    if compression == "lz4":
        import lz4.frame

        return "lz4", lz4.frame.compress
    raise DatasetError(f"{path}: compression must be 'zstd', 'lz4' or None, got {compression!r}")


class McapFile:
    """Write an MCAP file from batches of pre-serialised messages.

    Usage: :meth:`add_schema` / :meth:`add_channel`, then any number of :meth:`write_messages`
    calls (each writes its messages in the order given, in chunks), :meth:`add_metadata`,
    :meth:`add_attachment`, and :meth:`finish`.
    """

    def __init__(
        self,
        stream: BinaryIO,
        *,
        path: str,
        profile: str = "ros2",
        compression: str | None = "zstd",
        chunk_size: int = 1 << 20,
    ) -> None:
        if chunk_size <= 0:
            raise DatasetError(f"{path}: chunk_size must be positive, got {chunk_size}")
        self._stream = stream
        self._path = path
        self._compression, self._compress = _compressor(compression, path)
        self._chunk_size = int(chunk_size)
        self._crc = 0
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._pending_defs = RecordBuilder()
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = defaultdict(int)
        self._n_messages = 0
        self._start_time = 0
        self._end_time = 0
        self._write(MAGIC)
        builder = RecordBuilder()
        Header(profile=profile, library=LIBRARY).write(builder)
        self._write(builder.end())

    # -- low level ------------------------------------------------------------------------------
    def _write(self, data: bytes | memoryview) -> None:
        self._crc = zlib.crc32(data, self._crc)
        self._stream.write(data)

    def _tell(self) -> int:
        return self._stream.tell()

    def _flush_defs(self) -> None:
        """Schemas and channels go to the data section before the first chunk that uses them."""
        data = self._pending_defs.end()
        if data:
            self._write(data)

    # -- definitions ----------------------------------------------------------------------------
    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Register a schema; returns its id (from 1)."""
        schema_id = len(self._schemas) + 1
        schema = Schema(id=schema_id, name=name, encoding=encoding, data=data)
        self._schemas[schema_id] = schema
        schema.write(self._pending_defs)
        return schema_id

    def add_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]
    ) -> int:
        """Register a channel; returns its id (from 1)."""
        channel_id = len(self._channels) + 1
        channel = Channel(
            id=channel_id,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata),
        )
        self._channels[channel_id] = channel
        channel.write(self._pending_defs)
        return channel_id

    # -- messages -------------------------------------------------------------------------------
    def write_messages(
        self,
        records: list[bytes] | NDArray[np.uint8],
        record_length: NDArray[np.int64],
        channel_id: NDArray[np.integer],
        log_time: NDArray[np.int64],
    ) -> None:
        """Write complete Message records, already in their final (log-time) order.

        Args:
            records: (m,) serialised Message records (see :func:`message_record_dtype`), or
                all of them back to back in one uint8 array (chunks are then its slices).
            record_length: (m,) byte length of each record (``31 + len(data)``).
            channel_id: (m,) channel of each record.
            log_time: (m,) log time of each record (ns).
        """
        m = len(record_length)
        if m == 0:
            return
        self._flush_defs()
        end_csum = np.cumsum(record_length)
        start_csum = end_csum - record_length
        first = 0
        while first < m:
            limit = start_csum[first] + self._chunk_size
            last = max(int(np.searchsorted(end_csum, limit, side="right")), first + 1)
            chunk = (
                b"".join(records[first:last])
                if isinstance(records, list)
                else records.data[int(start_csum[first]) : int(end_csum[last - 1])]
            )
            self._write_chunk(
                chunk,
                start_csum[first:last] - start_csum[first],
                channel_id[first:last],
                log_time[first:last],
            )
            first = last
        self._n_messages += m
        lo, hi = int(log_time.min()), int(log_time.max())
        if self._n_messages == m:
            self._start_time, self._end_time = lo, hi
        else:
            self._start_time = min(self._start_time, lo)
            self._end_time = max(self._end_time, hi)
        ids, counts = np.unique(channel_id, return_counts=True)
        for cid, count in zip(ids.tolist(), counts.tolist(), strict=True):
            self._counts[cid] += count

    def _write_chunk(
        self,
        records: bytes | memoryview,
        local_start: NDArray[np.int64],
        channel_id: NDArray[np.integer],
        log_time: NDArray[np.int64],
    ) -> None:
        total = len(records)
        compressed = self._compress(records)
        chunk = Chunk(
            compression=self._compression,
            data=compressed,
            message_start_time=int(log_time.min()),
            message_end_time=int(log_time.max()),
            uncompressed_crc=zlib.crc32(records),
            uncompressed_size=total,
        )
        builder = RecordBuilder()
        chunk.write(builder)
        chunk_bytes = builder.end()
        chunk_start = self._tell()
        self._write(chunk_bytes)

        index_start = self._tell()
        offsets: dict[int, int] = {}
        parts: list[bytes] = []
        pos = index_start
        for cid in np.unique(channel_id).tolist():
            mask = channel_id == cid
            entries = np.empty(int(mask.sum()), dtype=_INDEX_ENTRY)
            entries["log_time"] = log_time[mask]
            entries["offset"] = local_start[mask]
            body = entries.tobytes()
            head = struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + len(body), cid, len(body))
            offsets[cid] = pos
            parts.append(head)
            parts.append(body)
            pos += len(head) + len(body)
        index_bytes = b"".join(parts)
        self._write(index_bytes)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=chunk.message_start_time,
                message_end_time=chunk.message_end_time,
                chunk_start_offset=chunk_start,
                chunk_length=len(chunk_bytes),
                message_index_offsets=offsets,
                message_index_length=len(index_bytes),
                compression=self._compression,
                compressed_size=len(compressed),
                uncompressed_size=total,
            )
        )

    # -- metadata and attachments ---------------------------------------------------------------
    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A Metadata record (name → string map) with its index."""
        self._flush_defs()
        builder = RecordBuilder()
        Metadata(name=name, metadata=dict(data)).write(builder)
        raw = builder.end()
        self._metadata_indexes.append(
            MetadataIndex(offset=self._tell(), length=len(raw), name=name)
        )
        self._write(raw)

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time: int) -> None:
        """An Attachment record (create_time 0: no wall clock in the file) with its index."""
        self._flush_defs()
        builder = RecordBuilder()
        attachment = Attachment(
            create_time=0, log_time=log_time, name=name, media_type=media_type, data=data
        )
        attachment.write(builder)
        raw = builder.end()
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=self._tell(),
                length=len(raw),
                create_time=0,
                log_time=log_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )
        self._write(raw)

    @property
    def message_start_time(self) -> int:
        """Earliest log time written so far (0 when none)."""
        return self._start_time

    # -- summary --------------------------------------------------------------------------------
    def finish(self, *, summary: bool = True) -> None:
        """Write the data end, the summary (repeated schemas and channels, statistics, indexes,
        summary offsets) and the footer.

        Args:
            summary: False writes no summary section (footer offsets 0), like a recorder that
                was stopped before it could index; readers must then scan the data section.
        """
        self._flush_defs()
        builder = RecordBuilder()
        DataEnd(data_section_crc=self._crc).write(builder)
        self._stream.write(builder.end())
        if not summary:
            builder = RecordBuilder()
            Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
            self._stream.write(builder.end())
            self._stream.write(MAGIC)
            return

        summary_start = self._tell()
        section = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list) -> None:
            if not records:
                return
            begin = section.count
            for record in records:
                record.write(section)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + begin,
                    group_length=section.count - begin,
                )
            )

        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        stats = Statistics(
            message_count=self._n_messages,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_time,
            message_end_time=self._end_time,
            channel_message_counts={cid: self._counts.get(cid, 0) for cid in self._channels},
        )
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + section.count
        for offset in offsets:
            offset.write(section)
        summary_data = section.end()

        summary_crc = zlib.crc32(summary_data)
        summary_crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
            summary_crc,
        )
        self._stream.write(summary_data)
        builder = RecordBuilder()
        Footer(
            summary_start=summary_start,
            summary_offset_start=summary_offset_start,
            summary_crc=summary_crc,
        ).write(builder)
        self._stream.write(builder.end())
        self._stream.write(MAGIC)
