"""Labelling trials without preshape_msgs (issue 28 item 1): the sidecar ``<log>.toml``, the
``<subject>-<phase>-<index>`` file name and one ``trials.csv`` of trial windows for a folder."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from preshape.ingest.errors import IngestError
from preshape.ingest.labels import COLUMNS, LABELS_FILE, read_windows
from preshape.ingest.logfile import SIDECAR_KEYS
from preshape.ingest.run import ingest_paths
from preshape.ingest.topicmap import load_topic_map
from tests.ingest.fixtures import TrialSpec, write_log

T0 = 1_700_000_000_000_000_000
#: the columns a labelled window gives as a log's own events give them
LABELLED = ["trial_id", "subject", "phase", "mode", "target", "change_to", "change_time_s",
            "task", "t_start_ns", "t_end_ns", "duration_s", "completed", "n_frames"]  # fmt: skip


def _specs() -> list[TrialSpec]:
    """Two trials one log holds, 2 s apart; the second changes target midway."""
    return [
        TrialSpec("S02-compare-000", n_frames=90, phase="compare", mode="assisted",
                  target="knob", t0_ns=T0),
        TrialSpec("S02-compare-001", n_frames=120, phase="compare", mode="unassisted",
                  target="plate", change_to="knob", change_frame=50, t0_ns=T0 + 2_000_000_000),
    ]  # fmt: skip


def _ingest(logs: Path, out: Path):
    return ingest_paths([logs], out, load_topic_map("default"), study="lab", progress=False)


def _seconds(ns: int) -> str:
    """Exact decimal seconds of a count of nanoseconds (the CSV's times are exact to the ns)."""
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def _csv_rows(specs: list[TrialSpec], log: str) -> str:
    rows = [",".join(COLUMNS)]
    for s in specs:
        t = s.t_ns
        change = _seconds(int(t[s.change_frame] - t[0])) if s.change_frame is not None else ""
        rows.append(
            f"{log},{s.trial_id},{s.subject},,{s.phase},{s.mode},{s.target},"
            f"{_seconds(int(t[0] - T0))},{_seconds(int(t[-1] - T0))},{s.change_to},{change}"
        )
    return "\n".join(rows) + "\n"


def test_a_csv_of_two_windows_gives_the_trials_the_same_log_with_events_gives(
    tmp_path: Path,
) -> None:
    with_events, labelled = tmp_path / "events", tmp_path / "csv"
    write_log(with_events / "session.mcap", _specs(), seed=5)
    write_log(labelled / "session.mcap", _specs(), seed=5, events=False)  # the same messages
    (labelled / LABELS_FILE).write_text(_csv_rows(_specs(), "session.mcap"))
    for logs in (with_events, labelled):
        assert _ingest(logs, tmp_path / "t" / logs.name).all_ingested
    a = pd.read_parquet(tmp_path / "t" / "events" / "trials.parquet")
    b = pd.read_parquet(tmp_path / "t" / "csv" / "trials.parquet")
    assert b["trial_id"].tolist() == ["S02-compare-000", "S02-compare-001"]
    pd.testing.assert_frame_equal(a[LABELLED], b[LABELLED])
    assert b["trial_index"].isna().all()  # not said: unknown
    assert b["seed"].isna().all()
    assert b.loc[1, "change_time_s"] == pytest.approx(50 / 450.0)
    fa = pd.read_parquet(tmp_path / "t" / "events" / "frames.parquet")
    fb = pd.read_parquet(tmp_path / "t" / "csv" / "frames.parquet")
    pd.testing.assert_frame_equal(fa, fb)
    events = pd.read_parquet(tmp_path / "t" / "csv" / "events.parquet")
    assert events["event"].tolist() == ["start", "complete", "start", "intention_change",
                                        "complete"]  # fmt: skip
    assert events["detail"].iloc[0] == f"{LABELS_FILE} row 2"  # where the trial came from
    # the data between the windows is no trial's, and the report of the file says none failed
    report = pd.read_parquet(tmp_path / "t" / "csv" / "ingest_report.parquet")
    assert not report["error"].notna().any()


def test_a_window_without_a_target_has_no_task_and_no_completion(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    spec = TrialSpec("x", n_frames=60, t0_ns=T0)
    write_log(logs / "free.mcap", [spec], events=False, master_only=True)
    (logs / LABELS_FILE).write_text(
        "log,trial_id,t_start_s,t_end_s\nfree.mcap,free-1,0,0.05\n"  # no target: no task
    )
    assert _ingest(logs, tmp_path / "tables").all_ingested
    tr = pd.read_parquet(tmp_path / "tables" / "trials.parquet")
    assert tr["trial_id"].tolist() == ["free-1"]
    assert tr["completed"].isna().all()
    assert tr["n_frames"].iloc[0] == 23  # 0 .. 50 ms at 450 Hz, both ends included


def test_a_log_without_events_or_target_has_completed_null(tmp_path: Path) -> None:
    """A recording without a task is never 'completed: yes'; with a sidecar target it is the
    trial the recording holds, completed at its end."""
    logs = tmp_path / "logs"
    write_log(logs / "free.mcap", [TrialSpec("x", n_frames=20)], events=False, master_only=True)
    write_log(logs / "S01-test-002.mcap", [TrialSpec("y", n_frames=20)], events=False)
    (logs / "S01-test-002.mcap.toml").write_text('target = "knob"\n')
    assert _ingest(logs, tmp_path / "tables").all_ingested
    tr = pd.read_parquet(tmp_path / "tables" / "trials.parquet").set_index("trial_id")
    assert pd.isna(tr.loc["free", "completed"])
    assert tr.loc["S01-test-002", "completed"] == True  # noqa: E712 (a nullable column)
    assert tr.loc["S01-test-002", "phase"] == "test"  # the file-name rule
    assert tr.loc["S01-test-002", "trial_index"] == 2


def test_the_sidecar_keys_are_the_documented_ones() -> None:
    doc = (Path(__file__).parents[2] / "docs" / "own-logs.md").read_text(encoding="utf-8")
    for key, kind in SIDECAR_KEYS.items():
        assert f"| `{key}` | {'integer' if kind is int else 'string'} |" in doc, key
    for column in COLUMNS:
        assert f"| `{column}` |" in doc, column


@pytest.mark.parametrize(
    ("text", "said"),
    [
        ("log,trial_id,t_start_s\n", "column(s) ['t_end_s'] missing"),
        ("log,trial_id,t_start_s,t_end_s,colour\n", "unknown column(s) ['colour']"),
        ("log,trial_id,t_start_s,t_end_s\na.bag,,0,1\n", "row 2: field trial_id is empty"),
        ("log,trial_id,t_start_s,t_end_s\na.bag,x,soon,1\n", "row 2: t_start_s 'soon'"),
        ("log,trial_id,t_start_s,t_end_s\na.bag,x,-1,1\n", "row 2: t_start_s '-1'"),
        ("log,trial_id,t_start_s,t_end_s\na.bag,x,0,1\na.bag,y,3,2\n", "row 3: t_end_s 2"),
        ("log,trial_id,t_start_s,t_end_s\na.bag,x,0,1\nb.bag,x,0,1\n", "row 3: trial_id 'x'"),
        ("log,trial_id,t_start_s,t_end_s\na.bag,x,0,2\na.bag,y,1,3\n", "row 3: the window"),
        ("log,trial_id,t_start_s,t_end_s\n../a.bag,x,0,1\n", "row 2: log '../a.bag'"),
        ("log,trial_id,t_start_s,t_end_s,change_to\na.bag,x,0,1,knob\n", "field change_time_s"),
        ("log,trial_id,t_start_s,t_end_s,change_to,change_time_s\na.bag,x,0,1,knob,5\n",
         "row 2: change_time_s 5 is past the trial's end"),
        ("log,trial_id,trial_index,t_start_s,t_end_s\na.bag,x,one,0,1\n", "row 2: trial_index"),
        ("log,trial_id,t_start_s,t_end_s\na.bag,x,0,1,extra\n", "row 2: more fields"),
    ],
)  # fmt: skip
def test_bad_rows_are_refused_naming_the_file_the_row_and_the_field(
    tmp_path: Path, text: str, said: str
) -> None:
    path = tmp_path / LABELS_FILE
    path.write_text(text)
    with pytest.raises(IngestError, match=str(path).replace(".", r"\.")) as info:
        read_windows(path)
    assert said in str(info.value)


def test_a_bad_csv_fails_the_logs_it_labels_and_says_why(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", [TrialSpec("x", n_frames=20)], events=False, master_only=True)
    (logs / LABELS_FILE).write_text("log,trial_id,t_start_s,t_end_s\na.mcap,x,1,0.5\n")
    summary = _ingest(logs, tmp_path / "tables")
    assert not summary.all_ingested
    report = pd.read_parquet(tmp_path / "tables" / "ingest_report.parquet")
    errors = report["error"].dropna().tolist()
    assert any(f"{LABELS_FILE}, row 2: t_end_s 0.5 is not after t_start_s 1" in e for e in errors)


def test_a_log_with_its_own_events_and_csv_rows_is_refused(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", [TrialSpec("x", n_frames=20, t0_ns=T0)])
    (logs / LABELS_FILE).write_text("log,trial_id,t_start_s,t_end_s\na.mcap,y,0,0.01\n")
    assert not _ingest(logs, tmp_path / "tables").all_ingested
    errors = pd.read_parquet(tmp_path / "tables" / "ingest_report.parquet")["error"].dropna()
    assert any("label it one way" in e for e in errors)


def test_a_log_labelled_by_a_sidecar_and_the_csv_is_refused(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", [TrialSpec("x", n_frames=20, t0_ns=T0)], events=False)
    (logs / "a.mcap.toml").write_text('target = "knob"\n')
    (logs / LABELS_FILE).write_text("log,trial_id,t_start_s,t_end_s\na.mcap,y,0,0.01\n")
    assert not _ingest(logs, tmp_path / "tables").all_ingested
    errors = pd.read_parquet(tmp_path / "tables" / "ingest_report.parquet")["error"].dropna()
    assert any("labelled twice, by a.mcap.toml and by trials.csv" in e for e in errors)


def test_a_changed_label_is_a_changed_input_never_a_cached_part(tmp_path: Path) -> None:
    """A second ingest reuses the part of an unchanged log; a changed sidecar or trials.csv
    row is a changed input: the log is read again with its new labels."""
    logs, out = tmp_path / "logs", tmp_path / "tables"
    write_log(logs / "a.mcap", [TrialSpec("x", n_frames=60, t0_ns=T0)], events=False)
    write_log(logs / "b.mcap", [TrialSpec("y", n_frames=20, t0_ns=T0)], events=False)
    (logs / "b.mcap.toml").write_text('target = "knob"\n')
    header = "log,trial_id,target,t_start_s,t_end_s\n"
    (logs / LABELS_FILE).write_text(header + "a.mcap,a-1,knob,0,0.05\n")
    assert _ingest(logs, out).all_ingested

    def trials() -> pd.DataFrame:
        return pd.read_parquet(out / "trials.parquet").set_index("trial_id")

    assert trials().loc["a-1", "target"] == "knob"
    (logs / LABELS_FILE).write_text(header + "a.mcap,a-1,plate,0,0.05\n")
    (logs / "b.mcap.toml").write_text('target = "plate"\n')
    summary = _ingest(logs, out)
    assert summary.all_ingested
    assert not [f.file for f in summary.files if f.status == "skipped"]  # both read again
    assert trials().loc["a-1", "target"] == "plate"
    assert trials().loc["b", "target"] == "plate"
    summary = _ingest(logs, out)  # nothing changed: both parts reused
    assert sorted(f.status for f in summary.files) == ["skipped", "skipped"]


def test_rows_naming_a_log_that_is_not_there_are_said_and_exit_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from preshape.cli import main

    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", [TrialSpec("x", n_frames=60, t0_ns=T0)], events=False)
    (logs / LABELS_FILE).write_text(
        "log,trial_id,t_start_s,t_end_s\na.mcap,a-1,0,0.05\nA.mcap,a-2,0,0.05\n"
    )
    assert main(["ingest", str(logs), "--out", str(tmp_path / "tables"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert f"{logs / LABELS_FILE}, row 3: log 'A.mcap' is not among the logs read" in err
    trials = pd.read_parquet(tmp_path / "tables" / "trials.parquet")
    assert trials["trial_id"].tolist() == ["a-1"]  # the good row still cut its trial
