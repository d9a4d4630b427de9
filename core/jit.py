"""numba's ``njit`` with the on-disk cache where one can be written: the one way every stage
compiles its loops (the replay kernel, the operator's frame update, the MCAP reader's fallback
walk, the log writers' byte gather), and that byte gather; and the one line a process prints
before it compiles the heavy kernels for the first time (:func:`announce_cold_compile`)."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

import numba

__all__ = [
    "COLD_COMPILE_LINE",
    "announce_cold_compile",
    "gather_bytes",
    "is_cached",
    "njit_cached",
]

#: the line :func:`announce_cold_compile` prints on stderr (one per process, cold cache only)
COLD_COMPILE_LINE = (
    "preshape: compiling the numba kernels once (about {seconds} s); later runs load them "
    "from numba's cache ({where})"
)
#: the cold compile's measured order of magnitude (the replay kernel and the simulated
#: operator with its fused closed loop, on the 2-core development machine)
_COLD_SECONDS = "30-50"

#: whether the line was printed, and the functions already looked up
_looked: dict[str, Any] = {"printed": False, "ids": set()}


def is_cached(dispatcher: Any) -> bool:
    """Whether numba's on-disk cache holds a fresh compiled version of ``dispatcher``.

    numba keeps an index file per function (``<name>-<line>.py311.nbi``) stamped with the
    source file's time and size; it is fresh when it exists, is of this numba version and
    matches the source (numba's own ``IndexDataCacheFile._load_index``). A function without
    an on-disk cache (a read-only install) counts as not cached.
    """
    cache_file = getattr(getattr(dispatcher, "_cache", None), "_cache_file", None)
    if cache_file is None:
        return False
    try:
        return bool(cache_file._load_index())
    except Exception:  # an unreadable or foreign index: numba recompiles too
        return False


def announce_cold_compile(*dispatchers: Any) -> None:
    """Before compiling ``dispatchers`` (the drivers a call is about to run), say once on
    stderr that the kernels are compiled now.

    Prints :data:`COLD_COMPILE_LINE` when one of them is neither compiled in this process
    nor freshly cached on disk (a first run, a changed source, a new numba), at most once
    per process; a warm run prints nothing. Each function is looked up once.
    """
    if _looked["printed"]:
        return
    for d in dispatchers:
        if d.overloads or id(d) in _looked["ids"]:
            continue
        _looked["ids"].add(id(d))
        if not is_cached(d):
            _looked["printed"] = True
            where = os.environ.get("NUMBA_CACHE_DIR") or "the __pycache__ folders"
            print(COLD_COMPILE_LINE.format(seconds=_COLD_SECONDS, where=where), file=sys.stderr)
            return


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
