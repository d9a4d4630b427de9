"""The HMM forward filter (log domain) against filterpy's discrete Bayes filter (linear domain).

filterpy's ``discrete_bayes.predict`` moves a belief by a shift kernel over a circular state
space, which is an HMM whose transition matrix is circulant: a_ij = kernel[m] when
j = i + offset + m − ⌊len/2⌋ (mod N). ``discrete_bayes.update`` multiplies by the likelihood
and normalises. On short sequences where the linear-domain products do not underflow, the two
must give the same posteriors p(q_t | o_1..o_t) as ``GaussianHMM.filter`` and as the online
filter decoder's ``log_scores``.
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy import discrete_bayes

from preshape.model import GaussianHMM


def circulant_transmat(n: int, offset: int, kernel: list[float]) -> np.ndarray:
    """The transition matrix of a shift kernel on n circular states (rows: from, cols: to)."""
    A = np.zeros((n, n))
    centre = len(kernel) // 2
    for i in range(n):
        for m, p in enumerate(kernel):
            A[i, (i + offset + m - centre) % n] += p
    return A


def linear_domain_filter(
    startprob: np.ndarray, offset: int, kernel: list[float], likelihood: np.ndarray
) -> np.ndarray:
    """Posteriors by filterpy: update with o_1 from π, then predict → update per frame."""
    post = discrete_bayes.update(likelihood[0], startprob.copy())
    out = [post]
    for lik in likelihood[1:]:
        prior = discrete_bayes.predict(out[-1], offset, kernel, mode="wrap")
        out.append(discrete_bayes.update(lik, prior))
    return np.array(out)


CASES = [
    (3, 0, [0.1, 0.8, 0.1]),
    (4, 1, [0.05, 0.7, 0.25]),
    (5, 0, [0.1, 0.2, 0.4, 0.2, 0.1]),
]


def _model(n: int, offset: int, kernel: list[float], seed: int) -> GaussianHMM:
    rng = np.random.default_rng(seed)
    means = rng.uniform(-1.0, 1.0, (n, 2))
    covars = np.stack([np.diag(rng.uniform(0.2, 0.5, 2)) for _ in range(n)])
    startprob = rng.dirichlet(np.ones(n))
    return GaussianHMM(startprob, circulant_transmat(n, offset, kernel), means, covars)


@pytest.mark.parametrize(("n", "offset", "kernel"), CASES)
def test_the_forward_filter_equals_the_discrete_bayes_filter(
    n: int, offset: int, kernel: list[float]
) -> None:
    hmm = _model(n, offset, kernel, seed=n)
    rng = np.random.default_rng(100 + n)
    X = rng.normal(0.0, 0.8, (25, 2))
    likelihood = np.exp(hmm.log_emission(X))
    assert likelihood.min() > 1e-100  # the linear domain is safe on this case
    # predict with the kernel is the transition matrix's prior, p_t⁻ = p_{t−1} A
    p = rng.dirichlet(np.ones(n))
    np.testing.assert_allclose(
        discrete_bayes.predict(p, offset, kernel, mode="wrap"), p @ hmm.transmat_, atol=1e-15
    )
    expected = linear_domain_filter(hmm.startprob_, offset, kernel, likelihood)
    np.testing.assert_allclose(np.exp(hmm.filter(X)), expected, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize(("n", "offset", "kernel"), CASES)
def test_the_online_filter_decoder_scores_are_the_discrete_bayes_posteriors(
    n: int, offset: int, kernel: list[float]
) -> None:
    hmm = _model(n, offset, kernel, seed=10 + n)
    rng = np.random.default_rng(200 + n)
    X = rng.normal(0.0, 0.8, (25, 2))
    expected = linear_domain_filter(hmm.startprob_, offset, kernel, np.exp(hmm.log_emission(X)))
    decoder = hmm.online(window=5, decoder="filter", threshold=0.5, batch=1)
    state = -1
    for t, o in enumerate(X):
        decoder.step_batch(o[None, :])
        np.testing.assert_allclose(
            np.exp(decoder.log_scores[0]), expected[t], rtol=1e-10, atol=1e-14
        )
        # the online state moves to the argmax once its posterior reaches the threshold
        if expected[t].max() >= 0.5:
            state = int(np.argmax(expected[t]))
        assert int(decoder.states[0]) == state


def test_the_log_domain_filter_survives_where_the_linear_domain_underflows() -> None:
    hmm = _model(3, 0, [0.1, 0.8, 0.1], seed=1)
    far = np.full((4, 2), 40.0)  # likelihoods of exp(−1e3): zero in float64
    assert np.exp(hmm.log_emission(far)).max() == 0.0
    post = np.exp(hmm.filter(far))
    np.testing.assert_allclose(post.sum(axis=1), 1.0, rtol=1e-12)
