"""Issue 28 item 9: every ``preshape`` command follows one convention for ``--out``, ``--quiet``
and exit codes (``preshape.cli``'s docstring, ``docs/cli.md``). The tests walk the one registry
:data:`preshape.cli.SUBCOMMANDS` and each command's ``--help``, so a new command is checked as
soon as it is registered."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from preshape.cli import SUBCOMMANDS, build_parser, input_path, main
from tests.ingest.fixtures import write_log
from tests.ingest.test_run import _two_trials

REPO = Path(__file__).resolve().parents[2]

#: what an ``--out`` may be: the kinds of primary output (docs/cli.md's table)
OUT_KINDS = ("log folder", "table folder", "model file", "run folder", "report folder",
             "runs folder")  # fmt: skip
#: options that name something a command reads: each must be an input_path
INPUT_OPTIONS = {"--tables", "--model", "--replay", "--recorded", "sweep", "priors"}


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    return {a.dest: a for a in parser._actions}["command"].choices  # type: ignore[union-attr,return-value]


def _help(sub: argparse.ArgumentParser) -> str:
    return " ".join(sub.format_help().split())


def _name(action: argparse.Action) -> str:
    return action.option_strings[-1] if action.option_strings else action.dest


@pytest.mark.parametrize("command", sorted(SUBCOMMANDS))
def test_out_says_which_folder_it_is(command: str) -> None:
    """``--out`` is the command's primary output, and its help names which (a run folder, a
    table folder, ...) and where it goes by default or in make's layout."""
    sub = _subparsers()[command]
    out = sub._option_string_actions.get("--out")
    if out is None:
        return
    text = " ".join(str(out.help).split())
    assert any(kind in text for kind in OUT_KINDS), f"{command} --out: {text!r}"
    assert out.required or "default" in text, f"{command} --out: says no default"
    assert out.required or "data/" in text or "reports/" in text, command


@pytest.mark.parametrize("command", sorted(SUBCOMMANDS))
def test_quiet_where_progress_is_shown_and_no_no_progress_in_the_help(command: str) -> None:
    sub = _subparsers()[command]
    text = _help(sub)
    assert ("--quiet" in text) == SUBCOMMANDS[command].progress, command
    assert "--no-progress" not in text
    assert "--runs" not in text  # sensitivity's old spelling of --out is hidden too


@pytest.mark.parametrize("command", sorted(SUBCOMMANDS))
def test_every_input_option_must_exist(command: str) -> None:
    """The options that name what a command reads are parsed by the one ``input_path`` type
    (so the rule below cannot be forgotten by a command)."""
    for action in _subparsers()[command]._actions:
        if _name(action) in INPUT_OPTIONS:
            assert action.type is input_path, f"{command} {_name(action)}"


def _cases() -> list[tuple[str, str]]:
    return [
        (name, _name(a))
        for name, sub in sorted(_subparsers().items())
        for a in sub._actions
        if a.type is input_path
    ]


