"""Write a data set as a ROS 2 bag that :mod:`bpda_slam.datasets.ros2` reads back (DESIGN.md
§1, §6; docs/ros2.md).

The bag is one MCAP file with the ``ros2`` profile and CDR messages, written with
``mcap-ros2-support`` from the message definition texts below (as ``ros2 bag record`` stores
them), so no ROS installation is needed. It holds what a ROS 2 pipeline would have recorded:

- ``/odom`` (``nav_msgs/msg/Odometry``, ``odom`` -> ``base_link``): the absolute pose of every
  frame, the composition of the odometry deltas (frame 0's delta is the initial pose), with the
  absolute covariance propagated through composition,
  ``Sigma_k = Ad(Delta_k^-1) Sigma_{k-1} Ad(Delta_k^-1)^T + Q_k``, converted to the ROS
  convention (parent-frame axes, order x y z rotX rotY rotZ) by
  :func:`~.ros2.tangent_to_ros_pose_covariance`. The reader recovers ``Q_k`` as the difference
  (its ``OdometryCovariance.AUTO``), which it accepts only while every eigenvalue of ``Q_k``
  stays above its floor, a fraction of ``max|Sigma_k|``: :func:`odometry_recoverability`
  counts the steps where it does not (the reader then gives them its motion model).
- ``/detections`` (``vision_msgs/msg/Detection3DArray``, vision_msgs 4.x, in ``base_link``): per
  detection the position as ``bbox.center.position``, one hypothesis per class of non-zero
  probability (``class_id`` = class name, ``score`` = probability) with the 3x3 covariance in the
  top-left block of ``results[0].pose.covariance``, and the ground-truth landmark id as ``id``
  (``""`` for a false positive or when the data have no ground truth). ``Detection.score`` is not
  carried: the reader takes the largest class probability as the score.
- ``/ground_truth/pose`` (``geometry_msgs/msg/PoseStamped``, in ``odom``), when the frames have
  ground-truth poses. The reader ignores it; :func:`read_ground_truth_poses` reads it.
- a metadata record ``bpda.ros2_bag`` with the class names in order, whether ``Detection3D.id``
  is a ground-truth id, and the ground-truth landmarks as JSON (a bag has no message for them):
  :func:`bag_facts` reads it back so that a conversion from such a bag keeps them.

Every frame is stamped with its own ``stamp`` (header and log time), so detections and odometry
meet exactly and the reader makes one frame per frame written.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from bpda_slam.core.geometry import T_from_quat, quat_from_T
from bpda_slam.core.types import Dataset, Frame, GroundTruthLandmark

from .common import DETECTIONS_TYPE, ODOMETRY_TYPE
from .covariance import _adjoint, tangent_to_ros_pose_covariance
from .odometry import _usable

__all__ = [
    "BAG_METADATA",
    "BODY_FRAME",
    "DETECTIONS_TOPIC",
    "GT_POSE_TOPIC",
    "MESSAGE_DEFINITIONS",
    "ODOM_TOPIC",
    "POSE_STAMPED_TYPE",
    "WORLD_FRAME",
    "BagFacts",
    "Ros2WriteError",
    "absolute_odometry",
    "bag_facts",
    "odometry_recoverability",
    "read_ground_truth_poses",
    "write_ros2_bag",
]

ODOM_TOPIC: Final = "/odom"
DETECTIONS_TOPIC: Final = "/detections"
GT_POSE_TOPIC: Final = "/ground_truth/pose"
WORLD_FRAME: Final = "odom"
BODY_FRAME: Final = "base_link"
POSE_STAMPED_TYPE: Final = "geometry_msgs/msg/PoseStamped"
BAG_METADATA: Final = "bpda.ros2_bag"

_SEP: Final = "=" * 80 + "\n"


def _msgdef(top: str, deps: Sequence[tuple[str, str]]) -> str:
    """A ROS 2 message definition as rosbag2 stores it: the type's fields, then every nested
    type after a separator line and ``MSG: <type>``."""
    return top + "".join(f"{_SEP}MSG: {name}\n{text}" for name, text in deps)


_TIME = ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n")
_HEADER = ("std_msgs/Header", "builtin_interfaces/Time stamp\nstring frame_id\n")
_POINT = ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n")
_QUATERNION = ("geometry_msgs/Quaternion", "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n")
_VECTOR3 = ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n")
_POSE = (
    "geometry_msgs/Pose",
    "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
)
_POSE_COV = (
    "geometry_msgs/PoseWithCovariance",
    "geometry_msgs/Pose pose\nfloat64[36] covariance\n",
)
_TWIST = ("geometry_msgs/Twist", "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n")
_TWIST_COV = (
    "geometry_msgs/TwistWithCovariance",
    "geometry_msgs/Twist twist\nfloat64[36] covariance\n",
)
_HYPOTHESIS = ("vision_msgs/ObjectHypothesis", "string class_id\nfloat64 score\n")
_HYPOTHESIS_POSE = (
    "vision_msgs/ObjectHypothesisWithPose",
    "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
)
_BBOX = ("vision_msgs/BoundingBox3D", "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n")
_DETECTION = (
    "vision_msgs/Detection3D",
    "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
    "vision_msgs/BoundingBox3D bbox\nstring id\n",
)

MESSAGE_DEFINITIONS: Final[dict[str, str]] = {
    ODOMETRY_TYPE: _msgdef(
        "std_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
        [_HEADER, _TIME, _POSE_COV, _POSE, _POINT, _QUATERNION, _TWIST_COV, _TWIST, _VECTOR3],
    ),
    DETECTIONS_TYPE: _msgdef(
        "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n",
        [
            _HEADER,
            _TIME,
            _DETECTION,
            _HYPOTHESIS_POSE,
            _HYPOTHESIS,
            _POSE_COV,
            _POSE,
            _POINT,
            _QUATERNION,
            _BBOX,
            _VECTOR3,
        ],
    ),
    POSE_STAMPED_TYPE: _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
        [_HEADER, _TIME, _POSE, _POINT, _QUATERNION],
    ),
}
"""The definitions of the written types (vision_msgs 4.x for the detections), with their
nested types, in the text form rosbag2 stores as a schema."""


class Ros2WriteError(ValueError):
    """A data set cannot be written as a ROS 2 bag; the message names the file, frame and field."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        problem: str,
        *,
        frame: int | None = None,
        field: str | None = None,
    ) -> None:
        self.path = str(path)
        self.frame = frame
        self.field = field
        self.problem = problem
        where = [
            w
            for w in (
                None if frame is None else f"frame {frame}",
                None if field is None else f"field {field}",
            )
            if w
        ]
        super().__init__(f"{self.path}: {', '.join(where) + ': ' if where else ''}{problem}")


