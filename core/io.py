"""The one output layer of every stage: what preshape writes, where, and how it is replaced.

Every stage writes through these helpers, so a killed run never leaves a partial file and
nothing preshape did not write is ever deleted or overwritten (issues 12 and 29). The rules:

Ownership by manifest
    Every folder preshape makes holds :data:`MARKER`, a JSON manifest (:class:`Manifest`): the
    format and its version, the ``kind`` of output (one of :data:`KINDS`: ``synth-study``,
    ``ingest-tables``, ``model``, ``replay-run``, ...), whether the run writing it finished
    (``complete``) and, per file preshape wrote there, its relative path, size and (up to
    :data:`HASH_LIMIT` bytes) sha256. Its bytes are deterministic for equal content (sorted
    keys, no time stamps, no random ids). A folder that exists, is not empty and holds no valid
    manifest is refused, whatever the names of the files in it; so is a folder of another kind
    (``replay --out`` pointed at an ingest's tables). A file in a marked folder that the
    manifest does not list (a user's file dropped in) is *foreign*: a command replacing the
    whole folder (:func:`atomic_dir`) refuses and names the foreign files (moving them would
    change the user's folder behind their back, deleting them would lose them; refusing says
    what to do); a command writing in place (:func:`output_dir`) keeps them, and refuses to
    write over one. ``/``, the home folder, the current folder and its ancestors, the checkout
    and their parents are always refused (:func:`_protected`). Every output path is taken
    lexically first (:func:`_lexical`: ``run/sub/..`` is ``run``, no ``sub/`` is made).

Never follow a link, never write over a non-regular file
    An output folder that is a symbolic link is refused; the lock file is opened with
    ``O_NOFOLLOW`` (a dangling link named like the lock creates nothing); walks use ``lstat``
    and never descend into links. :func:`atomic_path` refuses a target that exists and is not a
    regular file (a FIFO, a device such as ``/dev/null``, a folder, a link), and an existing
    regular file preshape has no record of writing: in a marked folder one its manifest does
    not list (or lists with another size), in any other folder every existing file -- there a
    file is written only if absent (``link(2)`` then ``unlink``: no replace, even racing).

One lock per folder
    Whatever the command and whether the folder is written in place or swapped, the lock of
    folder ``F`` is ``.F.lock`` beside it (:func:`lock_path`, ``fcntl.flock``): ``replay --all``
    and ``analyze`` into one folder take turns. A second run waits up to
    ``PRESHAPE_LOCK_TIMEOUT`` seconds, then refuses with a message. The lock file is made with
    ``O_EXCL`` and holds a preshape mark; a regular file there holding anything else is the
    user's: refused, never used, truncated or removed (only a marked lock is removed).

A run is visibly complete or visibly not
    :func:`atomic_dir` builds the new folder beside the old one, writes its manifest last
    (``complete``) and swaps it in (old output or new, never a mix; a run killed between the two
    renames leaves ``.F.old``, put back by the next run). :func:`output_dir` (tables, reports,
    sweeps: written in place, resumable) rewrites the manifest as ``complete: false`` (with the
    foreign files it found) before the first write and as ``complete: true`` with the files now
    there after the last; a killed run leaves it incomplete. While incomplete, the folder's
    :data:`JOURNAL` records each file the run puts there (inode and size, appended before the
    rename into place, by worker processes too: :func:`record_output`,
    :func:`record_temporary`): preshape's files are then those the manifest lists and those the
    journal records -- a file the user drops into a folder a killed run left is foreign, never
    adopted, overwritten or cleaned. Readers call
    :func:`require_complete`, which refuses a folder with no manifest, an incomplete one, one of
    another kind, or files that do not match it -- so analyze never reads new CSVs beside an old
    ``stats.json`` and a reader never takes one run's ``trials.parquet`` with another's frames.

Removing outputs
    :func:`clean` (``preshape clean``, ``make clean-data``) removes only the files manifests
    list (and, when the manifest is incomplete, those its journal records), then the manifests
    and the folders left empty; a user's file stays with the folders holding it, said once.
    :func:`remove_owned` removes the same way inside an output being written (ingest's parts).

Names that become path components (trial ids, sweep names, task names) go through
:func:`safe_name` / :func:`safe_component`.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
import stat
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import pandas as pd
    import pyarrow as pa

__all__ = [
    "HASH_LIMIT",
    "JOURNAL",
    "KINDS",
    "MARKER",
    "CleanSummary",
    "Manifest",
    "OutputPathError",
    "atomic_dir",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_parquet",
    "atomic_write_text",
    "check_output_dir",
    "check_output_file",
    "clean",
    "contained",
    "file_output",
    "file_sha256",
    "lock_path",
    "output_dir",
    "output_lock",
    "owned_files",
    "read_manifest",
    "record_output",
    "record_temporary",
    "relative_to",
    "remove_owned",
    "require_complete",
    "safe_component",
    "safe_name",
    "seal",
    "stamp",
]


#: the manifest inside every folder preshape creates; only such folders may be replaced
MARKER = ".preshape-output"
#: beside the manifest while a run writes the folder: one JSON line per file (or private
#: temporary folder) the run put there, appended *before* it is renamed into place
JOURNAL = f"{MARKER}.journal"
#: what a lock file preshape made holds (:func:`output_lock`): a file holding anything else is
#: not preshape's and is neither used as a lock nor removed
_LOCK_CONTENT = b"preshape output lock\n"
#: the manifest's ``format`` and ``version``
_FORMAT = "preshape-output"
_VERSION = 1
#: the kinds of output; a folder of one kind is never written by a command of another
KINDS = frozenset(
    {
        "synth-study",
        "ingest-tables",
        "model",
        "replay-run",
        "replay-mcap",
        "analysis-report",
        "sweep",
        "sweep-report",
        "sensitivity-runs",
        "sensitivity-report",
        "make-settings",
    }
)
#: files up to this size get a sha256 in the manifest (every file gets its size); larger ones
#: (frames tables of big studies) are not read again only to be hashed
HASH_LIMIT = 16 << 20
#: a manifest larger than this is not read (a study's manifest is a few hundred KiB)
_MAX_MANIFEST_BYTES = 256 << 20
#: the lock file an older preshape made inside the folder: ignored when deciding emptiness
_OLD_LOCK = f"{MARKER}.lock"
_NAME_OK = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_NAME_BAD_CHAR = re.compile(r"[^A-Za-z0-9_.-]")
_LOCK_TIMEOUT_S = 600.0
#: what :func:`atomic_path` and ``mkdtemp`` leave behind when killed: ``.<name>.<random>...tmp``
_STALE_INSIDE = re.compile(r"\..+\.tmp")
#: the temporary file of a manifest being written (:func:`_write_manifest`)
_MANIFEST_TMP = re.compile(re.escape(MARKER) + r"\.[A-Za-z0-9_]+\.tmp")


class OutputPathError(ValueError):
    """An output path would leave the output directory it must stay in, would replace or
    write over something preshape did not write, is busy with another run, or (for readers)
    is not a complete output of the expected kind."""


def safe_name(text: str, what: str) -> str:
    """``text`` if it can be one path component, else refuse.

    Allowed: ``[A-Za-z0-9_.-]``, not starting with ``.`` or ``-`` (so never ``.``, ``..`` or
    a hidden or option-like name), at most 128 characters.

    Raises:
        OutputPathError: naming ``what`` (e.g. ``sweep name``) and the rule.
    """
    if not isinstance(text, str) or len(text) > 128 or not _NAME_OK.fullmatch(text):
        raise OutputPathError(
            f"{what} {text!r} cannot name a file or folder: use 1-128 characters "
            "[A-Za-z0-9_.-], not starting with '.' or '-'"
        )
    return text


def safe_component(text: str, fallback: str = "_", max_len: int = 128) -> str:
    """``text`` made into a path component that :func:`safe_name` accepts.

    Characters outside ``[A-Za-z0-9_.-]`` become ``_``, and so does a leading ``.`` or ``-``
    (``..`` becomes ``_.``); an empty result becomes ``fallback``. Used where names come from
    log content (trial ids, task names), so they are sanitised rather than refused.

    A result longer than ``max_len`` is cut to ``max_len - 18`` characters plus ``-`` and the
    first 12 hex digits of the SHA-256 of the whole ``text`` (issue 29): names that differ
    only after the cut stay apart, the same name always gives the same component, and 5
    characters are left for a suffix (``.png``, ``.json``) within ``max_len``. A name that
    fits is returned as before (the outputs of ordinary names keep their bytes).
    """
    out = _NAME_BAD_CHAR.sub("_", text)
    if out and out[0] in ".-":
        out = "_" + out[1:]
    if len(out) > max_len:
        digest = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:12]
        out = f"{out[: max(1, max_len - 18)]}-{digest}"
    return out or fallback


def _lexical(path: str | os.PathLike[str]) -> Path:
    """``path`` with its ``..`` components resolved lexically (``os.path.normpath``), before
    anything is created: ``run/sub/..`` names ``run`` itself, not a new ``sub/`` made inside
    ``run`` on the way. Every command's output path goes through here."""
    text = os.fspath(path)
    return Path(os.path.normpath(text)) if ".." in Path(text).parts else Path(text)


