"""Reports shared by the analysis tests: drawing every figure is the costly part, so each kind
of report is made once per test session and read by every test that only reads it."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from preshape.cli import main
from tests.analysis.fixtures import random_study_specs, write_study


def build_report(root: Path, seed: int | None = 7) -> Path:
    """analyze + figures + report on a small written study (``seed=None``: recordings of people)."""
    w = write_study(root, random_study_specs(n_subjects=3, n_compare=2), seed=seed)
    out = root / "reports"
    common = ["--tables", str(w.tables), "--replay", str(w.replay), "--out", str(out)]
    assert main(["analyze", *common, "--no-progress"]) == 0
    assert main(["report", "--figures-only", *common]) == 0
    assert main(["report", "--no-figures", *common]) == 0
    return out


@pytest.fixture(scope="session")
def synthetic_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The report of a simulated study (read only: copy it before changing anything)."""
    return build_report(tmp_path_factory.mktemp("report"))


@pytest.fixture(scope="session")
def human_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The report of the same design as recordings of people (no seeds; read only)."""
    return build_report(tmp_path_factory.mktemp("report-human"), seed=None)


def copy_report(report: Path, to: Path) -> Path:
    """A private copy of a shared report, with its tables and replay beside it."""
    shutil.copytree(report.parent, to)
    return to / report.name
