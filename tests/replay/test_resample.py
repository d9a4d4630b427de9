"""Resampling master streams onto the control clock, against analytic motions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from preshape.replay.errors import ReplayError
from preshape.replay.resample import control_clock, resample_hold, resample_linear, resample_slerp


def analytic_rotation(t: np.ndarray) -> Rotation:
    """A smooth motion whose axis keeps changing: Rz(0.8 t) · Rx(0.5 sin 2t) · Ry(0.3 t)."""
    return (
        Rotation.from_euler("z", (0.8 * t)[:, None])
        * Rotation.from_euler("x", (0.5 * np.sin(2 * t))[:, None])
        * Rotation.from_euler("y", (0.3 * t)[:, None])
    )


def test_slerp_of_a_100_hz_stream_onto_450_hz_matches_the_analytic_rotation() -> None:
    t_dst = control_clock(0.0, 3.0, 450.0)
    errors = {}
    for rate in (100.0, 200.0):
        t_src = np.arange(0, int(3 * rate) + 1) / rate
        q_src = analytic_rotation(t_src).as_quat()  # scipy and ROS share (x, y, z, w)
        q = resample_slerp(t_src, q_src, t_dst, name="/omni/pose")
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
        errors[rate] = (Rotation.from_quat(q) * analytic_rotation(t_dst).inv()).magnitude().max()
    # Slerp is second-order accurate: error ≲ ⅛ dt² |angular acceleration| (≈ 3 rad/s² here),
    # far below what holding the last sample would give (≈ ½ dt |ω| ≈ 5e-3 rad).
    assert errors[100.0] < 5e-5
    assert 3.0 < errors[100.0] / errors[200.0] < 5.0


def test_slerp_about_a_fixed_axis_at_constant_rate_is_exact() -> None:
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    t_src = np.arange(0, 101) / 100.0
    q_src = Rotation.from_rotvec(np.outer(2.5 * t_src, axis)).as_quat()
    t_dst = control_clock(0.0, 1.0, 450.0)
    q = resample_slerp(t_src, q_src, t_dst)
    ref = Rotation.from_rotvec(np.outer(2.5 * t_dst, axis))
    assert (Rotation.from_quat(q) * ref.inv()).magnitude().max() < 1e-12


def test_slerp_returns_the_samples_exactly_at_their_instants() -> None:
    rng = np.random.default_rng(0)
    t_src = np.cumsum(rng.uniform(0.5e-3, 2e-3, 40))
    q_src = Rotation.random(40, random_state=1).as_quat()
    q_src[::3] *= -1.0  # either sign of a quaternion is a valid sample
    q = resample_slerp(t_src, q_src, t_src)
    np.testing.assert_array_equal(q, q_src / np.linalg.norm(q_src, axis=1, keepdims=True))


def test_linear_positions_and_the_ends_of_the_span() -> None:
    t_src = np.arange(0, 11) / 100.0
    p_src = np.stack([1.0 + 2.0 * t_src, -3.0 * t_src, np.full_like(t_src, 0.5)], axis=1)
    t_dst = np.array([-0.05, 0.0, 0.013, 0.0555, 0.1, 0.2])
    p = resample_linear(t_src, p_src, t_dst, name="/omni/pose")
    tc = np.clip(t_dst, 0.0, 0.1)  # held at the ends, never extrapolated
    np.testing.assert_allclose(
        p, np.stack([1 + 2 * tc, -3 * tc, np.full_like(tc, 0.5)], 1), atol=1e-15
    )
    np.testing.assert_array_equal(resample_linear(t_src, p_src, t_src), p_src)


def test_booleans_are_sampled_and_held() -> None:
    t_src = np.array([0.0, 0.010, 0.020, 0.030])
    clutch = np.array([False, True, True, False])
    t_dst = np.array([-1.0, 0.0, 0.0099, 0.010, 0.015, 0.0299, 0.030, 1.0])
    held = resample_hold(t_src, clutch, t_dst, name="/omni/buttons")
    assert held.dtype == np.bool_
    np.testing.assert_array_equal(held, [False, False, False, True, True, True, False, False])


@pytest.mark.parametrize("func", [resample_linear, resample_hold])
def test_non_increasing_timestamps_name_the_stream(func) -> None:
    t_src = np.array([0.0, 0.01, 0.01, 0.02])
    with pytest.raises(ReplayError, match=r"/omni/buttons: timestamps must be strictly"):
        func(t_src, np.zeros((4, 3)), np.array([0.005]), name="/omni/buttons")


def test_slerp_rejects_bad_streams() -> None:
    with pytest.raises(ReplayError, match=r"/omni/pose: timestamps must be strictly"):
        resample_slerp([0.0, -0.01], np.tile([0, 0, 0, 1.0], (2, 1)), [0.0], name="/omni/pose")
    with pytest.raises(ReplayError, match=r"/omni/pose: 3 timestamps for 2 samples"):
        resample_slerp([0.0, 0.1, 0.2], np.tile([0, 0, 0, 1.0], (2, 1)), [0.0], name="/omni/pose")
    with pytest.raises(ReplayError, match=r"shape \(T, 4\)"):
        resample_slerp([0.0, 0.1], np.zeros((2, 3)), [0.0], name="/omni/pose")
    with pytest.raises(ReplayError, match=r"/omni/pose: quaternions must be numbers"):
        resample_slerp([0.0, 0.1], [["a"] * 4] * 2, [0.0], name="/omni/pose")
    with pytest.raises(ReplayError, match=r"/omni/pose: timestamps must be numbers"):
        resample_linear(["0", "x"], np.zeros((2, 3)), [0.0], name="/omni/pose")


@settings(max_examples=30, deadline=None)
@given(
    rate=st.sampled_from([100.0, 450.0, 1000.0]),
    t0=st.floats(-100.0, 1e5),
    duration=st.floats(0.0, 30.0),
)
def test_control_clock_is_indexed_not_accumulated(rate: float, t0: float, duration: float) -> None:
    t = control_clock(t0, t0 + duration, rate)
    assert t[0] == t0
    assert t[-1] <= t0 + duration + 1e-9
    assert t[-1] + 1.0 / rate > t0 + duration - 1e-9
    np.testing.assert_array_equal(t, t0 + np.arange(t.size) / rate)


def test_one_sample_streams_are_held() -> None:
    q = resample_slerp([0.5], [[0.0, 0.0, 0.0, 2.0]], [0.0, 1.0])
    np.testing.assert_array_equal(q, [[0, 0, 0, 1.0], [0, 0, 0, 1.0]])
    np.testing.assert_array_equal(
        resample_linear([0.5], [[1.0, 2.0]], [0.0, 1.0]), [[1.0, 2.0], [1.0, 2.0]]
    )
