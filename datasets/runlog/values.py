"""What a run log gives back: :class:`FrameState` (the estimator's belief at one frame), its
:class:`LandmarkSet`, :class:`ExistenceLog` and :class:`ConvergedResult` (DESIGN.md §6)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from bpda_slam.core.types import (
    AssociationRecord,
    Detection,
    ExistenceStatistics,
    ExistenceUpdate,
    LandmarkState,
    LandmarkStatus,
)

from .format import _STATUS_BY_CODE, _STATUS_CODES


class LandmarkSet(Mapping[int, LandmarkState]):
    """The landmarks held at one frame: a read-only mapping ``id -> LandmarkState`` (each
    state built on first access) whose data are also arrays, for drawing many at once:
    ``ids`` (n,), ``means`` (n, 3) world, ``covariances`` (n, 3, 3), ``class_counts`` (n, K),
    ``counts`` (n,), ``status_codes`` (n,) (0 tentative, 1 confirmed, 2 discarded),
    ``created_frames`` and ``last_seen_frames`` (n,). Ids iterate in increasing order."""

    def __init__(
        self,
        *,
        ids: np.ndarray,
        means: np.ndarray,
        covariances: np.ndarray,
        class_counts: np.ndarray,
        counts: np.ndarray,
        status_codes: np.ndarray,
        created_frames: np.ndarray,
        last_seen_frames: np.ndarray,
    ) -> None:
        self.ids = ids
        self.means = means
        self.covariances = covariances
        self.class_counts = class_counts
        self.counts = counts
        self.status_codes = status_codes
        self.created_frames = created_frames
        self.last_seen_frames = last_seen_frames
        self._pos = dict(zip(ids.tolist(), range(len(ids)), strict=True))
        self._states: dict[int, LandmarkState] = {}

    @property
    def confirmed(self) -> np.ndarray:
        """Boolean mask ``(n,)`` of the confirmed landmarks."""
        return self.status_codes == _STATUS_CODES[LandmarkStatus.CONFIRMED.value]

    def __getitem__(self, landmark: int) -> LandmarkState:
        state = self._states.get(landmark)
        if state is None:
            k = self._pos[landmark]
            state = self._states[landmark] = LandmarkState(
                id=int(landmark),
                mean=self.means[k],
                covariance=self.covariances[k],
                class_counts=self.class_counts[k],
                count=float(self.counts[k]),
                status=_STATUS_BY_CODE[int(self.status_codes[k])],
                created_frame=int(self.created_frames[k]),
                last_seen_frame=int(self.last_seen_frames[k]),
            )
        return state

    def __iter__(self) -> Iterator[int]:
        return iter(self._pos)

    def __len__(self) -> int:
        return len(self._pos)

    def __contains__(self, landmark: object) -> bool:
        return landmark in self._pos

    def __repr__(self) -> str:
        return f"LandmarkSet({len(self)} landmarks, {int(self.confirmed.sum())} confirmed)"


@dataclass(frozen=True)
class ExistenceLog:
    """One frame of ``/bpda/existence`` (docs/design-existence.md): the existence changes of
    tentative landmarks in that frame and the sensor statistics learned after it."""

    updates: tuple[ExistenceUpdate, ...]
    statistics: ExistenceStatistics


@dataclass(frozen=True)
class FrameState:
    """What the estimator believed at ``frame`` (DESIGN.md §6 "A reader gives random access by
    frame"), reconstructed from a run log by :meth:`RunLog.state_at`.

    ``trajectory_frames`` (M,) and ``trajectory_poses`` (M, 4, 4) are ``T_world_body`` of every
    frame up to ``frame`` as estimated online at that time (within the log's
    ``pose_tolerance``); ``T_world_body`` (4, 4) is the current pose. ``landmarks`` maps id
    to state (tentative ones included, with their status; a :class:`LandmarkSet`, which also
    holds them as arrays); ``detections`` are the frame's input and ``associations`` its
    records (DESIGN.md §2.8), in the same order.
    """

    frame: int
    stamp: float
    trajectory_frames: np.ndarray
    trajectory_poses: np.ndarray
    T_world_body: np.ndarray
    landmarks: LandmarkSet
    detections: tuple[Detection, ...]
    associations: tuple[AssociationRecord, ...]
    T_world_body_gt: np.ndarray | None
    landmarks_removed: tuple[int, ...] = ()
    frontend_ms: float = float("nan")
    backend_ms: float = float("nan")


@dataclass(frozen=True)
class ConvergedResult:
    """The converged result written at the end of a run (DESIGN.md §3, §6)."""

    frames: np.ndarray  # (N,)
    trajectory: np.ndarray  # (N, 4, 4) T_world_body
    landmarks: dict[int, LandmarkState]
    # (frame, detection index) -> final landmark (after merges) or None; None: not logged
    associations: dict[tuple[int, int], int | None] | None = None
