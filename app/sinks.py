"""Sinks composed into runs by the app: a terminal progress bar (the run log lives in
``bpda_slam.datasets.runlog``)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

from bpda_slam.core.types import Dataset, RunSummary, StepResult


class ProgressSink:
    """A rich progress bar on a terminal; silent when stderr is not a TTY."""

    def __init__(self, label: str, enabled: bool | None = None) -> None:
        self.label = label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self._progress: Any = None
        self._task: Any = None

    def on_start(self, dataset: Dataset, config: dict) -> None:
        if not self.enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        self._progress = Progress(
            "[progress.description]{task.description}",
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
            transient=True,
        )
        self._progress.start()
        self._task = self._progress.add_task(self.label, total=len(dataset))

    def on_step(self, result: StepResult) -> None:
        if self._progress is not None:
            self._progress.advance(self._task)

    def on_finish(self, summary: RunSummary) -> None:
        self.close()

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None


class CallbackSink:
    """Calls ``fn(done, total)`` after every step (the service and viewer report progress)."""

    def __init__(self, fn: Callable[[int, int], None]) -> None:
        self.fn = fn
        self.total = 0
        self.done = 0

    def on_start(self, dataset: Dataset, config: dict) -> None:
        self.total = len(dataset)

    def on_step(self, result: StepResult) -> None:
        self.done += 1
        self.fn(self.done, self.total)

    def on_finish(self, summary: RunSummary) -> None:
        pass
