"""Ownership: which files in an output folder are preshape's, and which are foreign.

Preshape's files in a folder are those its manifest lists (with their size) and, while the
manifest is incomplete, those the run's journal records (:func:`_owned`). Any other file in a
marked folder -- a user's file dropped in, a link, a FIFO -- is *foreign* (:func:`_foreign`): a
command replacing the whole folder refuses and names the foreign files (moving them would change
the user's folder behind their back, deleting them would lose them; refusing says what to do);
a command writing in place keeps them, and refuses to write over one. :func:`owned_files` is
what a report may link; :func:`remove_owned` removes, inside an output being written (ingest's
parts), only what is preshape's.
"""

from __future__ import annotations

import contextlib
import os
import stat
from collections.abc import Iterable
from pathlib import Path

from preshape.outputs_errors import OutputPathError
from preshape.outputs_journal import _read_journal
from preshape.outputs_manifest import (
    MARKER,
    Manifest,
    _is_regular,
    _Listing,
    _walk,
    _walk_tree,
    read_manifest,
)

__all__ = ["owned_files", "remove_owned"]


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
