"""Memory pages: numpy's huge-page advice off and Arrow's system allocator, in preshape's
processes.

Two allocators ask more of the kernel than this project's machines give. numpy advises
transparent huge pages (``madvise(MADV_HUGEPAGE)``) on every array of 4 MB or more; where the
kernel honours the advice but finds no free 2 MB page (a virtual machine whose free memory is
handed back to its host, like the 2-core machines this project is measured on), each first
touch of such an array's memory tries to compact memory, fails and falls back to a small page:
writing a fresh record trial by trial, a page a stride apart, ran the smoke study's replay 60
times slower than its arithmetic (4 s instead of 0.07 s). Arrow's default pool (mimalloc in
the Linux wheels) hands memory back and faults it in again the same way: the paper study's
replay spent 14.5 s of its 15.4 s in the kernel, 6.3 s with the system allocator (jemalloc:
6.4 s).

:func:`tune_memory` sets numpy's own switch ``NUMPY_MADVISE_HUGEPAGE=0`` and Arrow's
``ARROW_DEFAULT_MEMORY_POOL=system`` for this process and every worker process it starts; a
value the user set is kept. The ``preshape`` command calls it first; code using preshape as
a library may call it too.
"""

from __future__ import annotations

import contextlib
import os
import sys

import numpy as np

__all__ = ["ARROW_ENV", "NUMPY_ENV", "tune_memory"]

#: numpy's environment switch, read when numpy is imported
NUMPY_ENV = "NUMPY_MADVISE_HUGEPAGE"
#: Arrow's default memory pool, read when the pool is first used
ARROW_ENV = "ARROW_DEFAULT_MEMORY_POOL"


def tune_memory() -> dict[str, str]:
    """Apply both settings here and in child processes, unless the user set them; returns the
    values in force."""
    os.environ.setdefault(NUMPY_ENV, "0")
    os.environ.setdefault(ARROW_ENV, "system")
    # numpy >= 1.20 keeps the runtime switch in its multiarray module (numpy 2: np._core)
    core = getattr(np, "_core", None) or getattr(np, "core", None)
    setter = getattr(getattr(core, "multiarray", None), "_set_madvise_hugepage", None)
    if setter is not None:
        setter(os.environ[NUMPY_ENV].strip() != "0")
    pa = sys.modules.get("pyarrow")
    if pa is not None:  # imported already: its pool may exist, so set it explicitly
        pool = getattr(pa, f"{os.environ[ARROW_ENV].strip()}_memory_pool", None)
        if pool is not None:
            # a pool this build of Arrow lacks: keep its default
            with contextlib.suppress(NotImplementedError):
                pa.set_memory_pool(pool())
    return {NUMPY_ENV: os.environ[NUMPY_ENV], ARROW_ENV: os.environ[ARROW_ENV]}
