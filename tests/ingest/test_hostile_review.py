"""Issue 29, second review of ingest's hostile-input fixes: logs a walk dropped without a word
(a linked subject folder, a damaged ``*.mcap``), preshape's own outputs read as logs, a
malformed ``metadata.yaml`` answered with a ``TypeError``, a FIFO topic map called missing,
and an ingest refusing its output folder exiting as if some logs had failed."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pandas as pd
import pytest

from preshape.cli import main
from preshape.ingest import IngestError
from preshape.ingest.detect import discover
from preshape.ingest.run import ingest_paths
from preshape.ingest.topicmap import load_topic_map
from preshape.io import lock_path
from tests.ingest.fixtures import TrialSpec, write_log


def _by_file(logs: Path, out: Path) -> dict[str, object]:
    summary = ingest_paths([logs], out, load_topic_map("default"), progress=False, study="t")
    return {f.file: f for f in summary.files}


def test_a_linked_subject_folder_is_reported_not_skipped_silently(tmp_path: Path) -> None:
    """Issue 29 class 11: a subject folder that is a symbolic link is not followed (it may
    loop, or lead anywhere) but said: a problem naming the link and its target, so the
    ingest exits 1 and the report lists it; the other subjects are ingested."""
    logs = tmp_path / "logs"
    write_log(logs / "S01" / "a.mcap", [TrialSpec("S01-test-000", n_frames=20)])
    elsewhere = tmp_path / "elsewhere" / "S02"
    write_log(elsewhere / "b.mcap", [TrialSpec("S02-test-000", n_frames=20)])
    (logs / "S02").symlink_to(elsewhere, target_is_directory=True)
    (logs / "loop").symlink_to(logs, target_is_directory=True)
    sources, problems = discover([logs])
    assert [s.path.name for s in sources] == ["a.mcap"]
    messages = {p.path.name: p.message for p in problems}
    assert "a symbolic link to a folder" in messages["S02"]
    assert str(elsewhere) in messages["S02"]
    assert "not followed" in messages["loop"]
    by_file = _by_file(logs, tmp_path / "out")
    assert by_file["S02"].status == "failed"  # type: ignore[attr-defined]
    assert by_file["S01/a.mcap"].ingested  # type: ignore[attr-defined]


@pytest.mark.parametrize("name", ["trial.mcap", "trial.bag", "trial.db3", "empty.mcap"])
def test_a_walked_file_named_like_a_log_that_is_not_one_fails(tmp_path: Path, name: str) -> None:
    """Issue 29 class 25: a ``*.mcap`` / ``*.bag`` whose first bytes are damaged (or an
    empty one) found by walking is reported failed, as when it is named directly; a file
    named otherwise (a note) is still passed over."""
    logs = tmp_path / "logs"
    write_log(logs / "good.mcap", [TrialSpec("G01-test-000", n_frames=20)])
    good = (logs / "good.mcap").read_bytes()
    (logs / name).write_bytes(b"" if name.startswith("empty") else b"\0\0\0\0" + good[4:])
    (logs / "notes.txt").write_text("not a log, not named like one")
    by_file = _by_file(logs, tmp_path / "out")
    assert set(by_file) == {"good.mcap", name}
    outcome = by_file[name]
    assert outcome.status == "failed"  # type: ignore[attr-defined]
    named = ingest_paths([logs / name], tmp_path / "o2", load_topic_map("default"), progress=False)
    assert named.files[0].error == outcome.error  # type: ignore[attr-defined]
    assert ("empty file" if name.startswith("empty") else "not a log") in named.files[0].error


def test_preshape_outputs_inside_the_logs_folder_are_skipped_and_said_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 11: a replay run (with its MCAP) and the tables inside the logs folder
    are preshape's outputs, not recordings: the walk skips them (no trial ``r``) and says
    so once; a synthetic study's raw logs (which carry a manifest too) are still logs."""
    from preshape.io import atomic_dir, output_dir

    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", [TrialSpec("S01-test-000", n_frames=20)])
    with atomic_dir(logs / "replay1", "replay-run") as run:
        write_log(run / "r.mcap", [TrialSpec("r", n_frames=20)])
    with output_dir(logs / "mcaps", "replay-mcap"):
        write_log(logs / "mcaps" / "r2.mcap", [TrialSpec("r2", n_frames=20)])
    with atomic_dir(logs / "synth", "synth-study") as raw:
        write_log(raw / "S02" / "s.mcap", [TrialSpec("S02-test-000", n_frames=20)])
    out = logs / "tables"
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 0
    first = capsys.readouterr().err  # the tables being written are one of them
    assert len(re.findall("skipped 3 preshape output folders", first)) == 1
    trials = pd.read_parquet(out / "trials.parquet")
    assert sorted(trials.trial_id) == ["S01-test-000", "S02-test-000"]
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 0  # tables: skipped
    assert "skipped 3 preshape output folders" in capsys.readouterr().err
    assert sorted(pd.read_parquet(out / "trials.parquet").trial_id) == sorted(trials.trial_id)


