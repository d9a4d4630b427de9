"""The scaling law (eqs. 11–13) and the observations (eq. 1)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from preshape.model import ModelError, observations, scale_angular_velocity, triad

vec = arrays(np.float64, 3, elements=st.floats(-10.0, 10.0, allow_nan=False))
nonzero = vec.filter(lambda v: np.linalg.norm(v) > 1e-3)
factor = st.floats(0.0, 5.0, allow_nan=False)


def literal_eqs_11_13(w_i, w_d, s_up, s_down):
    """ω_new through the triad, exactly as the paper writes eqs. 11–13."""
    P = triad(w_d)
    a = [float(w_i @ P[:, k]) for k in range(3)]  # eq. 11
    a_new = [s_up * a[0], s_down * a[1], s_down * a[2]]  # eq. 12
    return sum(a_new[k] * P[:, k] for k in range(3))  # eq. 13


@settings(max_examples=200, deadline=None)
@given(vec, nonzero, factor, factor)
def test_vector_form_equals_literal_triad_form(w_i, w_d, s_up, s_down) -> None:
    got = scale_angular_velocity(w_i, w_d, s_up, s_down)
    np.testing.assert_allclose(got, literal_eqs_11_13(w_i, w_d, s_up, s_down), atol=1e-10)


@settings(max_examples=100, deadline=None)
@given(vec, nonzero)
def test_scaling_with_unit_factors_is_identity(w_i, w_d) -> None:
    np.testing.assert_allclose(scale_angular_velocity(w_i, w_d, 1.0, 1.0), w_i, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(vec, nonzero, factor, factor)
def test_along_component_scaled_up_perpendicular_scaled_down(w_i, w_d, s_up, s_down) -> None:
    p1 = w_d / np.linalg.norm(w_d)
    along = (w_i @ p1) * p1
    perp = w_i - along
    got = scale_angular_velocity(w_i, w_d, s_up, s_down)
    np.testing.assert_allclose(got @ p1, s_up * (w_i @ p1), atol=1e-9)
    np.testing.assert_allclose(got - (got @ p1) * p1, s_down * perp, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(vec, vec, nonzero, st.floats(-3, 3), st.floats(-3, 3))
def test_scaling_is_linear_in_omega_i(u, v, w_d, a, b) -> None:
    lhs = scale_angular_velocity(a * u + b * v, w_d)
    rhs = a * scale_angular_velocity(u, w_d) + b * scale_angular_velocity(v, w_d)
    np.testing.assert_allclose(lhs, rhs, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(vec, nonzero, st.integers(0, 2**31))
def test_scaling_is_rotation_invariant(w_i, w_d, seed) -> None:
    R = Rotation.random(random_state=seed).as_matrix()
    lhs = scale_angular_velocity(R @ w_i, R @ w_d)
    np.testing.assert_allclose(lhs, R @ scale_angular_velocity(w_i, w_d), atol=1e-9)


def test_aligned_falls_back_to_the_input_and_broadcasts() -> None:
    rng = np.random.default_rng(0)
    w_i = rng.normal(size=(5, 7, 3))
    w_d = rng.normal(size=(5, 7, 3))
    w_d[0, 0] = 0.0
    w_d[1, 2] = 1e-12
    out = scale_angular_velocity(w_i, w_d)
    np.testing.assert_array_equal(out[0, 0], w_i[0, 0])
    np.testing.assert_array_equal(out[1, 2], w_i[1, 2])
    for idx in [(2, 3), (4, 6)]:
        np.testing.assert_allclose(out[idx], literal_eqs_11_13(w_i[idx], w_d[idx], 3.0, 0.2))
    single_target = scale_angular_velocity(w_i, w_d[2, 3])
    assert single_target.shape == (5, 7, 3)
    for idx in [(0, 0), (4, 6)]:
        np.testing.assert_allclose(
            single_target[idx], literal_eqs_11_13(w_i[idx], w_d[2, 3], 3.0, 0.2), atol=1e-12
        )


def test_toward_mode_scales_up_only_motion_toward_the_target() -> None:
    w_d = np.array([0.0, 0.0, 2.0])
    toward = np.array([1.0, 0.0, 0.5])
    away = np.array([1.0, 0.0, -0.5])
    np.testing.assert_allclose(scale_angular_velocity(toward, w_d, mode="toward"), [0.2, 0.0, 1.5])
    np.testing.assert_allclose(scale_angular_velocity(away, w_d, mode="toward"), 0.2 * away)
    np.testing.assert_allclose(scale_angular_velocity(away, w_d), [0.2, 0.0, -1.5])
    with pytest.raises(ModelError, match="mode"):
        scale_angular_velocity(away, w_d, mode="other")  # type: ignore[arg-type]


def test_observations_eq1() -> None:
    rng = np.random.default_rng(2)
    R = Rotation.random(24, random_state=3).as_matrix().reshape(2, 3, 4, 3, 3)
    C = rng.normal(size=(5, 3))
    C /= np.linalg.norm(C, axis=1, keepdims=True)
    z = R[..., :, 2]
    obs = observations(z, C)
    assert obs.shape == (2, 3, 4, 5)
    np.testing.assert_allclose(obs, np.einsum("...k,jk->...j", z, C), atol=1e-15)
    assert observations(C[1], C)[1] == pytest.approx(1.0)
    with pytest.raises(ModelError, match="C"):
        observations(z, C[:, :2])
    with pytest.raises(ModelError, match="z"):
        observations(np.zeros(2), C)
