"""SE(3) helpers shared by readers, simulator, estimator and metrics (DESIGN.md §1).

Quaternions are ``[qx, qy, qz, qw]`` (the scenario format's order, DESIGN.md §6).
"""

from __future__ import annotations

import math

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


# -- many poses at once: quaternions by Shepperd's method, poses as [px, py, pz, qx, qy, qz, qw]


def quat_from_R_rows(R: list[list[float]]) -> tuple[float, float, float, float]:
    """``[qx, qy, qz, qw]`` (``qw >= 0``) of one rotation given as nested lists (Shepperd's
    method in pure Python: cheaper than numpy's per-call cost for a handful of rotations)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    trace = r00 + r11 + r22
    if trace >= r00 and trace >= r11 and trace >= r22:
        s = 2.0 * math.sqrt(max(1.0 + trace, 1e-300))
        x, y, z, w = (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 1e-300))
        x, y, z, w = 0.25 * s, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s
    elif r11 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 1e-300))
        x, y, z, w = (r01 + r10) / s, 0.25 * s, (r12 + r21) / s, (r02 - r20) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 1e-300))
        x, y, z, w = (r02 + r20) / s, (r12 + r21) / s, 0.25 * s, (r10 - r01) / s
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0:
        norm = -norm
    return x / norm, y / norm, z / norm, w / norm


QUAT_SMALL_BATCH = 48
"""Below this many rotations :func:`quats_from_Rs` runs :func:`quat_from_R_rows` per row (the
pure-Python form is faster there than numpy's)."""


def quats_from_Rs(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(n, 4)`` ``[qx, qy, qz, qw]`` with ``qw >= 0`` of rotations
    ``(n, 3, 3)`` (Shepperd's method, branch chosen per row)."""
    R = R.reshape(-1, 3, 3)
    if len(R) < QUAT_SMALL_BATCH:
        return np.array([quat_from_R_rows(m) for m in R.tolist()], dtype=float).reshape(-1, 4)
    m00, m01, m02 = R[:, 0, 0], R[:, 0, 1], R[:, 0, 2]
    m10, m11, m12 = R[:, 1, 0], R[:, 1, 1], R[:, 1, 2]
    m20, m21, m22 = R[:, 2, 0], R[:, 2, 1], R[:, 2, 2]
    t = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        axis=1,
    )
    k = np.argmax(t, axis=1)
    s = 2.0 * np.sqrt(np.maximum(t[np.arange(len(k)), k], 1e-300))
    a, b, c = m21 - m12, m02 - m20, m10 - m01
    d, e, f = m01 + m10, m02 + m20, m12 + m21
    cand = np.stack(
        [
            np.stack([a, b, c, 0.25 * s * s], axis=1),  # w largest: (x, y, z, w) * s
            np.stack([0.25 * s * s, d, e, a], axis=1),
            np.stack([d, 0.25 * s * s, f, b], axis=1),
            np.stack([e, f, 0.25 * s * s, c], axis=1),
        ]
    )
    q = cand[k, np.arange(len(k))] / s[:, None]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


def pose7_from_Ts(T: np.ndarray) -> np.ndarray:
    """``(n, 7)`` rows ``[px, py, pz, qx, qy, qz, qw]`` of poses ``(n, 4, 4)``."""
    T = T.reshape(-1, 4, 4)
    out = np.empty((len(T), 7))
    out[:, :3] = T[:, :3, 3]
    out[:, 3:] = quats_from_Rs(T[:, :3, :3])
    return out


def Ts_from_pose7(p: np.ndarray) -> np.ndarray:
    """Poses ``(n, 4, 4)`` from rows ``[px, py, pz, qx, qy, qz, qw]`` (quaternions normalised;
    an all-zero quaternion reads as the identity rotation)."""
    p = np.asarray(p, dtype=float).reshape(-1, 7)
    n = np.linalg.norm(p[:, 3:], axis=1, keepdims=True)
    n[n == 0] = 1.0
    q = p[:, 3:] / n
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    T = np.zeros((len(p), 4, 4))
    T[:, 0, 0] = 1 - 2 * (y * y + z * z)
    T[:, 0, 1] = 2 * (x * y - z * w)
    T[:, 0, 2] = 2 * (x * z + y * w)
    T[:, 1, 0] = 2 * (x * y + z * w)
    T[:, 1, 1] = 1 - 2 * (x * x + z * z)
    T[:, 1, 2] = 2 * (y * z - x * w)
    T[:, 2, 0] = 2 * (x * z - y * w)
    T[:, 2, 1] = 2 * (y * z + x * w)
    T[:, 2, 2] = 1 - 2 * (x * x + y * y)
    T[:, :3, 3] = p[:, :3]
    T[:, 3, 3] = 1.0
    return T
