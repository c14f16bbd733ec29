"""Loop-closure acceptance by plausibility and pairwise consistency (docs/loop-closure.md,
"Acceptance"; an extension of DESIGN.md §2).

A candidate closure is a set of (recent landmark, old landmark) pairs and the yaw + translation
correction they imply (:mod:`.revisit`). It is accepted only when it is

- **plausible**: the correction is a likely value of the odometry's error accumulated since the
  matched old landmarks were last seen. :class:`DriftTrack` keeps the running sum of every
  odometry step's covariance moved into the world (``C(t) = sum_i Ad(T_i) Q_i Ad(T_i)^T``, as
  in :mod:`.relative_uncertainty`, with the covariances the estimator uses, rescaled when the
  noise calibration switches models, DESIGN.md §2.9). ``C(now) - C(f)`` expressed at the
  current position with world axes is the uncertainty ``P_w`` of the current pose relative to
  the pose of frame ``f``. A single pair is plausible when the displacement of its two
  landmarks passes a chi-square gate on ``J P_w J^T + Sigma_src + Sigma_dst``
  (:func:`plausible_pairs`); the correction when its four degrees of freedom
  ``(psi, delta)`` pass a chi-square gate on the matching block of ``P_w``
  (:func:`correction_d2`);
- **consistent**: in the manner of PCM (Mangelson et al., 2018) and CLIPPER (Lusk et al.,
  2021), two pairs ``(i, a)``, ``(j, b)`` are consistent when the distances between their
  sources equal those between their targets, ``|s_j - s_i|`` against ``|t_b - t_a|`` in the
  horizontal plane and ``z_j - z_i`` against ``z_b - z_a`` (the invariants of a yaw +
  translation), within a chi-square bound of their covariances (:func:`consistency_graph`).
  The accepted set is a maximum clique of that graph (:func:`max_clique`), refined by a least
  squares fit; no second, distinct consistent clique (a different correction) of comparable
  size may exist, else the decision is deferred (:func:`assess_closure`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import chi2

from .geometry import adjoint
from .revisit import fit_yaw_translation, yaw_matrix

_SEL4 = np.array([2, 3, 4, 5])  # yaw, tx, ty, tz in GTSAM's tangent order (rx..tz)


class ClosureConsistencyError(ValueError):
    """Inputs of a closure test with inconsistent shapes."""


class Outcome(StrEnum):
    """What became of a candidate closure (docs/loop-closure.md, "Records")."""

    ACCEPTED = "accepted"  # plausible, consistent, unambiguous (and confirmed, if required)
    UNCONFIRMED = "unconfirmed"  # passed, waiting for the next search to find it again
    AMBIGUOUS = "ambiguous"  # a distinct consistent clique of comparable size: deferred
    IMPLAUSIBLE = "implausible"  # the correction fails the drift chi-square test
    TOO_FEW = "too_few"  # fewer than min_inliers (or min_inlier_fraction) after refinement
    YAW = "yaw"  # the fitted heading correction exceeds max_yaw


# ---------------------------------------------------------------------------- drift
class DriftTrack:
    """Running sum of the odometry covariance in the world, per frame (module docstring).

    The rotation block, the translation block and the cross blocks of every step are summed
    separately, so that a change of the odometry model by variance factors ``(rotation,
    translation)`` (:meth:`rescale`) is exact: ``D Q D`` with ``D = diag(sqrt(r) I, sqrt(t) I)``
    scales the three parts by ``r``, ``t`` and ``sqrt(r t)``."""

    def __init__(self, capacity: int = 1024) -> None:
        self._n = 0
        self._frames = np.zeros(capacity, dtype=np.int64)
        self._S = np.zeros((3, capacity, 6, 6))  # cumulative rr, tt, cross parts
        self._scale = np.ones(3)

    def __len__(self) -> int:
        return self._n

    def push(self, frame: int, T_world_body: np.ndarray, Q: np.ndarray | None) -> None:
        """Add frame ``frame`` (increasing) reached by a step of covariance ``Q`` (6, 6) that
        ends at ``T_world_body``; ``Q=None`` for the first frame."""
        if self._n == len(self._frames):
            cap = 2 * len(self._frames)
            self._frames = np.resize(self._frames, cap)
            S = np.zeros((3, cap, 6, 6))
            S[:, : self._n] = self._S[:, : self._n]
            self._S = S
        prev = self._S[:, self._n - 1] if self._n else np.zeros((3, 6, 6))
        cur = prev.copy()
        if Q is not None:
            Q = np.asarray(Q, dtype=float)
            Ad = adjoint(T_world_body)
            parts = np.zeros((3, 6, 6))
            parts[0, :3, :3] = Q[:3, :3]
            parts[1, 3:, 3:] = Q[3:, 3:]
            parts[2, :3, 3:], parts[2, 3:, :3] = Q[:3, 3:], Q[3:, :3]
            # the stored sums are in stated units: undo the current scale of this step
            cur += (Ad @ parts @ Ad.T) / self._scale[:, None, None]
        self._frames[self._n] = int(frame)
        self._S[:, self._n] = cur
        self._n += 1

    def rescale(self, rotation: float, translation: float) -> None:
        """The odometry model changed by variance factors ``rotation`` and ``translation``
        (relative to the model in use): every accumulated covariance follows."""
        r, t = float(rotation), float(translation)
        self._scale *= np.array([r, t, np.sqrt(r * t)])

    def _cumulative(self, frames: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(self._frames[: self._n], np.asarray(frames), side="right") - 1
        S = self._S[:, np.clip(idx, 0, self._n - 1)]
        return np.einsum("k,knij->nij", self._scale, S)

    def relative_world(self, since: np.ndarray, T_world_body: np.ndarray) -> np.ndarray:
        """Covariance (N, 6, 6) of the current pose relative to the poses of frames ``since``
        (N,), as a perturbation at the current position with world axes (tangent order
        rx..tz): ``Ad([I, -t]) (C(now) - C(f)) Ad([I, -t])^T``."""
        since = np.asarray(since, dtype=np.int64).reshape(-1)
        if not self._n:
            return np.zeros((len(since), 6, 6))
        dC = self._cumulative(np.array([self._frames[self._n - 1]]))[0][None] - self._cumulative(
            since
        )
        T0 = np.eye(4)
        T0[:3, 3] = -np.asarray(T_world_body, dtype=float)[:3, 3]
        A = adjoint(T0)
        P = A @ dC @ A.T
        return 0.5 * (P + P.transpose(0, 2, 1))


def point_jacobian(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """``J`` (N, 3, 6): how world points move under a perturbation ``(omega, tau)`` at
    ``origin`` with world axes, ``delta x = omega x (x - origin) + tau``."""
    r = np.asarray(points, dtype=float) - np.asarray(origin, dtype=float)
    J = np.zeros((len(r), 3, 6))
    J[:, 0, 1], J[:, 0, 2] = r[:, 2], -r[:, 1]
    J[:, 1, 0], J[:, 1, 2] = -r[:, 2], r[:, 0]
    J[:, 2, 0], J[:, 2, 1] = r[:, 1], -r[:, 0]
    J[:, :, 3:] = np.eye(3)
    return J


# ---------------------------------------------------------------------------- pairs
@dataclass(frozen=True, eq=False)
class ClosureQuery:
    """What a closure search matches (module docstring): the recent landmarks (sources) and
    the old ones (targets), each as ids (N,), world means (N, 3), covariances (N, 3, 3) and
    class probabilities (N, K); the frame each target was last seen (``dst_since``, (D,)); the
    odometry drift accumulated since (:class:`DriftTrack`) and the current pose
    ``T_world_body`` (4, 4)."""

    src_ids: np.ndarray
    src_mean: np.ndarray
    src_cov: np.ndarray
    src_pi: np.ndarray
    dst_ids: np.ndarray
    dst_mean: np.ndarray
    dst_cov: np.ndarray
    dst_pi: np.ndarray
    dst_since: np.ndarray
    drift: DriftTrack
    T_world_body: np.ndarray


def plausible_pairs(
    query: ClosureQuery,
    *,
    d2_max: float,
    semantic_gate: float,
    slack: float,
    max_candidates: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate pairs ``(PI, PJ)`` (indices into the sources and targets) whose displacement
    ``d = t_a - s_i`` is a plausible effect of the drift: ``d^T (J P_a J^T + Sigma_i +
    Sigma_a + slack I)^-1 d <= d2_max`` with ``P_a`` the drift since target ``a`` was last seen
    (frame ``dst_since[a]``; :meth:`DriftTrack.relative_world` at the current pose) and ``J``
    the point Jacobian at ``s_i`` (:func:`point_jacobian`), and whose classes overlap
    (``pi_i . pi_a >= semantic_gate``, DESIGN.md §2.1). Each source keeps its
    ``max_candidates`` most plausible targets. Also returns the pairs' D2."""
    src_mean, src_cov, src_pi = query.src_mean, query.src_cov, query.src_pi
    dst_mean, dst_cov, dst_pi = query.dst_mean, query.dst_cov, query.dst_pi
    dst_since, drift, T_world_body = query.dst_since, query.drift, query.T_world_body
    n_src, n_dst = len(src_mean), len(dst_mean)
    empty = np.zeros(0, dtype=np.int64)
    if not n_src or not n_dst:
        return empty, empty, np.zeros(0)
    origin = np.asarray(T_world_body, dtype=float)[:3, 3]
    # a superset by radius: the widest drift (since the oldest sighting) at the farthest source
    P_max = drift.relative_world(np.array([np.min(dst_since)]), T_world_body)[0]
    reach = float(np.max(np.linalg.norm(src_mean - origin, axis=1)))
    lam_t = float(np.linalg.eigvalsh(P_max[3:, 3:])[-1])
    lam_r = float(np.linalg.eigvalsh(P_max[:3, :3])[-1])
    lam_s = float(np.max(np.trace(src_cov, axis1=1, axis2=2)))
    box_lo, box_hi = src_mean.min(axis=0), src_mean.max(axis=0)
    lam_d = float(np.max(np.trace(dst_cov, axis1=1, axis2=2)))
    spread = (np.sqrt(lam_t) + np.sqrt(lam_r) * reach) ** 2 + lam_s + lam_d + slack
    radius = float(np.sqrt(d2_max * spread))
    near = np.flatnonzero(
        np.all((dst_mean >= box_lo - radius) & (dst_mean <= box_hi + radius), axis=1)
    )
    if not len(near):
        return empty, empty, np.zeros(0)
    tree = cKDTree(dst_mean[near])
    lists = tree.query_ball_point(src_mean, radius)
    counts = np.array([len(v) for v in lists])
    if not counts.sum():
        return empty, empty, np.zeros(0)
    PI = np.repeat(np.arange(n_src), counts)
    PJ = near[np.concatenate([np.asarray(v, dtype=np.int64) for v in lists if len(v)])]
    sem = np.einsum("pk,pk->p", src_pi[PI], dst_pi[PJ])
    keep = sem >= semantic_gate
    PI, PJ = PI[keep], PJ[keep]
    if not len(PI):
        return empty, empty, np.zeros(0)
    uniq, inv = np.unique(np.asarray(dst_since, dtype=np.int64)[PJ], return_inverse=True)
    P_pair = drift.relative_world(uniq, T_world_body)[inv]
    J = point_jacobian(src_mean[PI], origin)
    S = J @ P_pair @ J.transpose(0, 2, 1) + src_cov[PI] + dst_cov[PJ] + slack * np.eye(3)
    d = dst_mean[PJ] - src_mean[PI]
    d2 = np.einsum("pi,pi->p", d, np.linalg.solve(S, d[..., None])[..., 0])
    keep = d2 <= d2_max
    PI, PJ, d2 = PI[keep], PJ[keep], d2[keep]
    if len(PI) and max_candidates > 0:
        order = np.lexsort((d2, PI))
        PI, PJ, d2 = PI[order], PJ[order], d2[order]
        first = np.r_[0, np.flatnonzero(np.diff(PI)) + 1]
        rank = np.arange(len(PI)) - np.repeat(first, np.diff(np.r_[first, len(PI)]))
        keep = rank < max_candidates
        PI, PJ, d2 = PI[keep], PJ[keep], d2[keep]
    return PI, PJ, d2


