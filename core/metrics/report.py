"""The full metrics report (DESIGN.md §5): timing percentiles and every metric of a run."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..existence import existence_metrics
from ..noise_calibration import calibration_metrics
from ..types import Dataset, RunSummary
from .association import (
    LandmarkScores,
    _assignment_map,
    association_accuracy,
    association_ari,
    landmark_scores,
)
from .checks import Assignment, DetectionKey, MetricsError, _labels, _points, _pose_pair, _poses
from .trajectory import _position_rmse, align_se3, rpe_trans_rmse

METRIC_KEYS: tuple[str, ...] = (
    "ate_rmse",
    "ate_rmse_aligned",
    "rpe_trans_rmse",
    "landmark_precision",
    "landmark_recall",
    "landmark_f1",
    "num_landmarks",
    "num_gt_landmarks",
    "duplicate_landmarks",
    "association_accuracy",
    "ari",
    "frames",
    "detections",
    "skipped_detections",
    "runtime_s",
    "frames_per_s",
    "frontend_ms_p50",
    "frontend_ms_p95",
    "backend_ms_p50",
    "backend_ms_p95",
    "landmark_f1_class_aware",
    "landmark_position_error",
    "landmark_class_accuracy",
    "landmark_f1_aligned",
    "duplicate_landmarks_aligned",
    "association_accuracy_aligned",
    "trajectory",
)
"""The keys of :func:`evaluate`'s dictionary, in order."""


def percentiles(
    values: Sequence[float] | np.ndarray, qs: Sequence[float] = (50.0, 95.0)
) -> dict[str, float | None]:
    """Percentiles of a timing array, e.g. ``{"p50": ..., "p95": ...}`` (DESIGN.md §5).

    Non-finite values (NaN, inf: frames that were not timed) are ignored; linear interpolation
    between order statistics (numpy's default). Every entry is ``None`` when no finite value is
    left. Keys are ``f"p{q:g}"``.
    """
    arr = np.asarray(values, dtype=float).reshape(-1)
    arr = arr[np.isfinite(arr)]
    out: dict[str, float | None] = {}
    for q in qs:
        if not 0.0 <= q <= 100.0:
            raise MetricsError(f"percentile {q!r} is outside [0, 100]")
        out[f"p{q:g}"] = float(np.percentile(arr, q)) if arr.size else None
    return out


