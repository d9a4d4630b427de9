"""The sweep report shows what its spec and tables call things literally (issue 29)."""

from __future__ import annotations

import json
from pathlib import Path

from preshape.sweeps.report import write_sweep_report
from tests.sweeps.test_report import _make


def test_a_hostile_study_name_is_text_in_the_sweep_report(tmp_path: Path) -> None:
    """Issue 29 class 23: report.md carried raw HTML and headings injected by names; its
    points.csv holds no cell a spreadsheet would run."""
    sweep = tmp_path / "sweep"
    _make(sweep)
    manifest = json.loads((sweep / "sweep.json").read_text())
    manifest["study"] = "<script>alert(1)</script>\n# Injected [x](javascript:alert(1))"
    (sweep / "sweep.json").write_text(json.dumps(manifest))
    report = write_sweep_report(sweep, tmp_path / "rep")
    md = report.read_text()
    assert "<script>" not in md
    assert not [line for line in md.splitlines() if line.startswith("# Injected")]
    assert "&lt;script>alert(1)&lt;/script>\\\\x0a# Injected \\[x\\](javascript:alert(1))" in md
    cells = (tmp_path / "rep" / "tables" / "points.csv").read_text().split(",")
    assert not [c for c in cells if c[:1] in ("=", "+", "@")]
