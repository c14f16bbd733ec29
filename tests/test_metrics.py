"""Tests of ``bpda_slam.core.metrics`` (DESIGN.md §5).

Hand-made cases with known answers, property tests, and a cross-check of ATE and RPE against
evo (a development-only dependency, used here and nowhere in ``core``).
"""

from __future__ import annotations

import copy
import itertools
import json
import time
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from bpda_slam.core.geometry import T_planar, make_T
from bpda_slam.core.metrics import (
    METRIC_KEYS,
    LandmarkScores,
    MetricsError,
    adjusted_rand_index,
    align_se3,
    association_accuracy,
    association_ari,
    ate_rmse,
    evaluate,
    landmark_scores,
    match_landmarks,
    percentiles,
    rpe_trans_rmse,
)

# --------------------------------------------------------------------------------------------
# helpers


def random_trajectory(rng: np.random.Generator, n: int, planar: bool = False) -> np.ndarray:
    """(n, 4, 4) poses: a random walk with random orientations (or planar, z = 0)."""
    if planar:
        xy = np.cumsum(rng.normal(0.0, 1.0, (n, 2)), axis=0)
        theta = rng.uniform(-np.pi, np.pi, n)
        return np.stack([T_planar(x, y, th) for (x, y), th in zip(xy, theta, strict=True)])
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(0.0, 1.0, (n, 3)), axis=0)
    return T


def perturb(rng: np.random.Generator, T: np.ndarray, sigma_t: float, sigma_r: float) -> np.ndarray:
    """Each pose moved by a random rotation (radians) and translation (metres)."""
    out = T.copy()
    n = T.shape[0]
    dR = Rotation.from_rotvec(rng.normal(0.0, sigma_r, (n, 3))).as_matrix()
    out[:, :3, :3] = T[:, :3, :3] @ dR
    out[:, :3, 3] += rng.normal(0.0, sigma_t, (n, 3))
    return out


