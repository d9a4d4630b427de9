"""Scenes: objects placed relative to the WMRA base, each with its grasp configurations.

A scene file (TOML, ``datasets/scenes/<name>.toml``) says where each object stands in the robot
base frame and, for each grasp, the desired gripper frame in the object frame. The alignment
vector of a grasp is the negative gripper z-axis at its desired frame, as the paper determined
C_1 and C_2 (§IV-A); the scene's configurations, in file order, are the HMM's states.

File layout::

    name = "tripod"
    description = "..."
    [[objects]]
    name = "tripod"
    position_m = [x, y, z]        # object origin in the WMRA base frame
    rpy_deg = [roll, pitch, yaw]  # fixed-axis (ROS): R = Rz(yaw) Ry(pitch) Rx(roll)
    [[objects.grasps]]
    name = "knob"
    position_m = [x, y, z]        # desired gripper position in the object frame
    rpy_deg = [roll, pitch, yaw]  # desired gripper orientation in the object frame

Configuration names must be unique across the scene and use ``[A-Za-z0-9_]`` only (they become
parts of task names such as ``plate_to_knob``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from preshape.datasets.errors import DatasetError
from preshape.datasets.tomlfields import Fields, builtin_named, read_toml, resolve_named
from preshape.model import GraspConfigurations, ModelError
from preshape.replay.urdf import rpy_to_matrix

__all__ = ["SCENES_DIR", "Grasp", "Scene", "SceneObject", "load_scene", "rpy_to_matrix"]

SCENES_DIR = Path(__file__).resolve().parent / "scenes"
_NAME = re.compile(r"^[A-Za-z0-9_]+$")


@dataclass(frozen=True, eq=False)
class Grasp:
    """One grasp configuration of an object.

    Attributes:
        name: configuration name (an HMM state).
        description: free text.
        rotation: (3, 3) desired gripper orientation in the robot base frame.
        position_m: (3,) desired gripper position in the robot base frame (m).
    """

    name: str
    description: str
    rotation: NDArray[np.float64]
    position_m: NDArray[np.float64]

    @property
    def alignment_vector(self) -> NDArray[np.float64]:
        """C = −z of the desired gripper frame (paper §IV-A)."""
        return -self.rotation[:, 2]


@dataclass(frozen=True, eq=False)
class SceneObject:
    """An object placed in the robot base frame.

    Attributes:
        name: object name.
        description: free text.
        rotation: (3, 3) object orientation in the robot base frame.
        position_m: (3,) object origin in the robot base frame (m).
        grasps: its grasp configurations, in file order.
    """

    name: str
    description: str
    rotation: NDArray[np.float64]
    position_m: NDArray[np.float64]
    grasps: tuple[Grasp, ...]


@dataclass(frozen=True, eq=False)
class Scene:
    """A scene: objects and the grasp configurations the HMM decides between.

    Attributes:
        name: scene name.
        description: free text.
        objects: the objects, in file order.
        configurations: every grasp of every object, in file order (the HMM's states).
        path: the file it was read from.
    """

    name: str
    description: str
    objects: tuple[SceneObject, ...]
    configurations: GraspConfigurations
    path: Path

    def grasp(self, name: str) -> Grasp:
        """The grasp named ``name``.

        Raises:
            DatasetError: unknown name (the message lists the known ones).
        """
        for obj in self.objects:
            for g in obj.grasps:
                if g.name == name:
                    return g
        raise DatasetError(
            f"{self.path}: unknown configuration {name!r}; known: {list(self.configurations.names)}"
        )

    def object_of(self, name: str) -> SceneObject:
        """The object that carries configuration ``name``."""
        for obj in self.objects:
            if any(g.name == name for g in obj.grasps):
                return obj
        raise DatasetError(
            f"{self.path}: unknown configuration {name!r}; known: {list(self.configurations.names)}"
        )


def load_scene(name_or_path: str | Path, *, bundled: bool = False) -> Scene:
    """Read and validate a scene file.

    Args:
        name_or_path: a scene name in ``datasets/scenes`` (e.g. ``"tripod"``) or a file path
            (a regular file of at most 1 MiB: a FIFO or a device is refused unread).
        bundled: the name came from data (a study file's bare ``scene``): look it up among
            the bundled scenes only, never as a path.

    Returns:
        The scene, with its configurations in file order.

    Raises:
        DatasetError: the file is missing, not TOML, or a field is missing or malformed; the
            message names the file and the field.
    """
    if bundled:
        path = builtin_named(str(name_or_path), SCENES_DIR, "scene")
    else:
        path = resolve_named(name_or_path, SCENES_DIR, "scene")
    where = str(path)
    top = Fields(read_toml(path, "scene"), where, {"name", "description", "objects"})
    name = top.str("name")
    description = top.str("description", "")
    objects: list[SceneObject] = []
    seen: set[str] = set()
    object_keys = {"name", "description", "position_m", "rpy_deg", "grasps"}
    for obj in top.tables("objects", object_keys, "[[objects]]"):
        oname = obj.str("name")
        R_obj = rpy_to_matrix(np.deg2rad(obj.vec3("rpy_deg")))
        p_obj = obj.vec3("position_m")
        grasps: list[Grasp] = []
        grasp_keys = {"name", "description", "position_m", "rpy_deg"}
        for g in obj.tables("grasps", grasp_keys, "[[objects.grasps]]"):
            gname = g.str("name")
            if not _NAME.match(gname):
                raise DatasetError(f"{g.where}.name: {gname!r} must match [A-Za-z0-9_]+")
            if gname in seen:
                raise DatasetError(f"{g.where}.name: configuration {gname!r} appears twice")
            seen.add(gname)
            R_local = rpy_to_matrix(np.deg2rad(g.vec3("rpy_deg")))
            p_local = g.vec3("position_m")
            grasps.append(
                Grasp(gname, g.str("description", ""), R_obj @ R_local, p_obj + R_obj @ p_local)
            )
        objects.append(SceneObject(oname, obj.str("description", ""), R_obj, p_obj, tuple(grasps)))
    all_grasps = [g for o in objects for g in o.grasps]
    if len(all_grasps) < 2:
        raise DatasetError(f"{where}.objects: need at least 2 grasp configurations in the scene")
    try:
        configurations = GraspConfigurations.from_desired_frames(
            [g.name for g in all_grasps],
            np.stack([g.rotation for g in all_grasps]),
            np.stack([g.position_m for g in all_grasps]),
        )
    except ModelError as exc:
        raise DatasetError(f"{where}: invalid grasp configurations ({exc})") from None
    return Scene(name, description, tuple(objects), configurations, path)
