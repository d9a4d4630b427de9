"""The real Geomagic Touch recording (../shared/data) ingests with the geomagic topic map into
one master-only trial whose values are the bag's, read independently with rosbags."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from rosbags.highlevel import AnyReader

from preshape.ingest.run import ingest_paths
from preshape.ingest.topicmap import load_topic_map

pytestmark = pytest.mark.realdata

BAG = "geomagic1_2016-11-29-21-49-47.bag"


def _read_bag(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    with AnyReader([path]) as reader:
        for topic in ("/Geomagic/joint_states", "/Geomagic/end_effector_pose"):
            cons = [c for c in reader.connections if c.topic == topic]
            t, v = [], []
            for con, ts, raw in reader.messages(connections=cons):
                t.append(ts)
                v.append(reader.deserialize(raw, con.msgtype).position)
            out[topic] = (np.array(t, dtype=np.int64), np.array(v))
    return out


def test_real_recording_is_one_master_only_trial(shared_data: Path, tmp_path: Path) -> None:
    bag = shared_data / BAG
    out = tmp_path / "tables" / "geomagic"
    summary = ingest_paths([bag], out, load_topic_map("geomagic"), progress=False)
    assert summary.all_ingested, summary.files
    trials = pd.read_parquet(out / "trials.parquet")
    assert len(trials) == 1
    trial = trials.iloc[0]
    assert trial.trial_id == "geomagic1_2016-11-29-21-49-47"
    assert not trial.has_arm
    assert trial.n_frames == 2743
    assert trial.source_format == "ros1"
    assert trial.study == "geomagic"

    ref = _read_bag(bag)
    t_j, joints = ref["/Geomagic/joint_states"]
    t_p, pos_mm = ref["/Geomagic/end_effector_pose"]
    assert trial.rate_hz == pytest.approx(2742 * 1e9 / (t_j[-1] - t_j[0]), abs=1e-3)
    assert trial.rate_hz == pytest.approx(100.0, abs=0.1)
    assert trial.t_start_ns == t_j[0]
    assert trial.t_end_ns == t_j[-1]

    f = pd.read_parquet(out / "frames.parquet")
    np.testing.assert_array_equal(f[[f"master_joint_{i}" for i in range(6)]].to_numpy(), joints)
    # the stylus position is published ~15 µs after the joints: linear in log time, mm -> m
    expected = np.stack([np.interp(t_j, t_p, pos_mm[:, k]) for k in range(3)], axis=1) / 1000.0
    np.testing.assert_allclose(f[["master_px", "master_py", "master_pz"]].to_numpy(), expected)
    np.testing.assert_allclose(
        f.iloc[0][["master_px", "master_py", "master_pz"]].astype(float),
        [0.0, -0.06551, -0.08811],
        atol=1e-5,
    )  # the inkwell
    for column in ("master_qx", "master_qw", "q_0", "gripper_qw", "obs_0"):
        assert column not in f.columns or f[column].isna().all()
    assert not f.clutch.any()  # no button messages in the recording: never pressed
    assert not f.assist_enabled.any()
    assert trial.quality_flags == "absent:clutch"  # the map names /Geomagic/button
    assert (f.logged_intention == -1).all()

    report = pd.read_parquet(out / "ingest_report.parquet")
    topics = report[report.topic.notna()]
    assert (topics.declared == topics.read).all()
    assert topics.set_index("topic").loc["/Geomagic/joint_states", "read"] == 2743


def test_real_recording_with_the_default_map_names_the_missing_stream(
    shared_data: Path, tmp_path: Path
) -> None:
    summary = ingest_paths(
        [shared_data / BAG], tmp_path / "out", load_topic_map("default"), progress=False
    )
    (outcome,) = summary.files
    assert outcome.status == "failed"
    assert "/omni/pose" in outcome.error
    assert "/Geomagic/joint_states" in outcome.error
