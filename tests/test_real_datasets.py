"""Tests of the real data sets from the gtsam wheel: ``victoria-park`` (datasets/victoria_park/)
and ``kitti00-stereo`` (datasets/kitti_stereo.py).

Counts are checked against the files as shipped (NOTES.md "Real data that ships inside the
gtsam wheel"); the conversions against independent computations (GTSAM's own stereo camera,
the file's own triangulation, the planar pose embedding); every validation rule against a
hand-made malformed file. The reference solution is computed once per session into a
temporary cache (``$BPDA_SLAM_CACHE``), so the user's cache is never touched.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import gtsam
import numpy as np
import pytest

from bpda_slam.app.run import build_config, run
from bpda_slam.core.geometry import T_inv, T_planar
from bpda_slam.core.types import is_spd
from bpda_slam.datasets import kitti_stereo as ks
from bpda_slam.datasets import victoria_park as vp
from bpda_slam.datasets.base import InMemoryDataset
from bpda_slam.datasets.registry import DatasetError, list_datasets

VP_POSES, VP_OBSERVATIONS, VP_LANDMARKS, VP_LANDMARKS_3PLUS = 6969, 3640, 151, 108
KITTI_FRAMES, KITTI_MEASUREMENTS, KITTI_LANDMARKS = 135, 88_781, 26_136


# --------------------------------------------------------------------------------------------
# Fixtures
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def vp_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A session cache directory for the Victoria Park reference (computed once here)."""
    path = tmp_path_factory.mktemp("bpda-cache")
    mp = pytest.MonkeyPatch()
    mp.setenv(vp.CACHE_ENV, str(path))
    yield path
    mp.undo()


@pytest.fixture(scope="session")
def vp_log() -> vp.VictoriaParkLog:
    return vp.parse_victoria_park(vp.gtsam_data_file(vp.DATA_FILE))


@pytest.fixture(scope="session")
def vp_full(vp_cache: Path) -> InMemoryDataset:
    return vp.open_victoria_park("", {})


@pytest.fixture(scope="session")
def kitti_log() -> ks.KittiStereoLog:
    return ks.parse_kitti_stereo()


@pytest.fixture(scope="session")
def kitti_all(kitti_log: ks.KittiStereoLog) -> InMemoryDataset:
    return ks.build_dataset(
        kitti_log, kitti_log.num_poses, {**ks.default_params(), "max_depth": math.inf}
    )


# --------------------------------------------------------------------------------------------
# victoria-park: parsing and conversion
# --------------------------------------------------------------------------------------------


def test_victoria_park_counts(vp_log: vp.VictoriaParkLog) -> None:
    assert vp_log.num_poses == VP_POSES
    assert vp_log.odometry.shape == (VP_POSES - 1, 3)
    assert vp_log.obs_frame.shape == (VP_OBSERVATIONS,)
    assert vp_log.landmark_ids.shape == (VP_LANDMARKS,)
    _, counts = np.unique(vp_log.obs_landmark, return_counts=True)
    assert int(np.sum(counts >= 3)) == VP_LANDMARKS_3PLUS
    # the file's landmark ids are not pose ids (id = first-sighting pose + 1)
    assert not set(vp_log.landmark_ids.tolist()) & set(vp_log.pose_ids.tolist())


