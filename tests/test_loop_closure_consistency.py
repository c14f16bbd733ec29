"""core/closure_consistency.py (docs/loop-closure.md, "Acceptance"): the maximum clique, the
pairwise-consistency graph, the drift track, and the verdicts of the closure test."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bpda_slam.core.closure_consistency import (
    ClosureQuery,
    DriftTrack,
    Outcome,
    assess_closure,
    consistency_graph,
    correction_d2,
    max_clique,
)
from bpda_slam.core.gating import gate_threshold
from bpda_slam.core.geometry import T_planar
from bpda_slam.core.revisit import yaw_matrix

D2 = gate_threshold(0.99)


def _brute_force_clique(adj: np.ndarray) -> int:
    n = len(adj)
    for k in range(n, 0, -1):
        for sub in itertools.combinations(range(n), k):
            if all(adj[a, b] for a, b in itertools.combinations(sub, 2)):
                return k
    return 0


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 11), p=st.floats(0.1, 0.9), seed=st.integers(0, 10_000))
def test_max_clique_is_a_maximum_clique(n: int, p: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    upper = np.triu(rng.random((n, n)) < p, 1)
    adj = upper | upper.T
    clique, exact = max_clique(adj)
    assert exact
    assert all(adj[a, b] for a, b in itertools.combinations(clique, 2))
    assert len(clique) == _brute_force_clique(adj)


def test_max_clique_reports_an_exhausted_budget() -> None:
    rng = np.random.default_rng(0)
    upper = np.triu(rng.random((120, 120)) < 0.5, 1)
    adj = upper | upper.T
    clique, exact = max_clique(adj, budget=100)
    assert not exact
    assert all(adj[a, b] for a, b in itertools.combinations(clique, 2))


def _cov(n: int, s: float = 0.05) -> np.ndarray:
    return np.tile(s**2 * np.eye(3), (n, 1, 1))


@pytest.mark.parametrize("psi", [-0.3, 0.0, 0.2])
def test_true_pairs_are_consistent_and_a_wrong_pair_is_not(psi: float) -> None:
    """Distances are invariant under a yaw + translation: the true pairs form a clique; a
    pair that joins a source to a target 2 m off is consistent with none of them."""
    rng = np.random.default_rng(1)
    src = rng.uniform(0, 20, (8, 3)) * [1, 1, 0.1]
    dst = src @ yaw_matrix(psi).T + [3.0, -1.0, 0.0]
    dst = np.vstack([dst, dst[0] + [2.0, 0.0, 0.0]])
    PI = np.r_[np.arange(8), 1]
    PJ = np.r_[np.arange(8), 8]
    adj = consistency_graph(src, _cov(8), dst, _cov(9), PI, PJ, d2_max=D2, slack=0.0)
    assert adj[:8, :8].sum() == 8 * 7
    assert not adj[8, :8].any()  # (1, 8) shares source 1 and is 2 m off for the rest
    clique, _ = max_clique(adj)
    assert clique == list(range(8))


def test_drift_track_grows_along_the_path_and_rescales_exactly() -> None:
    Q = np.diag([1e-6, 1e-6, 1e-4, 1e-3, 1e-3, 1e-6])
    track = DriftTrack(capacity=4)  # forces the buffers to grow
    T = np.eye(4)
    for t in range(50):
        track.push(t, T, None if t == 0 else Q)
        T = T @ T_planar(0.5, 0.0, 0.0)
    T_now = T @ np.linalg.inv(T_planar(0.5, 0.0, 0.0))
    P = track.relative_world(np.array([0, 25, 49]), T_now)
    assert P[2].max() == pytest.approx(0.0, abs=1e-15)
    assert P[0][2, 2] == pytest.approx(49 * 1e-4)
    # lateral: heading errors along 24.5 m of straight line reach the end
    assert P[0][4, 4] > P[1][4, 4] > 49 * 1e-3
    track.rescale(4.0, 9.0)
    P2 = track.relative_world(np.array([0]), T_now)[0]
    ref = DriftTrack()
    T = np.eye(4)
    Q2 = Q.copy()
    Q2[:3, :3] *= 4.0
    Q2[3:, 3:] *= 9.0
    for t in range(50):
        ref.push(t, T, None if t == 0 else Q2)
        T = T @ T_planar(0.5, 0.0, 0.0)
    np.testing.assert_allclose(P2, ref.relative_world(np.array([0]), T_now)[0], rtol=1e-10)


def test_correction_d2_is_zero_for_no_correction_and_grows_with_it() -> None:
    P = np.diag([1e-6, 1e-6, 1e-4, 0.25, 0.25, 0.01])
    o = np.array([10.0, 5.0, 0.0])
    assert correction_d2(0.0, np.zeros(3), o, P) == pytest.approx(0.0)
    assert correction_d2(0.0, np.array([1.0, 0.0, 0.0]), o, P) == pytest.approx(4.0)
    assert correction_d2(0.0, np.array([3.0, 0.0, 0.0]), o, P) == pytest.approx(36.0)


def _place(rng: np.random.Generator, step: float = 4.0) -> np.ndarray:
    """A jittered grid of one class, 10 x 7."""
    gx, gy = np.meshgrid(np.arange(10) * step, np.arange(7) * step)
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, 0.5)])
    pts[:, :2] += rng.normal(0, 0.02, (len(pts), 2))  # within the landmarks' noise
    return pts


def _assess(src, dst, sigma_m: float, **kw):
    """assess_closure with a drift of ``sigma_m`` (m, per axis) since frame 0."""
    track = DriftTrack()
    track.push(0, np.eye(4), None)
    track.push(1, np.eye(4), np.diag([1e-8, 1e-8, 1e-8, sigma_m**2, sigma_m**2, 1e-4]))
    args = dict(
        d2_max=D2,
        semantic_gate=0.05,
        slack=0.0,
        max_yaw=0.5,
        min_inliers=5,
        min_inlier_fraction=0.0,
        min_margin=2,
    )
    args.update(kw)
    T = np.eye(4)
    T[:3, 3] = src.mean(axis=0)
    query = ClosureQuery(
        src_ids=np.arange(100, 100 + len(src)),
        src_mean=src,
        src_cov=_cov(len(src), 0.03),
        src_pi=np.ones((len(src), 1)),
        dst_ids=np.arange(len(dst)),
        dst_mean=dst,
        dst_cov=_cov(len(dst), 0.03),
        dst_pi=np.ones((len(dst), 1)),
        dst_since=np.zeros(len(dst), dtype=np.int64),
        drift=track,
        T_world_body=T,
    )
    return assess_closure(query, **args)


@pytest.mark.parametrize("seed", range(5))
def test_a_grid_revisit_within_the_drift_is_accepted(seed: int) -> None:
    rng = np.random.default_rng(seed)
    old = _place(rng)
    shift = np.array([0.8, -0.5, 0.0])  # about 2 sigma of a 0.4 m drift
    seen = np.array([r * 10 + c for r in (2, 3, 4) for c in (3, 4, 5, 6)])  # the middle
    src = old[seen] - shift + rng.normal(0, 0.03, (len(seen), 3))
    res = _assess(src, old, 0.4)
    assert res is not None and res.outcome is Outcome.ACCEPTED, res
    assert set(res.pairs) == {(100 + k, int(j)) for k, j in enumerate(seen)}
    np.testing.assert_allclose(res.transform[:3, 3], shift, atol=0.1)


@pytest.mark.parametrize("seed", range(5))
def test_a_grid_revisit_with_more_drift_than_a_grid_step_is_deferred(seed: int) -> None:
    """With 3 m of drift uncertainty every shift by a 4 m grid step is as plausible: two
    distinct consistent cliques of comparable size, no closure."""
    rng = np.random.default_rng(seed)
    old = _place(rng)
    shift = np.array([0.8, -0.5, 0.0])
    seen = np.array([r * 10 + c for r in (2, 3, 4) for c in (3, 4, 5, 6)])  # the middle
    src = old[seen] - shift + rng.normal(0, 0.03, (len(seen), 3))
    res = _assess(src, old, 3.0)
    assert res is not None and res.outcome is Outcome.AMBIGUOUS, res
    assert res.runner_up > res.clique - 2


def test_a_correction_beyond_the_drift_is_implausible() -> None:
    """The place found 6 m from where a 0.3 m drift allows: consistent, but refused."""
    rng = np.random.default_rng(7)
    old = rng.uniform(0, 30, (40, 3)) * [1, 1, 0.05]
    src = old[:10] - [6.0, 0.0, 0.0] + rng.normal(0, 0.02, (10, 3))
    loose = _assess(src, old, 3.0)
    assert loose is not None and loose.outcome is Outcome.ACCEPTED
    # pairs 6 m off are not even candidates under 0.3 m of drift
    assert _assess(src, old, 0.3) is None
