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
"""

from __future__ import annotations

import enum
import itertools
import math
import os
import re
import warnings
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import yaml
import zstandard
from mcap.records import Channel, McapRecord, Message, Schema
from mcap_ros2.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from bpda_slam.core.types import Detection, Frame, Odometry, SensorModel, is_spd

from ..base import InMemoryDataset
from ..mcap_io import Damage, file_records, header_profile, read_summary
from ..status import FileStatus, TruncatedWarning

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

_COV3_INDEX: Final = (0, 1, 2, 6, 7, 8, 12, 13, 14)  # top-left 3x3 of a row-major 6x6
_PERMUTE: Final = np.block(
    [[np.zeros((3, 3)), np.eye(3)], [np.eye(3), np.zeros((3, 3))]]
)  # (x, y, z, rx, ry, rz) <-> (rx, ry, rz, x, y, z); its own inverse


# --------------------------------------------------------------------------------------------
# Public small types
# --------------------------------------------------------------------------------------------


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
    """Where a frame's relative odometry covariance comes from (module docstring)."""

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


# --------------------------------------------------------------------------------------------
# Covariance conventions
# --------------------------------------------------------------------------------------------


def ros_pose_covariance_to_tangent(
    covariance_ros: Sequence[float] | np.ndarray, R_world_body: np.ndarray
) -> np.ndarray:
    """ROS pose covariance -> GTSAM tangent covariance (module docstring).

    ``covariance_ros``: 36 values, row-major 6x6 in (x, y, z, rotX, rotY, rotZ), a perturbation
    along the parent frame's axes of the pose whose rotation is ``R_world_body`` (3x3). Returns
    the 6x6 covariance in (rx, ry, rz, tx, ty, tz) of ``xi`` with ``T_true = T Exp(xi)``.
    """
    C = _PERMUTE @ np.asarray(covariance_ros, dtype=float).reshape(6, 6) @ _PERMUTE
    J = _blockdiag(R_world_body.T)
    return J @ C @ J.T


def tangent_to_ros_pose_covariance(
    covariance_tangent: np.ndarray, R_world_body: np.ndarray
) -> np.ndarray:
    """The inverse of :func:`ros_pose_covariance_to_tangent`: 36 values, row-major."""
    J = _blockdiag(R_world_body)
    C = _PERMUTE @ (J @ np.asarray(covariance_tangent, dtype=float) @ J.T) @ _PERMUTE
    return C.reshape(36)


def _blockdiag(R: np.ndarray) -> np.ndarray:
    J = np.zeros((6, 6))
    J[:3, :3] = R
    J[3:, 3:] = R
    return J


def _adjoint(T: np.ndarray) -> np.ndarray:
    """GTSAM's ``Pose3.AdjointMap`` in (rx, ry, rz, tx, ty, tz): ``[[R, 0], [t^ R, R]]``."""
    R, t = T[:3, :3], T[:3, 3]
    t_hat = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = t_hat @ R
    return A


# --------------------------------------------------------------------------------------------
# Storage files and the MCAP record stream
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _StorageFile:
    path: Path
    file_compressed: bool = False  # rosbag2 compression_mode "file" (zstd)
    message_compressed: bool = False  # rosbag2 compression_mode "message" (zstd)


def _natural_key(name: str) -> list[Any]:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def storage_files(path: str | os.PathLike[str]) -> list[Path]:
    """The storage files of a bag in reading order: the ``.mcap`` file itself, or the files a
    rosbag2 directory's ``metadata.yaml`` lists (without one, its ``*.mcap`` files in natural
    order: ``bag_2.mcap`` before ``bag_10.mcap``)."""
    return [s.path for s in _storage(Path(path))]


