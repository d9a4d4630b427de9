"""Grasp configurations: validation, and frames that survive the log round trip exactly."""

from __future__ import annotations

import numpy as np
import pytest

from preshape.model import GraspConfigurations, ModelError, exp_map, matrix_to_quat, quat_to_matrix


def _frames(seed: int, n: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return exp_map(rng.uniform(-2.5, 2.5, size=(n, 3))), rng.uniform(-0.5, 0.5, size=(n, 3))


def test_alignment_vectors_are_the_negative_z_axes_of_the_desired_frames() -> None:
    R, p = _frames(1)
    conf = GraspConfigurations.from_desired_frames(["a", "b", "c"], R, p)
    np.testing.assert_array_equal(conf.alignment_vectors, -R[:, :, 2])
    assert conf.index("b") == 1


def test_frames_from_quaternions_come_back_from_a_log_bit_for_bit() -> None:
    R, p = _frames(2)
    scene = GraspConfigurations.from_desired_frames(["a", "b", "c"], R, p)
    conf = GraspConfigurations.from_quaternions(
        scene.names, scene.alignment_vectors, scene.desired_quaternions, p
    )
    # what a log reader computes from the quaternions the writer stores
    np.testing.assert_array_equal(quat_to_matrix(conf.desired_quaternions), conf.desired_rotations)
    # while matrices alone need not survive the round trip exactly
    assert np.max(np.abs(conf.desired_rotations - R)) < 1e-15


def test_quaternions_that_disagree_with_the_matrices_are_refused() -> None:
    R, p = _frames(3)
    q = matrix_to_quat(R)
    q[0] = matrix_to_quat(exp_map(np.array([0.3, 0.0, 0.0])))
    with pytest.raises(ModelError, match="desired_quaternions"):
        GraspConfigurations(("a", "b", "c"), -R[:, :, 2], R, p, q)


def test_dict_round_trip_keeps_the_quaternions() -> None:
    R, p = _frames(4)
    conf = GraspConfigurations.from_desired_frames(["a", "b", "c"], R, p)
    back = GraspConfigurations.from_dict(conf.to_dict())
    np.testing.assert_array_equal(back.desired_quaternions, conf.desired_quaternions)
    np.testing.assert_array_equal(back.desired_rotations, conf.desired_rotations)


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [
        ("names", {"names": ("a", "a", "c")}),
        ("alignment_vectors", {"alignment_vectors": np.ones((3, 3))}),
        ("desired_rotations", {"desired_rotations": np.ones((3, 3, 3))}),
        ("desired_positions_m", {"desired_positions_m": np.ones((2, 3))}),
    ],
)
def test_invalid_configurations_name_the_field(field: str, kwargs: dict[str, object]) -> None:
    R, p = _frames(5)
    args: dict[str, object] = {
        "names": ("a", "b", "c"),
        "alignment_vectors": -R[:, :, 2],
        "desired_rotations": R,
        "desired_positions_m": p,
    }
    args.update(kwargs)
    with pytest.raises(ModelError, match=field):
        GraspConfigurations(**args)  # type: ignore[arg-type]
