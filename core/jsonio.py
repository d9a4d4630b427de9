"""JSON that preshape reads from users, parsed strictly: a key given twice is refused.

``json.loads`` keeps the last of two equal keys in an object, so a model file with two
``"means"`` would silently load the second (issue 29 class 13). Every JSON document a user can
hand to preshape (model files, run directories' ``run.json``) goes through :func:`loads_strict`,
which refuses a repeated key anywhere in the document and names it.
"""

from __future__ import annotations

import json
from typing import Any

__all__ = ["DuplicateKeyError", "loads_strict"]


class DuplicateKeyError(json.JSONDecodeError):
    """An object of the document gives the same key twice.

    A :class:`json.JSONDecodeError` (so a :class:`ValueError`), so callers that already say
    "not valid JSON" for a syntax error say it for this one too; the message names the key
    (the hook that finds it is not told where it is in the text).
    """

    def __init__(self, key: str, where: str) -> None:
        message = f"key {key!r} is given twice in {where}"
        ValueError.__init__(self, message)
        self.msg = message
        self.doc = ""
        self.pos = 0
        self.lineno = 0
        self.colno = 0
        self.key = key
        self.where = where

    def __reduce__(self) -> tuple[type[DuplicateKeyError], tuple[str, str]]:
        # picklable across worker processes, with the constructor's arguments
        return type(self), (self.key, self.where)


def _refuse_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            shown = sorted(out)[:5]
            raise DuplicateKeyError(key, f"an object with keys {shown}")
        out[key] = value
    return out


def loads_strict(text: str | bytes) -> Any:
    """Parse JSON like :func:`json.loads`, refusing a key repeated in any object.

    Raises:
        DuplicateKeyError: an object repeats a key (the message names it).
        json.JSONDecodeError: not valid JSON.
        UnicodeDecodeError: bytes that are not UTF-8/16/32.
    """
    return json.loads(text, object_pairs_hook=_refuse_duplicates)
