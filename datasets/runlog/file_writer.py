"""Writing one run-log file: :class:`_LogEncoder` turns the pipeline's events (with each step's
input frame) into the log's records and writes them through mcap's writer into an unbuffered
file (DESIGN.md §6 "Run log"; ``docs/runlog.md``). :class:`~.writer.RunLogWriter` drives it,
in the writer process (:mod:`.process`) or in the caller's."""

from __future__ import annotations

import datetime as _dt
import json
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from bpda_slam.core.geometry import pose7_from_Ts, quat_from_R_rows
from bpda_slam.core.types import (
    AssociationRecord,
    Dataset,
    Decision,
    Frame,
    GroundTruthLandmark,
    RunSummary,
    SensorModel,
    StepResult,
)

from ..scenario import ScenarioError, ScenarioWriter, schema_bytes
from ..status import RUN_METADATA, SUMMARY_METADATA
from .encode import (
    _dumps,
    _existence_json,
    _landmark_rows,
    _LandmarkScene,
    _ranges,
    _records_json,
    jsonable,
)
from .format import (
    _MESSAGE_JSON,
    _PROTOBUF,
    _SCHEMA_JSON,
    ASSOCIATIONS_TOPIC,
    CONVERGED_TOPIC,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_POSE_TOLERANCE,
    DEFAULT_SNAPSHOT_EVERY,
    EVENT_SCHEMAS,
    EXISTENCE_TOPIC,
    FOXGLOVE_SCHEMAS,
    JSON_SCHEMAS,
    LANDMARKS_TOPIC,
    LOOP_CLOSURES_TOPIC,
    POSES_TOPIC,
    RUNLOG_FORMAT_VERSION,
    SCENE_CONVERGED_TOPIC,
    SCENE_TOPIC,
    SIGMA_SCALE,
    TF_TOPIC,
    TIMINGS_TOPIC,
    TRAJECTORY_CONVERGED_TOPIC,
    TRAJECTORY_TOPIC,
    RunLogError,
    _check_params,
    pose_decimals,
)
from .foxglove import _encoder, foxglove_schema


def _software_version() -> str:
    try:
        from importlib.metadata import version

        return version("bpda-slam")
    except Exception:  # pragma: no cover - not installed
        return "unknown"


class _RawFile:
    """An unbuffered binary output for the MCAP writer: every write reaches the operating
    system at once, so a chunk is on disk (in the page cache) as soon as it is finished and a
    SIGKILL loses only the chunk still being built. (A ``RawIOBase`` would be wrapped in a
    ``BufferedWriter`` by mcap; this class is not one.)"""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


@dataclass(frozen=True)
class _DatasetInfo:
    """What the log needs of a data set besides its frames (sent to the writer process)."""

    name: str
    class_names: tuple[str, ...]
    sensor: SensorModel | None
    description: str
    ground_truth_landmarks: tuple[GroundTruthLandmark, ...] | None
    length: int
    first_has_gt: bool

    @classmethod
    def of(cls, dataset: Dataset) -> _DatasetInfo:
        n = len(dataset)
        return cls(
            name=str(getattr(dataset, "name", "")),
            class_names=tuple(dataset.class_names),
            sensor=dataset.sensor,
            description=str(getattr(dataset, "description", "") or ""),
            ground_truth_landmarks=dataset.ground_truth_landmarks,
            length=n,
            first_has_gt=n > 0 and dataset[0].T_world_body_gt is not None,
        )


