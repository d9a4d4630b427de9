"""Issue 29, second review of the output layer: the defects an adversarial reviewer found
left in the fixes of classes 4, 6, 7 (a killed run's folder adopting a user's file, a user's
file named like the lock, ``..`` in ``--out``, ``clean`` counting a kept file twice). Each
case as the reviewer met it."""

from __future__ import annotations

import json
import os
import signal
from dataclasses import dataclass
from pathlib import Path

import pytest

import preshape.io as io
from preshape.cli import main
from preshape.io import (
    JOURNAL,
    MARKER,
    OutputPathError,
    atomic_dir,
    atomic_write_text,
    lock_path,
    output_dir,
    output_lock,
    read_manifest,
)
from tests.ingest.fixtures import TrialSpec, write_log


def _killed_ingest(logs: Path, out: Path) -> None:
    """``preshape ingest logs --out out`` killed with SIGKILL right after its first table is
    renamed into place (the manifest then says ``complete: false``): a forked child, so no
    ``finally`` and no exception handler runs, as under ``kill -9``."""
    pid = os.fork()
    if pid == 0:  # the child: the ingest, killed at its first table
        try:
            real_replace, real_link = os.replace, os.link

            def kill_after(dst: object) -> None:
                if str(dst).endswith(".parquet") and Path(str(dst)).parent == out:
                    os.kill(os.getpid(), signal.SIGKILL)

            def replace(src: str, dst: str) -> None:
                real_replace(src, dst)
                kill_after(dst)

            def link(src: str, dst: str, **kwargs: object) -> None:
                real_link(src, dst, **kwargs)  # type: ignore[arg-type]
                kill_after(dst)

            os.replace, os.link = replace, link  # type: ignore[assignment]
            main(["ingest", str(logs), "--out", str(out), "--quiet", "--workers", "1"])
        finally:
            os._exit(3)  # not killed: the test fails on the status below
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status)
    assert os.WTERMSIG(status) == signal.SIGKILL
    manifest = read_manifest(out)
    assert manifest is not None
    assert not manifest.complete


def _logs(tmp_path: Path) -> Path:
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", [TrialSpec("S01-test-000", n_frames=20)])
    write_log(logs / "b.mcap", [TrialSpec("S02-test-000", n_frames=20)])
    return logs


def test_a_killed_ingests_folder_does_not_adopt_a_file_dropped_in_later(tmp_path: Path) -> None:
    """Issue 29 class 4: ``ingest`` killed -9 while its manifest says incomplete, then the
    user's ``notes.txt`` dropped in: the re-run neither lists it nor replaces it, and
    ``clean`` keeps it -- both after the re-run and straight after the kill."""
    logs = _logs(tmp_path)
    out = tmp_path / "t2"
    _killed_ingest(logs, out)
    (out / "notes.txt").write_text("my notes\n")
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 0
    manifest = read_manifest(out)
    assert manifest is not None
    assert manifest.complete
    assert "notes.txt" not in manifest.files
    assert "trials.parquet" in manifest.files
    assert not (out / JOURNAL).exists()
    summary = io.clean([out], log=lambda m: None)
    assert (out / "notes.txt").read_text() == "my notes\n"
    assert summary.kept == [out / "notes.txt"]
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]

    again = tmp_path / "t3"  # clean straight after the kill
    _killed_ingest(logs, again)
    (again / "notes.txt").write_text("my notes\n")
    summary = io.clean([again], log=lambda m: None)
    assert summary.kept == [again / "notes.txt"]
    assert sorted(p.name for p in again.iterdir()) == ["notes.txt"]
    assert summary.removed_files > 0  # the killed run's own tables and parts went


def test_an_incomplete_folder_owns_only_what_its_run_journaled(tmp_path: Path) -> None:
    """Issue 29 class 7: a failed in-place run leaves an incomplete manifest and a journal of
    the files it wrote; a file dropped in afterwards is foreign to the next run (never
    overwritten: refused, naming it) and to ``clean`` (kept), while the run's own files, its
    temporary leftovers among them, are removed."""
    out = tmp_path / "root" / "report"
    leftover = out / ".b.csv.k1ll3d.tmp"  # what atomic_path leaves when killed

    def killed() -> None:
        with output_dir(out, "analysis-report"):
            atomic_write_text(out / "a.csv", "mine")
            leftover.write_text("half")
            io.record_temporary(leftover)  # as atomic_path records its temporary file
            raise KeyboardInterrupt

    def rerun() -> None:
        with output_dir(out, "analysis-report"):
            assert not leftover.exists()  # the killed run's temporary file: removed
            atomic_write_text(out / "b.csv", "new")

    with pytest.raises(KeyboardInterrupt):
        killed()
    (out / "b.csv").write_text("the user's, named like an output")
    with pytest.raises(OutputPathError, match="not among the files preshape wrote"):
        rerun()
    assert (out / "b.csv").read_text() == "the user's, named like an output"
    summary = io.clean([tmp_path / "root"], log=lambda m: None)
    assert summary.kept == [out / "b.csv"]
    assert sorted(p.name for p in out.iterdir()) == ["b.csv"]


