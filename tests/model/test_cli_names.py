"""``preshape train`` prints configuration names from the logs: they reach the terminal made
visible, never obeyed (issue 29 class 23)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from preshape.cli import main
from preshape.io import read_manifest, seal
from tests.analysis.fixtures import random_study_specs, write_study

HOSTILE = "knob\x1b[2J\x1b]0;owned\x07\u202e"


def test_train_prints_configuration_names_made_visible(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 29 class 23: a configuration name holding a clear-screen sequence, a title-setting
    OSC and a bidi override is printed by ``train`` as escapes, not as the bytes a terminal
    would obey."""
    tables = write_study(tmp_path, random_study_specs(n_subjects=2)).tables
    for path in tables.glob("*.parquet"):
        df = pd.read_parquet(path)
        for col in ("name", "target", "change_to"):
            if col in df.columns and not pd.api.types.is_numeric_dtype(df[col]):
                df[col] = df[col].map(lambda v: HOSTILE if v == "knob" else v)
        df.to_parquet(path, index=False)
    manifest = read_manifest(tables)
    assert manifest is not None
    seal(tables, manifest.kind)
    out = tmp_path / "models" / "hmm.json"
    assert main(["train", "--tables", str(tables), "--out", str(out), "--ridge", "1e-9"]) == 0
    printed = capsys.readouterr().out
    for obeyed in ("\x1b", "\x07", "\u202e"):
        assert obeyed not in printed
    assert "knob\\x1b[2J\\x1b]0;owned\\x07\\u202e=" in printed
