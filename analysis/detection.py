"""Intention-recognition estimands (paper Fig. 6 and DESIGN §7): frames to detection, recognition
over time, false switches.

Definitions (stated in the report):

- *Frames to detection* of a trial is the number of control frames (one online Viterbi run
  each, paper §V) up to and including the first frame at which the windowed intention equals
  the trial's true target. *Frames to stable detection* counts up to the first frame from which
  the intention stays equal to the target until the trial's last frame. A trial in which that
  never happens is right-censored at its length (``censored`` / ``stable_censored``), never
  dropped.
- *Frames to state detection* counts the same way on the raw online Viterbi state (the
  decoder's current state, before the window; the paper's Fig. 6 counts Viterbi runs), with its
  own censoring (``state_censored``).
- *From the movement onset*: the same counts minus ``onset_frame``, the frame of the operator's
  first action after the start signal (``onset_s`` of the trials table, synthetic studies;
  None for recordings of people). They can be ≤ 0: the intention was right before the operator
  moved (the start pose alone decided it). A change trial's counts start at the change, after
  the onset, so it has no from-onset count.
- The *true target* of a frame is the trial's target before the requested change and
  ``change_to`` from the change time on.
- A *false switch* is a change of the decided intention (undecided frames, −1, are skipped) to
  a configuration other than the frame's true target.
- *Recognition over time*: among the trials still running at time t, the fraction whose decided
  intention equals the true target at t (undecided counts as not right).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from preshape.analysis.errors import AnalysisError

__all__ = [
    "Detection",
    "censored_quantiles",
    "detect",
    "detection_summary",
    "detection_table",
    "false_switches",
    "iter_trials",
    "recognition_curve",
    "true_targets",
]


@dataclass(frozen=True)
class Detection:
    """Detection of the true target in one trial.

    Attributes:
        frames_to_detection: frames up to and including the first correct frame, or the trial
            length when censored.
        frames_to_stable_detection: frames up to and including the first frame from which the
            intention stays correct, or the trial length when censored.
        censored: the intention never equalled the target.
        stable_censored: the intention was not correct at the last frame.
        n_frames: the trial's number of frames.
    """

    frames_to_detection: int
    frames_to_stable_detection: int
    censored: bool
    stable_censored: bool
    n_frames: int


def detect(intention: NDArray[np.integer], truth: NDArray[np.integer] | int) -> Detection:
    """First and stable detection of ``truth`` (per frame, or one target) in ``intention``.

    Raises:
        AnalysisError: ``intention`` is empty or ``truth`` has another length.
    """
    intention = np.asarray(intention)
    n = int(intention.shape[0])
    if n == 0:
        raise AnalysisError("detect: a trial without frames has no detection time")
    truth_arr = np.broadcast_to(np.asarray(truth), intention.shape)
    right = intention == truth_arr
    hits = np.flatnonzero(right)
    if hits.size == 0:
        return Detection(n, n, True, True, n)
    first = int(hits[0]) + 1
    if not right[-1]:
        return Detection(first, n, False, True, n)
    wrong = np.flatnonzero(~right)
    stable = int(wrong[-1]) + 2 if wrong.size else 1
    return Detection(first, stable, False, False, n)


def true_targets(
    t_s: NDArray[np.floating], target: int, change_to: int | None, change_time_s: float | None
) -> NDArray[np.int64]:
    """The true target per frame: ``target`` before the change time, ``change_to`` from it on."""
    truth = np.full(np.shape(t_s), target, dtype=np.int64)
    if change_to is not None and change_time_s is not None and np.isfinite(change_time_s):
        truth[np.asarray(t_s) >= change_time_s] = change_to
    return truth


def false_switches(intention: NDArray[np.integer], truth: NDArray[np.integer]) -> tuple[int, int]:
    """(switches, false switches) of the decided intention; undecided (−1) frames are skipped."""
    intention = np.asarray(intention)
    decided = np.flatnonzero(intention >= 0)
    values = intention[decided]
    at = np.flatnonzero(values[1:] != values[:-1]) + 1
    if at.size == 0:
        return 0, 0
    frames = decided[at]
    false = values[at] != np.asarray(truth)[frames]
    return int(at.size), int(np.count_nonzero(false))


def iter_trials(frames: pd.DataFrame, column: str) -> Iterator[tuple[str, NDArray[Any]]]:
    """Yield (trial_id, values of ``column``) per trial of a frames table sorted by trial, frame.

    The values keep the column's dtype (integer ``intention``, float ``t_s``), which depends on
    ``column`` and so is not known to the type checker.
    """
    trial_ids = frames["trial_id"]
    values = frames[column].to_numpy()
    if isinstance(trial_ids.dtype, pd.CategoricalDtype):  # read_frames: codes, not strings
        ids = trial_ids.cat.codes.to_numpy()
        names = trial_ids.cat.categories
    else:
        ids = trial_ids.to_numpy()
        names = None
    if ids.size == 0:
        return
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    ends = np.r_[starts[1:], ids.size]
    for s, e in zip(starts, ends, strict=True):
        yield str(ids[s] if names is None else names[ids[s]]), values[s:e]


def _index_of(names: Sequence[str], name: object, trial_id: str, field: str) -> int:
    try:
        return list(names).index(str(name))
    except ValueError:
        raise AnalysisError(
            f"trials: trial {trial_id} has {field} {name!r}, not one of the configurations "
            f"{list(names)}"
        ) from None


def detection_table(
    trials: pd.DataFrame, frames: pd.DataFrame, names: Sequence[str]
) -> pd.DataFrame:
    """Frames to detection, stable detection and false switches of each trial in ``trials``.

    Args:
        trials: the trials to evaluate (trial_id, subject, target, change_to, change_time_s,
            rate_hz, and optionally onset_s); usually the test phase.
        frames: replay frames (trial_id, frame, t_s, intention, and optionally online_state)
            sorted by trial and frame.
        names: configuration names in state order.

    Returns:
        One row per trial that has frames: subject, configuration (the target detected: the
        trial's target, or ``change_to`` in a change trial, counted from the change frame
        ``from_frame``), trial_id, frames_to_detection, frames_to_stable_detection, censored,
        stable_censored, frames_to_state_detection, state_censored (NaN / False without an
        ``online_state`` column), onset_frame, frames_to_detection_from_onset,
        frames_to_state_detection_from_onset (NaN without an onset), n_frames, from_frame,
        rate_hz, seconds_to_detection, switches, false_switches; sorted by trial_id.
    """
    info = trials.set_index("trial_id")
    rows = []
    t_by_trial = dict(iter_trials(frames, "t_s"))
    state_by_trial = (
        dict(iter_trials(frames, "online_state")) if "online_state" in frames.columns else {}
    )
    for trial_id, intention in iter_trials(frames, "intention"):
        if trial_id not in info.index:
            continue
        tr = info.loc[trial_id]
        target = _index_of(names, tr["target"], trial_id, "target")
        change = tr["change_to"]
        change_idx = (
            None
            if change is None or pd.isna(change)
            else _index_of(names, change, trial_id, "change_to")
        )
        change_t = tr["change_time_s"]
        truth = true_targets(
            t_by_trial[trial_id], target, change_idx, None if pd.isna(change_t) else float(change_t)
        )
        # A change trial's detection is of the new target, counted from the change frame.
        start = 0
        if change_idx is not None:
            after = np.flatnonzero(truth == change_idx)
            start = int(after[0]) if after.size else int(truth.size)
        final = change_idx if change_idx is not None and start < truth.size else target
        if start >= truth.size:
            start = 0
        det = detect(intention[start:], final)
        state = state_by_trial.get(trial_id)
        sdet = None if state is None else detect(state[start:], final)
        switches, false = false_switches(intention, truth)
        rate = float(tr["rate_hz"])
        onset = tr["onset_s"] if "onset_s" in info.columns else None
        onset_frame = None if onset is None or pd.isna(onset) else round(float(onset) * rate)
        from_onset = onset_frame is not None and start == 0
        rows.append(
            {
                "subject": str(tr["subject"]),
                "configuration": names[final],
                "trial_id": trial_id,
                "frames_to_detection": det.frames_to_detection,
                "frames_to_stable_detection": det.frames_to_stable_detection,
                "censored": det.censored,
                "stable_censored": det.stable_censored,
                "frames_to_state_detection": (np.nan if sdet is None else sdet.frames_to_detection),
                "state_censored": False if sdet is None else sdet.censored,
                "onset_frame": onset_frame,
                "frames_to_detection_from_onset": (
                    det.frames_to_detection - onset_frame
                    if from_onset and onset_frame is not None
                    else None
                ),
                "frames_to_state_detection_from_onset": (
                    sdet.frames_to_detection - onset_frame
                    if from_onset and onset_frame is not None and sdet is not None
                    else None
                ),
                "n_frames": det.n_frames,
                "from_frame": start,
                "rate_hz": rate,
                "seconds_to_detection": det.frames_to_detection / rate,
                "switches": switches,
                "false_switches": false,
            }
        )
    columns = [
        "subject", "configuration", "trial_id", "frames_to_detection",
        "frames_to_stable_detection", "censored", "stable_censored",
        "frames_to_state_detection", "state_censored", "onset_frame",
        "frames_to_detection_from_onset", "frames_to_state_detection_from_onset",
        "n_frames", "from_frame", "rate_hz",
        "seconds_to_detection", "switches", "false_switches",
    ]  # fmt: skip
    table = pd.DataFrame(rows, columns=columns)
    for c in ("onset_frame", "frames_to_detection_from_onset",
              "frames_to_state_detection_from_onset"):  # fmt: skip
        table[c] = table[c].astype("Int64")
    return table.sort_values("trial_id").reset_index(drop=True)


def censored_quantiles(
    values: NDArray[np.floating],
    censored: NDArray[np.bool_],
    qs: Sequence[float] = (0.25, 0.5, 0.75),
) -> list[float | None]:
    """Empirical quantiles with censored values ranked last (as +∞).

    A quantile that falls among (or interpolates toward) the censored values is not reached
    and returned as None: with right-censoring the true value is only known to be larger.
    """
    x = np.sort(np.where(np.asarray(censored, bool), np.inf, np.asarray(values, np.float64)))
    out: list[float | None] = []
    for q in qs:
        if x.size == 0:
            out.append(None)
            continue
        h = (x.size - 1) * float(q)  # numpy's default ("linear") quantile position
        lo, hi = int(np.floor(h)), int(np.ceil(h))
        frac = h - lo
        v = x[lo] if frac == 0.0 else x[lo] + frac * (x[hi] - x[lo])
        out.append(float(v) if np.isfinite(v) else None)
    return out


def _summary(frames: NDArray[np.floating], censored: NDArray[np.bool_]) -> dict[str, object]:
    detected = frames[~censored]
    n_det = int(detected.size)
    q1, med, q3 = censored_quantiles(frames, censored)
    return {
        "n_trials": int(frames.size),
        "n_detected": n_det,
        "n_censored": int(frames.size - n_det),
        "mean_frames": float(detected.mean()) if n_det else None,
        "se_frames": float(detected.std(ddof=1) / np.sqrt(n_det)) if n_det > 1 else None,
        "median_frames": med,
        "q1_frames": q1,
        "q3_frames": q3,
    }


def detection_summary(table: pd.DataFrame) -> dict[str, dict[str, dict[str, object]]]:
    """Per subject and configuration: first and stable detection summaries.

    The mean and standard error (the paper's Fig. 6) are over the detected trials; the median
    and quartiles rank censored trials last (:func:`censored_quantiles`).

    Returns:
        ``{subject: {configuration: {"first": {...}, "stable": {...},
        "false_switches_per_trial": x}}}``.
    """
    out: dict[str, dict[str, dict[str, object]]] = {}
    for (subject, configuration), g in table.groupby(["subject", "configuration"], sort=True):
        censored = g["censored"].to_numpy(bool)
        entry: dict[str, object] = {
            "first": _summary(g["frames_to_detection"].to_numpy(float), censored),
            "stable": _summary(
                g["frames_to_stable_detection"].to_numpy(float),
                g["stable_censored"].to_numpy(bool),
            ),
            "false_switches_per_trial": float(g["false_switches"].mean()),
        }
        if "frames_to_state_detection" in g.columns:
            state = g["frames_to_state_detection"].to_numpy(float)
            if np.isfinite(state).all():
                entry["state_first"] = _summary(state, g["state_censored"].to_numpy(bool))
        for key, column, cens in (
            ("first_from_onset", "frames_to_detection_from_onset", "censored"),
            ("state_from_onset", "frames_to_state_detection_from_onset", "state_censored"),
        ):
            if column in g.columns and g[column].notna().all() and len(g):
                entry[key] = _summary(
                    g[column].to_numpy(float, na_value=np.nan), g[cens].to_numpy(bool)
                )
        out.setdefault(str(subject), {})[str(configuration)] = entry
    return out


def recognition_curve(
    intentions: Sequence[NDArray[np.integer]],
    truths: Sequence[NDArray[np.integer]],
    start_frames: Sequence[int],
    rate_hz: float,
    step_s: float,
) -> pd.DataFrame:
    """Fraction of running trials whose decided intention is right, on a time grid.

    Args:
        intentions: per trial, the windowed intention per frame.
        truths: per trial, the true target per frame.
        start_frames: per trial, the frame time is counted from (0, or the change frame).
        rate_hz: control-frame rate (frame f is at f / rate_hz).
        step_s: grid step.

    Returns:
        Columns t_s, n_at_risk, n_right, fraction_right; the grid ends at the longest trial.
    """
    lengths = [len(i) - s for i, s in zip(intentions, start_frames, strict=True)]
    if not lengths or max(lengths) <= 0:
        return pd.DataFrame(columns=["t_s", "n_at_risk", "n_right", "fraction_right"])
    n_steps = int(np.floor((max(lengths) - 1) / (rate_hz * step_s))) + 1
    t = np.arange(n_steps) * step_s
    offsets = np.floor(np.arange(n_steps) * step_s * rate_hz + 1e-9).astype(np.int64)
    at_risk = np.zeros(n_steps, dtype=np.int64)
    n_right = np.zeros(n_steps, dtype=np.int64)
    for intention, truth, start in zip(intentions, truths, start_frames, strict=True):
        idx = start + offsets
        live = idx < len(intention)
        at_risk += live
        n_right[live] += np.asarray(intention)[idx[live]] == np.asarray(truth)[idx[live]]
    keep = at_risk > 0
    return pd.DataFrame(
        {
            "t_s": t[keep],
            "n_at_risk": at_risk[keep],
            "n_right": n_right[keep],
            "fraction_right": n_right[keep] / at_risk[keep],
        }
    )
