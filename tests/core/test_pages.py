"""numpy's huge-page advice off and Arrow's system allocator in preshape's processes, unless
the user chose otherwise (preshape.pages)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from preshape.pages import ARROW_ENV, NUMPY_ENV

PROBE = """
import os, numpy as np, pyarrow as pa
from preshape.pages import tune_memory
tune_memory()
advice = np._core.multiarray._set_madvise_hugepage(True)
print(os.environ["{numpy}"], advice, os.environ["{arrow}"], pa.default_memory_pool().backend_name)
"""


@pytest.mark.parametrize(
    ("user", "expected"),
    [
        ({}, "0 False system system"),
        ({NUMPY_ENV: "1", ARROW_ENV: "jemalloc"}, "1 True jemalloc jemalloc"),
    ],
)
def test_memory_settings_apply_unless_the_user_set_them(
    user: dict[str, str], expected: str
) -> None:
    env = {k: v for k, v in os.environ.items() if k not in (NUMPY_ENV, ARROW_ENV)} | user
    probe = PROBE.format(numpy=NUMPY_ENV, arrow=ARROW_ENV)
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    # `advice` is the flag numpy held when the probe switched it back on
    assert out.stdout.strip() == expected


def test_a_pool_set_after_pyarrow_was_imported_is_used() -> None:
    probe = (
        "import pyarrow as pa\nfrom preshape.pages import tune_memory\n"
        "pa.default_memory_pool()\ntune_memory()\nprint(pa.default_memory_pool().backend_name)"
    )
    env = {k: v for k, v in os.environ.items() if k not in (NUMPY_ENV, ARROW_ENV)}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "system"
