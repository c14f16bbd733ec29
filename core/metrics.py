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
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import (
    breadth_first_order,
    maximum_bipartite_matching,
    min_weight_full_bipartite_matching,
)
from scipy.spatial import cKDTree

from .existence import existence_metrics
from .noise_calibration import calibration_metrics
from .types import Dataset, RunSummary

DetectionKey = tuple[int, int]
"""A detection's identity: ``(frame, index in its frame's /detections list)`` (DESIGN.md §6)."""

Assignment = tuple[int, int, int | None]
"""``(frame, index, landmark id or None)`` as in the export's ``associations`` (DESIGN.md §6)."""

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


class MetricsError(ValueError):
    """Inputs to a metric are malformed: wrong shapes, mismatched lengths, NaNs, bad radius."""


# --------------------------------------------------------------------------------------------
# Input checks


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


# --------------------------------------------------------------------------------------------
# Trajectory (DESIGN.md §5: ATE, RPE)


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


# --------------------------------------------------------------------------------------------
# Landmarks (DESIGN.md §5: matching, precision, recall, F1, duplicates)


def _reachable(n_nodes: int, src: np.ndarray, dst: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Mask of the nodes reachable from any of ``starts`` in the directed graph ``src -> dst``."""
    hub = n_nodes  # an extra node linked to every start, so one breadth-first search suffices
    s = np.concatenate([src, np.full(starts.size, hub)])
    d = np.concatenate([dst, starts])
    graph = coo_matrix((np.ones(s.size), (s, d)), shape=(n_nodes + 1, n_nodes + 1)).tocsr()
    order = breadth_first_order(graph, hub, directed=True, return_predecessors=False)
    mask = np.zeros(n_nodes + 1, dtype=bool)
    mask[order] = True
    return mask[:n_nodes]


def _max_cardinality_min_cost(
    i: np.ndarray, j: np.ndarray, d: np.ndarray, m: int, g: int, offset: float
) -> tuple[np.ndarray, np.ndarray]:
    """Among the maximum-cardinality matchings of the bipartite graph ``(i, j)`` with edge costs
    ``d``, one of least total cost. Returns the matched ``(rows, cols)``.

    This is what the Hungarian method returns on the M x G matrix whose forbidden cells cost
    more than any set of allowed pairs, without building that matrix. A maximum matching
    (Hopcroft-Karp) gives the coarse Dulmage-Mendelsohn decomposition: rows reachable by
    alternating paths from an unmatched row (block H), columns reachable from an unmatched
    column (block V) and the rest (block S). Every maximum matching uses only edges inside the
    blocks and matches all columns of H, all of S and all rows of V, so the optimum is the union
    of a least-cost full matching of each block (LAPJVsp, scipy's
    ``min_weight_full_bipartite_matching``). ``offset > 0`` is added to every cost, which keeps
    the weights non-zero as that solver requires and changes no full matching's ranking.
    """
    A = csr_matrix((np.ones(i.size), (i, j)), shape=(m, g))
    row_mate = np.asarray(maximum_bipartite_matching(A, perm_type="column"), dtype=np.int64)
    rows_matched = np.flatnonzero(row_mate >= 0)
    cols_matched = row_mate[rows_matched]
    col_mate = np.full(g, -1, dtype=np.int64)
    col_mate[cols_matched] = rows_matched
    n = m + g  # nodes: rows 0..m-1, columns m..m+g-1
    # H: from unmatched rows, row -> column along any edge, column -> row along the matching
    in_h = _reachable(
        n,
        np.concatenate([i, m + cols_matched]),
        np.concatenate([m + j, rows_matched]),
        np.flatnonzero(row_mate < 0),
    )
    # V: from unmatched columns, column -> row along any edge, row -> column along the matching
    in_v = _reachable(
        n,
        np.concatenate([m + j, rows_matched]),
        np.concatenate([i, m + cols_matched]),
        m + np.flatnonzero(col_mate < 0),
    )
    block = np.where(in_h, 0, np.where(in_v, 2, 1))
    bi, bj = block[i], block[m + j]
    out_r: list[np.ndarray] = []
    out_c: list[np.ndarray] = []
    for b in (0, 1, 2):
        keep = (bi == b) & (bj == b)
        if not keep.any():
            continue
        u_i, li = np.unique(i[keep], return_inverse=True)
        u_j, lj = np.unique(j[keep], return_inverse=True)
        W = csr_matrix((d[keep] + offset, (li, lj)), shape=(u_i.size, u_j.size))
        r, c = min_weight_full_bipartite_matching(W)
        out_r.append(u_i[r])
        out_c.append(u_j[c])
    if not out_r:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return np.concatenate(out_r), np.concatenate(out_c)


def match_landmarks(
    est_pos: np.ndarray,
    gt_pos: np.ndarray,
    radius: float,
    est_class: np.ndarray | None = None,
    gt_class: np.ndarray | None = None,
) -> list[tuple[int, int]]:
    """One-to-one matching of estimated to ground-truth landmarks (DESIGN.md §5).

    Returns ``(est_index, gt_index)`` pairs (row indices into ``est_pos`` (M, 3) and
    ``gt_pos`` (G, 3)), sorted by ``est_index``. A pair is allowed when the Euclidean distance
    is ``<= radius`` and, when both ``est_class`` (M,) and ``gt_class`` (G,) are given, the
    estimated dominant class equals the ground-truth class. The result is the Hungarian
    assignment with disallowed pairs at a prohibitive cost, filtered: the largest possible number
    of allowed pairs and, among such matchings, the smallest sum of distances (ties broken
    arbitrarily).

    Candidate pairs come from k-d trees (``cKDTree.sparse_distance_matrix`` within ``radius``),
    and the assignment is solved on that sparse graph (see :func:`_max_cardinality_min_cost`),
    so no dense M x G matrix is built: 100k landmarks at map-like densities take well under a
    second. M = 0 or G = 0 gives no pairs.
    """
    est = _points(est_pos, "est_pos")
    gt = _points(gt_pos, "gt_pos")
    if not (np.isfinite(radius) and radius > 0):
        raise MetricsError(f"radius must be a positive finite number, got {radius!r}")
    m, g = est.shape[0], gt.shape[0]
    class_aware = est_class is not None and gt_class is not None
    if class_aware:
        est_c = _labels(est_class, m, "est_class")
        gt_c = _labels(gt_class, g, "gt_class")
    if m == 0 or g == 0:
        return []

    cand = cKDTree(est).sparse_distance_matrix(cKDTree(gt), float(radius), output_type="ndarray")
    i = cand["i"].astype(np.int64)
    j = cand["j"].astype(np.int64)
    d = cand["v"].astype(float)
    if class_aware:
        keep = est_c[i] == gt_c[j]
        i, j, d = i[keep], j[keep], d[keep]
    if i.size == 0:
        return []
    rows, cols = _max_cardinality_min_cost(i, j, d, m, g, offset=float(radius))
    order = np.argsort(rows, kind="stable")
    return [(int(a), int(b)) for a, b in zip(rows[order], cols[order], strict=True)]


@dataclass(frozen=True)
class LandmarkScores:
    """Map quality against ground-truth landmarks (DESIGN.md §5; ``docs/metrics.md``).

    ``matches`` are the geometric ``(est_index, gt_index)`` pairs. Ratios whose denominator is
    zero are ``None``; class metrics are ``None`` when classes were not given.
    """

    matches: tuple[tuple[int, int], ...]
    num_landmarks: int
    num_gt_landmarks: int
    precision: float | None
    recall: float | None
    f1: float | None
    position_error: float | None
    class_accuracy: float | None
    f1_class_aware: float | None
    duplicates: int


def _ratio(num: float, den: float) -> float | None:
    return float(num) / float(den) if den > 0 else None


def landmark_scores(
    est_pos: np.ndarray,
    gt_pos: np.ndarray,
    radius: float,
    est_class: np.ndarray | None = None,
    gt_class: np.ndarray | None = None,
) -> LandmarkScores:
    """Precision, recall, F1, position error, class accuracy, duplicates (DESIGN.md §5).

    With ``TP`` the number of geometric matches (:func:`match_landmarks` without classes),
    ``M`` estimated and ``G`` ground-truth landmarks: precision ``TP / M``, recall ``TP / G``,
    F1 ``2 TP / (M + G)`` (the harmonic mean of the two; 0 when ``TP = 0``). The position error
    is the mean Euclidean distance over the matches; the class accuracy the share of matches
    whose estimated dominant class equals the ground-truth class. ``f1_class_aware`` is F1 of
    the class-aware matching. Duplicates are the estimated landmarks left unmatched whose nearest
    ground-truth landmark lies within ``radius`` and is matched to another estimated landmark.
    """
    est = _points(est_pos, "est_pos")
    gt = _points(gt_pos, "gt_pos")
    m, g = est.shape[0], gt.shape[0]
    has_classes = est_class is not None and gt_class is not None
    if has_classes:
        est_c = _labels(est_class, m, "est_class")
        gt_c = _labels(gt_class, g, "gt_class")

    matches = match_landmarks(est, gt, radius)
    tp = len(matches)
    mi = np.array([a for a, _ in matches], dtype=np.int64)
    mj = np.array([b for _, b in matches], dtype=np.int64)

    position_error = float(np.mean(np.linalg.norm(est[mi] - gt[mj], axis=1))) if tp else None
    class_accuracy = None
    f1_class_aware = None
    if has_classes:
        class_accuracy = _ratio(int(np.sum(est_c[mi] == gt_c[mj])), tp) if tp else None
        tp_c = len(match_landmarks(est, gt, radius, est_c, gt_c))
        f1_class_aware = _ratio(2 * tp_c, m + g)

    duplicates = 0
    if m and g:
        gt_matched = np.zeros(g, dtype=bool)
        gt_matched[mj] = True
        est_unmatched = np.ones(m, dtype=bool)
        est_unmatched[mi] = False
        cand = np.flatnonzero(est_unmatched)
        if cand.size:
            dist, nearest = cKDTree(gt).query(est[cand], k=1, distance_upper_bound=float(radius))
            within = np.isfinite(dist)
            duplicates = int(np.sum(gt_matched[nearest[within]]))

    return LandmarkScores(
        matches=tuple(matches),
        num_landmarks=m,
        num_gt_landmarks=g,
        precision=_ratio(tp, m),
        recall=_ratio(tp, g),
        f1=_ratio(2 * tp, m + g),
        position_error=position_error,
        class_accuracy=class_accuracy,
        f1_class_aware=f1_class_aware,
        duplicates=duplicates,
    )


# --------------------------------------------------------------------------------------------
# Associations (DESIGN.md §5: accuracy through the matching, ARI)


def _assignment_map(assignments: Sequence[Assignment]) -> dict[DetectionKey, int | None]:
    out: dict[DetectionKey, int | None] = {}
    for item in assignments:
        if len(item) != 3:
            raise MetricsError(f"assignment {item!r}: expected (frame, index, landmark)")
        frame, index, landmark = item
        key = (int(frame), int(index))
        if key in out:
            raise MetricsError(f"assignment for frame {key[0]} detection {key[1]} is duplicated")
        out[key] = None if landmark is None else int(landmark)
    return out


def association_accuracy(
    assignments: Sequence[Assignment],
    gt_ids: Mapping[DetectionKey, int | None],
    landmark_to_gt: Mapping[int, int],
) -> float | None:
    """Share of detections whose decision is correct through the landmark matching (§5).

    ``assignments`` are ``(frame, index, landmark id or None)``; ``gt_ids`` maps
    ``(frame, index)`` of every detection that has ground truth to its ground-truth landmark id,
    or ``None`` for a false positive; ``landmark_to_gt`` maps an estimated landmark id to the
    ground-truth id it is matched to. For each detection in ``gt_ids`` the predicted ground-truth
    id is ``landmark_to_gt[landmark]`` when the detection was assigned to a landmark that is
    matched, and ``None`` otherwise (unmatched or unknown landmark, rejected detection, or no
    assignment recorded). The detection is correct when that equals its ground-truth id; so a
    false positive is correct exactly when it does not end up in a matched landmark.
    Returns ``None`` when ``gt_ids`` is empty.
    """
    assigned = _assignment_map(assignments)
    if not gt_ids:
        return None
    correct = 0
    for key, gt in gt_ids.items():
        landmark = assigned.get((int(key[0]), int(key[1])))
        predicted = None if landmark is None else landmark_to_gt.get(landmark)
        truth = None if gt is None else int(gt)
        correct += int(predicted == truth)
    return correct / len(gt_ids)


def adjusted_rand_index(labels_true: Sequence[object], labels_pred: Sequence[object]) -> float:
    """Adjusted Rand index (Hubert and Arabie 1985) of two partitions of the same items (§5).

    Labels may be any sortable values. With the contingency table ``n_ij``, row sums ``a_i``,
    column sums ``b_j`` and ``n`` items,
    ``ARI = (sum C(n_ij, 2) - E) / (0.5 (sum C(a_i, 2) + sum C(b_j, 2)) - E)``,
    ``E = sum C(a_i, 2) sum C(b_j, 2) / C(n, 2)``, computed in the equivalent pair-counting form
    in exact integer arithmetic. Returns 1.0 when the partitions are identical, including the
    degenerate cases (no items, one item, a single cluster, all singletons) where the formula is
    0/0; the value equals scikit-learn's ``adjusted_rand_score``.
    """
    t = np.asarray(labels_true)
    p = np.asarray(labels_pred)
    if t.ndim != 1 or p.ndim != 1 or t.shape != p.shape:
        raise MetricsError(
            f"labels_true and labels_pred must be vectors of equal length, got {t.shape}, {p.shape}"
        )
    n = int(t.size)
    if n == 0:
        return 1.0
    _, ti = np.unique(t, return_inverse=True)
    _, pi = np.unique(p, return_inverse=True)
    table = coo_matrix(
        (np.ones(n, dtype=np.int64), (ti.reshape(-1), pi.reshape(-1))),
        shape=(int(ti.max()) + 1, int(pi.max()) + 1),
    ).tocsr()
    table.sum_duplicates()
    n_ij = table.data.astype(np.int64)
    a = np.asarray(table.sum(axis=1)).ravel().astype(np.int64)
    b = np.asarray(table.sum(axis=0)).ravel().astype(np.int64)
    sum_sq = int(np.sum(n_ij * n_ij))
    sum_a2 = int(np.sum(a * a))
    sum_b2 = int(np.sum(b * b))
    # ordered pair counts: together in both, only in pred, only in true, in neither
    tp = sum_sq - n
    fp = sum_b2 - sum_sq
    fn = sum_a2 - sum_sq
    tn = n * n - fp - fn - sum_sq
    if fp == 0 and fn == 0:
        return 1.0
    return float(2 * (tp * tn - fn * fp)) / float((tp + fn) * (fn + tn) + (tp + fp) * (fp + tn))


def association_ari(
    assignments: Sequence[Assignment], gt_ids: Mapping[DetectionKey, int | None]
) -> float | None:
    """ARI of the clustering of detections by landmark against their ground-truth ids (§5).

    Over the detections whose ground-truth id is not ``None``: the true label is the id, the
    predicted label the assigned landmark id; a detection with no landmark (rejected, or no
    assignment recorded) gets a singleton label of its own. ``None`` when there is no such
    detection.
    """
    assigned = _assignment_map(assignments)
    true: list[int] = []
    pred: list[tuple[int, int]] = []  # (0, landmark) or (1, running singleton number)
    singleton = 0
    for key, gt in gt_ids.items():
        if gt is None:
            continue
        true.append(int(gt))
        landmark = assigned.get((int(key[0]), int(key[1])))
        if landmark is None:
            pred.append((1, singleton))
            singleton += 1
        else:
            pred.append((0, landmark))
    if not true:
        return None
    pred_codes = {label: k for k, label in enumerate(dict.fromkeys(pred))}
    return adjusted_rand_index(np.array(true), np.array([pred_codes[x] for x in pred]))


# --------------------------------------------------------------------------------------------
# Timing and the full report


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
