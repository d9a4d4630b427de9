"""``preshape synth``: generate a study's synthetic teleoperation logs (see ``datasets.synth``)."""

from __future__ import annotations

import argparse
import sys

from preshape.cli import positive_int, worker_count
from preshape.executors import EXECUTORS

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape synth``."""
    parser.add_argument(
        "--study", required=True, help="study name in datasets/studies (paper, smoke) or a file"
    )
    parser.add_argument(
        "--out",
        required=True,
        help="log folder to write, replaced atomically (make's data/raw/<study>)",
    )
    parser.add_argument(
        "--format",
        choices=["mcap", "bag", "ros2-sqlite", "ros2-mcap"],
        default=None,
        help="log format (default: the study's, mcap)",
    )
    parser.add_argument(
        "--layout",
        choices=["per-trial", "per-session"],
        default=None,
        help="one file per trial or per subject session (default: the study's)",
    )
    parser.add_argument("--seed", type=int, default=None, help="study seed (default: the file's)")
    parser.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=None,
        help="how the lockstep batches run (default: sequential; results are identical)",
    )
    parser.add_argument(
        "--workers",
        type=worker_count,
        default=None,
        help="workers of processes / dask (processes: each writes the logs of its trials); "
        "sequentially, 2+ writes the logs in a second process",
    )
    parser.add_argument(
        "--scheduler",
        default=None,
        help="run on the Dask cluster at this address (tcp://host:8786; implies --executor dask)",
    )
    parser.add_argument(
        "--chunk-size",
        type=positive_int,
        default=None,
        help="trials per lockstep batch (default: 64 sequentially, else 2 batches per worker)",
    )


def run(args: argparse.Namespace) -> int:
    """Run ``preshape synth``; returns the exit code."""
    from preshape.datasets.errors import DatasetError
    from preshape.datasets.study import load_study
    from preshape.datasets.synth import synthesize

    if args.workers is not None and args.workers < 1:
        message = f"--workers: expected at least 1, got {args.workers}"
        print(f"preshape synth: {message}", file=sys.stderr)
        return 2
    try:
        study = load_study(args.study)
        if args.seed is not None:
            study = study.with_seed(args.seed)
        _, summary = synthesize(
            study,
            args.out,
            fmt=args.format,
            layout=args.layout,
            executor=args.executor,
            workers=args.workers,
            scheduler=args.scheduler,
            chunk_size=args.chunk_size,
            progress_bar=not args.quiet,
        )
    except DatasetError as exc:
        print(f"preshape synth: {exc}", file=sys.stderr)
        return 2
    print(summary.line())
    return 0
