"""Global sensitivity analysis of the synthetic study: how much of a result is the operator model.

A prior file (TOML, ``sweeps/specs/sensitivity*.toml``) names, for every uncertain quantity the
closed-loop study rests on, a prior distribution, its range and its source (DESIGN §8):

- ``[prior.subject.<field>]``: the *centre* of the population distribution of a subject
  parameter of ``datasets.operator.params`` (delays, reaction times, the submovement law, peak
  speed, noise, mapping error, gain adaptation, clutch and key timings). A sample moving the
  centre from c0 to c multiplies every simulated subject's drawn value by c / c0, so subjects
  keep their relative spread (``datasets.operator.params.POPULATION_CENTRES``);
- ``[prior.settings.<field>]``: a field of ``datasets.operator.model.OperatorSettings``;
- ``[prior.study.<field>]``: the study's ``tolerance_deg`` and ``dwell_s`` (the completion
  estimand) and ``home_spread_max_deg`` (the upper end of the start-pose spread);
- ``[prior.arm.qdot_max]``: the WMRA's joint-rate clamp (``EngineConfig.wmra_qdot_max``).

Distributions: ``uniform`` and ``loguniform`` (for scale parameters spanning a factor of several)
on ``[low, high]``. SALib draws the design in the unit hypercube (Morris trajectories by
default, Saltelli's Sobol sequence on request) and each coordinate is mapped through its
prior's inverse CDF; the indices are computed by SALib on the unit coordinates.

Every sample is one replicate of the study's comparison phase: ``subjects`` simulated subjects
(drawn from the subject stream of the analysis seed, the same subjects in every sample: common
random numbers), each with ``pairs_per_task`` pairs of (unassisted, assisted) trials per task,
the two members of a pair sharing start pose and operator streams (as ``preshape synth`` does,
``datasets.study``). Start poses are the study's random kind (``datasets.startposes``). The
online system is the study's: the HMM ``preshape synth`` fits on the study's own training
trials (fitted once, cached in the output folder): a sample changes the people who use the
system, not the system. Each pair is one row of the sweep results dataset
(``sweeps.results.RESULTS``, ``kind = "sensitivity"``, the sample's hash as ``point_hash``, the
pair index as ``trial``), so the runs reuse the sweep machinery: Dask ``LocalCluster`` or a
scheduler address, resumable by (point, trial) keys, failures recorded, results independent of
executor and worker count. In these rows the detection columns are of the *unassisted* run
(the paper's Fig. 6 protocol: the online system watching an unassisted operator), counted from
the trial start in direct tasks and from the change in change tasks (``analysis.detection``).

Per sample (:func:`sample_outputs`): ``saving_<task>`` (the paper's estimand on the sample's
trials: per subject (mean unassisted − mean assisted) / mean unassisted, mean over subjects),
``saving_overall`` (unweighted mean of the tasks), the paired versions ``saving_paired_*``,
``detection_median_<part>`` (median frames to detection over the unassisted direct runs of the
part, never-detected ranked last and a median among them set to the time-out's frame count)
and ``change_latency_median`` (frames from the change to detection of the new target, same
rule).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

from preshape.analysis.detection import censored_quantiles, detect
from preshape.datasets.errors import DatasetError
from preshape.datasets.operator.model import OperatorSettings
from preshape.datasets.operator.params import (
    POPULATION_CENTRES,
    SubjectParams,
    draw_subject,
    subject_rng,
)
from preshape.datasets.study import Study, load_study
from preshape.datasets.synth import (
    OperatorFactory,
    operator_settings,
)
from preshape.executors import DASK
from preshape.model.hmm import GaussianHMM
from preshape.replay.engine import Engine
from preshape.replay.types import ClosedLoopTrial, EngineConfig, TrialResult, config_problem
from preshape.sweeps.closed_loop import (
    cached_study_hmm,
    study_ref,
    sweep_start_poses,
    task_name,
    task_study,
)
from preshape.sweeps.errors import SweepError
from preshape.sweeps.execute import ExecSummary, execute
from preshape.sweeps.metrics import closed_loop_metrics, target_per_frame
from preshape.sweeps.points import Point, point_hash
from preshape.sweeps.results import done_keys, drop_failed, load_results, rows_table, write_manifest
from preshape.sweeps.spec import check_limit, check_name, read_spec_text
from preshape.sweeps.tasks import Task, plan_tasks

__all__ = [
    "DISTRIBUTIONS",
    "GROUPS",
    "METHODS",
    "Prior",
    "SensitivityPlan",
    "SensitivitySpec",
    "load_sensitivity",
    "plan_sensitivity",
    "run_sensitivity",
    "run_sensitivity_task",
    "sample_outputs",
    "sample_table",
    "task_list",
]

METHODS = ("morris", "sobol")
DISTRIBUTIONS = ("uniform", "loguniform")
GROUPS = ("subject", "settings", "study", "arm")
#: the study fields a prior may set
STUDY_FIELDS = ("tolerance_deg", "dwell_s", "home_spread_max_deg")
#: OperatorSettings fields a prior may set (numbers only)
SETTINGS_FIELDS = tuple(
    f.name
    for f in dataclasses.fields(OperatorSettings)
    if f.name not in ("rate_hz", "tolerance_rad", "dwell_s", "max_duration_s", "master_to_wmra")
    and f.type in ("float", float)
)
#: runs per lockstep batch of a sample: all of them (one batch of 120 runs cost half the CPU of
#: five of 24 in a measurement: the time-outs keep every batch they are in running); results do
#: not depend on it
CHUNK = 240
#: subject parameters that are shares and must stay below these bounds after scaling
_SUBJECT_CAPS = {"primary_gain": 0.99, "gain_adaptation": 1.0}


@dataclass(frozen=True)
class Prior:
    """One uncertain quantity.

    Attributes:
        group: ``subject`` | ``settings`` | ``study`` | ``arm``.
        field: the field's name in its group.
        dist: ``uniform`` or ``loguniform``.
        low: lower end of the range.
        high: upper end of the range.
        source: where the range comes from (a citation, or "assumption: ...").
    """

    group: str
    field: str
    dist: str
    low: float
    high: float
    source: str

    @property
    def name(self) -> str:
        """``group.field`` (a column of ``samples.parquet``)."""
        return f"{self.group}.{self.field}"

    def value(self, u: np.ndarray) -> np.ndarray:
        """The prior's inverse CDF at unit coordinates ``u``."""
        u = np.asarray(u, dtype=np.float64)
        if self.dist == "loguniform":
            return np.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low)))
        return self.low + u * (self.high - self.low)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (``summary.json``, the manifest)."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class SensitivitySpec:
    """A prior file (module docstring).

    Attributes:
        name: output folder name under ``reports/sensitivity``.
        study: the study (name in ``datasets/studies`` or path).
        method: ``morris`` (screening, default) or ``sobol``.
        trajectories: Morris trajectories r (the design has r × (k + 1) samples).
        levels: Morris grid levels.
        sobol_base: Saltelli's N (a power of 2; the design has N × (k + 2) samples).
        seed: the design's and the simulated subjects' seed.
        subjects: simulated subjects per sample.
        pairs_per_task: (unassisted, assisted) pairs per subject and task.
        max_duration_s: the trials' time-out (default: the study's).
        confidence: confidence level of the indices' intervals.
        resamples: bootstrap resamples for the intervals.
        priors: every prior, in file order.
        fixed: quantities held fixed, name → source (documented, not sampled).
        path: the file.
    """

    name: str
    study: str
    method: str
    trajectories: int
    levels: int
    sobol_base: int
    seed: int
    subjects: int
    pairs_per_task: int
    max_duration_s: float | None
    confidence: float
    resamples: int
    priors: tuple[Prior, ...]
    fixed: Mapping[str, str]
    path: Path

    def with_method(self, method: str) -> SensitivitySpec:
        """The same priors with another method."""
        if method not in METHODS:
            raise SweepError(f"method: expected one of {list(METHODS)}, got {method!r}")
        return dataclasses.replace(self, method=method)

    def problem(self) -> dict[str, Any]:
        """SALib's problem on the unit hypercube (the priors map the unit coordinates)."""
        return {
            "num_vars": len(self.priors),
            "names": [p.name for p in self.priors],
            "bounds": [[0.0, 1.0]] * len(self.priors),
        }

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (``sweep.json`` and ``summary.json``)."""
        return {
            "name": self.name,
            "study": self.study,
            "method": self.method,
            "trajectories": self.trajectories,
            "levels": self.levels,
            "sobol_base": self.sobol_base,
            "seed": self.seed,
            "subjects": self.subjects,
            "pairs_per_task": self.pairs_per_task,
            "max_duration_s": self.max_duration_s,
            "confidence": self.confidence,
            "resamples": self.resamples,
            "priors": [p.to_dict() for p in self.priors],
            "fixed": dict(self.fixed),
            "file": str(self.path),
        }


def _get(table: Mapping[str, Any], key: str, kind: type, where: str, default: Any = None) -> Any:
    if key not in table:
        if default is None:
            raise SweepError(f"{where}.{key}: missing")
        return default
    v = table[key]
    ok = isinstance(v, kind) and not (kind in (int, float) and isinstance(v, bool))
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v, ok = float(v), True
    if not ok:
        raise SweepError(f"{where}.{key}: expected {kind.__name__}, got {v!r}")
    return v


def load_sensitivity(path: str | Path) -> SensitivitySpec:
    """Read and validate a prior file.

    The file is held to the sweep files' rules (``sweeps.spec``): a regular file of at most
    1 MiB, a name that is one safe path component, the same size limits (samples, subjects,
    pairs, trials, resamples) and replay's own checks of the engine parameters it sets
    (``max_duration_s``, ``arm.qdot_max``), all checked here, before anything is planned.

    Raises:
        SweepError: unreadable TOML, a missing / unknown / malformed key, or a value above a
            limit or outside replay's range (named with the file and the table).
    """
    path = Path(path)
    try:
        data = tomllib.loads(read_spec_text(path, "prior file"))
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML ({exc})") from None
    unknown = sorted(set(data) - {"sensitivity", "prior", "fixed"})
    if unknown:
        raise SweepError(f"{path}: unknown table(s) {unknown}")
    top = data.get("sensitivity")
    if not isinstance(top, dict):
        raise SweepError(f"{path}: missing [sensitivity]")
    where = f"{path}[sensitivity]"
    allowed = {
        "name", "study", "method", "trajectories", "levels", "sobol_base", "seed", "subjects",
        "pairs_per_task", "max_duration_s", "confidence", "resamples",
    }  # fmt: skip
    extra = sorted(set(top) - allowed)
    if extra:
        raise SweepError(f"{where}: unknown key(s) {extra}")
    method = _get(top, "method", str, where, "morris")
    if method not in METHODS:
        raise SweepError(f"{where}.method: expected one of {list(METHODS)}, got {method!r}")
    ints = {
        k: _get(top, k, int, where, d)
        for k, d in (("trajectories", 4), ("levels", 4), ("sobol_base", 16), ("subjects", 5),
                     ("pairs_per_task", 3), ("resamples", 200))
    }  # fmt: skip
    for k, v in ints.items():
        if v < 1:
            raise SweepError(f"{where}.{k}: expected >= 1, got {v}")
    if ints["levels"] < 2 or ints["levels"] % 2:
        raise SweepError(f"{where}.levels: expected an even number >= 2, got {ints['levels']}")
    if ints["sobol_base"] & (ints["sobol_base"] - 1):
        raise SweepError(f"{where}.sobol_base: expected a power of 2, got {ints['sobol_base']}")
    seed = _get(top, "seed", int, where)
    if not 0 <= seed < 2**63:
        raise SweepError(f"{where}.seed: expected 0 <= seed < 2**63, got {seed}")
    confidence = _get(top, "confidence", float, where, 0.95)
    if not 0.0 < confidence < 1.0:
        raise SweepError(f"{where}.confidence: expected in (0, 1), got {confidence}")
    max_d = top.get("max_duration_s")
    if max_d is not None:
        max_d = _get(top, "max_duration_s", float, where)
        problem = config_problem("max_duration_s", max_d)  # replay's own rule
        if problem:
            raise SweepError(f"{where}.max_duration_s: {problem}")
    name = _get(top, "name", str, where)
    # the name becomes data/sensitivity/<name> and reports/sensitivity/<name>
    check_name(name, path, "[sensitivity] name")
    check_limit(
        path, f"[sensitivity] subjects = {ints['subjects']}", ints["subjects"], "MAX_SUBJECTS"
    )
    check_limit(
        path,
        f"[sensitivity] pairs_per_task = {ints['pairs_per_task']}",
        ints["pairs_per_task"],
        "MAX_SUBJECTS",
    )
    check_limit(
        path, f"[sensitivity] resamples = {ints['resamples']}", ints["resamples"], "MAX_RESAMPLES"
    )
    priors: list[Prior] = []
    groups = data.get("prior", {})
    if not isinstance(groups, dict) or not groups:
        raise SweepError(f"{path}: no [prior.<group>.<field>] tables")
    for group, fields in groups.items():
        gw = f"{path}[prior.{group}]"
        if group not in GROUPS:
            raise SweepError(f"{gw}: unknown group; expected one of {list(GROUPS)}")
        if not isinstance(fields, dict):
            raise SweepError(f"{gw}: expected tables [prior.{group}.<field>]")
        for field_name, body in fields.items():
            fw = f"{path}[prior.{group}.{field_name}]"
            _check_field(group, field_name, fw)
            if not isinstance(body, dict):
                raise SweepError(f"{fw}: expected a table with dist, low, high, source")
            extra = sorted(set(body) - {"dist", "low", "high", "source"})
            if extra:
                raise SweepError(f"{fw}: unknown key(s) {extra}")
            dist = _get(body, "dist", str, fw, "uniform")
            if dist not in DISTRIBUTIONS:
                raise SweepError(f"{fw}.dist: expected one of {list(DISTRIBUTIONS)}, got {dist!r}")
            low, high = _get(body, "low", float, fw), _get(body, "high", float, fw)
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise SweepError(f"{fw}: expected finite low < high, got [{low}, {high}]")
            if low <= 0 and (dist == "loguniform" or group in ("subject", "arm")):
                raise SweepError(f"{fw}.low: expected > 0, got {low}")
            source = _get(body, "source", str, fw)
            if not source.strip():
                raise SweepError(f"{fw}.source: every prior names its source (or 'assumption')")
            _check_engine_range(group, field_name, low, high, fw)
            priors.append(Prior(group, field_name, dist, low, high, source))
    fixed = data.get("fixed", {})
    if not isinstance(fixed, dict) or any(not isinstance(v, str) for v in fixed.values()):
        raise SweepError(f'{path}[fixed]: expected name = "source" strings')
    for method_name in METHODS:  # --method may choose either design: both are bounded
        n = design_size(method_name, ints["trajectories"], ints["sobol_base"], len(priors))
        check_limit(path, f"[sensitivity] the {method_name} design = {n} samples", n, "MAX_POINTS")
        trials = n * ints["subjects"] * ints["pairs_per_task"] * 2
        check_limit(
            path,
            f"{n} {method_name} samples x {ints['subjects']} subjects x "
            f"{ints['pairs_per_task']} pairs x 2 = {trials} trials per task",
            trials,
            "MAX_TRIALS",
        )
    return SensitivitySpec(
        name=name,
        study=_get(top, "study", str, where),
        method=method,
        trajectories=ints["trajectories"],
        levels=ints["levels"],
        sobol_base=ints["sobol_base"],
        seed=seed,
        subjects=ints["subjects"],
        pairs_per_task=ints["pairs_per_task"],
        max_duration_s=max_d,
        confidence=confidence,
        resamples=ints["resamples"],
        priors=tuple(priors),
        fixed=dict(fixed),
        path=path,
    )


def design_size(method: str, trajectories: int, sobol_base: int, k: int) -> int:
    """Samples of a design over ``k`` priors: Morris r × (k + 1), Saltelli N × (k + 2)."""
    return trajectories * (k + 1) if method == "morris" else sobol_base * (k + 2)


#: the prior groups whose field is an EngineConfig field, checked by replay's own rule
_ENGINE_PRIORS = {("arm", "qdot_max"): "wmra_qdot_max"}


def _check_engine_range(group: str, name: str, low: float, high: float, where: str) -> None:
    """Refuse a prior range that reaches values replay refuses (both ends checked)."""
    engine_field = _ENGINE_PRIORS.get((group, name))
    if engine_field is None:
        return
    for end, value in (("low", low), ("high", high)):
        problem = config_problem(engine_field, value)
        if problem:
            raise SweepError(f"{where}.{end}: {problem} (EngineConfig.{engine_field})")


def _check_field(group: str, name: str, where: str) -> None:
    valid: Sequence[str] = {
        "subject": tuple(POPULATION_CENTRES),
        "settings": SETTINGS_FIELDS,
        "study": STUDY_FIELDS,
        "arm": ("qdot_max",),
    }[group]
    if name not in valid:
        raise SweepError(f"{where}: unknown field {name!r}; expected one of {sorted(valid)}")


# ---- the design ------------------------------------------------------------------------------


def unit_design(spec: SensitivitySpec) -> np.ndarray:
    """SALib's design on the unit hypercube: (n_samples, k)."""
    problem = spec.problem()
    if spec.method == "morris":
        from SALib.sample import morris as morris_sample

        X = morris_sample.sample(
            problem, spec.trajectories, num_levels=spec.levels, seed=spec.seed % 2**32
        )
    else:
        from SALib.sample import sobol as sobol_sample

        X = sobol_sample.sample(
            problem, spec.sobol_base, calc_second_order=False, seed=spec.seed % 2**32
        )
    return np.ascontiguousarray(X, dtype=np.float64)


