"""Grasp configurations: the HMM's states (paper §II, Fig. 1).

Each configuration has a name, an alignment vector C (unit, robot base frame) and the desired
gripper frame used as the target of ω_d (paper §III). As in the paper (§IV-A), C is the negative
gripper z-axis at the desired frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from preshape.model.arrays import as_float_array
from preshape.model.errors import ModelError
from preshape.model.rotations import matrix_to_quat, quat_to_matrix

__all__ = ["GraspConfigurations"]


@dataclass(frozen=True, eq=False)
class GraspConfigurations:
    """N grasp configurations.

    Attributes:
        names: configuration names, one per HMM state, in state order.
        alignment_vectors: (N, 3) unit vectors C_j in the robot base frame.
        desired_rotations: (N, 3, 3) desired gripper orientations R_j (base frame).
        desired_positions_m: (N, 3) desired gripper positions (m, base frame); informational,
            translation is not assisted.
        desired_quaternions: (N, 4) the same orientations as unit quaternions (x, y, z, w), as
            logs carry them. Computed from the matrices when not given. When given, the matrices
            must be exactly ``quat_to_matrix`` of them: a system that uses such frames and logs
            these quaternions replays bit for bit from its own log (see
            :meth:`from_quaternions`).
    """

    names: tuple[str, ...]
    alignment_vectors: NDArray[np.float64]
    desired_rotations: NDArray[np.float64]
    desired_positions_m: NDArray[np.float64]
    desired_quaternions: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        n = len(self.names)
        C = as_float_array(self.alignment_vectors, "alignment_vectors")
        R = as_float_array(self.desired_rotations, "desired_rotations")
        p = as_float_array(self.desired_positions_m, "desired_positions_m")
        if n < 2:
            raise ModelError(f"names: need at least 2 grasp configurations, got {n}")
        if len(set(self.names)) != n:
            raise ModelError(f"names: configuration names must be unique, got {self.names}")
        if C.shape != (n, 3):
            raise ModelError(f"alignment_vectors: expected shape ({n}, 3), got {C.shape}")
        if R.shape != (n, 3, 3):
            raise ModelError(f"desired_rotations: expected shape ({n}, 3, 3), got {R.shape}")
        if p.shape != (n, 3):
            raise ModelError(f"desired_positions_m: expected shape ({n}, 3), got {p.shape}")
        if not (np.isfinite(C).all() and np.isfinite(R).all() and np.isfinite(p).all()):
            raise ModelError("alignment_vectors/desired frames: values must be finite")
        if not np.allclose(np.linalg.norm(C, axis=1), 1.0, atol=1e-6):
            raise ModelError("alignment_vectors: every C must be a unit vector")
        eye = np.broadcast_to(np.eye(3), R.shape)
        if not np.allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=1e-6) or not np.allclose(
            np.linalg.det(R), 1.0, atol=1e-6
        ):
            raise ModelError("desired_rotations: every R must be a proper rotation matrix")
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "alignment_vectors", C)
        object.__setattr__(self, "desired_rotations", R)
        object.__setattr__(self, "desired_positions_m", p)
        if self.desired_quaternions is None:
            q = matrix_to_quat(R)
        else:
            q = np.asarray(self.desired_quaternions, dtype=np.float64)
            if q.shape != (n, 4):
                raise ModelError(f"desired_quaternions: expected shape ({n}, 4), got {q.shape}")
            if not np.allclose(quat_to_matrix(q), R, rtol=0.0, atol=1e-12):
                raise ModelError(
                    "desired_quaternions: must describe desired_rotations (quat_to_matrix)"
                )
        object.__setattr__(self, "desired_quaternions", q)

    @property
    def n(self) -> int:
        """Number of configurations (HMM states)."""
        return len(self.names)

    def index(self, name: str) -> int:
        """State index of a configuration name.

        Raises:
            ModelError: unknown name (the message lists the known ones).
        """
        try:
            return self.names.index(name)
        except ValueError:
            raise ModelError(f"unknown configuration {name!r}; known: {list(self.names)}") from None

    @classmethod
    def from_desired_frames(
        cls,
        names: tuple[str, ...] | list[str],
        desired_rotations: NDArray[np.float64],
        desired_positions_m: NDArray[np.float64],
    ) -> GraspConfigurations:
        """Build configurations with C = −z of each desired frame (paper §IV-A)."""
        R = as_float_array(desired_rotations, "desired_rotations")
        if R.ndim != 3 or R.shape[1:] != (3, 3):
            raise ModelError(f"desired_rotations: expected shape (N, 3, 3), got {R.shape}")
        p = as_float_array(desired_positions_m, "desired_positions_m")
        return cls(tuple(names), -R[:, :, 2].copy(), R, p)

    @classmethod
    def from_quaternions(
        cls,
        names: tuple[str, ...] | list[str],
        alignment_vectors: NDArray[np.float64],
        desired_quaternions: NDArray[np.float64],
        desired_positions_m: NDArray[np.float64],
    ) -> GraspConfigurations:
        """Configurations whose desired frames are defined by the quaternions a log stores.

        The rotation matrices are ``quat_to_matrix`` of exactly those quaternions, which is also
        what a reader of the log computes, so online run and fidelity replay share the frames.
        """
        q = np.asarray(desired_quaternions, dtype=np.float64)
        return cls(
            tuple(names),
            np.asarray(alignment_vectors, np.float64),
            quat_to_matrix(q),
            np.asarray(desired_positions_m, np.float64),
            q,
        )

    def to_dict(self) -> dict[str, object]:
        """JSON-ready form."""
        return {
            "names": list(self.names),
            "alignment_vectors": self.alignment_vectors.tolist(),
            "desired_rotations": self.desired_rotations.tolist(),
            "desired_positions_m": self.desired_positions_m.tolist(),
            "desired_quaternions": np.asarray(self.desired_quaternions).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> GraspConfigurations:
        """Inverse of :meth:`to_dict`; missing or malformed fields raise :class:`ModelError`."""
        try:
            names = d["names"]
            if not isinstance(names, list | tuple) or not all(isinstance(n, str) for n in names):
                raise TypeError(f"names must be a list of strings, got {names!r}")
            return cls(
                tuple(names),
                np.asarray(d["alignment_vectors"], dtype=np.float64),
                np.asarray(d["desired_rotations"], dtype=np.float64),
                np.asarray(d["desired_positions_m"], dtype=np.float64),
                None
                if d.get("desired_quaternions") is None
                else np.asarray(d["desired_quaternions"], dtype=np.float64),
            )
        except KeyError as exc:
            raise ModelError(f"configurations: missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise ModelError(f"configurations: malformed value ({exc})") from None
