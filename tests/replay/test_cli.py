"""Tables → replay → run directory, and the ``preshape replay`` command."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from preshape.cli import main
from preshape.io import atomic_write_parquet, seal
from preshape.model import GraspConfigurations, matrix_to_quat, quat_to_matrix
from preshape.replay import Engine, EngineConfig, ReplayError, TrialResult
from preshape.replay.runs import write_run
from preshape.replay.tables_io import load_trials
from preshape.replay.wmra import WMRA
from preshape.tables import (
    CONFIGURATIONS,
    REPLAY_TRIALS,
    TRIALS,
    frames_schema,
    replay_frames_schema,
)
from tests.replay import kit

STUDY = "unit"


def _frames_rows(res: TrialResult, n_conf: int, *, has_arm: bool, joints=None) -> pa.Table:
    """The ingest-side frames table of a recorded (closed-loop) trial."""
    f = res.frames
    T = res.n_frames
    cols = {"trial_id": [res.trial_id] * T, "frame": f["frame"], "t_s": f["t_s"]}
    for c in ("px", "py", "pz", "qx", "qy", "qz", "qw"):
        values = f[f"master_{c}"]
        cols[f"master_{c}"] = pa.array(values, mask=np.full(T, joints is not None and c[0] == "q"))
    for i in range(6):
        cols[f"master_joint_{i}"] = (
            pa.array(np.zeros(T), mask=np.ones(T, bool)) if joints is None else joints[:, i]
        )
    cols["clutch"] = f["clutch"]
    cols["assist_enabled"] = f["assist_enabled"]
    arm = [f"q_{j}" for j in range(7)] + [
        f"gripper_{c}" for c in ("px", "py", "pz", "qx", "qy", "qz", "qw")
    ]
    for name in arm:
        cols[name] = pa.array(f[name], mask=np.full(T, not has_arm))
    for j in range(n_conf):
        cols[f"obs_{j}"] = f[f"obs_{j}"]
    cols["logged_state"] = f["online_state"] if has_arm else np.full(T, -1)
    cols["logged_intention"] = f["intention"] if has_arm else np.full(T, -1)
    cols["logged_assist_active"] = f["assist_active"]
    return pa.table(cols, schema=frames_schema(n_conf))


def _trial_row(res: TrialResult, phase: str, mode: str, target: str, has_arm: bool) -> dict:
    return {
        "trial_id": res.trial_id,
        "study": STUDY,
        "subject": res.trial_id.split("-")[0],
        "trial_index": int(res.trial_id.split("-")[-1]),
        "phase": phase,
        "mode": mode,
        "target": target,
        "change_to": None,
        "change_time_s": None,
        "task": target,
        "start_kind": "near",
        "t_start_ns": 1_000_000_000,
        "t_end_ns": 1_000_000_000 + int(res.duration_s * 1e9),
        "duration_s": res.duration_s,
        "completed": bool(res.completed),
        "n_frames": res.n_frames,
        "rate_hz": 450.0,
        "source": f"{res.trial_id}.mcap",
        "source_format": "mcap",
        "seed": res.seed,
        "has_arm": has_arm,
        "quality_flags": "",
    }


def _configuration_rows(trial_id: str, conf) -> list[dict]:
    q = matrix_to_quat(conf.desired_rotations)
    return [
        {
            "trial_id": trial_id,
            "index": j,
            "name": name,
            **dict(zip(("cx", "cy", "cz"), conf.alignment_vectors[j].tolist(), strict=True)),
            **dict(zip(("px", "py", "pz"), conf.desired_positions_m[j].tolist(), strict=True)),
            **dict(zip(("qx", "qy", "qz", "qw"), q[j].tolist(), strict=True)),
        }
        for j, name in enumerate(conf.names)
    ]


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A hand-built tables directory from three closed-loop runs of the engine, plus the model."""
    root = tmp_path_factory.mktemp("study")
    # the online system runs with the desired frames in their logged form (quaternions), as
    # a recorder must for its log to replay bit for bit
    conf = kit.configurations()
    conf = GraspConfigurations(
        conf.names,
        conf.alignment_vectors,
        quat_to_matrix(matrix_to_quat(conf.desired_rotations)),
        conf.desired_positions_m,
    )
    hmm = kit.hmm(conf)
    trials = kit.closed_loop_trials(3, max_duration_s=1.2)
    trials = [
        type(t)(tid, t.trial_index, t.seed, t.q0, avail, t.max_duration_s)
        for t, tid, avail in zip(
            trials,
            ["S01-train-000", "S01-compare-001", "S02-compare-002"],
            [False, True, True],
            strict=True,
        )
    ]
    recorded = Engine(hmm, conf).run_closed_loop(trials, kit.proportional_operator_factory(trials))
    meta = [
        ("train", "unassisted", "knob"),
        ("compare", "assisted", "plate"),
        ("compare", "assisted", "knob"),
    ]
    tables = root / "tables"
    frames = pa.concat_tables([_frames_rows(r, conf.n, has_arm=True) for r in recorded])
    atomic_write_parquet(tables / "frames.parquet", frames)
    atomic_write_parquet(
        tables / "trials.parquet",
        pa.Table.from_pylist(
            [_trial_row(r, *m, has_arm=True) for r, m in zip(recorded, meta, strict=True)],
            schema=TRIALS,
        ),
    )
    atomic_write_parquet(
        tables / "configurations.parquet",
        pa.Table.from_pylist(
            [row for r in recorded for row in _configuration_rows(r.trial_id, conf)],
            schema=CONFIGURATIONS,
        ),
    )
    seal(tables, "ingest-tables")  # a complete table folder, as ingest leaves it (issue 29)
    model = root / "hmm.json"
    hmm.save(model)
    return {"root": root, "tables": tables, "model": model, "recorded": recorded, "conf": conf}


