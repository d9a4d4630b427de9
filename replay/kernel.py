"""The engine's frame step, fused and compiled (numba): one plain loop over trials.

The numpy frame step (:mod:`replay.reference`: :class:`replay.wmra.WMRA`,
:class:`model.online.OnlineDecoder`, :mod:`replay.frame_math`,
:func:`model.scaling.scale_angular_velocity`) spends most of its time in the per-call overhead
of a few hundred small numpy calls per frame. This module does the same frame, law for law, as
scalar code compiled by numba:

0. open loop only: the master twist from consecutive stylus poses (eq. 10, the axis map; the
   operations of ``replay.frame_math.master_twist_mm`` in its order, so the closed loop, which
   maps in numpy frame by frame, and the open-loop replay of its log stay bit-identical);
1. the gripper pose and Jacobian of q_t (the modified-DH recursion of ``WMRA._kinematics``,
   sin and cos from one tan of the half angle, the same products in the same order);
2. the observation of the gripper z-axis (eq. 1) and the Gaussian log-densities (eq. 5, the
   sums of ``GaussianEmission.log_density`` in its order);
3. one online step, Viterbi or filter, and the windowed intention from a ring buffer of
   counts; the rule is :func:`model.online.windowed_intention` itself, compiled;
4. ω_d by eq. 10 toward the intended configuration and ω_new by eqs. 11–13 when assisted;
5. the USF resolved-rate step: weighted least norm with ``grad_prev``, Nakamura's damping
   below w0 on J W⁻¹ Jᵀ (Gaussian elimination without pivoting, as ``WMRA._forward``), the
   |q̇| clamp (whole vector or per joint) and the joint stop at the limits, as ``WMRA.step``
   documents;
6. the frame's record row (the engine's column layout, passed in as offsets).

The contract with the Python side is named records (``typing.NamedTuple``, which numba types
field by field): :class:`KernelConstants` (holding ``WMRA.kernel_constants()`` and
``GaussianHMM.kernel_arrays()``), :class:`TrialArrays` (the trials' state), :class:`Scratch`
and :class:`Stage` (work arrays). One driver, ``_run``, runs the frame for both loops (the
closed loop as one-frame views); the frame's pieces are inlined into the frame.

Each trial is a separate iteration of a loop over b with its own scalars; nothing is summed
across trials, so a trial's bits cannot depend on the batch it runs in. ``error_model="numpy"``
gives IEEE results (inf, NaN) where numpy gives them (a joint exactly at a limit), instead of
Python's ZeroDivisionError; ``fastmath`` is off, so no operation is reassociated or fused.

The kernels agree with the reference path to rounding (libm's tan, exp and log may differ
from numpy's by an ulp); ``tests/replay/test_kernel.py`` holds them to ≤ 1e-12 rad in q over
whole trials and to exactly the same online states and intentions, over every engine and arm
option.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import NDArray

from preshape.jit import announce_cold_compile, njit_cached
from preshape.model.hmm import HMMKernelArrays
from preshape.model.online import windowed_intention
from preshape.replay.errors import ReplayError
from preshape.replay.omni import MASTER_TO_WMRA
from preshape.replay.wmra import ArmConstants

if TYPE_CHECKING:
    from preshape.model import GaussianHMM
    from preshape.replay.types import EngineConfig
    from preshape.replay.wmra import WMRA

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

__all__ = [
    "ARM_ROWS",
    "DECODER_CODES",
    "RECORD_FIELDS",
    "FrameKernel",
    "KernelConstants",
    "KernelState",
    "Scratch",
    "TrialArrays",
    "chain_batch",
    "frame_batch",
]

#: codes of the decoder option, as the kernels take it
DECODER_CODES = {"none": 0, "viterbi": 1, "filter": 2}
#: rows of the (7, 7) ``ArmConstants.table`` the kernels read
ARM_ROWS = ("d_mm", "neg_s_sign", "s_sign", "neg_sigma", "q_min", "q_max", "quarter_range2")


class KernelConstants(NamedTuple):
    """Everything the frame step reads and never writes: one engine's arm, model and options.

    numba takes a ``NamedTuple`` as a typed record, so the kernels read these fields by name.

    Attributes:
        offsets: (len(RECORD_FIELDS),) start column of each record field, in that order.
        arm: the arm (``WMRA.kernel_constants()``).
        dt: control period (s).
        master_to_wmra: (3, 3) the master's axis map (``replay.omni.MASTER_TO_WMRA``).
        C: (N, 3) alignment vectors C_j of eq. 1.
        R_des: (N, 3, 3) the configurations' desired gripper frames.
        s_up: factor along ω_d (eq. 12).
        s_down: factor across ω_d (eq. 12).
        toward: ``scaling_mode="toward"`` (no gain when turning away from ω_d).
        decoder: ``DECODER_CODES`` of the decoder (0: no model, states and intentions −1).
        mean_rule: ``rule="mean"`` (else the majority).
        window: W of the windowed intention.
        threshold: the filter decoder's posterior threshold.
        model: the HMM (``GaussianHMM.kernel_arrays()``; zeros when there is no model).
    """

    offsets: IntArray
    arm: ArmConstants
    dt: float
    master_to_wmra: Array
    C: Array
    R_des: Array
    s_up: float
    s_down: float
    toward: bool
    decoder: int
    mean_rule: bool
    window: int
    threshold: float
    model: HMMKernelArrays


class TrialArrays(NamedTuple):
    """The state of B trials, one row per trial, updated in place by the kernels.

    Attributes:
        q: (B, 7) joint angles q_t (rad).
        gprev: (B, 7) |∂H/∂q| of the previous step (the weighted-least-norm switch).
        Rg: (B, 3, 3) gripper orientation of q_t.
        pg: (B, 3) gripper position of q_t (mm).
        J: (B, 6, 7) Jacobian [v; ω] of q_t.
        scores: (B, N) normalised log δ (Viterbi) or log posterior (filter).
        started: (B,) the decoder has seen a frame.
        dstate: (B,) the online state (−1 undecided).
        ring: (B, W) the window's codes (state, or N for −1), a ring buffer.
        counts: (B, N + 1) frames of each code in the window.
        last: (B, N + 1) frame at which each code was last seen (−1 never).
        pos: (B,) the ring's next slot.
        seen: (B,) frames decoded.
        intention: (B,) the windowed intention (−1 undecided).
        assist_active: (B,) the scaling was applied in the last frame.
    """

    q: Array
    gprev: Array
    Rg: Array
    pg: Array
    J: Array
    scores: Array
    started: BoolArray
    dstate: IntArray
    ring: IntArray
    counts: IntArray
    last: IntArray
    pos: IntArray
    seen: IntArray
    intention: IntArray
    assist_active: BoolArray


class Scratch(NamedTuple):
    """Work arrays of one trial's frame, allocated once per kernel call (not per frame)."""

    cols: Array  # (17, 3) frame columns e_z, x_0, y_0, x_1, y_1, ...
    D: Array  # (3, 7) offsets d_k z_k
    r: Array  # (3, 7) lever arms
    M: Array  # (7, 6) the augmented system [A | b], transposed
    M0: Array  # (7, 6) its copy before elimination
    f: Array  # (5,) multipliers
    y: Array  # (6,) solution
    qdot: Array  # (7,) q̇
    winv: Array  # (7,) W⁻¹
    logb: Array  # (N,) log b_j(o)
    new: Array  # (N,) new scores
    obs: Array  # (N,) observation
    wd: Array  # (3,) ω_d
    xd: Array  # (6,) ẋ
    q_new: Array  # (7,) q_{t+1}
    weights: Array  # (7,) weights
    grad_abs: Array  # (7,) |∂H/∂q|
    mq: Array  # (4,) stylus quaternion
    Jw: Array  # (6, 7) J W⁻¹
    omega_i: Array  # (3,) the master's ω in the WMRA frame (rad/s)
    v_mm: Array  # (3,) the master's v in the WMRA frame (mm/s)


