"""Max-mixture semantic factor (DESIGN.md §3): costs against an independent brute-force
negative log-likelihood, the normaliser's sign, winner selection and Jacobians in every mode."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal

from bpda_slam.core.factors import (
    DetectionFactor,
    FactorError,
    MaxMixtureFactor,
    MixtureComponent,
    component_constant,
    linearize_detections,
    max_mixture_factor,
    mixture_costs,
    semantic_components,
    whitening,
)

R_DET = np.diag([0.04, 0.09, 0.01])


def _random_spd(rng: np.random.Generator, scale: float = 0.1) -> np.ndarray:
    A = rng.normal(size=(3, 3)) * scale
    return A @ A.T + 0.01 * scale * np.eye(3)


def _pose(rng: np.random.Generator) -> gtsam.Pose3:
    return gtsam.Pose3.Expmap(rng.normal(size=6) * np.array([0.5, 0.5, 2.0, 3.0, 3.0, 1.0]))


def _values(pose: gtsam.Pose3, points: dict[int, np.ndarray], frame: int = 3) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(X(frame), pose)
    for j, p in points.items():
        v.insert(L(j), np.asarray(p, dtype=float))
    return v


def _brute_nll(
    T_world_body: np.ndarray, points: dict[int, np.ndarray], z: np.ndarray, comps
) -> np.ndarray:
    """-log(w_k N(z; h_k, R_k)) with scipy, h_k = R^T (l_k - t): independent of the module."""
    R_wb, t = T_world_body[:3, :3], T_world_body[:3, 3]
    out = []
    for j, w, R in comps:
        h = R_wb.T @ (points[j] - t)
        out.append(-np.log(w) - multivariate_normal(mean=h, cov=R).logpdf(z))
    return np.array(out)


def _brute_c(comps) -> np.ndarray:
    """c_k = -log w_k - log N(0; 0, R_k) with scipy."""
    return np.array(
        [
            -np.log(w) - multivariate_normal(mean=np.zeros(3), cov=R).logpdf(np.zeros(3))
            for _, w, R in comps
        ]
    )


# ---------------------------------------------------------------------- constants and sign
def test_component_constant_matches_gaussian_normaliser() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        R = _random_spd(rng)
        w = float(rng.uniform(0.01, 1.0))
        expected = -np.log(w) - multivariate_normal(np.zeros(3), R).logpdf(np.zeros(3))
        assert component_constant(w, R) == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_larger_weight_same_residual_costs_less() -> None:
    """The normaliser's sign: -log w, so a heavier component is cheaper."""
    pose = gtsam.Pose3()
    points = {1: np.array([2.0, 0.5, 0.1]), 2: np.array([2.0, 0.5, 0.1])}
    z = np.array([2.1, 0.4, 0.0])
    comps = [MixtureComponent(1, 0.3, R_DET), MixtureComponent(2, 0.6, R_DET)]
    costs = mixture_costs(pose, points, z, comps)
    assert costs[1] < costs[0]
    assert costs[0] - costs[1] == pytest.approx(np.log(2.0))
    state = MaxMixtureFactor(3, z, comps)
    assert state.winner(_values(pose, points)) == 1
    # and a broader covariance (same weight, same residual 0) has the larger constant
    assert component_constant(0.5, 4 * R_DET) > component_constant(0.5, R_DET)


def test_null_component_wins_only_when_residual_is_large() -> None:
    comps = semantic_components(
        [(1, 0.9)], R_DET, null_weight=0.1, null_sigma_scale=30.0, null_weight_floor=0.01
    )
    assert len(comps) == 2
    assert comps[1].landmark == 1 and comps[1].weight == pytest.approx(0.1)
    np.testing.assert_allclose(comps[1].covariance, R_DET * 900.0)
    pose = gtsam.Pose3()
    z = np.array([3.0, 1.0, 0.5])
    near = MaxMixtureFactor(0, z, comps)
    assert near.winner(_values(pose, {1: z + 0.05}, frame=0)) == 0
    assert near.winner(_values(pose, {1: z + np.array([4.0, -3.0, 1.0])}, frame=0)) == 1


def test_null_weight_floor_applies() -> None:
    comps = semantic_components([(4, 0.99), (5, 0.2)], R_DET, 1e-6, 30.0, 0.01)
    assert [c.landmark for c in comps] == [4, 5, 4]
    assert comps[-1].weight == pytest.approx(0.01)