def test_tables_round_trip_into_open_loop_trials(study):
    loaded = load_trials(study["tables"])
    assert [t.trial.trial_id for t in loaded] == [r.trial_id for r in study["recorded"]]
    for tt, rec in zip(loaded, study["recorded"], strict=True):
        f = rec.frames
        quat = np.stack([f[f"master_q{c}"] for c in "xyzw"], axis=1)
        assert tt.trial.master_quat.tobytes() == quat.tobytes()
        assert tt.trial.master_R.tobytes() == quat_to_matrix(quat).tobytes()
        np.testing.assert_array_equal(tt.trial.clutch, f["clutch"])
        np.testing.assert_array_equal(tt.trial.q0, [f[f"q_{j}"][0] for j in range(7)])
        assert tt.trial.assist_available == (tt.info["mode"] == "assisted")
        np.testing.assert_array_equal(tt.trial.logged.intention, f["intention"])
        assert tt.configurations.names == study["conf"].names
        np.testing.assert_allclose(
            tt.configurations.desired_rotations, study["conf"].desired_rotations, atol=1e-15
        )
        assert tt.rate_hz == 450.0
    assert [t.trial.trial_id for t in load_trials(study["tables"], phases=["train"])] == [
        "S01-train-000"
    ]


def test_unknown_trial_id_lists_near_matches(study):
    with pytest.raises(ReplayError, match=r"'S01-compare-01'.*did you mean S01-compare-001"):
        load_trials(study["tables"], ["S01-compare-01"])


