"""Tests of the simulated worlds ``sim:<preset>`` (bpda_slam.datasets.sim).

Statistical checks use fixed seeds (deterministic) and tolerances of several standard errors,
so they fail when a model is wrong (for example a reported covariance that is not the noise's)
and not by chance.
"""

from __future__ import annotations

from functools import cache

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from bpda_slam.core.geometry import T_inv, transform_points
from bpda_slam.core.types import Frame
from bpda_slam.datasets.base import InMemoryDataset
from bpda_slam.datasets.registry import DatasetError, list_datasets, open_dataset
from bpda_slam.datasets.sim import presets
from bpda_slam.datasets.sim.sensor import (
    ClassifierModel,
    DetectorModel,
    OdometryNoiseModel,
    confusion_matrix,
)
from bpda_slam.datasets.sim.simulate import SimLog
from bpda_slam.datasets.sim.world import CLASS_NAMES, SIMILAR_PAIRS

PRESET_NAMES = [
    "office",
    "aliased",
    "noisy-classifier",
    "clutter",
    "phantoms",
    "handheld",
    "loop",
    "large",
]
SMALL = {
    "office": "frames=300",
    "aliased": "frames=300",
    "noisy-classifier": "frames=300",
    "clutter": "frames=300",
    "phantoms": "frames=300",
    "handheld": "frames=300",
    "loop": "frames=300&landmarks=150",
    "large": "frames=600&landmarks=1500",
}


@cache
def opened(spec: str) -> InMemoryDataset:
    """Open a data set once per test session (data sets are immutable)."""
    return open_dataset(spec)


def log_of(ds: InMemoryDataset) -> SimLog:
    return ds.frames.log


def gt_positions(ds: InMemoryDataset) -> np.ndarray:
    return np.array([lm.position for lm in ds.ground_truth_landmarks])


def gt_classes(ds: InMemoryDataset) -> np.ndarray:
    return np.array([lm.class_index for lm in ds.ground_truth_landmarks])


# --------------------------------------------------------------------------- registry, params


def test_list_presets_names_every_preset_once() -> None:
    infos = presets.list_presets()
    assert [i.name for i in infos] == [f"sim:{n}" for n in PRESET_NAMES]
    assert all(i.has_ground_truth and i.description and "\n" not in i.description for i in infos)
    assert {i.name for i in infos} <= {i.name for i in list_datasets()}


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_every_preset_opens_small(name: str) -> None:
    ds = opened(f"sim:{name}?{SMALL[name]}")
    log = log_of(ds)
    assert ds.extra["preset"] == name
    assert ds.class_names == CLASS_NAMES
    assert ds.sensor is not None and ds.sensor.max_range == 8.0
    assert log.num_detections > 2 * len(ds)  # the detector sees something on every preset
    assert np.all(np.isin(log.det_gt[log.det_gt >= 0], np.arange(len(ds.ground_truth_landmarks))))


def test_empty_name_is_office() -> None:
    ds = open_dataset("sim:?frames=20")
    assert ds.extra["preset"] == "office" and len(ds) == 20


def test_unknown_preset_names_it_and_lists_valid() -> None:
    with pytest.raises(DatasetError, match=r"sim:nowhere") as exc:
        open_dataset("sim:nowhere")
    assert all(f"sim:{n}" in str(exc.value) for n in PRESET_NAMES)


@pytest.mark.parametrize(
    ("spec", "bad"),
    [
        ("sim:office?colour=red", "'colour'"),
        ("sim:office?rows=3", "'rows'"),  # a parameter of another preset
        ("sim:office?frames=many", "'frames'"),
        ("sim:office?frames=1", "'frames'"),
        ("sim:noisy-classifier?confusion=0.8", "'confusion'"),
        ("sim:office?rooms=5", "'rooms'"),
        ("sim:loop?odom_noise=0", "'odom_noise'"),
    ],
)
def test_bad_parameter_names_it_and_lists_valid(spec: str, bad: str) -> None:
    with pytest.raises(DatasetError) as exc:
        open_dataset(spec)
    msg = str(exc.value)
    assert bad in msg
    assert "seed=1" in msg and "frames=" in msg and "fp_rate=" in msg


