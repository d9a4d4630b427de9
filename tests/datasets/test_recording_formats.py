"""Every log format reads back through independent readers with the declared counts.

Readers: mcap's own reader with mcap_ros2's decoder (MCAP), rosbags' AnyReader (all formats).
Custom messages must decode from the definitions embedded in the file alone, so the readers get
fresh typestores that never saw the project's ``.msg`` files (except for the pre-Iron bag, which
by design has no definitions).
"""

from __future__ import annotations

import json
import sqlite3
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Message
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.typesys import Stores, get_typestore

from preshape.datasets.errors import DatasetError
from preshape.datasets.recording import METADATA_TOPIC, LogWriter, msgs
from preshape.model import GraspConfigurations

RATE_HZ = 450.0
T0_NS = 1_700_000_000 * 1_000_000_000
JOINTS = [f"wmra_joint_{i}" for i in range(1, 8)]
LINKS = [f"wmra_link_{i}" for i in range(1, 8)]
FORMATS = ("mcap", "bag", "ros2-sqlite", "ros2-mcap")


def _configurations() -> GraspConfigurations:
    R_knob = np.eye(3)
    R_plate = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    return GraspConfigurations.from_desired_frames(
        ["knob", "plate"], np.stack([R_knob, R_plate]), np.array([[0.5, -0.4, 0.5], [0.6, 0, 0.4]])
    )


def _trial(seed: int, n: int = 300, t0_ns: int = T0_NS) -> dict:
    rng = np.random.default_rng(seed)
    t = t0_ns + np.round(np.arange(n) * 1e9 / RATE_HZ).astype(np.int64)
    q = rng.normal(size=(n, 4))
    return {
        "t": t,
        "p": rng.normal(size=(n, 3)),
        "q": q / np.linalg.norm(q, axis=1, keepdims=True),
        "joints": rng.normal(size=(n, 7)),
        "clutch": rng.integers(0, 2, (n, 2)),
        "assist": rng.integers(0, 2, n).astype(bool),
        "online": rng.integers(-1, 2, n),
        "intention": rng.integers(-1, 2, n),
        "scores": rng.normal(size=(n, 2)),
        "tf_t": t[::15],
        "tf_p": rng.normal(size=(len(t[::15]), 7, 3)),
        "tf_q": rng.normal(size=(len(t[::15]), 7, 4)),
    }


def _write_trial(w: LogWriter, d: dict, trial_id: str = "S1-train-000") -> None:
    t = d["t"]
    trial = {
        "trial_id": trial_id,
        "study": "smoke",
        "subject": "S1",
        "phase": "train",
        "mode": "unassisted",
        "target": "knob",
        "start_kind": "random",
        "trial_index": 3,
        "seed": -12345678901,
    }
    w.write_trial_event("/trial/event", int(t[0]), event="start", **trial)
    w.write_grasp_configurations(
        "/scene/grasp_configurations", int(t[0]), "tripod", _configurations(), "wmra_base"
    )
    w.write_pose_stamped("/omni/pose", t, "omni_base", d["p"], d["q"])
    w.write_joy("/omni/buttons", t, d["clutch"])
    w.write_bool("/assist/enabled", t, d["assist"])
    w.write_joint_states("/wmra/joint_states", t, JOINTS, d["joints"])
    w.write_pose_stamped("/wmra/gripper_pose", t, "wmra_base", d["p"] * 2, d["q"])
    w.write_intention("/intention", t, d["online"], d["intention"], d["assist"], d["scores"])
    w.write_tf("/tf", d["tf_t"], ["wmra_base", *LINKS[:-1]], LINKS, d["tf_p"], d["tf_q"])
    w.write_trial_event("/trial/event", int(t[-1]), event="complete", detail="held 0.5 s", **trial)


METADATA = {"study": {"name": "smoke", "seed": "7"}, "trial:S1-train-000": {"phase": "train"}}
ATTACHMENTS = {"hmm.json": b'{"n_states": 2}'}


