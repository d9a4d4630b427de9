"""The memory-page tuning is opt-in (``PRESHAPE_HUGEPAGES=off``), applied only by the command's
entry, never by importing preshape, and a setting the user made is kept (preshape.pages)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from preshape.pages import ARROW_ENV, HUGEPAGES_ENV, NUMPY_ENV

# what the process ended with: the variables, numpy's advice flag (the private switch returns
# the flag it held; the probe only reads it) and Arrow's pool
REPORT = """
import os, numpy as np, pyarrow as pa
advice = np._core.multiarray._set_madvise_hugepage(True)
pool = pa.default_memory_pool().backend_name
print(os.environ.get("{numpy}"), advice, os.environ.get("{arrow}"), pool)
"""
# the command: `preshape --version` through its entry, then the report
COMMAND = (
    """
import contextlib, io
from preshape.cli import main
try:
    with contextlib.redirect_stdout(io.StringIO()):
        code = main(["--version"])
except SystemExit as exc:
    code = exc.code
print(code)
"""
    + REPORT
)
# a library user: preshape's packages imported and used, no command
LIBRARY = (
    """
import preshape, preshape.pages, preshape.model, preshape.io, preshape.tables
from preshape.model import paper_transmat
paper_transmat(2)
print(0)
"""
    + REPORT
)


def _probe(code: str, env: dict[str, str]) -> list[str]:
    clean = {k: v for k, v in os.environ.items() if k not in (NUMPY_ENV, ARROW_ENV, HUGEPAGES_ENV)}
    text = code.format(numpy=NUMPY_ENV, arrow=ARROW_ENV)
    out = subprocess.run(
        [sys.executable, "-c", text], env=clean | env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


def _default_pool() -> str:
    return _probe("print(0)\n" + REPORT, {})[-1]


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        # the default: numpy and Arrow as they come
        ({}, ["0", "None", "True", "None", "default"]),
        ({HUGEPAGES_ENV: "on"}, ["0", "None", "True", "None", "default"]),
        # the tuning, asked for (upper case and spaces as a user might type them)
        ({HUGEPAGES_ENV: " OFF "}, ["0", "0", "False", "system", "system"]),
        # asked for, but the user's own settings are kept
        (
            {HUGEPAGES_ENV: "off", NUMPY_ENV: "1", ARROW_ENV: "jemalloc"},
            ["0", "1", "True", "jemalloc", "jemalloc"],
        ),
    ],
)
def test_the_command_applies_the_choice(env: dict[str, str], expected: list[str]) -> None:
    expected = [_default_pool() if e == "default" else e for e in expected]
    assert _probe(COMMAND, env) == expected


def test_importing_preshape_changes_nothing_even_when_the_tuning_is_asked_for() -> None:
    assert _probe(LIBRARY, {HUGEPAGES_ENV: "off"}) == ["0", "None", "True", "None", _default_pool()]


def test_an_unknown_choice_is_refused_naming_the_variable() -> None:
    env = {k: v for k, v in os.environ.items() if k != HUGEPAGES_ENV} | {HUGEPAGES_ENV: "auto"}
    out = subprocess.run(
        [sys.executable, "-m", "preshape", "--version"], env=env, capture_output=True, text=True
    )
    assert out.returncode == 2
    assert "PRESHAPE_HUGEPAGES='auto': expected one of on, off" in out.stderr


def test_a_pool_set_after_pyarrow_was_imported_is_used() -> None:
    probe = (
        "import pyarrow as pa\nfrom preshape.pages import tune_memory\n"
        "pa.default_memory_pool()\ntune_memory()\nprint(pa.default_memory_pool().backend_name)"
    )
    assert _probe(probe, {HUGEPAGES_ENV: "off"}) == ["system"]


def test_no_module_calls_numpys_private_switch() -> None:
    repo = Path(__file__).resolve().parents[2]
    folders = ("core", "model", "replay", "ingest", "datasets", "analysis", "sweeps")
    modules = [p for folder in folders for p in (repo / folder).rglob("*.py")]
    assert len(modules) > 100
    callers = [p for p in modules if "_set_madvise_hugepage" in p.read_text(encoding="utf-8")]
    assert callers == []
