"""``preshape synth``: the smoke study simulated once, recorded in every format, read back by
independent readers (rosbags' AnyReader for all formats, mcap + mcap_ros2 for MCAP)."""

from __future__ import annotations

import ast
import collections
import json
import re
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

import preshape.datasets.operator.model as operator_model
from preshape.cli import main as preshape_main
from preshape.datasets import load_study
from preshape.datasets.errors import DatasetError
from preshape.datasets.operator.params import trial_streams
from preshape.datasets.startposes import sample_design_start_poses
from preshape.datasets.synth import (
    OperatorFactory,
    _without_frames,
    prepare,
    record,
    simulate,
    synthesize,
)
from preshape.io import MARKER, seal
from preshape.model import GaussianHMM
from preshape.replay.engine import Engine
from preshape.replay.types import ClosedLoopTrial, EngineConfig, OperatorView
from preshape.replay.wmra import WMRA
from tests.datasets.kit import tiny_study

PER_FRAME = ("/omni/pose", "/omni/buttons", "/assist/enabled", "/wmra/joint_states")
PER_FRAME += ("/wmra/gripper_pose", "/intention")


@pytest.fixture(scope="module")
def smoke_run():
    return simulate(load_study("smoke"))


@pytest.fixture(scope="module")
def sessions_run(tmp_path_factory: pytest.TempPathFactory):
    """Two sessions of a few short trials (training, test and assisted comparison): what the
    format round trips read back, a fifth of the smoke study's messages."""
    return simulate(load_study(tiny_study(tmp_path_factory.mktemp("sessions"), subjects=2)))


def _read_any(
    path: Path, topics: tuple[str, ...] | None = None, every: int = 97
) -> tuple[dict[str, list], dict[str, int]]:
    """Messages per topic via AnyReader; per-frame topics decoded at every ``every``-th message
    (the others counted, as None), the rest decoded in full."""
    decoded: dict[str, list] = collections.defaultdict(list)
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        declared = {c.topic: c.msgcount for c in reader.connections}
        cons = [c for c in reader.connections if topics is None or c.topic in topics]
        for con, _, raw in reader.messages(connections=cons):
            got = decoded[con.topic]
            sparse = con.topic in PER_FRAME or con.topic == "/tf"
            keep = not sparse or len(got) % every == 0
            got.append(reader.deserialize(raw, con.msgtype) if keep else None)
    return decoded, declared


def _trials_in(decoded: dict[str, list]) -> dict[str, list]:
    events: dict[str, list] = collections.defaultdict(list)
    for ev in decoded["/trial/event"]:
        events[ev.trial_id].append(ev)
    return events


def test_unassisted_smoke_trials_complete_within_the_time_out(smoke_run) -> None:
    study = smoke_run.study
    for s in smoke_run.specs:
        r = smoke_run.results[s.trial_id]
        assert r.status == "ok", r.error
        if s.mode == "unassisted":
            assert r.completed, s.trial_id
            assert r.duration_s < study.max_duration_s


