"""Render an RGB-D sequence through a scene, cache it, and present it as a data set.

:func:`render_sequence` drives the robot along the scene's route (:func:`.scenes.drive_route`)
and, for every frame, ray casts the camera's view (:class:`.render.Renderer`), adds sensor
noise (:class:`.render.DepthSensorModel`), extracts the detections
(:class:`.perception.ObjectDetector`) and runs RGB-D odometry against the previous frame
(:class:`.odometry.RgbdOdometry`). Only the results are kept, as the simulator's packed
:class:`~bpda_slam.datasets.sim.simulate.SimLog` (odometry, detections with their ground-truth
ids, ground-truth poses) plus per-frame odometry flags and per-detection mask statistics;
images are not stored.

Every random draw of frame ``k`` comes from a generator seeded with ``(seed, k)`` and the
route does not depend on the number of frames, so the first ``N`` frames of a longer sequence
are exactly the sequence of ``N`` frames. The cache (:func:`load_or_render`) uses this: its
key is :data:`RENDER_VERSION`, the scene and every parameter except ``frames``, and a cached
sequence at least as long as the one asked for is cut to length instead of re-rendered.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from bpda_slam.core.geometry import T_inv, T_planar
from bpda_slam.datasets.loading import cache_dir, save_npz_atomic, validation_problems
from bpda_slam.datasets.sim.sensor import ClassifierModel, confusion_matrix
from bpda_slam.datasets.sim.simulate import INITIAL_POSE_SIGMA, SimLog

from .errors import RgbdError
from .odometry import OdometryModel, RgbdOdometry
from .perception import DetectorModel, FrameDetections, ObjectDetector
from .render import Camera, DepthSensorModel, Renderer
from .scenes import Scene, build_scene, drive_route

RENDER_VERSION = 1
"""Bumped whenever rendering, noise, detection or odometry change, so old caches are redone."""

_log = logging.getLogger(__name__)


class RgbdParams(BaseModel):
    """Parameters of ``rgbd:<scene>?k=v`` (defaults in one place; unknown keys rejected)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = Field(1, ge=0, description="random seed (object jitter, sensor noise, classifier)")
    frames: int = Field(900, ge=2, le=100_000, description="number of frames")
    width: int = Field(320, ge=32, le=1280, description="image width (pixels)")
    height: int = Field(240, ge=24, le=960, description="image height (pixels)")
    rate: float = Field(10.0, gt=0, le=100, description="frame rate (Hz)")
    speed: float = Field(0.45, gt=0, le=2, description="cruise speed (m/s)")
    turn_rate: float = Field(25.0, gt=0, le=180, description="maximum yaw rate (deg/s)")
    hfov: float = Field(60.0, ge=20, le=120, description="horizontal field of view (deg)")
    depth_noise: float = Field(1.0, ge=0, le=20, description="scale of the depth noise")
    max_range: float = Field(5.0, gt=0.5, le=20, description="detection range (m)")
    min_area: float = Field(0.002, ge=0, le=0.5, description="smallest mask (image fraction)")
    min_visible: float = Field(
        0.35, ge=0, le=1, description="smallest visible fraction of an object's surface"
    )
    p_detect: float = Field(0.95, gt=0, le=1, description="detection probability of a candidate")
    fp_rate: float = Field(0.1, ge=0, le=20, description="false positives per frame")
    confusion: float = Field(0.08, ge=0, le=0.5, description="confusion with the similar class")
    background_confusion: float = Field(
        0.03, ge=0, le=0.4, description="confusion with the unrelated classes (spread)"
    )
    odometry: Literal["color", "hybrid"] = Field(
        "color", description="open3d RGB-D odometry term (photometric, or photometric + depth)"
    )

    @model_validator(mode="after")
    def _check(self) -> RgbdParams:
        if self.confusion + self.background_confusion > 0.9:
            raise ValueError("confusion + background_confusion must be at most 0.9")
        return self


def parse_params(scene: str, params: dict[str, str]) -> RgbdParams:
    """String parameters to :class:`RgbdParams`; errors name the parameter (``RgbdError``)."""
    try:
        return RgbdParams(**params)
    except ValidationError as exc:
        problems = validation_problems(exc, params)
        valid = ", ".join(f"{k}={f.default}" for k, f in RgbdParams.model_fields.items())
        raise RgbdError(
            f"rgbd:{scene}: {'; '.join(problems)} (valid parameters with defaults: {valid})"
        ) from None


@dataclass(frozen=True)
class Models:
    """Everything a sequence is rendered with, derived from the parameters."""

    camera: Camera
    sensor: DepthSensorModel
    detector: DetectorModel
    classifier: ClassifierModel
    odometry: OdometryModel


