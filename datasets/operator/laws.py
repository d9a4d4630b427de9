"""The simulated operator's per-frame laws, compiled (numba): one trial's row per call.

The model is described in :mod:`datasets.operator.model`; this module is its one source. Each
function takes a trial's row ``b`` of two records (``typing.NamedTuple``, which numba types
field by field): :class:`OperatorConstants` (the trials' parameters and the task's settings,
never written) and :class:`OperatorState` (everything the operator remembers, updated in
place). :func:`operator_reset` and :func:`operator_step` read only what a user sees of the
trial at that frame (the time, the gripper orientation, the displayed intention: the fields of
``replay.OperatorView`` they are given) and leave the answer (``replay.MasterCommand``'s
fields) in the state's ``cmd_*`` rows. The same two functions serve the lockstep protocol
(:class:`~datasets.operator.model.SimulatedOperators` called by the engine frame by frame,
through :func:`reset_rows` and :func:`step_rows`) and the fused closed loop
(:mod:`datasets.operator.loop`), so both give the same bits.

Random numbers. Each trial owns a SplitMix64 stream (Steele, Lea & Flood 2014: a 64-bit
counter advanced by the golden-ratio increment and passed through a fixed mixing function)
whose 64-bit seed is the first raw word of the trial's ``events`` generator (a child of its
``SeedSequence``, :func:`~datasets.operator.params.trial_streams`). A standard normal is
Box–Muller from two successive 53-bit uniforms (the cosine branch only). A trial's values
thus depend only on its seed and on how many it drew before, never on the batch, the
executor or the worker, and the compiled loop needs no refill from Python.

Per-frame work allocates nothing (numba's reference counting is off: ``_nrt=False``); rotation
products are written out term by term in a fixed order. ``fastmath`` is off.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from preshape.jit import njit_cached

__all__ = [
    "BRAKE",
    "DONE",
    "EVENT_CHANGE",
    "EVENT_ONSET",
    "HOLD",
    "MOVE",
    "PRESS",
    "RELEASE",
    "RETURN",
    "WAIT",
    "OperatorConstants",
    "OperatorState",
    "min_jerk",
    "operator_reset",
    "operator_step",
    "reset_rows",
    "standard_normal",
    "step_rows",
]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: the phases of an operator's row
WAIT, MOVE, BRAKE, PRESS, RETURN, RELEASE, HOLD, DONE = range(8)
#: event codes of ``OperatorState.ev_kind``
EVENT_ONSET, EVENT_CHANGE = 0, 1

#: a submovement that achieved less than this share of what was wanted found the arm blocked
_BLOCKED = 0.2
_MIN_LEARN2 = (2.0 * math.pi / 180.0) ** 2
_SMALL = 1e-6

_JIT = {"fastmath": False, "error_model": "numpy", "nogil": True, "_nrt": False}
_INLINE = {**_JIT, "inline": "always"}

# SplitMix64's constants, typed so numba keeps the arithmetic in wrapping uint64
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TWO_M53 = 2.0**-53


class OperatorConstants(NamedTuple):
    """The trials' parameters (one row per trial) and the task's settings.

    Per-trial rows: ``delay`` (frames of feedback delay), ``hist`` (ring length, delay + 2),
    ``key_rt``, ``pause``, ``sub_a``, ``sub_b``, ``peak``, ``gain``, ``adapt``, ``noise_k``,
    ``noise_floor``, ``map_sd``, ``map_tau``, ``press``, ``key_press``, ``tremor_scale``,
    ``start_rt``, ``change_frac``, ``tremor_f`` (B, 2) rad/s, ``tremor_ph`` (B, 2),
    ``drift_a``/``drift_f``/``drift_ph`` (B, 3, 3), ``change_to`` (−1 none), ``available``
    (the assistance key exists). Settings: see ``model.OperatorSettings``; ``every`` is the
    perception period in frames, ``goals`` (N, 3, 3) the configurations' frames, ``m_inv``
    the mental inverse of the axis map, ``limits`` (3,) the usable gimbal half-ranges.
    """

    delay: IntArray
    hist: IntArray
    key_rt: Array
    pause: Array
    sub_a: Array
    sub_b: Array
    peak: Array
    gain: Array
    adapt: Array
    noise_k: Array
    noise_floor: Array
    map_sd: Array
    map_tau: Array
    press: Array
    key_press: Array
    tremor_scale: Array
    start_rt: Array
    change_frac: Array
    tremor_f: Array
    tremor_ph: Array
    drift_a: Array
    drift_f: Array
    drift_ph: Array
    change_to: IntArray
    available: BoolArray
    dt: float
    every: int
    tolerance: float
    dwell: float
    max_duration: float
    accept_fraction: float
    stop_fraction: float
    overshoot_margin: float
    brake_s: float
    return_speed_factor: float
    return_max_s: float
    max_amplitude: float
    change_deadline_fraction: float
    detour: float
    goals: Array
    m_inv: Array
    limits: Array


class OperatorState(NamedTuple):
    """What B operators remember, one row per trial (updated in place), and their answer.

    The answer of the last call: ``cmd_R`` (B, 3, 3), ``cmd_p`` (B, 3) m, ``clutch``,
    ``toggle``, ``done``. Events: ``ev_n`` of them, ``ev_t`` (B, 2) s, ``ev_kind``
    (``EVENT_ONSET``/``EVENT_CHANGE``) and ``ev_goal`` (configuration index). ``z`` (B, 7) is
    the plan's work row of normals; ``rng`` (B,) the SplitMix64 counters.
    """

    phase: IntArray
    k: IntArray
    timer: Array
    extra_wait: Array
    seg_R: Array  # noqa: N815
    seg_K1: Array  # noqa: N815
    seg_K2: Array  # noqa: N815
    phi: Array
    phi_rate: Array
    sub_t: Array
    sub_T: Array  # noqa: N815
    sub_A: Array  # noqa: N815
    sub_min: Array
    brake_rate: Array
    pending_dir: Array
    hold: Array
    err_vec: Array
    err: Array
    err_prev: Array
    shown: IntArray
    R_seen: Array
    log_gain: Array
    plan_R_seen: Array  # noqa: N815
    plan_want: Array
    learn: BoolArray
    blocked: IntArray
    onset: BoolArray
    key_pending: BoolArray
    key_due: Array
    changed: BoolArray
    e0: Array
    map_t: Array
    mapping: Array
    goal: IntArray
    hist_R: Array  # noqa: N815
    hist_I: IntArray  # noqa: N815
    rng: NDArray[np.uint64]
    z: Array
    work: Array
    cmd_R: Array  # noqa: N815
    cmd_p: Array
    clutch: BoolArray
    toggle: BoolArray
    done: BoolArray
    ev_n: IntArray
    ev_t: Array
    ev_kind: IntArray
    ev_goal: IntArray


# ---- random numbers ------------------------------------------------------------------------


@njit_cached(**_INLINE)
def _next_u64(s, b):  # pragma: no cover - compiled
    """SplitMix64: advance row b's counter and mix it."""
    x = s.rng[b] + _GOLDEN
    s.rng[b] = x
    x = (x ^ (x >> _S30)) * _MIX1
    x = (x ^ (x >> _S27)) * _MIX2
    return x ^ (x >> _S31)


