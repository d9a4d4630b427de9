"""The output folders: one swapped in whole, or one written in place.

A run is visibly complete or visibly not. :func:`atomic_dir` builds the new folder beside the old
one, writes its manifest last (``complete``) and swaps it in (old output or new, never a mix; a
run killed between the two renames leaves ``.F.old``, put back by the next run).
:func:`output_dir` (tables, reports, sweeps: written in place, resumable) rewrites the manifest
as ``complete: false`` (with the foreign files it found) and starts the folder's journal
(:mod:`preshape.outputs_journal`) before the first write, and writes it as ``complete: true``
with the files now there after the last; a killed run leaves it incomplete. Both check the
folder (:mod:`preshape.outputs_checks`) before and again under its lock
(:mod:`preshape.outputs_lock`), and remove killed runs' temporary files and folders, never a
foreign one.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from preshape.names import _lexical
from preshape.outputs_checks import _inspect
from preshape.outputs_errors import OutputPathError
from preshape.outputs_journal import _drop_journal, _journal_holds, _start_journal
from preshape.outputs_lock import lock_path, output_lock
from preshape.outputs_manifest import (
    MARKER,
    Manifest,
    _committed,
    _drop_manifest_temps,
    _is_regular,
    _Listing,
    _umask,
    _walk,
    _write_manifest,
    read_manifest,
)
from preshape.outputs_owned import _foreign

__all__ = ["atomic_dir", "output_dir"]

#: what :func:`atomic_path` and ``mkdtemp`` leave behind when killed: ``.<name>.<random>...tmp``
_STALE_INSIDE = re.compile(r"\..+\.tmp")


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