@pytest.mark.parametrize(("command", "option"), _cases())
def test_an_input_path_that_does_not_exist_exits_2(
    command: str, option: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Exit 2 (a usage error) for each input path that does not exist, naming the option and
    the path, with the other inputs present; nothing is written."""
    sub = _subparsers()[command]
    missing = tmp_path / "no" / "such"
    argv = [command]
    for action in sub._actions:
        name = _name(action)
        if action.type is input_path:
            value = str(missing) if name == option else str(tmp_path)
            if action.option_strings:
                argv += [name, value]
            elif action.required or name == option:
                argv.append(value)
        elif action.required and action.option_strings:
            argv += [name, str(tmp_path / "out") if name == "--out" else "smoke"]
    if command == "replay":
        argv.append("--all")
    if "--out" in sub._option_string_actions and "--out" not in argv:
        argv += ["--out", str(tmp_path / "out")]
    before = sorted(tmp_path.rglob("*"))
    assert main(argv) == 2, argv
    err = capsys.readouterr().err
    assert f"{missing}: no such file or folder" in err
    assert option in err
    assert sorted(tmp_path.rglob("*")) == before


def test_the_cases_cover_the_commands_that_read_paths() -> None:
    assert {c for c, _ in _cases()} >= {"trials", "train", "replay", "analyze", "report",
                                        "sweep", "sensitivity"}  # fmt: skip


def test_ingest_refuses_a_mistyped_folder_and_a_run_without_logs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``preshape ingest nonexistent/ --out T`` exits 2 and a folder holding no log exits 1,
    both writing nothing (no empty table set for ``train`` to stumble on)."""
    out = tmp_path / "tables"
    assert main(["ingest", str(tmp_path / "nonexistent"), "--out", str(out)]) == 2
    assert "no file or folder matches" in capsys.readouterr().err
    assert main(["ingest", str(tmp_path / "*.mcap"), "--out", str(out)]) == 2  # matches nothing
    capsys.readouterr()
    empty = tmp_path / "notes"
    empty.mkdir()
    (empty / "readme.txt").write_text("no logs here")
    assert main(["ingest", str(empty), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"no logs found under {empty}" in err
    assert "nothing was written" in err
    assert not out.exists()
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", _two_trials())
    assert main(["ingest", str(logs), str(tmp_path / "typo"), "--out", str(out)]) == 2
    assert not out.exists()  # one mistyped path among good ones: refused, nothing written


def test_a_mistyped_command_is_named_with_the_closest(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["analyse", "--tables", "t"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "unknown command 'analyse'; did you mean analyze?" in err
    with pytest.raises(SystemExit):
        main(["zzzzzz"])
    assert "did you mean" not in capsys.readouterr().err


def test_no_progress_is_a_deprecated_spelling_that_keeps_its_meaning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--no-progress`` still works for one release (bars off, the summary printed) and says
    on stderr to use ``--quiet``, which silences the summary too."""
    logs = tmp_path / "logs"
    write_log(logs / "a.mcap", _two_trials())
    assert main(["ingest", str(logs), "--out", str(tmp_path / "a"), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "--no-progress is deprecated" in captured.err
    assert "use --quiet" in captured.err
    assert captured.out.startswith("ingest: 1 logs (ok 1)")
    assert main(["ingest", str(logs), "--out", str(tmp_path / "b"), "--quiet"]) == 0
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == ""


def test_sensitivity_out_is_the_runs_folder_and_the_old_spelling_still_works(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--out`` is the runs folder (as in ``sweep``), ``--report-dir`` the report; the old
    ``--runs R --out REPORT`` keeps its meaning for one release, said on stderr, and an
    ``--out`` alone naming an existing report folder is taken as the report folder."""
    from preshape.io import output_dir
    from preshape.sweeps.sensitivity_cli import _folders

    sub = _subparsers()["sensitivity"]

    def folders(*argv: str) -> tuple[Path, Path]:
        args = sub.parse_args(["p.toml", *argv])
        return _folders(args, "s")

    runs, rep = Path("data/sensitivity/s"), Path("reports/sensitivity/s")
    assert folders() == (runs, rep)
    assert folders("--out", "R", "--report-dir", "P") == (Path("R"), Path("P"))
    assert capsys.readouterr().err == ""
    assert folders("--runs", "R", "--out", "P") == (Path("R"), Path("P"))
    err = capsys.readouterr().err
    assert "--runs is deprecated" in err
    assert "--out is read as the report folder" in err
    assert folders("--runs", "R") == (Path("R"), rep)
    old_report = tmp_path / "rep"
    with output_dir(old_report, "sensitivity-report"):
        (old_report / "report.md").write_text("# old\n")
    assert folders("--out", str(old_report)) == (runs, old_report)
    assert "is a report folder: taken as --report-dir" in capsys.readouterr().err


def test_the_docs_state_the_conventions_for_every_command() -> None:
    """docs/cli.md states the exit-code rule and names every command's --out."""
    text = (REPO / "docs" / "cli.md").read_text(encoding="utf-8")
    for code in ("| 0 |", "| 1 |", "| 2 |"):
        assert code in text
    for name in SUBCOMMANDS:
        assert re.search(rf"`{name}`", text), name
    import preshape.cli

    doc = preshape.cli.__doc__ or ""
    assert "**0** success" in doc
    assert "**2** a usage error" in doc
