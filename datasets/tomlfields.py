"""Typed, validated access to the TOML files of ``datasets`` (scenes and studies).

One place for the checks every file kind needs, so each error names the file and the field
(``<file>.<table>[i].<field>``) and says what was expected, the same way everywhere.
"""

from __future__ import annotations

import builtins
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from preshape.datasets.errors import DatasetError
from preshape.io import OutputPathError, safe_name
from preshape.small_files import SmallFileError, read_small_text

__all__ = ["Fields", "builtin_named", "read_toml", "resolve_named"]


def resolve_named(name_or_path: str | Path, folder: Path, kind: str) -> Path:
    """A bundled file's name (``"tripod"`` → ``folder/tripod.toml``) or a path, unchanged.

    Args:
        name_or_path: a bare name of a file in ``folder``, or a path (anything with a
            ``.toml`` suffix, a folder part, or that exists).
        folder: where the bundled files of this kind live.
        kind: what the file is (``"scene"``, ``"study"``), for the error message.

    Raises:
        DatasetError: a bare name with no such file in ``folder`` (the known names listed).
    """
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or len(p.parts) > 1:
        return p
    candidate = folder / f"{name_or_path}.toml"
    if not candidate.exists():
        known = sorted(f.stem for f in folder.glob("*.toml"))
        raise DatasetError(f"{kind} {name_or_path!r} not found in {folder}; known: {known}")
    return candidate


def builtin_named(name: str, folder: Path, kind: str) -> Path:
    """The bundled file of a name that came from data (a log's study column, a report).

    Unlike :func:`resolve_named`, the name is never taken as a path: it must be one safe path
    component naming a ``.toml`` file of ``folder``, so a log cannot make preshape open a FIFO,
    a device or a file outside the package.

    Raises:
        DatasetError: the name is not a safe component, or names no bundled file (the known
            names listed).
    """
    try:
        safe_name(name, f"{kind} name")
    except OutputPathError as exc:
        raise DatasetError(f"{exc}; expected the name of a bundled {kind}") from None
    candidate = folder / f"{name}.toml"
    if not candidate.is_file():
        known = sorted(f.stem for f in folder.glob("*.toml"))
        raise DatasetError(f"{kind} {name!r} is not a bundled {kind}; known: {known}")
    return candidate


def read_toml(path: Path, kind: str) -> dict[str, Any]:
    """Parse a TOML file, every failure a :class:`DatasetError` naming the file.

    The file is read by :func:`preshape.small_files.read_small_text`: a regular file of at most
    1 MiB (a FIFO, a device or a folder is refused before anything is read).

    Raises:
        DatasetError: the file is missing, not a regular file, too large, unreadable, not
            UTF-8 or not TOML.
    """
    try:
        text = read_small_text(path, f"{kind} file")
    except SmallFileError as exc:
        raise DatasetError(str(exc)) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DatasetError(f"{path}: not a readable TOML file ({exc})") from None


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


