"""Issue 12, silent mis-segmentation: trials must not depend on the order messages are stored in.

MCAP allows any order. A valid multi-trial log is written newest-first, in per-topic blocks,
shuffled in windows and in a random permutation drawn by hypothesis; each must give the same
trials, frames and events as the log in time order. A stream fed by two channels on one topic
is merged in time order, and says nothing about storage order.
"""

from __future__ import annotations

import random
import shutil
import tempfile
from pathlib import Path

import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from preshape.ingest.run import ingest_paths
from preshape.ingest.topicmap import load_topic_map
from tests.ingest.fixtures import RawMessage, TrialSpec, read_mcap_messages, write_log, write_mcap

_TRIALS = [
    TrialSpec("S01-test-000", n_frames=40, change_to="plate", change_frame=15),
    TrialSpec("S01-test-001", n_frames=35, t0_ns=1_700_000_010_000_000_000, completed=False),
    TrialSpec("S01-test-002", n_frames=30, t0_ns=1_700_000_020_000_000_000, target="plate"),
]


def _tables(log: Path, out: Path) -> dict[str, pd.DataFrame]:
    summary = ingest_paths([log], out, load_topic_map("default"), progress=False, study="t")
    assert [f.status for f in summary.files] == ["ok"], [f.error for f in summary.files]
    return {
        name: pd.read_parquet(out / f"{name}.parquet")
        for name in ("trials", "frames", "events", "configurations")
    }


def _same(a: dict[str, pd.DataFrame], b: dict[str, pd.DataFrame]) -> None:
    for name in a:
        pd.testing.assert_frame_equal(a[name], b[name], check_exact=True, obj=name)


class _Log(tuple):  # type: ignore[type-arg]
    """(messages, tables) of the time-ordered log, with a short repr for hypothesis."""

    def __repr__(self) -> str:
        return f"<time-ordered log of {len(self[0])} messages>"


@pytest.fixture(scope="module")
def in_time_order(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[RawMessage], dict]:
    """The log's messages sorted by log time (stable), and the tables they give."""
    root = tmp_path_factory.mktemp("order")
    write_log(root / "src.mcap", [TrialSpec(**vars(t) | {"arrays": {}}) for t in _TRIALS])
    messages = sorted(read_mcap_messages(root / "src.mcap"), key=lambda m: m.log_time)
    write_mcap(root / "sorted" / "log.mcap", messages)  # every variant is named log.mcap
    tables = _tables(root / "sorted" / "log.mcap", root / "out")
    assert list(tables["trials"].trial_id) == [t.trial_id for t in _TRIALS]
    assert list(tables["trials"].n_frames) == [t.n_frames for t in _TRIALS]
    return _Log((messages, tables))


def _ingest_in_order(messages: list[RawMessage], order: list[int]) -> dict[str, pd.DataFrame]:
    tmp = Path(tempfile.mkdtemp(prefix="storage_order."))
    try:
        write_mcap(tmp / "log.mcap", [messages[i] for i in order], chunk_size=4096)
        return _tables(tmp / "log.mcap", tmp / "out")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _per_topic_blocks(messages: list[RawMessage]) -> list[int]:
    topics = sorted({m.topic for m in messages})
    return [i for topic in topics for i, m in enumerate(messages) if m.topic == topic]


def _windows(messages: list[RawMessage], width: int, seed: int) -> list[int]:
    rng = random.Random(seed)
    order = list(range(len(messages)))
    for lo in range(0, len(order), width):
        window = order[lo : lo + width]
        rng.shuffle(window)
        order[lo : lo + width] = window
    return order


@pytest.mark.parametrize("layout", ["newest_first", "per_topic_blocks", "windows_50", "windows_7"])
def test_storage_layouts_give_the_trials_of_the_time_ordered_log(
    in_time_order: tuple[list[RawMessage], dict], layout: str
) -> None:
    messages, expected = in_time_order
    order = {
        "newest_first": list(range(len(messages)))[::-1],
        "per_topic_blocks": _per_topic_blocks(messages),
        "windows_50": _windows(messages, 50, 1),
        "windows_7": _windows(messages, 7, 2),
    }[layout]
    _same(_ingest_in_order(messages, order), expected)


@settings(
    max_examples=10,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(seed=st.integers(0, 2**32 - 1), width=st.sampled_from([2, 13, 200, 10_000]))
def test_any_storage_order_gives_the_trials_of_the_time_ordered_log(
    in_time_order: tuple[list[RawMessage], dict], seed: int, width: int
) -> None:
    """Random permutations within windows of ``width`` messages (10 000: the whole log)."""
    messages, expected = in_time_order
    _same(_ingest_in_order(messages, _windows(messages, width, seed)), expected)


def test_two_channels_on_one_topic_are_merged_without_a_false_flag(
    in_time_order: tuple[list[RawMessage], dict], tmp_path: Path
) -> None:
    messages, expected = in_time_order
    # every other /omni/pose message on a second channel (another message encoding name is
    # not possible; a second schema registration of the same type gives a second channel)
    split = []
    k = 0
    for m in messages:
        if m.topic == "/omni/pose":
            k += 1
            if k % 2:
                m = RawMessage(**vars(m) | {"schema_data": m.schema_data + b"\n"})
        split.append(m)
    write_mcap(tmp_path / "log.mcap", split)
    from mcap.reader import make_reader

    with open(tmp_path / "log.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    assert sum(c.topic == "/omni/pose" for c in summary.channels.values()) == 2
    tables = _tables(tmp_path / "log.mcap", tmp_path / "out")
    _same(tables, expected)
    assert not any("time_backwards" in f for f in tables["trials"].quality_flags)


def test_two_ros1_connections_on_one_topic_are_merged_without_a_false_flag(
    tmp_path: Path,
) -> None:
    """A ROS 1 bag whose /omni/pose comes from two publishers (two connections), in time
    order: one stream, every frame, no flag (it raised time_backwards)."""
    from rosbags.rosbag1 import Reader, Writer

    src = tmp_path / "src.bag"
    write_log(src, [TrialSpec("S01-test-000", n_frames=40)], fmt="bag")
    dst = tmp_path / "two" / "log.bag"
    dst.parent.mkdir()
    with Reader(src) as reader, Writer(dst) as writer:
        out = {}
        for conn in reader.connections:
            kw = {"msgdef": conn.msgdef.data, "md5sum": conn.digest}
            out[conn.id] = [writer.add_connection(conn.topic, conn.msgtype, **kw)]
            if conn.topic == "/omni/pose":
                out[conn.id].append(
                    writer.add_connection(conn.topic, conn.msgtype, callerid="/second", **kw)
                )
        k = 0
        for conn, t, raw in reader.messages():
            targets = out[conn.id]
            if len(targets) == 2:
                k += 1
            writer.write(targets[k % 2] if len(targets) == 2 else targets[0], t, raw)
    one = _tables(src, tmp_path / "out1")
    two = _tables(dst, tmp_path / "out2")
    for name in ("frames", "events", "configurations"):
        pd.testing.assert_frame_equal(one[name], two[name], check_exact=True, obj=name)
    assert list(two["trials"].n_frames) == [40]
    assert two["trials"].quality_flags.iloc[0] == one["trials"].quality_flags.iloc[0]
    assert "time_backwards" not in two["trials"].quality_flags.iloc[0]
