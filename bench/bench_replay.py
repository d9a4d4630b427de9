"""Benchmark of the replay engine: frame-steps per second, one trial and 320 in lockstep.

A frame-step is one control frame of one trial: eq. 1 observation, online HMM step, windowed
intention, ω_d and the scaling (eqs. 10–13) when assisted, one WMRA resolved-rate step, and
the per-frame record. Measured in this process (one core):

- ``single``: one 10 s trial (4,500 frames) through ``Engine.run_open_loop``;
- ``batched``: 320 trials of 2 s in lockstep through one ``Engine.run_open_loop`` call;
- both run the engine's default frame loop, the compiled kernel (``replay.kernel``); the
  ``numpy`` lines run the same trials through the numpy reference path (``compiled=False``)
  once, to show what the kernel buys; ``kernel_compile`` is the first call's time in this
  process (numba's on-disk cache makes it small after the first run on a machine);
Rates are frame-steps per CPU second of this process (``time.process_time``), which a shared
machine disturbs much less than wall time; wall-time rates are printed too.

- ``baseline``: the loop a researcher would write first, per frame and per trial: Python DH
  forward kinematics with 4×4 products, the Jacobian from the link frames, the weighted
  least-norm / damped inverse with ``numpy.linalg.solve``, a per-frame Gaussian log-density
  and Viterbi step, the 100-frame window with a deque, the triad and eqs. 11–13. Its joint
  trajectory is checked against the engine's (same law), so the comparison is like for like.

- ``frame_part_*``: where a compiled frame-step's time goes, each part of the kernel
  (``replay.kernel``: kinematics and Jacobian, the damped weighted solve, the online decoder,
  the master twist, the two quaternions, the copy of the record rows into the trial's
  columns) timed alone in a compiled loop over 320 trials' states, beside the whole kernel on
  the same frames with a warm record (``frame_kernel_warm``); ``frame_rest`` is the
  difference (the frame's glue: eq. 1, eqs. 10–13, the record writes, the call of the frame).
  ``frame_engine_overhead`` is what ``run_open_loop`` adds per frame-step (stream layout,
  fresh record pages, the results).

Goals (issues 3 and 14): batched ≥ 1,000,000 frame-steps/s per core, single ≥ 50× real time
(450 Hz), batched ≥ 300× the baseline.
"""

from __future__ import annotations

import os

# one core: the goal is per core, and BLAS threads would blur the CPU-time measurement
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import collections  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402

from preshape.model import GaussianHMM, GraspConfigurations, exp_map  # noqa: E402
from preshape.replay import Engine, EngineConfig, OpenLoopTrial  # noqa: E402
from preshape.replay.omni import MASTER_TO_WMRA  # noqa: E402
from preshape.replay.wmra import WMRA  # noqa: E402

RATE_HZ = 450.0
SINGLE_FRAMES = 4_500
BATCH = 320
BATCH_FRAMES = 900
BASELINE_FRAMES = 600


def setup() -> tuple[Engine, GraspConfigurations, GaussianHMM]:
    """Two configurations either side of the ready pose and an HMM centred on them."""
    wmra = WMRA()
    R0 = wmra.fk(wmra.ready_pose)[:3, :3]
    R = np.stack(
        [exp_map(np.array([0.657, -0.32, 0.169])) @ R0, exp_map(np.array([-0.1, 0.2, -0.75])) @ R0]
    )
    conf = GraspConfigurations.from_desired_frames(["knob", "plate"], R, np.zeros((2, 3)))
    means = R[:, :, 2] @ conf.alignment_vectors.T
    hmm = GaussianHMM(
        [0.5, 0.5],
        [[0.9, 0.1], [0.1, 0.9]],
        means,
        np.stack([np.eye(2) * 0.05] * 2),
        names=conf.names,
    )
    return Engine(hmm, conf, EngineConfig(rate_hz=RATE_HZ)), conf, hmm


