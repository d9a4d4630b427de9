"""Issue 29, ingest's side of ROS bags, detection, discovery and messages: a compressed bag
is hashed by every file read and labelled by what it is, definitions are parsed as their
writers write them, a ROS 1 chunk is bounded as an MCAP one, counts and trees that cannot be
are one log's problem, limits are parsed once, and errors speak the file's terms.
"""

from __future__ import annotations

import bz2
import os
import re
import shutil
import struct
import tempfile
from pathlib import Path

import pandas as pd
import pytest
import zstandard

from preshape.cli import main
from preshape.ingest import IngestError
from preshape.ingest.detect import MAX_DEPTH, discover
from preshape.ingest.readers.rosbag_readers import Ros1Reader
from preshape.ingest.run import ingest_paths
from preshape.ingest.topicmap import load_topic_map
from preshape.ingest.typestores import TypeRegistry
from tests.ingest.fixtures import TrialSpec, read_mcap_messages, write_log, write_mcap

GOOD = "G01-test-000"


def _ingest(logs: Path, out: Path, paths: list[Path] | None = None):
    """Ingest ``logs`` beside a good log; the good log is always fully ingested."""
    write_log(logs / "good.mcap", [TrialSpec(GOOD, n_frames=30)])
    summary = ingest_paths(
        paths or [logs], out, load_topic_map("default"), progress=False, study="t"
    )
    by_file = {f.file: f for f in summary.files}
    assert by_file["good.mcap"].ingested
    trials = pd.read_parquet(out / "trials.parquet")
    assert GOOD in set(trials.trial_id)
    return summary, by_file, trials.set_index("trial_id")


# ---- class 10: compressed ROS 2 bags, plain MCAP in a folder of its name ----------------------


def _zstd_mcap_bag(folder: Path, trial_id: str) -> None:
    """A ROS 2 bag with mcap storage compressed whole by zstd, as ``ros2 bag record
    --compression-mode file`` leaves it: ``<name>.mcap.zstd`` listed in metadata.yaml."""
    write_log(folder, [TrialSpec(trial_id, n_frames=30)], "ros2-mcap")
    plain = folder / f"{folder.name}.mcap"
    packed = folder / f"{folder.name}.mcap.zstd"
    packed.write_bytes(zstandard.ZstdCompressor().compress(plain.read_bytes()))
    plain.unlink()
    meta = folder / "metadata.yaml"
    text = meta.read_text(encoding="utf-8").replace(f"{plain.name}", packed.name)
    text = text.replace("compression_mode: ''", "compression_mode: file")
    text = text.replace("compression_format: ''", "compression_format: zstd")
    assert "compression_mode: file" in text
    meta.write_text(text, encoding="utf-8")


def _zstd_sqlite_bag(folder: Path, trial_id: str) -> None:
    write_log(folder, [TrialSpec(trial_id, n_frames=30)], "ros2-sqlite", compression="zstd")


@pytest.mark.parametrize(
    ("make", "label"),
    [(_zstd_sqlite_bag, "ros2-sqlite3+zstd"), (_zstd_mcap_bag, "ros2-mcap+zstd")],
)
def test_a_file_compressed_bag_is_read_again_when_its_storage_changes(
    tmp_path: Path, make, label: str
) -> None:
    """Issue 29 class 10: a zstd file-compressed bag (sqlite3 or mcap storage) whose storage
    file changed while ``metadata.yaml`` did not is read again (the content hash covers every
    file read, not only ``metadata.yaml``), and is labelled by its storage and compression."""
    logs = tmp_path / "logs"
    make(logs / "bag", "B01-test-000")
    make(tmp_path / "other" / "bag", "B01-test-999")  # same metadata.yaml, other trial
    other = tmp_path / "other" / "bag"
    assert (other / "metadata.yaml").read_bytes() == (logs / "bag" / "metadata.yaml").read_bytes()
    _, by_file, trials = _ingest(logs, tmp_path / "out")
    assert by_file["bag"].status == "ok"
    assert by_file["bag"].format == label
    assert trials.loc["B01-test-000", "source_format"] == label
    # only the storage file changes: the bag is read again, its new trial replaces the old
    storage = next(p for p in other.iterdir() if p.name != "metadata.yaml")
    shutil.copyfile(storage, logs / "bag" / storage.name)
    _, by_file, trials = _ingest(logs, tmp_path / "out")
    assert by_file["bag"].status == "ok"  # not "skipped"
    assert "B01-test-999" in trials.index
    assert "B01-test-000" not in trials.index
    # and a run with nothing changed reuses it
    _, by_file, _ = _ingest(logs, tmp_path / "out")
    assert by_file["bag"].status == "skipped"


