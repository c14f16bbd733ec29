"""Loop closure after drift (core/revisit.py, docs/loop-closure.md): the 4-DoF fit, the
constellation search against known corrections and repeated layouts, the back-end's
re-linearisation at a corrected estimate, and the estimator closing a loop that its gate
alone cannot."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bpda_slam.core.backend import Backend
from bpda_slam.core.config import Config, apply_overrides
from bpda_slam.core.estimator import Estimator
from bpda_slam.core.gating import gate_threshold
from bpda_slam.core.geometry import T_inv, T_planar, transform_points
from bpda_slam.core.revisit import find_correction, fit_yaw_translation, yaw_matrix
from bpda_slam.core.types import Detection, Frame, Odometry, RunSummary

D2 = gate_threshold(0.99)


def _search(src, dst, rng, **kw):
    """find_correction over point sets with small isotropic covariances and one class."""
    n, m = len(src), len(dst)
    args = dict(
        anchor=src.mean(axis=0),
        d2_max=D2,
        semantic_gate=0.05,
        max_yaw=0.5,
        min_inliers=5,
        min_inlier_fraction=0.0,
        max_hypotheses=2000,
        rng=rng,
        slack=0.0,
        min_margin=2,
    )
    args.update(kw)
    return find_correction(
        np.arange(100, 100 + n),
        src,
        np.tile(0.01 * np.eye(3), (n, 1, 1)),
        np.ones((n, 1)),
        np.arange(m),
        dst,
        np.tile(0.01 * np.eye(3), (m, 1, 1)),
        np.ones((m, 1)),
        np.full(m, 15.0),
        **args,
    )


@settings(max_examples=50, deadline=None)
@given(
    psi=st.floats(-1.0, 1.0),
    tx=st.floats(-20, 20),
    ty=st.floats(-20, 20),
    seed=st.integers(0, 10_000),
)
def test_fit_yaw_translation_recovers_a_known_transform(psi, tx, ty, seed) -> None:
    rng = np.random.default_rng(seed)
    a = rng.uniform(-10, 10, (6, 3))
    t = np.array([tx, ty, 0.3])
    b = a @ yaw_matrix(psi).T + t
    psi_hat, t_hat = fit_yaw_translation(a, b)
    assert abs(np.angle(np.exp(1j * (psi_hat - psi)))) < 1e-9
    np.testing.assert_allclose(t_hat, t, atol=1e-8)


@pytest.mark.parametrize("seed", range(5))
def test_search_finds_the_correction_of_a_drifted_place(seed: int) -> None:
    rng = np.random.default_rng(seed)
    old = rng.uniform(0, 40, (60, 3)) * [1, 1, 0.05]
    psi, t = 0.08, np.array([2.5, -1.5, 0.0])  # the drift: old = R recent + t
    seen = rng.choice(60, 8, replace=False)
    recent = (old[seen] - t) @ yaw_matrix(psi)  # R^T (old - t), row-wise
    recent += rng.normal(0, 0.03, recent.shape)
    clutter = rng.uniform(0, 40, (4, 3)) * [1, 1, 0.05]  # recent landmarks that are new
    src = np.vstack([recent, clutter])
    corr = _search(src, old, rng)
    assert corr is not None
    assert abs(corr.yaw - psi) < 0.02
    np.testing.assert_allclose(corr.transform[:3, 3], t, atol=0.3)
    truth = {(100 + k, int(j)) for k, j in enumerate(seen)}
    assert set(corr.pairs) <= truth and len(corr.pairs) >= 6
    assert corr.runner_up <= len(corr.pairs) - 2


def test_search_refuses_a_repeated_layout() -> None:
    """Two identical desks 6 m apart in the old map and one seen again: a tie, no closure."""
    rng = np.random.default_rng(3)
    desk = rng.uniform(0, 3, (6, 3)) * [1, 1, 0.3]
    old = np.vstack([desk, desk + np.array([6.0, 0.0, 0.0])])
    recent = desk + np.array([3.0, 0.4, 0.0]) + rng.normal(0, 0.02, desk.shape)
    assert _search(recent, old, rng) is None
    # the same place without its twin is found
    assert _search(recent, desk, rng) is not None


def test_search_needs_enough_agreeing_landmarks() -> None:
    rng = np.random.default_rng(4)
    old = rng.uniform(0, 30, (40, 3)) * [1, 1, 0.05]
    recent = old[:4] + np.array([1.0, 1.0, 0.0])  # four agree; min_inliers is five
    assert _search(recent, old, rng) is None
    assert _search(recent, old, rng, min_inliers=4, min_margin=1) is not None


def test_reinitialize_moves_the_linearisation_point_so_the_landmark_component_wins() -> None:
    """Odometry that is 3 m wrong: the revisit's detection takes its null component at the
    drifted estimate and does not pull; re-initialised at the corrected pose, it wins."""
    Q = np.diag([1e-4, 1e-4, 1e-4, 0.09, 0.09, 0.09])
    R = 0.05**2 * np.eye(3)
    p = np.array([5.0, 2.0, 0.0])
    T0, T1 = np.eye(4), T_planar(4.0, 0.0, 0.0)  # the truth
    odo = T_planar(1.0, 0.0, 0.0)  # the robot believes it moved 1 m

    def build() -> Backend:
        b = Backend(null_sigma_scale=30.0)
        b.add_pose(0, T0, None)
        b.add_landmark(1, p)
        z0 = transform_points(T_inv(T0), p)
        b.add_semantic_factor(0, 0, z0, 1e-4 * np.eye(3), [(1, 1.0)], None)
        b.update()
        b.add_pose(1, T0 @ odo, Odometry(odo, Q))
        b.add_semantic_factor(1, 0, transform_points(T_inv(T1), p), R, [(1, 0.9)], 0.1)
        b.update()
        return b

    drifted = build()
    assert np.linalg.norm(drifted.pose(1)[:3, 3] - T1[:3, 3]) > 2.5
    fixed = build()
    fixed.reinitialize({1: T1}, {})
    fixed.update()
    assert np.linalg.norm(fixed.pose(1)[:3, 3] - T1[:3, 3]) < 0.15
    fixed.finalize()
    assert np.linalg.norm(fixed.pose(1)[:3, 3] - T1[:3, 3]) < 0.15
    with pytest.raises(Exception, match="no pose for frame 7"):
        fixed.reinitialize({7: T1}, {})


def _circle_world(seed: int, frames: int, heading_bias: float):
    """A robot driving 1.3 laps of a 15 m circle among 90 landmarks of 4 classes, with a
    heading bias in its odometry (a drift its covariance does not admit) and a 360° sensor."""
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0, 2 * np.pi, 90)
    rad = 15.0 + rng.choice([-1, 1], 90) * rng.uniform(1.5, 4.0, 90)
    pts = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(0, 1.5, 90)])
    cls = rng.integers(0, 4, 90)
    step = 0.25
    dth = step / 15.0
    T_gt = [T_planar(15.0, 0.0, np.pi / 2)]
    for _ in range(1, frames):
        T_gt.append(T_gt[-1] @ T_planar(step, 0.0, dth))
    Q = np.diag([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4])
    out = []
    for t in range(frames):
        if t == 0:
            delta = T_gt[0]
        else:
            delta = T_inv(T_gt[t - 1]) @ T_gt[t] @ T_planar(0.0, 0.0, heading_bias)
        dets = []
        for j in np.flatnonzero(np.linalg.norm(pts[:, :2] - T_gt[t][:2, 3], axis=1) < 6.0):
            z = transform_points(T_inv(T_gt[t]), pts[j]) + rng.normal(0, 0.05, 3)
            probs = np.full(4, 0.05)
            probs[cls[j]] = 0.85
            dets.append(Detection(z, 0.05**2 * np.eye(3), probs, gt_landmark=int(j), has_gt=True))
        out.append(Frame(t, 0.1 * t, Odometry(delta, Q), tuple(dets), T_gt[t]))
    return out, pts


def _run(frames: list[Frame], enabled: bool) -> RunSummary:
    cfg = apply_overrides(Config(), {"loop_closure.enabled": enabled})
    est = Estimator(cfg, ("a", "b", "c", "d"))
    for f in frames:
        est.step(f)
    return est.finish()


def test_estimator_closes_a_loop_its_gate_misses() -> None:
    frames, pts = _circle_world(seed=1, frames=500, heading_bias=4e-4)
    off = _run(frames, enabled=False)
    on = _run(frames, enabled=True)
    assert off.extra["counts"]["loop_closures"] == 0
    assert on.extra["counts"]["loop_closures"] >= 1
    # without the closure the revisited landmarks are mapped twice
    assert len(off.landmarks) >= len(pts) + 10
    assert len(on.landmarks) <= len(pts) + 3
    # and the trajectory is far closer to the truth
    gt = np.array([f.T_world_body_gt[:3, 3] for f in frames])
    err_on = np.linalg.norm(on.trajectory[:, :3, 3] - gt, axis=1).max()
    err_off = np.linalg.norm(off.trajectory[:, :3, 3] - gt, axis=1).max()
    assert err_on < 0.5 * err_off
    event = on.extra["loop_closures"][0]
    assert event["inliers"] >= 5 and event["runner_up"] <= event["inliers"] - 2
