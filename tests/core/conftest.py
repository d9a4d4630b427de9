"""The smoke study of the Python API's tests, made once per test run by the example notebook's
own cells, so the API tests read what the notebook's reader would make and the notebook's test
does not wait for a second study."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[2] / "docs" / "examples" / "api.ipynb"


def notebook_cell(tag: str) -> str:
    """The source of the example notebook's code cell tagged ``tag``."""
    nb = json.loads(NOTEBOOK.read_text(encoding="utf-8"))
    (source,) = [
        "".join(c["source"])
        for c in nb["cells"]
        if c["cell_type"] == "code" and tag in c.get("metadata", {}).get("tags", [])
    ]
    return source


def _build(root: Path) -> None:
    """The notebook's ``paths`` and ``build-study`` cells, run here with its root at ``root``
    (the smoke study: synth, ingest, train, replay --all, analyze)."""
    old = os.environ.get("PRESHAPE_EXAMPLE_ROOT")
    os.environ["PRESHAPE_EXAMPLE_ROOT"] = str(root)
    try:
        namespace: dict[str, object] = {}
        for tag in ("paths", "build-study"):
            # the notebook's own committed code, as its kernel would run it (not input)
            exec(compile(notebook_cell(tag), f"{NOTEBOOK}[{tag}]", "exec"), namespace)
    finally:
        if old is None:
            os.environ.pop("PRESHAPE_EXAMPLE_ROOT", None)
        else:
            os.environ["PRESHAPE_EXAMPLE_ROOT"] = old


@pytest.fixture(scope="session")
def smoke_study(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The smoke study's folders (read only), as make lays them out under one root: ``root``,
    ``tables``, ``model``, ``run``, ``report``. Built once per test run and shared by the
    pytest-xdist workers (the first builds it under a lock, the others wait and read it)."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    root, done = shared / "shared-api-smoke", shared / "shared-api-smoke.done"
    with open(shared / "shared-api-smoke.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not done.exists():
                shutil.rmtree(root, ignore_errors=True)  # a build that failed half way
                _build(root)
                done.touch()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return {
        "root": root,
        "tables": root / "data" / "tables" / "smoke",
        "model": root / "data" / "models" / "smoke" / "hmm.json",
        "run": root / "data" / "replay" / "smoke" / "main",
        "report": root / "reports" / "smoke",
    }
