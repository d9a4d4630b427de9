"""``preshape stamp FILE``: write one of make's own files as a file of a preshape output.

A ``.complete`` stamp or a settings file is written through the output layer and recorded in
the manifest of the output it is in (``--kind make-settings``: a folder made for it), so
``preshape clean`` (``make clean-data``) removes it with that output, by its record and not by
its name.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape stamp``."""
    parser.add_argument("path", type=Path, metavar="FILE", help="the file to write")
    parser.add_argument(
        "--text",
        default=None,
        help="the file's text, written with a final newline (default: empty)",
    )
    parser.add_argument(
        "--kind",
        default=None,
        help="make FILE's folder an output of this kind when it is in none (make-settings)",
    )


def run(args: argparse.Namespace) -> int:
    """``preshape stamp``: exit 0, or 2 when the file may not be written."""
    from preshape.io import OutputPathError, stamp

    text = "" if args.text is None else args.text + "\n"
    try:
        stamp(args.path, text, kind=args.kind)
    except OutputPathError as exc:
        print(f"preshape stamp: {exc}", file=sys.stderr)
        return 2
    return 0
