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
#: helpers called only from compiled code: no Python wrapper to build (most of the compile
#: time of a small function taking the records)
_INNER = {**_JIT, "no_cpython_wrapper": True, "no_cfunc_wrapper": True}

# SplitMix64's constants, typed so numba keeps the arithmetic in wrapping uint64
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TWO_M53 = 2.0**-53


#: the columns of ``OperatorState.f`` (floats), ``.i`` (integers and flags), ``.m`` (3 × 3
#: matrices) and ``.v`` (3-vectors), and of ``OperatorConstants.p`` (per-trial floats), ``.q``
#: (per-trial integers and flags) and ``.g`` (the task's settings), by name. One array per kind
#: keeps the records small: numba takes a record field by field, and a function taking records
#: of ~90 arrays cost ~1 s to compile (every law ~40 s, against ~4 s so)
STATE_FLOATS = (
    "timer",
    "extra_wait",
    "phi",
    "phi_rate",
    "sub_t",
    "sub_T",
    "sub_A",
    "sub_min",
    "brake_rate",
    "hold",
    "err",
    "err_prev",
    "log_gain",
    "key_due",
    "e0",
    "map_t",
)
STATE_INTS = (
    "phase",
    "k",
    "shown",
    "blocked",
    "goal",
    "ev_n",
    "learn",
    "onset",
    "key_pending",
    "changed",
    "clutch",
    "toggle",
    "done",
)
STATE_MATRICES = ("seg_R", "seg_K1", "seg_K2", "R_seen", "plan_R_seen", "cmd_R")
STATE_VECTORS = ("pending_dir", "err_vec", "plan_want", "mapping", "cmd_p")
TRIAL_FLOATS = (
    "key_rt",
    "pause",
    "sub_a",
    "sub_b",
    "peak",
    "gain",
    "adapt",
    "noise_k",
    "noise_floor",
    "map_sd",
    "map_tau",
    "press",
    "key_press",
    "tremor_scale",
    "start_rt",
    "change_frac",
)
TRIAL_INTS = ("delay", "hist", "change_to", "available")
SETTINGS = (
    "dt",
    "tolerance",
    "dwell",
    "max_duration",
    "accept_fraction",
    "stop_fraction",
    "overshoot_margin",
    "brake_s",
    "return_speed_factor",
    "return_max_s",
    "max_amplitude",
    "change_deadline_fraction",
    "detour",
)
(
    F_TIMER,
    F_EXTRA_WAIT,
    F_PHI,
    F_PHI_RATE,
    F_SUB_T,
    F_SUB_DUR,
    F_SUB_AMP,
    F_SUB_MIN,
    F_BRAKE_RATE,
    F_HOLD,
    F_ERR,
    F_ERR_PREV,
    F_LOG_GAIN,
    F_KEY_DUE,
    F_E0,
    F_MAP_T,
) = range(16)
(
    I_PHASE,
    I_K,
    I_SHOWN,
    I_BLOCKED,
    I_GOAL,
    I_EV_N,
    I_LEARN,
    I_ONSET,
    I_KEY_PENDING,
    I_CHANGED,
    I_CLUTCH,
    I_TOGGLE,
    I_DONE,
) = range(13)
M_SEG_R, M_SEG_K1, M_SEG_K2, M_R_SEEN, M_PLAN_R_SEEN, M_CMD_R = range(6)
V_PENDING_DIR, V_ERR_VEC, V_PLAN_WANT, V_MAPPING, V_CMD_P = range(5)
(
    P_KEY_RT,
    P_PAUSE,
    P_SUB_A,
    P_SUB_B,
    P_PEAK,
    P_GAIN,
    P_ADAPT,
    P_NOISE_K,
    P_NOISE_FLOOR,
    P_MAP_SD,
    P_MAP_TAU,
    P_PRESS,
    P_KEY_PRESS,
    P_TREMOR_SCALE,
    P_START_RT,
    P_CHANGE_FRAC,
) = range(16)
Q_DELAY, Q_HIST, Q_CHANGE_TO, Q_AVAILABLE = range(4)
(
    G_DT,
    G_TOLERANCE,
    G_DWELL,
    G_MAX_DURATION,
    G_ACCEPT_FRACTION,
    G_STOP_FRACTION,
    G_OVERSHOOT_MARGIN,
    G_BRAKE_S,
    G_RETURN_SPEED_FACTOR,
    G_RETURN_MAX_S,
    G_MAX_AMPLITUDE,
    G_CHANGE_DEADLINE_FRACTION,
    G_DETOUR,
) = range(13)