def test_victoria_park_frames_and_covariances(vp_cache: Path, vp_log: vp.VictoriaParkLog) -> None:
    ds = vp.open_victoria_park("", {"odometry": "file"})
    assert len(ds) == VP_POSES
    assert ds.class_names == ("tree",)
    assert sum(len(f.detections) for f in ds) == VP_OBSERVATIONS
    f0 = ds[0]
    assert np.allclose(f0.odometry.T_prev_curr, np.eye(4))
    assert is_spd(f0.odometry.covariance)
    for k in (1, 2, 500, VP_POSES - 1):
        f = ds[k]
        assert f.index == k and f.stamp == float(k)
        dx, dy, dth = vp_log.odometry[k - 1]
        assert np.allclose(f.odometry.T_prev_curr, T_planar(dx, dy, dth))
        Q = f.odometry.covariance
        assert is_spd(Q)
        C = vp_log.odometry_cov[k - 1]
        # GTSAM tangent order (rx, ry, rz, tx, ty, tz): theta -> rz, x -> tx, y -> ty
        assert Q[3, 3] == C[0, 0] and Q[4, 4] == C[1, 1] and Q[2, 2] == C[2, 2]
        assert Q[3, 2] == C[0, 2] and Q[4, 3] == C[1, 0]
        assert max(Q[0, 0], Q[1, 1], Q[5, 5]) <= 1e-6
    dets = [d for f in ds for d in f.detections]
    assert all(d.has_gt and d.gt_landmark is not None for d in dets)
    assert all(is_spd(d.covariance) for d in dets[:200])
    assert {d.gt_landmark for d in dets} == set(vp_log.landmark_ids.tolist())
    # detections keep the file's Cartesian x, y (robot frame) and z = 0
    first = next(f for f in ds if f.detections).detections[0]
    m = int(np.flatnonzero(vp_log.obs_frame == vp_log.obs_frame.min())[0])
    assert np.allclose(first.position, [*vp_log.obs_xy[m], 0.0])
    assert np.allclose(first.covariance[:2, :2], vp_log.obs_cov[m])


def test_victoria_park_calibrated_odometry(
    vp_full: InMemoryDataset, vp_log: vp.VictoriaParkLog
) -> None:
    """The default ``odometry=calibrated``: the steps corrected for the systematic errors the
    self-calibration finds (no landmark ids), its noise model in the units of the file's
    detection covariance (``odometry_scale=auto``)."""
    cal = vp_full.extra["odometry_calibration"]
    model = vp.odometry_model(vp_log)
    steps = model.corrected(vp_log.odometry)
    Q3 = model.step_covariances(vp_log.odometry) * cal["odometry_scale"]
    assert cal["odometry_scale"] == pytest.approx(1.0 / model.noise.detection_scale)
    assert cal["relative_pose_scale"] == pytest.approx(model.noise.detection_scale)
    for k in (1, 500, VP_POSES - 1):
        f = vp_full[k]
        assert np.allclose(f.odometry.T_prev_curr, T_planar(*steps[k - 1]))
        Q = f.odometry.covariance
        assert Q[3, 3] == pytest.approx(Q3[k - 1, 0, 0]) and Q[2, 2] == pytest.approx(
            Q3[k - 1, 2, 2]
        )
    # what the data say (docs/datasets.md): a sideways slip and a heading drift many standard
    # errors from zero, detections far more repeatable than the file's 0.4 m^2, and per-step
    # noise well above the file's placeholder (1 cm, 2 mm, 2 mrad)
    assert cal["slip_y"] > 5 * cal["slip_y_se"] and cal["drift_theta"] > 5 * cal["drift_theta_se"]
    assert cal["detection_scale"] < 0.05
    assert cal["sigma_y"] > 0.002 and cal["pairs"] > 1000
    assert 0.8 < cal["nis_median"] < 1.8
    scaled = vp.open_victoria_park("", {"frames": "5", "odometry_scale": "2"})
    assert scaled.name == "victoria-park?frames=5&odometry_scale=2"
    np.testing.assert_allclose(
        scaled[3].odometry.covariance[3, 3], 2 * model.step_covariances(vp_log.odometry)[2, 0, 0]
    )


