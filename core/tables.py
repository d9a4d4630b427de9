"""The tidy tables every stage agrees on (DESIGN.md §5), as pyarrow schemas.

``ingest`` writes them, ``model`` trains from them, ``replay`` and ``analysis`` read them. One row
per observation; units in the column names where they matter; SI units (m, rad, s) throughout
(the kinematics convert to mm internally, once, at their boundary).

Frame columns that depend on the number N of grasp configurations (``obs_0..obs_{N-1}``) are
built by :func:`frames_schema`.
"""

from __future__ import annotations

import json
import math

import pyarrow as pa

__all__ = [
    "CONFIGURATIONS",
    "EVENTS",
    "EVENT_KINDS",
    "INGEST_REPORT",
    "MODES",
    "PHASES",
    "REPLAY_TRIALS",
    "START_KINDS",
    "TRIALS",
    "TRIAL_DESIGN_FIELDS",
    "design_fields",
    "frames_schema",
    "obs_columns",
    "replay_frames_schema",
]

# The vocabularies of the trials and events columns (DESIGN.md §5). Ingest tables a value outside
# them but flags it (unknown_phase:<value>, ..., unknown_event_kind:<kind>; issue 29 class 11).
PHASES = ("train", "test", "compare")
MODES = ("unassisted", "assisted")
START_KINDS = ("near", "far", "random")
EVENT_KINDS = ("start", "intention_change", "complete", "abort")

TRIALS = pa.schema(
    [
        ("trial_id", pa.string()),  # unique within a study, e.g. "S01-compare-017"
        ("study", pa.string()),
        ("subject", pa.string()),
        ("trial_index", pa.int64()),  # position in the study protocol (seed spawn key)
        ("phase", pa.string()),  # PHASES
        ("mode", pa.string()),  # MODES
        ("target", pa.string()),  # configuration name the trial starts toward
        ("change_to", pa.string()),  # nullable: configuration asked for midway
        ("change_time_s", pa.float64()),  # nullable: time of the change since trial start
        ("task", pa.string()),  # e.g. knob, plate, plate_to_knob, knob_to_plate
        ("start_kind", pa.string()),  # START_KINDS
        ("t_start_ns", pa.int64()),  # log time of the start event (container clock)
        ("t_end_ns", pa.int64()),
        ("duration_s", pa.float64()),  # start event to complete/abort event
        ("completed", pa.bool_()),  # False for abort/time-out
        ("n_frames", pa.int64()),
        ("rate_hz", pa.float64()),  # control-frame rate the frames table uses
        ("source", pa.string()),  # log path relative to the ingest root
        ("source_format", pa.string()),  # mcap | ros1 | ros2-sqlite3 | ros2-mcap[+zstd]
        ("seed", pa.int64()),  # nullable: synthetic study seed
        ("has_arm", pa.bool_()),  # False for master-only logs
        ("quality_flags", pa.string()),  # comma-separated flags, "" when clean
        # the synthetic design (null for recordings of people, and for older logs):
        ("pair_id", pa.string()),  # comparison pair (same start pose and operator streams)
        ("start_error_deg", pa.float64()),  # start orientation error to the first target
        ("start_error_other_deg", pa.float64()),  # ... to the nearest other configuration
        ("onset_s", pa.float64()),  # the operator's first action, since the trial's start
    ]
)

#: Trials columns read from the start event's ``detail`` JSON (:func:`design_fields`).
TRIAL_DESIGN_FIELDS = ("pair_id", "start_error_deg", "start_error_other_deg", "onset_s")


def design_fields(detail: str) -> dict[str, str | float | None]:
    """The design fields a start event's ``detail`` carries (synthetic logs), else None each.

    ``detail`` is a JSON object written by ``datasets.trial_log``; anything else (empty, free
    text of another recorder, wrong types) gives None for the fields it does not hold, so logs
    without them ingest as before.
    """
    out: dict[str, str | float | None] = dict.fromkeys(TRIAL_DESIGN_FIELDS)
    try:
        doc = json.loads(detail) if detail else None
    except ValueError:
        return out
    if not isinstance(doc, dict):
        return out
    pair = doc.get("pair_id")
    out["pair_id"] = pair if isinstance(pair, str) and pair else None
    for key in TRIAL_DESIGN_FIELDS[1:]:
        v = doc.get(key)
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
            out[key] = float(v)
    return out


EVENTS = pa.schema(
    [
        ("trial_id", pa.string()),
        ("t_ns", pa.int64()),  # log time
        ("t_s", pa.float64()),  # since trial start
        ("event", pa.string()),  # EVENT_KINDS
        ("target", pa.string()),
        ("detail", pa.string()),
    ]
)

