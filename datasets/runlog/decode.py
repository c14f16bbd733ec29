"""Decoding the run log's JSON messages into the reader's values. The bulky channels
(``/bpda/poses``, ``/bpda/landmarks``) are read with numpy's number parser when their compact
JSON has the writer's exact shape, with ``json`` otherwise; detections, records, landmark
states and existence messages become the core types."""

from __future__ import annotations

import json
import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from bpda_slam.core.types import (
    AssociationRecord,
    Candidate,
    Decision,
    Detection,
    ExistenceEvent,
    ExistenceStatistics,
    ExistenceUpdate,
    LandmarkState,
    LandmarkStatus,
)

from .format import _STATUS_CODES, LANDMARKS_TOPIC, POSES_TOPIC
from .values import ExistenceLog

# -- fast decoding of the bulky JSON channels ------------------------------------------------
# The writer's compact JSON has a fixed shape; these patterns read its numbers with numpy's C
# parser (Python's json spends ~1 us per number). A message that does not match exactly, or
# whose counts disagree, is decoded with ``json`` instead; the tests compare both on every
# message of a real log.

_POSES_RE: Final = re.compile(rb'"frames":\[([0-9,]*)\],"poses":\[((?:\[[^\[\]]*\],?)*)\]\}\s*$')
_LANDMARK_RE: Final = re.compile(
    rb'\{"id":(-?\d+),"mean":\[([^\]]*)\],"covariance":\[([^\]]*)\],'
    rb'"class_counts":\[([^\]]*)\],"count":([-+0-9.eE]+),"status":"(tentative|confirmed|discarded)",'
    rb'"created_frame":(-?\d+),"last_seen_frame":(-?\d+)\}'
)
_REMOVED_RE: Final = re.compile(rb'"removed":\[([-0-9,]*)\]\}\s*$')
_STATUS_BYTES: Final = {k.encode(): v for k, v in _STATUS_CODES.items()}


def _numbers(text: bytes, n: int) -> np.ndarray | None:
    """The ``n`` comma-separated numbers of ``text`` (numpy's parser), or ``None``."""
    if n == 0:
        return np.zeros(0) if not text.strip() else None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            out = np.fromstring(text.decode("ascii"), dtype=float, sep=",")
        except (ValueError, DeprecationWarning, UnicodeDecodeError):
            return None
    return out if len(out) == n else None


def _parse_poses(raw: bytes) -> tuple[int, np.ndarray, np.ndarray]:
    """``(frame, frames (m,), poses (m, 7))`` of a ``/bpda/poses`` message."""
    frame = _frame_of(raw, POSES_TOPIC)
    m = _POSES_RE.search(raw)
    if m is not None:
        fr = _numbers(m.group(1), m.group(1).count(b",") + 1 if m.group(1) else 0)
        if fr is not None:
            body = m.group(2).replace(b"[", b"").replace(b"]", b"")
            poses = _numbers(body, 7 * len(fr))
            if poses is not None and np.array_equal(fr, np.round(fr)):
                return frame, fr.astype(np.int64), poses.reshape(-1, 7)
    msg = json.loads(raw)
    frames = np.asarray(msg["frames"], dtype=np.int64).reshape(-1)
    return int(msg["frame"]), frames, np.asarray(msg["poses"], dtype=float).reshape(-1, 7)


@dataclass(frozen=True)
class _LandmarkBlock:
    """The landmark updates of one frame as arrays (``covs`` flattened row-major)."""

    ids: np.ndarray
    status: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    counts: np.ndarray
    n: np.ndarray
    created: np.ndarray
    last: np.ndarray
    removed: np.ndarray


def _parse_landmarks(raw: bytes) -> tuple[int, _LandmarkBlock]:
    """``(frame, block)`` of a ``/bpda/landmarks`` message."""
    frame = _frame_of(raw, LANDMARKS_TOPIC)
    found = _LANDMARK_RE.findall(raw)
    rem = _REMOVED_RE.search(raw)
    if rem is not None and len(found) == raw.count(b'"id":'):
        k = len(found)
        cols = list(zip(*found, strict=True)) if k else [()] * 8
        removed_text = rem.group(1)
        removed = _numbers(removed_text, removed_text.count(b",") + 1 if removed_text else 0)
        ids = _numbers(b",".join(cols[0]), k)
        means = _numbers(b",".join(cols[1]), 3 * k)
        covs = _numbers(b",".join(cols[2]), 9 * k)
        n_counts = sum(c.count(b",") + 1 for c in cols[3]) if k else 0
        counts = _numbers(b",".join(cols[3]), n_counts)
        n = _numbers(b",".join(cols[4]), k)
        created = _numbers(b",".join(cols[6]), k)
        last = _numbers(b",".join(cols[7]), k)
        arrays = (removed, ids, means, covs, counts, n, created, last)
        if all(a is not None for a in arrays) and (k == 0 or n_counts % k == 0):
            assert removed is not None and ids is not None and means is not None
            assert covs is not None and counts is not None and n is not None
            assert created is not None and last is not None
            K = n_counts // k if k else 0
            return frame, _LandmarkBlock(
                ids=ids.astype(np.int64),
                status=np.array([_STATUS_BYTES[b] for b in cols[5]], dtype=np.int8),
                means=means.reshape(k, 3),
                covs=covs.reshape(k, 9),
                counts=counts.reshape(k, K),
                n=n,
                created=created.astype(np.int64),
                last=last.astype(np.int64),
                removed=removed.astype(np.int64),
            )
    msg = json.loads(raw)
    rows = msg["changed"]
    k = len(rows)
    return int(msg["frame"]), _LandmarkBlock(
        ids=np.array([r["id"] for r in rows], dtype=np.int64),
        status=np.array([_STATUS_CODES[r["status"]] for r in rows], dtype=np.int8),
        means=np.array([r["mean"] for r in rows], dtype=float).reshape(k, 3),
        covs=np.array([r["covariance"] for r in rows], dtype=float).reshape(k, 9),
        counts=np.array([r["class_counts"] for r in rows], dtype=float).reshape(k, -1),
        n=np.array([r["count"] for r in rows], dtype=float),
        created=np.array([r["created_frame"] for r in rows], dtype=np.int64),
        last=np.array([r["last_seen_frame"] for r in rows], dtype=np.int64),
        removed=np.array(msg["removed"], dtype=np.int64),
    )


