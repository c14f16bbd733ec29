"""Semantic Gaussians: closed-form update equals batch fusion; confirmation (DESIGN §2.6-2.7)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from bpda_slam.core.landmarks import CONFIRMED, DISCARDED, TENTATIVE, LandmarkMap
from bpda_slam.core.types import SensorModel


def _spd(rng: np.random.Generator) -> np.ndarray:
    A = rng.normal(size=(3, 3)) * 0.3
    return A @ A.T + 0.01 * np.eye(3)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 12))
def test_information_update_equals_batch_fusion(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    K = 3
    m = LandmarkMap(K, a0=0.5, min_observations=3, tentative_timeout=10)
    zs = rng.normal(size=(n + 1, 3))
    Rs = [_spd(rng) for _ in range(n + 1)]
    ss = rng.dirichlet(np.ones(K), size=n + 1)
    ws = np.append(1.0, rng.uniform(0.05, 1.0, n))
    j = m.birth(zs[0], Rs[0], ss[0], 0, 0)
    for i in range(1, n + 1):
        m.update(j, zs[i], np.linalg.inv(Rs[i]), ss[i], float(ws[i]), i, 0)
        if i % 3 == 0:
            m.flush()
    m.flush()
    info = sum(w * np.linalg.inv(R) for w, R in zip(ws, Rs, strict=True))
    mean = np.linalg.solve(
        info, sum(w * np.linalg.inv(R) @ z for w, R, z in zip(ws, Rs, zs, strict=True))
    )
    np.testing.assert_allclose(m.mean[j], mean, atol=1e-9)
    np.testing.assert_allclose(m.cov[j], np.linalg.inv(info), atol=1e-9)
    np.testing.assert_allclose(m.a[j], 0.5 + (ws[:, None] * ss).sum(0))
    assert np.isclose(m.n[j], ws.sum())


def test_confirmation_and_timeout_with_visibility() -> None:
    m = LandmarkMap(2, a0=0.5, min_observations=3, tentative_timeout=2)
    s = np.array([1.0, 0.0])
    R = 0.01 * np.eye(3)
    seen = m.birth(np.array([2.0, 0, 0]), R, s, 0, 0)
    behind = m.birth(np.array([-2.0, 0, 0]), R, s, 0, 1)
    assert m.status[seen] == TENTATIVE
    sensor = SensorModel(max_range=5.0, horizontal_fov_deg=90.0)
    T = np.eye(4)
    expired = []
    for f in range(1, 5):
        expired += m.age_tentative(f, T, sensor)
    assert expired and set(expired) == {seen}  # the one behind the robot is never visible
    for e in set(expired):
        m.discard(e)
    assert m.status[seen] == DISCARDED and m.status[behind] == TENTATIVE
    assert len(m.index.query_ball(np.array([2.0, 0, 0]), 0.5)) == 0
    m.update(behind, np.array([-2.0, 0, 0]), np.linalg.inv(R), s, 1.0, 5, 0)
    m.update(behind, np.array([-2.0, 0, 0]), np.linalg.inv(R), s, 1.0, 6, 0)
    assert m.confirm_ready() == [behind] and m.status[behind] == CONFIRMED


def _poisson_binomial_at_least(ws: list[float], m: int) -> float:
    """P(sum of independent Bernoulli(w) >= m), by enumerating every outcome."""
    import itertools

    total = 0.0
    for bits in itertools.product((0, 1), repeat=len(ws)):
        if sum(bits) >= m:
            total += float(np.prod([w if b else 1 - w for w, b in zip(ws, bits, strict=True)]))
    return total


def test_three_sightings_with_weights_below_one_confirm() -> None:
    """A soft count of 2.98 from three sightings is three observations (DESIGN.md §2.7 as
    :meth:`LandmarkMap.reached_min_observations` reads it); a timeout no longer discards it."""
    s, R = np.array([1.0]), 0.01 * np.eye(3)
    soft = LandmarkMap(1, a0=0.5, min_observations=3, tentative_timeout=1, confirm_probability=1)
    j = soft.birth(np.zeros(3), R, s, 0, 0)
    for f in (1, 2):
        soft.update(j, np.zeros(3), np.linalg.inv(R), s, 0.99, f, 0)
    assert not soft.reached_min_observations(j)  # the soft count alone: 2.98 < 3
    assert soft.age_tentative(5, np.eye(4), None) == []
    assert soft.age_tentative(6, np.eye(4), None) == [j]  # discarded after its timeout

    m = LandmarkMap(1, a0=0.5, min_observations=3, tentative_timeout=1, confirm_probability=0.9)
    j = m.birth(np.zeros(3), R, s, 0, 0)
    for f in (1, 2):
        m.update(j, np.zeros(3), np.linalg.inv(R), s, 0.99, f, 0)
    assert m.n[j] < 3 and m.reached_min_observations(j)  # P(N >= 3) = 0.98
    assert m.age_tentative(5, np.eye(4), None) == [] or m.confirm_ready() == [j]
    assert m.confirm_ready() == [j] and m.status[j] == CONFIRMED
    # two sightings cannot make three, whatever the weights; 0.9 and 0.9 are P = 0.81 < 0.9
    k = m.birth(np.ones(3), R, s, 3, 0)
    m.update(k, np.ones(3), np.linalg.inv(R), s, 1.0, 4, 0)
    assert not m.reached_min_observations(k)
    k = m.birth(2 * np.ones(3), R, s, 3, 0)
    for f in (4, 5):
        m.update(k, 2 * np.ones(3), np.linalg.inv(R), s, 0.9, f, 0)
    assert not m.reached_min_observations(k)


@settings(max_examples=80, deadline=None)
@given(
    ws=st.lists(st.floats(0.05, 1.0), min_size=0, max_size=7),
    m_obs=st.sampled_from([2, 3, 4]),
    q=st.sampled_from([0.5, 0.8, 0.95]),
)
def test_reached_min_observations_by_brute_force(ws: list[float], m_obs: int, q: float) -> None:
    """Reached iff the mean count reached ``m`` or P(N >= m) >= confirm_probability."""
    m = LandmarkMap(1, 0.5, min_observations=m_obs, tentative_timeout=10, confirm_probability=q)
    s, R = np.array([1.0]), 0.01 * np.eye(3)
    j = m.birth(np.zeros(3), R, s, 0, 0)
    for f, w in enumerate(ws, start=1):
        m.update(j, np.zeros(3), np.linalg.inv(R), s, w, f, 0)
    p = _poisson_binomial_at_least(ws, m_obs - 1)  # the birth is one sure observation
    expected = 1 + sum(ws) >= m_obs - 1e-9 or p >= q
    if abs(p - q) > 1e-9:
        assert m.reached_min_observations(j) == expected


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n1=st.integers(1, 6), n2=st.integers(1, 6))
def test_merge_equals_one_landmark_built_from_both(seed: int, n1: int, n2: int) -> None:
    """Folding landmark B into A gives the landmark that all of A's and B's detections would
    have built (information form, Dirichlet counts with a0 once, soft counts)."""
    rng = np.random.default_rng(seed)
    K = 3
    m = LandmarkMap(K, a0=0.5, min_observations=3, tentative_timeout=10)
    ref = LandmarkMap(K, a0=0.5, min_observations=3, tentative_timeout=10)
    dets = [
        (rng.normal(size=3), _spd(rng), rng.dirichlet(np.ones(K)), float(rng.uniform(0.05, 1)))
        for _ in range(n1 + n2)
    ]
    a = m.birth(dets[0][0], dets[0][1], dets[0][2], 0, 0)
    b = m.birth(dets[n1][0], dets[n1][1], dets[n1][2], 1, 0)
    r = ref.birth(dets[0][0], dets[0][1], dets[0][2], 0, 0)
    for i, (z, R, s, w) in enumerate(dets):
        if i not in (0, n1):
            m.update(a if i < n1 else b, z, np.linalg.inv(R), s, w, i, 1)
        if i != 0:
            ww = 1.0 if i == n1 else w
            ref.update(r, z, np.linalg.inv(R), s, ww, i, 1)
    m.flush()
    ref.flush()
    m.merge(b, a)
    m.flush()
    assert m.status[b] == DISCARDED and not m.is_active(b)
    assert b not in set(m.index.query_ball(m.mean[a], 1e9).tolist())
    np.testing.assert_allclose(m.mean[a], ref.mean[r], atol=1e-9)
    np.testing.assert_allclose(m.cov[a], ref.cov[r], atol=1e-9)
    np.testing.assert_allclose(m.a[a], ref.a[r], atol=1e-12)
    assert np.isclose(m.n[a], ref.n[r])
    assert (m.status[a] == CONFIRMED) == ref.reached_min_observations(r)
    assert len(m.detections[a]) == n1 + n2