def consistency_graph(
    src_mean: np.ndarray,
    src_cov: np.ndarray,
    dst_mean: np.ndarray,
    dst_cov: np.ndarray,
    PI: np.ndarray,
    PJ: np.ndarray,
    *,
    d2_max: float,
    slack: float,
    max_yaw: float = np.pi,
) -> np.ndarray:
    """Adjacency (P, P) of the pairwise-consistency graph (module docstring): pairs ``p =
    (i, a)``, ``q = (j, b)`` with distinct sources and distinct targets are consistent when
    ``r = (|t_b - t_a|_xy - |s_j - s_i|_xy, (z_b - z_a) - (z_j - z_i))`` passes
    ``r_h^2 / v_h + r_z^2 / v_z <= d2_max`` (two degrees of freedom), ``v_h`` and ``v_z`` the
    variances of the two invariants from the four landmarks' covariances plus ``slack`` each
    (the drift between the recent landmarks that their covariances do not carry), and the
    turn from ``s_j - s_i`` to ``t_b - t_a`` is at most ``max_yaw`` (plus ``sqrt(d2_max)``
    times its standard deviation)."""
    n = len(PI)
    if n == 0:
        return np.zeros((0, 0), dtype=bool)
    s, t = src_mean[PI], dst_mean[PJ]
    Ss, St = src_cov[PI], dst_cov[PJ]
    va = s[None, :, :] - s[:, None, :]  # (P, P, 3): s_q - s_p
    vb = t[None, :, :] - t[:, None, :]
    la = np.linalg.norm(va[..., :2], axis=-1)
    lb = np.linalg.norm(vb[..., :2], axis=-1)
    ua = va[..., :2] / np.maximum(la, 1e-9)[..., None]
    ub = vb[..., :2] / np.maximum(lb, 1e-9)[..., None]
    Sa = Ss[:, None, :2, :2] + Ss[None, :, :2, :2]
    Sb = St[:, None, :2, :2] + St[None, :, :2, :2]
    v_h = np.einsum("pqi,pqij,pqj->pq", ua, Sa, ua) + np.einsum("pqi,pqij,pqj->pq", ub, Sb, ub)
    v_z = Ss[:, None, 2, 2] + Ss[None, :, 2, 2] + St[:, None, 2, 2] + St[None, :, 2, 2]
    v_h = v_h + 4.0 * slack + 1e-12
    v_z = v_z + 4.0 * slack + 1e-12
    r_h = lb - la
    r_z = vb[..., 2] - va[..., 2]
    adj = r_h**2 / v_h + r_z**2 / v_z <= d2_max
    # the turn from s_q - s_p to t_q - t_p is a heading correction of at most max_yaw (up
    # to its uncertainty): no reflections, no quarter turns of a symmetric layout
    cross = ua[..., 0] * ub[..., 1] - ua[..., 1] * ub[..., 0]
    turn = np.abs(np.arctan2(cross, np.einsum("pqi,pqi->pq", ua, ub)))
    sigma_turn = np.sqrt(v_h) / np.maximum(np.minimum(la, lb), 1e-9)
    adj &= turn <= max_yaw + np.sqrt(d2_max) * sigma_turn
    adj &= (PI[:, None] != PI[None, :]) & (PJ[:, None] != PJ[None, :])
    np.fill_diagonal(adj, False)
    return adj