def _record(path: Path, fmt: str, seed: int = 0, **kwargs) -> tuple[dict, dict[str, int]]:
    d = _trial(seed)
    with LogWriter(path, fmt, metadata=METADATA, attachments=ATTACHMENTS, **kwargs) as w:
        _write_trial(w, d)
    return d, dict(w.counts)


def _suffix(fmt: str) -> str:
    return {"mcap": "trial.mcap", "bag": "trial.bag"}.get(fmt, "trial_bag")


def _file_bytes(path: Path) -> dict[str, bytes]:
    if path.is_file():
        return {path.name: path.read_bytes()}
    return {p.name: p.read_bytes() for p in sorted(path.iterdir())}


def _rosbags_read(path: Path, store=None) -> tuple[dict[str, list], dict[str, int], list]:
    """Decoded messages and declared counts per topic, via AnyReader with a fresh typestore."""
    store = store if store is not None else get_typestore(Stores.ROS2_HUMBLE)
    decoded: dict[str, list] = {}
    with AnyReader([path], default_typestore=store) as reader:
        declared = {c.topic: c.msgcount for c in reader.connections}
        times = []
        for con, t, raw in reader.messages():
            decoded.setdefault(con.topic, []).append(reader.deserialize(raw, con.msgtype))
            times.append(t)
    return decoded, declared, times


def _check_content(decoded: dict[str, list], d: dict, *, ros1: bool) -> None:
    poses = decoded["/omni/pose"]
    got_p = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in poses])
    np.testing.assert_array_equal(got_p, d["p"])
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in poses])
    np.testing.assert_array_equal(stamps, d["t"])
    if ros1:
        assert [m.header.seq for m in poses] == list(range(len(poses)))
    intent = decoded["/intention"]
    np.testing.assert_array_equal(np.array([m.log_scores for m in intent]), d["scores"])
    assert [m.intention for m in intent] == d["intention"].tolist()
    assert [m.assist_active for m in intent] == d["assist"].tolist()
    joints = decoded["/wmra/joint_states"]
    assert list(joints[0].name) == JOINTS
    np.testing.assert_array_equal(np.array([m.position for m in joints]), d["joints"])
    buttons = np.array([m.buttons for m in decoded["/omni/buttons"]])
    np.testing.assert_array_equal(buttons, d["clutch"])
    tf = decoded["/tf"]
    assert [x.child_frame_id for x in tf[0].transforms] == LINKS
    assert tf[1].transforms[6].transform.rotation.w == d["tf_q"][1, 6, 3]
    (scene,) = decoded["/scene/grasp_configurations"]
    assert list(scene.names) == ["knob", "plate"]
    C = np.array([[v.x, v.y, v.z] for v in scene.alignment_vectors])
    np.testing.assert_allclose(C, _configurations().alignment_vectors)
    start, end = decoded["/trial/event"]
    assert (start.event, end.event, end.detail) == ("start", "complete", "held 0.5 s")
    assert (start.trial_id, start.seed, start.trial_index) == ("S1-train-000", -12345678901, 3)


# -- MCAP through mcap + mcap_ros2 -------------------------------------------------------------
@pytest.mark.parametrize("compression", ["zstd", "lz4", None])
def test_mcap_reads_back_through_mcap_ros2_with_declared_counts(tmp_path, compression):
    path = tmp_path / "trial.mcap"
    d, counts = _record(path, "mcap", compression=compression, chunk_size=64 * 1024)
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        assert header.profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None
        declared = {
            summary.channels[cid].topic: n
            for cid, n in summary.statistics.channel_message_counts.items()
        }
        assert declared == counts
        assert summary.statistics.message_count == sum(counts.values())
        assert summary.statistics.chunk_count > 1
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        decoded: dict[str, list] = {}
        for _, channel, message, obj in reader.iter_decoded_messages(log_time_order=False):
            assert message.publish_time == message.log_time
            decoded.setdefault(channel.topic, []).append(obj)
        assert {k: len(v) for k, v in decoded.items()} == counts
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    assert metadata == METADATA
    assert attachments == ATTACHMENTS
    _check_content(decoded, d, ros1=False)


