"""The master's orientation and angular velocity from a recorded stylus stream (issue 15).

Real master streams are not the synthetic study's 450 Hz logs: the Geomagic Touch bag is
100 Hz, and real logs have jitter and dropouts. Slerping such a stream onto the control clock
makes ω_i (eq. 10 between consecutive control frames) piecewise constant: it jumps at every
sample boundary, and a dropout becomes one long constant-rate segment. This module estimates
the stylus motion with a Kalman filter instead, and, for offline replay where the whole
recording is known, with its Rauch–Tung–Striebel smoother.

The filter's coordinates (rotation increments, not Euler angles). The recorded orientations
R_k are unrolled onto the tangent space along the path: Θ_0 = 0, Θ_k = Θ_{k−1} + log(R_k R_{k−1}ᵀ),
the running sum of the base-frame rotation vectors between consecutive samples (the
*development* of the path; it never wraps at π, because each increment is small). dΘ/dt is the
stylus angular velocity in the master base frame, the quantity eq. 10 approximates, up to the
third-order commutator terms of consecutive increments. Noise δ on one sample R_k shifts Θ_k by
δ and no other Θ_j (to first order), so Θ_k is a measurement with white noise, and Θ(t) is
modelled per axis as

- ``constant-velocity``: state (Θ, ω), white angular acceleration of spectral density q
  (rad²/s³), or
- ``constant-acceleration``: state (Θ, ω, α), white angular jerk of density q (rad²/s⁵),

with measurement noise r (rad, per axis). F and Q are built per step from that step's dt, so
jitter and gaps need nothing special: a dropout is one long prediction. Control instants are
predict-only steps of the same timeline, so the smoother's estimate there follows the model
(the constant-velocity smoother is the cubic smoothing spline), not a chord. An estimate Θ̂(t)
maps back to an orientation relative to the bracketing samples a ≤ t < b:
``exp(Θ̂(t) − Θ_a) R_a`` and ``exp(Θ̂(t) − Θ_b) R_b``, blended by slerp with t's fraction of the
way (the filter, being causal, uses the left sample only).

Noise from the recording itself. q and r are fitted by maximum likelihood of the filter's
innovations. Both scale the filter's covariances alike, so for a given ratio λ = q / r² the
best r² is closed-form (the mean of the normalised squared innovations) and the likelihood
concentrates onto the single parameter λ: a coarse grid over log λ, then Brent's method
around the best grid point (``scipy.optimize``). Both models are fitted and the one with the
larger likelihood is used (they have the same number of parameters). The result is a
:class:`NoiseFit`, which replay writes into ``run.json``.

filterpy does the filtering: ``KalmanFilter.batch_filter`` with per-step ``Fs``/``Qs`` (and
``None`` measurements at the predict-only control instants) and ``KalmanFilter.rts_smoother``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.model.rotations import exp_map, matrix_to_quat, quat_to_matrix, rotation_vector
from preshape.model.rotations import slerp as _slerp
from preshape.replay.errors import ReplayError
from preshape.replay.resample import MASTER_ESTIMATORS, control_clock, resample_slerp

if TYPE_CHECKING:
    from filterpy.kalman import KalmanFilter

    from preshape.replay.tables_io import TableTrial

__all__ = [
    "ESTIMATORS",
    "MODELS",
    "MasterEstimate",
    "NoiseFit",
    "compare_estimators",
    "default_estimator",
    "development",
    "estimate_orientation",
    "estimate_trial",
    "estimate_trials",
    "fit_noise",
]

Array = NDArray[np.float64]
Estimator = Literal["slerp", "kalman", "rts"]
Model = Literal["constant-velocity", "constant-acceleration"]

#: how a master stream reaches the control clock: slerp (the chord), the causal Kalman filter,
#: or the RTS smoother (offline: the whole recording is known)
ESTIMATORS: tuple[str, ...] = MASTER_ESTIMATORS
#: the motion models of the filter, by the derivative of Θ driven by white noise
MODELS: tuple[str, ...] = ("constant-velocity", "constant-acceleration")

#: states per axis of each model
_ORDER = {"constant-velocity": 2, "constant-acceleration": 3}
#: the search range of log10 λ = log10(q / r²): r from 1e-7 to 1e-1 rad and q from 1e-6 to
#: 1e8 (rad²/s³ or rad²/s⁵) are inside it for both models
_LOG_LAMBDA = (-4.0, 20.0)
#: prior variance of the initial state relative to r² (diffuse: the first samples decide it)
_DIFFUSE = 1e12
#: fewest samples the filter is run on (two per state, for the fit to mean anything)
_MIN_SAMPLES = 6
#: control instants this close to a sample (s) are that sample's step (no zero-length steps)
_SAME_INSTANT_S = 1e-9


@dataclass(frozen=True)
class NoiseFit:
    """Process and measurement noise fitted to one recording (maximum likelihood).

    Attributes:
        model: ``constant-velocity`` or ``constant-acceleration``.
        q: spectral density of the white noise driving the model's last state
            (rad²/s³ for angular acceleration, rad²/s⁵ for angular jerk), per axis.
        r_rad: measurement noise of one sample's orientation, standard deviation per axis.
        log_likelihood: the innovations' log-likelihood at (q, r).
        n_samples: samples of the recording used (the first ones initialise the state).
        at_bound: λ = q / r² ended at an end of the search range (a noise-free stream drives
            r to zero: the estimate then interpolates the samples).
        alternative: the other model's (log-likelihood, q, r) for comparison, when fitted.
    """

    model: str
    q: float
    r_rad: float
    log_likelihood: float
    n_samples: int
    at_bound: bool
    alternative: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """The fit as JSON-ready values (what run.json records)."""
        unit = "rad^2/s^3" if self.model == "constant-velocity" else "rad^2/s^5"
        out: dict[str, Any] = {
            "model": self.model,
            "q": self.q,
            "q_unit": unit,
            "r_rad": self.r_rad,
            "log_likelihood": self.log_likelihood,
            "n_samples": self.n_samples,
            "at_search_bound": self.at_bound,
            "method": "maximum likelihood of the innovations (concentrated on q / r^2)",
        }
        if self.alternative is not None:
            out["alternative"] = dict(self.alternative)
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NoiseFit:
        """The fit back from :meth:`to_dict` (e.g. a run.json record).

        Raises:
            ReplayError: a missing or malformed field (named).
        """
        try:
            return cls(
                model=str(d["model"]),
                q=float(d["q"]),
                r_rad=float(d["r_rad"]),
                log_likelihood=float(d["log_likelihood"]),
                n_samples=int(d["n_samples"]),
                at_bound=bool(d["at_search_bound"]),
                alternative=d.get("alternative"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ReplayError(f"noise fit record: missing or malformed field ({exc})") from None


@dataclass(frozen=True, eq=False)
class MasterEstimate:
    """The master's orientation at the control instants, as one estimator gives it.

    Attributes:
        estimator: ``slerp``, ``kalman`` or ``rts``.
        t_s: (M,) control instants (s).
        quat: (M, 4) stylus orientations (x, y, z, w), master base frame.
        omega: (M, 3) the model's angular velocity (rad/s, master base frame); for slerp, the
            chord's rate of the bracketing samples.
        noise: the fitted noise (None for slerp).
    """

    estimator: str
    t_s: Array
    quat: Array
    omega: Array
    noise: NoiseFit | None = None

    @property
    def R(self) -> Array:
        """(M, 3, 3) the orientations as rotation matrices."""
        return quat_to_matrix(self.quat)

    def record(self) -> dict[str, Any]:
        """What run.json says about this estimate."""
        out: dict[str, Any] = {"estimator": self.estimator}
        if self.noise is not None:
            out["noise"] = self.noise.to_dict()
        return out


# ---- coordinates ------------------------------------------------------------------------------


def development(R: ArrayLike) -> Array:
    """The path of orientations unrolled onto the tangent space: Θ_k = Σ log(R_j R_{j−1}ᵀ).

    Args:
        R: (T, 3, 3) orientations, in time order.

    Returns:
        (T, 3) Θ, with Θ_0 = 0 (rad, master base frame).
    """
    Rm = np.asarray(R, dtype=np.float64)
    inc = rotation_vector(Rm[:-1], Rm[1:])  # base-frame rotation vector of R_k R_{k−1}ᵀ
    out = np.zeros((Rm.shape[0], 3))
    np.cumsum(inc, axis=0, out=out[1:])
    return out


def _unit_steps(t: Array, order: int) -> tuple[Array, Array]:
    """Per-axis F and unit-density Q of every step of a timeline (white-noise kinematic models).

    Returns:
        ``(F, Q)``, each (n, order, order); step 0 (before the first instant) is F = I, Q = 0.
    """
    dt = np.concatenate([[0.0], np.diff(t)])
    n = dt.size
    F = np.zeros((n, order, order))
    Q = np.zeros((n, order, order))
    for i in range(order):
        for j in range(i, order):
            p = j - i
            F[:, i, j] = dt**p / math.factorial(p)
    # Q_ij = dt^(2o−1−i−j) / ((o−1−i)! (o−1−j)! (2o−1−i−j)) for white noise on the last state
    for i in range(order):
        for j in range(order):
            a, b = order - 1 - i, order - 1 - j
            Q[:, i, j] = dt ** (a + b + 1) / (math.factorial(a) * math.factorial(b) * (a + b + 1))
    return F, Q


def _steps(t: Array, order: int, q: float) -> tuple[Array, Array]:
    """Fs and Qs of a timeline for the three axes (state order: Θ xyz, ω xyz, α xyz)."""
    F, Q = _unit_steps(t, order)
    n = t.size
    eye = np.eye(3)
    # kron(M, I3) for every step at once: block (i, j) of the result is M_ij · I3
    Fs = np.einsum("kij,ab->kiajb", F, eye).reshape(n, 3 * order, 3 * order)
    Qs = np.einsum("kij,ab->kiajb", q * Q, eye).reshape(n, 3 * order, 3 * order)
    return Fs, Qs


def _kalman(order: int, r2: float) -> KalmanFilter:
    """filterpy's filter for Θ measurements: x = 0 with a diffuse prior scaled by r²."""
    # filterpy (and the scipy.stats it imports) only when a filter runs: not for slerp
    from filterpy.kalman import KalmanFilter

    n = 3 * order
    kf = KalmanFilter(dim_x=n, dim_z=3)
    kf.x = np.zeros(n)
    kf.P = np.eye(n) * (_DIFFUSE * r2)
    kf.H = np.hstack([np.eye(3), np.zeros((3, n - 3))])
    kf.R = np.eye(3) * r2
    return kf