def test_a_reingest_prunes_only_the_parts_preshape_wrote(tmp_path: Path) -> None:
    """Issue 29 class 3/4: the user's folder and file in ``.ingest/parts`` and their file in a
    part no log uses any more survive a re-ingest, which removes that part's own files."""
    logs = _logs(tmp_path)
    out = tmp_path / "tables"
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 0
    parts = out / ".ingest" / "parts"
    before = {p.name for p in parts.iterdir()}
    (parts / "mine").mkdir()
    (parts / "mine" / "thesis.tex").write_text("years")
    (parts / "notes.txt").write_text("keep")
    (logs / "b.mcap").unlink()  # its part is no longer used: pruned
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 0
    gone = before - {p.name for p in parts.iterdir()}
    assert len(gone) == 1
    assert (parts / "mine" / "thesis.tex").read_text() == "years"
    assert (parts / "notes.txt").read_text() == "keep"
    # a user's file inside a part that goes: the part's own files go, theirs stays
    (part,) = (p for p in parts.iterdir() if p.name in before)
    (part / "mine.txt").write_text("mine")
    own = sorted(p.name for p in part.iterdir() if p.name != "mine.txt")
    (logs / "a.mcap").unlink()
    write_log(logs / "c.mcap", [TrialSpec("S03-test-000", n_frames=20)])
    assert main(["ingest", str(logs), "--out", str(out), "--quiet"]) == 0
    assert own
    assert sorted(p.name for p in part.iterdir()) == ["mine.txt"]


