"""Direction-based scaling of the commanded angular velocity (paper §III, eqs. 11–13).

With ω_p1 = ω_d/|ω_d| and ω_p2, ω_p3 completing a right-handed triad, eqs. 11–13 give

    ω_new = s_up (ω_i·ω_p1) ω_p1 + s_down (ω_i·ω_p2) ω_p2 + s_down (ω_i·ω_p3) ω_p3.

Because (ω_p1, ω_p2, ω_p3) is orthonormal, (ω_i·ω_p2) ω_p2 + (ω_i·ω_p3) ω_p3 is the part of ω_i
perpendicular to ω_p1, ω_i − (ω_i·ω_p1) ω_p1, so the same vector is

    ω_new = s_down ω_i + (s_up − s_down) (ω_i·ω_p1) ω_p1,

which needs no triad: whatever ω_p2, ω_p3 are chosen, the result is the same. This form is what
is computed (the replay engine calls it every frame on (B, 3) arrays); the tests check it
against the literal triad form.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.model.arrays import as_float_array
from preshape.model.errors import ModelError

__all__ = ["scale_angular_velocity"]


def scale_angular_velocity(
    omega_i: ArrayLike,
    omega_d: ArrayLike,
    s_up: float = 3.0,
    s_down: float = 0.2,
    *,
    mode: Literal["paper", "toward"] = "paper",
    eps: float = 1e-9,
) -> NDArray[np.float64]:
    """Scale ω_i up along ω_d and down across it (eqs. 11–13).

    Args:
        omega_i: (..., 3) the user's angular velocity (eq. 10 from the master).
        omega_d: (..., 3) the desired angular velocity toward the intended configuration;
            broadcast against ``omega_i``.
        s_up: factor along ω_p1 (paper: 3).
        s_down: factor across ω_p1 (paper: 0.2).
        mode: ``"paper"`` scales the projection on ω_p1 by s_up whatever its sign, as eq. 12
            is written. ``"toward"`` scales it by s_up only where ω_i·ω_p1 > 0 (the motion
            turns the gripper toward the target); where ω_i·ω_p1 ≤ 0 the whole of ω_i is
            scaled by s_down, so turning away is slowed in every direction.
        eps: where |ω_d| < eps (the gripper is already aligned, ω_p1 undefined) ω_i is
            returned unchanged.

    Returns:
        (..., 3) ω_new.

    Raises:
        ModelError: shapes that are not (..., 3), or an unknown mode.
    """
    w_i = as_float_array(omega_i, "omega_i")
    w_d = as_float_array(omega_d, "omega_d")
    if w_i.shape[-1:] != (3,) or w_d.shape[-1:] != (3,):
        raise ModelError(
            f"omega_i, omega_d: expected shape (..., 3), got {w_i.shape} and {w_d.shape}"
        )
    if mode not in ("paper", "toward"):
        raise ModelError(f"mode: expected 'paper' or 'toward', got {mode!r}")
    norm_d = np.sqrt(np.sum(w_d * w_d, axis=-1, keepdims=True))
    aligned = norm_d < eps
    p1 = w_d / np.where(aligned, 1.0, norm_d)  # ω_p1
    a_p1 = np.sum(w_i * p1, axis=-1, keepdims=True)  # eq. 11
    gain: float | NDArray[np.float64] = s_up - s_down  # per row in "toward" mode
    if mode == "toward":
        gain = np.where(a_p1 > 0.0, gain, 0.0)
    # eqs. 12–13 without the triad (see the module docstring)
    w_new = s_down * w_i + (gain * a_p1) * p1
    return np.where(aligned, w_i, w_new)
