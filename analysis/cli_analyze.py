"""``preshape analyze``: the estimands and statistics of a replay run (:mod:`analysis.analyze`)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from preshape.analysis.errors import AnalysisError
from preshape.cli import check_inputs, input_path
from preshape.io import OutputPathError, check_output_dir, output_dir, require_complete
from preshape.text import for_terminal

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape analyze``."""
    parser.add_argument("--tables", required=True, type=input_path, help="ingested tables folder")
    parser.add_argument(
        "--replay",
        type=input_path,
        default=None,
        help="replay run folder (without one: the report of what the tables alone allow)",
    )
    parser.add_argument(
        "--out",
        required=True,
        type=Path,
        help="report folder to write stats.json and the CSVs into (make's reports/<study>)",
    )
    parser.add_argument(
        "--model",
        type=input_path,
        default=None,
        help="the model file the replay used; its training report is folded into stats.json",
    )


def run(args: argparse.Namespace) -> int:
    """Run the analysis; print a one-line summary."""
    from preshape.analysis.analyze import analyze

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:  # before reading: a refused --out is a usage error (exit 2), named first
        check_output_dir(args.out, "analysis-report", in_place=True)
    except OutputPathError as exc:
        print(f"preshape analyze: {for_terminal(str(exc))}", file=sys.stderr)
        return 2
    check_inputs(args)
    try:
        # only complete tables and a complete replay run are read (never a killed run's mix)
        require_complete(args.tables, "ingest-tables")
        if args.replay is not None:
            require_complete(args.replay, "replay-run")
        # a folder preshape did not make is refused; two runs into one folder take turns; the
        # report folder's manifest says incomplete until stats.json and every CSV are written
        with output_dir(args.out, "analysis-report"):
            if _partial(args):  # a lab's own logs without what the study's analysis needs
                return 0
            stats = analyze(
                args.tables,
                args.replay,
                args.out,
                model_path=args.model,
                progress=not args.quiet,
            )
    except (AnalysisError, OutputPathError) as exc:
        print(f"preshape analyze: {for_terminal(str(exc))}", file=sys.stderr)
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
        + f", random effects: {mm.get('random_effects')}) -> "
        + for_terminal(str(args.out / "stats.json"))
    )
    for line in left_out_lines(stats):
        print(f"analyze: {line}")
    return 0


def _partial(args: argparse.Namespace) -> bool:
    """When the tables (and the replay) cannot give the study's analysis (no comparison trials
    with modes, no replay: :mod:`analysis.coverage`), write what they can give
    (:func:`analysis.partial.analyze_partial`), say what is missing, and return True."""
    from preshape.analysis.partial import analyze_partial, is_partial

    if not is_partial(args.tables, args.replay):
        return False
    stats = analyze_partial(args.tables, args.replay, args.out, model_path=args.model)
    missing = [c for c in stats["coverage"] if not c["computable"]]
    done = [c["name"] for c in stats["coverage"] if c["computable"]]
    print(
        f"analyze: what these logs allow ({', '.join(done) or 'nothing'}) -> "
        + for_terminal(str(args.out / "stats.json"))
    )
    for c in missing:
        print(for_terminal(f"analyze: not computed: {c['name']}: needs {'; '.join(c['needs'])}"))
    return True


def left_out_lines(stats: dict[str, Any]) -> list[str]:
    """What the analysis left out, one terminal line each (names from logs made visible):
    trials whose phase, mode, start kind or target is not one of the study's, and the
    trials of the tables the replay lacks (issue 29: never silently)."""
    lines = []
    odd = stats.get("out_of_design_trials") or []
    if odd:
        what = "; ".join(f"{r['trial_id']} ({r['field']} {r['value']!r})" for r in odd[:5])
        more = f"; and {len(odd) - 5} more" if len(odd) > 5 else ""
        lines.append(
            f"left out {len({r['trial_id'] for r in odd})} trial(s) whose phase, mode, start "
            f"kind or target is not one of the study's: {what}{more}"
        )
    cov = stats.get("replay_coverage") or {}
    if cov.get("n_trials_missing"):
        per = ", ".join(f"{n} {p}" for p, n in sorted(cov["missing_per_phase"].items()))
        lines.append(
            f"the replay holds {cov['n_trials_replayed']} of the tables' "
            f"{cov['n_trials_in_tables']} trials (missing: {per}); replay-based estimands use "
            "only those"
        )
    return [for_terminal(line) for line in lines]
