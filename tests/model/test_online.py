"""The online decoder: exactly the paper's one Viterbi run per frame, batched, windowed."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal

from preshape.model import GaussianHMM, ModelError, paper_transmat
from preshape.model.online import windowed_intention, windowed_intention_rows
from tests.model.test_hmm import random_model, reference, sample


def overlapping_model(n: int, seed: int) -> GaussianHMM:
    """Emissions that overlap strongly, so the prefix path's last state changes often."""
    return random_model(np.random.default_rng(seed), n, spread=0.6)


@pytest.mark.parametrize("n", [2, 3, 5])
def test_online_viterbi_equals_prefix_decoding(n: int) -> None:
    model = overlapping_model(n, seed=10 + n)
    X = sample(model, 300, seed=n)
    ref = reference(model)
    dec = model.online(window=7)
    changes = 0
    previous = None
    for t in range(len(X)):
        state, _ = dec.step(X[t])
        _, path = ref.decode(X[: t + 1], algorithm="viterbi")
        # ties of the final state go to the first index in both; continuous data has none
        assert state == path[-1], f"frame {t}"
        changes += previous is not None and state != previous
        previous = state
    assert changes >= 5  # the test exercises switching, not one constant state


@pytest.mark.parametrize(
    ("n", "decoder", "rule"),
    [
        (2, "viterbi", "majority"),  # N = D = 2 takes the unrolled scalar path
        (2, "filter", "mean"),
        (3, "viterbi", "majority"),
        (3, "viterbi", "mean"),
        (3, "filter", "majority"),
    ],
)
def test_batched_equals_single_decoders_bit_for_bit(n: int, decoder: str, rule: str) -> None:
    model = overlapping_model(n, seed=4)
    B, T = 6, 250
    Xs = [sample(model, T, seed=50 + b) for b in range(B)]
    rng = np.random.default_rng(9)
    active = rng.random((T, B)) < 0.8
    batch = model.online(window=11, rule=rule, decoder=decoder, threshold=0.7, batch=B)
    singles = [model.online(window=11, rule=rule, decoder=decoder, threshold=0.7) for _ in Xs]
    cursor = np.zeros(B, dtype=int)
    for t in range(T):
        obs = np.full((B, n), np.nan)
        for b in range(B):
            obs[b] = Xs[b][cursor[b]]
        states, intentions = batch.step_batch(obs, active=active[t])
        for b in range(B):
            if active[t, b]:
                singles[b].step(Xs[b][cursor[b]])
                cursor[b] += 1
            assert states[b] == singles[b].states[0]
            assert intentions[b] == singles[b].intentions[0]
        expected = np.concatenate([s.log_scores for s in singles])
        np.testing.assert_array_equal(batch.log_scores, expected)


@pytest.mark.parametrize("n", [2, 4])
def test_run_equals_step(n: int) -> None:
    model = overlapping_model(n, seed=2)
    X = sample(model, 500, seed=1)
    a = model.online(window=20)
    states, intentions = a.run(X)
    b = model.online(window=20)
    stepped = np.array([b.step(x) for x in X])
    np.testing.assert_array_equal(states, stepped[:, 0])
    np.testing.assert_array_equal(intentions, stepped[:, 1])
    np.testing.assert_array_equal(a.log_scores, b.log_scores)
    batch = model.online(window=20, batch=1)
    for x in X:
        batch.step_batch(x[None])
    np.testing.assert_array_equal(batch.log_scores, a.log_scores)


