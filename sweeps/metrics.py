"""Per-trial metrics of a sweep, from the engine's per-frame record of one trial.

Each takes the arrays of one :class:`replay.TrialResult` (``frames``) and the configuration
asked for at every frame (the target, which changes once in a change-of-intention trial):

- frames to detection: first frame whose windowed intention is the configuration asked for
  (DESIGN §7, first hit); ``None`` when never (right-censored, kept, not dropped);
- false switches: changes of the windowed intention to a decided configuration other than the
  one asked for at that frame;
- wrong-assistance time: seconds with the scaling applied while the intention (the
  configuration the scaling pulls toward) is not the one asked for;
- toggles: changes of the user's assistance key;
- overshoot: the largest rise of the orientation error to the asked-for desired frame above its
  running minimum, per target segment (0 for a monotone approach; > 0 when the gripper is
  carried past the goal, as the paper's users reported with s_up = 3).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from preshape.model.rotations import matrix_to_quat

__all__ = [
    "closed_loop_metrics",
    "false_switches",
    "frames_to_detection",
    "orientation_error_rad",
    "overshoot_rad",
    "target_per_frame",
    "toggles",
    "wrong_assist_s",
]


def target_per_frame(
    n_frames: int,
    rate_hz: float,
    initial: int,
    changes: Sequence[tuple[float, int]],
) -> NDArray[np.int64]:
    """Index of the configuration asked for at each frame.

    Args:
        n_frames: frames of the trial.
        rate_hz: control rate (frame f is at f / rate_hz s).
        initial: the configuration asked for at the start.
        changes: ``(t_s, configuration)`` of each change of the request, in time order.
    """
    target = np.full(n_frames, initial, dtype=np.int64)
    t_s = np.arange(n_frames, dtype=np.float64) / rate_hz
    for t_change, config in changes:
        target[t_s >= t_change] = config
    return target


def frames_to_detection(intention: NDArray[np.int64], target: NDArray[np.int64]) -> int | None:
    """First frame whose windowed intention equals the configuration asked for, or ``None``."""
    hit = np.flatnonzero(np.asarray(intention) == np.asarray(target))
    return int(hit[0]) if hit.size else None


def false_switches(intention: NDArray[np.int64], target: NDArray[np.int64]) -> int:
    """Changes of the windowed intention to a decided, wrong configuration."""
    intention = np.asarray(intention)
    if intention.size < 2:
        return 0
    changed = intention[1:] != intention[:-1]
    wrong = (intention[1:] >= 0) & (intention[1:] != np.asarray(target)[1:])
    return int(np.count_nonzero(changed & wrong))


def wrong_assist_s(
    assist_active: NDArray[np.bool_],
    intention: NDArray[np.int64],
    target: NDArray[np.int64],
    rate_hz: float,
) -> float:
    """Seconds with the scaling applied toward a configuration other than the one asked for."""
    wrong = np.asarray(assist_active, dtype=bool) & (np.asarray(intention) != np.asarray(target))
    return float(np.count_nonzero(wrong)) / rate_hz


def toggles(assist_enabled: NDArray[np.bool_]) -> int:
    """Number of changes of the user's assistance key."""
    a = np.asarray(assist_enabled, dtype=bool)
    return int(np.count_nonzero(a[1:] != a[:-1])) if a.size > 1 else 0


def orientation_error_rad(
    gripper_quat: NDArray[np.float64],
    desired_rotations: NDArray[np.float64],
    target: NDArray[np.int64],
) -> NDArray[np.float64]:
    """Rotation angle from the gripper frame to the asked-for desired frame, per frame.

    Args:
        gripper_quat: (T, 4) gripper orientations (x, y, z, w).
        desired_rotations: (N, 3, 3) desired frames of the configurations.
        target: (T,) configuration asked for.
    """
    qd = matrix_to_quat(np.asarray(desired_rotations, dtype=np.float64))[np.asarray(target)]
    q = np.asarray(gripper_quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    qd = qd / np.linalg.norm(qd, axis=1, keepdims=True)
    dot = np.abs(np.einsum("ij,ij->i", q, qd))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def overshoot_rad(error: NDArray[np.float64], target: NDArray[np.int64]) -> float:
    """Largest rise of the orientation error above its running minimum, within a target segment.

    The running minimum restarts where the asked-for configuration changes, so turning toward a
    new request is not counted as overshoot.
    """
    error = np.asarray(error, dtype=np.float64)
    target = np.asarray(target)
    if error.size == 0:
        return 0.0
    starts = np.flatnonzero(np.r_[True, target[1:] != target[:-1]])
    ends = np.r_[starts[1:], error.size]
    worst = 0.0
    for a, b in zip(starts, ends, strict=True):
        seg = error[a:b]
        worst = max(worst, float(np.max(seg - np.minimum.accumulate(seg))))
    return worst


def closed_loop_metrics(
    frames: Mapping[str, np.ndarray],
    target: NDArray[np.int64],
    desired_rotations: NDArray[np.float64],
    rate_hz: float,
) -> dict[str, float | int | bool | None]:
    """The metrics of one assisted closed-loop trial (see the module docstring)."""
    intention = frames["intention"]
    quat = np.stack([frames[f"gripper_q{c}"] for c in "xyzw"], axis=1)
    ftd = frames_to_detection(intention, target)
    return {
        "frames_to_detection": ftd,
        "detected": ftd is not None,
        "false_switches": false_switches(intention, target),
        "wrong_assist_s": wrong_assist_s(frames["assist_active"], intention, target, rate_hz),
        "toggles": toggles(frames["assist_enabled"]),
        "overshoot_rad": overshoot_rad(
            orientation_error_rad(quat, desired_rotations, target), target
        ),
    }
