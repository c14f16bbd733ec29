"""The pipeline: drive an estimator over any frame source and hand every result to sinks
(DESIGN.md §7; STYLE.md "the pipeline reads like a list of steps"). No I/O of its own.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence

from .config import CalibrationMode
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
