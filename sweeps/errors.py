"""The error of ``preshape.sweeps``: a :class:`~datasets.errors.DatasetError`, so that callers
catching the package's one error type also catch the sweep's."""

from __future__ import annotations

from preshape.datasets.errors import DatasetError

__all__ = ["SweepError"]


class SweepError(DatasetError):
    """A sweep file is invalid, or a sweep's results directory is inconsistent.

    The message names the file, the table and the field, and says what was expected.
    """
