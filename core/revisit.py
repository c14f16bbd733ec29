"""Loop closure after drift: recognising a revisited place by the constellation of its
landmarks (an extension of DESIGN.md §2; docs/loop-closure.md).

The estimator judges candidate closures with :mod:`.closure_consistency` (plausibility under
the accumulated drift, a pairwise-consistency maximum clique); this module keeps the planar
fit both use (:func:`fit_yaw_translation`, :func:`yaw_matrix`) and :func:`find_correction`,
the counting search the estimator used before, which accepted wrong corrections in dense
fields of similar objects (docs/loop-closure.md, "History").

The joint gate of DESIGN.md §2.1 compares a detection with the landmarks around its predicted
world position. Once odometry has drifted farther than the gate is wide, a revisited object
falls outside it and is born a second time: the loop is never closed, and the map stays at dead
reckoning quality. This module finds the rigid correction that maps several *recently born*
landmarks onto *older, confirmed* landmarks of a compatible class (the constellation of the
place, which a single detection cannot provide in a world of repeated objects).

The correction has the four degrees of freedom that drift for a robot whose roll and pitch are
observable (a rotation ``psi`` about the world's vertical axis and a translation), and is found
RANSAC-style: every two source/target pairs whose distances agree define a hypothesis; a
hypothesis' score is the number of one-to-one source/target pairs within the chi-square gate
``d^T (Sigma_src + Sigma_dst)^-1 d <= D2_max`` after the correction. A correction is accepted only
when at least ``min_inliers`` landmarks agree and no *distinct* correction (one that moves the
robot's position by more than the gate radius from the best one) explains as many: repeated
layouts (rows of identical desks) give ties, and a tie is no evidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class Correction:
    """An accepted correction: ``transform`` (4x4) maps drifted world coordinates to the old
    map's; ``pairs`` are the one-to-one (source id, target id) inliers."""

    transform: np.ndarray
    pairs: tuple[tuple[int, int], ...]
    runner_up: int
    hypotheses: int
    yaw: float
    displacement: float  # m, how far the correction moves ``anchor``


