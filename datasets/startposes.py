"""Start poses: WMRA arm configurations at a given orientation error from the trial's goal.

Two samplers. :func:`sample_design_start_poses` is the study's (DESIGN §8): the start does not
depend on the trial's target. Its gripper orientation is a neutral orientation between the
configurations (:func:`home_orientation`, their rotation mean) turned by a random rotation (axis
uniform on the sphere, angle uniform in the study's ``home_spread_deg``), its position the
configurations' mean position; a candidate is accepted when its error to the target lies in the
kind's range and its error to every other configuration in the kind's "other" range. With equal
ranges (``random`` starts) the rule is symmetric in the configurations, so the distribution of
a start is the same whichever configuration is the target. The arm must be able to turn from
the start to *every* configuration (not only the trial's) without damping near a singularity
or nearing a joint limit, again so that the accepted set does not depend on the target.

:func:`sample_start_poses`, the older one (kept for callers that ask for an error about a given
goal), rotates the trial's own goal; the rest of this docstring describes it.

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
from preshape.datasets.operator.rowmath import angle, exp_map, log_map, matmul, matmul_t, norm3
from preshape.replay.wmra import WMRA

__all__ = [
    "home_orientation",
    "ik_resolved_rate",
    "random_rotation_vectors",
    "sample_design_start_poses",
    "sample_start_poses",
]

Array = NDArray[np.float64]

#: candidates drawn per trial and round of the rejection sampler
CANDIDATES = 3
#: rounds before giving up (CANDIDATES × ROUNDS candidates in all)
ROUNDS = 24
#: orientations drawn per trial and round of the design sampler, before the (cheap) check of
#: the error ranges; the first CANDIDATES in range go on to the arm's own controller
DRAWS = 48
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


def home_orientation(R_configs: Array, iterations: int = 8) -> Array:
    """The rotation mean (Karcher mean) of the configurations' desired orientations.

    For two configurations it is the midpoint of the geodesic between them.

    Args:
        R_configs: (N, 3, 3) orientations.
        iterations: fixed-point iterations (two configurations converge in one).

    Returns:
        (3, 3) the neutral orientation.
    """
    R = np.ascontiguousarray(R_configs, dtype=np.float64)
    mean = R[0].copy()
    for _ in range(iterations):
        d = log_map(matmul_t(np.broadcast_to(mean, R.shape).swapaxes(-1, -2), R.swapaxes(-1, -2)))
        # d_i = log(meanᵀ R_i) (body frame); the step is their average
        step = d.sum(axis=0) / R.shape[0]
        mean = matmul(mean[None], exp_map(step[None]))[0]
    return mean


def sample_design_start_poses(
    wmra: WMRA,
    R_configs: Array,
    p_configs_m: Array,
    targets: Sequence[int],
    ranges_deg: Sequence[tuple[float, float]],
    other_ranges_deg: Sequence[tuple[float, float]],
    spread_deg: tuple[float, float],
    rngs: Sequence[np.random.Generator],
    *,
    min_manipulability: float,
    min_joint_margin_deg: float,
    trial_ids: Sequence[str] | None = None,
    min_path_manipulability: float | None = None,
) -> tuple[Array, Array, Array]:
    """Target-independent start configurations for B trials (module docstring).

    Args:
        wmra: the arm.
        R_configs: (N, 3, 3) the configurations' desired orientations.
        p_configs_m: (N, 3) their positions (m).
        targets: per trial, the index of its first target.
        ranges_deg: per trial, the (low, high) error to its target.
        other_ranges_deg: per trial, the (low, high) error to every other configuration.
        spread_deg: (low, high) angle of the random rotation about the neutral orientation.
        rngs: per trial, its start-pose generator (only this function draws from it).
        min_manipulability: floor on sqrt(det(J Jᵀ)) (mm units).
        min_joint_margin_deg: smallest distance to a joint limit.
        trial_ids: names for the error message.
        min_path_manipulability: floor on the controller's manipulability measure on the way
            to each configuration (default: the controller's w0).

    Returns:
        ``(q0 (B, 7), error_to_target_rad (B,), error_to_nearest_other_rad (B,))``.

    Raises:
        DatasetError: a trial found no valid start pose in its candidate budget.
    """
    R_cfg = np.ascontiguousarray(R_configs, dtype=np.float64)
    N = R_cfg.shape[0]
    B = len(targets)
    tgt = np.asarray(targets, dtype=np.int64)
    home = home_orientation(R_cfg)
    p_home_mm = np.asarray(p_configs_m, dtype=np.float64).mean(axis=0) * 1000.0
    q0 = np.full((B, 7), np.nan)
    err = np.full(B, np.nan)
    err_other = np.full(B, np.nan)
    lo_t = np.deg2rad([r[0] for r in ranges_deg])
    hi_t = np.deg2rad([r[1] for r in ranges_deg])
    lo_o = np.deg2rad([r[0] for r in other_ranges_deg])
    hi_o = np.deg2rad([r[1] for r in other_ranges_deg])
    margin = np.deg2rad(min_joint_margin_deg)
    floor = wmra.w0 if min_path_manipulability is None else float(min_path_manipulability)
    ready = np.asarray(wmra.ready_pose, dtype=np.float64)
    pending = np.arange(B)
    for _ in range(ROUNDS):
        if pending.size == 0:
            break
        # cheap first: orientations whose errors fall in the ranges (a fixed number of draws
        # per trial and round, so a trial's stream never depends on the others)
        chosen_rv: list[Array] = []
        chosen_rows: list[int] = []
        for b in pending.tolist():
            rv = random_rotation_vectors(rngs[b], DRAWS, *spread_deg)
            R_c = matmul(exp_map(rv), np.broadcast_to(home, (DRAWS, 3, 3)))
            e = np.stack([angle(R_c, np.broadcast_to(R_cfg[j], R_c.shape)) for j in range(N)])
            others = np.delete(e, int(tgt[b]), axis=0)
            ok = (e[tgt[b]] >= lo_t[b]) & (e[tgt[b]] <= hi_t[b])
            if others.size:
                ok &= ((others >= lo_o[b]) & (others <= hi_o[b])).all(axis=0)
            keep = np.flatnonzero(ok)[:CANDIDATES]
            chosen_rv.extend(rv[keep])
            chosen_rows.extend([b] * keep.size)
        if not chosen_rows:
            continue
        rows = np.asarray(chosen_rows, dtype=np.int64)
        rvs = np.stack(chosen_rv)
        R_c = matmul(exp_map(rvs), np.broadcast_to(home, (rows.size, 3, 3)))
        p_c = np.broadcast_to(p_home_mm, (rows.size, 3))
        q, ok = ik_resolved_rate(wmra, R_c, np.ascontiguousarray(p_c), ready)
        m = np.minimum(q - wmra.q_min, wmra.q_max - q).min(axis=1)
        ok &= m >= margin
        ok &= wmra.manipulability(q) >= min_manipulability
        # the arm must turn from the start to every configuration, the position held
        for j in range(N):
            test = np.flatnonzero(ok)
            if test.size == 0:
                break
            _, reached, w_min, m_min = ik_path(
                wmra,
                np.ascontiguousarray(np.broadcast_to(R_cfg[j], (test.size, 3, 3))),
                np.ascontiguousarray(p_c[test]),
                q[test],
            )
            ok[test] = reached & (w_min >= floor) & (m_min >= margin)
        for b in pending.tolist():
            hit = np.flatnonzero(ok & (rows == b))
            if hit.size:
                k = int(hit[0])
                q0[b] = q[k]
                e = np.array([float(angle(R_c[k], R_cfg[j])) for j in range(N)])
                err[b] = e[tgt[b]]
                err_other[b] = float(np.delete(e, int(tgt[b])).min()) if N > 1 else np.nan
        pending = pending[np.isnan(err[pending])]
    if pending.size:
        names = [trial_ids[b] if trial_ids else str(b) for b in pending.tolist()]
        raise DatasetError(
            f"start poses: no reachable start found for trial(s) {names} within "
            f"{DRAWS * ROUNDS} draws; widen start_poses ranges (home_spread_deg, *_deg, "
            "*_other_deg) or lower min_manipulability / min_joint_margin_deg"
        )
    return q0, err, err_other
