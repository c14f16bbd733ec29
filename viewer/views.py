"""What the viewer draws and the interface every run model offers (docs/viewer.md).

The viewer never talks to a run log or an estimator directly. It asks a :class:`RunModel` for

- the frame count (``total_frames`` expected, ``num_frames()`` computed so far),
- :meth:`RunModel.frame_view` — the state *as estimated at* frame ``t``
  (:class:`FrameView`): the trajectory up to ``t``, the current pose, every landmark held then
  (tentative ones included) and that frame's association records (DESIGN.md §2.8),
- the run-wide indexes of :class:`~bpda_slam.viewer.run_index.RunIndex`,
- the per-frame aggregates of the plots (:class:`FrameSeries`),
- the run's inputs (:class:`RunInputs`: detections and ground truth when the data set has it).

Frames are numbered ``0..N-1`` (as in scenario files and run logs). The implementations are
:class:`~bpda_slam.viewer.live_model.LiveRun` (a run held in memory) and
:class:`~bpda_slam.viewer.log_model.LogRun` (a run log).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from bpda_slam.core.types import (
    AssociationRecord,
    Dataset,
    Detection,
    GroundTruthLandmark,
    LandmarkState,
    SensorModel,
)

from .closures import ClosureIndex

if TYPE_CHECKING:
    from .run_index import RunIndex

VIEW_CACHE = 64
"""Frame views kept per model (scrubbing back and forth redraws recent frames)."""


class ViewerError(ValueError):
    """The viewer cannot show a run (frames not numbered 0..N-1, a frame out of range, ...)."""


@dataclass(frozen=True)
class FrameView:
    """What the estimator held at frame ``shown`` (== ``frame`` once that frame is computed).

    ``trajectory_frames`` (M,) and ``trajectory_positions`` (M, 3) are the world positions of
    frames ``0..shown`` as estimated at ``shown``; ``T_world_body`` (4, 4) is the pose of
    ``shown``. ``landmarks`` maps id to state (tentative ones included). ``associations`` are
    the frame's records (DESIGN.md §2.8) in detection order.
    """

    frame: int
    shown: int
    stamp: float
    trajectory_frames: np.ndarray
    trajectory_positions: np.ndarray
    T_world_body: np.ndarray
    landmarks: Mapping[int, LandmarkState]
    associations: tuple[AssociationRecord, ...]
    T_world_body_gt: np.ndarray | None

    @property
    def computed(self) -> bool:
        """False while the requested frame has not been estimated yet (a streaming run)."""
        return self.frame == self.shown


@dataclass(frozen=True)
class FrameSeries:
    """Per-frame aggregates for the plots.

    ``frames`` (N,) with ``position_error`` (N,) metres of the online pose against ground
    truth (``None`` without it), ``entropy_max``/``entropy_mean`` (N,) of that frame's
    decisions (NaN when it had none). Landmark counts are given at ``count_frames`` (a subset
    of frames for long logs): ``confirmed``, ``tentative`` and ``gt_seen`` (distinct
    ground-truth landmarks detected so far, ``None`` without ground-truth ids).
    """

    frames: np.ndarray
    position_error: np.ndarray | None
    entropy_max: np.ndarray
    entropy_mean: np.ndarray
    count_frames: np.ndarray
    confirmed: np.ndarray
    tentative: np.ndarray
    gt_seen: np.ndarray | None
    gt_total: int | None


# ----------------------------------------------------------------------------- inputs


class RunInputs(Protocol):
    """The inputs of a run the viewer needs besides the estimator's output."""

    class_names: tuple[str, ...]
    sensor: SensorModel | None
    ground_truth_landmarks: tuple[GroundTruthLandmark, ...] | None

    def __len__(self) -> int: ...

    def detections(self, frame: int) -> tuple[Detection, ...]: ...

    def ground_truth_positions(self) -> np.ndarray | None: ...

    def ground_truth_pose(self, frame: int) -> np.ndarray | None: ...


class DatasetInputs:
    """:class:`RunInputs` over an in-memory data set (``sim:*`` or a scenario read whole)."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset
        self.class_names = tuple(dataset.class_names)
        self.sensor = dataset.sensor
        self.ground_truth_landmarks = dataset.ground_truth_landmarks
        n = len(dataset)
        gt = [dataset[i].T_world_body_gt for i in range(n)]
        self._gt_T: np.ndarray | None = None
        if n and all(g is not None for g in gt):
            self._gt_T = np.stack(gt)  # type: ignore[arg-type]

    def __len__(self) -> int:
        return len(self.dataset)

    def detections(self, frame: int) -> tuple[Detection, ...]:
        return tuple(self.dataset[frame].detections)

    def ground_truth_positions(self) -> np.ndarray | None:
        return None if self._gt_T is None else self._gt_T[:, :3, 3]

    def ground_truth_pose(self, frame: int) -> np.ndarray | None:
        return None if self._gt_T is None else self._gt_T[frame]


# ----------------------------------------------------------------------------- protocol


@runtime_checkable
class RunModel(Protocol):
    """The viewer's view of one run (see the module docstring)."""

    label: str
    class_names: tuple[str, ...]
    config: dict[str, Any]
    strategy: str
    index: RunIndex
    closures: ClosureIndex
    inputs: RunInputs

    @property
    def total_frames(self) -> int: ...

    @property
    def finished(self) -> bool: ...

    @property
    def version(self) -> int: ...

    @property
    def metrics(self) -> dict[str, Any] | None: ...

    def num_frames(self) -> int: ...

    def frame_view(self, frame: int) -> FrameView: ...

    def ambiguous_frames(self) -> list[int]: ...

    def tempered_frames(self) -> list[int]: ...

    def series(self) -> FrameSeries: ...


def clamp_frame(model: RunModel, frame: int) -> tuple[int, int]:
    """``(frame, shown)``: the requested frame checked against the run's length, and the
    newest computed frame not after it (what a streaming run can show)."""
    n = model.num_frames()
    if n == 0:
        raise ViewerError(f"{model.label}: no frame has been computed yet")
    t = int(frame)
    if not 0 <= t < max(model.total_frames, n):
        raise ViewerError(f"{model.label}: frame {t} is outside 0..{model.total_frames - 1}")
    return t, min(t, n - 1)


def frame_series(
    inputs: RunInputs | None,
    frames: np.ndarray,
    online: np.ndarray,
    ent_max: np.ndarray,
    ent_mean: np.ndarray,
    count_frames: np.ndarray,
    confirmed: np.ndarray,
    tentative: np.ndarray,
    gt_seen: np.ndarray | None,
) -> FrameSeries:
    """The plots' :class:`FrameSeries`, the position error taken against the inputs'
    ground truth when they have it."""
    err = None
    gt_pos = None if inputs is None else inputs.ground_truth_positions()
    if gt_pos is not None and len(frames):
        m = min(len(gt_pos), len(online))
        err = np.full(len(frames), np.nan)
        err[:m] = np.linalg.norm(online[:m] - gt_pos[:m], axis=1)
    gt_lm = None if inputs is None else inputs.ground_truth_landmarks
    return FrameSeries(
        frames=frames.astype(float),
        position_error=err,
        entropy_max=ent_max,
        entropy_mean=ent_mean,
        count_frames=count_frames.astype(float),
        confirmed=confirmed,
        tentative=tentative,
        gt_seen=gt_seen,
        gt_total=None if gt_lm is None else len(gt_lm),
    )
