"""Benchmark of the closed loop against the open loop of the same engine (issue 25).

The paper study's comparison phase (``datasets/studies/paper.toml``: 120 trials of five
subjects) with the HMM fitted on its own training phase, run three ways in this process, in
frame-steps per CPU second (``time.process_time``; a frame-step is one control frame of one
trial):

- ``closed``: closed loop, the simulated operator inside the engine's compiled frame loop
  (``datasets.operator.loop``): operator + eq. 1 + online HMM + window + eqs. 10–13 + WMRA
  step + record, every frame, in lockstep batches of 64 as ``preshape synth`` runs them;
- ``closed_protocol``: the same operators called frame by frame through the engine's
  ``BatchOperator`` protocol (an ``OperatorView`` in, a ``MasterCommand`` out): what the
  Python round trip per frame costs;
- ``open``: the same trials' recorded stylus streams replayed open loop (``run_open_loop``,
  in batches of 64 trials of similar length), the engine without an operator.

``closed`` and ``open`` are each the best of two runs (a first run also pays for the first
touch of fresh memory pages).

It prints each rate, the ratios closed / open (goal ≥ 0.5) and closed / closed_protocol, the
share of the closed loop's time the operator takes (closed − open per frame-step), and the
time of this process's first closed-loop call (the compile, or the load of numba's cache).
"""

from __future__ import annotations

import os

# one core: the goals are per core, and BLAS threads would blur the CPU-time measurement
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import math  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402

import numpy as np  # noqa: E402

from preshape.datasets.study import STUDIES_DIR, load_study  # noqa: E402
from preshape.datasets.synth import fit_study_hmm, prepare  # noqa: E402
from preshape.model import quat_to_matrix  # noqa: E402
from preshape.replay import Engine, OpenLoopTrial  # noqa: E402
from preshape.replay.types import ClosedLoopTrial, TrialResult  # noqa: E402

BATCH = 64


class _Protocol:
    """The operators through the frame-by-frame protocol only (hides the fused loop)."""

    def __init__(self, op: object) -> None:
        self.op = op

    def reset(self, view):  # type: ignore[no-untyped-def]
        return self.op.reset(view)  # type: ignore[attr-defined]

    def __call__(self, view):  # type: ignore[no-untyped-def]
        return self.op(view)  # type: ignore[operator]

    def events(self):  # type: ignore[no-untyped-def]
        return self.op.events()  # type: ignore[attr-defined]


def _batches(items: Sequence, size: int) -> list[Sequence]:
    return [items[i : i + size] for i in range(0, len(items), size)]


def _closed(
    engine: Engine,
    trials: list[ClosedLoopTrial],
    operators: Callable[[list[ClosedLoopTrial]], object],
    wrap: Callable[[object], object] = lambda op: op,
) -> tuple[list[TrialResult], float]:
    """Every trial closed loop in batches; (results, CPU seconds)."""
    out: list[TrialResult] = []
    t0 = time.process_time()
    for batch in _batches(trials, BATCH):
        out += engine.run_closed_loop(list(batch), wrap(operators(list(batch))))  # type: ignore[arg-type]
    return out, time.process_time() - t0


def _open_trials(trials: list[ClosedLoopTrial], runs: list[TrialResult]) -> list[OpenLoopTrial]:
    """The recorded stylus streams of closed-loop runs as open-loop trials."""
    out = []
    for tr, run in zip(trials, runs, strict=True):
        f = run.frames
        quat = np.stack([f[f"master_q{c}"] for c in "xyzw"], axis=1)
        p = np.stack([f[f"master_p{c}"] for c in "xyz"], axis=1)
        out.append(
            OpenLoopTrial(
                tr.trial_id,
                tr.q0,
                quat_to_matrix(quat),
                p,
                f["clutch"],
                f["assist_enabled"],
                tr.assist_available,
                master_quat=quat,
            )
        )
    return out


def main() -> int:
    study = load_study(STUDIES_DIR / "paper.toml")
    prep = prepare(study)
    conf, cfg = prep.configurations, prep.engine_config
    by_effort = sorted(prep.specs, key=lambda s: (-prep.effort_deg[s.trial_id], s.trial_index))
    train = [s for s in by_effort if s.phase == "train"]
    compare = [s for s in by_effort if s.phase == "compare"]

    t_first = time.perf_counter()
    untrained = Engine(None, conf, cfg)
    first = prep.closed_loop_trials(train[:1], study)
    untrained.run_closed_loop(first, prep.operators(first))
    t_first = time.perf_counter() - t_first
    train_trials = prep.closed_loop_trials(train, study)
    train_runs, _ = _closed(untrained, train_trials, prep.operators)
    hmm = fit_study_hmm(
        study, conf, {s.trial_id: r for s, r in zip(train, train_runs, strict=True)}, train
    )
    engine = Engine(hmm, conf, cfg)
    trials = prep.closed_loop_trials(compare, study)
    engine.run_closed_loop(trials[:2], prep.operators(trials[:2]))  # warm: the model's types

    # each the best of two runs: a first run also pays for fresh memory pages (a first touch
    # costs several µs per page on some virtual machines), which the allocator then reuses
    runs, t_closed = _closed(engine, trials, prep.operators)
    t_closed = min(t_closed, _closed(engine, trials, prep.operators)[1])
    frames = sum(r.n_frames for r in runs)
    runs_p, t_protocol = _closed(engine, trials, prep.operators, _Protocol)
    assert [r.n_frames for r in runs_p] == [r.n_frames for r in runs], "protocol differs"
    # batched by length: an open-loop batch lays its streams out to its longest trial
    open_trials = sorted(_open_trials(trials, runs), key=lambda tr: tr.n_frames)
    t_open = math.inf
    for _ in range(2):
        t0 = time.process_time()
        for batch in _batches(open_trials, BATCH):
            engine.run_open_loop(list(batch), "counterfactual")
        t_open = min(t_open, time.process_time() - t0)

    closed, protocol, open_ = frames / t_closed, frames / t_protocol, frames / t_open
    op_ns = (t_closed - t_open) / frames * 1e9
    print(f"bench: closed_loop_trials = {len(trials)} trials, {frames:,} frame-steps")
    print(f"bench: closed_loop = {closed:,.0f} frame-steps/s")
    print(f"bench: closed_loop_protocol = {protocol:,.0f} frame-steps/s")
    print(f"bench: closed_loop_open = {open_:,.0f} frame-steps/s")
    print(f"bench: closed_loop_vs_open = {closed / open_:.2f} x (goal >= 0.5)")
    print(f"bench: closed_loop_vs_protocol = {closed / protocol:.1f} x")
    print(f"bench: closed_loop_operator = {op_ns:.0f} ns/frame-step (closed minus open)")
    print(f"bench: closed_loop_first_call = {t_first:.2f} s (compile, or load of the cache)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
