"""Scenes: grasp configurations from TOML, C = −z of the desired frame, reachability."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from preshape.datasets import DatasetError, load_scene
from preshape.datasets.scene import SCENES_DIR, rpy_to_matrix
from preshape.datasets.startposes import ik_path, ik_resolved_rate
from preshape.replay.wmra import WMRA

SCENES = sorted(p.stem for p in SCENES_DIR.glob("*.toml"))


def test_the_embedded_scenes_are_the_tripod_and_two_household_objects() -> None:
    assert {"tripod", "mug", "cereal_box"} <= set(SCENES)
    assert load_scene("tripod").configurations.names == ("knob", "plate")
    for name in ("mug", "cereal_box"):
        assert 3 <= load_scene(name).configurations.n <= 6


@pytest.mark.parametrize("rpy", [(0.3, -0.2, 1.1), (-2.0, 1.2, 3.0), (0.0, 0.0, -0.7)])
def test_rpy_is_the_ros_fixed_axis_convention(rpy: tuple[float, float, float]) -> None:
    expected = Rotation.from_euler("xyz", rpy).as_matrix()  # extrinsic x, y, z = ROS rpy
    np.testing.assert_allclose(rpy_to_matrix(np.array(rpy)), expected, atol=1e-12)


def test_desired_frames_compose_object_and_grasp_placement() -> None:
    scene = load_scene("tripod")
    obj = scene.objects[0]
    R_obj = Rotation.from_euler("xyz", [0.0, 0.0, -60.0], degrees=True).as_matrix()
    R_knob = R_obj @ Rotation.from_euler("xyz", [-68.2, 22.8, -101.2], degrees=True).as_matrix()
    p_knob = np.array([0.665, -0.539, 0.485]) + R_obj @ np.array([-0.091, -0.029, 0.015])
    np.testing.assert_allclose(obj.rotation, R_obj, atol=1e-12)
    C = scene.configurations
    np.testing.assert_allclose(C.desired_rotations[0], R_knob, atol=1e-12)
    np.testing.assert_allclose(C.desired_positions_m[0], p_knob, atol=1e-12)
    # the paper's alignment vector: the negative gripper z-axis at the desired frame (§IV-A)
    np.testing.assert_allclose(C.alignment_vectors[0], -R_knob[:, 2], atol=1e-12)
    assert scene.grasp("plate").name == "plate"
    assert scene.object_of("knob").name == "tripod"


@pytest.mark.parametrize("name", SCENES)
def test_approach_directions_are_far_enough_apart_to_be_told_apart(name: str) -> None:
    C = load_scene(name).configurations.alignment_vectors
    floor = 60.0 if name == "tripod" else 44.0
    for a, b in itertools.combinations(range(len(C)), 2):
        ang = np.degrees(np.arccos(np.clip(C[a] @ C[b], -1.0, 1.0)))
        assert ang >= floor, (name, a, b, ang)


@pytest.mark.parametrize("name", SCENES)
def test_desired_frames_are_reachable_from_the_ready_pose(name: str) -> None:
    wmra = WMRA("2014")
    C = load_scene(name).configurations
    q, ok = ik_resolved_rate(
        wmra, C.desired_rotations, C.desired_positions_m * 1000.0, wmra.ready_pose
    )
    assert ok.all(), name
    # independent check of the solution by forward kinematics
    T = wmra.fk(q)
    ang = np.array(
        [
            np.linalg.norm(
                Rotation.from_matrix(T[k, :3, :3] @ C.desired_rotations[k].T).as_rotvec()
            )
            for k in range(C.n)
        ]
    )
    assert ang.max() < 1e-3
    np.testing.assert_allclose(T[:, :3, 3], C.desired_positions_m * 1000.0, atol=0.1)
    margin = np.minimum(q - wmra.q_min, wmra.q_max - q).min(axis=1)
    assert np.degrees(margin).min() > 5.0
    assert wmra.manipulability(q).min() > 0.5 * wmra.manipulability(wmra.ready_pose)
    # on the way there the controller never damps (below w0 its damping stalls rotations)
    _, ok, w_min, _ = ik_path(
        wmra, C.desired_rotations, C.desired_positions_m * 1000.0, wmra.ready_pose
    )
    assert ok.all()
    assert (w_min > wmra.w0).all(), (name, w_min / wmra.w0)


_GOOD = """
name = "two"
[[objects]]
name = "box"
position_m = [0.6, -0.5, 0.4]
rpy_deg = [0.0, 0.0, 0.0]
[[objects.grasps]]
name = "a"
position_m = [0.0, 0.0, 0.0]
rpy_deg = [-90.0, 0.0, -120.0]
[[objects.grasps]]
name = "b"
position_m = [0.0, 0.0, 0.0]
rpy_deg = [-90.0, 0.0, -60.0]
"""


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "scene.toml"
    p.write_text(text, encoding="utf-8")
    return p


def test_a_minimal_scene_file_loads(tmp_path: Path) -> None:
    scene = load_scene(_write(tmp_path, _GOOD))
    assert scene.name == "two"
    assert scene.configurations.names == ("a", "b")


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (
            lambda s: s.replace("rpy_deg = [-90.0, 0.0, -60.0]", "rpy_deg = [-90.0, 0.0]"),
            "objects[0].grasps[1].rpy_deg",
        ),
        (lambda s: s.replace('name = "b"', 'name = "a"'), "objects[0].grasps[1].name"),
        (lambda s: s.replace('name = "b"', 'name = "b c"'), "objects[0].grasps[1].name"),
        (lambda s: s.replace("position_m = [0.6, -0.5, 0.4]\n", ""), "objects[0].position_m"),
        (lambda s: s.replace('name = "two"', "name = 3"), ".name"),
        (
            lambda s: s.replace("position_m = [0.6, -0.5, 0.4]", 'position_m = [0.6, "x", 0.4]'),
            "objects[0].position_m",
        ),
        (lambda s: s + "colour = 'red'\n", "unknown field"),
        (lambda s: s.split('[[objects.grasps]]\nname = "b"')[0], "at least 2"),
        (lambda s: s + "[[[", "not a readable TOML"),
        (
            lambda s: s.replace("position_m = [0.6, -0.5, 0.4]", "position_m = [0.6, nan, 0.4]"),
            "objects[0].position_m: expected 3 finite numbers",
        ),
        (
            lambda s: s.replace('name = "two"\n', ""),
            ".name: missing (expected a string)",
        ),
    ],
)
def test_bad_scene_files_name_the_file_and_field(tmp_path: Path, edit, field: str) -> None:
    path = _write(tmp_path, edit(_GOOD))
    with pytest.raises(DatasetError) as info:
        load_scene(path)
    assert str(path) in str(info.value)
    assert field in str(info.value)


def test_unknown_scene_name_lists_the_known_ones() -> None:
    with pytest.raises(DatasetError, match="tripod"):
        load_scene("no_such_scene")
