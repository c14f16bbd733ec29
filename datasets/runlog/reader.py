"""Reading a run log with random access by frame: :class:`RunLog` (DESIGN.md §6;
``docs/runlog.md``), :func:`open_log` and :func:`summarize_log`."""

from __future__ import annotations

import json
import mmap
import os
import threading
from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, Final

import numpy as np

from bpda_slam.core.geometry import Ts_from_pose7
from bpda_slam.core.types import AssociationRecord, Detection, GroundTruthLandmark

from ..mcap_io import MAGIC, ClosingContext, decompress_chunk
from ..scenario import METADATA_NAME
from ..status import RUN_METADATA, SUMMARY_METADATA, FileStatus
from .decode import (
    _detections,
    _existence_of,
    _float,
    _from_ranges,
    _landmark_state,
    _maybe_json,
    _record,
)
from .format import (
    _PROTOBUF,
    CONVERGED_TOPIC,
    DEFAULT_SNAPSHOT_EVERY,
    TRAJECTORY_CONVERGED_TOPIC,
    TRAJECTORY_TOPIC,
    RunLogError,
)
from .foxglove import _ProtoSchema, decode_poses_in_frame, foxglove_schema
from .history import _LandmarkHistory, _PoseHistory
from .index import _Index, _Loc, _Scanner
from .values import ConvergedResult, ExistenceLog, FrameState, LandmarkSet