def _checkout_root() -> Path | None:
    """The source checkout this package runs from (editable install), if any."""
    here = Path(__file__).resolve().parent.parent
    return here if (here / "pyproject.toml").is_file() else None


def _protected() -> dict[Path, str]:
    """Folders no command may replace or use as an output folder, with why."""
    out: dict[Path, str] = {Path("/").resolve(): "the file system root"}
    cwd = Path.cwd().resolve()
    out[cwd] = "the current folder"
    for parent in cwd.parents:
        out.setdefault(parent, "a parent of the current folder")
    with contextlib.suppress(RuntimeError, KeyError):
        home = Path.home().resolve()
        out[home] = "the home folder"
        for parent in home.parents:
            out.setdefault(parent, "a parent of the home folder")
    root = _checkout_root()
    if root is not None:
        out[root] = "the preshape checkout"
        for parent in root.parents:
            out.setdefault(parent, "a parent of the preshape checkout")
    return out


# ---- the manifest ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Manifest:
    """What :data:`MARKER` says about its folder.

    Attributes:
        kind: the kind of output (:data:`KINDS`).
        complete: the run writing the folder finished.
        files: relative POSIX path -> ``{"size": int[, "sha256": hex]}`` of every file
            preshape wrote there.
        foreign: while a run writes the folder in place (``complete`` false), the files that
            were there before it and are not preshape's.
    """

    kind: str
    complete: bool
    files: dict[str, dict[str, Any]] = field(default_factory=dict)
    foreign: frozenset[str] = frozenset()
    #: an incomplete manifest of a private temporary folder (:func:`atomic_dir`'s): every file
    #: in it is the run's
    private: bool = False

    def to_bytes(self) -> bytes:
        """Deterministic JSON: sorted keys, no time stamps; ``foreign`` only while incomplete."""
        record: dict[str, Any] = {
            "format": _FORMAT,
            "version": _VERSION,
            "kind": self.kind,
            "complete": self.complete,
            "files": self.files,
        }
        if not self.complete:
            record["foreign"] = sorted(self.foreign)
            if self.private:
                record["private"] = True
        return (json.dumps(record, indent=1, sort_keys=True) + "\n").encode("utf-8")


def _is_regular(path: Path) -> bool:
    try:
        return stat.S_ISREG(os.lstat(path).st_mode)
    except OSError:
        return False


def _bad_manifest(folder: Path, why: str) -> OutputPathError:
    return OutputPathError(
        f"{folder}: its {MARKER} is not a preshape manifest ({why}); the folder was not made "
        "by this preshape (an older one wrote a plain marker without the list of its files). "
        "Refusing to replace or write into it: name a new folder, or remove this one yourself "
        "if its contents may go"
    )


def read_manifest(folder: str | os.PathLike[str]) -> Manifest | None:
    """The manifest of ``folder``, or ``None`` when it holds no :data:`MARKER`.

    The marker is read without following a link, and only when it is a regular file of at
    most :data:`_MAX_MANIFEST_BYTES`.

    Raises:
        OutputPathError: the marker exists but is not a valid manifest (a link, a plain
            marker of an older preshape, damaged JSON, an unknown kind or version).
    """
    base = Path(folder)
    marker = base / MARKER
    try:
        st = os.lstat(marker)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise OutputPathError(f"{marker}: cannot read it ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise _bad_manifest(base, "not a regular file")
    if st.st_size > _MAX_MANIFEST_BYTES:
        raise _bad_manifest(base, f"{st.st_size} bytes, more than {_MAX_MANIFEST_BYTES}")
    try:
        fd = os.open(marker, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK)
        with os.fdopen(fd, "rb") as fh:
            raw = fh.read(_MAX_MANIFEST_BYTES + 1)
        record = json.loads(raw)
    except OSError as exc:
        raise OutputPathError(f"{marker}: cannot read it ({exc.strerror})") from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise _bad_manifest(base, f"not JSON: {exc}") from None
    return _parse_manifest(base, record)


def _parse_manifest(base: Path, record: Any) -> Manifest:
    if not isinstance(record, dict) or record.get("format") != _FORMAT:
        raise _bad_manifest(base, f"expected an object with format {_FORMAT!r}")
    if record.get("version") != _VERSION:
        raise _bad_manifest(base, f"version {record.get('version')!r}, expected {_VERSION}")
    kind, complete = record.get("kind"), record.get("complete")
    if kind not in KINDS:
        raise _bad_manifest(base, f"unknown kind {kind!r}")
    if not isinstance(complete, bool):
        raise _bad_manifest(base, "complete must be true or false")
    files = record.get("files")
    if not isinstance(files, dict):
        raise _bad_manifest(base, "files must be an object")
    for rel, entry in files.items():
        if not _relative_ok(rel) or not isinstance(entry, dict):
            raise _bad_manifest(base, f"bad file entry {rel!r}")
        size = entry.get("size")
        if not isinstance(size, int) or isinstance(size, bool) or size < 0:
            raise _bad_manifest(base, f"{rel!r}: size must be an integer >= 0")
    foreign = record.get("foreign", [])
    if not isinstance(foreign, list) or not all(_relative_ok(f) for f in foreign):
        raise _bad_manifest(base, "foreign must be a list of relative paths")
    private = record.get("private", False)
    if not isinstance(private, bool):
        raise _bad_manifest(base, "private must be true or false")
    return Manifest(str(kind), complete, dict(files), frozenset(foreign), private and not complete)


def _relative_ok(rel: Any) -> bool:
    """A manifest path: relative, POSIX, no ``.``/``..``/empty component (never outside)."""
    if not isinstance(rel, str) or not rel or rel.startswith("/") or "\0" in rel:
        return False
    return all(part not in ("", ".", "..") for part in rel.split("/"))


def _drop_manifest_temps(folder: Path) -> None:
    """Remove the temporary manifests a run killed while writing one left (called under the
    folder's lock, or while removing the folder)."""
    with contextlib.suppress(OSError), os.scandir(folder) as entries:
        for entry in entries:
            if _MANIFEST_TMP.fullmatch(entry.name) and entry.is_file(follow_symlinks=False):
                with contextlib.suppress(OSError):
                    os.unlink(entry.path)


def _write_manifest(folder: Path, manifest: Manifest) -> None:
    """Write ``folder``'s manifest atomically (a temporary file renamed over the marker, which
    :func:`read_manifest` has checked is a regular file or absent)."""
    fd, tmp_name = tempfile.mkstemp(prefix=f"{MARKER}.", suffix=".tmp", dir=folder)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(manifest.to_bytes())
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_name, folder / MARKER)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)


