"""Row-wise kernels of the frame loop, written so each row's rounding is batch-independent.

The engine advances many trials as rows of one array and promises that each trial's numbers
are bit-identical to running it alone. numpy's reductions may associate a short sum
differently depending on memory layout (a contiguous reduction runs a0 + (a1 + a2), a strided
one (a0 + a1) + a2), so the sums here are written out term by term in a fixed order; every
other operation is elementwise. All functions accept any leading shape, so the open-loop
master stream can be processed for all frames at once with the same per-row arithmetic as the
closed loop's frame-by-frame calls.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from preshape.model import quat_to_matrix

__all__ = [
    "master_twist_mm",
    "master_twist_si",
    "matvec3",
    "quat_angle",
    "rotation_increment_rows",
    "rotation_to_quat",
    "stylus_rows",
]

Array = NDArray[np.float64]

_MM_PER_M = 1000.0
_NEXT = np.array([1, 2, 0])
_PREV = np.array([2, 0, 1])


def rotation_increment_rows(R_i: Array, R_f: Array) -> Array:
    """Eq. 10, ½ (n_i × n_f + o_i × o_f + a_i × a_f), for (..., 3, 3) stacks.

    Same value as ``model.rotation_increment`` (up to rounding), with the three column cross
    products summed in a fixed order.

    Returns:
        (..., 3) the increment in the base frame.
    """
    # row c of the cross product of every column pair: a[c+1] b[c+2] − a[c+2] b[c+1]
    cross = R_i[..., _NEXT, :] * R_f[..., _PREV, :] - R_i[..., _PREV, :] * R_f[..., _NEXT, :]
    return 0.5 * (cross[..., 0] + cross[..., 1] + cross[..., 2])  # eq. 10


def matvec3(M: Array, v: Array) -> Array:
    """M @ v for a fixed 3×3 M and (..., 3) vectors, three terms in a fixed order."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [
            M[0, 0] * x + M[0, 1] * y + M[0, 2] * z,
            M[1, 0] * x + M[1, 1] * y + M[1, 2] * z,
            M[2, 0] * x + M[2, 1] * y + M[2, 2] * z,
        ],
        axis=-1,
    )


def master_twist_si(
    R_prev: Array,
    R: Array,
    p_prev_m: Array,
    p_m: Array,
    moving: NDArray[np.bool_],
    dt: float,
    master_to_wmra: Array,
) -> tuple[Array, Array]:
    """The clutched, incremental, 1:1 master mapping (DESIGN §3.4), in SI units.

    ω_master = eq. 10 between consecutive stylus orientations / dt, v = Δp / dt, both mapped
    into the WMRA base frame; zero where ``moving`` is False (clutch pressed, trial ended).

    Args:
        R_prev: (..., 3, 3) previous stylus orientations (master base frame).
        R: (..., 3, 3) current stylus orientations.
        p_prev_m: (..., 3) previous stylus positions (m).
        p_m: (..., 3) current stylus positions (m).
        moving: (...) rows whose increment drives the arm.
        dt: control period (s).
        master_to_wmra: (3, 3) axis map.

    Returns:
        ``(omega_i (..., 3) rad/s, v (..., 3) m/s)`` in the WMRA base frame.
    """
    omega_m = rotation_increment_rows(R_prev, R) / dt  # eq. 10
    v_m = (p_m - p_prev_m) / dt
    mask = moving[..., None]
    omega_i = np.where(mask, matvec3(master_to_wmra, omega_m), 0.0)
    v_m_s = np.where(mask, matvec3(master_to_wmra, v_m), 0.0)
    return omega_i, v_m_s


def master_twist_mm(
    R_prev: Array,
    R: Array,
    p_prev_m: Array,
    p_m: Array,
    moving: NDArray[np.bool_],
    dt: float,
    master_to_wmra: Array,
) -> tuple[Array, Array]:
    """:func:`master_twist_si` with the linear velocity in mm/s, the WMRA controller's unit.

    Returns:
        ``(omega_i (..., 3) rad/s, v (..., 3) mm/s)`` in the WMRA base frame.
    """
    omega_i, v_m_s = master_twist_si(R_prev, R, p_prev_m, p_m, moving, dt, master_to_wmra)
    # where(mask, x, 0)·1000 has the bits of where(mask, x·1000, 0): scaling after is exact
    return omega_i, v_m_s * _MM_PER_M