class OperatorConstants(NamedTuple):
    """The trials' parameters (one row per trial) and the task's settings (never written).

    Attributes:
        p: (B, len(TRIAL_FLOATS)) per-trial floats (``P_*`` columns): reaction times, pauses,
            the duration law, peak speed, gain, noise, mapping error, clutch and key times.
        q: (B, len(TRIAL_INTS)) per-trial integers (``Q_*``): the feedback delay in frames,
            the history ring's length (delay + 2), the goal asked for midway (−1 none),
            whether the assistance key exists.
        tremor: (B, 2, 2) the two tremor components' angular frequencies and phases.
        drift: (B, 3, 3, 3) the postural drift's amplitudes (m), angular frequencies and
            phases, per axis and component.
        g: (len(SETTINGS),) the task's settings (``G_*``; ``model.OperatorSettings``).
        every: the perception period in frames.
        goals: (N, 3, 3) the configurations' desired frames.
        m_inv: (3, 3) the operator's mental inverse of the master axis map.
        limits: (3,) the usable gimbal half-ranges (rad).
    """

    p: Array
    q: IntArray
    tremor: Array
    drift: Array
    g: Array
    every: int
    goals: Array
    m_inv: Array
    limits: Array


class OperatorState(NamedTuple):
    """What B operators remember, one row per trial (updated in place), and their answer.

    Attributes:
        f: (B, len(STATE_FLOATS)) floats (``F_*`` columns).
        i: (B, len(STATE_INTS)) integers and flags (``I_*``): the phase, the frame count,
            the intention seen, the goal, the answer's clutch, toggle and done flags.
        m: (B, len(STATE_MATRICES), 3, 3) matrices (``M_*``): the segment's Rodrigues terms,
            the gripper seen, the answer's stylus orientation ``M_CMD_R``.
        v: (B, len(STATE_VECTORS), 3) vectors (``V_*``): the answer's position ``V_CMD_P``.
        z: (B, 7) the plan's normals; ``work`` (B, 4, 3, 3) work matrices.
        hist_R: (B, H, 3, 3) and ``hist_I`` (B, H): the ring of what was shown (the delay).
        rng: (B,) the SplitMix64 counters.
        ev_t: (B, 2) the events' times (s); ``ev_kind`` (``EVENT_*``) and ``ev_goal``
            (configuration index) (B, 2); ``I_EV_N`` counts them.
    """

    f: Array
    i: IntArray
    m: Array
    v: Array
    z: Array
    work: Array
    hist_R: Array  # noqa: N815
    hist_I: IntArray  # noqa: N815
    rng: NDArray[np.uint64]
    ev_t: Array
    ev_kind: IntArray
    ev_goal: IntArray


# ---- random numbers ------------------------------------------------------------------------


@njit_cached(**_JIT)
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


@njit_cached(**_INNER)
def _lognormal(s, b, median, sigma):  # pragma: no cover - compiled
    return median * math.exp(sigma * standard_normal(s, b))


# ---- rotations of one row ----------------------------------------------------------------------


@njit_cached(**_INNER)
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


@njit_cached(**_INNER)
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


