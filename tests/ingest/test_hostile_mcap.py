"""Issue 29, the MCAP reading path: a channel id re-declared for another topic is the file's
error, bytes after the footer are reported, statistics without repeated channels reconcile,
what is not needed is sought past and one record is bounded, and many tiny chunks cost no
more per message than a few large ones.

Big inputs are sparse files (``truncate`` makes holes, no disk): the tests assert on the bytes
read, never on time.
"""

from __future__ import annotations

import builtins
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from preshape.ingest import IngestError
from preshape.ingest.readers import mcap_reader
from preshape.ingest.readers.mcap_reader import McapReader
from preshape.ingest.readers.raws import Raws
from preshape.ingest.run import ingest_paths
from preshape.ingest.topicmap import load_topic_map
from tests.ingest.fixtures import RawMessage, TrialSpec, read_mcap_messages, write_log, write_mcap

MAGIC = b"\x89MCAP0\r\n"
GiB = 1 << 30


# ---- a raw MCAP writer: records as bytes, so a test can say exactly what the file holds ------
def _s(text: str | bytes) -> bytes:
    data = text.encode() if isinstance(text, str) else text
    return struct.pack("<I", len(data)) + data


def _rec(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _header() -> bytes:
    return _rec(0x01, _s("ros2") + _s("tests"))


def _schema(sid: int, m: RawMessage) -> bytes:
    return _rec(0x03, struct.pack("<H", sid) + _s(m.schema_name) + _s(m.schema_encoding)
                + _s(m.schema_data))  # fmt: skip


def _channel(cid: int, sid: int, topic: str, encoding: str = "cdr") -> bytes:
    return _rec(0x04, struct.pack("<HH", cid, sid) + _s(topic) + _s(encoding) + _s(b""))


def _message(cid: int, log_time: int, data: bytes) -> bytes:
    return _rec(0x05, struct.pack("<HIQQ", cid, 0, log_time, log_time) + data)


def _statistics(counts: dict[int, int]) -> bytes:
    pairs = b"".join(struct.pack("<HQ", c, n) for c, n in sorted(counts.items()))
    body = struct.pack("<QHIIIIQQ", sum(counts.values()), 0, len(counts), 0, 0, 0, 0, 0)
    return _rec(0x0B, body + _s(pairs))


def _close(data: bytes, summary: bytes, crc: int = 0) -> bytes:
    """Data end (with ``crc``), the summary section, the footer and the closing magic."""
    out = data + _rec(0x0F, struct.pack("<I", crc))
    start = len(out) if summary else 0
    return out + summary + _rec(0x02, struct.pack("<QQI", start, 0, 0)) + MAGIC


def _raw_log(
    messages: list[RawMessage], *, repeat_channels: bool = True, before: dict | None = None
) -> tuple[bytes, dict[str, int]]:
    """The messages as a chunkless MCAP (schemas and channels before their first message),
    with statistics; ``before`` maps a message index to extra records written before it.
    Returns the file's bytes and the channel id of each topic."""
    out = bytearray(MAGIC + _header())
    schemas: dict[tuple, int] = {}
    cids: dict[str, int] = {}
    summary = bytearray()
    counts: dict[int, int] = {}
    for k, m in enumerate(messages):
        out += (before or {}).get(k, b"")
        key = (m.schema_name, m.schema_encoding, m.schema_data)
        if key not in schemas:
            schemas[key] = len(schemas) + 1
            out += _schema(schemas[key], m)
            summary += _schema(schemas[key], m)
        if m.topic not in cids:
            cids[m.topic] = len(cids) + 1
            out += _channel(cids[m.topic], schemas[key], m.topic, m.message_encoding)
            if repeat_channels:
                summary += _channel(cids[m.topic], schemas[key], m.topic, m.message_encoding)
        counts[cids[m.topic]] = counts.get(cids[m.topic], 0) + 1
        out += _message(cids[m.topic], m.log_time, m.data)
    return _close(bytes(out), bytes(summary) + _statistics(counts)), cids


def _schema_ids(messages: list[RawMessage]) -> dict[str, int]:
    """The schema id :func:`_raw_log` gives each schema name."""
    sids: dict[str, int] = {}
    for m in messages:
        sids.setdefault(m.schema_name, len(sids) + 1)
    return sids


# ---- counting what is read --------------------------------------------------------------------
class _Counted:
    """A file object that counts the bytes its ``read`` calls return."""

    def __init__(self, fh: Any, tally: list[int]) -> None:
        self._fh = fh
        self._tally = tally

    def read(self, n: int = -1) -> bytes:
        data = self._fh.read(n)
        self._tally[0] += len(data)
        return data

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fh, name)

    def __enter__(self) -> _Counted:
        return self

    def __exit__(self, *exc: object) -> None:
        self._fh.close()


