"""Small, independent inputs for the replay tests: configurations, an HMM, open-loop streams
and a tiny closed-loop operator (a proportional controller toward a goal orientation)."""

from __future__ import annotations

import numpy as np

from preshape.model import GaussianHMM, GraspConfigurations
from preshape.model.rotations import exp_map, rotation_vector
from preshape.replay.omni import MASTER_TO_WMRA
from preshape.replay.seeds import trial_rng
from preshape.replay.types import ClosedLoopTrial, MasterCommand, OpenLoopTrial, OperatorView
from preshape.replay.wmra import WMRA

RATE_HZ = 450.0


def _rows_matmul(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(..., 3, 3) @ (..., 3, 3) written out, so each row's rounding is batch-independent."""
    out = np.empty(np.broadcast_shapes(A.shape, B.shape))
    for i in range(3):
        for j in range(3):
            out[..., i, j] = (
                A[..., i, 0] * B[..., 0, j]
                + A[..., i, 1] * B[..., 1, j]
                + A[..., i, 2] * B[..., 2, j]
            )
    return out


def ready_gripper_R() -> np.ndarray:
    """Gripper orientation at the WMRA ready pose."""
    wmra = WMRA()
    return wmra.fk(wmra.ready_pose)[:3, :3]


def configurations() -> GraspConfigurations:
    """Two configurations, 'knob' and 'plate', about 0.75 rad from the ready pose (both
    reachable from it with the tool point held, within the joint limits)."""
    R0 = ready_gripper_R()
    R_knob = exp_map(np.array([0.657, -0.32, 0.169])) @ R0
    R_plate = exp_map(np.array([-0.1, 0.2, -0.75])) @ R0
    return GraspConfigurations.from_desired_frames(
        ["knob", "plate"], np.stack([R_knob, R_plate]), np.array([[0.5, -0.4, 0.5]] * 2)
    )


def hmm(conf: GraspConfigurations, var: float = 0.05) -> GaussianHMM:
    """The paper's π and A, Gaussians centred on each desired frame's observation."""
    z = conf.desired_rotations[:, :, 2]
    means = z @ conf.alignment_vectors.T
    covars = np.stack([np.eye(conf.n) * var] * conf.n)
    return GaussianHMM(
        np.full(conf.n, 1.0 / conf.n), [[0.9, 0.1], [0.1, 0.9]], means, covars, names=conf.names
    )


def open_loop_trial(
    trial_id: str,
    n_frames: int,
    axis: np.ndarray,
    *,
    speed: float = 0.3,
    clutch_every: int = 0,
    assist_available: bool = True,
    toggle: bool = True,
    toggle_every: int = 0,
    q0: np.ndarray | None = None,
) -> OpenLoopTrial:
    """A stylus turning at a constant rate about ``axis`` (master frame) while drifting.

    ``clutch_every`` > 0 presses the clutch in every fourth block of that many frames;
    ``toggle_every`` > 0 switches the assistance toggle off in every other block of that many
    frames (else it is ``toggle`` throughout); ``q0`` defaults to the ready pose.
    """
    t = np.arange(n_frames) / RATE_HZ
    a = np.asarray(axis, dtype=float)
    R = exp_map(np.outer(t * speed, a / np.linalg.norm(a)))
    p = np.outer(t, [0.01, -0.004, 0.006])
    clutch = np.zeros(n_frames, dtype=bool)
    if clutch_every:
        clutch[(np.arange(n_frames) // clutch_every) % 4 == 3] = True
    toggles = np.full(n_frames, toggle)
    if toggle_every:
        toggles = (np.arange(n_frames) // toggle_every) % 2 == 0
    return OpenLoopTrial(
        trial_id,
        WMRA().ready_pose.copy() if q0 is None else np.array(q0, dtype=np.float64),
        R,
        p,
        clutch,
        toggles,
        assist_available,
        seed=len(trial_id),
    )


class ProportionalOperator:
    """Turns the stylus so the gripper rotates toward each trial's goal orientation.

    Per row: desired gripper ω = gain × the exact rotation vector to the goal (clipped to
    ``max_speed``, plus a little seeded noise), mapped back into the master frame and
    integrated onto the stylus orientation. ``done`` once the error stays below ``tol_rad`` for
    ``hold`` frames. Rows never interact.
    """

    def __init__(
        self,
        trials: list[ClosedLoopTrial],
        goals: np.ndarray,
        targets: list[str],
        *,
        study_seed: int = 7,
        gain: float = 2.0,
        max_speed: float = 0.8,
        tol_rad: float = 0.03,
        hold: int = 20,
        toggle: bool = True,
    ) -> None:
        self.trials = trials
        self.goals = np.asarray(goals, dtype=float)
        self.targets = targets
        self.gain, self.max_speed, self.tol, self.hold = gain, max_speed, tol_rad, hold
        self.toggle = toggle
        self.rngs = [trial_rng(study_seed, tr.trial_index) for tr in trials]
        B = len(trials)
        self.R = np.stack([np.eye(3)] * B)
        self.p = np.tile([0.05, 0.0, 0.1], (B, 1))
        self.held = np.zeros(B, dtype=np.int64)
        self.done = np.zeros(B, dtype=bool)
        self._events: list[list[tuple[float, str, str]]] = [
            [(0.0, "start", targets[b])] for b in range(B)
        ]

    def _command(self) -> MasterCommand:
        B = len(self.trials)
        return MasterCommand(
            self.R.copy(),
            self.p.copy(),
            np.zeros(B, dtype=bool),
            np.full(B, self.toggle),
            self.done.copy(),
        )

    def reset(self, view: OperatorView) -> MasterCommand:
        return self._command()

    def __call__(self, view: OperatorView) -> MasterCommand:
        dt = 1.0 / RATE_HZ
        err = rotation_vector(view.gripper_R, self.goals)
        angle = np.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2 + err[:, 2] ** 2)
        omega = self.gain * err
        speed = self.gain * angle
        omega *= np.where(speed > self.max_speed, self.max_speed / np.maximum(speed, 1e-12), 1.0)[
            :, None
        ]
        noise = np.stack([rng.normal(0.0, 0.02, 3) for rng in self.rngs])
        omega = omega + noise
        M = MASTER_TO_WMRA
        omega_master = np.stack(
            [
                M[0, 0] * omega[:, 0] + M[1, 0] * omega[:, 1] + M[2, 0] * omega[:, 2],
                M[0, 1] * omega[:, 0] + M[1, 1] * omega[:, 1] + M[2, 1] * omega[:, 2],
                M[0, 2] * omega[:, 0] + M[1, 2] * omega[:, 1] + M[2, 2] * omega[:, 2],
            ],
            axis=1,
        )
        step = exp_map(omega_master * dt)
        self.R = np.where(view.active[:, None, None], _rows_matmul(step, self.R), self.R)
        close = view.active & (angle < self.tol)
        self.held = np.where(close, self.held + 1, 0)
        newly = view.active & ~self.done & (self.held >= self.hold)
        for b in np.flatnonzero(newly):
            self._events[b].append((float(view.t_s[b]), "complete", self.targets[b]))
        self.done |= newly
        return self._command()

    def events(self) -> list[list[tuple[float, str, str]]]:
        return [list(e) for e in self._events]


def closed_loop_trials(n: int, max_duration_s: float = 3.0) -> list[ClosedLoopTrial]:
    """n closed-loop trials from the ready pose (trial_index = position)."""
    q0 = WMRA().ready_pose
    return [
        ClosedLoopTrial(f"S01-test-{i:03d}", i, 1000 + i, q0.copy(), True, max_duration_s)
        for i in range(n)
    ]


def frames_equal_bitwise(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> list[str]:
    """Names of the frame arrays whose bytes differ (also catches −0.0 vs 0.0)."""
    missing = [k for k in a if k not in b]
    return missing + [
        k
        for k in a
        if k in b
        and (
            a[k].shape != b[k].shape or a[k].dtype != b[k].dtype or a[k].tobytes() != b[k].tobytes()
        )
    ]


def proportional_operator_factory(trials: list[ClosedLoopTrial]) -> ProportionalOperator:
    """Picklable operator factory for the executors: even trial_index → knob, odd → plate."""
    conf = configurations()
    targets = [("knob", "plate")[t.trial_index % 2] for t in trials]
    goals = np.stack([conf.desired_rotations[conf.index(name)] for name in targets])
    return ProportionalOperator(trials, goals, targets)
