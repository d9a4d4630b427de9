"""``preshape clean``: remove the outputs preshape wrote (``make clean-data``).

``preshape clean DIR...`` removes what preshape wrote under each folder and nothing else
(:func:`preshape.io.clean`: the files manifests list, then the manifests and the folders left
empty); ``make clean-data`` runs it on ``DATA`` and ``REPORTS``. A user's file under them
stays, with the folders that hold it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape clean``."""
    parser.add_argument("paths", nargs="+", type=Path, metavar="DIR", help="folders to clean")


def run(args: argparse.Namespace) -> int:
    """``preshape clean``: exit 0, or 2 when a folder is refused (nothing is removed then)."""
    from preshape.io import OutputPathError, clean

    try:
        summary = clean(args.paths)
    except OutputPathError as exc:
        print(f"preshape clean: {exc}", file=sys.stderr)
        return 2
    kept = f", kept {len(summary.kept)} not written by preshape" if summary.kept else ""
    print(
        f"clean: removed {summary.removed_files} files of {summary.removed_outputs} outputs{kept}"
    )
    return 0
