"""Per-trial sweep metrics against plain-loop references and scipy's rotations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from preshape.sweeps.metrics import (
    false_switches,
    frames_to_detection,
    orientation_error_rad,
    overshoot_rad,
    target_per_frame,
    toggles,
    wrong_assist_s,
)

intentions = st.lists(st.integers(-1, 2), min_size=1, max_size=60)


def test_target_changes_at_the_change_time():
    t = target_per_frame(10, 10.0, initial=1, changes=[(0.45, 0)])
    assert t.tolist() == [1, 1, 1, 1, 1, 0, 0, 0, 0, 0]


@settings(max_examples=200, deadline=None)
@given(intentions, st.integers(0, 2), st.integers(0, 60))
def test_detection_and_false_switches_match_a_loop(seq: list[int], target0: int, change: int):
    intention = np.array(seq)
    target = np.array([target0 if f < change else (target0 + 1) % 3 for f in range(len(seq))])
    first = next((f for f, (i, g) in enumerate(zip(seq, target, strict=True)) if i == g), None)
    assert frames_to_detection(intention, target) == first
    switches = sum(
        1
        for f in range(1, len(seq))
        if seq[f] != seq[f - 1] and seq[f] >= 0 and seq[f] != target[f]
    )
    assert false_switches(intention, target) == switches


@settings(max_examples=100, deadline=None)
@given(st.lists(st.booleans(), min_size=1, max_size=60), intentions)
def test_wrong_assist_and_toggles_match_a_loop(active: list[bool], seq: list[int]):
    n = min(len(active), len(seq))
    active, seq = active[:n], seq[:n]
    target = np.zeros(n, dtype=np.int64)
    expected = sum(1 for a, i in zip(active, seq, strict=True) if a and i != 0) / 450.0
    assert wrong_assist_s(np.array(active), np.array(seq), target, 450.0) == pytest.approx(expected)
    assert toggles(np.array(active)) == sum(active[k] != active[k - 1] for k in range(1, n))


def test_orientation_error_matches_scipy():
    rng = np.random.default_rng(3)
    desired = Rotation.random(2, random_state=rng)
    gripper = Rotation.random(50, random_state=rng)
    target = rng.integers(0, 2, size=50)
    got = orientation_error_rad(gripper.as_quat(), desired.as_matrix(), target)
    ref = np.array([(desired[int(k)].inv() * gripper[i]).magnitude() for i, k in enumerate(target)])
    np.testing.assert_allclose(got, ref, atol=1e-7)


def test_overshoot_is_the_rebound_past_the_running_minimum():
    approach = np.linspace(0.5, 0.0, 20)
    assert overshoot_rad(approach, np.zeros(20, dtype=np.int64)) == 0.0
    past = np.r_[np.linspace(0.5, 0.05, 10), 0.05 + np.linspace(0.0, 0.2, 5), 0.1]
    assert overshoot_rad(past, np.zeros(past.size, dtype=np.int64)) == pytest.approx(0.2)
    # a new request restarts the running minimum: turning toward it is not overshoot
    err = np.r_[np.linspace(0.5, 0.1, 10), np.linspace(0.8, 0.0, 10)]
    target = np.r_[np.zeros(10), np.ones(10)].astype(np.int64)
    assert overshoot_rad(err, target) == 0.0
