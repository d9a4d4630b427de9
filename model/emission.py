"""The Gaussian emission densities b_j(O) = N(O; μ_j, Σ_j) (paper eq. 5), precomputed.

log b_j(o) = c_j − ½ |L_j⁻¹ (o − μ_j)|², with L_j the Cholesky factor of Σ_j and
c_j = −½ D log 2π − Σ log diag L_j. It is evaluated as c_j − |W_j o − W_j μ_j|² with
W_j = L_j⁻¹/√2, so the ½ costs nothing; everything that does not depend on o is computed once.

The evaluation is written as a fixed sequence of element-wise multiplies and adds (no BLAS,
no reductions whose order could depend on the array's shape), so the log-density of a frame is
bit-identical whether it is computed alone, in a batch of trials, for a whole sequence, or by
the scalar pure-Python path that the single-trial online decoder uses.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

__all__ = ["GaussianEmission"]

Array = NDArray[np.float64]

#: up to this many frames per call the work arrays are kept for reuse (per-frame batches)
_SCRATCH_ROWS = 4096


class GaussianEmission:
    """Precomputed full-covariance Gaussian log-densities for N states in D dimensions.

    Args:
        means: (N, D) state means μ_j.
        covars: (N, D, D) state covariances Σ_j, already validated positive definite.
    """

    def __init__(self, means: Array, covars: Array) -> None:
        n, d = means.shape
        self.n_states = n
        self.n_features = d
        chol = np.stack([scipy.linalg.cholesky(c, lower=True) for c in covars])
        inv = np.stack([scipy.linalg.solve_triangular(L, np.eye(d), lower=True) for L in chol])
        inv = np.tril(inv) * math.sqrt(0.5)
        #: wt[k, r*N + j] = W_j[r, k]: column k of every W_j, laid out for o_k * wt[k]. W_j is
        #: lower triangular, so only entries r >= k, the tail wt[k, k*N:], are non-zero.
        self.wt: Array = np.ascontiguousarray(np.transpose(inv, (2, 1, 0)).reshape(d, d * n))
        #: W_j μ_j, flattened like a row of wt
        self.bias: Array = np.einsum("jrk,jk->rj", inv, means).reshape(d * n)
        #: c_j
        self.lognorm: Array = -0.5 * d * math.log(2.0 * math.pi) - np.log(
            np.diagonal(chol, axis1=1, axis2=2)
        ).sum(axis=1)
        self._local = threading.local()
        # per state j, per row r: (W_j[r, :r+1] in the layout of wt, (W_j μ_j)_r); with c_j
        self._rows = [
            (
                [
                    (self.wt[: r + 1, r * n + j].tolist(), float(self.bias[r * n + j]))
                    for r in range(d)
                ],
                float(self.lognorm[j]),
            )
            for j in range(n)
        ]
        self._two: list[tuple[float, ...]] | None = None
        if n == 2 and d == 2:
            self._two = [
                (r0[0][0], r0[1], r1[0][0], r1[0][1], r1[1], c) for (r0, r1), c in self._rows
            ]

    def log_density(self, obs: Array) -> Array:
        """log b_j(o) for every frame and state.

        Args:
            obs: (..., D) observations.

        Returns:
            (..., N) log-densities (eq. 5).
        """
        d, n = self.n_features, self.n_states
        wt = self.wt
        lead = obs.shape[:-1]
        if math.prod(lead) <= _SCRATCH_ROWS:
            Y, tmp = self._scratch(lead)
        else:
            Y, tmp = np.empty((*lead, d * n)), np.empty((*lead, d * n))
        np.multiply(obs[..., 0, None], wt[0], out=Y)
        for k in range(1, d):
            t = tmp[..., k * n :]
            np.multiply(obs[..., k, None], wt[k, k * n :], out=t)
            Y[..., k * n :] += t
        Y -= self.bias
        Y *= Y
        s = Y[..., 0:n] if d == 1 else Y[..., 0:n] + Y[..., n : 2 * n]
        for r in range(2, d):
            s += Y[..., r * n : (r + 1) * n]
        return self.lognorm - s

    def _scratch(self, lead: tuple[int, ...]) -> tuple[Array, Array]:
        """Two (..., D·N) work arrays, reused while the leading shape stays the same (the
        per-frame batch case: fresh large temporaries each frame cost more than the math).
        They are per thread, so models shared between threads stay correct."""
        buffers: tuple[Array, Array] | None = getattr(self._local, "buffers", None)
        if buffers is None or buffers[0].shape[:-1] != lead:
            shape = (*lead, self.n_states * self.n_features)
            buffers = (np.empty(shape), np.empty(shape))
            self._local.buffers = buffers
        return buffers

    def log_density_one(self, o: list[float]) -> list[float]:
        """The same as :meth:`log_density` for one frame, in pure Python (fast for small N).

        The operations are the same, in the same order, as the vectorised form, so the
        results are bit-identical (the sums here start from 0.0, which changes no value).
        """
        if self._two is not None:
            # N = D = 2 (the paper's model), unrolled: the same operations, in the same order
            o0, o1 = o
            (w0, b0, w10, w11, b1, c0), (v0, e0, v10, v11, e1, c1) = self._two
            y = o0 * w0 - b0
            z = o0 * w10 + o1 * w11 - b1
            u = o0 * v0 - e0
            x = o0 * v10 + o1 * v11 - e1
            return [c0 - (y * y + z * z), c1 - (u * u + x * x)]
        out = []
        for rows, c in self._rows:
            s = 0.0
            for w, b in rows:
                y = 0.0
                for ok, wk in zip(o, w, strict=False):  # k = 0..r: W_j is lower triangular
                    y += ok * wk
                y -= b
                s += y * y
            out.append(c - s)
        return out
