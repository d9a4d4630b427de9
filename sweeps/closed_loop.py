"""Closed-loop sweeps: simulated subjects of a study, assisted and unassisted, at every point.

Trial ``i`` of a point is trial ``i % trials_per_subject`` of simulated subject
``i // trials_per_subject``. Its task cycles through the study's configurations, then the
changes of intention to the next configuration (when the study has changes): with the tripod,
knob, plate, knob_to_plate, plate_to_knob. Everything random about the trial comes from the
sweep seed and its index alone:

- the subject: ``draw_subject(subject_rng(seed, subject))`` (``datasets.operator.params``),
  each field then multiplied by the point's ``population.<field>`` factor (1 = the study's
  population; e.g. ``population.mapping_sd = 2`` doubles every subject's direction error,
  ``population.peak_speed = 0.5`` halves their speed), so subjects keep their spread;
- its start pose, trial variation and event draws: ``trial_streams(seed, i)``.

The assisted run and its unassisted twin use the same subject, start pose and streams (common
random numbers), in one lockstep batch, so the per-trial saving isolates the assistance; and
every point uses the same trials, so differences between points are paired too.

The operators, their task knowledge and the start poses are those of ``preshape synth``
(``datasets.synth.OperatorFactory``, ``operator_settings``, ``start_poses``: the study's random
kind, drawn independently of the target, DESIGN §8), the time-out being the sweep's: sweep
trial ``i`` starts where the study's trial with stream index ``i`` starts for the same seed.
The HMM's emissions are those ``preshape synth`` fits (eqs. 7–8) on the study's own training
trials, which start where they do in the study (or come from ``model`` in the sweep file);
each point then uses A of eq. 6 with its own diagonal.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from preshape.datasets.errors import DatasetError
from preshape.datasets.operator.params import (
    SubjectParams,
    draw_subject,
    subject_rng,
)
from preshape.datasets.study import STUDIES_DIR, Study, TrialSpec, load_study
from preshape.datasets.synth import (
    OperatorFactory,
    fit_study_hmm,
    operator_settings,
)
from preshape.datasets.synth import (
    prepare as synth_prepare,
)
from preshape.datasets.synth import (
    start_poses as synth_start_poses,
)
from preshape.io import atomic_write_text, contained
from preshape.model.configurations import GraspConfigurations
from preshape.model.errors import ModelError
from preshape.model.hmm import GaussianHMM
from preshape.replay.engine import Engine
from preshape.replay.types import ClosedLoopTrial, TrialResult
from preshape.sweeps.errors import SweepError
from preshape.sweeps.metrics import closed_loop_metrics, target_per_frame
from preshape.sweeps.points import canonical_json
from preshape.sweeps.results import rows_table
from preshape.sweeps.setting import (
    code_fingerprint,
    engine_config,
    hmm_for_point,
    parse_hmm,
)
from preshape.sweeps.spec import SweepSpec
from preshape.sweeps.tasks import Task

__all__ = [
    "cached_study_hmm",
    "population_field_names",
    "prepare_closed_loop",
    "run_closed_loop_task",
    "study_ref",
    "sweep_start_poses",
    "sweep_tasks",
    "task_name",
    "task_study",
    "train_study_hmm",
]


def population_field_names() -> frozenset[str]:
    """The subject parameters a sweep may scale (``population.<field>`` factors)."""
    return frozenset(f.name for f in dataclasses.fields(SubjectParams))


def sweep_tasks(study: Study) -> list[tuple[int, int]]:
    """The (target, change_to) cycle of a simulated subject's trials (−1: no change)."""
    n = len(study.configurations)
    tasks = [(k, -1) for k in range(n)]
    if study.compare_changes > 0:
        tasks += [(k, (k + 1) % n) for k in range(n)]
    return tasks


def task_name(names: Sequence[str], target: int, change_to: int) -> str:
    """The task id of (target, change_to) as the trial tables name it (``plate_to_knob``)."""
    return names[target] if change_to < 0 else f"{names[target]}_to_{names[change_to]}"


