"""``preshape ingest PATH... --out DIR``: logs into tidy trial tables.

Prints a one-line summary, above it one line per log that was not read completely (status,
trials, what went wrong) with the topics whose counts read differ from the counts declared or
that carry quality flags; ``--verbose`` lists every log. The
full report is ``<out>/ingest_report.parquet``. Exit codes (``preshape.cli``'s rule): 0 when
every log was ingested completely; 1 when some log was not (the tables hold the others) or no
log at all was found under the paths given (then nothing is written); 2, before anything is
read or written, for a path that does not exist (a mistyped folder), a pattern matching
nothing, a table folder that is refused, a bad topic map or a bad limit in the environment
(e.g. ``PRESHAPE_MAX_CHUNK_BYTES=abc``). ``--workers N`` reads N logs at
once in worker processes, ``--scheduler ADDR`` on an existing Dask cluster; the tables are the
same whatever the executor and the worker count.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from preshape.cli import worker_count
from preshape.executors import EXECUTORS
from preshape.ingest.errors import IngestError
from preshape.text import for_terminal

if TYPE_CHECKING:
    from preshape.ingest.run import FileOutcome, IngestSummary

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape ingest``."""
    parser.add_argument("paths", nargs="+", help="log files, folders (walked) or glob patterns")
    parser.add_argument(
        "--out",
        required=True,
        help="table folder to write (trials, frames, ...; make's data/tables/<study>)",
    )
    parser.add_argument(
        "--topic-map",
        default="default",
        help="built-in map (default, geomagic, omni_common, phantom_omni) or a TOML file",
    )
    parser.add_argument("--strict", action="store_true", help="any log not fully ingested is fatal")
    parser.add_argument(
        "--study", default=None, help="study name for logs whose metadata names none"
    )
    parser.add_argument("--verbose", action="store_true", help="one line per log, also the ok ones")
    parser.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=None,
        help="how logs are read (default: processes with --workers > 1, dask with --scheduler)",
    )
    parser.add_argument(
        "--workers", type=worker_count, default=None, help="logs read at once (worker processes)"
    )
    parser.add_argument(
        "--scheduler",
        default=None,
        help="Dask scheduler address (tcp://HOST:PORT); its workers must see the logs and --out",
    )


def run(args: argparse.Namespace) -> int:
    """Run the ingest; return the exit code."""
    from preshape.ingest.limits import check_environment
    from preshape.ingest.run import ingest_paths
    from preshape.ingest.topicmap import load_topic_map
    from preshape.io import OutputPathError, check_output_dir

    try:  # bad options, the environment's limits among them, before any log is read
        check_environment()
        topic_map = load_topic_map(args.topic_map)
        _check_paths(args.paths)
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise IngestError(f"{out}: cannot create the table folder (it is a file)")
        check_output_dir(out, "ingest-tables", in_place=True)
    except (IngestError, OutputPathError) as exc:
        print(f"preshape ingest: {for_terminal(str(exc))}", file=sys.stderr)
        return 2
    found = _found_logs(args.paths)
    if found is not None:  # no log at all: the tables would be empty, and train's error a riddle
        print(f"preshape ingest: {for_terminal(found)}", file=sys.stderr)
        return 1
    try:
        summary = ingest_paths(
            args.paths,
            args.out,
            topic_map,
            strict=args.strict,
            study=args.study,
            progress=not args.quiet,
            executor=args.executor,
            workers=args.workers,
            scheduler=args.scheduler,
        )
    except OutputPathError as exc:  # the table folder refused (a link, a lock): a usage error
        print(f"preshape ingest: {for_terminal(str(exc))}", file=sys.stderr)
        return 2
    except IngestError as exc:
        print(f"preshape ingest: {for_terminal(str(exc))}", file=sys.stderr)
        return 1
    _print_summary(summary, topic_map.name, verbose=args.verbose)
    unused = _unused_windows(args.paths, {f.file for f in summary.files})
    for line in unused:  # labels that cut no trial: never silently
        print(f"preshape ingest: {for_terminal(line)}", file=sys.stderr)
    return 0 if summary.all_ingested and not unused else 1