def test_world_that_does_not_fit_is_an_error() -> None:
    with pytest.raises(DatasetError, match="landmarks"):
        open_dataset("sim:office?landmarks=3000&frames=10")


def test_overrides_are_applied_and_the_name_reopens_the_same_data() -> None:
    ds = open_dataset("sim:aliased?seed=4&landmarks=30&rows=3&frames=200&fp_rate=1.5&fov=80")
    p = ds.extra["params"]
    assert (len(ds), len(ds.ground_truth_landmarks)) == (200, 30)
    assert (p["seed"], p["rows"], p["fp_rate"], p["fov"]) == (4, 3, 1.5, 80.0)
    assert ds.sensor.horizontal_fov_deg == 80.0
    assert len(np.unique(gt_classes(ds))) <= 3
    again = open_dataset(ds.name)
    assert again.extra == ds.extra
    np.testing.assert_array_equal(log_of(again).det_position, log_of(ds).det_position)


def test_registry_seed_argument_overrides_the_spec() -> None:
    ds = open_dataset("sim:office?seed=9&frames=30", seed=5)
    assert ds.extra["params"]["seed"] == 5
    assert ds.name.startswith("sim:office?seed=5")


# --------------------------------------------------------------------------- determinism


def _assert_logs_equal(a: SimLog, b: SimLog) -> None:
    for field in SimLog.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