class Stage(NamedTuple):
    """Record rows of the last ``_STAGE`` frames of one trial, frame-major (each frame's row is
    contiguous, as the frame writes it), copied field by field into the record's (B, ·, T)
    columns when full: writing the columns frame by frame touches a page per field."""

    f: Array  # (_STAGE, width)
    i: IntArray  # (_STAGE, 2)
    b: BoolArray  # (_STAGE, 3)


#: frames per stage (its float rows, 64 × ~53 × 8 B, stay in the first-level cache)
_STAGE = 64


_N = 7
_JIT = {"fastmath": False, "error_model": "numpy", "nogil": True}
#: the per-frame code runs without numba's reference counting (``_nrt=False``): it allocates
#: nothing (its work arrays come from the drivers), and the atomic reference-count updates of
#: the arrays it passes around otherwise cost several times its arithmetic
_HOT = {**_JIT, "_nrt": False}
#: the pieces of the frame (kinematics, solve, decoder, quaternion) are inlined into the frame
#: (numba's IR inlining): a call between compiled functions passes every field of every record
#: as a separate argument, which cost about as much as the kinematics, the solve and the
#: decoder together. The frame itself stays one call from its driver: inlining it too saves
#: another ~90 ns per frame-step but doubles the cold compile time (10 s → 17 s here).
_INLINE = {**_HOT, "inline": "always"}


def _jit(options: dict) -> Callable[[Callable], Callable]:
    """``numba.njit`` with ``options``, cached on disk where it can be (:func:`njit_cached`)."""
    return njit_cached(**options)


_NAN = math.nan
#: the open loop's empty twist and stylus-quaternion streams (``_run`` derives both; never
#: written: they hold no frames)
_NO_TWIST = np.empty((1, 0, 3))
_NO_QUAT = np.empty((1, 0, 4))


@_jit(_INLINE)
def _nan_max(a, b):  # pragma: no cover - compiled
    """max(a, b) that propagates NaN, as ``np.maximum`` (and ``ndarray.max``) do."""
    return a if math.isnan(a) or a >= b else b


@_jit(_INLINE)
def _chain(q, table, Rg, pg, J, sc):  # pragma: no cover - compiled
    """Gripper pose (Rg 3×3, pg mm) and Jacobian J (6×7, [v; ω]) of one trial's q (7,).

    The recursion and the order of every product and sum of ``WMRA._kinematics``: frame
    columns e_z, x_0, y_0, x_1, y_1, ... (``cols``), joint i maps (cols[2i], cols[2i+1]) to
    (x_{i+1}, y_{i+1}); z_{k+1} = −σ_k y_k; lever arms summed from the tool inward.
    """
    cols, D, r = sc.cols, sc.D, sc.r
    for c in range(3):
        cols[0, c] = 0.0
        cols[1, c] = 0.0
        cols[2, c] = 0.0
    cols[0, 2] = 1.0
    cols[1, 0] = 1.0
    cols[2, 1] = 1.0
    for i in range(_N):
        t = math.tan(q[i] * 0.5)
        t2 = -2.0 / (t * t + 1.0)
        neg_sin = t * t2
        cos_q = t * neg_sin + 1.0
        k00 = neg_sin * table[1, i]
        k01 = cos_q
        k10 = cos_q * table[2, i]
        k11 = neg_sin
        for c in range(3):
            a = cols[2 * i, c]
            b = cols[2 * i + 1, c]
            cols[2 * i + 3, c] = k00 * a + k01 * b
            cols[2 * i + 4, c] = k10 * a + k11 * b
    # joint axes z_k (rows 3-5 of J) and offsets D = d_k z_k
    for k in range(_N):
        for c in range(3):
            z = cols[2 + 2 * k, c] * table[3, k]
            J[3 + c, k] = z
            D[c, k] = z * table[0, k]
    # lever arms r_k = Σ_{i ≥ k} d_i z_i, from the tool inward
    for c in range(3):
        r[c, _N - 1] = D[c, _N - 1]
    for k in range(_N - 2, -1, -1):
        for c in range(3):
            r[c, k] = r[c, k + 1] + D[c, k]
    for k in range(_N):
        zx, zy, zz = J[3, k], J[4, k], J[5, k]
        rx, ry, rz = r[0, k], r[1, k], r[2, k]
        J[0, k] = zy * rz - zz * ry
        J[1, k] = zz * rx - zx * rz
        J[2, k] = zx * ry - zy * rx
    for c in range(3):
        Rg[c, 0] = cols[2 * _N + 1, c]
        Rg[c, 1] = cols[2 * _N + 2, c]
        Rg[c, 2] = J[3 + c, _N - 1]
        pg[c] = r[c, 0]


