"""The one output layer of every stage: what preshape writes, where, and how it is replaced.

Every stage writes through these helpers, so a killed run never leaves a partial file and
nothing preshape did not write is ever deleted or overwritten (issues 12 and 29). This module
holds the single-file writes and re-exports the whole layer; each rule lives, in detail, in the
module that implements it:

Ownership by manifest (:mod:`preshape.outputs_manifest`, :mod:`preshape.outputs_owned`)
    Every folder preshape makes holds :data:`MARKER`, a deterministic JSON manifest of its
    ``kind`` (:data:`KINDS`), whether the run finished and the files preshape wrote there. A
    file the manifest does not list is *foreign*: a command replacing the whole folder refuses
    and names it, one writing in place keeps it and never writes over it.

Where preshape may write (:mod:`preshape.outputs_checks`, :mod:`preshape.names`)
    A non-empty folder without a valid manifest, one of another kind, a link, ``/``, the home
    folder, the current folder, the checkout and their parents are refused; every output path is
    taken lexically first; names from users and logs go through :func:`safe_name` /
    :func:`safe_component`, joined paths through :func:`contained`.

Never follow a link, never write over a non-regular file (here, :mod:`preshape.outputs_checks`)
    :func:`atomic_path` refuses a target that exists and is not a regular file (a FIFO, a device
    such as ``/dev/null``, a folder, a link), and an existing regular file preshape has no
    record of writing; in a folder no manifest marks, a file is written only if absent
    (``link(2)`` then ``unlink``: no replace, even racing). Walks use ``lstat`` and never
    descend into links.

One lock per folder (:mod:`preshape.outputs_lock`)
    ``.F.lock`` beside folder ``F``, whatever the command; a second run waits up to
    ``PRESHAPE_LOCK_TIMEOUT`` seconds, then refuses; a user's file there is never used or
    removed.

A run is visibly complete or visibly not (:mod:`preshape.outputs_folders`,
:mod:`preshape.outputs_journal`)
    :func:`atomic_dir` swaps a complete folder in (old output or new, never a mix);
    :func:`output_dir` writes in place, its manifest incomplete and its :data:`JOURNAL`
    recording each file the run puts there until the last write. Readers call
    :func:`require_complete`, which refuses an incomplete folder, one of another kind, or files
    that do not match its manifest.

Removing outputs (:mod:`preshape.outputs_clean`, :mod:`preshape.outputs_owned`)
    :func:`clean` and :func:`remove_owned` remove only what manifests list or journals record;
    a user's file stays with the folders holding it.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from preshape.names import _lexical, contained, relative_to, safe_component, safe_name
from preshape.outputs_checks import (
    _check_target,
    _protected,
    check_output_dir,
    check_output_file,
    require_complete,
)
from preshape.outputs_clean import CleanSummary, clean
from preshape.outputs_errors import OutputPathError
from preshape.outputs_folders import atomic_dir, output_dir
from preshape.outputs_journal import record_output, record_temporary
from preshape.outputs_lock import lock_path, output_lock
from preshape.outputs_manifest import (
    HASH_LIMIT,
    JOURNAL,
    KINDS,
    MARKER,
    Manifest,
    _is_regular,
    _umask,
    file_sha256,
    read_manifest,
    seal,
)
from preshape.outputs_owned import _owner, owned_files, remove_owned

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
