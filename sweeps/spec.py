"""Sweep files: the TOML that says what to sweep, read into frozen dataclasses and validated once.

A sweep file has a ``[sweep]`` table (what to run it on and how many simulated subjects and
trials per point) and either a ``[grid]`` (the Cartesian product of the listed values) or a
``[random]`` table (``samples`` points drawn from ranges or choices). Every swept name is one of
:data:`PARAMETERS` or ``population.<field>`` (a factor > 0 on that parameter of every
simulated subject, 1 being the study's population); anything else is an error that names the
file, the table and the key, so a typo never silently sweeps the default. Example::

    [sweep]
    name = "paper_neighbourhood"
    study = "paper"            # closed loop with synthetic operators; or tables = "data/..."
    subjects = 8
    trials_per_subject = 4
    seed = 7

    [grid]
    s_up = [1.5, 3.0, 5.0]
    s_down = [0.1, 0.2, 0.5]
    [grid.population]
    mapping_sd = [1.0, 2.0]    # twice the direction error
"""

from __future__ import annotations

import itertools
import math
import os
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from preshape.io import OutputPathError, safe_name
from preshape.replay.errors import ReplayError
from preshape.replay.types import EngineConfig, config_problem
from preshape.small_files import SmallFileError, read_small_text
from preshape.sweeps.errors import SweepError

__all__ = [
    "PAPER_SETTING",
    "PARAMETERS",
    "Parameter",
    "RandomRange",
    "SweepSpec",
    "check_limit",
    "check_name",
    "engine_problem",
    "limit",
    "load_sweep",
    "parse_sweep",
    "read_spec_text",
]

#: size limits checked when a sweep or a sensitivity file is read, the one place that states
#: them (the environment variable PRESHAPE_SWEEP_<NAME> overrides each): points (or samples)
#: of a run, subjects and trials per subject (or pairs per task), trials in all, bootstrap
#: resamples
MAX_POINTS = 100_000
MAX_SUBJECTS = 10_000
MAX_TRIALS = 10_000_000
MAX_RESAMPLES = 100_000
_LIMITS = {
    "MAX_POINTS": MAX_POINTS,
    "MAX_SUBJECTS": MAX_SUBJECTS,
    "MAX_TRIALS": MAX_TRIALS,
    "MAX_RESAMPLES": MAX_RESAMPLES,
}


@dataclass(frozen=True)
class Parameter:
    """One sweepable parameter of the online system.

    Attributes:
        name: the key in the sweep file (and the results' column name).
        kind: ``float``, ``int`` or ``str``.
        default: the paper's value (§III–IV), used where a sweep does not vary it.
        check: returns an error text for an invalid value, or ``""``.
        choices: the allowed values of a ``str`` parameter.
    """

    name: str
    kind: type
    default: float | int | str
    check: Callable[[Any], str]
    choices: tuple[str, ...] = ()


def _positive(v: float) -> str:
    return "" if v > 0 else f"value {v!r} must be > 0"


def _open_unit(v: float) -> str:
    return "" if 0 < v < 1 else f"value {v!r} must be strictly between 0 and 1"


def _always(_: Any) -> str:
    return ""


def _engine(name: str) -> Callable[[Any], str]:
    """The check of the engine parameter ``name``: replay's own (:func:`config_problem`)."""
    return lambda v: config_problem(name, v)


#: The parameters a sweep may vary, with the paper's values as defaults: s_up = 3, s_down = 0.2
#: (eq. 12), A_ii = 0.9 (eq. 6), a 100-frame majority window, online Viterbi. Every engine
#: parameter is checked by replay's own rule (``replay.types.config_problem``).
PARAMETERS: dict[str, Parameter] = {
    p.name: p
    for p in (
        Parameter("s_up", float, 3.0, _engine("s_up")),
        Parameter("s_down", float, 0.2, _engine("s_down")),
        Parameter("scaling_mode", str, "paper", _always, ("paper", "toward")),
        Parameter("transmat_diagonal", float, 0.9, _open_unit),
        Parameter("window", int, 100, _engine("window")),
        Parameter("rule", str, "majority", _always, ("majority", "mean")),
        Parameter("decoder", str, "viterbi", _always, ("viterbi", "filter")),
        Parameter("filter_threshold", float, 0.9, _engine("filter_threshold")),
    )
}
#: the swept parameters that are EngineConfig fields (checked together, point by point)
_ENGINE_FIELDS = ("s_up", "s_down", "scaling_mode", "window", "rule", "decoder", "filter_threshold")

