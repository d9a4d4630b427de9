"""Atomic writes give files and folders the user's usual permissions (the umask), not the
0600/0700 that ``mkstemp``/``mkdtemp`` create, so a group can share or serve the outputs."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

from preshape.io import atomic_dir, atomic_write_text


@pytest.fixture(params=[0o022, 0o027, 0o077])
def umask(request: pytest.FixtureRequest) -> Iterator[int]:
    old = os.umask(request.param)
    try:
        yield int(request.param)
    finally:
        os.umask(old)


def test_atomic_file_respects_the_umask(tmp_path: Path, umask: int) -> None:
    target = tmp_path / "report.html"
    atomic_write_text(target, "x")
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask


def test_atomic_dir_respects_the_umask(tmp_path: Path, umask: int) -> None:
    target = tmp_path / "run"
    with atomic_dir(target, "replay-run") as tmp:
        (tmp / "a").write_text("x")
    assert stat.S_IMODE(target.stat().st_mode) == 0o777 & ~umask