def task_list(names: Sequence[str], with_changes: bool) -> list[tuple[int, int]]:
    """The study's tasks as (target, change_to or −1): the direct ones, then the changes to the
    next configuration (the study's own rule, ``datasets.study``)."""
    n = len(names)
    tasks = [(k, -1) for k in range(n)]
    if with_changes:
        tasks += [(k, (k + 1) % n) for k in range(n)]
    return tasks


@dataclass(frozen=True)
class SensitivityPlan:
    """A prepared analysis: the design, its points and what every task receives.

    Attributes:
        spec: the prior file.
        unit: (n, k) the design on the unit hypercube.
        values: (n, k) the parameter values of every sample.
        points: one point per sample (its hash keys its result rows).
        pairs_per_sample: rows per sample.
        tasks: task names, in the study's order.
        names: configuration names.
        context: what every Dask task receives (JSON-like).
        base: what the samples' hashes include besides their values.
    """

    spec: SensitivitySpec
    unit: np.ndarray
    values: np.ndarray
    points: list[Point]
    pairs_per_sample: int
    tasks: list[str]
    names: tuple[str, ...]
    context: Mapping[str, Any]
    base: Mapping[str, Any]

    def manifest(self) -> dict[str, Any]:
        """The content of ``sweep.json`` (the sweep tools read it as a sweep's)."""
        return {
            "name": self.spec.name,
            "kind": "sensitivity",
            "sensitivity": self.spec.to_dict(),
            "base": dict(self.base),
            "trials_per_point": self.pairs_per_sample,
        }