def _unused_windows(paths: list[str], logs: set[str]) -> list[str]:
    """The rows of a given folder's ``trials.csv`` that name a log ingest did not find (a
    mistyped name cuts no trial: said, and the exit is 1). A CSV that cannot be read is said
    by each log it labels already."""
    from preshape.ingest.labels import LABELS_FILE, read_windows

    lines = []
    for folder in (Path(p) for p in paths):
        csv_path = folder / LABELS_FILE
        if not (folder.is_dir() and csv_path.is_file()):
            continue
        try:
            windows = read_windows(csv_path)
        except IngestError:
            continue
        for log, rows in sorted(windows.items()):
            if log not in logs:
                lines.append(
                    f"{csv_path}, row {rows[0].line}: log {log!r} is not among the logs read "
                    f"({len(rows)} trial window(s) cut nothing)"
                )
    return lines


def _check_paths(paths: list[str]) -> None:
    """Every path given exists, and every pattern matches something (a usage error if not).

    Raises:
        IngestError: naming the paths that name nothing.
    """
    missing = [
        p for p in paths
        if not os.path.lexists(p) and not (glob.has_magic(p) and glob.glob(p))
    ]  # fmt: skip
    if missing:
        what = "no file or folder matches" if len(missing) == 1 else "no files or folders match"
        raise IngestError(f"{what} {', '.join(map(repr, missing))} (nothing was read or written)")


def _found_logs(paths: list[str]) -> str | None:
    """``None`` when the paths hold at least one log, else why not (what was found instead)."""
    from preshape.ingest.detect import discover

    sources, problems = discover(list(paths))
    if sources:
        return None
    shown = "; ".join(p.message for p in problems[:5])
    more = f"; and {len(problems) - 5} more" if len(problems) > 5 else ""
    return (
        f"no logs found under {', '.join(paths)} (MCAP, rosbag 1, rosbag 2 sqlite3 / MCAP "
        f"folders){': ' + shown + more if problems else ''}; nothing was written"
    )


def _log_line(f: FileOutcome, status: str, cached: bool) -> str:
    """One log's line: status, name, trials, ``unchanged, cached`` when not read again, and
    the error (without the file's name when it starts with it)."""
    line = f"  {status:<8} {f.file}  trials={f.n_trials}"
    if cached:
        line += "  (unchanged, cached)"
    if f.error:
        head, sep, rest = f.error.partition(": ")
        named = sep and (head == f.file or head.endswith(f"/{f.file}"))
        line += f"  {rest if named else f.error}"
    return line


def _print_summary(summary: IngestSummary, map_name: str, *, verbose: bool) -> None:
    """A line per log not read completely (or every log with ``verbose``), then the counts.

    A log whose part was reused (``skipped`` in the report: its bytes, the topic map and the
    options are unchanged) is counted by the status it was ingested with, and the summary says
    how many were unchanged, so a re-ingest reads as "nothing changed", not "skipped".
    """
    counts: dict[str, int] = {}
    n_cached = 0
    for f in summary.files:
        cached = f.status == "skipped"
        status = (f.cached_status or "cached") if cached else f.status
        n_cached += cached
        counts[status] = counts.get(status, 0) + 1
        if status == "ok" and not f.topic_lines and not verbose:
            continue  # issue 13: the summary line counts them
        print(for_terminal(_log_line(f, status, cached)))  # names from logs, made visible
        for topic_line in f.topic_lines:
            print(f"           {for_terminal(topic_line)}")
    detail = ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
    if n_cached:
        detail += f"; {n_cached} unchanged, cached"
    print(
        f"ingest: {len(summary.files)} logs ({detail}), {summary.n_trials} trials, "
        f"{summary.n_frames} frames -> {for_terminal(str(summary.out))} "
        f"(topic map {for_terminal(map_name)})"
    )
