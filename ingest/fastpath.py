"""Batch decoding of fixed-layout messages with numpy, falling back to rosbags per message.

Deserialising every message through rosbags' generated Python costs about 10 µs each; at 450 Hz
on six topics that dominates an ingest. Most contract messages (PoseStamped, JointState with
constant names, Bool, Joy, Intention) have, within a topic, the same byte layout in every
message: only numbers change, while strings and sequence lengths repeat. So messages of equal
length are stacked into one ``(k, length)`` uint8 array and the wanted fields are read as
strided views.

The layout of a group is found by walking its first message against the type definition (CDR
alignment or the packed ROS 1 layout) and recording where every number lies and which bytes
(CDR header, string lengths and characters, sequence counts) must repeat. Every other message
of the group is checked against those bytes in one vectorised comparison; a message that
differs starts a new group, and whatever cannot be walked (big-endian CDR, a length that does
not add up, an unsupported type) is decoded by rosbags. A walked layout must end exactly at the
message length (CDR: up to 3 bytes of final padding), which rejects a wrong walk.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from rosbags.interfaces import Nodetype

from preshape.ingest.errors import IngestError
from preshape.ingest.readers.raws import as_raws

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    from numpy.typing import NDArray
    from rosbags.interfaces.typing import BaseDesc, NameDesc
    from rosbags.typesys.store import Typestore

__all__ = ["FieldPath", "decode_fields", "is_string_array", "parse_path", "resolve_path"]

#: primitive name -> (numpy little-endian dtype, size in bytes)
_PRIMITIVES: dict[str, tuple[str, int]] = {
    "bool": ("u1", 1),
    "byte": ("u1", 1),
    "char": ("u1", 1),
    "int8": ("i1", 1),
    "uint8": ("u1", 1),
    "int16": ("<i2", 2),
    "uint16": ("<u2", 2),
    "int32": ("<i4", 4),
    "uint32": ("<u4", 4),
    "int64": ("<i8", 8),
    "uint64": ("<u8", 8),
    "float32": ("<f4", 4),
    "float64": ("<f8", 8),
}
_MAX_TEMPLATES = 8


@dataclass(frozen=True)
class FieldPath:
    """A field of a message: attribute names, and an element index for array fields.

    ``pose.position.x`` is ``FieldPath(("pose", "position", "x"), None)``; ``buttons[0]`` is
    ``FieldPath(("buttons",), 0)``.
    """

    attrs: tuple[str, ...]
    index: int | None = None

    @property
    def key(self) -> str:
        """Dotted name of the field (without the index), as the layout records it."""
        return ".".join(self.attrs)

    def __str__(self) -> str:
        return self.key if self.index is None else f"{self.key}[{self.index}]"


def parse_path(text: str) -> FieldPath:
    """Parse ``a.b.c`` or ``a.b[3]``.

    Raises:
        IngestError: the text is not a field path.
    """
    raw = text.strip()
    index: int | None = None
    if raw.endswith("]"):
        head, _, idx = raw[:-1].partition("[")
        if not idx.isdigit():
            raise IngestError(f"field path {text!r}: index must be a non-negative integer")
        raw, index = head, int(idx)
    attrs = tuple(raw.split("."))
    if not attrs or not all(a.isidentifier() for a in attrs):
        raise IngestError(f"field path {text!r}: expected names separated by dots")
    return FieldPath(attrs, index)


def resolve_path(store: Typestore, msgtype: str, path: FieldPath) -> str:
    """Check that ``path`` names a numeric or boolean field of ``msgtype``; return its type.

    Raises:
        IngestError: a name along the path does not exist (the message lists the fields that
            do), or the path ends on a message, a string, or an array without an index.
    """
    typename = msgtype
    desc: tuple = (Nodetype.NAME, msgtype)
    for depth, attr in enumerate(path.attrs):
        if desc[0] != Nodetype.NAME:
            raise IngestError(
                f"field {path}: {'.'.join(path.attrs[:depth])} of {msgtype} is not a message"
            )
        typename = desc[1]
        fields = dict(store.fielddefs[typename][1])
        if attr not in fields:
            raise IngestError(
                f"field {path}: {typename} has no field {attr!r} (fields: {sorted(fields)})"
            )
        desc = fields[attr]
    if desc[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        if path.index is None:
            raise IngestError(f"field {path} of {msgtype} is an array: give an index, e.g. [0]")
        desc = desc[1][0]
    elif path.index is not None:
        raise IngestError(f"field {path} of {msgtype}: {path.key} is not an array")
    if desc[0] != Nodetype.BASE or desc[1][0] not in _PRIMITIVES:
        raise IngestError(f"field {path} of {msgtype} is not a number or bool")
    return desc[1][0]


def is_string_array(store: Typestore, msgtype: str, attr: str) -> bool:
    """Whether ``msgtype`` has a top-level field ``attr`` that is an array of strings."""
    desc = dict(store.fielddefs[msgtype][1]).get(attr)
    return (
        desc is not None
        and desc[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE)
        and desc[1][0][0] == Nodetype.BASE
        and desc[1][0][1][0] in {"string", "wstring"}
    )


@dataclass
class _Slot:
    offset: int
    dtype: str
    size: int
    count: int  # 1 for scalars, n for arrays and sequences


@dataclass
class _Layout:
    slots: dict[str, _Slot] = field(default_factory=dict)
    const: list[tuple[int, int]] = field(default_factory=list)


class _UnwalkableError(Exception):
    """The message does not fit the walker (fall back to the library)."""


class _Walker:
    """Walk one serialised message along its definition, recording the layout."""

    def __init__(self, raw: bytes, store: Typestore, encoding: str) -> None:
        self.raw = raw
        self.store = store
        self.cdr = encoding == "cdr"
        self.layout = _Layout()
        if self.cdr:
            if len(raw) < 4 or raw[0] != 0 or raw[1] != 1:
                raise _UnwalkableError("not little-endian CDR")
            self.layout.const.append((0, 4))
            self.pos = 4
        else:
            self.pos = 0

    def _align(self, size: int) -> None:
        if self.cdr and size > 1:
            rel = self.pos - 4
            self.pos = 4 + ((rel + size - 1) & -size)

    def _u32_const(self) -> int:
        self._align(4)
        if self.pos + 4 > len(self.raw):
            raise _UnwalkableError("length beyond the message")
        (value,) = struct.unpack_from("<I", self.raw, self.pos)
        self.layout.const.append((self.pos, self.pos + 4))
        self.pos += 4
        return value

    def _string(self) -> None:
        n = self._u32_const()
        if self.pos + n > len(self.raw):
            raise _UnwalkableError("string beyond the message")
        self.layout.const[-1] = (self.layout.const[-1][0], self.pos + n)
        self.pos += n

    def _primitive(self, key: str, basename: str, count: int) -> None:
        dtype, size = _PRIMITIVES[basename]
        if count:
            self._align(size)
        self.layout.slots[key] = _Slot(self.pos, dtype, size, count)
        self.pos += size * count
        if self.pos > len(self.raw):
            raise _UnwalkableError("field beyond the message")

    def _elements(self, key: str, sub: BaseDesc | NameDesc, count: int) -> None:
        if sub[0] == Nodetype.BASE:
            name = sub[1][0]
            if name in {"string", "wstring"}:
                for _ in range(count):
                    self._string()
            elif name in _PRIMITIVES:
                self._primitive(key, name, count)
            else:
                raise _UnwalkableError(f"unsupported primitive {name}")
        else:
            for i in range(count):
                self.message(sub[1], f"{key}[{i}].")

    def message(self, typename: str, prefix: str = "") -> None:
        for name, desc in self.store.fielddefs[typename][1]:
            key = prefix + name
            # testing desc[0] itself (not a copy) lets the checker narrow the descriptor's union
            if desc[0] == Nodetype.NAME:
                self.message(desc[1], key + ".")
            elif desc[0] == Nodetype.BASE:
                self._elements(key, desc, 1)
            elif desc[0] == Nodetype.ARRAY:
                sub, length = desc[1]
                self._elements(key, sub, length)
            else:
                count = self._u32_const()
                if count > len(self.raw):
                    raise _UnwalkableError("sequence count beyond the message")
                self._elements(key, desc[1][0], count)

    def finish(self) -> _Layout:
        end, n = self.pos, len(self.raw)
        if not (end == n or (self.cdr and end < n <= end + 3)):
            raise _UnwalkableError(f"layout ends at {end}, message has {n} bytes")
        return self.layout


def _walk(raw: bytes, store: Typestore, msgtype: str, encoding: str) -> _Layout | None:
    try:
        walker = _Walker(raw, store, encoding)
        walker.message(msgtype)
        return walker.finish()
    except (_UnwalkableError, struct.error, KeyError):
        return None


def _const_columns(layout: _Layout) -> NDArray[np.intp]:
    if not layout.const:
        return np.zeros(0, dtype=np.intp)
    return np.concatenate([np.arange(a, b) for a, b in layout.const])


def _read_slot(
    rows: NDArray[np.uint8], layout: _Layout, path: FieldPath
) -> NDArray[np.float64] | None:
    """Values of ``path`` in stacked rows, NaN where an index is past the array's end."""
    slot = layout.slots.get(path.key)
    if slot is None:
        return None
    idx = 0 if path.index is None else path.index
    if idx >= slot.count:
        return np.full(rows.shape[0], np.nan)
    start = slot.offset + idx * slot.size
    column = np.ascontiguousarray(rows[:, start : start + slot.size]).view(slot.dtype)[:, 0]
    return column.astype(np.float64)


