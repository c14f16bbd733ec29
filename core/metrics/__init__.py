"""Evaluation metrics shared by every command (DESIGN.md §5).

One module computes every number the project reports, so the CLI, the benchmark, the service and
the viewer agree. ``docs/metrics.md`` is the user-facing definition of each metric; the
docstrings here say the same in terms of the code.

- Trajectory: ATE RMSE of positions, unaligned (the first pose is known) and rigidly
  SE(3)-aligned (Umeyama without scale), and the translational RPE RMSE. Both follow evo's
  definitions (``APE``/``RPE`` with ``PoseRelation.translation_part``) and agree with evo to
  floating-point precision; evo itself is used only in the tests.
- Landmarks: a one-to-one matching of estimated to ground-truth landmarks (Hungarian on
  Euclidean distance within ``match_radius``, optionally class-aware), then precision, recall,
  F1, mean position error, class accuracy and duplicates.
- Associations: per-detection accuracy through that matching, and the adjusted Rand index of
  the clustering of detections against ground-truth ids (which needs no matching).
- The same landmark F1, duplicates and association accuracy with the map first moved by the
  trajectory's SE(3) alignment (``*_aligned``; an addition to DESIGN.md §5, as the aligned
  ATE is for the trajectory).
- Timing: p50/p95 of per-frame front-end and back-end milliseconds, frames per second.

Conventions: poses are ``T_world_body`` 4x4 matrices, one per frame, estimated and ground truth
in the same world frame and in frame order; positions are metres in the world frame. A metric
that cannot be computed (missing ground truth, or a ratio with a zero denominator) is ``None``.

Modules: :mod:`.checks` (input checks), :mod:`.trajectory`, :mod:`.association`
(landmarks and associations), :mod:`.report` (timing and :func:`evaluate`).
"""

from __future__ import annotations

from .association import (
    LandmarkScores,
    adjusted_rand_index,
    association_accuracy,
    association_ari,
    landmark_scores,
    match_landmarks,
)
from .checks import Assignment, DetectionKey, MetricsError
from .report import METRIC_KEYS, evaluate, evaluate_run, landmark_arrays, percentiles
from .trajectory import align_se3, ate_rmse, rpe_trans_rmse

__all__ = [
    "METRIC_KEYS",
    "Assignment",
    "DetectionKey",
    "LandmarkScores",
    "MetricsError",
    "adjusted_rand_index",
    "align_se3",
    "association_accuracy",
    "association_ari",
    "ate_rmse",
    "evaluate",
    "evaluate_run",
    "landmark_arrays",
    "landmark_scores",
    "match_landmarks",
    "percentiles",
    "rpe_trans_rmse",
]
