"""The reference of ``victoria-park``: the batch Levenberg-Marquardt solution of the whole file
with the file's landmark ids as association, started from an incremental iSAM2 solution
(:func:`solve_reference`). gtsam is imported inside the functions that solve."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .parse import VictoriaParkLog

CAUCHY_K = 1.0
"""Cauchy kernel width (whitened units) of the robust reference's landmark factors."""


@dataclass(frozen=True)
class Reference:
    """A batch solution of the file with its reference association.

    ``poses`` (N, 3) planar ``(x, y, theta)`` per frame, ``landmark_ids`` (L,) sorted,
    ``landmarks`` (L, 2) world positions, ``iterations`` and ``error`` of the optimiser.
    """

    poses: np.ndarray
    landmark_ids: np.ndarray
    landmarks: np.ndarray
    iterations: int
    error: float

    def landmark_of(self, ids: np.ndarray) -> np.ndarray:
        """World positions (len(ids), 2) of the given landmark ids."""
        return self.landmarks[np.searchsorted(self.landmark_ids, ids)]


def observations_world(log: VictoriaParkLog, poses: np.ndarray) -> np.ndarray:
    """World positions (M, 2) of every observation seen from the planar ``poses`` (N, 3)."""
    p = poses[log.obs_frame]
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    x, y = log.obs_xy[:, 0], log.obs_xy[:, 1]
    return np.stack([p[:, 0] + c * x - s * y, p[:, 1] + s * x + c * y], axis=1)


def _landmark_factors(log: VictoriaParkLog, robust: bool) -> list[Any]:
    """One ``BearingRangeFactor2D`` per observation (see :func:`solve_reference`)."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    x, y = log.obs_xy[:, 0], log.obs_xy[:, 1]
    r2 = x * x + y * y
    r = np.sqrt(r2)
    bearing = np.arctan2(y, x)
    # d(bearing, range)/d(x, y)
    J = np.stack([np.stack([-y / r2, x / r2], -1), np.stack([x / r, y / r], -1)], axis=1)
    C_br = J @ log.obs_cov @ J.transpose(0, 2, 1)
    kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(CAUCHY_K) if robust else None
    out = []
    for m in range(log.obs_frame.shape[0]):
        noise = gtsam.noiseModel.Gaussian.Covariance(C_br[m])
        if kernel is not None:
            noise = gtsam.noiseModel.Robust.Create(kernel, noise)
        out.append(
            gtsam.BearingRangeFactor2D(
                X(int(log.obs_frame[m])),
                L(int(log.obs_landmark[m])),
                gtsam.Rot2(float(bearing[m])),
                float(r[m]),
                noise,
            )
        )
    return out


def _odometry_factors(log: VictoriaParkLog) -> list[Any]:
    """The prior on the first pose and one ``BetweenFactorPose2`` per odometry line."""
    import gtsam
    from gtsam.symbol_shorthand import X

    out = [gtsam.PriorFactorPose2(X(0), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6))]
    for k in range(log.odometry.shape[0]):
        dx, dy, dth = log.odometry[k]
        noise = gtsam.noiseModel.Gaussian.Covariance(log.odometry_cov[k])
        out.append(gtsam.BetweenFactorPose2(X(k), X(k + 1), gtsam.Pose2(dx, dy, dth), noise))
    return out


def _reference_from_values(
    log: VictoriaParkLog, values: Any, iterations: int, error: float
) -> Reference:
    from gtsam.symbol_shorthand import L, X

    ids = log.landmark_ids
    poses = np.array(
        [[p.x(), p.y(), p.theta()] for p in (values.atPose2(X(k)) for k in range(log.num_poses))]
    )
    lms = np.array([values.atPoint2(L(int(j))) for j in ids]).reshape(-1, 2)
    return Reference(
        poses=poses, landmark_ids=ids, landmarks=lms, iterations=iterations, error=error
    )


def incremental_solution(log: VictoriaParkLog, batch: int = 50) -> Reference:
    """iSAM2 over the file in order (``batch`` frames per update) with the reference
    association: the initial estimate of :func:`solve_reference`.

    Levenberg-Marquardt is a local method, and dead reckoning on this file drifts by hundreds
    of metres over the run: started there it converges to a wrong local minimum (a far higher
    cost, many observations metres from their tree). The incremental solution adds the
    observations frame by frame, so every revisit is linearised near the right trees, and
    Levenberg-Marquardt started from it converges in a few iterations.
    """
    import gtsam
    from gtsam.symbol_shorthand import L, X

    odo = _odometry_factors(log)
    lm = _landmark_factors(log, robust=False)
    order = np.argsort(log.obs_frame, kind="stable")
    starts = np.searchsorted(log.obs_frame[order], np.arange(log.num_poses + 1))
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    pose = gtsam.Pose2()
    seen: set[int] = set()
    for k in range(log.num_poses):
        graph.add(odo[k])  # the prior for k = 0, else the step from k - 1
        if k > 0:
            pose = pose.compose(gtsam.Pose2(*log.odometry[k - 1]))
        values.insert(X(k), pose)
        for m in order[starts[k] : starts[k + 1]]:
            graph.add(lm[m])
            j = int(log.obs_landmark[m])
            if j not in seen:
                seen.add(j)
                values.insert(L(j), pose.transformFrom(gtsam.Point2(*log.obs_xy[m])))
        if k % batch == batch - 1 or k == log.num_poses - 1:
            isam.update(graph, values)
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            pose = isam.calculateEstimatePose2(X(k))
    return _reference_from_values(log, isam.calculateEstimate(), 0, float("nan"))


def solve_reference(
    log: VictoriaParkLog, robust: bool = False, initial: Reference | None = None
) -> Reference:
    """Batch Levenberg-Marquardt (``gtsam.LevenbergMarquardtOptimizer``) over Pose2/Point2.

    Factors: a tight prior at the origin on the first pose, one ``BetweenFactorPose2`` per
    odometry line with the file's covariance, and one landmark factor per observation with
    the file's landmark id as association. The Cartesian measurement becomes a
    ``BearingRangeFactor2D`` with the first-order covariance ``J C J^T`` (J the Jacobian of
    (bearing, range) with respect to (x, y)): GTSAM has no built-in Cartesian Pose2-Point2
    factor in Python, and a ``CustomFactor`` costs time proportional to the whole estimate per
    call; to first order the two costs are equal. ``robust`` wraps the landmark factors in a
    Cauchy kernel (:data:`CAUCHY_K`). The initial estimate is ``initial``, by default
    :func:`incremental_solution`.
    """
    import gtsam

    graph = gtsam.NonlinearFactorGraph()
    for f in (*_odometry_factors(log), *_landmark_factors(log, robust)):
        graph.add(f)
    init = initial if initial is not None else incremental_solution(log)
    values = gtsam.Values()
    from gtsam.symbol_shorthand import L, X

    for k, (px, py, th) in enumerate(init.poses):
        values.insert(X(k), gtsam.Pose2(px, py, th))
    for j, p in zip(log.landmark_ids, init.landmark_of(log.landmark_ids), strict=True):
        values.insert(L(int(j)), gtsam.Point2(*p))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-7)
    params.setAbsoluteErrorTol(1e-7)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = optimizer.optimize()
    return _reference_from_values(
        log, result, int(optimizer.iterations()), float(graph.error(result))
    )
