"""Issue 12: hostile input. One bad file never stops or hangs the others; declared sizes are
checked before anything is allocated; clocks and values that cannot be are failures or named
flags; a topic map and a sweep that cannot be are refused where they are read.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import pandas as pd
import pytest

from preshape.cli import main
from preshape.ingest import IngestError
from preshape.ingest.run import ingest_paths
from preshape.ingest.topicmap import BUILTIN_DIR, load_topic_map
from tests.ingest.fixtures import TrialSpec, read_mcap_messages, write_log, write_mcap

GOOD = "G01-test-000"


def _ingest(logs: Path, out: Path, topic_map: str = "default"):
    """Ingest ``logs`` beside a good log; the good log is always fully ingested."""
    write_log(logs / "good.mcap", [TrialSpec(GOOD, n_frames=30)])
    summary = ingest_paths([logs], out, load_topic_map(topic_map), progress=False, study="t")
    by_file = {Path(f.file).name: f for f in summary.files}
    assert by_file["good.mcap"].status == "ok"
    trials = pd.read_parquet(out / "trials.parquet")
    assert GOOD in set(trials.trial_id)
    return summary, by_file, trials.set_index("trial_id")


def _rewrite(src: Path, dst: Path, change, **options) -> None:
    messages = read_mcap_messages(src)
    for m in messages:
        change(m)
    write_mcap(dst, messages, **options)


# ---- one bad file never stops or hangs the others ---------------------------------------------


def test_a_fifo_in_the_input_folder_is_reported_and_skipped(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    os.mkfifo(logs / "pipe.mcap")  # opened, it would block forever waiting for a writer
    _, by_file, _ = _ingest(logs, tmp_path / "out")
    assert by_file["pipe.mcap"].status == "failed"
    assert "a FIFO" in by_file["pipe.mcap"].error
    # named explicitly on the command line, too; the exit code says not everything was read
    code = main(["ingest", str(logs / "pipe.mcap"), str(logs), "--out", str(tmp_path / "o2")])
    assert code == 1
    captured = capsys.readouterr()
    assert "a FIFO" in captured.out
    assert "Traceback" not in captured.err


def test_a_log_time_beyond_int64_is_that_files_failure(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    write_log(src, [TrialSpec("B01-test-000", n_frames=20)])
    logs = tmp_path / "logs"
    first = {"done": False}

    def beyond(m) -> None:
        if m.topic == "/omni/pose" and not first["done"]:
            m.log_time = 2**63 + 5
            first["done"] = True

    # unchunked: the loose-message path (chunked ones are skipped chunk by chunk)
    _rewrite(src, logs / "huge_time.mcap", beyond, use_chunking=False)
    _, by_file, _ = _ingest(logs, tmp_path / "out")
    outcome = by_file["huge_time.mcap"]
    assert outcome.status != "ok"
    assert "huge_time.mcap" in outcome.error


def test_a_text_timestamp_in_a_ros2_sqlite_bag_is_that_files_failure(tmp_path: Path) -> None:
    import sqlite3

    logs = tmp_path / "logs"
    bag = logs / "textstamp"
    write_log(bag, [TrialSpec("B01-test-000", n_frames=20)], fmt="ros2-sqlite")
    db = next(bag.glob("*.db3"))
    with sqlite3.connect(db) as con:
        con.execute("UPDATE messages SET timestamp = 'soon' WHERE id = 3")
    _, by_file, _ = _ingest(logs, tmp_path / "out")
    outcome = by_file["textstamp"]
    assert outcome.status == "failed"
    assert "textstamp" in outcome.error


def test_negated_ros2_timestamps_are_refused_not_collapsed(tmp_path: Path) -> None:
    import sqlite3

    logs = tmp_path / "logs"
    bag = logs / "negated"
    write_log(bag, [TrialSpec("B01-test-000", n_frames=20)], fmt="ros2-sqlite")
    with sqlite3.connect(next(bag.glob("*.db3"))) as con:
        con.execute("UPDATE messages SET timestamp = -timestamp")
    _, by_file, trials = _ingest(logs, tmp_path / "out")
    assert by_file["negated"].status == "failed"
    assert "is negative (before 1970)" in by_file["negated"].error
    assert "B01-test-000" not in trials.index


# ---- resource exhaustion from declared sizes --------------------------------------------------


def _mcap_with_a_lying_chunk(path: Path, declared: int) -> None:
    """A valid MCAP whose first chunk declares ``declared`` uncompressed bytes."""
    src = path.with_suffix(".src")
    write_log(src, [TrialSpec("B01-test-000", n_frames=200)], compression="zstd", chunk_size=4096)
    data = bytearray(src.read_bytes())
    pos = 8
    while pos < len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:  # chunk: start, end, uncompressed size, crc, ...
            struct.pack_into("<Q", data, pos + 9 + 16, declared)
            struct.pack_into("<I", data, pos + 9 + 24, 0)  # no CRC, so only the size lies
            break
        pos += 9 + length
    path.write_bytes(bytes(data))
    src.unlink()


def test_a_chunk_declaring_500_mib_is_refused_before_decompression(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    _mcap_with_a_lying_chunk(logs / "bomb.mcap", 500 << 20)
    _, by_file, _ = _ingest(logs, tmp_path / "out")
    outcome = by_file["bomb.mcap"]
    assert outcome.status == "partial"
    assert "declares 524288000 uncompressed bytes" in outcome.error
    assert "PRESHAPE_MAX_CHUNK_BYTES" in outcome.error


def test_a_record_longer_than_the_rest_of_the_file_ends_the_read(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    src = tmp_path / "src.mcap"
    write_log(src, [TrialSpec("B01-test-000", n_frames=20)])
    data = bytearray(src.read_bytes())
    _op, length = struct.unpack_from("<BQ", data, 8)  # the header record
    struct.pack_into("<Q", data, 8 + 9 + length + 1, len(data) - 20)  # next record: too long
    (logs / "long.mcap").write_bytes(bytes(data))
    _, by_file, _ = _ingest(logs, tmp_path / "out")
    outcome = by_file["long.mcap"]
    assert outcome.status != "ok"
    assert "runs past the end of the file" in (outcome.error or "")


def test_a_topic_map_count_of_1e11_is_refused_at_once(tmp_path: Path) -> None:
    text = (BUILTIN_DIR / "default.toml").read_text()
    big = text.replace("count = 6", "count = 100000000000", 1)
    assert big != text
    (tmp_path / "big.toml").write_text(big)
    with pytest.raises(IngestError, match=r"count must be an integer in \[1, \d\]"):
        load_topic_map(tmp_path / "big.toml")


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("samples", "1_000_000_000_000", "[random] samples = 1000000000000 points"),
        ("subjects", "1_000_000_000", "subjects = 1000000000"),
    ],
)
def test_a_sweep_too_large_for_any_machine_is_refused_with_how_to_override(
    key: str, value: str, message: str
) -> None:
    from preshape.sweeps.errors import SweepError
    from preshape.sweeps.spec import parse_sweep

    subjects = value if key == "subjects" else "4"
    samples = value if key == "samples" else "4"
    sweep = f'study = "smoke"\nname = "big"\nsubjects = {subjects}\n'
    random = f"[random]\nsamples = {samples}\ns_up = {{low = 1.0, high = 5.0}}\n"
    with pytest.raises(SweepError, match="PRESHAPE_SWEEP_MAX") as info:
        parse_sweep(f"[sweep]\n{sweep}{random}")
    assert message in str(info.value)


def test_a_1000_to_the_4_grid_is_refused() -> None:
    from preshape.sweeps.errors import SweepError
    from preshape.sweeps.spec import PARAMETERS, parse_sweep

    floats = [n for n, p in PARAMETERS.items() if p.kind is float][:4]
    assert len(floats) == 4
    grid = "".join(
        f"{n} = [{', '.join(str(PARAMETERS[n].default) for _ in range(1000))}]\n" for n in floats
    )
    with pytest.raises(SweepError, match=r"1000 x 1000 x 1000 x 1000 = 1000000000000 points"):
        parse_sweep(f'[sweep]\nstudy = "smoke"\nname = "grid"\n[grid]\n{grid}')


@pytest.mark.parametrize("name", ["..", ".", "../elsewhere", ".hidden"])
def test_a_sweep_name_that_is_not_one_path_component_is_refused(name: str) -> None:
    from preshape.sweeps.errors import SweepError
    from preshape.sweeps.spec import parse_sweep

    text = f'[sweep]\nstudy = "smoke"\nname = "{name}"\n[grid]\ns_up = [3.0]\n'
    with pytest.raises(SweepError, match="cannot name a file or folder"):
        parse_sweep(text)


# ---- clocks and values that cannot be ---------------------------------------------------------


def test_a_complete_before_its_start_is_not_a_completed_empty_trial(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    trials = write_log(src, [TrialSpec("B01-test-000", n_frames=40)])
    t = trials[0].t_ns
    logs = tmp_path / "logs"
    seen = {"n": 0}

    def early_complete(m) -> None:
        if m.topic == "/trial/event":
            seen["n"] += 1
            if seen["n"] == 2:  # the complete, stamped before the start
                m.log_time = int(t[0]) - 1_000_000

    _rewrite(src, logs / "early.mcap", early_complete)
    _, by_file, trials_table = _ingest(logs, tmp_path / "out")
    outcome = by_file["early.mcap"]
    assert outcome.status == "partial"
    assert "outside any trial" in outcome.error
    row = trials_table.loc["B01-test-000"]
    assert not row.completed
    assert row.n_frames == 40
    assert "no_end_event" in row.quality_flags


def test_a_complete_without_a_start_is_flagged_not_a_completed_trial(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    write_log(src, [TrialSpec("B01-test-000", n_frames=40)])
    logs = tmp_path / "logs"
    messages = [m for m in read_mcap_messages(src) if m.topic != "/trial/event"]
    events = [m for m in read_mcap_messages(src) if m.topic == "/trial/event"]
    write_mcap(logs / "nostart.mcap", messages + events[1:])  # the complete only
    _, by_file, trials_table = _ingest(logs, tmp_path / "out")
    outcome = by_file["nostart.mcap"]
    assert outcome.status == "partial"
    assert "outside any trial" in outcome.error
    row = trials_table.loc["nostart"]
    assert not row.completed
    assert "no_start_event" in row.quality_flags


def test_all_equal_log_times_are_not_a_one_frame_ok_trial(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    trials = write_log(src, [TrialSpec("B01-test-000", n_frames=60)], events=False)
    t0 = int(trials[0].t_ns[0])
    logs = tmp_path / "logs"

    def same(m) -> None:
        m.log_time = t0

    _rewrite(src, logs / "B01-test-000.mcap", same)
    _, by_file, _ = _ingest(logs, tmp_path / "out")
    outcome = by_file["B01-test-000.mcap"]
    assert outcome.status == "partial"
    assert "59 of 60 messages share a log time" in outcome.error


def test_a_day_long_gap_inside_a_trial_leaves_it_out_and_says_so(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    trials = write_log(src, [TrialSpec("B01-test-000", n_frames=60)])
    t = trials[0].t_ns
    logs = tmp_path / "logs"
    day = 86_400 * 10**9

    def jump(m) -> None:
        if m.log_time > t[30]:
            m.log_time += day

    _rewrite(src, logs / "jump.mcap", jump)
    _, by_file, trials_table = _ingest(logs, tmp_path / "out")
    outcome = by_file["jump.mcap"]
    assert outcome.status == "partial"
    assert "jumps by 86400 s inside the trial" in outcome.error
    assert "B01-test-000" not in trials_table.index


def test_a_nan_quality_threshold_is_refused(tmp_path: Path) -> None:
    text = (BUILTIN_DIR / "default.toml").read_text()
    bad = text.replace("gap_factor = 5.0", "gap_factor = nan", 1)
    assert bad != text
    (tmp_path / "bad.toml").write_text(bad)
    with pytest.raises(IngestError, match="positive finite number"):
        load_topic_map(tmp_path / "bad.toml")


def test_an_empty_clock_and_two_streams_on_one_topic_are_refused(tmp_path: Path) -> None:
    text = (BUILTIN_DIR / "default.toml").read_text()
    noclock = text.replace('clock = ["master_pose", "master_joints"]', "clock = []")
    assert noclock != text
    (tmp_path / "noclock.toml").write_text(noclock)
    with pytest.raises(IngestError, match="clock and each required_any group"):
        load_topic_map(tmp_path / "noclock.toml")
    twice = text.replace('topic = "/omni/joint_states"', 'topic = "/omni/pose"', 1)
    assert twice != text
    (tmp_path / "twice.toml").write_text(twice)
    with pytest.raises(IngestError, match="both read"):
        load_topic_map(tmp_path / "twice.toml")


def test_a_nan_joint_limit_is_refused(tmp_path: Path) -> None:
    text = (BUILTIN_DIR / "default.toml").read_text()
    nan = text.replace("lower_deg = [-10.0,", "lower_deg = [nan,", 1)
    assert nan != text
    (tmp_path / "nan.toml").write_text(nan)
    with pytest.raises(IngestError, match="finite numbers"):
        load_topic_map(tmp_path / "nan.toml")


# ---- conflicting definitions, unknown definition encodings, names ----------------------------


def test_two_different_embedded_definitions_of_one_type_are_refused(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    write_log(src, [TrialSpec("B01-test-000", n_frames=20)])
    logs = tmp_path / "logs"
    point = b"float64 x\nfloat64 y\nfloat64 z"
    swapped = {"n": 0}

    def swap_xy(m) -> None:
        if m.topic == "/wmra/gripper_pose" and point in m.schema_data:
            m.schema_data = m.schema_data.replace(point, b"float64 y\nfloat64 x\nfloat64 z")
            swapped["n"] += 1

    _rewrite(src, logs / "swapped.mcap", swap_xy)
    assert swapped["n"] == 20
    _, by_file, _trials = _ingest(logs, tmp_path / "out")
    outcome = by_file["swapped.mcap"]
    assert outcome.status == "failed"
    assert "two different embedded definitions of geometry_msgs/msg/Point" in outcome.error


def test_a_ros2_bag_with_unknown_definition_rows_is_read_with_the_built_in_types(
    tmp_path: Path,
) -> None:
    import sqlite3

    logs = tmp_path / "logs"
    bag = logs / "unknown_defs"
    specs = write_log(bag, [TrialSpec("B01-test-000", n_frames=25)], fmt="ros2-sqlite")
    with sqlite3.connect(next(bag.glob("*.db3"))) as con:
        # what newer rosbag2 writes when it has no definition for a type
        con.execute(
            "UPDATE message_definitions SET encoding = 'unknown', encoded_message_definition = ''"
        )
    _, by_file, trials = _ingest(logs, tmp_path / "out")
    assert by_file["unknown_defs"].status == "ok", by_file["unknown_defs"].error
    assert trials.loc["B01-test-000"].n_frames == 25
    frames = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    px = frames[frames.trial_id == "B01-test-000"].master_px.to_numpy()
    assert (px == specs[0].arrays["master_p"][:, 0]).all()


@pytest.mark.parametrize(("given", "stored"), [("..", "_."), (".", "_"), ("../../x", "_._.._x")])
def test_trial_ids_that_are_not_one_path_component_are_sanitised(
    tmp_path: Path, given: str, stored: str
) -> None:
    logs = tmp_path / "logs"
    write_log(logs / "dots.mcap", [TrialSpec(given, n_frames=20)])
    _, by_file, trials = _ingest(logs, tmp_path / "out")
    assert by_file["dots.mcap"].status == "ok"
    assert stored in trials.index
    assert "trial_id_sanitised" in trials.loc[stored].quality_flags


def test_values_that_cannot_be_are_flagged_by_name(tmp_path: Path) -> None:
    def spoil(a) -> None:
        a["master_p"][3, 0] = float("inf")
        a["gripper_p"][4, 1] = 1e308  # no unit makes this a position (not "mm")
        a["intention"][5] = 7  # the scene has two configurations

    src = tmp_path / "logs" / "spoilt.mcap"
    write_log(src, [TrialSpec("B01-test-000", n_frames=30)], mutate=spoil)
    _, _, trials = _ingest(tmp_path / "logs", tmp_path / "out")
    flags = trials.loc["B01-test-000"].quality_flags.split(",")
    assert "infinite:/omni/pose" in flags
    assert "impossible_position:/wmra/gripper_pose" in flags
    assert "mm_units:/wmra/gripper_pose" not in flags
    assert "index_out_of_range:/intention" in flags


def test_a_ros1_chunk_never_decompresses_past_its_declared_size() -> None:
    """The scan of an unindexed bag: a chunk header's size bounds the output (a 1 MB lz4 or
    bz2 bomb declaring 1000 bytes yields 1001 and is refused), and a size beyond the limit is
    refused before decompressing."""
    import bz2

    import lz4.frame

    from preshape.ingest.readers.rosbag1_scan import _decompress, _ScanError

    zeros = b"\0" * 1_000_000
    for compression, packed in (("lz4", lz4.frame.compress(zeros)), ("bz2", bz2.compress(zeros))):
        assert _decompress(compression, packed, len(zeros)) == zeros
        with pytest.raises(_ScanError, match="inflate past the 1000 bytes declared"):
            _decompress(compression, packed, 1000)
        with pytest.raises(_ScanError, match="PRESHAPE_MAX_CHUNK_BYTES"):
            _decompress(compression, packed, 600 << 20)
        # a second stream after the declared one (bz2.decompress would inflate it too)
        with pytest.raises(_ScanError, match=r"more .* data after its stream ends"):
            _decompress(compression, packed + packed, len(zeros))


def _ros1_bag_with_a_chunk_size(path: Path, declared: int) -> None:
    """An indexed, bz2-compressed ROS 1 bag whose first chunk header's ``size`` is changed."""
    write_log(
        path, [TrialSpec("B01-test-000", n_frames=200)], fmt="bag", compression="bz2",
        chunk_size=4096,
    )  # fmt: skip
    data = bytearray(path.read_bytes())
    at = data.index(b"size=", data.index(b"compression=bz2"))
    struct.pack_into("<I", data, at + 5, declared)
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    ("declared", "message"),
    [
        (500 << 20, "declares 524288000 uncompressed bytes, more than"),
        (100, "inflate past the 100 bytes declared"),
    ],
)
def test_an_indexed_ros1_chunk_is_bounded_by_its_declared_size(
    tmp_path: Path, declared: int, message: str
) -> None:
    """rosbags inflates a chunk to whatever it expands to; preshape checks each chunk header of
    an indexed bag before reading and stops inflating one byte past what it declares."""
    logs = tmp_path / "logs"
    logs.mkdir()
    _ros1_bag_with_a_chunk_size(logs / "bomb.bag", declared)
    _, by_file, trials = _ingest(logs, tmp_path / "out")
    outcome = by_file["bomb.bag"]
    assert outcome.status == "failed"
    assert message in outcome.error
    assert "bomb.bag" in outcome.error
    assert "B01-test-000" not in trials.index