def models_for(scene: Scene, p: RgbdParams) -> Models:
    camera = Camera.create(p.width, p.height, p.hfov)
    sensor = DepthSensorModel(scale=p.depth_noise)
    detector = DetectorModel(
        min_area=p.min_area,
        min_visible=p.min_visible,
        p_detect=p.p_detect,
        max_range=p.max_range,
        fp_rate=p.fp_rate,
    )
    C = confusion_matrix(
        scene.class_names, scene.similar_pairs, p.confusion, p.background_confusion
    )
    odometry = OdometryModel(
        method=p.odometry, depth_min=sensor.min_depth, depth_max=sensor.max_depth
    )
    return Models(camera, sensor, detector, ClassifierModel(C), odometry)


def scene_for(name: str, p: RgbdParams) -> Scene:
    """The scene ``name`` laid out with the seed's jitter."""
    layout = np.random.default_rng(np.random.SeedSequence([p.seed, 0]))
    return build_scene(name, layout)


def ground_truth_poses(scene: Scene, p: RgbdParams) -> tuple[np.ndarray, int]:
    """``T_world_body`` (F, 4, 4) of the route and the frames of one lap."""
    xyt, lap = drive_route(scene.route, p.frames, p.rate, p.speed, math.radians(p.turn_rate))
    return np.stack([T_planar(x, y, t) for x, y, t in xyt]), lap


@dataclass
class RgbdLog:
    """A rendered sequence: the packed ``log`` plus ``odom_ok`` (F,) bool (False: fallback
    step; frame 0 True), ``odom_correspondences`` (F,), ``det_pixels`` (M,), ``det_visible``
    (M,), ``det_truncated`` (M,), ``lap_frames`` and ``timing`` (seconds per stage, frames
    rendered)."""

    log: SimLog
    odom_ok: np.ndarray
    odom_correspondences: np.ndarray
    det_pixels: np.ndarray
    det_visible: np.ndarray
    det_truncated: np.ndarray
    lap_frames: int
    timing: dict[str, float] = field(default_factory=dict)

    def prefix(self, frames: int) -> RgbdLog:
        """The first ``frames`` frames (identical to rendering only those)."""
        g = self.log
        m = int(g.det_offsets[frames])
        log = SimLog(
            stamps=g.stamps[:frames],
            T_world_body=g.T_world_body[:frames],
            odom_T=g.odom_T[:frames],
            odom_cov=g.odom_cov[:frames],
            det_offsets=g.det_offsets[: frames + 1],
            det_position=g.det_position[:m],
            det_covariance=g.det_covariance[:m],
            det_probs=g.det_probs[:m],
            det_score=g.det_score[:m],
            det_gt=g.det_gt[:m],
            det_true_class=g.det_true_class[:m],
            det_pred_class=g.det_pred_class[:m],
        )
        return RgbdLog(
            log,
            self.odom_ok[:frames],
            self.odom_correspondences[:frames],
            self.det_pixels[:m],
            self.det_visible[:m],
            self.det_truncated[:m],
            self.lap_frames,
            dict(self.timing),
        )


