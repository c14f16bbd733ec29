"""Indexes over every association record of a run, filled frame by frame (docs/viewer.md).

Which detections built a landmark, the ground-truth object a landmark stands for, the
ambiguous decisions, per-frame entropy, each tentative landmark's existence changes and the
learned sensor statistics per frame (docs/design-existence.md). Both run models fill one
:class:`RunIndex` as their frames come in.
"""

from __future__ import annotations

import bisect
import threading
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bpda_slam.core.types import (
    AssociationRecord,
    Decision,
    ExistenceStatistics,
    ExistenceUpdate,
)

from .views import ViewerError

MIN_COMPONENT_WEIGHT = 0.05
"""A candidate with at least this final weight counts as having updated its landmark
(DESIGN.md §2.6 ``min_component_weight`` default; the run's own value is used when known)."""


@dataclass(frozen=True)
class Contribution:
    """One detection that updated (or created) a landmark: its ``frame``, detection
    ``index``, final association ``weight``, whether the landmark was its ``dominant``
    hypothesis, its ground-truth landmark id when known, and its world position (3,)."""

    frame: int
    index: int
    weight: float
    dominant: bool
    gt_landmark: int | None
    has_gt: bool
    position_world: np.ndarray


class RunIndex:
    """Indexes over every association record of a run, filled frame by frame.

    - ``contributions[j]``: the detections that updated landmark ``j`` (its dominant
      hypothesis or, when the strategy updates softly (``soft``: bpda-gmm, pda-fixed), a
      candidate that kept at least ``min_weight`` of the final posterior);
    - :meth:`identity`: the ground-truth object a landmark stands for (the majority over the
      ground-truth ids of the detections whose dominant hypothesis it was);
    - ``ambiguous``: every ambiguous record (DESIGN.md §2.5), in frame order;
    - per-frame entropy (max and mean) and the number of distinct ground-truth landmarks
      detected so far;
    - ``existence[j]``: the existence changes of landmark ``j`` while it was tentative, and
      ``statistics``: the learned ``P_D``, clutter and birth rates after each frame (frames in
      ``statistics_frames``), both from ``landmarks.rule = existence`` runs
      (docs/design-existence.md; :meth:`add_existence`).
    """

    def __init__(self, min_weight: float = MIN_COMPONENT_WEIGHT, soft: bool = True) -> None:
        self.min_weight = float(min_weight)
        self.soft = bool(soft)
        self.contributions: dict[int, list[Contribution]] = {}
        self._votes: dict[int, Counter[int | None]] = {}
        self.ambiguous: list[AssociationRecord] = []
        self.entropy_max: list[float] = []
        self.entropy_mean: list[float] = []
        self.gt_seen: list[int] = []
        self.has_detection_gt = False
        self._seen: set[int] = set()
        self.frames_indexed = 0
        self.existence: dict[int, list[ExistenceUpdate]] = {}
        self.statistics_frames: list[int] = []
        self.statistics: list[ExistenceStatistics] = []
        self.lock = threading.RLock()

    def add_existence(
        self,
        frame: int,
        updates: Sequence[ExistenceUpdate],
        statistics: ExistenceStatistics | None,
    ) -> None:
        """Index frame ``frame``'s existence changes and learned statistics (in frame order)."""
        with self.lock:
            for u in updates:
                self.existence.setdefault(u.landmark, []).append(u)
            if statistics is not None:
                self.statistics_frames.append(int(frame))
                self.statistics.append(statistics)

    def existence_of(self, landmark: int, frame: int) -> list[ExistenceUpdate]:
        """Landmark ``landmark``'s existence changes up to ``frame``."""
        with self.lock:
            return [u for u in self.existence.get(landmark, ()) if u.frame <= frame]

    def statistics_at(self, frame: int) -> ExistenceStatistics | None:
        """The sensor statistics learned up to ``frame`` (``None`` before any, or under the
        count rule)."""
        with self.lock:
            k = bisect.bisect_right(self.statistics_frames, frame) - 1
            return self.statistics[k] if k >= 0 else None

    def add_frame(self, frame: int, records: Sequence[AssociationRecord]) -> None:
        """Index frame ``frame`` (frames must come in order 0, 1, 2, ...)."""
        with self.lock:
            if frame != self.frames_indexed:
                raise ViewerError(f"run index: frame {frame} after {self.frames_indexed - 1}")
            ent = [r.entropy for r in records if len(r.candidates) > 1]
            self.entropy_max.append(max(ent) if ent else float("nan"))
            self.entropy_mean.append(float(np.mean(ent)) if ent else float("nan"))
            for r in records:
                if r.has_gt:
                    self.has_detection_gt = True
                    if r.gt_landmark is not None:
                        self._seen.add(int(r.gt_landmark))
                if r.ambiguous:
                    self.ambiguous.append(r)
                if r.landmark is None or r.decision not in (Decision.EXISTING, Decision.NEW):
                    continue
                if r.decision is Decision.NEW:
                    self._contribute(r.landmark, r, 1.0, True)
                else:
                    for c in r.candidates:
                        if c.landmark is None:
                            continue
                        dom = c.landmark == r.landmark
                        if dom or (self.soft and c.tempered_posterior >= self.min_weight):
                            self._contribute(c.landmark, r, c.tempered_posterior, dom)
                if r.has_gt:
                    self._votes.setdefault(r.landmark, Counter())[r.gt_landmark] += 1
            self.gt_seen.append(len(self._seen))
            self.frames_indexed += 1

    def identity(self, landmark: int) -> tuple[int | None, float] | None:
        """``(ground-truth id or None for false positives, share of the votes)`` of the
        object ``landmark`` stands for, or ``None`` when no detection of it has ground truth."""
        with self.lock:
            votes = self._votes.get(landmark)
            if not votes:
                return None
            gt, n = votes.most_common(1)[0]
            return gt, n / sum(votes.values())

    def _contribute(self, j: int, r: AssociationRecord, weight: float, dominant: bool) -> None:
        self.contributions.setdefault(j, []).append(
            Contribution(
                r.frame,
                r.index,
                float(weight),
                dominant,
                r.gt_landmark,
                r.has_gt,
                r.position_world,
            )
        )

    def ambiguous_sorted(self, by: str = "entropy") -> list[AssociationRecord]:
        """Ambiguous records sorted by entropy (highest first) or by frame."""
        with self.lock:
            recs = list(self.ambiguous)
        if by == "entropy":
            recs.sort(key=lambda r: (-r.entropy, r.frame, r.index))
        return recs


SOFT_STRATEGIES = frozenset({"bpda-gmm", "pda-fixed"})
"""Strategies whose every kept candidate updates its landmark (DESIGN.md §2.6)."""


def new_index(config: Mapping[str, Any]) -> RunIndex:
    """An empty :class:`RunIndex` with the run's ``min_component_weight`` and strategy."""
    return RunIndex(_min_weight(config), str(config.get("strategy", "bpda-gmm")) in SOFT_STRATEGIES)


def _min_weight(config: Mapping[str, Any]) -> float:
    fe = config.get("frontend") if isinstance(config, Mapping) else None
    if isinstance(fe, Mapping) and isinstance(fe.get("min_component_weight"), int | float):
        return float(fe["min_component_weight"])
    return MIN_COMPONENT_WEIGHT
