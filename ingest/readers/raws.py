"""Raw messages as views into the buffers they were read from, not one ``bytes`` each.

A decompressed MCAP chunk holds thousands of messages back to back. Slicing each into its own
``bytes`` object (and indexing lists of them to route messages to streams) cost about as
much as reading the whole file: a million small allocations per million messages. ``Raws``
keeps the chunk buffers and, per message, which buffer, the offset and the length, so routing
is numpy indexing and the fast path (:mod:`ingest.fastpath`) stacks messages of one length
into a ``(k, length)`` array, gathered from each buffer by one fancy index (:func:`rows_at`).
A single message is still available as ``bytes`` (``raws[i]``), for the messages the library
decodes.

Nothing here is compiled: a process that ingests an MCAP never dispatches numba (its first
dispatch sets up numba's registries, 0.3 s of every ingest process).

A stream that keeps a few messages from many chunks would keep every chunk alive; ``extend``
therefore copies the messages out into a buffer of their own once the buffers it holds are much
larger than the messages it refers to.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, overload

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import NDArray

__all__ = ["Raws", "as_raws", "gather_ranges", "rows_at"]

#: buffers held beyond this many bytes, and this many times the bytes referred to, are compacted
_PIN_BYTES = 8 << 20
_PIN_RATIO = 4
#: bytes gathered per block by :func:`gather_ranges` (its index takes 8 bytes per byte)
_GATHER_BLOCK = 1 << 22
#: :meth:`Raws.rows` slices messages one by one when its buffers hold fewer than this many each
_FEW_PER_BUFFER = 16


def gather_ranges(
    src: NDArray[np.uint8], starts: NDArray[np.int64], lengths: NDArray[np.int64]
) -> NDArray[np.uint8]:
    """The byte ranges ``src[starts[k] : starts[k] + lengths[k]]``, back to back.

    One fancy index per block of ranges holding about :data:`_GATHER_BLOCK` bytes (a range is
    never split), so the index stays a few tens of MB whatever the total. Every range must lie
    inside ``src`` (an ``IndexError`` otherwise, never a short copy).
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    starts = np.asarray(starts, dtype=np.int64)
    out = np.empty(int(lengths.sum()), dtype=np.uint8)
    if not out.size:
        return out
    if (starts < 0).any() or (starts + lengths > src.shape[0]).any():
        raise IndexError("a byte range runs outside its buffer")
    ends = np.cumsum(lengths)
    marks = np.searchsorted(ends, np.arange(_GATHER_BLOCK, int(ends[-1]), _GATHER_BLOCK), "right")
    bounds = [0, *np.unique(marks).tolist(), len(lengths)]
    pos = 0
    for lo, hi in itertools.pairwise(bounds):
        if hi <= lo:
            continue
        n = lengths[lo:hi]
        total = int(n.sum())
        # each byte's source: its range's start, plus its place in the block, less the
        # block bytes before its range
        first = np.repeat(starts[lo:hi] - (np.cumsum(n) - n), n)
        out[pos : pos + total] = src[first + np.arange(total)]
        pos += total
    return out


def rows_at(src: NDArray[np.uint8], offsets: NDArray[np.int64], length: int) -> NDArray[np.uint8]:
    """The ``length`` bytes at each of ``offsets`` in ``src``, stacked as ``(k, length)``.

    ``src`` is seen as one ``length``-byte item starting at every byte (a stride-1 view of
    ``V{length}`` items), and the items are gathered by one fancy index: a ``memcpy`` of
    ``length`` bytes each, twice as fast here as rows of a 2-D sliding window. Every row must
    lie inside ``src`` (an ``IndexError`` otherwise).
    """
    if length < 1 or not len(offsets):
        return np.empty((len(offsets), max(length, 0)), dtype=np.uint8)
    if src.shape[0] < length or int(offsets.min()) < 0:
        raise IndexError("a row runs outside its buffer")
    items = np.ndarray(
        (src.shape[0] - length + 1,), dtype=np.dtype((np.void, length)), buffer=src, strides=(1,)
    )
    return items[offsets].view(np.uint8).reshape(len(offsets), length)


_EMPTY = np.zeros(0, dtype=np.int64)