class _LogEncoder:
    """Turns the pipeline's events into the run log's records and writes them (DESIGN.md §6
    "Run log"; the format is ``docs/runlog.md``). :class:`RunLogWriter` drives it, in a writer
    process or in the caller's; it gets each step's input frame with the step.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        snapshot_every: int = DEFAULT_SNAPSHOT_EVERY,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        pose_tolerance: float = DEFAULT_POSE_TOLERANCE,
        compression: CompressionType = CompressionType.ZSTD,
    ) -> None:
        _check_params(snapshot_every, chunk_size, pose_tolerance)
        self.path = Path(path)
        self.snapshot_every = int(snapshot_every)
        self.chunk_size = int(chunk_size)
        self.pose_tolerance = float(pose_tolerance)
        try:
            self._file = _RawFile(self.path)
        except OSError as exc:
            raise RunLogError(f"{self.path}: cannot create run log: {exc.strerror}") from exc
        self._mcap = McapWriter(self._file, chunk_size=self.chunk_size, compression=compression)
        self._mcap.start(profile="", library=f"bpda-slam/{_software_version()} run log")
        self._enc = _encoder()
        self._scenario: ScenarioWriter | None = None
        self._channels: dict[str, int] = {}
        self._landmarks = _LandmarkScene(self._enc)
        # exact trajectory as the estimator holds it, and the values last logged (the reader's)
        self._exact = np.zeros((0, 4, 4))
        self._logged = np.zeros((0, 4, 4))
        self._known = np.zeros(0, dtype=bool)
        self._n_frames = 0
        self._last_frame = -1
        self._last_stamp = 0.0
        self._last_snapshot = -1
        self._counts = {
            "frames": 0,
            "detections": 0,
            "ambiguous": 0,
            "tempered": 0,
            "births": 0,
            "existing": 0,
            "rejected_decisions": 0,
            "skipped_decisions": 0,
            "removed": 0,
            "rejected_later": 0,
            "pose_updates": 0,
        }
        self._summary: dict[str, Any] | None = None
        self._wrote_summary = False
        self._closed = False
        self.step_seconds = 0.0
        """Seconds spent encoding and writing the frames."""
        self.caller_ms_per_frame: float | None = None
        """What logging cost the estimator's process per frame (set by the driver)."""

    @property
    def mean_step_ms(self) -> float:
        return 1e3 * self.step_seconds / max(self._n_frames, 1)

    # -- channels -------------------------------------------------------------------------

    def _register(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        if topic in JSON_SCHEMAS or topic in EVENT_SCHEMAS:
            name = JSON_SCHEMAS.get(topic) or EVENT_SCHEMAS[topic]
            sid = self._mcap.register_schema(name, _SCHEMA_JSON, schema_bytes(name))
            cid = self._mcap.register_channel(topic, _MESSAGE_JSON, sid)
        else:
            fs = foxglove_schema(FOXGLOVE_SCHEMAS[topic])
            sid = self._mcap.register_schema(fs.name, fs.encoding, fs.data)
            cid = self._mcap.register_channel(topic, _PROTOBUF, sid)
        self._channels[topic] = cid
        return cid

    def _add(self, topic: str, data: bytes, ns: int, sequence: int) -> None:
        self._mcap.add_message(
            self._channels[topic], log_time=ns, data=data, publish_time=ns, sequence=sequence
        )

    # -- sink protocol --------------------------------------------------------------------

    def on_start(self, dataset: _DatasetInfo, config: dict) -> None:
        """Metadata ``bpda.run``, the scenario header and the ground-truth landmarks."""
        self._check_open()
        if self._scenario is not None:
            raise RunLogError(f"{self.path}: on_start called twice")
        self._landmarks.class_names = tuple(dataset.class_names)
        try:
            self._scenario = ScenarioWriter(
                self._mcap,
                self._landmarks.class_names,
                sensor=dataset.sensor,
                description=dataset.description or None,
                ground_truth_poses=dataset.first_has_gt,
            )
        except ScenarioError as exc:
            raise RunLogError(f"{self.path}: {exc}") from exc
        strategy = config.get("strategy", "")
        self._mcap.add_metadata(
            RUN_METADATA,
            {
                "format_version": RUNLOG_FORMAT_VERSION,
                "config": json.dumps(jsonable(config)),
                "strategy": str(strategy),
                "dataset": dataset.name,
                "frames_in_dataset": str(dataset.length),
                "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                "software_version": _software_version(),
                "snapshot_every": str(self.snapshot_every),
                "pose_tolerance": repr(self.pose_tolerance),
                "sigma_scale": repr(SIGMA_SCALE),
            },
        )
        for topic in (*JSON_SCHEMAS, *FOXGLOVE_SCHEMAS):
            self._register(topic)
        if dataset.ground_truth_landmarks is not None:
            self._scenario.write_ground_truth_landmarks(dataset.ground_truth_landmarks)

    def on_step(self, result: StepResult, frame: Frame) -> None:
        """Everything about one frame: its input ``frame`` and what the estimator reported
        (records, landmarks, poses, Foxglove views)."""
        t0 = time.perf_counter()
        self._check_open()
        if self._scenario is None:
            raise RunLogError(f"{self.path}: on_step before on_start")
        t = int(result.frame)
        ns = round(float(result.stamp) * 1e9)
        try:
            self._scenario.write_frame(frame)
        except ScenarioError as exc:
            raise RunLogError(
                f"{self.path}: frame {t}: the run log's input channels need frames 0, 1, 2, ... "
                f"in order ({exc.problem})"
            ) from exc
        stamp = float(result.stamp)
        self._count_records(result.associations)
        self._add(ASSOCIATIONS_TOPIC, _records_json(t, stamp, result.associations), ns, t)
        changed = result.landmarks_changed
        removed = [int(j) for j in result.landmarks_removed]
        self._add(
            LANDMARKS_TOPIC,
            _dumps(
                {
                    "frame": t,
                    "stamp": stamp,
                    "changed": _landmark_rows(changed),
                    "removed": removed,
                }
            ),
            ns,
            t,
        )
        self._counts["removed"] += len(removed)
        self._add(SCENE_TOPIC, self._landmarks.scene(ns, changed, removed), ns, t)
        self._poses(t, stamp, ns, result)
        T = np.asarray(result.T_world_body, dtype=float).tolist()
        cur = [T[0][3], T[1][3], T[2][3], *quat_from_R_rows([row[:3] for row in T[:3]])]
        self._add(TF_TOPIC, self._enc.frame_transform(ns, cur), ns, t)
        if t % self.snapshot_every == 0:
            self._snapshot(t, ns)
        self._counts["rejected_later"] += len(result.rejected)
        if result.sensor_statistics is not None:
            self._add(
                EXISTENCE_TOPIC,
                _existence_json(t, stamp, result.existence, result.sensor_statistics),
                ns,
                t,
            )
        if result.loop_closures:  # docs/loop-closure.md "Records"
            self._register(LOOP_CLOSURES_TOPIC)
            self._add(
                LOOP_CLOSURES_TOPIC,
                _dumps(
                    {
                        "frame": t,
                        "stamp": stamp,
                        "records": [jsonable(r) for r in result.loop_closures],
                    }
                ),
                ns,
                t,
            )
        self._add(
            TIMINGS_TOPIC,
            _dumps(
                {
                    "frame": t,
                    "stamp": stamp,
                    "frontend_ms": float(result.timings.frontend_ms),
                    "backend_ms": float(result.timings.backend_ms),
                    "skipped": int(result.skipped_detections),
                    "recoveries": int(result.backend_recoveries),
                    "rejected": [[int(f), int(i)] for f, i in result.rejected],
                }
            ),
            ns,
            t,
        )
        self._n_frames += 1
        self._counts["frames"] = self._n_frames
        self._last_frame = t
        self._last_stamp = stamp
        self.step_seconds += time.perf_counter() - t0

    def _count_records(self, records: Sequence[AssociationRecord]) -> None:
        c = self._counts
        c["detections"] += len(records)
        for r in records:
            if r.ambiguous:
                c["ambiguous"] += 1
            if r.tempered:
                c["tempered"] += 1
            d = r.decision
            if d is Decision.NEW:
                c["births"] += 1
            elif d is Decision.EXISTING:
                c["existing"] += 1
            elif d is Decision.REJECTED:
                c["rejected_decisions"] += 1
            else:
                c["skipped_decisions"] += 1

    def _grow(self, n: int) -> None:
        if n <= len(self._known):
            return
        cap = max(n, 2 * len(self._known), 64)
        for name in ("_exact", "_logged"):
            old = getattr(self, name)
            new = np.zeros((cap, 4, 4))
            new[: len(old)] = old
            setattr(self, name, new)
        known = np.zeros(cap, dtype=bool)
        known[: len(self._known)] = self._known
        self._known = known

    def _poses(self, t: int, stamp: float, ns: int, result: StepResult) -> None:
        """``/bpda/poses``: the changed poses that moved by more than ``pose_tolerance`` since
        they were last logged, and always the current frame's."""
        frames = np.asarray(result.changed_frames, dtype=np.int64).reshape(-1)
        poses = np.asarray(result.changed_poses, dtype=float).reshape(-1, 4, 4)
        if len(frames):
            if frames.min() < 0:
                raise RunLogError(f"{self.path}: frame {t}: negative frame in changed_frames")
            self._grow(int(frames.max()) + 1)
        self._exact[frames] = poses
        fresh = ~self._known[frames]
        if self.pose_tolerance > 0 and len(frames):
            moved = np.abs(poses - self._logged[frames]).reshape(len(frames), 16).max(axis=1)
            keep = fresh | (moved > 0.9 * self.pose_tolerance) | (frames == t)
        else:
            keep = np.ones(len(frames), dtype=bool)
        kf, kp = frames[keep], poses[keep]
        self._logged[kf] = kp
        self._known[kf] = True
        self._counts["pose_updates"] += len(kf)
        p7 = pose7_from_Ts(kp)
        if self.pose_tolerance > 0:  # shorter numbers; below a fortieth of the tolerance
            d_t, d_q = pose_decimals(self.pose_tolerance)
            p7[:, :3] = np.round(p7[:, :3], d_t)
            p7[:, 3:] = np.round(p7[:, 3:], d_q)
        msg = {"frame": t, "stamp": stamp, "frames": kf.tolist(), "poses": p7.tolist()}
        self._add(POSES_TOPIC, _dumps(msg), ns, t)

    def _snapshot(self, t: int, ns: int) -> None:
        """``/bpda/trajectory``: the whole trajectory as the estimator holds it now (pose ``k``
        is frame ``k``: the frames are consecutive from 0, as the scenario channels require)."""
        n = int(np.flatnonzero(self._known)[-1]) + 1 if self._known.any() else 0
        data = self._enc.poses_in_frame(
            ns, pose7_from_Ts(self._exact[:n]) if n else np.zeros((0, 7))
        )
        self._add(TRAJECTORY_TOPIC, data, ns, t)
        self._last_snapshot = t

    def on_finish(self, summary: RunSummary) -> None:
        """The last snapshot, then the converged trajectory and final landmarks."""
        self._check_open()
        ns = round(self._last_stamp * 1e9)
        t = max(self._last_frame, 0)
        if self._n_frames and self._last_snapshot != t:
            self._snapshot(t, ns)
        frames = np.asarray(summary.frames, dtype=np.int64)
        traj = np.asarray(summary.trajectory, dtype=float).reshape(-1, 4, 4)
        order = np.argsort(frames, kind="stable")
        frames, traj = frames[order], traj[order]
        self._add(
            TRAJECTORY_CONVERGED_TOPIC, self._enc.poses_in_frame(ns, pose7_from_Ts(traj)), ns, t
        )
        landmarks = tuple(summary.landmarks)
        self._add(SCENE_CONVERGED_TOPIC, self._landmarks.scene(ns, landmarks, ()), ns, t)
        self._add(
            CONVERGED_TOPIC,
            _dumps(
                {
                    "frame": t,
                    "stamp": self._last_stamp,
                    "frames": _ranges(frames),
                    "landmarks": _landmark_rows(landmarks),
                    "associations": [
                        [int(f), int(i), -1 if j is None else int(j)]
                        for f, i, j in summary.associations
                    ],
                }
            ),
            ns,
            t,
        )
        counts = dict(self._counts)
        counts["landmarks_final"] = len(landmarks)
        counts["skipped_detections"] = int(summary.skipped_detections)
        counts["backend_recoveries"] = int(summary.backend_recoveries)
        self._summary = {
            "counts": counts,
            "estimator_counts": jsonable(summary.extra.get("counts", {})),
            "existence": jsonable(summary.extra.get("existence")),
            "runtime_s": float(summary.runtime_s),
            "strategy": str(summary.extra.get("strategy", "")),
        }
        self._mcap.flush()  # the run's data is on disk before the summary that vouches for it

    def write_metrics(self, metrics: dict[str, Any]) -> None:
        """Write ``bpda.summary`` with the run's metrics (DESIGN.md §5) and counts; called by
        the app after ``on_finish`` and before :meth:`close`."""
        self._check_open()
        if self._summary is None:
            raise RunLogError(f"{self.path}: write_metrics before on_finish")
        self._write_summary(metrics)

    def _write_summary(self, metrics: dict[str, Any] | None) -> None:
        if self._wrote_summary:
            raise RunLogError(f"{self.path}: bpda.summary was already written")
        assert self._summary is not None
        self._mcap.add_metadata(
            SUMMARY_METADATA,
            {
                "metrics": json.dumps(None if metrics is None else jsonable(metrics)),
                "counts": json.dumps(self._summary["counts"]),
                "estimator_counts": json.dumps(self._summary["estimator_counts"]),
                "existence": json.dumps(self._summary["existence"]),
                "runtime_s": repr(self._summary["runtime_s"]),
                "writer_ms_per_frame": repr(self.mean_step_ms),
                "caller_ms_per_frame": json.dumps(self.caller_ms_per_frame),
                "finished": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            },
        )
        self._wrote_summary = True

    def close(self) -> None:
        """Finish the MCAP file (summary section, footer); idempotent. After ``on_finish``
        without :meth:`write_metrics`, ``bpda.summary`` is written with ``metrics`` null."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._summary is not None and not self._wrote_summary:
                self._write_summary(None)
            if self._scenario is not None:
                self._scenario.close()  # does not finish the writer it was given
            self._mcap.finish()
        finally:
            self._file.close()

    def _check_open(self) -> None:
        if self._closed:
            raise RunLogError(f"{self.path}: the run log is closed")
