"""The odometry steps of ``victoria-park``: the file's, or corrected and given the noise model
that :func:`~bpda_slam.core.odometry_calibration.calibrate_odometry` finds from the detections'
short-horizon re-observations (no landmark ids)."""

from __future__ import annotations

from typing import Any

import numpy as np

from bpda_slam.core.odometry_calibration import (
    CalibrationError,
    OdometryModel,
    calibrate_odometry,
)

from .errors import VictoriaParkError
from .parse import VictoriaParkLog

_CALIBRATIONS: dict[tuple[str, int, int], OdometryModel] = {}


def odometry_model(log: VictoriaParkLog) -> OdometryModel:
    """The self-calibrated odometry model of ``log`` (:func:`calibrate_odometry`: detections
    and odometry only, no landmark ids), computed once per process and file (it fits every
    re-observation of the run, so it is kept rather than repeated)."""
    st = log.path.stat()
    key = (str(log.path), int(st.st_size), int(st.st_mtime_ns))
    model = _CALIBRATIONS.get(key)
    if model is None:
        try:
            model = calibrate_odometry(log.odometry, log.obs_frame, log.obs_xy, log.obs_cov)
        except CalibrationError as exc:
            raise VictoriaParkError(
                f"{log.path}: odometry=calibrated: {exc} (use odometry=file)"
            ) from exc
        _CALIBRATIONS[key] = model
    return model


def odometry_steps(
    log: VictoriaParkLog, p: dict[str, Any]
) -> tuple[np.ndarray, np.ndarray, dict[str, Any] | None]:
    """The odometry steps (N-1, 3), their (x, y, theta) covariances (N-1, 3, 3) and, for
    ``odometry=calibrated``, a summary of the calibration (``extra["odometry_calibration"]``).

    ``file``: the file's steps and covariance. ``calibrated``: the steps corrected for the
    systematic errors :func:`odometry_model` finds, with its noise model times
    ``odometry_scale``. ``auto`` takes ``1 / detection_scale``: the calibration measures the
    odometry noise *and* how much smaller the detections' noise is than the file's ``0.4 I``
    between nearby frames; the data set keeps the file's detection covariance (it has to cover
    the error of a tree's centre between viewpoints far apart, which short-horizon pairs do not
    show), so the odometry's covariance is put in the same units: the ratio of the two is the
    one the data measured. ``relative_pose_scale`` in the summary is the factor that turns the
    given covariance back into metres and radians (for ``frontend.relative_pose_scale``).
    """
    if p["odometry"] == "file":
        return np.asarray(log.odometry), np.asarray(log.odometry_cov), None
    model = odometry_model(log)
    scale = p["odometry_scale"]
    scale = 1.0 / model.noise.detection_scale if scale == "auto" else float(scale)
    summary: dict[str, Any] = {
        **model.as_dict(),
        "odometry_scale": scale,
        "relative_pose_scale": 1.0 / scale,
    }
    return model.corrected(log.odometry), scale * model.step_covariances(log.odometry), summary
