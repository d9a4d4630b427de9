"""Frames to detection, censoring, false switches and recognition over time on hand-made trials."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from preshape.analysis.detection import (
    censored_quantiles,
    detect,
    detection_summary,
    detection_table,
    false_switches,
    recognition_curve,
    true_targets,
)
from preshape.analysis.errors import AnalysisError


def test_first_and_stable_detection_differ_when_the_intention_wavers() -> None:
    #            frame: 0   1  2  3  4  5  6  7
    intention = np.array([-1, -1, 1, 1, 0, 1, 1, 1])
    d = detect(intention, 1)
    assert d.frames_to_detection == 3  # frames 0..2: right at the third Viterbi run
    assert d.frames_to_stable_detection == 6  # right from frame 5 to the end
    assert not d.censored
    assert not d.stable_censored


def test_never_detected_is_censored_at_the_trial_length_not_dropped() -> None:
    d = detect(np.array([-1, 0, 0, 0, 0]), 1)
    assert (d.frames_to_detection, d.frames_to_stable_detection) == (5, 5)
    assert d.censored
    assert d.stable_censored


def test_detected_but_wrong_at_the_end_censors_only_the_stable_time() -> None:
    d = detect(np.array([1, 1, 0]), 1)
    assert d.frames_to_detection == 1
    assert not d.censored
    assert d.stable_censored
    assert d.frames_to_stable_detection == 3


def test_right_from_the_first_frame() -> None:
    d = detect(np.array([0, 0, 0]), 0)
    assert (d.frames_to_detection, d.frames_to_stable_detection) == (1, 1)


def test_detect_rejects_an_empty_trial() -> None:
    with pytest.raises(AnalysisError, match="without frames"):
        detect(np.array([], dtype=int), 0)


@given(st.lists(st.integers(-1, 2), min_size=1, max_size=60), st.integers(0, 2))
def test_detection_matches_a_direct_scan(intention: list[int], target: int) -> None:
    d = detect(np.array(intention), target)
    first = next((i + 1 for i, v in enumerate(intention) if v == target), None)
    stable = next(
        (i + 1 for i in range(len(intention)) if all(v == target for v in intention[i:])), None
    )
    assert d.censored == (first is None)
    assert d.frames_to_detection == (first if first is not None else len(intention))
    assert d.stable_censored == (stable is None)
    assert d.frames_to_stable_detection == (stable if stable is not None else len(intention))
    assert d.frames_to_stable_detection >= d.frames_to_detection


def test_true_targets_switch_at_the_change_time() -> None:
    t = np.arange(6) / 2.0  # 0, 0.5, ..., 2.5 s
    np.testing.assert_array_equal(true_targets(t, 0, 1, 1.0), [0, 0, 1, 1, 1, 1])
    np.testing.assert_array_equal(true_targets(t, 0, None, None), [0] * 6)


def test_false_switches_count_switches_away_from_the_true_target() -> None:
    intention = np.array([-1, 0, 0, 1, -1, 1, 0, 0, 1])
    truth = np.array([0, 0, 0, 0, 0, 0, 0, 1, 1])
    # switches: frame 3 (0->1, truth 0: false), frame 6 (1->0, truth 0: right),
    # frame 8 (0->1, truth 1: right); the -1 at frame 4 is not a switch.
    assert false_switches(intention, truth) == (3, 1)
    assert false_switches(np.array([-1, -1]), np.array([0, 0])) == (0, 0)


def test_censored_quantiles_rank_censored_last() -> None:
    values = np.array([10.0, 20.0, 30.0, 99.0])
    censored = np.array([False, False, False, True])
    q1, med, q3 = censored_quantiles(values, censored)
    assert q1 == pytest.approx(np.quantile([10, 20, 30, np.inf], 0.25))
    assert med == pytest.approx(25.0)
    assert q3 is None  # interpolates toward a censored value: not reached


def _trials(rows: list[dict[str, object]]) -> pd.DataFrame:
    base = {"change_to": None, "change_time_s": np.nan, "rate_hz": 10.0, "phase": "test"}
    return pd.DataFrame([{**base, **r} for r in rows])


def _frames(trial_id: str, intention: list[int], rate: float = 10.0) -> pd.DataFrame:
    n = len(intention)
    return pd.DataFrame(
        {"trial_id": trial_id, "frame": np.arange(n), "t_s": np.arange(n) / rate,
         "intention": intention}
    )  # fmt: skip


def test_detection_table_and_summary_by_hand() -> None:
    trials = _trials(
        [
            {"trial_id": "S01-test-000", "subject": "S01", "target": "knob"},
            {"trial_id": "S01-test-001", "subject": "S01", "target": "knob"},
            {"trial_id": "S01-test-002", "subject": "S01", "target": "knob"},
            {"trial_id": "S01-test-003", "subject": "S01", "target": "plate"},
        ]
    )
    frames = pd.concat(
        [
            _frames("S01-test-000", [-1, 0, 0, 0]),  # first 2, stable 2
            _frames("S01-test-001", [-1, -1, -1, 0, 1, 0]),  # first 4, stable 6
            _frames("S01-test-002", [1, 1, 1]),  # censored at 3
            _frames("S01-test-003", [0, 1, 1, 1, 1]),  # first 2
        ]
    )
    table = detection_table(trials, frames, ("knob", "plate"))
    assert list(table["frames_to_detection"]) == [2, 4, 3, 2]
    assert list(table["frames_to_stable_detection"]) == [2, 6, 3, 2]
    assert list(table["censored"]) == [False, False, True, False]
    assert table.loc[1, "false_switches"] == 1
    assert table.loc[0, "seconds_to_detection"] == pytest.approx(0.2)
    knob = detection_summary(table)["S01"]["knob"]["first"]
    assert knob["n_trials"] == 3
    assert knob["n_censored"] == 1
    assert knob["mean_frames"] == pytest.approx(3.0)  # detected trials only: (2 + 4) / 2
    assert knob["se_frames"] == pytest.approx(np.std([2, 4], ddof=1) / np.sqrt(2))
    assert knob["median_frames"] == pytest.approx(4.0)  # 2, 4, censored(+inf)


def test_detection_of_a_change_trial_counts_from_the_change() -> None:
    trials = _trials(
        [{"trial_id": "S01-compare-000", "subject": "S01", "target": "plate",
          "change_to": "knob", "change_time_s": 0.3, "phase": "compare"}]
    )  # fmt: skip
    frames = _frames("S01-compare-000", [1, 1, 1, 1, 1, 0, 0])
    row = detection_table(trials, frames, ("knob", "plate")).iloc[0]
    assert row["configuration"] == "knob"
    assert row["from_frame"] == 3
    assert row["frames_to_detection"] == 3  # frames 3, 4, 5
    assert row["false_switches"] == 0


def test_detection_table_rejects_an_unknown_target() -> None:
    trials = _trials([{"trial_id": "S01-test-000", "subject": "S01", "target": "handle"}])
    with pytest.raises(AnalysisError, match="handle"):
        detection_table(trials, _frames("S01-test-000", [0]), ("knob", "plate"))


def test_recognition_curve_by_hand() -> None:
    a = np.array([-1, 0, 0, 0])  # 4 frames
    b = np.array([1, 1, 0, 0, 0, 0])  # 6 frames
    truth_a, truth_b = np.zeros(4, int), np.zeros(6, int)
    df = recognition_curve([a, b], [truth_a, truth_b], [0, 0], rate_hz=10.0, step_s=0.2)
    # grid 0, 0.2, 0.4 s -> frames 0, 2, 4; trial a has ended at frame 4.
    assert list(df["t_s"]) == pytest.approx([0.0, 0.2, 0.4])
    assert list(df["n_at_risk"]) == [2, 2, 1]
    assert list(df["fraction_right"]) == pytest.approx([0.0, 1.0, 1.0])
    since = recognition_curve([b], [truth_b], [2], rate_hz=10.0, step_s=0.1)
    assert list(since["n_at_risk"]) == [1, 1, 1, 1]


@given(st.lists(st.floats(0, 1e4, allow_nan=False), min_size=1, max_size=30))
def test_censored_quantiles_equal_numpy_without_censoring(values: list[float]) -> None:
    x = np.array(values)
    got = censored_quantiles(x, np.zeros(x.size, bool))
    np.testing.assert_allclose(got, np.quantile(x, [0.25, 0.5, 0.75]), rtol=1e-12, atol=1e-9)


def test_state_and_onset_counts_by_hand() -> None:
    trials = _trials(
        [
            {"trial_id": "S01-test-000", "subject": "S01", "target": "knob", "onset_s": 0.3},
            {"trial_id": "S01-test-001", "subject": "S01", "target": "plate", "onset_s": None},
        ]
    )
    f0 = _frames("S01-test-000", [-1, -1, -1, -1, 0, 0]).assign(online_state=[1, 0, 0, 0, 0, 0])
    f1 = _frames("S01-test-001", [-1, 1, 1]).assign(online_state=[0, 0, 0])
    table = detection_table(trials, pd.concat([f0, f1]), ("knob", "plate"))
    a, b = table.iloc[0], table.iloc[1]
    assert a["frames_to_detection"] == 5  # windowed intention at frame 4
    assert a["frames_to_state_detection"] == 2  # the raw state is right from frame 1
    assert a["onset_frame"] == 3  # 0.3 s at 10 Hz
    assert a["frames_to_detection_from_onset"] == 2
    assert a["frames_to_state_detection_from_onset"] == -1  # right before the operator moved
    assert b["state_censored"]
    assert b["frames_to_state_detection"] == 3
    assert pd.isna(b["onset_frame"])
    assert pd.isna(b["frames_to_detection_from_onset"])
    summary = detection_summary(table)["S01"]
    assert summary["knob"]["state_first"]["median_frames"] == 2
    assert summary["knob"]["first_from_onset"]["median_frames"] == 2
    assert "first_from_onset" not in summary["plate"]  # no onset: no from-onset count


@settings(max_examples=25, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 6), min_size=1, max_size=6),
    damping=st.lists(st.sampled_from([0.0, 0.5, np.nan]), min_size=36, max_size=36),
)
def test_frames_read_with_categorical_ids_give_what_string_ids_give(
    tmp_path_factory, lengths, damping
):
    """read_frames keeps trial_id categorical (memory); per-trial values and damped time are
    those of the same frames with string ids, and the trials sort as their ids do."""
    from preshape.analysis.completion import damped_seconds
    from preshape.analysis.detection import iter_trials
    from preshape.analysis.loading import read_frames

    ids = [f"S{9 - k:02d}-test-{k:03d}" for k in range(len(lengths))]  # written unsorted
    tid = np.repeat(ids, lengths)
    frame = np.concatenate([np.arange(n) for n in lengths])
    damp = np.asarray(damping[: len(tid)], dtype=float)
    table = pd.DataFrame({"trial_id": tid, "frame": frame, "damping": damp, "t_s": frame / 50.0})
    path = tmp_path_factory.mktemp("frames") / "frames.parquet"
    table.to_parquet(path, index=False)
    got = read_frames(path, ["damping", "t_s"])
    assert isinstance(got["trial_id"].dtype, pd.CategoricalDtype)
    want = table.sort_values(["trial_id", "frame"], kind="stable").reset_index(drop=True)
    assert got["trial_id"].astype(str).tolist() == want["trial_id"].tolist()
    a = [(t, v.tolist()) for t, v in iter_trials(got, "t_s")]
    b = [(t, v.tolist()) for t, v in iter_trials(want, "t_s")]
    assert a == b
    pd.testing.assert_series_equal(damped_seconds(got, 50.0), damped_seconds(want, 50.0))
    some = read_frames(path, ["damping"], ids[:1])
    assert list(some["trial_id"].cat.categories) == ids[:1]