def study_ref(study: Study) -> str:
    """How workers find the study: its name when it is one of the package's studies (so a
    cluster's own installation resolves it), else its absolute path."""
    path = Path(study.path).resolve()
    if path.parent == STUDIES_DIR.resolve():
        return path.stem
    return str(path)


@functools.lru_cache(maxsize=4)
def task_study(ref: str) -> tuple[Study, GraspConfigurations]:
    """The study a task names (loaded once per worker process): a bundled study's name (looked
    up among the bundled studies only, never as a path of the worker's folder) or the absolute
    path :func:`study_ref` gave."""
    try:
        study = load_study(ref, bundled=not Path(ref).is_absolute())
        return study, study.grasp_configurations()
    except DatasetError as exc:
        raise SweepError(f"study {ref!r}, as this worker finds it: {exc}") from exc


def _subject(seed: int, subject: int, factors: Mapping[str, float]) -> SubjectParams:
    params = draw_subject(subject_rng(seed, subject))
    if not factors:
        return params
    return dataclasses.replace(
        params, **{k: getattr(params, k) * float(v) for k, v in factors.items()}
    )


def sweep_start_poses(
    study: Study,
    conf: GraspConfigurations,
    seed: int,
    indices: Sequence[int],
    targets: Sequence[int],
    *,
    kind: str = "random",
) -> tuple[np.ndarray, np.ndarray]:
    """Start poses exactly as ``preshape synth`` draws them: ``datasets.synth.start_poses``
    (the target-independent design sampler, DESIGN §8) on trials of the given ``kind`` whose
    stream index is ``indices[b]`` and first target ``targets[b]``, with the study's ranges and
    ``seed`` in place of the study's seed. So sweep trial ``i`` starts where the study's trial
    with stream index ``i`` (a comparison pair, both members) starts for the same study and seed;
    and the two runs of a sweep trial (assisted and unassisted) share it, as a pair does.

    Returns:
        ``(q0 (B, 7), start_error_rad (B,))``, the error to each trial's first target.

    Raises:
        SweepError: a trial has no valid start pose (names the study file and the trial).
    """
    if not indices:
        return np.zeros((0, 7)), np.zeros(0)
    specs = [
        TrialSpec(
            trial_id=f"sweep trial {i}",
            trial_index=int(i),
            subject="sweep",
            subject_index=0,
            phase="compare",
            mode="unassisted",
            target=conf.names[int(t)],
            change_to=None,
            start_kind=kind,
            stream_index=int(i),
        )
        for i, t in zip(indices, targets, strict=True)
    ]
    try:
        q0, err, _ = synth_start_poses(dataclasses.replace(study, seed=int(seed)), conf, specs)
    except DatasetError as exc:
        raise SweepError(f"{study.path}: sampling start poses: {exc}") from exc
    return q0, err


def _run(
    engine: Engine,
    study: Study,
    conf: GraspConfigurations,
    *,
    seed: int,
    rows: Mapping[str, tuple[int, int, int, bool, int]],
    subjects: Sequence[SubjectParams],
    q0: Mapping[str, np.ndarray],
    max_duration_s: float,
) -> list[TrialResult]:
    """Run closed-loop trials in one lockstep batch with the study's simulated operators.

    Args:
        rows: trial id → (trial index, target, change_to, assist_available, subject index), in
            the batch's order (``datasets.synth.OperatorFactory``'s rows).
        subjects: the subjects' parameters, by subject index.
        q0: trial id → start pose.
    """
    settings = dataclasses.replace(operator_settings(study), max_duration_s=max_duration_s)
    factory = OperatorFactory(
        seed=seed,
        rows=dict(rows),
        subjects=tuple(subjects),
        change_fraction=study.change_fraction_removed,
        desired_rotations=np.array(conf.desired_rotations),
        names=tuple(conf.names),
        settings=settings,
    )
    trials = [
        ClosedLoopTrial(
            trial_id=tid,
            trial_index=index,
            seed=seed,
            q0=q0[tid],
            assist_available=assist,
            max_duration_s=max_duration_s,
        )
        for tid, (index, _, _, assist, _) in rows.items()
    ]
    return engine.run_closed_loop(trials, factory(trials))


