"""The checks before preshape writes an output folder or file, or reads one.

A folder that exists, is not empty and holds no valid manifest is refused, whatever the names of
the files in it; so is a folder of another kind (``replay --out`` pointed at an ingest's
tables), a symbolic link, and a folder about to be replaced that holds foreign files
(:func:`_inspect`, :func:`check_output_dir`). ``/``, the home folder, the current folder and its
ancestors, the checkout and their parents are always refused (:func:`_protected`).

A single output file (:func:`_check_target`, :func:`check_output_file`) that exists and is not a
regular file (a FIFO, a device such as ``/dev/null``, a folder, a link) is refused, and so is an
existing regular file preshape has no record of writing: in a marked folder one its manifest
does not list (or lists with another size), in any other folder every existing file.

Readers call :func:`require_complete`, which refuses a folder with no manifest, an incomplete
one, one of another kind, or files that do not match it -- so analyze never reads new CSVs
beside an old ``stats.json`` and a reader never takes one run's ``trials.parquet`` with
another's frames.
"""

from __future__ import annotations

import contextlib
import os
import stat
from collections.abc import Iterable
from pathlib import Path

from preshape.names import _lexical
from preshape.outputs_errors import OutputPathError
from preshape.outputs_journal import _read_journal
from preshape.outputs_lock import _open_lock, lock_path
from preshape.outputs_manifest import (
    KINDS,
    MARKER,
    Manifest,
    _is_regular,
    _walk,
    read_manifest,
)
from preshape.outputs_owned import _foreign, _owner

__all__ = ["check_output_dir", "check_output_file", "require_complete"]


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


def check_output_file(path: str | os.PathLike[str]) -> None:
    """Refuse ``path`` as a single output file now, before the work that makes it: what
    :func:`atomic_path` would refuse at the end (a FIFO, a device, a folder, a link, a file
    preshape has no record of writing).

    Raises:
        OutputPathError: naming the path and why.
    """
    _check_target(_lexical(path))