@dataclass
class _Listing:
    """A folder's contents, walked with ``lstat`` (links are never followed)."""

    #: regular files (relative POSIX path -> size)
    files: dict[str, int] = field(default_factory=dict)
    #: their modification times (ns)
    mtimes: dict[str, int] = field(default_factory=dict)
    #: their inode numbers (what :data:`JOURNAL` records)
    inos: dict[str, int] = field(default_factory=dict)
    #: anything else: links, FIFOs, devices (relative paths)
    other: list[str] = field(default_factory=list)
    #: subfolders holding a manifest of their own (separate outputs; not descended)
    nested: list[str] = field(default_factory=list)
    #: every subfolder walked (relative paths), deepest last
    dirs: list[str] = field(default_factory=list)


def _walk_tree(folder: Path) -> _Listing:
    """List a plain folder (every entry) without following links."""
    return _walk(folder, own=False)


def _walk(folder: Path, own: bool = True) -> _Listing:
    """List ``folder`` without following links, its own :data:`MARKER`, :data:`JOURNAL` and
    the lock file of older versions left out; iterative (a deep tree cannot exhaust the
    stack)."""
    out = _Listing()
    stack = [""]
    while stack:
        rel_dir = stack.pop()
        here = folder / rel_dir if rel_dir else folder
        try:
            entries = sorted(os.scandir(here), key=lambda e: e.name)
        except OSError as exc:
            raise OutputPathError(f"{here}: cannot list the folder ({exc.strerror})") from None
        for entry in entries:
            rel = f"{rel_dir}/{entry.name}" if rel_dir else entry.name
            if (
                own
                and not rel_dir
                and (
                    entry.name in (MARKER, JOURNAL, _OLD_LOCK)
                    or _MANIFEST_TMP.fullmatch(entry.name)
                )
            ):
                continue
            if entry.is_dir(follow_symlinks=False):
                if own and _is_regular(Path(entry.path) / MARKER):
                    out.nested.append(rel)
                else:
                    out.dirs.append(rel)
                    stack.append(rel)
            elif entry.is_file(follow_symlinks=False):
                st = entry.stat(follow_symlinks=False)
                out.files[rel] = st.st_size
                out.mtimes[rel] = st.st_mtime_ns
                out.inos[rel] = st.st_ino
            else:
                out.other.append(rel)
    return out


def _is_lock_of(name: str, names: set[str]) -> bool:
    """Whether ``name`` is :func:`lock_path` of one of ``names`` (``.<sibling>.lock``; the
    names of the whole folder, an approximation that errs towards recording nothing)."""
    return name.startswith(".") and name.endswith(".lock") and name[1:-5] in names


def _entry(path: Path, size: int) -> dict[str, Any]:
    rec: dict[str, Any] = {"size": size}
    if size <= HASH_LIMIT:
        rec["sha256"] = file_sha256(path)
    return rec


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