# ---------------------------------------------------------------------- winner and error
@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_landmarks=st.integers(1, 3), null=st.booleans())
def test_winner_and_error_match_brute_force_nll(seed: int, n_landmarks: int, null: bool) -> None:
    rng = np.random.default_rng(seed)
    pose = _pose(rng)
    T = pose.matrix()
    points = {10 + i: rng.normal(size=3) * 4.0 for i in range(n_landmarks)}
    # the measurement: one landmark seen with noise, or anything at all
    j_true = 10 + int(rng.integers(n_landmarks))
    z = pose.transformTo(points[j_true]) + rng.normal(size=3) * float(rng.choice([0.05, 0.5, 3]))
    w = rng.dirichlet(np.ones(n_landmarks + 1))
    cands = [(j, float(wj)) for j, wj in zip(points, w[:-1], strict=True)]
    R = _random_spd(rng, scale=float(rng.choice([0.05, 0.3])))
    if null:
        comps = semantic_components(cands, R, float(w[-1]), 30.0, 0.01)
    else:
        comps = [MixtureComponent(j, wj, _random_spd(rng)) for j, wj in cands]

    nll = _brute_nll(T, points, z, comps)
    np.testing.assert_allclose(mixture_costs(T, points, z, comps), nll, rtol=1e-9, atol=1e-9)

    factor, state = max_mixture_factor(3, z, comps)
    values = _values(pose, points)
    np.testing.assert_allclose(state.costs(values), nll, rtol=1e-9, atol=1e-9)
    k = int(np.argmin(nll))
    if len(nll) == 1 or np.sort(nll)[1] - nll[k] > 1e-9:  # no tie
        assert state.winner(values) == k
    # 0.5*||r||^2 = NLL(winner) - min_k c_k
    assert factor.error(values) == pytest.approx(nll[k] - _brute_c(comps).min(), rel=1e-9, abs=1e-9)
    r = factor.unwhitenedError(values)
    assert r.shape == (4,)
    assert r[3] == pytest.approx(np.sqrt(2 * (_brute_c(comps)[k] - _brute_c(comps).min())))


def test_single_component_is_a_plain_gaussian_factor() -> None:
    rng = np.random.default_rng(3)
    pose = _pose(rng)
    p = rng.normal(size=3)
    z = pose.transformTo(p) + 0.1
    factor, _ = max_mixture_factor(3, z, [MixtureComponent(7, 0.4, R_DET)])
    values = _values(pose, {7: p})
    e = pose.transformTo(p) - z
    assert factor.error(values) == pytest.approx(0.5 * e @ np.linalg.solve(R_DET, e))
    assert factor.unwhitenedError(values)[3] == 0.0


def test_whitening_is_a_square_root_of_the_information() -> None:
    rng = np.random.default_rng(4)
    for _ in range(5):
        R = _random_spd(rng)
        W = whitening(R)
        np.testing.assert_allclose(W.T @ W, np.linalg.inv(R), rtol=1e-9, atol=1e-9)
        assert np.all(np.triu(W, 1) == 0.0)


@pytest.mark.parametrize(
    ("components", "message"),
    [
        ([], "at least one component"),
        ([(1, 0.0, R_DET)], "weight must be > 0"),
        ([(1, -0.5, R_DET)], "weight must be > 0"),
        ([(1, float("nan"), R_DET)], "weight must be > 0"),
        ([(1, 0.5, np.eye(2))], "finite 3x3"),
        ([(1, 0.5, np.diag([1.0, -1.0, 1.0]))], "positive definite"),
        ([(1, 0.5, np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]))], "not symmetric"),
    ],
)
def test_malformed_components_raise(components, message: str) -> None:
    with pytest.raises(FactorError, match=message):
        MaxMixtureFactor(0, np.zeros(3), components)


def test_malformed_measurement_raises() -> None:
    with pytest.raises(FactorError, match="finite"):
        MaxMixtureFactor(0, np.array([0.0, np.nan, 1.0]), [(1, 0.5, R_DET)])


# ---------------------------------------------------------------------- Jacobians
def _numerical_jacobians(
    factor: gtsam.CustomFactor,
    state: MaxMixtureFactor,
    values: gtsam.Values,
    k: int,
    eps: float = 1e-6,
) -> list[np.ndarray]:
    """Central differences of the factor's 4-vector on each key's tangent space, asserting
    that component ``k`` keeps winning at every perturbed point."""
    blocks = []
    for key in state.keys:
        is_pose = key == state.keys[0]
        dim = 6 if is_pose else 3
        J = np.zeros((4, dim))
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = eps
            r = []
            for sgn in (1.0, -1.0):
                v = gtsam.Values(values)
                if is_pose:
                    v.update(key, values.atPose3(key).retract(sgn * d))
                else:
                    v.update(key, values.atPoint3(key) + sgn * d)
                assert state.winner(v) == k
                r.append(factor.unwhitenedError(v))
            J[:, i] = (r[0] - r[1]) / (2 * eps)
        blocks.append(J)
    return blocks


