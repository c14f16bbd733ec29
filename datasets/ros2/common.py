"""ROS 2 bag reading: the message types, tolerances, the error and warning, and the
options and small records the other modules share."""

from __future__ import annotations

import enum
import os
from dataclasses import dataclass
from typing import Final

import numpy as np
from scipy.spatial.transform import Rotation

from ..status import TruncatedWarning

ODOMETRY_TYPE: Final = "nav_msgs/msg/Odometry"
DETECTIONS_TYPE: Final = "vision_msgs/msg/Detection3DArray"
TF_TYPE: Final = "tf2_msgs/msg/TFMessage"
TF_STATIC_TOPIC: Final = "/tf_static"

QUATERNION_NORM_TOLERANCE: Final = 1e-3
"""Quaternions must have norm 1 within this (as ``core.geometry.T_from_quat``)."""
PROB_TOLERANCE: Final = 1e-9
"""Scores summing to 1 within this are only normalised (no residual is spread)."""
MIN_VARIANCE: Final = 1e-12
"""A relative odometry covariance from the difference must have every eigenvalue above
``max(MIN_VARIANCE, DIFFERENCE_RTOL * max|Sigma_k|)``, far above the cancellation error."""
DIFFERENCE_RTOL: Final = 1e-10


class Ros2BagError(ValueError):
    """A ROS 2 bag cannot be read as a data set.

    The message names the file and, when they apply, the topic, the message (index on its topic
    in file order, and stamp) and the field:
    ``"<file>: topic /odom, message 12 (stamp 3.400000000 s), field pose.covariance: <what>"``.
    The same facts are attributes for programs.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        problem: str,
        *,
        topic: str | None = None,
        message: int | None = None,
        stamp_ns: int | None = None,
        field: str | None = None,
    ) -> None:
        self.path = str(path)
        self.problem = problem
        self.topic = topic
        self.message = message
        self.stamp_ns = stamp_ns
        self.field = field
        where = []
        if topic is not None:
            where.append(f"topic {topic}")
        if message is not None:
            stamp = "" if stamp_ns is None else f" (stamp {_fmt_stamp(stamp_ns)})"
            where.append(f"message {message}{stamp}")
        if field:
            where.append(f"field {field}")
        location = f"{self.path}: {', '.join(where)}" if where else self.path
        super().__init__(f"{location}: {problem}")


class Ros2BagTruncatedWarning(TruncatedWarning):
    """A bag ends early or is damaged; the frames before the damage were read."""


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: its name, message type (``pkg/msg/Type``) and message count."""

    name: str
    type: str
    count: int


class OdometryCovariance(enum.Enum):
    """Where a frame's relative odometry covariance comes from (package docstring)."""

    AUTO = "auto"  # difference of the absolute covariances when SPD, else the model
    MODEL = "model"  # always OdometryNoise


class StampSource(enum.Enum):
    """Which time stamps order and match the messages."""

    HEADER = "header"  # header.stamp (the log time when a stamp is zero, counted)
    LOG_TIME = "log_time"  # the time the recorder received the message


@dataclass(frozen=True)
class OdometryNoise:
    """Fallback covariance of one odometry step, proportional to its motion with floors.

    For a step of translation ``d`` (m) and rotation angle ``a`` (rad) the standard deviations
    are ``sigma_t = translation_floor + translation_per_m * d`` on each of tx, ty, tz and
    ``sigma_r = rotation_floor + rotation_per_rad * a`` on each of rx, ry, rz.
    """

    translation_per_m: float = 0.05
    rotation_per_rad: float = 0.05
    translation_floor: float = 0.005
    rotation_floor: float = 0.002

    def __post_init__(self) -> None:
        for name in ("translation_per_m", "rotation_per_rad"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"OdometryNoise.{name} must be >= 0")
        for name in ("translation_floor", "rotation_floor"):
            if not getattr(self, name) > 0:
                raise ValueError(f"OdometryNoise.{name} must be > 0")

    def covariance(self, T_prev_curr: np.ndarray) -> np.ndarray:
        """The 6x6 covariance (GTSAM tangent order) of the step ``T_prev_curr`` (4x4)."""
        d = float(np.linalg.norm(T_prev_curr[:3, 3]))
        a = float(np.linalg.norm(Rotation.from_matrix(T_prev_curr[:3, :3]).as_rotvec()))
        sigma_r = self.rotation_floor + self.rotation_per_rad * a
        sigma_t = self.translation_floor + self.translation_per_m * d
        return np.diag([sigma_r**2] * 3 + [sigma_t**2] * 3)


def _fmt_stamp(ns: int) -> str:
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d} s"
