"""The closed loop fused: the simulated operator inside the engine's compiled frame loop.

The engine's lockstep closed loop calls the operator from Python once per frame (a view, a
command, their checks and conversions: ~10 µs a frame whatever the batch). Here one compiled
call runs up to a chunk of frames of every trial, trial after trial: the operator's step
(:func:`~datasets.operator.laws.operator_step`, given the time, the gripper orientation of q_t
and the intention displayed after the previous frame: what a user sees), the stylus as a log
holds it and the master twist (``replay.kernel``'s Shepperd quaternion, its inverse and the
eq. 10 mapping), the engine's frame (``replay.kernel._frame``) and the pose and Jacobian of
q_{t+1} (``replay.kernel._chain``). These are the functions the lockstep path calls, in the
same order, so both give the same bits (``tests/replay/test_engine.py``).

The module sits in ``datasets`` because it composes the operator's laws with the kernel's
(``replay`` never imports ``datasets``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from preshape.datasets.operator.laws import (
    I_CLUTCH,
    I_DONE,
    I_TOGGLE,
    M_CMD_R,
    V_CMD_P,
    operator_reset,
    operator_step,
)
from preshape.jit import announce_cold_compile, njit_cached
from preshape.replay.errors import ReplayError
from preshape.replay.kernel import (
    _STAGE,
    _chain,
    _frame,
    _master_twist,
    _quat,
    _quat_matrix,
    _scratch,
    _stage,
    _unstage,
)

if TYPE_CHECKING:
    from preshape.datasets.operator.laws import OperatorConstants, OperatorState
    from preshape.replay.kernel import KernelState

__all__ = ["closed_loop_chunk", "run_chunk"]

Array = NDArray[np.float64]


class Operators(Protocol):
    """What the fused loop reads and writes of a batch of simulated operators
    (:class:`datasets.operator.model.SimulatedOperators`, which imports this module: a Protocol
    keeps the two free of an import circle)."""

    B: int
    stylus_R: Array  # noqa: N815 - R, the rotation matrix, as in the operator model
    stylus_p: Array
    constants: OperatorConstants
    state: OperatorState


_HOT = {"fastmath": False, "error_model": "numpy", "nogil": True, "_nrt": False}


@njit_cached(**_HOT)
def closed_loop_chunk(
    t0,
    limit,
    rate_hz,
    active,
    completed,
    n_run,
    available,
    sty_R,
    sty_p,
    Rw,
    rec_f,
    rec_i,
    rec_b,
    con,
    st,
    sc,
    stage,
    oc,
    os,
):  # pragma: no cover - compiled
    """Frames t0[b] … of every ``active`` trial b, at most ``rec_f.shape[2]`` of them.

    A trial ends on the frame its operator says done (``completed``) or when it reaches
    ``limit[b]`` frames; ``active`` is cleared then. ``n_run[b]`` is the number of frames run
    in this call; frame t0[b] + k is column k of ``rec_f[b]``, ``rec_i[b]``, ``rec_b[b]``.
    ``sty_R``, ``sty_p`` (B, ·) hold the previous frame's stylus pose; ``Rw`` (3, 3) is work.
    ``con``, ``st``, ``sc``, ``stage`` are the kernel's records, ``oc``, ``os`` the operator's.
    """
    K = rec_f.shape[2]
    dt = con.dt
    M = con.master_to_wmra
    table = con.arm.table
    q, Rg, pg, J = st.q, st.Rg, st.pg, st.J
    mq, omega_i, v_mm = sc.mq, sc.omega_i, sc.v_mm
    for b in range(t0.shape[0]):
        n_run[b] = 0
        if not active[b]:
            continue
        n = 0
        t = t0[b]
        while n < K:
            t_s = t / rate_hz
            if t == 0:
                operator_reset(oc, os, b, t_s, Rg[b], st.intention[b])
            else:
                operator_step(oc, os, b, t_s, Rg[b], st.intention[b])
            # the stylus as a log holds it (rotation → quaternion → rotation) and the twist
            R = os.m[b, M_CMD_R]
            _quat(
                R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2],
                mq, 0,
            )  # fmt: skip
            _quat_matrix(mq, Rw)
            clutch = os.i[b, I_CLUTCH] != 0
            # frame 0 has no increment: its "previous" pose is itself (one inlined twist)
            R_prev = Rw if t == 0 else sty_R[b]
            p_prev = os.v[b, V_CMD_P] if t == 0 else sty_p[b]
            _master_twist(R_prev, Rw, p_prev, os.v[b, V_CMD_P], not clutch, dt, M, omega_i, v_mm)
            for i in range(3):
                sty_p[b, i] = os.v[b, V_CMD_P, i]
                for j in range(3):
                    sty_R[b, i, j] = Rw[i, j]
            k = n % _STAGE
            _frame(
                b, omega_i, v_mm, sty_p[b], mq, clutch, os.i[b, I_TOGGLE] != 0, available[b],
                stage.f[k], stage.i[k], stage.b[k], con, st, sc,
            )  # fmt: skip
            _chain(q[b], table, Rg[b], pg[b], J[b], sc)
            t += 1
            n += 1
            done = os.i[b, I_DONE] != 0
            ended = done or t >= limit[b]
            if ended or k == _STAGE - 1 or n == K:
                _unstage(stage, rec_f[b], rec_i[b], rec_b[b], n - k - 1, n)
            if ended:
                completed[b] = done
                active[b] = False
                break
        n_run[b] = n


def run_chunk(
    op: Operators,
    kernel: KernelState,
    t0: NDArray[np.int64],
    limit: NDArray[np.int64],
    rate_hz: float,
    active: NDArray[np.bool_],
    completed: NDArray[np.bool_],
    n_run: NDArray[np.int64],
    rec_f: Array,
    rec_i: NDArray[np.int64],
    rec_b: NDArray[np.bool_],
) -> None:
    """:func:`closed_loop_chunk` of the operators ``op`` and the engine's ``kernel`` state.

    Raises:
        ReplayError: arrays of the wrong shape (the compiled loop checks no bounds).
    """
    B = op.B
    width = int(kernel.k.con.offsets[-1]) + 4
    for name, a, size in (("rec_f", rec_f, width), ("rec_i", rec_i, 2), ("rec_b", rec_b, 3)):
        if a.ndim != 3 or a.shape[0] != B or a.shape[1] < size:
            raise ReplayError(f"closed loop {name}: expected ({B}, >= {size}, K), got {a.shape}")
    for name, v, dtype in (
        ("t0", t0, np.int64),
        ("limit", limit, np.int64),
        ("active", active, np.bool_),
        ("completed", completed, np.bool_),
        ("n_run", n_run, np.int64),
    ):
        if v.shape != (B,) or v.dtype != dtype or not v.flags.c_contiguous:
            raise ReplayError(
                f"closed loop {name}: expected ({B},) {np.dtype(dtype)}, got {v.shape} {v.dtype}"
            )
    if kernel.B != B:
        raise ReplayError(f"closed loop: {kernel.B} trials in the engine, {B} operators")
    announce_cold_compile(closed_loop_chunk)
    closed_loop_chunk(
        t0, limit, float(rate_hz), active, completed, n_run, kernel.available, op.stylus_R,
        op.stylus_p, np.empty((3, 3)), rec_f, rec_i, rec_b, kernel.k.con, kernel.arrays,
        _scratch(np.int64(kernel.k.n)), _stage(np.int64(rec_f.shape[1])), op.constants,
        op.state,
    )  # fmt: skip
