"""An MCAP chunk split by its message indexes gives exactly what the compiled walk of every
record gives, and an index that does not place every message exactly is refused (the walk then
decides); the numpy byte gathers equal slicing."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from preshape.ingest.readers import mcap_reader, raws
from preshape.ingest.readers.mcap_reader import McapReader, _scan_indexed, _walk_small
from preshape.ingest.readers.mcap_walk import scan_chunk
from preshape.ingest.readers.raws import gather_ranges, rows_at
from tests.ingest.fixtures import RawMessage, write_mcap

REPO = Path(__file__).resolve().parents[2]

_record = st.one_of(
    # (opcode, channel id, log time, data): messages, and the other records a chunk may hold
    st.tuples(st.just(5), st.integers(0, 5), st.integers(0, 2**63 - 1), st.binary(max_size=40)),
    st.tuples(st.sampled_from([3, 4, 0x0C]), st.just(0), st.just(0), st.binary(max_size=30)),
)


def _chunk(records: list[tuple[int, int, int, bytes]]) -> tuple[bytes, dict[int, list]]:
    """The records' bytes and, per channel, the (log time, offset) entries of its index."""
    out = bytearray()
    index: dict[int, list[tuple[int, int]]] = {}
    for seq, (op, cid, log_time, data) in enumerate(records):
        if op == 5:
            index.setdefault(cid, []).append((log_time, len(out)))
            body = struct.pack("<HIQQ", cid, seq, log_time, log_time) + data
        else:
            body = data
        out += struct.pack("<BQ", op, len(body)) + body
    return bytes(out), index


def _index_records(index: dict[int, list[tuple[int, int]]]) -> list[bytes]:
    """Message index record bodies (channel id u16, entries' bytes u32, (time, offset) u64s)."""
    return [
        struct.pack("<HI", cid, 16 * len(entries))
        + b"".join(struct.pack("<QQ", t, o) for t, o in entries)
        for cid, entries in index.items()
    ]


def _same(a: tuple, b: tuple) -> None:
    n, m = a[0], a[1]
    assert (n, m, a[2]) == (b[0], b[1], b[2])
    for x, y, k in zip(a[3:7], b[3:7], [n] * 4, strict=True):
        np.testing.assert_array_equal(np.asarray(x)[:k], np.asarray(y)[:k])
    for x, y in zip(a[7:], b[7:], strict=True):
        np.testing.assert_array_equal(np.asarray(x)[:m], np.asarray(y)[:m])


@settings(max_examples=150, deadline=None)
@given(records=st.lists(_record, min_size=1, max_size=25), base=st.sampled_from([0, 1 << 16]))
def test_an_exact_index_gives_the_walks_arrays(records, base) -> None:
    data, index = _chunk(records)
    buf = np.frombuffer(data, dtype=np.uint8)
    walked = scan_chunk(buf, base)
    assert walked[2] == 0
    got = _scan_indexed(buf, base, _index_records(index))
    if not index:
        assert got is None  # nothing to place: the walk decides
        return
    assert got is not None
    _same(got, walked)


