"""numpy's huge-page advice, off in preshape's processes.

numpy asks the kernel for transparent huge pages (``madvise(MADV_HUGEPAGE)``) on every array of
4 MB or more. Where the kernel honours the advice but cannot find free 2 MB pages (a virtual
machine whose free memory is handed back to its host, like the 2-core machines this project
is measured on), each first touch of such an array's memory tries to compact memory, fails and
falls back to a small page: writing a fresh record trial by trial, a page a stride apart, ran
the smoke study's replay 60 times slower than its arithmetic (4 s instead of 0.07 s), and
sequential fills pay too. Without the advice the same writes cost ~0.2 ms per MB.

:func:`no_hugepage_advice` turns the advice off for this process and, through numpy's own
switch ``NUMPY_MADVISE_HUGEPAGE=0``, for every worker process it starts; a value the user set
is kept. The ``preshape`` command calls it first; code using preshape as a library may call it
too.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["ENV", "no_hugepage_advice"]

#: numpy's environment switch, read when numpy is imported
ENV = "NUMPY_MADVISE_HUGEPAGE"


def no_hugepage_advice() -> bool:
    """Turn numpy's huge-page advice off here and in child processes, unless the user set
    ``NUMPY_MADVISE_HUGEPAGE``; returns whether the advice is now off."""
    os.environ.setdefault(ENV, "0")
    off = os.environ[ENV].strip() == "0"
    # numpy >= 1.20 keeps the runtime switch in its multiarray module (numpy 2: np._core)
    core = getattr(np, "_core", None) or getattr(np, "core", None)
    setter = getattr(getattr(core, "multiarray", None), "_set_madvise_hugepage", None)
    if setter is not None:
        setter(not off)
    return off