def plan_sensitivity(
    spec: SensitivitySpec,
    *,
    out: str | Path | None = None,
    log: Callable[[str], None] | None = None,
) -> SensitivityPlan:
    """The design, its sample points and the task context (the HMM is fitted here, once).

    Raises:
        SweepError: the study cannot be loaded or its HMM fitted.
    """
    try:
        study = load_study(spec.study)
        conf = study.grasp_configurations()
    except DatasetError as exc:
        raise SweepError(f"{spec.path}: [sensitivity] study {spec.study!r}: {exc}") from exc
    n_tasks = len(task_list(conf.names, study.compare_changes > 0))
    n = design_size(spec.method, spec.trajectories, spec.sobol_base, len(spec.priors))
    trials = n * spec.subjects * n_tasks * spec.pairs_per_task * 2
    check_limit(
        spec.path,
        f"{n} samples x {spec.subjects} subjects x {n_tasks} tasks x {spec.pairs_per_task} "
        f"pairs x 2 = {trials} trials",
        trials,
        "MAX_TRIALS",
    )
    hmm = cached_study_hmm(study, out, log)
    unit = unit_design(spec)
    values = np.column_stack([p.value(unit[:, j]) for j, p in enumerate(spec.priors)])
    names = tuple(conf.names)
    tasks = task_list(names, study.compare_changes > 0)
    max_d = spec.max_duration_s or study.max_duration_s
    base = {
        "kind": "sensitivity",
        "seed": spec.seed,
        "study": study.to_dict(),
        "hmm": hmm.sha256(),
        "subjects": spec.subjects,
        "pairs_per_task": spec.pairs_per_task,
        "max_duration_s": max_d,
    }
    points = [
        Point(
            i,
            {p.name: float(values[i, j]) for j, p in enumerate(spec.priors)},
            {},
            point_hash({p.name: float(values[i, j]) for j, p in enumerate(spec.priors)}, {}, base),
        )
        for i in range(values.shape[0])
    ]
    context = {
        "kind": "sensitivity",
        "seed": spec.seed,
        "study": study_ref(study),
        "hmm_json": hmm.to_json(),
        "subjects": spec.subjects,
        "pairs_per_task": spec.pairs_per_task,
        "max_duration_s": max_d,
        "tasks": tasks,
    }
    return SensitivityPlan(
        spec=spec,
        unit=unit,
        values=values,
        points=points,
        pairs_per_sample=spec.subjects * len(tasks) * spec.pairs_per_task,
        tasks=[task_name(names, t, c) for t, c in tasks],
        names=names,
        context=context,
        base=base,
    )


