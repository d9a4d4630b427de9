"""The master's orientation estimated from a slower, jittered stream with dropouts (issue 15)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from preshape.cli import main
from preshape.model import matrix_to_quat, quat_to_matrix
from preshape.replay.errors import ReplayError
from preshape.replay.figure import omega_i_speed
from preshape.replay.frame_math import quat_angle, rotation_increment_rows
from preshape.replay.master_estimate import (
    NoiseFit,
    _loglik_filterpy,
    _loglik_grid,
    default_estimator,
    development,
    estimate_orientation,
    estimate_trial,
    fit_noise,
)
from preshape.replay.resample import resample_slerp
from preshape.replay.tables_io import TableTrial
from tests.replay import kit

# the fixture ``study``: three logged closed-loop trials as tables, and their model
from tests.replay.test_cli import study  # noqa: F401

RATE = 450.0


def motion(t: np.ndarray) -> Rotation:
    """A smooth stylus motion whose axis keeps turning (peak speed about 2 rad/s)."""
    return (
        Rotation.from_euler("z", (0.8 * t + 0.6 * np.sin(1.3 * t))[:, None])
        * Rotation.from_euler("x", (0.5 * np.sin(2.0 * t))[:, None])
        * Rotation.from_euler("y", (0.3 * t)[:, None])
    )


def downsampled(seed: int, duration_s: float = 6.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 450 Hz truth and a ~100 Hz subsample of it with ±1.5 ms jitter and three dropouts.

    Returns (truth quaternions on the 450 Hz clock, sample times, sample quaternions).
    """
    rng = np.random.default_rng(seed)
    t450 = np.arange(int(duration_s * RATE) + 1) / RATE
    truth = motion(t450).as_quat()
    n = int(duration_s * 100) + 1
    wanted = np.arange(n) / 100.0 + rng.uniform(-1.5e-3, 1.5e-3, n)
    idx = np.unique(np.clip(np.round(wanted * RATE).astype(int), 0, t450.size - 1))
    keep = np.ones(idx.size, dtype=bool)
    for start in rng.integers(10, idx.size - 30, 3):
        keep[start : start + rng.integers(5, 15)] = False  # 50-150 ms without samples
    idx = idx[keep]
    return truth, t450[idx], truth[idx]


def omega_error(quat: np.ndarray, truth: np.ndarray) -> float:
    """RMS of |ω_i(estimate) − ω_i(truth)| (eq. 10 between control frames, rad/s)."""
    R, Rt = quat_to_matrix(quat), quat_to_matrix(truth)
    d = (rotation_increment_rows(R[:-1], R[1:]) - rotation_increment_rows(Rt[:-1], Rt[1:])) * RATE
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def test_the_development_of_a_constant_rate_turn_is_linear_past_a_half_turn() -> None:
    axis = np.array([2.0, -1.0, 2.0]) / 3.0
    t = np.cumsum(np.full(400, 0.01))
    R = quat_to_matrix(Rotation.from_rotvec(np.outer(3.0 * t, axis)).as_quat())  # 12 rad in all
    theta = development(R)
    np.testing.assert_allclose(theta, np.outer(3.0 * (t - t[0]), axis), atol=1e-10)


def test_the_smoother_beats_slerp_on_omega_for_a_jittered_stream_with_dropouts() -> None:
    truth, t_s, q_s = downsampled(seed=3)
    t450 = np.arange(truth.shape[0]) / RATE
    err = {
        name: omega_error(estimate_orientation(t_s, q_s, t450, name).quat, truth)
        for name in ("slerp", "rts")
    }
    # slerp's ω_i is the chord's constant rate, ~1e-2 rad/s off; the smoother's ~1e-4
    assert err["rts"] < 0.1 * err["slerp"]
    rts = estimate_orientation(t_s, q_s, t450, "rts")
    gap = (Rotation.from_quat(rts.quat) * Rotation.from_quat(truth).inv()).magnitude()
    slerp = estimate_orientation(t_s, q_s, t450, "slerp")
    gap_slerp = (Rotation.from_quat(slerp.quat) * Rotation.from_quat(truth).inv()).magnitude()
    assert gap.max() < gap_slerp.max()


def test_with_sensor_noise_the_smoother_still_beats_slerp_and_the_fit_finds_the_noise() -> None:
    truth, t_s, q_s = downsampled(seed=5)
    rng = np.random.default_rng(11)
    sigma = 1e-3
    noisy = Rotation.from_rotvec(rng.normal(0.0, sigma, (t_s.size, 3))) * Rotation.from_quat(q_s)
    q_n = noisy.as_quat()
    fit = fit_noise(t_s, quat_to_matrix(q_n))
    assert fit.r_rad == pytest.approx(sigma, rel=0.15)
    assert not fit.at_bound
    t450 = np.arange(truth.shape[0]) / RATE
    e_rts = omega_error(estimate_orientation(t_s, q_n, t450, "rts", noise=fit).quat, truth)
    e_slerp = omega_error(estimate_orientation(t_s, q_n, t450, "slerp").quat, truth)
    assert e_rts < 0.1 * e_slerp


