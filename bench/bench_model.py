"""Benchmark of ``model``: the online decoder against the paper's literal scheme.

The paper runs "one Viterbi run per frame" at 450 Hz. Its literal form re-decodes the whole
prefix O_1..O_t with a batch Viterbi at every frame t (here hmmlearn's ``decode``, a compiled
kernel); ``OnlineDecoder`` does one O(N²) max-product update per frame and gives the same
state. On a 10 s trial at 450 Hz (T = 4500) this prints, for N = 2 and N = 8:

- ``online_step_fps_n<N>``: frames per second of ``OnlineDecoder.step`` (one call per frame);
- ``online_run_fps_n<N>``: frames per second of ``OnlineDecoder.run`` (the whole trial);
- ``literal_fps_n<N>``: frames per second of the literal scheme. Decoding all 4500 prefixes
  would take minutes, so every 45th prefix length is decoded (100 prefixes, spread evenly
  over the trial) and the total is extrapolated as mean cost × T; the output says so. The
  online state is checked against the literal last state at those frames.
- ``online_vs_literal_n<N>``: the ratio (goal at N = 2: at least 100×);
- ``batched_updates_per_s_n<N>``: frame-updates per second of ``step_batch`` over B = 320
  trials in lockstep on one core (goal at N = 2: at least 1,000,000), and its ratio against
  320 single decoders stepped one after another.

Times are CPU time of this process (``time.process_time``, so other jobs on a shared machine
do not count) and the best of a few repeats, for the online and the literal scheme alike;
nothing here is a test.
"""

from __future__ import annotations

import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from preshape.model import GaussianHMM, paper_transmat

# the tests' hmmlearn reference builder, the one copy (the checkout's root on the path)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.model.hmmlearn_reference import reference

RATE_HZ = 450.0
DURATION_S = 10.0
T = int(RATE_HZ * DURATION_S)
B = 320
LITERAL_STRIDE = 45


def line(name: str, value: float, unit: str) -> None:
    print(f"bench: {name} = {value:.4g} {unit}", flush=True)


def make_model(n: int, seed: int) -> GaussianHMM:
    """An N-state model like the paper's: eq. 6 A, uniform π, overlapping full covariances."""
    rng = np.random.default_rng(seed)
    means = rng.normal(scale=0.6, size=(n, n))
    covars = []
    for _ in range(n):
        M = rng.normal(size=(n, n))
        covars.append(M @ M.T / n + 0.3 * np.eye(n))
    return GaussianHMM(np.full(n, 1.0 / n), paper_transmat(n), means, np.array(covars))


def best_of(fn, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return min(times)


def chunked_best_steps(model: GaussianHMM, X: np.ndarray, chunk: int = 45, repeats: int = 5):
    """Time ``step`` over the trial like the literal scheme is timed: per chunk of frames
    the best of ``repeats`` fresh runs (each run reaches chunk k in the same state), summed."""
    best = np.full(-(-len(X) // chunk), np.inf)
    for _ in range(repeats):
        dec = model.online()
        for k, start in enumerate(range(0, len(X), chunk)):
            rows = X[start : start + chunk]
            t0 = time.process_time()
            for x in rows:
                dec.step(x)
            best[k] = min(best[k], time.process_time() - t0)
    return float(best.sum())


def bench_n(n: int) -> None:
    model = make_model(n, seed=n)
    ref = reference(model)
    X, _ = ref.sample(T, random_state=n)

    t_step = chunked_best_steps(model, X)
    t_run = best_of(lambda: model.online().run(X))
    states, _ = model.online().run(X)

    frames = np.arange(LITERAL_STRIDE - 1, T, LITERAL_STRIDE)
    costs = []
    agree = 0
    for t in frames:
        best = np.inf
        for _ in range(3):  # best of 3 per prefix, like the online timings
            t0 = time.process_time()
            _, path = ref.decode(X[: t + 1], algorithm="viterbi")
            best = min(best, time.process_time() - t0)
        costs.append(best)
        agree += int(path[-1] == states[t])
    t_literal = float(np.mean(costs)) * T
    print(
        f"   N = {n}: literal scheme timed on {len(frames)} of {T} prefixes (every "
        f"{LITERAL_STRIDE}th), extrapolated as mean cost x {T}; online state = literal last "
        f"state at {agree}/{len(frames)} of them"
    )
    line(f"online_step_fps_n{n}", T / t_step, "frames/s")
    line(f"online_run_fps_n{n}", T / t_run, "frames/s")
    line(f"literal_fps_n{n}", T / t_literal, "frames/s (extrapolated)")
    line(f"online_vs_literal_n{n}", t_literal / t_step, "x (step; goal >= 100 at N = 2)")
    line(f"online_run_vs_literal_n{n}", t_literal / t_run, "x (run)")

    obs = np.stack([ref.sample(T, random_state=1000 + b)[0] for b in range(B)], axis=1)
    n_frames = 900

    def run_batch() -> None:
        dec = model.online(batch=B)
        for t in range(n_frames):
            dec.step_batch(obs[t])

    t_batch = best_of(run_batch)

    def run_singles() -> None:
        decs = [model.online() for _ in range(B)]
        for t in range(n_frames // 9):
            for b in range(B):
                decs[b].step(obs[t, b])

    t_singles = best_of(run_singles, repeats=2) * 9
    line(
        f"batched_updates_per_s_n{n}",
        B * n_frames / t_batch,
        f"frame-updates/s (B = {B}, one core; goal >= 1e6 at N = 2)",
    )
    line(f"batched_vs_single_n{n}", t_singles / t_batch, f"x ({B} single decoders stepped)")


def main() -> None:
    warnings.filterwarnings("ignore")
    print(
        f"model benchmark: a {DURATION_S:g} s trial at {RATE_HZ:g} Hz (T = {T} frames); "
        "process CPU time, best of repeats"
    )
    for n in (2, 8):
        bench_n(n)


if __name__ == "__main__":
    main()
