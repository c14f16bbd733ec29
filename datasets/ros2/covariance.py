"""ROS pose covariances <-> GTSAM tangent covariances (the package docstring,
"Odometry covariance")."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import numpy as np

_PERMUTE: Final = np.block(
    [[np.zeros((3, 3)), np.eye(3)], [np.eye(3), np.zeros((3, 3))]]
)  # (x, y, z, rx, ry, rz) <-> (rx, ry, rz, x, y, z); its own inverse


def ros_pose_covariance_to_tangent(
    covariance_ros: Sequence[float] | np.ndarray, R_world_body: np.ndarray
) -> np.ndarray:
    """ROS pose covariance -> GTSAM tangent covariance (package docstring).

    ``covariance_ros``: 36 values, row-major 6x6 in (x, y, z, rotX, rotY, rotZ), a perturbation
    along the parent frame's axes of the pose whose rotation is ``R_world_body`` (3x3). Returns
    the 6x6 covariance in (rx, ry, rz, tx, ty, tz) of ``xi`` with ``T_true = T Exp(xi)``.
    """
    C = _PERMUTE @ np.asarray(covariance_ros, dtype=float).reshape(6, 6) @ _PERMUTE
    J = _blockdiag(R_world_body.T)
    return J @ C @ J.T


def tangent_to_ros_pose_covariance(
    covariance_tangent: np.ndarray, R_world_body: np.ndarray
) -> np.ndarray:
    """The inverse of :func:`ros_pose_covariance_to_tangent`: 36 values, row-major."""
    J = _blockdiag(R_world_body)
    C = _PERMUTE @ (J @ np.asarray(covariance_tangent, dtype=float) @ J.T) @ _PERMUTE
    return C.reshape(36)


def _blockdiag(R: np.ndarray) -> np.ndarray:
    J = np.zeros((6, 6))
    J[:3, :3] = R
    J[3:, 3:] = R
    return J


def _adjoint(T: np.ndarray) -> np.ndarray:
    """GTSAM's ``Pose3.AdjointMap`` in (rx, ry, rz, tx, ty, tz): ``[[R, 0], [t^ R, R]]``."""
    R, t = T[:3, :3], T[:3, 3]
    t_hat = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = t_hat @ R
    return A
