"""Benchmark the master estimators on synthetic trials brought down to a real recording's rate.

The paper study's simulated operator gives 450 Hz stylus streams (the truth). Each is
subsampled to about 100 Hz (the Geomagic bag's rate) with ±1.5 ms jitter and three dropouts of
50–150 ms, then brought back onto the 450 Hz control clock by slerp (the baseline), the causal
Kalman filter and the RTS smoother (``replay.master_estimate``, noise fitted per trial). The
error is ω_i's (eq. 10 between consecutive control frames, what eqs. 11–13 scale) against the
truth's, RMS over every frame inside the recorded span, and the orientation's; once on clean
samples and once with 0.75 mrad of sensor noise per axis (the measurement noise fitted on the
Geomagic bag). Ratios are against slerp in the same run. Prints ``bench: name = value unit``.

What to expect. The simulated operator's stream has frame-to-frame tremor above the 50 Hz
Nyquist rate of a 100 Hz stream, which no estimator recovers, so on clean samples the smoother
gains less over slerp than on a smooth motion; with sensor noise slerp passes the noise into
ω_i and the smoother removes most of it. The causal filter must extrapolate through every
dropout and corrects at each sample (a jump in the orientation, a spike in ω_i): it is the
online option, never the default.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial.transform import Rotation

from preshape.datasets import load_study
from preshape.datasets.synth import prepare
from preshape.model import quat_to_matrix
from preshape.replay.executors import EngineFactory, run_trials
from preshape.replay.frame_math import quat_angle, rotation_increment_rows
from preshape.replay.master_estimate import ESTIMATORS, estimate_orientation, fit_noise

N_TRIALS = 12
RATE_HZ = 450.0
SAMPLE_HZ = 100.0
JITTER_S = 1.5e-3
DROPOUTS = 3
#: the measurement noise fitted on ../shared/data's Geomagic bag (run.json of its replay)
SENSOR_NOISE_RAD = 0.75e-3


def synthetic_masters() -> list[np.ndarray]:
    """The 450 Hz stylus quaternions of the first training trials of the paper study."""
    study = load_study("paper")
    prep = prepare(study)
    specs = [s for s in prep.specs if s.phase == "train"][:N_TRIALS]
    factory = EngineFactory.from_parts(None, prep.configurations, prep.engine_config)
    results = run_trials(
        factory, prep.closed_loop_trials(specs, study), operator_factory=prep.operators
    )
    return [np.stack([r.frames[f"master_q{c}"] for c in "xyzw"], axis=1) for r in results]


def subsample(n_frames: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of the 450 Hz frames a jittered ~100 Hz stream with dropouts would have."""
    duration = (n_frames - 1) / RATE_HZ
    n = int(duration * SAMPLE_HZ) + 1
    wanted = np.arange(n) / SAMPLE_HZ + rng.uniform(-JITTER_S, JITTER_S, n)
    idx = np.unique(np.clip(np.round(wanted * RATE_HZ).astype(int), 0, n_frames - 1))
    keep = np.ones(idx.size, dtype=bool)
    for start in rng.integers(5, max(idx.size - 20, 6), DROPOUTS):
        keep[start : start + rng.integers(5, 16)] = False
    return idx[keep]


def omega_i(quat: np.ndarray) -> np.ndarray:
    """ω_i per control frame from frame 1 on (eq. 10 / dt, master frame, rad/s)."""
    R = quat_to_matrix(quat)
    return rotation_increment_rows(R[:-1], R[1:]) * RATE_HZ


def run(masters: list[np.ndarray], noise_rad: float) -> tuple[dict[str, dict[str, float]], float]:
    """Per estimator: RMS ω_i error (rad/s), RMS orientation error (mrad); and fit+rts s/trial."""
    sq_w = dict.fromkeys(ESTIMATORS, 0.0)
    sq_a = dict.fromkeys(ESTIMATORS, 0.0)
    count = 0
    spent = 0.0
    for k, truth in enumerate(masters):
        rng = np.random.default_rng(1000 + k)
        idx = subsample(truth.shape[0], rng)
        t_dst = np.arange(truth.shape[0]) / RATE_HZ
        t_s = t_dst[idx]
        q_s = truth[idx]
        if noise_rad > 0.0:
            jitter = Rotation.from_rotvec(rng.normal(0.0, noise_rad, (idx.size, 3)))
            q_s = (jitter * Rotation.from_quat(q_s)).as_quat()
        inside = np.flatnonzero((t_dst > t_s[0]) & (t_dst <= t_s[-1]))  # frames with ω_i
        w_true = omega_i(truth)[inside - 1]
        t0 = time.perf_counter()
        fit = fit_noise(t_s, quat_to_matrix(q_s))
        estimates = {"rts": estimate_orientation(t_s, q_s, t_dst, "rts", noise=fit)}
        spent += time.perf_counter() - t0
        estimates["kalman"] = estimate_orientation(t_s, q_s, t_dst, "kalman", noise=fit)
        estimates["slerp"] = estimate_orientation(t_s, q_s, t_dst, "slerp")
        for name, est in estimates.items():
            d = omega_i(est.quat)[inside - 1] - w_true
            sq_w[name] += float(np.sum(d * d))
            gap = quat_angle(est.quat[inside], truth[inside])
            sq_a[name] += float(np.sum(gap * gap))
        count += inside.size
    out = {
        name: {
            "omega": float(np.sqrt(sq_w[name] / count)),
            "angle_mrad": 1e3 * float(np.sqrt(sq_a[name] / count)),
        }
        for name in ESTIMATORS
    }
    return out, spent / len(masters)


def main() -> None:
    masters = synthetic_masters()
    frames = sum(m.shape[0] for m in masters)
    print(
        f"bench: master_estimate_trials = {len(masters)} trials ({frames} frames at 450 Hz, "
        f"subsampled to ~{SAMPLE_HZ:g} Hz, ±{JITTER_S * 1e3:g} ms jitter, {DROPOUTS} dropouts "
        "of 50-150 ms each)"
    )
    for label, noise in (("clean", 0.0), ("noisy", SENSOR_NOISE_RAD)):
        errors, per_trial = run(masters, noise)
        base = errors["slerp"]
        note = "no sensor noise" if noise == 0.0 else f"{noise * 1e3:g} mrad sensor noise"
        for name in ESTIMATORS:
            e = errors[name]
            tag = (
                f"baseline, {note}"
                if name == "slerp"
                else f"{e['omega'] / base['omega']:.3g} x slerp"
            )
            print(f"bench: master_omega_rms_{name}_{label} = {e['omega']:.4g} rad/s ({tag})")
        for name in ESTIMATORS:
            e = errors[name]
            ratio = e["angle_mrad"] / base["angle_mrad"]
            print(
                f"bench: master_orientation_rms_{name}_{label} = {e['angle_mrad']:.4g} mrad "
                f"({ratio:.3g} x slerp)"
            )
        print(f"bench: master_rts_fit_and_smooth_{label} = {per_trial:.2f} s per trial")


if __name__ == "__main__":
    main()
