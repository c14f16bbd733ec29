"""Input checks of the metrics (DESIGN.md §5) and the keys they share."""

from __future__ import annotations

import numpy as np

DetectionKey = tuple[int, int]
"""A detection's identity: ``(frame, index in its frame's /detections list)`` (DESIGN.md §6)."""


Assignment = tuple[int, int, int | None]
"""``(frame, index, landmark id or None)`` as in the export's ``associations`` (DESIGN.md §6)."""


class MetricsError(ValueError):
    """Inputs to a metric are malformed: wrong shapes, mismatched lengths, NaNs, bad radius."""


def _poses(T: object, name: str) -> np.ndarray:
    arr = np.asarray(T, dtype=float)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise MetricsError(f"{name}: expected shape (N, 4, 4), got {arr.shape}")
    if arr.shape[0] == 0:
        raise MetricsError(f"{name}: trajectory is empty")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(arr), axis=(1, 2)))[0])
        raise MetricsError(f"{name}: pose {bad} contains NaN or infinite values")
    return arr


def _pose_pair(est_T: object, gt_T: object) -> tuple[np.ndarray, np.ndarray]:
    P = _poses(est_T, "est_T")
    Q = _poses(gt_T, "gt_T")
    if P.shape[0] != Q.shape[0]:
        raise MetricsError(
            f"est_T and gt_T must have the same number of poses, got {P.shape[0]} and {Q.shape[0]}"
        )
    return P, Q


def _points(p: object, name: str) -> np.ndarray:
    arr = np.asarray(p, dtype=float)
    if arr.size == 0:
        return np.zeros((0, 3))
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise MetricsError(f"{name}: expected shape (N, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(arr), axis=1))[0])
        raise MetricsError(f"{name}: row {bad} contains NaN or infinite values")
    return arr


def _labels(values: object, n: int, name: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.size == 0:
        arr = arr.reshape(0)
    if arr.ndim != 1 or arr.shape[0] != n:
        raise MetricsError(f"{name}: expected a vector of length {n}, got shape {arr.shape}")
    return arr
