"""The back-end's estimates (DESIGN.md §3): poses, landmarks and the trajectory, read from the
final solve, iSAM2 or the values held outside it."""

from __future__ import annotations

from collections.abc import Iterable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from .registry import BackendError


class _EstimatesMixin:
    """Read the current estimate of poses and landmarks. It works on the state
    :class:`~.backend.Backend` sets up; it is not used on its own."""

    # ------------------------------------------------------------------ estimates
    def pose(self, frame: int) -> np.ndarray:
        """Current estimate of ``T_world_body`` at ``frame`` (4x4); the initial value until
        the pose has been submitted."""
        frame = int(frame)
        pending = self._pose_pending.get(frame)
        if pending is not None:
            return pending.matrix()
        if not self._has_pose(frame):
            raise BackendError(f"frame {frame}: no pose")
        if self._final is not None:
            return self._final.atPose3(X(frame)).matrix()
        return self._isam.calculateEstimatePose3(X(frame)).matrix()

    def landmark(self, j: int) -> np.ndarray:
        """Current estimate of landmark ``j`` (3,) in the world."""
        return self.landmarks([j])[0]

    def landmarks(self, ids: Iterable[int]) -> np.ndarray:
        """Estimates of several landmarks, shape (M, 3) in the order of ``ids``."""
        ids = [int(j) for j in ids]
        out = np.empty((len(ids), 3))
        hold, isam, known = self._landmark_hold, self._isam, self._landmarks_known
        final = self._final
        for row, j in enumerate(ids):
            if final is not None and j in known and final.exists(L(j)):
                out[row] = final.atPoint3(L(j))
                continue
            held = hold.get(j)
            if held is not None:
                out[row] = held
            elif j in known:
                out[row] = isam.calculateEstimatePoint3(L(j))
            else:
                raise BackendError(f"landmark {j} does not exist")
        return out

    def landmark_ids(self) -> list[int]:
        """Landmarks the back-end knows (added and not removed), sorted."""
        return sorted(self._landmarks_known)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """``(frames (N,), T_world_body (N, 4, 4))`` of every pose; vectorised over
        ``gtsam.utilities.extractPose3`` (rows ``[R row-major (9), t (3)]`` in key order,
        which is frame order) of the cached iSAM2 estimate."""
        frames = np.asarray(self._frames, dtype=np.int64)
        T = np.zeros((len(frames), 4, 4))
        T[:, 3, 3] = 1.0
        n_isam = len(frames) - len(self._pose_pending)
        if n_isam:
            rows = gtsam.utilities.extractPose3(self._current_estimate())
            if rows.shape[0] != n_isam:
                raise BackendError(
                    f"iSAM2 holds {rows.shape[0]} poses, the back-end expects {n_isam}"
                )
            T[:n_isam, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
            T[:n_isam, :3, 3] = rows[:, 9:]
        for i in range(n_isam, len(frames)):
            T[i] = self._pose_pending[int(frames[i])].matrix()
        return frames, T

    def odometry_covariance(self, frame: int) -> np.ndarray:
        """The covariance (6, 6) of the odometry factor that ends at ``frame`` (inspection)."""
        key = X(int(frame))
        for h in self._refs.get(key, ()):
            entry = self._entries[h]
            if entry.kind == "odometry" and entry.keys[1] == key:
                return np.asarray(entry.factor.noiseModel().covariance())
        raise BackendError(f"frame {frame}: no odometry factor ends there")
