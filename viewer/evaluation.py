"""Metrics of runs shown in the viewer (DESIGN.md §5), through ``bpda_slam.core.metrics``.

:func:`metrics_from_log` evaluates a run log that was written without metrics, from its
converged result and association records; the metrics of a run the viewer makes come with its
:class:`~bpda_slam.core.pipeline.RunOutcome` (``run_estimator``, the one run composition).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from bpda_slam.core.config import Config, load_config
from bpda_slam.core.types import Decision

TABLE_ROWS: tuple[tuple[str, str, int], ...] = (
    ("ate_rmse", "ATE RMSE (m)", -1),
    ("landmark_f1", "landmark F1", +1),
    ("duplicate_landmarks", "duplicates", -1),
    ("association_accuracy", "association accuracy", +1),
    ("num_landmarks", "landmarks (confirmed)", 0),
    ("ari", "ARI", +1),
    ("runtime_s", "runtime (s)", -1),
    ("nis_dim", "NIS expected (consistent model)", 0),
    ("nis_odometry_stated", "odometry NIS, stated covariance", 0),
    ("nis_odometry_calibrated", "odometry NIS, calibrated", 0),
    ("nis_detection_stated", "detection NIS, stated covariance", 0),
    ("nis_detection_calibrated", "detection NIS, calibrated", 0),
    ("existence_p_detect", "detection probability P_D (learned)", 0),
    ("existence_clutter_per_frame", "clutter per frame (learned)", 0),
    ("existence_births_per_frame", "new landmarks per frame (learned)", 0),
)
"""Rows of the viewer's metrics table: key, label, and whether higher (+1) or lower (-1) is
better (0: neither)."""

DecisionRow = tuple[int, int, int | None, Decision, int | None, bool]
"""(frame, detection index, landmark, decision, ground-truth landmark, has ground truth)."""


def metrics_from_log(
    log: Any,
    inputs: Any,
    config: Mapping[str, Any],
    decisions: Iterable[DecisionRow] | None = None,
) -> dict[str, Any] | None:
    """Metrics of a finished run log without stored metrics, or ``None`` when the log has no
    converged result (an interrupted run). ``decisions`` are the log's records reduced to
    :data:`DecisionRow` (read from the log when not given)."""
    conv = log.converged
    if conv is None:
        return None
    if decisions is None:
        decisions = [
            (r.frame, r.index, r.landmark, r.decision, r.gt_landmark, r.has_gt)
            for r in log.all_associations()
        ]
    rows = list(decisions)
    final = conv.landmarks
    merged = getattr(conv, "associations", None)  # final assignment, merges applied
    if merged is not None:
        rows = [(f, i, merged.get((f, i), j), *rest) for f, i, j, *rest in rows]
    assignments = [
        (f, i, j if (j is not None and j in final) else None)
        for f, i, j, dec, _, _ in rows
        if dec is not Decision.SKIPPED
    ]
    detection_gt = {(f, i): g for f, i, _, _, g, has in rows if has} or None
    gt_T = None
    poses = [inputs.ground_truth_pose(int(t)) for t in conv.frames]
    if poses and all(p is not None for p in poses):
        gt_T = np.stack(poses)
    gt_lm = inputs.ground_truth_landmarks
    lms = list(final.values())
    fe = np.asarray(log.frontend_ms, dtype=float)
    be = np.asarray(log.backend_ms, dtype=float)
    summary = getattr(log, "summary", None) or {}
    runtime = summary.get("runtime_s") if isinstance(summary, dict) else None
    if not isinstance(runtime, int | float) or not np.isfinite(runtime):
        runtime = float(np.nansum(fe) + np.nansum(be)) / 1e3
    from bpda_slam.core.metrics import evaluate, landmark_arrays

    cfg = load_config(dict(config)) if config else Config()
    return evaluate(
        est_T=conv.trajectory,
        gt_T=gt_T,
        **landmark_arrays(lms, gt_lm),
        assignments=assignments,
        detection_gt=detection_gt,
        match_radius=cfg.metrics.match_radius,
        frontend_ms=np.nan_to_num(fe),
        backend_ms=np.nan_to_num(be),
        runtime_s=float(runtime),
        skipped_detections=0,
        trajectory_label="converged",
    )