def test_the_fit_grid_computes_filterpys_likelihood() -> None:
    _, t_s, q_s = downsampled(seed=2, duration_s=1.0)
    theta = development(quat_to_matrix(q_s)) + np.random.default_rng(0).normal(
        0, 1e-3, (t_s.size, 3)
    )
    for order in (2, 3):
        log_lambda = np.array([0.0, 4.5, 9.0])
        grid, r2 = _loglik_grid(t_s, theta, order, log_lambda)
        for i, x in enumerate(log_lambda):
            ll, r2_ref = _loglik_filterpy(t_s, theta, order, 10.0**x)
            assert grid[i] == pytest.approx(ll, rel=1e-9)
            assert r2[i] == pytest.approx(r2_ref, rel=1e-9)


def test_the_filter_is_causal_and_the_smoother_is_not() -> None:
    _, t_s, q_s = downsampled(seed=7, duration_s=2.0)
    t_dst = np.arange(int(2.0 * RATE) + 1) / RATE
    fit = fit_noise(t_s, quat_to_matrix(q_s))
    changed = q_s.copy()
    later = t_s > 1.0
    changed[later] = (
        Rotation.from_rotvec([0.0, 0.0, 0.2]) * Rotation.from_quat(q_s[later])
    ).as_quat()
    before = t_dst < t_s[later][0]
    for name, same in (("kalman", True), ("rts", False)):
        a = estimate_orientation(t_s, q_s, t_dst, name, noise=fit).quat[before]
        b = estimate_orientation(t_s, changed, t_dst, name, noise=fit).quat[before]
        assert np.array_equal(a, b) == same, name


def test_slerp_is_resample_slerp_bit_for_bit() -> None:
    _, t_s, q_s = downsampled(seed=1, duration_s=1.0)
    t_dst = np.arange(int(1.0 * RATE) + 1) / RATE
    est = estimate_orientation(t_s, q_s, t_dst, "slerp")
    assert np.array_equal(est.quat, resample_slerp(t_s, q_s, t_dst))
    assert est.noise is None


def test_the_smoothed_speed_has_no_steps_at_the_sample_boundaries() -> None:
    truth, t_s, q_s = downsampled(seed=4, duration_s=3.0)
    t450 = np.arange(truth.shape[0]) / RATE
    # within the recorded span (outside it both hold the end samples: no extrapolation)
    inside = np.flatnonzero((t450 > t_s[0]) & (t450 <= t_s[-1]))[1:]
    jumps = {}
    for name in ("slerp", "rts"):
        speed = omega_i_speed(t450, estimate_orientation(t_s, q_s, t450, name).quat)
        jumps[name] = float(np.abs(np.diff(speed[inside])).max())
    true_jump = float(np.abs(np.diff(omega_i_speed(t450, truth)[inside])).max())
    assert jumps["rts"] < 2.0 * true_jump < jumps["slerp"]


def test_the_noise_record_round_trips() -> None:
    _, t_s, q_s = downsampled(seed=6, duration_s=1.0)
    fit = fit_noise(t_s, quat_to_matrix(q_s), "constant-velocity")
    assert NoiseFit.from_dict(fit.to_dict()) == fit
    assert fit.to_dict()["q_unit"] == "rad^2/s^3"
    with pytest.raises(ReplayError, match="noise fit record"):
        NoiseFit.from_dict({"model": "constant-velocity"})


def test_default_estimator_follows_what_the_recording_needs() -> None:
    assert default_estimator({"has_arm": True}, 100.0, 450.0)[0] == "slerp"
    assert default_estimator({"has_arm": False}, 100.0, 450.0)[0] == "rts"
    assert default_estimator({"has_arm": False}, 450.0, 450.0)[0] == "slerp"
    est, why = default_estimator({"has_arm": False, "quality_flags": "gap:/omni/pose"}, 450, 450)
    assert (est, why) == ("rts", "the recording has gaps (gap:/omni/pose)")


def _table_trial(has_arm: bool, rate_hz: float, n: int = 60) -> TableTrial:
    tr = kit.open_loop_trial("s01-test-000", n, np.array([0.3, -1.0, 0.5]), speed=1.5)
    info = {"has_arm": has_arm, "phase": None, "quality_flags": ""}
    return TableTrial(tr, info, kit.configurations(), rate_hz)