def _mode_setup(winner: int):
    """Two candidate landmarks and a null on the first; the measurement makes ``winner``
    (0: first landmark, 1: second landmark, 2: null) the best component."""
    rng = np.random.default_rng(11)
    pose = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.2, -0.3, 0.9), np.array([1.0, -2.0, 0.5]))
    points = {1: np.array([3.0, -1.0, 1.0]), 2: np.array([2.0, -3.5, 0.0])}
    R = _random_spd(rng, 0.2)
    comps = semantic_components([(1, 0.6), (2, 0.3)], R, 0.1, 30.0, 0.01)
    if winner == 2:
        z = pose.transformTo(points[1]) + np.array([6.0, -5.0, 4.0])
    else:
        z = pose.transformTo(points[1 + winner]) + np.array([0.02, -0.03, 0.01])
    return pose, points, z, comps


@pytest.mark.parametrize("winner", [0, 1, 2])
@pytest.mark.parametrize("decouple", [False, True])
def test_jacobians_match_numerical_differentiation(winner: int, decouple: bool) -> None:
    pose, points, z, comps = _mode_setup(winner)
    factor, state = max_mixture_factor(3, z, comps, decouple_pose=decouple)
    values = _values(pose, points)
    assert state.winner(values) == winner
    numeric = _numerical_jacobians(factor, state, values, winner)

    lin = factor.linearize(values)
    A, b = lin.jacobian()
    np.testing.assert_allclose(b, -factor.unwhitenedError(values), atol=1e-12)
    blocks = np.split(A, [6, 9], axis=1)  # X(3) | L(1) | L(2)
    assert [blk.shape for blk in blocks] == [(4, 6), (4, 3), (4, 3)]
    win_slot = 1 + (1 if winner == 1 else 0)
    for slot, (analytic, num) in enumerate(zip(blocks, numeric, strict=True)):
        assert np.all(analytic[3] == 0.0)  # the normalisation row is constant
        if slot == 0 and decouple:
            assert np.all(analytic == 0.0)  # exactly zero, not just small
            assert np.abs(num).max() > 0.1  # while the residual does depend on the pose
        elif slot in (0, win_slot):
            np.testing.assert_allclose(analytic, num, rtol=1e-6, atol=1e-6)
        else:
            assert np.all(analytic == 0.0)  # key not in the winning component
            np.testing.assert_allclose(num, 0.0, atol=1e-9)


def test_pose_jacobian_matches_gtsam_transform_to() -> None:
    pose, points, z, comps = _mode_setup(0)
    factor, _ = max_mixture_factor(3, z, comps)
    values = _values(pose, points)
    H_pose = np.zeros((3, 6), order="F")
    H_point = np.zeros((3, 3), order="F")
    pose.transformTo(points[1], H_pose, H_point)
    W = whitening(comps[0].covariance)
    A, _ = factor.linearize(values).jacobian()
    np.testing.assert_allclose(A[:3, :6], W @ H_pose, atol=1e-12)
    np.testing.assert_allclose(A[:3, 6:9], W @ H_point, atol=1e-12)


def test_repeated_landmark_components_share_one_key() -> None:
    comps = semantic_components([(5, 0.7), (6, 0.2)], R_DET, 0.1, 30.0, 0.01)
    state = MaxMixtureFactor(2, np.ones(3), comps)
    assert state.keys == [X(2), L(5), L(6)]
    assert state.landmarks == (5, 6)


