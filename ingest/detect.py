"""Find the logs among paths, by magic bytes (never by suffix).

Accepted: MCAP files (``\\x89MCAP0\\r\\n``), ROS 1 bags (``#ROSBAG V2.0``), ROS 2 bag folders
(``metadata.yaml`` plus storage files; without ``metadata.yaml`` a folder whose files are SQLite
(``SQLite format 3``) storage, or MCAP storage named ``<folder>_<n>.mcap`` or ``<folder>.mcap``
as rosbag2 and rosbags name it, is read directly and flagged ``recovered``; a ``<folder>.mcap``
without rosbag2's channel metadata is a plain MCAP). Paths may be files, folders (walked
iteratively, sorted, so the order is deterministic, at most :data:`MAX_DEPTH` deep) or glob
patterns (only a path that does not exist is taken for one). Files found while
walking that are not logs (sidecar TOML, ``hmm.json``, ...) are passed over, except one whose
name says it is a log (``*.mcap``, ``*.bag``, ``*.db3``: damaged first bytes, empty), which is
a problem like one named explicitly; a path named explicitly that is not a log, or a folder
holding none, is a problem reported for that path.

A walk does not follow a symbolic link to a folder: it is a problem naming the link and its
target (a link may point anywhere -- back up the tree, to ``/``, to another study's logs --
and following it would make what is ingested depend on where links lead, not on the folder
named; naming the target ingests it). Files behind links are read (a link names one file).
Folders holding a preshape output manifest (``.preshape-output``) of any kind but a synthetic
study's raw logs (``synth-study``) -- tables, replay runs and their MCAPs, reports -- are
preshape's own outputs, not recordings: the walk skips them, and :func:`discover` says how many.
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
#: names that say a file is a log: when walked, one that is not (damaged first bytes, empty) is
#: reported, not passed over
_LOG_SUFFIXES = frozenset({".mcap", ".bag", ".db3"})
#: the manifest a preshape output folder holds (:data:`preshape.io.MARKER`), and the one kind of
#: output that is itself logs (a synthetic study's raw recordings)
_OUTPUT_MARKER = ".preshape-output"
_LOG_OUTPUT_KINDS = frozenset({"synth-study"})


@dataclass(frozen=True)
class LogSource:
    """One log to ingest.

    Attributes:
        path: the file, or the ROS 2 bag folder.
        format: ``mcap``, ``ros1``, ``ros2-sqlite3`` or ``ros2-mcap``, with ``+zstd`` (the
            compression format) for a bag whose storage files are compressed whole.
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
        return _bag_source(folder, meta, entries, kinds)
    # Without metadata.yaml, a folder is a bag only if its logs are all storage files: SQLite,
    # or MCAP named <folder>_<n>.mcap as rosbag2 names it (rosbags: <folder>.mcap, which is
    # also what anyone names a plain MCAP kept in a folder of its name, so that one must carry
    # rosbag2's channel metadata too). A folder that also holds other logs is a folder of logs,
    # walked file by file.
    logs = [p for p in entries if kinds[p] is not None]
    sqlite = [p for p in entries if kinds[p] == "sqlite"]
    if sqlite and len(sqlite) == len(logs):
        return LogSource(
            folder, "ros2-sqlite3", tuple(sqlite), (True,) * len(sqlite), tuple(sqlite)
        )
    split = re.compile(rf"{re.escape(folder.name)}(?:_(\d+))?\.mcap")
    parts = {p: m for p in entries if kinds[p] == "mcap" and (m := split.fullmatch(p.name))}
    storage = list(parts)
    if storage == [folder / f"{folder.name}.mcap"] and not _rosbag2_storage(storage[0]):
        return None
    if storage and len(storage) == len(logs):
        storage.sort(key=lambda p: int(parts[p].group(1) or -1))
        return LogSource(
            folder, "ros2-mcap", tuple(storage), (False,) * len(storage), tuple(storage)
        )
    return None


#: what a ROS 2 bag's MCAP storage writes in every channel record (rosbag2 and rosbags alike)
_ROSBAG2_KEY = b"offered_qos_profiles"
#: bytes of the head of a file, and of its summary, searched for it
_MARK_WINDOW = 1 << 20
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4 + len(MCAP_MAGIC)