def test_victoria_park_states_its_odometry_units(vp_full: InMemoryDataset, tmp_path: Path) -> None:
    """The calibrated odometry's covariance is in the units of the file's detections; the data
    set states the factor back to metres and radians and that the relative gate applies
    (docs/datasets.md "Data set settings"), and the command applies it below the user's."""
    scale = vp_full.extra["odometry_calibration"]["relative_pose_scale"]
    assert vp_full.settings == {
        "frontend.relative_pose_uncertainty": True,
        "frontend.relative_pose_scale": pytest.approx(scale),
        "calibration.mode": "off",  # its covariances are the calibrated model already
    }
    assert vp.open_victoria_park("", {"frames": "5", "odometry": "file"}).settings == {}
    scaled = vp.open_victoria_park("", {"frames": "5", "odometry_scale": "4"})
    assert scaled.settings["frontend.relative_pose_scale"] == pytest.approx(0.25)

    from typer.testing import CliRunner

    from bpda_slam.app.cli import app

    runner = CliRunner()
    out = tmp_path / "r.json"
    args = ["run", "victoria-park?frames=40", "--out", str(out), "--metrics-json", "-"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "applying settings of its data" in res.stderr and "relative_pose_scale" in res.stderr
    assert json.loads(res.stdout)["frames"] == 40  # stdout stays the metrics JSON
    cfg = json.loads(out.read_text())["config"]
    assert cfg["frontend"]["relative_pose_uncertainty"] is True
    assert cfg["frontend"]["relative_pose_scale"] == pytest.approx(scale)
    assert set(cfg["dataset_settings"]) == {
        "frontend.relative_pose_uncertainty",
        "frontend.relative_pose_scale",
        "calibration.mode",
    }
    assert cfg["calibration"]["mode"] == "off"
    res = runner.invoke(app, [*args, "--no-dataset-settings"])
    assert res.exit_code == 0 and "not applied" in res.stderr
    cfg = json.loads(out.read_text())["config"]
    assert cfg["frontend"]["relative_pose_uncertainty"] is False
    assert cfg["frontend"]["relative_pose_scale"] == 1.0 and cfg["dataset_settings"] == {}


def test_victoria_park_reference(vp_full: InMemoryDataset, vp_log: vp.VictoriaParkLog) -> None:
    ds = vp_full
    assert all(f.T_world_body_gt is not None for f in ds[:50])
    gt = ds.ground_truth_landmarks
    assert gt is not None and len(gt) == VP_LANDMARKS
    assert all(g.class_index == 0 and g.position[2] == 0.0 for g in gt)
    # the reference explains the data: the median observation lies well within 1 m of its tree
    assert ds.extra["gaussian_median_residual_m"] < 0.5
    assert ds.extra["gaussian_outlier_fraction"] < 0.05
    assert ds.extra["robust_outlier_fraction"] < 0.05
    # the reference poses compose (to within the odometry noise) to the stored frames
    T = np.stack([f.T_world_body_gt for f in ds[:20]])
    steps = np.array([np.linalg.norm((T_inv(a) @ b)[:2, 3]) for a, b in itertools.pairwise(T)])
    assert np.allclose(steps, np.linalg.norm(vp_log.odometry[:19, :2], axis=1), atol=0.05)
    assert ds.sensor is not None
    assert ds.sensor.max_range >= ds.extra["max_observed_range"]


def test_victoria_park_cache(vp_full: InMemoryDataset, vp_cache: Path) -> None:
    cache = vp_cache / "victoria_park_reference.npz"
    assert cache.is_file()
    t0 = time.perf_counter()
    again = vp.open_victoria_park("", {})
    assert time.perf_counter() - t0 < 5.0  # computing takes several times longer
    assert again.extra["reference_source"] == "cache"
    for k in (0, 1234, VP_POSES - 1):
        assert np.array_equal(again[k].T_world_body_gt, vp_full[k].T_world_body_gt)
    a = np.array([g.position for g in again.ground_truth_landmarks or ()])
    b = np.array([g.position for g in vp_full.ground_truth_landmarks or ()])
    assert np.array_equal(a, b)


def _small_victoria_file(tmp_path: Path, lines: int = 400) -> Path:
    src = vp.gtsam_data_file(vp.DATA_FILE).read_text().splitlines()[:lines]
    path = tmp_path / "small.txt"
    path.write_text("\n".join(src) + "\n")
    return path


def test_cache_key_follows_the_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(vp.CACHE_ENV, str(tmp_path / "cache"))
    path = _small_victoria_file(tmp_path)
    log = vp.parse_victoria_park(path)
    first = vp.references(log)
    assert first.source == "computed"
    second = vp.references(log)
    assert second.source == "cache"
    assert np.array_equal(first.gaussian.poses, second.gaussian.poses)
    assert np.array_equal(first.robust.landmarks, second.robust.landmarks)
    path.write_text(path.read_text() + "# changed\n")  # new size, mtime and hash
    assert vp.references(vp.parse_victoria_park(path)).source == "computed"


def test_unwritable_cache_still_works(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv(vp.CACHE_ENV, str(blocker / "sub"))
    refs = vp.references(vp.parse_victoria_park(_small_victoria_file(tmp_path, 100)))
    assert refs.source.startswith("computed (not cached")


def test_victoria_park_prefix_and_params(vp_full: InMemoryDataset) -> None:
    ds = vp.open_victoria_park("", {"frames": "300"})
    assert len(ds) == 300 and ds.name == "victoria-park?frames=300"
    assert np.array_equal(ds[299].T_world_body_gt, vp_full[299].T_world_body_gt)
    seen = {d.gt_landmark for f in ds for d in f.detections}
    assert {g.id for g in ds.ground_truth_landmarks or ()} == seen
    assert vp.open_victoria_park("", {"sensor": "none", "frames": "5"}).sensor is None
    seeded = vp.open_victoria_park("", {"frames": "5", "seed": "3"})  # accepted, ignored
    assert seeded.name == "victoria-park?frames=5"
    robust = vp.open_victoria_park("", {"reference": "robust", "frames": "5"})
    assert robust.extra["reference"] == "robust"
    for params, words in [
        ({"frame": "3"}, ["unknown parameter 'frame'", "frames=0"]),
        ({"frames": "-1"}, ["'frames'"]),
        ({"frames": "x"}, ["'frames'"]),
        ({"frames": str(VP_POSES + 1)}, ["'frames'", str(VP_POSES)]),
        ({"reference": "best"}, ["'reference'", "gaussian, robust"]),
        ({"odometry": "raw"}, ["'odometry'", "calibrated, file"]),
        ({"odometry_scale": "0"}, ["'odometry_scale'"]),
        ({"odometry_scale": "x"}, ["'odometry_scale'"]),
        ({"seed": "x"}, ["'seed'"]),
    ]:
        with pytest.raises(DatasetError) as err:
            vp.open_victoria_park("", params)
        assert all(w in str(err.value) for w in words), str(err.value)
    with pytest.raises(vp.VictoriaParkError, match="unknown data set"):
        vp.open_victoria_park("other", {})


ODO = "ODOMETRY 0 1 0.1 0 0 0.0001 0 0 4e-06 0 4e-06"


@pytest.mark.parametrize(
    ("text", "words"),
    [
        (f"{ODO}\nPOSE 1 2 3\n", [":2:", "unknown tag 'POSE'"]),
        (f"{ODO}\nODOMETRY 1 2 0.1 0 0 0.0001 0 0 4e-06 0\n", [":2:", "expects 11 fields"]),
        (f"{ODO}\nODOMETRY 1 2 abc 0 0 0.0001 0 0 4e-06 0 4e-06\n", [":2:", "'dx'"]),
        (f"{ODO}\nODOMETRY 1 2 nan 0 0 0.0001 0 0 4e-06 0 4e-06\n", [":2:", "'dx'"]),
        (f"{ODO}\nODOMETRY 1.5 2 0 0 0 0.0001 0 0 4e-06 0 4e-06\n", [":2:", "'i'"]),
        (f"{ODO}\nODOMETRY 3 4 0.1 0 0 0.0001 0 0 4e-06 0 4e-06\n", [":2:", "chain"]),
        (f"{ODO}\nODOMETRY 1 0 0.1 0 0 0.0001 0 0 4e-06 0 4e-06\n", [":2:", "twice"]),
        (f"{ODO}\nODOMETRY 1 2 0.1 0 0 -1 0 0 4e-06 0 4e-06\n", [":2:", "positive definite"]),
        (f"{ODO}\nLANDMARK 1 5 3 4 0.4 0.5 0.4\n", [":2:", "positive definite"]),
        (f"{ODO}\nLANDMARK 7 5 3 4 0.4 0 0.4\n", [":2:", "'pose_id'", "not in the odometry"]),
        (f"{ODO}\nLANDMARK -1 5 3 4 0.4 0 0.4\n", [":2:", "'pose_id'"]),
        ("LANDMARK 0 5 3 4 0.4 0 0.4\n", ["no ODOMETRY"]),
    ],
)
def test_victoria_park_validation(tmp_path: Path, text: str, words: list[str]) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(vp.VictoriaParkError) as err:
        vp.parse_victoria_park(path)
    msg = str(err.value)
    assert str(path) in msg and all(w in msg for w in words), msg


def test_victoria_park_valid_small_file(tmp_path: Path) -> None:
    path = tmp_path / "ok.txt"
    path.write_text(f"# comment\n\n{ODO}\nLANDMARK 1 5 3 4 0.4 0 0.4\n")
    log = vp.parse_victoria_park(path)
    assert log.num_poses == 2 and log.obs_frame.tolist() == [1] and log.obs_line.tolist() == [4]


@pytest.mark.parametrize("strategy", ["oracle", "bpda-gmm"])
def test_victoria_park_runs(vp_full: InMemoryDataset, strategy: str) -> None:
    ds = vp.open_victoria_park("", {"frames": "500"})
    m = run(ds, build_config(strategy=strategy)).metrics
    for key in ("ate_rmse", "ate_rmse_aligned", "ari", "landmark_f1", "runtime_s"):
        assert m[key] is not None and math.isfinite(m[key]), (key, m[key])
    assert m["frames"] == 500 and m["detections"] == sum(len(f.detections) for f in ds)
    assert m["num_landmarks"] > 0
    assert m["ate_rmse"] < 10.0  # against the reference, 500 frames (~300 m) of travel
    if strategy == "oracle":
        assert m["ari"] > 0.9


# --------------------------------------------------------------------------------------------
# kitti00-stereo
# --------------------------------------------------------------------------------------------


def test_kitti_counts(kitti_log: ks.KittiStereoLog, kitti_all: InMemoryDataset) -> None:
    assert kitti_log.num_poses == KITTI_FRAMES
    assert kitti_log.meas_frame.shape == (KITTI_MEASUREMENTS,)
    assert np.unique(kitti_log.meas_landmark).shape == (KITTI_LANDMARKS,)
    ex = kitti_all.extra
    assert len(kitti_all) == KITTI_FRAMES
    assert ex["measurements"] == KITTI_MEASUREMENTS and ex["landmarks"] == KITTI_LANDMARKS
    assert ex["dropped_disparity"] == 0 and ex["dropped_depth"] == 0
    assert len(kitti_all.ground_truth_landmarks or ()) == KITTI_LANDMARKS
    # the default max_depth drops (and counts) the far points
    ds = ks.open_kitti_stereo("", {})
    d = ds.extra
    assert d["measurements"] + d["dropped_depth"] + d["dropped_disparity"] == KITTI_MEASUREMENTS
    assert 0 < d["dropped_depth"] < KITTI_MEASUREMENTS // 2
    assert d["landmarks"] == len(ds.ground_truth_landmarks or ())


def test_kitti_triangulation_reprojects(kitti_log: ks.KittiStereoLog) -> None:
    cal = kitti_log.calibration
    pixels = kitti_log.meas_pixels[::97]
    P, C = ks.triangulate(cal, pixels, 1.0)
    # our inverse projection against GTSAM's stereo camera
    K = gtsam.Cal3_S2Stereo(cal.fx, cal.fy, cal.s, cal.u0, cal.v0, cal.baseline)
    cam = gtsam.StereoCamera(gtsam.Pose3(), K)
    for p, uv in zip(P[:300], pixels[:300], strict=True):
        sp = cam.project(gtsam.Point3(*p))
        assert np.allclose([sp.uL(), sp.uR(), sp.v()], uv, atol=1e-6)
    assert np.allclose(ks.project(cal, P), pixels, atol=1e-6)
    # and against the file's own triangulation (given to ~6 significant digits)
    xyz = kitti_log.meas_file_xyz[::97]
    near = P[:, 2] < 40
    assert np.allclose(P[near], xyz[near], rtol=1e-3, atol=1e-3)
    # the covariance is J diag(sigma^2) J^T with J the Jacobian of the triangulation
    h = 1e-4
    for m in range(0, len(pixels), 500):
        J = np.zeros((3, 3))
        for a in range(3):
            e = np.zeros(3)
            e[a] = h
            J[:, a] = (
                ks.triangulate(cal, (pixels[m] + e)[None], 1.0)[0][0]
                - ks.triangulate(cal, (pixels[m] - e)[None], 1.0)[0][0]
            ) / (2 * h)
        assert np.allclose(C[m], J @ J.T, rtol=1e-5, atol=1e-9)
        assert is_spd(C[m])


def test_kitti_skew_calibration_reprojects() -> None:
    cal = ks.StereoCalibration(700.0, 690.0, 3.5, 600.0, 180.0, 0.5)
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(-10, 10, 50), rng.uniform(-3, 3, 50), rng.uniform(3, 60, 50)])
    back, _ = ks.triangulate(cal, ks.project(cal, P), 1.0)
    assert np.allclose(back, P, rtol=1e-9)


