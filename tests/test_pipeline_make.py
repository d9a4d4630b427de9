"""The Makefile's pipeline graph: real file dependencies, no work on a second run, and only the
downstream stages redone when one input changes. The stages are replaced by a recording stub
(PRESHAPE=...) that writes each stage's output files, so this checks make's logic alone, fast."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="GNU make not installed")

STUB = r"""#!/usr/bin/env bash
# Record the stage, then write the files that stage writes.
set -eu
echo "$1" >> "$CALLS"
cmd=$1; shift
out=""; figures_only=0; positional=()
while [ $# -gt 0 ]; do
  case $1 in
    --out) out=$2; shift 2;;
    --figures-only) figures_only=1; shift;;
    --*) if [ $# -gt 1 ] && [[ $2 != --* ]]; then shift 2; else shift; fi;;
    *) positional+=("$1"); shift;;
  esac
done
case $cmd in
  synth) mkdir -p "$out"; echo log > "$out/S01-train-000.mcap";;
  ingest) mkdir -p "$out"; echo t > "$out/trials.parquet";;
  train) mkdir -p "$(dirname "$out")"; echo m > "$out";;
  replay) mkdir -p "$out"; echo r > "$out/trials.parquet";;
  analyze) mkdir -p "$out"; echo s > "$out/stats.json";;
  report) if [ $figures_only = 1 ]; then mkdir -p "$out/figures"; echo f > "$out/figures/f.png";
          else echo h > "$out/report.html"; fi;;
