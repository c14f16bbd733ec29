"""Run models: what the viewer draws, behind one small interface (docs/viewer.md).

The names of the viewer's run models, importable from here. Each lives in its own module:

- :mod:`.views`: what a model offers (:class:`RunModel`) and what it returns — the state
  *as estimated at* a frame (:class:`FrameView`), the plots' :class:`FrameSeries`, the run's
  inputs (:class:`RunInputs`, :class:`DatasetInputs`);
- :mod:`.run_index`: the run-wide indexes of :class:`RunIndex` (ambiguous decisions, which
  detections built a landmark, the ground-truth object a landmark stands for, per-frame
  entropy, existence changes and learned sensor statistics: docs/design-existence.md);
- :mod:`.live_model`: :class:`LiveRun`, a run held in memory, fed as a pipeline sink
  (``bpda-slam demo``) or by the step deltas of a re-run worker;
- :mod:`.deltas`: :class:`StepDelta`, a step reduced to what the viewer keeps, and its
  packing into flat arrays (:func:`pack_deltas`, :func:`unpack_deltas`);
- :mod:`.log_model`: :class:`LogRun`, a run log opened with
  :func:`bpda_slam.datasets.runlog.open_log`.

Frames are numbered ``0..N-1`` (as in scenario files and run logs). A module's tunables
(``PREFIX_FRAMES``, ``CHECKPOINT_EVERY``, ...) are not repeated here: they are read, and can
be changed, only in the module that uses them.
"""

from __future__ import annotations

from .deltas import DEFAULT_POSITION_TOLERANCE, DeltaEncoder, StepDelta, pack_deltas, unpack_deltas
from .live_model import LiveRun
from .log_model import LogInputs, LogRun
from .run_index import MIN_COMPONENT_WEIGHT, SOFT_STRATEGIES, Contribution, RunIndex
from .views import (
    DatasetInputs,
    FrameSeries,
    FrameView,
    RunInputs,
    RunModel,
    ViewerError,
)

__all__ = [
    "DEFAULT_POSITION_TOLERANCE",
    "MIN_COMPONENT_WEIGHT",
    "SOFT_STRATEGIES",
    "Contribution",
    "DatasetInputs",
    "DeltaEncoder",
    "FrameSeries",
    "FrameView",
    "LiveRun",
    "LogInputs",
    "LogRun",
    "RunIndex",
    "RunInputs",
    "RunModel",
    "StepDelta",
    "ViewerError",
    "pack_deltas",
    "unpack_deltas",
]