def _storage(path: Path) -> list[_StorageFile]:
    if not path.exists():
        raise Ros2BagError(path, "no such file or directory")
    if not path.is_dir():
        return [_StorageFile(path)]
    meta_path = path / "metadata.yaml"
    if not meta_path.exists():
        found = sorted(path.glob("*.mcap"), key=lambda p: _natural_key(p.name))
        if not found:
            raise Ros2BagError(path, "not a rosbag2 directory: no metadata.yaml and no .mcap files")
        return [_StorageFile(p) for p in found]
    try:
        meta = yaml.safe_load(meta_path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise Ros2BagError(meta_path, f"cannot read the rosbag2 metadata: {exc}") from exc
    info = meta.get("rosbag2_bagfile_information") if isinstance(meta, dict) else None
    if not isinstance(info, dict):
        raise Ros2BagError(meta_path, "no rosbag2_bagfile_information mapping")
    storage_id = info.get("storage_identifier", "mcap")
    if storage_id != "mcap":
        raise Ros2BagError(
            meta_path,
            f"storage {storage_id!r} is not supported, only mcap (convert the bag with "
            "`ros2 bag convert` or `rosbags-convert`)",
        )
    mode = info.get("compression_mode") or ""
    fmt = info.get("compression_format") or ""
    if mode and mode.lower() != "none" and fmt != "zstd":
        raise Ros2BagError(meta_path, f"compression format {fmt!r} is not supported (only zstd)")
    names = info.get("relative_file_paths") or [f.get("path") for f in info.get("files") or []]
    if not names:
        raise Ros2BagError(meta_path, "relative_file_paths is empty")
    files = []
    for name in names:
        p = path / str(name)
        if not p.exists():
            raise Ros2BagError(meta_path, f"the storage file {name!r} it lists does not exist")
        files.append(
            _StorageFile(
                p,
                file_compressed=mode.lower() == "file",
                message_compressed=mode.lower() == "message",
            )
        )
    return files


def _records(sf: _StorageFile) -> Iterator[McapRecord | Damage]:
    """The records of one storage file in order up to DataEnd (:func:`.mcap_io.file_records`)."""
    return file_records(sf.path, zstd_file=sf.file_compressed, error=Ros2BagError)


def is_ros2_bag(path: str | os.PathLike[str]) -> bool:
    """True for a rosbag2 directory (``metadata.yaml``, or ``.mcap`` files of the ``ros2``
    profile), or an MCAP file whose header profile is ``ros2`` (the project's scenario files
    have an empty profile: DESIGN.md §6)."""
    p = Path(path)
    if p.is_dir():
        if (p / "metadata.yaml").exists():
            return True
        found = sorted(p.glob("*.mcap"), key=lambda f: _natural_key(f.name))
        return bool(found) and header_profile(found[0]) == "ros2"
    return header_profile(p) == "ros2"


# --------------------------------------------------------------------------------------------
# One pass over the bag: topics, and the raw messages of the topics that may be needed
# --------------------------------------------------------------------------------------------


def _normalise_type(name: str) -> str:
    """``nav_msgs/Odometry`` -> ``nav_msgs/msg/Odometry`` (some converters drop ``msg``)."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


@dataclass
class _Channel:
    topic: str
    type: str
    encoding: str
    schema: Schema | None
    factory: DecoderFactory
    file: str
    message_compressed: bool
    decoder: Callable[[bytes], Any] | None = None


@dataclass(frozen=True)
class _Raw:
    channel: _Channel
    log_time: int
    data: bytes


@dataclass
class _Scan:
    label: str
    topics: dict[str, dict[str, int]] = field(default_factory=dict)  # name -> type -> count
    messages: dict[str, list[_Raw]] = field(default_factory=dict)
    damage: Damage | None = None

    def topic_infos(self) -> list[TopicInfo]:
        return _topic_infos(self.topics)


def _topic_infos(topics: Mapping[str, Mapping[str, int]]) -> list[TopicInfo]:
    return sorted(
        (TopicInfo(n, t, c) for n, types in topics.items() for t, c in types.items()),
        key=lambda i: (i.name, i.type),
    )


def _scan(
    label: str,
    files: Sequence[_StorageFile],
    keep: Callable[[str, str], bool],
    count_only: bool = False,
) -> _Scan:
    """Read the storage files in order up to the first damage. Messages of topics for which
    ``keep(topic, type)`` holds are stored raw; every topic is counted."""
    scan = _Scan(label)
    for sf in files:
        factory = DecoderFactory()  # schema ids are per file
        schemas: dict[int, Schema] = {}
        channels: dict[int, _Channel] = {}
        for record in _records(sf):
            if isinstance(record, Damage):
                scan.damage = record
                return scan
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                schema = schemas.get(record.schema_id)
                typ = _normalise_type(schema.name) if schema is not None else "(no schema)"
                ch = _Channel(
                    record.topic,
                    typ,
                    record.message_encoding,
                    schema,
                    factory,
                    str(sf.path),
                    sf.message_compressed,
                )
                channels[record.id] = ch
                scan.topics.setdefault(record.topic, {}).setdefault(typ, 0)
            elif isinstance(record, Message):
                ch = channels.get(record.channel_id)
                if ch is None:
                    continue  # a message before its channel: not valid MCAP, ignored
                scan.topics[ch.topic][ch.type] += 1
                if not count_only and keep(ch.topic, ch.type):
                    scan.messages.setdefault(ch.topic, []).append(
                        _Raw(ch, record.log_time, record.data)
                    )
    return scan


def _summary_topics(sf: _StorageFile) -> dict[str, dict[str, int]] | None:
    """Topic counts from an indexed file's summary section, or None (then the file is read)."""
    if sf.file_compressed:
        return None
    try:
        with open(sf.path, "rb") as f:
            summary = read_summary(f, None)
    except OSError:
        return None
    if summary is None or summary.statistics is None or not summary.channels:
        return None
    out: dict[str, dict[str, int]] = {}
    counts = summary.statistics.channel_message_counts
    for cid, ch in summary.channels.items():
        schema = summary.schemas.get(ch.schema_id)
        typ = _normalise_type(schema.name) if schema is not None else "(no schema)"
        by_type = out.setdefault(ch.topic, {})
        by_type[typ] = by_type.get(typ, 0) + counts.get(cid, 0)
    return out


def list_topics(path: str | os.PathLike[str]) -> list[TopicInfo]:
    """Every topic of a bag (a ``.mcap`` file or a rosbag2 directory) with its type and message
    count, sorted by name (what ``bpda-slam inspect`` prints). Indexed files are answered from
    their summary; others are read (a damaged one up to the damage, with a warning)."""
    p = Path(path)
    merged: dict[str, dict[str, int]] = {}
    for sf in _storage(p):
        topics = _summary_topics(sf)
        damage = None
        if topics is None:
            scan = _scan(str(p), [sf], lambda _t, _y: False, count_only=True)
            topics, damage = scan.topics, scan.damage
        for name, types in topics.items():
            for typ, count in types.items():
                by_type = merged.setdefault(name, {})
                by_type[typ] = by_type.get(typ, 0) + count
        if damage is not None:
            warnings.warn(damage.describe(), Ros2BagTruncatedWarning, stacklevel=2)
            break
    return _topic_infos(merged)


def _format_topics(topics: Sequence[TopicInfo]) -> str:
    if not topics:
        return "the bag has no topics"
    return "topics in the bag: " + ", ".join(f"{t.name} [{t.type}] ({t.count})" for t in topics)


# --------------------------------------------------------------------------------------------
# Decoding helpers
# --------------------------------------------------------------------------------------------


def _fmt_stamp(ns: int) -> str:
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d} s"


