"""The kinematic USF WMRA arm (the slave): forward kinematics, Jacobian and resolved-rate step.

The arm is the 7-joint WMRA of the USF group, in modified (Craig) Denavit–Hartenberg form
``T_i = Rx(α_{i−1}) Tx(a_{i−1}) Rz(θ_i) Tz(d_i)`` with θ_i = q_i, every a = 0 and every twist
±90° (DESIGN §3.3). Lengths are in **mm** inside this module only, because the damping constants
of the USF code (w0 = 2·10⁷, k0 = 3.5·10⁵) are only meaningful in mm.

Why the kernel looks the way it does: the engine advances a few hundred trials in lockstep, so
every function works on a leading batch of any shape, and the hot path (:meth:`WMRA.step`, or
:meth:`WMRA.step_batch_last` without the transposes) is a fixed sequence of whole-batch numpy
calls with the batch as the *last* axis, on preallocated buffers laid out so that each call
walks few long contiguous runs (for a few hundred trials a call costs its runs, not its
arithmetic). With all a = 0 and twists of ±90°, ``Rx(α)`` only permutes and negates frame
columns, so one joint of the chain is three elementwise calls instead of a 4×4 product; the 6×6
systems are eliminated by explicit vectorised Gaussian elimination (SPD, no pivoting), because
numpy's batched LAPACK calls cost more for 6×6 than the arithmetic. Every operation is
elementwise along the batch and every reduction runs over a short leading axis in a fixed
order, so each trial's result is bit-identical whatever batch it was computed in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.replay.errors import ReplayError

__all__ = [
    "ALPHA_DEG",
    "D_MM",
    "K0",
    "QDOT_MAX",
    "Q_MAX_DEG",
    "Q_MIN_DEG",
    "READY_POSE_DEG",
    "W0",
    "WMRA",
    "ArmConstants",
    "StepInfo",
]

#: Link offsets d_1..d_7 (mm) of the two published DH tables (DESIGN §3.3).
D_MM: dict[str, tuple[float, ...]] = {
    # CARRTUSF/WMRA-Mod-Program test2/kinematics.cpp (re-measured, last used on the hardware)
    "2014": (120.4, 134.25, 503.345, 133.2, 386.658, -23.5, 377.5),
    # CARRTUSF/Master_Program test2/DH.cpp (the Omni-era code)
    "2010": (102.0, 133.0, 502.0, 90.0, 375.0, 0.0, 304.0),
}
#: Twists α_0..α_6 (deg); every a_{i−1} is zero.
ALPHA_DEG: tuple[float, ...] = (-90.0, 90.0, -90.0, 90.0, -90.0, 90.0, -90.0)
#: Joint limits (deg) of each table's code: the 2014 ones are DESIGN §3.3's
#: (WMRA-Mod-Program test2/optimization.cpp); the 2010 ones are Master_Program test2/Jlimit.cpp.
Q_MIN_DEG: dict[str, tuple[float, ...]] = {
    "2014": (-10.0, -15.0, -170.0, -170.0, -170.0, -90.0, -200.0),
    "2010": (-170.0, -45.0, -170.0, -170.0, -170.0, -79.0, -200.0),
}
Q_MAX_DEG: dict[str, tuple[float, ...]] = {
    "2014": (200.0, 120.0, 170.0, 170.0, 170.0, 90.0, 200.0),
    "2010": (170.0, 170.0, 170.0, 270.0, 170.0, 79.0, 200.0),
}
#: The ready pose (deg).
READY_POSE_DEG: tuple[float, ...] = (90.0, 90.0, 0.0, 90.0, 90.0, 60.0, 0.0)
#: Nakamura's variable damping of the arm-only USF controller (mm units).
W0 = 2.0e7
K0 = 3.5e5
#: Joint-rate limit (rad/s).
QDOT_MAX = 0.9

_N = 7


@dataclass(frozen=True)
class StepInfo:
    """What one resolved-rate step did, for logging (leading shape as the batch).

    Attributes:
        weights: (..., 7) the diagonal of W (1 for joints not weighted this step).
        damping: (...) the damping λ² added to J W⁻¹ Jᵀ (0 above w0).
        clamped: (..., 7) joints stopped at a limit this step.
        manipulability: (...) w = sqrt(det(J W⁻¹ Jᵀ)), the measure the damping law uses (equals
            the arm's manipulability sqrt(det(J Jᵀ)) when every weight is 1).
        qdot: (..., 7) the joint rates actually applied (rad/s), after limits and rate clamp.
        grad_abs: (..., 7) |∂H/∂q| at the q of this step; pass it back as ``grad_prev`` to the
            next step (the USF code keeps it in a static variable).
    """

    weights: NDArray[np.float64]
    damping: NDArray[np.float64]
    clamped: NDArray[np.bool_]
    manipulability: NDArray[np.float64]
    qdot: NDArray[np.float64]
    grad_abs: NDArray[np.float64]


class ArmConstants(NamedTuple):
    """The arm in the form the compiled frame step reads (:meth:`WMRA.kernel_constants`).

    Attributes:
        table: (7, 7) rows in the order of ``replay.kernel.ARM_ROWS`` (d_mm, the two sign rows
            of the chain, −σ, q_min, q_max, ¼ (q_max − q_min)²), one column per joint.
        w0: manipulability below which damping switches on (mm units).
        k0: damping gain (mm units).
        qdot_max: joint-rate limit (rad/s).
        per_joint: the rate clamp saturates each joint alone (``rate_clamp="per_joint"``)
            instead of scaling the whole q̇ (``"scale"``).
    """

    table: NDArray[np.float64]
    w0: float
    k0: float
    qdot_max: float
    per_joint: bool


class WMRA:
    """The USF WMRA arm in mm and rad.

    An instance keeps preallocated buffers per batch size, so it is not thread-safe: use one
    instance per thread (processes and Dask workers each build their own).

    Args:
        table: ``"2014"`` (re-measured, the default) or ``"2010"`` (the Omni-era DH table).
        qdot_max: joint-rate limit (rad/s).
        w0: manipulability below which damping switches on (mm units).
        k0: damping gain (mm units).
        rate_clamp: ``"scale"`` (default) scales the whole q̇ so that max |q̇_i| ≤ qdot_max,
            which keeps the direction of the joint motion and so the direction of the tool
            motion; ``"per_joint"`` saturates each joint alone as the USF code does
            (``dq_i = sign(dq_i)·dq_max``), which bends the tool path.

    Raises:
        ReplayError: unknown table or rate clamp.
    """

    def __init__(
        self,
        table: str = "2014",
        *,
        qdot_max: float = QDOT_MAX,
        w0: float = W0,
        k0: float = K0,
        rate_clamp: Literal["scale", "per_joint"] = "scale",
    ) -> None:
        if table not in D_MM:
            raise ReplayError(f"WMRA table {table!r}: expected one of {sorted(D_MM)}")
        if rate_clamp not in ("scale", "per_joint"):
            raise ReplayError(f"WMRA rate_clamp {rate_clamp!r}: expected 'scale' or 'per_joint'")
        self.table = table
        self.d_mm = np.array(D_MM[table], dtype=np.float64)
        self.alpha = np.deg2rad(np.array(ALPHA_DEG))
        self.q_min = np.deg2rad(np.array(Q_MIN_DEG[table]))
        self.q_max = np.deg2rad(np.array(Q_MAX_DEG[table]))
        self.ready_pose = np.deg2rad(np.array(READY_POSE_DEG))
        self.qdot_max = float(qdot_max)
        self.w0 = float(w0)
        self.k0 = float(k0)
        self.rate_clamp = rate_clamp
        # sin α_{i−1} is exactly ±1 (cos α = 0), so Rx(α) maps the frame columns (x, y, z) to
        # (x, σz, −σy): a joint turns (x, z) into the new (x, y) and the old y into the new z.
        sigma = np.round(np.sin(self.alpha))
        sigma_before = np.concatenate(([-1.0], sigma[:-1]))  # z_i = −σ_{i−1} y_{i−1}; z_0 = e_z
        # [σ s, σ c] times −σ_{i−1}, because the old z is −σ_{i−1} times the y column of the
        # frame before (for joint 1 the "y before" is e_z itself).
        self._s_sign = (sigma * -sigma_before)[:, None]
        self._neg_s_sign = -self._s_sign
        self._neg_sigma = (-sigma)[:, None, None]
        self._d_row = self.d_mm[None, :, None]
        self._qmin_c = self.q_min[:, None]
        self._qmax_c = self.q_max[:, None]
        # ¼ (q_max − q_min)² of H(q), the Chan–Dubey joint-limit criterion.
        self._quarter_range2 = (0.25 * (self.q_max - self.q_min) ** 2)[:, None]
        self._workspaces: dict[int, _Workspace] = {}

    def __repr__(self) -> str:
        return f"WMRA(table={self.table!r}, rate_clamp={self.rate_clamp!r})"

    def kernel_constants(self) -> ArmConstants:
        """The arm's constants for the compiled frame step (:mod:`replay.kernel`).

        Returns:
            An :class:`ArmConstants` with a fresh (7, 7) ``table``.
        """
        table = np.stack(
            [
                self.d_mm,
                self._neg_s_sign[:, 0],
                self._s_sign[:, 0],
                self._neg_sigma[:, 0, 0],
                self.q_min,
                self.q_max,
                self._quarter_range2[:, 0],
            ]
        )
        return ArmConstants(
            table=np.ascontiguousarray(table),
            w0=self.w0,
            k0=self.k0,
            qdot_max=self.qdot_max,
            per_joint=self.rate_clamp == "per_joint",
        )

    # ------------------------------------------------------------------------------ workspace

    def _workspace(self, B: int) -> _Workspace:
        ws = self._workspaces.get(B)
        if ws is None:
            if len(self._workspaces) >= _MAX_WORKSPACES:
                self._workspaces.pop(next(iter(self._workspaces)))
            ws = self._workspaces[B] = _Workspace(B)
        return ws

    def _as_batch(self, q: ArrayLike, name: str = "q") -> tuple[NDArray[np.float64], tuple]:
        """(..., 7) → contiguous (7, B) and the leading shape."""
        arr = np.asarray(q, dtype=np.float64)
        if arr.ndim == 0 or arr.shape[-1] != _N:
            raise ReplayError(f"WMRA {name}: expected shape (..., 7), got {arr.shape}")
        lead = arr.shape[:-1]
        return np.ascontiguousarray(arr.reshape(-1, _N).T), lead

    # ----------------------------------------------------------------------------- kinematics

    def _kinematics(self, qt: NDArray[np.float64], ws: _Workspace, *, positions: bool) -> None:
        """Run the DH recursion and the Jacobian for joint angles laid out batch-last.

        Fills ``ws.F`` (x and y columns of frames 0..7), ``ws.JZ`` (rows 0–5 the Jacobian
        [v; ω], rows 6–7 copies of z_x, z_y for the cross product), ``ws.R`` (lever arms) and,
        with ``positions``, ``ws.P`` (frame origins 0..7). All in the base frame, mm.

        Every array is laid out so that each numpy call walks few, long contiguous runs: on
        small batches the cost of a call is its number of runs, not its arithmetic.
        """
        ws.cached_q = None
        # sin and cos from one tan of the half angle, t = tan(q/2): numpy's float64 tan is
        # vectorised, its sin and cos are not, and this halves the cost of the trigonometry.
        # sin q = 2t / (1 + t²) and cos q = 1 − t sin q (a few ulp).
        multiply = np.multiply
        t, t2, K = ws.t_half, ws.t2, ws.K
        # K[i] = [[σ' sin q, cos q], [σ' cos q, −sin q]] maps (y_{i−1}, x_{i−1}) to (x_i, y_i),
        # where σ' = −σ_{i−2} σ_{i−1} folds z_{i−1} = −σ_{i−2} y_{i−2} into the coefficients.
        cos_q, neg_sin = K[:, 0, 1, 0], K[:, 1, 1, 0]
        multiply(qt, 0.5, out=t)
        np.tan(t, out=t)
        multiply(t, t, out=t2)
        np.add(t2, 1.0, out=t2)
        np.divide(-2.0, t2, out=t2)
        multiply(t, t2, out=neg_sin)
        multiply(t, neg_sin, out=cos_q)
        np.add(cos_q, 1.0, out=cos_q)
        multiply(neg_sin, self._neg_s_sign, out=K[:, 0, 0, 0])
        multiply(cos_q, self._s_sign, out=K[:, 1, 0, 0])
        # R_i = R_{i−1} Rx(α_{i−1}) Rz(q_i): x' = c x + σ s z,  y' = −s x + σ c z. The columns
        # are stored in the order e_z, x_0, y_0, x_1, y_1, ..., so (y_{i−1}, x_i) is one
        # contiguous pair and a joint is one product and one sum.
        cols, prod = ws.cols, ws.prod22
        for i in range(_N):
            multiply(K[i], cols[2 * i : 2 * i + 2], out=prod)
            np.add(prod[:, 0], prod[:, 1], out=cols[2 * i + 3 : 2 * i + 5])
        F = ws.F
        # Joint axes z_1..z_7 = −σ y_0..y_6 (rows 3–5 of the Jacobian).
        JZ = ws.JZ
        np.multiply(F[:_N, 1], self._neg_sigma, out=ws.z_by_joint)
        JZ[6:8] = JZ[3:5]
        # p_i = p_{i−1} + d_i z_i (a = 0: each offset runs along the new joint axis).
        D = ws.D
        np.multiply(JZ[3:6], self._d_row, out=D)
        if positions:
            P = ws.P
            for k in range(_N):
                np.add(P[:, k], D[:, k], out=P[:, k + 1])
        # Lever arm of joint k: r_k = p_7 − p_{k−1} = Σ_{i ≥ k} d_i z_i (the axis of joint k
        # passes through p_{k−1}), summed from the tool inward.
        R = ws.R
        R[0:3, _N - 1] = D[:, _N - 1]
        for k in range(_N - 2, -1, -1):
            np.add(R[0:3, k + 1], D[:, k], out=R[0:3, k])
        R[3:5] = R[0:2]
        # Column k of J is [z_k × r_k; z_k].
        np.multiply(JZ[4:7], R[2:5], out=JZ[0:3])
        np.multiply(JZ[5:8], R[1:4], out=ws.tmp37)
        np.subtract(JZ[0:3], ws.tmp37, out=JZ[0:3])

    @staticmethod
    def _frames(ws: _Workspace, idx: slice | int) -> NDArray[np.float64]:
        """Fresh homogeneous frames (B, n, 4, 4) (or (B, 4, 4) for an int index)."""
        sel = [idx] if isinstance(idx, int) else list(range(*idx.indices(_N + 1)))
        out = np.zeros((ws.B, len(sel), 4, 4))
        F, P = ws.F, ws.P
        for n, k in enumerate(sel):
            out[:, n, :3, 0] = F[k, 0].T
            out[:, n, :3, 1] = F[k, 1].T
            out[:, n, :3, 2] = (ws.ez if k == 0 else ws.JZ[3:6, k - 1]).T
            # The tool origin as :meth:`fk` computes it (the lever arm of joint 1 is p_7).
            out[:, n, :3, 3] = (ws.R[0:3, 0] if k == _N else P[:, k]).T
        out[:, :, 3, 3] = 1.0
        return out[:, 0] if isinstance(idx, int) else out

    @staticmethod
    def _tool_pose(ws: _Workspace) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Fresh tool orientation (B, 3, 3) and origin (B, 3) (mm) from the chain."""
        R = np.empty((ws.B, 3, 3))
        R[:, :, 0] = ws.F[_N, 0].T
        R[:, :, 1] = ws.F[_N, 1].T
        R[:, :, 2] = ws.JZ[3:6, _N - 1].T
        # p_7 − p_0 is the lever arm of joint 1, and p_0 = 0.
        return R, np.ascontiguousarray(ws.R[0:3, 0].T)

    def fk(self, q: ArrayLike) -> NDArray[np.float64]:
        """Tool frame in the base frame.

        Args:
            q: (..., 7) joint angles (rad).

        Returns:
            (..., 4, 4) homogeneous transform, translation in mm.
        """
        qt, lead = self._as_batch(q)
        ws = self._workspace(qt.shape[1])
        self._kinematics(qt, ws, positions=False)
        R, p = self._tool_pose(ws)
        T = np.zeros((ws.B, 4, 4))
        T[:, :3, :3] = R
        T[:, :3, 3] = p
        T[:, 3, 3] = 1.0
        return T.reshape(*lead, 4, 4)

    def pose_batch_last(self, qt: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Tool pose of joint angles laid out batch-last, keeping the chain for the next step.

        An engine needs the gripper pose of q_t (for the observation, eq. 1) before it steps
        the arm from the same q_t. This computes the chain once: a following
        :meth:`step_batch_last` with equal joint angles (checked value by value) reuses it
        instead of recomputing it. Any other kinematics call in between drops the reuse.

        Args:
            qt: (7, B) joint angles (rad).

        Returns:
            ``(R (B, 3, 3), p_mm (B, 3))``, equal to :meth:`fk` of ``qt.T``.
        """
        qt = self._check_batch_last(qt)
        ws = self._workspace(qt.shape[1])
        self._kinematics(qt, ws, positions=False)
        ws.cached_q = qt.copy()
        return self._tool_pose(ws)

    @staticmethod
    def _check_batch_last(qt: ArrayLike) -> NDArray[np.float64]:
        arr = np.asarray(qt, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[0] != _N:
            raise ReplayError(f"WMRA.step q: expected shape (7, B), got {arr.shape}")
        return arr

    def link_frames(self, q: ArrayLike) -> NDArray[np.float64]:
        """Base frame and the frames of links 1..7 (the last is the tool), e.g. for ``/tf``.

        Args:
            q: (..., 7) joint angles (rad).

        Returns:
            (..., 8, 4, 4) transforms from the base frame, translations in mm.
        """
        qt, lead = self._as_batch(q)
        ws = self._workspace(qt.shape[1])
        self._kinematics(qt, ws, positions=True)
        return self._frames(ws, slice(0, _N + 1)).reshape(*lead, _N + 1, 4, 4)

    def jacobian(self, q: ArrayLike) -> NDArray[np.float64]:
        """Base-frame geometric Jacobian at the tool point.

        Args:
            q: (..., 7) joint angles (rad).

        Returns:
            (..., 6, 7) with rows [v (mm/s); ω (rad/s)] per unit q̇ (rad/s).
        """
        qt, lead = self._as_batch(q)
        ws = self._workspace(qt.shape[1])
        self._kinematics(qt, ws, positions=False)
        return np.moveaxis(ws.J, -1, 0).reshape(*lead, 6, _N).copy()

    def fk_jacobian(self, q: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Tool frame and Jacobian from one pass of the chain.

        Returns:
            ``(T, J)``: (..., 4, 4) as :meth:`fk` and (..., 6, 7) as :meth:`jacobian`.
        """
        qt, lead = self._as_batch(q)
        ws = self._workspace(qt.shape[1])
        self._kinematics(qt, ws, positions=True)
        T = self._frames(ws, _N).reshape(*lead, 4, 4)
        return T, np.moveaxis(ws.J, -1, 0).reshape(*lead, 6, _N).copy()

    def manipulability(self, q: ArrayLike) -> NDArray[np.float64]:
        """Yoshikawa's manipulability sqrt(det(J Jᵀ)) in the module's mm units.

        Args:
            q: (..., 7) joint angles (rad).

        Returns:
            (...) manipulability (mm³ for the mixed [mm; rad] rows).
        """
        qt, lead = self._as_batch(q)
        ws = self._workspace(qt.shape[1])
        self._kinematics(qt, ws, positions=False)
        self._gram(ws, None)
        ws.M[6] = 0.0
        with np.errstate(over="ignore", invalid="ignore"):
            self._forward(ws.M, ws.f, ws.t)
            w = self._sqrt_det(ws.M)
        return w.reshape(lead)

    # -------------------------------------------------------------------------- linear algebra

    @staticmethod
    def _gram(ws: _Workspace, winv: NDArray[np.float64] | None) -> None:
        """``ws.M[:6] = J W⁻¹ Jᵀ``: its 21 distinct entries, then mirrored.

        The rows of J (each a contiguous (7, B) block) are gathered pairwise so that one
        product and one sum over the seven joints (in a fixed order) give all 21 entries.
        """
        J = ws.J
        if winv is None:
            Jw = J
        else:
            Jw = ws.Jw
            np.multiply(J, winv, out=Jw)
        np.take(Jw, _IU, axis=0, out=ws.GI, mode="clip")
        np.take(J, _JU, axis=0, out=ws.GJ, mode="clip")
        np.multiply(ws.GI, ws.GJ, out=ws.GI)
        np.sum(ws.GI, axis=1, out=ws.G21)
        np.take(ws.G21, _SYM, axis=0, out=ws.A36, mode="clip")

    @staticmethod
    def _forward(M: NDArray[np.float64], f: NDArray[np.float64], t: NDArray[np.float64]) -> None:
        """Forward Gaussian elimination, no pivoting (A is SPD), of an augmented system.

        ``M`` (7, 6, B) holds [A | b] transposed: rows 0–5 are A (symmetric, so Aᵀ = A) and
        row 6 is b; a row operation on [A | b] is then a column operation on M, and the
        multipliers of step j are the contiguous row M[j, j+1:]. Overwrites M; its diagonal
        ends up holding the pivots, whose product is det A. ``f`` (5, B) and ``t`` (6, 5, B)
        are scratch.

        No pivot is guarded: a zero pivot (an exactly singular A) turns the row's
        determinant into 0 or NaN, both read as w = 0, and such a row is damped and
        eliminated again with λ² > 0, so its undamped result is never used.
        """
        multiply, divide, subtract = np.multiply, np.divide, np.subtract
        for j in range(5):
            fj = f[: 5 - j]
            divide(M[j, j + 1 :], M[j, j], out=fj)
            tj = t[: 6 - j, : 5 - j]
            multiply(M[j + 1 :, j, None], fj, out=tj)
            subtract(M[j + 1 :, j + 1 :], tj, out=M[j + 1 :, j + 1 :])

    @staticmethod
    def _backward(
        M: NDArray[np.float64], y: NDArray[np.float64], f: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Back substitution after :meth:`_forward`; the solution goes to ``y`` (6, B)."""
        multiply, divide, subtract = np.multiply, np.divide, np.subtract
        rhs = M[6]
        for j in range(5, -1, -1):
            divide(rhs[j], M[j, j], out=y[j])
            if j:
                multiply(M[j, :j], y[j], out=f[:j])
                subtract(rhs[:j], f[:j], out=rhs[:j])
        return y

    @staticmethod
    def _sqrt_det(M: NDArray[np.float64]) -> NDArray[np.float64]:
        """sqrt(det A) from the pivots on the diagonal of an eliminated ``M`` (fresh array).

        The product runs over the six pivots in order; a negative or NaN determinant (a
        numerically singular A) gives 0, the strongest damping.
        """
        det = np.multiply.reduce(M.reshape(6 * _N, M.shape[2])[: 6 * _N - 6 : _N], axis=0)
        np.fmax(det, 0.0, out=det)  # fmax maps NaN to 0
        return np.sqrt(det, out=det)

    # ------------------------------------------------------------------------- resolved rate

    def limit_gradient(self, q: ArrayLike) -> NDArray[np.float64]:
        """∂H/∂q of the joint-limit criterion H(q) = Σ ¼ (q_max−q_min)² / ((q_max−q)(q−q_min)).

        Args:
            q: (..., 7) joint angles (rad).

        Returns:
            (..., 7) the gradient (±inf at a limit).
        """
        arr = np.asarray(q, dtype=np.float64)
        u = self.q_max - arr
        v = arr - self.q_min
        with np.errstate(divide="ignore"):
            return 0.25 * (self.q_max - self.q_min) ** 2 * (v - u) / (u * v) ** 2

    def step(
        self,
        q: ArrayLike,
        xdot: ArrayLike,
        dt: float,
        *,
        grad_prev: ArrayLike | None = None,
    ) -> tuple[NDArray[np.float64], StepInfo]:
        """One resolved-rate step of the USF controller (DESIGN §3.3).

        The law is Chan & Dubey's weighted least norm with Nakamura's singularity-robust
        inverse, as in the USF ``WMRA_Opt``:

        1. Joint-limit weights ``W = diag(1 + |∂H/∂q_i|)`` for the joints whose |∂H/∂q_i| has
           not decreased since the previous step, 1 for the others. |∂H/∂q_i| grows exactly
           while joint i moves toward its nearer limit, so this is "weighted while moving
           toward a limit" judged by the previous step's motion, as the USF code does (it keeps
           the last |∂H/∂q| in a static variable). ``grad_prev`` is that value
           (``StepInfo.grad_abs`` of the previous step); None means no previous step, i.e.
           zeros as in the USF code, so every joint starts weighted. A joint at or beyond a
           limit gets weight 1 and is left to rule 4.
        2. Damping: ``w = sqrt(det(J W⁻¹ Jᵀ))``; ``λ² = k0 (1 − w/w0)²`` when w < w0, else 0.
        3. ``q̇ = W⁻¹ Jᵀ (J W⁻¹ Jᵀ + λ² I)⁻¹ ẋ``.
        4. Rate clamp ``|q̇_i| ≤ qdot_max`` (see ``rate_clamp``); then every joint whose step
           would reach or pass a limit moving outward is stopped (q̇_i = 0), so a joint inside
           its range never reaches a limit (where ∂H/∂q is infinite and its weight would
           freeze it for good); q_new is finally clipped into [q_min, q_max], which only
           matters for a q given at or outside its range. The USF code stops a joint at a
           limit whatever its direction, so it can never come back; here it may move inward.

        Args:
            q: (..., 7) joint angles (rad).
            xdot: (..., 6) commanded tool twist [v (mm/s); ω (rad/s)] in the base frame.
            dt: step length (s).
            grad_prev: (..., 7) |∂H/∂q| of the previous step, or None.

        Returns:
            ``(q_new (..., 7), StepInfo)``, all fresh arrays.

        Raises:
            ReplayError: shapes do not match or dt is not positive.
        """
        qt, lead = self._as_batch(q)
        B = qt.shape[1]
        xd = np.asarray(xdot, dtype=np.float64)
        if xd.shape != (*lead, 6):
            raise ReplayError(f"WMRA.step xdot: expected shape {(*lead, 6)}, got {xd.shape}")
        gprev = None
        if grad_prev is not None:
            gp = np.asarray(grad_prev, dtype=np.float64)
            if gp.shape != (*lead, _N):
                raise ReplayError(
                    f"WMRA.step grad_prev: expected shape {(*lead, _N)}, got {gp.shape}"
                )
            gprev = gp.reshape(B, _N).T
        q_new, info = self.step_batch_last(qt, xd.reshape(B, 6).T, dt, grad_prev=gprev)

        def out(a: NDArray) -> NDArray:
            return np.ascontiguousarray(a.T).reshape(*lead, _N)

        return out(q_new), StepInfo(
            weights=out(info.weights),
            damping=info.damping.reshape(lead),
            clamped=out(info.clamped),
            manipulability=info.manipulability.reshape(lead),
            qdot=out(info.qdot),
            grad_abs=out(info.grad_abs),
        )

    def step_batch_last(
        self,
        qt: ArrayLike,
        xdot_t: ArrayLike,
        dt: float,
        *,
        grad_prev: ArrayLike | None = None,
    ) -> tuple[NDArray[np.float64], StepInfo]:
        """:meth:`step` on arrays laid out batch-last, for an engine that keeps them so.

        Same law and bit-identical results as :meth:`step`, without its transposes.

        Args:
            qt: (7, B) joint angles (rad).
            xdot_t: (6, B) commanded twists [mm/s; rad/s].
            dt: step length (s).
            grad_prev: (7, B) |∂H/∂q| of the previous step, or None.

        Returns:
            ``(q_new (7, B), StepInfo)`` with fields (7, B) and (B,), all fresh arrays.

        Raises:
            ReplayError: shapes do not match or dt is not positive.
        """
        qt = self._check_batch_last(qt)
        B = qt.shape[1]
        xd = np.asarray(xdot_t, dtype=np.float64)
        if xd.shape != (6, B):
            raise ReplayError(f"WMRA.step xdot: expected shape {(6, B)}, got {xd.shape}")
        if not dt > 0.0:
            raise ReplayError(f"WMRA.step dt: expected a positive step length, got {dt}")
        if grad_prev is None:
            gprev = np.zeros((_N, B))
        else:
            gprev = np.asarray(grad_prev, dtype=np.float64)
            if gprev.shape != (_N, B):
                raise ReplayError(
                    f"WMRA.step grad_prev: expected shape {(_N, B)}, got {gprev.shape}"
                )
        ws = self._workspace(B)
        # Division by zero (a joint exactly at a limit) and overflow (the undamped elimination
        # at an exact singularity, whose result the damped solve replaces) are expected.
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
            return self._step_kernel(qt, xd, dt, gprev, ws)

    def _step_kernel(
        self,
        qt: NDArray[np.float64],
        xd: NDArray[np.float64],
        dt: float,
        gprev: NDArray[np.float64],
        ws: _Workspace,
    ) -> tuple[NDArray[np.float64], StepInfo]:
        cached = ws.cached_q
        if cached is None or not np.array_equal(cached, qt):
            self._kinematics(qt, ws, positions=False)

        # Weighted least norm (Chan & Dubey 1995): |∂H/∂q_i| = ¼ r_i² |2q_i − q_max − q_min| /
        # ((q_max − q_i)² (q_i − q_min)²); u v > 0 exactly when q is strictly inside.
        u = self._qmax_c - qt
        v = qt - self._qmin_c
        uv = u * v
        num = np.subtract(v, u, out=v)
        np.abs(num, out=num)
        num *= self._quarter_range2
        inside = uv > 0.0
        uv *= uv
        grad_abs = np.divide(num, uv, out=num)
        weighted = grad_abs >= gprev
        weighted &= inside
        weights = np.where(weighted, np.add(grad_abs, 1.0, out=u), 1.0)
        winv = np.divide(1.0, weights, out=uv)

        # Singularity-robust inverse (Nakamura) on the augmented system [J W⁻¹ Jᵀ | ẋ].
        M = ws.M
        self._gram(ws, winv)
        M[6] = xd
        np.copyto(ws.M0, M)
        self._forward(M, ws.f, ws.t)
        w = self._sqrt_det(M)
        damped = w < self.w0
        ratio = np.subtract(1.0, w / self.w0)
        ratio *= ratio
        damping = np.where(damped, np.multiply(ratio, self.k0, out=ratio), 0.0)
        rows = np.flatnonzero(damped)
        if 4 * rows.size > qt.shape[1]:
            # Many damped rows: eliminate the whole batch again on J W⁻¹ Jᵀ + λ² I. An
            # undamped row adds exactly 0 to its diagonal and repeats its arithmetic bit for
            # bit, so a row's result never depends on which other rows needed damping.
            np.copyto(M, ws.M0)
            M.reshape(6 * _N, qt.shape[1])[: 6 * _N - 6 : _N] += damping
            self._forward(M, ws.f, ws.t)
        elif rows.size:
            # A few damped rows: eliminate them alone (every operation is elementwise along
            # the batch, so this gives the same bits as the whole-batch redo).
            Ms = ws.M0[:, :, rows]
            Ms.reshape(6 * _N, rows.size)[: 6 * _N - 6 : _N] += damping[rows]
            k = rows.size
            self._forward(Ms, np.empty((5, k)), np.empty((6, 5, k)))
            M[:, :, rows] = Ms
        y = self._backward(M, ws.y, ws.f)
        qdot = np.multiply(ws.J, y[:, None], out=ws.Jw).sum(axis=0)
        qdot *= winv

        # Rate clamp.
        if self.rate_clamp == "scale":
            peak = np.abs(qdot).max(axis=0)
            scale = np.divide(self.qdot_max, peak, out=peak)
            np.minimum(scale, 1.0, out=scale)
            qdot *= scale
        else:
            np.minimum(qdot, self.qdot_max, out=qdot)
            np.maximum(qdot, -self.qdot_max, out=qdot)

        # Never cross a limit: stop a joint whose step would reach or pass it moving outward.
        q_next = qdot * dt
        q_next += qt
        clamped = (q_next >= self._qmax_c) & (qdot > 0.0)
        clamped |= (q_next <= self._qmin_c) & (qdot < 0.0)
        np.copyto(qdot, 0.0, where=clamped)
        q_new = np.multiply(qdot, dt, out=q_next)
        q_new += qt
        np.minimum(q_new, self._qmax_c, out=q_new)
        np.maximum(q_new, self._qmin_c, out=q_new)
        info = StepInfo(
            weights=weights,
            damping=damping,
            clamped=clamped,
            manipulability=w,
            qdot=qdot,
            grad_abs=grad_abs,
        )
        return q_new, info


_MAX_WORKSPACES = 8
# The 21 upper-triangle entries (i ≤ j) of a symmetric 6×6 matrix, and for each of its 36
# entries (row-major) the position of its value among those 21.
_IU, _JU = np.triu_indices(6)
_SYM = np.empty(36, dtype=np.intp)
for _k, (_i, _j) in enumerate(zip(_IU, _JU, strict=True)):
    _SYM[6 * _i + _j] = _k
    _SYM[6 * _j + _i] = _k


class _Workspace:
    """Preallocated buffers of one batch size, so the hot loop allocates almost nothing.

    Large temporaries that are allocated afresh every frame cost page faults that dwarf the
    arithmetic; keeping them here makes :meth:`WMRA.step` several times faster. A workspace
    belongs to one :class:`WMRA` instance, which is therefore not thread-safe.
    """

    def __init__(self, B: int) -> None:
        self.B = B
        # Joint angles whose chain the buffers hold, when pose_batch_last left it for a step.
        self.cached_q: NDArray[np.float64] | None = None
        self.t_half = np.empty((_N, B))
        self.t2 = np.empty((_N, B))
        self.K = np.empty((_N, 2, 2, 1, B))
        self.prod22 = np.empty((2, 2, 3, B))
        # Frame columns e_z, x_0, y_0, x_1, y_1, ..., x_7, y_7; F[i] = (x_i, y_i) is a view.
        self.cols = np.empty((2 * _N + 3, 3, B))
        self.cols[:3] = 0.0
        self.cols[0, 2] = 1.0
        self.cols[1, 0] = 1.0
        self.cols[2, 1] = 1.0
        self.F = self.cols[1:].reshape(_N + 1, 2, 3, B)
        self.ez = self.cols[0]
        # Rows 0–5: the Jacobian (component, joint, batch); rows 6–7 repeat z_x, z_y.
        self.JZ = np.empty((8, _N, B))
        self.J = self.JZ[:6]
        self.z_by_joint = self.JZ[3:6].transpose(1, 0, 2)
        self.D = np.empty((3, _N, B))
        self.P = np.empty((3, _N + 1, B))
        self.P[:, 0] = 0.0
        # Lever arms r_1..r_7 in rows 0–2, rows 3–4 repeat rows 0–1 for the cross product.
        self.R = np.empty((5, _N, B))
        self.tmp37 = np.empty((3, _N, B))
        self.Jw = np.empty((6, _N, B))
        self.GI = np.empty((21, _N, B))
        self.GJ = np.empty((21, _N, B))
        self.G21 = np.empty((21, B))
        # The augmented system [A | b] transposed: rows 0–5 A, row 6 b (see WMRA._forward).
        self.M = np.empty((_N, 6, B))
        self.A36 = self.M[:6].reshape(36, B)
        self.M0 = np.empty((_N, 6, B))
        self.f = np.empty((5, B))
        self.t = np.empty((6, 5, B))
        self.y = np.empty((6, B))
