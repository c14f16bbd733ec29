"""The estimator's noise calibration (DESIGN.md §2.9): the re-observation collector, the
online and first-pass fits, the switch of the model in use and the calibration report."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterable

from ..config import CalibrationMode
from ..landmarks import CONFIRMED
from ..noise_calibration import (
    STATED,
    NoiseCalibration,
    NoiseScales,
    ReobservationCollector,
    fit_scales,
    push_frame,
)
from ..relative_uncertainty import OdometryCovarianceTrack
from ..types import Detection, Frame, Odometry
from .errors import EstimatorError


class _CalibrationMixin:
    """Noise calibration of the estimator (DESIGN.md §2.9). It works on the state
    :class:`~.estimator.Estimator` sets up; it is not used on its own."""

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