@njit_cached(**_JIT)
def standard_normal(s, b):  # pragma: no cover - compiled
    """The next standard normal of row b's stream (Box–Muller, cosine branch)."""
    u1 = (float(_next_u64(s, b) >> _S11) + 1.0) * _TWO_M53  # (0, 1]
    u2 = float(_next_u64(s, b) >> _S11) * _TWO_M53  # [0, 1)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@njit_cached(**_INLINE)
def _lognormal(s, b, median, sigma):  # pragma: no cover - compiled
    return median * math.exp(sigma * standard_normal(s, b))


# ---- rotations of one row ----------------------------------------------------------------------


@njit_cached(**_INLINE)
def _log_map(M, out):  # pragma: no cover - compiled
    """Rotation vector θ·axis of M into out (θ in [0, π]); returns θ. Within ~1e-6 rad of π
    the axis comes from the symmetric part."""
    v0 = 0.5 * (M[2, 1] - M[1, 2])
    v1 = 0.5 * (M[0, 2] - M[2, 0])
    v2 = 0.5 * (M[1, 0] - M[0, 1])
    s = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    c = 0.5 * (M[0, 0] + M[1, 1] + M[2, 2] - 1.0)
    theta = math.atan2(s, c)
    if s < 1e-6 and c < 0.0:
        d0, d1, d2 = M[0, 0], M[1, 1], M[2, 2]
        col = 0 if (d0 >= d1 and d0 >= d2) else (1 if d1 >= d2 else 2)
        a0 = 0.5 * (M[0, col] + M[col, 0]) + (1.0 if col == 0 else 0.0)
        a1 = 0.5 * (M[1, col] + M[col, 1]) + (1.0 if col == 1 else 0.0)
        a2 = 0.5 * (M[2, col] + M[col, 2]) + (1.0 if col == 2 else 0.0)
        n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        out[0], out[1], out[2] = math.pi * a0 / n, math.pi * a1 / n, math.pi * a2 / n
        return math.pi
    safe = s if s > 0.0 else 1.0
    factor = 1.0 + theta * theta / 6.0 if theta < _SMALL else theta / safe
    out[0], out[1], out[2] = factor * v0, factor * v1, factor * v2
    return theta