def test_kitti_frames_are_consistent(kitti_log: ks.KittiStereoLog) -> None:
    ds = ks.open_kitti_stereo("", {"frames": "4"})
    assert len(ds) == 4 and ds.name == "kitti00-stereo?frames=4"
    assert ds.class_names == ("point",)
    assert np.allclose(ds[0].odometry.T_prev_curr, np.eye(4))
    T = ds[0].odometry.T_prev_curr
    for f in ds:
        if f.index:
            T = T @ f.odometry.T_prev_curr
        assert np.allclose(T, f.T_world_body_gt, atol=1e-9)
        assert is_spd(f.odometry.covariance)
        assert f.stamp == float(kitti_log.pose_ids[f.index])
    # body convention: x forward (the camera's z), y left, z up; the car drives along +x
    assert ds[3].T_world_body_gt[0, 3] > 2.0
    # a detection mapped to the world through the reference pose equals the camera-convention
    # world point of the same measurement
    f = ds[3]
    m = np.flatnonzero(kitti_log.meas_frame == 3)
    P_cam, _ = ks.triangulate(kitti_log.calibration, kitti_log.meas_pixels[m], 1.0)
    keep = P_cam[:, 2] <= ks.DEFAULT_MAX_DEPTH
    Tc = kitti_log.T_world_cam[3]
    world_cam = P_cam[keep] @ Tc[:3, :3].T + Tc[:3, 3]
    world_body = world_cam @ ks.R_BODY_CAM.T  # world = body frame of the first (identity) pose
    z = np.array([d.position for d in f.detections])
    Tb = f.T_world_body_gt
    assert np.allclose(z @ Tb[:3, :3].T + Tb[:3, 3], world_body, atol=1e-6)
    assert [d.gt_landmark for d in f.detections] == kitti_log.meas_landmark[m][keep].tolist()
    assert ds.sensor is not None and ds.sensor.visible(z).all()
    gt_ids = {g.id for g in ds.ground_truth_landmarks or ()}
    assert {d.gt_landmark for fr in ds for d in fr.detections} == gt_ids


