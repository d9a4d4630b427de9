"""Benchmark ``preshape synth`` on the paper study (speed goal: the whole study in ≤ 60 s).

Prints the wall time of the whole paper study (simulation in the engine's lockstep batches,
then recording as MCAP) with the processes executor on 2 workers and sequentially, and a
baseline measured in the same run: the same kind of trials generated one at a time (no
lockstep, chunks of one trial), on a subset of the test phase, as trials per second.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from preshape.datasets import load_study
from preshape.datasets.synth import prepare, synthesize
from preshape.replay.executors import EngineFactory, run_trials

BASELINE_TRIALS = 6


def _one_at_a_time_rate() -> float:
    """Trials per second generating trials one by one (each its own engine batch)."""
    study = load_study("paper")
    prep = prepare(study)
    specs = [s for s in prep.specs if s.phase == "train"][:BASELINE_TRIALS]
    trials = prep.closed_loop_trials(specs, study)
    factory = EngineFactory.from_parts(None, prep.configurations, prep.engine_config)
    t0 = time.perf_counter()
    run_trials(factory, trials, chunk_size=1, operator_factory=prep.operators)
    return len(trials) / (time.perf_counter() - t0)


def _whole_study(executor: str, workers: int | None) -> tuple[float, int, int, int]:
    study = load_study("paper")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        _, summary = synthesize(
            study, Path(tmp) / "paper", executor=executor, workers=workers, progress_bar=False
        )
        total = time.perf_counter() - t0
    return total, summary.trials, summary.frames, summary.messages


def main() -> None:
    baseline = _one_at_a_time_rate()
    print(
        f"bench: synth_one_at_a_time = {baseline:.2f} trial/s (baseline, {BASELINE_TRIALS} trials)"
    )
    for executor, workers in (("processes", 2), ("sequential", None)):
        total, trials, frames, messages = _whole_study(executor, workers)
        rate = trials / total
        print(
            f"bench: synth_paper_{executor} = {total:.1f} s ({trials} trials, {frames} frames, "
            f"{messages} messages; goal <= 60 s)"
        )
        print(f"bench: synth_paper_{executor}_rate = {rate:.2f} trial/s")
        print(f"bench: synth_paper_{executor}_vs_one_at_a_time = {rate / baseline:.1f} x")


if __name__ == "__main__":
    main()
