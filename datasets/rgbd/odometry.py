"""Frame-to-frame RGB-D odometry with open3d (``open3d.pipelines.odometry``).

:meth:`RgbdOdometry.step` aligns the previous frame (source) to the current one (target) with
``compute_rgbd_odometry`` (photometric + geometric "hybrid" term by default, a coarse-to-fine
pyramid, initialised with the previous step: a constant-velocity guess). open3d returns

- ``T = T_curr_prev`` in the optical frame (it maps source points into the target frame), and
- an information matrix ``I = sum_i J_i^T J_i`` over the point correspondences, with
  ``J_i = [-[p_i]x, I_3]`` for a left perturbation ``Exp(delta) T`` in the target (current)
  frame, ``delta = (rx, ry, rz, tx, ty, tz)``: GTSAM's tangent order. open3d starts the sum
  from the identity, so ``I[5, 5] - 1`` is the number of correspondences.

Conversion to the project's odometry (DESIGN.md §1, GTSAM's ``BetweenFactorPose3``):

- ``T_prev_curr(optical) = T^-1``. Since ``(Exp(delta) T)^-1 = T^-1 Exp(-delta)``, the same
  ``delta`` is a right perturbation of ``T_prev_curr`` in the current frame, which is the
  perturbation GTSAM's ``BetweenFactorPose3`` uses, with the same covariance.
- Covariance: ``Q_cam = point_sigma^2 I^-1 + diag(floor_rotation^2 (x3), floor_translation^2
  (x3))``. ``I`` counts correspondences with unit weight, so ``point_sigma`` (metres) is the
  residual scale of one correspondence; the floors stand in for the model errors (texture,
  occlusion boundaries, noise) that the correspondence count does not see, so that the
  covariance is not absurdly small when tens of thousands of pixels match.
- Body frame, with the camera extrinsic ``T_bc = T_body_cam``:
  ``T_prev_curr(body) = T_bc T_prev_curr(optical) T_bc^-1`` and, because
  ``T_bc Exp(eps) T_bc^-1 = Exp(Ad(T_bc) eps)``, ``Q_body = Ad(T_bc) Q_cam Ad(T_bc)^T`` with
  GTSAM's adjoint ``Ad(T) = [[R, 0], [[t]x R, R]]``.

A step **fails** when open3d reports no success, when fewer than ``min_correspondences`` of the
pixels matched, or when the result is implausible: it deviates from the constant-velocity
prediction by more than ``max_deviation_translation`` / ``max_deviation_rotation_deg``. A failed
step is replaced by the constant-velocity prediction (the previous accepted step, the identity
at the start) with the broad covariance ``fallback_rotation``, ``fallback_translation``
(per axis); failures are counted and flagged per frame.

open3d is imported inside :class:`RgbdOdometry` only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bpda_slam.core.geometry import T_inv

from .errors import RgbdError
from .render import Camera


@dataclass(frozen=True)
class OdometryModel:
    """Parameters of :class:`RgbdOdometry` (module docstring). ``method`` is ``"hybrid"`` or
    ``"color"``; ``iterations`` per pyramid level, coarsest first."""

    method: str = "color"
    iterations: tuple[int, ...] = (10, 6, 4)
    depth_diff_max: float = 0.07
    depth_min: float = 0.3
    depth_max: float = 6.0
    point_sigma: float = 0.03
    floor_rotation: float = 7e-4
    floor_translation: float = 2e-3
    fallback_rotation: float = 0.03
    fallback_translation: float = 0.05
    min_correspondences: float = 0.05
    max_deviation_translation: float = 0.1
    max_deviation_rotation_deg: float = 6.0


@dataclass(frozen=True)
class OdometryStep:
    """``T_prev_curr`` (4, 4) and ``covariance`` (6, 6) in the body frame, GTSAM tangent
    order; ``ok`` is False for a fallback step; ``correspondences`` as open3d counted them."""

    T_prev_curr: np.ndarray
    covariance: np.ndarray
    ok: bool
    correspondences: int


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def adjoint(T: np.ndarray) -> np.ndarray:
    """GTSAM's ``Pose3.AdjointMap`` (6, 6) for tangent order (rx, ry, rz, tx, ty, tz)."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew(t) @ R
    return A


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix."""
    return float(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))))


class RgbdOdometry:
    """Consecutive-frame odometry: feed frames in order to :meth:`step`."""

    def __init__(self, camera: Camera, model: OdometryModel) -> None:
        import open3d as o3d

        self._o3d = o3d
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        self.camera = camera
        self.model = model
        self._intrinsic = o3d.camera.PinholeCameraIntrinsic(
            camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy
        )
        odo = o3d.pipelines.odometry
        if model.method == "hybrid":
            self._jacobian = odo.RGBDOdometryJacobianFromHybridTerm()
        elif model.method == "color":
            self._jacobian = odo.RGBDOdometryJacobianFromColorTerm()
        else:
            raise RgbdError(f"odometry method {model.method!r}: expected 'color' or 'hybrid'")
        self._option = odo.OdometryOption(
            o3d.utility.IntVector(list(model.iterations)),
            model.depth_diff_max,
            model.depth_min,
            model.depth_max,
        )
        self._T_bc = camera.T_body_cam
        self._T_cb = T_inv(camera.T_body_cam)
        self._Ad = adjoint(camera.T_body_cam)
        self._previous = None
        self._velocity = np.eye(4)  # last accepted T_curr_prev (optical)
        self.failures = 0

    def _rgbd(self, depth: np.ndarray, colour: np.ndarray) -> object:
        o3d = self._o3d
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(colour)),
            o3d.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32)),
            depth_scale=1.0,
            depth_trunc=self.model.depth_max,
            convert_rgb_to_intensity=True,
        )

    def step(self, depth: np.ndarray, colour: np.ndarray) -> OdometryStep | None:
        """Odometry from the previous frame to this one (``None`` for the first frame).
        ``depth`` (H, W) float32 metres (0: none), ``colour`` (H, W, 3) uint8."""
        current = self._rgbd(depth, colour)
        previous, self._previous = self._previous, current
        if previous is None:
            return None
        m = self.model
        ok, T_cp, info = self._o3d.pipelines.odometry.compute_rgbd_odometry(
            previous, current, self._intrinsic, self._velocity, self._jacobian, self._option
        )
        T_cp = np.asarray(T_cp)
        info = np.asarray(info)
        n_corr = round(float(info[5, 5])) - 1 if np.all(np.isfinite(info)) else 0
        good = bool(ok) and n_corr >= m.min_correspondences * depth.size
        if good:
            dev = T_inv(self._velocity) @ T_cp
            good = (
                float(np.linalg.norm(dev[:3, 3])) <= m.max_deviation_translation
                and math.degrees(rotation_angle(dev[:3, :3])) <= m.max_deviation_rotation_deg
            )
        floor = np.diag([m.floor_rotation**2] * 3 + [m.floor_translation**2] * 3)
        if good:
            try:
                Q_cam = m.point_sigma**2 * np.linalg.inv(info) + floor
            except np.linalg.LinAlgError:
                good = False
        if good:
            self._velocity = T_cp
        else:
            self.failures += 1
            T_cp = self._velocity
            Q_cam = np.diag([m.fallback_rotation**2] * 3 + [m.fallback_translation**2] * 3)
        T_pc_cam = T_inv(T_cp)
        T_pc_body = self._T_bc @ T_pc_cam @ self._T_cb
        Q_body = self._Ad @ Q_cam @ self._Ad.T
        T_pc_body[:3, :3] = _orthonormal(T_pc_body[:3, :3])
        return OdometryStep(T_pc_body, 0.5 * (Q_body + Q_body.T), good, n_corr)


def _orthonormal(R: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``R`` (removes round-off before the core types check it)."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    return U @ D @ Vt
