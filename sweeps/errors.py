"""The error of ``preshape.sweeps``: one type for every sweep failure the caller can act on."""

from __future__ import annotations

__all__ = ["SweepError"]


class SweepError(Exception):
    """A sweep file is invalid, its source (study, tables, model) cannot be prepared, its cluster
    cannot be reached, or its results directory is inconsistent.

    The message names the file (the sweep file, the study, the table or the results file) and
    the field, and says what was expected. Errors of the stages a sweep runs (the study's
    ``DatasetError``, the model's ``ModelError``) are wrapped into it where the sweep calls them
    from the client, with the sweep file they came through.
    """
