"""The master: Phantom Omni / Geomagic Touch stylus kinematics and the USF master→slave map.

The stylus pose follows from the six sensed joints through the chain of the device's URDF
(``waist`` z → ``shoulder`` x → ``elbow`` x → ``yaw`` y → ``pitch`` x → ``roll`` y, DESIGN §3.4),
read from the file, never copied by hand.

Joint conventions. The ROS driver that recorded ``../shared/data`` (WPI-AIM/ros_geomagic,
``geomagic_control/src/device_node.cpp``) publishes the OpenHaptics joint and gimbal angles θ
already converted to the URDF's joints: ``waist = −θ1``, ``shoulder = θ2``, ``elbow = θ3`` (the
elbow relative to the shoulder link), ``yaw = −θ4 + π``, ``pitch = −θ5 − 3π/4``,
``roll = θ6 + π``. So the bag's ``/Geomagic/joint_states`` go straight into
:meth:`Omni.stylus_pose`; raw OpenHaptics angles go through :func:`openhaptics_to_urdf` first.

The USF mapping (the 2010 code) is clutched, incremental and 1:1, with the axes
WMRA [x, y, z] = Omni [−z, −x, +y] (:data:`MASTER_TO_WMRA`) for both the position increment and
the rotation increment (:func:`master_twist`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from preshape.replay.errors import ReplayError
from preshape.replay.frame_math import master_twist_si
from preshape.replay.urdf import UrdfJoint, read_chain

__all__ = [
    "DEFAULT_URDF",
    "MASTER_TO_WMRA",
    "OMNI_JOINTS",
    "Omni",
    "master_twist",
    "openhaptics_to_urdf",
]

#: The device's URDF in the shared data folder next to the repository.
DEFAULT_URDF = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "geomagic.urdf"
#: The six sensed joints, in chain order.
OMNI_JOINTS: tuple[str, ...] = ("waist", "shoulder", "elbow", "yaw", "pitch", "roll")
#: WMRA base ← Omni base: WMRA [x, y, z] = Omni [−z, −x, +y] (a proper rotation, det = +1).
MASTER_TO_WMRA = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
MASTER_TO_WMRA.setflags(write=False)


def openhaptics_to_urdf(theta: ArrayLike) -> NDArray[np.float64]:
    """OpenHaptics joint and gimbal angles θ1..θ6 → the URDF joints, as the ROS driver does.

    Args:
        theta: (..., 6) angles (rad) as ``hdGetDoublev(HD_CURRENT_JOINT_ANGLES)`` then
            ``HD_CURRENT_GIMBAL_ANGLES`` return them.

    Returns:
        (..., 6) ``waist, shoulder, elbow, yaw, pitch, roll`` (rad).
    """
    th = np.asarray(theta, dtype=np.float64)
    if th.ndim == 0 or th.shape[-1] != 6:
        raise ReplayError(f"OpenHaptics angles: expected shape (..., 6), got {th.shape}")
    out = np.empty_like(th)
    out[..., 0] = -th[..., 0]
    out[..., 1] = th[..., 1]
    out[..., 2] = th[..., 2]
    out[..., 3] = -th[..., 3] + np.pi
    out[..., 4] = -th[..., 4] - 0.75 * np.pi
    out[..., 5] = th[..., 5] + np.pi
    return out


def _axis_rotation(axis: NDArray[np.float64], q: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotations (..., 3, 3) by angles q (...) about one unit axis (Rodrigues)."""
    c, s = np.cos(q), np.sin(q)
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    aa = np.outer(axis, axis)
    return c[..., None, None] * np.eye(3) + s[..., None, None] * K + (1.0 - c)[..., None, None] * aa