@_jit(_INLINE)
def _forward(M, f):  # pragma: no cover - compiled
    """Forward elimination of [A | b] stored transposed (7 × 6), as ``WMRA._forward``."""
    for j in range(5):
        piv = M[j, j]
        for m in range(5 - j):
            f[m] = M[j, j + 1 + m] / piv
        for a in range(6 - j):
            c = j + 1 + a
            mcj = M[c, j]
            for m in range(5 - j):
                M[c, j + 1 + m] = M[c, j + 1 + m] - mcj * f[m]


@_jit(_INLINE)
def _step(q, xd, gprev, J, arm, dt, sc):  # pragma: no cover - compiled
    """One USF resolved-rate step of one trial (``WMRA.step``'s law); returns (λ², w).

    Fills sc.q_new, sc.weights and sc.grad_abs (7,). Rules: weights 1 + |∂H/∂q_i| where
    |∂H/∂q_i| ≥ grad_prev_i and q_i is strictly inside its range; w = sqrt(det(J W⁻¹ Jᵀ));
    λ² = k0 (1 − w/w0)² below w0; q̇ = W⁻¹ Jᵀ (J W⁻¹ Jᵀ + λ² I)⁻¹ ẋ; |q̇| clamp (the whole
    vector scaled, or each joint saturated: ``arm.per_joint``); a joint whose step would
    reach or pass a limit moving outward is stopped; q_new clipped into range.
    """
    table, w0, k0, qdot_max = arm.table, arm.w0, arm.k0, arm.qdot_max
    M, M0, f, y, qdot, winv = sc.M, sc.M0, sc.f, sc.y, sc.qdot, sc.winv
    q_new, weights, grad_abs = sc.q_new, sc.weights, sc.grad_abs
    for k in range(_N):
        u = table[5, k] - q[k]
        v = q[k] - table[4, k]
        uv = u * v
        num = abs(v - u) * table[6, k]
        g = num / (uv * uv)
        grad_abs[k] = g
        if g >= gprev[k] and uv > 0.0:
            weights[k] = g + 1.0
        else:
            weights[k] = 1.0
        winv[k] = 1.0 / weights[k]
    # J W⁻¹ Jᵀ: each entry a sum of (J W⁻¹)_ik J_jk over the joints in order (WMRA._gram)
    Jw = sc.Jw
    for i in range(6):
        for k in range(_N):
            Jw[i, k] = J[i, k] * winv[k]
    for i in range(6):
        for j in range(i, 6):
            s = Jw[i, 0] * J[j, 0]
            for k in range(1, _N):
                s = s + Jw[i, k] * J[j, k]
            M[i, j] = s
            M[j, i] = s
    for i in range(6):
        M[6, i] = xd[i]
    for i in range(7):
        for j in range(6):
            M0[i, j] = M[i, j]
    _forward(M, f)
    det = M[0, 0]
    for j in range(1, 6):
        det = det * M[j, j]
    if not det > 0.0:  # zero, negative or NaN: numerically singular, the strongest damping
        det = 0.0
    w = math.sqrt(det)
    damping = 0.0
    if w < w0:
        ratio = 1.0 - w / w0
        ratio = ratio * ratio
        damping = ratio * k0
        for i in range(7):
            for j in range(6):
                M[i, j] = M0[i, j]
        for j in range(6):
            M[j, j] = M[j, j] + damping
        _forward(M, f)
    # back substitution
    for j in range(5, -1, -1):
        y[j] = M[6, j] / M[j, j]
        for r in range(j):
            M[6, r] = M[6, r] - M[j, r] * y[j]
    for k in range(_N):
        s = J[0, k] * y[0]
        for r in range(1, 6):
            s = s + J[r, k] * y[r]
        qdot[k] = s * winv[k]
    if arm.per_joint:
        for k in range(_N):
            if qdot[k] > qdot_max:
                qdot[k] = qdot_max
            if qdot[k] < -qdot_max:
                qdot[k] = -qdot_max
    else:
        peak = abs(qdot[0])
        for k in range(1, _N):
            peak = _nan_max(peak, abs(qdot[k]))
        scale = qdot_max / peak
        if scale > 1.0:
            scale = 1.0
        for k in range(_N):
            qdot[k] = qdot[k] * scale
    for k in range(_N):
        qd = qdot[k]
        q_next = qd * dt + q[k]
        if (q_next >= table[5, k] and qd > 0.0) or (q_next <= table[4, k] and qd < 0.0):
            qd = 0.0
        qn = qd * dt + q[k]
        if qn > table[5, k]:
            qn = table[5, k]
        if qn < table[4, k]:
            qn = table[4, k]
        q_new[k] = qn
    return damping, w


#: the windowed-intention rule, the online decoder's own function compiled (one source)
_windowed_intention = _jit(_INLINE)(windowed_intention)