def test_a_plain_mcap_in_a_folder_of_its_name_is_a_plain_mcap(tmp_path: Path) -> None:
    """Issue 29 class 10: ``X/X.mcap`` without ``metadata.yaml``, written by an MCAP writer
    (no rosbag2 channel metadata), is ingested as the MCAP it is, not as a recovered bag;
    the same name holding rosbag2 storage is still a recovered bag."""
    logs = tmp_path / "logs"
    write_log(logs / "X" / "X.mcap", [TrialSpec("B01-test-000", n_frames=30)])
    write_log(logs / "bag2", [TrialSpec("B01-test-001", n_frames=30)], "ros2-mcap")
    (logs / "bag2" / "metadata.yaml").unlink()
    _, by_file, trials = _ingest(logs, tmp_path / "out")
    plain = by_file["X/X.mcap"]
    assert plain.status == "ok"
    assert plain.format == "mcap"
    assert trials.loc["B01-test-000", "source_format"] == "mcap"
    report = pd.read_parquet(tmp_path / "out" / "ingest_report.parquet")
    head = report[report.topic.isna()].set_index("file")
    assert "recovered" not in head.loc["X/X.mcap", "flags"]
    assert "recovered" in head.loc["bag2", "flags"].split(",")
    assert trials.loc["B01-test-001", "source_format"] == "ros2-mcap"


# ---- class 15: definitions as their writers write them ----------------------------------------


def _idl(pkg: str, name: str, includes: list[str], body: str) -> str:
    """One ``.idl`` file as ``rosidl_adapter`` writes it for a ``.msg``."""
    inc = "".join(f'#include "{i}"\n' for i in includes)
    return (
        "// generated from rosidl_adapter/resource/msg.idl.em\n"
        f"// with input from {pkg}/msg/{name}.msg\n"
        "// generated code does not contain a copyright notice\n\n"
        f"{inc}\nmodule {pkg} {{\n  module msg {{\n    struct {name} {{\n{body}    }};\n"
        "  };\n};\n"
    )


_POSE_STAMPED_IDL = [
    _idl(
        "geometry_msgs",
        "PoseStamped",
        ["geometry_msgs/msg/Pose.idl", "std_msgs/msg/Header.idl"],
        "      std_msgs::msg::Header header;\n\n      geometry_msgs::msg::Pose pose;\n",
    ),
    _idl(
        "geometry_msgs",
        "Pose",
        ["geometry_msgs/msg/Point.idl", "geometry_msgs/msg/Quaternion.idl"],
        '      @verbatim (language="comment", text=\n'
        '        "This represents a position in free space.")\n'
        "      geometry_msgs::msg::Point position;\n\n"
        "      geometry_msgs::msg::Quaternion orientation;\n",
    ),
    _idl("geometry_msgs", "Point", [], "      double x;\n\n      double y;\n\n      double z;\n"),
    _idl(
        "geometry_msgs",
        "Quaternion",
        [],
        "".join(
            f"      @default (value={v})\n      double {k};\n\n"
            for k, v in (("x", 0.0), ("y", 0.0), ("z", 0.0), ("w", 1.0))
        ),
    ),
    _idl(
        "std_msgs",
        "Header",
        ["builtin_interfaces/msg/Time.idl"],
        "      builtin_interfaces::msg::Time stamp;\n\n      string frame_id;\n",
    ),
    _idl("builtin_interfaces", "Time", [], "      int32 sec;\n\n      uint32 nanosec;\n"),
]
_NAMES = ["PoseStamped", "Pose", "Point", "Quaternion", "Header", "Time"]
_PKGS = ["geometry_msgs"] * 4 + ["std_msgs", "builtin_interfaces"]


def _ros2idl_schema() -> str:
    """The ros2idl schema of ``geometry_msgs/msg/PoseStamped`` as rosbag2 and ``mcap_ros2``
    write it: the type's IDL, then each type it uses after a separator and ``IDL:`` line."""
    sep = "=" * 80 + "\n"
    deps = zip(_PKGS[1:], _NAMES[1:], _POSE_STAMPED_IDL[1:], strict=True)
    return _POSE_STAMPED_IDL[0] + "".join(f"{sep}IDL: {p}/msg/{n}\n{t}" for p, n, t in deps)


