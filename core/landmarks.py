"""Semantic Gaussians: the growing landmark map, its closed-form update and the
confirmation rules (DESIGN.md §1, §2.6; §2.7 as docs/design-existence.md defines it).

A landmark keeps its position in information form (``Lambda``, ``eta``; mean
``mu = Lambda^-1 eta``, covariance ``Sigma = Lambda^-1``), Dirichlet pseudo-counts ``a`` over the
K classes, a soft observation count ``n`` (the CRP prior's ``n_j``) and the log-odds of its
existence (docs/design-existence.md; ``landmarks.rule = existence``). The old rule
(``landmarks.rule = count``, DESIGN.md §2.7 before the existence issue) confirms on the soft
count and discards after a timeout; both live here. Storage is columnar (numpy arrays indexed by
landmark id) so the gate and the spatial index work on arrays, not Python objects.
"""

from __future__ import annotations

import math

import numpy as np

from .existence import ConfirmationRule, SensorStatistics, frame_log_likelihood_ratio
from .gating import SpatialIndex
from .types import (
    ExistenceEvent,
    ExistenceUpdate,
    LandmarkState,
    LandmarkStatus,
    SensorModel,
)


class LandmarkError(ValueError):
    """An operation on a landmark id that does not exist or is not active."""


_STATUS = (LandmarkStatus.TENTATIVE, LandmarkStatus.CONFIRMED, LandmarkStatus.DISCARDED)
TENTATIVE, CONFIRMED, DISCARDED = 0, 1, 2