def remove_owned(paths: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Remove, of each file or folder in ``paths`` (inside an output the caller is writing,
    under its lock), what is preshape's -- listed by the output's manifest or recorded by the
    run's journal (:func:`_owned`) -- then the folders left empty; keep the rest (a user's
    file or folder, a link: never followed) and return what was kept. A path in no output is
    left whole (nothing there is known to be preshape's)."""
    kept: list[Path] = []
    by_owner: dict[Path, tuple[Manifest, list[Path]]] = {}
    for raw in paths:
        path = Path(raw).absolute()
        if not os.path.lexists(path):
            continue
        owner = _owner(path.parent)
        if owner is None or path.is_symlink():
            kept.append(path)
            continue
        by_owner.setdefault(owner[0], (owner[1], []))[1].append(path)
    for folder, (manifest, items) in by_owner.items():
        for path in items:
            kept.extend(_remove_owned_one(folder, manifest, path))
    return kept


def _remove_owned_one(folder: Path, manifest: Manifest, path: Path) -> list[Path]:
    """:func:`remove_owned` of one path in the output ``folder``."""
    rel = path.relative_to(folder).as_posix()
    listing = _Listing()
    if path.is_dir():
        tree = _walk_tree(path)
        listing.files = {f"{rel}/{r}": s for r, s in tree.files.items()}
        listing.inos = {f"{rel}/{r}": i for r, i in tree.inos.items()}
        listing.other = [f"{rel}/{r}" for r in tree.other]
        dirs = [f"{rel}/{r}" for r in tree.dirs] + [rel]
    else:
        st = os.lstat(path)
        if stat.S_ISREG(st.st_mode):
            listing.files, listing.inos = {rel: st.st_size}, {rel: st.st_ino}
        else:
            listing.other = [rel]
        dirs = []
    mine = _owned(folder, manifest, listing)
    kept = [folder / r for r in (*listing.other, *(r for r in listing.files if r not in mine))]
    for r in sorted(mine):
        with contextlib.suppress(FileNotFoundError):
            os.unlink(folder / r)
    for d in sorted(dirs, key=lambda r: -r.count("/")):
        with contextlib.suppress(OSError):
            os.rmdir(folder / d)
    return kept


def owned_files(folder: str | os.PathLike[str]) -> set[str]:
    """The regular files in output ``folder`` (relative POSIX paths, nested outputs left
    out) that are preshape's: its manifest lists them with their size or, while a run writes
    the folder, its journal records them. What a report may link -- never a file the user
    dropped in, as a glob would take it. Empty for a folder without a manifest."""
    base = Path(folder)
    manifest = read_manifest(base)
    if manifest is None:
        return set()
    return _owned(base, manifest, _walk(base))


def _owned(folder: Path, manifest: Manifest, listing: _Listing) -> set[str]:
    """The regular files of ``listing`` that are preshape's: those the manifest lists with
    their size and, while it is incomplete, those the run's :data:`JOURNAL` records (by inode
    and size) -- never a file merely not listed as foreign (a user's file dropped into a
    folder a killed run left is not adopted)."""
    if manifest.private and not manifest.complete:
        return set(listing.files)
    mine = {r for r, s in listing.files.items() if manifest.files.get(r, {}).get("size") == s}
    if manifest.complete:
        return mine
    journal = _read_journal(folder)
    mine.update(
        r
        for r, s in listing.files.items()
        if r not in mine and journal.owns(folder, r, listing.inos[r], s)
    )
    return mine - manifest.foreign


def _foreign(manifest: Manifest, listing: _Listing, folder: Path) -> list[str]:
    """What in the folder is not preshape's: regular files not :func:`_owned`, links and
    other non-regular entries (for a folder about to be replaced, nested outputs too)."""
    mine = _owned(folder, manifest, listing)
    return sorted([*(r for r in listing.files if r not in mine), *listing.other])


def _list_some(paths: Iterable[str], n: int = 5) -> str:
    items = sorted(paths)
    shown = ", ".join(items[:n])
    return shown + (f" and {len(items) - n} more" if len(items) > n else "")


def _inspect(final: Path, kind: str, replace: bool) -> Manifest | None:
    """Refuse ``final`` as a ``kind`` output folder unless preshape may write it; its
    manifest (``None``: absent or empty, a new output).

    With ``replace`` (the folder will be swapped for a new one), a folder holding anything
    its manifest does not list is refused too, naming those files.
    """
    if kind not in KINDS:
        raise OutputPathError(f"unknown output kind {kind!r} (expected one of {sorted(KINDS)})")
    if final.is_symlink():
        raise OutputPathError(
            f"{final} is a symbolic link; refusing to follow it as an output folder (name the "
            "folder it points to, or a new folder)"
        )
    resolved = final.resolve()
    why = _protected().get(resolved)
    if why is not None:
        raise OutputPathError(
            f"{final} is {why} ({resolved}); refusing to use it as an output folder "
            "(name a new folder for the output)"
        )
    if final.exists() and not final.is_dir():
        raise OutputPathError(f"{final} exists and is not a directory; refusing to replace it")
    lock = lock_path(final)
    if os.path.lexists(lock) and not _is_regular(lock):  # before any work, not at its end
        raise OutputPathError(
            f"{final}: the lock file {lock} is a symbolic link or another kind of file; "
            "refusing to follow or replace it. Remove it yourself"
        )
    if os.path.lexists(lock):  # a user's file there is refused now, before the work
        fd, _made = _open_lock(lock, str(final))
        if fd >= 0:
            os.close(fd)
    if not final.is_dir():
        return None
    manifest = read_manifest(final)
    if manifest is None:
        listing = _walk(final)
        if listing.files or listing.other or listing.nested or listing.dirs:
            raise OutputPathError(
                f"{final} exists, is not empty and was not made by preshape (no {MARKER} "
                "manifest); refusing to replace or write into it. Name a new folder, or remove "
                "this one yourself if its contents may go"
            )
        return None
    if manifest.kind != kind:
        raise OutputPathError(
            f"{final} holds a preshape {manifest.kind} output ({MARKER}), not a {kind}; "
            f"refusing to write a {kind} there (name another folder)"
        )
    if replace:
        listing = _walk(final)
        foreign = [*_foreign(manifest, listing, final), *listing.nested]
        if foreign:
            raise OutputPathError(
                f"{final} holds files preshape did not write (not in its {MARKER} manifest, or "
                f"changed since): {_list_some(foreign)}; refusing to replace the folder. Move "
                "them out (or remove them) and run again"
            )
    return manifest


def check_output_dir(path: str | os.PathLike[str], kind: str, *, in_place: bool = False) -> Path:
    """Refuse ``path`` as a ``kind`` output folder unless preshape may write (and replace) it.

    Allowed: a path that does not exist, an empty folder, or a folder whose manifest says it
    is a ``kind`` output and lists everything in it (with ``in_place``, for
    :func:`output_dir`, foreign files are allowed: they are kept). Always refused: a link,
    ``/``, the home folder, the current folder and their parents, the checkout root, and
    anything that is not a folder.

    Returns:
        The resolved path.

    Raises:
        OutputPathError: naming the folder and what to do instead.
    """
    final = _lexical(path)
    _inspect(final, kind, replace=not in_place)
    return final.resolve()


def require_complete(
    folder: str | os.PathLike[str],
    kind: str | tuple[str, ...],
    files: Iterable[str] | None = None,
) -> Manifest:
    """Refuse to read ``folder`` unless it is a complete preshape output of ``kind``.

    For readers (analysis reading a replay run and tables, replay and train reading tables,
    report reading ``stats.json``): the folder must hold a manifest of that kind marked
    complete, and each of ``files`` (default: every file it lists) must be listed and be a
    regular file of the listed size -- so a folder a killed run left, or one mixing two runs'
    files, is refused rather than read.

    Raises:
        OutputPathError: naming the folder and what is wrong with it.
    """
    base = Path(folder)
    kinds = (kind,) if isinstance(kind, str) else kind
    wanted = None if files is None else list(files)
    want = " or ".join(kinds)
    holding = f" holding {', '.join(wanted)}" if wanted else ""
    if not base.is_dir():
        raise OutputPathError(
            f"{base}: not found (expected a {want} folder{holding} written by preshape)"
        )
    manifest = read_manifest(base)
    if manifest is None:
        raise OutputPathError(
            f"{base}: no {MARKER} manifest; it was not written by preshape (or by a run that "
            f"did not start writing it): expected a complete {want} folder{holding}"
        )
    if manifest.kind not in kinds:
        raise OutputPathError(f"{base}: holds a {manifest.kind} output, expected a {want}")
    if not manifest.complete:
        raise OutputPathError(
            f"{base}: incomplete -- the run writing it did not finish (killed, failed or still "
            "running); its files may mix two runs. Run that command again"
        )
    for rel in manifest.files if wanted is None else wanted:
        rec = manifest.files.get(rel)
        if rec is None:
            raise OutputPathError(f"{base}: {rel} is not among the files its {MARKER} lists")
        try:
            st = os.lstat(base / rel)
        except OSError:
            raise OutputPathError(
                f"{base / rel}: missing, though {base}/{MARKER} lists it; the folder was changed "
                "after preshape wrote it. Run that command again"
            ) from None
        if not stat.S_ISREG(st.st_mode) or st.st_size != rec["size"]:
            raise OutputPathError(
                f"{base / rel}: does not match {base}/{MARKER} ({st.st_size} bytes, recorded "
                f"{rec['size']}); changed after preshape wrote it, or a mix of two runs. Run "
                "that command again"
            )
    return manifest


def seal(folder: str | os.PathLike[str], kind: str) -> Manifest:
    """Record every regular file now in ``folder`` in a complete ``kind`` manifest.

    For folders another tool assembled from preshape's schemas (test fixtures, tables written
    by a third-party converter) that readers should accept: an explicit statement that what is
    there is one complete output. A folder already sealed as ``kind`` is recorded again; one
    holding another kind's manifest is refused.

    Raises:
        OutputPathError: ``folder`` is not a folder, is a link, or is another kind of output.
    """
    base = Path(folder)
    if base.is_symlink() or not base.is_dir():
        raise OutputPathError(f"{base}: not a folder; nothing to seal")
    old = read_manifest(base)
    if old is not None and old.kind != kind:
        raise OutputPathError(f"{base}: holds a {old.kind} output, not a {kind}")
    return _committed(base, kind, set(), True)


def _committed(
    folder: Path,
    kind: str,
    foreign: set[str],
    complete: bool,
    previous: Manifest | None = None,
    since_ns: int | None = None,
) -> Manifest:
    """Write and return the manifest of ``folder``: every regular file not in ``foreign``.

    A file ``previous`` lists with its size, not modified since ``since_ns`` (the previous
    manifest's time), keeps its entry rather than being read again to be hashed.
    """
    listing = _walk(folder)
    old = previous.files if previous is not None and since_ns is not None else {}
    present = {r.rsplit("/", 1)[-1] for r in (*listing.files, *listing.dirs, *listing.nested)}
    files = {
        rel: (
            old[rel]
            if rel in old and old[rel].get("size") == size and listing.mtimes[rel] < (since_ns or 0)
            else _entry(folder / rel, size)
        )
        for rel, size in listing.files.items()
        if rel not in foreign and not _is_lock_of(rel.rsplit("/", 1)[-1], present)
    }  # a nested output's lock is there only while that output is written: not recorded
    manifest = Manifest(kind, complete, files, frozenset(foreign))
    _write_manifest(folder, manifest)
    return manifest


# ---- the lock -------------------------------------------------------------------------------


def lock_path(folder: str | os.PathLike[str]) -> Path:
    """The one lock file of output folder ``folder``, whichever command writes it and however
    (in place or swapped): ``.<name>.lock`` beside it."""
    final = Path(folder)
    return final.with_name(f".{final.name}.lock")


def _lock_timeout() -> float:
    raw = os.environ.get("PRESHAPE_LOCK_TIMEOUT", "")
    try:
        value = float(raw) if raw else _LOCK_TIMEOUT_S
    except ValueError:
        raise OutputPathError(
            f"PRESHAPE_LOCK_TIMEOUT={raw!r}: expected a number of seconds >= 0"
        ) from None
    if not value >= 0:
        raise OutputPathError(f"PRESHAPE_LOCK_TIMEOUT={raw!r}: expected a number of seconds >= 0")
    return value


def _open_lock(path: Path, what: str) -> tuple[int, bool]:
    """Open the lock file, never through a link, and say whether this run made it.

    It is made with ``O_CREAT | O_EXCL | O_NOFOLLOW`` and given :data:`_LOCK_CONTENT`, which
    marks it as a preshape lock. An existing one is opened (``O_NOFOLLOW``: a link there,
    dangling or not, is refused) only when it is a regular file that is empty or holds that
    content (a lock of another or a killed run, or one being made); any other file there is
    the user's, refused and never used, truncated or removed.

    Raises:
        OutputPathError: a link or another kind of file, or a regular file that is not a
            preshape lock, is at ``path``; or it cannot be made.
    """
    flags = os.O_RDWR | os.O_CLOEXEC | os.O_NOFOLLOW | os.O_NONBLOCK
    try:
        fd = os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o666)
    except FileExistsError:
        pass
    except OSError as exc:
        raise _lock_error(path, what, exc) from None
    else:
        try:
            os.write(fd, _LOCK_CONTENT)
        except OSError as exc:
            os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(path)
            raise OutputPathError(f"{what}: cannot make the lock file {path} ({exc})") from None
        return fd, True
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        return -1, False  # its holder removed it meanwhile: try again
    except OSError as exc:
        raise _lock_error(path, what, exc) from None
    try:
        st = os.fstat(fd)
        head = os.pread(fd, len(_LOCK_CONTENT) + 1, 0) if stat.S_ISREG(st.st_mode) else b""
    except OSError as exc:
        os.close(fd)
        raise OutputPathError(f"{what}: cannot read the lock file {path} ({exc})") from None
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise _lock_error(path, what, None)
    if not _LOCK_CONTENT.startswith(head):
        os.close(fd)
        raise OutputPathError(
            f"{what}: {path} exists and is not a preshape lock file (it holds other data: a "
            "file of yours?); refusing to use or remove it. Move it away, or name another "
            "output"
        )
    return fd, False