class Fields:
    """One TOML table: unknown keys refused up front, then typed getters.

    A getter's ``default`` of None means the field is required.

    Args:
        table: the parsed table.
        where: its location for messages (``<file>`` or ``<file>.objects[2]``).
        allowed: the keys the table may have.

    Raises:
        DatasetError: ``table`` is not a table, or has keys outside ``allowed``.
    """

    def __init__(self, table: Any, where: str, allowed: set[str]) -> None:
        if not isinstance(table, dict):
            raise DatasetError(f"{where}: expected a table")
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise DatasetError(f"{where}: unknown field(s) {unknown}; allowed: {sorted(allowed)}")
        self.t = table
        self.where = where

    def get(self, key: str, default: Any, expected: str) -> Any:
        """The raw value, or ``default``; a missing required field says what was expected."""
        if key not in self.t:
            if default is None:
                raise DatasetError(f"{self.where}.{key}: missing (expected {expected})")
            return default
        return self.t[key]

    def str(self, key: str, default: str | None = None, choices: tuple[str, ...] = ()) -> str:
        """A string, optionally one of ``choices``."""
        expected = f"one of {list(choices)}" if choices else "a string"
        v = self.get(key, default, expected)
        if not isinstance(v, str) or (choices and v not in choices):
            raise DatasetError(f"{self.where}.{key}: expected {expected}, got {v!r}")
        return v

    # The getters named str, int and float shadow the builtins in the rest of the class body,
    # so the annotations below spell them builtins.str, builtins.int, builtins.float.
    def int(
        self,
        key: builtins.str,
        default: builtins.int | None = None,
        minimum: builtins.int = 0,
        maximum: builtins.int | None = None,
    ) -> builtins.int:
        """An integer (not a bool) of at least ``minimum`` (and at most ``maximum``)."""
        expected = (
            f"an integer >= {minimum}"
            if maximum is None
            else f"an integer in [{minimum}, {maximum}]"
        )
        v = self.get(key, default, expected)
        if (
            not isinstance(v, int)
            or isinstance(v, bool)
            or v < minimum
            or (maximum is not None and v > maximum)
        ):
            raise DatasetError(f"{self.where}.{key}: expected {expected}, got {v!r}")
        return v

    def float(
        self,
        key: builtins.str,
        default: builtins.float | None = None,
        positive: bool = True,
        maximum: builtins.float | None = None,
    ) -> builtins.float:
        """A finite number, by default also > 0 (and at most ``maximum``)."""
        expected = "a positive number" if positive else "a finite number"
        if maximum is not None:
            expected += f" <= {maximum:g}"
        v = self.get(key, default, expected)
        if (
            not _is_number(v)
            or not math.isfinite(float(v))
            or (positive and float(v) <= 0)
            or (maximum is not None and float(v) > maximum)
        ):
            raise DatasetError(f"{self.where}.{key}: expected {expected}, got {v!r}")
        return float(v)

    def range(
        self,
        key: builtins.str,
        lo: builtins.float,
        hi: builtins.float,
        default: list[builtins.float] | None = None,
    ) -> tuple[builtins.float, builtins.float]:
        """``[low, high]`` with ``lo <= low <= high <= hi``."""
        expected = f"[low, high] with {lo} <= low <= high <= {hi}"
        v = self.get(key, default, expected)
        if (
            not isinstance(v, list)
            or len(v) != 2
            or not all(_is_number(x) for x in v)
            or not lo <= float(v[0]) <= float(v[1]) <= hi
        ):
            raise DatasetError(f"{self.where}.{key}: expected {expected}, got {v!r}")
        return float(v[0]), float(v[1])

    def vec3(self, key: builtins.str) -> NDArray[np.float64]:
        """A required list of 3 finite numbers."""
        v = self.get(key, None, "3 numbers")
        if (
            not isinstance(v, list)
            or len(v) != 3
            or not all(_is_number(x) for x in v)
            or not all(math.isfinite(float(x)) for x in v)
        ):
            raise DatasetError(f"{self.where}.{key}: expected 3 finite numbers, got {v!r}")
        return np.array([float(x) for x in v])

    def sub(self, key: builtins.str, allowed: set[builtins.str]) -> Fields:
        """The sub-table ``key`` (empty when absent)."""
        return Fields(self.t.get(key, {}), f"{self.where}.{key}", allowed)

    def tables(
        self, key: builtins.str, allowed: set[builtins.str], what: builtins.str
    ) -> list[Fields]:
        """A required, non-empty array of tables (``[[key]]``), each checked like a table.

        Args:
            key: the array's name.
            allowed: the keys each table may have.
            what: how the file spells one entry (``"[[objects]]"``), for the message.
        """
        raw = self.t.get(key)
        if not isinstance(raw, list) or not raw:
            raise DatasetError(f"{self.where}.{key}: expected at least one {what} table")
        return [Fields(r, f"{self.where}.{key}[{i}]", allowed) for i, r in enumerate(raw)]
