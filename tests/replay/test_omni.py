"""The Phantom Omni master (DESIGN §3.4): the URDF chain read from the device file, checked against
the file's text, scipy rotations and the real Geomagic recording; and the USF axis map."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from preshape.replay.errors import ReplayError
from preshape.replay.frame_math import master_twist_mm as frame_master_twist
from preshape.replay.omni import (
    MASTER_TO_WMRA,
    OMNI_JOINTS,
    Omni,
    master_twist,
    openhaptics_to_urdf,
)
from preshape.replay.urdf import read_chain

JOINT_RE = re.compile(r"<joint\s+name=\"(\w+)\".*?</joint>", re.S)


def joints_from_text(text: str) -> dict[str, dict[str, list[float]]]:
    """Joint origins, axes and limits pulled from the URDF text with regular expressions."""

    def nums(block: str, tag: str, attr: str) -> list[float]:
        m = re.search(rf"<{tag}\b[^>]*\b{attr}=\"([^\"]*)\"", block)
        return [float(v) for v in m.group(1).split()] if m else [0.0, 0.0, 0.0]

    out = {}
    for m in JOINT_RE.finditer(text):
        block = m.group(0)
        out[m.group(1)] = {
            "xyz": nums(block, "origin", "xyz"),
            "rpy": nums(block, "origin", "rpy"),
            "axis": nums(block, "axis", "xyz"),
            "limit": nums(block, "limit", "lower") + nums(block, "limit", "upper"),
        }
    return out


@pytest.fixture
def omni(shared_data: Path) -> Omni:
    return Omni(shared_data / "geomagic.urdf")


def test_urdf_chain_matches_the_file(shared_data: Path) -> None:
    path = shared_data / "geomagic.urdf"
    chain = read_chain(path)
    ref = joints_from_text(path.read_text())
    assert [j.name for j in chain] == list(OMNI_JOINTS)
    assert set(ref) == set(OMNI_JOINTS)
    for j in chain:
        np.testing.assert_array_equal(j.xyz, ref[j.name]["xyz"])
        np.testing.assert_array_equal(j.rpy, ref[j.name]["rpy"])
        np.testing.assert_array_equal(j.axis, ref[j.name]["axis"])
        assert [j.lower, j.upper] == ref[j.name]["limit"]
    # DESIGN §3.4 / data README: waist z, shoulder x, elbow x, yaw y, pitch x, roll y.
    axes = {"waist": 2, "shoulder": 0, "elbow": 0, "yaw": 1, "pitch": 0, "roll": 1}
    for j in chain:
        assert np.argmax(np.abs(j.axis)) == axes[j.name]
    assert chain[0].parent == "base"
    assert chain[-1].child == "stylus"


def test_zero_joints_give_the_urdf_rest_orientation(omni: Omni, shared_data: Path) -> None:
    ref = joints_from_text((shared_data / "geomagic.urdf").read_text())
    R_ref = Rotation.identity()
    p_ref = np.zeros(3)
    for name in OMNI_JOINTS:
        p_ref = p_ref + R_ref.apply(ref[name]["xyz"])
        R_ref = R_ref * Rotation.from_euler("xyz", ref[name]["rpy"])  # URDF rpy: fixed x, y, z
    R, _ = omni.stylus_pose(np.zeros(6))
    np.testing.assert_allclose(R, R_ref.as_matrix(), atol=1e-12)
    links, _, p_links = omni.link_poses(np.zeros(6))
    np.testing.assert_allclose(p_links[links.index("stylus")], p_ref, atol=1e-12)


def test_each_joint_turns_about_its_urdf_axis(omni: Omni) -> None:
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.0, 1.0, 6)
    links, R0, _ = omni.link_poses(q)
    for k, joint in enumerate(omni.chain):
        dq = np.zeros(6)
        dq[k] = 0.3
        _, R1, _ = omni.link_poses(q + dq)
        child = links.index(joint.child)
        # The child turns by 0.3 rad about the joint axis, seen in the child's own frame.
        rel = R0[child].T @ R1[child]
        np.testing.assert_allclose(
            Rotation.from_matrix(rel).as_rotvec(), 0.3 * joint.axis, atol=1e-12
        )


def test_stylus_rotation_is_orthonormal(omni: Omni) -> None:
    rng = np.random.default_rng(1)
    q = rng.uniform(-np.pi, np.pi, size=(4, 25, 6))
    R = omni.stylus_rotation(q)
    assert R.shape == (4, 25, 3, 3)
    np.testing.assert_allclose(
        R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_gimbal_angles_do_not_move_the_stylus_position(omni: Omni) -> None:
    rng = np.random.default_rng(2)
    q = rng.uniform(-1.0, 1.0, size=(50, 6))
    q2 = q.copy()
    q2[:, 3:] = rng.uniform(-np.pi, np.pi, size=(50, 3))
    np.testing.assert_allclose(omni.stylus_pose(q)[1], omni.stylus_pose(q2)[1], atol=1e-12)
    assert not np.allclose(omni.stylus_pose(q)[0], omni.stylus_pose(q2)[0])


@pytest.mark.realdata
def test_stylus_positions_match_the_recorded_end_effector(omni: Omni, shared_data: Path) -> None:
    """The bag's joints through the URDF chain reproduce the driver's own position stream.

    The driver reports the OpenHaptics position (mm, device frame) of the same instants; up to
    a rigid change of frame it must equal our gimbal centre. The residual is the URDF's
    approximation of the device geometry (mm).
    """
    from rosbags.rosbag1 import Reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    joints, ee = [], []
    with Reader(shared_data / "geomagic1_2016-11-29-21-49-47.bag") as reader:
        conns = [c for c in reader.connections if c.topic.startswith("/Geomagic/")]
        for conn, _, raw in reader.messages(connections=conns):
            msg = store.deserialize_ros1(raw, conn.msgtype)
            if conn.topic == "/Geomagic/joint_states":
                assert list(msg.name) == list(OMNI_JOINTS)
                joints.append(np.array(msg.position))
            elif conn.topic == "/Geomagic/end_effector_pose":
                ee.append(np.array(msg.position))
    J, E = np.array(joints), np.array(ee)
    assert J.shape == (2743, 6)
    assert E.shape == (2743, 3)
    _, p = omni.stylus_pose(J)
    P = 1000.0 * p
    A, B = P - P.mean(0), E - E.mean(0)
    U, _, Vt = np.linalg.svd(A.T @ B)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R_fit = (U @ D @ Vt).T
    rms = np.sqrt(((B - A @ R_fit.T) ** 2).sum(axis=1).mean())
    assert np.linalg.det(R_fit) > 0
    assert np.ptp(E, axis=0).max() > 100.0  # the user really moved the stylus (mm)
    assert rms < 5.0


def test_master_to_wmra_is_the_usf_axis_map() -> None:
    M = MASTER_TO_WMRA
    np.testing.assert_allclose(M @ M.T, np.eye(3), atol=0)
    assert np.linalg.det(M) == pytest.approx(1.0)
    omni_vec = np.array([0.1, 0.2, 0.3])  # Omni (x, y, z)
    np.testing.assert_array_equal(M @ omni_vec, [-0.3, -0.1, 0.2])  # WMRA = (−z, −x, +y)
    with pytest.raises(ValueError, match="read-only"):
        MASTER_TO_WMRA[0, 0] = 1.0


def test_master_twist_maps_increments_and_respects_the_clutch() -> None:
    dt = 1.0 / 450.0
    axis = np.array([0.0, 0.6, 0.8])
    R0 = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    # A small rotation about a base-frame axis of the master.
    R1 = Rotation.from_rotvec(1e-4 * axis).as_matrix() @ R0
    p0 = np.array([0.01, 0.02, 0.03])
    p1 = p0 + np.array([1e-4, -2e-4, 3e-4])
    R_prev, R_curr = np.stack([R0, R0]), np.stack([R1, R1])
    v, w = master_twist(
        R_prev, R_curr, np.stack([p0, p0]), np.stack([p1, p1]), np.array([False, True]), dt
    )
    np.testing.assert_allclose(w[0], MASTER_TO_WMRA @ (1e-4 * axis) / dt, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(v[0], MASTER_TO_WMRA @ (p1 - p0) / dt, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(v[1], 0.0)
    np.testing.assert_array_equal(w[1], 0.0)


def test_master_twist_rows_do_not_depend_on_the_batch() -> None:
    """Each row of a batched map has the bits of the same row mapped alone (DESIGN §6), and of
    the engine's mm/s form divided back."""
    rng = np.random.default_rng(7)
    n = 37
    R0 = Rotation.from_rotvec(rng.normal(size=(n, 3))).as_matrix()
    R1 = Rotation.from_rotvec(rng.normal(scale=1e-3, size=(n, 3))).as_matrix() @ R0
    p0 = rng.normal(scale=0.05, size=(n, 3))
    p1 = p0 + rng.normal(scale=1e-4, size=(n, 3))
    clutch = rng.random(n) < 0.3
    dt = 1.0 / 450.0
    v, w = master_twist(R0, R1, p0, p1, clutch, dt)
    for k in range(n):
        vk, wk = master_twist(R0[k], R1[k], p0[k], p1[k], clutch[k], dt)
        np.testing.assert_array_equal(vk, v[k])
        np.testing.assert_array_equal(wk, w[k])
    w_mm, v_mm = frame_master_twist(R0, R1, p0, p1, ~clutch, dt, MASTER_TO_WMRA)
    np.testing.assert_array_equal(w_mm, w)
    np.testing.assert_array_equal(v_mm, v * 1000.0)
    assert clutch.any()
    assert not v[clutch].any()
    assert v[~clutch].all()


