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

Randomness. Subject parameters come from the subject's stream, trial variation from the
trial's ``params`` stream (:mod:`datasets.operator.params`), every event draw from a per-trial
SplitMix64 stream seeded by the trial's ``events`` stream (:mod:`datasets.operator.laws`). Every
law is compiled scalar code over one trial's row, so a trial's commands are identical whatever
other trials share its batch, and the engine's compiled closed loop runs the operator inside its
frame loop (:mod:`datasets.operator.loop`) with the same functions, so with the same bits.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from preshape.datasets.operator import laws
from preshape.datasets.operator.gimbal import half_ranges
from preshape.datasets.operator.laws import (
    EVENT_ONSET,
    SETTINGS,
    STATE_FLOATS,
    STATE_INTS,
    STATE_MATRICES,
    STATE_VECTORS,
    TRIAL_FLOATS,
    TRIAL_INTS,
    WAIT,
    OperatorConstants,
    OperatorState,
)
from preshape.datasets.operator.loop import run_chunk
from preshape.datasets.operator.params import SubjectParams, TrialParams
from preshape.jit import announce_cold_compile
from preshape.replay.types import MasterCommand, OperatorView

if TYPE_CHECKING:
    from preshape.replay.kernel import KernelState

__all__ = ["OperatorSettings", "OperatorTrial", "SimulatedOperators"]

