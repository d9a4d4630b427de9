"""numpy's huge-page advice is off in preshape's processes unless the user chose (pages.py)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from preshape.pages import ENV

PROBE = (
    "import os, numpy as np\n"
    "from preshape.pages import no_hugepage_advice\n"
    "off = no_hugepage_advice()\n"
    "prev = np._core.multiarray._set_madvise_hugepage(True)\n"
    "print(off, os.environ['{env}'], prev)\n"
)


@pytest.mark.parametrize(
    ("user", "expected"),
    [(None, "True 0 False"), ("1", "False 1 True"), ("0", "True 0 False")],
)
def test_the_advice_is_off_unless_the_user_set_numpys_switch(
    user: str | None, expected: str
) -> None:
    import os

    env = {k: v for k, v in os.environ.items() if k != ENV}
    if user is not None:
        env[ENV] = user
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(env=ENV)], env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    # the flag numpy held when the probe switched it back on: False where preshape turned it off
    assert out.stdout.strip() == expected
