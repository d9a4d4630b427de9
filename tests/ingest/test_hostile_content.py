"""Issue 29, well-formed but hostile content: what ingest makes of values a log does support.

Joints are picked by name, not position (class 8); trial metadata and event kinds outside the
schema's vocabulary are flagged (class 11); an empty arm stream, quaternions of 1e300 and
duplicate JSON keys are said (class 13); trial events stored ahead of the data (topic-block
order) read in log-time order (class 15).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from preshape.datasets.recording import LogWriter
from preshape.ingest.run import ingest_paths
from preshape.ingest.topicmap import load_topic_map
from tests.ingest import fixtures
from tests.ingest.fixtures import TrialSpec, read_mcap_messages, write_log, write_mcap

_TABLES = ("trials", "frames", "events", "configurations")
_T0 = 1_700_000_000_000_000_000


def _ingest(log: Path, out: Path, topic_map: str = "default"):  # type: ignore[no-untyped-def]
    return ingest_paths([log], out, load_topic_map(topic_map), progress=False, study="t")


def _tables(out: Path) -> dict[str, pd.DataFrame]:
    return {name: pd.read_parquet(out / f"{name}.parquet") for name in _TABLES}


def _same_tables(a: Path, b: Path) -> None:
    ta, tb = _tables(a), _tables(b)
    for name in _TABLES:
        pd.testing.assert_frame_equal(ta[name], tb[name], check_exact=True, obj=name)


# ---- class 8: joints by name ----------------------------------------------------------------


def test_joints_published_in_another_order_give_the_same_tables(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 29 class 8: joints published in another order (names shuffled with them) give
    tables identical to the log in the map's order: the names, not the positions, say which
    value is which joint, for the master's six and the arm's seven."""
    trials = [TrialSpec("S01-test-000", n_frames=30), TrialSpec("S01-test-001", n_frames=20)]
    trials[1].t0_ns += 10_000_000_000
    write_log(tmp_path / "a" / "log.mcap", trials)
    arm = np.random.default_rng(1).permutation(7)
    omni = np.random.default_rng(2).permutation(6)
    monkeypatch.setattr(fixtures, "ARM_NAMES", [fixtures.ARM_NAMES[i] for i in arm])
    monkeypatch.setattr(fixtures, "OMNI_NAMES", [fixtures.OMNI_NAMES[i] for i in omni])

    def shuffle(a: dict[str, np.ndarray]) -> None:
        a["q"] = a["q"][:, arm]
        a["master_joints"] = a["master_joints"][:, omni]

    write_log(tmp_path / "b" / "log.mcap", trials, mutate=shuffle)
    ok_a = _ingest(tmp_path / "a" / "log.mcap", tmp_path / "out_a")
    ok_b = _ingest(tmp_path / "b" / "log.mcap", tmp_path / "out_b")
    assert [f.status for f in (*ok_a.files, *ok_b.files)] == ["ok", "ok"]
    _same_tables(tmp_path / "out_a", tmp_path / "out_b")
    frames = pd.read_parquet(tmp_path / "out_b" / "frames.parquet")
    assert frames["q_0"].notna().all()
    assert frames["master_joint_5"].notna().all()


def _arm_log(path: Path, names: list[str], q: np.ndarray) -> None:
    """A master pose and arm joint states carrying ``names`` and ``q`` (T, k) in every message."""
    n = len(q)
    t = _T0 + np.arange(n) * 2_222_222
    rng = np.random.default_rng(0)
    with LogWriter(path, "mcap") as w:
        w.write_pose_stamped(
            "/omni/pose",
            t,
            "omni_base",
            rng.normal(0, 0.05, (n, 3)),
            Rotation.random(n, random_state=1).as_quat(),
        )
        w.write_joint_states("/wmra/joint_states", t, names, q)


_ARM = [f"wmra_joint{i}" for i in range(1, 8)]