@settings(max_examples=150, deadline=None)
@given(
    records=st.lists(_record, min_size=1, max_size=25).filter(
        lambda rs: sum(r[0] == 5 for r in rs) >= 2
    ),
    how=st.sampled_from(["drop", "repeat", "flood", "shift", "past_end", "truncate", "bad_length"]),
    pick=st.integers(0, 1000),
)
def test_an_index_that_misplaces_a_message_is_refused(records, how, pick) -> None:
    data, index = _chunk(records)
    entries = [(cid, e) for cid, es in index.items() for e in es]
    cid, (t, o) = entries[pick % len(entries)]
    changed = {c: list(es) for c, es in index.items()}
    if how == "drop":
        changed[cid].remove((t, o))
    elif how == "repeat":
        changed[cid].append((t, o))
    elif how == "flood":  # more entries than the chunk has room for messages
        changed[cid] += [(t, o)] * (len(data) // 31 + 1)
    elif how == "shift":
        changed[cid][changed[cid].index((t, o))] = (t, o + 1)
    elif how == "past_end":
        changed[cid][changed[cid].index((t, o))] = (t, len(data) + 2**40)
    bodies = _index_records(changed)
    if how == "truncate":
        bodies = [b[:-3] for b in bodies]
    elif how == "bad_length":
        bodies = [b[:2] + struct.pack("<I", 2**31) + b[6:] for b in bodies]
    with pytest.MonkeyPatch.context() as m:
        if how == "flood":  # refused before a row is gathered

            def never(*args: object) -> None:
                raise AssertionError("rows gathered for an index too long for its chunk")

            m.setattr(mcap_reader, "rows_at", never)
        assert _scan_indexed(np.frombuffer(data, dtype=np.uint8), 0, bodies) is None


@settings(max_examples=200, deadline=None)
@given(
    records=st.lists(_record, max_size=25),
    cut=st.integers(0, 40),
    noise=st.binary(max_size=40),
    base=st.sampled_from([0, 1 << 16]),
)
def test_the_python_walk_of_a_small_chunk_is_the_compiled_walk(records, cut, noise, base) -> None:
    """Issue 29 class 20: small chunks are walked in Python (numpy's cost per call exceeds
    the walk of a few records): the same arrays and error codes as the compiled walk, for
    whole records, records cut short and random bytes after them."""
    data, _ = _chunk(records)
    for chunk in (data, data[: max(0, len(data) - cut)], data + noise):
        buf = np.frombuffer(chunk, dtype=np.uint8)
        _same(_walk_small(chunk, base), scan_chunk(buf, base))


def test_a_damaged_record_under_an_exact_index_is_left_to_the_walk() -> None:
    data, index = _chunk([(5, 1, 10, b"abc"), (5, 2, 20, b"defg")])
    damaged = bytearray(data)
    damaged[1:9] = struct.pack("<Q", 2**40)  # the first message's length, past the chunk
    buf = np.frombuffer(bytes(damaged), dtype=np.uint8)
    assert _scan_indexed(buf, 0, _index_records(index)) is None
    assert scan_chunk(buf, 0)[2] == 2  # "a record runs past the chunk end"
    late = bytearray(data)
    late[15:23] = struct.pack("<Q", 2**63)  # the first message's log time, beyond int64
    buf = np.frombuffer(bytes(late), dtype=np.uint8)
    assert _scan_indexed(buf, 0, _index_records(index)) is None
    assert scan_chunk(buf, 0)[2] == 4  # "a message log time beyond the int64 range"


def _messages(n: int) -> list[RawMessage]:
    rng = np.random.default_rng(3)
    out = []
    for k in range(n):
        topic = ("/a", "/b", "/c")[k % 3]
        data = bytes(rng.integers(0, 256, int(rng.integers(0, 64)), dtype=np.uint8))
        out.append(RawMessage(topic, "std_msgs/msg/String", "ros2msg", b"string data",
                              "cdr", 1_000 + k, 1_000 + k, data))  # fmt: skip
    return out


def _read(path: Path) -> list[tuple[np.ndarray, np.ndarray, list[bytes]]]:
    reader = McapReader(path)
    reader.open()
    return [(c.copy(), t.copy(), list(r)) for c, t, r in reader.batches()]


def test_a_file_reads_the_same_with_its_indexes_and_without(tmp_path: Path, monkeypatch) -> None:
    """The official writer's file (chunks of about 2 kB with their message indexes) read
    through the indexes, then with the index path turned off: the same batches."""
    path = tmp_path / "indexed.mcap"
    write_mcap(path, _messages(3000), chunk_size=2048)
    calls = []

    def counted(*args):
        calls.append(got := _scan_indexed(*args))
        return got

    monkeypatch.setattr(mcap_reader, "_scan_indexed", counted)
    monkeypatch.setattr(mcap_reader, "_SMALL_CHUNK", 0)  # no chunk walked in Python
    indexed = _read(path)
    assert len(calls) > 10
    assert all(c is not None for c in calls)
    monkeypatch.setattr(mcap_reader, "_scan_indexed", lambda *args: None)
    walked = _read(path)
    assert len(indexed) == len(walked)
    # chunks of fewer than BATCH messages are joined into batches: the batches are the
    # chunks' messages, in order
    per_chunk = np.concatenate([c[3][: c[0]] for c in calls])
    np.testing.assert_array_equal(np.concatenate([c for c, _, _ in indexed]), per_chunk)
    for (c1, t1, r1), (c2, t2, r2) in zip(indexed, walked, strict=True):
        np.testing.assert_array_equal(c1, c2)
        np.testing.assert_array_equal(t1, t2)
        assert r1 == r2
    assert sum(len(r) for _, _, r in indexed) == 3000


def test_a_well_formed_mcap_is_ingested_without_numba_dispatching(tmp_path: Path) -> None:
    """A fresh process reads a whole file: the compiled walk is never imported (numba's
    first dispatch costs 0.3 s of every ingest process)."""
    path = tmp_path / "indexed.mcap"
    write_mcap(path, _messages(500), chunk_size=1024)
    code = (
        "import sys\nfrom pathlib import Path\n"
        "from preshape.ingest.readers.mcap_reader import McapReader\n"
        f"r = McapReader(Path({str(path)!r})); r.open()\n"
        "n = sum(len(b[0]) for b in r.batches())\n"
        "print(n, 'preshape.ingest.readers.mcap_walk' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["500", "False"]


_ranges = st.lists(st.tuples(st.integers(0, 200), st.integers(0, 40)), max_size=60)


@settings(max_examples=100, deadline=None)
@given(src=st.binary(min_size=1, max_size=300), ranges=_ranges, block=st.integers(1, 64))
def test_gather_ranges_is_the_slices_back_to_back(src, ranges, block) -> None:
    ranges = [(s % len(src), n) for s, n in ranges]
    ranges = [(s, min(n, len(src) - s)) for s, n in ranges]
    starts = np.array([s for s, _ in ranges], dtype=np.int64)
    lengths = np.array([n for _, n in ranges], dtype=np.int64)
    with pytest.MonkeyPatch.context() as m:
        m.setattr(raws, "_GATHER_BLOCK", block)  # many blocks, ranges across their bounds
        got = gather_ranges(np.frombuffer(src, dtype=np.uint8), starts, lengths)
    assert got.tobytes() == b"".join(src[s : s + n] for s, n in ranges)


@settings(max_examples=100, deadline=None)
@given(src=st.binary(min_size=1, max_size=300), offsets=st.lists(st.integers(0, 299)),
       length=st.integers(1, 40))  # fmt: skip
def test_rows_at_are_the_slices_stacked(src, offsets, length) -> None:
    buf = np.frombuffer(src, dtype=np.uint8)
    fits = [o for o in offsets if o + length <= len(src)]
    got = rows_at(buf, np.array(fits, dtype=np.int64), length)
    assert got.shape == (len(fits), length)
    assert [bytes(r) for r in got] == [src[o : o + length] for o in fits]


def test_gathers_refuse_bytes_outside_their_buffer() -> None:
    buf = np.frombuffer(b"0123456789", dtype=np.uint8)
    with pytest.raises(IndexError):
        rows_at(buf, np.array([8], dtype=np.int64), 3)
    with pytest.raises(IndexError):
        rows_at(buf, np.array([-1], dtype=np.int64), 3)  # never wrapped to the end
    with pytest.raises(IndexError):
        rows_at(buf, np.array([0], dtype=np.int64), 11)
    with pytest.raises(IndexError):
        gather_ranges(buf, np.array([8], dtype=np.int64), np.array([3], dtype=np.int64))
    with pytest.raises(IndexError):
        gather_ranges(buf, np.array([-2], dtype=np.int64), np.array([1], dtype=np.int64))
