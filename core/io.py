"""Atomic, contained file output shared by every stage.

Every stage writes through these helpers so that a killed run never leaves a partial file
(temporary file in the same directory, fsync, then ``os.replace``) and so that nothing derived
from untrusted log content can write outside the stage's output directory.

Output folders are guarded in this one place (issue 12): every folder preshape makes holds a
marker file :data:`MARKER`; a folder that exists, is not empty and has no marker was not made
by preshape and is never replaced or written into (:func:`check_output_dir`). ``/``, the home
folder, the current folder and its ancestors (``.``, ``..``) and the checkout root are always
refused. Two runs writing one folder take a lock (``fcntl.flock``, :func:`output_lock`): the
second waits (bounded by ``PRESHAPE_LOCK_TIMEOUT`` seconds) and then refuses with a message.
Whoever holds the lock removes the temporary files of killed runs. Names that become path
components (trial ids, sweep names, task names) go through :func:`safe_name` /
:func:`safe_component`.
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
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "MARKER",
    "OutputPathError",
    "adopt_legacy_output",
    "atomic_dir",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_parquet",
    "atomic_write_text",
    "check_output_dir",
    "contained",
    "file_sha256",
    "output_dir",
    "output_lock",
    "relative_to",
    "safe_component",
    "safe_name",
]


#: the file inside every folder preshape creates; only such folders may be replaced
MARKER = ".preshape-output"
_MARKER_TEXT = "This folder was written by preshape; preshape may replace it.\n"
_NAME_OK = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_NAME_BAD_CHAR = re.compile(r"[^A-Za-z0-9_.-]")
_LOCK_TIMEOUT_S = 600.0


class OutputPathError(ValueError):
    """An output path would leave the output directory it must stay in, would replace a folder
    preshape did not make, or is busy with another run."""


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


def check_output_dir(path: str | os.PathLike[str], legacy: Sequence[str] = ()) -> Path:
    """Refuse ``path`` as an output folder unless preshape may write (and replace) it.

    Allowed: a path that does not exist, an empty folder, or a folder holding :data:`MARKER`
    (or, for folders made before markers existed, all of the ``legacy`` files relative to
    it, e.g. ``.ingest/manifest.json``). Always refused: ``/``, the home folder, the current
    folder and their parents, the checkout root, and anything that is not a folder.

    Returns:
        The resolved path.

    Raises:
        OutputPathError: naming the folder and what to do instead.
    """
    final = Path(path)
    resolved = final.resolve()
    why = _protected().get(resolved)
    if why is not None:
        raise OutputPathError(
            f"{final} is {why} ({resolved}); refusing to use it as an output folder "
            "(name a new folder for the output)"
        )
    if final.exists() and not final.is_dir():
        raise OutputPathError(f"{final} exists and is not a directory; refusing to replace it")
    if not final.is_dir():
        return resolved
    if (final / MARKER).is_file() or (legacy and all((final / r).exists() for r in legacy)):
        return resolved
    try:  # the lock file of :func:`output_dir` alone does not make a folder anyone's
        empty = all(p.name == f"{MARKER}.lock" for p in final.iterdir())
    except OSError as exc:
        raise OutputPathError(f"{final}: cannot list the folder ({exc})") from None
    if not empty:
        raise OutputPathError(
            f"{final} exists, is not empty and was not made by preshape (no {MARKER} file); "
            "refusing to replace or write into it. Name a new folder, or remove this one "
            "yourself if its contents may go"
        )
    return resolved


def adopt_legacy_output(path: str | os.PathLike[str], legacy: Sequence[str]) -> None:
    """Give a folder preshape made before markers existed (it holds all of ``legacy``) its
    :data:`MARKER` now, so helpers that know no legacy layout (``atomic_dir``) accept it."""
    final = Path(path)
    if legacy and final.is_dir() and all((final / r).exists() for r in legacy):
        _write_marker(final)


def _write_marker(folder: Path) -> None:
    marker = folder / MARKER
    if not marker.is_file():
        marker.write_text(_MARKER_TEXT, encoding="utf-8")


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


@contextlib.contextmanager
def output_lock(lock_file: str | os.PathLike[str], what: str) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``lock_file`` while the block runs.

    A second run waits up to ``PRESHAPE_LOCK_TIMEOUT`` seconds (default 600; 0 refuses at
    once), saying once on stderr that it waits, then raises. The lock file is removed on the
    way out; a waiter that finds its file removed takes a new one (so the lock stays exclusive
    although the file comes and goes). A killed run's stale lock file holds no lock.

    Raises:
        OutputPathError: the lock is held by another run for longer than the timeout, or the
            lock file cannot be made.
    """
    path = Path(lock_file)
    deadline = time.monotonic() + _lock_timeout()
    said = False
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except OSError as exc:
            raise OutputPathError(f"{what}: cannot make the lock file {path} ({exc})") from None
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
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # the holder removed it between our open and our lock: take a new one
            os.close(fd)
            continue
        break
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        os.close(fd)


