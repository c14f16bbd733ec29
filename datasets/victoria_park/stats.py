"""Facts about the data and its reference association (``InMemoryDataset.extra``), and the
sensor model the detections imply."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bpda_slam.core.types import SensorModel

from .cache import References
from .parse import VictoriaParkLog
from .reference import observations_world

OUTLIER_DISTANCE = 3.0
"""m: an observation farther than this from its tree in a reference solution counts as an
outlier of the reference association (``*_outlier_fraction`` in ``InMemoryDataset.extra``)."""


def observation_stats(log: VictoriaParkLog, refs: References) -> dict[str, Any]:
    """Facts about the data and its reference association (reported in ``extra``)."""
    ids, counts = np.unique(log.obs_landmark, return_counts=True)
    ranges = np.linalg.norm(log.obs_xy, axis=1)
    out: dict[str, Any] = {
        "poses": log.num_poses,
        "observations": int(log.obs_frame.shape[0]),
        "landmarks": int(ids.shape[0]),
        "landmarks_observed_3_plus": int(np.sum(counts >= 3)),
        "max_observed_range": float(ranges.max()) if ranges.size else 0.0,
        "max_observed_bearing_deg": float(
            np.degrees(np.abs(np.arctan2(log.obs_xy[:, 1], log.obs_xy[:, 0]))).max()
        )
        if ranges.size
        else 0.0,
    }
    for name, ref in (("gaussian", refs.gaussian), ("robust", refs.robust)):
        dist = np.linalg.norm(
            observations_world(log, ref.poses) - ref.landmark_of(log.obs_landmark), axis=1
        )
        out[f"{name}_outlier_fraction"] = float(np.mean(dist > OUTLIER_DISTANCE))
        out[f"{name}_median_residual_m"] = float(np.median(dist))
    d = refs.gaussian.poses[:, :2] - refs.robust.poses[:, :2]
    out["gaussian_vs_robust_rmse_m"] = float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    return out


def observed_sensor(log: VictoriaParkLog) -> SensorModel | None:
    """The smallest sensor containing every detection: range rounded up to the metre, a
    symmetric horizontal field of view rounded up to 10 degrees (``None`` without detections)."""
    if log.obs_xy.shape[0] == 0:
        return None
    rng = float(np.linalg.norm(log.obs_xy, axis=1).max())
    half = float(np.degrees(np.abs(np.arctan2(log.obs_xy[:, 1], log.obs_xy[:, 0]))).max())
    fov = min(360.0, 10.0 * math.ceil(2.0 * half / 10.0))
    return SensorModel(max_range=float(math.ceil(rng)), horizontal_fov_deg=fov)
