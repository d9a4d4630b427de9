"""numba's ``njit`` with the on-disk cache where one can be written: the one way every stage
compiles its loops (the replay kernel, the operator's frame update, the MCAP reader's fallback
walk, the log writers' byte gather), and that byte gather."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba

__all__ = ["gather_bytes", "njit_cached"]


def njit_cached(**options: Any) -> Callable[[Callable], Callable]:
    """``numba.njit(cache=True, **options)``, or without the cache where none can be written.

    numba compiles on the first call and caches the machine code next to the source (or in
    ``NUMBA_CACHE_DIR``); a read-only install with no writable cache directory makes
    ``cache=True`` fail when the function is decorated, so it then compiles in memory only.
    """

    def decorate(fn: Callable) -> Callable:
        try:
            return numba.njit(cache=True, **options)(fn)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            return numba.njit(cache=False, **options)(fn)

    return decorate


@njit_cached(nogil=True)
def gather_bytes(src, starts, lengths, out, pos0):  # pragma: no cover - compiled
    """Copy the byte ranges ``src[starts[k] : starts[k] + lengths[k]]`` back to back into
    ``out`` from ``pos0``; returns the position after the last one.

    The MCAP writer's records (``datasets.recording``) are gathered so. (The readers gather
    with numpy, ``ingest.readers.raws.gather_ranges``, so that ingesting a well-formed log never
    dispatches numba; that gather is much slower per byte and runs only when a stream's
    messages are compacted.) Each range is copied by a loop over two views,
    not by a slice assignment: that brings in numba's shape-mismatch error and its message
    formatting (2 s of every cold compile) and copies 5× slower here. The callers size
    ``out`` to the bytes copied; a short view copies less, never past either array.
    """
    pos = pos0
    for k in range(starts.shape[0]):
        n = lengths[k]
        a = out[pos : pos + n]
        b = src[starts[k] : starts[k] + n]
        for j in range(min(a.shape[0], b.shape[0])):
            a[j] = b[j]
        pos += n
    return pos