@pytest.mark.parametrize("name", ["office", "aliased", "loop"])
def test_same_seed_gives_identical_data(name: str) -> None:
    spec = f"sim:{name}?seed=3&{SMALL[name]}"
    a, b = open_dataset(spec), open_dataset(spec)
    _assert_logs_equal(log_of(a), log_of(b))
    np.testing.assert_array_equal(gt_positions(a), gt_positions(b))
    fa, fb = a[len(a) // 2], b[len(b) // 2]
    assert len(fa.detections) == len(fb.detections)
    for da, db in zip(fa.detections, fb.detections, strict=True):
        np.testing.assert_array_equal(da.position, db.position)
        np.testing.assert_array_equal(da.class_probs, db.class_probs)


@pytest.mark.parametrize("name", ["office", "loop"])
def test_different_seed_gives_different_data(name: str) -> None:
    a = opened(f"sim:{name}?seed=1&{SMALL[name]}")
    b = opened(f"sim:{name}?seed=2&{SMALL[name]}")
    assert not np.allclose(gt_positions(a)[:10], gt_positions(b)[:10])
    assert not np.allclose(log_of(a).odom_T[1:20], log_of(b).odom_T[1:20])


def test_world_does_not_depend_on_frames_and_fp_rate_leaves_true_detections() -> None:
    short = opened("sim:office?frames=300")
    longer = opened("sim:office?frames=1000")
    np.testing.assert_array_equal(gt_positions(short), gt_positions(longer))
    np.testing.assert_array_equal(log_of(short).T_world_body, log_of(longer).T_world_body[:300])
    cl = opened("sim:office?frames=300&fp_rate=2.5")
    a, b = log_of(short), log_of(cl)
    np.testing.assert_array_equal(a.odom_T, b.odom_T)
    key = np.lexsort((a.det_position[:, 0], a.det_gt))
    tp_a = a.det_position[key][a.det_gt[key] >= 0]
    key = np.lexsort((b.det_position[:, 0], b.det_gt))
    tp_b = b.det_position[key][b.det_gt[key] >= 0]
    np.testing.assert_array_equal(tp_a, tp_b)


# --------------------------------------------------------------------------- frames contract


def test_frames_follow_the_contract() -> None:
    ds = opened("sim:clutter?frames=120")
    log = log_of(ds)
    frames = list(ds)
    assert len(frames) == len(ds) == 120
    assert ds[-1].index == 119 and [f.index for f in ds[10:13]] == [10, 11, 12]
    with pytest.raises(IndexError):
        ds[120]
    for i, f in enumerate(frames):
        assert isinstance(f, Frame) and f.index == i
        assert f.stamp == pytest.approx(i / 10.0)
        np.testing.assert_array_equal(f.T_world_body_gt, log.T_world_body[i])
        assert len(f.detections) == log.det_offsets[i + 1] - log.det_offsets[i]
        for d in f.detections:
            assert d.has_gt and (d.gt_landmark is None or d.gt_landmark >= 0)
            assert d.class_probs.shape == (len(CLASS_NAMES),)
            assert d.score == pytest.approx(d.class_probs.max())
    # Frame 0's delta is the initial pose (DESIGN.md §6), with a tiny covariance.
    np.testing.assert_allclose(frames[0].odometry.T_prev_curr, frames[0].T_world_body_gt)
    assert np.max(frames[0].odometry.covariance) < 1e-6
    assert not np.allclose(frames[0].T_world_body_gt, np.eye(4))
    # Planar ground truth embedded in SE(3).
    T = log.T_world_body
    np.testing.assert_allclose(T[:, 2, 3], 0.0)
    np.testing.assert_allclose(T[:, 2, :3], np.tile([0.0, 0.0, 1.0], (len(ds), 1)), atol=1e-12)
    n_fp = sum(d.gt_landmark is None for f in frames for d in f.detections)
    assert n_fp == int(np.sum(log.det_gt < 0)) > 0


def test_false_positives_are_not_always_last_in_a_frame() -> None:
    log = log_of(opened("sim:clutter?frames=300"))
    fp_rows = np.flatnonzero(log.det_gt < 0)
    last_rows = log.det_offsets[1:][log.det_frame[fp_rows]] - 1
    assert np.mean(fp_rows == last_rows) < 0.8


# --------------------------------------------------------------------------- consistency


def test_ground_truth_replay_recovers_the_landmarks_within_noise() -> None:
    """Detections mapped to the world with the GT pose average to the GT landmark."""
    ds = opened("sim:office?frames=300")
    sums: dict[int, list] = {}
    for f in ds:
        R = f.T_world_body_gt[:3, :3]
        for d in f.detections:
            if d.gt_landmark is None:
                continue
            acc = sums.setdefault(d.gt_landmark, [np.zeros(3), np.zeros((3, 3)), 0])
            acc[0] += transform_points(f.T_world_body_gt, d.position)
            acc[1] += R @ d.covariance @ R.T
            acc[2] += 1
    gt = gt_positions(ds)
    d2, z = [], []
    for j, (s, cov_sum, n) in sums.items():
        err = s / n - gt[j]
        cov_mean = cov_sum / n**2  # covariance of the mean of independent detections
        d2.append(err @ np.linalg.solve(cov_mean, err))
        z.append(err / np.sqrt(np.diag(cov_mean)))
    d2, z = np.array(d2), np.concatenate(z)
    assert len(d2) > 40
    assert np.max(np.abs(z)) < 4.5  # every landmark within 4.5 standard errors on every axis
    # Mahalanobis of the mean error is chi-square(3): mean 3, std of the mean sqrt(6 / L).
    assert abs(np.mean(d2) - 3.0) < 4 * np.sqrt(6.0 / len(d2))


def test_detection_noise_is_anisotropic_and_grows_with_range() -> None:
    log = log_of(opened("sim:office?frames=300"))
    rng = np.linalg.norm(log.det_position, axis=1)
    evals, evecs = np.linalg.eigh(log.det_covariance)
    u = log.det_position / rng[:, None]
    along = np.abs(np.sum(evecs[:, :, 2] * u, axis=1))  # largest axis vs bearing
    assert np.median(along) > 0.99
    assert np.all(evals[:, 2] > 1.5 * evals[:, 0])
    near, far = rng < 3.0, rng > 6.0
    assert np.mean(evals[far, 2]) > 3 * np.mean(evals[near, 2])
    # Detection noise scale is applied.
    log2 = log_of(opened("sim:office?frames=300&detection_noise=2"))
    ratio = np.median(np.trace(log2.det_covariance, axis1=1, axis2=2)) / np.median(
        np.trace(log.det_covariance, axis1=1, axis2=2)
    )
    assert ratio == pytest.approx(4.0, rel=0.15)


def _step_errors(log: SimLog) -> tuple[np.ndarray, np.ndarray]:
    """Tangent error xi = Log(T_true^-1 T_meas) (F-1, 6) and its Mahalanobis squared."""
    T = log.T_world_body
    xi, d2 = [], []
    for t in range(1, log.num_frames):
        true = T_inv(T[t - 1]) @ T[t]
        e = gtsam.Pose3.Logmap(gtsam.Pose3(T_inv(true) @ log.odom_T[t]))
        xi.append(e)
        d2.append(e @ np.linalg.solve(log.odom_cov[t], e))
    return np.array(xi), np.array(d2)


def test_single_odometry_steps_are_consistent_with_their_covariance() -> None:
    log = log_of(opened("sim:loop?frames=1500&landmarks=150"))
    xi, d2 = _step_errors(log)
    n = d2.shape[0]
    assert abs(np.mean(d2) - 6.0) < 4 * np.sqrt(12.0 / n)  # chi-square(6): var 12
    # Every axis separately has unit variance after whitening.
    sig = np.sqrt(np.diagonal(log.odom_cov[1:], axis1=1, axis2=2))
    np.testing.assert_allclose(np.var(xi / sig, axis=0), 1.0, atol=4 * np.sqrt(2.0 / n))
    for c in log.odom_cov:
        np.linalg.cholesky(c)


def test_odometry_noise_is_proportional_to_motion() -> None:
    model = OdometryNoiseModel()
    still = model.sigmas(np.array([0.0]), np.array([0.0]))[0]
    moving = model.sigmas(np.array([1.0]), np.array([1.0]))[0]
    assert np.all(still > 0)
    assert moving[3] == pytest.approx(0.02 + still[3]) and moving[4] == moving[3]
    assert moving[2] == pytest.approx(np.radians(1.0) + still[2])
    twice = OdometryNoiseModel(scale=2.0).sigmas(np.array([1.0]), np.array([1.0]))[0]
    np.testing.assert_allclose(twice, 2 * moving)


def _dead_reckoning_error(log: SimLog) -> tuple[np.ndarray, np.ndarray]:
    """Position error of composed odometry and distance travelled, per frame."""
    T = log.odom_T[0].copy()
    err = [0.0]
    for t in range(1, log.num_frames):
        T = T @ log.odom_T[t]
        err.append(float(np.linalg.norm(T[:3, 3] - log.T_world_body[t, :3, 3])))
    steps = np.linalg.norm(np.diff(log.T_world_body[:, :3, 3], axis=0), axis=1)
    return np.array(err), np.concatenate([[0.0], np.cumsum(steps)])


def test_composed_odometry_drifts_with_distance() -> None:
    early, late = [], []
    for seed in (1, 2, 3, 4):
        err, dist = _dead_reckoning_error(log_of(opened(f"sim:loop?seed={seed}&frames=2000")))
        early.append(err[np.searchsorted(dist, 0.25 * dist[-1])])
        late.append(err[-1])
    assert np.mean(late) > 1.0  # metres after ~200 m: real drift
    assert np.mean(late) > 2.5 * np.mean(early)  # grows faster than linearly (heading drift)
    # More odometry noise drifts more.
    calm = [
        _dead_reckoning_error(log_of(opened(f"sim:loop?seed={s}&frames=2000&odom_noise=0.5")))[0][
            -1
        ]
        for s in (1, 2, 3, 4)
    ]
    assert np.mean(calm) < 0.4 * np.mean(late)


# --------------------------------------------------------------------------- sensor model


def test_true_detections_respect_the_sensor_model() -> None:
    ds = opened("sim:office?frames=300")
    log = log_of(ds)
    tp = log.det_gt >= 0
    f = log.det_frame[tp]
    T = log.T_world_body[f]
    p_world = gt_positions(ds)[log.det_gt[tp]]
    p_body = np.einsum("nji,nj->ni", T[:, :3, :3], p_world - T[:, :3, 3])
    assert np.all(ds.sensor.visible(p_body))
    # The reported covariance is the noise's: the Mahalanobis squared of every detection's error
    # is chi-square(3) (mean 3, variance 6).
    e = log.det_position[tp] - p_body
    d2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(log.det_covariance[tp]), e)
    assert abs(np.mean(d2) - 3.0) < 4 * np.sqrt(6.0 / d2.size)
    assert np.mean(d2 > 7.815) == pytest.approx(0.05, abs=4 * np.sqrt(0.05 * 0.95 / d2.size))


