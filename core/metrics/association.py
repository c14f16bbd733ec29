"""Landmark and association metrics (DESIGN.md §5): the one-to-one landmark matching,
its scores, per-detection association accuracy and the adjusted Rand index."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import (
    breadth_first_order,
    maximum_bipartite_matching,
    min_weight_full_bipartite_matching,
)
from scipy.spatial import cKDTree

from .checks import Assignment, DetectionKey, MetricsError, _labels, _points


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
