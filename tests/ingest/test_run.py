"""ingest: logs written by datasets.recording come back as the tables of what was written."""

from __future__ import annotations

import contextlib
import hashlib
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation

from preshape.cli import main
from preshape.ingest.run import ingest_paths
from preshape.ingest.topicmap import BUILTIN_DIR, load_topic_map
from preshape.io import output_dir, record_temporary
from preshape.tables import CONFIGURATIONS, EVENTS, INGEST_REPORT, TRIALS, frames_schema
from tests.ingest.fixtures import TrialSpec, ros1_bag_to_mcap, tripod_like, write_log

TABLES = ("trials", "frames", "events", "configurations", "ingest_report")


def _two_trials() -> list[TrialSpec]:
    return [
        TrialSpec("S01-test-000", n_frames=90, target="knob", trial_index=4, seed=21),
        TrialSpec(
            "S01-compare-001",
            n_frames=120,
            phase="compare",
            mode="unassisted",
            target="plate",
            change_to="knob",
            change_frame=50,
            completed=False,
            trial_index=5,
            seed=22,
            t0_ns=1_700_000_100_000_000_000,
        ),
    ]


def _ingest(paths: list[Path], out: Path, topic_map: str = "default", **kw: object):
    return ingest_paths(paths, out, load_topic_map(topic_map), progress=False, **kw)


def _frames(out: Path) -> pd.DataFrame:
    return pd.read_parquet(out / "frames.parquet")


def _assert_trial_frames(frames: pd.DataFrame, spec: TrialSpec, conf) -> None:
    f = frames[frames.trial_id == spec.trial_id].reset_index(drop=True)
    a = spec.arrays
    assert len(f) == spec.n_frames
    assert (f.frame.to_numpy() == np.arange(spec.n_frames)).all()
    np.testing.assert_allclose(f.t_s.to_numpy(), np.arange(spec.n_frames) / 450.0, rtol=1e-12)
    np.testing.assert_array_equal(
        f[["master_px", "master_py", "master_pz"]].to_numpy(), a["master_p"]
    )
    np.testing.assert_array_equal(
        f[["master_qx", "master_qy", "master_qz", "master_qw"]].to_numpy(), a["master_q"]
    )
    np.testing.assert_array_equal(
        f[[f"master_joint_{i}" for i in range(6)]].to_numpy(), a["master_joints"]
    )
    np.testing.assert_array_equal(f.clutch.to_numpy(bool), a["clutch"])
    np.testing.assert_array_equal(f.assist_enabled.to_numpy(bool), a["assist"])
    np.testing.assert_array_equal(f[[f"q_{i}" for i in range(7)]].to_numpy(), a["q"])
    gq = f[["gripper_qx", "gripper_qy", "gripper_qz", "gripper_qw"]].to_numpy()
    np.testing.assert_array_equal(gq, a["gripper_q"])
    np.testing.assert_array_equal(
        f[["gripper_px", "gripper_py", "gripper_pz"]].to_numpy(), a["gripper_p"]
    )
    # eq. 1 from an independent rotation implementation (scipy)
    z = Rotation.from_quat(a["gripper_q"]).as_matrix()[:, :, 2]
    np.testing.assert_allclose(
        f[["obs_0", "obs_1"]].to_numpy(), z @ conf.alignment_vectors.T, atol=1e-12
    )
    np.testing.assert_array_equal(f.logged_state.to_numpy(), a["state"])
    np.testing.assert_array_equal(f.logged_intention.to_numpy(), a["intention"])
    np.testing.assert_array_equal(f.logged_assist_active.to_numpy(bool), a["assist_active"])


