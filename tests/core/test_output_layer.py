"""Issue 29, data loss: the one output layer (:mod:`preshape.io`) replaces only what its
manifests say it wrote, never follows a link it did not make, never writes over a
non-regular file, takes one lock per folder, and leaves a run visibly complete or visibly not;
``make clean-data`` goes through it. Each case as a user meets it, through the commands."""

from __future__ import annotations

import os
import stat
import subprocess
from pathlib import Path
from typing import Any

import pytest

import preshape.io as io
from preshape.cli import main
from preshape.io import (
    MARKER,
    OutputPathError,
    atomic_dir,
    atomic_write_text,
    file_output,
    lock_path,
    output_dir,
    output_lock,
    read_manifest,
    require_complete,
    seal,
)
from tests.analysis.fixtures import random_study_specs, write_study

REPO = Path(__file__).resolve().parents[2]
SENSITIVITY_SMOKE = REPO / "sweeps" / "specs" / "sensitivity_smoke.toml"


def _user_folder(path: Path, **files: str) -> Path:
    """A user's folder with their files (name -> text; ``__`` stands for ``/``)."""
    path.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        target = path / name.replace("__", "/")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text)
    return path


def _snapshot(path: Path) -> dict[str, str]:
    return {
        p.relative_to(path).as_posix(): (p.read_text() if p.is_file() else "<dir>")
        for p in sorted(path.rglob("*"))
    }


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Complete tables and a replay run (sealed, as ingest and replay leave them)."""
    root = tmp_path_factory.mktemp("layer")
    w = write_study(root, random_study_specs(n_subjects=2))
    return {"root": root, "tables": w.tables, "replay": w.replay, "trial": w.trial_ids[0]}


# ---- class 1: ownership by manifest -----------------------------------------------------------


def test_synth_refuses_a_folder_that_only_looks_like_its_output(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 1: ``synth --out U`` where U holds a user's ``study.json`` and
    ``hmm.json`` (the names synth writes) is refused; nothing in U is deleted."""
    user = _user_folder(tmp_path / "U", **{"study.json": "my study", "hmm.json": "my model"})
    before = _snapshot(user)
    assert main(["synth", "--study", "smoke", "--out", str(user), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "not made by preshape" in err
    assert str(user) in err
    assert _snapshot(user) == before


def test_replay_refuses_a_folder_holding_run_json_and_trials_parquet(
    tmp_path: Path, study: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 1: ``replay --out U`` where U holds files named ``run.json`` and
    ``trials.parquet`` (not preshape's) is refused and U is untouched."""
    user = _user_folder(tmp_path / "U", **{"run.json": "{}", "trials.parquet": "mine"})
    before = _snapshot(user)
    argv = ["replay", "--all", "--tables", str(study["tables"]), "--model", str(tmp_path / "m")]
    assert main([*argv, "--out", str(user)]) == 2
    assert "not made by preshape" in capsys.readouterr().err
    assert _snapshot(user) == before


def test_analyze_refuses_an_out_holding_a_users_stats_json(
    tmp_path: Path, study: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 1: ``analyze --out U`` over a user's ``stats.json`` is refused: the
    file is not overwritten and U is not marked."""
    user = _user_folder(tmp_path / "U", **{"stats.json": '{"mine": 1}'})
    argv = ["analyze", "--tables", str(study["tables"]), "--replay", str(study["replay"])]
    # issue 28: a refused output is a usage error
    assert main([*argv, "--out", str(user), "--no-progress"]) == 2
    assert "not made by preshape" in capsys.readouterr().err
    assert _snapshot(user) == {"stats.json": '{"mine": 1}'}


def test_a_users_file_in_a_marked_folder_is_never_deleted_or_overwritten(tmp_path: Path) -> None:
    """Issue 29 class 1: a file the user dropped into a folder preshape made is foreign: the
    folder is not replaced (the message names the file); written in place, the file is kept,
    and writing over it is refused."""
    run = tmp_path / "run"
    with atomic_dir(run, "replay-run") as tmp:
        (tmp / "run.json").write_text("{}")
    (run / "notes.txt").write_text("my notes")
    with (
        pytest.raises(OutputPathError, match=r"did not write .*notes\.txt"),
        atomic_dir(run, "replay-run") as tmp,
    ):
        (tmp / "run.json").write_text("{}")
    assert (run / "notes.txt").read_text() == "my notes"
    report = tmp_path / "report"
    with output_dir(report, "analysis-report"):
        atomic_write_text(report / "stats.json", "{}")
    (report / "figures.csv").write_text("mine")
    with output_dir(report, "analysis-report"):
        atomic_write_text(report / "stats.json", '{"again": 1}')  # its own file: replaced
        with pytest.raises(OutputPathError, match="not among the files preshape wrote"):
            atomic_write_text(report / "figures.csv", "would overwrite")
    assert (report / "figures.csv").read_text() == "mine"
    manifest = read_manifest(report)
    assert manifest is not None
    assert manifest.complete
    assert sorted(manifest.files) == ["stats.json"]  # the user's file is not claimed


def test_the_manifest_is_deterministic_and_says_what_was_written(tmp_path: Path) -> None:
    """Issue 29 class 1: the manifest records kind, files, sizes and sha256, with the same
    bytes for the same content (sorted keys, no time stamps, no random ids)."""
    texts = []
    for name in ("a", "b"):
        with atomic_dir(tmp_path / name, "sweep") as tmp:
            (tmp / "sub").mkdir()
            (tmp / "sub" / "x.csv").write_text("1,2\n")
            (tmp / "sweep.json").write_text("{}")
        texts.append((tmp_path / name / MARKER).read_bytes())
    assert texts[0] == texts[1]
    manifest = read_manifest(tmp_path / "a")
    assert manifest is not None
    assert manifest.kind == "sweep"
    assert manifest.complete
    assert manifest.files["sub/x.csv"]["size"] == 4
    assert len(manifest.files["sub/x.csv"]["sha256"]) == 64


def test_a_plain_marker_of_an_older_preshape_is_not_a_manifest(tmp_path: Path) -> None:
    """Issue 29 class 1: a marker without the list of files (issue 12's plain text) does not
    make a folder replaceable: which of its files are preshape's is unknown."""
    old = _user_folder(tmp_path / "old", **{"trials.parquet": "t"})
    (old / MARKER).write_text("This folder was written by preshape; preshape may replace it.\n")
    with (
        pytest.raises(OutputPathError, match="not a preshape manifest"),
        atomic_dir(old, "replay-run"),
    ):
        pass
    assert (old / "trials.parquet").read_text() == "t"


# ---- class 2: sweep and sensitivity folders ---------------------------------------------------


def _tiny_sweep(tmp_path: Path) -> Path:
    spec = tmp_path / "tiny.toml"
    spec.write_text('[sweep]\nstudy = "smoke"\nname = "tiny"\n[grid]\ns_up = [3.0]\n')
    return spec


def test_sweep_refuses_a_report_dir_holding_the_users_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 2: ``sweep --report-dir U`` where U holds a user's ``report.md``,
    ``sweep.json`` and ``tables/points.csv`` is refused before the sweep runs."""
    user = _user_folder(
        tmp_path / "U",
        **{"report.md": "# mine", "sweep.json": "{}", "tables__points.csv": "a,b"},
    )
    before = _snapshot(user)
    argv = ["sweep", str(_tiny_sweep(tmp_path)), "--out", str(tmp_path / "runs")]
    assert main([*argv, "--report-dir", str(user)]) == 2
    assert "not made by preshape" in capsys.readouterr().err
    assert _snapshot(user) == before
    assert not (tmp_path / "runs").exists()  # refused before running


def test_sweep_refuses_the_current_folder_as_report_dir(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 2: ``sweep --report-dir .`` is refused (the current folder)."""
    here = _user_folder(tmp_path / "here", **{"report.md": "# mine"})
    spec = _tiny_sweep(tmp_path)
    monkeypatch.chdir(here)
    assert main(["sweep", str(spec), "--out", str(tmp_path / "runs"), "--report-dir", "."]) == 2
    assert "the current folder" in capsys.readouterr().err
    assert _snapshot(here) == {"report.md": "# mine"}


def test_sensitivity_refuses_a_users_runs_or_report_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 2: ``sensitivity --out U`` (a user's ``report.md``) and ``--runs U``
    (a user's ``sweep.json``) are refused before any sample runs; nothing is written."""
    report = _user_folder(tmp_path / "R", **{"report.md": "# mine"})
    runs = _user_folder(tmp_path / "S", **{"sweep.json": "{}"})
    argv = ["sensitivity", str(SENSITIVITY_SMOKE), "--no-progress"]
    assert main([*argv, "--runs", str(tmp_path / "new"), "--out", str(report)]) == 2
    assert "not made by preshape" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()
    assert main([*argv, "--runs", str(runs), "--out", str(tmp_path / "rep")]) == 2
    assert "not made by preshape" in capsys.readouterr().err
    assert _snapshot(report) == {"report.md": "# mine"}
    assert _snapshot(runs) == {"sweep.json": "{}"}


def test_a_report_folder_never_overwrites_a_users_points_csv(tmp_path: Path) -> None:
    """Issue 29 class 2: in a sweep report folder preshape made, a ``tables/points.csv`` the
    user put there is not overwritten by the report's write."""
    rep = tmp_path / "rep"
    with output_dir(rep, "sweep-report"):
        atomic_write_text(rep / "report.md", "# report")
    _user_folder(rep, **{"tables__points.csv": "my,points"})
    with output_dir(rep, "sweep-report"), pytest.raises(OutputPathError):
        atomic_write_text(rep / "tables" / "points.csv", "x")
    assert (rep / "tables" / "points.csv").read_text() == "my,points"


# ---- class 3: links are never followed --------------------------------------------------------


def _ingested(tmp_path: Path) -> tuple[Path, Path]:
    from tests.ingest.fixtures import TrialSpec, write_log

    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", [TrialSpec("S01-test-000", n_frames=20)])
    out = tmp_path / "tables"
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 0
    return logs, out


def test_a_symlinked_parts_folder_is_not_followed_by_a_reingest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 3: ``.ingest/parts`` replaced by a link to the user's folders: the
    re-ingest refuses (naming the link) and nothing at the link's target is deleted."""
    logs, out = _ingested(tmp_path)
    victim = _user_folder(tmp_path / "victim", **{"project__notes.txt": "keep", "b__c": "keep"})
    parts = out / ".ingest" / "parts"
    os.rename(parts, tmp_path / "parts.moved")
    parts.symlink_to(victim, target_is_directory=True)
    capsys.readouterr()
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 2  # refused: 2
    err = capsys.readouterr().err
    assert "symbolic link" in err
    assert "parts" in err
    assert _snapshot(victim) == {
        "b": "<dir>", "b/c": "keep", "project": "<dir>", "project/notes.txt": "keep"
    }  # fmt: skip


def test_a_symlink_inside_parts_is_neither_followed_nor_pruned(tmp_path: Path) -> None:
    """Issue 29 class 3: a link inside ``.ingest/parts`` (to the user's folder) is not
    followed by the pruning: the re-ingest is refused, and pruning alone leaves the link and
    its target as they are."""
    from preshape.ingest.run import _prune_parts

    logs, out = _ingested(tmp_path)
    victim = _user_folder(tmp_path / "victim", **{"thesis.tex": "years"})
    link = out / ".ingest" / "parts" / "0000stale"
    link.symlink_to(victim, target_is_directory=True)
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 2  # refused: 2
    _prune_parts(out / ".ingest" / "parts", keep=set())
    assert link.is_symlink()
    assert _snapshot(victim) == {"thesis.tex": "years"}


def test_a_dangling_symlink_named_like_the_lock_creates_nothing(
    tmp_path: Path, study: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 3: a dangling link where the lock file goes: the command refuses, and
    no file appears at the link's target (the lock is opened with ``O_NOFOLLOW``)."""
    out = tmp_path / "run"
    target = tmp_path / "elsewhere" / "created_by_the_lock"
    (tmp_path / "elsewhere").mkdir()
    lock_path(out).symlink_to(target)
    argv = ["replay", "--all", "--tables", str(study["tables"]), "--model", str(tmp_path / "m")]
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "is a symbolic link or another kind of file; refusing to follow" in err
    assert "Traceback" not in err
    with pytest.raises(OutputPathError, match="symbolic link"), output_dir(out, "ingest-tables"):
        pass
    with pytest.raises(OutputPathError, match="symbolic link"), output_lock(lock_path(out), "x"):
        pass
    assert not os.path.lexists(target)
    assert lock_path(out).is_symlink()  # left as it was


# ---- class 4: make clean-data -----------------------------------------------------------------


def _make_clean(*variables: str) -> subprocess.CompletedProcess[str]:
    argv = ["make", "--no-print-directory", "-C", str(REPO), "clean-data", *variables]
    return subprocess.run(argv, capture_output=True, text=True, check=False)


def test_clean_data_keeps_the_users_files_and_takes_a_path_with_a_space(tmp_path: Path) -> None:
    """Issue 29 class 4: ``make clean-data DATA='my data'`` cleans that one folder (not
    ``my/``); it removes only the files manifests list: a user's file inside a marked folder,
    a user's ``hmm.json`` under ``models/`` and a user's ``.settings/`` stay."""
    data, reports = tmp_path / "my data", tmp_path / "reports"
    decoy = _user_folder(tmp_path / "my", **{"keep.txt": "not DATA"})
    with output_dir(data / "tables" / "paper", "ingest-tables"):
        (data / "tables" / "paper" / "trials.parquet").write_text("t")
    (data / "tables" / "paper" / "my_notes.txt").write_text("mine")  # dropped in later
    with file_output(data / "models" / "paper" / "hmm.json", "model"):
        atomic_write_text(data / "models" / "paper" / "hmm.json", "m")
    _user_folder(data / "models" / "mine", **{"hmm.json": "my model", "hmm_v2.json": "mine"})
    _user_folder(data / ".settings" / "mine", tables="my settings")
    io.stamp(data / ".settings" / "paper" / "tables", "raw=x\n", kind="make-settings")
    done = _make_clean(f"DATA={data}", f"REPORTS={reports}")
    assert done.returncode == 0, done.stderr
    assert _snapshot(data) == {
        ".settings": "<dir>",
        ".settings/mine": "<dir>",
        ".settings/mine/tables": "my settings",
        "models": "<dir>",
        "models/mine": "<dir>",
        "models/mine/hmm.json": "my model",
        "models/mine/hmm_v2.json": "mine",
        "tables": "<dir>",
        "tables/paper": "<dir>",
        "tables/paper/my_notes.txt": "mine",
    }
    assert _snapshot(decoy) == {"keep.txt": "not DATA"}


@pytest.mark.parametrize("which", ["root", "home", "dotdot", "checkout"])
def test_clean_data_refuses_the_root_home_parent_and_checkout(
    which: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 29 class 4: ``DATA=/``, ``~``, ``..`` and the checkout are refused before
    anything is walked (``make clean-data`` and ``preshape clean``)."""
    value = {"root": "/", "home": "~", "dotdot": "..", "checkout": str(REPO)}[which]
    monkeypatch.setattr(
        "preshape.outputs_clean._marked_folders", lambda root: pytest.fail(f"walked {root}")
    )
    with pytest.raises(OutputPathError, match="refusing to clean"):
        io.clean([value])
    monkeypatch.chdir(REPO)  # make runs in the checkout: `..` is its parent
    assert main(["clean", value]) == 2
    done = _make_clean(f"DATA={value}", f"REPORTS={tmp_path / 'none'}")
    assert done.returncode != 0
    assert "refusing to clean" in done.stderr


# ---- class 5: never over a non-regular file, never over a user's file -------------------------


def test_replay_out_mcap_onto_a_fifo_or_dev_null_is_refused(
    tmp_path: Path, study: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 5: ``replay --out-mcap FIFO`` and ``--out-mcap /dev/null`` are
    refused before the replay; the FIFO is still a FIFO and /dev/null a character device."""
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    argv = ["replay", study["trial"], "--tables", str(study["tables"])]
    argv += ["--model", str(tmp_path / "m.json"), "--out", str(tmp_path / "run")]
    for target, what in ((fifo, "a FIFO"), (Path("/dev/null"), "a character device")):
        assert main([*argv, "--out-mcap", str(target)]) == 2
        err = capsys.readouterr().err
        assert f"is {what}; refusing to write over it" in err
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert stat.S_ISCHR(os.lstat("/dev/null").st_mode)
    assert not (tmp_path / "run").exists()


def test_train_out_onto_a_fifo_or_a_users_file_is_refused(
    tmp_path: Path, study: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 5: ``train --out`` onto a FIFO, or onto a user's file in a folder
    preshape did not make, is refused before the fit and leaves them as they were."""
    fifo = tmp_path / "hmm.json"
    os.mkfifo(fifo)
    # issue 28: a refused output is a usage error
    assert main(["train", "--tables", str(study["tables"]), "--out", str(fifo)]) == 2
    assert "is a FIFO; refusing to write over it" in capsys.readouterr().err
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    mine = _user_folder(tmp_path / "models", **{"hmm.json": "my model"})
    argv = ["train", "--tables", str(study["tables"]), "--out", str(mine / "hmm.json")]
    assert main(argv) == 2  # issue 28: a refused output is a usage error
    assert "preshape has no record of writing it" in capsys.readouterr().err
    assert (mine / "hmm.json").read_text() == "my model"


def test_train_replaces_only_the_model_it_wrote(tmp_path: Path, study: dict[str, Any]) -> None:
    """Issue 29 class 5: the model folder train makes is a ``model`` output: a second train
    replaces its own model and report (make's pipeline), and nothing else is claimed."""
    out = tmp_path / "models" / "paper" / "hmm.json"
    for _ in range(2):
        assert main(["train", "--tables", str(study["tables"]), "--out", str(out)]) == 0
    manifest = read_manifest(out.parent)
    assert manifest is not None
    assert manifest.kind == "model"
    assert sorted(manifest.files) == ["hmm.json", "hmm.train.json"]


def test_a_single_file_in_a_users_folder_is_written_only_if_absent(tmp_path: Path) -> None:
    """Issue 29 class 5: in a folder preshape did not make, a file is created (no replace,
    ``link(2)``) but never written over; a directory or a link at the path is refused."""
    mine = _user_folder(tmp_path / "mine", **{"thesis.tex": "years"})
    atomic_write_text(mine / "new.txt", "first")
    with pytest.raises(OutputPathError, match="no record of writing it"):
        atomic_write_text(mine / "new.txt", "second")
    assert (mine / "new.txt").read_text() == "first"
    (mine / "folder").mkdir()
    (mine / "link").symlink_to(mine / "thesis.tex")
    for path, what in (("folder", "a directory"), ("link", "a symbolic link")):
        with pytest.raises(OutputPathError, match=what):
            atomic_write_text(mine / path, "x")
    assert (mine / "thesis.tex").read_text() == "years"


def test_hmm_save_refuses_a_fifo(tmp_path: Path) -> None:
    """Issue 29 class 5: ``GaussianHMM.save`` onto a FIFO is refused (it never blocks on it
    or replaces it)."""
    from tests.replay import kit

    fifo = tmp_path / "hmm.json"
    os.mkfifo(fifo)
    with pytest.raises(OutputPathError, match="a FIFO"):
        kit.hmm(kit.configurations()).save(fifo)
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)


# ---- class 6: links as --out, another command's folder, one lock ------------------------------


def test_an_out_that_is_a_symlink_is_refused_clearly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 6: ``synth --out LINK`` is refused with a message (the link is not
    renamed away, and no raw NotADirectoryError comes later)."""
    real = tmp_path / "real"
    real.mkdir()
    link = tmp_path / "link"
    link.symlink_to(real, target_is_directory=True)
    for _ in range(2):
        assert main(["synth", "--study", "smoke", "--out", str(link), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert "is a symbolic link; refusing to follow it" in err
        assert "Traceback" not in err
        assert "NotADirectoryError" not in err
    assert link.is_symlink()
    assert os.readlink(link) == str(real)
    assert list(real.iterdir()) == []


def test_replay_and_synth_refuse_an_ingests_tables(
    tmp_path: Path, study: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 6: ``replay --out`` or ``synth --out`` pointed at an ingest's tables
    (another kind of preshape output) is refused; the tables stay."""
    tables = tmp_path / "tables"
    with output_dir(tables, "ingest-tables"):
        (tables / "trials.parquet").write_text("tables")
    argv = ["replay", "--all", "--tables", str(study["tables"]), "--model", str(tmp_path / "m")]
    assert main([*argv, "--out", str(tables)]) == 2
    assert "holds a preshape ingest-tables output" in capsys.readouterr().err
    assert main(["synth", "--study", "smoke", "--out", str(tables), "--no-progress"]) == 2
    assert "holds a preshape ingest-tables output" in capsys.readouterr().err
    assert (tables / "trials.parquet").read_text() == "tables"


def test_replay_all_and_analyze_in_one_folder_take_the_same_lock(
    tmp_path: Path,
    study: dict[str, Any],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Issue 29 class 6: the lock of a folder is one file whether it is swapped
    (``atomic_dir``: replay) or written in place (``output_dir``: analyze), so a replay
    writing F makes an analyze into F wait and refuse."""
    monkeypatch.setenv("PRESHAPE_LOCK_TIMEOUT", "0")
    shared = tmp_path / "F"
    with atomic_dir(shared, "replay-run") as tmp:  # a replay --all into F, still running
        (tmp / "x").write_text("")
        argv = ["analyze", "--tables", str(study["tables"]), "--replay", str(study["replay"])]
        assert main([*argv, "--out", str(shared), "--no-progress"]) == 1
        assert "being written by another preshape run" in capsys.readouterr().err
        with (
            pytest.raises(OutputPathError, match="being written"),
            output_dir(shared, "analysis-report"),
        ):
            pass


# ---- class 7: visibly complete or visibly not -------------------------------------------------


def test_a_kill_between_the_two_renames_leaves_the_old_run_or_a_refused_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 29 class 7: out of space (or killed) after the first rename of a swap: either the
    old complete run is back in place, or nothing readers accept is there; the next run puts
    the old one back before it starts."""
    run = tmp_path / "run"
    with atomic_dir(run, "replay-run") as tmp:
        (tmp / "trials.parquet").write_text("old trials")
        (tmp / "frames.parquet").write_text("old frames")
    real = os.replace
    swaps = (str(run), str(tmp_path / ".run.old"))
    calls: list[str] = []

    def fails_after_the_first(src: str, dst: str) -> None:
        if str(dst) in swaps:  # the two renames of the swap (and the put-back)
            calls.append(str(dst))
            if len(calls) > 1:
                raise OSError(28, "No space left on device")
        real(src, dst)

    def a_new_run() -> None:
        with atomic_dir(run, "replay-run") as tmp:
            (tmp / "trials.parquet").write_text("new trials")
            (tmp / "frames.parquet").write_text("new frames, longer")

    monkeypatch.setattr(os, "replace", fails_after_the_first)
    with pytest.raises(OSError, match="No space"):
        a_new_run()
    monkeypatch.setattr(os, "replace", real)
    # the put-back failed too (no space): no run at `run`, readers refuse
    with pytest.raises(OutputPathError, match="not found"):
        require_complete(run, "replay-run")

    def the_next_run_starts() -> None:
        with atomic_dir(run, "replay-run"):  # it puts the old run back before anything else
            assert (run / "frames.parquet").read_text() == "old frames"
            require_complete(run, "replay-run")
            raise RuntimeError("and fails")

    with pytest.raises(RuntimeError, match="and fails"):
        the_next_run_starts()
    # a successful put-back: the old complete run is there
    calls.clear()

    def fails_once_on_the_second(src: str, dst: str) -> None:
        if str(dst) in swaps:
            calls.append(str(dst))
            if len(calls) == 2:
                raise OSError(28, "No space left on device")
        real(src, dst)

    monkeypatch.setattr(os, "replace", fails_once_on_the_second)
    with pytest.raises(OSError, match="No space"):
        a_new_run()
    monkeypatch.setattr(os, "replace", real)
    require_complete(run, "replay-run")
    assert (run / "frames.parquet").read_text() == "old frames"  # the old run, complete


def test_analyze_killed_midway_leaves_a_report_folder_readers_refuse(
    tmp_path: Path, study: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 7: a run that wrote new CSVs and died before ``stats.json``: the
    report folder says incomplete, and ``report`` refuses it (naming the folder) rather than
    mixing new CSVs with the old ``stats.json``."""
    out = tmp_path / "report"
    argv = ["--tables", str(study["tables"]), "--replay", str(study["replay"]), "--out", str(out)]
    assert main(["analyze", *argv, "--no-progress"]) == 0
    require_complete(out, "analysis-report", ["stats.json"])

    def killed_before_stats_json() -> None:
        with output_dir(out, "analysis-report"):
            atomic_write_text(out / "completion_trials.csv", "new,run\n")
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        killed_before_stats_json()
    capsys.readouterr()
    assert main(["report", *argv, "--no-figures"]) == 1
    err = capsys.readouterr().err
    assert "incomplete" in err
    assert str(out) in err
    assert main(["analyze", *argv, "--no-progress"]) == 0  # a new run makes it complete again
    require_complete(out, "analysis-report")


def test_an_ingest_killed_between_its_tables_leaves_tables_readers_refuse(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 7: a re-ingest killed after renaming one table into place: the folder
    says incomplete, and replay and train refuse it (no ``trials.parquet`` of one run read
    with the ``frames.parquet`` of another)."""
    from tests.ingest.fixtures import TrialSpec, write_log

    logs, out = _ingested(tmp_path)
    write_log(logs / "b.mcap", [TrialSpec("S02-test-000", n_frames=30)])
    real = os.replace
    calls: list[str] = []

    def killed_after_the_first_table(src: str, dst: str) -> None:
        if str(dst).endswith(".parquet") and Path(dst).parent == out:
            calls.append(str(dst))
            if len(calls) > 1:
                raise KeyboardInterrupt
        real(src, dst)

    monkeypatch.setattr(os, "replace", killed_after_the_first_table)
    with pytest.raises(KeyboardInterrupt):
        main(["ingest", str(logs), "--out", str(out), "--quiet"])
    monkeypatch.setattr(os, "replace", real)
    assert len(calls) == 2
    with pytest.raises(OutputPathError, match="incomplete"):
        require_complete(out, "ingest-tables")
    capsys.readouterr()
    from tests.replay import kit

    model = tmp_path / "m.json"
    kit.hmm(kit.configurations()).save(model)
    replay = ["replay", "--all", "--tables", str(out), "--model", str(model)]
    # issue 28: incomplete tables are bad input content
    assert main([*replay, "--out", str(tmp_path / "run")]) == 1
    assert f"{out}: incomplete" in capsys.readouterr().err
    assert main(["train", "--tables", str(out), "--out", str(tmp_path / "t" / "hmm.json")]) == 1
    assert f"{out}: incomplete" in capsys.readouterr().err


def test_readers_refuse_a_folder_whose_files_do_not_match_its_manifest(tmp_path: Path) -> None:
    """Issue 29 class 7: a listed file changed after the run (another run's table copied in)
    or missing, and a folder without a manifest, are refused by :func:`require_complete`."""
    tables = tmp_path / "tables"
    tables.mkdir()
    (tables / "trials.parquet").write_text("run A")
    (tables / "frames.parquet").write_text("run A frames")
    with pytest.raises(OutputPathError, match=r"no \.preshape-output manifest"):
        require_complete(tables, "ingest-tables")
    seal(tables, "ingest-tables")
    require_complete(tables, "ingest-tables")
    with pytest.raises(OutputPathError, match="expected a replay-run"):
        require_complete(tables, "replay-run")
    (tables / "frames.parquet").write_text("run B frames, longer")
    with pytest.raises(OutputPathError, match="does not match"):
        require_complete(tables, "ingest-tables")
    require_complete(tables, "ingest-tables", ["trials.parquet"])  # a reader of one file
    (tables / "trials.parquet").unlink()
    with pytest.raises(OutputPathError, match="missing"):
        require_complete(tables, "ingest-tables", ["trials.parquet"])


def test_an_in_place_rerun_records_what_changed_and_nothing_else(tmp_path: Path) -> None:
    """Issue 29 class 7: a re-run in place records the new content of a file it rewrote (even
    of the same size) and the same entries for what it left, so its manifest always says
    which bytes are the run's."""
    out = tmp_path / "tables"
    with output_dir(out, "ingest-tables"):
        (out / "kept.parquet").write_text("AAAA")
        (out / "rewritten.parquet").write_text("BBBB")
    first = read_manifest(out)
    with output_dir(out, "ingest-tables"):
        atomic_write_text(out / "rewritten.parquet", "CCCC")  # same size, other bytes
    second = read_manifest(out)
    assert first is not None
    assert second is not None
    assert second.files["kept.parquet"] == first.files["kept.parquet"]
    assert second.files["rewritten.parquet"]["size"] == 4
    assert second.files["rewritten.parquet"]["sha256"] == io.file_sha256(out / "rewritten.parquet")
    assert second.files["rewritten.parquet"] != first.files["rewritten.parquet"]


def test_a_run_killed_while_writing_its_manifest_blocks_nothing(tmp_path: Path) -> None:
    """Issue 29 class 7: the temporary manifest a run killed mid-write leaves is preshape's:
    it is neither a foreign file (the folder may still be replaced) nor left by the next run
    or by clean."""
    run = tmp_path / "run"
    with atomic_dir(run, "replay-run") as tmp:
        (tmp / "run.json").write_text("{}")
    leftover = run / f"{MARKER}.k1ll3d_0.tmp"
    leftover.write_text('{"half": ')
    with atomic_dir(run, "replay-run") as tmp:  # not refused as holding a foreign file
        (tmp / "run.json").write_text('{"new": 1}')
    tables = tmp_path / "tables"
    with output_dir(tables, "ingest-tables"):
        (tables / "trials.parquet").write_text("t")
    (tables / f"{MARKER}.k1ll3d_0.tmp").write_text('{"half": ')
    with output_dir(tables, "ingest-tables"):
        pass
    assert sorted(p.name for p in tables.iterdir()) == [MARKER, "trials.parquet"]
    (tables / f"{MARKER}.k1ll3d_1.tmp").write_text('{"half": ')
    io.clean([tmp_path])
    assert not tmp_path.exists() or list(tmp_path.iterdir()) == []