def train_study_hmm(study: Study, *, log: Callable[[str], None] | None = None) -> GaussianHMM:
    """The study's HMM as ``preshape synth`` fits it (eqs. 7–8, A per the study file).

    ``preshape synth``'s own preparation gives the training trials (the study's seed, subjects
    and start poses), they run unassisted without recognition (``Engine(hmm=None)``), and
    ``datasets.synth.fit_study_hmm`` fits the model; the engine being batch-independent, this is
    the model the study's synthetic logs carry. Sweeps and the sensitivity analysis both use it.

    Raises:
        SweepError: the training trials cannot be simulated or fitted (names the study file).
    """
    if log:
        log(f"sweep: fitting the HMM of study {study.name!r} on its training trials")
    try:
        prep = synth_prepare(study)  # the study's own trials, subjects and start poses
        train = [s for s in prep.specs if s.phase == "train"]
        engine = Engine(None, prep.configurations, prep.engine_config)
        trials = prep.closed_loop_trials(train, study)
        results = engine.run_closed_loop(trials, prep.operators(trials))
        return fit_study_hmm(study, prep.configurations, {r.trial_id: r for r in results}, train)
    except DatasetError as exc:
        raise SweepError(f"{study.path}: fitting the study's HMM: {exc}") from exc


def cached_study_hmm(
    study: Study, out: str | Path | None, log: Callable[[str], None] | None
) -> GaussianHMM:
    """The study's fitted HMM, from ``<out>/study_hmm.json`` when that was fitted on the same
    study by the same code, else fitted now (and kept there when ``out`` is given)."""
    cache = contained(out, "study_hmm.json") if out is not None else None
    study_key = _study_key(study)
    if cache is not None and cache.is_file():
        try:
            cached = GaussianHMM.from_json(cache.read_bytes(), source=str(cache))
        except ModelError:
            cached = None  # a damaged cache is refitted, not trusted
        if cached is not None and cached.training_.get("sweep_study_key") == study_key:
            return cached
    fitted = train_study_hmm(study, log=log)
    hmm = fitted.replace(training={**fitted.training_, "sweep_study_key": study_key})
    if cache is not None:
        atomic_write_text(cache, hmm.to_json())
    return hmm


def prepare_closed_loop(
    spec: SweepSpec, *, out: str | Path | None = None, log: Callable[[str], None] | None = None
) -> tuple[dict[str, Any], dict[str, Any], int, list[int]]:
    """Base (for the hashes), task context, trials per point and task order of a closed-loop
    sweep.

    The order sorts trials by start error (similar errors take similar times), so a lockstep
    batch wastes few frames on rows that have already ended; results do not depend on it.

    The study's HMM is fitted once and kept as ``<out>/study_hmm.json`` (refitted when the
    study changes); start poses are sampled here once for all trials, since every point uses
    the same ones.

    Raises:
        SweepError: the study or the model cannot be loaded, the model's states are not the
            study's configurations, or the study's trials cannot be prepared (names the sweep
            file or the study file).
    """
    if spec.study is None:
        raise SweepError(f"{spec.path}: a closed-loop sweep needs [sweep] study")
    try:
        study = load_study(spec.study)
        conf = study.grasp_configurations()
    except DatasetError as exc:
        raise SweepError(f"{spec.path}: [sweep] study {spec.study!r}: {exc}") from exc
    if spec.model is not None:
        try:
            hmm = GaussianHMM.load(spec.model)
        except ModelError as exc:
            raise SweepError(f"{spec.path}: [sweep] model {spec.model!r}: {exc}") from exc
    else:
        hmm = cached_study_hmm(study, out, log)
    if hmm.names != conf.names:
        raise SweepError(
            f"{spec.path}: the model's states {list(hmm.names)} are not the study's "
            f"configurations {list(conf.names)}"
        )
    n = spec.trials_per_point
    tasks = sweep_tasks(study)
    targets = [tasks[i % spec.trials_per_subject % len(tasks)][0] for i in range(n)]
    changes = [tasks[i % spec.trials_per_subject % len(tasks)][1] for i in range(n)]
    max_duration_s = spec.max_duration_s or study.max_duration_s
    if log:
        log(f"sweep: sampling start poses of {n} trials")
    q0, start_error = sweep_start_poses(study, conf, spec.seed, list(range(n)), targets)
    base = {
        "kind": "closed-loop",
        "seed": spec.seed,
        "study": study.to_dict(),
        "hmm": hmm.sha256(),
        "trials_per_subject": spec.trials_per_subject,
        "max_duration_s": max_duration_s,
        "code": code_fingerprint("closed-loop"),
    }
    context = {
        "kind": "closed-loop",
        "seed": spec.seed,
        "study": study_ref(study),
        "hmm_json": hmm.to_json(),
        "trials_per_subject": spec.trials_per_subject,
        "max_duration_s": max_duration_s,
        "targets": targets,
        "changes": changes,
        "q0": q0.tolist(),
    }
    order = sorted(range(n), key=lambda i: (float(start_error[i]), i))
    return base, context, n, order