def run_sensitivity(
    plan: SensitivityPlan,
    out: str | Path,
    *,
    executor: str | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    stop_after: int | None = None,
    retry_failed: bool = False,
    progress: bool = True,
) -> ExecSummary:
    """Run (or resume) every sample's trials into ``out`` (the sweep results layout; the
    executor: as :func:`preshape.sweeps.runner.run_sweep`)."""
    write_manifest(out, plan.manifest(), [p.to_dict() for p in plan.points])
    if retry_failed:
        drop_failed(out)
    tasks = plan_tasks(plan.points, plan.pairs_per_sample, done_keys(out), plan.pairs_per_sample)
    return execute(
        tasks,
        run_sensitivity_task,
        plan.context,
        out,
        executor=executor,
        default=DASK,
        workers=workers,
        scheduler=scheduler,
        stop_after=stop_after,
        progress=progress,
        name=f"sensitivity {plan.spec.name}",
    )


# ---- one sample (runs on a worker) -----------------------------------------------------------


@functools.lru_cache(maxsize=4)
def _hmm(text: str) -> GaussianHMM:
    return GaussianHMM.from_json(text.encode("utf-8"), source="sensitivity context")


def _subjects(seed: int, n: int, params: Mapping[str, float]) -> list[SubjectParams]:
    """The simulated subjects of a sample: drawn from the seed's subject streams, each subject
    parameter scaled by (the sample's centre) / (the population's centre)."""
    out = []
    for s in range(n):
        subject = draw_subject(subject_rng(seed, s))
        changes: dict[str, float] = {}
        for key, value in params.items():
            group, _, name = key.partition(".")
            if group != "subject":
                continue
            scaled = getattr(subject, name) * float(value) / POPULATION_CENTRES[name]
            changes[name] = min(scaled, _SUBJECT_CAPS.get(name, math.inf))
        out.append(dataclasses.replace(subject, **changes))
    return out