def test_crlf_and_rosidl_definitions_decode_like_the_plain_ones(tmp_path: Path) -> None:
    """Issue 29 class 15: every schema stored with CRLF line ends, and the master pose's
    schema as ros2idl with rosidl's ``#include`` lines (CRLF too), give the same tables as
    the log they were rewritten from."""
    src = tmp_path / "src.mcap"
    write_log(src, [TrialSpec("B01-test-000", n_frames=40)])
    messages = read_mcap_messages(src)
    for m in messages:
        if m.topic == "/omni/pose":
            m.schema_encoding = "ros2idl"
            m.schema_data = _ros2idl_schema().encode()
        m.schema_data = m.schema_data.replace(b"\n", b"\r\n")
    write_mcap(tmp_path / "logs" / "crlf.mcap", messages)
    _, by_file, _ = _ingest(tmp_path / "logs", tmp_path / "out")
    assert by_file["crlf.mcap"].status == "ok", by_file["crlf.mcap"].error
    ingest_paths([src], tmp_path / "ref", load_topic_map("default"), progress=False, study="t")

    def frames(out: Path) -> pd.DataFrame:
        table = pd.read_parquet(out / "frames.parquet")
        return table[table.trial_id == "B01-test-000"].reset_index(drop=True)

    got, ref = frames(tmp_path / "out"), frames(tmp_path / "ref")
    assert len(got) == 40
    pd.testing.assert_frame_equal(got, ref)


def test_a_rosidl_definition_with_includes_registers_every_type() -> None:
    """Issue 29 class 15: the registry parses rosidl IDL blocks (comments, ``#include``,
    annotations, CRLF) without the ROS 2 fallback and decodes a message with them."""
    from rosbags.typesys import Stores, get_typestore

    humble = get_typestore(Stores.ROS2_HUMBLE)
    cls = humble.types["geometry_msgs/msg/PoseStamped"]
    header = humble.types["std_msgs/msg/Header"]
    stamp = humble.types["builtin_interfaces/msg/Time"](sec=3, nanosec=4)
    point = humble.types["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0)
    quat = humble.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.6, w=0.8)
    pose = humble.types["geometry_msgs/msg/Pose"](position=point, orientation=quat)
    raw = humble.serialize_cdr(
        cls(header=header(stamp=stamp, frame_id="base"), pose=pose), cls.__msgtype__
    )
    for text in (_ros2idl_schema(), _ros2idl_schema().replace("\n", "\r\n")):
        registry = TypeRegistry(fallback_ros2=False)
        assert registry.add("geometry_msgs/msg/PoseStamped", "cdr", text, "ros2idl")
        msg = registry.store("cdr").deserialize_cdr(raw, "geometry_msgs/msg/PoseStamped")
        assert (msg.pose.position.y, msg.pose.orientation.w) == (2.0, 0.8)
        assert msg.header.frame_id == "base"


# ---- class 17: a ROS 1 chunk is bounded as an MCAP chunk is ----------------------------------


def _zeros_bag(path: Path, n_chunks: int = 3, size: int = 3 << 20) -> None:
    """A ROS 1 bag (rosbags' writer, bz2) of ``n_chunks`` chunks, each one message of
    ``size`` zero bytes: a few hundred bytes of file declaring megabytes."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    writer = Writer(path)
    writer.set_compression(Writer.CompressionFormat.BZ2)
    with writer:
        conn = writer.add_connection(
            "/blob", "std_msgs/msg/UInt8MultiArray", typestore=get_typestore(Stores.ROS1_NOETIC)
        )
        for i in range(n_chunks):
            writer.write(conn, 1_000_000_000 * (i + 1), b"\0" * size)


def _no_decompression(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Make every bz2 decompression fail loudly, and record that it was tried."""
    tried: list[str] = []

    def refuse(*args: object, **kwargs: object) -> object:
        tried.append("bz2")
        raise AssertionError("bz2 decompression was started")

    monkeypatch.setattr(bz2, "decompress", refuse)
    monkeypatch.setattr(bz2, "BZ2Decompressor", refuse)
    return tried