@pytest.mark.parametrize(
    ("names", "width", "said"),
    [
        (["wmra_joint1", "wmra_joint2", "elbow", *_ARM[3:]], 7, "['elbow']"),
        ([*_ARM[:6], "wmra_joint1"], 7, "['wmra_joint1'] repeat"),
        ([*_ARM, "gripper"], 8, "['gripper']"),
        ([], 6, "names no joints and carries 6"),
        ([], 8, "names no joints and carries 8"),
        (_ARM, 6, "but 6 position values"),
    ],
    ids=["unknown", "duplicate", "too-many", "empty-short", "empty-long", "fewer-values"],
)
def test_bad_joint_names_fail_the_log_naming_topic_and_names(
    tmp_path: Path, names: list[str], width: int, said: str
) -> None:
    """Issue 29 class 8: unknown, repeated or too many joint names, or a message without names
    whose value count is not the map's, fail the log with a message naming the topic and the
    names instead of giving permuted or shifted angles."""
    _arm_log(tmp_path / "arm.mcap", names, np.zeros((20, width)))
    outcome = _ingest(tmp_path / "arm.mcap", tmp_path / "out").files[0]
    assert outcome.status == "failed"
    assert "/wmra/joint_states" in outcome.error
    assert said in outcome.error


def test_joints_without_names_are_taken_by_position_when_the_count_matches(
    tmp_path: Path,
) -> None:
    """Issue 29 class 8: ROS allows an empty name list; with exactly the map's count of values
    the joints are taken by position."""
    q = np.random.default_rng(4).uniform(0, 1, (20, 7))
    _arm_log(tmp_path / "arm.mcap", [], q)
    assert _ingest(tmp_path / "arm.mcap", tmp_path / "out").files[0].status == "ok"
    frames = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    np.testing.assert_array_equal(frames[[f"q_{i}" for i in range(7)]].to_numpy(), q)


# ---- class 15: trial events stored ahead of the data ----------------------------------------


def _in_topic_blocks(src: Path, dst: Path) -> None:
    """Rewrite an MCAP with one chunk per topic, the trial events' chunk first: every event
    is stored before the data of the trials it delimits (as a recorder flushing per topic
    may store them)."""
    from mcap.writer import Writer

    messages = read_mcap_messages(src)
    topics = sorted({m.topic for m in messages}, key=lambda t: (t != "/trial/event", t))
    assert topics[0] == "/trial/event"
    with open(dst, "wb") as fh:
        writer = Writer(fh, chunk_size=1 << 30)
        writer.start(profile="ros2", library="tests")
        for seq, topic in enumerate(topics):
            block = [m for m in messages if m.topic == topic]
            m0 = block[0]
            schema = writer.register_schema(m0.schema_name, m0.schema_encoding, m0.schema_data)
            channel = writer.register_channel(topic, m0.message_encoding, schema)
            for m in block:
                writer.add_message(channel, m.log_time, m.data, m.publish_time, seq)
            writer.flush()  # one chunk per topic
        writer.finish()


_BLOCK_TRIALS = [
    TrialSpec("S01-test-000", n_frames=40, change_to="plate", change_frame=15),
    TrialSpec("S01-test-001", n_frames=35, t0_ns=_T0 + 10_000_000_000, completed=False),
    TrialSpec("S01-test-002", n_frames=30, t0_ns=_T0 + 20_000_000_000, target="plate"),
]


def _block_trials() -> list[TrialSpec]:
    return [TrialSpec(**vars(t) | {"arrays": {}}) for t in _BLOCK_TRIALS]


def test_events_stored_before_the_data_read_in_log_time_order_mcap(tmp_path: Path) -> None:
    """Issue 29 class 15: an MCAP in topic-block order (one chunk per topic, the trial events
    first) is not refused as missing a required stream: it is read in log-time order and gives
    the tables of the time-ordered file, flagged storage_not_in_time_order."""
    write_log(tmp_path / "a" / "log.mcap", _block_trials())
    (tmp_path / "b").mkdir()
    _in_topic_blocks(tmp_path / "a" / "log.mcap", tmp_path / "b" / "log.mcap")
    normal = _ingest(tmp_path / "a" / "log.mcap", tmp_path / "out_a").files[0]
    blocks = _ingest(tmp_path / "b" / "log.mcap", tmp_path / "out_b").files[0]
    assert (normal.status, blocks.status) == ("ok", "ok"), blocks.error
    _same_tables(tmp_path / "out_a", tmp_path / "out_b")
    assert len(pd.read_parquet(tmp_path / "out_b" / "trials.parquet")) == 3
    report = pd.read_parquet(tmp_path / "out_b" / "ingest_report.parquet")
    assert "storage_not_in_time_order" in report[report.topic.isna()]["flags"].iloc[0]