def evaluate(
    *,
    est_T: np.ndarray,
    gt_T: np.ndarray | None,
    est_landmark_ids: np.ndarray | Sequence[int],
    est_landmark_pos: np.ndarray,
    est_landmark_class: np.ndarray | Sequence[object] | None,
    gt_landmark_ids: np.ndarray | Sequence[int] | None,
    gt_landmark_pos: np.ndarray | None,
    gt_landmark_class: np.ndarray | Sequence[object] | None,
    assignments: Sequence[Assignment],
    detection_gt: Mapping[DetectionKey, int | None] | None,
    match_radius: float,
    frontend_ms: np.ndarray | Sequence[float],
    backend_ms: np.ndarray | Sequence[float],
    runtime_s: float,
    skipped_detections: int,
    trajectory_label: str = "converged",
) -> dict[str, float | int | str | None]:
    """Every metric of DESIGN.md §5 as a JSON-serialisable dictionary with :data:`METRIC_KEYS`.

    Inputs: ``est_T`` (N, 4, 4) estimated ``T_world_body`` per frame and ``gt_T`` (N, 4, 4) the
    ground truth of the same frames or ``None``; the confirmed landmarks' ids (M,), world
    positions (M, 3) and dominant class (M,) (or ``None``); the ground-truth landmarks' ids (G,),
    positions (G, 3) and classes (G,) or ``None``; ``assignments`` ``(frame, index, landmark or
    None)`` for every detection the estimator decided on; ``detection_gt`` mapping
    ``(frame, index)`` to its ground-truth landmark id (``None`` for a false positive) for the
    detections that have ground truth, or ``None``; per-frame front-end and back-end times in
    milliseconds; the wall-clock ``runtime_s``; the count of malformed detections dropped.
    ``trajectory_label`` names the trajectory evaluated (the export holds the converged one).

    The ``*_aligned`` landmark metrics match the landmarks after moving them by the rigid
    transform that aligns the trajectory (:func:`align_se3`, as for ``ate_rmse_aligned``): a
    map that is right but turned as a whole (a heading error about the start, which nothing
    but absolute heading could remove) scores as right there; they need ``gt_T`` too.

    Missing ground truth gives ``None``: no ``gt_T`` -> ATE and RPE; no ground-truth landmarks
    -> landmark metrics and association accuracy (which needs the matching); no
    ``detection_gt`` -> association accuracy and ARI. RPE is ``None`` for a single frame.
    ``detections`` counts ``assignments``.
    """
    P = _poses(est_T, "est_T")
    frames = int(P.shape[0])

    ate = ate_al = rpe = None
    alignment: tuple[np.ndarray, np.ndarray] | None = None
    if gt_T is not None:
        _, Q = _pose_pair(P, gt_T)
        p, q = P[:, :3, 3], Q[:, :3, 3]
        alignment = align_se3(p, q)  # for the aligned ATE and the aligned landmark metrics
        ate = _position_rmse(p, q, None)
        ate_al = _position_rmse(p, q, alignment)
        rpe = rpe_trans_rmse(P, Q, delta=1) if frames > 1 else None

    est_pos = _points(est_landmark_pos, "est_landmark_pos")
    m = est_pos.shape[0]
    est_ids = _labels(est_landmark_ids, m, "est_landmark_ids").astype(np.int64)
    if np.unique(est_ids).size != m:
        raise MetricsError("est_landmark_ids: landmark ids are not unique")
    est_cls = None
    if est_landmark_class is not None:
        est_cls = _labels(est_landmark_class, m, "est_landmark_class")

    scores: LandmarkScores | None = None
    scores_al: LandmarkScores | None = None
    landmark_to_gt: dict[int, int] | None = None
    to_gt_al: dict[int, int] | None = None
    if gt_landmark_pos is not None:
        gt_pos = _points(gt_landmark_pos, "gt_landmark_pos")
        g = gt_pos.shape[0]
        if gt_landmark_ids is None:
            raise MetricsError("gt_landmark_ids: required when gt_landmark_pos is given")
        gt_ids = _labels(gt_landmark_ids, g, "gt_landmark_ids").astype(np.int64)
        if np.unique(gt_ids).size != g:
            raise MetricsError("gt_landmark_ids: landmark ids are not unique")
        gt_cls = (
            None
            if gt_landmark_class is None
            else _labels(gt_landmark_class, g, "gt_landmark_class")
        )
        scores = landmark_scores(est_pos, gt_pos, match_radius, est_cls, gt_cls)
        landmark_to_gt = {int(est_ids[a]): int(gt_ids[b]) for a, b in scores.matches}
        if alignment is not None:  # the map moved by the trajectory's SE(3) alignment
            R, t = alignment
            scores_al = landmark_scores(est_pos @ R.T + t, gt_pos, match_radius, est_cls, gt_cls)
            to_gt_al = {int(est_ids[a]): int(gt_ids[b]) for a, b in scores_al.matches}
    elif not (np.isfinite(match_radius) and match_radius > 0):
        raise MetricsError(f"match_radius must be a positive finite number, got {match_radius!r}")

    assoc_acc = assoc_acc_al = ari = None
    if detection_gt is not None:
        ari = association_ari(assignments, detection_gt)
        if landmark_to_gt is not None:
            assoc_acc = association_accuracy(assignments, detection_gt, landmark_to_gt)
        if to_gt_al is not None:
            assoc_acc_al = association_accuracy(assignments, detection_gt, to_gt_al)
    else:
        _assignment_map(assignments)  # still reject malformed or duplicated assignments

    fe = percentiles(frontend_ms)
    be = percentiles(backend_ms)
    runtime = float(runtime_s)
    if not np.isfinite(runtime) or runtime < 0:
        raise MetricsError(f"runtime_s must be a non-negative finite number, got {runtime_s!r}")

    report: dict[str, float | int | str | None] = {
        "ate_rmse": ate,
        "ate_rmse_aligned": ate_al,
        "rpe_trans_rmse": rpe,
        "landmark_precision": scores.precision if scores else None,
        "landmark_recall": scores.recall if scores else None,
        "landmark_f1": scores.f1 if scores else None,
        "num_landmarks": m,
        "num_gt_landmarks": scores.num_gt_landmarks if scores else None,
        "duplicate_landmarks": scores.duplicates if scores else None,
        "association_accuracy": assoc_acc,
        "ari": ari,
        "frames": frames,
        "detections": len(assignments),
        "skipped_detections": int(skipped_detections),
        "runtime_s": runtime,
        "frames_per_s": frames / runtime if runtime > 0 else None,
        "frontend_ms_p50": fe["p50"],
        "frontend_ms_p95": fe["p95"],
        "backend_ms_p50": be["p50"],
        "backend_ms_p95": be["p95"],
        "landmark_f1_class_aware": scores.f1_class_aware if scores else None,
        "landmark_position_error": scores.position_error if scores else None,
        "landmark_class_accuracy": scores.class_accuracy if scores else None,
        "landmark_f1_aligned": scores_al.f1 if scores_al else None,
        "duplicate_landmarks_aligned": scores_al.duplicates if scores_al else None,
        "association_accuracy_aligned": assoc_acc_al,
        "trajectory": str(trajectory_label),
    }
    return report


