"""Arrow columns from numpy arrays, built from their buffers.

``pyarrow.array`` imports pandas the first time it is called (to check whether its argument is
a pandas object): 0.2-0.3 s and ~45 MB in every process, whether or not that process uses
pandas. The ingest and replay workers build every column of ``frames.parquet`` from numpy
arrays and use nothing else of pandas, so they build the columns here, with
``pyarrow.Array.from_buffers``: the same arrays (types, values and validity; a null slot's
value is not part of an Arrow array's equality nor of a Parquet file), without that import.

:func:`to_numpy` is the way back (``to_numpy`` of pyarrow imports pandas too).

The data buffer of a column is the numpy array's own memory (kept alive by the Arrow buffer),
so the caller must not change the array afterwards; the functions copy where they convert.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pyarrow as pa
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "bool_column",
    "float64_column",
    "int64_column",
    "repeated_string",
    "string_column",
    "table_from_rows",
    "to_numpy",
]


def _validity(valid: NDArray[np.bool_] | None, n: int) -> tuple[pa.Buffer | None, int]:
    """Arrow's validity bitmap (least significant bit first) and the null count."""
    if valid is None:
        return None, 0
    valid = np.asarray(valid, dtype=bool)
    if valid.shape != (n,):
        raise ValueError(f"validity mask of shape {valid.shape} for a column of {n} values")
    nulls = n - int(np.count_nonzero(valid))
    if nulls == 0:
        return None, 0
    return pa.py_buffer(np.packbits(valid, bitorder="little")), nulls


def _numeric(
    values: ArrayLike, dtype: type[np.generic], kind: pa.DataType, valid: NDArray[np.bool_] | None
) -> pa.Array:
    data: np.ndarray = np.ascontiguousarray(values, dtype=dtype)
    if data.ndim != 1:
        raise ValueError(f"a column must be one-dimensional, got shape {data.shape}")
    bitmap, nulls = _validity(valid, len(data))
    return pa.Array.from_buffers(kind, len(data), [bitmap, pa.py_buffer(data)], null_count=nulls)


def float64_column(values: ArrayLike, valid: NDArray[np.bool_] | None = None) -> pa.Array:
    """A float64 column; null where ``valid`` is False (NaN stays a value, as in pyarrow)."""
    return _numeric(values, np.float64, pa.float64(), valid)


def int64_column(values: ArrayLike, valid: NDArray[np.bool_] | None = None) -> pa.Array:
    """An int64 column; null where ``valid`` is False."""
    return _numeric(values, np.int64, pa.int64(), valid)


def bool_column(values: ArrayLike, valid: NDArray[np.bool_] | None = None) -> pa.Array:
    """A boolean column (bit-packed); null where ``valid`` is False."""
    truth = np.asarray(values, dtype=bool)
    if truth.ndim != 1:
        raise ValueError(f"a column must be one-dimensional, got shape {truth.shape}")
    n = len(truth)
    bitmap, nulls = _validity(valid, n)
    bits = pa.py_buffer(np.packbits(truth, bitorder="little"))
    return pa.Array.from_buffers(pa.bool_(), n, [bitmap, bits], null_count=nulls)


def repeated_string(value: str, n: int) -> pa.Array:
    """A string column holding ``value`` ``n`` times (e.g. a trial's id on each of its rows)."""
    data = value.encode("utf-8")
    if len(data) * n > np.iinfo(np.int32).max:
        raise ValueError(f"{n} copies of a {len(data)}-byte string exceed a string column's 2 GiB")
    offsets = np.arange(n + 1, dtype=np.int32) * np.int32(len(data))
    return pa.Array.from_buffers(
        pa.string(), n, [None, pa.py_buffer(offsets), pa.py_buffer(data * n)], null_count=0
    )


def string_column(values: Sequence[object], name: str = "") -> pa.Array:
    """A string column of str or None values (None: null); ``name`` is for the error message."""
    valid = np.fromiter((v is not None for v in values), dtype=bool, count=len(values))
    parts: list[bytes] = []
    for v in values:
        if v is None:
            parts.append(b"")
        elif isinstance(v, str):
            parts.append(v.encode("utf-8"))
        else:
            raise TypeError(f"column {name!r}: expected a string or None, got {type(v).__name__}")
    lengths = np.fromiter(map(len, parts), dtype=np.int64, count=len(parts))
    offsets = np.zeros(len(parts) + 1, dtype=np.int64)
    np.cumsum(lengths, out=offsets[1:])
    if offsets[-1] > np.iinfo(np.int32).max:
        raise ValueError(f"column {name!r}: {offsets[-1]} bytes exceed a string column's 2 GiB")
    bitmap, nulls = _validity(valid, len(values))
    buffers = [bitmap, pa.py_buffer(offsets.astype(np.int32)), pa.py_buffer(b"".join(parts))]
    return pa.Array.from_buffers(pa.string(), len(values), buffers, null_count=nulls)


_BOOLS = (bool, np.bool_)