@_jit(_INLINE)
def _decode(obs, b, con, st, sc):  # pragma: no cover - compiled
    """One online step of trial b (``OnlineDecoder._batch_step``); returns (state, intention).

    Updates the trial's normalised scores, ring buffer, counts, last-seen frames, position,
    frame count and intention in place.
    """
    model = con.model
    log_pi, log_A, A = model.log_startprob, model.log_transmat, model.transmat
    wt, bias, lognorm = model.wt, model.bias, model.lognorm
    W = con.window
    scores = st.scores
    n = log_pi.shape[0]
    d = obs.shape[0]
    # eq. 5: log b_j(o) = c_j − Σ_r (Σ_{k ≤ r} o_k W_j[r, k] − (W_j μ_j)_r)²
    logb, new = sc.logb, sc.new
    for j in range(n):
        s = 0.0
        for r in range(d):
            y = obs[0] * wt[0, r * n + j]
            for k in range(1, r + 1):
                y = y + obs[k] * wt[k, r * n + j]
            y = y - bias[r * n + j]
            s = y * y if r == 0 else s + y * y
        logb[j] = lognorm[j] - s
    if con.decoder == 1:
        if st.started[b]:
            for j in range(n):
                m = scores[b, 0] + log_A[0, j]
                for i in range(1, n):
                    m = _nan_max(m, scores[b, i] + log_A[i, j])
                new[j] = m + logb[j]
        else:
            for j in range(n):
                new[j] = log_pi[j] + logb[j]
        state = 0
        for j in range(1, n):
            if new[j] > new[state]:
                state = j
        top = new[state]
        for j in range(n):
            scores[b, j] = new[j] - top
        code = state
    else:
        if st.started[b]:
            for j in range(n):
                pred = math.exp(scores[b, 0]) * A[0, j]
                for i in range(1, n):
                    pred = pred + math.exp(scores[b, i]) * A[i, j]
                new[j] = (math.log(pred) if pred > 0.0 else -math.inf) + logb[j]
        else:
            for j in range(n):
                new[j] = log_pi[j] + logb[j]
        m = new[0]
        for j in range(1, n):
            if new[j] > m:
                m = new[j]
        tot = math.exp(new[0] - m)
        for j in range(1, n):
            tot = tot + math.exp(new[j] - m)
        lse = m + math.log(tot)
        best = 0
        for j in range(n):
            scores[b, j] = new[j] - lse
            if scores[b, j] > scores[b, best]:
                best = j
        state = best if math.exp(scores[b, best]) >= con.threshold else st.dstate[b]
        code = n if state < 0 else state
    st.started[b] = True
    st.dstate[b] = state
    # window ring buffer: drop the oldest frame, add this one
    ring, counts, last = st.ring, st.counts, st.last
    p = st.pos[b]
    counts[b, ring[b, p]] -= 1
    counts[b, code] += 1
    ring[b, p] = code
    last[b, code] = st.seen[b]
    st.pos[b] = p + 1 if p + 1 < W else 0
    t_seen = st.seen[b] + 1
    st.seen[b] = t_seen
    result = _windowed_intention(counts[b], last[b], st.intention[b], t_seen, W, con.mean_rule)
    st.intention[b] = result
    return state, result


@_jit(_HOT)
def _frame(
    b,
    omega_i,
    v_mm,
    master_p,
    master_q,
    clutch,
    toggle,
    available,
    row,
    irow,
    brow,
    con,
    st,
    sc,
):  # pragma: no cover - compiled
    """One frame of trial b from the pose and Jacobian of its current q (the engine's frame).

    Writes the record row (layout ``con.offsets``), irow and brow; leaves q_{t+1} in
    sc.q_new and |∂H/∂q| in sc.grad_abs, and copies them into the trial's state.
    """
    offs, C, R_des, s_up, s_down = con.offsets, con.C, con.R_des, con.s_up, con.s_down
    table = con.arm.table
    q, gprev, Rg, pg, J = st.q, st.gprev, st.Rg, st.pg, st.J
    q_new, weights, grad_abs = sc.q_new, sc.weights, sc.grad_abs
    n = C.shape[0]
    o_obs, o_wi, o_wd, o_wn = offs[3], offs[4], offs[5], offs[6]
    o_damp, o_man, o_margin, o_mp = offs[7], offs[8], offs[9], offs[10]
    o_mq, o_ls, o_w = offs[11], offs[12], offs[13]
    # eq. 1 on the gripper z-axis of q_t
    obs, wd, xd = sc.obs, sc.wd, sc.xd
    for j in range(n):
        v = Rg[b, 0, 2] * C[j, 0] + Rg[b, 1, 2] * C[j, 1] + Rg[b, 2, 2] * C[j, 2]
        obs[j] = v
        row[o_obs + j] = v
    if con.decoder == 0:
        state = -1
        intent = -1
        for j in range(n):
            row[o_ls + j] = _NAN
    else:
        state, intent = _decode(obs, b, con, st, sc)
        for j in range(n):
            row[o_ls + j] = st.scores[b, j]
    assist = toggle and available and intent >= 0
    wi0, wi1, wi2 = omega_i[0], omega_i[1], omega_i[2]
    wn0, wn1, wn2 = wi0, wi1, wi2
    if intent >= 0:
        # eq. 10 from the gripper frame to the desired frame (replay.frame_math's order)
        for c in range(3):
            c1 = (c + 1) % 3
            c2 = (c + 2) % 3
            x0 = Rg[b, c1, 0] * R_des[intent, c2, 0] - Rg[b, c2, 0] * R_des[intent, c1, 0]
            x1 = Rg[b, c1, 1] * R_des[intent, c2, 1] - Rg[b, c2, 1] * R_des[intent, c1, 1]
            x2 = Rg[b, c1, 2] * R_des[intent, c2, 2] - Rg[b, c2, 2] * R_des[intent, c1, 2]
            wd[c] = 0.5 * (x0 + x1 + x2)
            row[o_wd + c] = wd[c]
        if assist:
            # eqs. 11-13 (model.scaling): s_down ω_i + (s_up − s_down)(ω_i·ω_p1) ω_p1
            norm_d = math.sqrt(wd[0] * wd[0] + wd[1] * wd[1] + wd[2] * wd[2])
            if not norm_d < 1e-9:
                p0, p1, p2 = wd[0] / norm_d, wd[1] / norm_d, wd[2] / norm_d
                a_p1 = wi0 * p0 + wi1 * p1 + wi2 * p2  # eq. 11
                gain = s_up - s_down
                if con.toward and not a_p1 > 0.0:
                    gain = 0.0
                g = gain * a_p1
                wn0 = s_down * wi0 + g * p0  # eqs. 12-13
                wn1 = s_down * wi1 + g * p1
                wn2 = s_down * wi2 + g * p2
    else:
        for c in range(3):
            row[o_wd + c] = _NAN
    xd[0], xd[1], xd[2] = v_mm[0], v_mm[1], v_mm[2]
    xd[3], xd[4], xd[5] = wn0, wn1, wn2
    damping, w = _step(q[b], xd, gprev[b], J[b], con.arm, con.dt, sc)
    margin = math.inf
    for k in range(_N):
        qk = q[b, k]
        row[offs[0] + k] = qk
        margin = -_nan_max(-margin, -min(qk - table[4, k], table[5, k] - qk))
        row[o_w + k] = weights[k]
    for i in range(3):
        for j in range(3):
            row[offs[1] + 3 * i + j] = Rg[b, i, j]
        row[offs[2] + i] = pg[b, i]
        row[o_wi + i] = omega_i[i]
        row[o_mp + i] = master_p[i]
    row[o_wn], row[o_wn + 1], row[o_wn + 2] = wn0, wn1, wn2
    row[o_damp] = damping
    row[o_man] = w
    row[o_margin] = margin
    for i in range(4):
        row[o_mq + i] = master_q[i]
    _quat(
        Rg[b, 0, 0], Rg[b, 0, 1], Rg[b, 0, 2], Rg[b, 1, 0], Rg[b, 1, 1], Rg[b, 1, 2],
        Rg[b, 2, 0], Rg[b, 2, 1], Rg[b, 2, 2], row, offs[14],
    )  # fmt: skip
    irow[0] = state
    irow[1] = intent
    brow[0] = toggle
    brow[1] = assist
    brow[2] = clutch
    st.assist_active[b] = assist
    for k in range(_N):
        q[b, k] = q_new[k]
        gprev[b, k] = grad_abs[k]