def test_a_message_stamped_at_the_int64_maximum_is_said_not_silently_dropped(
    tmp_path: Path,
) -> None:
    import sqlite3

    logs = tmp_path / "logs"
    bag = logs / "sentinel"
    write_log(bag, [TrialSpec("B01-test-000", n_frames=30)], fmt="ros2-sqlite")
    with sqlite3.connect(next(bag.glob("*.db3"))) as con:
        (topic_id,) = con.execute(
            "SELECT id FROM topics WHERE name = '/wmra/joint_states'"
        ).fetchone()
        (mid,) = con.execute(
            "SELECT id FROM messages WHERE topic_id = ? ORDER BY timestamp LIMIT 1 OFFSET 10",
            (topic_id,),
        ).fetchone()
        con.execute("UPDATE messages SET timestamp = ? WHERE id = ?", (2**63 - 1, mid))
    _, by_file, _ = _ingest(logs, tmp_path / "out")
    outcome = by_file["sentinel"]
    assert outcome.status == "partial"
    assert "1 message(s) stamped at the int64 maximum" in outcome.error
    assert "declared" not in outcome.error  # counted as read: one cause, one message


def test_the_salvaged_last_frame_of_a_truncated_log_is_null_not_repeated(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    specs = write_log(src, [TrialSpec("B01-test-000", n_frames=40)])
    t = specs[0].t_ns
    messages = sorted(read_mcap_messages(src), key=lambda m: m.log_time)  # frame by frame
    # the recording stops after frame 30's master pose, before its arm joints
    last = next(
        i for i, m in enumerate(messages) if m.topic == "/omni/pose" and m.log_time == t[30]
    )
    whole = tmp_path / "whole.mcap"
    write_mcap(whole, messages[: last + 1], use_chunking=False)
    data = whole.read_bytes()
    pos = 8
    while True:  # cut at the DataEnd record: the footer is gone, every message is whole
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x0F:
            break
        pos += 9 + length
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "cut.mcap").write_bytes(data[:pos])
    _, by_file, trials = _ingest(logs, tmp_path / "out")
    assert by_file["cut.mcap"].status == "partial"
    assert "truncated" in trials.loc["B01-test-000"].quality_flags
    frames = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    mine = frames[frames.trial_id == "B01-test-000"].reset_index(drop=True)
    assert len(mine) == 31
    q = specs[0].arrays["q"]
    assert mine.q_0[29] == q[29, 0]
    assert pd.isna(mine.q_0[30])  # not q[29] again: nothing is known there


def test_a_trial_whose_clock_stream_has_no_messages_is_not_ok(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    second = 1_700_000_010_000_000_000
    write_log(
        src,
        [TrialSpec("B01-test-000", n_frames=30), TrialSpec("B01-test-001", t0_ns=second)],
    )
    logs = tmp_path / "logs"
    kept = [
        m
        for m in read_mcap_messages(src)
        if not (m.topic.startswith("/omni/") and m.log_time >= second)
    ]
    write_mcap(logs / "silent.mcap", kept)
    _, by_file, trials = _ingest(logs, tmp_path / "out")
    outcome = by_file["silent.mcap"]
    assert outcome.status == "partial"
    assert "trial B01-test-001: no clock stream samples (0 frames)" in outcome.error
    assert trials.loc["B01-test-000"].n_frames == 30
