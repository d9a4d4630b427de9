"""Salvage of ROS 1 bags whose index is gone: scan the records from the start.

A ROS 1 bag keeps its index (connection and chunk info records) at the end, so a recording cut
short (killed recorder, truncated copy) cannot be opened by an indexed reader. The records
before the damage are still whole: ``header_len, header, data_len, data``, the header being
``len, name=value`` fields with an ``op`` byte. Chunks (op 5, ``none``/``bz2``/``lz4``) hold
connection records (op 7: topic, type, message definition) and message data records (op 2:
connection id and time). This scanner reads them in file order until the bytes end or stop
making sense; a chunk that does not decompress is skipped and reported.

Why not rosbags' ``rosbag1.Reader``: it opens a bag by its index (the bag header's
``index_pos``, then the connection and chunk-info records), so a bag without one is refused as
a whole (``ReaderError``, nothing read) rather than read up to the damage; rosbags has no
scan-from-the-start mode. Indexed bags are still read by rosbags
(:mod:`ingest.readers.rosbag_readers`); this scan runs only where the index is gone.
"""

from __future__ import annotations

import bz2
import struct
from typing import TYPE_CHECKING, Any

import lz4.frame

from preshape.ingest.limits import chunk_limits
from preshape.ingest.typestores import normalize_type

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator
    from io import BufferedReader

__all__ = ["BagScan", "bounded_chunks"]

_OP_MSG, _OP_BAG_HEADER, _OP_CHUNK, _OP_CONNECTION = 0x02, 0x03, 0x05, 0x07
_U32 = struct.Struct("<I")


def _check_declared(compression: str, size: int, compressed: int) -> None:
    """Refuse a chunk over the readers' limits (:mod:`ingest.limits`: its declared size, and
    for a compressed chunk that size against its compressed bytes) before it is inflated."""
    refusal = chunk_limits().refusal(size, None if compression == "none" else compressed)
    if refusal is not None:
        raise _ScanError(refusal)


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    """A chunk's records, never more than the ``size`` its header declares (plus one byte, to
    see a lie): a compressed chunk cannot grow past what was checked (issue 12). A second
    compressed stream after the first (``bz2.decompress`` would inflate it too) is a lie as
    well: the chunk then holds more than it declares. A stream that does not decompress is
    this chunk's fault, said so (never a topic's)."""
    _check_declared(compression, size, len(data))
    if compression == "none":
        out = data
    elif compression in ("bz2", "lz4"):
        dec = bz2.BZ2Decompressor() if compression == "bz2" else lz4.frame.LZ4FrameDecompressor()
        try:
            out = dec.decompress(data, max_length=size + 1)
        except (OSError, RuntimeError, ValueError, EOFError) as exc:
            raise _ScanError(f"chunk's {compression} data do not decompress ({exc})") from None
        if len(out) > size or (len(out) == size and not dec.eof):
            raise _ScanError(f"chunk's {compression} data inflate past the {size} bytes declared")
        if dec.eof and dec.unused_data:
            raise _ScanError(f"chunk holds more {compression} data after its stream ends")
    else:
        raise _ScanError(f"unknown chunk compression {compression!r}")
    if len(out) != size:
        raise _ScanError(f"chunk holds {len(out)} bytes, its header declares {size}")
    return out


class ChunkBoundError(Exception):
    """An indexed bag's chunk declares more than may be read (the message says what)."""


def bounded_chunks(fh: BufferedReader, file_size: int, chunks: dict[int, Any]) -> dict[int, Any]:
    """rosbags' chunk table of an indexed bag, each chunk's decompressor bounded by its header.

    rosbags inflates a chunk with ``bz2.decompress``/``lz4.frame.decompress``, which grow to
    whatever the data expand to (a 16 KB chunk can claim hundreds of MiB). Each chunk record's
    own header is read here (``compression``, ``size``): a declared size over the limit, or
    data running past the file, is refused before anything is read; the decompressor that
    replaces rosbags' stops one byte past the declared size and refuses a chunk that lies.

    Args:
        fh: the bag file.
        file_size: its size in bytes.
        chunks: ``rosbags.rosbag1.Reader.chunks`` (position → ``Chunk(datasize, datapos,
            decompressor)``).

    Raises:
        ChunkBoundError: a chunk header that cannot be read, or sizes that cannot be.
    """
    out: dict[int, Any] = {}
    for pos, chunk in chunks.items():
        try:
            fh.seek(pos)
            head = _record_head(fh.read, file_size)
            if head is None:
                raise _ScanError("header cut short")
            fields = head[0]
            compression = fields.get("compression", b"").decode("ascii", "replace")
            (size,) = _U32.unpack(fields["size"]) if len(fields.get("size", b"")) == 4 else (-1,)
            if size < 0:
                raise _ScanError("chunk header has no 4-byte size field")
            _check_declared(compression, size, chunk.datasize)
            if chunk.datapos + chunk.datasize > file_size:
                raise _ScanError(
                    f"chunk data of {chunk.datasize} bytes run past the end of the file"
                )
        except (_ScanError, OSError) as exc:
            raise ChunkBoundError(f"chunk at byte {pos}: {exc}") from None

        def inflate(
            data: bytes, compression: str = compression, size: int = size, pos: int = pos
        ) -> bytes:
            try:
                return _decompress(compression, data, size)
            except _ScanError as exc:
                raise ChunkBoundError(f"chunk at byte {pos}: {exc}") from None

        out[pos] = chunk._replace(decompressor=inflate)
    return out


