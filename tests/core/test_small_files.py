"""The one reader of small user-named text files: regular files only, bounded."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from preshape.small_files import SmallFileError, read_small_text


def test_a_regular_file_is_read() -> None:
    path = Path(__file__)
    assert read_small_text(path, "test file") == path.read_text(encoding="utf-8")


def test_issue_29_class_16_a_fifo_is_refused_without_waiting_for_a_writer(tmp_path: Path) -> None:
    """Issue 29 class 16: a FIFO named as a study file is refused at once (an ordinary open
    would wait for a writer for ever), the message naming the path and what was expected."""
    fifo = tmp_path / "study.toml"
    os.mkfifo(fifo)
    with pytest.raises(SmallFileError) as info:
        read_small_text(fifo, "study file")
    assert (
        str(info.value)
        == f"{fifo}: expected a study file (a regular file), found a FIFO (named pipe)"
    )


def test_issue_29_class_16_a_device_and_a_folder_are_refused_unread(tmp_path: Path) -> None:
    """Issue 29 class 16: ``/dev/zero`` (read until memory runs out) and a folder are refused
    before a byte is read."""
    with pytest.raises(SmallFileError, match=r"/dev/zero: expected a scene .*character device"):
        read_small_text("/dev/zero", "scene file")
    with pytest.raises(SmallFileError, match="found a folder"):
        read_small_text(tmp_path, "scene file")


def test_issue_29_class_16_a_file_above_the_bound_is_refused_by_its_size(tmp_path: Path) -> None:
    """Issue 29 class 16: a file larger than the bound is refused by its declared size, not read
    and cut; a missing file and non-UTF-8 bytes name the path."""
    big = tmp_path / "big.toml"
    with big.open("wb") as f:
        f.truncate(10 << 20)  # sparse: 10 MiB declared, nothing written
    with pytest.raises(SmallFileError, match=r"is 10485760 bytes, more than the 1048576 allowed"):
        read_small_text(big, "sweep file")
    (tmp_path / "latin.toml").write_bytes(b"name = '\xe9'")
    with pytest.raises(SmallFileError, match=r"latin\.toml: the sweep file is not UTF-8"):
        read_small_text(tmp_path / "latin.toml", "sweep file")
    with pytest.raises(SmallFileError, match=r"nowhere\.toml: sweep file not found"):
        read_small_text(tmp_path / "nowhere.toml", "sweep file")
