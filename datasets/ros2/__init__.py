"""ROS 2 bags as data sets, without a ROS installation (DESIGN.md §1, §6; ``docs/ros2.md``).
The names are re-exported here so ``bpda_slam.datasets.ros2`` is the one import."""

from .reader import (
    DETECTIONS_TYPE,
    ODOMETRY_TYPE,
    TF_STATIC_TOPIC,
    TF_TYPE,
    OdometryCovariance,
    OdometryNoise,
    Ros2BagError,
    Ros2BagTruncatedWarning,
    StampSource,
    TopicInfo,
    is_ros2_bag,
    list_topics,
    read_ros2_bag,
    ros_pose_covariance_to_tangent,
    storage_files,
    tangent_to_ros_pose_covariance,
)
from .reader import DIFFERENCE_RTOL as DIFFERENCE_RTOL
from .reader import MIN_VARIANCE as MIN_VARIANCE
from .reader import PROB_TOLERANCE as PROB_TOLERANCE
from .reader import QUATERNION_NORM_TOLERANCE as QUATERNION_NORM_TOLERANCE
from .reader import _adjoint as _adjoint
from .reader import _class_probs as _class_probs
from .reader import _usable as _usable

__all__ = [
    "DETECTIONS_TYPE",
    "ODOMETRY_TYPE",
    "TF_STATIC_TOPIC",
    "TF_TYPE",
    "OdometryCovariance",
    "OdometryNoise",
    "Ros2BagError",
    "Ros2BagTruncatedWarning",
    "StampSource",
    "TopicInfo",
    "is_ros2_bag",
    "list_topics",
    "read_ros2_bag",
    "ros_pose_covariance_to_tangent",
    "storage_files",
    "tangent_to_ros_pose_covariance",
]
