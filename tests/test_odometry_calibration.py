"""Self-calibration of a planar odometry model (core/odometry_calibration.py) and the relative
pose uncertainty of the gate (core/relative_uncertainty.py), on synthetic chains with a known
answer."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from bpda_slam.core.geometry import T_planar
from bpda_slam.core.odometry_calibration import (
    CalibrationError,
    apply_bias,
    calibrate_odometry,
    dead_reckoning,
    find_pairs,
)
from bpda_slam.core.relative_uncertainty import (
    OdometryCovarianceTrack,
    adjoint,
    gate_inflation,
)

SIGMA = np.array([0.03, 0.02, 0.004])  # x, y (m), theta (rad) per step
SIGMA_Z = 0.05  # m, detection noise per axis
BIAS = np.array([0.0, 0.02, 0.04, 0.0015])  # scale_x, slip_y, scale_theta, drift_theta


def _compose(p: np.ndarray, d: np.ndarray) -> np.ndarray:
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.array([p[0] + c * d[0] - s * d[1], p[1] + s * d[0] + c * d[1], p[2] + d[2]])


def synthetic_run(seed: int, n: int = 1500, bias: np.ndarray = BIAS):
    """A car driving a wandering path through a grid of trees. The *measured* odometry ``m``
    relates to the truth as ``true step = apply_bias(m, bias) (+) xi``, ``xi ~ N(0, diag(
    SIGMA^2))`` (a right perturbation); trees within 15 m and 60 degrees of the heading are
    detected with probability 0.5, with noise ``SIGMA_Z``."""
    rng = np.random.default_rng(seed)
    turn = np.convolve(rng.normal(0, 0.04, n), np.ones(40) / 40, mode="same")
    m = np.stack([np.full(n, 0.6), np.zeros(n), turn], axis=1)
    b = apply_bias(m, bias)
    xi = rng.normal(size=(n, 3)) * SIGMA
    pose = np.zeros(3)
    poses = [pose]
    for i in range(n):
        pose = _compose(_compose(pose, b[i]), xi[i])
        poses.append(pose)
    poses = np.array(poses)
    lo, hi = poses[:, :2].min(axis=0) - 20, poses[:, :2].max(axis=0) + 20
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], 12.0), np.arange(lo[1], hi[1], 12.0))
    trees = np.stack([gx.ravel(), gy.ravel()], axis=1) + rng.uniform(-3, 3, (gx.size, 2))
    frames, xy = [], []
    for k, p in enumerate(poses):
        c, s = np.cos(p[2]), np.sin(p[2])
        body = (trees - p[:2]) @ np.array([[c, -s], [s, c]])
        r = np.linalg.norm(body, axis=1)
        vis = (r < 15) & (np.abs(np.arctan2(body[:, 1], body[:, 0])) < np.radians(60))
        vis &= rng.random(len(trees)) < 0.5
        for q in body[vis]:
            frames.append(k)
            xy.append(q + rng.normal(0, SIGMA_Z, 2))
    cov = np.tile(0.4 * np.eye(2), (len(frames), 1, 1))  # a placeholder, like victoria-park's
    return m, np.array(frames), np.array(xy), cov


@pytest.fixture(scope="module")
def chain():
    return synthetic_run(seed=1)


def test_dead_reckoning_composes_steps() -> None:
    steps = np.array([[1.0, 0.0, np.pi / 2], [1.0, 0.0, np.pi / 2], [2.0, 0.5, 0.0]])
    poses = dead_reckoning(steps)
    T = np.eye(4)
    for k, s in enumerate(steps):
        T = T @ T_planar(*s)
        np.testing.assert_allclose(poses[k + 1, :2], T[:2, 3], atol=1e-12)
    assert poses[-1, 2] == pytest.approx(np.pi)


def test_calibration_recovers_noise_and_bias(chain) -> None:
    m, frames, xy, cov = chain
    model = calibrate_odometry(m, frames, xy, cov, model="step")
    got = np.sqrt([model.noise.var_x, model.noise.var_y, model.noise.var_theta])
    np.testing.assert_allclose(got, SIGMA, rtol=0.3)
    kappa = SIGMA_Z**2 / 0.4  # the detections' true noise relative to the placeholder
    assert model.noise.detection_scale == pytest.approx(kappa, rel=0.3)
    # slip, heading scale and heading drift are resolved (the forward scale is not observable
    # from a constant forward speed and a lateral slip alone to this precision)
    for k in (1, 2, 3):
        assert abs(model.bias[k] - BIAS[k]) < max(4 * model.bias_se[k], 0.1 * abs(BIAS[k])), k
    assert model.noise.nis_median == pytest.approx(1.39, rel=0.25)


def test_calibration_without_bias_sees_a_mean_innovation(chain) -> None:
    """Without the bias correction the systematic heading drift inflates the fitted noise:
    the bias is what the innovations' mean carries, and it must not be mistaken for noise."""
    m, frames, xy, cov = chain
    plain = calibrate_odometry(m, frames, xy, cov, model="step", bias=False)
    full = calibrate_odometry(m, frames, xy, cov, model="step")
    assert plain.noise.log_likelihood < full.noise.log_likelihood
    np.testing.assert_allclose(plain.bias, 0.0)


