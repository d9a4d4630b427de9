"""Rotation helpers: exact against scipy, eq. 10 against the exact rotation vector."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from preshape.model import (
    ModelError,
    exp_map,
    matrix_to_quat,
    quat_to_matrix,
    rotation_increment,
    rotation_vector,
    slerp,
    triad,
)

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = arrays(np.float64, 4, elements=finite).filter(lambda q: np.linalg.norm(q) > 1e-3)
axes = arrays(np.float64, 3, elements=finite).filter(lambda v: np.linalg.norm(v) > 1e-3)


def random_rotations(n: int, seed: int) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_matrix()


def test_quat_to_matrix_equals_scipy_in_ros_order() -> None:
    q = np.random.default_rng(0).normal(size=(7, 5, 4))
    expected = Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(7, 5, 3, 3)
    np.testing.assert_allclose(quat_to_matrix(q), expected, atol=1e-14)


@settings(max_examples=200, deadline=None)
@given(quats)
def test_quaternion_round_trip(q: np.ndarray) -> None:
    q = q / np.linalg.norm(q)
    back = matrix_to_quat(quat_to_matrix(q))
    assert back[3] >= 0.0
    # q and -q are the same rotation; w >= 0 picks one (either, for a half turn with w = 0)
    sign = float(np.sign(q[3])) if abs(q[3]) > 1e-9 else float(np.sign(back @ q))
    np.testing.assert_allclose(back, sign * q, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(back), quat_to_matrix(q), atol=1e-13)


def test_matrix_to_quat_at_half_turns() -> None:
    R = np.stack([np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1, 1])])
    np.testing.assert_allclose(quat_to_matrix(matrix_to_quat(R)), R, atol=1e-15)


def test_rotation_vector_equals_scipy_including_near_zero_and_pi() -> None:
    rng = np.random.default_rng(1)
    R_i = random_rotations(300, 2)
    axis = rng.normal(size=(300, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.concatenate(
        [rng.uniform(0, np.pi, 200), np.full(30, 1e-9), np.pi - np.logspace(-12, -2, 40), [0] * 30]
    )
    rv = axis * angle[:, None]
    R_f = Rotation.from_rotvec(rv).as_matrix() @ R_i
    got = rotation_vector(R_i, R_f)
    # at exactly π, ±axis are both correct: compare the rotations, and the vectors elsewhere
    np.testing.assert_allclose(exp_map(got) @ R_i, R_f, atol=1e-12)
    far = angle < np.pi - 1e-6
    np.testing.assert_allclose(got[far], rv[far], atol=1e-9)
    assert np.all(np.linalg.norm(got, axis=1) <= np.pi + 1e-12)


def test_exp_map_equals_scipy() -> None:
    rv = np.random.default_rng(3).normal(size=(4, 6, 3))
    rv[0, 0] = 1e-10
    rv[0, 1] = 0.0
    expected = Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(4, 6, 3, 3)
    np.testing.assert_allclose(exp_map(rv), expected, atol=1e-14)


def test_eq10_is_exact_rotation_vector_to_third_order() -> None:
    rng = np.random.default_rng(4)
    R_i = random_rotations(50, 5)
    axis = rng.normal(size=(50, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    for theta in (1e-1, 1e-2, 1e-3):
        R_f = exp_map(axis * theta) @ R_i
        err = np.linalg.norm(rotation_increment(R_i, R_f) - rotation_vector(R_i, R_f), axis=1)
        # eq. 10 is sin θ · axis: the error is θ − sin θ ≈ θ³/6
        np.testing.assert_allclose(err, theta - np.sin(theta), rtol=1e-6, atol=1e-15)
        assert np.all(err <= theta**3 / 6 + 1e-15)


def test_eq10_literal_cross_products() -> None:
    R_i, R_f = random_rotations(2, 7)
    n_i, o_i, a_i = R_i.T
    n_f, o_f, a_f = R_f.T
    literal = 0.5 * (np.cross(n_i, n_f) + np.cross(o_i, o_f) + np.cross(a_i, a_f))
    np.testing.assert_allclose(rotation_increment(R_i, R_f), literal, atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(axes)
def test_triad_is_orthonormal_and_right_handed(v: np.ndarray) -> None:
    P = triad(v)
    np.testing.assert_allclose(P.T @ P, np.eye(3), atol=1e-12)
    assert np.linalg.det(P) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(P[:, 0], v / np.linalg.norm(v), atol=1e-15)
    np.testing.assert_allclose(np.cross(P[:, 0], P[:, 1]), P[:, 2], atol=1e-12)


def test_triad_is_continuous_away_from_minus_z_and_defined_there() -> None:
    rng = np.random.default_rng(8)
    v = rng.normal(size=(200, 3))
    v = v[v[:, 2] > -0.5]
    dv = rng.normal(size=v.shape) * 1e-7
    jump = np.abs(triad(v + dv) - triad(v)).max()
    assert jump < 1e-5
    P = triad([0.0, 0.0, -2.0])
    np.testing.assert_allclose(P, [[0, 1, 0], [0, 0, -1], [-1, 0, 0]], atol=1e-15)
    with pytest.raises(ModelError, match="axis"):
        triad([0.0, 0.0, 0.0])


def test_slerp_endpoints_midpoint_and_shorter_arc() -> None:
    q0 = Rotation.from_rotvec([0.0, 0.0, 0.0]).as_quat()
    q1 = Rotation.from_rotvec([0.0, 0.0, 1.2]).as_quat()
    np.testing.assert_allclose(slerp(q0, q1, 0.0), q0, atol=1e-15)
    np.testing.assert_allclose(slerp(q0, q1, 1.0), q1, atol=1e-15)
    mid = Rotation.from_quat(slerp(q0, q1, 0.5)).as_rotvec()
    np.testing.assert_allclose(mid, [0.0, 0.0, 0.6], atol=1e-14)
    # -q1 is the same rotation: slerp must take the shorter arc to it
    np.testing.assert_allclose(
        Rotation.from_quat(slerp(q0, -q1, 0.25)).as_rotvec(), [0, 0, 0.3], atol=1e-14
    )
    ts = np.linspace(0, 1, 5)
    out = slerp(q0, q1, ts)
    assert out.shape == (5, 4)
    np.testing.assert_allclose(Rotation.from_quat(out).as_rotvec()[:, 2], 1.2 * ts, atol=1e-14)
    np.testing.assert_allclose(slerp(q1, q1, 0.3), q1, atol=1e-15)


def test_shapes_are_checked() -> None:
    with pytest.raises(ModelError, match="q"):
        quat_to_matrix(np.zeros((2, 3)))
    with pytest.raises(ModelError, match="non-zero"):
        quat_to_matrix(np.zeros(4))
    with pytest.raises(ModelError, match="R_i"):
        rotation_increment(np.eye(2), np.eye(3))