def test_kitti_params() -> None:
    ds = ks.open_kitti_stereo("", {"frames": "3", "max_depth": "15", "pixel_sigma": "0.5"})
    assert ds.name == "kitti00-stereo?frames=3&max_depth=15&pixel_sigma=0.5"
    assert all(d.position[0] <= 15.0 for f in ds for d in f.detections)
    for params, word in [
        ({"max_depth": "0"}, "'max_depth'"),
        ({"pixel_sigma": "-1"}, "'pixel_sigma'"),
        ({"depth": "3"}, "unknown parameter 'depth'"),
        ({"frames": "136"}, "'frames'"),
    ]:
        with pytest.raises(ks.KittiStereoError, match=word):
            ks.open_kitti_stereo("", params)


def _kitti_dir(tmp_path: Path, cal: str, poses: str, factors: str) -> Path:
    (tmp_path / ks.CALIBRATION_FILE).write_text(cal)
    (tmp_path / ks.POSES_FILE).write_text(poses)
    (tmp_path / ks.FACTORS_FILE).write_text(factors)
    return tmp_path


CAL = "718.856 718.856 0.0 607.1928 185.2157 0.5371657189"
POSE0 = "0 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"
POSE1 = "1 1 0 0 0 0 1 0 0 0 0 1 0.7 0 0 0 1"
MEAS = "0 7 322.497 299.487 11.6692 -6.64609 -4.05136 16.7814"


