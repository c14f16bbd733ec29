"""The joint gate and its spatial index against brute-force references (DESIGN.md §2.1)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bpda_slam.core.gating import (
    SpatialIndex,
    euclidean_gate_radius,
    gate_threshold,
    joint_gate,
    semantic_compatibility,
)


def _random_spd(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    A = rng.normal(size=(n, 3, 3)) * scale
    return A @ np.transpose(A, (0, 2, 1)) + 0.01 * scale * np.eye(3)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_spatial_index_equals_brute_force_under_moves_and_removals(seed: int) -> None:
    rng = np.random.default_rng(seed)
    idx = SpatialIndex(slack=0.2, min_rebuild=16)
    pts = {}
    for step in range(300):
        op = rng.random()
        if op < 0.5 or not pts:
            j = len(pts) + step * 1000
            pts[j] = rng.uniform(-10, 10, 3)
            idx.set(j, pts[j])
        elif op < 0.8:
            j = rng.choice(list(pts))
            pts[j] = pts[j] + rng.normal(scale=0.3, size=3)
            idx.set(j, pts[j])
        else:
            j = rng.choice(list(pts))
            idx.remove(j)
            del pts[j]
        c = rng.uniform(-10, 10, 3)
        r = rng.uniform(0.5, 4.0)
        got = set(idx.query_ball(c, r).tolist())
        ref = {j for j, p in pts.items() if np.linalg.norm(p - c) <= r}
        assert got == ref
    assert idx.rebuilds > 0


def test_joint_gate_equals_brute_force() -> None:
    from scipy.stats import multivariate_normal

    rng = np.random.default_rng(3)
    N, K = 200, 4
    means = rng.uniform(-3, 3, (N, 3))
    covs = _random_spd(rng, N, 0.3)
    a = rng.uniform(0.1, 5.0, (N, K))
    zw = rng.uniform(-1, 1, 3)
    Rw = _random_spd(rng, 1, 0.2)[0]
    s = rng.dirichlet(np.ones(K))
    d2_max = gate_threshold(0.99)
    g = joint_gate(zw, Rw, s, means, covs, a, np.arange(N), d2_max, 0.2)
    ref = []
    for j in range(N):
        S = covs[j] + Rw
        r = zw - means[j]
        d2 = r @ np.linalg.solve(S, r)
        c = s @ (a[j] / a[j].sum())
        if d2 <= d2_max and c >= 0.2:
            ref.append((j, d2, multivariate_normal(means[j], S).logpdf(zw), c))
    assert [r[0] for r in ref] == g.indices.tolist()
    np.testing.assert_allclose(g.d2, [r[1] for r in ref])
    np.testing.assert_allclose(g.log_geometric, [r[2] for r in ref])
    np.testing.assert_allclose(g.semantic, [r[3] for r in ref])


def test_euclidean_radius_contains_every_gated_landmark() -> None:
    rng = np.random.default_rng(5)
    N = 2000
    means = rng.uniform(-6, 6, (N, 3))
    covs = _random_spd(rng, N, 0.4)
    a = np.ones((N, 2))
    zw, Rw = np.zeros(3), _random_spd(rng, 1, 0.3)[0]
    d2_max = gate_threshold(0.99)
    full = joint_gate(zw, Rw, np.array([0.5, 0.5]), means, covs, a, np.arange(N), d2_max, 0.0)
    r = euclidean_gate_radius(
        d2_max, float(np.linalg.eigvalsh(covs).max()), float(np.linalg.eigvalsh(Rw)[-1])
    )
    inside = set(np.flatnonzero(np.linalg.norm(means - zw, axis=1) <= r).tolist())
    assert set(full.indices.tolist()) <= inside
    assert len(full.indices) > 0


def test_semantic_compatibility_with_confusion() -> None:
    pi = np.array([[0.9, 0.1], [0.2, 0.8]])
    s = np.array([0.3, 0.7])
    np.testing.assert_allclose(semantic_compatibility(s, pi), pi @ s)
    C = np.array([[0.7, 0.3], [0.1, 0.9]])  # C[true, predicted]
    np.testing.assert_allclose(semantic_compatibility(s, pi, C), pi @ C[:, 1])


def test_batch_gate_equals_per_detection_gate() -> None:
    from bpda_slam.core.gating import joint_gate_batch

    rng = np.random.default_rng(11)
    N, K, D = 300, 5, 12
    means = rng.uniform(-4, 4, (N, 3))
    covs = _random_spd(rng, N, 0.3)
    a = rng.uniform(0.1, 5.0, (N, K))
    zw = rng.uniform(-4, 4, (D, 3))
    Rw = _random_spd(rng, D, 0.2)
    s = rng.dirichlet(np.ones(K), size=D)
    cands = [rng.choice(N, size=rng.integers(0, 40), replace=False) for _ in range(D)]
    C = rng.dirichlet(np.ones(K), size=K)
    for conf in (None, C):
        batch = joint_gate_batch(zw, Rw, s, cands, means, covs, a, 11.3, 0.1, conf)
        for d in range(D):
            one = joint_gate(zw[d], Rw[d], s[d], means, covs, a, cands[d], 11.3, 0.1, conf)
            assert batch[d].indices.tolist() == one.indices.tolist()
            np.testing.assert_allclose(batch[d].d2, one.d2)
            np.testing.assert_allclose(batch[d].log_geometric, one.log_geometric)
            np.testing.assert_allclose(batch[d].semantic, one.semantic)


def test_query_ball_many_is_a_superset_within_slack() -> None:
    rng = np.random.default_rng(2)
    idx = SpatialIndex(slack=0.2, min_rebuild=8)
    pts = rng.uniform(-10, 10, (500, 3))
    for j, p in enumerate(pts):
        idx.set(j, p)
    centers = rng.uniform(-10, 10, (20, 3))
    radii = rng.uniform(0.5, 3.0, 20)
    got = idx.query_ball_many(centers, radii)
    for c, r, g in zip(centers, radii, got, strict=True):
        d = np.linalg.norm(pts - c, axis=1)
        assert set(np.flatnonzero(d <= r)) <= set(g.tolist())
        assert np.all(d[g] <= r + 0.2 + 1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_query_ball_many_with_pending_moves_and_removals(seed: int) -> None:
    """With points moved since the last rebuild (pending, and still in the tree at their
    old place) and removed ones: per center, sorted unique active ids, every active point
    within the radius, none that has not moved beyond radius + slack (a moved one may come
    from its old place in the tree: the exact gate follows)."""
    rng = np.random.default_rng(seed)
    idx = SpatialIndex(slack=0.3, min_rebuild=10_000, rebuild_fraction=1.0)
    pts = rng.uniform(-8, 8, (300, 3))
    idx.set_many(np.arange(300), pts)
    idx.rebuild()
    moved = rng.choice(300, 60, replace=False)
    pts[moved] += rng.normal(0.0, 1.0, (60, 3))
    idx.set_many(moved, pts[moved])
    removed = set(rng.choice(300, 30, replace=False).tolist())
    for j in removed:
        idx.remove(j)
    assert idx._pending and idx._tree is not None
    centers = rng.uniform(-8, 8, (25, 3))
    radii = rng.uniform(0.5, 4.0, 25)
    got = idx.query_ball_many(centers, radii)
    active = np.array([j not in removed for j in range(300)])
    for c, r, g in zip(centers, radii, got, strict=True):
        assert np.array_equal(g, np.unique(g))
        assert not (set(g.tolist()) & removed)
        d = np.linalg.norm(pts - c, axis=1)
        assert set(np.flatnonzero((d <= r) & active).tolist()) <= set(g.tolist())
        still = np.array([j not in idx._pending for j in g.tolist()], dtype=bool)
        assert np.all(d[g][still] <= r + 0.3 + 1e-9)
    assert idx.query_ball_many(np.zeros((0, 3)), np.zeros(0)) == []
