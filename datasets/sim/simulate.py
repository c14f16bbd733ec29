"""Turn a :class:`World` and the sensor models into frames (docs/simulation.md).

Generation is vectorised: a ``cKDTree`` over the landmarks finds those in range of every pose
at once, and every per-detection quantity is computed on flat arrays. The result is a
:class:`SimLog` of packed arrays; :class:`SimFrames` presents it as the ``Sequence[Frame]`` an
``InMemoryDataset`` holds, building each ``Frame`` (with the core types' checks) on access, so
a 20,000-frame world costs arrays, not half a million Python objects, until it is read.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from bpda_slam.core.types import Detection, Frame, Odometry

from ..loading import FrameIndexing
from .sensor import ClassifierModel, DetectorModel, OdometryNoiseModel
from .world import World

INITIAL_POSE_SIGMA = 1e-4
"""Standard deviation (rad, m) on every axis of frame 0's odometry (the initial pose)."""


@dataclass(frozen=True)
class SimLog:
    """Every simulated quantity as packed arrays (F frames, M detections, K classes).

    Per frame: ``stamps`` (F,), ``T_world_body`` (F, 4, 4) ground truth, ``odom_T`` (F, 4, 4)
    measured ``T_prev_curr`` (frame 0: the initial pose), ``odom_cov`` (F, 6, 6).
    Detections of frame ``f`` are rows ``det_offsets[f]:det_offsets[f + 1]`` of
    ``det_position`` (M, 3) body frame, ``det_covariance`` (M, 3, 3), ``det_probs`` (M, K),
    ``det_score`` (M,), ``det_gt`` (M,) ground-truth landmark id or -1 for a false positive,
    ``det_true_class`` (M,) (-1 for false positives) and ``det_pred_class`` (M,).
    """

    stamps: np.ndarray
    T_world_body: np.ndarray
    odom_T: np.ndarray
    odom_cov: np.ndarray
    det_offsets: np.ndarray
    det_position: np.ndarray
    det_covariance: np.ndarray
    det_probs: np.ndarray
    det_score: np.ndarray
    det_gt: np.ndarray
    det_true_class: np.ndarray
    det_pred_class: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.stamps.shape[0])

    @property
    def num_detections(self) -> int:
        return int(self.det_gt.shape[0])

    @property
    def det_frame(self) -> np.ndarray:
        """Frame index ``(M,)`` of every detection."""
        return np.repeat(np.arange(self.num_frames), np.diff(self.det_offsets))

    def frame(self, index: int) -> Frame:
        """Build frame ``index`` as the core ``Frame`` (its constructors check every field)."""
        a, b = int(self.det_offsets[index]), int(self.det_offsets[index + 1])
        detections = Detection.batch(
            self.det_position[a:b],
            self.det_covariance[a:b],
            self.det_probs[a:b],
            scores=self.det_score[a:b],
            gt_landmarks=self.det_gt[a:b],
            has_gt=True,
        )
        return Frame(
            index=index,
            stamp=float(self.stamps[index]),
            odometry=Odometry(self.odom_T[index], self.odom_cov[index]),
            detections=detections,
            T_world_body_gt=self.T_world_body[index],
        )


class SimFrames(FrameIndexing, Sequence[Frame]):
    """The frames of a :class:`SimLog` as a read-only sequence, built on first access and then
    kept (a run, its metrics and its log all read the same frames)."""

    def __init__(self, log: SimLog) -> None:
        self.log = log
        self._cache: list[Frame | None] = [None] * log.num_frames

    def _frame(self, i: int) -> Frame:
        f = self._cache[i]
        if f is None:
            f = self._cache[i] = self.log.frame(i)
        return f

    def __getstate__(self) -> dict:
        return {"log": self.log}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["log"])  # type: ignore[misc]

    def __len__(self) -> int:
        return self.log.num_frames


def _relative_steps(T_world_body: np.ndarray) -> np.ndarray:
    """Ground-truth ``T_prev_curr`` (F-1, 4, 4) between consecutive poses."""
    R_prev = T_world_body[:-1, :3, :3]
    out = np.zeros((T_world_body.shape[0] - 1, 4, 4))
    out[:, :3, :3] = np.einsum("nji,njk->nik", R_prev, T_world_body[1:, :3, :3])
    dt = T_world_body[1:, :3, 3] - T_world_body[:-1, :3, 3]
    out[:, :3, 3] = np.einsum("nji,nj->ni", R_prev, dt)
    out[:, 3, 3] = 1.0
    return out


def simulate_odometry(
    rng: np.random.Generator, T_world_body: np.ndarray, model: OdometryNoiseModel
) -> tuple[np.ndarray, np.ndarray]:
    """Measured odometry ``(F, 4, 4)`` and covariances ``(F, 6, 6)``; frame 0 is the GT pose."""
    F = T_world_body.shape[0]
    odom_T = np.empty((F, 4, 4))
    odom_cov = np.empty((F, 6, 6))
    odom_T[0] = T_world_body[0]
    odom_cov[0] = np.eye(6) * INITIAL_POSE_SIGMA**2
    if F > 1:
        odom_T[1:], odom_cov[1:] = model.sample(rng, _relative_steps(T_world_body))
    return odom_T, odom_cov


