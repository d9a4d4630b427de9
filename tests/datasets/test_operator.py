"""The simulated operator, against a test-only loop that integrates the mapped stylus increments.

The loop stands in for the engine: the gripper turns by MASTER_TO_WMRA @ (the stylus increment)
unless the clutch is pressed; optionally the increment is scaled toward a configuration the
test chooses to "display" (eqs. 11–13 through ``model.scale_angular_velocity``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from preshape.datasets.operator import laws
from preshape.datasets.operator.gimbal import GIMBAL_JOINT_LIMITS_RAD, half_ranges, limits_from_urdf
from preshape.datasets.operator.model import OperatorSettings, OperatorTrial, SimulatedOperators
from preshape.datasets.operator.params import draw_subject, draw_trial, subject_rng, trial_streams
from preshape.model import scale_angular_velocity
from preshape.replay.omni import MASTER_TO_WMRA
from preshape.replay.types import BatchOperator, OperatorView

RATE = 450.0
TOL = math.radians(6.0)
GOALS = Rotation.from_rotvec([[0.3, 0.2, -0.5], [-0.6, 0.4, 0.2]]).as_matrix()


def _trials(
    seed: int,
    indices: list[int],
    *,
    targets: list[int] | None = None,
    change: bool = False,
    assisted: bool = False,
) -> list[OperatorTrial]:
    out = []
    for k, i in enumerate(indices):
        sub = draw_subject(subject_rng(seed, i % 3))
        st = trial_streams(seed, i)
        target = (targets or [i % 2 for i in indices])[k]
        out.append(
            OperatorTrial(
                target=target,
                change_to=1 - target if change else -1,
                assist_available=assisted,
                subject=sub,
                params=draw_trial(st.params, sub, (0.4, 0.6)),
                events_rng=st.events,
            )
        )
    return out


def _starts(seed: int, indices: list[int], targets: list[int], deg: float) -> np.ndarray:
    R = []
    for i, g in zip(indices, targets, strict=True):
        rng = np.random.default_rng([seed, i, 99])
        axis = rng.standard_normal(3)
        axis /= np.linalg.norm(axis)
        R.append(Rotation.from_rotvec(axis * math.radians(deg)).as_matrix() @ GOALS[g])
    return np.stack(R)


Display = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _loop(
    op: SimulatedOperators,
    R0: np.ndarray,
    *,
    display: Display | None = None,
    s_up: float = 3.0,
    s_down: float = 0.2,
    max_s: float = 40.0,
) -> dict[str, np.ndarray]:
    """Integrate the operator's stylus increments onto gripper orientations (no arm)."""
    B = R0.shape[0]
    R = R0.copy()
    active = np.ones(B, dtype=bool)
    done_t = np.full(B, np.nan)
    log: dict[str, list[np.ndarray]] = {"stylus": [], "clutch": [], "toggle": [], "R": []}
    log["intention"] = []
    prev = None
    k = 0
    while active.any() and k < max_s * RATE:
        goal = op.values("goal").copy()
        intention = np.full(B, -1, dtype=np.int64) if display is None else display(goal, R)
        view = OperatorView(
            t_s=np.full(B, k / RATE),
            gripper_R=R.copy(),
            gripper_p_m=np.zeros((B, 3)),
            intention=intention,
            assist_active=np.zeros(B, dtype=bool),
            active=active.copy(),
        )
        cmd = op.reset(view) if k == 0 else op(view)
        if prev is not None:
            w_m = Rotation.from_matrix(cmd.stylus_R @ np.swapaxes(prev, 1, 2)).as_rotvec()
            w_i = np.where(cmd.clutch[:, None], 0.0, w_m @ MASTER_TO_WMRA.T)
            if display is not None:
                target = GOALS[np.where(intention >= 0, intention, 0)]
                w_d = Rotation.from_matrix(target @ np.swapaxes(R, 1, 2)).as_rotvec()
                scaled = scale_angular_velocity(w_i, w_d, s_up, s_down)
                use = cmd.assist_toggle & (intention >= 0)
                w_i = np.where(use[:, None], scaled, w_i)
            step = Rotation.from_rotvec(w_i).as_matrix()
            R = np.where(active[:, None, None], step @ R, R)
        prev = cmd.stylus_R
        for key, value in (
            ("stylus", cmd.stylus_R),
            ("clutch", cmd.clutch),
            ("toggle", cmd.assist_toggle),
            ("R", R),
            ("intention", intention),
        ):
            log[key].append(np.array(value))
        k += 1
        newly = active & cmd.done
        done_t[newly] = k / RATE
        active &= ~cmd.done
    out = {key: np.stack(v, axis=1) for key, v in log.items()}
    out["done_t"] = done_t
    return out