@pytest.fixture
def bytes_read(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Bytes the MCAP reader reads from its files (``tally[0]``)."""
    tally = [0]

    def counted_open(path: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        return _Counted(builtins.open(path, mode, *args, **kwargs), tally)

    monkeypatch.setattr(mcap_reader, "open", counted_open, raising=False)
    return tally


def _read(path: Path, wanted: Any = None) -> tuple[McapReader, list[tuple]]:
    reader = McapReader(path)
    reader.wanted = wanted
    reader.open()
    batches = [(c.copy(), t.copy(), list(r)) for c, t, r in reader.batches()]
    return reader, batches


def _ingest(logs: Path, out: Path) -> tuple[dict, pd.DataFrame, pd.DataFrame]:
    summary = ingest_paths([logs], out, load_topic_map("default"), progress=False, study="t")
    by_file = {Path(f.file).name: f for f in summary.files}
    trials = pd.read_parquet(out / "trials.parquet") if (out / "trials.parquet").exists() else None
    report = pd.read_parquet(out / "ingest_report.parquet")
    return by_file, trials, report


@pytest.fixture(scope="module")
def log_messages(tmp_path_factory: pytest.TempPathFactory) -> list[RawMessage]:
    """The messages of a small log of the log contract (one trial)."""
    src = tmp_path_factory.mktemp("src") / "src.mcap"
    write_log(src, [TrialSpec("B01-test-000", n_frames=20)])
    return read_mcap_messages(src)


# ---- class 9 ----------------------------------------------------------------------------------
def test_a_channel_id_declared_again_for_another_topic_is_that_files_error(
    tmp_path: Path, log_messages: list[RawMessage]
) -> None:
    """Issue 29 class 9: a Channel record re-using the id of /omni/pose for
    /wmra/gripper_pose (same type) re-bound the id for the whole file, so the master's poses
    landed in the gripper columns, status ok. Now the file fails, naming the file, the id and
    both topics, and the good log beside it is ingested."""
    _, cids = _raw_log(log_messages)
    pose = next(m for m in log_messages if m.topic == "/omni/pose")
    rebind = _channel(cids["/omni/pose"], _schema_ids(log_messages)[pose.schema_name],
                      "/wmra/gripper_pose")  # fmt: skip
    data, _ = _raw_log(log_messages, before={len(log_messages) // 2: rebind})
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "rebound.mcap").write_bytes(data)
    write_log(logs / "good.mcap", [TrialSpec("G01-test-000", n_frames=20)])
    by_file, trials, _ = _ingest(logs, tmp_path / "out")
    outcome = by_file["rebound.mcap"]
    assert outcome.status == "failed"
    assert "rebound.mcap" in outcome.error
    assert f"channel id {cids['/omni/pose']}" in outcome.error
    assert "'/omni/pose'" in outcome.error
    assert "'/wmra/gripper_pose'" in outcome.error
    assert by_file["good.mcap"].status == "ok"
    assert set(trials.trial_id) == {"G01-test-000"}


def test_a_channel_id_declared_again_identically_is_the_same_channel(
    tmp_path: Path, log_messages: list[RawMessage]
) -> None:
    """Issue 29 class 9: the same id with the same topic, schema and encoding (MCAP repeats
    Channel records per chunk and in the summary) is no conflict: the batches are those of
    the file without the repetition. Another schema or encoding on the id is a conflict."""
    plain, cids = _raw_log(log_messages)
    sids = _schema_ids(log_messages)
    pose = next(m for m in log_messages if m.topic == "/omni/pose")
    cid, sid = cids["/omni/pose"], sids[pose.schema_name]
    halfway = len(log_messages) // 2
    again, _ = _raw_log(log_messages, before={halfway: _channel(cid, sid, "/omni/pose")})
    (tmp_path / "plain.mcap").write_bytes(plain)
    (tmp_path / "again.mcap").write_bytes(again)
    r1, b1 = _read(tmp_path / "plain.mcap")
    r2, b2 = _read(tmp_path / "again.mcap")
    assert len(b1) == len(b2) == 1
    np.testing.assert_array_equal(b1[0][0], b2[0][0])
    assert b1[0][2] == b2[0][2]
    assert r1.channels == r2.channels
    assert r2.damage is None
    other_schema = sids[next(m for m in log_messages if m.topic == "/trial/event").schema_name]
    for record in (
        _channel(cid, other_schema, "/omni/pose"),
        _channel(cid, sid, "/omni/pose", "ros1"),
    ):
        data, _ = _raw_log(log_messages, before={halfway: record})
        (tmp_path / "other.mcap").write_bytes(data)
        with pytest.raises(IngestError, match=rf"other\.mcap: channel id {cid} is declared"):
            _read(tmp_path / "other.mcap")


# ---- class 12 ---------------------------------------------------------------------------------
def test_two_mcap_files_concatenated_report_the_appended_one(tmp_path: Path) -> None:
    """Issue 29 class 12: a second MCAP file appended to the first was lost with status ok,
    and the file was flagged ``no_footer`` though it has one. Now the bytes after the closing
    magic are damage (``trailing_bytes``, partial) naming the offset where they start; the
    first file's trial is read, its counts reconciled by its own statistics."""
    write_log(tmp_path / "a.mcap", [TrialSpec("B01-test-000", n_frames=20)])
    write_log(tmp_path / "b.mcap", [TrialSpec("B01-test-001", n_frames=25)], seed=5)
    first = (tmp_path / "a.mcap").read_bytes()
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "joined.mcap").write_bytes(first + (tmp_path / "b.mcap").read_bytes())
    by_file, trials, report = _ingest(logs, tmp_path / "out")
    outcome = by_file["joined.mcap"]
    assert outcome.status == "partial"
    assert f"from offset {len(first)}" in outcome.error
    assert "another MCAP file appended" in outcome.error
    row = report[(report.file == "joined.mcap") & report.topic.isna()].iloc[0]
    flags = row["flags"].split(",")
    assert "trailing_bytes" in flags
    assert "no_footer" not in flags
    assert set(trials.trial_id) == {"B01-test-000"}
    topics = report[(report.file == "joined.mcap") & report.topic.notna()]
    assert (topics.declared == topics.read).all()  # the first file's statistics, not the second's


