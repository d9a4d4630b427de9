"""The ``preshape`` console command.

Each subcommand lives in the package that owns it and exposes two functions,
``add_arguments(parser)`` and ``run(args) -> int``. Only the module of the command being run is
imported (``preshape --help`` imports none), so that a command starts without importing every
stage (scipy, statsmodels, matplotlib, Dask: most of a second, paid by each of ``make
analysis``'s seven commands) and one package's import error cannot break the others' commands.

What every subcommand shares, set up here once:

- ``--quiet``: no progress bars. Progress bars are drawn only when stderr is a terminal (a log
  file or a pipe gets none, rather than megabyte-long lines of carriage returns); the older
  ``--no-progress`` switches keep working.
- A mistyped option (``preshape replay --sup 3``) is named with the closest options of that
  subcommand (``did you mean --s-up?``) and the subcommand's usage, not the top-level one.
- One rule for the values every command shares, as argparse ``type=`` functions: a bad value
  is a usage error (exit 2) whichever command it is given to. ``--chunk-size`` is
  :func:`positive_int` (``0`` and ``-1`` alike refused), ``--workers`` is :func:`worker_count`
  (at least 1, at most :func:`preshape.dask_client.max_workers`).
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import sys
from collections.abc import Sequence
from typing import ClassVar, NoReturn

from preshape import __version__


def positive_int(text: str) -> int:
    """argparse ``type=`` of a count that must be a whole number >= 1 (``--chunk-size``).

    Raises:
        argparse.ArgumentTypeError: not a whole number, or below 1 (argparse names the option
            and exits 2).
    """
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer ≥ 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer ≥ 1, got {value}")
    return value


def worker_count(text: str) -> int:
    """argparse ``type=`` of ``--workers``: a whole number from 1 to
    :func:`preshape.dask_client.max_workers` (``PRESHAPE_MAX_WORKERS`` raises it).

    Raises:
        argparse.ArgumentTypeError: not a whole number, below 1, or above the limit.
    """
    from preshape.dask_client import bounded_workers  # imports no Dask until a cluster is made

    value = positive_int(text)
    return bounded_workers(value, error=argparse.ArgumentTypeError, name="")


#: subcommand -> (module, one-line help). The module provides add_arguments() and run().
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("preshape.datasets.cli", "generate a synthetic study as teleoperation logs"),
    "ingest": ("preshape.ingest.cli", "read MCAP / rosbag logs into tidy trial tables"),
    "trials": ("preshape.cli_trials", "list the trials of ingested tables (id, task, mode)"),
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
    "clean": ("preshape.cli_clean", "remove the outputs preshape wrote (and nothing else)"),
    "stamp": ("preshape.cli_stamp", "write one of make's files into a preshape output"),
}


def suggest_options(tokens: Sequence[str], parser: argparse.ArgumentParser) -> list[str]:
    """For each option-like token ``parser`` does not know, a hint naming the closest options.

    A token is known when it is one of the parser's option strings or an unambiguous prefix
    of one (argparse accepts those); ``--opt=value`` is checked by its ``--opt``.
    """
    known = [s for s in parser._option_string_actions if s.startswith("--")]
    hints = []
    for arg in tokens:
        if not arg.startswith("--") or arg == "--":
            continue
        opt = arg.split("=", 1)[0]
        if opt in parser._option_string_actions or any(k.startswith(opt) for k in known):
            continue
        # closeness ignoring the dashes inside names (--sup for --s-up); only the options
        # nearly as close as the closest are named
        score = {
            k: difflib.SequenceMatcher(None, opt.replace("-", ""), k.replace("-", "")).ratio()
            for k in known
        }
        best = max(score.values(), default=0.0)
        near = sorted((k for k, r in score.items() if r >= 0.6 and r >= best - 0.05),
                      key=lambda k: (-score[k], k))[:3]  # fmt: skip
        hint = f"unknown option {opt}"
        if near:
            hint += f"; did you mean {' or '.join(near)}?"
        hints.append(hint)
    return hints


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors suggest the options meant (see :func:`suggest_options`)."""

    argv: ClassVar[Sequence[str]] = ()
    subparsers: ClassVar[dict[str, argparse.ArgumentParser]] = {}

    def error(self, message: str) -> NoReturn:
        target: argparse.ArgumentParser = self
        tokens = list(self.argv)
        command = next((t for t in tokens if t in self.subparsers), None)
        if command is not None:
            target = self.subparsers[command]
            tokens = tokens[tokens.index(command) + 1 :]
        hints = suggest_options(tokens, target)
        if hints and message.startswith("unrecognized arguments"):
            message = "; ".join(hints)
        elif hints:
            message = "; ".join(hints) + f" ({message})"
        target.print_usage(sys.stderr)
        target.exit(2, f"{target.prog}: error: {message}\n")


def build_parser(commands: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """Build the top-level parser with the arguments of ``commands`` (default: every
    subcommand); the other subcommands are listed with their help line only."""
    parser = _Parser(
        prog="preshape",
        description="Intention-based scaled teleoperation: synthesis, ingest, replay, analysis.",
    )
    parser.add_argument("--version", action="version", version=f"preshape {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    subparsers: dict[str, argparse.ArgumentParser] = {}
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        subparsers[name] = p
        if commands is not None and name not in commands:
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name is None or not module_name.startswith(exc.name):
                raise
            p.set_defaults(_missing=module_name)
            continue
        module.add_arguments(p)
        if "--quiet" not in p._option_string_actions:
            p.add_argument("--quiet", action="store_true", help="no progress bars")
        p.set_defaults(_run=module.run)
    _Parser.subparsers = subparsers
    return parser


def _progress_switches(args: argparse.Namespace) -> None:
    """One meaning for ``--quiet`` and ``--no-progress``: no bars, and none off a terminal."""
    show = not getattr(args, "quiet", False) and not getattr(args, "no_progress", False)
    show = show and sys.stderr.isatty()
    args.quiet = not show
    if hasattr(args, "no_progress"):
        args.no_progress = not show
    if not show:  # bars whose callers pass no `disable` read tqdm's environment default
        os.environ["TQDM_DISABLE"] = "1"
    else:
        os.environ.pop("TQDM_DISABLE", None)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``preshape`` command; returns the process exit code."""
    from preshape.pages import tune_memory

    try:
        tune_memory()  # PRESHAPE_HUGEPAGES, before numpy is imported (preshape.pages)
    except ValueError as exc:
        print(f"preshape: {exc}", file=sys.stderr)
        return 2
    tokens = list(sys.argv[1:] if argv is None else argv)
    # the command is the first token that is not an option (the top level has no valued ones)
    command = next((t for t in tokens if not t.startswith("-")), None)
    parser = build_parser([command] if command is not None else [])
    _Parser.argv = tokens
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if getattr(args, "_missing", None):
        print(f"preshape {args.command}: not available in this build", file=sys.stderr)
        return 2
    before = os.environ.get("TQDM_DISABLE")
    _progress_switches(args)
    try:
        return int(args._run(args) or 0)
    finally:  # in-process callers (tests) get their environment back
        if before is None:
            os.environ.pop("TQDM_DISABLE", None)
        else:
            os.environ["TQDM_DISABLE"] = before


if __name__ == "__main__":
    sys.exit(main())