@pytest.mark.parametrize(
    ("cal", "poses", "factors", "file", "words"),
    [
        ("718 718 0 607 185", f"{POSE0}\n", f"{MEAS}\n", ks.CALIBRATION_FILE, ["6 fields"]),
        ("718 718 0 607 185 -1", f"{POSE0}\n", f"{MEAS}\n", ks.CALIBRATION_FILE, ["baseline"]),
        (CAL, f"{POSE0}\n1 2 3\n", f"{MEAS}\n", ks.POSES_FILE, [":2:", "17 fields"]),
        (CAL, f"{POSE1}\n{POSE0}\n", f"{MEAS}\n", ks.POSES_FILE, [":2:", "does not increase"]),
        (CAL, POSE0[:-1] + "2\n", MEAS, ks.POSES_FILE, ["last row"]),
        (CAL, POSE0.replace("0 1 0 0", "0 2 0 0", 1) + "\n", MEAS, ks.POSES_FILE, ["rotation"]),
        (CAL, f"{POSE0}\n", f"{MEAS}\n0 7 1 2\n", ks.FACTORS_FILE, [":2:", "5 fields"]),
        (CAL, f"{POSE0}\n", f"{MEAS}\n0 7 1 x 3\n", ks.FACTORS_FILE, [":2:", "'uR'"]),
        (CAL, f"{POSE0}\n", f"{MEAS}\n0 7.5 1 2 3\n", ks.FACTORS_FILE, [":2:", "'landmark_id'"]),
        (CAL, f"{POSE0}\n", f"{MEAS}\n4 7 1 2 3\n", ks.FACTORS_FILE, [":2:", "pose 4 is not"]),
    ],
)
def test_kitti_validation(
    tmp_path: Path, cal: str, poses: str, factors: str, file: str, words: list[str]
) -> None:
    d = _kitti_dir(tmp_path, cal, poses, factors)
    with pytest.raises(ks.KittiStereoError) as err:
        ks.parse_kitti_stereo(d)
    msg = str(err.value)
    assert str(d / file) in msg and all(w in msg for w in words), msg


