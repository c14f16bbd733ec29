"""The detections topic: raw detections per message, class probability vectors, and the
rules that skip a malformed detection."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np

from .common import PROB_TOLERANCE
from .decode import _finite, _norm_frame, _Topic, _xyz

_COV3_INDEX: Final = (0, 1, 2, 6, 7, 8, 12, 13, 14)  # top-left 3x3 of a row-major 6x6


@dataclass(frozen=True)
class _RawDetection:
    frame_id: str
    hyps: tuple[tuple[str, float], ...]
    position: tuple[float, float, float]
    covariance: tuple[float, ...] | None  # top-left 3x3 of results[0].pose.covariance
    id: str


@dataclass(frozen=True)
class _DetectionsMessage:
    k: int
    stamp: int
    detections: tuple[_RawDetection, ...]


def _read_detections(topic: _Topic) -> list[_DetectionsMessage]:
    out = []
    for k in range(len(topic.raws)):
        m = topic.decode(k)
        fld = "detections"
        try:
            stamp = topic.stamp(k, m.header)
            array_frame = _norm_frame(m.header.frame_id)
            dets = []
            for i, d in enumerate(m.detections):
                fld = f"detections[{i}]"
                results = list(d.results)
                hyps = tuple(
                    (str(r.hypothesis.class_id), float(r.hypothesis.score)) for r in results
                )
                cov = None
                if results:
                    c = results[0].pose.covariance
                    cov = tuple(float(c[j]) for j in _COV3_INDEX)
                dets.append(
                    _RawDetection(
                        frame_id=_norm_frame(d.header.frame_id) or array_frame,
                        hyps=hyps,
                        position=tuple(_xyz(d.bbox.center.position)),  # type: ignore[arg-type]
                        covariance=cov,
                        id=str(d.id),
                    )
                )
        except AttributeError as exc:
            raise topic.error(
                f"not a vision_msgs 4.x Detection3DArray ({exc})", k, None, fld
            ) from exc
        out.append(_DetectionsMessage(k, stamp, tuple(dets)))
    return out


def _class_probs(
    hyps: Sequence[tuple[str, float]], index: Mapping[str, int], K: int
) -> np.ndarray | None:
    """The class probability vector of a detection's hypotheses (package docstring), or None
    when no hypothesis names a known class or the known ones carry no mass."""
    p = np.zeros(K)
    listed = np.zeros(K, dtype=bool)
    total = 0.0
    for cid, score in hyps:
        total += score
        k = index.get(cid)
        if k is not None:
            p[k] += score
            listed[k] = True
    if not listed.any():
        return None
    residual = 1.0 - total
    if residual > PROB_TOLERANCE and not listed.all():
        p[~listed] += residual / float((~listed).sum())
    s = float(p.sum())
    return p / s if s > 0 else None


def _class_sort_key(name: str) -> tuple[int, int, str]:
    return (0, int(name), "") if re.fullmatch(r"-?\d+", name) else (1, 0, name)


@dataclass(frozen=True)
class _Skip:
    field: str
    reason: str
    malformed: bool  # False for an unknown class


def _malformed(d: _RawDetection) -> _Skip | None:
    if not d.hyps:
        return _Skip("results", "no class hypotheses", True)
    for j, (_, score) in enumerate(d.hyps):
        if not math.isfinite(score) or score < 0:
            return _Skip(f"results[{j}].hypothesis.score", f"score {score} is not >= 0", True)
    if not _finite(d.position):
        return _Skip("bbox.center.position", "not finite", True)
    if d.covariance is not None and not _finite(d.covariance):
        return _Skip("results[0].pose.covariance", "not finite", True)
    return None