@pytest.mark.parametrize("fmt", ["mcap", "bag", "ros2-sqlite", "ros2-mcap"])
def test_each_format_reads_back_through_rosbags_with_the_declared_counts(
    sessions_run, tmp_path: Path, fmt: str
) -> None:
    counts = record(sessions_run, tmp_path, fmt=fmt, layout="per-session")
    files = sorted(p for p in tmp_path.glob("S0*/*") if not p.name.startswith("."))
    assert [f.parent.name for f in files] == ["S01", "S02"]
    got: dict[str, int] = collections.Counter()
    trials: dict[str, list] = {}
    for f in files:
        decoded, declared = _read_any(f)
        for topic, msgs in decoded.items():
            assert declared[topic] == len(msgs), (f, topic)
            got[topic] += len(msgs)
        trials |= _trials_in(decoded)
        # custom messages decode from the definitions embedded in the log alone
        intent = [m for m in decoded["/intention"] if m is not None]
        assert len(intent) > 10
        assert {m.intention for m in intent} <= {-1, 0, 1}
        assert all(len(m.log_scores) == 2 for m in intent)
        scene = decoded["/scene/grasp_configurations"][0]
        assert list(scene.names) == ["knob", "plate"]
    assert dict(got) == counts
    frames = sum(r.n_frames for r in sessions_run.results.values())
    for topic in PER_FRAME:
        assert counts[topic] == frames
    assert counts["/scene/grasp_configurations"] == len(sessions_run.specs)
    # /tf at 30 Hz: one message per 15 control frames (450 Hz)
    assert counts["/tf"] == sum(-(-r.n_frames // 15) for r in sessions_run.results.values())
    assert set(trials) == {s.trial_id for s in sessions_run.specs}


def test_protocol_phases_modes_start_kinds_and_changes_are_in_the_logs(
    smoke_run, tmp_path: Path
) -> None:
    record(smoke_run, tmp_path, fmt="mcap", layout="per-trial")
    study = smoke_run.study
    seen = collections.Counter()
    for s in smoke_run.specs:
        decoded, _ = _read_any(tmp_path / s.subject / f"{s.trial_id}.mcap", ("/trial/event",))
        events = decoded["/trial/event"]
        start, end = events[0], events[-1]
        assert start.event == "start"
        assert end.event == ("complete" if smoke_run.results[s.trial_id].completed else "abort")
        assert (start.phase, start.mode, start.start_kind) == (s.phase, s.mode, s.start_kind)
        assert (start.target, start.change_to) == (s.target, s.change_to or "")
        changes = [e for e in events if e.event == "intention_change"]
        if s.change_to is None:
            assert not changes
        else:
            # asked once, for the other part, and finished there
            assert [e.target for e in changes] == [s.change_to]
            assert end.target == s.change_to
        seen[(s.phase, s.mode, s.start_kind, s.change_to is not None)] += 1
    n = study.n_subjects * 2  # two configurations
    assert seen[("train", "unassisted", "random", False)] == n * study.train_per_configuration
    assert seen[("test", "unassisted", "near", False)] == n * study.test_near
    assert seen[("test", "unassisted", "far", False)] == n * study.test_far
    for mode in study.compare_modes:
        assert seen[("compare", mode, "random", True)] == n * study.compare_changes
        assert seen[("compare", mode, "random", False)] == n * (
            study.compare_per_mode_configuration - study.compare_changes
        )


def test_toggles_follow_the_displayed_intention_and_only_in_assisted_trials(smoke_run) -> None:
    conf = smoke_run.configurations
    toggled = 0
    for s in smoke_run.specs:
        f = smoke_run.results[s.trial_id].frames
        key = f["assist_enabled"]
        if s.mode == "unassisted":
            assert not key.any()
            continue
        assert not key[0]  # the study's key starts off (§IV-B: the user activates it)
        goal = np.full(len(key), conf.index(s.target))
        for t_s, kind, target in smoke_run.results[s.trial_id].events:
            if kind == "intention_change":
                goal[round(t_s * smoke_run.study.control_hz) :] = conf.index(target)
        shown = f["intention"]
        for k in np.flatnonzero(key[:-1] & ~key[1:]) + 1:
            # off only after the system showed a wrong, decided intention (a reaction, not a
            # guess: it was shown for at least a perception delay before)
            window = slice(max(0, k - 450), k - 45)
            assert ((shown[window] >= 0) & (shown[window] != goal[window])).any(), s.trial_id
            toggled += 1
        for k in np.flatnonzero(~key[:-1] & key[1:]) + 1:
            window = slice(max(0, k - 450), k - 45)
            assert (shown[window] == goal[window]).any(), s.trial_id
            toggled += 1
    assert toggled >= 1


def test_the_observations_kept_for_the_fit_hold_only_themselves(smoke_run) -> None:
    """A training trial's log is written as its batch ends and only its observations are kept
    for the HMM fit: copies, not views that would keep every column of the trial alive (at 80
    subjects that was 1.4 GB held until the fit)."""
    spec = next(s for s in smoke_run.specs if s.phase == "train")
    full = smoke_run.results[spec.trial_id]
    block = full.frames["obs_0"].base
    assert block is not None
    assert block is full.frames["q_0"].base  # rows of one record block
    kept = _without_frames(full, keep_obs=True).frames
    assert sorted(kept) == sorted(k for k in full.frames if k.startswith("obs_"))
    for name, column in kept.items():
        assert column.base is None, name  # owns its memory
        assert column.nbytes == full.n_frames * column.itemsize, name
        np.testing.assert_array_equal(column, full.frames[name])
    assert _without_frames(full, keep_obs=False).frames == {}


def test_the_hmm_is_fitted_on_the_training_trials_and_recorded(smoke_run, tmp_path: Path) -> None:
    conf = smoke_run.configurations
    train = [s for s in smoke_run.specs if s.phase == "train"]
    X = {0: [], 1: []}
    for s in train:
        f = smoke_run.results[s.trial_id].frames
        X[conf.index(s.target)].append(np.stack([f["obs_0"], f["obs_1"]], axis=1))
    for j in (0, 1):
        pooled = np.concatenate(X[j])
        # eq. 7
        np.testing.assert_allclose(smoke_run.hmm.means_[j], pooled.mean(axis=0), rtol=1e-12)
        cov = np.cov(pooled.T, bias=True) + 1e-6 * np.eye(2)  # eq. 8 with 1/τ, plus the ridge
        np.testing.assert_allclose(smoke_run.hmm.covars_[j], cov, rtol=1e-9)
    np.testing.assert_allclose(smoke_run.hmm.transmat_, [[0.9, 0.1], [0.1, 0.9]])  # eq. 6
    record(smoke_run, tmp_path, fmt="mcap", layout="per-trial")
    test = next(s for s in smoke_run.specs if s.phase == "test")
    with open(tmp_path / test.subject / f"{test.trial_id}.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        (att,) = list(reader.iter_attachments())
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert att.name == "hmm.json"
    assert GaussianHMM.from_json(att.data.decode()).sha256() == smoke_run.hmm.sha256()
    assert set(meta) == {"study", f"trial:{test.trial_id}"}
    assert json.loads(meta["study"]["json"])["name"] == "smoke"
    assert meta[f"trial:{test.trial_id}"]["phase"] == "test"
    # training trials ran without a model: none is attached to their logs
    tr = train[0]
    with open(tmp_path / tr.subject / f"{tr.trial_id}.mcap", "rb") as fh:
        assert list(make_reader(fh).iter_attachments()) == []


def test_mcap_messages_decode_through_mcap_ros2_in_log_time_order(
    sessions_run, tmp_path: Path
) -> None:
    record(sessions_run, tmp_path, fmt="mcap", layout="per-session")
    with open(tmp_path / "S01" / "S01.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        times = [m.log_time for _, _, m in reader.iter_messages(log_time_order=False)]
        kinds = [d.event for _, _, _, d in reader.iter_decoded_messages(topics=["/trial/event"])]
        poses = reader.iter_decoded_messages(topics=["/wmra/gripper_pose"])
        for _ in range(50):
            q = next(poses)[3].pose.orientation
            assert abs(q.x**2 + q.y**2 + q.z**2 + q.w**2 - 1.0) < 1e-9
    assert times == sorted(times)
    assert kinds.count("start") == sum(s.subject == "S01" for s in sessions_run.specs)
    assert kinds.count("start") == kinds.count("complete") + kinds.count("abort")


def test_same_seed_gives_the_same_files_and_another_seed_does_not(tmp_path: Path) -> None:
    study = load_study(tiny_study(tmp_path))
    # sequential, the logs written by a worker process as the batches end (write-behind)
    run_a, a = synthesize(study, tmp_path / "a", progress_bar=False, workers=2)
    # every trial alone, in two worker processes that write the logs of the trials they ran:
    # the executor, the worker count, the lockstep batches and the writing process change nothing
    _, b = synthesize(
        study, tmp_path / "b", progress_bar=False, chunk_size=1, executor="processes", workers=2
    )
    _, c = synthesize(study.with_seed(8), tmp_path / "c", progress_bar=False)

    def content(root: Path) -> dict[str, bytes]:
        return {
            p.relative_to(root).as_posix(): p.read_bytes()
            for p in sorted(root.rglob("*"))
            if p.is_file()
        }

    ca, cb, cc = content(tmp_path / "a"), content(tmp_path / "b"), content(tmp_path / "c")
    assert ca == cb  # bit-identical, though b ran every trial alone in another process
    assert (a.frames, a.messages) == (b.frames, b.messages)
    assert set(ca) == set(cc)
    logs = [k for k in ca if k.endswith(".mcap")]
    assert logs
    assert all(ca[k] != cc[k] for k in logs)
    assert a.trials == c.trials
    # the per-trial logs were written as their batches ended (in another process) and the run
    # kept no frames (its memory is a batch's, whatever the study's size), yet they are, byte
    # for byte, the logs record() writes here from the whole run held in memory
    assert all(r.frames == {} for r in run_a.results.values())
    whole = simulate(study)
    recorded = tmp_path / "recorded"
    recorded.mkdir()
    record(whole, recorded, fmt="mcap", layout="per-trial")
    assert content(recorded) == {k: ca[k] for k in logs}
    assert run_a.files == whole.files


def test_cli_writes_atomically_with_sidecars_and_a_summary(tmp_path: Path, capsys) -> None:
    path = tiny_study(tmp_path)
    out = tmp_path / "raw"
    out.mkdir()
    (out / "old.txt").write_text("previous run")
    seal(out, "synth-study")  # a previous synth output (its manifest lists it): may be replaced
    code = preshape_main(
        [
            "synth",
            "--study",
            str(path),
            "--out",
            str(out),
            "--format",
            "bag",
            "--layout",
            "per-session",
            "--seed",
            "11",
            "--no-progress",
        ]
    )
    assert code == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert re.match(r"synth: 6 trials \(\d completed, 0 failed\), \d+ frames, \d+ messages", line)
    assert not (out / "old.txt").exists()  # the directory was replaced as a whole
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "S01", "hmm.json", "study.json"]
    assert [p.name for p in (out / "S01").iterdir()] == ["S01.bag"]
    meta = json.loads((out / "study.json").read_text())
    assert meta["study"]["seed"] == 11
    assert len(meta["trials"]) == 6
    assert all(t["file"] == "S01/S01.bag" for t in meta["trials"])
    GaussianHMM.from_json((out / "hmm.json").read_text())
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".raw")]


def test_a_failure_leaves_the_previous_output_untouched(
    sessions_run, tmp_path: Path, monkeypatch
) -> None:
    import preshape.datasets.synth as synth_mod

    out = tmp_path / "raw"
    out.mkdir()
    (out / "old.txt").write_text("previous run")
    seal(out, "synth-study")  # a previous synth output

    def broken(*args, **kwargs):
        raise DatasetError("disk full (simulated)")

    # per-trial logs are written while the study runs; a session's at the end
    monkeypatch.setattr(synth_mod._TrialLogs, "write", broken)
    for layout in ("per-trial", "per-session"):
        with pytest.raises(DatasetError, match="disk full"):
            synthesize(sessions_run.study, out, layout=layout, progress_bar=False)
        assert sorted(p.name for p in out.iterdir()) == [MARKER, "old.txt"]
        assert not [p for p in tmp_path.iterdir() if p.name.startswith(".raw")]


@pytest.mark.parametrize(
    ("options", "named"),
    [
        # issue 29 class 21: one argparse rule (preshape.cli), a usage error like any other
        (["--chunk-size", "-1"], "--chunk-size: expected an integer ≥ 1, got -1"),
        (["--chunk-size", "0"], "--chunk-size: expected an integer ≥ 1, got 0"),
        (
            ["--executor", "processes", "--workers", "0"],
            "--workers: expected an integer ≥ 1, got 0",
        ),
    ],
)
def test_bad_executor_options_are_a_clear_error_and_write_nothing(
    tmp_path: Path, capsys, options: list[str], named: str
) -> None:
    out = tmp_path / "raw"
    argv = ["synth", "--study", str(tiny_study(tmp_path)), "--out", str(out), "--no-progress"]
    with pytest.raises(SystemExit) as exc:
        preshape_main([*argv, *options])
    assert exc.value.code == 2
    assert f"preshape synth: error: argument {named}" in capsys.readouterr().err
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == [p.name for p in tmp_path.glob("tiny*.toml")]


class _WatchedView:
    """Gives the operator only the OperatorView's fields and records which it reads."""

    FIELDS = ("t_s", "gripper_R", "gripper_p_m", "intention", "assist_active", "active")

    def __init__(self, view: OperatorView, seen: set[str]) -> None:
        self._view = view
        self._seen = seen

    def __getattr__(self, name: str):
        self._seen.add(name)
        if name not in self.FIELDS:
            raise AttributeError(f"the operator asked for {name!r}, which a user cannot see")
        return getattr(self._view, name)


class _Watched:
    def __init__(self, inner, seen: set[str]) -> None:
        self.inner, self.seen = inner, seen

    def reset(self, view):
        return self.inner.reset(_WatchedView(view, self.seen))

    def __call__(self, view):
        return self.inner(_WatchedView(view, self.seen))

    def events(self):
        return self.inner.events()


def test_the_operator_only_consumes_what_a_user_sees_even_with_absurd_scaling(
    smoke_run,
) -> None:
    study, conf = smoke_run.study, smoke_run.configurations
    specs = [s for s in smoke_run.specs if s.mode == "assisted"][:4]
    factory = OperatorFactory(
        seed=study.seed,
        rows={
            s.trial_id: (
                s.trial_index,
                conf.index(s.target),
                -1 if s.change_to is None else conf.index(s.change_to),
                True,
                s.subject_index,
            )
            for s in specs
        },
        subjects=smoke_run.subjects,
        change_fraction=study.change_fraction_removed,
        desired_rotations=conf.desired_rotations,
        names=conf.names,
        settings=smoke_run.settings,
    )
    trials = []
    for s in specs:
        f = smoke_run.results[s.trial_id].frames
        q0 = np.array([f[f"q_{j}"][0] for j in range(7)])
        trials.append(ClosedLoopTrial(s.trial_id, s.trial_index, study.seed, q0, True, 4.0))
    seen: set[str] = set()
    cfg = EngineConfig(rate_hz=study.control_hz, s_up=100.0, s_down=0.01, max_duration_s=4.0)
    results = Engine(smoke_run.hmm, conf, cfg).run_closed_loop(
        trials, _Watched(factory(trials), seen)
    )
    assert all(r.status == "ok" for r in results)
    assert seen <= set(_WatchedView.FIELDS)
    assert {"gripper_R", "intention", "t_s"} <= seen
    # no identifier of the operator's code names the engine or its scaling parameters
    tree = ast.parse(Path(operator_model.__file__).read_text(encoding="utf-8"))
    names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
    names |= {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
    names |= {a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
    assert not names & {"s_up", "s_down", "scaling_mode", "EngineConfig", "Engine", "config"}


def test_comparison_trials_come_in_pairs_sharing_start_pose_and_streams(smoke_run) -> None:
    compare = [s for s in smoke_run.specs if s.phase == "compare"]
    pairs: dict[str, list] = collections.defaultdict(list)
    for s in compare:
        assert s.pair_id is not None
        pairs[s.pair_id].append(s)
    study = smoke_run.study
    assert len(pairs) == study.n_subjects * 2 * study.compare_per_mode_configuration
    prep = prepare(study)
    for members in pairs.values():
        u, a = sorted(members, key=lambda s: s.mode != "unassisted")
        assert (u.mode, a.mode) == ("unassisted", "assisted")
        assert (u.subject, u.target, u.change_to) == (a.subject, a.target, a.change_to)
        assert u.trial_index != a.trial_index
        assert a.streams == u.streams == u.trial_index
        np.testing.assert_array_equal(prep.q0[u.trial_id], prep.q0[a.trial_id])
        assert prep.start_error_deg[u.trial_id] == prep.start_error_deg[a.trial_id]
        ou, oa = prep.operators.rows[u.trial_id], prep.operators.rows[a.trial_id]
        assert ou[0] == oa[0]
        assert ou[3] is False
        assert oa[3] is True
        # the same operator: same trial variation, same event stream
        ops = prep.operators(prep.closed_loop_trials([u, a], study))
        same = [ops.values(n) for n in ("start_rt", "change_frac", "peak", "mapping")]
        for v in (*same, ops.constants.tremor, ops.constants.drift, ops.state.rng):
            np.testing.assert_array_equal(v[0], v[1])
        # the unassisted run and its twin start alike (same frame 0 of the arm)
        for k in range(7):
            ru, ra = smoke_run.results[u.trial_id], smoke_run.results[a.trial_id]
            assert ru.frames[f"q_{k}"][0] == ra.frames[f"q_{k}"][0]
    # unpaired trials (train, test) use their own streams
    assert all(s.streams == s.trial_index for s in smoke_run.specs if s.phase != "compare")


def test_the_same_start_stream_gives_the_same_random_start_whichever_the_target() -> None:
    study = load_study("paper")
    conf = study.grasp_configurations()
    n = 24
    out = [
        sample_design_start_poses(
            WMRA(table="2014"),
            conf.desired_rotations,
            conf.desired_positions_m,
            [target] * n,
            [study.range_deg("random")] * n,
            [study.other_range_deg("random")] * n,
            study.home_spread_deg,
            [trial_streams(3, i).start for i in range(n)],
            min_manipulability=study.min_manipulability,
            min_joint_margin_deg=study.min_joint_margin_deg,
        )
        for target in (0, 1)
    ]
    (q_a, e_a, o_a), (q_b, e_b, o_b) = out
    np.testing.assert_array_equal(q_a, q_b)  # the pose does not know the target
    np.testing.assert_array_equal(e_a, o_b)  # ... only the names of its two errors swap
    np.testing.assert_array_equal(o_a, e_b)
    lo, hi = np.radians(study.random_deg)
    assert np.all((e_a >= lo) & (e_a <= hi) & (o_a >= lo) & (o_a <= hi))


@pytest.mark.parametrize("kind", ["near", "far"])
def test_start_errors_are_distributed_alike_whichever_configuration_is_the_target(kind) -> None:
    from scipy import stats

    study = load_study("paper")
    conf = study.grasp_configurations()
    n = 120
    errors = []
    for target in (0, 1):
        _, e, o = sample_design_start_poses(
            WMRA(table="2014"),
            conf.desired_rotations,
            conf.desired_positions_m,
            [target] * n,
            [study.range_deg(kind)] * n,
            [study.other_range_deg(kind)] * n,
            study.home_spread_deg,
            [trial_streams(100 + target, i).start for i in range(n)],
            min_manipulability=study.min_manipulability,
            min_joint_margin_deg=study.min_joint_margin_deg,
        )
        lo, hi = np.radians(study.range_deg(kind))
        assert np.all((e >= lo) & (e <= hi))
        lo, hi = np.radians(study.other_range_deg(kind))
        assert np.all((o >= lo) & (o <= hi))
        errors.append((e, o))
    for j in (0, 1):  # error to the target, and to the other configuration
        assert stats.ks_2samp(errors[0][j], errors[1][j]).pvalue > 0.01
