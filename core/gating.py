"""Joint semantic-geometric gate over a spatial index (DESIGN.md §2.1).

Candidates are never found by scanning every landmark: a :class:`SpatialIndex` keeps a
``scipy.spatial.cKDTree`` over the landmark means as they were when it was built, plus a
small set of landmarks born or moved since (checked vectorised). A Euclidean ball that is
guaranteed to contain every landmark that can pass the Mahalanobis gate is queried, then the
exact test runs on the few landmarks returned.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import chi2


class GatingError(ValueError):
    """Inconsistent input to the gate (shapes, unknown landmark index)."""


class SpatialIndex:
    """Radius queries over points that are added, moved and removed over time.

    ``slack`` (m) is how far a point may move from where the tree saw it before it is
    treated as pending (searched by brute force among the pending ones only). The tree is
    rebuilt when the pending set grows past ``rebuild_fraction`` of the points (at least
    ``min_rebuild``), so a query costs O(log N + pending).
    """

    def __init__(self, slack: float = 0.25, rebuild_fraction: float = 0.05, min_rebuild: int = 128):
        self.slack = float(slack)
        self.rebuild_fraction = float(rebuild_fraction)
        self.min_rebuild = int(min_rebuild)
        self._points = np.zeros((0, 3))
        self._active = np.zeros(0, dtype=bool)
        self._tree: cKDTree | None = None
        self._tree_ids = np.zeros(0, dtype=np.int64)
        self._tree_points = np.zeros((0, 3))
        self._in_tree = np.zeros(0, dtype=bool)
        self._pending: set[int] = set()
        self.rebuilds = 0

    def __len__(self) -> int:
        return int(self._active.sum())

    def _grow(self, n: int) -> None:
        cap = self._points.shape[0]
        if n <= cap:
            return
        new_cap = max(n, 2 * cap, 64)
        pts = np.zeros((new_cap, 3))
        pts[:cap] = self._points
        act = np.zeros(new_cap, dtype=bool)
        act[:cap] = self._active
        intree = np.zeros(new_cap, dtype=bool)
        intree[:cap] = self._in_tree
        tp = np.zeros((new_cap, 3))
        tp[:cap] = self._tree_points
        self._points, self._active, self._in_tree, self._tree_points = pts, act, intree, tp

    def set(self, idx: int, point: np.ndarray) -> None:
        """Add point ``idx`` or move it to ``point`` (3,)."""
        self._grow(idx + 1)
        self._points[idx] = point
        self._active[idx] = True
        if not self._in_tree[idx] or np.sum((point - self._tree_points[idx]) ** 2) > self.slack**2:
            self._pending.add(idx)
        self._maybe_rebuild()

    def set_many(self, ids: np.ndarray, points: np.ndarray) -> None:
        """Vectorised :meth:`set` for ids ``(M,)`` and points ``(M, 3)``."""
        if len(ids) == 0:
            return
        ids = np.asarray(ids, dtype=np.int64)
        self._grow(int(ids.max()) + 1)
        self._points[ids] = points
        self._active[ids] = True
        moved = ~self._in_tree[ids] | (
            np.sum((points - self._tree_points[ids]) ** 2, axis=1) > self.slack**2
        )
        self._pending.update(ids[moved].tolist())
        self._maybe_rebuild()

    def remove(self, idx: int) -> None:
        """Remove point ``idx`` (queries no longer return it)."""
        if idx < self._active.shape[0]:
            self._active[idx] = False
            self._pending.discard(idx)

    def _maybe_rebuild(self) -> None:
        n = len(self)
        if len(self._pending) > max(self.min_rebuild, self.rebuild_fraction * n):
            self.rebuild()

    def rebuild(self) -> None:
        """Rebuild the tree over every active point (pending set emptied)."""
        ids = np.flatnonzero(self._active)
        self._tree_ids = ids
        self._in_tree[:] = False
        self._in_tree[ids] = True
        self._tree_points[ids] = self._points[ids]
        self._tree = cKDTree(self._points[ids]) if len(ids) else None
        self._pending.clear()
        self.rebuilds += 1

    def query_ball(self, center: np.ndarray, radius: float) -> np.ndarray:
        """Ids of active points within ``radius`` of ``center`` (3,)."""
        out: list[np.ndarray] = []
        if self._tree is not None:
            hits = self._tree.query_ball_point(center, radius + self.slack)
            if hits:
                ids = self._tree_ids[np.asarray(hits, dtype=np.int64)]
                ids = ids[self._active[ids]]
                out.append(ids)
        if self._pending:
            pend = np.fromiter(self._pending, dtype=np.int64, count=len(self._pending))
            out.append(pend)
        if not out:
            return np.zeros(0, dtype=np.int64)
        ids = np.unique(np.concatenate(out)) if len(out) > 1 else out[0]
        d2 = np.sum((self._points[ids] - center) ** 2, axis=1)
        return ids[d2 <= radius * radius]

    def query_ball_many(self, centers: np.ndarray, radii: np.ndarray) -> list[np.ndarray]:
        """For each center ``(D, 3)`` the ids of active points that may lie within its radius
        ``(D,)``: a superset (points at most ``slack`` farther may be included), sorted and
        unique. One pass over all (center, id) pairs: the tree's hits and the pending
        points' exact tests, deduplicated together (a moved point can be both)."""
        D = len(centers)
        if D == 0:
            return []
        radii = np.asarray(radii, dtype=float)
        dets: list[np.ndarray] = []
        ids: list[np.ndarray] = []
        if self._tree is not None:
            hits = self._tree.query_ball_point(centers, radii + self.slack)
            lens = np.fromiter(map(len, hits), dtype=np.int64, count=D)
            total = int(lens.sum())
            if total:
                found = self._tree_ids[
                    np.fromiter(itertools.chain.from_iterable(hits), dtype=np.int64, count=total)
                ]
                act = self._active[found]
                dets.append(np.repeat(np.arange(D), lens)[act])
                ids.append(found[act])
        if self._pending:
            pend = np.fromiter(self._pending, dtype=np.int64, count=len(self._pending))
            # (D, P) squared distances, one coordinate at a time: the same sums in the same
            # order as summing a (D, P, 3) array over its last axis, a third of the time
            P = self._points[pend].T
            dx, dy, dz = (P[i][None, :] - centers[:, i, None] for i in range(3))
            d2 = dx * dx + dy * dy + dz * dz
            d, k = np.nonzero(d2 <= (radii[:, None] ** 2))
            dets.append(d)
            ids.append(pend[k])
        if not dets:
            return [np.zeros(0, dtype=np.int64)] * D
        cap = max(int(self._points.shape[0]), 1)
        pair = np.unique(np.concatenate(dets) * cap + np.concatenate(ids))  # sorted by center
        out_ids = pair % cap
        bounds = np.searchsorted(pair // cap, np.arange(D + 1)).tolist()
        return [out_ids[a:b] for a, b in itertools.pairwise(bounds)]


@dataclass(frozen=True)
class GateResult:
    """Landmarks (map indices ``(C,)``) that passed the joint gate, with their ``d2``,
    ``log_geometric`` = log N(zw; mu_j, S_j) and ``semantic`` = c_ij."""

    indices: np.ndarray
    d2: np.ndarray
    log_geometric: np.ndarray
    semantic: np.ndarray


def gate_threshold(gate_probability: float, dof: int = 3) -> float:
    """chi2 quantile of the geometric gate (DESIGN.md §2.1)."""
    return float(chi2.ppf(gate_probability, dof))


def semantic_compatibility(
    s: np.ndarray, pi: np.ndarray, confusion: np.ndarray | None = None
) -> np.ndarray:
    """c_ij for one detection's class probabilities ``s`` (K,) against beliefs ``pi`` (C, K).

    Without a confusion matrix ``c_ij = sum_k s_ik pi_jk``; with one (``C[true, predicted]``)
    ``c_ij = sum_k pi_jk C[k, argmax(s_i)]`` (DESIGN.md §2.1).
    """
    if confusion is None:
        return pi @ s
    return pi @ confusion[:, int(np.argmax(s))]


def joint_gate(
    zw: np.ndarray,
    Rw: np.ndarray,
    s: np.ndarray,
    means: np.ndarray,
    covs: np.ndarray,
    class_counts: np.ndarray,
    indices: np.ndarray,
    d2_max: float,
    semantic_gate: float,
    confusion: np.ndarray | None = None,
) -> GateResult:
    """Exact joint gate on pre-selected landmarks ``indices`` (DESIGN.md §2.1, §2.3).

    ``means`` (N, 3), ``covs`` (N, 3, 3), ``class_counts`` (N, K) (Dirichlet ``a``) are the
    map's arrays; only the rows in ``indices`` are read. Geometric:
    ``D2 = (zw - mu)^T S^-1 (zw - mu) <= d2_max`` with ``S = Sigma + Rw``; semantic:
    ``c_ij >= semantic_gate``.
    """
    if len(indices) == 0:
        empty = np.zeros(0)
        return GateResult(np.zeros(0, dtype=np.int64), empty, empty, empty)
    S = covs[indices] + Rw
    r = zw - means[indices]
    L = np.linalg.cholesky(S)
    y = np.linalg.solve(L, r[..., None])[..., 0]
    d2 = np.sum(y * y, axis=1)
    logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)
    log_geo = -0.5 * (d2 + logdet + 3.0 * np.log(2.0 * np.pi))
    a = class_counts[indices]
    sem = semantic_compatibility(s, a / a.sum(axis=1, keepdims=True), confusion)
    keep = (d2 <= d2_max) & (sem >= semantic_gate)
    return GateResult(indices[keep], d2[keep], log_geo[keep], sem[keep])