esac
"""


def _make(tmp: Path, *goals: str, **variables: str | None) -> list[str]:
    calls = tmp / "calls.txt"
    calls.write_text("")
    env = {**os.environ, "CALLS": str(calls)}
    argv = ["make", "--no-print-directory", "-C", str(REPO), *goals]
    defaults = {
        "PRESHAPE": str(tmp / "preshape"),
        "STAMP": str(tmp / "installed-stamp"),
        "DATA": str(tmp / "data"),
        "REPORTS": str(tmp / "reports"),
        "STUDY": "smoke",
        # Each package's code is one stand-in file under tmp/src (the real rule finds the
        # package's sources), so that other people's edits cannot interfere with the test.
        "code": f"$(addprefix {tmp}/src/,$(addsuffix .py,$(1)))",
    }
    merged = {**defaults, **variables}
    argv += [f"{k}={v}" for k, v in merged.items() if v is not None]
    subprocess.run(argv, check=True, env=env, capture_output=True, text=True)
    return calls.read_text().split()


@pytest.fixture
def stubbed(tmp_path: Path) -> Path:
    stub = tmp_path / "preshape"
    stub.write_text(STUB)
    stub.chmod(stub.stat().st_mode | stat.S_IXUSR)
    (tmp_path / "installed-stamp").touch()
    (tmp_path / "src").mkdir()
    for package in ("datasets", "ingest", "model", "replay", "analysis"):
        (tmp_path / "src" / f"{package}.py").touch()
    _age(tmp_path / "src", 60.0)
    return tmp_path


def _age(path: Path, seconds: float = 5.0) -> None:
    """Make ``path`` and everything under it older, so a later change is strictly newer."""
    past = time.time() - seconds
    for p in [path, *path.rglob("*")]:
        os.utime(p, (past, past), follow_symlinks=False)


STAGES = ["synth", "ingest", "train", "replay", "analyze", "report", "report"]


def test_second_run_does_nothing_and_a_changed_input_redoes_only_downstream(stubbed: Path) -> None:
    assert _make(stubbed, "analysis") == STAGES
    assert _make(stubbed, "analysis") == []
    _age(stubbed / "data")
    _age(stubbed / "reports")
    (stubbed / "data" / "tables" / "smoke" / ".complete").touch()  # the tables changed
    assert _make(stubbed, "analysis") == ["train", "replay", "analyze", "report", "report"]
    assert _make(stubbed, "analysis") == []
    _age(stubbed / "data")
    _age(stubbed / "reports")
    (stubbed / "data" / "replay" / "smoke" / "main" / ".complete").touch()
    assert _make(stubbed, "analysis") == ["analyze", "report", "report"]


def test_a_changed_setting_redoes_its_stage_and_executor_does_not(stubbed: Path) -> None:
    assert _make(stubbed, "analysis") == STAGES
    assert _make(stubbed, "analysis", EXECUTOR="processes", WORKERS="3") == []
    assert _make(stubbed, "analysis", TOPIC_MAP="geomagic") == STAGES[1:]
    assert _make(stubbed, "analysis", TOPIC_MAP="geomagic") == []


def test_holdout_writes_its_own_model_replay_and_report(stubbed: Path) -> None:
    assert _make(stubbed, "analysis") == STAGES
    assert _make(stubbed, "analysis", HOLDOUT="S01") == ["train", "replay", "analyze", "report",
                                                         "report"]  # fmt: skip
    assert (stubbed / "data" / "models" / "smoke" / "hmm-holdout-S01.json").is_file()
    assert (stubbed / "reports" / "smoke-holdout-S01" / "report.html").is_file()
    assert (stubbed / "reports" / "smoke" / "report.html").is_file()
    assert _make(stubbed, "analysis") == []  # the pooled results are untouched


def test_a_labs_logs_are_ingested_in_place_under_their_folders_name(stubbed: Path) -> None:
    logs = stubbed / "lab_study"
    logs.mkdir()
    (logs / "a.mcap").write_text("x")
    calls = _make(stubbed, "analysis", LOGS=str(logs), STUDY=None)
    assert calls == STAGES[1:]  # nothing synthesised
    assert (stubbed / "reports" / "lab_study" / "report.html").is_file()
    assert sorted(p.name for p in logs.iterdir()) == ["a.mcap"]  # the logs were only read
    _age(stubbed / "data")
    _age(stubbed / "reports")
    (logs / "b.mcap").write_text("y")  # a new recording
    assert _make(stubbed, "analysis", LOGS=str(logs), STUDY=None) == STAGES[1:]


def test_changed_code_redoes_the_stages_it_computes(stubbed: Path) -> None:
    assert _make(stubbed, "analysis") == STAGES
    _age(stubbed / "data")
    _age(stubbed / "reports")
    (stubbed / "src" / "analysis.py").touch()
    assert _make(stubbed, "analysis") == ["analyze", "report", "report"]
    _age(stubbed / "data")
    _age(stubbed / "reports")
    (stubbed / "src" / "ingest.py").touch()
    assert _make(stubbed, "analysis") == STAGES[1:]
    _age(stubbed / "data")
    _age(stubbed / "reports")
    (stubbed / "src" / "datasets.py").touch()
    assert _make(stubbed, "analysis") == STAGES


def test_a_changed_study_file_redoes_everything(stubbed: Path) -> None:
    study = stubbed / "smoke.toml"
    study.write_text('name = "smoke"\n')
    _age(study, 30.0)
    assert _make(stubbed, "analysis", STUDY_FILE=str(study)) == STAGES
    assert _make(stubbed, "analysis", STUDY_FILE=str(study)) == []
    _age(stubbed / "data")
    _age(stubbed / "reports")
    study.write_text('name = "smoke"\nseed = 8\n')
    assert _make(stubbed, "analysis", STUDY_FILE=str(study)) == STAGES


def test_clean_data_removes_only_what_preshape_wrote(tmp_path: Path) -> None:
    """``make clean-data`` (and so ``make clean``) removes the folders preshape marked as its
    outputs, the models it trained and make's settings, then the folders left empty; a file
    or folder of the user's under DATA or REPORTS stays, and so does the folder holding it."""
    from preshape.io import atomic_write_text, file_output, output_dir, stamp

    data, reports = tmp_path / "data", tmp_path / "reports"
    kinds = {
        "raw/paper": "synth-study",
        "tables/paper": "ingest-tables",
        "replay/paper/main": "replay-run",
        "sensitivity/default": "sensitivity-runs",
    }
    for out, kind in kinds.items():  # outputs as preshape writes them (issue 29: manifests)
        with output_dir(data / out, kind):
            (data / out / "trials.parquet").write_text("t")
    with output_dir(reports / "paper", "analysis-report"):
        (reports / "paper" / "figures").mkdir(parents=True)
        (reports / "paper" / "figures" / "fig1.png").write_text("f")
    stamp(reports / "paper" / "figures" / ".complete")
    for name in ("hmm.json", "hmm.train.json", "hmm-holdout-S01.json"):
        with file_output(data / "models" / "paper" / name, "model"):  # as train writes them
            atomic_write_text(data / "models" / "paper" / name, "m")
    (data / "models" / "paper" / "my_notes.txt").write_text("mine")
    stamp(data / ".settings" / "paper" / "tables", "raw=...\n", kind="make-settings")
    (data / "raw" / "mine" / "empty").mkdir(parents=True)  # the user's, beside preshape's
    (data / "raw" / "mine" / "recording.bag").write_text("precious")
    argv = ["make", "--no-print-directory", "-C", str(REPO), "clean-data"]
    subprocess.run([*argv, f"DATA={data}", f"REPORTS={reports}"], check=True, capture_output=True)
    left = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*"))
    assert left == [
        "data",
        "data/models",
        "data/models/paper",
        "data/models/paper/my_notes.txt",
        "data/raw",
        "data/raw/mine",
        "data/raw/mine/empty",
        "data/raw/mine/recording.bag",
    ]
    # nothing to clean is not an error
    subprocess.run([*argv, f"DATA={tmp_path / 'none'}", f"REPORTS={reports}"], check=True)
