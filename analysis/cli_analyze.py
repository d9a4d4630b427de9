"""``preshape analyze``: the estimands and statistics of a replay run (:mod:`analysis.analyze`)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from preshape.analysis.errors import AnalysisError
from preshape.io import OutputPathError, output_dir

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape analyze``."""
    parser.add_argument("--tables", required=True, type=Path, help="ingested tables directory")
    parser.add_argument("--replay", required=True, type=Path, help="replay run directory")
    parser.add_argument(
        "--out", required=True, type=Path, help="report directory (reports/<study>)"
    )
    parser.add_argument(
        "--model",
        type=Path,
        default=None,
        help="the model file the replay used; its training report is folded into stats.json",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Run the analysis; print a one-line summary."""
    from preshape.analysis.analyze import analyze

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        # a folder preshape did not make is refused; two runs into one folder take turns
        with output_dir(args.out, legacy=("stats.json",)):
            stats = analyze(
                args.tables,
                args.replay,
                args.out,
                model_path=args.model,
                progress=not args.no_progress,
            )
    except (AnalysisError, OutputPathError) as exc:
        print(f"preshape analyze: {exc}", file=sys.stderr)
        return 1
    overall = stats["completion"]["primary"]["savings"]["overall"]["mean"]
    mm = stats["completion"]["primary"]["mixed_model"]
    mm_overall = (mm.get("overall") or {}).get("saving")
    det = stats["detection"]
    print(
        f"analyze: {stats['study']['n_subjects']} subjects, {det['n_trials']} test trials "
        f"({det['n_censored']} never detected), {stats['completion']['primary']['n_trials']} "
        "comparison trials; overall saving "
        + (f"{100 * overall:.1f} %" if overall is not None else "n/a")
        + " (mixed model "
        + (f"{100 * mm_overall:.1f} %" if mm_overall is not None else "n/a")
        + f", random effects: {mm.get('random_effects')}) -> {args.out / 'stats.json'}"
    )
    return 0
