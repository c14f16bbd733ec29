"""The noise model's covariances, likelihood and NIS statistics (steps 2-4 of :mod:`.`)."""

from __future__ import annotations

import math

import numpy as np
from scipy.special import gammaln


# ---------------------------------------------------------------------- the fit (step 3)
def _covariances(theta: np.ndarray, A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``S`` (P, d, d) and ``dS/dtheta_c`` (4, P, d, d) for the log-scales ``theta[:3]`` and
    ``theta[4]`` (the long pairs' extra detection scale, on ``A[4]``); ``A`` (5, P, d, d)
    holds the terms one after the other (:func:`_by_term`), so that every term is one
    contiguous block."""
    sr, st, kap = np.exp(theta[:3])
    kv = math.exp(theta[4])
    x = math.sqrt(sr * st)
    S = sr * A[0] + st * A[1] + x * A[2] + kap * A[3] + kv * A[4]
    dS = np.stack(
        [
            sr * A[0] + 0.5 * x * A[2],
            st * A[1] + 0.5 * x * A[2],
            kap * A[3],
            kv * A[4],
        ]
    )
    return S, dS


def _by_term(A: np.ndarray) -> np.ndarray:
    """``A`` (P, 5, d, d) as (5, P, d, d), each term contiguous (what :func:`_covariances`
    takes)."""
    return np.ascontiguousarray(np.moveaxis(A, 1, 0))


def _log_ball(dim: int, radius: float) -> float:
    """``log`` of the volume of a ``dim``-ball of ``radius``."""
    return 0.5 * dim * math.log(math.pi) - float(gammaln(0.5 * dim + 1)) + dim * math.log(radius)


def _inv_det(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse and determinant of a stack (P, d, d), d <= 3, in closed form (numpy's batched
    LAPACK calls cost more than the arithmetic for thousands of tiny matrices)."""
    d = S.shape[-1]
    if d == 1:
        det = S[:, 0, 0]
        return (1.0 / det)[:, None, None], det
    if d == 2:
        a, b, c, e = S[:, 0, 0], S[:, 0, 1], S[:, 1, 0], S[:, 1, 1]
        det = a * e - b * c
        inv = np.stack([np.stack([e, -b], -1), np.stack([-c, a], -1)], -2) / det[:, None, None]
        return inv, det
    if d != 3:
        return np.linalg.inv(S), np.linalg.det(S)
    a = S
    c00 = a[:, 1, 1] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 1]
    c01 = a[:, 1, 2] * a[:, 2, 0] - a[:, 1, 0] * a[:, 2, 2]
    c02 = a[:, 1, 0] * a[:, 2, 1] - a[:, 1, 1] * a[:, 2, 0]
    det = a[:, 0, 0] * c00 + a[:, 0, 1] * c01 + a[:, 0, 2] * c02
    adj = np.empty_like(S)
    adj[:, 0, 0] = c00
    adj[:, 1, 0] = c01
    adj[:, 2, 0] = c02
    adj[:, 0, 1] = a[:, 0, 2] * a[:, 2, 1] - a[:, 0, 1] * a[:, 2, 2]
    adj[:, 1, 1] = a[:, 0, 0] * a[:, 2, 2] - a[:, 0, 2] * a[:, 2, 0]
    adj[:, 2, 1] = a[:, 0, 1] * a[:, 2, 0] - a[:, 0, 0] * a[:, 2, 1]
    adj[:, 0, 2] = a[:, 0, 1] * a[:, 1, 2] - a[:, 0, 2] * a[:, 1, 1]
    adj[:, 1, 2] = a[:, 0, 2] * a[:, 1, 0] - a[:, 0, 0] * a[:, 1, 2]
    adj[:, 2, 2] = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
    return adj / det[:, None, None], det


def _nll(
    phi: np.ndarray,
    M: np.ndarray,
    base: np.ndarray,
    r: np.ndarray,
    A: np.ndarray,
    log_u: float,
    w: np.ndarray,
) -> tuple[float, np.ndarray]:
    """Weighted negative log-likelihood of the mixture at ``theta = base + M phi`` (``theta``
    the log-scales rotation, translation, detection and the outliers' logit; ``w`` (P,) the
    pairs' weights) and its gradient in ``phi``. ``A`` (5, P, d, d) as :func:`_covariances`
    takes it; ``S`` and the gradient are each one product with the terms laid out as rows."""
    theta = base + M @ phi
    sr, st, kap = np.exp(theta[:3])
    kv = math.exp(theta[4])
    x = math.sqrt(sr * st)
    flat = A.reshape(5, -1)
    S = (np.array([sr, st, x, kap, kv]) @ flat).reshape(A.shape[1:])
    dim = r.shape[1]
    Sinv, det = _inv_det(S)
    if not np.all(det > 0):
        return math.inf, np.zeros(len(phi))
    u = np.einsum("pij,pj->pi", Sinv, r)
    nis = np.einsum("pi,pi->p", u, r)
    log_g = -0.5 * nis - 0.5 * np.log(det) - 0.5 * dim * math.log(2 * math.pi)
    eps = 1.0 / (1.0 + math.exp(-theta[3]))
    a = math.log1p(-eps) + log_g
    b = math.log(eps) + log_u
    ll = np.logaddexp(a, b)
    gam = np.exp(a - ll)  # inlier responsibility
    # d log_g / dS = -0.5 (S^-1 - u u^T), weighted by the responsibility
    G = (-0.5 * w * gam)[:, None, None] * (Sinv - u[:, :, None] * u[:, None, :])
    gA = flat @ G.reshape(-1)  # dS/dtheta_c is a combination of the terms (_covariances)
    grad = np.empty(5)
    grad[0] = sr * gA[0] + 0.5 * x * gA[2]
    grad[1] = st * gA[1] + 0.5 * x * gA[2]
    grad[2] = kap * gA[3]
    grad[3] = float(np.sum(w * ((1.0 - gam) - eps)))
    grad[4] = kv * gA[4]
    return -float(w @ ll), -(M.T @ grad)


def _pair_shares(theta: np.ndarray, A: np.ndarray) -> np.ndarray:
    """The odometry's share (P,) of ``tr S`` of each pair at ``theta``."""
    S, _ = _covariances(theta, A)
    tr = np.trace(S, axis1=1, axis2=2)
    det = math.exp(theta[2]) * A[3] + math.exp(theta[4]) * A[4]
    return 1.0 - np.trace(det, axis1=1, axis2=2) / tr


def _informative_axes(r: np.ndarray) -> np.ndarray:
    """Innovation axes with evidence (module docstring, step 2): not identically zero."""
    rms = np.sqrt(np.mean(r**2, axis=0))
    return np.flatnonzero(rms > 1e-9 * max(float(rms.max()), 1e-300))


def _mean_nis(r: np.ndarray, S: np.ndarray) -> float:
    if not len(r):
        return math.nan
    return float(np.mean(np.einsum("pi,pij,pj->p", r, _inv_det(S)[0], r)))


def _odometry_share(theta: np.ndarray, A: np.ndarray) -> float:
    """Mean share of the odometry in ``tr S`` over the pairs ``A`` at ``theta``."""
    return float(np.mean(_pair_shares(theta, A))) if A.shape[1] else 0.0
