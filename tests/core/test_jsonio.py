"""Strict JSON of user files (issue 29 class 13): repeated keys are refused, naming the key."""

from __future__ import annotations

import json
import pickle

import pytest

from preshape.jsonio import DuplicateKeyError, loads_strict


def test_loads_strict_refuses_a_repeated_key_at_any_depth() -> None:
    """Issue 29 class 13: json.loads keeps the last of two equal keys; loads_strict refuses the
    document, naming the key, wherever the object is (top level, in a list, nested)."""
    assert json.loads('{"a": 1, "a": 2}') == {"a": 2}  # what the standard parser does
    assert loads_strict('{"a": [1, {"b": 2}], "c": {"d": null}}') == {
        "a": [1, {"b": 2}],
        "c": {"d": None},
    }
    for doc, key in (('{"a": 1, "a": 2}', "a"), ('[{"x": {"y": 1, "y": 1}}]', "y")):
        with pytest.raises(DuplicateKeyError, match=f"key '{key}' is given twice") as info:
            loads_strict(doc)
        assert isinstance(info.value, json.JSONDecodeError)  # callers' "not valid JSON"
        assert str(pickle.loads(pickle.dumps(info.value))) == str(info.value)
