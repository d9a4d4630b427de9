"""Ingest many logs into one table folder: parts, content-hash skipping, atomic assembly.

Each log is ingested into its own part folder under ``<out>/.ingest/parts/`` (named by the
content hash of the log, the topic map and the options), written under a temporary name and
renamed when complete. A log whose part exists is not read again (``skipped``). The tables
``trials``, ``frames``, ``events``, ``configurations`` and ``ingest_report`` are then assembled
from the parts in the order of the logs' relative paths (deterministic row order; frames keep
one row group per trial), each written to a temporary file and renamed, ``trials.parquet``
last (it is the stage's make target). One bad log never stops the others unless ``strict``. Logs
are read ahead in parallel with a parallel executor of :mod:`preshape.executors` (``processes``
or ``dask``, whose workers must see the logs and the table folder at the same paths), one task
per log (:func:`_ingest_job`: read, decode, segment, align, write the part under a temporary name,
rename it); the loop takes their outcomes in the logs' order. The tables do not depend on the
executor, the number of workers or the order the tasks finish in: a part is a function of its
log alone. A log whose worker fails (killed, a lost connection) is that log's failure, reported
like a log that cannot be read.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from tqdm import tqdm

from preshape.arrow import int64_column, repeated_string, string_column, table_from_rows
from preshape.executors import (
    PROCESSES,
    SEQUENTIAL,
    ExecutorOptions,
    Outcome,
    executor_options,
    open_executor,
    stream,
)
from preshape.ingest.detect import LogSource, Problem, discover
from preshape.ingest.errors import IngestError
from preshape.ingest.labels import labels_digest
from preshape.ingest.limits import check_environment
from preshape.ingest.logfile import LogResult, ingest_log
from preshape.ingest.parts import PartFrames, PartWriter, is_complete_part, read_part_table
from preshape.io import (
    OutputPathError,
    atomic_path,
    atomic_write_json,
    file_sha256,
    output_dir,
    record_output,
    record_temporary,
    remove_owned,
)
from preshape.tables import CONFIGURATIONS, EVENTS, INGEST_REPORT, TRIALS, frames_schema
from preshape.text import for_terminal

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator, Sequence

    from preshape.ingest.topicmap import TopicMap

__all__ = ["INGEST_VERSION", "IngestJob", "IngestSummary", "ingest_paths"]

#: bump when the tables a log gives change, so cached parts are not reused
INGEST_VERSION = "ingest-2"  # 2: the trials design columns (pair_id, start errors, onset)
_STATE = ".ingest"
#: a table folder made before output markers existed holds this (it may be written again)
#: the kind of output a table folder is (``preshape.io`` manifest)
_KIND = "ingest-tables"


def _file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


_FILE_MODE = _file_mode()


@dataclass
class FileOutcome:
    """What happened to one log (or to a path that named none)."""

    file: str
    format: str
    status: str  # ok | partial | failed | skipped
    error: str | None
    n_trials: int = 0
    n_frames: int = 0
    cached_status: str | None = None
    topic_lines: list[str] = field(default_factory=list)

    @property
    def ingested(self) -> bool:
        """Fully in the tables (skipped counts when the cached result was ok)."""
        return (self.cached_status or self.status) == "ok"


@dataclass
class IngestSummary:
    """The outcome of an ingest run."""

    out: Path
    files: list[FileOutcome] = field(default_factory=list)
    n_trials: int = 0
    n_frames: int = 0

    @property
    def all_ingested(self) -> bool:
        """Every log was read completely and nothing named a non-log."""
        return bool(self.files) and all(f.ingested for f in self.files)


def _content_hash(source: LogSource) -> str:
    if len(source.files) == 1 and source.files[0] == source.path:
        return file_sha256(source.path)
    h = hashlib.sha256()
    for f in sorted(source.files):
        h.update(f.name.encode("utf-8") + b"\0" + file_sha256(f).encode("ascii"))
    return h.hexdigest()


def _root(paths: Sequence[str | os.PathLike[str]], sources: list[LogSource]) -> Path:
    bases = []
    for raw in paths:
        p = Path(os.fspath(raw))
        bases.append(p if p.is_dir() else p.parent)
    bases.extend(s.path.parent for s in sources)
    return Path(os.path.commonpath([str(b.resolve()) for b in bases])) if bases else Path.cwd()


def _report_rows(
    rel: str, fmt: str, sha: str, result: LogResult | None, error: str | None, status: str
) -> list[dict[str, object]]:
    if result is None:
        return [
            {
                "file": rel,
                "format": fmt,
                "status": status,
                "error": error,
                "topic": None,
                "declared": None,
                "read": None,
                "flags": "",
                "sha256": sha,
            }
        ]
    declared = result.declared
    topics = sorted(set(result.read) | set(declared or {}))
    rows: list[dict[str, object]] = []
    for topic in topics:
        flags = sorted(result.topic_flags.get(topic, set()))
        rows.append(
            {
                "file": rel,
                "format": fmt,
                "status": status,
                "error": None,
                "topic": topic,
                "declared": None if declared is None else declared.get(topic, 0),
                "read": result.read.get(topic, 0),
                "flags": ",".join(flags),
                "sha256": sha,
            }
        )
    total_declared = None if declared is None else sum(declared.values())
    rows.insert(
        0,
        {
            "file": rel,
            "format": fmt,
            "status": status,
            "error": error,
            "topic": None,
            "declared": total_declared,
            "read": sum(result.read.values()),
            "flags": ",".join(result.flags),
            "sha256": sha,
        },
    )
    return rows


def _reconcile(result: LogResult) -> tuple[str, str | None]:
    """Status and error from what was read against what the container declares."""
    problems: list[str] = list(result.problems)
    if result.damage:
        problems.append(result.damage)
    if result.declared is not None:
        for topic in sorted(set(result.declared) | set(result.read)):
            d, r = result.declared.get(topic, 0), result.read.get(topic, 0)
            if r < d:
                problems.append(f"topic {topic}: declared {d} messages, read {r}")
                result.topic_flags.setdefault(topic, set()).add("count_shortfall")
            elif r > d:
                problems.append(f"topic {topic}: declared {d} messages, read {r} (more)")
                result.topic_flags.setdefault(topic, set()).add("count_excess")
    elif "recovered" not in result.flags:
        result.flags.append("no_declared_counts")
    if result.n_trials == 0:
        problems.append("no trials in the log")
    if problems:
        return "partial", "; ".join(problems)
    return "ok", None


def _check_declared(source: LogSource, result: LogResult) -> None:
    """The counts a container declares must be counts the report can hold (int64): a
    ``metadata.yaml`` or MCAP statistics record may declare any number.

    Raises:
        IngestError: naming the file, the topic and the count.
    """
    for topic, count in sorted((result.declared or {}).items()):
        if not 0 <= count < 2**63:
            raise IngestError(
                f"{source.path}: topic {topic}: declared message count {count} is not a count "
                "(expected a whole number from 0 to 2**63 - 1)"
            )


def _ingest_one(
    source: LogSource, rel: str, sha: str, final: Path, topic_map: TopicMap, study: str | None
) -> FileOutcome:
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    record_temporary(tmp)  # the output's: a killed run's leftover is removed, never kept
    writer = PartWriter(tmp)
    try:
        try:
            result = ingest_log(source, topic_map, writer, rel, study)
            _check_declared(source, result)
            status, error = _reconcile(result)
            rows = _report_rows(rel, source.format, sha, result, error, status)
            report = table_from_rows(rows, INGEST_REPORT)
        except IngestError as exc:
            writer.abort()
            return FileOutcome(rel, source.format, "failed", str(exc))
        except Exception as exc:  # any reader bug is this file's failure, not the run's
            writer.abort()
            message = f"{source.path}: cannot be read ({type(exc).__name__}: {exc})"
            return FileOutcome(rel, source.format, "failed", message)
        writer.close(report)
        kept = remove_owned([final])  # an old part: only the files preshape wrote there
        if kept:
            names = ", ".join(str(k) for k in kept[:3])
            message = (
                f"{final}: the part folder holds files preshape did not write ({names}); "
                "refusing to replace it. Move them out and ingest again"
            )
            return FileOutcome(rel, source.format, "failed", message)
        record_output(final, tmp)  # before the rename: the part's files are the output's
        os.replace(tmp, final)
        return FileOutcome(rel, source.format, status, error, writer.n_trials, writer.n_frames)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _conform_frames(table: pa.Table, schema: pa.Schema) -> pa.Table:
    """Add null observation columns a part lacks (it had fewer configurations)."""
    names = set(table.column_names)  # once: column_names builds a new list at each call
    arrays = [
        table.column(f.name) if f.name in names else pa.nulls(len(table), f.type) for f in schema
    ]
    return pa.Table.from_arrays(arrays, schema=schema)


def _without(table: pa.Table, dropped: set[str]) -> pa.Table:
    if not dropped or not len(table):
        return table
    keep = pc.invert(pc.is_in(table.column("trial_id"), value_set=string_column(sorted(dropped))))
    return table.filter(keep)


def _trial_order(trials: list[pa.Table]) -> list[tuple[int, str]]:
    """(part, trial_id) in table order: by study, then subject, then log and log order, so the
    row groups of one subject are contiguous (``model`` and ``analysis`` read per subject)."""
    keyed = []
    for part, table in enumerate(trials):
        for pos, row in enumerate(table.select(["trial_id", "study", "subject"]).to_pylist()):
            keyed.append(
                ((row["study"] or "", row["subject"] or "", part, pos), part, row["trial_id"])
            )
    keyed.sort(key=lambda k: k[0])
    return [(part, trial_id) for _, part, trial_id in keyed]


def _in_order(tables: list[pa.Table], order: list[tuple[int, str]]) -> list[pa.Table]:
    """Rows of per-part tables regrouped by trial in ``order`` (row order kept within a trial)."""
    rows_of: dict[int, dict[str, list[int]]] = {}
    out = []
    for part, trial_id in order:
        if part not in rows_of:
            index: dict[str, list[int]] = {}
            for row, key in enumerate(tables[part].column("trial_id").to_pylist()):
                index.setdefault(key, []).append(row)
            rows_of[part] = index
        rows = np.asarray(rows_of[part].get(trial_id, []), dtype=np.int64)
        out.append(tables[part].take(int64_column(rows)))
    return out


def _frames_writer(path: Path | str, schema: pa.Schema) -> pq.ParquetWriter:
    # dictionary encoding only where values repeat: on float columns it costs 20x the write
    return pq.ParquetWriter(path, schema, compression="zstd", use_dictionary=["trial_id"])


def _write_trial_frames(
    writer: pq.ParquetWriter, frames: PartFrames, part: int, trial_id: str, schema: pa.Schema
) -> int:
    """One trial's frames as row groups (one per record batch); returns the rows written."""
    n = 0
    for batch in frames.batches(part, trial_id):
        group = _conform_frames(pa.Table.from_batches([batch]), schema)
        n += len(group)
        writer.write_table(group)
    return n


