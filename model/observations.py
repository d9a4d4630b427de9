"""The HMM's observation vector (paper eq. 1)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.model.arrays import as_float_array
from preshape.model.errors import ModelError

__all__ = ["observations"]


def observations(z: ArrayLike, C: ArrayLike) -> NDArray[np.float64]:
    """Projections of the gripper z-axis on every alignment vector: O = [z·C_1, …, z·C_N].

    Args:
        z: (..., 3) gripper z-axes in the robot base frame (``R[..., :, 2]``).
        C: (N, 3) alignment vectors C_j (base frame), one per grasp configuration.

    Returns:
        (..., N) observation vectors (eq. 1).

    Raises:
        ModelError: z or C is not an array of numbers or has the wrong shape.
    """
    z = as_float_array(z, "z")
    C = as_float_array(C, "C")
    if z.ndim < 1 or z.shape[-1] != 3:
        raise ModelError(f"z: expected shape (..., 3), got {z.shape}")
    if C.ndim != 2 or C.shape[1] != 3:
        raise ModelError(f"C: expected shape (N, 3), got {C.shape}")
    # eq. 1, k = z · C_x, written out so each entry is the same 3-term sum at any leading shape
    return z[..., None, 0] * C[:, 0] + z[..., None, 1] * C[:, 1] + z[..., None, 2] * C[:, 2]
