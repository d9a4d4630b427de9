"""Builders of logs for the ingest tests: well-formed ones through ``datasets.recording``, and
the values written, so tests compare the tables with what went in."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from preshape.datasets.recording import LogWriter
from preshape.model import GraspConfigurations

# the names the project's writer publishes (datasets.trial_log.ARM_JOINTS), which the default
# topic map picks the joints by
ARM_NAMES = [f"wmra_joint{i}" for i in range(1, 8)]
OMNI_NAMES = ["waist", "shoulder", "elbow", "yaw", "pitch", "roll"]


def tripod_like(seed: int = 7) -> GraspConfigurations:
    """Two grasp configurations with random desired frames (C = -z of each)."""
    R = Rotation.random(2, random_state=seed).as_matrix()
    p = np.array([[0.6, -0.4, 0.5], [0.5, -0.3, 0.3]])
    return GraspConfigurations.from_desired_frames(("knob", "plate"), R, p)


@dataclass
class TrialSpec:
    """One trial to write; the arrays written are filled in by :func:`write_log`."""

    trial_id: str
    n_frames: int = 60
    subject: str = "S01"
    phase: str = "test"
    mode: str = "assisted"
    target: str = "knob"
    change_to: str = ""
    change_frame: int | None = None
    completed: bool = True
    trial_index: int = 0
    seed: int = 11
    t0_ns: int = 1_700_000_000_000_000_000
    rate_hz: float = 450.0
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def t_ns(self) -> np.ndarray:
        frames = np.arange(self.n_frames)
        return self.t0_ns + np.round(frames * 1e9 / self.rate_hz).astype(np.int64)


def _arrays(spec: TrialSpec, rng: np.random.Generator, n_conf: int) -> dict[str, np.ndarray]:
    n = spec.n_frames
    return {
        "master_p": rng.normal(0.0, 0.05, (n, 3)),
        "master_q": Rotation.random(n, random_state=rng.integers(1 << 31)).as_quat(),
        "master_joints": rng.uniform(-1, 1, (n, 6)),
        "clutch": rng.random(n) < 0.2,
        "assist": rng.random(n) < 0.7,
        "q": rng.uniform(-0.15, 1.5, (n, 7)),
        "gripper_p": rng.normal(0.5, 0.1, (n, 3)),
        "gripper_q": Rotation.random(n, random_state=rng.integers(1 << 31)).as_quat(),
        "state": rng.integers(-1, n_conf, n),
        "intention": rng.integers(-1, n_conf, n),
        "assist_active": rng.random(n) < 0.5,
        "log_scores": np.log(rng.dirichlet(np.ones(n_conf), n)),
    }


def write_log(
    path: Path,
    trials: list[TrialSpec],
    fmt: str = "mcap",
    *,
    configurations: GraspConfigurations | None = None,
    events: bool = True,
    master_only: bool = False,
    seed: int = 3,
    mutate: Callable[[dict[str, np.ndarray]], None] | None = None,
    **writer_options: object,
) -> list[TrialSpec]:
    """Write a log of the log contract holding ``trials``; return them with their arrays.

    ``mutate`` may change each trial's arrays in place before they are written.
    """
    conf = configurations or tripod_like()
    rng = np.random.default_rng(seed)
    with LogWriter(path, fmt, **writer_options) as w:  # type: ignore[arg-type]
        for spec in trials:
            a = _arrays(spec, rng, conf.n)
            if mutate is not None:
                mutate(a)
            spec.arrays = a
            t = spec.t_ns
            if events:
                common = {
                    "trial_id": spec.trial_id,
                    "study": "smoke",
                    "subject": spec.subject,
                    "phase": spec.phase,
                    "mode": spec.mode,
                    "trial_index": spec.trial_index,
                    "seed": spec.seed,
                    "start_kind": "near",
                }
                w.write_trial_event(
                    "/trial/event",
                    int(t[0]),
                    event="start",
                    target=spec.target,
                    change_to=spec.change_to,
                    **common,
                )
                if spec.change_frame is not None:
                    w.write_trial_event(
                        "/trial/event",
                        int(t[spec.change_frame]),
                        event="intention_change",
                        target=spec.change_to,
                        change_to=spec.change_to,
                        **common,
                    )
                w.write_trial_event(
                    "/trial/event",
                    int(t[-1]),
                    event="complete" if spec.completed else "abort",
                    target=spec.target,
                    change_to=spec.change_to,
                    **common,
                )
            w.write_pose_stamped("/omni/pose", t, "omni_base", a["master_p"], a["master_q"])
            w.write_joint_states("/omni/joint_states", t, OMNI_NAMES, a["master_joints"])
            w.write_joy(
                "/omni/buttons", t, np.stack([a["clutch"], ~a["clutch"]], 1).astype(np.int32)
            )
            w.write_bool("/assist/enabled", t, a["assist"])
            if not master_only:
                w.write_grasp_configurations(
                    "/scene/grasp_configurations", int(t[0]), "tripod", conf, "base"
                )
                w.write_joint_states("/wmra/joint_states", t, ARM_NAMES, a["q"])
                w.write_pose_stamped(
                    "/wmra/gripper_pose", t, "base", a["gripper_p"], a["gripper_q"]
                )
                w.write_intention(
                    "/intention", t, a["state"], a["intention"], a["assist_active"], a["log_scores"]
                )
    return trials


@dataclass
class RawMessage:
    """One message of :func:`read_mcap_messages` / :func:`write_mcap` (mutable for tests)."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    log_time: int
    publish_time: int
    data: bytes


