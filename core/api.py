"""The Python API: a study's tables, a replay run and the statistics as pandas DataFrames, and
one trial replayed with changed settings.

    >>> import preshape
    >>> tables = preshape.read_tables("data/tables/smoke")        # trials, frames, events, ...
    >>> run = preshape.read_run("data/replay/smoke/main")          # the replayed trials, frames
    >>> stats = preshape.read_stats("reports/smoke")               # stats.json and its table
    >>> one = preshape.replay_trial("data/tables/smoke", "data/models/smoke/hmm.json",
    ...                             "S01-compare-000", s_up=2.0)   # a counterfactual replay
    >>> one.frames, one.summary

Each reader refuses a folder that is not a complete preshape output of its kind (a killed or
unfinished run, files changed after it was written) with the output layer's check
(:func:`preshape.io.require_complete`), as the commands do. :func:`replay_trial` is
``preshape replay TRIAL_ID`` without its files: the same checks of the overrides, the same
model, master-estimate and engine code; with no override its frames are those a fidelity
``preshape replay --all`` writes for that trial. docs/api.md describes the API with an
example; docs/examples/api.ipynb runs it on a small study.

This module is the composition root of the API, above every stage (the ``stages`` contract of
pyproject.toml); ``import preshape`` does not import it until one of its names is used.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from preshape.io import OutputPathError, require_complete

if TYPE_CHECKING:
    import pandas as pd
    import pyarrow as pa

    from preshape.replay.types import TrialResult

__all__ = [
    "ReplayedTrial",
    "Run",
    "Statistics",
    "Tables",
    "read_run",
    "read_stats",
    "read_tables",
    "replay_trial",
]

#: the tables of an ingest, as ``preshape ingest`` writes them (DESIGN §5)
_TABLE_FILES = ("trials", "frames", "events", "configurations", "ingest_report")
#: the tables whose rows are those of some trials (``trial_ids`` selects them)
_PER_TRIAL = frozenset({"trials", "frames", "events", "configurations"})
#: the settings :func:`replay_trial` accepts: ``preshape replay``'s overrides and options
_REPLAY_SETTINGS = (
    "s_up",
    "s_down",
    "window",
    "rule",
    "decoder",
    "threshold",
    "scaling_mode",
    "wmra_table",
    "transmat_diag",
    "master_estimator",
    "assist_toggle",
    "scene",
)


@dataclass(frozen=True)
class Tables:
    """The tables of one ingest (``data/tables/<study>``), one row per observation.

    Attributes:
        root: the tables folder.
        trials: one row per trial (``trials.parquet``).
        frames: one row per control frame (``frames.parquet``); None when not read.
        events: the trial events (``events.parquet``).
        configurations: one row per trial and grasp configuration (``configurations.parquet``).
        ingest_report: one row per log file and topic (``ingest_report.parquet``).
    """

    root: Path
    trials: pd.DataFrame
    frames: pd.DataFrame | None
    events: pd.DataFrame
    configurations: pd.DataFrame
    ingest_report: pd.DataFrame


@dataclass(frozen=True)
class Run:
    """One replay run (``data/replay/<study>/<run>``).

    Attributes:
        root: the run folder.
        trials: one row per replayed trial: mode, status, error, divergence (``trials.parquet``).
        frames: the replayed frames of the trials that ran (``frames.parquet``); None when
            not read.
        meta: ``run.json``: the effective configuration, overrides, model hash, counts.
    """

    root: Path
    trials: pd.DataFrame
    frames: pd.DataFrame | None
    meta: dict[str, Any]


@dataclass(frozen=True)
class Statistics:
    """The statistics of one analysis (``reports/<study>``).

    Attributes:
        root: the report folder.
        stats: ``stats.json`` as a dict: every estimand, test, definition and provenance.
        table: the tidy table of the estimates, one row per (section, task, estimator):
            ``stats.csv`` when the analysis wrote it, else the same rows built from
            ``stats.json``.
        source: the file ``table`` came from (``stats.csv`` or ``stats.json``).
    """

    root: Path
    stats: dict[str, Any]
    table: pd.DataFrame
    source: str


@dataclass(frozen=True)
class ReplayedTrial:
    """One trial replayed by :func:`replay_trial`.

    Attributes:
        trial_id: the trial.
        replay_mode: ``fidelity`` (no setting changed) or ``counterfactual`` (open loop: the
            logged stylus, the changed assistance).
        frames: the replayed frames, the columns and values a replay run writes for it.
        summary: status, error, frames, duration, the logged completion, the divergence from
            the log, the detection of each true target, the settings and the configuration.
        result: the engine's result (frames as numpy arrays).
    """

    trial_id: str
    replay_mode: str
    frames: pd.DataFrame
    summary: dict[str, Any]
    result: TrialResult


# ---- reading -------------------------------------------------------------------------------


def _read_parquet(path: Path, trial_ids: Sequence[str] | None) -> pa.Table:
    """``path`` (only the rows of ``trial_ids`` when given), as pyarrow reads it.

    Raises:
        OutputPathError: the file cannot be read as Parquet (names it).
    """
    import pyarrow as pa

    from preshape.parquet import read_trial_rows

    try:
        return read_trial_rows(path, trial_ids)
    except (OSError, pa.ArrowException) as exc:
        raise OutputPathError(f"{path}: not a readable Parquet table ({exc})") from None


def _check_ids(root: Path, trials: pa.Table, trial_ids: Sequence[str] | None) -> None:
    """Refuse ids the trials table does not hold, naming the nearest ones.

    Raises:
        OutputPathError: an unknown trial id.
    """
    if trial_ids is None:
        return
    from preshape.replay.tables_io import unknown_trial

    known = [str(t) for t in trials.column("trial_id").to_pylist()]
    have = set(known)
    for tid in trial_ids:
        if tid not in have:
            raise OutputPathError(unknown_trial(tid, known, root))


def read_tables(
    folder: str | os.PathLike[str],
    *,
    trial_ids: Sequence[str] | None = None,
    frames: bool = True,
) -> Tables:
    """The tables of an ingest as pandas DataFrames.

    Args:
        folder: the tables folder ``preshape ingest`` wrote (``data/tables/<study>``).
        trial_ids: only these trials' rows of trials, frames, events and configurations
            (all when None); the ingest report is always whole.
        frames: read ``frames.parquet`` (one row per 450 Hz frame: the large one).

    Returns:
        The tables, each the DataFrame ``pyarrow.parquet.read_table(...).to_pandas()`` gives.

    Raises:
        OutputPathError: not a complete ingest (missing, killed, changed after it was
            written), an unreadable table, or an unknown trial id.
    """
    root = Path(folder)
    require_complete(root, "ingest-tables")
    wanted = None if trial_ids is None else [str(t) for t in trial_ids]
    trials = _read_parquet(root / "trials.parquet", None)
    _check_ids(root, trials, wanted)
    out: dict[str, Any] = {}
    for name in _TABLE_FILES:
        if name == "frames" and not frames:
            out[name] = None
            continue
        ids = wanted if name in _PER_TRIAL else None
        table = trials if name == "trials" and ids is None else None
        if table is None:
            table = _read_parquet(root / f"{name}.parquet", ids)
        out[name] = table.to_pandas()
    return Tables(root=root, **out)


def read_run(
    folder: str | os.PathLike[str],
    *,
    trial_ids: Sequence[str] | None = None,
    frames: bool = True,
) -> Run:
    """A replay run as pandas DataFrames and its ``run.json``.

    Args:
        folder: the run folder ``preshape replay`` wrote (``data/replay/<study>/<run>``).
        trial_ids: only these trials' rows (all when None).
        frames: read ``frames.parquet``.

    Raises:
        OutputPathError: not a complete replay run, an unreadable table or an unknown id.
        ReplayError: ``run.json`` is not JSON.
    """
    from preshape.replay.runs import read_run_meta

    root = Path(folder)
    require_complete(root, "replay-run")
    wanted = None if trial_ids is None else [str(t) for t in trial_ids]
    trials = _read_parquet(root / "trials.parquet", None)
    _check_ids(root, trials, wanted)
    if wanted is not None:
        trials = _read_parquet(root / "trials.parquet", wanted)
    frame_df = _read_parquet(root / "frames.parquet", wanted).to_pandas() if frames else None
    return Run(root=root, trials=trials.to_pandas(), frames=frame_df, meta=read_run_meta(root))


def read_stats(folder: str | os.PathLike[str]) -> Statistics:
    """The statistics of an analysis: ``stats.json``, and its estimates as one tidy table.

    Args:
        folder: the report folder ``preshape analyze`` wrote (``reports/<study>``).

    Raises:
        OutputPathError: not a complete analysis report, or ``stats.json`` is not a JSON
            object.
    """
    from preshape.jsonio import loads_strict

    root = Path(folder)
    manifest = require_complete(root, "analysis-report", ["stats.json"])
    path = root / "stats.json"
    try:
        stats = loads_strict(path.read_text(encoding="utf-8"))  # a repeated key is refused
    except (OSError, ValueError) as exc:
        raise OutputPathError(f"{path}: not readable JSON ({exc})") from None
    if not isinstance(stats, dict):
        raise OutputPathError(f"{path}: expected a JSON object, got {type(stats).__name__}")
    if "stats.csv" in manifest.files:
        from preshape.analysis.csv_tables import read_csv

        require_complete(root, "analysis-report", ["stats.csv"])
        return Statistics(root, stats, read_csv(root / "stats.csv"), "stats.csv")
    return Statistics(root, stats, _stats_table(path, stats), "stats.json")


def _stats_table(path: Path, stats: dict[str, Any]) -> pd.DataFrame:
    """The rows ``stats.csv`` holds, built from ``stats.json`` by the analysis's own
    :func:`~preshape.analysis.analyze.tidy_stats` (for a report written before
    ``stats.csv``).

    Raises:
        OutputPathError: ``stats.json`` lacks what the table is made from.
    """
    from preshape.analysis.analyze import tidy_stats

    try:
        return tidy_stats(stats)
    except (KeyError, TypeError, AttributeError, ValueError) as exc:
        raise OutputPathError(
            f"{path}: not the statistics of this version of preshape ({exc!r} missing or of "
            "another type); run `preshape analyze` again"
        ) from None


# ---- one trial replayed ----------------------------------------------------------------------


class _Refusing(argparse.ArgumentParser):
    """``preshape replay``'s parser that raises instead of exiting."""

    def error(self, message: str) -> NoReturn:
        from preshape.replay.errors import ReplayError

        raise ReplayError(message)


