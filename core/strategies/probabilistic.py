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

from ..crp import crp_log_prior, fixed_log_prior, temper
from .base import DetectionInput, FrameContext, Hypotheses, score_each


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
        g = ctx.gate(det, exclude)
        cand = g.indices
        log_sem = np.log(np.maximum(g.semantic, 1e-300))
        if self.use_crp:
            log_prior = crp_log_prior(ctx.counts[cand], self.alpha)
        else:
            log_prior = fixed_log_prior(len(cand), self.fixed_null_weight)
        log_lik = np.concatenate((g.log_geometric + log_sem, (ctx.log_new_likelihood,)))
        t = temper(
            log_prior,
            log_lik,
            enabled=self.tempering,
            entropy_threshold=self.ambiguity_entropy,
            ratio_threshold=self.ambiguity_ratio,
            alpha_start=self.tempering_alpha,
            alpha_max=self.tempering_alpha_max,
            alpha_step=self.alpha_step,
        )
        return Hypotheses(
            det=det,
            cand=cand,
            d2=g.d2,
            log_geo=g.log_geometric,
            log_sem=log_sem,
            log_prior=log_prior,
            log_lik=log_lik,
            posterior=t.posterior,
            weights=t.weights,
            ambiguous=t.ambiguous,
            tempered=t.tempered,
            alpha_t=t.alpha_t,
            entropy=t.entropy,
        )

    def associate(self, ctx: FrameContext, dets: Sequence[DetectionInput]) -> list[Hypotheses]:
        return score_each(self, ctx, dets)
