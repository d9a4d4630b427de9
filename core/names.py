"""Names and paths of outputs: what may name a file or folder, and where a path may lead.

Names that become path components (trial ids, sweep names, task names) go through
:func:`safe_name` (refused unless already safe: names a user chose) or :func:`safe_component`
(sanitised: names from log content). Parts joined under an output folder go through
:func:`contained`, which refuses a result outside it. Every command's output path is taken
lexically first (:func:`_lexical`: ``run/sub/..`` is ``run``, no ``sub/`` is made).
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

from preshape.outputs_errors import OutputPathError

__all__ = ["contained", "relative_to", "safe_component", "safe_name"]

_NAME_OK = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_NAME_BAD_CHAR = re.compile(r"[^A-Za-z0-9_.-]")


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


def relative_to(path: str | os.PathLike[str], start: str | os.PathLike[str]) -> str:
    """``path`` relative to ``start`` (POSIX separators), for paths stored in outputs."""
    return Path(os.path.relpath(Path(path).resolve(), Path(start).resolve())).as_posix()
