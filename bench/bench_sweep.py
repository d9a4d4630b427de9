"""Benchmark of ``preshape sweep``: closed-loop trials per second on Dask, 1 and 2 workers.

Workload: 10,000 simulated trials = 25 points (s_up × s_down) × 200 sweep trials, each run
assisted and unassisted (its common-random-numbers twin), of the smoke study (2 configurations,
simulated operators), every trial 0.5 s long (225 control frames at 450 Hz; most time out: the
operator's reaction time alone is ~0.3 s). Trials are batched 50 per task (100 engine rows in
lockstep). Measured:

- trials/s with a LocalCluster of 1 and of 2 worker processes (cluster start-up excluded),
  and the scaling efficiency rate₂ / (2 · rate₁) (goal ≥ 80 % on 2 cores); on a shared machine
  the workers get less than their cores, so the share of wall time they were on a CPU
  ("busy") and the rates per worker CPU second are printed too: their ratio is the efficiency
  with the contention taken out; and, as a reference measured in the same run, the scaling
  efficiency of a pure CPU-bound task (0.25 s of CPU each) through the same machinery, which
  is what the machine allows at that moment;
- the per-task overhead: a trivial task function through the same machinery (Dask round trip,
  result conversion, one atomic Parquet file per task), per task;
- the baseline: the same trials one at a time (batch 1: the trial and its unassisted twin, two
  engine rows, per engine call), sequential, measured on the first 20 sweep trials; the ratio
  of the lockstep rates to it, by wall clock and per CPU second.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from preshape.sweeps import parse_sweep
from preshape.sweeps.cli import population_fields
from preshape.sweeps.closed_loop import run_closed_loop_task
from preshape.sweeps.execute import execute
from preshape.sweeps.results import rows_table
from preshape.sweeps.runner import prepare, run_sweep
from preshape.sweeps.tasks import Task, plan_tasks

SWEEP = """
[sweep]
name = "bench"
study = "smoke"
subjects = 50
trials_per_subject = 4
seed = 99
batch_size = 50
max_duration_s = 0.5

[grid]
s_up = [1.0, 2.0, 3.0, 4.0, 5.0]
s_down = [0.1, 0.2, 0.35, 0.5, 1.0]
"""
BASELINE_TRIALS = 20
OVERHEAD_TASKS = 400
REFERENCE_TASKS = 40


def trivial_task(context, task):
    """Rows of ok trials without simulating anything (the per-task machinery alone)."""
    return rows_table(
        [
            {"point_hash": task.point.hash, "trial": t, "kind": "closed-loop", "status": "ok"}
            for t in task.trials
        ]
    )


def burn_task(context, task):
    """A pure CPU-bound task (0.25 s of CPU): what the machine gives a perfectly parallel job."""
    t0 = time.process_time()
    while time.process_time() - t0 < 0.25:
        pass
    return trivial_task(context, task)


def main() -> None:
    spec = parse_sweep(SWEEP, population_fields=population_fields())
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        plan = prepare(spec, out=root / "prep")
        prep_s = time.perf_counter() - t0
        n_rows = len(plan.points) * plan.trials_per_point
        print(
            f"workload: {len(plan.points)} points x {plan.trials_per_point} trials = {n_rows} "
            f"sweep trials = {2 * n_rows} simulated trials (assisted + unassisted), 0.5 s each; "
            f"preparation (HMM fit, start poses) {prep_s:.1f} s",
            flush=True,
        )

        point = plan.points[0]
        t0, c0 = time.perf_counter(), time.process_time()
        for t in range(BASELINE_TRIALS):
            run_closed_loop_task(plan.context, Task(point, (t,)))
        base_rate = 2 * BASELINE_TRIALS / (time.perf_counter() - t0)
        base_cpu_rate = 2 * BASELINE_TRIALS / (time.process_time() - c0)

        rates, cpu_rates, busy = {}, {}, {}
        for workers in (1, 2):
            s = run_sweep(plan, root / f"w{workers}", workers=workers, progress=False)
            if s.trials_failed:
                raise SystemExit(f"bench_sweep: {s.trials_failed} trials failed")
            n_sim = 2 * (s.trials_ok + s.trials_failed)
            rates[workers] = n_sim / (s.elapsed_s - s.startup_s)
            cpu_rates[workers] = n_sim / s.worker_cpu_s
            busy[workers] = s.worker_utilisation
            print(f"{workers} worker(s): {s.summary('bench')}; start-up {s.startup_s:.1f} s")

        tasks = plan_tasks(plan.points, plan.trials_per_point, {}, 1)[:OVERHEAD_TASKS]
        ctx = {"kind": "closed-loop", "seed": spec.seed}
        s = execute(
            tasks, trivial_task, ctx, root / "ov2", executor="dask", workers=2, progress=False
        )
        overhead_dask = (s.elapsed_s - s.startup_s) / len(tasks)
        s = execute(tasks, trivial_task, ctx, root / "ov0", executor="sequential", progress=False)
        overhead_seq = s.elapsed_s / len(tasks)

        burn = plan_tasks(plan.points, plan.trials_per_point, {}, 50)[:REFERENCE_TASKS]
        ref = {}
        for workers in (1, 2):
            s = execute(
                burn,
                burn_task,
                ctx,
                root / f"burn{workers}",
                executor="dask",
                workers=workers,
                progress=False,
            )
            ref[workers] = len(burn) / (s.elapsed_s - s.startup_s)

    print(f"bench: sweep_trials_per_s_1_worker = {rates[1]:.1f} trials/s")
    print(f"bench: sweep_trials_per_s_2_workers = {rates[2]:.1f} trials/s")
    print(f"bench: sweep_scaling_efficiency = {100 * rates[2] / (2 * rates[1]):.0f} %")
    print(f"bench: sweep_worker_busy_1_worker = {100 * busy[1]:.0f} %")
    print(f"bench: sweep_worker_busy_2_workers = {100 * busy[2]:.0f} %")
    print(f"bench: sweep_trials_per_cpu_s_1_worker = {cpu_rates[1]:.1f} trials/s")
    print(f"bench: sweep_trials_per_cpu_s_2_workers = {cpu_rates[2]:.1f} trials/s")
    print(f"bench: sweep_scaling_efficiency_cpu = {100 * cpu_rates[2] / cpu_rates[1]:.0f} %")
    print(f"bench: reference_cpu_task_scaling_efficiency = {100 * ref[2] / (2 * ref[1]):.0f} %")
    print(f"bench: sweep_task_overhead_dask_2_workers = {1e3 * overhead_dask:.2f} ms/task")
    print(f"bench: sweep_task_overhead_sequential = {1e3 * overhead_seq:.2f} ms/task")
    print(f"bench: sweep_one_at_a_time_trials_per_s = {base_rate:.2f} trials/s")
    print(f"bench: sweep_lockstep_speedup_1_worker = {rates[1] / base_rate:.1f} x")
    print(f"bench: sweep_lockstep_speedup_2_workers = {rates[2] / base_rate:.1f} x")
    print(f"bench: sweep_one_at_a_time_trials_per_cpu_s = {base_cpu_rate:.2f} trials/s")
    print(f"bench: sweep_lockstep_speedup_per_cpu_s = {cpu_rates[1] / base_cpu_rate:.1f} x")


if __name__ == "__main__":
    main()
