"""Issue 12, bad parameters: every impossible value is refused where it enters, with the range
in the message, and no command prints a traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from preshape.cli import main


def _replay(tmp_path: Path, *extra: str) -> list[str]:
    return [
        "replay",
        "--all",
        "--tables",
        str(tmp_path / "tables"),
        "--model",
        str(tmp_path / "hmm.json"),
        "--out",
        str(tmp_path / "run"),
        *extra,
    ]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--s-up", "-1"], "--s-up: expected a factor in (0, 100], got -1.0"),
        (["--s-down", "0"], "--s-down: expected a factor in (0, 100], got 0.0"),
        (["--s-up", "nan"], "--s-up: expected a factor in (0, 100], got nan"),
        (["--s-down", "4", "--s-up", "0.1"], "--s-down 4.0 is above --s-up 0.1"),
        (["--s-down", "5"], "--s-down 5.0 is above --s-up 3.0"),
        (["--window", "0"], "--window: expected an integer in [1, 1000000], got 0"),
        (["--threshold", "1.5"], "--threshold: expected a probability in (0, 1], got 1.5"),
    ],
)
def test_impossible_replay_overrides_are_refused_with_their_range(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    assert main(_replay(tmp_path, *extra)) == 2
    err = capsys.readouterr().err
    assert message in err
    assert "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_a_model_json_nested_too_deep_is_a_clean_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "hmm.json").write_text("[" * 100_000 + "]" * 100_000)
    assert main(_replay(tmp_path)) == 2
    err = capsys.readouterr().err
    assert "nested too deeply" in err
    assert "RecursionError" not in err
