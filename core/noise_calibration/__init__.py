"""Noise models from the data's own re-observations, for any frame source (DESIGN.md §2.9).

Why: the covariances a data set states are often placeholders. An odometry covariance that is
too small makes the back-end trust dead reckoning over the landmarks and puts a revisit outside
every gate; one that is too large lets every detection pull the trajectory and widens the
gates until distinct objects share them; detection covariances that are wrong by a factor do
the same to the map. What the data themselves say is how well the odometry predicts an object
seen a short while ago: a detection mapped through the odometry from frame ``k`` into a later
frame ``k'`` lands near the re-observation of the same object, with a spread that grows with the
odometry noise of the steps in between and with the two detections' own noise. This module
generalises :mod:`.odometry_calibration` (planar, per-axis variances) to full SE(3) motion and
to *scale factors relative to the stated model*, so that it works whatever shape the stated
covariances have.

What it does (detections and odometry only: no landmark ids, no reference trajectory):

1. **Links and tracks** (:class:`ReobservationCollector`, online, one frame at a time). Every
   detection ``b`` of frame ``k'`` is compared with the detections ``a`` of the frames
   ``k'-max_frames .. k'-1`` (at most ``max_travel`` m of odometry path back), mapped by dead
   reckoning. As in :func:`.odometry_calibration.find_pairs`, ``a -> b`` is a *link* when ``a``
   is the latest semantically compatible candidate within ``radius`` of ``b``, the match is
   unambiguous (no other detection of ``a``'s frame near ``b``, none of ``b``'s frame near
   ``a``, a single candidate in ``a``'s frame) and ``b`` is ``a``'s first such re-observation.
   Links chain into *tracks*; each track of two or more links also gives the pair (first, last)
   of its detections, a long horizon over which the odometry noise shows (short links are
   dominated by the detections' noise). An estimator adds longer pairs through its own
   associations (:meth:`ReobservationCollector.landmark_pairs`). ``radius`` is measured from
   the data when not given: ``radius_factor`` times the median distance from a detection to
   its nearest neighbour in the previous frame with detections, over the first
   ``warmup_frames`` such frames (true re-observations dominate that distance, whatever the
   stated covariances say).
2. **Model** (:func:`pair_terms`). Step ``i`` has a right perturbation ``xi_i`` with
   covariance ``D Q_i D``, ``Q_i`` the stated 6x6 covariance (GTSAM tangent order rx, ry, rz,
   tx, ty, tz) and ``D = diag(sqrt(s_rot) I3, sqrt(s_trans) I3)``; the detections have
   ``kappa R``. Moving every perturbation to the end of the chain (``C(t)``, the world-frame
   running sum of :mod:`.relative_uncertainty`), the innovation ``r = z_b - T_b^-1 T_a z_a``
   has covariance ``S = s_rot A_rr + s_trans A_tt + sqrt(s_rot s_trans) A_rt + kappa A_det``
   with ``A_xx = H Ad(T_b^-1) (C_xx(k') - C_xx(k)) Ad(T_b^-1)^T H^T`` for the rotation block,
   the translation block and their cross terms of ``Q``, ``H = [-[q]x, I]``, and
   ``A_det = R_b + R_ab R_a R_ab^T``. An innovation axis on which every pair has exactly zero
   residual (a planar data set embedded in SE(3): z and roll/pitch never move, whatever the
   placeholder variances say) carries no evidence and is left out of the fit. Long pairs get
   one more term, ``kappa_long A_det``: a detection's error may be steady over a few frames
   and change with the viewpoint (the centre of a tree trunk seen from another side), which
   links cannot show; the estimator's detection scale is ``kappa + kappa_long``, the noise
   over the whole horizon across which a landmark is associated.
3. **Fit** (:func:`fit_scales`). The composite likelihood of the links and long pairs under
   ``(1 - eps) N(0, S) + eps U(ball)`` (``U`` uniform over the pairing ball: wrong pairs) is
   maximised over ``log s_rot, log s_trans, log kappa`` and ``logit eps`` by L-BFGS-B with the
   analytic gradient. Long pairs over the same odometry steps share that noise, so the
   standard errors come from the likelihood with those pairs down-weighted
   (:func:`_overlap_weights`); each log-scale has a normal prior centred on the stated model,
   and the scale used is its posterior mean given the estimate and that error: a scale the
   data barely measure stays near the stated value. When the blocks are not separately
   identified one common odometry factor is fitted; when the odometry is a negligible part of
   the spread its stated covariance is kept. With fewer than ``min_pairs`` links the stated
   model is kept; the result says so in plain words.
4. **Consistency** (:class:`NoiseCalibration.nis`). The mean normalised innovation squared
   (NIS) of the pairs the fit explains, expected to be the innovation dimension for a
   consistent model: the odometry's over the track pairs (long horizons; detection term at the
   calibrated ``kappa``) and the detections' over the links (odometry at its calibrated
   scales), each under the stated and the calibrated model.

What it cannot see: systematic odometry errors (a wheel-radius error; see
:mod:`.odometry_calibration` for the planar bias fit), and errors correlated over longer than a
track (a slowly varying bias looks like white noise of the wrong size here).

Modules: :mod:`.model` (scales, results, metrics), :mod:`.collector` (step 1),
:mod:`.statistics` (covariances, likelihood, NIS), :mod:`.fit` (the fit), :mod:`.decision`
(:func:`fit_scales`, the decision rule).
"""

from __future__ import annotations

from .collector import ReobservationCollector, push_frame
from .decision import fit_scales
from .model import (
    STATED,
    NoiseCalibration,
    NoiseCalibrationError,
    NoiseScales,
    PairTerms,
    calibration_metrics,
)

__all__ = [
    "STATED",
    "NoiseCalibration",
    "NoiseCalibrationError",
    "NoiseScales",
    "PairTerms",
    "ReobservationCollector",
    "calibration_metrics",
    "fit_scales",
    "push_frame",
]