def _rosbag2_storage(path: Path) -> bool:
    """Whether an MCAP file is a ROS 2 bag's storage: its channels carry rosbag2's
    ``offered_qos_profiles`` metadata, in the summary (found from the footer) or, when the
    summary is missing (a recording cut short), in uncompressed channel records at its head.
    A plain MCAP (``mcap_ros2``, Foxglove, this project's writer) has no such key. Reads at
    most two windows of :data:`_MARK_WINDOW` bytes.
    """
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            if _ROSBAG2_KEY in fh.read(_MARK_WINDOW):
                return True
            if size < _FOOTER_LEN + len(MCAP_MAGIC):
                return False
            fh.seek(size - _FOOTER_LEN)
            footer = fh.read(_FOOTER_LEN)
            summary_start = int.from_bytes(footer[9:17], "little")
            if footer[0] != 0x02 or not 0 < summary_start < size:
                return False
            fh.seek(summary_start)
            return _ROSBAG2_KEY in fh.read(_MARK_WINDOW)
    except OSError:
        return False


def _bag_source(
    folder: Path, meta: Path, entries: list[Path], kinds: dict[Path, str | None]
) -> LogSource:
    """A bag folder with ``metadata.yaml``: labelled by the storage and file compression it
    declares (``ros2-sqlite3``, ``ros2-mcap``, and ``+zstd`` when each storage file is
    compressed whole), its content hash over ``metadata.yaml`` and every file it lists or that
    is storage (a compressed storage file has no magic bytes of its own)."""
    storage = [p for p in entries if kinds[p] in {"sqlite", "mcap"}]
    fmt = "ros2-sqlite3" if any(kinds[p] == "sqlite" for p in storage) else "ros2-mcap"
    info = _bag_info(meta)
    listed: list[Path] = []
    if info is not None:
        names, identifier, compressed = info
        listed = [p for name in names if (p := folder / Path(name).name).is_file()]
        if identifier in {"sqlite3", "mcap"}:
            fmt = f"ros2-{identifier}"
        if compressed:
            fmt += f"+{compressed}"
    files = sorted({*storage, *listed})
    return LogSource(folder, fmt, files=(meta, *files))


def _bag_info(meta: Path) -> tuple[list[str], str, str] | None:
    """From a ``metadata.yaml``: the storage files it lists, its storage identifier, and the
    format that compresses each file whole ("" when none); None when it cannot be read (the
    reader reports why)."""
    from ruamel.yaml import YAML

    try:
        info = YAML(typ="safe").load(meta.read_text(encoding="utf-8"))
        info = info["rosbag2_bagfile_information"]
        names = [str(p) for p in info.get("relative_file_paths") or []]
        identifier = str(info.get("storage_identifier") or "").lower()
        mode = str(info.get("compression_mode") or "").lower()
        compression = str(info.get("compression_format") or "").lower()
    except Exception:  # any YAML or shape error: detection falls back to the magic bytes
        return None
    compressed = (compression or "compressed") if mode == "file" else ""
    return names, identifier, re.sub(r"[^a-z0-9_]", "_", compressed)


def _sniff_quiet(path: Path) -> str | None:
    try:
        return sniff(path)
    except IngestError:
        return None


#: folders a walk descends below the folder named (a bind mount that loops, or a tree no
#: recording makes, ends here with a problem for the folder not walked)
MAX_DEPTH = 100


def _preshape_output(folder: Path) -> bool:
    """Whether ``folder`` is a preshape output that holds no recordings (its manifest names a
    kind other than :data:`_LOG_OUTPUT_KINDS`); a damaged manifest is not taken for one."""
    marker = folder / _OUTPUT_MARKER
    try:
        if not stat.S_ISREG(os.lstat(marker).st_mode):
            return False
    except OSError:
        return False
    from preshape.io import OutputPathError, read_manifest

    try:
        manifest = read_manifest(folder)
    except OutputPathError:
        return False
    return manifest is not None and manifest.kind not in _LOG_OUTPUT_KINDS


