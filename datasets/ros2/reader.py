"""Reading a ROS 2 bag as a data set: :func:`read_ros2_bag` (the conventions are the
package docstring's, :mod:`bpda_slam.datasets.ros2`)."""

from __future__ import annotations

import itertools
import math
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bpda_slam.core.types import Detection, Frame, Odometry, SensorModel, is_spd

from ..base import InMemoryDataset
from ..status import FileStatus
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
    _fmt_stamp,
)
from .covariance import _adjoint, ros_pose_covariance_to_tangent
from .decode import _check_rigid, _norm_frame, _Topic
from .detections import (
    _class_probs,
    _class_sort_key,
    _malformed,
    _RawDetection,
    _read_detections,
    _Skip,
)
from .odometry import _pose_at, _read_odometry, _usable
from .scan import _format_topics, _Scan, _scan
from .storage import _storage
from .tf import _inverse, _read_tf_static, _tf_lookup


class _UnknownFrame(LookupError):
    """No transform from a detection's frame into the body frame."""


class _SensorFrames:
    """``T_body_sensor`` of every detection frame (package docstring, "Frames of reference"):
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
    """Absolute poses -> ``Odometry`` deltas with their covariances (package docstring)."""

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
    """Raw vision_msgs detections -> core ``Detection`` objects (package docstring)."""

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
    package docstring and ``docs/ros2.md``. Arguments:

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
