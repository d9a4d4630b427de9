"""``preshape.jit``: the one line that says the kernels are being compiled (issue 25).

A function compiled with :func:`njit_cached` against an empty numba cache is announced once per
process; a second process that loads it from the cache says nothing. A tiny function stands in
for the kernels, so the test compiles in a second, not the half minute of the real ones (their
wiring to the announcement is held in tests/replay/test_cold_compile.py).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import pytest

from preshape import jit
from preshape.jit import COLD_COMPILE_LINE

_MODULE = textwrap.dedent(
    """
    from preshape.jit import njit_cached

    @njit_cached()
    def add_one(x):
        return x + 1.0
    """
)
_SCRIPT = textwrap.dedent(
    """
    import tiny_kernel
    from preshape.jit import announce_cold_compile
    announce_cold_compile(tiny_kernel.add_one)
    assert tiny_kernel.add_one(1.0) == 2.0
    announce_cold_compile(tiny_kernel.add_one)  # compiled now: never a second line
    """
)


def test_a_cold_cache_is_announced_once_and_a_warm_one_not(tmp_path: Path) -> None:
    (tmp_path / "tiny_kernel.py").write_text(_MODULE)
    cache = tmp_path / "numba"
    env = {
        **os.environ,
        "NUMBA_CACHE_DIR": str(cache),
        "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]),
    }
    prefix = COLD_COMPILE_LINE.split("(")[0]

    def run() -> list[str]:
        out = subprocess.run(
            [sys.executable, "-c", _SCRIPT], cwd=tmp_path, env=env, capture_output=True, text=True
        )
        assert out.returncode == 0, out.stderr
        return [line for line in out.stderr.splitlines() if line.startswith(prefix)]

    cold = run()
    assert len(cold) == 1
    assert str(cache) in cold[0]
    assert any(cache.rglob("*.nbi"))  # numba wrote its index: what the warm run finds
    assert run() == []


def test_is_cached_is_false_without_an_on_disk_cache() -> None:
    plain = SimpleNamespace(overloads={})  # a dispatcher compiled in memory only (read-only)
    assert not jit.is_cached(plain)


def test_the_line_is_printed_at_most_once_per_process(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(jit, "_looked", {"printed": False, "ids": set()})
    monkeypatch.setattr(jit, "is_cached", lambda d: False)
    jit.announce_cold_compile(SimpleNamespace(overloads={}))
    jit.announce_cold_compile(SimpleNamespace(overloads={}))
    lines = [x for x in capsys.readouterr().err.splitlines() if x.startswith("preshape: compiling")]
    assert len(lines) == 1