def _replay_args(
    tables: Path, model: Path, trial_id: str, settings: dict[str, Any]
) -> argparse.Namespace:
    """The arguments ``preshape replay TRIAL_ID`` would get for ``settings``, parsed by the
    command's own parser (its types, choices and defaults).

    Raises:
        ReplayError: an unknown setting, or a value the command line refuses.
    """
    from preshape.replay import cli as replay_cli
    from preshape.replay.errors import ReplayError

    unknown = sorted(set(settings) - set(_REPLAY_SETTINGS))
    if unknown:
        raise ReplayError(f"unknown setting(s) {unknown}; expected some of {_REPLAY_SETTINGS}")
    parser = _Refusing(prog="preshape.replay_trial", exit_on_error=False, add_help=False)
    replay_cli.add_arguments(parser)
    argv = ["--tables", str(tables), "--model", str(model), "--out", os.devnull]
    for name, value in settings.items():
        if value is not None:  # repr: a float's text parses back to the same float
            argv += [
                f"--{name.replace('_', '-')}",
                repr(value) if isinstance(value, float) else str(value),
            ]
    try:
        args = parser.parse_args([*argv, "--", trial_id])
    except argparse.ArgumentError as exc:
        raise ReplayError(str(exc)) from None
    return args


def replay_trial(
    tables: str | os.PathLike[str],
    model: str | os.PathLike[str],
    trial_id: str,
    **settings: Any,
) -> ReplayedTrial:
    """Replay one trial of ingested tables against the WMRA, in memory, with changed settings.

    ``preshape replay TRIAL_ID`` without its files: the same checks, the same model, master
    estimate and engine. Without settings the replay is the fidelity replay (its frames are
    those ``preshape replay --all`` writes for the trial); any override makes it
    counterfactual: open loop, the logged stylus against the changed assistance.

    Args:
        tables: the tables folder of an ingest.
        model: the HMM (``hmm.json``) ``preshape train`` wrote.
        trial_id: the trial (``preshape trials --tables DIR`` lists them).
        **settings: ``preshape replay``'s options in Python spelling: ``s_up``, ``s_down``
            (eq. 12), ``window``, ``rule``, ``decoder``, ``threshold``, ``scaling_mode``,
            ``wmra_table``, ``transmat_diag`` (eq. 6), ``master_estimator``,
            ``assist_toggle`` (``"on"``, ``"off"`` or ``"T0-T1,..."`` seconds) and ``scene``
            (for trials without configurations).

    Returns:
        The replayed trial: its frames as a DataFrame and its summary.

    Raises:
        OutputPathError: the tables are not a complete ingest.
        ReplayError: an unknown trial (with the nearest ids), a bad model, an unknown
            setting or a value out of its range (the message names it), a model whose states
            are not the trial's configurations.
    """
    from preshape.replay import cli as replay_cli
    from preshape.replay.executors import EngineFactory
    from preshape.replay.master_estimate import estimate_trials
    from preshape.replay.tables_io import load_trials
    from preshape.replay.types import EngineConfig

    args = _replay_args(Path(tables), Path(model), str(trial_id), settings)
    overrides = replay_cli._overrides(args)  # checked before anything is loaded
    hmm = replay_cli._load_model(args.model, args.transmat_diag)
    changed = bool(overrides) or args.transmat_diag is not None
    mode = "counterfactual" if changed else "fidelity"
    require_complete(args.tables, "ingest-tables")  # never a killed or unfinished ingest's
    scene = replay_cli._scene_configurations(args.scene)
    loaded = load_trials(args.tables, [args.trial_id], configurations=scene)
    control_rate = overrides.get("rate_hz", EngineConfig().rate_hz)
    trials, estimation, changed_logged = estimate_trials(
        loaded, control_rate, args.master_estimator
    )
    mode = replay_cli._mode_after_estimation(args, mode, changed_logged)
    (tt,) = trials
    if args.assist_toggle is not None:
        from preshape.replay.cli_whatif import with_assist_toggle

        tt = with_assist_toggle(tt, args.assist_toggle)
        mode = "counterfactual"
    where = f"{args.model} vs trial {tt.trial.trial_id!r}"
    replay_cli._check_names(hmm, tt.configurations, where)
    config = dataclasses.replace(EngineConfig(), **overrides, rate_hz=tt.rate_hz)
    engine = EngineFactory.from_parts(hmm, tt.configurations, config)()
    (res,) = engine.run_open_loop([tt.trial], mode)
    frames = _frames_frame(res if res.status == "ok" else None, tt.configurations.n)
    summary = _summary(res, tt, config.to_dict(), {**overrides, **_extra(args)}, estimation)
    return ReplayedTrial(res.trial_id, res.replay_mode, frames, summary, res)


