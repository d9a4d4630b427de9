"""A small URDF reader for serial chains of revolute joints (the Phantom Omni / Geomagic Touch).

Only what the master's kinematics need is read: each joint's name, type, parent and child links,
origin (xyz in m, rpy in rad), axis and limits. The numbers come from the file at run time, so
the device description stays the single source of truth (nothing copied by hand).

URDF conventions used: a joint's frame is ``T(xyz) · Rz(yaw) Ry(pitch) Rx(roll)`` in its parent
link's frame (rpy are fixed-axis roll, pitch, yaw), and a revolute joint then turns its child by
q about ``axis`` expressed in that joint frame.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from preshape.replay.errors import ReplayError

__all__ = [
    "WMRA_JOINTS",
    "WMRA_LINKS",
    "UrdfJoint",
    "read_chain",
    "rpy_to_matrix",
    "wmra_urdf",
]


@dataclass(frozen=True)
class UrdfJoint:
    """One joint of a URDF chain.

    Attributes:
        name: joint name.
        type: URDF joint type (``revolute``, ``continuous``, ``fixed``, ...).
        parent: parent link name.
        child: child link name.
        xyz: (3,) origin translation in the parent link frame (m).
        rpy: (3,) origin roll, pitch, yaw (rad).
        axis: (3,) unit rotation axis in the joint frame.
        lower: lower limit (rad), −inf when the file gives none.
        upper: upper limit (rad), +inf when the file gives none.
    """

    name: str
    type: str
    parent: str
    child: str
    xyz: NDArray[np.float64]
    rpy: NDArray[np.float64]
    axis: NDArray[np.float64]
    lower: float
    upper: float

    @property
    def origin_rotation(self) -> NDArray[np.float64]:
        """(3, 3) rotation of the joint frame in the parent link frame."""
        return rpy_to_matrix(self.rpy)


def rpy_to_matrix(rpy: NDArray[np.float64]) -> NDArray[np.float64]:
    """URDF roll-pitch-yaw (fixed axes x, y, z) to a rotation matrix Rz(y) Ry(p) Rx(r)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr = np.cos(r), np.sin(r)
    cp, sp = np.cos(p), np.sin(p)
    cy, sy = np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _floats(text: str | None, n: int, default: tuple[float, ...], where: str) -> NDArray:
    if text is None:
        return np.array(default, dtype=np.float64)
    try:
        values = [float(v) for v in text.split()]
    except ValueError as exc:
        raise ReplayError(f"{where}: expected {n} numbers, got {text!r}") from exc
    if len(values) != n:
        raise ReplayError(f"{where}: expected {n} numbers, got {text!r}")
    return np.array(values, dtype=np.float64)


def _parse_joint(elem: ET.Element, path: Path) -> UrdfJoint:
    name = elem.get("name")
    jtype = elem.get("type")
    if not name or not jtype:
        raise ReplayError(f"{path}: a <joint> lacks its name or type attribute")
    where = f"{path}: joint {name!r}"
    parent = elem.find("parent")
    child = elem.find("child")
    if parent is None or child is None or not parent.get("link") or not child.get("link"):
        raise ReplayError(f"{where}: expected <parent link=...> and <child link=...>")
    origin = elem.find("origin")
    xyz = _floats(None if origin is None else origin.get("xyz"), 3, (0, 0, 0), f"{where} xyz")
    rpy = _floats(None if origin is None else origin.get("rpy"), 3, (0, 0, 0), f"{where} rpy")
    axis_elem = elem.find("axis")
    axis = _floats(None if axis_elem is None else axis_elem.get("xyz"), 3, (1, 0, 0), where)
    norm = float(np.linalg.norm(axis))
    if jtype in ("revolute", "continuous") and norm == 0.0:
        raise ReplayError(f"{where}: the axis is zero")
    if norm > 0.0:
        axis = axis / norm
    lower, upper = -np.inf, np.inf
    limit = elem.find("limit")
    if limit is not None and jtype == "revolute":
        try:
            lower = float(limit.get("lower", "-inf"))
            upper = float(limit.get("upper", "inf"))
        except ValueError as exc:
            raise ReplayError(f"{where}: limit lower/upper are not numbers") from exc
    return UrdfJoint(
        name=name,
        type=jtype,
        parent=str(parent.get("link")),
        child=str(child.get("link")),
        xyz=xyz,
        rpy=rpy,
        axis=axis,
        lower=lower,
        upper=upper,
    )


def read_chain(path: str | Path) -> list[UrdfJoint]:
    """The joints of a URDF file that form one serial chain, from the root link outward.

    Args:
        path: the ``.urdf`` file (plain XML; xacro macros are not expanded).

    Returns:
        The joints in chain order.

    Raises:
        ReplayError: the file is missing or not XML, or its joints do not form one chain.
    """
    path = Path(path)
    try:
        # ElementTree resolves no external entities, and the expat of Python >= 3.11 (2.4+)
        # caps internal entity expansion (billion laughs), so a hostile file fails as ParseError.
        root = ET.parse(path).getroot()  # noqa: S314
    except FileNotFoundError as exc:
        raise ReplayError(f"{path}: URDF file not found") from exc
    except ET.ParseError as exc:
        raise ReplayError(f"{path}: not a valid URDF (XML) file: {exc}") from exc
    if root.tag != "robot":
        raise ReplayError(f"{path}: expected a <robot> root element, got <{root.tag}>")
    joints = [_parse_joint(j, path) for j in root.findall("joint")]
    if not joints:
        raise ReplayError(f"{path}: no <joint> elements")
    by_parent: dict[str, UrdfJoint] = {}
    for j in joints:
        if j.parent in by_parent:
            raise ReplayError(f"{path}: link {j.parent!r} has several child joints; not a chain")
        by_parent[j.parent] = j
    children = {j.child for j in joints}
    roots = [j.parent for j in joints if j.parent not in children]
    if len(roots) != 1:
        raise ReplayError(f"{path}: expected one root link, found {sorted(set(roots))}")
    chain: list[UrdfJoint] = []
    link = roots[0]
    while link in by_parent:
        chain.append(by_parent[link])
        link = by_parent[link].child
    if len(chain) != len(joints):
        raise ReplayError(f"{path}: the joints do not form a single chain from {roots[0]!r}")
    return chain


