"""Benchmark: the paper study end to end through `make analysis`, after setup (goal: <= 40 s).

Runs every pipeline stage as its own make target into a fresh temporary DATA / REPORTS folder
(so nothing cached from an earlier run counts), timing each (wall time, and the CPU time of the
stage's processes, steadier on a shared machine; worker processes started by a forkserver, as
synth's and replay's processes executor starts them, are not its children and are not counted:
the data stage's CPU time is then only its main process's), then runs `make analysis` a second
time: that
run must do no work, and its time is the baseline the first run is compared with. Each stage is
printed beside the time issue 14 measured before the work (82 s: data 24, tables 38, model 1,
replay 8, stats 4, figures 5, report 2), the total beside the goal.
Environment: STUDY (default paper), EXECUTOR and WORKERS are passed through to make, and
PRESHAPE (the command make runs, e.g. to time another checkout's code). The run sets ``code=``
(no source-file prerequisites), so that an edit elsewhere in the tree during the benchmark
cannot re-trigger earlier stages and inflate a later stage's time; the code dependencies
themselves are tested in tests/test_pipeline_make.py.

Prints ``bench: <name> = <value> <unit>`` lines.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
GOAL_S = 40.0
STAGES = ("data", "tables", "model", "replay", "stats", "figures", "report")
#: seconds per stage issue 14 measured before the work (paper study, this machine)
BEFORE_S = {
    "data": 24,
    "tables": 38,
    "model": 1,
    "replay": 8,
    "stats": 4,
    "figures": 5,
    "report": 2,
}


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def make(target: str, variables: dict[str, str]) -> tuple[float, float, str]:
    """Run one make target; return (wall seconds, CPU seconds of its processes, stdout)."""
    argv = ["make", "--no-print-directory", "-C", str(REPO), target]
    argv += [f"{k}={v}" for k, v in variables.items()]
    t0, cpu0 = time.perf_counter(), _children_cpu_s()
    done = subprocess.run(argv, capture_output=True, text=True, check=False)
    elapsed, cpu = time.perf_counter() - t0, _children_cpu_s() - cpu0
    if done.returncode != 0:
        sys.stderr.write(done.stdout + done.stderr)
        raise SystemExit(f"bench_pipeline: `make {target}` failed ({done.returncode})")
    return elapsed, cpu, done.stdout


def main() -> int:
    study = os.environ.get("STUDY", "paper")
    with tempfile.TemporaryDirectory(prefix="bench_pipeline.") as tmp:
        variables = {
            "STUDY": study,
            "DATA": f"{tmp}/data",
            "REPORTS": f"{tmp}/reports",
            "EXECUTOR": os.environ.get("EXECUTOR", "sequential"),
            "WORKERS": os.environ.get("WORKERS", "2"),
            "code": "",
        }
        if "PRESHAPE" in os.environ:
            variables["PRESHAPE"] = os.environ["PRESHAPE"]
        make("setup", {})
        total = total_cpu = 0.0
        before = sum(BEFORE_S.values())
        for stage in STAGES:
            seconds, cpu, _ = make(stage, variables)
            total += seconds
            total_cpu += cpu
            print(
                f"bench: pipeline_{stage} = {seconds:.2f} s (cpu {cpu:.1f} s; before "
                f"{BEFORE_S[stage]} s)",
                flush=True,
            )
        second, _, out = make("analysis", variables)
        redone = [line for line in out.splitlines() if "bin/preshape " in line]
        quiet = subprocess.run(
            ["make", "-q", "-C", str(REPO), "report"] + [f"{k}={v}" for k, v in variables.items()],
            capture_output=True,
            check=False,
        )
        stats = Path(tmp) / "reports" / study / "stats.json"
        if not stats.is_file():
            raise SystemExit(f"bench_pipeline: {stats} was not written")
    print(f"bench: pipeline_{study}_end_to_end = {total:.2f} s (cpu {total_cpu:.1f} s)", flush=True)
    print(f"bench: pipeline_{study}_vs_goal = {total / GOAL_S:.3f} x (goal {GOAL_S:.0f} s)")
    print(f"bench: pipeline_{study}_vs_before = {total / before:.3f} x (before {before} s)")
    print(f"bench: pipeline_{study}_second_run = {second:.3f} s")
    print(f"bench: pipeline_{study}_first_vs_second_run = {total / max(second, 1e-9):.1f} x")
    print(f"bench: pipeline_{study}_up_to_date_after_run = {int(quiet.returncode == 0)} (1 = yes)")
    print(f"bench: pipeline_{study}_commands_in_second_run = {len(redone)} (goal 0)")
    return 0 if quiet.returncode == 0 and not redone else 1


if __name__ == "__main__":
    sys.exit(main())
