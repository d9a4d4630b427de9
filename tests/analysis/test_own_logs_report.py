"""A lab's own logs reach a report (issue 28 item 1): the worked example of docs/own-logs.md,
run as written on a copy of the real Geomagic recording (1.7 MB, a master-only log: no arm, no
labels, no scene), ends at a report that says what it could and could not compute."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from preshape.analysis.coverage import main as coverage_main
from preshape.ingest.topicmap import _STREAM_KEYS, STREAMS, QualitySettings
from tests.replay.test_realdata import BAG, TRIAL, _tripod_model

REPO = Path(__file__).resolve().parents[2]
GUIDE = REPO / "docs" / "own-logs.md"
pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="GNU make not installed")


def _example_commands() -> list[str]:
    """The shell lines of the guide's worked example (its first ``sh`` block)."""
    text = GUIDE.read_text(encoding="utf-8")
    section = text.split("## Worked example", 1)[1]
    block = re.search(r"```sh\n(.*?)```", section, re.S)
    assert block is not None, "the worked example has no sh block"
    return [line for line in block.group(1).splitlines() if line.strip()]


def _make(line: str, tmp: Path, model: Path) -> subprocess.CompletedProcess[str]:
    """One ``make analysis ...`` line of the guide, with the folders moved into ``tmp``."""
    args = line.split()
    assert args[:2] == ["make", "analysis"], line
    moved = {"LOGS": str(tmp / "geomagic"), "MODEL": str(model)}
    variables = [
        f"{k}={moved.get(k, v)}" for k, v in (a.split("=", 1) for a in args[2:])
    ]  # the guide's variables, its folders made this test's
    (tmp / "stamp").touch()  # the environment is set up: never reinstalled under other tests
    extra = [f"DATA={tmp / 'data'}", f"REPORTS={tmp / 'reports'}", f"STAMP={tmp / 'stamp'}",
             "WORKERS=1"]  # fmt: skip
    argv = ["make", "--no-print-directory", "-C", str(REPO), "analysis", *variables, *extra]
    return subprocess.run(argv, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def example(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """The worked example run once: the reports of its two make lines (no model; a model and
    the tripod scene), each right after its run."""
    tmp = tmp_path_factory.mktemp("own-logs")
    lines = _example_commands()
    assert lines[0] == f"mkdir -p geomagic && cp ../shared/data/{BAG} geomagic/"
    (tmp / "geomagic").mkdir()
    shutil.copy(shared_data / BAG, tmp / "geomagic" / BAG)  # the guide's first line
    model = tmp / "paper-model.json"  # stands in for the paper study's (same configurations)
    _tripod_model(model)
    out: dict[str, object] = {"tmp": tmp}
    report = tmp / "reports" / "geomagic"
    for key, line in zip(("bare", "model"), lines[1:3], strict=True):
        run = _make(line, tmp, model)
        assert run.returncode == 0, run.stderr[-3000:]
        out[key] = {
            "stderr": run.stderr,
            "md": (report / "report.md").read_text(encoding="utf-8"),
            "html": (report / "report.html").read_text(encoding="utf-8"),
            "stats": json.loads((report / "stats.json").read_text(encoding="utf-8")),
            "master": pd.read_csv(report / "tables" / "master.csv"),
            "figures": sorted(p.name for p in (report / "figures").glob("*.png")),
        }
    return out


def _status(stats: dict[str, object]) -> dict[str, bool]:
    return {c["name"]: c["computable"] for c in stats["coverage"]}  # type: ignore[attr-defined]


def test_without_a_model_the_report_says_one_is_needed_and_how_to_give_it(
    example: dict[str, object],
) -> None:
    bare = example["bare"]
    assert isinstance(bare, dict)
    # make says why nothing was trained and how to give a model; no train error
    assert "no model trained: these logs cannot train one" in bare["stderr"]
    assert "MODEL=<a model json>" in bare["stderr"]
    assert "preshape train:" not in bare["stderr"]
    assert "A model is needed for the replay and the intention" in bare["md"]
    assert "`make analysis LOGS=<folder> TOPIC_MAP=<map> SCENE=tripod MODEL=" in bare["md"]
    status = _status(bare["stats"])
    assert status["master_statistics"]
    assert not status["replay"]
    assert not status["intention"]
    master = bare["master"]
    assert master["duration_s"].iloc[0] == pytest.approx(27.42, abs=0.01)
    assert master["n_frames"].iloc[0] == 2743
    assert not master["clutch_logged"].iloc[0]  # the recording has no button
    assert bare["figures"] == []


def test_with_a_model_and_a_scene_the_replay_and_the_intention_are_reported(
    example: dict[str, object],
) -> None:
    full = example["model"]
    assert isinstance(full, dict)
    stats, md = full["stats"], full["md"]
    status = _status(stats)
    assert status == {
        "master_statistics": True, "model": False, "replay": True, "intention": True,
        "divergence": False, "completion": False, "detection": False, "savings": False,
    }  # fmt: skip
    assert stats["study"]["scene"] == "tripod"
    assert "What could and could not be computed" in md
    # each missing result names what it needs
    needs = {c["name"]: "; ".join(c["needs"]) for c in stats["coverage"]}
    assert "phase = train" in needs["model"]
    assert "logged arm" in needs["divergence"]
    assert "a task per trial" in needs["completion"]
    assert "phase = test" in needs["detection"]
    assert "phase = compare" in needs["savings"]
    for text in needs.values():
        if text:
            assert text in md.replace("&lt;", "<")
    # the master's angular speed, from the replay, and the intention over time as a figure
    master = full["master"]
    assert (
        1.0
        < master["angular_speed_median_deg_s"].iloc[0]
        < master["angular_speed_max_deg_s"].iloc[0]
    )
    (row,) = stats["intention"]["trials"]
    assert row["trial_id"] == TRIAL
    shares = row["share_knob"] + row["share_plate"] + row["undecided_share"]
    assert shares == pytest.approx(1.0)
    assert full["figures"] == [f"intention_{TRIAL}.png", "master_speed.png"]
    # a recording without a task is never "completed: yes"
    assert pd.isna(master["completed"].iloc[0])
    assert "| no task |" in md
    assert "completed: yes" not in md


def test_the_tables_of_a_master_only_log_cannot_train_a_model(example: dict[str, object]) -> None:
    tmp = example["tmp"]
    assert isinstance(tmp, Path)
    tables = tmp / "data" / "tables" / "geomagic"
    trials = pd.read_parquet(tables / "trials.parquet")
    assert trials["completed"].isna().all()  # no task: null, not True
    assert coverage_main([str(tables), "model"]) == 3  # make's question: no
    assert coverage_main([str(tables), "master_statistics"]) == 0


def test_the_guide_documents_every_topic_map_key() -> None:
    text = GUIDE.read_text(encoding="utf-8")
    for key in ("name", "description", "clock", "required_any"):
        assert f"| `{key}` |" in text, key
    for key in _STREAM_KEYS:
        assert f"`{key}`" in text, key
    for name in STREAMS:
        assert f"`{name}`" in text, name
    for f in QualitySettings.__dataclass_fields__:
        assert f"`{f}`" in text, f