CONFIGURATIONS = pa.schema(
    [
        ("trial_id", pa.string()),  # configurations are per trial (scenes may differ)
        ("index", pa.int64()),  # state index in the HMM
        ("name", pa.string()),
        ("cx", pa.float64()),
        ("cy", pa.float64()),
        ("cz", pa.float64()),  # alignment vector C
        ("px", pa.float64()),
        ("py", pa.float64()),
        ("pz", pa.float64()),  # desired frame, m
        ("qx", pa.float64()),
        ("qy", pa.float64()),
        ("qz", pa.float64()),
        ("qw", pa.float64()),
    ]
)

INGEST_REPORT = pa.schema(
    [
        ("file", pa.string()),  # relative to the ingest root
        ("format", pa.string()),
        ("status", pa.string()),  # ok | partial | failed | skipped
        ("error", pa.string()),  # nullable
        ("topic", pa.string()),  # nullable: one row per topic, plus one per file
        ("declared", pa.int64()),  # nullable: count the container declares
        ("read", pa.int64()),  # nullable: count actually read
        ("flags", pa.string()),  # comma-separated quality flags
        ("sha256", pa.string()),
    ]
)

_POSE = ["px", "py", "pz", "qx", "qy", "qz", "qw"]


def obs_columns(n_configurations: int) -> list[str]:
    """Observation column names ``obs_0..obs_{N-1}`` (eq. 1)."""
    return [f"obs_{j}" for j in range(n_configurations)]


def frames_schema(n_configurations: int) -> pa.Schema:
    """Schema of ``frames.parquet`` for N grasp configurations.

    Master pose is the stylus pose in the master's base frame (m, quaternion x, y, z, w); gripper
    pose is the tool frame in the robot base frame. ``master_joint_0..5`` are the six device
    joints (waist, shoulder, elbow, yaw, pitch, roll; rad) when the log has them; a log with
    joints but no stylus orientation leaves ``master_q*`` null and replay derives it through the
    device's URDF chain (``replay.Omni``). Arm and gripper columns are null for master-only
    logs. ``logged_state`` / ``logged_intention`` are what the online system of the
    log reported (-1 when absent or undecided).
    """
    fields: list[tuple[str, pa.DataType]] = [
        ("trial_id", pa.string()),
        ("frame", pa.int64()),
        ("t_s", pa.float64()),
    ]
    fields += [(f"master_{c}", pa.float64()) for c in _POSE]
    fields += [(f"master_joint_{i}", pa.float64()) for i in range(6)]
    fields += [("clutch", pa.bool_()), ("assist_enabled", pa.bool_())]
    fields += [(f"q_{i}", pa.float64()) for i in range(7)]
    fields += [(f"gripper_{c}", pa.float64()) for c in _POSE]
    fields += [(name, pa.float64()) for name in obs_columns(n_configurations)]
    fields += [
        ("logged_state", pa.int64()),
        ("logged_intention", pa.int64()),
        ("logged_assist_active", pa.bool_()),
    ]
    return pa.schema(fields)


REPLAY_TRIALS = pa.schema(
    [
        ("trial_id", pa.string()),
        ("replay_mode", pa.string()),  # fidelity | counterfactual | closed-loop
        ("status", pa.string()),  # ok | failed
        ("error", pa.string()),  # nullable
        ("n_frames", pa.int64()),
        ("duration_s", pa.float64()),
        ("completed", pa.bool_()),  # nullable in open loop
        ("max_q_divergence_rad", pa.float64()),  # fidelity: largest |q_replay - q_log|
        ("max_gripper_divergence_rad", pa.float64()),  # fidelity: largest orientation gap
        ("intention_agreement", pa.float64()),  # fidelity: fraction of frames equal to log
        ("seed", pa.int64()),
    ]
)


def replay_frames_schema(n_configurations: int) -> pa.Schema:
    """Schema of a replay run's ``frames.parquet``: every per-frame quantity of the engine."""
    fields: list[tuple[str, pa.DataType]] = [
        ("trial_id", pa.string()),
        ("frame", pa.int64()),
        ("t_s", pa.float64()),
    ]
    fields += [(f"q_{i}", pa.float64()) for i in range(7)]
    fields += [(f"gripper_{c}", pa.float64()) for c in _POSE]
    fields += [(name, pa.float64()) for name in obs_columns(n_configurations)]
    fields += [("online_state", pa.int64()), ("intention", pa.int64())]
    fields += [
        (f"{w}_{a}", pa.float64()) for w in ("omega_i", "omega_d", "omega_new") for a in "xyz"
    ]
    fields += [
        ("assist_enabled", pa.bool_()),
        ("assist_active", pa.bool_()),
        ("clutch", pa.bool_()),
        ("damping", pa.float64()),
        ("manipulability", pa.float64()),
        ("min_limit_margin_rad", pa.float64()),
    ]
    return pa.schema(fields)