Array = NDArray[np.float64]
_DEG = math.pi / 180.0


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

    The laws are :mod:`datasets.operator.laws`, compiled, over the rows of :attr:`constants`
    and :attr:`state`. The engine calls :meth:`reset` and then the operator once per frame
    with what the users see (:class:`~replay.types.OperatorView`); a compiled engine runs the
    operator inside its own frame loop instead (:meth:`run_in_kernel`), with the same laws
    and the same bits.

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
        self.B = B = len(trials)
        self.constants = _constants(trials, desired_rotations, settings)
        self.state = _state(trials, self.constants, settings)
        #: the stylus pose of the previous frame, as a log holds it (the fused loop's)
        self.stylus_R = np.empty((B, 3, 3))
        self.stylus_p = np.empty((B, 3))

    # ---- the BatchOperator protocol ---------------------------------------------------------

    def reset(self, view: OperatorView) -> MasterCommand:
        """Frame 0: stylus at its neutral pose; the operator starts after its reaction time."""
        t, R, intention = _seen(view)
        announce_cold_compile(laws.reset_rows, laws.step_rows)
        laws.reset_rows(self.constants, self.state, t, R, intention)
        return self._command()

    def __call__(self, view: OperatorView) -> MasterCommand:
        """Advance every running row by one frame (module docstring)."""
        t, R, intention = _seen(view)
        active = np.ascontiguousarray(view.active, dtype=np.bool_)
        laws.step_rows(self.constants, self.state, t, R, intention, active)
        return self._command()

    def act(self, view: OperatorView) -> MasterCommand:
        """The command for the current frame (the protocol's ``__call__``)."""
        return self(view)

    def events(self) -> list[list[tuple[float, str, str]]]:
        """Per trial, ``(t_s, "movement_onset", goal)`` at the first action after the start
        signal and ``(t_s, "intention_change", new_target)`` when the goal changed."""
        s = self.state
        n_events = s.i[:, STATE_INTS.index("ev_n")]
        kinds = {EVENT_ONSET: "movement_onset"}
        return [
            [
                (
                    float(s.ev_t[b, e]),
                    kinds.get(int(s.ev_kind[b, e]), "intention_change"),
                    self.names[int(s.ev_goal[b, e])],
                )
                for e in range(int(n_events[b]))
            ]
            for b in range(self.B)
        ]

    def values(self, name: str) -> np.ndarray:
        """The rows of one named field of the operators' state or parameters (a view; the
        names of :mod:`datasets.operator.laws`' ``STATE_*``, ``TRIAL_*`` and ``SETTINGS``)."""
        s, c = self.state, self.constants
        for names, arr in (
            (STATE_FLOATS, s.f),
            (STATE_INTS, s.i),
            (STATE_MATRICES, s.m),
            (STATE_VECTORS, s.v),
            (TRIAL_FLOATS, c.p),
            (TRIAL_INTS, c.q),
        ):
            if name in names:
                return arr[:, names.index(name)]
        if name in SETTINGS:
            return c.g[SETTINGS.index(name) : SETTINGS.index(name) + 1]
        raise KeyError(f"SimulatedOperators.values: no field {name!r}")

    def _command(self) -> MasterCommand:
        flag = self.values
        return MasterCommand(
            stylus_R=self.values("cmd_R").copy(),
            stylus_p_m=self.values("cmd_p").copy(),
            clutch=flag("clutch") != 0,
            assist_toggle=flag("toggle") != 0,
            done=flag("done") != 0,
        )

    # ---- the fused closed loop ----------------------------------------------------------------

    def run_in_kernel(
        self,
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
        """Up to ``rec_f.shape[2]`` frames of every ``active`` trial in one compiled call: the
        operator (:func:`~datasets.operator.laws.operator_step`, from the pose and intention
        the trial shows) and the engine's frame (``replay.kernel``), frame after frame
        (:func:`datasets.operator.loop.closed_loop_chunk`, which documents the arguments)."""
        run_chunk(self, kernel, t0, limit, rate_hz, active, completed, n_run, rec_f, rec_i, rec_b)


def _seen(view: OperatorView) -> tuple[Array, Array, NDArray[np.int64]]:
    """The view's fields a user sees, as the compiled rows take them."""
    c = np.ascontiguousarray
    return (
        c(view.t_s, dtype=np.float64),
        c(view.gripper_R, dtype=np.float64),
        c(view.intention, dtype=np.int64),
    )


def _constants(
    trials: Sequence[OperatorTrial], goals: Array, st: OperatorSettings
) -> OperatorConstants:
    """The trials' parameters and the task's settings as the compiled laws take them."""
    B = len(trials)
    delay = [round(tr.subject.feedback_delay_s * st.rate_hz) for tr in trials]
    trial_floats: dict[str, Callable[[OperatorTrial], float]] = {
        "key_rt": lambda tr: tr.subject.key_rt_s,
        "pause": lambda tr: tr.subject.replan_pause_s,
        "sub_a": lambda tr: tr.subject.sub_a_s / tr.params.speed_factor,
        "sub_b": lambda tr: tr.subject.sub_b_s / tr.params.speed_factor,
        "peak": lambda tr: tr.subject.peak_speed * tr.params.speed_factor,
        "gain": lambda tr: tr.subject.primary_gain * tr.params.gain_factor,
        "adapt": lambda tr: tr.subject.gain_adaptation,
        "noise_k": lambda tr: tr.subject.endpoint_noise_s,
        "noise_floor": lambda tr: tr.subject.endpoint_floor,
        "map_sd": lambda tr: tr.subject.mapping_sd,
        "map_tau": lambda tr: tr.subject.mapping_tau_s,
        "press": lambda tr: tr.subject.clutch_press_s,
        "key_press": lambda tr: tr.subject.key_press_s,
        # the two tremor components' sum scaled by amp / √2 (an RMS of amp about the axis)
        "tremor_scale": lambda tr: tr.subject.tremor_amp / math.sqrt(2.0),
        "start_rt": lambda tr: tr.params.start_rt_s,
        "change_frac": lambda tr: tr.params.change_fraction,
    }
    p = np.array([[trial_floats[n](tr) for n in TRIAL_FLOATS] for tr in trials]).reshape(B, -1)
    ints = {
        "delay": delay,
        "hist": [d + 2 for d in delay],
        "change_to": [tr.change_to for tr in trials],
        "available": [int(tr.assist_available) for tr in trials],
    }
    q = np.array([ints[n] for n in TRIAL_INTS], dtype=np.int64).T.reshape(B, -1)
    two_pi = 2.0 * math.pi
    tremor = np.zeros((B, 2, 2))
    drift = np.zeros((B, 3, 3, 3))
    for b, tr in enumerate(trials):
        tremor[b] = tr.params.tremor_freq_hz * two_pi, tr.params.tremor_phase
        drift[b] = tr.params.drift_amp_m, tr.params.drift_freq_hz * two_pi, tr.params.drift_phase
    settings = {
        "dt": 1.0 / st.rate_hz,
        "tolerance": st.tolerance_rad,
        "dwell": st.dwell_s,
        "max_duration": st.max_duration_s,
        "accept_fraction": st.accept_fraction,
        "stop_fraction": st.stop_fraction,
        "overshoot_margin": st.overshoot_margin_rad,
        "brake_s": st.brake_s,
        "return_speed_factor": st.return_speed_factor,
        "return_max_s": st.return_max_s,
        "max_amplitude": st.max_amplitude_rad,
        "change_deadline_fraction": st.change_deadline_fraction,
        "detour": st.detour_rad,
    }
    return OperatorConstants(
        p=np.ascontiguousarray(p, dtype=np.float64),
        q=np.ascontiguousarray(q),
        tremor=tremor,
        drift=drift,
        g=np.array([float(settings[n]) for n in SETTINGS]),
        every=max(1, round(st.rate_hz / st.perception_hz)),
        goals=np.ascontiguousarray(goals, dtype=np.float64),
        # the mental inverse of the axis map
        m_inv=np.ascontiguousarray(np.linalg.inv(np.asarray(st.master_to_wmra, dtype=float))),
        limits=st.comfort_fraction * half_ranges(),
    )


def _state(
    trials: Sequence[OperatorTrial], c: OperatorConstants, st: OperatorSettings
) -> OperatorState:
    """The operators' initial memory: at rest at the neutral pose, waiting for the start."""
    B = len(trials)
    H = int(c.q[:, TRIAL_INTS.index("hist")].max(initial=2))
    f = np.zeros((B, len(STATE_FLOATS)))
    f[:, STATE_FLOATS.index("sub_T")] = 1.0
    i = np.zeros((B, len(STATE_INTS)), dtype=np.int64)
    i[:, STATE_INTS.index("phase")] = WAIT
    i[:, STATE_INTS.index("shown")] = -1
    i[:, STATE_INTS.index("goal")] = [tr.target for tr in trials]
    i[:, STATE_INTS.index("changed")] = [tr.change_to < 0 for tr in trials]
    i[:, STATE_INTS.index("toggle")] = [
        tr.assist_available and st.key_initially_on for tr in trials
    ]
    m = np.zeros((B, len(STATE_MATRICES), 3, 3))
    for name in ("seg_R", "R_seen", "plan_R_seen", "cmd_R"):
        m[:, STATE_MATRICES.index(name)] = np.eye(3)
    v = np.zeros((B, len(STATE_VECTORS), 3))
    for b, tr in enumerate(trials):
        v[b, STATE_VECTORS.index("mapping")] = tr.params.mapping0
    return OperatorState(
        f=f,
        i=i,
        m=m,
        v=v,
        z=np.zeros((B, 7)),
        work=np.zeros((B, 4, 3, 3)),
        hist_R=np.zeros((B, H, 3, 3)),
        hist_I=np.full((B, H), -1, dtype=np.int64),
        # each trial's SplitMix64 seed: the first raw word of its own events stream
        rng=np.array([tr.events_rng.bit_generator.random_raw() for tr in trials], dtype=np.uint64),
        ev_t=np.zeros((B, 2)),
        ev_kind=np.zeros((B, 2), dtype=np.int64),
        ev_goal=np.zeros((B, 2), dtype=np.int64),
    )
