"""Issue 12, output safety: no command deletes, replaces or writes into a folder preshape did
not make; the always-refused folders; names that become paths; the lock two runs share; and
what killed runs leave behind.

Unit tests of :mod:`preshape.io` first, then the commands where a user meets each rule.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from preshape.cli import main
from preshape.io import (
    MARKER,
    Manifest,
    OutputPathError,
    atomic_dir,
    check_output_dir,
    lock_path,
    output_dir,
    output_lock,
    safe_component,
    safe_name,
)

REPO = Path(__file__).resolve().parents[2]


def _user_folder(path: Path) -> Path:
    path.mkdir(parents=True)
    (path / "thesis.tex").write_text("years of work")
    (path / "data").mkdir()
    (path / "data" / "raw.csv").write_text("1,2,3")
    return path


def _untouched(path: Path) -> None:
    assert (path / "thesis.tex").read_text() == "years of work"
    assert (path / "data" / "raw.csv").read_text() == "1,2,3"
    assert not (path / MARKER).exists()


# ---- the helpers ------------------------------------------------------------------------------


def test_atomic_dir_refuses_a_folder_preshape_did_not_make(tmp_path: Path) -> None:
    user = _user_folder(tmp_path / "mine")
    with (
        pytest.raises(OutputPathError, match=r"mine exists, is not empty and was not made"),
        atomic_dir(user, "replay-run") as tmp,
    ):
        (tmp / "x").write_text("would replace the user's files")
    _untouched(user)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]  # no temporary, no lock


def test_a_folder_atomic_dir_made_carries_the_marker_and_may_be_replaced(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with atomic_dir(out, "replay-run") as tmp:
        (tmp / "a.txt").write_text("first")
    assert (out / MARKER).is_file()
    with atomic_dir(out, "replay-run") as tmp:
        (tmp / "b.txt").write_text("second")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "b.txt"]
    empty = tmp_path / "empty"
    empty.mkdir()  # an empty folder holds nothing to lose
    with atomic_dir(empty, "replay-run") as tmp:
        (tmp / "c.txt").write_text("third")
    assert (empty / "c.txt").is_file()


def test_file_names_never_make_a_folder_preshapes(tmp_path: Path) -> None:
    """Issue 29 class 1: a folder holding files named like synth's (``study.json`` and
    ``hmm.json``) is no output of preshape's: without a manifest it is refused, whatever its
    files are called (the "legacy" file-name rule is gone)."""
    old = tmp_path / "old_synth"
    old.mkdir()
    (old / "study.json").write_text("{}")
    (old / "hmm.json").write_text("{}")
    with pytest.raises(OutputPathError, match="not made by preshape"):
        check_output_dir(old, "synth-study")
    with (
        pytest.raises(OutputPathError, match="not made by preshape"),
        atomic_dir(old, "synth-study"),
    ):
        pass
    assert sorted(p.name for p in old.iterdir()) == ["hmm.json", "study.json"]


@pytest.mark.parametrize("which", ["root", "home", "cwd", "parent", "checkout"])
def test_the_always_refused_folders(
    which: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    home = tmp_path / "home"
    work = home / "work"
    work.mkdir(parents=True)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(work)
    target = {
        "root": Path("/"),
        "home": Path("~").expanduser(),
        "cwd": Path("."),
        "parent": Path(".."),
        "checkout": REPO,
    }[which]
    with pytest.raises(OutputPathError, match="refusing to use it as an output folder"):
        check_output_dir(target, "ingest-tables")
    with pytest.raises(OutputPathError), atomic_dir(target, "replay-run"):
        pass
    with pytest.raises(OutputPathError), output_dir(target, "ingest-tables"):
        pass
    assert sorted(p.name for p in work.iterdir()) == []
    assert not (home / MARKER).exists()


def test_a_killed_runs_leftovers_are_cleaned_by_the_next_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with atomic_dir(out, "replay-run") as tmp:
        (tmp / "a.txt").write_text("first")
    stale = tmp_path / ".run.k1ll3d_x.tmp"  # mkdtemp's name for a run killed while writing
    stale.mkdir()
    (stale / MARKER).write_bytes(Manifest("replay-run", False).to_bytes())  # as atomic_dir's
    (stale / "frames.parquet").write_bytes(b"\0" * 1000)
    sibling = tmp_path / ".run.2.abcdefgh.tmp"  # another output's (run.2): not ours to remove
    sibling.mkdir()
    with atomic_dir(out, "replay-run") as tmp:
        (tmp / "b.txt").write_text("second")
    assert not stale.exists()
    assert sibling.exists()
    # in place: a part file a killed ingest left in the table folder
    tables = tmp_path / "tables"
    with output_dir(tables, "ingest-tables"):
        (tables / ".frames.parquet.q1w2e3r4.parquet.tmp").write_bytes(b"partial")
        (tables / "trials.parquet").write_bytes(b"kept")
    with output_dir(tables, "ingest-tables"):
        pass
    assert sorted(p.name for p in tables.iterdir()) == [MARKER, "trials.parquet"]


def test_a_run_killed_between_its_two_renames_leaves_the_old_output(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with atomic_dir(out, "replay-run") as tmp:
        (tmp / "a.txt").write_text("first")
    os.replace(out, tmp_path / ".run.old")  # killed right after the first rename
    with pytest.raises(RuntimeError), atomic_dir(out, "replay-run"):
        raise RuntimeError("this run fails too")
    assert (out / "a.txt").read_text() == "first"  # the old output was put back


def test_names_that_become_paths() -> None:
    for good in ("paper_neighbourhood", "S01-test-000", "fig7_knob_to_plate", "a.b"):
        assert safe_name(good, "name") == good
    for bad in (".", "..", "", "../x", "a/b", ".hidden", "-rf", "x" * 129, "a b", "é"):
        with pytest.raises(OutputPathError, match="cannot name a file or folder"):
            safe_name(bad, "sweep name")
    assert safe_component("..") == "_."
    assert safe_component(".") == "_"
    assert safe_component("") == "_"
    assert safe_component("../../etc/passwd") == "_._.._etc_passwd"
    for text in (".", "..", "a/../b", "-x", "ok"):
        safe_name(safe_component(text), "sanitised")  # always a valid component


def test_the_lock_refuses_a_second_writer_after_the_timeout(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PRESHAPE_LOCK_TIMEOUT", "0")
    lock = tmp_path / ".out.lock"
    with (
        output_lock(lock, "out"),
        pytest.raises(OutputPathError, match="being written by another preshape run"),
        output_lock(lock, "out"),
    ):
        pass
    assert not lock.exists()  # removed by its holder
    with output_lock(lock, "out"):  # free again
        pass


def test_a_waiting_writer_gets_the_lock_when_the_first_is_done(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("PRESHAPE_LOCK_TIMEOUT", "60")
    lock = tmp_path / ".out.lock"
    held = threading.Event()
    release = threading.Event()
    order: list[str] = []

    def first() -> None:
        with output_lock(lock, "out"):
            held.set()
            release.wait(30)
            order.append("first done")

    thread = threading.Thread(target=first)
    thread.start()
    held.wait(30)
    timer = threading.Timer(0.3, release.set)
    timer.start()
    with output_lock(lock, "out"):
        order.append("second in")
    thread.join()
    assert order == ["first done", "second in"]
    assert "waiting for another run writing out" in capsys.readouterr().err


def test_a_bad_lock_timeout_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PRESHAPE_LOCK_TIMEOUT", "soon")
    with (
        pytest.raises(OutputPathError, match="PRESHAPE_LOCK_TIMEOUT"),
        output_lock(tmp_path / ".x.lock", "x"),
    ):
        pass


# ---- the commands -----------------------------------------------------------------------------


def test_replay_refuses_an_out_holding_the_users_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    user = _user_folder(tmp_path / "mine")
    argv = ["replay", "T1", "--tables", str(tmp_path / "t"), "--model", str(tmp_path / "m.json")]
    assert main([*argv, "--out", str(user)]) == 2
    err = capsys.readouterr().err
    assert "not made by preshape" in err
    assert str(user) in err
    assert "Traceback" not in err
    _untouched(user)


def test_replay_refuses_the_home_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    home = _user_folder(tmp_path / "home")
    monkeypatch.setenv("HOME", str(home))
    argv = ["replay", "--all", "--tables", str(tmp_path), "--model", str(tmp_path / "m.json")]
    assert main([*argv, "--out", str(Path("~").expanduser())]) == 2
    assert "the home folder" in capsys.readouterr().err
    _untouched(home)


def test_synth_refuses_an_out_holding_the_users_files_before_simulating(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    user = _user_folder(tmp_path / "mine")
    assert main(["synth", "--study", "smoke", "--out", str(user), "--no-progress"]) == 2
    assert "not made by preshape" in capsys.readouterr().err
    _untouched(user)


def test_ingest_refuses_an_out_holding_the_users_files_and_the_current_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    user = _user_folder(tmp_path / "mine")
    logs = tmp_path / "logs"
    logs.mkdir()
    assert main(["ingest", str(logs), "--out", str(user), "--quiet"]) == 2  # refused: 2
    err = capsys.readouterr().err
    assert "not made by preshape" in err
    assert "Traceback" not in err
    _untouched(user)
    monkeypatch.chdir(user)
    assert main(["ingest", str(logs), "--out", ".", "--quiet"]) == 2  # refused: 2
    assert "the current folder" in capsys.readouterr().err
    _untouched(user)


def test_a_second_ingest_into_one_out_refuses_with_a_message(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from tests.ingest.fixtures import TrialSpec, write_log

    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", [TrialSpec("S01-test-000", n_frames=20)])
    out = tmp_path / "tables"
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 0
    capsys.readouterr()
    monkeypatch.setenv("PRESHAPE_LOCK_TIMEOUT", "0")
    with output_lock(lock_path(out), str(out)):  # the first ingest, still running
        assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 2  # refused: 2
    err = capsys.readouterr().err
    assert "being written by another preshape run" in err
    assert "Traceback" not in err
    assert (out / "trials.parquet").is_file()  # the first run's tables are untouched


def test_analyze_and_report_refuse_an_out_holding_the_users_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    user = _user_folder(tmp_path / "mine")
    tables = tmp_path / "tables"
    tables.mkdir()
    (tables / "trials.parquet").write_bytes(b"")
    common = ["--tables", str(tables), "--replay", str(tmp_path / "run"), "--out", str(user)]
    # issue 28: a refused output is a usage error
    assert main(["analyze", *common, "--no-progress"]) == 2
    assert "not made by preshape" in capsys.readouterr().err
    assert main(["report", *common]) == 2  # issue 28: a refused output is a usage error
    assert "not made by preshape" in capsys.readouterr().err
    _untouched(user)


def test_sweep_refuses_an_out_holding_the_users_files_before_running(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    user = _user_folder(tmp_path / "mine")
    spec = tmp_path / "tiny.toml"
    spec.write_text('[sweep]\nstudy = "smoke"\nname = "tiny"\n[grid]\ns_up = [3.0]\n')
    code = main(["sweep", str(spec), "--out", str(user), "--report-dir", str(tmp_path / "r")])
    assert code == 2
    assert "not made by preshape" in capsys.readouterr().err
    _untouched(user)
    assert not (tmp_path / "r").exists()


def test_a_folder_named_like_a_run_is_not_replaced_by_replay(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 1: ``replay --out U`` where U merely holds files named ``run.json`` and
    ``trials.parquet`` (a user's, or a run of a preshape too old to write manifests) is
    refused and left as it is. (Issue 12 adopted such a folder by those two names; that rule is
    the data loss of class 1, so it is gone: the folder has to be removed by its owner.)"""
    old = _user_folder(tmp_path / "run")
    (old / "run.json").write_text('{"mine": true}')
    (old / "trials.parquet").write_bytes(b"my table")
    argv = ["replay", "--all", "--tables", str(tmp_path / "t"), "--model", str(tmp_path / "m")]
    assert main([*argv, "--out", str(old)]) == 2
    err = capsys.readouterr().err
    assert "not made by preshape" in err
    assert str(old) in err
    _untouched(old)
    assert (old / "run.json").read_text() == '{"mine": true}'
    assert (old / "trials.parquet").read_bytes() == b"my table"
