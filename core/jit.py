"""numba's ``njit`` with the on-disk cache where one can be written: the one way every stage
compiles its loops (the replay kernel, the operator's frame update, the log readers' and
writers' byte gathers)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba

__all__ = ["njit_cached"]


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
