"""``victoria-park`` as a data set of the registry: its parameters, the frames built from the
parsed file, its reference and its calibrated odometry, and the settings it states."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from bpda_slam.core.geometry import T_planar
from bpda_slam.core.types import Detection, Frame, GroundTruthLandmark, Odometry
from bpda_slam.datasets.base import DatasetInfo, InMemoryDataset
from bpda_slam.datasets.loading import (
    LazyFrames,
    choice,
    gtsam_data_file,
    non_negative_int,
    parse_once,
    parse_params,
    spec_name,
)

from .cache import References, references
from .errors import VictoriaParkError
from .odometry import odometry_steps
from .parse import VictoriaParkLog, parse_victoria_park
from .reference import Reference
from .stats import observation_stats, observed_sensor

NAME = "victoria-park"
DATA_FILE = "victoria_park.txt"
CLASS_NAMES = ("tree",)

Z_VARIANCE = 1e-4
"""m², the variance given to a tree detection's z (the file is planar; 1 cm standard deviation)."""
OUT_OF_PLANE_VARIANCE = 1e-8
"""rad² on rx, ry and m² on tz of every odometry step (the motion is planar)."""
INITIAL_VARIANCE = 1e-10
"""Per-axis variance of frame 0's delta (the identity: the first pose is the world origin)."""


def odometry_covariance_6x6(C: np.ndarray) -> np.ndarray:
    """Map a planar (x, y, theta) covariance (3, 3) to GTSAM's Pose3 tangent order
    (rx, ry, rz, tx, ty, tz) with :data:`OUT_OF_PLANE_VARIANCE` on rx, ry, tz."""
    Q = np.diag([OUT_OF_PLANE_VARIANCE] * 6)
    idx = [3, 4, 2]  # x -> tx, y -> ty, theta -> rz
    Q[np.ix_(idx, idx)] = C
    return Q


def detection_covariance_3x3(C: np.ndarray) -> np.ndarray:
    """The 2x2 (x, y) covariance with :data:`Z_VARIANCE` on z."""
    R = np.zeros((3, 3))
    R[:2, :2] = C
    R[2, 2] = Z_VARIANCE
    return R


def positive_float_or_auto(text: str) -> float | str:
    """Parse ``auto`` or a finite number > 0."""
    if text == "auto":
        return text
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise ValueError("must be 'auto' or a positive number")
    return value


_PARAMS: dict[str, tuple[Callable[[str], Any], Any, str]] = {
    "frames": (non_negative_int, 0, "number of frames to keep from the start; 0 keeps all"),
    "reference": (choice("gaussian", "robust"), "gaussian", "the batch solution used as reference"),
    "sensor": (choice("observed", "none"), "observed", "sensor model from the data, or none"),
    "odometry": (
        choice("calibrated", "file"),
        "calibrated",
        "odometry steps and covariance self-calibrated from the detections, or the file's",
    ),
    "odometry_scale": (
        positive_float_or_auto,
        "auto",
        "factor on the calibrated odometry covariance; auto = 1 / the calibrated detection "
        "scale (the noise in the units of the file's detection covariance)",
    ),
}


def open_victoria_park(name: str, params: dict[str, str]) -> InMemoryDataset:
    """The registry's opener for ``victoria-park`` (``name`` must be empty: the family has one
    data set). Parameters in the module docstring."""
    if name:
        raise VictoriaParkError(f"unknown data set '{NAME}:{name}' (use '{NAME}')")
    p = parse_params(NAME, params, _PARAMS, VictoriaParkError)
    path = gtsam_data_file(DATA_FILE, VictoriaParkError)
    log = parse_once([path], lambda: parse_victoria_park(path))
    refs = references(log)
    ref = refs.robust if p["reference"] == "robust" else refs.gaussian
    n = log.num_poses if p["frames"] == 0 else p["frames"]
    if n > log.num_poses:
        raise VictoriaParkError(
            f"{NAME}: invalid value {n} for 'frames': the data set has {log.num_poses} frames"
        )
    return build_dataset(log, ref, n, p, refs)


