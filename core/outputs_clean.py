"""Removing outputs: ``preshape clean`` and ``make clean-data``.

:func:`clean` removes only the files manifests list (and, when the manifest is incomplete,
those its journal records), then the manifests and the folders left empty; a user's file stays
with the folders holding it, said once. Each folder is cleaned under its lock; a root that is a
link, ``/``, the home folder, the current folder, the checkout or one of their parents is
refused before anything is walked.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from preshape.outputs_checks import _protected
from preshape.outputs_errors import OutputPathError
from preshape.outputs_journal import _drop_journal
from preshape.outputs_lock import lock_path, output_lock
from preshape.outputs_manifest import (
    MARKER,
    _drop_manifest_temps,
    _is_regular,
    _walk,
    read_manifest,
)
from preshape.outputs_owned import _foreign

__all__ = ["CleanSummary", "clean"]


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
