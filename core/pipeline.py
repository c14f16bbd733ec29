"""The pipeline: drive an estimator over any frame source and hand every result to sinks
(DESIGN.md §7; STYLE.md "the pipeline reads like a list of steps"). No I/O of its own.

:func:`run_estimator` is the one composition of a run (data set + configuration + sinks ->
summary and DESIGN.md §5 metrics) that the command line (``app.run.run``), the viewer's live
run and re-run workers and the service all call; what they add around it (a run-log writer,
a progress callback, the viewer's model) are sinks.
"""

from __future__ import annotations

import contextlib
import gc
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from .config import CalibrationMode, Config
from .estimator import Estimator
from .types import Dataset, Frame, RunSummary, Sink, StepResult


class PipelineCancelled(RuntimeError):
    """The run was stopped through ``should_stop`` before its last frame."""


def _first_pass(dataset: Dataset, estimator: Estimator, frames: Iterable[Frame] | None) -> None:
    """``calibration.first_pass`` (DESIGN.md §2.9; :meth:`Estimator.calibrate`): a data set
    that can be read twice (it has a length, so it is not a live stream) is calibrated over all
    its frames before the run; otherwise (a live source, explicit ``frames``) the estimator
    calibrates online as usual."""
    cal = estimator.config.calibration
    if not cal.first_pass or cal.mode is not CalibrationMode.AUTO or frames is not None:
        return
    if not hasattr(dataset, "__len__"):
        return
    estimator.calibrate(iter(dataset))


def run_pipeline(
    dataset: Dataset,
    estimator: Estimator,
    sinks: Sequence[Sink] = (),
    *,
    frames: Iterable[Frame] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> RunSummary:
    """Iterate ``dataset`` (or ``frames``), step the estimator, notify every sink.

    Sinks get ``on_start`` once, ``on_step`` per frame, and ``on_finish`` with the converged
    summary. When the loop is interrupted (an exception, ``KeyboardInterrupt`` or
    ``should_stop()``), sinks that have a ``close()`` method are closed so that what they
    wrote stays readable, and the exception propagates.
    """
    config = estimator.config.resolved()
    _first_pass(dataset, estimator, frames)
    for sink in sinks:
        sink.on_start(dataset, config)
    finished = False
    try:
        for frame in frames if frames is not None else dataset:
            if should_stop is not None and should_stop():
                raise PipelineCancelled(f"cancelled before frame {frame.index}")
            result: StepResult = estimator.step(frame)
            for sink in sinks:
                sink.on_step(result)
        summary = estimator.finish()
        for sink in sinks:
            sink.on_finish(summary)
        finished = True
        return summary
    finally:
        if not finished:
            for sink in sinks:
                close = getattr(sink, "close", None)
                if close is not None:
                    close()


@dataclass
class RunOutcome:
    """A finished run: its data set, resolved configuration, converged summary and metrics."""

    dataset: Dataset
    config: Config
    summary: RunSummary
    metrics: dict[str, Any]


RUN_GC_THRESHOLD0 = 5_000
"""The cyclic garbage collector's first-generation threshold while a run is in progress
(Python's default is 700; :func:`long_lived_heap`)."""

_gc_lock = threading.Lock()
_gc_runs = 0  # runs in progress in this process (the service runs several in threads)
_gc_saved: tuple[int, int, int] | None = None


@contextlib.contextmanager
def long_lived_heap() -> Iterator[None]:
    """Collect cyclic garbage less often while a run is in progress.

    An estimator's state is long-lived: per detection a back-end registry entry, its factor
    and its record, kept until the end. With Python's default thresholds (700, 10, 10) the
    collector's full passes rescan all of it every 70,000 allocations (700 x 10 x 10), once
    the heap has grown by a quarter, although a run creates almost no cycles, so those passes
    are nearly all wasted work. A first-generation threshold of :data:`RUN_GC_THRESHOLD0`
    makes every pass rarer by the ratio of the thresholds; cycles are still collected, later.
    The previous thresholds are restored when the last concurrent run ends.
    """
    global _gc_runs, _gc_saved
    with _gc_lock:
        if _gc_runs == 0:
            _gc_saved = gc.get_threshold()
            gc.set_threshold(max(RUN_GC_THRESHOLD0, _gc_saved[0]), *_gc_saved[1:])
        _gc_runs += 1
    try:
        yield
    finally:
        with _gc_lock:
            _gc_runs -= 1
            if _gc_runs == 0 and _gc_saved is not None:
                gc.set_threshold(*_gc_saved)
                _gc_saved = None


def run_metrics(dataset: Dataset, summary: RunSummary, config: Config) -> dict[str, Any]:
    """DESIGN.md §5 metrics of a finished run against the data set's ground truth."""
    from .metrics import evaluate_run  # scipy: imported when a run finishes

    return evaluate_run(dataset, summary, config.metrics.match_radius)


def run_estimator(
    dataset: Dataset,
    config: Config,
    sinks: Sequence[Sink] = (),
    *,
    should_stop: Callable[[], bool] | None = None,
) -> RunOutcome:
    """One run: ``config``'s estimator over ``dataset`` into ``sinks`` (:func:`run_pipeline`,
    with :func:`long_lived_heap`), then its metrics (:func:`run_metrics`). Raises
    :class:`PipelineCancelled` when ``should_stop()`` stops it."""
    estimator = Estimator(config, dataset.class_names, dataset.sensor)
    with long_lived_heap():
        summary = run_pipeline(dataset, estimator, sinks, should_stop=should_stop)
    return RunOutcome(dataset, config, summary, run_metrics(dataset, summary, config))