@pytest.mark.parametrize("fmt", ["mcap", "bag", "ros2-sqlite", "ros2-mcap"])
def test_round_trip_tables_equal_what_was_written(tmp_path: Path, fmt: str) -> None:
    conf = tripod_like()
    name = {"mcap": "session.mcap", "bag": "session.bag"}.get(fmt, "session")
    trials = write_log(tmp_path / "logs" / name, _two_trials(), fmt, configurations=conf)
    out = tmp_path / "tables" / "smoke"
    summary = _ingest([tmp_path / "logs"], out)
    assert summary.all_ingested, summary.files
    for t in TABLES:
        assert (out / f"{t}.parquet").is_file()
    assert pq.read_schema(out / "trials.parquet").equals(TRIALS)
    assert pq.read_schema(out / "events.parquet").equals(EVENTS)
    assert pq.read_schema(out / "configurations.parquet").equals(CONFIGURATIONS)
    assert pq.read_schema(out / "ingest_report.parquet").equals(INGEST_REPORT)
    assert pq.read_schema(out / "frames.parquet").equals(frames_schema(2))

    tr = pd.read_parquet(out / "trials.parquet").set_index("trial_id")
    assert list(tr.index) == ["S01-test-000", "S01-compare-001"]  # file order
    first, second = trials
    assert tr.loc[first.trial_id, "task"] == "knob"
    assert tr.loc[second.trial_id, "task"] == "plate_to_knob"
    assert tr.loc[second.trial_id, "change_to"] == "knob"
    assert tr.loc[second.trial_id, "change_time_s"] == pytest.approx(
        (second.t_ns[50] - second.t_ns[0]) / 1e9
    )
    assert bool(tr.loc[first.trial_id, "completed"]) is True
    assert bool(tr.loc[second.trial_id, "completed"]) is False
    assert tr.loc[first.trial_id, "duration_s"] == pytest.approx(
        (first.t_ns[-1] - first.t_ns[0]) / 1e9
    )
    assert tr.loc[first.trial_id, "n_frames"] == 90
    assert tr.loc[first.trial_id, "rate_hz"] == 450.0
    assert tr.loc[second.trial_id, "seed"] == 22
    assert tr.loc[second.trial_id, "trial_index"] == 5
    assert tr.loc[first.trial_id, "study"] == "smoke"
    assert bool(tr.has_arm.all())
    assert (tr.quality_flags == "").all()
    expected_format = {"mcap": "mcap", "bag": "ros1"}.get(fmt, fmt.replace("sqlite", "sqlite3"))
    assert (tr.source_format == expected_format).all()

    frames = _frames(out)
    for spec in trials:
        _assert_trial_frames(frames, spec, conf)

    ev = pd.read_parquet(out / "events.parquet")
    assert ev[ev.trial_id == second.trial_id].event.tolist() == [
        "start",
        "intention_change",
        "abort",
    ]
    cf = pd.read_parquet(out / "configurations.parquet")
    got = cf[cf.trial_id == first.trial_id].sort_values("index")
    np.testing.assert_allclose(
        got[["cx", "cy", "cz"]].to_numpy(), conf.alignment_vectors, atol=1e-12
    )
    R = Rotation.from_quat(got[["qx", "qy", "qz", "qw"]].to_numpy()).as_matrix()
    np.testing.assert_allclose(R, conf.desired_rotations, atol=1e-9)

    rep = pd.read_parquet(out / "ingest_report.parquet")
    topics = rep[rep.topic.notna()]
    assert (topics.declared == topics.read).all()
    assert topics.set_index("topic").loc["/omni/pose", "read"] == 210


def test_ros1_profile_mcap_is_read(tmp_path: Path) -> None:
    conf = tripod_like()
    trials = write_log(tmp_path / "src.bag", _two_trials(), "bag", configurations=conf)
    ros1_bag_to_mcap(tmp_path / "src.bag", tmp_path / "logs" / "ros1.mcap")
    out = tmp_path / "out"
    summary = _ingest([tmp_path / "logs"], out)
    assert summary.all_ingested, summary.files
    frames = _frames(out)
    for spec in trials:
        _assert_trial_frames(frames, spec, conf)


def _digests(out: Path) -> dict[str, str]:
    return {t: hashlib.sha256((out / f"{t}.parquet").read_bytes()).hexdigest() for t in TABLES}