class _StreamedFrames:
    """``frames.parquet`` written while the logs are still being read, part by part as each is
    taken in order: the table itself when the assembly's order (study, subject, log; see
    :func:`_trial_order`) turns out to be this order and no later part has more
    configurations — the usual case, logs named by subject — so the frames are not read and
    written a second time after the last log. Otherwise the file is dropped and the
    assembly writes the table as always. Either way the bytes are the same (one writer, the
    same row groups in the same order)."""

    #: the file's name starts so, in the table folder, until it is taken or dropped
    PREFIX = ".frames."

    def __init__(self, out: Path) -> None:
        self._out = out
        self.path: Path | None = None
        self._writer: pq.ParquetWriter | None = None
        self.schema: pa.Schema | None = None
        self.n_configurations = 0
        self.order: list[tuple[int, str]] = []
        self.n_frames = 0
        self.valid = True

    def add(self, part: int, folder: Path, dropped: set[str]) -> None:
        """Write the frames of the ``part``-th part (its trials in table order)."""
        if not self.valid:
            return
        frames = PartFrames([folder])
        if frames.n_configurations > self.n_configurations:
            if self._writer is not None:  # written with fewer observation columns
                self.discard()
                return
            self.n_configurations = frames.n_configurations
        ids = _without(read_part_table(folder, "trials"), dropped).column("trial_id").to_pylist()
        for trial_id in ids:
            self.order.append((part, trial_id))
            if self._writer is None and frames.n_configurations:
                fd, name = tempfile.mkstemp(prefix=self.PREFIX, suffix=".tmp", dir=self._out)
                os.close(fd)
                self.path = Path(name)
                record_temporary(self.path)  # a killed run's leftover: removed by the next
                self.schema = frames_schema(self.n_configurations)
                self._writer = _frames_writer(self.path, self.schema)
            if self._writer is not None:
                assert self.schema is not None
                self.n_frames += _write_trial_frames(self._writer, frames, 0, trial_id, self.schema)
        frames.close()

    def take(self, order: list[tuple[int, str]], to: Path) -> int | None:
        """Move the written table to ``to`` if it is the assembly's (returns its frame count);
        else drop it and return None. Every part was added, so while the file is valid its
        schema has the most configurations of any part: the assembly's."""
        if not self.valid or self.order != order or self._writer is None or self.path is None:
            self.discard()
            return None
        assert self.schema is not None
        if not self.n_frames:
            self._writer.write_table(self.schema.empty_table())
        self._writer.close()
        self._writer = None
        record_output(to, self.path)  # ``to`` is a temporary file: journal what it becomes
        os.replace(self.path, to)
        self.path = None
        return self.n_frames

    def discard(self) -> None:
        """Stop and remove the file (the assembly then writes the table)."""
        self.valid = False
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self.path is not None:
            self.path.unlink(missing_ok=True)
            self.path = None


