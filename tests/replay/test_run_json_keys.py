"""Issue 29 class 13: a replay run's run.json that gives a key twice is refused, naming it."""

from __future__ import annotations

from pathlib import Path

import pytest

from preshape.replay.errors import ReplayError
from preshape.replay.runs import read_run_meta


def test_run_json_with_a_repeated_key_is_refused(tmp_path: Path) -> None:
    """Issue 29 class 13: run.json with two "replay_mode" keys is not read as the last one."""
    (tmp_path / "run.json").write_text('{"replay_mode": "fidelity"}', encoding="utf-8")
    assert read_run_meta(tmp_path) == {"replay_mode": "fidelity"}
    (tmp_path / "run.json").write_text(
        '{"replay_mode": "fidelity", "replay_mode": "closed-loop"}', encoding="utf-8"
    )
    with pytest.raises(
        ReplayError, match=r"run\.json: not valid JSON.*'replay_mode' is given twice"
    ):
        read_run_meta(tmp_path)
