"""The compiled frame step agrees with the numpy reference path of the engine.

The reference is ``replay.reference`` (``Engine(..., compiled=False)``: the vectorised
``WMRA.step_batch_last``, ``OnlineDecoder``, ``replay.frame_math`` and ``model.scaling``), run
on the same trials. The kernel evaluates the same laws with scalar libm calls (tan, exp, log)
that may differ from numpy's by an ulp, so real-valued columns are compared to rounding: q to
≤ 1e-12 rad over whole trials. Discrete outputs (online states, intentions, assistance flags,
clutch, completion and the operator's events) must be equal.

The property test runs every combination of the engine's and the arm's options (DH table,
rate clamp, decoder or none, intention rule, scaling mode; the toggle on, off and switching
within each batch) over drawn trials; the windowed-intention rule the kernel compiles is the
decoder's own function, and a second property test holds the compiled and the Python form
of it equal.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from preshape.model import quat_to_matrix
from preshape.model.online import windowed_intention
from preshape.replay import Engine, EngineConfig, ReplayError
from preshape.replay.frame_math import master_twist_mm, stylus_rows
from preshape.replay.kernel import _master_twist, _windowed_intention, chain_batch
from preshape.replay.kernel import stylus_rows as kernel_stylus_rows
from preshape.replay.omni import MASTER_TO_WMRA
from preshape.replay.types import DECODERS, RULES, SCALING_MODES, WMRA_RATE_CLAMPS, WMRA_TABLES
from preshape.replay.wmra import QDOT_MAX, WMRA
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


@pytest.mark.parametrize(("table", "rate_clamp"), [("2014", "scale"), ("2010", "per_joint")])
def test_closed_loop_kernel_matches_the_numpy_path(conf, table, rate_clamp):
    trials = kit.closed_loop_trials(3, max_duration_s=1.5)
    goals = conf.desired_rotations[[0, 1, 1]]
    targets = ["knob", "plate", "plate"]
    cfg = EngineConfig(wmra_table=table, wmra_rate_clamp=rate_clamp)

    def run(compiled):
        op = kit.ProportionalOperator(trials, goals, targets)
        eng = Engine(kit.hmm(conf), conf, cfg, compiled=compiled)
        return eng.run_closed_loop(trials, op)

    fast, ref = run(True), run(False)
    for a, b in zip(fast, ref, strict=True):
        _compare(a, b)
        assert a.completed == b.completed
        assert a.events == b.events
    assert any(r.completed for r in ref)


#: every engine × arm option: (DH table, rate clamp, decoder (None: no model), rule, scaling)
ENGINE_OPTIONS = list(
    itertools.product(WMRA_TABLES, WMRA_RATE_CLAMPS, (*DECODERS, None), RULES, SCALING_MODES)
)

_unit = st.floats(-1.0, 1.0, allow_nan=False)
_axis = st.tuples(_unit, _unit, _unit).filter(lambda a: sum(x * x for x in a) > 0.05)
_trial = st.fixed_dictionaries(
    {
        "n_frames": st.integers(40, 200),
        "axis": _axis,
        "speed": st.floats(0.2, 2.5),
        "clutch_every": st.integers(0, 40),
        "q_offset": st.lists(st.floats(-0.2, 0.2), min_size=7, max_size=7),
    }
)


@pytest.mark.parametrize(("table", "rate_clamp", "decoder", "rule", "scaling_mode"), ENGINE_OPTIONS)
@settings(max_examples=2, deadline=None)
@given(
    trials=st.lists(_trial, min_size=3, max_size=3),
    window=st.integers(3, 40),
    threshold=st.floats(0.5, 0.99),
    s_up=st.floats(1.0, 4.0),
    s_down=st.floats(0.05, 1.0),
    toggle_every=st.integers(5, 60),
    qdot_max=st.floats(0.3, 2.0),
)
def test_kernel_matches_the_reference_for_every_option(
    conf, table, rate_clamp, decoder, rule, scaling_mode, trials, window, threshold, s_up,
    s_down, toggle_every, qdot_max,
):  # fmt: skip
    """Kernel == reference path, one batch per option: toggle on / switching / unavailable."""
    cfg = EngineConfig(
        wmra_table=table,
        wmra_rate_clamp=rate_clamp,
        decoder=decoder or "viterbi",
        rule=rule,
        scaling_mode=scaling_mode,
        window=window,
        filter_threshold=threshold,
        s_up=s_up,
        s_down=s_down,
        wmra_qdot_max=qdot_max,
    )
    model = None if decoder is None else kit.hmm(conf)
    ready = WMRA(table).ready_pose
    batch = [
        kit.open_loop_trial(
            f"S03-prop-{b:03d}",
            tr["n_frames"],
            np.array(tr["axis"]),
            speed=tr["speed"],
            clutch_every=tr["clutch_every"],
            toggle_every=toggle_every if b == 1 else 0,
            assist_available=b != 2,
            q0=ready + np.array(tr["q_offset"]),
        )
        for b, tr in enumerate(trials)
    ]
    fast = Engine(model, conf, cfg).run_open_loop(batch)
    ref = Engine(model, conf, cfg, compiled=False).run_open_loop(batch)
    for a, b in zip(fast, ref, strict=True):
        _compare(a, b)


def test_the_per_joint_clamp_is_reached_through_the_engine_and_compared(conf):
    """A fast stylus saturates the joint rates: per joint, some joints run at exactly qdot_max
    while others do not (the whole-vector clamp would scale them all), the two clamps give
    different arms, and for each the kernel agrees with the reference."""
    dt = 1.0 / kit.RATE_HZ
    trials = [kit.open_loop_trial("S04-clamp-000", 200, np.array([0.3, 1.0, -0.4]), speed=2.5)]
    q = {}
    for clamp in WMRA_RATE_CLAMPS:
        cfg = EngineConfig(wmra_rate_clamp=clamp, s_up=3.0)
        fast = Engine(kit.hmm(conf), conf, cfg).run_open_loop(trials)[0]
        ref = Engine(kit.hmm(conf), conf, cfg, compiled=False).run_open_loop(trials)[0]
        _compare(fast, ref)
        q[clamp] = np.stack([ref.frames[f"q_{j}"] for j in range(7)], axis=1)
    rate = np.abs(np.diff(q["per_joint"], axis=0)) / dt
    at_max = np.isclose(rate, QDOT_MAX, rtol=0.0, atol=1e-9)
    assert (at_max.sum(axis=1) >= 1).any()
    assert ((rate.max(axis=1) > 0.99 * QDOT_MAX) & (at_max.sum(axis=1) < 7)).any()
    assert np.abs(q["per_joint"] - q["scale"]).max() > 1e-3


@settings(max_examples=300, deadline=None)
@given(
    data=st.data(),
    n=st.integers(1, 6),
    window=st.integers(1, 30),
    mean_rule=st.booleans(),
)
def test_the_compiled_window_rule_is_the_decoders_rule(data, n, window, mean_rule):
    """The kernel's compiled ``windowed_intention`` returns what the Python function does."""
    seen = data.draw(st.integers(0, 3 * window))
    # a window of `window` frames, each a state or n ("no state"): counts and last-seen frames
    codes = data.draw(st.lists(st.integers(0, n), min_size=window, max_size=window))
    counts = np.bincount(codes, minlength=n + 1).astype(np.int64)
    base = seen - window
    last = np.full(n + 1, -1, dtype=np.int64)
    for k, c in enumerate(codes):
        last[c] = max(last[c], base + k)
    for j in np.flatnonzero(counts == 0):
        last[j] = data.draw(st.integers(-1, max(base - 1, -1)))  # seen before the window
    prev = data.draw(st.integers(-1, n - 1))
    expected = windowed_intention(counts.tolist(), last.tolist(), prev, seen, window, mean_rule)
    got = _windowed_intention(counts, last, prev, seen, window, mean_rule)
    assert got == expected
    assert -1 <= expected < n


