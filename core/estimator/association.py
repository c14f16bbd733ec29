"""The estimator's front-end per frame (DESIGN.md §2): the detections in the world frame,
the joint gate, and each decision's birth or closed-form update and semantic factor."""

from __future__ import annotations

import math

import numpy as np

from ..gating import GateResult, joint_gate, joint_gate_batch
from ..noise_calibration import STATED
from ..relative_uncertainty import gate_inflation
from ..strategies import DetectionInput, FrameContext, Hypotheses
from ..types import AssociationRecord, BackendMode, Candidate, Decision, Frame
from .errors import EstimatorError


class _AssociationMixin:
    """Prepare, gate and apply one frame's associations (DESIGN.md §2.1-§2.8). It works on the state
    :class:`~.estimator.Estimator` sets up; it is not used on its own."""

    # ------------------------------------------------------------------ gate
    def _gate(self, det: DetectionInput, exclude: set[int], only: int | None = None) -> GateResult:
        """The gated candidates of ``det`` (computed for the whole frame in
        :meth:`_gate_frame`), without the landmarks in ``exclude``; with ``only``, that
        landmark's terms without the thresholds (the oracle)."""
        m = self.map
        if only is not None:
            idx = np.array([only], dtype=np.int64)
            return joint_gate(
                det.zw, det.Rw, det.s, m.mean, m.cov, m.a, idx, np.inf, 0.0, self.confusion
            )
        g = self._frame_gates[det.slot]
        if exclude and len(g.indices):
            keep = ~np.isin(g.indices, np.fromiter(exclude, dtype=np.int64))
            g = GateResult(g.indices[keep], g.d2[keep], g.log_geometric[keep], g.semantic[keep])
        return g

    def _gate_frame(self, dets: list[DetectionInput]) -> list[GateResult]:
        """Joint gate (DESIGN.md §2.1) of every detection of the frame in one vectorised pass:
        a ball query on the spatial index, then the exact Mahalanobis and semantic tests."""
        m = self.map
        if not dets:
            return []
        if m.index.rebuilds != self._index_rebuilds:
            m.refresh_max_eig()
            self._index_rebuilds = m.index.rebuilds
        zw = np.array([d.zw for d in dets])
        Rw = np.array([d.Rw for d in dets])
        s = np.array([d.s for d in dets])
        lam = np.linalg.eigvalsh(Rw)[:, -1]
        radii = np.sqrt(self.d2_max * (m.max_covariance_eig + lam))
        covs = m.cov
        if self._relative_gate and self._T_gate is not None:
            covs, radii = self._relative_gate_covs(zw, radii)
        cands = m.index.query_ball_many(zw, radii)
        return joint_gate_batch(
            zw,
            Rw,
            s,
            cands,
            m.mean,
            covs,
            m.a,
            self.d2_max,
            self.config.frontend.semantic_gate,
            self.confusion,
        )

    def _relative_gate_covs(
        self, zw: np.ndarray, radii: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``frontend.relative_pose_uncertainty`` (:mod:`.relative_uncertainty`): the landmark
        covariances for the gate with ``J P_rel J^T`` added, ``P_rel`` the odometry's
        uncertainty since each landmark was last seen, and the query radii widened by the
        largest such term among the landmarks that can reach a detection."""
        m, T = self.map, self._T_gate
        assert self._odo_track is not None and T is not None
        ids = m.active_ids()
        if not len(ids):
            return m.cov, radii
        extra = gate_inflation(m.mean[ids], T, self._odo_track.relative_body(m.last_seen[ids], T))
        lam = np.linalg.eigvalsh(extra)[:, -1]
        covs = m.cov.copy()
        covs[ids] += extra
        # landmark j can pass detection i only if |zw_i - mu_j|^2 <= d2_max * (the largest
        # eigenvalues of Sigma_j, Rw_i and extra_j): radii already hold the first two
        d2 = np.sum((zw[:, None, :] - m.mean[ids][None]) ** 2, axis=2)
        reach = d2 <= self.d2_max * (m.max_covariance_eig + lam[None]) + radii[:, None] ** 2
        widen = np.where(reach, lam[None], 0.0).max(axis=1)
        return covs, np.sqrt(radii**2 + self.d2_max * widen)

    def frame_context(self, frame: int) -> FrameContext:
        """What a strategy sees of the map for ``frame`` (after :meth:`_gate_frame`)."""
        return FrameContext(
            frame=frame,
            gate=self._gate,
            counts=self.map.n,
            means=self.map.mean,
            covs=self.map.cov,
            gt_to_landmark=self.gt_to_landmark,
            log_new_likelihood=self.log_new,
        )

    def _prepare(
        self, frame: Frame, T: np.ndarray, P: np.ndarray | None = None
    ) -> list[DetectionInput]:
        """Detections in the world frame: ``zw = T z``, ``Rw = R_wb R R_wb^T + pose_inflation``
        (DESIGN.md §2), plus ``J P J^T`` with ``J = R_wb [-[z]x, I]`` (the Jacobian of ``T z``
        in GTSAM's (rotation, translation) tangent) when the pose covariance ``P`` is given
        (``frontend.pose_uncertainty``)."""
        if not frame.detections:
            return []
        R_wb, t = T[:3, :3], T[:3, 3]
        for i, d in enumerate(frame.detections):
            if d.class_probs.shape[0] != self.K:
                raise EstimatorError(
                    f"frame {frame.index} detection {i}: class_probs has "
                    f"{d.class_probs.shape[0]} entries, the data set has {self.K} classes"
                )
        z = np.array([d.position for d in frame.detections])
        R = np.array([d.covariance for d in frame.detections])
        zw = z @ R_wb.T + t
        Rw = R_wb @ R @ R_wb.T + self.config.frontend.pose_inflation * np.eye(3)
        if P is not None:
            J = np.zeros((len(z), 3, 6))
            J[:, 0, 1], J[:, 0, 2] = z[:, 2], -z[:, 1]  # -[z]x
            J[:, 1, 0], J[:, 1, 2] = -z[:, 2], z[:, 0]
            J[:, 2, 0], J[:, 2, 1] = z[:, 1], -z[:, 0]
            J[:, :, 3:] = np.eye(3)
            J = R_wb @ J
            Rw = Rw + J @ P @ J.transpose(0, 2, 1)
        Rw_inv = np.linalg.inv(Rw)
        range2 = np.einsum("ij,ij->i", z, z).tolist()
        self._det_scales = list(zip(range2, np.trace(R, axis1=1, axis2=2).tolist(), strict=True))
        self._max_range_seen = max(self._max_range_seen, float(np.linalg.norm(z, axis=1).max()))
        if self._existence:
            if self.sensor is None:
                self._observed_sensor.add(z)
            self._height_band.add(zw[:, 2], Rw[:, 2, 2])
        return [
            DetectionInput(
                index=i if d.source_index is None else d.source_index,
                slot=i,
                z=z[i],
                R=R[i],
                zw=zw[i],
                Rw=Rw[i],
                Rw_inv=Rw_inv[i],
                s=d.class_probs,
                gt_landmark=d.gt_landmark,
                has_gt=d.has_gt,
            )
            for i, d in enumerate(frame.detections)
        ]

    def _decouple(self, h: Hypotheses, j: int) -> bool:
        mode = self.config.backend.mode
        if mode is BackendMode.COUPLED:
            return False
        if mode is BackendMode.DECOUPLED:
            return True
        return bool(
            h.ambiguous
            or h.tempered
            or self.map.n[j] < self.config.backend.min_observations_to_couple
        )

    def _apply(self, frame: int, h: Hypotheses, changed: set[int]) -> AssociationRecord:
        """Birth or closed-form update (DESIGN.md §2.6) and the semantic factor (§3) of one
        decision; returns its record (§2.8). Per-detection work on plain lists: numpy's
        per-call overhead dominates at a handful of candidates."""
        det = h.det
        cfg = self.config
        pred_class = int(np.argmax(det.s))
        if h.reject:
            self.assignment[(frame, det.index)] = None
            if self._existence:
                self.sensor_stats.add_clutter(np.array([pred_class]))
            return self._record(frame, h, Decision.REJECTED, None)
        if self._existence:
            self._pred_class[(frame, det.index)] = pred_class
        weights = h.weights.tolist()
        cand = h.cand.tolist()
        k_dom = max(range(len(weights)), key=weights.__getitem__)  # the first largest
        floor = cfg.backend.null_weight_floor
        new_w = weights[-1]
        if k_dom == len(cand):  # "new" wins
            l0 = self.sensor_stats.birth_log_odds() if self._existence else 0.0
            j = self.map.birth(det.zw, det.Rw, det.s, frame, det.index, l0)
            self.counts["births"] += 1
            self._born_since_search = True
            if self._oracle and det.gt_landmark is not None:
                self.gt_to_landmark[det.gt_landmark] = j
            self.backend.add_landmark(j, det.zw)
            components = [(j, max(new_w, floor))]
            null_w = floor
            decision = Decision.NEW
        else:
            j = cand[k_dom]
            acc = self._assoc_nis["stated" if self._scales is STATED else "calibrated"]
            acc[0] += float(h.d2[k_dom])
            acc[1] += 1
            if not self._revisit_due and self._drifted_since(j, det):
                self._revisit_due = True
            w_min = cfg.frontend.min_component_weight
            kept = [k for k in range(len(cand)) if weights[k] >= w_min]
            log_lik = h.log_lik.tolist() if self._existence else None
            if self.strategy.soft_update:
                for k in kept:
                    lm = cand[k]
                    self.map.update(
                        lm,
                        det.zw,
                        det.Rw_inv,
                        det.s,
                        weights[k],
                        frame,
                        det.index,
                        None if log_lik is None else log_lik[k],
                        pred_class,
                    )
                    changed.add(lm)
            else:
                self.map.update(
                    j,
                    det.zw,
                    det.Rw_inv,
                    det.s,
                    1.0,
                    frame,
                    det.index,
                    None if log_lik is None else log_lik[k_dom],
                    pred_class,
                )
            components = [(j, weights[k_dom])]
            if self.strategy.mixture_factor:
                components += [(cand[k], weights[k]) for k in kept if k != k_dom]
            null_w = max(new_w, floor)
            decision = Decision.EXISTING
        changed.add(j)
        self.backend.add_semantic_factor(
            frame,
            det.index,
            det.z,
            det.R,
            components,
            null_w if self.strategy.null_component else None,
            self._decouple(h, j),
        )
        self.assignment[(frame, det.index)] = j
        self._by_landmark.setdefault(j, []).append((frame, det.index))
        if det.gt_landmark is not None:
            votes = self._gt_votes.setdefault(j, {})
            votes[det.gt_landmark] = votes.get(det.gt_landmark, 0) + 1
        if h.ambiguous:
            self.counts["ambiguous"] += 1
        if h.tempered:
            self.counts["tempered"] += 1
        return self._record(frame, h, decision, j)

    def _record(
        self, frame: int, h: Hypotheses, decision: Decision, landmark: int | None
    ) -> AssociationRecord:
        prior = np.exp(h.log_prior).tolist()
        post = h.posterior.tolist()
        weights = h.weights.tolist()
        # map() stops at the (C,) arrays; the (C + 1,) ones end with "new", appended below
        cands = list(
            map(
                Candidate,
                h.cand.tolist(),
                h.d2.tolist(),
                prior,
                h.log_geo.tolist(),
                h.log_sem.tolist(),
                post,
                weights,
            )
        )
        cands.append(
            Candidate(
                None,  # landmark
                math.nan,  # d2
                prior[-1],
                float(h.log_lik[-1]) + self._log_K,  # log_geometric: G0's density
                -self._log_K,  # log_semantic: the uniform class likelihood
                post[-1],
                weights[-1],
            )
        )
        return AssociationRecord(
            frame=frame,
            index=h.det.index,
            decision=decision,
            landmark=landmark,
            candidates=tuple(cands),
            entropy=h.entropy,
            ambiguous=h.ambiguous,
            tempered=h.tempered,
            alpha_t=h.alpha_t,
            position_world=h.det.zw,
            gt_landmark=h.det.gt_landmark,
            has_gt=h.det.has_gt,
        )