def test_detection_probability_decreases_with_range() -> None:
    ds = opened("sim:office?frames=300")
    log = log_of(ds)
    gt = gt_positions(ds)
    seen_r, det_r = [], []
    for t in range(log.num_frames):
        T = log.T_world_body[t]
        p_body = transform_points(T_inv(T), gt)
        vis = np.flatnonzero(ds.sensor.visible(p_body))
        ids = log.det_gt[log.det_offsets[t] : log.det_offsets[t + 1]]
        r = np.linalg.norm(p_body[vis], axis=1)
        seen_r.append(r)
        det_r.append(r[np.isin(vis, ids)])
    seen, det = np.concatenate(seen_r), np.concatenate(det_r)
    model = DetectorModel(ds.sensor)
    for lo, hi in [(0.0, 3.0), (3.0, 6.0), (6.0, 8.0)]:
        s = (seen >= lo) & (seen < hi)
        rate = np.sum((det >= lo) & (det < hi)) / np.sum(s)
        expected = np.mean(model.detection_probability(seen[s]))
        assert rate == pytest.approx(expected, abs=4 * np.sqrt(expected * (1 - expected) / s.sum()))
    assert np.mean(model.detection_probability(np.array([7.5]))) < 0.7


def test_false_positives_match_the_rate_and_lie_in_the_field_of_view() -> None:
    ds = opened("sim:clutter?frames=1000&landmarks=40")
    log = log_of(ds)
    fp = log.det_gt < 0
    per_frame = np.bincount(log.det_frame[fp], minlength=len(ds))
    assert per_frame.mean() == pytest.approx(2.5, abs=4 * np.sqrt(2.5 / len(ds)))
    assert per_frame.var() == pytest.approx(2.5, rel=0.2)  # Poisson
    # The reported covariance of a false positive is the noise model's at its position.
    model = DetectorModel(ds.sensor)
    np.testing.assert_allclose(log.det_covariance[fp], model.covariance(log.det_position[fp]))
    p = log.det_position[fp]
    assert np.all(ds.sensor.visible(p)) and np.all((p[:, 2] >= 0) & (p[:, 2] <= 2.0))
    # Uniform in volume: the fraction beyond half the range is the volume fraction.
    v_near = DetectorModel(
        type(ds.sensor)(4.0, ds.sensor.horizontal_fov_deg, ds.sensor.vertical_fov_deg)
    ).clutter_volume()
    far_fraction = 1 - v_near / model.clutter_volume()
    got = np.mean(np.linalg.norm(p, axis=1) > 4.0)
    assert got == pytest.approx(far_fraction, abs=4 * np.sqrt(far_fraction / p.shape[0]))
    assert ds.extra["clutter_intensity"] == pytest.approx(2.5 / model.clutter_volume())
    none = log_of(opened("sim:office?frames=300&fp_rate=0"))
    assert np.all(none.det_gt >= 0)