def _concentrate(m: int, maha: Array, logdet: Array) -> tuple[Array, Array]:
    """(log-likelihood, r²) with the closed-form r² = Σ νᵀS̃⁻¹ν / m for each λ.

    −½ Σ [3 log 2π + log det(r² S̃) + νᵀ(r² S̃)⁻¹ν] at that r².
    """
    r2 = maha / m
    loglik = -0.5 * (m * math.log(2.0 * math.pi) + m * np.log(r2) + logdet + m)
    return loglik, r2


def _loglik_filterpy(t: Array, theta: Array, order: int, lam: float) -> tuple[float, float]:
    """(log-likelihood, r²) at λ from filterpy's ``batch_filter`` innovations (R = 1 units)."""
    Fs, Qs = _steps(t, order, lam)
    kf = _kalman(order, 1.0)
    _, _, mean_p, cov_p = kf.batch_filter(list(theta), Fs=list(Fs), Qs=list(Qs))
    skip = order  # the first samples only initialise the diffuse state
    nu = theta[skip:] - mean_p[skip:, :3]
    S = cov_p[skip:, :3, :3] + np.eye(3)
    maha = np.einsum("ki,ki->", nu, np.linalg.solve(S, nu[..., None])[..., 0])
    logdet = np.linalg.slogdet(S)[1].sum()
    ll, r2 = _concentrate(3 * nu.shape[0], np.array([maha]), np.array([logdet]))
    return float(ll[0]), float(r2[0])


