"""The operator's compiled laws (``datasets.operator.laws``) against hand-checked cases.

Each law is compiled scalar code over one trial's row; its ``.py_func`` is the readable form
and both are held to values worked out by hand or by an independent reference: the published
SplitMix64 outputs, scipy's normal distribution, the minimum-jerk profile's closed form, the
feedback delay in frames, the key's reaction time, a trial's independence of its batch.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from preshape.datasets.operator import laws
from preshape.datasets.operator.model import OperatorSettings, OperatorTrial, SimulatedOperators
from preshape.datasets.operator.params import draw_subject, draw_trial, subject_rng, trial_streams
from preshape.replay.omni import MASTER_TO_WMRA

RATE = 450.0
TOL = math.radians(6.0)
GOALS = Rotation.from_rotvec([[0.3, 0.2, -0.5], [-0.6, 0.4, 0.2]]).as_matrix()


class _Rng(NamedTuple):
    rng: np.ndarray


def _operators(
    n: int, *, assisted: bool = False, perception_hz: float = 90.0
) -> SimulatedOperators:
    trials = []
    for i in range(n):
        sub = draw_subject(subject_rng(4, i))
        st = trial_streams(4, i)
        params = draw_trial(st.params, sub, (0.4, 0.6))
        trials.append(OperatorTrial(i % 2, -1, assisted, sub, params, st.events))
    settings = OperatorSettings(RATE, TOL, 0.5, 30.0, MASTER_TO_WMRA, perception_hz=perception_hz)
    return SimulatedOperators(trials, GOALS, ["a", "b"], settings)


def test_splitmix64_gives_the_published_sequence() -> None:
    """Seed 0: 0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F (Vigna's
    reference implementation, splitmix64.c); the compiled and the Python form agree."""
    want = [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F]
    for fn in (laws._next_u64, laws._next_u64.py_func):
        s = _Rng(np.zeros(2, dtype=np.uint64))
        with np.errstate(over="ignore"):  # the Python form wraps as the compiled one does
            got = [int(fn(s, 1)) for _ in range(3)]
        assert got == want
        assert s.rng[0] == 0  # another row's counter is not touched


def test_the_normals_are_standard_normal_and_each_rows_own() -> None:
    s = _Rng(np.array([7, 99], dtype=np.uint64))
    x = np.array([laws.standard_normal(s, 0) for _ in range(20_000)])
    assert stats.kstest(x, "norm").pvalue > 1e-3
    # row 1 drawn alone from the same seed gives what it gives beside row 0
    a = _Rng(np.array([99], dtype=np.uint64))
    b = _Rng(np.array([7, 99], dtype=np.uint64))
    laws.standard_normal(b, 0)
    with np.errstate(over="ignore"):
        assert [laws.standard_normal(a, 0) for _ in range(5)] == [
            laws.standard_normal.py_func(b, 1) for _ in range(5)
        ]


@pytest.mark.parametrize("fn", [laws.min_jerk, laws.min_jerk.py_func], ids=["compiled", "py"])
def test_minimum_jerk_profile_is_bell_shaped_with_peak_1_875(fn) -> None:
    """s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on [0, 1] (Flash & Hogan 1985): 0 → 1, a symmetric bell of
    speed peaking at 1.875 A/T halfway, clipped outside [0, 1]."""
    tau = np.linspace(0.0, 1.0, 10_001)
    s = np.array([fn(x) for x in tau])
    np.testing.assert_allclose(s, 10 * tau**3 - 15 * tau**4 + 6 * tau**5, atol=1e-15)
    v = np.diff(s) / np.diff(tau)
    assert v.max() == pytest.approx(1.875, rel=1e-6)
    assert tau[np.argmax(v)] == pytest.approx(0.5, abs=2e-4)
    np.testing.assert_allclose(v, v[::-1], atol=1e-9)
    assert (fn(-0.5), fn(1.5)) == (0.0, 1.0)


def test_the_operator_sees_the_gripper_exactly_its_delay_in_frames_late() -> None:
    op = _operators(3, perception_hz=RATE)  # perceives every frame
    c, s = op.constants, op.state
    assert c.every == 1
    delay, R_seen = op.values("delay"), op.values("R_seen")
    # a distinct gripper orientation per frame: a turn of 1 mrad per frame about z
    poses = Rotation.from_rotvec(np.outer(np.arange(200), [0.0, 0.0, 1e-3])).as_matrix()
    intention = np.full(3, -1, dtype=np.int64)
    laws.reset_rows(c, s, np.zeros(3), np.stack([poses[0]] * 3), intention)
    for k in range(1, 200):
        t = np.full(3, k / RATE)
        laws.step_rows(c, s, t, np.stack([poses[k]] * 3), intention, np.ones(3, dtype=bool))
        for b in range(3):
            d = int(delay[b])
            assert d == round(draw_subject(subject_rng(4, b)).feedback_delay_s * RATE)
            np.testing.assert_array_equal(R_seen[b], poses[max(k - d, 0)])


def test_the_key_is_pressed_a_reaction_time_after_the_goal_is_seen() -> None:
    """The goal is displayed from frame 50 on: the operator sees it its delay later, draws a
    key reaction time then, and the toggle flips at the first look at or after it."""
    n = 4
    op = _operators(n, assisted=True)
    c, s = op.constants, op.state
    goal = op.values("goal").copy()
    pending, key_due, toggle = op.values("key_pending"), op.values("key_due"), op.values("toggle")
    tilt = Rotation.from_rotvec([math.radians(40.0), 0.0, 0.0]).as_matrix()
    R0 = np.stack([tilt @ GOALS[g] for g in goal])
    laws.reset_rows(c, s, np.zeros(n), R0, np.full(n, -1, dtype=np.int64))
    seen_at = np.full(n, np.nan)
    due = np.full(n, np.nan)
    flipped = np.full(n, np.nan)
    for k in range(1, 2000):
        shown = goal if k >= 50 else np.full(n, -1, dtype=np.int64)
        laws.step_rows(c, s, np.full(n, k / RATE), R0, shown, np.ones(n, dtype=bool))
        for b in range(n):
            if np.isnan(seen_at[b]) and pending[b]:
                seen_at[b], due[b] = k, key_due[b]
            if np.isnan(flipped[b]) and toggle[b]:
                flipped[b] = k
    every = c.every
    for b in range(n):
        first_look = next(k for k in range(50 + int(op.values("delay")[b]), 2000) if k % every == 0)
        assert seen_at[b] == first_look
        assert 0.1 < due[b] - first_look / RATE < 3.0  # a lognormal choice reaction time
        press = next(k for k in range(first_look, 2000) if k % every == 0 and k / RATE >= due[b])
        assert flipped[b] == press


def test_the_fused_loop_shows_the_operator_only_what_a_user_sees() -> None:
    """In the compiled closed loop the operator's step is given the time, the gripper
    orientation of q_t and the displayed intention, nothing else of the engine's state; and
    no identifier of the laws or the loop names the scaling or the engine's options."""
    import ast
    import inspect

    from preshape.datasets.operator import loop

    for fn in (laws.operator_reset, laws.operator_step):
        params = list(inspect.signature(fn.py_func).parameters)
        assert params == ["c", "s", "b", "t", "R", "intention"]
    tree = ast.parse(inspect.getsource(loop))
    calls = [
        n
        for n in ast.walk(tree)
        if isinstance(n, ast.Call)
        and isinstance(n.func, ast.Name)
        and n.func.id in ("operator_reset", "operator_step")
    ]
    assert len(calls) == 2
    for call in calls:
        args = [ast.unparse(a) for a in call.args]
        assert args == ["oc", "os", "b", "t_s", "Rg[b]", "st.intention[b]"]
    for module in (laws, loop):
        names = {
            n.id for n in ast.walk(ast.parse(inspect.getsource(module))) if isinstance(n, ast.Name)
        }
        names |= {
            n.attr
            for n in ast.walk(ast.parse(inspect.getsource(module)))
            if isinstance(n, ast.Attribute)
        }
        assert not names & {"s_up", "s_down", "scaling_mode", "toward", "EngineConfig", "Engine"}