def test_a_footer_without_the_closing_magic_is_not_no_footer(tmp_path: Path) -> None:
    """Issue 29 class 12: a footer followed by other bytes than the magic is reported, and
    a well-formed file gets neither flag."""
    write_log(tmp_path / "a.mcap", [TrialSpec("B01-test-000", n_frames=20)])
    data = (tmp_path / "a.mcap").read_bytes()
    reader, _ = _read(tmp_path / "a.mcap")
    assert reader.damage is None
    assert reader.flags == []
    (tmp_path / "b.mcap").write_bytes(data[:-8] + b"garbage!" + b"x" * 100)
    reader, batches = _read(tmp_path / "b.mcap")
    assert "not followed by the closing magic" in reader.damage
    assert "no_footer" not in reader.flags
    assert sum(len(b[0]) for b in batches) > 0


# ---- class 14 ---------------------------------------------------------------------------------
def test_statistics_without_repeated_channels_reconcile_per_channel(
    tmp_path: Path, log_messages: list[RawMessage]
) -> None:
    """Issue 29 class 14: a summary with Statistics but no repeated Channel records gave
    ``partial`` (exit 1) and ``count_excess``/``count_shortfall`` on every topic, though
    every value was exact: the counts were keyed ``<channel N>``. Now they are mapped to
    the topics the data section declares: status ok, declared equals read everywhere."""
    write_mcap(tmp_path / "official" / "official.mcap", log_messages, repeat_channels=False)
    data, _ = _raw_log(log_messages, repeat_channels=False)
    (tmp_path / "raw").mkdir()
    (tmp_path / "raw" / "raw.mcap").write_bytes(data)
    for name in ("official", "raw"):
        by_file, trials, report = _ingest(tmp_path / name, tmp_path / f"out-{name}")
        name += ".mcap"
        assert by_file[name].status == "ok", by_file[name].error
        topics = report[(report.file == name) & report.topic.notna()]
        assert set(topics.topic) == {m.topic for m in log_messages}
        assert (topics.declared == topics.read).all()
        assert not topics["flags"].fillna("").str.contains("count_").any()
        assert list(trials.n_frames) == [20]