def apply_world(X: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Left-multiply every pose by the rigid transform ``X``."""
    return np.einsum("ij,njk->nik", X, T)


def straight_line(n: int, step: float) -> np.ndarray:
    return np.stack([make_T(np.eye(3), np.array([step * k, 0.0, 0.0])) for k in range(n)])


# --------------------------------------------------------------------------------------------
# trajectory: known answers


def test_constant_offset_unaligned_one_aligned_zero() -> None:
    rng = np.random.default_rng(0)
    gt = random_trajectory(rng, 40)
    est = gt.copy()
    est[:, :3, 3] += np.array([0.6, 0.0, 0.8])  # |offset| = 1 m
    assert ate_rmse(est, gt, align=False) == pytest.approx(1.0, abs=1e-12)
    assert ate_rmse(est, gt, align=True) == pytest.approx(0.0, abs=1e-9)


def test_rotated_trajectory_is_aligned_exactly() -> None:
    rng = np.random.default_rng(1)
    gt = random_trajectory(rng, 30)
    X = make_T(Rotation.from_euler("zyx", [40, -20, 10], degrees=True).as_matrix(), [3, -1, 2])
    est = apply_world(X, gt)
    assert ate_rmse(est, gt, align=False) > 1.0
    assert ate_rmse(est, gt, align=True) == pytest.approx(0.0, abs=1e-9)
    R, t = align_se3(est[:, :3, 3], gt[:, :3, 3])
    X_inv = np.linalg.inv(X)
    np.testing.assert_allclose(R, X_inv[:3, :3], atol=1e-9)
    np.testing.assert_allclose(t, X_inv[:3, 3], atol=1e-9)


def test_planar_trajectory_aligns_with_a_proper_rotation() -> None:
    rng = np.random.default_rng(2)
    gt = random_trajectory(rng, 25, planar=True)
    est = apply_world(T_planar(5.0, -2.0, 1.2), gt)
    R, _ = align_se3(est[:, :3, 3], gt[:, :3, 3])
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert ate_rmse(est, gt, align=True) == pytest.approx(0.0, abs=1e-9)


def test_align_is_never_a_reflection() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(20, 3))
    y = x * np.array([1.0, 1.0, -1.0])  # mirror image: the best rotation is not the reflection
    R, _ = align_se3(x, y)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_align_degenerate_inputs_still_minimise() -> None:
    one_est, one_gt = np.array([[1.0, 2.0, 3.0]]), np.array([[4.0, 0.0, -1.0]])
    R, t = align_se3(one_est, one_gt)
    np.testing.assert_allclose(one_est @ R.T + t, one_gt, atol=1e-12)
    est = straight_line(10, 1.0)
    gt = apply_world(make_T(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1, 1, 0]), est)
    assert ate_rmse(est, gt, align=True) == pytest.approx(0.0, abs=1e-9)  # collinear


def test_rpe_known_values() -> None:
    gt = straight_line(11, 1.0)
    est = straight_line(11, 1.5)  # every step 0.5 m too long
    assert rpe_trans_rmse(est, gt) == pytest.approx(0.5)
    assert rpe_trans_rmse(est, gt, delta=2) == pytest.approx(1.0)
    assert rpe_trans_rmse(est, gt, delta=10) == pytest.approx(5.0)


def test_rpe_ignores_a_rigid_world_transform() -> None:
    rng = np.random.default_rng(4)
    gt = random_trajectory(rng, 20)
    X = make_T(Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix(), [10, -4, 2])
    assert rpe_trans_rmse(apply_world(X, gt), gt, delta=3) == pytest.approx(0.0, abs=1e-9)


def test_trajectory_input_errors() -> None:
    gt = straight_line(5, 1.0)
    assert issubclass(MetricsError, ValueError)
    with pytest.raises(MetricsError, match="same number of poses"):
        ate_rmse(gt[:4], gt, align=False)
    with pytest.raises(MetricsError, match="same number of poses"):
        rpe_trans_rmse(gt, gt[:3])
    with pytest.raises(MetricsError, match=r"\(N, 4, 4\)"):
        ate_rmse(gt[:, :3, :], gt, align=True)
    with pytest.raises(MetricsError, match="empty"):
        ate_rmse(gt[:0], gt[:0], align=False)
    bad = gt.copy()
    bad[2, 0, 3] = np.nan
    with pytest.raises(MetricsError, match="pose 2"):
        ate_rmse(bad, gt, align=False)
    with pytest.raises(MetricsError, match="no pair"):
        rpe_trans_rmse(gt, gt, delta=5)
    with pytest.raises(MetricsError, match="positive integer"):
        rpe_trans_rmse(gt, gt, delta=0)
    with pytest.raises(MetricsError, match="same shape"):
        align_se3(np.zeros((3, 3)), np.zeros((4, 3)))


# --------------------------------------------------------------------------------------------
# trajectory: agreement with evo


def _evo_values(est: np.ndarray, gt: np.ndarray, delta: int) -> tuple[float, float, float]:
    from evo.core import metrics as evo_metrics
    from evo.core.trajectory import PosePath3D

    relation = evo_metrics.PoseRelation.translation_part
    rmse = evo_metrics.StatisticsType.rmse
    ref = PosePath3D(poses_se3=list(gt))
    traj = PosePath3D(poses_se3=list(est))

    ape = evo_metrics.APE(relation)
    ape.process_data((ref, traj))
    unaligned = ape.get_statistic(rmse)

    aligned_traj = copy.deepcopy(traj)
    aligned_traj.align(ref, correct_scale=False)
    ape_aligned = evo_metrics.APE(relation)
    ape_aligned.process_data((ref, aligned_traj))
    aligned = ape_aligned.get_statistic(rmse)

    rpe = evo_metrics.RPE(relation, delta=delta, delta_unit=evo_metrics.Unit.frames, all_pairs=True)
    rpe.process_data((ref, traj))
    return unaligned, aligned, rpe.get_statistic(rmse)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(4, 80),
    delta=st.sampled_from([1, 2, 3, 7]),
    planar=st.booleans(),
    sigma_t=st.floats(0.0, 2.0),
    sigma_r=st.floats(0.0, 0.5),
)
def test_ate_and_rpe_match_evo(
    seed: int, n: int, delta: int, planar: bool, sigma_t: float, sigma_r: float
) -> None:
    rng = np.random.default_rng(seed)
    gt = random_trajectory(rng, n, planar=planar)
    X = make_T(Rotation.random(random_state=seed % (2**31)).as_matrix(), rng.normal(0, 3, 3))
    est = apply_world(X, perturb(rng, gt, sigma_t, sigma_r))
    delta = min(delta, n - 1)
    unaligned, aligned, rpe = _evo_values(est, gt, delta)
    assert ate_rmse(est, gt, align=False) == pytest.approx(unaligned, abs=1e-6)
    assert ate_rmse(est, gt, align=True) == pytest.approx(aligned, abs=1e-6)
    assert rpe_trans_rmse(est, gt, delta=delta) == pytest.approx(rpe, abs=1e-6)


# --------------------------------------------------------------------------------------------
# landmark matching and scores


def test_duplicate_landmark_counted_once() -> None:
    gt = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    est = np.array([[0.1, 0.0, 0.0], [-0.3, 0.0, 0.0], [10.0, 0.0, 0.2], [50.0, 0.0, 0.0]])
    s = landmark_scores(est, gt, radius=1.0)
    assert set(s.matches) == {(0, 0), (2, 1)}  # the nearer of the two copies wins
    assert s.duplicates == 1  # the far-away estimate (no gt within radius) is no duplicate
    assert s.precision == pytest.approx(2 / 4)
    assert s.recall == pytest.approx(1.0)
    assert s.f1 == pytest.approx(2 * 2 / (4 + 2))
    assert s.position_error == pytest.approx((0.1 + 0.2) / 2)


def test_matching_maximises_the_number_of_pairs_first() -> None:
    # A is nearest to gt0, but giving gt0 to A leaves B without a partner.
    gt = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    est = np.array([[0.1, 0, 0], [-0.9, 0, 0]])  # A, B
    assert match_landmarks(est, gt, radius=1.0) == [(0, 1), (1, 0)]


def test_matching_minimises_total_distance() -> None:
    gt = np.array([[0.1, 0, 0], [0.9, 0, 0]])
    est = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    assert match_landmarks(est, gt, radius=1.0) == [(0, 0), (1, 1)]


def test_radius_is_inclusive_and_exclusive_beyond() -> None:
    gt = np.array([[0.0, 0, 0]])
    assert match_landmarks(np.array([[0.5, 0, 0]]), gt, radius=0.5) == [(0, 0)]
    assert match_landmarks(np.array([[0.5000001, 0, 0]]), gt, radius=0.5) == []


def test_class_aware_matching_and_class_accuracy() -> None:
    gt = np.array([[0.0, 0, 0], [5.0, 0, 0], [10.0, 0, 0]])
    gt_class = np.array([0, 1, 2])
    est = gt + 0.1
    est_class = np.array([0, 1, 0])  # the third has the wrong class
    assert match_landmarks(est, gt, 1.0, est_class, gt_class) == [(0, 0), (1, 1)]
    s = landmark_scores(est, gt, 1.0, est_class, gt_class)
    assert len(s.matches) == 3
    assert s.class_accuracy == pytest.approx(2 / 3)
    assert s.f1 == pytest.approx(1.0)
    assert s.f1_class_aware == pytest.approx(2 * 2 / 6)
    plain = landmark_scores(est, gt, 1.0)
    assert plain.class_accuracy is None and plain.f1_class_aware is None


def test_class_aware_matching_can_pick_a_farther_partner() -> None:
    gt = np.array([[0.0, 0, 0], [0.6, 0, 0]])
    est = np.array([[0.1, 0, 0]])
    assert match_landmarks(est, gt, 1.0) == [(0, 0)]
    assert match_landmarks(est, gt, 1.0, np.array(["chair"]), np.array(["table", "chair"])) == [
        (0, 1)
    ]


def test_no_landmarks_edge_cases() -> None:
    empty = np.zeros((0, 3))
    some = np.array([[0.0, 0, 0], [3.0, 0, 0]])
    assert match_landmarks(empty, some, 1.0) == []
    assert match_landmarks(some, empty, 1.0) == []
    assert match_landmarks(empty, empty, 1.0) == []

    no_est = landmark_scores(empty, some, 1.0, np.array([], dtype=int), np.array([0, 1]))
    assert (no_est.precision, no_est.recall, no_est.f1) == (None, 0.0, 0.0)
    assert no_est.position_error is None and no_est.class_accuracy is None
    assert no_est.f1_class_aware == 0.0
    assert no_est.duplicates == 0

    no_gt = landmark_scores(some, empty, 1.0)
    assert (no_gt.precision, no_gt.recall, no_gt.f1) == (0.0, None, 0.0)
    assert no_gt.duplicates == 0

    neither = landmark_scores(empty, empty, 1.0)
    assert (neither.precision, neither.recall, neither.f1) == (None, None, None)
    assert isinstance(neither, LandmarkScores)


def test_landmark_input_errors() -> None:
    pts = np.zeros((2, 3))
    with pytest.raises(MetricsError, match="radius"):
        match_landmarks(pts, pts, 0.0)
    with pytest.raises(MetricsError, match="radius"):
        match_landmarks(pts, pts, float("nan"))
    with pytest.raises(MetricsError, match=r"\(N, 3\)"):
        match_landmarks(np.zeros((2, 2)), pts, 1.0)
    with pytest.raises(MetricsError, match="est_class"):
        match_landmarks(pts, pts, 1.0, np.array([0]), np.array([0, 1]))
    with pytest.raises(MetricsError, match="NaN"):
        match_landmarks(np.array([[0.0, np.nan, 0.0]]), pts, 1.0)


def _brute_force_matching(
    est: np.ndarray, gt: np.ndarray, radius: float, allowed_class: np.ndarray | None
) -> tuple[int, float]:
    """The textbook formulation: dense Hungarian, forbidden cells at a large cost, filtered."""
    dist = np.linalg.norm(est[:, None, :] - gt[None, :, :], axis=2)
    allowed = dist <= radius
    if allowed_class is not None:
        allowed &= allowed_class
    cost = np.where(allowed, dist, 1e6)
    r, c = linear_sum_assignment(cost)
    ok = allowed[r, c]
    return int(ok.sum()), float(dist[r[ok], c[ok]].sum())


@settings(max_examples=300, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    m=st.integers(0, 25),
    g=st.integers(0, 25),
    box=st.floats(0.5, 6.0),
    n_classes=st.integers(0, 3),
)
def test_matching_properties(seed: int, m: int, g: int, box: float, n_classes: int) -> None:
    rng = np.random.default_rng(seed)
    est = rng.uniform(0.0, box, (m, 3))
    gt = rng.uniform(0.0, box, (g, 3))
    radius = 1.0
    est_c = gt_c = allowed_class = None
    if n_classes:
        est_c = rng.integers(0, n_classes, m)
        gt_c = rng.integers(0, n_classes, g)
        allowed_class = est_c[:, None] == gt_c[None, :]
    pairs = match_landmarks(est, gt, radius, est_c, gt_c)
    rows = [a for a, _ in pairs]
    cols = [b for _, b in pairs]
    assert len(set(rows)) == len(rows) and len(set(cols)) == len(cols)  # one-to-one
    assert rows == sorted(rows)
    for a, b in pairs:
        assert np.linalg.norm(est[a] - gt[b]) <= radius
        if n_classes:
            assert est_c[a] == gt_c[b]
    if m and g:
        count, total = _brute_force_matching(est, gt, radius, allowed_class)
        assert len(pairs) == count
        got = sum(float(np.linalg.norm(est[a] - gt[b])) for a, b in pairs)
        assert got == pytest.approx(total, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), m=st.integers(0, 30), g=st.integers(0, 30))
def test_duplicates_definition(seed: int, m: int, g: int) -> None:
    rng = np.random.default_rng(seed)
    est = rng.uniform(0.0, 5.0, (m, 3))
    gt = rng.uniform(0.0, 5.0, (g, 3))
    s = landmark_scores(est, gt, 1.0)
    matched_est = {a for a, _ in s.matches}
    matched_gt = {b for _, b in s.matches}
    expected = 0
    for a in range(m):
        if a in matched_est or g == 0:
            continue
        d = np.linalg.norm(gt - est[a], axis=1)
        b = int(np.argmin(d))
        expected += int(d[b] <= 1.0 and b in matched_gt)
    assert s.duplicates == expected
    assert s.duplicates <= m - len(s.matches)


def test_matching_100k_landmarks_is_fast() -> None:
    rng = np.random.default_rng(7)
    g = 100_000
    gt = rng.uniform([0.0, 0.0, 0.0], [1000.0, 1000.0, 10.0], (g, 3))
    est = np.vstack(
        [
            gt[:95_000] + rng.normal(0.0, 0.3, (95_000, 3)),  # 5 % of objects missed
            gt[:5_000] + rng.normal(0.0, 0.3, (5_000, 3)),  # duplicates
            rng.uniform([0.0, 0.0, 0.0], [1000.0, 1000.0, 10.0], (5_000, 3)),  # false positives
        ]
    )
    start = time.perf_counter()
    pairs = match_landmarks(est, gt, 1.0)
    elapsed = time.perf_counter() - start
    assert elapsed < 5.0, f"matching 100k landmarks took {elapsed:.2f} s"
    assert 0.9 * 95_000 < len(pairs) <= 100_000
    rows = np.array([a for a, _ in pairs])
    cols = np.array([b for _, b in pairs])
    assert np.unique(rows).size == rows.size and np.unique(cols).size == cols.size
    assert np.all(np.linalg.norm(est[rows] - gt[cols], axis=1) <= 1.0)


def test_matching_a_crowded_cluster() -> None:
    # Dense enough that the candidate graph percolates into one large component.
    rng = np.random.default_rng(8)
    n = 20_000
    gt = rng.uniform(0.0, 35.0, (n, 3))
    est = gt + rng.normal(0.0, 0.3, (n, 3))
    start = time.perf_counter()
    pairs = match_landmarks(est, gt, 1.0)
    assert time.perf_counter() - start < 5.0
    assert len(pairs) > 0.98 * n


# --------------------------------------------------------------------------------------------
# association accuracy


def _two_objects() -> tuple[list[tuple[int, int, int | None]], dict[tuple[int, int], int | None]]:
    """Ten detections, five of gt object 7 (landmark 100) and five of gt 9 (landmark 101)."""
    assignments: list[tuple[int, int, int | None]] = []
    gt_ids: dict[tuple[int, int], int | None] = {}
    for frame in range(5):
        assignments += [(frame, 0, 100), (frame, 1, 101)]
        gt_ids[(frame, 0)] = 7
        gt_ids[(frame, 1)] = 9
    return assignments, gt_ids


LANDMARK_TO_GT = {100: 7, 101: 9}


def test_association_accuracy_perfect_and_swapped() -> None:
    assignments, gt_ids = _two_objects()
    assert association_accuracy(assignments, gt_ids, LANDMARK_TO_GT) == 1.0
    one_swapped = [(f, i, 101) if (f, i) == (2, 0) else (f, i, lm) for f, i, lm in assignments]
    assert association_accuracy(one_swapped, gt_ids, LANDMARK_TO_GT) == pytest.approx(0.9)
    two_swapped = [
        (f, i, {100: 101, 101: 100}[lm]) if f == 3 else (f, i, lm) for f, i, lm in assignments
    ]
    assert association_accuracy(two_swapped, gt_ids, LANDMARK_TO_GT) == pytest.approx(0.8)


def test_false_positive_rejected_counts_correct() -> None:
    assignments, gt_ids = _two_objects()
    gt_ids[(5, 0)] = None  # a false positive ...
    rejected = [*assignments, (5, 0, None)]  # ... that the estimator rejected
    assert association_accuracy(rejected, gt_ids, LANDMARK_TO_GT) == 1.0
    in_unmatched_landmark = [*assignments, (5, 0, 555)]  # ... kept in a spurious landmark
    assert association_accuracy(in_unmatched_landmark, gt_ids, LANDMARK_TO_GT) == 1.0
    absorbed = [*assignments, (5, 0, 100)]  # ... fused into a real object's landmark
    assert association_accuracy(absorbed, gt_ids, LANDMARK_TO_GT) == pytest.approx(10 / 11)


def test_real_detection_rejected_or_missing_counts_wrong() -> None:
    assignments, gt_ids = _two_objects()
    rejected = [(f, i, None) if (f, i) == (0, 0) else (f, i, lm) for f, i, lm in assignments]
    assert association_accuracy(rejected, gt_ids, LANDMARK_TO_GT) == pytest.approx(0.9)
    missing = assignments[1:]
    assert association_accuracy(missing, gt_ids, LANDMARK_TO_GT) == pytest.approx(0.9)
    # a detection without ground truth does not count
    extra = [*assignments, (9, 0, 100)]
    assert association_accuracy(extra, gt_ids, LANDMARK_TO_GT) == 1.0


def test_association_accuracy_edge_cases() -> None:
    assert association_accuracy([], {}, {}) is None
    with pytest.raises(MetricsError, match="duplicated"):
        association_accuracy([(0, 0, 1), (0, 0, 2)], {(0, 0): 1}, {1: 1})
    with pytest.raises(MetricsError, match="expected"):
        association_accuracy([(0, 0)], {(0, 0): 1}, {})  # type: ignore[list-item]


# --------------------------------------------------------------------------------------------
# adjusted Rand index


def test_ari_known_values() -> None:
    assert adjusted_rand_index([0, 0, 1, 1], [0, 0, 1, 1]) == 1.0
    assert adjusted_rand_index([0, 0, 1, 1], [5, 5, 3, 3]) == 1.0  # label names do not matter
    # hand-computed: sum C(n_ij,2) = 1, sum C(a,2) = 1, sum C(b,2) = 2, C(4,2) = 6
    # (1 - 1*2/6) / (0.5*(1+2) - 1*2/6) = 4/7
    assert adjusted_rand_index([0, 0, 1, 2], [0, 0, 1, 1]) == pytest.approx(4 / 7)
    assert adjusted_rand_index([0, 0, 1, 1], [0, 0, 1, 2]) == pytest.approx(4 / 7)
    assert adjusted_rand_index([0, 0, 1, 1], [0, 1, 0, 1]) == pytest.approx(-0.5)
    assert adjusted_rand_index([0, 0, 0, 0], [0, 1, 2, 3]) == pytest.approx(0.0)


def test_ari_degenerate_partitions() -> None:
    assert adjusted_rand_index([], []) == 1.0
    assert adjusted_rand_index([3], [8]) == 1.0
    assert adjusted_rand_index([1, 1, 1], [2, 2, 2]) == 1.0  # all one cluster
    assert adjusted_rand_index([1, 2, 3], [4, 5, 6]) == 1.0  # all singletons
    with pytest.raises(MetricsError, match="equal length"):
        adjusted_rand_index([1, 2], [1])


def _ari_by_formula(t: list[int], p: list[int]) -> float | None:
    """Hubert-Arabie from the contingency table, in floats (None when 0/0)."""

    def c2(x: int) -> float:
        return x * (x - 1) / 2

    n = len(t)
    index = sum(c2(v) for v in Counter(zip(t, p, strict=True)).values())
    sa = sum(c2(v) for v in Counter(t).values())
    sb = sum(c2(v) for v in Counter(p).values())
    expected = sa * sb / c2(n) if n > 1 else 0.0
    top = 0.5 * (sa + sb) - expected
    return None if top == 0 else (index - expected) / top


def _rand_pairs(t: list[int], p: list[int]) -> tuple[int, int]:
    """Pairs on which the partitions agree and disagree (brute force over all pairs)."""
    agree = disagree = 0
    for a, b in itertools.combinations(range(len(t)), 2):
        same = (t[a] == t[b]) == (p[a] == p[b])
        agree += same
        disagree += not same
    return agree, disagree


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 4), st.integers(0, 6)), min_size=0, max_size=40))
def test_ari_properties(pairs: list[tuple[int, int]]) -> None:
    t = [a for a, _ in pairs]
    p = [b for _, b in pairs]
    ari = adjusted_rand_index(t, p)
    assert ari == pytest.approx(adjusted_rand_index(p, t))  # symmetric
    assert ari <= 1.0 + 1e-12
    expected = _ari_by_formula(t, p)
    if expected is None:
        assert ari == 1.0
        assert _rand_pairs(t, p)[1] == 0  # 0/0 happens only for identical partitions
    else:
        assert ari == pytest.approx(expected, abs=1e-12)
    if _rand_pairs(t, p)[1] == 0:
        assert ari == 1.0


def test_association_ari_gives_rejected_detections_singletons() -> None:
    gt_ids = {(0, 0): 1, (1, 0): 1, (2, 0): 2, (3, 0): 2, (4, 0): None}
    assignments = [(0, 0, 10), (1, 0, 10), (2, 0, None), (3, 0, None), (4, 0, 10)]
    # the false positive (4, 0) is ignored; the two rejected ones are separate clusters:
    # true [1, 1, 2, 2] vs predicted [10, 10, a, b] -> 4/7
    assert association_ari(assignments, gt_ids) == pytest.approx(4 / 7)
    together = [(0, 0, 10), (1, 0, 10), (2, 0, 11), (3, 0, 11)]
    assert association_ari(together, gt_ids) == 1.0
    assert association_ari(assignments, {(4, 0): None}) is None


# --------------------------------------------------------------------------------------------
# percentiles


def test_percentiles() -> None:
    assert percentiles(np.arange(1.0, 101.0)) == {
        "p50": pytest.approx(50.5),
        "p95": pytest.approx(95.05),
    }
    assert percentiles([1.0, np.nan, 3.0, np.inf]) == {"p50": 2.0, "p95": pytest.approx(2.9)}
    assert percentiles([]) == {"p50": None, "p95": None}
    assert percentiles([np.nan]) == {"p50": None, "p95": None}
    assert percentiles([4.0], qs=(0, 99.9)) == {"p0": 4.0, "p99.9": 4.0}
    with pytest.raises(MetricsError):
        percentiles([1.0], qs=(101,))


# --------------------------------------------------------------------------------------------
# evaluate


def _scenario() -> dict:
    gt_T = straight_line(6, 1.0)
    est_T = gt_T.copy()
    est_T[:, 1, 3] += 0.5
    assignments, detection_gt = _two_objects()
    detection_gt[(5, 0)] = None
    assignments = [*assignments, (5, 0, None)]
    return {
        "est_T": est_T,
        "gt_T": gt_T,
        "est_landmark_ids": np.array([100, 101, 102]),
        "est_landmark_pos": np.array([[0.1, 0, 0], [5.0, 0.2, 0], [0.3, 0, 0]]),
        "est_landmark_class": np.array([0, 1, 1]),
        "gt_landmark_ids": np.array([7, 9, 11]),
        "gt_landmark_pos": np.array([[0.0, 0, 0], [5.0, 0, 0], [20.0, 0, 0]]),
        "gt_landmark_class": np.array([0, 2, 1]),
        "assignments": assignments,
        "detection_gt": detection_gt,
        "match_radius": 1.0,
        "frontend_ms": [1.0, 2.0, 3.0, np.nan, 4.0, 5.0],
        "backend_ms": [10.0] * 6,
        "runtime_s": 2.0,
        "skipped_detections": 3,
    }


def test_evaluate_full_report() -> None:
    report = evaluate(**_scenario())
    assert tuple(report) == METRIC_KEYS
    json.dumps(report, allow_nan=False)  # plain, serialisable values
    for value in report.values():
        assert value is None or type(value) in (int, float, str)
    assert report["ate_rmse"] == pytest.approx(0.5)
    assert report["ate_rmse_aligned"] == pytest.approx(0.0, abs=1e-9)
    assert report["rpe_trans_rmse"] == pytest.approx(0.0, abs=1e-12)
    assert report["num_landmarks"] == 3 and report["num_gt_landmarks"] == 3
    assert report["landmark_precision"] == pytest.approx(2 / 3)
    assert report["landmark_recall"] == pytest.approx(2 / 3)
    assert report["landmark_f1"] == pytest.approx(2 / 3)
    assert report["duplicate_landmarks"] == 1
    assert report["landmark_class_accuracy"] == pytest.approx(0.5)
    assert report["landmark_f1_class_aware"] == pytest.approx(2 / 6)
    assert report["landmark_position_error"] == pytest.approx(0.15)
    assert report["association_accuracy"] == 1.0
    assert report["ari"] == 1.0
    assert report["frames"] == 6 and report["detections"] == 11
    assert report["skipped_detections"] == 3
    assert report["runtime_s"] == 2.0 and report["frames_per_s"] == 3.0
    assert report["frontend_ms_p50"] == 3.0 and report["backend_ms_p95"] == 10.0
    assert report["trajectory"] == "converged"


def test_evaluate_without_ground_truth() -> None:
    args = _scenario() | {
        "gt_T": None,
        "gt_landmark_ids": None,
        "gt_landmark_pos": None,
        "gt_landmark_class": None,
        "detection_gt": None,
        "trajectory_label": "online",
    }
    report = evaluate(**args)
    needs_gt = [
        "ate_rmse", "ate_rmse_aligned", "rpe_trans_rmse", "landmark_precision", "landmark_recall",
        "landmark_f1", "num_gt_landmarks", "duplicate_landmarks", "association_accuracy", "ari",
        "landmark_f1_class_aware", "landmark_position_error", "landmark_class_accuracy",
        "landmark_f1_aligned", "duplicate_landmarks_aligned", "association_accuracy_aligned",
    ]  # fmt: skip
    assert all(report[k] is None for k in needs_gt)
    assert report["num_landmarks"] == 3 and report["frames"] == 6
    assert report["trajectory"] == "online"
    json.dumps(report, allow_nan=False)


def test_aligned_landmark_metrics_forgive_a_map_turned_as_a_whole() -> None:
    """A right map turned 1.5 degrees about the start (a heading error nothing but absolute
    heading removes): its far landmarks lie 2.6 m off, beyond the 1 m radius, so the plain
    matching fails them; the ``*_aligned`` metrics move the map by the trajectory's alignment
    first and score it as right. Without poses ground truth they are ``None``."""
    n = 101
    gt_T = np.repeat(np.eye(4)[None], n, axis=0)
    gt_T[:, 0, 3] = np.linspace(0.0, 100.0, n)
    gt_lm = np.array([[x, y, 0.0] for x in (10.0, 50.0, 90.0, 100.0) for y in (-4.0, 4.0)])
    a = np.deg2rad(1.5)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    est_T = gt_T.copy()
    est_T[:, :3, :3] = Rz
    est_T[:, :3, 3] = gt_T[:, :3, 3] @ Rz.T
    est_lm = gt_lm @ Rz.T
    ids = np.arange(len(gt_lm))
    assignments = [(t, 0, int(j)) for t, j in zip(range(n), np.resize(ids, n), strict=True)]
    detection_gt = {(t, 0): int(j) for t, _, j in assignments}
    args = _scenario() | {
        "est_T": est_T,
        "gt_T": gt_T,
        "est_landmark_ids": ids,
        "est_landmark_pos": est_lm,
        "est_landmark_class": None,
        "gt_landmark_ids": ids + 100,
        "gt_landmark_pos": gt_lm,
        "gt_landmark_class": None,
        "assignments": assignments,
        "detection_gt": {k: v + 100 for k, v in detection_gt.items()},
        "frontend_ms": [1.0] * n,
        "backend_ms": [1.0] * n,
    }
    report = evaluate(**args)
    assert report["ate_rmse"] > 1.0 and report["ate_rmse_aligned"] == pytest.approx(0, abs=1e-9)
    assert report["landmark_f1"] < 0.8 and report["association_accuracy"] < 0.8
    assert report["ari"] == pytest.approx(1.0)  # needs no matching
    assert report["landmark_f1_aligned"] == pytest.approx(1.0)
    assert report["duplicate_landmarks_aligned"] == 0
    assert report["association_accuracy_aligned"] == pytest.approx(1.0)
    no_poses = evaluate(**args | {"gt_T": None})
    assert no_poses["landmark_f1"] == report["landmark_f1"]
    assert no_poses["landmark_f1_aligned"] is None
    assert no_poses["association_accuracy_aligned"] is None


def test_evaluate_partial_ground_truth() -> None:
    only_detections = evaluate(**_scenario() | {"gt_landmark_ids": None, "gt_landmark_pos": None})
    assert only_detections["association_accuracy"] is None  # needs the landmark matching
    assert only_detections["ari"] == 1.0  # does not
    no_classes = evaluate(**_scenario() | {"est_landmark_class": None})
    assert no_classes["landmark_class_accuracy"] is None
    assert no_classes["landmark_f1_class_aware"] is None
    assert no_classes["landmark_f1"] == pytest.approx(2 / 3)


def test_evaluate_edge_cases() -> None:
    base = _scenario()
    one_frame = evaluate(**base | {"est_T": base["est_T"][:1], "gt_T": base["gt_T"][:1]})
    assert one_frame["rpe_trans_rmse"] is None and one_frame["ate_rmse"] == pytest.approx(0.5)
    no_map = evaluate(
        **base
        | {
            "est_landmark_ids": np.zeros(0, dtype=int),
            "est_landmark_pos": np.zeros((0, 3)),
            "est_landmark_class": np.zeros(0, dtype=int),
            "assignments": [],
            "frontend_ms": [],
            "runtime_s": 0.0,
        }
    )
    assert no_map["num_landmarks"] == 0
    assert no_map["landmark_precision"] is None
    assert no_map["landmark_recall"] == 0.0 and no_map["landmark_f1"] == 0.0
    assert no_map["duplicate_landmarks"] == 0
    assert no_map["association_accuracy"] == pytest.approx(1 / 11)  # only the rejected FP
    assert no_map["ari"] == pytest.approx(0.0)  # every detection a singleton
    assert no_map["frontend_ms_p50"] is None and no_map["frames_per_s"] is None
    assert no_map["detections"] == 0
    json.dumps(no_map, allow_nan=False)


def test_evaluate_input_errors() -> None:
    base = _scenario()
    with pytest.raises(MetricsError, match="same number of poses"):
        evaluate(**base | {"gt_T": base["gt_T"][:4]})
    with pytest.raises(MetricsError, match="not unique"):
        evaluate(**base | {"est_landmark_ids": np.array([100, 100, 102])})
    with pytest.raises(MetricsError, match="est_landmark_ids"):
        evaluate(**base | {"est_landmark_ids": np.array([100, 101])})
    with pytest.raises(MetricsError, match="gt_landmark_ids"):
        evaluate(**base | {"gt_landmark_ids": None})
    with pytest.raises(MetricsError, match="duplicated"):
        evaluate(**base | {"assignments": [(0, 0, 1), (0, 0, 1)], "detection_gt": None})
    with pytest.raises(MetricsError, match="runtime_s"):
        evaluate(**base | {"runtime_s": float("nan")})
    with pytest.raises(MetricsError, match="match_radius"):
        evaluate(**base | {"gt_landmark_pos": None, "match_radius": -1.0})