def test_events_stored_before_the_data_read_in_log_time_order_ros2_mcap(tmp_path: Path) -> None:
    """Issue 29 class 15: the same in a ROS 2 bag with mcap storage: its storage file in
    topic-block order gives the tables of the bag as written."""
    write_log(tmp_path / "a" / "bag", _block_trials(), fmt="ros2-mcap")
    storage = sorted((tmp_path / "a" / "bag").glob("*.mcap"))
    assert len(storage) == 1
    (tmp_path / "b" / "bag").mkdir(parents=True)
    (tmp_path / "b" / "bag" / "metadata.yaml").write_bytes(
        (tmp_path / "a" / "bag" / "metadata.yaml").read_bytes()
    )
    _in_topic_blocks(storage[0], tmp_path / "b" / "bag" / storage[0].name)
    normal = _ingest(tmp_path / "a" / "bag", tmp_path / "out_a").files[0]
    blocks = _ingest(tmp_path / "b" / "bag", tmp_path / "out_b").files[0]
    assert (normal.status, blocks.status) == ("ok", "ok"), blocks.error
    _same_tables(tmp_path / "out_a", tmp_path / "out_b")


@pytest.mark.parametrize("sort_limit", ["", "1000"], ids=["sorted", "too-big-to-sort"])
def test_a_log_without_the_required_stream_still_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, sort_limit: str
) -> None:
    """Issue 29 class 15: deferring the check to the log-time pass keeps the refusal of a log
    that has no required stream at all, in its own words (also when the log is too big to
    sort: then both are said)."""
    monkeypatch.setenv("PRESHAPE_MAX_SORT_BYTES", sort_limit)
    messages = [
        m for m in _written(tmp_path) if m.topic not in ("/omni/pose", "/omni/joint_states")
    ]
    write_mcap(tmp_path / "log.mcap", messages)
    outcome = _ingest(tmp_path / "log.mcap", tmp_path / "out").files[0]
    assert outcome.status == "failed"
    assert "missing required stream" in outcome.error
    assert ("PRESHAPE_MAX_SORT_BYTES" in outcome.error) == bool(sort_limit)


def _written(tmp_path: Path) -> list[fixtures.RawMessage]:
    write_log(tmp_path / "src.mcap", _block_trials())
    return read_mcap_messages(tmp_path / "src.mcap")


# ---- class 13: an empty declared stream, overflowing quaternions ----------------------------


def test_an_arm_topic_declared_with_no_message_is_said(tmp_path: Path) -> None:
    """Issue 29 class 13: an arm topic the log declares (a channel) but holds no message of
    does not give status ok with all joints silently null: the topic row and the file carry
    empty_stream, and the file is partial naming the topic."""
    from mcap.writer import Writer

    messages = _written(tmp_path)
    arm = next(m for m in messages if m.topic == "/wmra/joint_states")
    kept = [m for m in messages if m.topic != "/wmra/joint_states"]
    with open(tmp_path / "log.mcap", "wb") as fh:
        writer = Writer(fh)
        writer.start(profile="ros2", library="tests")
        schema = writer.register_schema(arm.schema_name, arm.schema_encoding, arm.schema_data)
        writer.register_channel("/wmra/joint_states", arm.message_encoding, schema)
        channels: dict[str, int] = {}
        for seq, m in enumerate(kept):
            if m.topic not in channels:
                sid = writer.register_schema(m.schema_name, m.schema_encoding, m.schema_data)
                channels[m.topic] = writer.register_channel(m.topic, m.message_encoding, sid)
            writer.add_message(channels[m.topic], m.log_time, m.data, m.publish_time, seq)
        writer.finish()
    outcome = _ingest(tmp_path / "log.mcap", tmp_path / "out").files[0]
    assert outcome.status == "partial"
    assert "topic /wmra/joint_states (stream arm_joints) is in the log but holds no message" in (
        outcome.error
    )
    report = pd.read_parquet(tmp_path / "out" / "ingest_report.parquet").set_index("topic")
    assert report.loc["/wmra/joint_states", "read"] == 0
    assert "empty_stream" in report.loc["/wmra/joint_states", "flags"]


