"""The estimator's merge of duplicate landmarks (DESIGN.md §6 "after any merges")."""

from __future__ import annotations

import numpy as np

from ..landmarks import CONFIRMED, DISCARDED


class _MergeMixin:
    """Find and fold duplicate landmarks among those updated in a frame. It works on the state
    :class:`~.estimator.Estimator` sets up; it is not used on its own."""

    def _merge(self, changed: set[int]) -> list[int]:
        """Merge duplicates among the landmarks updated this frame (DESIGN.md §6 "after any
        merges"): ``j`` and a neighbour ``k`` are one object when each passes the other's
        joint gate of §2.1 (``D2 = d^T (Sigma_j + Sigma_k)^-1 d`` within the chi-square gate,
        ``pi_j . pi_k`` at least ``semantic_gate``) and they were observed together in at most
        ``merge_max_coobserved`` of the smaller one's frames (one object appears once per
        frame, §2.6, so co-observed landmarks are distinct objects). The landmark with the
        smaller soft count is folded into the other. Returns the ids merged away.

        The landmarks are taken in id order, each one's neighbours in id order; the two gate
        tests run vectorised over a landmark's neighbours (:meth:`_merge_partners`), again
        after each merge that keeps it. Neighbours come from one batched index query until
        the first merge of the frame moves a landmark, then from a fresh query per landmark.
        """
        cfg = self.config
        if not cfg.landmarks.merge or self._oracle or not changed:
            return []
        m = self.map
        radius = float(np.sqrt(self.d2_max * 2.0 * m.max_covariance_eig))
        locked = self._locked()
        order = [j for j in sorted(changed) if m.is_active(j) and j not in locked]
        if not order:
            return []
        # a superset of each ball (``radius`` bounds |mu_j - mu_k| within the geometric gate)
        batch = m.index.query_ball_many(m.mean[order], np.full(len(order), radius))
        counts = [len(b) for b in batch]
        if not sum(counts):
            return []
        js = np.repeat(np.asarray(order, dtype=np.int64), counts)
        ok_all = self._merge_partners(js, np.concatenate(batch))
        if not ok_all.any():
            return []
        first = np.split(ok_all, np.cumsum(counts)[:-1])
        gone: list[int] = []
        for j, near, ok in zip(order, batch, first, strict=True):
            if j in gone or not m.is_active(j):
                continue
            if gone:  # a merge moved landmarks: query afresh
                near = np.sort(m.index.query_ball(m.mean[j], radius))
                ok = None
            while len(near):
                if ok is None:
                    ok = self._merge_partners(np.full(len(near), j), near)
                hit = None
                for i in np.flatnonzero(ok).tolist():
                    k = int(near[i])
                    fj = {f for f, _ in self._by_landmark.get(j, ())}
                    fk = {f for f, _ in self._by_landmark.get(k, ())}
                    both = len(fj & fk)
                    if both <= cfg.landmarks.merge_max_coobserved * max(1, min(len(fj), len(fk))):
                        hit = i
                        break
                if hit is None:
                    break
                k = int(near[hit])
                keep, lose = (j, k) if (m.n[j], -j) >= (m.n[k], -k) else (k, j)
                self._merge_pair(lose, keep)
                self.counts["merged"] += 1
                gone.append(lose)
                changed.add(keep)
                if lose == j:
                    break
                near, ok = near[hit + 1 :], None  # j moved: test the rest again
        return gone

    def _merge_partners(self, j: np.ndarray, k: np.ndarray) -> np.ndarray:
        """Which pairs ``(j[i], k[i])`` pass both gate tests of :meth:`_merge` (``k`` active
        and not ``j``), vectorised over the pairs; boolean (len(k),)."""
        m = self.map
        ok = (k != j) & (m.status[k] != DISCARDED)
        locked = self._locked()
        if locked:  # a closure on probation must stay reversible
            ok &= ~np.isin(k, np.fromiter(locked, dtype=np.int64))
        if not ok.any():
            return ok
        j, k = j[ok], k[ok]
        d = m.mean[j] - m.mean[k]
        x = np.linalg.solve(m.cov[j] + m.cov[k], d[..., None])[..., 0]
        geo = np.einsum("ni,ni->n", d, x) <= self.d2_max
        a = m.a
        sem = np.einsum("nc,nc->n", a[j], a[k]) / (a[j].sum(axis=1) * a[k].sum(axis=1))
        ok[ok] = geo & (sem >= self.config.frontend.semantic_gate)
        return ok

    def _locked(self) -> set[int]:
        """Landmarks of closures on probation: no duplicate merge may touch them."""
        return {j for pb in self._probation for _, j in pb.pairs}

    def _merge_pair(self, lose: int, keep: int) -> None:
        """Fold landmark ``lose`` into ``keep``: map, back-end, assignments."""
        m = self.map
        if self._existence and m.status[lose] == CONFIRMED and m.status[keep] == CONFIRMED:
            self.sensor_stats.add_birth(-1)  # one object was counted twice
        m.merge(lose, keep)
        m.flush()
        self.backend.merge_landmark(lose, keep)
        moved = self._by_landmark.pop(lose, [])
        for key in moved:
            self.assignment[key] = keep
        self._by_landmark.setdefault(keep, []).extend(moved)
        votes = self._gt_votes.setdefault(keep, {})
        for g, c in self._gt_votes.pop(lose, {}).items():
            votes[g] = votes.get(g, 0) + c