@_jit(_JIT)
def _scratch(n):  # pragma: no cover - compiled
    """The :class:`Scratch` of a frame with N configurations."""
    return Scratch(
        np.empty((2 * _N + 3, 3)),
        np.empty((3, _N)),
        np.empty((3, _N)),
        np.empty((7, 6)),
        np.empty((7, 6)),
        np.empty(5),
        np.empty(6),
        np.empty(_N),
        np.empty(_N),
        np.empty(n),
        np.empty(n),
        np.empty(n),
        np.empty(3),
        np.empty(6),
        np.empty(_N),
        np.empty(_N),
        np.empty(_N),
        np.empty(4),
        np.empty((6, _N)),
        np.empty(3),
        np.empty(3),
    )


def chain_batch(q: Array, table: Array, active: BoolArray, Rg: Array, pg: Array, J: Array) -> None:
    """Pose (Rg (B,3,3), pg (B,3) mm) and Jacobian J (B,6,7) of every active row of q (B,7).

    ``table`` is ``WMRA.kernel_constants().table``. The arrays must be C-contiguous float64
    (bool for ``active``) of these shapes: the compiled rows check no bounds. Plain Python
    around the compiled :func:`_chain_rows`: a compiled wrapper would link and optimise the
    kinematics once more (as ``run_open_loop`` calls the driver directly).
    """
    # np.int64, not 1: the driver's own call types the size so, and _scratch compiles once
    _chain_rows(q, table, active, Rg, pg, J, _scratch(np.int64(1)))


@_jit(_HOT)
def _chain_rows(q, table, active, Rg, pg, J, sc):  # pragma: no cover - compiled
    for b in range(q.shape[0]):
        if active[b]:
            _chain(q[b], table, Rg[b], pg[b], J[b], sc)


@_jit(_JIT)
def frame_batch(
    t,
    omega_i,
    v_mm,
    master_p,
    master_q,
    clutch,
    toggle,
    active,
    available,
    rec_f,
    rec_i,
    rec_b,
    con,
    st,
):  # pragma: no cover - compiled
    """Frame t of every active trial (closed loop), then the pose and Jacobian of q_{t+1}.

    Inputs are (B, ·) rows: master twist ω_i (rad/s) and v (mm/s) in the WMRA frame, stylus
    position (m) and quaternion (recorded), clutch, toggle, active and assist-available flags;
    the record rows rec_f (B, width), rec_i (B, 2), rec_b (B, 3); the constants ``con``
    (:class:`KernelConstants`) and the state ``st`` (:class:`TrialArrays`). State arrays are
    updated in place; rows that are not active are neither read nor written.

    It is ``_run``, the open loop's driver, run for one frame: every stream is a (B, 1, ·)
    view and the record rows are (B, ·, 1) views.
    """
    B = active.shape[0]
    lengths = np.empty(B, dtype=np.int64)
    for b in range(B):
        lengths[b] = 1 if active[b] else 0
    _run(
        lengths, omega_i.reshape(B, 1, 3), v_mm.reshape(B, 1, 3), master_p.reshape(B, 1, 3),
        np.empty((1, 0, 3, 3)), master_q.reshape(B, 1, 4), clutch.reshape(B, 1),
        toggle.reshape(B, 1), available, rec_f.reshape(B, rec_f.shape[1], 1),
        rec_i.reshape(B, 2, 1), rec_b.reshape(B, 3, 1), con, st, _scratch(con.C.shape[0]),
        _stage(rec_f.shape[1]),
    )  # fmt: skip


@_jit(_HOT)
def stylus_rows(
    first, R_cmd, p_cmd, active, clutch, prev_R, prev_p, dt, M, R_out, q_out, p_out, omega_i, v_mm
):  # pragma: no cover - compiled
    """The closed loop's operator command of one frame, every row: what a log would hold,
    and the master twist it drives (``replay.frame_math.stylus_rows``, bit for bit).

    A running row (every row on the first frame) takes the commanded stylus pose, an ended
    row keeps its previous one. The orientation goes rotation → quaternion (Shepperd, as
    :func:`_quat`) → rotation (``model.quat_to_matrix``), the representation a log stores,
    so an open-loop replay of the recorded run reproduces it bit for bit. The twist is the
    master mapping between the previous and this pose, zero on the first frame, for ended
    rows and while the clutch is pressed. Outputs are (B, ·) arrays written in place.
    """
    for b in range(R_cmd.shape[0]):
        take = first or active[b]
        R = R_cmd[b] if take else prev_R[b]
        p = p_cmd[b] if take else prev_p[b]
        _quat(
            R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2],
            q_out[b], 0,
        )  # fmt: skip
        _quat_matrix(q_out[b], R_out[b])
        for c in range(3):
            p_out[b, c] = p[c]
        # the first frame's "previous" pose is itself; one inlined call for both cases (each
        # inlined copy of the twist is compiled anew)
        R_prev = R_out[b] if first else prev_R[b]
        p_prev = p_out[b] if first else prev_p[b]
        _master_twist(
            R_prev, R_out[b], p_prev, p_out[b], active[b] and not clutch[b], dt, M, omega_i[b],
            v_mm[b],
        )  # fmt: skip


