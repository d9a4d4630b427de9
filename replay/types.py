"""The value types the replay engine reads and writes (docs/contracts.md §replay).

Open-loop trials carry their whole master stream; closed-loop trials get it frame by frame
from an operator (the :class:`BatchOperator` protocol, implemented in ``datasets``) that sees
only what a user would see of the replayed arm (:class:`OperatorView`). Every trial ends as a
:class:`TrialResult` with all per-frame quantities of the engine.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from preshape.replay.errors import ReplayError

__all__ = [
    "DECODERS",
    "REPLAY_MODES",
    "RULES",
    "SCALING_MODES",
    "BatchOperator",
    "ClosedLoopTrial",
    "EngineConfig",
    "LoggedTrial",
    "MasterCommand",
    "OpenLoopTrial",
    "OperatorView",
    "TrialResult",
    "config_problem",
]

REPLAY_MODES = ("fidelity", "counterfactual", "closed-loop")
SCALING_MODES = ("paper", "toward")
DECODERS = ("viterbi", "filter")
RULES = ("majority", "mean")
WMRA_TABLES = ("2014", "2010")
WMRA_RATE_CLAMPS = ("scale", "per_joint")

#: the largest scaling factor s_up or s_down accepted (eq. 12; the paper's are 3 and 0.2)
MAX_SCALE = 100.0

ReplayMode = Literal["fidelity", "counterfactual", "closed-loop"]
Array = NDArray[np.float64]


#: the largest control rate, intention window, WMRA joint rate and time-out accepted
MAX_RATE_HZ = 10_000.0
MAX_WINDOW = 1_000_000
MAX_QDOT = 100.0
MAX_DURATION_S = 3600.0


def _is_real(v: Any) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)


def _number_in(v: Any, high: float, expected: str) -> str:
    """``""`` if ``v`` is a finite number in (0, high], else ``expected ..., got v``."""
    if _is_real(v) and math.isfinite(v) and 0.0 < v <= high:
        return ""
    return f"expected {expected}, got {v}"


def _rate_problem(v: Any) -> str:
    if not (_is_real(v) and math.isfinite(v) and v > 0.0):
        return f"expected a positive rate, got {v}"
    return "" if v <= MAX_RATE_HZ else f"expected at most {MAX_RATE_HZ:g} Hz, got {v}"


def _window_problem(v: Any) -> str:
    if not (_is_real(v) and math.isfinite(v) and int(v) == v and v >= 1):
        return f"expected an integer ≥ 1, got {v}"
    return "" if v <= MAX_WINDOW else f"expected an integer in [1, {MAX_WINDOW}], got {v}"


def _qdot_problem(v: Any) -> str:
    if not (_is_real(v) and math.isfinite(v) and v > 0.0):
        return f"expected a positive rate, got {v}"
    return "" if v <= MAX_QDOT else f"expected a rate in (0, {MAX_QDOT:g}] rad/s, got {v}"


def _one_of(choices: tuple[str, ...]) -> Callable[[Any], str]:
    return lambda v: "" if v in choices else f"expected one of {choices}, got {v!r}"


#: every EngineConfig field's own range: ``field -> problem(value)`` ("" when valid)
_FIELD_PROBLEMS: dict[str, Callable[[Any], str]] = {
    "rate_hz": _rate_problem,
    "window": _window_problem,
    "rule": _one_of(RULES),
    "decoder": _one_of(DECODERS),
    "filter_threshold": lambda v: _number_in(v, 1.0, "a probability in (0, 1]"),
    "s_up": lambda v: _number_in(v, MAX_SCALE, f"a factor in (0, {MAX_SCALE:g}]"),
    "s_down": lambda v: _number_in(v, MAX_SCALE, f"a factor in (0, {MAX_SCALE:g}]"),
    "scaling_mode": _one_of(SCALING_MODES),
    "wmra_table": _one_of(WMRA_TABLES),
    "max_duration_s": lambda v: _number_in(
        v, MAX_DURATION_S, f"a duration in (0, {MAX_DURATION_S:g}] s"
    ),
    "wmra_rate_clamp": _one_of(WMRA_RATE_CLAMPS),
    "wmra_qdot_max": _qdot_problem,
}


def config_problem(name: str, value: Any) -> str:
    """What is wrong with ``value`` as the :class:`EngineConfig` field ``name`` on its own.

    The one statement of every engine parameter's range: :class:`EngineConfig` checks each
    field with it, and the sweep and sensitivity files check their values with it when they
    are read, so a file cannot plan a run that replay would refuse. (The one rule between
    fields, ``s_down <= s_up``, is checked by :class:`EngineConfig` itself.)

    Returns:
        ``""`` when valid, else ``"expected ..., got ..."``.

    Raises:
        ReplayError: ``name`` is not a field of :class:`EngineConfig`.
    """
    check = _FIELD_PROBLEMS.get(name)
    if check is None:
        raise ReplayError(f"EngineConfig: unknown field {name!r}; known: {sorted(_FIELD_PROBLEMS)}")
    return check(value)


@dataclass(frozen=True)
class EngineConfig:
    """Parameters of one replay: control rate, intention window and scaling.

    Attributes:
        rate_hz: control-frame rate (the paper's Viterbi ran at about 450 Hz).
        window: number W of online states the windowed intention looks at (paper: 100).
        rule: windowed-intention rule passed to ``GaussianHMM.online``.
        decoder: ``"viterbi"`` (the paper) or ``"filter"`` (forward posterior).
        filter_threshold: posterior threshold of the ``"filter"`` decoder.
        s_up: factor along ω_d (eq. 12; paper: 3).
        s_down: factor across ω_d (eq. 12; paper: 0.2).
        scaling_mode: ``"paper"`` (eq. 12 as written) or ``"toward"``.
        wmra_table: DH table of the WMRA (``"2014"`` or ``"2010"``).
        wmra_rate_clamp: how the WMRA limits |q̇_i| ≤ qdot_max: ``"scale"`` (the whole q̇,
            keeping the tool's direction of motion) or ``"per_joint"`` (each joint saturated
            alone, as the USF code does); see :class:`replay.wmra.WMRA`.
        wmra_qdot_max: the WMRA's joint-rate limit (rad/s; the USF code's 0.9, DESIGN §3.3);
            a sensitivity analysis may vary it.
        max_duration_s: closed-loop time-out (a trial still running then is not completed).
    """

    rate_hz: float = 450.0
    window: int = 100
    rule: str = "majority"
    decoder: str = "viterbi"
    filter_threshold: float = 0.9
    s_up: float = 3.0
    s_down: float = 0.2
    scaling_mode: str = "paper"
    wmra_table: str = "2014"
    max_duration_s: float = 60.0
    wmra_rate_clamp: str = "scale"
    wmra_qdot_max: float = 0.9

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            problem = config_problem(f.name, getattr(self, f.name))
            if problem:
                raise ReplayError(f"EngineConfig.{f.name}: {problem}")
        if self.s_down > self.s_up:
            # eq. 12 scales up along the intended direction and down across it
            raise ReplayError(
                f"EngineConfig: s_down {self.s_down} is above s_up {self.s_up} "
                "(eq. 12 needs s_down <= s_up)"
            )

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return 1.0 / self.rate_hz

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (the effective config written next to every run)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EngineConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`ReplayError`."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ReplayError(f"EngineConfig: unknown field(s) {unknown}; known: {sorted(known)}")
        return cls(**d)


@dataclass(frozen=True, eq=False)
class LoggedTrial:
    """What the log recorded of the online system, for fidelity comparison.

    Any field may be None when the log lacks it (a master-only log has no arm).

    Attributes:
        q: (T, 7) logged joint angles (rad).
        gripper_quat: (T, 4) logged gripper orientations (x, y, z, w; robot base frame).
        state: (T,) logged online Viterbi state (−1 before recognition or when absent).
        intention: (T,) logged windowed intention (−1 undecided or absent).
        assist_active: (T,) whether the logged system applied the scaling.
    """

    q: Array | None = None
    gripper_quat: Array | None = None
    state: NDArray[np.int64] | None = None
    intention: NDArray[np.int64] | None = None
    assist_active: NDArray[np.bool_] | None = None


@dataclass(frozen=True, eq=False)
class OpenLoopTrial:
    """A trial whose master stream is fixed in advance (fidelity and counterfactual replay).

    Attributes:
        trial_id: the trial's id (``subject-phase-index``).
        q0: (7,) initial joint angles (rad), used as given.
        master_R: (T, 3, 3) stylus orientations in the master base frame, one per control frame.
        master_p_m: (T, 3) stylus positions (m) in the master base frame.
        clutch: (T,) True while the clutch button is pressed (arm decoupled).
        assist_enabled: (T,) the user's assistance toggle.
        assist_available: whether the trial ran in assisted mode.
        seed: the trial's seed when it has one (recorded, not used by the engine).
        logged: the log's own arm and intention, for fidelity divergence.
        master_quat: (T, 4) the stylus quaternions as logged (x, y, z, w), if any; recorded
            as the replay's master pose instead of re-deriving them from ``master_R``.
    """

    trial_id: str
    q0: Array
    master_R: Array  # noqa: N815 (the contract's name, R as in the paper)
    master_p_m: Array
    clutch: NDArray[np.bool_]
    assist_enabled: NDArray[np.bool_]
    assist_available: bool
    seed: int | None = None
    logged: LoggedTrial | None = None
    master_quat: Array | None = None

    @property
    def n_frames(self) -> int:
        """Number of control frames T."""
        return int(np.shape(self.master_R)[0])

    def validated(self) -> OpenLoopTrial:
        """A copy with float64/bool arrays of checked shapes.

        Raises:
            ReplayError: a field of the wrong shape or with non-finite values (names the trial
                and the field).
        """
        q0 = np.array(self.q0, dtype=np.float64)
        R = np.array(self.master_R, dtype=np.float64)
        p = np.array(self.master_p_m, dtype=np.float64)
        T = R.shape[0] if R.ndim == 3 else -1
        clutch = np.array(self.clutch, dtype=bool)
        toggle = np.array(self.assist_enabled, dtype=bool)
        expect = {
            "q0": (q0, (7,)),
            "master_R": (R, (T, 3, 3)),
            "master_p_m": (p, (T, 3)),
            "clutch": (clutch, (T,)),
            "assist_enabled": (toggle, (T,)),
        }
        quat = None if self.master_quat is None else np.array(self.master_quat, dtype=np.float64)
        if quat is not None:
            expect["master_quat"] = (quat, (T, 4))
        for name, (arr, shape) in expect.items():
            if arr.shape != shape or T < 1:
                raise ReplayError(
                    f"trial {self.trial_id!r}: {name} has shape {arr.shape}, expected {shape} "
                    "with T ≥ 1 frames"
                )
        for name, arr in (("q0", q0), ("master_R", R), ("master_p_m", p)):
            if not np.isfinite(arr).all():
                bad = int(np.argwhere(~np.isfinite(arr.reshape(arr.shape[0], -1)))[0, 0])
                where = "" if name == "q0" else f" (first at frame {bad})"
                raise ReplayError(f"trial {self.trial_id!r}: {name} has non-finite values{where}")
        return dataclasses.replace(
            self,
            q0=q0,
            master_R=R,
            master_p_m=p,
            clutch=clutch,
            assist_enabled=toggle,
            master_quat=quat,
        )


@dataclass(frozen=True, eq=False)
class ClosedLoopTrial:
    """A trial whose master input comes from an operator reacting to the replayed arm.

    Attributes:
        trial_id: the trial's id.
        trial_index: position in the study protocol (the seed's spawn key).
        seed: the trial's seed (the operator draws its randomness from it).
        q0: (7,) initial joint angles (rad), used as given.
        assist_available: whether the trial runs in assisted mode.
        max_duration_s: time-out; None uses ``EngineConfig.max_duration_s``.
    """

    trial_id: str
    trial_index: int
    seed: int
    q0: Array
    assist_available: bool
    max_duration_s: float | None = None


@dataclass(frozen=True, eq=False)
class OperatorView:
    """What the operator sees of B trials at one frame (nothing of the engine's parameters).

    Attributes:
        t_s: (B,) time since each trial's start (s).
        gripper_R: (B, 3, 3) current gripper orientation (robot base frame).
        gripper_p_m: (B, 3) current gripper position (m).
        intention: (B,) the displayed windowed intention (−1 undecided).
        assist_active: (B,) whether the scaling was applied on the previous frame.
        active: (B,) whether the trial is still running.
    """

    t_s: Array
    gripper_R: Array  # noqa: N815
    gripper_p_m: Array
    intention: NDArray[np.int64]
    assist_active: NDArray[np.bool_]
    active: NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class MasterCommand:
    """The operator's master input for B trials at one frame.

    Attributes:
        stylus_R: (B, 3, 3) absolute stylus orientation in the master base frame.
        stylus_p_m: (B, 3) absolute stylus position (m) in the master base frame.
        clutch: (B,) True while the clutch is pressed (arm decoupled).
        assist_toggle: (B,) the user's assistance key state.
        done: (B,) the trial is complete (goal reached and held).
    """

    stylus_R: Array  # noqa: N815
    stylus_p_m: Array
    clutch: NDArray[np.bool_]
    assist_toggle: NDArray[np.bool_]
    done: NDArray[np.bool_]


@runtime_checkable
class BatchOperator(Protocol):
    """A closed-loop user model driving B trials in lockstep (provided by ``datasets``)."""

    def reset(self, view: OperatorView) -> MasterCommand:
        """The frame-0 command (stylus pose at the trial start)."""
        ...

    def __call__(self, view: OperatorView) -> MasterCommand:
        """The command for the current frame, given what the user sees."""
        ...

    def events(self) -> list[list[tuple[float, str, str]]]:
        """Per trial, the protocol events ``(t_s, event, target)`` the operator went through."""
        ...


@dataclass(eq=False)
class TrialResult:
    """One replayed trial.

    Attributes:
        trial_id: the trial's id.
        status: ``"ok"`` or ``"failed"``.
        error: the failure's message (None when ok).
        replay_mode: ``"fidelity"``, ``"counterfactual"`` or ``"closed-loop"``.
        completed: closed loop: the operator declared the trial done before the time-out;
            None in open loop.
        duration_s: n_frames × control period.
        n_frames: number of control frames replayed.
        frames: per-frame arrays keyed by the columns of ``replay_frames_schema(N)`` (minus
            ``trial_id``) plus ``master_px..master_qw``, ``online_log_scores`` (T, N) and
            ``weights`` (T, 7), the weighted-least-norm weights of each step.
        events: closed loop: the operator's protocol events ``(t_s, event, target)``.
        divergence: fidelity / counterfactual with a log: ``max_q_divergence_rad``,
            ``max_gripper_divergence_rad``, ``intention_agreement`` (NaN when not comparable).
        seed: the trial's seed, when it has one.
        outputs: what a ``finish`` hook of the executors did with the trial where it ran
            (``replay.executors.iter_trials``), e.g. the log file it wrote and its message
            counts; empty otherwise.
    """

    trial_id: str
    status: str
    error: str | None
    replay_mode: str
    completed: bool | None
    duration_s: float
    n_frames: int
    frames: dict[str, np.ndarray] = field(default_factory=dict)
    events: list[tuple[float, str, str]] = field(default_factory=list)
    divergence: dict[str, float] = field(default_factory=dict)
    seed: int | None = None
    outputs: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def failed(
        cls, trial_id: str, replay_mode: str, error: str, seed: int | None = None
    ) -> TrialResult:
        """A failed trial: no frames, the error text kept."""
        return cls(trial_id, "failed", error, replay_mode, None, 0.0, 0, seed=seed)