def make_trial(i: int, n_frames: int) -> OpenLoopTrial:
    """A stylus wandering smoothly (a few sines per axis), clutch pressed now and then."""
    rng = np.random.default_rng(i)
    t = np.arange(n_frames) / RATE_HZ
    amp, freq, phase = (
        rng.uniform(0.1, 0.4, (3, 3)),
        rng.uniform(0.1, 0.6, (3, 3)),
        rng.uniform(0, 2 * np.pi, (3, 3)),
    )
    rotvec = sum(amp[k] * np.sin(2 * np.pi * freq[k] * t[:, None] + phase[k]) for k in range(3))
    R = exp_map(rotvec)
    p = 0.02 * np.sin(2 * np.pi * 0.2 * t[:, None] + rng.uniform(0, 6, 3))
    clutch = (np.arange(n_frames) // 450) % 5 == 4
    return OpenLoopTrial(
        f"B-{i:03d}", WMRA().ready_pose.copy(), R, p, clutch, np.ones(n_frames, bool), True
    )


# ---- the naive baseline ---------------------------------------------------------------------


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _rz(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _tz(d: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = d
    return T


def _eq10(Ri: np.ndarray, Rf: np.ndarray) -> np.ndarray:
    return 0.5 * (
        np.cross(Ri[:, 0], Rf[:, 0]) + np.cross(Ri[:, 1], Rf[:, 1]) + np.cross(Ri[:, 2], Rf[:, 2])
    )


def baseline(trial: OpenLoopTrial, conf: GraspConfigurations, hmm: GaussianHMM, n: int):
    """The per-frame loop written plainly (see the module docstring); returns (q (n, 7), s)."""
    wmra = WMRA()
    alpha, d = wmra.alpha, wmra.d_mm
    qmin, qmax = wmra.q_min, wmra.q_max
    w0, k0, qdot_max = wmra.w0, wmra.k0, wmra.qdot_max
    inv = [np.linalg.inv(c) for c in hmm.covars_]
    logdet = [np.linalg.slogdet(c)[1] for c in hmm.covars_]
    log_a, log_pi = np.log(hmm.transmat_), np.log(hmm.startprob_)
    dt = 1.0 / RATE_HZ
    q = trial.q0.copy()
    gprev = np.zeros(7)
    delta = None
    intention = -1
    window: collections.deque[int] = collections.deque(maxlen=100)
    out = np.empty((n, 7))
    start = time.process_time()
    for t in range(n):
        out[t] = q
        # forward kinematics and Jacobian, one 4×4 product chain
        T = np.eye(4)
        zs, ps = [], []
        for i in range(7):
            T = T @ _rx(alpha[i]) @ _rz(q[i]) @ _tz(d[i])
            zs.append(T[:3, 2].copy())
            ps.append(T[:3, 3].copy())
        R_g, p_tool = T[:3, :3], T[:3, 3]
        J = np.zeros((6, 7))
        for i in range(7):
            J[:3, i] = np.cross(zs[i], p_tool - ps[i])
            J[3:, i] = zs[i]
        # observation, Gaussian log-densities, Viterbi step, window
        o = conf.alignment_vectors @ R_g[:, 2]
        logb = np.array(
            [
                -0.5
                * (
                    (o - hmm.means_[j]) @ inv[j] @ (o - hmm.means_[j])
                    + logdet[j]
                    + len(o) * np.log(2 * np.pi)
                )
                for j in range(len(inv))
            ]
        )
        delta = log_pi + logb if delta is None else np.max(delta[:, None] + log_a, axis=0) + logb
        delta = delta - delta.max()
        state = int(np.argmax(delta))
        window.append(state)
        counts = np.bincount(np.array(window), minlength=len(inv))
        if len(window) < 100:
            intention = -1
        else:  # majority; a tie keeps the displayed intention, else the latest of the tied
            tied = np.flatnonzero(counts == counts.max())
            if intention in tied:
                pass
            elif len(tied) == 1:
                intention = int(tied[0])
            else:
                intention = next(s for s in reversed(window) if s in tied)
        # master increment
        Rp = trial.master_R[max(t - 1, 0)]
        w_m = _eq10(Rp, trial.master_R[t]) / dt
        v_m = (trial.master_p_m[t] - trial.master_p_m[max(t - 1, 0)]) / dt
        if trial.clutch[t]:
            w_m, v_m = np.zeros(3), np.zeros(3)
        w_i, v = MASTER_TO_WMRA @ w_m, MASTER_TO_WMRA @ v_m * 1000.0
        # eqs. 11–13 with an explicit triad
        w_new = w_i
        if intention >= 0 and trial.assist_enabled[t]:
            w_d = _eq10(R_g, conf.desired_rotations[intention])
            if np.linalg.norm(w_d) > 1e-9:
                p1 = w_d / np.linalg.norm(w_d)
                helper = np.array([1.0, 0, 0]) if abs(p1[0]) < 0.9 else np.array([0, 1.0, 0])
                p2 = np.cross(p1, helper)
                p2 /= np.linalg.norm(p2)
                p3 = np.cross(p1, p2)
                w_new = 3.0 * (w_i @ p1) * p1 + 0.2 * (w_i @ p2) * p2 + 0.2 * (w_i @ p3) * p3
        xdot = np.concatenate([v, w_new])
        # weighted least norm + damped least squares (DESIGN §3.3)
        u, vv = qmax - q, q - qmin
        grad = np.abs(0.25 * (qmax - qmin) ** 2 * (vv - u) / (u * vv) ** 2)
        weighted = (u > 0) & (vv > 0) & (grad >= gprev)
        gprev = grad
        Winv = np.diag(np.where(weighted, 1.0 / (1.0 + grad), 1.0))
        A = J @ Winv @ J.T
        w = np.sqrt(max(np.linalg.det(A), 0.0))
        lam2 = k0 * (1 - w / w0) ** 2 if w < w0 else 0.0
        qdot = Winv @ J.T @ np.linalg.solve(A + lam2 * np.eye(6), xdot)
        peak = np.abs(qdot).max()
        if peak > qdot_max:
            qdot *= qdot_max / peak
        q_next = q + qdot * dt
        qdot[((q_next >= qmax) & (qdot > 0)) | ((q_next <= qmin) & (qdot < 0))] = 0.0
        q = np.clip(q + qdot * dt, qmin, qmax)
    return out, time.process_time() - start


def _timed(engine: Engine, trials: list[OpenLoopTrial], repeats: int) -> tuple[float, float]:
    """Best CPU time and best wall time over ``repeats`` runs."""
    best_cpu = best_wall = float("inf")
    for _ in range(repeats):
        cpu, wall = time.process_time(), time.perf_counter()
        results = engine.run_open_loop(trials)
        best_cpu = min(best_cpu, time.process_time() - cpu)
        best_wall = min(best_wall, time.perf_counter() - wall)
        assert all(r.status == "ok" for r in results)
    return best_cpu, best_wall


def frame_parts(engine: Engine, trials: list[OpenLoopTrial]) -> dict[str, float]:
    """ns per frame-step of each part of the compiled frame (see the module docstring)."""
    import numba

    from preshape.replay import kernel as kern

    fk = engine._kernel
    assert fk is not None
    con = fk.con
    B = len(trials)
    T = max(t.n_frames for t in trials)
    q0 = np.stack([t.q0 for t in trials])
    rng = np.random.default_rng(0)
    state = fk.new_state(q0 + rng.normal(0.0, 0.1, q0.shape), np.ones(B, dtype=bool))
    st = state.arrays
    sc = kern._scratch(con.C.shape[0])
    width = engine._layout.width
    stage = kern._stage(width)
    opts = {"fastmath": False, "error_model": "numpy", "_nrt": False}

    @numba.njit(**opts)
    def chain(st, table, sc, reps):  # pragma: no cover - compiled
        for _ in range(reps):
            for b in range(st.q.shape[0]):
                kern._chain(st.q[b], table, st.Rg[b], st.pg[b], st.J[b], sc)

    @numba.njit(**opts)
    def solve(st, arm, dt, sc, xd, reps):  # pragma: no cover - compiled
        s = 0.0
        for _ in range(reps):
            for b in range(st.q.shape[0]):
                s += kern._step(st.q[b], xd, st.gprev[b], st.J[b], arm, dt, sc)[1]
        return s

    @numba.njit(**opts)
    def decode(obs, con, st, sc, reps):  # pragma: no cover - compiled
        s = 0
        for _ in range(reps):
            for b in range(st.q.shape[0]):
                s += kern._decode(obs[b], b, con, st, sc)[1]
        return s

    @numba.njit(**opts)
    def twist(R, p, con, sc, reps):  # pragma: no cover - compiled
        for _ in range(reps):
            for b in range(R.shape[0]):
                kern._master_twist(R[b], R[b - 1], p[b], p[b - 1], True, con.dt,
                                con.master_to_wmra, sc.omega_i, sc.v_mm)  # fmt: skip

    @numba.njit(**opts)
    def quats(R, out, reps):  # pragma: no cover - compiled
        for _ in range(reps):
            for b in range(R.shape[0]):
                for _k in range(2):
                    kern._quat(R[b, 0, 0], R[b, 0, 1], R[b, 0, 2], R[b, 1, 0], R[b, 1, 1],
                            R[b, 1, 2], R[b, 2, 0], R[b, 2, 1], R[b, 2, 2], out, 0)  # fmt: skip

    @numba.njit(**opts)
    def unstage(stage, rec_f, rec_i, rec_b):  # pragma: no cover - compiled
        for b in range(rec_f.shape[0]):
            for t0 in range(0, rec_f.shape[2], 64):
                kern._unstage(stage, rec_f[b], rec_i[b], rec_b[b], t0, min(t0 + 64, rec_f.shape[2]))

    reps = 100
    xd = np.array([10.0, -5.0, 3.0, 0.3, -0.2, 0.1])
    obs = rng.normal(0.5, 0.2, (B, con.C.shape[0]))
    R = st.Rg.copy()
    p = st.pg / 1000.0
    rec = (np.zeros((B, width, T)), np.zeros((B, 2, T), np.int64), np.zeros((B, 3, T), bool))

    def best(fn: Callable[..., object], *args: object, frames: int = B * reps) -> float:
        fn(*args)  # compile
        times = []
        for _ in range(3):
            start = time.process_time()
            fn(*args)
            times.append(time.process_time() - start)
        return min(times) / frames * 1e9

    parts = {
        "kinematics": best(chain, st, con.arm.table, sc, reps),
        "damped_weighted_solve": best(solve, st, con.arm, con.dt, sc, xd, reps),
        "decoder": best(decode, obs, con, st, sc, reps),
        "master_twist": best(twist, R, p, con, sc, reps),
        "quaternions": best(quats, R, np.empty(4), reps),
        "record_columns": best(unstage, stage, *rec, frames=B * T),
    }
    # the whole kernel on the same frames, record pages already touched
    lengths = np.array([t.n_frames for t in trials], dtype=np.int64)
    R_tm = np.stack([t.master_R for t in trials])
    p_tm = np.stack([t.master_p_m for t in trials])
    clutch = np.stack([t.clutch for t in trials])
    toggle = np.stack([t.assist_enabled for t in trials])
    whole = []
    for _ in range(3):
        state = fk.new_state(q0, np.ones(B, dtype=bool))
        start = time.process_time()
        state.run_open_loop(lengths, p_tm, R_tm, clutch, toggle, *rec)
        whole.append(time.process_time() - start)
    parts["kernel_warm"] = min(whole) / lengths.sum() * 1e9
    parts["rest"] = parts["kernel_warm"] - sum(
        v for k, v in parts.items() if k not in ("kernel_warm",)
    )
    return parts


def main() -> int:
    engine, conf, hmm = setup()
    single = [make_trial(0, SINGLE_FRAMES)]
    batch = [make_trial(i, BATCH_FRAMES) for i in range(BATCH)]
    compile_start = time.perf_counter()
    engine.run_open_loop([make_trial(99, 50)])  # warm-up (compilation or cache load, imports)
    t_compile = time.perf_counter() - compile_start
    reference = Engine(hmm, conf, EngineConfig(rate_hz=RATE_HZ), compiled=False)
    reference.run_open_loop([make_trial(99, 50)])

    t_single, w_single = _timed(engine, single, 5)
    t_batch, w_batch = _timed(engine, batch, 5)
    t_single_np, _ = _timed(reference, single, 1)
    t_batch_np, _ = _timed(reference, batch, 1)
    parts = frame_parts(engine, batch)
    base_q, t_base = baseline(single[0], conf, hmm, BASELINE_FRAMES)
    # the baseline follows the same law: its arm must track the engine's
    ref = engine.run_open_loop([make_trial(0, BASELINE_FRAMES)])[0]
    ref_q = np.stack([ref.frames[f"q_{j}"] for j in range(7)], axis=1)
    gap = float(np.abs(base_q - ref_q).max())

    single_rate = SINGLE_FRAMES / t_single
    batch_rate = BATCH * BATCH_FRAMES / t_batch
    base_rate = BASELINE_FRAMES / t_base
    print(f"bench: replay_single_trial = {single_rate:,.0f} frame-steps/s")
    print(f"bench: replay_single_realtime = {single_rate / RATE_HZ:.1f} x real time (goal >= 50)")
    print(f"bench: replay_batched_{BATCH} = {batch_rate:,.0f} frame-steps/s (goal >= 1,000,000)")
    print(f"bench: replay_batched_realtime = {batch_rate / RATE_HZ:,.0f} x real time")
    print(f"bench: replay_single_trial_wall = {SINGLE_FRAMES / w_single:,.0f} frame-steps/s")
    print(
        f"bench: replay_batched_{BATCH}_wall = {BATCH * BATCH_FRAMES / w_batch:,.0f} frame-steps/s"
    )
    print(f"bench: replay_single_trial_numpy = {SINGLE_FRAMES / t_single_np:,.0f} frame-steps/s")
    print(
        f"bench: replay_batched_{BATCH}_numpy = {BATCH * BATCH_FRAMES / t_batch_np:,.0f} "
        "frame-steps/s"
    )
    print(f"bench: replay_batched_kernel_vs_numpy = {t_batch_np / t_batch:.1f} x")
    print(f"bench: replay_kernel_compile = {t_compile:.2f} s")
    print(f"bench: replay_baseline_loop = {base_rate:,.0f} frame-steps/s")
    print(f"bench: replay_batched_vs_baseline = {batch_rate / base_rate:.0f} x (goal >= 300)")
    print(f"bench: replay_single_vs_baseline = {single_rate / base_rate:.1f} x")
    print(f"bench: replay_baseline_max_q_gap = {gap:.2e} rad")
    for name, ns in parts.items():
        print(f"bench: replay_frame_part_{name} = {ns:.0f} ns/frame-step")
    engine_ns = t_batch / (BATCH * BATCH_FRAMES) * 1e9 - parts["kernel_warm"]
    print(f"bench: replay_frame_engine_overhead = {engine_ns:.0f} ns/frame-step")
    if gap > 1e-6:
        print("bench_replay: the baseline does not track the engine's law", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
