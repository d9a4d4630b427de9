"""Quality flags of one stream within a trial (nothing is dropped silently: it is flagged).

Flags (each reported as ``flag:<topic>`` on the trial and as ``flag`` on the topic's report
row): ``duplicate_times`` (equal log times; the first is kept), ``stamp_backwards``
(``header.stamp`` decreases), ``gap`` (a step longer than ``gap_factor`` × the median step),
``nan``, ``infinite`` (±inf), ``non_unit_quaternion``, ``joint_limits`` (a joint outside the
map's limits), ``mm_units`` (positions declared in m whose magnitude exceeds
``max_position_m``: they look like mm), ``impossible_position`` (beyond 1000 × that, e.g.
1e308: no unit makes it a position), ``index_out_of_range`` (a logged state or intention that
names no grasp configuration). ``non_unit_quaternion`` takes the norm scaled by the largest
component (:func:`quaternion_norm`), so components of 1e300 are not unit (issue 29 class 13).

Flags the log ingest adds beside these (``ingest.logfile``): ``empty_stream`` (a mapped topic
the log declares but holds no message of; the file is partial), ``unknown_phase:<value>``,
``unknown_mode:<value>``, ``unknown_start_kind:<value>`` (trial metadata outside
:mod:`preshape.tables`' vocabularies) and ``unknown_event_kind:<kind>`` (on the events topic's
report row with ``:<count>``), issue 29 classes 11 and 13.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from numpy.typing import NDArray

    from preshape.ingest.topicmap import QualitySettings, StreamSpec

__all__ = ["index_flags", "order_and_flag", "quaternion_norm", "value_flags"]

#: positions beyond this many times ``max_position_m`` are no unit mix-up: impossible
_IMPOSSIBLE_FACTOR = 1000.0


def order_and_flag(
    t: NDArray[np.int64], values: NDArray[np.float64], gap_factor: float
) -> tuple[NDArray[np.int64], NDArray[np.float64], list[str]]:
    """Sort a stream by log time, drop repeated times, and flag what that repaired.

    Storage order is not flagged: MCAP allows messages in any order (and a stream fed by
    several channels interleaves them), so the trial must not depend on it (issue 12).

    Returns:
        ``(t, values, flags)``: strictly increasing times and their values (first of equal
        times kept, stable order), and the timing flags.
    """
    flags: list[str] = []
    if len(t) < 2:
        return t, values, flags
    steps = np.diff(t)
    if (steps < 0).any():
        order = np.argsort(t, kind="stable")
        t, values = t[order], values[order]
        steps = np.diff(t)
    repeated = steps == 0
    if repeated.any():
        flags.append("duplicate_times")
        keep = np.concatenate([[True], ~repeated])
        t, values = t[keep], values[keep]
        steps = np.diff(t)
    if len(steps) >= 2:
        median = float(np.median(steps))
        if median > 0 and float(steps.max()) > gap_factor * median:
            flags.append("gap")
    return t, values, flags


def value_flags(
    spec: StreamSpec,
    columns: dict[str, NDArray[np.float64]],
    stamps_ns: NDArray[np.int64] | None,
    quality: QualitySettings,
) -> list[str]:
    """Flags about the values of a stream (positions already in m)."""
    flags: list[str] = []
    if stamps_ns is not None and len(stamps_ns) > 1 and (np.diff(stamps_ns) < 0).any():
        flags.append("stamp_backwards")
    if any(np.isnan(v).any() for v in columns.values()):
        flags.append("nan")
    if any(np.isinf(v).any() for v in columns.values()):
        flags.append("infinite")
    if all(c in columns for c in ("qx", "qy", "qz", "qw")):
        q = np.stack([columns[c] for c in ("qx", "qy", "qz", "qw")], axis=1)
        finite = np.isfinite(q).all(axis=1)  # nan / inf components are flagged above
        norm = quaternion_norm(q[finite])
        if (~(np.abs(norm - 1.0) <= quality.quaternion_tolerance)).any():
            flags.append("non_unit_quaternion")
    if all(c in columns for c in ("px", "py", "pz")) and spec.units == "m":
        p = np.stack([columns[c] for c in ("px", "py", "pz")], axis=1)
        with np.errstate(invalid="ignore", over="ignore"):
            norm = np.linalg.norm(p, axis=1)
            impossible = ~(norm <= _IMPOSSIBLE_FACTOR * quality.max_position_m) & ~np.isnan(norm)
            if impossible.any():
                flags.append("impossible_position")
            elif (norm > quality.max_position_m).any():
                flags.append("mm_units")
    if spec.lower_rad and spec.upper_rad:
        q = np.stack([columns[f"j{i}"] for i in range(len(spec.lower_rad))], axis=1)
        with np.errstate(invalid="ignore"):
            outside = (q < np.asarray(spec.lower_rad)) | (q > np.asarray(spec.upper_rad))
        if outside.any():
            flags.append("joint_limits")
    return flags


def quaternion_norm(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """|q| of each row of ``q`` (n, 4) without overflow in the squares (issue 29 class 13).

    ``np.linalg.norm`` of components of 1e300 overflows to inf, which a check that skips
    non-finite norms would pass as unit. Scaled by the largest component first, the norm is
    exact up to rounding and inf only when the norm itself exceeds the float range (then it is
    far from 1 anyway). Rows with a non-finite component give nan.
    """
    q = np.asarray(q, dtype=np.float64)
    if not len(q):
        return np.zeros(0)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        scale = np.abs(q).max(axis=1)
        unit = np.where(scale[:, None] > 0, q / np.where(scale > 0, scale, 1.0)[:, None], 0.0)
        return scale * np.sqrt((unit * unit).sum(axis=1))


def index_flags(columns: dict[str, NDArray[np.float64]], n_configurations: int) -> list[str]:
    """``index_out_of_range`` when a logged state or intention is neither -1 (none) nor the
    index of one of the trial's ``n_configurations`` grasp configurations."""
    for name in ("online_state", "intention"):
        v = columns.get(name)
        if v is None or not len(v):
            continue
        with np.errstate(invalid="ignore"):
            ok = (v >= -1) & (v < n_configurations) & (v == np.round(v))
        if not ok.all():
            return ["index_out_of_range"]
    return []
