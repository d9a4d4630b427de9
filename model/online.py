"""Online decoding: one O(N²) update per frame and the windowed intention (paper §IV-B).

Viterbi decoder (the paper's). The max-product recursion

    δ_1(j) = log π_j + log b_j(o_1),   δ_t(j) = max_i [δ_{t−1}(i) + log a_ij] + log b_j(o_t)

is advanced one frame at a time and re-normalised by subtracting max_j δ_t(j) (so it never
under- or overflows). The online state is argmax_j δ_t(j), the first index on ties. That is the
last state of the Viterbi path of the prefix o_1..o_t (the final state of a Viterbi back-trace
is the argmax of the last δ, hmmlearn takes the first index too), so this is exactly the paper's
"one run of the Viterbi algorithm per frame" at O(N²) instead of O(t N²) per frame.

Filter decoder (an option). The forward-filtered log posterior log p(q_t | o_1..o_t) is
advanced instead; the online state becomes argmax_j of it when that posterior probability is
at least ``threshold``, and otherwise keeps the previous online state (−1 until a first state
has been decided). ``log_scores`` is then the log posterior.

Windowed intention. The last ``window`` online states are kept in a ring buffer together with
per-state counts, so one frame costs O(N) for the window, never a rescan.

- Warm-up: the intention is −1 (undecided) until ``window`` frames have been seen.
- ``rule="majority"``: the state with the most frames in the window. Ties keep the previous
  intention if it is among the tied states, else the tied state seen most recently. Frames
  whose online state is −1 (filter decoder, undecided) are not counted; if the window holds
  only such frames the intention is −1.
- ``rule="mean"``: the paper's "average of the intention values generated over the last 100
  time instances", i.e. the state index nearest the mean of the counted states' indices. An
  exact half is a tie between its two neighbours and is resolved as for ``"majority"`` (the
  previous intention if it is one of them, else the one seen more recently, else the lower).
  For N = 2 the mean of 0/1 values rounded is the majority, so the two rules agree exactly;
  for N > 2 the mean of state indices has no meaning and ``"majority"`` should be used.

Batches. ``step_batch`` advances B independent trials in one vectorised call (the replay
engine steps its trials in lockstep); rows that are not ``active`` are left untouched. The
emission and window arithmetic is element-wise and in a fixed order, so each row is
bit-identical to a single decoder fed the same frames.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.model.arrays import as_float_array
from preshape.model.errors import ModelError

if TYPE_CHECKING:
    from preshape.model.emission import GaussianEmission

__all__ = ["DecodableHMM", "OnlineDecoder", "windowed_intention", "windowed_intention_rows"]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


class DecodableHMM(Protocol):
    """What the decoder reads of a model: :class:`~model.hmm.GaussianHMM` is one.

    Stated here, not imported, so that this module does not import ``model.hmm``, which
    imports it (for :meth:`GaussianHMM.online`): the module graph of ``model`` has no circle
    (the ``acyclic_siblings`` contract of ``[tool.importlinter]``).
    """

    transmat_: Array
    _emission: GaussianEmission
    _log_startprob: Array
    _log_transmat: Array

    @property
    def n_states(self) -> int: ...

    @property
    def n_features(self) -> int: ...


def windowed_intention(
    counts: Sequence[int] | IntArray,
    last: Sequence[int] | IntArray,
    prev: int,
    seen: int,
    window: int,
    mean_rule: bool,
) -> int:
    """The windowed intention of one trial from its window's counts (the module docstring).

    This is the rule: the single-trial decoder calls it, the compiled frame step
    (``replay.kernel``) compiles this very function with numba, and the batched decoder runs
    its vectorised form :func:`windowed_intention_rows`, tested equal to it. It therefore
    uses only integer arithmetic, indexing and ``len`` on its sequences (lists or int64
    arrays), nothing numba would read differently.

    Args:
        counts: (N + 1,) frames of each online state in the window; entry N counts the frames
            whose state is −1 (undecided filter frames and the empty slots of the warm-up).
        last: (N + 1,) frame number at which each state was last seen (−1: never).
        prev: the previous intention (−1 undecided).
        seen: frames seen so far, this one included.
        window: W.
        mean_rule: True for ``rule="mean"``, False for ``rule="majority"``.

    Returns:
        The intention, −1 while undecided.
    """
    W = window
    if seen < W:
        return -1
    n = len(counts) - 1
    base = seen - W  # the frame number of the oldest frame in the window
    if not mean_rule:
        # key = count·2W + W if it is the previous intention + position in the window: the
        # majority, ties to the previous intention, then to the state seen most recently
        best = -1
        best_key = 0
        for j in range(n):
            key = counts[j] * (2 * W) + (W if j == prev else 0) + (last[j] - base)
            if best < 0 or key > best_key:
                best = j
                best_key = key
        return best if counts[best] > 0 else -1
    tot = W - counts[n]
    if tot <= 0:
        return -1
    two_s = 0
    for j in range(n):
        two_s += j * counts[j]
    two_s = 2 * two_s
    if two_s % tot == 0 and (two_s // tot) % 2 == 1:
        # the mean is an exact half: a tie between its two neighbours
        lo = (two_s // tot - 1) // 2
        hi = lo + 1
        # a neighbour not in the window counts as never seen (-1)
        k_lo = (2 * W if lo == prev else 0) + max(last[lo] - base, -1)
        k_hi = (2 * W if hi == prev else 0) + max(last[hi] - base, -1)
        return hi if k_hi > k_lo else lo
    return (two_s + tot) // (2 * tot)


def windowed_intention_rows(
    counts: IntArray,
    last: IntArray,
    prev: IntArray,
    seen: int | IntArray,
    window: int,
    mean_rule: bool,
    *,
    all_decided: bool = False,
) -> IntArray:
    """:func:`windowed_intention` of B rows at once, for the batched decoder.

    The same rule vectorised over the rows (a per-row call of the scalar function would cost
    the batched decoder half its speed); ``tests/model/test_online.py`` holds the two equal on
    drawn windows. The majority's key drops the window's base frame, which is the same for
    every state of a row and so changes no argmax.

    Args:
        counts: (B, N + 1) as in :func:`windowed_intention`, one row per trial.
        last: (B, N + 1).
        prev: (B,) previous intentions.
        seen: frames seen, (B,) or one int for every row.
        window: W.
        mean_rule: True for ``rule="mean"``.
        all_decided: every row has seen more than W frames, holds no −1 frame in its window
            and has an intention (prev ≥ 0): the majority then skips its undecided cases.

    Returns:
        (B,) intentions, −1 undecided (a fresh array).
    """
    W = window
    B, n1 = counts.shape
    n = n1 - 1
    seen_rows = np.asarray(seen)
    if not mean_rule:
        flat = np.arange(B) * n1
        # key = count·2W + last seen + W if it was the intention: the argmax is the majority,
        # ties to the previous intention, then to the state seen most recently
        key = counts * (2 * W)
        key += last
        prev_code = prev if all_decided else np.where(prev < 0, n, prev)
        key.reshape(-1)[flat + prev_code] += W
        best = key[:, :n].argmax(axis=1)
        if all_decided:
            return best
        ok = (seen_rows >= W) & (counts.reshape(-1)[flat + best] > 0)
        return np.where(ok, best, -1)
    ar = np.arange(B)
    c = counts[:, :n]
    rel = last[:, :n] - np.reshape(seen_rows - W, (-1, 1))
    tot_c = W - counts[:, n]
    safe = np.maximum(tot_c, 1)
    two_s = 2 * (c * np.arange(n)).sum(axis=1)
    nearest = (two_s + safe) // (2 * safe)
    half = (two_s % safe == 0) & ((two_s // safe) % 2 == 1)
    lo = np.clip((two_s // safe - 1) // 2, 0, n - 1)
    hi = np.clip(lo + 1, 0, n - 1)
    # a neighbour not in the window counts as never seen (-1)
    k_lo = (lo == prev) * (2 * W) + np.maximum(rel[ar, lo], -1)
    k_hi = (hi == prev) * (2 * W) + np.maximum(rel[ar, hi], -1)
    chosen = np.where(half, np.where(k_hi > k_lo, hi, lo), nearest)
    return np.where((seen_rows >= W) & (tot_c > 0), chosen, -1)


class OnlineDecoder:
    """Frame-by-frame decoder of a :class:`~model.hmm.GaussianHMM` with the windowed intention.

    Create it with :meth:`GaussianHMM.online`. With ``batch=None`` it decodes one trial
    (:meth:`step`, :meth:`run`); with ``batch=B`` it decodes B trials in lockstep
    (:meth:`step_batch`). See the module docstring for the rules.

    Args:
        hmm: the model.
        window: W, the number of recent online states the intention is taken over.
        rule: ``"majority"`` or ``"mean"``.
        decoder: ``"viterbi"`` (the paper) or ``"filter"``.
        threshold: posterior probability the filter decoder needs to change state.
        batch: None for one trial, else the number of trials B.

    Raises:
        ModelError: an invalid option.
    """

    def __init__(
        self,
        hmm: DecodableHMM,
        *,
        window: int = 100,
        rule: Literal["majority", "mean"] = "majority",
        decoder: Literal["viterbi", "filter"] = "viterbi",
        threshold: float = 0.9,
        batch: int | None = None,
    ) -> None:
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
            raise ModelError(f"window: expected an integer >= 1, got {window!r}")
        if rule not in ("majority", "mean"):
            raise ModelError(f"rule: expected 'majority' or 'mean', got {rule!r}")
        if decoder not in ("viterbi", "filter"):
            raise ModelError(f"decoder: expected 'viterbi' or 'filter', got {decoder!r}")
        if not (isinstance(threshold, (int, float)) and 0.0 < threshold <= 1.0):
            raise ModelError(f"threshold: expected a probability in (0, 1], got {threshold!r}")
        self.hmm = hmm
        self.window = int(window)
        self.rule = rule
        self.decoder = decoder
        self.threshold = float(threshold)
        self._n = hmm.n_states
        self._d = hmm.n_features
        self._emission = hmm._emission
        self._log_pi = hmm._log_startprob
        self._log_A = hmm._log_transmat
        self._A = hmm.transmat_
        # pure-Python copies for the single-trial Viterbi path
        self._log_pi_list: list[float] = self._log_pi.tolist()
        self._log_A_cols: list[list[float]] = self._log_A.T.tolist()
        self._batch: int | None = None
        self.reset(batch=batch, _init=True)

    # ---- state ----------------------------------------------------------------------------

    def reset(self, batch: int | None = None, *, _init: bool = False) -> None:
        """Forget every frame seen.

        Args:
            batch: B to (re)size to B trials in lockstep; None keeps the current mode and size.
        """
        if not _init and batch is None:
            batch = self._batch
        if batch is not None and (
            isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1
        ):
            raise ModelError(f"batch: expected an integer >= 1 or None, got {batch!r}")
        self._batch = None if batch is None else int(batch)
        n, W = self._n, self.window
        B = 1 if batch is None else int(batch)
        self._scalar = batch is None and self.decoder == "viterbi"
        if self._scalar:
            self._s_delta: list[float] | None = None
            self._s_state = -1
            self._s_ring = [n] * W
            self._s_pos = 0
            self._s_seen = 0
            self._s_counts = [0] * n + [W]
            self._s_last = [-1] * (n + 1)
            self._s_intention = -1
            return
        self._scores = np.zeros((B, n))
        self._started = np.zeros(B, dtype=bool)
        self._all_started = False
        self._state = np.full(B, -1, dtype=np.int64)
        self._ring = np.full((B, W), n, dtype=np.int64)
        # while every row has been advanced together (the lockstep case), the ring position
        # and the frame count are one Python int, _t; _pos and _seen hold them otherwise
        self._uniform = True
        self._t = 0
        self._pos = np.zeros(B, dtype=np.int64)
        self._seen = np.zeros(B, dtype=np.int64)
        self._counts = np.zeros((B, n + 1), dtype=np.int64)
        self._counts[:, n] = W
        self._last = np.full((B, n + 1), -1, dtype=np.int64)
        self._intention = np.full(B, -1, dtype=np.int64)
        self._ar = np.arange(B)
        self._base = self._ar * (n + 1)

    @property
    def batch(self) -> int | None:
        """B, or None for a single-trial decoder."""
        return self._batch

    @property
    def log_scores(self) -> Array:
        """(B, N) normalised log δ_t (Viterbi; max 0) or log posterior (filter); B = 1 for a
        single-trial decoder. Zeros before the first frame."""
        if self._scalar:
            row = self._s_delta if self._s_delta is not None else [0.0] * self._n
            return np.array([row])
        return self._scores.copy()

    @property
    def states(self) -> IntArray:
        """(B,) current online states (−1 before the first frame / while undecided)."""
        if self._scalar:
            return np.array([self._s_state], dtype=np.int64)
        return self._state.copy()

    @property
    def intentions(self) -> IntArray:
        """(B,) current windowed intentions (−1 while undecided)."""
        if self._scalar:
            return np.array([self._s_intention], dtype=np.int64)
        return self._intention.copy()

    @property
    def frames_seen(self) -> IntArray:
        """(B,) number of frames each row has been advanced by."""
        if self._scalar:
            return np.array([self._s_seen], dtype=np.int64)
        if self._uniform:
            return np.full(self._state.shape, self._t, dtype=np.int64)
        return self._seen.copy()

    # ---- single trial ---------------------------------------------------------------------

    def _check_frame(self, o: ArrayLike) -> Array:
        a = as_float_array(o, "o")
        if a.shape != (self._d,):
            raise ModelError(f"o: expected shape ({self._d},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ModelError("o: observations must be finite")
        return a

    def step(self, o: ArrayLike) -> tuple[int, int]:
        """Advance a single-trial decoder by one frame.

        Args:
            o: (D,) observation (eq. 1).

        Returns:
            (online state, windowed intention); −1 means undecided.

        Raises:
            ModelError: a batch decoder, or a malformed observation.
        """
        if self._batch is not None:
            raise ModelError("step: this decoder is batched; use step_batch")
        if self._scalar:
            if type(o) is np.ndarray and o.shape == (self._d,) and o.dtype == np.float64:
                vals = o.tolist()
                total = sum(vals)
                if total - total != 0.0:  # NaN or infinity somewhere
                    raise ModelError("o: observations must be finite")
            else:
                vals = self._check_frame(o).tolist()
            return self._scalar_step(self._emission.log_density_one(vals))
        a = self._check_frame(o)
        s, i = self._batch_step(a[None, :], None)
        return int(s[0]), int(i[0])

    def run(self, X: ArrayLike) -> tuple[IntArray, IntArray]:
        """Advance a single-trial decoder over a whole sequence (continuing from its state).

        Returns the same as calling :meth:`step` on every frame.

        Args:
            X: (T, D) observations.

        Returns:
            (T,) online states and (T,) windowed intentions.
        """
        if self._batch is not None:
            raise ModelError("run: this decoder is batched; use step_batch")
        obs = as_float_array(X, "X")
        if obs.ndim != 2 or obs.shape[1] != self._d:
            raise ModelError(f"X: expected shape (T, {self._d}), got {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise ModelError("X: observations must be finite")
        T = obs.shape[0]
        states = np.empty(T, dtype=np.int64)
        intentions = np.empty(T, dtype=np.int64)
        if self._scalar:
            step = self._scalar_step
            for t, lb in enumerate(self._emission.log_density(obs).tolist()):
                states[t], intentions[t] = step(lb)
            return states, intentions
        for t in range(T):
            s, i = self._batch_step(obs[t : t + 1], None)
            states[t], intentions[t] = s[0], i[0]
        return states, intentions

    def _scalar_step(self, lb: list[float]) -> tuple[int, int]:
        """One frame of the single-trial Viterbi decoder in pure Python (same arithmetic, in
        the same order, as the vectorised kernel)."""
        delta = self._s_delta
        # Viterbi recursion: δ_1 = log π + log b(o_1), δ_t(j) = max_i δ_{t-1}(i) + log a_ij +
        # log b_j(o_t), with π of eq. 2, A of eq. 3 and the emissions b_j of eq. 5
        if delta is None:
            new = [p + b for p, b in zip(self._log_pi_list, lb, strict=False)]
        elif self._n == 2:
            d0, d1 = delta
            (a00, a10), (a01, a11) = self._log_A_cols
            new = [max(d0 + a00, d1 + a10) + lb[0], max(d0 + a01, d1 + a11) + lb[1]]
        else:
            new = [
                max(map(operator.add, delta, col)) + b
                for col, b in zip(self._log_A_cols, lb, strict=False)
            ]
        m = max(new)
        state = new.index(m)
        self._s_delta = [v - m for v in new]
        self._s_state = state
        # window ring buffer
        W = self.window
        counts, ring, pos = self._s_counts, self._s_ring, self._s_pos
        old = ring[pos]
        counts[old] -= 1
        counts[state] += 1
        ring[pos] = state
        seen = self._s_seen
        self._s_last[state] = seen
        self._s_pos = pos + 1 if pos + 1 < W else 0
        seen += 1
        self._s_seen = seen
        prev = self._s_intention
        if seen < W:
            intention = -1
        elif prev >= 0 and (old == state or (state == prev and self.rule == "majority")):
            # the counts are unchanged, or only the intention gained a frame: it stays
            intention = prev
        else:
            intention = windowed_intention(counts, self._s_last, prev, seen, W, self.rule == "mean")
        self._s_intention = intention
        return state, intention

    # ---- batches --------------------------------------------------------------------------

    def step_batch(
        self, obs: ArrayLike, active: ArrayLike | None = None
    ) -> tuple[IntArray, IntArray]:
        """Advance B trials by one frame each, in one vectorised call.

        Args:
            obs: (B, D) observations, one row per trial (rows of inactive trials are ignored
                and may hold anything, e.g. NaN).
            active: (B,) booleans; rows that are False keep their state untouched.

        Returns:
            (B,) online states and (B,) windowed intentions (−1 undecided), copies.

        Raises:
            ModelError: a single-trial decoder, wrong shapes, or non-finite active rows.
        """
        if self._batch is None:
            raise ModelError("step_batch: this decoder is for one trial; create it with batch=B")
        obs = as_float_array(obs, "O")
        if obs.shape != (self._batch, self._d):
            raise ModelError(f"O: expected shape ({self._batch}, {self._d}), got {obs.shape}")
        if active is not None:
            act = np.asarray(active, dtype=bool)
            if act.shape != (self._batch,):
                raise ModelError(f"active: expected shape ({self._batch},), got {act.shape}")
            if not act.all():
                idx = np.flatnonzero(act)
                if idx.size:
                    if self._uniform:
                        self._pos[:] = self._t % self.window
                        self._seen[:] = self._t
                        self._uniform = False
                    self._batch_step(obs[idx], idx)
                return self._state.copy(), self._intention.copy()
        s, i = self._batch_step(obs, None)
        return s.copy(), i.copy()

    def _batch_step(self, obs: Array, idx: IntArray | None) -> tuple[IntArray, IntArray]:
        """The vectorised kernel; ``idx`` selects the rows (None: every row)."""
        if not np.isfinite(obs).all():
            raise ModelError("O: observations of active trials must be finite")
        n, W = self._n, self.window
        full = idx is None
        uniform = full and self._uniform
        scores = self._scores if full else self._scores[idx]
        started = self._started if full else self._started[idx]
        all_started = self._all_started if full else bool(started.all())
        ar = self._ar if idx is None else np.arange(idx.size)
        base = self._base if full else ar * (n + 1)
        logb = self._emission.log_density(obs)
        if self.decoder == "viterbi":
            # max_i δ_{t-1}(i) + log a_ij (eq. 3), one i at a time: N small ops beat a (B, N, N)
            # reduce; then + log b_j(o_t) (eq. 5), or log π (eq. 2) + log b on a trial's first frame
            log_A = self._log_A
            new = scores[:, 0, None] + log_A[0]
            for i in range(1, n):
                np.maximum(new, scores[:, i, None] + log_A[i], out=new)
            new += logb
            if not all_started:
                new = np.where(started[:, None], new, self._log_pi + logb)
            state = new.argmax(axis=1)
            new -= new[ar, state][:, None]
            scores = new
            code = state
        else:
            p = np.exp(scores)
            A = self._A
            pred = p[:, 0, None] * A[0]
            for i in range(1, n):
                pred = pred + p[:, i, None] * A[i]
            with np.errstate(divide="ignore"):
                la = np.log(pred) + logb
            if not all_started:
                la = np.where(started[:, None], la, self._log_pi + logb)
            m = la.max(axis=1)
            e = np.exp(la - m[:, None])
            tot = e[:, 0]
            for j in range(1, n):
                tot = tot + e[:, j]
            scores = la - (m + np.log(tot))[:, None]
            best = scores.argmax(axis=1)
            decided = np.exp(scores[ar, best]) >= self.threshold
            prev_state = self._state if full else self._state[idx]
            state = np.where(decided, best, prev_state)
            code = np.where(state < 0, n, state)
        # window ring buffer: drop the oldest frame, add this one (flat indices are fastest)
        ring = self._ring if full else self._ring[idx]
        counts = self._counts if full else self._counts[idx]
        last = self._last if full else self._last[idx]
        counts_flat = counts.reshape(-1)
        if uniform:
            p_col = self._t % W
            counts_flat[base + ring[:, p_col]] -= 1
            counts_flat[base + code] += 1
            ring[:, p_col] = code
            last.reshape(-1)[base + code] = self._t
            self._t += 1
            seen: int | IntArray = self._t
            pos = None
        else:
            pos = self._pos if full else self._pos[idx]
            seen = self._seen if full else self._seen[idx]
            counts_flat[base + ring[ar, pos]] -= 1
            counts_flat[base + code] += 1
            ring[ar, pos] = code
            last.reshape(-1)[base + code] = seen
            pos = pos + 1
            pos[pos == W] = 0
            seen = seen + 1
        prev = self._intention if full else self._intention[idx]
        if uniform and self._t < W:
            intention = np.full(ar.size, -1, dtype=np.int64)
        else:
            intention = windowed_intention_rows(
                counts,
                last,
                prev,
                seen,
                W,
                self.rule == "mean",
                # lockstep Viterbi past the first decision: every window is full of states and
                # every row has an intention, so the rule needs no undecided case
                all_decided=uniform and self._t > W and code is state,
            )
        if full:
            self._scores = scores
            self._state = state
            self._intention = intention
            if pos is not None:
                self._pos = pos
                self._seen = seen  # type: ignore[assignment]
            if not self._all_started:
                self._started[:] = True
                self._all_started = True
        else:
            assert pos is not None  # a subset of rows is never the uniform case
            self._scores[idx] = scores
            self._state[idx] = state
            self._ring[idx] = ring
            self._counts[idx] = counts
            self._last[idx] = last
            self._pos[idx] = pos
            self._seen[idx] = seen
            self._intention[idx] = intention
            self._started[idx] = True
            self._all_started = bool(self._started.all())
        return state, intention