def _norm_frame(frame_id: str) -> str:
    return frame_id.lstrip("/")


class _Topic:
    """Decodes the messages of one topic and builds located errors."""

    def __init__(self, label: str, topic: str, raws: list[_Raw], stamps: StampSource) -> None:
        self.label = label
        self.topic = topic
        self.raws = raws
        self.stamps = stamps
        self.from_log_time = 0

    def error(
        self, problem: str, k: int | None = None, stamp: int | None = None, fld: str | None = None
    ) -> Ros2BagError:
        path = self.raws[k].channel.file if k is not None else self.label
        return Ros2BagError(path, problem, topic=self.topic, message=k, stamp_ns=stamp, field=fld)

    def decode(self, k: int) -> Any:
        raw = self.raws[k]
        ch = raw.channel
        if ch.decoder is None:
            if ch.encoding != "cdr":
                raise self.error(f"message encoding {ch.encoding!r} is not cdr", k)
            if ch.schema is None or ch.schema.encoding != "ros2msg":
                enc = None if ch.schema is None else ch.schema.encoding
                raise self.error(
                    f"schema encoding {enc!r} is not supported (only ros2msg message "
                    "definitions can be decoded without ROS)",
                    k,
                )
            try:
                ch.decoder = ch.factory.decoder_for("cdr", ch.schema)
            except Exception as exc:
                raise self.error(
                    f"cannot parse the message definition of {ch.type}: {exc}", k
                ) from exc
            if ch.decoder is None:
                raise self.error(f"no decoder for {ch.type}", k)
        data = raw.data
        try:
            if ch.message_compressed:
                data = zstandard.ZstdDecompressor().decompressobj().decompress(data)
            return ch.decoder(data)
        except Exception as exc:
            raise self.error(f"cannot decode the {ch.type} message: {exc}", k) from exc

    def stamp(self, k: int, header: Any) -> int:
        log_time = self.raws[k].log_time
        if self.stamps is StampSource.LOG_TIME:
            return log_time
        ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
        if ns == 0:
            self.from_log_time += 1
            return log_time
        return ns


def _finite(values: Sequence[float]) -> bool:
    return all(math.isfinite(v) for v in values)


def _xyz(v: Any) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


def _xyzw(q: Any) -> list[float]:
    return [float(q.x), float(q.y), float(q.z), float(q.w)]


def _T(translation: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    T = np.eye(4)
    q = np.asarray(quat_xyzw, dtype=float)
    T[:3, :3] = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    T[:3, 3] = translation
    return T


def _quat_problem(q: Sequence[float]) -> str | None:
    n = math.sqrt(sum(v * v for v in q))
    if abs(n - 1.0) > QUATERNION_NORM_TOLERANCE:
        return f"quaternion norm {n:.6g} is not 1"
    return None


def _check_rigid(T: object, what: str, label: str) -> np.ndarray:
    M = np.asarray(T, dtype=float)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise Ros2BagError(label, f"{what}: expected a finite 4x4 matrix, got shape {M.shape}")
    R = M[:3, :3]
    if (
        not np.allclose(R @ R.T, np.eye(3), atol=1e-6)
        or abs(np.linalg.det(R) - 1.0) > 1e-6
        or not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0])
    ):
        raise Ros2BagError(label, f"{what}: not a rigid transform")
    return M


# --------------------------------------------------------------------------------------------
# Odometry
# --------------------------------------------------------------------------------------------


@dataclass
class _Trajectory:
    stamps: np.ndarray  # (N,) int64 ns, increasing
    T: np.ndarray  # (N, 4, 4) T_world_body
    cov_ros: np.ndarray  # (N, 6, 6) ROS-form absolute covariance
    parent: str
    child: str
    unsorted: int
    duplicates: int


