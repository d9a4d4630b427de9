"""``preshape synth`` on every executor: the same files, byte for byte.

Sequentially the logs are written in this process (or, with ``--workers 2``, by a writer process
beside it: tests/datasets/test_synth.py); with the processes executor each worker writes the
logs of the trials it ran; on a Dask cluster (``--scheduler``) the workers simulate and this
process writes. Every way gives the bytes of the sequential run.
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


def test_every_executor_writes_the_same_files(tmp_path: Path, dask_scheduler: str) -> None:
    study = tiny_study(tmp_path, subjects=2)
    reference = _synth(study, tmp_path / "sequential")
    assert sum(name.endswith(".mcap") for name in reference) == 12
    # batches of 3 trials: each of the two workers writes logs, of both phases
    where_run = _synth(
        study, tmp_path / "processes", "--executor", "processes", "--workers", "2",
        "--chunk-size", "3",
    )  # fmt: skip
    assert where_run == reference
    on_dask = _synth(study, tmp_path / "dask", "--scheduler", dask_scheduler, "--chunk-size", "2")
    assert on_dask == reference