def _loglik_grid(t: Array, theta: Array, order: int, log_lambda: Array) -> tuple[Array, Array]:
    """(log-likelihood, r²) of the filter at many λ at once: the same recursion as filterpy's
    (predict, then the Joseph-form update) written per axis and vectorised over λ.

    The covariance recursion does not depend on the data and is the same for the three axes
    (isotropic noise, H = [I 0]), so one (order × order) covariance per λ serves all three.
    """
    lam = 10.0**log_lambda
    G = lam.size
    F, Q = _unit_steps(t, order)
    x = np.zeros((G, order, 3))
    P = np.broadcast_to(np.eye(order) * _DIFFUSE, (G, order, order)).copy()
    maha = np.zeros(G)
    logdet = np.zeros(G)
    m = 0
    for k in range(t.size):
        if k:
            x = F[k] @ x
            P = F[k] @ P @ F[k].T + lam[:, None, None] * Q[k]
        S = P[:, 0, 0] + 1.0
        nu = theta[k] - x[:, 0, :]
        K = P[:, :, 0] / S[:, None]
        x = x + K[:, :, None] * nu[:, None, :]
        IKH = np.broadcast_to(np.eye(order), P.shape).copy()
        IKH[:, :, 0] -= K
        P = IKH @ P @ np.swapaxes(IKH, 1, 2) + K[:, :, None] * K[:, None, :]
        if k >= order:
            maha += np.einsum("gi,gi->g", nu, nu) / S
            logdet += 3.0 * np.log(S)
            m += 3
    return _concentrate(m, maha, logdet)


