"""``preshape.arrow``: the buffer-built columns equal pyarrow's own conversions (values, nulls,
types, and the Parquet file they make), and the ingest that uses them never imports pandas."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from preshape.arrow import (
    bool_column,
    float64_column,
    int64_column,
    repeated_string,
    string_column,
    table_from_rows,
)

_n = st.integers(0, 70)


def _parquet(table: pa.Table) -> bytes:
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    return buf.getvalue()


@settings(max_examples=60, deadline=None)
@given(data=st.data(), n=_n, masked=st.booleans())
def test_numeric_and_bool_columns_equal_pyarrows(data: st.DataObject, n: int, masked: bool) -> None:
    floats = data.draw(hnp.arrays(np.float64, n, elements=st.floats(allow_nan=True)))
    ints = data.draw(hnp.arrays(np.int64, n))
    truth = data.draw(hnp.arrays(np.bool_, n))
    valid = data.draw(hnp.arrays(np.bool_, n)) if masked else None
    mask = None if valid is None else ~valid
    pairs = [
        (float64_column(floats, valid), pa.array(floats, mask=mask, type=pa.float64())),
        (int64_column(ints, valid), pa.array(ints, mask=mask, type=pa.int64())),
        (bool_column(truth, valid), pa.array(truth, mask=mask, type=pa.bool_())),
    ]
    for ours, theirs in pairs:
        ours.validate(full=True)
        assert ours.type == theirs.type
        assert ours.null_count == theirs.null_count
        assert ours.is_valid().equals(theirs.is_valid())
        kept = np.asarray(ours.is_valid(), dtype=bool)
        a, b = (np.asarray(x.to_numpy(zero_copy_only=False))[kept] for x in (ours, theirs))
        assert a.dtype == b.dtype
        assert a.tobytes() == b.tobytes()  # bit for bit: NaN is a value, not equal to itself
    ours_t = pa.table({str(i): p[0] for i, p in enumerate(pairs)})
    theirs_t = pa.table({str(i): p[1] for i, p in enumerate(pairs)})
    assert _parquet(ours_t) == _parquet(theirs_t)


@settings(max_examples=40, deadline=None)
@given(values=st.lists(st.none() | st.text(max_size=8), max_size=30), value=st.text(max_size=12))
def test_string_columns_equal_pyarrows(values: list[str | None], value: str) -> None:
    ours = string_column(values)
    ours.validate(full=True)
    assert ours.equals(pa.array(values, type=pa.string()))
    for n in (0, 1, 17):
        rep = repeated_string(value, n)
        rep.validate(full=True)
        assert rep.equals(pa.array([value] * n, type=pa.string()))


_SCHEMA = pa.schema(
    [("s", pa.string()), ("i", pa.int64()), ("f", pa.float64()), ("b", pa.bool_())],
    metadata={b"k": b"v"},
)
_row = st.fixed_dictionaries(
    {},
    optional={
        "s": st.none() | st.text(max_size=6),
        "i": st.none() | st.integers(-(2**63), 2**63 - 1),
        "f": st.none() | st.floats() | st.integers(-(2**40), 2**40),
        "b": st.none() | st.booleans(),
        "extra": st.integers(),
    },
)


@settings(max_examples=60, deadline=None)
@given(rows=st.lists(_row, max_size=12))
def test_a_table_from_rows_equals_from_pylist(rows: list[dict[str, object]]) -> None:
    ours = table_from_rows(rows, _SCHEMA)
    ours.validate(full=True)
    theirs = pa.Table.from_pylist(rows, schema=_SCHEMA)
    assert ours.schema.equals(theirs.schema, check_metadata=True)
    assert ours.equals(theirs)
    assert _parquet(ours) == _parquet(theirs)


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ({"i": 1.5}, "column 'i': expected an integer or None, got float"),
        ({"i": True}, "column 'i': expected an integer or None, got bool"),
        ({"f": "1"}, "column 'f': expected a number or None, got str"),
        ({"f": np.bool_(True)}, "column 'f': expected a number or None, got bool"),
        ({"b": 1}, "column 'b': expected a bool or None, got int"),
        ({"s": b"x"}, "column 's': expected a string or None, got bytes"),
    ],
)
def test_a_value_of_the_wrong_kind_names_its_column(row: dict[str, object], message: str) -> None:
    with pytest.raises(TypeError, match=message):
        table_from_rows([row], _SCHEMA)


def test_a_mask_of_another_length_is_refused() -> None:
    with pytest.raises(ValueError, match="validity mask of shape"):
        float64_column(np.zeros(3), np.ones(2, dtype=bool))
    with pytest.raises(ValueError, match="one-dimensional"):
        int64_column(np.zeros((2, 2)))


def test_the_ingest_of_a_log_never_imports_pandas(tmp_path: Path) -> None:
    """pyarrow imports pandas (0.2-0.3 s, ~45 MB per process) the first time ``pa.array``
    converts anything; the ingest builds its columns from buffers and must stay without it."""
    from tests.ingest.fixtures import TrialSpec, write_log

    logs = tmp_path / "logs"
    write_log(
        logs / "a.mcap",
        [
            TrialSpec("S01-test-000"),
            TrialSpec("S01-test-001", trial_index=1, t0_ns=1_700_000_010_000_000_000),
        ],
    )
    write_log(logs / "b.mcap", [TrialSpec("S02-test-000", subject="S02")], "mcap")
    code = (
        "import sys; from pathlib import Path\n"
        "from preshape.ingest.run import ingest_paths\n"
        "from preshape.ingest.topicmap import load_topic_map\n"
        f"s = ingest_paths([Path({str(logs)!r})], Path({str(tmp_path / 'tables')!r}),"
        " load_topic_map('default'), progress=False)\n"
        "assert s.all_ingested and s.n_frames > 0, s\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'pandas')[:3])\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
