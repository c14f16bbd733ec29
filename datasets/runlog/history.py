"""The reader's histories of a run log, built once when it is opened: every pose update and
every landmark update as flat numpy arrays, so that the trajectory and the landmarks held at
any frame are a few vectorised look-ups (DESIGN.md §6 "A reader gives random access by
frame")."""

from __future__ import annotations

import bisect
from pathlib import Path
from typing import Final

import numpy as np

from .decode import _LandmarkBlock
from .format import _REMOVED, LANDMARKS_TOPIC, RunLogError
from .values import LandmarkSet


class _PoseHistory:
    """The ``/bpda/poses`` updates of frames ``0..n-1`` as flat arrays grouped by step
    (``frame`` (m,), ``pose`` (m, 7), ``start`` (n + 1,): step ``t``'s rows are
    ``start[t]:start[t + 1]``), plus in-memory checkpoints (the row of each frame's latest
    update every :data:`CHECKPOINT_EVERY` steps)."""

    CHECKPOINT_EVERY: Final = 32

    def __init__(self, pose_msgs: dict[int, tuple[np.ndarray, np.ndarray]], n: int) -> None:
        empty = (np.zeros(0, dtype=np.int64), np.zeros((0, 7)))
        blocks = [pose_msgs.get(t, empty) for t in range(n)]
        starts = np.zeros(n + 1, dtype=np.int64)
        starts[1:] = np.cumsum([len(f) for f, _ in blocks])
        self.frame = np.concatenate([f for f, _ in blocks]) if n else empty[0]
        self.pose = np.concatenate([p for _, p in blocks]) if n else empty[1]
        self.start = starts
        latest = np.full(max(n, 1), -1, dtype=np.int64)
        width = 0
        self._checkpoints: dict[int, np.ndarray] = {}
        for t in range(n):
            a, b = starts[t], starts[t + 1]
            fr = self.frame[a:b]
            if len(fr):
                if fr.max() >= len(latest):
                    grown = np.full(int(fr.max()) + 1, -1, dtype=np.int64)
                    grown[: len(latest)] = latest
                    latest = grown
                latest[fr] = np.arange(a, b)
                width = max(width, int(fr.max()) + 1)
            if t % self.CHECKPOINT_EVERY == 0:
                self._checkpoints[t] = latest[:width].copy()
        self._checkpoint_steps = sorted(self._checkpoints)

    @property
    def count(self) -> int:
        """Pose updates in the history."""
        return int(self.start[-1])

    def at(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """``(frames (M,), poses (M, 7))`` as known at step ``t``: the nearest checkpoint at
        or before it plus the updates after it."""
        ck = self._checkpoint_steps[bisect.bisect_right(self._checkpoint_steps, t) - 1]
        base = self._checkpoints[ck]
        a, b = self.start[ck + 1], self.start[t + 1]
        fr = self.frame[a:b]
        width = max(len(base), int(fr.max()) + 1 if len(fr) else 0)
        latest = np.full(width, -1, dtype=np.int64)
        latest[: len(base)] = base
        if len(fr):
            rev = fr[::-1]
            uniq, first = np.unique(rev, return_index=True)
            latest[uniq] = b - 1 - first
        frames = np.flatnonzero(latest >= 0)
        return frames, self.pose[latest[frames]]

    def own(self, path: Path, n: int) -> np.ndarray:
        """``(n, 7)``: each frame's pose as logged at that frame (the last update of frame
        ``t`` in step ``t``); raises when one is missing."""
        rows = []
        for t in range(n):
            a, b = self.start[t], self.start[t + 1]
            hit = np.flatnonzero(self.frame[a:b] == t)
            rows.append(a + hit[-1] if len(hit) else -1)
        idx = np.asarray(rows, dtype=np.int64)
        if np.any(idx < 0):
            raise RunLogError(f"{path}: a frame's own pose is missing from /bpda/poses")
        return self.pose[idx]


class _LandmarkHistory:
    """The ``/bpda/landmarks`` updates and removals of frames ``0..n-1`` as flat arrays sorted
    by (id, frame); ``removed_at`` maps a frame to the ids removed in it. ``K``: classes when
    no update says (the log's class names)."""

    def __init__(self, path: Path, lm_msgs: dict[int, _LandmarkBlock], n: int, K: int) -> None:
        blocks = [(t, lm_msgs[t]) for t in range(n) if t in lm_msgs]
        K = max([b.counts.shape[1] for _, b in blocks if len(b.ids)] or [K])
        for t, b in blocks:
            if len(b.ids) and b.counts.shape[1] != K:
                raise RunLogError(
                    f"{path}: {LANDMARKS_TOPIC}, frame {t}: class counts "
                    f"have {b.counts.shape[1]} entries, expected {K}"
                )
        parts: dict[str, list[np.ndarray]] = {
            k: [] for k in ("step", "id", "status", "mean", "cov", "counts", "n", "created", "last")
        }
        for t, b in blocks:
            r = len(b.removed)
            parts["step"].append(np.full(len(b.ids) + r, t, dtype=np.int64))
            parts["id"] += [b.ids, b.removed]
            parts["status"] += [b.status, np.full(r, _REMOVED, dtype=np.int8)]
            parts["mean"] += [b.means, np.full((r, 3), np.nan)]
            parts["cov"] += [b.covs, np.full((r, 9), np.nan)]
            parts["counts"] += [b.counts.reshape(-1, K), np.full((r, K), np.nan)]
            parts["n"] += [b.n, np.full(r, np.nan)]
            parts["created"] += [b.created, np.full(r, -1, dtype=np.int64)]
            parts["last"] += [b.last, np.full(r, -1, dtype=np.int64)]
        self.removed_at = {t: tuple(b.removed.tolist()) for t, b in blocks if len(b.removed)}
        dtypes = {
            "step": np.int64,
            "id": np.int64,
            "status": np.int8,
            "created": np.int64,
            "last": np.int64,
        }
        shapes = {"mean": (0, 3), "cov": (0, 9), "counts": (0, K)}
        cat = {
            k: np.concatenate(v) if v else np.zeros(shapes.get(k, (0,)), dtype=dtypes.get(k, float))
            for k, v in parts.items()
        }
        step_a, id_a = cat["step"], cat["id"]
        order = np.lexsort((step_a, id_a))
        self._step = step_a[order]
        self._id = id_a[order]
        self._status = cat["status"][order]
        self._mean = cat["mean"][order]
        self._cov = cat["cov"].reshape(-1, 3, 3)[order]
        self._counts = cat["counts"][order]
        self._n = cat["n"][order]
        self._created = cat["created"][order]
        self._last = cat["last"][order]
        self._uid, self._first = np.unique(self._id, return_index=True)
        self._key_scale = n + 1
        self._key = self._id * self._key_scale + self._step

    def at(self, t: int) -> LandmarkSet:
        """The landmarks held at step ``t``: the last update of each id at or before ``t``
        (one vectorised search), without the ids removed by then."""
        if len(self._uid) == 0:
            rows = np.zeros(0, dtype=np.int64)
        else:
            q = self._uid * self._key_scale + t
            pos = np.searchsorted(self._key, q, side="right") - 1
            rows = pos[pos >= self._first]
            rows = rows[self._status[rows] != _REMOVED]
        return LandmarkSet(
            ids=self._id[rows],
            means=self._mean[rows],
            covariances=self._cov[rows],
            class_counts=self._counts[rows],
            counts=self._n[rows],
            status_codes=self._status[rows],
            created_frames=self._created[rows],
            last_seen_frames=self._last[rows],
        )
