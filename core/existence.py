"""Landmark existence as a probability (docs/design-existence.md, the new DESIGN.md §2.7).

Every landmark carries the log-odds ``l_j = log P(exists) / P(clutter)`` of a sequential
probability ratio test in the manner of integrated probabilistic data association:

- **birth** (docs/design-existence.md §2): ``l_0 = log(lambda_b / lambda_c)``, the ratio of the
  birth rate (new objects' first detections per frame) to the clutter rate (detections per frame
  that belong to no object);
- **every later frame in which the landmark is predicted visible** (§3): the expected
  log-likelihood ratio over the association posterior,
  ``sum_i w_ij log(P_D L_ij / kappa_i) + (1 - sum_i w_ij) log(1 - P_D)``, with ``L_ij`` the
  detection's likelihood under the landmark (geometric Gaussian density times ``c_ij``) and
  ``kappa_i`` the clutter density at the detection (spatial density times its class's share of
  the clutter);
- confirmed once ``l_j >= logit(p_confirm)``, discarded once ``l_j <= logit(p_discard)`` (§4).

:class:`SensorStatistics` learns ``P_D`` (Beta posterior per class, shrunk to the global one) and
the clutter and birth rates (Gamma posteriors) from the run itself (§5); :func:`visible_volume`
is the volume the clutter density refers to (§6). Pure numpy; no I/O.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from .types import SensorModel


class ConfirmationRule(enum.Enum):
    """How a tentative landmark becomes confirmed or discarded (``landmarks.rule``)."""

    EXISTENCE = "existence"  # docs/design-existence.md (the new DESIGN.md §2.7)
    COUNT = "count"  # soft count and timeout (DESIGN.md §2.7 old), kept for the ablation


class ExistenceError(ValueError):
    """An invalid existence parameter (a probability outside (0, 1), a negative prior)."""


def logit(p: float) -> float:
    """``log(p / (1 - p))`` for ``0 < p < 1``."""
    if not 0.0 < p < 1.0:
        raise ExistenceError(f"logit: probability {p} is not in (0, 1)")
    return math.log(p / (1.0 - p))


def probability(log_odds: np.ndarray | float) -> np.ndarray | float:
    """``1 / (1 + exp(-l))``, the inverse of :func:`logit` (vectorised)."""
    return 1.0 / (1.0 + np.exp(-np.asarray(log_odds, dtype=float)))


@dataclass(frozen=True)
class ExistencePriors:
    """Priors of the learned sensor statistics (docs/design-existence.md §5).

    ``pd_mean``/``pd_strength``: Beta prior of the global ``P_D`` as a mean and a number of
    pseudo-frames; ``pd_class_strength``: pseudo-frames with which each class's ``P_D`` is shrunk
    to the global one; ``clutter_rate``/``birth_rate`` (per frame) with ``rate_frames``
    pseudo-frames each (Gamma priors); ``class_strength``: pseudo-detections with which each
    class's share of the clutter is shrunk to ``1/K``; ``pd_min``/``pd_max`` bound ``P_D`` away
    from 0 and 1 (a miss is then never free nor fatal)."""

    pd_mean: float = 0.5
    pd_strength: float = 2.0
    pd_class_strength: float = 20.0
    clutter_rate: float = 1.0
    birth_rate: float = 0.1
    rate_frames: float = 10.0
    class_strength: float = 10.0
    pd_min: float = 0.02
    pd_max: float = 0.98

    def __post_init__(self) -> None:
        if not 0.0 < self.pd_mean < 1.0:
            raise ExistenceError(f"pd_mean {self.pd_mean} is not in (0, 1)")
        if not 0.0 < self.pd_min < self.pd_max < 1.0:
            raise ExistenceError(f"need 0 < pd_min < pd_max < 1, got {self.pd_min}, {self.pd_max}")
        for name in ("pd_strength", "pd_class_strength", "rate_frames", "class_strength"):
            if getattr(self, name) < 0:
                raise ExistenceError(f"{name} must not be negative")
        if self.clutter_rate <= 0 or self.birth_rate <= 0:
            raise ExistenceError("clutter_rate and birth_rate must be positive")


class SensorStatistics:
    """``P_D`` per class and the clutter and birth rates, learned during a run
    (docs/design-existence.md §5).

    - ``P_D``: Beta over the frames in which a *confirmed* landmark was predicted visible
      (frames after its confirmation only, so that the selection by confirmation does not bias
      it), a hit counting the weight of the detections that went to it (at most 1). Per class
      (the landmark's dominant class), shrunk to the global value with ``pd_class_strength``.
    - clutter: Gamma over detections per frame that became nothing (detections of discarded
      tentative landmarks, detections a strategy rejected), and their predicted classes' shares.
    - birth: Gamma over landmarks confirmed per frame.
    """

    def __init__(self, num_classes: int, priors: ExistencePriors) -> None:
        self.K = int(num_classes)
        self.priors = priors
        self.pd_hits = np.zeros(self.K)
        self.pd_frames = np.zeros(self.K)
        self.clutter_by_class = np.zeros(self.K)
        self.births = 0.0
        self.frames = 0

    # ---------------------------------------------------------------- observations
    def add_frame(self) -> None:
        self.frames += 1

    def add_visible(self, classes: np.ndarray, hits: np.ndarray) -> None:
        """Confirmed landmarks of dominant ``classes`` (N,) predicted visible in one frame, with
        the detection weight each received (N,), clipped to [0, 1]."""
        if len(classes):
            np.add.at(self.pd_frames, classes, 1.0)
            np.add.at(self.pd_hits, classes, np.clip(hits, 0.0, 1.0))

    def add_clutter(self, classes: np.ndarray) -> None:
        """Detections that became nothing, by predicted class (M,)."""
        if len(classes):
            np.add.at(self.clutter_by_class, np.asarray(classes, dtype=np.int64), 1.0)

    def add_birth(self, count: int = 1) -> None:
        self.births += count

    # ---------------------------------------------------------------- estimates
    def p_detect(self) -> np.ndarray:
        """Posterior mean ``P_D`` per class (K,), clipped to ``[pd_min, pd_max]``."""
        pr = self.priors
        hits, frames = self.pd_hits.sum(), self.pd_frames.sum()
        g = (pr.pd_mean * pr.pd_strength + hits) / (pr.pd_strength + frames)
        per = (g * pr.pd_class_strength + self.pd_hits) / (pr.pd_class_strength + self.pd_frames)
        return np.clip(per, pr.pd_min, pr.pd_max)

    def p_detect_global(self) -> float:
        pr = self.priors
        g = (pr.pd_mean * pr.pd_strength + self.pd_hits.sum()) / (
            pr.pd_strength + self.pd_frames.sum()
        )
        return float(np.clip(g, pr.pd_min, pr.pd_max))

    def clutter_rate(self) -> float:
        """Posterior mean of the clutter detections per frame."""
        pr = self.priors
        return float(
            (pr.clutter_rate * pr.rate_frames + self.clutter_by_class.sum())
            / (pr.rate_frames + self.frames)
        )

    def birth_rate(self) -> float:
        """Posterior mean of the landmarks confirmed per frame."""
        pr = self.priors
        return float(
            (pr.birth_rate * pr.rate_frames + self.births) / (pr.rate_frames + self.frames)
        )

    def clutter_class_share(self) -> np.ndarray:
        """Each predicted class's share of the clutter (K,), shrunk to ``1/K``."""
        pr = self.priors
        c = self.clutter_by_class
        return (c + pr.class_strength / self.K) / (c.sum() + pr.class_strength)

    def birth_log_odds(self) -> float:
        """``l_0 = log(lambda_b / lambda_c)`` (docs/design-existence.md §2)."""
        return math.log(self.birth_rate() / self.clutter_rate())

    def summary(self, class_names: tuple[str, ...] | None = None) -> dict[str, object]:
        """The learned values for the run summary."""
        pd = self.p_detect()
        share = self.clutter_class_share()
        names = class_names or tuple(str(k) for k in range(self.K))
        seen = self.pd_frames > 0
        return {
            "p_detect": self.p_detect_global(),
            "p_detect_by_class": {
                names[k]: round(float(pd[k]), 4) for k in range(self.K) if seen[k]
            },
            "p_detect_frames": int(self.pd_frames.sum()),
            "clutter_per_frame": self.clutter_rate(),
            "clutter_share_by_class": {
                names[k]: round(float(share[k]), 4)
                for k in range(self.K)
                if self.clutter_by_class[k] > 0
            },
            "births_per_frame": self.birth_rate(),
            "birth_log_odds": self.birth_log_odds(),
            "frames": self.frames,
        }


def frame_log_likelihood_ratio(
    weights: np.ndarray,
    log_lik: np.ndarray,
    log_clutter: np.ndarray,
    p_d: float,
    max_hit: float = math.inf,
) -> float:
    """One frame's existence increment of a landmark predicted visible
    (docs/design-existence.md §3): the expected log-likelihood ratio over the association
    posterior, ``sum_i w_i log(P_D L_i / kappa_i) + (1 - sum_i w_i) log(1 - P_D)``.

    ``weights`` (M,) are the association weights of the detections that went to the landmark
    this frame (scaled to sum at most 1: one object appears once per frame), ``log_lik`` (M,)
    their ``log L_i`` under it, ``log_clutter`` (M,) their ``log kappa_i``. No detection: a
    miss, ``log(1 - P_D)``. ``max_hit`` caps each detection's ``log(P_D L_i / kappa_i)``
    (docs/design-existence.md §3: clutter that repeats at one place is not the uniform clutter
    the ratio assumes)."""
    w = np.asarray(weights, dtype=float)
    total = float(w.sum())
    if total > 1.0:
        w = w / total
        total = 1.0
    llr = np.minimum(math.log(p_d) + np.asarray(log_lik) - np.asarray(log_clutter), max_hit)
    hit = float(np.dot(w, llr))
    return hit + (1.0 - total) * math.log(1.0 - p_d)


def visible_volume(sensor: SensorModel, height: float) -> float:
    """The volume (m³) the clutter density refers to (docs/design-existence.md §6): the sensor's
    horizontal sector ``hfov/2 * max_range^2`` times the height band ``height`` in which
    detections lie."""
    hfov = math.radians(min(sensor.horizontal_fov_deg, 360.0))
    return 0.5 * hfov * sensor.max_range**2 * max(height, 1e-6)


class ObservedSensor:
    """The field of view seen so far, for data without sensor metadata
    (docs/design-existence.md §6): range up to the largest detection range, horizontal field of
    view twice the largest absolute azimuth of a detection, vertical twice the largest
    elevation; a landmark is predicted visible inside it."""

    def __init__(self) -> None:
        self.max_range = 0.0
        self.max_azimuth = 0.0
        self.max_elevation = 0.0

    def add(self, z: np.ndarray) -> None:
        """Body-frame detection positions (M, 3)."""
        if not len(z):
            return
        r = np.linalg.norm(z, axis=1)
        self.max_range = max(self.max_range, float(r.max()))
        az = np.degrees(np.abs(np.arctan2(z[:, 1], z[:, 0])))
        self.max_azimuth = max(self.max_azimuth, float(az.max()))
        el = np.degrees(np.abs(np.arctan2(z[:, 2], np.linalg.norm(z[:, :2], axis=1))))
        self.max_elevation = max(self.max_elevation, float(el.max()))

    def model(self) -> SensorModel | None:
        if self.max_range <= 0.0:
            return None
        return SensorModel(
            max_range=self.max_range,
            horizontal_fov_deg=min(360.0, 2.0 * self.max_azimuth + 1e-6),
            vertical_fov_deg=min(180.0, 2.0 * self.max_elevation + 1e-6),
        )


class HeightBand:
    """The height (m) of the band in which detections lie, for :func:`visible_volume`
    (docs/design-existence.md §6): the 5-95% range of the detections' world heights, at least
    ``sqrt(2 pi * 2 median(Rw_zz))`` (planar data: the thickness a Gaussian of the gate's
    vertical variance spreads a detection over). Kept from a bounded sample of detections."""

    def __init__(self, capacity: int = 4000) -> None:
        self.capacity = int(capacity)
        # preallocated buffers: the statistics are recomputed on every frame that adds
        # detections until the sample is full, so the sample is not rebuilt from lists each time
        self._z = np.empty(self.capacity)
        self._var = np.empty(self.capacity)
        self._n = 0
        self._value: float | None = None

    def add(self, zw_z: np.ndarray, Rw_zz: np.ndarray) -> None:
        room = self.capacity - self._n
        if room <= 0 or not len(zw_z):
            return
        k = min(room, len(zw_z))
        self._z[self._n : self._n + k] = np.asarray(zw_z[:k], dtype=float)
        self._var[self._n : self._n + k] = np.asarray(Rw_zz[:k], dtype=float)
        self._n += k
        self._value = None

    def height(self) -> float:
        if self._value is None:
            if not self._n:
                return 1.0
            lo, hi = np.quantile(self._z[: self._n], [0.05, 0.95])
            floor = math.sqrt(2.0 * math.pi * 2.0 * float(np.median(self._var[: self._n])))
            self._value = max(float(hi - lo), floor)
        return self._value


def existence_metrics(report: dict | None) -> dict[str, object]:
    """The run summary's existence report (``RunSummary.extra["existence"]``) as flat metrics
    (``existence_*``) for the metrics table and JSON: only the rule for the count rule, nothing
    without a report (a result export evaluated later does not say which rule made it)."""
    if not report:
        return {}
    if report.get("rule") != ConfirmationRule.EXISTENCE.value:
        return {"confirmation_rule": report.get("rule")}
    return {
        "confirmation_rule": report["rule"],
        "existence_p_detect": report.get("p_detect"),
        "existence_p_detect_by_class": report.get("p_detect_by_class"),
        "existence_clutter_per_frame": report.get("clutter_per_frame"),
        "existence_births_per_frame": report.get("births_per_frame"),
        "existence_birth_log_odds": report.get("birth_log_odds"),
        "existence_volume_m3": report.get("volume"),
        "existence_visibility": report.get("visibility"),
        "existence_tentative_at_end": report.get("tentative_at_end"),
    }