def max_clique(adj: np.ndarray, budget: int = 20_000) -> tuple[list[int], bool]:
    """A maximum clique of the undirected graph ``adj`` (P, P): branch and bound with greedy
    colouring bounds (Tomita's MCQ) on bitsets. Returns ``(clique, exact)``; ``exact`` is
    False when ``budget`` expansions did not finish the search (the clique is then the
    largest found, at least as large as a greedy one)."""
    n = len(adj)
    if n == 0:
        return [], True
    deg = adj.sum(axis=1)
    order = np.argsort(-deg, kind="stable")  # high degree first
    pos = np.empty(n, dtype=np.int64)
    pos[order] = np.arange(n)
    nbr = [0] * n  # neighbour bitsets in the reordered numbering
    for u in range(n):
        bits = 0
        for v in pos[np.flatnonzero(adj[order[u]])].tolist():
            bits |= 1 << v
        nbr[u] = bits
    best: list[int] = []
    # greedy start: repeatedly add the candidate of highest degree
    cand, cur = (1 << n) - 1, []
    while cand:
        v = (cand & -cand).bit_length() - 1
        cur.append(v)
        cand &= nbr[v]
    best = cur
    expansions = 0

    def colour(P: int) -> tuple[list[int], list[int]]:
        verts: list[int] = []
        bounds: list[int] = []
        k = 0
        U = P
        while U:
            k += 1
            Q = U
            while Q:
                v = (Q & -Q).bit_length() - 1
                Q &= ~nbr[v] & ~(1 << v)
                U &= ~(1 << v)
                verts.append(v)
                bounds.append(k)
        return verts, bounds

    def expand(R: list[int], P: int) -> bool:
        nonlocal best, expansions
        verts, bounds = colour(P)
        for idx in range(len(verts) - 1, -1, -1):
            if len(R) + bounds[idx] <= len(best):
                return True
            expansions += 1
            if expansions > budget:
                return False
            v = verts[idx]
            R2 = [*R, v]
            P2 = P & nbr[v]
            if P2:
                if not expand(R2, P2):
                    return False
            elif len(R2) > len(best):
                best = R2
            P &= ~(1 << v)
        return True

    exact = expand([], (1 << n) - 1)
    return sorted(int(order[v]) for v in best), exact


