"""Step deltas: a step result reduced to what the viewer keeps, and its flat-array packing.

A :class:`StepDelta` is what a re-run worker sends over its pipe and what
:class:`~bpda_slam.viewer.live_model.LiveRun` stores per frame. :class:`DeltaEncoder` makes
them from consecutive step results; :func:`pack_deltas` and :func:`unpack_deltas` turn a batch
into a few flat arrays and back.

**Trajectory history.** The estimator reports every pose iSAM2 moved, and iSAM2 moves most
past poses by micrometres each step. Like the run log, a delta keeps a past position only
when it moved more than ``position_tolerance`` metres since it was last kept; the current
pose is always exact.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bpda_slam.core.types import (
    DECISION_CODES,
    EXISTENCE_EVENT_CODES,
    LANDMARK_STATUS_CODES,
    AssociationRecord,
    Candidate,
    ExistenceStatistics,
    ExistenceUpdate,
    LandmarkState,
    StepResult,
)

DEFAULT_POSITION_TOLERANCE = 1e-4
"""Metres: past positions that moved less than this since last kept are not kept again."""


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


_DECISIONS = DECISION_CODES.members
_STATUSES = LANDMARK_STATUS_CODES.members
_EVENTS = EXISTENCE_EVENT_CODES.members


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
    arrays each) takes the worker's time from the estimator through the queue's feeder
    thread (docs/benchmarks.md); a dict of flat arrays pickles at memory speed. Per step the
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
    decision_code = DECISION_CODES.code
    status_code = LANDMARK_STATUS_CODES.code
    event_code = EXISTENCE_EVENT_CODES.code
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