def build_dataset(
    log: VictoriaParkLog,
    ref: Reference,
    n: int,
    p: dict[str, Any],
    refs: References,
) -> InMemoryDataset:
    """The first ``n`` frames of ``log`` as an :class:`InMemoryDataset` with ``ref`` as
    reference; ground-truth landmarks are the reference trees observed in those frames."""
    order = np.argsort(log.obs_frame, kind="stable")
    starts = np.searchsorted(log.obs_frame[order], np.arange(n + 1))
    probs = np.ones(1)
    steps, steps_cov, calibration = odometry_steps(log, p)

    def build(k: int) -> Frame:
        if k == 0:
            odom = Odometry(np.eye(4), INITIAL_VARIANCE * np.eye(6))
        else:
            dx, dy, dth = steps[k - 1]
            odom = Odometry(T_planar(dx, dy, dth), odometry_covariance_6x6(steps_cov[k - 1]))
        dets = tuple(
            Detection(
                position=np.array([log.obs_xy[m, 0], log.obs_xy[m, 1], 0.0]),
                covariance=detection_covariance_3x3(log.obs_cov[m]),
                class_probs=probs,
                gt_landmark=int(log.obs_landmark[m]),
                has_gt=True,
            )
            for m in order[starts[k] : starts[k + 1]]
        )
        x, y, th = ref.poses[k]
        return Frame(
            index=k,
            stamp=float(k),
            odometry=odom,
            detections=dets,
            T_world_body_gt=T_planar(x, y, th),
        )

    seen = np.unique(log.obs_landmark[log.obs_frame < n])
    lm = ref.landmark_of(seen)
    gt = tuple(
        GroundTruthLandmark(id=int(j), position=np.array([q[0], q[1], 0.0]), class_index=0)
        for j, q in zip(seen, lm, strict=True)
    )
    stats = observation_stats(log, refs)
    defaults = {k: d for k, (_, d, _) in _PARAMS.items()}
    spec = spec_name(NAME, p, defaults)
    description = (
        f"Victoria Park trees (gtsam/Data/{DATA_FILE}): {n} of {log.num_poses} planar poses, "
        f"{int(np.sum(log.obs_frame < n))} tree detections of {len(gt)} trees; reference = "
        f"batch LM solution ({p['reference']}), not ground truth"
    )
    extra = {
        "source": str(log.path),
        "reference": p["reference"],
        "reference_source": refs.source,
        "reference_cache": str(refs.cache_path),
        "reference_iterations": ref.iterations,
        "pose_ids": log.pose_ids[:n].tolist(),
        "params": dict(p),
        **stats,
    }
    if calibration is not None:
        extra["odometry_calibration"] = calibration
    return InMemoryDataset(
        settings=data_settings(calibration),
        name=spec,
        class_names=CLASS_NAMES,
        frames=LazyFrames(n, build),
        sensor=observed_sensor(log) if p["sensor"] == "observed" else None,
        ground_truth_landmarks=gt,
        description=description,
        extra=extra,
    )


def data_settings(calibration: dict[str, Any] | None) -> dict[str, Any]:
    """The estimator settings this data set states about its data (``InMemoryDataset.settings``,
    applied below the user's configuration; docs/datasets.md, "Data set settings").

    With the calibrated odometry (``calibration`` is its summary): its covariance is the
    calibrated noise in the units of the file's detection covariance (``odometry_scale``), and
    ``relative_pose_scale`` turns it back into metres and radians, which is what the relative
    gate (``frontend.relative_pose_uncertainty``, DESIGN.md §2.1, docs/loop-closure.md) needs;
    with that factor the covariance is an honest, data-measured model of the odometry's
    uncertainty, so the gate applies. Those covariances are already the model calibrated from
    the detections' re-observations, so the estimator's own calibration (DESIGN.md §2.9) is
    off for them: it would fit the same evidence a second time. The file's odometry
    (``calibration`` is ``None``) is a placeholder far smaller than the odometry's actual error
    (docs/datasets.md): no setting (the gate would not be honest), and the estimator
    calibrates it.
    """
    if calibration is None:
        return {}
    return {
        "frontend.relative_pose_uncertainty": True,
        "frontend.relative_pose_scale": float(calibration["relative_pose_scale"]),
        "calibration.mode": "off",
    }


def list_victoria_park() -> list[DatasetInfo]:
    """The registry's lister: one entry, ``victoria-park``."""
    return [
        DatasetInfo(
            NAME,
            "real Victoria Park trees from the gtsam wheel: 6,969 planar poses, 3,640 tree "
            "detections of 151 trees; reference = batch LM solution (not ground truth)",
            True,
        )
    ]