def render_sequence(scene: Scene, p: RgbdParams) -> RgbdLog:
    """Render ``p.frames`` frames of ``scene`` (module docstring); logs progress at INFO.

    Frame 0's odometry is the ground-truth initial pose with covariance
    ``INITIAL_POSE_SIGMA^2 I`` (DESIGN.md §6: frame 0's delta is the initial pose in the world);
    frame ``k``'s is the RGB-D odometry from frame ``k - 1`` in the body frame (DESIGN.md §1).
    """
    models = models_for(scene, p)
    T_wb, lap = ground_truth_poses(scene, p)
    cam = models.camera
    t0 = time.perf_counter()
    renderer = Renderer(scene, cam)
    detector = ObjectDetector(
        scene,
        cam,
        models.detector,
        models.classifier,
        np.random.default_rng(np.random.SeedSequence([p.seed, 1])),
    )
    odometry = RgbdOdometry(cam, models.odometry)
    timing = {
        "setup": time.perf_counter() - t0,
        "raycast": 0.0,
        "sensor": 0.0,
        "detect": 0.0,
        "odometry": 0.0,
    }
    F = p.frames
    odom_T = np.zeros((F, 4, 4))
    odom_cov = np.zeros((F, 6, 6))
    odom_ok = np.ones(F, dtype=bool)
    odom_corr = np.zeros(F, dtype=np.int64)
    per_frame: list[FrameDetections] = []
    start = time.perf_counter()
    cpu_start = time.process_time()
    for k in range(F):
        rng = np.random.default_rng(np.random.SeedSequence([p.seed, 2, k]))
        T_wc = T_wb[k] @ cam.T_body_cam
        a = time.perf_counter()
        frame = renderer.render(T_wc)
        b = time.perf_counter()
        depth, rgb = models.sensor.measure(frame, rng)
        c = time.perf_counter()
        per_frame.append(detector.detect(frame, depth, T_wc, rng))
        d = time.perf_counter()
        step = odometry.step(depth, rgb)
        e = time.perf_counter()
        timing["raycast"] += b - a
        timing["sensor"] += c - b
        timing["detect"] += d - c
        timing["odometry"] += e - d
        if step is None:
            odom_T[k] = T_wb[0]
            odom_cov[k] = INITIAL_POSE_SIGMA**2 * np.eye(6)
        else:
            odom_T[k], odom_cov[k] = step.T_prev_curr, step.covariance
            odom_ok[k], odom_corr[k] = step.ok, step.correspondences
        if (k + 1) % 100 == 0:
            el = time.perf_counter() - start
            _log.info(
                "rgbd:%s: rendered %d/%d frames (%.1f frames/s)", scene.name, k + 1, F, (k + 1) / el
            )
    timing["frames"] = float(F)
    timing["total"] = time.perf_counter() - start
    timing["cpu"] = time.process_time() - cpu_start
    timing["frames_per_second"] = F / max(timing["total"], 1e-9)
    timing["frames_per_cpu_second"] = F / max(timing["cpu"], 1e-9)
    offsets = np.zeros(F + 1, dtype=np.int64)
    np.cumsum([fd.count for fd in per_frame], out=offsets[1:])
    K = len(scene.class_names)

    def cat(name: str, shape: tuple[int, ...], dtype: Any = float) -> np.ndarray:
        parts = [getattr(fd, name) for fd in per_frame]
        return np.concatenate(parts).astype(dtype) if parts else np.zeros((0, *shape), dtype)

    log = SimLog(
        stamps=np.arange(F) / p.rate,
        T_world_body=T_wb,
        odom_T=odom_T,
        odom_cov=odom_cov,
        det_offsets=offsets,
        det_position=cat("position", (3,)).reshape(-1, 3),
        det_covariance=cat("covariance", (3, 3)).reshape(-1, 3, 3),
        det_probs=cat("probs", (K,)).reshape(-1, K),
        det_score=cat("score", ()),
        det_gt=cat("gt", (), np.int64),
        det_true_class=cat("true_class", (), np.int64),
        det_pred_class=cat("pred_class", (), np.int64),
    )
    return RgbdLog(
        log,
        odom_ok,
        odom_corr,
        cat("pixels", (), np.int64),
        cat("visible", ()),
        cat("truncated", (), bool),
        lap,
        timing,
    )


# ------------------------------------------------------------------------------ cache

_LOG_FIELDS = (
    "stamps",
    "T_world_body",
    "odom_T",
    "odom_cov",
    "det_offsets",
    "det_position",
    "det_covariance",
    "det_probs",
    "det_score",
    "det_gt",
    "det_true_class",
    "det_pred_class",
)


def cache_key(scene: str, p: RgbdParams) -> str:
    """The cache key: render version, scene and every parameter but ``frames`` (JSON)."""
    params = p.model_dump(exclude={"frames"})
    return json.dumps({"version": RENDER_VERSION, "scene": scene, "params": params}, sort_keys=True)


def cache_path(scene: str, p: RgbdParams) -> Path:
    digest = hashlib.sha256(cache_key(scene, p).encode()).hexdigest()[:16]
    return cache_dir() / "rgbd" / f"{scene}-{digest}.npz"


def _load(path: Path, key: str, frames: int) -> RgbdLog | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key or int(z["frames"]) < frames:
                return None
            log = SimLog(**{f: z[f] for f in _LOG_FIELDS})
            full = RgbdLog(
                log,
                z["odom_ok"],
                z["odom_correspondences"],
                z["det_pixels"],
                z["det_visible"],
                z["det_truncated"],
                int(z["lap_frames"]),
                json.loads(str(z["timing"])),
            )
    except (OSError, KeyError, ValueError, TypeError):
        return None
    return full.prefix(frames)


def _save(path: Path, key: str, seq: RgbdLog) -> str | None:
    """Write the cache atomically; the reason it failed, or ``None``."""
    arrays: dict[str, Any] = {f: getattr(seq.log, f) for f in _LOG_FIELDS}
    arrays.update(
        key=np.array(key),
        frames=np.array(seq.log.num_frames),
        odom_ok=seq.odom_ok,
        odom_correspondences=seq.odom_correspondences,
        det_pixels=seq.det_pixels,
        det_visible=seq.det_visible,
        det_truncated=seq.det_truncated,
        lap_frames=np.array(seq.lap_frames),
        timing=np.array(json.dumps(seq.timing)),
    )
    return save_npz_atomic(path, arrays, compressed=True)


