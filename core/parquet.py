"""Reading the rows of some trials from a Parquet table, without ``pyarrow.dataset``.

``pyarrow.parquet.read_table(path, filters=...)`` goes through ``pyarrow.dataset``, whose import
imports pandas (0.2-0.3 s and ~45 MB in every process). The replay workers read each batch's
frames and configurations by trial id and use nothing else of pandas, so they read here:
``ParquetFile`` skips the row groups whose ``trial_id`` statistics cannot hold a wanted id
(as the dataset scanner does), and the rows read are then filtered by id, keeping file order.
"""

from __future__ import annotations

import bisect
import os
from collections.abc import Iterable, Sequence

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from preshape.arrow import string_column

__all__ = ["read_trial_rows"]


def _may_hold(stats: pq.Statistics | None, wanted: list[str]) -> bool:
    """Whether a row group whose ``trial_id`` statistics are ``stats`` can hold one of the
    sorted ids ``wanted`` (without statistics: it can). UTF-8 byte order, the order of
    Parquet's string statistics, is code point order, Python's."""
    if stats is None or not stats.has_min_max:
        return True
    mn, mx = stats.min, stats.max
    if not isinstance(mn, str) or not isinstance(mx, str):
        return True
    i = bisect.bisect_left(wanted, mn)
    return i < len(wanted) and wanted[i] <= mx


def _leaf_index(meta: pq.FileMetaData, name: str) -> int:
    """The index of the Parquet leaf column ``name`` (its path in the schema), in a file with
    at least one row group.

    Read from the first row group's column chunks, not from ``meta.schema``: that object and
    the file's metadata refer to each other, so each file opened that way stays in memory
    until the cycle collector runs (40 MB a time for a table of 1,280 trials, one row group
    each: ``replay --all`` grew by that much per batch read, 2.9 GB at 5,120 trials).
    """
    group = meta.row_group(0)
    for i in range(meta.num_columns):
        if group.column(i).path_in_schema == name:
            return i
    raise pa.ArrowInvalid(f"no column {name!r} in the file")


def read_trial_rows(
    path: str | os.PathLike[str],
    trial_ids: Iterable[str] | None = None,
    columns: Sequence[str] | None = None,
) -> pa.Table:
    """The rows of ``path`` whose ``trial_id`` is one of ``trial_ids`` (all rows when None),
    in file order, with ``columns`` (all when None) in that order.

    The same table as ``pq.read_table(path, columns=columns, filters=[("trial_id", "in",
    ids)])``. Errors are pyarrow's (``OSError``, ``pyarrow.ArrowInvalid``); a column the file
    lacks is an ``ArrowInvalid`` that names it.
    """
    with pq.ParquetFile(path) as pf:  # closed at once, not when collected
        return _read(pf, trial_ids, columns)


def _read(
    pf: pq.ParquetFile, trial_ids: Iterable[str] | None, columns: Sequence[str] | None
) -> pa.Table:
    """:func:`read_trial_rows` of an open file."""
    names = pf.schema_arrow.names
    missing = [c for c in columns or () if c not in names]
    if missing:
        raise pa.ArrowInvalid(f"no column(s) {missing} in the file")
    if trial_ids is None:
        return pf.read(columns=list(columns) if columns is not None else None)
    wanted = sorted(set(trial_ids))
    if "trial_id" not in names:
        raise pa.ArrowInvalid("no column 'trial_id' in the file")
    read = list(columns) if columns is not None else list(names)
    if "trial_id" not in read:
        read.append("trial_id")
    meta = pf.metadata
    groups: list[int] = []
    if wanted and meta.num_row_groups:
        col = _leaf_index(meta, "trial_id")
        groups = [
            g
            for g in range(meta.num_row_groups)
            if _may_hold(meta.row_group(g).column(col).statistics, wanted)
        ]
    table = pf.read_row_groups(groups, columns=read)
    if len(wanted) and table.num_rows:
        table = table.filter(pc.is_in(table.column("trial_id"), value_set=string_column(wanted)))
    else:
        table = table.slice(0, 0)
    return table.select(list(columns) if columns is not None else list(names))
