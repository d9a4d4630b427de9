"""Benchmark the memory-page tuning (``PRESHAPE_HUGEPAGES``, ``preshape.pages``) on this host.

The tuning (numpy's huge-page advice off, Arrow's system allocator) was made on a host where
first touches of fresh memory were slow; whether it helps depends on the kernel and the host, so
this measures it where it runs. Each figure is the ``preshape`` command in a fresh process (the
setting is read when numpy is imported), the smoke study (32 trials, 62 k frames at 450 Hz):

- ``synth``: ``preshape synth --study smoke`` (closed-loop simulation, recording as MCAP);
- ``replay``: ``preshape replay --all`` of those logs' tables with the model trained on them;
- ``touch``: fresh 64 MB numpy arrays written once each (the page faults alone).

Each is run ``ROUNDS`` times with the advice on (numpy's and Arrow's defaults, the baseline) and
off (the tuning), in alternating order so that a change of the machine's load falls on both, and
reported as the median wall time, the median CPU time (user + system) and minor page faults,
with the ratio default / tuned (above 1: the tuning wins). The first round of each command is
not counted: it also compiles (numba's cache) and warms the page cache.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from preshape.pages import ARROW_ENV, HUGEPAGES_ENV, NUMPY_ENV

ROUNDS = 5
CHOICES = ("on", "off")
TOUCH = """
import time, numpy as np
t0 = time.perf_counter()
for _ in range(40):
    a = np.empty(8 << 20)  # 64 MB, fresh pages each time
    a[::512] = 1.0  # one write per 4 kB page
    del a
print(time.perf_counter() - t0)
"""


def _env(choice: str) -> dict[str, str]:
    """The environment of a run: the choice alone decides (no inherited numpy/Arrow switch)."""
    env = {k: v for k, v in os.environ.items() if k not in (NUMPY_ENV, ARROW_ENV)}
    env[HUGEPAGES_ENV] = choice
    env["TQDM_DISABLE"] = "1"
    return env


def _run(argv: list[str], choice: str) -> tuple[float, float, int]:
    """(wall s, CPU s, minor page faults) of one fresh process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        argv, env=_env(choice), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
    if proc.returncode != 0:
        raise SystemExit(f"bench_pages: {' '.join(argv[2:4])} failed ({proc.returncode}): {err}")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_minflt


def _preshape(*args: str) -> list[str]:
    return [sys.executable, "-m", "preshape", *args]


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="bench-pages-") as tmp:
        root = Path(tmp)
        raw, tables, model = root / "raw", root / "tables", root / "hmm.json"
        # the replay's inputs, made once with the defaults
        _run(_preshape("synth", "--study", "smoke", "--out", str(raw)), "on")
        _run(_preshape("ingest", str(raw), "--out", str(tables), "--study", "smoke"), "on")
        _run(_preshape("train", "--tables", str(tables), "--out", str(model)), "on")
        commands = {
            "synth": lambda out: _preshape("synth", "--study", "smoke", "--out", out),
            "replay": lambda out: _preshape(
                "replay", "--all", "--tables", str(tables), "--model", str(model), "--out", out
            ),
            "touch": lambda out: [sys.executable, "-c", TOUCH],
        }
        figures: dict[tuple[str, str], list[tuple[float, float, int]]] = {}
        for r in range(ROUNDS + 1):
            order = CHOICES if r % 2 == 0 else CHOICES[::-1]
            for name, argv in commands.items():
                for choice in order:
                    figure = _run(argv(str(root / f"{name}-{choice}-{r}")), choice)
                    if r:  # round 0 compiles and warms up
                        figures.setdefault((name, choice), []).append(figure)
    print(f"bench: pages_host = {os.cpu_count()} CPUs, {_thp()}")
    for name in commands:
        med = {
            c: [statistics.median(x[i] for x in figures[name, c]) for i in range(3)]
            for c in CHOICES
        }
        for c, label in (("on", "default (baseline)"), ("off", "tuned")):
            wall, cpu, faults = med[c]
            print(
                f"bench: pages_{name}_{c} = {wall:.2f} s wall, {cpu:.2f} s CPU, "
                f"{faults:.0f} minor faults ({label}, median of {ROUNDS})"
            )
        print(
            f"bench: pages_{name}_default_vs_tuned = {med['on'][0] / med['off'][0]:.2f} x wall, "
            f"{med['on'][1] / med['off'][1]:.2f} x CPU (above 1: the tuning wins)"
        )


def _thp() -> str:
    """The kernel's transparent huge page settings (what the advice meets)."""
    base = Path("/sys/kernel/mm/transparent_hugepage")
    try:
        enabled = (base / "enabled").read_text().strip()
        defrag = (base / "defrag").read_text().strip()
    except OSError:
        return "no transparent huge pages"
    return f"THP enabled {enabled}, defrag {defrag}"


if __name__ == "__main__":
    main()