@njit_cached(**_INNER)
def _mul_t(A, B, out):  # pragma: no cover - compiled
    """out = A Bᵀ (3 × 3), each sum in index order."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[j, 0] + A[i, 1] * B[j, 1] + A[i, 2] * B[j, 2]


@njit_cached(**_INNER)
def _stylus(s, b, R):  # pragma: no cover - compiled
    """The stylus orientation without tremor: R_seg + sin φ·K R_seg + (1 − cos φ)·K² R_seg."""
    sn = math.sin(s.f[b, F_PHI])
    cs = 1.0 - math.cos(s.f[b, F_PHI])
    for i in range(3):
        for j in range(3):
            R[i, j] = (
                s.m[b, M_SEG_R, i, j] + sn * s.m[b, M_SEG_K1, i, j] + cs * s.m[b, M_SEG_K2, i, j]
            )


# ---- the model's laws --------------------------------------------------------------------------


@njit_cached(**_JIT)
def min_jerk(tau):  # pragma: no cover - compiled
    """The minimum-jerk position s(τ) = τ³(10 + τ(−15 + 6τ)) on τ clipped to [0, 1]
    (Flash & Hogan 1985); its peak speed is 1.875 at τ = ½."""
    t = 0.0 if tau < 0.0 else (1.0 if tau > 1.0 else tau)
    return t * t * t * (10.0 + t * (-15.0 + 6.0 * t))


@njit_cached(**_INNER)
def _event(s, b, t, kind, goal):  # pragma: no cover - compiled
    n = s.i[b, I_EV_N]
    if n < s.ev_t.shape[1]:
        s.ev_t[b, n] = t
        s.ev_kind[b, n] = kind
        s.ev_goal[b, n] = goal
        s.i[b, I_EV_N] = n + 1


@njit_cached(**_INNER)
def _error(c, s, b):  # pragma: no cover - compiled
    """The perceived error log(G R_seenᵀ) to the current goal, and its norm."""
    M = s.work[b, 0]
    _mul_t(c.goals[s.i[b, I_GOAL]], s.m[b, M_R_SEEN], M)
    e = s.v[b, V_ERR_VEC]
    _log_map(M, e)
    s.f[b, F_ERR] = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])


@njit_cached(**_INNER)
def _brake(s, b):  # pragma: no cover - compiled
    s.f[b, F_BRAKE_RATE] = s.f[b, F_PHI_RATE]
    s.f[b, F_SUB_T] = 0.0
    s.i[b, I_PHASE] = BRAKE


@njit_cached(**_INNER)
def _wait(c, s, b):  # pragma: no cover - compiled
    """Pause to re-plan (intermittent control), plus any reaction still owed."""
    s.i[b, I_PHASE] = WAIT
    s.f[b, F_TIMER] = _lognormal(s, b, c.p[b, P_PAUSE], 0.3) + s.f[b, F_EXTRA_WAIT]
    s.f[b, F_EXTRA_WAIT] = 0.0


@njit_cached(**_INNER)
def _change_goal(c, s, b, t):  # pragma: no cover - compiled
    """The supervisor asks for the other part: brake, react, go on to the new goal."""
    s.i[b, I_CHANGED] = True
    s.i[b, I_GOAL] = c.q[b, Q_CHANGE_TO]
    _event(s, b, t, EVENT_CHANGE, s.i[b, I_GOAL])
    react = _lognormal(s, b, c.p[b, P_START_RT], 0.2)
    ph = s.i[b, I_PHASE]
    if ph == MOVE:
        _brake(s, b)
    s.i[b, I_LEARN] = False
    if ph == WAIT or ph == HOLD:  # noqa: SIM109 (numba: no tuple membership)
        s.i[b, I_PHASE] = WAIT
        s.f[b, F_TIMER] = max(s.f[b, F_TIMER], 0.0) + react
    else:  # braking or clutching: react at the next pause
        s.f[b, F_EXTRA_WAIT] = react
    s.f[b, F_HOLD] = 0.0


@njit_cached(**_INNER)
def _key_pause(c, s, b):  # pragma: no cover - compiled
    """Pressing the key pauses the movement: a moving stylus brakes, the next plan waits."""
    ph = s.i[b, I_PHASE]
    if ph == MOVE:
        _brake(s, b)
    if ph == WAIT:
        s.f[b, F_TIMER] = max(s.f[b, F_TIMER], 0.0) + c.p[b, P_KEY_PRESS]
    if ph != WAIT and ph != HOLD and ph != DONE:
        s.f[b, F_EXTRA_WAIT] += c.p[b, P_KEY_PRESS]


@njit_cached(**_INNER)
def _assistance_key(c, s, b, t):  # pragma: no cover - compiled
    """Toggle assistance off when the shown intention is wrong, on when it is right; a
    reaction in progress is dropped if the display changes back first."""
    shown = s.i[b, I_SHOWN]
    decided = shown >= 0
    wrong = decided and shown != s.i[b, I_GOAL]
    right = decided and shown == s.i[b, I_GOAL]
    want = ((s.i[b, I_TOGGLE] != 0) and wrong) or (s.i[b, I_TOGGLE] == 0 and right)
    if not want:
        s.i[b, I_KEY_PENDING] = False
    elif s.i[b, I_KEY_PENDING] == 0:
        s.i[b, I_KEY_PENDING] = True
        s.f[b, F_KEY_DUE] = t + _lognormal(s, b, c.p[b, P_KEY_RT], 0.3)
    if (s.i[b, I_KEY_PENDING] != 0) and t >= s.f[b, F_KEY_DUE]:
        s.i[b, I_TOGGLE] = s.i[b, I_TOGGLE] == 0
        s.i[b, I_KEY_PENDING] = False
        _key_pause(c, s, b)


@njit_cached(**_INNER)
def _perceive(c, s, b, t):  # pragma: no cover - compiled
    """Look at the (delayed) gripper and display; react to what is seen."""
    k = s.i[b, I_K]
    seen = max(k - c.q[b, Q_DELAY], 0) % c.q[b, Q_HIST]
    for i in range(3):
        for j in range(3):
            s.m[b, M_R_SEEN, i, j] = s.hist_R[b, seen, i, j]
    s.i[b, I_SHOWN] = s.hist_I[b, seen]
    _error(c, s, b)
    err_rate = (s.f[b, F_ERR] - s.f[b, F_ERR_PREV]) / (c.every * c.g[G_DT])
    s.f[b, F_ERR_PREV] = s.f[b, F_ERR]
    if s.i[b, I_CHANGED] == 0 and (
        s.f[b, F_ERR] <= (1.0 - c.p[b, P_CHANGE_FRAC]) * s.f[b, F_E0]
        or t >= c.g[G_CHANGE_DEADLINE_FRACTION] * c.g[G_MAX_DURATION]
    ):
        _change_goal(c, s, b, t)
        _error(c, s, b)
        s.f[b, F_ERR_PREV] = s.f[b, F_ERR]
        err_rate = 0.0
    if c.q[b, Q_AVAILABLE] != 0:
        _assistance_key(c, s, b, t)
    err = s.f[b, F_ERR]
    if s.i[b, I_PHASE] == MOVE:
        s.f[b, F_SUB_MIN] = min(s.f[b, F_SUB_MIN], err)
        # predictive stop: where will the error be when a brake begun now has ended, given
        # that what is seen is feedback_delay old (a forward model, Miall et al. 1993)
        ahead = c.q[b, Q_DELAY] * c.g[G_DT] + 0.5 * c.g[G_BRAKE_S]
        predicted = err + min(err_rate, 0.0) * ahead
        if (
            predicted < c.g[G_STOP_FRACTION] * c.g[G_TOLERANCE]
            or err > s.f[b, F_SUB_MIN] + c.g[G_OVERSHOOT_MARGIN]
        ):
            _brake(s, b)
    if s.i[b, I_PHASE] == HOLD:
        if err < c.g[G_TOLERANCE]:
            s.f[b, F_HOLD] = s.f[b, F_HOLD] + c.every * c.g[G_DT]
            if s.f[b, F_HOLD] >= c.g[G_DWELL]:
                s.i[b, I_PHASE] = DONE
        else:
            s.i[b, I_PHASE] = WAIT
            s.f[b, F_TIMER] = 0.0


@njit_cached(**_INNER)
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
            s.m[b, M_SEG_R, i, j] = R[i, j]
    for i in range(3):
        for j in range(3):
            s.m[b, M_SEG_K1, i, j] = K[i, 0] * R[0, j] + K[i, 1] * R[1, j] + K[i, 2] * R[2, j]
    K1 = s.m[b, M_SEG_K1]
    for i in range(3):
        for j in range(3):
            s.m[b, M_SEG_K2, i, j] = K[i, 0] * K1[0, j] + K[i, 1] * K1[1, j] + K[i, 2] * K1[2, j]
    s.f[b, F_PHI] = 0.0
    s.f[b, F_PHI_RATE] = 0.0
    s.f[b, F_SUB_T] = 0.0
    return n


@njit_cached(**_INNER)
def _learn_gain(c, s, b):  # pragma: no cover - compiled
    """Compare what the last submovement did to the gripper with what was wanted."""
    if s.i[b, I_LEARN] == 0:
        return
    s.i[b, I_LEARN] = False
    w = s.v[b, V_PLAN_WANT]
    w2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    M = s.work[b, 0]
    _mul_t(s.m[b, M_R_SEEN], s.m[b, M_PLAN_R_SEEN], M)
    seen = s.work[b, 3, 0]
    _log_map(M, seen)
    if not w2 > _MIN_LEARN2:
        return
    raw = (seen[0] * w[0] + seen[1] * w[1] + seen[2] * w[2]) / w2
    # hardly any progress: the arm is blocked (a joint limit, a singularity), which is no
    # gain to learn; twice in a row and the operator tries a way around
    if raw < _BLOCKED:
        s.i[b, I_BLOCKED] += 1
        return
    s.i[b, I_BLOCKED] = 0
    ratio = min(max(raw, 0.5), 4.0)
    s.f[b, F_LOG_GAIN] = s.f[b, F_LOG_GAIN] + c.p[b, P_ADAPT] * (
        math.log(ratio) - s.f[b, F_LOG_GAIN]
    )


@njit_cached(**_JIT)
def _plan(c, s, b, t):  # pragma: no cover - compiled
    """Plan the next submovement on the perceived error (or hold, or clutch)."""
    if s.i[b, I_ONSET] == 0:
        s.i[b, I_ONSET] = True
        _event(s, b, t, EVENT_ONSET, s.i[b, I_GOAL])
    _learn_gain(c, s, b)
    e = s.f[b, F_ERR]
    tol = c.g[G_TOLERANCE]
    if e < c.g[G_ACCEPT_FRACTION] * tol or (e < tol and s.i[b, I_BLOCKED] >= 1):
        s.i[b, I_PHASE] = HOLD
        s.f[b, F_HOLD] = 0.0
        return
    z = s.z[b]
    for i in range(7):
        z[i] = standard_normal(s, b)
    # direction error: exact Ornstein–Uhlenbeck update over the time since the last plan
    rho = math.exp(-max(t - s.f[b, F_MAP_T], 0.0) / c.p[b, P_MAP_TAU])
    sd = c.p[b, P_MAP_SD] * math.sqrt(1.0 - rho * rho)
    mp = s.v[b, V_MAPPING]
    for i in range(3):
        mp[i] = rho * mp[i] + sd * z[i]
    s.f[b, F_MAP_T] = t
    gain = min(max(c.p[b, P_GAIN] * (1.0 + 0.05 * z[3]), 0.6), 1.1)
    A = min(gain * e, c.g[G_MAX_AMPLITUDE])
    ev = s.v[b, V_ERR_VEC]
    w0, w1, w2 = ev[0] * (A / e), ev[1] * (A / e), ev[2] * (A / e)  # gripper rotation wanted
    if s.i[b, I_BLOCKED] >= 2:
        # a way around: turn across the error (random side), then head for the goal again
        u0, u1, u2 = ev[0] / e, ev[1] / e, ev[2] / e
        x0 = u1 * z[6] - u2 * z[5]
        x1 = u2 * z[4] - u0 * z[6]
        x2 = u0 * z[5] - u1 * z[4]
        n = max(math.sqrt(x0 * x0 + x1 * x1 + x2 * x2), 1e-12)
        w0, w1, w2 = c.g[G_DETOUR] * x0 / n, c.g[G_DETOUR] * x1 / n, c.g[G_DETOUR] * x2 / n
        s.i[b, I_BLOCKED] = 0
    # through the learnt gain and the imperfect mental inverse of the axis map
    g = math.exp(-s.f[b, F_LOG_GAIN])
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
        s.v[b, V_PENDING_DIR, 0], s.v[b, V_PENDING_DIR, 1], s.v[b, V_PENDING_DIR, 2] = (
            a0 / na,
            a1 / na,
            a2 / na,
        )
        s.i[b, I_PHASE] = PRESS
        s.i[b, I_CLUTCH] = True
        s.f[b, F_TIMER] = c.p[b, P_PRESS] * math.exp(0.2 * z[4])
        s.i[b, I_LEARN] = False
        return
    a0, a1, a2 = a0 * f, a1 * f, a2 * f
    A_cmd = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    # Fitts in one space: the gripper rotation wanted against the gripper's tolerance; the
    # stylus amplitude only bounds the duration through the peak speed
    A_grip = f * math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    T = max(
        c.p[b, P_SUB_A] + c.p[b, P_SUB_B] * math.sqrt(A_grip / (2.0 * tol)),
        1.875 * A_cmd / c.p[b, P_PEAK],
    )
    # signal-dependent endpoint noise, proportional to the mean speed
    sd = c.p[b, P_NOISE_K] * A_cmd / T + c.p[b, P_NOISE_FLOOR]
    s.f[b, F_SUB_AMP] = _new_segment(s, b, a0 + sd * z[4], a1 + sd * z[5], a2 + sd * z[6])
    s.i[b, I_PHASE] = MOVE
    s.f[b, F_SUB_DUR] = T
    s.f[b, F_SUB_MIN] = e
    for i in range(3):
        for j in range(3):
            s.m[b, M_PLAN_R_SEEN, i, j] = s.m[b, M_R_SEEN, i, j]
    s.v[b, V_PLAN_WANT, 0], s.v[b, V_PLAN_WANT, 1], s.v[b, V_PLAN_WANT, 2] = w0 * f, w1 * f, w2 * f
    s.i[b, I_LEARN] = True


@njit_cached(**_INNER)
def _start_return(c, s, b):  # pragma: no cover - compiled
    """Clutch pressed: turn the stylus back past the centre, away from the coming motion."""
    E = s.work[b, 0]
    L, p = c.limits, s.v[b, V_PENDING_DIR]
    _exp_map(-0.25 * L[0] * p[0], -0.25 * L[1] * p[1], -0.25 * L[2] * p[2], E)
    R = s.work[b, 1]
    _stylus(s, b, R)
    M = s.work[b, 2]
    _mul_t(E, R, M)
    a = s.work[b, 3, 0]
    _log_map(M, a)
    n = _new_segment(s, b, a[0], a[1], a[2])
    T = 1.875 * n / (c.g[G_RETURN_SPEED_FACTOR] * c.p[b, P_PEAK])
    s.i[b, I_PHASE] = RETURN
    s.f[b, F_SUB_DUR] = min(max(T, 0.3), c.g[G_RETURN_MAX_S])
    s.f[b, F_SUB_AMP] = n


@njit_cached(**_INNER)
def _command(c, s, b, t):  # pragma: no cover - compiled
    """The stylus pose with tremor about the segment's axis and postural drift; the flags."""
    o0 = math.sin(c.tremor[b, 0, 0] * t + c.tremor[b, 1, 0])
    o1 = math.sin(c.tremor[b, 0, 1] * t + c.tremor[b, 1, 1])
    a = s.f[b, F_PHI] + (o0 + o1) * c.p[b, P_TREMOR_SCALE]
    sn = math.sin(a)
    cs = 1.0 - math.cos(a)
    for i in range(3):
        for j in range(3):
            s.m[b, M_CMD_R, i, j] = (
                s.m[b, M_SEG_R, i, j] + sn * s.m[b, M_SEG_K1, i, j] + cs * s.m[b, M_SEG_K2, i, j]
            )
    for i in range(3):
        w0 = c.drift[b, 0, i, 0] * math.sin(c.drift[b, 1, i, 0] * t + c.drift[b, 2, i, 0])
        w1 = c.drift[b, 0, i, 1] * math.sin(c.drift[b, 1, i, 1] * t + c.drift[b, 2, i, 1])
        w2 = c.drift[b, 0, i, 2] * math.sin(c.drift[b, 1, i, 2] * t + c.drift[b, 2, i, 2])
        s.v[b, V_CMD_P, i] = w0 + w1 + w2
    s.i[b, I_DONE] = s.i[b, I_PHASE] == DONE