class _ScanError(Exception):
    """The bytes stop being records."""


def _fields(header: bytes) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    pos = 0
    while pos < len(header):
        if pos + 4 > len(header):
            raise _ScanError("header field length runs past the header")
        (n,) = _U32.unpack_from(header, pos)
        field = header[pos + 4 : pos + 4 + n]
        if len(field) != n or b"=" not in field:
            raise _ScanError("malformed header field")
        name, _, value = field.partition(b"=")
        out[name.decode("ascii", "replace")] = value
        pos += 4 + n
    return out


def _record_head(read: Callable[[int], bytes], limit: int) -> tuple[dict[str, bytes], int] | None:
    """The header fields of the record at the current position and its data length (None
    where the bytes end cleanly); raises :class:`_ScanError` on damage."""
    head = read(4)
    if not head:
        return None
    if len(head) < 4:
        raise _ScanError("record cut short")
    (n,) = _U32.unpack(head)
    if n > limit:
        raise _ScanError(f"header of {n} bytes is longer than the file")
    header = read(n)
    size = read(4)
    if len(header) < n or len(size) < 4:
        raise _ScanError("record cut short")
    (m,) = _U32.unpack(size)
    if m > limit:
        raise _ScanError(f"data of {m} bytes is longer than the file")
    return _fields(header), m


def _records(read: Callable[[int], bytes], limit: int) -> Iterator[tuple[dict[str, bytes], bytes]]:
    """``(header fields, data)`` until the bytes end; raises :class:`_ScanError` on damage."""
    while (head := _record_head(read, limit)) is not None:
        fields, m = head
        data = read(m)
        if len(data) < m:
            raise _ScanError("record cut short")
        yield fields, data


class BagScan:
    """Scan a ROS 1 bag file; connections are reported to ``on_connection`` as they appear.

    Args:
        fh: the bag, positioned after the ``#ROSBAG V2.0`` line.
        size: file size (bounds record lengths).
        on_connection: called with ``(id, topic, msgtype, definition)``.
    """

    def __init__(
        self,
        fh: BufferedReader,
        size: int,
        on_connection: Callable[[int, str, str, str], None],
    ) -> None:
        self.fh = fh
        self.size = size
        self.on_connection = on_connection
        self.damage: list[tuple[str, str]] = []  # (message, flag)

    def _connection(self, fields: dict[str, bytes], data: bytes) -> None:
        (cid,) = _U32.unpack(fields["conn"])
        conn = _fields(data)
        topic = fields.get("topic", conn.get("topic", b"")).decode("utf-8")
        msgtype = normalize_type(conn.get("type", b"").decode("utf-8"))
        definition = conn.get("message_definition", b"").decode("utf-8")
        self.on_connection(cid, topic, msgtype, definition)

    def _inner(self, fields: dict[str, bytes], data: bytes) -> tuple[int, int, bytes] | None:
        op = fields.get("op", b"\x00")[:1]
        if op == bytes([_OP_CONNECTION]):
            self._connection(fields, data)
        elif op == bytes([_OP_MSG]):
            (cid,) = _U32.unpack(fields["conn"])
            sec, nsec = struct.unpack("<II", fields["time"])
            return cid, sec * 1_000_000_000 + nsec, data
        return None

    def messages(self) -> Iterator[tuple[int, int, bytes]]:
        """``(connection id, time ns, data)`` in file order, up to the damage."""
        start = self.fh.tell()  # records are contiguous: each starts where the last ended
        try:
            for fields, data in _records(self.fh.read, self.size):
                pos, start = start, self.fh.tell()
                op = fields.get("op", b"\x00")[:1]
                if op == bytes([_OP_CHUNK]):
                    compression = fields.get("compression", b"none").decode("ascii", "replace")
                    try:
                        (size,) = _U32.unpack(fields["size"])
                        raw = _decompress(compression, data, size)
                        inner = list(_records(_Cursor(raw).read, len(raw)))
                    except Exception as exc:  # bz2, lz4 or records that do not parse
                        self.damage.append(
                            (f"the chunk at byte {pos} was skipped ({exc})", "corrupt_chunk")
                        )
                        continue
                    for inner_fields, inner_data in inner:
                        item = self._inner(inner_fields, inner_data)
                        if item is not None:
                            yield item
                else:
                    item = self._inner(fields, data)
                    if item is not None:
                        yield item
        except (_ScanError, KeyError, struct.error, UnicodeDecodeError) as exc:
            self.damage.append((f"scan stopped: {exc}", "truncated"))


class _Cursor:
    def __init__(self, data: bytes) -> None:
        self.data = data
        self.pos = 0

    def read(self, n: int) -> bytes:
        out = self.data[self.pos : self.pos + n]
        self.pos += len(out)
        return out