def _assemble(
    out: Path,
    parts: list[Path],
    report_rows: list[pa.Table],
    drops: dict[Path, set[str]],
    streamed: _StreamedFrames,
) -> tuple[int, int]:
    trials = [_without(read_part_table(p, "trials"), drops.get(p, set())) for p in parts]
    order = _trial_order(trials)
    with contextlib.ExitStack() as stack:

        def stage(name: str) -> Path:
            tmp = stack.enter_context(atomic_path(out / name, suffix=".parquet"))
            tmp.chmod(_FILE_MODE)  # mkstemp makes 0600; tables follow the umask like any file
            return tmp

        trials_tmp = stage("trials.parquet")  # staged first, so renamed last
        frames_tmp = stage("frames.parquet")
        taken = streamed.take(order, frames_tmp)
        if taken is not None:
            frames_tmp.chmod(_FILE_MODE)
            n_frames = taken
        else:
            frames = PartFrames(parts)
            schema = frames_schema(frames.n_configurations)
            n_frames = 0
            with _frames_writer(frames_tmp, schema) as writer:
                for part, trial_id in order:
                    n_frames += _write_trial_frames(writer, frames, part, trial_id, schema)
                if not n_frames:
                    writer.write_table(schema.empty_table())
        for name, schema_small in (("events", EVENTS), ("configurations", CONFIGURATIONS)):
            tables = [read_part_table(p, name) for p in parts]
            _write_small(stage(f"{name}.parquet"), _in_order(tables, order), schema_small)
        _write_small(stage("ingest_report.parquet"), report_rows, INGEST_REPORT)
        _write_small(trials_tmp, _in_order(trials, order), TRIALS)
    return len(order), n_frames