@pytest.mark.parametrize("component", [1e300, 1e155, 0.0], ids=["1e300", "1e155", "zero"])
def test_a_quaternion_of_huge_components_is_not_unit(tmp_path: Path, component: float) -> None:
    """Issue 29 class 13: a gripper quaternion with components of 1e300 (its norm overflows
    to inf in a plain norm, which the unit check skipped) is flagged non_unit_quaternion, as
    are 1e155 (squares overflow) and zero."""

    def huge(a: dict[str, np.ndarray]) -> None:
        a["gripper_q"][5] = component

    write_log(tmp_path / "log.mcap", [TrialSpec("S01-test-000", n_frames=30)], mutate=huge)
    outcome = _ingest(tmp_path / "log.mcap", tmp_path / "out").files[0]
    assert outcome.status == "ok", outcome.error
    trials = pd.read_parquet(tmp_path / "out" / "trials.parquet")
    assert "non_unit_quaternion:/wmra/gripper_pose" in trials.quality_flags.iloc[0]


def test_a_unit_quaternion_log_has_no_quaternion_flag(tmp_path: Path) -> None:
    """Issue 29 class 13: the overflow-free norm does not flag unit quaternions."""
    write_log(tmp_path / "log.mcap", [TrialSpec("S01-test-000", n_frames=30)])
    assert _ingest(tmp_path / "log.mcap", tmp_path / "out").files[0].status == "ok"
    flags = pd.read_parquet(tmp_path / "out" / "trials.parquet").quality_flags.iloc[0]
    assert "non_unit_quaternion" not in flags


# ---- class 11: metadata and event kinds outside the vocabulary -------------------------------


def _trial_log(path: Path, *, phase: str, mode: str, start_kind: str, extra: list[str]) -> None:
    """One trial: master pose at 100 Hz, start / extra events / complete with the metadata."""
    n = 30
    t = _T0 + np.arange(n) * 10_000_000
    meta = {
        "trial_id": "S01-x-000",
        "study": "t",
        "subject": "S01",
        "phase": phase,
        "mode": mode,
        "target": "knob",
        "start_kind": start_kind,
    }
    with LogWriter(path, "mcap") as w:
        w.write_trial_event("/trial/event", int(t[0]), event="start", **meta)
        for k, kind in enumerate(extra):
            w.write_trial_event("/trial/event", int(t[5 + k]), event=kind, **meta)
        w.write_trial_event("/trial/event", int(t[-1]), event="complete", **meta)
        w.write_pose_stamped(
            "/omni/pose", t, "omni_base", np.zeros((n, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        )


def test_trial_metadata_outside_the_vocabulary_is_flagged(tmp_path: Path) -> None:
    """Issue 29 class 11: a trial whose phase, mode or start kind is not one of the schema's
    (phase holiday) is tabled with flags naming the field and the value, not passed as a
    study trial that a later stage drops without a word."""
    _trial_log(tmp_path / "log.mcap", phase="holiday", mode="hover", start_kind="a,b", extra=[])
    assert _ingest(tmp_path / "log.mcap", tmp_path / "out").files[0].status == "ok"
    trial = pd.read_parquet(tmp_path / "out" / "trials.parquet").iloc[0]
    assert trial.phase == "holiday"
    flags = trial.quality_flags.split(",")
    assert "unknown_phase:holiday" in flags
    assert "unknown_mode:hover" in flags
    assert "unknown_start_kind:a_b" in flags  # the comma would split the flag list


def test_unknown_event_kinds_are_flagged_with_their_count(tmp_path: Path) -> None:
    """Issue 29 class 11: events of a kind outside the schema's (pause, pause, wave) are kept
    in the events table and said: the trial flags name each kind, the events topic's report
    row names each kind with its count; a study trial's metadata gives no flag."""
    _trial_log(
        tmp_path / "log.mcap",
        phase="test",
        mode="assisted",
        start_kind="near",
        extra=["pause", "wave", "pause"],
    )
    assert _ingest(tmp_path / "log.mcap", tmp_path / "out").files[0].status == "ok"
    flags = pd.read_parquet(tmp_path / "out" / "trials.parquet").quality_flags.iloc[0]
    assert sorted(f for f in flags.split(",") if f.startswith("unknown")) == [
        "unknown_event_kind:pause",
        "unknown_event_kind:wave",
    ]
    events = pd.read_parquet(tmp_path / "out" / "events.parquet")
    assert (events.event == "pause").sum() == 2
    report = pd.read_parquet(tmp_path / "out" / "ingest_report.parquet").set_index("topic")
    row = report.loc["/trial/event", "flags"].split(",")
    assert "unknown_event_kind:pause:2" in row
    assert "unknown_event_kind:wave:1" in row
