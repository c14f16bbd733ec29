"""Maximum-likelihood nearest neighbour inside the joint gate (DESIGN.md §4 ``nn``)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .base import DetectionInput, FrameContext, Hypotheses, one_hot, score_each


@dataclass
class NearestNeighbourStrategy:
    """The gated candidate with the highest likelihood ``N(zw; mu, S) * c_ij``; a new
    landmark when nothing passes the gate. Hard decisions, single-component factors."""

    name: str = "nn"
    soft_update: bool = False
    mixture_factor: bool = False
    null_component: bool = False

    def score(self, ctx: FrameContext, det: DetectionInput, exclude: set[int]) -> Hypotheses:
        g = ctx.gate(det, exclude)
        log_sem = np.log(np.maximum(g.semantic, 1e-300))
        log_lik = np.append(g.log_geometric + log_sem, ctx.log_new_likelihood)
        C = len(g.indices)
        k = int(np.argmax(log_lik[:-1])) if C else C
        w = one_hot(C + 1, k)
        prior = np.full(C + 1, -np.log(C + 1))
        return Hypotheses(
            det=det,
            cand=g.indices,
            d2=g.d2,
            log_geo=g.log_geometric,
            log_sem=log_sem,
            log_prior=prior,
            log_lik=log_lik,
            posterior=w,
            weights=w,
        )

    def associate(self, ctx: FrameContext, dets: Sequence[DetectionInput]) -> list[Hypotheses]:
        return score_each(self, ctx, dets)
