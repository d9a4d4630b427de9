"""Trial windows of a folder of logs from one CSV, ``trials.csv`` (labels without preshape_msgs).

A lab whose logs carry no ``/trial/event`` messages can cut trials out of them with one file
beside the logs, at the root of the folder given to ``preshape ingest``:

    log,trial_id,subject,phase,mode,target,t_start_s,t_end_s,change_to,change_time_s
    session1.bag,S01-compare-001,S01,compare,assisted,knob,2.5,14.0,,
    session1.bag,S01-compare-002,S01,compare,unassisted,plate,20.0,31.5,knob,4.25

Each row is one trial: ``log`` is the log's path relative to the CSV's folder (as ingest names
it in the ``source`` column), ``t_start_s`` / ``t_end_s`` are seconds since the log's first
message (what ``rosbag info`` or Foxglove show as the recording's start), ``change_time_s``
the time of the mid-trial change of target to ``change_to``, in seconds since the trial's start
(the trials table's ``change_time_s``). The rows become the trial events the log lacks (start,
intention change, complete), so a labelled log gives the trials a log with those events gives
(:mod:`ingest.logfile`). Required columns: :data:`REQUIRED`; the others may be absent or empty.

A bad row is refused, naming the file, the row (its line) and the field; so is a file whose
windows of one log overlap, repeat a trial id, or leave the folder.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import io
import itertools
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path, PurePosixPath

from preshape.ingest.errors import IngestError
from preshape.small_files import SmallFileError, read_small_text

__all__ = [
    "COLUMNS",
    "LABELS_FILE",
    "REQUIRED",
    "TrialWindow",
    "labels_digest",
    "read_windows",
    "sidecar_path",
    "windows_for",
]

#: the CSV's name, at the root of the folder ingest reads
LABELS_FILE = "trials.csv"
#: every column the CSV may have, in the documented order
COLUMNS = (
    "log",
    "trial_id",
    "subject",
    "trial_index",
    "phase",
    "mode",
    "target",
    "t_start_s",
    "t_end_s",
    "change_to",
    "change_time_s",
)
#: columns every row must fill
REQUIRED = ("log", "trial_id", "t_start_s", "t_end_s")
#: the largest labels file read (a few hundred thousand rows)
MAX_BYTES = 16 << 20


@dataclass(frozen=True)
class TrialWindow:
    """One row of ``trials.csv``: a trial cut out of a log (times in ns since its first
    message; ``change_ns`` since the trial's start)."""

    log: str
    trial_id: str
    subject: str | None
    trial_index: int | None
    phase: str | None
    mode: str | None
    target: str | None
    start_ns: int
    end_ns: int
    change_to: str | None
    change_ns: int | None
    line: int


def _seconds_ns(text: str, where: str, field: str) -> int:
    """A time in seconds (decimal text) as exact nanoseconds, at least 0."""
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise IngestError(f"{where}: {field} {text!r} is not a number of seconds") from None
    if not value.is_finite() or value < 0 or value > Decimal("9e9"):
        raise IngestError(f"{where}: {field} {text!r}: expected seconds in [0, 9e9]")
    return int((value * 1_000_000_000).to_integral_value())


def _log_path(text: str, where: str) -> str:
    """The ``log`` field as a relative POSIX path inside the folder (never outside it)."""
    p = PurePosixPath(text.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or not p.parts:
        raise IngestError(f"{where}: log {text!r}: expected a path relative to the CSV's folder")
    return p.as_posix()


def _row(row: dict[str, str], line: int, path: Path) -> TrialWindow:
    """One row checked field by field."""
    where = f"{path}, row {line}"
    value = {k: (row.get(k) or "").strip() for k in COLUMNS}
    for name in REQUIRED:
        if not value[name]:
            raise IngestError(f"{where}: field {name} is empty (required)")
    start = _seconds_ns(value["t_start_s"], where, "t_start_s")
    end = _seconds_ns(value["t_end_s"], where, "t_end_s")
    if end <= start:
        raise IngestError(
            f"{where}: t_end_s {value['t_end_s']} is not after t_start_s {value['t_start_s']}"
        )
    index: int | None = None
    if value["trial_index"]:
        try:
            index = int(value["trial_index"])
        except ValueError:
            raise IngestError(
                f"{where}: trial_index {value['trial_index']!r} is not an integer"
            ) from None
    change_ns: int | None = None
    if bool(value["change_to"]) != bool(value["change_time_s"]):
        missing = "change_time_s" if value["change_to"] else "change_to"
        raise IngestError(f"{where}: field {missing} is empty (change_to and change_time_s go "
                          "together)")  # fmt: skip
    if value["change_time_s"]:
        change_ns = _seconds_ns(value["change_time_s"], where, "change_time_s")
        if change_ns > end - start:
            raise IngestError(
                f"{where}: change_time_s {value['change_time_s']} is past the trial's end "
                f"({(end - start) / 1e9:g} s after its start)"
            )
    return TrialWindow(
        log=_log_path(value["log"], where),
        trial_id=value["trial_id"],
        subject=value["subject"] or None,
        trial_index=index,
        phase=value["phase"] or None,
        mode=value["mode"] or None,
        target=value["target"] or None,
        start_ns=start,
        end_ns=end,
        change_to=value["change_to"] or None,
        change_ns=change_ns,
        line=line,
    )


def read_windows(path: Path) -> dict[str, list[TrialWindow]]:
    """The trial windows of a ``trials.csv``, per log (in time order).

    Raises:
        IngestError: the file is unreadable or not UTF-8 CSV, lacks a required column, has a
            column it does not know, or a bad row (named by its line and field); two rows give
            one trial id, or two windows of one log overlap.
    """
    try:
        text = read_small_text(path, "trial windows CSV", limit=MAX_BYTES)
    except SmallFileError as exc:
        raise IngestError(str(exc)) from None
    reader = csv.DictReader(io.StringIO(text, newline=""))
    header = [h.strip() for h in (reader.fieldnames or [])]
    if missing := [c for c in REQUIRED if c not in header]:
        raise IngestError(f"{path}: column(s) {missing} missing; columns: {list(COLUMNS)}")
    if unknown := [c for c in header if c not in COLUMNS]:
        raise IngestError(f"{path}: unknown column(s) {unknown}; columns: {list(COLUMNS)}")
    reader.fieldnames = header
    out: dict[str, list[TrialWindow]] = {}
    seen: dict[str, int] = {}
    try:
        for row in reader:
            line = reader.line_num
            if None in row:  # more fields than the header names
                raise IngestError(f"{path}, row {line}: more fields than the header's "
                                  f"{len(header)}")  # fmt: skip
            if not any((v or "").strip() for v in row.values()):
                continue  # a blank line
            window = _row(row, line, path)
            if window.trial_id in seen:
                raise IngestError(
                    f"{path}, row {line}: trial_id {window.trial_id!r} repeats row "
                    f"{seen[window.trial_id]}"
                )
            seen[window.trial_id] = line
            out.setdefault(window.log, []).append(window)
    except csv.Error as exc:
        raise IngestError(f"{path}, row {reader.line_num}: not CSV ({exc})") from None
    for windows in out.values():
        windows.sort(key=lambda w: w.start_ns)
        for a, b in itertools.pairwise(windows):
            if b.start_ns < a.end_ns:
                raise IngestError(
                    f"{path}, row {b.line}: the window of {b.trial_id!r} starts before the one "
                    f"of {a.trial_id!r} (row {a.line}) ends, in log {a.log}"
                )
    return out


def windows_for(log_path: Path, rel_source: str) -> list[TrialWindow] | None:
    """The windows ``trials.csv`` gives the log at ``log_path`` (``rel_source`` relative to the
    folder ingest reads, whose root holds the CSV), or ``None`` when there is no CSV or it
    names no window of this log.

    Raises:
        IngestError: the CSV is bad (:func:`read_windows`).
    """
    depth = len(PurePosixPath(rel_source).parts)
    if depth == 0:
        return None
    root = Path(log_path)
    for _ in range(depth):
        root = root.parent
    csv_path = root / LABELS_FILE
    try:
        st = csv_path.stat()
    except OSError:
        return None
    # read once per folder, not once per log (a change of the file is a new key)
    return _cached(str(csv_path), st.st_mtime_ns, st.st_size).get(
        PurePosixPath(rel_source).as_posix()
    )


def sidecar_path(path: Path) -> Path:
    """The sidecar of a log: ``<log>.toml`` beside it (``run.bag`` -> ``run.bag.toml``)."""
    return path.with_name(path.name + ".toml")


def labels_digest(log_path: Path, rel_source: str) -> str:
    """A digest of what labels a log besides its own events: its sidecar's text and the rows
    ``trials.csv`` gives it (``""`` when neither: the log's cached part key is unchanged). A
    changed label is a changed input, so ingest reads the log again instead of reusing the
    part made with the old labels."""
    pieces: list[str] = []
    sidecar = sidecar_path(log_path)
    if sidecar.is_file():
        try:
            pieces.append("sidecar:" + read_small_text(sidecar, "sidecar metadata"))
        except SmallFileError as exc:
            pieces.append(f"sidecar error: {exc}")
    try:
        windows = windows_for(log_path, rel_source)
    except IngestError as exc:  # the log fails with it; its text keys the failure
        windows, pieces = None, [*pieces, f"csv error: {exc}"]
    if windows is not None:
        pieces.append("csv:" + repr(windows))  # the rows' lines too: the events name them
    if not pieces:
        return ""
    return hashlib.sha256("\0".join(pieces).encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=8)
def _cached(path: str, mtime_ns: int, size: int) -> dict[str, list[TrialWindow]]:
    """:func:`read_windows` of one version of a file (its time and size are the key)."""
    del mtime_ns, size
    return read_windows(Path(path))
