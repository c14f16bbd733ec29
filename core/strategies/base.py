"""The association-strategy protocol shared by BPDA-GMM and the baselines (DESIGN.md §4).

A strategy scores the hypotheses of every detection of a frame; the estimator does the rest
(per-frame exclusivity, the landmark update, the back-end factor, confirmation), so every
strategy runs on exactly the same pipeline.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..gating import GateResult


@dataclass
class DetectionInput:
    """One detection prepared for association: world position ``zw`` (3,), world covariance
    ``Rw`` (3, 3) (with pose inflation), its inverse, class probabilities ``s`` (K,), and the
    ground-truth id when the data has one. ``index`` is the detection's index in its
    source list (the export's and the records' index); ``slot`` its position in the frame."""

    index: int
    slot: int
    z: np.ndarray
    R: np.ndarray
    zw: np.ndarray
    Rw: np.ndarray
    Rw_inv: np.ndarray
    s: np.ndarray
    gt_landmark: int | None
    has_gt: bool


@dataclass
class Hypotheses:
    """Scored hypotheses of one detection: ``cand`` (C,) landmark ids, then "new" last in
    every (C + 1,) array. ``weights`` is the final posterior (tempered when tempering fired).
    ``reject`` marks a detection the strategy refuses to use (the oracle's false positives)."""

    det: DetectionInput
    cand: np.ndarray
    d2: np.ndarray
    log_geo: np.ndarray
    log_sem: np.ndarray
    log_prior: np.ndarray
    log_lik: np.ndarray
    posterior: np.ndarray
    weights: np.ndarray
    ambiguous: bool = False
    tempered: bool = False
    alpha_t: float = 1.0
    entropy: float = 0.0
    reject: bool = False
    excluded: set[int] = field(default_factory=set)

    @property
    def dominant(self) -> int | None:
        """Landmark id of the largest weight, or ``None`` when "new" wins."""
        k = int(np.argmax(self.weights))
        return None if k == len(self.cand) else int(self.cand[k])

    @property
    def dominant_weight(self) -> float:
        return float(np.max(self.weights))

    @property
    def new_weight(self) -> float:
        return float(self.weights[-1])


class Gate(Protocol):
    """Returns the gated candidates of a detection, excluding the landmark ids in
    ``exclude``. With ``only`` set, returns exactly that landmark's terms without applying the
    gate thresholds (the oracle's chosen landmark); ``only=None`` with nothing to return is
    an empty result."""

    def __call__(
        self, det: DetectionInput, exclude: set[int], only: int | None = None
    ) -> GateResult: ...


@dataclass(frozen=True)
class FrameContext:
    """What a strategy may look at: the frame index, the gate, the map's soft counts
    ``counts`` (N,), means (N, 3) and covariances (N, 3, 3) indexed by landmark id, and the
    map id of each ground-truth id seen so far (for the oracle)."""

    frame: int
    gate: Gate
    counts: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    gt_to_landmark: dict[int, int]
    log_new_likelihood: float
    T_world_body: np.ndarray | None = None
    pose_covariance: np.ndarray | None = None
    """6x6 covariance of the predicted pose (tangent order rx..tz, body frame); only computed
    for strategies that ask for it (``needs_pose_covariance``)."""


class AssociationStrategy(Protocol):
    """How a strategy scores hypotheses and how its decisions reach the map and back-end.

    ``soft_update``: every candidate with weight >= min_component_weight updates its landmark
    with its weight (PDA); otherwise only the dominant one, with weight 1.
    ``mixture_factor``: the back-end factor has every kept candidate as a component;
    otherwise only the dominant one. ``null_component``: the factor has the null component.
    """

    name: str
    soft_update: bool
    mixture_factor: bool
    null_component: bool

    def score(self, ctx: FrameContext, det: DetectionInput, exclude: set[int]) -> Hypotheses: ...

    def associate(self, ctx: FrameContext, dets: Sequence[DetectionInput]) -> list[Hypotheses]: ...


def resolve_exclusive(
    strategy: AssociationStrategy,
    ctx: FrameContext,
    hyps: list[Hypotheses],
    max_rounds: int = 50,
) -> list[Hypotheses]:
    """One landmark is the dominant association of at most one detection per frame
    (DESIGN.md §2.6): the detection with the higher weight keeps it, the other is decided
    again without it, until no landmark is claimed twice."""
    for _ in range(max_rounds):
        claims: dict[int, list[int]] = {}
        for i, h in enumerate(hyps):
            d = None if h.reject else h.dominant
            if d is not None:
                claims.setdefault(d, []).append(i)
        conflicts = {j: idx for j, idx in claims.items() if len(idx) > 1}
        if not conflicts:
            return hyps
        for j, idx in conflicts.items():
            idx.sort(key=lambda i: hyps[i].dominant_weight, reverse=True)
            for i in idx[1:]:
                excl = hyps[i].excluded | {j}
                hyps[i] = strategy.score(ctx, hyps[i].det, excl)
                hyps[i].excluded = excl
    return hyps


def one_hot(n: int, k: int) -> np.ndarray:
    w = np.zeros(n)
    w[k] = 1.0
    return w


def hard_hypotheses(
    ctx: FrameContext,
    det: DetectionInput,
    g: GateResult,
    pick: Callable[[np.ndarray, int], int],
    reject: bool = False,
) -> Hypotheses:
    """The hypotheses of a hard decision (the baselines of DESIGN.md §4): the gated terms of
    ``g`` under a uniform prior, all weight on hypothesis ``pick(log_lik, C)`` (``C``, the
    number of candidates, is "new")."""
    log_sem = np.log(np.maximum(g.semantic, 1e-300))
    log_lik = np.append(g.log_geometric + log_sem, ctx.log_new_likelihood)
    C = len(g.indices)
    w = one_hot(C + 1, pick(log_lik, C))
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
        reject=reject,
    )


def score_each(
    strategy: AssociationStrategy, ctx: FrameContext, dets: Sequence[DetectionInput]
) -> list[Hypotheses]:
    """Score every detection independently, then resolve per-frame exclusivity."""
    hyps = [strategy.score(ctx, d, set()) for d in dets]
    return resolve_exclusive(strategy, ctx, hyps)
