"""The example notebook docs/examples/api.ipynb runs from start to end, in a kernel of this
interpreter, in a temporary folder: it makes the smoke study with the pipeline's commands, reads
its tables, replay run and statistics through ``import preshape`` and replays one trial with a
changed ``s_up`` (issue 28: an example notebook the tests execute)."""

from __future__ import annotations

import re
from pathlib import Path

import pyarrow.parquet as pq
import pytest

nbformat = pytest.importorskip("nbformat", reason="the test extra installs nbformat")
nbclient = pytest.importorskip("nbclient", reason="the test extra installs nbclient")

NOTEBOOK = Path(__file__).resolve().parents[2] / "docs" / "examples" / "api.ipynb"
pytestmark = pytest.mark.slow


def _text(cell: dict) -> str:
    """Everything a code cell printed or showed as text."""
    parts = []
    for out in cell.get("outputs", []):
        parts.append(out.get("text", ""))
        parts.append(out.get("data", {}).get("text/plain", ""))
    return "".join(parts)


def test_the_committed_notebook_is_valid_and_holds_no_outputs() -> None:
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code
    assert all(not c.outputs and c.execution_count is None for c in code)
    source = "\n".join(c.source for c in code)
    for name in ("read_tables", "read_run", "read_stats", "replay_trial", "s_up=2.0"):
        assert f"preshape.{name}" in source or name in source, name


def test_the_example_notebook_runs(
    smoke_study: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The notebook on the smoke study its own ``build-study`` cell made (tests/core/conftest.py:
    made once for the API's tests and this one; the cell skips a study that is there)."""
    nb = nbformat.read(NOTEBOOK, as_version=4)
    monkeypatch.setenv("PRESHAPE_EXAMPLE_ROOT", str(smoke_study["root"]))
    # the kernel's connection file and IPython's profile go to the test's folder, not ~
    monkeypatch.setenv("JUPYTER_RUNTIME_DIR", str(tmp_path / "jupyter-runtime"))
    monkeypatch.setenv("IPYTHONDIR", str(tmp_path / "ipython"))
    client = nbclient.NotebookClient(
        nb,
        timeout=120,  # per cell
        kernel_name="python3",  # this interpreter (ipykernel's own kernel)
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute()  # raises CellExecutionError, with the cell and its traceback, on an error
    cells = [c for c in nb.cells if c.cell_type == "code"]
    assert all(o.output_type != "error" for c in cells for o in c.outputs)
    text = "\n".join(_text(c) for c in cells)
    # the study where the notebook was told to look, read back
    tables = smoke_study["tables"]
    shapes = []
    for name in ("frames", "events", "configurations"):
        meta = pq.read_metadata(tables / f"{name}.parquet")
        shapes.append(f"({meta.num_rows}, {meta.num_columns})")
    assert " ".join(shapes) in text, text[:2000]
    assert "fidelity s_up = 3.0" in text
    assert re.search(r"from stats\.(csv|json)", text)
    assert "mixed_model" in text
    # one trial, paper settings and s_up = 2: fidelity, then counterfactual
    assert re.search(r"S\d\d-compare-\d{3} fidelity counterfactual", text)
    gap = re.search(r"largest change of the commanded speed: ([0-9.]+) deg/s", text)
    assert gap is not None
    assert float(gap.group(1)) > 1.0
    figures = [o for c in cells for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(figures) == 1
