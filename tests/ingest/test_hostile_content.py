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
from tests.ingest.fixtures import TrialSpec, write_log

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
