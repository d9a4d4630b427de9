"""``preshape trials --tables DIR``: the trial ids of ingested tables, with task and mode.

One line per trial (id, phase, subject, task, mode, duration, completed), so an id can be
copied into ``preshape replay TRIAL`` or ``make replay-trial TRIAL=...``; ``--phase`` keeps
some phases. Tasks are shown as "plate → knob".
"""

from __future__ import annotations

import argparse
import math
import sys

from preshape.cli import check_inputs, input_path
from preshape.text import for_terminal

__all__ = ["add_arguments", "run"]

_COLUMNS = ("trial_id", "phase", "subject", "task", "mode", "duration_s", "completed")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape trials``."""
    parser.add_argument(
        "--tables", required=True, type=input_path, help="ingested tables folder (ingest's --out)"
    )
    parser.add_argument(
        "--phase", default=None, help="comma-separated phases to list (train,test,compare)"
    )


def _task(task: object) -> str:
    text = "" if task is None else for_terminal(str(task))  # names from logs, made visible
    start, sep, final = text.partition("_to_")
    return f"{start} → {final}" if sep and start and final else (text or "-")


def _cell(value: object) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.2f} s"
    return for_terminal(str(value))


def run(args: argparse.Namespace) -> int:
    """Print the trials; exit 2 for a folder that does not exist, 1 when the tables in it
    cannot be read."""
    import pyarrow.parquet as pq

    check_inputs(args)
    path = args.tables / "trials.parquet"
    try:
        schema = pq.read_schema(path)
        table = pq.read_table(path, columns=[c for c in _COLUMNS if c in schema.names])
    except (OSError, ValueError) as exc:
        reason = "not found (run `preshape ingest` first)" if not path.is_file() else str(exc)
        print(f"preshape trials: {for_terminal(f'{path}: {reason}')}", file=sys.stderr)
        return 1
    rows = table.to_pylist()
    if args.phase:
        keep = {p.strip() for p in args.phase.split(",")}
        rows = [r for r in rows if r.get("phase") in keep]
    header = ["trial", "phase", "subject", "task", "mode", "duration", "completed"]
    lines = [
        [_cell(r.get("trial_id")), _cell(r.get("phase")), _cell(r.get("subject")),
         _task(r.get("task")), _cell(r.get("mode")), _cell(r.get("duration_s")),
         _cell(r.get("completed"))]
        for r in sorted(rows, key=lambda r: str(r.get("trial_id")))
    ]  # fmt: skip
    widths = [max(len(h), *(len(x[i]) for x in lines)) if lines else len(h) for i, h in
              enumerate(header)]  # fmt: skip
    print("  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)).rstrip())
    for x in lines:
        print("  ".join(c.ljust(w) for c, w in zip(x, widths, strict=True)).rstrip())
    print(f"{len(lines)} trials in {for_terminal(str(path))}", file=sys.stderr)
    return 0