def brute_force_intention(states: list[int], n: int, W: int, rule: str) -> list[int]:
    """The documented window rule, computed by rescanning the window at every frame."""
    out: list[int] = []
    prev = -1
    for t in range(len(states)):
        if t + 1 < W:
            out.append(-1)
            continue
        win = states[t + 1 - W : t + 1]
        counted = [s for s in win if s >= 0]
        if not counted:
            prev = -1
            out.append(prev)
            continue
        last_seen = {s: i for i, s in enumerate(win) if s >= 0}
        if rule == "majority":
            counts = [counted.count(j) for j in range(n)]
            tied = [j for j in range(n) if counts[j] == max(counts)]
        else:
            mean = sum(counted) / len(counted)
            lo = int(np.floor(mean))
            tied = [lo, lo + 1] if mean - lo == 0.5 else [round(mean)]
        choice = prev if prev in tied else max(tied, key=lambda j: (last_seen.get(j, -1), -j))
        prev = choice
        out.append(choice)
    return out


@pytest.mark.parametrize(
    ("n", "rule"), [(2, "majority"), (2, "mean"), (4, "majority"), (3, "mean")]
)
@pytest.mark.parametrize("W", [1, 4, 10])
def test_window_rule_against_a_rescan(n: int, rule: str, W: int) -> None:
    model = overlapping_model(n, seed=30 + n)
    X = sample(model, 400, seed=W)
    states, intentions = model.online(window=W, rule=rule).run(X)
    assert intentions.tolist() == brute_force_intention(states.tolist(), n, W, rule)


def test_mean_rule_equals_majority_for_two_states() -> None:
    model = overlapping_model(2, seed=8)
    X = sample(model, 2_000, seed=8)
    _, maj = model.online(window=10, rule="majority").run(X)
    _, mean = model.online(window=10, rule="mean").run(X)
    np.testing.assert_array_equal(maj, mean)


def test_warm_up_is_undecided_then_decided() -> None:
    model = GaussianHMM([0.5, 0.5], paper_transmat(2), [[1.0, -1.0], [-1.0, 1.0]], [np.eye(2)] * 2)
    X = np.tile([[1.0, -1.0]], (100, 1))
    states, intentions = model.online(window=100).run(X)
    assert np.all(states == 0)
    assert np.all(intentions[:99] == -1)
    assert intentions[99] == 0


def test_filter_decoder_follows_the_forward_posterior() -> None:
    model = overlapping_model(3, seed=12)
    X = sample(model, 400, seed=12)
    post = np.exp(model.filter(X))
    dec = model.online(window=5, decoder="filter", threshold=0.8)
    states, _ = dec.run(X)
    prev = -1
    for t in range(len(X)):
        expected = int(post[t].argmax()) if post[t].max() >= 0.8 else prev
        assert states[t] == expected
        prev = expected
    np.testing.assert_allclose(np.exp(dec.log_scores[0]), post[-1], rtol=1e-9)


def test_online_log_scores_are_normalised_delta() -> None:
    model = overlapping_model(3, seed=1)
    X = sample(model, 50, seed=1)
    dec = model.online()
    dec.run(X)
    scores = dec.log_scores
    assert scores.shape == (1, 3)
    assert scores.max() == 0.0
    # the normalised scores are the unnormalised Viterbi lattice minus its maximum
    logb = np.stack(
        [multivariate_normal(model.means_[j], model.covars_[j]).logpdf(X) for j in range(3)], 1
    )
    lattice = np.log(model.startprob_) + logb[0]
    for t in range(1, len(X)):
        lattice = (lattice[:, None] + np.log(model.transmat_)).max(axis=0) + logb[t]
    np.testing.assert_allclose(scores[0], lattice - lattice.max(), rtol=1e-9, atol=1e-9)


