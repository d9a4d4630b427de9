"""Start poses: WMRA arm configurations at a given orientation error from the trial's goal.

The paper's subjects started "from random initial poses that were close to the desired
configuration" or "not close" (§IV-A2). A start pose here is an arm configuration q0 that the
2014 WMRA reaches by its own resolved-rate controller (``replay.wmra.WMRA.step``, DESIGN §3.3)
from the ready pose, whose gripper orientation is the goal's rotated by a random rotation of
the required angle (axis uniform on the sphere, angle uniform in the study's range) and whose
gripper position is the goal's (translation is not studied). A candidate is rejected, and the
next one drawn, when the controller does not converge, ends closer to a joint limit than the
study's margin or below its manipulability floor, or when the arm's own controller cannot
turn it from there to the goal (and to the configuration asked for midway, in trials with a
change) without damping near a singularity or nearing a joint limit. Candidates come from the
trial's own stream in a fixed order, so the pose depends only on the study seed and the trial
index.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from preshape.datasets.errors import DatasetError
from preshape.datasets.operator.rowmath import exp_map, log_map, matmul, matmul_t, norm3
from preshape.replay.wmra import WMRA

__all__ = ["ik_resolved_rate", "random_rotation_vectors", "sample_start_poses"]

Array = NDArray[np.float64]

#: candidates drawn per trial and round of the rejection sampler
CANDIDATES = 3
#: rounds before giving up (CANDIDATES × ROUNDS candidates in all)
ROUNDS = 24
_TOL_ROT_RAD = 1e-4
_TOL_POS_MM = 0.05


def ik_resolved_rate(
    wmra: WMRA,
    R_goal: Array,
    p_goal_mm: Array,
    q_start: Array,
    *,
    dt: float = 0.05,
    gain: float = 5.0,
    iterations: int = 120,
) -> tuple[Array, NDArray[np.bool_]]:
    """Drive the WMRA to goal frames with its own resolved-rate step (a P-controller on pose).

    Args:
        wmra: the arm.
        R_goal: (K, 3, 3) goal orientations (base frame).
        p_goal_mm: (K, 3) goal positions (mm).
        q_start: (K, 7) or (7,) start configurations (rad).
        dt: step length (s).
        gain: proportional gain (1/s) on the position and orientation errors.
        iterations: step budget.

    Returns:
        ``(q (K, 7), converged (K,))``; converged rows stopped moving at convergence.
    """
    q, ok, _, _ = ik_path(wmra, R_goal, p_goal_mm, q_start, dt=dt, gain=gain, iterations=iterations)
    return q, ok


def ik_path(
    wmra: WMRA,
    R_goal: Array,
    p_goal_mm: Array,
    q_start: Array,
    *,
    dt: float = 0.05,
    gain: float = 5.0,
    iterations: int = 120,
) -> tuple[Array, NDArray[np.bool_], Array, Array]:
    """:func:`ik_resolved_rate`, also reporting how the way there went.

    Returns:
        ``(q, converged, min_w, min_margin_rad)``: the smallest manipulability measure of the
        controller met on the way (sqrt(det(J W⁻¹ Jᵀ)); below w0 it damps, and with the mixed
        mm / rad rows the damping stalls rotations first) and the smallest distance to a joint
        limit (start and end included).
    """
    K = R_goal.shape[0]
    q = np.array(np.broadcast_to(q_start, (K, 7)), dtype=np.float64)
    converged = np.zeros(K, dtype=bool)
    min_w = np.full(K, np.inf)
    min_margin = np.minimum(q - wmra.q_min, wmra.q_max - q).min(axis=1)
    # only the rows still on their way are stepped (each row's arithmetic is its own, so
    # dropping the converged ones changes nothing for the others)
    rows = np.arange(K)
    qa, grad = q.copy(), None
    for _ in range(iterations):
        T = wmra.fk(qa)
        e_p = p_goal_mm[rows] - T[:, :3, 3]
        e_r = log_map(matmul_t(R_goal[rows], T[:, :3, :3]))
        done = (norm3(e_r) < _TOL_ROT_RAD) & (norm3(e_p) < _TOL_POS_MM)
        if done.any():
            q[rows[done]] = qa[done]
            converged[rows[done]] = True
            keep = ~done
            rows, qa, e_p, e_r = rows[keep], qa[keep], e_p[keep], e_r[keep]
            grad = None if grad is None else grad[keep]
        if rows.size == 0:
            break
        xdot = np.concatenate([gain * e_p, gain * e_r], axis=1)
        qa, info = wmra.step(qa, xdot, dt, grad_prev=grad)
        if grad is not None:
            # the controller's own measure, which sets its damping (the first step weights
            # every joint, having no previous gradient to compare with: not counted)
            min_w[rows] = np.minimum(min_w[rows], info.manipulability)
        grad = info.grad_abs
        margin = np.minimum(qa - wmra.q_min, wmra.q_max - qa).min(axis=1)
        min_margin[rows] = np.minimum(min_margin[rows], margin)
    q[rows] = qa
    return q, converged, min_w, min_margin


def random_rotation_vectors(
    rng: np.random.Generator, n: int, lo_deg: float, hi_deg: float
) -> Array:
    """``n`` rotation vectors: axis uniform on the sphere, angle uniform in [lo, hi] degrees."""
    axis = rng.standard_normal((n, 3))
    axis /= norm3(axis)[:, None]
    ang = np.deg2rad(rng.uniform(lo_deg, hi_deg, size=n))
    return axis * ang[:, None]


def sample_start_poses(
    wmra: WMRA,
    R_goal: Array,
    p_goal_m: Array,
    ranges_deg: Sequence[tuple[float, float]],
    rngs: Sequence[np.random.Generator],
    *,
    min_manipulability: float,
    min_joint_margin_deg: float,
    trial_ids: Sequence[str] | None = None,
    min_path_manipulability: float | None = None,
    also_R: Array | None = None,
    also_p_m: Array | None = None,
) -> tuple[Array, Array]:
    """Start configurations for B trials by rejection sampling (module docstring).

    Args:
        wmra: the arm.
        R_goal: (B, 3, 3) each trial's goal orientation.
        p_goal_m: (B, 3) each trial's goal position (m).
        ranges_deg: per trial, the (low, high) orientation error in degrees.
        rngs: per trial, its start-pose generator (only this function draws from it).
        min_manipulability: floor on sqrt(det(J Jᵀ)) (mm units).
        min_joint_margin_deg: smallest distance to a joint limit.
        trial_ids: names for the error message.
        min_path_manipulability: floor on the controller's manipulability measure along the
            way from the start pose to the goal (default: the controller's w0, below which it
            damps): a start the arm cannot leave toward its goal without nearing a singularity
            or a joint limit is rejected, as a study designer would not use it.
        also_R: (B, 3, 3) a second goal per trial that must be reachable the same way (the
            configuration asked for midway), or None.
        also_p_m: (B, 3) its positions (m).

    Returns:
        ``(q0 (B, 7), start_error_rad (B,))``.

    Raises:
        DatasetError: a trial found no valid start pose in its candidate budget.
    """
    B = R_goal.shape[0]
    q0 = np.full((B, 7), np.nan)
    err = np.full(B, np.nan)
    pending = np.arange(B)
    margin = np.deg2rad(min_joint_margin_deg)
    floor = wmra.w0 if min_path_manipulability is None else float(min_path_manipulability)
    ready = np.asarray(wmra.ready_pose, dtype=np.float64)
    # the way from the start to the goal(s) must be clear of singularities and limits
    goals: list[tuple[Array, Array]] = [(R_goal, p_goal_m)]
    if also_R is not None:
        if also_p_m is None:
            raise DatasetError("start poses: a second goal's orientations without its positions")
        goals.append((also_R, also_p_m))
    for _ in range(ROUNDS):
        if pending.size == 0:
            break
        rv = np.concatenate(
            [random_rotation_vectors(rngs[b], CANDIDATES, *ranges_deg[b]) for b in pending.tolist()]
        )
        rows = np.repeat(pending, CANDIDATES)
        R_c = matmul(exp_map(rv), R_goal[rows])
        q, ok = ik_resolved_rate(wmra, R_c, p_goal_m[rows] * 1000.0, ready)
        m = np.minimum(q - wmra.q_min, wmra.q_max - q).min(axis=1)
        ok &= m >= margin
        ok &= wmra.manipulability(q) >= min_manipulability
        for R_g, p_g in goals:
            test = np.flatnonzero(ok)
            if test.size == 0:
                break
            _, reached, w_min, m_min = ik_path(
                wmra, R_g[rows[test]], p_g[rows[test]] * 1000.0, q[test]
            )
            ok[test] = reached & (w_min >= floor) & (m_min >= margin)
        ok2 = ok.reshape(len(pending), CANDIDATES)
        found: NDArray[np.bool_] = np.any(ok2, axis=1)  # ndarray.any's stub allows a scalar
        first = ok2.argmax(axis=1)
        for i, b in enumerate(pending):
            if found[i]:
                k = i * CANDIDATES + first[i]
                q0[b] = q[k]
                err[b] = norm3(rv[k])
        pending = pending[~found]
    if pending.size:
        names = [trial_ids[b] if trial_ids else str(b) for b in pending.tolist()]
        raise DatasetError(
            f"start poses: no reachable start found for trial(s) {names} within "
            f"{CANDIDATES * ROUNDS} candidates; widen start_poses ranges or lower "
            "min_manipulability / min_joint_margin_deg"
        )
    return q0, err
