"""Issue 28, items 2, 3 and 7: the report's headline from one estimator, the trials a reader
opens first, and the figures' fixes (read from the shared fixture report where it has them)."""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest

from preshape.analysis.document import Table, to_markdown
from preshape.analysis.figures import (
    _robust_limits,
    _true_target,
    draw_figures,
    select_trials,
)
from preshape.analysis.report import _summary, build_blocks, fmt_p
from tests.analysis.conftest import copy_report


def _stats(report: Path) -> dict:
    return json.loads((report / "stats.json").read_text())


def test_each_summary_row_is_one_estimator(synthetic_report: Path) -> None:
    """Estimate, CI and p of every row are the mixed model's; the paper's mean of ratios is a
    column of its own with its own interval and no p."""
    stats = _stats(synthetic_report)
    mm = stats["completion"]["primary"]["mixed_model"]
    sv = stats["completion"]["primary"]["savings"]
    table = next(b for b in _summary(stats) if isinstance(b, Table))
    assert table.header[2].startswith("this run: saving 1 − exp(β)")
    assert "no test" in table.header[-1]
    for task, row in zip([*stats["study"]["tasks"], "overall"], table.rows, strict=True):
        m = mm["overall"] if task == "overall" else mm["tasks"][task]
        ratio = sv["overall"] if task == "overall" else sv["per_task"][task]
        lo, hi = 100 * m["saving_ci_low"], 100 * m["saving_ci_high"]
        assert row[2] == f"{100 * m['saving']:.1f} % [{lo:.1f}, {hi:.1f}]"
        assert row[3] == f"t({m['df']}) = {m['t']:.2f}, {fmt_p(m['p'])}"
        assert row[4] == ("one test, not adjusted" if task == "overall" else fmt_p(m["p_holm"]))
        assert row[5].startswith(f"{100 * ratio['mean']:.1f} % [")
        assert "p =" not in row[5]


def test_holm_is_printed_only_where_more_than_one_test_is_adjusted(
    synthetic_report: Path,
) -> None:
    stats = copy.deepcopy(_stats(synthetic_report))
    md = to_markdown(build_blocks(stats, []))
    assert "Holm over 4 tasks" in md
    # one task: one test in the summary, in the statistics and in the stated correction
    task = stats["study"]["tasks"][0]
    stats["study"]["tasks"] = [task]
    for block in (stats["completion"]["primary"], stats["completion"]["excluding_incomplete"]):
        block["mixed_model"]["tasks"] = {task: block["mixed_model"]["tasks"][task]}
        block["mixed_model"]["tasks"][task].pop("p_holm")
        block["paired_t"] = {task: block["paired_t"][task]}
    one = to_markdown(build_blocks(stats, []))
    summary = one.split("## Summary")[1].split("\n## ")[0]
    assert "Holm" not in summary
    statistics = one.split("## Statistics (primary analysis)")[1].split("\n## ")[0]
    assert "Holm" not in statistics
    assert "One task: one test, nothing to adjust" in statistics


def test_power_is_the_designs_not_post_hoc(synthetic_report: Path) -> None:
    md = (synthetic_report / "report.md").read_text()
    assert "n for 80 % power" not in md
    assert "Power, from the design and not from the observed effect" in md
    assert "No post-hoc power" in md


def test_robustness_check_and_sensitivity_analysis_are_two_names(synthetic_report: Path) -> None:
    md = (synthetic_report / "report.md").read_text()
    assert "## Robustness check: incomplete trials excluded" in md
    assert "Sensitivity analysis: incomplete" not in md
    assert "robustness check" in _stats(synthetic_report)["completion"]["rule"]


def test_the_flagged_trials_are_drawn_by_default_and_trials_adds(synthetic_report: Path) -> None:
    stats = _stats(synthetic_report)
    flagged = {h["trial_id"] for h in stats["highlighted_trials"]}
    assert flagged
    default = select_trials(stats, synthetic_report, "default")
    assert flagged <= set(default)
    extra = sorted(set(select_trials(stats, synthetic_report, "all")) - set(default))[0]
    assert select_trials(stats, synthetic_report, extra) == sorted({*default, extra})
    for tid in flagged:  # drawn, with a page, and flagged in the table
        assert (synthetic_report / "figures" / "trials" / f"{tid}.html").is_file()
    md = (synthetic_report / "report.md").read_text()
    table = md.split("## Every trial")[1].split("\n## ")[0]
    for tid in flagged:
        row = next(r for r in table.splitlines() if r.startswith(f"| [{tid}]"))
        assert "open first: " in row


def test_study_figures_are_reused_when_their_inputs_are_unchanged(
    synthetic_report: Path, tmp_path: Path
) -> None:
    """``make report TRIALS=ID`` redraws no study figure; a changed stats.json redraws them."""
    report = copy_report(synthetic_report, tmp_path / "copy")
    replay = report.parent / "replay"
    png = report / "figures" / "forest_savings.png"
    os.utime(png, ns=(1, 1))
    draw_figures(report, replay, reuse=True)
    assert png.stat().st_mtime_ns == 1
    stats = _stats(report)
    stats["study"]["name"] = "changed"
    from preshape.io import output_dir

    with output_dir(report, "analysis-report"):
        from preshape.io import atomic_write_json

        atomic_write_json(report / "stats.json", stats)
        draw_figures(report, replay, reuse=True)
    assert png.stat().st_mtime_ns != 1


def test_an_outlier_is_marked_at_the_edge_not_the_axis_limit() -> None:
    fig, ax = plt.subplots()
    times = np.array([5.0, 6.0, 5.5, 6.5, 7.0, 54.8])
    ax.bar(range(6), times)
    _robust_limits(ax, [(np.arange(6.0), times)], summary_top=8.0)
    top = ax.get_ylim()[1]
    assert 7.0 < top < 10.0
    assert [t.get_text() for t in ax.texts] == ["54.8 s"]
    plt.close(fig)
    fig, ax = plt.subplots()  # nothing beyond the fence: matplotlib's limits stay
    ax.bar(range(4), [5.0, 6.0, 5.5, 6.5])
    before = ax.get_ylim()
    _robust_limits(ax, [(np.arange(4.0), np.array([5.0, 6.0, 5.5, 6.5]))], summary_top=6.5)
    assert ax.get_ylim() == before
    plt.close(fig)


def test_the_true_target_switches_at_the_change() -> None:
    t = np.arange(10) / 2.0
    ex = {"target": "knob", "change_to": "plate", "change_time_s": 2.0}
    truth = _true_target(t, ["knob", "plate"], ex)
    assert truth is not None
    assert truth.tolist() == [0.0] * 4 + [1.0] * 6
    assert _true_target(t, ["knob", "plate"], {"target": "mug"}) is None


@pytest.mark.parametrize("same", [True, False])
def test_fig6_says_when_the_two_panels_hold_the_same_numbers(
    synthetic_report: Path, same: bool
) -> None:
    from preshape.analysis.csv_tables import read_csv
    from preshape.analysis.figures import _fig_detection

    stats = _stats(synthetic_report)
    det = read_csv(synthetic_report / "tables" / "detection.csv")
    if same:
        det["frames_to_stable_detection"] = det["frames_to_detection"]
        det["stable_censored"] = det["censored"]
    import tempfile

    from preshape.io import output_dir

    with tempfile.TemporaryDirectory() as d, output_dir(Path(d) / "f", "analysis-report"):
        info = _fig_detection(stats, det, Path(d) / "f", None)
    assert ("the two panels hold the same numbers" in info.caption) is same
    assert "dotted: the window W" in info.caption
