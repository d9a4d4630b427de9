"""The journal of an output folder being written in place: which files the running command put
there.

While a folder's manifest is incomplete (:func:`preshape.outputs_folders.output_dir` writing
it), its :data:`JOURNAL` records each file the run puts there -- inode and size, appended before
the rename into place, by worker processes too (:func:`record_output`), and each temporary file
or private folder as it is made (:func:`record_temporary`). A run killed at any point then
leaves a folder whose every file is either recorded as preshape's or foreign: a file the user
drops into a folder a killed run left is never adopted, overwritten or cleaned. Lines are
appended with ``O_APPEND`` and without fsync (a kill loses none; a power cut losing one leaves
that file foreign, kept); a line cut short is skipped. A journal is read incrementally
(:func:`_read_journal`: only the lines appended since the last read).
"""

from __future__ import annotations

import contextlib
import json
import os
import stat
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from preshape.outputs_manifest import (
    _MAX_MANIFEST_BYTES,
    JOURNAL,
    MARKER,
    Manifest,
    _is_regular,
    _Listing,
    _relative_ok,
    _umask,
    _walk_tree,
)

__all__ = ["record_output", "record_temporary"]


@dataclass
class _Journal:
    """What :data:`JOURNAL` says a run (in progress, failed or killed) put in its folder."""

    #: relative path -> the (inode, size) it was given; size ``None``: a temporary file
    #: still being written (any size)
    files: dict[str, set[tuple[int, int | None]]] = field(default_factory=dict)
    #: private temporary folders the run made (relative path -> inodes): all inside is its
    dirs: dict[str, set[int]] = field(default_factory=dict)

    def owns(self, folder: Path, rel: str, ino: int, size: int) -> bool:
        """Whether the regular file ``rel`` (``ino``, ``size``) is one the run put there."""
        seen = self.files.get(rel, ())
        if (ino, size) in seen or (ino, None) in seen:
            return True
        parts = rel.split("/")
        for i in range(1, len(parts)):
            inos = self.dirs.get("/".join(parts[:i]))
            if inos:
                with contextlib.suppress(OSError):
                    if os.lstat(folder.joinpath(*parts[:i])).st_ino in inos:
                        return True
        return False

    def lines(self) -> list[bytes]:
        """The journal's lines (sorted: deterministic)."""
        out = [
            _journal_line(rel, ino, size) for rel, seen in self.files.items() for ino, size in seen
        ]
        out.extend(
            _journal_line(rel, ino, None, folder=True)
            for rel, inos in self.dirs.items()
            for ino in inos
        )
        return sorted(out)


def _journal_line(rel: str, ino: int, size: int | None, *, folder: bool = False) -> bytes:
    record: dict[str, Any] = {"path": rel, "ino": ino, "size": size}
    if folder:
        record["dir"] = True
    return (json.dumps(record, sort_keys=True) + "\n").encode("utf-8")


#: journals read so far: path -> (device, inode, bytes parsed, what they say); a journal only
#: grows while its run writes (appends), so a reader parses only the lines added since
_JOURNALS: dict[Path, tuple[int, int, int, _Journal]] = {}


def _read_journal(folder: Path) -> _Journal:
    """``folder``'s :data:`JOURNAL` (empty when absent, not a regular file, or damaged: a
    line a killed run cut short is skipped, so nothing more than it says is ever owned).

    Read incrementally: a journal met before (same file, grown) is parsed from where the last
    read stopped, so checking each of many files a run rewrites costs no re-read of the whole
    journal. The result is shared: callers do not change it."""
    path = (folder / JOURNAL).absolute()
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK)
    except OSError:
        _JOURNALS.pop(path, None)
        return _Journal()
    with os.fdopen(fd, "rb") as fh:
        st = os.fstat(fh.fileno())
        if not stat.S_ISREG(st.st_mode):
            return _Journal()
        known = _JOURNALS.get(path)
        if known is not None and known[:2] == (st.st_dev, st.st_ino) and known[2] <= st.st_size:
            offset, out = known[2], known[3]
        else:
            offset, out = 0, _Journal()
        fh.seek(offset)
        raw = fh.read(max(0, min(st.st_size, _MAX_MANIFEST_BYTES) - offset))
    whole = raw[: raw.rfind(b"\n") + 1]  # a line being appended is read next time
    _parse_journal(whole, out)
    _JOURNALS[path] = (st.st_dev, st.st_ino, offset + len(whole), out)
    return out


