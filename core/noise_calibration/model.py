"""The noise calibration's model and results (DESIGN.md §2.9): the scale factors on the
stated covariances, the pairs' terms, one calibration's outcome and its metrics."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


class NoiseCalibrationError(ValueError):
    """Inputs of the wrong shape or order for the noise calibration."""


@dataclass(frozen=True)
class NoiseScales:
    """Factors on the stated covariances (module docstring, step 2): ``rotation`` on the
    odometry covariance's rotation block, ``translation`` on its translation block (the cross
    block takes the geometric mean), ``detection`` (``kappa``) on every detection covariance."""

    rotation: float = 1.0
    translation: float = 1.0
    detection: float = 1.0

    @property
    def is_identity(self) -> bool:
        return self.rotation == 1.0 and self.translation == 1.0 and self.detection == 1.0

    def odometry_factor(self) -> np.ndarray:
        """``D`` (6,): the odometry covariance becomes ``D[:, None] * Q * D[None, :]``."""
        return np.array([math.sqrt(self.rotation)] * 3 + [math.sqrt(self.translation)] * 3)

    def odometry_covariance(self, Q: np.ndarray) -> np.ndarray:
        """``D Q D`` for one (6, 6) or many (N, 6, 6) stated covariances."""
        d = self.odometry_factor()
        return np.asarray(Q, dtype=float) * d[:, None] * d[None, :]

    def relative_to(self, other: NoiseScales) -> NoiseScales:
        """The factors that turn covariances scaled by ``other`` into ones scaled by ``self``."""
        return NoiseScales(
            self.rotation / other.rotation,
            self.translation / other.translation,
            self.detection / other.detection,
        )

    def for_use(self, lower_detections: bool = False) -> NoiseScales:
        """The factors the estimator applies (DESIGN.md §2.9). A detection scale above 1 (the
        stated detection covariance is too small) is applied as it is; one below 1, unless
        ``lower_detections``, as a ratio: the detections keep their stated covariance and the
        odometry's factors are divided by it. Short re-observations measure only the part of
        a detection's error that changes from frame to frame; a stated covariance larger than
        that may be deliberate (a tree trunk's centre moves with the viewpoint over a
        landmark's life), and what the estimate needs right is the balance between odometry
        and detections. Overconfident detections are never kept."""
        if self.detection >= 1.0 or lower_detections:
            return self
        k = self.detection
        return NoiseScales(self.rotation / k, self.translation / k, 1.0)

    def adopt(self, other: NoiseScales, tolerance: float) -> NoiseScales:
        """These factors with each one of ``other`` taken where it differs by more than the
        factor ``1 + tolerance`` (a refit changes only what it really moved: every change
        re-weights factors of the whole graph)."""
        limit = math.log1p(tolerance)

        def pick(a: float, b: float) -> float:
            return b if abs(math.log(b / a)) > limit else a

        odometry = (
            pick(self.rotation, other.rotation) != self.rotation
            or pick(self.translation, other.translation) != self.translation
        )
        return NoiseScales(
            other.rotation if odometry else self.rotation,
            other.translation if odometry else self.translation,
            pick(self.detection, other.detection),
        )

    def differs(self, other: NoiseScales, tolerance: float) -> bool:
        """Does any factor differ from ``other``'s by more than the factor ``1 + tolerance``?"""
        limit = math.log1p(tolerance)
        pairs = zip(
            (self.rotation, self.translation, self.detection),
            (other.rotation, other.translation, other.detection),
            strict=True,
        )
        return any(abs(math.log(a / b)) > limit for a, b in pairs)


STATED = NoiseScales()


@dataclass(frozen=True)
class PairTerms:
    """Innovations of the re-observation pairs and their covariance terms (module docstring,
    step 2): ``r`` (P, 3) in frame ``k'``; ``A`` (P, 4, 3, 3) the terms ``A_rr``, ``A_tt``,
    ``A_rt``, ``A_det``; ``long`` (P,) true for long pairs (tracks, landmarks), false for
    links; ``radius`` the pairing radius (m); ``span`` (P, 2) the pair's frames ``(k, k')``
    (the collector's frame numbers, 0, 1, ...); ``links`` the number of links found when
    only an even subset of them is carried (:meth:`ReobservationCollector.terms` with
    ``max_links``), ``None`` when every link is."""

    r: np.ndarray
    A: np.ndarray
    long: np.ndarray
    radius: float
    span: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    links: int | None = None

    def __len__(self) -> int:
        return len(self.r)


@dataclass(frozen=True)
class NoiseCalibration:
    """The outcome of one calibration (module docstring).

    ``calibrated`` is false when the stated model was kept (``scales`` is then
    :data:`STATED`); ``message`` says why in a sentence. ``links`` and ``track_pairs`` count the
    pairs, ``dim`` the innovation axes used, ``log_se`` the standard errors of the log-scales
    (rotation, translation, detection; ``nan`` when not fitted), ``fixed`` the scales kept at
    the stated value, ``outlier_fraction`` the fitted share of wrong pairs, ``radius`` the
    pairing radius (m). ``nis`` maps ``odometry_stated``, ``odometry_calibrated``,
    ``detection_stated``, ``detection_calibrated`` to mean NIS (expected ``dim``)."""

    calibrated: bool
    scales: NoiseScales
    message: str
    links: int = 0
    track_pairs: int = 0
    dim: int = 3
    log_se: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    fixed: tuple[str, ...] = ()
    outlier_fraction: float = math.nan
    radius: float = math.nan
    nis: dict[str, float] = field(default_factory=dict)
    frame: int | None = None

    def for_use(self, lower_detections: bool = False) -> NoiseScales:
        """The factors the estimator applies (DESIGN.md §2.9): :meth:`NoiseScales.for_use`,
        except where the odometry was not measured (both of its scales ``fixed``). A ratio
        on an odometry the data did not measure says nothing about the balance of the two, so
        a detection scale below 1 is then applied to the detections themselves, raised to
        the scale the long pairs alone show (``nis["detection_horizon_growth"]`` times
        ``nis["detection_short_scale"]``: a detection covariance must cover the error over a
        landmark's life) and never above 1; without enough long pairs to show it the stated
        detection covariance is kept."""
        s = self.scales
        odometry_fixed = "rotation" in self.fixed and "translation" in self.fixed
        if lower_detections or s.detection >= 1.0 or not odometry_fixed:
            return s.for_use(lower_detections)
        long_scale = self.nis.get("detection_horizon_growth", math.nan) * self.nis.get(
            "detection_short_scale", math.nan
        )
        k = min(1.0, max(s.detection, long_scale)) if math.isfinite(long_scale) else 1.0
        return NoiseScales(s.rotation, s.translation, k)

    def sentences(self) -> list[str]:
        """Plain sentences: how wrong the stated covariances are, or why they were kept."""
        if not self.calibrated:
            return [self.message]
        out = []
        s = self.scales
        for what, value, name in (
            ("odometry rotation", s.rotation, "rotation"),
            ("odometry translation", s.translation, "translation"),
            ("detection", s.detection, "detection"),
        ):
            if name in self.fixed:
                out.append(f"the stated {what} covariance is kept")
            else:
                out.append(f"the stated {what} covariance is {_times(value)}")
        return ["; ".join(out) + f" ({self.message})"]

    def as_dict(self) -> dict[str, object]:
        """JSON-friendly summary (``RunSummary.extra["calibration"]``, the metrics)."""
        return {
            "calibrated": self.calibrated,
            "rotation_scale": self.scales.rotation,
            "translation_scale": self.scales.translation,
            "detection_scale": self.scales.detection,
            "links": self.links,
            "track_pairs": self.track_pairs,
            "dim": self.dim,
            "log_se": list(self.log_se),
            "fixed": list(self.fixed),
            "outlier_fraction": self.outlier_fraction,
            "radius": self.radius,
            "frame": self.frame,
            "message": self.message,
            "nis": dict(self.nis),
            "summary": " ".join(self.sentences()),
        }


def _times(value: float) -> str:
    """``4.0`` -> "4 times too small" (the true covariance is 4 times the stated)."""
    if 0.8 <= value <= 1.25:
        return f"about right (x{value:.2g})"
    if value > 1:
        return f"{value:.3g} times too small"
    return f"{1.0 / value:.3g} times too large"


def calibration_metrics(report: dict | None) -> dict[str, object]:
    """Flat metric keys of an estimator's calibration report (``RunSummary.extra
    ["calibration"]``, :meth:`.Estimator.calibration_report`) for the run's metrics: the mode,
    the model in use, the mean NIS of the final fit under the stated and the calibrated model
    (``nis_dim`` is what a consistent model gives), the associations' mean D2 before and
    after the switch (below 3 by the gate's selection), and the summary sentence."""
    if not report:
        return {}
    final = report.get("final") or {}
    nis = final.get("nis") or {}
    in_use = report.get("in_use") or {}
    assoc = report.get("nis_associations") or {}
    out: dict[str, object] = {
        "calibration_mode": report.get("mode"),
        "calibration_switch_frame": report.get("switch_frame"),
        "calibration_rotation_scale": in_use.get("rotation_scale"),
        "calibration_translation_scale": in_use.get("translation_scale"),
        "calibration_detection_scale": in_use.get("detection_scale"),
        "calibration_links": final.get("links"),
        "nis_dim": final.get("dim"),
    }
    for key in (
        "odometry_stated",
        "odometry_calibrated",
        "detection_stated",
        "detection_calibrated",
    ):
        v = nis.get(key)
        out[f"nis_{key}"] = None if v is None or not math.isfinite(v) else float(v)
    out["nis_associations_stated"] = assoc.get("stated")
    out["nis_associations_calibrated"] = assoc.get("calibrated")
    out["calibration_summary"] = report.get("summary")
    return out
