"""Run models: what the viewer draws, behind one small interface (docs/viewer.md).

The viewer never talks to a run log or an estimator directly. It asks a :class:`RunModel` for

- the frame count (``total_frames`` expected, ``num_frames()`` computed so far),
- :meth:`RunModel.frame_view` — the state *as estimated at* frame ``t``: the trajectory up to
  ``t``, the current pose, every landmark held then (tentative ones included) and that frame's
  association records (DESIGN.md §2.8),
- the run-wide indexes of :class:`RunIndex` (ambiguous decisions, which detections built a
  landmark, the ground-truth object a landmark stands for, per-frame entropy, each tentative
  landmark's existence changes and the learned sensor statistics per frame:
  docs/design-existence.md),
- ground truth (trajectory positions and landmarks) when the data set has it.

Two implementations:

- :class:`LiveRun` is a pipeline sink (``on_start``/``on_step``/``on_finish``) held in memory.
  ``bpda-slam demo`` streams the estimator's steps into it as they happen, and re-runs started
  from the viewer stream into one from a worker process (as compact :class:`StepDelta`).
- :class:`LogRun` adapts a run log opened with :func:`bpda_slam.datasets.runlog.open_log`.

Frames are numbered ``0..N-1`` (as in scenario files and run logs).

**Trajectory history.** The estimator reports every pose iSAM2 moved, and iSAM2 moves most
past poses by micrometres each step. Like the run log, the live model keeps a past position
only when it moved more than ``position_tolerance`` metres since it was last kept, plus a full
copy every :data:`CHECKPOINT_EVERY` frames; the current pose is always exact.
"""

from __future__ import annotations

import bisect
import json
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from bpda_slam.core.types import (
    AssociationRecord,
    Candidate,
    Dataset,
    Decision,
    Detection,
    ExistenceEvent,
    ExistenceStatistics,
    ExistenceUpdate,
    GroundTruthLandmark,
    LandmarkState,
    LandmarkStatus,
    RunSummary,
    SensorModel,
    StepResult,
)
from bpda_slam.datasets.status import FileStatus

from .closures import ClosureIndex

CHECKPOINT_EVERY = 32
"""Frames between full copies of the trajectory and landmark set in :class:`LiveRun`."""
DEFAULT_POSITION_TOLERANCE = 1e-4
"""Metres: past positions that moved less than this since last kept are not kept again."""
MIN_COMPONENT_WEIGHT = 0.05
"""A candidate with at least this final weight counts as having updated its landmark
(DESIGN.md §2.6 ``min_component_weight`` default; the run's own value is used when known)."""
VIEW_CACHE = 64
"""Frame views kept per model (scrubbing back and forth redraws recent frames)."""


class ViewerError(ValueError):
    """The viewer cannot show a run (frames not numbered 0..N-1, a frame out of range, ...)."""


# ----------------------------------------------------------------------------- value types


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


@dataclass(frozen=True)
class StepDelta:
    """A :class:`~bpda_slam.core.types.StepResult` reduced to what the viewer keeps: the exact
    current pose, the past positions that moved beyond the tolerance, the landmark changes and
    the association records. This is what a re-run worker sends over its pipe."""

    frame: int
    stamp: float
    T_world_body: np.ndarray
    moved_frames: np.ndarray
    moved_positions: np.ndarray
    landmarks_changed: tuple[LandmarkState, ...]
    landmarks_removed: tuple[int, ...]
    associations: tuple[AssociationRecord, ...]
    frontend_ms: float
    backend_ms: float
    existence: tuple[ExistenceUpdate, ...] = ()
    sensor_statistics: ExistenceStatistics | None = None
    loop_closures: tuple[Mapping[str, Any], ...] = ()  # docs/loop-closure.md "Records"


