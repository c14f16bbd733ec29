"""The live run model: a run held in memory, fed step by step (docs/viewer.md).

``bpda-slam demo`` streams the estimator's steps into a :class:`LiveRun` as they happen (it
is a pipeline sink: ``on_start``/``on_step``/``on_finish``), and re-runs started from the
viewer stream into one from a worker process (as compact
:class:`~bpda_slam.viewer.deltas.StepDelta`).

**Trajectory history.** Like the run log, the live model keeps a past position only when it
moved more than ``position_tolerance`` metres since it was last kept
(:class:`~bpda_slam.viewer.deltas.DeltaEncoder`), plus a full copy every
:data:`CHECKPOINT_EVERY` frames; the current pose is always exact.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from bpda_slam.core.types import (
    AssociationRecord,
    Dataset,
    LandmarkState,
    LandmarkStatus,
    RunSummary,
    StepResult,
)

from .closures import ClosureIndex
from .deltas import DEFAULT_POSITION_TOLERANCE, DeltaEncoder, StepDelta
from .run_index import RunIndex, new_index
from .views import (
    VIEW_CACHE,
    DatasetInputs,
    FrameSeries,
    FrameView,
    RunInputs,
    ViewerError,
    clamp_frame,
    frame_series,
)

CHECKPOINT_EVERY = 32
"""Frames between full copies of the trajectory and landmark set in :class:`LiveRun`."""


class LiveRun:
    """A run held in memory, fed by the pipeline as a sink or by :meth:`add_delta`.

    Thread-safe: one thread writes (the pipeline, or a re-run's reader thread), any number
    read. ``listeners`` are called (without arguments) after every step and at the end.
    """

    def __init__(
        self,
        label: str = "live run",
        inputs: RunInputs | None = None,
        *,
        position_tolerance: float = DEFAULT_POSITION_TOLERANCE,
    ) -> None:
        self.label = label
        self.inputs: RunInputs = inputs  # type: ignore[assignment]
        self.class_names: tuple[str, ...] = () if inputs is None else tuple(inputs.class_names)
        self.config: dict[str, Any] = {}
        self.strategy = ""
        self.index = RunIndex()
        self.closures = ClosureIndex()
        self.summary: RunSummary | None = None
        self.error: str | None = None
        self._metrics: dict[str, Any] | None = None
        self._total = 0 if inputs is None else len(inputs)
        self._lock = threading.RLock()
        self._encoder = DeltaEncoder(position_tolerance)
        self._version = 0
        self._finished = False
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []
        self._records: list[tuple[AssociationRecord, ...]] = []
        self._frontend_ms: list[float] = []
        self._backend_ms: list[float] = []
        self._pos_kept = np.zeros((0, 3))
        self._pos_deltas: list[tuple[np.ndarray, np.ndarray]] = []
        self._pos_ckpt: dict[int, np.ndarray] = {}
        self._lm_current: dict[int, LandmarkState] = {}
        self._lm_deltas: list[tuple[tuple[LandmarkState, ...], tuple[int, ...]]] = []
        self._lm_ckpt: dict[int, dict[int, LandmarkState]] = {}
        self._n_confirmed: list[int] = []
        self._n_tentative: list[int] = []
        self._status_counts = {s: 0 for s in LandmarkStatus}
        self._ambiguous_frames: list[int] = []
        self._tempered_frames: list[int] = []
        self._views: OrderedDict[int, FrameView] = OrderedDict()
        self.listeners: list[Callable[[], None]] = []
        self.started_at = time.perf_counter()
        self.finished_at: float | None = None

    # -- sink protocol ---------------------------------------------------------------------

    def on_start(self, dataset: Dataset, config: dict) -> None:
        """Take the run's inputs and resolved configuration (pipeline sink protocol)."""
        with self._lock:
            if self.inputs is None:
                self.inputs = DatasetInputs(dataset)
            self.start(config, len(dataset), tuple(dataset.class_names))

    def on_step(self, result: StepResult) -> None:
        self.add_delta(self._encoder.encode(result))

    def on_finish(self, summary: RunSummary) -> None:
        self.summary = summary
        self.finish()

    # -- feeding ---------------------------------------------------------------------------

    def start(self, config: dict, total_frames: int, class_names: Sequence[str]) -> None:
        """Begin a run of ``total_frames`` frames with the resolved ``config``."""
        with self._lock:
            self.config = dict(config)
            self.strategy = str(config.get("strategy", ""))
            self.class_names = tuple(class_names)
            self._total = int(total_frames)
            self.index = new_index(config)
            self.closures = ClosureIndex()
            self.started_at = time.perf_counter()
        self._notify()

    def add_delta(self, d: StepDelta) -> None:
        """Append one step (frames must arrive in order 0, 1, 2, ...)."""
        with self._lock:
            t = len(self._poses)
            if d.frame != t:
                raise ViewerError(
                    f"{self.label}: frame {d.frame} arrived after frame {t - 1}; the viewer "
                    "needs frames numbered 0..N-1 in order"
                )
            self._stamps.append(d.stamp)
            self._poses.append(np.asarray(d.T_world_body, dtype=float))
            self._records.append(tuple(d.associations))
            self._frontend_ms.append(d.frontend_ms)
            self._backend_ms.append(d.backend_ms)
            need = t + 1
            if len(d.moved_frames):
                need = max(need, int(np.max(d.moved_frames)) + 1)
            if need > len(self._pos_kept):
                cap = max(need, 2 * len(self._pos_kept), 64)
                grown = np.full((cap, 3), np.nan)
                grown[: len(self._pos_kept)] = self._pos_kept
                self._pos_kept = grown
            self._pos_kept[d.moved_frames] = d.moved_positions
            self._pos_kept[t] = d.T_world_body[:3, 3]
            self._pos_deltas.append((np.asarray(d.moved_frames), np.asarray(d.moved_positions)))
            for st in d.landmarks_changed:
                old = self._lm_current.get(st.id)
                if old is not None:
                    self._status_counts[old.status] -= 1
                self._lm_current[st.id] = st
                self._status_counts[st.status] += 1
            for j in d.landmarks_removed:
                old = self._lm_current.pop(j, None)
                if old is not None:
                    self._status_counts[old.status] -= 1
            self._lm_deltas.append((tuple(d.landmarks_changed), tuple(d.landmarks_removed)))
            if t % CHECKPOINT_EVERY == 0:
                self._pos_ckpt[t] = self._pos_kept[: t + 1].copy()
                self._lm_ckpt[t] = dict(self._lm_current)
            self._n_confirmed.append(self._status_counts[LandmarkStatus.CONFIRMED])
            self._n_tentative.append(self._status_counts[LandmarkStatus.TENTATIVE])
            if any(r.ambiguous for r in d.associations):
                self._ambiguous_frames.append(t)
            if any(r.tempered for r in d.associations):
                self._tempered_frames.append(t)
            self.index.add_existence(t, d.existence, d.sensor_statistics)
            self.index.add_frame(t, d.associations)
            self.closures.add(d.loop_closures)
            self._version += 1
        self._notify()

    def finish(self, metrics: dict[str, Any] | None = None) -> None:
        """Mark the run finished (``metrics`` may also come later via :meth:`set_metrics`)."""
        with self._lock:
            self._finished = True
            self.finished_at = time.perf_counter()
            if metrics is not None:
                self._metrics = dict(metrics)
            self._version += 1
        self._notify()

    def set_metrics(self, metrics: dict[str, Any] | None) -> None:
        with self._lock:
            self._metrics = None if metrics is None else dict(metrics)
            self._version += 1
        self._notify()

    def fail(self, message: str) -> None:
        """The run stopped with an error (the frames so far stay viewable)."""
        with self._lock:
            self.error = message
            self._finished = True
            self._version += 1
        self._notify()

    def _notify(self) -> None:
        for fn in list(self.listeners):
            fn()

    # -- model protocol --------------------------------------------------------------------

    @property
    def total_frames(self) -> int:
        return max(self._total, len(self._poses))

    @property
    def finished(self) -> bool:
        return self._finished

    @property
    def version(self) -> int:
        return self._version

    @property
    def metrics(self) -> dict[str, Any] | None:
        return self._metrics

    def num_frames(self) -> int:
        return len(self._poses)

    def frame_view(self, frame: int) -> FrameView:
        t, s = clamp_frame(self, frame)
        with self._lock:
            view = self._views.get(s)
            if view is None:
                view = self._build_view(s)
                self._views[s] = view
                if len(self._views) > VIEW_CACHE:
                    self._views.popitem(last=False)
            else:
                self._views.move_to_end(s)
        if t != s:
            view = replace(view, frame=t)
        return view

    def _build_view(self, s: int) -> FrameView:
        c = (s // CHECKPOINT_EVERY) * CHECKPOINT_EVERY
        pos = np.full((s + 1, 3), np.nan)
        base = self._pos_ckpt[c]
        pos[: len(base)] = base
        lms = dict(self._lm_ckpt[c])
        for k in range(c + 1, s + 1):
            fr, p = self._pos_deltas[k]
            keep = fr <= s
            pos[fr[keep]] = p[keep]
            changed, removed = self._lm_deltas[k]
            for st in changed:
                lms[st.id] = st
            for j in removed:
                lms.pop(j, None)
        frames = np.flatnonzero(np.isfinite(pos).all(axis=1))
        gt = None if self.inputs is None else self.inputs.ground_truth_pose(s)
        return FrameView(
            s,
            s,
            self._stamps[s],
            frames,
            pos[frames],
            self._poses[s],
            lms,
            self._records[s],
            gt,
        )

    def ambiguous_frames(self) -> list[int]:
        with self._lock:
            return list(self._ambiguous_frames)

    def tempered_frames(self) -> list[int]:
        with self._lock:
            return list(self._tempered_frames)

    def online_positions(self) -> np.ndarray:
        """``(n, 3)``: each computed frame's position as estimated at that frame."""
        with self._lock:
            return np.array([T[:3, 3] for T in self._poses]).reshape(-1, 3)

    def series(self) -> FrameSeries:
        with self._lock:
            n = len(self._poses)
            frames = np.arange(n)
            online = np.array([T[:3, 3] for T in self._poses]).reshape(-1, 3)
            ent_max = np.asarray(self.index.entropy_max[:n], dtype=float)
            ent_mean = np.asarray(self.index.entropy_mean[:n], dtype=float)
            confirmed = np.asarray(self._n_confirmed, dtype=float)
            tentative = np.asarray(self._n_tentative, dtype=float)
            seen = np.asarray(self.index.gt_seen[:n], dtype=float)
        return frame_series(
            self.inputs,
            frames,
            online,
            ent_max,
            ent_mean,
            frames,
            confirmed,
            tentative,
            seen if self.index.has_detection_gt else None,
        )

    def timings(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            return np.asarray(self._frontend_ms), np.asarray(self._backend_ms)