_FRAME_RE: Final = re.compile(rb'"frame"\s*:\s*(\d+)')


def _frame_of(raw: bytes, topic: str) -> int:
    """The top-level ``frame`` of a message whose items have no ``frame`` key of their own."""
    m = _FRAME_RE.search(raw)
    if m is None:
        raise ValueError(f"a {topic} message without a frame")
    return int(m.group(1))


def _detections(items: list[dict[str, Any]], K: int) -> tuple[Detection, ...]:
    """``Detection`` objects of a ``/detections`` message. The arrays are built and checked a
    message at a time (finite, shapes, symmetric covariances with positive pivots,
    probabilities summing to 1) and the objects made without repeating the per-object checks
    (docs/benchmarks.md, "Measurements behind the code's choices"); anything unusual goes
    through the regular, checking constructor."""
    m = len(items)
    if m == 0:
        return ()
    try:
        P = np.array([d["position"] for d in items], dtype=float).reshape(m, 3)
        C = np.array([d["covariance"] for d in items], dtype=float).reshape(m, 3, 3)
        S = np.array([d["class_probs"] for d in items], dtype=float).reshape(m, K)
    except (ValueError, TypeError, KeyError):
        P = C = S = None
    ok = (
        P is not None
        and C is not None
        and S is not None
        and bool(np.isfinite(P).all() and np.isfinite(C).all() and np.isfinite(S).all())
        and bool(np.abs(C - C.transpose(0, 2, 1)).max() <= 1e-9 * max(1.0, np.abs(C).max()))
        and bool((np.linalg.eigvalsh(C)[:, 0] > 0).all())
        and bool((S >= 0).all() and (np.abs(S.sum(axis=1) - 1.0) <= 1e-3).all())
    )
    out = []
    for j, d in enumerate(items):
        score = d.get("score")
        values = {
            "score": None if score is None else float(score),
            "gt_landmark": d.get("gt_landmark"),
            "has_gt": "gt_landmark" in d,
        }
        if ok:
            assert P is not None and C is not None and S is not None
            det = object.__new__(Detection)
            det.__dict__.update(
                position=P[j],
                covariance=0.5 * (C[j] + C[j].T),
                class_probs=S[j] / S[j].sum(),
                **values,
            )
        else:
            det = Detection(
                position=np.asarray(d["position"], dtype=float),
                covariance=np.asarray(d["covariance"], dtype=float).reshape(3, 3),
                class_probs=np.asarray(d["class_probs"], dtype=float),
                **values,
            )
        out.append(det)
    return tuple(out)


def _landmark_state(row: dict[str, Any]) -> LandmarkState:
    return LandmarkState(
        id=int(row["id"]),
        mean=np.asarray(row["mean"], dtype=float),
        covariance=np.asarray(row["covariance"], dtype=float).reshape(3, 3),
        class_counts=np.asarray(row["class_counts"], dtype=float),
        count=float(row["count"]),
        status=LandmarkStatus(row["status"]),
        created_frame=int(row["created_frame"]),
        last_seen_frame=int(row["last_seen_frame"]),
    )


def _float(v: Any) -> float:
    return float("nan") if v is None else float(v)


def _record(frame: int, r: dict[str, Any]) -> AssociationRecord:
    return AssociationRecord(
        frame=frame,
        index=int(r["index"]),
        decision=Decision(r["decision"]),
        landmark=r["landmark"],
        candidates=tuple(
            Candidate(
                landmark=c["landmark"],
                d2=_float(c["d2"]),
                prior=_float(c["prior"]),
                log_geometric=_float(c["log_geometric"]),
                log_semantic=_float(c["log_semantic"]),
                posterior=_float(c["posterior"]),
                tempered_posterior=_float(c["tempered_posterior"]),
            )
            for c in r["candidates"]
        ),
        entropy=_float(r["entropy"]),
        ambiguous=bool(r["ambiguous"]),
        tempered=bool(r["tempered"]),
        alpha_t=_float(r["alpha_t"]),
        position_world=np.asarray(r["position_world"], dtype=float),
        gt_landmark=r["gt_landmark"],
        has_gt=bool(r["has_gt"]),
    )


def _existence_of(frame: int, msg: dict[str, Any]) -> ExistenceLog:
    """The inverse of :func:`_existence_json`."""
    st = ExistenceStatistics(
        float(msg["p_detect"]),
        np.asarray(msg["p_detect_by_class"], dtype=float),
        float(msg["clutter_per_frame"]),
        float(msg["births_per_frame"]),
        float(msg["birth_log_odds"]),
    )
    updates = tuple(
        ExistenceUpdate(
            frame,
            int(u["landmark"]),
            ExistenceEvent(u["event"]),
            float(u["delta"]),
            float(u["log_odds"]),
            float(u["weight"]),
            LandmarkStatus(u["status"]),
            u.get("merged_from"),
        )
        for u in msg["updates"]
    )
    return ExistenceLog(updates, st)


def _from_ranges(ranges: Iterable[Sequence[int]]) -> np.ndarray:
    parts = [np.arange(int(a), int(b), dtype=np.int64) for a, b in ranges]
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def _maybe_json(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text
