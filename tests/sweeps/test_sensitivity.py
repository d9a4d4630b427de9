"""``preshape sensitivity``: the prior file, the design, the per-sample runs, determinism."""

from __future__ import annotations

import ast
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from preshape.cli import main
from preshape.datasets.operator.params import POPULATION_CENTRES, draw_subject, subject_rng
from preshape.io import output_dir
from preshape.sweeps.errors import SweepError
from preshape.sweeps.sensitivity import (
    Prior,
    _subjects,
    load_sensitivity,
    plan_sensitivity,
    run_sensitivity,
    sample_outputs,
    sample_table,
    unit_design,
)
from preshape.sweeps.sensitivity_report import INDEX_COLUMNS

REPO = Path(__file__).resolve().parents[2]
SMOKE = REPO / "sweeps" / "specs" / "sensitivity_smoke.toml"
DEFAULT = REPO / "sweeps" / "specs" / "sensitivity.toml"


def _edit(tmp_path: Path, old: str, new: str) -> Path:
    text = SMOKE.read_text(encoding="utf-8")
    assert old in text
    p = tmp_path / "priors.toml"
    p.write_text(text.replace(old, new, 1), encoding="utf-8")
    return p


def test_the_default_prior_covers_every_operator_parameter_with_a_source() -> None:
    spec = load_sensitivity(DEFAULT)
    subject = {p.field for p in spec.priors if p.group == "subject"}
    assert subject == set(POPULATION_CENTRES)  # every parameter of datasets/operator/params
    groups = {p.name for p in spec.priors}
    for name in ("study.tolerance_deg", "study.dwell_s", "study.home_spread_max_deg",
                 "arm.qdot_max"):  # fmt: skip
        assert name in groups
    assert all(p.source.strip() for p in spec.priors)
    # every default centre lies inside its prior
    for p in spec.priors:
        if p.group == "subject":
            assert p.low <= POPULATION_CENTRES[p.field] <= p.high, p.name
    assert len(unit_design(spec)) == spec.trajectories * (len(spec.priors) + 1)


@pytest.mark.parametrize(
    ("old", "new", "needle"),
    [
        ('source = "assumption (test)"', 'source = ""', "mapping_sd].source"),
        ("[prior.subject.mapping_sd]", "[prior.subject.mapping_error]", "mapping_error"),
        ('dist = "uniform"\nlow = 0.05', 'dist = "normal"\nlow = 0.05', "mapping_sd].dist"),
        ("low = 0.05\nhigh = 0.3", "low = 0.3\nhigh = 0.05", "low < high"),
        ("levels = 4", "levels = 3", "levels"),
        ("[prior.arm.qdot_max]", "[prior.hand.qdot_max]", "unknown group"),
    ],
)
def test_bad_prior_files_name_the_file_and_field(
    tmp_path: Path, old: str, new: str, needle: str
) -> None:
    with pytest.raises(SweepError, match=r"priors\.toml") as info:
        load_sensitivity(_edit(tmp_path, old, new))
    assert needle in str(info.value)


def test_priors_map_unit_coordinates_through_their_inverse_cdf() -> None:
    u = np.array([0.0, 0.5, 1.0])
    lin = Prior("subject", "sub_a_s", "uniform", 0.1, 0.3, "x").value(u)
    np.testing.assert_allclose(lin, [0.1, 0.2, 0.3])
    log = Prior("subject", "peak_speed", "loguniform", 0.25, 1.0, "x").value(u)
    np.testing.assert_allclose(log, [0.25, 0.5, 1.0])


def test_a_subject_prior_moves_the_population_centre_keeping_the_spread() -> None:
    centre = POPULATION_CENTRES["peak_speed"]
    base = [draw_subject(subject_rng(3, s)) for s in range(4)]
    moved = _subjects(3, 4, {"subject.peak_speed": 2.0 * centre, "arm.qdot_max": 0.7})
    for b, m in zip(base, moved, strict=True):
        assert m.peak_speed == pytest.approx(2.0 * b.peak_speed)
        assert m.feedback_delay_s == b.feedback_delay_s
    capped = _subjects(3, 4, {"subject.primary_gain": 0.97})
    assert all(s.primary_gain <= 0.99 for s in capped)


