"""BPDA-GMM and the fixed-null-weight PDA baselines (DESIGN.md §2.2-§2.5, §4).

One scorer with three switches covers ``bpda-gmm`` (CRP prior, tempering, soft update,
max-mixture factor), its ablations, ``pda-fixed`` (uniform prior with a fixed null weight,
soft update, the dominant component in the back-end) and ``maxmix-fixed`` (same weights,
hard update, max-mixture factor over all candidates).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..crp import Tempered, temper
from .base import DetectionInput, FrameContext, Hypotheses, resolve_exclusive


@dataclass
class ProbabilisticStrategy:
    """CRP- or fixed-prior posterior over gated candidates plus "new"."""

    name: str
    use_crp: bool
    alpha: float
    fixed_null_weight: float
    tempering: bool
    ambiguity_entropy: float
    ambiguity_ratio: float
    tempering_alpha: float
    tempering_alpha_max: float
    alpha_step: float
    soft_update: bool
    mixture_factor: bool
    null_component: bool = True

    def score(self, ctx: FrameContext, det: DetectionInput, exclude: set[int]) -> Hypotheses:
        """The hypotheses of one detection without the landmarks in ``exclude``."""
        return self.score_frame(ctx, [det], [exclude])[0]

    def associate(self, ctx: FrameContext, dets: Sequence[DetectionInput]) -> list[Hypotheses]:
        return resolve_exclusive(self, ctx, self.score_frame(ctx, dets))

    def score_frame(
        self,
        ctx: FrameContext,
        dets: Sequence[DetectionInput],
        excludes: Sequence[set[int]] | None = None,
    ) -> list[Hypotheses]:
        """The hypotheses of every detection of a frame (without the landmarks in
        ``excludes[i]`` for detection ``i``; none by default) in one vectorised pass: the CRP
        or fixed prior, the likelihoods and the posterior (DESIGN.md §2.2-§2.5) of
        :mod:`..crp`, on a ``(D, C_max + 1)`` table whose row
        ``i`` holds detection ``i``'s ``C_i`` candidates then "new" in column ``C_i`` (the
        rest is padding: prior weight 0, likelihood ``-inf``). Per-detection numpy calls on
        a handful of hypotheses cost more than the arithmetic; this makes one call per
        frame. Only ambiguous detections, when tempering is on, go through :func:`temper`
        one by one. Each detection's arrays are views of the table's rows."""
        D = len(dets)
        if D == 0:
            return []
        if excludes is None:
            gates = [ctx.gate(det, set()) for det in dets]
        else:
            gates = [ctx.gate(det, ex) for det, ex in zip(dets, excludes, strict=True)]
        C = np.fromiter((len(g.indices) for g in gates), dtype=np.int64, count=D)
        n = C + 1  # hypotheses per detection
        width = int(n.max())
        rows = np.repeat(np.arange(D), C)
        cols = np.arange(len(rows)) - np.repeat(np.cumsum(C) - C, C)
        col = np.arange(width)
        valid = col[None, :] < n[:, None]
        empty = np.zeros(0)
        if len(rows):
            cand_flat = np.concatenate([g.indices for g in gates])
            geo_flat = np.concatenate([g.log_geometric for g in gates])
            sem_flat = np.log(np.maximum(np.concatenate([g.semantic for g in gates]), 1e-300))
        else:
            cand_flat = np.zeros(0, dtype=np.int64)
            geo_flat = sem_flat = empty
        new_col = np.arange(D), C
        with np.errstate(divide="ignore"):
            if self.use_crp:
                w = np.zeros((D, width))
                w[rows, cols] = np.asarray(ctx.counts, dtype=float)[cand_flat]
                w[new_col] = self.alpha
                log_prior = np.log(w) - np.log(w.sum(axis=1, keepdims=True))
            else:  # fixed_log_prior: uniform candidates, null weight on "new" (all if alone)
                nw = self.fixed_null_weight
                share = np.log((1.0 - nw) / np.maximum(C, 1))
                log_prior = np.where(valid, share[:, None], -np.inf)
                log_prior[new_col] = np.where(C > 0, np.log(nw), 0.0)
        log_lik = np.full((D, width), -np.inf)
        log_lik[rows, cols] = geo_flat + sem_flat
        log_lik[new_col] = ctx.log_new_likelihood
        lw = log_prior + log_lik  # -inf in the padding
        post = np.exp(lw - lw.max(axis=1, keepdims=True))
        post /= post.sum(axis=1, keepdims=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            plogp = np.where(post > 0, post * np.log(np.where(post > 0, post, 1.0)), 0.0)
            entropy = np.where(n >= 2, -plogp.sum(axis=1) / np.log(np.maximum(n, 2)), 0.0)
            top2 = np.sort(post, axis=1)[:, -2:] if width >= 2 else np.ones((D, 2))
            ratio = np.where(top2[:, 0] > 0, top2[:, 1] / top2[:, 0], np.inf)
        ambiguous = (n >= 2) & ((entropy > self.ambiguity_entropy) | (ratio < self.ambiguity_ratio))
        starts = np.cumsum(C) - C
        out: list[Hypotheses] = []
        for i, det in enumerate(dets):
            c, k = int(C[i]), int(n[i])
            a = int(starts[i])
            lp, ll, p = log_prior[i, :k], log_lik[i, :k], post[i, :k]
            amb = bool(ambiguous[i])
            weights, tempered, alpha_t = p, False, 1.0
            if amb and self.tempering:
                t = self._temper(lp, ll)
                weights, tempered, alpha_t = t.weights, t.tempered, t.alpha_t
            g = gates[i]
            out.append(
                Hypotheses(
                    det=det,
                    cand=g.indices,
                    d2=g.d2,
                    log_geo=g.log_geometric,
                    log_sem=sem_flat[a : a + c],
                    log_prior=lp,
                    log_lik=ll,
                    posterior=p,
                    weights=weights,
                    ambiguous=amb,
                    tempered=tempered,
                    alpha_t=alpha_t,
                    entropy=float(entropy[i]),
                )
            )
        return out

    def _temper(self, log_prior: np.ndarray, log_lik: np.ndarray) -> Tempered:
        """Ambiguity-triggered tempering of one detection with this strategy's settings."""
        return temper(
            log_prior,
            log_lik,
            enabled=self.tempering,
            entropy_threshold=self.ambiguity_entropy,
            ratio_threshold=self.ambiguity_ratio,
            alpha_start=self.tempering_alpha,
            alpha_max=self.tempering_alpha_max,
            alpha_step=self.alpha_step,
        )
