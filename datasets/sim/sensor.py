"""Sensor, classifier and odometry noise models of the simulator (docs/simulation.md).

All samplers are vectorised over detections or frames and take an explicit
``numpy.random.Generator``; none keeps state, so the same generator state gives the same data.
The covariances the models report are exactly the covariances of the noise they add, so the
simulated data are statistically consistent (a test checks it).

Frames: detector quantities are in the body frame (x forward, y left, z up, DESIGN.md §1);
odometry noise is a right perturbation ``T_meas = T_true @ Exp(xi)`` with ``xi`` in GTSAM's
tangent order ``(rx, ry, rz, tx, ty, tz)``, which is what ``BetweenFactorPose3`` assumes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bpda_slam.core.geometry import exp_se3
from bpda_slam.core.types import SensorModel


@dataclass(frozen=True)
class DetectorModel:
    """Range- and field-of-view-limited object detector.

    Detection probability of a visible landmark at range ``r``::

        p_d(r) = p_near - (p_near - p_far) * (r / max_range)^2

    Position noise is Gaussian, anisotropic around the bearing unit vector ``u = p / |p|``::

        sigma_range(r)   = scale * (sigma0 + k_range * r)
        sigma_bearing(r) = scale * (sigma0 + k_bearing * r)
        R(p) = sigma_bearing^2 I + (sigma_range^2 - sigma_bearing^2) u u^T

    False positives: ``Poisson(fp_rate)`` per frame, uniform in the volume of the field of view
    intersected with the height band ``z_band`` (body-frame heights; for the planar worlds,
    whose body frame is at z = 0, the world heights of the objects), reported with the
    covariance ``R`` of a detection at their position.

    Phantoms (``phantom_rate`` > 0, the ``sim:phantoms`` preset): per frame with at least one
    true detection, ``phantom_rate`` false positives (an integer part always, the fraction with
    that probability), each placed at a distance uniform in ``phantom_distance`` (m) in a
    uniformly random 3D direction from one of the frame's true detections chosen at random;
    transient (drawn afresh every frame), with random class evidence like other clutter.
    """

    sensor: SensorModel
    p_near: float = 0.95
    p_far: float = 0.6
    sigma0: float = 0.03
    k_range: float = 0.02
    k_bearing: float = 0.008
    scale: float = 1.0
    fp_rate: float = 0.2
    z_band: tuple[float, float] = (0.0, 2.0)
    phantom_rate: float = 0.0
    phantom_distance: tuple[float, float] = (0.4, 1.5)

    def detection_probability(self, r: np.ndarray) -> np.ndarray:
        """``p_d(r)`` for ranges ``(M,)`` (clipped to [0, 1])."""
        x = np.clip(np.asarray(r, dtype=float) / self.sensor.max_range, 0.0, 1.0)
        return np.clip(self.p_near - (self.p_near - self.p_far) * x**2, 0.0, 1.0)

    def sigmas(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(sigma_range, sigma_bearing)`` in metres for ranges ``(M,)``."""
        r = np.asarray(r, dtype=float)
        return (
            self.scale * (self.sigma0 + self.k_range * r),
            self.scale * (self.sigma0 + self.k_bearing * r),
        )

    def covariance(self, p_body: np.ndarray) -> np.ndarray:
        """Noise covariances ``(M, 3, 3)`` of detections of true body positions ``(M, 3)``."""
        p = np.atleast_2d(np.asarray(p_body, dtype=float))
        r = np.linalg.norm(p, axis=1)
        u = p / np.maximum(r, 1e-9)[:, None]
        s_r, s_b = self.sigmas(r)
        uu = u[:, :, None] * u[:, None, :]
        return s_b[:, None, None] ** 2 * np.eye(3) + (s_r**2 - s_b**2)[:, None, None] * uu

    def sample_measurements(
        self, rng: np.random.Generator, p_body: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Noisy positions ``(M, 3)`` and their covariances ``(M, 3, 3)``.

        ``z = p + A n`` with ``n ~ N(0, I)`` and ``A = sigma_b I + (sigma_r - sigma_b) u u^T``,
        so that ``A A^T = R(p)``.
        """
        p = np.atleast_2d(np.asarray(p_body, dtype=float))
        r = np.linalg.norm(p, axis=1)
        u = p / np.maximum(r, 1e-9)[:, None]
        s_r, s_b = self.sigmas(r)
        n = rng.standard_normal(p.shape)
        along = np.sum(u * n, axis=1)
        z = p + s_b[:, None] * n + ((s_r - s_b) * along)[:, None] * u
        return z, self.covariance(p)

    def sample_false_positives(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """``count`` body-frame points ``(count, 3)`` uniform in the field of view ∩ height band.

        Uniform in volume: ``r = R w^(1/3)``, azimuth uniform, sin(elevation) uniform; points
        outside the height band are rejected and redrawn.
        """
        out = np.empty((0, 3))
        half_h = np.radians(min(self.sensor.horizontal_fov_deg, 360.0)) / 2.0
        half_v = np.radians(min(self.sensor.vertical_fov_deg, 180.0)) / 2.0
        lo, hi = self.z_band
        while out.shape[0] < count:
            m = max(16, 3 * (count - out.shape[0]))
            r = self.sensor.max_range * rng.random(m) ** (1.0 / 3.0)
            az = rng.uniform(-half_h, half_h, m)
            sin_el = rng.uniform(-np.sin(half_v), np.sin(half_v), m)
            cos_el = np.sqrt(1.0 - sin_el**2)
            p = np.stack([r * cos_el * np.cos(az), r * cos_el * np.sin(az), r * sin_el], axis=1)
            out = np.concatenate([out, p[(p[:, 2] >= lo) & (p[:, 2] <= hi)]])
        return out[:count]

    def sample_phantoms(
        self, rng: np.random.Generator, frame: np.ndarray, p_body: np.ndarray, num_frames: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Phantoms near the true detections: their frames ``(P,)`` and body positions
        ``(P, 3)``, given the true detections' frames ``frame`` (M,) and noisy body positions
        ``p_body`` (M, 3) of a ``num_frames``-frame run."""
        if self.phantom_rate <= 0 or not len(frame):
            return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        counts = np.bincount(frame, minlength=num_frames)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        whole, frac = divmod(self.phantom_rate, 1.0)
        n = np.where(counts > 0, int(whole) + (rng.random(num_frames) < frac), 0)
        fr = np.repeat(np.arange(num_frames), n)
        order = np.argsort(frame, kind="stable")
        pick = order[starts[fr] + (rng.random(len(fr)) * counts[fr]).astype(np.int64)]
        u = rng.standard_normal((len(fr), 3))
        u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
        lo, hi = self.phantom_distance
        d = rng.uniform(lo, hi, len(fr))
        return fr, p_body[pick] + d[:, None] * u

    def clutter_volume(self) -> float:
        """Volume (m³) of the field of view ∩ height band ``z_band``: where clutter lives.

        Band ``[0, h]`` (starting at the sensor height): with ``s = sin(vfov / 2)`` and
        ``r* = h / s``, the band cuts the sector above ``r*``:
        ``V = hfov * (s r*³ / 3 + h (R² - r*²) / 2)`` for ``R > r*``, else ``hfov s R³ / 3``.
        Any other band ``[lo, hi]``: :meth:`_band_volume`.
        """
        lo, hi = self.z_band
        if lo != 0.0:
            return self._band_volume(lo, hi)
        hfov = np.radians(min(self.sensor.horizontal_fov_deg, 360.0))
        s = np.sin(np.radians(min(self.sensor.vertical_fov_deg, 180.0)) / 2.0)
        big_r = self.sensor.max_range
        r_star = hi / s if s > 0 else np.inf
        if big_r <= r_star:
            return float(hfov * s * big_r**3 / 3.0)
        return float(hfov * (s * r_star**3 / 3.0 + hi * (big_r**2 - r_star**2) / 2.0))

    def _band_volume(self, lo: float, hi: float) -> float:
        """Volume (m³) of the field of view ∩ the body-frame height band ``[lo, hi]``.

        In cylindrical coordinates (horizontal distance ``rho``, height ``z``) the field of
        view at height ``z`` spans ``|z| / tan(vfov / 2) <= rho <= sqrt(R² - z²)``, which is
        not empty for ``|z| <= R s`` (``s = sin(vfov / 2)``); integrating ``rho`` over it
        gives ``(R² - z² / s²) / 2`` per unit height, so with ``G(z) = R² z / 2 - z³ / (6 s²)``
        and ``c(z) = clip(z, -R s, R s)``: ``V = hfov * (G(c(hi)) - G(c(lo)))`` (for
        ``lo = 0`` this is the closed form of :meth:`clutter_volume`).
        """
        hfov = np.radians(min(self.sensor.horizontal_fov_deg, 360.0))
        s = np.sin(np.radians(min(self.sensor.vertical_fov_deg, 180.0)) / 2.0)
        big_r = self.sensor.max_range
        if s <= 0 or hi <= lo:
            return 0.0
        z_max = big_r * s

        def g(z: float) -> float:
            z = min(max(z, -z_max), z_max)
            return big_r**2 * z / 2.0 - z**3 / (6.0 * s**2)

        return float(hfov * (g(hi) - g(lo)))

    def clutter_intensity(self) -> float:
        """False positives per m³ per frame (``fp_rate / clutter_volume``), for PDA-style models."""
        return self.fp_rate / self.clutter_volume()


def confusion_matrix(
    class_names: tuple[str, ...],
    similar_pairs: tuple[tuple[str, str], ...],
    confusion: float,
    background: float,
) -> np.ndarray:
    """Classifier confusion ``C[true, predicted]`` (rows sum to 1, symmetric).

    Row ``k``: the similar partner of ``k`` (if any) gets exactly ``confusion``, the ``m_k``
    classes that are neither ``k`` nor its partner share ``background`` equally, and ``k``
    keeps the rest::

        C[k, partner(k)] = c,   C[k, j] = b / m_k,   C[k, k] = 1 - c - b
    """
    k = len(class_names)
    index = {name: i for i, name in enumerate(class_names)}
    partner = np.zeros((k, k))
    for a, b in similar_pairs:
        partner[index[a], index[b]] = partner[index[b], index[a]] = 1.0
    if np.any(partner.sum(axis=1) > 1):
        raise ValueError("confusion_matrix: a class appears in more than one similar pair")
    others = np.ones((k, k)) - np.eye(k) - partner
    m = others.sum(axis=1, keepdims=True)
    spread = np.divide(others, m, out=np.zeros_like(others), where=m > 0)
    b_k = np.where(m[:, 0] > 0, background, 0.0)
    C = confusion * partner + b_k[:, None] * spread
    return C + np.diag(1.0 - C.sum(axis=1))


@dataclass(frozen=True)
class ClassifierModel:
    """A classifier with confusion matrix ``C[true, predicted]`` producing probability vectors.

    For a true class ``k``: the predicted class is ``hat_k ~ Categorical(C[k])``; its
    probability is the confidence ``q = 0.5 + 0.5 * Beta(conf_a, conf_b)`` (so it is always the
    argmax); the remaining ``1 - q`` is split over the other classes by a Dirichlet whose
    concentrations follow the confusion row of ``hat_k`` (similar classes get most of it)::

        beta_j ∝ (C[hat_k, j] + eps) for j != hat_k,  normalised to sum to (K - 1).

    False positives (no true class) get ``hat_k`` uniform over the K classes and the same
    vector construction. ``score`` of a detection is ``q``.
    """

    confusion: np.ndarray
    conf_a: float = 4.0
    conf_b: float = 2.0
    eps: float = 0.01

    @property
    def num_classes(self) -> int:
        return int(self.confusion.shape[0])

    def sample_predicted(self, rng: np.random.Generator, true_class: np.ndarray) -> np.ndarray:
        """Predicted classes ``(M,)`` drawn from the confusion rows of ``true_class`` ``(M,)``."""
        true_class = np.asarray(true_class, dtype=np.int64)
        cdf = np.cumsum(self.confusion[true_class], axis=1)
        u = rng.random(true_class.shape[0]) * cdf[:, -1]
        return np.minimum((u[:, None] >= cdf).sum(axis=1), self.num_classes - 1)

    def sample_probabilities(
        self, rng: np.random.Generator, predicted: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Probability vectors ``(M, K)`` peaked on ``predicted`` and their confidences ``(M,)``."""
        predicted = np.asarray(predicted, dtype=np.int64)
        m, k = predicted.shape[0], self.num_classes
        q = 0.5 + 0.5 * rng.beta(self.conf_a, self.conf_b, m)
        if k == 1:
            return np.ones((m, 1)), q
        rows = self.confusion[predicted] + self.eps
        rows[np.arange(m), predicted] = 0.0
        beta = (k - 1) * rows / rows.sum(axis=1, keepdims=True)
        g = rng.gamma(np.where(beta > 0, beta, 1.0))
        g[np.arange(m), predicted] = 0.0
        probs = (1.0 - q)[:, None] * g / g.sum(axis=1, keepdims=True)
        probs[np.arange(m), predicted] = q
        return probs, q


@dataclass(frozen=True)
class OdometryNoiseModel:
    """Odometry noise proportional to the motion of each step, with floors on every axis.

    For a ground-truth step of translation ``d = |t|`` (m) and rotation ``a = |log R|`` (rad),
    the standard deviations in GTSAM tangent order are (all times ``scale``)::

        rx, ry: k_tilt * a + floor_tilt       rz: k_rotation * a + floor_rotation
        tx, ty: k_translation * d + floor_translation   tz: k_vertical * d + floor_vertical

    ``xi ~ N(0, diag(sigma^2))`` and ``T_meas = T_true @ Exp(xi)``; the reported covariance is
    ``diag(sigma^2)``. The floors make it positive definite and, at a fixed frame rate, are
    what makes long runs drift (the proportional terms are small per 10 Hz step). The
    defaults are a ground robot's (``k_tilt = k_vertical = 0``: roll, pitch and height barely
    move); :data:`HANDHELD_ODOMETRY` is a carried sensor's, with noise growing with the motion
    on all six axes.
    """

    k_translation: float = 0.02
    k_rotation: float = float(np.radians(1.0))
    floor_translation: float = 1e-3
    floor_rotation: float = 5e-4
    floor_vertical: float = 1e-3
    floor_tilt: float = 5e-5
    scale: float = 1.0
    k_tilt: float = 0.0
    k_vertical: float = 0.0

    def sigmas(self, distance: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """Standard deviations ``(F, 6)`` of steps of ``distance`` (F,) m, ``rotation`` (F,) rad."""
        d = np.asarray(distance, dtype=float)
        a = np.asarray(rotation, dtype=float)
        sig = np.empty((d.shape[0], 6))
        sig[:, 0] = sig[:, 1] = self.k_tilt * a + self.floor_tilt
        sig[:, 2] = self.k_rotation * a + self.floor_rotation
        sig[:, 3] = sig[:, 4] = self.k_translation * d + self.floor_translation
        sig[:, 5] = self.k_vertical * d + self.floor_vertical
        return self.scale * sig

    def sample(
        self, rng: np.random.Generator, T_prev_curr: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Noisy steps ``(F, 4, 4)`` and covariances ``(F, 6, 6)`` for true steps ``(F, 4, 4)``."""
        T = np.asarray(T_prev_curr, dtype=float)
        d = np.linalg.norm(T[:, :3, 3], axis=1)
        cos_a = np.clip((np.trace(T[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
        sig = self.sigmas(d, np.arccos(cos_a))
        xi = sig * rng.standard_normal(sig.shape)
        T_meas = np.stack([T[i] @ exp_se3(xi[i]) for i in range(T.shape[0])])
        cov = np.zeros((T.shape[0], 6, 6))
        idx = np.arange(6)
        cov[:, idx, idx] = sig**2
        return T_meas, cov


HANDHELD_ODOMETRY = OdometryNoiseModel(
    k_tilt=float(np.radians(0.5)),
    floor_tilt=1e-4,
    k_vertical=0.02,
)
"""The odometry of a sensor carried by a walker (``sim:handheld``), visual-inertial-like:
the ground robot's heading and horizontal terms; roll and pitch noise growing with the
rotation at half the heading's rate (0.5 deg per rad: gravity keeps the tilt better observed
than the heading) on a floor of 1e-4 rad per step; height noise growing with the distance
like the horizontal translation's (2 %) on the 1e-3 m floor."""