@_jit(_INLINE)
def _quat_matrix(q, R):  # pragma: no cover - compiled
    """``model.quat_to_matrix`` of one quaternion (normalised first), its operations in order."""
    x0, y0, z0, w0 = q[0], q[1], q[2], q[3]
    norm = math.sqrt(x0 * x0 + y0 * y0 + z0 * z0 + w0 * w0)
    x, y, z, w = x0 / norm, y0 / norm, z0 / norm, w0 / norm
    R[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[0, 1] = 2.0 * (x * y - z * w)
    R[0, 2] = 2.0 * (x * z + y * w)
    R[1, 0] = 2.0 * (x * y + z * w)
    R[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[1, 2] = 2.0 * (y * z - x * w)
    R[2, 0] = 2.0 * (x * z - y * w)
    R[2, 1] = 2.0 * (y * z + x * w)
    R[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@_jit(_HOT)
def _run(
    lengths,
    omega_all,
    v_all,
    p_all,
    R_all,
    mq_all,
    clutch_all,
    toggle_all,
    available,
    rec_f,
    rec_i,
    rec_b,
    con,
    st,
    sc,
    stage,
):  # pragma: no cover - compiled
    """The one driver of the frame: trial b runs frames 0..lengths[b]−1 of its streams.

    After each frame the pose and Jacobian of q_{t+1} (what the next frame and the operator
    see). The record is (B, ·, T): frame t of trial b fills column t, through the
    :class:`Stage`. With stylus orientations R_all (B, T, 3, 3) (the open loop) the master
    twist and the stylus quaternion are derived from the stylus poses; without (R_all holds no
    frames: the closed loop) they are read from omega_all, v_all (B, T, 3) and mq_all (B, T, 4).
    (A run-time test: a flag argument would be typed as a literal and compile the driver once
    per value.)
    """
    derive = R_all.shape[1] > 0
    q, Rg, pg, J = st.q, st.Rg, st.pg, st.J
    table = con.arm.table
    for b in range(q.shape[0]):
        for t0 in range(0, lengths[b], _STAGE):
            t1 = min(t0 + _STAGE, lengths[b])
            for t in range(t0, t1):
                if derive:
                    R = R_all[b, t]
                    # frame 0 has no increment: its "previous" pose is itself
                    tp = t - 1 if t > 0 else 0
                    _master_twist(
                        R_all[b, tp], R, p_all[b, tp], p_all[b, t], not clutch_all[b, t],
                        con.dt, con.master_to_wmra, sc.omega_i, sc.v_mm,
                    )  # fmt: skip
                    omega_i, v_mm = sc.omega_i, sc.v_mm
                    _quat(
                        R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0],
                        R[2, 1], R[2, 2], sc.mq, 0,
                    )  # fmt: skip
                    mq = sc.mq
                else:
                    omega_i, v_mm, mq = omega_all[b, t], v_all[b, t], mq_all[b, t]
                k = t - t0
                _frame(
                    b, omega_i, v_mm, p_all[b, t], mq, clutch_all[b, t],
                    toggle_all[b, t], available[b], stage.f[k], stage.i[k], stage.b[k], con,
                    st, sc,
                )  # fmt: skip
                _chain(q[b], table, Rg[b], pg[b], J[b], sc)
            _unstage(stage, rec_f[b], rec_i[b], rec_b[b], t0, t1)


@_jit(_INLINE)
def _master_twist(R_prev, R, p_prev, p, moving, dt, M, omega_i, v_mm):  # pragma: no cover
    """The master mapping of one frame, ``replay.frame_math.master_twist_mm`` for one row.

    ω_master = eq. 10 between the two stylus orientations / dt, v = Δp / dt (m/s), both
    mapped by M into the WMRA frame, zero unless ``moving``, v then in mm/s: the operations of
    the numpy function in its order, so both give the same bits (tested).
    """
    w0 = 0.0
    w1 = 0.0
    w2 = 0.0
    for c in range(3):
        c1 = (c + 1) % 3
        c2 = (c + 2) % 3
        x0 = R_prev[c1, 0] * R[c2, 0] - R_prev[c2, 0] * R[c1, 0]
        x1 = R_prev[c1, 1] * R[c2, 1] - R_prev[c2, 1] * R[c1, 1]
        x2 = R_prev[c1, 2] * R[c2, 2] - R_prev[c2, 2] * R[c1, 2]
        w = 0.5 * (x0 + x1 + x2) / dt  # eq. 10
        if c == 0:
            w0 = w
        elif c == 1:
            w1 = w
        else:
            w2 = w
    u0 = (p[0] - p_prev[0]) / dt
    u1 = (p[1] - p_prev[1]) / dt
    u2 = (p[2] - p_prev[2]) / dt
    for r in range(3):
        if moving:
            omega_i[r] = M[r, 0] * w0 + M[r, 1] * w1 + M[r, 2] * w2
            v_mm[r] = (M[r, 0] * u0 + M[r, 1] * u1 + M[r, 2] * u2) * 1000.0
        else:
            omega_i[r] = 0.0
            v_mm[r] = 0.0 * 1000.0


@_jit(_INLINE)
def _unstage(stage, f, i, bo, t0, t1):  # pragma: no cover - compiled
    """Copy frames t0..t1−1 of the stage into one trial's record columns f, i, bo (·, T)."""
    for c in range(f.shape[0]):
        for t in range(t0, t1):
            f[c, t] = stage.f[t - t0, c]
    for c in range(2):
        for t in range(t0, t1):
            i[c, t] = stage.i[t - t0, c]
    for c in range(3):
        for t in range(t0, t1):
            bo[c, t] = stage.b[t - t0, c]


@_jit(_JIT)
def _stage(width):  # pragma: no cover - compiled
    """A :class:`Stage` for records ``width`` floats wide."""
    return Stage(
        np.empty((_STAGE, width)),
        np.empty((_STAGE, 2), dtype=np.int64),
        np.empty((_STAGE, 3), dtype=np.bool_),
    )


@_jit(_INLINE)
def _quat(m00, m01, m02, m10, m11, m12, m20, m21, m22, out, o):  # pragma: no cover - compiled
    """Unit quaternion (x, y, z, w), w ≥ 0, of a rotation into out[o:o+4].

    Shepperd's method with the selections and the order of operations of
    ``replay.frame_math.rotation_to_quat``.
    """
    tw = 1.0 + m00 + m11 + m22
    tx = 1.0 + m00 - m11 - m22
    ty = 1.0 - m00 + m11 - m22
    tz = 1.0 - m00 - m11 + m22
    use_w = tw >= tx and tw >= ty and tw >= tz
    use_x = not use_w and tx >= ty and tx >= tz
    use_y = not use_w and not use_x and ty >= tz
    v = tw if use_w else (tx if use_x else (ty if use_y else tz))
    if v < 1e-300:
        v = 1e-300
    s = math.sqrt(v)
    h = 0.5 / s
    big = 0.5 * s
    d21, d02, d10 = (m21 - m12) * h, (m02 - m20) * h, (m10 - m01) * h
    s01, s02, s12 = (m01 + m10) * h, (m02 + m20) * h, (m12 + m21) * h
    if use_w:
        x, y, z, w = d21, d02, d10, big
    elif use_x:
        x, y, z, w = big, s01, s02, d21
    elif use_y:
        x, y, z, w = s01, big, s12, d02
    else:
        x, y, z, w = s02, s12, big, d10
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0.0:
        norm = -norm
    out[o] = x / norm
    out[o + 1] = y / norm
    out[o + 2] = z / norm
    out[o + 3] = w / norm


# ---- the Python side: constants and per-batch state -------------------------------------------


#: the record fields whose start column the kernels take, in this order
RECORD_FIELDS = (
    "q",
    "gripper_R",
    "gripper_p",
    "obs",
    "omega_i",
    "omega_d",
    "omega_new",
    "damping",
    "manipulability",
    "margin",
    "master_p",
    "master_q",
    "log_scores",
    "weights",
    "gripper_q",
)


class FrameKernel:
    """The constants of one engine (arm, model, configurations, options) in kernel form.

    Args:
        wmra: the arm (its DH table, limits, damping constants and rate clamp).
        hmm: the intention model, or None (no recognition: states and intentions −1).
        alignment_vectors: (N, 3) C_j of eq. 1.
        desired_rotations: (N, 3, 3) the configurations' desired gripper frames.
        config: the engine's options (window, rule, decoder, scaling, dt).
        offsets: start columns of the record's fields, in the order of ``RECORD_FIELDS``.

    Raises:
        ReplayError: offsets of the wrong length.
    """

    def __init__(
        self,
        wmra: WMRA,
        hmm: GaussianHMM | None,
        alignment_vectors: Array,
        desired_rotations: Array,
        config: EngineConfig,
        offsets: Sequence[int],
    ) -> None:
        offs = np.asarray(offsets, dtype=np.int64)
        if offs.shape != (len(RECORD_FIELDS),):
            raise ReplayError(
                f"kernel offsets: expected {len(RECORD_FIELDS)} columns {RECORD_FIELDS}, "
                f"got {offs.shape}"
            )
        C = np.ascontiguousarray(alignment_vectors, dtype=np.float64)
        n = C.shape[0]
        if hmm is None:
            model = HMMKernelArrays(
                log_startprob=np.zeros(n),
                log_transmat=np.zeros((n, n)),
                transmat=np.zeros((n, n)),
                wt=np.zeros((n, n * n)),
                bias=np.zeros(n * n),
                lognorm=np.zeros(n),
            )
        else:
            model = hmm.kernel_arrays()
        self.n = n
        #: the constants record the kernels take
        self.con = KernelConstants(
            offsets=offs,
            arm=wmra.kernel_constants(),
            dt=float(config.dt),
            master_to_wmra=np.ascontiguousarray(MASTER_TO_WMRA, dtype=np.float64),
            C=C,
            R_des=np.ascontiguousarray(desired_rotations, dtype=np.float64),
            s_up=float(config.s_up),
            s_down=float(config.s_down),
            toward=config.scaling_mode == "toward",
            decoder=DECODER_CODES["none" if hmm is None else config.decoder],
            mean_rule=config.rule == "mean",
            window=1 if hmm is None else int(config.window),
            threshold=float(config.filter_threshold),
            model=model,
        )

    def new_state(self, q0: Array, available: BoolArray) -> KernelState:
        """The state of B trials starting at joint angles q0 (B, 7)."""
        return KernelState(self, q0, available)


class KernelState:
    """B trials' joint angles, pose, Jacobian, |∂H/∂q| and online decoder, row per trial.

    ``arrays`` (:class:`TrialArrays`) is updated in place by the kernels; ``Rg``, ``pg`` (the
    pose of the current q, mm), ``intention`` and ``assist_active`` are what the operator
    sees.
    """

    def __init__(self, kernel: FrameKernel, q0: Array, available: BoolArray) -> None:
        self.k = kernel
        B = q0.shape[0]
        n, W = kernel.n, kernel.con.window
        self.B = B
        self.available = np.ascontiguousarray(available, dtype=np.bool_)
        counts = np.zeros((B, n + 1), dtype=np.int64)
        counts[:, n] = W  # the warm-up: every slot of the window holds "no state"
        self.arrays = TrialArrays(
            q=np.ascontiguousarray(q0, dtype=np.float64).copy(),
            gprev=np.zeros((B, _N)),  # no previous step: every joint starts weighted
            Rg=np.empty((B, 3, 3)),
            pg=np.empty((B, 3)),
            J=np.empty((B, 6, _N)),
            scores=np.zeros((B, n)),
            started=np.zeros(B, dtype=np.bool_),
            dstate=np.full(B, -1, dtype=np.int64),
            ring=np.full((B, W), n, dtype=np.int64),
            counts=counts,
            last=np.full((B, n + 1), -1, dtype=np.int64),
            pos=np.zeros(B, dtype=np.int64),
            seen=np.zeros(B, dtype=np.int64),
            intention=np.full(B, -1, dtype=np.int64),
            assist_active=np.zeros(B, dtype=np.bool_),
        )
        a = self.arrays
        announce_cold_compile(_chain_rows)
        chain_batch(a.q, kernel.con.arm.table, np.ones(B, dtype=np.bool_), a.Rg, a.pg, a.J)

    def _check_record(self, rec_f: Array, rec_i: IntArray, rec_b: BoolArray) -> None:
        """The record's trial axis and field widths: the kernel writes without bounds checks,
        so a wrong shape would corrupt memory instead of failing."""
        width = int(self.k.con.offsets[-1]) + 4  # the last field, the gripper quaternion
        for name, a, size in (("rec_f", rec_f, width), ("rec_i", rec_i, 2), ("rec_b", rec_b, 3)):
            if a.ndim < 2 or a.shape[0] != self.B or a.shape[1] < size:
                raise ReplayError(
                    f"kernel {name}: expected ({self.B}, >= {size}, ...), got {a.shape}"
                )

    @property
    def pose(self) -> tuple[Array, Array]:
        """The gripper pose of the current q: (B, 3, 3) and (B, 3) mm (live arrays)."""
        return self.arrays.Rg, self.arrays.pg

    @property
    def intention(self) -> IntArray:
        """(B,) the windowed intention displayed after the last frame (live array)."""
        return self.arrays.intention

    @property
    def assist_active(self) -> BoolArray:
        """(B,) whether the last frame applied the scaling (live array)."""
        return self.arrays.assist_active

    def frame(
        self,
        t: int,
        omega_i: Array,
        v_mm: Array,
        master_p: Array,
        master_q: Array | None,
        clutch: BoolArray,
        toggle: BoolArray,
        active: BoolArray,
        rec_f: Array,
        rec_i: IntArray,
        rec_b: BoolArray,
    ) -> None:
        """One frame of every active row (closed loop); see :func:`frame_batch`.

        Raises:
            ReplayError: record rows of the wrong shape (the kernel checks no bounds).
        """
        self._check_record(rec_f, rec_i, rec_b)
        announce_cold_compile(frame_batch, stylus_rows)
        c = np.ascontiguousarray
        mq = np.full((self.B, 4), np.nan) if master_q is None else c(master_q, dtype=np.float64)
        frame_batch(
            t, c(omega_i, dtype=np.float64), c(v_mm, dtype=np.float64),
            c(master_p, dtype=np.float64), mq, c(clutch, dtype=np.bool_),
            c(toggle, dtype=np.bool_), c(active, dtype=np.bool_), self.available,
            rec_f, rec_i, rec_b, self.k.con, self.arrays,
        )  # fmt: skip

    def run_open_loop(
        self,
        lengths: IntArray,
        p_all: Array,
        R_all: Array,
        clutch_all: BoolArray,
        toggle_all: BoolArray,
        rec_f: Array,
        rec_i: IntArray,
        rec_b: BoolArray,
    ) -> None:
        """Every frame of every trial of a fixed stylus stream (open loop), trial after trial.

        Everything is trial-major: the streams (B, T_max, ·) and the record rec_f
        (B, width, T_max), rec_i (B, 2, T_max), rec_b (B, 3, T_max), so one trial's frames
        read and write their own memory and its state stays in cache (a lockstep order would
        touch every trial's state and a new page of each stream per frame); a field of a
        trial is one contiguous run of its frames, the column the trial's result holds. Trial
        b runs frames 0..lengths[b]−1 from the state its rows hold (q, pose and Jacobian of
        q_0, decoder). The master twist of each frame is derived from the stylus poses R_all
        (B, T_max, 3, 3) and p_all (B, T_max, 3) (m) by :func:`_master_twist`, and the stylus
        quaternion columns with Shepperd's method, as the gripper's are.

        Raises:
            ReplayError: streams or record of the wrong shape (the kernel checks no bounds).
        """
        B = self.B
        T = int(np.max(lengths, initial=0))
        for name, a, tail in (
            ("p_all", p_all, (3,)),
            ("R_all", R_all, (3, 3)),
            ("clutch_all", clutch_all, ()),
            ("toggle_all", toggle_all, ()),
        ):
            if a.ndim != 2 + len(tail) or a.shape[0] != B or a.shape[1] < T or a.shape[2:] != tail:
                raise ReplayError(f"kernel {name}: expected ({B}, >= {T}, {tail}), got {a.shape}")
        if np.shape(lengths) != (B,):
            raise ReplayError(f"kernel lengths: expected ({B},), got {np.shape(lengths)}")
        self._check_record(rec_f, rec_i, rec_b)
        for name, shape in (("rec_f", rec_f.shape), ("rec_i", rec_i.shape), ("rec_b", rec_b.shape)):
            if len(shape) != 3 or shape[2] < T:
                raise ReplayError(f"kernel {name}: expected (B, ·, >= {T}), got {shape}")
        announce_cold_compile(_run)
        c = np.ascontiguousarray
        # _run itself, called from here: a compiled wrapper around it would link and optimise
        # the whole driver and frame once more (1.8 s of every cold compile), for the work
        # arrays, which are made here as cheaply (once per batch)
        _run(
            c(lengths, dtype=np.int64), _NO_TWIST, _NO_TWIST, c(p_all, dtype=np.float64),
            c(R_all, dtype=np.float64), _NO_QUAT, c(clutch_all, dtype=np.bool_),
            c(toggle_all, dtype=np.bool_), self.available, rec_f, rec_i, rec_b, self.k.con,
            self.arrays, _scratch(np.int64(self.k.n)), _stage(np.int64(rec_f.shape[1])),
        )  # fmt: skip