def yaw_matrix(psi: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about +z by ``psi`` (rad): shape (3, 3) or (..., 3, 3)."""
    psi = np.asarray(psi, dtype=float)
    c, s = np.cos(psi), np.sin(psi)
    R = np.zeros((*psi.shape, 3, 3))
    R[..., 0, 0], R[..., 0, 1] = c, -s
    R[..., 1, 0], R[..., 1, 1] = s, c
    R[..., 2, 2] = 1.0
    return R


def fit_yaw_translation(
    a: np.ndarray, b: np.ndarray, w: np.ndarray | None = None
) -> tuple[float, np.ndarray]:
    """Weighted least squares ``b ~ Rz(psi) a + t`` over point pairs (n, 3): the closed-form
    planar Procrustes angle of the centred horizontal coordinates, then the translation of the
    weighted centroids. Returns ``(psi, t)``."""
    w = np.ones(len(a)) if w is None else np.asarray(w, dtype=float)
    w = w / w.sum()
    ca, cb = w @ a, w @ b
    A, B = a - ca, b - cb
    num = float(np.sum(w * (A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0])))
    den = float(np.sum(w * (A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1])))
    psi = float(np.arctan2(num, den)) if (num or den) else 0.0
    return psi, cb - yaw_matrix(psi) @ ca


def _distinct_count(mask: np.ndarray, groups: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Per row of ``mask`` (H, P): how many groups (``groups`` sorted, ``starts`` their first
    columns) have at least one True."""
    if mask.shape[1] == 0:
        return np.zeros(mask.shape[0], dtype=np.int64)
    grouped = mask[:, groups].astype(np.int8)
    return np.maximum.reduceat(grouped, starts, axis=1).sum(axis=1)


def find_correction(
    src_ids: np.ndarray,
    src_mean: np.ndarray,
    src_cov: np.ndarray,
    src_pi: np.ndarray,
    dst_ids: np.ndarray,
    dst_mean: np.ndarray,
    dst_cov: np.ndarray,
    dst_pi: np.ndarray,
    dst_radius: np.ndarray,
    *,
    anchor: np.ndarray,
    d2_max: float,
    semantic_gate: float,
    max_yaw: float,
    min_inliers: int,
    min_inlier_fraction: float,
    max_hypotheses: int,
    rng: np.random.Generator,
    max_candidates: int = 16,
    slack: float = 0.0,
    min_margin: int = 1,
    must_include: np.ndarray | None = None,
) -> Correction | None:
    """The correction that maps recent landmarks (``src_*``: ids, means, covariances, class
    distributions) onto old ones (``dst_*``), or None (module docstring).

    A source may pair with a target within ``dst_radius[j]`` (m: how far drift can have moved
    it) whose class distribution overlaps (``pi_src . pi_dst >= semantic_gate``, DESIGN.md
    §2.1); each source considers its ``max_candidates`` nearest targets. A correction must
    pair at least ``min_inliers`` sources, at least ``min_inlier_fraction`` of all sources (a
    revisited place is made of them; a chance alignment explains a few of many), and
    ``min_margin`` more than any distinct correction (one that moves ``anchor`` by more than
    the gate radius from where the best one does). Hypotheses
    are rotations of at most ``max_yaw``; at most ``max_hypotheses`` are scored (a seeded
    random subset beyond that). With ``must_include`` (source ids), every hypothesis uses at
    least one of them (new evidence since the last search). ``slack`` (m^2) is added
    isotropically to every pair's covariance: what the landmark covariances do not say about
    the drift between the recent landmarks (the default is twice the default
    ``pose_inflation``, the slack of its own gate).
    """
    n_src, n_dst = len(src_ids), len(dst_ids)
    if min(n_src, n_dst) < max(min_inliers, 2):
        return None
    # candidate pairs within the drift radius, semantically compatible
    tree = cKDTree(dst_mean)
    k = min(max_candidates, n_dst)
    dist, idx = tree.query(src_mean, k=k, distance_upper_bound=float(dst_radius.max()))
    dist, idx = dist.reshape(n_src, k), idx.reshape(n_src, k)
    found = np.isfinite(dist)
    if not found.any():
        return None
    PI, PJ = np.nonzero(found)[0], idx[found]
    dist = np.linalg.norm(src_mean[PI] - dst_mean[PJ], axis=1)
    sem = np.einsum("pk,pk->p", src_pi[PI], dst_pi[PJ])
    keep = (dist <= dst_radius[PJ]) & (sem >= semantic_gate)
    PI, PJ = PI[keep], PJ[keep]
    need = max(min_inliers, int(np.ceil(min_inlier_fraction * n_src - 1e-9)))
    if len(np.unique(PI)) < need or len(np.unique(PJ)) < min_inliers:
        return None
    S = src_cov[PI] + dst_cov[PJ] + slack * np.eye(3)
    S_inv = np.linalg.inv(S)
    lam = np.linalg.eigvalsh(S)[:, -1]
    gate_radius = float(np.sqrt(d2_max * np.median(lam)))

    # hypotheses: two pairs with distinct sources and targets whose distances agree; the
    # first pair involves a new source when ``must_include`` is given
    n_pairs = len(PI)
    first = np.arange(n_pairs)
    if must_include is not None:
        first = first[np.isin(src_ids[PI], must_include)]
    budget = 16 * max_hypotheses
    if len(first) * n_pairs <= budget:
        p, q = (g.ravel() for g in np.meshgrid(first, np.arange(n_pairs), indexing="ij"))
    else:
        p = first[rng.integers(0, len(first), budget)]
        q = rng.integers(0, n_pairs, budget)
    ok = (PI[p] != PI[q]) & (PJ[p] != PJ[q])
    if must_include is None:
        ok &= p < q
    p, q = p[ok], q[ok]
    va = src_mean[PI[q]] - src_mean[PI[p]]
    vb = dst_mean[PJ[q]] - dst_mean[PJ[p]]
    tol = 3.0 * np.sqrt(lam[p] + lam[q])
    ok = np.abs(np.linalg.norm(va, axis=1) - np.linalg.norm(vb, axis=1)) <= tol
    ok &= np.abs(va[:, 2] - vb[:, 2]) <= tol
    ok &= np.linalg.norm(va[:, :2], axis=1) > tol  # the yaw must be defined
    p, q, va, vb = p[ok], q[ok], va[ok], vb[ok]
    cross = va[:, 0] * vb[:, 1] - va[:, 1] * vb[:, 0]
    psi = np.arctan2(cross, np.einsum("hi,hi->h", va[:, :2], vb[:, :2]))
    ok = np.abs(psi) <= max_yaw
    p, q, psi = p[ok], q[ok], psi[ok]
    if len(p) == 0:
        return None
    if len(p) > max_hypotheses:
        pick = rng.choice(len(p), max_hypotheses, replace=False)
        p, q, psi = p[pick], q[pick], psi[pick]
    R = yaw_matrix(psi)
    mid_a = 0.5 * (src_mean[PI[p]] + src_mean[PI[q]])
    mid_b = 0.5 * (dst_mean[PJ[p]] + dst_mean[PJ[q]])
    t = mid_b - np.einsum("hij,hj->hi", R, mid_a)
    anchor = np.asarray(anchor, dtype=float)
    moved = np.einsum("hij,j->hi", R, anchor) + t  # where each hypothesis puts the anchor

    # score every hypothesis: distinct sources and distinct targets within the gate
    order_i = np.argsort(PI, kind="stable")
    si = np.flatnonzero(np.r_[True, np.diff(PI[order_i]) != 0])
    order_j = np.argsort(PJ, kind="stable")
    sj = np.flatnonzero(np.r_[True, np.diff(PJ[order_j]) != 0])
    a_pairs = src_mean[PI]
    b_pairs = dst_mean[PJ]
    scores = np.zeros(len(p), dtype=np.int64)
    for lo in range(0, len(p), 256):
        hi = min(lo + 256, len(p))
        d = np.einsum("hij,pj->hpi", R[lo:hi], a_pairs) + t[lo:hi, None, :] - b_pairs[None]
        d2 = np.einsum("hpi,pij,hpj->hp", d, S_inv, d)
        inl = d2 <= d2_max
        n_i, n_j = _distinct_count(inl, order_i, si), _distinct_count(inl, order_j, sj)
        scores[lo:hi] = np.minimum(n_i, n_j)
    best = int(np.argmax(scores))
    if scores[best] < need:
        return None

    # refine on the best hypothesis' one-to-one inliers, then re-count
    def one_to_one(Rb: np.ndarray, tb: np.ndarray) -> list[int]:
        d = a_pairs @ Rb.T + tb - b_pairs
        d2 = np.einsum("pi,pij,pj->p", d, S_inv, d)
        used_i: set[int] = set()
        used_j: set[int] = set()
        chosen: list[int] = []
        for k in np.argsort(d2):
            if d2[k] > d2_max:
                break
            if PI[k] in used_i or PJ[k] in used_j:
                continue
            used_i.add(int(PI[k]))
            used_j.add(int(PJ[k]))
            chosen.append(int(k))
        return chosen

    chosen = one_to_one(R[best], t[best])
    psi_f, t_f = float(psi[best]), t[best]
    for _ in range(2):
        if len(chosen) < 2:
            break
        psi_f, t_f = fit_yaw_translation(a_pairs[chosen], b_pairs[chosen])
        if abs(psi_f) > max_yaw:
            return None
        chosen = one_to_one(yaw_matrix(psi_f), t_f)
    if len(chosen) < need:
        return None
    R_f = yaw_matrix(psi_f)
    anchor_f = R_f @ anchor + t_f
    distinct = np.linalg.norm(moved - anchor_f, axis=1) > gate_radius
    runner_up = int(scores[distinct].max()) if distinct.any() else 0
    if runner_up > len(chosen) - min_margin:
        return None
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_f, t_f
    pairs = tuple((int(src_ids[PI[k]]), int(dst_ids[PJ[k]])) for k in chosen)
    return Correction(
        transform=T,
        pairs=pairs,
        runner_up=runner_up,
        hypotheses=len(p),
        yaw=psi_f,
        displacement=float(np.linalg.norm(anchor_f - anchor)),
    )