def _read_odometry(topic: _Topic) -> _Trajectory:
    n = len(topic.raws)
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    covs: list[np.ndarray] = []
    parent = child = None
    for k in range(n):
        m = topic.decode(k)
        try:
            stamp = topic.stamp(k, m.header)
            fp, fc = _norm_frame(m.header.frame_id), _norm_frame(m.child_frame_id)
            p = _xyz(m.pose.pose.position)
            q = _xyzw(m.pose.pose.orientation)
            cov = [float(v) for v in m.pose.covariance]
        except AttributeError as exc:
            raise topic.error(f"not a nav_msgs/msg/Odometry message ({exc})", k) from exc
        if parent is None:
            parent, child = fp, fc
        elif fp != parent:
            raise topic.error(
                f"frame {fp!r} differs from {parent!r} of message 0", k, stamp, "header.frame_id"
            )
        elif fc != child:
            raise topic.error(
                f"frame {fc!r} differs from {child!r} of message 0", k, stamp, "child_frame_id"
            )
        if not _finite(p):
            raise topic.error("not finite", k, stamp, "pose.pose.position")
        if not _finite(q):
            raise topic.error("not finite", k, stamp, "pose.pose.orientation")
        if (problem := _quat_problem(q)) is not None:
            raise topic.error(problem, k, stamp, "pose.pose.orientation")
        if len(cov) != 36 or not _finite(cov):
            raise topic.error("not 36 finite values", k, stamp, "pose.covariance")
        stamps.append(stamp)
        poses.append(_T(p, q))
        covs.append(np.asarray(cov).reshape(6, 6))
    if not stamps:
        raise topic.error("no messages")
    unsorted = sum(1 for a, b in itertools.pairwise(stamps) if b < a)
    order = sorted(range(n), key=stamps.__getitem__)  # stable: equal stamps keep file order
    keep = [i for j, i in enumerate(order) if j == 0 or stamps[i] != stamps[order[j - 1]]]
    return _Trajectory(
        stamps=np.array([stamps[i] for i in keep], dtype=np.int64),
        T=np.stack([poses[i] for i in keep]),
        cov_ros=np.stack([covs[i] for i in keep]),
        parent=parent or "",
        child=child or "",
        unsorted=unsorted,
        duplicates=n - len(keep),
    )


