"""The maximum composite-likelihood fit of the scale factors (step 3 of :mod:`.`)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .statistics import _log_ball, _nll

# the stated model, 5% wrong pairs, no extra detection noise over long horizons
_BASE = np.array([0.0, 0.0, 0.0, -3.0, -9.0])


_BOUNDS = {
    0: (-14.0, 14.0),
    1: (-14.0, 14.0),
    2: (-14.0, 14.0),
    3: (-12.0, 3.0),
    4: (-14.0, 5.0),
}


def _parameter_map(odometry: str) -> np.ndarray:
    """``M`` (4, k) for ``theta = base + M phi``: ``odometry`` ``"blocks"`` (one factor per
    block), ``"common"`` (one factor on the whole odometry covariance) or ``"stated"``."""
    cols = {
        "blocks": [[1, 0, 0, 0, 0], [0, 1, 0, 0, 0]],
        "common": [[1, 1, 0, 0, 0]],
        "stated": [],
    }
    rest = [[0, 0, 1, 0, 0], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1]]
    return np.array(cols[odometry] + rest, dtype=float).T


def _bfgs(
    f: Callable[[np.ndarray], tuple[float, np.ndarray]],
    x0: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    max_iter: int = 100,
) -> tuple[np.ndarray, float]:
    """A small BFGS with backtracking and box bounds (by projection) for the fit's two to
    four parameters: scipy's L-BFGS-B spent milliseconds of bookkeeping per iteration here,
    more than the likelihood itself."""
    x = np.clip(x0, lo, hi)
    fx, g = f(x)
    H = np.eye(len(x))
    scaled = False
    for _ in range(max_iter):
        p = -H @ g
        if float(g @ p) >= 0.0:  # not a descent direction: restart from steepest descent
            H = np.eye(len(x)) * (float(np.diag(H).mean()) if scaled else 1.0)
            p = -H @ g
        free = ~(((x <= lo) & (p < 0)) | ((x >= hi) & (p > 0)))
        p = np.where(free, p, 0.0)
        if not np.any(p):
            break
        t = 1.0
        for _halving in range(30):
            xn = np.clip(x + t * p, lo, hi)
            fn, gn = f(xn)
            if fn <= fx + 1e-4 * float(g @ (xn - x)):
                break
            t *= 0.5
        else:
            break  # no decrease along the direction: converged as far as it goes
        s, y = xn - x, gn - g
        done = fx - fn <= 1e-10 * (1.0 + abs(fx)) and float(np.max(np.abs(s))) < 1e-7
        x, fx, g = xn, fn, gn
        if done or float(np.max(np.abs(np.where(free, g, 0.0)))) < 1e-6 * (1.0 + abs(fx)):
            break
        sy = float(s @ y)
        if sy > 1e-12:
            if not scaled:  # the first curvature sets the scale of the inverse Hessian
                H = np.eye(len(x)) * sy / float(y @ y)
                scaled = True
            rho = 1.0 / sy
            V = np.eye(len(x)) - rho * np.outer(s, y)
            H = V @ H @ V.T + rho * np.outer(s, s)
    return x, float(fx)


def _fit(
    r: np.ndarray,
    A: np.ndarray,
    log_u: float,
    M: np.ndarray,
    w_se: np.ndarray,
    start: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The maximum composite-likelihood ``theta`` (4,) under the map ``M`` (every pair counted
    once) and the standard errors of ``phi`` from the Hessian of the likelihood with the pairs
    weighted by ``w_se`` (:func:`_overlap_weights`: the evidence the correlated pairs really
    carry), by central differences of the analytic gradient. Without a ``start`` (a
    ``theta``), the descent starts from the stated model and from odometry scales 50 times
    larger, and the best is kept: where the stated odometry is a small part of the spread
    the likelihood is flat around it, and a descent from there alone stops before the
    optimum (a stated odometry that is too large dominates the spread and shows at once)."""
    bounds = [_BOUNDS[int(np.flatnonzero(col)[-1])] for col in M.T]
    odo = np.array([bool(col[0] or col[1]) for col in M.T])
    ones = np.ones(len(r))
    if start is not None:
        starts = [np.linalg.lstsq(M, np.asarray(start) - _BASE, rcond=None)[0]]
    else:
        starts = [np.where(odo, x, 0.0) for x in ((0.0, 4.0) if odo.any() else (0.0,))]
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])

    def f(x: np.ndarray) -> tuple[float, np.ndarray]:
        return _nll(x, M, _BASE, r, A, log_u, ones)

    best: tuple[float, np.ndarray] | None = None
    for x0 in starts:
        x, fx = _bfgs(f, np.asarray(x0, dtype=float), lo, hi)
        if best is None or fx < best[0]:
            best = (fx, x)
    assert best is not None
    phi = best[1]
    k = len(phi)
    h = 1e-4
    Hm = np.empty((k, k))
    for i in range(k):
        e = np.zeros(k)
        e[i] = h
        Hm[i] = (
            _nll(phi + e, M, _BASE, r, A, log_u, w_se)[1]
            - _nll(phi - e, M, _BASE, r, A, log_u, w_se)[1]
        ) / (2 * h)
    Hm = 0.5 * (Hm + Hm.T)
    try:
        var = np.diag(np.linalg.inv(Hm))
    except np.linalg.LinAlgError:
        var = np.full(k, np.inf)
    se = np.where(np.isfinite(var) & (var > 0), np.sqrt(np.abs(var)), np.inf)
    return _BASE + M @ phi, se


