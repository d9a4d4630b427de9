"""A simulated person at the Phantom Omni, closed loop, for B trials in lockstep.

Each frame the operator sees only what a user sees (``replay.OperatorView``: the gripper pose,
the intention the system displays, the time) and knows only its own goal; it answers with the
stylus pose, the clutch, the assistance key and "done" (``replay.MasterCommand``). It never
reads the assistance parameters or the engine's internals, so whatever time assistance saves
emerges from the closed loop: a submovement is planned on the *perceived* error, the scaled arm
moves further than planned, the operator sees it late, brakes, and re-plans.

The model, from the motor-control literature:

* **Delay.** The operator acts on the gripper pose (and displayed intention) of
  ``feedback_delay_s`` ago.
* **Intermittent control.** Movement is a sequence of discrete submovements separated by pauses
  to re-plan (Craik 1947; Miall, Weir & Stein 1993). Each submovement rotates the stylus about
  a fixed axis with the minimum-jerk, bell-shaped speed profile s(τ) = 10τ³ − 15τ⁴ + 6τ⁵
  (Flash & Hogan 1985), peak speed 1.875·A/T.
* **Amplitude and duration.** A submovement aims to remove a fraction (``primary_gain`` < 1:
  primary submovements undershoot) of the perceived error A; its duration follows the
  square-root approximation of Fitts' law that Meyer et al. (1988) fitted to wrist rotations,
  T = a + b·sqrt(A / W) with W = 2 × tolerance, but never faster than the subject's peak
  comfortable speed. Small corrections near the goal are therefore slow (precision phase).
  A and W are both in the gripper's space (the rotation wanted of the gripper and the
  gripper's tolerance, DESIGN §8): difficulty is invariant to the control–display gain (Casiez,
  Vogel, Balakrishnan & Cockburn 2008), so a learnt gain changes the stylus amplitude (and so
  the peak-speed bound) but not the difficulty.
* **Signal-dependent noise.** The endpoint of a submovement scatters with an SD that grows
  linearly with its mean speed A/T (Meyer et al. 1988; Schmidt et al. 1979; Harris & Wolpert
  1998), plus physiological tremor at 8–12 Hz (Elble & Koller 1990) about the current axis.
* **Mapping error.** The operator turns the wanted gripper rotation into a stylus rotation by
  an imperfect mental inverse of the master→WMRA axis map (DESIGN §3.4): the direction is off
  by a small rotation that drifts as an Ornstein–Uhlenbeck process (visuomotor rotations are
  learnt incompletely: Krakauer et al. 2000).
* **Online correction.** During a submovement the operator watches (delayed, at
  ``perception_hz``) and brakes when the error, extrapolated over its own delay and the brake
  (a forward model: Miall, Weir, Wolpert & Stein 1993), will be within the goal, or when the
  error starts growing (moving the wrong way, or past the goal: the overshoot the paper's
  subjects showed under assistance).
* **Internal model of the gain.** After each submovement the operator compares the gripper
  rotation it saw with the one it wanted and moves its estimate of the master→gripper gain
  part of the way (visuomotor gain changes are adapted quickly: Krakauer et al. 2000). Under
  scaling it thus learns to command less, from what it sees, not from s_up.
* **Blocked arm.** When two submovements in a row achieve almost nothing (the arm is at a joint
  limit or damped near a singularity), the operator turns the gripper sideways across the
  error by ``detour_rad`` and then heads for the goal again (an assumption: people explore
  when a direct approach fails).
* **Gimbal range and clutching.** The stylus must stay inside the gimbal's range
  (``datasets.operator.gimbal``); a rotation that does not fit is shortened, and if too little
  fits the operator presses the clutch, turns the stylus back past the centre, releases and
  re-plans (a pause each time).
* **Completion.** When the gripper looks aligned within ``accept_fraction`` × tolerance (or
  within the tolerance while the arm no longer gets closer) the operator holds still; the
  trial is done once the perceived error has stayed under the tolerance for the dwell time.
  The engine's time-out ends trials that never get there.
* **Assistance key.** In assisted trials the key starts off (``key_initially_on``; the paper's
  users "had the option of activating scaled assistance or deactivating it", §IV-B). When the
  displayed intention is decided and shows the operator's goal, the operator turns assistance
  on after a choice reaction time; when it shows another configuration, off again. A reaction
  in progress is dropped if the display changes back first. Pressing the key costs a pause of
  the movement (``key_press_s``: a moving stylus brakes, and the next plan waits): the paper's
  subjects said the key "diverted their attention from the gripper movements" (§V).
* **Movement onset.** The first action after the start signal (the end of the start reaction
  time) is reported as a ``movement_onset`` event, so detection can be counted from it.
* **Change of intention.** In the trials that ask for it, once the perceived error to the first
  goal has shrunk by the trial's ``change_fraction`` (drawn in the study's range), the
  operator is told to preshape the other part: it brakes, reacts and continues to the new goal.

Parameters (population distributions of :func:`datasets.operator.params.draw_subject`, per
trial variation in :func:`~datasets.operator.params.draw_trial`):

=========================  ============================  ===========================================
parameter                  subject distribution          source / rationale
=========================  ============================  ===========================================
visual feedback delay      N(0.16, 0.03) s in [0.10,     visual corrections need ~100–250 ms (Keele
                           0.25]                         & Posner 1968; Carlton 1981)
start reaction time        N(0.30, 0.05) s; trial        simple visual RT ~0.2–0.3 s (Welford 1980)
                           ×LN(0.2)
assistance key RT          N(0.55, 0.12) s; event        two-choice RT ~0.35–0.45 s (Hick 1952;
                           ×LN(0.3)                      Hyman 1953) plus a glance from the gripper
                                                         to the display (the paper's subjects, §V)
key press pause            N(0.28, 0.05) s in [0.15,     keystroke K = 0.28 s for an average
                           0.45]                         typist (Card, Moran & Newell 1980, KLM)
key initial state          off                           paper §IV-B ("option of activating")
re-plan pause              N(0.20, 0.05) s; event        psychological refractory period ~0.1–0.3 s
                           ×LN(0.3)                      (Welford 1952); 2–3 corrections per second
                                                         (Miall et al. 1993)
submovement profile        minimum jerk                  Flash & Hogan 1985
duration law a, b          N(0.20, 0.04) s, N(0.15,      form: Meyer et al. 1988 (wrist rotations);
                           0.03) s                       values: assumption, slower than free wrist
                                                         movements
peak stylus speed          LN(45°/s, 0.25); trial        assumption: far below rapid free wrist
                           ×LN(0.1)                      rotations (hundreds of °/s, Meyer et al.
                                                         1988): users pace themselves to an arm
                                                         whose joints move ≤ 0.9 rad/s
primary gain               N(0.92, 0.03) in [0.82,       primary submovements undershoot (Meyer et
                           0.99]                         al. 1988; Elliott et al. 2001)
endpoint noise             SD = k·A/T + 0.3°, k ~        linear in mean speed (Meyer et al. 1988;
                           N(0.06, 0.015) s              Schmidt et al. 1979)
tremor                     8–12 Hz, N(0.05°, 0.015°)     band: Elble & Koller 1990; amplitude:
                                                         assumption (small)
direction (mapping) error  OU, SD U(5°, 15°) per axis,   incomplete visuomotor adaptation (Krakauer
                           τ N(4, 1) s                   et al. 2000); magnitude: assumption
gain adaptation            N(0.5, 0.1) in [0.2, 0.8]     fast gain adaptation (Krakauer et al.
                           per submovement               2000); value: assumption
gimbal range               URDF: yaw ±140.7°, pitch      geomagic.urdf; the operator uses 80 % of it
                           ±64.5°, roll ±147.8°
clutch press / release     N(0.15, 0.03) s each; return  assumption
                           at 3 × peak speed, ≤ 1 s
online brake               0.12 s linear deceleration    assumption
blocked arm detour         25° across the error after 2  assumption (people explore when a direct
                           submovements achieving < 20 % approach fails)
perception rate            90 Hz                         above flicker fusion (~60 Hz)
accept / stop thresholds   0.8 × / 0.5 × tolerance       assumption; tolerance and dwell are study
                                                         fields (the supervisor's judgement, paper
                                                         §IV)
=========================  ============================  ===========================================

Randomness. Subject parameters come from the subject's stream, trial variation and every event
draw from the trial's own streams (:mod:`datasets.operator.params`), through per-row pools
(:class:`~datasets.operator.streams.RowStreams`); every per-frame computation is row-wise
(:mod:`datasets.operator.rowmath`). A trial's commands are therefore identical whatever other
trials share its batch.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from preshape.datasets.operator.frame import (
    BRAKE,
    DONE,
    HOLD,
    MOVE,
    PRESS,
    RELEASE,
    RETURN,
    WAIT,
    advance_brakes,
    advance_segments,
    advance_timers,
    command,
    perceived_error,
)
from preshape.datasets.operator.gimbal import half_ranges
from preshape.datasets.operator.params import SubjectParams, TrialParams
from preshape.datasets.operator.rowmath import (
    dot3,
    exp_map,
    log_map,
    matmul,
    matmul_t,
    matvec,
    norm3,
)
from preshape.datasets.operator.streams import RowStreams
from preshape.replay.types import MasterCommand, OperatorView

__all__ = ["OperatorSettings", "OperatorTrial", "SimulatedOperators"]

Array = NDArray[np.float64]
_DEG = math.pi / 180.0

#: a submovement that achieved less than this share of what was wanted found the arm blocked
_BLOCKED = 0.2


@dataclass(frozen=True)
class OperatorSettings:
    """What the operator knows of the task (never of the assistance).

    Attributes:
        rate_hz: control-frame rate (the operator integrates its stylus at it).
        tolerance_rad: orientation error accepted as aligned.
        dwell_s: how long the alignment must be held.
        max_duration_s: the trial's time-out (a requested change comes at the latest at
            ``change_deadline_fraction`` of it).
        accept_fraction: the operator stops correcting below this share of the tolerance.
        stop_fraction: during a submovement it brakes below this share of the tolerance.
        overshoot_margin_rad: it brakes when the error grows this far above its minimum.
        brake_s: duration of a brake.
        comfort_fraction: share of the gimbal half-range the operator uses.
        return_speed_factor: clutched return speed relative to the peak speed.
        return_max_s: longest clutched return (no precision is needed there).
        max_amplitude_rad: largest single submovement.
        change_deadline_fraction: latest change time as a share of the time-out.
        perception_hz: how often the operator takes in the scene (above flicker fusion).
        detour_rad: size of the sideways rotation tried when the arm is blocked.
        master_to_wmra: (3, 3) the axis map the operator tries to invert (DESIGN §3.4).
        key_initially_on: the assistance key's state at the start of an assisted trial.
    """

    rate_hz: float
    tolerance_rad: float
    dwell_s: float
    max_duration_s: float
    master_to_wmra: Array
    accept_fraction: float = 0.8
    stop_fraction: float = 0.5
    overshoot_margin_rad: float = 2.0 * _DEG
    brake_s: float = 0.12
    comfort_fraction: float = 0.8
    return_speed_factor: float = 3.0
    return_max_s: float = 1.0
    max_amplitude_rad: float = 90.0 * _DEG
    change_deadline_fraction: float = 0.4
    perception_hz: float = 90.0
    detour_rad: float = 25.0 * _DEG
    key_initially_on: bool = False


@dataclass(frozen=True)
class OperatorTrial:
    """One row of the batch: the trial's goal, its subject and its random streams.

    Attributes:
        target: index of the configuration the trial starts toward.
        change_to: index asked for midway, or −1.
        assist_available: whether the assistance key exists in this trial.
        subject: the subject's parameters.
        params: this trial's variation.
        events_rng: the trial's ``events`` stream.
    """

    target: int
    change_to: int
    assist_available: bool
    subject: SubjectParams
    params: TrialParams
    events_rng: np.random.Generator


class SimulatedOperators:
    """The operator model for B trials (module docstring); a ``replay.BatchOperator``.

    The stylus moves in segments about a fixed axis (a submovement, its brake, a clutched
    return), so its orientation is R_seg + sin φ·K R_seg + (1 − cos φ)·K² R_seg (Rodrigues,
    K the skew matrix of the unit axis) with only the angle φ changing per frame; tremor is an
    oscillation of φ about the current axis.

    Args:
        trials: one row per trial, in the engine's order.
        desired_rotations: (N, 3, 3) the configurations' desired gripper frames (the goals the
            operator knows: the paper's subjects saw the object).
        names: the configurations' names (for events).
        settings: task knowledge.
    """

    def __init__(
        self,
        trials: Sequence[OperatorTrial],
        desired_rotations: Array,
        names: Sequence[str],
        settings: OperatorSettings,
    ) -> None:
        self.settings = settings
        self.names = list(names)
        self._goals = np.ascontiguousarray(desired_rotations, dtype=np.float64)
        B = len(trials)
        self.B = B
        self.dt = 1.0 / settings.rate_hz
        self._every = max(1, round(settings.rate_hz / settings.perception_hz))
        M = np.asarray(settings.master_to_wmra, dtype=np.float64)
        self._M_inv = np.ascontiguousarray(np.linalg.inv(M))  # the mental inverse
        self._limits = settings.comfort_fraction * half_ranges()
        self._streams = RowStreams([tr.events_rng for tr in trials])

        def col(get: Callable[[OperatorTrial], float]) -> Array:
            return np.array([get(tr) for tr in trials], dtype=np.float64)

        self._delay = np.array(
            [round(tr.subject.feedback_delay_s * settings.rate_hz) for tr in trials],
            dtype=np.int64,
        )
        self._H = int(self._delay.max(initial=0)) + 2
        self._key_rt = col(lambda tr: tr.subject.key_rt_s)
        self._pause = col(lambda tr: tr.subject.replan_pause_s)
        self._sub_a = col(lambda tr: tr.subject.sub_a_s / tr.params.speed_factor)
        self._sub_b = col(lambda tr: tr.subject.sub_b_s / tr.params.speed_factor)
        self._peak = col(lambda tr: tr.subject.peak_speed * tr.params.speed_factor)
        self._gain = col(lambda tr: tr.subject.primary_gain * tr.params.gain_factor)
        self._adapt = col(lambda tr: tr.subject.gain_adaptation)
        self._noise_k = col(lambda tr: tr.subject.endpoint_noise_s)
        self._noise_floor = col(lambda tr: tr.subject.endpoint_floor)
        self._map_sd = col(lambda tr: tr.subject.mapping_sd)
        self._map_tau = col(lambda tr: tr.subject.mapping_tau_s)
        self._press = col(lambda tr: tr.subject.clutch_press_s)
        self._key_press = col(lambda tr: tr.subject.key_press_s)
        # the two tremor components' sum scaled by amp / √2 (an RMS of amp about the axis)
        self._tremor_scale = col(lambda tr: tr.subject.tremor_amp) / math.sqrt(2.0)
        self._start_rt = col(lambda tr: tr.params.start_rt_s)
        self._change_frac = col(lambda tr: tr.params.change_fraction)
        self._tremor_f = np.stack([tr.params.tremor_freq_hz for tr in trials]) * (2.0 * math.pi)
        self._tremor_ph = np.stack([tr.params.tremor_phase for tr in trials])
        self._drift_a = np.stack([tr.params.drift_amp_m for tr in trials])
        self._drift_f = np.stack([tr.params.drift_freq_hz for tr in trials]) * (2.0 * math.pi)
        self._drift_ph = np.stack([tr.params.drift_phase for tr in trials])
        self._map = np.stack([tr.params.mapping0 for tr in trials])

        self.goal = np.array([tr.target for tr in trials], dtype=np.int64)
        self.change_to = np.array([tr.change_to for tr in trials], dtype=np.int64)
        self.available = np.array([tr.assist_available for tr in trials], dtype=bool)
        self._events: list[list[tuple[float, str, str]]] = [[] for _ in range(B)]
        self._rows = np.arange(B)

        self.phase = np.full(B, WAIT, dtype=np.int64)
        self.timer = np.zeros(B)
        self.extra_wait = np.zeros(B)
        # the current segment: R_seg, its Rodrigues terms, the angle and its plan
        eye = np.broadcast_to(np.eye(3), (B, 3, 3))
        self.seg_R = eye.copy()
        self.seg_K1 = np.zeros((B, 3, 3))
        self.seg_K2 = np.zeros((B, 3, 3))
        self.phi = np.zeros(B)
        self.phi_rate = np.zeros(B)
        self.sub_t = np.zeros(B)
        self.sub_T = np.ones(B)
        self.sub_A = np.zeros(B)
        self.sub_min = np.zeros(B)
        self.brake_rate = np.zeros(B)
        self.pending_dir = np.zeros((B, 3))
        self.hold = np.zeros(B)
        # what the operator perceives (refreshed at the perception rate)
        self.err_vec = np.zeros((B, 3))
        self.err = np.zeros(B)
        self.err_prev = np.zeros(B)
        self.shown = np.full(B, -1, dtype=np.int64)
        self.R_seen = eye.copy()
        # internal model of the master→gripper gain, learnt from each submovement
        self.log_gain = np.zeros(B)
        self.plan_R_seen = eye.copy()
        self.plan_want = np.zeros((B, 3))
        self.learn = np.zeros(B, dtype=bool)
        self.blocked = np.zeros(B, dtype=np.int64)
        self.clutch = np.zeros(B, dtype=bool)
        self.toggle = self.available & settings.key_initially_on
        self.onset = np.zeros(B, dtype=bool)
        self.key_pending = np.zeros(B, dtype=bool)
        self.key_due = np.zeros(B)
        self.changed = self.change_to < 0
        self.e0 = np.zeros(B)
        self.map_t = np.zeros(B)
        self._k = 0
        self._hist_R = np.zeros((self._H, B, 3, 3))
        self._hist_I = np.full((self._H, B), -1, dtype=np.int64)
        # the compiled frame update's per-row outcomes (datasets.operator.frame)
        self._ended = np.empty(B, dtype=np.int64)
        self._stopped = np.empty(B, dtype=bool)
        self._expired = np.empty(B, dtype=bool)

    # ---- the BatchOperator protocol ---------------------------------------------------------

    def reset(self, view: OperatorView) -> MasterCommand:
        """Frame 0: stylus at its neutral pose; the operator starts after its reaction time."""
        self._k = 0
        self._hist_R[:] = view.gripper_R[None]
        self._hist_I[:] = view.intention[None]
        self.phase[:] = WAIT
        self.timer[:] = self._start_rt
        self._perceive(view.t_s, np.ones(self.B, dtype=bool))
        self.e0 = self.err.copy()
        self.err_prev = self.err.copy()
        return self._command(view.t_s)

    def act(self, view: OperatorView) -> MasterCommand:
        """The command for the current frame (the protocol's ``__call__``)."""
        return self(view)

    def events(self) -> list[list[tuple[float, str, str]]]:
        """Per trial, ``(t_s, "movement_onset", goal)`` at the first action after the start
        signal and ``(t_s, "intention_change", new_target)`` when the goal changed."""
        return [list(e) for e in self._events]

    def __call__(self, view: OperatorView) -> MasterCommand:
        """Advance every running row by one frame (module docstring)."""
        st = self.settings
        dt = self.dt
        t = view.t_s
        self._k += 1
        slot = self._k % self._H
        self._hist_R[slot] = view.gripper_R
        self._hist_I[slot] = view.intention
        live = view.active & (self.phase != DONE)
        ph = self.phase
        if self._k % self._every == 0:
            self._perceive(t, live)

        # submovements and clutched returns: minimum-jerk angle along the segment's axis
        # (compiled: datasets.operator.frame, the numpy expressions' bits row by row)
        ended = self._ended
        if advance_segments(
            live, ph, self.sub_t, self.sub_T, self.sub_A, self.phi, self.phi_rate, dt, ended
        ):
            done_move = ended == MOVE
            if done_move.any():
                self._wait(np.flatnonzero(done_move))
            done_return = ended == RETURN
            if done_return.any():
                ph[done_return] = RELEASE
                self.timer[done_return] = self._press[done_return]

        stopped = self._stopped
        if advance_brakes(live, ph, self.sub_t, self.phi, self.brake_rate, dt, st.brake_s, stopped):
            self._wait(np.flatnonzero(stopped))

        expired = self._expired
        if advance_timers(live, ph, self.timer, dt, expired):
            pressed = expired & (ph == PRESS)
            if pressed.any():
                self._start_return(np.flatnonzero(pressed))
            released = expired & (ph == RELEASE)
            if released.any():
                self.clutch[released] = False
                self._wait(np.flatnonzero(released))
            plan = expired & (ph == WAIT)
            if plan.any():
                self._plan(np.flatnonzero(plan), t)
        return self._command(t)

    # ---- perception and decisions (at the perception rate) ---------------------------------

    def _perceive(self, t: Array, live: NDArray[np.bool_]) -> None:
        """Look at the (delayed) gripper and display; react to what is seen."""
        st = self.settings
        seen = np.maximum(self._k - self._delay, 0) % self._H
        self.R_seen = self._hist_R[seen, self._rows]
        self.shown = self._hist_I[seen, self._rows]
        self._error()
        err_rate = self._error_rate(live)

        # the supervisor asks for the other part once enough of the first error is gone
        ask = live & ~self.changed
        if ask.any():
            ask &= (self.err <= (1.0 - self._change_frac) * self.e0) | (
                t >= st.change_deadline_fraction * st.max_duration_s
            )
            if ask.any():
                self._change_goal(np.flatnonzero(ask), t)
                self._error()
                self.err_prev = np.where(ask, self.err, self.err_prev)
                err_rate = np.where(ask, 0.0, err_rate)

        if self.available.any():
            self._assistance_key(live & self.available, t)

        ph = self.phase
        err = self.err
        watch = live & (ph == MOVE)
        if watch.any():
            self.sub_min = np.where(watch, np.minimum(self.sub_min, err), self.sub_min)
            # predictive stop: where will the error be when a brake begun now has ended, given
            # what is seen now is feedback_delay old (a forward model, Miall et al. 1993)
            ahead = self._delay * self.dt + 0.5 * st.brake_s
            predicted = err + np.minimum(err_rate, 0.0) * ahead
            aligned = watch & (predicted < st.stop_fraction * st.tolerance_rad)
            past = watch & (err > self.sub_min + st.overshoot_margin_rad)
            brake = aligned | past
            if brake.any():
                self.brake_rate = np.where(brake, self.phi_rate, self.brake_rate)
                self.sub_t = np.where(brake, 0.0, self.sub_t)
                ph[brake] = BRAKE

        holding = live & (ph == HOLD)
        if holding.any():
            inside = err < st.tolerance_rad
            self.hold = np.where(holding & inside, self.hold + self._every * self.dt, self.hold)
            ph[holding & inside & (self.hold >= st.dwell_s)] = DONE
            slipped = holding & ~inside
            if slipped.any():
                ph[slipped] = WAIT
                self.timer[slipped] = 0.0

    def _error(self) -> None:
        """The perceived error, ``log_map(matmul_t(goal, R_seen))``, and its norm (compiled:
        ``frame.perceived_error``, the same bits)."""
        self.err_vec, self.err = perceived_error(self._goals, self.goal, self.R_seen)

    def _error_rate(self, live: NDArray[np.bool_]) -> Array:
        """How fast the perceived error shrinks or grows (rad/s), from the last two looks."""
        rate = (self.err - self.err_prev) / (self._every * self.dt)
        self.err_prev = np.where(live, self.err, self.err_prev)
        return rate

    def _lognormal(self, rows: NDArray[np.intp], median: Array, sigma: float) -> Array:
        return median * np.exp(sigma * self._streams.normal(rows, 1)[:, 0])

    def _wait(self, rows: NDArray[np.intp]) -> None:
        """Pause to re-plan (intermittent control), plus any reaction still owed."""
        self.phase[rows] = WAIT
        self.timer[rows] = self._lognormal(rows, self._pause[rows], 0.3) + self.extra_wait[rows]
        self.extra_wait[rows] = 0.0

    def _change_goal(self, rows: NDArray[np.intp], t: Array) -> None:
        """The supervisor asks for the other part: brake, react, go on to the new goal."""
        self.changed[rows] = True
        self.goal[rows] = self.change_to[rows]
        for b in rows:
            self._events[b].append((float(t[b]), "intention_change", self.names[self.goal[b]]))
        react = self._lognormal(rows, self._start_rt[rows], 0.2)
        ph = self.phase[rows]
        moving = rows[ph == MOVE]
        if moving.size:
            self.brake_rate[moving] = self.phi_rate[moving]
            self.sub_t[moving] = 0.0
            self.phase[moving] = BRAKE
        self.learn[rows] = False
        idle = (ph == WAIT) | (ph == HOLD)
        r = rows[idle]
        if r.size:
            self.phase[r] = WAIT
            self.timer[r] = np.maximum(self.timer[r], 0.0) + react[idle]
        # braking or clutching rows react at their next pause
        self.extra_wait[rows[~idle]] = react[~idle]
        self.hold[rows] = 0.0

    def _assistance_key(self, rows_mask: NDArray[np.bool_], t: Array) -> None:
        """Toggle assistance off when the shown intention is wrong, on when it is right."""
        shown = self.shown
        decided = shown >= 0
        wrong = decided & (shown != self.goal)
        right = decided & (shown == self.goal)
        want = rows_mask & ((self.toggle & wrong) | (~self.toggle & right))
        self.key_pending &= want  # the display changed back before the key was pressed
        start = want & ~self.key_pending
        if start.any():
            rows = np.flatnonzero(start)
            self.key_pending[rows] = True
            self.key_due[rows] = t[rows] + self._lognormal(rows, self._key_rt[rows], 0.3)
        press = self.key_pending & (t >= self.key_due)
        if press.any():
            self.toggle[press] = ~self.toggle[press]
            self.key_pending[press] = False
            self._key_pause(np.flatnonzero(press))

    def _key_pause(self, rows: NDArray[np.intp]) -> None:
        """Pressing the key pauses the movement: a moving stylus brakes, the next plan waits."""
        ph = self.phase[rows]
        moving = rows[ph == MOVE]
        if moving.size:
            self.brake_rate[moving] = self.phi_rate[moving]
            self.sub_t[moving] = 0.0
            self.phase[moving] = BRAKE
        waiting = rows[ph == WAIT]
        if waiting.size:
            self.timer[waiting] = np.maximum(self.timer[waiting], 0.0) + self._key_press[waiting]
        busy = rows[(ph != WAIT) & (ph != HOLD) & (ph != DONE)]
        if busy.size:
            self.extra_wait[busy] += self._key_press[busy]

    # ---- planning --------------------------------------------------------------------------

    def _stylus(self, rows: NDArray[np.intp]) -> Array:
        """Current stylus orientation (without tremor) of some rows."""
        phi = self.phi[rows][:, None, None]
        return (
            self.seg_R[rows]
            + np.sin(phi) * self.seg_K1[rows]
            + (1.0 - np.cos(phi)) * (self.seg_K2[rows])
        )

    def _new_segment(self, rows: NDArray[np.intp], axis_vec: Array) -> Array:
        """Start a segment about ``axis_vec`` from the current orientation; returns |axis_vec|."""
        R = self._stylus(rows)
        n = norm3(axis_vec)
        u = axis_vec / np.where(n > 0.0, n, 1.0)[:, None]
        K = np.zeros((len(rows), 3, 3))
        K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -u[:, 2], u[:, 1], -u[:, 0]
        K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = u[:, 2], -u[:, 1], u[:, 0]
        K1 = matmul(K, R)
        self.seg_R[rows] = R
        self.seg_K1[rows] = K1
        self.seg_K2[rows] = matmul(K, K1)
        self.phi[rows] = 0.0
        self.phi_rate[rows] = 0.0
        self.sub_t[rows] = 0.0
        return n

    def _plan(self, rows: NDArray[np.intp], t: Array) -> None:
        """Plan the next submovement of ``rows`` on the perceived error."""
        st = self.settings
        first = rows[~self.onset[rows]]
        if first.size:
            self.onset[first] = True
            for b in first.tolist():
                self._events[b].append((float(t[b]), "movement_onset", self.names[self.goal[b]]))
        self._learn_gain(rows)
        e = self.err[rows]
        # aligned: well inside the tolerance, or inside it with the arm not getting any closer
        aligned = (e < st.accept_fraction * st.tolerance_rad) | (
            (e < st.tolerance_rad) & (self.blocked[rows] >= 1)
        )
        if aligned.any():
            r = rows[aligned]
            self.phase[r] = HOLD
            self.hold[r] = 0.0
        rows = rows[~aligned]
        if rows.size == 0:
            return
        e = e[~aligned]
        z = self._streams.normal(rows, 7)
        # direction error: exact OU update over the time since the last plan
        rho = np.exp(-np.maximum(t[rows] - self.map_t[rows], 0.0) / self._map_tau[rows])
        self._map[rows] = (
            rho[:, None] * self._map[rows]
            + (self._map_sd[rows] * np.sqrt(1.0 - rho * rho))[:, None] * z[:, 0:3]
        )
        self.map_t[rows] = t[rows]
        gain = np.clip(self._gain[rows] * (1.0 + 0.05 * z[:, 3]), 0.6, 1.1)
        A = np.minimum(gain * e, st.max_amplitude_rad)
        want = self.err_vec[rows] * (A / e)[:, None]  # gripper rotation wanted, base frame
        detour = self.blocked[rows] >= 2
        if detour.any():
            # a way around: turn across the error (random side), then head for the goal again
            u = self.err_vec[rows[detour]] / e[detour, None]
            side = np.cross(u, z[detour, 4:7])
            side /= np.maximum(norm3(side), 1e-12)[:, None]
            want[detour] = st.detour_rad * side
            self.blocked[rows[detour]] = 0
        # through the learnt gain and the imperfect mental inverse of the axis map
        cmd = want * np.exp(-self.log_gain[rows])[:, None]
        a = matvec(self._M_inv[None], matvec(exp_map(self._map[rows]), cmd))
        # gimbal: shorten what does not fit; clutch when too little fits
        d = log_map(self._stylus(rows))
        L = self._limits[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(a > 0, (L - d) / a, np.where(a < 0, (-L - d) / a, np.inf))
        f = np.clip(room.min(axis=1), 0.0, 1.0)
        clutch = f < 0.5
        if clutch.any():
            r = rows[clutch]
            self.pending_dir[r] = a[clutch] / norm3(a[clutch])[:, None]
            self.phase[r] = PRESS
            self.clutch[r] = True
            self.timer[r] = self._press[r] * np.exp(0.2 * z[clutch, 4])
            self.learn[r] = False
        go = ~clutch
        if not go.any():
            return
        r = rows[go]
        a = a[go] * f[go, None]
        A_cmd = norm3(a)
        # Fitts in one space: the gripper rotation wanted against the gripper's tolerance; the
        # stylus amplitude only bounds the duration through the peak speed
        A_grip = f[go] * norm3(want[go])
        W = 2.0 * st.tolerance_rad
        T = np.maximum(
            self._sub_a[r] + self._sub_b[r] * np.sqrt(A_grip / W),
            1.875 * A_cmd / self._peak[r],
        )
        # signal-dependent endpoint noise, proportional to the mean speed
        sd = self._noise_k[r] * A_cmd / T + self._noise_floor[r]
        a = a + sd[:, None] * z[go, 4:7]
        self.sub_A[r] = self._new_segment(r, a)
        self.phase[r] = MOVE
        self.sub_T[r] = T
        self.sub_min[r] = self.err[r]
        self.plan_R_seen[r] = self.R_seen[r]
        self.plan_want[r] = want[go] * f[go, None]
        self.learn[r] = True

    def _learn_gain(self, rows: NDArray[np.intp]) -> None:
        """Compare what the last submovement did to the gripper with what was wanted."""
        r = rows[self.learn[rows]]
        self.learn[rows] = False
        if r.size == 0:
            return
        want = self.plan_want[r]
        w2 = dot3(want, want)
        seen = log_map(matmul_t(self.R_seen[r], self.plan_R_seen[r]))
        ok = w2 > (2.0 * _DEG) ** 2
        raw = dot3(seen, want) / np.where(ok, w2, 1.0)
        # hardly any progress: the arm is blocked (a joint limit, a singularity), which is no
        # gain to learn; twice in a row and the operator tries a way around
        blocked = ok & (raw < _BLOCKED)
        self.blocked[r] = np.where(blocked, self.blocked[r] + 1, np.where(ok, 0, self.blocked[r]))
        learn = ok & ~blocked
        ratio = np.clip(raw, 0.5, 4.0)
        new = self.log_gain[r] + self._adapt[r] * (np.log(ratio) - self.log_gain[r])
        self.log_gain[r] = np.where(learn, new, self.log_gain[r])

    def _start_return(self, rows: NDArray[np.intp]) -> None:
        """Clutch pressed: turn the stylus back past the centre, away from the coming motion."""
        target = -0.25 * self._limits[None, :] * self.pending_dir[rows]
        a = log_map(matmul_t(exp_map(target), self._stylus(rows)))
        n = self._new_segment(rows, a)
        T = np.clip(
            1.875 * n / (self.settings.return_speed_factor * self._peak[rows]),
            0.3,
            self.settings.return_max_s,
        )
        self.phase[rows] = RETURN
        self.sub_T[rows] = T
        self.sub_A[rows] = n

    def _command(self, t: Array) -> MasterCommand:
        """Stylus pose with tremor and postural drift, clutch, key and done."""
        R, p = command(
            t, self.phi, self._tremor_f, self._tremor_ph, self._tremor_scale, self.seg_R,
            self.seg_K1, self.seg_K2, self._drift_a, self._drift_f, self._drift_ph,
        )  # fmt: skip
        return MasterCommand(
            stylus_R=R,
            stylus_p_m=p,
            clutch=self.clutch.copy(),
            assist_toggle=self.toggle.copy(),
            done=self.phase == DONE,
        )
