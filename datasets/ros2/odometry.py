"""The odometry topic as a trajectory of absolute poses and covariances, and the pose at a
stamp (interpolated, never extrapolated)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from bpda_slam.core.types import is_spd

from .common import DIFFERENCE_RTOL, MIN_VARIANCE
from .decode import _T, _finite, _norm_frame, _quat_problem, _Topic, _xyz, _xyzw


@dataclass
class _Trajectory:
    stamps: np.ndarray  # (N,) int64 ns, increasing
    T: np.ndarray  # (N, 4, 4) T_world_body
    cov_ros: np.ndarray  # (N, 6, 6) ROS-form absolute covariance
    parent: str
    child: str
    unsorted: int
    duplicates: int


def _read_odometry(topic: _Topic) -> _Trajectory:
    n = len(topic.raws)
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    covs: list[np.ndarray] = []
    parent = child = None
    for k in range(n):
        m = topic.decode(k)
        try:
            stamp = topic.stamp(k, m.header)
            fp, fc = _norm_frame(m.header.frame_id), _norm_frame(m.child_frame_id)
            p = _xyz(m.pose.pose.position)
            q = _xyzw(m.pose.pose.orientation)
            cov = [float(v) for v in m.pose.covariance]
        except AttributeError as exc:
            raise topic.error(f"not a nav_msgs/msg/Odometry message ({exc})", k) from exc
        if parent is None:
            parent, child = fp, fc
        elif fp != parent:
            raise topic.error(
                f"frame {fp!r} differs from {parent!r} of message 0", k, stamp, "header.frame_id"
            )
        elif fc != child:
            raise topic.error(
                f"frame {fc!r} differs from {child!r} of message 0", k, stamp, "child_frame_id"
            )
        if not _finite(p):
            raise topic.error("not finite", k, stamp, "pose.pose.position")
        if not _finite(q):
            raise topic.error("not finite", k, stamp, "pose.pose.orientation")
        if (problem := _quat_problem(q)) is not None:
            raise topic.error(problem, k, stamp, "pose.pose.orientation")
        if len(cov) != 36 or not _finite(cov):
            raise topic.error("not 36 finite values", k, stamp, "pose.covariance")
        stamps.append(stamp)
        poses.append(_T(p, q))
        covs.append(np.asarray(cov).reshape(6, 6))
    if not stamps:
        raise topic.error("no messages")
    unsorted = sum(1 for a, b in itertools.pairwise(stamps) if b < a)
    order = sorted(range(n), key=stamps.__getitem__)  # stable: equal stamps keep file order
    keep = [i for j, i in enumerate(order) if j == 0 or stamps[i] != stamps[order[j - 1]]]
    return _Trajectory(
        stamps=np.array([stamps[i] for i in keep], dtype=np.int64),
        T=np.stack([poses[i] for i in keep]),
        cov_ros=np.stack([covs[i] for i in keep]),
        parent=parent or "",
        child=child or "",
        unsorted=unsorted,
        duplicates=n - len(keep),
    )


def _pose_at(
    traj: _Trajectory, t: int, tol_ns: int, interpolate: bool
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(T_world_body, ROS-form covariance)`` at stamp ``t``, or None when no odometry message
    is within ``tol_ns`` (package docstring: interpolation, no extrapolation)."""
    ts = traj.stamps
    i = int(np.searchsorted(ts, t))  # ts[i-1] < t <= ts[i]
    if i < len(ts) and ts[i] == t:
        return traj.T[i], traj.cov_ros[i]
    before = i - 1 if i > 0 else None
    after = i if i < len(ts) else None
    gaps = [(abs(t - int(ts[j])), j) for j in (before, after) if j is not None]
    gap, nearest = min(gaps)
    if gap > tol_ns:
        return None
    if not interpolate or before is None or after is None:
        return traj.T[nearest], traj.cov_ros[nearest]
    a = (t - int(ts[before])) / (int(ts[after]) - int(ts[before]))
    Ta, Tb = traj.T[before], traj.T[after]
    rv = Rotation.from_matrix(Ta[:3, :3].T @ Tb[:3, :3]).as_rotvec()
    T = np.eye(4)
    T[:3, :3] = Ta[:3, :3] @ Rotation.from_rotvec(a * rv).as_matrix()
    T[:3, 3] = (1.0 - a) * Ta[:3, 3] + a * Tb[:3, 3]
    return T, (1.0 - a) * traj.cov_ros[before] + a * traj.cov_ros[after]


def _usable(C: np.ndarray, scale: float) -> bool:
    if not is_spd(C):
        return False
    floor = max(MIN_VARIANCE, DIFFERENCE_RTOL * scale)
    return float(np.linalg.eigvalsh(C)[0]) > floor