@pytest.mark.parametrize("winner", [0, 1, 2])
@pytest.mark.parametrize("decouple", [False, True])
def test_python_linearization_equals_the_custom_factor(winner: int, decouple: bool) -> None:
    """``linearize`` (the winner's keys only, wrapped for iSAM2) gives the Jacobian factor the
    CustomFactor gives, without the all-zero blocks."""
    pose, points, z, comps = _mode_setup(winner)
    factor, state = max_mixture_factor(3, z, comps, decouple_pose=decouple)
    values = _values(pose, points)
    lin = state.linearize(values)
    j_win = comps[winner].landmark
    assert lin.winner == winner
    assert lin.keys == ((L(j_win),) if decouple else (X(3), L(j_win)))
    assert list(lin.factor.keys()) == list(lin.keys)
    A_cf, b_cf = factor.linearize(values).jacobian()
    A_py, b_py = lin.factor.linearize(values).jacobian()
    np.testing.assert_allclose(b_py, b_cf, atol=1e-12)
    blocks = dict(zip(state.keys, np.split(A_cf, [6, 9], axis=1), strict=True))
    expected = np.hstack([blocks[k] for k in lin.keys])
    np.testing.assert_allclose(A_py, expected, atol=1e-12)
    for k in set(state.keys) - set(lin.keys):
        assert np.all(blocks[k] == 0.0)
    assert lin.factor.error(values) == pytest.approx(factor.error(values), rel=1e-12)


def _random_detections(seed: int, n: int) -> tuple[list[DetectionFactor], gtsam.Values]:
    """``n`` detection factors over 4 poses and 6 landmarks: 1-3 candidates each, with and
    without a null component, coupled and decoupled, residuals small or large (so every
    kind of winner occurs), and values holding every variable."""
    rng = np.random.default_rng(seed)
    poses = {t: _pose(rng) for t in range(4)}
    points = {j: rng.normal(0.0, 3.0, 3) for j in range(6)}
    values = gtsam.Values()
    for t, p in poses.items():
        values.insert(X(t), p)
    for j, p in points.items():
        values.insert(L(j), p)
    out = []
    for i in range(n):
        t = int(rng.integers(4))
        ids = rng.choice(6, size=int(rng.integers(1, 4)), replace=False)
        w = rng.dirichlet(np.ones(len(ids) + 1))
        z = poses[t].transformTo(points[int(ids[0])]) + rng.normal(0.0, 0.05 if i % 3 else 3.0, 3)
        null = None if i % 4 == 0 else float(w[-1])
        out.append(
            DetectionFactor(
                t,
                z,
                _random_spd(rng, 0.2),
                [(int(j), float(x)) for j, x in zip(ids, w, strict=False)],
                null,
                30.0,
                decouple_pose=bool(i % 5 == 0),
            )
        )
    return out, values


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_detection_factor_is_the_factor_of_its_semantic_components(seed: int) -> None:
    """``DetectionFactor`` describes the factor of ``semantic_components`` (same keys,
    components, costs) and its vectorised linearisation equals the per-factor one."""
    factors, values = _random_detections(seed, 40)
    for f in factors[:8]:
        comps = (
            semantic_components(f.candidates, f.R, f.null_weight, 30.0, 1e-12)
            if f.null_weight is not None
            else [MixtureComponent(j, w, f.R) for j, w in f.candidates]
        )
        ref = MaxMixtureFactor(f.frame, f.z, comps, f.decouple_pose)
        assert list(f.keys) == ref.keys
        np.testing.assert_array_equal(f.state.costs(values), ref.costs(values))
    fast = linearize_detections(factors, values)
    slow = [f.state.linearize(values) for f in factors]
    winners = {lin.winner for lin in slow}
    assert len(winners) >= 2  # the draw exercises more than one kind of winner
    for a, b in zip(fast, slow, strict=True):
        assert a.winner == b.winner and a.keys == b.keys
        A_a, b_a = a.factor.linearize(values).jacobian()
        A_b, b_b = b.factor.linearize(values).jacobian()
        np.testing.assert_allclose(A_a, A_b, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(b_a, b_b, rtol=1e-10, atol=1e-10)


def test_detection_factor_rejects_malformed_input() -> None:
    R = np.eye(3) * 0.01
    with pytest.raises(FactorError, match="weight must be > 0"):
        DetectionFactor(1, np.zeros(3), R, [(1, 0.5)], 0.0, 30.0)
    with pytest.raises(FactorError, match="weight must be > 0"):
        DetectionFactor(1, np.zeros(3), R, [(1, float("nan"))], 0.1, 30.0)
    with pytest.raises(FactorError, match="positive definite"):
        DetectionFactor(1, np.zeros(3), -R, [(1, 0.5)], 0.1, 30.0)
    with pytest.raises(FactorError, match="finite"):
        DetectionFactor(1, np.array([0.0, np.inf, 0.0]), R, [(1, 0.5)], 0.1, 30.0)
    with pytest.raises(FactorError, match="at least one component"):
        DetectionFactor(1, np.zeros(3), R, [], 0.1, 30.0)