def _lock_error(path: Path, what: str, exc: OSError | None) -> OutputPathError:
    if exc is None or exc.errno == errno.ELOOP:
        return OutputPathError(
            f"{what}: the lock file {path} is a symbolic link or another kind of file, not "
            "a regular file; refusing to follow or replace it. Remove it yourself"
        )
    return OutputPathError(f"{what}: cannot make the lock file {path} ({exc})")


def _is_our_lock(fd: int) -> bool:
    """Whether the locked file holds :data:`_LOCK_CONTENT` (a preshape lock: ours to remove)."""
    try:
        return os.pread(fd, len(_LOCK_CONTENT) + 1, 0) == _LOCK_CONTENT
    except OSError:
        return False


@contextlib.contextmanager
def output_lock(lock_file: str | os.PathLike[str], what: str) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``lock_file`` while the block runs.

    A second run waits up to ``PRESHAPE_LOCK_TIMEOUT`` seconds (default 600; 0 refuses at
    once), saying once on stderr that it waits, then raises. The lock file is made by the
    first run (``O_EXCL``, marked by its content as a preshape lock: :func:`_open_lock`) and
    removed on the way out only when it is one; a waiter that finds its file removed takes a
    new one (so the lock stays exclusive although the file comes and goes). A killed run's
    stale lock file holds no lock. A link (dangling or not), a non-regular file or a user's
    file where the lock file goes is refused, never followed, used or removed.

    Raises:
        OutputPathError: the lock is held by another run for longer than the timeout, or the
            lock file cannot be made or is not preshape's.
    """
    path = Path(lock_file)
    deadline = time.monotonic() + _lock_timeout()
    said = False
    while True:
        fd, _made = _open_lock(path, what)
        if fd < 0:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise OutputPathError(f"{what}: cannot lock {path} ({exc})") from None
            if time.monotonic() >= deadline:
                raise OutputPathError(
                    f"{what} is being written by another preshape run (lock {path}); wait for "
                    "it to finish, or raise PRESHAPE_LOCK_TIMEOUT (seconds) to wait longer"
                ) from None
            if not said:
                print(f"preshape: waiting for another run writing {what} ...", file=sys.stderr)
                said = True
            time.sleep(0.05)
            continue
        try:
            same = os.fstat(fd).st_ino == os.lstat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # the holder removed it between our open and our lock: take a new one
            os.close(fd)
            continue
        break
    try:
        yield
    finally:
        try:  # only a preshape lock, and only the file we hold (not one made since)
            if _is_our_lock(fd) and os.fstat(fd).st_ino == os.lstat(path).st_ino:
                os.unlink(path)
        except OSError:
            pass
        os.close(fd)


# ---- output folders -------------------------------------------------------------------------


def _rmtree(path: Path) -> None:
    """Remove a real folder (never through a link: ``rmtree`` refuses a link at the top and
    unlinks, never follows, links inside)."""
    if path.is_symlink() or not path.is_dir():
        return
    shutil.rmtree(path, ignore_errors=True)


def _clean_stale_inside(folder: Path, listing: _Listing, foreign: set[str]) -> None:
    """Remove the temporary files and folders killed runs left in ``folder`` (names like
    :data:`_STALE_INSIDE`), never a foreign one; called under the folder's lock. Nested
    outputs are not walked: they have locks of their own."""
    for rel in sorted(listing.files):
        if _STALE_INSIDE.fullmatch(rel.rsplit("/", 1)[-1]) and rel not in foreign:
            with contextlib.suppress(OSError):
                os.unlink(folder / rel)
    for rel in listing.dirs:
        if _STALE_INSIDE.fullmatch(rel.rsplit("/", 1)[-1]) and not any(
            f == rel or f.startswith(rel + "/") for f in foreign
        ):
            _rmtree(folder / rel)


@contextlib.contextmanager
def output_dir(path: str | os.PathLike[str], kind: str) -> Iterator[Path]:
    """Use ``path`` as a ``kind`` output folder written in place (ingest tables, reports,
    sweeps; resumable runs).

    Checks it, creates it, holds its lock (:func:`lock_path`), removes killed runs' temporary
    files, then marks it incomplete (its manifest listing the files of the last complete run
    still there, and the foreign files) and starts its :data:`JOURNAL` before yielding: every
    file the run puts there (:func:`atomic_path`, :func:`record_output`) is journaled before
    it is renamed into place, so a run killed at any point leaves a folder whose every file is
    either recorded as preshape's or foreign -- a file the user drops in later is never
    adopted, replaced or cleaned. On success the manifest lists every file now there but the
    foreign ones, ``complete``, and the journal goes; on failure it stays incomplete (readers
    refuse the folder) unless nothing changed.

    Raises:
        OutputPathError: the folder is refused, cannot be made, or is busy.
    """
    final = _lexical(path)
    _inspect(final, kind, replace=False)
    try:
        final.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(f"{final}: cannot create the output folder ({exc})") from None
    with output_lock(lock_path(final), str(final)):
        before = _inspect(final, kind, replace=False)  # again: another run may have changed it
        since = os.lstat(final / MARKER).st_mtime_ns if before is not None else None
        listing = _walk(final)
        foreign = set(_foreign(before, listing, final)) if before is not None else set()
        _clean_stale_inside(final, listing, foreign)
        _drop_manifest_temps(final)
        listing = _walk(final)
        kept = {} if before is None else {
            r: e for r, e in before.files.items() if listing.files.get(r) == e.get("size")
        }  # fmt: skip
        _start_journal(final, before, listing)
        _write_manifest(final, Manifest(kind, False, kept, frozenset(foreign)))
        try:
            yield final
        except BaseException:
            now = _walk(final)
            same = {r: s for r, s in now.files.items() if r not in foreign} == {
                r: e["size"] for r, e in kept.items()
            }
            if before is not None and before.complete and same and kept == before.files:
                _write_manifest(final, before)  # nothing changed: still the old complete run
                _drop_journal(final)
            elif not _journal_holds(final, now):
                _drop_journal(final)  # nothing the run wrote is left: the journal says nothing
            raise  # else left incomplete: the manifest and the journal say what is the run's
        _committed(final, kind, foreign, True, before, since)
        _drop_journal(final)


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


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike[str], kind: str) -> Iterator[Path]:
    """Yield a temporary directory next to ``path``; it replaces ``path`` only on success.

    ``path`` must pass :func:`check_output_dir` (absent, empty, or a ``kind`` output holding
    only what its manifest lists), checked before and again under the lock
    (:func:`lock_path`). The temporary directory holds an incomplete manifest from the start;
    on success its complete manifest is written last and the folder is swapped in. Under the
    lock, a killed run's leftovers are handled: its ``.<name>.*.tmp`` folders (those holding a
    manifest) are removed, and a ``.<name>.old`` left between the two renames is put back when
    ``path`` is missing (old or new output, never none).

    Raises:
        OutputPathError: ``path`` is refused (never replaced), or busy with another run.
    """
    final = _lexical(path)
    _inspect(final, kind, replace=True)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(f"{final}: cannot create its parent folder ({exc})") from None
    old = final.with_name(f".{final.name}.old")
    with output_lock(lock_path(final), str(final)):
        _restore_old(final, old, kind)
        _inspect(final, kind, replace=True)
        _clean_stale_siblings(final)
        if os.path.lexists(old):
            _inspect_old(old, kind)
            _rmtree(old)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
        try:
            os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700: the user's usual mode
            _write_manifest(tmp, Manifest(kind, False, private=True))
            yield tmp
            _committed(tmp, kind, set(), True)  # written last: the folder is complete
            if os.path.lexists(final):
                os.replace(final, old)
                try:
                    os.replace(tmp, final)
                except BaseException:
                    with contextlib.suppress(OSError):
                        os.replace(old, final)  # out of space, interrupted: the old output
                    raise
                _rmtree(old)
            else:
                os.replace(tmp, final)
        finally:
            _rmtree(tmp)


def _restore_old(final: Path, old: Path, kind: str) -> None:
    """A run killed between its two renames left the old output at ``old`` and nothing at
    ``final``: put it back (only a real folder holding a ``kind`` manifest)."""
    if os.path.lexists(final) or old.is_symlink() or not old.is_dir():
        return
    with contextlib.suppress(OutputPathError):
        manifest = read_manifest(old)
        if manifest is not None and manifest.kind == kind:
            os.replace(old, final)


def _inspect_old(old: Path, kind: str) -> None:
    """``.<name>.old`` is removed only when it is preshape's (a ``kind`` output holding only
    what its manifest lists); anything else there is refused, never removed or replaced."""
    if old.is_symlink() or not old.is_dir():
        raise OutputPathError(f"{old} exists and is not a folder preshape made; remove it yourself")
    manifest = read_manifest(old)
    listing = _walk(old)
    if (
        manifest is None
        or manifest.kind != kind
        or _foreign(manifest, listing, old)
        or listing.nested
    ):
        raise OutputPathError(
            f"{old} holds files preshape did not write; refusing to remove it (remove it "
            "yourself, or move its files out)"
        )


def _clean_stale_siblings(final: Path) -> None:
    """Remove the temporary folders of killed runs of ``final`` (``.<name>.<8 chars>.tmp``,
    real folders holding a manifest: what :func:`atomic_dir` makes)."""
    pattern = re.compile(rf"\.{re.escape(final.name)}\.[a-z0-9_]{{8}}\.tmp")
    with contextlib.suppress(OSError):
        for entry in os.scandir(final.parent):
            if not pattern.fullmatch(entry.name) or not entry.is_dir(follow_symlinks=False):
                continue
            if _is_regular(Path(entry.path) / MARKER):
                _rmtree(Path(entry.path))


def contained(root: str | os.PathLike[str], *parts: str) -> Path:
    """Join ``parts`` under ``root`` and refuse any result outside ``root``.

    Parts may come from log content (trial ids, subject names), so ``..``, absolute parts and
    symlinks that point elsewhere are rejected rather than followed.

    Raises:
        OutputPathError: the joined path resolves outside ``root``.
    """
    base = Path(root).resolve()
    target = base.joinpath(*parts).resolve()
    if target != base and base not in target.parents:
        raise OutputPathError(f"{'/'.join(parts)!r} would be written outside {base}")
    return target


def _umask() -> int:
    """The process umask, read without changing it where Linux's /proc allows (thread-safe)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text(encoding="ascii").splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# ---- single files ---------------------------------------------------------------------------


