"""``preshape synth``: a study's trials, closed loop, recorded as teleoperation logs.

As in the lab (paper §IV): the training trials run first, unassisted and without intention
recognition (``Engine(hmm=None)``: no model exists yet); the HMM is then fitted on their
observations (eqs. 7–8, A by eq. 6 or counted, as the study says), and the test and comparison
trials run with that model as the online system. Every trial is driven by the simulated
operator (:mod:`datasets.operator`), starts from a reachable start pose
(:mod:`datasets.startposes`), and is recorded by :mod:`datasets.trial_log`.

Speed. Each phase runs in the engine's lockstep batches (``replay.run_trials``); trials are
ordered by the rotation they ask for (start error, plus the turn between the goals when the
intention changes), longest first, before chunking, so that a chunk's trials take similar
times (a batch runs until its slowest trial ends). A trial's numbers do not depend on its batch, so
the order, chunking, executor and worker count change nothing in the output.

Output (atomically: everything is written into a temporary sibling directory that replaces
``out`` at the end): per-trial ``out/<subject>/<trial_id>.<ext>`` or per-session
``out/<subject>/<subject>.<ext>`` logs, with MCAP metadata ``study`` and ``trial:<trial_id>``
and the attachment ``hmm.json`` where the online system used the model; ``out/hmm.json`` and
``out/study.json`` (the effective protocol, seeds, subjects, and one line per trial).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

import preshape
from preshape.datasets.errors import DatasetError
from preshape.datasets.operator.model import OperatorSettings, OperatorTrial, SimulatedOperators
from preshape.datasets.operator.params import (
    SUBJECT_STREAM,
    SubjectParams,
    draw_subject,
    draw_trial,
    subject_rng,
    trial_streams,
)
from preshape.datasets.startposes import sample_design_start_poses
from preshape.datasets.study import Study, TrialSpec
from preshape.datasets.trial_log import TOPICS, TrialTimes, record_trial
from preshape.datasets.write_behind import WriteBehind
from preshape.executors import AnyExecutor, ExecutorOptions, executor_options, open_executor
from preshape.io import (
    OutputPathError,
    atomic_dir,
    atomic_write_json,
    atomic_write_text,
    check_output_dir,
    contained,
)
from preshape.model import GaussianHMM, GraspConfigurations
from preshape.replay.errors import ReplayError
from preshape.replay.executors import EngineFactory, Finish, iter_trials
from preshape.replay.omni import MASTER_TO_WMRA
from preshape.replay.types import ClosedLoopTrial, EngineConfig, TrialResult
from preshape.replay.wmra import WMRA

__all__ = [
    "SESSION_BASE_NS",
    "OperatorFactory",
    "Prepared",
    "SynthRun",
    "extension",
    "fit_study_hmm",
    "operator_rows",
    "operator_settings",
    "prepare",
    "record",
    "simulate",
    "synthesize",
]

#: log clock of the first subject's session: 2014-09-14 10:00:00 UTC (no wall clock enters a log)
SESSION_BASE_NS = 1_410_688_800 * 1_000_000_000
#: sessions of consecutive subjects are a day apart; within one, each trial has a slot of the
#: time-out plus TRIAL_GAP_NS (see _timeline)
SESSION_STEP_NS = 86_400 * 1_000_000_000
TRIAL_GAP_NS = 10 * 1_000_000_000
#: the kind of output synth writes (``preshape.io`` manifest): only such a folder is replaced
_SYNTH_KIND = "synth-study"

Progress = Callable[[int], None]


@dataclass(frozen=True)
class OperatorFactory:
    """Builds the simulated operators of any subset of a study's trials (picklable, for workers).

    Attributes:
        seed: the study seed (each trial's streams are re-derived from it and its index).
        rows: trial id → (trial_index, target, change_to (−1 none), assist_available,
            subject_index).
        subjects: the subjects' parameters, by subject index.
        change_fraction: the study's range of the error share removed before a change.
        desired_rotations: (N, 3, 3) the configurations' desired frames.
        names: the configurations' names.
        settings: the operators' task knowledge.
    """

    seed: int
    rows: dict[str, tuple[int, int, int, bool, int]]
    subjects: tuple[SubjectParams, ...]
    change_fraction: tuple[float, float]
    desired_rotations: np.ndarray
    names: tuple[str, ...]
    settings: OperatorSettings

    def __call__(self, trials: list[ClosedLoopTrial]) -> SimulatedOperators:
        """The operators of ``trials``, in their order."""
        ops = []
        for tr in trials:
            index, target, change_to, assist, s = self.rows[tr.trial_id]
            streams = trial_streams(self.seed, index)
            subject = self.subjects[s]
            ops.append(
                OperatorTrial(
                    target=target,
                    change_to=change_to,
                    assist_available=assist,
                    subject=subject,
                    params=draw_trial(streams.params, subject, self.change_fraction),
                    events_rng=streams.events,
                )
            )
        return SimulatedOperators(ops, self.desired_rotations, self.names, self.settings)


@dataclass
class SynthRun:
    """A simulated study in memory.

    Attributes:
        study: the protocol (with the effective seed).
        configurations: the HMM's states.
        specs: every trial, in study order.
        start_error_deg: trial id → orientation error of the start pose to the first goal.
        start_error_other_deg: trial id → its error to the nearest other configuration.
        results: trial id → the engine's result.
        hmm: the model fitted on the training trials.
        subjects: the subjects' parameters.
        engine_config: the engine's parameters.
        settings: the operators' task knowledge.
        seconds: wall time of the simulation.
    """

    study: Study
    configurations: GraspConfigurations
    specs: list[TrialSpec]
    start_error_deg: dict[str, float]
    start_error_other_deg: dict[str, float]
    results: dict[str, TrialResult]
    hmm: GaussianHMM
    subjects: tuple[SubjectParams, ...]
    engine_config: EngineConfig
    settings: OperatorSettings
    seconds: float = 0.0
    files: dict[str, str] = field(default_factory=dict)


def operator_settings(study: Study) -> OperatorSettings:
    """What the simulated operators know of the study's task."""
    return OperatorSettings(
        rate_hz=study.control_hz,
        tolerance_rad=math.radians(study.tolerance_deg),
        dwell_s=study.dwell_s,
        max_duration_s=study.max_duration_s,
        master_to_wmra=np.array(MASTER_TO_WMRA),
        key_initially_on=study.key_initially_on,
    )


def operator_rows(
    specs: Sequence[TrialSpec], conf: GraspConfigurations
) -> dict[str, tuple[int, int, int, bool, int]]:
    """Per trial, what :class:`OperatorFactory` needs of it: ``(stream index, target,
    change_to or -1, assistance available, subject_index)``, configurations as indices of
    ``conf``; the stream index is the trial's own index, or for a member of a comparison pair
    the pair's unassisted trial's (common random numbers, ``datasets.study``). One definition,
    so a sweep's operators are built exactly as the study's."""
    return {
        s.trial_id: (
            s.streams,
            conf.index(s.target),
            -1 if s.change_to is None else conf.index(s.change_to),
            s.assist_available,
            s.subject_index,
        )
        for s in specs
    }


class _ExecutorOptions(TypedDict):
    """How :func:`_run_phase` runs its trials; the same for both phases of a study."""

    options: ExecutorOptions
    chunk_size: int | None
    pool: AnyExecutor


#: trials per lockstep batch at most: a batch's record is its trials' frames, so a large study
#: runs in batches of bounded memory (a trial's numbers do not depend on its batch)
_MAX_BATCH = 256

#: trials per lockstep batch when sequential. A batch steps until its slowest trial ends, and a
#: step costs ~70-80 µs of Python (engine and operator; ~120 µs before the operator's frame update
#: was compiled) plus ~0.75 µs per running trial, so a batch with one time-out (60 s, 27,000
#: frames) costs ~2 s whatever else it holds. Measured on the paper study (320 trials), closed
#: loop: whole phases (100 and 220 trials) 13.5 s, batches of 32: 12.8 s, of 48 or 64: 11.1 s
#: (before); now batches of 32: 7.6 s, of 64: 6.2-7.1 s, of 128: 6.5 s.
_SEQUENTIAL_BATCH = 64


def _run_phase(
    factory: EngineFactory,
    specs: Sequence[TrialSpec],
    prep: Prepared,
    study: Study,
    *,
    options: ExecutorOptions,
    chunk_size: int | None,
    progress: Progress | None,
    pool: AnyExecutor,
    finish: Finish | None = None,
) -> Iterator[tuple[TrialSpec, TrialResult]]:
    """The phase's trials and their results, batch by batch as the batches end."""
    if not specs:
        return
    # a lockstep batch runs until its slowest trial ends: batch trials of similar effort (the
    # start error, plus the turn to the other goal in trials with a change), longest first so
    # that the longest batch starts first and the others fill the remaining workers
    effort = prep.effort_deg
    ordered = sorted(specs, key=lambda s: (-effort[s.trial_id], s.trial_index))
    trials = prep.closed_loop_trials(ordered, study)
    if chunk_size:
        size = chunk_size
    elif not options.parallel:
        size = _SEQUENTIAL_BATCH
    else:
        size = -(-len(trials) // (2 * (options.workers or os.cpu_count() or 1)))
    results = iter_trials(
        factory,
        trials,
        chunk_size=min(size, _MAX_BATCH),
        operator_factory=prep.operators,
        progress=progress,
        finish=finish,
        pool=pool,
    )
    yield from zip(ordered, results, strict=True)


def _without_frames(result: TrialResult, *, keep_obs: bool) -> TrialResult:
    """A result whose frames were written: what the study file and the HMM fit still read.

    The observations kept are copies: a result's columns are rows of one (fields × frames)
    block of the lockstep record, and a view of one row would keep the whole block, ~50
    columns, alive until the fit (1.4 GB over the 1,600 training trials of 80 subjects).
    """
    kept = {k: v.copy() for k, v in result.frames.items() if keep_obs and k.startswith("obs_")}
    return replace(result, frames=kept)


def fit_study_hmm(
    study: Study,
    configurations: GraspConfigurations,
    train: dict[str, TrialResult],
    specs: Sequence[TrialSpec],
) -> GaussianHMM:
    """The HMM of eqs. 7–8 on the training trials' observations (labels: each trial's target)."""
    sequences, labels = [], []
    for s in specs:
        r = train[s.trial_id]
        if r.status != "ok" or r.n_frames == 0:
            continue
        obs = np.stack([r.frames[f"obs_{j}"] for j in range(configurations.n)], axis=1)
        sequences.append(obs)
        labels.append(configurations.index(s.target))
    if not sequences:
        raise DatasetError(f"{study.path}: no training trial ran; cannot fit the HMM")
    return GaussianHMM.fit_labelled(
        sequences,
        labels,
        transmat=study.hmm_transmat,
        ridge=study.hmm_ridge,
        names=list(configurations.names),
    )


@dataclass
class Prepared:
    """Everything a study's trials need before they run.

    Attributes:
        specs: every trial, in study order.
        configurations: the HMM's states.
        q0: trial id → start pose.
        start_error_deg: trial id → orientation error of the start pose to the first goal.
        start_error_other_deg: trial id → its error to the nearest other configuration.
        operators: builds the simulated operators of any subset of the trials.
        engine_config: the engine's parameters.
        effort_deg: trial id → the rotation the trial asks for (start error, plus the angle
            between the two goals when the intention changes): orders the lockstep batches.
    """

    specs: list[TrialSpec]
    configurations: GraspConfigurations
    q0: dict[str, np.ndarray]
    start_error_deg: dict[str, float]
    start_error_other_deg: dict[str, float]
    operators: OperatorFactory
    engine_config: EngineConfig
    effort_deg: dict[str, float]

    def closed_loop_trials(self, specs: Sequence[TrialSpec], study: Study) -> list[ClosedLoopTrial]:
        """The engine's view of some trials."""
        return [
            ClosedLoopTrial(
                trial_id=s.trial_id,
                trial_index=s.trial_index,
                seed=study.seed,
                q0=self.q0[s.trial_id],
                assist_available=s.assist_available,
                max_duration_s=study.max_duration_s,
            )
            for s in specs
        ]


def prepare(study: Study, *, engine_overrides: dict[str, Any] | None = None) -> Prepared:
    """Subjects, start poses and operators of a study (the part before the engine runs).

    Raises:
        DatasetError: a trial has no valid start pose.
    """
    specs = study.trials()
    conf = study.grasp_configurations()
    subjects = tuple(draw_subject(subject_rng(study.seed, s)) for s in range(study.n_subjects))
    targets = np.array([conf.index(s.target) for s in specs], dtype=np.int64)
    second = np.array([conf.index(s.change_to or s.target) for s in specs], dtype=np.int64)
    q0_all, err, err_other = start_poses(study, conf, specs)
    q0 = {s.trial_id: q0_all[i] for i, s in enumerate(specs)}
    start_error = {s.trial_id: float(np.degrees(err[i])) for i, s in enumerate(specs)}
    start_other = {s.trial_id: float(np.degrees(err_other[i])) for i, s in enumerate(specs)}
    settings = operator_settings(study)
    operators = OperatorFactory(
        seed=study.seed,
        rows=operator_rows(specs, conf),
        subjects=subjects,
        change_fraction=study.change_fraction_removed,
        desired_rotations=np.array(conf.desired_rotations),
        names=tuple(conf.names),
        settings=settings,
    )
    cfg = EngineConfig(
        **{
            "rate_hz": study.control_hz,
            "max_duration_s": study.max_duration_s,
            **(engine_overrides or {}),
        }
    )
    R = conf.desired_rotations
    between = np.degrees(
        np.arccos(np.clip((np.einsum("aij,bij->ab", R, R) - 1.0) / 2.0, -1.0, 1.0))
    )
    effort = {
        s.trial_id: start_error[s.trial_id]
        + (0.0 if s.change_to is None else float(between[targets[i], second[i]]))
        for i, s in enumerate(specs)
    }
    return Prepared(specs, conf, q0, start_error, start_other, operators, cfg, effort)


def start_poses(
    study: Study, conf: GraspConfigurations, specs: Sequence[TrialSpec]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The trials' start poses (``datasets.startposes.sample_design_start_poses``).

    Each pose comes from the ``start`` stream of the trial's stream index, so the two members
    of a comparison pair get the same pose (it is sampled once, for the pair).

    Returns:
        ``(q0 (B, 7), error to the first target (B,), error to the nearest other (B,))``, rad.

    Raises:
        DatasetError: a trial has no valid start pose.
    """
    owners: dict[int, int] = {}
    for i, s in enumerate(specs):
        owners.setdefault(s.streams, i)
    first = list(owners.values())
    q_u, e_u, o_u = sample_design_start_poses(
        WMRA(table="2014"),
        conf.desired_rotations,
        conf.desired_positions_m,
        [conf.index(specs[i].target) for i in first],
        [study.range_deg(specs[i].start_kind) for i in first],
        [study.other_range_deg(specs[i].start_kind) for i in first],
        study.home_spread_deg,
        [trial_streams(study.seed, specs[i].streams).start for i in first],
        min_manipulability=study.min_manipulability,
        min_joint_margin_deg=study.min_joint_margin_deg,
        trial_ids=[specs[i].trial_id for i in first],
    )
    where = {stream: k for k, stream in enumerate(owners)}
    rows = [where[s.streams] for s in specs]
    return q_u[rows], e_u[rows], o_u[rows]


def simulate(
    study: Study,
    *,
    executor: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    chunk_size: int | None = None,
    engine_overrides: dict[str, Any] | None = None,
    progress: Progress | None = None,
    prepared: Prepared | None = None,
    sink: Callable[[TrialSpec, TrialResult, GaussianHMM | None], None] | None = None,
    finish: Callable[[GaussianHMM | None], Finish] | None = None,
) -> SynthRun:
    """Run a study's trials closed loop: training, HMM fit, test and comparison.

    Args:
        study: the protocol.
        executor: one of :data:`preshape.executors.EXECUTORS` (default: ``dask`` with a
            ``scheduler``, else ``sequential``); both phases run on the one executor.
        workers: worker count for the parallel executors.
        scheduler: a Dask scheduler's address (``tcp://host:8786``): run there.
        chunk_size: trials per lockstep batch (default: batches of 64 when sequential, else a
            phase split in 2 × workers batches; at most 256).
        engine_overrides: ``EngineConfig`` fields to change (tests: absurd scaling factors).
        progress: called with the number of trials just finished.
        prepared: the study's :func:`prepare` (default: made here).
        sink: called with each trial, its result and the online model it ran with (None in
            training) as soon as its batch ends; the run then keeps each result without its
            frames (a training trial's observations until the fit), so memory stays that of
            a batch whatever the study's size.
        finish: ``finish(model)`` gives the hook each phase's results pass through where
            they are computed (``replay.executors.iter_trials(finish=...)``; the model is
            None in training): :func:`synthesize` writes the logs there.

    Returns:
        The run, in memory (results without frames where a ``sink`` took them).

    Raises:
        DatasetError: no start pose, or no training data; bad executor options, or no pool
            or cluster.
    """
    t_begin = time.perf_counter()
    prep = prepared if prepared is not None else prepare(study, engine_overrides=engine_overrides)
    specs, conf, cfg = prep.specs, prep.configurations, prep.engine_config
    options = executor_options(executor, workers, scheduler, error=DatasetError)
    # both phases run on one executor: the test phase reuses the training phase's workers
    # (and the pipeline they imported) while the HMM is fitted here
    with contextlib.ExitStack() as stack:
        pool = stack.enter_context(open_executor(options, error=DatasetError))
        opts: _ExecutorOptions = {"options": options, "chunk_size": chunk_size, "pool": pool}
        train_specs = [s for s in specs if s.phase == "train"]
        results: dict[str, TrialResult] = {}
        for spec, r in _run_phase(
            EngineFactory.from_parts(None, conf, cfg), train_specs, prep, study,
            progress=progress, finish=None if finish is None else finish(None), **opts,
        ):  # fmt: skip
            if sink is not None:
                sink(spec, r, None)
                r = _without_frames(r, keep_obs=True)  # the fit reads the observations
            results[spec.trial_id] = r
        hmm = fit_study_hmm(study, conf, results, train_specs)
        if sink is not None:
            results = {k: _without_frames(r, keep_obs=False) for k, r in results.items()}
        for spec, r in _run_phase(
            EngineFactory.from_parts(hmm, conf, cfg), [s for s in specs if s.phase != "train"],
            prep, study, progress=progress, finish=None if finish is None else finish(hmm), **opts,
        ):  # fmt: skip
            if sink is not None:
                sink(spec, r, hmm)
                r = _without_frames(r, keep_obs=False)
            results[spec.trial_id] = r
    return SynthRun(
        study=study,
        configurations=conf,
        specs=specs,
        start_error_deg=prep.start_error_deg,
        start_error_other_deg=prep.start_error_other_deg,
        results=results,
        hmm=hmm,
        subjects=prep.operators.subjects,
        engine_config=cfg,
        settings=prep.operators.settings,
        seconds=time.perf_counter() - t_begin,
    )


def extension(fmt: str) -> str:
    """File suffix of a format (ROS 2 bags are folders: no suffix)."""
    return {"mcap": ".mcap", "bag": ".bag"}.get(fmt, "")


def onset_s(result: TrialResult) -> float | None:
    """Time of the operator's first action after the start signal (its ``movement_onset``)."""
    return next((float(e[0]) for e in result.events if e[1] == "movement_onset"), None)


def _trial_metadata(
    study: Study, spec: TrialSpec, r: TrialResult, start_error: float, start_error_other: float
) -> dict[str, str]:
    onset = onset_s(r)
    change_t = next((e[0] for e in r.events if e[1] == "intention_change"), None)
    return {
        "trial_id": spec.trial_id,
        "trial_index": str(spec.trial_index),
        "subject": spec.subject,
        "phase": spec.phase,
        "mode": spec.mode,
        "target": spec.target,
        "change_to": spec.change_to or "",
        "change_time_s": "" if change_t is None else repr(float(change_t)),
        "task": spec.task,
        "start_kind": spec.start_kind,
        "start_error_deg": repr(start_error),
        "start_error_other_deg": repr(start_error_other),
        "pair_id": spec.pair_id or "",
        "stream_index": str(spec.streams),
        "onset_s": "" if onset is None else repr(onset),
        "seed": str(study.seed),
        "status": r.status,
        "completed": str(bool(r.completed)).lower(),
        "duration_s": repr(float(r.duration_s)),
        "n_frames": str(r.n_frames),
        "online_system": "none" if spec.phase == "train" else "hmm.json",
    }


def _study_metadata(study: Study, engine_config: EngineConfig) -> dict[str, str]:
    return {
        "name": study.name,
        "seed": str(study.seed),
        "scene": study.scene_name,
        "json": json.dumps(study.to_dict(), sort_keys=True),
        "engine_config": json.dumps(engine_config.to_dict(), sort_keys=True),
        "generator": f"preshape {preshape.__version__} (synthetic operators, not people)",
    }


def _timeline(study: Study, specs: Sequence[TrialSpec]) -> dict[str, TrialTimes]:
    """Each trial's start on its subject's session clock, known before any trial runs.

    A subject's trials follow in protocol order, one slot each: the time-out (no trial runs
    longer) plus a 10 s gap. With slots instead of each trial's own duration, a trial's log can
    be written as soon as the trial has run, whatever order the lockstep batches end in, so a
    study's results never have to be held in memory all at once.
    """
    slot_ns = math.ceil(study.max_duration_s * 1e9) + TRIAL_GAP_NS
    times: dict[str, TrialTimes] = {}
    count: dict[str, int] = {}
    for s in specs:
        k = count.get(s.subject, 0)
        count[s.subject] = k + 1
        t0 = SESSION_BASE_NS + s.subject_index * SESSION_STEP_NS + k * slot_ns
        times[s.trial_id] = TrialTimes(t0, study.control_hz)
    return times


class _TrialLogs:
    """Writes a study's logs into ``out``: one file per trial, or one per subject's session.

    The study-level facts (clock, metadata, object, arm) are fixed before any trial runs, so a
    per-trial log is written the moment its trial has run (:meth:`write`), and a session's
    log once all of its trials have.
    """

    def __init__(
        self,
        study: Study,
        conf: GraspConfigurations,
        engine_config: EngineConfig,
        specs: Sequence[TrialSpec],
        start_error_deg: dict[str, float],
        start_error_other_deg: dict[str, float],
        out: Path,
        *,
        fmt: str,
    ) -> None:
        self.study, self.conf = study, conf
        self.start_error_deg, self.start_error_other_deg = start_error_deg, start_error_other_deg
        self.out = Path(out).resolve()  # contained() resolves, so relative_to needs the same form
        self.fmt, self.ext = fmt, extension(fmt)
        self.wmra = WMRA(table=engine_config.wmra_table)
        scene = study.scene()
        self.object_name = (
            scene.object_of(conf.names[0]).name if len(scene.objects) == 1 else scene.name
        )
        self.study_metadata = _study_metadata(study, engine_config)
        self.times = _timeline(study, specs)
        self.counts: dict[str, int] = {}
        self.files: dict[str, str] = {}

    def write(
        self,
        name: str,
        members: Sequence[tuple[TrialSpec, TrialResult]],
        hmm_json: str | None,
        progress: Progress | None = None,
    ) -> tuple[dict[str, str], dict[str, int]]:
        """One log file ``<subject>/<name><ext>`` holding ``members`` in protocol order; the
        model (``GaussianHMM.to_json()``; None for training) is attached where the online
        system used it.

        Returns the file's trials (trial id → path under ``out``) and per-topic message
        counts, which are also added to :attr:`files` and :attr:`counts`.
        """
        from preshape.datasets.recording import LogWriter

        path = contained(self.out, members[0][0].subject, f"{name}{self.ext}")
        uses_model = any(m.phase != "train" for m, _ in members)
        metadata = {"study": self.study_metadata}
        metadata |= {
            f"trial:{m.trial_id}": _trial_metadata(
                self.study, m, r, self.start_error_deg[m.trial_id],
                self.start_error_other_deg[m.trial_id],
            )
            for m, r in members
        }  # fmt: skip
        attachments = {}
        if uses_model:
            if hmm_json is None:
                raise DatasetError(f"{path}: a trial that used the online model has none")
            attachments = {"hmm.json": (hmm_json + "\n").encode("utf-8")}
        files: dict[str, str] = {}
        with LogWriter(path, self.fmt, metadata=metadata, attachments=attachments) as writer:
            for m, r in members:
                record_trial(
                    writer,
                    m,
                    r,
                    self.times[m.trial_id],
                    study_name=self.study.name,
                    seed=self.study.seed,
                    object_name=self.object_name,
                    configurations=self.conf,
                    wmra=self.wmra,
                    tf_hz=self.study.tf_hz,
                    start_error_deg=self.start_error_deg[m.trial_id],
                    start_error_other_deg=self.start_error_other_deg[m.trial_id],
                    onset_s=onset_s(r),
                )
                files[m.trial_id] = path.relative_to(self.out).as_posix()
                if progress is not None:
                    progress(1)
        self.merge(files, writer.counts)
        return files, dict(writer.counts)

    def merge(self, files: dict[str, str], counts: dict[str, int]) -> None:
        """Add one written file's trials and per-topic message counts (:meth:`write`'s return,
        also when it ran in a worker process)."""
        self.files.update(files)
        for topic, c in counts.items():
            self.counts[topic] = self.counts.get(topic, 0) + c

    def write_trial(
        self, spec: TrialSpec, result: TrialResult, hmm_json: str | None
    ) -> tuple[dict[str, str], dict[str, int]]:
        """The log of one trial (the per-trial layout); returns what :meth:`merge` takes."""
        return self.write(spec.trial_id, [(spec, result)], hmm_json)


@dataclass(frozen=True)
class _LogWhereRun:
    """Writes each trial's log in the process that simulated it (the per-trial layout with the
    processes executor), so that its frames never cross a process boundary: the
    result comes back without them (a training trial's observations kept for the fit), with
    the file and its message counts in ``outputs``. The log's bytes are those the calling
    process would write (:meth:`_TrialLogs.write` depends only on the trial and the study)."""

    logs: _TrialLogs
    specs: dict[str, TrialSpec]
    hmm_json: str | None

    def __call__(self, result: TrialResult) -> TrialResult:
        files, counts = self.logs.write_trial(self.specs[result.trial_id], result, self.hmm_json)
        kept = _without_frames(result, keep_obs=self.hmm_json is None)
        return replace(kept, outputs={"files": files, "counts": counts})


def record(
    run: SynthRun,
    out: Path,
    *,
    fmt: str,
    layout: str,
    progress: Progress | None = None,
) -> dict[str, int]:
    """Write every trial of ``run`` into ``out`` (which must exist); returns per-topic counts."""
    logs = _TrialLogs(
        run.study, run.configurations, run.engine_config, run.specs, run.start_error_deg,
        run.start_error_other_deg, out, fmt=fmt,
    )  # fmt: skip
    groups: dict[str, list[TrialSpec]] = {}
    for s in run.specs:
        key = s.trial_id if layout == "per-trial" else s.subject
        groups.setdefault(key, []).append(s)
    for name, members in groups.items():
        members_run = [(m, run.results[m.trial_id]) for m in members]
        logs.write(name, members_run, run.hmm.to_json(), progress)
    run.files.update(logs.files)
    return logs.counts


def _study_json(run: SynthRun, fmt: str, layout: str) -> dict[str, Any]:
    trials = []
    for s in run.specs:
        r = run.results[s.trial_id]
        change_t = next((e[0] for e in r.events if e[1] == "intention_change"), None)
        trials.append(
            {
                "trial_id": s.trial_id,
                "trial_index": s.trial_index,
                "subject": s.subject,
                "phase": s.phase,
                "mode": s.mode,
                "target": s.target,
                "change_to": s.change_to,
                "change_time_s": change_t,
                "task": s.task,
                "start_kind": s.start_kind,
                "start_error_deg": run.start_error_deg[s.trial_id],
                "start_error_other_deg": run.start_error_other_deg[s.trial_id],
                "pair_id": s.pair_id,
                "stream_index": s.streams,
                "onset_s": onset_s(r),
                "status": r.status,
                "error": r.error,
                "completed": bool(r.completed),
                "duration_s": float(r.duration_s),
                "n_frames": int(r.n_frames),
                "file": run.files.get(s.trial_id),
            }
        )
    return {
        "study": run.study.to_dict(),
        "format": fmt,
        "layout": layout,
        "engine_config": run.engine_config.to_dict(),
        "operator_settings": {
            k: (v.tolist() if isinstance(v, np.ndarray) else v)
            for k, v in vars(run.settings).items()
        },
        "subject_stream": f"SeedSequence(seed, spawn_key=({SUBJECT_STREAM}, subject_index))",
        "trial_stream": "SeedSequence(seed, spawn_key=(stream_index,)); spawn(3) = start, params, "
        "events; stream_index = trial_index, or for both members of a comparison pair the "
        "pair's unassisted trial's",
        "subjects": {f"S{i + 1:02d}": p.to_dict() for i, p in enumerate(run.subjects)},
        "hmm_sha256": run.hmm.sha256(),
        "topics": TOPICS,
        "generator": f"preshape {preshape.__version__}",
        "note": "synthetic: every trial is a simulated operator, not a person",
        "trials": trials,
    }


@dataclass(frozen=True)
class SynthSummary:
    """What ``synthesize`` did (its one-line summary)."""

    trials: int
    completed: int
    failed: int
    frames: int
    messages: int
    seconds: float
    out: Path

    def line(self) -> str:
        """``synth: ...`` one-line summary."""
        return (
            f"synth: {self.trials} trials ({self.completed} completed, {self.failed} failed), "
            f"{self.frames} frames, {self.messages} messages in {self.seconds:.1f} s -> {self.out}"
        )


def synthesize(
    study: Study,
    out: str | Path,
    *,
    fmt: str | None = None,
    layout: str | None = None,
    executor: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    chunk_size: int | None = None,
    engine_overrides: dict[str, Any] | None = None,
    progress_bar: bool = True,
) -> tuple[SynthRun, SynthSummary]:
    """Simulate a study and record it into ``out`` atomically (module docstring).

    Args:
        study: the protocol (its seed is the study seed).
        out: the output directory (replaced as a whole on success).
        fmt: log format (default: the study's).
        layout: ``per-trial`` or ``per-session`` (default: the study's).
        executor: see :func:`simulate`.
        workers: see :func:`simulate`; with the sequential executor, 2 or more has the
            per-trial logs written by a worker process while the study runs
            (:mod:`preshape.datasets.write_behind`; the same bytes). With the processes
            executor each worker writes the per-trial logs of the trials it ran.
        scheduler: see :func:`simulate` (the logs are then written here, in this process:
            a cluster's workers need not share this file system).
        chunk_size: see :func:`simulate`.
        engine_overrides: see :func:`simulate`.
        progress_bar: show tqdm bars.

    Returns:
        The run in memory and the summary.

    Raises:
        DatasetError: an unknown format or layout, or ``out`` cannot be an output folder;
            bad executor options, no pool or cluster, or a worker that failed (the executor's
            message; nothing is written).
    """
    from tqdm import tqdm

    from preshape.datasets.recording import FORMATS

    fmt = fmt or study.format
    layout = layout or study.layout
    if fmt not in FORMATS:
        raise DatasetError(f"--format: expected one of {list(FORMATS)}, got {fmt!r}")
    if layout not in ("per-trial", "per-session"):
        raise DatasetError(f"--layout: expected per-trial or per-session, got {layout!r}")
    out = Path(out)
    # checked before the minute of simulation, not after: atomic_dir would swap a file at
    # ``out`` for the new folder, and an unwritable parent would fail only at recording
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: exists and is not a folder; expected an output directory")
    try:
        check_output_dir(out, _SYNTH_KIND)  # a folder preshape did not make is never replaced
    except OutputPathError as exc:
        raise DatasetError(str(exc)) from None
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DatasetError(f"{out}: cannot create its parent folder ({exc})") from None
    options = executor_options(executor, workers, scheduler, error=DatasetError, prefix="--")
    t0 = time.perf_counter()
    n = len(study.trials())
    run_options: dict[str, Any] = {
        "executor": executor, "workers": workers, "scheduler": scheduler,
        "chunk_size": chunk_size, "engine_overrides": engine_overrides,
    }  # fmt: skip
    try:
        with atomic_dir(out, _SYNTH_KIND) as tmp:
            if layout == "per-trial":
                # each trial's log is written as soon as its batch ends: the study is never
                # held in memory whole
                prep = prepare(study, engine_overrides=engine_overrides)
                logs = _TrialLogs(
                    study, prep.configurations, prep.engine_config, prep.specs,
                    prep.start_error_deg, prep.start_error_other_deg, tmp, fmt=fmt,
                )  # fmt: skip

                with contextlib.ExitStack() as stack:
                    behind: WriteBehind[tuple[dict[str, str], dict[str, int]]] | None = None
                    if not options.parallel and (workers or 1) > 1:
                        behind = stack.enter_context(WriteBehind(logs, "write_trial"))
                    # with local worker processes each writes the logs of the trials it ran
                    # (a Dask cluster's workers may not share this file system)
                    where_run = options.local_processes
                    by_id = {s.trial_id: s for s in prep.specs}

                    def finish(hmm: GaussianHMM | None) -> _LogWhereRun:
                        return _LogWhereRun(logs, by_id, None if hmm is None else hmm.to_json())

                    def sink(spec: TrialSpec, result: TrialResult, hmm: GaussianHMM | None) -> None:
                        if where_run and "files" in result.outputs:  # not when its worker was lost
                            logs.merge(result.outputs["files"], result.outputs["counts"])
                            return
                        model = None if hmm is None else hmm.to_json()
                        if behind is None:
                            logs.write_trial(spec, result, model)
                        else:  # written by the worker process while the next batch runs
                            for written in behind.submit(spec, result, model):
                                logs.merge(*written)

                    with tqdm(total=n, desc=f"synth {study.name}", unit="trial",
                              disable=not progress_bar) as bar:  # fmt: skip
                        run = simulate(
                            study, **run_options, progress=bar.update, prepared=prep, sink=sink,
                            finish=finish if where_run else None,
                        )  # fmt: skip
                    for written in behind.drain() if behind is not None else ():
                        logs.merge(*written)
                run.files.update(logs.files)
                counts = logs.counts
            else:  # a session's log holds all of its subject's trials: record at the end
                with tqdm(total=n, desc=f"synth {study.name}", unit="trial",
                          disable=not progress_bar) as bar:  # fmt: skip
                    run = simulate(study, **run_options, progress=bar.update)
                with tqdm(total=n, desc="record", unit="trial", disable=not progress_bar) as bar:
                    counts = record(run, tmp, fmt=fmt, layout=layout, progress=bar.update)
            atomic_write_text(tmp / "hmm.json", run.hmm.to_json() + "\n")
            atomic_write_json(tmp / "study.json", _study_json(run, fmt, layout))
    except OutputPathError as exc:  # refused or busy (checked again under the lock)
        raise DatasetError(str(exc)) from None
    except ReplayError as exc:  # the executor's arguments, its pool or cluster, a worker's log
        raise DatasetError(str(exc)) from exc
    results = run.results.values()
    summary = SynthSummary(
        trials=n,
        completed=sum(bool(r.completed) for r in results),
        failed=sum(r.status != "ok" for r in results),
        frames=sum(int(r.n_frames) for r in results),
        messages=sum(counts.values()),
        seconds=time.perf_counter() - t0,
        out=out,
    )
    return run, summary