def _pose_at(
    traj: _Trajectory, t: int, tol_ns: int, interpolate: bool
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(T_world_body, ROS-form covariance)`` at stamp ``t``, or None when no odometry message
    is within ``tol_ns`` (module docstring: interpolation, no extrapolation)."""
    ts = traj.stamps
    i = int(np.searchsorted(ts, t))  # ts[i-1] < t <= ts[i]
    if i < len(ts) and ts[i] == t:
        return traj.T[i], traj.cov_ros[i]
    before = i - 1 if i > 0 else None
    after = i if i < len(ts) else None
    gaps = [(abs(t - int(ts[j])), j) for j in (before, after) if j is not None]
    gap, nearest = min(gaps)
    if gap > tol_ns:
        return None
    if not interpolate or before is None or after is None:
        return traj.T[nearest], traj.cov_ros[nearest]
    a = (t - int(ts[before])) / (int(ts[after]) - int(ts[before]))
    Ta, Tb = traj.T[before], traj.T[after]
    rv = Rotation.from_matrix(Ta[:3, :3].T @ Tb[:3, :3]).as_rotvec()
    T = np.eye(4)
    T[:3, :3] = Ta[:3, :3] @ Rotation.from_rotvec(a * rv).as_matrix()
    T[:3, 3] = (1.0 - a) * Ta[:3, 3] + a * Tb[:3, 3]
    return T, (1.0 - a) * traj.cov_ros[before] + a * traj.cov_ros[after]


def _usable(C: np.ndarray, scale: float) -> bool:
    if not is_spd(C):
        return False
    floor = max(MIN_VARIANCE, DIFFERENCE_RTOL * scale)
    return float(np.linalg.eigvalsh(C)[0]) > floor


# --------------------------------------------------------------------------------------------
# Static transforms
# --------------------------------------------------------------------------------------------


def _read_tf_static(topic: _Topic) -> dict[str, list[tuple[str, np.ndarray]]]:
    """Undirected edges of the static transform tree: frame -> [(neighbour, T_frame_neighbour)]."""
    edges: dict[str, list[tuple[str, np.ndarray]]] = {}
    for k in range(len(topic.raws)):
        m = topic.decode(k)
        try:
            items = list(m.transforms)
        except AttributeError as exc:
            raise topic.error(f"not a tf2_msgs/msg/TFMessage ({exc})", k) from exc
        for j, tr in enumerate(items):
            parent, child = _norm_frame(tr.header.frame_id), _norm_frame(tr.child_frame_id)
            p, q = _xyz(tr.transform.translation), _xyzw(tr.transform.rotation)
            if not _finite(p + q) or _quat_problem(q) is not None:
                raise topic.error("not a finite rigid transform", k, None, f"transforms[{j}]")
            T_parent_child = _T(p, q)
            edges.setdefault(parent, []).append((child, T_parent_child))
            edges.setdefault(child, []).append((parent, _inverse(T_parent_child)))
    return edges


def _inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _tf_lookup(
    edges: Mapping[str, list[tuple[str, np.ndarray]]], body: str, sensor: str
) -> np.ndarray | None:
    """``T_body_sensor`` through the static tree (breadth-first), or None when unconnected."""
    if body not in edges:
        return None
    seen = {body: np.eye(4)}
    queue = deque([body])
    while queue:
        f = queue.popleft()
        for nb, T_f_nb in edges[f]:
            if nb not in seen:
                seen[nb] = seen[f] @ T_f_nb
                if nb == sensor:
                    return seen[nb]
                queue.append(nb)
    return None


# --------------------------------------------------------------------------------------------
# Detections
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _RawDetection:
    frame_id: str
    hyps: tuple[tuple[str, float], ...]
    position: tuple[float, float, float]
    covariance: tuple[float, ...] | None  # top-left 3x3 of results[0].pose.covariance
    id: str


@dataclass(frozen=True)
class _DetectionsMessage:
    k: int
    stamp: int
    detections: tuple[_RawDetection, ...]


def _read_detections(topic: _Topic) -> list[_DetectionsMessage]:
    out = []
    for k in range(len(topic.raws)):
        m = topic.decode(k)
        fld = "detections"
        try:
            stamp = topic.stamp(k, m.header)
            array_frame = _norm_frame(m.header.frame_id)
            dets = []
            for i, d in enumerate(m.detections):
                fld = f"detections[{i}]"
                results = list(d.results)
                hyps = tuple(
                    (str(r.hypothesis.class_id), float(r.hypothesis.score)) for r in results
                )
                cov = None
                if results:
                    c = results[0].pose.covariance
                    cov = tuple(float(c[j]) for j in _COV3_INDEX)
                dets.append(
                    _RawDetection(
                        frame_id=_norm_frame(d.header.frame_id) or array_frame,
                        hyps=hyps,
                        position=tuple(_xyz(d.bbox.center.position)),  # type: ignore[arg-type]
                        covariance=cov,
                        id=str(d.id),
                    )
                )
        except AttributeError as exc:
            raise topic.error(
                f"not a vision_msgs 4.x Detection3DArray ({exc})", k, None, fld
            ) from exc
        out.append(_DetectionsMessage(k, stamp, tuple(dets)))
    return out


def _class_probs(
    hyps: Sequence[tuple[str, float]], index: Mapping[str, int], K: int
) -> np.ndarray | None:
    """The class probability vector of a detection's hypotheses (module docstring), or None
    when no hypothesis names a known class or the known ones carry no mass."""
    p = np.zeros(K)
    listed = np.zeros(K, dtype=bool)
    total = 0.0
    for cid, score in hyps:
        total += score
        k = index.get(cid)
        if k is not None:
            p[k] += score
            listed[k] = True
    if not listed.any():
        return None
    residual = 1.0 - total
    if residual > PROB_TOLERANCE and not listed.all():
        p[~listed] += residual / float((~listed).sum())
    s = float(p.sum())
    return p / s if s > 0 else None


def _class_sort_key(name: str) -> tuple[int, int, str]:
    return (0, int(name), "") if re.fullmatch(r"-?\d+", name) else (1, 0, name)


@dataclass(frozen=True)
class _Skip:
    field: str
    reason: str
    malformed: bool  # False for an unknown class


def _malformed(d: _RawDetection) -> _Skip | None:
    if not d.hyps:
        return _Skip("results", "no class hypotheses", True)
    for j, (_, score) in enumerate(d.hyps):
        if not math.isfinite(score) or score < 0:
            return _Skip(f"results[{j}].hypothesis.score", f"score {score} is not >= 0", True)
    if not _finite(d.position):
        return _Skip("bbox.center.position", "not finite", True)
    if d.covariance is not None and not _finite(d.covariance):
        return _Skip("results[0].pose.covariance", "not finite", True)
    return None


# --------------------------------------------------------------------------------------------
# The reader
# --------------------------------------------------------------------------------------------


class _UnknownFrame(LookupError):
    """No transform from a detection's frame into the body frame."""


class _SensorFrames:
    """``T_body_sensor`` of every detection frame (module docstring, "Frames of reference"):
    ``static_transform`` first, then ``/tf_static`` (read on first need)."""

    def __init__(
        self,
        body: str,
        T_any: np.ndarray | None,
        T_by_frame: Mapping[str, np.ndarray],
        tf_topic: _Topic | None,
    ) -> None:
        self._T: dict[str, np.ndarray | None] = {body: None}
        self.source: dict[str, str] = {body: "body frame"}
        self._body = body
        self._T_any = T_any
        self._T_by_frame = T_by_frame
        self._tf_topic = tf_topic
        self._edges: dict[str, list[tuple[str, np.ndarray]]] | None = None

    def T_body_sensor(self, frame_id: str) -> np.ndarray | None:
        """The 4x4 transform, or None for the body frame itself; :class:`_UnknownFrame` when
        nothing connects ``frame_id`` to the body frame."""
        if frame_id in self._T:
            return self._T[frame_id]
        T: np.ndarray | None = None
        if frame_id in self._T_by_frame:
            T, src = self._T_by_frame[frame_id], "static_transform"
        elif self._T_any is not None:
            T, src = self._T_any, "static_transform"
        elif self._tf_topic is not None:
            if self._edges is None:
                self._edges = _read_tf_static(self._tf_topic)
            T, src = _tf_lookup(self._edges, self._body, frame_id), TF_STATIC_TOPIC
        if T is None:
            raise _UnknownFrame(frame_id)
        self._T[frame_id] = T
        self.source[frame_id] = src
        return T


class _OdometrySteps:
    """Absolute poses -> ``Odometry`` deltas with their covariances (module docstring)."""

    def __init__(self, mode: OdometryCovariance, noise: OdometryNoise) -> None:
        self.mode = mode
        self.noise = noise
        self.counts = {"difference": 0, "model": 0}
        self._prev: tuple[np.ndarray, np.ndarray] | None = None  # T_world_body, Sigma

    def step(self, T: np.ndarray, cov_ros: np.ndarray) -> Odometry:
        Sigma = ros_pose_covariance_to_tangent(cov_ros, T[:3, :3])
        Sigma = 0.5 * (Sigma + Sigma.T)
        if self._prev is None:
            delta = T
            Q = Sigma if _usable(Sigma, 1.0) else self.noise.covariance(np.eye(4))
        else:
            T_prev, Sigma_prev = self._prev
            delta = _inverse(T_prev) @ T
            A = _adjoint(_inverse(delta))
            Q = Sigma - A @ Sigma_prev @ A.T
            Q = 0.5 * (Q + Q.T)
            scale = max(1.0, float(np.abs(Sigma).max()))
            if self.mode is OdometryCovariance.AUTO and _usable(Q, scale):
                self.counts["difference"] += 1
            else:
                Q = self.noise.covariance(delta)
                self.counts["model"] += 1
        self._prev = (T, Sigma)
        return Odometry(T_prev_curr=delta, covariance=Q)


class _DetectionConverter:
    """Raw vision_msgs detections -> core ``Detection`` objects (module docstring)."""

    def __init__(
        self, classes: Sequence[str], R_default: np.ndarray, id_is_ground_truth: bool
    ) -> None:
        self.index = {c: i for i, c in enumerate(classes)}
        self.R_default = R_default
        self.id_is_ground_truth = id_is_ground_truth
        self.covariance_counts = {"bag": 0, "default": 0, "replaced": 0}
        self.unknown: set[str] = set()

    def class_probs(self, d: _RawDetection) -> np.ndarray | _Skip:
        """The class probability vector, or why the detection is skipped."""
        problem = _malformed(d)
        if problem is not None:
            return problem
        unknown = sorted({c for c, _ in d.hyps if c not in self.index})
        self.unknown.update(unknown)
        probs = _class_probs(d.hyps, self.index, len(self.index))
        if probs is not None:
            return probs
        if unknown:
            return _Skip(
                "results[].hypothesis.class_id",
                f"unknown class ({', '.join(map(repr, unknown))})",
                False,
            )
        return _Skip("results[].hypothesis.score", "the known classes' scores are all 0", True)

    def detection(
        self, d: _RawDetection, probs: np.ndarray, T_body_sensor: np.ndarray | None
    ) -> Detection:
        z = np.asarray(d.position, dtype=float)
        R = self.R_default
        if d.covariance is not None and any(v != 0.0 for v in d.covariance):
            C = np.asarray(d.covariance).reshape(3, 3)
            if is_spd(C):
                R = C
                self.covariance_counts["bag"] += 1
            else:
                self.covariance_counts["replaced"] += 1
        else:
            self.covariance_counts["default"] += 1
        if T_body_sensor is not None:
            Rs = T_body_sensor[:3, :3]
            z = Rs @ z + T_body_sensor[:3, 3]
            R = Rs @ R @ Rs.T
        gt: int | None = None
        if self.id_is_ground_truth and re.fullmatch(r"\s*-?\d+\s*", d.id):
            gt = int(d.id)
        return Detection(
            position=z,
            covariance=R,
            class_probs=probs,
            score=max(s for c, s in d.hyps if c in self.index),
            gt_landmark=gt,
            has_gt=self.id_is_ground_truth,
        )


def _choose_topic(
    scan: _Scan, given: str | None, typ: str, what: str, argument: str, label: str
) -> str:
    infos = scan.topic_infos()
    lost = f" ({scan.damage.describe()})" if scan.damage is not None else ""
    if given is not None:
        types = scan.topics.get(given)
        if not types:
            raise Ros2BagError(
                label, f"no {what} topic {given!r}{lost}; {_format_topics(infos)}", topic=given
            )
        if set(types) != {typ}:
            found = ", ".join(sorted(types))
            raise Ros2BagError(
                label, f"the {what} topic has type {found}, expected {typ}", topic=given
            )
        return given
    candidates = sorted({i.name for i in infos if i.type == typ})
    with_messages = sorted({i.name for i in infos if i.type == typ and i.count > 0})
    if len(candidates) > 1 and len(with_messages) == 1:
        return with_messages[0]  # the others are channels without a message
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        problem = f"no topic of type {typ} for the {what}{lost}"
    else:
        problem = f"several topics of type {typ} for the {what}: {', '.join(candidates)}"
    raise Ros2BagError(label, f"{problem}; pass {argument} ({_format_topics(infos)})")


def _parse_classes(classes: Sequence[str] | str | None, label: str) -> tuple[str, ...] | None:
    if classes is None:
        return None
    names = classes.split(",") if isinstance(classes, str) else list(classes)
    names = [str(c).strip() for c in names]
    if not names or any(not c for c in names) or len(set(names)) != len(names):
        raise Ros2BagError(label, f"classes must be unique non-empty names, got {names!r}")
    return tuple(names)


def _static_transforms(
    static_transform: np.ndarray | Mapping[str, np.ndarray] | None, label: str
) -> tuple[np.ndarray | None, dict[str, np.ndarray]]:
    if static_transform is None:
        return None, {}
    if isinstance(static_transform, Mapping):
        return None, {
            _norm_frame(str(f)): _check_rigid(T, f"static_transform[{f!r}]", label)
            for f, T in static_transform.items()
        }
    return _check_rigid(static_transform, "static_transform", label), {}


def _default_covariance(value: float | np.ndarray, label: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    C = arr * np.eye(3) if arr.ndim == 0 else arr
    if C.shape != (3, 3) or not is_spd(C):
        raise Ros2BagError(
            label, f"default_covariance must be a positive variance or a 3x3 SPD matrix: {value!r}"
        )
    return C


def read_ros2_bag(
    path: str | os.PathLike[str],
    *,
    odom_topic: str | None = None,
    detections_topic: str | None = None,
    classes: Sequence[str] | str | None = None,
    default_covariance: float | np.ndarray = 0.05,
    static_transform: np.ndarray | Mapping[str, np.ndarray] | None = None,
    use_tf_static: bool = True,
    sync_tolerance: float = 0.05,
    interpolate: bool = True,
    odom_covariance: OdometryCovariance = OdometryCovariance.AUTO,
    odom_noise: OdometryNoise | None = None,
    stamp_source: StampSource = StampSource.HEADER,
    id_is_ground_truth: bool = False,
    sensor: SensorModel | None = None,
    strict: bool = False,
) -> InMemoryDataset:
    """Read a ROS 2 bag (a ``.mcap`` file or a rosbag2 directory) as a data set.

    The conventions (frames, covariances, classes, synchronisation, bad input) are in the
    module docstring and ``docs/ros2.md``. Arguments:

    - ``odom_topic`` / ``detections_topic``: the topics; when not given, the one topic of type
      ``nav_msgs/msg/Odometry`` / ``vision_msgs/msg/Detection3DArray`` (of several, the only one
      with messages; zero or several: error listing the topics).
    - ``classes``: the class names in order (a sequence, or one comma-separated string); by
      default every class id on the detections topic.
    - ``default_covariance``: a detection's covariance (m², isotropic, or a 3x3 matrix) when
      ``results[0].pose.covariance`` is all zeros or not positive definite.
    - ``static_transform``: ``T_body_sensor`` (4x4) for detections in another frame than the
      odometry child frame, or a mapping ``frame_id -> T_body_sensor``; ``use_tf_static`` looks
      the remaining frames up in the bag's ``/tf_static``.
    - ``sync_tolerance`` (s): how far the nearest odometry message may be from a detections
      message; ``interpolate`` between the two around it (else the nearest one is used).
    - ``odom_covariance`` / ``odom_noise``: where the relative odometry covariance comes from
      and the fallback motion model (:class:`OdometryNoise` defaults).
    - ``stamp_source``: header stamps (default) or the recorder's log times.
    - ``id_is_ground_truth``: treat ``Detection3D.id`` as the ground-truth landmark id (an integer;
      anything else is a false positive) and set ``has_gt`` (synthetic bags).
    - ``sensor``: the detector's range and field of view when known (a bag does not carry it).
    - ``strict``: a malformed detection is an error instead of being skipped.

    ``extra`` holds ``path``, ``odom_topic``, ``detections_topic``, ``world_frame``,
    ``body_frame``, ``sensor_frames`` (frame -> where its transform came from), ``truncated``
    (where reading stopped, or None), ``skipped`` (one ``{frame, index, message, stamp, field,
    reason}`` per dropped detection), ``source_indices`` (frame -> message positions of the kept
    detections, for frames with skipped ones), ``unknown_classes``, ``unmatched_messages``
    (detections messages without odometry within tolerance), ``odometry_covariance`` (steps from
    the difference / the model), ``detection_covariance`` (from the bag / default / replaced
    because not positive definite), ``odometry_unsorted``, ``detections_unsorted``,
    ``odometry_duplicates`` and ``stamps_from_log_time``.
    """
    p = Path(path)
    label = str(p)
    names = _parse_classes(classes, label)
    if not (sync_tolerance >= 0 and math.isfinite(sync_tolerance)):
        raise Ros2BagError(label, f"sync_tolerance must be >= 0 s, got {sync_tolerance!r}")
    tol_ns = round(sync_tolerance * 1e9)
    R_default = _default_covariance(default_covariance, label)
    T_any_sensor, T_by_frame = _static_transforms(static_transform, label)
    noise = odom_noise if odom_noise is not None else OdometryNoise()

    wanted = {t for t in (odom_topic, detections_topic) if t is not None}
    interesting = {ODOMETRY_TYPE, DETECTIONS_TYPE}
    scan = _scan(
        label,
        _storage(p),
        lambda t, y: t in wanted or y in interesting or (t == TF_STATIC_TOPIC and y == TF_TYPE),
    )
    odom_name = _choose_topic(scan, odom_topic, ODOMETRY_TYPE, "odometry", "odom_topic", label)
    det_name = _choose_topic(
        scan, detections_topic, DETECTIONS_TYPE, "detections", "detections_topic", label
    )
    odom = _Topic(label, odom_name, scan.messages.get(odom_name, []), stamp_source)
    dets = _Topic(label, det_name, scan.messages.get(det_name, []), stamp_source)
    lost = f" ({scan.damage.describe()})" if scan.damage is not None else ""
    if not odom.raws:
        raise Ros2BagError(label, f"no messages{lost}", topic=odom_name)
    if not dets.raws:
        raise Ros2BagError(label, f"no messages{lost}", topic=det_name)

    traj = _read_odometry(odom)
    messages = _read_detections(dets)
    det_unsorted = sum(1 for a, b in itertools.pairwise(messages) if b.stamp < a.stamp)
    messages.sort(key=lambda m: m.stamp)

    if names is None:
        seen = {cid for m in messages for d in m.detections for cid, _ in d.hyps}
        if not seen:
            raise Ros2BagError(label, "no class ids on the topic: pass classes", topic=det_name)
        names = tuple(sorted(seen, key=_class_sort_key))

    tf_topic = None
    if use_tf_static:
        tf_raws = scan.messages.get(TF_STATIC_TOPIC, [])
        tf_topic = _Topic(label, TF_STATIC_TOPIC, tf_raws, stamp_source)
    sensors = _SensorFrames(traj.child, T_any_sensor, T_by_frame, tf_topic)
    steps = _OdometrySteps(odom_covariance, noise)
    convert = _DetectionConverter(names, R_default, id_is_ground_truth)

    frames: list[Frame] = []
    skipped: list[dict[str, Any]] = []
    source_indices: dict[int, tuple[int, ...]] = {}
    unmatched: list[dict[str, Any]] = []
    no_frame_id = 0
    last_stamp = 0
    for m in messages:
        pose = _pose_at(traj, m.stamp, tol_ns, interpolate)
        if pose is None:
            unmatched.append({"message": m.k, "stamp": m.stamp / 1e9})
            continue
        odometry = steps.step(*pose)
        frame_index = len(frames)
        kept: list[Detection] = []
        kept_idx: list[int] = []
        for i, d in enumerate(m.detections):
            probs = convert.class_probs(d)
            if isinstance(probs, _Skip):
                if strict and probs.malformed:
                    raise dets.error(probs.reason, m.k, m.stamp, f"detections[{i}].{probs.field}")
                skipped.append(
                    {
                        "frame": frame_index,
                        "index": i,
                        "message": m.k,
                        "stamp": m.stamp / 1e9,
                        "field": probs.field,
                        "reason": probs.reason,
                    }
                )
                continue
            if not d.frame_id:
                no_frame_id += 1
            try:
                T_bs = sensors.T_body_sensor(d.frame_id or traj.child)
            except _UnknownFrame as exc:
                tf_note = f", and {TF_STATIC_TOPIC} does not connect them" if use_tf_static else ""
                fix = (
                    "detections must be relative to the robot (the body or a sensor frame), "
                    "not the odometry's world frame"
                    if d.frame_id == traj.parent
                    else f"pass static_transform={{{d.frame_id!r}: T_{traj.child}_{d.frame_id}}} "
                    "(4x4, sensor to body)"
                )
                raise dets.error(
                    f"the detection is in frame {d.frame_id!r} but the odometry child frame "
                    f"(the body frame) is {traj.child!r}{tf_note}; {fix}",
                    m.k,
                    m.stamp,
                    f"detections[{i}].header.frame_id",
                ) from exc
            kept.append(convert.detection(d, probs, T_bs))
            kept_idx.append(i)
        n_skipped = len(m.detections) - len(kept)
        if n_skipped:
            source_indices[frame_index] = tuple(kept_idx)
        frames.append(
            Frame(
                index=frame_index,
                stamp=m.stamp / 1e9,
                odometry=odometry,
                detections=tuple(kept),
                skipped_detections=n_skipped,
            )
        )
        last_stamp = m.stamp

    if not frames:
        raise Ros2BagError(
            label,
            f"no detections message has an odometry message within {sync_tolerance} s{lost} "
            f"(odometry {_fmt_stamp(int(traj.stamps[0]))} .. {_fmt_stamp(int(traj.stamps[-1]))}, "
            f"detections {_fmt_stamp(messages[0].stamp)} .. {_fmt_stamp(messages[-1].stamp)})",
            topic=det_name,
        )
    truncated = None
    status = FileStatus.complete(len(frames))
    if scan.damage is not None:
        d = scan.damage
        status = FileStatus.stopped(
            len(frames), d.cut, d.offset, d.size, d.cause, None, d.recovered
        )
        truncated = (
            f"{scan.damage.describe()}; stopped after frame {len(frames) - 1} "
            f"(stamp {_fmt_stamp(last_stamp)})"
        )
        warnings.warn(truncated, Ros2BagTruncatedWarning, stacklevel=2)
    return InMemoryDataset(
        name=p.stem if p.is_file() else p.name,
        class_names=names,
        frames=frames,
        sensor=sensor,
        ground_truth_landmarks=None,
        description=(
            f"ROS 2 bag {p.name}: odometry {odom_name} ({traj.parent} -> {traj.child}), "
            f"detections {det_name}"
        ),
        extra={
            "path": label,
            "odom_topic": odom_name,
            "detections_topic": det_name,
            "world_frame": traj.parent,
            "body_frame": traj.child,
            "sensor_frames": dict(sensors.source),
            "truncated": truncated,
            "status": status,
            "skipped": skipped,
            "source_indices": source_indices,
            "unknown_classes": sorted(convert.unknown),
            "unmatched_messages": unmatched,
            "odometry_covariance": steps.counts,
            "detection_covariance": convert.covariance_counts,
            "detections_without_frame_id": no_frame_id,
            "odometry_unsorted": traj.unsorted,
            "detections_unsorted": det_unsorted,
            "odometry_duplicates": traj.duplicates,
            "stamps_from_log_time": {
                odom_name: odom.from_log_time,
                det_name: dets.from_log_time,
            },
        },
    )