def test_the_lock_never_removes_a_users_file_named_like_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 4: ``mkdir u; echo precious > u/.m.lock; train --out u/m/hmm.json``
    refuses (naming the file) and the file stays; an empty file there is used as the lock but
    left; a stale preshape lock is used and removed; the lock a run makes is marked."""
    u = tmp_path / "u"
    u.mkdir()
    (u / ".m.lock").write_text("precious\n")
    tables = tmp_path / "tables"
    for k, target in enumerate(("knob", "plate")):  # a model needs frames of every target
        spec = TrialSpec(f"S01-train-00{k}", phase="train", target=target, seed=k)
        write_log(tmp_path / "logs" / f"{target}.mcap", [spec])
    assert main(["ingest", str(tmp_path / "logs"), "--out", str(tables), "--quiet"]) == 0
    assert main(["train", "--tables", str(tables), "--out", str(u / "m" / "hmm.json")]) in (1, 2)
    err = capsys.readouterr().err
    assert "not a preshape lock file" in err
    assert (u / ".m.lock").read_text() == "precious\n"
    assert not (u / "m").exists()
    with pytest.raises(OutputPathError, match="not a preshape lock file"):  # noqa: SIM117
        with output_lock(u / ".m.lock", "m"):
            pass
    assert (u / ".m.lock").read_text() == "precious\n"
    empty = tmp_path / ".e.lock"
    empty.write_bytes(b"")
    with output_lock(empty, "e"):
        pass
    assert empty.exists()
    assert empty.read_bytes() == b""
    stale = lock_path(tmp_path / "s")
    with output_lock(stale, "s"):
        held = stale.read_bytes()
        assert held.startswith(b"preshape")
    assert not stale.exists()
    stale.write_bytes(held)  # a killed run's lock: preshape's, removed after use
    with output_dir(tmp_path / "s", "analysis-report"):
        pass
    assert not stale.exists()


def test_a_trailing_dotdot_in_out_is_resolved_before_anything_is_made(tmp_path: Path) -> None:
    """Issue 29 class 6: ``--out run/sub/..`` names ``run`` itself: no empty ``sub/`` is made
    inside the existing run, which is replaced as ``--out run`` would replace it; in place,
    and for single files, the same."""
    run = tmp_path / "c6" / "realrun"
    with atomic_dir(run, "replay-run") as tmp:
        (tmp / "run.json").write_text("{}")
    with atomic_dir(run / "sub" / "..", "replay-run") as tmp:
        (tmp / "run.json").write_text('{"second": 1}')
    assert sorted(p.name for p in run.iterdir()) == [MARKER, "run.json"]
    assert json.loads((run / "run.json").read_text()) == {"second": 1}
    report = tmp_path / "report"
    with output_dir(report / "x" / "..", "analysis-report") as where:
        atomic_write_text(where / "a.csv", "1")
    assert sorted(p.name for p in report.iterdir()) == [MARKER, "a.csv"]
    atomic_write_text(report / "y" / ".." / "b.csv", "2")  # refused or not: never makes y/
    assert not (report / "y").exists()


def test_clean_reports_a_file_kept_inside_a_nested_output_once(tmp_path: Path) -> None:
    """Issue 29 class 4: a user's file in a replayed trial inside a report folder
    (``REPORT/trials/ID/mine.txt``) is kept, said once and counted once."""
    report = tmp_path / "reports" / "smoke"
    with output_dir(report, "analysis-report"):
        atomic_write_text(report / "report.md", "# r\n")
    with atomic_dir(report / "trials" / "S01-compare-000", "replay-run") as tmp:
        (tmp / "run.json").write_text("{}")
    mine = report / "trials" / "S01-compare-000" / "mine.txt"
    mine.write_text("mine")
    said: list[str] = []
    summary = io.clean([tmp_path / "reports"], log=said.append)
    assert summary.kept == [mine]
    assert [m for m in said if "kept" in m] == [f"clean: kept {mine} (not written by preshape)"]
    assert mine.read_text() == "mine"
    assert summary.removed_files == 2


def test_a_model_file_that_is_a_fifo_or_a_device_is_refused_at_once(tmp_path: Path) -> None:
    """Issue 29 class 16: ``--model fifo.json`` (replay) and ``--recorded fifo.json``
    (train) hung in ``open``; ``--model /dev/zero`` was read without bound. Both go through
    :meth:`GaussianHMM.load`, which now reads through ``read_small_text``: refused at once,
    naming the path and what it is; a model file larger than 16 MiB is refused too."""
    from preshape.model.errors import ModelError
    from preshape.model.hmm import MAX_MODEL_BYTES, GaussianHMM

    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)
    signal.signal(signal.SIGALRM, lambda *_: pytest.fail("the model load hung on a FIFO"))
    signal.alarm(10)
    try:
        with pytest.raises(ModelError, match=r"fifo\.json: expected a model file .*a FIFO"):
            GaussianHMM.load(fifo)
        with pytest.raises(ModelError, match=r"/dev/zero: expected a model file .*device"):
            GaussianHMM.load("/dev/zero")
    finally:
        signal.alarm(0)
    big = tmp_path / "big.json"
    with big.open("wb") as fh:
        fh.truncate(MAX_MODEL_BYTES + 1)  # sparse: costs no disk
    with pytest.raises(ModelError, match=f"more than the {MAX_MODEL_BYTES} allowed"):
        GaussianHMM.load(big)


def test_analyze_refuses_a_model_other_than_the_replays(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 12: ``analyze --model`` of another model than the one the replay used
    (``run.json``'s ``model_sha256``: a hold-out model given with the main replay) is refused,
    naming both sha256s; the replay's own model is taken, and its ``hmm.train.json`` is read
    strictly (a key given twice is refused) and bounded."""
    from preshape.io import seal
    from tests.analysis.fixtures import random_study_specs, write_study
    from tests.replay import kit

    w = write_study(tmp_path / "s", random_study_specs(n_subjects=2))
    used = kit.hmm(kit.configurations())
    other = kit.hmm(kit.configurations(), var=0.07)  # e.g. trained without one subject
    (tmp_path / "m").mkdir()
    used.save(tmp_path / "m" / "hmm.json")
    (tmp_path / "ho").mkdir()
    other.save(tmp_path / "ho" / "hmm.json")
    run = json.loads((w.replay / "run.json").read_text())
    run["model_sha256"] = used.sha256()
    (w.replay / "run.json").write_text(json.dumps(run))
    seal(w.replay, "replay-run")
    argv = ["analyze", "--tables", str(w.tables), "--replay", str(w.replay), "--quiet"]
    assert main(
        [*argv, "--model", str(tmp_path / "ho" / "hmm.json"), "--out", str(tmp_path / "a3")]
    )
    err = capsys.readouterr().err
    assert other.sha256() in err
    assert used.sha256() in err
    assert "used another model" in err
    assert not (tmp_path / "a3" / "stats.json").exists()
    (tmp_path / "m" / "hmm.train.json").write_text('{"n": 1, "n": 2}')
    assert main([*argv, "--model", str(tmp_path / "m" / "hmm.json"), "--out", str(tmp_path / "a4")])
    err = capsys.readouterr().err
    assert "hmm.train.json: not a training report" in err
    assert "'n'" in err
    (tmp_path / "m" / "hmm.train.json").write_text('{"n": 1}')
    assert (
        main([*argv, "--model", str(tmp_path / "m" / "hmm.json"), "--out", str(tmp_path / "a5")])
        == 0
    )
    assert json.loads((tmp_path / "a5" / "stats.json").read_text())["training"] == {"n": 1}


