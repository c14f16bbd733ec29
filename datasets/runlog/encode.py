"""The run log's JSON payloads built from the pipeline's records (schemas
``datasets/schemas/bpda.*``; ``docs/runlog.md``), and the landmark ellipsoids drawn on
``/bpda/scene``. Estimator outputs are written to 7 significant digits (:func:`_g7`)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Final

import numpy as np

from bpda_slam.core.geometry import QUAT_SMALL_BATCH, quat_from_R_rows, quats_from_Rs
from bpda_slam.core.types import (
    AssociationRecord,
    ExistenceStatistics,
    ExistenceUpdate,
    LandmarkState,
    LandmarkStatus,
)

from .format import MIN_ELLIPSOID_SIZE, PALETTE, SIGMA_SCALE
from .foxglove import _FoxgloveEncoder


def _ellipsoids(covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis sizes ``(n, 3)`` (diameters of the ``SIGMA_SCALE``-sigma ellipsoid) and
    orientations ``(n, 4)`` xyzw (the rotation's columns are the covariance's eigenvectors,
    made right-handed) of covariances ``(n, 3, 3)``."""
    w, V = np.linalg.eigh(covs)
    size = np.maximum(2.0 * SIGMA_SCALE * np.sqrt(np.maximum(w, 0.0)), MIN_ELLIPSOID_SIZE)
    if len(V) >= QUAT_SMALL_BATCH:
        V[np.linalg.det(V) < 0, :, 2] *= -1.0
        return size, quats_from_Rs(V)
    quats = []
    for (a, b, c), (d, e, f), (g, h, i) in V.tolist():
        if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0:
            c, f, i = -c, -f, -i
        quats.append(quat_from_R_rows([[a, b, c], [d, e, f], [g, h, i]]))
    return size, np.array(quats, dtype=float).reshape(-1, 4)


_JSON: Final = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def _dumps(msg: dict[str, Any]) -> bytes:
    """Compact JSON; a non-finite number anywhere becomes ``null`` (JSON has no NaN)."""
    try:
        return _JSON.encode(msg).encode()
    except ValueError:
        return _JSON.encode(jsonable(msg)).encode()