#: The setting of the paper, marked on every figure of a sweep report.
PAPER_SETTING: dict[str, float | int | str] = {p.name: p.default for p in PARAMETERS.values()}

_SWEEP_KEYS = {
    "name",
    "study",
    "tables",
    "model",
    "subjects",
    "trials_per_subject",
    "seed",
    "batch_size",
    "max_duration_s",
    "sampling",
    "phases",
}


@dataclass(frozen=True)
class RandomRange:
    """A continuous (or integer) range sampled by a ``[random]`` sweep.

    Attributes:
        low: inclusive lower bound.
        high: inclusive upper bound for integers, exclusive for floats.
        log: sample uniformly in log space (both bounds must be > 0).
    """

    low: float
    high: float
    log: bool = False


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file.

    Attributes:
        path: the file it was read from (or ``"<string>"``).
        name: the sweep's name; results go to ``<out>/<name>`` and the report to
            ``reports/sweeps/<name>``.
        kind: ``closed-loop`` (a study with synthetic operators) or ``open-loop`` (ingested
            tables; a labelled counterfactual, the user could not react).
        study: study name or file for closed loop, else ``None``.
        tables: ingested tables directory for open loop, else ``None``.
        model: an HMM file whose means and covariances are used (required for open loop; for
            closed loop the study's training trials are simulated and fitted when absent).
        subjects: simulated subjects per point (closed loop).
        trials_per_subject: trials per simulated subject (closed loop).
        seed: the sweep's seed: trial ``i`` uses ``SeedSequence(seed, spawn_key=(i,))`` at every
            point, for assisted and unassisted runs alike (common random numbers).
        batch_size: trials per task, run in lockstep by the engine.
        max_duration_s: time-out of a closed-loop trial (``None``: the engine's default).
        sampling: ``grid`` or ``random``.
        samples: number of random points (random sampling only).
        phases: trial phases replayed in open loop.
        values: per swept parameter, its values (grid) or its choices / range (random).
    """

    path: str
    name: str
    kind: str
    study: str | None
    tables: str | None
    model: str | None
    subjects: int
    trials_per_subject: int
    seed: int
    batch_size: int
    max_duration_s: float | None
    sampling: str
    samples: int
    phases: tuple[str, ...]
    values: Mapping[str, tuple[Any, ...] | RandomRange] = field(default_factory=dict)

    @property
    def trials_per_point(self) -> int:
        """Closed loop: subjects × trials per subject (open loop: decided by the tables)."""
        return self.subjects * self.trials_per_subject

    def to_dict(self) -> dict[str, Any]:
        """The effective configuration, JSON-ready (written next to the results)."""
        values: dict[str, Any] = {}
        for k, v in self.values.items():
            values[k] = (
                {"low": v.low, "high": v.high, "log": v.log}
                if isinstance(v, RandomRange)
                else list(v)
            )
        return {
            "name": self.name,
            "kind": self.kind,
            "study": self.study,
            "tables": self.tables,
            "model": self.model,
            "subjects": self.subjects,
            "trials_per_subject": self.trials_per_subject,
            "seed": self.seed,
            "batch_size": self.batch_size,
            "max_duration_s": self.max_duration_s,
            "sampling": self.sampling,
            "samples": self.samples,
            "phases": list(self.phases),
            "values": values,
        }


def load_sweep(path: str | Path, *, population_fields: frozenset[str] | None = None) -> SweepSpec:
    """Read and validate a sweep file.

    Args:
        path: the TOML file.
        population_fields: the operator population's field names, which ``population.<field>``
            keys must be one of; ``None`` refuses every population override (the caller did
            not say which exist).

    Raises:
        SweepError: the file cannot be read or parsed, or a key or value is invalid; the
            message names the file, the table and the key.
    """
    p = Path(path)
    text = read_spec_text(p, "sweep file")
    return parse_sweep(text, path=str(p), default_name=p.stem, population_fields=population_fields)


def parse_sweep(
    text: str,
    *,
    path: str = "<string>",
    default_name: str = "sweep",
    population_fields: frozenset[str] | None = None,
) -> SweepSpec:
    """Validate the text of a sweep file (see :func:`load_sweep`)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML ({exc})") from exc
    unknown_tables = sorted(set(doc) - {"sweep", "grid", "random"})
    if unknown_tables:
        raise SweepError(
            f"{path}: unknown table(s) {unknown_tables}; expected [sweep] and [grid] or [random]"
        )
    sweep = doc.get("sweep")
    if not isinstance(sweep, dict):
        raise SweepError(f"{path}: missing the [sweep] table")
    unknown = sorted(set(sweep) - _SWEEP_KEYS)
    if unknown:
        raise SweepError(
            f"{path}: [sweep] has unknown key(s) {unknown}; expected some of {sorted(_SWEEP_KEYS)}"
        )

    name = _get(sweep, "name", str, default_name, path)
    # the name becomes <out>/<name> and reports/sweeps/<name>: one safe path component
    check_name(name, path, "[sweep] name")
    study = _get(sweep, "study", str, None, path)
    tables = _get(sweep, "tables", str, None, path)
    if (study is None) == (tables is None):
        raise SweepError(
            f"{path}: [sweep] needs exactly one of 'study' (closed loop) or 'tables' (open loop)"
        )
    kind = "closed-loop" if study is not None else "open-loop"
    model = _get(sweep, "model", str, None, path)
    if kind == "open-loop" and model is None:
        raise SweepError(f"{path}: [sweep] 'model' (an hmm.json) is required with 'tables'")
    subjects = _get(sweep, "subjects", int, 5, path)
    trials_per_subject = _get(sweep, "trials_per_subject", int, 4, path)
    seed = _get(sweep, "seed", int, 0, path)
    batch_size = _get(sweep, "batch_size", int, 16, path)
    for key, value, low in (
        ("subjects", subjects, 1),
        ("trials_per_subject", trials_per_subject, 1),
        ("seed", seed, 0),
        ("batch_size", batch_size, 1),
    ):
        if value < low:
            raise SweepError(f"{path}: [sweep] {key} must be >= {low}, got {value}")
    max_duration_s = _get(sweep, "max_duration_s", float, None, path)
    if max_duration_s is not None:
        problem = config_problem("max_duration_s", max_duration_s)
        if problem:  # replay's own rule for the time-out
            raise SweepError(f"{path}: [sweep] max_duration_s: {problem}")
    phases_raw = sweep.get("phases", ["test", "compare"])
    if not (
        isinstance(phases_raw, list) and phases_raw and all(isinstance(x, str) for x in phases_raw)
    ):
        raise SweepError(f"{path}: [sweep] phases must be a non-empty list of phase names")
    bad_phases = sorted(set(phases_raw) - {"train", "test", "compare"})
    if bad_phases:
        raise SweepError(f"{path}: [sweep] phases has unknown phase(s) {bad_phases}")

    sampling = _get(sweep, "sampling", str, "random" if "random" in doc else "grid", path)
    if sampling not in ("grid", "random"):
        raise SweepError(f"{path}: [sweep] sampling must be 'grid' or 'random', got {sampling!r}")
    other = "random" if sampling == "grid" else "grid"
    if other in doc:
        raise SweepError(f"{path}: sampling is {sampling!r} but the file has a [{other}] table")
    table = doc.get(sampling)
    if not isinstance(table, dict):
        raise SweepError(f"{path}: sampling is {sampling!r} but the [{sampling}] table is missing")
    samples = 0
    if sampling == "random":
        table = dict(table)
        samples_raw = table.pop("samples", None)
        if not isinstance(samples_raw, int) or isinstance(samples_raw, bool) or samples_raw < 1:
            raise SweepError(f"{path}: [random] samples must be an integer >= 1")
        samples = samples_raw
    values = _parse_values(table, sampling, path, population_fields or frozenset())
    _check_size(path, sampling, samples, values, subjects, trials_per_subject)
    _check_engine_points(path, sampling, values, max_duration_s)
    population = sorted(k for k in values if k.startswith("population."))
    if kind == "open-loop" and population:
        raise SweepError(
            f"{path}: [{sampling}] {population[0]}: an open-loop sweep replays recorded users; "
            "operator population factors need a study (closed loop)"
        )
    return SweepSpec(
        path=path,
        name=name,
        kind=kind,
        study=study,
        tables=tables,
        model=model,
        subjects=subjects,
        trials_per_subject=trials_per_subject,
        seed=seed,
        batch_size=batch_size,
        max_duration_s=max_duration_s,
        sampling=sampling,
        samples=samples,
        phases=tuple(phases_raw),
        values=values,
    )


def read_spec_text(path: Path, what: str) -> str:
    """The text of a sweep or prior file: a regular file of at most 1 MiB.

    Raises:
        SweepError: missing, not a regular file (a FIFO, a device, a folder), too large, or
            not UTF-8; the message names the file.
    """
    try:
        return read_small_text(path, what)
    except SmallFileError as exc:
        raise SweepError(str(exc)) from None


def check_name(name: str, path: str | Path, field: str) -> None:
    """Refuse a run name that is not one safe path component (``..``, ``a/b``, ``.hidden``).

    Raises:
        SweepError: naming the file and the field.
    """
    try:
        safe_name(name, field)
    except OutputPathError as exc:
        raise SweepError(f"{path}: {exc}") from None


def limit(name: str) -> int:
    """The size limit ``name`` (``MAX_POINTS``, ...): ``PRESHAPE_SWEEP_<name>`` or its default.

    Raises:
        SweepError: the variable is set to something other than a whole number >= 1.
    """
    var = f"PRESHAPE_SWEEP_{name}"
    raw = os.environ.get(var, "")
    if not raw:
        return _LIMITS[name]
    try:
        value = int(raw)
    except ValueError:
        raise SweepError(f"{var}={raw!r}: expected a whole number") from None
    if value < 1:
        raise SweepError(f"{var}={raw!r}: expected a whole number >= 1")
    return value


def check_limit(path: str | Path, what: str, value: int, name: str) -> None:
    """Refuse ``value`` (``what`` says which field, e.g. ``subjects = 12``) above ``limit(name)``.

    Raises:
        SweepError: the file, the field and value, the limit and the variable that raises it.
    """
    most = limit(name)
    if value > most:
        raise SweepError(
            f"{path}: {what}: more than {most} (set PRESHAPE_SWEEP_{name} to allow more)"
        )


def engine_problem(fields: Mapping[str, Any]) -> str:
    """What replay would refuse in an engine configuration of these fields (``""``: none).

    Raises nothing: the problem is returned, for the caller to name its file and field.
    """
    try:
        EngineConfig(**fields)
    except ReplayError as exc:
        return str(exc)
    return ""


def _check_engine_points(
    path: str,
    sampling: str,
    values: Mapping[str, tuple[Any, ...] | RandomRange],
    max_duration_s: float | None,
) -> None:
    """Refuse a sweep with a point replay would refuse (``s_down`` above ``s_up``), before it runs.

    Every grid combination of the engine parameters is checked (the grid's size is bounded
    already); a random sweep's ranges are checked at their corners.

    Raises:
        SweepError: the file, the table and the point.
    """
    keys = [k for k in _ENGINE_FIELDS if k in values]
    candidates = []
    for k in keys:
        v = values[k]
        candidates.append(
            (v.low, v.high) if isinstance(v, RandomRange) else tuple(dict.fromkeys(v))
        )
    extra = {} if max_duration_s is None else {"max_duration_s": max_duration_s}
    for combo in itertools.product(*candidates):
        point = {
            k: (int(x) if PARAMETERS[k].kind is int else x)
            for k, x in zip(keys, combo, strict=True)
        }
        problem = engine_problem({**point, **extra})
        if problem:
            shown = ", ".join(f"{k} = {x!r}" for k, x in point.items())
            raise SweepError(
                f"{path}: [{sampling}] the point {shown} is one replay refuses: {problem}"
            )


def _check_size(
    path: str,
    sampling: str,
    samples: int,
    values: Mapping[str, tuple[Any, ...] | RandomRange],
    subjects: int,
    trials_per_subject: int,
) -> None:
    """Refuse a sweep larger than any machine runs, before a point or subject is made.

    Raises:
        SweepError: the size, the limit and the variable that raises it.
    """
    if sampling == "grid":
        points = math.prod(len(v) for v in values.values() if isinstance(v, tuple))
        what = "the grid is " + " x ".join(
            str(len(v)) for v in values.values() if isinstance(v, tuple)
        )
    else:
        points, what = samples, "[random] samples"
    check_limit(path, f"{what} = {points} points", points, "MAX_POINTS")
    check_limit(
        path,
        f"[sweep] subjects = {subjects}, trials_per_subject = {trials_per_subject}",
        max(subjects, trials_per_subject),
        "MAX_SUBJECTS",
    )
    trials = points * subjects * trials_per_subject
    check_limit(
        path,
        f"{points} points x {subjects} subjects x {trials_per_subject} trials = "
        f"{trials} trials per phase",
        trials,
        "MAX_TRIALS",
    )


def _get(table: Mapping[str, Any], key: str, kind: type, default: Any, path: str) -> Any:
    if key not in table:
        return default
    v = table[key]
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, kind) or isinstance(v, bool):
        raise SweepError(f"{path}: [sweep] {key} must be a {kind.__name__}, got {v!r}")
    return v


def _parse_values(
    table: Mapping[str, Any], sampling: str, path: str, population_fields: frozenset[str]
) -> dict[str, tuple[Any, ...] | RandomRange]:
    flat: dict[str, Any] = {}
    for key, raw in table.items():
        if key == "population":
            if not isinstance(raw, dict):
                raise SweepError(f"{path}: [{sampling}] population must be a table")
            for sub, v in raw.items():
                flat[f"population.{sub}"] = v
        else:
            flat[key] = raw
    if not flat:
        raise SweepError(f"{path}: the [{sampling}] table names no parameter: the sweep is empty")
    out: dict[str, tuple[Any, ...] | RandomRange] = {}
    for key, raw in flat.items():
        where = f"{path}: [{sampling}] {key}"
        if key.startswith("population."):
            fld = key.removeprefix("population.")
            if fld not in population_fields:
                known = sorted(population_fields) or "none available"
                raise SweepError(
                    f"{where}: unknown operator population field {fld!r}; known: {known}"
                )
            param = Parameter(key, float, 1.0, _positive)
        elif key in PARAMETERS:
            param = PARAMETERS[key]
        else:
            raise SweepError(
                f"{where}: unknown parameter {key!r}; expected one of {sorted(PARAMETERS)} "
                "or population.<field>"
            )
        if isinstance(raw, dict):
            if sampling == "grid":
                raise SweepError(f"{where}: a grid takes a list of values, not a range table")
            out[key] = _parse_range(raw, param, where)
            continue
        items = raw if isinstance(raw, list) else [raw]
        if not items:
            raise SweepError(f"{where}: empty list of values: the sweep would have no point")
        out[key] = tuple(_coerce(v, param, where) for v in items)
    return out


def _coerce(v: Any, param: Parameter, where: str) -> Any:
    if isinstance(v, bool):
        raise SweepError(f"{where}: expected a {param.kind.__name__}, got {v!r}")
    if param.kind is float and isinstance(v, int | float):
        v = float(v)
        if not math.isfinite(v):
            raise SweepError(f"{where}: value {v!r} must be finite")
    elif param.kind is int and isinstance(v, float) and v.is_integer():
        v = int(v)
    if not isinstance(v, param.kind):
        raise SweepError(f"{where}: expected a {param.kind.__name__}, got {v!r}")
    if param.choices and v not in param.choices:
        raise SweepError(f"{where}: value {v!r} is not one of {list(param.choices)}")
    problem = param.check(v)
    if problem:
        raise SweepError(f"{where}: {problem}")
    return v


def _parse_range(raw: Mapping[str, Any], param: Parameter, where: str) -> RandomRange:
    if param.kind is str:
        raise SweepError(f"{where}: a text parameter takes a list of choices, not a range")
    unknown = sorted(set(raw) - {"low", "high", "log"})
    if unknown or "low" not in raw or "high" not in raw:
        raise SweepError(f"{where}: a range is {{low = .., high = .., log = false}}, got {raw!r}")
    low = _coerce(raw["low"], param, where + ".low")
    high = _coerce(raw["high"], param, where + ".high")
    log = raw.get("log", False)
    if not isinstance(log, bool):
        raise SweepError(f"{where}.log must be true or false, got {log!r}")
    if not low < high:
        raise SweepError(f"{where}: low ({low}) must be below high ({high})")
    if log and low <= 0:
        raise SweepError(f"{where}: a log range needs low > 0, got {low}")
    return RandomRange(float(low), float(high), log)