@dataclass(frozen=True)
class BagFacts:
    """What :func:`write_ros2_bag` records in the ``bpda.ros2_bag`` metadata record."""

    class_names: tuple[str, ...]
    id_is_ground_truth: bool
    ground_truth_landmarks: tuple[GroundTruthLandmark, ...] | None


# --------------------------------------------------------------------------------------------
# Odometry
# --------------------------------------------------------------------------------------------


def absolute_odometry(frames: Iterable[Frame]) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``(T_world_body, Sigma)`` per frame: the composed odometry and its tangent covariance
    propagated through composition (module docstring), frame 0's being its own."""
    T: np.ndarray | None = None
    S: np.ndarray | None = None
    for f in frames:
        D, Q = f.odometry.T_prev_curr, f.odometry.covariance
        if T is None or S is None:
            T, S = D.copy(), Q.copy()
        else:
            A = _adjoint(np.linalg.inv(D))
            T, S = T @ D, A @ S @ A.T + Q
            S = 0.5 * (S + S.T)
        yield T, S


def odometry_recoverability(frames: Iterable[Frame]) -> tuple[int, int]:
    """``(recoverable, steps)``: how many of the odometry steps after frame 0 the reader can
    recover from the written absolute covariances by their difference (the rest get its motion
    model). The same test as the reader's, on the same arithmetic."""
    ok = steps = 0
    prev: tuple[np.ndarray, np.ndarray] | None = None
    for T, S in absolute_odometry(frames):
        if prev is not None:
            steps += 1
            D = np.linalg.inv(prev[0]) @ T
            A = _adjoint(np.linalg.inv(D))
            Q = S - A @ prev[1] @ A.T
            Q = 0.5 * (Q + Q.T)
            ok += _usable(Q, max(1.0, float(np.abs(S).max())))
        prev = (T, S)
    return ok, steps