@njit_cached(**_INNER)
def _see(c, s, b, R, intention):  # pragma: no cover - compiled
    slot = s.i[b, I_K] % c.q[b, Q_HIST]
    for i in range(3):
        for j in range(3):
            s.hist_R[b, slot, i, j] = R[i, j]
    s.hist_I[b, slot] = intention


@njit_cached(**_JIT)
def operator_reset(c, s, b, t, R, intention):  # pragma: no cover - compiled
    """Frame 0 of row b: the stylus at its neutral pose; the operator starts after its
    reaction time. Reads the time t (s), the gripper orientation R and the displayed
    intention only; leaves the command in ``s.m[b, M_CMD_R]``, ``s.v[b, V_CMD_P]`` and flags."""
    s.i[b, I_K] = 0
    for h in range(c.q[b, Q_HIST]):
        for i in range(3):
            for j in range(3):
                s.hist_R[b, h, i, j] = R[i, j]
        s.hist_I[b, h] = intention
    s.i[b, I_PHASE] = WAIT
    s.f[b, F_TIMER] = c.p[b, P_START_RT]
    _perceive(c, s, b, t)
    s.f[b, F_E0] = s.f[b, F_ERR]
    s.f[b, F_ERR_PREV] = s.f[b, F_ERR]
    _command(c, s, b, t)


