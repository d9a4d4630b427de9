"""Per-trial pools of random numbers, consumed row by row without a Python loop over the batch.

The operator draws at events (a new submovement, a reaction time), a few rows at a time. Each
trial owns a generator and a pre-drawn block of standard normals with a cursor; a draw for some
rows takes the next values of each row's own block. A row's sequence of values therefore
depends only on its own generator and on how many values it consumed before, never on the
other trials of the batch. A block that cannot serve a draw is replaced by the next block of
the same generator (the unused tail is discarded, which is itself deterministic).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from preshape.datasets.errors import DatasetError

__all__ = ["RowStreams"]


class RowStreams:
    """Standard-normal draws for B trials, each from its own generator.

    Args:
        generators: one generator per row (the ``events`` child of the trial's stream).
        block: values pre-drawn per row and refill.
    """

    def __init__(self, generators: Sequence[np.random.Generator], block: int = 256) -> None:
        self._gens = list(generators)
        self._block = int(block)
        B = len(self._gens)
        self._pool = np.empty((B, self._block))
        for b, g in enumerate(self._gens):
            self._pool[b] = g.standard_normal(self._block)
        self._cursor = np.zeros(B, dtype=np.int64)

    def normal(self, rows: NDArray[np.intp], k: int) -> NDArray[np.float64]:
        """The next ``k`` standard normals of each row in ``rows``.

        Returns:
            (len(rows), k) values.
        """
        if k > self._block:
            raise DatasetError(f"RowStreams.normal: k={k} exceeds the block size {self._block}")
        full = rows[self._cursor[rows] + k > self._block]
        for b in full:
            self._pool[b] = self._gens[b].standard_normal(self._block)
            self._cursor[b] = 0
        idx = self._cursor[rows, None] + np.arange(k)
        out = self._pool[rows[:, None], idx]
        self._cursor[rows] += k
        return out
