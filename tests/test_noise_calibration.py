"""Noise calibration from re-observations (core/noise_calibration/, DESIGN.md §2.9): the fit
recovers known scale factors on planar and 3D motion, honest covariances stay put, too little
data keeps the stated model, and the estimator's switch replaces the back-end's factors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bpda_slam.core.backend import Backend
from bpda_slam.core.config import CalibrationMode, Config, apply_overrides
from bpda_slam.core.estimator import Estimator
from bpda_slam.core.metrics import evaluate_run
from bpda_slam.core.noise_calibration import (
    NoiseCalibration,
    NoiseScales,
    ReobservationCollector,
    fit_scales,
    push_frame,
)
from bpda_slam.core.pipeline import run_pipeline
from bpda_slam.core.types import Odometry
from bpda_slam.datasets.base import InMemoryDataset
from bpda_slam.datasets.registry import open_dataset
from bpda_slam.datasets.sim.presets import models_for, parse_params
from bpda_slam.datasets.sim.sensor import OdometryNoiseModel
from bpda_slam.datasets.sim.simulate import SimFrames, simulate
from bpda_slam.datasets.sim.world import CLASS_NAMES, World

KAPPA_TOL = 0.1  # relative error allowed on the detection scale
ODOMETRY_TOL = 0.35  # relative error allowed on an identified odometry scale


def scaled(ds: InMemoryDataset, odometry: float, detections: float) -> InMemoryDataset:
    """A copy of ``ds`` whose stated covariances are the true ones times the factors (the
    data themselves unchanged; frame 0's initial-pose covariance kept)."""
    frames = []
    for f in ds:
        odo = f.odometry
        if f.index:
            odo = Odometry(odo.T_prev_curr, odo.covariance * odometry)
        dets = tuple(
            dataclasses.replace(d, covariance=d.covariance * detections) for d in f.detections
        )
        frames.append(dataclasses.replace(f, odometry=odo, detections=dets))
    return InMemoryDataset(
        name=f"{ds.name} x{odometry}/x{detections}",
        class_names=ds.class_names,
        frames=frames,
        sensor=ds.sensor,
        ground_truth_landmarks=ds.ground_truth_landmarks,
    )


def collect(frames) -> ReobservationCollector:
    c = ReobservationCollector()
    for f in frames:
        push_frame(c, f)
    return c


@pytest.fixture(scope="module")
def planar() -> InMemoryDataset:
    """A planar office whose odometry noise is large against the detections' (so that the
    re-observations see it): odometry x8, detections x0.5 of the defaults."""
    return open_dataset("sim:office?frames=500&odom_noise=8&detection_noise=0.5&seed=3")


def world_3d(frames: int = 300, seed: int = 0) -> World:
    """A body that circles a 4 m-radius ring of objects while it climbs, rolls and pitches
    (up to ~0.25 rad), at 10 Hz."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / 10.0
    yaw = 0.25 * t
    roll = 0.25 * np.sin(0.9 * t)
    pitch = 0.2 * np.sin(0.6 * t + 1.0)
    T = np.zeros((frames, 4, 4))
    for i in range(frames):
        cy, sy = np.cos(yaw[i]), np.sin(yaw[i])
        cp, sp = np.cos(pitch[i]), np.sin(pitch[i])
        cr, sr = np.cos(roll[i]), np.sin(roll[i])
        Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        T[i, :3, :3] = Rz @ Ry @ Rx
        T[i, :3, 3] = [3.0 * np.cos(yaw[i]), 3.0 * np.sin(yaw[i]), 0.5 * np.sin(0.4 * t[i])]
        T[i, 3, 3] = 1.0
    n = 40
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = rng.uniform(4.5, 8.0, n)
    pos = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-1.5, 2.0, n)])
    classes = rng.integers(0, len(CLASS_NAMES), n)
    return World(CLASS_NAMES, pos, classes, T, t, frames)


@pytest.fixture(scope="module")
def spatial() -> InMemoryDataset:
    """:func:`world_3d` simulated with strong odometry noise on every axis (roll and pitch
    included) and precise detections."""
    world = world_3d()
    p = parse_params("office", {"max_range": "9", "fov": "360", "vertical_fov": "180"})
    detector, classifier, _ = models_for(p)
    detector = dataclasses.replace(detector, scale=0.5, fp_rate=0.0)
    odometry = OdometryNoiseModel(scale=6.0, floor_tilt=1e-3)
    log = simulate(world, detector, classifier, odometry, np.random.SeedSequence(5))
    return InMemoryDataset("3d", world.class_names, SimFrames(log))


def test_3d_world_moves_out_of_plane(spatial: InMemoryDataset) -> None:
    T = np.stack([f.T_world_body_gt for f in spatial])
    roll = np.arctan2(T[:, 2, 1], T[:, 2, 2])
    assert np.ptp(roll) > 0.4 and np.ptp(T[:, 2, 3]) > 0.8


@pytest.mark.parametrize("which", ["planar", "spatial"])
@pytest.mark.parametrize(("odometry", "detections"), [(1.0, 1.0), (0.1, 0.25), (10.0, 4.0)])
def test_fit_recovers_known_scales(
    which: str, odometry: float, detections: float, request: pytest.FixtureRequest
) -> None:
    ds = scaled(request.getfixturevalue(which), odometry, detections)
    res = fit_scales(collect(ds).terms())
    assert res.calibrated, res.message
    if odometry != 1.0:  # the data reject the wrongly stated odometry covariance
        assert "rotation" not in res.fixed and "translation" not in res.fixed, res.message
    # the stated covariance is x(odometry) the true one: the fit's factor undoes it
    assert res.scales.detection * detections == pytest.approx(1.0, rel=KAPPA_TOL)
    common = np.sqrt(res.scales.rotation * res.scales.translation) * odometry
    assert common == pytest.approx(1.0, rel=ODOMETRY_TOL), res.as_dict()
    assert res.dim == 3
    # consistency: the calibrated model's NIS is the dimension, the stated one's is not
    # when the stated covariances are off
    assert res.nis["detection_calibrated"] == pytest.approx(3.0, rel=0.15)
    assert res.nis["odometry_calibrated"] == pytest.approx(3.0, rel=0.2)
    if detections == 0.25:
        assert res.nis["detection_stated"] > 5.0
        assert "too small" in res.sentences()[0]


def test_planar_data_drop_the_silent_axis(planar: InMemoryDataset) -> None:
    """Detections at z = 0 and in-plane odometry (a planar data set embedded in SE(3)): the
    z innovations are all zero and the fit uses the two in-plane axes."""
    frames = []
    for f in planar:
        T = f.odometry.T_prev_curr.copy()
        yaw = np.arctan2(T[1, 0], T[0, 0])
        T[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
        T[2, 3] = 0.0
        dets = tuple(
            dataclasses.replace(d, position=d.position * np.array([1.0, 1.0, 0.0]))
            for d in f.detections
        )
        frames.append(
            dataclasses.replace(f, odometry=Odometry(T, f.odometry.covariance), detections=dets)
        )
    res = fit_scales(collect(frames).terms())
    assert res.calibrated and res.dim == 2
    assert res.scales.detection == pytest.approx(1.0, rel=KAPPA_TOL)


def test_too_little_data_keeps_the_stated_model(planar: InMemoryDataset) -> None:
    res = fit_scales(collect(list(planar)[:8]).terms(), min_pairs=200)
    assert not res.calibrated
    assert res.scales == NoiseScales()
    assert "stated covariances kept" in res.message and "only" in res.message
    # and through the estimator: the report says so and nothing was switched
    cfg = apply_overrides(Config(), {"calibration.mode": "auto", "calibration.min_pairs": 10**6})
    est = Estimator(cfg, planar.class_names, planar.sensor)
    for f in list(planar)[:60]:
        est.step(f)
    report = est.calibration_report()
    assert report["switch_frame"] is None and report["in_use"]["detection_scale"] == 1.0
    assert "stated covariances kept" in str(report["summary"])


def _run(ds: InMemoryDataset, mode: str, **overrides: object) -> tuple[Estimator, dict]:
    cfg = apply_overrides(Config(), {"calibration.mode": mode, **overrides})
    est = Estimator(cfg, ds.class_names, ds.sensor)
    summary = run_pipeline(ds, est)
    return est, evaluate_run(ds, summary, cfg.metrics.match_radius)


@pytest.fixture(scope="module")
def office() -> InMemoryDataset:
    """An office whose odometry drifts enough against the detections' noise for the
    re-observations to measure it within 300 frames."""
    return open_dataset("sim:office?frames=300&seed=2&odom_noise=6&detection_noise=0.6")


@pytest.fixture(scope="module")
def office_off(office: InMemoryDataset) -> dict:
    return _run(office, "off")[1]


@pytest.fixture(scope="module")
def office_scaled(office: InMemoryDataset) -> tuple[InMemoryDataset, Estimator, dict]:
    """The office with odometry stated x10 (underconfident) and detections x0.25
    (overconfident), run with calibration on."""
    ds = scaled(office, 10.0, 0.25)
    est, m = _run(ds, "auto", **{"calibration.min_pairs": 100})
    return ds, est, m


def test_honest_covariances_auto_matches_off(office: InMemoryDataset, office_off: dict) -> None:
    off = office_off
    _, auto = _run(office, "auto")
    assert auto["calibration_detection_scale"] == pytest.approx(1.0, rel=0.25)
    assert abs(auto["landmark_f1"] - off["landmark_f1"]) <= 0.02
    assert abs(auto["ari"] - off["ari"]) <= 0.02
    assert auto["ate_rmse"] <= 1.2 * off["ate_rmse"] + 0.01
    # the consistency numbers are on every run, off included
    for m in (off, auto):
        assert m["nis_dim"] == 3 and m["nis_detection_stated"] == pytest.approx(3.0, rel=0.15)
        assert isinstance(m["calibration_summary"], str)
    assert off["calibration_mode"] == "off" and off["calibration_switch_frame"] is None


def test_switch_replaces_the_backend_factors(
    office_scaled: tuple[InMemoryDataset, Estimator, dict], office_off: dict
) -> None:
    """The estimator switches early, and afterwards every semantic factor in the back-end,
    those added before the switch included, carries the calibrated covariance
    kappa * R_stated (kappa ~ 4), and every odometry factor D Q_stated D (D ~ 1/sqrt(10))."""
    ds, est, m = office_scaled
    switch = m["calibration_switch_frame"]
    assert switch is not None and switch < 100
    sc = est._scales
    assert sc.detection == pytest.approx(4.0, rel=KAPPA_TOL)
    assert 10.0 * np.sqrt(sc.rotation * sc.translation) == pytest.approx(1.0, rel=0.5)
    by_frame = {f.index: f for f in ds}
    handles = est.backend.detection_handles()
    early = [(k, h) for k, h in handles.items() if k[0] < switch]
    assert early
    for (frame, index), h in early[:50] + list(handles.items())[-50:]:
        R_stated = by_frame[frame].detections[index].covariance
        np.testing.assert_allclose(est.backend.semantic_factor(h).R, sc.detection * R_stated)
    D = sc.odometry_factor()
    for frame in (1, switch - 1, switch + 5, len(ds) - 1):
        Q = by_frame[frame].odometry.covariance
        np.testing.assert_allclose(
            est.backend.odometry_covariance(frame), Q * D[:, None] * D[None, :], rtol=1e-9
        )
    # the wrongly stated run with calibration is as good as the honest one
    assert m["landmark_f1"] >= office_off["landmark_f1"] - 0.02
    assert m["ari"] >= office_off["ari"] - 0.02
    assert m["nis_detection_stated"] > 5.0 and "too small" in m["calibration_summary"]


def test_frame_is_not_changed_by_the_estimator(
    office: InMemoryDataset, office_scaled: tuple[InMemoryDataset, Estimator, dict]
) -> None:
    """The estimator scales its own copies: the data set's frames keep the stated values."""
    ds = office_scaled[0]
    for f, g in zip(list(office)[:100], list(ds)[:100], strict=True):
        for d, e in zip(f.detections, g.detections, strict=True):
            np.testing.assert_array_equal(e.covariance, 0.25 * d.covariance)
        if f.index:
            np.testing.assert_array_equal(g.odometry.covariance, 10.0 * f.odometry.covariance)


def test_backend_rescale_noise_reweights_and_solves() -> None:
    """The back-end alone: after rescale_noise the odometry factors have D Q D, the semantic
    factors k R, and the estimate is the optimum of the re-weighted graph."""
    be = Backend()
    Q = np.diag([1e-4, 2e-4, 3e-4, 1e-2, 2e-2, 3e-2])
    step = np.eye(4)
    step[0, 3] = 1.0
    T = np.eye(4)
    be.add_pose(0, T, None)
    for f in range(1, 6):
        T = T @ step
        be.add_pose(f, T, Odometry(step, Q))
    be.add_landmark(0, np.array([2.0, 1.0, 0.0]))
    R = 0.01 * np.eye(3)
    h = be.add_semantic_factor(3, 0, np.array([-1.0, 1.0, 0.0]), R, [(0, 1.0)], None)
    be.update()
    d = np.array([2.0] * 3 + [0.5] * 3)
    be.rescale_noise(d, 3.0)
    np.testing.assert_allclose(be.odometry_covariance(4), Q * np.outer(d, d))
    np.testing.assert_allclose(be.semantic_factor(h).R, 3.0 * R)
    be.add_pose(6, T @ step, Odometry(step, Q))
    be.update()
    be.finalize()
    assert np.allclose(be.pose(6)[:3, 3], [6.0, 0.0, 0.0], atol=1e-6)


def test_first_pass_hook_uses_the_model_from_frame_zero(
    office_scaled: tuple[InMemoryDataset, Estimator, dict],
) -> None:
    ds = office_scaled[0]
    cfg = apply_overrides(Config(), {"calibration.mode": "auto", "calibration.first_pass": True})
    assert cfg.calibration.mode is CalibrationMode.AUTO
    est = Estimator(cfg, ds.class_names, ds.sensor)
    summary = run_pipeline(ds, est)
    report = summary.extra["calibration"]
    assert report["first_pass"] and report["switch_frame"] is None
    assert report["in_use"]["detection_scale"] == pytest.approx(4.0, rel=KAPPA_TOL)
    assert len(report["fits"]) == 1  # no online refits after a first pass
    (frame, index), h = min(est.backend.detection_handles().items())
    R_stated = ds[frame].detections[index].covariance
    np.testing.assert_allclose(est.backend.semantic_factor(h).R, est._scales.detection * R_stated)


def test_mode_off_from_a_set_string() -> None:
    """``--set calibration.mode=off``: YAML reads ``off`` as false; it means the mode."""
    assert apply_overrides(Config(), ["calibration.mode=off"]).calibration.mode is (
        CalibrationMode.OFF
    )
    assert Config().calibration.mode is CalibrationMode.AUTO  # the default (docs/calibration.md)


def test_a_detection_scale_below_one_is_applied_as_a_ratio() -> None:
    """Detections found less noisy than stated keep their covariance; the odometry is scaled
    by the ratio instead (the balance the estimate needs); too small ones are raised."""
    use = NoiseScales(2.0, 3.0, 0.25).for_use()
    assert (use.rotation, use.translation, use.detection) == (8.0, 12.0, 1.0)
    assert NoiseScales(2.0, 3.0, 0.25).for_use(lower_detections=True).detection == 0.25
    assert NoiseScales(2.0, 3.0, 4.0).for_use() == NoiseScales(2.0, 3.0, 4.0)


def test_without_a_measured_odometry_wide_detections_are_lowered_to_the_long_pairs() -> None:
    """A ratio on an odometry the data did not measure says nothing about the balance, so
    detections found 4 times too wide are lowered themselves, to the scale the long pairs
    show and never above the stated one; with no long-pair scale they are kept."""
    nis = {"detection_short_scale": 0.25, "detection_horizon_growth": 1.2}

    def result(
        scales: NoiseScales, fixed: tuple[str, ...], nis: dict[str, float]
    ) -> NoiseCalibration:
        return NoiseCalibration(True, scales, "", fixed=fixed, nis=nis)

    kept = ("rotation", "translation")
    use = result(NoiseScales(1.0, 1.0, 0.26), kept, nis).for_use()
    assert use == NoiseScales(1.0, 1.0, pytest.approx(0.3))
    assert result(NoiseScales(1.0, 1.0, 0.26), kept, {}).for_use() == NoiseScales(1.0, 1.0, 1.0)
    grown = {"detection_short_scale": 0.25, "detection_horizon_growth": 3.9}
    assert result(NoiseScales(1.0, 1.0, 0.26), kept, grown).for_use().detection == 0.975
    # a measured odometry: the ratio rule (the detections keep their stated covariance)
    assert result(NoiseScales(2.0, 2.0, 0.25), (), nis).for_use() == NoiseScales(8.0, 8.0, 1.0)


def test_errors_that_grow_with_the_horizon_keep_the_stated_model(
    planar: InMemoryDataset,
) -> None:
    """The re-observations of a planar office, with an extra error on every long pair only
    (20 times the detections' covariance: a centroid that moves with the viewpoint, steady
    from frame to frame): the links alone call the detections right, the long pairs show
    the error growing with the horizon; neither scale is then measured, the stated model is
    kept and the result says why. Without the extra error the usual fit stands."""
    terms = collect(planar).terms()
    plain = fit_scales(terms)
    assert plain.nis["detection_horizon_growth"] < 2.0 and not plain.fixed
    rng = np.random.default_rng(0)
    r = terms.r.copy()
    for p in np.flatnonzero(terms.long):
        r[p] += rng.multivariate_normal(np.zeros(3), 20.0 * terms.A[p, 3])
    res = fit_scales(dataclasses.replace(terms, r=r))
    assert res.nis["detection_horizon_growth"] > 4.0
    assert res.scales == NoiseScales() and set(res.fixed) == {
        "rotation",
        "translation",
        "detection",
    }
    assert "grows with the horizon" in res.sentences()[0]


def test_ratio_turns_on_the_relative_gate_at_the_fitted_odometry(
    office: InMemoryDataset,
) -> None:
    """A model in use that applies a detection scale of at most ``relative_gate_below`` as a
    ratio turns the revisit gate on, and the gate then accumulates the odometry at its
    fitted covariance (in-use x ratio, rebuilt over every frame so far); a ratio above the
    bound, or detections applied as they are, turn it off. Honest covariances, and
    detections only 4x too wide, do not turn it on in a run."""
    from bpda_slam.core.relative_uncertainty import adjoint

    est, _ = _run(office, "auto", **{"calibration.min_pairs": 100})
    assert not est._relative_gate
    fitted = NoiseScales(5.0, 5.0, 0.05)
    est._use_relative_gate(fitted, fitted.for_use())
    assert est._relative_gate and est._gate_scale == 0.05
    by_frame = {f.index: f for f in office}
    last = len(office) - 1
    Q = by_frame[last].odometry.covariance
    Q_fit = fitted.odometry_covariance(Q)
    np.testing.assert_allclose(Q_fit, 0.05 * fitted.for_use().odometry_covariance(Q))
    C = est._odo_track.cumulative(np.array([last - 1, last]))
    Ad = adjoint(est._steps[-1][1])
    np.testing.assert_allclose(C[1] - C[0], Ad @ Q_fit @ Ad.T, rtol=1e-9, atol=1e-15)
    wide = NoiseScales(5.0, 5.0, 0.2)  # above relative_gate_below
    est._use_relative_gate(wide, wide.for_use())
    assert not est._relative_gate
    est._use_relative_gate(fitted, fitted.for_use())
    lowered = NoiseScales(1.0, 1.0, 0.05)  # detections applied as they are: no ratio
    est._use_relative_gate(lowered, lowered)
    assert not est._relative_gate
    for stated in (1.0, 4.0):
        est_off, _ = _run(scaled(office, 1.0, stated), "auto", **{"calibration.min_pairs": 100})
        assert not est_off._relative_gate
