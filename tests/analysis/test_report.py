"""``preshape report``: figures exist and are byte-reproducible, the report is self-contained,
says when subjects are simulated, and takes every number from stats.json."""

from __future__ import annotations

import ast
import json
import re
import shutil
from pathlib import Path

import pytest

from preshape.analysis.report import fmt_p, fmt_t
from preshape.cli import main
from tests.analysis.fixtures import random_study_specs, write_study

REPO = Path(__file__).resolve().parents[2]


def _pipeline(root: Path, seed: int | None = 7) -> Path:
    w = write_study(root, random_study_specs(n_subjects=3, n_compare=2), seed=seed)
    out = root / "reports"
    common = ["--tables", str(w.tables), "--replay", str(w.replay), "--out", str(out)]
    assert main(["analyze", *common, "--no-progress"]) == 0
    assert main(["report", "--figures-only", *common]) == 0
    assert main(["report", "--no-figures", *common]) == 0
    return out


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _pipeline(tmp_path_factory.mktemp("report"))


def test_every_figure_file_exists_and_is_not_empty(report: Path) -> None:
    manifest = json.loads((report / "figures" / "figures.json").read_text())["figures"]
    names = [f["name"] for f in manifest]
    assert names[:5] == [
        "fig6_frames_to_detection", "fig7_knob", "fig8_plate", "fig9_plate_to_knob",
        "fig10_knob_to_plate",
    ]  # fmt: skip
    assert {"forest_savings", "recognition_over_time", "example_trial"} <= set(names)
    for f in manifest:
        assert (
            "error bars" in f["caption"]
            or "No error bars" in f["caption"]
            or (f["name"] in {"forest_savings", "example_trial"})
        )
        for file in f["files"]:
            path = report / "figures" / file
            assert path.stat().st_size > 1000
        assert {Path(x).suffix for x in f["files"]} == {".png", ".pdf"}
    assert (report / "figures" / "fig6_frames_to_detection.png").read_bytes()[:8] == (
        b"\x89PNG\r\n\x1a\n"
    )
    assert (report / "figures" / "fig7_knob.pdf").read_bytes()[:5] == b"%PDF-"


def test_within_subject_figures_say_cousineau_morey(report: Path) -> None:
    manifest = json.loads((report / "figures" / "figures.json").read_text())["figures"]
    for f in manifest:
        if re.match(r"fig([7-9]|10)_", f["name"]):
            assert "Cousineau–Morey" in f["caption"]


def test_figures_are_byte_identical_on_a_second_run(report: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    shutil.copytree(report, again)
    shutil.rmtree(again / "figures")
    replay = report.parent / "replay"
    tables = report.parent / "tables"
    argv = ["report", "--tables", str(tables), "--replay", str(replay), "--out", str(again)]
    assert main(argv) == 0
    for f in sorted((report / "figures").iterdir()):
        assert (again / "figures" / f.name).read_bytes() == f.read_bytes(), f.name
    assert (again / "report.html").read_bytes() == (report / "report.html").read_bytes()


def test_html_is_self_contained(report: Path) -> None:
    page = (report / "report.html").read_text()
    assert "http://" not in page
    assert "https://" not in page
    srcs = re.findall(r'src="([^"]*)"', page)
    assert srcs
    assert all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "<link" not in page
    assert "<script" not in page


def test_synthetic_study_says_so_on_top(report: Path, tmp_path: Path) -> None:
    md = (report / "report.md").read_text()
    head = md.split("## ")[0]
    assert "simulated" in head
    real = _pipeline(tmp_path, seed=None)
    assert "simulated" not in (real / "report.md").read_text().split("## ")[0]


def test_side_by_side_table_has_the_papers_column_and_this_runs(report: Path) -> None:
    stats = json.loads((report / "stats.json").read_text())
    md = (report / "report.md").read_text()
    section = md.split("## Time savings")[1].split("\n## ")[0]
    rows = {r.split("|")[1].strip(): r for r in section.splitlines() if r.startswith("| ")}
    sv = stats["completion"]["primary"]["savings"]
    for task, paper in {"knob": 45, "plate": 34, "plate_to_knob": 25, "knob_to_plate": 39}.items():
        cells = [c.strip() for c in rows[task].split("|")[1:-1]]
        assert cells[1] == f"{paper} %"
        assert cells[2] == f"{100 * sv['per_task'][task]['mean']:.1f} %"
    overall = [c.strip() for c in rows["overall (unweighted mean of tasks)"].split("|")[1:-1]]
    assert overall[1] == "36 %"
    assert overall[2] == f"{100 * sv['overall']['mean']:.1f} %"


def test_every_number_comes_from_stats_json(report: Path, tmp_path: Path) -> None:
    # Change numbers in stats.json only; the re-rendered report must show the changed values.
    out = tmp_path / "edited"
    shutil.copytree(report, out)
    stats = json.loads((out / "stats.json").read_text())
    stats["completion"]["primary"]["savings"]["per_task"]["knob"]["mean"] = 0.98765
    stats["completion"]["primary"]["paired_t"]["plate"]["t"] = -12.3456
    stats["completion"]["primary"]["paired_t"]["plate"]["d_z"] = -7.891
    (out / "stats.json").write_text(json.dumps(stats))
    tables, replay = report.parent / "tables", report.parent / "replay"
    argv = ["report", "--no-figures", "--tables", str(tables), "--replay", str(replay)]
    assert main([*argv, "--out", str(out)]) == 0
    md = (out / "report.md").read_text()
    assert "98.8 %" in md
    assert "t(2) = -12.35" in md
    assert "d_z = -7.89" in md


def test_the_papers_numbers_are_never_used_in_a_computation() -> None:
    # Only the report module may import the paper's reported values (for its own column).
    for path in sorted((REPO / "analysis").glob("*.py")):
        tree = ast.parse(path.read_text())
        imported = (
            {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
            | {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
            | {
                f"{n.module}.{a.name}"
                for n in ast.walk(tree)
                if isinstance(n, ast.ImportFrom) and n.module
                for a in n.names
            }
        )
        if "preshape.analysis.paper_reported" in imported:
            assert path.name == "report.py", path


def test_report_needs_stats_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    w = write_study(tmp_path, random_study_specs(n_subjects=2, n_compare=2))
    argv = ["report", "--tables", str(w.tables), "--replay", str(w.replay)]
    assert main([*argv, "--out", str(tmp_path / "empty")]) == 1
    assert "stats.json" in capsys.readouterr().err


def test_apa_formatting() -> None:
    assert fmt_p(0.0625) == "p = .063"
    assert fmt_p(0.0004) == "p < .001"
    assert fmt_p(0.2) == "p = .200"
    assert fmt_p(None) == "p = n/a"
    assert fmt_t(-4.4567, 4) == "t(4) = -4.46"