def quat_angle(q_a: Array, q_b: Array) -> Array:
    """Rotation angle (rad) between quaternions (..., 4), (x, y, z, w); exactly 0 if equal.

    Uses the relative quaternion q_b* ⊗ q_a and 2·atan2(|vec|, |w|): accurate at small angles,
    and independent of the quaternions' norms (both parts scale alike), so logged quaternions
    that are not exactly unit need no normalisation.
    """
    xa, ya, za, wa = np.moveaxis(q_a, -1, 0)
    xb, yb, zb, wb = np.moveaxis(q_b, -1, 0)
    w = wb * wa + xb * xa + yb * ya + zb * za
    x = wb * xa - wa * xb - (yb * za - zb * ya)
    y = wb * ya - wa * yb - (zb * xa - xb * za)
    z = wb * za - wa * zb - (xb * ya - yb * xa)
    return 2.0 * np.arctan2(np.sqrt(x * x + y * y + z * z), np.abs(w))


def rotation_to_quat(R: Array) -> Array:
    """Unit quaternions (x, y, z, w), w ≥ 0, of (..., 3, 3) rotations: Shepperd's method.

    The same construction as ``model.matrix_to_quat`` (the largest of the four squared
    components from the trace or a diagonal entry, so every angle up to π is accurate), written
    with ``where`` selections on flat component arrays instead of stacked candidates: about
    three times faster on the engine's records (every gripper pose of a run), and row-wise.
    """
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4·q_k² for k = w, x, y, z
    tw = 1.0 + m00 + m11 + m22
    tx = 1.0 + m00 - m11 - m22
    ty = 1.0 - m00 + m11 - m22
    tz = 1.0 - m00 - m11 + m22
    use_w = (tw >= tx) & (tw >= ty) & (tw >= tz)
    use_x = ~use_w & (tx >= ty) & (tx >= tz)
    use_y = ~use_w & ~use_x & (ty >= tz)
    s = np.sqrt(
        np.maximum(np.where(use_w, tw, np.where(use_x, tx, np.where(use_y, ty, tz))), 1e-300)
    )
    h = 0.5 / s
    big = 0.5 * s
    d21, d02, d10 = (m21 - m12) * h, (m02 - m20) * h, (m10 - m01) * h
    s01, s02, s12 = (m01 + m10) * h, (m02 + m20) * h, (m12 + m21) * h
    q = np.empty((*R.shape[:-2], 4))
    q[..., 0] = np.where(use_w, d21, np.where(use_x, big, np.where(use_y, s01, s02)))
    q[..., 1] = np.where(use_w, d02, np.where(use_x, s01, np.where(use_y, big, s12)))
    q[..., 2] = np.where(use_w, d10, np.where(use_x, s02, np.where(use_y, s12, big)))
    q[..., 3] = np.where(use_w, big, np.where(use_x, d21, np.where(use_y, d02, d10)))
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    norm = np.sqrt(x * x + y * y + z * z + w * w)
    q /= np.where(w < 0.0, -norm, norm)[..., None]  # canonical sign: w ≥ 0
    return q


def stylus_rows(
    first: bool,
    R_cmd: Array,
    p_cmd: Array,
    active: NDArray[np.bool_],
    clutch: NDArray[np.bool_],
    prev_R: Array | None,
    prev_p: Array | None,
    dt: float,
    master_to_wmra: Array,
) -> tuple[Array, Array, Array, Array, Array]:
    """The closed loop's operator command of one frame, as a log holds it, and its twist.

    A running row (every row on the first frame) takes the commanded stylus pose, an ended
    row keeps its previous one. The orientation goes rotation → quaternion
    (:func:`rotation_to_quat`) → rotation (``model.quat_to_matrix``), the representation a
    log stores, so an open-loop replay of the recorded run reproduces it bit for bit. The
    twist (:func:`master_twist_mm`) is between the previous and this pose: zero on the first
    frame, for ended rows and while the clutch is pressed. ``replay.kernel.stylus_rows`` is
    the compiled twin (tested equal bit for bit).

    Args:
        first: the trials' first frame (no previous pose).
        R_cmd: (B, 3, 3) commanded stylus orientations.
        p_cmd: (B, 3) commanded stylus positions (m).
        active: (B,) trials still running.
        clutch: (B,) clutch pressed.
        prev_R: (B, 3, 3) last frame's stylus orientations (None on the first frame).
        prev_p: (B, 3) last frame's stylus positions (None on the first frame).
        dt: control period (s).
        master_to_wmra: (3, 3) axis map.

    Returns:
        ``(R, quat, p, omega_i rad/s, v mm/s)``, each (B, ·).
    """
    if first or prev_R is None or prev_p is None:
        R, p = R_cmd, p_cmd
    else:
        R = np.where(active[:, None, None], R_cmd, prev_R)
        p = np.where(active[:, None], p_cmd, prev_p)
    quat = rotation_to_quat(R)
    R = quat_to_matrix(quat)
    p = np.array(p, dtype=np.float64)
    if first or prev_R is None or prev_p is None:
        prev_R, prev_p = R, p
    omega_i, v_mm = master_twist_mm(prev_R, R, prev_p, p, active & ~clutch, dt, master_to_wmra)
    return R, quat, p, omega_i, v_mm