def _fit_one(t: Array, theta: Array, model: str) -> NoiseFit:
    order = _ORDER[model]
    lo, hi = _LOG_LAMBDA
    coarse = np.arange(lo, hi + 1e-9, 0.25)
    ll, _ = _loglik_grid(t, theta, order, coarse)
    best = float(coarse[int(np.argmax(ll))])
    fine = np.arange(max(lo, best - 0.25), min(hi, best + 0.25) + 1e-9, 0.01)
    ll, _ = _loglik_grid(t, theta, order, fine)
    x = float(fine[int(np.argmax(ll))])
    # the reported numbers come from filterpy's own filter at the fitted λ, which also checks
    # the vectorised recursion the grid used
    loglik, r2 = _loglik_filterpy(t, theta, order, 10.0**x)
    grid_ll = float(ll[int(np.argmax(ll))])
    if not math.isclose(loglik, grid_ll, rel_tol=1e-6, abs_tol=1e-6):
        raise ReplayError(
            f"noise fit: the grid's log-likelihood {grid_ll!r} differs from filterpy's {loglik!r}"
        )
    return NoiseFit(
        model=model,
        q=(10.0**x) * r2,
        r_rad=math.sqrt(r2),
        log_likelihood=loglik,
        n_samples=int(t.size),
        at_bound=bool(x - lo < 0.05 or hi - x < 0.05),
    )


def fit_noise(
    t_src: ArrayLike, R: ArrayLike, model: str = "auto", *, name: str = "master"
) -> NoiseFit:
    """Fit process and measurement noise to a recorded orientation stream (maximum likelihood).

    Args:
        t_src: (T,) strictly increasing sample times (s); irregular steps and gaps allowed.
        R: (T, 3, 3) recorded orientations.
        model: one of :data:`MODELS`, or ``"auto"``: both, the larger likelihood wins.
        name: the stream, for error messages.

    Returns:
        The fit (with the other model's numbers in ``alternative`` under ``auto``).

    Raises:
        ReplayError: fewer than 6 samples, bad times, or an unknown model.
    """
    t, Rm = _checked(t_src, R, name)
    theta = development(Rm)
    if model != "auto" and model not in MODELS:
        raise ReplayError(f"{name}: unknown motion model {model!r} (expected {MODELS} or auto)")
    if model != "auto":
        return _fit_one(t, theta, model)
    fits = sorted(
        (_fit_one(t, theta, m) for m in MODELS), key=lambda f: f.log_likelihood, reverse=True
    )
    other = fits[1]
    return dataclasses.replace(
        fits[0],
        alternative={
            "model": other.model,
            "log_likelihood": other.log_likelihood,
            "q": other.q,
            "r_rad": other.r_rad,
        },
    )


# ---- estimation -------------------------------------------------------------------------------


