"""Benchmark: recording synthetic trials with ``LogWriter`` in every format.

Workload: trials of the log contract (DESIGN §4) at 450 Hz — /omni/pose, /omni/buttons,
/assist/enabled, /wmra/joint_states, /wmra/gripper_pose, /intention every frame, /tf (8 links)
at 30 Hz, the scene and two trial events per trial — written one trial per flush into one file
per format.

Baselines, measured in the same run on the first trials: rosbags' own per-message path (build
the message dataclass, ``serialize_cdr`` / ``serialize_ros1``, then the container library's
per-message write: ``mcap.writer.Writer.add_message``, ``rosbags.rosbag1.Writer.write``,
``rosbags.rosbag2.Writer.write``), and for MCAP also the library's bare ``add_message`` loop fed
with already serialised bytes (the container cost alone). ``LogWriter``'s ROS 1 bags are written
by ``rosbags.rosbag1.Writer`` too (issue 30), so the bag ratio is the serialisers' alone.

Prints ``bench: <name> = <value> <unit>`` lines: wall-clock rates, and rates over the process's
CPU time (the writer is single-threaded; on a shared machine the CPU-time rate is the stable
number). The paper-study estimates scale the measured rates to the study's message count.
"""

from __future__ import annotations

import argparse
import io
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapLibWriter
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer

from preshape.datasets.recording import LogWriter, msgs
from preshape.model import GraspConfigurations

RATE_HZ = 450.0
TF_EVERY = 15  # 30 Hz
JOINTS = [f"wmra_joint_{i}" for i in range(1, 8)]
LINKS = [f"wmra_link_{i}" for i in range(1, 9)]
FORMATS = {"mcap": "x.mcap", "bag": "x.bag", "ros2-sqlite": "x_sqlite", "ros2-mcap": "x_r2mcap"}
# the paper study (datasets/studies/paper.toml): 5 subjects x (20 train + 20 test + 24 compare)
PAPER_TRIALS = 320
PAPER_MEAN_TRIAL_S = 12.5  # assumed mean duration (trials run ~5-20 s)


def make_trial(k: int, duration_s: float) -> dict:
    rng = np.random.default_rng(k)
    n = int(duration_s * RATE_HZ)
    t0 = 1_700_000_000 * 10**9 + k * 30 * 10**9
    t = t0 + np.round(np.arange(n) * 1e9 / RATE_HZ).astype(np.int64)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    tf_t = t[::TF_EVERY]
    return {
        "k": k,
        "t": t,
        "p": rng.normal(size=(n, 3)),
        "q": q,
        "joints": rng.normal(size=(n, 7)),
        "buttons": rng.integers(0, 2, (n, 2)),
        "assist": rng.integers(0, 2, n).astype(bool),
        "online": rng.integers(-1, 2, n),
        "intention": rng.integers(-1, 2, n),
        "scores": rng.normal(size=(n, 2)),
        "tf_t": tf_t,
        "tf_p": rng.normal(size=(len(tf_t), len(LINKS), 3)),
        "tf_q": rng.normal(size=(len(tf_t), len(LINKS), 4)),
    }


CONFIGS = GraspConfigurations.from_desired_frames(
    ["knob", "plate"],
    np.stack([np.eye(3), np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])]),
    np.array([[0.5, -0.4, 0.5], [0.6, 0, 0.4]]),
)
EVENT = {
    "study": "bench",
    "subject": "S1",
    "phase": "compare",
    "mode": "assisted",
    "target": "knob",
    "start_kind": "random",
}


def write_trial(w: LogWriter, d: dict) -> None:
    t, tid = d["t"], f"S1-compare-{d['k']:03d}"
    w.write_trial_event("/trial/event", int(t[0]), event="start", trial_id=tid, **EVENT)
    w.write_grasp_configurations("/scene/grasp_configurations", int(t[0]), "tripod", CONFIGS, "b")
    w.write_pose_stamped("/omni/pose", t, "omni_base", d["p"], d["q"])
    w.write_joy("/omni/buttons", t, d["buttons"])
    w.write_bool("/assist/enabled", t, d["assist"])
    w.write_joint_states("/wmra/joint_states", t, JOINTS, d["joints"])
    w.write_pose_stamped("/wmra/gripper_pose", t, "wmra_base", d["p"], d["q"])
    w.write_intention("/intention", t, d["online"], d["intention"], d["assist"], d["scores"])
    w.write_tf("/tf", d["tf_t"], ["wmra_base", *LINKS[:-1]], LINKS, d["tf_p"], d["tf_q"])
    w.write_trial_event("/trial/event", int(t[-1]), event="complete", trial_id=tid, **EVENT)
    w.flush()


def ours(fmt: str, trials: list[dict], out: Path) -> tuple[int, float, float, int]:
    path = out / FORMATS[fmt]
    start, cpu = time.perf_counter(), time.process_time()
    with LogWriter(path, fmt) as w:
        for d in trials:
            write_trial(w, d)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    size = path.stat().st_size if path.is_file() else sum(p.stat().st_size for p in path.iterdir())
    return sum(w.counts.values()), elapsed, cpu, size


