"""Joint compatibility branch and bound over each frame's detections (DESIGN.md §4 ``jcbb``,
Neira & Tardós 2001).

The joint innovation of a set of pairings (detection i, landmark j) is tested against
``chi2(3k, gate_probability)``. Its covariance is block-diagonal in the landmarks' and the
detections' own covariances plus the pose uncertainty shared by every detection of the frame
(``pose_inflation`` on every block, including the off-diagonal ones): that shared term is what
makes the test joint. The search maximises the number of pairings, breaking ties by joint
Mahalanobis distance, with a node budget per frame (the best hypothesis so far is kept when
the budget runs out). Unpaired detections start new landmarks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from .base import DetectionInput, FrameContext, Hypotheses, one_hot


@dataclass
class JCBBStrategy:
    gate_probability: float
    pose_inflation: float
    max_nodes: int = 20000
    name: str = "jcbb"
    soft_update: bool = False
    mixture_factor: bool = False
    null_component: bool = False
    budget_exhausted: int = 0

    def score(self, ctx: FrameContext, det: DetectionInput, exclude: set[int]) -> Hypotheses:
        g = ctx.gate(det, exclude)
        log_sem = np.log(np.maximum(g.semantic, 1e-300))
        log_lik = np.append(g.log_geometric + log_sem, ctx.log_new_likelihood)
        C = len(g.indices)
        w = one_hot(C + 1, C)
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
        hyps = [self.score(ctx, d, set()) for d in dets]
        if not hyps:
            return hyps
        means = ctx.means
        covs = ctx.covs
        order = sorted(range(len(hyps)), key=lambda i: len(hyps[i].cand))
        P = self.pose_inflation * np.eye(3)
        thresholds = [0.0] + [
            float(chi2.ppf(self.gate_probability, 3 * k)) for k in range(1, len(hyps) + 1)
        ]
        best: dict = {"pairs": 0, "d2": np.inf, "assign": {}}
        nodes = 0

        def joint_d2(assign: dict[int, int]) -> float:
            items = list(assign.items())
            k = len(items)
            nu = np.empty(3 * k)
            S = np.empty((3 * k, 3 * k))
            for a, (i, j) in enumerate(items):
                det = hyps[i].det
                nu[3 * a : 3 * a + 3] = det.zw - means[j]
                for b, (_i2, _j2) in enumerate(items):
                    S[3 * a : 3 * a + 3, 3 * b : 3 * b + 3] = P
                S[3 * a : 3 * a + 3, 3 * a : 3 * a + 3] = covs[j] + det.Rw
            return float(nu @ np.linalg.solve(S, nu))

        def search(pos: int, assign: dict[int, int], used: set[int], d2: float) -> None:
            nonlocal nodes
            nodes += 1
            if nodes > self.max_nodes:
                return
            if pos == len(order):
                pairs = len(assign)
                if pairs > best["pairs"] or (pairs == best["pairs"] and d2 < best["d2"]):
                    best.update(pairs=pairs, d2=d2, assign=dict(assign))
                return
            remaining = len(order) - pos
            if len(assign) + remaining < best["pairs"]:
                return
            i = order[pos]
            h = hyps[i]
            for c in np.argsort(h.d2):
                j = int(h.cand[c])
                if j in used:
                    continue
                assign[i] = j
                jd2 = joint_d2(assign)
                if jd2 <= thresholds[len(assign)]:
                    used.add(j)
                    search(pos + 1, assign, used, jd2)
                    used.discard(j)
                del assign[i]
            if len(assign) + remaining - 1 >= best["pairs"]:
                search(pos + 1, assign, used, d2)

        search(0, {}, set(), 0.0)
        if nodes > self.max_nodes:
            self.budget_exhausted += 1
        for i, h in enumerate(hyps):
            j = best["assign"].get(i)
            C = len(h.cand)
            k = C if j is None else int(np.flatnonzero(h.cand == j)[0])
            h.weights = one_hot(C + 1, k)
            h.posterior = h.weights
        return hyps
