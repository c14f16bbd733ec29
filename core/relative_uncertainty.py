"""Relative pose uncertainty since a landmark was last seen, for gating at revisits.

The front-end's joint gate (DESIGN.md §2.1) compares a detection with a landmark through
``S = Sigma_j + Rw``: right while the robot sees landmarks it has just mapped (pose and
landmarks drifted together), too narrow at a revisit, where the odometry has drifted since the
landmark was last seen. iSAM2's marginal of the pose (``frontend.pose_uncertainty``) is the
wrong term for that: it is the pose's uncertainty relative to the *world origin*, which recent
landmarks share (docs/loop-closure.md). What belongs in the gate is the uncertainty of the pose
*relative to the pose at which the landmark was last observed*: the odometry composed between
the two frames.

:class:`OdometryCovarianceTrack` keeps, per frame ``t``, the running sum
``C(t) = sum_{i<=t} Ad(T_i) Q_i Ad(T_i)^T`` of every odometry step's covariance ``Q_i`` (a
right perturbation of the step, GTSAM tangent order rx..tz) moved to a left perturbation in the
world through the predicted pose ``T_i``. The relative covariance between frames ``f`` and
``t`` is ``C(t) - C(f)`` (first order, along the odometry chain; loop closures in between are
ignored, so it errs on the wide side). Expressed in the current body frame it is
``Ad(T_t^-1) (C(t) - C(f)) Ad(T_t^-1)^T``, and a landmark at ``p = T_t^-1 mu`` in the body frame
gets ``J P_rel J^T`` with ``J = R_wb [-[p]x, I]`` added to its covariance in the gate
(:func:`gate_inflation`). Landmarks seen in the current frame get nothing; a landmark last seen
long ago gets the whole drift of the odometry since.

This is honest only when the odometry covariance is (see :mod:`.odometry_calibration` for data
whose covariance is a placeholder).
"""

from __future__ import annotations

import numpy as np

from .geometry import adjoint


class OdometryCovarianceTrack:
    """Running sum of the odometry covariance in the world (module docstring), per frame."""

    def __init__(self) -> None:
        self._frames: list[int] = []
        self._C: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._frames)

    def push(self, frame: int, T_world_body: np.ndarray, Q: np.ndarray | None) -> None:
        """Add frame ``frame`` (increasing) reached by a step of covariance ``Q`` (6, 6) that
        ends at ``T_world_body``; ``Q=None`` for the first frame (nothing accumulated)."""
        prev = self._C[-1] if self._C else np.zeros((6, 6))
        if Q is None:
            C = prev.copy()
        else:
            Ad = adjoint(T_world_body)
            C = prev + Ad @ np.asarray(Q, dtype=float) @ Ad.T
        self._frames.append(int(frame))
        self._C.append(C)

    def cumulative(self, frames: np.ndarray) -> np.ndarray:
        """``C`` (N, 6, 6) at the given frames (the last pushed frame at or before each)."""
        if not self._frames:
            return np.zeros((len(frames), 6, 6))
        idx = np.searchsorted(np.asarray(self._frames), np.asarray(frames), side="right") - 1
        return np.asarray(self._C)[np.clip(idx, 0, len(self._C) - 1)]

    def relative_body(self, since: np.ndarray, T_world_body: np.ndarray) -> np.ndarray:
        """Covariance (N, 6, 6) of the current pose relative to the poses of the frames
        ``since`` (N,), in the current body frame (right perturbation)."""
        if not self._C:
            return np.zeros((len(since), 6, 6))
        dC = self._C[-1][None] - self.cumulative(since)
        A = adjoint(np.linalg.inv(T_world_body))
        P = A @ dC @ A.T
        return 0.5 * (P + P.transpose(0, 2, 1))


def gate_inflation(means: np.ndarray, T_world_body: np.ndarray, P_rel: np.ndarray) -> np.ndarray:
    """``J P_rel J^T`` (N, 3, 3) for landmarks ``means`` (N, 3) in the world: ``J`` the
    Jacobian of the world position of a body-frame point ``p = T^-1 mu`` with respect to the
    pose (right perturbation), ``R_wb [-[p]x, I]``."""
    R, t = T_world_body[:3, :3], T_world_body[:3, 3]
    p = (np.asarray(means) - t) @ R  # R^T (mu - t)
    J = np.zeros((len(p), 3, 6))
    J[:, 0, 1], J[:, 0, 2] = p[:, 2], -p[:, 1]
    J[:, 1, 0], J[:, 1, 2] = -p[:, 2], p[:, 0]
    J[:, 2, 0], J[:, 2, 1] = p[:, 1], -p[:, 0]
    J[:, :, 3:] = np.eye(3)
    J = R @ J
    S = J @ P_rel @ J.transpose(0, 2, 1)
    return 0.5 * (S + S.transpose(0, 2, 1))
