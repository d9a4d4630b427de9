"""Rotation helpers: quaternions, the paper's rotation increment (eq. 10), exact logs and exps.

Conventions (docs/contracts.md): quaternions are ROS order (x, y, z, w); rotation matrices act
on column vectors and map body to base (base ← body), so their columns are the body axes
n, o, a in the base frame (eq. 9). Every function accepts any leading shape and broadcasts.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.model.arrays import as_float_array
from preshape.model.errors import ModelError

__all__ = [
    "exp_map",
    "matrix_to_quat",
    "quat_to_matrix",
    "rotation_increment",
    "rotation_vector",
    "slerp",
    "triad",
]

Array = NDArray[np.float64]

#: below this angle (rad) θ/sin θ and sin θ/θ use their Taylor series.
_SMALL_ANGLE = 1e-4
#: above π minus this (rad) the rotation axis is read from the symmetric part of R.
_NEAR_PI = 1e-3


def _as_float(x: ArrayLike, last: tuple[int, ...], name: str) -> Array:
    a = as_float_array(x, name)
    if a.shape[a.ndim - len(last) :] != last:
        raise ModelError(
            f"{name}: expected shape (..., {', '.join(map(str, last))}), got {a.shape}"
        )
    return a


def quat_to_matrix(q: ArrayLike) -> Array:
    """Rotation matrices of quaternions (x, y, z, w); the quaternion is normalised first.

    Args:
        q: (..., 4) quaternions, ROS order. Logged quaternions are often not exactly unit.

    Returns:
        (..., 3, 3) rotation matrices.

    Raises:
        ModelError: wrong shape, or a quaternion of zero norm.
    """
    q = _as_float(q, (4,), "q")
    x0, y0, z0, w0 = np.moveaxis(q, -1, 0)
    # the norm's sum written out in one order: a numpy reduction associates it by memory
    # layout, and the compiled closed loop (replay.kernel) repeats these operations bit for bit
    norm = np.sqrt(x0 * x0 + y0 * y0 + z0 * z0 + w0 * w0)
    if np.any(norm == 0.0) or not np.all(np.isfinite(norm)):
        raise ModelError("q: quaternions must be finite and non-zero")
    x, y, z, w = x0 / norm, y0 / norm, z0 / norm, w0 / norm
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[..., 0, 1] = 2.0 * (x * y - z * w)
    R[..., 0, 2] = 2.0 * (x * z + y * w)
    R[..., 1, 0] = 2.0 * (x * y + z * w)
    R[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[..., 1, 2] = 2.0 * (y * z - x * w)
    R[..., 2, 0] = 2.0 * (x * z - y * w)
    R[..., 2, 1] = 2.0 * (y * z + x * w)
    R[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return R


def matrix_to_quat(R: ArrayLike) -> Array:
    """Unit quaternions (x, y, z, w) of rotation matrices, with w ≥ 0 (a canonical sign).

    Shepperd's method: the largest of the four squared components is computed from the trace
    or a diagonal entry, so the result stays accurate at every angle including π.

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 4) quaternions in ROS order. For a half turn (w = 0) q and −q are both
        canonical; the sign of the branch that computed it is kept (deterministic).
    """
    R = _as_float(R, (3, 3), "R")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # 4·q_k² for k = w, x, y, z
    cand = np.stack(
        [
            1.0 + m00 + m11 + m22,
            1.0 + m00 - m11 - m22,
            1.0 - m00 + m11 - m22,
            1.0 - m00 - m11 + m22,
        ],
        axis=-1,
    )
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], axis=-1)[..., 0], 1e-300))
    d21 = R[..., 2, 1] - R[..., 1, 2]
    d02 = R[..., 0, 2] - R[..., 2, 0]
    d10 = R[..., 1, 0] - R[..., 0, 1]
    s01 = R[..., 0, 1] + R[..., 1, 0]
    s02 = R[..., 0, 2] + R[..., 2, 0]
    s12 = R[..., 1, 2] + R[..., 2, 1]
    # rows: (x, y, z, w) * 2s for each choice of the largest component
    options = np.stack(
        [
            np.stack([d21, d02, d10, s * s], axis=-1),  # w largest
            np.stack([s * s, s01, s02, d21], axis=-1),  # x largest
            np.stack([s01, s * s, s12, d02], axis=-1),  # y largest
            np.stack([s02, s12, s * s, d10], axis=-1),  # z largest
        ],
        axis=-2,
    )
    q = np.take_along_axis(options, k[..., None, None], axis=-2)[..., 0, :] / (2.0 * s[..., None])
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0.0, -q, q)


def rotation_increment(R_i: ArrayLike, R_f: ArrayLike) -> Array:
    """The paper's angular displacement from R_i to R_f in the base frame (eq. 10).

    ω = ½ (n_i × n_f + o_i × o_f + a_i × a_f) with n, o, a the columns of R. It equals
    sin θ · axis of R_f R_iᵀ, so it matches the exact rotation vector to O(θ³).

    Args:
        R_i: (..., 3, 3) initial orientations.
        R_f: (..., 3, 3) final orientations (broadcast against R_i).

    Returns:
        (..., 3) increment in the base frame (divide by dt for an angular velocity).
    """
    R_i = _as_float(R_i, (3, 3), "R_i")
    R_f = _as_float(R_f, (3, 3), "R_f")
    # eq. 10: cross products of matching columns, summed over the three axes
    return 0.5 * np.cross(R_i, R_f, axisa=-2, axisb=-2, axisc=-1).sum(axis=-2)


def _vee_skew(R: Array) -> Array:
    """½ (R − Rᵀ)^∨ = sin θ · axis."""
    return 0.5 * np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )


def rotation_vector(R_i: ArrayLike, R_f: ArrayLike) -> Array:
    """Exact rotation vector θ·axis of R_f R_iᵀ (base frame): the log map.

    Robust at both ends: near 0, θ/sin θ uses its series; near π the axis comes from the
    symmetric part (R + Rᵀ)/2 − cos θ I = (1 − cos θ) a aᵀ, its sign from the skew part (at
    exactly π, where either sign is correct, the largest component is made positive).

    Args:
        R_i: (..., 3, 3) initial orientations.
        R_f: (..., 3, 3) final orientations.

    Returns:
        (..., 3) rotation vectors with norm in [0, π].
    """
    R_i = _as_float(R_i, (3, 3), "R_i")
    R_f = _as_float(R_f, (3, 3), "R_f")
    R = R_f @ np.swapaxes(R_i, -1, -2)
    v = _vee_skew(R)
    s = np.linalg.norm(v, axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    theta = np.arctan2(s, c)
    safe_s = np.where(s > 0.0, s, 1.0)
    factor = np.where(theta < _SMALL_ANGLE, 1.0 + theta * theta / 6.0, theta / safe_s)
    out = factor[..., None] * v
    near_pi = theta > np.pi - _NEAR_PI
    if np.any(near_pi):
        Rn, vn, thn, cn = R[near_pi], v[near_pi], theta[near_pi], c[near_pi]
        S = 0.5 * (Rn + np.swapaxes(Rn, -1, -2)) - cn[:, None, None] * np.eye(3)
        col = np.argmax(np.diagonal(S, axis1=-2, axis2=-1), axis=-1)
        a = np.take_along_axis(S, col[:, None, None], axis=-1)[..., 0]
        a /= np.linalg.norm(a, axis=-1, keepdims=True)
        dot = np.sum(a * vn, axis=-1)
        big = np.take_along_axis(a, np.argmax(np.abs(a), axis=-1)[:, None], axis=-1)[:, 0]
        sign = np.where(dot != 0.0, np.sign(dot), np.sign(big))
        out[near_pi] = (sign * thn)[:, None] * a
    return out


def exp_map(rotvec: ArrayLike) -> Array:
    """Rotation matrix of a rotation vector (Rodrigues' formula, series near 0).

    Args:
        rotvec: (..., 3) rotation vectors θ·axis.

    Returns:
        (..., 3, 3) rotation matrices; ``rotation_vector(I, exp_map(r)) == r`` for |r| < π.
    """
    r = _as_float(rotvec, (3,), "rotvec")
    theta = np.linalg.norm(r, axis=-1)
    t2 = theta * theta
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = np.zeros((*r.shape[:-1], 3, 3))
    K[..., 0, 1], K[..., 0, 2] = -r[..., 2], r[..., 1]
    K[..., 1, 0], K[..., 1, 2] = r[..., 2], -r[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -r[..., 1], r[..., 0]
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def triad(axis: ArrayLike) -> Array:
    """A right-handed orthonormal frame whose first column is the direction of ``axis``.

    Columns p1 = axis/|axis|, p2, p3 (p1 × p2 = p3) are the image of (e_z, e_x, e_y) under the
    smallest rotation taking e_z to p1. The construction is deterministic and continuous in the
    axis everywhere except at the one degenerate direction −e_z (within 1e-9), where the fixed
    frame p2 = e_x, p3 = p1 × p2 = −e_y is used. This is the ω_p1, ω_p2, ω_p3 of eq. 11.

    Args:
        axis: (..., 3) non-zero vectors.

    Returns:
        (..., 3, 3) rotation matrices with columns p1, p2, p3.

    Raises:
        ModelError: an axis of zero length.
    """
    v = _as_float(axis, (3,), "axis")
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(n == 0.0):
        raise ModelError("axis: a triad needs a non-zero axis")
    p1 = v / n
    x, y, z = p1[..., 0], p1[..., 1], p1[..., 2]
    degenerate = (1.0 + z) < 1e-9
    inv = 1.0 / np.where(degenerate, 1.0, 1.0 + z)
    p2 = np.stack([1.0 - x * x * inv, -x * y * inv, -x], axis=-1)
    p2 = np.where(degenerate[..., None], np.array([1.0, 0.0, 0.0]), p2)
    # one Gram-Schmidt pass removes rounding, so the frame is orthonormal to machine precision
    p2 = p2 - np.sum(p2 * p1, axis=-1, keepdims=True) * p1
    p2 /= np.linalg.norm(p2, axis=-1, keepdims=True)
    p3 = np.cross(p1, p2)
    return np.stack([p1, p2, p3], axis=-1)


def slerp(q0: ArrayLike, q1: ArrayLike, t: ArrayLike) -> Array:
    """Spherical linear interpolation of unit quaternions (x, y, z, w) along the shorter arc.

    Args:
        q0: (..., 4) start quaternions (t = 0).
        q1: (..., 4) end quaternions (t = 1); negated where needed to take the shorter arc.
        t: interpolation parameter(s), broadcast against the leading shape.

    Returns:
        (..., 4) unit quaternions. Nearly parallel inputs fall back to normalised linear
        interpolation (the two agree to machine precision there).
    """
    a = _as_float(q0, (4,), "q0")
    b = _as_float(q1, (4,), "q1")
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    t = as_float_array(t, "t")[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    dot = np.abs(dot)
    omega = np.arccos(np.clip(dot, -1.0, 1.0))
    linear = dot > 1.0 - 1e-12
    so = np.where(linear, 1.0, np.sin(omega))
    w0 = np.where(linear, 1.0 - t, np.sin((1.0 - t) * omega) / so)
    w1 = np.where(linear, t, np.sin(t * omega) / so)
    q = w0 * a + w1 * b
    return q / np.linalg.norm(q, axis=-1, keepdims=True)
