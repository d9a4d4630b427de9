"""The replay engine: lockstep batches, fidelity, modes and the scaling it applies."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from preshape.model import matrix_to_quat, quat_to_matrix, rotation_increment, rotation_vector
from preshape.replay import Engine, EngineConfig, LoggedTrial, OpenLoopTrial, ReplayError
from preshape.replay.frame_math import (
    matvec3,
    quat_angle,
    rotation_increment_rows,
    rotation_to_quat,
)
from preshape.replay.wmra import WMRA
from preshape.tables import replay_frames_schema
from tests.replay import kit


@pytest.fixture(scope="module")
def conf():
    return kit.configurations()


@pytest.fixture(scope="module")
def engine(conf):
    return Engine(kit.hmm(conf), conf, EngineConfig())


def _open_trials() -> list[OpenLoopTrial]:
    axes = [[1.0, 0.2, -0.3], [-0.5, 1.0, 0.1], [0.2, -0.3, 1.0], [0.7, 0.7, 0.0]]
    return [
        kit.open_loop_trial(f"S01-test-{i:03d}", n, axes[i], clutch_every=40 * (i % 2))
        for i, n in enumerate([260, 180, 310, 1])
    ]


def test_frame_math_matches_model_and_numpy():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(50, 4))
    R1 = quat_to_matrix(q)
    R2 = quat_to_matrix(q + rng.normal(scale=0.2, size=q.shape))
    np.testing.assert_allclose(
        rotation_increment_rows(R1, R2), rotation_increment(R1, R2), atol=1e-15
    )
    M = rng.normal(size=(3, 3))
    v = rng.normal(size=(50, 3))
    np.testing.assert_allclose(matvec3(M, v), v @ M.T, atol=1e-14)
    angle = np.linalg.norm(rotation_vector(R1, R2), axis=1)
    np.testing.assert_allclose(
        quat_angle(matrix_to_quat(R2), matrix_to_quat(R1)), angle, atol=1e-12
    )
    unit = q / np.linalg.norm(q, axis=1)[:, None]
    assert np.all(quat_angle(unit, unit) == 0.0)
    # Shepperd's method, written with selections: the model's quaternions, all branches
    np.testing.assert_allclose(rotation_to_quat(R1), matrix_to_quat(R1), rtol=0, atol=2e-16)
    half_turns = quat_to_matrix(np.eye(4)[:3])  # x, y and z largest
    np.testing.assert_allclose(np.abs(rotation_to_quat(half_turns)), np.eye(4)[:3], atol=1e-15)
    assert np.all(rotation_to_quat(R1)[:, 3] >= 0.0)


def test_open_loop_lockstep_is_bit_identical_to_alone(engine):
    trials = _open_trials()
    alone = [engine.run_open_loop([t])[0] for t in trials]
    for order in ([0, 1, 2, 3], [3, 2, 1, 0], [2, 0, 3, 1]):
        batch = engine.run_open_loop([trials[i] for i in order])
        for res, i in zip(batch, order, strict=True):
            assert res.trial_id == trials[i].trial_id
            assert res.n_frames == trials[i].n_frames
            assert kit.frames_equal_bitwise(res.frames, alone[i].frames) == []
    # assistance really happened in these trials, so the test covers the scaled path
    assert any(r.frames["assist_active"].any() for r in alone)
    assert any(r.frames["clutch"].any() for r in alone)


def test_a_wide_batch_maps_the_master_stream_in_spans_without_seams(engine):
    """With many trials the open-loop master mapping runs in spans of frames; a trial's
    numbers must not show where a span ends."""
    trials = _open_trials()[:3]
    wide = [dataclasses.replace(trials[i % 3], trial_id=f"S03-test-{i:03d}") for i in range(48)]
    batch = engine.run_open_loop(wide)
    alone = [engine.run_open_loop([t])[0] for t in trials]
    for i in (0, 1, 2, 46, 47):
        assert kit.frames_equal_bitwise(batch[i].frames, alone[i % 3].frames) == []


def test_frames_have_every_replay_column(engine, conf):
    res = engine.run_open_loop(_open_trials()[:1])[0]
    assert set(replay_frames_schema(conf.n).names) - {"trial_id"} <= set(res.frames)
    T = res.n_frames
    assert res.frames["online_log_scores"].shape == (T, conf.n)
    assert res.frames["weights"].shape == (T, 7)
    assert all(len(v) == T for v in res.frames.values())
    np.testing.assert_array_equal(res.frames["t_s"], np.arange(T) / 450.0)
    assert res.duration_s == T / 450.0
    assert res.completed is None
    assert res.replay_mode == "fidelity"


def test_recorded_pose_is_the_pose_before_the_step(engine):
    """Frame t records q_t, its forward kinematics and the observation of that pose (eq. 1)."""
    res = engine.run_open_loop(_open_trials()[:1])[0]
    f = res.frames
    q = np.stack([f[f"q_{j}"] for j in range(7)], axis=1)
    np.testing.assert_array_equal(q[0], WMRA().ready_pose)
    T = WMRA().fk(q)
    quat = np.stack([f[f"gripper_q{c}"] for c in "xyzw"], axis=1)
    np.testing.assert_allclose(quat_to_matrix(quat), T[:, :3, :3], atol=1e-12)
    np.testing.assert_allclose(f["gripper_px"], T[:, 0, 3] / 1000.0, atol=1e-12)
    C = engine.configurations.alignment_vectors
    np.testing.assert_allclose(f["obs_1"], T[:, :3, 2] @ C[1], atol=1e-12)


def test_master_increment_follows_eq10_and_the_axis_map(engine):
    tr = _open_trials()[1]
    res = engine.run_open_loop([tr])[0]
    w = np.stack([res.frames[f"omega_i_{c}"] for c in "xyz"], axis=1)
    expect = rotation_increment(tr.master_R[:-1], tr.master_R[1:]) * 450.0
    # WMRA [x, y, z] = Omni [−z, −x, +y]
    expect = np.stack([-expect[:, 2], -expect[:, 0], expect[:, 1]], axis=1)
    expect[tr.clutch[1:]] = 0.0
    np.testing.assert_allclose(w[1:], expect, atol=1e-12)
    assert np.all(w[0] == 0.0)


def test_without_model_there_is_no_recognition_and_no_assistance(conf):
    eng = Engine(None, conf, EngineConfig())
    res = eng.run_open_loop(_open_trials()[:2])
    for r in res:
        assert np.all(r.frames["online_state"] == -1)
        assert np.all(r.frames["intention"] == -1)
        assert not r.frames["assist_active"].any()
        for c in "xyz":
            np.testing.assert_array_equal(r.frames[f"omega_new_{c}"], r.frames[f"omega_i_{c}"])


def test_unit_scaling_makes_assisted_equal_unassisted(conf):
    trials = _open_trials()[:3]
    unit = Engine(kit.hmm(conf), conf, EngineConfig(s_up=1.0, s_down=1.0))
    assisted = unit.run_open_loop(trials)
    off = unit.run_open_loop([dataclasses.replace(t, assist_available=False) for t in trials])
    assert any(r.frames["assist_active"].any() for r in assisted)
    for a, b in zip(assisted, off, strict=True):
        for j in range(7):
            np.testing.assert_allclose(a.frames[f"q_{j}"], b.frames[f"q_{j}"], rtol=0, atol=1e-12)


def test_assistance_speeds_up_turning_toward_the_desired_frame(conf, engine):
    """An input that turns the gripper toward 'knob' reaches it faster when assisted."""
    k = conf.index("knob")
    R_g0 = kit.ready_gripper_R()
    toward = rotation_vector(R_g0, conf.desired_rotations[k])  # base frame (WMRA)
    M = engine._M
    axis_master = M.T @ toward  # master-frame axis that maps onto it
    tr = kit.open_loop_trial("S01-compare-000", 400, axis_master, speed=0.25)
    # the user switches assistance on once the display shows the right intention
    tr = dataclasses.replace(tr, assist_enabled=np.arange(400) >= 150)
    assisted = engine.run_open_loop([tr])[0]
    plain = engine.run_open_loop([dataclasses.replace(tr, assist_available=False)])[0]
    f = assisted.frames
    on = f["assist_active"]
    assert on.sum() > 100
    assert np.all(f["intention"][on] == k)
    w_i = np.stack([f[f"omega_i_{c}"] for c in "xyz"], axis=1)[on]
    w_new = np.stack([f[f"omega_new_{c}"] for c in "xyz"], axis=1)[on]
    w_d = np.stack([f[f"omega_d_{c}"] for c in "xyz"], axis=1)[on]
    p1 = w_d / np.linalg.norm(w_d, axis=1, keepdims=True)
    along_i = np.sum(w_i * p1, axis=1)
    along_new = np.sum(w_new * p1, axis=1)
    assert np.all(along_i > 0)
    np.testing.assert_allclose(along_new, 3.0 * along_i, rtol=1e-9)  # eq. 12, s_up = 3
    across_new = np.linalg.norm(w_new - along_new[:, None] * p1, axis=1)
    across_i = np.linalg.norm(w_i - along_i[:, None] * p1, axis=1)
    np.testing.assert_allclose(across_new, 0.2 * across_i, rtol=1e-6, atol=1e-12)

    def error_to_knob(res):
        quat = np.stack([res.frames[f"gripper_q{c}"] for c in "xyzw"], axis=1)
        return np.linalg.norm(
            rotation_vector(quat_to_matrix(quat), conf.desired_rotations[k]), axis=1
        )

    e_a, e_p = error_to_knob(assisted), error_to_knob(plain)
    first_on = int(np.argmax(on))
    assert e_a[first_on + 30] < e_p[first_on + 30] - 0.01
    assert e_a.min() < e_p.min()


def test_closed_loop_lockstep_is_bit_identical_and_reaches_the_goal(engine, conf):
    trials = kit.closed_loop_trials(3, max_duration_s=2.2)
    targets = ["knob", "plate", "plate"]
    goals = np.stack([conf.desired_rotations[conf.index(t)] for t in targets])
    goals[2] = rotation_vector_goal_far(conf)  # unreachable in time: times out

    def run(idx):
        op = kit.ProportionalOperator(
            [trials[i] for i in idx], goals[idx], [targets[i] for i in idx]
        )
        return engine.run_closed_loop([trials[i] for i in idx], op)

    order = [2, 0, 1]
    batch = [None] * 3
    for i, res in zip(order, run(order), strict=True):
        batch[i] = res
    for i in range(3):
        alone = run([i])[0]
        assert kit.frames_equal_bitwise(batch[i].frames, alone.frames) == []
        assert batch[i].events == alone.events
    assert [r.completed for r in batch] == [True, True, False]
    assert batch[2].n_frames == round(2.2 * 450)
    assert all(r.replay_mode == "closed-loop" for r in batch)
    assert batch[0].events[0] == (0.0, "start", "knob")
    assert batch[0].events[-1][1] == "complete"
    # done on frame t: frames 0..t are recorded
    assert batch[0].events[-1][0] == pytest.approx((batch[0].n_frames - 1) / 450.0)
    assert batch[0].n_frames < batch[2].n_frames


def rotation_vector_goal_far(conf):
    from preshape.model import exp_map

    return exp_map(np.array([0.0, 0.0, 2.8])) @ conf.desired_rotations[0]


def test_fidelity_replay_of_a_closed_loop_run_reproduces_it_exactly(engine, conf):
    trials = kit.closed_loop_trials(2, max_duration_s=2.0)
    goals = conf.desired_rotations[[0, 1]]
    op = kit.ProportionalOperator(trials, goals, ["knob", "plate"])
    runs = engine.run_closed_loop(trials, op)
    replays = []
    for tr, run in zip(trials, runs, strict=True):
        f = run.frames
        quat = np.stack([f[f"master_q{c}"] for c in "xyzw"], axis=1)
        q = np.stack([f[f"q_{j}"] for j in range(7)], axis=1)
        replays.append(
            OpenLoopTrial(
                tr.trial_id,
                q[0],
                quat_to_matrix(quat),
                np.stack([f[f"master_p{c}"] for c in "xyz"], axis=1),
                f["clutch"],
                f["assist_enabled"],
                True,
                seed=tr.seed,
                master_quat=quat,
                logged=LoggedTrial(
                    q=q,
                    gripper_quat=np.stack([f[f"gripper_q{c}"] for c in "xyzw"], axis=1),
                    state=f["online_state"],
                    intention=f["intention"],
                    assist_active=f["assist_active"],
                ),
            )
        )
    results = engine.run_open_loop(replays, "fidelity")
    for run, res in zip(runs, results, strict=True):
        assert res.divergence == {
            "max_q_divergence_rad": 0.0,
            "max_gripper_divergence_rad": 0.0,
            "intention_agreement": 1.0,
        }
        same = set(kit.frames_equal_bitwise(res.frames, run.frames))
        assert same == set()
    # a changed parameter (counterfactual) diverges, and the divergence says so
    other = Engine(kit.hmm(conf), conf, EngineConfig(s_up=1.5))
    cf = other.run_open_loop(replays, "counterfactual")
    assert all(r.replay_mode == "counterfactual" for r in cf)
    assert max(r.divergence["max_q_divergence_rad"] for r in cf) > 1e-4


def test_bad_inputs_name_the_trial(engine):
    tr = _open_trials()[0]
    R = tr.master_R.copy()
    R[17, 0, 0] = np.nan
    with pytest.raises(ReplayError, match=r"S01-test-000.*master_R.*frame 17"):
        engine.run_open_loop([dataclasses.replace(tr, master_R=R)])
    with pytest.raises(ReplayError, match=r"S01-test-000.*clutch"):
        engine.run_open_loop([dataclasses.replace(tr, clutch=tr.clutch[:-1])])
    with pytest.raises(ReplayError, match="open loop"):
        engine.run_open_loop([tr], "closed-loop")


class _NaNFrom(kit.ProportionalOperator):
    """Sends a non-finite stylus pose for one row from frame ``at`` on."""

    def __init__(self, *args, row: int, at: int, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.row, self.at, self.frame = row, at, 0

    def __call__(self, view):
        self.frame += 1
        cmd = super().__call__(view)
        if self.frame >= self.at:
            cmd.stylus_R[self.row, 1, 2] = np.inf
            cmd.stylus_p_m[self.row, 0] = np.nan
        return cmd


def test_a_non_finite_operator_command_names_its_running_trial(engine, conf):
    """A NaN or inf stylus pose in a running trial is an error naming that trial only; in a
    trial that has ended (its row no longer read) it is not."""
    trials = kit.closed_loop_trials(3, max_duration_s=0.1)
    goals, targets = conf.desired_rotations[[0, 1, 0]], ["knob", "plate", "knob"]
    with pytest.raises(ReplayError, match=r"non-finite stylus pose.*\['S01-test-001'\]$"):
        engine.run_closed_loop(trials, _NaNFrom(trials, goals, targets, row=1, at=5))
    # trial 0 times out at frame 9 (0.02 s), before its row turns non-finite at frame 20
    trials[0] = dataclasses.replace(trials[0], max_duration_s=0.02)
    results = engine.run_closed_loop(trials, _NaNFrom(trials, goals, targets, row=0, at=20))
    assert [r.n_frames for r in results] == [9, 45, 45]
    assert all(r.status == "ok" for r in results)


def test_model_must_match_the_configurations(conf):
    from preshape.model import GaussianHMM

    three = GaussianHMM(
        np.full(3, 1 / 3), np.full((3, 3), 1 / 3), np.zeros((3, 3)), np.stack([np.eye(3)] * 3)
    )
    with pytest.raises(ReplayError, match="3 states"):
        Engine(three, conf)


def test_engine_config_validates_and_round_trips():
    cfg = EngineConfig(s_up=2.5, window=50)
    assert EngineConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ReplayError, match="rate_hz"):
        EngineConfig(rate_hz=0.0)
    with pytest.raises(ReplayError, match="unknown field"):
        EngineConfig.from_dict({"s_upp": 1.0})
    with pytest.raises(ReplayError, match="scaling_mode"):
        EngineConfig(scaling_mode="sideways")
    with pytest.raises(ReplayError, match="wmra_rate_clamp"):
        EngineConfig(wmra_rate_clamp="none")
    # impossible values, however they arrive (a sweep file, a run's JSON), name their range
    for bad, message in (
        ({"s_up": -1.0}, r"s_up: expected a factor in \(0, 100\], got -1.0"),
        ({"s_down": 0.0}, r"s_down: expected a factor in \(0, 100\]"),
        ({"s_up": 0.1, "s_down": 4.0}, "s_down 4.0 is above s_up 0.1"),
        ({"window": 10**9}, r"window: expected an integer in \[1, 1000000\]"),
        ({"rate_hz": 1e9}, "rate_hz: expected at most 10000 Hz"),
        ({"max_duration_s": 1e12}, r"max_duration_s: expected a duration in \(0, 3600\]"),
        ({"wmra_qdot_max": 1e6}, "wmra_qdot_max: expected a rate in"),
    ):
        with pytest.raises(ReplayError, match=message):
            EngineConfig.from_dict({**cfg.to_dict(), **bad})
    # a config written before the rate clamp was an option reads back with the default
    old = {k: v for k, v in cfg.to_dict().items() if k != "wmra_rate_clamp"}
    assert EngineConfig.from_dict(old).wmra_rate_clamp == "scale"


@pytest.mark.parametrize("compiled", [True, False])
def test_the_engine_builds_the_arm_its_config_names(conf, compiled):
    cfg = EngineConfig(wmra_table="2010", wmra_rate_clamp="per_joint")
    eng = Engine(kit.hmm(conf), conf, cfg, compiled=compiled)
    assert (eng.wmra.table, eng.wmra.rate_clamp) == ("2010", "per_joint")
    np.testing.assert_array_equal(eng.wmra.d_mm, WMRA("2010").d_mm)


@pytest.mark.parametrize("width", [3, 40])
def test_the_lockstep_record_keeps_each_trials_frames_and_only_those(width):
    """Trials of very different lengths (a time-out among quick ones): each reads back
    exactly the frames written for it, across stage boundaries, and the record holds about
    the frames the trials ran, not batch × the longest trial."""
    from preshape.replay.engine import _Layout, _Recorder

    layout = _Layout(2)
    layout.width = width  # a narrow or wide row; the recorder only needs the width
    lengths = np.array([5, 1000, 64, 65, 1])
    rec = _Recorder(len(lengths), layout)
    S = rec.stage_frames
    for t in range(int(lengths.max())):
        active = t < lengths
        f, i, b = rec.row(t, active)
        # every row is written, as a kernel writes its rows; ended rows hold garbage
        f[:] = np.where(active[:, None], t + 1000.0 * np.arange(len(lengths))[:, None], -1.0)
        i[:] = np.where(active[:, None], t, -1)
        b[:] = active[:, None]
    rec.finish()
    held = sum(c[0].shape[1] for chunks in rec.chunks for c in chunks)
    assert held <= int(sum(-(-n // S) * S for n in lengths))
    for k, n in enumerate(lengths):
        f, i, b = rec.trial(k, int(n))
        assert f.shape == (width, n)
        assert f.flags.c_contiguous
        assert (f == (np.arange(n) + 1000.0 * k)[None, :]).all()
        assert (i == np.arange(n)[None, :]).all()
        assert b.all()
    with pytest.raises(ReplayError, match="after frame"):
        _Recorder(2, layout).row(3, np.ones(2, dtype=bool))


class _Lockstep:
    """The simulated operators through the frame-by-frame protocol only (no fused loop)."""

    def __init__(self, op):
        self.op = op

    def reset(self, view):
        return self.op.reset(view)

    def __call__(self, view):
        return self.op(view)

    def events(self):
        return self.op.events()


def _simulated(conf, trials, targets, change=False):
    from preshape.datasets.operator.model import OperatorSettings, OperatorTrial, SimulatedOperators
    from preshape.datasets.operator.params import (
        draw_subject,
        draw_trial,
        subject_rng,
        trial_streams,
    )
    from preshape.replay.omni import MASTER_TO_WMRA

    rows = []
    for tr, target in zip(trials, targets, strict=True):
        sub = draw_subject(subject_rng(5, tr.trial_index % 2))
        st = trial_streams(5, tr.trial_index)
        params = draw_trial(st.params, sub, (0.4, 0.6))
        rows.append(
            OperatorTrial(target, 1 - target if change else -1, True, sub, params, st.events)
        )
    settings = OperatorSettings(450.0, np.radians(6.0), 0.5, 3.0, MASTER_TO_WMRA)
    return SimulatedOperators(rows, conf.desired_rotations, conf.names, settings)


def test_the_fused_closed_loop_is_the_lockstep_protocol_bit_for_bit(engine, conf, monkeypatch):
    """The simulated operator run inside the compiled frame loop (``run_in_kernel``, in
    chunks of 64 frames here) gives the bits of the same operators called frame by frame
    through the protocol, and a trial's bits do not depend on its batch."""
    from preshape.replay import engine as engine_module

    monkeypatch.setattr(engine_module, "_CHUNK_FRAMES", 64)
    trials = kit.closed_loop_trials(4, max_duration_s=3.0)
    targets = [0, 1, 1, 0]
    fused = engine.run_closed_loop(trials, _simulated(conf, trials, targets, change=True))
    lock = engine.run_closed_loop(trials, _Lockstep(_simulated(conf, trials, targets, True)))
    alone = engine.run_closed_loop(trials[2:3], _simulated(conf, trials[2:3], targets[2:3], True))
    assert any(r.frames["assist_enabled"].any() for r in fused)  # the key was used
    assert any(len(r.events) == 2 for r in fused)  # an onset and a change of goal
    for a, b in zip(fused, lock, strict=True):
        assert a.status == b.status == "ok"
        assert (a.n_frames, a.completed, a.events) == (b.n_frames, b.completed, b.events)
        assert a.n_frames > 64
        assert kit.frames_equal_bitwise(a.frames, b.frames) == []
    assert kit.frames_equal_bitwise(fused[2].frames, alone[0].frames) == []
    assert fused[2].events == alone[0].events