def test_sample_outputs_by_hand() -> None:
    rows = pd.DataFrame(
        {
            "status": ["ok"] * 4,
            "subject": [0, 0, 1, 1],
            "task": ["knob", "knob_to_plate", "knob", "knob_to_plate"],
            "duration_unassisted_s": [10.0, 20.0, 8.0, 10.0],
            "duration_assisted_s": [5.0, 20.0, 6.0, 12.0],
            "saving": [0.5, 0.0, 0.25, -0.2],
            "frames_to_detection": [100, 300, None, 500],
            "detected": [True, True, False, True],
            "completed_unassisted": [True] * 4,
            "completed_assisted": [True, True, True, False],
        }
    )
    out = sample_outputs(rows, ["knob", "knob_to_plate"], ["knob", "plate"], 9000.0)
    assert out["saving_knob"] == pytest.approx((0.5 + 0.25) / 2)
    assert out["saving_knob_to_plate"] == pytest.approx((0.0 - 0.2) / 2)
    assert out["saving_overall"] == pytest.approx(np.mean([0.375, -0.1]))
    assert out["detection_median_knob"] == 9000.0  # 100 and a censored one: the cap
    assert math.isnan(out["detection_median_plate"])  # no direct plate runs
    assert out["change_latency_median"] == pytest.approx(400.0)
    assert out["timeout_fraction"] == pytest.approx(0.25)


def _run(tmp_path: Path, name: str, *extra: str) -> Path:
    out = tmp_path / name
    argv = ["sensitivity", str(SMOKE), "--runs", str(out / "runs"), "--out", str(out / "rep")]
    assert main([*argv, "--no-progress", *extra]) == 0
    return out / "rep"


