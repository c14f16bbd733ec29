"""``rgbd:<scene>``: meshes, rendering, detections, odometry, cache and the end-to-end run.

Everything runs the real open3d ray caster and RGB-D odometry on tiny configurations (a few
dozen frames at 160x120 or 200x150 pixels) with the cache in a temporary directory.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from bpda_slam.core.geometry import T_inv, T_planar
from bpda_slam.core.types import is_spd
from bpda_slam.datasets.registry import DatasetError, list_datasets, open_dataset
from bpda_slam.datasets.rgbd import meshes as M
from bpda_slam.datasets.rgbd import scenes as S
from bpda_slam.datasets.rgbd.odometry import OdometryModel, RgbdOdometry, adjoint
from bpda_slam.datasets.rgbd.perception import DetectorModel, ObjectDetector
from bpda_slam.datasets.rgbd.render import Camera, DepthSensorModel, Renderer, frames_rendered
from bpda_slam.datasets.rgbd.sequence import RgbdParams, dead_reckoning, models_for, scene_for
from bpda_slam.datasets.sim.sensor import ClassifierModel, confusion_matrix

TINY = "rgbd:office?frames=40&width=200&height=150"


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory):
    mp = pytest.MonkeyPatch()
    path = tmp_path_factory.mktemp("rgbd-cache")
    mp.setenv("BPDA_SLAM_CACHE", str(path))
    yield path
    mp.undo()


@pytest.fixture(scope="module")
def tiny(cache):
    before = frames_rendered()
    ds = open_dataset(TINY)
    assert frames_rendered() - before == 40
    assert ds.extra["cache"] == "rendered"
    return ds


# ------------------------------------------------------------------------------ meshes


@pytest.mark.parametrize(
    "mesh",
    [
        M.box((0.8, 0.4, 1.2), (1.0, -2.0, 0.6)),
        M.cylinder(0.2, 0.5, (0.0, 0.0, 0.0)),
        M.frustum(0.3, 0.1, 0.4, (1.0, 1.0, 0.0)),
        M.sphere(0.5, (0.0, 1.0, 2.0)),
    ],
)
def test_primitive_normals_point_outwards(mesh: M.Mesh) -> None:
    p, n, _ = M.sample_surface(mesh, 500, np.random.default_rng(0))
    centre = 0.5 * (mesh.bounds[0] + mesh.bounds[1])
    assert np.all(np.einsum("ij,ij->i", p - centre, n) > 0)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)


# ------------------------------------------------------------------------------ classifier


def test_confusion_rows_sum_to_one_and_similar_classes_confuse_more() -> None:
    p = RgbdParams(frames=2)
    scene = scene_for("office", p)
    C = models_for(scene, p).classifier.confusion
    names = scene.class_names
    assert C.shape == (len(names), len(names))
    assert np.allclose(C.sum(axis=1), 1.0)
    assert np.all(C >= 0)
    chair, sofa, table = names.index("chair"), names.index("sofa"), names.index("table")
    assert C[chair, sofa] == pytest.approx(p.confusion)
    assert C[chair, sofa] > C[chair, table] > 0
    # sampled predictions follow the matrix
    clf = ClassifierModel(C)
    pred = clf.sample_predicted(np.random.default_rng(1), np.full(20000, chair))
    freq = np.bincount(pred, minlength=len(names)) / pred.size
    assert freq[sofa] == pytest.approx(C[chair, sofa], abs=0.01)
    assert freq[chair] == pytest.approx(C[chair, chair], abs=0.01)


# ------------------------------------------------------------------------------ occlusion


def _test_scene(bin_y: float) -> S.Scene:
    """A cabinet facing a camera at (0.5, 3) that looks along +x, and a bin behind it."""
    b = S.SceneBuilder(np.random.default_rng(0))
    b.add("cabinet", S.cabinet(), (2.5, 3.0), -math.pi / 2)
    b.add("bin", S.waste_bin(), (4.0, bin_y))
    shell = tuple(S.room_shell(8.0, 6.0, 2.6, "carpet", "plaster"))
    return S.Scene("test", tuple(b.objects), shell, np.zeros((2, 2)), ((0, 0, 0), (8, 6, 2.6)))


def _detect(scene: S.Scene, model: DetectorModel, cam: Camera):
    C = confusion_matrix(S.CLASS_NAMES, S.SIMILAR_PAIRS, 0.0, 0.0)
    det = ObjectDetector(scene, cam, model, ClassifierModel(C), np.random.default_rng(0))
    T_wb = T_planar(0.5, 3.0, 0.0)
    T_wc = T_wb @ cam.T_body_cam
    frame = Renderer(scene, cam).render(T_wc)
    depth, _ = DepthSensorModel().measure(frame, np.random.default_rng(1))
    return det, frame, det.detect(frame, depth, T_wc, np.random.default_rng(2)), T_wb, T_wc


def test_occluded_object_is_not_detected() -> None:
    cam = Camera.create(160, 120)
    model = DetectorModel(p_detect=1.0, fp_rate=0.0, min_visible=0.5)
    # fully hidden behind the cabinet: no pixels, no detection
    _, frame, dets, _, _ = _detect(_test_scene(3.0), model, cam)
    assert not np.any(frame.object == 1)
    assert dets.gt.tolist() == [0]
    # a sliver shows beside the cabinet: enough pixels, too little of the object visible
    det, frame, dets, _, T_wc = _detect(_test_scene(3.75), model, cam)
    assert np.sum(frame.object == 1) >= det.min_pixels()
    assert det.visible_fraction(frame, T_wc)[1] < model.min_visible
    assert 1 not in dets.gt
    # the filter is what drops it: without it the sliver is detected
    _, _, dets, _, _ = _detect(
        _test_scene(3.75), DetectorModel(p_detect=1.0, fp_rate=0.0, min_visible=0.0), cam
    )
    assert 1 in dets.gt
    # in the open the same bin is detected
    det, frame, dets, _, T_wc = _detect(_test_scene(4.2), model, cam)
    assert det.visible_fraction(frame, T_wc)[1] > 0.9
    assert sorted(dets.gt.tolist()) == [0, 1]


def test_detection_is_the_visible_surface_centroid_in_the_body_frame() -> None:
    cam = Camera.create(160, 120)
    scene = _test_scene(4.2)
    _, _, dets, T_wb, _ = _detect(scene, DetectorModel(p_detect=1.0, fp_rate=0.0), cam)
    cab = scene.objects[0]
    i = int(np.flatnonzero(dets.gt == 0)[0])
    p_world = T_wb[:3, :3] @ dets.position[i] + T_wb[:3, 3]
    local = cab.to_local(p_world)[0] - cab.center_local
    # inside the cabinet's box (up to depth noise), on its near half: the camera sees the
    # front face (local -y) and a little of the top
    assert np.all(np.abs(local) <= cab.half_size + 0.02)
    assert local[1] < -0.1
    assert is_spd(dets.covariance[i])
    # the covariance is largest across the ray where the points spread (the face is 0.8 m
    # wide, 1.1 m high) and never below the floor
    assert np.linalg.eigvalsh(dets.covariance[i]).min() >= 0.02**2 * 0.999


# ------------------------------------------------------------------------------ a sequence


def test_detections_lie_on_their_objects(tiny) -> None:
    scene = scene_for("office", RgbdParams(**{"frames": 40}))
    objects = {o.id: o for o in scene.objects}
    n_true = n_fp = 0
    for frame in tiny:
        T = frame.T_world_body_gt
        for d in frame.detections:
            assert d.has_gt and is_spd(d.covariance)
            assert abs(d.class_probs.sum() - 1.0) < 1e-9
            if d.gt_landmark is None:
                n_fp += 1
                continue
            n_true += 1
            obj = objects[d.gt_landmark]
            p_world = T[:3, :3] @ d.position + T[:3, 3]
            local = obj.to_local(p_world)[0] - obj.center_local
            # the centroid of visible surface points lies inside the object's box, up to the
            # depth noise at the object's distance (a few cm within 5 m)
            assert np.all(np.abs(local) <= obj.half_size + 0.06), (frame.index, obj.id, local)
    assert n_true >= 40
    assert n_fp == tiny.extra["false_positives"]
    gt_ids = {g.id for g in tiny.ground_truth_landmarks}
    assert gt_ids == set(tiny.extra["object_detections"])
    for g in tiny.ground_truth_landmarks:
        assert np.allclose(g.position, objects[g.id].center)


def test_rgbd_odometry_drift_is_bounded(tiny) -> None:
    frames = list(tiny)
    gt = np.stack([f.T_world_body_gt for f in frames])
    assert np.allclose(frames[0].odometry.T_prev_curr, gt[0])
    step_err = []
    for k in range(1, len(frames)):
        T_true = T_inv(gt[k - 1]) @ gt[k]
        E = T_inv(frames[k].odometry.T_prev_curr) @ T_true
        step_err.append(np.linalg.norm(E[:3, 3]))
        assert is_spd(frames[k].odometry.covariance)
    step_err = np.array(step_err)
    assert tiny.extra["odometry_failures"] == 0
    assert np.median(step_err) < 0.005  # 4.5 cm per step travelled
    assert step_err.max() < 0.03
    est = np.stack([f.odometry.T_prev_curr for f in frames])
    pos = gt[0].copy()
    for k in range(1, len(frames)):
        pos = pos @ est[k]
    path = np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))
    assert path > 1.0
    final = np.linalg.norm(pos[:3, 3] - gt[-1, :3, 3])
    assert final / path < 0.05
    assert tiny.extra["odometry_final_error_m"] == pytest.approx(final, rel=1e-6)
    assert tiny.extra["odometry_ate_m"] < 0.08


def test_odometry_of_a_still_camera_is_the_identity_and_covariance_is_body_frame() -> None:
    cam = Camera.create(160, 120)
    scene = _test_scene(4.2)
    frame = Renderer(scene, cam).render(T_planar(0.5, 3.0, 0.0) @ cam.T_body_cam)
    odo = RgbdOdometry(cam, OdometryModel())
    sensor = DepthSensorModel(scale=0.0, colour_sigma=0.0)
    depth, rgb = sensor.measure(frame, np.random.default_rng(0))
    assert odo.step(depth, rgb) is None
    step = odo.step(depth, rgb)
    assert step is not None and step.ok
    assert np.allclose(step.T_prev_curr, np.eye(4), atol=1e-6)
    assert step.correspondences > 0.5 * depth.size
    assert is_spd(step.covariance)
    # the adjoint used to move the covariance into the body frame is GTSAM's
    import gtsam

    assert np.allclose(adjoint(cam.T_body_cam), gtsam.Pose3(cam.T_body_cam).AdjointMap())


def test_failed_odometry_falls_back_and_is_counted() -> None:
    cam = Camera.create(160, 120)
    odo = RgbdOdometry(cam, OdometryModel())
    blank_depth = np.zeros((120, 160), dtype=np.float32)
    blank_rgb = np.zeros((120, 160, 3), dtype=np.uint8)
    assert odo.step(blank_depth, blank_rgb) is None
    step = odo.step(blank_depth, blank_rgb)
    assert step is not None and not step.ok and odo.failures == 1
    assert np.allclose(step.T_prev_curr, np.eye(4))
    assert np.sqrt(step.covariance[3, 3]) > 0.01  # broad
    assert is_spd(step.covariance)


def test_cache_hit_avoids_rendering_and_prefixes_match(tiny) -> None:
    before = frames_rendered()
    again = open_dataset(TINY)
    assert frames_rendered() == before
    assert again.extra["cache"] == "cache"
    shorter = open_dataset(TINY.replace("frames=40", "frames=25"))
    assert frames_rendered() == before and len(shorter) == 25
    for a, b in zip(shorter, tiny, strict=False):
        assert np.array_equal(a.odometry.T_prev_curr, b.odometry.T_prev_curr)
        assert [d.gt_landmark for d in a.detections] == [d.gt_landmark for d in b.detections]
        for da, db in zip(a.detections, b.detections, strict=True):
            assert np.array_equal(da.position, db.position)
    # another parameter is another key: rendered again
    open_dataset(TINY.replace("frames=40", "frames=3") + "&depth_noise=2")
    assert frames_rendered() == before + 3


def test_end_to_end_oracle_run_and_metrics(tiny) -> None:
    from bpda_slam.app.run import build_config, run

    out = run(tiny, build_config(strategy="oracle"))
    m = out.metrics
    assert m["frames"] == 40
    assert m["detections"] == sum(len(f.detections) for f in tiny)
    assert m["association_accuracy"] == pytest.approx(1.0)
    assert m["ari"] == pytest.approx(1.0)
    assert m["landmark_f1"] is not None and m["landmark_f1"] > 0.5
    assert math.isfinite(m["ate_rmse"])
    # the estimate is no worse than dead reckoning by more than noise
    dr = dead_reckoning(tiny.frames.log)
    gt = tiny.frames.log.T_world_body
    ate_dr = float(np.sqrt(np.mean(np.sum((dr[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))
    assert m["ate_rmse"] < ate_dr + 0.05


# ------------------------------------------------------------------------------ registry


def test_registry_lists_and_checks_rgbd_specs(cache) -> None:
    names = {d.name for d in list_datasets()}
    assert {"rgbd:office", "rgbd:apartment"} <= names
    with pytest.raises(DatasetError, match="unknown RGB-D scene"):
        open_dataset("rgbd:castle")
    with pytest.raises(DatasetError, match="'widht'"):
        open_dataset("rgbd:office?widht=100")
    with pytest.raises(DatasetError, match="'frames'"):
        open_dataset("rgbd:office?frames=1")


def test_apartment_renders_and_has_a_point_cloud(cache) -> None:
    ds = open_dataset("rgbd:apartment?frames=3&width=80&height=60&seed=4")
    assert len(ds) == 3 and ds.name.startswith("rgbd:apartment?seed=4")
    pts, rgb, own = (ds.extra[k] for k in ("scene_points", "scene_colors", "scene_point_objects"))
    assert pts.shape == (4000, 3) and pts.dtype == np.float64
    assert rgb.shape == (4000, 3) and rgb.dtype == np.uint8
    assert own.shape == (4000,)
    assert np.all(pts >= -0.01) and np.all(pts <= np.array([10.0, 7.0, 2.6]) + 0.01)
    assert 0 < np.mean(own >= 0) < 1  # objects and background
    assert len(np.unique(own[own >= 0])) > 10


def test_importing_the_package_does_not_import_open3d() -> None:
    code = (
        "import sys, bpda_slam.datasets.rgbd, bpda_slam.datasets.registry as r; "
        "r.list_datasets(); print('open3d' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