# ---------------------------------------------------------------------------- the test
@dataclass(frozen=True)
class ClosureAssessment:
    """One candidate closure and the scores it was judged by (docs/loop-closure.md)."""

    outcome: Outcome
    pairs: tuple[tuple[int, int], ...]  # (source id, target id), the refined inliers
    transform: np.ndarray  # 4x4, maps drifted world coordinates to the old map's
    yaw: float
    displacement: float  # m, how far the correction moves the current position
    clique: int  # size of the maximum consistent clique
    exact: bool  # the clique search finished within its budget
    runner_up: int  # size of the largest distinct consistent clique (0: none)
    candidate_pairs: int  # plausible pairs the graph was built on
    plausibility_d2: float  # chi-square (4 dof) of the correction under the drift
    plausibility_max: float
    residual_rms: float  # m, of the refined inliers after the correction
    since_frame: int  # the drift is counted from this frame (the targets' last sighting)
    drift_sigma: tuple[float, float] = field(default=(0.0, 0.0))  # (m, rad) 1-sigma

    def as_dict(self) -> dict[str, object]:
        """A JSON-ready description (the run summary's and the run log's record)."""
        T = self.transform
        return {
            "outcome": self.outcome.value,
            "pairs": [list(p) for p in self.pairs],
            "yaw": self.yaw,
            "translation": [float(v) for v in T[:3, 3]],
            "displacement": self.displacement,
            "clique": self.clique,
            "clique_exact": self.exact,
            "runner_up": self.runner_up,
            "candidate_pairs": self.candidate_pairs,
            "plausibility_d2": self.plausibility_d2,
            "plausibility_max": self.plausibility_max,
            "residual_rms": self.residual_rms,
            "since_frame": self.since_frame,
            "drift_sigma_m": self.drift_sigma[0],
            "drift_sigma_rad": self.drift_sigma[1],
        }


