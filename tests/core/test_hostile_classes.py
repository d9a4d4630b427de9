"""Issue 29 named 25 classes of hostile input; each must keep a test that reproduces it.

The tests that hold a class say so in their docstring (``Issue 29 class N: ...``). This file
reads the suite's source (it runs nothing) and fails when a class has no such test, so that a
clean-up cannot silently drop the only test of a class. It counts only docstrings of collected
test functions (``test_*`` at module level or in a ``Test*`` class), not comments.
"""

from __future__ import annotations

import ast
import re
from collections import defaultdict
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]
CLASSES = range(1, 26)
_TAG = re.compile(r"\AIssue 29 class (\d+)\b")


def _test_functions(tree: ast.Module) -> list[ast.FunctionDef | ast.AsyncFunctionDef]:
    found: list[ast.FunctionDef | ast.AsyncFunctionDef] = []
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name.startswith(
            "test"
        ):
            found.append(node)
        elif isinstance(node, ast.ClassDef) and node.name.startswith("Test"):
            found.extend(
                n
                for n in node.body
                if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)
                and n.name.startswith("test")
            )
    return found


def tagged_tests() -> dict[int, list[str]]:
    """Class number -> ``file::test`` of the tests whose docstring names it."""
    out: dict[int, list[str]] = defaultdict(list)
    for path in sorted(TESTS.rglob("test_*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for fn in _test_functions(tree):
            doc = ast.get_docstring(fn) or ""
            match = _TAG.match(doc)
            if match:
                out[int(match.group(1))].append(f"{path.relative_to(TESTS)}::{fn.name}")
    return out


def test_every_hostile_class_has_a_test_named_after_it() -> None:
    tagged = tagged_tests()
    missing = [n for n in CLASSES if not tagged.get(n)]
    assert not missing, f"issue 29 classes without a test naming them: {missing}"
    assert set(tagged) <= set(CLASSES), (
        f"unknown class numbers: {sorted(set(tagged) - set(CLASSES))}"
    )


def test_the_tag_is_read_from_docstrings_only() -> None:
    """The scanner is not fooled by comments or helpers: only test functions' docstrings."""
    source = (
        "# Issue 29 class 3: a comment\n"
        "def helper():\n    '''Issue 29 class 4: not a test'''\n"
        "def test_a():\n    '''Issue 29 class 5: counted'''\n"
        "class TestB:\n    def test_c(self):\n        '''Issue 29 class 6: counted'''\n"
    )
    tree = ast.parse(source)
    docs = [ast.get_docstring(f) or "" for f in _test_functions(tree)]
    numbers = sorted(int(m.group(1)) for d in docs if (m := _TAG.match(d)))
    assert numbers == [5, 6]
