"""MCAP files, streamed in file order, one batch of raw messages per chunk.

Why not ``make_reader(...).iter_messages(log_time_order=False)``: it decompresses every chunk
before yielding the first message. And ``make_reader`` reads the footer first, so a truncated
file fails before anything is read: here the summary is read up front only for the counts it
declares (statistics), when the footer is intact (:func:`_read_summary`: its Channel and
Statistics records only, the rest sought past). The records are then walked in file order by a
small loop of our own rather than the ``mcap`` package's non-seeking ``StreamReader``, because
that one parses every message-index entry with one read call each (two million calls for a
million messages) and builds a record object per message, which together cost more than decoding
the messages: measured for issue 30, this reader ingests 1.2 M messages/s in 53 MB where
``StreamReader`` reads 259 k/s in 190 MB. The walk reads each record's opcode and length,
decompresses chunks (zstd, lz4), checks their CRC when set, and splits their records into one
batch per chunk, the messages as offsets into the chunk (:class:`~ingest.readers.raws.Raws`),
not one ``bytes`` each; small records (schema, channel, metadata, statistics) are parsed in
Python with the ``mcap`` package's layouts.

Only what is needed is read (issue 29 class 17): the bodies of messages on channels the caller
does not want (:attr:`~ingest.readers.base.LogReader.wanted`, the topics the topic map does not
bind), of attachments, indexes, metadata beyond :data:`MAX_METADATA_BYTES` and unknown records
are sought past (bodies of at most :data:`_READ_SKIPPED` bytes are read, which keeps the
data-section CRC checkable; after a seek it is not checked). A needed record longer than
``PRESHAPE_MAX_CHUNK_BYTES``, or a chunk declaring more, is refused before anything is
allocated; opcode 0 where a record should start (a zero-filled region) ends the read at once.
A channel id declared again differently (another topic, schema or encoding) is the file's error
(issue 29 class 9); bytes after the closing magic are damage, ``trailing_bytes`` (class 12).
Statistics count per channel id and are mapped to topics at the end of the read, by the
channels the data section declared (the summary need not repeat them, class 14).

A chunk is split by its message index records (the ones after it; :func:`_scan_indexed`, numpy
only) when they place every message record of the chunk exactly: each listed offset holds a
message record, the records and the non-message records walked between them tile the chunk
from its first byte to its last. Anything else (no index, an index that misses, repeats or
misplaces a message, damage) goes to the walk of every record (:func:`_walk`, Python; chunks
of at most :data:`_SMALL_CHUNK` bytes go there directly), which decides. The two give the same
arrays whenever the index is accepted: the tiling is the walk's own path through the chunk.
Nothing in the read is compiled (no numba).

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
import re
import struct
import zlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, BinaryIO

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Chunk, Metadata, Statistics

from preshape.ingest.errors import IngestError
from preshape.ingest.limits import ChunkLimits, chunk_limits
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


#: a metadata record (names and values) beyond this many bytes is skipped unread, and flagged
MAX_METADATA_BYTES = 1 << 20
#: a record body not needed is still read when at most this long (it is in the read buffer
#: already), so the data-section CRC stays checkable; longer ones are sought past
_READ_SKIPPED = 4096
#: footer record (opcode, length, summary start, summary offset start, summary CRC) and magic
_FOOTER = struct.Struct("<BQQQI")
_TAIL = _FOOTER.size + len(MCAP_MAGIC)


class _Cursor:
    """One MCAP file read record by record (see :meth:`McapReader._file_batches`).

    What is read counts for the data-section CRC until DataEnd; a body that is not needed is
    sought past, never read (then the CRC can no longer be checked).
    """

    def __init__(self, fh: BinaryIO, size: int, file: Path, crc: int) -> None:
        self.fh = fh
        self.size = size
        self.file = file
        self.crc = crc
        self.crc_known = True
        self.in_data = True

    def tell(self) -> int:
        return self.fh.tell()

    def left(self) -> int:
        """Bytes between the position and the end of the file."""
        return self.size - self.fh.tell()

    def count(self, data: bytes) -> None:
        """Fold bytes read outside :meth:`read` (a record head) into the CRC."""
        if self.in_data:
            self.crc = zlib.crc32(data, self.crc)

    def read(self, n: int) -> bytes:
        """``n`` bytes (checked against the file's size before the call)."""
        data = self.fh.read(n)
        if len(data) < n:
            raise IngestError(
                f"{self.file}: {len(data)} of {n} bytes at offset {self.tell() - len(data)}: "
                "the file shrank while it was read"
            )
        self.count(data)
        return data

    def skip(self, n: int) -> None:
        """Pass ``n`` bytes: a short run is read (for the CRC), a longer one sought past."""
        if n <= _READ_SKIPPED:
            self.read(n)
            return
        self.fh.seek(n, io.SEEK_CUR)
        if self.in_data:
            self.crc_known = False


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
        #: per channel key, the (topic, schema id, message encoding) it was declared with
        self._declarations: dict[int, tuple[str, int, str]] = {}
        self._file_index = 0
        n = len(self._files)
        #: per file: what the summary gave (see :func:`_read_summary`), the counts of the
        #: statistics met while streaming, whether the stream met a footer, and bytes after it
        self._summaries: list[_Summary] = [_Summary("no_footer")] * n
        self._streamed: list[dict[int, int] | None] = [None] * n
        self._met_footer = [False] * n
        self._trailing = [False] * n
        #: one decompressor for every chunk (making one costs as much as a small chunk)
        self._zstd = zstandard.ZstdDecompressor()

    def open(self) -> None:
        """Check the files open, and read the summary statistics where the footer is intact."""
        limit = chunk_limits().max_bytes
        for index, file in enumerate(self._files):
            try:
                fh = open(file, "rb")  # noqa: SIM115
            except OSError as exc:
                raise IngestError(f"{file}: cannot open ({exc})") from exc
            with fh:
                summary = _read_summary(fh, os.fstat(fh.fileno()).st_size, limit)
            self._summaries[index] = summary
            if summary.counts is None:  # provisional: the stream may meet a footer, statistics
                self.flags.append("no_footer" if summary.status == "no_footer" else "no_summary")

    @property
    def declared(self) -> dict[str, int] | None:
        """Per-topic counts declared: ``metadata.yaml``'s, else the files' statistics.

        Statistics count messages per channel id; a channel's topic is the one the data
        section declared (the summary need not repeat Channel records, issue 29 class 14),
        else the summary's. A file appended to another (bytes after its footer) is declared
        by the statistics streamed before that footer, not by the summary found from the end
        of the whole file, which is the appended file's. None when a file declares nothing.
        """
        if self._outside_declared is not None:
            return dict(self._outside_declared)
        declared: dict[str, int] = {}
        for index, summary in enumerate(self._summaries):
            counts = self._counts(index)
            if counts is None:
                return None
            for cid, count in counts.items():
                key = cid if index == 0 else (index << 16) | cid
                channel = self.channels.get(key)
                topic = channel.topic if channel else summary.topics.get(cid, f"<channel {cid}>")
                declared[topic] = declared.get(topic, 0) + count
        return declared

    def _counts(self, index: int) -> dict[int, int] | None:
        summary = self._summaries[index]
        if summary.counts is not None and not self._trailing[index]:
            return summary.counts
        return self._streamed[index]

    def _close_flags(self, index: int) -> None:
        """A file read: correct the flag :meth:`open` gave it (``no_footer`` is wrong once the
        stream met a footer, issue 29 class 12; ``no_summary`` once it met statistics)."""
        summary = self._summaries[index]
        no_footer = summary.status == "no_footer" and not self._met_footer[index]
        flag = _footer_flag(no_footer, self._counts(index))
        was = (
            None
            if summary.counts is not None
            else _footer_flag(summary.status == "no_footer", None)
        )
        if flag == was:
            return
        if was is not None and was in self.flags:
            self.flags.remove(was)
        if flag is not None:
            self.flags.append(flag)

    # ---- records ---------------------------------------------------------------------------
    def _key(self, cid: int) -> int:
        """Channel ids are per file: make them unique across the files read."""
        return cid if self._file_index == 0 else (self._file_index << 16) | cid

    def _add_schema(self, sid: int, name: str, encoding: str, data: bytes) -> None:
        """Register a schema; the same id again must be the same schema (issue 29 class 9)."""
        before = self._schemas.get(sid)
        if before is not None and before != (name, encoding, data):
            raise IngestError(
                f"{self._files[self._file_index]}: schema id {sid} is declared twice, "
                f"differently ({before[0]!r} as {before[1] or 'no encoding'}, then {name!r} as "
                f"{encoding or 'no encoding'}): the channels on it cannot be told apart"
            )
        self._schemas[sid] = (name, encoding, data)

    def _add_channel(self, cid: int, sid: int, topic: str, message_encoding: str) -> None:
        """Register a channel. MCAP repeats Channel records (per chunk, in the summary): the
        same id again with the same topic, schema and encoding is the same channel; with
        another, the file's messages on that id cannot be told apart (issue 29 class 9: a
        re-bound id put the master's poses in the gripper columns), so the file is refused.
        """
        key = self._key(cid)
        declaration = (topic, sid, message_encoding)
        before = self._declarations.get(key)
        if before is not None:
            if before != declaration:
                raise IngestError(
                    f"{self._files[self._file_index]}: channel id {cid} is declared for topic "
                    f"{before[0]!r} (schema {before[1]}, {before[2] or 'no'} encoding) and again "
                    f"for topic {topic!r} (schema {sid}, {message_encoding or 'no'} encoding): "
                    "its messages cannot be told apart"
                )
            return
        self._declarations[key] = declaration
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
        self.channels[key] = Channel(
            key, topic, msgtype, message_encoding, definition, def_encoding
        )

    def _parse_chunk(self, data: bytes, indexes: list[bytes]) -> Batch:
        """Split decompressed chunk records; schemas and channels are registered on the way.

        Messages come back as arrays of channel, log time, offset and length into ``data``,
        never one ``bytes`` each: from the chunk's message ``indexes`` where they place every
        message exactly (:func:`_scan_indexed`), else from the walk of every record (:func:`_walk`).
        Schema and channel records are parsed here, in order, before a walk error is raised
        (as a record-by-record walk would have registered them).
        """
        base = self._file_index << 16
        scan: Scan | None = None
        if len(data) > _SMALL_CHUNK:
            scan = _scan_indexed(np.frombuffer(data, dtype=np.uint8), base, indexes)
        if scan is None:
            scan = _walk(data, base)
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
            raise _ChunkError(_WALK_ERRORS[err])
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
        if chunk.compression == "zstd":
            framed = zstandard.frame_content_size(chunk.data)
            if framed > chunk.uncompressed_size:  # -1 when the frame does not say
                raise _ChunkError(
                    f"zstd frame holds {framed} bytes, the chunk declares {chunk.uncompressed_size}"
                )
            data = self._zstd.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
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
        """One batch per chunk (loose messages batched by :data:`BATCH`; chunks of fewer
        messages joined up to about that many), in file order."""
        limit = chunk_limits().max_bytes
        for index, file in enumerate(self._files):
            self._file_index = index
            self._schemas = {}  # schema ids are per file, as channel ids are
            with open(file, "rb") as fh:
                size = os.fstat(fh.fileno()).st_size
                yield from _merged(self._file_batches(fh, size, file, limit))
            self._close_flags(index)

    def _chunk_batch(self, chunk: Chunk, indexes: list[bytes], at: int) -> Iterator[Batch]:
        """The batch of one chunk record (none when the chunk is skipped as damaged)."""
        try:
            batch = self._parse_chunk(self._decompress(chunk), indexes)
        except IngestError:
            raise  # the file's own error (a channel id re-declared differently)
        except Exception as exc:  # zstd, lz4 and parse errors: skip this chunk
            self._skip_chunk(at, f"{type(exc).__name__}: {exc}")
            return
        yield batch

    def _skip_chunk(self, at: int, why: str) -> None:
        self.note_damage(f"the chunk at offset {at} was skipped ({why})", "corrupt_chunk")

    def _file_batches(self, fh: BinaryIO, size: int, file: Path, limit: int) -> Iterator[Batch]:
        """Walk the top-level records. A chunk is split once the message index records that
        follow it are read (they are kept unparsed until then, and otherwise skipped).

        Only what is needed is read: the bodies of messages on channels the caller does not
        want (:attr:`LogReader.wanted`), of attachments, indexes and unknown records are sought
        past; a body needed but longer than ``limit`` is refused before it is allocated
        (issue 29 class 17); opcode 0 where a record should start ends the read at once (no
        record has it: a zero-filled region is not walked nine bytes at a time).
        """
        magic = fh.read(8)
        if magic != MCAP_MAGIC:
            self.note_damage(f"bad magic {magic!r}", "truncated")
            return
        cur = _Cursor(fh, size, file, zlib.crc32(magic))
        loose: tuple[list[int], list[int], list[bytes]] = ([], [], [])
        first = True
        #: the last chunk (and its offset), not yet split, and the message index records after it
        chunk: Chunk | None = None
        chunk_at = 0
        indexes: list[bytes] = []
        while True:
            at = cur.tell()
            head = fh.read(9)
            op, length = _HEAD.unpack(head) if len(head) == 9 else (-1, 0)
            damage = _record_damage(head, op, length, at, cur.left())
            if chunk is not None and (damage or op != _OP_MESSAGE_INDEX):
                yield from self._chunk_batch(chunk, indexes, chunk_at)
                chunk, indexes = None, []
            if damage:
                self.note_damage(*damage)
                break
            if first and op != _OP_HEADER:
                self.note_damage(f"first record has opcode {op:#x}, expected a header", "truncated")
                break
            first = False
            if op == _OP_DATA_END:
                cur.in_data = False
                body = self._body(cur, at, op, length, limit)
                (declared_crc,) = _U32.unpack_from(body, 0) if len(body) >= 4 else (0,)
                if declared_crc and cur.crc_known and declared_crc != cur.crc:
                    self.note_damage("data section CRC mismatch", "crc_mismatch")
                continue
            cur.count(head)
            if op == _OP_FOOTER:
                self._body(cur, at, op, length, limit)
                self._met_footer[self._file_index] = True
                self._after_footer(cur, at)
                break
            if op == _OP_CHUNK:
                if loose[0]:
                    yield _batch(loose)
                    loose = ([], [], [])
                chunk, chunk_at = self._read_chunk(cur, at, length), at
            elif op == _OP_MESSAGE_INDEX and chunk is not None:
                indexes.append(self._body(cur, at, op, length, limit))
            elif op == _OP_MESSAGE:
                if self._message(cur, at, length, limit, loose) and len(loose[0]) >= BATCH:
                    yield _batch(loose)
                    loose = ([], [], [])
            elif op == _OP_METADATA and length > MAX_METADATA_BYTES:
                cur.skip(length)
                if "metadata_skipped" not in self.flags:
                    self.flags.append("metadata_skipped")
            elif op in (_OP_HEADER, _OP_SCHEMA, _OP_CHANNEL, _OP_METADATA, _OP_STATISTICS):
                body = self._body(cur, at, op, length, limit)
                try:
                    self._small_record(op, body)
                except (struct.error, UnicodeDecodeError, ValueError, McapError):
                    self.flags.append("corrupt_record")
            else:  # attachments, indexes, summary offsets, unknown opcodes: not needed
                cur.skip(length)
        if loose[0]:
            yield _batch(loose)

    def _body(self, cur: _Cursor, at: int, op: int, length: int, limit: int) -> bytes:
        """A needed record's body; b"" (and the damage noted) when it is longer than ``limit``."""
        if length > limit:
            self._refuse(cur, at, op, length, length, limit)
            return b""
        return cur.read(length)

    def _refuse(self, cur: _Cursor, at: int, op: int, length: int, rest: int, limit: int) -> None:
        """Note a record longer than ``limit`` as damage and seek past its ``rest`` bytes."""
        self.note_damage(
            f"the record at offset {at} (opcode {op:#04x}) declares {length} bytes, more "
            f"than {limit}: skipped unread (set PRESHAPE_MAX_CHUNK_BYTES to allow more)",
            "oversized_record",
        )
        cur.skip(rest)

    def _message(
        self,
        cur: _Cursor,
        at: int,
        length: int,
        limit: int,
        loose: tuple[list[int], list[int], list[bytes]],
    ) -> bool:
        """Add one message record outside chunks to ``loose`` (False when it was not added).

        A message on a channel the caller does not want is added with empty data, its body
        sought past (issue 29 class 17: one 1 GiB message on an unmapped topic cost 2.25 GB).
        """
        if length < _MSG.size:
            cur.read(length)
            self.flags.append("corrupt_record")
            return False
        cid, _seq, log_time, _pub = _MSG.unpack(cur.read(_MSG.size))
        key = self._key(cid)
        channel = self.channels.get(key)
        rest = length - _MSG.size
        if channel is not None and self.wanted is not None and not self.wanted(channel):
            cur.skip(rest)
            data = b""
        elif length > limit:
            self._refuse(cur, at, _OP_MESSAGE, length, rest, limit)
            return False
        else:
            data = cur.read(rest)
        loose[0].append(key)
        loose[1].append(log_time)
        loose[2].append(data)
        return True

    def _read_chunk(self, cur: _Cursor, at: int, length: int) -> Chunk | None:
        """A chunk record, its sizes checked on its fixed fields before its records are read
        (issue 12: a chunk declaring 500 MiB; issue 29 class 17: a record declaring 6 GiB);
        None (and the chunk reported skipped, its records sought past) when they cannot be."""
        fixed = 8 + 8 + 8 + 4 + 4
        if length < fixed + 8:
            cur.skip(length)
            self._skip_chunk(at, f"a chunk record of {length} bytes is shorter than its fields")
            return None
        start, end, size, crc, n = struct.unpack("<QQQII", cur.read(fixed))
        if n > length - fixed - 8:
            cur.skip(length - fixed)
            self._skip_chunk(at, "its compression name runs past the record")
            return None
        name = cur.read(n)
        (records_length,) = struct.unpack("<Q", cur.read(8))
        rest = length - fixed - n - 8
        try:
            if records_length > rest:
                raise _ChunkError("chunk records run past the record")
            compression = name.decode("utf-8")
            _check_chunk_size(size, records_length, compression, chunk_limits())
        except (_ChunkError, UnicodeDecodeError) as exc:
            cur.skip(rest)
            self._skip_chunk(at, f"{type(exc).__name__}: {exc}")
            return None
        data = cur.read(records_length)
        cur.skip(rest - records_length)
        return Chunk(
            compression=compression,
            data=data,
            message_start_time=start,
            message_end_time=end,
            uncompressed_crc=crc,
            uncompressed_size=size,
        )

    def _after_footer(self, cur: _Cursor, at: int) -> None:
        """The closing magic must follow the footer and end the file (issue 29 class 12: a
        second MCAP file appended to the first was lost without a word)."""
        end = cur.tell()
        magic = cur.fh.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            self.note_damage(
                f"the footer at offset {at} is not followed by the closing magic", "truncated"
            )
            return
        left = cur.left()
        if left > 0:
            appended = cur.fh.read(len(MCAP_MAGIC)) == MCAP_MAGIC
            what = "another MCAP file appended: its messages" if appended else "they"
            self._trailing[self._file_index] = True
            self.note_damage(
                f"{left} bytes after the closing magic, from offset {end + len(MCAP_MAGIC)} "
                f"({what} are not read)",
                "trailing_bytes",
            )

    def _small_record(self, op: int, body: bytes) -> None:
        if op == _OP_SCHEMA:
            self._schema_record(body, 0)
        elif op == _OP_CHANNEL:
            self._channel_record(body, 0)
        elif op == _OP_METADATA:
            record = Metadata.read(ReadDataStream(io.BytesIO(body)))
            self.metadata[record.name] = dict(record.metadata)
        elif op == _OP_STATISTICS:
            # the summary's statistics, met by streaming: they declare this file's counts
            # when its summary cannot be read from the end (no footer there, or an appended
            # file's)
            stats = Statistics.read(ReadDataStream(io.BytesIO(body)))
            self._streamed[self._file_index] = dict(stats.channel_message_counts)


def _footer_flag(no_footer: bool, counts: dict[int, int] | None) -> str | None:
    """``no_footer``, else ``no_summary`` when a file declares no counts, else None."""
    if no_footer:
        return "no_footer"
    return "no_summary" if counts is None else None


def _record_damage(head: bytes, op: int, length: int, at: int, left: int) -> tuple[str, str] | None:
    """What is wrong with a record head read at offset ``at`` (``left`` bytes after it)."""
    if len(head) < 9:
        return "record stream ends without a footer (file truncated)", "truncated"
    if op == 0:
        zeros = " (zero bytes from there: a zero-filled region?)" if not any(head) else ""
        return f"opcode 0 at offset {at} is no MCAP record{zeros}", "corrupt_record"
    if length > left:  # issue 12: never read (allocate) past the file
        return (
            f"the record at offset {at} (opcode {op:#04x}) of {length} bytes runs past the end "
            f"of the file ({left} bytes left; truncated?)",
            "truncated",
        )
    return None


@dataclass(frozen=True)
class _Summary:
    """What a file's summary gave: ``status`` ``ok`` (statistics read), ``no_footer`` (the
    file does not end in a footer and the magic), ``no_summary`` (a footer, no statistics) or
    ``bad_summary`` (a footer whose summary does not parse); the statistics' counts per
    channel id, and the topics of the summary's channel records."""

    status: str
    counts: dict[int, int] | None = None
    topics: dict[int, str] = field(default_factory=dict)


#: the records a summary section holds: schemas, channels, chunk, attachment and metadata
#: indexes, statistics, summary offsets, and private records (opcodes 0x80 and up)
_SUMMARY_OPS = frozenset({_OP_SCHEMA, _OP_CHANNEL, 0x08, 0x0A, _OP_STATISTICS, 0x0D, 0x0E}) | (
    frozenset(range(0x80, 0x100))
)


def _read_summary(fh: BinaryIO, size: int, limit: int) -> _Summary:
    """The summary section found from the footer at the end of the file.

    It must lie between the magic and the footer, and its records must be summary records
    that tile it exactly (a footer or a message inside it is another file's: two files
    concatenated, issue 29 class 12). Only the Channel and Statistics records are read, each
    at most ``limit`` bytes; the others (chunk and attachment indexes, summary offsets) are
    sought past, and opcode 0 (a zero-filled region) ends it at once.
    """
    if size < len(MCAP_MAGIC) + _TAIL:
        return _Summary("no_footer")
    footer_at = size - _TAIL
    fh.seek(footer_at)
    tail = fh.read(_TAIL)
    op, length, start, _offsets, _crc = _FOOTER.unpack_from(tail, 0)
    if tail[_FOOTER.size :] != MCAP_MAGIC or op != _OP_FOOTER or length != _FOOTER.size - 9:
        return _Summary("no_footer")
    if start == 0:
        return _Summary("no_summary")
    if not len(MCAP_MAGIC) <= start <= footer_at:
        return _Summary("bad_summary")
    counts: dict[int, int] | None = None
    topics: dict[int, str] = {}
    pos = start
    fh.seek(start)
    try:
        while pos < footer_at:
            head = fh.read(9)
            if len(head) < 9:
                return _Summary("bad_summary")
            op, length = _HEAD.unpack(head)
            pos += 9
            if op not in _SUMMARY_OPS or length > footer_at - pos:
                return _Summary("bad_summary")
            if op in (_OP_CHANNEL, _OP_STATISTICS):
                if length > limit:
                    return _Summary("bad_summary")
                body = fh.read(length)
                if op == _OP_CHANNEL:
                    cid, _sid = struct.unpack_from("<HH", body, 0)
                    (n,) = _U32.unpack_from(body, 4)
                    topics[cid] = body[8 : 8 + n].decode("utf-8")
                else:
                    stats = Statistics.read(ReadDataStream(io.BytesIO(body)))
                    counts = dict(stats.channel_message_counts)
            else:
                fh.seek(length, io.SEEK_CUR)
            pos += length
    except (struct.error, UnicodeDecodeError, ValueError, McapError):
        return _Summary("bad_summary")
    if counts is None:
        return _Summary("no_summary", None, topics)
    return _Summary("ok", counts, topics)


def _check_chunk_size(size: int, compressed: int, compression: str, limits: ChunkLimits) -> None:
    """Refuse a chunk whose declared size no real chunk has, before anything is allocated
    (issue 12: a chunk declaring 500 MiB inside a 16 KB file took 18 s and 655 MB); the limits
    are :mod:`ingest.limits`', the same for every reader. ``compressed`` is the length of its
    records as stored: more than the limit is refused too (they would be read whole)."""
    refusal = limits.refusal(size, compressed if compression else None)
    if refusal is None and compressed > limits.max_bytes:
        refusal = (
            f"holds {compressed} bytes of records, more than {limits.max_bytes} "
            "(set PRESHAPE_MAX_CHUNK_BYTES to allow more)"
        )
    if refusal is not None:
        raise _ChunkError(refusal)


def _merged(batches: Iterator[Batch]) -> Iterator[Batch]:
    """Consecutive batches of fewer than :data:`BATCH` messages joined, in order, up to about
    that many: the caller's cost per batch (routing, a gather per stream) is then paid once
    per :data:`BATCH` messages, however small the chunks (issue 29 class 20)."""
    held: list[Batch] = []
    count = 0
    for batch in batches:
        if len(batch[0]) >= BATCH and not held:
            yield batch
            continue
        held.append(batch)
        count += len(batch[0])
        if count >= BATCH:
            yield _join(held)
            held, count = [], 0
    if held:
        yield _join(held)


def _join(batches: list[Batch]) -> Batch:
    if len(batches) == 1:
        return batches[0]
    raws = Raws()
    for _, _, more in batches:
        raws.extend(more)
    return (
        np.concatenate([b[0] for b in batches]),
        np.concatenate([b[1] for b in batches]),
        raws,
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
#: (:func:`_walk`)
Scan = tuple[int, int, int, "NDArray", "NDArray", "NDArray", "NDArray", "NDArray", "NDArray"]


#: chunks of at most this many bytes are walked (:func:`_walk`) without looking at their index:
#: a few records, for which numpy's cost per call (about 100 us a chunk) exceeds the walk's
_SMALL_CHUNK = 1536

#: what a non-zero error code of :func:`_walk` means
_WALK_ERRORS = {
    1: "a record header runs past the chunk end",
    2: "a record runs past the chunk end",
    3: "a message record shorter than its fixed fields",
    4: "a message log time beyond the int64 range",
    5: "more than 65536 records that are not messages (a writer puts a few in a chunk)",
}
#: records other than messages that one chunk may hold before the walk calls it damage (error
#: 5): a writer puts a chunk's few schema and channel records in it (and a reader skips the
#: rare record it does not know), so a chunk of millions of them is crafted, and walking them
#: one loop turn each would cost seconds per chunk (a zero-filled run counts once)
_MAX_OTHER_RECORDS = 1 << 16
#: a run of zero bytes (empty records of opcode 0, as the walk reads them)
_ZEROS = re.compile(rb"\x00+")


def _walk(data: bytes, base: int) -> Scan:
    """Walk the records of a decompressed chunk (opcode u8, length u64, body), one by one.

    Returns ``(n, m, err, cids, times, offsets, lengths, others, other_ops)``: the ``n``
    messages' channel ids (``base | id``), log times, and the offsets and lengths of their data
    in ``data``; the body positions and opcodes of the ``m`` schema and channel records; an
    error code (:data:`_WALK_ERRORS`, 0 when every record fitted). Message index and other
    records are stepped over; the walk stops at the first error. A run of zeros (a zero-filled
    region) is stepped over nine bytes at a time in one regular-expression match, not one loop
    turn per empty record.

    Used for small chunks and for every chunk whose message indexes do not place its messages
    exactly (:func:`_scan_indexed`: none, wrong, or damage). Why not a compiled walk or the
    ``mcap`` package's reader (measured on the smoke study's two per-session files, 410 k
    messages in 63 chunks, 47 MB decompressed, issue 30): this loop walks 2.6 M messages/s of
    CPU (0.16 s), the numba walk that preceded it (``mcap_walk.scan_chunk``) 31 M/s, but it
    set up numba in each process that needed it (0.3 s) and was a second chunk splitter that
    had to agree with this one; ``mcap``'s ``StreamReader`` reads 259 k/s, builds a record
    object per message and raises its own errors, not the damage codes above. Read with their
    indexes turned off, those files give 1.9 M messages/s through the reader (6.7 M/s with the
    compiled walk, 5.5 M/s through the indexes) and ingest in 1.67 s of CPU against 1.63 s
    with their indexes, the same tables. Index-less chunks are rare (every writer the project
    knows writes message indexes). Records that are not messages are bounded per chunk
    (:data:`_MAX_OTHER_RECORDS`, error 5), so a chunk crafted of millions of empty records costs
    no more than its messages would: without the bound, such a chunk walked at about 20 MB/s (a
    256 MiB chunk, the largest allowed, in 13 s).
    """
    end = len(data)
    cids: list[int] = []
    times: list[int] = []
    offsets: list[int] = []
    lengths: list[int] = []
    others: list[int] = []
    other_ops: list[int] = []
    head, message, zeros = _HEAD.unpack_from, _MSG.unpack_from, _ZEROS.match
    err = 0
    pos = 0
    budget = _MAX_OTHER_RECORDS
    while pos < end:
        if end - pos < 9:
            err = 1
            break
        op, length = head(data, pos)
        body = pos + 9
        if length > end - body:
            err = 2
            break
        if op == _OP_MESSAGE:
            if length < 22:
                err = 3
                break
            cid, _seq, log_time, _pub = message(data, body)
            if log_time >= _INT64_END:
                err = 4
                break
            cids.append(base | cid)
            times.append(log_time)
            offsets.append(body + 22)
            lengths.append(length - 22)
            pos = body + length
            continue
        budget -= 1
        if budget < 0:
            err = 5
            break
        if op in (_OP_SCHEMA, _OP_CHANNEL):
            others.append(body)
            other_ops.append(op)
        elif op == 0 and length == 0:
            run = zeros(data, pos)
            assert run is not None  # nine zero bytes at pos
            pos += 9 * ((run.end() - pos) // 9)
            continue
        pos = body + length

    def array(values: list[int]) -> NDArray[np.int64]:
        return np.array(values, dtype=np.int64)

    return (
        len(cids),
        len(others),
        err,
        array(cids),
        array(times),
        array(offsets),
        array(lengths),
        array(others),
        array(other_ops),
    )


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
            if length > stop - at or op in (_OP_MESSAGE, 0):
                # a record across the next listed one, an unlisted message, or zeros (left
                # to _walk, which steps over a run of zeros at once, not nine bytes a turn)
                return None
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
