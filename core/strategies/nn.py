"""Maximum-likelihood nearest neighbour inside the joint gate (DESIGN.md §4 ``nn``)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .base import DetectionInput, FrameContext, Hypotheses, hard_hypotheses, score_each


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
        return hard_hypotheses(ctx, det, g, _most_likely)

    def associate(self, ctx: FrameContext, dets: Sequence[DetectionInput]) -> list[Hypotheses]:
        return score_each(self, ctx, dets)


def _most_likely(log_lik: np.ndarray, C: int) -> int:
    """The gated candidate of the highest likelihood, "new" (``C``) when there is none."""
    return int(np.argmax(log_lik[:-1])) if C else C
