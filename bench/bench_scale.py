"""Benchmark: how the pipeline's cost grows with the study (the paper protocol at 1x, 4x, 16x).

The paper study (``datasets/studies/paper.toml``) is written out with 5, 20 and 80 subjects
(320, 1,280 and 5,120 trials), and each is run through the stages of ``make analysis`` with
the commands the Makefile runs (synth, ingest, train, replay, analyze, figures, report), each
in its own process, into a fresh temporary folder. For every stage: wall time, CPU time (the
process and the worker processes it waited for) and peak resident memory (``ru_maxrss`` of
the stage's process tree as ``os.wait4`` reports it: the largest single process).

Goals (issue 14): per-trial cost at 16x within 1.2x of that at 1x (wall time; the CPU-time
ratio is printed beside it, steadier on a shared machine), and peak memory of every stage
< 1.5 GB at 16x. synth runs in one process, in lockstep batches of ``BENCH_SCALE_SYNTH_CHUNK``
trials (default 64; the outputs do not depend on it), so that its cost per trial is one
core's (``make`` runs it in two worker processes). Prints the table and
``bench: <name> = <value> <unit>`` lines. Not a test: it takes most of an hour on the shared
2-core machine. ``BENCH_SCALE_SUBJECTS=5,20`` runs
other sizes (the first is the 1x the others are compared with); ``EXECUTOR`` and ``WORKERS``
are passed to replay as ``make`` does, and ``--workers`` to ingest only with an ``EXECUTOR``
other than sequential (one process otherwise, so that its cost per trial is one core's).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PAPER = REPO / "datasets" / "studies" / "paper.toml"
STAGES = ("synth", "ingest", "train", "replay", "analyze", "figures", "report")
GOAL_RATIO = 1.2
GOAL_RSS_MB = 1536.0
#: a stage's process tree beyond this is killed (BENCH_SCALE_CAP_MB)
CAP_MB = float(os.environ.get("BENCH_SCALE_CAP_MB", "6144"))
#: trials per lockstep batch of synth, run here in one process (BENCH_SCALE_SYNTH_CHUNK; "" =
#: synth's own default, also 64 sequentially; batches are capped at 256 trials whatever is asked)
SYNTH_CHUNK = os.environ.get("BENCH_SCALE_SYNTH_CHUNK", "64")


@dataclass(frozen=True)
class Cost:
    """One stage's cost."""

    wall_s: float
    cpu_s: float
    rss_mb: float


def study_toml(subjects: int, name: str) -> str:
    """The paper protocol with ``subjects`` subjects, named ``name``."""
    text = PAPER.read_text(encoding="utf-8")
    text, n_name = re.subn(r'(?m)^name = "paper"$', f'name = "{name}"', text)
    text, n_subjects = re.subn(r"(?m)^subjects = \d+", f"subjects = {subjects}", text)
    if n_name != 1 or n_subjects != 1:
        raise SystemExit(f"bench_scale: {PAPER} has no single `name =` / `subjects =` line")
    return text


def _tree_rss_mb(pid: int) -> float:
    """Resident memory of a process and its descendants, now (MB)."""
    import psutil

    try:
        root = psutil.Process(pid)
        procs = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return 0.0
    total = 0
    for proc in procs:
        try:
            total += proc.memory_info().rss
        except psutil.NoSuchProcess:
            continue
    return total / 2**20


def run_stage(argv: list[str], log: Path) -> Cost | None:
    """Run one stage's command; its wall time and its process tree's CPU time and peak RSS.

    A stage whose process tree grows past :data:`CAP_MB` is killed (so that a stage that holds
    the whole study in memory cannot take the shared machine down) and gives None.
    """
    t0 = time.perf_counter()
    with log.open("w") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
        killed = 0.0
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            rss = _tree_rss_mb(proc.pid)
            if rss > CAP_MB and not killed:
                killed = rss
                proc.kill()
            time.sleep(0.2)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if killed:
        print(f"  killed: {' '.join(argv[3:4])} reached {killed:.0f} MB (cap {CAP_MB:.0f})")
        return None
    # ingest exits 1 when a log was not read completely (the tables are still written)
    if proc.returncode not in (0, 1) or (proc.returncode == 1 and "ingest" not in argv):
        sys.stderr.write(log.read_text()[-4000:])
        raise SystemExit(f"bench_scale: {' '.join(argv[2:4])} failed ({proc.returncode})")
    return Cost(wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0)