def _write_small(path: Path, tables: list[pa.Table], schema: pa.Schema) -> None:
    table = pa.concat_tables([t.cast(schema) for t in tables]) if tables else schema.empty_table()
    pq.write_table(table, path, compression="zstd")


def _topic_lines(report: pa.Table) -> list[str]:
    """Per-topic report rows worth printing: counts that disagree, or quality flags."""
    lines = []
    for row in report.to_pylist():
        if row["topic"] is None:
            continue
        off = row["declared"] is not None and row["declared"] != row["read"]
        if off or row["flags"]:
            declared = "?" if row["declared"] is None else row["declared"]
            flags = f" [{row['flags']}]" if row["flags"] else ""
            lines.append(f"{row['topic']}: declared {declared}, read {row['read']}{flags}")
    return lines


def _drop_duplicates(
    part: Path,
    outcome: FileOutcome,
    report: pa.Table,
    seen: dict[str, str],
    drops: dict[Path, set[str]],
) -> pa.Table:
    """Trial ids must be unique: a later log's trial with a known id is left out, and said."""
    table = read_part_table(part, "trials").select(["trial_id", "n_frames"])
    ids = table.column("trial_id").to_pylist()
    frames = table.column("n_frames").to_pylist()
    dup = sorted({i for i in ids if i in seen})
    for i in ids:
        seen.setdefault(i, outcome.file)
    if not dup:
        return report
    drops[part] = set(dup)
    message = "; ".join(f"trial {i} already ingested from {seen[i]}: left out" for i in dup)
    outcome.error = f"{outcome.error}; {message}" if outcome.error else message
    outcome.n_trials -= len(dup)
    outcome.n_frames -= sum(n for i, n in zip(ids, frames, strict=True) if i in drops[part])
    if outcome.status == "ok":
        outcome.status = "partial"
    if outcome.cached_status == "ok":
        outcome.cached_status = "partial"
    rows = report.to_pylist()
    for row in rows:
        if row["topic"] is None:
            row["error"] = outcome.error
            row["status"] = outcome.status
    return table_from_rows(rows, INGEST_REPORT)


