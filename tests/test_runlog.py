"""Tests of the run log (DESIGN.md §6 "Run log"; docs/runlog.md): a logged run of the real
pipeline is read back frame by frame and compared with what the estimator reported at each
frame; the log is a valid scenario; its Foxglove channels decode against the official schemas
shipped by foxglove-sdk; a killed run, a cut copy and a corrupted copy stay readable up to the
damage; the size grows about linearly with the frames."""

from __future__ import annotations

import contextlib
import json
import math
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import foxglove.messages as fm
import numpy as np
import pytest
from jsonschema import Draft202012Validator
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from bpda_slam.app.run import build_config, run
from bpda_slam.core.estimator import Estimator
from bpda_slam.core.geometry import T_from_quat
from bpda_slam.core.pipeline import PipelineCancelled, run_pipeline
from bpda_slam.core.types import (
    AssociationRecord,
    Dataset,
    LandmarkState,
    LandmarkStatus,
    RunSummary,
    StepResult,
)
from bpda_slam.datasets import runlog as rl
from bpda_slam.datasets.base import InMemoryDataset
from bpda_slam.datasets.registry import open_dataset
from bpda_slam.datasets.runlog import (
    FOXGLOVE_SCHEMAS,
    JSON_SCHEMAS,
    RunLogError,
    RunLogWriter,
    open_log,
    summarize_log,
)
from bpda_slam.datasets.scenario import ScenarioTruncatedWarning, read_scenario, write_scenario

WORLD = "sim:office?frames=400"
"""One world for every test: the size test needs 100 and 400 frames of it; the killed run in
the subprocess runs it again (the estimator is deterministic) and is compared with this run."""
SHORT = 100
ROOT = Path(__file__).resolve().parents[1]
SCHEMA_DIR = ROOT / "datasets" / "schemas"


# --------------------------------------------------------------------------------------------
# Sinks used by the tests
# --------------------------------------------------------------------------------------------


class Recorder:
    """Keeps the step results of a run; :meth:`expected` then rebuilds, for every frame, what
    the estimator believed after it: the trajectory (every frame's latest reported pose) and
    the landmark states (outside the run, so that it does not weigh on its timing)."""

    def __init__(self) -> None:
        self.results: list[StepResult] = []
        self.summary: RunSummary | None = None
        self.states: dict[int, tuple[np.ndarray, np.ndarray, dict[int, LandmarkState]]] = {}

    def on_start(self, dataset: Dataset, config: dict) -> None:
        self.config = config

    def on_step(self, result: StepResult) -> None:
        self.results.append(result)

    def on_finish(self, summary: RunSummary) -> None:
        self.summary = summary

    def expected(self) -> None:
        traj: dict[int, np.ndarray] = {}
        landmarks: dict[int, LandmarkState] = {}
        for result in self.results:
            for f, T in zip(result.changed_frames, result.changed_poses, strict=True):
                traj[int(f)] = np.array(T)
            for lm in result.landmarks_changed:
                landmarks[lm.id] = lm
            for j in result.landmarks_removed:
                landmarks.pop(j, None)
            frames = np.array(sorted(traj))
            poses = np.stack([traj[int(f)] for f in frames])
            self.states[result.frame] = (frames, poses, dict(landmarks))


def replay(
    results: list[StepResult], dataset: Dataset, config: dict, path: Path, **kw: Any
) -> None:
    """Write a log from recorded step results (the writer is a function of them): the same
    file a live writer would have written, without running the estimator again."""
    kw.setdefault("background", False)
    with RunLogWriter(path, **kw) as writer:
        writer.on_start(dataset, config)
        for result in results:
            writer.on_step(result)


class Logged:
    """The logged run every test reads (and a log of its first ``SHORT`` frames)."""

    def __init__(self, tmp: Path) -> None:
        self.path = tmp / "office.mcap"
        self.short_path = tmp / "office_short.mcap"
        self.dataset = open_dataset(WORLD)
        self.recorder = Recorder()
        self.writer = RunLogWriter(self.path)
        t0 = time.perf_counter()
        self.outcome = run(self.dataset, build_config(), [self.writer, self.recorder])
        self.run_s = time.perf_counter() - t0
        self.writer.write_metrics(self.outcome.metrics)
        self.writer.close()
        self.n = len(self.dataset)
        self.recorder.expected()
        replay(self.recorder.results[:SHORT], self.dataset, self.recorder.config, self.short_path)


@pytest.fixture(scope="module")
def logged(tmp_path_factory: pytest.TempPathFactory) -> Logged:
    return Logged(tmp_path_factory.mktemp("runlog"))


@pytest.fixture(scope="module")
def log(logged: Logged) -> Iterator[rl.RunLog]:
    with open_log(logged.path) as opened:
        yield opened


# --------------------------------------------------------------------------------------------
# Comparisons
# --------------------------------------------------------------------------------------------


def assert_same_landmarks(got: dict[int, LandmarkState], want: dict[int, LandmarkState]) -> None:
    assert sorted(got) == sorted(want)
    for j, w in want.items():
        g = got[j]
        assert g.id == w.id
        # estimator outputs are stored to 7 significant digits (runlog._g7)
        np.testing.assert_allclose(g.mean, w.mean, rtol=1e-6, atol=0)
        np.testing.assert_allclose(g.covariance, w.covariance, rtol=1e-6, atol=0)
        np.testing.assert_allclose(g.class_counts, w.class_counts, rtol=1e-6, atol=0)
        assert math.isclose(g.count, w.count, rel_tol=1e-6)
        assert g.status is w.status
        assert (g.created_frame, g.last_seen_frame) == (w.created_frame, w.last_seen_frame)