def test_a_trial_with_a_logged_arm_is_left_bit_identical_by_default() -> None:
    tt = _table_trial(True, RATE)
    out, record = estimate_trial(tt, RATE)
    assert record == {"estimator": "slerp", "reason": "the log's own control frames (a logged arm)"}
    assert out.trial is tt.trial
    smoothed, record = estimate_trial(tt, RATE, "rts")
    assert record["estimator"] == "rts"
    assert record["reason"] == "requested"
    assert smoothed.trial.n_frames == tt.trial.n_frames
    assert not np.array_equal(smoothed.trial.master_R, tt.trial.master_R)


def test_a_recording_too_short_to_fit_is_slerped_unless_smoothing_is_asked_for() -> None:
    tt = _table_trial(False, 100.0, n=5)
    out, record = estimate_trial(tt, RATE)
    assert record == {"estimator": "slerp", "reason": "5 samples: too few for the Kalman estimate"}
    assert out.trial.n_frames == 19
    with pytest.raises(ReplayError, match="5 samples; the Kalman estimate needs 6"):
        estimate_trial(tt, RATE, "rts")


def test_a_master_only_trial_is_smoothed_onto_the_control_clock() -> None:
    tt = _table_trial(False, 100.0)
    out, record = estimate_trial(tt, RATE)
    assert record["estimator"] == "rts"
    assert "noise" in record
    assert out.rate_hz == RATE
    assert out.info["master_estimator"] == "rts"
    assert out.trial.n_frames == int(np.floor((tt.trial.n_frames - 1) / 100.0 * RATE + 1e-9)) + 1
    np.testing.assert_allclose(
        quat_to_matrix(out.trial.master_quat), out.trial.master_R, atol=1e-12
    )
    # at the samples' own instants the smoothed orientation stays near the samples
    at_samples = out.trial.master_R[:: int(RATE / 50)]  # control frame 9 m is sample 2 m
    src = tt.trial.master_R[::2][: at_samples.shape[0]]
    gap = quat_angle(matrix_to_quat(at_samples), matrix_to_quat(src))
    assert gap.max() < 1e-6


def test_bad_streams_are_named() -> None:
    t = np.arange(10) / 100.0
    q = np.tile([0.0, 0.0, 0.0, 1.0], (10, 1))
    with pytest.raises(ReplayError, match=r"/omni/pose: unknown master estimator 'spline'"):
        estimate_orientation(t, q, t, "spline", name="/omni/pose")
    with pytest.raises(ReplayError, match=r"/omni/pose: 4 samples; the Kalman estimate needs 6"):
        estimate_orientation(t[:4], q[:4], t, "rts", name="/omni/pose")
    with pytest.raises(ReplayError, match=r"/omni/pose: timestamps must be strictly increasing"):
        estimate_orientation(t[::-1], q, t, "kalman", name="/omni/pose")
    with pytest.raises(ReplayError, match=r"unknown motion model 'jerk'"):
        fit_noise(t, quat_to_matrix(q), "jerk")


def _replay(logged: dict, out, *extra: str) -> int:
    argv = ["replay", "--all", "--tables", str(logged["tables"]), "--model", str(logged["model"])]
    return main([*argv, "--out", str(out), *extra])


def test_logged_trials_replay_on_slerp_and_say_so(request, tmp_path, capsys) -> None:
    logged = request.getfixturevalue("study")
    assert _replay(logged, tmp_path / "auto") == 0
    assert "master estimator: slerp 3" in capsys.readouterr().out
    meta = json.loads((tmp_path / "auto" / "run.json").read_text())
    assert meta["replay_mode"] == "fidelity"
    assert meta["master_estimator"] == {"requested": "auto", "used": {"slerp": 3}, "trials": {}}
    assert _replay(logged, tmp_path / "slerp", "--master-estimator", "slerp") == 0
    a = (tmp_path / "auto" / "frames.parquet").read_bytes()
    assert a == (tmp_path / "slerp" / "frames.parquet").read_bytes()


def test_smoothing_a_logged_master_makes_the_replay_counterfactual(
    request, tmp_path, capsys
) -> None:
    logged = request.getfixturevalue("study")
    code = _replay(logged, tmp_path / "f", "--master-estimator", "rts", "--mode", "fidelity")
    assert code == 2
    assert "--master-estimator rts changes the logged master input" in capsys.readouterr().err
    assert _replay(logged, tmp_path / "rts", "--master-estimator", "rts") == 0
    assert "replay (counterfactual)" in capsys.readouterr().out
    meta = json.loads((tmp_path / "rts" / "run.json").read_text())
    assert meta["replay_mode"] == "counterfactual"
    assert meta["master_estimator"]["used"] == {"rts": 3}
    record = meta["master_estimator"]["trials"]["S01-train-000"]
    assert record["reason"] == "requested"
    assert record["noise"]["model"] in ("constant-velocity", "constant-acceleration")
