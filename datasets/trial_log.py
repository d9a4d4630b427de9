"""Record one closed-loop trial into a log, as the lab's recorder would have (DESIGN §4).

Topics (docs/contracts.md "Log contract"): ``/omni/pose``, ``/omni/buttons``,
``/assist/enabled``, ``/wmra/joint_states``, ``/wmra/gripper_pose`` and ``/intention`` at every
control frame (``header.stamp`` = log time = t_start + frame / rate, rounded down to the
nanosecond); ``/scene/grasp_configurations`` once at the start; ``/trial/event`` at the start,
at a change of intention and at the end (``complete`` or ``abort``, one control period after
the last frame, so that the trial's duration is n_frames / rate as the engine counts it);
``/tf`` at ``tf_hz`` with the arm's links from ``WMRA.link_frames``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, TypedDict

import numpy as np

from preshape.model.rotations import matrix_to_quat

if TYPE_CHECKING:
    from preshape.datasets.recording import LogWriter
    from preshape.datasets.study import TrialSpec
    from preshape.model import GraspConfigurations
    from preshape.replay.types import TrialResult
    from preshape.replay.wmra import WMRA

__all__ = ["ARM_JOINTS", "TOPICS", "TrialTimes", "frame_times_ns", "record_trial", "tf_frames"]

TOPICS = {
    "master_pose": "/omni/pose",
    "buttons": "/omni/buttons",
    "assist": "/assist/enabled",
    "joints": "/wmra/joint_states",
    "gripper": "/wmra/gripper_pose",
    "intention": "/intention",
    "configurations": "/scene/grasp_configurations",
    "event": "/trial/event",
    "tf": "/tf",
}
ARM_JOINTS = tuple(f"wmra_joint{i}" for i in range(1, 8))
_LINKS = ("wmra_base", *(f"wmra_link{i}" for i in range(1, 7)), "wmra_tool")
_MM = 1000.0


@dataclass(frozen=True)
class TrialTimes:
    """Where a trial sits on its session's log clock.

    Attributes:
        t_start_ns: log time of the start event and of frame 0.
        rate_hz: control-frame rate.
    """

    t_start_ns: int
    rate_hz: float

    def at(self, t_s: float) -> int:
        """Log time of ``t_s`` seconds after the start (rounded down to the nanosecond)."""
        return self.t_start_ns + int(np.floor(t_s * 1e9 + 1e-3))


def frame_times_ns(times: TrialTimes, n_frames: int) -> np.ndarray:
    """Log times of frames 0..n−1: t_start + ⌊frame · 10⁹ / rate⌋."""
    k = np.arange(n_frames, dtype=np.float64)
    return times.t_start_ns + np.floor(k * 1e9 / times.rate_hz + 1e-3).astype(np.int64)


def tf_frames(n_frames: int, rate_hz: float, tf_hz: float) -> np.ndarray:
    """The control frames that carry a ``/tf`` message (the first frame at or after j / tf_hz)."""
    if tf_hz <= 0.0 or n_frames == 0:
        return np.zeros(0, dtype=np.int64)
    j = np.arange(int(np.floor((n_frames - 1) * tf_hz / rate_hz + 1e-9)) + 2, dtype=np.float64)
    k = np.ceil(j * rate_hz / tf_hz - 1e-9).astype(np.int64)
    return np.unique(k[k < n_frames])


def _link_transforms(wmra: WMRA, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Parent→child transforms of the arm's chain: positions (T, 7, 3) m, quaternions (T, 7, 4)."""
    F = wmra.link_frames(q)  # (T, 8, 4, 4), mm
    R_parent = F[:, :-1, :3, :3]
    R_child = F[:, 1:, :3, :3]
    dp = F[:, 1:, :3, 3] - F[:, :-1, :3, 3]
    R_rel = np.swapaxes(R_parent, -1, -2) @ R_child
    p_rel = np.einsum("tlji,tlj->tli", R_parent, dp) / _MM
    return p_rel, matrix_to_quat(R_rel)


class _TrialFields(TypedDict):
    """The trial fields each ``/trial/event`` repeats (``LogWriter.write_trial_event``)."""

    trial_id: str
    study: str
    subject: str
    phase: str
    mode: str
    change_to: str
    start_kind: str
    trial_index: int
    seed: int


def _detail(**fields: object) -> str:
    return json.dumps(fields, sort_keys=True, separators=(",", ":"))