def _extra(args: argparse.Namespace) -> dict[str, Any]:
    """The settings besides the engine's overrides that changed the replay."""
    keys = ("transmat_diag", "assist_toggle", "master_estimator", "scene")
    return {k: getattr(args, k) for k in keys if getattr(args, k) is not None}


def _frames_frame(res: TrialResult | None, n_configurations: int) -> pd.DataFrame:
    """The frames a replay run writes for ``res`` (:func:`preshape.replay.runs.frames_table`),
    or an empty table of that schema for a trial that failed."""
    from preshape.replay.runs import frames_table
    from preshape.tables import replay_frames_schema

    if res is None:
        return replay_frames_schema(n_configurations).empty_table().to_pandas()
    return frames_table(res, n_configurations).to_pandas()


def _summary(
    res: TrialResult,
    tt: Any,
    config: dict[str, Any],
    settings: dict[str, Any],
    estimation: dict[str, Any],
) -> dict[str, Any]:
    """What ``preshape replay TRIAL_ID`` prints, as data."""
    from preshape.replay.cli import detection_summary
    from preshape.replay.figure import target_index_over_time

    info = tt.info
    names = list(tt.configurations.names)
    out: dict[str, Any] = {
        "trial_id": res.trial_id,
        "replay_mode": res.replay_mode,
        "status": res.status,
        "error": res.error,
        "n_frames": int(res.n_frames),
        "duration_s": float(res.duration_s),
        "rate_hz": float(config["rate_hz"]),
        "task": info.get("task"),
        "mode": info.get("mode"),
        "phase": info.get("phase"),
        "completed_logged": info.get("completed"),
        "duration_logged_s": info.get("duration_s"),
        "divergence": dict(res.divergence),
        "detection": [],
        "settings": settings,
        "config": config,
        "master_estimator": estimation,
    }
    if res.status != "ok":
        return out
    truth = target_index_over_time(info, tt.configurations, res.frames["t_s"])
    for target, start, first, stable in detection_summary(res.frames["intention"], truth):
        if target < 0:
            continue
        out["detection"].append(
            {
                "target": names[target],
                "from_frame": start,
                "frames_to_detection": None if first is None else first - start,
                "frames_to_stable_detection": None if stable is None else stable - start,
            }
        )
    return out