@pytest.fixture(scope="module")
def sequential(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny analysis run sequentially: the reference the Dask and resumed runs must equal."""
    return _run(tmp_path_factory.mktemp("sensitivity"), "seq", "--executor", "sequential")


def test_a_tiny_run_is_bit_identical_sequentially_and_on_two_dask_workers(
    tmp_path: Path, sequential: Path, dask_scheduler: str
) -> None:
    """Run on a cluster of two Dask workers (``--scheduler``), interrupted after 3 samples and
    resumed: the same result files, byte for byte, as the sequential run, and so the same
    samples table (resuming, the executor and the cluster's workers, reused between the two
    runs, change nothing). The report is a function of that table: the sequential run's
    report is checked below, and not drawn a second time."""
    seq = sequential
    runs = tmp_path / "dask" / "runs"
    # the study's HMM is fitted in this process whatever the executor: the cached fit is reused
    # (copied into a runs folder of preshape's own: issue 29 refuses a folder it did not make)
    with output_dir(runs, "sensitivity-runs"):
        shutil.copy2(seq.parent / "runs" / "study_hmm.json", runs / "study_hmm.json")
    argv = ["sensitivity", str(SMOKE), "--runs", str(runs), "--out", str(tmp_path / "rep")]
    argv += ["--no-progress", "--executor", "dask", "--scheduler", dask_scheduler]
    assert main([*argv, "--stop-after", "3"]) == 1
    assert not (tmp_path / "rep").exists()
    spec = load_sensitivity(SMOKE)
    with output_dir(runs, "sensitivity-runs"):  # as the command holds it
        plan = plan_sensitivity(spec, out=runs)
        done = run_sensitivity(plan, runs, scheduler=dask_scheduler, progress=False)
    assert done.tasks == len(plan.points) - 3  # only what the interrupted run left
    files = sorted(p.relative_to(runs) for p in runs.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(seq.parent / "runs")
                           for p in (seq.parent / "runs").rglob("*") if p.is_file())  # fmt: skip
    for name in files:
        assert (runs / name).read_bytes() == (seq.parent / "runs" / name).read_bytes(), name
    pd.testing.assert_frame_equal(
        sample_table(plan, runs), pd.read_parquet(seq / "samples.parquet"), check_exact=True
    )
    samples = pd.read_parquet(seq / "samples.parquet")
    assert len(samples) == spec.trajectories * (len(spec.priors) + 1)
    for column in ("subject.peak_speed", "saving_knob", "saving_overall",
                   "detection_median_knob", "change_latency_median"):  # fmt: skip
        assert column in samples.columns
    indices = pd.read_csv(seq / "indices.csv")
    assert list(indices.columns) == INDEX_COLUMNS
    assert set(indices["parameter"]) == {p.name for p in spec.priors}
    summary = json.loads((seq / "summary.json").read_text())
    o = summary["outputs"]["saving_overall"]
    assert o["quantiles"]["5"] <= o["quantiles"]["50"] <= o["quantiles"]["95"]
    assert 0.0 <= o["paper_percentile"] <= 100.0
    assert summary["outputs"]["detection_median_knob"]["paper"] is None  # not reported
    assert 0.0 <= summary["conclusions"]["plate_detected_faster_than_knob"]["probability"] <= 1
    assert "data:image/png;base64," in (seq / "report.html").read_text()  # self-contained


def test_only_the_report_module_reads_the_papers_numbers() -> None:
    for path in sorted((REPO / "sweeps").glob("sensitivity*.py")):
        tree = ast.parse(path.read_text())
        modules = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        if "preshape.analysis.paper_reported" in modules:
            assert path.name == "sensitivity_report.py", path


def test_the_study_report_finds_its_sensitivity_analysis_and_shows_each_interval(
    tmp_path: Path,
) -> None:
    from preshape.analysis.document import Table, to_markdown
    from preshape.analysis.sensitivity_summary import find_sensitivity, sensitivity_blocks

    reports = tmp_path / "reports"
    summary = {
        "sensitivity": {"study": "paper", "method": "morris"},
        "n_samples": 88,
        "outputs": {
            "saving_knob": {"quantiles": {"5": 0.02, "95": 0.31}, "paper_percentile": 99.0},
            "saving_overall": {"quantiles": {"5": 0.01, "95": 0.2}, "paper_percentile": 100.0},
            "saving_paired_knob": {"quantiles": {"5": 0.03, "95": 0.3}},
        },
        "most_influential": {"saving_paired_overall": ["subject.peak_speed", "arm.qdot_max"]},
    }
    for name, study in (("other", "smoke"), ("default", "paper")):
        (reports / "sensitivity" / name).mkdir(parents=True)
        doc = {**summary, "sensitivity": {"study": study, "method": "morris"}}
        (reports / "sensitivity" / name / "summary.json").write_text(json.dumps(doc))
    view = find_sensitivity(reports / "paper", "paper")
    assert view is not None
    assert view.name == "default"
    assert view.link == "../sensitivity/default/report.html"
    assert view.interval("saving_knob") == (0.02, 0.31)
    assert find_sensitivity(reports / "mug", "mug") is None
    stats = {
        "study": {"name": "paper", "synthetic": True, "tasks": ["knob"]},
        "completion": {
            "primary": {"savings": {"per_task": {"knob": {"mean": 0.1}}, "overall": {"mean": 0.1}}},
            "paired": {"per_task": {"knob": {"mean": 0.12}}, "overall": {"mean": 0.12}},
        },
    }
    blocks = sensitivity_blocks(stats, reports / "paper")
    table = next(b for b in blocks if isinstance(b, Table))
    assert table.rows[0] == ["knob", "10.0 %", "[2.0, 31.0] %", "99", "12.0 %", "[3.0, 30.0] %"]
    assert "../sensitivity/default/report.html" in to_markdown(blocks)
    stats["design"] = {
        "start_errors": [
            {"phase": "compare", "mode": m, "start_kind": "random", "n": 6,
             "start_error_deg": {"mean": 50.0, "q05": 30.0, "q95": 70.0},
             "start_error_other_deg": {"mean": 45.0, "q05": 25.0, "q95": 68.0}}
            for m in ("unassisted", "assisted")
        ]
    }  # fmt: skip
    md = to_markdown(sensitivity_blocks(stats, reports / "paper"))
    assert "50.0 (30.0-70.0)" in md
    assert "45.0 (25.0-68.0)" in md
    stats["study"]["name"] = "mug"
    assert "make sensitivity" in to_markdown(sensitivity_blocks(stats, reports / "mug"))


def test_a_samples_rows_do_not_depend_on_its_lockstep_batches(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import preshape.sweeps.sensitivity as sensitivity
    from preshape.sweeps.tasks import Task

    plan = sensitivity.plan_sensitivity(load_sensitivity(SMOKE), out=tmp_path)
    task = Task(plan.points[1], tuple(range(plan.pairs_per_sample)))
    tables = []
    for chunk in (3, 240):
        monkeypatch.setattr(sensitivity, "CHUNK", chunk)
        tables.append(sensitivity.run_sensitivity_task(plan.context, task))
    assert tables[0].equals(tables[1])


def test_a_samples_pairs_start_where_synth_starts_the_same_streams(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Pair p of a sample starts, both runs, where ``preshape synth`` starts the study's trial
    with stream index p for the analysis seed: the sensitivity analysis runs the study's design
    (target-independent starts, DESIGN §8), through the sweeps' one start-pose function."""
    import dataclasses

    import preshape.sweeps.sensitivity as sensitivity
    from preshape.datasets.study import load_study
    from preshape.datasets.synth import prepare as synth_prepare
    from preshape.sweeps.tasks import Task

    class Stop(Exception):
        pass

    seen: list = []

    class Recording(sensitivity.Engine):
        def run_closed_loop(self, trials, operators):  # the trials as the engine gets them
            seen.extend(trials)
            raise Stop

    spec = load_sensitivity(SMOKE)
    plan = sensitivity.plan_sensitivity(spec, out=tmp_path)
    monkeypatch.setattr(sensitivity, "Engine", Recording)
    monkeypatch.setattr(sensitivity, "CHUNK", 10_000)  # one batch: every trial recorded
    with pytest.raises(Stop):
        sensitivity.run_sensitivity_task(
            plan.context, Task(plan.points[0], tuple(range(plan.pairs_per_sample)))
        )
    assert len(seen) == 2 * plan.pairs_per_sample
    synth = synth_prepare(dataclasses.replace(load_study("smoke"), seed=spec.seed))
    by_stream = {s.streams: synth.q0[s.trial_id] for s in synth.specs if s.start_kind == "random"}
    for trial in seen:
        pair = int(trial.trial_id.split("-")[1])
        np.testing.assert_array_equal(trial.q0, by_stream[pair], err_msg=trial.trial_id)


def test_the_sensitivity_report_says_in_words_where_the_papers_value_lies(tmp_path: Path) -> None:
    """Issue 28 item 8: the report says that the paper's value is above every sample, in one
    unit for μ* (percentage points of saving, table and figure alike), and the study report's
    section says it too."""
    from types import SimpleNamespace

    import pandas as pd

    from preshape.analysis.document import to_markdown
    from preshape.analysis.sensitivity_summary import sensitivity_blocks
    from preshape.sweeps.sensitivity_report import _in_words, _index_unit

    outputs = {
        "saving_knob": {"n_samples": 40, "quantiles": {"5": 0.0, "50": 0.1, "95": 0.3},
                        "paper": 0.45, "paper_percentile": 100.0},
        "saving_overall": {"n_samples": 40, "quantiles": {"5": -0.05, "50": 0.05, "95": 0.2},
                           "paper": 0.36, "paper_percentile": 100.0},
        "saving_paired_overall": {"n_samples": 40, "quantiles": {"5": 0.0, "50": 0.06,
                                  "95": 0.21}, "paper": None, "paper_percentile": None},
    }  # fmt: skip
    summary = {
        "n_samples": 40,
        "outputs": outputs,
        "conclusions": {"a": {"statement": "assisted is faster (knob)", "probability": 0.8}},
    }
    indices = pd.DataFrame(
        {"output": ["saving_overall"] * 2, "parameter": ["subject.gain", "arm.clamp"],
         "mu_star": [0.02, 0.05], "ST": [None, None]}
    )  # fmt: skip
    md = to_markdown(_in_words(SimpleNamespace(tasks=["knob"]), summary, indices))
    assert "the paper's 36.0 % is above every one of the 40 samples" in md
    assert "between -5.0 % and 20.0 % in 90 % of the samples" in md
    assert "it moves most with arm.clamp, subject.gain" in md
    assert "knob (the paper's 45.0 % is above every one of the 40 samples)" in md
    assert "assisted is faster (knob): in 80 % of the samples" in md
    assert _index_unit("saving_overall") == (100.0, "percentage points of saving")
    assert _index_unit("detection_median_knob") == (1.0, "frames")

    reports = tmp_path / "reports"
    (reports / "sensitivity" / "default").mkdir(parents=True)
    doc = {"sensitivity": {"study": "paper", "method": "morris"}, **summary}
    (reports / "sensitivity" / "default" / "summary.json").write_text(json.dumps(doc))
    stats = {
        "study": {"name": "paper", "synthetic": True, "tasks": ["knob"]},
        "completion": {
            "primary": {"savings": {"per_task": {"knob": {"mean": 0.1}}, "overall": {"mean": 0.1}}},
            "paired": {},
        },
    }
    text = to_markdown(sensitivity_blocks(stats, reports / "paper"))
    assert "lies in \\[-5.0, 20.0\\] % in 90 % of the 40 samples" in text
    assert "this run's 10.0 % is inside it" in text
    assert "the paper's 36.0 % is above every one of the 40 samples" in text