def test_statistics_for_a_channel_never_declared_are_a_shortfall_named_by_id(
    tmp_path: Path, log_messages: list[RawMessage]
) -> None:
    """Issue 29 class 14: a count for a channel id that neither the data nor the summary
    declares stays visible as ``<channel N>``, not merged into a topic."""
    data, cids = _raw_log(log_messages, repeat_channels=False)
    counts: dict[int, int] = {}
    for m in log_messages:
        counts[cids[m.topic]] = counts.get(cids[m.topic], 0) + 1
    counts[99] = 3
    body = data[: data.index(_rec(0x0F, struct.pack("<I", 0)))]
    (tmp_path / "x.mcap").write_bytes(_close(body, _statistics(counts)))
    reader, _ = _read(tmp_path / "x.mcap")
    declared = reader.declared
    assert declared is not None
    assert declared["<channel 99>"] == 3
    assert declared["/omni/pose"] == sum(m.topic == "/omni/pose" for m in log_messages)


# ---- class 17 ---------------------------------------------------------------------------------
def test_a_zero_filled_region_is_damage_at_once_not_walked(
    tmp_path: Path, log_messages: list[RawMessage], bytes_read: list[int]
) -> None:
    """Issue 29 class 17: a sparse zero-filled region cost ~0.1 s per MiB walked (0.4 s with
    a footer): opcode 0 is no record, so the read ends where the zeros start, reported with
    the offset; a footer after the zeros does not make the summary read walk them either."""
    data, _ = _raw_log(log_messages)
    data_end = data.index(_rec(0x0F, struct.pack("<I", 0)))
    path = tmp_path / "holes.mcap"
    with open(path, "wb") as f:
        f.write(data[:data_end])
        f.truncate(data_end + 64 * (1 << 20))  # 64 MiB of zeros, no disk
    reader, batches = _read(path)
    assert f"opcode 0 at offset {data_end} is no MCAP record" in reader.damage
    assert "zero-filled" in reader.damage
    assert sum(len(b[0]) for b in batches) == len(log_messages)
    assert bytes_read[0] < len(data) + 4096
    # the same with the summary and footer after the zeros
    bytes_read[0] = 0
    with open(path, "r+b") as f:
        f.seek(data_end + 64 * (1 << 20))
        f.write(data[data_end:])
    reader, batches = _read(path)
    assert f"opcode 0 at offset {data_end}" in reader.damage
    assert bytes_read[0] < 2 * len(data) + 4096


