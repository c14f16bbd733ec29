"""The online estimator: ``Estimator.step(frame) -> StepResult`` (DESIGN.md §2, §3; STYLE.md).

Per frame: predict the pose from odometry, prepare the detections in the world frame, let the
strategy score every detection's hypotheses through the joint gate, resolve per-frame
exclusivity, apply births and closed-form updates to the semantic Gaussians, add one
max-mixture semantic factor per detection to iSAM2, run the confirmation rule, update the
back-end, and let the front-end means of the landmarks near the robot follow the back-end.
No I/O happens here.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterable, Sequence

import numpy as np

from .backend import Backend
from .closure_consistency import ClosureAssessment, DriftTrack, Outcome, assess_closure
from .config import CalibrationMode, Config, Strategy
from .crp import log_new_likelihood
from .existence import (
    ConfirmationRule,
    ExistencePriors,
    HeightBand,
    ObservedSensor,
    SensorStatistics,
    logit,
    visible_volume,
)
from .gating import GateResult, gate_threshold, joint_gate, joint_gate_batch
from .landmarks import CONFIRMED, DISCARDED, TENTATIVE, LandmarkMap
from .noise_calibration import (
    STATED,
    NoiseCalibration,
    NoiseScales,
    ReobservationCollector,
    fit_scales,
    push_frame,
)
from .relative_uncertainty import OdometryCovarianceTrack, gate_inflation
from .strategies import DetectionInput, FrameContext, Hypotheses, make_strategy
from .types import (
    AssociationRecord,
    BackendMode,
    Candidate,
    Decision,
    Detection,
    ExistenceStatistics,
    ExistenceUpdate,
    Frame,
    LandmarkState,
    LandmarkStatus,
    Odometry,
    RunSummary,
    SensorModel,
    StepResult,
    Timings,
)

OBSERVED_FOV_FLOOR_DEG = 60.0
"""Smallest horizontal field of view (deg) of the clutter volume without sensor metadata."""


class EstimatorError(ValueError):
    """A frame the estimator cannot take (out of order, wrong number of classes)."""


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


class Estimator:
    """BPDA-GMM (or a baseline of DESIGN.md §4) over a stream of frames."""

    def __init__(
        self,
        config: Config,
        class_names: Sequence[str],
        sensor: SensorModel | None = None,
    ) -> None:
        self.config = config
        self.class_names = tuple(class_names)
        self.K = len(self.class_names)
        if self.K == 0:
            raise EstimatorError("a data set needs at least one class name")
        self.sensor = sensor
        fe = config.frontend
        lm = config.landmarks
        self._existence = lm.rule is ConfirmationRule.EXISTENCE
        self.map = LandmarkMap(
            self.K,
            fe.a0,
            lm.min_observations,
            lm.tentative_timeout,
            lm.confirm_probability,
            rule=lm.rule,
            log_odds_confirm=logit(lm.p_confirm),
            log_odds_discard=logit(lm.p_discard),
            min_sightings=lm.min_sightings,
            max_hit_llr=math.inf if lm.max_hit_llr is None else lm.max_hit_llr,
        )
        # existence (docs/design-existence.md): the run's sensor statistics, the field of view
        # seen when the data give none, the height band of the clutter volume
        self.sensor_stats = SensorStatistics(
            self.K,
            ExistencePriors(
                pd_mean=lm.pd_prior_mean,
                pd_strength=lm.pd_prior_strength,
                pd_class_strength=lm.pd_class_strength,
                clutter_rate=lm.clutter_prior_rate,
                birth_rate=lm.birth_prior_rate,
                rate_frames=lm.rate_prior_frames,
                class_strength=lm.clutter_class_strength,
            ),
        )
        self._observed_sensor = ObservedSensor()
        self._height_band = HeightBand()
        self._pred_class: dict[tuple[int, int], int] = {}
        self.backend = Backend.from_config(config.backend)
        self.strategy = make_strategy(config)
        self.d2_max = gate_threshold(fe.gate_probability)
        self.log_new = log_new_likelihood(fe.sigma_new, self.K)
        self._log_K = float(np.log(self.K))
        self.confusion = None if fe.confusion is None else np.asarray(fe.confusion, dtype=float)
        if self.confusion is not None and self.confusion.shape != (self.K, self.K):
            raise EstimatorError(
                f"frontend.confusion: expected {self.K}x{self.K}, got {self.confusion.shape}"
            )
        self._oracle = config.strategy is Strategy.ORACLE
        self.gt_to_landmark: dict[int, int] = {}
        self._last_frame: int | None = None
        self._T_prev: np.ndarray | None = None
        self._max_range_seen = 0.0
        self._index_rebuilds = 0
        self.frames: list[int] = []
        self.stamps: list[float] = []
        self.online: list[np.ndarray] = []
        self.frontend_ms: list[float] = []
        self.backend_ms: list[float] = []
        self.skipped = 0
        self.assignment: dict[tuple[int, int], int | None] = {}
        self._by_landmark: dict[int, list[tuple[int, int]]] = {}
        self._traj = np.zeros((0, 4, 4))  # poses as reported at the last update
        self._traj_tail: list[np.ndarray] = []  # poses reported since (predictions)
        self._last_update = -1  # frame of the last back-end update
        self._revisit_due = False  # this frame re-observed a landmark after a long absence
        # accumulated odometry variance (translation, rotation) up to each frame (_drifted_since)
        self._drift_now = (0.0, 0.0)
        self._drift_at: dict[int, tuple[float, float]] = {}
        self._revisit_ratio = float(config.backend.update_on_revisit)
        self._det_scales: list[tuple[float, float]] = []  # per detection: |z|^2, trace R
        self._P_prev: np.ndarray | None = None  # predicted covariance of a pending pose
        self._t_start: float | None = None
        self._frame_gates: list[GateResult] = []
        self.counts = {
            "ambiguous": 0,
            "tempered": 0,
            "births": 0,
            "discarded": 0,
            "merged": 0,
            "loop_closures": 0,
            "loop_closures_rejected": 0,
        }
        self._path: list[float] = []  # odometry path length (m) up to each processed frame
        self._born_since_search = False  # a landmark was born since the last revisit search
        self._rng = np.random.default_rng(config.seed)
        self.loop_closures: list[dict[str, object]] = []  # accepted closures
        self.closure_candidates: list[dict[str, object]] = []  # every candidate, judged
        self.closure_events: list[dict[str, object]] = []  # accepted, reinforced, rejected
        self._probation: list[_Probation] = []
        self._lc_old_set = np.zeros(0, dtype=bool)
        self._lc_searches = 0
        self._lc_candidate: tuple[float, np.ndarray] | None = None  # (path, transform)
        # the odometry covariance in metres and radians, accumulated (loop-closure plausibility)
        self._drift_track = DriftTrack()
        # diagnostics only (never used in a decision): ground-truth votes per landmark
        self._gt_votes: dict[int, dict[int, int]] = {}
        # frontend.relative_pose_uncertainty, or the calibrated relative gate (_switch)
        self._relative_gate = bool(fe.relative_pose_uncertainty)
        self._gate_scale = float(fe.relative_pose_scale)
        self._steps: list[tuple[int, np.ndarray, np.ndarray | None]] | None = None
        if config.calibration.mode is CalibrationMode.AUTO and config.calibration.relative_gate:
            self._steps = []  # (frame, predicted pose, stated step covariance) for a rebuild
        self._odo_track = (
            OdometryCovarianceTrack() if self._relative_gate or self._steps is not None else None
        )
        self._T_gate: np.ndarray | None = None  # the predicted pose of the frame being gated
        # noise calibration (DESIGN.md §2.9; :meth:`_calibrate_online`)
        cal = config.calibration
        self._collector = self._new_collector()
        self._scales: NoiseScales = STATED  # the model in use, relative to the stated one
        self._online_calibration = cal.mode is CalibrationMode.AUTO
        self._next_fit = cal.min_pairs  # links that trigger the next fit
        self._last_fit: NoiseCalibration | None = None
        self._fits: list[dict[str, object]] = []
        self._switch_frame: int | None = None
        self._first_pass: NoiseCalibration | None = None
        self._final_fit: NoiseCalibration | None = None
        self._assoc_nis = {"stated": [0.0, 0], "calibrated": [0.0, 0]}  # sum of D2, count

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

    # ------------------------------------------------------------------ step
    def step(self, frame: Frame) -> StepResult:
        """Process one frame and report what changed (DESIGN.md §2-§3)."""
        if self._t_start is None:
            self._t_start = time.perf_counter()
        if self._last_frame is not None and frame.index <= self._last_frame:
            raise EstimatorError(
                f"frame {frame.index} after frame {self._last_frame}: frames must increase"
            )
        t0 = time.perf_counter()
        first = self._T_prev is None
        n_cand, n_events = len(self.closure_candidates), len(self.closure_events)
        stated_Q = frame.odometry.covariance
        frame = self._calibrate_online(frame)
        lc_changed, lc_removed = (set(), []) if first else self._revisit(frame.index)
        T_pred = frame.odometry.T_prev_curr if first else self._T_prev @ frame.odometry.T_prev_curr
        self.backend.add_pose(frame.index, T_pred, None if first else frame.odometry)
        Q = frame.odometry.covariance
        dt, dr = (0.0, 0.0) if first else (float(np.trace(Q[3:, 3:])), float(np.trace(Q[:3, :3])))
        ct, cr = self._drift_now
        self._drift_now = (ct + dt, cr + dr)
        self._drift_at[frame.index] = self._drift_now
        self._drift_track.push(
            frame.index, T_pred, None if first else self._metric_scale() * frame.odometry.covariance
        )
        if self._odo_track is not None:
            Q = None if first else self._gate_scale * frame.odometry.covariance
            self._odo_track.push(frame.index, T_pred, Q)
            self._T_gate = T_pred
            if self._steps is not None:
                self._steps.append((frame.index, T_pred, None if first else stated_Q))

        P_pred = None
        needs_P = getattr(self.strategy, "needs_pose_covariance", False)
        if first:  # X(0)'s prior, what iSAM2's marginal would give before any update
            be = self.config.backend
            self._P_prev = np.diag([be.prior_sigma_rot**2] * 3 + [be.prior_sigma_trans**2] * 3)
        elif needs_P or self.config.frontend.pose_uncertainty:
            P_pred = self._predicted_covariance(frame)
        dets = self._prepare(
            frame, T_pred, P_pred if self.config.frontend.pose_uncertainty else None
        )
        self._frame_gates = self._gate_frame(dets)
        ctx = self.frame_context(frame.index)
        if needs_P and not first:
            ctx = dataclasses.replace(ctx, T_world_body=T_pred, pose_covariance=P_pred)
        hyps = self.strategy.associate(ctx, dets)
        changed: set[int] = set(lc_changed)
        records = [self._apply(frame.index, h, changed) for h in hyps]
        self.map.flush()
        doomed = self._confirm(frame.index, T_pred, changed)
        merged = self._merge(changed)
        removed, rejected = self._expire(frame.index, T_pred, doomed)
        existence, statistics = self._existence_changes(removed)
        removed = lc_removed + merged + removed
        restored = self._review_closures(frame.index, T_pred, records, changed)
        if restored:
            removed = [j for j in removed if j not in set(restored)]
        t1 = time.perf_counter()

        if self._update_due(frame.index):
            changed_frames, changed_poses, T_cur = self._update_backend(frame.index, changed)
        else:  # the odometry prediction stands until the next update (DESIGN.md §3)
            T_cur = T_pred
            self._traj_tail.append(T_pred)
            changed_frames = np.array([frame.index], dtype=np.int64)
            changed_poses = T_pred[None]
        t2 = time.perf_counter()

        self._T_prev = T_cur
        self._last_frame = frame.index
        step_m = 0.0 if first else float(np.linalg.norm(frame.odometry.T_prev_curr[:3, 3]))
        self._path.append((self._path[-1] if self._path else 0.0) + step_m)
        self.frames.append(frame.index)
        self.stamps.append(frame.stamp)
        self.online.append(T_cur)
        fe_ms, be_ms = 1e3 * (t1 - t0), 1e3 * (t2 - t1)
        self.frontend_ms.append(fe_ms)
        self.backend_ms.append(be_ms)
        self.skipped += frame.skipped_detections
        changed -= set(removed)
        return StepResult(
            frame=frame.index,
            stamp=frame.stamp,
            T_world_body=T_cur,
            associations=tuple(records),
            landmarks_changed=tuple(self.map.state(j) for j in sorted(changed)),
            landmarks_removed=tuple(removed),
            changed_frames=changed_frames,
            changed_poses=changed_poses,
            timings=Timings(fe_ms, be_ms),
            skipped_detections=frame.skipped_detections,
            backend_recoveries=self.backend.recoveries,
            rejected=tuple(rejected),
            existence=existence,
            sensor_statistics=statistics,
            loop_closures=tuple(
                [{"kind": "candidate", **c} for c in self.closure_candidates[n_cand:]]
                + [{"kind": "event", **e} for e in self.closure_events[n_events:]]
            ),
        )

    def _existence_changes(
        self, removed: Sequence[int]
    ) -> tuple[tuple[ExistenceUpdate, ...], ExistenceStatistics | None]:
        """The step's existence changes and the statistics learned so far, for the step's
        result (docs/design-existence.md; nothing under ``landmarks.rule = count``). A
        landmark that fell to ``p_discard`` but was merged before the discard is reported as
        tentative."""
        if not self._existence:
            return (), None
        updates = self.map.take_existence_updates()
        gone = set(removed)
        updates = [
            u._replace(status=LandmarkStatus.TENTATIVE)
            if u.status is LandmarkStatus.DISCARDED and u.landmark not in gone
            else u
            for u in updates
        ]
        st = self.sensor_stats
        return tuple(updates), ExistenceStatistics(
            st.p_detect_global(),
            st.p_detect(),
            st.clutter_rate(),
            st.birth_rate(),
            st.birth_log_odds(),
        )

    # ------------------------------------------------------------------ noise calibration
    def _new_collector(self) -> ReobservationCollector:
        cal = self.config.calibration
        return ReobservationCollector(
            max_frames=cal.max_frames,
            max_travel=cal.max_travel,
            radius=cal.radius,
            radius_factor=cal.radius_factor,
            warmup_frames=cal.warmup_frames,
            semantic_gate=self.config.frontend.semantic_gate,
        )

    def _fit(
        self, collector: ReobservationCollector, frame: int | None, final: bool = False
    ) -> NoiseCalibration:
        """Fit the scales to ``collector``'s links and track pairs and, with
        ``calibration.landmark_pairs``, to long pairs through the confirmed landmarks'
        associations (:meth:`ReobservationCollector.landmark_pairs`)."""
        cal = self.config.calibration
        extra = None
        if cal.landmark_pairs and collector is self._collector:
            status = self.map.status
            groups = [
                keys
                for j, keys in self._by_landmark.items()
                if j < self.map.size and status[j] == CONFIRMED and len(keys) >= 2
            ]
            extra = collector.landmark_pairs(groups, cal.pairs_per_landmark, cal.max_pair_travel)
        return fit_scales(
            collector.terms(extra, cal.max_links),
            min_pairs=cal.min_pairs,
            max_log_se=cal.max_log_se,
            prior_log_sd=cal.prior_log_sd,
            odometry_z=cal.final_odometry_z if final else cal.odometry_z,
            min_odometry_share=cal.min_odometry_share,
            max_links=cal.max_links,
            max_horizon_growth=cal.max_horizon_growth,
            min_horizon_pairs=cal.min_horizon_pairs,
            frame=frame,
        )

    def _calibrate_online(self, frame: Frame) -> Frame:
        """DESIGN.md §2.9, online: every frame's stated data go to the re-observation
        collector; once it holds ``calibration.min_pairs`` links (and again whenever they have
        grown by ``refit_growth``) the scales are fitted, and a fit that changes the model in
        use by more than ``switch_tolerance`` switches to it (:meth:`_switch`). Returns the
        frame with the model in use applied to its covariances: the gates, the closed-form
        updates and the new factors of this and later frames use it."""
        push_frame(self._collector, frame)
        cal = self.config.calibration
        if self._online_calibration and self._collector.num_links >= self._next_fit:
            res = self._fit(self._collector, frame.index)
            self._next_fit = max(
                self._next_fit + 1, math.ceil(cal.refit_growth * self._collector.num_links)
            )
            use = res.for_use(cal.lower_detections)
            switched = bool(res.calibrated and use.differs(self._scales, cal.switch_tolerance))
            if switched:
                self._switch(self._scales.adopt(use, cal.switch_tolerance), frame.index)
                self._use_relative_gate(res.scales, self._scales)
            self._last_fit = res
            self._fits.append({"frame": frame.index, "switched": switched, **res.as_dict()})
        return self._scaled(frame)

    def _scaled(self, frame: Frame) -> Frame:
        """``frame`` with the covariances of the model in use (the stated ones scaled by
        :attr:`_scales`); the initial pose's covariance is not an odometry step and stays."""
        sc = self._scales
        if sc is STATED or sc.is_identity:
            return frame
        odo = frame.odometry
        if self._T_prev is not None and (sc.rotation != 1.0 or sc.translation != 1.0):
            odo = object.__new__(Odometry)
            odo.__dict__.update(
                T_prev_curr=frame.odometry.T_prev_curr,
                covariance=sc.odometry_covariance(frame.odometry.covariance),
            )
        k = sc.detection
        if k == 1.0:  # the detections keep their stated covariances: no copies
            return frame if odo is frame.odometry else dataclasses.replace(frame, odometry=odo)
        dets = []
        for d in frame.detections:
            nd = object.__new__(Detection)
            nd.__dict__.update(d.__dict__)
            nd.__dict__["covariance"] = d.covariance * k
            dets.append(nd)
        return dataclasses.replace(frame, odometry=odo, detections=tuple(dets))

    def _metric_scale(self) -> float:
        """The factor that turns the odometry covariance in use into metres and radians
        (DESIGN.md §2.9): the calibrated ratio while the calibrated revisit gate is on, else
        ``frontend.relative_pose_scale``. The loop-closure drift (:class:`DriftTrack`) is kept
        in those units, the same the revisit gate uses."""
        if self._relative_gate:
            return self._gate_scale
        return float(self.config.frontend.relative_pose_scale)

    def _use_relative_gate(self, fitted: NoiseScales, use: NoiseScales) -> None:
        """Switch the calibrated revisit gate (:meth:`_apply_relative_gate`); the loop-closure
        drift follows a change of the factor to metres and radians (:meth:`_metric_scale`)."""
        before = self._metric_scale()
        self._apply_relative_gate(fitted, use)
        after = self._metric_scale()
        if after != before:
            self._drift_track.rescale(after / before, after / before)

    def _apply_relative_gate(self, fitted: NoiseScales, use: NoiseScales) -> None:
        """``calibration.relative_gate`` (DESIGN.md §2.9): when the model in use applies a
        detection scale of at most ``relative_gate_below`` as a ratio on the odometry
        (:meth:`NoiseScales.for_use`; docs/calibration.md says why that bound), the
        odometry's covariance in use is expressed relative to the detections' stated one;
        the revisit gate (:mod:`.relative_uncertainty`) then adds the drift since each
        landmark was last seen at the odometry's *fitted* covariance (in metres and radians:
        the in-use one times the ratio), rebuilt over every frame so far."""
        if self._steps is None or self.config.frontend.relative_pose_uncertainty:
            return
        below = self.config.calibration.relative_gate_below
        ratio = fitted.detection if use.detection == 1.0 and fitted.detection <= below else None
        if ratio is None:
            if self._relative_gate:  # a later fit no longer applies the ratio
                self._relative_gate = False
            return
        self._relative_gate = True
        self._gate_scale = ratio
        track = OdometryCovarianceTrack()
        for f, T, Q in self._steps:
            track.push(f, T, None if Q is None else fitted.odometry_covariance(Q))
        self._odo_track = track

    def _switch(self, scales: NoiseScales, frame: int | None, rebuild: bool = True) -> None:
        """Switch the model in use to ``scales`` (DESIGN.md §2.9): the back-end's factors are
        re-weighted (:meth:`Backend.rescale_noise`: the odometry factors get the new
        covariance, the semantic factors the new detection scale, iSAM2 rebuilt at the current
        estimate), the landmarks' closed-form information is scaled by the change of
        ``kappa`` (their covariances follow; exact but for ``pose_inflation``), and the
        accumulated odometry variance of the revisit test follows the new odometry scales.
        ``rebuild=False`` (in :meth:`finish`, right before the final batch iterations) leaves
        the iSAM2 rebuild to the back-end's next use."""
        ratio = scales.relative_to(self._scales)
        if self.frames:
            self.backend.rescale_noise(ratio.odometry_factor(), ratio.detection, rebuild)
            m = self.map
            ids = m.active_ids()
            k = ratio.detection
            if len(ids) and k != 1.0:
                m.Lambda[ids] /= k
                m.eta[ids] /= k
                m.cov[ids] *= k
                m.refresh_max_eig()
            rt, rr = ratio.translation, ratio.rotation
            self._drift_at = {f: (t * rt, r * rr) for f, (t, r) in self._drift_at.items()}
            self._drift_now = (self._drift_now[0] * rt, self._drift_now[1] * rr)
            self._drift_track.rescale(rr, rt)
            if rebuild:
                self._T_prev = self.backend.pose(self.frames[-1])
            self._P_prev = None
            self._revisit_due = True  # this frame's update reports the moved poses
        self._scales = scales
        if self._switch_frame is None:
            self._switch_frame = frame

    def calibrate(self, frames: Iterable[Frame]) -> NoiseCalibration:
        """First-pass calibration (``calibration.first_pass``; DESIGN.md §2.9): fit the scales
        over every frame of a source that can be read twice, before the first :meth:`step`,
        and use them from the first frame on (no online refits then). Returns the fit; when
        the data do not allow one the stated model stays and the result says so."""
        if self.frames:
            raise EstimatorError("calibrate() must come before the first frame")
        if self._t_start is None:
            self._t_start = time.perf_counter()
        collector = self._new_collector()
        last = None
        for f in frames:
            push_frame(collector, f)
            last = f.index
        res = self._fit(collector, last, final=True)
        if res.calibrated:
            use = res.for_use(self.config.calibration.lower_detections)
            self._switch(use, None)
            self._use_relative_gate(res.scales, use)
        self._online_calibration = False
        self._first_pass = res
        self._fits.append({"frame": None, "switched": res.calibrated, **res.as_dict()})
        return res

    def existence_report(self) -> dict[str, object]:
        """The learned sensor statistics and the rule's thresholds (docs/design-existence.md
        §5), for the run summary; ``{"rule": "count"}`` under the old rule."""
        lm = self.config.landmarks
        if not self._existence:
            return {"rule": lm.rule.value}
        sensor = self._visibility_sensor()
        out: dict[str, object] = {
            "rule": lm.rule.value,
            "p_confirm": lm.p_confirm,
            "p_discard": lm.p_discard,
            "visibility": "sensor metadata"
            if self.sensor is not None
            else "observed field of view",
            "max_range": None if sensor is None else sensor.max_range,
            "horizontal_fov_deg": None if sensor is None else sensor.horizontal_fov_deg,
            "height_band": self._height_band.height(),
            "volume": None if sensor is None else self._visible_volume(),
            "tentative_at_end": int(np.sum(self.map.status[: self.map.size] == 0)),
        }
        out.update(self.sensor_stats.summary(self.class_names))
        return out

    def calibration_report(self) -> dict[str, object]:
        """The run's noise calibration and consistency (DESIGN.md §2.9): the model in use,
        the fits made, and a fit over all the run's re-observations with the NIS of the stated
        and the calibrated model (computed for ``mode: off`` too)."""
        final = self._final_fit or self._fit(
            self._collector, self.frames[-1] if self.frames else None, final=True
        )
        nis_assoc = {k: (v[0] / v[1] if v[1] else None) for k, v in self._assoc_nis.items()}
        mode = self.config.calibration.mode
        sc = self._scales
        if mode is CalibrationMode.OFF:
            use = "calibration off: the stated covariances were used"
        elif sc is STATED:
            use = "the stated covariances were used throughout"
        else:
            when = (
                "from the start"
                if self._switch_frame is None
                else f"from frame {self._switch_frame}"
            )
            use = (
                f"calibrated model in use {when} (odometry rotation x{sc.rotation:.3g}, "
                f"translation x{sc.translation:.3g}, detections x{sc.detection:.3g})"
            )
        return {
            "mode": mode.value,
            "first_pass": self._first_pass is not None,
            "in_use": {
                "rotation_scale": sc.rotation,
                "translation_scale": sc.translation,
                "detection_scale": sc.detection,
            },
            "switch_frame": self._switch_frame,
            "fits": list(self._fits),
            "final": final.as_dict(),
            "nis_associations": nis_assoc,
            "summary": f"{use}; data: {' '.join(final.sentences())}",
        }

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

    def _update_due(self, frame: int) -> bool:
        """The back-end update schedule (``backend.update_every``, ``update_on_revisit``
        (:meth:`_drifted_since`),
        ``update_max_pending``): iSAM2 takes the pending factors every ``update_every``
        frames, and at once in a frame that re-observes a landmark after a long absence (a
        revisit, whose correction should reach the next pose prediction) or when many
        factors are pending. Between updates the pose is the odometry prediction from the
        last estimate and the front-end gates against its closed-form means (DESIGN.md §2,
        §3); :meth:`finish` submits whatever is pending before converging."""
        cfg = self.config.backend
        revisit, self._revisit_due = self._revisit_due, False
        return (
            frame - self._last_update >= cfg.update_every
            or revisit
            or self.backend.num_pending() >= cfg.update_max_pending
        )

    def _drifted_since(self, j: int, det: DetectionInput) -> bool:
        """Is re-observing landmark ``j`` with ``det`` a revisit (``backend.update_on_revisit``)?

        The pose's uncertainty relative to ``j`` is what the odometry added since ``j`` was
        last seen: its translation variance plus the rotation variance times the squared range
        of the detection (a heading error moves the landmark's prediction by range x angle),
        summed over the frames in between. The revisit's correction is worth an immediate
        update once that exceeds ``update_on_revisit`` times the detection's own variance
        (trace of ``R``): only then does it move the pose by more than the detection's noise.
        Counted in variance, not frames, the rule holds at any frame rate."""
        ratio = self._revisit_ratio
        if not ratio:
            return False
        t0, r0 = self._drift_at.get(int(self.map.last_seen[j]), self._drift_now)
        t1, r1 = self._drift_now
        range2, trace_R = self._det_scales[det.slot]
        return (t1 - t0) + range2 * (r1 - r0) >= ratio * trace_R

    def _update_backend(
        self, frame: int, changed: set[int]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One iSAM2 update; the front-end means near the robot follow the back-end. Returns
        the frames whose reported pose changed (every pose reported since the last update
        included), their poses, and the current pose."""
        self.backend.update()
        self._last_update = frame
        self._P_prev = None
        T_cur = self.backend.pose(frame)
        changed.update(self._follow(T_cur).tolist())
        frames, T_all = self.backend.trajectory()
        reported = (
            np.concatenate([self._traj, np.asarray(self._traj_tail)])
            if self._traj_tail
            else self._traj
        )
        n_old = len(reported)
        moved = (
            np.flatnonzero(np.max(np.abs(T_all[:n_old] - reported), axis=(1, 2)) > 1e-6)
            if n_old
            else np.zeros(0, dtype=np.int64)
        )
        moved = np.append(moved, np.arange(n_old, len(T_all)))
        self._traj = T_all
        self._traj_tail = []
        return frames[moved], T_all[moved], T_cur

    def _predicted_covariance(self, frame: Frame) -> np.ndarray | None:
        """Marginal covariance of the previous pose from iSAM2, propagated through the
        odometry: ``Ad(T_delta^-1) P Ad^T + Q`` (tangent order rx..tz). When the previous
        pose has not reached iSAM2 yet (the update schedule), its own prediction is
        propagated instead."""
        import gtsam

        P = self._P_prev
        if P is None:
            try:
                P = self.backend.isam.marginalCovariance(gtsam.symbol("x", self._last_frame))
            except (RuntimeError, IndexError):  # GTSAM: the key is not in the Bayes tree
                return None
        Ad = gtsam.Pose3(frame.odometry.T_prev_curr).inverse().AdjointMap()
        self._P_prev = Ad @ P @ Ad.T + frame.odometry.covariance
        return self._P_prev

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
        res = assess_closure(
            src,
            m.mean[src],
            m.cov[src],
            pi[src],
            dst,
            m.mean[dst],
            m.cov[dst],
            pi[dst],
            m.last_seen[dst],
            self._drift_track,
            T_now,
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

    def _visibility_sensor(self) -> SensorModel | None:
        """The sensor that predicts visibility: the data's, else the field of view seen so far
        (:class:`~.existence.ObservedSensor`, docs/design-existence.md §6)."""
        return self.sensor if self.sensor is not None else self._observed_sensor.model()

    def _log_clutter(self) -> np.ndarray:
        """``log kappa`` of a detection by predicted class (K,): the learned clutter rate over
        the visible volume times the class's share (docs/design-existence.md §3, §6)."""
        volume = self._visible_volume()
        st = self.sensor_stats
        return np.log(st.clutter_rate() / volume) + np.log(st.clutter_class_share())

    def _visible_volume(self) -> float:
        """``V`` of docs/design-existence.md §6; with the observed field of view, its horizontal
        angle counts at least ``OBSERVED_FOV_FLOOR_DEG`` (the first detections, all in one
        direction, would otherwise make the volume and so the clutter density degenerate)."""
        sensor = self._visibility_sensor()
        if sensor is None:
            return 1.0
        if self.sensor is None:
            sensor = dataclasses.replace(
                sensor,
                horizontal_fov_deg=max(sensor.horizontal_fov_deg, OBSERVED_FOV_FLOOR_DEG),
            )
        return visible_volume(sensor, self._height_band.height())

    def _confirm(self, frame: int, T: np.ndarray, changed: set[int]) -> list[int]:
        """The confirmation rule of ``landmarks.rule`` (DESIGN.md §2.7 as
        docs/design-existence.md defines it): the existence update of the frame, or the
        soft count (rule = count). Adds the confirmed ids to ``changed`` and returns the ids
        whose existence fell to ``p_discard`` (discarded by :meth:`_expire`)."""
        if not self._existence:
            changed.update(self.map.confirm_ready())
            return []
        self.sensor_stats.add_frame()
        confirmed, doomed = self.map.update_existence(
            frame, T, self._visibility_sensor(), self.sensor_stats, self._log_clutter()
        )
        self.sensor_stats.add_birth(len(confirmed))
        changed.update(confirmed)
        return doomed

    def _expire(
        self, frame: int, T: np.ndarray, doomed: Sequence[int] = ()
    ) -> tuple[list[int], list[tuple[int, int]]]:
        """Discard tentative landmarks: past their timeout (rule = count) or with an existence
        probability at or below ``p_discard`` (docs/design-existence.md §4). Their detections
        are rejected and, with the existence rule, counted as clutter (§5)."""
        m = self.map
        if self._existence:
            expired = [
                j
                for j in doomed
                if m.is_active(j)
                and m.status[j] != CONFIRMED
                and m.log_odds[j] <= m.log_odds_discard
            ]
        else:
            expired = m.age_tentative(frame, T, self.sensor)
        rejected: list[tuple[int, int]] = []
        for j in expired:
            self.backend.remove_landmark(j)
            self.map.discard(j)
            self.counts["discarded"] += 1
            keys = self._by_landmark.pop(j, [])
            for key in keys:
                self.assignment[key] = None
                rejected.append(key)
            if self._existence and keys:
                pc = self._pred_class
                self.sensor_stats.add_clutter(np.array([pc.get(k, 0) for k in keys]))
            if self._oracle:
                for g, lj in list(self.gt_to_landmark.items()):
                    if lj == j:
                        del self.gt_to_landmark[g]
        return expired, rejected

    def _follow(self, T: np.ndarray) -> np.ndarray:
        """Front-end means follow the back-end for the landmarks that can be gated next:
        those within the sensor range (plus a margin) of the current pose (DESIGN.md §3)."""
        rng = self.sensor.max_range if self.sensor is not None else 1.2 * self._max_range_seen
        r = rng + self.config.frontend.follow_radius_margin
        ids = self.map.index.query_ball(T[:3, 3], r)
        if len(ids) == 0:
            return ids
        return self.map.set_means(ids, self.backend.landmarks(ids))

    # ------------------------------------------------------------------ finish
    def finish(self) -> RunSummary:
        """Iterate the back-end to convergence and return the final result (DESIGN.md §3, §6).

        With online calibration, the scales are fitted once more over all the run's
        re-observations first, and a model that differs from the one in use is switched to
        (DESIGN.md §2.9): the converged estimate is the optimum under the best-informed model.
        """
        self._final_fit = None
        if self._online_calibration and self.frames:
            res = self._fit(self._collector, self.frames[-1], final=True)
            cal = self.config.calibration
            use = res.for_use(cal.lower_detections)
            switched = bool(res.calibrated and use.differs(self._scales, cal.switch_tolerance))
            if switched:
                new = self._scales.adopt(use, cal.switch_tolerance)
                self._switch(new, self.frames[-1], rebuild=False)
            self._last_fit = self._final_fit = res
            self._fits.append({"frame": self.frames[-1], "switched": switched, **res.as_dict()})
        self.backend.finalize()
        frames, T_all = self.backend.trajectory()
        conf = self.map.confirmed_ids()
        final_pos = self.backend.landmarks(conf) if len(conf) else np.zeros((0, 3))
        landmarks: list[LandmarkState] = []
        for j, p in zip(conf, final_pos, strict=True):
            st = self.map.state(int(j))
            landmarks.append(
                LandmarkState(
                    id=st.id,
                    mean=p,
                    covariance=st.covariance,
                    class_counts=st.class_counts,
                    count=st.count,
                    status=st.status,
                    created_frame=st.created_frame,
                    last_seen_frame=st.last_seen_frame,
                )
            )
        status = self.map.status
        assoc = tuple(
            (f, i, j if (j is not None and status[j] == CONFIRMED) else None)
            for (f, i), j in self.assignment.items()
        )
        calibration = self.calibration_report()
        runtime = time.perf_counter() - (self._t_start or time.perf_counter())
        return RunSummary(
            frames=np.asarray(frames),
            stamps=np.asarray(self.stamps),
            trajectory=T_all,
            online_trajectory=np.asarray(self.online).reshape(-1, 4, 4),
            landmarks=tuple(landmarks),
            associations=assoc,
            frontend_ms=np.asarray(self.frontend_ms),
            backend_ms=np.asarray(self.backend_ms),
            skipped_detections=self.skipped,
            backend_recoveries=self.backend.recoveries,
            runtime_s=runtime,
            config=self.config.resolved(),
            extra={
                "counts": {**self.counts, "qr_fallbacks": self.backend.qr_fallbacks},
                "strategy": self.strategy.name,
                "loop_closures": list(self.loop_closures),
                "loop_closure_candidates": list(self.closure_candidates),
                "loop_closure_events": list(self.closure_events),
                "loop_closure_searches": self._lc_searches,
                "calibration": calibration,
                "existence": self.existence_report(),
            },
        )