def _part_key(source: LogSource, rel: str, topic_map: TopicMap, study: str) -> tuple[str, str]:
    """The log's content hash and the name of its part (hash, topic map, study, version, path)."""
    sha = _content_hash(source)
    labels = labels_digest(source.path, rel)  # a sidecar or trials.csv rows: part of the input
    text = f"{sha}|{topic_map.digest}|{study}|{INGEST_VERSION}|{rel}"
    key = hashlib.sha256((text + (f"|{labels}" if labels else "")).encode()).hexdigest()[:32]
    return sha, key


def _is_cached(cached: dict[str, str] | None, key: str, part: Path) -> bool:
    """Whether the manifest's entry for a log names this part, and the part is complete."""
    return cached is not None and cached.get("key") == key and is_complete_part(part)


#: the arguments of one log's task: source, relative path, content hash, part folder, topic
#: map, study name
IngestJob = tuple[LogSource, str, str, Path, "TopicMap", "str | None"]


def _ingest_job(job: IngestJob) -> FileOutcome:
    """One log's task (in a worker)."""
    return _ingest_one(*job)


def _job_name(job: IngestJob) -> str:
    return str(job[0].path)


def _job_outcome(outcome: Outcome[IngestJob, FileOutcome]) -> FileOutcome:
    """The log's outcome, or its failure when its task did not return one."""
    if outcome.ok and outcome.value is not None:
        return outcome.value
    return FileOutcome(outcome.item[1], outcome.item[0].format, "failed", outcome.failure())


