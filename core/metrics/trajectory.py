"""Trajectory metrics (DESIGN.md §5): ATE unaligned and SE(3)-aligned, translational RPE."""

from __future__ import annotations

import numpy as np

from .checks import MetricsError, _points, _pose_pair


def align_se3(est_xyz: np.ndarray, gt_xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid alignment (rotation and translation, no scale) of ``est_xyz`` onto ``gt_xyz``.

    Returns ``(R, t)`` with ``R`` (3, 3) a proper rotation and ``t`` (3,) minimising
    ``sum_i ||R est_i + t - gt_i||^2`` (Umeyama 1991 / Horn, scale fixed to 1; the same solution
    as evo's ``PosePath3D.align(correct_scale=False)``). Used for the aligned ATE (DESIGN.md §5).

    ``est_xyz`` and ``gt_xyz`` are (N, 3) with N >= 1. Unlike evo this does not refuse
    degenerate inputs (one point, collinear points): ``R`` is then one of several minimisers,
    and the aligned error it gives is still the minimum.
    """
    x = _points(est_xyz, "est_xyz")
    y = _points(gt_xyz, "gt_xyz")
    if x.shape != y.shape:
        raise MetricsError(f"est_xyz and gt_xyz must have the same shape, got {x.shape}, {y.shape}")
    if x.shape[0] == 0:
        raise MetricsError("align_se3: no points to align")
    mean_x = x.mean(axis=0)
    mean_y = y.mean(axis=0)
    cov_yx = (y - mean_y).T @ (x - mean_x) / x.shape[0]
    U, _, Vt = np.linalg.svd(cov_yx)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0  # proper rotation, not a reflection (Kabsch)
    R = U @ S @ Vt
    t = mean_y - R @ mean_x
    return R, t


def ate_rmse(est_T: np.ndarray, gt_T: np.ndarray, align: bool) -> float:
    """Absolute trajectory error: RMSE of position errors (DESIGN.md §5).

    ``sqrt(mean_i ||p_i - q_i||^2)`` with ``p_i``, ``q_i`` the positions of the estimated and
    ground-truth ``T_world_body`` (N, 4, 4). With ``align=False`` the poses are compared as they
    are (the first pose is known, so both trajectories share the world frame); with
    ``align=True`` the estimate is first moved by :func:`align_se3`. Equals evo's APE RMSE with
    ``PoseRelation.translation_part`` (after ``align(correct_scale=False)`` when aligned).
    """
    P, Q = _pose_pair(est_T, gt_T)
    p = P[:, :3, 3]
    q = Q[:, :3, 3]
    return _position_rmse(p, q, align_se3(p, q) if align else None)


def _position_rmse(
    p: np.ndarray, q: np.ndarray, alignment: tuple[np.ndarray, np.ndarray] | None
) -> float:
    """RMSE of ``p - q`` (N, 3), ``p`` first moved by ``alignment`` ``(R, t)`` when given."""
    if alignment is not None:
        R, t = alignment
        p = p @ R.T + t
    return float(np.sqrt(np.mean(np.sum((p - q) ** 2, axis=1))))


def rpe_trans_rmse(est_T: np.ndarray, gt_T: np.ndarray, delta: int = 1) -> float:
    """RMSE of the translational relative pose error over all pairs ``(i, i + delta)``.

    With ``P`` estimated and ``Q`` ground-truth poses (N, 4, 4),
    ``E_i = (Q_i^-1 Q_{i+delta})^-1 (P_i^-1 P_{i+delta})`` and the error is the norm of
    ``E_i``'s translation, for every ``i`` in ``0 .. N-1-delta`` (DESIGN.md §5). Equals evo's
    ``RPE(translation_part, delta, Unit.frames, all_pairs=True)`` RMSE. Needs ``N > delta``.
    """
    P, Q = _pose_pair(est_T, gt_T)
    if isinstance(delta, bool) or int(delta) != delta or delta < 1:
        raise MetricsError(f"delta must be a positive integer number of frames, got {delta!r}")
    delta = int(delta)
    n = P.shape[0]
    if n <= delta:
        raise MetricsError(f"rpe_trans_rmse: {n} poses give no pair at delta = {delta} frames")
    # Translation of A_i^-1 A_j is R_i^T (t_j - t_i); that of E_i is R_Qrel^T (tP - tQ), whose
    # norm is ||tP - tQ|| since rotations preserve length.
    tP = np.einsum("nki,nk->ni", P[:-delta, :3, :3], P[delta:, :3, 3] - P[:-delta, :3, 3])
    tQ = np.einsum("nki,nk->ni", Q[:-delta, :3, :3], Q[delta:, :3, 3] - Q[:-delta, :3, 3])
    return float(np.sqrt(np.mean(np.sum((tP - tQ) ** 2, axis=1))))
