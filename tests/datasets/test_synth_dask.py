"""``preshape synth --scheduler``: on a Dask cluster, the sequential run's files, byte for byte.

The workers simulate and this process writes the logs. The other ways are compared in
tests/datasets/test_synth.py (a writer process beside the simulation; worker processes that
write the logs of the trials they ran).
"""

from __future__ import annotations

from pathlib import Path

from preshape.cli import main
from tests.datasets.kit import tiny_study


def _content(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def _synth(study: Path, out: Path, *extra: str) -> dict[str, bytes]:
    assert main(["synth", "--study", str(study), "--out", str(out), "--no-progress", *extra]) == 0
    return _content(out)


def test_synth_on_a_dask_cluster_writes_the_sequential_files(
    tmp_path: Path, dask_scheduler: str
) -> None:
    study = tiny_study(tmp_path, subjects=2)
    reference = _synth(study, tmp_path / "sequential")
    assert sum(name.endswith(".mcap") for name in reference) == 12
    on_dask = _synth(study, tmp_path / "dask", "--scheduler", dask_scheduler, "--chunk-size", "2")
    assert on_dask == reference
