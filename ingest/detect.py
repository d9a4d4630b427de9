"""Find the logs among paths, by magic bytes (never by suffix).

Accepted: MCAP files (``\\x89MCAP0\\r\\n``), ROS 1 bags (``#ROSBAG V2.0``), ROS 2 bag folders
(``metadata.yaml`` plus storage files; without ``metadata.yaml`` a folder whose files are SQLite
(``SQLite format 3``) storage, or MCAP storage named ``<folder>_<n>.mcap`` or ``<folder>.mcap``
as rosbag2 and rosbags name it, is read directly and flagged ``recovered``). Paths may be files,
folders (walked, sorted, so the order is deterministic) or glob patterns. Files found while
walking that are not logs (sidecar TOML, ``hmm.json``, ...) are passed over; a path named
explicitly that is not a log, or a folder holding none, is a problem reported for that path.
"""

from __future__ import annotations

import glob
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path

from preshape.ingest.errors import IngestError

__all__ = ["LogSource", "Problem", "detect_file", "discover", "sniff"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROSBAG_MAGIC = b"#ROSBAG V2.0"
SQLITE_MAGIC = b"SQLite format 3\x00"
_SNIFF = 16


@dataclass(frozen=True)
class LogSource:
    """One log to ingest.

    Attributes:
        path: the file, or the ROS 2 bag folder.
        format: ``mcap``, ``ros1``, ``ros2-sqlite3`` or ``ros2-mcap``.
        storage: storage files of a ROS 2 folder read without ``metadata.yaml`` (recovered).
        sqlite: per storage file, whether it is SQLite.
        files: every file whose bytes make up the log (for the content hash).
    """

    path: Path
    format: str
    storage: tuple[Path, ...] = ()
    sqlite: tuple[bool, ...] = ()
    files: tuple[Path, ...] = field(default=())

    @property
    def recovered(self) -> bool:
        """A ROS 2 folder read without its ``metadata.yaml``."""
        return bool(self.storage)


@dataclass(frozen=True)
class Problem:
    """A path that named no log; ``message`` says what was found instead."""

    path: Path
    message: str


def _not_regular(path: Path) -> str | None:
    """What ``path`` is when it is not a regular file (FIFO, socket, device), else None.

    Only regular files are opened: reading a FIFO blocks until a writer comes, forever.
    """
    try:
        mode = path.stat().st_mode
    except OSError:
        return None
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return None
    for test, name in (
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def sniff(path: Path) -> str | None:
    """The container kind of a file by its first bytes: mcap, ros1, sqlite or None.

    Raises:
        IngestError: the file cannot be read, or is not a regular file (never opened).
    """
    if (what := _not_regular(path)) is not None:
        raise IngestError(f"{path}: {what}, not a log file (skipped, never opened)")
    try:
        with open(path, "rb") as fh:
            head = fh.read(_SNIFF)
    except OSError as exc:
        raise IngestError(f"{path}: cannot read ({exc})") from exc
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(ROSBAG_MAGIC):
        return "ros1"
    if head.startswith(SQLITE_MAGIC):
        return "sqlite"
    return None


def detect_file(path: Path) -> LogSource:
    """The log a single file is.

    Raises:
        IngestError: empty file, unknown magic bytes, or a bare SQLite file (a ROS 2 storage
            file outside its bag folder is read through its folder).
    """
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise IngestError(f"{path}: cannot read ({exc})") from exc
    if size == 0:
        raise IngestError(f"{path}: empty file (expected an MCAP, ROS 1 bag or ROS 2 bag)")
    kind = sniff(path)
    if kind == "mcap":
        return LogSource(path, "mcap", files=(path,))
    if kind == "ros1":
        return LogSource(path, "ros1", files=(path,))
    if kind == "sqlite":
        return _folder_source(path.parent) or LogSource(
            path.parent, "ros2-sqlite3", (path,), (True,), (path,)
        )
    with open(path, "rb") as fh:
        head = fh.read(_SNIFF)
    raise IngestError(
        f"{path}: not a log (first bytes {head!r}; expected MCAP {MCAP_MAGIC!r}, "
        f"ROS 1 bag {ROSBAG_MAGIC!r} or a ROS 2 bag folder)"
    )


def _folder_source(folder: Path) -> LogSource | None:
    """The ROS 2 bag a folder is, or None when it is not one."""
    meta = folder / "metadata.yaml"
    entries = sorted(p for p in folder.iterdir() if p.is_file() and p.name != "metadata.yaml")
    kinds = {p: _sniff_quiet(p) for p in entries}
    if meta.is_file():
        storage = [p for p in entries if kinds[p] in {"sqlite", "mcap"}]
        fmt = "ros2-sqlite3" if any(kinds[p] == "sqlite" for p in storage) else "ros2-mcap"
        return LogSource(folder, fmt, files=(meta, *storage))
    # Without metadata.yaml, a folder is a bag only if its logs are all storage files: SQLite,
    # or MCAP named <folder>_<n>.mcap as rosbag2 names it (rosbags: <folder>.mcap). A folder
    # that also holds other logs is a folder of logs, walked file by file.
    logs = [p for p in entries if kinds[p] is not None]
    sqlite = [p for p in entries if kinds[p] == "sqlite"]
    if sqlite and len(sqlite) == len(logs):
        return LogSource(
            folder, "ros2-sqlite3", tuple(sqlite), (True,) * len(sqlite), tuple(sqlite)
        )
    split = re.compile(rf"{re.escape(folder.name)}(?:_(\d+))?\.mcap")
    parts = {p: m for p in entries if kinds[p] == "mcap" and (m := split.fullmatch(p.name))}
    storage = list(parts)
    if storage and len(storage) == len(logs):
        storage.sort(key=lambda p: int(parts[p].group(1) or -1))
        return LogSource(
            folder, "ros2-mcap", tuple(storage), (False,) * len(storage), tuple(storage)
        )
    return None


def _sniff_quiet(path: Path) -> str | None:
    try:
        return sniff(path)
    except IngestError:
        return None


def _walk(folder: Path) -> tuple[list[LogSource], list[Problem]]:
    found: list[LogSource] = []
    problems: list[Problem] = []
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        here = Path(root)
        bag = _folder_source(here)
        if bag is not None:
            found.append(bag)
            dirs.clear()  # a bag folder's contents belong to the bag
            continue
        for name in sorted(files):
            path = here / name
            if (what := _not_regular(path)) is not None:
                problems.append(Problem(path, f"{path}: {what}, not a log file (skipped)"))
                continue
            kind = _sniff_quiet(path)
            if kind in {"mcap", "ros1"}:
                found.append(LogSource(path, kind, files=(path,)))
    if not found:
        problems.append(Problem(folder, f"{folder}: folder holds no logs (MCAP, bag, ROS 2 bag)"))
    return found, problems


def discover(paths: list[str | os.PathLike[str]]) -> tuple[list[LogSource], list[Problem]]:
    """Expand files, folders and globs into logs (deduplicated, in a deterministic order).

    Returns:
        ``(sources, problems)``: the logs found, and the paths that named none.
    """
    sources: list[LogSource] = []
    problems: list[Problem] = []
    for raw in paths:
        text = os.fspath(raw)
        matches = sorted(glob.glob(text)) if glob.has_magic(text) else [text]
        if not matches:
            problems.append(Problem(Path(text), f"{text}: no file or folder matches"))
        for match in matches:
            path = Path(match)
            if path.is_dir():
                bag = _folder_source(path)
                if bag is not None:
                    sources.append(bag)
                    continue
                found, missing = _walk(path)
                sources.extend(found)
                problems.extend(missing)
            elif path.is_file():
                try:
                    sources.append(detect_file(path))
                except IngestError as exc:
                    problems.append(Problem(path, str(exc)))
            elif (what := _not_regular(path)) is not None:
                problems.append(Problem(path, f"{path}: {what}, not a log file (skipped)"))
            else:
                problems.append(Problem(path, f"{path}: no such file or folder"))
    unique: dict[Path, LogSource] = {}
    for source in sources:
        unique.setdefault(source.path.resolve(), source)
    return list(unique.values()), problems
