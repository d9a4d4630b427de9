"""The operator's compiled frame update gives the bits of the numpy expressions it replaced.

``datasets.operator.frame`` does the model's per-frame elementwise work row by row. A trial's
numbers must not depend on whether this is done by numpy over the batch or by the compiled
loop (the study's bits, and each trial's independence of its batch), so each function is held
equal, exactly, to the numpy form (the expressions the model evaluated before), on drawn rows
with every phase, live and not, and with NaN and boundary values.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from preshape.datasets.operator.frame import (
    advance_brakes,
    advance_segments,
    advance_timers,
    command,
    perceived_error,
)
from preshape.datasets.operator.model import BRAKE, MOVE, PRESS, RELEASE, RETURN, WAIT
from preshape.datasets.operator.rowmath import exp_map, log_map, matmul, matmul_t, norm3

DT = 1.0 / 450.0
_f = st.floats(-3.0, 3.0, allow_nan=False, width=64)


@st.composite
def _rows(draw: st.DrawFn) -> dict[str, np.ndarray]:
    B = draw(st.integers(1, 9))

    def vec(strategy: st.SearchStrategy[float] = _f) -> np.ndarray:
        return draw(arrays(np.float64, B, elements=strategy))

    return {
        "live": draw(arrays(np.bool_, B)),
        "phase": draw(arrays(np.int64, B, elements=st.integers(0, 7))),
        # sub_t near sub_T and brake_s, so segments and brakes end in some rows
        "sub_t": vec(st.floats(0.0, 1.2)),
        "sub_T": vec(st.floats(0.05, 1.2)),
        "sub_A": vec(),
        "phi": vec(),
        "phi_rate": vec(),
        "brake_rate": vec(),
        "timer": vec(st.floats(-0.01, 0.02)),
    }


def _with_nan(r: dict[str, np.ndarray], name: str) -> dict[str, np.ndarray]:
    r = {k: v.copy() for k, v in r.items()}
    r[name][0] = math.nan
    return r


def _segments_numpy(r: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The model's former numpy form of the submovement update."""
    ph = r["phase"]
    moving = r["live"] & ((ph == MOVE) | (ph == RETURN))
    sub_t = np.where(moving, r["sub_t"] + DT, r["sub_t"])
    t = np.clip(sub_t / r["sub_T"], 0.0, 1.0)
    t3 = t * t * t
    phi = t3 * (10.0 + t * (-15.0 + 6.0 * t)) * r["sub_A"]
    out = {
        "sub_t": sub_t,
        "phi_rate": np.where(moving, (phi - r["phi"]) / DT, r["phi_rate"]),
        "phi": np.where(moving, phi, r["phi"]),
    }
    ended = np.where(moving & (sub_t >= r["sub_T"]), ph, -1)
    return out, ended


@settings(max_examples=200, deadline=None)
@given(_rows(), st.sampled_from([None, "sub_t", "sub_T", "sub_A", "phi"]))
def test_segments_advance_as_the_numpy_form(rows, nan_in) -> None:
    r = rows if nan_in is None else _with_nan(rows, nan_in)
    want, want_ended = _segments_numpy(r)
    got = {k: r[k].copy() for k in ("sub_t", "phi", "phi_rate")}
    ended = np.empty(len(r["phase"]), dtype=np.int64)
    with np.errstate(all="ignore"):
        moved = advance_segments(
            r["live"], r["phase"], got["sub_t"], r["sub_T"], r["sub_A"], got["phi"],
            got["phi_rate"], DT, ended,
        )  # fmt: skip
    for k, v in want.items():
        np.testing.assert_array_equal(got[k], v, err_msg=k)
    np.testing.assert_array_equal(ended, want_ended)
    assert moved == int((r["live"] & np.isin(r["phase"], [MOVE, RETURN])).sum())


@settings(max_examples=200, deadline=None)
@given(_rows(), st.floats(0.05, 0.5), st.sampled_from([None, "sub_t", "phi", "brake_rate"]))
def test_brakes_advance_as_the_numpy_form(rows, brake_s, nan_in) -> None:
    r = rows if nan_in is None else _with_nan(rows, nan_in)
    braking = r["live"] & (r["phase"] == BRAKE)
    sub_t = np.where(braking, r["sub_t"] + DT, r["sub_t"])
    rate = r["brake_rate"] * np.maximum(0.0, 1.0 - sub_t / brake_s)
    phi = np.where(braking, r["phi"] + rate * DT, r["phi"])
    want_stopped = braking & (sub_t >= brake_s)
    got_t, got_phi = r["sub_t"].copy(), r["phi"].copy()
    stopped = np.empty(len(sub_t), dtype=bool)
    n = advance_brakes(r["live"], r["phase"], got_t, got_phi, r["brake_rate"], DT, brake_s, stopped)
    np.testing.assert_array_equal(got_t, sub_t)
    np.testing.assert_array_equal(got_phi, phi)
    np.testing.assert_array_equal(stopped, want_stopped)
    assert n == int(want_stopped.sum())