def read_mcap_messages(path: Path) -> list[RawMessage]:
    """Every message of an MCAP file with its channel's schema, in file order."""
    from mcap.reader import make_reader

    out = []
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(log_time_order=False):
            out.append(
                RawMessage(
                    channel.topic,
                    schema.name if schema else "",
                    schema.encoding if schema else "",
                    schema.data if schema else b"",
                    channel.message_encoding,
                    message.log_time,
                    message.publish_time,
                    message.data,
                )
            )
    return out


def write_mcap(
    path: Path, messages: list[RawMessage], *, profile: str = "ros2", **options: object
) -> None:
    """Write messages as given (file order kept) with the ``mcap`` package's Writer.

    ``options`` go to ``mcap.writer.Writer`` (compression, use_statistics, index_types, ...).
    """
    from mcap.writer import Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        writer = Writer(fh, **options)  # type: ignore[arg-type]
        writer.start(profile=profile, library="tests")
        schemas: dict[tuple[str, str, bytes], int] = {}
        channels: dict[tuple[str, int, str], int] = {}
        for seq, m in enumerate(messages):
            key = (m.schema_name, m.schema_encoding, m.schema_data)
            if key not in schemas:
                schemas[key] = (
                    writer.register_schema(m.schema_name, m.schema_encoding, m.schema_data)
                    if m.schema_name
                    else 0
                )
            ckey = (m.topic, schemas[key], m.message_encoding)
            if ckey not in channels:
                channels[ckey] = writer.register_channel(m.topic, m.message_encoding, schemas[key])
            writer.add_message(channels[ckey], m.log_time, m.data, m.publish_time, seq)
        writer.finish()


def ros1_bag_to_mcap(bag: Path, path: Path) -> None:
    """A ros1-profile MCAP (ros1msg schemas, ros1 encoding) with the messages of a ROS 1 bag."""
    from rosbags.rosbag1 import Reader

    messages = []
    with Reader(bag) as reader:
        for conn, t, raw in reader.messages():
            name = conn.msgtype.replace("/msg/", "/")
            messages.append(
                RawMessage(
                    conn.topic, name, "ros1msg", conn.msgdef.data.encode(), "ros1", t, t, bytes(raw)
                )
            )
    write_mcap(path, messages, profile="ros1")
