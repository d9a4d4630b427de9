"""The Phantom Omni stylus gimbal's range, which forces large rotations to be re-clutched.

The three gimbal joints of the Omni (yaw, pitch, roll) have the limits of the device's URDF
(``../shared/data/geomagic.urdf``): yaw 3.92 … 8.83 rad, pitch −0.5 … 1.75 rad, roll
−2.58 … 2.58 rad. The operator model keeps the stylus orientation as a rotation from a neutral
pose at the middle of each range and approximates the gimbal's reach by a box on the components
of that rotation vector in the master base frame (the driver's frame, y up): pitch about x,
yaw about y (vertical), roll about z (the stylus axis at the neutral pose). The box is exact
for single-axis rotations from the neutral pose and a first-order approximation otherwise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from preshape.replay.urdf import read_chain

__all__ = ["GIMBAL_JOINT_LIMITS_RAD", "half_ranges", "limits_from_urdf"]

#: (lower, upper) of the three gimbal joints, from geomagic.urdf
GIMBAL_JOINT_LIMITS_RAD: dict[str, tuple[float, float]] = {
    "yaw": (3.92, 8.83),
    "pitch": (-0.5, 1.75),
    "roll": (-2.58, 2.58),
}


def half_ranges() -> NDArray[np.float64]:
    """Half-ranges about the master axes (x: pitch, y: yaw, z: roll), rad."""
    lim = GIMBAL_JOINT_LIMITS_RAD
    return np.array([(hi - lo) / 2.0 for lo, hi in (lim["pitch"], lim["yaw"], lim["roll"])])


def limits_from_urdf(path: str | Path) -> dict[str, tuple[float, float]]:
    """Read the gimbal joints' limits from a URDF (to check the constants above).

    Raises:
        ReplayError: the file is missing or not a valid URDF chain (``replay.urdf``'s parser,
            so there is one URDF reader in the project).
    """
    return {
        j.name: (j.lower, j.upper) for j in read_chain(path) if j.name in GIMBAL_JOINT_LIMITS_RAD
    }