def _checked(t_src: ArrayLike, R: ArrayLike, name: str) -> tuple[Array, Array]:
    try:
        t = np.asarray(t_src, dtype=np.float64)
        Rm = np.asarray(R, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ReplayError(f"{name}: times and orientations must be numbers ({exc})") from None
    if t.ndim != 1 or Rm.shape != (t.size, 3, 3):
        raise ReplayError(
            f"{name}: expected (T,) times and (T, 3, 3) orientations, got {t.shape} and {Rm.shape}"
        )
    if t.size < _MIN_SAMPLES:
        raise ReplayError(f"{name}: {t.size} samples; the Kalman estimate needs {_MIN_SAMPLES}")
    if not (np.isfinite(t).all() and np.isfinite(Rm).all()):
        raise ReplayError(f"{name}: non-finite times or orientations")
    steps = np.diff(t)
    if (steps <= 0.0).any():
        i = int(np.argmax(steps <= 0.0))
        raise ReplayError(
            f"{name}: timestamps must be strictly increasing; sample {i + 1} at {t[i + 1]!r} s "
            f"follows {t[i]!r} s"
        )
    return t, Rm


def _timeline(t: Array, t_dst: Array) -> tuple[Array, NDArray[np.intp], NDArray[np.intp]]:
    """Sample times ∪ control instants (clamped to the span), sorted; the node of each sample
    and of each control instant (an instant within 1 ns of a sample is that sample's node)."""
    td = np.clip(t_dst, t[0], t[-1])
    near = np.clip(np.searchsorted(t, td), 0, t.size - 1)
    left = np.maximum(near - 1, 0)
    near = np.where(np.abs(t[left] - td) < np.abs(t[near] - td), left, near)
    own = np.abs(t[near] - td) <= _SAME_INSTANT_S
    extra = np.unique(td[~own])
    nodes = np.union1d(t, extra)
    sample_node = np.searchsorted(nodes, t)
    dst_node = np.searchsorted(nodes, np.where(own, t[near], td))
    return nodes, sample_node, dst_node


def _run(
    t: Array, theta: Array, t_dst: Array, noise: NoiseFit, smooth: bool
) -> tuple[Array, Array]:
    """Θ̂ and ω̂ at the control instants: filtered (causal) or RTS-smoothed."""
    order = _ORDER[noise.model]
    nodes, sample_node, dst_node = _timeline(t, t_dst)
    zs: list[Array | None] = [None] * nodes.size
    for k, node in enumerate(sample_node.tolist()):
        zs[node] = theta[k]
    r2 = noise.r_rad**2
    F_all, Q_all = _steps(nodes, order, noise.q)
    Fs, Qs = list(F_all), list(Q_all)
    kf = _kalman(order, r2)
    means, covs, _, _ = kf.batch_filter(zs, Fs=Fs, Qs=Qs)
    if smooth:
        means, _, _, _ = kf.rts_smoother(means, covs, Fs=Fs, Qs=Qs)
    x = np.asarray(means)[dst_node]
    return x[:, :3], x[:, 3:6]


def _orientations(
    t: Array, theta: Array, R: Array, t_dst: Array, theta_hat: Array, causal: bool
) -> Array:
    """Θ̂ at the control instants back to quaternions, relative to the bracketing samples."""
    td = np.clip(t_dst, t[0], t[-1])
    a = np.clip(np.searchsorted(t, td, side="right") - 1, 0, t.size - 1)
    from_a = exp_map(theta_hat - theta[a]) @ R[a]
    q_a = matrix_to_quat(from_a)
    if causal:
        return q_a
    b = np.minimum(a + 1, t.size - 1)
    span = t[b] - t[a]
    frac = np.where(span > 0.0, (td - t[a]) / np.where(span > 0.0, span, 1.0), 0.0)
    q_b = matrix_to_quat(exp_map(theta_hat - theta[b]) @ R[b])
    return _slerp(q_a, q_b, frac)


def _slerp_rate(t: Array, R: Array, t_dst: Array) -> Array:
    """The chord's angular velocity of slerp: the bracketing samples' rotation vector / step."""
    td = np.clip(t_dst, t[0], t[-1])
    a = np.clip(np.searchsorted(t, td, side="right") - 1, 0, t.size - 2)
    return rotation_vector(R[a], R[a + 1]) / (t[a + 1] - t[a])[:, None]


def estimate_orientation(
    t_src: ArrayLike,
    quat: ArrayLike,
    t_dst: ArrayLike,
    estimator: str,
    *,
    noise: NoiseFit | None = None,
    model: str = "auto",
    name: str = "master",
) -> MasterEstimate:
    """The stylus orientation at the control instants by one estimator.

    Args:
        t_src: (T,) strictly increasing sample times (s); jitter and gaps allowed.
        quat: (T, 4) recorded orientations (x, y, z, w).
        t_dst: (M,) control instants (s); outside the recorded span they take its ends.
        estimator: ``slerp``, ``kalman`` (causal filter) or ``rts`` (smoother).
        noise: use this fit instead of fitting the recording (e.g. the same fit for kalman
            and rts).
        model: the motion model to fit (``auto``: the larger likelihood of both).
        name: the stream, for error messages.

    Returns:
        The estimate, with its noise fit for kalman and rts.

    Raises:
        ReplayError: an unknown estimator, too few samples, bad shapes or times.
    """
    if estimator not in ESTIMATORS:
        raise ReplayError(f"{name}: unknown master estimator {estimator!r} (expected {ESTIMATORS})")
    try:
        td = np.asarray(t_dst, dtype=np.float64).reshape(-1)
        q = np.asarray(quat, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ReplayError(
            f"{name}: control instants and quaternions must be numbers ({exc})"
        ) from None
    if estimator == "slerp":
        qs = resample_slerp(t_src, q, td, name=name)
        t = np.asarray(t_src, dtype=np.float64)
        omega = _slerp_rate(t, quat_to_matrix(q), td) if t.size > 1 else np.zeros((td.size, 3))
        return MasterEstimate("slerp", td, qs, omega)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ReplayError(f"{name}: expected quaternions of shape (T, 4), got {q.shape}")
    t, R = _checked(t_src, quat_to_matrix(q), name)
    if noise is None:
        noise = fit_noise(t, R, model, name=name)
    theta = development(R)
    theta_hat, omega = _run(t, theta, td, noise, smooth=estimator == "rts")
    out = _orientations(t, theta, R, td, theta_hat, causal=estimator == "kalman")
    return MasterEstimate(estimator, td, out, omega, noise)


# ---- trials -----------------------------------------------------------------------------------


def default_estimator(
    info: dict[str, Any], rate_hz: float, control_rate_hz: float
) -> tuple[str, str]:
    """The estimator a trial's master stream needs, and why.

    A trial with a logged arm is replayed on the log's own control frames (fidelity replay
    compares with them), and a stream already at the control rate without gaps needs nothing:
    slerp, which returns the samples themselves at their instants. A stream below the control
    rate, or flagged by ingest with gaps, is smoothed (rts).
    """
    flags = [f for f in str(info.get("quality_flags") or "").split(",") if f]
    gaps = [f for f in flags if f == "gap" or f.startswith("gap:")]
    if bool(info.get("has_arm", True)):
        return "slerp", "the log's own control frames (a logged arm)"
    if gaps:
        return "rts", f"the recording has gaps ({', '.join(gaps)})"
    if rate_hz < control_rate_hz:
        return "rts", f"the master stream ({rate_hz:g} Hz) is below the control rate"
    return "slerp", f"the master stream is at the control rate ({rate_hz:g} Hz)"


def estimate_trial(
    tt: TableTrial, control_rate_hz: float, estimator: str | None = None
) -> tuple[TableTrial, dict[str, Any]]:
    """A trial on the control clock with its master orientation from the chosen estimator.

    Positions, the clutch and the toggle reach the control clock as ``to_control_rate`` puts
    them there (linear, sample-and-hold); the orientation comes from the estimator. With
    ``estimator`` None the trial's :func:`default_estimator` is used. slerp leaves the trial
    exactly as ``to_control_rate`` returns it (a trial with a logged arm: unchanged).

    Returns:
        (the trial, the record run.json keeps: estimator, why, and the noise fit).

    Raises:
        ReplayError: an unknown estimator, or a stream the estimator cannot use (named).
    """
    from preshape.replay.tables_io import TableTrial, to_control_rate

    chosen, why = default_estimator(tt.info, tt.rate_hz, control_rate_hz)
    if estimator is None and chosen != "slerp" and tt.trial.n_frames < _MIN_SAMPLES:
        chosen, why = "slerp", f"{tt.trial.n_frames} samples: too few for the Kalman estimate"
    if estimator is not None:
        if estimator not in ESTIMATORS:
            raise ReplayError(f"unknown master estimator {estimator!r} (expected {ESTIMATORS})")
        if estimator != chosen:
            why = "requested"
        chosen = estimator
    base = to_control_rate(tt, control_rate_hz)
    record: dict[str, Any] = {"estimator": chosen, "reason": why}
    if chosen == "slerp":
        info = dict(base.info, master_estimator=chosen)
        return TableTrial(base.trial, info, base.configurations, base.rate_hz), record
    t_src, t_dst = _clocks(tt, control_rate_hz)
    est = estimate_orientation(
        t_src, _source_quat(tt), t_dst, chosen, name=f"trial {tt.trial.trial_id!r} master pose"
    )
    record.update(est.record())
    trial = dataclasses.replace(base.trial, master_R=est.R, master_quat=est.quat)
    info = dict(base.info, master_estimator=chosen)
    return TableTrial(trial.validated(), info, base.configurations, base.rate_hz), record


def _clocks(tt: TableTrial, control_rate_hz: float) -> tuple[Array, Array]:
    """A trial's sample times and the control instants its replay runs at.

    The frames' own clock (``frame / rate``, as ingest writes ``t_s``); the control clock when
    the trial is resampled (a master-only stream at another rate), else the frames' clock.
    """
    t_src = np.arange(tt.trial.n_frames) / tt.rate_hz
    resampled = not bool(tt.info.get("has_arm", True)) and tt.rate_hz != control_rate_hz
    t_dst = control_clock(0.0, float(t_src[-1]), control_rate_hz) if resampled else t_src
    return t_src, t_dst


def _source_quat(tt: TableTrial) -> Array:
    tr = tt.trial
    return np.asarray(
        tr.master_quat if tr.master_quat is not None else matrix_to_quat(tr.master_R),
        dtype=np.float64,
    )


def estimate_trials(
    trials: list[TableTrial], control_rate_hz: float, estimator: str | None = None
) -> tuple[list[TableTrial], dict[str, Any], bool]:
    """:func:`estimate_trial` for every trial, with the record run.json keeps for the run.

    Returns:
        (the trials, the record: the estimator asked for, how many trials used each, and the
        per-trial record of every trial not slerped, whether an estimator other than slerp
        changed the master input of a trial with a logged arm — which makes that replay
        counterfactual).
    """
    out: list[TableTrial] = []
    used: dict[str, int] = {}
    estimated: dict[str, dict[str, Any]] = {}
    changed_logged = False
    for tt in trials:
        new, rec = estimate_trial(tt, control_rate_hz, estimator)
        out.append(new)
        used[rec["estimator"]] = used.get(rec["estimator"], 0) + 1
        if rec["estimator"] != "slerp":
            estimated[tt.trial.trial_id] = rec
            changed_logged = changed_logged or bool(tt.info.get("has_arm", True))
    record = {
        "requested": estimator or "auto",
        "used": dict(sorted(used.items())),
        "trials": estimated,
    }
    return out, record, changed_logged


def compare_estimators(
    tt: TableTrial, control_rate_hz: float, noise: NoiseFit | None = None
) -> tuple[Array, Array, dict[str, MasterEstimate]]:
    """Every estimator on one trial's recorded master stream (for the figure).

    Args:
        tt: the trial as loaded (before :func:`estimate_trial`).
        control_rate_hz: the replay's control rate.
        noise: a fit to reuse (e.g. from run.json's record); None: fitted here.

    Returns:
        (sample times, recorded quaternions, estimator → its estimate on the control clock).
    """
    t_src, t_dst = _clocks(tt, control_rate_hz)
    quat = _source_quat(tt)
    name = f"trial {tt.trial.trial_id!r} master pose"
    if noise is None:
        noise = fit_noise(t_src, quat_to_matrix(quat), name=name)
    out = {
        est: estimate_orientation(t_src, quat, t_dst, est, noise=noise, name=name)
        for est in ESTIMATORS
    }
    return t_src, quat, out
