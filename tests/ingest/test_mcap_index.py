"""An MCAP chunk split by its message indexes gives exactly what the walk of every record gives,
and an index that does not place every message exactly is refused (the walk then decides); the
walk splits a chunk as the official ``mcap`` package does; the numpy byte gathers equal
slicing."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import breakup_chunk

from preshape.ingest.readers import mcap_reader, raws
from preshape.ingest.readers.mcap_reader import McapReader, _scan_indexed, _walk
from preshape.ingest.readers.raws import gather_ranges, rows_at
from tests.ingest.fixtures import RawMessage, read_mcap_messages, write_mcap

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
    walked = _walk(data, base)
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


_text = st.text(max_size=8)
_valid_record = st.one_of(
    # records the official reader parses: messages, schemas, channels, metadata (skipped) and
    # the nine zero bytes of an empty opcode-0 record (skipped)
    st.tuples(st.just(5), st.integers(0, 5), st.integers(0, 2**63 - 1), st.binary(max_size=40)),
    st.builds(Schema, id=st.integers(1, 5), data=st.binary(max_size=20), encoding=_text,
              name=_text),
    st.builds(Channel, id=st.integers(0, 5), topic=_text, message_encoding=_text,
              metadata=st.dictionaries(_text, _text, max_size=2), schema_id=st.integers(0, 5)),
    st.tuples(st.just(0x0C), st.just(0), st.just(0), st.binary(max_size=30)),
    st.just((0, 0, 0, b"")),
)  # fmt: skip


def _valid_chunk(records: list) -> tuple[bytes, list[int]]:
    """The records' bytes and the offset where each record ends."""
    out = bytearray()
    ends = []
    for seq, record in enumerate(records):
        if isinstance(record, (Schema, Channel)):
            builder = RecordBuilder()
            record.write(builder)
            out += builder.end()
        else:
            op, cid, log_time, data = record
            body = struct.pack("<HIQQ", cid, seq, log_time, log_time) + data if op == 5 else data
            out += struct.pack("<BQ", op, len(body)) + body
        ends.append(len(out))
    return bytes(out), ends


def _official(data: bytes) -> tuple[list[tuple[int, int, bytes]], list[int]]:
    """The messages (channel, log time, data) and the schema / channel opcodes of a chunk's
    records, as the ``mcap`` package splits a decompressed chunk."""
    chunk = Chunk(compression="", data=data, message_start_time=0, message_end_time=0,
                  uncompressed_crc=0, uncompressed_size=len(data))  # fmt: skip
    records = breakup_chunk(chunk)
    messages = [(r.channel_id, r.log_time, r.data) for r in records if isinstance(r, Message)]
    ops = [3 if isinstance(r, Schema) else 4 for r in records if not isinstance(r, Message)]
    return messages, ops


def _walked(data: bytes, base: int) -> tuple[int, list[tuple[int, int, bytes]], list[int]]:
    n, m, err, cids, times, offsets, lengths, _others, other_ops = _walk(data, base)
    assert n == len(cids) == len(times) == len(offsets) == len(lengths)
    assert m == len(other_ops)
    assert ((cids >> 16) == base >> 16).all()
    messages = [
        (c & 0xFFFF, t, data[o : o + k])
        for c, t, o, k in zip(cids.tolist(), times.tolist(), offsets.tolist(), lengths.tolist(),
                              strict=True)
    ]  # fmt: skip
    return err, messages, other_ops.tolist()


@settings(max_examples=200, deadline=None)
@given(
    records=st.lists(_valid_record, max_size=25),
    cut=st.integers(0, 40),
    noise=st.one_of(st.binary(max_size=40), st.integers(0, 40).map(bytes)),
    base=st.sampled_from([0, 1 << 16]),
)
def test_the_walk_splits_a_chunk_as_the_official_reader(records, cut, noise, base) -> None:
    """Issue 30: the walk of a chunk without a usable index (Python, in place of the compiled
    walk) finds the messages, schemas and channels the ``mcap`` package's chunk split finds;
    a chunk cut short gives the messages of its whole records and an error code unless it was
    cut between records; bytes after the records (random, or zeros) leave those messages."""
    data, ends = _valid_chunk(records)
    messages, ops = _official(data)
    assert _walked(data, base) == (0, messages, ops)
    k = max(0, len(data) - cut)
    err, got, _ = _walked(data[:k], base)
    whole = sum(end <= k for end in ends)
    assert got == _official(data[: ends[whole - 1]] if whole else b"")[0]
    assert (err == 0) == (k == 0 or k in ends)
    assert err in (0, 1, 2)
    err, got, _ = _walked(data + noise, base)
    assert got[: len(messages)] == messages
    if not noise.strip(b"\x00"):  # zeros only: empty records, then a short tail or nothing
        assert got == messages
        assert (err == 0) == (len(noise) % 9 == 0)


def test_a_damaged_record_under_an_exact_index_is_left_to_the_walk() -> None:
    data, index = _chunk([(5, 1, 10, b"abc"), (5, 2, 20, b"defg")])
    damaged = bytearray(data)
    damaged[1:9] = struct.pack("<Q", 2**40)  # the first message's length, past the chunk
    buf = np.frombuffer(bytes(damaged), dtype=np.uint8)
    assert _scan_indexed(buf, 0, _index_records(index)) is None
    assert _walk(bytes(damaged), 0)[2] == 2  # "a record runs past the chunk end"
    late = bytearray(data)
    late[15:23] = struct.pack("<Q", 2**63)  # the first message's log time, beyond int64
    buf = np.frombuffer(bytes(late), dtype=np.uint8)
    assert _scan_indexed(buf, 0, _index_records(index)) is None
    assert _walk(bytes(late), 0)[:3] == (0, 0, 4)  # "a message log time beyond the int64 range"
    assert _walk(data[:5], 0)[2] == 1  # "a record header runs past the chunk end"
    short = struct.pack("<BQ", 5, 21) + bytes(21) + data
    assert _walk(short, 0)[:3] == (0, 0, 3)  # "a message record shorter than its fixed fields"
    assert set(mcap_reader._WALK_ERRORS) == {1, 2, 3, 4, 5}  # 5: tests/ingest/test_hostile_mcap.py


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
    through the indexes, then with the index path turned off: the same batches, which are the
    messages the official reader reads."""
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
    official = read_mcap_messages(path)
    assert [int(t) for _, times, _ in walked for t in times] == [m.log_time for m in official]
    assert [raw for _, _, r in walked for raw in r] == [m.data for m in official]


def test_an_mcap_is_ingested_without_numba_with_its_indexes_or_without(tmp_path: Path) -> None:
    """A fresh process reads a whole file through its indexes, then with the index path turned
    off (every chunk walked): numba is never imported (its first dispatch costs 0.3 s of every
    ingest process; issue 30 removed the compiled walk)."""
    path = tmp_path / "indexed.mcap"
    write_mcap(path, _messages(500), chunk_size=1024)
    code = (
        "import sys\nfrom pathlib import Path\n"
        "from preshape.ingest.readers import mcap_reader\n"
        "def read():\n"
        f"    r = mcap_reader.McapReader(Path({str(path)!r})); r.open()\n"
        "    return sum(len(b[0]) for b in r.batches())\n"
        "n = read()\nmcap_reader._scan_indexed = lambda *args: None\n"
        "print(n, read(), 'numba' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["500", "500", "False"]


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
