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
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from preshape.replay.errors import ReplayError
from preshape.replay.frame_math import master_twist_mm, quat_angle, rotation_to_quat, stylus_rows
from preshape.replay.kernel import RECORD_FIELDS, FrameKernel, KernelState
from preshape.replay.kernel import stylus_rows as kernel_stylus_rows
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

#: frames per record stage of a lockstep run, and the stage's size in bytes it aims at
_STAGE_MIN = 4
_STAGE_MAX = 64
_STAGE_BYTES = 32 << 20
#: most frames per trial of one call of the fused closed loop
_CHUNK_FRAMES = 4096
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
    """Per-frame record of B trials.

    Lockstep (the closed loop and the numpy open loop): the frame loop writes frame t of every
    trial into one (B, ·) row of a small *stage* of frames, reused for the whole run; a full
    stage is copied out, trial by trial, into column chunks of the trials that were running at
    its first frame. Memory is therefore the frames the trials actually ran (not B × the
    longest trial, which a time-out makes 10–30× larger), and nothing writes scattered rows
    into freshly mapped memory (a first touch of a page costs ~1 ms on some virtual machines,
    more than a frame's arithmetic). Trial-major (the compiled open loop): one (B, ·, T)
    block the kernel fills; a trial's columns are views of it.
    """

    def __init__(
        self,
        batch: int,
        layout: _Layout,
        expected_frames: int | None = None,
        *,
        trial_major: bool = False,
        derive_quaternions: bool = False,
    ) -> None:
        self.batch = batch
        self.layout = layout
        self.n_frames = 0
        #: the gripper quaternion columns are derived here from the recorded rotations (the
        #: numpy path; the kernel writes them itself)
        self.derive_quaternions = derive_quaternions
        #: one (B, ·, T) block filled by the compiled open loop: each field of each trial is
        #: one contiguous run of its frames, so a trial's columns are read back as views,
        #: without a transposing copy of the whole record
        self.trial_major = trial_major
        if trial_major:
            if expected_frames is None:
                raise ReplayError("recorder: a trial-major record needs its number of frames")
            self.f = np.empty((batch, layout.width, expected_frames))
            self.i = np.empty((batch, 2, expected_frames), dtype=np.int64)
            self.b = np.empty((batch, 3, expected_frames), dtype=bool)
            return
        per_frame = max(1, batch * layout.width * 8)
        self.stage_frames = max(_STAGE_MIN, min(_STAGE_MAX, _STAGE_BYTES // per_frame))
        # uninitialised: every row a trial reads back is written by its frame
        self.f = np.empty((self.stage_frames, batch, layout.width))
        self.i = np.empty((self.stage_frames, batch, 2), dtype=np.int64)
        self.b = np.empty((self.stage_frames, batch, 3), dtype=bool)
        self.t0 = 0  # frame index of the stage's first row
        self.rows = np.zeros(batch, dtype=bool)  # trials running at the stage's first frame
        self.chunks: list[list[tuple[Array, NDArray[np.int64], NDArray[np.bool_]]]] = [
            [] for _ in range(batch)
        ]
        self.finished = False

    def row(
        self, t: int, active: NDArray[np.bool_]
    ) -> tuple[Array, NDArray[np.int64], NDArray[np.bool_]]:
        """The (B, ·) record rows of frame t, for the trials ``active`` in it.

        Frames come in order 0, 1, 2, …; a trial that has ended never runs again.
        """
        if self.trial_major or self.finished:
            raise ReplayError("recorder: rows are written only while a lockstep run is going")
        if t != self.n_frames:
            raise ReplayError(f"recorder: frame {t} after frame {self.n_frames - 1}")
        k = t - self.t0
        if k == self.stage_frames:
            self._flush()
            k = 0
        if k == 0:
            self.rows = np.array(active, dtype=bool)
        self.n_frames = t + 1
        return self.f[k], self.i[k], self.b[k]

    def _flush(self) -> None:
        """Copy the stage's frames out to the chunks of the trials it holds."""
        m = self.n_frames - self.t0
        rows = np.flatnonzero(self.rows)
        if m > 0 and rows.size:
            f = self.f[:m]
            if self.derive_quaternions:
                L = self.layout.slices
                R = f[:, rows, L["gripper_R"]].reshape(m * rows.size, 3, 3)
                # frames after a trial's end in its last stage hold garbage, never read back
                with np.errstate(all="ignore"):
                    quat = rotation_to_quat(R)
                f[:, rows, L["gripper_q"]] = quat.reshape(m, rows.size, 4)
            for b in rows:
                self.chunks[b].append(
                    (f[:, b].T.copy(), self.i[:m, b].T.copy(), self.b[:m, b].T.copy())
                )
        self.t0 = self.n_frames

    def finish(self) -> None:
        """End a lockstep run: copy out the last, partly filled stage."""
        if not self.trial_major and not self.finished:
            self._flush()
            self.finished = True

    def trial(self, b: int, n_frames: int) -> tuple[Array, NDArray[np.int64], NDArray[np.bool_]]:
        """Trial b's first n_frames frames, column-major: (k, T) arrays with contiguous rows.

        A trial-major record gives views of its block (the results share it); a lockstep
        record gives one copy gathered from the trial's chunks, and then lets them go (each
        trial is read once, by its result).
        """
        if self.trial_major:
            return self.f[b, :, :n_frames], self.i[b, :, :n_frames], self.b[b, :, :n_frames]
        if not self.finished:
            raise ReplayError("recorder: a trial is read back after the run has finished")
        pieces = self.chunks[b]
        have = sum(p[0].shape[1] for p in pieces)
        if have < n_frames:
            raise ReplayError(f"recorder: trial {b} has {have} frames, {n_frames} asked")
        out = (
            np.empty((self.layout.width, n_frames)),
            np.empty((2, n_frames), dtype=np.int64),
            np.empty((3, n_frames), dtype=bool),
        )
        at = 0
        for piece in pieces:
            if at >= n_frames:
                break
            n = min(piece[0].shape[1], n_frames - at)
            for dst, src in zip(out, piece, strict=True):
                dst[:, at : at + n] = src[:, :n]
            at += n
        self.chunks[b] = []
        return out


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
            state.recorder.finish()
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
        fused = getattr(operator, "run_in_kernel", None)
        if fused is not None and state.kernel is not None:
            self._closed_loop_fused(state, fused, max_frames, n_frames, completed)
        else:
            stylus = _Stylus(B, self.config.dt, self._M, compiled=self._kernel is not None)
            t = 0
            while active.any():
                view = state.view(t, active)
                cmd = operator.reset(view) if t == 0 else operator(view)
                R_cmd, p_cmd, clutch, toggle, done = _check_command(cmd, B, ids, active)
                quat, p, omega_i, v_mm = stylus.step(R_cmd, p_cmd, active, clutch)
                state.frame(t, omega_i, v_mm, p, quat, clutch, toggle, active)
                t += 1
                ended = active & (done | (t >= max_frames))
                completed |= active & done
                n_frames[ended] = t
                active = active & ~ended
        state.recorder.finish()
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

    def _closed_loop_fused(
        self,
        state: _BatchState,
        run_in_kernel: Callable[..., None],
        max_frames: NDArray[np.int64],
        n_frames: NDArray[np.int64],
        completed: NDArray[np.bool_],
    ) -> None:
        """The closed loop of an operator that runs inside the compiled frame loop (the
        simulated operator, ``datasets.operator.loop``): chunks of frames per call, each
        trial's frames copied out into its record chunks after each call (the memory of a
        chunk, not of B × the longest trial)."""
        B = state.B
        rec = state.recorder
        width = self._layout.width
        K = max(_STAGE_MAX, min(_CHUNK_FRAMES, _STAGE_BYTES // max(1, B * width * 8)))
        rec_f = np.empty((B, width, K))
        rec_i = np.empty((B, 2, K), dtype=np.int64)
        rec_b = np.empty((B, 3, K), dtype=bool)
        t0 = np.zeros(B, dtype=np.int64)
        active = np.ones(B, dtype=bool)
        n_run = np.zeros(B, dtype=np.int64)
        while active.any():
            run_in_kernel(
                state.kernel, t0, max_frames, self.config.rate_hz, active, completed, n_run,
                rec_f, rec_i, rec_b,
            )  # fmt: skip
            for b in np.flatnonzero(n_run):
                n = int(n_run[b])
                rec.chunks[b].append(
                    (rec_f[b, :, :n].copy(), rec_i[b, :, :n].copy(), rec_b[b, :, :n].copy())
                )
            t0 += n_run
        n_frames[:] = t0
        rec.n_frames = int(t0.max(initial=0))
        rec.finished = True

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
        self.recorder = _Recorder(
            self.B,
            engine._layout,
            expected_frames,
            trial_major=trial_major,
            # the kernel writes the gripper quaternions itself
            derive_quaternions=engine._kernel is None,
        )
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
        rec_f, rec_i, rec_b = self.recorder.row(t, active)
        self.step.frame(
            t, omega_i, v_mm, master_p, master_q, clutch, toggle, active, rec_f, rec_i, rec_b
        )


class _Stylus:
    """The closed loop's stylus from frame to frame: the commanded pose as a log holds it,
    and the master twist between consecutive poses (``frame_math.stylus_rows``; compiled:
    ``kernel.stylus_rows``, the same bits without a dozen numpy calls per frame)."""

    def __init__(self, B: int, dt: float, M: Array, *, compiled: bool) -> None:
        self.dt, self.M, self.compiled = dt, M, compiled
        self.first = True
        self.R = np.empty((B, 3, 3))
        self.p = np.empty((B, 3))
        if compiled:  # the pose of the previous frame and of this one, swapped each frame
            self.R_next = np.empty((B, 3, 3))
            self.p_next = np.empty((B, 3))
            self.quat = np.empty((B, 4))
            self.omega_i = np.empty((B, 3))
            self.v_mm = np.empty((B, 3))

    def step(
        self, R_cmd: Array, p_cmd: Array, active: NDArray[np.bool_], clutch: NDArray[np.bool_]
    ) -> tuple[Array, Array, Array, Array]:
        """``(quat, p, omega_i, v_mm)`` of this frame's command (arrays reused next frame)."""
        first, self.first = self.first, False
        if not self.compiled:
            R, quat, p, omega_i, v_mm = stylus_rows(
                first, R_cmd, p_cmd, active, clutch, self.R, self.p, self.dt, self.M
            )
            self.R, self.p = R, p
            return quat, p, omega_i, v_mm
        c = np.ascontiguousarray
        kernel_stylus_rows(
            first, c(R_cmd, dtype=np.float64), c(p_cmd, dtype=np.float64),
            c(active, dtype=np.bool_), c(clutch, dtype=np.bool_), self.R, self.p, self.dt,
            self.M, self.R_next, self.quat, self.p_next, self.omega_i, self.v_mm,
        )  # fmt: skip
        self.R, self.R_next = self.R_next, self.R
        self.p, self.p_next = self.p_next, self.p
        return self.quat, self.p, self.omega_i, self.v_mm


def _check_command(
    cmd: MasterCommand,
    B: int,
    ids: list[str],
    active: NDArray[np.bool_],
) -> tuple[Array, Array, NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]:
    """Validate an operator command: ``(stylus_R, stylus_p_m, clutch, toggle, done)``.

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
    # the usual case, every value finite, in two reductions; else which running rows are not
    if np.isfinite(R).all() and np.isfinite(p).all():
        return R, p, flags[0], flags[1], flags[2]
    finite = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(p).all(axis=1)
    bad = active & ~finite
    if bad.any():
        raise ReplayError(
            f"operator command: non-finite stylus pose for trial(s) "
            f"{[ids[b] for b in np.flatnonzero(bad)]}"
        )
    return R, p, flags[0], flags[1], flags[2]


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