# -- rosbags' per-message path ------------------------------------------------------------------
def per_message(ros_version: int, trials: list[dict]) -> list[tuple[str, str, int, object]]:
    """(topic, type, log time, rosbags message) of the trials, built one message at a time."""
    store = msgs.typestore(ros_version)
    T = store.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Point, Quat, Vec = (
        T["geometry_msgs/msg/Point"],
        T["geometry_msgs/msg/Quaternion"],
        T["geometry_msgs/msg/Vector3"],
    )

    def header(t: int, frame: str) -> object:
        stamp = Time(sec=t // 10**9, nanosec=t % 10**9)
        if ros_version == 1:
            return Header(seq=0, stamp=stamp, frame_id=frame)
        return Header(stamp=stamp, frame_id=frame)

    def pose(t: int, frame: str, p: np.ndarray, q: np.ndarray) -> object:
        return T["geometry_msgs/msg/PoseStamped"](
            header=header(t, frame),
            pose=T["geometry_msgs/msg/Pose"](position=Point(*p), orientation=Quat(*q)),
        )

    out: list[tuple[str, str, int, object]] = []
    for d in trials:
        p, q = d["p"].tolist(), d["q"].tolist()
        tf_i = 0
        for i, t in enumerate(d["t"].tolist()):
            out.append(("/omni/pose", "geometry_msgs/msg/PoseStamped", t, pose(t, "o", p[i], q[i])))
            out.append(
                (
                    "/omni/buttons",
                    "sensor_msgs/msg/Joy",
                    t,
                    T["sensor_msgs/msg/Joy"](
                        header=header(t, ""),
                        axes=np.zeros(0, np.float32),
                        buttons=d["buttons"][i].astype(np.int32),
                    ),
                )
            )
            out.append(
                (
                    "/assist/enabled",
                    "std_msgs/msg/Bool",
                    t,
                    T["std_msgs/msg/Bool"](bool(d["assist"][i])),
                )
            )
            out.append(
                (
                    "/wmra/joint_states",
                    "sensor_msgs/msg/JointState",
                    t,
                    T["sensor_msgs/msg/JointState"](
                        header=header(t, ""),
                        name=JOINTS,
                        position=d["joints"][i],
                        velocity=np.zeros(0),
                        effort=np.zeros(0),
                    ),
                )
            )
            out.append(
                ("/wmra/gripper_pose", "geometry_msgs/msg/PoseStamped", t, pose(t, "b", p[i], q[i]))
            )
            out.append(
                (
                    "/intention",
                    "preshape_msgs/msg/Intention",
                    t,
                    T["preshape_msgs/msg/Intention"](
                        header=header(t, ""),
                        online_state=int(d["online"][i]),
                        intention=int(d["intention"][i]),
                        assist_active=bool(d["assist"][i]),
                        log_scores=d["scores"][i],
                    ),
                )
            )
            if i % TF_EVERY == 0:
                transforms = [
                    T["geometry_msgs/msg/TransformStamped"](
                        header=header(t, "wmra_base" if j == 0 else LINKS[j - 1]),
                        child_frame_id=LINKS[j],
                        transform=T["geometry_msgs/msg/Transform"](
                            translation=Vec(*d["tf_p"][tf_i, j]),
                            rotation=Quat(*d["tf_q"][tf_i, j]),
                        ),
                    )
                    for j in range(len(LINKS))
                ]
                out.append(
                    ("/tf", "tf2_msgs/msg/TFMessage", t, T["tf2_msgs/msg/TFMessage"](transforms))
                )
                tf_i += 1
    return out


def baseline(fmt: str, trials: list[dict], out: Path) -> tuple[int, float, float]:
    """rosbags' per-message serialise + the container library's per-message write."""
    ros_version = 1 if fmt == "bag" else 2
    store = msgs.typestore(ros_version)
    start, cpu = time.perf_counter(), time.process_time()
    messages = per_message(ros_version, trials)
    serialize = store.serialize_ros1 if ros_version == 1 else store.serialize_cdr
    path = out / f"baseline_{FORMATS[fmt]}"
    if fmt == "mcap":
        with path.open("wb") as fh:
            writer = McapLibWriter(fh, compression=CompressionType.ZSTD)
            writer.start("ros2", "bench")
            channels: dict[str, int] = {}
            for topic, msgtype, t, msg in messages:
                if topic not in channels:
                    text, _ = msgs.ros2_definition(msgtype)
                    sid = writer.register_schema(msgtype, "ros2msg", text.encode())
                    channels[topic] = writer.register_channel(topic, "cdr", sid)
                writer.add_message(channels[topic], t, bytes(serialize(msg, msgtype)), t)
            writer.finish()
    elif fmt == "bag":
        with Bag1Writer(path) as writer:
            conns: dict[str, object] = {}
            for topic, msgtype, t, msg in messages:
                if topic not in conns:
                    text, md5 = msgs.ros1_definition(msgtype)
                    conns[topic] = writer.add_connection(topic, msgtype, msgdef=text, md5sum=md5)
                writer.write(conns[topic], t, serialize(msg, msgtype))
    else:
        plugin = StoragePlugin.SQLITE3 if fmt == "ros2-sqlite" else StoragePlugin.MCAP
        with Bag2Writer(path, version=9, storage_plugin=plugin) as writer:
            conns = {}
            for topic, msgtype, t, msg in messages:
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
                writer.write(conns[topic], t, serialize(msg, msgtype))
    return len(messages), time.perf_counter() - start, time.process_time() - cpu


def mcap_library_loop(trials: list[dict], out: Path) -> tuple[int, float, float]:
    """The mcap library's add_message loop alone, fed with our serialised bytes."""
    path = out / "lib_loop.mcap"
    with LogWriter(path, "mcap") as w:
        for d in trials:
            write_trial(w, d)
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        items = [(ch.topic, m.log_time, m.data) for _, ch, m in make_reader(fh).iter_messages()]
    buf = io.BytesIO()
    start, cpu = time.perf_counter(), time.process_time()
    writer = McapLibWriter(buf, compression=CompressionType.ZSTD)
    writer.start("ros2", "bench")
    channels: dict[str, int] = {}
    for topic, _, _ in items:
        if topic not in channels:
            channels[topic] = writer.register_channel(topic, "cdr", 0)
    add = writer.add_message
    for topic, t, data in items:
        add(channels[topic], t, data, t)
    writer.finish()
    return len(items), time.perf_counter() - start, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--trials", type=int, default=24, help="trials in the timed run")
    parser.add_argument("--duration-s", type=float, default=12.5, help="seconds per trial")
    parser.add_argument("--baseline-trials", type=int, default=2, help="trials in the baselines")
    args = parser.parse_args()
    trials = [make_trial(k, args.duration_s) for k in range(args.trials)]
    msgs.typestore(1)
    msgs.typestore(2)
    out = Path(tempfile.mkdtemp(prefix="bench_write_"))
    try:
        rates: dict[str, float] = {}
        cpu_rates: dict[str, float] = {}
        for fmt in FORMATS:
            n, elapsed, cpu, size = ours(fmt, trials, out)
            rates[fmt] = n / elapsed
            cpu_rates[fmt] = n / cpu
            name = fmt.replace("-", "_")
            print(f"bench: write_{name}_messages = {n} msgs")
            print(f"bench: write_{name}_rate = {n / elapsed:.0f} msgs/s")
            print(f"bench: write_{name}_rate_cpu_time = {n / cpu:.0f} msgs/s")
            print(f"bench: write_{name}_bytes_per_message = {size / n:.1f} B")
        base = trials[: args.baseline_trials]
        for fmt in FORMATS:
            n, elapsed, cpu = baseline(fmt, base, out)
            name = fmt.replace("-", "_")
            print(f"bench: write_{name}_rosbags_per_message_rate = {n / elapsed:.0f} msgs/s")
            print(f"bench: write_{name}_rosbags_per_message_rate_cpu_time = {n / cpu:.0f} msgs/s")
            print(f"bench: write_{name}_speedup_vs_per_message = {rates[fmt] * elapsed / n:.1f} x")
            print(
                f"bench: write_{name}_speedup_vs_per_message_cpu_time = "
                f"{cpu_rates[fmt] * cpu / n:.1f} x"
            )
        n, elapsed, cpu = mcap_library_loop(base, out)
        print(f"bench: mcap_library_add_message_loop_rate = {n / elapsed:.0f} msgs/s")
        print(f"bench: mcap_library_add_message_loop_rate_cpu_time = {n / cpu:.0f} msgs/s")
        print(
            "bench: write_mcap_speedup_vs_library_add_message_loop_cpu_time = "
            f"{cpu_rates['mcap'] * cpu / n:.1f} x"
        )
        per_trial_s = sum(len(d["t"]) for d in trials) / RATE_HZ / len(trials)
        msgs_per_s_of_trial = sum(6 * len(d["t"]) + len(d["tf_t"]) + 3 for d in trials) / (
            per_trial_s * len(trials)
        )
        paper_msgs = PAPER_TRIALS * PAPER_MEAN_TRIAL_S * msgs_per_s_of_trial
        print(f"bench: paper_study_messages_estimate = {paper_msgs:.0f} msgs")
        for fmt in FORMATS:
            name = fmt.replace("-", "_")
            print(f"bench: paper_study_write_{name}_estimate = {paper_msgs / rates[fmt]:.1f} s")
            print(
                f"bench: paper_study_write_{name}_estimate_cpu_time = "
                f"{paper_msgs / cpu_rates[fmt]:.1f} s"
            )
    finally:
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
