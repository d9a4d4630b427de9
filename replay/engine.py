"""The frame loop: master input → intention → scaling → WMRA, for many trials in lockstep.

One control frame of the paper's system, for each of B trials at once (rows of arrays):

1. Read the gripper pose of the current joint angles q_t (forward kinematics).
2. Closed loop only: the operator sees that pose and the intention displayed after the previous
   frame, and answers with the stylus pose, clutch, toggle and ``done`` of this frame.
3. Observation of the current gripper z-axis (eq. 1), one online HMM step, windowed intention.
4. The master increment since the previous frame: ω_master by eq. 10 between the two stylus
   orientations / dt and v = Δp / dt, both mapped into the WMRA base frame (DESIGN §3.4);
   zero while the clutch is pressed (frame 0 has no increment).
5. If the trial is assisted, the toggle is on and an intention is decided: ω_d by eq. 10
   from the gripper frame to that configuration's desired frame, ω_new by eqs. 11–13;
   otherwise ω_new = ω_i.
6. One resolved-rate step of the WMRA with [v (mm/s); ω_new] gives q_{t+1}.

The record of frame t holds q_t, the gripper pose and observation of q_t, and what frame t
commanded (so the observation is of the pose *before* the step, as in the paper's loop). Trials
that have ended drop out: their rows are neither computed nor changed any more. Every operation
is row-wise (elementwise formulas, no reductions whose rounding depends on the batch shape), so
a trial's result is bit-identical whether it runs alone or in any batch at any position.

A closed-loop trial ends on the frame its operator returns ``done`` (that frame is recorded and
the trial is completed) or when it reaches its time-out (not completed). ``duration_s`` is
n_frames × the control period. ω_d is recorded where an intention is decided (NaN, written
as null, elsewhere); it is eq. 10's value (sin θ · axis), whose direction is what eqs. 11–13 use.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from preshape.model import matrix_to_quat, quat_to_matrix
from preshape.replay.errors import ReplayError
from preshape.replay.frame_math import master_twist_mm, quat_angle, rotation_to_quat
from preshape.replay.kernel import RECORD_FIELDS, FrameKernel, KernelState
from preshape.replay.omni import MASTER_TO_WMRA
from preshape.replay.reference import ReferenceState
from preshape.replay.types import (
    BatchOperator,
    ClosedLoopTrial,
    EngineConfig,
    LoggedTrial,
    MasterCommand,
    OpenLoopTrial,
    OperatorView,
    TrialResult,
)
from preshape.replay.wmra import WMRA

if TYPE_CHECKING:
    from preshape.model import GaussianHMM, GraspConfigurations

__all__ = ["Engine"]

Array = NDArray[np.float64]

#: frames per record block: trials of unknown length grow block by block.
_BLOCK = 1024
_MM_PER_M = 1000.0
#: frame-trials per span of the open-loop master mapping (keeps its temporaries in cache)
_TWIST_SPAN = 8192


class _Layout:
    """Column offsets of the per-frame float record (one row per trial and frame)."""

    def __init__(self, n: int) -> None:
        widths = {
            "q": 7,
            "gripper_R": 9,
            "gripper_p": 3,
            "obs": n,
            "omega_i": 3,
            "omega_d": 3,
            "omega_new": 3,
            "damping": 1,
            "manipulability": 1,
            "margin": 1,
            "master_p": 3,
            "master_q": 4,
            "log_scores": n,
            "weights": 7,
            "gripper_q": 4,  # the last field: derived from gripper_R, not by the frame's step
        }
        #: the kernel's field order is the record's (one order for both frame steps)
        self.order = list(RECORD_FIELDS)
        self.slices: dict[str, slice] = {}
        start = 0
        for name in self.order:
            self.slices[name] = slice(start, start + widths[name])
            start += widths[name]
        self.width = start
        #: columns written frame by frame (everything before gripper_q)
        self.frame_width = self.slices["gripper_q"].start


class _Recorder:
    """Per-frame record of B trials, kept in blocks of frames so long runs grow in steps."""

    def __init__(
        self,
        batch: int,
        layout: _Layout,
        expected_frames: int | None = None,
        *,
        trial_major: bool = False,
    ) -> None:
        self.batch = batch
        self.layout = layout
        # a run of known length gets one block of exactly that length
        self.block = _BLOCK if expected_frames is None else max(1, int(expected_frames))
        self.blocks: list[tuple[Array, NDArray[np.int64], NDArray[np.bool_]]] = []
        self.n_frames = 0
        #: one (B, ·, T) block filled by the compiled open loop: each field of each trial is
        #: one contiguous run of its frames, so a trial's columns are read back as views,
        #: without a transposing copy of the whole record
        self.trial_major = trial_major
        if trial_major:
            if expected_frames is None:
                raise ReplayError("recorder: a trial-major record needs its number of frames")
            self.f = np.empty((batch, layout.width, self.block))
            self.i = np.empty((batch, 2, self.block), dtype=np.int64)
            self.b = np.empty((batch, 3, self.block), dtype=bool)
            self.blocks.append((self.f, self.i, self.b))
            return
        self._new_block()

    def _new_block(self) -> None:
        # uninitialised: every row a trial reads back is written by its frame (filling a
        # block of a big batch first would cost as much as the arithmetic of the frames)
        self.f = np.empty((self.block, self.batch, self.layout.width))
        self.i = np.empty((self.block, self.batch, 2), dtype=np.int64)
        self.b = np.empty((self.block, self.batch, 3), dtype=bool)
        self.blocks.append((self.f, self.i, self.b))

    def row(self, t: int) -> tuple[Array, NDArray[np.int64], NDArray[np.bool_]]:
        """The (B, ·) record rows of frame t (allocating a new block when needed)."""
        k = t % self.block
        if k == 0 and t > 0:
            self._new_block()
        self.n_frames = t + 1
        return self.f[k], self.i[k], self.b[k]

    def finalize(self) -> None:
        """Derive the gripper quaternions of every recorded frame, block by block."""
        L = self.layout.slices
        for k, (f, _, _) in enumerate(self.blocks):
            filled = min(self.block, self.n_frames - k * self.block)
            if filled <= 0:
                break
            R = f[:filled, :, L["gripper_R"]].reshape(filled * self.batch, 3, 3)
            # rows of trials that had ended hold garbage, which is never read back
            with np.errstate(all="ignore"):
                quat = rotation_to_quat(R)
            f[:filled, :, L["gripper_q"]] = quat.reshape(filled, self.batch, 4)

    def trial(self, b: int, n_frames: int) -> tuple[Array, NDArray[np.int64], NDArray[np.bool_]]:
        """Trial b's first n_frames frames, column-major: (k, T) arrays with contiguous rows.

        A trial-major record gives views of its block (the results share it); a lockstep
        record gives copies gathered from its (T, B, ·) blocks.
        """
        if self.trial_major:
            return self.f[b, :, :n_frames], self.i[b, :, :n_frames], self.b[b, :, :n_frames]
        pieces: list[tuple[Array, NDArray[np.int64], NDArray[np.bool_]]] = []
        left = n_frames
        for f, i, bo in self.blocks:
            if left <= 0:
                break
            n = min(left, self.block)
            pieces.append((f[:n, b].T, i[:n, b].T, bo[:n, b].T))
            left -= n
        return tuple(  # type: ignore[return-value]
            np.concatenate([p[k] for p in pieces], axis=1)
            if len(pieces) > 1
            else np.ascontiguousarray(pieces[0][k])
            for k in range(3)
        )


class Engine:
    """Replays trials against the kinematic WMRA with online intention recognition and scaling.

    Args:
        hmm: the intention model, or None to run without recognition (intention −1, never
            assisted: how the training trials of a study are recorded).
        configurations: the grasp configurations (the HMM's states, in state order).
        config: control rate, intention window and scaling parameters.
        compiled: run the frame loop in the compiled kernel (:mod:`replay.kernel`, the
            default); False runs the numpy reference path (:mod:`replay.reference`: the same
            laws, agreeing to rounding).

    Raises:
        ReplayError: the HMM's number of states or features does not match the configurations.
    """

    def __init__(
        self,
        hmm: GaussianHMM | None,
        configurations: GraspConfigurations,
        config: EngineConfig | None = None,
        *,
        compiled: bool = True,
    ) -> None:
        self.hmm = hmm
        self.configurations = configurations
        self.config = config if config is not None else EngineConfig()
        n = configurations.n
        if hmm is not None:
            means = np.asarray(hmm.means_)
            if means.shape != (n, n):
                raise ReplayError(
                    f"model: {means.shape[0]} states × {means.shape[1]} features does not match "
                    f"the {n} grasp configurations {list(configurations.names)} "
                    "(one state and one observation per configuration)"
                )
        self.wmra = WMRA(
            table=self.config.wmra_table,
            rate_clamp=self.config.wmra_rate_clamp,  # type: ignore[arg-type]
            qdot_max=self.config.wmra_qdot_max,
        )
        self._C = np.ascontiguousarray(configurations.alignment_vectors, dtype=np.float64)
        self._R_desired = np.ascontiguousarray(configurations.desired_rotations, dtype=np.float64)
        self._M = np.asarray(MASTER_TO_WMRA, dtype=np.float64)
        self._layout = _Layout(n)
        self._kernel = (
            FrameKernel(
                self.wmra,
                hmm,
                self._C,
                self._R_desired,
                self.config,
                [self._layout.slices[name].start for name in RECORD_FIELDS],
            )
            if compiled
            else None
        )

    @property
    def n_configurations(self) -> int:
        """Number N of grasp configurations (and HMM states)."""
        return self.configurations.n

    # ---- public entry points ------------------------------------------------------------------

    def run_open_loop(
        self, trials: Sequence[OpenLoopTrial], replay_mode: str = "fidelity"
    ) -> list[TrialResult]:
        """Replay trials whose master stream is fixed (fidelity or counterfactual).

        Args:
            trials: the trials, advanced together in lockstep (each ends at its own T).
            replay_mode: ``"fidelity"`` or ``"counterfactual"``; names the output.

        Returns:
            One result per trial, in input order.

        Raises:
            ReplayError: an unknown mode or a malformed trial (names the trial and field).
        """
        if replay_mode not in ("fidelity", "counterfactual"):
            raise ReplayError(
                f"replay_mode: open loop is 'fidelity' or 'counterfactual', got {replay_mode!r}"
            )
        if not trials:
            return []
        trials = [t.validated() for t in trials]
        B = len(trials)
        lengths = np.array([t.n_frames for t in trials], dtype=np.int64)
        T_max = int(lengths.max())
        q0 = np.stack([tr.q0 for tr in trials])
        available = np.array([tr.assist_available for tr in trials], dtype=bool)
        master_q = None
        if self._kernel is not None:
            state = self._open_loop_compiled(trials, lengths, q0, available)
        else:
            # padded with each trial's last sample: a trial past its end sees no master increment
            R_all = np.empty((T_max, B, 3, 3))
            p_all = np.empty((T_max, B, 3))
            clutch_all = np.ones((T_max, B), dtype=bool)
            toggle_all = np.zeros((T_max, B), dtype=bool)
            for b, tr in enumerate(trials):
                T = tr.n_frames
                R_all[:T, b] = tr.master_R
                R_all[T:, b] = tr.master_R[-1]
                p_all[:T, b] = tr.master_p_m
                p_all[T:, b] = tr.master_p_m[-1]
                clutch_all[:T, b] = tr.clutch
                toggle_all[:T, b] = tr.assist_enabled
            active_all = np.arange(T_max)[:, None] < lengths[None, :]
            # the whole master stream is known: map it many frames at a time (the same row-wise
            # arithmetic as the closed loop's per-frame call), in cache-sized spans; frame 0 has
            # no increment (its "previous" pose is itself)
            omega_all = np.empty((T_max, B, 3))
            v_all = np.empty((T_max, B, 3))
            moving = active_all & ~clutch_all
            span = max(1, _TWIST_SPAN // B)
            for a in range(0, T_max, span):
                e = min(T_max, a + span)
                lo = max(a - 1, 0)
                R_prev = R_all[lo : e - 1] if a > 0 else np.concatenate([R_all[:1], R_all[: e - 1]])
                p_prev = p_all[lo : e - 1] if a > 0 else np.concatenate([p_all[:1], p_all[: e - 1]])
                omega_all[a:e], v_all[a:e] = master_twist_mm(
                    R_prev, R_all[a:e], p_prev, p_all[a:e], moving[a:e], self.config.dt, self._M
                )
            state = _BatchState(self, q0, available, T_max)
            for t in range(T_max):
                state.frame(
                    t,
                    omega_all[t],
                    v_all[t],
                    p_all[t],
                    None,
                    clutch_all[t],
                    toggle_all[t],
                    active_all[t],
                )
            state.recorder.finalize()
            if any(tr.master_quat is None for tr in trials):
                # stylus quaternions for the record, derived once for every frame of the batch
                master_q = rotation_to_quat(R_all.reshape(-1, 3, 3)).reshape(T_max, B, 4)
        results = []
        for b, tr in enumerate(trials):
            res = self._result(
                state,
                b,
                tr.trial_id,
                int(lengths[b]),
                replay_mode,
                None,
                [],
                tr.seed,
                master_quat=(
                    tr.master_quat
                    if master_q is None or tr.master_quat is not None
                    else master_q[: tr.n_frames, b]
                ),
            )
            if tr.logged is not None and res.status == "ok":
                res.divergence = _divergence(res.frames, tr.logged)
            results.append(res)
        return results

    def _open_loop_compiled(
        self,
        trials: list[OpenLoopTrial],
        lengths: NDArray[np.int64],
        q0: Array,
        available: NDArray[np.bool_],
    ) -> _BatchState:
        """The open loop through the compiled kernel, with every stream laid out trial-major.

        The kernel runs every frame of every trial in one call: it derives the master twist
        from the stylus poses (the arithmetic of ``master_twist_mm``, the numpy path's and the
        closed loop's mapping, bit for bit) and the gripper and stylus quaternions. Frames
        past a trial's end are never read, so the streams are not padded.
        """
        B = len(trials)
        T_max = int(lengths.max())
        R_tm = np.empty((B, T_max, 3, 3))
        p_tm = np.empty((B, T_max, 3))
        clutch_tm = np.empty((B, T_max), dtype=bool)
        toggle_tm = np.empty((B, T_max), dtype=bool)
        for b, tr in enumerate(trials):
            T = tr.n_frames
            R_tm[b, :T] = tr.master_R
            p_tm[b, :T] = tr.master_p_m
            clutch_tm[b, :T] = tr.clutch
            toggle_tm[b, :T] = tr.assist_enabled
        state = _BatchState(self, q0, available, T_max, trial_major=True)
        rec = state.recorder
        rec.n_frames = T_max
        assert state.kernel is not None
        state.kernel.run_open_loop(lengths, p_tm, R_tm, clutch_tm, toggle_tm, rec.f, rec.i, rec.b)
        return state

    def run_closed_loop(
        self, trials: Sequence[ClosedLoopTrial], operator: BatchOperator
    ) -> list[TrialResult]:
        """Run trials whose master input comes from an operator reacting to the replayed arm.

        The operator's row b drives trial b. A trial ends on the frame its operator row
        returns ``done`` (completed) or at its time-out (not completed); ended rows are masked.

        Args:
            trials: the trials, in the operator's row order.
            operator: the user model (``datasets`` provides them).

        Returns:
            One result per trial, in input order, with the operator's events.

        Raises:
            ReplayError: a malformed trial or operator command (names the trial).
        """
        if not trials:
            return []
        B = len(trials)
        q0 = np.empty((B, 7))
        for b, tr in enumerate(trials):
            q = np.asarray(tr.q0, dtype=np.float64)
            if q.shape != (7,) or not np.isfinite(q).all():
                raise ReplayError(f"trial {tr.trial_id!r}: q0 must be 7 finite joint angles")
            q0[b] = q
        rate = self.config.rate_hz
        max_frames = np.array(
            [
                max(
                    1,
                    round(
                        (
                            tr.max_duration_s
                            if tr.max_duration_s is not None
                            else self.config.max_duration_s
                        )
                        * rate
                    ),
                )
                for tr in trials
            ],
            dtype=np.int64,
        )
        available = np.array([tr.assist_available for tr in trials], dtype=bool)
        ids = [tr.trial_id for tr in trials]
        active = np.ones(B, dtype=bool)
        n_frames = np.zeros(B, dtype=np.int64)
        completed = np.zeros(B, dtype=bool)
        state = _BatchState(self, q0, available)
        prev_R = prev_p = None
        t = 0
        while active.any():
            view = state.view(t, active)
            cmd = operator.reset(view) if t == 0 else operator(view)
            R, quat, p, clutch, toggle, done = _check_command(cmd, B, ids, active, prev_R, prev_p)
            if prev_R is None or prev_p is None:
                prev_R, prev_p = R, p
            omega_i, v_mm = master_twist_mm(
                prev_R, R, prev_p, p, active & ~clutch, self.config.dt, self._M
            )
            state.frame(t, omega_i, v_mm, p, quat, clutch, toggle, active)
            prev_R, prev_p = R, p
            t += 1
            ended = active & (done | (t >= max_frames))
            completed |= active & done
            n_frames[ended] = t
            active = active & ~ended
        if state.kernel is None:  # the kernel records the gripper quaternions itself
            state.recorder.finalize()
        events = operator.events()
        if len(events) != B:
            raise ReplayError(f"operator.events(): expected {B} event lists, got {len(events)}")
        return [
            self._result(
                state,
                b,
                tr.trial_id,
                int(n_frames[b]),
                "closed-loop",
                bool(completed[b]),
                [(float(e[0]), str(e[1]), str(e[2])) for e in events[b]],
                tr.seed,
                master_quat=None,
            )
            for b, tr in enumerate(trials)
        ]

    # ---- results ---------------------------------------------------------------------------------

    def _result(
        self,
        state: _BatchState,
        b: int,
        trial_id: str,
        n_frames: int,
        replay_mode: str,
        completed: bool | None,
        events: list[tuple[float, str, str]],
        seed: int | None,
        *,
        master_quat: Array | None,
    ) -> TrialResult:
        cols, ints, flags = state.recorder.trial(b, n_frames)
        L = self._layout.slices
        bad = ~np.isfinite(cols[L["q"]]).all(axis=0)
        if bad.any():
            first = int(np.argmax(bad))
            return TrialResult.failed(
                trial_id,
                replay_mode,
                f"trial {trial_id!r}: joint angles became non-finite at frame {first}",
                seed,
            )

        # one column-major copy per trial; every column is a contiguous row of it
        def block(name: str) -> Array:
            return cols[L[name]]

        frames: dict[str, np.ndarray] = {
            "frame": np.arange(n_frames, dtype=np.int64),
            "t_s": np.arange(n_frames, dtype=np.float64) / self.config.rate_hz,
        }
        frames.update({f"q_{j}": row for j, row in enumerate(block("q"))})
        gp = block("gripper_p") / _MM_PER_M
        frames.update({f"gripper_p{c}": gp[j] for j, c in enumerate("xyz")})
        frames.update(
            {f"gripper_q{c}": row for c, row in zip("xyzw", block("gripper_q"), strict=True)}
        )
        frames.update({f"obs_{j}": row for j, row in enumerate(block("obs"))})
        frames["online_state"] = ints[0]
        frames["intention"] = ints[1]
        for name in ("omega_i", "omega_d", "omega_new"):
            frames.update({f"{name}_{c}": row for c, row in zip("xyz", block(name), strict=True)})
        frames["assist_enabled"] = flags[0]
        frames["assist_active"] = flags[1]
        frames["clutch"] = flags[2]
        frames["damping"] = block("damping")[0]
        frames["manipulability"] = block("manipulability")[0]
        frames["min_limit_margin_rad"] = block("margin")[0]
        frames.update(
            {f"master_p{c}": row for c, row in zip("xyz", block("master_p"), strict=True)}
        )
        mq = block("master_q") if master_quat is None else np.ascontiguousarray(master_quat.T)
        frames.update({f"master_q{c}": row for c, row in zip("xyzw", mq, strict=True)})
        frames["online_log_scores"] = np.ascontiguousarray(block("log_scores").T)
        frames["weights"] = np.ascontiguousarray(block("weights").T)
        return TrialResult(
            trial_id=trial_id,
            status="ok",
            error=None,
            replay_mode=replay_mode,
            completed=completed,
            duration_s=n_frames / self.config.rate_hz,
            n_frames=n_frames,
            frames=frames,
            events=events,
            divergence={},
            seed=seed,
        )


class _BatchState:
    """B trials in flight: their frame step (compiled or reference) and their record.

    The step is a :class:`~replay.kernel.KernelState` (compiled) or a
    :class:`~replay.reference.ReferenceState` (numpy); both update the trials in place and
    show the operator the pose of q_t and the intention displayed after the previous frame.
    """

    def __init__(
        self,
        engine: Engine,
        q0: Array,
        available: NDArray[np.bool_],
        expected_frames: int | None = None,
        *,
        trial_major: bool = False,
    ) -> None:
        self.engine = engine
        self.B = q0.shape[0]
        self.recorder = _Recorder(self.B, engine._layout, expected_frames, trial_major=trial_major)
        self.kernel: KernelState | None = None
        self.step: KernelState | ReferenceState
        if engine._kernel is not None:
            self.kernel = self.step = engine._kernel.new_state(q0, available)
        else:
            self.step = ReferenceState(
                engine.wmra,
                engine.hmm,
                engine._C,
                engine._R_desired,
                engine.config,
                q0,
                available,
                record_fields=engine._layout.order[:-1],
            )

    def view(self, t: int, active: NDArray[np.bool_]) -> OperatorView:
        """What the operator sees at frame t (the pose of q_t, the last displayed intention)."""
        R_g, p_g = self.step.pose
        return OperatorView(
            t_s=np.full(self.B, t / self.engine.config.rate_hz),
            gripper_R=R_g.copy(),
            gripper_p_m=p_g / _MM_PER_M,
            intention=self.step.intention.copy(),
            assist_active=self.step.assist_active.copy(),
            active=active.copy(),
        )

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
    ) -> None:
        """Advance every active row by one control frame and record it (module docstring).

        Args:
            t: frame index.
            omega_i: (B, 3) the master's angular velocity in the WMRA frame (rad/s).
            v_mm: (B, 3) the master's linear velocity in the WMRA frame (mm/s).
            master_p: (B, 3) stylus positions (m), recorded.
            master_q: (B, 4) stylus quaternions, recorded (None: derived after the run).
            clutch: (B,) clutch pressed, recorded (already applied to omega_i, v_mm).
            toggle: (B,) the user's assistance toggle.
            active: (B,) trials still running.
        """
        rec_f, rec_i, rec_b = self.recorder.row(t)
        self.step.frame(
            t, omega_i, v_mm, master_p, master_q, clutch, toggle, active, rec_f, rec_i, rec_b
        )


def _check_command(
    cmd: MasterCommand,
    B: int,
    ids: list[str],
    active: NDArray[np.bool_],
    prev_R: Array | None,
    prev_p: Array | None,
) -> tuple[Array, Array, Array, NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]:
    """Validate an operator command and pass its stylus pose through the logged form.

    Rows of ended trials are replaced by the previous pose (no increment). The stylus
    orientation goes rotation → quaternion → rotation, the representation a log stores, so an
    open-loop replay of the recorded run reproduces it bit for bit.

    Raises:
        ReplayError: wrong shapes, or non-finite values in a running trial (names it).
    """
    R = np.asarray(cmd.stylus_R, dtype=np.float64)
    p = np.asarray(cmd.stylus_p_m, dtype=np.float64)
    flags = [np.asarray(x, dtype=bool) for x in (cmd.clutch, cmd.assist_toggle, cmd.done)]
    if R.shape != (B, 3, 3) or p.shape != (B, 3) or any(f.shape != (B,) for f in flags):
        raise ReplayError(
            f"operator command: expected stylus_R ({B}, 3, 3), stylus_p_m ({B}, 3) and "
            f"({B},) flags, got {R.shape}, {p.shape}, {[f.shape for f in flags]}"
        )
    finite = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(p).all(axis=1)
    bad = active & ~finite
    if bad.any():
        raise ReplayError(
            f"operator command: non-finite stylus pose for trial(s) "
            f"{[ids[b] for b in np.flatnonzero(bad)]}"
        )
    if prev_R is not None and prev_p is not None:
        R = np.where(active[:, None, None], R, prev_R)
        p = np.where(active[:, None], p, prev_p)
    quat = matrix_to_quat(R)
    return quat_to_matrix(quat), quat, p, flags[0], flags[1], flags[2]


def _divergence(frames: dict[str, np.ndarray], logged: LoggedTrial) -> dict[str, float]:
    """Largest gap between the replay and the log (fidelity: should be 0 for own logs).

    Intention agreement counts only frames where the log had an online state (≥ 0); a log
    recorded without recognition gives NaN.
    """
    n = len(frames["frame"])
    out = {
        "max_q_divergence_rad": math.nan,
        "max_gripper_divergence_rad": math.nan,
        "intention_agreement": math.nan,
    }
    if logged.q is not None:
        q_log = np.asarray(logged.q, dtype=np.float64)[:n]
        q_rep = np.stack([frames[f"q_{j}"] for j in range(7)], axis=1)[: len(q_log)]
        ok = np.isfinite(q_log).all(axis=1)
        if ok.any():
            out["max_q_divergence_rad"] = float(np.abs(q_rep[ok] - q_log[ok]).max())
    if logged.gripper_quat is not None:
        g_log = np.asarray(logged.gripper_quat, dtype=np.float64)[:n]
        quat = np.stack([frames[f"gripper_q{c}"] for c in "xyzw"], axis=1)[: len(g_log)]
        ok = np.isfinite(g_log).all(axis=1)
        if ok.any():
            # the angle formula is scale-free, so the logged quaternion need not be unit
            out["max_gripper_divergence_rad"] = float(quat_angle(quat[ok], g_log[ok]).max())
    if logged.intention is not None:
        intent_log = np.asarray(logged.intention, dtype=np.int64)[:n]
        has = (
            np.asarray(logged.state, dtype=np.int64)[:n] >= 0
            if logged.state is not None
            else intent_log >= 0
        )
        if has.any():
            agree = frames["intention"][: len(intent_log)][has] == intent_log[has]
            out["intention_agreement"] = float(agree.mean())
    return out