def jsonable(value: Any) -> Any:
    """``value`` with numpy types made plain and non-finite floats replaced by ``None`` (JSON
    has no NaN); used by every JSON writer of the package."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


def _g7(x: float) -> float:
    """``x`` to 7 significant digits (float32 precision): what the estimator-output channels
    store. Full float64 digits are incompressible noise that made a 3,000-frame log 73 MB."""
    return float(f"{x:.7g}") if math.isfinite(x) else x


def _g7s(values: Iterable[float]) -> list[float]:
    return [float(f"{x:.7g}") if math.isfinite(x) else x for x in values]


def _same(x: Any) -> Any:
    return x


def record_fields(
    r: AssociationRecord,
    num: Callable[[float], Any] = _same,
    point: Callable[[np.ndarray], list[Any]] | None = None,
) -> dict[str, Any]:
    """One :class:`~bpda_slam.core.types.AssociationRecord` (DESIGN.md §2.8) as the JSON object
    of the run log's ``/bpda/associations`` channel, its one JSON codec (the reader is
    ``decode._record``; the service serves the same object). ``num`` converts each float (the
    log rounds them, :func:`_g7`), ``point`` the world position (default: a list)."""
    cands = [
        {
            "landmark": None if c.landmark is None else int(c.landmark),
            "d2": None if c.landmark is None else num(c.d2),
            "prior": num(c.prior),
            "log_geometric": num(c.log_geometric),
            "log_semantic": num(c.log_semantic),
            "posterior": num(c.posterior),
            "tempered_posterior": num(c.tempered_posterior),
        }
        for c in r.candidates
    ]
    return {
        "index": int(r.index),
        "decision": r.decision.value,
        "landmark": None if r.landmark is None else int(r.landmark),
        "candidates": cands,
        "entropy": num(r.entropy),
        "ambiguous": bool(r.ambiguous),
        "tempered": bool(r.tempered),
        "alpha_t": num(r.alpha_t),
        "position_world": (
            np.asarray(r.position_world).tolist() if point is None else point(r.position_world)
        ),
        "gt_landmark": None if r.gt_landmark is None else int(r.gt_landmark),
        "has_gt": bool(r.has_gt),
    }


def _logged_point(p: np.ndarray) -> list[float]:
    return _g7s(p.tolist())


def _records_json(frame: int, stamp: float, records: Sequence[AssociationRecord]) -> bytes:
    """The ``bpda.AssociationRecords`` message of one frame (every field of every record)."""
    out = [record_fields(r, _g7, _logged_point) for r in records]
    return _dumps({"frame": frame, "stamp": stamp, "records": out})


def _existence_json(
    frame: int, stamp: float, updates: Sequence[ExistenceUpdate], st: ExistenceStatistics
) -> bytes:
    """A ``/bpda/existence`` message (schema ``bpda.Existence``)."""
    rows = []
    for u in updates:
        row: dict[str, Any] = {
            "landmark": int(u.landmark),
            "event": u.event.value,
            "delta": _g7(float(u.delta)),
            "log_odds": _g7(float(u.log_odds)),
            "weight": _g7(float(u.weight)),
            "status": u.status.value,
        }
        if u.merged_from is not None:
            row["merged_from"] = int(u.merged_from)
        rows.append(row)
    return _dumps(
        {
            "frame": frame,
            "stamp": stamp,
            "p_detect": float(st.p_detect),
            "p_detect_by_class": _g7s(np.asarray(st.p_detect_by_class, dtype=float).tolist()),
            "clutter_per_frame": float(st.clutter_per_frame),
            "births_per_frame": float(st.births_per_frame),
            "birth_log_odds": float(st.birth_log_odds),
            "updates": rows,
        }
    )


def _landmark_rows(states: Sequence[LandmarkState]) -> list[dict[str, Any]]:
    """JSON objects of landmark states."""
    return [
        {
            "id": int(s.id),
            "mean": _g7s(s.mean.tolist()),
            "covariance": _g7s(s.covariance.ravel().tolist()),
            "class_counts": _g7s(s.class_counts.tolist()),
            "count": _g7(float(s.count)),
            "status": s.status.value,
            "created_frame": int(s.created_frame),
            "last_seen_frame": int(s.last_seen_frame),
        }
        for s in states
    ]


def _ranges(values: np.ndarray) -> list[list[int]]:
    """Sorted integers as half-open ``[start, stop)`` runs."""
    v = np.asarray(values, dtype=np.int64)
    if len(v) == 0:
        return []
    breaks = np.flatnonzero(np.diff(v) != 1) + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [len(v)]])
    return [[int(v[a]), int(v[b - 1]) + 1] for a, b in zip(starts, stops, strict=True)]


class _LandmarkScene:
    """The ``foxglove.SceneUpdate`` payloads of landmark states, with the per-landmark label
    parts cached (``class_names``: set once the data set is known)."""

    def __init__(self, enc: _FoxgloveEncoder) -> None:
        self._enc = enc
        self.class_names: tuple[str, ...] = ()
        self._labels: dict[tuple[int, int, bool], tuple[bytes, bytes, bytes]] = {}
        self._palette = np.asarray(PALETTE, dtype=float)

    def scene(self, ns: int, states: Sequence[LandmarkState], removed: Sequence[int]) -> bytes:
        """``foxglove.SceneUpdate`` of the changed landmarks: ellipsoid (3-sigma axes along the
        covariance's eigenvectors), colour of the dominant class, opacity from the class
        confidence (tentative ones dimmer), and a label "<class> <id>"."""
        n = len(states)
        if n == 0:
            return self._enc.scene_update(ns, (), np.zeros((0, 14)), np.zeros((0, 4)), removed)
        means = np.array([s.mean for s in states], dtype=float)
        counts = np.array([s.class_counts for s in states], dtype=float)
        size, quat = _ellipsoids(np.array([s.covariance for s in states], dtype=float))
        tentative = [s.status is not LandmarkStatus.CONFIRMED for s in states]
        dom = np.argmax(counts, axis=1)
        K = counts.shape[1]
        pmax = counts.max(axis=1) / np.maximum(counts.sum(axis=1), 1e-300)
        conf = np.clip((pmax - 1.0 / K) / max(1.0 - 1.0 / K, 1e-9), 0.0, 1.0)
        tent = np.array(tentative)
        spheres = np.empty((n, 14))
        spheres[:, 0:3] = means
        spheres[:, 3:7] = quat
        spheres[:, 7:10] = size
        spheres[:, 10:13] = self._palette[dom % len(PALETTE)]
        spheres[:, 13] = np.where(tent, 0.12 + 0.18 * conf, 0.35 + 0.5 * conf)
        texts = np.empty((n, 4))
        texts[:, 0:2] = means[:, 0:2]
        texts[:, 2] = means[:, 2] + 0.5 * size.max(axis=1) + 0.1
        texts[:, 3] = np.where(tent, 0.45, 1.0)
        keys = []
        names, cache = self.class_names, self._labels
        for s, k, t in zip(states, dom.tolist(), tentative, strict=True):
            key = (s.id, k, t)
            parts = cache.get(key)
            if parts is None:
                name = names[k] if k < len(names) else f"class {k}"
                label = f"{name} {s.id}" + (" (tentative)" if t else "")
                parts = cache[key] = self._enc.entity_keys(int(s.id), label)
            keys.append(parts)
        return self._enc.scene_update(ns, keys, spheres, texts, removed)
