"""Self-calibration of a planar odometry noise model from the data's own re-observations.

Why: a data set's odometry covariance is often a placeholder (``victoria-park``'s is one
constant on every line, 12-22 sigma too small; docs/datasets.md). The back-end then trusts dead
reckoning over the landmarks, the pose marginal says the robot knows where it is when it does
not, and a revisit falls outside every gate. What the data *do* say about the odometry is how
well it predicts a landmark seen a short while ago: a detection mapped through the odometry
from frame ``k`` into a later frame ``k'`` lands near the re-observation of the same object, and
the spread of that innovation grows with the noise of the odometry steps in between.

What this module does (no landmark ids, no reference trajectory: detections and odometry only):

1. **Pairs.** For every detection ``b`` at frame ``k'``, the detections ``a`` of the frames
   ``k'-max_frames .. k'-1`` (and at most ``max_travel`` metres of odometry path back) are mapped
   into frame ``k'`` by dead reckoning. ``a`` and ``b`` pair when ``a`` is the latest candidate
   within ``radius`` of ``b`` and ``b`` is the first such re-observation of ``a`` (a mutual,
   shortest-horizon match), and the pair is unambiguous: no other detection of ``a``'s frame or
   of ``b``'s frame lies within ``radius``. Nearby trees make some pairs wrong; the likelihood
   below has an outlier component for them.
2. **Model.** Each odometry step ``i`` (the motion of frame ``i-1`` to frame ``i``) has a
   zero-mean right perturbation ``xi_i = (vx, vy, omega)`` in its own frame with covariance
   ``Q_i = diag(var_x, var_y, var_theta) * g_i``: ``g_i = 1`` (``model="step"``) or
   ``g_i = |t_i| + min_step`` (``model="distance"``, noise per metre travelled). Moving every
   perturbation to the end of the chain (``Ad(T_{i->k'}^-1)``), the predicted point ``q`` in frame
   ``k'`` has the innovation covariance
   ``S = H (sum_i Ad_i Q_i Ad_i^T) H^T + kappa (R_b + R_ab R_a R_ab^T)``, ``H = -[I, J q]``,
   which is linear in the four unknowns ``var_x, var_y, var_theta, kappa`` (``kappa`` scales the
   detections' own covariances, which may be placeholders too).
3. **Fit.** Maximum likelihood of the innovations under ``(1 - eps) N(0, S) + eps U(disc)``
   (``U`` the uniform density over the gate disc: the wrong pairs), over the log-variances and
   the logit of ``eps``, by L-BFGS-B from the data's own scale.
4. **Systematic errors.** A wheel-radius error, sideways slip, a steering/gyro scale error or a
   heading drift per metre make the innovations' *mean* non-zero; thousands of pairs resolve
   it even when each pair is dominated by noise. :func:`fit_bias` estimates them by weighted
   least squares and :func:`calibrate_odometry` iterates: correct the steps, find the pairs
   again, refit the noise.

The result (:class:`OdometryModel`) gives the corrected steps and per-step 3x3
``(x, y, theta)`` covariances to replace the placeholder with. The fit is planar (ground
robots, DESIGN.md §1's planar data sets). What it cannot see: errors that stay correlated over
more than ``max_frames`` steps (a slowly varying bias) look like a constant bias within its
horizon; over the hundreds of frames between a place and its revisit they add drift that
this white-noise model does not carry (docs/datasets.md measures it on ``victoria-park``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize


class CalibrationError(ValueError):
    """The data do not allow a calibration (too few unambiguous re-observations, bad shapes)."""


MODELS = ("step", "distance")


@dataclass(frozen=True)
class OdometryCalibration:
    """A fitted planar odometry noise model (module docstring).

    ``var_x``, ``var_y`` (m²) and ``var_theta`` (rad²) per step (``model="step"``) or per metre
    travelled (``model="distance"``, with ``min_step`` m added to every step's length);
    ``detection_scale`` the factor on the detections' own covariances; ``outlier_fraction`` the
    fitted share of wrong pairs; ``pairs`` the number of pairs used; ``log_likelihood`` at the
    optimum; ``nis_median`` the median normalised innovation squared of the pairs the fit
    explains (``chi2_2``'s median is 1.39 when the model is right).
    """

    model: str
    var_x: float
    var_y: float
    var_theta: float
    detection_scale: float
    outlier_fraction: float
    pairs: int
    log_likelihood: float
    nis_median: float
    min_step: float = 0.0

    def step_covariances(self, odometry: np.ndarray) -> np.ndarray:
        """``(N, 3, 3)`` ``(x, y, theta)`` covariances of the steps ``odometry`` (N, 3)."""
        g = _step_weights(np.asarray(odometry, dtype=float), self.model, self.min_step)
        Q = np.zeros((len(g), 3, 3))
        Q[:, 0, 0] = self.var_x * g
        Q[:, 1, 1] = self.var_y * g
        Q[:, 2, 2] = self.var_theta * g
        return Q

    def as_dict(self) -> dict[str, float | int | str]:
        """JSON-friendly summary (for ``InMemoryDataset.extra`` and the docs)."""
        return {
            "model": self.model,
            "sigma_x": float(np.sqrt(self.var_x)),
            "sigma_y": float(np.sqrt(self.var_y)),
            "sigma_theta": float(np.sqrt(self.var_theta)),
            "detection_scale": self.detection_scale,
            "outlier_fraction": self.outlier_fraction,
            "pairs": self.pairs,
            "log_likelihood": self.log_likelihood,
            "nis_median": self.nis_median,
            "min_step": self.min_step,
        }


@dataclass(frozen=True)
class ReobservationPairs:
    """Innovations of unambiguous short-horizon re-observations and their covariance terms.

    ``r`` (P, 2) innovation ``z_b - q`` in frame ``k'``; ``A`` (P, 4, 2, 2) the covariance per
    unit ``var_x``, ``var_y``, ``var_theta`` and ``kappa``; ``frames`` (P, 2) ``(k, k')``;
    ``det_a``, ``det_b`` (P,) the two detections (indices into the input arrays).
    """

    r: np.ndarray
    A: np.ndarray
    frames: np.ndarray
    radius: float
    det_a: np.ndarray
    det_b: np.ndarray


def _step_weights(odometry: np.ndarray, model: str, min_step: float) -> np.ndarray:
    if model == "step":
        return np.ones(len(odometry))
    if model == "distance":
        return np.linalg.norm(odometry[:, :2], axis=1) + min_step
    raise CalibrationError(f"unknown model {model!r} (one of: {', '.join(MODELS)})")


def dead_reckoning(odometry: np.ndarray) -> np.ndarray:
    """Planar poses ``(N+1, 3)`` ``(x, y, theta)`` composing the steps ``odometry`` (N, 3)
    from the origin (step ``i`` is the motion from pose ``i`` to pose ``i+1`` in pose ``i``)."""
    odometry = np.asarray(odometry, dtype=float)
    poses = np.zeros((len(odometry) + 1, 3))
    x = y = th = 0.0
    for i, (dx, dy, dth) in enumerate(odometry):
        c, s = np.cos(th), np.sin(th)
        x, y, th = x + c * dx - s * dy, y + s * dx + c * dy, th + dth
        poses[i + 1] = (x, y, th)
    return poses


def _rot(th: np.ndarray) -> np.ndarray:
    c, s = np.cos(th), np.sin(th)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def find_pairs(
    odometry: np.ndarray,
    det_frame: np.ndarray,
    det_xy: np.ndarray,
    det_cov: np.ndarray,
    *,
    max_frames: int = 30,
    max_travel: float = 20.0,
    radius: float = 4.0,
    model: str = "step",
    min_step: float = 0.05,
    tracks: bool = False,
) -> ReobservationPairs:
    """The re-observation pairs of step 1 of the module docstring and their covariance terms.

    ``odometry`` (N-1, 3) steps between consecutive frames; ``det_frame`` (M,) each detection's
    frame in ``0..N-1``; ``det_xy`` (M, 2) its position in its frame; ``det_cov`` (M, 2, 2).
    """
    odometry = np.asarray(odometry, dtype=float)
    det_frame = np.asarray(det_frame, dtype=np.int64)
    det_xy = np.asarray(det_xy, dtype=float)
    det_cov = np.asarray(det_cov, dtype=float)
    if odometry.ndim != 2 or odometry.shape[1] != 3:
        raise CalibrationError(f"odometry: expected (N, 3), got {odometry.shape}")
    if det_xy.shape != (len(det_frame), 2) or det_cov.shape != (len(det_frame), 2, 2):
        raise CalibrationError("detections: det_frame (M,), det_xy (M, 2), det_cov (M, 2, 2)")
    if len(det_frame) and (det_frame.min() < 0 or det_frame.max() > len(odometry)):
        raise CalibrationError("det_frame: a frame outside the odometry chain")
    order = np.argsort(det_frame, kind="stable")
    det_frame, det_xy, det_cov = det_frame[order], det_xy[order], det_cov[order]
    ia: list[int] = []
    ib: list[int] = []
    poses = dead_reckoning(odometry)
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(odometry[:, :2], axis=1))])
    g = _step_weights(odometry, model, min_step)
    R_all = _rot(poses[:, 2])
    world = np.einsum("mij,mj->mi", R_all[det_frame], det_xy) + poses[det_frame, :2]

    # candidate matches: b's latest earlier detection a within ``radius`` (dead reckoning)
    M = len(det_frame)
    latest = np.full(M, -1)  # for b: index of a
    ambiguous = np.zeros(M, dtype=bool)
    first_later = np.full(M, -1)  # for a: index of its first later match b
    lo = 0
    for b in range(M):
        kb = det_frame[b]
        while lo < b and (
            det_frame[lo] < kb - max_frames or path[kb] - path[det_frame[lo]] > max_travel
        ):
            lo += 1
        prev = np.arange(lo, b)
        prev = prev[det_frame[prev] < kb]
        if not len(prev):
            continue
        d = np.linalg.norm(world[prev] - world[b], axis=1)
        near = prev[d <= radius]
        if not len(near):
            continue
        ka = det_frame[near].max()
        pick = near[det_frame[near] == ka]
        same_b = np.flatnonzero(det_frame == kb)
        others_b = same_b[same_b != b]
        clash = np.linalg.norm(world[others_b] - world[pick[0]], axis=1) <= radius
        if len(pick) > 1 or np.any(clash):
            ambiguous[b] = True
            continue
        a = int(pick[0])
        same_a = np.flatnonzero(det_frame == ka)
        others_a = same_a[same_a != a]
        if np.any(np.linalg.norm(world[others_a] - world[b], axis=1) <= radius):
            ambiguous[b] = True
            continue
        latest[b] = a
        if first_later[a] < 0:
            first_later[a] = b
    bs = np.flatnonzero((latest >= 0) & ~ambiguous)
    bs = bs[first_later[latest[bs]] == bs]  # mutual: b is a's first re-observation
    a_of = latest[bs]
    if tracks:  # chain the links a -> b -> c ... and pair each track's first with its last
        nxt = np.full(M, -1)
        nxt[a_of] = bs
        has_prev = np.zeros(M, dtype=bool)
        has_prev[bs] = True
        heads = np.flatnonzero((nxt >= 0) & ~has_prev)
        ends = []
        for h in heads:
            e, n = h, 0
            while nxt[e] >= 0:
                e, n = nxt[e], n + 1
            if n >= 2:
                ends.append((h, e))
        a_of = np.array([h for h, _ in ends], dtype=np.int64)
        bs = np.array([e for _, e in ends], dtype=np.int64)

    r_out, A_out, fr = [], [], []
    for a, b in zip(a_of.tolist(), bs.tolist(), strict=True):
        ka, kb = int(det_frame[a]), int(det_frame[b])
        # relative pose of frame kb in frame ka, and the predicted point in frame kb
        Ra = R_all[ka]
        Rb = R_all[kb]
        R_ab = Rb.T @ Ra  # rotation of frame ka expressed in frame kb
        q = R_ab @ det_xy[a] + Rb.T @ (poses[ka, :2] - poses[kb, :2])
        r = det_xy[b] - q
        H = -np.array([[1.0, 0.0, -q[1]], [0.0, 1.0, q[0]]])
        # steps i = ka+1..kb: Ad(T_{i->kb}^-1), T_{i->kb} = pose_i^-1 pose_kb
        steps = np.arange(ka + 1, kb + 1)
        Ri = R_all[steps]
        # Ad(T_{i->kb}^-1) = Ad(T_{kb->i}), T_{kb->i} = pose_kb^-1 pose_i: rotation
        # Rb^T Ri, translation Rb^T (p_i - p_kb)
        Rr = np.einsum("ji,njk->nik", Rb, Ri)
        tr = (poses[steps, :2] - poses[kb, :2]) @ Rb
        Ad = np.zeros((len(steps), 3, 3))
        Ad[:, :2, :2] = Rr
        Ad[:, 0, 2] = tr[:, 1]
        Ad[:, 1, 2] = -tr[:, 0]
        Ad[:, 2, 2] = 1.0
        A = np.zeros((4, 2, 2))
        for c in range(3):
            col = Ad[:, :, c] * np.sqrt(g[steps - 1])[:, None]  # (n, 3): Ad e_c sqrt(g)
            Sigma = col.T @ col
            A[c] = H @ Sigma @ H.T
        A[3] = det_cov[b] + R_ab @ det_cov[a] @ R_ab.T
        r_out.append(r)
        A_out.append(A)
        fr.append((ka, kb))
        ia.append(int(order[a]))
        ib.append(int(order[b]))
    return ReobservationPairs(
        r=np.asarray(r_out).reshape(-1, 2),
        A=np.asarray(A_out).reshape(-1, 4, 2, 2),
        frames=np.asarray(fr, dtype=np.int64).reshape(-1, 2),
        radius=float(radius),
        det_a=np.asarray(ia, dtype=np.int64),
        det_b=np.asarray(ib, dtype=np.int64),
    )


def _neg_log_likelihood(theta: np.ndarray, pairs: ReobservationPairs) -> float:
    v = np.exp(theta[:4])
    eps = 1.0 / (1.0 + np.exp(-theta[4]))
    S = np.einsum("c,pcij->pij", v, pairs.A)
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    r = pairs.r
    x, y = r[:, 0], r[:, 1]
    nis = (S[:, 1, 1] * x**2 - 2 * S[:, 0, 1] * x * y + S[:, 0, 0] * y**2) / det
    log_g = -0.5 * nis - np.log(2 * np.pi) - 0.5 * np.log(det)
    log_u = -np.log(np.pi * pairs.radius**2)
    ll = np.logaddexp(np.log1p(-eps) + log_g, np.log(eps) + log_u)
    return -float(ll.sum())


def fit_noise_model(
    pairs: ReobservationPairs, model: str = "step", min_step: float = 0.05, min_pairs: int = 30
) -> OdometryCalibration:
    """Step 3 of the module docstring: maximum likelihood of ``pairs`` (found with the same
    ``model`` and ``min_step``)."""
    if model not in MODELS:
        raise CalibrationError(f"unknown model {model!r} (one of: {', '.join(MODELS)})")
    P = len(pairs.r)
    if min_pairs > P:
        raise CalibrationError(
            f"only {P} unambiguous re-observation pairs (at least {min_pairs} needed)"
        )
    # start: the detection term explains half the mean squared innovation, the odometry the rest
    msq = float(np.mean(np.sum(pairs.r**2, axis=1)))
    tr = np.einsum("pcii->pc", pairs.A).mean(axis=0)
    x0 = np.append(np.log(0.5 * msq / np.maximum(tr, 1e-12)), -2.0)
    res = minimize(
        _neg_log_likelihood,
        x0,
        args=(pairs,),
        method="L-BFGS-B",
        bounds=[(-40, 10)] * 4 + [(-12, 3)],
    )
    v = np.exp(res.x[:4])
    eps = float(1.0 / (1.0 + np.exp(-res.x[4])))
    S = np.einsum("c,pcij->pij", v, pairs.A)
    nis = np.einsum("pi,pij,pj->p", pairs.r, np.linalg.inv(S), pairs.r)
    inl = nis[nis <= 13.8]  # chi2_2 at 0.999: the pairs the Gaussian explains
    return OdometryCalibration(
        model=model,
        var_x=float(v[0]),
        var_y=float(v[1]),
        var_theta=float(v[2]),
        detection_scale=float(v[3]),
        outlier_fraction=eps,
        pairs=P,
        log_likelihood=-float(res.fun),
        nis_median=float(np.median(inl)) if len(inl) else float("nan"),
        min_step=min_step if model == "distance" else 0.0,
    )


BIAS_NAMES = ("scale_x", "slip_y", "scale_theta", "drift_theta")
"""The systematic odometry errors :func:`fit_bias` estimates (module docstring, step 4)."""


def apply_bias(odometry: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Correct the steps ``odometry`` (N, 3) for the systematic errors ``bias`` (4,) of
    :data:`BIAS_NAMES`: ``dx' = (1 + scale_x) dx``, ``dy' = dy + slip_y l``,
    ``dtheta' = (1 + scale_theta) dtheta + drift_theta l`` with ``l = |(dx, dy)|`` (a wheel
    radius error, a sideways slip per metre, a steering or gyro scale error, a heading drift per
    metre)."""
    odometry = np.asarray(odometry, dtype=float)
    b = np.asarray(bias, dtype=float)
    ell = np.linalg.norm(odometry[:, :2], axis=1)
    out = odometry.copy()
    out[:, 0] *= 1.0 + b[0]
    out[:, 1] += b[1] * ell
    out[:, 2] = odometry[:, 2] * (1.0 + b[2]) + b[3] * ell
    return out


def pair_residuals(
    odometry: np.ndarray, det_frame: np.ndarray, det_xy: np.ndarray, pairs: ReobservationPairs
) -> np.ndarray:
    """The innovations ``z_b - q`` (P, 2) of ``pairs`` under the steps ``odometry``."""
    poses = dead_reckoning(odometry)
    ka = np.asarray(det_frame)[pairs.det_a]
    kb = np.asarray(det_frame)[pairs.det_b]
    Ra, Rb = _rot(poses[ka, 2]), _rot(poses[kb, 2])
    world_a = np.einsum("pij,pj->pi", Ra, np.asarray(det_xy)[pairs.det_a]) + poses[ka, :2]
    q = np.einsum("pji,pj->pi", Rb, world_a - poses[kb, :2])
    return np.asarray(det_xy)[pairs.det_b] - q


def fit_bias(
    odometry: np.ndarray,
    det_frame: np.ndarray,
    det_xy: np.ndarray,
    pairs: ReobservationPairs,
    noise: OdometryCalibration,
    iterations: int = 3,
    step: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray]:
    """Step 4 of the module docstring: weighted least squares (Gauss-Newton, numerical
    Jacobian) of the :data:`BIAS_NAMES` on the innovations of ``pairs``, weighted by the
    fitted noise model's ``S^-1``; the pairs the noise model calls outliers (NIS beyond
    ``chi2_2(0.999)``) are left out. Returns the bias (4,) and its standard errors (4,)."""
    v = np.array([noise.var_x, noise.var_y, noise.var_theta, noise.detection_scale])
    W = np.linalg.inv(np.einsum("c,pcij->pij", v, pairs.A))
    bias = np.zeros(4)
    cov = np.full((4, 4), np.inf)
    for _ in range(iterations):
        r0 = pair_residuals(apply_bias(odometry, bias), det_frame, det_xy, pairs)
        keep = np.einsum("pi,pij,pj->p", r0, W, r0) <= 13.8
        J = np.empty((len(r0), 2, 4))
        for k in range(4):
            e = bias.copy()
            e[k] += step
            J[:, :, k] = (
                pair_residuals(apply_bias(odometry, e), det_frame, det_xy, pairs) - r0
            ) / step
        Jk, Wk, rk = J[keep], W[keep], r0[keep]
        A = np.einsum("pik,pij,pjl->kl", Jk, Wk, Jk)
        g = np.einsum("pik,pij,pj->k", Jk, Wk, rk)
        cov = np.linalg.inv(A)
        delta = -cov @ g
        bias = bias + delta
        if np.max(np.abs(delta)) < 1e-7:
            break
    return bias, np.sqrt(np.diag(cov))


@dataclass(frozen=True)
class OdometryModel:
    """Systematic errors and noise of a planar odometry, fitted by :func:`calibrate_odometry`.

    ``bias`` (4,) the :data:`BIAS_NAMES` (:func:`apply_bias`) and ``bias_se`` their standard
    errors; ``noise`` the noise model of the bias-corrected steps."""

    bias: np.ndarray
    bias_se: np.ndarray
    noise: OdometryCalibration

    def corrected(self, odometry: np.ndarray) -> np.ndarray:
        """The bias-corrected steps (N, 3)."""
        return apply_bias(odometry, self.bias)

    def step_covariances(self, odometry: np.ndarray) -> np.ndarray:
        """(N, 3, 3) covariances of the bias-corrected steps."""
        return self.noise.step_covariances(self.corrected(odometry))

    def as_dict(self) -> dict[str, object]:
        """JSON-friendly summary."""
        return {
            **{k: float(b) for k, b in zip(BIAS_NAMES, self.bias, strict=True)},
            **{f"{k}_se": float(e) for k, e in zip(BIAS_NAMES, self.bias_se, strict=True)},
            **self.noise.as_dict(),
        }


def calibrate_odometry(
    odometry: np.ndarray,
    det_frame: np.ndarray,
    det_xy: np.ndarray,
    det_cov: np.ndarray,
    *,
    model: str = "distance",
    max_frames: int = 30,
    max_travel: float = 20.0,
    radius: float = 4.0,
    min_step: float = 0.05,
    min_pairs: int = 30,
    bias: bool = True,
    rounds: int = 2,
) -> OdometryModel:
    """The whole calibration: pairs (:func:`find_pairs`), noise (:func:`fit_noise_model`) and,
    with ``bias``, the systematic errors (:func:`fit_bias`), ``rounds`` times (the pairs are
    found again with the corrected odometry, which pairs better). Detections and odometry only:
    no landmark ids, no reference."""
    odometry = np.asarray(odometry, dtype=float)

    def refit(b: np.ndarray) -> tuple[np.ndarray, ReobservationPairs, OdometryCalibration]:
        """The steps corrected by ``b``, their pairs and the noise model fitted to them."""
        odo = apply_bias(odometry, b)
        pairs = find_pairs(
            odo,
            det_frame,
            det_xy,
            det_cov,
            max_frames=max_frames,
            max_travel=max_travel,
            radius=radius,
            model=model,
            min_step=min_step,
        )
        return odo, pairs, fit_noise_model(pairs, model, min_step, min_pairs)

    b = np.zeros(4)
    se = np.zeros(4)
    odo, pairs, noise = refit(b)
    if bias:
        for _ in range(max(1, rounds)):
            # the bias of the corrected steps, composed with the current one (to first order)
            db, se = fit_bias(odo, det_frame, det_xy, pairs, noise)
            b = np.array(
                [
                    (1 + b[0]) * (1 + db[0]) - 1,
                    b[1] + db[1],
                    (1 + b[2]) * (1 + db[2]) - 1,
                    b[3] * (1 + db[2]) + db[3],
                ]
            )
            odo, pairs, noise = refit(b)  # the last one: the noise of the final steps
    return OdometryModel(bias=b, bias_se=se, noise=noise)