def test_mcap_stream_in_file_order_is_log_time_order_with_valid_crcs(tmp_path):
    path = tmp_path / "trial.mcap"
    _record(path, "mcap", chunk_size=16 * 1024)
    with path.open("rb") as fh:
        records = StreamReader(fh, emit_chunks=False, validate_crcs=True).records
        times = [r.log_time for r in records if isinstance(r, Message)]
    assert len(times) > 1000
    assert np.all(np.diff(times) >= 0)


def test_merge_by_time_is_stable_in_call_order(tmp_path):
    path = tmp_path / "order.mcap"
    with LogWriter(path, "mcap") as w:
        w.write_bool("/a", np.array([0, 2, 4]), np.array([True, True, True]))
        w.write_bool("/b", np.array([1, 2, 3]), np.array([False, False, False]))
    with path.open("rb") as fh:
        seen = [
            (ch.topic, m.log_time)
            for _, ch, m in make_reader(fh).iter_messages(log_time_order=False)
        ]
    assert seen == [("/a", 0), ("/b", 1), ("/a", 2), ("/b", 2), ("/b", 3), ("/a", 4)]


def test_header_stamp_is_log_time_unless_given(tmp_path):
    path = tmp_path / "stamp.mcap"
    t = np.array([10, 20, 30]) * 10**9
    with LogWriter(path, "mcap") as w:
        w.write_pose_stamped("/p", t, "f", np.zeros((3, 3)), np.tile([0, 0, 0, 1.0], (3, 1)))
        w.write_pose_stamped(
            "/q", t, "f", np.zeros((3, 3)), np.tile([0, 0, 0, 1.0], (3, 1)), stamp_ns=t - 5
        )
    got: dict[str, list[tuple[int, int]]] = {}
    with path.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _, ch, m, obj in reader.iter_decoded_messages():
            stamp = obj.header.stamp.sec * 10**9 + obj.header.stamp.nanosec
            got.setdefault(ch.topic, []).append((m.log_time, stamp))
    assert got["/p"] == [(int(x), int(x)) for x in t]
    assert got["/q"] == [(int(x), int(x) - 5) for x in t]


def test_mcap_flushes_per_trial_accumulate(tmp_path):
    path = tmp_path / "session.mcap"
    trials = [_trial(1), _trial(2, t0_ns=T0_NS + 10**10)]
    with LogWriter(path, "mcap", metadata=METADATA) as w:
        for k, d in enumerate(trials):
            _write_trial(w, d, trial_id=f"S1-train-{k:03d}")
            w.flush()
    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary.statistics.message_count == sum(w.counts.values())
    assert summary.statistics.channel_message_counts[1] == 4  # /trial/event: start, end x 2
    assert summary.statistics.message_start_time == T0_NS


# -- every format through rosbags --------------------------------------------------------------
@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format_reads_back_through_rosbags_from_embedded_definitions(tmp_path, fmt):
    path = tmp_path / _suffix(fmt)
    d, counts = _record(path, fmt)
    decoded, declared, times = _rosbags_read(path)
    if fmt == "bag":
        assert declared.pop(METADATA_TOPIC) == len(METADATA)
        records = [json.loads(m.data) for m in decoded.pop(METADATA_TOPIC)]
        assert {r["name"]: r["metadata"] for r in records} == METADATA
        counts.pop(METADATA_TOPIC)
    assert declared == counts
    assert {k: len(v) for k, v in decoded.items()} == counts
    assert np.all(np.diff(times) >= 0)
    _check_content(decoded, d, ros1=fmt == "bag")