def landmark_arrays(
    landmarks: Sequence[Any], gt_landmarks: Sequence[Any] | None
) -> dict[str, np.ndarray | None]:
    """The landmark arguments of :func:`evaluate` from estimated landmark states (``id``,
    ``mean``, ``class_counts``) and ground-truth landmarks (``id``, ``position``,
    ``class_index``; ``None`` when there are none): ids, positions, dominant classes."""
    lms, gt = list(landmarks), gt_landmarks
    return {
        "est_landmark_ids": np.array([lm.id for lm in lms], dtype=np.int64),
        "est_landmark_pos": np.array([lm.mean for lm in lms]).reshape(-1, 3),
        "est_landmark_class": np.array(
            [int(np.argmax(lm.class_counts)) for lm in lms], dtype=np.int64
        ),
        "gt_landmark_ids": None if gt is None else np.array([g.id for g in gt], dtype=np.int64),
        "gt_landmark_pos": None
        if gt is None
        else np.array([g.position for g in gt]).reshape(-1, 3),
        "gt_landmark_class": None
        if gt is None
        else np.array([g.class_index for g in gt], dtype=np.int64),
    }


def evaluate_run(dataset: Dataset, summary: RunSummary, match_radius: float) -> dict[str, Any]:
    """Every DESIGN.md §5 metric of a finished run against its data set's ground truth, plus
    ``backend_recoveries`` and the decision counts (``<kind>_decisions``). Detections are keyed
    by their source index (``Detection.source_index``) like the export's associations. The
    one composition used by the CLI, the viewer and the benchmark."""
    by_index = {f.index: f for f in dataset}
    gt_T = None
    if all(by_index[int(i)].T_world_body_gt is not None for i in summary.frames):
        gt_T = np.stack([by_index[int(i)].T_world_body_gt for i in summary.frames])
    gt_lm = dataset.ground_truth_landmarks
    detection_gt = None
    if any(d.has_gt for f in dataset for d in f.detections):
        detection_gt = {
            (f.index, i if d.source_index is None else d.source_index): d.gt_landmark
            for f in dataset
            for i, d in enumerate(f.detections)
            if d.has_gt
        }
    lms = summary.landmarks
    metrics = evaluate(
        est_T=summary.trajectory,
        gt_T=gt_T,
        **landmark_arrays(lms, gt_lm),
        assignments=summary.associations,
        detection_gt=detection_gt,
        match_radius=match_radius,
        frontend_ms=summary.frontend_ms,
        backend_ms=summary.backend_ms,
        runtime_s=summary.runtime_s,
        skipped_detections=summary.skipped_detections,
        trajectory_label="converged",
    )
    metrics["backend_recoveries"] = summary.backend_recoveries
    metrics.update(calibration_metrics(summary.extra.get("calibration")))
    metrics.update(existence_metrics(summary.extra.get("existence")))
    metrics.update({f"{k}_decisions": v for k, v in summary.extra.get("counts", {}).items()})
    return metrics
