"""``preshape sweep``: run a parameter sweep locally or on Dask, resume it, report on it.

Examples::

    preshape sweep sweeps/specs/paper_neighbourhood.toml            # LocalCluster, all CPUs
    preshape sweep sweeps/specs/smoke.toml --workers 2
    preshape sweep SWEEP.toml --scheduler tcp://HOST:8786              # an existing cluster
    preshape sweep SWEEP.toml --status                                 # progress, no run
    preshape sweep SWEEP.toml --report-only                            # figures from what is done

The runs (every finished (point, trial) row) go to ``data/sweeps/<name>/`` (``--out``, the
command's primary output as in every command), the report to ``reports/sweeps/<name>/``
(``--report-dir``). Re-running the same command resumes: finished (point, trial) rows are kept.
The client prepares everything once (the study's HMM, start poses) and ships a small context;
workers of an existing cluster (``--scheduler``, e.g. started by dask-jobqueue on SLURM) need the
same installation of this project and, for open-loop sweeps, the tables at the same path.
Exit code (``preshape.cli``'s rule): 0 when every trial succeeded, 1 when some failed
(recorded, see ``--status``), 2 on a usage error (a sweep file that does not exist or is
wrong, a refused output folder).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from preshape.cli import check_inputs, input_path, worker_count
from preshape.executors import EXECUTORS
from preshape.sweeps.errors import SweepError
from preshape.sweeps.results import sweep_status
from preshape.sweeps.spec import load_sweep

__all__ = ["add_arguments", "population_fields", "run"]


def population_fields() -> frozenset[str]:
    """Field names of the synthetic operator population (``population.<field>`` overrides)."""
    # lazy: the closed loop pulls in the engine and the operator model, which building
    # `preshape --help` (this module's import) must not pay for
    from preshape.sweeps.closed_loop import population_field_names

    return population_field_names()


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """Where the runs go and how far they are: shared by ``preshape sweep`` and ``sensitivity``."""
    parser.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=None,
        help="where the tasks run (default: dask, a LocalCluster or --scheduler)",
    )
    parser.add_argument(
        "--workers",
        type=worker_count,
        default=None,
        help="LocalCluster workers (default: one per CPU)",
    )
    parser.add_argument(
        "--scheduler", default=None, help="address of an existing Dask scheduler, tcp://HOST:PORT"
    )
    parser.add_argument("--status", action="store_true", help="report progress and exit")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape sweep``."""
    parser.add_argument("sweep", type=input_path, help="the sweep file (TOML)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="runs folder: every finished (point, trial) row, resumable "
        "(default data/sweeps/<name>)",
    )
    parser.add_argument(
        "--report-dir",
        type=Path,
        default=None,
        help="report folder: report.md, figures, tables (default reports/sweeps/<name>)",
    )
    add_executor_arguments(parser)
    parser.add_argument(
        "--report-only", action="store_true", help="write the report from the results so far"
    )
    parser.add_argument("--no-report", action="store_true", help="do not write the report")
    parser.add_argument(
        "--stop-after", type=int, default=None, help="stop after K tasks (resume later)"
    )
    parser.add_argument(
        "--retry-failed", action="store_true", help="redo the tasks that recorded failed trials"
    )


def _report(out: Path, report_dir: Path) -> str:
    # lazy: matplotlib, only when a report is written
    from preshape.io import output_dir
    from preshape.sweeps.report import write_sweep_report

    # issue 29: the report folder is a `sweep-report` output (a user's report.md, sweep.json or
    # tables/points.csv is never written over; `--report-dir .` is the current folder: refused)
    with output_dir(report_dir, "sweep-report"):
        return str(write_sweep_report(out, report_dir))


def run(args: argparse.Namespace) -> int:
    """Run ``preshape sweep``; exit code 0 on success, 1 if trials failed, 2 on bad input."""
    # lazy: the runner imports the engine, the operator model and the tables' readers, which
    # `preshape --help` must not pay for (see population_fields)
    from preshape.datasets.errors import DatasetError
    from preshape.io import OutputPathError, check_output_dir, output_dir
    from preshape.model.errors import ModelError
    from preshape.replay.errors import ReplayError
    from preshape.sweeps.runner import prepare, run_sweep

    prog = "preshape sweep"
    check_inputs(args)
    try:
        spec = load_sweep(args.sweep, population_fields=population_fields())
        out = args.out or Path("data") / "sweeps" / spec.name
        report_dir = args.report_dir or Path("reports") / "sweeps" / spec.name
        if args.status:
            print(sweep_status(out).summary())
            return 0
        if args.report_only or not args.no_report:  # before the sweep runs, not after
            check_output_dir(report_dir, "sweep-report", in_place=True)
        if args.report_only:
            print(f"report: {_report(out, report_dir)}")
            return 0
        # issue 12: a folder preshape did not make is refused; two runs of one sweep take turns
        with output_dir(out, "sweep"):
            plan = prepare(spec, out=out, log=lambda m: print(m, file=sys.stderr))
            summary = run_sweep(
                plan,
                out,
                executor=args.executor,
                workers=args.workers,
                scheduler=args.scheduler,
                stop_after=args.stop_after,
                retry_failed=args.retry_failed,
                progress=not args.quiet,
            )
        status = sweep_status(out)
        print(summary.summary(spec.name))
        print(status.summary())
        if status.complete and not args.no_report:
            print(f"report: {_report(out, report_dir)}")
    except (SweepError, DatasetError, ModelError, ReplayError, OutputPathError) as exc:
        # SweepError names the sweep file; the stages' own errors are those a sweep does not
        # wrap (e.g. the engine refusing a configuration while the study's HMM is fitted)
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    return 1 if status.trials_failed else 0
