"""Resampling a master stream recorded at another rate onto the control clock.

The Omni's servo loop runs at 1 kHz and ROS drivers publish it at 100 Hz to 1 kHz, while the
replayed controller runs at its own rate (450 Hz in the paper). Positions are interpolated
linearly, orientations by slerp between the bracketing samples (the shorter arc), and
booleans (clutch, assistance toggle) are sampled and held: the value in force at a control
instant is that of the latest sample at or before it. Control instants outside the recorded
span take the first or last sample (no extrapolation).

Slerp is exact at the samples, so it is the default for streams already on the control clock.
Between two samples its angular velocity is their chord's constant rate, so ω_i (eq. 10 between
control frames) jumps at every sample of a slower stream; ``replay.master_estimate`` replaces
it there by a Kalman filter or smoother (:data:`MASTER_ESTIMATORS`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.model.rotations import slerp
from preshape.replay.errors import ReplayError

#: how a recorded stylus orientation reaches the control clock: slerp between the bracketing
#: samples, the causal Kalman filter, or the RTS smoother (``replay.master_estimate``)
MASTER_ESTIMATORS: tuple[str, ...] = ("slerp", "kalman", "rts")

__all__ = [
    "MASTER_ESTIMATORS",
    "control_clock",
    "resample_hold",
    "resample_linear",
    "resample_slerp",
]


def _floats(values: ArrayLike, name: str, what: str) -> NDArray[np.float64]:
    """``values`` as float64; strings or ragged lists are a ReplayError naming the stream."""
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ReplayError(f"{name}: {what} must be numbers ({exc})") from None


def _times(t: ArrayLike, name: str, what: str) -> NDArray[np.float64]:
    arr = _floats(t, name, what)
    if arr.ndim != 1 or arr.size == 0:
        raise ReplayError(f"{name}: {what} must be a non-empty 1-D array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ReplayError(f"{name}: {what} contain non-finite values")
    return arr


def _source_times(t_src: ArrayLike, n: int, name: str) -> NDArray[np.float64]:
    t = _times(t_src, name, "timestamps")
    if t.size != n:
        raise ReplayError(f"{name}: {t.size} timestamps for {n} samples")
    bad = np.flatnonzero(np.diff(t) <= 0.0)
    if bad.size:
        i = int(bad[0])
        raise ReplayError(
            f"{name}: timestamps must be strictly increasing; sample {i + 1} at {t[i + 1]!r} s "
            f"follows {t[i]!r} s ({bad.size} such steps)"
        )
    return t


def _bracket(
    t: NDArray[np.float64], t_dst: NDArray[np.float64]
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Index of the left sample and the fraction toward the right one, clamped to the span."""
    if t.size == 1:
        return np.zeros(t_dst.size, dtype=np.intp), np.zeros(t_dst.size)
    i = np.searchsorted(t, t_dst, side="right") - 1
    i = np.clip(i, 0, t.size - 2)
    frac = (t_dst - t[i]) / (t[i + 1] - t[i])
    return i, np.clip(frac, 0.0, 1.0)


def control_clock(t_start_s: float, t_end_s: float, rate_hz: float) -> NDArray[np.float64]:
    """Control instants ``t_start + k / rate`` for every k with the instant ≤ t_end.

    Computed from the frame index (not by accumulating 1/rate), so frame k is at exactly the
    same time whatever the length of the stream.
    """
    if not rate_hz > 0.0:
        raise ReplayError(f"control clock: expected a positive rate, got {rate_hz} Hz")
    if t_end_s < t_start_s:
        raise ReplayError(f"control clock: end {t_end_s} s is before start {t_start_s} s")
    n = int(np.floor((t_end_s - t_start_s) * rate_hz + 1e-9)) + 1
    return t_start_s + np.arange(n) / rate_hz


def resample_linear(
    t_src: ArrayLike, values: ArrayLike, t_dst: ArrayLike, *, name: str = "stream"
) -> NDArray[np.float64]:
    """Linear interpolation of samples (T, ...) at the instants ``t_dst``.

    Args:
        t_src: (T,) strictly increasing sample times (s).
        values: (T, ...) samples, e.g. stylus positions (T, 3).
        t_dst: (M,) control instants (s).
        name: the stream, for error messages (e.g. ``"/omni/pose"``).

    Returns:
        (M, ...) interpolated values; instants outside the span take the end samples.

    Raises:
        ReplayError: timestamps not strictly increasing, or lengths differ.
    """
    x = _floats(values, name, "values")
    t = _source_times(t_src, x.shape[0] if x.ndim else 0, name)
    td = _times(t_dst, name, "control instants")
    i, frac = _bracket(t, td)
    if t.size == 1:
        return np.repeat(x[:1], td.size, axis=0)
    f = frac.reshape(-1, *([1] * (x.ndim - 1)))
    # (1 − f) a + f b returns a sample exactly at f = 0 and at f = 1.
    return (1.0 - f) * x[i] + f * x[i + 1]


def resample_slerp(
    t_src: ArrayLike, quaternions: ArrayLike, t_dst: ArrayLike, *, name: str = "stream"
) -> NDArray[np.float64]:
    """Slerp of unit quaternions (x, y, z, w) at the instants ``t_dst``.

    Args:
        t_src: (T,) strictly increasing sample times (s).
        quaternions: (T, 4) orientations, ROS order.
        t_dst: (M,) control instants (s).
        name: the stream, for error messages.

    Returns:
        (M, 4) unit quaternions along the shorter arc between the bracketing samples.

    Raises:
        ReplayError: timestamps not strictly increasing, lengths differ, or not (T, 4).
    """
    q = _floats(quaternions, name, "quaternions")
    if q.ndim != 2 or q.shape[1] != 4:
        raise ReplayError(f"{name}: expected quaternions of shape (T, 4), got {q.shape}")
    t = _source_times(t_src, q.shape[0], name)
    td = _times(t_dst, name, "control instants")
    i, frac = _bracket(t, td)
    if t.size == 1:
        return np.repeat(q / np.linalg.norm(q, axis=1, keepdims=True), td.size, axis=0)
    unit = q / np.linalg.norm(q, axis=1, keepdims=True)
    out = slerp(unit[i], unit[i + 1], frac)
    # At a sample instant return that sample itself (slerp may pick the opposite sign).
    out = np.where((frac == 0.0)[:, None], unit[i], out)
    return np.where((frac == 1.0)[:, None], unit[i + 1], out)


def resample_hold(
    t_src: ArrayLike, values: ArrayLike, t_dst: ArrayLike, *, name: str = "stream"
) -> NDArray:
    """Sample-and-hold (e.g. buttons, the assistance toggle) at the instants ``t_dst``.

    Args:
        t_src: (T,) strictly increasing sample times (s).
        values: (T, ...) samples of any dtype.
        t_dst: (M,) control instants (s).
        name: the stream, for error messages.

    Returns:
        (M, ...) the latest sample at or before each instant (the first sample before the
        stream starts), with the dtype of ``values``.

    Raises:
        ReplayError: timestamps not strictly increasing, or lengths differ.
    """
    x = np.asarray(values)
    t = _source_times(t_src, x.shape[0] if x.ndim else 0, name)
    td = _times(t_dst, name, "control instants")
    i = np.clip(np.searchsorted(t, td, side="right") - 1, 0, t.size - 1)
    return x[i]
