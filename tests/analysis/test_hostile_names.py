"""Issue 12, end to end: configuration and task names come from logs (untrusted), and the
report's figure and table files are named after them. Whatever a log calls its configurations,
every file ``analyze`` and ``report`` write stays inside the report folder."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from preshape.cli import main
from preshape.io import read_manifest, seal
from preshape.text import visible
from tests.analysis.fixtures import random_study_specs, write_study

NAME_COLUMNS = ("target", "change_to", "task", "name")

# the hostile names draw an escape character (no glyph) and a 300-character legend
pytestmark = pytest.mark.filterwarnings(
    "ignore:Glyph 27:UserWarning", "ignore:Tight layout not applied:UserWarning"
)


def _rename(tables: Path, old: str, new: str) -> None:
    """Rename configuration ``old`` in every table (its name inside task names too); the
    folder is sealed again, as the complete output of a tool that wrote those names."""
    for path in tables.glob("*.parquet"):
        df = pd.read_parquet(path)
        for col in NAME_COLUMNS:
            if col in df.columns and not pd.api.types.is_numeric_dtype(df[col]):
                df[col] = df[col].map(lambda v: v.replace(old, new) if isinstance(v, str) else v)
        df.to_parquet(path, index=False)
    _reseal(tables)


def _reseal(folder: Path) -> None:
    manifest = read_manifest(folder)
    assert manifest is not None
    seal(folder, manifest.kind)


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


# --- issue 29: names from logs reach figures, report.md, the CSVs and the terminal -------------

#: One configuration name with everything a name can carry: a formula start (CSV), a mathtext
#: pair (figures), an HTML tag and, after a newline, a Markdown heading (report.md), a terminal
#: escape sequence and a bidi override (terminal, HTML).
HOSTILE = (
    "=cmd|' /C calc'!A0 knob $\\frac{1}{0}$ $x^2$ <script>alert(1)</script>\n# Injected"
    "\x1b[2J\u202e"
)
#: A 300-character configuration name (figure file names, issue 29 class 24).
LONG = '+HYPERLINK("http://x")' + "p" * 300
ABSOLUTE_ROOT = "/home/someone/private/recordings"


@dataclass(frozen=True)
class HostileReport:
    root: Path
    out: Path
    stats: dict[str, Any]
    texts: list[tuple[str, tuple[str, object]]]  # (get_text, _preprocess_math) of every text


def _add_failed_log(tables: Path) -> None:
    """A failed log in the ingest report whose error names it by its absolute path."""
    path = tables / "ingest_report.parquet"
    report = pd.read_parquet(path)
    row = dict.fromkeys(report.columns) | {
        "file": "bad/S09.mcap", "format": "mcap", "status": "failed", "flags": "",
        "error": f"{ABSOLUTE_ROOT}/bad/S09.mcap: not an MCAP file (bad magic)",
        "sha256": "0" * 64,
    }  # fmt: skip
    pd.concat([report, pd.DataFrame([row])], ignore_index=True).to_parquet(path, index=False)
    _reseal(tables)


@pytest.fixture(scope="module")
def hostile_report(tmp_path_factory: pytest.TempPathFactory) -> HostileReport:
    """analyze, every figure (one trial figure too) and the report of a study whose two
    configurations are :data:`HOSTILE` and :data:`LONG`; every text drawn is recorded."""
    from matplotlib.figure import Figure
    from matplotlib.text import Text

    from preshape.analysis.analyze import analyze
    from preshape.analysis.figures import draw_all_figures
    from preshape.analysis.report import write_report

    root = tmp_path_factory.mktemp("hostile")
    w = write_study(root, random_study_specs(n_subjects=2, n_compare=2))
    for old, evil in (("knob", HOSTILE), ("plate", LONG)):
        _rename(w.tables, old, evil)
        _rename(w.replay, old, evil)
    _add_failed_log(w.tables)
    out = root / "reports"
    texts: list[tuple[str, tuple[str, object]]] = []
    savefig = Figure.savefig

    def recording_savefig(fig: Figure, *args: Any, **kwargs: Any) -> None:
        savefig(fig, *args, **kwargs)  # drawn: tick labels and legends exist now
        texts.extend(
            (t.get_text(), t._preprocess_math(t.get_text()))
            for t in fig.findobj(Text)
            if t.get_text()
        )

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Figure, "savefig", recording_savefig)
        stats = analyze(w.tables, w.replay, out, progress=False)
        change_trial = stats["example_trial"]["trial_id"]
        draw_all_figures(out, w.replay, w.tables, change_trial, 1)
    write_report(out, w.tables)
    return HostileReport(root, out, stats, texts)


def test_dollar_names_are_drawn_literally_in_every_figure(hostile_report: HostileReport) -> None:
    """Issue 29 class 22: `$` in a configuration name reached matplotlib's mathtext: the report
    crashed on `$\\frac{1}{0}$` (or typeset `$x^2$`). Every figure is drawn, and every text
    holding the name is drawn as written, not as mathtext."""
    figures = hostile_report.out / "figures"
    assert len(list(figures.glob("fig*.png"))) >= 5
    assert list((figures / "trials").glob("*.png"))  # replay's trial figure too
    named = [(s, drawn) for s, drawn in hostile_report.texts if "$\\frac{1}{0}$ $x^2$" in s]
    assert len(named) >= 5  # titles, tick labels, legends of several figures
    for s, (shown, math) in named:
        assert math is False
        assert shown == s
    whole = "\n".join(visible(line) for line in HOSTILE.split("\n"))  # controls as escapes
    assert any(whole in s for s, _ in named)  # a legend or tick label: the whole name


def test_report_md_shows_names_as_text_never_markup(hostile_report: HostileReport) -> None:
    """Issue 29 class 23: report.md carried raw <script> tags and headings injected by names;
    control characters and bidi overrides reached the page."""
    md = (hostile_report.out / "report.md").read_text(encoding="utf-8")
    page = (hostile_report.out / "report.html").read_text(encoding="utf-8")
    assert "<script>alert" not in md
    assert "&lt;script>alert(1)&lt;/script>" in md
    assert not [line for line in md.splitlines() if line.startswith("# Injected")]
    assert "\\$\\frac{1}{0}\\$" not in md  # no mathtext-style escaping leaks into the text
    for text in (md, page):
        assert "\x1b" not in text
        assert "\u202e" not in text
    assert "\\x1b[2J\\u202e" in page
    assert "<script>alert" not in page


def _cells(path: Path) -> list[str]:
    with path.open(encoding="utf-8", newline="") as fh:
        return [c for row in csv.reader(fh) for c in row]


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def test_csv_cells_never_start_a_formula(hostile_report: HostileReport) -> None:
    """Issue 29 class 23: every CSV linked from the report held `=cmd|…` and `+HYPERLINK(…)`
    cells; text cells that begin with = + - @ are prefixed with a quote, numbers are not."""
    paths = sorted(hostile_report.out.rglob("*.csv"))
    assert len(paths) >= 7
    cells = [c for p in paths for c in _cells(p)]
    formulas = [c for c in cells if c[:1] in ("=", "+", "@", "\t", "\r")]
    assert formulas == []
    assert [c for c in cells if c.startswith("-") and not _is_number(c)] == []
    assert any(c.startswith("'=cmd|") for c in cells)
    assert any(c.startswith("'+HYPERLINK(") for c in cells)
    assert any(c.startswith("-") and _is_number(c) for c in cells)  # negative numbers stay


def test_failed_files_are_named_relative_to_the_input_root(
    hostile_report: HostileReport,
) -> None:
    """Issue 29 class 23: the failed-files table showed the logs' absolute paths."""
    failed = hostile_report.stats["failed_files"]
    assert failed == [
        {"file": "bad/S09.mcap", "status": "failed",
         "error": "bad/S09.mcap: not an MCAP file (bad magic)"}
    ]  # fmt: skip
    for name in ("report.md", "report.html", "stats.json"):
        assert ABSOLUTE_ROOT not in (hostile_report.out / name).read_text(encoding="utf-8")


def test_a_300_character_name_gets_its_figures(hostile_report: HostileReport) -> None:
    """Issue 29 class 24: a 300-character configuration name broke the report (figure names
    cut to 128 characters, then ``.png`` appended, were refused)."""
    figures = hostile_report.out / "figures"
    names = [p.name for p in figures.iterdir()]
    assert all(len(n) <= 128 for n in names)
    tasks = hostile_report.stats["study"]["tasks"]
    assert sum(LONG in t for t in tasks) == 3  # LONG, and both change tasks
    stems = {Path(n).stem for n in names if n.startswith(("fig7_", "fig8_", "fig9_", "fig10_"))}
    assert len(stems) == 4  # one figure per task, none collapsed
    assert (hostile_report.out / "report.html").stat().st_size > 0


def test_names_printed_to_the_terminal_are_made_visible(
    hostile_report: HostileReport, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 23: control characters in names reached the terminal (screen cleared,
    title set): ``preshape trials`` prints the escapes instead."""
    assert main(["trials", "--tables", str(hostile_report.root / "tables")]) == 0
    out = capsys.readouterr()
    assert "\x1b" not in out.out + out.err
    assert "\u202e" not in out.out
    assert "\\x1b[2J\\u202e" in out.out