def _read_jobs(jobs: list[IngestJob], run: ExecutorOptions) -> Iterator[FileOutcome]:
    """The outcomes of ``jobs``, in order, every job submitted at once (a job's result is a
    part on disk: only its small outcome comes back)."""
    with open_executor(run, error=IngestError, tasks=len(jobs)) as pool:
        for outcome in stream(pool, _ingest_job, jobs, window=len(jobs), name=_job_name):
            yield _job_outcome(outcome)


class _Ahead:
    """The logs read by workers while the loop takes the parts in order: :meth:`get` waits
    for a log's outcome, so the loop, and the frames written as it goes
    (:class:`_StreamedFrames`), keep pace with the workers."""

    def __init__(
        self, jobs: list[IngestJob], run: ExecutorOptions, on_done: Callable[[int], None]
    ) -> None:
        self._rels = [job[1] for job in jobs]
        self._jobs = set(self._rels)
        self._outcomes = _read_jobs(jobs, run) if jobs else None
        self._done: dict[str, FileOutcome] = {}
        self._on_done = on_done

    def __contains__(self, rel: object) -> bool:
        return rel in self._jobs

    def get(self, rel: str) -> FileOutcome | None:
        """The outcome of ``rel`` once its worker is done; None if no worker reads it."""
        if rel not in self._jobs or self._outcomes is None:
            return None
        while rel not in self._done:  # in the jobs' order, which is the loop's
            i = len(self._done)
            self._done[self._rels[i]] = next(self._outcomes)
            self._on_done(i)
        return self._done[rel]

    def close(self) -> None:
        """Shut the pool or cluster down (logs not started are not read)."""
        if self._outcomes is not None:
            self._outcomes.close()  # type: ignore[attr-defined]


def _read_ahead(
    entries: list[tuple[str, object]],
    keys: dict[str, tuple[str, str]],
    manifest: dict[str, dict[str, str]],
    state: Path,
    topic_map: TopicMap,
    study: str,
    run: ExecutorOptions,
    bar: tqdm,
) -> _Ahead:
    """With a parallel executor, start reading every log whose part is not cached, all at once,
    for the loop that takes the parts in order; sequentially, nothing (each log is then read
    in its turn, so ``strict`` stops at the first one that fails)."""
    jobs: list[IngestJob] = []
    if run.parallel:
        for rel, entry in entries:
            if isinstance(entry, LogSource):
                sha, key = keys[rel]
                part = state / "parts" / key
                if not _is_cached(manifest.get(rel), key, part):
                    jobs.append((entry, rel, sha, part, topic_map, study))
    sizes = [sum(f.stat().st_size for f in job[0].files) for job in jobs]
    return _Ahead(jobs, run, lambda i: bar.update(sizes[i]))


def _load_manifest(path: Path) -> dict[str, dict[str, str]]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data.get("files", {}) if isinstance(data, dict) else {}


