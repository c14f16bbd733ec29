"""The floor (core/backend/recording.py, app/bench/speed.py): a recorded back-end replayed alone
ends at the run's final estimate, recording changes nothing, and the ``speed`` suite writes its
table and plot."""

from __future__ import annotations

import time

import gtsam
import numpy as np
import pytest

from bpda_slam.app.bench import make_suite, run_suite
from bpda_slam.app.bench.runner import TaskKind
from bpda_slam.app.bench.speed import CATEGORIES, SplitProfiler, measure_speed
from bpda_slam.app.bench.suites import speed_suite
from bpda_slam.app.run import build_config
from bpda_slam.core.backend import Backend, BackendError
from bpda_slam.core.backend.recording import BackendRecording, Op, RecordingISAM2, replay
from bpda_slam.core.estimator import Estimator
from bpda_slam.core.geometry import T_inv, T_planar, transform_points
from bpda_slam.core.pipeline import run_pipeline
from bpda_slam.core.types import Odometry
from bpda_slam.datasets.registry import open_dataset

Q = np.diag([1e-4, 1e-4, 1e-4, 2.5e-3, 2.5e-3, 2.5e-3])
R = 0.05**2 * np.eye(3)


def _final(backend: Backend) -> tuple[np.ndarray, np.ndarray]:
    est = backend._current_estimate()
    return gtsam.utilities.extractPose3(est), gtsam.utilities.extractPoint3(est)