@settings(max_examples=200, deadline=None)
@given(
    quats=st.lists(st.floats(-1.0, 1.0), min_size=8, max_size=8).filter(
        lambda x: min(sum(v * v for v in x[:4]), sum(v * v for v in x[4:])) > 0.01
    ),
    positions=st.lists(st.floats(-0.3, 0.3), min_size=6, max_size=6),
    moving=st.booleans(),
    rate_hz=st.sampled_from([100.0, 450.0, 1000.0]),
)
def test_the_kernels_master_mapping_is_master_twist_mm_bit_for_bit(
    quats, positions, moving, rate_hz
):
    """The open loop's twist, derived in the kernel, has the bits of the numpy mapping the
    reference path and the closed loop use (so a replay of a closed-loop log is bit-exact)."""
    R = quat_to_matrix(np.array(quats).reshape(2, 4))
    p = np.array(positions).reshape(2, 3)
    dt = 1.0 / rate_hz
    M = np.ascontiguousarray(MASTER_TO_WMRA, dtype=np.float64)
    omega, v = master_twist_mm(R[:1], R[1:], p[:1], p[1:], np.array([moving]), dt, M)
    w_k, v_k = np.empty(3), np.empty(3)
    _master_twist(R[0], R[1], p[0], p[1], moving, dt, M, w_k, v_k)
    assert w_k.tobytes() == omega[0].tobytes()
    assert v_k.tobytes() == v[0].tobytes()