def test_ros1_chunks_of_zeros_are_refused_by_their_ratio_before_decompression(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 29 class 17: bz2 chunks of zeros (a 6 KB bag declaring 3 x 3 MiB) are refused
    by the compression-ratio limit the MCAP reader applies, before anything is inflated, with
    a message naming the file, the chunk's offset and the limit; a bag that declares as much
    in a chunk that is not over the ratio is still read."""
    bag = tmp_path / "zeros.bag"
    _zeros_bag(bag)
    assert bag.stat().st_size < 16_000
    tried = _no_decompression(monkeypatch)
    with pytest.raises(IngestError) as info, Ros1Reader(bag) as reader:
        list(reader.messages())
    message = str(info.value)
    assert str(bag) in message
    assert re.search(r"chunk at byte \d+: declares \d+ uncompressed bytes from \d+", message)
    assert "more than 1000 times as many" in message
    assert "PRESHAPE_MAX_CHUNK_RATIO" in message
    assert tried == []
    # the limit, not the bag, refused it: allowed a higher ratio, the same bag reads
    monkeypatch.undo()
    monkeypatch.setenv("PRESHAPE_MAX_CHUNK_RATIO", "1000000")
    with Ros1Reader(bag) as reader:
        sizes = [len(data) for _, _, data in reader.messages()]
    assert sizes == [3 << 20] * 3


def test_an_unindexed_ros1_bag_skips_a_chunk_over_the_ratio_unread(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 29 class 17: the scan of a bag without its index applies the same limit; each
    chunk over it is skipped unread and named by its offset."""
    bag = tmp_path / "zeros.bag"
    _zeros_bag(bag)
    data = bag.read_bytes()
    index_pos = struct.unpack_from("<Q", data, data.index(b"index_pos=") + 10)[0]
    bag.write_bytes(data[:index_pos])  # the index (at the end) is gone: the bag is scanned
    tried = _no_decompression(monkeypatch)
    with Ros1Reader(bag) as reader:
        assert list(reader.messages()) == []
    assert tried == []
    assert reader.damage is not None
    assert reader.damage.count("was skipped (declares") == 3
    assert re.search(r"the chunk at byte \d+ was skipped", reader.damage)
    assert "PRESHAPE_MAX_CHUNK_RATIO" in reader.damage


# ---- class 18: a count beyond int64 -----------------------------------------------------------


@pytest.mark.parametrize("fmt", ["ros2-sqlite", "ros2-mcap"])
def test_a_message_count_beyond_int64_fails_that_bag_only(tmp_path: Path, fmt: str) -> None:
    """Issue 29 class 18: ``metadata.yaml`` declaring ``message_count`` 10**23 fails that bag
    with a message naming the file, the topic and the field; the other logs go on."""
    logs = tmp_path / "logs"
    write_log(logs / "huge", [TrialSpec("B01-test-000", n_frames=30)], fmt)
    meta = logs / "huge" / "metadata.yaml"
    text = meta.read_text(encoding="utf-8")
    assert "message_count: 30\n" in text
    meta.write_text(text.replace("message_count: 30\n", f"message_count: {10**23}\n", 1))
    _, by_file, trials = _ingest(logs, tmp_path / "out")
    outcome = by_file["huge"]
    assert outcome.status == "failed"
    assert f"{meta}: topic " in outcome.error
    assert f"message_count {10**23} is not a message count" in outcome.error
    assert "OverflowError" not in outcome.error
    assert "B01-test-000" not in trials.index


# ---- class 20: a tree deeper than the recursion limit -----------------------------------------


def _deep_tree(top: Path, depth: int) -> None:
    """``top/d/d/...``, ``depth`` folders in all, made one at a time from the inside."""
    top.mkdir()
    fd = os.open(top, os.O_RDONLY)
    try:
        for _ in range(depth - 1):
            os.mkdir("d", dir_fd=fd)
            inner = os.open("d", os.O_RDONLY, dir_fd=fd)
            os.close(fd)
            fd = inner
    finally:
        os.close(fd)


def _remove_deep_tree(top: Path) -> None:
    """Remove what :func:`_deep_tree` made without recursion, at constant path depth: each
    step moves the subtree up one level and removes the emptied folder."""
    spare = top.with_name(f"{top.name}.up")
    while (top / "d").is_dir():
        (top / "d").rename(spare)
        top.rmdir()
        spare.rename(top)
    top.rmdir()


def test_a_folder_1100_levels_deep_is_walked_without_recursion(tmp_path: Path) -> None:
    """Issue 29 class 20: discovery walks iteratively: a log 3 levels down is found in a tree
    1100 folders deep (past Python's recursion limit), and the folders below the depth bound
    are one problem naming the folder not walked, not a RecursionError that ends the run."""
    # 1100 folders are removed in milliseconds on tmpfs, in seconds on a journalled disk
    shm = Path("/dev/shm")
    base = Path(tempfile.mkdtemp(dir=shm if os.access(shm, os.W_OK) else tmp_path))
    logs = base / "logs"
    top = logs / "a" / "b" / "c" / "d"
    try:
        write_log(logs / "a" / "b" / "c" / "near.mcap", [TrialSpec("B01-test-000", n_frames=10)])
        _deep_tree(top, 1100)  # os.makedirs and shutil.rmtree recurse: they cannot make it
        sources, problems = discover([logs])
        summary = ingest_paths([logs], tmp_path / "out", load_topic_map("default"), progress=False)
    finally:
        if top.exists():
            _remove_deep_tree(top)
        shutil.rmtree(base)
    assert [s.path.name for s in sources] == ["near.mcap"]
    assert len(problems) == 1
    assert f"nested more than {MAX_DEPTH} levels below {logs}" in problems[0].message
    assert len(problems[0].path.relative_to(logs).parts) == MAX_DEPTH
    statuses = sorted((f.status, Path(f.file).name) for f in summary.files)
    assert statuses == [("failed", "d"), ("ok", "near.mcap")]


# ---- class 21: the limits are parsed once, the same for every reader -------------------------


@pytest.mark.parametrize(
    ("name", "value"),
    [("PRESHAPE_MAX_CHUNK_BYTES", "abc"), ("PRESHAPE_MAX_CHUNK_RATIO", "-1")],
)
def test_a_bad_chunk_limit_is_refused_once_before_any_log_is_read(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    name: str,
    value: str,
) -> None:
    """Issue 29 class 21: ``PRESHAPE_MAX_CHUNK_BYTES=abc`` (ignored for bags, reported per
    MCAP file before) is one error for the run, naming the variable and what is expected,
    before any file is opened: exit code 2 as for a bad topic map, and no table folder."""
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", [TrialSpec("B01-test-000", n_frames=10)])
    write_log(logs / "b.bag", [TrialSpec("B01-test-001", n_frames=10)], "bag", compression="bz2")
    monkeypatch.setenv(name, value)
    opened: list[Path] = []
    import preshape.ingest.detect as detect

    real = detect.sniff
    monkeypatch.setattr(detect, "sniff", lambda p: opened.append(p) or real(p))
    out = tmp_path / "out"
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count(f"{name}={value!r}: expected") == 1
    assert "whole number >= 1" in err
    assert opened == []
    assert not out.exists()
    with pytest.raises(IngestError, match=name):
        ingest_paths([logs], out, load_topic_map("default"), progress=False)


def test_a_ros1_bag_honours_the_chunk_byte_limit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 29 class 21: bags read the same limit as MCAP (one parser): a bag chunk over a
    small ``PRESHAPE_MAX_CHUNK_BYTES`` is refused, naming it."""
    bag = tmp_path / "b.bag"
    write_log(bag, [TrialSpec("B01-test-000", n_frames=200)], "bag", compression="bz2")
    monkeypatch.setenv("PRESHAPE_MAX_CHUNK_BYTES", "1000")
    refused = r"b\.bag: chunk at byte \d+: declares \d+ uncompressed bytes, more than 1000"
    with pytest.raises(IngestError, match=refused), Ros1Reader(bag):
        pass


# ---- class 25: errors in the file's terms ----------------------------------------------------


def test_a_definition_missing_a_type_it_uses_is_named_not_a_key_error(tmp_path: Path) -> None:
    """Issue 29 class 25: a schema that uses a type it does not define (and no fallback has)
    fails with the file, the topic and the missing type, not ``KeyError: '...'``; one that
    omits a standard type it uses is completed from ROS 2 Humble."""
    src = tmp_path / "src.mcap"
    write_log(src, [TrialSpec("B01-test-000", n_frames=20)])
    logs = tmp_path / "logs"
    messages = read_mcap_messages(src)
    for m in messages:
        if m.topic == "/omni/pose":
            head = m.schema_data.split(b"\n====")[0]  # PoseStamped alone, Pose not embedded
            m.schema_data = head.replace(b"geometry_msgs/Pose ", b"acme_msgs/Pose ")
            assert m.schema_data != head
    write_mcap(logs / "nodep.mcap", messages)
    messages = read_mcap_messages(src)
    for m in messages:
        if m.topic == "/omni/pose":
            m.schema_data = m.schema_data.split(b"\n====")[0]
    write_mcap(logs / "humble.mcap", messages)
    _, by_file, _ = _ingest(logs, tmp_path / "out")
    error = by_file["nodep.mcap"].error
    assert by_file["nodep.mcap"].status == "failed"
    assert "nodep.mcap, topic /omni/pose: " in error
    assert "geometry_msgs/msg/PoseStamped uses acme_msgs/msg/Pose" in error
    assert "KeyError" not in error
    assert by_file["humble.mcap"].status == "ok"


def test_a_message_row_without_data_is_named_not_a_type_error(tmp_path: Path) -> None:
    """Issue 29 class 25: a ROS 2 sqlite3 row whose data is NULL (a table made without the
    NOT NULL constraint) fails with the file, the topic and the type, not ``TypeError``."""
    import sqlite3

    logs = tmp_path / "logs"
    write_log(logs / "nulls", [TrialSpec("B01-test-000", n_frames=20)], "ros2-sqlite")
    db = next((logs / "nulls").glob("*.db3"))
    with sqlite3.connect(db) as con:
        con.executescript(
            "CREATE TABLE m2(id INTEGER PRIMARY KEY, topic_id INTEGER, timestamp INTEGER, "
            "data BLOB); INSERT INTO m2 SELECT * FROM messages; DROP TABLE messages; "
            "ALTER TABLE m2 RENAME TO messages; UPDATE messages SET data = NULL WHERE "
            "topic_id = (SELECT id FROM topics WHERE name = '/omni/pose') AND id % 7 = 3;"
        )
    _, by_file, _ = _ingest(logs, tmp_path / "out")
    error = by_file["nulls"].error
    assert by_file["nulls"].status == "failed"
    assert ", topic /omni/pose: the message at log time " in error
    assert "(geometry_msgs/msg/PoseStamped) holds no data (NULL)" in error
    assert "TypeError" not in error


def test_a_damaged_lz4_chunk_of_a_ros1_bag_is_blamed_on_the_chunk(tmp_path: Path) -> None:
    """Issue 29 class 25: an lz4 chunk that does not decompress is named by its offset (the
    chunk's fault), not reported as a library error of some topic's messages."""
    logs = tmp_path / "logs"
    bag = logs / "lz4.bag"
    write_log(bag, [TrialSpec("B01-test-000", n_frames=200)], "bag", compression="lz4")
    data = bytearray(bag.read_bytes())
    frame = data.index(b"\x04\x22\x4d\x18")  # the first chunk's lz4 frame magic
    data[frame + 4 : frame + 7] = b"\xff\xff\xff"  # its frame descriptor is not one
    bag.write_bytes(bytes(data))
    _, by_file, _ = _ingest(logs, tmp_path / "out")
    error = by_file["lz4.bag"].error
    assert by_file["lz4.bag"].status == "failed"
    assert f"{bag}: chunk at byte " in error
    assert "lz4 data do not decompress" in error
    assert "topic" not in error


def test_an_existing_path_with_brackets_is_taken_literally(tmp_path: Path) -> None:
    """Issue 29 class 25: ``run[1]`` that exists is that folder, not the pattern matching
    ``run1``; a name that does not exist is still a pattern."""
    write_log(tmp_path / "run[1]" / "a.mcap", [TrialSpec("B01-test-000", n_frames=10)])
    write_log(tmp_path / "run1" / "b.mcap", [TrialSpec("B01-test-001", n_frames=10)])
    sources, problems = discover([tmp_path / "run[1]"])
    assert [s.path.name for s in sources] == ["a.mcap"]
    assert problems == []
    sources, _ = discover([str(tmp_path / "run[0-9]")])
    assert [s.path.name for s in sources] == ["b.mcap"]


def test_a_reingest_says_unchanged_cached_and_counts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 25: a re-ingest of unchanged logs lists none of them as "skipped":
    the summary counts them by their status and says how many were unchanged; a log whose
    cached result has a problem is listed with its status and "(unchanged, cached)"."""
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", [TrialSpec("B01-test-000", n_frames=10)])
    write_log(logs / "b.mcap", [TrialSpec("B01-test-000", n_frames=10)])  # a's trial again
    out = tmp_path / "out"
    args = ["ingest", str(logs), "--out", str(out), "--quiet"]
    assert main(args) == 1  # b.mcap's trial is left out: partial
    first = capsys.readouterr().out
    assert "ingest: 2 logs (ok 1, partial 1), " in first
    assert main(args) == 1
    text = capsys.readouterr().out
    assert "skipped" not in text
    assert "ingest: 2 logs (ok 1, partial 1; 2 unchanged, cached), " in text
    (line,) = [x for x in text.splitlines() if "b.mcap" in x]
    assert line.startswith("  partial  b.mcap  trials=0  (unchanged, cached)  trial B01-test-000")