def test_a_record_declaring_6_gib_in_an_8_gib_sparse_file_is_refused_unread(
    tmp_path: Path, log_messages: list[RawMessage], bytes_read: list[int]
) -> None:
    """Issue 29 class 17: one record declaring 6 GiB in an 8 GiB sparse file took 395 s and
    12.25 GB. A chunk, a message on a mapped topic and any needed record longer than the
    limit are refused before allocation, naming the offset, the opcode and the limit; an
    attachment of 6 GiB is sought past; the records after it are read."""
    data, cids = _raw_log(log_messages)
    data_end = data.index(_rec(0x0F, struct.pack("<I", 0)))
    pose = cids["/omni/pose"]
    heads = {
        "chunk": struct.pack("<BQ", 0x06, 6 * GiB) + struct.pack("<QQQII", 0, 0, 6 * GiB, 0, 0)
        + struct.pack("<Q", 6 * GiB - 40),
        "message": struct.pack("<BQ", 0x05, 6 * GiB) + struct.pack("<HIQQ", pose, 0, 1, 1),
        "attachment": struct.pack("<BQ", 0x09, 6 * GiB),
        "metadata": struct.pack("<BQ", 0x0C, 6 * GiB),
    }  # fmt: skip
    for what, head in heads.items():
        path = tmp_path / f"{what}.mcap"
        with open(path, "wb") as f:
            f.write(data[:data_end] + head)
            f.seek(data_end + 9 + 6 * GiB)
            f.write(data[data_end:])
            f.truncate(8 * GiB)  # and zeros after the file's end: 8 GiB in all
        bytes_read[0] = 0
        reader, batches = _read(path)
        assert bytes_read[0] < 2 * len(data) + 4096, what
        assert sum(len(b[0]) for b in batches) == len(log_messages), what
        if what in ("chunk", "message"):
            assert f"at offset {data_end}" in reader.damage, what
            assert str(6 * GiB) in reader.damage
            assert "PRESHAPE_MAX_CHUNK_BYTES" in reader.damage
        if what == "message":
            assert "(opcode 0x05)" in reader.damage
            assert str(256 << 20) in reader.damage
            assert "oversized_record" in reader.flags
        if what == "metadata":
            assert "metadata_skipped" in reader.flags
        # the footer is not at the file's end (zeros are): the walk stops at the footer
        assert "trailing_bytes" in reader.flags, what
        path.unlink()


def test_a_1_gib_message_on_an_unmapped_topic_is_sought_past(
    tmp_path: Path, log_messages: list[RawMessage], bytes_read: list[int]
) -> None:
    """Issue 29 class 17: one 1 GiB message on an unmapped topic cost 2.25 GB: its body is
    now never read (the message is still counted, its data empty), and the log's tables are
    those of the log without it."""
    camera = RawMessage("/camera/image", "tests_msgs/msg/Blob", "ros2msg", b"uint8[] data",
                        "cdr", log_messages[5].log_time, log_messages[5].log_time, b"")  # fmt: skip
    with_camera = [*log_messages[:5], camera, *log_messages[5:]]
    data, cids = _raw_log(with_camera)
    # the camera message record: make its data 1 GiB of zeros (a hole)
    small = _message(cids["/camera/image"], camera.log_time, b"")
    at = data.index(small)
    big_head = struct.pack("<BQ", 0x05, 22 + GiB) + small[9:]
    logs = tmp_path / "logs"
    logs.mkdir()
    path = logs / "camera.mcap"
    with open(path, "wb") as f:
        f.write(data[:at] + big_head)
        f.seek(at + len(big_head) + GiB)
        f.write(data[at + len(small) :])
    plain, _ = _raw_log(log_messages)
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "camera.mcap").write_bytes(plain)

    mapped = {m.topic for m in log_messages}
    reader, batches = _read(path, wanted=lambda ch: ch.topic in mapped)
    assert bytes_read[0] < 2 * len(data)
    assert sum(len(b[0]) for b in batches) == len(with_camera)
    assert reader.declared["/camera/image"] == 1

    from preshape.ingest.detect import detect_file
    from preshape.ingest.logfile import ingest_log
    from preshape.ingest.parts import PartWriter

    results = []
    for folder in (logs, tmp_path / "plain"):
        out = tmp_path / f"parts-{folder.name}"
        out.mkdir()
        writer = PartWriter(out)
        bytes_read[0] = 0
        result = ingest_log(detect_file(folder / "camera.mcap"), load_topic_map("default"),
                            writer, "camera.mcap", "t")  # fmt: skip
        assert bytes_read[0] < 2 * len(data)
        results.append((result, list(writer.trials), writer.n_frames))
        writer.abort()
    (big, big_trials, big_frames), (plain_result, plain_trials, plain_frames) = results
    assert big.damage is None
    assert big.read.pop("/camera/image") == 1
    assert big.read == plain_result.read
    assert big_trials == plain_trials
    assert big_frames == plain_frames == 20


