"""The run-log model: a run log adapted to the viewer's :class:`~bpda_slam.viewer.views.RunModel`
(docs/viewer.md "Performance").

:class:`LogRun` reads a log opened with :func:`bpda_slam.datasets.runlog.open_log`: its first
frames at once, the rest and the run index in a background thread. :class:`LogInputs` are the
run's inputs read from the same log (which is also the run's scenario file).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bpda_slam.core.geometry import Ts_from_pose7
from bpda_slam.core.types import Detection, LandmarkStatus, SensorModel
from bpda_slam.datasets.status import FileStatus

from .closures import ClosureIndex
from .run_index import new_index
from .views import VIEW_CACHE, FrameSeries, FrameView, clamp_frame, frame_series


class LogInputs:
    """:class:`RunInputs` read from a run log (which is also the run's scenario file).

    While :class:`LogRun` reads a long log, these hold its first frames; :meth:`reset` moves
    them to the whole log."""

    def __init__(self, log: Any, lock: threading.RLock) -> None:
        self._lock = lock
        self.reset(log)

    def reset(self, log: Any) -> None:
        """Read from ``log`` from now on (call with the lock held)."""
        self._log = log
        self.class_names = tuple(log.class_names)
        self.ground_truth_landmarks = log.ground_truth_landmarks
        self.sensor = _log_sensor(log)
        self._gt_T = _log_ground_truth(log)

    def __len__(self) -> int:
        return int(self._log.num_frames)

    def detections(self, frame: int) -> tuple[Detection, ...]:
        with self._lock:
            return tuple(self._log.detections_at(frame))

    def ground_truth_positions(self) -> np.ndarray | None:
        return None if self._gt_T is None else self._gt_T[:, :3, 3]

    def ground_truth_pose(self, frame: int) -> np.ndarray | None:
        if self._gt_T is None or frame >= len(self._gt_T):
            return None
        return self._gt_T[frame]


def _log_ground_truth(log: Any) -> np.ndarray | None:
    """``(N, 4, 4)`` ground-truth poses of a run log's frames, or ``None``.

    Uses ``RunLog.ground_truth_trajectory()`` when the reader offers it, else the reader's
    index of ``/ground_truth/poses`` (decoding every frame through ``state_at`` would take
    seconds on long logs)."""
    n = int(log.num_frames)
    fn = getattr(log, "ground_truth_trajectory", None)
    if callable(fn):
        out = fn()
        if out is None:
            return None
        T = out[1] if isinstance(out, tuple) else out
        return np.asarray(T, dtype=float).reshape(-1, 4, 4)[:n]
    gt = getattr(getattr(log, "_ix", None), "gt_poses", None)
    if not isinstance(gt, dict):
        return None
    if n == 0 or any(t not in gt for t in range(n)):
        return None
    return Ts_from_pose7(np.array([np.asarray(gt[t], dtype=float)[:7] for t in range(n)]))


def _expected_frames(log: Any) -> int:
    """Frames the run that wrote ``log`` meant to process (its data set's length), or 0."""
    try:
        return max(0, int(log.run_metadata.get("frames_in_dataset", 0)))
    except (AttributeError, TypeError, ValueError):
        return 0


def _log_sensor(log: Any) -> SensorModel | None:
    sensor = getattr(log, "sensor", None)
    if isinstance(sensor, SensorModel):
        return sensor
    try:
        import json

        from bpda_slam.datasets.scenario import METADATA_NAME

        raw = log.metadata.get(METADATA_NAME, {}).get("sensor")
        if not raw:
            return None
        s = json.loads(raw)
        return SensorModel(
            float(s["max_range"]),
            float(s.get("horizontal_fov_deg", 360.0)),
            float(s.get("vertical_fov_deg", 180.0)),
        )
    except (KeyError, TypeError, ValueError, AttributeError):
        return None


PREFIX_FRAMES = 100
"""Frames of a log read before :class:`LogRun` returns (the rest is read in the background)."""
SCAN_BACKOFF_S = 0.2
"""The background index scan pauses between frames while frames were drawn this recently."""
COUNT_SAMPLES = 400
"""Frames at which a log's landmark counts are sampled for the plot."""


class LogRun:
    """:class:`RunModel` over a run log (:func:`bpda_slam.datasets.runlog.open_log`).

    Opening takes a few milliseconds whatever the log's length: the log's first
    :data:`PREFIX_FRAMES` frames are read and can be drawn at once, and a background thread
    reads the whole file (``loading`` is true until then; the model grows like a live run,
    ``finished`` turning true when the whole log is in). The same thread then reads every
    frame's association records once to fill the :class:`RunIndex` (``index_progress`` goes
    from 0 to 1) and samples landmark counts for the plots. All access to the log goes through
    one lock (the reader's chunk cache is not thread-safe).

    ``background=False`` reads everything before returning. ``defer`` seconds: wait that long
    (or for :meth:`read_now`) before reading the rest, so that drawing the first frame does not
    compete with it for the CPU.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        background: bool = True,
        defer: float = 0.0,
        prefix_frames: int | None = None,
    ) -> None:
        from bpda_slam.datasets.runlog import open_log

        self.path = Path(path)
        first = prefix_frames if prefix_frames is not None else PREFIX_FRAMES
        self._log = open_log(self.path, max_frames=first if background else None)
        self._lock = threading.RLock()
        log = self._log
        self.label = f"{log.strategy or 'run'} on {log.dataset_name or self.path.stem}"
        self.class_names = tuple(log.class_names)
        self.config: dict[str, Any] = dict(log.config)
        self.strategy = str(log.strategy)
        self.inputs = LogInputs(log, self._lock)
        self.index = new_index(self.config)
        self._views: OrderedDict[int, FrameView] = OrderedDict()
        self._version = 0
        self._count_frames = np.zeros(0)
        self._confirmed = np.zeros(0)
        self._tentative = np.zeros(0)
        self.index_progress = 0.0
        self.load_error: str | None = None
        """Why the whole log could not be read (its first frames stay shown), or ``None``."""
        self._expected = _expected_frames(log)
        self._adopt(log)
        self._last_access = 0.0
        self.listeners: list[Callable[[], None]] = []
        self._closed = False
        self._go = threading.Event()
        self._loaded = threading.Event()
        self._defer = float(defer)
        self._thread: threading.Thread | None = None
        if not self.loading:
            self._loaded.set()
        if background:
            self._thread = threading.Thread(
                target=self._background, name="bpda-logrun-index", daemon=True
            )
            self._thread.start()
        else:
            self._scan()

    def _adopt(self, log: Any) -> None:
        """Take ``log``'s frames, metrics and online trajectory (lock held or not yet shared)."""
        self._log = log
        self.loading = bool(getattr(log, "partial", False))
        self.truncated: str | None = getattr(log, "truncated", None)
        self.file_status: FileStatus | None = None if self.loading else log.status
        self._metrics: dict[str, Any] | None = log.metrics
        self._n = int(log.num_frames)
        self.closures = ClosureIndex(getattr(log, "loop_closures", ()))
        self._online = np.asarray(log.online_trajectory)[:, :3, 3] if self._n else np.zeros((0, 3))

    def _load_whole(self) -> bool:
        """Replace the first frames by the whole log; ``False`` when that failed."""
        from bpda_slam.datasets.runlog import open_log

        try:
            whole = open_log(self.path)
        except Exception as exc:  # the first frames stay usable; say why the rest is missing
            self.load_error = f"{self.path}: reading the whole log failed: {exc}"
            with self._lock:
                self.loading = False
            return False
        with self._lock:
            if self._closed:
                whole.close()
                return False
            first = self._log
            self._adopt(whole)
            self.inputs.reset(whole)
            self._views.clear()
            first.close()
        self._notify()
        return True

    def read_now(self) -> None:
        """Start reading the whole log now instead of after ``defer`` seconds (the viewer
        calls this once its first frame is drawn)."""
        self._go.set()

    def wait_loaded(self, timeout: float | None = None) -> bool:
        """Read the whole log now and block until it is in (``finished``); ``False`` on
        timeout. Reading can fail: see :attr:`load_error`."""
        self.read_now()
        return self._loaded.wait(timeout)

    def _background(self) -> None:
        if self.loading and self._defer > 0:
            self._go.wait(self._defer)
        try:
            if self.loading and not self._load_whole():
                self._notify()
                return
        finally:
            self._loaded.set()
        self._scan()

    def _notify(self) -> None:
        self._version += 1
        for fn in list(self.listeners):
            fn()

    # -- background indexing ----------------------------------------------------------------

    def _scan(self) -> None:
        n = self._n
        try:
            step = max(1, n // 100)
            rows: list[tuple[Any, ...]] = []
            for t in range(n):
                if self._closed:
                    return
                if time.monotonic() - self._last_access < SCAN_BACKOFF_S:
                    time.sleep(0.005)  # a browser is scrubbing: let it have the CPU
                with self._lock:
                    recs = self._log.associations_at(t)
                    ex = self._log.existence_at(t)
                if ex is not None:
                    self.index.add_existence(t, ex.updates, ex.statistics)
                self.index.add_frame(t, recs)
                rows.extend(
                    (r.frame, r.index, r.landmark, r.decision, r.gt_landmark, r.has_gt)
                    for r in recs
                )
                if t % step == 0 or t == n - 1:
                    self.index_progress = (t + 1) / max(n, 1)
            self.index_progress = 1.0
            samples = np.unique(np.linspace(0, n - 1, min(n, COUNT_SAMPLES)).astype(int))
            conf, tent = [], []
            for t in samples.tolist():
                if self._closed:
                    return
                if time.monotonic() - self._last_access < SCAN_BACKOFF_S:
                    time.sleep(0.005)
                with self._lock:
                    lms = self._log.landmarks_at(t)
                conf.append(sum(s.status is LandmarkStatus.CONFIRMED for s in lms.values()))
                tent.append(sum(s.status is LandmarkStatus.TENTATIVE for s in lms.values()))
            self._count_frames = samples.astype(float)
            self._confirmed = np.asarray(conf, dtype=float)
            self._tentative = np.asarray(tent, dtype=float)
            if self._metrics is None:
                self._metrics = self._compute_metrics(rows)
        finally:
            self._notify()

    def _compute_metrics(self, rows: list[tuple[Any, ...]]) -> dict[str, Any] | None:
        """Metrics of a log written without them (DESIGN.md §5), from its converged result."""
        from .evaluation import metrics_from_log

        try:
            with self._lock:
                return metrics_from_log(self._log, self.inputs, self.config, rows)  # type: ignore[arg-type]
        except Exception:
            return None

    def wait_indexed(self, timeout: float | None = None) -> bool:
        """Block until the background index is complete (tests, benchmarks)."""
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return True

    # -- model protocol ---------------------------------------------------------------------

    @property
    def total_frames(self) -> int:
        """The log's frames (while it is read: the frames its run meant to process)."""
        return max(self._n, self._expected) if self.loading else self._n

    @property
    def finished(self) -> bool:
        return not self.loading

    @property
    def version(self) -> int:
        return self._version

    @property
    def metrics(self) -> dict[str, Any] | None:
        return self._metrics

    def num_frames(self) -> int:
        return self._n

    def frame_view(self, frame: int) -> FrameView:
        t, s = clamp_frame(self, frame)
        self._last_access = time.monotonic()
        with self._lock:
            view = self._views.get(s)
            if view is not None:
                self._views.move_to_end(s)
                return view
            frames, poses = self._log.trajectory_at(s)
            lms = self._log.landmarks_at(s)
            recs = self._log.associations_at(s)
            stamp = float(self._log.stamps[s])
        hit = np.flatnonzero(frames == s)
        T = poses[hit[0]] if len(hit) else poses[-1]
        view = FrameView(
            t,
            s,
            stamp,
            np.asarray(frames),
            np.asarray(poses)[:, :3, 3],
            T,
            lms,
            tuple(recs),
            self.inputs.ground_truth_pose(s),
        )
        with self._lock:
            self._views[s] = view
            if len(self._views) > VIEW_CACHE:
                self._views.popitem(last=False)
        return view

    def ambiguous_frames(self) -> list[int]:
        return list(self._log.ambiguous_frames)

    def tempered_frames(self) -> list[int]:
        return list(self._log.tempered_frames)

    def online_positions(self) -> np.ndarray:
        return self._online

    def series(self) -> FrameSeries:
        k = self.index.frames_indexed
        frames = np.arange(self._n)
        ent_max = np.full(self._n, np.nan)
        ent_mean = np.full(self._n, np.nan)
        ent_max[:k] = self.index.entropy_max[:k]
        ent_mean[:k] = self.index.entropy_mean[:k]
        seen = None
        if self.index.has_detection_gt and len(self._count_frames):
            gs = np.asarray(self.index.gt_seen, dtype=float)
            seen = gs[np.minimum(self._count_frames.astype(int), len(gs) - 1)]
        return frame_series(
            self.inputs,
            frames,
            self._online,
            ent_max,
            ent_mean,
            self._count_frames,
            self._confirmed,
            self._tentative,
            seen,
        )

    def timings(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self._log.frontend_ms), np.asarray(self._log.backend_ms)

    def close(self) -> None:
        self._closed = True
        self._go.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
        with self._lock:
            self._log.close()