def _horizon_growth(
    r: np.ndarray, A: np.ndarray, long: np.ndarray, radius: float, min_pairs: int
) -> float:
    """The detection scale that the long pairs alone show (``nan`` with fewer than
    ``min_pairs`` of them): a fit of one odometry factor, ``kappa`` and the outliers to the
    long pairs, wrong pairs uniform over a ball that holds 99% of their innovations (an
    estimator's associations reach farther than the links' pairing ball). Detection errors
    that are independent from frame to frame give the short links' ``kappa``; errors that
    persist over a few frames and change with the viewpoint give a larger one."""
    if int(np.count_nonzero(long)) < min_pairs:
        return math.nan
    rl = r[long]
    AL = A[:, long].copy()
    AL[4] = 0.0
    reach = max(radius, float(np.quantile(np.linalg.norm(rl, axis=1), 0.99)))
    log_u = -_log_ball(rl.shape[1], reach)
    M = np.array([[1, 1, 0, 0, 0], [0, 0, 1, 0, 0], [0, 0, 0, 1, 0]], dtype=float).T
    theta, _ = _fit(rl, AL, log_u, M, np.ones(len(rl)))
    return float(math.exp(theta[2]))


def _overlap_weights(span: np.ndarray, long: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Weights (P,) of the pairs in the composite likelihood: 1 for a link; for a long pair,
    ``1 / (1 + (c - 1) rho)`` with ``c`` the mean number of long pairs that span each of its
    odometry steps and ``rho`` (P,) the odometry's share of its innovation covariance. Long
    pairs over the same steps share that odometry noise (correlation about ``rho``), so ``c``
    of them carry the evidence of ``c / (1 + (c - 1) rho)`` independent ones; unweighted, the
    fit would count one drift realisation many times over and report a standard error far
    too small."""
    w = np.ones(len(span))
    idx = np.flatnonzero(long)
    if not len(idx):
        return w
    ka, kb = span[idx, 0], span[idx, 1]
    n = int(span.max()) + 2
    diff = np.zeros(n)
    np.add.at(diff, ka + 1, 1.0)  # steps ka+1 .. kb
    np.add.at(diff, kb + 1, -1.0)
    cover = np.cumsum(diff)  # long pairs over step k
    total = np.concatenate([[0.0], np.cumsum(cover)])  # total[k] = sum of cover[0..k-1]
    mean_cover = np.maximum((total[kb + 1] - total[ka + 1]) / np.maximum(kb - ka, 1), 1.0)
    w[idx] = 1.0 / (1.0 + (mean_cover - 1.0) * np.clip(rho[idx], 0.0, 1.0))
    return w