# ---- class 20 ---------------------------------------------------------------------------------
def test_many_tiny_chunks_give_the_tables_of_one_big_chunk(
    tmp_path: Path, log_messages: list[RawMessage]
) -> None:
    """Issue 29 class 20: chunks under 4 KiB made ingest up to 29x slower (``Raws.__len__``
    summed a list on every extend, ``Raws.rows`` masked every buffer per buffer). The tables
    from chunks of 256 bytes (one or two messages each) are those of a single chunk."""
    small, big = tmp_path / "small", tmp_path / "big"
    write_mcap(small / "log.mcap", log_messages, chunk_size=256)
    write_mcap(big / "log.mcap", log_messages, chunk_size=1 << 20)
    tables = []
    for folder in (small, big):
        by_file, trials, _ = _ingest(folder, tmp_path / f"out-{folder.name}")
        assert by_file["log.mcap"].status == "ok"
        frames = pd.read_parquet(tmp_path / f"out-{folder.name}" / "frames.parquet")
        tables.append((trials.drop(columns=["source"], errors="ignore"), frames))
    pd.testing.assert_frame_equal(tables[0][0], tables[1][0])
    pd.testing.assert_frame_equal(tables[0][1], tables[1][1])


def test_raws_length_is_kept_not_summed_and_rows_group_buffers_once() -> None:
    """Issue 29 class 20: ``len`` of a Raws fed by 5000 one-message pieces never walks the
    pieces (they are unreadable here), and ``rows`` over 5000 buffers equals the rows of
    the same messages in one buffer."""
    rng = np.random.default_rng(1)
    messages = [bytes(rng.integers(0, 256, 12, dtype=np.uint8)) for _ in range(5000)]
    raws = Raws()
    for m in messages:
        raws.extend(Raws.from_list([m]))

    class Unwalkable(list):
        def __iter__(self):  # type: ignore[no-untyped-def]
            raise AssertionError("len walked the pending pieces")

    pending = raws._pending
    raws._pending = Unwalkable(pending)
    assert len(raws) == 5000
    raws._pending = pending
    index = np.arange(0, 5000, 3)
    got = raws.rows(index, 12)
    want = Raws.from_list(messages).rows(index, 12)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(raws.take(index).rows(np.arange(len(index)), 12), want)
    assert len(raws.take(index)) == len(index)
    # a few buffers of many messages each: gathered per buffer, in the order asked
    few = Raws()
    for k in range(4):
        few.extend(Raws.from_list(messages[k * 1000 : (k + 1) * 1000]))
    order = rng.permutation(4000)
    np.testing.assert_array_equal(few.rows(order, 12), Raws.from_list(messages).rows(order, 12))


def test_zeros_before_an_indexed_message_are_left_to_the_walk() -> None:
    """Issue 29 class 17: a chunk of zeros whose index lists one message at its end is not
    walked nine bytes at a time by the index check: it is refused there, and the walk of every
    record (which steps over the run of zeros at once) finds the message after the zeros."""
    message = _message(7, 1234, b"abc")
    zeros = 9 * (1 << 17)  # empty records of opcode 0, as the walk reads them
    chunk = bytes(zeros) + message
    index = struct.pack("<HI", 7, 16) + struct.pack("<QQ", 1234, zeros)
    buf = np.frombuffer(chunk, dtype=np.uint8)
    assert mcap_reader._scan_indexed(buf, 0, [index]) is None
    n, _m, err, cids, times, _offsets, lengths, _others, _ops = mcap_reader._walk(chunk, 0)
    assert (n, err, int(cids[0]), int(times[0]), int(lengths[0])) == (1, 0, 7, 1234, 3)


