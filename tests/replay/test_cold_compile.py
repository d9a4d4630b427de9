"""The drivers that compile the heavy kernels announce it before their first call (issue 25):
the replay kernel's open loop and the simulated operators' fused closed loop each hand their
compiled drivers to :func:`preshape.jit.announce_cold_compile`. The announcement itself (once
per process, only against a cold cache) is held in tests/core/test_jit.py on a tiny function,
so this test never pays for a cold compile of the real kernels."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from preshape.datasets.operator import loop, model
from preshape.replay import Engine, kernel
from tests.replay import kit
from tests.replay.test_engine import _simulated


def test_the_closed_and_open_loops_announce_their_drivers(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[str] = []

    def spy(*dispatchers: Any) -> None:
        seen.extend(getattr(d, "__name__", repr(d)) for d in dispatchers)

    for module in (kernel, loop, model):
        monkeypatch.setattr(module, "announce_cold_compile", spy)
    conf = kit.configurations()
    engine = Engine(kit.hmm(conf), conf)
    trials = kit.closed_loop_trials(2, max_duration_s=0.1)
    runs = engine.run_closed_loop(trials, _simulated(conf, trials, [0, 1]))
    assert [r.n_frames for r in runs] == [45, 45]
    assert "closed_loop_chunk" in seen
    seen.clear()
    engine.run_open_loop([kit.open_loop_trial("o", 20, np.array([0.0, 0.0, 1.0]))])
    assert seen, "the open loop's drivers were not announced"
    assert set(seen) <= {"_run", "frame_batch", "stylus_rows", "_chain_rows"}