def _analysed(root: Path, hostile: bool = False) -> tuple[Path, Path, Path]:
    """A small study analysed into ``root/report`` (its configurations renamed to the
    hostile-name test's names when ``hostile``)."""
    from tests.analysis.fixtures import random_study_specs, write_study

    w = write_study(root, random_study_specs(n_subjects=2, n_compare=2))
    if hostile:
        from tests.analysis.test_hostile_names import HOSTILE, _rename

        _rename(w.tables, "knob", HOSTILE)
        _rename(w.replay, "knob", HOSTILE)
    report = root / "report"
    argv = ["--tables", str(w.tables), "--replay", str(w.replay), "--out", str(report)]
    assert main(["analyze", *argv, "--quiet"]) == 0
    return w.tables, w.replay, report


@dataclass(frozen=True)
class _Reported:
    tables: Path
    replay: Path
    report: Path
    stderr: str


@pytest.fixture(scope="module")
def reported(tmp_path_factory: pytest.TempPathFactory) -> _Reported:
    """A hostile-name study analysed and reported once, by ``preshape report`` in a process
    of its own as a user runs it (warnings shown, none filtered), for the two tests below."""
    import subprocess
    import sys

    tables, replay, report = _analysed(tmp_path_factory.mktemp("reported"), hostile=True)
    cmd = [sys.executable, "-W", "default", "-m", "preshape.cli", "report", "--quiet"]
    cmd += ["--tables", str(tables), "--replay", str(replay), "--out", str(report)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr
    return _Reported(tables, replay, report, done.stderr)


def test_the_report_commands_warnings_reach_the_terminal_without_raw_controls(
    reported: _Reported,
) -> None:
    """Issue 29 class 23: ESC and BEL reached the terminal through matplotlib's warnings
    ("Glyph 27 (<ESC>) missing ...", 93 lines for one report). ``preshape report`` on a
    hostile-name study, run as a user runs it (a process of its own, warnings shown, none
    filtered): no raw control character on stderr -- names are drawn as visible escapes
    (no glyph warning), and any warning still shown goes through ``for_terminal``."""
    raw = [c for c in reported.stderr if ord(c) < 0x20 and c not in "\n\t"]
    assert raw == []
    assert "\u202e" not in reported.stderr
    assert "Glyph 27" not in reported.stderr  # drawn as "\x1b", not sent to the font


def test_report_keeps_a_users_png_among_the_trial_figures_and_links_no_foreign_csv(
    reported: _Reported,
) -> None:
    """Issue 29 classes 4 and 23: ``report`` removed every ``*.png`` in
    ``REPORT/figures/trials/`` that is not a selected trial, the user's too (now only the
    files the report folder's manifest lists go), and listed a CSV the user dropped into
    ``REPORT/tables/`` (``=cmd|calc``) under "Every number above comes from these files"
    (now only the files preshape wrote there are listed)."""
    report = reported.report
    argv = ["report", "--tables", str(reported.tables), "--replay", str(reported.replay)]
    argv += ["--out", str(report)]
    trials = report / "figures" / "trials"
    drawn = sorted(p.name for p in trials.glob("*.png"))
    assert len(drawn) > 1  # the default selection: the flagged trials and an example
    (trials / "my-sketch.png").write_bytes(b"\x89PNG the user's")
    (report / "tables" / "evil.csv").write_text("=cmd|calc\n")
    assert main([*argv, "--quiet", "--trials", "none"]) == 0
    assert (trials / "my-sketch.png").read_bytes() == b"\x89PNG the user's"
    left = sorted(p.name for p in trials.glob("*.png"))
    assert left == ["my-sketch.png"] or set(left) < {*drawn, "my-sketch.png"}
    assert len(left) < len(drawn) + 1  # preshape's own unselected trial figures went
    md = (report / "report.md").read_text(encoding="utf-8")
    assert "evil.csv" not in md
    assert "tables/stats_summary.csv" in md or "tables/" in md.split("Data files", 1)[1]
    assert (report / "tables" / "evil.csv").read_text() == "=cmd|calc\n"


def test_a_warning_shown_by_a_command_is_made_visible(capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 29 class 23: the hook ``preshape``'s entry installs writes a warning's text
    through ``for_terminal``, line by line; it is the command's only (restored after)."""
    import warnings

    from preshape.cli import _show_warning

    before = warnings.showwarning
    _show_warning(UserWarning("Glyph 27 (\x1b) missing\x07"), UserWarning, "f.py", 3)
    err = capsys.readouterr().err
    assert "\x1b" not in err
    assert "\x07" not in err
    assert "Glyph 27 (\\x1b) missing\\x07" in err
    assert err.endswith("\n")
    assert main(["clean", str(Path("/nonexistent-preshape-test"))]) in (0, 1, 2)
    assert warnings.showwarning is before