@pytest.mark.parametrize("fmt", ["ros2-sqlite", "ros2-mcap"])
def test_ros2_metadata_yaml_declares_counts_and_custom_data(tmp_path, fmt):
    path = tmp_path / "bag"
    _, counts = _record(path, fmt)
    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    declared = {
        e["topic_metadata"]["name"]: e["message_count"] for e in info["topics_with_message_count"]
    }
    assert declared == counts
    assert info["message_count"] == sum(counts.values())
    assert {k: json.loads(v) for k, v in info["custom_data"].items()} == METADATA


def test_ros1_bag_connections_carry_ros1_md5_and_text(tmp_path):
    path = tmp_path / "trial.bag"
    _record(path, "bag", compression="bz2")
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as reader:
        conns = {c.topic: c for c in reader.connections}
    pose = conns["/omni/pose"]
    assert pose.digest == "d3812c3cbc69362b77dc0b19b345f8f5"
    assert "MSG: std_msgs/Header\nuint32 seq" in pose.msgdef.data
    intention = conns["/intention"]
    assert (intention.msgdef.data, intention.digest) == msgs.ros1_definition(
        "preshape_msgs/msg/Intention"
    )


def test_pre_iron_sqlite_bag_has_no_definitions_and_needs_the_project_types(tmp_path):
    path = tmp_path / "old_bag"
    d, counts = _record(path, "ros2-sqlite", embed_definitions=False)
    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 5
    assert "custom_data" not in info
    con = sqlite3.connect(path / "old_bag.db3")
    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    (version,) = con.execute("SELECT schema_version FROM schema").fetchone()
    con.close()
    assert "message_definitions" not in tables
    assert version == 3
    with pytest.raises(KeyError, match="preshape_msgs"):
        _rosbags_read(path)
    decoded, declared, _ = _rosbags_read(path, msgs.register(get_typestore(Stores.ROS2_HUMBLE)))
    records = [json.loads(m.data) for m in decoded.pop(METADATA_TOPIC)]
    assert {r["name"]: r["metadata"] for r in records} == METADATA
    assert declared.pop(METADATA_TOPIC) == len(METADATA)
    counts.pop(METADATA_TOPIC)
    assert declared == counts
    _check_content(decoded, d, ros1=False)


# -- determinism and atomicity -----------------------------------------------------------------
@pytest.mark.parametrize("fmt", FORMATS)
def test_same_input_gives_identical_bytes(tmp_path, fmt):
    outputs = []
    for run, seed in ((1, 0), (2, 0), (3, 1)):
        path = tmp_path / str(run) / _suffix(fmt)
        _record(path, fmt, seed=seed)
        outputs.append(_file_bytes(path))
    assert outputs[0] == outputs[1]
    assert outputs[0] != outputs[2]


@pytest.mark.parametrize("fmt", FORMATS)
def test_failure_inside_the_writer_leaves_nothing(tmp_path, fmt):
    path = tmp_path / _suffix(fmt)

    def record_with_a_bad_batch() -> None:
        with LogWriter(path, fmt) as w:
            w.write_bool("/assist/enabled", np.array([1, 2]), np.array([True, False]))
            w.flush()
            w.write_joint_states("/wmra/joint_states", np.array([3]), JOINTS, np.zeros((2, 7)))

    with pytest.raises(DatasetError, match="position"):
        record_with_a_bad_batch()
    assert list(tmp_path.iterdir()) == []


def test_an_existing_log_is_replaced_only_on_success(tmp_path):
    path = tmp_path / "trial.mcap"
    path.write_bytes(b"old")

    def crash_while_recording() -> None:
        with LogWriter(path, "mcap") as w:
            w.write_bool("/a", np.array([1]), np.array([True]))
            w.flush()
            raise RuntimeError("operator crashed")

    with pytest.raises(RuntimeError, match="operator crashed"):
        crash_while_recording()
    assert path.read_bytes() == b"old"
    _record(path, "mcap")
    assert path.read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trial.mcap"]


