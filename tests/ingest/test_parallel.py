"""ingest --workers: the tables are bit for bit those of a sequential ingest, whatever the worker
count or executor; a log that fails in a worker is reported as it is sequentially."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from preshape.ingest import IngestError
from preshape.ingest.run import ingest_paths
from preshape.ingest.topicmap import load_topic_map
from tests.ingest.fixtures import TrialSpec, write_log

TABLES = ("trials", "frames", "events", "configurations", "ingest_report")


def _study(root: Path) -> Path:
    """Six logs of two subjects (one of them in ROS 1), plus one file that is not a log."""
    logs = root / "logs"
    for s, subject in enumerate(("S01", "S02")):
        for k in range(3):
            trial_id = f"{subject}-test-{k:03d}"
            spec = TrialSpec(
                trial_id,
                n_frames=40 + 17 * k + 5 * s,
                subject=subject,
                trial_index=k,
                seed=10 * s + k,
                t0_ns=1_700_000_000_000_000_000 + (10 * s + k) * 10**11,
            )
            fmt, ext = ("bag", ".bag") if (s, k) == (1, 2) else ("mcap", ".mcap")
            path = logs / subject / f"{trial_id}{ext}"
            path.parent.mkdir(parents=True, exist_ok=True)
            write_log(path, [spec], fmt, seed=100 + 10 * s + k)
    (logs / "S01" / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x01" * 40)
    return logs


def _digests(out: Path) -> dict[str, str]:
    return {t: hashlib.sha256((out / f"{t}.parquet").read_bytes()).hexdigest() for t in TABLES}


def _ingest(logs: Path, out: Path, **options: object):
    return ingest_paths([logs], out, load_topic_map("default"), progress=False, **options)


def test_tables_are_bit_identical_with_one_or_two_workers(tmp_path: Path) -> None:
    logs = _study(tmp_path)
    one = _ingest(logs, tmp_path / "one", workers=1)
    two = _ingest(logs, tmp_path / "two", workers=2)
    assert _digests(tmp_path / "one") == _digests(tmp_path / "two")
    assert [(f.file, f.status, f.error) for f in one.files] == [
        (f.file, f.status, f.error) for f in two.files
    ]
    assert one.n_trials == two.n_trials == 6
    # the one broken log fails in its worker as it does here; the others are complete
    assert [f.status for f in two.files].count("failed") == 1
    assert sum(f.status == "ok" for f in two.files) == 6


def test_second_parallel_run_reads_nothing_again(tmp_path: Path) -> None:
    logs = _study(tmp_path)
    out = tmp_path / "tables"
    _ingest(logs, out, workers=2)
    first = _digests(out)
    again = _ingest(logs, out, workers=2)
    # the report says "skipped" where it said "ok": every other table is the same file
    assert {t: d for t, d in _digests(out).items() if t != "ingest_report"} == {
        t: d for t, d in first.items() if t != "ingest_report"
    }
    statuses = {f.status for f in again.files if f.file != "S01/broken.mcap"}
    assert statuses == {"skipped"}


def test_dask_gives_the_same_tables(tmp_path: Path, dask_scheduler: str) -> None:
    logs = _study(tmp_path)
    _ingest(logs, tmp_path / "seq")
    _ingest(logs, tmp_path / "dask", executor="dask", scheduler=dask_scheduler)
    assert _digests(tmp_path / "seq") == _digests(tmp_path / "dask")


def test_executor_options_are_checked_before_any_log_is_read(tmp_path: Path) -> None:
    """The options of preshape.executors, named as the command line spells them; nothing is
    written."""
    logs = _study(tmp_path)
    out = tmp_path / "tables"
    with pytest.raises(IngestError, match="--workers: expected ≥ 1, got 0"):
        _ingest(logs, out, workers=0)
    with pytest.raises(IngestError, match="--scheduler needs --executor dask"):
        _ingest(logs, out, executor="processes", workers=2, scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(
        IngestError, match=r"--executor: expected one of \['sequential', 'processes', 'dask'\]"
    ):
        _ingest(logs, out, executor="threads", workers=2)
    assert not out.exists()
