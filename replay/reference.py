"""The engine's frame step in numpy: the readable reference the compiled kernel is tested against.

``Engine(..., compiled=False)`` advances its trials with :class:`ReferenceState`, built from
the library's own laws, each vectorised over the trials of a batch:

1. the observation of the gripper z-axis (eq. 1, :func:`model.observations`);
2. one online step and the windowed intention (:class:`model.online.OnlineDecoder`, whose
   rule is :func:`model.online.windowed_intention`, for a batch its vectorised form);
3. ω_d by eq. 10 toward the intended configuration (:mod:`replay.frame_math`) and ω_new by
   eqs. 11–13 (:func:`model.scale_angular_velocity`) when assisted;
4. one USF resolved-rate step (:meth:`replay.wmra.WMRA.step_batch_last`);
5. the frame's record row, in the engine's column order.

The compiled path (:mod:`replay.kernel`, :class:`~replay.kernel.KernelState`) has the same
interface (``frame``, ``pose``, ``intention``, ``assist_active``) and the same laws written as
scalar loops; ``tests/replay/test_kernel.py`` holds the two to ≤ 1e-12 rad in q and to exactly
equal online states and intentions over every engine and arm option.

Every quantity here is row-wise (elementwise formulas, fixed-order sums), so a trial's result
is bit-identical whether it runs alone or in any batch at any position; ended trials drop out
of the arithmetic.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from preshape.model import observations, scale_angular_velocity
from preshape.replay.errors import ReplayError
from preshape.replay.frame_math import rotation_increment_rows

if TYPE_CHECKING:
    from preshape.model import GaussianHMM
    from preshape.replay.types import EngineConfig
    from preshape.replay.wmra import WMRA

__all__ = ["FRAME_FIELDS", "ReferenceState"]

Array = NDArray[np.float64]

#: the record fields one frame writes, in the record's column order (the gripper quaternion,
#: the record's last field, is derived after the run)
FRAME_FIELDS = (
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
)


class ReferenceState:
    """The evolving state of B trials on the numpy path: joint angles, |∂H/∂q|, decoder.

    Args:
        wmra: the arm.
        hmm: the intention model, or None (states and intentions −1, never assisted).
        alignment_vectors: (N, 3) C_j of eq. 1.
        desired_rotations: (N, 3, 3) the configurations' desired gripper frames.
        config: the engine's options.
        q0: (B, 7) joint angles at frame 0 (rad).
        available: (B,) trials that may be assisted.
        record_fields: the record's per-frame fields in column order; must be
            :data:`FRAME_FIELDS` (checked, so the engine's layout and this step cannot drift).

    Raises:
        ReplayError: a record layout other than :data:`FRAME_FIELDS`.
    """

    def __init__(
        self,
        wmra: WMRA,
        hmm: GaussianHMM | None,
        alignment_vectors: Array,
        desired_rotations: Array,
        config: EngineConfig,
        q0: Array,
        available: NDArray[np.bool_],
        record_fields: Sequence[str] = FRAME_FIELDS,
    ) -> None:
        if tuple(record_fields) != FRAME_FIELDS:
            raise ReplayError(
                f"reference frame: record fields {tuple(record_fields)} are not {FRAME_FIELDS}"
            )
        B = q0.shape[0]
        self.wmra = wmra
        self.config = config
        self.B = B
        self.n = alignment_vectors.shape[0]
        self._C = alignment_vectors
        self._R_desired = desired_rotations
        self._q_min_c = np.asarray(wmra.q_min, dtype=np.float64)[:, None]
        self._q_max_c = np.asarray(wmra.q_max, dtype=np.float64)[:, None]
        # joint angles batch-last (7, B), the layout WMRA.step_batch_last works in
        self.qt = np.ascontiguousarray(np.asarray(q0, dtype=np.float64).T)
        # |∂H/∂q| of the previous step (7, B): the weighted-least-norm switch compares with it
        self.grad_prev: Array | None = None
        self.available = available
        self.intention = np.full(B, -1, dtype=np.int64)
        self.assist_active = np.zeros(B, dtype=bool)
        self.decoder = (
            None
            if hmm is None
            else hmm.online(
                window=int(config.window),
                rule=config.rule,  # type: ignore[arg-type]
                decoder=config.decoder,  # type: ignore[arg-type]
                threshold=config.filter_threshold,
                # one trial: the decoder's scalar path (bit-identical to a batch row, faster)
                batch=None if B == 1 else B,
            )
        )
        self._no_state = np.full(B, -1, dtype=np.int64)
        self._nan_scores = np.full((B, self.n), np.nan)
        self._nan3 = np.full((B, 3), np.nan)
        self._nan4 = np.full((B, 4), np.nan)
        self.pose = self._fk(self.qt)

    def _fk(self, qt: Array) -> tuple[Array, Array]:
        """Gripper orientation (B, 3, 3) and position (B, 3) (mm) of joint angles (7, B).

        ``pose_batch_last`` keeps its kinematic chain for the next ``step_batch_last`` from the
        same joint angles, so each frame runs the chain once.
        """
        return self.wmra.pose_batch_last(qt)

    def frame(
        self,
        t: int,
        omega_i: Array,
        v_mm: Array,
        master_p: Array,
        master_q: Array | None,
        clutch: NDArray[np.bool_],
        toggle: NDArray[np.bool_],
        active: NDArray[np.bool_],
        rec_f: Array,
        rec_i: NDArray[np.int64],
        rec_b: NDArray[np.bool_],
    ) -> None:
        """Advance every active row by one control frame and record it (module docstring).

        Args:
            t: frame index.
            omega_i: (B, 3) the master's angular velocity in the WMRA frame (rad/s).
            v_mm: (B, 3) the master's linear velocity in the WMRA frame (mm/s).
            master_p: (B, 3) stylus positions (m), recorded.
            master_q: (B, 4) stylus quaternions, recorded (None: NaN, filled after the run).
            clutch: (B,) clutch pressed, recorded (already applied to omega_i, v_mm).
            toggle: (B,) the user's assistance toggle.
            active: (B,) trials still running.
            rec_f: (B, width) the frame's float record rows (the fields of
                :data:`FRAME_FIELDS` from column 0).
            rec_i: (B, 2) online state and intention.
            rec_b: (B, 3) toggle, assistance applied, clutch.
        """
        cfg = self.config
        full = bool(active.all())
        # ended trials drop out of the arithmetic: every quantity below is row-wise, so the
        # running rows give the same bits whether or not the others are computed with them
        rows = None if full else np.flatnonzero(active)
        if rows is not None and rows.size == 0:
            return

        def take(x: np.ndarray) -> np.ndarray:
            return x if rows is None else x[rows]

        R_g_all, p_g_all = self.pose
        R_g, p_g = take(R_g_all), take(p_g_all)
        n_rows = R_g.shape[0]
        # eq. 1 on the current gripper z-axis, then one online HMM step
        obs = observations(R_g[:, :, 2], self._C)
        if self.decoder is not None and self.B > 1:
            if rows is None:
                states, intention = self.decoder.step_batch(obs, active)
                log_scores = self.decoder.log_scores
            else:
                obs_all = np.full((self.B, self.n), np.nan)  # inactive rows are ignored
                obs_all[rows] = obs
                states, intention = self.decoder.step_batch(obs_all, active)
                states, intention = states[rows], intention[rows]
                log_scores = self.decoder.log_scores[rows]
        elif self.decoder is not None:
            s1, i1 = self.decoder.step(obs[0])
            states = np.array([s1], dtype=np.int64)
            intention = np.array([i1], dtype=np.int64)
            log_scores = self.decoder.log_scores
        else:
            states = intention = self._no_state[:n_rows]
            log_scores = self._nan_scores[:n_rows]
        omega_i = take(omega_i)
        toggle, clutch = take(toggle), take(clutch)
        # assistance: assisted trial, toggle on, intention decided
        decided = intention >= 0
        assist = toggle & take(self.available) & decided
        omega_new = omega_i
        if decided.any():
            R_des = self._R_desired[np.where(decided, intention, 0)]
            omega_d = rotation_increment_rows(R_g, R_des)  # eq. 10 toward the desired frame
            if assist.any():
                scaled = scale_angular_velocity(  # eqs. 11–13
                    omega_i,
                    omega_d,
                    cfg.s_up,
                    cfg.s_down,
                    mode=cfg.scaling_mode,  # type: ignore[arg-type]
                )
                omega_new = np.where(assist[:, None], scaled, omega_i)
            omega_d = np.where(decided[:, None], omega_d, np.nan)
        else:
            omega_d = self._nan3[:n_rows]
        xdot_t = np.concatenate([take(v_mm).T, omega_new.T])
        qt = self.qt if rows is None else self.qt[:, rows]
        grad_prev = self.grad_prev
        if grad_prev is not None and rows is not None:
            grad_prev = grad_prev[:, rows]
        q_new, info = self.wmra.step_batch_last(qt, xdot_t, cfg.dt, grad_prev=grad_prev)
        # record frame t: the pose before the step, and what the frame commanded (one copy)
        margin = np.minimum(qt - self._q_min_c, self._q_max_c - qt).min(axis=0)
        parts = {
            "q": qt.T,
            "gripper_R": R_g.reshape(n_rows, 9),
            "gripper_p": p_g,
            "obs": obs,
            "omega_i": omega_i,
            "omega_d": omega_d,
            "omega_new": omega_new,
            "damping": info.damping.reshape(n_rows, 1),
            "manipulability": info.manipulability.reshape(n_rows, 1),
            "margin": margin.reshape(n_rows, 1),
            "master_p": take(master_p),
            "master_q": self._nan4[:n_rows] if master_q is None else take(master_q),
            "log_scores": log_scores,
            "weights": info.weights.T,
        }
        columns = [parts[name] for name in FRAME_FIELDS]
        width = sum(c.shape[1] for c in columns)
        if rows is None:
            np.concatenate(columns, axis=1, out=rec_f[:, :width])
            rec_i[:, 0] = states
            rec_i[:, 1] = intention
            rec_b[:, 0] = toggle
            rec_b[:, 1] = assist
            rec_b[:, 2] = clutch
            self.qt = q_new
            self.grad_prev = info.grad_abs
            self.intention = intention
            self.assist_active = assist
            self.pose = self._fk(self.qt)
            return
        rec_f[rows, :width] = np.concatenate(columns, axis=1)
        rec_i[rows, 0] = states
        rec_i[rows, 1] = intention
        rec_b[rows, 0] = toggle
        rec_b[rows, 1] = assist
        rec_b[rows, 2] = clutch
        self.qt[:, rows] = q_new
        if self.grad_prev is None:
            self.grad_prev = np.zeros_like(self.qt)  # the WMRA's "no previous step"
        self.grad_prev[:, rows] = info.grad_abs
        self.intention[rows] = intention
        self.assist_active[rows] = assist
        R_new, p_new = self._fk(q_new)
        R_g_all[rows] = R_new
        p_g_all[rows] = p_new
