"""Raw messages as views into the buffers they were read from, not one ``bytes`` each.

A decompressed MCAP chunk holds thousands of messages back to back. Slicing each into its own
``bytes`` object (and indexing lists of them to route messages to streams) cost about as
much as reading the whole file: a million small allocations per million messages. ``Raws``
keeps the chunk buffers and, per message, which buffer, the offset and the length, so routing
is numpy indexing and the fast path (:mod:`ingest.fastpath`) stacks messages of one length
into a ``(k, length)`` array with one compiled copy per buffer. A single message is still
available as ``bytes`` (``raws[i]``), for the messages the library decodes.

A stream that keeps a few messages from many chunks would keep every chunk alive; ``extend``
therefore copies the messages out into a buffer of their own once the buffers it holds are much
larger than the messages it refers to.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, overload

import numpy as np

from preshape.jit import gather_bytes, njit_cached

if TYPE_CHECKING:
    from numpy.typing import NDArray

__all__ = ["Raws", "as_raws"]

#: buffers held beyond this many bytes, and this many times the bytes referred to, are compacted
_PIN_BYTES = 8 << 20
_PIN_RATIO = 4


@njit_cached(nogil=True)
def _gather_rows(buf, offsets, index, length, out):  # pragma: no cover - compiled
    """Rows ``index`` of ``out`` get the ``length`` bytes of ``buf`` at ``offsets[index]``.

    A loop over two views, as :func:`preshape.jit.gather_bytes` (which gathers the messages
    of varying lengths) and for its reasons.
    """
    for k in range(index.shape[0]):
        i = index[k]
        a = out[i]
        b = buf[offsets[i] : offsets[i] + length]
        for j in range(min(a.shape[0], b.shape[0])):
            a[j] = b[j]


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
        return len(self._lengths) + sum(len(p[0]) for p in self._pending)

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
        used = np.unique(which)
        remap = np.zeros(len(self._buffers), dtype=np.int64)
        remap[used] = np.arange(len(used))
        buffers = [self._buffers[i] for i in used.tolist()]
        return Raws(buffers, remap[which], self._offsets[index], self._lengths[index])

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
        out = np.empty(int(self._lengths.sum()), dtype=np.uint8)
        pos = 0
        views = self._views()
        # runs of messages from the same buffer, in order
        cuts = np.flatnonzero(np.diff(self._which)) + 1
        for lo, hi in zip([0, *cuts.tolist()], [*cuts.tolist(), len(self._which)], strict=True):
            if hi > lo:
                b = int(self._which[lo])
                pos = gather_bytes(views[b], self._offsets[lo:hi], self._lengths[lo:hi], out, pos)
        return out

    def rows(self, index: NDArray[np.intp], length: int) -> NDArray[np.uint8]:
        """The messages at ``index`` (all ``length`` bytes long) stacked as ``(k, length)``."""
        self._settle()
        out = np.empty((len(index), length), dtype=np.uint8)
        if not len(index) or not length:
            return out
        which = self._which[index]
        offsets = self._offsets[index]
        views = self._views()
        if len(self._buffers) == 1:
            _gather_rows(views[0], offsets, np.arange(len(index)), length, out)
            return out
        for b in np.unique(which).tolist():
            _gather_rows(views[b], offsets, np.flatnonzero(which == b), length, out)
        return out


def as_raws(datas: Sequence[bytes]) -> Raws:
    """``datas`` as :class:`Raws` (itself when it is one)."""
    return Raws.from_list(datas)
