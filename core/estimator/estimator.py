"""The :class:`Estimator` itself: its state, the per-frame step (predict, prepare, associate,
confirm, merge, update the back-end) and the final result (DESIGN.md §2, §3; the package
docstring says what a step does). Association, merging, confirmation, loop closure and noise
calibration are its mixins, one module each."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import numpy as np

from ..backend import Backend
from ..closure_consistency import DriftTrack
from ..config import CalibrationMode, Config, Strategy
from ..crp import log_new_likelihood
from ..existence import (
    ConfirmationRule,
    ExistencePriors,
    HeightBand,
    ObservedSensor,
    SensorStatistics,
    logit,
)
from ..gating import GateResult, gate_threshold
from ..landmarks import CONFIRMED, LandmarkMap
from ..noise_calibration import STATED, NoiseCalibration, NoiseScales
from ..relative_uncertainty import OdometryCovarianceTrack
from ..strategies import DetectionInput, make_strategy
from ..types import Frame, LandmarkState, RunSummary, SensorModel, StepResult, Timings
from .association import _AssociationMixin
from .calibration import _CalibrationMixin
from .closure import _ClosureMixin, _Probation
from .confirmation import _ConfirmationMixin
from .errors import EstimatorError
from .merge import _MergeMixin


class Estimator(
    _AssociationMixin, _ConfirmationMixin, _MergeMixin, _ClosureMixin, _CalibrationMixin
):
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