def test_calibration_of_an_unbiased_chain_finds_no_bias() -> None:
    m, frames, xy, cov = synthetic_run(seed=2, n=1000, bias=np.zeros(4))
    model = calibrate_odometry(m, frames, xy, cov, model="step")
    assert np.all(np.abs(model.bias[1:]) < 4 * model.bias_se[1:] + 1e-4)


def test_pairs_are_mutual_and_short(chain) -> None:
    m, frames, xy, cov = chain
    pairs = find_pairs(m, frames, xy, cov, max_frames=10)
    assert len(pairs.r) > 100
    assert np.all(pairs.frames[:, 1] > pairs.frames[:, 0])
    assert np.all(pairs.frames[:, 1] - pairs.frames[:, 0] <= 10)
    assert len(set(pairs.det_a.tolist())) == len(pairs.det_a)  # each detection pairs once
    assert len(set(pairs.det_b.tolist())) == len(pairs.det_b)


def test_too_few_pairs_is_an_error() -> None:
    m = np.tile([0.5, 0.0, 0.0], (20, 1))
    with pytest.raises(CalibrationError, match="re-observation pairs"):
        calibrate_odometry(m, np.array([3]), np.array([[5.0, 0.0]]), np.eye(2)[None] * 0.4)
    with pytest.raises(CalibrationError, match="odometry"):
        find_pairs(np.zeros((5, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2, 2)))


# ---------------------------------------------------------------------- relative uncertainty
def test_adjoint_matches_gtsam() -> None:
    T = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.3, -0.2, 1.1), np.array([2.0, -1.0, 0.4]))
    np.testing.assert_allclose(adjoint(T.matrix()), T.AdjointMap(), atol=1e-12)


def test_relative_covariance_equals_propagation_from_the_last_sighting() -> None:
    """``C(t) - C(f)`` in the body frame is the covariance propagated step by step from zero
    at frame ``f`` (``P <- Ad(delta^-1) P Ad^T + Q``, the estimator's own prediction)."""
    rng = np.random.default_rng(0)
    track = OdometryCovarianceTrack()
    T = np.eye(4)
    track.push(0, T, None)
    P = {f: np.zeros((6, 6)) for f in (0, 4, 9)}
    for k in range(1, 15):
        delta = T_planar(0.5 + 0.1 * rng.random(), 0.02, rng.normal(0, 0.2))
        A = rng.normal(size=(6, 6)) * 0.01
        Q = A @ A.T + 1e-6 * np.eye(6)
        T = T @ delta
        track.push(k, T, Q)
        Ad = gtsam.Pose3(delta).inverse().AdjointMap()
        for f in P:
            if k > f:
                P[f] = Ad @ P[f] @ Ad.T + Q
    rel = track.relative_body(np.array(list(P)), T)
    for i, f in enumerate(P):
        np.testing.assert_allclose(rel[i], P[f], atol=1e-10)
    assert np.allclose(track.relative_body(np.array([14]), T), 0.0)


def test_gate_inflation_is_the_point_jacobian() -> None:
    """``J P J^T`` with ``J`` the derivative of ``T Exp(xi) p`` (central differences through
    gtsam's retract), for a landmark at world position ``mu`` with ``p = T^-1 mu``."""
    T = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.2, 0.7), np.array([1.0, -2.0, 0.5]))
    mu = np.array([[4.0, 1.0, 0.3], [-2.0, 5.0, 1.0]])
    A = np.random.default_rng(1).normal(size=(6, 6)) * 0.05
    P = A @ A.T
    S = gate_inflation(mu, T.matrix(), np.stack([P, P]))
    for n, m in enumerate(mu):
        p = T.transformTo(m)
        J = np.zeros((3, 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = 1e-6
            J[:, k] = (T.retract(e).transformFrom(p) - T.retract(-e).transformFrom(p)) / 2e-6
        np.testing.assert_allclose(S[n], J @ P @ J.T, atol=1e-8)
