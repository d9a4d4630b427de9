"""``preshape report``: draw the figures and write ``report.md`` / ``report.html``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from preshape.analysis.errors import AnalysisError
from preshape.analysis.manifest import FigureInfo
from preshape.cli import check_inputs, input_path, worker_count
from preshape.io import OutputPathError, check_output_dir, output_dir, require_complete
from preshape.text import for_terminal

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape report``."""
    parser.add_argument("--tables", required=True, type=input_path, help="ingested tables folder")
    parser.add_argument(
        "--replay",
        type=input_path,
        default=None,
        help="replay run folder (needed unless analyze wrote the report of what the tables "
        "alone allow)",
    )
    parser.add_argument(
        "--out",
        required=True,
        type=Path,
        help="report folder analyze wrote (stats.json); figures/ and report.md/.html go there",
    )
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--figures-only", action="store_true", help="draw the figures only")
    which.add_argument(
        "--no-figures",
        action="store_true",
        help="write the report from the figures already drawn (make's report target)",
    )
    parser.add_argument(
        "--trials",
        default="default",
        metavar="WHICH",
        help="single-trial figures to draw: default (the flagged trials and a chosen few), "
        "all, none, or ID,ID,... (drawn beside the default ones)",
    )
    parser.add_argument(
        "--workers",
        type=worker_count,
        default=1,
        metavar="N",
        help="processes drawing the figures (this one and N-1 more; the files do not depend on N)",
    )


def _partial(args: argparse.Namespace) -> bool:
    """The figures and the page of a report of what the tables allow (``stats.json`` of kind
    ``partial``, :mod:`analysis.partial`); False for a study's report."""
    import json

    stats = json.loads((args.out / "stats.json").read_text(encoding="utf-8"))
    if not isinstance(stats, dict) or stats.get("kind") != "partial":
        return False
    from preshape.analysis.partial import draw_partial_figures, write_partial_report

    drawn = [] if args.no_figures else draw_partial_figures(args.out, args.replay)
    if args.figures_only:
        print(f"report: {len(drawn)} figures -> {for_terminal(str(args.out / 'figures'))}")
        return True
    md, page = write_partial_report(args.out)
    print(f"report: {for_terminal(f'{md} and {page}')} written (what these logs allow)")
    return True


def run(args: argparse.Namespace) -> int:
    """Draw the figures and/or write the report; print a one-line summary."""
    try:  # before reading: a refused --out is a usage error (exit 2), named first
        check_output_dir(args.out, "analysis-report", in_place=True)
    except OutputPathError as exc:
        print(f"preshape report: {for_terminal(str(exc))}", file=sys.stderr)
        return 2
    check_inputs(args)
    try:
        if not (args.tables / "trials.parquet").is_file():
            raise AnalysisError(f"{args.tables / 'trials.parquet'}: not found")
        require_complete(args.tables, "ingest-tables")
        if args.replay is not None:
            require_complete(args.replay, "replay-run")
        # the folder analyze wrote (stats.json), complete; one run at a time
        require_complete(args.out, "analysis-report", ["stats.json"])
        with output_dir(args.out, "analysis-report"):
            if _partial(args):  # analyze wrote what a lab's own logs allow
                return 0
            if args.replay is None:
                raise AnalysisError("--replay: needed for a study's report (give the replay run)")
            drawn: list[FigureInfo] = []
            trials: list[str] = []
            if not args.no_figures:  # matplotlib only when drawing
                from preshape.analysis.figures import draw_all_figures

                drawn, trials = draw_all_figures(
                    args.out, args.replay, args.tables, args.trials, args.workers
                )
            if args.figures_only:
                print(
                    f"report: {len(drawn)} figures and {len(trials)} trial figures -> "
                    f"{for_terminal(str(args.out / 'figures'))}"
                )
                return 0
            # the page's module (scipy.stats through the tables it shows) only when it is written
            from preshape.analysis.report import write_report

            md, page = write_report(args.out, args.tables)
    except (AnalysisError, OutputPathError) as exc:
        print(f"preshape report: {for_terminal(str(exc))}", file=sys.stderr)
        return 1
    figures = f"{len(drawn)} figures drawn" if drawn else "figures as drawn before"
    print(f"report: {for_terminal(f'{md} and {page}')} written ({figures})")
    return 0