def test_bad_arguments_name_the_file_and_field(tmp_path):
    path = tmp_path / "x.mcap"
    with pytest.raises(DatasetError, match="format must be one of"):
        LogWriter(path, "rosbag3")
    with pytest.raises(DatasetError, match="embed_definitions"):
        LogWriter(path, "mcap", embed_definitions=False)
    w = LogWriter(path, "mcap")
    with pytest.raises(DatasetError, match="integer nanoseconds"):
        w.write_bool("/a", np.array([0.5]), np.array([True]))
    w.write_bool("/a", np.array([1]), np.array([True]))
    with pytest.raises(DatasetError, match="written as std_msgs/msg/Bool"):
        w.write_joy("/a", np.array([1]), np.zeros((1, 2), int))
    w.abort()
    assert not path.exists()
    with (
        pytest.raises(DatasetError, match="zstd"),
        LogWriter(tmp_path / "b", "ros2-sqlite", compression="lz4"),
    ):
        pass


@pytest.mark.parametrize(
    ("compression", "chunk_size"), [(None, 1 << 20), ("lz4", 0), ("bz2", 60_000)]
)
def test_ros1_bag_is_byte_identical_to_rosbags_writer(tmp_path, compression, chunk_size):
    """The bag back end (rosbags' writer since issue 30) gives the file rosbags writes from the
    messages read back, put in the order of the write calls' stable time merge, with the same
    connections, chunk size and compression: the order, chunking and settings are ours."""
    ours = tmp_path / "ours.bag"
    _, counts = _record(ours, "bag", compression=compression, chunk_size=chunk_size)
    with AnyReader([ours]) as reader:
        connections = list(reader.connections)
        messages = list(reader.messages())
    # the writer's order: stable merge by time of its write calls; /trial/event was written
    # first (start) and after /tf (complete); the metadata topic last, at close
    rank = {c.id: c.id for c in connections}
    rank[connections[-1].id] = len(connections)
    seen_events = 0

    def call_rank(con) -> int:
        nonlocal seen_events
        if con.topic != "/trial/event":
            return rank[con.id]
        seen_events += 1
        return 0 if seen_events == 1 else len(connections) - 1

    keyed = [(t, call_rank(con), k, con, raw) for k, (con, t, raw) in enumerate(messages)]
    keyed.sort(key=lambda x: x[:3])
    theirs = tmp_path / "theirs.bag"
    writer = Bag1Writer(theirs)
    if compression:
        writer.set_compression(Bag1Writer.CompressionFormat[compression.upper()])
    writer.chunk_threshold = chunk_size
    with writer:
        conns = {
            c.id: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
            for c in connections
        }
        for t, _, _, con, raw in keyed:
            writer.write(conns[con.id], t, raw)
    assert ours.read_bytes() == theirs.read_bytes()
    assert len(messages) == sum(counts.values())


@pytest.mark.parametrize("fmt", ["ros2-sqlite", "ros2-mcap"])
def test_zstd_compressed_ros2_bags_read_back(tmp_path, fmt):
    path = tmp_path / "bag"
    d, counts = _record(path, fmt, compression="zstd")
    decoded, declared, _ = _rosbags_read(path)
    assert declared == counts
    _check_content(decoded, d, ros1=False)


def test_ros2_mcap_storage_is_an_mcap_with_the_rosbag2_metadata_record(tmp_path):
    path = tmp_path / "bag"
    _, counts = _record(path, "ros2-mcap")
    with (path / "bag.mcap").open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        (record,) = list(reader.iter_metadata())
        summary = reader.get_summary()
        n_decoded = sum(1 for _ in reader.iter_decoded_messages())
    assert record.name == "rosbag2"
    info = yaml.safe_load(record.metadata["serialized_metadata"])
    assert info["message_count"] == sum(counts.values()) == n_decoded
    qos = {c.topic: c.metadata.get("offered_qos_profiles") for c in summary.channels.values()}
    assert set(qos) == set(counts)
    assert all(v is not None for v in qos.values())