class RunLog(ClosingContext):
    """A run log opened for random access by frame (DESIGN.md §6; ``docs/runlog.md``).

    Opening reads the file once: metadata, per-frame counts and timings, the landmark history
    and the pose updates are decoded into numpy arrays; detections, association records and
    trajectory snapshots are located (chunk and byte range) and decoded on demand, a chunk at a
    time (a few recent chunks are cached). A file cut short (a killed run) is read up to the
    damage: :attr:`truncated` says where, and only frames whose last message (``/bpda/timings``)
    was read count.

    ``max_frames`` reads only the start of the file, up to the chunk that completes that many
    frames: a quick look at a long log (the viewer shows it while the whole file is read).
    :attr:`partial` says whether the file goes on; a partial log has no summary or metrics.

    Use as a context manager or call :meth:`close` to release the file.
    """

    _CHUNK_CACHE: Final = 6

    def __init__(self, path: str | os.PathLike[str], *, max_frames: int | None = None) -> None:
        self.path = Path(path)
        label = str(path)
        self._lock = threading.Lock()
        self._closed = False
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"max_frames must be at least 1, got {max_frames}")
        try:
            self._fh: IO[bytes] = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise RunLogError(f"{label}: cannot open: {exc.strerror or exc}") from exc
        try:
            size = os.fstat(self._fh.fileno()).st_size
            head = self._fh.read(len(MAGIC))
            if head != MAGIC:
                raise RunLogError(f"{label}: not an MCAP file (no MCAP magic at the start)")
            self._buf: mmap.mmap | bytes = (
                mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
            )
            ix = _Index()
            _Scanner(self.path, self._buf, ix, max_frames).run()
            self._ix = ix
            self.partial = ix.stopped_at is not None
            self._build(label)
        except BaseException:
            self.close()
            raise
        self._cache: OrderedDict[int, bytes] = OrderedDict()

    # -- building the indexes -------------------------------------------------------------

    def _build(self, label: str) -> None:
        ix = self._ix
        run = ix.metadata.get(RUN_METADATA)
        if run is None:
            raise RunLogError(
                f"{label}: no {RUN_METADATA!r} metadata record: not a bpda-slam run log"
                + (f" (the file is damaged at byte {ix.damage[0]})" if ix.damage else "")
            )
        self.run_metadata = dict(run)
        self.config: dict[str, Any] = json.loads(run.get("config", "{}"))
        self.strategy: str = run.get("strategy", "")
        self.dataset_name: str = run.get("dataset", "")
        self.created: str = run.get("created", "")
        self.software_version: str = run.get("software_version", "")
        self.pose_tolerance = float(run.get("pose_tolerance", "0"))
        self.snapshot_every = int(run.get("snapshot_every", str(DEFAULT_SNAPSHOT_EVERY)))
        scen = ix.metadata.get(METADATA_NAME, {})
        self.class_names: tuple[str, ...] = tuple(json.loads(scen.get("classes", "[]")))
        summary = ix.metadata.get(SUMMARY_METADATA)
        self.complete = summary is not None
        self.summary: dict[str, Any] | None = (
            None if summary is None else {k: _maybe_json(v) for k, v in summary.items()}
        )
        self.metrics: dict[str, Any] | None = None if summary is None else self.summary["metrics"]  # type: ignore[index]
        # complete frames: 0..n-1 all with their last message
        n = 0
        while n in ix.timings:
            n += 1
        self.num_frames = n
        self.truncated: str | None = None
        expected = int(run.get("frames_in_dataset", "0") or 0) or None
        self.status: FileStatus = (
            FileStatus.complete(n, ix.size)
            if self.complete
            else FileStatus.interrupted(n, ix.size, expected)
        )
        if ix.damage is not None:
            offset, cause, cut = ix.damage
            rec = f"; {ix.recovered} messages recovered from the cut chunk" if ix.recovered else ""
            self.truncated = (
                f"{label}: truncated or damaged at byte offset {offset} of {ix.size} ({cause}); "
                f"{n} complete frames (0..{n - 1}){rec}"
            )
            self.status = FileStatus.stopped(n, cut, offset, ix.size, cause, expected, ix.recovered)
        self._build_frames()
        self._poses = _PoseHistory(ix.pose_msgs, n)
        ix.pose_msgs.clear()
        self._landmarks = _LandmarkHistory(self.path, ix.lm_msgs, n, len(self.class_names))
        ix.lm_msgs.clear()
        self._removed_at = self._landmarks.removed_at

    def _build_frames(self) -> None:
        ix, n = self._ix, self.num_frames
        self.stamps = np.array([float(ix.timings[t]["stamp"]) for t in range(n)])
        self.frontend_ms = np.array([_float(ix.timings[t]["frontend_ms"]) for t in range(n)])
        self.backend_ms = np.array([_float(ix.timings[t]["backend_ms"]) for t in range(n)])
        counts = np.array([ix.rec_counts.get(t, (0, 0, 0, 0)) for t in range(n)]).reshape(-1, 4)
        self._rec_counts = counts
        self.ambiguous_frames: list[int] = np.flatnonzero(counts[:, 1]).tolist()
        self.tempered_frames: list[int] = np.flatnonzero(counts[:, 2]).tolist()

    # -- properties -----------------------------------------------------------------------

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """Every metadata record of the file, by name (values are the raw strings)."""
        return {k: dict(v) for k, v in self._ix.metadata.items()}

    @property
    def topic_bytes(self) -> dict[str, int]:
        """Bytes of message data per topic (uncompressed)."""
        return dict(sorted(self._ix.topic_bytes.items()))

    @property
    def topic_messages(self) -> dict[str, int]:
        return dict(sorted(self._ix.topic_messages.items()))

    @property
    def file_size(self) -> int:
        return self._ix.size

    @property
    def counts(self) -> dict[str, int]:
        """Decisions over the complete frames: detections, ambiguous, tempered, births,
        landmark removals and pose updates."""
        c = self._rec_counts.sum(axis=0) if len(self._rec_counts) else np.zeros(4, dtype=int)
        removed = sum(len(v) for t, v in self._removed_at.items() if t < self.num_frames)
        return {
            "frames": self.num_frames,
            "detections": int(c[0]),
            "ambiguous": int(c[1]),
            "tempered": int(c[2]),
            "births": int(c[3]),
            "removed": int(removed),
            "pose_updates": self._poses.count,
        }

    @property
    def loop_closures(self) -> list[dict[str, Any]]:
        """The ``/bpda/loop_closures`` records of the complete frames, in frame order: judged
        candidates (``kind: "candidate"``) and closure events (``kind: "event"``,
        docs/loop-closure.md "Records"); empty for a log without that channel."""
        lc = self._ix.loop_closures
        return [r for t in sorted(lc) if t < self.num_frames for r in lc[t]]

    @property
    def ground_truth_landmarks(self) -> tuple[GroundTruthLandmark, ...] | None:
        raw = self._ix.gt_landmark_msg
        if raw is None:
            return None
        index = {name: i for i, name in enumerate(self.class_names)}
        return tuple(
            GroundTruthLandmark(int(lm["id"]), np.asarray(lm["position"]), index[lm["class"]])
            for lm in json.loads(raw)["landmarks"]
        )

    @property
    def online_trajectory(self) -> np.ndarray:
        """``(N, 4, 4)``: each frame's pose as estimated at that frame (exact)."""
        rows = self._poses.own(self.path, self.num_frames)
        return Ts_from_pose7(rows) if len(rows) else np.zeros((0, 4, 4))

    @property
    def converged(self) -> ConvergedResult | None:
        """The converged trajectory and final landmarks, or ``None`` (run not finished)."""
        conv, loc = self._ix.converged, self._ix.converged_traj
        if conv is None or loc is None:
            return None
        frames = _from_ranges(conv["frames"])
        poses = self._decode_poses_in_frame(loc)
        if len(poses) != len(frames):
            raise RunLogError(
                f"{self.path}: {TRAJECTORY_CONVERGED_TOPIC} has {len(poses)} poses, "
                f"{CONVERGED_TOPIC} lists {len(frames)} frames"
            )
        lms = {int(r["id"]): _landmark_state(r) for r in conv["landmarks"]}
        assoc = conv.get("associations")
        final = (
            None
            if assoc is None
            else {(int(f), int(i)): (None if j < 0 else int(j)) for f, i, j in assoc}
        )
        return ConvergedResult(frames, Ts_from_pose7(poses), lms, final)

    # -- access ---------------------------------------------------------------------------

    def _chunk(self, k: int) -> bytes:
        src = self._ix.chunks[k]
        if src.data is not None:
            return src.data
        with self._lock:
            data = self._cache.get(k)
            if data is not None:
                self._cache.move_to_end(k)
                return data
            if self._closed:
                raise RunLogError(f"{self.path}: the log was closed")
            with memoryview(self._buf) as view:
                raw = view[src.offset : src.offset + src.length]
                data = decompress_chunk(src.compression, raw, src.uncompressed_size)
            self._cache[k] = data
            if len(self._cache) > self._CHUNK_CACHE:
                self._cache.popitem(last=False)
        return data

    def _data(self, loc: _Loc) -> bytes:
        return self._chunk(loc.chunk)[loc.start : loc.end]

    def _decode_poses_in_frame(self, loc: _Loc) -> np.ndarray:
        """``(n, 7)`` poses of a ``foxglove.PosesInFrame`` (decoded with protobuf from the
        official descriptor stored in the file)."""
        schema = foxglove_schema("foxglove.PosesInFrame")
        for name, encoding, data in self._ix.schemas.values():
            if name == "foxglove.PosesInFrame" and encoding == _PROTOBUF:
                schema = _ProtoSchema(name, encoding, bytes(data))
                break
        return decode_poses_in_frame(schema, self._data(loc))

    def _check_frame(self, frame: int) -> int:
        t = int(frame)
        if not 0 <= t < self.num_frames:
            raise RunLogError(
                f"{self.path}: frame {t} is not in the log "
                f"(complete frames 0..{self.num_frames - 1})"
            )
        return t

    def trajectory_at(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """``(frames (M,), T_world_body (M, 4, 4))`` as estimated online at ``frame``: the
        nearest checkpoint at or before it plus the pose updates after it."""
        t = self._check_frame(frame)
        frames, pose7 = self._poses.at(t)
        return frames, Ts_from_pose7(pose7)

    def landmarks_at(self, frame: int) -> LandmarkSet:
        """Every landmark held at ``frame`` (tentative ones included), id -> state: the last
        update of each id at or before ``frame`` (one vectorised search over the history
        sorted by id and frame), without the ids removed by then."""
        t = self._check_frame(frame)
        return self._landmarks.at(t)

    def detections_at(self, frame: int) -> tuple[Detection, ...]:
        """The frame's detections from the input channel ``/detections``."""
        t = self._check_frame(frame)
        loc = self._ix.detections.get(t)
        if loc is None:
            return ()
        return _detections(json.loads(self._data(loc))["detections"], len(self.class_names))

    def associations_at(self, frame: int) -> tuple[AssociationRecord, ...]:
        """The frame's association records (DESIGN.md §2.8)."""
        t = self._check_frame(frame)
        loc = self._ix.records.get(t)
        if loc is None:
            return ()
        msg = json.loads(self._data(loc))
        return tuple(_record(t, r) for r in msg["records"])

    def existence_at(self, frame: int) -> ExistenceLog | None:
        """The frame's existence changes and learned sensor statistics
        (docs/design-existence.md), or ``None`` (a run under ``landmarks.rule = count``)."""
        t = self._check_frame(frame)
        loc = self._ix.existence.get(t)
        if loc is None:
            return None
        return _existence_of(t, json.loads(self._data(loc)))

    def state_at(self, frame: int) -> FrameState:
        """Everything the estimator held at ``frame`` (see :class:`FrameState`)."""
        t = self._check_frame(frame)
        frames, poses = self.trajectory_at(t)
        hit = np.flatnonzero(frames == t)
        if not len(hit):
            raise RunLogError(f"{self.path}: frame {t}: its own pose is missing from /bpda/poses")
        gt = self._ix.gt_poses.get(t)
        return FrameState(
            frame=t,
            stamp=float(self.stamps[t]),
            trajectory_frames=frames,
            trajectory_poses=poses,
            T_world_body=poses[hit[0]],
            landmarks=self.landmarks_at(t),
            detections=self.detections_at(t),
            associations=self.associations_at(t),
            T_world_body_gt=None if gt is None else Ts_from_pose7(gt)[0],
            landmarks_removed=self._removed_at.get(t, ()),
            frontend_ms=float(self.frontend_ms[t]),
            backend_ms=float(self.backend_ms[t]),
        )

    def all_associations(self, ambiguous_only: bool = False) -> Iterator[AssociationRecord]:
        """Every association record in frame order (each carries its ``frame``); with
        ``ambiguous_only``, only those whose posterior was ambiguous (DESIGN.md §2.5)."""
        frames = self.ambiguous_frames if ambiguous_only else range(self.num_frames)
        for t in frames:
            for r in self.associations_at(t):
                if r.ambiguous or not ambiguous_only:
                    yield r

    def snapshot(self, frame: int) -> np.ndarray:
        """``(M, 4, 4)`` poses of the ``/bpda/trajectory`` snapshot written at ``frame`` (pose
        ``k`` is frame ``k``); raises when no snapshot was written then."""
        t = int(frame)
        loc = self._ix.snapshots.get(t)
        if loc is None:
            raise RunLogError(f"{self.path}: no {TRAJECTORY_TOPIC} snapshot at frame {t}")
        return Ts_from_pose7(self._decode_poses_in_frame(loc))

    @property
    def snapshot_frames(self) -> list[int]:
        return sorted(self._ix.snapshots)

    # -- lifetime -------------------------------------------------------------------------

    def close(self) -> None:
        """Release the file; safe while other threads read (they finish their chunk first,
        later reads raise :class:`RunLogError`)."""
        with self._lock:
            self._closed = True
            buf = getattr(self, "_buf", None)
            if isinstance(buf, mmap.mmap):
                buf.close()
            self._buf = b""
            fh = getattr(self, "_fh", None)
            if fh is not None:
                fh.close()

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        state = "partial" if self.partial else "complete" if self.complete else "incomplete"
        return f"RunLog({str(self.path)!r}, {self.num_frames} frames, {self.strategy}, {state})"


def open_log(path: str | os.PathLike[str], *, max_frames: int | None = None) -> RunLog:
    """Open a run log for random access by frame (DESIGN.md §6). Raises :class:`RunLogError`
    for a file that is not one; a truncated file opens with :attr:`RunLog.truncated` set.
    ``max_frames`` reads only the file's first frames (:attr:`RunLog.partial`)."""
    return RunLog(path, max_frames=max_frames)


def summarize_log(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What ``bpda-slam inspect`` prints about a run log: frames, strategy, configuration,
    metrics, decision counts (ambiguous, tempered, births), and bytes of message data per
    topic (DESIGN.md §6)."""
    with open_log(path) as log:
        conv = log._ix.converged
        return {
            "path": str(log.path),
            "file_bytes": log.file_size,
            "frames": log.num_frames,
            "complete": log.complete,
            "truncated": log.truncated,
            "status": log.status.as_dict(),
            "strategy": log.strategy,
            "dataset": log.dataset_name,
            "created": log.created,
            "software_version": log.software_version,
            "classes": list(log.class_names),
            "config": log.config,
            "metrics": log.metrics,
            "counts": log.counts,
            "ambiguous": log.counts["ambiguous"],
            "tempered": log.counts["tempered"],
            "births": log.counts["births"],
            "landmarks_final": None if conv is None else len(conv["landmarks"]),
            "snapshots": len(log.snapshot_frames),
            "bytes_per_topic": log.topic_bytes,
            "messages_per_topic": log.topic_messages,
        }