def test_the_data_section_crc_is_checked_unless_a_body_was_sought_past(
    tmp_path: Path, log_messages: list[RawMessage]
) -> None:
    """Issue 29 class 17: seeking past bodies keeps the data-section CRC check for what is
    read whole: a right CRC gives no damage, a flipped byte in a message is reported; once a
    long body was sought past (a 1 MiB message on an unwanted topic) the CRC cannot be
    computed, and no mismatch is claimed."""
    data, _ = _raw_log(log_messages)
    body = data[: data.index(_rec(0x0F, struct.pack("<I", 0)))]
    path = tmp_path / "crc.mcap"
    path.write_bytes(_close(body, b"", zlib.crc32(body)))
    reader, _ = _read(path)
    assert reader.damage is None
    flipped = bytearray(body)
    flipped[-1] ^= 0xFF  # the last message's last byte
    path.write_bytes(_close(bytes(flipped), b"", zlib.crc32(body)))
    reader, _ = _read(path)
    assert "crc_mismatch" in reader.flags
    big = (
        _schema(90, log_messages[0]) + _channel(90, 90, "/camera") + _message(90, 1, bytes(1 << 20))
    )
    flipped += big
    path.write_bytes(_close(bytes(flipped), b"", zlib.crc32(body + big)))
    reader, _ = _read(path, wanted=lambda ch: ch.topic != "/camera")
    assert "crc_mismatch" not in reader.flags
    reader, _ = _read(path)  # every body read: the flipped byte is seen again
    assert "crc_mismatch" in reader.flags


def test_a_schema_id_declared_again_differently_is_that_files_error(
    tmp_path: Path, log_messages: list[RawMessage]
) -> None:
    """Issue 29 class 9: a Schema record re-using an id with another name or definition
    would re-type the channels declared on it after: the file's error, naming the id."""
    pose = next(m for m in log_messages if m.topic == "/omni/pose")
    sid = _schema_ids(log_messages)[pose.schema_name]
    other = RawMessage(**{**pose.__dict__, "schema_data": pose.schema_data + b"\nint32 extra"})
    data, _ = _raw_log(log_messages, before={len(log_messages) // 2: _schema(sid, other)})
    (tmp_path / "schema.mcap").write_bytes(data)
    with pytest.raises(IngestError, match=rf"schema\.mcap: schema id {sid} is declared twice"):
        _read(tmp_path / "schema.mcap")


def test_a_chunk_of_millions_of_empty_records_is_damage_after_the_bound() -> None:
    """Issue 29 class 17: a chunk crafted of empty records of an opcode the reader does not know
    (each stepped over by the walk, one loop turn apiece) is damage once it holds more records
    that are not messages than any writer puts in a chunk; the messages before them are kept,
    and a chunk with a few such records beside its messages reads as before."""
    message = _message(7, 1234, b"abc")
    unknown = struct.pack("<BQ", 0x80, 0)  # a private opcode, empty: readers skip it
    bound = mcap_reader._MAX_OTHER_RECORDS
    crafted = message + unknown * (bound + 1) + message
    n, _m, err, cids, _times, _offsets, _lengths, _others, _ops = mcap_reader._walk(crafted, 0)
    assert err == 5
    assert "not messages" in mcap_reader._WALK_ERRORS[err]
    assert (n, int(cids[0])) == (1, 7)  # the walk stopped at the bound, before the second
    ordinary = message + unknown * 3 + message
    n, _m, err, *_ = mcap_reader._walk(ordinary, 0)
    assert (n, err) == (2, 0)
    zeros_then_message = bytes(9 * (bound + 5)) + message  # one zero run counts once
    n, _m, err, *_ = mcap_reader._walk(zeros_then_message, 0)
    assert (n, err) == (1, 0)