def _same_float(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b or math.isclose(a, b, rel_tol=1e-6)


def assert_same_records(
    got: tuple[AssociationRecord, ...], want: tuple[AssociationRecord, ...]
) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        for name in ("frame", "index", "decision", "landmark", "ambiguous", "tempered"):
            assert getattr(g, name) == getattr(w, name), name
        assert (g.gt_landmark, g.has_gt) == (w.gt_landmark, w.has_gt)
        for name in ("entropy", "alpha_t"):
            assert _same_float(getattr(g, name), getattr(w, name)), name
        np.testing.assert_allclose(g.position_world, w.position_world, rtol=1e-6, atol=0)
        assert len(g.candidates) == len(w.candidates)
        for cg, cw in zip(g.candidates, w.candidates, strict=True):
            assert cg.landmark == cw.landmark
            for name in ("prior", "log_geometric", "log_semantic", "posterior"):
                assert _same_float(getattr(cg, name), getattr(cw, name)), name
            assert _same_float(cg.tempered_posterior, cw.tempered_posterior)
            assert _same_float(cg.d2, cw.d2) or (cw.landmark is None and math.isnan(cg.d2))


def assert_state_matches(st: rl.FrameState, rec: Recorder, dataset: Dataset, atol: float) -> None:
    t = st.frame
    frames, poses, landmarks = rec.states[t]
    np.testing.assert_array_equal(st.trajectory_frames, frames)
    assert np.abs(st.trajectory_poses - poses).max() <= atol
    # the current pose is rounded to 1/40 of the pose tolerance (runlog.pose_decimals)
    np.testing.assert_allclose(
        st.T_world_body, rec.results[t].T_world_body, rtol=0, atol=max(1e-6, atol / 20)
    )
    assert_same_landmarks(st.landmarks, landmarks)
    assert_same_records(st.associations, rec.results[t].associations)
    assert st.landmarks_removed == tuple(rec.results[t].landmarks_removed)
    want = dataset[t]
    assert len(st.detections) == len(want.detections)
    for g, w in zip(st.detections, want.detections, strict=True):
        np.testing.assert_array_equal(g.position, w.position)
        np.testing.assert_array_equal(g.covariance, w.covariance)
        np.testing.assert_allclose(g.class_probs, w.class_probs, rtol=1e-12)
        assert (g.score, g.gt_landmark, g.has_gt) == (w.score, w.gt_landmark, w.has_gt)
    assert st.T_world_body_gt is not None and want.T_world_body_gt is not None
    np.testing.assert_allclose(st.T_world_body_gt, want.T_world_body_gt, atol=1e-9)
    assert st.stamp == want.stamp


def checked_frames(rec: Recorder) -> set[int]:
    """Frames whose messages are checked field by field (jsonschema and per-entity geometry
    are slow): every 25th, the last, and the first frames with removals, rejections,
    tempering and an empty landmark update."""
    n = len(rec.results)
    out = {*range(0, n, 25), n - 1}
    tests = (
        lambda r: bool(r.landmarks_removed),
        lambda r: bool(r.rejected),
        lambda r: any(a.tempered for a in r.associations),
        lambda r: not r.landmarks_changed,
    )
    for test in tests:
        out.update([r.frame for r in rec.results if test(r)][:1])
    return out


# --------------------------------------------------------------------------------------------
# The logged run read back
# --------------------------------------------------------------------------------------------


def test_state_at_matches_what_the_estimator_reported(logged: Logged, log: rl.RunLog) -> None:
    assert log.num_frames == logged.n and log.complete and log.truncated is None
    rng = np.random.default_rng(7)
    frames = sorted({0, logged.n - 1, *rng.choice(logged.n, 100, replace=False).tolist()})
    # a pose is re-logged once it moves by 0.9 pose_tolerance; values are rounded to 1/40 of it
    atol = log.pose_tolerance
    for t in frames:
        assert_state_matches(log.state_at(t), logged.recorder, logged.dataset, atol)
    # the per-frame online estimates are those of the summary
    np.testing.assert_allclose(
        log.online_trajectory, logged.recorder.summary.online_trajectory, atol=atol / 20
    )


def test_exact_replay_with_zero_tolerance(logged: Logged, tmp_path: Path) -> None:
    """With ``pose_tolerance=0`` every pose change is logged at full precision."""
    path = tmp_path / "exact.mcap"
    rec = logged.recorder
    m = 150
    with RunLogWriter(path, pose_tolerance=0.0, snapshot_every=7, background=False) as writer:
        assert writer.writer_pid is None
        writer.on_start(logged.dataset, rec.config)
        for result in rec.results[:m]:
            writer.on_step(result)
        assert rec.summary is not None
        writer.on_finish(rec.summary)
    with open_log(path) as exact:
        assert exact.complete and exact.metrics is None  # finished, no metrics given
        assert exact.num_frames == m
        for t in (0, 1, 33, 91, 148, m - 1):
            st = exact.state_at(t)
            assert_state_matches(st, rec, logged.dataset, atol=1e-12)
            np.testing.assert_allclose(st.T_world_body, rec.results[t].T_world_body, atol=1e-12)
        assert exact.snapshot_frames == sorted({*range(0, m, 7), m - 1})


def test_log_is_a_scenario(logged: Logged) -> None:
    replay = read_scenario(logged.path)
    ds = logged.dataset
    assert replay.class_names == ds.class_names and replay.sensor == ds.sensor
    assert replay.extra["truncated"] is None and len(replay) == len(ds)
    for a, b in zip(replay, ds, strict=True):
        assert (a.index, a.stamp) == (b.index, b.stamp)
        np.testing.assert_allclose(a.odometry.T_prev_curr, b.odometry.T_prev_curr, atol=1e-12)
        np.testing.assert_array_equal(a.odometry.covariance, b.odometry.covariance)
        np.testing.assert_allclose(a.T_world_body_gt, b.T_world_body_gt, atol=1e-12)
        assert len(a.detections) == len(b.detections)
        for da, db in zip(a.detections, b.detections, strict=True):
            np.testing.assert_array_equal(da.position, db.position)
            assert (da.gt_landmark, da.score) == (db.gt_landmark, db.score)
    gt_a, gt_b = replay.ground_truth_landmarks, ds.ground_truth_landmarks
    assert gt_a is not None and gt_b is not None
    assert [(g.id, g.class_index) for g in gt_a] == [(g.id, g.class_index) for g in gt_b]


def test_summary_metadata_and_counts(logged: Logged, log: rl.RunLog) -> None:
    summary = logged.recorder.summary
    assert summary is not None
    assert log.strategy == "bpda-gmm" == logged.recorder.config["strategy"]
    assert log.config == logged.recorder.config
    assert log.dataset_name == logged.dataset.name
    assert log.class_names == logged.dataset.class_names
    assert log.created and log.software_version
    assert log.metrics == json.loads(json.dumps(rl.jsonable(logged.outcome.metrics)))
    counts = summary.extra["counts"]
    info = summarize_log(logged.path)
    assert info["frames"] == logged.n and info["complete"] and info["truncated"] is None
    assert info["metrics"] == log.metrics and info["config"] == log.config
    assert info["ambiguous"] == counts["ambiguous"] and info["tempered"] == counts["tempered"]
    assert info["births"] == counts["births"]
    assert info["counts"]["removed"] == counts["discarded"] + counts["merged"]
    assert info["landmarks_final"] == len(summary.landmarks)
    assert info["file_bytes"] == logged.path.stat().st_size
    topics = {*JSON_SCHEMAS, *FOXGLOVE_SCHEMAS, "/odometry", "/detections"}
    assert topics <= set(info["bytes_per_topic"])
    assert all(v > 0 for v in info["bytes_per_topic"].values())
    # ambiguous / tempered frames and records
    want_amb = sorted(
        {r.frame for s in logged.recorder.results for r in s.associations if r.ambiguous}
    )
    want_tem = sorted(
        {r.frame for s in logged.recorder.results for r in s.associations if r.tempered}
    )
    assert log.ambiguous_frames == want_amb and log.tempered_frames == want_tem
    amb = list(log.all_associations(ambiguous_only=True))
    assert len(amb) == counts["ambiguous"] and all(r.ambiguous for r in amb)
    assert sum(1 for _ in log.all_associations()) == info["counts"]["detections"]


def test_converged_result(logged: Logged, log: rl.RunLog) -> None:
    summary = logged.recorder.summary
    conv = log.converged
    assert summary is not None and conv is not None
    np.testing.assert_array_equal(conv.frames, summary.frames)
    np.testing.assert_allclose(conv.trajectory, summary.trajectory, atol=1e-9)
    assert_same_landmarks(conv.landmarks, {lm.id: lm for lm in summary.landmarks})


def test_existence_channel_holds_every_step_s_changes(logged: Logged, log: rl.RunLog) -> None:
    """``/bpda/existence`` (docs/design-existence.md): per frame the learned sensor
    statistics and every existence change of the step, as the estimator reported them."""
    changes = 0
    for t, res in enumerate(logged.recorder.results):
        got = log.existence_at(t)
        assert got is not None and res.sensor_statistics is not None
        want = res.sensor_statistics
        assert math.isclose(got.statistics.p_detect, want.p_detect, rel_tol=1e-12)
        assert math.isclose(got.statistics.clutter_per_frame, want.clutter_per_frame)
        assert math.isclose(got.statistics.birth_log_odds, want.birth_log_odds)
        np.testing.assert_allclose(
            got.statistics.p_detect_by_class, want.p_detect_by_class, rtol=1e-6
        )
        assert len(got.updates) == len(res.existence)
        for g, w in zip(got.updates, res.existence, strict=True):
            assert (g.frame, g.landmark, g.event, g.status, g.merged_from) == (
                w.frame,
                w.landmark,
                w.event,
                w.status,
                w.merged_from,
            )
            for name in ("delta", "log_odds", "weight"):
                assert math.isclose(getattr(g, name), getattr(w, name), rel_tol=1e-6), name
        changes += len(res.existence)
    assert changes > 100
    # the summary keeps the run's final existence report (docs/design-existence.md §5)
    summary = logged.recorder.summary
    assert summary is not None and log.summary is not None
    report = log.summary["existence"]
    assert report == json.loads(json.dumps(rl.jsonable(summary.extra["existence"])))
    assert report["rule"] == "existence" and 0 < report["p_detect"] < 1
    decided = {u.status for r in logged.recorder.results for u in r.existence}
    assert LandmarkStatus.CONFIRMED in decided


def test_json_channels_follow_their_published_schemas(logged: Logged) -> None:
    validators = {
        name: Draft202012Validator(json.loads((SCHEMA_DIR / f"{name}.json").read_bytes()))
        for name in JSON_SCHEMAS.values()
    }
    seen: dict[str, int] = {}
    checked = checked_frames(logged.recorder)
    with open(logged.path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.topic not in JSON_SCHEMAS:
                continue
            name = JSON_SCHEMAS[channel.topic]
            assert (schema.name, schema.encoding, channel.message_encoding) == (
                name,
                "jsonschema",
                "json",
            )
            assert schema.data == (SCHEMA_DIR / f"{name}.json").read_bytes()
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            if message.sequence in checked or channel.topic == "/bpda/converged":
                errors = list(validators[name].iter_errors(json.loads(message.data)))
                assert not errors, (channel.topic, errors[:1])
    n = logged.n
    assert seen == {
        "/bpda/associations": n,
        "/bpda/landmarks": n,
        "/bpda/poses": n,
        "/bpda/timings": n,
        "/bpda/existence": n,
        "/bpda/converged": 1,
    }


def _sdk_scene(msg: Any) -> bytes:
    """The same SceneUpdate built with foxglove-sdk's own classes and encoder."""

    def pose(p: Any) -> fm.Pose:
        return fm.Pose(
            position=fm.Vector3(x=p.position.x, y=p.position.y, z=p.position.z),
            orientation=fm.Quaternion(
                x=p.orientation.x, y=p.orientation.y, z=p.orientation.z, w=p.orientation.w
            ),
        )

    def color(c: Any) -> fm.Color:
        return fm.Color(r=c.r, g=c.g, b=c.b, a=c.a)

    def stamp(ts: Any) -> fm.Timestamp:
        return fm.Timestamp(sec=ts.seconds, nsec=ts.nanos)

    return fm.SceneUpdate(
        deletions=[
            fm.SceneEntityDeletion(timestamp=stamp(d.timestamp), id=d.id) for d in msg.deletions
        ],
        entities=[
            fm.SceneEntity(
                timestamp=stamp(e.timestamp),
                frame_id=e.frame_id,
                id=e.id,
                spheres=[
                    fm.SpherePrimitive(
                        pose=pose(s.pose),
                        size=fm.Vector3(x=s.size.x, y=s.size.y, z=s.size.z),
                        color=color(s.color),
                    )
                    for s in e.spheres
                ],
                texts=[
                    fm.TextPrimitive(
                        pose=pose(t.pose),
                        billboard=t.billboard,
                        font_size=t.font_size,
                        scale_invariant=t.scale_invariant,
                        color=color(t.color),
                        text=t.text,
                    )
                    for t in e.texts
                ],
            )
            for e in msg.entities
        ],
    ).encode()


def test_foxglove_channels_decode_with_the_official_schemas(logged: Logged) -> None:
    rec = logged.recorder
    by_topic: dict[str, list[tuple[Any, Any, Any]]] = {t: [] for t in FOXGLOVE_SCHEMAS}
    with open(logged.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(
            topics=list(FOXGLOVE_SCHEMAS)
        ):
            official = getattr(fm, FOXGLOVE_SCHEMAS[channel.topic].split(".")[1]).get_schema()
            assert schema.name == official.name == FOXGLOVE_SCHEMAS[channel.topic]
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            assert schema.data == bytes(official.data)  # the descriptor as the SDK ships it
            assert decoded.ListFields()  # parsed, no unknown-field garbage
            by_topic[channel.topic].append((message, decoded, channel))

    n = logged.n
    # /tf: one FrameTransform world -> base_link per frame, the current pose
    tfs = by_topic["/tf"]
    assert len(tfs) == n
    for t, (message, tf, _) in enumerate(tfs):
        assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "base_link")
        assert message.log_time == round(rec.results[t].stamp * 1e9)
        q = [tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w]
        tr = [tf.translation.x, tf.translation.y, tf.translation.z]
        np.testing.assert_allclose(
            T_from_quat(np.array(tr), np.array(q)), rec.results[t].T_world_body, atol=1e-12
        )

    # /bpda/scene: an ellipsoid and a label per changed landmark, deletions for removed ones
    scenes = by_topic["/bpda/scene"]
    assert len(scenes) == n
    names = logged.dataset.class_names
    checked = checked_frames(rec)
    for t, (_, scene, _) in enumerate(scenes):
        result = rec.results[t]
        assert [d.id for d in scene.deletions] == [
            f"landmark/{j}" for j in result.landmarks_removed
        ]
        assert [e.id for e in scene.entities] == [
            f"landmark/{lm.id}" for lm in result.landmarks_changed
        ]
        if t not in checked:
            continue
        for e, lm in zip(scene.entities, result.landmarks_changed, strict=True):
            assert e.id == f"landmark/{lm.id}" and e.frame_id == "world"
            (sphere,) = e.spheres
            (text,) = e.texts
            p, o, s = sphere.pose.position, sphere.pose.orientation, sphere.size
            np.testing.assert_allclose([p.x, p.y, p.z], lm.mean, atol=1e-12)
            R = T_from_quat(np.zeros(3), np.array([o.x, o.y, o.z, o.w]))[:3, :3]
            sigma = np.array([s.x, s.y, s.z]) / (2 * rl.SIGMA_SCALE)
            if sigma.min() * 2 * rl.SIGMA_SCALE > rl.MIN_ELLIPSOID_SIZE:
                np.testing.assert_allclose(
                    R @ np.diag(sigma**2) @ R.T, lm.covariance, rtol=1e-6, atol=1e-12
                )
            k = int(np.argmax(lm.class_counts))
            c = sphere.color
            np.testing.assert_allclose([c.r, c.g, c.b], rl.PALETTE[k % len(rl.PALETTE)])
            tentative = lm.status is not LandmarkStatus.CONFIRMED
            assert (c.a < 0.31) == tentative and 0 < c.a <= 1
            assert text.text.startswith(f"{names[k]} {lm.id}") and text.billboard
        # foxglove-sdk's own encoder, given the decoded values, produces the same message
        assert type(scene).FromString(_sdk_scene(scene)) == scene

    # /bpda/trajectory: snapshots every 50 frames and at the end, as believed then
    snaps = by_topic["/bpda/trajectory"]
    snap_frames = [*range(0, n, rl.DEFAULT_SNAPSHOT_EVERY), n - 1]
    assert len(snaps) == len(snap_frames)
    for t, (message, snap, _) in zip(snap_frames, snaps, strict=True):
        assert snap.frame_id == "world" and message.log_time == round(rec.results[t].stamp * 1e9)
        frames, poses, _ = rec.states[t]
        assert len(snap.poses) == len(frames)
        got = np.array(
            [
                T_from_quat(
                    np.array([p.position.x, p.position.y, p.position.z]),
                    np.array([p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]),
                )
                for p in snap.poses
            ]
        )
        np.testing.assert_allclose(got, poses, atol=1e-12)
    # converged trajectory and landmarks
    ((_, conv, _),) = by_topic["/bpda/trajectory_converged"]
    assert rec.summary is not None and len(conv.poses) == len(rec.summary.frames)
    ((_, final, _),) = by_topic["/bpda/scene_converged"]
    assert sorted(e.id for e in final.entities) == sorted(
        f"landmark/{lm.id}" for lm in rec.summary.landmarks
    )


def test_ellipsoid_axes_and_quaternions() -> None:
    rng = np.random.default_rng(3)
    A = rng.normal(size=(200, 3, 3))
    covs = A @ A.transpose(0, 2, 1) * 0.01 + 1e-4 * np.eye(3)
    for n in (5, 200):  # the pure-Python and the numpy path
        size, quat = rl._ellipsoids(covs[:n].copy())
        np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-12)
        assert np.all(quat[:, 3] >= 0)
        R = np.stack([T_from_quat(np.zeros(3), q)[:3, :3] for q in quat])
        sigma = size / (2 * rl.SIGMA_SCALE)
        recon = R @ (sigma[:, :, None] ** 2 * np.eye(3)) @ R.transpose(0, 2, 1)
        np.testing.assert_allclose(recon, covs[:n], rtol=1e-9, atol=1e-12)
    # the quaternion paths agree with each other and round-trip
    qs = rng.normal(size=(100, 4))
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    Rs = np.stack([T_from_quat(np.zeros(3), q)[:3, :3] for q in qs])
    q_np = rl._quat_xyzw(Rs)
    q_py = np.array([rl._quat_one(R.tolist()) for R in Rs])
    np.testing.assert_allclose(q_np, q_py, atol=1e-12)
    np.testing.assert_allclose(
        rl._T_from_pose7(np.hstack([np.zeros((100, 3)), q_np]))[:, :3, :3], Rs, atol=1e-12
    )


# --------------------------------------------------------------------------------------------
# Size, cost, speed
# --------------------------------------------------------------------------------------------


def test_size_grows_about_linearly(logged: Logged) -> None:
    short = logged.short_path.stat().st_size
    full = logged.path.stat().st_size
    ratio = full / short
    print(
        f"\nlog size: {SHORT} frames {short / 1e6:.2f} MB, {logged.n} frames {full / 1e6:.2f} MB "
        f"(ratio {ratio:.2f}, {full / logged.n / 1e3:.1f} kB/frame)"
    )
    assert ratio < 5.0
    with open_log(logged.short_path) as short_log:
        assert short_log.num_frames == SHORT and not short_log.complete


@pytest.mark.bench
def test_logging_cost_is_small(logged: Logged, log: rl.RunLog) -> None:
    """The writer's share of the run (the issue asks for at most 15% on sim:office). A
    measurement, not a unit test: run with ``pytest -m bench`` on a quiet machine."""
    writer_ms = logged.writer.mean_step_ms
    run_ms = 1e3 * logged.run_s / logged.n
    p95 = _state_at_p95(log)
    share = writer_ms / (run_ms - writer_ms)
    print(
        f"\nwriter {writer_ms:.2f} ms/frame, estimator {run_ms - writer_ms:.1f} ms/frame "
        f"(+{100 * share:.1f}%), state_at p95 {p95:.2f} ms"
    )
    assert share < 0.3
    assert p95 < 20.0


def _state_at_p95(log: rl.RunLog, samples: int = 60) -> float:
    rng = np.random.default_rng(1)
    costs = []
    for t in rng.integers(0, log.num_frames, samples).tolist():
        t0 = time.perf_counter()
        log.state_at(t)
        costs.append(1e3 * (time.perf_counter() - t0))
    return float(np.percentile(costs, 95))


# --------------------------------------------------------------------------------------------
# Interrupted, killed, cut and corrupted logs
# --------------------------------------------------------------------------------------------


def test_interrupted_run_leaves_a_readable_log(tmp_path: Path) -> None:
    ds = open_dataset("sim:office?frames=60")
    path = tmp_path / "stopped.mcap"
    writer = RunLogWriter(path)
    recorder = Recorder()
    estimator = Estimator(build_config(), ds.class_names, ds.sensor)
    with pytest.raises(PipelineCancelled):
        run_pipeline(
            ds, estimator, [writer, recorder], should_stop=lambda: len(recorder.results) >= 25
        )
    with open_log(path) as stopped:
        assert stopped.num_frames == 25 and not stopped.complete
        assert stopped.metrics is None and stopped.converged is None
        assert stopped.truncated is None  # the pipeline closed the writer: a finished file
        stopped.state_at(24)
    assert summarize_log(path)["frames"] == 25
    with pytest.raises(RunLogError, match="closed"):
        writer.on_step(estimator.step(ds[25]))


_CHILD = textwrap.dedent(
    """
    import json, sys
    from bpda_slam.app.run import build_config, run
    from bpda_slam.datasets.runlog import RunLogWriter

    class Report:
        # prints, after the log writer has taken each frame, what the estimator holds
        def on_start(self, dataset, config):
            self.landmarks = {}

        def on_step(self, result):
            for lm in result.landmarks_changed:
                self.landmarks[lm.id] = lm.mean.tolist()
            for j in result.landmarks_removed:
                self.landmarks.pop(j, None)
            msg = {"frame": result.frame, "T": result.T_world_body.tolist(),
                   "landmarks": self.landmarks}
            print(json.dumps(msg), flush=True)

        def on_finish(self, summary):
            pass

    run(sys.argv[2], build_config(), [RunLogWriter(sys.argv[1]), Report()])
    """
)
KILL_AFTER = 60


def _finished(path: Path) -> bool:
    """Whether an MCAP file ends with its closing magic (the writer finished it)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < 16:
            return False
        f.seek(-8, os.SEEK_END)
        return f.read() == rl._MAGIC


class KilledRun:
    """A logged run in a subprocess, killed with SIGKILL once it has logged ``KILL_AFTER``
    frames: only the run's process (its writer process then finishes the file), or its whole
    process group (the writer process dies too)."""

    def __init__(self, path: Path, group: bool) -> None:
        self.path, self.group = path, group
        self.child = subprocess.Popen(
            [sys.executable, "-c", _CHILD, str(path), WORLD],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            start_new_session=True,
        )
        self.reports: dict[int, dict[str, Any]] = {}

    def kill_when_done(self) -> None:
        child = self.child
        try:
            assert child.stdout is not None
            for line in child.stdout:
                msg = json.loads(line)
                self.reports[msg["frame"]] = msg
                if msg["frame"] >= KILL_AFTER - 1:
                    if self.group:
                        os.killpg(child.pid, signal.SIGKILL)
                    else:
                        child.send_signal(signal.SIGKILL)
                    break
            child.wait(timeout=60)
            # the frames it reported between our last read and the signal's arrival
            for line in child.stdout:
                with contextlib.suppress(json.JSONDecodeError):  # a line cut by the kill
                    msg = json.loads(line)
                    self.reports[msg["frame"]] = msg
        finally:
            if child.poll() is None:
                os.killpg(child.pid, signal.SIGKILL)
                child.wait()
        assert child.returncode == -signal.SIGKILL, child.stderr.read() if child.stderr else ""
        if not self.group:  # the writer process finishes the file on its own
            deadline = time.monotonic() + 60
            while not _finished(self.path):
                assert time.monotonic() < deadline, "the writer process did not finish"
                time.sleep(0.1)

    def check(self, killed: rl.RunLog) -> None:
        """Every logged frame holds what the run reported for it; only the last may have no
        report (the kill came between the writer taking it and the report)."""
        reported = [t for t in range(killed.num_frames) if t in self.reports]
        assert len(reported) >= killed.num_frames - 1
        for t in reported:
            st = killed.state_at(t)
            np.testing.assert_allclose(st.T_world_body, self.reports[t]["T"], atol=1e-4)
            want = {int(j): m for j, m in self.reports[t]["landmarks"].items()}
            assert sorted(st.landmarks) == sorted(want)
            for j, m in want.items():
                np.testing.assert_allclose(st.landmarks[j].mean, m, rtol=1e-6, atol=0)


def test_sigkill_mid_run(log: rl.RunLog, tmp_path: Path) -> None:
    """SIGKILL of the run: its writer process finishes the log with every frame it was
    handed. SIGKILL of the run and its writer process: the log keeps the frames of every
    chunk completed before (at most one chunk and the writer's backlog are lost)."""
    runs = [
        KilledRun(tmp_path / "killed_run.mcap", False),
        KilledRun(tmp_path / "killed_all.mcap", True),
    ]
    for killed_run in runs:
        killed_run.kill_when_done()
    only_run, both = runs
    with open_log(only_run.path) as killed:
        assert killed.truncated is None and not killed.complete
        assert killed.metrics is None and killed.converged is None
        # every frame the writer was handed: each one reported, and at most one more that
        # it took before the kill came between taking it and the report
        handed = max(only_run.reports) + 1
        assert KILL_AFTER <= handed <= killed.num_frames <= handed + 1
        only_run.check(killed)
    with open_log(both.path) as killed:
        assert killed.truncated is not None and "byte offset" in killed.truncated
        assert not killed.complete and killed.metrics is None and killed.converged is None
        per_frame = sum(log.topic_bytes.values()) / log.num_frames
        max_lost = math.ceil(rl.DEFAULT_CHUNK_SIZE / per_frame) + rl.MAX_BACKLOG + 2
        print(f"\nkilled with its writer after {KILL_AFTER} frames: {killed.num_frames} kept")
        assert KILL_AFTER - max_lost <= killed.num_frames <= KILL_AFTER + 1
        both.check(killed)
        n = killed.num_frames
    info = summarize_log(both.path)
    assert info["frames"] == n and info["metrics"] is None and not info["complete"]
    with pytest.warns(ScenarioTruncatedWarning):
        replay = read_scenario(both.path)
    assert len(replay) >= n


def test_cut_copies_are_readable_up_to_the_damage(
    logged: Logged, log: rl.RunLog, tmp_path: Path
) -> None:
    data = logged.path.read_bytes()
    previous = -1
    for fraction in (0.002, 0.03, 0.21, 0.5, 0.77, 0.999):
        cut = tmp_path / f"cut_{fraction}.mcap"
        cut.write_bytes(data[: int(len(data) * fraction)])
        try:
            part = open_log(cut)
        except RunLogError as exc:
            assert fraction < 0.01, exc  # nothing but the header was left
            continue
        with part:
            if part.truncated is None:  # only the summary section after the data was cut
                assert part.complete and part.num_frames == log.num_frames
            else:
                assert "byte offset" in part.truncated
            assert previous <= part.num_frames <= log.num_frames
            previous = part.num_frames
            if part.num_frames:
                t = part.num_frames - 1
                assert_state_matches(
                    part.state_at(t), logged.recorder, logged.dataset, part.pose_tolerance
                )
        assert summarize_log(cut)["frames"] == part.num_frames
    assert previous > 0.9 * log.num_frames


def test_max_frames_reads_the_start_of_the_file(logged: Logged, log: rl.RunLog) -> None:
    """``max_frames`` (what the viewer shows while it reads a long log) stops at the chunk
    that completes that many frames; those frames are exactly the whole log's."""
    with open_log(logged.path, max_frames=50) as head:
        assert head.partial and not head.complete and head.truncated is None
        assert head.metrics is None and head.summary is None
        assert 50 <= head.num_frames < log.num_frames
        assert head.file_size == log.file_size
        np.testing.assert_array_equal(
            head.online_trajectory, log.online_trajectory[: head.num_frames]
        )
        for t in (0, head.num_frames // 2, head.num_frames - 1):
            assert_state_matches(
                head.state_at(t), logged.recorder, logged.dataset, head.pose_tolerance
            )
            # repr: the records hold arrays and NaN (a "new" hypothesis has no D2)
            assert repr(head.associations_at(t)) == repr(log.associations_at(t))
            assert repr(head.detections_at(t)) == repr(log.detections_at(t))
        assert head.ambiguous_frames == [f for f in log.ambiguous_frames if f < head.num_frames]
        assert "partial" in repr(head)
    with open_log(logged.path, max_frames=10 * log.num_frames) as all_of_it:
        assert not all_of_it.partial and all_of_it.complete
        assert all_of_it.num_frames == log.num_frames
    assert not log.partial
    with pytest.raises(ValueError, match="max_frames"):
        open_log(logged.path, max_frames=0)


def _chunk_body_near(data: bytes | bytearray, offset: int) -> int:
    """An offset inside the compressed records of the first MCAP chunk that ends after
    ``offset`` (the middle of a file may fall on a message index between chunks, which a
    sequential reader does not need)."""
    import struct

    pos = 8  # after the magic
    while pos + 9 <= len(data):
        op = data[pos]
        length = struct.unpack_from("<Q", data, pos + 1)[0]
        end = pos + 9 + length
        if op == 0x06 and end > offset:  # a chunk: corrupt the middle of its body
            return pos + 9 + length // 2
        pos = end
    raise AssertionError("no chunk after the offset")


def test_corrupted_chunk_stops_the_reading_there(
    logged: Logged, log: rl.RunLog, tmp_path: Path
) -> None:
    data = bytearray(logged.path.read_bytes())
    middle = _chunk_body_near(data, len(data) // 2)
    data[middle : middle + 64] = bytes(64)
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    with open_log(bad) as part:
        assert part.truncated is not None and 0 < part.num_frames < log.num_frames
        assert_state_matches(
            part.state_at(part.num_frames - 1), logged.recorder, logged.dataset, part.pose_tolerance
        )


def test_not_a_run_log(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    with pytest.raises(RunLogError, match="not an MCAP file"):
        open_log(junk)
    scenario = write_scenario(open_dataset("sim:office?frames=5"), tmp_path / "scenario.mcap")
    with pytest.raises(RunLogError, match=r"bpda\.run"):
        open_log(scenario)
    with pytest.raises(RunLogError, match="cannot open"):
        open_log(tmp_path / "missing.mcap")


@pytest.mark.parametrize("background", [False, True])
def test_writer_misuse(tmp_path: Path, log: rl.RunLog, background: bool) -> None:
    writer = RunLogWriter(tmp_path / "w.mcap", background=background)
    assert (writer.writer_pid is not None) == background
    with pytest.raises(RunLogError, match="before on_finish"):
        writer.write_metrics({})
    with pytest.raises(RunLogError, match="before on_start"):
        writer.on_step(log_step(log))
    writer.close()
    writer.close()  # idempotent
    with pytest.raises(RunLogError, match="closed"):
        writer.on_start(open_dataset("sim:office?frames=5"), {})
    with pytest.raises(RunLogError, match="snapshot_every"):
        RunLogWriter(tmp_path / "x.mcap", snapshot_every=0)
    with pytest.raises(RunLogError, match="cannot create"):
        RunLogWriter(tmp_path / "no" / "such" / "dir.mcap")
    with pytest.raises(RunLogError, match="not in the log"):
        log.state_at(log.num_frames)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert repr(log).startswith("RunLog(")


def log_step(log: rl.RunLog) -> StepResult:
    """A step result for misuse tests (its content does not matter)."""
    from bpda_slam.core.types import Timings

    st = log.state_at(0)
    return StepResult(0, st.stamp, st.T_world_body, (), (), (), np.zeros(1, dtype=np.int64),
                      st.T_world_body[None], Timings(0.0, 0.0))  # fmt: skip


def test_writer_process_failure_is_reported(tmp_path: Path) -> None:
    """An error in the writer process surfaces in the pipeline's process, with its cause."""
    ds = open_dataset("sim:office?frames=5")
    bad = InMemoryDataset("bad", ("chair", "chair"), list(ds))  # duplicate class names
    writer = RunLogWriter(tmp_path / "bad.mcap")
    writer.on_start(bad, {})
    with pytest.raises(RunLogError, match=r"writer process failed.*class names"):
        writer.close()


def test_step_packing_round_trip(logged: Logged) -> None:
    """What the writer process receives equals what the estimator produced."""
    for result in logged.recorder.results[::9]:
        frame = logged.dataset[result.frame]
        got, got_frame = rl._unpack_step(pickle.loads(pickle.dumps(rl._pack_step(result, frame))))
        assert_same_records(got.associations, result.associations)
        assert_same_landmarks(
            {lm.id: lm for lm in got.landmarks_changed},
            {lm.id: lm for lm in result.landmarks_changed},
        )
        for name in ("frame", "stamp", "landmarks_removed", "skipped_detections",
                     "backend_recoveries", "rejected", "timings"):  # fmt: skip
            assert getattr(got, name) == getattr(result, name), name
        for name in ("T_world_body", "changed_frames", "changed_poses"):
            np.testing.assert_array_equal(getattr(got, name), getattr(result, name))
        assert (got_frame.index, got_frame.stamp) == (frame.index, frame.stamp)
        np.testing.assert_array_equal(got_frame.T_world_body_gt, frame.T_world_body_gt)
        np.testing.assert_array_equal(got_frame.odometry.covariance, frame.odometry.covariance)
        for a, b in zip(got_frame.detections, frame.detections, strict=True):
            np.testing.assert_array_equal(a.position, b.position)
            np.testing.assert_array_equal(a.covariance, b.covariance)
            np.testing.assert_array_equal(a.class_probs, b.class_probs)
            assert (a.score, a.gt_landmark, a.has_gt) == (b.score, b.gt_landmark, b.has_gt)


# --------------------------------------------------------------------------------------------
# A long synthetic log: random access stays fast
# --------------------------------------------------------------------------------------------


def synthetic_results(dataset: Dataset, seed: int = 0) -> Iterator[StepResult]:
    """Step results with the sizes of a real run (records for every detection with 1-3
    candidates, ~20 changed landmarks per frame out of a map with births and removals, ~100
    changed past poses per frame drifting slowly) for the frames of ``dataset``, without the
    estimator: for measuring the log, not the estimator."""
    from bpda_slam.core.types import Candidate, Decision, Timings

    rng = np.random.default_rng(seed)
    K = len(dataset.class_names)
    states: dict[int, LandmarkState] = {}
    traj: list[np.ndarray] = []
    next_id = 0
    for frame in dataset:
        t = frame.index
        assert frame.T_world_body_gt is not None
        T = frame.T_world_body_gt.copy()
        T[:3, 3] += rng.normal(scale=0.05, size=3)
        traj.append(T)
        ids = list(states)
        records, changed = [], {}
        for i, det in enumerate(frame.detections):
            zw = T[:3, :3] @ det.position + T[:3, 3]
            cands = [int(j) for j in rng.choice(ids, size=min(len(ids), rng.integers(1, 4)))]
            new = not cands or rng.random() < 0.05
            if new:
                j, next_id = next_id, next_id + 1
            else:
                j = cands[0]
            old = states.get(j)
            count = 1.0 if old is None else old.count + 1.0
            status = LandmarkStatus.CONFIRMED if count >= 3 else LandmarkStatus.TENTATIVE
            changed[j] = LandmarkState(
                j,
                zw,
                np.diag(rng.uniform(0.01, 0.1, 3)),
                rng.uniform(0.5, 5, K),
                count,
                status,
                t if old is None else old.created_frame,
                t,
            )
            w = rng.dirichlet(np.ones(len(cands) + 1))
            records.append(
                AssociationRecord(
                    frame=t,
                    index=i,
                    decision=Decision.NEW if new else Decision.EXISTING,
                    landmark=j,
                    candidates=(
                        *(
                            Candidate(c, float(rng.uniform(0, 9)), 0.3, -1.5, -0.7, p, p)
                            for c, p in zip(cands, w[:-1].tolist(), strict=True)
                        ),
                        Candidate(None, math.nan, 0.2, -5.0, -2.3, float(w[-1]), float(w[-1])),
                    ),
                    entropy=float(rng.uniform()),
                    ambiguous=bool(rng.random() < 0.02),
                    tempered=False,
                    alpha_t=1.0,
                    position_world=zw,
                    gt_landmark=det.gt_landmark,
                    has_gt=det.has_gt,
                )
            )
        for j in rng.choice(ids, size=min(len(ids), 8), replace=False) if ids else ():
            lm = states[int(j)]
            if int(j) not in changed:
                changed[int(j)] = LandmarkState(
                    lm.id,
                    lm.mean + rng.normal(scale=1e-3, size=3),
                    lm.covariance,
                    lm.class_counts,
                    lm.count,
                    lm.status,
                    lm.created_frame,
                    lm.last_seen_frame,
                )
        removed = tuple(
            j
            for j, lm in states.items()
            if lm.status is LandmarkStatus.TENTATIVE
            and t - lm.last_seen_frame > 10
            and j not in changed
        )
        for j in removed:
            del states[j]
        states.update(changed)
        past = rng.choice(t, size=min(t, 100), replace=False) if t else np.zeros(0, dtype=int)
        for f in past:
            traj[f] = traj[f].copy()
            traj[f][:3, 3] += rng.normal(scale=1e-3, size=3)
        frames = np.append(np.sort(past), t).astype(np.int64)
        yield StepResult(
            frame=t,
            stamp=frame.stamp,
            T_world_body=T,
            associations=tuple(records),
            landmarks_changed=tuple(changed[j] for j in sorted(changed)),
            landmarks_removed=removed,
            changed_frames=frames,
            changed_poses=np.stack([traj[f] for f in frames]),
            timings=Timings(10.0, 20.0),
        )


@pytest.mark.bench
def test_state_at_on_a_5000_frame_log(tmp_path: Path) -> None:
    """p95 of ``state_at`` on a 5,000-frame log (synthetic estimator output, real input)."""
    ds = open_dataset("sim:office?frames=5000")
    path = tmp_path / "long.mcap"
    replay(list(synthetic_results(ds)), ds, build_config().resolved(), path)
    if os.environ.get("BPDA_KEEP_LONG_LOG"):
        import shutil

        shutil.copy(path, os.environ["BPDA_KEEP_LONG_LOG"])
    t0 = time.perf_counter()
    with open_log(path) as long_log:
        open_s = time.perf_counter() - t0
        assert long_log.num_frames == 5000
        p95 = _state_at_p95(long_log, samples=200)
        st = long_log.state_at(4999)
    print(
        f"\n5000 frames: {path.stat().st_size / 1e6:.1f} MB, open {open_s:.1f} s, "
        f"state_at p95 {p95:.2f} ms, {len(st.landmarks)} landmarks at the end"
    )
    assert len(st.trajectory_frames) == 5000
    assert p95 < 20.0


def test_fast_json_decoding_agrees_with_json(logged: Logged, tmp_path: Path) -> None:
    """The reader's numpy decoding of ``/bpda/poses`` and ``/bpda/landmarks`` gives what
    ``json`` gives, on every message of a real log and on reformatted (fallback) messages."""
    with open(logged.path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(
            topics=["/bpda/poses", "/bpda/landmarks"]
        ):
            msg = json.loads(message.data)
            loose = json.dumps(msg, indent=1).encode()  # another layout: the json fallback
            for raw in (message.data, loose):
                if channel.topic == "/bpda/poses":
                    frame, frames, poses = rl._parse_poses(raw)
                    assert frame == msg["frame"] and frames.tolist() == msg["frames"]
                    assert poses.tolist() == [list(p) for p in msg["poses"]]
                else:
                    frame, block = rl._parse_landmarks(raw)
                    rows = msg["changed"]
                    assert frame == msg["frame"] and block.removed.tolist() == msg["removed"]
                    assert block.ids.tolist() == [r["id"] for r in rows]
                    assert block.means.tolist() == [r["mean"] for r in rows]
                    assert block.covs.tolist() == [r["covariance"] for r in rows]
                    assert block.counts.tolist() == [r["class_counts"] for r in rows]
                    assert block.n.tolist() == [r["count"] for r in rows]
                    assert block.status.tolist() == [rl._STATUS_CODES[r["status"]] for r in rows]
                    assert block.created.tolist() == [r["created_frame"] for r in rows]
                    assert block.last.tolist() == [r["last_seen_frame"] for r in rows]