def _sample_study(study: Study, params: Mapping[str, float]) -> Study:
    tol = params.get("study.tolerance_deg", study.tolerance_deg)
    dwell = params.get("study.dwell_s", study.dwell_s)
    spread_hi = params.get("study.home_spread_max_deg", study.home_spread_deg[1])
    return dataclasses.replace(
        study,
        tolerance_deg=float(tol),
        dwell_s=float(dwell),
        home_spread_deg=(study.home_spread_deg[0], float(spread_hi)),
    )


def _settings(study: Study, params: Mapping[str, float], max_duration_s: float) -> OperatorSettings:
    base = dataclasses.replace(operator_settings(study), max_duration_s=max_duration_s)
    changes: dict[str, Any] = {
        key.partition(".")[2]: float(v) for key, v in params.items() if key.startswith("settings.")
    }
    return dataclasses.replace(base, **changes) if changes else base


def _detection(result: TrialResult, names: Sequence[str], target: int) -> tuple[int | None, bool]:
    """Frames to detection of an unassisted run (``analysis.detection``'s rule): from the start
    of a direct task, from the change of a change task; (frames, censored)."""
    intention = np.asarray(result.frames["intention"])
    if intention.size == 0:
        return None, True
    change = [(t, g) for t, e, g in result.events if e == "intention_change"]
    final = target
    start = 0
    if change:
        after = np.flatnonzero(np.asarray(result.frames["t_s"]) >= change[0][0])
        if after.size == 0:
            return None, True
        start = int(after[0])
        final = list(names).index(change[0][1])
    d = detect(intention[start:], final)
    return d.frames_to_detection, d.censored


