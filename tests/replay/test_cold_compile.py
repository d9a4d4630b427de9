"""The first run on a machine says that the kernels are being compiled, once; a warm run is
silent (issue 25). One pair of subprocesses against an empty numba cache: slow by nature (the
first of them compiles the replay kernel and the simulated operator's fused closed loop)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from preshape.jit import COLD_COMPILE_LINE

ROOT = Path(__file__).resolve().parents[2]

# a closed loop of the simulated operators (fused into the kernel) and an open-loop replay
_SCRIPT = """
import numpy as np
from tests.replay import kit
from tests.replay.test_engine import _simulated
from preshape.replay import Engine
conf = kit.configurations()
engine = Engine(kit.hmm(conf), conf)
trials = kit.closed_loop_trials(2, max_duration_s=0.1)
runs = engine.run_closed_loop(trials, _simulated(conf, trials, [0, 1]))
assert [r.n_frames for r in runs] == [45, 45]
engine.run_open_loop([kit.open_loop_trial("o", 20, np.array([0.0, 0.0, 1.0]))])
"""


def test_a_cold_cache_is_announced_once_and_a_warm_one_not(tmp_path: Path) -> None:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    prefix = COLD_COMPILE_LINE.split("(")[0]

    def run() -> list[str]:
        out = subprocess.run(
            [sys.executable, "-c", _SCRIPT], cwd=ROOT, env=env, capture_output=True, text=True
        )
        assert out.returncode == 0, out.stderr
        return [line for line in out.stderr.splitlines() if line.startswith(prefix)]

    cold = run()
    assert len(cold) == 1
    assert str(tmp_path / "numba") in cold[0]
    assert run() == []  # warm: every kernel is loaded from the cache, nothing said