def test_reset_and_inactive_rows_and_errors() -> None:
    model = overlapping_model(2, seed=3)
    X = sample(model, 30, seed=3)
    dec = model.online(window=5, batch=2)
    dec.step_batch(np.stack([X[0], X[0]]))
    before = dec.log_scores
    dec.step_batch(np.stack([X[1], [np.nan, np.nan]]), active=[True, False])
    after = dec.log_scores
    np.testing.assert_array_equal(after[1], before[1])
    assert dec.frames_seen.tolist() == [2, 1]
    dec.reset()
    assert dec.frames_seen.tolist() == [0, 0]
    assert dec.states.tolist() == [-1, -1]
    dec.reset(batch=3)
    assert dec.batch == 3
    with pytest.raises(ModelError, match="O"):
        dec.step_batch(np.zeros((2, 2)))
    with pytest.raises(ModelError, match="finite"):
        dec.step_batch(np.full((3, 2), np.nan))
    with pytest.raises(ModelError, match="step_batch"):
        dec.step(X[0])
    with pytest.raises(ModelError, match="window"):
        model.online(window=0)
    with pytest.raises(ModelError, match="rule"):
        model.online(rule="median")  # type: ignore[arg-type]


def test_exact_ties_go_to_the_first_state_like_hmmlearn() -> None:
    # identical emissions and a symmetric A: δ_t ties exactly between the two states
    model = GaussianHMM([0.5, 0.5], paper_transmat(2), [[0.2, -0.1]] * 2, [np.eye(2)] * 2)
    X = np.random.default_rng(0).normal(size=(40, 2))
    states, _ = model.online(window=3).run(X)
    assert np.all(states == 0)
    for t in (0, 9, 39):
        _, path = reference(model).decode(X[: t + 1], algorithm="viterbi")
        assert path[-1] == states[t]


def test_emission_is_bit_identical_across_shapes() -> None:
    for n in (2, 5):
        check_emission_shapes(overlapping_model(n, seed=6), n)


def check_emission_shapes(model: GaussianHMM, n: int) -> None:
    X = sample(model, 64, seed=6)
    whole = model.log_emission(X)
    np.testing.assert_array_equal(model.log_emission(X.reshape(8, 8, n)).reshape(64, n), whole)
    for t in (0, 17, 63):
        np.testing.assert_array_equal(model.log_emission(X[t]), whole[t])
        np.testing.assert_array_equal(model.log_emission(X[t : t + 1])[0], whole[t])
        assert model._emission.log_density_one(X[t].tolist()) == whole[t].tolist()


@settings(max_examples=300, deadline=None)
@given(
    data=st.data(),
    n=st.integers(1, 6),
    window=st.integers(1, 30),
    mean_rule=st.booleans(),
    rows=st.integers(1, 5),
)
def test_the_batched_window_rule_is_the_scalar_rule(
    data: st.DataObject, n: int, window: int, mean_rule: bool, rows: int
) -> None:
    """windowed_intention_rows gives, row by row, what windowed_intention gives."""
    counts = np.zeros((rows, n + 1), dtype=np.int64)
    last = np.full((rows, n + 1), -1, dtype=np.int64)
    prev = np.empty(rows, dtype=np.int64)
    seen = np.empty(rows, dtype=np.int64)
    for r in range(rows):
        seen[r] = data.draw(st.integers(0, 3 * window))
        # the window's codes (a state, or n for "no state"), oldest first
        codes = data.draw(st.lists(st.integers(0, n), min_size=window, max_size=window))
        counts[r] = np.bincount(codes, minlength=n + 1)
        base = seen[r] - window
        for k, c in enumerate(codes):
            last[r, c] = base + k
        for j in np.flatnonzero(counts[r] == 0):
            last[r, j] = data.draw(st.integers(-1, max(base - 1, -1)))  # before the window
        prev[r] = data.draw(st.integers(-1, n - 1))
    expected = [
        windowed_intention(counts[r].tolist(), last[r].tolist(), int(prev[r]), int(seen[r]),
                           window, mean_rule)
        for r in range(rows)
    ]  # fmt: skip
    got = windowed_intention_rows(counts, last, prev, seen, window, mean_rule)
    assert got.tolist() == expected
    decided = (seen > window) & (counts[:, n] == 0) & (prev >= 0)
    if not mean_rule and decided.all():
        fast = windowed_intention_rows(counts, last, prev, seen, window, False, all_decided=True)
        assert fast.tolist() == expected