def test_clutter_volume_matches_monte_carlo() -> None:
    from bpda_slam.core.types import SensorModel

    sensor = SensorModel(8.0, 100.0, 90.0)
    model = DetectorModel(sensor)
    rng = np.random.default_rng(0)
    p = rng.uniform([-8, -8, -8], [8, 8, 8], (400_000, 3))
    inside = sensor.visible(p) & (p[:, 2] >= 0) & (p[:, 2] <= 2.0)
    assert model.clutter_volume() == pytest.approx(16**3 * inside.mean(), rel=0.02)


# --------------------------------------------------------------------------- classifier


def test_confusion_matrix_rows_are_distributions() -> None:
    C = confusion_matrix(CLASS_NAMES, SIMILAR_PAIRS, 0.3, 0.02)
    np.testing.assert_allclose(C.sum(axis=1), 1.0)
    i, j = CLASS_NAMES.index("chair"), CLASS_NAMES.index("sofa")
    assert C[i, j] == pytest.approx(0.3) and C[i, i] == pytest.approx(0.68)
    np.testing.assert_allclose(C, C.T)


@settings(max_examples=40, deadline=None)
@given(
    c=st.floats(0.0, 0.5),
    b=st.floats(0.0, 0.4),
    seed=st.integers(0, 2**32 - 1),
)
def test_classifier_outputs_are_distributions_for_any_confusion(
    c: float, b: float, seed: int
) -> None:
    C = confusion_matrix(CLASS_NAMES, SIMILAR_PAIRS, c, b)
    assert np.all(C >= -1e-12)
    np.testing.assert_allclose(C.sum(axis=1), 1.0)
    model = ClassifierModel(C)
    rng = np.random.default_rng(seed)
    pred = model.sample_predicted(rng, rng.integers(0, len(CLASS_NAMES), 50))
    probs, q = model.sample_probabilities(rng, pred)
    assert np.all((pred >= 0) & (pred < len(CLASS_NAMES)))
    assert np.all(probs >= 0) and np.all(np.isfinite(probs))
    np.testing.assert_allclose(probs.sum(axis=1), 1.0)
    assert np.all(q >= 0.5)


