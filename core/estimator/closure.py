"""The estimator's loop closure after drift (docs/loop-closure.md): the revisit search, the
correction spread along the path, and the reversible closures on probation."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ..closure_consistency import ClosureAssessment, ClosureQuery, Outcome, assess_closure
from ..landmarks import CONFIRMED, DISCARDED, TENTATIVE
from ..types import AssociationRecord, Decision


@dataclasses.dataclass
class _Probation:
    """A loop closure accepted reversibly, until reinforced or rejected
    (:meth:`Estimator._review_closures`, docs/loop-closure.md "Reversible")."""

    number: int  # index in Estimator.loop_closures
    frame: int  # of the acceptance
    pairs: list[tuple[int, int]]
    handles: list[int]  # the back-end's identity factors
    snaps: list[dict[str, object]]  # what each front-end merge needs to be taken back
    xi: np.ndarray  # the correction (Pose3 tangent) and how it was spread along the path
    p_a: float
    p_s: float
    t_a: int
    old: np.ndarray  # bool per landmark id: the old landmarks the closure predicts
    hits: int = 0
    misses: int = 0


class _ClosureMixin:
    """Search, apply, reinforce and reject loop closures. It works on the state
    :class:`~.estimator.Estimator` sets up; it is not used on its own."""

    def _path_at(self, frames: np.ndarray) -> np.ndarray:
        """Odometry path length (m) at the given processed frames."""
        idx = np.searchsorted(np.asarray(self.frames), frames)
        return np.asarray(self._path)[np.clip(idx, 0, len(self._path) - 1)]

    def _revisit(self, frame: int) -> tuple[set[int], list[int]]:
        """Before a frame: look for a loop closure after drift (:mod:`.revisit`) when
        landmarks were born since the last look. "Recent" landmarks were born within
        ``window_ranges`` sensor ranges of travel, "old" ones are confirmed and unseen for as
        long; an old landmark last seen ``d`` m of travel ago may have drifted by
        ``drift_fraction * d`` plus the gate radius. Returns the landmarks that changed and
        the ids merged away."""
        lc = self.config.loop_closure
        born, self._born_since_search = self._born_since_search, False
        if not lc.enabled or self._oracle or not born or len(self.frames) < 2:
            return set(), []
        if self._probation:  # one reversible closure at a time
            return set(), []
        m = self.map
        active = m.active_ids()
        if len(active) < 2 * lc.min_inliers:
            return set(), []
        now = self._path[-1]
        reach = self.sensor.max_range if self.sensor is not None else self._max_range_seen
        window = lc.window_ranges * max(reach, 1e-3)
        since_born = now - self._path_at(m.created[active])
        since_seen = now - self._path_at(m.last_seen[active])
        src = active[(since_born <= window) & (m.n[active] >= lc.min_source_count - 1e-9)]
        if len(src) > lc.max_sources:  # the most recently seen
            src = src[np.argsort(-m.last_seen[src], kind="stable")[: lc.max_sources]]
        old = (since_seen > window) & (m.status[active] == CONFIRMED)
        dst = active[old]
        new_ids = src[m.last_seen[src] == self.frames[-1]]  # the evidence of the last frame
        if len(src) < lc.min_inliers or len(dst) < lc.min_inliers or len(new_ids) == 0:
            return set(), []
        r0 = float(np.sqrt(self.d2_max * 2.0 * m.max_covariance_eig))
        radius = r0 + lc.drift_fraction * since_seen[old]
        pi = m.pi
        T_now = self._T_prev if self._T_prev is not None else np.eye(4)
        anchor = T_now[:3, 3]
        self._lc_searches += 1
        query = ClosureQuery(
            src_ids=src,
            src_mean=m.mean[src],
            src_cov=m.cov[src],
            src_pi=pi[src],
            dst_ids=dst,
            dst_mean=m.mean[dst],
            dst_cov=m.cov[dst],
            dst_pi=pi[dst],
            dst_since=m.last_seen[dst],
            drift=self._drift_track,
            T_world_body=T_now,
        )
        res = assess_closure(
            query,
            d2_max=self.d2_max,
            semantic_gate=self.config.frontend.semantic_gate,
            slack=lc.slack,
            max_yaw=lc.max_yaw,
            min_inliers=lc.min_inliers,
            min_inlier_fraction=lc.min_inlier_fraction,
            min_margin=lc.min_margin,
            max_candidates=lc.max_candidates,
            pair_probability=lc.pair_probability,
            plausibility_probability=lc.plausibility_probability,
            clique_budget=lc.clique_budget,
            dst_radius=radius,
            src_since=m.created[src],
            consistency_slack=lc.consistency_slack,
        )
        if res is None:
            return set(), []
        outcome = res.outcome
        if outcome is Outcome.ACCEPTED and not self._confirmed_correction(
            res.transform, now, window, r0, anchor
        ):
            outcome = Outcome.UNCONFIRMED
        self._record_candidate(frame, res, outcome)
        if outcome is not Outcome.ACCEPTED:
            return set(), []
        self._lc_old_set = np.zeros(m.size, dtype=bool)
        self._lc_old_set[dst] = True
        self._lc_old_set[[j for _, j in res.pairs]] = False  # their hits prove nothing
        return self._close_loop(res, frame)

    def _landmark_truth(self, j: int) -> int | None:
        """The ground-truth object most of landmark ``j``'s detections came from (diagnostics
        of the closure records only; no decision reads it)."""
        votes = self._gt_votes.get(int(j))
        if not votes:
            return None
        return max(votes.items(), key=lambda kv: (kv[1], -kv[0]))[0]

    def _record_candidate(self, frame: int, res: ClosureAssessment, outcome: Outcome) -> None:
        """Record a judged candidate closure (docs/loop-closure.md, "Records"): its scores,
        where its pairs' landmarks were when it was judged (what the viewer draws) and, with
        ground truth in the frames, which of its pairs join one object."""
        m = self.map
        rec: dict[str, object] = {"frame": int(frame), **res.as_dict()}
        rec["outcome"] = outcome.value
        rec["pair_positions"] = [[float(v) for v in (*m.mean[i], *m.mean[j])] for i, j in res.pairs]
        truth = [(self._landmark_truth(i), self._landmark_truth(j)) for i, j in res.pairs]
        known = [(a, b) for a, b in truth if a is not None and b is not None]
        if known:
            rec["pairs_true"] = sum(a == b for a, b in known)
            rec["pairs_known"] = len(known)
            rec["pair_truth"] = [None if a is None or b is None else bool(a == b) for a, b in truth]
        self.closure_candidates.append(rec)

    def _confirmed_correction(
        self, C: np.ndarray, now: float, window: float, r0: float, anchor: np.ndarray
    ) -> bool:
        """Temporal consistency (``loop_closure.confirmations`` = 2): a correction closes the
        loop only when the previous search that found one, within ``window`` m of travel,
        found the same: both put the robot within twice the gate radius ``r0`` of each other,
        with headings within 0.1 rad (a correction from five landmarks is that uncertain in
        yaw). A true revisit is found again as the robot goes on through the place; a chance
        alignment among clutter is not."""
        if self.config.loop_closure.confirmations <= 1:
            return True
        prev = self._lc_candidate
        self._lc_candidate = (now, C)
        if prev is None or now - prev[0] > window:
            return False
        C0 = prev[1]
        moved = np.linalg.norm((C[:3, :3] @ anchor + C[:3, 3]) - (C0[:3, :3] @ anchor + C0[:3, 3]))
        dyaw = abs(np.arctan2(C[1, 0], C[0, 0]) - np.arctan2(C0[1, 0], C0[0, 0]))
        same = moved <= 2.0 * r0 and min(dyaw, 2 * np.pi - dyaw) <= 0.1
        if same:
            self._lc_candidate = None
        return bool(same)

    def _shift(
        self, xi: np.ndarray, p_a: float, p_s: float, t_a: int, fixed: np.ndarray
    ) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], np.ndarray]:
        """A correction ``Exp(xi)`` spread along the path: poses after frame ``t_a`` (path
        ``p_a``) move by ``Exp(a xi)``, ``a`` growing from 0 at ``p_a`` to 1 at ``p_s`` and
        staying 1 beyond; the active landmarks last seen after ``t_a`` (but ``fixed``) move
        with the pose of their last sighting, in the front-end at once. Returns the moved
        poses and landmark positions (for :meth:`Backend.reinitialize`) and the moved ids."""
        import gtsam

        m = self.map

        def corrections(path: np.ndarray) -> np.ndarray:
            share = np.clip((path - p_a) / max(p_s - p_a, 1e-9), 0.0, 1.0)
            return np.array([gtsam.Pose3.Expmap(a * xi).matrix() for a in share])

        frames, T_all = self.backend.trajectory()
        after = frames > t_a
        C_pose = corrections(self._path_at(frames[after]))
        poses = {int(f): C @ T for f, C, T in zip(frames[after], C_pose, T_all[after], strict=True)}
        active = m.active_ids()
        moving = active[(m.last_seen[active] > t_a) & ~np.isin(active, fixed)]
        C_lm = corrections(self._path_at(m.last_seen[moving]))
        p_back = self.backend.landmarks(moving) if len(moving) else np.zeros((0, 3))
        p_new = np.einsum("nij,nj->ni", C_lm[:, :3, :3], p_back) + C_lm[:, :3, 3]
        m.set_means(moving, p_new)
        positions = {int(j): p for j, p in zip(moving, p_new, strict=True)}
        return poses, positions, moving

    def _close_loop(self, corr: ClosureAssessment, frame: int) -> tuple[set[int], list[int]]:
        """Apply an accepted correction (docs/loop-closure.md "What an accepted correction
        changes"): the poses after the old landmarks were last seen move by a share of it
        that grows with the path travelled (all of it from the first recent landmark's birth
        on), the landmarks last seen there with their pose (:meth:`_shift`), and the back-end
        is re-linearised at the corrected estimate (:meth:`Backend.reinitialize`). Each recent
        landmark is merged into its old one in the front-end; in the back-end, with
        ``loop_closure.reversible``, the two stay and a robust identity factor joins them
        (:meth:`Backend.add_identity`) until the closure is reinforced or rejected
        (:meth:`_review_closures`), else the back-end merges them too."""
        import gtsam

        lc = self.config.loop_closure
        self.backend.update()  # what is pending (the update schedule) joins the estimate
        m = self.map
        src = np.asarray([i for i, _ in corr.pairs], dtype=np.int64)
        dst = np.asarray([j for _, j in corr.pairs], dtype=np.int64)
        t_a = int(m.last_seen[dst].max())
        t_s = int(m.created[src].min())
        p_a, p_s = (float(v) for v in self._path_at(np.array([t_a, t_s])))
        xi = gtsam.Pose3.Logmap(gtsam.Pose3(corr.transform))
        old = self._lc_old_set
        poses, positions, moving = self._shift(xi, p_a, p_s, t_a, dst)
        number = len(self.loop_closures)
        rec = dict(self.closure_candidates[-1])
        rec["inliers"] = len(corr.pairs)
        rec["number"] = number
        if lc.reversible:
            snaps = [self._provisional_merge(i, j) for i, j in corr.pairs]
            handles = []
            for (i, j), snap in zip(corr.pairs, snaps, strict=True):
                S = m.cov[j] + np.asarray(snap["cov"]) + lc.slack * np.eye(3)
                sigma = max(lc.identity_sigma, float(np.sqrt(np.trace(S) / 3.0)))
                handles.append(self.backend.add_identity(i, j, sigma, lc.identity_kernel))
            # the identities join iSAM2 with the re-linearisation at the corrected estimate
            self.backend.reinitialize(poses, positions)
            self._probation.append(
                _Probation(
                    number=number,
                    frame=frame,
                    pairs=list(corr.pairs),
                    handles=handles,
                    snaps=snaps,
                    xi=xi,
                    p_a=p_a,
                    p_s=p_s,
                    t_a=t_a,
                    old=old,
                )
            )
            rec["status"] = "probation"
        else:
            for i, j in corr.pairs:
                self._merge_pair(i, j)
                positions.pop(i, None)
            self.backend.reinitialize(poses, positions)
            rec["status"] = "merged"
        self._T_prev = self.backend.pose(self.frames[-1])
        self._P_prev = None  # the pose covariance comes from iSAM2 again
        self._revisit_due = True  # this frame's update reports the moved poses
        self.counts["loop_closures"] += 1
        self.loop_closures.append(rec)
        self.closure_events.append({"frame": frame, "closure": number, "event": "accepted"})
        return set(moving.tolist()) | set(dst.tolist()), [int(i) for i in src]

    # ------------------------------------------------------------------ reversible closures
    def _provisional_merge(self, i: int, j: int) -> dict[str, object]:
        """Fold recent landmark ``i`` into old landmark ``j`` in the front-end only (map,
        assignments), keeping what :meth:`_unmerge` needs to take it back; the back-end keeps
        ``L(i)`` and its factors."""
        m = self.map
        snap: dict[str, object] = {
            "id": i,
            "into": j,
            "Lambda": m.Lambda[i].copy(),
            "cov": m.cov[i].copy(),
            "a": m.a[i].copy(),
            "n": float(m.n[i]),
            "status": int(m.status[i]),
            "last_seen": int(m.last_seen[i]),
            "last_seen_into": int(m.last_seen[j]),
            "detections": list(m.detections[i]),
            "votes": dict(self._gt_votes.get(i, {})),
            "log_odds": float(m.log_odds[i]),
            "hit_evidence": float(m.hit_evidence[i]),
            "sightings": int(m.sightings[i]),
        }
        m.merge(i, j)
        m.flush()
        moved = self._by_landmark.pop(i, [])
        for key in moved:
            self.assignment[key] = j
        self._by_landmark.setdefault(j, []).extend(moved)
        snap["moved"] = list(moved)
        votes = self._gt_votes.setdefault(j, {})
        for g, c in self._gt_votes.pop(i, {}).items():
            votes[g] = votes.get(g, 0) + c
        return snap

    def _unmerge(self, snap: dict[str, object]) -> None:
        """Undo :meth:`_provisional_merge`: ``i`` is a landmark again with the statistics it
        had, ``j`` loses them; the detections ``i`` had point at ``i`` again. What ``j``
        gathered since stays with ``j``."""
        m = self.map
        i, j = int(snap["id"]), int(snap["into"])  # type: ignore[call-overload]
        Lam = np.asarray(snap["Lambda"])
        m.Lambda[j] -= Lam
        m.a[j] -= np.asarray(snap["a"]) - m.a0
        m.n[j] -= float(snap["n"])  # type: ignore[arg-type]
        m.log_odds[j] -= float(snap["hit_evidence"])  # type: ignore[arg-type]
        m.hit_evidence[j] -= float(snap["hit_evidence"])  # type: ignore[arg-type]
        m.sightings[j] -= int(snap["sightings"])  # type: ignore[call-overload]
        gone = set(snap["detections"])  # type: ignore[call-overload]
        m.detections[j] = [d for d in m.detections[j] if d not in gone]
        m.cov[j] = np.linalg.inv(m.Lambda[j])
        m.eta[j] = m.Lambda[j] @ m.mean[j]
        p = self.backend.landmark(i)
        m.Lambda[i] = Lam
        m.cov[i] = np.linalg.inv(Lam)
        m.mean[i] = p
        m.eta[i] = Lam @ p
        m.a[i] = np.asarray(snap["a"])
        m.n[i] = float(snap["n"])  # type: ignore[arg-type]
        m.log_odds[i] = float(snap["log_odds"])  # type: ignore[arg-type]
        m.hit_evidence[i] = float(snap["hit_evidence"])  # type: ignore[arg-type]
        m.sightings[i] = int(snap["sightings"])  # type: ignore[call-overload]
        m.status[i] = int(snap["status"])  # type: ignore[call-overload]
        m.last_seen[i] = int(snap["last_seen"])  # type: ignore[call-overload]
        m.detections[i] = list(snap["detections"])  # type: ignore[call-overload]
        if m.status[i] == TENTATIVE:
            m._tentative.add(i)  # the map's own bookkeeping of tentative landmarks
        m.index.set(i, p)
        moved = list(snap["moved"])  # type: ignore[call-overload]
        keys = set(moved)
        for key in moved:
            self.assignment[key] = i
        self._by_landmark[i] = moved
        self._by_landmark[j] = [k for k in self._by_landmark.get(j, []) if k not in keys]
        votes_i = dict(snap["votes"])  # type: ignore[call-overload]
        votes_j = self._gt_votes.setdefault(j, {})
        for g, c in votes_i.items():
            votes_j[g] = votes_j.get(g, 0) - c
        self._gt_votes[i] = votes_i

    def _review_closures(
        self,
        frame: int,
        T: np.ndarray,
        records: Sequence[AssociationRecord],
        changed: set[int],
    ) -> list[int]:
        """Reinforce or reject the closures on probation (docs/loop-closure.md "Reversible").
        Evidence per frame (negative information): each old landmark that the corrected
        pose ``T`` predicts well inside the sensor's view (80 % of its range) is a hit when a
        detection of the frame is associated with it and a miss otherwise; the old landmarks
        are those the search matched against, but the closure's own pairs. A closure is
        rejected when, after ``probation_min_detections`` hits and misses, the hits are
        fewer than ``reject_fraction`` of them, or when the back-end pulls its pairs apart
        (the median whitened identity residual beyond ``identity_kernel``); it is reinforced
        after ``probation_frames`` frames otherwise, and its pairs are merged in the
        back-end. A rejection removes the identity factors, takes the front-end merges back
        (:meth:`_unmerge`) and the correction off the estimate (:meth:`_shift` with
        ``-xi``). Returns the landmarks made active again."""
        if not self._probation:
            return []
        lc = self.config.loop_closure
        m = self.map
        seen_now = {
            rec.landmark
            for rec in records
            if rec.decision is Decision.EXISTING and rec.landmark is not None
        }
        R, t = T[:3, :3], T[:3, 3]
        restored: list[int] = []
        for pb in list(self._probation):
            if frame == pb.frame:
                continue
            ids = np.flatnonzero(pb.old & (m.status[: len(pb.old)] != DISCARDED))
            if len(ids) and records:
                p_body = (m.mean[ids] - t) @ R
                rng = np.linalg.norm(p_body, axis=1)
                if self.sensor is not None:
                    vis = self.sensor.visible(p_body) & (rng <= 0.8 * self.sensor.max_range)
                else:
                    vis = rng <= 0.8 * self._max_range_seen
                expected = ids[vis]
                hit = int(np.isin(expected, np.fromiter(seen_now, dtype=np.int64)).sum())
                pb.hits += hit
                pb.misses += len(expected) - hit
            live = [h for h in pb.handles if self.backend.has_factor(h)]
            res = [self.backend.identity_residual(h) for h in live]
            med = float(np.median(res)) if res else 0.0
            seen = pb.hits + pb.misses
            info = {"hits": pb.hits, "misses": pb.misses, "residual_median": med}
            reason = None
            if res and med > lc.identity_kernel:
                reason = "the back-end pulls the pairs apart"
            elif seen >= lc.probation_min_detections and pb.hits < lc.reject_fraction * seen:
                reason = "the old landmarks the correction predicts are not seen"
            if reason is not None:
                restored += self._reject(pb, frame, reason, info, changed)
            elif frame - pb.frame >= lc.probation_frames:
                for i, j in pb.pairs:
                    if self.backend.has_landmark(i) and m.is_active(j):
                        self.backend.merge_landmark(i, j)
                self._probation.remove(pb)
                self.loop_closures[pb.number]["status"] = "reinforced"
                self.closure_events.append(
                    {"frame": frame, "closure": pb.number, "event": "reinforced", **info}
                )
        return restored

    def _reject(
        self,
        pb: _Probation,
        frame: int,
        reason: str,
        info: dict[str, object],
        changed: set[int],
    ) -> list[int]:
        """Take a closure on probation back (:meth:`_review_closures`)."""
        m = self.map
        self.backend.update()
        for h in pb.handles:
            if self.backend.has_factor(h):
                self.backend.remove_factor(h)
        restored = []
        for snap in pb.snaps:
            i, j = int(snap["id"]), int(snap["into"])  # type: ignore[call-overload]
            if m.is_active(j) and self.backend.has_landmark(i):
                self._unmerge(snap)
                restored.append(i)
                changed.update((i, j))
        m.refresh_max_eig()
        old_ids = np.flatnonzero(pb.old)
        poses, positions, moving = self._shift(-pb.xi, pb.p_a, pb.p_s, pb.t_a, old_ids)
        self.backend.reinitialize(poses, positions)
        changed.update(moving.tolist())
        self._T_prev = self.backend.pose(self.frames[-1])
        self._P_prev = None
        self._revisit_due = True
        self._probation.remove(pb)
        self.counts["loop_closures_rejected"] += 1
        self.loop_closures[pb.number]["status"] = "rejected"
        self.closure_events.append(
            {"frame": frame, "closure": pb.number, "event": "rejected", "reason": reason, **info}
        )
        return restored
