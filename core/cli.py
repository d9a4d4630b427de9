"""The ``preshape`` console command.

Each subcommand lives in the package that owns it and exposes two functions,
``add_arguments(parser)`` and ``run(args) -> int``; :data:`SUBCOMMANDS` is the one registry of
them. Only the module of the command being run is imported (``preshape --help`` imports none),
so that a command starts without importing every stage (scipy, statsmodels, matplotlib, Dask:
most of a second, paid by each of ``make analysis``'s seven commands) and one package's import
error cannot break the others' commands.

Conventions every subcommand follows (``docs/cli.md``; ``tests/core/test_cli_conventions.py``
checks them from each command's ``--help``):

- ``--out`` is the command's primary output: the folder (or, for ``train``, the file) of what
  it computes, the thing the next command reads (synth's logs, ingest's tables, train's model,
  replay's run, analyze's and report's report folder, sweep's and sensitivity's resumable runs).
  Its help says which folder and its default. A second folder a command also writes has its own
  option (``--report-dir`` of ``sweep`` and ``sensitivity``). A renamed option keeps its old
  spelling for one release, hidden from ``--help``, with a deprecation message on stderr.
- ``--quiet`` (on every command that shows progress or prints a summary, see
  :attr:`Subcommand.progress`): no progress bars and nothing on stdout, unless the command fails
  (exit code not 0): then what it printed is shown after all. Errors and warnings go to stderr
  and are never silenced. Progress bars are drawn only when stderr is a terminal (a log file or
  a pipe gets none, rather than megabyte-long lines of carriage returns). ``--no-progress`` is a
  hidden, deprecated spelling that keeps its old meaning for one release (bars off, the summary
  printed).
- Exit codes, one rule: **0** success; **1** the command ran and failed (bad content in an
  input: a log that is not a log, a model file that is not a model, tables without the trials
  asked for; a failed trial; a run that found no logs at all); **2** a usage error, found before
  anything is read or written: a bad or missing command-line value, an input path that does
  not exist (:func:`input_path`), an output the command refuses to write (a folder preshape
  did not make, the current folder, a FIFO: ``preshape.io.OutputPathError``).
- A mistyped option (``preshape replay --sup 3``) is named with the closest options of that
  subcommand (``did you mean --s-up?``) and the subcommand's usage, not the top-level one; a
  mistyped command (``preshape analyse``) with the closest commands (``did you mean analyze?``).
- One rule for the values every command shares, as argparse ``type=`` functions: a bad value
  is a usage error (exit 2) whichever command it is given to. ``--chunk-size`` is
  :func:`positive_int` (``0`` and ``-1`` alike refused), ``--workers`` is :func:`worker_count`
  (at least 1, at most :func:`preshape.dask_client.max_workers`), an input path is
  :func:`input_path` (it must exist).
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import importlib
import io
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar, NamedTuple, NoReturn, TextIO

from preshape import __version__

__all__ = [
    "SUBCOMMANDS",
    "Deprecated",
    "Subcommand",
    "UsageError",
    "build_parser",
    "check_inputs",
    "input_path",
    "main",
    "positive_int",
    "suggest_commands",
    "suggest_options",
    "worker_count",
]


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


def input_path(text: str) -> Path:
    """argparse ``type=`` of an input path (a file or folder the command reads).

    It must exist, which the command checks with :func:`check_inputs` once its output is
    known to be writable (so a refused ``--out`` is named first, before anything is read): a
    path that does not exist is a usage error (exit 2) naming the option, whichever command it
    is given to.
    """
    return Path(text)


class UsageError(Exception):
    """A usage error a command finds after parsing (:func:`check_inputs`): :func:`main` prints
    it with the command's usage and exits 2."""


def check_inputs(args: argparse.Namespace) -> None:
    """Refuse the command's :func:`input_path` values that do not exist.

    Raises:
        UsageError: naming each option and path (``argument --tables: data/x: no such file
            or folder``).
    """
    parser = getattr(args, "_parser", None)
    problems = missing_inputs(parser, args) if parser is not None else []
    if problems:
        raise UsageError("; ".join(problems))


