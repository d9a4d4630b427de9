"""preshape synth refuses an output it cannot use before simulating anything."""

from __future__ import annotations

from pathlib import Path

import pytest

from preshape.datasets import DatasetError
from preshape.datasets.study import load_study
from preshape.datasets.synth import synthesize


def test_an_existing_file_at_out_is_refused_and_left_alone(tmp_path: Path) -> None:
    out = tmp_path / "raw"
    out.write_text("keep me")
    with pytest.raises(DatasetError, match="exists and is not a folder"):
        synthesize(load_study("smoke"), out, progress_bar=False)
    assert out.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw"]


def test_an_uncreatable_parent_is_refused(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("")
    with pytest.raises(DatasetError, match="cannot create its parent folder"):
        synthesize(load_study("smoke"), tmp_path / "f" / "raw", progress_bar=False)