class Raws(Sequence[bytes]):
    """Messages in file order as ``(buffer, offset, length)`` triples (see the module docstring).

    Args:
        buffers: the buffers the messages lie in.
        which: per message, the index of its buffer in ``buffers``.
        offsets: per message, its first byte in its buffer.
        lengths: per message, its length in bytes.
    """

    __slots__ = (
        "_buffers",
        "_count",
        "_held",
        "_index",
        "_lengths",
        "_offsets",
        "_pending",
        "_ref",
        "_which",
    )

    def __init__(
        self,
        buffers: Sequence[bytes] = (),
        which: NDArray[np.int64] | None = None,
        offsets: NDArray[np.int64] | None = None,
        lengths: NDArray[np.int64] | None = None,
    ) -> None:
        self._buffers: list[bytes] = list(buffers)
        #: buffer position by the buffer's identity (a buffer appended twice is held once)
        self._index = {id(b): i for i, b in enumerate(self._buffers)}
        self._which = _EMPTY if which is None else which
        self._offsets = _EMPTY if offsets is None else offsets
        self._lengths = _EMPTY if lengths is None else lengths
        #: pieces appended by ``extend`` and not yet concatenated: (which, offsets, lengths)
        self._pending: list[tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]] = []
        #: bytes of the buffers held, and of the messages referred to
        self._held = sum(len(b) for b in self._buffers)
        self._ref = int(self._lengths.sum())
        #: messages held, pending pieces included: ``len`` is asked on every ``extend`` of a
        #: stream, and summing the pieces then was quadratic in chunks (issue 29 class 20)
        self._count = len(self._lengths)

    @classmethod
    def of(cls, buffer: bytes, offsets: NDArray[np.int64], lengths: NDArray[np.int64]) -> Raws:
        """Messages that all lie in one buffer."""
        return cls([buffer], np.zeros(len(offsets), dtype=np.int64), offsets, lengths)

    @classmethod
    def from_list(cls, datas: Sequence[bytes]) -> Raws:
        """Messages given one ``bytes`` each (readers that get them one at a time)."""
        if isinstance(datas, Raws):
            return datas
        lengths = np.fromiter(map(len, datas), dtype=np.int64, count=len(datas))
        offsets = np.zeros(len(datas), dtype=np.int64)
        if len(datas) > 1:
            np.cumsum(lengths[:-1], out=offsets[1:])
        return cls.of(b"".join(datas), offsets, lengths)

    # ---- the arrays, with appended pieces folded in ------------------------------------------
    def _settle(self) -> None:
        if self._pending:
            self._which = np.concatenate([self._which, *(p[0] for p in self._pending)])
            self._offsets = np.concatenate([self._offsets, *(p[1] for p in self._pending)])
            self._lengths = np.concatenate([self._lengths, *(p[2] for p in self._pending)])
            self._pending = []

    @property
    def lengths(self) -> NDArray[np.int64]:
        """Per message, its length in bytes."""
        self._settle()
        return self._lengths

    def __len__(self) -> int:
        return self._count

    @overload
    def __getitem__(self, index: int) -> bytes: ...

    @overload
    def __getitem__(self, index: slice) -> Raws: ...

    def __getitem__(self, index: int | slice) -> bytes | Raws:
        self._settle()
        if isinstance(index, slice):
            return self.take(np.arange(len(self._lengths))[index])
        b = int(self._which[index])
        o = int(self._offsets[index])
        return bytes(self._buffers[b][o : o + int(self._lengths[index])])

    def __iter__(self) -> Iterator[bytes]:
        for i in range(len(self)):
            yield self[i]

    def take(self, index: NDArray[np.intp] | NDArray[np.int64]) -> Raws:
        """The messages at ``index`` (in that order); only the buffers they lie in are kept."""
        self._settle()
        which = self._which[index]
        if len(self._buffers) <= 1:
            return Raws(self._buffers, which, self._offsets[index], self._lengths[index])
        # O(len(index)), not O(buffers held): a log sorted in time takes from every chunk
        used, inverse = np.unique(which, return_inverse=True)
        buffers = [self._buffers[i] for i in used.tolist()]
        which = inverse.astype(np.int64).reshape(which.shape)
        return Raws(buffers, which, self._offsets[index], self._lengths[index])

    def extend(self, other: Sequence[bytes]) -> None:
        """Append ``other``'s messages (any sequence of ``bytes``; a ``Raws`` is not copied)."""
        more = Raws.from_list(other)
        more._settle()
        if not len(more):
            return
        remap = np.empty(len(more._buffers), dtype=np.int64)
        for i, buffer in enumerate(more._buffers):
            at = self._index.get(id(buffer))
            if at is None:
                at = self._index[id(buffer)] = len(self._buffers)
                self._buffers.append(buffer)
                self._held += len(buffer)
            remap[i] = at
        self._pending.append((remap[more._which], more._offsets, more._lengths))
        self._ref += more._ref
        self._count += more._count
        if self._held > _PIN_BYTES and self._held > _PIN_RATIO * self._ref:
            self._compact()

    def _compact(self) -> None:
        """Copy the messages out into one buffer of their own, releasing the ones they were in."""
        self._settle()
        flat = self.joined().tobytes()
        offsets = np.zeros(len(self._lengths), dtype=np.int64)
        if len(offsets) > 1:
            np.cumsum(self._lengths[:-1], out=offsets[1:])
        self._buffers = [flat]
        self._index = {id(flat): 0}
        self._which = np.zeros(len(offsets), dtype=np.int64)
        self._offsets = offsets
        self._held = self._ref = len(flat)

    # ---- copies for the decoder -----------------------------------------------------------
    def _views(self) -> list[NDArray[np.uint8]]:
        return [np.frombuffer(b, dtype=np.uint8) for b in self._buffers]

    def joined(self) -> NDArray[np.uint8]:
        """Every message back to back, as one uint8 array."""
        self._settle()
        views = self._views()
        # runs of messages from the same buffer, in order
        cuts = np.flatnonzero(np.diff(self._which)) + 1
        parts = [
            gather_ranges(views[int(self._which[lo])], self._offsets[lo:hi], self._lengths[lo:hi])
            for lo, hi in zip([0, *cuts.tolist()], [*cuts.tolist(), len(self._which)], strict=True)
            if hi > lo
        ]
        return np.concatenate(parts) if parts else np.empty(0, dtype=np.uint8)

    def rows(self, index: NDArray[np.intp], length: int) -> NDArray[np.uint8]:
        """The messages at ``index`` (all ``length`` bytes long) stacked as ``(k, length)``."""
        self._settle()
        if not len(index) or not length:
            return np.empty((len(index), length), dtype=np.uint8)
        which = self._which[index]
        offsets = self._offsets[index]
        if len(self._buffers) == 1:
            return rows_at(np.frombuffer(self._buffers[0], dtype=np.uint8), offsets, length)
        # messages grouped by buffer with one stable sort (a mask per buffer was quadratic:
        # a stream fed by thousands of small chunks holds thousands of buffers, issue 29
        # class 20)
        order = np.argsort(which, kind="stable")
        grouped = which[order]
        cuts = [0, *(np.flatnonzero(np.diff(grouped)) + 1).tolist(), len(order)]
        if len(cuts) - 1 > len(index) // _FEW_PER_BUFFER:
            # a few messages per buffer: one slice each is cheaper than numpy calls per buffer
            buffers = self._buffers
            joined = b"".join(
                [
                    buffers[b][o : o + length]
                    for b, o in zip(which.tolist(), offsets.tolist(), strict=True)
                ]
            )
            if len(joined) != len(index) * length or int(offsets.min()) < 0:
                raise IndexError("a row runs outside its buffer")
            return np.frombuffer(joined, dtype=np.uint8).reshape(len(index), length).copy()
        out = np.empty((len(index), length), dtype=np.uint8)
        for lo, hi in itertools.pairwise(cuts):
            at = order[lo:hi]
            view = np.frombuffer(self._buffers[int(grouped[lo])], dtype=np.uint8)
            out[at] = rows_at(view, offsets[at], length)
        return out


def as_raws(datas: Sequence[bytes]) -> Raws:
    """``datas`` as :class:`Raws` (itself when it is one)."""
    return Raws.from_list(datas)