def _settings(max_s: float = 40.0, key_on: bool = False) -> OperatorSettings:
    return OperatorSettings(RATE, TOL, 0.5, max_s, MASTER_TO_WMRA, key_initially_on=key_on)


def _angle_to_goal(R: np.ndarray, goal: int) -> np.ndarray:
    M = R @ GOALS[goal].T
    return np.degrees(np.arccos(np.clip((np.trace(M, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def test_the_operator_implements_the_engines_protocol() -> None:
    op = SimulatedOperators(_trials(1, [0]), GOALS, ["a", "b"], _settings())
    assert isinstance(op, BatchOperator)


def test_unassisted_operators_reach_and_hold_the_goal_within_the_time_out() -> None:
    idx = list(range(8))
    targets = [i % 2 for i in idx]
    op = SimulatedOperators(_trials(3, idx), GOALS, ["a", "b"], _settings())
    out = _loop(op, _starts(3, idx, targets, 50.0))
    assert np.isfinite(out["done_t"]).all()
    for b, g in enumerate(targets):
        n = round(out["done_t"][b] * RATE)
        err = _angle_to_goal(out["R"][b, :n], g)
        assert err[0] == pytest.approx(50.0, abs=1e-6)
        # done only after the error stayed under the tolerance for the dwell (0.5 s)
        assert (err[n - round(0.45 * RATE) :] < 6.0).all()
        assert err[-1] < 6.0
    # a person needs a reaction time before moving, and several submovements for 50°
    assert out["done_t"].min() > 1.0


def test_stylus_stays_inside_the_gimbal_range_and_large_rotations_are_reclutched() -> None:
    idx = list(range(6))
    targets = [0] * 6
    op = SimulatedOperators(_trials(5, idx, targets=targets), GOALS, ["a", "b"], _settings())
    # 110° about the WMRA y-axis is a stylus pitch (master x), whose range is only ±64.5°
    sign = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])[:, None]
    tilt = Rotation.from_rotvec(sign * np.array([0.0, math.radians(110.0), 0.0])).as_matrix()
    out = _loop(op, tilt @ GOALS[0])
    assert np.isfinite(out["done_t"]).all()
    dev = Rotation.from_matrix(out["stylus"].reshape(-1, 3, 3)).as_rotvec()
    assert (np.abs(dev) <= half_ranges() + 1e-3).all()
    presses = (out["clutch"][:, 1:] & ~out["clutch"][:, :-1]).sum(axis=1)
    assert (presses >= 1).all()
    # while clutched the gripper stays put, the stylus moves back
    R, clutch = out["R"], out["clutch"]
    b, k = np.argwhere(clutch[:, 1:] & clutch[:, :-1])[len(np.argwhere(clutch[:, 1:])) // 2]
    np.testing.assert_allclose(R[b, k + 1], R[b, k], atol=1e-12)


def test_a_trials_commands_do_not_depend_on_the_rest_of_its_batch() -> None:
    idx = [4, 5, 6, 7]
    targets = [0, 1, 0, 1]
    starts = _starts(9, idx, targets, 40.0)
    batch = _loop(SimulatedOperators(_trials(9, idx), GOALS, ["a", "b"], _settings()), starts)
    alone = _loop(SimulatedOperators(_trials(9, [6]), GOALS, ["a", "b"], _settings()), starts[2:3])
    n = alone["stylus"].shape[1]
    assert np.array_equal(batch["stylus"][2, :n], alone["stylus"][0])
    assert np.array_equal(batch["clutch"][2, :n], alone["clutch"][0])
    assert batch["done_t"][2] == alone["done_t"][0]


def test_the_same_seed_repeats_and_another_seed_differs() -> None:
    idx = [0, 1]
    starts = _starts(2, idx, [0, 1], 30.0)
    a = _loop(SimulatedOperators(_trials(2, idx), GOALS, ["a", "b"], _settings()), starts)
    b = _loop(SimulatedOperators(_trials(2, idx), GOALS, ["a", "b"], _settings()), starts)
    c = _loop(SimulatedOperators(_trials(3, idx), GOALS, ["a", "b"], _settings()), starts)
    assert np.array_equal(a["stylus"], b["stylus"])
    n = min(a["stylus"].shape[1], c["stylus"].shape[1])
    assert not np.array_equal(a["stylus"][:, :n], c["stylus"][:, :n])


def test_the_key_starts_off_and_is_turned_on_when_the_goal_is_shown() -> None:
    idx = list(range(6))
    switch_s = 1.5

    def display(goal: np.ndarray, R: np.ndarray) -> np.ndarray:
        t = display.k / RATE  # type: ignore[attr-defined]
        display.k += 1  # type: ignore[attr-defined]
        return np.where(t < switch_s, 1 - goal, goal).astype(np.int64)

    display.k = 0  # type: ignore[attr-defined]
    op = SimulatedOperators(_trials(4, idx, assisted=True), GOALS, ["a", "b"], _settings())
    out = _loop(op, _starts(4, idx, [i % 2 for i in idx], 40.0), display=display)
    tog = out["toggle"]
    for b in range(len(idx)):
        on = int(np.argmax(tog[b]))
        assert not tog[b, : round(switch_s * RATE)].any()  # off, and the wrong one is shown
        assert switch_s + 0.3 < on / RATE < switch_s + 2.0  # a choice reaction time later
        assert tog[b, on:].all()


def test_pressing_the_key_pauses_the_movement() -> None:
    # the same operators and streams, the goal shown from the start: the key is pressed once;
    # a longer key press delays the trial by at least the difference (the movement pauses)
    idx = list(range(4))
    starts = _starts(5, idx, [i % 2 for i in idx], 40.0)
    done = []
    for press_s in (0.05, 1.5):
        trials = [
            OperatorTrial(
                tr.target,
                tr.change_to,
                tr.assist_available,
                dataclasses.replace(tr.subject, key_press_s=press_s),
                tr.params,
                tr.events_rng,
            )
            for tr in _trials(5, idx, assisted=True)
        ]
        op = SimulatedOperators(trials, GOALS, ["a", "b"], _settings())
        out = _loop(op, starts, display=lambda goal, R: goal.astype(np.int64), s_up=1.0)
        assert out["toggle"][:, -1].all()
        done.append(out["done_t"])
    assert np.all(done[1] - done[0] > 1.0)


def test_the_duration_law_reads_the_gripper_amplitude_not_the_stylus_one() -> None:
    # a learnt gain of 3 makes the stylus turn a third as far; Fitts' term (A and W in the
    # gripper's space) stays, only the peak-speed bound on the stylus can shorten the plan
    idx = list(range(6))
    starts = _starts(9, idx, [i % 2 for i in idx], 40.0)
    plans = []
    for log_gain in (0.0, math.log(3.0)):
        op = SimulatedOperators(_trials(9, idx), GOALS, ["a", "b"], _settings())
        n = len(idx)
        view = OperatorView(
            t_s=np.zeros(n),
            gripper_R=starts,
            gripper_p_m=np.zeros((n, 3)),
            intention=np.full(n, -1, dtype=np.int64),
            assist_active=np.zeros(n, dtype=bool),
            active=np.ones(n, dtype=bool),
        )
        op.reset(view)
        op.values("log_gain")[:] = log_gain
        for b in range(n):
            laws._plan(op.constants, op.state, b, 0.0)
        assert (op.values("phase") == laws.MOVE).all()
        want, dur = op.values("plan_want"), op.values("sub_T")
        amplitude = np.linalg.norm(want, axis=1)  # the gripper rotation wanted
        fitts = op.values("sub_a") + op.values("sub_b") * np.sqrt(amplitude / (2.0 * TOL))
        assert np.all(dur >= fitts - 1e-12)
        plans.append((want.copy(), fitts, dur.copy()))
    (want0, fitts0, T0), (want1, fitts1, T1) = plans
    assert np.allclose(want0, want1)
    assert np.allclose(fitts0, fitts1)  # the gain does not make the task easier
    assert np.all(T1 <= T0 + 1e-12)
    assert np.any(np.isclose(T1, fitts1))  # where Fitts' term decides, it is the same


def test_the_key_turns_wrong_assistance_off_after_a_reaction_time_and_right_on_again() -> None:
    idx = list(range(6))
    switch_s = 1.5

    def display(goal: np.ndarray, R: np.ndarray) -> np.ndarray:
        # the system shows the wrong configuration first, then the right one
        t = display.k / RATE  # type: ignore[attr-defined]
        display.k += 1  # type: ignore[attr-defined]
        return np.where(t < switch_s, 1 - goal, goal).astype(np.int64)

    display.k = 0  # type: ignore[attr-defined]
    settings = _settings(key_on=True)
    op = SimulatedOperators(_trials(4, idx, assisted=True), GOALS, ["a", "b"], settings)
    out = _loop(op, _starts(4, idx, [i % 2 for i in idx], 40.0), display=display)
    tog = out["toggle"]
    assert tog[:, 0].all()  # the key starts on, as this protocol says
    for b in range(len(idx)):
        off = int(np.argmax(~tog[b]))
        on = off + int(np.argmax(tog[b, off:]))
        # a person reacts after a perception delay and a choice reaction time, not at once
        assert 0.3 < off / RATE < 1.5
        assert switch_s + 0.3 < on / RATE < switch_s + 2.0
        assert tog[b, on:].all()  # the right intention stays on
    assert np.isfinite(out["done_t"]).all()


def test_assistance_shown_right_is_never_switched_off() -> None:
    idx = list(range(4))
    op = SimulatedOperators(_trials(6, idx, assisted=True), GOALS, ["a", "b"], _settings())
    out = _loop(
        op,
        _starts(6, idx, [i % 2 for i in idx], 40.0),
        display=lambda goal, R: goal.astype(np.int64),
    )
    for tog in out["toggle"]:
        on = int(np.argmax(tog))
        assert 0 < on / RATE < 1.5
        assert tog[on:].all()
    assert np.isfinite(out["done_t"]).all()


def test_unassisted_trials_have_no_key() -> None:
    op = SimulatedOperators(_trials(6, [0, 1]), GOALS, ["a", "b"], _settings())
    out = _loop(op, _starts(6, [0, 1], [0, 1], 20.0), display=lambda g, R: 1 - g)
    assert not out["toggle"].any()


def test_the_intention_change_comes_midway_and_the_new_goal_is_reached() -> None:
    idx = list(range(6))
    targets = [i % 2 for i in idx]
    op = SimulatedOperators(_trials(8, idx, change=True), GOALS, ["a", "b"], _settings())
    out = _loop(op, _starts(8, idx, targets, 50.0))
    events = [[e for e in ev if e[1] != "movement_onset"] for ev in op.events()]
    assert np.isfinite(out["done_t"]).all()
    for b, g in enumerate(targets):
        assert len(events[b]) == 1
        t, kind, name = events[b][0]
        assert kind == "intention_change"
        assert name == ["a", "b"][1 - g]
        k = round(t * RATE)
        # asked when 40–60 % of the first error was gone, as the operator saw it (its delay
        # is below 0.3 s, so the true error then lies in a slightly wider band)
        seen = _angle_to_goal(out["R"][b, max(k - round(0.3 * RATE), 0) : k + 1], g)
        assert seen.min() <= 0.6 * 50.0 + 1.0
        assert seen.max() >= 0.4 * 50.0 - 1.0
        assert t < out["done_t"][b]
        n = round(out["done_t"][b] * RATE)
        assert _angle_to_goal(out["R"][b, n - 1], 1 - g) < 6.0


def test_scaled_motion_saves_time_and_can_overshoot_without_the_operator_knowing_s_up() -> None:
    idx = list(range(8))
    targets = [i % 2 for i in idx]
    starts = _starts(11, idx, targets, 50.0)

    def overshoot_deg(out: dict[str, np.ndarray]) -> np.ndarray:
        # progress along the initial error direction beyond the goal
        res = []
        for b, g in enumerate(targets):
            e0 = Rotation.from_matrix(GOALS[g] @ starts[b].T).as_rotvec()
            n0 = np.linalg.norm(e0)
            moved = Rotation.from_matrix(out["R"][b] @ starts[b].T).as_rotvec()
            res.append(math.degrees((moved @ (e0 / n0)).max() - n0))
        return np.array(res)

    plain = _loop(SimulatedOperators(_trials(11, idx), GOALS, ["a", "b"], _settings()), starts)
    op = SimulatedOperators(_trials(11, idx, assisted=True), GOALS, ["a", "b"], _settings())
    fast = _loop(op, starts, display=lambda goal, R: goal.astype(np.int64), s_up=3.0)
    assert np.isfinite(plain["done_t"]).all()
    assert np.isfinite(fast["done_t"]).all()
    assert fast["done_t"].mean() < plain["done_t"].mean()
    assert overshoot_deg(fast).max() > max(3.0, overshoot_deg(plain).max())


def test_subjects_differ_and_their_draws_are_reproducible() -> None:
    a = [draw_subject(subject_rng(1, s)) for s in range(5)]
    b = [draw_subject(subject_rng(1, s)) for s in range(5)]
    assert a == b
    assert len({p.peak_speed for p in a}) == 5
    for p in a:
        assert 0.10 <= p.feedback_delay_s <= 0.25
        assert 0.82 <= p.primary_gain <= 0.99


def test_gimbal_limits_are_those_of_the_device_urdf(shared_data) -> None:
    urdf = limits_from_urdf(shared_data / "geomagic.urdf")
    assert urdf == GIMBAL_JOINT_LIMITS_RAD


def test_movement_onset_is_reported_when_the_stylus_starts_to_turn() -> None:
    idx = list(range(6))
    op = SimulatedOperators(_trials(12, idx), GOALS, ["a", "b"], _settings())
    out = _loop(op, _starts(12, idx, [i % 2 for i in idx], 40.0))
    for b, ev in enumerate(op.events()):
        onsets = [e for e in ev if e[1] == "movement_onset"]
        assert len(onsets) == 1
        assert onsets[0][2] == ["a", "b"][idx[b] % 2]
        k = round(onsets[0][0] * RATE)
        turned = np.degrees(
            Rotation.from_matrix(out["stylus"][b] @ out["stylus"][b, 0].T).magnitude()
        )
        assert turned[: k + 1].max() < 0.5  # before: tremor only
        assert turned[k + 1 : k + 1 + round(0.5 * RATE)].max() > 1.0  # after: it moves