class LandmarkMap:
    """The landmark set (a Gaussian mixture over the world) with a spatial index."""

    def __init__(
        self,
        num_classes: int,
        a0: float,
        min_observations: float,
        tentative_timeout: int,
        confirm_probability: float = 1.0,
        rule: ConfirmationRule = ConfirmationRule.COUNT,
        log_odds_confirm: float = math.inf,
        log_odds_discard: float = -math.inf,
        min_sightings: int = 1,
        max_hit_llr: float = math.inf,
    ):
        self.K = int(num_classes)
        self.rule = rule
        self.log_odds_confirm = float(log_odds_confirm)
        self.log_odds_discard = float(log_odds_discard)
        self.min_sightings = int(min_sightings)
        self.max_hit_llr = float(max_hit_llr)
        self.confirm_probability = float(confirm_probability)
        self.a0 = float(a0)
        self.min_observations = float(min_observations)
        self.tentative_timeout = int(tentative_timeout)
        self.size = 0
        cap = 64
        self.Lambda = np.zeros((cap, 3, 3))
        self.eta = np.zeros((cap, 3))
        self.mean = np.zeros((cap, 3))
        self.cov = np.zeros((cap, 3, 3))
        self.a = np.zeros((cap, self.K))
        self.n = np.zeros(cap)
        self.status = np.zeros(cap, dtype=np.int8)
        self.created = np.zeros(cap, dtype=np.int64)
        self.last_seen = np.zeros(cap, dtype=np.int64)
        self.visible_frames = np.zeros(cap, dtype=np.int64)
        self.log_odds = np.zeros(cap)
        self.confirmed_at = np.full(cap, -1, dtype=np.int64)
        self.misses = np.zeros(cap, dtype=np.int64)
        self.sightings = np.zeros(cap, dtype=np.int64)  # frames it was the dominant association
        self.hit_evidence = np.zeros(cap)  # sum of the hits' log-likelihood ratios
        # the existence changes of the frame in progress (drained by take_existence_updates)
        self._updates: list[ExistenceUpdate] = []
        self._frame = 0
        self._frame_hits: dict[int, list[tuple[float, float, int]]] = {}
        self.detections: list[list[tuple[int, int, float]]] = []
        self.index = SpatialIndex()
        self._max_eig = 0.0
        self._tentative: set[int] = set()
        self._dirty: set[int] = set()

    # ------------------------------------------------------------------ storage
    def _grow(self) -> None:
        cap = self.n.shape[0]
        if self.size < cap:
            return
        new = 2 * cap
        for name in (
            "Lambda",
            "eta",
            "mean",
            "cov",
            "a",
            "n",
            "status",
            "created",
            "last_seen",
            "visible_frames",
            "log_odds",
            "confirmed_at",
            "misses",
            "sightings",
            "hit_evidence",
        ):
            old = getattr(self, name)
            arr = np.zeros((new, *old.shape[1:]), dtype=old.dtype)
            arr[:cap] = old
            setattr(self, name, arr)

    @property
    def pi(self) -> np.ndarray:
        """Class beliefs ``pi_j = a_j / sum(a_j)`` of all allocated ids (N, K)."""
        a = self.a[: self.size]
        return a / np.maximum(a.sum(axis=1, keepdims=True), 1e-300)

    def active_ids(self) -> np.ndarray:
        return np.flatnonzero(self.status[: self.size] != DISCARDED)

    def confirmed_ids(self) -> np.ndarray:
        return np.flatnonzero(self.status[: self.size] == CONFIRMED)

    def is_active(self, j: int) -> bool:
        return 0 <= j < self.size and self.status[j] != DISCARDED

    @property
    def max_covariance_eig(self) -> float:
        """An upper bound of lambda_max(Sigma_j) over active landmarks (for the gate radius)."""
        return self._max_eig

    def refresh_max_eig(self) -> None:
        ids = self.active_ids()
        self._max_eig = float(np.linalg.eigvalsh(self.cov[ids]).max()) if len(ids) else 0.0

    # ------------------------------------------------------------------ updates
    def birth(
        self,
        zw: np.ndarray,
        Rw: np.ndarray,
        s: np.ndarray,
        frame: int,
        index: int,
        log_odds: float = 0.0,
    ) -> int:
        """A new landmark at ``zw`` with covariance ``Rw`` and ``a = a0 + s`` (DESIGN.md §2.6),
        its existence log-odds the birth prior ``log_odds`` (docs/design-existence.md §2)."""
        self._grow()
        j = self.size
        self.size += 1
        info = np.linalg.inv(Rw)
        self.Lambda[j] = info
        self.eta[j] = info @ zw
        self.mean[j] = zw
        self.cov[j] = Rw
        self.a[j] = self.a0 + s
        self.n[j] = 1.0
        self.log_odds[j] = log_odds
        self.misses[j] = 0
        self.sightings[j] = 1
        self.hit_evidence[j] = 0.0
        if self.rule is ConfirmationRule.COUNT:
            born_confirmed = self.min_observations <= 1.0
        else:
            born_confirmed = log_odds >= self.log_odds_confirm and self.min_sightings <= 1
        self.status[j] = CONFIRMED if born_confirmed else TENTATIVE
        self.confirmed_at[j] = frame if born_confirmed else -1
        self.created[j] = frame
        self.last_seen[j] = frame
        self.visible_frames[j] = 0
        self.detections.append([(frame, index, 1.0)])
        if self.status[j] == TENTATIVE:
            self._tentative.add(j)
            if self.rule is ConfirmationRule.EXISTENCE:
                self._updates.append(
                    ExistenceUpdate(
                        frame, j, ExistenceEvent.BIRTH, log_odds, log_odds, 1.0,
                        LandmarkStatus.TENTATIVE,
                    )
                )  # fmt: skip
        self._max_eig = max(self._max_eig, float(np.linalg.eigvalsh(Rw)[-1]))
        self.index.set(j, zw)
        return j

    def update(
        self,
        j: int,
        zw: np.ndarray,
        Rw_inv: np.ndarray,
        s: np.ndarray,
        w: float,
        frame: int,
        index: int,
        log_lik: float | None = None,
        pred_class: int = 0,
    ) -> None:
        """Weighted closed-form update (DESIGN.md §2.6): ``Lambda += w Rw^-1``,
        ``eta += w Rw^-1 zw``, ``a += w s``, ``n += w``. Mean and covariance are refreshed by
        :meth:`flush`. ``log_lik`` (``log L_ij``) and the detection's predicted class are kept
        for this frame's existence update (docs/design-existence.md §3)."""
        if not self.is_active(j):
            raise LandmarkError(f"landmark {j} is not active")
        self.Lambda[j] += w * Rw_inv
        self.eta[j] += w * (Rw_inv @ zw)
        self.a[j] += w * s
        self.n[j] += w
        self.last_seen[j] = frame
        self.detections[j].append((frame, index, float(w)))
        if log_lik is not None:
            self._frame_hits.setdefault(j, []).append((float(w), float(log_lik), int(pred_class)))
        self._dirty.add(j)

    def flush(self) -> None:
        """Recompute ``Sigma = Lambda^-1`` and ``mu = Sigma eta`` of every landmark updated
        since the last flush, in one batched inversion, and move them in the spatial index.
        The estimator flushes once per frame, after all of the frame's updates."""
        if not self._dirty:
            return
        ids = np.fromiter(self._dirty, dtype=np.int64, count=len(self._dirty))
        self._dirty.clear()
        cov = np.linalg.inv(self.Lambda[ids])
        self.cov[ids] = cov
        self.mean[ids] = np.einsum("nij,nj->ni", cov, self.eta[ids])
        self.index.set_many(ids, self.mean[ids])

    def reached_min_observations(self, j: int) -> bool:
        """Whether landmark ``j`` has been observed ``min_observations`` times (DESIGN.md §2.7).

        The soft count ``n_j`` is the *expected* number of its observations: the birth counts
        1 and each later detection its association weight ``w``. Three sightings of one tree
        with weights 0.99 give ``n_j = 2.98``, which never reaches 3 although the landmark is
        98% surely seen three times. So besides the soft count reaching ``min_observations``
        (the rule of DESIGN.md §2.7), a landmark counts as seen ``m = ceil(min_observations)``
        times when ``P(N >= m) >= confirm_probability`` for ``N = 1 + sum_i Bernoulli(w_i)``
        (the Poisson-binomial distribution of the weights). ``confirm_probability = 1`` is the
        soft-count rule alone; 1/2 is the median of the count. The median of a Poisson-binomial
        is ``floor(n_j)`` or ``ceil(n_j)``, so for a probability of 1/2 or more only landmarks
        with ``m - 1 < n_j < m`` can pass (docs/datasets.md, victoria-park)."""
        n, m_obs = float(self.n[j]), self.min_observations
        if n >= m_obs - 1e-9:
            return True
        m = math.ceil(m_obs - 1e-9)
        if self.confirm_probability >= 1.0 or n <= m - 1 or len(self.detections[j]) < m:
            return False
        # P(N >= m) by dynamic programming over the detections' weights (at most m states)
        p = np.zeros(m + 1)
        p[0] = 1.0
        for _, _, w in self.detections[j]:
            w = min(max(w, 0.0), 1.0)
            top = p[m] + w * p[m - 1]
            p[1:m] = p[1:m] * (1.0 - w) + p[0 : m - 1] * w
            p[0] *= 1.0 - w
            p[m] = top
        return bool(p[m] >= self.confirm_probability)

    def confirm_ready(self) -> list[int]:
        """Tentative landmarks that reached ``min_observations``
        (:meth:`reached_min_observations`): confirm them."""
        done = [j for j in self._tentative if self.reached_min_observations(j)]
        for j in done:
            self._confirm(j, int(self.last_seen[j]))
        return done

    def age_tentative(
        self, frame: int, T_world_body: np.ndarray, sensor: SensorModel | None
    ) -> list[int]:
        """Count the frames in which each tentative landmark is predicted visible (every frame
        when the sensor is unknown) and return those past ``tentative_timeout`` that have not
        reached ``min_observations`` (DESIGN.md §2.7). The caller discards them."""
        if not self._tentative:
            return []
        ids = np.fromiter(self._tentative, dtype=np.int64, count=len(self._tentative))
        ids = ids[self.created[ids] < frame]
        if len(ids) == 0:
            return []
        if sensor is None:
            self.visible_frames[ids] += 1
        else:
            R, t = T_world_body[:3, :3], T_world_body[:3, 3]
            p_body = (self.mean[ids] - t) @ R
            self.visible_frames[ids] += sensor.visible(p_body).astype(np.int64)
        expired = ids[self.visible_frames[ids] > self.tentative_timeout]
        return [int(j) for j in expired if not self.reached_min_observations(int(j))]

    def update_existence(
        self,
        frame: int,
        T_world_body: np.ndarray,
        sensor: SensorModel | None,
        stats: SensorStatistics,
        log_clutter: np.ndarray,
    ) -> tuple[list[int], list[int]]:
        """The existence update of one frame (docs/design-existence.md §3-§5), after all of the
        frame's updates.

        Every tentative landmark born before this frame that is predicted visible (every frame
        when ``sensor`` is None) or received a detection adds
        :func:`~.existence.frame_log_likelihood_ratio` with its class's ``P_D``;
        ``log_clutter`` (K,) is ``log kappa`` of a detection by predicted class. Those reaching
        ``log_odds_confirm`` with at least ``min_sightings`` frames as the dominant association
        (birth included) are confirmed. The confirmed landmarks predicted visible feed the
        ``P_D`` statistics (frames after their confirmation only). Returns the ids confirmed
        now and the tentative ids at or below ``log_odds_discard`` (the caller discards them)."""
        hits, self._frame_hits = self._frame_hits, {}
        self._frame = frame
        R, t = T_world_body[:3, :3], T_world_body[:3, 3]
        p_d = stats.p_detect()
        cls = np.argmax(self.a[: self.size], axis=1) if self.size else np.zeros(0, np.int64)
        confirmed: list[int] = []
        doomed: list[int] = []
        if self._tentative:
            ids = np.fromiter(self._tentative, dtype=np.int64, count=len(self._tentative))
            ids = ids[self.created[ids] < frame]
            if len(ids):
                vis = (
                    np.ones(len(ids), dtype=bool)
                    if sensor is None
                    else sensor.visible((self.mean[ids] - t) @ R)
                )
                self.visible_frames[ids] += vis.astype(np.int64)
                hit = np.fromiter((int(j) in hits for j in ids), dtype=bool, count=len(ids))
                miss = ids[vis & ~hit]
                miss_inc = np.log1p(-p_d[cls[miss]])
                self.log_odds[miss] += miss_inc
                self.misses[miss] += 1
                change = dict(zip(miss.tolist(), miss_inc.tolist(), strict=True))
                weight: dict[int, float] = {}
                for j in ids[hit].tolist():
                    w, ll, pc = (np.asarray(v) for v in zip(*hits[j], strict=True))
                    pd = float(p_d[cls[j]])
                    inc = frame_log_likelihood_ratio(w, ll, log_clutter[pc], pd, self.max_hit_llr)
                    self.log_odds[j] += inc
                    self.sightings[j] += int(w.max() >= 0.5)
                    self.hit_evidence[j] += inc - (1.0 - min(1.0, float(w.sum()))) * math.log1p(-pd)
                    change[j] = inc
                    weight[j] = min(1.0, float(w.sum()))
                for j in ids[vis | hit].tolist():
                    lo = float(self.log_odds[j])
                    status = LandmarkStatus.TENTATIVE
                    if lo >= self.log_odds_confirm and self.sightings[j] >= self.min_sightings:
                        self._confirm(j, frame)
                        confirmed.append(j)
                        status = LandmarkStatus.CONFIRMED
                    elif lo <= self.log_odds_discard:
                        doomed.append(j)
                        status = LandmarkStatus.DISCARDED
                    w_j = weight.get(j)
                    self._updates.append(
                        ExistenceUpdate(
                            frame,
                            j,
                            ExistenceEvent.MISS if w_j is None else ExistenceEvent.SIGHTING,
                            change[j],
                            lo,
                            0.0 if w_j is None else w_j,
                            status,
                        )
                    )
        self._detection_statistics(frame, R, t, sensor, stats, hits, cls)
        return confirmed, doomed

    def _detection_statistics(
        self,
        frame: int,
        R: np.ndarray,
        t: np.ndarray,
        sensor: SensorModel | None,
        stats: SensorStatistics,
        hits: dict[int, list[tuple[float, float, int]]],
        cls: np.ndarray,
    ) -> None:
        """``P_D`` data of one frame: confirmed landmarks (confirmed before this frame)
        predicted visible, or hit, with the weight they received (docs/design-existence.md §5)."""
        if sensor is not None:
            near = self.index.query_ball(t, sensor.max_range)
            if len(near):
                near = near[(self.status[near] == CONFIRMED)]
                near = near[(self.confirmed_at[near] < frame) & (self.confirmed_at[near] >= 0)]
            vis = near[sensor.visible((self.mean[near] - t) @ R)] if len(near) else near
        else:
            vis = np.zeros(0, dtype=np.int64)
        got = [j for j in hits if self.status[j] == CONFIRMED and 0 <= self.confirmed_at[j] < frame]
        ids = np.union1d(vis, np.asarray(got, dtype=np.int64)).astype(np.int64)
        if not len(ids):
            return
        w = np.fromiter(
            (sum(h[0] for h in hits.get(int(j), ())) for j in ids), dtype=float, count=len(ids)
        )
        stats.add_visible(cls[ids], w)

    def take_existence_updates(self) -> list[ExistenceUpdate]:
        """The existence changes since the last call (births, sightings, misses, merges; rule =
        existence), in the order they happened."""
        out, self._updates = self._updates, []
        return out

    def _confirm(self, j: int, frame: int) -> None:
        self.status[j] = CONFIRMED
        self.confirmed_at[j] = frame
        self._tentative.discard(j)

    def merge(self, j: int, into: int) -> None:
        """Fold landmark ``j`` into ``into`` and discard ``j``: the information form adds
        (both are sums of weighted detections, DESIGN.md §2.6), the Dirichlet counts add with
        the prior ``a0`` counted once, soft counts add. ``into`` is confirmed once its count
        reaches ``min_observations`` (``rule = count``) or its existence log-odds
        ``log_odds_confirm`` (``rule = existence``); call :meth:`flush` before reading it."""
        if j == into or not (self.is_active(j) and self.is_active(into)):
            raise LandmarkError(f"cannot merge landmark {j} into {into}")
        self.Lambda[into] += self.Lambda[j]
        self.eta[into] += self.eta[j]
        self.a[into] += self.a[j] - self.a0
        self.n[into] += self.n[j]
        self.last_seen[into] = max(self.last_seen[into], self.last_seen[j])
        self.detections[into].extend(self.detections[j])
        # existence: the evidence of j's sightings joins into's (the prior and the misses
        # counted once: the two were never seen in the same frame, docs/design-existence.md §4)
        was_tentative = self.status[into] == TENTATIVE
        self.log_odds[into] += self.hit_evidence[j]
        self.hit_evidence[into] += self.hit_evidence[j]
        self.sightings[into] += self.sightings[j]
        if self.rule is ConfirmationRule.COUNT:
            ready = self.reached_min_observations(into)
        else:
            ready = bool(
                self.log_odds[into] >= self.log_odds_confirm
                and self.sightings[into] >= self.min_sightings
            )
        if self.status[into] == TENTATIVE and (self.status[j] == CONFIRMED or ready):
            self._confirm(into, int(self.last_seen[into]))
        if self.rule is ConfirmationRule.EXISTENCE and was_tentative:
            self._updates.append(
                ExistenceUpdate(
                    self._frame,
                    into,
                    ExistenceEvent.MERGE,
                    float(self.hit_evidence[j]),
                    float(self.log_odds[into]),
                    float(self.sightings[j]),
                    _STATUS[int(self.status[into])],
                    j,
                )
            )
        pending = self._frame_hits.pop(j, None)
        if pending:
            self._frame_hits.setdefault(into, []).extend(pending)
        self._dirty.add(into)
        self._dirty.discard(j)
        self.discard(j)

    def discard(self, j: int) -> None:
        """Remove landmark ``j`` from the map (its id is never reused)."""
        self.status[j] = DISCARDED
        self._tentative.discard(j)
        self.index.remove(j)

    def set_means(self, ids: np.ndarray, means: np.ndarray) -> np.ndarray:
        """Let landmark means follow the back-end (DESIGN.md §3): ``mu_j`` is replaced, the
        information matrix kept, ``eta = Lambda mu``. Returns the ids that moved (> 1 mm)."""
        if len(ids) == 0:
            return ids
        moved = np.sum((self.mean[ids] - means) ** 2, axis=1) > 1e-6
        ids, means = ids[moved], means[moved]
        self.mean[ids] = means
        self.eta[ids] = np.einsum("nij,nj->ni", self.Lambda[ids], means)
        self.index.set_many(ids, means)
        return ids

    def state(self, j: int) -> LandmarkState:
        """A snapshot of landmark ``j`` (call :meth:`flush` first after updates)."""
        return LandmarkState(
            id=int(j),
            mean=self.mean[j].copy(),
            covariance=self.cov[j].copy(),
            class_counts=self.a[j].copy(),
            count=float(self.n[j]),
            status=_STATUS[int(self.status[j])],
            created_frame=int(self.created[j]),
            last_seen_frame=int(self.last_seen[j]),
        )