def missing_inputs(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[str]:
    """``argument --tables: data/x: no such file or folder`` for each :func:`input_path`
    value of ``parser``'s options that does not exist."""
    problems = []
    for action in parser._actions:
        if action.type is not input_path:
            continue
        value = getattr(args, action.dest, None)
        values = value if isinstance(value, list) else [value]
        for path in (v for v in values if v is not None):
            if not Path(path).exists():
                name = "/".join(action.option_strings) or action.dest
                problems.append(f"argument {name}: {path}: no such file or folder")
    return problems


class Deprecated(argparse.Action):
    """An option's old spelling, kept for one release: hidden from ``--help``, it stores its
    value under ``dest`` like the new option and says on stderr what to use instead.

    ``parser.add_argument("--no-progress", action=Deprecated, nargs=0, use="--quiet",
    dest="no_progress")``: ``nargs=0`` makes a switch (stores ``True``).
    """

    def __init__(
        self, option_strings: Sequence[str], dest: str, *, use: str, **kwargs: Any
    ) -> None:
        kwargs.setdefault("help", argparse.SUPPRESS)
        super().__init__(option_strings, dest, **kwargs)
        self.use = use

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        setattr(namespace, self.dest, True if self.nargs == 0 else values)
        print(
            f"{parser.prog}: {option_string} is deprecated and goes in the next release; "
            f"use {self.use}",
            file=sys.stderr,
        )


class Subcommand(NamedTuple):
    """One ``preshape`` subcommand: where it lives and what the top-level help says."""

    #: the module that provides ``add_arguments()`` and ``run()``
    module: str
    #: one-line help
    help: str
    #: it shows progress or prints a summary line, so it takes ``--quiet``
    progress: bool = True


#: The one registry of subcommands (name -> :class:`Subcommand`).
SUBCOMMANDS: dict[str, Subcommand] = {
    "synth": Subcommand(
        "preshape.datasets.cli", "generate a synthetic study as teleoperation logs"
    ),
    "ingest": Subcommand("preshape.ingest.cli", "read MCAP / rosbag logs into tidy trial tables"),
    "trials": Subcommand(
        "preshape.cli_trials", "list the trials of ingested tables (id, task, mode)", False
    ),
    "train": Subcommand(
        "preshape.model.cli", "fit the HMM on the training trials of ingested tables"
    ),
    "replay": Subcommand(
        "preshape.replay.cli", "replay one trial or every trial against the kinematic WMRA"
    ),
    "analyze": Subcommand(
        "preshape.analysis.cli_analyze", "compute the estimands and statistics of a replay run"
    ),
    "report": Subcommand(
        "preshape.analysis.cli_report", "draw the figures and write report.md / report.html"
    ),
    "sweep": Subcommand("preshape.sweeps.cli", "run a parameter sweep (locally or on Dask)"),
    "sensitivity": Subcommand(
        "preshape.sweeps.sensitivity_cli",
        "global sensitivity analysis of the synthetic study (Morris / Sobol, SALib)",
    ),
    "bench": Subcommand("preshape.bench", "run the benchmarks in bench/", False),
    "clean": Subcommand(
        "preshape.cli_clean", "remove the outputs preshape wrote (and nothing else)"
    ),
    "stamp": Subcommand(
        "preshape.cli_stamp", "write one of make's files into a preshape output", False
    ),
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


def suggest_commands(token: str) -> str:
    """``did you mean analyze?`` for a mistyped subcommand (``analyse``), or ``""``."""
    near = difflib.get_close_matches(token, list(SUBCOMMANDS), n=3, cutoff=0.6)
    return f"; did you mean {' or '.join(near)}?" if near else ""


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors suggest the options and commands meant
    (see :func:`suggest_options`, :func:`suggest_commands`)."""

    argv: ClassVar[Sequence[str]] = ()
    subparsers: ClassVar[dict[str, argparse.ArgumentParser]] = {}

    def error(self, message: str) -> NoReturn:
        target: argparse.ArgumentParser = self
        tokens = list(self.argv)
        command = next((t for t in tokens if t in self.subparsers), None)
        if command is None and "invalid choice" in message:  # a mistyped command
            typed = next((t for t in tokens if not t.startswith("-")), "")
            self.print_usage(sys.stderr)
            self.exit(
                2,
                f"{self.prog}: error: unknown command {typed!r}{suggest_commands(typed)} "
                f"(commands: {', '.join(SUBCOMMANDS)})\n",
            )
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


def _add_quiet(parser: argparse.ArgumentParser) -> None:
    """The shared ``--quiet`` and its deprecated spelling ``--no-progress`` (hidden)."""
    if "--quiet" not in parser._option_string_actions:
        parser.add_argument(
            "--quiet",
            action="store_true",
            help="no progress bars and no summary line (errors and warnings still go to "
            "stderr; what was printed is shown when the command fails)",
        )
    if "--no-progress" not in parser._option_string_actions:
        parser.add_argument(
            "--no-progress", action=Deprecated, nargs=0, default=False, use="--quiet"
        )


def build_parser(commands: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """Build the top-level parser with the arguments of ``commands`` (default: every
    subcommand); the other subcommands are listed with their help line only."""
    parser = _Parser(
        prog="preshape",
        description="Intention-based scaled teleoperation: synthesis, ingest, replay, analysis.",
        epilog="Exit codes: 0 success, 1 the command ran and failed (bad content in an input, "
        "a failed trial), 2 a usage error (a bad or missing option, an input path that does "
        "not exist, an output folder that is refused). See docs/cli.md.",
    )
    parser.add_argument("--version", action="version", version=f"preshape {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    subparsers: dict[str, argparse.ArgumentParser] = {}
    for name, entry in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=entry.help, description=entry.help)
        subparsers[name] = p
        if commands is not None and name not in commands:
            continue
        try:
            module = importlib.import_module(entry.module)
        except ModuleNotFoundError as exc:
            if exc.name is None or not entry.module.startswith(exc.name):
                raise
            p.set_defaults(_missing=entry.module)
            continue
        module.add_arguments(p)
        if entry.progress:
            _add_quiet(p)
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


def _run_quietly(args: argparse.Namespace) -> int:
    """Run the command with its stdout held back; shown only when it fails (``--quiet``)."""
    held = io.StringIO()
    with contextlib.redirect_stdout(held):
        code = int(args._run(args) or 0)
    if code != 0:
        sys.stdout.write(held.getvalue())
    return code


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: TextIO | None = None,
    line: str | None = None,
) -> None:
    """Show a warning as :func:`warnings.showwarning` does, what it quotes made visible
    (:func:`preshape.text.for_terminal`, line by line): a name from a log quoted by a library
    (matplotlib's "Glyph 27 (\\x1b) missing") never reaches the terminal raw."""
    from preshape.text import for_terminal

    text = warnings.formatwarning(message, category, filename, lineno, line)
    stream = sys.stderr if file is None else file
    with contextlib.suppress(OSError, ValueError):  # as the standard one: a closed stream
        stream.write("\n".join(for_terminal(part) for part in text.split("\n")))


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
    sub = _Parser.subparsers[args.command]
    args._parser = sub  # for check_inputs
    before = os.environ.get("TQDM_DISABLE")
    silent = bool(getattr(args, "quiet", False))  # the user's --quiet (not a pipe's)
    _progress_switches(args)
    shown = warnings.showwarning
    warnings.showwarning = _show_warning  # the command's warnings only, not on import
    try:
        return _run_quietly(args) if silent else int(args._run(args) or 0)
    except UsageError as exc:  # check_inputs: a path that does not exist
        sub.print_usage(sys.stderr)
        print(f"{sub.prog}: error: {exc}", file=sys.stderr)
        return 2
    finally:  # in-process callers (tests) get their environment back
        warnings.showwarning = shown
        if before is None:
            os.environ.pop("TQDM_DISABLE", None)
        else:
            os.environ["TQDM_DISABLE"] = before


if __name__ == "__main__":
    sys.exit(main())
