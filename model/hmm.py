"""The paper's Gaussian hidden Markov model (eqs. 2–8): fitting, decoding, filtering, its file.

States are grasp configurations, observations the projections of eq. 1, emissions full-
covariance Gaussians (eq. 5). Parameters are validated in one place (``_validate``, called by
the constructor); every other entry point builds its result through the constructor.

Model file (``to_json`` / ``save``), a JSON object, keys sorted, floats written with Python's
``repr`` so they read back bit-identical, no NaN or infinity:

==================  =========================================================================
``format``          ``"preshape.hmm"``
``version``         ``1``
``covariance_type`` ``"full"``
``n_states``        N
``n_features``      D (D = N for the paper's observations)
``names``           N configuration names, in state order
``startprob``       π, N floats (eq. 2)
``transmat``        A, N×N floats, rows sum to 1 (eq. 3)
``means``           μ_j, N×D floats (eq. 7)
``covars``          Σ_j, N×D×D floats as used: eq. 8 plus ``ridge``·I
``ridge``           λ added to the diagonal of every Σ_j at fitting time (0 if given)
``n_train``         per-state number of training frames τ_j, or null
``transmat_source`` how A was obtained: ``"paper"`` (eq. 6), ``"counted"`` (labelled
                    transitions), ``"given"``, or ``"baum_welch"``
``training``        a JSON object with details of the fit (e.g. the Baum–Welch log-likelihood
                    history); informational
==================  =========================================================================
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.jsonio import DuplicateKeyError, loads_strict
from preshape.model.arrays import as_float_array
from preshape.model.baum_welch import baum_welch
from preshape.model.emission import GaussianEmission
from preshape.model.errors import ModelError
from preshape.model.online import OnlineDecoder

if TYPE_CHECKING:
    import os

__all__ = ["FORMAT", "VERSION", "GaussianHMM", "HMMKernelArrays", "paper_transmat"]

Array = NDArray[np.float64]

FORMAT = "preshape.hmm"
VERSION = 1
#: the most a model file may hold: a model is K means, K covariances of D x D and K x K
#: transitions as JSON (~1 KiB for the smoke study, ~25 bytes a number: 10 states of 60
#: features are ~1 MiB), so 16 MiB is ample margin while /dev/zero or a huge file is refused
MAX_MODEL_BYTES = 16 << 20
_SOURCES = ("paper", "counted", "given", "baum_welch")
_SUM_TOL = 1e-8


def paper_transmat(n: int) -> Array:
    """A of eq. 6: 0.9 on the diagonal, 0.1/(N − 1) elsewhere."""
    if n < 2:
        raise ModelError(f"transmat: eq. 6 needs N >= 2 states, got {n}")
    A = np.full((n, n), 0.1 / (n - 1))
    np.fill_diagonal(A, 0.9)
    return A


def _log(x: Array) -> Array:
    with np.errstate(divide="ignore"):
        return np.log(x)


class HMMKernelArrays(NamedTuple):
    """The arrays one online decoding step reads, for a compiled frame step (``replay.kernel``).

    Fresh contiguous float64 copies, so a kernel can hold them while the model is replaced.

    Attributes:
        log_startprob: (N,) log π (eq. 2).
        log_transmat: (N, N) log A (eq. 3), −inf where a_ij = 0.
        transmat: (N, N) A itself (the filter decoder's prediction sums probabilities).
        wt: (D, D·N) the emission's W_j columns: wt[k, r·N + j] = W_j[r, k] (eq. 5, see
            :class:`~model.emission.GaussianEmission`).
        bias: (D·N,) (W_j μ_j)_r at r·N + j.
        lognorm: (N,) c_j, so log b_j(o) = c_j − Σ_r (Σ_{k ≤ r} o_k W_j[r, k] − (W_j μ_j)_r)².
    """

    log_startprob: Array
    log_transmat: Array
    transmat: Array
    wt: Array
    bias: Array
    lognorm: Array


class GaussianHMM:
    """A Gaussian HMM with full covariances.

    Args:
        startprob: (N,) π (eq. 2).
        transmat: (N, N) A, a_ij = P(q_{t+1} = j | q_t = i) (eq. 3).
        means: (N, D) μ_j.
        covars: (N, D, D) Σ_j, symmetric positive definite.
        names: configuration names, one per state (default ``state_0`` … ``state_{N−1}``).
        ridge: the λ that was added to every Σ_j (recorded, not applied here).
        n_train: per-state training frame counts, if fitted.
        transmat_source: how A was obtained (see the module docstring).
        training: JSON-ready details of the fit.

    Raises:
        ModelError: any inconsistent parameter; the message names the field.
    """

    def __init__(
        self,
        startprob: ArrayLike,
        transmat: ArrayLike,
        means: ArrayLike,
        covars: ArrayLike,
        *,
        names: Sequence[str] | None = None,
        ridge: float = 0.0,
        n_train: Sequence[int] | None = None,
        transmat_source: str = "given",
        training: dict[str, Any] | None = None,
    ) -> None:
        self._validate(
            startprob, transmat, means, covars, names, ridge, n_train, transmat_source, training
        )
        self._emission = GaussianEmission(self.means_, self.covars_)
        self._log_startprob = _log(self.startprob_)
        self._log_transmat = _log(self.transmat_)

    # ---- validation: the one place --------------------------------------------------------

    def _validate(
        self,
        startprob: ArrayLike,
        transmat: ArrayLike,
        means: ArrayLike,
        covars: ArrayLike,
        names: Sequence[str] | None,
        ridge: float,
        n_train: Sequence[int] | None,
        transmat_source: str,
        training: dict[str, Any] | None,
    ) -> None:
        def as_array(value: ArrayLike, field: str) -> Array:
            try:
                a = np.array(value, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ModelError(f"{field}: expected an array of numbers ({exc})") from None
            if not np.all(np.isfinite(a)):
                raise ModelError(f"{field}: values must be finite")
            a.setflags(write=False)
            return a

        pi = as_array(startprob, "startprob")
        A = as_array(transmat, "transmat")
        mu = as_array(means, "means")
        cov = as_array(covars, "covars")
        if pi.ndim != 1 or pi.size < 1:
            raise ModelError(f"startprob: expected shape (N,), got {pi.shape}")
        n = pi.size
        if mu.ndim != 2 or mu.shape[0] != n or mu.shape[1] < 1:
            raise ModelError(f"means: expected shape ({n}, D), got {mu.shape}")
        d = mu.shape[1]
        if A.shape != (n, n):
            raise ModelError(f"transmat: expected shape ({n}, {n}), got {A.shape}")
        if cov.shape != (n, d, d):
            raise ModelError(f"covars: expected shape ({n}, {d}, {d}), got {cov.shape}")
        if np.any(pi < 0.0) or abs(pi.sum() - 1.0) > _SUM_TOL:
            raise ModelError(f"startprob: must be non-negative and sum to 1, got sum {pi.sum()!r}")
        if np.any(A < 0.0):
            raise ModelError("transmat: probabilities must be non-negative")
        bad = np.flatnonzero(np.abs(A.sum(axis=1) - 1.0) > _SUM_TOL)
        if bad.size:
            raise ModelError(f"transmat: row {int(bad[0])} sums to {A[bad[0]].sum()!r}, expected 1")
        if names is None:
            names_t = tuple(f"state_{j}" for j in range(n))
        else:
            if not isinstance(names, (list, tuple)) or not all(isinstance(s, str) for s in names):
                raise ModelError(f"names: expected a list of strings, got {names!r}")
            names_t = tuple(names)
            if len(names_t) != n or len(set(names_t)) != n:
                raise ModelError(f"names: expected {n} unique names, got {list(names_t)}")
        for j in range(n):
            S = cov[j]
            scale = max(1.0, float(np.max(np.abs(S))))
            if np.max(np.abs(S - S.T)) > 1e-10 * scale:
                raise ModelError(f"covars[{j}] (state {names_t[j]!r}): not symmetric")
            try:
                np.linalg.cholesky(S)
            except np.linalg.LinAlgError:
                raise ModelError(
                    f"covars[{j}] (state {names_t[j]!r}): not positive definite"
                ) from None
        if not (isinstance(ridge, (int, float)) and math.isfinite(ridge) and ridge >= 0.0):
            raise ModelError(f"ridge: expected a finite number >= 0, got {ridge!r}")
        counts: tuple[int, ...] | None = None
        if n_train is not None:
            try:
                counts = tuple(int(c) for c in n_train)
            except (TypeError, ValueError):
                raise ModelError(f"n_train: expected {n} integers, got {n_train!r}") from None
            if len(counts) != n or min(counts) < 0 or list(counts) != list(n_train):
                raise ModelError(f"n_train: expected {n} integers >= 0, got {n_train!r}")
        if transmat_source not in _SOURCES:
            raise ModelError(
                f"transmat_source: expected one of {_SOURCES}, got {transmat_source!r}"
            )
        if training is None:
            training = {}
        if not isinstance(training, dict):
            raise ModelError(f"training: expected a JSON object, got {type(training).__name__}")
        try:
            training = json.loads(json.dumps(training, allow_nan=False))
        except (TypeError, ValueError) as exc:
            raise ModelError(f"training: not JSON-serialisable ({exc})") from None

        self.startprob_: Array = pi
        self.transmat_: Array = A
        self.means_: Array = mu
        self.covars_: Array = cov
        self.names: tuple[str, ...] = names_t
        self.ridge_: float = float(ridge)
        self.n_train_: tuple[int, ...] | None = counts
        self.transmat_source_: str = transmat_source
        self.training_: dict[str, Any] = training

    def replace(self, **changes: Any) -> GaussianHMM:
        """A new model with some constructor arguments changed, the others kept (validated again).

        Re-estimating A, swapping in a sweep's A or annotating ``training`` each change one or
        two fields; this keeps the rest (names, ridge, counts, provenance) from being dropped
        by a hand-written copy.

        Args:
            **changes: any of ``startprob``, ``transmat``, ``means``, ``covars``, ``names``,
                ``ridge``, ``n_train``, ``transmat_source``, ``training``.

        Raises:
            ModelError: an unknown argument, or the new parameters are invalid.
        """
        current: dict[str, Any] = {
            "startprob": self.startprob_,
            "transmat": self.transmat_,
            "means": self.means_,
            "covars": self.covars_,
            "names": self.names,
            "ridge": self.ridge_,
            "n_train": self.n_train_,
            "transmat_source": self.transmat_source_,
            "training": self.training_,
        }
        if unknown := sorted(set(changes) - set(current)):
            raise ModelError(f"replace: unknown argument(s) {unknown}; known: {sorted(current)}")
        current.update(changes)
        startprob, transmat, means, covars = (
            current.pop(k) for k in ("startprob", "transmat", "means", "covars")
        )
        return GaussianHMM(startprob, transmat, means, covars, **current)

    # ---- shape helpers --------------------------------------------------------------------

    @property
    def n_states(self) -> int:
        """N."""
        return self.startprob_.size

    @property
    def n_features(self) -> int:
        """D, the length of an observation vector."""
        return self.means_.shape[1]

    def _check_X(self, X: ArrayLike, field: str = "X") -> Array:
        a = as_float_array(X, field)
        if a.ndim != 2 or a.shape[1] != self.n_features or a.shape[0] < 1:
            raise ModelError(f"{field}: expected shape (T >= 1, {self.n_features}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ModelError(f"{field}: observations must be finite")
        return a

    # ---- fitting --------------------------------------------------------------------------

    @classmethod
    def fit_labelled(
        cls,
        sequences: Sequence[ArrayLike],
        labels: Sequence[int | ArrayLike],
        *,
        transmat: Literal["paper", "counted"] | ArrayLike = "paper",
        ridge: float = 1e-6,
        names: Sequence[str] | None = None,
        mask: ArrayLike | None = None,
        pseudocount: float = 1.0,
    ) -> GaussianHMM:
        """Fit from labelled training sequences (paper §II-1, §IV-A-1).

        μ_j and Σ_j are the maximum-likelihood mean and covariance (1/τ, eqs. 7–8) of all
        frames labelled j, pooled over the sequences; ``ridge``·I is then added to every Σ_j
        (Σ_j is singular for N > 3 or opposite alignment vectors, because O is a linear image
        of a 3-vector), and recorded. π is uniform over the configurations not masked out.

        Args:
            sequences: K arrays (T_k, D) of observations.
            labels: K labels: one state index per sequence (the trial's target), or one
                (T_k,) integer array per sequence (per-frame labels).
            transmat: ``"paper"`` (eq. 6), ``"counted"`` (transitions between consecutive
                labelled frames, plus ``pseudocount`` in every cell, rows normalised), or an
                (N, N) array.
            ridge: λ ≥ 0 added to every Σ_j.
            names: configuration names; N = len(names), else N = 1 + the largest label.
            mask: (N,) booleans, True for configurations that are impossible (π_j = 0).
            pseudocount: added to every transition count for ``"counted"``.

        Returns:
            The fitted model (``n_train_`` = frames per state).

        Raises:
            ModelError: mismatched inputs, a state without training frames, a Σ_j that is
                not positive definite even with the ridge, or an invalid A.
        """
        if len(sequences) != len(labels) or len(sequences) == 0:
            raise ModelError(
                f"labels: expected one label per sequence, got {len(labels)} labels for "
                f"{len(sequences)} sequences"
            )
        Xs: list[Array] = []
        Ls: list[NDArray[np.int64]] = []
        for k, (seq, lab) in enumerate(zip(sequences, labels, strict=True)):
            X = as_float_array(seq, f"sequences[{k}]")
            if X.ndim != 2 or X.shape[0] < 1 or (Xs and X.shape[1] != Xs[0].shape[1]):
                raise ModelError(f"sequences[{k}]: expected shape (T, D), got {X.shape}")
            if not np.all(np.isfinite(X)):
                raise ModelError(f"sequences[{k}]: observations must be finite")
            lab_a = np.asarray(lab)
            if lab_a.ndim == 0:
                lab_a = np.full(X.shape[0], lab_a)
            if lab_a.shape != (X.shape[0],) or not np.issubdtype(lab_a.dtype, np.integer):
                raise ModelError(
                    f"labels[{k}]: expected an integer or {X.shape[0]} integers, got {lab!r}"
                )
            Xs.append(X)
            Ls.append(lab_a.astype(np.int64))
        lab_all = np.concatenate(Ls)
        X_all = np.concatenate(Xs)
        n = len(names) if names is not None else int(lab_all.max()) + 1
        if lab_all.min() < 0 or lab_all.max() >= n:
            raise ModelError(f"labels: state indices must lie in [0, {n}), got {lab_all.max()}")
        state_names = tuple(names) if names is not None else tuple(f"state_{j}" for j in range(n))
        d = X_all.shape[1]
        means = np.empty((n, d))
        covars = np.empty((n, d, d))
        n_train = []
        for j in range(n):
            K = X_all[lab_all == j]
            tau = K.shape[0]
            if tau == 0:
                raise ModelError(f"labels: state {j} ({state_names[j]!r}) has no training frames")
            means[j] = K.sum(axis=0) / tau  # eq. 7
            Xd = K - means[j]
            covars[j] = (Xd.T @ Xd) / tau + ridge * np.eye(d)  # eq. 8, plus the ridge
            covars[j] = 0.5 * (covars[j] + covars[j].T)
            n_train.append(tau)
        pi = np.ones(n)
        if mask is not None:
            m = np.asarray(mask, dtype=bool)
            if m.shape != (n,) or m.all():
                raise ModelError(f"mask: expected {n} booleans, not all True, got {mask!r}")
            pi[m] = 0.0
        pi /= pi.sum()
        training: dict[str, Any] = {
            "n_sequences": [int(sum(int(np.any(j == L)) for L in Ls)) for j in range(n)],
            "covariance": "eq. 8 (1/tau, pooled per state) + ridge * I",
        }
        if isinstance(transmat, str) and transmat == "paper":
            A, source = paper_transmat(n), "paper"
        elif isinstance(transmat, str) and transmat == "counted":
            if not (math.isfinite(pseudocount) and pseudocount >= 0.0):
                raise ModelError(f"pseudocount: expected a number >= 0, got {pseudocount!r}")
            counts = np.zeros((n, n))
            for L in Ls:
                np.add.at(counts, (L[:-1], L[1:]), 1.0)
            training["transition_counts"] = counts.astype(int).tolist()
            training["pseudocount"] = float(pseudocount)
            counts += pseudocount
            rows = counts.sum(axis=1)
            if np.any(rows == 0.0):
                j = int(np.flatnonzero(rows == 0.0)[0])
                raise ModelError(
                    f"transmat: state {j} ({state_names[j]!r}) has no counted transitions; "
                    "use a pseudocount > 0"
                )
            A, source = counts / rows[:, None], "counted"
        elif isinstance(transmat, str):
            raise ModelError(f"transmat: expected 'paper', 'counted' or an array, got {transmat!r}")
        else:
            A, source = as_float_array(transmat, "transmat"), "given"
        for j in range(n):
            try:
                np.linalg.cholesky(covars[j])
            except np.linalg.LinAlgError:
                raise ModelError(
                    f"covars[{j}] (state {state_names[j]!r}): not positive definite even with "
                    f"ridge {ridge!r}; increase the ridge"
                ) from None
        return cls(
            pi,
            A,
            means,
            covars,
            names=state_names,
            ridge=ridge,
            n_train=n_train,
            transmat_source=source,
            training=training,
        )

    def fit_baum_welch(
        self,
        sequences: Sequence[ArrayLike],
        *,
        n_iter: int = 100,
        tol: float = 1e-6,
        update: str = "t",
        ridge: float | None = None,
    ) -> GaussianHMM:
        """Re-estimate A (and optionally π, μ, Σ) by EM, starting from this model.

        The paper's "alternatively, A can be estimated by training". See
        :func:`model.baum_welch.baum_welch` for the arguments; returns a new model.
        """
        return baum_welch(self, sequences, n_iter=n_iter, tol=tol, update=update, ridge=ridge)

    # ---- inference ------------------------------------------------------------------------

    def log_emission(self, obs: ArrayLike) -> Array:
        """log b_j(o) of eq. 5 for observations of any leading shape: (..., D) -> (..., N)."""
        a = as_float_array(obs, "obs")
        if a.ndim < 1 or a.shape[-1] != self.n_features:
            raise ModelError(f"obs: expected shape (..., {self.n_features}), got {a.shape}")
        return self._emission.log_density(a)

    def decode(self, X: ArrayLike) -> tuple[float, NDArray[np.int64]]:
        """Most likely state sequence (log-domain Viterbi, the paper's §II-2).

        Ties in the back-pointers and the final state go to the lowest index, as in hmmlearn.

        Args:
            X: (T, D) observations.

        Returns:
            (log P(X, best path), (T,) states).
        """
        logb = self._emission.log_density(self._check_X(X))
        T, n = logb.shape
        logA = self._log_transmat
        back = np.empty((T, n), dtype=np.int64)
        delta = self._log_startprob + logb[0]
        for t in range(1, T):
            M = delta[:, None] + logA
            back[t] = np.argmax(M, axis=0)
            delta = M[back[t], np.arange(n)] + logb[t]
        states = np.empty(T, dtype=np.int64)
        states[-1] = int(np.argmax(delta))
        for t in range(T - 1, 0, -1):
            states[t - 1] = back[t, states[t]]
        return float(delta[states[-1]]), states

    def _forward(self, logb: Array) -> tuple[Array, Array]:
        """Normalised forward recursion: (T, N) log posteriors and (T,) log p(o_t | o_<t)."""
        T, n = logb.shape
        A = self.transmat_
        log_post = np.empty((T, n))
        log_c = np.empty(T)
        la = self._log_startprob + logb[0]
        for t in range(T):
            if t:
                p = np.exp(log_post[t - 1])
                pred = p[0] * A[0]
                for i in range(1, n):
                    pred = pred + p[i] * A[i]
                la = _log(pred) + logb[t]
            m = la.max()
            c = m + math.log(np.exp(la - m).sum())
            log_post[t] = la - c
            log_c[t] = c
        return log_post, log_c

    def filter(self, X: ArrayLike) -> Array:
        """Forward-filtered log posteriors log p(q_t = j | O_1..O_t), shape (T, N)."""
        return self._forward(self._emission.log_density(self._check_X(X)))[0]

    def score(self, X: ArrayLike) -> float:
        """Log-likelihood log p(O_1..O_T) of the model (forward algorithm)."""
        return float(self._forward(self._emission.log_density(self._check_X(X)))[1].sum())

    def online(
        self,
        window: int = 100,
        rule: Literal["majority", "mean"] = "majority",
        *,
        decoder: Literal["viterbi", "filter"] = "viterbi",
        threshold: float = 0.9,
        batch: int | None = None,
    ) -> OnlineDecoder:
        """An online decoder with the windowed intention (see :class:`~model.online.OnlineDecoder`).

        Args:
            window: W, frames the intention is taken over (paper: 100).
            rule: ``"majority"`` or ``"mean"`` (the paper's rounded average; equal for N = 2).
            decoder: ``"viterbi"`` (the paper) or ``"filter"``.
            threshold: posterior probability the filter decoder needs to change state.
            batch: None for one trial (``step``, ``run``), or B trials (``step_batch``).
        """
        return OnlineDecoder(
            self, window=window, rule=rule, decoder=decoder, threshold=threshold, batch=batch
        )

    def kernel_arrays(self) -> HMMKernelArrays:
        """The model in the form a compiled online step reads (see :class:`HMMKernelArrays`).

        The same numbers the numpy decoder uses (its emission's precomputed W_j, W_j μ_j and
        c_j, the logs of π and A), so both evaluate eq. 5 and the recursions from equal inputs.
        """
        em = self._emission

        def copy(a: Array) -> Array:
            return np.array(a, dtype=np.float64, order="C", copy=True)

        return HMMKernelArrays(
            log_startprob=copy(self._log_startprob),
            log_transmat=copy(self._log_transmat),
            transmat=copy(self.transmat_),
            wt=copy(em.wt),
            bias=copy(em.bias),
            lognorm=copy(em.lognorm),
        )

    # ---- serialisation --------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The model file's content (see the module docstring)."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "covariance_type": "full",
            "n_states": self.n_states,
            "n_features": self.n_features,
            "names": list(self.names),
            "startprob": self.startprob_.tolist(),
            "transmat": self.transmat_.tolist(),
            "means": self.means_.tolist(),
            "covars": self.covars_.tolist(),
            "ridge": self.ridge_,
            "n_train": None if self.n_train_ is None else list(self.n_train_),
            "transmat_source": self.transmat_source_,
            "training": self.training_,
        }

    def to_json(self) -> str:
        """The canonical model file text (sorted keys, repr floats, trailing newline)."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True, allow_nan=False) + "\n"

    def sha256(self) -> str:
        """Hex SHA-256 of :meth:`to_json`: equal models give equal hashes."""
        return hashlib.sha256(self.to_json().encode("utf-8")).hexdigest()

    @classmethod
    def from_dict(cls, d: Any, *, source: str = "model") -> GaussianHMM:
        """Inverse of :meth:`to_dict`; ``source`` names the file in error messages.

        Raises:
            ModelError: wrong format or version, a missing field, or an invalid value.
        """
        if not isinstance(d, dict):
            raise ModelError(f"{source}: expected a JSON object, got {type(d).__name__}")
        if d.get("format") != FORMAT:
            raise ModelError(
                f"{source}: field 'format' must be {FORMAT!r}, got {d.get('format')!r}"
            )
        if d.get("version") != VERSION:
            raise ModelError(
                f"{source}: field 'version' must be {VERSION}, got {d.get('version')!r}"
            )
        required = ("names", "startprob", "transmat", "means", "covars", "ridge")
        for key in required:
            if key not in d:
                raise ModelError(f"{source}: missing field {key!r}")
        if d.get("covariance_type", "full") != "full":
            raise ModelError(f"{source}: field 'covariance_type' must be 'full'")
        try:
            model = cls(
                d["startprob"],
                d["transmat"],
                d["means"],
                d["covars"],
                names=d["names"],
                ridge=d["ridge"],
                n_train=d.get("n_train"),
                transmat_source=d.get("transmat_source", "given"),
                training=d.get("training"),
            )
        except ModelError as exc:
            raise ModelError(f"{source}: {exc}") from None
        for key, value in (("n_states", model.n_states), ("n_features", model.n_features)):
            if key in d and d[key] != value:
                raise ModelError(f"{source}: field {key!r} is {d[key]!r}, the arrays say {value}")
        return model

    @classmethod
    def from_json(cls, text: str | bytes, *, source: str = "model") -> GaussianHMM:
        """Parse a model file's text (no pickle, no eval).

        A key given twice (two ``"means"``) is refused, not the last one taken: the file
        does not say which model it is (issue 29 class 13).

        Raises:
            ModelError: invalid JSON, a repeated key (named), or any problem
                :meth:`from_dict` finds.
        """
        try:
            d = loads_strict(text)
        except DuplicateKeyError as exc:
            raise ModelError(f"{source}: {exc}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ModelError(f"{source}: not valid JSON ({exc})") from None
        return cls.from_dict(d, source=source)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the model file atomically."""
        from preshape.io import atomic_write_text

        atomic_write_text(path, self.to_json())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> GaussianHMM:
        """Read a model file written by :meth:`save`.

        Raises:
            ModelError: unreadable file or invalid content; the message names the file.
        """
        from preshape.small_files import SmallFileError, read_small_text

        p = Path(path)
        try:  # never a FIFO (hangs) or /dev/zero (unbounded); at most MAX_MODEL_BYTES
            text = read_small_text(p, "model file", limit=MAX_MODEL_BYTES)
        except SmallFileError as exc:
            raise ModelError(str(exc)) from None
        return cls.from_json(text, source=str(p))

    def __repr__(self) -> str:
        return (
            f"GaussianHMM(n_states={self.n_states}, n_features={self.n_features}, "
            f"names={list(self.names)}, transmat_source={self.transmat_source_!r})"
        )