def test_class_probabilities_are_peaked_on_the_predicted_class() -> None:
    model = ClassifierModel(confusion_matrix(CLASS_NAMES, SIMILAR_PAIRS, 0.3, 0.02))
    rng = np.random.default_rng(0)
    true = rng.integers(0, len(CLASS_NAMES), 20_000)
    pred = model.sample_predicted(rng, true)
    probs, score = model.sample_probabilities(rng, pred)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0)
    assert np.all(probs >= 0)
    np.testing.assert_array_equal(np.argmax(probs, axis=1), pred)
    np.testing.assert_array_equal(score, probs.max(axis=1))
    # The residual mass goes mostly to the similar partner of the predicted class.
    partner = {CLASS_NAMES.index(a): CLASS_NAMES.index(b) for a, b in SIMILAR_PAIRS}
    partner |= {b: a for a, b in partner.items()}
    p_partner = probs[np.arange(pred.size), [partner[k] for k in pred]]
    second = np.sort(probs, axis=1)[:, -2]
    assert np.mean(p_partner == second) > 0.6


def test_noisy_classifier_confuses_similar_classes_30_percent() -> None:
    ds = opened("sim:noisy-classifier?frames=1200&landmarks=80")
    log = log_of(ds)
    tp = log.det_gt >= 0
    true, top = log.det_true_class[tp], np.argmax(log.det_probs[tp], axis=1)
    np.testing.assert_array_equal(true, gt_classes(ds)[log.det_gt[tp]])
    C = np.array(ds.extra["confusion_matrix"])
    checked = 0
    for a, b in SIMILAR_PAIRS:
        ia, ib = CLASS_NAMES.index(a), CLASS_NAMES.index(b)
        for k, other in ((ia, ib), (ib, ia)):
            m = true == k
            if m.sum() < 200:
                continue
            tol = 4 * np.sqrt(0.3 * 0.7 / m.sum())
            assert np.mean(top[m] == other) == pytest.approx(0.3, abs=tol), (a, b)
            assert np.mean(top[m] == k) == pytest.approx(C[k, k], abs=tol)
            checked += 1
    assert checked >= 3
    # The office classifier confuses them far less.
    office = log_of(opened("sim:office?frames=300"))
    t = office.det_gt >= 0
    chair, sofa = CLASS_NAMES.index("chair"), CLASS_NAMES.index("sofa")
    m = office.det_true_class[t] == chair
    assert np.mean(np.argmax(office.det_probs[t][m], axis=1) == sofa) < 0.1


