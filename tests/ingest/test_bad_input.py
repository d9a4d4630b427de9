"""ingest: every bad input gives its documented error or flag, the other logs of the same run
still ingest, and nothing partial is left behind."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType

from preshape.ingest import IngestError
from preshape.ingest.run import ingest_paths
from preshape.ingest.topicmap import BUILTIN_DIR, load_topic_map
from preshape.io import MARKER
from tests.ingest.fixtures import (
    TrialSpec,
    read_mcap_messages,
    write_log,
    write_mcap,
)

GOOD_ID = "G01-test-000"


def _leftovers(out: Path) -> list[Path]:
    return [p for p in out.rglob("*") if p.name.endswith(".tmp") or ".tmp" in p.name]


def _run(logs: Path, out: Path, topic_map: str = "default", paths: list[Path] | None = None):
    """Ingest ``logs`` (which also holds a good log) and check the good log made it."""
    write_log(logs / "good.mcap", [TrialSpec(GOOD_ID, n_frames=40)])
    summary = ingest_paths(
        paths or [logs], out, load_topic_map(topic_map), progress=False, study="t"
    )
    by_file = {Path(f.file).name: f for f in summary.files}
    assert by_file["good.mcap"].status == "ok"
    trials = pd.read_parquet(out / "trials.parquet")
    assert GOOD_ID in set(trials.trial_id)
    assert _leftovers(out) == []
    report = pd.read_parquet(out / "ingest_report.parquet")
    return summary, by_file, trials, report


def _file_row(report: pd.DataFrame, name: str) -> pd.Series:
    rows = report[(report.file.map(lambda f: Path(f).name) == name) & report.topic.isna()]
    assert len(rows) == 1
    return rows.iloc[0]


def _two(n: int = 300) -> list[TrialSpec]:
    return [
        TrialSpec("B01-test-000", n_frames=n),
        TrialSpec("B01-test-001", n_frames=n, t0_ns=1_700_000_100_000_000_000),
    ]


@pytest.mark.parametrize(
    ("fraction", "cut_inside_a_trial", "n_started"),
    [(0.35, True, 1), (0.75, True, 2), (0.98, False, 2)],
)
def test_truncated_mcap_salvages_what_precedes_the_damage(
    tmp_path: Path, fraction: float, cut_inside_a_trial: bool, n_started: int
) -> None:
    src = tmp_path / "src.mcap"
    trials = write_log(src, _two(), chunk_size=16_000)
    data = src.read_bytes()
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "cut.mcap").write_bytes(data[: int(len(data) * fraction)])
    _, by_file, tr, report = _run(logs, tmp_path / "out")
    assert by_file["cut.mcap"].status == "partial"
    assert "truncated" in by_file["cut.mcap"].error
    assert "truncated" in _file_row(report, "cut.mcap")["flags"]
    mine = tr[tr.source == "cut.mcap"].set_index("trial_id")
    # every trial that started before the cut, in order (two equal trials, the second mid-file)
    assert list(mine.index) == ["B01-test-000", "B01-test-001"][:n_started]
    for _, trial in mine.iterrows():  # complete, or marked as cut short
        assert trial.completed or "partial" in trial.quality_flags.split(",")
    assert bool(mine.iloc[-1].completed) is not cut_inside_a_trial
    frames = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    got = frames[frames.trial_id == mine.index[0]].master_px.to_numpy()
    np.testing.assert_array_equal(got, trials[0].arrays["master_p"][: len(got), 0])


def test_mcap_truncated_inside_the_header_fails(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    write_log(src, _two(50))
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "stub.mcap").write_bytes(src.read_bytes()[:12])
    _, by_file, _, _ = _run(logs, tmp_path / "out")
    assert by_file["stub.mcap"].status == "failed"
    assert "no message readable" in by_file["stub.mcap"].error


@pytest.mark.parametrize(("fraction", "n_started"), [(0.4, 1), (0.8, 2)])
def test_truncated_bag_is_scanned_up_to_the_damage(
    tmp_path: Path, fraction: float, n_started: int
) -> None:
    src = tmp_path / "src.bag"
    trials = write_log(src, _two(150), "bag", chunk_size=8_000)
    data = src.read_bytes()
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "cut.bag").write_bytes(data[: int(len(data) * fraction)])
    _, by_file, tr, report = _run(logs, tmp_path / "out")
    outcome = by_file["cut.bag"]
    assert outcome.status == "partial"
    assert "bag index unreadable" in outcome.error
    assert "unindexed" in _file_row(report, "cut.bag")["flags"].split(",")
    mine = tr[tr.source == "cut.bag"].set_index("trial_id")
    assert list(mine.index) == ["B01-test-000", "B01-test-001"][:n_started]
    assert not mine.iloc[-1].completed
    assert "partial" in mine.iloc[-1].quality_flags.split(",")
    frames = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    got = frames[frames.trial_id == mine.index[0]]
    np.testing.assert_array_equal(
        got.master_px.to_numpy(), trials[0].arrays["master_p"][: len(got), 0]
    )


def test_bag_cut_before_its_first_chunk_fails_naming_the_file(tmp_path: Path) -> None:
    src = tmp_path / "src.bag"
    write_log(src, _two(100), "bag")
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "cut.bag").write_bytes(src.read_bytes()[:3000])
    _, by_file, tr, _ = _run(logs, tmp_path / "out")
    assert by_file["cut.bag"].status == "failed"
    assert "cut.bag: no message readable" in by_file["cut.bag"].error
    assert "cut.bag" not in set(tr.source)


def _flip_inside_chunk(path: Path, out: Path) -> None:
    """Flip one byte in the middle of the second chunk's (possibly compressed) records."""
    with open(path, "rb") as fh:
        chunk = make_reader(fh).get_summary().chunk_indexes[1]
    data = bytearray(path.read_bytes())
    end = chunk.chunk_start_offset + chunk.chunk_length
    data[end - chunk.compressed_size // 2] ^= 0x5A
    out.write_bytes(bytes(data))


@pytest.mark.parametrize("compression", ["zstd", None])
def test_flipped_byte_in_a_chunk_is_skipped_and_the_shortfall_reported(
    tmp_path: Path, compression: str | None
) -> None:
    src = tmp_path / "src.mcap"
    write_log(src, _two(), chunk_size=16_000, compression=compression)
    logs = tmp_path / "logs"
    logs.mkdir()
    _flip_inside_chunk(src, logs / "flipped.mcap")
    _, by_file, tr, report = _run(logs, tmp_path / "out")
    outcome = by_file["flipped.mcap"]
    assert outcome.status == "partial"
    assert "declared" in outcome.error
    assert "read" in outcome.error
    assert "corrupt_chunk" in _file_row(report, "flipped.mcap")["flags"]
    topics = report[(report.file == "flipped.mcap") & report.topic.notna()]
    short = topics[topics.read < topics.declared]
    assert len(short) > 0
    assert short["flags"].str.contains("count_shortfall").all()
    assert set(tr[tr.source == "flipped.mcap"].trial_id) == {"B01-test-000", "B01-test-001"}


def test_mcap_without_summary_is_read_and_flagged(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    write_log(src, _two(60))
    logs = tmp_path / "logs"
    write_mcap(
        logs / "nosummary.mcap",
        read_mcap_messages(src),
        index_types=IndexType.NONE,
        repeat_channels=False,
        repeat_schemas=False,
        use_statistics=False,
        use_summary_offsets=False,
        compression=CompressionType.NONE,
    )
    _, by_file, tr, report = _run(logs, tmp_path / "out")
    assert by_file["nosummary.mcap"].status == "ok"
    flags = _file_row(report, "nosummary.mcap")["flags"].split(",")
    assert "no_summary" in flags
    assert "no_declared_counts" in flags
    assert (tr[tr.source == "nosummary.mcap"].n_frames == 60).all()


@pytest.mark.parametrize("fmt", ["ros2-sqlite", "ros2-mcap"])
def test_ros2_folder_without_metadata_yaml_is_recovered(tmp_path: Path, fmt: str) -> None:
    logs = tmp_path / "logs"
    trials = write_log(logs / "bag2", _two(70), fmt)
    (logs / "bag2" / "metadata.yaml").unlink()
    _, by_file, tr, report = _run(logs, tmp_path / "out")
    assert by_file["bag2"].status == "ok"
    assert "recovered" in _file_row(report, "bag2")["flags"].split(",")
    mine = tr[tr.source == "bag2"]
    assert list(mine.trial_id) == [t.trial_id for t in trials]
    assert (mine.source_format == fmt.replace("sqlite", "sqlite3")).all()
    assert (mine.n_frames == 70).all()


def test_sqlite_bag_without_definitions_uses_project_msg_files(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    trials = write_log(logs / "old", _two(50), "ros2-sqlite", embed_definitions=False)
    _, by_file, tr, _ = _run(logs, tmp_path / "out")
    assert by_file["old"].status == "ok"
    frames = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    f = frames[frames.trial_id == "B01-test-001"]
    np.testing.assert_array_equal(f.logged_intention.to_numpy(), trials[1].arrays["intention"])
    ev = set(tr[tr.source == "old"].task)
    assert ev == {"knob"}


def test_empty_file_non_log_and_empty_folder_are_reported(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "notes.txt").write_text("hello, not a log")
    (tmp_path / "nothing").mkdir()
    (tmp_path / "nothing" / "readme.md").write_text("no logs here")
    paths = [logs, tmp_path / "empty.mcap", tmp_path / "notes.txt", tmp_path / "nothing"]
    summary, by_file, _, report = _run(logs, tmp_path / "out", paths=paths)
    assert by_file["empty.mcap"].status == "failed"
    assert "empty file" in by_file["empty.mcap"].error
    assert "not a log" in by_file["notes.txt"].error
    assert "holds no logs" in by_file["nothing"].error
    assert not summary.all_ingested
    assert _file_row(report, "notes.txt").status == "failed"


def _rewrite(src: Path, dst: Path, keep=lambda m: True, change=lambda i, m: None) -> None:
    messages = [m for m in read_mcap_messages(src) if keep(m)]
    for i, m in enumerate(messages):
        change(i, m)
    write_mcap(dst, messages)


def test_missing_required_topics_lists_what_the_log_has(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    write_log(src, _two(30))
    logs = tmp_path / "logs"
    _rewrite(src, logs / "armonly.mcap", keep=lambda m: not m.topic.startswith("/omni/"))
    _, by_file, tr, _ = _run(logs, tmp_path / "out")
    error = by_file["armonly.mcap"].error
    assert by_file["armonly.mcap"].status == "failed"
    assert "missing required stream" in error
    assert "'default'" in error
    assert "/omni/pose" in error
    assert "/wmra/joint_states" in error
    assert "armonly.mcap" not in set(tr.source)


def test_unknown_message_type(tmp_path: Path) -> None:
    src = tmp_path / "src.mcap"
    write_log(src, _two(30))
    logs = tmp_path / "logs"

    def rename(topic: str, newtopic: str | None = None):
        def change(i: int, m) -> None:
            if m.topic == topic:
                m.schema_name, m.schema_encoding, m.schema_data = "acme_msgs/msg/Thing", "", b""
                m.topic = newtopic or m.topic

        return change

    _rewrite(src, logs / "bound.mcap", change=rename("/omni/buttons"))
    _rewrite(src, logs / "unbound.mcap", change=rename("/omni/buttons", "/acme/thing"))
    text = (BUILTIN_DIR / "default.toml").read_text()
    loose = text.replace('type = "sensor_msgs/msg/Joy"\n', "")
    (tmp_path / "loose.toml").write_text(loose)
    _, by_file, _, report = _run(logs, tmp_path / "out")
    assert by_file["bound.mcap"].status == "failed"
    assert "expects sensor_msgs/msg/Joy" in by_file["bound.mcap"].error
    assert by_file["unbound.mcap"].status == "ok"
    row = report[(report.file == "unbound.mcap") & (report.topic == "/acme/thing")].iloc[0]
    assert "unknown_type" in row["flags"]
    # with no type pinned in the map the type itself is unknown
    summary = ingest_paths(
        [logs / "bound.mcap"],
        tmp_path / "out2",
        load_topic_map(tmp_path / "loose.toml"),
        progress=False,
    )
    assert "unknown message type acme_msgs/msg/Thing" in summary.files[0].error


def test_nan_and_non_unit_quaternions_are_flagged(tmp_path: Path) -> None:
    def spoil(a: dict[str, np.ndarray]) -> None:
        a["master_p"][5, 1] = np.nan
        a["gripper_q"][7] *= 1.5

    logs = tmp_path / "logs"
    write_log(logs / "spoilt.mcap", _two(40)[:1], mutate=spoil)
    _, by_file, tr, report = _run(logs, tmp_path / "out")
    assert by_file["spoilt.mcap"].status == "ok"
    flags = tr.set_index("trial_id").loc["B01-test-000", "quality_flags"].split(",")
    assert "nan:/omni/pose" in flags
    assert "non_unit_quaternion:/wmra/gripper_pose" in flags
    rows = report[report.file == "spoilt.mcap"].set_index("topic")
    assert "nan" in rows.loc["/omni/pose", "flags"]
    assert "non_unit_quaternion" in rows.loc["/wmra/gripper_pose", "flags"]
    frames = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    assert np.isnan(frames[frames.trial_id == "B01-test-000"].master_py.iloc[5])


def test_timestamps_swapped_and_duplicated_are_repaired_and_the_drop_said(tmp_path: Path) -> None:
    """Swapped log times are storage order (MCAP allows any): sorted, and only the header
    stamps, now out of order, say so; a repeated log time drops a message: the log is
    partial, not ok (issue 12)."""
    src = tmp_path / "src.mcap"
    trials = write_log(src, _two(50)[:1])
    t = trials[0].t_ns
    counters = {"/omni/pose": 0, "/wmra/joint_states": 0}

    def change(i: int, m) -> None:
        if m.topic in counters:
            k = counters[m.topic]
            counters[m.topic] += 1
            if m.topic == "/omni/pose" and k in (10, 11):
                m.log_time = int(t[21 - k])  # 10 <-> 11 swapped
            if m.topic == "/wmra/joint_states" and k == 20:
                m.log_time = int(t[19])

    logs = tmp_path / "logs"
    _rewrite(src, logs / "clock.mcap", change=change)
    _, by_file, tr, _ = _run(logs, tmp_path / "out")
    assert by_file["clock.mcap"].status == "partial"
    assert (
        "topic /wmra/joint_states: 1 of 50 messages share a log time" in by_file["clock.mcap"].error
    )
    row = tr.set_index("trial_id").loc["B01-test-000"]
    flags = row.quality_flags.split(",")
    assert not [f for f in flags if f.startswith("time_backwards")]
    assert "stamp_backwards:/omni/pose" in flags
    assert "duplicate_times:/wmra/joint_states" in flags
    assert row.n_frames == 50
    f = pd.read_parquet(tmp_path / "out" / "frames.parquet")
    f = f[f.trial_id == "B01-test-000"].reset_index(drop=True)
    q = trials[0].arrays["q"]
    # the repeated time keeps the first sample; frame 20 is interpolated from its neighbours
    expected = np.interp(t[20], [t[19], t[21]], [q[19, 0], q[21, 0]])
    np.testing.assert_allclose(f.q_0[20], expected, rtol=1e-12)
    assert f.master_px[10] == trials[0].arrays["master_p"][11, 0]


def test_topic_map_naming_a_missing_field(tmp_path: Path) -> None:
    text = (BUILTIN_DIR / "default.toml").read_text()
    bad = text.replace('px = "pose.position.x"', 'px = "pose.posn.x"', 1)
    (tmp_path / "bad.toml").write_text(bad)
    logs = tmp_path / "logs"
    write_log(logs / "x.mcap", _two(20)[:1])
    summary = ingest_paths(
        [logs], tmp_path / "out", load_topic_map(tmp_path / "bad.toml"), progress=False
    )
    (outcome,) = summary.files
    assert outcome.status == "failed"
    assert "pose.posn.x" in outcome.error
    assert "'posn'" in outcome.error
    assert "master_pose.px" in outcome.error
    assert _leftovers(tmp_path / "out") == []


@pytest.mark.parametrize(
    ("old", "new", "named"),
    [
        ("gap_factor = 5.0", 'gap_factor = "five"', "[quality].gap_factor"),
        ("gap_factor = 5.0", "gap_factor = 0", "[quality].gap_factor"),
        ("gap_factor = 5.0", "gap_fact = 5.0", "unknown key(s) ['gap_fact']"),
        ("[quality]", "quality = 3\n[quality_]", "unknown key(s) ['quality_']"),
    ],
)
def test_malformed_topic_map_values_are_ingest_errors(
    tmp_path: Path, old: str, new: str, named: str
) -> None:
    text = (BUILTIN_DIR / "default.toml").read_text()
    assert old in text
    (tmp_path / "bad.toml").write_text(text.replace(old, new, 1))
    with pytest.raises(IngestError, match=re.escape(named)) as info:
        load_topic_map(tmp_path / "bad.toml")
    assert str(tmp_path / "bad.toml") in str(info.value)


@pytest.mark.parametrize(
    ("old", "new", "named"),
    [
        ('clock = ["master_pose", "master_joints"]', "clock = 3", "clock must be a list"),
        (
            'required_any = [["master_pose", "master_joints"]]',
            "required_any = [{a = 1}]",
            "required_any[0]",
        ),
        (
            'required_any = [["master_pose", "master_joints"]]',
            "required_any = 1",
            "required_any must be a list",
        ),
    ],
)
def test_topic_map_stream_lists_are_checked(tmp_path: Path, old: str, new: str, named: str) -> None:
    text = (BUILTIN_DIR / "default.toml").read_text()
    assert old in text
    (tmp_path / "bad.toml").write_text(text.replace(old, new, 1))
    with pytest.raises(IngestError, match=re.escape(named)):
        load_topic_map(tmp_path / "bad.toml")


def test_strict_makes_any_failure_fatal_and_writes_nothing(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", _two(20)[:1])
    (logs / "b.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    with pytest.raises(IngestError, match=r"b\.mcap"):
        ingest_paths(
            [logs], tmp_path / "out", load_topic_map("default"), strict=True, progress=False
        )
    assert not (tmp_path / "out" / "trials.parquet").exists()
    assert _leftovers(tmp_path / "out") == []


def test_a_crash_mid_log_leaves_no_partial_output(tmp_path: Path, monkeypatch) -> None:
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", _two(30))
    out = tmp_path / "out"
    from preshape.ingest import parts as ingest_parts

    real = ingest_parts.iter_frames
    calls = []

    def dies_on_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(ingest_parts, "iter_frames", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        ingest_paths([logs], out, load_topic_map("default"), progress=False)
    assert calls == [1, 1]
    left = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
    assert left == [MARKER]  # the folder is preshape's; no table, part or lock is left


def test_mm_units_joint_limits_and_gaps_are_flagged(tmp_path: Path) -> None:
    def spoil(a: dict[str, np.ndarray]) -> None:
        a["master_p"] *= 1000.0  # written in mm where the map declares m
        a["q"][3, 2] = 4.0  # beyond the WMRA's 170 degrees

    src = tmp_path / "src.mcap"
    write_log(src, _two(60)[:1], mutate=spoil)
    logs = tmp_path / "logs"
    counter = {"k": 0}

    def keep(m) -> bool:
        if m.topic != "/assist/enabled":
            return True
        counter["k"] += 1
        return not 20 <= counter["k"] < 40  # a 20-frame hole

    _rewrite(src, logs / "odd.mcap", keep=keep)
    _, by_file, tr, _ = _run(logs, tmp_path / "out")
    assert by_file["odd.mcap"].status == "ok"
    flags = tr.set_index("trial_id").loc["B01-test-000", "quality_flags"].split(",")
    assert "mm_units:/omni/pose" in flags
    assert "joint_limits:/wmra/joint_states" in flags
    assert "gap:/assist/enabled" in flags
    assert not any(f.endswith(":/wmra/gripper_pose") for f in flags)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda t: t + "\n[streams.wrist]\ntopic = '/x'\n", "unknown stream 'wrist'"),
        (lambda t: t.replace('units = "m"', 'units = "inch"', 1), "units must be 'm' or 'mm'"),
        (lambda t: t.replace('qw = "pose.orientation.w"\n', "", 1), "give all of"),
        (lambda t: t.replace("count = 7", "count = 3"), "missing column(s)"),
        (lambda t: t.replace('name = "default"', 'nmae = "default"'), "unknown key(s) ['nmae']"),
        (lambda t: t.replace('px = "pose.position.x"', 'px = "pose..x"', 1), "field path"),
        (lambda t: t + "[", "not valid TOML"),
    ],
)
def test_invalid_topic_maps_name_the_key(tmp_path: Path, change, message: str) -> None:
    path = tmp_path / "map.toml"
    path.write_text(change((BUILTIN_DIR / "default.toml").read_text()))
    with pytest.raises(IngestError, match=r"map\.toml") as info:
        load_topic_map(path)
    assert message in str(info.value)


def test_builtin_topic_maps_load() -> None:
    names = {p.stem for p in BUILTIN_DIR.glob("*.toml")}
    assert names == {"default", "geomagic", "omni_common", "phantom_omni"}
    for name in names:
        topic_map = load_topic_map(name)
        assert topic_map.name == name
        assert topic_map.required_any
    assert load_topic_map("geomagic").streams["master_pose"].scale == 1e-3
    assert "omni1_joint_states" in load_topic_map("phantom_omni").streams["master_joints"].topic
    with pytest.raises(IngestError, match="not a built-in map"):
        load_topic_map("nonexistent")


def test_a_bad_sidecar_names_the_key(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    write_log(logs / "free.mcap", [TrialSpec("x", n_frames=10)], events=False, master_only=True)
    (logs / "free.mcap.toml").write_text('trial_index = "seven"\n')
    _, by_file, _, _ = _run(logs, tmp_path / "out")
    assert by_file["free.mcap"].status == "failed"
    assert "trial_index must be an integer" in by_file["free.mcap"].error


def test_a_folder_of_logs_is_not_taken_for_a_bag(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    write_log(logs / "logs.mcap", _two(20)[:1])  # named like rosbags' storage of "logs"
    _, by_file, tr, report = _run(logs, tmp_path / "out")  # adds good.mcap next to it
    assert by_file["logs.mcap"].status == "ok"
    assert "recovered" not in _file_row(report, "logs.mcap")["flags"]
    assert set(tr.source) == {"good.mcap", "logs.mcap"}
