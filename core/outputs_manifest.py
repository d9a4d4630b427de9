"""The manifest of an output folder: what preshape wrote there, and whether the run finished.

Every folder preshape makes holds :data:`MARKER`, a JSON manifest (:class:`Manifest`): the
format and its version, the ``kind`` of output (one of :data:`KINDS`: ``synth-study``,
``ingest-tables``, ``model``, ``replay-run``, ...), whether the run writing it finished
(``complete``) and, per file preshape wrote there, its relative path, size and (up to
:data:`HASH_LIMIT` bytes) sha256. Its bytes are deterministic for equal content (sorted keys, no
time stamps, no random ids). The marker is read without following a link and only when it is a
regular file of bounded size (:func:`read_manifest`); it is written atomically
(:func:`_write_manifest`). Folders are listed with ``lstat`` (:func:`_walk`): links are never
followed or descended into, and a subfolder holding a manifest of its own is a separate output.
:func:`seal` records a folder another tool assembled as one complete output.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import stat
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from preshape.outputs_errors import OutputPathError

__all__ = [
    "HASH_LIMIT",
    "JOURNAL",
    "KINDS",
    "MARKER",
    "Manifest",
    "file_sha256",
    "read_manifest",
    "seal",
]

#: the manifest inside every folder preshape creates; only such folders may be replaced
MARKER = ".preshape-output"
#: beside the manifest while a run writes the folder: one JSON line per file (or private
#: temporary folder) the run put there, appended *before* it is renamed into place
JOURNAL = f"{MARKER}.journal"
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
#: the temporary file of a manifest being written (:func:`_write_manifest`)
_MANIFEST_TMP = re.compile(re.escape(MARKER) + r"\.[A-Za-z0-9_]+\.tmp")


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


def _umask() -> int:
    """The process umask, read without changing it where Linux's /proc allows (thread-safe)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text(encoding="ascii").splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_sha256(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()
