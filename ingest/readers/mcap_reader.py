"""MCAP files, streamed in file order, one batch of raw messages per chunk.

Why not ``make_reader(...).iter_messages(log_time_order=False)``: it decompresses every chunk
before yielding the first message. And ``make_reader`` reads the footer first, so a truncated
file fails before anything is read: here the summary is read up front only for the counts it
declares (statistics), when the footer is intact. The records are then walked in file order
by a small loop of our own rather than the ``mcap`` package's non-seeking ``StreamReader``,
because that one parses every message-index entry with one read call each (two million calls
for a million messages) and builds a record object per message, which together cost more than
decoding the messages. The walk reads each record's opcode and length, decompresses chunks
(zstd, lz4), checks their CRC when set, and splits their records into one batch per chunk,
the messages as offsets into the chunk (:class:`~ingest.readers.raws.Raws`), not one ``bytes``
each; small records (schema, channel, metadata, statistics) are parsed in Python with the
``mcap`` package's layouts.

A chunk is split by its message index records (the ones after it; :func:`_scan_indexed`, numpy
only) when they place every message record of the chunk exactly: each listed offset holds a
message record, the records and the non-message records walked between them tile the chunk
from its first byte to its last. Anything else (no index, an index that misses, repeats or
misplaces a message, damage) goes to the compiled walk of every record
(:func:`ingest.readers.mcap_walk.scan_chunk`), which decides as before. The two give the same
arrays whenever the index is accepted: the tiling is the walk's own path through the chunk.

Damage: a chunk that fails (CRC, compression, records that do not add up) is skipped and
reported while the chunks after it are still read; a record stream that ends early (truncated
file) or has an impossible record length ends the read with what came before it (salvage: the
caller flags the trial partial); a data-section CRC mismatch is reported. CRCs are skipped when
zero (rosbags writes chunk CRC 0) and files without a summary have no data-section CRC, so the
counts read are always reconciled with the counts declared.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from typing import TYPE_CHECKING

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Chunk, Metadata, Statistics

from preshape.ingest.errors import IngestError
from preshape.ingest.readers.base import BATCH, Batch, Channel, LogReader
from preshape.ingest.readers.raws import Raws, rows_at
from preshape.ingest.typestores import normalize_type

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

    from numpy.typing import NDArray

__all__ = ["McapReader"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_MESSAGE_INDEX, _OP_STATISTICS, _OP_METADATA, _OP_DATA_END = 0x07, 0x0B, 0x0C, 0x0F
_HEAD = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")


class _ChunkError(Exception):
    """The records of a chunk do not parse."""


class McapReader(LogReader):
    """Reader of one MCAP file (ros2 or ros1 profile), or of several in order.

    Args:
        path: the file (or, with ``files``, the folder they belong to).
        files: storage files read one after the other (a ROS 2 bag's MCAP storage).
        declared: counts declared elsewhere (``metadata.yaml``); otherwise the summary's.
    """

    def __init__(
        self,
        path: Path,
        files: tuple[Path, ...] = (),
        declared: dict[str, int] | None = None,
    ) -> None:
        super().__init__(path)
        self._files = files or (path,)
        self._outside_declared = declared
        self._schemas: dict[int, tuple[str, str, bytes]] = {}
        self._file_index = 0
        self._past_data_end = False

    def open(self) -> None:
        """Check the files open, and read the summary statistics where the footer is intact."""
        declared: dict[str, int] = {}
        complete = True
        for file in self._files:
            try:
                fh = open(file, "rb")  # noqa: SIM115
            except OSError as exc:
                raise IngestError(f"{file}: cannot open ({exc})") from exc
            try:
                with fh:
                    summary = make_reader(fh).get_summary()
            except Exception:
                # truncated or unfinished: no footer, nothing declared; stream what is there
                self.flags.append("no_footer")
                complete = False
                continue
            if summary is None or summary.statistics is None:
                self.flags.append("no_summary")
                complete = False
                continue
            topics = {cid: ch.topic for cid, ch in summary.channels.items()}
            for cid, count in summary.statistics.channel_message_counts.items():
                topic = topics.get(cid, f"<channel {cid}>")
                declared[topic] = declared.get(topic, 0) + count
        if self._outside_declared is not None:
            self._declared = dict(self._outside_declared)
        elif complete:
            self._declared = declared

    # ---- records ---------------------------------------------------------------------------
    def _key(self, cid: int) -> int:
        """Channel ids are per file: make them unique across the files read."""
        return cid if self._file_index == 0 else (self._file_index << 16) | cid

    def _add_schema(self, sid: int, name: str, encoding: str, data: bytes) -> None:
        self._schemas[sid] = (name, encoding, data)

    def _add_channel(self, cid: int, sid: int, topic: str, message_encoding: str) -> None:
        schema = self._schemas.get(sid)
        if schema is None:
            msgtype, definition, def_encoding = "", "", ""
        else:
            name, def_encoding, data = schema
            msgtype = normalize_type(name)
            try:
                definition = data.decode("utf-8")
            except UnicodeDecodeError:
                definition, def_encoding = "", ""
                self.flags.append("bad_schema")
        key = self._key(cid)
        self.channels[key] = Channel(
            key, topic, msgtype, message_encoding, definition, def_encoding
        )

    def _parse_chunk(self, data: bytes, indexes: list[bytes]) -> Batch:
        """Split decompressed chunk records; schemas and channels are registered on the way.

        Messages come back as arrays of channel, log time, offset and length into ``data``,
        never one ``bytes`` each: from the chunk's message ``indexes`` where they place every
        message exactly (:func:`_scan_indexed`), else from the compiled walk of every record.
        Schema and channel records are parsed here, in order, before a walk error is raised
        (as a record-by-record walk would have registered them).
        """
        buf = np.frombuffer(data, dtype=np.uint8)
        base = self._file_index << 16
        scan = _scan_indexed(buf, base, indexes)
        if scan is None:
            from preshape.ingest.readers.mcap_walk import scan_chunk

            scan = scan_chunk(buf, base)
        n, m, err, cids, times, offsets, lengths, others, other_ops = scan
        try:
            for pos, op in zip(others[:m].tolist(), other_ops[:m].tolist(), strict=True):
                if op == _OP_CHANNEL:
                    self._channel_record(data, pos)
                else:
                    self._schema_record(data, pos)
        except (struct.error, UnicodeDecodeError) as exc:
            raise _ChunkError(str(exc)) from exc
        if err:
            from preshape.ingest.readers.mcap_walk import SCAN_ERRORS

            raise _ChunkError(SCAN_ERRORS[err])
        return (
            cids[:n].copy(),
            times[:n].copy(),
            Raws.of(data, offsets[:n].copy(), lengths[:n].copy()),
        )

    def _string(self, data: bytes, pos: int) -> tuple[str, int]:
        (n,) = _U32.unpack_from(data, pos)
        return data[pos + 4 : pos + 4 + n].decode("utf-8"), pos + 4 + n

    def _schema_record(self, data: bytes, pos: int) -> None:
        (sid,) = _U16.unpack_from(data, pos)
        name, pos = self._string(data, pos + 2)
        encoding, pos = self._string(data, pos)
        (n,) = _U32.unpack_from(data, pos)
        self._add_schema(sid, name, encoding, data[pos + 4 : pos + 4 + n])

    def _channel_record(self, data: bytes, pos: int) -> None:
        cid, sid = struct.unpack_from("<HH", data, pos)
        topic, pos = self._string(data, pos + 4)
        encoding, _ = self._string(data, pos)
        self._add_channel(cid, sid, topic, encoding)

    def _decompress(self, chunk: Chunk) -> bytes:
        _check_chunk_size(chunk)  # issue 12: before anything is allocated
        if chunk.compression == "zstd":
            framed = zstandard.frame_content_size(chunk.data)
            if framed > chunk.uncompressed_size:  # -1 when the frame does not say
                raise _ChunkError(
                    f"zstd frame holds {framed} bytes, the chunk declares {chunk.uncompressed_size}"
                )
            data = zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size
            )
        elif chunk.compression == "lz4":
            # at most one byte more than declared: enough to see a lie, never a bomb
            data = lz4.frame.LZ4FrameDecompressor().decompress(
                chunk.data, max_length=chunk.uncompressed_size + 1
            )
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise _ChunkError(f"unsupported chunk compression {chunk.compression!r}")
        if len(data) != chunk.uncompressed_size:
            raise _ChunkError(f"{len(data)} bytes, the chunk declares {chunk.uncompressed_size}")
        if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
            raise _ChunkError("chunk CRC mismatch")
        return data

    def batches(self) -> Iterator[Batch]:
        """One batch per chunk (loose messages batched by :data:`BATCH`), in file order."""
        for index, file in enumerate(self._files):
            self._file_index = index
            self._past_data_end = False
            with open(file, "rb") as fh:
                yield from self._file_batches(fh, file.stat().st_size)

    def _chunk_batch(self, body: bytes, indexes: list[bytes]) -> Iterator[Batch]:
        """The batch of one chunk record (none when the chunk is skipped as damaged)."""
        try:
            batch = self._parse_chunk(self._decompress(_chunk_record(body)), indexes)
        except Exception as exc:  # zstd, lz4 and parse errors: skip this chunk
            self.note_damage(f"a chunk was skipped ({type(exc).__name__}: {exc})", "corrupt_chunk")
            return
        yield batch

    def _file_batches(self, fh: io.BufferedReader, size: int) -> Iterator[Batch]:
        """Walk the top-level records. A chunk is split once the message index records that
        follow it are read (they are kept unparsed until then, and otherwise skipped)."""
        loose: tuple[list[int], list[int], list[bytes]] = ([], [], [])
        magic = fh.read(8)
        if magic != MCAP_MAGIC:
            self.note_damage(f"bad magic {magic!r}", "truncated")
            return
        crc = zlib.crc32(magic)
        first = True
        #: the last chunk record, not yet split, and the message index records after it
        chunk: bytes | None = None
        indexes: list[bytes] = []
        while True:
            head = fh.read(9)
            damage = ""
            if len(head) < 9:
                damage = "record stream ends without a footer (file truncated)"
            else:
                op, length = _HEAD.unpack(head)
                if length > size - fh.tell():  # issue 12: never read (allocate) past the file
                    damage = f"record of {length} bytes runs past the end of the file (truncated?)"
                else:
                    body = fh.read(length)
                    if len(body) < length:
                        damage = "record cut short (file truncated)"
            if chunk is not None and (damage or op != _OP_MESSAGE_INDEX):
                yield from self._chunk_batch(chunk, indexes)
                chunk, indexes = None, []
            if damage:
                self.note_damage(damage, "truncated")
                break
            if first and op != _OP_HEADER:
                self.note_damage(f"first record has opcode {op:#x}, expected a header", "truncated")
                break
            first = False
            if op == _OP_DATA_END:
                self._past_data_end = True
                (declared_crc,) = _U32.unpack_from(body, 0) if length >= 4 else (0,)
                if declared_crc and declared_crc != crc:
                    self.note_damage("data section CRC mismatch", "crc_mismatch")
            elif self._data_section(op):
                crc = zlib.crc32(body, zlib.crc32(head, crc))
            if op == _OP_FOOTER:
                break
            if op == _OP_CHUNK:
                if loose[0]:
                    yield _batch(loose)
                    loose = ([], [], [])
                chunk = body
            elif op == _OP_MESSAGE_INDEX:
                if chunk is not None:
                    indexes.append(body)
            elif op == _OP_MESSAGE:
                try:
                    cid, _seq, log_time, _pub = _MSG.unpack_from(body, 0)
                except struct.error:
                    self.flags.append("corrupt_record")
                    continue
                loose[0].append(self._key(cid))
                loose[1].append(log_time)
                loose[2].append(body[22:])
                if len(loose[0]) >= BATCH:
                    yield _batch(loose)
                    loose = ([], [], [])
            elif op in (_OP_SCHEMA, _OP_CHANNEL, _OP_METADATA, _OP_STATISTICS):
                try:
                    self._small_record(op, body)
                except (struct.error, UnicodeDecodeError, ValueError, McapError):
                    self.flags.append("corrupt_record")
        if loose[0]:
            yield _batch(loose)

    def _data_section(self, op: int) -> bool:
        """Records up to DataEnd count for the data-section CRC."""
        return not self._past_data_end

    def _small_record(self, op: int, body: bytes) -> None:
        if op == _OP_SCHEMA:
            self._schema_record(body, 0)
        elif op == _OP_CHANNEL:
            self._channel_record(body, 0)
        elif op == _OP_METADATA:
            record = Metadata.read(ReadDataStream(io.BytesIO(body)))
            self.metadata[record.name] = dict(record.metadata)
        elif self._declared is None and len(self._files) == 1:
            # statistics reached by streaming although the footer check failed
            stats = Statistics.read(ReadDataStream(io.BytesIO(body)))
            declared: dict[str, int] = {}
            for cid, count in stats.channel_message_counts.items():
                ch = self.channels.get(self._key(cid))
                topic = ch.topic if ch else f"<channel {cid}>"
                declared[topic] = declared.get(topic, 0) + count
            self._declared = declared


#: uncompressed bytes a chunk may declare (``PRESHAPE_MAX_CHUNK_BYTES`` overrides)
MAX_CHUNK_BYTES = 256 << 20
#: and at most this many times its compressed bytes, beyond the first MiB
#: (``PRESHAPE_MAX_CHUNK_RATIO``): sensor messages compress 2-50x, a bomb 10 000x
MAX_CHUNK_RATIO = 1000


def _limit(name: str, default: int) -> int:
    raw = os.environ.get(name, "")
    try:
        value = int(raw) if raw else default
    except ValueError:
        raise IngestError(f"{name}={raw!r}: expected a whole number") from None
    if value < 1:
        raise IngestError(f"{name}={raw!r}: expected a whole number >= 1")
    return value


def _check_chunk_size(chunk: Chunk) -> None:
    """Refuse a chunk whose declared size no real chunk has, before anything is allocated
    (issue 12: a chunk declaring 500 MiB inside a 16 KB file took 18 s and 655 MB)."""
    size = chunk.uncompressed_size
    most = _limit("PRESHAPE_MAX_CHUNK_BYTES", MAX_CHUNK_BYTES)
    if size > most:
        raise _ChunkError(
            f"declares {size} uncompressed bytes, more than {most} "
            "(set PRESHAPE_MAX_CHUNK_BYTES to allow more)"
        )
    ratio = _limit("PRESHAPE_MAX_CHUNK_RATIO", MAX_CHUNK_RATIO)
    if chunk.compression and size > (1 << 20) + ratio * len(chunk.data):
        raise _ChunkError(
            f"declares {size} uncompressed bytes from {len(chunk.data)} compressed, more than "
            f"{ratio} times as many (set PRESHAPE_MAX_CHUNK_RATIO to allow more)"
        )


def _chunk_record(body: bytes) -> Chunk:
    """Parse a chunk record's fields (``mcap``'s layout: times, size, CRC, compression, data)."""
    start, end, size, crc = struct.unpack_from("<QQQI", body, 0)
    (n,) = _U32.unpack_from(body, 28)
    compression = body[32 : 32 + n].decode("utf-8")
    (records_length,) = struct.unpack_from("<Q", body, 32 + n)
    data = body[40 + n : 40 + n + records_length]
    if len(data) != records_length:
        raise _ChunkError("chunk records run past the record")
    return Chunk(
        compression=compression,
        data=data,
        message_start_time=start,
        message_end_time=end,
        uncompressed_crc=crc,
        uncompressed_size=size,
    )


def _batch(loose: tuple[list[int], list[int], list[bytes]]) -> Batch:
    return (
        np.array(loose[0], dtype=np.int64),
        np.array(loose[1], dtype=np.int64),
        Raws.from_list(loose[2]),
    )


#: a message record's opcode, length, channel id, sequence, log time and publish time
_MESSAGE_HEAD = 31
_INT64_END = 2**63

#: (n, m, err, cids, times, offsets, lengths, others, other_ops): the walk's result
#: (:func:`ingest.readers.mcap_walk.scan_chunk`)
Scan = tuple[int, int, int, "NDArray", "NDArray", "NDArray", "NDArray", "NDArray", "NDArray"]


def _u64(columns: NDArray[np.uint8]) -> NDArray[np.uint64]:
    """Little-endian u64 of each row of a (n, 8) byte array."""
    return np.ascontiguousarray(columns).view("<u8").ravel()


def _scan_indexed(buf: NDArray[np.uint8], base: int, indexes: list[bytes]) -> Scan | None:
    """The walk's result for a decompressed chunk, from its message index records, or None
    when they do not place every message record of the chunk exactly.

    Accepted only when each listed offset holds a message record (opcode 5, at least its fixed
    fields, a log time within int64) and these records, with the other records walked here in
    the gaps between them (schemas and channels, before the first message as a rule), tile the
    chunk from its first byte to its last: that tiling is the path of the record-by-record
    walk, so the arrays are the walk's. An index that misses a message (one found in a gap),
    lists one twice or at a place no record starts, or a chunk without an index, is None.
    Offsets are checked against the chunk before anything is gathered.
    """
    end = buf.shape[0]
    listed = []
    for body in indexes:
        if len(body) < 6:
            return None
        (nbytes,) = _U32.unpack_from(body, 2)
        if nbytes % 16 or 6 + nbytes > len(body):
            return None
        # (log time, offset) pairs: the offsets are the odd u64s
        listed.append(np.frombuffer(body, dtype="<u8", count=nbytes // 8, offset=6)[1::2])
    if not listed:
        return None
    raw = np.sort(np.concatenate(listed))
    # more entries than the chunk has room for messages: refused before anything is gathered
    if not raw.size or raw.size > end // _MESSAGE_HEAD or int(raw[-1]) > end - _MESSAGE_HEAD:
        return None
    offsets = raw.astype(np.int64)
    head = rows_at(buf, offsets, _MESSAGE_HEAD)
    lengths = _u64(head[:, 1:9])
    times = _u64(head[:, 15:23])
    if (
        (head[:, 0] != _OP_MESSAGE).any()
        or (lengths < 22).any()
        or (lengths > end).any()
        or (times >= np.uint64(_INT64_END)).any()
    ):
        return None
    record_ends = offsets + 9 + lengths.astype(np.int64)
    # gap k runs from the end of message record k-1 (the chunk's start for k = 0) to the
    # start of record k (the chunk's end after the last)
    gap_starts = np.concatenate(([0], record_ends))
    gap_ends = np.concatenate((offsets, [end]))
    if (gap_ends < gap_starts).any():
        return None  # records that overlap, or one listed twice
    others: list[int] = []
    other_ops: list[int] = []
    for k in np.flatnonzero(gap_ends > gap_starts).tolist():
        pos, stop = int(gap_starts[k]), int(gap_ends[k])
        while pos < stop:
            if stop - pos < 9:
                return None
            op, length = _HEAD.unpack_from(buf.data, pos)
            at = pos + 9
            if length > stop - at or op == _OP_MESSAGE:
                return None  # a record across the next listed one, or an unlisted message
            if op in (_OP_SCHEMA, _OP_CHANNEL):
                others.append(at)
                other_ops.append(op)
            pos = at + length
    cids = (head[:, 9].astype(np.int64) | (head[:, 10].astype(np.int64) << 8)) | base
    return (
        len(offsets),
        len(others),
        0,
        cids,
        times.astype(np.int64),
        offsets + 9 + 22,
        lengths.astype(np.int64) - 22,
        np.array(others, dtype=np.int64),
        np.array(other_ops, dtype=np.int64),
    )
