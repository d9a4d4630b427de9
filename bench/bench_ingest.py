"""Benchmark of ``ingest``: one large log of 1,000,000 messages, and a study of many small ones.

One large file: a ROS 2 bag (MCAP storage) of a session of trials in the log contract, written
by ``datasets.recording.LogWriter`` (7 per-frame topics at 450 Hz plus events and scenes), so
that rosbags' ``AnyReader`` can read it too. Many small files: the paper study as ``preshape
synth`` records it (320 per-trial MCAPs, about 4 M messages), the ingest of ``make tables``.

Each measured in a fresh interpreter, in the same run:

- baseline: a bare ``AnyReader`` loop (one reader per file) that deserialises every message
  and does nothing else;
- ingest: the whole ``ingest_paths`` (hashing, reading, decoding, segmentation, alignment,
  observations, parts and final tables), for the study also with 2 worker processes;
- the peak resident memory of the ingest process.

Prints ``bench: <name> = <value> <unit>`` lines (the rates are wall-clock; the ratio of CPU
times is printed too, steadier on a shared machine). Goals: one file, ingest ≥ 1.0× the
baseline's message rate and peak RSS < 300 MB; the study, ingest ≥ 4× the baseline's rate.
``BENCH_INGEST_STUDY=DIR`` reads an existing synthetic study instead of generating one;
``BENCH_INGEST_PARTS=one|study`` runs only one of the two.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
N_MESSAGES = 1_000_000
STUDY_GOAL = 4.0
RATE_HZ = 450.0
PER_FRAME_TOPICS = 7
TRIAL_FRAMES = 9_000  # 20 s per trial


def generate(path: Path) -> int:
    """Write the benchmark log; return its message count."""
    from scipy.spatial.transform import Rotation

    from preshape.datasets.recording import LogWriter
    from preshape.model import GraspConfigurations

    rng = np.random.default_rng(0)
    conf = GraspConfigurations.from_desired_frames(
        ("knob", "plate"), Rotation.random(2, random_state=1).as_matrix(), np.zeros((2, 3))
    )
    per_trial = TRIAL_FRAMES * PER_FRAME_TOPICS + 3
    n_trials = int(np.ceil(N_MESSAGES / per_trial))
    frames_last = (N_MESSAGES - (n_trials - 1) * per_trial - 3) // PER_FRAME_TOPICS
    total = 0
    with LogWriter(path, "ros2-mcap") as w:
        t0 = 1_700_000_000_000_000_000
        for k in range(n_trials):
            n = TRIAL_FRAMES if k < n_trials - 1 else frames_last
            t = t0 + np.round(np.arange(n) * 1e9 / RATE_HZ).astype(np.int64)
            trial = {
                "trial_id": f"S01-test-{k:03d}",
                "study": "bench",
                "subject": "S01",
                "phase": "test",
                "mode": "assisted",
                "trial_index": k,
                "seed": k,
                "start_kind": "far",
            }
            w.write_trial_event("/trial/event", int(t[0]), event="start", target="knob", **trial)
            w.write_grasp_configurations(
                "/scene/grasp_configurations", int(t[0]), "tripod", conf, "base"
            )
            w.write_pose_stamped(
                "/omni/pose",
                t,
                "omni_base",
                rng.normal(size=(n, 3)) * 0.05,
                Rotation.random(n, random_state=k).as_quat(),
            )
            w.write_joint_states(
                "/omni/joint_states",
                t,
                ["waist", "shoulder", "elbow", "yaw", "pitch", "roll"],
                rng.uniform(-1, 1, (n, 6)),
            )
            w.write_joy("/omni/buttons", t, rng.integers(0, 2, (n, 2)).astype(np.int32))
            w.write_bool("/assist/enabled", t, rng.random(n) < 0.5)
            w.write_joint_states(
                "/wmra/joint_states",
                t,
                [f"wmra_joint{i}" for i in range(1, 8)],
                rng.uniform(0, 1, (n, 7)),
            )
            w.write_pose_stamped(
                "/wmra/gripper_pose",
                t,
                "base",
                rng.normal(size=(n, 3)),
                Rotation.random(n, random_state=k + 1000).as_quat(),
            )
            w.write_intention(
                "/intention",
                t,
                rng.integers(-1, 2, n),
                rng.integers(-1, 2, n),
                rng.random(n) < 0.5,
                np.log(rng.dirichlet(np.ones(2), n)),
            )
            w.write_trial_event(
                "/trial/event", int(t[-1]), event="complete", target="knob", **trial
            )
            total += n * PER_FRAME_TOPICS + 3
            t0 = int(t[-1]) + 1_000_000_000
    return total


def _peak_rss_mb() -> float:
    """Peak resident memory of this process image (VmHWM; ru_maxrss would carry the parent's
    peak over fork and exec)."""
    status = Path("/proc/self/status")
    if status.is_file():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0  # kB
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _logs(path: Path) -> list[Path]:
    """The log files of a study folder (or the one log at ``path``)."""
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        return sorted(p for p in path.rglob("*.mcap"))
    return [path]


def baseline(path: Path) -> dict[str, float]:
    """A bare AnyReader loop that deserialises every message (one reader per log)."""
    from rosbags.highlevel import AnyReader

    start = time.perf_counter()
    cpu = time.process_time()
    n = 0
    for log in _logs(path):
        with AnyReader([log]) as reader:
            deserialize = reader.deserialize
            for connection, _, raw in reader.messages():
                deserialize(raw, connection.msgtype)
                n += 1
    return {
        "seconds": time.perf_counter() - start,
        "cpu_s": time.process_time() - cpu,
        "messages": n,
        "rss_mb": _peak_rss_mb(),
    }


def ingest(path: Path, out: Path, workers: int = 1) -> dict[str, float]:
    """The whole ingest into ``out`` (CPU time includes the worker processes')."""
    from preshape.ingest.run import ingest_paths
    from preshape.ingest.topicmap import load_topic_map

    start = time.perf_counter()
    cpu = time.process_time()
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    summary = ingest_paths([path], out, load_topic_map("default"), progress=False, workers=workers)
    seconds = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_s = time.process_time() - cpu
    cpu_s += after.ru_utime + after.ru_stime - children.ru_utime - children.ru_stime
    if not summary.all_ingested:
        raise SystemExit(f"bench ingest: log not fully ingested: {summary.files}")
    return {
        "seconds": seconds,
        "cpu_s": cpu_s,
        "frames": summary.n_frames,
        "trials": summary.n_trials,
        "rss_mb": _peak_rss_mb(),
    }


def _child(mode: str, *args: str) -> dict[str, float]:
    result = subprocess.run(
        [sys.executable, __file__, mode, *args], check=True, capture_output=True, text=True
    )
    return json.loads(result.stdout.strip().splitlines()[-1])


def one_file() -> None:
    """Generate the large log, then measure the baseline and the ingest."""
    with tempfile.TemporaryDirectory(prefix="bench_ingest.") as tmp:
        log = Path(tmp) / "session"
        start = time.perf_counter()
        n = generate(log)
        print(f"bench: ingest_generate_s = {time.perf_counter() - start:.1f} s", flush=True)
        base = _child("baseline", str(log))
        if base["messages"] != n:
            raise SystemExit(f"baseline read {base['messages']} of {n} messages")
        run = _child("ingest", str(log), str(Path(tmp) / "tables"))
        base_rate = n / base["seconds"]
        rate = n / run["seconds"]
        print(f"bench: ingest_messages = {n} messages")
        print(f"bench: anyreader_deserialise_rate = {base_rate:,.0f} msg/s")
        print(f"bench: ingest_rate = {rate:,.0f} msg/s")
        print(f"bench: ingest_vs_anyreader = {rate / base_rate:.2f} x (goal: keep 5.6, >= 1.0)")
        # the CPU is shared: the ratio of CPU times is the steadier number
        print(f"bench: ingest_vs_anyreader_cpu = {base['cpu_s'] / run['cpu_s']:.2f} x")
        print(f"bench: ingest_peak_rss = {run['rss_mb']:.0f} MB (goal < 300)")
        print(f"bench: anyreader_peak_rss = {base['rss_mb']:.0f} MB")
        print(f"bench: ingest_frames = {run['frames']} frames in {run['trials']} trials")


def study() -> None:
    """The paper study's 320 per-trial logs: baseline, then ingest with 1 and 2 workers."""
    with tempfile.TemporaryDirectory(prefix="bench_ingest_study.") as tmp:
        given = os.environ.get("BENCH_INGEST_STUDY")
        raw = Path(given) if given else Path(tmp) / "raw" / "paper"
        if not given:
            start = time.perf_counter()
            subprocess.run(
                [
                    str(Path(sys.executable).with_name("preshape")),
                    "synth",
                    "--study",
                    str(REPO / "datasets" / "studies" / "paper.toml"),
                    "--out",
                    str(raw),
                    "--no-progress",
                ],
                check=True,
                capture_output=True,
            )
            print(f"bench: ingest_study_generate_s = {time.perf_counter() - start:.1f} s")
        files = len(_logs(raw))
        base = _child("baseline", str(raw))
        n = int(base["messages"])
        base_rate = n / base["seconds"]
        print(f"bench: ingest_study_messages = {n} messages in {files} files")
        print(f"bench: ingest_study_anyreader_rate = {base_rate:,.0f} msg/s", flush=True)
        for workers in (1, 2):
            run = _child("ingest", str(raw), str(Path(tmp) / f"tables{workers}"), str(workers))
            rate = n / run["seconds"]
            tag = "" if workers == 1 else f"_workers{workers}"
            print(f"bench: ingest_study{tag}_rate = {rate:,.0f} msg/s ({run['seconds']:.1f} s)")
            print(
                f"bench: ingest_study{tag}_vs_anyreader = {rate / base_rate:.2f} x "
                f"(goal >= {STUDY_GOAL:g})"
            )
            print(
                f"bench: ingest_study{tag}_vs_anyreader_cpu = {base['cpu_s'] / run['cpu_s']:.2f} x"
            )
            print(f"bench: ingest_study{tag}_peak_rss = {run['rss_mb']:.0f} MB", flush=True)


def main() -> None:
    """Both measurements (``BENCH_INGEST_PARTS`` picks one)."""
    parts = os.environ.get("BENCH_INGEST_PARTS", "one,study").split(",")
    if "one" in parts:
        one_file()
    if "study" in parts:
        study()


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "baseline":
        print(json.dumps(baseline(Path(sys.argv[2]))))
    elif len(sys.argv) > 1 and sys.argv[1] == "ingest":
        workers = int(sys.argv[4]) if len(sys.argv) > 4 else 1
        print(json.dumps(ingest(Path(sys.argv[2]), Path(sys.argv[3]), workers)))
    else:
        main()
