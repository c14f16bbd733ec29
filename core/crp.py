"""Chinese-Restaurant-Process association weights and alpha-divergence tempering
(DESIGN.md §2.2-§2.5).

Every function works on one detection's hypotheses: the gated existing landmarks followed by
"new" as the last entry. Everything is computed in log space.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def crp_log_prior(counts: np.ndarray, alpha: float) -> np.ndarray:
    """log CRP prior over ``C`` existing landmarks with soft counts ``counts`` (C,) plus "new".

    Existing ``j`` has weight ``n_j``, "new" has ``alpha``; normalised over the gated set, so
    the total count of the map cancels (DESIGN.md §2.2).
    """
    w = np.concatenate((np.asarray(counts, dtype=float), (alpha,)))
    return np.log(w) - np.log(w.sum())


def fixed_log_prior(num_candidates: int, null_weight: float) -> np.ndarray:
    """Uniform prior over candidates with a fixed prior weight of "new" (PDA baselines and the
    CRP-off ablation, DESIGN.md §4). With no candidate "new" has all the mass."""
    if num_candidates == 0:
        return np.zeros(1)
    w = np.full(num_candidates + 1, (1.0 - null_weight) / num_candidates)
    w[-1] = null_weight
    return np.log(w)


def log_new_likelihood(sigma_new: float, num_classes: int) -> float:
    """log of the base measure G0 at the detection: an isotropic Gaussian of std
    ``sigma_new`` centred on the detection, times the uniform class likelihood ``1/K``
    (DESIGN.md §2.3)."""
    return float(-1.5 * np.log(2.0 * np.pi * sigma_new**2) - np.log(num_classes))


def posterior(log_prior: np.ndarray, log_lik: np.ndarray, power: float = 1.0) -> np.ndarray:
    """``w ∝ prior * lik**power`` normalised in log space (DESIGN.md §2.4, §2.5)."""
    lw = log_prior + power * log_lik
    w = np.exp(lw - lw.max())
    return w / w.sum()


def normalised_entropy(w: np.ndarray) -> float:
    """Shannon entropy of ``w`` divided by log(len(w)) (0 for a single hypothesis)."""
    if len(w) < 2:
        return 0.0
    p = w[w > 0]
    return float(-(p @ np.log(p)) / np.log(len(w)))


def top_ratio(w: np.ndarray) -> float:
    """Ratio of the largest to the second-largest weight (inf for one hypothesis)."""
    if len(w) < 2:
        return float("inf")
    b, a = np.sort(w)[-2:]
    return float("inf") if b <= 0 else float(a / b)


def is_ambiguous(w: np.ndarray, entropy_threshold: float, ratio_threshold: float) -> bool:
    """Two or more hypotheses and either normalised entropy above ``entropy_threshold`` or
    top-two ratio below ``ratio_threshold`` (DESIGN.md §2.5)."""
    if len(w) < 2:
        return False
    return normalised_entropy(w) > entropy_threshold or top_ratio(w) < ratio_threshold


@dataclass(frozen=True)
class Tempered:
    """Outcome of :func:`temper`: untempered and final weights, whether the untempered
    posterior was ambiguous, whether tempering changed it, the final ``alpha_t``."""

    posterior: np.ndarray
    weights: np.ndarray
    ambiguous: bool
    tempered: bool
    alpha_t: float
    entropy: float


def temper(
    log_prior: np.ndarray,
    log_lik: np.ndarray,
    *,
    enabled: bool,
    entropy_threshold: float,
    ratio_threshold: float,
    alpha_start: float,
    alpha_max: float,
    alpha_step: float,
) -> Tempered:
    """Ambiguity-triggered alpha-divergence tempering (DESIGN.md §2.5).

    When the posterior is ambiguous the weights are recomputed as ``prior * lik**alpha_t``,
    raising ``alpha_t`` from ``alpha_start`` by the factor ``alpha_step`` up to ``alpha_max``
    until it is no longer ambiguous. Raising the likelihood to a power > 1 sharpens the
    evidence relative to the popularity prior; the weight of the most likely hypothesis can
    only grow with ``alpha_t`` (d/da log w_top = log l_top - E_w[log l] >= 0).
    """
    w0 = posterior(log_prior, log_lik)
    entropy0 = normalised_entropy(w0)  # once: is_ambiguous's test and the record's value
    amb = len(w0) >= 2 and (entropy0 > entropy_threshold or top_ratio(w0) < ratio_threshold)
    if not (enabled and amb):
        return Tempered(w0, w0, amb, False, 1.0, entropy0)
    a = alpha_start
    while True:
        w = posterior(log_prior, log_lik, a)
        if not is_ambiguous(w, entropy_threshold, ratio_threshold) or a >= alpha_max:
            break
        a = min(a * alpha_step, alpha_max)
    return Tempered(w0, w, amb, True, float(a), entropy0)