@njit_cached(**_INLINE)
def _exp_map(r0, r1, r2, R):  # pragma: no cover - compiled
    """Rotation matrix of the rotation vector (r0, r1, r2) into R (Rodrigues)."""
    t2 = r0 * r0 + r1 * r1 + r2 * r2
    theta = math.sqrt(t2)
    if theta < _SMALL:
        a = 1.0 - t2 / 6.0
        c = 0.5 - t2 / 24.0
    else:
        a = math.sin(theta) / theta
        c = (1.0 - math.cos(theta)) / t2
    R[0, 0] = 1.0 + c * (r0 * r0 - t2)
    R[1, 1] = 1.0 + c * (r1 * r1 - t2)
    R[2, 2] = 1.0 + c * (r2 * r2 - t2)
    R[0, 1] = -a * r2 + c * r0 * r1
    R[1, 0] = a * r2 + c * r0 * r1
    R[0, 2] = a * r1 + c * r0 * r2
    R[2, 0] = -a * r1 + c * r0 * r2
    R[1, 2] = -a * r0 + c * r1 * r2
    R[2, 1] = a * r0 + c * r1 * r2


@njit_cached(**_INLINE)
def _mul_t(A, B, out):  # pragma: no cover - compiled
    """out = A Bᵀ (3 × 3), each sum in index order."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[j, 0] + A[i, 1] * B[j, 1] + A[i, 2] * B[j, 2]


@njit_cached(**_INLINE)
def _stylus(s, b, R):  # pragma: no cover - compiled
    """The stylus orientation without tremor: R_seg + sin φ·K R_seg + (1 − cos φ)·K² R_seg."""
    sn = math.sin(s.phi[b])
    cs = 1.0 - math.cos(s.phi[b])
    for i in range(3):
        for j in range(3):
            R[i, j] = s.seg_R[b, i, j] + sn * s.seg_K1[b, i, j] + cs * s.seg_K2[b, i, j]


# ---- the model's laws --------------------------------------------------------------------------


@njit_cached(**_JIT)
def min_jerk(tau):  # pragma: no cover - compiled
    """The minimum-jerk position s(τ) = τ³(10 + τ(−15 + 6τ)) on τ clipped to [0, 1]
    (Flash & Hogan 1985); its peak speed is 1.875 at τ = ½."""
    t = 0.0 if tau < 0.0 else (1.0 if tau > 1.0 else tau)
    return t * t * t * (10.0 + t * (-15.0 + 6.0 * t))


@njit_cached(**_INLINE)
def _event(s, b, t, kind, goal):  # pragma: no cover - compiled
    n = s.ev_n[b]
    if n < s.ev_t.shape[1]:
        s.ev_t[b, n] = t
        s.ev_kind[b, n] = kind
        s.ev_goal[b, n] = goal
        s.ev_n[b] = n + 1


@njit_cached(**_INLINE)
def _error(c, s, b):  # pragma: no cover - compiled
    """The perceived error log(G R_seenᵀ) to the current goal, and its norm."""
    M = s.work[b, 0]
    _mul_t(c.goals[s.goal[b]], s.R_seen[b], M)
    e = s.err_vec[b]
    _log_map(M, e)
    s.err[b] = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])


@njit_cached(**_INLINE)
def _brake(s, b):  # pragma: no cover - compiled
    s.brake_rate[b] = s.phi_rate[b]
    s.sub_t[b] = 0.0
    s.phase[b] = BRAKE


@njit_cached(**_INLINE)
def _wait(c, s, b):  # pragma: no cover - compiled
    """Pause to re-plan (intermittent control), plus any reaction still owed."""
    s.phase[b] = WAIT
    s.timer[b] = _lognormal(s, b, c.pause[b], 0.3) + s.extra_wait[b]
    s.extra_wait[b] = 0.0


@njit_cached(**_INLINE)
def _change_goal(c, s, b, t):  # pragma: no cover - compiled
    """The supervisor asks for the other part: brake, react, go on to the new goal."""
    s.changed[b] = True
    s.goal[b] = c.change_to[b]
    _event(s, b, t, EVENT_CHANGE, s.goal[b])
    react = _lognormal(s, b, c.start_rt[b], 0.2)
    ph = s.phase[b]
    if ph == MOVE:
        _brake(s, b)
    s.learn[b] = False
    if ph == WAIT or ph == HOLD:  # noqa: SIM109 (numba: no tuple membership)
        s.phase[b] = WAIT
        s.timer[b] = max(s.timer[b], 0.0) + react
    else:  # braking or clutching: react at the next pause
        s.extra_wait[b] = react
    s.hold[b] = 0.0


@njit_cached(**_INLINE)
def _key_pause(c, s, b):  # pragma: no cover - compiled
    """Pressing the key pauses the movement: a moving stylus brakes, the next plan waits."""
    ph = s.phase[b]
    if ph == MOVE:
        _brake(s, b)
    if ph == WAIT:
        s.timer[b] = max(s.timer[b], 0.0) + c.key_press[b]
    if ph != WAIT and ph != HOLD and ph != DONE:
        s.extra_wait[b] += c.key_press[b]


@njit_cached(**_INLINE)
def _assistance_key(c, s, b, t):  # pragma: no cover - compiled
    """Toggle assistance off when the shown intention is wrong, on when it is right; a
    reaction in progress is dropped if the display changes back first."""
    shown = s.shown[b]
    decided = shown >= 0
    wrong = decided and shown != s.goal[b]
    right = decided and shown == s.goal[b]
    want = (s.toggle[b] and wrong) or (not s.toggle[b] and right)
    if not want:
        s.key_pending[b] = False
    elif not s.key_pending[b]:
        s.key_pending[b] = True
        s.key_due[b] = t + _lognormal(s, b, c.key_rt[b], 0.3)
    if s.key_pending[b] and t >= s.key_due[b]:
        s.toggle[b] = not s.toggle[b]
        s.key_pending[b] = False
        _key_pause(c, s, b)


@njit_cached(**_INLINE)
def _perceive(c, s, b, t):  # pragma: no cover - compiled
    """Look at the (delayed) gripper and display; react to what is seen."""
    k = s.k[b]
    seen = max(k - c.delay[b], 0) % c.hist[b]
    for i in range(3):
        for j in range(3):
            s.R_seen[b, i, j] = s.hist_R[b, seen, i, j]
    s.shown[b] = s.hist_I[b, seen]
    _error(c, s, b)
    err_rate = (s.err[b] - s.err_prev[b]) / (c.every * c.dt)
    s.err_prev[b] = s.err[b]
    if not s.changed[b] and (
        s.err[b] <= (1.0 - c.change_frac[b]) * s.e0[b]
        or t >= c.change_deadline_fraction * c.max_duration
    ):
        _change_goal(c, s, b, t)
        _error(c, s, b)
        s.err_prev[b] = s.err[b]
        err_rate = 0.0
    if c.available[b]:
        _assistance_key(c, s, b, t)
    err = s.err[b]
    if s.phase[b] == MOVE:
        s.sub_min[b] = min(s.sub_min[b], err)
        # predictive stop: where will the error be when a brake begun now has ended, given
        # that what is seen is feedback_delay old (a forward model, Miall et al. 1993)
        ahead = c.delay[b] * c.dt + 0.5 * c.brake_s
        predicted = err + min(err_rate, 0.0) * ahead
        if predicted < c.stop_fraction * c.tolerance or err > s.sub_min[b] + c.overshoot_margin:
            _brake(s, b)
    if s.phase[b] == HOLD:
        if err < c.tolerance:
            s.hold[b] = s.hold[b] + c.every * c.dt
            if s.hold[b] >= c.dwell:
                s.phase[b] = DONE
        else:
            s.phase[b] = WAIT
            s.timer[b] = 0.0


@njit_cached(**_INLINE)
def _new_segment(s, b, a0, a1, a2):  # pragma: no cover - compiled
    """Start a segment about (a0, a1, a2) from the current orientation; returns its norm."""
    R = s.work[b, 1]
    _stylus(s, b, R)
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    d = n if n > 0.0 else 1.0
    u0, u1, u2 = a0 / d, a1 / d, a2 / d
    K = s.work[b, 2]
    K[0, 0], K[0, 1], K[0, 2] = 0.0, -u2, u1
    K[1, 0], K[1, 1], K[1, 2] = u2, 0.0, -u0
    K[2, 0], K[2, 1], K[2, 2] = -u1, u0, 0.0
    for i in range(3):
        for j in range(3):
            s.seg_R[b, i, j] = R[i, j]
    for i in range(3):
        for j in range(3):
            s.seg_K1[b, i, j] = K[i, 0] * R[0, j] + K[i, 1] * R[1, j] + K[i, 2] * R[2, j]
    K1 = s.seg_K1[b]
    for i in range(3):
        for j in range(3):
            s.seg_K2[b, i, j] = K[i, 0] * K1[0, j] + K[i, 1] * K1[1, j] + K[i, 2] * K1[2, j]
    s.phi[b] = 0.0
    s.phi_rate[b] = 0.0
    s.sub_t[b] = 0.0
    return n


@njit_cached(**_INLINE)
def _learn_gain(c, s, b):  # pragma: no cover - compiled
    """Compare what the last submovement did to the gripper with what was wanted."""
    if not s.learn[b]:
        return
    s.learn[b] = False
    w = s.plan_want[b]
    w2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    M = s.work[b, 0]
    _mul_t(s.R_seen[b], s.plan_R_seen[b], M)
    seen = s.work[b, 3, 0]
    _log_map(M, seen)
    if not w2 > _MIN_LEARN2:
        return
    raw = (seen[0] * w[0] + seen[1] * w[1] + seen[2] * w[2]) / w2
    # hardly any progress: the arm is blocked (a joint limit, a singularity), which is no
    # gain to learn; twice in a row and the operator tries a way around
    if raw < _BLOCKED:
        s.blocked[b] += 1
        return
    s.blocked[b] = 0
    ratio = min(max(raw, 0.5), 4.0)
    s.log_gain[b] = s.log_gain[b] + c.adapt[b] * (math.log(ratio) - s.log_gain[b])


@njit_cached(**_INLINE)
def _plan(c, s, b, t):  # pragma: no cover - compiled
    """Plan the next submovement on the perceived error (or hold, or clutch)."""
    if not s.onset[b]:
        s.onset[b] = True
        _event(s, b, t, EVENT_ONSET, s.goal[b])
    _learn_gain(c, s, b)
    e = s.err[b]
    tol = c.tolerance
    if e < c.accept_fraction * tol or (e < tol and s.blocked[b] >= 1):
        s.phase[b] = HOLD
        s.hold[b] = 0.0
        return
    z = s.z[b]
    for i in range(7):
        z[i] = standard_normal(s, b)
    # direction error: exact Ornstein–Uhlenbeck update over the time since the last plan
    rho = math.exp(-max(t - s.map_t[b], 0.0) / c.map_tau[b])
    sd = c.map_sd[b] * math.sqrt(1.0 - rho * rho)
    mp = s.mapping[b]
    for i in range(3):
        mp[i] = rho * mp[i] + sd * z[i]
    s.map_t[b] = t
    gain = min(max(c.gain[b] * (1.0 + 0.05 * z[3]), 0.6), 1.1)
    A = min(gain * e, c.max_amplitude)
    ev = s.err_vec[b]
    w0, w1, w2 = ev[0] * (A / e), ev[1] * (A / e), ev[2] * (A / e)  # gripper rotation wanted
    if s.blocked[b] >= 2:
        # a way around: turn across the error (random side), then head for the goal again
        u0, u1, u2 = ev[0] / e, ev[1] / e, ev[2] / e
        x0 = u1 * z[6] - u2 * z[5]
        x1 = u2 * z[4] - u0 * z[6]
        x2 = u0 * z[5] - u1 * z[4]
        n = max(math.sqrt(x0 * x0 + x1 * x1 + x2 * x2), 1e-12)
        w0, w1, w2 = c.detour * x0 / n, c.detour * x1 / n, c.detour * x2 / n
        s.blocked[b] = 0
    # through the learnt gain and the imperfect mental inverse of the axis map
    g = math.exp(-s.log_gain[b])
    m0, m1, m2 = w0 * g, w1 * g, w2 * g
    E = s.work[b, 0]
    _exp_map(mp[0], mp[1], mp[2], E)
    r0 = E[0, 0] * m0 + E[0, 1] * m1 + E[0, 2] * m2
    r1 = E[1, 0] * m0 + E[1, 1] * m1 + E[1, 2] * m2
    r2 = E[2, 0] * m0 + E[2, 1] * m1 + E[2, 2] * m2
    Mi = c.m_inv
    a0 = Mi[0, 0] * r0 + Mi[0, 1] * r1 + Mi[0, 2] * r2
    a1 = Mi[1, 0] * r0 + Mi[1, 1] * r1 + Mi[1, 2] * r2
    a2 = Mi[2, 0] * r0 + Mi[2, 1] * r1 + Mi[2, 2] * r2
    # gimbal: shorten what does not fit; clutch when too little fits
    R = s.work[b, 1]
    _stylus(s, b, R)
    d = s.work[b, 3, 0]
    _log_map(R, d)
    f = math.inf
    for i in range(3):
        ai = a0 if i == 0 else (a1 if i == 1 else a2)
        L = c.limits[i]
        if ai > 0.0:
            f = min(f, (L - d[i]) / ai)
        elif ai < 0.0:
            f = min(f, (-L - d[i]) / ai)
    f = min(max(f, 0.0), 1.0)
    if f < 0.5:
        na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        s.pending_dir[b, 0], s.pending_dir[b, 1], s.pending_dir[b, 2] = a0 / na, a1 / na, a2 / na
        s.phase[b] = PRESS
        s.clutch[b] = True
        s.timer[b] = c.press[b] * math.exp(0.2 * z[4])
        s.learn[b] = False
        return
    a0, a1, a2 = a0 * f, a1 * f, a2 * f
    A_cmd = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    # Fitts in one space: the gripper rotation wanted against the gripper's tolerance; the
    # stylus amplitude only bounds the duration through the peak speed
    A_grip = f * math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    T = max(c.sub_a[b] + c.sub_b[b] * math.sqrt(A_grip / (2.0 * tol)), 1.875 * A_cmd / c.peak[b])
    # signal-dependent endpoint noise, proportional to the mean speed
    sd = c.noise_k[b] * A_cmd / T + c.noise_floor[b]
    s.sub_A[b] = _new_segment(s, b, a0 + sd * z[4], a1 + sd * z[5], a2 + sd * z[6])
    s.phase[b] = MOVE
    s.sub_T[b] = T
    s.sub_min[b] = e
    for i in range(3):
        for j in range(3):
            s.plan_R_seen[b, i, j] = s.R_seen[b, i, j]
    s.plan_want[b, 0], s.plan_want[b, 1], s.plan_want[b, 2] = w0 * f, w1 * f, w2 * f
    s.learn[b] = True


@njit_cached(**_INLINE)
def _start_return(c, s, b):  # pragma: no cover - compiled
    """Clutch pressed: turn the stylus back past the centre, away from the coming motion."""
    E = s.work[b, 0]
    L, p = c.limits, s.pending_dir[b]
    _exp_map(-0.25 * L[0] * p[0], -0.25 * L[1] * p[1], -0.25 * L[2] * p[2], E)
    R = s.work[b, 1]
    _stylus(s, b, R)
    M = s.work[b, 2]
    _mul_t(E, R, M)
    a = s.work[b, 3, 0]
    _log_map(M, a)
    n = _new_segment(s, b, a[0], a[1], a[2])
    T = 1.875 * n / (c.return_speed_factor * c.peak[b])
    s.phase[b] = RETURN
    s.sub_T[b] = min(max(T, 0.3), c.return_max_s)
    s.sub_A[b] = n


@njit_cached(**_INLINE)
def _command(c, s, b, t):  # pragma: no cover - compiled
    """The stylus pose with tremor about the segment's axis and postural drift; the flags."""
    o0 = math.sin(c.tremor_f[b, 0] * t + c.tremor_ph[b, 0])
    o1 = math.sin(c.tremor_f[b, 1] * t + c.tremor_ph[b, 1])
    a = s.phi[b] + (o0 + o1) * c.tremor_scale[b]
    sn = math.sin(a)
    cs = 1.0 - math.cos(a)
    for i in range(3):
        for j in range(3):
            s.cmd_R[b, i, j] = s.seg_R[b, i, j] + sn * s.seg_K1[b, i, j] + cs * s.seg_K2[b, i, j]
    for i in range(3):
        w0 = c.drift_a[b, i, 0] * math.sin(c.drift_f[b, i, 0] * t + c.drift_ph[b, i, 0])
        w1 = c.drift_a[b, i, 1] * math.sin(c.drift_f[b, i, 1] * t + c.drift_ph[b, i, 1])
        w2 = c.drift_a[b, i, 2] * math.sin(c.drift_f[b, i, 2] * t + c.drift_ph[b, i, 2])
        s.cmd_p[b, i] = w0 + w1 + w2
    s.done[b] = s.phase[b] == DONE