def ingest_paths(
    paths: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    topic_map: TopicMap,
    *,
    strict: bool = False,
    study: str | None = None,
    progress: bool = True,
    executor: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
) -> IngestSummary:
    """Ingest every log found under ``paths`` into the tables in ``out``.

    Args:
        paths: files, folders (walked) and glob patterns.
        out: the table folder (created).
        topic_map: how topics map to logical streams.
        strict: stop at the first log that is not fully ingested (raise; no tables written).
        study: study name for logs whose events or sidecar name none (default: the name of
            ``out``, which the Makefile names after the study).
        progress: show a tqdm bar.
        executor: ``sequential``, ``processes`` or ``dask`` (default: ``processes`` when
            ``workers`` > 1, ``dask`` with ``scheduler``); the tables are the same whichever.
        workers: worker processes of ``processes`` or of a new Dask ``LocalCluster``.
        scheduler: address of an existing Dask scheduler (its workers must see ``paths`` and
            ``out`` at the same paths).

    Raises:
        IngestError: with ``strict``, the first failure (nothing is written); bad executor
            options, or no Dask cluster; a limit in the environment that is not a whole
            number (:mod:`ingest.limits`).
        OutputPathError: ``out`` is refused (a file, a user's folder, a link, a lock held
            past the time-out, a linked cache folder).
    """
    check_environment()  # a bad limit is one error for the run, before any log is read
    # one worker reads sequentially, more read in processes, unless an executor is named
    default = PROCESSES if (workers or 1) > 1 else SEQUENTIAL
    run = executor_options(
        executor, workers, scheduler, error=IngestError, default=default, prefix="--"
    )
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputPathError(f"{out_dir}: cannot create the table folder (it is a file)")
    # a folder preshape did not make is refused; two ingests into one folder take turns; a
    # refusal is an OutputPathError (the command's usage error), not a log's failure
    with output_dir(out_dir, _KIND) as locked:
        _refuse_links(locked / _STATE)
        return _ingest_locked(paths, locked, topic_map, strict, study, progress, run)


def _ingest_locked(
    paths: Sequence[str | os.PathLike[str]],
    out_dir: Path,
    topic_map: TopicMap,
    strict: bool,
    study: str | None,
    progress: bool,
    run: ExecutorOptions,
) -> IngestSummary:
    """:func:`ingest_paths` once the table folder is checked, made and locked."""
    # data/tables/<study>: the table folder is named after the study (Makefile convention)
    study = study or out_dir.resolve().name
    skipped: list[Path] = []
    sources, problems = discover(list(paths), skipped)
    _say_skipped(skipped)
    root = _root(paths, sources)
    state = out_dir / _STATE
    manifest_path = state / "manifest.json"
    manifest = _load_manifest(manifest_path)
    summary = IngestSummary(out_dir)
    entries: list[tuple[str, object]] = [
        (Path(os.path.relpath(s.path.resolve(), root)).as_posix(), s) for s in sources
    ]
    entries.extend((_problem_rel(p.path, root), p) for p in problems)
    entries.sort(key=lambda e: e[0])
    parts: list[Path] = []
    reports: list[pa.Table] = []
    seen: dict[str, str] = {}
    drops: dict[Path, set[str]] = {}
    new_manifest: dict[str, dict[str, str]] = {}
    total = sum(
        sum(f.stat().st_size for f in e.files) for _, e in entries if isinstance(e, LogSource)
    )
    keys = {
        rel: _part_key(e, rel, topic_map, study) for rel, e in entries if isinstance(e, LogSource)
    }
    bar = tqdm(total=total, unit="B", unit_scale=True, desc="ingest", disable=not progress)
    # a killed run's frames file (journaled by record_temporary) was removed by output_dir
    streamed = _StreamedFrames(out_dir)
    ahead = _read_ahead(entries, keys, manifest, state, topic_map, study, run, bar)
    try:
        for rel, entry in entries:
            if isinstance(entry, Problem):
                outcome = FileOutcome(rel, "", "failed", entry.message)
                reports.append(
                    table_from_rows(
                        _report_rows(rel, "", "", None, entry.message, "failed"), INGEST_REPORT
                    )
                )
            else:
                assert isinstance(entry, LogSource)
                size = sum(f.stat().st_size for f in entry.files)
                sha, key = keys[rel]
                part = state / "parts" / key
                cached = manifest.get(rel)
                if cached and _is_cached(cached, key, part):
                    report = read_part_table(part, "report")
                    frames = read_part_table(part, "trials").select(["n_frames"])
                    outcome = FileOutcome(
                        rel,
                        entry.format,
                        "skipped",
                        cached.get("error") or None,
                        len(frames),
                        int(pc.sum(frames.column(0)).as_py() or 0),
                        cached_status=cached.get("status"),
                    )
                    status_col = repeated_string("skipped", len(report))
                    report = report.set_column(
                        report.schema.get_field_index("status"), "status", status_col
                    )
                else:
                    outcome = ahead.get(rel) or _ingest_one(entry, rel, sha, part, topic_map, study)
                    report = (
                        read_part_table(part, "report")
                        if outcome.status != "failed"
                        else table_from_rows(
                            _report_rows(rel, entry.format, sha, None, outcome.error, "failed"),
                            INGEST_REPORT,
                        )
                    )
                # the manifest keeps the log's own result; clashes with other logs are per run
                own_status, own_error = outcome.cached_status or outcome.status, outcome.error
                if outcome.status != "failed":
                    report = _drop_duplicates(part, outcome, report, seen, drops)
                reports.append(report)
                outcome.topic_lines = _topic_lines(report)
                if outcome.status != "failed":
                    parts.append(part)
                    streamed.add(len(parts) - 1, part, drops.get(part, set()))
                    new_manifest[rel] = {
                        "key": key,
                        "sha256": sha,
                        "status": own_status,
                        "error": own_error or "",
                    }
                if rel not in ahead:  # the logs read ahead moved the bar as they finished
                    bar.update(size)
            summary.files.append(outcome)
            if strict and not outcome.ingested:
                raise IngestError(f"--strict: {outcome.file}: {outcome.status}: {outcome.error}")
        summary.n_trials, summary.n_frames = _assemble(out_dir, parts, reports, drops, streamed)
    finally:
        ahead.close()
        bar.close()
        streamed.discard()  # when not taken: a failure, or not the assembly's order
    atomic_write_json(manifest_path, {"version": INGEST_VERSION, "files": new_manifest})
    _prune_parts(state / "parts", {Path(p).name for p in parts})
    return summary


