"""The study behind a synthetic trial: a name from the tables is a bundled study's name, never
a path (issue 29 class 16)."""

from __future__ import annotations

import os
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from preshape.replay import ReplayError
from preshape.replay.cli_whatif import trial_study


def _trial(study: str) -> Any:
    return SimpleNamespace(info={"seed": 3, "study": study}, trial=SimpleNamespace(trial_id="T1"))


@pytest.mark.parametrize("name", ["/dev/zero", "FIFO", "../studies/paper", "paper.toml"])
def test_issue_29_class_16_a_study_name_from_the_tables_is_never_opened_as_a_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str
) -> None:
    """Issue 29 class 16: the tables' ``study`` naming a FIFO (or ``/dev/zero``, a relative
    path) is looked up among the bundled studies only: refused at once, not opened (a FIFO's
    open would hang the closed-loop what-if; ``/dev/zero`` would be read until memory ran out)."""
    monkeypatch.chdir(tmp_path)
    os.mkfifo(tmp_path / "FIFO")
    with pytest.raises(ReplayError) as info:
        trial_study(_trial(name))
    message = str(info.value)
    assert f"trial 'T1': its study {name!r} cannot be loaded" in message
    assert "bundled study" in message


def test_issue_29_class_16_a_bundled_name_from_the_tables_still_finds_its_study() -> None:
    """Issue 29 class 16: the bundled studies are still found by the name a log carries."""
    study = trial_study(_trial("smoke"))
    assert (study.name, study.seed) == ("smoke", 3)


def test_issue_29_class_16_a_fifo_given_as_study_is_refused_not_waited_on(tmp_path: Path) -> None:
    """Issue 29 class 16: ``--study FIFO`` (the user's path) is opened without blocking and
    refused as not a regular file."""
    fifo = tmp_path / "study.toml"
    os.mkfifo(fifo)
    with pytest.raises(
        ReplayError, match=r"expected a study file \(a regular file\), found a FIFO"
    ):
        trial_study(_trial("smoke"), str(fifo))
