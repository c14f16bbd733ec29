"""Joint compatibility branch and bound over each frame's detections (DESIGN.md §4 ``jcbb``,
Neira & Tardós 2001).

The joint innovation of a set of pairings (detection i, landmark j) is tested against
``chi2(3k, gate_probability)``. Its covariance is block-diagonal in the landmarks' and the
detections' own covariances plus the pose uncertainty shared by every detection of the frame
(``J_a P J_b^T`` with ``J_a = R_wb [-[z_a]x, I]`` the Jacobian of the world position of
detection ``a`` with respect to the pose, and ``P`` the predicted pose's marginal covariance
from iSAM2): that shared term is what makes the test joint. The search maximises the number
of pairings (trying each detection's candidates from the most likely, geometric times
semantic), breaking ties by the joint Mahalanobis distance minus twice the log semantic
compatibilities (so co-located landmarks of different classes are told apart), with a node
budget per frame (the best hypothesis so far is kept when the budget runs out). Unpaired
detections start new landmarks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from .base import DetectionInput, FrameContext, Hypotheses, hard_hypotheses, one_hot


@dataclass
class JCBBStrategy:
    gate_probability: float
    pose_inflation: float
    max_nodes: int = 500
    name: str = "jcbb"
    soft_update: bool = False
    mixture_factor: bool = False
    null_component: bool = False
    budget_exhausted: int = 0
    needs_pose_covariance: bool = True

    def score(self, ctx: FrameContext, det: DetectionInput, exclude: set[int]) -> Hypotheses:
        g = ctx.gate(det, exclude)
        # "new" until the search of associate() sets the weights
        return hard_hypotheses(ctx, det, g, lambda log_lik, C: C)

    def associate(self, ctx: FrameContext, dets: Sequence[DetectionInput]) -> list[Hypotheses]:
        hyps = [self.score(ctx, d, set()) for d in dets]
        # only detections with gated candidates take part; order: fewest candidates first
        order = sorted(
            (i for i, h in enumerate(hyps) if len(h.cand)), key=lambda i: len(hyps[i].cand)
        )
        if not order:
            return hyps
        n = len(order)
        infl = self.pose_inflation * np.eye(3)
        if ctx.pose_covariance is not None and ctx.T_world_body is not None:
            R_wb = ctx.T_world_body[:3, :3]
            J = {}
            for i in order:
                zx, zy, zz = hyps[i].det.z
                skew = np.array([[0.0, -zz, zy], [zz, 0.0, -zx], [-zy, zx, 0.0]])
                J[i] = R_wb @ np.hstack([-skew, np.eye(3)])
            P6 = ctx.pose_covariance
        else:
            J, P6 = {}, None
        thresholds = [0.0] + [
            float(chi2.ppf(self.gate_probability, 3 * k)) for k in range(1, n + 1)
        ]
        best_pairs, best_d2, best_assign = 0, np.inf, {}
        nodes = 0

        def joint_d2(items: list[tuple[int, int]]) -> float:
            k = len(items)
            di = [i for i, _ in items]
            lj = [j for _, j in items]
            nu = (np.array([hyps[i].det.zw for i in di]) - ctx.means[lj]).reshape(-1)
            if P6 is not None:
                Jall = np.vstack([J[i] for i in di])
                S = Jall @ P6 @ Jall.T
                blocks = ctx.covs[lj] + np.array([hyps[i].det.Rw for i in di]) - infl
            else:  # no pose covariance: the isotropic pose inflation is the shared term
                S = np.tile(infl, (k, k))
                blocks = ctx.covs[lj] + np.array([hyps[i].det.Rw for i in di]) - infl
            for a in range(k):
                S[3 * a : 3 * a + 3, 3 * a : 3 * a + 3] += blocks[a]
            return float(nu @ np.linalg.solve(S, nu))

        def search(
            pos: int, items: list[tuple[int, int]], used: set[int], d2: float, sem: float
        ) -> None:
            nonlocal nodes, best_pairs, best_d2, best_assign
            nodes += 1
            if nodes > self.max_nodes:
                return
            if pos == n:
                cost = d2 - 2.0 * sem
                if len(items) > best_pairs or (len(items) == best_pairs and cost < best_d2):
                    best_pairs, best_d2, best_assign = len(items), cost, dict(items)
                return
            if len(items) + (n - pos) < best_pairs:
                return
            h = hyps[order[pos]]
            for c in np.argsort(-(h.log_geo + h.log_sem)):  # most likely first
                j = int(h.cand[c])
                if j in used:
                    continue
                items.append((order[pos], j))
                jd2 = joint_d2(items)
                if jd2 <= thresholds[len(items)]:
                    used.add(j)
                    search(pos + 1, items, used, jd2, sem + float(h.log_sem[c]))
                    used.discard(j)
                items.pop()
                if nodes > self.max_nodes:
                    return
            # leave this detection unpaired only if that can still beat the best
            if len(items) + (n - pos - 1) >= best_pairs:
                search(pos + 1, items, used, d2, sem)

        search(0, [], set(), 0.0, 0.0)
        if nodes > self.max_nodes:
            self.budget_exhausted += 1
        for i, h in enumerate(hyps):
            j = best_assign.get(i)
            C = len(h.cand)
            k = C if j is None else int(np.flatnonzero(h.cand == j)[0])
            h.weights = one_hot(C + 1, k)
            h.posterior = h.weights
        return hyps