def _linked_folder(path: Path) -> Problem:
    try:
        target = os.readlink(path)
    except OSError:
        target = "?"
    return Problem(
        path,
        f"{path}: a symbolic link to a folder ({target}), not followed (a link may loop or "
        "lead out of the folder named); name its target to ingest the logs there",
    )


def _walked_file(path: Path) -> LogSource | Problem | None:
    """A file met while walking: its log, a problem (not regular, or named like a log but not
    one), or ``None`` (another file: a sidecar, a note)."""
    if (what := _not_regular(path)) is not None:
        return Problem(path, f"{path}: {what}, not a log file (skipped)")
    kind = _sniff_quiet(path)
    if kind in {"mcap", "ros1"}:
        return LogSource(path, kind, files=(path,))
    if kind is None and path.suffix.lower() in _LOG_SUFFIXES:
        try:
            detect_file(path)
        except IngestError as exc:
            return Problem(path, str(exc))
    return None


def _walk(folder: Path, skipped: list[Path] | None = None) -> tuple[list[LogSource], list[Problem]]:
    """Logs under ``folder``, depth first in sorted order (as ``os.walk``, but iterative: a
    tree deeper than Python's recursion limit is walked too), at most :data:`MAX_DEPTH` deep.
    Symbolic links to folders are not followed (problems, see the module docstring);
    preshape's output folders are skipped (added to ``skipped``); unreadable folders,
    non-regular files and files named like logs that are not are problems."""
    found: list[LogSource] = []
    problems: list[Problem] = []
    todo: list[tuple[Path, int]] = [(folder, 0)]
    while todo:
        here, depth = todo.pop()
        try:
            with os.scandir(here) as it:
                children = sorted(it, key=lambda e: e.name)
            bag = _folder_source(here)
        except OSError as exc:
            problems.append(Problem(here, f"{here}: folder cannot be read ({exc.strerror})"))
            continue
        if bag is not None:
            found.append(bag)
            continue  # a bag folder's contents belong to the bag
        dirs: list[Path] = []
        for entry in children:
            path = Path(entry.path)
            if _is_dir(entry):
                if entry.is_symlink():
                    problems.append(_linked_folder(path))
                elif _preshape_output(path):
                    if skipped is not None:
                        skipped.append(path)
                else:
                    dirs.append(path)
                continue
            item = _walked_file(path)
            if isinstance(item, LogSource):
                found.append(item)
            elif item is not None:
                problems.append(item)
        if dirs and depth >= MAX_DEPTH:
            problems.append(
                Problem(
                    here,
                    f"{here}: folder nested more than {MAX_DEPTH} levels below {folder}: "
                    f"its {len(dirs)} sub-folder(s) not walked",
                )
            )
            continue
        todo.extend((d, depth + 1) for d in reversed(dirs))
    if not found:
        problems.append(Problem(folder, f"{folder}: folder holds no logs (MCAP, bag, ROS 2 bag)"))
    return found, problems


def _is_dir(entry: os.DirEntry[str]) -> bool:
    try:
        return entry.is_dir()
    except OSError:
        return False


def discover(
    paths: list[str | os.PathLike[str]], skipped: list[Path] | None = None
) -> tuple[list[LogSource], list[Problem]]:
    """Expand files, folders and globs into logs (deduplicated, in a deterministic order).

    Args:
        paths: files, folders (walked) and patterns.
        skipped: when given, receives the preshape output folders the walks skipped.

    Returns:
        ``(sources, problems)``: the logs found, and the paths that named none.
    """
    sources: list[LogSource] = []
    problems: list[Problem] = []
    for raw in paths:
        text = os.fspath(raw)
        # an existing path is taken as it is named, even with [1] or * in it; only a path that
        # does not exist is a pattern
        pattern = glob.has_magic(text) and not os.path.lexists(text)
        matches = sorted(glob.glob(text)) if pattern else [text]
        if not matches:
            problems.append(Problem(Path(text), f"{text}: no file or folder matches"))
        for match in matches:
            path = Path(match)
            if path.is_dir():
                bag = _folder_source(path)
                if bag is not None:
                    sources.append(bag)
                    continue
                found, missing = _walk(path, skipped)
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