def test_kitti_drops_bad_disparity(tmp_path: Path) -> None:
    factors = f"{MEAS}\n1 7 300 300 11\n1 8 300 301 11\n1 9 300.01 300 11\n0 9 310 300 11\n"
    log = ks.parse_kitti_stereo(_kitti_dir(tmp_path, CAL, f"{POSE0}\n{POSE1}\n", factors))
    ds = ks.build_dataset(log, 2, ks.default_params())
    assert ds.extra["dropped_disparity"] == 2  # d = 0 and d < 0
    assert ds.extra["dropped_depth"] == 1  # d = 0.01 px: Z ~ 39,000 m
    assert [len(f.detections) for f in ds] == [2, 0]


# --------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------


def test_listers() -> None:
    (a,) = vp.list_victoria_park()
    (b,) = ks.list_kitti_stereo()
    assert (a.name, b.name) == ("victoria-park", "kitti00-stereo")
    assert a.has_ground_truth and b.has_ground_truth


def test_registry_names(vp_cache: Path) -> None:
    names = {i.name for i in list_datasets()}
    if "victoria-park" not in names:
        pytest.skip("the registry does not register the real data sets yet")
    from bpda_slam.datasets.registry import open_dataset

    assert "kitti00-stereo" in names
    assert len(open_dataset("victoria-park?frames=10")) == 10
    assert len(open_dataset("kitti00-stereo?frames=2")) == 2