def test_openhaptics_angles_map_to_urdf_joints() -> None:
    out = openhaptics_to_urdf(np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]))
    np.testing.assert_allclose(
        out, [-0.1, 0.2, 0.3, np.pi - 0.4, -0.5 - 0.75 * np.pi, 0.6 + np.pi], rtol=1e-15
    )


def test_missing_or_wrong_urdf_is_a_replay_error(tmp_path: Path) -> None:
    with pytest.raises(ReplayError, match="not found"):
        Omni(tmp_path / "nope.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text(
        "<robot><joint name='a' type='revolute'><parent link='x'/>"
        "<child link='y'/><axis xyz='0 0 1'/></joint></robot>"
    )
    with pytest.raises(ReplayError, match="expected the Omni joints"):
        Omni(bad)
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot><joint")
    with pytest.raises(ReplayError, match="not a valid URDF"):
        Omni(broken)


def test_entity_expansion_bomb_is_refused_as_a_replay_error(tmp_path: Path) -> None:
    """A 'billion laughs' URDF (10⁹ expansions) fails fast: expat ≥ 2.4 (Python 3.11 ships
    2.5) caps the amplification, and read_chain wraps the parse error."""
    entities = '<!ENTITY lol0 "lol">' + "".join(
        f'<!ENTITY lol{i} "{f"&lol{i - 1};" * 10}">' for i in range(1, 10)
    )
    bomb = tmp_path / "bomb.urdf"
    bomb.write_text(
        f'<?xml version="1.0"?><!DOCTYPE robot [{entities}]>'
        '<robot name="&lol9;"><joint name="a"/></robot>'
    )
    with pytest.raises(ReplayError, match="not a valid URDF"):
        read_chain(bomb)
