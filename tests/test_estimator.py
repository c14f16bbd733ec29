"""End to end on small simulated worlds for every strategy (DESIGN.md §2-§4)."""

from __future__ import annotations

import numpy as np
import pytest

from bpda_slam.app.run import build_config, export_dict, run
from bpda_slam.core.config import Strategy
from bpda_slam.core.estimator import Estimator, EstimatorError
from bpda_slam.core.types import BackendMode, Decision
from bpda_slam.datasets.registry import open_dataset

SMALL = "sim:office?frames=150&seed=2"


@pytest.fixture(scope="module")
def small():
    return open_dataset(SMALL)


@pytest.mark.parametrize("strategy", [s.value for s in Strategy])
def test_every_strategy_runs_end_to_end(small, strategy: str) -> None:
    out = run(small, build_config(strategy=strategy))
    m = out.metrics
    assert m["frames"] == len(small)
    assert m["num_landmarks"] > 0
    assert m["ate_rmse"] is not None and np.isfinite(m["ate_rmse"])
    assert m["landmark_f1"] > 0.3, m
    exp = export_dict(out.summary)
    assert len(exp["trajectory"]) == len(small)
    n_det = sum(len(f.detections) for f in small)
    assert len(exp["associations"]) == n_det
    ids = {lm["id"] for lm in exp["landmarks"]}
    assert all(a["landmark"] is None or a["landmark"] in ids for a in exp["associations"])


def test_oracle_is_accurate_and_rejects_false_positives(small) -> None:
    m = run(small, build_config(strategy="oracle")).metrics
    assert m["association_accuracy"] > 0.95
    assert m["duplicate_landmarks"] == 0


def test_records_are_complete_and_weights_normalised(small) -> None:
    est = Estimator(build_config(), small.class_names, small.sensor)
    n_amb = 0
    for frame in list(small)[:80]:
        res = est.step(frame)
        assert len(res.associations) == len(frame.detections)
        for rec in res.associations:
            w = rec.weights
            assert np.isclose(w.sum(), 1.0)
            assert rec.candidates[-1].landmark is None  # "new" is last
            assert 0.0 <= rec.entropy <= 1.0 + 1e-9
            if rec.decision is Decision.NEW:
                assert int(np.argmax(w)) == len(w) - 1
            n_amb += rec.ambiguous
            if rec.tempered:
                assert rec.ambiguous and rec.alpha_t >= 2.0
        assert res.frame in res.changed_frames.tolist()
        np.testing.assert_allclose(res.T_world_body, res.changed_poses[-1])
        # one landmark is the dominant association of at most one detection per frame
        doms = [r.landmark for r in res.associations if r.decision is Decision.EXISTING]
        assert len(doms) == len(set(doms))


def test_decoupled_backend_leaves_trajectory_at_dead_reckoning(small) -> None:
    cfg = build_config(overrides={"backend.mode": BackendMode.DECOUPLED.value})
    out = run(small, cfg)
    T = np.eye(4)
    dr = []
    for i, f in enumerate(small):
        T = f.odometry.T_prev_curr if i == 0 else T @ f.odometry.T_prev_curr
        dr.append(T)
    err = np.abs(out.summary.trajectory[:, :3, 3] - np.array(dr)[:, :3, 3]).max()
    assert err < 1e-3


def test_frames_must_increase(small) -> None:
    est = Estimator(build_config(), small.class_names, small.sensor)
    est.step(small[0])
    with pytest.raises(EstimatorError, match="frames must increase"):
        est.step(small[0])


def test_duplicate_landmarks_are_merged() -> None:
    """On an aliased world, merging (the default) folds duplicates into one landmark: fewer
    or equal duplicates and no worse association than without it, and the export points
    every detection of a merged-away landmark at the survivor."""
    ds = open_dataset("sim:aliased?frames=400&seed=2")
    off = run(ds, build_config(strategy="bpda-gmm", overrides=["landmarks.merge=false"]))
    on = run(ds, build_config(strategy="bpda-gmm"))
    assert on.summary.extra["counts"]["merged"] > 0
    assert off.summary.extra["counts"]["merged"] == 0
    assert on.metrics["duplicate_landmarks"] <= off.metrics["duplicate_landmarks"]
    assert on.metrics["association_accuracy"] >= off.metrics["association_accuracy"]
    exp = export_dict(on.summary)
    ids = {lm["id"] for lm in exp["landmarks"]}
    assert all(a["landmark"] is None or a["landmark"] in ids for a in exp["associations"])
    oracle = run(ds, build_config(strategy="oracle"))
    assert oracle.summary.extra["counts"]["merged"] == 0


def test_pose_uncertainty_adds_the_propagated_pose_covariance(small) -> None:
    """``frontend.pose_uncertainty``: ``Rw`` gains ``J P J^T`` where ``J`` is the derivative of
    the world point ``T Exp(xi) z`` with respect to the pose perturbation ``xi`` (checked by
    central differences through gtsam's ``Pose3.retract``)."""
    import gtsam

    est = Estimator(
        build_config(overrides=["frontend.pose_uncertainty=true"]), small.class_names, small.sensor
    )
    frame = next(f for f in small if len(f.detections) >= 2)
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6)) * 0.05
    P = A @ A.T + 1e-4 * np.eye(6)
    T = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.2, 0.7), np.array([1.0, -2.0, 0.5]))
    plain = est._prepare(frame, T.matrix())
    infl = est._prepare(frame, T.matrix(), P)
    for a, b, d in zip(plain, infl, frame.detections, strict=True):
        J = np.zeros((3, 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = 1e-6
            hi = T.retract(e).transformFrom(d.position)
            lo = T.retract(-e).transformFrom(d.position)
            J[:, k] = (hi - lo) / 2e-6
        np.testing.assert_allclose(b.Rw, a.Rw + J @ P @ J.T, atol=1e-9)
        np.testing.assert_allclose(b.zw, a.zw)
    out = run(small, build_config(overrides=["frontend.pose_uncertainty=true"]))
    assert out.metrics["association_accuracy"] > 0.9
