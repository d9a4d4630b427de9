"""Byte templates of fixed-layout messages, filled for many messages at once.

A message whose strings and array lengths are fixed across a batch (one frame id, one set of
joint names, k buttons, N scores) has the same byte layout in every message: only the numbers
change. :class:`RowBuilder` lays that template out once, field by field, and fills all ``n``
messages as the rows of one ``(n, length)`` uint8 array, one numpy copy per field. This is what
makes recording millions of messages fast: serialising them one by one through rosbags'
generated code costs microseconds each.

Two encodings share the layout logic:

- ``"cdr"`` (ROS 2): little-endian XCDR1 with the 4-byte encapsulation header ``00 01 00 00``;
  every primitive is aligned to its own size relative to the first byte after that header;
  strings are a uint32 length that counts a terminating NUL, the bytes, then the NUL; a sequence
  is a uint32 count, then (only if non-empty) padding to the element alignment.
- ``"ros1"``: little-endian, no alignment, no header; strings are a uint32 length and the bytes
  without NUL; ``std_msgs/Header`` starts with ``uint32 seq`` and time is two uint32.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.datasets.errors import DatasetError

__all__ = ["CDR_HEADER", "Encoding", "RowBuilder", "numeric", "split_stamp"]

Encoding = Literal["cdr", "ros1"]


def numeric(values: ArrayLike, field: str) -> NDArray:
    """``values`` as an array of numbers (bool, int or float), unconverted otherwise.

    Every number a message carries comes through here, so strings (which numpy would parse
    silently into a float or int field), ragged lists and objects are a :class:`DatasetError`
    naming the field rather than a numpy ``ValueError`` or wrong bytes.

    Raises:
        DatasetError: ``values`` is not a rectangular array of numbers.
    """
    try:
        arr = np.asarray(values)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{field}: expected an array of numbers ({exc})") from None
    if arr.dtype.kind not in "biuf":
        raise DatasetError(f"{field}: expected numbers, got values of dtype {arr.dtype}")
    return arr


#: CDR encapsulation header: representation id CDR_LE, options 0.
CDR_HEADER = b"\x00\x01\x00\x00"

_NS_PER_S = 1_000_000_000


def split_stamp(stamp_ns: NDArray[np.int64], encoding: Encoding) -> tuple[NDArray, NDArray]:
    """Split nanosecond stamps into (sec, nanosec) as the encoding's time type stores them.

    Raises:
        DatasetError: a stamp is negative or its seconds overflow int32 (ROS 2's
            ``builtin_interfaces/Time``; ROS 1's ``time`` is uint32 on the wire, but rosbags
            reads it as int32, so both encodings keep to the common range: up to 2038).
    """
    stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
    if stamp_ns.size and stamp_ns.min() < 0:
        raise DatasetError(f"header.stamp: expected nanoseconds >= 0, got {stamp_ns.min()}")
    sec, nsec = np.divmod(stamp_ns, _NS_PER_S)
    if sec.size and sec.max() > 2**31 - 1:
        raise DatasetError(f"header.stamp: {sec.max()} s does not fit the {encoding} time field")
    return sec, nsec


class RowBuilder:
    """Lay out a fixed message template and fill ``n`` messages as rows of a uint8 array.

    Fields are appended in definition order; :meth:`build` returns the ``(n, length)`` bytes,
    each row one complete serialised message (with the CDR header for ``"cdr"``).
    """

    def __init__(self, n: int, encoding: Encoding) -> None:
        if encoding not in ("cdr", "ros1"):
            raise DatasetError(f"encoding: expected 'cdr' or 'ros1', got {encoding!r}")
        self.n = int(n)
        self.encoding: Encoding = encoding
        self._cdr = encoding == "cdr"
        self._pos = 0
        self._pending = bytearray()
        self._pending_at = 0
        self._parts: list[tuple[int, bytes | NDArray[np.uint8]]] = []

    # -- layout primitives ----------------------------------------------------------------------
    def _align(self, size: int) -> None:
        if self._cdr and (pad := -self._pos % size):
            self.const(bytes(pad))

    def const(self, data: bytes) -> None:
        """Bytes equal in every message (already aligned by the caller)."""
        if not self._pending:
            self._pending_at = self._pos
        self._pending += data
        self._pos += len(data)

    def _flush_const(self) -> None:
        if self._pending:
            self._parts.append((self._pending_at, bytes(self._pending)))
            self._pending = bytearray()

    def column(self, values: ArrayLike, dtype: str, field: str, width: int | None = None) -> None:
        """``width`` primitives of ``dtype`` per message (one per message if ``width`` is None).

        Args:
            values: shape ``(n,)`` or ``(n, width)``.
            dtype: little-endian numpy dtype string of the field (``"<f8"``, ``"<i4"``, ``"u1"``).
            field: field name for error messages.
            width: number of elements per message (fixed-size array or sequence body).
        """
        arr = numeric(values, field)
        want = (self.n,) if width is None else (self.n, width)
        if arr.shape != want:
            raise DatasetError(f"{field}: expected shape {want}, got {arr.shape}")
        if arr.size == 0:
            return
        dt = np.dtype(dtype)
        self._align(dt.itemsize)
        typed = np.ascontiguousarray(arr, dtype=dt)
        if dt.kind in "iu" and arr.dtype.kind in "iuf":
            with np.errstate(invalid="ignore"):
                exact = np.array_equal(typed, arr)
            if not exact:
                raise DatasetError(f"{field}: values must be integers that fit {dt.name}")
        data = typed.view(np.uint8).reshape(self.n, -1)
        self._flush_const()
        self._parts.append((self._pos, data))
        self._pos += data.shape[1]

    def const_scalar(self, value: int | float, dtype: str) -> None:
        """One primitive equal in every message."""
        dt = np.dtype(dtype)
        self._align(dt.itemsize)
        self.const(np.array(value, dtype=dt).tobytes())

    def string(self, text: str) -> None:
        """A string equal in every message."""
        raw = text.encode("utf-8")
        self._align(4)
        if self._cdr:
            self.const(np.uint32(len(raw) + 1).tobytes() + raw + b"\x00")
        else:
            self.const(np.uint32(len(raw)).tobytes() + raw)

    def sequence(self, count: int, item_align: int) -> None:
        """The count of a sequence; pads to ``item_align`` when the sequence is non-empty."""
        self.const_scalar(count, "<u4")
        if count:
            self._align(item_align)

    def primitive_sequence(self, values: NDArray, dtype: str, field: str) -> None:
        """A sequence of ``k`` primitives per message (``float64[]``, ``int32[]``, ...).

        Args:
            values: (n, k) the elements; every message has the same count k.
            dtype: little-endian numpy dtype string of the elements; its size is the alignment.
            field: field name for error messages.
        """
        if values.ndim != 2:
            raise DatasetError(f"{field}: expected shape ({self.n}, k), got {values.shape}")
        self.sequence(values.shape[1], np.dtype(dtype).itemsize)
        self.column(values, dtype, field, values.shape[1])

    def string_sequence(self, texts: list[str] | tuple[str, ...]) -> None:
        """A ``string[]`` equal in every message."""
        self.sequence(len(texts), 4)
        for text in texts:
            self.string(text)

    def header(self, stamp_ns: NDArray[np.int64], frame_id: str, seq: ArrayLike | None) -> None:
        """``std_msgs/Header``: ROS 1 ``seq``, the stamp, the frame id."""
        sec, nsec = split_stamp(stamp_ns, self.encoding)
        if self._cdr:
            self.column(sec, "<i4", "header.stamp.sec")
            self.column(nsec, "<u4", "header.stamp.nanosec")
        else:
            seq_arr = np.zeros(self.n, np.uint32) if seq is None else np.asarray(seq)
            self.column(seq_arr, "<u4", "header.seq")
            self.column(sec, "<u4", "header.stamp.secs")
            self.column(nsec, "<u4", "header.stamp.nsecs")
        self.string(frame_id)

    # -- output ---------------------------------------------------------------------------------
    @property
    def length(self) -> int:
        """Bytes per message laid out so far (without the CDR header)."""
        return self._pos

    def build(self) -> NDArray[np.uint8]:
        """The ``(n, length)`` uint8 array of serialised messages."""
        self._flush_const()
        head = len(CDR_HEADER) if self._cdr else 0
        out = np.empty((self.n, head + self._pos), dtype=np.uint8)
        if head:
            out[:, :head] = np.frombuffer(CDR_HEADER, dtype=np.uint8)
        for offset, part in self._parts:
            if isinstance(part, bytes):
                out[:, head + offset : head + offset + len(part)] = np.frombuffer(part, np.uint8)
            else:
                out[:, head + offset : head + offset + part.shape[1]] = part
        return out
