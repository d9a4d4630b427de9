"""Baum–Welch (EM) re-estimation in the log domain: the paper's "alternatively, the value of A
can also be estimated by training" (§II-1).

By default only A is re-estimated, starting from the model's parameters (for example the
eq. 6 matrix with the eqs. 7–8 emissions of a labelled fit); π, the means and the covariances
can be re-estimated too. Every E-step is a forward–backward pass in log space (no scaling
factors, no underflow); the log-likelihood of the data never decreases from one iteration to
the next (EM), up to the ridge added to re-estimated covariances.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol, Self, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.model.errors import ModelError

if TYPE_CHECKING:
    from preshape.model.emission import GaussianEmission

__all__ = ["TrainableHMM", "baum_welch"]

Array = NDArray[np.float64]


class TrainableHMM(Protocol):
    """What EM reads of a model and how it makes the next one: :class:`~model.hmm.GaussianHMM`.

    Stated here, not imported, so that this module does not import ``model.hmm``, which
    imports it (for :meth:`GaussianHMM.fit_baum_welch`): the module graph of ``model`` has no
    circle (the ``acyclic_siblings`` contract of ``[tool.importlinter]``). Each iteration's
    model is made by :meth:`replace` of the starting one, so it is validated as every model is
    and keeps the starting model's names, counts and training record.
    """

    startprob_: Array
    transmat_: Array
    means_: Array
    covars_: Array
    ridge_: float
    transmat_source_: str
    training_: dict[str, Any]
    _emission: GaussianEmission
    _log_startprob: Array
    _log_transmat: Array

    @property
    def n_states(self) -> int: ...

    @property
    def n_features(self) -> int: ...

    def _check_X(self, X: ArrayLike, field: str = "X") -> Array: ...

    def replace(self, **changes: Any) -> Self: ...


#: the model's own type: EM on a GaussianHMM returns a GaussianHMM
M = TypeVar("M", bound=TrainableHMM)


def _logsumexp(a: Array, axis: int) -> Array:
    """log Σ exp along ``axis``: max-shifted, −inf where every term is −inf (no warning).

    The package's one copy (``model.hmm`` had a second, unused). Kept beside
    ``scipy.special.logsumexp``, measured here (scipy 1.17, a paper-like fit: 2 states,
    2 700 frames, 12 iterations of ``"stmc"``):
    scipy's took 9.6 s against this one's 2.4 s (95 µs a call on a 2×2 array against 16 µs:
    its array-API dispatch and the separated maximum term; the forward and backward passes
    call it once per frame), and its ``log1p`` form moves the fitted parameters by up to
    3e-13 (relative), so the model file's bytes would change. The tests hold this one to
    scipy's on drawn arrays.
    """
    m = np.max(a, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(a - m), axis=axis, keepdims=True)) + m
    return np.squeeze(out, axis=axis)


def _expectations(log_pi: Array, log_A: Array, logb: Array) -> tuple[float, Array, Array]:
    """Forward–backward of one sequence: (log-likelihood, (T, N) log γ, (N, N) log Σ_t ξ_t)."""
    T, n = logb.shape
    log_alpha = np.empty((T, n))
    log_beta = np.zeros((T, n))
    log_alpha[0] = log_pi + logb[0]
    for t in range(1, T):
        log_alpha[t] = _logsumexp(log_alpha[t - 1][:, None] + log_A, axis=0) + logb[t]
    for t in range(T - 2, -1, -1):
        log_beta[t] = _logsumexp(log_A + (logb[t + 1] + log_beta[t + 1])[None, :], axis=1)
    log_lik = float(_logsumexp(log_alpha[-1], axis=0))
    log_gamma = log_alpha + log_beta - log_lik
    if T > 1:
        terms = log_alpha[:-1, :, None] + log_A[None] + (logb[1:] + log_beta[1:])[:, None, :]
        log_xi = _logsumexp(terms, axis=0) - log_lik
    else:
        log_xi = np.full((n, n), -np.inf)
    return log_lik, log_gamma, log_xi


def baum_welch(
    model: M,
    sequences: Sequence[ArrayLike],
    *,
    n_iter: int = 100,
    tol: float = 1e-6,
    update: str = "t",
    ridge: float | None = None,
) -> M:
    """Re-estimate a model's parameters by EM on unlabelled sequences.

    Args:
        model: the starting point.
        sequences: K arrays (T_k, D) of observations.
        n_iter: the largest number of iterations (E-step + M-step).
        tol: stop after the iteration whose log-likelihood gain over the previous one is
            below ``tol`` (the M-step of that iteration is kept, as in hmmlearn).
        update: which parameters to re-estimate: any of ``"s"`` (π), ``"t"`` (A), ``"m"``
            (means), ``"c"`` (covariances).
        ridge: λ added to re-estimated covariances (default: the model's ``ridge_``).

    Returns:
        A new model; ``training_["baum_welch"]`` records the iterations, whether it
        converged and the log-likelihood before each M-step; ``transmat_source_`` is
        ``"baum_welch"`` when A was re-estimated.

    Raises:
        ModelError: invalid options or sequences, or a re-estimated covariance that is not
            positive definite.
    """
    if not update or set(update) - set("stmc"):
        raise ModelError(f"update: expected letters from 'stmc', got {update!r}")
    if isinstance(n_iter, bool) or not isinstance(n_iter, int) or n_iter < 1:
        raise ModelError(f"n_iter: expected an integer >= 1, got {n_iter!r}")
    lam = model.ridge_ if ridge is None else float(ridge)
    if not (np.isfinite(lam) and lam >= 0.0):
        raise ModelError(f"ridge: expected a finite number >= 0, got {ridge!r}")
    Xs = [model._check_X(X, f"sequences[{k}]") for k, X in enumerate(sequences)]
    if not Xs:
        raise ModelError("sequences: need at least one sequence")
    current = model
    history: list[float] = []
    converged = False
    n, d = model.n_states, model.n_features
    for _ in range(n_iter):
        log_pi, log_A = current._log_startprob, current._log_transmat
        total = 0.0
        log_xi_sum = np.full((n, n), -np.inf)
        gamma0 = np.zeros(n)
        w_sum = np.zeros(n)
        wx_sum = np.zeros((n, d))
        wxx_sum = np.zeros((n, d, d))
        for X in Xs:
            logb = current._emission.log_density(X)
            log_lik, log_gamma, log_xi = _expectations(log_pi, log_A, logb)
            total += log_lik
            log_xi_sum = np.logaddexp(log_xi_sum, log_xi)
            gamma = np.exp(log_gamma)
            gamma0 += gamma[0]
            w_sum += gamma.sum(axis=0)
            wx_sum += gamma.T @ X
            wxx_sum += np.einsum("tj,tk,tl->jkl", gamma, X, X)
        history.append(total)
        pi, A = current.startprob_, current.transmat_
        means, covars = current.means_, current.covars_
        if "s" in update:
            pi = gamma0 / gamma0.sum()
        if "t" in update:
            counts = np.exp(log_xi_sum)
            rows = counts.sum(axis=1, keepdims=True)
            # a state never left in expectation keeps its row
            A = np.where(rows > 0.0, counts / np.where(rows > 0.0, rows, 1.0), A)
        if "m" in update or "c" in update:
            safe = np.where(w_sum > 0.0, w_sum, 1.0)
            new_means = wx_sum / safe[:, None]
            if "m" in update:
                means = np.where(w_sum[:, None] > 0.0, new_means, means)
            if "c" in update:
                mu = means
                cov = (
                    wxx_sum / safe[:, None, None]
                    - np.einsum("jk,jl->jkl", new_means, mu)
                    - np.einsum("jk,jl->jkl", mu, new_means)
                    + np.einsum("jk,jl->jkl", mu, mu)
                ) + lam * np.eye(d)
                cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
                covars = np.where(w_sum[:, None, None] > 0.0, cov, covars)
        current = model.replace(
            startprob=pi,
            transmat=A,
            means=means,
            covars=covars,
            ridge=lam if "c" in update else model.ridge_,
            transmat_source="baum_welch" if "t" in update else model.transmat_source_,
        )
        if len(history) >= 2 and history[-1] - history[-2] < tol:
            converged = True
            break
    training: dict[str, Any] = dict(model.training_)
    training["baum_welch"] = {
        "update": update,
        "n_iter": len(history),
        "converged": converged,
        "tol": tol if np.isfinite(tol) else None,  # None: ran every iteration
        "log_likelihoods": history,
        "n_sequences": len(Xs),
        "n_frames": int(sum(len(X) for X in Xs)),
    }
    return current.replace(training=training)