def load_or_render(
    name: str, scene: Scene, p: RgbdParams, use_cache: bool = True
) -> tuple[RgbdLog, str, Path]:
    """The sequence from the cache when a long enough one with the same key exists, else
    rendered (and cached). Returns it, its source (``"cache"``, ``"rendered"`` or
    ``"rendered (not cached: <reason>)"``) and the cache path."""
    path = cache_path(name, p)
    key = cache_key(name, p)
    if use_cache:
        hit = _load(path, key, p.frames)
        if hit is not None:
            return hit, "cache", path
    seq = render_sequence(scene, p)
    problem = _save(path, key, seq) if use_cache else "disabled"
    source = "rendered" if problem is None else f"rendered (not cached: {problem})"
    return seq, source, path


# ------------------------------------------------------------------------------ statistics


def _log_se3(T: np.ndarray) -> np.ndarray:
    import gtsam

    return np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(T)))


def dead_reckoning(log: SimLog) -> np.ndarray:
    """``T_world_body`` (F, 4, 4) composed from the odometry alone (frame 0: its delta)."""
    out = np.empty_like(log.odom_T)
    out[0] = log.odom_T[0]
    for k in range(1, log.num_frames):
        out[k] = out[k - 1] @ log.odom_T[k]
    return out


def odometry_stats(seq: RgbdLog) -> dict[str, Any]:
    """Drift of the dead-reckoned odometry against ground truth and its consistency:
    ``odometry_final_error_m``, ``odometry_path_length_m``, ``odometry_drift_percent`` (final
    translation error over path length), ``odometry_ate_m`` (RMSE, no alignment),
    ``odometry_final_yaw_error_deg``, ``odometry_nees_mean`` (mean over the accepted steps of
    ``xi^T Q^-1 xi`` with ``xi = Log(T_meas^-1 T_true)``; 6 when consistent),
    ``odometry_failures``."""
    g = seq.log
    gt = g.T_world_body
    dr = dead_reckoning(g)
    err = np.linalg.norm(dr[:, :3, 3] - gt[:, :3, 3], axis=1)
    path = float(np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))
    dR = dr[-1, :3, :3].T @ gt[-1, :3, :3]
    yaw = math.degrees(math.atan2(dR[1, 0], dR[0, 0]))
    nees = []
    for k in range(1, g.num_frames):
        if not seq.odom_ok[k]:
            continue
        T_true = T_inv(gt[k - 1]) @ gt[k]
        xi = _log_se3(T_inv(g.odom_T[k]) @ T_true)
        nees.append(float(xi @ np.linalg.solve(g.odom_cov[k], xi)))
    return {
        "odometry_final_error_m": float(err[-1]),
        "odometry_path_length_m": path,
        "odometry_drift_percent": 100.0 * float(err[-1]) / path if path > 0 else None,
        "odometry_ate_m": float(np.sqrt(np.mean(err**2))),
        "odometry_final_yaw_error_deg": yaw,
        "odometry_nees_mean": float(np.mean(nees)) if nees else None,
        "odometry_failures": int(np.sum(~seq.odom_ok)),
    }


def detection_stats(seq: RgbdLog, scene: Scene) -> dict[str, Any]:
    """Counts and consistency of the detections: ``detections``, ``false_positives``,
    ``detection_error_median_m`` (distance of a true detection to its object's centre),
    ``detection_nees_mean`` (``e^T R^-1 e``; 3 when consistent), ``mean_detections_per_frame``,
    per object ``object_detections`` (id -> count)."""
    g = seq.log
    real = g.det_gt >= 0
    frame = g.det_frame
    centres = scene.landmark_positions
    err, nees = [], []
    for i in np.flatnonzero(real):
        T_bw = T_inv(g.T_world_body[frame[i]])
        c_body = T_bw[:3, :3] @ centres[g.det_gt[i]] + T_bw[:3, 3]
        e = g.det_position[i] - c_body
        err.append(float(np.linalg.norm(e)))
        nees.append(float(e @ np.linalg.solve(g.det_covariance[i], e)))
    ids, counts = np.unique(g.det_gt[real], return_counts=True)
    return {
        "detections": int(g.num_detections),
        "false_positives": int(np.sum(~real)),
        "mean_detections_per_frame": g.num_detections / max(g.num_frames, 1),
        "detection_error_median_m": float(np.median(err)) if err else None,
        "detection_nees_mean": float(np.mean(nees)) if nees else None,
        "object_detections": {int(i): int(c) for i, c in zip(ids, counts, strict=True)},
    }