def _values(msg: object, paths: Sequence[FieldPath]) -> list[float]:
    """Values of ``paths`` in a decoded message (NaN past an array's end)."""
    out = []
    for path in paths:
        # a field reached by name in a decoded message: its type is the message definition's
        value: Any = msg
        for attr in path.attrs:
            value = getattr(value, attr)
        if path.index is not None:
            seq = value  # a list or numpy array
            value = seq[path.index] if path.index < len(seq) else np.nan
        out.append(float(value))
    return out


def decode_fields(
    raws: Sequence[bytes],
    store: Typestore,
    msgtype: str,
    encoding: str,
    paths: Sequence[FieldPath],
    deserialize: Callable[[bytes], object],
    resolve: Callable[[object], Sequence[FieldPath]] | None = None,
) -> tuple[NDArray[np.float64], int]:
    """Decode ``paths`` of every message in ``raws``.

    Args:
        raws: serialised messages of one type (one topic), in order: ``bytes`` each, or
            :class:`~ingest.readers.raws.Raws` (views into the buffers they were read from).
        store: typestore holding ``msgtype``.
        msgtype: normalised type name.
        encoding: ``cdr`` or ``ros1``.
        paths: fields to read (validated with :func:`resolve_path`).
        deserialize: the library deserialiser for messages the fast path cannot take; it may
            raise (the caller wraps library errors into :class:`IngestError`).
        resolve: when the fields depend on the message (joints picked by name), gives the
            paths (as many as ``paths``) for a decoded message; it is asked once per group of
            messages with identical names, and once per message the library decodes.

    Returns:
        ``(values, n_library)``: values (len(raws), len(paths)) as float64 in the order of
        ``raws``, and how many messages needed the library.
    """
    messages = as_raws(raws)
    n = len(messages)
    out = np.empty((n, len(paths)), dtype=np.float64)
    if n == 0:
        return out, 0
    lengths = messages.lengths
    slow: list[int] = []
    for length in np.unique(lengths).tolist():
        pending = np.flatnonzero(lengths == length)
        rows = messages.rows(pending, length)
        templates = 0
        while len(pending):
            if templates == _MAX_TEMPLATES:
                slow.extend(pending.tolist())
                break
            templates += 1
            first = messages[int(pending[0])]
            layout = _walk(first, store, msgtype, encoding)
            if layout is None:
                slow.append(int(pending[0]))
                pending, rows = pending[1:], rows[1:]
                continue
            cols = _const_columns(layout)
            same = (rows[:, cols] == rows[0, cols]).all(axis=1) if len(cols) else None
            take = rows if same is None else rows[same]
            group_paths = paths if resolve is None else resolve(deserialize(first))
            columns = [_read_slot(take, layout, p) for p in group_paths]
            if any(c is None for c in columns):
                slow.extend(pending.tolist())
                break
            idx = pending if same is None else pending[same]
            for j, column in enumerate(columns):
                out[idx, j] = column
            if same is None:
                break
            pending, rows = pending[~same], rows[~same]
    for i in slow:
        msg = deserialize(messages[i])
        out[i] = _values(msg, paths if resolve is None else resolve(msg))
    return out, len(slow)
