"""MCAP files, streamed in file order, one batch of raw messages per chunk.

Why not ``make_reader(...).iter_messages(log_time_order=False)``: it decompresses every chunk
before yielding the first message. And ``make_reader`` reads the footer first, so a truncated
file fails before anything is read: here the summary is read up front only for the counts it
declares (statistics), when the footer is intact. The records are then walked in file order
by a small loop of our own rather than the ``mcap`` package's non-seeking ``StreamReader``,
because that one parses every message-index entry with one read call each (two million calls
for a million messages) and builds a record object per message, which together cost more than
decoding the messages. The walk reads each record's opcode and length, skips index records
unparsed, decompresses chunks (zstd, lz4), checks their CRC when set, and splits their records
into one batch per chunk with a compiled walk (:func:`_scan_chunk`) that gives the messages as
offsets into the chunk (:class:`~ingest.readers.raws.Raws`), not one ``bytes`` each; small
records (schema, channel, metadata, statistics) are parsed in Python with the ``mcap``
package's layouts.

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
from preshape.ingest.readers.raws import Raws
from preshape.ingest.typestores import normalize_type
from preshape.jit import njit_cached

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

__all__ = ["McapReader"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_STATISTICS, _OP_METADATA, _OP_DATA_END = 0x0B, 0x0C, 0x0F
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

    def _parse_chunk(self, data: bytes) -> Batch:
        """Split decompressed chunk records; schemas and channels are registered on the way.

        The records are walked by :func:`_scan_chunk` (compiled): messages come back as
        arrays of channel, log time, offset and length into ``data``, never one ``bytes``
        each; schema and channel records are parsed here, in order, before a walk error is
        raised (as a record-by-record walk would have registered them).
        """
        buf = np.frombuffer(data, dtype=np.uint8)
        n, m, err, cids, times, offsets, lengths, others, other_ops = _scan_chunk(
            buf, self._file_index << 16
        )
        try:
            for pos, op in zip(others[:m].tolist(), other_ops[:m].tolist(), strict=True):
                if op == _OP_CHANNEL:
                    self._channel_record(data, pos)
                else:
                    self._schema_record(data, pos)
        except (struct.error, UnicodeDecodeError) as exc:
            raise _ChunkError(str(exc)) from exc
        if err:
            raise _ChunkError(_SCAN_ERRORS[err])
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

    def _file_batches(self, fh: io.BufferedReader, size: int) -> Iterator[Batch]:
        """Walk the top-level records; message index records are skipped unparsed."""
        loose: tuple[list[int], list[int], list[bytes]] = ([], [], [])
        magic = fh.read(8)
        if magic != MCAP_MAGIC:
            self.note_damage(f"bad magic {magic!r}", "truncated")
            return
        crc = zlib.crc32(magic)
        first = True
        while True:
            head = fh.read(9)
            if len(head) < 9:
                self.note_damage(
                    "record stream ends without a footer (file truncated)", "truncated"
                )
                break
            op, length = _HEAD.unpack(head)
            if length > size - fh.tell():  # issue 12: never read (allocate) past the file
                self.note_damage(
                    f"record of {length} bytes runs past the end of the file (truncated?)",
                    "truncated",
                )
                break
            body = fh.read(length)
            if len(body) < length:
                self.note_damage("record cut short (file truncated)", "truncated")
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
                try:
                    batch = self._parse_chunk(self._decompress(_chunk_record(body)))
                except Exception as exc:  # zstd, lz4 and parse errors: skip this chunk
                    self.note_damage(
                        f"a chunk was skipped ({type(exc).__name__}: {exc})", "corrupt_chunk"
                    )
                    continue
                yield batch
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


_INT64_END = np.uint64(2**63)
#: what a non-zero code of :func:`_scan_chunk` means
_SCAN_ERRORS = {
    1: "a record header runs past the chunk end",
    2: "a record runs past the chunk end",
    3: "a message record shorter than its fixed fields",
    4: "a message log time beyond the int64 range",
}


@njit_cached(nogil=True)
def _scan_chunk(buf, base):  # pragma: no cover - compiled
    """Walk the records of a decompressed chunk (opcode u8, length u64, body; little-endian).

    Returns ``(n, m, err, cids, times, offsets, lengths, others, other_ops)``: the first ``n``
    entries of the four message arrays (channel id ``base | id``, log time, offset and length
    of the message data), the body positions and opcodes of the first ``m`` schema and channel
    records, and an error code (``_SCAN_ERRORS``; 0 when every record fitted). Message index
    and other records are skipped. The walk stops at the first error.
    """
    end = buf.shape[0]
    cids = np.empty(end // 31 + 1, dtype=np.int64)  # a message record is at least 31 bytes
    times = np.empty_like(cids)
    offsets = np.empty_like(cids)
    lengths = np.empty_like(cids)
    others = np.empty(end // 9 + 1, dtype=np.int64)
    other_ops = np.empty_like(others)
    n = 0
    m = 0
    err = 0
    pos = 0
    while pos < end:
        if end - pos < 9:
            err = 1
            break
        op = buf[pos]
        length = np.uint64(0)
        for k in range(8):
            length |= np.uint64(buf[pos + 1 + k]) << np.uint64(8 * k)
        body = pos + 9
        if length > np.uint64(end - body):
            err = 2
            break
        if op == 5:
            if length < np.uint64(22):
                err = 3
                break
            t = np.uint64(0)
            for k in range(8):
                t |= np.uint64(buf[body + 6 + k]) << np.uint64(8 * k)
            if t >= _INT64_END:
                err = 4
                break
            cids[n] = base | (np.int64(buf[body]) | (np.int64(buf[body + 1]) << 8))
            times[n] = np.int64(t)
            offsets[n] = body + 22
            lengths[n] = np.int64(length) - 22
            n += 1
        elif op == 3 or op == 4:
            others[m] = body
            other_ops[m] = np.int64(op)
            m += 1
        pos = int(body + np.int64(length))
    return n, m, err, cids, times, offsets, lengths, others, other_ops