@njit_cached(**_JIT)
def operator_step(c, s, b, t, R, intention):  # pragma: no cover - compiled
    """One frame of row b (the model of ``datasets.operator.model``), from what a user sees:
    the time t (s), the gripper orientation R (3, 3), the displayed intention. Leaves the
    command in ``s.m[b, M_CMD_R]``, ``s.v[b, V_CMD_P]`` and flags."""
    s.i[b, I_K] += 1
    _see(c, s, b, R, intention)
    if s.i[b, I_PHASE] == DONE:
        _command(c, s, b, t)
        return
    dt = c.g[G_DT]
    if s.i[b, I_K] % c.every == 0:
        _perceive(c, s, b, t)
    ph = s.i[b, I_PHASE]
    # submovements and clutched returns: the minimum-jerk angle along the segment's axis
    if ph == MOVE or ph == RETURN:  # noqa: SIM109 (numba: no tuple membership)
        s.f[b, F_SUB_T] = s.f[b, F_SUB_T] + dt
        angle = min_jerk(s.f[b, F_SUB_T] / s.f[b, F_SUB_DUR]) * s.f[b, F_SUB_AMP]
        s.f[b, F_PHI_RATE] = (angle - s.f[b, F_PHI]) / dt
        s.f[b, F_PHI] = angle
        if s.f[b, F_SUB_T] >= s.f[b, F_SUB_DUR]:
            if ph == MOVE:
                _wait(c, s, b)
            else:
                s.i[b, I_PHASE] = RELEASE
                s.f[b, F_TIMER] = c.p[b, P_PRESS]
    # a brake: the rate falls linearly to 0 over brake_s
    if s.i[b, I_PHASE] == BRAKE:
        s.f[b, F_SUB_T] = s.f[b, F_SUB_T] + dt
        x = 1.0 - s.f[b, F_SUB_T] / c.g[G_BRAKE_S]
        s.f[b, F_PHI] = s.f[b, F_PHI] + s.f[b, F_BRAKE_RATE] * (x if x > 0.0 else 0.0) * dt
        if s.f[b, F_SUB_T] >= c.g[G_BRAKE_S]:
            _wait(c, s, b)
    ph = s.i[b, I_PHASE]
    if ph == WAIT or ph == PRESS or ph == RELEASE:  # noqa: SIM109 (numba: no tuple membership)
        s.f[b, F_TIMER] = s.f[b, F_TIMER] - dt
        if s.f[b, F_TIMER] <= 0.0:
            if ph == PRESS:
                _start_return(c, s, b)
            elif ph == RELEASE:
                s.i[b, I_CLUTCH] = False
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