def _study_key(study: Study) -> str:
    """What the fitted HMM depends on: the study and the code that simulates its trials."""
    doc = {"study": study.to_dict(), "code": code_fingerprint("closed-loop")}
    return hashlib.sha256(canonical_json(doc).encode("utf-8")).hexdigest()


def run_closed_loop_task(context: Mapping[str, Any], task: Task) -> pa.Table:
    """Run one task's trials assisted and unassisted in one lockstep batch; one row each."""
    study, conf = task_study(context["study"])
    seed = int(context["seed"])
    tps = int(context["trials_per_subject"])
    max_duration_s = float(context["max_duration_s"])
    params = task.point.params
    hmm = hmm_for_point(parse_hmm(context["hmm_json"]), params)
    engine = Engine(
        hmm, conf, engine_config(params, rate_hz=study.control_hz, max_duration_s=max_duration_s)
    )
    idx = list(task.trials)
    B = len(idx)
    subj_index = [i // tps for i in idx]
    n_subjects = max(subj_index) + 1
    subjects = [_subject(seed, k, task.point.population) for k in range(n_subjects)]
    targets = [int(context["targets"][i]) for i in idx]
    changes = [int(context["changes"][i]) for i in idx]
    ids = [f"S{s + 1:02d}-sweep-{i % tps:03d}" for s, i in zip(subj_index, idx, strict=True)]
    rows_in: dict[str, tuple[int, int, int, bool, int]] = {}
    q0: dict[str, np.ndarray] = {}
    for assist in (True, False):  # the assisted runs, then their unassisted twins
        for b, i in enumerate(idx):
            tid = f"{ids[b]}-{'assisted' if assist else 'unassisted'}"
            rows_in[tid] = (i, targets[b], changes[b], assist, subj_index[b])
            q0[tid] = np.asarray(context["q0"][i], dtype=np.float64)
    results = _run(
        engine,
        study,
        conf,
        seed=seed,
        rows=rows_in,
        subjects=subjects,
        q0=q0,
        max_duration_s=max_duration_s,
    )
    names = conf.names
    rows: list[dict[str, Any]] = []
    for b, i in enumerate(idx):
        a, u = results[b], results[B + b]
        row: dict[str, Any] = {
            "point_hash": task.point.hash,
            "trial": i,
            "kind": "closed-loop",
            "trial_id": ids[b],
            "subject": subj_index[b],
            "seed": seed,
            "task": task_name(names, targets[b], changes[b]),
        }
        bad = [r for r in (a, u) if r.status != "ok"]
        if bad:
            row.update(status="failed", error="; ".join(str(r.error) for r in bad))
            rows.append(row)
            continue
        changes_at = [(t, names.index(g)) for t, e, g in a.events if e == "intention_change"]
        target = target_per_frame(a.n_frames, study.control_hz, targets[b], changes_at)
        row.update(
            status="ok",
            completed_assisted=bool(a.completed),
            duration_assisted_s=float(a.duration_s),
            completed_unassisted=bool(u.completed),
            duration_unassisted_s=float(u.duration_s),
            saving=1.0 - a.duration_s / u.duration_s,
            n_frames=a.n_frames,
            **closed_loop_metrics(a.frames, target, conf.desired_rotations, study.control_hz),
        )
        rows.append(row)
    return rows_table(rows)