def _rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random rotations, with half turns and the identity among them (Shepperd's branches)."""
    q = rng.normal(size=(n, 4))
    q[0] = (0.0, 0.0, 0.0, 1.0)
    q[1] = (1.0, 0.0, 0.0, 0.0)
    q[2] = (0.0, 0.6, 0.8, 0.0)
    q[3] = (0.5, 0.5, 0.5, 0.5)
    return quat_to_matrix(q)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    B=st.integers(4, 9),
    rate_hz=st.sampled_from([100.0, 450.0, 1000.0]),
)
def test_the_compiled_stylus_command_is_the_numpy_one_bit_for_bit(seed, B, rate_hz):
    """Three frames of a closed loop's stylus (the first, then with rows ended and clutched):
    the compiled roundtrip through the logged quaternion and the twist it drives have the
    bits of ``frame_math.stylus_rows`` — so the open-loop replay of a closed-loop log, which
    rebuilds the orientation with ``model.quat_to_matrix``, reproduces it."""
    rng = np.random.default_rng(seed)
    M = np.ascontiguousarray(MASTER_TO_WMRA, dtype=np.float64)
    dt = 1.0 / rate_hz
    prev_n = None
    R_k, R_next = np.empty((B, 3, 3)), np.empty((B, 3, 3))
    p_k, p_next = np.empty((B, 3)), np.empty((B, 3))
    q_k, w_k, v_k = np.empty((B, 4)), np.empty((B, 3)), np.empty((B, 3))
    active = np.ones(B, dtype=bool)
    for frame in range(3):
        R_cmd = _rotations(rng, B)
        p_cmd = rng.normal(scale=0.1, size=(B, 3))
        clutch = rng.random(B) < 0.3
        if frame:
            active &= rng.random(B) < 0.7
        first = frame == 0
        prev_R, prev_p = (None, None) if prev_n is None else prev_n
        R_n, quat_n, p_n, w_n, v_n = stylus_rows(
            first, R_cmd, p_cmd, active, clutch, prev_R, prev_p, dt, M
        )
        kernel_stylus_rows(
            first, R_cmd, p_cmd, active, clutch, R_k, p_k, dt, M, R_next, q_k, p_next, w_k, v_k
        )
        live = active | first
        for got, want in ((R_next, R_n), (q_k, quat_n), (p_next, p_n)):
            assert got[live].tobytes() == want[live].tobytes()
        assert w_k.tobytes() == w_n.tobytes()
        assert v_k.tobytes() == v_n.tobytes()
        # what a log stores rebuilds the same orientation
        assert quat_to_matrix(q_k)[live].tobytes() == R_next[live].tobytes()
        prev_n = (R_n, p_n)
        R_k, R_next = R_next, R_k
        p_k, p_next = p_next, p_k


@pytest.mark.parametrize("table", WMRA_TABLES)
def test_chain_matches_the_numpy_kinematics(table):
    arm = WMRA(table)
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
assert type(kernel._chain_rows._cache).__name__ == "NullCache"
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


def test_the_kernel_refuses_a_record_it_would_overrun(conf):
    """The compiled loops check no bounds: the Python side refuses wrong shapes first."""
    eng = Engine(kit.hmm(conf), conf)
    assert eng._kernel is not None
    state = eng._kernel.new_state(WMRA().ready_pose[None], np.ones(1, dtype=bool))
    T = 10
    streams = (
        np.full(1, T),
        np.zeros((1, T, 3)),
        np.tile(np.eye(3), (1, T, 1, 1)),
        np.zeros((1, T), dtype=bool),
        np.ones((1, T), dtype=bool),
    )
    width = eng._layout.width
    i, b = np.empty((1, 2, T), dtype=np.int64), np.empty((1, 3, T), dtype=bool)
    with pytest.raises(ReplayError, match="rec_f"):
        state.run_open_loop(*streams, np.empty((1, T, width)), i, b)  # frame-major: too short
    with pytest.raises(ReplayError, match="R_all"):
        state.run_open_loop(
            *streams[:2], np.zeros((1, T, 9)), *streams[3:], np.empty((1, width, T)), i, b
        )
    state.run_open_loop(*streams, np.empty((1, width, T)), i, b)
    assert (i[0, 0] >= 0).all()
