"""The points of a sweep: grid expansion, random sampling and content hashing.

A point is one full setting of the online system (every :data:`~preshape.sweeps.spec.PARAMETERS`
entry, the paper's value where the sweep does not vary it) plus any operator population
overrides. Its hash is the SHA-256 of canonical JSON of the point *and* of everything else that
decides its results (the sweep's seed, the study or tables, the model, the time-out), so a
results file can never be credited to a different setting, and re-running an unchanged sweep
finds its finished work by hash.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from preshape.sweeps.errors import SweepError
from preshape.sweeps.spec import PARAMETERS, RandomRange, SweepSpec

__all__ = ["Point", "canonical_json", "expand_points", "point_hash"]

#: spawn key of the point sampler's random stream; the trials use (trial_index,) keys, so the
#: two streams never coincide.
_SAMPLER_KEY = (0x5EE9,)


@dataclass(frozen=True)
class Point:
    """One setting of a sweep.

    Attributes:
        index: position in the sweep's expansion order (for display only; never in the hash).
        params: every online-system parameter, by name (``filter_threshold`` is ``None`` with
            the Viterbi decoder, which has no threshold).
        population: operator population overrides, by field name (empty: the study's own).
        hash: hex SHA-256 of the point and the sweep's base (see :func:`point_hash`).
    """

    index: int
    params: Mapping[str, Any]
    population: Mapping[str, float]
    hash: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (``points.json``)."""
        return {
            "index": self.index,
            "hash": self.hash,
            "params": dict(self.params),
            "population": dict(self.population),
        }


def canonical_json(obj: Any) -> str:
    """Key-sorted, compact JSON with exact float reprs: equal content gives equal text."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def point_hash(
    params: Mapping[str, Any], population: Mapping[str, float], base: Mapping[str, Any]
) -> str:
    """SHA-256 (hex) of the canonical JSON of a point and the sweep's base.

    Args:
        params: the online-system parameters.
        population: the operator population overrides.
        base: everything else the results depend on (kind, seed, study or tables identity,
            model hash, time-out); the batch size and executor are *not* in it, because the
            results do not depend on them.
    """
    doc = {"base": dict(base), "params": dict(params), "population": dict(population)}
    return hashlib.sha256(canonical_json(doc).encode("utf-8")).hexdigest()


def _normalise(setting: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, float]]:
    params: dict[str, Any] = {name: p.default for name, p in PARAMETERS.items()}
    population: dict[str, float] = {}
    for key, value in setting.items():
        if key.startswith("population."):
            population[key.removeprefix("population.")] = float(value)
        else:
            params[key] = value
    if params["decoder"] == "viterbi":
        params["filter_threshold"] = None
    return params, population


def _grid(spec: SweepSpec) -> list[dict[str, Any]]:
    keys = list(spec.values)
    lists: list[tuple[Any, ...]] = []
    for k in keys:
        values = spec.values[k]
        if isinstance(values, RandomRange):  # parse_sweep gives a grid lists only
            raise SweepError(f"{spec.path}: [grid] {k}: a grid takes a list of values")
        lists.append(values)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*lists)]


def _draw(rng: np.random.Generator, name: str, v: tuple[Any, ...] | RandomRange) -> Any:
    is_int = name in PARAMETERS and PARAMETERS[name].kind is int
    if isinstance(v, RandomRange):
        if is_int:
            if v.log:
                x = math.exp(rng.uniform(math.log(v.low), math.log(v.high + 1)))
                return min(math.floor(x), int(v.high))
            return int(rng.integers(int(v.low), int(v.high) + 1))
        if v.log:
            return float(math.exp(rng.uniform(math.log(v.low), math.log(v.high))))
        return float(rng.uniform(v.low, v.high))
    return v[int(rng.integers(len(v)))]


def _random(spec: SweepSpec) -> list[dict[str, Any]]:
    rng = np.random.default_rng(np.random.SeedSequence(spec.seed, spawn_key=_SAMPLER_KEY))
    keys = sorted(spec.values)
    return [{k: _draw(rng, k, spec.values[k]) for k in keys} for _ in range(spec.samples)]


def expand_points(spec: SweepSpec, base: Mapping[str, Any]) -> list[Point]:
    """The sweep's points, in expansion order, duplicates (equal hashes) removed.

    Grid points are the Cartesian product of the listed values in file order; random points
    are drawn from a stream seeded by the sweep's seed alone, so the same file always gives the
    same points. Settings that differ only in a parameter the point does not use (the filter
    threshold of a Viterbi point) are one point.
    """
    settings = _grid(spec) if spec.sampling == "grid" else _random(spec)
    points: list[Point] = []
    seen: set[str] = set()
    for setting in settings:
        params, population = _normalise(setting)
        h = point_hash(params, population, base)
        if h in seen:
            continue
        seen.add(h)
        points.append(Point(len(points), params, population, h))
    return points
