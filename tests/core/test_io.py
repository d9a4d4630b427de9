"""Shared output helpers: atomic, contained, never replacing what they should not."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from preshape.io import (
    OutputPathError,
    atomic_dir,
    atomic_write_json,
    atomic_write_parquet,
    contained,
    file_sha256,
)


def test_contained_refuses_paths_that_leave_the_root(tmp_path: Path) -> None:
    assert contained(tmp_path, "S01", "a.mcap") == (tmp_path / "S01" / "a.mcap").resolve()
    for bad in (("..", "x"), ("/etc", "passwd"), ("S01/../../x",)):
        with pytest.raises(OutputPathError):
            contained(tmp_path, *bad)


def test_a_failed_atomic_write_leaves_nothing(tmp_path: Path) -> None:
    target = tmp_path / "out" / "stats.json"
    with pytest.raises(ValueError):
        atomic_write_json(target, {"x": float("nan")})  # NaN is not JSON
    assert not target.exists()
    assert not (tmp_path / "out").exists() or list((tmp_path / "out").iterdir()) == []


def test_a_write_that_fails_midway_leaves_no_temporary_file(tmp_path: Path) -> None:
    from preshape.io import atomic_path

    def killed_midway() -> None:
        with atomic_path(tmp_path / "frames.parquet") as tmp:
            tmp.write_bytes(b"partial")
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        killed_midway()
    assert list(tmp_path.iterdir()) == []


def test_atomic_dir_replaces_a_directory_only_on_success(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with atomic_dir(out, "replay-run") as tmp:
        (tmp / "a.txt").write_text("first")

    def killed_midway() -> None:
        with atomic_dir(out, "replay-run") as tmp:
            (tmp / "a.txt").write_text("second")
            raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        killed_midway()
    assert (out / "a.txt").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_atomic_dir_never_replaces_a_file(tmp_path: Path) -> None:
    victim = tmp_path / "notes.txt"
    victim.write_text("keep me")
    with pytest.raises(OutputPathError, match="not a directory"), atomic_dir(victim, "replay-run"):
        pass
    assert victim.read_text() == "keep me"


def test_equal_tables_give_equal_parquet_bytes(tmp_path: Path) -> None:
    df = pd.DataFrame({"trial_id": ["a", "b"], "t_s": [0.0, 1.5]})
    atomic_write_parquet(tmp_path / "1.parquet", df)
    atomic_write_parquet(tmp_path / "2.parquet", df.copy())
    assert file_sha256(tmp_path / "1.parquet") == file_sha256(tmp_path / "2.parquet")
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "1.parquet"), df)
