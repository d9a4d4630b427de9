"""The sweep report on synthetic results: estimates match independent computations, figures and
markdown are written, the paper's setting is found and marked."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from preshape.sweeps import expand_points, parse_sweep
from preshape.sweeps.report import bootstrap_saving, point_estimates, read_sweep, write_sweep_report
from preshape.sweeps.results import rows_table, write_manifest, write_task_result
from preshape.sweeps.spec import PAPER_SETTING

SPEC = parse_sweep(
    """
[sweep]
name = "synthetic"
study = "smoke"
subjects = 6
trials_per_subject = 5
seed = 3
[grid]
s_up = [1.0, 3.0, 5.0]
s_down = [0.2, 1.0]
window = [50, 100]
"""
)
BASE = {"kind": "closed-loop", "seed": 3}


def _true_saving(p: dict) -> float:
    return 0.1 * (p["s_up"] - 1.0) - 0.05 * p["s_down"]


def _make(out: Path, spec=SPEC) -> None:
    points = expand_points(spec, BASE)
    paper = {k: v for k, v in PAPER_SETTING.items() if k != "filter_threshold"}
    write_manifest(
        out,
        {**spec.to_dict(), "trials_per_point": spec.trials_per_point, "paper_setting": paper},
        [p.to_dict() for p in points],
    )
    for p in points:
        rng = np.random.default_rng(p.index)
        rows = []
        for t in range(spec.trials_per_point):
            u = 20.0 + rng.normal(0, 2)
            a = u * (1 - _true_saving(p.params)) + rng.normal(0, 0.5)
            detected = t % 7 != 0
            rows.append(
                {
                    "point_hash": p.hash,
                    "trial": t,
                    "kind": "closed-loop",
                    "subject": t // spec.trials_per_subject,
                    "seed": 3,
                    "status": "ok" if t != 3 else "failed",
                    "error": None if t != 3 else "boom",
                    "completed_assisted": True,
                    "duration_assisted_s": a,
                    "completed_unassisted": True,
                    "duration_unassisted_s": u,
                    "saving": 1 - a / u,
                    "overshoot_rad": 0.01 * t,
                    "wrong_assist_s": 0.1 * p.params["s_up"],
                    "toggles": 2,
                    "n_frames": 900,
                    "frames_to_detection": p.params["window"] + t if detected else None,
                    "detected": detected,
                    "false_switches": 1,
                }
            )
        half = len(rows) // 2  # two tasks per point, as a run writes them
        write_task_result(out, p.hash, range(half), rows_table(rows[:half]))
        write_task_result(out, p.hash, range(half, len(rows)), rows_table(rows[half:]))


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("sweep")
    _make(d)
    return d


def test_point_estimates_match_direct_computation(sweep_dir: Path):
    sweep, pts, res = read_sweep(sweep_dir)
    est = point_estimates(sweep, pts, res)
    assert len(est) == 12
    for _, r in est.iterrows():
        g = res[(res["point_hash"] == r["point_hash"]) & (res["status"] == "ok")]
        expected = 1 - g["duration_assisted_s"].mean() / g["duration_unassisted_s"].mean()
        assert r["saving"] == pytest.approx(expected, rel=1e-12)
        assert r["saving_low"] < r["saving"] < r["saving_high"]
        assert r["n_failed"] == 1
        ftd = np.where(g["detected"], g["frames_to_detection"].fillna(0), np.inf)
        assert r["median_frames_to_detection"] == np.median(ftd)


def test_bootstrap_ci_agrees_with_scipy():
    rng = np.random.default_rng(0)
    subjects = np.repeat(np.arange(40), 1)
    u = 20 + rng.normal(0, 3, size=40)
    a = 0.7 * u + rng.normal(0, 1, size=40)
    est, lo, hi = bootstrap_saving(a, u, subjects, n_boot=4000)
    assert est == pytest.approx(1 - a.sum() / u.sum())
    ref = stats.bootstrap(
        (a, u),
        lambda x, y, axis=-1: 1 - x.sum(axis=axis) / y.sum(axis=axis),
        paired=True,
        vectorized=True,
        n_resamples=4000,
        method="percentile",
        random_state=1,
    ).confidence_interval
    assert lo == pytest.approx(ref.low, abs=0.01)
    assert hi == pytest.approx(ref.high, abs=0.01)


def test_report_files_and_paper_row(sweep_dir: Path, tmp_path: Path):
    report = write_sweep_report(sweep_dir, tmp_path / "rep")
    text = report.read_text()
    for fig in ("saving_heatmap.png", "detection_latency.png", "tradeoff.png"):
        data = (tmp_path / "rep" / "figures" / fig).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert "(paper)" in text
    assert "## Best settings (by mean saving)" in text
    table = pd.read_csv(tmp_path / "rep" / "tables" / "points.csv")
    best = table.sort_values("saving", ascending=False).iloc[0]
    assert best["s_up"] == 5.0
    assert best["s_down"] == 0.2
    # deterministic: a second report is byte-identical
    again = write_sweep_report(sweep_dir, tmp_path / "rep2")
    assert again.read_text() == text
    for fig in ("saving_heatmap.png", "tradeoff.png"):
        assert (tmp_path / "rep" / "figures" / fig).read_bytes() == (
            tmp_path / "rep2" / "figures" / fig
        ).read_bytes()


def test_random_sweep_report_draws_points_not_a_grid(tmp_path: Path):
    spec = parse_sweep(
        """
[sweep]
name = "random"
study = "smoke"
subjects = 3
trials_per_subject = 2
seed = 4
[random]
samples = 15
s_up = {low = 1.0, high = 5.0, log = true}
s_down = {low = 0.1, high = 1.0}
window = {low = 20, high = 150}
transmat_diagonal = {low = 0.6, high = 0.99}
"""
    )
    _make(tmp_path / "sweep", spec)
    report = write_sweep_report(tmp_path / "sweep", tmp_path / "rep")
    text = report.read_text()
    assert "one dot per random point" in text
    assert "not among this sweep's points" in text  # random points miss the paper's exactly
    table = pd.read_csv(tmp_path / "rep" / "tables" / "points.csv")
    assert len(table) == 15
    expected = max(range(15), key=lambda i: _true_saving(expand_points(spec, BASE)[i].params))
    assert table["saving"].idxmax() == expected