@settings(max_examples=200, deadline=None)
@given(_rows(), st.booleans())
def test_timers_run_down_as_the_numpy_form(rows, nan_timer) -> None:
    r = _with_nan(rows, "timer") if nan_timer else rows
    ph = r["phase"]
    timed = r["live"] & ((ph == WAIT) | (ph == PRESS) | (ph == RELEASE))
    timer = np.where(timed, r["timer"] - DT, r["timer"])
    want_expired = timed & (timer <= 0.0)
    got = r["timer"].copy()
    expired = np.empty(len(ph), dtype=bool)
    assert advance_timers(r["live"], ph, got, DT, expired) == int(want_expired.sum())
    np.testing.assert_array_equal(got, timer)
    np.testing.assert_array_equal(expired, want_expired)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 6), st.integers(0, 2**32 - 1), st.floats(0.0, 60.0))
def test_the_stylus_command_is_the_numpy_form(B, seed, t_s) -> None:
    """Tremor and drift (the C library's sin and cos, as numpy's float64 sin and cos)."""
    rng = np.random.default_rng(seed)
    t = np.full(B, t_s)
    phi = rng.normal(0.0, 1.0, B)
    tremor_f = rng.uniform(8.0, 12.0, (B, 2)) * (2.0 * math.pi)
    tremor_ph = rng.uniform(0.0, 2.0 * math.pi, (B, 2))
    scale = rng.uniform(0.0, 0.01, B) / math.sqrt(2.0)
    seg_R, K1, K2 = (rng.normal(0.0, 1.0, (B, 3, 3)) for _ in range(3))
    drift_a = rng.uniform(0.0, 0.002, (B, 3, 3))
    drift_f = rng.uniform(0.05, 0.5, (B, 3, 3)) * (2.0 * math.pi)
    drift_ph = rng.uniform(0.0, 2.0 * math.pi, (B, 3, 3))
    R, p = command(t, phi, tremor_f, tremor_ph, scale, seg_R, K1, K2, drift_a, drift_f, drift_ph)

    tt = t[:, None]
    osc = np.sin(tremor_f * tt + tremor_ph)
    a = (phi + (osc[:, 0] + osc[:, 1]) * scale)[:, None, None]
    want_R = seg_R + np.sin(a) * K1 + (1.0 - np.cos(a)) * K2
    w = drift_a * np.sin(drift_f * tt[:, :, None] + drift_ph)
    np.testing.assert_array_equal(R, want_R)
    np.testing.assert_array_equal(p, w[:, :, 0] + w[:, :, 1] + w[:, :, 2])


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 8), st.integers(0, 2**32 - 1))
def test_the_perceived_error_is_log_map_of_the_goal_against_the_seen_pose(B, seed) -> None:
    """``log_map(matmul_t(goals[goal], R_seen))`` and its norm, bit for bit, with rows at the
    goal (θ = 0), just off it (the series branch), at and near π (log_map's own branch)."""
    rng = np.random.default_rng(seed)
    goals = exp_map(rng.normal(0.0, 1.5, (3, 3)))
    goal = rng.integers(0, 3, B)
    angle = rng.choice([0.0, 1e-7, 0.3, 2.0, math.pi - 1e-8, math.pi], B)
    axis = rng.normal(0.0, 1.0, (B, 3))
    axis /= norm3(axis)[:, None]
    # R_seen = exp(angle·axis)ᵀ G: the error rotation G R_seenᵀ is that angle about that axis
    E = exp_map(angle[:, None] * axis)
    R_seen = np.ascontiguousarray(matmul(np.swapaxes(E, -1, -2), goals[goal]))
    want = log_map(matmul_t(goals[goal], R_seen))
    err_vec, err = perceived_error(goals, goal, R_seen)
    np.testing.assert_array_equal(err_vec, want)
    np.testing.assert_array_equal(err, norm3(want))
    np.testing.assert_allclose(err, angle, atol=1e-6)
