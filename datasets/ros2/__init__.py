"""ROS 2 bags as data sets, without a ROS installation (DESIGN.md §1, §6; ``docs/ros2.md``).

A bag is either one ``.mcap`` file or a rosbag2 directory (``metadata.yaml`` plus the ``.mcap``
storage files it lists, read in that order). Messages are CDR-encoded ROS 2 messages; they are
decoded with ``mcap-ros2-support``'s :class:`mcap_ros2.decoder.DecoderFactory` from the message
definitions the bag stores in its schemas (rosbag2 and ``rosbags`` both store them), so no ROS
package has to be installed.

Two topics make a data set:

- odometry, ``nav_msgs/msg/Odometry``: the absolute pose ``pose.pose`` of the body frame
  (``child_frame_id``) in the odometry frame (``header.frame_id``, the data set's world) with its
  6x6 covariance;
- detections, ``vision_msgs/msg/Detection3DArray`` (vision_msgs 4.x): each ``Detection3D`` has
  ``results[]`` (``hypothesis.class_id``, ``hypothesis.score``, ``pose`` with covariance), a
  ``bbox`` whose ``center.position`` is the object's position, and an ``id`` string.

**Frames.** One frame per detections message, in stamp order. Its pose is the odometry pose at
the message's stamp: the two odometry messages around it are interpolated (translation linearly,
rotation along the geodesic, the ROS-form covariance linearly) when the nearer of them is within
``sync_tolerance``; before the first or after the last odometry message the end pose is used
(never extrapolated). A detections message whose nearest odometry message is farther away than
``sync_tolerance`` is skipped and counted. Frame 0's odometry delta is the first frame's absolute
pose, later deltas are ``T_prev_curr = T_prev^-1 T_curr`` (DESIGN.md §6).

**Odometry covariance.** ROS gives a 6x6 row-major covariance of the *absolute* pose in the
order (x, y, z, rotX, rotY, rotZ), as a perturbation along the axes of the parent frame
(``header.frame_id``; translation added there, rotation about its fixed axes). It is converted to
GTSAM's tangent order (rx, ry, rz, tx, ty, tz) and GTSAM's body-frame (right) perturbation
``T Exp(xi)`` by permuting the blocks and rotating both with ``R_world_body^T``
(:func:`ros_pose_covariance_to_tangent`). The relative covariance follows from first-order
propagation of composition, ``Sigma_k = Ad(Delta^-1) Sigma_{k-1} Ad(Delta^-1)^T + Q_k``:

    Q_k = Sigma_k - Ad(Delta_k^-1) Sigma_{k-1} Ad(Delta_k^-1)^T

used when it is symmetric positive definite with every eigenvalue above
``max(1e-12, 1e-10 * max|Sigma_k|)`` (dead-reckoning odometry whose covariance grows with its own
noise: wheel odometry, simulators, open-loop visual odometry). Otherwise, or always with
``odom_covariance=OdometryCovariance.MODEL`` (filtered or fused odometry, constant or zero
covariances), the step gets :class:`OdometryNoise`'s covariance, proportional to the motion with
floors. Frame 0's covariance (the estimator puts its own prior on the first pose) is the
converted absolute covariance when it is positive definite, else the model's floor.

**Detections.** The class probability vector is over ``classes`` (in the given order; when not
given, every class id seen on the detections topic, integers numerically first, then the rest in
lexical order). Hypotheses of class ids not in ``classes`` are dropped; a detection left with no
known hypothesis is skipped with reason ``"unknown class"``. The rest becomes a distribution:
the mass the detector left unassigned, ``1 - sum(all scores)`` when positive, is spread
uniformly over the classes the detection does not list, then the vector is normalised to sum 1
(which also removes the mass of the dropped unknown classes: the vector is conditioned on the
object being one of ``classes``). Repeated class ids add up. The position is
``bbox.center.position``; the covariance is the top-left 3x3 of ``results[0].pose.covariance``
when it is not all zeros and is positive definite, else ``default_covariance`` (m², isotropic, or
a 3x3 matrix). ``Detection.score`` is the largest score of a known class.

**Frames of reference.** A detection is in its own ``header.frame_id`` (the array's when empty;
the body frame when both are empty, counted). A frame other than the odometry child frame needs
the transform into it: ``static_transform`` (one 4x4 ``T_body_sensor`` for every other frame, or
a mapping ``frame_id -> T_body_sensor``), else the bag's ``/tf_static`` (``tf2_msgs/msg/TFMessage``,
chains of transforms are composed) when ``use_tf_static``; positions and covariances are then
transformed. Without either the reader stops with a :class:`Ros2BagError` naming both frames.

**Bad input.** Every fatal problem is a :class:`Ros2BagError` naming the file, the topic, the
message (its index on the topic in file order and its stamp) and the field. A malformed single
detection (NaN position, NaN or negative score, no hypotheses) is skipped and counted like an
unknown-class one (``strict=True`` makes it fatal). A file cut short or damaged is read up to
the damage, including the complete messages of a cut chunk: ``extra["truncated"]`` says where it
stopped and a :class:`Ros2BagTruncatedWarning` is issued. Unsorted stamps are sorted (the counts
are in ``extra``).

The modules, one concern each: :mod:`.common` (message types, tolerances, the error, options),
:mod:`.covariance` (ROS <-> GTSAM covariances), :mod:`.storage` (storage files and their
records), :mod:`.scan` (one pass: topics and raw messages), :mod:`.decode` (one topic's
messages), :mod:`.odometry`, :mod:`.tf` (static transforms), :mod:`.detections` and
:mod:`.reader` (:func:`read_ros2_bag`); :mod:`.write` writes a data set as a bag this reader
reads back. ``_adjoint``, ``_usable`` and ``_class_probs`` are re-exported outside ``__all__``
for the tests, as are the tolerances.
"""

from .common import (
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
)
from .common import DIFFERENCE_RTOL as DIFFERENCE_RTOL
from .common import MIN_VARIANCE as MIN_VARIANCE
from .common import PROB_TOLERANCE as PROB_TOLERANCE
from .common import QUATERNION_NORM_TOLERANCE as QUATERNION_NORM_TOLERANCE
from .covariance import _adjoint as _adjoint
from .covariance import ros_pose_covariance_to_tangent, tangent_to_ros_pose_covariance
from .detections import _class_probs as _class_probs
from .odometry import _usable as _usable
from .reader import read_ros2_bag
from .scan import list_topics
from .storage import is_ros2_bag, storage_files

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
