"""The decision rule of the noise calibration (steps 3 and 4 of :mod:`.`): which scales
the data measure, which stay at the stated model, and the NIS of the result."""

from __future__ import annotations

import math

import numpy as np

from .fit import _BASE, _fit, _horizon_growth, _overlap_weights, _parameter_map
from .model import STATED, NoiseCalibration, NoiseScales, PairTerms
from .statistics import (
    _by_term,
    _covariances,
    _informative_axes,
    _inv_det,
    _log_ball,
    _mean_nis,
    _odometry_share,
    _pair_shares,
)


def fit_scales(
    terms: PairTerms,
    *,
    min_pairs: int = 200,
    max_log_se: float = 0.25,
    prior_log_sd: float = 5.0,
    odometry_z: float = 1.0,
    min_odometry_share: float = 0.02,
    max_links: int = 2000,
    max_horizon_growth: float = 4.0,
    min_horizon_pairs: int = 50,
    frame: int | None = None,
) -> NoiseCalibration:
    """Step 3 (and 4) of the module docstring: the scale factors that make the stated model
    explain the re-observations, or the stated model with the reason it was kept.

    The estimate maximises the composite likelihood of all pairs; its standard errors come
    from the likelihood with the pairs weighted by :func:`_overlap_weights` (long pairs over
    the same odometry steps share its noise, so they carry less evidence than their number).
    Each log-scale then has a normal prior of standard deviation ``prior_log_sd`` centred on
    the stated model, and the scale used is the posterior mean given the estimate and its
    standard error: where the re-observations say little about a scale (the odometry of a
    robot whose detections are far noisier than its drift over a track), it stays near the
    stated value; where they say much, the data decide. An odometry scale that moves by less
    than ``odometry_z`` standard errors stays at the stated value. First
    one factor per odometry block and ``kappa``; when a block's log-scale has a posterior
    standard error above ``max_log_se``, one common factor on the whole odometry covariance.
    When the odometry explains less than ``min_odometry_share`` of the long pairs' innovation
    spread under both the stated and the fitted model, its stated covariance is kept.
    ``kappa`` is kept at 1 when its standard error exceeds ``max_log_se``. When the
    detection scale that the long pairs alone show (:func:`_horizon_growth`, at least
    ``min_horizon_pairs`` of them) exceeds ``max_horizon_growth`` times the short links', the
    detections' error grows with the horizon (an object's centroid moves with the viewpoint),
    neither scale is measured, and every stated covariance is kept. At most
    ``max_links`` links (evenly spaced) enter the fit, every long pair does."""
    n_links = int(np.count_nonzero(~terms.long)) if terms.links is None else int(terms.links)
    n_tracks = int(np.count_nonzero(terms.long))
    common = {"links": n_links, "track_pairs": n_tracks, "radius": terms.radius, "frame": frame}
    if n_links < min_pairs:
        return NoiseCalibration(
            False,
            STATED,
            f"stated covariances kept: only {n_links} unambiguous re-observation pairs "
            f"(at least {min_pairs} needed)",
            **common,
        )
    link_idx = np.flatnonzero(~terms.long)
    if len(link_idx) > max_links:
        link_idx = link_idx[np.linspace(0, len(link_idx) - 1, max_links).astype(np.int64)]
    sel = np.concatenate([link_idx, np.flatnonzero(terms.long)])
    axes = _informative_axes(terms.r[sel])
    r = terms.r[sel][:, axes]
    A = terms.A[sel][:, :, axes][:, :, :, axes]
    long = terms.long[sel]
    # the fifth term: the detections' covariance again, on long pairs only (their extra
    # noise over horizons where the object is seen from other viewpoints)
    A = np.concatenate([A, (A[:, 3] * long[:, None, None])[:, None]], axis=1)
    span = terms.span[sel] if len(terms.span) else np.zeros((len(sel), 2), dtype=np.int64)
    ok = np.all(np.linalg.eigvalsh(A.sum(axis=1)) > 0, axis=1)  # a pair that can be scored
    r, long, span = r[ok], long[ok], span[ok]
    A = _by_term(A[ok])
    dim = len(axes)
    log_u = -_log_ball(dim, terms.radius)
    fixed: list[str] = []
    growth = _horizon_growth(r, A, long, terms.radius, min_horizon_pairs)
    # a first fit gives each long pair's odometry share, hence its weight for the errors
    theta0, _ = _fit(r, A, log_u, _parameter_map("common"), np.ones(len(r)))
    w = _overlap_weights(span, long, _pair_shares(theta0, A))
    theta, se_phi = _fit(r, A, log_u, _parameter_map("blocks"), w, theta0)
    se = (float(se_phi[0]), float(se_phi[1]), float(se_phi[2]))
    odometry = "blocks"
    if max(se[:2]) > max_log_se:
        odometry = "common"
        theta, se_phi = _fit(r, A, log_u, _parameter_map("common"), w, theta0)
        se = (float(se_phi[0]), float(se_phi[0]), float(se_phi[1]))
    stated_odo = np.array([0.0, 0.0, theta[2], theta[3], theta[4]])
    share = max(_odometry_share(theta, A[:, long]), _odometry_share(stated_odo, A[:, long]))
    reason = ""
    if share < min_odometry_share:
        reason = f"its noise is {share:.1%} of the re-observations' spread"
        odometry = "stated"
        theta, se_phi = _fit(r, A, log_u, _parameter_map("stated"), w, theta0)
        se = (math.nan, math.nan, float(se_phi[0]))
        fixed += ["rotation", "translation"]
    if not se[2] <= max_log_se:
        theta[2] = 0.0
        fixed.append("detection")
    # the prior log s ~ N(0, prior_log_sd^2) around the stated model: the posterior mean of
    # each log-scale given the estimate and its standard error; an odometry scale that moves
    # by less than its standard error is not a finding and stays at the stated value
    for i in range(3):
        if math.isfinite(se[i]):
            theta[i] *= prior_log_sd**2 / (prior_log_sd**2 + se[i] ** 2)
        elif i < 2 and odometry != "stated":
            theta[i] = 0.0
    if odometry != "stated" and all(abs(theta[i]) < odometry_z * se[i] for i in range(2)):
        theta[:2] = 0.0
        fixed += ["rotation", "translation"]
        reason = f"the data do not move it by {odometry_z:g} standard errors"
        odometry = "stated"
    sr, st, kap_short = (float(v) for v in np.exp(theta[:3]))
    kap_extra = math.exp(theta[4]) if theta[4] > _BASE[4] + 1.0 else 0.0
    if growth > max_horizon_growth * kap_short:
        # the detections' error grows with the horizon: the short links cannot measure it,
        # and over long pairs it is confounded with the odometry's drift, so neither scale
        # is measured; the stated model is kept (its NIS is still reported)
        theta[:3] = 0.0
        theta[4] = _BASE[4]
        sr = st = 1.0
        fixed = ["rotation", "translation", "detection"]
        odometry = "horizon"
        reason = (
            f"the detections' error grows with the horizon (x{growth / kap_short:.3g} from "
            "short links to long pairs), so the re-observations cannot separate the "
            "odometry's noise from the detections'"
        )
    # the detections' covariance must cover the whole horizon over which a landmark is
    # associated: the short-term scale plus the long pairs' extra
    kap = kap_short + kap_extra if "detection" not in fixed else 1.0
    scales = NoiseScales(sr, st, kap)
    # step 4: NIS of the pairs the fit explains
    S_cal, _ = _covariances(theta, A)
    eps = 1.0 / (1.0 + math.exp(-theta[3]))
    S_inv, S_det = _inv_det(S_cal)
    nis_cal = np.einsum("pi,pij,pj->p", r, S_inv, r)
    log_g = -0.5 * nis_cal - 0.5 * np.log(S_det) - 0.5 * dim * math.log(2 * math.pi)
    inl = (math.log1p(-eps) + log_g) >= (math.log(eps) + log_u)

    def nis_of(t: np.ndarray, which: np.ndarray) -> float:
        return _mean_nis(r[which], _covariances(t, A[:, which])[0])

    odo, det = inl & long, inl & ~long
    nis = {
        "odometry_stated": nis_of(np.array([0.0, 0.0, theta[2], theta[3], theta[4]]), odo),
        "odometry_calibrated": nis_of(theta, odo),
        "detection_stated": nis_of(np.array([theta[0], theta[1], 0.0, theta[3], theta[4]]), det),
        "detection_calibrated": nis_of(theta, det),
        "odometry_pairs": int(np.count_nonzero(odo)),
        "detection_pairs": int(np.count_nonzero(det)),
        "odometry_share": share,
        "detection_short_scale": kap_short,
        "detection_long_extra": kap_extra,
        "detection_horizon_growth": growth / kap_short if math.isfinite(growth) else math.nan,
    }
    how = {
        "blocks": f"one factor per block (log standard errors {se[0]:.2g}, {se[1]:.2g})",
        "common": f"one factor on the whole covariance (log standard error {se[0]:.2g})",
    }
    if odometry == "horizon":
        note = f"all kept: {reason}"
    elif odometry == "stated":
        note = f"odometry kept: {reason}"
    else:
        note = f"odometry: {how[odometry]}"
    return NoiseCalibration(
        True,
        scales,
        f"fitted from {n_links} re-observation links and {n_tracks} long pairs; {note}",
        dim=dim,
        log_se=se,
        fixed=tuple(fixed),
        outlier_fraction=eps,
        nis=nis,
        **common,
    )
