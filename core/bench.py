"""``preshape bench``: run the scripts in ``bench/`` (speed and memory goals; never tests).

Each script prints lines ``bench: <name> = <value> <unit>`` with a ratio against a baseline it
measures in the same run. This command runs them one after another in fresh interpreters (so
one benchmark's memory cannot inflate the next one's peak) and stops at the first failure.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

__all__ = ["add_arguments", "run"]


def _bench_dir() -> Path:
    return Path(__file__).resolve().parent.parent / "bench"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``preshape bench``."""
    parser.add_argument(
        "names", nargs="*", help="benchmarks to run (e.g. model replay); all if none"
    )
    parser.add_argument("--list", action="store_true", help="list the benchmarks and exit")


def run(args: argparse.Namespace) -> int:
    """Run the selected benchmarks; return non-zero if one fails."""
    scripts = sorted(_bench_dir().glob("bench_*.py"))
    available = {s.stem.removeprefix("bench_"): s for s in scripts}
    if args.list:
        for name in available:
            print(name)
        return 0
    unknown = [n for n in args.names if n not in available]
    if unknown:
        print(
            f"preshape bench: unknown benchmark(s) {unknown}; available: {sorted(available)}",
            file=sys.stderr,
        )
        return 2
    chosen = [available[n] for n in args.names] if args.names else list(available.values())
    for script in chosen:
        print(f"== {script.name}", flush=True)
        result = subprocess.run([sys.executable, str(script)], check=False)
        if result.returncode != 0:
            print(
                f"preshape bench: {script.name} failed with exit code {result.returncode}",
                file=sys.stderr,
            )
            return result.returncode
    return 0
