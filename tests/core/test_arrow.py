"""``preshape.arrow`` and ``preshape.parquet``: the buffer-built columns, the way back to numpy
and the rows read by trial id equal pyarrow's own conversions and readers (values, nulls, types,
the Parquet file they make), and the ingest and the replay that use them never import pandas."""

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
    to_numpy,
)
from preshape.parquet import read_trial_rows

_n = st.integers(0, 70)
#: characters of one to four UTF-8 bytes (and the empty string): what string offsets must
#: get right; a fixed alphabet also spares hypothesis building its Unicode tables (~1-3 s on
#: a clean clone)
_text = st.text(alphabet="aZ0 ,é\u00ff\u4e2d\u20ac\U0001f600", max_size=6)


def _same(ours: pa.Array | pa.ChunkedArray, theirs: pa.Array | pa.ChunkedArray) -> None:
    """Equal type, validity and, bit for bit, the values in valid slots (``equals`` would
    call two NaNs different)."""
    assert ours.type == theirs.type
    assert ours.null_count == theirs.null_count
    assert ours.is_valid().equals(theirs.is_valid())
    kept = np.asarray(ours.is_valid(), dtype=bool)
    a, b = (np.asarray(x.to_numpy(zero_copy_only=False))[kept] for x in (ours, theirs))
    assert a.dtype == b.dtype
    if a.dtype.kind == "O":
        assert a.tolist() == b.tolist()
    else:
        assert a.tobytes() == b.tobytes()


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
        _same(ours, theirs)
    ours_t = pa.table({str(i): p[0] for i, p in enumerate(pairs)})
    theirs_t = pa.table({str(i): p[1] for i, p in enumerate(pairs)})
    assert _parquet(ours_t) == _parquet(theirs_t)


@settings(max_examples=30, deadline=None)
@given(values=st.lists(st.none() | _text, max_size=12), value=_text)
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
        "s": st.none() | _text,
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
    for name in _SCHEMA.names:
        _same(ours.column(name), theirs.column(name))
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


_TYPES = {
    "int64": (pa.int64(), st.integers(-(2**63), 2**63 - 1)),
    "int32": (pa.int32(), st.integers(-(2**31), 2**31 - 1)),
    "float64": (pa.float64(), st.floats()),
    "bool": (pa.bool_(), st.booleans()),
    "string": (pa.string(), _text),
}


@settings(max_examples=80, deadline=None)
@given(data=st.data(), kind=st.sampled_from(sorted(_TYPES)), nulls=st.booleans())
def test_to_numpy_equals_pyarrows_for_chunks_slices_and_nulls(
    data: st.DataObject, kind: str, nulls: bool
) -> None:
    arrow_type, values = _TYPES[kind]
    element = (st.none() | values) if nulls else values
    chunks = data.draw(st.lists(st.lists(element, max_size=20), max_size=4))
    arrays = [pa.array(c, type=arrow_type) for c in chunks]
    cut = data.draw(st.integers(0, 3))
    arrays = [a.slice(min(cut, len(a))) for a in arrays]  # chunks that start at an offset
    for column in (pa.chunked_array(arrays, type=arrow_type), *arrays):
        ours, theirs = to_numpy(column), column.to_numpy(zero_copy_only=False)
        assert ours.dtype == theirs.dtype
        assert ours.shape == theirs.shape
        if ours.dtype.kind == "f":
            assert ours.tobytes() == theirs.tobytes() or np.array_equal(
                ours, theirs, equal_nan=True
            )
        else:
            assert ours.tolist() == theirs.tolist()


