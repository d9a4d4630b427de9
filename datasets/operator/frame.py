"""The operator model's per-frame update, compiled (numba): the segments' angles, the brakes,
the timers, the stylus command and the perceived error of every row, one plain loop over rows.

:class:`~preshape.datasets.operator.model.SimulatedOperators` advances B trials in lockstep.
Per frame its work is a few dozen elementwise operations on (B,) rows, each one numpy call
of ~1 µs whatever B, so a lockstep step cost ~70 µs of operator alone, and a trial that times
out (27,000 frames at 450 Hz) stepped for seconds after the rest of its batch had ended. These
functions do that elementwise work row by row with the same operations in the same order
(IEEE +, −, ×, ÷ and √, and the C library's sin and cos, which numpy's float64 sin and cos also
call; numpy's own arctan2 stays numpy's), so a row's numbers are the bits the numpy
expressions give (``tests/datasets/test_operator_frame.py``). What happens at the segments'
ends (a pause drawn from the row's stream, a plan, a clutched return) stays in the model, in
numpy; these functions only say which rows got there.

Phases are integer codes (:data:`WAIT` … :data:`DONE`, defined here and used by the model).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from preshape.datasets.operator.rowmath import log_map, norm3
from preshape.jit import njit_cached

__all__ = [
    "advance_brakes",
    "advance_segments",
    "advance_timers",
    "command",
    "error_terms",
    "error_vector",
    "perceived_error",
]

#: the phases of an operator's row (the model's and these functions' codes)
WAIT, MOVE, BRAKE, PRESS, RETURN, RELEASE, HOLD, DONE = range(8)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

_JIT = {"fastmath": False, "error_model": "numpy", "nogil": True}


@njit_cached(**_JIT)
def advance_segments(
    live, phase, sub_t, sub_T, sub_A, phi, phi_rate, dt, ended
):  # pragma: no cover - compiled
    """Submovements and clutched returns one frame on: minimum-jerk angle along the segment.

    For rows ``live`` in MOVE or RETURN: sub_t += dt, φ = s(sub_t / sub_T)·sub_A with the
    minimum-jerk s(τ) = τ³(10 + τ(−15 + 6τ)) on τ clipped to [0, 1] (Flash & Hogan 1985), and
    φ̇ = Δφ / dt.
    ``ended[b]`` (written for every row) is the phase of a row whose segment ended this frame
    (sub_t ≥ sub_T), else −1. Returns the number of rows that moved.
    """
    moved = 0
    for b in range(phase.shape[0]):
        ended[b] = -1
        ph = phase[b]
        if not live[b] or (ph != MOVE and ph != RETURN):
            continue
        moved += 1
        sub_t[b] = sub_t[b] + dt
        tau = sub_t[b] / sub_T[b]
        # np.clip(tau, 0, 1): NaN stays NaN
        t = 0.0 if tau < 0.0 else (1.0 if tau > 1.0 else tau)
        t3 = t * t * t
        angle = t3 * (10.0 + t * (-15.0 + 6.0 * t)) * sub_A[b]
        phi_rate[b] = (angle - phi[b]) / dt
        phi[b] = angle
        if sub_t[b] >= sub_T[b]:
            ended[b] = ph
    return moved


@njit_cached(**_JIT)
def advance_brakes(
    live, phase, sub_t, phi, brake_rate, dt, brake_s, stopped
):  # pragma: no cover - compiled
    """Braking rows one frame on: the rate falls linearly to 0 over ``brake_s``.

    For rows ``live`` in BRAKE: sub_t += dt, φ += brake_rate·max(0, 1 − sub_t / brake_s)·dt.
    ``stopped[b]`` (every row) is whether the brake ended this frame (sub_t ≥ brake_s).
    Returns the number of rows that stopped.
    """
    n = 0
    for b in range(phase.shape[0]):
        stopped[b] = False
        if not live[b] or phase[b] != BRAKE:
            continue
        sub_t[b] = sub_t[b] + dt
        x = 1.0 - sub_t[b] / brake_s
        m = x if (x > 0.0 or math.isnan(x)) else 0.0  # np.maximum(0.0, x): NaN propagates
        phi[b] = phi[b] + brake_rate[b] * m * dt
        if sub_t[b] >= brake_s:
            stopped[b] = True
            n += 1
    return n


@njit_cached(**_JIT)
def advance_timers(live, phase, timer, dt, expired):  # pragma: no cover - compiled
    """The timers of rows ``live`` in WAIT, PRESS or RELEASE one frame on: timer −= dt.

    ``expired[b]`` (every row) is whether such a timer reached 0 this frame. Returns their
    number.
    """
    n = 0
    for b in range(phase.shape[0]):
        expired[b] = False
        ph = phase[b]
        if not live[b] or (ph != WAIT and ph != PRESS and ph != RELEASE):
            continue
        timer[b] = timer[b] - dt
        if timer[b] <= 0.0:
            expired[b] = True
            n += 1
    return n


@njit_cached(**_JIT)
def command(
    t, phi, tremor_f, tremor_ph, tremor_scale, seg_R, seg_K1, seg_K2, drift_a, drift_f, drift_ph
):  # pragma: no cover - compiled
    """The stylus pose of every row: ``(R (B, 3, 3), p (B, 3) m)`` (``model._command``).

    Tremor: φ + (sin(ω₁t + θ₁) + sin(ω₂t + θ₂))·tremor_scale about the segment's axis,
    R = R_seg + sin φ·K R_seg + (1 − cos φ)·K² R_seg; the position is the sum over three
    components of the postural drift a·sin(ωt + θ) per axis.
    """
    B = phi.shape[0]
    R = np.empty((B, 3, 3))
    p = np.empty((B, 3))
    for b in range(B):
        tb = t[b]
        o0 = math.sin(tremor_f[b, 0] * tb + tremor_ph[b, 0])
        o1 = math.sin(tremor_f[b, 1] * tb + tremor_ph[b, 1])
        a = phi[b] + (o0 + o1) * tremor_scale[b]
        s = math.sin(a)
        c = 1.0 - math.cos(a)
        for i in range(3):
            for j in range(3):
                R[b, i, j] = seg_R[b, i, j] + s * seg_K1[b, i, j] + c * seg_K2[b, i, j]
        for i in range(3):
            w0 = drift_a[b, i, 0] * math.sin(drift_f[b, i, 0] * tb + drift_ph[b, i, 0])
            w1 = drift_a[b, i, 1] * math.sin(drift_f[b, i, 1] * tb + drift_ph[b, i, 1])
            w2 = drift_a[b, i, 2] * math.sin(drift_f[b, i, 2] * tb + drift_ph[b, i, 2])
            p[b, i] = w0 + w1 + w2
    return R, p


@njit_cached(**_JIT)
def error_terms(goals, goal, R_seen):  # pragma: no cover - compiled
    """The perceived error's rotation and the terms of its angle, every row (the first half of
    ``rowmath.log_map(rowmath.matmul_t(goals[goal], R_seen))``).

    Returns ``(M, v, s, c)``: M = G Rᵀ (B, 3, 3) with G the row's goal, v its axial vector
    ½(M₂₁ − M₁₂, M₀₂ − M₂₀, M₁₀ − M₀₁), s = |v| = sin θ and c = ½(tr M − 1) = cos θ. The
    angle θ = arctan2(s, c) is numpy's (:func:`error_vector` takes it): numpy's float64
    arctan2 is its own, not the C library's.
    """
    B = R_seen.shape[0]
    M = np.empty((B, 3, 3))
    v = np.empty((B, 3))
    s = np.empty(B)
    c = np.empty(B)
    for b in range(B):
        G = goals[goal[b]]
        R = R_seen[b]
        for i in range(3):
            for j in range(3):
                M[b, i, j] = G[i, 0] * R[j, 0] + G[i, 1] * R[j, 1] + G[i, 2] * R[j, 2]
        v0 = 0.5 * (M[b, 2, 1] - M[b, 1, 2])
        v1 = 0.5 * (M[b, 0, 2] - M[b, 2, 0])
        v2 = 0.5 * (M[b, 1, 0] - M[b, 0, 1])
        v[b, 0], v[b, 1], v[b, 2] = v0, v1, v2
        s[b] = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        c[b] = 0.5 * (M[b, 0, 0] + M[b, 1, 1] + M[b, 2, 2] - 1.0)
    return M, v, s, c


@njit_cached(**_JIT)
def error_vector(v, s, c, theta):  # pragma: no cover - compiled
    """The perceived error θ·axis and its norm, every row (the second half of ``log_map``).

    Returns ``(err_vec (B, 3), err (B,), near_pi (B,))``; rows ``near_pi`` (within ~1e-6 rad of
    π, where the axial vector vanishes) are left to ``rowmath.log_map``, which takes the axis
    from the symmetric part.
    """
    B = s.shape[0]
    out = np.empty((B, 3))
    err = np.empty(B)
    near_pi = np.empty(B, dtype=np.bool_)
    for b in range(B):
        safe = s[b] if s[b] > 0.0 else 1.0
        th = theta[b]
        factor = 1.0 + th * th / 6.0 if th < 1e-6 else th / safe
        o0, o1, o2 = factor * v[b, 0], factor * v[b, 1], factor * v[b, 2]
        out[b, 0], out[b, 1], out[b, 2] = o0, o1, o2
        err[b] = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
        near_pi[b] = s[b] < 1e-6 and c[b] < 0.0
    return out, err, near_pi


def perceived_error(goals: Array, goal: IntArray, R_seen: Array) -> tuple[Array, Array]:
    """``(err_vec, err)``: ``rowmath.log_map(rowmath.matmul_t(goals[goal], R_seen))`` (B, 3) and
    its ``rowmath.norm3``, bit for bit: compiled (:func:`error_terms`, :func:`error_vector`)
    around numpy's arctan2, with ``log_map`` itself for rows within ~1e-6 rad of π."""
    M, v, s, c = error_terms(goals, goal, R_seen)
    err_vec, err, near_pi = error_vector(v, s, c, np.arctan2(s, c))
    if near_pi.any():
        rows = np.flatnonzero(near_pi)
        err_vec[rows] = log_map(M[rows])
        err[rows] = norm3(err_vec[rows])
    return err_vec, err