# --------------------------------------------------------------------------- worlds


def test_aliased_rows_hold_same_class_objects_one_metre_apart() -> None:
    ds = opened("sim:aliased?frames=300")
    p, c = gt_positions(ds), gt_classes(ds)
    tree = cKDTree(p[:, :2])
    dist, idx = tree.query(p[:, :2], k=2)
    nearest, j = dist[:, 1], idx[:, 1]
    assert np.all(np.abs(nearest - 1.0) < 0.15)
    assert np.all(c[j] == c)  # the nearest object is an identical one
    rows = np.round(p[:, 1] / 3.0).astype(int)
    for r in np.unique(rows):
        assert np.unique(c[rows == r]).size == 1
        assert np.ptp(p[rows == r, 2]) < 0.2  # same height too
    assert np.unique(rows).size == 4
    # Spacing parameter is applied.
    wide = gt_positions(opened("sim:aliased?frames=300&spacing=2"))
    d, _ = cKDTree(wide[:, :2]).query(wide[:, :2], k=2)
    assert np.median(d[:, 1]) == pytest.approx(2.0, abs=0.1)


@pytest.mark.parametrize("name", ["office", "loop", "large"])
def test_other_worlds_keep_landmarks_apart_and_off_the_route(name: str) -> None:
    ds = opened(f"sim:{name}?{SMALL[name]}")
    p = gt_positions(ds)
    d, _ = cKDTree(p[:, :2]).query(p[:, :2], k=2)
    assert np.min(d[:, 1]) >= 0.6 - 1e-9
    assert np.all((p[:, 2] >= 0.0) & (p[:, 2] <= 2.0))
    route = log_of(ds).T_world_body[:, :2, 3]
    dr, _ = cKDTree(route).query(p[:, :2])
    assert np.min(dr) > 0.5
    assert len(np.unique(gt_classes(ds))) >= 6  # mixed furniture


def test_routes_close_a_loop_and_revisit() -> None:
    for name in ("office", "aliased", "loop"):
        ds = opened(f"sim:{name}")  # defaults: longer than one lap
        log = log_of(ds)
        lap = ds.extra["lap_frames"]
        assert lap < len(ds), name
        start, back = log.T_world_body[0, :2, 3], log.T_world_body[lap - 1, :2, 3]
        assert np.linalg.norm(back - start) < 0.5, name
        steps = np.linalg.norm(np.diff(log.T_world_body[:, :2, 3], axis=0), axis=1)
        assert np.max(steps) <= ds.extra["params"]["speed"] / 10.0 + 1e-9


def test_large_scales_to_thousands_of_landmarks_quickly() -> None:
    import time

    t0 = time.perf_counter()
    ds = open_dataset("sim:large?landmarks=4000&frames=4000")
    elapsed = time.perf_counter() - t0
    assert len(ds.ground_truth_landmarks) == 4000 and len(ds) == 4000
    assert elapsed < 10.0
    assert len(ds[3999].detections) == log_of(ds).det_offsets[-1] - log_of(ds).det_offsets[-2]