@settings(max_examples=40, deadline=None)
@given(
    ids=st.lists(
        st.sampled_from([f"S0{i}-t-{k:03d}" for i in range(3) for k in range(4)]),
        min_size=1,
        max_size=40,
    ),
    rows_per_group=st.integers(1, 9),
    wanted=st.lists(
        st.sampled_from(["S00-t-000", "S01-t-002", "S02-t-003", "none"]), min_size=1, max_size=3
    ),
    pick=st.sampled_from([None, ["x"], ["x", "trial_id"]]),
)
def test_reading_some_trials_equals_read_table_with_a_filter(
    tmp_path_factory: pytest.TempPathFactory,
    ids: list[str],
    rows_per_group: int,
    wanted: list[str],
    pick: list[str] | None,
) -> None:
    """Row groups pruned by their statistics, then filtered: the rows, order, columns and
    schema (metadata too) of ``read_table`` with the same filter."""
    path = tmp_path_factory.mktemp("pq") / "t.parquet"
    table = pa.table({"trial_id": ids, "x": np.arange(len(ids), dtype=np.float64)})
    table = table.replace_schema_metadata({b"k": b"v"})
    pq.write_table(table, path, row_group_size=rows_per_group)
    ours = read_trial_rows(path, wanted, pick)
    theirs = pq.read_table(path, columns=pick, filters=[("trial_id", "in", wanted)])
    assert ours.schema.equals(theirs.schema, check_metadata=True)
    assert ours.equals(theirs)
    assert read_trial_rows(path).equals(pq.read_table(path))
    assert read_trial_rows(path, [], pick).equals(theirs.slice(0, 0))  # read_table refuses []
    with pytest.raises(pa.ArrowInvalid, match="nope"):
        read_trial_rows(path, wanted, ["nope"])


def test_reading_leaves_no_file_metadata_to_the_cycle_collector(tmp_path: Path) -> None:
    """Each file read is freed when the read returns, not at the next cycle collection:
    ``FileMetaData.schema`` and the metadata refer to each other, and ``replay --all`` grew by
    one file's metadata per batch read (2.9 GB at 5,120 trials) while it used that."""
    import gc

    path = tmp_path / "t.parquet"
    ids = [f"S{k // 3:02d}-test-{k:03d}" for k in range(12)]
    pq.write_table(pa.table({"x": np.arange(12.0), "trial_id": ids}), path, row_group_size=3)

    def alive() -> int:
        return sum(isinstance(o, pq.FileMetaData) for o in gc.get_objects())

    gc.collect()
    gc.disable()
    try:
        before = alive()
        for k in range(5):
            assert read_trial_rows(path, ids[k : k + 2], ["x"]).num_rows == 2
        assert alive() == before
    finally:
        gc.enable()


def test_the_ingest_and_the_replay_never_import_pandas(tmp_path: Path) -> None:
    """pyarrow imports pandas (0.2-0.3 s, ~45 MB per process) the first time ``pa.array``,
    ``to_numpy`` or ``pyarrow.dataset`` (``read_table`` with filters) is used: the ingest and
    the replay, whose worker processes use nothing else of pandas, must stay without it."""
    from preshape.cli import main
    from tests.ingest.fixtures import TrialSpec, write_log

    logs = tmp_path / "logs"
    second = TrialSpec("S01-test-001", trial_index=1, t0_ns=1_700_000_010_000_000_000)
    write_log(logs / "a.mcap", [TrialSpec("S01-test-000"), second])
    train = [
        TrialSpec(f"S02-train-00{k}", subject="S02", phase="train", target=target, trial_index=k,
                  t0_ns=1_700_000_000_000_000_000 + k * 10_000_000_000)
        for k, target in enumerate(("knob", "plate"))
    ]  # fmt: skip
    write_log(logs / "b.mcap", train)
    tables, model = tmp_path / "tables", tmp_path / "hmm.json"
    assert main(["ingest", str(logs), "--out", str(tables), "--quiet"]) == 0
    assert main(["train", "--tables", str(tables), "--out", str(model)]) == 0
    code = (
        "import sys\n"
        "from preshape.cli import main\n"
        f"assert main(['ingest', {str(logs)!r}, '--out', {str(tmp_path / 'again')!r},"
        " '--quiet']) == 0\n"
        f"assert main(['replay', '--all', '--tables', {str(tables)!r}, '--model', {str(model)!r},"
        f" '--out', {str(tmp_path / 'replay')!r}, '--executor', 'sequential']) == 0\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'pandas')[:3])\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]"
