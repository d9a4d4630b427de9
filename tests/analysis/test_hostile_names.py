"""Issue 12, end to end: configuration and task names come from logs (untrusted), and the
report's figure and table files are named after them. Whatever a log calls its configurations,
every file ``analyze`` and ``report`` write stays inside the report folder."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from preshape.cli import main
from tests.analysis.fixtures import random_study_specs, write_study

NAME_COLUMNS = ("target", "change_to", "task", "name")


def _rename(tables: Path, old: str, new: str) -> None:
    """Rename configuration ``old`` in every table (its name inside task names too)."""
    for path in tables.glob("*.parquet"):
        df = pd.read_parquet(path)
        for col in NAME_COLUMNS:
            if col in df.columns and not pd.api.types.is_numeric_dtype(df[col]):
                df[col] = df[col].map(lambda v: v.replace(old, new) if isinstance(v, str) else v)
        df.to_parquet(path, index=False)


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


def test_names_from_logs_never_place_a_file_outside_the_report(tmp_path: Path) -> None:
    """A traversal and an absolute path as configuration names (so in every task name)."""
    root = tmp_path / "study"
    w = write_study(root, random_study_specs(n_subjects=2, n_compare=2))
    for old, evil in (("knob", "../../escape"), ("plate", "/tmp/abs")):
        _rename(w.tables, old, evil)
        _rename(w.replay, old, evil)
    names = set(pd.read_parquet(w.tables / "configurations.parquet")["name"])
    assert names == {"../../escape", "/tmp/abs"}
    out = root / "reports"
    common = ["--tables", str(w.tables), "--replay", str(w.replay), "--out", str(out)]
    before = _files(tmp_path)
    assert main(["analyze", *common, "--no-progress"]) == 0
    assert main(["report", *common, "--trials", "none"]) == 0
    written = _files(tmp_path) - before
    report = out
    assert written
    outside = [p for p in written if not p.resolve().is_relative_to(out.resolve())]
    assert outside == []
    # the per-task figures exist, under names made safe, and the page links inside its folder
    assert len(list((report / "figures").glob("fig*.png"))) >= 4
    html = (report / "report.html").read_text(encoding="utf-8")
    assert 'src="/' not in html
    assert 'src="../' not in html
