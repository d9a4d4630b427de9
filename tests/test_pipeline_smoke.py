"""End to end: the smoke study through synth -> ingest -> train -> replay -> analyze -> report,
in a temporary directory, through the ``preshape`` command (``preshape.cli.main``)."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from preshape.cli import main

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.slow


def _make() -> list[str] | None:
    """The make command of this checkout, or None without GNU make or the project's .venv."""
    import shutil

    if shutil.which("make") is None or not (REPO / ".venv" / "bin" / "preshape").exists():
        return None
    return ["make", "--no-print-directory", "-C", str(REPO)]


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The smoke study, synthesised in process, then taken to the report once: by ``make
    analysis`` (each stage a ``preshape`` command) where make is available, else by calling
    ``preshape.cli.main`` stage by stage. Every test reads these outputs."""
    import subprocess

    root = tmp_path_factory.mktemp("pipeline")
    data, reports = root / "data", root / "reports"
    p = {
        "root": root,
        "raw": data / "raw" / "smoke",
        "tables": data / "tables" / "smoke",
        "model": data / "models" / "smoke" / "hmm.json",
        "replay": data / "replay" / "smoke" / "main",
        "report": reports / "smoke",
    }
    study = str(REPO / "datasets" / "studies" / "smoke.toml")
    assert main(["synth", "--study", study, "--out", str(p["raw"])]) == 0
    make = _make()
    if make is not None:
        stamp = root / "installed-stamp"
        stamp.touch()
        # the logs are where make keeps them and marked complete, so make starts at the ingest
        # (the data stage's own rule is covered by tests/test_pipeline_make.py). code= drops
        # the source-file prerequisites, so that edits elsewhere in a shared tree during the
        # test cannot make the second run redo work (test_pipeline_make covers them too).
        (p["raw"] / ".complete").touch()
        # TRIALS=none: the single-trial figures are the analysis tests' (tests/analysis)
        variables = [f"DATA={data}", f"REPORTS={reports}", "STUDY=smoke", f"STAMP={stamp}",
                     "code=", "TRIALS=none"]  # fmt: skip
        first = subprocess.run([*make, "analysis", *variables], capture_output=True, text=True)
        assert first.returncode == 0, first.stdout[-2000:] + first.stderr[-2000:]
        (root / "make-first.log").write_text(first.stdout, encoding="utf-8")
        return p
    assert main(["ingest", str(p["raw"]), "--out", str(p["tables"]), "--quiet"]) == 0
    argv = ["train", "--tables", str(p["tables"]), "--out", str(p["model"])]
    argv += ["--recorded", str(p["raw"] / "hmm.json")]
    assert main(argv) == 0
    replay = ["replay", "--all", "--tables", str(p["tables"]), "--model", str(p["model"])]
    assert main([*replay, "--out", str(p["replay"])]) == 0
    common = ["--tables", str(p["tables"]), "--replay", str(p["replay"]), "--out", str(p["report"])]
    assert main(["analyze", *common, "--model", str(p["model"]), "--no-progress"]) == 0
    assert main(["report", *common]) == 0
    return p


def test_the_smoke_study_reaches_the_report(pipeline: dict[str, Path]) -> None:
    report = pipeline["report"]
    stats = json.loads((report / "stats.json").read_text())
    assert stats["study"]["name"] == "smoke"
    assert stats["study"]["synthetic"] is True
    assert stats["study"]["tasks"] == ["knob", "plate", "plate_to_knob", "knob_to_plate"]
    trials = pd.read_parquet(pipeline["tables"] / "trials.parquet")
    completion = pd.read_csv(report / "tables" / "completion_times.csv")
    assert len(completion) == int((trials["phase"] == "compare").sum())
    detection = pd.read_csv(report / "tables" / "detection.csv")
    replayed_ok = pd.read_parquet(pipeline["replay"] / "trials.parquet").query("status == 'ok'")
    test_ok = trials["trial_id"].isin(replayed_ok["trial_id"]) & (trials["phase"] == "test")
    n_test_ok = int(test_ok.sum())
    assert len(detection) == n_test_ok
    md = (report / "report.md").read_text()
    assert "simulated" in md.split("## ")[0]
    for f in json.loads((report / "figures" / "figures.json").read_text())["figures"]:
        for name in f["files"]:
            assert (report / "figures" / name).stat().st_size > 0
    assert (report / "report.html").stat().st_size > 0


def test_the_trained_model_is_compared_with_the_recorded_one(pipeline: dict[str, Path]) -> None:
    assert (pipeline["raw"] / "hmm.json").is_file(), "synth must record the online model"
    stats = json.loads((pipeline["report"] / "stats.json").read_text())
    rec = stats["training"]["recorded"]
    assert rec["comparable"] is True
    # eqs. 7-8 on the logged observations reproduce the model the online system used
    assert rec["max_abs_diff_all"] < 1e-12


def test_fidelity_replay_of_the_synthetic_logs_is_bit_exact(pipeline: dict[str, Path]) -> None:
    trials = pd.read_parquet(pipeline["replay"] / "trials.parquet")
    assert (trials["status"] == "ok").all()
    assert (trials["replay_mode"] == "fidelity").all()
    assert float(trials["max_q_divergence_rad"].max()) == 0.0
    assert float(trials["intention_agreement"].min()) == 1.0


def test_make_analysis_runs_the_smoke_study_and_a_second_run_does_nothing(
    pipeline: dict[str, Path],
) -> None:
    import subprocess

    make = _make()
    if make is None:
        pytest.skip("needs GNU make and the project's .venv")
    root = pipeline["root"]
    first = (root / "make-first.log").read_text(encoding="utf-8")
    assert "preshape synth" not in first
    assert "preshape ingest" in first
    for name in ("stats.json", "report.md", "report.html", "tables/completion_times.csv"):
        assert (pipeline["report"] / name).is_file(), name
    variables = [f"DATA={root / 'data'}", f"REPORTS={root / 'reports'}", "STUDY=smoke",
                 f"STAMP={root / 'installed-stamp'}", "code=", "TRIALS=none"]  # fmt: skip
    again = subprocess.run([*make, "analysis", *variables], capture_output=True, text=True)
    assert again.returncode == 0
    assert "bin/preshape" not in again.stdout
    assert subprocess.run([*make, "-q", "report", *variables]).returncode == 0
