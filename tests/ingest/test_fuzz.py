"""ingest under random and mutated bytes: format detection and every reader raise only
IngestError (or report damage), never another exception, never a hang."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from preshape.ingest import IngestError
from preshape.ingest.detect import MCAP_MAGIC, ROSBAG_MAGIC, SQLITE_MAGIC, detect_file
from preshape.ingest.logfile import ingest_log
from preshape.ingest.parts import PartWriter
from preshape.ingest.topicmap import load_topic_map
from tests.ingest.fixtures import TrialSpec, write_log

SETTINGS = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    derandomize=True,
)


@pytest.fixture(scope="module")
def seeds() -> dict[str, bytes]:
    """Small valid logs of each single-file format (bytes), to mutate."""
    tmp = Path(tempfile.mkdtemp(prefix="fuzz_seeds."))
    try:
        out = {}
        for name, fmt, opts in (
            ("z.mcap", "mcap", {"chunk_size": 2000}),
            ("u.mcap", "mcap", {"chunk_size": 2000, "compression": None}),
            ("l.mcap", "mcap", {"chunk_size": 2000, "compression": "lz4"}),
            ("a.bag", "bag", {"chunk_size": 2000}),
        ):
            write_log(tmp / name, [TrialSpec("F01-test-000", n_frames=12)], fmt, **opts)
            out[name] = (tmp / name).read_bytes()
        write_log(tmp / "db", [TrialSpec("F01-test-000", n_frames=12)], "ros2-sqlite")
        out["db.db3"] = next((tmp / "db").glob("*.db3")).read_bytes()
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _ingest_bytes(data: bytes, name: str) -> None:
    """Detection then a full ingest of one file; only IngestError may escape."""
    tmp = Path(tempfile.mkdtemp(prefix="fuzz."))
    try:
        path = tmp / "logs" / name
        path.parent.mkdir()
        path.write_bytes(data)
        try:
            source = detect_file(path)
        except IngestError:
            return
        part = tmp / "part"
        part.mkdir()
        writer = PartWriter(part)
        try:
            ingest_log(source, load_topic_map("default"), writer, name)
        except IngestError:
            writer.abort()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@SETTINGS
@given(
    prefix=st.sampled_from([b"", MCAP_MAGIC, ROSBAG_MAGIC, SQLITE_MAGIC]),
    body=st.binary(max_size=600),
)
def test_random_bytes_give_only_ingest_errors(prefix: bytes, body: bytes) -> None:
    _ingest_bytes(prefix + body, "random.log")


@SETTINGS
@given(
    seed_name=st.sampled_from(["z.mcap", "u.mcap", "l.mcap", "a.bag", "db.db3"]),
    flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), max_size=4),
    cut=st.one_of(st.none(), st.floats(0, 1)),
)
def test_mutated_logs_give_only_ingest_errors(
    seeds: dict[str, bytes], seed_name: str, flips: list[tuple[float, int]], cut: float | None
) -> None:
    data = bytearray(seeds[seed_name])
    for where, mask in flips:
        data[int(where * len(data))] ^= mask
    if cut is not None:
        data = data[: int(cut * len(data))]
    _ingest_bytes(bytes(data), seed_name)


def test_seed_logs_ingest_cleanly(seeds: dict[str, bytes]) -> None:
    """The unmutated seeds are valid, so the fuzz above starts from real logs."""
    for name in ("z.mcap", "u.mcap", "l.mcap", "a.bag"):
        tmp = Path(tempfile.mkdtemp(prefix="fuzzseed."))
        try:
            (tmp / name).write_bytes(seeds[name])
            writer = PartWriter(tmp)
            result = ingest_log(detect_file(tmp / name), load_topic_map("default"), writer, name)
            assert result.damage is None
            assert result.n_trials == 1
            assert np.sum(list(result.read.values())) == np.sum(list(result.declared.values()))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