class Omni:
    """The Phantom Omni / Geomagic Touch as its URDF describes it.

    Args:
        urdf_path: the device URDF; default ``../shared/data/geomagic.urdf`` next to the repo.

    Raises:
        ReplayError: no URDF at the path, or its chain is not the six Omni joints.
    """

    def __init__(self, urdf_path: str | Path | None = None) -> None:
        path = DEFAULT_URDF if urdf_path is None else Path(urdf_path)
        if urdf_path is None and not path.exists():
            raise ReplayError(
                f"Omni: no URDF given and the default {path} does not exist; pass urdf_path"
            )
        chain = read_chain(path)
        movable = [j for j in chain if j.type in ("revolute", "continuous")]
        names = tuple(j.name for j in movable)
        if names != OMNI_JOINTS:
            raise ReplayError(f"{path}: expected the Omni joints {OMNI_JOINTS}, got {names}")
        self.urdf_path = path
        self.chain: tuple[UrdfJoint, ...] = tuple(chain)
        self.joint_names = names
        self.lower = np.array([j.lower for j in movable])
        self.upper = np.array([j.upper for j in movable])
        self.base_link = chain[0].parent
        self.stylus_link = chain[-1].child
        self.gimbal_link = next(j.child for j in chain if j.name == "pitch")

    def __repr__(self) -> str:
        return f"Omni(urdf_path={str(self.urdf_path)!r})"

    def link_poses(
        self, joints: ArrayLike
    ) -> tuple[tuple[str, ...], NDArray[np.float64], NDArray[np.float64]]:
        """Every link frame of the chain in the device base frame.

        Args:
            joints: (..., 6) ``waist, shoulder, elbow, yaw, pitch, roll`` (rad, URDF convention,
                as the bag's ``/Geomagic/joint_states``).

        Returns:
            ``(links, R (..., L, 3, 3), p (..., L, 3))``: the link names from the base outward
            (the base itself first) and their orientations (base ← link) and origins (m).

        Raises:
            ReplayError: joints are not (..., 6).
        """
        q = np.asarray(joints, dtype=np.float64)
        if q.ndim == 0 or q.shape[-1] != 6:
            raise ReplayError(f"Omni joints: expected shape (..., 6), got {q.shape}")
        lead = q.shape[:-1]
        R = np.broadcast_to(np.eye(3), (*lead, 3, 3)).copy()
        p = np.zeros((*lead, 3))
        Rs, ps, links = [R], [p], [self.base_link]
        k = 0
        for joint in self.chain:
            # Parent link → joint frame (the fixed origin), then the joint's own rotation.
            p = p + np.einsum("...ij,j->...i", R, joint.xyz)
            R = R @ joint.origin_rotation
            if joint.type in ("revolute", "continuous"):
                R = R @ _axis_rotation(joint.axis, q[..., k])
                k += 1
            Rs.append(R)
            ps.append(p)
            links.append(joint.child)
        return tuple(links), np.stack(Rs, axis=-3), np.stack(ps, axis=-2)

    def stylus_pose(self, joints: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Stylus pose in the device base frame from the six joint angles.

        The orientation is the stylus link's. The position is the gimbal centre, where the
        yaw, pitch and roll axes meet (the origin of the link after ``pitch``): the point
        OpenHaptics and the driver report as the stylus position, which the gimbal angles do
        not move. (The URDF's stylus link origin sits 23 mm from it along the roll axis.)

        Args:
            joints: (..., 6) joint angles (rad, URDF convention).

        Returns:
            ``(R (..., 3, 3), p (..., 3))``: orientation (base ← stylus) and position (m).
        """
        links, R, p = self.link_poses(joints)
        return R[..., -1, :, :], p[..., links.index(self.gimbal_link), :]

    def stylus_rotation(self, joints: ArrayLike) -> NDArray[np.float64]:
        """(..., 3, 3) stylus orientation in the device base frame (see :meth:`stylus_pose`)."""
        return self.stylus_pose(joints)[0]


def master_twist(
    R_prev: ArrayLike,
    R_curr: ArrayLike,
    p_prev_m: ArrayLike,
    p_curr_m: ArrayLike,
    clutch: ArrayLike,
    dt: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The clutched, incremental, 1:1 USF map of a stylus increment into the WMRA base frame.

    ω_master is eq. 10 between the two stylus orientations over dt, and the position increment
    over dt; both are turned into the WMRA base by :data:`MASTER_TO_WMRA`. Rows whose clutch is
    pressed give zero (the arm is decoupled while the user repositions the stylus).

    Args:
        R_prev: (..., 3, 3) previous stylus orientation (master base).
        R_curr: (..., 3, 3) current stylus orientation.
        p_prev_m: (..., 3) previous stylus position (m).
        p_curr_m: (..., 3) current stylus position (m).
        clutch: (...) True where the clutch is pressed.
        dt: frame period (s).

    Returns:
        ``(v_m_s (..., 3), omega_rad_s (..., 3))`` in the WMRA base frame.
    """
    if not dt > 0.0:
        raise ReplayError(f"master_twist dt: expected a positive frame period, got {dt}")
    # The engine's row-wise form (replay.frame_math), so a stream mapped here has the bits of
    # the engine's own mapping whatever the batch: a `@ MASTER_TO_WMRA.T` product may round
    # differently with the batch size.
    omega, v = master_twist_si(
        np.asarray(R_prev, dtype=np.float64),
        np.asarray(R_curr, dtype=np.float64),
        np.asarray(p_prev_m, dtype=np.float64),
        np.asarray(p_curr_m, dtype=np.float64),
        ~np.asarray(clutch, dtype=bool),
        dt,
        MASTER_TO_WMRA,
    )
    return v, omega