# --------------------------------------------------------------------------------------------
# Messages (dicts in the shape of the definitions above)
# --------------------------------------------------------------------------------------------


def _stamp(stamp_ns: int) -> dict[str, int]:
    return {"sec": stamp_ns // 10**9, "nanosec": stamp_ns % 10**9}


def _header(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": _stamp(stamp_ns), "frame_id": frame_id}


def _pose(T: np.ndarray) -> dict[str, Any]:
    q = quat_from_T(T)
    x, y, z = (float(v) for v in T[:3, 3])
    return {
        "position": {"x": x, "y": y, "z": z},
        "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
    }


def _point_pose(p: np.ndarray) -> dict[str, Any]:
    x, y, z = (float(v) for v in p)
    return {
        "position": {"x": x, "y": y, "z": z},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    }


def _odometry_msg(stamp_ns: int, T: np.ndarray, S: np.ndarray) -> dict[str, Any]:
    zero = {"x": 0.0, "y": 0.0, "z": 0.0}
    return {
        "header": _header(stamp_ns, WORLD_FRAME),
        "child_frame_id": BODY_FRAME,
        "pose": {
            "pose": _pose(T),
            "covariance": tangent_to_ros_pose_covariance(S, T[:3, :3]).tolist(),
        },
        "twist": {"twist": {"linear": zero, "angular": dict(zero)}, "covariance": [0.0] * 36},
    }


def _detections_msg(stamp_ns: int, frame: Frame, class_names: Sequence[str]) -> dict[str, Any]:
    items = []
    for d in frame.detections:
        cov = np.zeros((6, 6))
        cov[:3, :3] = d.covariance
        centre = _point_pose(d.position)
        results = []
        for j, k in enumerate(k for k, p in enumerate(d.class_probs) if p > 0):
            pose_cov = cov if j == 0 else np.zeros((6, 6))  # the reader reads results[0]'s
            results.append(
                {
                    "hypothesis": {"class_id": class_names[k], "score": float(d.class_probs[k])},
                    "pose": {"pose": centre, "covariance": pose_cov.reshape(36).tolist()},
                }
            )
        items.append(
            {
                "header": _header(stamp_ns, BODY_FRAME),
                "results": results,
                "bbox": {"center": centre, "size": {"x": 0.0, "y": 0.0, "z": 0.0}},
                "id": "" if d.gt_landmark is None else str(int(d.gt_landmark)),
            }
        )
    return {"header": _header(stamp_ns, BODY_FRAME), "detections": items}


def _landmarks_json(landmarks: Sequence[GroundTruthLandmark]) -> str:
    return json.dumps(
        [
            {
                "id": int(lm.id),
                "position": np.asarray(lm.position, float).tolist(),
                "class_index": int(lm.class_index),
            }
            for lm in landmarks
        ]
    )


# --------------------------------------------------------------------------------------------
# Writer and the readers of what only this writer adds
# --------------------------------------------------------------------------------------------


def write_ros2_bag(dataset: Dataset, path: str | os.PathLike[str]) -> Path:
    """Write ``dataset`` as a ROS 2 bag (one ``.mcap`` file; module docstring) and return its
    path. The file is written next to ``path`` and renamed into place at the end.

    Raises :class:`Ros2WriteError` for a frame the bag cannot hold: a negative stamp (ROS time
    is unsigned here) or stamps that do not increase (the reader orders and matches by stamp).
    """
    path = Path(path)
    names = tuple(dataset.class_names)
    frames = list(dataset)
    if not frames:
        raise Ros2WriteError(path, "the data set has no frames")
    last = -1
    for f in frames:
        ns = round(f.stamp * 1e9)
        if ns < 0:
            raise Ros2WriteError(path, f"negative stamp {f.stamp}", frame=f.index, field="stamp")
        if ns <= last:
            raise Ros2WriteError(
                path,
                f"stamp {f.stamp} does not increase (a bag matches odometry and detections by "
                "stamp)",
                frame=f.index,
                field="stamp",
            )
        last = ns
    has_gt_ids = any(d.has_gt for f in frames for d in f.detections)
    tmp = path.with_name(path.name + ".partial")
    try:
        with open(tmp, "wb") as fh:
            writer = Ros2Writer(fh)
            schemas = {
                t: writer.register_msgdef(t, text) for t, text in MESSAGE_DEFINITIONS.items()
            }
            meta = {
                "classes": json.dumps(list(names)),
                "id_is_ground_truth": json.dumps(has_gt_ids),
            }
            if dataset.ground_truth_landmarks is not None:
                meta["ground_truth_landmarks"] = _landmarks_json(dataset.ground_truth_landmarks)
            writer.add_metadata(BAG_METADATA, meta)
            for seq, (f, (T, S)) in enumerate(zip(frames, absolute_odometry(frames), strict=True)):
                ns = round(f.stamp * 1e9)
                writer.write_message(
                    ODOM_TOPIC, schemas[ODOMETRY_TYPE], _odometry_msg(ns, T, S), ns, ns, seq
                )
                writer.write_message(
                    DETECTIONS_TOPIC,
                    schemas[DETECTIONS_TYPE],
                    _detections_msg(ns, f, names),
                    ns,
                    ns,
                    seq,
                )
                if f.T_world_body_gt is not None:
                    gt = {"header": _header(ns, WORLD_FRAME), "pose": _pose(f.T_world_body_gt)}
                    writer.write_message(GT_POSE_TOPIC, schemas[POSE_STAMPED_TYPE], gt, ns, ns, seq)
            writer.finish()
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def bag_facts(path: str | os.PathLike[str]) -> BagFacts | None:
    """The ``bpda.ros2_bag`` metadata record of a bag written by :func:`write_ros2_bag`, or
    ``None`` for a bag without one (any other recorder's)."""
    p = Path(path)
    if not p.is_file():
        return None
    with open(p, "rb") as fh:
        try:
            records = list(make_reader(fh).iter_metadata())
        except (McapError, EOFError, OSError, ValueError, struct.error):
            return None  # a damaged bag: the reader reports the damage, read as any bag
        for record in records:
            if record.name != BAG_METADATA:
                continue
            try:
                names = tuple(json.loads(record.metadata["classes"]))
                ids = bool(json.loads(record.metadata.get("id_is_ground_truth", "false")))
                raw = record.metadata.get("ground_truth_landmarks")
                landmarks = None
                if raw is not None:
                    landmarks = tuple(
                        GroundTruthLandmark(
                            int(lm["id"]), np.asarray(lm["position"], float), int(lm["class_index"])
                        )
                        for lm in json.loads(raw)
                    )
            except (KeyError, TypeError, ValueError) as exc:
                raise Ros2WriteError(
                    p, f"malformed metadata record {BAG_METADATA!r}: {exc}", field="metadata"
                ) from exc
            return BagFacts(names, ids, landmarks)
    return None


def read_ground_truth_poses(path: str | os.PathLike[str]) -> dict[int, np.ndarray]:
    """``stamp_ns -> T_world_body`` from the bag's ``/ground_truth/pose`` (empty without it)."""
    out: dict[int, np.ndarray] = {}
    p = Path(path)
    if not p.is_file():
        return out
    with open(p, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _, _, _, msg in reader.iter_decoded_messages(topics=[GT_POSE_TOPIC]):
            stamp = msg.header.stamp
            pos, q = msg.pose.position, msg.pose.orientation
            out[int(stamp.sec) * 10**9 + int(stamp.nanosec)] = T_from_quat(
                np.array([pos.x, pos.y, pos.z]), np.array([q.x, q.y, q.z, q.w])
            )
    return out
