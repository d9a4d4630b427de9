"""Reports shared by the analysis tests: drawing every figure is the costly part, so each kind
of report is made once per test session and read by every test that only reads it."""

from __future__ import annotations

import fcntl
import os
import shutil
from pathlib import Path

import pytest

from preshape.cli import main
from tests.analysis.fixtures import random_study_specs, write_study


def build_report(root: Path, seed: int | None = 7, trials: str = "default") -> Path:
    """analyze + figures + report on a small written study (``seed=None``: recordings of people;
    ``trials``: the single-trial figures, as ``preshape report --trials``)."""
    w = write_study(root, random_study_specs(n_subjects=3, n_compare=2), seed=seed)
    out = root / "reports"
    common = ["--tables", str(w.tables), "--replay", str(w.replay), "--out", str(out)]
    assert main(["analyze", *common, "--no-progress"]) == 0
    assert main(["report", "--figures-only", "--trials", trials, *common]) == 0
    assert main(["report", "--no-figures", *common]) == 0
    return out


def _built_once(
    tmp_path_factory: pytest.TempPathFactory, name: str, seed: int | None, trials: str = "default"
) -> Path:
    """``build_report`` once per test run, shared by every pytest-xdist worker.

    The workers share the parent of their base temporary folders: the first to ask builds
    the report there under a file lock, and the others wait for it and read it (the recipe
    of pytest-xdist's documentation). Without xdist the folder is the session's own.
    """
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    root, done = shared / f"shared-{name}", shared / f"shared-{name}.done"
    with open(shared / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not done.exists():
                shutil.rmtree(root, ignore_errors=True)  # a build that failed half way
                root.mkdir()
                build_report(root, seed=seed, trials=trials)
                done.touch()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return root / "reports"


@pytest.fixture(scope="session")
def synthetic_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The report of a simulated study (read only: copy it before changing anything)."""
    return _built_once(tmp_path_factory, "report", seed=7)


@pytest.fixture(scope="session")
def human_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The report of the same design as recordings of people (no seeds; read only), without
    single-trial figures: its tests read the page and the study figures."""
    return _built_once(tmp_path_factory, "report-human", seed=None, trials="none")


def copy_report(report: Path, to: Path) -> Path:
    """A private copy of a shared report, with its tables and replay beside it."""
    shutil.copytree(report.parent, to)
    return to / report.name