class DeltaEncoder:
    """Turns consecutive :class:`StepResult` into :class:`StepDelta` (see the module
    docstring, "Trajectory history")."""

    def __init__(self, position_tolerance: float = DEFAULT_POSITION_TOLERANCE) -> None:
        self.tolerance = float(position_tolerance)
        self._kept = np.zeros((0, 3))

    def encode(self, result: StepResult) -> StepDelta:
        frames = np.asarray(result.changed_frames, dtype=np.int64).reshape(-1)
        pos = np.asarray(result.changed_poses, dtype=float).reshape(-1, 4, 4)[:, :3, 3]
        need = max(int(frames.max()) + 1 if len(frames) else 0, result.frame + 1)
        if need > len(self._kept):
            grown = np.full((need, 3), np.nan)
            grown[: len(self._kept)] = self._kept
            self._kept = grown
        old = self._kept[frames]
        moved = ~np.isfinite(old).all(axis=1) | (np.abs(pos - old).max(axis=1) > self.tolerance)
        moved |= frames == result.frame
        fr, p = frames[moved], pos[moved]
        if result.frame not in set(fr.tolist()):
            fr = np.append(fr, result.frame)
            p = np.vstack([p, result.T_world_body[:3, 3]])
        self._kept[fr] = p
        return StepDelta(
            frame=int(result.frame),
            stamp=float(result.stamp),
            T_world_body=np.asarray(result.T_world_body, dtype=float),
            moved_frames=fr,
            moved_positions=p,
            landmarks_changed=tuple(result.landmarks_changed),
            landmarks_removed=tuple(int(j) for j in result.landmarks_removed),
            associations=tuple(result.associations),
            frontend_ms=float(result.timings.frontend_ms),
            backend_ms=float(result.timings.backend_ms),
            existence=tuple(result.existence),
            sensor_statistics=result.sensor_statistics,
            loop_closures=tuple(result.loop_closures),
        )


_DECISIONS = tuple(Decision)
_STATUSES = tuple(LandmarkStatus)
_EVENTS = tuple(ExistenceEvent)


def _ids(values: Sequence[int | None]) -> tuple[np.ndarray, np.ndarray]:
    """Optional ids as ``(int64 array with 0 for None, bool array: is None)``."""
    none = np.fromiter((v is None for v in values), dtype=bool, count=len(values))
    ids = np.fromiter((0 if v is None else v for v in values), dtype=np.int64, count=len(values))
    return ids, none


def _optional_ids(packed: Mapping[str, np.ndarray], name: str) -> list[int | None]:
    """The ids that :func:`_ids` packed as ``packed[name]`` and ``packed[name + "_none"]``."""
    return [
        None if none else j
        for j, none in zip(packed[name].tolist(), packed[name + "_none"].tolist(), strict=True)
    ]


