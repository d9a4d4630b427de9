"""``preshape sensitivity``: the global sensitivity analysis of the synthetic study.

Examples::

    preshape sensitivity sweeps/specs/sensitivity.toml                  # Morris, LocalCluster
    preshape sensitivity sweeps/specs/sensitivity.toml --method sobol --scheduler tcp://HOST:8786
    preshape sensitivity FILE --status                                   # progress, no run

The runs (one sweep-results row per pair of trials of every sample) go to
``data/sensitivity/<name>[-sobol]/`` (``--out``, the primary output as in ``preshape sweep``)
and resume there: re-running the same command keeps the finished samples. When every sample is
done, the report is written to ``reports/sensitivity/<name>[-sobol]/`` (``--report-dir``):
``samples.parquet``, ``indices.csv``, ``summary.json``, ``report.md``, ``report.html`` and
``figures/`` (:mod:`preshape.sweeps.sensitivity_report`). Exit code (``preshape.cli``'s rule):
0 when the report was written, 1 when samples failed or the run stopped early (resumable), 2 on
a usage error (a prior file that does not exist or is wrong, a refused output folder).

Until this release ``--runs`` named the runs folder and ``--out`` the report folder. The old
spelling keeps working for one release, with a deprecation message on stderr: ``--runs R`` is
``--out R``, and beside it an ``--out`` keeps its old meaning (the report folder); an ``--out``
alone that names an existing sensitivity report folder is taken as ``--report-dir`` too.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from preshape.cli import Deprecated, check_inputs, input_path
from preshape.sweeps.cli import add_executor_arguments
from preshape.sweeps.errors import SweepError

__all__ = ["DEFAULT_FILE", "add_arguments", "run"]

DEFAULT_FILE = Path("sweeps") / "specs" / "sensitivity.toml"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape sensitivity``."""
    parser.add_argument(
        "priors",
        type=input_path,
        nargs="?",
        default=DEFAULT_FILE,
        help=f"the prior file (TOML; default {DEFAULT_FILE})",
    )
    parser.add_argument(
        "--method",
        choices=("morris", "sobol"),
        default=None,
        help="override the file's method (morris screening, or Sobol S1/ST)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="runs folder: a sweep-results row per pair of trials of every sample, resumable "
        "(default data/sensitivity/<name>)",
    )
    parser.add_argument(
        "--report-dir",
        type=Path,
        default=None,
        help="report folder: samples.parquet, indices.csv, summary.json, report.md/.html, "
        "figures/ (default reports/sensitivity/<name>)",
    )
    parser.add_argument(
        "--runs", action=Deprecated, type=Path, default=None, dest="old_runs", use="--out"
    )
    add_executor_arguments(parser)
    parser.add_argument(
        "--stop-after", type=int, default=None, help="stop after K samples (resume later)"
    )
    parser.add_argument(
        "--retry-failed", action="store_true", help="redo the samples that recorded failures"
    )


def run(args: argparse.Namespace) -> int:
    """Run ``preshape sensitivity`` (module docstring for the exit codes)."""
    # lazy: the engine, the operator model, SALib and matplotlib are not paid for by --help
    from preshape.datasets.errors import DatasetError
    from preshape.io import OutputPathError, check_output_dir, output_dir
    from preshape.model.errors import ModelError
    from preshape.replay.errors import ReplayError
    from preshape.sweeps.results import sweep_status
    from preshape.sweeps.sensitivity import load_sensitivity, sample_table
    from preshape.sweeps.sensitivity_report import write_sensitivity_report

    prog = "preshape sensitivity"
    check_inputs(args)
    try:
        spec = load_sensitivity(args.priors)
        if args.method is not None:
            spec = spec.with_method(args.method)
        name = spec.name if spec.method == "morris" else f"{spec.name}-{spec.method}"
        runs, out = _folders(args, name)
        if args.status:
            print(sweep_status(runs).summary())
            return 0
        # issue 29: both folders go through the output layer; the report's is checked before
        # the runs (a user's report.md is refused, not found out about after the samples)
        check_output_dir(out, "sensitivity-report", in_place=True)
        with output_dir(runs, "sensitivity-runs"):
            plan, summary = _run(args, spec, runs, name)
        status = sweep_status(runs)
        print(summary.summary(name))
        print(status.summary())
        if not status.complete:
            print(f"{prog}: not every sample has run; re-run to resume", file=sys.stderr)
            return 1
        with output_dir(out, "sensitivity-report"):
            report = write_sensitivity_report(plan, sample_table(plan, runs), out)
    except (SweepError, DatasetError, ModelError, ReplayError, OutputPathError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    for output in ("saving_overall", "saving_paired_overall"):
        o = report["outputs"][output]
        q = o["quantiles"]
        paper = "" if o["paper_percentile"] is None else f", paper at {o['paper_percentile']:.0f}th"
        print(f"{output}: 90 % prior-predictive [{100 * q['5']:.1f}, {100 * q['95']:.1f}] %{paper}")
    print(f"report: {out / 'report.html'}")
    return 1 if status.trials_failed else 0


def _folders(args: argparse.Namespace, name: str) -> tuple[Path, Path]:
    """(runs folder, report folder) from ``--out`` and ``--report-dir``, or from the old
    spelling (``--runs R [--out REPORT]``, an ``--out`` that is a report folder), said on
    stderr.

    Raises:
        SweepError: the old and the new spelling of the report folder together.
    """
    from preshape.io import read_manifest

    runs = Path("data") / "sensitivity" / name
    report = Path("reports") / "sensitivity" / name
    old = "preshape sensitivity: --out is now the runs folder and --report-dir the report"
    if args.old_runs is not None:  # the old spelling: --runs RUNS [--out REPORT]
        if args.out is not None and args.report_dir is not None:
            raise SweepError(
                "give --out RUNS --report-dir REPORT, or the old --runs RUNS --out REPORT"
            )
        if args.out is not None:
            print(
                f"{old} folder; with the old --runs, --out is read as the report folder",
                file=sys.stderr,
            )
        return args.old_runs, args.report_dir or args.out or report
    if args.out is not None and args.report_dir is None:
        try:
            manifest = read_manifest(args.out)
        except OSError:
            manifest = None
        except ValueError:  # a damaged manifest is the output layer's to name, below
            manifest = None
        if manifest is not None and manifest.kind == "sensitivity-report":
            print(
                f"{old} folder; {args.out} is a report folder: taken as --report-dir",
                file=sys.stderr,
            )
            return runs, args.out
    return args.out or runs, args.report_dir or report


def _run(args: argparse.Namespace, spec: Any, runs: Path, name: str) -> tuple[Any, Any]:
    """Plan the samples and run them in ``runs`` (held by the caller's output folder)."""
    from preshape.sweeps.sensitivity import plan_sensitivity, run_sensitivity

    plan = plan_sensitivity(spec, out=runs, log=lambda m: print(m, file=sys.stderr))
    print(
        f"sensitivity {name}: {len(plan.points)} samples × {plan.pairs_per_sample} pairs "
        f"({spec.method}, {len(spec.priors)} parameters)",
        file=sys.stderr,
    )
    summary = run_sensitivity(
        plan,
        runs,
        executor=args.executor,
        workers=args.workers,
        scheduler=args.scheduler,
        stop_after=args.stop_after,
        retry_failed=args.retry_failed,
        progress=not args.quiet,
    )
    return plan, summary