def run_sensitivity_task(context: Mapping[str, Any], task: Task) -> pa.Table:
    """Run one sample's pairs (the task's trials) and return one results row per pair."""
    study0, conf = task_study(str(context["study"]))
    params = dict(task.point.params)
    study = _sample_study(study0, params)
    seed = int(context["seed"])
    max_d = float(context["max_duration_s"])
    n_subjects = int(context["subjects"])
    per_task = int(context["pairs_per_task"])
    tasks = [tuple(t) for t in context["tasks"]]
    names = list(conf.names)
    subjects = _subjects(seed, n_subjects, params)
    pairs = list(task.trials)
    # pair p: subject p // (tasks × per_task), task (p // per_task) % tasks, repetition
    subj = [p // (len(tasks) * per_task) for p in pairs]
    kinds = [tasks[(p // per_task) % len(tasks)] for p in pairs]
    # the start poses of ``preshape synth`` and of a sweep (one function): pair p starts where
    # the study's pair with stream index p starts for this seed (and the sample's spread)
    try:
        q0, err = sweep_start_poses(study, conf, seed, pairs, [int(k[0]) for k in kinds])
    except SweepError as exc:
        raise SweepError(f"sample {task.point.index}: start poses: {exc}") from exc
    qdot = float(params.get("arm.qdot_max", EngineConfig().wmra_qdot_max))
    engine = Engine(
        _hmm(str(context["hmm_json"])),
        conf,
        EngineConfig(rate_hz=study.control_hz, max_duration_s=max_d, wmra_qdot_max=qdot),
    )
    settings = _settings(study, params, max_d)
    rows_in: dict[str, tuple[int, int, int, bool, int]] = {}
    q0_by: dict[str, np.ndarray] = {}
    for b, p in enumerate(pairs):
        for assist in (False, True):
            tid = f"pair-{p:05d}-{'assisted' if assist else 'unassisted'}"
            rows_in[tid] = (p, int(kinds[b][0]), int(kinds[b][1]), assist, subj[b])
            q0_by[tid] = q0[b]
    factory = OperatorFactory(
        seed=seed,
        rows=rows_in,
        subjects=tuple(subjects),
        change_fraction=study.change_fraction_removed,
        desired_rotations=np.array(conf.desired_rotations),
        names=tuple(names),
        settings=settings,
    )
    # lockstep batches of similar start error (a batch runs until its slowest trial ends);
    # a trial's numbers do not depend on its batch
    order = sorted(rows_in, key=lambda tid: (float(err[pairs.index(rows_in[tid][0])]), tid))
    results: dict[str, TrialResult] = {}
    for start in range(0, len(order), CHUNK):
        ids = order[start : start + CHUNK]
        trials = [
            ClosedLoopTrial(
                trial_id=tid,
                trial_index=rows_in[tid][0],
                seed=seed,
                q0=q0_by[tid],
                assist_available=rows_in[tid][3],
                max_duration_s=max_d,
            )
            for tid in ids
        ]
        for r in engine.run_closed_loop(trials, factory(trials)):
            results[r.trial_id] = r
    rows: list[dict[str, Any]] = []
    for b, p in enumerate(pairs):
        target, change = int(kinds[b][0]), int(kinds[b][1])
        u = results[f"pair-{p:05d}-unassisted"]
        a = results[f"pair-{p:05d}-assisted"]
        row: dict[str, Any] = {
            "point_hash": task.point.hash,
            "trial": p,
            "kind": "sensitivity",
            "trial_id": f"S{subj[b] + 1:02d}-pair-{p:05d}",
            "subject": subj[b],
            "seed": seed,
            "task": task_name(names, target, change),
        }
        bad = [r for r in (u, a) if r.status != "ok"]
        if bad:
            row.update(status="failed", error="; ".join(str(r.error) for r in bad))
            rows.append(row)
            continue
        changes_at = [(t, names.index(g)) for t, e, g in a.events if e == "intention_change"]
        goal = target_per_frame(a.n_frames, study.control_hz, target, changes_at)
        metrics = closed_loop_metrics(a.frames, goal, conf.desired_rotations, study.control_hz)
        frames, censored = _detection(u, names, target)
        metrics.update(frames_to_detection=None if censored else frames, detected=not censored)
        row.update(
            status="ok",
            completed_assisted=bool(a.completed),
            duration_assisted_s=float(a.duration_s),
            completed_unassisted=bool(u.completed),
            duration_unassisted_s=float(u.duration_s),
            saving=1.0 - a.duration_s / u.duration_s,
            n_frames=int(u.n_frames),
            **metrics,
        )
        rows.append(row)
    return rows_table(rows)


# ---- per-sample outputs ----------------------------------------------------------------------


def _censored_median(frames: pd.Series, detected: pd.Series, cap: float) -> float:
    values = frames.to_numpy(float, na_value=np.nan)
    cens = ~detected.to_numpy(bool)
    med = censored_quantiles(np.where(cens, cap, values), cens, (0.5,))[0]
    return cap if med is None else float(med)


def sample_outputs(
    rows: pd.DataFrame, tasks: Sequence[str], names: Sequence[str], cap_frames: float
) -> dict[str, float]:
    """The outputs of one sample from its pair rows (module docstring); NaN where undefined."""
    ok = rows[rows["status"] == "ok"]
    out: dict[str, float] = {}
    unpaired, paired = [], []
    for task in tasks:
        g = ok[ok["task"] == task]
        per_subject = g.groupby("subject").agg(
            u=("duration_unassisted_s", "mean"),
            a=("duration_assisted_s", "mean"),
            p=("saving", "mean"),
        )
        s = float(((per_subject["u"] - per_subject["a"]) / per_subject["u"]).mean())
        sp = float(per_subject["p"].mean())
        out[f"saving_{task}"] = s
        out[f"saving_paired_{task}"] = sp
        unpaired.append(s)
        paired.append(sp)
    out["saving_overall"] = float(np.mean(unpaired)) if unpaired else math.nan
    out["saving_paired_overall"] = float(np.mean(paired)) if paired else math.nan
    for part in names:
        g = ok[ok["task"] == part]
        out[f"detection_median_{part}"] = (
            _censored_median(g["frames_to_detection"], g["detected"], cap_frames)
            if len(g)
            else math.nan
        )
    change = ok[ok["task"].str.contains("_to_", regex=False)]
    out["change_latency_median"] = (
        _censored_median(change["frames_to_detection"], change["detected"], cap_frames)
        if len(change)
        else math.nan
    )
    n = len(ok)
    out["timeout_fraction"] = (
        float(((~ok["completed_assisted"]) | (~ok["completed_unassisted"])).sum()) / n
        if n
        else math.nan
    )
    out["failed_fraction"] = float((rows["status"] != "ok").mean()) if len(rows) else math.nan
    return out


def sample_table(plan: SensitivityPlan, out: str | Path) -> pd.DataFrame:
    """``samples.parquet``: one row per sample, its parameters, then its outputs.

    Raises:
        SweepError: some sample has no result rows yet (run or resume the analysis first).
    """
    res = load_results(out, points=[p.hash for p in plan.points])
    by_point = dict(iter(res.groupby("point_hash", sort=False)))
    cap = float(plan.context["max_duration_s"]) * float(
        task_study(str(plan.context["study"]))[0].control_hz
    )
    records = []
    for point in plan.points:
        rows = by_point.get(point.hash)
        if rows is None or len(rows) < plan.pairs_per_sample:
            raise SweepError(
                f"{out}: sample {point.index} has {0 if rows is None else len(rows)} of "
                f"{plan.pairs_per_sample} result rows; run the analysis (it resumes) first"
            )
        record: dict[str, Any] = {"sample": point.index, "point_hash": point.hash}
        record |= dict(point.params)
        record |= sample_outputs(rows, plan.tasks, plan.names, cap)
        records.append(record)
    return pd.DataFrame(records)