def simulate(
    world: World,
    detector: DetectorModel,
    classifier: ClassifierModel,
    odometry: OdometryNoiseModel,
    seed: np.random.SeedSequence,
) -> SimLog:
    """Simulate odometry and detections of ``world``.

    ``seed`` is split into independent streams (odometry, true detections, false positives,
    classifier of true detections, ordering within a frame), so for example changing
    ``fp_rate`` leaves the odometry and the true detections (positions and class vectors)
    unchanged; only their order within a frame changes.
    """
    s_odom, s_det, s_fp, s_cls, s_order, s_ph = (np.random.default_rng(s) for s in seed.spawn(6))
    T = world.T_world_body
    F = world.num_frames
    odom_T, odom_cov = simulate_odometry(s_odom, T, odometry)

    # True detections: landmarks in range (2D ball is a superset of the 3D one), visible, kept
    # with probability p_d(r).
    tree = cKDTree(world.landmark_positions[:, :2])
    near = tree.query_ball_point(T[:, :2, 3], r=detector.sensor.max_range, return_sorted=True)
    counts = np.fromiter((len(n) for n in near), dtype=np.int64, count=F)
    lm = np.fromiter((j for n in near for j in n), dtype=np.int64, count=int(counts.sum()))
    fr = np.repeat(np.arange(F), counts)
    p_body = np.einsum("nji,nj->ni", T[fr, :3, :3], world.landmark_positions[lm] - T[fr, :3, 3])
    vis = detector.sensor.visible(p_body) if lm.size else np.zeros(0, dtype=bool)
    fr, lm, p_body = fr[vis], lm[vis], p_body[vis]
    keep = s_det.random(lm.shape[0]) < detector.detection_probability(
        np.linalg.norm(p_body, axis=1)
    )
    fr, lm, p_body = fr[keep], lm[keep], p_body[keep]
    z_tp, cov_tp = detector.sample_measurements(s_det, p_body)
    true_cls = world.landmark_classes[lm]
    pred_tp = classifier.sample_predicted(s_cls, true_cls)
    probs_tp, score_tp = classifier.sample_probabilities(s_cls, pred_tp)

    # False positives: Poisson count per frame, uniform in the field of view.
    n_fp = s_fp.poisson(detector.fp_rate, F) if detector.fp_rate > 0 else np.zeros(F, np.int64)
    fr_fp = np.repeat(np.arange(F), n_fp)
    z_fp = detector.sample_false_positives(s_fp, int(n_fp.sum()))
    cov_fp = detector.covariance(z_fp) if z_fp.shape[0] else np.zeros((0, 3, 3))
    pred_fp = s_fp.integers(0, classifier.num_classes, fr_fp.shape[0])
    probs_fp, score_fp = classifier.sample_probabilities(s_fp, pred_fp)
    # Phantoms (sim:phantoms): transient false positives near the true detections.
    fr_ph, z_ph = detector.sample_phantoms(s_ph, fr, z_tp, F)
    if len(fr_ph):
        pred_ph = s_ph.integers(0, classifier.num_classes, fr_ph.shape[0])
        probs_ph, score_ph = classifier.sample_probabilities(s_ph, pred_ph)
        fr_fp = np.concatenate([fr_fp, fr_ph])
        z_fp = np.concatenate([z_fp, z_ph])
        cov_fp = np.concatenate([cov_fp, detector.covariance(z_ph)])
        pred_fp = np.concatenate([pred_fp, pred_ph])
        probs_fp = np.concatenate([probs_fp, probs_ph])
        score_fp = np.concatenate([score_fp, score_ph])

    frame = np.concatenate([fr, fr_fp])
    pred = np.concatenate([pred_tp, pred_fp])
    probs = np.concatenate([probs_tp, probs_fp])
    score = np.concatenate([score_tp, score_fp])
    # Shuffle within each frame so that false positives are not always last.
    order = np.lexsort((s_order.random(frame.shape[0]), frame))
    offsets = np.zeros(F + 1, dtype=np.int64)
    np.cumsum(np.bincount(frame, minlength=F), out=offsets[1:])
    return SimLog(
        stamps=world.stamps.copy(),
        T_world_body=T.copy(),
        odom_T=odom_T,
        odom_cov=odom_cov,
        det_offsets=offsets,
        det_position=np.concatenate([z_tp, z_fp])[order],
        det_covariance=np.concatenate([cov_tp, cov_fp])[order],
        det_probs=probs[order],
        det_score=score[order],
        det_gt=np.concatenate([lm, np.full(fr_fp.shape[0], -1, dtype=np.int64)])[order],
        det_true_class=np.concatenate([true_cls, np.full(fr_fp.shape[0], -1)])[order],
        det_pred_class=pred[order],
    )
