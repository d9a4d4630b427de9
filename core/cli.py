"""The ``preshape`` console command.

Each subcommand lives in the package that owns it and exposes two functions,
``add_arguments(parser)`` and ``run(args) -> int``. They are imported lazily, so that
``preshape --help`` is fast and one package's import error cannot break the others' commands.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from preshape import __version__

#: subcommand -> (module, one-line help). The module provides add_arguments() and run().
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("preshape.datasets.cli", "generate a synthetic study as teleoperation logs"),
    "ingest": ("preshape.ingest.cli", "read MCAP / rosbag logs into tidy trial tables"),
    "train": ("preshape.model.cli", "fit the HMM on the training trials of ingested tables"),
    "replay": ("preshape.replay.cli", "replay one trial or every trial against the kinematic WMRA"),
    "analyze": (
        "preshape.analysis.cli_analyze",
        "compute the estimands and statistics of a replay run",
    ),
    "report": (
        "preshape.analysis.cli_report",
        "draw the figures and write report.md / report.html",
    ),
    "sweep": ("preshape.sweeps.cli", "run a parameter sweep (locally or on Dask)"),
    "sensitivity": (
        "preshape.sweeps.sensitivity_cli",
        "global sensitivity analysis of the synthetic study (Morris / Sobol, SALib)",
    ),
    "bench": ("preshape.bench", "run the benchmarks in bench/"),
}


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every subcommand's arguments."""
    parser = argparse.ArgumentParser(
        prog="preshape",
        description="Intention-based scaled teleoperation: synthesis, ingest, replay, analysis.",
    )
    parser.add_argument("--version", action="version", version=f"preshape {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name is None or not module_name.startswith(exc.name):
                raise
            p.set_defaults(_missing=module_name)
            continue
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``preshape`` command; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if getattr(args, "_missing", None):
        print(f"preshape {args.command}: not available in this build", file=sys.stderr)
        return 2
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