def record_trial(
    writer: LogWriter,
    spec: TrialSpec,
    result: TrialResult,
    times: TrialTimes,
    *,
    study_name: str,
    seed: int,
    object_name: str,
    configurations: GraspConfigurations,
    wmra: WMRA,
    tf_hz: float,
    start_error_deg: float,
    start_error_other_deg: float | None = None,
    onset_s: float | None = None,
) -> None:
    """Write one trial's messages (module docstring) and flush them.

    Args:
        writer: an open log writer (its earlier content ends before ``times.t_start_ns``).
        spec: the protocol's description of the trial.
        result: the engine's closed-loop result (``status`` ok or failed).
        times: the trial's place on the log clock.
        study_name: the study's name.
        seed: the study seed.
        object_name: the object the configurations belong to.
        configurations: the HMM's states, as the online system knew them.
        wmra: the arm (for ``/tf``).
        tf_hz: ``/tf`` rate.
        start_error_deg: orientation error of the start pose to the first goal.
        start_error_other_deg: its error to the nearest other configuration.
        onset_s: time of the operator's first action (``movement_onset``), or None.

    The start event's ``detail`` is a JSON object of the trial's design fields:
    ``start_error_deg``, and when known ``start_error_other_deg``, ``pair_id`` and ``onset_s``
    (ingest reads them into the trials table, ``preshape.tables.design_fields``). The
    operator's ``movement_onset`` is carried there, not as an event of its own.
    """
    base: _TrialFields = {
        "trial_id": spec.trial_id,
        "study": study_name,
        "subject": spec.subject,
        "phase": spec.phase,
        "mode": spec.mode,
        "change_to": spec.change_to or "",
        "start_kind": spec.start_kind,
        "trial_index": spec.trial_index,
        "seed": seed,
    }
    t0 = times.t_start_ns
    design: dict[str, object] = {"start_error_deg": round(float(start_error_deg), 6)}
    if start_error_other_deg is not None:
        design["start_error_other_deg"] = round(float(start_error_other_deg), 6)
    if spec.pair_id:
        design["pair_id"] = spec.pair_id
    if onset_s is not None:
        design["onset_s"] = float(onset_s)
    writer.write_trial_event(
        TOPICS["event"],
        t0,
        event="start",
        target=spec.target,
        detail=_detail(**design),
        **base,
    )
    writer.write_grasp_configurations(
        TOPICS["configurations"], t0, object_name, configurations, "wmra_base"
    )
    n = int(result.n_frames)
    if result.status == "ok" and n > 0:
        f = result.frames
        t = frame_times_ns(times, n)
        master_p = np.stack([f[f"master_p{c}"] for c in "xyz"], axis=1)
        master_q = np.stack([f[f"master_q{c}"] for c in "xyzw"], axis=1)
        writer.write_pose_stamped(TOPICS["master_pose"], t, "omni_base", master_p, master_q)
        buttons = np.zeros((n, 2), dtype=np.int32)
        buttons[:, 0] = f["clutch"]
        writer.write_joy(TOPICS["buttons"], t, buttons)
        writer.write_bool(TOPICS["assist"], t, f["assist_enabled"])
        q = np.stack([f[f"q_{j}"] for j in range(7)], axis=1)
        writer.write_joint_states(TOPICS["joints"], t, ARM_JOINTS, q)
        gp = np.stack([f[f"gripper_p{c}"] for c in "xyz"], axis=1)
        gq = np.stack([f[f"gripper_q{c}"] for c in "xyzw"], axis=1)
        writer.write_pose_stamped(TOPICS["gripper"], t, "wmra_base", gp, gq)
        writer.write_intention(
            TOPICS["intention"],
            t,
            f["online_state"],
            f["intention"],
            f["assist_active"],
            f["online_log_scores"],
        )
        k = tf_frames(n, times.rate_hz, tf_hz)
        if k.size:
            p_rel, q_rel = _link_transforms(wmra, q[k])
            writer.write_tf(TOPICS["tf"], t[k], _LINKS[:-1], _LINKS[1:], p_rel, q_rel)
    logged = [e for e in result.events if e[1] != "movement_onset"]  # in the start's detail
    for t_s, kind, target in logged:
        writer.write_trial_event(
            TOPICS["event"], times.at(t_s), event=kind, target=target, detail="", **base
        )
    end = times.at(n / times.rate_hz)
    final = logged[-1][2] if logged else spec.target
    if result.status != "ok":
        kind, detail = "abort", _detail(reason="failed", error=str(result.error))
    elif result.completed:
        kind, detail = "complete", _detail(duration_s=result.duration_s)
    else:
        kind, detail = "abort", _detail(reason="time-out", duration_s=result.duration_s)
    writer.write_trial_event(TOPICS["event"], end, event=kind, target=final, detail=detail, **base)
    writer.flush()