def _clean_stale(folder: Path, pattern: re.Pattern[str], recursive: bool) -> None:
    """Remove temporary files and folders that killed runs left in ``folder`` (names matching
    ``pattern``); called only while holding the folder's lock, so none is in use. Recursion
    stops at subfolders holding their own :data:`MARKER`: they are outputs with locks of their
    own (a replayed trial inside a report folder), whose temporaries may be live."""
    stale: list[Path] = []
    with contextlib.suppress(OSError):
        for root, dirs, files in os.walk(folder):
            here = Path(root)
            stale.extend(here / n for n in (*dirs, *files) if pattern.fullmatch(n))
            if not recursive:
                break
            dirs[:] = [
                d for d in dirs if not pattern.fullmatch(d) and not (here / d / MARKER).exists()
            ]
    for child in stale:
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                child.unlink()


#: what :func:`atomic_path` and ``mkdtemp`` leave behind when killed: ``.<name>.<random>...tmp``
_STALE_INSIDE = re.compile(r"\..+\.tmp")


@contextlib.contextmanager
def output_dir(path: str | os.PathLike[str], legacy: Sequence[str] = ()) -> Iterator[Path]:
    """Use ``path`` as an output folder written in place (ingest tables, analysis reports).

    Checks it (:func:`check_output_dir`), creates it with its :data:`MARKER`, holds its lock
    (``<path>/.preshape-output.lock``) and removes stale temporary files before yielding.

    Raises:
        OutputPathError: the folder is refused, cannot be made, or is busy.
    """
    final = Path(path)
    check_output_dir(final, legacy)
    try:
        final.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(f"{final}: cannot create the output folder ({exc})") from None
    with output_lock(final / f"{MARKER}.lock", str(final)):
        check_output_dir(final, legacy)  # again: another run may have changed it meanwhile
        _write_marker(final)
        _clean_stale(final, _STALE_INSIDE, recursive=True)
        yield final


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


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` only on success."""
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{final.name}.", suffix=suffix + ".tmp", dir=final.parent
    )
    os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600: give outputs the user's usual mode
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike[str], legacy: Sequence[str] = ()) -> Iterator[Path]:
    """Yield a temporary directory next to ``path``; it replaces ``path`` only on success.

    The temporary directory holds :data:`MARKER` from the start, so the folder it becomes may
    be replaced by the next run. ``path`` itself must pass :func:`check_output_dir` (absent,
    empty, or made by preshape), checked before and again under the lock
    (``.<name>.lock`` beside it). Under the lock, a killed run's leftovers are handled: its
    ``.<name>.*.tmp`` folders are removed, and a ``.<name>.old`` left between the two renames
    is put back when ``path`` is missing (old or new output, never none).

    Raises:
        OutputPathError: ``path`` is refused (never replaced), or busy with another run.
    """
    final = Path(path)
    check_output_dir(final, legacy)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputPathError(f"{final}: cannot create its parent folder ({exc})") from None
    old = final.with_name(f".{final.name}.old")
    with output_lock(final.with_name(f".{final.name}.lock"), str(final)):
        if old.is_dir() and not final.exists():
            os.replace(old, final)  # a run killed between its two renames: the old output
        check_output_dir(final, legacy)
        stale = re.compile(rf"\.{re.escape(final.name)}\.[a-z0-9_]{{8}}\.tmp")
        _clean_stale(final.parent, stale, recursive=False)
        if old.exists():
            _rmtree(old)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700: the user's usual mode
        try:
            _write_marker(tmp)
            yield tmp
            if final.exists():
                os.replace(final, old)
                os.replace(tmp, final)
                _rmtree(old)
            else:
                os.replace(tmp, final)
        finally:
            if tmp.exists():
                _rmtree(tmp)


def _rmtree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)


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
