"""Tests of ``sim:handheld``, the simulated world with full SE(3) motion (docs/simulation.md).

The checks are statistical with fixed seeds and tolerances of several standard errors, so they
fail when a stated covariance is not the noise's (on any of the six odometry axes) or when the
field of view ignores the sensor's roll and pitch, and not by chance.
"""

from __future__ import annotations

import dataclasses
from functools import cache

import gtsam
import numpy as np

from bpda_slam.app.run import build_config, run
from bpda_slam.core.geometry import T_inv
from bpda_slam.core.types import SensorModel
from bpda_slam.datasets.base import InMemoryDataset
from bpda_slam.datasets.registry import open_dataset
from bpda_slam.datasets.sim import presets
from bpda_slam.datasets.sim.sensor import DetectorModel
from bpda_slam.datasets.sim.simulate import SimLog

SPEC = "sim:handheld?frames=1500"


@cache
def opened(spec: str = SPEC) -> InMemoryDataset:
    return open_dataset(spec)


def log_of(ds: InMemoryDataset) -> SimLog:
    return ds.frames.log


def _roll_pitch_deg(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = T[:, :3, :3]
    return (
        np.degrees(np.arctan2(R[:, 2, 1], R[:, 2, 2])),
        np.degrees(-np.arcsin(np.clip(R[:, 2, 0], -1.0, 1.0))),
    )


def test_handheld_is_listed_and_is_the_office_plus_clusters() -> None:
    assert "sim:handheld" in [i.name for i in presets.list_presets()]
    ds, office = opened(), open_dataset("sim:office?frames=1500")
    n = len(office.ground_truth_landmarks)
    p = presets.parse_params("handheld", {})
    assert len(ds.ground_truth_landmarks) == n + p.clusters * p.cluster_size
    # the office's objects and route (seen from above) are the office preset's
    for a, b in zip(ds.ground_truth_landmarks[:n], office.ground_truth_landmarks, strict=True):
        np.testing.assert_array_equal(a.position, b.position)
    xy = log_of(ds).T_world_body[:, :2, 3] - log_of(office).T_world_body[:, :2, 3]
    assert np.abs(xy).max() <= 0.021  # the gait's lateral sway only
    # each cluster: one class, one height (±2 cm), neighbours cluster_spacing apart
    rows = np.array([lm.position for lm in ds.ground_truth_landmarks[n:]]).reshape(
        p.clusters, p.cluster_size, 3
    )
    classes = np.array([lm.class_index for lm in ds.ground_truth_landmarks[n:]])
    assert np.all(np.ptp(classes.reshape(p.clusters, p.cluster_size), axis=1) == 0)
    assert np.all(np.ptp(rows[:, :, 2], axis=1) < 0.15)
    gaps = np.linalg.norm(np.diff(rows[:, :, :2], axis=1), axis=2)
    np.testing.assert_allclose(gaps, p.cluster_spacing, atol=0.1)


def test_poses_have_roll_pitch_and_vertical_motion() -> None:
    T = log_of(opened()).T_world_body
    R = T[:, :3, :3]
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    roll, pitch = _roll_pitch_deg(T)
    for angle in (roll, pitch):
        assert angle.std() > 3.0  # degrees
        assert 8.0 < np.abs(angle).max() < 15.0
    z = T[:, 2, 3]
    assert z.max() - z.min() > 0.2 and 0.9 < z.mean() < 1.5
    # and the motion is smooth: at 10 Hz no step rotates by more than ~8 degrees (a turn on
    # the spot, 0.8 rad/s, plus the sway)
    steps = np.einsum("nji,njk->nik", R[:-1], R[1:])
    angle = np.arccos(np.clip((np.trace(steps, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    assert np.degrees(angle).max() < 8.0


def _step_errors(log: SimLog) -> np.ndarray:
    T = log.T_world_body
    return np.array(
        [
            gtsam.Pose3.Logmap(gtsam.Pose3(T_inv(T_inv(T[t - 1]) @ T[t]) @ log.odom_T[t]))
            for t in range(1, log.num_frames)
        ]
    )


def test_every_odometry_axis_has_its_stated_variance() -> None:
    log = log_of(opened())
    xi = _step_errors(log)
    sig = np.sqrt(np.diagonal(log.odom_cov[1:], axis1=1, axis2=2))
    n = xi.shape[0]
    # whitened per axis: unit variance (fails if any axis' covariance were stated wrongly)
    np.testing.assert_allclose(np.mean((xi / sig) ** 2, axis=0), 1.0, atol=4 * np.sqrt(2.0 / n))
    # the noise is not planar: roll, pitch and height noise comparable to the heading's
    assert np.median(sig[:, :2]) > 0.3 * np.median(sig[:, 2])
    assert np.median(sig[:, 5]) > 0.5 * np.median(sig[:, 3])


def test_composed_odometry_matches_ground_truth_within_the_propagated_covariance() -> None:
    """Windows of k steps: the composed measured motion against the true one, normalised by
    the stated step covariances moved to the window's end (``Ad`` of the rest of the window,
    GTSAM's tangent order), is chi-square(6)."""
    log = log_of(opened())
    T, k = log.T_world_body, 15
    nis = []
    for start in range(1, log.num_frames - k, k):
        meas = np.eye(4)
        for t in range(start, start + k):
            meas = meas @ log.odom_T[t]
        true = T_inv(T[start - 1]) @ T[start + k - 1]
        err = gtsam.Pose3.Logmap(gtsam.Pose3(T_inv(true) @ meas))
        cov = np.zeros((6, 6))
        for t in range(start, start + k):
            rest = gtsam.Pose3(T_inv(T[t]) @ T[start + k - 1])
            Ad = rest.inverse().AdjointMap()
            cov += Ad @ log.odom_cov[t] @ Ad.T
        nis.append(err @ np.linalg.solve(cov, err))
    nis = np.array(nis)
    assert abs(nis.mean() - 6.0) < 4 * np.sqrt(12.0 / nis.shape[0])
    # a covariance stated twice too large or too small would be far outside the band
    assert 4.5 < nis.mean() < 7.5


def test_detections_lie_in_the_tilted_field_of_view() -> None:
    ds = opened()
    log = log_of(ds)
    sensor: SensorModel = ds.sensor
    fr, gt = log.det_frame, log.det_gt
    tp = gt >= 0
    lm = np.array([lm.position for lm in ds.ground_truth_landmarks])
    T = log.T_world_body[fr[tp]]
    p_body = np.einsum("nji,nj->ni", T[:, :3, :3], lm[gt[tp]] - T[:, :3, 3])
    assert sensor.visible(p_body).all()
    # The roll and pitch decide visibility: a level sensor at the same place and heading
    # would see a different set (some of these detections would be outside its view).
    heading = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    c, s = np.cos(heading), np.sin(heading)
    d = lm[gt[tp]] - T[:, :3, 3]
    level = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])
    assert (~sensor.visible(level)).sum() > 50
    # and there are landmarks in range and in the horizontal field of view that the vertical
    # one excludes (the vertical limit binds)
    wide = SensorModel(sensor.max_range, sensor.horizontal_fov_deg, 180.0)
    all_fr = np.repeat(np.arange(log.num_frames), lm.shape[0])
    all_lm = np.tile(np.arange(lm.shape[0]), log.num_frames)
    Ta = log.T_world_body[all_fr]
    pa = np.einsum("nji,nj->ni", Ta[:, :3, :3], lm[all_lm] - Ta[:, :3, 3])
    assert (wide.visible(pa) & ~sensor.visible(pa)).sum() > 0.005 * wide.visible(pa).sum()
    # false positives: in the field of view and in the body-frame band the clutter model states
    z_fp = log.det_position[~tp]
    assert sensor.visible(z_fp).all()
    p = presets.parse_params("handheld", {})
    assert np.all((z_fp[:, 2] >= -p.height) & (z_fp[:, 2] <= 2.0 - p.height))


def test_band_volume_matches_monte_carlo() -> None:
    det = DetectorModel(sensor=SensorModel(8.0, 100.0, 90.0), z_band=(-1.2, 0.8))
    rng = np.random.default_rng(0)
    n = 400_000
    box = rng.uniform([0.0, -8.0, -8.0], [8.0, 8.0, 8.0], size=(n, 3))
    inside = det.sensor.visible(box) & (box[:, 2] >= -1.2) & (box[:, 2] <= 0.8)
    mc = inside.mean() * 8.0 * 16.0 * 16.0
    assert abs(det.clutter_volume() - mc) < 4 * 8.0 * 16.0 * 16.0 * np.sqrt(inside.mean() / n)
    # the band starting at z = 0 keeps its closed form, which the general formula reproduces
    planar = DetectorModel(sensor=SensorModel(8.0, 100.0, 90.0))
    assert abs(planar._band_volume(0.0, 2.0) - planar.clutter_volume()) < 1e-9


def test_a_short_run_associates_well() -> None:
    """bpda-gmm over the first 200 frames (part of the first room row, clusters included),
    scored against the landmarks detected at least three times in them: the planar office
    scores F1 ~0.99 on its full run; 0.9 leaves room for about one error in ten landmarks
    (a merged or split row of close same-class objects) and fails if the clusters are merged
    wholesale or the tilted poses break the gating."""
    ds = open_dataset("sim:handheld?frames=200")
    gt = log_of(ds).det_gt
    seen = np.bincount(gt[gt >= 0], minlength=len(ds.ground_truth_landmarks)) >= 3
    scored = dataclasses.replace(
        ds, ground_truth_landmarks=tuple(lm for lm in ds.ground_truth_landmarks if seen[lm.id])
    )
    m = run(scored, build_config()).metrics
    assert sum(seen[120:]) >= 8  # at least two clusters are in view in these frames
    assert m["landmark_f1"] > 0.9
    assert m["ari"] > 0.95
