"""The JSON messages and metadata record of a scenario file (DESIGN.md §6), shared with the
run-log writer."""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from bpda_slam.core.types import Detection, Frame, GroundTruthLandmark, SensorModel

from .format import FORMAT_VERSION
from .numeric import _quat_from_T


def _dumps(msg: dict[str, Any]) -> bytes:
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def scenario_metadata(
    class_names: Sequence[str],
    *,
    sensor: SensorModel | None = None,
    description: str | None = None,
) -> dict[str, str]:
    """The ``bpda.scenario`` metadata record (string values; ``classes`` and ``sensor`` are
    JSON text), DESIGN.md §6."""
    meta = {"format_version": FORMAT_VERSION, "classes": json.dumps(list(class_names))}
    if description:
        meta["description"] = description
    if sensor is not None:
        meta["sensor"] = json.dumps(
            {
                "max_range": float(sensor.max_range),
                "horizontal_fov_deg": float(sensor.horizontal_fov_deg),
                "vertical_fov_deg": float(sensor.vertical_fov_deg),
            }
        )
    return meta


def odometry_message(frame: Frame) -> dict[str, Any]:
    """The ``bpda.Odometry`` message of a frame (DESIGN.md §6); covariance row-major."""
    T = frame.odometry.T_prev_curr
    return {
        "frame": int(frame.index),
        "stamp": float(frame.stamp),
        "delta": {"translation": T[:3, 3].tolist(), "rotation": _quat_from_T(T)},
        "covariance": frame.odometry.covariance.reshape(-1).tolist(),
    }


def _detection_json(d: Detection) -> dict[str, Any]:
    out: dict[str, Any] = {
        "position": d.position.tolist(),
        "covariance": d.covariance.reshape(-1).tolist(),
        "class_probs": np.asarray(d.class_probs, dtype=float).tolist(),
    }
    if d.score is not None:
        out["score"] = float(d.score)
    if d.has_gt:
        out["gt_landmark"] = None if d.gt_landmark is None else int(d.gt_landmark)
    return out


def detections_message(frame: Frame) -> dict[str, Any]:
    """The ``bpda.Detections`` message of a frame (DESIGN.md §6). ``gt_landmark`` is written
    only for detections that have ground truth (``null`` for a false positive)."""
    return {
        "frame": int(frame.index),
        "stamp": float(frame.stamp),
        "detections": [_detection_json(d) for d in frame.detections],
    }


def pose_message(frame: int, stamp: float, T_world_body: np.ndarray) -> dict[str, Any]:
    """A ``bpda.Pose`` message: ``T_world_body`` as translation and ``[qx, qy, qz, qw]``."""
    T = np.asarray(T_world_body, dtype=float)
    return {
        "frame": int(frame),
        "stamp": float(stamp),
        "translation": T[:3, 3].tolist(),
        "rotation": _quat_from_T(T),
    }


def landmarks_message(
    landmarks: Iterable[GroundTruthLandmark], class_names: Sequence[str]
) -> dict[str, Any]:
    """The ``bpda.Landmarks`` message; each landmark's class is written as its *name*."""
    return {
        "landmarks": [
            {
                "id": int(lm.id),
                "position": np.asarray(lm.position, dtype=float).tolist(),
                "class": class_names[lm.class_index],
            }
            for lm in landmarks
        ]
    }