def _parse_journal(raw: bytes, out: _Journal) -> None:
    """Add the records of the journal lines ``raw`` to ``out`` (damaged lines skipped)."""
    for line in raw.splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if not isinstance(rec, dict) or not _relative_ok(rec.get("path")):
            continue
        ino, size = rec.get("ino"), rec.get("size")
        if not isinstance(ino, int) or not (size is None or isinstance(size, int)):
            continue
        if rec.get("dir") is True:
            out.dirs.setdefault(rec["path"], set()).add(ino)
        else:
            out.files.setdefault(rec["path"], set()).add((ino, size))


def _journal_folder(path: Path) -> tuple[Path, str] | None:
    """The output folder whose run journals a file at ``path``, and ``path`` relative to it:
    the nearest marked folder above ``path`` when it holds a :data:`JOURNAL` (a run is
    writing it); ``None`` otherwise."""
    here = path.absolute()
    for candidate in here.parents:
        if _is_regular(candidate / MARKER):
            if not _is_regular(candidate / JOURNAL):
                return None
            return candidate, here.relative_to(candidate).as_posix()
    return None


def _append_journal(folder: Path, lines: list[bytes]) -> None:
    """Append ``lines`` to ``folder``'s journal (``O_APPEND``: runs' workers in other
    processes append to one file; each line is one ``write``)."""
    if not lines:
        return
    fd = os.open(folder / JOURNAL, os.O_WRONLY | os.O_APPEND | os.O_NOFOLLOW | os.O_CLOEXEC)
    try:
        for line in lines:  # no fsync: a kill loses nothing written; a power cut losing a
            os.write(fd, line)  # line leaves that file foreign (kept), never a user's taken
    finally:
        os.close(fd)


def record_output(final: str | os.PathLike[str], placed: str | os.PathLike[str]) -> None:
    """Record, before it is renamed to ``final``, that the file or folder now at ``placed``
    is the running command's: each regular file (a folder's, at any depth, under ``final``'s
    name) with its inode and size goes to the journal of the output ``final`` is in, so a run
    killed right after the rename still knows the file is its own, and one dropped there
    later by the user is not. Nothing is recorded outside an output being written."""
    target = Path(final)
    where = _journal_folder(target)
    if where is None:
        return
    folder, rel = where
    src = Path(placed)
    st = os.lstat(src)
    if stat.S_ISREG(st.st_mode):
        _append_journal(folder, [_journal_line(rel, st.st_ino, st.st_size)])
        return
    listing = _walk_tree(src)
    _append_journal(
        folder,
        [_journal_line(f"{rel}/{r}", listing.inos[r], size) for r, size in listing.files.items()],
    )


def record_temporary(path: str | os.PathLike[str]) -> None:
    """Record the temporary file or private folder just made at ``path`` (``mkstemp``,
    ``mkdtemp``) as the running command's, whatever it comes to hold: a killed run's
    leftover is then removed by the next run and by ``clean``, never taken for a user's."""
    target = Path(path)
    where = _journal_folder(target)
    if where is None:
        return
    folder, rel = where
    st = os.lstat(target)
    line = _journal_line(rel, st.st_ino, None, folder=stat.S_ISDIR(st.st_mode))
    _append_journal(folder, [line])


def _start_journal(folder: Path, before: Manifest | None, listing: _Listing) -> None:
    """Begin ``folder``'s :data:`JOURNAL` for a run, carrying over what a killed or failed
    run's journal recorded of the files still there (they stay preshape's)."""
    carried = _Journal()
    if before is not None and not before.complete:
        old = _read_journal(folder)
        for rel, size in listing.files.items():
            ino = listing.inos[rel]
            if rel not in before.foreign and old.owns(folder, rel, ino, size):
                carried.files.setdefault(rel, set()).add((ino, size))
    fd, tmp_name = tempfile.mkstemp(prefix=f"{MARKER}.", suffix=".tmp", dir=folder)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(b"".join(carried.lines()))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_name, folder / JOURNAL)
        _JOURNALS.pop((folder / JOURNAL).absolute(), None)  # a new file (its inode may recur)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)


def _journal_holds(folder: Path, listing: _Listing) -> bool:
    """Whether a file of ``listing`` is one ``folder``'s journal records."""
    journal = _read_journal(folder)
    return any(journal.owns(folder, r, listing.inos[r], s) for r, s in listing.files.items())


def _drop_journal(folder: Path) -> None:
    """Remove ``folder``'s journal (its manifest is complete: the journal says nothing more)."""
    _JOURNALS.pop((folder / JOURNAL).absolute(), None)
    with contextlib.suppress(FileNotFoundError):
        if _is_regular(folder / JOURNAL):
            os.unlink(folder / JOURNAL)