def test_cli_unknown_trial_id_message(study, tmp_path, capsys):
    code = main(
        [
            "replay",
            "S02-compare-02",
            "--tables",
            str(study["tables"]),
            "--model",
            str(study["model"]),
            "--out",
            str(tmp_path / "one"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "S02-compare-02" in err
    assert "did you mean S02-compare-002" in err
    assert not (tmp_path / "one").exists()


def _replay_all(study, out, *extra):
    return main(
        [
            "replay",
            "--all",
            "--tables",
            str(study["tables"]),
            "--model",
            str(study["model"]),
            "--out",
            str(out),
            *extra,
        ]
    )


def test_replay_all_reproduces_the_recorded_runs(study, tmp_path, capsys):
    out = tmp_path / "data" / "replay" / STUDY / "main"
    assert _replay_all(study, out) == 0
    line = capsys.readouterr().out
    assert "3 trials (0 failed)" in line
    trials = pq.read_table(out / "trials.parquet")
    assert trials.schema.equals(REPLAY_TRIALS)
    rows = trials.to_pylist()
    assert [r["trial_id"] for r in rows] == [r.trial_id for r in study["recorded"]]
    for r in rows:
        assert r["replay_mode"] == "fidelity"
        assert r["status"] == "ok"
        assert r["max_q_divergence_rad"] == 0.0
        assert r["max_gripper_divergence_rad"] == 0.0
        assert r["intention_agreement"] == 1.0
    frames = pq.read_table(out / "frames.parquet")
    assert frames.schema.equals(replay_frames_schema(2))
    assert frames.num_rows == sum(r.n_frames for r in study["recorded"])
    rec = study["recorded"][1]
    sel = frames.filter(pa.compute.equal(frames["trial_id"], rec.trial_id))
    np.testing.assert_array_equal(sel["q_3"].to_numpy(), rec.frames["q_3"])
    np.testing.assert_array_equal(sel["intention"].to_numpy(), rec.frames["intention"])
    meta = json.loads((out / "run.json").read_text())
    assert meta["replay_mode"] == "fidelity"
    assert meta["model_sha256"] == kit.hmm(study["conf"]).sha256()
    assert meta["config"] == EngineConfig().to_dict()
    assert meta["executor"] == "sequential"
    assert meta["n_trials"] == 3
    assert not meta["tables"].startswith("/")
    # same inputs, another executor and chunking: the same bytes
    again = tmp_path / "again"
    assert (
        _replay_all(study, again, "--executor", "processes", "--workers", "2", "--chunk-size", "1")
        == 0
    )
    for name in ("trials.parquet", "frames.parquet"):
        assert (out / name).read_bytes() == (again / name).read_bytes()


def test_replay_all_reads_the_tables_a_part_at_a_time_and_writes_the_same_run(
    study, tmp_path, monkeypatch
):
    """A whole study is read ``_LOAD_TRIALS`` trials at a time (its memory is a part's, whatever
    its size): parts of one trial give the bytes of the one-part run, and each part is read
    only when the replay reaches it."""
    import preshape.replay.cli as replay_cli
    import preshape.replay.tables_io as tables_io

    whole = tmp_path / "whole"
    assert _replay_all(study, whole) == 0
    reads: list[list[str]] = []
    load = tables_io.load_planned

    def counted(tables, planned, **kwargs):
        reads.append([p.trial_id for p in planned])
        return load(tables, planned, **kwargs)

    monkeypatch.setattr(replay_cli, "_LOAD_TRIALS", 1)
    monkeypatch.setattr(tables_io, "load_planned", counted)
    parts = tmp_path / "parts"
    assert _replay_all(study, parts, "--chunk-size", "1") == 0
    assert reads == [[r.trial_id] for r in study["recorded"]]
    for name in ("trials.parquet", "frames.parquet"):
        assert (whole / name).read_bytes() == (parts / name).read_bytes()
    meta_whole = json.loads((whole / "run.json").read_text())
    meta_parts = json.loads((parts / "run.json").read_text())
    assert meta_parts["master_estimator"] == meta_whole["master_estimator"]
    assert meta_parts["master_estimator"]["used"] == {"slerp": 3}


def test_replay_one_trial_writes_figure_summary_and_mcap(study, tmp_path, capsys):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out = tmp_path / "reports" / "trials" / "S01-compare-001"
    mcap = tmp_path / "one.mcap"
    code = main(
        [
            "replay",
            "S01-compare-001",
            "--tables",
            str(study["tables"]),
            "--model",
            str(study["model"]),
            "--out",
            str(out),
            "--out-mcap",
            str(mcap),
        ]
    )
    text = capsys.readouterr().out
    assert code == 0
    assert "fidelity replay" in text
    assert "detection of plate" in text
    assert "max |Δq| 0 rad" in text
    png = out / "S01-compare-001.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "frames.parquet").exists()
    counts: dict[str, int] = {}
    joints = []
    with open(mcap, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/wmra/joint_states":
                joints.append(list(msg.position))
    n = study["recorded"][1].n_frames
    np.testing.assert_array_equal(np.array(joints)[:, 2], study["recorded"][1].frames["q_2"])
    assert counts["/wmra/joint_states"] == n
    assert counts["/intention"] == n
    assert counts["/wmra/gripper_pose"] == n
    assert 0 < counts["/tf"] < n


def test_overrides_make_the_replay_counterfactual(study, tmp_path, capsys):
    out = tmp_path / "cf"
    code = main(
        [
            "replay",
            "S01-compare-001",
            "--tables",
            str(study["tables"]),
            "--model",
            str(study["model"]),
            "--out",
            str(out),
            "--s-up",
            "1.5",
            "--transmat-diag",
            "0.8",
        ]
    )
    assert code == 0
    assert "counterfactual replay" in capsys.readouterr().out
    row = pq.read_table(out / "trials.parquet").to_pylist()[0]
    assert row["replay_mode"] == "counterfactual"
    assert row["max_q_divergence_rad"] > 0.0
    meta = json.loads((out / "run.json").read_text())
    assert meta["overrides"] == {"s_up": 1.5, "transmat_diag": 0.8}
    assert meta["config"]["s_up"] == 1.5
    assert meta["model_sha256"] != kit.hmm(study["conf"]).sha256()


def test_master_only_trial_is_driven_from_the_ready_pose(study, tmp_path, shared_data):
    """A log with device joints and no stylus orientation: replay derives it via the URDF."""
    from preshape.replay.omni import Omni

    rec = study["recorded"][0]
    T = rec.n_frames
    rng = np.random.default_rng(5)
    start = np.array([0.0, 0.3, 0.5, 3.0, -2.0, 3.0])
    joints = np.cumsum(rng.normal(0, 0.002, size=(T, 6)), axis=0) + start
    tables = tmp_path / "tables"
    atomic_write_parquet(
        tables / "frames.parquet", _frames_rows(rec, 2, has_arm=False, joints=joints)
    )
    row = _trial_row(rec, "test", "unassisted", "knob", has_arm=False)
    atomic_write_parquet(tables / "trials.parquet", pa.Table.from_pylist([row], schema=TRIALS))
    seal(tables, "ingest-tables")
    with pytest.raises(ReplayError, match="--scene"):
        load_trials(tables)
    (tt,) = load_trials(tables, configurations=study["conf"])
    assert tt.trial.master_quat is None
    np.testing.assert_array_equal(tt.trial.q0, WMRA().ready_pose)
    np.testing.assert_allclose(tt.trial.master_R, Omni().stylus_rotation(joints), atol=1e-15)
    assert tt.trial.logged.q is None
    res = Engine(kit.hmm(study["conf"]), study["conf"]).run_open_loop([tt.trial])[0]
    assert res.status == "ok"
    assert np.isnan(res.divergence["max_q_divergence_rad"])
    # the command takes the configurations from a scene (the tripod's are knob, plate too)
    out = tmp_path / "run"
    argv = ["replay", "--all", "--tables", str(tables), "--model", str(study["model"])]
    assert main([*argv, "--out", str(out), "--scene", "tripod"]) == 0
    row = pq.read_table(out / "trials.parquet").to_pylist()[0]
    assert row["status"] == "ok"
    assert row["max_q_divergence_rad"] is None
    assert json.loads((out / "run.json").read_text())["scene"] == "tripod"
    assert main([*argv, "--out", str(tmp_path / "none")]) == 2  # no configurations, no scene


def test_write_run_is_atomic(tmp_path, study):
    out = tmp_path / "run"
    good = study["recorded"][:1]
    write_run(out, good, n_configurations=2, meta={"replay_mode": "closed-loop"})
    before = (out / "frames.parquet").read_bytes()

    def broken():
        yield study["recorded"][0]
        raise RuntimeError("worker lost")

    with pytest.raises(RuntimeError, match="worker lost"):
        write_run(out, broken(), n_configurations=2, meta={})
    assert (out / "frames.parquet").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_phase_filter_and_argument_errors(study, tmp_path, capsys):
    out = tmp_path / "train-only"
    assert _replay_all(study, out, "--phase", "train") == 0
    assert [r["trial_id"] for r in pq.read_table(out / "trials.parquet").to_pylist()] == [
        "S01-train-000"
    ]
    capsys.readouterr()
    argv = ["replay", "--tables", str(study["tables"]), "--model", str(study["model"])]
    assert main([*argv, "--out", str(tmp_path / "x")]) == 2  # neither TRIAL_ID nor --all
    assert "either a TRIAL_ID or --all" in capsys.readouterr().err
    assert main([*argv, "--all", "--out", str(tmp_path / "y"), "--window", "0"]) == 2
    assert "window" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # issue 29 class 21: argparse's usage error
        main([*argv, "--all", "--out", str(tmp_path / "z"), "--chunk-size", "0"])
    assert exc.value.code == 2
    assert "argument --chunk-size: expected an integer ≥ 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "z").exists()
