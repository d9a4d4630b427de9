"""The kinematic USF WMRA (DESIGN §3.3) against independent references: a plain 4×4 DH product,
finite differences, numpy's dense linear algebra, and properties of the resolved-rate law."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from preshape.replay.errors import ReplayError
from preshape.replay.wmra import WMRA, StepInfo

# The tables as DESIGN §3.3 prints them, copied here so the module is checked against the text.
DESIGN_D_MM = {
    "2014": [120.4, 134.25, 503.345, 133.2, 386.658, -23.5, 377.5],
    "2010": [102.0, 133.0, 502.0, 90.0, 375.0, 0.0, 304.0],
}
DESIGN_ALPHA_DEG = [-90, 90, -90, 90, -90, 90, -90]
DT = 1.0 / 450.0


def naive_dh_frames(q: np.ndarray, table: str) -> list[np.ndarray]:
    """Frames 0..7 of one q by the textbook product T_i = Rx(α) Tx(a) Rz(θ) Tz(d), a = 0."""

    def rx(a: float) -> np.ndarray:
        c, s = np.cos(a), np.sin(a)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    def rz(a: float) -> np.ndarray:
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def tz(d: float) -> np.ndarray:
        T = np.eye(4)
        T[2, 3] = d
        return T

    frames = [np.eye(4)]
    for alpha, theta, d in zip(np.deg2rad(DESIGN_ALPHA_DEG), q, DESIGN_D_MM[table], strict=True):
        frames.append(frames[-1] @ rx(alpha) @ rz(theta) @ tz(d))
    return frames


def random_q(arm: WMRA, rng: np.random.Generator, n: int, margin: float = 0.05) -> np.ndarray:
    lo = arm.q_min + margin
    hi = arm.q_max - margin
    return rng.uniform(lo, hi, size=(n, 7))


@pytest.fixture(params=["2014", "2010"])
def arm(request: pytest.FixtureRequest) -> WMRA:
    return WMRA(request.param)


def test_ready_pose_tool_frame_is_the_design_value() -> None:
    arm = WMRA("2014")
    np.testing.assert_allclose(np.rad2deg(arm.ready_pose), [90, 90, 0, 90, 90, 60, 0])
    T = arm.fk(arm.ready_pose)
    R = np.array([[-0.5, 0, 0.866], [-0.866, 0, -0.5], [0, -1, 0]])
    np.testing.assert_allclose(T[:3, :3], R, atol=5e-4)
    np.testing.assert_allclose(T[:3, 3], [594.37, -455.01, 479.85], atol=0.01)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_joint_limits_are_those_of_each_tables_code() -> None:
    arm = WMRA()  # DESIGN §3.3 (2014 code)
    np.testing.assert_allclose(np.rad2deg(arm.q_min), [-10, -15, -170, -170, -170, -90, -200])
    np.testing.assert_allclose(np.rad2deg(arm.q_max), [200, 120, 170, 170, 170, 90, 200])
    old = WMRA("2010")  # Master_Program test2/Jlimit.cpp
    np.testing.assert_allclose(np.rad2deg(old.q_min), [-170, -45, -170, -170, -170, -79, -200])
    np.testing.assert_allclose(np.rad2deg(old.q_max), [170, 170, 170, 270, 170, 79, 200])
    for a in (arm, old):
        assert np.all((a.q_min < a.ready_pose) & (a.ready_pose < a.q_max))


def test_fk_and_link_frames_equal_the_plain_dh_product(arm: WMRA) -> None:
    rng = np.random.default_rng(3)
    q = rng.uniform(-4.0, 4.0, size=(2, 5, 7))  # any angles: the kinematics do not clip
    T = arm.fk(q)
    L = arm.link_frames(q)
    assert T.shape == (2, 5, 4, 4)
    assert L.shape == (2, 5, 8, 4, 4)
    for idx in np.ndindex(2, 5):
        ref = naive_dh_frames(q[idx], arm.table)
        np.testing.assert_allclose(T[idx], ref[-1], atol=1e-9, rtol=0)
        for k in range(8):
            np.testing.assert_allclose(L[idx][k], ref[k], atol=1e-9, rtol=0)
    single = arm.fk(q[1, 2])
    assert single.shape == (4, 4)
    np.testing.assert_array_equal(single, T[1, 2])


def test_jacobian_matches_central_differences_of_fk(arm: WMRA) -> None:
    rng = np.random.default_rng(11)
    q = random_q(arm, rng, 20)
    J = arm.jacobian(q)
    h = 1e-6
    J_fd = np.empty_like(J)
    for k in range(7):
        dq = np.zeros(7)
        dq[k] = h
        Tp, Tm = arm.fk(q + dq), arm.fk(q - dq)
        J_fd[:, :3, k] = (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h)
        # Base-frame angular velocity: the rotation vector of R(q+h) R(q−h)ᵀ over 2h.
        dR = Tp[:, :3, :3] @ np.swapaxes(Tm[:, :3, :3], 1, 2)
        J_fd[:, 3:, k] = Rotation.from_matrix(dR).as_rotvec() / (2 * h)
    np.testing.assert_allclose(J[:, :3], J_fd[:, :3], atol=1e-5)  # mm per rad
    np.testing.assert_allclose(J[:, 3:], J_fd[:, 3:], atol=1e-8)
    T2, J2 = arm.fk_jacobian(q)
    np.testing.assert_array_equal(J2, J)
    np.testing.assert_allclose(T2, arm.fk(q), atol=1e-9, rtol=0)


def test_manipulability_is_sqrt_det_j_jt(arm: WMRA) -> None:
    rng = np.random.default_rng(5)
    q = random_q(arm, rng, 30)
    J = arm.jacobian(q)
    ref = np.sqrt(np.linalg.det(J @ np.swapaxes(J, 1, 2)))
    np.testing.assert_allclose(arm.manipulability(q), ref, rtol=1e-9)


def test_stretched_arm_is_singular() -> None:
    arm = WMRA()
    q0 = np.zeros(7)  # inside the limits; joints 1/3, 3/5, 5/7 share axes
    assert arm.manipulability(q0) < 1e-6 * arm.w0
    assert np.linalg.matrix_rank(arm.jacobian(q0), tol=1e-6) < 6


def reference_step(arm: WMRA, q: np.ndarray, xdot: np.ndarray, weighted: np.ndarray):
    """The law of DESIGN §3.3 with dense numpy algebra, for one q and given weighted joints."""
    J = arm.jacobian(q)
    u, v = arm.q_max - q, q - arm.q_min
    grad = (
        0.25 * (arm.q_max - arm.q_min) ** 2 * np.abs(2 * q - arm.q_max - arm.q_min) / (u * v) ** 2
    )
    W_inv = np.diag(1.0 / np.where(weighted, 1.0 + grad, 1.0))
    A = J @ W_inv @ J.T
    w = np.sqrt(np.linalg.det(A))
    lam2 = arm.k0 * (1 - w / arm.w0) ** 2 if w < arm.w0 else 0.0
    qdot = W_inv @ J.T @ np.linalg.solve(A + lam2 * np.eye(6), xdot)
    peak = np.abs(qdot).max()
    if peak > arm.qdot_max:
        qdot *= arm.qdot_max / peak
    return qdot, lam2, w


def test_step_is_the_weighted_damped_least_norm_solution(arm: WMRA) -> None:
    rng = np.random.default_rng(7)
    q = random_q(arm, rng, 40, margin=0.3)
    # Some poses near the stretched singularity so that damping is exercised too.
    q[:8] = rng.normal(0.0, 0.05, size=(8, 7)) + np.deg2rad([20, 0, 0, 0, 0, 0, 0])
    xdot = np.concatenate([rng.normal(0, 30, (40, 3)), rng.normal(0, 0.1, (40, 3))], axis=1)
    grad_prev = rng.uniform(0, 2, size=(40, 7)) * arm.limit_gradient(q).__abs__()
    q_new, info = arm.step(q, xdot, DT, grad_prev=grad_prev)
    assert isinstance(info, StepInfo)
    weighted = np.abs(arm.limit_gradient(q)) >= grad_prev
    np.testing.assert_array_equal(info.weights > 1.0, weighted)
    assert (info.damping > 0).sum() >= 4
    for b in range(40):
        qdot, lam2, w = reference_step(arm, q[b], xdot[b], weighted[b])
        np.testing.assert_allclose(info.damping[b], lam2, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(info.manipulability[b], w, rtol=1e-7)
        qdot[info.clamped[b]] = 0.0
        np.testing.assert_allclose(info.qdot[b], qdot, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(q_new, q + info.qdot * DT, rtol=0, atol=1e-15)


def test_damping_is_zero_above_w0_and_positive_below() -> None:
    arm = WMRA()
    rng = np.random.default_rng(2)
    q = np.concatenate([random_q(arm, rng, 200), rng.normal(0, 0.2, (50, 7)) + 0.3])
    _, info = arm.step(q, np.ones((250, 6)), DT)
    above = info.manipulability >= arm.w0
    assert above.any()
    assert (~above).any()
    np.testing.assert_array_equal(info.damping[above], 0.0)
    assert np.all(info.damping[~above] > 0.0)
    expected = arm.k0 * (1 - info.manipulability[~above] / arm.w0) ** 2
    np.testing.assert_allclose(info.damping[~above], expected, rtol=1e-12)


def test_weights_switch_on_only_while_moving_toward_a_limit() -> None:
    arm = WMRA()
    q = arm.ready_pose.copy()
    q[2] = np.deg2rad(150.0)  # joint 3 near its upper limit (170°)
    grad_here = np.abs(arm.limit_gradient(q))
    toward = q.copy()
    toward[2] -= 1e-3  # the previous q was further from the limit: |∂H/∂q| grew
    away = q.copy()
    away[2] += 1e-3
    _, info_toward = arm.step(q, np.zeros(6), DT, grad_prev=np.abs(arm.limit_gradient(toward)))
    _, info_away = arm.step(q, np.zeros(6), DT, grad_prev=np.abs(arm.limit_gradient(away)))
    _, info_first = arm.step(q, np.zeros(6), DT)
    assert info_toward.weights[2] == pytest.approx(1.0 + grad_here[2])
    assert info_away.weights[2] == 1.0
    np.testing.assert_allclose(info_first.weights, 1.0 + grad_here)  # USF start: all weighted
    np.testing.assert_array_equal(info_first.grad_abs, grad_here)


@pytest.mark.parametrize("table", ["2014", "2010"])
def test_kernel_constants_are_the_arms(table: str) -> None:
    arm = WMRA(table, rate_clamp="per_joint", qdot_max=0.5)
    k = arm.kernel_constants()
    assert (k.w0, k.k0, k.qdot_max, k.per_joint) == (arm.w0, arm.k0, 0.5, True)
    assert WMRA(table).kernel_constants().per_joint is False
    np.testing.assert_array_equal(k.table[0], arm.d_mm)
    np.testing.assert_array_equal(k.table[4], arm.q_min)
    np.testing.assert_array_equal(k.table[5], arm.q_max)
    np.testing.assert_array_equal(k.table[6], 0.25 * (arm.q_max - arm.q_min) ** 2)
    assert k.table.flags.c_contiguous


def test_rate_clamp_scales_the_whole_vector_or_each_joint() -> None:
    rng = np.random.default_rng(9)
    q = random_q(WMRA(), rng, 20, margin=0.5)
    xdot = np.concatenate([rng.normal(0, 2e4, (20, 3)), rng.normal(0, 30, (20, 3))], axis=1)
    scaled = WMRA()
    per_joint = WMRA(rate_clamp="per_joint")
    unclamped = WMRA(qdot_max=1e9)
    _, a = scaled.step(q, xdot, DT)
    _, b = per_joint.step(q, xdot, DT)
    _, c = unclamped.step(q, xdot, DT)
    assert np.all(np.abs(c.qdot).max(axis=1) > 0.9)
    np.testing.assert_allclose(np.abs(a.qdot).max(axis=1), 0.9, rtol=1e-12)
    # Scaling keeps the direction of the unclamped solution ...
    direction = c.qdot / np.linalg.norm(c.qdot, axis=1, keepdims=True)
    np.testing.assert_allclose(a.qdot / np.linalg.norm(a.qdot, axis=1, keepdims=True), direction)
    # ... saturating each joint does not.
    np.testing.assert_allclose(b.qdot, np.clip(c.qdot, -0.9, 0.9), rtol=1e-12)


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    v_mm_s=st.floats(10.0, 2000.0),
    w_rad_s=st.floats(0.05, 3.0),
    table=st.sampled_from(["2014", "2010"]),
)
def test_joint_limits_are_never_crossed(
    seed: int, v_mm_s: float, w_rad_s: float, table: str
) -> None:
    arm = WMRA(table)
    rng = np.random.default_rng(seed)
    B, T = 24, 300
    q = random_q(arm, rng, B, margin=0.02)
    # Commands held for a while, so joints really run into their limits.
    cmd = np.concatenate([rng.normal(0, v_mm_s, (B, 3)), rng.normal(0, w_rad_s, (B, 3))], axis=1)
    grad_prev = None
    for t in range(T):
        if t % 50 == 0:
            cmd = np.concatenate(
                [rng.normal(0, v_mm_s, (B, 3)), rng.normal(0, w_rad_s, (B, 3))], axis=1
            )
        q_new, info = arm.step(q, cmd, DT, grad_prev=grad_prev)
        assert np.all(np.isfinite(q_new))
        assert np.all(q_new > arm.q_min)
        assert np.all(q_new < arm.q_max)
        assert np.all(np.abs(info.qdot) <= arm.qdot_max * (1 + 1e-12))
        np.testing.assert_array_equal(info.qdot[info.clamped], 0.0)
        q, grad_prev = q_new, info.grad_abs


def test_a_joint_at_a_limit_may_leave_it_but_not_cross_it() -> None:
    arm = WMRA()
    q = arm.ready_pose.copy()
    q[2] = arm.q_max[2]
    rng = np.random.default_rng(1)
    saw_inward = False
    for _ in range(200):
        xdot = np.concatenate([rng.normal(0, 200, 3), rng.normal(0, 0.5, 3)])
        q_new, info = arm.step(q, xdot, DT)
        assert arm.q_min[2] <= q_new[2] <= arm.q_max[2]
        if q[2] == arm.q_max[2] and info.qdot[2] < 0:
            saw_inward = True
        q = q_new
    assert saw_inward


def test_step_at_a_singular_pose_stays_finite_and_small() -> None:
    arm = WMRA()
    q = np.zeros(7)  # stretched arm, manipulability 0
    xdot = np.array([100.0, -50.0, 80.0, 0.2, -0.1, 0.3])
    q_new, info = arm.step(q, xdot, DT)
    assert np.all(np.isfinite(q_new))
    assert info.manipulability < 1e-6 * arm.w0
    assert info.damping == pytest.approx(arm.k0, rel=1e-6)
    assert np.all(np.abs(info.qdot) <= arm.qdot_max)
    assert np.abs(q_new - q).max() <= arm.qdot_max * DT
    # The damped step does not blow up as the commanded speed grows: it is linear in ẋ.
    _, info_small = arm.step(q, 1e-3 * xdot, DT)
    np.testing.assert_allclose(info_small.qdot, 1e-3 * info.qdot, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("table", ["2014", "2010"])
def test_tracking_a_reachable_target_converges(table: str) -> None:
    arm = WMRA(table)
    rng = np.random.default_rng(4)
    q_target = arm.ready_pose + rng.normal(0, 0.25, 7)
    T_target = arm.fk(q_target)
    q = arm.ready_pose.copy()
    grad_prev = None
    gain = 4.0  # 1/s
    for _ in range(3000):
        T = arm.fk(q)
        dp = T_target[:3, 3] - T[:3, 3]
        # Orientation error as a base-frame rotation vector (eq. 10 is its small-angle form).
        dth = Rotation.from_matrix(T_target[:3, :3] @ T[:3, :3].T).as_rotvec()
        q, info = arm.step(q, gain * np.concatenate([dp, dth]), DT, grad_prev=grad_prev)
        grad_prev = info.grad_abs
    T = arm.fk(q)
    assert np.linalg.norm(T[:3, 3] - T_target[:3, 3]) < 0.1  # mm
    err = Rotation.from_matrix(T_target[:3, :3] @ T[:3, :3].T).magnitude()
    assert err < 1e-3


def test_batched_step_is_bit_identical_to_looped() -> None:
    arm = WMRA()
    rng = np.random.default_rng(12)
    B = 41
    q = random_q(arm, rng, B, margin=0.01)
    q[:5] = rng.normal(0, 0.05, (5, 7)) + 0.1  # damped rows mixed in with undamped ones
    xdot = np.concatenate([rng.normal(0, 300, (B, 3)), rng.normal(0, 1, (B, 3))], axis=1)
    grad_prev = np.abs(arm.limit_gradient(q)) * rng.uniform(0.5, 1.5, (B, 7))
    q_new, info = arm.step(q, xdot, DT, grad_prev=grad_prev)
    assert (info.damping > 0).any()
    assert (info.damping == 0).any()
    for b in range(B):
        q1, i1 = arm.step(q[b], xdot[b], DT, grad_prev=grad_prev[b])
        np.testing.assert_array_equal(q1, q_new[b])
        for field in ("weights", "damping", "clamped", "manipulability", "qdot", "grad_abs"):
            np.testing.assert_array_equal(getattr(i1, field), getattr(info, field)[b])
    # Another leading shape and a sub-batch give the same rows too.
    q2, i2 = arm.step(
        q[:40].reshape(4, 10, 7),
        xdot[:40].reshape(4, 10, 6),
        DT,
        grad_prev=grad_prev[:40].reshape(4, 10, 7),
    )
    np.testing.assert_array_equal(q2.reshape(40, 7), q_new[:40])
    np.testing.assert_array_equal(i2.damping.reshape(40), info.damping[:40])
    np.testing.assert_array_equal(arm.jacobian(q)[7], arm.jacobian(q[7]))
    np.testing.assert_array_equal(arm.fk(q)[7], arm.fk(q[7]))


def test_results_do_not_alias_the_workspace() -> None:
    arm = WMRA()
    rng = np.random.default_rng(0)
    q = random_q(arm, rng, 3)
    J = arm.jacobian(q)
    J_copy = J.copy()
    T = arm.fk(q)
    arm.jacobian(random_q(arm, rng, 3))
    arm.step(random_q(arm, rng, 3), np.ones((3, 6)), DT)
    np.testing.assert_array_equal(J, J_copy)
    np.testing.assert_array_equal(T, arm.fk(q))


def test_bad_inputs_raise_replay_errors() -> None:
    with pytest.raises(ReplayError, match="table '1999'"):
        WMRA("1999")
    with pytest.raises(ReplayError, match="rate_clamp"):
        WMRA(rate_clamp="none")  # type: ignore[arg-type]
    arm = WMRA()
    with pytest.raises(ReplayError, match=r"q: expected shape \(\.\.\., 7\)"):
        arm.fk(np.zeros(6))
    with pytest.raises(ReplayError, match="xdot"):
        arm.step(np.zeros((2, 7)), np.zeros((3, 6)), DT)
    with pytest.raises(ReplayError, match="dt"):
        arm.step(np.zeros(7), np.zeros(6), 0.0)
    with pytest.raises(ReplayError, match="grad_prev"):
        arm.step(np.zeros(7), np.zeros(6), DT, grad_prev=np.zeros(6))


def test_batch_last_step_equals_step() -> None:
    arm = WMRA()
    rng = np.random.default_rng(21)
    q = random_q(arm, rng, 16)
    q[:3] = rng.normal(0, 0.05, (3, 7)) + 0.1
    xdot = np.concatenate([rng.normal(0, 300, (16, 3)), rng.normal(0, 1, (16, 3))], axis=1)
    g = np.abs(arm.limit_gradient(q)) * rng.uniform(0.5, 1.5, (16, 7))
    q1, i1 = arm.step(q, xdot, DT, grad_prev=g)
    q2, i2 = arm.step_batch_last(q.T.copy(), xdot.T.copy(), DT, grad_prev=g.T.copy())
    np.testing.assert_array_equal(q2.T, q1)
    np.testing.assert_array_equal(i2.qdot.T, i1.qdot)
    np.testing.assert_array_equal(i2.damping, i1.damping)
    with pytest.raises(ReplayError, match=r"expected shape \(7, B\)"):
        arm.step_batch_last(q, xdot.T, DT)


def test_pose_then_step_reuses_the_chain_only_for_the_same_angles() -> None:
    arm = WMRA()
    fresh = WMRA()
    rng = np.random.default_rng(22)
    q = random_q(arm, rng, 12).T.copy()
    q_other = random_q(arm, rng, 12).T.copy()
    xdot = np.concatenate([rng.normal(0, 300, (3, 12)), rng.normal(0, 1, (3, 12))])
    R, p = arm.pose_batch_last(q)
    T = fresh.fk(q.T)
    np.testing.assert_array_equal(R, T[:, :3, :3])
    np.testing.assert_array_equal(p, T[:, :3, 3])
    np.testing.assert_array_equal(fresh.link_frames(q.T)[:, -1], T)
    ref_q, ref_info = fresh.step_batch_last(q, xdot, DT)
    got_q, got_info = arm.step_batch_last(q, xdot, DT)  # reuses the chain of pose_batch_last
    np.testing.assert_array_equal(got_q, ref_q)
    np.testing.assert_array_equal(got_info.qdot, ref_info.qdot)
    # A pose of other angles, or another kinematics call in between, is never reused.
    arm.pose_batch_last(q)
    np.testing.assert_array_equal(
        arm.step_batch_last(q_other, xdot, DT)[0], fresh.step_batch_last(q_other, xdot, DT)[0]
    )
    arm.pose_batch_last(q)
    arm.jacobian(q_other.T)
    q_mutated = q.copy()
    np.testing.assert_array_equal(arm.step_batch_last(q_mutated, xdot, DT)[0], ref_q)
    arm.pose_batch_last(q_mutated)
    q_mutated[3, 5] += 0.1  # changed in place after the pose: the values are compared
    np.testing.assert_array_equal(
        arm.step_batch_last(q_mutated, xdot, DT)[0], fresh.step_batch_last(q_mutated, xdot, DT)[0]
    )


@pytest.mark.parametrize("n_damped", [2, 25])
def test_damped_rows_give_the_same_bits_whichever_rows_share_the_batch(n_damped: int) -> None:
    """Few damped rows are re-solved alone, many with the whole batch: both match B = 1."""
    arm = WMRA()
    rng = np.random.default_rng(30 + n_damped)
    B = 30
    q = random_q(arm, rng, B, margin=0.2)
    q[:n_damped] = rng.normal(0, 0.05, (n_damped, 7)) + 0.1
    xdot = np.concatenate([rng.normal(0, 300, (B, 3)), rng.normal(0, 1, (B, 3))], axis=1)
    q_new, info = arm.step(q, xdot, DT)
    assert (info.damping > 0).sum() >= n_damped
    for b in range(B):
        q1, i1 = arm.step(q[b], xdot[b], DT)
        np.testing.assert_array_equal(q1, q_new[b])
        np.testing.assert_array_equal(i1.qdot, info.qdot[b])
