"""Ground-truth association, the accuracy limit (DESIGN.md §4 ``oracle``)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from .base import DetectionInput, FrameContext, Hypotheses, hard_hypotheses, score_each


class OracleError(ValueError):
    """The data has no ground-truth landmark ids, so the oracle cannot run."""


@dataclass
class OracleStrategy:
    """Each detection goes to the landmark made for its ground-truth id (born at the first
    sighting); false positives are rejected. The geometric and semantic terms of the chosen
    landmark are still computed (without the gate) so its record is comparable."""

    name: str = "oracle"
    soft_update: bool = False
    mixture_factor: bool = False
    null_component: bool = False

    def score(self, ctx: FrameContext, det: DetectionInput, exclude: set[int]) -> Hypotheses:
        if not det.has_gt:
            raise OracleError(
                f"frame {ctx.frame} detection {det.index}: no ground-truth id "
                "(gt_landmark); the oracle strategy needs annotated data"
            )
        j = ctx.gt_to_landmark.get(det.gt_landmark) if det.gt_landmark is not None else None
        if j is not None and j in exclude:
            j = None
        g = ctx.gate(det, exclude, only=j)
        # the ground-truth landmark when it exists (then the only candidate), else "new": a
        # first sighting starts its own landmark even when others pass its gate (they stay
        # in the record as candidates)
        pick_new = j is None
        return hard_hypotheses(
            ctx, det, g, lambda log_lik, C: C if pick_new else 0, det.gt_landmark is None
        )

    def associate(self, ctx: FrameContext, dets: Sequence[DetectionInput]) -> list[Hypotheses]:
        return score_each(self, ctx, dets)