@pytest.mark.parametrize(
    ("old", "new", "named"),
    [
        (
            re.compile(r"topics_with_message_count:\n(?:(?:  |- ).*\n)*"),
            "topics_with_message_count: 7\n",
            "rosbag2_bagfile_information.topics_with_message_count is int 7, expected a list",
        ),
        (
            re.compile(r"relative_file_paths:\n(?:(?:  |- ).*\n)*"),
            "relative_file_paths: 3\n",
            "rosbag2_bagfile_information.relative_file_paths is int 3, expected a list of file",
        ),
        (
            re.compile(r"name: /\S+"),
            "name: [1, 2]",
            ".topic_metadata.name is list [1, 2], expected a topic name",
        ),
        (
            re.compile(r"nanoseconds: \d+"),
            "nanoseconds: soon",
            "rosbag2_bagfile_information.duration.nanoseconds is str 'soon', expected a whole",
        ),
    ],
)
def test_a_metadata_yaml_field_of_the_wrong_type_is_named(
    tmp_path: Path, old: re.Pattern[str], new: str, named: str
) -> None:
    """Issue 29 class 25: ``topics_with_message_count: 7`` (or another field of
    ``metadata.yaml`` the readers use, of the wrong type) fails that bag with a message naming
    the file, the field and what was expected -- not ``TypeError: 'int' object is not
    iterable``; the other logs go on."""
    logs = tmp_path / "logs"
    write_log(logs / "bag", [TrialSpec("B01-test-000", n_frames=20)], "ros2-sqlite")
    write_log(logs / "good.mcap", [TrialSpec("G01-test-000", n_frames=20)])
    meta = logs / "bag" / "metadata.yaml"
    text = meta.read_text(encoding="utf-8")
    changed = old.sub(new, text, count=1)
    assert changed != text
    meta.write_text(changed, encoding="utf-8")
    by_file = _by_file(logs, tmp_path / "out")
    error = by_file["bag"].error  # type: ignore[attr-defined]
    assert by_file["bag"].status == "failed"  # type: ignore[attr-defined]
    assert f"{meta}: " in error
    assert named in error
    assert "TypeError" not in error
    assert by_file["good.mcap"].ingested  # type: ignore[attr-defined]


def test_a_fifo_topic_map_is_named_a_fifo(tmp_path: Path) -> None:
    """Issue 29 class 25: ``--topic-map fifo.toml`` says it is a FIFO, not a regular file
    (never opened to wait for a writer); a missing one is still "no such file"."""
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    with pytest.raises(IngestError, match=r"fifo\.toml: expected a topic map .*found a FIFO"):
        load_topic_map(fifo)
    with pytest.raises(IngestError, match="no such file, and not a built-in map"):
        load_topic_map(tmp_path / "missing.toml")
    with pytest.raises(IngestError, match="found a folder"):
        load_topic_map(tmp_path)


def test_an_ingest_refusing_its_output_exits_2_and_make_does_not_stamp(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 29 class 5/6: an output refusal (a lock held past the time-out, a linked lock,
    a linked ``.ingest/parts``) exits 2, not 1 ("some logs failed"), so the Makefile's tables
    recipe, which takes only 1 as partial, stops instead of stamping the old tables."""
    from preshape.io import output_lock

    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", [TrialSpec("S01-test-000", n_frames=20)])
    out = tmp_path / "tables"
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 0
    monkeypatch.setenv("PRESHAPE_LOCK_TIMEOUT", "0")
    with output_lock(lock_path(out), str(out)):
        assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 2
    assert "being written by another preshape run" in capsys.readouterr().err
    parts = out / ".ingest" / "parts"
    os.rename(parts, tmp_path / "moved")
    parts.symlink_to(tmp_path / "moved", target_is_directory=True)
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 2
    assert "symbolic link" in capsys.readouterr().err
    makefile = (Path(__file__).resolve().parents[2] / "Makefile").read_text(encoding="utf-8")
    recipe = makefile.split("$(TABLES)/.complete:", 1)[1].split("\n\n", 1)[0]
    assert "test $$rc -eq 1" in recipe  # only "some logs failed" is partial