# ---- the WMRA as a URDF (for viewers: Foxglove's 3D panel, RViz) ------------------------------

#: the WMRA's link names, base to tool, as in every log's ``/tf`` (the synthetic logs' and the
#: replays'): frame k is the frame of link k of :meth:`replay.wmra.WMRA.link_frames`.
WMRA_LINKS: tuple[str, ...] = ("wmra_base", *(f"wmra_link{i}" for i in range(1, 7)), "wmra_tool")
#: the joint names of ``/wmra/joint_states``
WMRA_JOINTS: tuple[str, ...] = tuple(f"wmra_joint{i}" for i in range(1, 8))


def _rpy_of(R: NDArray[np.float64]) -> tuple[float, float, float]:
    """Fixed-axis roll, pitch, yaw of a rotation (inverse of :func:`rpy_to_matrix`)."""
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(R[2, 0]) < 1.0 - 1e-12:
        roll = float(np.arctan2(R[2, 1], R[2, 2]))
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    else:  # gimbal lock: yaw carries the whole rotation about z
        roll, yaw = 0.0, float(np.arctan2(-R[0, 1], R[1, 1]))
    return roll, pitch, yaw


def _z_to(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """A rotation taking e_z to the direction of ``v`` (for a cylinder along ``v``)."""
    z = v / np.linalg.norm(v)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _fmt(values: tuple[float, ...] | NDArray[np.float64]) -> str:
    return " ".join(f"{0.0 if abs(float(v)) < 1e-12 else float(v):.9g}" for v in values)


def wmra_urdf(table: str = "2014", radius_m: float = 0.035) -> str:
    """The WMRA arm as URDF text, generated from the modified DH table of :mod:`replay.wmra`.

    ``T_k = Rx(α_{k−1}) Tx(a_{k−1}) Rz(q_k) Tz(d_k)`` (DESIGN §3.3, every a = 0): the child link
    of joint k is frame k of :meth:`WMRA.link_frames`, so the joint's origin in frame k−1 is
    the rotation Rx(α_{k−1}) and the translation Rx(α_{k−1})·(0, 0, d_k) (Rz(q) and Tz(d)
    commute), and it turns about its z axis within the table's limits. Each link is drawn as
    a cylinder from its origin to the next joint's; the lengths are in m (ROS units).

    Raises:
        ReplayError: unknown DH table.
    """
    from preshape.replay.wmra import ALPHA_DEG, D_MM, Q_MAX_DEG, Q_MIN_DEG

    if table not in D_MM:
        raise ReplayError(f"WMRA table {table!r}: expected one of {sorted(D_MM)}")
    d_m = np.array(D_MM[table], dtype=np.float64) / 1000.0
    alpha = np.radians(np.array(ALPHA_DEG, dtype=np.float64))
    lo, hi = np.radians(Q_MIN_DEG[table]), np.radians(Q_MAX_DEG[table])
    origins = []
    for k in range(7):
        R = rpy_to_matrix(np.array([alpha[k], 0.0, 0.0]))
        origins.append((R @ np.array([0.0, 0.0, d_m[k]]), (float(alpha[k]), 0.0, 0.0)))
    out = [
        '<?xml version="1.0"?>',
        f"<!-- generated by preshape.replay.urdf.wmra_urdf from the {table} DH table of "
        "replay/wmra.py (DESIGN §3.3); do not edit -->",
        f'<robot name="wmra_{table}">',
    ]
    for k, link in enumerate(WMRA_LINKS):
        out.append(f'  <link name="{link}">')
        # the segment to the next joint's origin (link k holds joint k+1's offset)
        if k < 7:
            seg = origins[k][0]
            length = float(np.linalg.norm(seg))
            if length > 1e-9:
                mid = seg / 2.0
                rpy = _rpy_of(_z_to(seg))
                out += [
                    "    <visual>",
                    f'      <origin xyz="{_fmt(mid)}" rpy="{_fmt(rpy)}"/>',
                    f'      <geometry><cylinder radius="{radius_m:g}" length="{length:.9g}"/>'
                    "</geometry>",
                    '      <material name="wmra_grey"><color rgba="0.62 0.65 0.7 1"/></material>',
                    "    </visual>",
                ]
        else:  # the tool: a small box for the gripper
            out += [
                "    <visual>",
                '      <origin xyz="0 0 0.03" rpy="0 0 0"/>',
                '      <geometry><box size="0.08 0.03 0.06"/></geometry>',
                '      <material name="wmra_tool"><color rgba="0.84 0.37 0 1"/></material>',
                "    </visual>",
            ]
        out.append("  </link>")
    for k in range(7):
        xyz, rpy = origins[k]
        out += [
            f'  <joint name="{WMRA_JOINTS[k]}" type="revolute">',
            f'    <parent link="{WMRA_LINKS[k]}"/>',
            f'    <child link="{WMRA_LINKS[k + 1]}"/>',
            f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>',
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="{lo[k]:.9g}" upper="{hi[k]:.9g}" effort="100" velocity="0.9"/>',
            "  </joint>",
        ]
    out.append("</robot>")
    return "\n".join(out) + "\n"
