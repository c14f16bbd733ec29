"""SE(3) helpers shared by readers, simulator, estimator and metrics (DESIGN.md §1).

Quaternions are ``[qx, qy, qz, qw]`` (the scenario format's order, DESIGN.md §6).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a 3x3 rotation and a translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


def T_from_quat(translation: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """4x4 transform from translation (3,) and a unit quaternion ``[qx, qy, qz, qw]``."""
    q = np.asarray(quat_xyzw, dtype=float)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise ValueError(f"rotation: quaternion norm {n:.6g} is not 1")
    return make_T(Rotation.from_quat(q / n).as_matrix(), np.asarray(translation, dtype=float))


def quat_from_T(T: np.ndarray) -> np.ndarray:
    """``[qx, qy, qz, qw]`` of a transform's rotation (qw >= 0)."""
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return q if q[3] >= 0 else -q


def T_inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint (6, 6) or (N, 6, 6) of poses ``T`` (4, 4) or (N, 4, 4) in GTSAM's tangent
    order (rotation, translation): ``[[R, 0], [[t]x R, R]]``."""
    T = np.asarray(T, dtype=float)
    R, t = T[..., :3, :3], T[..., :3, 3]
    tx = np.zeros((*T.shape[:-2], 3, 3))
    tx[..., 0, 1], tx[..., 0, 2] = -t[..., 2], t[..., 1]
    tx[..., 1, 0], tx[..., 1, 2] = t[..., 2], -t[..., 0]
    tx[..., 2, 0], tx[..., 2, 1] = -t[..., 1], t[..., 0]
    Ad = np.zeros((*T.shape[:-2], 6, 6))
    Ad[..., :3, :3] = R
    Ad[..., 3:, 3:] = R
    Ad[..., 3:, :3] = tx @ R
    return Ad


def T_planar(x: float, y: float, theta: float) -> np.ndarray:
    """A planar pose embedded in SE(3) (z = 0, roll = pitch = 0; DESIGN.md §1)."""
    c, s = np.cos(theta), np.sin(theta)
    return make_T(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([x, y, 0.0]))


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Exponential map for GTSAM tangent order ``(rx, ry, rz, tx, ty, tz)`` (Pose3.Expmap)."""
    import gtsam

    return gtsam.Pose3.Expmap(np.asarray(xi, dtype=float)).matrix()


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply ``T`` to points ``(N, 3)`` (or one point (3,))."""
    p = np.asarray(p, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]
