"""The compiled frame step agrees with the numpy reference path of the engine.

The reference is the engine's numpy implementation (``Engine(..., compiled=False)``: the
vectorised ``WMRA.step_batch_last``, ``OnlineDecoder``, ``replay.frame_math`` and
``model.scaling``), run on the same trials. The kernel evaluates the same laws with scalar
libm calls (tan, exp, log) that may differ from numpy's by an ulp, so real-valued columns are
compared to rounding: q to ≤ 1e-12 rad over whole trials. Discrete outputs (online states,
intentions, assistance flags, clutch, completion and the operator's events) must be equal.
"""

from __future__ import annotations

import numpy as np
import pytest

from preshape.replay import Engine, EngineConfig
from preshape.replay.kernel import chain_batch
from preshape.replay.wmra import WMRA
from tests.replay import kit

Q_TOL = 1e-12
EXACT = ("online_state", "intention", "assist_enabled", "assist_active", "clutch", "frame")


@pytest.fixture(scope="module")
def conf():
    return kit.configurations()


def _trials():
    axes = [[1.0, 0.2, -0.3], [-0.5, 1.0, 0.1], [0.2, -0.3, 1.0]]
    return [
        kit.open_loop_trial(f"S02-kern-{i:03d}", n, axes[i], speed=0.6, clutch_every=30 * (i % 2))
        for i, n in enumerate([320, 150, 260])
    ]


def _compare(fast, ref):
    """Assert that two results of the same trial agree (module docstring)."""
    assert fast.trial_id == ref.trial_id
    assert fast.n_frames == ref.n_frames
    assert fast.status == ref.status == "ok"
    f, r = fast.frames, ref.frames
    assert set(f) == set(r)
    q_f = np.stack([f[f"q_{j}"] for j in range(7)], axis=1)
    q_r = np.stack([r[f"q_{j}"] for j in range(7)], axis=1)
    assert np.abs(q_f - q_r).max() <= Q_TOL
    for name in EXACT:
        np.testing.assert_array_equal(f[name], r[name], err_msg=name)
    for name, a in f.items():
        if a.dtype.kind != "f" or name.startswith("q_"):
            continue
        b = r[name]
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=name)
        ok = ~np.isnan(b)
        # manipulability is ~1e7 in mm units: compare relative to the column's size
        scale = max(1.0, float(np.abs(b[ok]).max(initial=0.0)))
        assert np.abs(a[ok] - b[ok]).max(initial=0.0) <= 1e-10 * scale, name


@pytest.mark.parametrize(
    ("decoder", "rule", "scaling_mode", "with_model"),
    [
        ("viterbi", "majority", "paper", True),
        ("viterbi", "mean", "toward", True),
        ("filter", "majority", "paper", True),
        ("filter", "mean", "paper", True),
        ("viterbi", "majority", "paper", False),
    ],
)
def test_open_loop_kernel_matches_the_numpy_path(conf, decoder, rule, scaling_mode, with_model):
    cfg = EngineConfig(
        decoder=decoder, rule=rule, scaling_mode=scaling_mode, window=25, filter_threshold=0.8
    )
    model = kit.hmm(conf) if with_model else None
    fast = Engine(model, conf, cfg).run_open_loop(_trials())
    ref = Engine(model, conf, cfg, compiled=False).run_open_loop(_trials())
    for a, b in zip(fast, ref, strict=True):
        _compare(a, b)
    # one trial alone: the numpy path then uses the decoder's scalar (pure-Python) branch
    one = _trials()[:1]
    alone = Engine(model, conf, cfg, compiled=False).run_open_loop(one)[0]
    _compare(Engine(model, conf, cfg).run_open_loop(one)[0], alone)
    if with_model:
        # the scaled path and a decided intention are exercised, not only the plain one
        assert any(r.frames["assist_active"].any() for r in ref)
        assert all((r.frames["intention"] >= 0).any() for r in ref)


def test_closed_loop_kernel_matches_the_numpy_path(conf):
    trials = kit.closed_loop_trials(3, max_duration_s=1.5)
    goals = conf.desired_rotations[[0, 1, 1]]
    targets = ["knob", "plate", "plate"]

    def run(compiled):
        op = kit.ProportionalOperator(trials, goals, targets)
        eng = Engine(kit.hmm(conf), conf, EngineConfig(), compiled=compiled)
        return eng.run_closed_loop(trials, op)

    fast, ref = run(True), run(False)
    for a, b in zip(fast, ref, strict=True):
        _compare(a, b)
        assert a.completed == b.completed
        assert a.events == b.events
    assert any(r.completed for r in ref)


def test_chain_matches_the_numpy_kinematics():
    arm = WMRA()
    rng = np.random.default_rng(5)
    q = rng.uniform(arm.q_min, arm.q_max, (64, 7))
    B = q.shape[0]
    Rg, pg, J = np.empty((B, 3, 3)), np.empty((B, 3)), np.empty((B, 6, 7))
    table = arm.kernel_constants().table
    chain_batch(q, table, np.ones(B, dtype=bool), Rg, pg, J)
    T = arm.fk(q)
    np.testing.assert_allclose(Rg, T[:, :3, :3], rtol=0, atol=1e-14)
    np.testing.assert_allclose(pg, T[:, :3, 3], rtol=0, atol=1e-10)  # mm
    np.testing.assert_allclose(J, arm.jacobian(q), rtol=0, atol=1e-10)
    # an inactive row is neither read nor written
    Rg2 = np.full((B, 3, 3), 7.0)
    active = np.zeros(B, dtype=bool)
    active[3] = True
    chain_batch(q, table, active, Rg2, pg.copy(), J.copy())
    np.testing.assert_array_equal(Rg2[3], Rg[3])
    assert np.all(Rg2[np.arange(B) != 3] == 7.0)


_READ_ONLY = """
import numba.core.caching as caching

def deny(self):
    raise OSError("read-only file system")

caching._CacheLocator.ensure_cache_path = deny  # no cache directory can be written
import numpy as np
from preshape.replay import kernel
from preshape.replay.wmra import WMRA

arm = WMRA()
table = arm.kernel_constants().table
q = arm.ready_pose[None].copy()
Rg, pg, J = np.empty((1, 3, 3)), np.empty((1, 3)), np.empty((1, 6, 7))
kernel.chain_batch(q, table, np.ones(1, dtype=bool), Rg, pg, J)
assert type(kernel.chain_batch._cache).__name__ == "NullCache"
assert np.abs(Rg[0] - arm.fk(q[0])[:3, :3]).max() < 1e-14
print("ok")
"""


def test_a_read_only_install_compiles_in_memory():
    """With no writable cache directory the kernels still import and run (uncached)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = subprocess.run(
        [sys.executable, "-c", _READ_ONLY], cwd=root, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