def correction_d2(
    psi: float,
    t: np.ndarray,
    origin: np.ndarray,
    P_w: np.ndarray,
    P_fit: np.ndarray | None = None,
) -> float:
    """Chi-square (4 dof) of the correction ``x -> Rz(psi) x + t`` as a perturbation at
    ``origin`` with world axes, ``(psi, Rz(psi) origin + t - origin)``, under the drift
    covariance ``P_w`` (6x6, its yaw/translation block) plus the correction's own estimation
    covariance ``P_fit`` (4x4, :func:`fit_covariance`)."""
    delta = yaw_matrix(psi) @ origin + t - origin
    xi = np.r_[psi, delta]
    P = P_w[np.ix_(_SEL4, _SEL4)]
    if P_fit is not None:
        P = P + P_fit
    return float(xi @ np.linalg.solve(P, xi))


def fit_covariance(a: np.ndarray, S: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Covariance (4x4, ``(psi, delta)`` at ``origin``) of a yaw + translation fitted to the
    sources ``a`` (n, 3) with pair covariances ``S`` (n, 3, 3), isotropic to first order:
    ``var(psi) = s2 / sum |a_i - c|_xy^2``, the translation at the centroid ``c`` ``s2 / n``,
    moved to ``origin`` through the lever arm ``z x (origin - c)``."""
    n = len(a)
    s2 = float(np.mean(np.trace(S, axis1=1, axis2=2))) / 3.0
    c = a.mean(axis=0)
    spread = float(np.sum((a[:, :2] - c[:2]) ** 2))
    var_psi = s2 / max(spread, 1e-9)
    r = origin - c
    J = np.zeros((4, 4))
    J[0, 0] = 1.0
    J[1:, 0] = [-r[1], r[0], 0.0]
    J[1:, 1:] = np.eye(3)
    return J @ np.diag([var_psi, s2 / n, s2 / n, s2 / n]) @ J.T


def _one_to_one(
    a: np.ndarray,
    b: np.ndarray,
    S_inv: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    PI: np.ndarray,
    PJ: np.ndarray,
    d2_max: float,
    allowed: np.ndarray,
) -> list[int]:
    """Pairs (indices) within the gate after the correction, greedily one-to-one."""
    d = a @ R.T + t - b
    d2 = np.einsum("pi,pij,pj->p", d, S_inv, d)
    used_i: set[int] = set()
    used_j: set[int] = set()
    chosen: list[int] = []
    for k in np.argsort(d2).tolist():
        if d2[k] > d2_max:
            break
        if not allowed[k] or PI[k] in used_i or PJ[k] in used_j:
            continue
        used_i.add(int(PI[k]))
        used_j.add(int(PJ[k]))
        chosen.append(k)
    return chosen


def assess_closure(
    query: ClosureQuery,
    *,
    d2_max: float,
    semantic_gate: float,
    slack: float,
    max_yaw: float,
    min_inliers: int,
    min_inlier_fraction: float,
    min_margin: int,
    max_candidates: int = 8,
    pair_probability: float = 0.99,
    plausibility_probability: float = 0.999,
    clique_budget: int = 20_000,
    dst_radius: np.ndarray | None = None,
    src_since: np.ndarray | None = None,
    consistency_slack: float | None = None,
) -> ClosureAssessment | None:
    """Judge the best closure between recent landmarks (``src_*``) and old ones (``dst_*``,
    last seen at frames ``dst_since``) at the current pose ``T_world_body`` (module
    docstring). Returns None when no consistent set of ``min_inliers`` pairs exists (not a
    candidate), else the assessment with its outcome (never ``UNCONFIRMED``: the caller's
    temporal test). ``dst_radius`` (m, per target) optionally bounds how far a target may be
    from its source (``loop_closure.drift_fraction``). ``d2_max`` gates a pair after the
    correction (3 dof); the plausibility of a pair and the consistency of two use
    ``pair_probability``, the correction's plausibility ``plausibility_probability``.

    The consistency of two pairs and the inlier gate after the correction use the landmarks'
    covariances plus, with ``src_since`` (the frames the sources were born), each source's
    drift since its birth (``J P_w J^T``, :func:`point_jacobian`: what the odometry can have
    moved it relative to the other recent landmarks, wide: both sources' drifts count), plus
    ``consistency_slack`` (m^2, isotropic; ``slack`` when not given)."""
    src_ids, src_mean, src_cov, src_pi = query.src_ids, query.src_mean, query.src_cov, query.src_pi
    dst_ids, dst_mean, dst_cov = query.dst_ids, query.dst_mean, query.dst_cov
    dst_since, drift, T_world_body = query.dst_since, query.drift, query.T_world_body
    n_src = len(src_ids)
    if min(n_src, len(dst_ids)) < max(min_inliers, 2):
        return None
    if not (len(src_mean) == len(src_cov) == len(src_pi) == n_src):
        raise ClosureConsistencyError("assess_closure: source arrays differ in length")
    origin = np.asarray(T_world_body, dtype=float)[:3, 3]
    PI, PJ, _ = plausible_pairs(
        query,
        d2_max=float(chi2.ppf(pair_probability, 3)),
        semantic_gate=semantic_gate,
        slack=slack,
        max_candidates=max_candidates,
    )
    if dst_radius is not None and len(PI):
        near = np.linalg.norm(dst_mean[PJ] - src_mean[PI], axis=1) <= dst_radius[PJ]
        PI, PJ = PI[near], PJ[near]
    need = max(min_inliers, int(np.ceil(min_inlier_fraction * n_src - 1e-9)))
    if len(np.unique(PI)) < min_inliers or len(np.unique(PJ)) < min_inliers:
        return None
    c_slack = slack if consistency_slack is None else float(consistency_slack)
    src_cov_c = src_cov
    if src_since is not None:
        uniq_s, inv_s = np.unique(np.asarray(src_since, dtype=np.int64), return_inverse=True)
        P_src = drift.relative_world(uniq_s, T_world_body)[inv_s]
        J_src = point_jacobian(src_mean, origin)
        src_cov_c = src_cov + J_src @ P_src @ J_src.transpose(0, 2, 1)
    adj = consistency_graph(
        src_mean,
        src_cov_c,
        dst_mean,
        dst_cov,
        PI,
        PJ,
        d2_max=float(chi2.ppf(pair_probability, 2)),
        slack=c_slack,
        max_yaw=max_yaw,
    )
    clique, exact = max_clique(adj, clique_budget)
    if len(clique) < min_inliers:
        return None
    a, b = src_mean[PI], dst_mean[PJ]
    S_pairs = src_cov_c[PI] + dst_cov[PJ] + c_slack * np.eye(3)
    S_inv = np.linalg.inv(S_pairs)
    lam = np.linalg.eigvalsh(S_pairs)[:, -1]
    gate_radius = float(np.sqrt(d2_max * np.median(lam)))
    allowed = np.ones(len(PI), dtype=bool)

    def refine(members: list[int]) -> tuple[float, np.ndarray, list[int]]:
        psi, t = fit_yaw_translation(a[members], b[members])
        chosen = members
        for _ in range(2):
            chosen = _one_to_one(a, b, S_inv, yaw_matrix(psi), t, PI, PJ, d2_max, allowed)
            if len(chosen) < 2:
                return psi, t, chosen
            psi, t = fit_yaw_translation(a[chosen], b[chosen])
        return psi, t, chosen

    psi, t, chosen = refine(clique)
    R = yaw_matrix(psi)
    moved = R @ origin + t
    # the runner-up: the largest clique among the pairs the correction does not explain,
    # if its correction is distinct (puts the robot farther than the gate radius away, or
    # turns it by more than 0.1 rad); up to three tries past non-distinct ones
    runner_up = 0
    d_all = a @ R.T + t - b
    explained = np.einsum("pi,pij,pj->p", d_all, S_inv, d_all) <= d2_max
    rest = ~explained
    for _ in range(3):
        idx = np.flatnonzero(rest)
        if len(idx) < 2:
            break
        sub, _ = max_clique(adj[np.ix_(idx, idx)], clique_budget)
        if len(sub) < 2:
            break
        members = idx[sub].tolist()
        psi2, t2 = fit_yaw_translation(a[members], b[members])
        dyaw = abs(np.angle(np.exp(1j * (psi2 - psi))))
        moved2 = yaw_matrix(psi2) @ origin + t2
        if np.linalg.norm(moved2 - moved) > gate_radius or dyaw > 0.1:
            runner_up = len(members)
            break
        rest[members] = False
    since = int(np.min(np.asarray(dst_since)[PJ[chosen] if chosen else PJ]))
    P_w = drift.relative_world(np.array([since]), T_world_body)[0]
    P_w = P_w.copy()
    P_w[3:, 3:] += slack * np.eye(3)
    P_fit = None
    if len(chosen) >= 2:
        S_c = S_pairs[chosen]
        P_fit = fit_covariance(a[chosen], S_c, origin)
    d2_c = correction_d2(psi, t, origin, P_w, P_fit)
    d2_c_max = float(chi2.ppf(plausibility_probability, 4))
    if chosen:
        res = a[chosen] @ R.T + t - b[chosen]
        rms = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
    else:
        rms = float("nan")
    if abs(psi) > max_yaw:
        outcome = Outcome.YAW
    elif len(chosen) < need:
        outcome = Outcome.TOO_FEW
    elif d2_c > d2_c_max:
        outcome = Outcome.IMPLAUSIBLE
    elif runner_up > len(chosen) - min_margin:
        outcome = Outcome.AMBIGUOUS
    else:
        outcome = Outcome.ACCEPTED
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return ClosureAssessment(
        outcome=outcome,
        pairs=tuple((int(src_ids[PI[k]]), int(dst_ids[PJ[k]])) for k in chosen),
        transform=T,
        yaw=float(psi),
        displacement=float(np.linalg.norm(moved - origin)),
        clique=len(clique),
        exact=exact,
        runner_up=runner_up,
        candidate_pairs=len(PI),
        plausibility_d2=d2_c,
        plausibility_max=d2_c_max,
        residual_rms=rms,
        since_frame=since,
        drift_sigma=(
            float(np.sqrt(np.trace(P_w[3:5, 3:5]))),
            float(np.sqrt(P_w[2, 2])),
        ),
    )