def test_mcap_without_summary_still_reads_by_scanning(tmp_path):
    path = tmp_path / "trial.mcap"
    d, counts = _record(path, "mcap", summary=False)
    with path.open("rb") as fh:
        assert make_reader(fh).get_summary() is None
    decoded, declared, _ = _rosbags_read(path)
    assert declared == counts
    _check_content(decoded, d, ros1=False)


def test_a_topic_without_messages_is_declared_with_count_zero(tmp_path):
    path = tmp_path / "trial.mcap"
    with LogWriter(path, "mcap") as w:
        w.write_bool("/a", np.array([1, 2]), np.array([True, False]))
        w.write_bool("/empty", np.zeros(0, np.int64), np.zeros(0, bool))
    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    declared = {
        summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()
    }
    assert declared == w.counts == {"/a": 2, "/empty": 0}


@settings(max_examples=25, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 2), st.lists(st.integers(0, 40), min_size=1, max_size=30)),
        min_size=1,
        max_size=6,
    ),
    st.sampled_from([1, 200, 1 << 20]),
)
def test_file_order_is_the_stable_time_merge_of_the_write_calls(calls, chunk_size):
    expected = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "merge.mcap"
        with LogWriter(path, "mcap", chunk_size=chunk_size) as w:
            for call, (topic_k, times) in enumerate(calls):
                t = np.array(times, dtype=np.int64)
                w.write_intention(
                    f"/t{topic_k}", t, np.full(len(t), call), t, t % 2 == 0, np.zeros((len(t), 2))
                )
                expected += [(int(x), call, i) for i, x in enumerate(times)]
        with path.open("rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            got = [
                (m.log_time, obj.online_state)
                for _, _, m, obj in reader.iter_decoded_messages(log_time_order=False)
            ]
            stats = reader.get_summary().statistics
    expected.sort()
    assert got == [(t, call) for t, call, _ in expected]
    assert stats.message_count == len(expected)


@pytest.mark.parametrize(("compression", "chunk_size"), [(None, 1 << 20), ("bz2", 20_000)])
def test_ros1_bags_ingest_to_the_tables_of_the_same_trials_as_mcap(
    tmp_path, compression, chunk_size
):
    """Issue 30 (the bag writer is rosbags'): trials recorded as a ROS 1 bag and as an MCAP
    ingest to the same frames, events and configurations, byte for byte (the trials and report
    tables name the file and its format)."""
    from preshape.ingest.run import ingest_paths
    from preshape.ingest.topicmap import load_topic_map
    from tests.ingest.fixtures import TrialSpec, write_log

    specs = [
        TrialSpec("S01-test-000", n_frames=300, target="knob", trial_index=4, seed=21),
        TrialSpec("S01-compare-001", n_frames=200, phase="compare", mode="unassisted",
                  target="plate", change_to="knob", change_frame=50, completed=False, trial_index=5,
                  seed=22, t0_ns=1_700_000_010_000_000_000),
    ]  # fmt: skip
    write_log(tmp_path / "mcap" / "s.mcap", specs, "mcap")
    write_log(tmp_path / "bag" / "s.bag", specs, "bag", compression=compression,
              chunk_size=chunk_size)  # fmt: skip
    tables = {}
    for fmt in ("mcap", "bag"):
        out = tmp_path / f"tables_{fmt}"
        summary = ingest_paths([tmp_path / fmt], out, load_topic_map("default"), progress=False)
        assert summary.all_ingested, summary.files
        tables[fmt] = {
            name: (out / f"{name}.parquet").read_bytes()
            for name in ("frames", "events", "configurations")
        }
    assert tables["bag"] == tables["mcap"]
    assert len(tables["bag"]["frames"]) > 1000