def joint_gate_batch(
    zw: np.ndarray,
    Rw: np.ndarray,
    s: np.ndarray,
    candidates: list[np.ndarray],
    means: np.ndarray,
    covs: np.ndarray,
    class_counts: np.ndarray,
    d2_max: float,
    semantic_gate: float,
    confusion: np.ndarray | None = None,
) -> list[GateResult]:
    """:func:`joint_gate` for all ``D`` detections of a frame at once: ``zw`` (D, 3), ``Rw``
    (D, 3, 3), ``s`` (D, K), ``candidates`` a list of D arrays of landmark indices. One
    vectorised pass over every (detection, candidate) pair."""
    D = len(candidates)
    counts = np.array([len(c) for c in candidates], dtype=np.int64)
    empty = GateResult(np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0), np.zeros(0))
    if counts.sum() == 0:
        return [empty] * D
    det = np.repeat(np.arange(D), counts)
    lm = np.concatenate(candidates)
    S = covs[lm] + Rw[det]
    r = zw[det] - means[lm]
    L = np.linalg.cholesky(S)
    y = np.linalg.solve(L, r[..., None])[..., 0]
    d2 = np.einsum("ij,ij->i", y, y)
    logdet = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
    log_geo = -0.5 * (d2 + logdet + 3.0 * np.log(2.0 * np.pi))
    a = class_counts[lm]
    pi = a / a.sum(axis=1, keepdims=True)
    if confusion is None:
        sem = np.einsum("ij,ij->i", pi, s[det])
    else:
        sem = np.einsum("ij,ij->i", pi, confusion[:, np.argmax(s, axis=1)].T[det])
    kept = np.flatnonzero((d2 <= d2_max) & (sem >= semantic_gate))
    lm, d2, log_geo, sem = lm[kept], d2[kept], log_geo[kept], sem[kept]
    # ``det`` is sorted: detection i's survivors are one slice (views, not copies)
    bounds = np.searchsorted(det[kept], np.arange(D + 1)).tolist()
    return [
        GateResult(lm[a:b], d2[a:b], log_geo[a:b], sem[a:b]) if b > a else empty
        for a, b in itertools.pairwise(bounds)
    ]


def euclidean_gate_radius(d2_max: float, max_eig_sigma: float, max_eig_rw: float) -> float:
    """Radius of a ball containing every landmark that can pass the Mahalanobis gate:
    ``D2 >= |r|^2 / lambda_max(S)`` and ``lambda_max(S) <= lambda_max(Sigma) + lambda_max(Rw)``."""
    return float(np.sqrt(d2_max * (max_eig_sigma + max_eig_rw)))