@njit_cached(**_INLINE)
def _see(c, s, b, R, intention):  # pragma: no cover - compiled
    slot = s.k[b] % c.hist[b]
    for i in range(3):
        for j in range(3):
            s.hist_R[b, slot, i, j] = R[i, j]
    s.hist_I[b, slot] = intention


@njit_cached(**_JIT)
def operator_reset(c, s, b, t, R, intention):  # pragma: no cover - compiled
    """Frame 0 of row b: the stylus at its neutral pose; the operator starts after its
    reaction time. Reads the time t (s), the gripper orientation R and the displayed
    intention only; leaves the command in ``s.cmd_*[b]``."""
    s.k[b] = 0
    for h in range(c.hist[b]):
        for i in range(3):
            for j in range(3):
                s.hist_R[b, h, i, j] = R[i, j]
        s.hist_I[b, h] = intention
    s.phase[b] = WAIT
    s.timer[b] = c.start_rt[b]
    _perceive(c, s, b, t)
    s.e0[b] = s.err[b]
    s.err_prev[b] = s.err[b]
    _command(c, s, b, t)


@njit_cached(**_JIT)
def operator_step(c, s, b, t, R, intention):  # pragma: no cover - compiled
    """One frame of row b (the model of ``datasets.operator.model``), from what a user sees:
    the time t (s), the gripper orientation R (3, 3), the displayed intention. Leaves the
    command in ``s.cmd_*[b]``."""
    s.k[b] += 1
    _see(c, s, b, R, intention)
    if s.phase[b] == DONE:
        _command(c, s, b, t)
        return
    dt = c.dt
    if s.k[b] % c.every == 0:
        _perceive(c, s, b, t)
    ph = s.phase[b]
    # submovements and clutched returns: the minimum-jerk angle along the segment's axis
    if ph == MOVE or ph == RETURN:  # noqa: SIM109 (numba: no tuple membership)
        s.sub_t[b] = s.sub_t[b] + dt
        angle = min_jerk(s.sub_t[b] / s.sub_T[b]) * s.sub_A[b]
        s.phi_rate[b] = (angle - s.phi[b]) / dt
        s.phi[b] = angle
        if s.sub_t[b] >= s.sub_T[b]:
            if ph == MOVE:
                _wait(c, s, b)
            else:
                s.phase[b] = RELEASE
                s.timer[b] = c.press[b]
    # a brake: the rate falls linearly to 0 over brake_s
    if s.phase[b] == BRAKE:
        s.sub_t[b] = s.sub_t[b] + dt
        x = 1.0 - s.sub_t[b] / c.brake_s
        s.phi[b] = s.phi[b] + s.brake_rate[b] * (x if x > 0.0 else 0.0) * dt
        if s.sub_t[b] >= c.brake_s:
            _wait(c, s, b)
    ph = s.phase[b]
    if ph == WAIT or ph == PRESS or ph == RELEASE:  # noqa: SIM109 (numba: no tuple membership)
        s.timer[b] = s.timer[b] - dt
        if s.timer[b] <= 0.0:
            if ph == PRESS:
                _start_return(c, s, b)
            elif ph == RELEASE:
                s.clutch[b] = False
                _wait(c, s, b)
                _plan(c, s, b, t)  # released: the plan follows at once
            else:
                _plan(c, s, b, t)
    _command(c, s, b, t)


@njit_cached(**_JIT)
def reset_rows(c, s, t, R, intention):  # pragma: no cover - compiled
    """:func:`operator_reset` of every row (the lockstep protocol's frame 0)."""
    for b in range(t.shape[0]):
        operator_reset(c, s, b, t[b], R[b], intention[b])


@njit_cached(**_JIT)
def step_rows(c, s, t, R, intention, active):  # pragma: no cover - compiled
    """:func:`operator_step` of every ``active`` row (the lockstep protocol's frame)."""
    for b in range(t.shape[0]):
        if active[b]:
            operator_step(c, s, b, t[b], R[b], intention[b])