def _checked(values: list[object], name: str, kinds: tuple[type, ...], what: str) -> None:
    """Every value is None or one of ``kinds``; a bool only where ``kinds`` are the bools
    (``bool`` is an ``int`` to Python, not a number of a column here)."""
    for v in values:
        if v is None:
            continue
        if not isinstance(v, kinds) or (isinstance(v, _BOOLS) and kinds != _BOOLS):
            raise TypeError(f"column {name!r}: expected {what} or None, got {type(v).__name__}")


def table_from_rows(rows: list[dict[str, object]], schema: pa.Schema) -> pa.Table:
    """``pyarrow.Table.from_pylist(rows, schema=schema)`` for string, int64, float64 and bool
    columns, without the pandas import: a key missing from a row, or None, is null; keys not
    in the schema are ignored; a value of the wrong kind is a ``TypeError`` naming the column.
    Other column types go through ``from_pylist``."""
    simple = {pa.string(), pa.int64(), pa.float64(), pa.bool_()}
    if any(f.type not in simple for f in schema):
        return pa.Table.from_pylist(rows, schema=schema)
    columns: list[pa.Array] = []
    for field in schema:
        values = [row.get(field.name) for row in rows]
        valid = np.fromiter((v is not None for v in values), dtype=bool, count=len(values))
        if field.type == pa.string():
            columns.append(string_column(values, field.name))
            continue
        if field.type == pa.float64():
            _checked(values, field.name, (int, float, np.integer, np.floating), "a number")
            data = np.array([0.0 if v is None else v for v in values], dtype=np.float64)
            columns.append(float64_column(data, valid))
        elif field.type == pa.int64():
            _checked(values, field.name, (int, np.integer), "an integer")
            data = np.array([0 if v is None else v for v in values], dtype=np.int64)
            columns.append(int64_column(data, valid))
        else:
            _checked(values, field.name, _BOOLS, "a bool")
            columns.append(bool_column([bool(v) for v in values], valid))
    return pa.Table.from_arrays(columns, schema=schema)


#: the numpy dtype of each primitive Arrow type :func:`to_numpy` reads from its buffers
_NUMPY_OF = {
    pa.int8(): np.int8,
    pa.int16(): np.int16,
    pa.int32(): np.int32,
    pa.int64(): np.int64,
    pa.uint8(): np.uint8,
    pa.uint16(): np.uint16,
    pa.uint32(): np.uint32,
    pa.uint64(): np.uint64,
    pa.float32(): np.float32,
    pa.float64(): np.float64,
}


def _bits(buf: pa.Buffer | None, offset: int, n: int) -> NDArray[np.bool_] | None:
    """A bitmap (least significant bit first) as n booleans from bit ``offset``."""
    if buf is None:
        return None
    bits = np.unpackbits(np.frombuffer(buf, dtype=np.uint8), bitorder="little")
    return bits[offset : offset + n].astype(bool)


def _chunk_values(chunk: pa.Array) -> tuple[np.ndarray, NDArray[np.bool_] | None]:
    """A primitive or boolean chunk's values and validity (None: no nulls), from its buffers."""
    validity, data = chunk.buffers()[:2]
    n, off = len(chunk), chunk.offset
    valid = _bits(validity, off, n) if chunk.null_count else None
    if chunk.type == pa.bool_():
        values = _bits(data, off, n)
        return (np.zeros(n, dtype=bool) if values is None else values), valid
    dtype = np.dtype(_NUMPY_OF[chunk.type])
    if data is None:
        return np.zeros(n, dtype=dtype), valid
    return np.frombuffer(data, dtype=dtype, count=off + n)[off:].copy(), valid


def to_numpy(column: pa.ChunkedArray | pa.Array) -> np.ndarray:
    """``column.to_numpy(zero_copy_only=False)`` without pyarrow's pandas import, for numeric,
    boolean and string columns (others go through pyarrow): the same dtype and values, so
    nulls are NaN in a float column, make an integer column float64 with NaN, and are None in
    a boolean (then object) or string column (object arrays of str). Always a new array."""
    kind = column.type
    if kind == pa.string() or kind == pa.large_string():
        out = np.empty(len(column), dtype=object)
        out[:] = column.to_pylist()
        return out
    if kind != pa.bool_() and kind not in _NUMPY_OF:
        return np.asarray(column.to_numpy(zero_copy_only=False))
    chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
    parts = [_chunk_values(c) for c in chunks]
    empty = np.dtype(bool if kind == pa.bool_() else _NUMPY_OF[kind])
    values = np.concatenate([v for v, _ in parts]) if parts else np.zeros(0, dtype=empty)
    if not column.null_count:
        return values
    valid = np.concatenate([np.ones(len(v), bool) if m is None else m for v, m in parts])
    if kind == pa.bool_():
        out = values.astype(object)
        out[~valid] = None
        return out
    out = values.astype(np.float64) if values.dtype.kind in "iu" else values
    out[~valid] = np.nan
    return out
