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

__all__ = ["UrdfJoint", "read_chain", "rpy_to_matrix"]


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