def run_study(subjects: int, root: Path) -> tuple[int, dict[str, Cost]]:
    """Every stage of one study size; the trial count and each stage's cost."""
    name = f"scale{subjects}"
    study = root / f"{name}.toml"
    study.write_text(study_toml(subjects, name), encoding="utf-8")
    raw, tables = root / "raw" / name, root / "tables" / name
    model, replay, report = root / "models" / f"{name}.json", root / "replay" / name, root / name
    workers = os.environ.get("WORKERS", "2")
    executor = os.environ.get("EXECUTOR", "sequential")
    py = [sys.executable, "-m", "preshape"]
    on = ["--tables", str(tables), "--replay", str(replay), "--out", str(report)]
    commands = {
        "synth": [
            *py,
            *("synth", "--study", str(study), "--out", str(raw), "--no-progress"),
            *(("--chunk-size", SYNTH_CHUNK) if SYNTH_CHUNK else ()),
        ],
        "ingest": [
            *py,
            "ingest",
            str(raw),
            *("--out", str(tables), "--study", name, "--quiet"),
            *(("--workers", workers) if executor != "sequential" else ()),
        ],
        "train": [
            *py,
            "train",
            *("--tables", str(tables), "--out", str(model)),
            *("--recorded", str(raw / "hmm.json")),
        ],
        "replay": [
            *py,
            *("replay", "--all", "--tables", str(tables), "--model", str(model)),
            *("--out", str(replay), "--executor", executor, "--workers", workers),
        ],
        "analyze": [*py, "analyze", *on, "--model", str(model), "--no-progress"],
        "figures": [*py, "report", "--figures-only", *on],
        "report": [*py, "report", "--no-figures", *on],
    }
    costs: dict[str, Cost] = {}
    for stage in STAGES:
        cost = run_stage(commands[stage], root / f"{name}-{stage}.log")
        if cost is None:  # killed at the memory cap: the stages after it have no input
            break
        c = costs[stage] = cost
        print(
            f"  {name} {stage:<8} {c.wall_s:8.1f} s wall {c.cpu_s:8.1f} s cpu {c.rss_mb:7.0f} MB",
            flush=True,
        )
    from preshape.datasets import load_study

    return len(load_study(study).trials()), costs


def _pick(costs: dict[str, Cost], stage: str) -> tuple[float, float, float] | None:
    """(wall s, cpu s, peak MB) of one stage, or of all ("total"); None when not all ran."""
    if stage == "total":
        if len(costs) < len(STAGES):
            return None
        chosen = list(costs.values())
    elif stage in costs:
        chosen = [costs[stage]]
    else:
        return None
    return (
        sum(c.wall_s for c in chosen),
        sum(c.cpu_s for c in chosen),
        max(c.rss_mb for c in chosen),
    )


def main() -> int:
    sizes = [int(s) for s in os.environ.get("BENCH_SCALE_SUBJECTS", "5,20,80").split(",")]
    results: dict[int, tuple[int, dict[str, Cost]]] = {}
    with tempfile.TemporaryDirectory(prefix="bench_scale.") as tmp:
        for subjects in sizes:
            folder = Path(tmp) / f"s{subjects}"
            folder.mkdir()
            results[subjects] = run_study(subjects, folder)
            # the next size starts from an empty disk: the logs of 16x are a few GB
            subprocess.run(["rm", "-rf", str(folder)], check=True)
    base_subjects = sizes[0]
    base_trials, base = results[base_subjects]
    print(
        f"{'stage':<8}"
        + "".join(
            f" | {s:>3} subj, {results[s][0]:>5} trials: ms/trial wall, cpu; peak MB" for s in sizes
        )
    )
    for stage in (*STAGES, "total"):
        row = f"{stage:<8}"
        for s in sizes:
            trials, costs = results[s]
            pick = _pick(costs, stage)
            if pick is None:
                row += f" | {'killed or not run':>44}"
                continue
            wall, cpu, rss = pick
            row += f" | {1e3 * wall / trials:>19.1f} {1e3 * cpu / trials:>9.1f} {rss:>13.0f}"
        print(row)
    ok = True
    for s in sizes[1:]:
        trials, costs = results[s]
        scale = s / base_subjects
        for stage in (*STAGES, "total"):
            now, then = _pick(costs, stage), _pick(base, stage)
            name = f"scale_{scale:g}x_{stage}"
            if now is None or then is None:
                print(
                    f"bench: {name}_per_trial_vs_1x = nan x (killed at {CAP_MB:.0f} MB or not run)"
                )
                ok = ok and scale < 16
                continue
            ratio = (now[0] / trials) / (then[0] / base_trials)
            cpu_ratio = (now[1] / trials) / (then[1] / base_trials)
            print(
                f"bench: {name}_per_trial_vs_1x = {ratio:.2f} x "
                f"(cpu {cpu_ratio:.2f} x; goal <= {GOAL_RATIO})"
            )
            print(f"bench: {name}_peak_rss = {now[2]:.0f} MB (goal < {GOAL_RSS_MB:.0f})")
            if scale >= 16:
                ok &= ratio <= GOAL_RATIO and now[2] < GOAL_RSS_MB
    print(f"bench: scale_goals_met = {int(ok)} (1 = yes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