def _json_scalar(value: Any) -> Any:
    """numpy scalars in a loop-closure record as their Python value."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"loop-closure record: {type(value).__name__} is not JSON-serialisable")


def pack_deltas(deltas: Sequence[StepDelta]) -> dict[str, np.ndarray]:
    """A batch of :class:`StepDelta` as a few flat arrays (what a re-run worker sends).

    Pickling the per-step objects (a record, candidates and landmark states with small
    arrays each) cost the worker ~0.6 s of a 1,200-frame re-run, taken from the estimator by
    the queue's feeder thread; a dict of flat arrays pickles at memory speed. Per step the
    counts of moved positions, landmark changes, removals and records; per record its
    number of candidates. :func:`unpack_deltas` inverts it exactly."""
    recs = [r for d in deltas for r in d.associations]
    cands = [c for r in recs for c in r.candidates]
    states = [st for d in deltas for st in d.landmarks_changed]
    K = len(states[0].class_counts) if states else 0
    rec_lm, rec_lm_none = _ids([r.landmark for r in recs])
    rec_gt, rec_gt_none = _ids([r.gt_landmark for r in recs])
    cand_lm, cand_lm_none = _ids([c.landmark for c in cands])
    cand_values = np.array([c[1:] for c in cands], dtype=float).reshape(-1, 6)
    decision_code = {d: i for i, d in enumerate(_DECISIONS)}
    status_code = {s: i for i, s in enumerate(_STATUSES)}
    event_code = {e: i for i, e in enumerate(_EVENTS)}
    ups = [u for d in deltas for u in d.existence]
    stats = [d.sensor_statistics for d in deltas]
    have = [s is not None for s in stats]
    K_stats = next((len(s.p_detect_by_class) for s in stats if s is not None), 0)
    return {
        "n_existence": np.array([len(d.existence) for d in deltas], dtype=np.int64),
        "ex_int": np.array(
            [
                (
                    u.landmark,
                    event_code[u.event],
                    status_code[u.status],
                    -1 if u.merged_from is None else u.merged_from,
                )
                for u in ups
            ],
            dtype=np.int64,
        ).reshape(-1, 4),
        "ex_float": np.array([(u.delta, u.log_odds, u.weight) for u in ups], dtype=float).reshape(
            -1, 3
        ),
        "has_stats": np.array(have, dtype=bool),
        "stats": np.array(
            [
                (s.p_detect, s.clutter_per_frame, s.births_per_frame, s.birth_log_odds)
                for s in stats
                if s is not None
            ],
            dtype=float,
        ).reshape(-1, 4),
        "stats_pd": np.array(
            [s.p_detect_by_class for s in stats if s is not None], dtype=float
        ).reshape(sum(have), K_stats),
        "frame": np.array([d.frame for d in deltas], dtype=np.int64),
        "stamp": np.array([d.stamp for d in deltas], dtype=float),
        "T": np.array([d.T_world_body for d in deltas], dtype=float).reshape(-1, 4, 4),
        "ms": np.array([(d.frontend_ms, d.backend_ms) for d in deltas], dtype=float),
        "n_moved": np.array([len(d.moved_frames) for d in deltas], dtype=np.int64),
        "moved_frames": np.concatenate(
            [np.asarray(d.moved_frames, dtype=np.int64) for d in deltas] or [np.zeros(0)]
        ).astype(np.int64),
        "moved_positions": np.concatenate(
            [np.asarray(d.moved_positions, dtype=float).reshape(-1, 3) for d in deltas]
            or [np.zeros((0, 3))]
        ),
        "n_removed": np.array([len(d.landmarks_removed) for d in deltas], dtype=np.int64),
        "removed": np.array([j for d in deltas for j in d.landmarks_removed], dtype=np.int64),
        "n_states": np.array([len(d.landmarks_changed) for d in deltas], dtype=np.int64),
        "state_int": np.array(
            [
                (st.id, status_code[st.status], st.created_frame, st.last_seen_frame)
                for st in states
            ],
            dtype=np.int64,
        ).reshape(-1, 4),
        "state_mean": np.array([st.mean for st in states], dtype=float).reshape(-1, 3),
        "state_cov": np.array([st.covariance for st in states], dtype=float).reshape(-1, 3, 3),
        "state_counts": np.array([st.class_counts for st in states], dtype=float).reshape(
            len(states), K
        ),
        "state_n": np.array([st.count for st in states], dtype=float),
        "n_records": np.array([len(d.associations) for d in deltas], dtype=np.int64),
        "rec_int": np.array(
            [(r.frame, r.index, decision_code[r.decision], len(r.candidates)) for r in recs],
            dtype=np.int64,
        ).reshape(-1, 4),
        "rec_landmark": rec_lm,
        "rec_landmark_none": rec_lm_none,
        "rec_gt": rec_gt,
        "rec_gt_none": rec_gt_none,
        "rec_flags": np.array(
            [(r.ambiguous, r.tempered, r.has_gt) for r in recs], dtype=bool
        ).reshape(-1, 3),
        "rec_float": np.array([(r.entropy, r.alpha_t) for r in recs], dtype=float).reshape(-1, 2),
        "rec_position": np.array([r.position_world for r in recs], dtype=float).reshape(-1, 3),
        "cand_landmark": cand_lm,
        "cand_landmark_none": cand_lm_none,
        "cand_values": cand_values,
        # the few loop-closure records as one JSON text (numbers round-trip exactly)
        "loop_closures": np.frombuffer(
            json.dumps([list(d.loop_closures) for d in deltas], default=_json_scalar).encode(),
            dtype=np.uint8,
        ),
    }


def unpack_deltas(packed: Mapping[str, np.ndarray]) -> list[StepDelta]:
    """The :class:`StepDelta` batch of :func:`pack_deltas`."""
    states = [
        LandmarkState(
            id=int(i),
            mean=mean,
            covariance=cov,
            class_counts=counts,
            count=float(n),
            status=_STATUSES[int(code)],
            created_frame=int(created),
            last_seen_frame=int(seen),
        )
        for (i, code, created, seen), mean, cov, counts, n in zip(
            packed["state_int"].tolist(),
            packed["state_mean"],
            packed["state_cov"],
            packed["state_counts"],
            packed["state_n"].tolist(),
            strict=True,
        )
    ]
    cands = [
        Candidate(lm, *vals)
        for lm, vals in zip(
            _optional_ids(packed, "cand_landmark"), packed["cand_values"].tolist(), strict=True
        )
    ]
    recs = []
    c0 = 0
    for (frame, index, code, n_cand), lm, gt, flags, fl, pos in zip(
        packed["rec_int"].tolist(),
        _optional_ids(packed, "rec_landmark"),
        _optional_ids(packed, "rec_gt"),
        packed["rec_flags"].tolist(),
        packed["rec_float"].tolist(),
        packed["rec_position"],
        strict=True,
    ):
        recs.append(
            AssociationRecord(
                frame=frame,
                index=index,
                decision=_DECISIONS[code],
                landmark=lm,
                candidates=tuple(cands[c0 : c0 + n_cand]),
                entropy=fl[0],
                ambiguous=flags[0],
                tempered=flags[1],
                alpha_t=fl[1],
                position_world=pos,
                gt_landmark=gt,
                has_gt=flags[2],
            )
        )
        c0 += n_cand
    n_ex = packed["n_existence"].tolist() if "n_existence" in packed else [0] * len(packed["frame"])
    has_stats = packed["has_stats"].tolist() if "has_stats" in packed else [False] * len(n_ex)
    ex_int = packed["ex_int"].tolist() if n_ex and sum(n_ex) else []
    ex_float = packed["ex_float"].tolist() if ex_int else []
    raw = packed.get("loop_closures")
    closures = json.loads(bytes(raw)) if raw is not None and len(raw) else None
    out = []
    m0 = s0 = r0 = a0 = e0 = k0 = 0
    for i, (frame, stamp, n_m, n_s, n_r, n_a) in enumerate(
        zip(
            packed["frame"].tolist(),
            packed["stamp"].tolist(),
            packed["n_moved"].tolist(),
            packed["n_states"].tolist(),
            packed["n_removed"].tolist(),
            packed["n_records"].tolist(),
            strict=True,
        )
    ):
        fe_ms, be_ms = packed["ms"][i].tolist()
        existence = tuple(
            ExistenceUpdate(
                frame,
                lm,
                _EVENTS[ev],
                fl[0],
                fl[1],
                fl[2],
                _STATUSES[st],
                None if src < 0 else src,
            )
            for (lm, ev, st, src), fl in zip(
                ex_int[e0 : e0 + n_ex[i]], ex_float[e0 : e0 + n_ex[i]], strict=True
            )
        )
        statistics = None
        if has_stats[i]:
            pd, clutter, births, l0 = packed["stats"][k0].tolist()
            statistics = ExistenceStatistics(pd, packed["stats_pd"][k0], clutter, births, l0)
            k0 += 1
        e0 += n_ex[i]
        out.append(
            StepDelta(
                frame=frame,
                stamp=stamp,
                T_world_body=packed["T"][i],
                moved_frames=packed["moved_frames"][m0 : m0 + n_m],
                moved_positions=packed["moved_positions"][m0 : m0 + n_m],
                landmarks_changed=tuple(states[s0 : s0 + n_s]),
                landmarks_removed=tuple(packed["removed"][r0 : r0 + n_r].tolist()),
                associations=tuple(recs[a0 : a0 + n_a]),
                frontend_ms=fe_ms,
                backend_ms=be_ms,
                existence=existence,
                sensor_statistics=statistics,
                loop_closures=tuple(closures[i]) if closures is not None else (),
            )
        )
        m0, s0, r0, a0 = m0 + n_m, s0 + n_s, r0 + n_r, a0 + n_a
    return out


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


# ----------------------------------------------------------------------------- run index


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


def _clamp_frame(model: RunModel, frame: int) -> tuple[int, int]:
    n = model.num_frames()
    if n == 0:
        raise ViewerError(f"{model.label}: no frame has been computed yet")
    t = int(frame)
    if not 0 <= t < max(model.total_frames, n):
        raise ViewerError(f"{model.label}: frame {t} is outside 0..{model.total_frames - 1}")
    return t, min(t, n - 1)


SOFT_STRATEGIES = frozenset({"bpda-gmm", "pda-fixed"})
"""Strategies whose every kept candidate updates its landmark (DESIGN.md §2.6)."""


def _new_index(config: Mapping[str, Any]) -> RunIndex:
    return RunIndex(_min_weight(config), str(config.get("strategy", "bpda-gmm")) in SOFT_STRATEGIES)


def _min_weight(config: Mapping[str, Any]) -> float:
    fe = config.get("frontend") if isinstance(config, Mapping) else None
    if isinstance(fe, Mapping) and isinstance(fe.get("min_component_weight"), int | float):
        return float(fe["min_component_weight"])
    return MIN_COMPONENT_WEIGHT


# ----------------------------------------------------------------------------- live model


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
            self.index = _new_index(config)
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
        t, s = _clamp_frame(self, frame)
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
            view = FrameView(
                t,
                s,
                view.stamp,
                view.trajectory_frames,
                view.trajectory_positions,
                view.T_world_body,
                view.landmarks,
                view.associations,
                view.T_world_body_gt,
            )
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
        return _series(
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


def _series(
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


# ----------------------------------------------------------------------------- log model


def _T_from_pose7(p: np.ndarray) -> np.ndarray:
    """``(N, 7)`` ``[x, y, z, qx, qy, qz, qw]`` to ``(N, 4, 4)``."""
    p = np.asarray(p, dtype=float).reshape(-1, 7)
    x, y, z, w = p[:, 3], p[:, 4], p[:, 5], p[:, 6]
    n = np.sqrt(x * x + y * y + z * z + w * w)
    n[n == 0] = 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    T = np.zeros((len(p), 4, 4))
    T[:, 0, 0] = 1 - 2 * (y * y + z * z)
    T[:, 0, 1] = 2 * (x * y - z * w)
    T[:, 0, 2] = 2 * (x * z + y * w)
    T[:, 1, 0] = 2 * (x * y + z * w)
    T[:, 1, 1] = 1 - 2 * (x * x + z * z)
    T[:, 1, 2] = 2 * (y * z - x * w)
    T[:, 2, 0] = 2 * (x * z - y * w)
    T[:, 2, 1] = 2 * (y * z + x * w)
    T[:, 2, 2] = 1 - 2 * (x * x + y * y)
    T[:, :3, 3] = p[:, :3]
    T[:, 3, 3] = 1.0
    return T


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
    return _T_from_pose7(np.array([np.asarray(gt[t], dtype=float)[:7] for t in range(n)]))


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
        self.index = _new_index(self.config)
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
        t, s = _clamp_frame(self, frame)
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
        return _series(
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
