"""``preshape report``: figures exist and are byte-reproducible, the report is self-contained,
says when subjects are simulated, and takes every number from stats.json."""

from __future__ import annotations

import ast
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from preshape.analysis.figures import select_trials, trial_figure_name
from preshape.analysis.report import fmt_p, fmt_t
from preshape.cli import main
from preshape.io import seal
from tests.analysis.conftest import copy_report
from tests.analysis.fixtures import random_study_specs, write_study

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def report(synthetic_report: Path) -> Path:
    return synthetic_report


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
    """Every study figure and two of the single-trial figures (one code path drawing each of
    them; the first run drew them all), drawn again from the same inputs, now by two
    processes (the trial figures handed to a worker process, ``--workers 2``)."""
    again = tmp_path / "again"
    shutil.copytree(report, again)
    shutil.rmtree(again / "figures")
    replay = report.parent / "replay"
    tables = report.parent / "tables"
    stats = json.loads((report / "stats.json").read_text())
    ids = select_trials(stats, report, "default")[:2]
    assert len(ids) == 2
    argv = ["report", "--tables", str(tables), "--replay", str(replay), "--out", str(again)]
    assert main([*argv, "--trials", ",".join(ids), "--workers", "2"]) == 0
    files = sorted(f for f in (report / "figures").rglob("*") if f.is_file())
    files = [f for f in files if f.parent.name != "trials" or f.name in map(trial_figure_name, ids)]
    assert sum(f.parent.name == "trials" for f in files) == 2
    for f in files:
        rel = f.relative_to(report)
        assert (again / rel).read_bytes() == f.read_bytes(), rel
    # the page, from the same figures (the first run's trial figures put back), is the same too
    shutil.rmtree(again / "figures" / "trials")
    shutil.copytree(report / "figures" / "trials", again / "figures" / "trials")
    assert main([*argv, "--no-figures"]) == 0
    assert (again / "report.html").read_bytes() == (report / "report.html").read_bytes()


def test_html_is_self_contained(report: Path) -> None:
    page = (report / "report.html").read_text()
    assert "http://" not in page
    assert "https://" not in page
    srcs = re.findall(r'src="([^"]*)"', page)
    assert srcs
    assert all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "<link" not in page
    # one inline script (the table's sorting and filtering), nothing loaded from elsewhere
    assert page.count("<script") == 1
    assert "<script>" in page
    # links are relative paths inside the report folder, or anchors in the page
    for href in re.findall(r'href="([^"]*)"', page):
        assert href.startswith("#") or (report / href).is_file(), href


def test_synthetic_study_says_so_on_top(report: Path, human_report: Path) -> None:
    md = (report / "report.md").read_text()
    head = md.split("## ")[0]
    assert "simulated" in head
    assert "simulated" not in (human_report / "report.md").read_text().split("## ")[0]


def test_side_by_side_table_has_the_papers_column_and_this_runs(report: Path) -> None:
    stats = json.loads((report / "stats.json").read_text())
    md = (report / "report.md").read_text()
    section = md.split("## Time savings")[1].split("\n## ")[0]
    rows = {r.split("|")[1].strip(): r for r in section.splitlines() if r.startswith("| ")}
    sv = stats["completion"]["primary"]["savings"]
    for task, paper in {"knob": 45, "plate": 34, "plate_to_knob": 25, "knob_to_plate": 39}.items():
        cells = [c.strip() for c in rows[task.replace("_to_", " → ")].split("|")[1:-1]]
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
    seal(out, "analysis-report")  # the edit, recorded (a changed stats.json is refused otherwise)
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
            # the report's column and the forest plot's marks: display, no computation
            assert path.name in {"report.py", "figures.py"}, path


def _top_level_imports(path: Path) -> set[str]:
    """The modules a file imports when it is imported (not inside functions)."""
    out: set[str] = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def test_writing_the_page_imports_no_plotting_library() -> None:
    """``report --no-figures`` (the report stage of ``make analysis``) reads what the figures
    stage drew through the manifest: no module it imports on the way pulls in matplotlib or
    the drawing modules (half the stage's time was that import)."""
    todo, seen = ["cli_report", "report"], set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        imported = _top_level_imports(REPO / "analysis" / f"{name}.py")
        assert not {m for m in imported if m.split(".")[0] == "matplotlib"}, name
        here = {m.rsplit(".", 1)[1] for m in imported if m.startswith("preshape.analysis.")}
        assert not here & {"figures", "style"}, name
        todo += sorted(here)
    assert "manifest" in seen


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


def test_summary_leads_and_provenance_ends(report: Path) -> None:
    md = (report / "report.md").read_text()
    headings = re.findall(r"^## (.*)$", md, re.M)
    assert headings[0] == "Summary"
    assert headings[-1] == "Study and provenance"
    summary = md.split("## Summary")[1].split("\n## ")[0]
    stats = json.loads((report / "stats.json").read_text())
    o = stats["completion"]["primary"]["savings"]["overall"]
    word = "less" if o["mean"] >= 0 else "more"
    # the paper's estimand, secondary: its mean and its own interval, beside the headline
    assert f"{abs(100 * o['mean']):.1f} % {word} time overall" in summary
    assert f"mean saving {100 * o['mean']:.1f} %" in summary
    # the bottom line is the primary estimand's: the mixed model's time change, CI and p
    m = stats["completion"]["primary"]["mixed_model"]["overall"]
    change = (
        f"changed completion time by {-100 * m['saving']:+.1f} % "
        f"[{-100 * m['saving_ci_high']:+.1f}, {-100 * m['saving_ci_low']:+.1f}] overall"
    )
    plain = summary.replace("\\[", "[").replace("\\]", "]")  # Markdown escapes brackets
    assert "Bottom line: assistance " + change in plain
    assert f"t({m['df']}) = {m['t']:.2f}, {fmt_p(m['p'])})" in plain
    assert "the paper reported a saving of 36 %" in summary
    n = stats["completion"]["primary"]["n_trials"]
    assert (
        f"{n - stats['completion']['primary']['n_incomplete']} of {n} comparison trials" in summary
    )
    assert "simulated subjects" in summary
    assert "plate → knob" in summary
    visible = re.sub(r"\]\([^)]*\)", "]", md)  # link targets are file names, not text
    assert "plate_to_knob" not in visible


