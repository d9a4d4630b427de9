"""The ``preshape`` command's shared behaviour (issue 13): a mistyped option is named with the
option meant, one ``--quiet`` across commands and no progress bars off a terminal, ``preshape
trials`` lists trial ids, ingest prints a summary instead of a line per log, and an error
names its file once."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from preshape.cli import _progress_switches, build_parser, main, suggest_options
from tests.analysis.fixtures import random_study_specs, write_study
from tests.ingest.fixtures import write_log
from tests.ingest.test_run import _two_trials


def test_a_wrong_flag_suggests_the_right_one(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["replay", "--sup", "3"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "did you mean --s-up?" in err
    assert "usage: preshape replay" in err  # the subcommand's usage, not the top-level one
    with pytest.raises(SystemExit):
        main(["replay", "T", "--tables", "t", "--model", "m", "--out", "o", "--windw", "5"])
    assert "unknown option --windw; did you mean --window?" in capsys.readouterr().err


def test_suggestions_leave_known_options_and_prefixes_alone() -> None:
    parser = build_parser()
    sub = {a.dest: a for a in parser._actions}["command"].choices["replay"]  # type: ignore[union-attr]
    assert suggest_options(["--s-up", "--s-up=3", "--s-do", "value", "-x"], sub) == []
    assert suggest_options(["--no-such-thing-at-all"], sub) == [
        "unknown option --no-such-thing-at-all"
    ]


def test_every_command_that_shows_progress_takes_quiet() -> None:
    from preshape.cli import SUBCOMMANDS

    parser = build_parser()
    commands = {a.dest: a for a in parser._actions}["command"].choices  # type: ignore[union-attr]
    for name, sub in commands.items():
        if sub.get_default("_run") is not None:
            assert ("--quiet" in sub._option_string_actions) == SUBCOMMANDS[name].progress, name


def test_no_progress_bars_off_a_terminal_or_when_quiet(monkeypatch: pytest.MonkeyPatch) -> None:
    class _Stream:
        def __init__(self, tty: bool) -> None:
            self.tty = tty

        def isatty(self) -> bool:
            return self.tty

    monkeypatch.delenv("TQDM_DISABLE", raising=False)
    monkeypatch.setattr("sys.stderr", _Stream(False))
    args = argparse.Namespace(quiet=False, no_progress=False)
    _progress_switches(args)
    assert args.quiet
    assert args.no_progress
    monkeypatch.setattr("sys.stderr", _Stream(True))
    args = argparse.Namespace(quiet=False, no_progress=False)
    _progress_switches(args)
    assert not args.quiet
    assert not args.no_progress
    args = argparse.Namespace(quiet=True)
    _progress_switches(args)
    assert args.quiet


def test_trials_lists_ids_with_task_and_mode(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    w = write_study(tmp_path, random_study_specs(n_subjects=2, n_compare=2))
    assert main(["trials", "--tables", str(w.tables), "--phase", "compare"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["trial", "phase", "subject", "task", "mode", "duration", "completed"]
    ids = [line.split()[0] for line in out[1:]]
    assert ids
    assert ids == sorted(ids)
    assert all("-compare-" in i for i in ids)
    assert any("plate → knob" in line for line in out)
    assert any(" assisted " in f" {line} " for line in out)
    assert main(["trials", "--tables", str(tmp_path / "nope")]) == 2  # no such folder: usage
    assert "argument --tables: " in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["trials", "--tables", str(tmp_path / "empty")]) == 1  # a folder without tables
    err = capsys.readouterr().err
    assert err.count("trials.parquet") == 1


def test_ingest_prints_a_summary_unless_verbose(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", _two_trials())
    assert main(["ingest", str(logs), "--out", str(tmp_path / "t1")]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    assert out.startswith("ingest: 1 logs (ok 1)")
    assert main(["ingest", str(logs), "--out", str(tmp_path / "t0"), "--quiet"]) == 0
    assert capsys.readouterr().out == ""  # --quiet: no summary line either (issue 28)
    assert main(["ingest", str(logs), "--out", str(tmp_path / "t2"), "--verbose"]) == 0
    assert "  ok       a.mcap" in capsys.readouterr().out
    (logs / "junk.mcap").write_bytes(b"not a log")
    assert main(["ingest", str(logs / "*.mcap"), "--out", str(tmp_path / "t3"), "--quiet"]) == 1
    failed = capsys.readouterr().out  # a failing run shows what --quiet held back
    assert "failed" in failed
    assert failed.count("junk.mcap") == 1  # the failure line names the file once


def test_an_error_names_its_file_once(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    w = write_study(tmp_path, random_study_specs(n_subjects=2, n_compare=2))
    model = tmp_path / "nope.json"
    argv = ["replay", w.trial_ids[0], "--tables", str(w.tables), "--model", str(model)]
    assert main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("nope.json") == 1, err


def test_make_help_is_plain_text_when_piped() -> None:
    import shutil
    import subprocess

    if shutil.which("make") is None:
        pytest.skip("make not found")
    repo = Path(__file__).resolve().parents[2]
    done = subprocess.run(
        ["make", "-s", "help"], cwd=repo, capture_output=True, text=True, timeout=60, check=True
    )
    assert "\x1b" not in done.stdout
    assert "  test " in done.stdout
    assert "  figures " in done.stdout


def test_issue_29_class_21_every_workers_and_chunk_size_option_uses_the_one_rule() -> None:
    """Issue 29 class 21: ``--workers`` and ``--chunk-size`` are parsed by the shared argparse
    types in every command that has them (not by ``int`` and a check of each command's own,
    which let ``--chunk-size 0`` through in one and exited 1 or 2 by command)."""
    from preshape.cli import SUBCOMMANDS, positive_int, worker_count

    parser = build_parser()
    commands = {a.dest: a for a in parser._actions}["command"].choices  # type: ignore[union-attr]
    seen = set()
    for name in SUBCOMMANDS:
        actions = commands[name]._option_string_actions  # type: ignore[index]
        for option, rule in (("--workers", worker_count), ("--chunk-size", positive_int)):
            if option in actions:
                assert actions[option].type is rule, (name, option)
                seen.add((name, option))
    assert {c for c, o in seen if o == "--workers"} >= {
        "synth", "ingest", "replay", "sweep", "sensitivity", "report"
    }  # fmt: skip
    assert {c for c, o in seen if o == "--chunk-size"} >= {"synth", "replay"}