def _owner(folder: Path) -> tuple[Path, Manifest] | None:
    """The nearest folder at or above ``folder`` holding a valid manifest (the output a file
    written there belongs to), with its manifest; ``None`` when there is none."""
    here = folder.absolute()
    for candidate in (here, *here.parents):
        if _is_regular(candidate / MARKER):
            try:
                manifest = read_manifest(candidate)
            except OutputPathError:
                return None  # an older plain marker: treated as nobody's (write only if absent)
            return (candidate, manifest) if manifest is not None else None
    return None


_KIND_OF_MODE = {
    stat.S_IFIFO: "a FIFO",
    stat.S_IFCHR: "a character device",
    stat.S_IFBLK: "a block device",
    stat.S_IFSOCK: "a socket",
    stat.S_IFDIR: "a directory",
    stat.S_IFLNK: "a symbolic link",
}


def _check_target(final: Path) -> bool:
    """Whether ``final`` exists (and may be replaced); refuse it when preshape may not write
    there.

    Raises:
        OutputPathError: ``final`` exists and is not a regular file, or is a regular file
            preshape has no record of writing (see the module docstring).
    """
    try:
        st = os.lstat(final)
    except FileNotFoundError:
        return False
    except OSError as exc:
        raise OutputPathError(f"{final}: cannot check the output file ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        what = _KIND_OF_MODE.get(stat.S_IFMT(st.st_mode), "not a regular file")
        raise OutputPathError(
            f"{final} exists and is {what}; refusing to write over it (name a new file)"
        )
    owner = _owner(final.parent)
    if owner is None:
        raise OutputPathError(
            f"{final} exists and preshape has no record of writing it (its folder holds no "
            f"{MARKER} manifest); refusing to replace it. Name a new file, or remove this one "
            "yourself if it may go"
        )
    folder, manifest = owner
    rel = final.absolute().relative_to(folder).as_posix()
    ours = manifest.files.get(rel, {}).get("size") == st.st_size
    if not manifest.complete:
        ours = rel not in manifest.foreign and (
            manifest.private
            or ours
            or _read_journal(folder).owns(folder, rel, st.st_ino, st.st_size)
        )
    if not ours:
        raise OutputPathError(
            f"{final} exists and is not among the files preshape wrote in {folder} (its "
            f"{MARKER} manifest does not list it, or it changed since); refusing to replace it"
        )
    return True


def _same_bytes(a: Path, b: Path, size: int) -> bool:
    """Whether regular files ``a`` (of ``size`` bytes) and ``b`` hold the same bytes."""
    try:
        if os.lstat(b).st_size != size:
            return False
        with open(a, "rb") as fa, open(b, "rb") as fb:
            while True:
                x, y = fa.read(1 << 20), fb.read(1 << 20)
                if x != y:
                    return False
                if not x:
                    return True
    except OSError:
        return False


def check_output_file(path: str | os.PathLike[str]) -> None:
    """Refuse ``path`` as a single output file now, before the work that makes it: what
    :func:`atomic_path` would refuse at the end (a FIFO, a device, a folder, a link, a file
    preshape has no record of writing).

    Raises:
        OutputPathError: naming the path and why.
    """
    _check_target(_lexical(path))


def _link_into_place(tmp: Path, final: Path) -> None:
    """Put ``tmp`` at ``final`` only if nothing is there (``link(2)``: never replaces, even
    when something appears between the check and the rename); where the file system has no
    hard links, a rename right after a fresh check."""
    try:
        os.link(tmp, final, follow_symlinks=False)
    except FileExistsError:
        raise OutputPathError(
            f"{final} appeared while preshape was writing it; refusing to replace it"
        ) from None
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
            raise
        if _check_target(final):
            raise OutputPathError(
                f"{final} appeared while preshape was writing it; refusing to replace it"
            ) from None
        os.replace(tmp, final)
        return
    os.unlink(tmp)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; put it at ``path`` only on success.

    ``path`` is checked before the write (an existing non-regular file is refused at once)
    and after it (:func:`_check_target`): a regular file preshape has no record of writing is
    refused and left as it is, unless it already holds exactly the new bytes (then it is left
    as it is too, and that is no error: a resumed sweep rewriting its unchanged ``sweep.json``).
    A path with nothing there gets the file without replacing anything.

    Raises:
        OutputPathError: ``path`` may not be written.
    """
    final = _lexical(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(FileNotFoundError):  # a FIFO, a device, a folder: refused now
        if not stat.S_ISREG(os.lstat(final).st_mode):
            _check_target(final)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{final.name}.", suffix=suffix + ".tmp", dir=final.parent
    )
    os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600: give outputs the user's usual mode
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        record_temporary(tmp)  # a killed run's leftover is its own, not a user's file
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        try:
            exists = _check_target(final)
        except OutputPathError:
            if _is_regular(final) and _same_bytes(final, tmp, final.stat().st_size):
                return  # already exactly these bytes: left as it is, nothing to write
            raise
        record_output(final, tmp)  # before the rename: killed after it, the file is still ours
        if exists:
            os.replace(tmp, final)
        else:
            _link_into_place(tmp, final)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


@contextlib.contextmanager
def file_output(path: str | os.PathLike[str], kind: str) -> Iterator[Path]:
    """Write single files (``train --out``, ``replay --out-mcap``) into the folder of ``path``.

    A folder that does not exist yet (or is empty) becomes a ``kind`` output, written in place
    (:func:`output_dir`: locked, its manifest records the files, so the next run may replace
    them); a folder already holding a ``kind`` manifest is used the same way. Any other folder
    (the user's, the current one) is not marked or locked: there :func:`atomic_path` writes a
    file only if nothing is at its path.

    Yields:
        ``path``'s folder.

    Raises:
        OutputPathError: ``path`` is a folder, or its folder is a link or another kind of output.
    """
    final = _lexical(path)
    if final.is_dir() and not final.is_symlink():
        raise OutputPathError(f"{final} is a directory; expected a file path")
    folder = final.parent
    adopt = not os.path.lexists(folder)
    if not adopt and folder.is_dir() and not folder.is_symlink():
        resolved = folder.resolve()
        if resolved not in _protected():
            try:
                adopt = read_manifest(folder) is not None or not any(os.scandir(folder))
            except OSError:
                adopt = False
    if adopt:
        with output_dir(folder, kind) as locked:
            yield locked
    else:
        yield folder


def stamp(path: str | os.PathLike[str], text: str = "", kind: str | None = None) -> Path:
    """Write ``path`` (``text``, UTF-8) as a file of the output it is in, recorded in that
    output's manifest (``make``'s ``.complete`` stamps and settings files, so ``clean`` can
    remove them).

    The output is the nearest marked folder above ``path``; with ``kind``, a folder that does
    not exist yet is made one (``make-settings``). An unchanged file is not rewritten.

    Raises:
        OutputPathError: ``path`` is in no preshape output (and ``kind`` is not given), or may
            not be written.
    """
    final = _lexical(path)
    owner = _owner(final.parent) if final.parent.exists() else None
    if owner is None:
        if kind is None:
            raise OutputPathError(
                f"{final}: not inside a folder preshape wrote (no {MARKER} above it)"
            )
        with file_output(final, kind):
            atomic_write_text(final, text)
        return final
    folder, manifest = owner
    with output_dir(folder, manifest.kind):
        atomic_write_text(final, text)
    return final


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON, so equal content gives equal bytes."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n")


def atomic_write_parquet(
    path: str | os.PathLike[str], table: pa.Table | pd.DataFrame, **kwargs: Any
) -> None:
    """Write a table to Parquet atomically, with deterministic bytes for equal content."""
    import pyarrow as pa  # here, not at import: `preshape clean` and `stamp` need no Arrow
    import pyarrow.parquet as pq

    if not isinstance(table, pa.Table):  # a DataFrame (pandas is imported only by those who use it)
        table = pa.Table.from_pandas(table, preserve_index=False)
    table = table.replace_schema_metadata(
        {k: v for k, v in (table.schema.metadata or {}).items() if k != b"pandas"} or None
    )
    kwargs.setdefault("compression", "zstd")
    with atomic_path(path, suffix=".parquet") as tmp:
        pq.write_table(table, tmp, **kwargs)


def file_sha256(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def relative_to(path: str | os.PathLike[str], start: str | os.PathLike[str]) -> str:
    """``path`` relative to ``start`` (POSIX separators), for paths stored in outputs."""
    return Path(os.path.relpath(Path(path).resolve(), Path(start).resolve())).as_posix()


# ---- removing outputs -----------------------------------------------------------------------


@dataclass
class CleanSummary:
    """What :func:`clean` removed and kept."""

    removed_files: int = 0
    removed_outputs: int = 0
    #: files left because no manifest lists them (the user's), or changed since preshape wrote
    #: (each once: a file kept inside a nested output is met again by the outer one's walk)
    kept: list[Path] = field(default_factory=list)

    def keep(self, path: Path) -> None:
        """Count ``path`` as kept, once."""
        if path not in self._kept:
            self._kept.add(path)
            self.kept.append(path)

    _kept: set[Path] = field(default_factory=set, repr=False)


def _check_clean_root(root: Path) -> None:
    """A root ``clean`` may walk: not a link, not ``/``, home, the current folder, the
    checkout or any of their parents."""
    if root.is_symlink():
        raise OutputPathError(f"{root} is a symbolic link; refusing to clean through it")
    resolved = root.resolve()
    why = _protected().get(resolved)
    if why is not None:
        raise OutputPathError(
            f"{root} is {why} ({resolved}); refusing to clean it (name the data folder itself, "
            "e.g. data or reports)"
        )
    if root.exists() and not root.is_dir():
        raise OutputPathError(f"{root} is not a folder; nothing to clean")


def _marked_folders(root: Path) -> list[Path]:
    """Every folder at or under ``root`` holding a manifest marker, deepest first (links are
    never followed)."""
    found: list[Path] = []
    stack = [root]
    while stack:
        here = stack.pop()
        if _is_regular(here / MARKER):
            found.append(here)
        try:
            entries = list(os.scandir(here))
        except OSError:
            continue
        stack.extend(Path(e.path) for e in entries if e.is_dir(follow_symlinks=False))
    return sorted(found, key=lambda p: (-len(p.parts), str(p)))


def _clean_one(folder: Path, summary: CleanSummary, log: Any) -> None:
    """Remove what ``folder``'s manifest says preshape wrote, then the manifest and the
    subfolders left empty; under the folder's lock."""
    with output_lock(lock_path(folder), str(folder)):
        try:
            manifest = read_manifest(folder)
        except OutputPathError as exc:
            log(f"clean: kept {folder}: {exc}")
            summary.keep(folder)
            return
        if manifest is None:
            return
        listing = _walk(folder)
        foreign = set(_foreign(manifest, listing, folder))
        for rel in sorted(listing.files):
            if rel in foreign:
                summary.keep(folder / rel)
                continue
            with contextlib.suppress(FileNotFoundError):
                os.unlink(folder / rel)
                summary.removed_files += 1
        for rel in listing.other:
            summary.keep(folder / rel)
        os.unlink(folder / MARKER)
        _drop_journal(folder)
        _drop_manifest_temps(folder)
        summary.removed_outputs += 1
        for rel in sorted(listing.dirs, key=lambda r: -r.count("/")):
            with contextlib.suppress(OSError):
                os.rmdir(folder / rel)
        with contextlib.suppress(OSError):
            os.rmdir(folder)


def clean(roots: Iterable[str | os.PathLike[str]], log: Any = None) -> CleanSummary:
    """Remove the outputs preshape wrote under each of ``roots`` (``make clean-data``).

    In every marked folder: the files its manifest lists (with the size it records), or, when
    the run writing it did not finish, every file but the foreign ones it recorded; then the
    manifest, the folders left empty and their parents up to the root (the root too, when
    empty). A file no manifest lists stays, with the folders holding it. A root that does not
    exist is nothing to clean.

    Raises:
        OutputPathError: a root is a link, not a folder, or a protected folder (``/``, home,
            the current folder, the checkout or one of their parents).
    """
    say = log or (lambda m: print(m, file=sys.stderr))
    summary = CleanSummary()
    paths = [Path(r).expanduser() for r in roots]  # `~` names the home folder: refused
    for root in paths:
        _check_clean_root(root)
    for root in paths:
        if not root.is_dir():
            continue
        for folder in _marked_folders(root):
            _clean_one(folder, summary, say)
            here = folder.parent
            while here != root.parent and (here == root or root in here.parents):
                try:
                    os.rmdir(here)
                except OSError:
                    break
                here = here.parent
    for path in summary.kept:
        say(f"clean: kept {path} (not written by preshape)")
    return summary