def test_subject_level_overall_test_is_reported(report: Path) -> None:
    stats = json.loads((report / "stats.json").read_text())
    o = stats["completion"]["primary"]["paired_t_overall"]
    assert o["n"] == 3
    assert o["subjects"] == ["S01", "S02", "S03"]
    md = (report / "report.md").read_text()
    row = next(r for r in md.splitlines() if r.startswith("| overall (each subject's mean log"))
    assert f"t({o['df']}) = {o['t']:.2f}" in row
    forest = (report / "figures" / "forest_savings.csv").read_text().splitlines()
    assert forest[0] == "task,estimator,saving,ci_low,ci_high,p"
    paired = [r for r in forest if r.startswith("overall,paired t")]
    assert len(paired) == 1
    assert float(paired[0].split(",")[2]) == pytest.approx(o["saving"], rel=1e-9)
    assert "overall,paper reported,0.36,,," in forest


def test_statistics_text_states_assumptions_not_a_fixed_ranking(report: Path) -> None:
    md = (report / "report.md").read_text()
    assert "the more conservative per-task tests" not in md
    assert "Neither is the more conservative in general" in md
    assert "it assumes the subjects are independent" in md


def test_every_figure_links_its_pdf_and_data(report: Path) -> None:
    manifest = json.loads((report / "figures" / "figures.json").read_text())["figures"]
    md = (report / "report.md").read_text()
    for f in manifest:
        assert f["data"], f["name"]
        pdf = next(n for n in f["files"] if n.endswith(".pdf"))
        assert f"[PDF](figures/{pdf})" in md
        for d in f["data"]:
            assert (report / d).is_file(), d
            assert f"({d})" in md


def test_per_trial_table_lists_every_trial_and_links_drawn_figures(report: Path) -> None:
    md = (report / "report.md").read_text()
    section = md.split("## Every trial")[1].split("\n## ")[0]
    rows = [r for r in section.splitlines() if r.startswith("| ") and "---" not in r][1:]
    comp = (report / "tables" / "completion_times.csv").read_text().splitlines()[1:]
    det = (report / "tables" / "detection.csv").read_text().splitlines()[1:]
    assert len(rows) == len(comp) + len(det)
    drawn = sorted(p.name for p in (report / "figures" / "trials").glob("*.png"))
    assert drawn
    for name in drawn:  # the id links to the trial's page, which shows and links its files
        stem = name.removesuffix(".png")
        assert f"(figures/trials/{stem}.html)" in section
        page = (report / "figures" / "trials" / f"{stem}.html").read_text()
        assert "data:image/png;base64," in page
        for linked in (f"{stem}.png", f"{stem}.pdf", f"{stem}.csv", "../../report.html#trials"):
            assert f'href="{linked}"' in page, (stem, linked)
            if not linked.startswith(".."):
                assert (report / "figures" / "trials" / linked).stat().st_size > 0


def test_figures_of_a_synthetic_study_are_marked(report: Path, human_report: Path) -> None:
    from PIL import Image

    def corner(path: Path) -> int:
        im = Image.open(path).convert("RGB")
        w, h = im.size
        box = im.crop((int(0.6 * w), int(0.95 * h), w, h))
        # the mark is orange (#D55E00): count its pixels
        px = np.asarray(box, dtype=np.int64)
        r, g, b = px[..., 0], px[..., 1], px[..., 2]
        return int(((r > 180) & (g > 60) & (g < 140) & (b < 60)).sum())

    assert corner(report / "figures" / "fig7_knob.png") > 20
    assert corner(human_report / "figures" / "fig7_knob.png") == 0


def test_outputs_get_the_users_permissions(report: Path) -> None:
    import os
    import stat

    mask = os.umask(0)
    os.umask(mask)
    for name in ("report.html", "report.md", "stats.json", "tables/completion_times.csv"):
        assert stat.S_IMODE((report / name).stat().st_mode) == 0o666 & ~mask, name


def test_fewer_than_one_figure_worker_is_refused_naming_the_option(
    report: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    mine = copy_report(report, tmp_path / "study")
    before = sorted(p.name for p in (mine / "figures").iterdir())
    tables, replay = mine.parent / "tables", mine.parent / "replay"
    argv = ["report", "--tables", str(tables), "--replay", str(replay), "--out", str(mine)]
    with pytest.raises(SystemExit) as exc:  # issue 29 class 21: a usage error, as everywhere
        main([*argv, "--figures-only", "--workers", "0"])
    assert exc.value.code == 2
    assert "argument --workers: expected an integer ≥ 1, got 0" in capsys.readouterr().err
    assert sorted(p.name for p in (mine / "figures").iterdir()) == before