def _problem_rel(path: Path, root: Path) -> str:
    """A problem's name in the report: its path relative to ``root``; a link (a linked
    folder not followed) by where it is, not where it leads."""
    where = path.parent.resolve() / path.name if path.is_symlink() else path.resolve()
    return Path(os.path.relpath(where, root)).as_posix()


def _say_skipped(skipped: list[Path]) -> None:
    """Say once, on stderr, which preshape output folders (tables, replay runs, reports) the
    walk skipped: they are not recordings, and are not read as logs."""
    if not skipped:
        return
    shown = ", ".join(str(p) for p in skipped[:3]) + (" ..." if len(skipped) > 3 else "")
    n = len(skipped)
    print(
        for_terminal(
            f"ingest: skipped {n} preshape output folder{'s' if n > 1 else ''} ({shown}): "
            "preshape's own outputs, not recordings"
        ),
        file=sys.stderr,
    )


def _refuse_links(state: Path) -> None:
    """The cache folder ``.ingest``, its ``parts`` and every part must be real folders and
    files: a symbolic link there (not one preshape made) would have the parts written, read
    and pruned at its target, so it is refused, never followed.

    Raises:
        OutputPathError: naming the link.
    """
    candidates = [state, state / "manifest.json", state / "parts"]
    if (state / "parts").is_dir() and not (state / "parts").is_symlink():
        with os.scandir(state / "parts") as entries:
            candidates.extend(Path(e.path) for e in entries if e.is_symlink())
    for path in candidates:
        if path.is_symlink():
            raise OutputPathError(
                f"{path} is a symbolic link preshape did not make; refusing to follow it (the "
                "ingest cache would be written and pruned at its target). Remove the link"
            )


def _prune_parts(folder: Path, keep: set[str]) -> None:
    """Remove parts no log of this run uses (and leftovers of killed runs): of each, only the
    files the table folder's manifest lists or this run's journal records
    (:func:`preshape.io.remove_owned`); a user's file or folder there, and a link, stay."""
    if folder.is_symlink() or not folder.is_dir():
        return
    with os.scandir(folder) as entries:
        children = [Path(e.path) for e in entries if e.name not in keep]
    remove_owned(children)
