"""The run-log sink :class:`RunLogWriter` (DESIGN.md §6 "Run log"; ``docs/runlog.md``): the
pipeline's events to a writer process (:mod:`.process`) or to an encoder in this process
(:mod:`.file_writer`)."""

from __future__ import annotations

import contextlib
import os
import sys
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType

from bpda_slam.core.types import Dataset, Frame, RunSummary, StepResult

from ..mcap_io import ClosingContext
from .file_writer import _DatasetInfo, _LogEncoder
from .format import (
    DEFAULT_CHUNK_SIZE,
    DEFAULT_POSE_TOLERANCE,
    DEFAULT_SNAPSHOT_EVERY,
    RunLogError,
    _check_params,
)
from .process import _pack_step, _WriterProcess


class RunLogWriter(ClosingContext):
    """The run-log sink (DESIGN.md §6 "Run log"; the format is ``docs/runlog.md``).

    Give it to the pipeline (``run(..., sinks=[RunLogWriter(path)])``): ``on_start`` writes the
    ``bpda.run`` metadata and the ground-truth landmarks, ``on_step`` the frame's input and
    everything the estimator reported for it, ``on_finish`` the converged trajectory and final
    landmarks; the app then calls :meth:`write_metrics` and :meth:`close` (which returns once
    the file is complete). A run that stops early is closed by the pipeline and leaves a
    complete MCAP file without ``bpda.summary``.

    ``background`` (default: whenever this process may start one): encode and write in a
    writer process, so that the estimator pays only for pickling each step (the encoding costs
    a few milliseconds per frame of pure Python, mostly formatting JSON numbers). The writer
    process starts at construction (it needs about a second to import its modules, overlapping
    the data set's and estimator's set-up); ``on_start`` waits for it. If the estimator's
    process is killed, the writer process finishes the file with every step it was handed; if
    both are killed, the file holds every chunk completed before. With ``background=False``
    the same encoder runs in the caller.

    ``snapshot_every``: frames between full trajectory snapshots on ``/bpda/trajectory``.
    ``pose_tolerance``: see the module docstring ("Size"); 0 logs every pose change.
    ``chunk_size``: uncompressed bytes per zstd chunk (the most a kill of the writer loses).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        snapshot_every: int = DEFAULT_SNAPSHOT_EVERY,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        pose_tolerance: float = DEFAULT_POSE_TOLERANCE,
        compression: CompressionType = CompressionType.ZSTD,
        background: bool | None = None,
    ) -> None:
        _check_params(snapshot_every, chunk_size, pose_tolerance)
        self.path = Path(path)
        try:
            with open(self.path, "wb"):
                pass  # fail here, not in the writer process, when it cannot be created
        except OSError as exc:
            raise RunLogError(f"{self.path}: cannot create run log: {exc.strerror}") from exc
        params = {
            "snapshot_every": int(snapshot_every),
            "chunk_size": int(chunk_size),
            "pose_tolerance": float(pose_tolerance),
            "compression": compression,
        }
        if background is None:
            background = _can_start_writer_process()
        self.background = bool(background)
        self._process = _WriterProcess(self.path, params) if self.background else None
        self._encoder = None if self.background else _LogEncoder(self.path, **params)
        self._dataset: Dataset | None = None
        self._positions: dict[int, int] | None = None
        self._frames = 0
        self._finished = False
        self._metrics_written = False
        self._closed = False
        self.step_seconds = 0.0
        """Seconds the pipeline spent in :meth:`on_step` (the logging overhead it pays)."""

    @property
    def frames_written(self) -> int:
        """Steps handed to the log."""
        return self._frames

    @property
    def mean_step_ms(self) -> float:
        """Mean cost of :meth:`on_step` to the pipeline, in milliseconds."""
        return 1e3 * self.step_seconds / max(self._frames, 1)

    @property
    def writer_pid(self) -> int | None:
        """The writer process's id (``None`` when writing in this process)."""
        return None if self._process is None else self._process.pid

    def _check_open(self) -> None:
        if self._closed:
            raise RunLogError(f"{self.path}: the run log is closed")

    def on_start(self, dataset: Dataset, config: dict) -> None:
        """Metadata ``bpda.run``, the scenario header and the ground-truth landmarks."""
        self._check_open()
        if self._dataset is not None:
            raise RunLogError(f"{self.path}: on_start called twice")
        self._dataset = dataset
        info = _DatasetInfo.of(dataset)
        if self._process is not None:
            self._process.wait_ready()
            self._process.send(("start", info, dict(config)))
        else:
            assert self._encoder is not None
            self._encoder.on_start(info, config)

    def _input_frame(self, index: int) -> Frame:
        """The data set's frame ``index`` (frames are positions 0..N-1 for sim and scenario
        data; otherwise found through a lazily built index)."""
        ds = self._dataset
        if ds is None:
            raise RunLogError(f"{self.path}: on_step before on_start")
        if self._positions is None:
            if 0 <= index < len(ds):
                frame = ds[index]
                if frame.index == index:
                    return frame
            self._positions = {f.index: k for k, f in enumerate(ds)}
        if index not in self._positions:
            raise RunLogError(f"{self.path}: frame {index} is not in the data set")
        return ds[self._positions[index]]

    def on_step(self, result: StepResult) -> None:
        """Log one frame: its input (from the data set) and what the estimator reported."""
        t0 = time.perf_counter()
        self._check_open()
        frame = self._input_frame(int(result.frame))
        if self._process is not None:
            self._process.send(("step", _pack_step(result, frame)))
        else:
            assert self._encoder is not None
            self._encoder.on_step(result, frame)
        self._frames += 1
        self.step_seconds += time.perf_counter() - t0

    def on_finish(self, summary: RunSummary) -> None:
        """The last snapshot, then the converged trajectory and final landmarks."""
        self._check_open()
        if self._process is not None:
            self._process.send(("finish", summary))
        else:
            assert self._encoder is not None
            self._encoder.on_finish(summary)
        self._finished = True

    def write_metrics(self, metrics: dict[str, Any]) -> None:
        """Write ``bpda.summary`` with the run's metrics (DESIGN.md §5) and counts; called by
        the app after ``on_finish`` and before :meth:`close`."""
        self._check_open()
        if not self._finished:
            raise RunLogError(f"{self.path}: write_metrics before on_finish")
        if self._metrics_written:
            raise RunLogError(f"{self.path}: bpda.summary was already written")
        self._metrics_written = True
        if self._process is not None:
            self._process.send(("metrics", dict(metrics), self.mean_step_ms))
        else:
            assert self._encoder is not None
            self._encoder.write_metrics(metrics)

    def close(self) -> None:
        """Finish the file (summary section, footer) and return when it is complete;
        idempotent. After ``on_finish`` without :meth:`write_metrics`, ``bpda.summary`` is
        written with ``metrics`` null."""
        if self._closed:
            return
        self._closed = True
        if self._process is not None:
            with contextlib.suppress(RunLogError):  # a failure is reported by close below
                self._process.send(("close", self.mean_step_ms))
            self._process.close()
        else:
            assert self._encoder is not None
            self._encoder.close()


def _can_start_writer_process() -> bool:
    """Whether a writer process can be started: a real interpreter to run (not a frozen
    application) and not inside a daemonic multiprocessing worker."""
    import multiprocessing

    if getattr(sys, "frozen", False) or not sys.executable:
        return False
    return not multiprocessing.current_process().daemon