def _arrays(values: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    return gtsam.utilities.extractPose3(values), gtsam.utilities.extractPoint3(values)


def _corridor(backend: Backend, seed: int = 3, frames: int = 24) -> None:
    """A corridor with landmarks on both sides, noisy odometry and detections; a noise rescale
    (an iSAM2 rebuild) and a landmark removal (removal indices) half-way; then finalize."""
    rng = np.random.default_rng(seed)
    lms = {j: np.array([1.0 * j, (-1.5) ** (j % 2 + 1), 0.5]) for j in range(1, 12)}
    T_true = [T_planar(0.5 * t, 0.0, 0.0) for t in range(frames)]
    T_dr = T_true[0]
    removed: set[int] = set()
    for t in range(frames):
        odo = None
        if t:
            delta = T_inv(T_true[t - 1]) @ T_true[t]
            delta = delta @ gtsam.Pose3.Expmap(rng.normal(0, np.sqrt(np.diag(Q)))).matrix()
            odo = Odometry(delta, Q)
            T_dr = T_dr @ delta
        backend.add_pose(t, T_dr, odo)
        for i, (j, p) in enumerate(lms.items()):
            z = transform_points(T_inv(T_true[t]), p)
            if np.linalg.norm(z) > 3.5 or j in removed:
                continue
            z = z + rng.normal(0, 0.05, 3)
            if not backend.has_landmark(j):
                backend.add_landmark(j, transform_points(T_dr, z))
            near = backend.has_landmark(j + 1) and j + 1 not in removed
            comps = [(j, 0.8)] + ([(j + 1, 0.2)] if near else [])
            backend.add_semantic_factor(t, i, z, R, comps, 0.1, False)
        if t == frames // 2:
            backend.rescale_noise(np.full(6, 1.3), 1.5)
            victim = next(j for j in backend.landmark_ids() if j > 1)
            backend.remove_landmark(victim)
            removed.add(victim)
        backend.update()
    backend.finalize()


def test_replay_of_a_recorded_backend_ends_at_its_final_estimate() -> None:
    backend = Backend()
    rec = BackendRecording()
    backend.record(rec)
    _corridor(backend)
    ops = [Op(o) for o in rec.ops]
    assert ops.count(Op.NEW) >= 2  # the first iSAM2 and the rebuild of rescale_noise
    assert any(call.remove for call in rec.updates)  # the landmark removal
    assert ops.count(Op.BATCH) == 1 and rec.batches[0].trials
    result = replay(rec)
    poses, points = _final(backend)
    rp, rl = _arrays(result.final)
    assert np.array_equal(poses, rp) and np.array_equal(points, rl)
    assert result.calls[Op.UPDATE] == len(rec.updates)
    assert result.total_s >= sum(result.seconds.values()) * 0.999


def test_recording_changes_nothing_and_is_off_by_default() -> None:
    plain = Backend()
    assert type(plain.isam) is gtsam.ISAM2  # off: plain iSAM2 objects, nothing recorded
    assert plain._recording is None
    _corridor(plain)
    recorded = Backend()
    recorded.record(BackendRecording())
    assert isinstance(recorded._isam, RecordingISAM2)
    _corridor(recorded)
    for a, b in zip(_final(plain), _final(recorded), strict=True):
        assert np.array_equal(a, b)
    assert plain.update_ms and len(plain.relinearized) == len(recorded.relinearized)


def test_record_only_a_fresh_backend() -> None:
    backend = Backend()
    backend.add_pose(0, np.eye(4), None)
    backend.update()
    with pytest.raises(BackendError, match="fresh"):
        backend.record(BackendRecording())


def test_estimator_run_replays_to_its_converged_estimate() -> None:
    """A short simulated run through the whole estimator: the floor repeats its work."""
    ds = open_dataset("sim:office?frames=60", seed=1)
    est = Estimator(build_config(seed=1, dataset=ds), ds.class_names, ds.sensor)
    rec = BackendRecording()
    est.backend.record(rec)
    summary = run_pipeline(ds, est, [])
    result = replay(rec)
    poses, points = _final(est.backend)
    rp, rl = _arrays(result.final)
    assert poses.shape[0] == len(summary.frames) == 60
    assert np.array_equal(poses, rp) and np.array_equal(points, rl)
    assert result.calls[Op.POINT3] > 0 and result.calls[Op.BATCH] == 1


def test_split_profiler_counts_nested_time_once() -> None:
    prof = SplitProfiler()

    def inner() -> None:
        time.sleep(0.02)

    wrapped_inner = prof.wrap(inner, "gating")
    gtsam_time = prof.nested("back-end GTSAM")

    def outer() -> None:
        time.sleep(0.01)
        wrapped_inner()
        gtsam_time(0.005)  # measured elsewhere, inside this call

    t0 = time.perf_counter()
    prof.wrap(outer, "scoring")()
    elapsed = time.perf_counter() - t0
    s = prof.seconds
    assert s["gating"] >= 0.02 and s["back-end GTSAM"] == 0.005
    assert 0.0049 <= s["scoring"] <= elapsed - 0.02 - 0.005 + 1e-6
    assert sum(s.values()) == pytest.approx(elapsed, abs=1e-3)


def test_speed_suite_plan() -> None:
    suite = make_suite("speed")
    specs = suite.specs()
    assert [s.kind for s in specs] == [TaskKind.SPEED] * len(specs)
    assert [s.dataset for s in specs] == [
        "sim:office",
        "sim:clutter",
        "victoria-park",
        "kitti00-stereo",
    ]
    assert dict(specs[0].params) == {"alternations": 3}


def test_measure_speed_and_report(tmp_path) -> None:
    m = measure_speed("sim:office?frames=40", "bpda-gmm", 1, alternations=1)
    assert m["same_results"] and m["replay_max_difference"] == 0.0
    assert m["ratio"] == pytest.approx(m["run_median_s"] / m["floor_median_s"])
    assert m["ratio"] > 1.0  # a run does at least its floor's work
    assert set(m["split_s"]) == set(CATEGORIES)
    assert sum(m["split_s"].values()) == pytest.approx(m["split_total_s"], rel=1e-6)
    assert m["split_s"]["back-end GTSAM"] > 0 and m["split_s"]["sinks per step"] > 0
    suite = speed_suite(["sim:office?frames=40"], alternations=1)
    path = run_suite(suite, tmp_path, progress=False, command="bpda-slam bench --suite speed")
    text = path.read_text(encoding="utf-8")
    assert "## The floor" in text and "| sim:office" in text and "x** |" in text
    assert (tmp_path / "speed_floor.png").stat().st_size > 10_000