def test_ingest_is_deterministic_and_skips_unchanged_logs(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", _two_trials()[:1])
    write_log(logs / "b.mcap", [TrialSpec("S02-test-000", subject="S02", n_frames=40)])
    out1, out2 = tmp_path / "t1", tmp_path / "t2"
    s1 = _ingest([logs], out1, study="smoke")
    _ingest([logs], out2, study="smoke")
    assert _digests(out1) == _digests(out2)
    assert [f.status for f in s1.files] == ["ok", "ok"]

    again = _ingest([logs], out1, study="smoke")
    assert [f.status for f in again.files] == ["skipped", "skipped"]
    assert again.all_ingested
    tables = _digests(out1)
    tables.pop("ingest_report")  # says "skipped" now
    before = _digests(out2)
    before.pop("ingest_report")
    assert tables == before

    write_log(logs / "b.mcap", [TrialSpec("S02-test-000", subject="S02", n_frames=30)])
    third = _ingest([logs], out1, study="smoke")
    assert [f.status for f in third.files] == ["skipped", "ok"]
    tr = pd.read_parquet(out1 / "trials.parquet").set_index("trial_id")
    assert tr.loc["S02-test-000", "n_frames"] == 30
    assert len(_frames(out1)) == 90 + 30


def test_log_without_events_is_one_trial_named_by_file_or_sidecar(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    spec = TrialSpec("ignored", n_frames=30)
    write_log(logs / "S07-train-003.mcap", [spec], events=False, master_only=True)
    write_log(logs / "free.mcap", [TrialSpec("x", n_frames=20)], events=False, master_only=True)
    (logs / "free.mcap.toml").write_text(
        'trial_id = "S09-test-001"\nsubject = "S09"\nphase = "test"\ntarget = "plate"\n'
    )
    summary = _ingest([logs], tmp_path / "tables" / "mystudy")
    assert summary.all_ingested, summary.files
    tr = pd.read_parquet(tmp_path / "tables" / "mystudy" / "trials.parquet").set_index("trial_id")
    assert tr.loc["S07-train-003", "subject"] == "S07"
    assert tr.loc["S07-train-003", "phase"] == "train"
    assert tr.loc["S07-train-003", "trial_index"] == 3
    assert tr.loc["S09-test-001", "task"] == "plate"
    assert set(tr.study) == {"mystudy"}
    assert not tr.has_arm.any()
    assert tr.loc["S07-train-003", "t_start_ns"] == spec.t_ns[0]
    assert tr.loc["S07-train-003", "t_end_ns"] == spec.t_ns[-1]
    f = _frames(tmp_path / "tables" / "mystudy")
    assert f.q_0.isna().all()
    assert f.gripper_qw.isna().all()
    assert (f.logged_state == -1).all()


def test_cli_ingest_prints_summary_and_exit_code(tmp_path: Path, capsys) -> None:
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", _two_trials())
    out = tmp_path / "tables"
    assert main(["ingest", str(logs), "--out", str(out)]) == 0  # --quiet: no summary (issue 28)
    text = capsys.readouterr().out
    assert "ingest: 1 logs (ok 1), 2 trials, 210 frames" in text
    (logs / "junk.mcap").write_bytes(b"not a log at all")
    assert main(["ingest", str(logs / "*.mcap"), "--out", str(out), "--quiet"]) == 1
    assert "not a log" in capsys.readouterr().out
    assert main(["ingest", str(logs), "--out", str(out), "--topic-map", "nope", "--quiet"]) == 2
    (tmp_path / "a_file").write_text("")
    assert main(["ingest", str(logs), "--out", str(tmp_path / "a_file"), "--quiet"]) == 2
    assert "cannot create the table folder" in capsys.readouterr().err


def test_tables_are_grouped_by_study_and_subject(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    # file order a, b, c interleaves subjects; the tables group them, each in log order
    write_log(logs / "a.mcap", [TrialSpec("S02-test-000", subject="S02", n_frames=10)])
    write_log(
        logs / "b.mcap",
        [
            TrialSpec("S01-test-000", subject="S01", n_frames=11),
            TrialSpec("S02-test-001", subject="S02", n_frames=12, t0_ns=1_700_000_050_000_000_000),
        ],
    )
    write_log(logs / "c.mcap", [TrialSpec("S01-test-001", subject="S01", n_frames=13)])
    out = tmp_path / "tables"
    assert _ingest([logs], out).all_ingested
    order = ["S01-test-000", "S01-test-001", "S02-test-000", "S02-test-001"]
    assert pd.read_parquet(out / "trials.parquet").trial_id.tolist() == order
    frames = pq.ParquetFile(out / "frames.parquet")
    firsts = [
        frames.read_row_group(i, columns=["trial_id"]).column(0)[0].as_py()
        for i in range(frames.num_row_groups)
    ]
    assert firsts == order
    assert pd.read_parquet(out / "events.parquet").trial_id.drop_duplicates().tolist() == order


def _watch_streamed_frames(monkeypatch: pytest.MonkeyPatch) -> list[bool]:
    """Whether each ingest kept the frames it wrote while reading (appended as they end)."""
    import preshape.ingest.run as run_mod

    taken: list[bool] = []
    take = run_mod._StreamedFrames.take

    def spy(self, *args):
        got = take(self, *args)
        taken.append(got is not None)
        return got

    monkeypatch.setattr(run_mod._StreamedFrames, "take", spy)
    return taken


def _assemble_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """Ingests from now on drop the frames written while reading: the assembly writes them."""
    import preshape.ingest.run as run_mod

    monkeypatch.setattr(run_mod._StreamedFrames, "take", lambda self, *args: self.discard())


@pytest.mark.parametrize("interleaved", [False, True])
def test_frames_written_while_reading_equal_the_assembled_table(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, interleaved: bool
) -> None:
    """frames.parquet is written as the logs are taken in order and kept when that is the
    table's order; else (subjects interleaved across the files) it is dropped and the table
    assembled after the last log. Either way: the bytes of the assembly alone."""
    logs = tmp_path / "logs"
    subjects = ["S02", "S01", "S02"] if interleaved else ["S01", "S01", "S02"]
    for k, subject in enumerate(subjects):
        spec = TrialSpec(f"{subject}-test-{k:03d}", subject=subject, n_frames=20 + k)
        write_log(logs / f"{'abc'[k]}.mcap", [spec])
    taken = _watch_streamed_frames(monkeypatch)
    assert _ingest([logs], tmp_path / "streamed").all_ingested
    # again, the logs now cached, over what a killed run would have left
    streamed = tmp_path / "streamed"
    with contextlib.suppress(KeyboardInterrupt), output_dir(streamed, "ingest-tables"):
        (streamed / ".frames.killed.tmp").write_bytes(b"left by a killed ingest")
        record_temporary(streamed / ".frames.killed.tmp")  # as the run's frames file is
        raise KeyboardInterrupt
    assert _ingest([logs], tmp_path / "streamed").all_ingested
    assert taken == [not interleaved] * 2

    _assemble_only(monkeypatch)
    assert _ingest([logs], tmp_path / "assembled").all_ingested
    for name in ("frames", "trials", "events", "configurations"):
        a = (tmp_path / "streamed" / f"{name}.parquet").read_bytes()
        assert a == (tmp_path / "assembled" / f"{name}.parquet").read_bytes(), name
    left = [p.name for p in (tmp_path / "streamed").iterdir() if p.name.startswith(".frames")]
    assert left == []


def test_a_later_log_with_more_configurations_widens_the_frames_table(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The frames written while reading had two observation columns when a third log brings a
    third configuration: that file is dropped, and the table has three columns, null where
    a trial had no such configuration; the bytes of the assembly alone."""
    from preshape.model import GraspConfigurations

    logs = tmp_path / "logs"
    R = Rotation.random(3, random_state=11).as_matrix()
    p = np.array([[0.6, -0.4, 0.5], [0.5, -0.3, 0.3], [0.4, -0.2, 0.4]])
    three = GraspConfigurations.from_desired_frames(("knob", "plate", "cup"), R, p)
    write_log(logs / "a.mcap", [TrialSpec("S01-test-000", subject="S01", n_frames=20)])
    write_log(logs / "b.mcap", [TrialSpec("S01-test-001", subject="S01", n_frames=21)])
    write_log(
        logs / "c.mcap", [TrialSpec("S02-test-000", subject="S02", n_frames=22)],
        configurations=three,
    )  # fmt: skip
    taken = _watch_streamed_frames(monkeypatch)
    assert _ingest([logs], tmp_path / "streamed").all_ingested
    assert taken == [False]
    frames = _frames(tmp_path / "streamed")
    assert [c for c in frames.columns if c.startswith("obs_")] == ["obs_0", "obs_1", "obs_2"]
    assert frames.groupby("trial_id")["obs_2"].count().to_dict() == {
        "S01-test-000": 0, "S01-test-001": 0, "S02-test-000": 22,
    }  # fmt: skip

    _assemble_only(monkeypatch)
    assert _ingest([logs], tmp_path / "assembled").all_ingested
    for name in ("frames", "trials", "configurations"):
        a = (tmp_path / "streamed" / f"{name}.parquet").read_bytes()
        assert a == (tmp_path / "assembled" / f"{name}.parquet").read_bytes(), name


def test_a_trial_id_repeated_within_a_log_is_kept_once(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    write_log(
        logs / "a.mcap",
        [
            TrialSpec("S01-test-000", n_frames=10),
            TrialSpec("S01-test-000", n_frames=20, t0_ns=1_700_000_050_000_000_000),
        ],
    )
    summary = _ingest([logs], tmp_path / "out")
    (outcome,) = summary.files
    assert outcome.status == "partial"
    assert "repeats in the log" in outcome.error
    tr = pd.read_parquet(tmp_path / "out" / "trials.parquet")
    assert tr.n_frames.tolist() == [10]


def _arm_log(path: Path, q: np.ndarray, names_first: list[str], names_second: list[str]) -> None:
    """A master pose plus arm joints whose name order changes halfway (positions follow)."""
    from preshape.datasets.recording import LogWriter

    n = len(q)
    t = 1_700_000_000_000_000_000 + np.arange(n) * 2_222_222
    half = n // 2
    rng = np.random.default_rng(0)
    with LogWriter(path, "mcap") as w:
        w.write_pose_stamped(
            "/omni/pose",
            t,
            "omni_base",
            rng.normal(size=(n, 3)),
            Rotation.random(n, random_state=1).as_quat(),
        )
        for sl, names in ((slice(0, half), names_first), (slice(half, n), names_second)):
            order = [names_first.index(name) for name in names]
            w.write_joint_states("/wmra/joint_states", t[sl], names, q[sl][:, order])


def test_joints_picked_by_name_follow_the_names_not_the_positions(tmp_path: Path) -> None:
    names = [f"wmra_joint_{i}" for i in range(1, 8)]
    q = np.random.default_rng(5).uniform(0, 1, (40, 7))
    _arm_log(tmp_path / "logs" / "arm.mcap", q, names, names[::-1])
    text = (BUILTIN_DIR / "default.toml").read_text()
    builtin = 'names = ["wmra_joint1", "wmra_joint2", "wmra_joint3", "wmra_joint4", '
    builtin += '"wmra_joint5", "wmra_joint6", "wmra_joint7"]\n'
    assert builtin in text  # the default map picks the arm's joints by name (issue 29 class 8)
    by_name = text.replace(builtin, f"names = {names!r}\n".replace("'", '"'))
    (tmp_path / "by_name.toml").write_text(by_name)

    out = tmp_path / "named"
    summary = ingest_paths(
        [tmp_path / "logs"], out, load_topic_map(tmp_path / "by_name.toml"), progress=False
    )
    assert summary.all_ingested, summary.files
    f = _frames(out)
    np.testing.assert_array_equal(f[[f"q_{i}" for i in range(7)]].to_numpy(), q)

    # names the default map does not know are refused, not taken by position (issue 29 class 8)
    unknown = _ingest([tmp_path / "logs"], tmp_path / "positional")
    assert unknown.files[0].status == "failed"
    assert "'wmra_joint_1'" in unknown.files[0].error

    missing = by_name.replace('"wmra_joint_7"', '"gripper"')
    (tmp_path / "missing.toml").write_text(missing)
    bad = ingest_paths(
        [tmp_path / "logs"],
        tmp_path / "bad",
        load_topic_map(tmp_path / "missing.toml"),
        progress=False,
    )
    assert bad.files[0].status == "failed"
    assert "['gripper']" in bad.files[0].error


def _ingest_out(logs: Path, out: Path) -> Path:
    assert _ingest([logs], out).all_ingested
    return out
