"""Run logs: an MCAP record of one run that is also a scenario, opens in Foxglove, and is read
back with random access by frame (DESIGN.md §6 "Run log"; the format is ``docs/runlog.md``).

One file holds

- the **inputs**, in the scenario channels of DESIGN.md §6 (``/odometry``, ``/detections``,
  ``/ground_truth/poses``, ``/ground_truth/landmarks`` and the ``bpda.scenario`` metadata),
  written by :class:`~bpda_slam.datasets.scenario.ScenarioWriter` into this module's MCAP
  writer, so ``read_scenario(log)`` replays the run's input;
- metadata ``bpda.run`` (resolved configuration, strategy, data set, creation time, software
  version, writer settings) and, when the run finished, ``bpda.summary`` (metrics and counts);
- per frame, JSON channels with the project's published schemas (``datasets/schemas/bpda.*``):
  ``/bpda/associations`` (every :class:`~bpda_slam.core.types.AssociationRecord` with every
  field, DESIGN.md §2.8), ``/bpda/landmarks`` (the landmark states that changed and the ids
  removed), ``/bpda/poses`` (the trajectory poses that changed) and ``/bpda/timings`` (always the
  frame's last message: a frame is complete when it is present);
- per frame, protobuf channels with Foxglove's official schemas (the descriptors shipped by the
  ``foxglove-sdk`` package): ``/bpda/scene`` (``foxglove.SceneUpdate``: one 3-sigma ellipsoid
  and label per changed landmark, deletions for removed ones), ``/tf``
  (``foxglove.FrameTransform`` world -> base_link) and, every ``snapshot_every`` frames and at
  the end, ``/bpda/trajectory`` (``foxglove.PosesInFrame``, the whole trajectory as believed
  then);
- at the end, ``/bpda/trajectory_converged`` (``foxglove.PosesInFrame``), ``/bpda/scene_converged``
  (``foxglove.SceneUpdate``) and ``/bpda/converged`` (JSON ``bpda.Converged``: the converged
  trajectory's frames and the final landmarks).

**Size.** Everything per frame is bounded by what changed in that frame, except two things that
would grow quadratically: the full trajectory, which is written only as periodic snapshots, and
the back-end's small corrections of old poses (iSAM2 moves hundreds of past poses by
micrometres to millimetres every update). ``/bpda/poses`` therefore logs a past pose only when
it has moved by more than ``pose_tolerance`` (metres, and the same bound on rotation-matrix
entries, about radians) since it was last logged; the current frame's pose is always logged
(rounded by :func:`pose_decimals`). A trajectory reconstructed from the log is within
``pose_tolerance`` of the estimator's at every frame (0 logs every change at full precision).

**Robustness.** Chunks are zstd-compressed and written as soon as they fill (``chunk_size``
uncompressed bytes); the file is written without user-space buffering, so a writer killed with
SIGKILL leaves every completed chunk on disk, and a killed run (whose writer process lives on)
leaves a finished file. :func:`open_log` reads a cut file up to the damage and says where it
stopped (:attr:`RunLog.truncated`).

**Speed.** Encoding costs a few milliseconds of pure Python per frame, so :class:`RunLogWriter`
does it in a writer process by default; the pipeline only packs each step into a few arrays and
pickles it. The encoder builds JSON from flat lists and encodes the Foxglove messages directly
in protobuf wire format from layouts compiled once from the official descriptors (field numbers
and types are looked up there, never typed in); numbers are filled in with numpy, a whole
message at a time. It does not validate its own messages (the tests do). :func:`open_log`
reads the file once and keeps compact numpy indexes (pose updates, landmark history,
per-frame message locations); :meth:`RunLog.state_at` decompresses at most the chunks holding
that frame's detections and records.
"""

from __future__ import annotations

import bisect
import contextlib
import datetime as _dt
import json
import math
import mmap
import os
import pickle
import re
import struct
import sys
import threading
import time
import warnings
import zlib
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Final

import numpy as np
import zstandard
from mcap.opcode import Opcode
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from bpda_slam.core.types import (
    AssociationRecord,
    Candidate,
    Dataset,
    Decision,
    Detection,
    ExistenceEvent,
    ExistenceStatistics,
    ExistenceUpdate,
    Frame,
    GroundTruthLandmark,
    LandmarkState,
    LandmarkStatus,
    RunSummary,
    SensorModel,
    StepResult,
)

from .scenario import (
    DETECTIONS_TOPIC,
    GT_LANDMARKS_TOPIC,
    GT_POSES_TOPIC,
    METADATA_NAME,
    ScenarioError,
    ScenarioWriter,
    schema_bytes,
)
from .status import RUN_METADATA, SUMMARY_METADATA, Cut, FileStatus

__all__ = [
    "ASSOCIATIONS_TOPIC",
    "CONVERGED_TOPIC",
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_POSE_TOLERANCE",
    "DEFAULT_SNAPSHOT_EVERY",
    "EVENT_SCHEMAS",
    "EXISTENCE_TOPIC",
    "FOXGLOVE_SCHEMAS",
    "JSON_SCHEMAS",
    "LANDMARKS_TOPIC",
    "LOOP_CLOSURES_TOPIC",
    "POSES_TOPIC",
    "RUNLOG_FORMAT_VERSION",
    "RUN_METADATA",
    "SCENE_CONVERGED_TOPIC",
    "SCENE_TOPIC",
    "SUMMARY_METADATA",
    "TF_TOPIC",
    "TIMINGS_TOPIC",
    "TRAJECTORY_CONVERGED_TOPIC",
    "TRAJECTORY_TOPIC",
    "ConvergedResult",
    "ExistenceLog",
    "FrameState",
    "LandmarkSet",
    "RunLog",
    "RunLogError",
    "RunLogWriter",
    "foxglove_schema",
    "open_log",
    "summarize_log",
]

RUNLOG_FORMAT_VERSION: Final = "1"

ASSOCIATIONS_TOPIC: Final = "/bpda/associations"
LANDMARKS_TOPIC: Final = "/bpda/landmarks"
POSES_TOPIC: Final = "/bpda/poses"
TIMINGS_TOPIC: Final = "/bpda/timings"
CONVERGED_TOPIC: Final = "/bpda/converged"
EXISTENCE_TOPIC: Final = "/bpda/existence"
SCENE_TOPIC: Final = "/bpda/scene"
SCENE_CONVERGED_TOPIC: Final = "/bpda/scene_converged"
TF_TOPIC: Final = "/tf"
TRAJECTORY_TOPIC: Final = "/bpda/trajectory"
TRAJECTORY_CONVERGED_TOPIC: Final = "/bpda/trajectory_converged"
LOOP_CLOSURES_TOPIC: Final = "/bpda/loop_closures"

JSON_SCHEMAS: Final[dict[str, str]] = {
    ASSOCIATIONS_TOPIC: "bpda.AssociationRecords",
    LANDMARKS_TOPIC: "bpda.LandmarkUpdates",
    POSES_TOPIC: "bpda.PoseUpdates",
    TIMINGS_TOPIC: "bpda.Timings",
    CONVERGED_TOPIC: "bpda.Converged",
    EXISTENCE_TOPIC: "bpda.Existence",
}
"""The run's JSON channels and their published schema (``datasets/schemas/<name>.json``)."""
EVENT_SCHEMAS: Final[dict[str, str]] = {LOOP_CLOSURES_TOPIC: "bpda.LoopClosures"}
"""JSON channels registered with their first message: only frames with an event have one."""
FOXGLOVE_SCHEMAS: Final[dict[str, str]] = {
    SCENE_TOPIC: "foxglove.SceneUpdate",
    SCENE_CONVERGED_TOPIC: "foxglove.SceneUpdate",
    TF_TOPIC: "foxglove.FrameTransform",
    TRAJECTORY_TOPIC: "foxglove.PosesInFrame",
    TRAJECTORY_CONVERGED_TOPIC: "foxglove.PosesInFrame",
}
"""The protobuf channels and their official Foxglove schema."""

DEFAULT_CHUNK_SIZE: Final = 256 * 1024
"""Uncompressed bytes per chunk: about 7 frames of ``sim:office`` (so a killed run loses at most
those), while the per-chunk records (chunk header, message indexes) stay about 1% of the file
and zstd still sees enough data to compress well (~2.8x)."""
DEFAULT_SNAPSHOT_EVERY: Final = 50
DEFAULT_POSE_TOLERANCE: Final = 1e-2
"""Metres (and rotation-matrix entries, ~radians): past poses that moved less are not re-logged."""


def pose_decimals(pose_tolerance: float) -> tuple[int, int]:
    """Decimals of the translations (metres) and quaternion components written on
    ``/bpda/poses`` when ``pose_tolerance > 0`` (with 0, the full double precision is written):
    a rounding error of at most a fortieth of the tolerance (4 and 6 decimals at 1 cm).
    Together with re-logging a pose once it moved by 0.9 tolerance, a reconstructed pose stays
    within the tolerance. Digits beyond that are incompressible noise: at 7 and 9 decimals
    this channel was 100 MB of a 3,000-frame ``sim:loop`` log."""
    d = max(0, math.ceil(-math.log10(pose_tolerance / 20.0)))
    return d, d + 2


WORLD_FRAME: Final = "world"
BODY_FRAME: Final = "base_link"
SIGMA_SCALE: Final = 3.0
"""Landmark ellipsoids are drawn at this many standard deviations (per-axis size = 2*3*sigma)."""
MIN_ELLIPSOID_SIZE: Final = 1e-3
"""Metres: the smallest drawn axis, so that a very certain landmark stays visible."""
PALETTE: Final[tuple[tuple[float, float, float], ...]] = (
    (0.122, 0.467, 0.706),
    (1.000, 0.498, 0.055),
    (0.173, 0.627, 0.173),
    (0.839, 0.153, 0.157),
    (0.580, 0.404, 0.741),
    (0.549, 0.337, 0.294),
    (0.890, 0.467, 0.761),
    (0.498, 0.498, 0.498),
    (0.737, 0.741, 0.133),
    (0.090, 0.745, 0.812),
)
"""Class colours (matplotlib's tab10), by class index modulo its length."""

_MESSAGE_JSON: Final = "json"
_SCHEMA_JSON: Final = "jsonschema"
_PROTOBUF: Final = "protobuf"
_MAGIC: Final = b"\x89MCAP0\r\n"

_STATUS_CODES: Final = {
    LandmarkStatus.TENTATIVE.value: 0,
    LandmarkStatus.CONFIRMED.value: 1,
    LandmarkStatus.DISCARDED.value: 2,
}
_STATUS_BY_CODE: Final = (
    LandmarkStatus.TENTATIVE,
    LandmarkStatus.CONFIRMED,
    LandmarkStatus.DISCARDED,
)
_REMOVED: Final = 3  # the landmark was removed in that frame


class RunLogError(ValueError):
    """A run log cannot be written or read; the message names the file and what is wrong."""


# --------------------------------------------------------------------------------------------
# Official Foxglove schemas and protobuf wire encoding compiled from them
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _ProtoSchema:
    """An official Foxglove schema: name, encoding and the serialized ``FileDescriptorSet``."""

    name: str
    encoding: str
    data: bytes


@cache
def foxglove_schema(name: str) -> _ProtoSchema:
    """The schema record of ``foxglove.<Type>`` exactly as the ``foxglove-sdk`` package ships it
    (``foxglove.messages.<Type>.get_schema()``): its descriptor bytes go into the log unchanged."""
    import foxglove.messages as fm

    type_name = name.removeprefix("foxglove.")
    cls = getattr(fm, type_name, None)
    if cls is None:
        raise RunLogError(f"foxglove-sdk has no message type {name!r}")
    schema = cls.get_schema()
    return _ProtoSchema(str(schema.name), str(schema.encoding), bytes(schema.data))


@cache
def _descriptor_fields(name: str) -> dict[str, dict[str, tuple[int, int, str]]]:
    """``{message full name: {field name: (number, type, type_name)}}`` from the official
    descriptor of ``name`` (and every message it depends on)."""
    from google.protobuf import descriptor_pb2

    fds = descriptor_pb2.FileDescriptorSet.FromString(foxglove_schema(name).data)
    out: dict[str, dict[str, tuple[int, int, str]]] = {}
    for fd in fds.file:
        for mt in fd.message_type:
            out[f"{fd.package}.{mt.name}"] = {
                f.name: (f.number, f.type, f.type_name.lstrip(".")) for f in mt.field
            }
    return out


# google.protobuf.FieldDescriptorProto.Type values used here
_T_DOUBLE: Final = 1
_T_INT64: Final = 3
_T_INT32: Final = 5
_T_BOOL: Final = 8
_T_STRING: Final = 9
_T_MESSAGE: Final = 11
_T_ENUM: Final = 14


def _varint(value: int) -> bytes:
    if value < 0x80:
        return bytes((value,))
    if value < 0x4000:
        return bytes(((value & 0x7F) | 0x80, value >> 7))
    out = bytearray()
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


class _Proto:
    """Field lookups in one official schema's descriptors (no field number is typed in here)."""

    def __init__(self, schema_name: str) -> None:
        self.schema_name = schema_name
        self.fields = _descriptor_fields(schema_name)

    def field(self, message: str, name: str) -> tuple[int, int, str]:
        try:
            return self.fields[message][name]
        except KeyError as exc:
            raise RunLogError(
                f"the official {self.schema_name} schema has no field {message}.{name}"
            ) from exc

    def key(self, message: str, name: str) -> bytes:
        """The encoded tag of field ``message.name`` (wire type from its descriptor type)."""
        number, kind, _ = self.field(message, name)
        wire = {_T_DOUBLE: 1, _T_INT64: 0, _T_INT32: 0, _T_BOOL: 0, _T_ENUM: 0}.get(kind, 2)
        return _varint((number << 3) | wire)

    def child(self, message: str, name: str) -> str:
        _, kind, type_name = self.field(message, name)
        if kind != _T_MESSAGE:
            raise RunLogError(f"{message}.{name} is not a message field")
        return type_name

    def scalar(self, message: str, name: str, value: float | bool | int | str) -> bytes:
        """One encoded scalar field (type checked against the descriptor)."""
        _, kind, _ = self.field(message, name)
        key = self.key(message, name)
        if kind == _T_DOUBLE:
            return key + struct.pack("<d", float(value))
        if kind in (_T_BOOL, _T_ENUM, _T_INT32, _T_INT64):
            return key + _varint(int(value))
        if kind == _T_STRING:
            raw = str(value).encode()
            return key + _varint(len(raw)) + raw
        raise RunLogError(f"{message}.{name}: unsupported field type {kind}")

    def timestamp(self, message: str, name: str, ns: int) -> bytes:
        """Field ``name`` (a ``google.protobuf.Timestamp``) of ``message`` at ``ns``."""
        ts = self.child(message, name)
        seconds, nanos = divmod(int(ns), 1_000_000_000)
        body = b""
        if seconds:
            body += self.scalar(ts, "seconds", seconds)
        if nanos:
            body += self.scalar(ts, "nanos", nanos)
        return self.key(message, name) + _varint(len(body)) + body


@dataclass(frozen=True)
class _Slot:
    """A double-valued field of a :class:`_FixedBlock` filled per instance."""

    name: str


class _FixedBlock:
    """A protobuf message (or run of fields) whose every field is present with a fixed size:
    constant bytes and double-valued slots. ``n`` instances are made by broadcasting the
    constant template into an ``(n, size)`` byte array and scattering the little-endian
    doubles of an ``(n, len(slots))`` array into their byte positions: one fancy assignment
    and one ``tobytes`` for the whole message, whatever ``n``.

    ``spec`` maps field names of ``message`` to a :class:`_Slot` (a double filled per
    instance), a constant (bool, number or string) or a nested ``spec`` dict (a sub-message,
    itself fixed)."""

    def __init__(self, proto: _Proto, message: str, spec: dict[str, Any], prefix: bytes = b""):
        segments: list[tuple[str, bytes | str]] = []
        if prefix:
            segments.append(("c", prefix))
        segments.extend(self._compile(proto, message, spec))
        template = bytearray()
        offsets: list[int] = []
        self.slots: list[str] = []
        for kind, value in segments:
            if kind == "c":
                assert isinstance(value, bytes)
                template += value
            else:
                assert isinstance(value, str)
                offsets.append(len(template))
                self.slots.append(value)
                template += bytes(8)
        self.size = len(template)
        self._template = np.frombuffer(bytes(template), dtype=np.uint8)
        self._byte_index = (np.asarray(offsets)[:, None] + np.arange(8)).ravel()
        self._struct = struct.Struct(
            "<" + "".join(f"{len(v)}s" if k == "c" else "d" for k, v in segments)
        )
        self._args: list[Any] = [v if k == "c" else 0.0 for k, v in segments]
        self._slot_pos = [i for i, (k, _) in enumerate(segments) if k == "d"]

    @classmethod
    def _compile(
        cls, proto: _Proto, message: str, spec: dict[str, Any]
    ) -> list[tuple[str, bytes | str]]:
        out: list[tuple[str, bytes | str]] = []
        for name, value in spec.items():
            if isinstance(value, dict):
                child = proto.child(message, name)
                inner = cls._compile(proto, child, value)
                length = sum(len(v) if k == "c" else 8 for k, v in inner)  # type: ignore[arg-type]
                out.append(("c", proto.key(message, name) + _varint(length)))
                out.extend(inner)
            elif isinstance(value, _Slot):
                _, kind, _ = proto.field(message, name)
                if kind != _T_DOUBLE:
                    raise RunLogError(f"{message}.{name}: slots must be double fields")
                out.append(("c", proto.key(message, name)))
                out.append(("d", value.name))
            else:
                out.append(("c", proto.scalar(message, name, value)))
        return out

    def pack(self, values: np.ndarray) -> bytes:
        """Instances for the rows of ``values`` ``(n, len(slots))`` (columns in slot order),
        concatenated."""
        v = np.ascontiguousarray(values, dtype="<f8").reshape(-1, len(self.slots))
        out = np.empty((len(v), self.size), dtype=np.uint8)
        out[:] = self._template
        out[:, self._byte_index] = v.view(np.uint8).reshape(len(v), -1)
        return out.tobytes()

    def pack_one(self, values: Sequence[float]) -> bytes:
        """One instance from its slot values in slot order (struct: cheaper for one)."""
        args = list(self._args)
        for pos, v in zip(self._slot_pos, values, strict=True):
            args[pos] = v
        return self._struct.pack(*args)


_POSE_SPEC: Final = {
    "position": {"x": _Slot("px"), "y": _Slot("py"), "z": _Slot("pz")},
    "orientation": {"x": _Slot("qx"), "y": _Slot("qy"), "z": _Slot("qz"), "w": _Slot("qw")},
}
_POSE_SLOTS: Final = ("px", "py", "pz", "qx", "qy", "qz", "qw")


class _FoxgloveEncoder:
    """Encodes the log's Foxglove messages (SceneUpdate, PosesInFrame, FrameTransform) in
    protobuf wire format, with layouts compiled from the official descriptors."""

    def __init__(self) -> None:
        self.scene = _Proto("foxglove.SceneUpdate")
        self.poses = _Proto("foxglove.PosesInFrame")
        self.tf = _Proto("foxglove.FrameTransform")
        s = self.scene
        entity = s.child("foxglove.SceneUpdate", "entities")
        self._entity = entity
        self._deletion = s.child("foxglove.SceneUpdate", "deletions")
        sphere_t = s.child(entity, "spheres")
        text_t = s.child(entity, "texts")
        sphere_spec = {
            "pose": _POSE_SPEC,
            "size": {"x": _Slot("sx"), "y": _Slot("sy"), "z": _Slot("sz")},
            "color": {"r": _Slot("r"), "g": _Slot("g"), "b": _Slot("b"), "a": _Slot("a")},
        }
        sphere_size = _FixedBlock(s, sphere_t, sphere_spec).size
        self.sphere = _FixedBlock(
            s, sphere_t, sphere_spec, prefix=s.key(entity, "spheres") + _varint(sphere_size)
        )
        self.text = _FixedBlock(
            s,
            text_t,
            {
                "pose": {
                    "position": {"x": _Slot("tx"), "y": _Slot("ty"), "z": _Slot("tz")},
                    "orientation": {"w": 1.0},
                },
                "billboard": True,
                "font_size": 14.0,
                "scale_invariant": True,
                "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": _Slot("ta")},
            },
        )
        if self.sphere.slots != [*_POSE_SLOTS, "sx", "sy", "sz", "r", "g", "b", "a"]:
            raise RunLogError(f"unexpected sphere slot order {self.sphere.slots}")
        self._text_key = s.key(entity, "texts")
        self._text_field_key = s.key(text_t, "text")
        self._entity_key = s.key("foxglove.SceneUpdate", "entities")
        self._deletion_key = s.key("foxglove.SceneUpdate", "deletions")
        self._entity_frame = s.scalar(entity, "frame_id", WORLD_FRAME)
        self._id_key = s.key(entity, "id")
        self._deletion_id_key = s.key(self._deletion, "id")
        p = self.poses
        pose_t = p.child("foxglove.PosesInFrame", "poses")
        pose_body = _FixedBlock(p, pose_t, _POSE_SPEC)
        self.pose = _FixedBlock(
            p,
            pose_t,
            _POSE_SPEC,
            prefix=p.key("foxglove.PosesInFrame", "poses") + _varint(pose_body.size),
        )
        self._poses_frame = p.scalar("foxglove.PosesInFrame", "frame_id", WORLD_FRAME)
        t = self.tf
        self.transform = _FixedBlock(
            t,
            "foxglove.FrameTransform",
            {
                "parent_frame_id": WORLD_FRAME,
                "child_frame_id": BODY_FRAME,
                "translation": {"x": _Slot("px"), "y": _Slot("py"), "z": _Slot("pz")},
                "rotation": _POSE_SPEC["orientation"],
            },
        )

    # -- messages ---------------------------------------------------------------------------

    def entity_keys(self, landmark: int, text: str) -> tuple[bytes, bytes, bytes]:
        """The per-landmark constant parts of its entity: the ``id`` field, the head of the
        ``texts`` field and the encoded ``text`` (cached by the writer)."""
        eid = f"landmark/{landmark}".encode()
        raw = text.encode()
        label = self._text_field_key + _varint(len(raw)) + raw
        text_head = self._text_key + _varint(self.text.size + len(label))
        return self._id_key + _varint(len(eid)) + eid, text_head, label

    def scene_update(
        self,
        ns: int,
        keys: Sequence[tuple[bytes, bytes, bytes]],
        spheres: np.ndarray,
        texts: np.ndarray,
        removed: Sequence[int] = (),
    ) -> bytes:
        """A ``foxglove.SceneUpdate``: one entity (ellipsoid + label) per row and one deletion
        per removed id. ``keys[i]`` comes from :meth:`entity_keys`; ``spheres`` ``(n, 14)``
        holds position, orientation xyzw, size, rgba; ``texts`` ``(n, 4)`` the label position
        and opacity."""
        parts: list[bytes] = []
        if removed:
            ts = self.scene.timestamp(self._deletion, "timestamp", ns)
            for j in removed:
                eid = f"landmark/{int(j)}".encode()
                body = ts + self._deletion_id_key + _varint(len(eid)) + eid
                parts.append(self._deletion_key + _varint(len(body)) + body)
        n = len(keys)
        if n:
            head = self.scene.timestamp(self._entity, "timestamp", ns) + self._entity_frame
            sphere_rows = self.sphere.pack(spheres)
            text_rows = self.text.pack(texts)
            ss, ts_ = self.sphere.size, self.text.size
            fixed = len(head) + ss + ts_
            entity_key = self._entity_key
            join = b"".join
            for i, (idf, text_head, label) in enumerate(keys):
                length = fixed + len(idf) + len(text_head) + len(label)
                parts.append(
                    join(
                        (
                            entity_key,
                            _varint(length),
                            head,
                            idf,
                            sphere_rows[i * ss : (i + 1) * ss],
                            text_head,
                            text_rows[i * ts_ : (i + 1) * ts_],
                            label,
                        )
                    )
                )
        return b"".join(parts)

    def poses_in_frame(self, ns: int, pose7: np.ndarray) -> bytes:
        """A ``foxglove.PosesInFrame`` in the world frame; ``pose7`` rows are
        ``[px, py, pz, qx, qy, qz, qw]``."""
        head = self.poses.timestamp("foxglove.PosesInFrame", "timestamp", ns) + self._poses_frame
        return head + self.pose.pack(pose7) if len(pose7) else head

    def frame_transform(self, ns: int, pose7: Sequence[float]) -> bytes:
        """A ``foxglove.FrameTransform`` world -> base_link."""
        head = self.tf.timestamp("foxglove.FrameTransform", "timestamp", ns)
        return head + self.transform.pack_one(pose7)


@cache
def _encoder() -> _FoxgloveEncoder:
    return _FoxgloveEncoder()


# --------------------------------------------------------------------------------------------
# Geometry (vectorised)
# --------------------------------------------------------------------------------------------


def _quat_one(R: list[list[float]]) -> tuple[float, float, float, float]:
    """``[qx, qy, qz, qw]`` (``qw >= 0``) of one rotation given as nested lists (Shepperd's
    method in pure Python: cheaper than numpy's per-call cost for a handful of rotations)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    trace = r00 + r11 + r22
    if trace >= r00 and trace >= r11 and trace >= r22:
        s = 2.0 * math.sqrt(max(1.0 + trace, 1e-300))
        x, y, z, w = (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 1e-300))
        x, y, z, w = 0.25 * s, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s
    elif r11 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 1e-300))
        x, y, z, w = (r01 + r10) / s, 0.25 * s, (r12 + r21) / s, (r02 - r20) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 1e-300))
        x, y, z, w = (r02 + r20) / s, (r12 + r21) / s, 0.25 * s, (r10 - r01) / s
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0:
        norm = -norm
    return x / norm, y / norm, z / norm, w / norm


_SMALL_BATCH: Final = 48
"""Below this many rotations the pure-Python quaternion is faster than the numpy one."""


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(n, 4)`` ``[qx, qy, qz, qw]`` with ``qw >= 0`` of rotations
    ``(n, 3, 3)`` (Shepperd's method, branch chosen per row)."""
    R = R.reshape(-1, 3, 3)
    if len(R) < _SMALL_BATCH:
        return np.array([_quat_one(m) for m in R.tolist()], dtype=float).reshape(-1, 4)
    m00, m01, m02 = R[:, 0, 0], R[:, 0, 1], R[:, 0, 2]
    m10, m11, m12 = R[:, 1, 0], R[:, 1, 1], R[:, 1, 2]
    m20, m21, m22 = R[:, 2, 0], R[:, 2, 1], R[:, 2, 2]
    t = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        axis=1,
    )
    k = np.argmax(t, axis=1)
    s = 2.0 * np.sqrt(np.maximum(t[np.arange(len(k)), k], 1e-300))
    a, b, c = m21 - m12, m02 - m20, m10 - m01
    d, e, f = m01 + m10, m02 + m20, m12 + m21
    cand = np.stack(
        [
            np.stack([a, b, c, 0.25 * s * s], axis=1),  # w largest: (x, y, z, w) * s
            np.stack([0.25 * s * s, d, e, a], axis=1),
            np.stack([d, 0.25 * s * s, f, b], axis=1),
            np.stack([e, f, 0.25 * s * s, c], axis=1),
        ]
    )
    q = cand[k, np.arange(len(k))] / s[:, None]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q


def _pose7(T: np.ndarray) -> np.ndarray:
    """``(n, 7)`` rows ``[px, py, pz, qx, qy, qz, qw]`` of poses ``(n, 4, 4)``."""
    T = T.reshape(-1, 4, 4)
    out = np.empty((len(T), 7))
    out[:, :3] = T[:, :3, 3]
    out[:, 3:] = _quat_xyzw(T[:, :3, :3])
    return out


def _T_from_pose7(p: np.ndarray) -> np.ndarray:
    """Poses ``(n, 4, 4)`` from rows ``[px, py, pz, qx, qy, qz, qw]`` (quaternions normalised)."""
    p = np.asarray(p, dtype=float).reshape(-1, 7)
    q = p[:, 3:] / np.linalg.norm(p[:, 3:], axis=1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    T = np.zeros((len(p), 4, 4))
    T[:, 0, 0] = 1 - 2 * (y * y + z * z)
    T[:, 0, 1] = 2 * (x * y - z * w)
    T[:, 0, 2] = 2 * (x * z + y * w)
    T[:, 1, 0] = 2 * (x * y + z * w)
    T[:, 1, 1] = 1 - 2 * (x * x + z * z)
    T[:, 1, 2] = 2 * (y * z - x * w)
    T[:, 2, 0] = 2 * (x * z - y * w)
    T[:, 2, 1] = 2 * (y * z + x * w)
    T[:, 2, 2] = 1 - 2 * (x * x + y * y)
    T[:, :3, 3] = p[:, :3]
    T[:, 3, 3] = 1.0
    return T


def _ellipsoids(covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis sizes ``(n, 3)`` (diameters of the ``SIGMA_SCALE``-sigma ellipsoid) and
    orientations ``(n, 4)`` xyzw (the rotation's columns are the covariance's eigenvectors,
    made right-handed) of covariances ``(n, 3, 3)``."""
    w, V = np.linalg.eigh(covs)
    size = np.maximum(2.0 * SIGMA_SCALE * np.sqrt(np.maximum(w, 0.0)), MIN_ELLIPSOID_SIZE)
    if len(V) >= _SMALL_BATCH:
        V[np.linalg.det(V) < 0, :, 2] *= -1.0
        return size, _quat_xyzw(V)
    quats = []
    for (a, b, c), (d, e, f), (g, h, i) in V.tolist():
        if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0:
            c, f, i = -c, -f, -i
        quats.append(_quat_one([[a, b, c], [d, e, f], [g, h, i]]))
    return size, np.array(quats, dtype=float).reshape(-1, 4)


# --------------------------------------------------------------------------------------------
# JSON messages
# --------------------------------------------------------------------------------------------


_JSON: Final = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def _dumps(msg: dict[str, Any]) -> bytes:
    """Compact JSON; a non-finite number anywhere becomes ``null`` (JSON has no NaN)."""
    try:
        return _JSON.encode(msg).encode()
    except ValueError:
        return _JSON.encode(jsonable(msg)).encode()


def jsonable(value: Any) -> Any:
    """``value`` with numpy types made plain and non-finite floats replaced by ``None`` (JSON
    has no NaN); used by every JSON writer of the package."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


def _g7(x: float) -> float:
    """``x`` to 7 significant digits (float32 precision): what the estimator-output channels
    store. Full float64 digits are incompressible noise that made a 3,000-frame log 73 MB."""
    return float(f"{x:.7g}") if math.isfinite(x) else x


def _g7s(values: Iterable[float]) -> list[float]:
    return [float(f"{x:.7g}") if math.isfinite(x) else x for x in values]


def _records_json(frame: int, stamp: float, records: Sequence[AssociationRecord]) -> bytes:
    """The ``bpda.AssociationRecords`` message of one frame (every field of every record)."""
    out = []
    for r in records:
        cands = [
            {
                "landmark": None if c.landmark is None else int(c.landmark),
                "d2": None if c.landmark is None else _g7(c.d2),
                "prior": _g7(c.prior),
                "log_geometric": _g7(c.log_geometric),
                "log_semantic": _g7(c.log_semantic),
                "posterior": _g7(c.posterior),
                "tempered_posterior": _g7(c.tempered_posterior),
            }
            for c in r.candidates
        ]
        out.append(
            {
                "index": int(r.index),
                "decision": r.decision.value,
                "landmark": None if r.landmark is None else int(r.landmark),
                "candidates": cands,
                "entropy": _g7(r.entropy),
                "ambiguous": bool(r.ambiguous),
                "tempered": bool(r.tempered),
                "alpha_t": _g7(r.alpha_t),
                "position_world": _g7s(r.position_world.tolist()),
                "gt_landmark": None if r.gt_landmark is None else int(r.gt_landmark),
                "has_gt": bool(r.has_gt),
            }
        )
    return _dumps({"frame": frame, "stamp": stamp, "records": out})


def _existence_json(
    frame: int, stamp: float, updates: Sequence[ExistenceUpdate], st: ExistenceStatistics
) -> bytes:
    """A ``/bpda/existence`` message (schema ``bpda.Existence``)."""
    rows = []
    for u in updates:
        row: dict[str, Any] = {
            "landmark": int(u.landmark),
            "event": u.event.value,
            "delta": _g7(float(u.delta)),
            "log_odds": _g7(float(u.log_odds)),
            "weight": _g7(float(u.weight)),
            "status": u.status.value,
        }
        if u.merged_from is not None:
            row["merged_from"] = int(u.merged_from)
        rows.append(row)
    return _dumps(
        {
            "frame": frame,
            "stamp": stamp,
            "p_detect": float(st.p_detect),
            "p_detect_by_class": _g7s(np.asarray(st.p_detect_by_class, dtype=float).tolist()),
            "clutter_per_frame": float(st.clutter_per_frame),
            "births_per_frame": float(st.births_per_frame),
            "birth_log_odds": float(st.birth_log_odds),
            "updates": rows,
        }
    )


def _existence_of(frame: int, msg: dict[str, Any]) -> ExistenceLog:
    """The inverse of :func:`_existence_json`."""
    st = ExistenceStatistics(
        float(msg["p_detect"]),
        np.asarray(msg["p_detect_by_class"], dtype=float),
        float(msg["clutter_per_frame"]),
        float(msg["births_per_frame"]),
        float(msg["birth_log_odds"]),
    )
    updates = tuple(
        ExistenceUpdate(
            frame,
            int(u["landmark"]),
            ExistenceEvent(u["event"]),
            float(u["delta"]),
            float(u["log_odds"]),
            float(u["weight"]),
            LandmarkStatus(u["status"]),
            u.get("merged_from"),
        )
        for u in msg["updates"]
    )
    return ExistenceLog(updates, st)


def _landmark_rows(states: Sequence[LandmarkState]) -> list[dict[str, Any]]:
    """JSON objects of landmark states."""
    return [
        {
            "id": int(s.id),
            "mean": _g7s(s.mean.tolist()),
            "covariance": _g7s(s.covariance.ravel().tolist()),
            "class_counts": _g7s(s.class_counts.tolist()),
            "count": _g7(float(s.count)),
            "status": s.status.value,
            "created_frame": int(s.created_frame),
            "last_seen_frame": int(s.last_seen_frame),
        }
        for s in states
    ]


def _ranges(values: np.ndarray) -> list[list[int]]:
    """Sorted integers as half-open ``[start, stop)`` runs."""
    v = np.asarray(values, dtype=np.int64)
    if len(v) == 0:
        return []
    breaks = np.flatnonzero(np.diff(v) != 1) + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [len(v)]])
    return [[int(v[a]), int(v[b - 1]) + 1] for a, b in zip(starts, stops, strict=True)]


def _from_ranges(ranges: Iterable[Sequence[int]]) -> np.ndarray:
    parts = [np.arange(int(a), int(b), dtype=np.int64) for a, b in ranges]
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def _software_version() -> str:
    try:
        from importlib.metadata import version

        return version("bpda-slam")
    except Exception:  # pragma: no cover - not installed
        return "unknown"


class _RawFile:
    """An unbuffered binary output for the MCAP writer: every write reaches the operating
    system at once, so a chunk is on disk (in the page cache) as soon as it is finished and a
    SIGKILL loses only the chunk still being built. (A ``RawIOBase`` would be wrapped in a
    ``BufferedWriter`` by mcap; this class is not one.)"""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


class _LogEncoder:
    """Turns the pipeline's events into the run log's records and writes them (DESIGN.md §6
    "Run log"; the format is ``docs/runlog.md``). :class:`RunLogWriter` drives it, in a writer
    process or in the caller's; it gets each step's input frame with the step.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        snapshot_every: int = DEFAULT_SNAPSHOT_EVERY,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        pose_tolerance: float = DEFAULT_POSE_TOLERANCE,
        compression: CompressionType = CompressionType.ZSTD,
    ) -> None:
        _check_params(snapshot_every, chunk_size, pose_tolerance)
        self.path = Path(path)
        self.snapshot_every = int(snapshot_every)
        self.chunk_size = int(chunk_size)
        self.pose_tolerance = float(pose_tolerance)
        try:
            self._file = _RawFile(self.path)
        except OSError as exc:
            raise RunLogError(f"{self.path}: cannot create run log: {exc.strerror}") from exc
        self._mcap = McapWriter(self._file, chunk_size=self.chunk_size, compression=compression)
        self._mcap.start(profile="", library=f"bpda-slam/{_software_version()} run log")
        self._enc = _encoder()
        self._scenario: ScenarioWriter | None = None
        self._channels: dict[str, int] = {}
        self._class_names: tuple[str, ...] = ()
        self._labels: dict[tuple[int, int, bool], tuple[bytes, bytes, bytes]] = {}
        self._palette = np.asarray(PALETTE, dtype=float)
        # exact trajectory as the estimator holds it, and the values last logged (the reader's)
        self._exact = np.zeros((0, 4, 4))
        self._logged = np.zeros((0, 4, 4))
        self._known = np.zeros(0, dtype=bool)
        self._n_frames = 0
        self._last_frame = -1
        self._last_stamp = 0.0
        self._last_snapshot = -1
        self._counts = {
            "frames": 0,
            "detections": 0,
            "ambiguous": 0,
            "tempered": 0,
            "births": 0,
            "existing": 0,
            "rejected_decisions": 0,
            "skipped_decisions": 0,
            "removed": 0,
            "rejected_later": 0,
            "pose_updates": 0,
        }
        self._summary: dict[str, Any] | None = None
        self._wrote_summary = False
        self._closed = False
        self.step_seconds = 0.0
        """Seconds spent encoding and writing the frames."""
        self.caller_ms_per_frame: float | None = None
        """What logging cost the estimator's process per frame (set by the driver)."""

    @property
    def mean_step_ms(self) -> float:
        return 1e3 * self.step_seconds / max(self._n_frames, 1)

    # -- channels -------------------------------------------------------------------------

    def _register(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        if topic in JSON_SCHEMAS or topic in EVENT_SCHEMAS:
            name = JSON_SCHEMAS.get(topic) or EVENT_SCHEMAS[topic]
            sid = self._mcap.register_schema(name, _SCHEMA_JSON, schema_bytes(name))
            cid = self._mcap.register_channel(topic, _MESSAGE_JSON, sid)
        else:
            fs = foxglove_schema(FOXGLOVE_SCHEMAS[topic])
            sid = self._mcap.register_schema(fs.name, fs.encoding, fs.data)
            cid = self._mcap.register_channel(topic, _PROTOBUF, sid)
        self._channels[topic] = cid
        return cid

    def _add(self, topic: str, data: bytes, ns: int, sequence: int) -> None:
        self._mcap.add_message(
            self._channels[topic], log_time=ns, data=data, publish_time=ns, sequence=sequence
        )

    # -- sink protocol --------------------------------------------------------------------

    def on_start(self, dataset: _DatasetInfo, config: dict) -> None:
        """Metadata ``bpda.run``, the scenario header and the ground-truth landmarks."""
        self._check_open()
        if self._scenario is not None:
            raise RunLogError(f"{self.path}: on_start called twice")
        self._class_names = tuple(dataset.class_names)
        try:
            self._scenario = ScenarioWriter(
                self._mcap,
                self._class_names,
                sensor=dataset.sensor,
                description=dataset.description or None,
                ground_truth_poses=dataset.first_has_gt,
            )
        except ScenarioError as exc:
            raise RunLogError(f"{self.path}: {exc}") from exc
        strategy = config.get("strategy", "")
        self._mcap.add_metadata(
            RUN_METADATA,
            {
                "format_version": RUNLOG_FORMAT_VERSION,
                "config": json.dumps(jsonable(config)),
                "strategy": str(strategy),
                "dataset": dataset.name,
                "frames_in_dataset": str(dataset.length),
                "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                "software_version": _software_version(),
                "snapshot_every": str(self.snapshot_every),
                "pose_tolerance": repr(self.pose_tolerance),
                "sigma_scale": repr(SIGMA_SCALE),
            },
        )
        for topic in (*JSON_SCHEMAS, *FOXGLOVE_SCHEMAS):
            self._register(topic)
        if dataset.ground_truth_landmarks is not None:
            self._scenario.write_ground_truth_landmarks(dataset.ground_truth_landmarks)

    def on_step(self, result: StepResult, frame: Frame) -> None:
        """Everything about one frame: its input ``frame`` and what the estimator reported
        (records, landmarks, poses, Foxglove views)."""
        t0 = time.perf_counter()
        self._check_open()
        if self._scenario is None:
            raise RunLogError(f"{self.path}: on_step before on_start")
        t = int(result.frame)
        ns = round(float(result.stamp) * 1e9)
        try:
            self._scenario.write_frame(frame)
        except ScenarioError as exc:
            raise RunLogError(
                f"{self.path}: frame {t}: the run log's input channels need frames 0, 1, 2, ... "
                f"in order ({exc.problem})"
            ) from exc
        stamp = float(result.stamp)
        self._count_records(result.associations)
        self._add(ASSOCIATIONS_TOPIC, _records_json(t, stamp, result.associations), ns, t)
        changed = result.landmarks_changed
        removed = [int(j) for j in result.landmarks_removed]
        self._add(
            LANDMARKS_TOPIC,
            _dumps(
                {
                    "frame": t,
                    "stamp": stamp,
                    "changed": _landmark_rows(changed),
                    "removed": removed,
                }
            ),
            ns,
            t,
        )
        self._counts["removed"] += len(removed)
        self._add(SCENE_TOPIC, self._scene(ns, changed, removed), ns, t)
        self._poses(t, stamp, ns, result)
        T = np.asarray(result.T_world_body, dtype=float).tolist()
        cur = [T[0][3], T[1][3], T[2][3], *_quat_one([row[:3] for row in T[:3]])]
        self._add(TF_TOPIC, self._enc.frame_transform(ns, cur), ns, t)
        if t % self.snapshot_every == 0:
            self._snapshot(t, ns)
        self._counts["rejected_later"] += len(result.rejected)
        if result.sensor_statistics is not None:
            self._add(
                EXISTENCE_TOPIC,
                _existence_json(t, stamp, result.existence, result.sensor_statistics),
                ns,
                t,
            )
        if result.loop_closures:  # docs/loop-closure.md "Records"
            self._register(LOOP_CLOSURES_TOPIC)
            self._add(
                LOOP_CLOSURES_TOPIC,
                _dumps(
                    {
                        "frame": t,
                        "stamp": stamp,
                        "records": [jsonable(r) for r in result.loop_closures],
                    }
                ),
                ns,
                t,
            )
        self._add(
            TIMINGS_TOPIC,
            _dumps(
                {
                    "frame": t,
                    "stamp": stamp,
                    "frontend_ms": float(result.timings.frontend_ms),
                    "backend_ms": float(result.timings.backend_ms),
                    "skipped": int(result.skipped_detections),
                    "recoveries": int(result.backend_recoveries),
                    "rejected": [[int(f), int(i)] for f, i in result.rejected],
                }
            ),
            ns,
            t,
        )
        self._n_frames += 1
        self._counts["frames"] = self._n_frames
        self._last_frame = t
        self._last_stamp = stamp
        self.step_seconds += time.perf_counter() - t0

    def _count_records(self, records: Sequence[AssociationRecord]) -> None:
        c = self._counts
        c["detections"] += len(records)
        for r in records:
            if r.ambiguous:
                c["ambiguous"] += 1
            if r.tempered:
                c["tempered"] += 1
            d = r.decision
            if d is Decision.NEW:
                c["births"] += 1
            elif d is Decision.EXISTING:
                c["existing"] += 1
            elif d is Decision.REJECTED:
                c["rejected_decisions"] += 1
            else:
                c["skipped_decisions"] += 1

    def _scene(self, ns: int, states: Sequence[LandmarkState], removed: Sequence[int]) -> bytes:
        """``foxglove.SceneUpdate`` of the changed landmarks: ellipsoid (3-sigma axes along the
        covariance's eigenvectors), colour of the dominant class, opacity from the class
        confidence (tentative ones dimmer), and a label "<class> <id>"."""
        n = len(states)
        if n == 0:
            return self._enc.scene_update(ns, (), np.zeros((0, 14)), np.zeros((0, 4)), removed)
        means = np.array([s.mean for s in states], dtype=float)
        counts = np.array([s.class_counts for s in states], dtype=float)
        size, quat = _ellipsoids(np.array([s.covariance for s in states], dtype=float))
        tentative = [s.status is not LandmarkStatus.CONFIRMED for s in states]
        dom = np.argmax(counts, axis=1)
        K = counts.shape[1]
        pmax = counts.max(axis=1) / np.maximum(counts.sum(axis=1), 1e-300)
        conf = np.clip((pmax - 1.0 / K) / max(1.0 - 1.0 / K, 1e-9), 0.0, 1.0)
        tent = np.array(tentative)
        spheres = np.empty((n, 14))
        spheres[:, 0:3] = means
        spheres[:, 3:7] = quat
        spheres[:, 7:10] = size
        spheres[:, 10:13] = self._palette[dom % len(PALETTE)]
        spheres[:, 13] = np.where(tent, 0.12 + 0.18 * conf, 0.35 + 0.5 * conf)
        texts = np.empty((n, 4))
        texts[:, 0:2] = means[:, 0:2]
        texts[:, 2] = means[:, 2] + 0.5 * size.max(axis=1) + 0.1
        texts[:, 3] = np.where(tent, 0.45, 1.0)
        keys = []
        names, cache = self._class_names, self._labels
        for s, k, t in zip(states, dom.tolist(), tentative, strict=True):
            key = (s.id, k, t)
            parts = cache.get(key)
            if parts is None:
                name = names[k] if k < len(names) else f"class {k}"
                label = f"{name} {s.id}" + (" (tentative)" if t else "")
                parts = cache[key] = self._enc.entity_keys(int(s.id), label)
            keys.append(parts)
        return self._enc.scene_update(ns, keys, spheres, texts, removed)

    def _grow(self, n: int) -> None:
        if n <= len(self._known):
            return
        cap = max(n, 2 * len(self._known), 64)
        for name in ("_exact", "_logged"):
            old = getattr(self, name)
            new = np.zeros((cap, 4, 4))
            new[: len(old)] = old
            setattr(self, name, new)
        known = np.zeros(cap, dtype=bool)
        known[: len(self._known)] = self._known
        self._known = known

    def _poses(self, t: int, stamp: float, ns: int, result: StepResult) -> None:
        """``/bpda/poses``: the changed poses that moved by more than ``pose_tolerance`` since
        they were last logged, and always the current frame's."""
        frames = np.asarray(result.changed_frames, dtype=np.int64).reshape(-1)
        poses = np.asarray(result.changed_poses, dtype=float).reshape(-1, 4, 4)
        if len(frames):
            if frames.min() < 0:
                raise RunLogError(f"{self.path}: frame {t}: negative frame in changed_frames")
            self._grow(int(frames.max()) + 1)
        self._exact[frames] = poses
        fresh = ~self._known[frames]
        if self.pose_tolerance > 0 and len(frames):
            moved = np.abs(poses - self._logged[frames]).reshape(len(frames), 16).max(axis=1)
            keep = fresh | (moved > 0.9 * self.pose_tolerance) | (frames == t)
        else:
            keep = np.ones(len(frames), dtype=bool)
        kf, kp = frames[keep], poses[keep]
        self._logged[kf] = kp
        self._known[kf] = True
        self._counts["pose_updates"] += len(kf)
        p7 = _pose7(kp)
        if self.pose_tolerance > 0:  # shorter numbers; below a fortieth of the tolerance
            d_t, d_q = pose_decimals(self.pose_tolerance)
            p7[:, :3] = np.round(p7[:, :3], d_t)
            p7[:, 3:] = np.round(p7[:, 3:], d_q)
        msg = {"frame": t, "stamp": stamp, "frames": kf.tolist(), "poses": p7.tolist()}
        self._add(POSES_TOPIC, _dumps(msg), ns, t)

    def _snapshot(self, t: int, ns: int) -> None:
        """``/bpda/trajectory``: the whole trajectory as the estimator holds it now (pose ``k``
        is frame ``k``: the frames are consecutive from 0, as the scenario channels require)."""
        n = int(np.flatnonzero(self._known)[-1]) + 1 if self._known.any() else 0
        data = self._enc.poses_in_frame(ns, _pose7(self._exact[:n]) if n else np.zeros((0, 7)))
        self._add(TRAJECTORY_TOPIC, data, ns, t)
        self._last_snapshot = t

    def on_finish(self, summary: RunSummary) -> None:
        """The last snapshot, then the converged trajectory and final landmarks."""
        self._check_open()
        ns = round(self._last_stamp * 1e9)
        t = max(self._last_frame, 0)
        if self._n_frames and self._last_snapshot != t:
            self._snapshot(t, ns)
        frames = np.asarray(summary.frames, dtype=np.int64)
        traj = np.asarray(summary.trajectory, dtype=float).reshape(-1, 4, 4)
        order = np.argsort(frames, kind="stable")
        frames, traj = frames[order], traj[order]
        self._add(TRAJECTORY_CONVERGED_TOPIC, self._enc.poses_in_frame(ns, _pose7(traj)), ns, t)
        landmarks = tuple(summary.landmarks)
        self._add(SCENE_CONVERGED_TOPIC, self._scene(ns, landmarks, ()), ns, t)
        self._add(
            CONVERGED_TOPIC,
            _dumps(
                {
                    "frame": t,
                    "stamp": self._last_stamp,
                    "frames": _ranges(frames),
                    "landmarks": _landmark_rows(landmarks),
                    "associations": [
                        [int(f), int(i), -1 if j is None else int(j)]
                        for f, i, j in summary.associations
                    ],
                }
            ),
            ns,
            t,
        )
        counts = dict(self._counts)
        counts["landmarks_final"] = len(landmarks)
        counts["skipped_detections"] = int(summary.skipped_detections)
        counts["backend_recoveries"] = int(summary.backend_recoveries)
        self._summary = {
            "counts": counts,
            "estimator_counts": jsonable(summary.extra.get("counts", {})),
            "existence": jsonable(summary.extra.get("existence")),
            "runtime_s": float(summary.runtime_s),
            "strategy": str(summary.extra.get("strategy", "")),
        }
        self._mcap.flush()  # the run's data is on disk before the summary that vouches for it

    def write_metrics(self, metrics: dict[str, Any]) -> None:
        """Write ``bpda.summary`` with the run's metrics (DESIGN.md §5) and counts; called by
        the app after ``on_finish`` and before :meth:`close`."""
        self._check_open()
        if self._summary is None:
            raise RunLogError(f"{self.path}: write_metrics before on_finish")
        self._write_summary(metrics)

    def _write_summary(self, metrics: dict[str, Any] | None) -> None:
        if self._wrote_summary:
            raise RunLogError(f"{self.path}: bpda.summary was already written")
        assert self._summary is not None
        self._mcap.add_metadata(
            SUMMARY_METADATA,
            {
                "metrics": json.dumps(None if metrics is None else jsonable(metrics)),
                "counts": json.dumps(self._summary["counts"]),
                "estimator_counts": json.dumps(self._summary["estimator_counts"]),
                "existence": json.dumps(self._summary["existence"]),
                "runtime_s": repr(self._summary["runtime_s"]),
                "writer_ms_per_frame": repr(self.mean_step_ms),
                "caller_ms_per_frame": json.dumps(self.caller_ms_per_frame),
                "finished": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            },
        )
        self._wrote_summary = True

    def close(self) -> None:
        """Finish the MCAP file (summary section, footer); idempotent. After ``on_finish``
        without :meth:`write_metrics`, ``bpda.summary`` is written with ``metrics`` null."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._summary is not None and not self._wrote_summary:
                self._write_summary(None)
            if self._scenario is not None:
                self._scenario.close()  # does not finish the writer it was given
            self._mcap.finish()
        finally:
            self._file.close()

    def _check_open(self) -> None:
        if self._closed:
            raise RunLogError(f"{self.path}: the run log is closed")


WRITER_SCRIPT: Final = "from bpda_slam.datasets.runlog import _writer_main; _writer_main()"
"""What the writer process runs (a fresh interpreter: no fork of the caller's threads, no
re-import of its ``__main__``)."""
MAX_BACKLOG: Final = 16
"""Steps that may wait for the writer process before the pipeline waits for it."""
_LENGTH: Final = struct.Struct("<Q")


def _check_params(snapshot_every: int, chunk_size: int, pose_tolerance: float) -> None:
    if snapshot_every < 1:
        raise RunLogError(f"snapshot_every must be >= 1, got {snapshot_every}")
    if chunk_size < 1024:
        raise RunLogError(f"chunk_size must be >= 1024 bytes, got {chunk_size}")
    if not pose_tolerance >= 0:
        raise RunLogError(f"pose_tolerance must be >= 0, got {pose_tolerance}")


@dataclass(frozen=True)
class _DatasetInfo:
    """What the log needs of a data set besides its frames (sent to the writer process)."""

    name: str
    class_names: tuple[str, ...]
    sensor: SensorModel | None
    description: str
    ground_truth_landmarks: tuple[GroundTruthLandmark, ...] | None
    length: int
    first_has_gt: bool

    @classmethod
    def of(cls, dataset: Dataset) -> _DatasetInfo:
        n = len(dataset)
        return cls(
            name=str(getattr(dataset, "name", "")),
            class_names=tuple(dataset.class_names),
            sensor=dataset.sensor,
            description=str(getattr(dataset, "description", "") or ""),
            ground_truth_landmarks=dataset.ground_truth_landmarks,
            length=n,
            first_has_gt=n > 0 and dataset[0].T_world_body_gt is not None,
        )


class _WriterProcess:
    """The encoder in a child interpreter fed through its stdin with length-prefixed pickled
    commands, written synchronously: the pipeline pickles and writes into the pipe, and only
    waits when the pipe is full (the child is behind). When the caller dies (even by SIGKILL)
    the child reads what is in the pipe, sees the end of its input and finishes the file with
    every step it was handed. :data:`MAX_BACKLOG` bounds, in the tests, how many steps the
    child may hold unwritten when both processes are killed."""

    def __init__(self, path: Path, params: dict[str, Any]) -> None:
        import subprocess
        import tempfile

        self.path = path
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 - closed in close()
        self._proc = subprocess.Popen(
            [sys.executable, "-c", WRITER_SCRIPT],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
        )
        self.pid = self._proc.pid
        assert self._proc.stdin is not None
        self._write(self._proc.stdin, pickle.dumps((str(path), params)))
        self._broken: BaseException | None = None
        self._ready = False

    @staticmethod
    def _write(stream: IO[bytes], data: bytes) -> None:
        stream.write(_LENGTH.pack(len(data)))
        stream.write(data)
        stream.flush()

    def _failure(self) -> RunLogError:
        self._stderr.seek(0)
        text = self._stderr.read().decode(errors="replace").strip()
        last = text.splitlines()[-1] if text else f"exit status {self._proc.poll()}"
        return RunLogError(f"{self.path}: the run-log writer process failed: {last}")

    def wait_ready(self) -> None:
        """Block until the child has imported its modules and created the file."""
        if self._ready:
            return
        assert self._proc.stdout is not None
        if self._proc.stdout.read(1) != b"R":
            self._proc.wait()
            raise self._failure()
        self._ready = True

    def send(self, command: tuple[Any, ...]) -> None:
        if self._broken is not None or self._proc.poll() is not None:
            raise self._failure()
        # written synchronously: once send() returns the step is in the pipe, so the writer
        # process still gets it if this process is killed (a full pipe is the backpressure)
        assert self._proc.stdin is not None
        try:
            self._write(self._proc.stdin, pickle.dumps(command, protocol=pickle.HIGHEST_PROTOCOL))
        except OSError as exc:
            self._broken = exc
            raise self._failure() from exc

    def close(self, timeout: float = 600.0) -> None:
        """Send the end of input and wait until the child has finished the file."""
        if self._proc.stdin is not None:
            with contextlib.suppress(OSError):
                self._proc.stdin.close()
        try:
            status = self._proc.wait(timeout=timeout)
        except Exception:
            self._proc.kill()
            self._proc.wait()
            raise
        finally:
            if self._proc.stdout is not None:
                self._proc.stdout.close()
        try:
            if status != 0:
                raise self._failure()
        finally:
            self._stderr.close()


_DECISIONS: Final = tuple(Decision)
_DECISION_CODE: Final = {d: k for k, d in enumerate(_DECISIONS)}
_LM_STATUS: Final = tuple(LandmarkStatus)
_LM_STATUS_CODE: Final = {st: k for k, st in enumerate(_LM_STATUS)}


def _pack_step(r: StepResult, f: Frame) -> tuple[Any, ...]:
    """A step and its input frame as plain tuples and stacked arrays: pickling this costs a
    fraction of pickling the objects (no per-object reduce, no enum look-ups)."""
    recs = r.associations
    lms = r.landmarks_changed
    dets = f.detections
    return (
        r.frame,
        r.stamp,
        r.T_world_body,
        [
            (
                a.index,
                _DECISION_CODE[a.decision],
                a.landmark,
                a.entropy,
                a.ambiguous,
                a.tempered,
                a.alpha_t,
                a.gt_landmark,
                a.has_gt,
                len(a.candidates),
            )
            for a in recs
        ],
        np.array([a.position_world for a in recs], dtype=float).reshape(-1, 3),
        [
            (
                c.landmark,
                c.d2,
                c.prior,
                c.log_geometric,
                c.log_semantic,
                c.posterior,
                c.tempered_posterior,
            )
            for a in recs
            for c in a.candidates
        ],
        [
            (s.id, s.count, _LM_STATUS_CODE[s.status], s.created_frame, s.last_seen_frame)
            for s in lms
        ],
        np.array([s.mean for s in lms], dtype=float).reshape(-1, 3),
        np.array([s.covariance for s in lms], dtype=float).reshape(-1, 3, 3),
        [s.class_counts for s in lms],
        tuple(r.landmarks_removed),
        r.changed_frames,
        r.changed_poses,
        (r.timings.frontend_ms, r.timings.backend_ms),
        r.skipped_detections,
        r.backend_recoveries,
        tuple(r.rejected),
        tuple(r.loop_closures),
        f.index,
        f.stamp,
        f.odometry.T_prev_curr,
        f.odometry.covariance,
        [(d.score, d.gt_landmark, d.has_gt) for d in dets],
        np.array([d.position for d in dets], dtype=float).reshape(-1, 3),
        np.array([d.covariance for d in dets], dtype=float).reshape(-1, 3, 3),
        [d.class_probs for d in dets],
        f.T_world_body_gt,
        f.skipped_detections,
        [tuple(u) for u in r.existence],
        None if r.sensor_statistics is None else tuple(r.sensor_statistics),
    )


def _unpack_step(p: tuple[Any, ...]) -> tuple[StepResult, Frame]:
    """The inverse of :func:`_pack_step` (through the regular, checking constructors, except
    for detections: see below)."""
    from bpda_slam.core.types import Odometry, Timings

    (
        frame_no, stamp, T, rec_rows, rec_pos, cand_rows, lm_rows, lm_mean, lm_cov, lm_counts,
        removed, changed_frames, changed_poses, timings, skipped, recoveries, rejected,
        loop_closures, f_index, f_stamp, odom_T, odom_cov, det_rows, det_pos, det_cov, det_probs,
        gt, f_skipped, existence_rows, statistics,
    ) = p  # fmt: skip
    cands = [Candidate(*row) for row in cand_rows]
    records = []
    k = 0
    for i, (index, dec, lm, ent, amb, tem, alpha, gt_lm, has_gt, n) in enumerate(rec_rows):
        records.append(
            AssociationRecord(
                frame=frame_no,
                index=index,
                decision=_DECISIONS[dec],
                landmark=lm,
                candidates=tuple(cands[k : k + n]),
                entropy=ent,
                ambiguous=amb,
                tempered=tem,
                alpha_t=alpha,
                position_world=rec_pos[i],
                gt_landmark=gt_lm,
                has_gt=has_gt,
            )
        )
        k += n
    landmarks = tuple(
        LandmarkState(j, lm_mean[i], lm_cov[i], counts, n, _LM_STATUS[st], created, last)
        for i, ((j, n, st, created, last), counts) in enumerate(
            zip(lm_rows, lm_counts, strict=True)
        )
    )
    result = StepResult(
        frame=frame_no,
        stamp=stamp,
        T_world_body=T,
        associations=tuple(records),
        landmarks_changed=landmarks,
        landmarks_removed=removed,
        changed_frames=changed_frames,
        changed_poses=changed_poses,
        timings=Timings(*timings),
        skipped_detections=skipped,
        backend_recoveries=recoveries,
        rejected=rejected,
        existence=tuple(ExistenceUpdate(*row) for row in existence_rows),
        sensor_statistics=None if statistics is None else ExistenceStatistics(*statistics),
        loop_closures=loop_closures,
    )
    detections = []
    for i, ((score, gt_lm, has_gt), probs) in enumerate(zip(det_rows, det_probs, strict=True)):
        # already checked and normalised by its constructor in the caller: re-running it
        # would renormalise the probabilities (changing last bits of the logged input)
        det = object.__new__(Detection)
        det.__dict__.update(
            position=det_pos[i],
            covariance=det_cov[i],
            class_probs=probs,
            score=score,
            gt_landmark=gt_lm,
            has_gt=has_gt,
        )
        detections.append(det)
    frame = Frame(
        index=f_index,
        stamp=f_stamp,
        odometry=Odometry(odom_T, odom_cov),
        detections=tuple(detections),
        T_world_body_gt=gt,
        skipped_detections=f_skipped,
    )
    return result, frame


def _read_command(stream: IO[bytes]) -> bytes | None:
    """One length-prefixed command, or ``None`` at the end of input (or a cut command)."""
    head = stream.read(_LENGTH.size)
    if len(head) < _LENGTH.size:
        return None
    (n,) = _LENGTH.unpack(head)
    data = stream.read(n)
    return data if len(data) == n else None


def _writer_main() -> None:
    """The writer process: apply the commands on stdin to a :class:`_LogEncoder` and finish
    the file at the end of input (whether the caller closed it or died)."""
    import signal
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's to handle
    warnings.simplefilter("ignore")
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    encoder: _LogEncoder | None = None
    try:
        first = _read_command(stdin)
        if first is None:
            return
        path, params = pickle.loads(first)
        encoder = _LogEncoder(Path(path), **params)
        stdout.write(b"R")
        stdout.flush()
        while (data := _read_command(stdin)) is not None:
            kind, *args = pickle.loads(data)
            if kind == "step":
                encoder.on_step(*_unpack_step(args[0]))
            elif kind == "start":
                encoder.on_start(*args)
            elif kind == "finish":
                encoder.on_finish(*args)
            elif kind == "metrics":
                encoder.caller_ms_per_frame = args[1]
                encoder.write_metrics(args[0])
            elif kind == "close":
                encoder.caller_ms_per_frame = args[0]
                break
        encoder.close()
    except BaseException:
        traceback.print_exc()
        if encoder is not None:
            with contextlib.suppress(BaseException):
                encoder.close()
        sys.exit(1)


class RunLogWriter:
    """The run-log sink (DESIGN.md §6 "Run log"; the format is ``docs/runlog.md``).

    Give it to the pipeline (``run(..., sinks=[RunLogWriter(path)])``): ``on_start`` writes the
    ``bpda.run`` metadata and the ground-truth landmarks, ``on_step`` the frame's input and
    everything the estimator reported for it, ``on_finish`` the converged trajectory and final
    landmarks; the app then calls :meth:`write_metrics` and :meth:`close` (which returns once
    the file is complete). A run that stops early is closed by the pipeline and leaves a
    complete MCAP file without ``bpda.summary``.

    ``background`` (default: whenever this process may start one): encode and write in a
    writer process, so that the estimator pays only for pickling each step (the encoding costs
    a few milliseconds per frame of pure Python, mostly formatting JSON numbers). The writer
    process starts at construction (it needs about a second to import its modules, overlapping
    the data set's and estimator's set-up); ``on_start`` waits for it. If the estimator's
    process is killed, the writer process finishes the file with every step it was handed; if
    both are killed, the file holds every chunk completed before. With ``background=False``
    the same encoder runs in the caller.

    ``snapshot_every``: frames between full trajectory snapshots on ``/bpda/trajectory``.
    ``pose_tolerance``: see the module docstring ("Size"); 0 logs every pose change.
    ``chunk_size``: uncompressed bytes per zstd chunk (the most a kill of the writer loses).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        snapshot_every: int = DEFAULT_SNAPSHOT_EVERY,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        pose_tolerance: float = DEFAULT_POSE_TOLERANCE,
        compression: CompressionType = CompressionType.ZSTD,
        background: bool | None = None,
    ) -> None:
        _check_params(snapshot_every, chunk_size, pose_tolerance)
        self.path = Path(path)
        try:
            with open(self.path, "wb"):
                pass  # fail here, not in the writer process, when it cannot be created
        except OSError as exc:
            raise RunLogError(f"{self.path}: cannot create run log: {exc.strerror}") from exc
        params = {
            "snapshot_every": int(snapshot_every),
            "chunk_size": int(chunk_size),
            "pose_tolerance": float(pose_tolerance),
            "compression": compression,
        }
        if background is None:
            background = _can_start_writer_process()
        self.background = bool(background)
        self._process = _WriterProcess(self.path, params) if self.background else None
        self._encoder = None if self.background else _LogEncoder(self.path, **params)
        self._dataset: Dataset | None = None
        self._positions: dict[int, int] | None = None
        self._frames = 0
        self._finished = False
        self._metrics_written = False
        self._closed = False
        self.step_seconds = 0.0
        """Seconds the pipeline spent in :meth:`on_step` (the logging overhead it pays)."""

    @property
    def frames_written(self) -> int:
        """Steps handed to the log."""
        return self._frames

    @property
    def mean_step_ms(self) -> float:
        """Mean cost of :meth:`on_step` to the pipeline, in milliseconds."""
        return 1e3 * self.step_seconds / max(self._frames, 1)

    @property
    def writer_pid(self) -> int | None:
        """The writer process's id (``None`` when writing in this process)."""
        return None if self._process is None else self._process.pid

    def _check_open(self) -> None:
        if self._closed:
            raise RunLogError(f"{self.path}: the run log is closed")

    def on_start(self, dataset: Dataset, config: dict) -> None:
        """Metadata ``bpda.run``, the scenario header and the ground-truth landmarks."""
        self._check_open()
        if self._dataset is not None:
            raise RunLogError(f"{self.path}: on_start called twice")
        self._dataset = dataset
        info = _DatasetInfo.of(dataset)
        if self._process is not None:
            self._process.wait_ready()
            self._process.send(("start", info, dict(config)))
        else:
            assert self._encoder is not None
            self._encoder.on_start(info, config)

    def _input_frame(self, index: int) -> Frame:
        """The data set's frame ``index`` (frames are positions 0..N-1 for sim and scenario
        data; otherwise found through a lazily built index)."""
        ds = self._dataset
        if ds is None:
            raise RunLogError(f"{self.path}: on_step before on_start")
        if self._positions is None:
            if 0 <= index < len(ds):
                frame = ds[index]
                if frame.index == index:
                    return frame
            self._positions = {f.index: k for k, f in enumerate(ds)}
        if index not in self._positions:
            raise RunLogError(f"{self.path}: frame {index} is not in the data set")
        return ds[self._positions[index]]

    def on_step(self, result: StepResult) -> None:
        """Log one frame: its input (from the data set) and what the estimator reported."""
        t0 = time.perf_counter()
        self._check_open()
        frame = self._input_frame(int(result.frame))
        if self._process is not None:
            self._process.send(("step", _pack_step(result, frame)))
        else:
            assert self._encoder is not None
            self._encoder.on_step(result, frame)
        self._frames += 1
        self.step_seconds += time.perf_counter() - t0

    def on_finish(self, summary: RunSummary) -> None:
        """The last snapshot, then the converged trajectory and final landmarks."""
        self._check_open()
        if self._process is not None:
            self._process.send(("finish", summary))
        else:
            assert self._encoder is not None
            self._encoder.on_finish(summary)
        self._finished = True

    def write_metrics(self, metrics: dict[str, Any]) -> None:
        """Write ``bpda.summary`` with the run's metrics (DESIGN.md §5) and counts; called by
        the app after ``on_finish`` and before :meth:`close`."""
        self._check_open()
        if not self._finished:
            raise RunLogError(f"{self.path}: write_metrics before on_finish")
        if self._metrics_written:
            raise RunLogError(f"{self.path}: bpda.summary was already written")
        self._metrics_written = True
        if self._process is not None:
            self._process.send(("metrics", dict(metrics), self.mean_step_ms))
        else:
            assert self._encoder is not None
            self._encoder.write_metrics(metrics)

    def close(self) -> None:
        """Finish the file (summary section, footer) and return when it is complete;
        idempotent. After ``on_finish`` without :meth:`write_metrics`, ``bpda.summary`` is
        written with ``metrics`` null."""
        if self._closed:
            return
        self._closed = True
        if self._process is not None:
            with contextlib.suppress(RunLogError):  # a failure is reported by close below
                self._process.send(("close", self.mean_step_ms))
            self._process.close()
        else:
            assert self._encoder is not None
            self._encoder.close()

    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _can_start_writer_process() -> bool:
    """Whether a writer process can be started: a real interpreter to run (not a frozen
    application) and not inside a daemonic multiprocessing worker."""
    import multiprocessing

    if getattr(sys, "frozen", False) or not sys.executable:
        return False
    return not multiprocessing.current_process().daemon


# --------------------------------------------------------------------------------------------
# Reader: one pass over the records, compact indexes, random access by frame
# --------------------------------------------------------------------------------------------


class LandmarkSet(Mapping[int, LandmarkState]):
    """The landmarks held at one frame: a read-only mapping ``id -> LandmarkState`` (each
    state built on first access) whose data are also arrays, for drawing many at once:
    ``ids`` (n,), ``means`` (n, 3) world, ``covariances`` (n, 3, 3), ``class_counts`` (n, K),
    ``counts`` (n,), ``status_codes`` (n,) (0 tentative, 1 confirmed, 2 discarded),
    ``created_frames`` and ``last_seen_frames`` (n,). Ids iterate in increasing order."""

    def __init__(
        self,
        *,
        ids: np.ndarray,
        means: np.ndarray,
        covariances: np.ndarray,
        class_counts: np.ndarray,
        counts: np.ndarray,
        status_codes: np.ndarray,
        created_frames: np.ndarray,
        last_seen_frames: np.ndarray,
    ) -> None:
        self.ids = ids
        self.means = means
        self.covariances = covariances
        self.class_counts = class_counts
        self.counts = counts
        self.status_codes = status_codes
        self.created_frames = created_frames
        self.last_seen_frames = last_seen_frames
        self._pos = dict(zip(ids.tolist(), range(len(ids)), strict=True))
        self._states: dict[int, LandmarkState] = {}

    @property
    def confirmed(self) -> np.ndarray:
        """Boolean mask ``(n,)`` of the confirmed landmarks."""
        return self.status_codes == _STATUS_CODES[LandmarkStatus.CONFIRMED.value]

    def __getitem__(self, landmark: int) -> LandmarkState:
        state = self._states.get(landmark)
        if state is None:
            k = self._pos[landmark]
            state = self._states[landmark] = LandmarkState(
                id=int(landmark),
                mean=self.means[k],
                covariance=self.covariances[k],
                class_counts=self.class_counts[k],
                count=float(self.counts[k]),
                status=_STATUS_BY_CODE[int(self.status_codes[k])],
                created_frame=int(self.created_frames[k]),
                last_seen_frame=int(self.last_seen_frames[k]),
            )
        return state

    def __iter__(self) -> Iterator[int]:
        return iter(self._pos)

    def __len__(self) -> int:
        return len(self._pos)

    def __contains__(self, landmark: object) -> bool:
        return landmark in self._pos

    def __repr__(self) -> str:
        return f"LandmarkSet({len(self)} landmarks, {int(self.confirmed.sum())} confirmed)"


@dataclass(frozen=True)
class ExistenceLog:
    """One frame of ``/bpda/existence`` (docs/design-existence.md): the existence changes of
    tentative landmarks in that frame and the sensor statistics learned after it."""

    updates: tuple[ExistenceUpdate, ...]
    statistics: ExistenceStatistics


@dataclass(frozen=True)
class FrameState:
    """What the estimator believed at ``frame`` (DESIGN.md §6 "A reader gives random access by
    frame"), reconstructed from a run log by :meth:`RunLog.state_at`.

    ``trajectory_frames`` (M,) and ``trajectory_poses`` (M, 4, 4) are ``T_world_body`` of every
    frame up to ``frame`` as estimated online at that time (within the log's
    ``pose_tolerance``); ``T_world_body`` (4, 4) is the current pose. ``landmarks`` maps id
    to state (tentative ones included, with their status; a :class:`LandmarkSet`, which also
    holds them as arrays); ``detections`` are the frame's input and ``associations`` its
    records (DESIGN.md §2.8), in the same order.
    """

    frame: int
    stamp: float
    trajectory_frames: np.ndarray
    trajectory_poses: np.ndarray
    T_world_body: np.ndarray
    landmarks: LandmarkSet
    detections: tuple[Detection, ...]
    associations: tuple[AssociationRecord, ...]
    T_world_body_gt: np.ndarray | None
    landmarks_removed: tuple[int, ...] = ()
    frontend_ms: float = float("nan")
    backend_ms: float = float("nan")


@dataclass(frozen=True)
class ConvergedResult:
    """The converged result written at the end of a run (DESIGN.md §3, §6)."""

    frames: np.ndarray  # (N,)
    trajectory: np.ndarray  # (N, 4, 4) T_world_body
    landmarks: dict[int, LandmarkState]
    # (frame, detection index) -> final landmark (after merges) or None; None: not logged
    associations: dict[tuple[int, int], int | None] | None = None


@dataclass(frozen=True)
class _Loc:
    """Where a message's data lies: chunk ``chunk`` (-1: top level), bytes ``[start, end)``."""

    chunk: int
    start: int
    end: int


@dataclass
class _ChunkSource:
    """A chunk's compressed records in the file (or, for a cut chunk, its recovered bytes)."""

    offset: int
    length: int
    compression: str
    uncompressed_size: int
    data: bytes | None = None


_THREAD: Final = threading.local()


def _zstd() -> zstandard.ZstdDecompressor:
    """This thread's zstd decompressor: a ``ZstdDecompressor`` is not safe to share between
    threads (shared, concurrent reads of a valid log came out damaged or crashed)."""
    dz = getattr(_THREAD, "zstd", None)
    if dz is None:
        dz = _THREAD.zstd = zstandard.ZstdDecompressor()
    return dz


def _decompress(compression: str, raw: bytes | memoryview, size: int) -> bytes:
    if compression == "zstd":
        return _zstd().decompress(raw, max_output_size=max(size, 1))
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(bytes(raw))
    if compression == "":
        return bytes(raw)
    raise RunLogError(f"unsupported chunk compression {compression!r}")


def _partial_decompress(compression: str, raw: bytes | memoryview) -> bytes:
    """What can be decompressed of the start of a cut chunk."""
    try:
        if compression == "zstd":
            return zstandard.ZstdDecompressor().decompressobj().decompress(bytes(raw))
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.LZ4FrameDecompressor().decompress(bytes(raw))
        if compression == "":
            return bytes(raw)
    except Exception:
        return b""
    return b""


class _Index:
    """Compact per-frame indexes built in one pass over a run log (see :class:`RunLog`)."""

    def __init__(self) -> None:
        self.metadata: dict[str, dict[str, str]] = {}
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, tuple[str, str, int]] = {}
        self.topic_bytes: dict[str, int] = {}
        self.topic_messages: dict[str, int] = {}
        self.chunks: list[_ChunkSource] = []
        self.detections: dict[int, _Loc] = {}
        self.records: dict[int, _Loc] = {}
        self.existence: dict[int, _Loc] = {}
        self.gt_poses: dict[int, np.ndarray] = {}
        self.gt_landmarks: tuple[GroundTruthLandmark, ...] | None = None
        self.gt_landmark_msg: bytes | None = None
        self.snapshots: dict[int, _Loc] = {}
        self.converged_traj: _Loc | None = None
        self.converged: dict[str, Any] | None = None
        self.timings: dict[int, dict[str, Any]] = {}
        self.rec_counts: dict[int, tuple[int, int, int, int]] = {}
        self.pose_msgs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.lm_msgs: dict[int, _LandmarkBlock] = {}
        self.loop_closures: dict[int, list[dict[str, Any]]] = {}
        self.data_end = False
        self.stopped_at: int | None = None  # the scan stopped here at its frame limit
        self.damage: tuple[int, str, Cut] | None = None
        self.recovered = 0
        self.size = 0


class _Scanner:
    """Walks the MCAP records of a (possibly cut) file once, filling an :class:`_Index`."""

    def __init__(
        self, path: Path, buf: mmap.mmap | bytes, index: _Index, frame_limit: int | None = None
    ) -> None:
        self.path = path
        self.buf = buf
        self.ix = index
        self.frame_limit = frame_limit
        self._topic_of: dict[int, str] = {}

    def run(self) -> None:
        buf, ix = self.buf, self.ix
        size = len(buf)
        ix.size = size
        pos = len(_MAGIC)
        while pos < size:
            if pos + 9 > size:
                self._damage(pos, "the file ends inside a record header", Cut.FILE_ENDS)
                return
            op = buf[pos]
            length = int.from_bytes(buf[pos + 1 : pos + 9], "little")
            body_start, end = pos + 9, pos + 9 + length
            if end > size:
                if op == Opcode.CHUNK and not ix.data_end:
                    self._cut_chunk(pos, body_start, size)
                self._damage(pos, "the file ends inside a record (incomplete chunk)", Cut.FILE_ENDS)
                return
            try:
                if op == Opcode.FOOTER:
                    return
                self._record(op, pos, body_start, end)
            except (ValueError, KeyError, IndexError, struct.error, zstandard.ZstdError) as exc:
                self._damage(pos, f"corrupt record ({exc})", Cut.CORRUPT)
                return
            pos = end
            if self.frame_limit is not None and len(ix.timings) >= self.frame_limit:
                if pos < size:
                    ix.stopped_at = pos
                return
        self._damage(
            size, "the file ends before the MCAP footer (writing was interrupted)", Cut.NO_FOOTER
        )

    def _damage(self, offset: int, cause: str, cut: Cut) -> None:
        if not self.ix.data_end:
            self.ix.damage = (offset, cause, cut)

    def _record(self, op: int, pos: int, start: int, end: int) -> None:
        buf, ix = self.buf, self.ix
        if op == Opcode.CHUNK:
            if ix.data_end:
                return
            usize, crc = struct.unpack_from("<QI", buf, start + 16)
            clen = int.from_bytes(buf[start + 28 : start + 32], "little")
            compression = bytes(buf[start + 32 : start + 32 + clen]).decode()
            p = start + 32 + clen
            rlen = int.from_bytes(buf[p : p + 8], "little")
            rstart = p + 8
            if rstart + rlen > end:
                raise ValueError("chunk records overrun the chunk")
            data = _decompress(compression, memoryview(buf)[rstart : rstart + rlen], usize)
            if len(data) != usize:
                raise ValueError(f"chunk decompresses to {len(data)} bytes, expected {usize}")
            if crc and zlib.crc32(data) != crc:
                raise ValueError("chunk CRC mismatch")
            k = len(ix.chunks)
            ix.chunks.append(_ChunkSource(rstart, rlen, compression, usize))
            self._records(data, k, complete=True)
        elif op == Opcode.MESSAGE:
            self._message(buf, start, end, -1)
        elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
            self._definition(op, bytes(buf[start:end]))
        elif op == Opcode.METADATA:
            self._metadata(bytes(buf[start:end]))
        elif op == Opcode.DATA_END:
            ix.data_end = True

    def _cut_chunk(self, pos: int, start: int, size: int) -> None:
        """Recover the complete records at the start of a chunk the file cuts short."""
        buf = self.buf
        try:
            clen = int.from_bytes(buf[start + 28 : start + 32], "little")
            compression = bytes(buf[start + 32 : start + 32 + clen]).decode()
            rstart = start + 32 + clen + 8
            if rstart >= size:
                return
            data = _partial_decompress(compression, memoryview(buf)[rstart:size])
        except (ValueError, IndexError, UnicodeDecodeError):
            return
        if not data:
            return
        k = len(self.ix.chunks)
        self.ix.chunks.append(_ChunkSource(0, 0, "", len(data), data=data))
        self.ix.recovered = self._records(data, k, complete=False)

    def _records(self, data: bytes, k: int, complete: bool) -> int:
        """Records inside a (decompressed) chunk; returns the number of messages read."""
        p, n, count = 0, len(data), 0
        while p + 9 <= n:
            op = data[p]
            length = int.from_bytes(data[p + 1 : p + 9], "little")
            end = p + 9 + length
            if end > n:
                if complete:
                    raise ValueError("chunk record overruns the chunk")
                break
            if op == Opcode.MESSAGE:
                try:
                    self._message(data, p + 9, end, k)
                except (ValueError, KeyError, IndexError, struct.error):
                    if complete:
                        raise
                    break
                count += 1
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                self._definition(op, data[p + 9 : end])
            p = end
        return count

    def _definition(self, op: int, body: bytes) -> None:
        ix = self.ix
        if op == Opcode.SCHEMA:
            sid = int.from_bytes(body[0:2], "little")
            p = 2
            name, p = _read_str(body, p)
            encoding, p = _read_str(body, p)
            dlen = int.from_bytes(body[p : p + 4], "little")
            ix.schemas.setdefault(sid, (name, encoding, body[p + 4 : p + 4 + dlen]))
        else:
            cid = int.from_bytes(body[0:2], "little")
            schema_id = int.from_bytes(body[2:4], "little")
            topic, p = _read_str(body, 4)
            encoding, p = _read_str(body, p)
            if cid not in ix.channels:
                ix.channels[cid] = (topic, encoding, schema_id)
                self._topic_of[cid] = topic

    def _metadata(self, body: bytes) -> None:
        name, p = _read_str(body, 0)
        total = int.from_bytes(body[p : p + 4], "little")
        p += 4
        stop = p + total
        out: dict[str, str] = {}
        while p < stop:
            key, p = _read_str(body, p)
            value, p = _read_str(body, p)
            out[key] = value
        self.ix.metadata.setdefault(name, out)

    def _message(self, data: bytes | mmap.mmap, start: int, end: int, k: int) -> None:
        cid = int.from_bytes(data[start : start + 2], "little")
        topic = self._topic_of.get(cid)
        if topic is None:
            raise ValueError(f"message on channel id {cid}, which no channel record defines")
        dstart = start + 22  # channel u16, sequence u32, log time u64, publish time u64
        ix = self.ix
        ix.topic_bytes[topic] = ix.topic_bytes.get(topic, 0) + (end - dstart)
        ix.topic_messages[topic] = ix.topic_messages.get(topic, 0) + 1
        seq = int.from_bytes(data[start + 2 : start + 6], "little")
        if topic in _LOCATED:
            loc = _Loc(k, dstart, end) if k >= 0 else None
            payload = None
            if loc is None:  # an unchunked message: keep its bytes
                payload = bytes(data[dstart:end])
                ix.chunks.append(_ChunkSource(0, 0, "", len(payload), data=payload))
                loc = _Loc(len(ix.chunks) - 1, 0, len(payload))
            if topic == DETECTIONS_TOPIC:
                ix.detections[_frame_of(data[dstart:end], topic)] = loc
            elif topic == ASSOCIATIONS_TOPIC:
                ix.records[self._on_records(data[dstart:end])] = loc
            elif topic == TRAJECTORY_TOPIC:
                ix.snapshots[seq] = loc
            elif topic == EXISTENCE_TOPIC:
                ix.existence[seq] = loc
            else:
                ix.converged_traj = loc
            return
        handler = _DECODED.get(topic)
        if handler is not None:
            handler(self, data[dstart:end])

    # -- decoded channels ---------------------------------------------------------------

    def _on_records(self, raw: bytes) -> int:
        """Counts of a frame's records without decoding them: the keys below occur once per
        record and nowhere else (the schema has no free-form strings), so counting them in the
        raw JSON is exact and much cheaper than parsing every number. Returns the frame."""
        frame = _frame_of(raw, ASSOCIATIONS_TOPIC)
        self.ix.rec_counts[frame] = (
            len(_DECISION_RE.findall(raw)),
            len(_AMBIGUOUS_RE.findall(raw)),
            len(_TEMPERED_RE.findall(raw)),
            len(_NEW_RE.findall(raw)),
        )
        return frame

    def _on_poses(self, raw: bytes) -> None:
        frame, frames, poses = _parse_poses(raw)
        self.ix.pose_msgs[frame] = (frames, poses)

    def _on_landmarks(self, raw: bytes) -> None:
        frame, block = _parse_landmarks(raw)
        self.ix.lm_msgs[frame] = block

    def _on_timings(self, raw: bytes) -> None:
        msg = json.loads(raw)
        self.ix.timings[int(msg["frame"])] = msg

    def _on_gt_pose(self, raw: bytes) -> None:
        msg = json.loads(raw)
        p = [*msg["translation"], *msg["rotation"]]
        self.ix.gt_poses[int(msg["frame"])] = np.asarray(p, dtype=float)

    def _on_gt_landmarks(self, raw: bytes) -> None:
        self.ix.gt_landmark_msg = bytes(raw)

    def _on_converged(self, raw: bytes) -> None:
        self.ix.converged = json.loads(raw)

    def _on_loop_closures(self, raw: bytes) -> None:
        msg = json.loads(raw)
        self.ix.loop_closures[int(msg["frame"])] = list(msg["records"])


# -- fast decoding of the bulky JSON channels ------------------------------------------------
# The writer's compact JSON has a fixed shape; these patterns read its numbers with numpy's C
# parser (Python's json spends ~1 us per number). A message that does not match exactly, or
# whose counts disagree, is decoded with ``json`` instead; the tests compare both on every
# message of a real log.

_POSES_RE: Final = re.compile(rb'"frames":\[([0-9,]*)\],"poses":\[((?:\[[^\[\]]*\],?)*)\]\}\s*$')
_LANDMARK_RE: Final = re.compile(
    rb'\{"id":(-?\d+),"mean":\[([^\]]*)\],"covariance":\[([^\]]*)\],'
    rb'"class_counts":\[([^\]]*)\],"count":([-+0-9.eE]+),"status":"(tentative|confirmed|discarded)",'
    rb'"created_frame":(-?\d+),"last_seen_frame":(-?\d+)\}'
)
_REMOVED_RE: Final = re.compile(rb'"removed":\[([-0-9,]*)\]\}\s*$')
_STATUS_BYTES: Final = {k.encode(): v for k, v in _STATUS_CODES.items()}


def _numbers(text: bytes, n: int) -> np.ndarray | None:
    """The ``n`` comma-separated numbers of ``text`` (numpy's parser), or ``None``."""
    if n == 0:
        return np.zeros(0) if not text.strip() else None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            out = np.fromstring(text.decode("ascii"), dtype=float, sep=",")
        except (ValueError, DeprecationWarning, UnicodeDecodeError):
            return None
    return out if len(out) == n else None


def _parse_poses(raw: bytes) -> tuple[int, np.ndarray, np.ndarray]:
    """``(frame, frames (m,), poses (m, 7))`` of a ``/bpda/poses`` message."""
    frame = _frame_of(raw, POSES_TOPIC)
    m = _POSES_RE.search(raw)
    if m is not None:
        fr = _numbers(m.group(1), m.group(1).count(b",") + 1 if m.group(1) else 0)
        if fr is not None:
            body = m.group(2).replace(b"[", b"").replace(b"]", b"")
            poses = _numbers(body, 7 * len(fr))
            if poses is not None and np.array_equal(fr, np.round(fr)):
                return frame, fr.astype(np.int64), poses.reshape(-1, 7)
    msg = json.loads(raw)
    frames = np.asarray(msg["frames"], dtype=np.int64).reshape(-1)
    return int(msg["frame"]), frames, np.asarray(msg["poses"], dtype=float).reshape(-1, 7)


@dataclass(frozen=True)
class _LandmarkBlock:
    """The landmark updates of one frame as arrays (``covs`` flattened row-major)."""

    ids: np.ndarray
    status: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    counts: np.ndarray
    n: np.ndarray
    created: np.ndarray
    last: np.ndarray
    removed: np.ndarray


def _parse_landmarks(raw: bytes) -> tuple[int, _LandmarkBlock]:
    """``(frame, block)`` of a ``/bpda/landmarks`` message."""
    frame = _frame_of(raw, LANDMARKS_TOPIC)
    found = _LANDMARK_RE.findall(raw)
    rem = _REMOVED_RE.search(raw)
    if rem is not None and len(found) == raw.count(b'"id":'):
        k = len(found)
        cols = list(zip(*found, strict=True)) if k else [()] * 8
        removed_text = rem.group(1)
        removed = _numbers(removed_text, removed_text.count(b",") + 1 if removed_text else 0)
        ids = _numbers(b",".join(cols[0]), k)
        means = _numbers(b",".join(cols[1]), 3 * k)
        covs = _numbers(b",".join(cols[2]), 9 * k)
        n_counts = sum(c.count(b",") + 1 for c in cols[3]) if k else 0
        counts = _numbers(b",".join(cols[3]), n_counts)
        n = _numbers(b",".join(cols[4]), k)
        created = _numbers(b",".join(cols[6]), k)
        last = _numbers(b",".join(cols[7]), k)
        arrays = (removed, ids, means, covs, counts, n, created, last)
        if all(a is not None for a in arrays) and (k == 0 or n_counts % k == 0):
            assert removed is not None and ids is not None and means is not None
            assert covs is not None and counts is not None and n is not None
            assert created is not None and last is not None
            K = n_counts // k if k else 0
            return frame, _LandmarkBlock(
                ids=ids.astype(np.int64),
                status=np.array([_STATUS_BYTES[b] for b in cols[5]], dtype=np.int8),
                means=means.reshape(k, 3),
                covs=covs.reshape(k, 9),
                counts=counts.reshape(k, K),
                n=n,
                created=created.astype(np.int64),
                last=last.astype(np.int64),
                removed=removed.astype(np.int64),
            )
    msg = json.loads(raw)
    rows = msg["changed"]
    k = len(rows)
    return int(msg["frame"]), _LandmarkBlock(
        ids=np.array([r["id"] for r in rows], dtype=np.int64),
        status=np.array([_STATUS_CODES[r["status"]] for r in rows], dtype=np.int8),
        means=np.array([r["mean"] for r in rows], dtype=float).reshape(k, 3),
        covs=np.array([r["covariance"] for r in rows], dtype=float).reshape(k, 9),
        counts=np.array([r["class_counts"] for r in rows], dtype=float).reshape(k, -1),
        n=np.array([r["count"] for r in rows], dtype=float),
        created=np.array([r["created_frame"] for r in rows], dtype=np.int64),
        last=np.array([r["last_seen_frame"] for r in rows], dtype=np.int64),
        removed=np.array(msg["removed"], dtype=np.int64),
    )


_FRAME_RE: Final = re.compile(rb'"frame"\s*:\s*(\d+)')
_DECISION_RE: Final = re.compile(rb'"decision"\s*:')
_AMBIGUOUS_RE: Final = re.compile(rb'"ambiguous"\s*:\s*true')
_TEMPERED_RE: Final = re.compile(rb'"tempered"\s*:\s*true')
_NEW_RE: Final = re.compile(rb'"decision"\s*:\s*"new"')

_LOCATED: Final = frozenset(
    {
        DETECTIONS_TOPIC,
        ASSOCIATIONS_TOPIC,
        TRAJECTORY_TOPIC,
        TRAJECTORY_CONVERGED_TOPIC,
        EXISTENCE_TOPIC,
    }
)
_DECODED: Final = {
    POSES_TOPIC: _Scanner._on_poses,
    LANDMARKS_TOPIC: _Scanner._on_landmarks,
    TIMINGS_TOPIC: _Scanner._on_timings,
    GT_POSES_TOPIC: _Scanner._on_gt_pose,
    GT_LANDMARKS_TOPIC: _Scanner._on_gt_landmarks,
    CONVERGED_TOPIC: _Scanner._on_converged,
    LOOP_CLOSURES_TOPIC: _Scanner._on_loop_closures,
}


def _frame_of(raw: bytes, topic: str) -> int:
    """The top-level ``frame`` of a message whose items have no ``frame`` key of their own."""
    m = _FRAME_RE.search(raw)
    if m is None:
        raise ValueError(f"a {topic} message without a frame")
    return int(m.group(1))


def _read_str(body: bytes, p: int) -> tuple[str, int]:
    n = int.from_bytes(body[p : p + 4], "little")
    if p + 4 + n > len(body):
        raise ValueError("string overruns its record")
    return bytes(body[p + 4 : p + 4 + n]).decode(), p + 4 + n


def _detections(items: list[dict[str, Any]], K: int) -> tuple[Detection, ...]:
    """``Detection`` objects of a ``/detections`` message. The arrays are built and checked a
    message at a time (finite, shapes, symmetric covariances with positive pivots,
    probabilities summing to 1) and the objects made without repeating the per-object checks
    (~0.1 ms each); anything unusual goes through the regular, checking constructor."""
    m = len(items)
    if m == 0:
        return ()
    try:
        P = np.array([d["position"] for d in items], dtype=float).reshape(m, 3)
        C = np.array([d["covariance"] for d in items], dtype=float).reshape(m, 3, 3)
        S = np.array([d["class_probs"] for d in items], dtype=float).reshape(m, K)
    except (ValueError, TypeError, KeyError):
        P = C = S = None
    ok = (
        P is not None
        and C is not None
        and S is not None
        and bool(np.isfinite(P).all() and np.isfinite(C).all() and np.isfinite(S).all())
        and bool(np.abs(C - C.transpose(0, 2, 1)).max() <= 1e-9 * max(1.0, np.abs(C).max()))
        and bool((np.linalg.eigvalsh(C)[:, 0] > 0).all())
        and bool((S >= 0).all() and (np.abs(S.sum(axis=1) - 1.0) <= 1e-3).all())
    )
    out = []
    for j, d in enumerate(items):
        score = d.get("score")
        values = {
            "score": None if score is None else float(score),
            "gt_landmark": d.get("gt_landmark"),
            "has_gt": "gt_landmark" in d,
        }
        if ok:
            assert P is not None and C is not None and S is not None
            det = object.__new__(Detection)
            det.__dict__.update(
                position=P[j],
                covariance=0.5 * (C[j] + C[j].T),
                class_probs=S[j] / S[j].sum(),
                **values,
            )
        else:
            det = Detection(
                position=np.asarray(d["position"], dtype=float),
                covariance=np.asarray(d["covariance"], dtype=float).reshape(3, 3),
                class_probs=np.asarray(d["class_probs"], dtype=float),
                **values,
            )
        out.append(det)
    return tuple(out)


def _landmark_state(row: dict[str, Any]) -> LandmarkState:
    return LandmarkState(
        id=int(row["id"]),
        mean=np.asarray(row["mean"], dtype=float),
        covariance=np.asarray(row["covariance"], dtype=float).reshape(3, 3),
        class_counts=np.asarray(row["class_counts"], dtype=float),
        count=float(row["count"]),
        status=LandmarkStatus(row["status"]),
        created_frame=int(row["created_frame"]),
        last_seen_frame=int(row["last_seen_frame"]),
    )


def _float(v: Any) -> float:
    return float("nan") if v is None else float(v)


def _record(frame: int, r: dict[str, Any]) -> AssociationRecord:
    return AssociationRecord(
        frame=frame,
        index=int(r["index"]),
        decision=Decision(r["decision"]),
        landmark=r["landmark"],
        candidates=tuple(
            Candidate(
                landmark=c["landmark"],
                d2=_float(c["d2"]),
                prior=_float(c["prior"]),
                log_geometric=_float(c["log_geometric"]),
                log_semantic=_float(c["log_semantic"]),
                posterior=_float(c["posterior"]),
                tempered_posterior=_float(c["tempered_posterior"]),
            )
            for c in r["candidates"]
        ),
        entropy=_float(r["entropy"]),
        ambiguous=bool(r["ambiguous"]),
        tempered=bool(r["tempered"]),
        alpha_t=_float(r["alpha_t"]),
        position_world=np.asarray(r["position_world"], dtype=float),
        gt_landmark=r["gt_landmark"],
        has_gt=bool(r["has_gt"]),
    )


class RunLog:
    """A run log opened for random access by frame (DESIGN.md §6; ``docs/runlog.md``).

    Opening reads the file once: metadata, per-frame counts and timings, the landmark history
    and the pose updates are decoded into numpy arrays; detections, association records and
    trajectory snapshots are located (chunk and byte range) and decoded on demand, a chunk at a
    time (a few recent chunks are cached). A file cut short (a killed run) is read up to the
    damage: :attr:`truncated` says where, and only frames whose last message (``/bpda/timings``)
    was read count.

    ``max_frames`` reads only the start of the file, up to the chunk that completes that many
    frames: a quick look at a long log (the viewer shows it while the whole file is read).
    :attr:`partial` says whether the file goes on; a partial log has no summary or metrics.

    Use as a context manager or call :meth:`close` to release the file.
    """

    _CHECKPOINT_EVERY: Final = 32
    _CHUNK_CACHE: Final = 6

    def __init__(self, path: str | os.PathLike[str], *, max_frames: int | None = None) -> None:
        self.path = Path(path)
        label = str(path)
        self._lock = threading.Lock()
        self._closed = False
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"max_frames must be at least 1, got {max_frames}")
        try:
            self._fh: IO[bytes] = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise RunLogError(f"{label}: cannot open: {exc.strerror or exc}") from exc
        try:
            size = os.fstat(self._fh.fileno()).st_size
            head = self._fh.read(len(_MAGIC))
            if head != _MAGIC:
                raise RunLogError(f"{label}: not an MCAP file (no MCAP magic at the start)")
            self._buf: mmap.mmap | bytes = (
                mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
            )
            ix = _Index()
            _Scanner(self.path, self._buf, ix, max_frames).run()
            self._ix = ix
            self.partial = ix.stopped_at is not None
            self._build(label)
        except BaseException:
            self.close()
            raise
        self._cache: OrderedDict[int, bytes] = OrderedDict()

    # -- building the indexes -------------------------------------------------------------

    def _build(self, label: str) -> None:
        ix = self._ix
        run = ix.metadata.get(RUN_METADATA)
        if run is None:
            raise RunLogError(
                f"{label}: no {RUN_METADATA!r} metadata record: not a bpda-slam run log"
                + (f" (the file is damaged at byte {ix.damage[0]})" if ix.damage else "")
            )
        self.run_metadata = dict(run)
        self.config: dict[str, Any] = json.loads(run.get("config", "{}"))
        self.strategy: str = run.get("strategy", "")
        self.dataset_name: str = run.get("dataset", "")
        self.created: str = run.get("created", "")
        self.software_version: str = run.get("software_version", "")
        self.pose_tolerance = float(run.get("pose_tolerance", "0"))
        self.snapshot_every = int(run.get("snapshot_every", str(DEFAULT_SNAPSHOT_EVERY)))
        scen = ix.metadata.get(METADATA_NAME, {})
        self.class_names: tuple[str, ...] = tuple(json.loads(scen.get("classes", "[]")))
        summary = ix.metadata.get(SUMMARY_METADATA)
        self.complete = summary is not None
        self.summary: dict[str, Any] | None = (
            None if summary is None else {k: _maybe_json(v) for k, v in summary.items()}
        )
        self.metrics: dict[str, Any] | None = None if summary is None else self.summary["metrics"]  # type: ignore[index]
        # complete frames: 0..n-1 all with their last message
        n = 0
        while n in ix.timings:
            n += 1
        self.num_frames = n
        self.truncated: str | None = None
        expected = int(run.get("frames_in_dataset", "0") or 0) or None
        self.status: FileStatus = (
            FileStatus.complete(n, ix.size)
            if self.complete
            else FileStatus.interrupted(n, ix.size, expected)
        )
        if ix.damage is not None:
            offset, cause, cut = ix.damage
            rec = f"; {ix.recovered} messages recovered from the cut chunk" if ix.recovered else ""
            self.truncated = (
                f"{label}: truncated or damaged at byte offset {offset} of {ix.size} ({cause}); "
                f"{n} complete frames (0..{n - 1}){rec}"
            )
            self.status = FileStatus.stopped(n, cut, offset, ix.size, cause, expected, ix.recovered)
        self._build_frames()
        self._build_poses()
        self._build_landmarks()

    def _build_frames(self) -> None:
        ix, n = self._ix, self.num_frames
        self.stamps = np.array([float(ix.timings[t]["stamp"]) for t in range(n)])
        self.frontend_ms = np.array([_float(ix.timings[t]["frontend_ms"]) for t in range(n)])
        self.backend_ms = np.array([_float(ix.timings[t]["backend_ms"]) for t in range(n)])
        counts = np.array([ix.rec_counts.get(t, (0, 0, 0, 0)) for t in range(n)]).reshape(-1, 4)
        self._rec_counts = counts
        self.ambiguous_frames: list[int] = np.flatnonzero(counts[:, 1]).tolist()
        self.tempered_frames: list[int] = np.flatnonzero(counts[:, 2]).tolist()

    def _build_poses(self) -> None:
        """Pose updates as flat arrays grouped by step, plus in-memory checkpoints (the row of
        each frame's latest update every ``_CHECKPOINT_EVERY`` steps)."""
        ix, n = self._ix, self.num_frames
        empty = (np.zeros(0, dtype=np.int64), np.zeros((0, 7)))
        blocks = [ix.pose_msgs.get(t, empty) for t in range(n)]
        starts = np.zeros(n + 1, dtype=np.int64)
        starts[1:] = np.cumsum([len(f) for f, _ in blocks])
        self._pu_frame = np.concatenate([f for f, _ in blocks]) if n else empty[0]
        self._pu_pose = np.concatenate([p for _, p in blocks]) if n else empty[1]
        self._pu_start = starts
        ix.pose_msgs.clear()
        latest = np.full(max(n, 1), -1, dtype=np.int64)
        width = 0
        self._checkpoints: dict[int, np.ndarray] = {}
        for t in range(n):
            a, b = starts[t], starts[t + 1]
            fr = self._pu_frame[a:b]
            if len(fr):
                if fr.max() >= len(latest):
                    grown = np.full(int(fr.max()) + 1, -1, dtype=np.int64)
                    grown[: len(latest)] = latest
                    latest = grown
                latest[fr] = np.arange(a, b)
                width = max(width, int(fr.max()) + 1)
            if t % self._CHECKPOINT_EVERY == 0:
                self._checkpoints[t] = latest[:width].copy()
        self._checkpoint_steps = sorted(self._checkpoints)

    def _build_landmarks(self) -> None:
        """Landmark history as flat arrays sorted by (id, frame) for vectorised look-ups."""
        ix, n = self._ix, self.num_frames
        blocks = [(t, ix.lm_msgs[t]) for t in range(n) if t in ix.lm_msgs]
        K = max([b.counts.shape[1] for _, b in blocks if len(b.ids)] or [len(self.class_names)])
        for t, b in blocks:
            if len(b.ids) and b.counts.shape[1] != K:
                raise RunLogError(
                    f"{self.path}: {LANDMARKS_TOPIC}, frame {t}: class counts "
                    f"have {b.counts.shape[1]} entries, expected {K}"
                )
        parts: dict[str, list[np.ndarray]] = {
            k: [] for k in ("step", "id", "status", "mean", "cov", "counts", "n", "created", "last")
        }
        for t, b in blocks:
            r = len(b.removed)
            parts["step"].append(np.full(len(b.ids) + r, t, dtype=np.int64))
            parts["id"] += [b.ids, b.removed]
            parts["status"] += [b.status, np.full(r, _REMOVED, dtype=np.int8)]
            parts["mean"] += [b.means, np.full((r, 3), np.nan)]
            parts["cov"] += [b.covs, np.full((r, 9), np.nan)]
            parts["counts"] += [b.counts.reshape(-1, K), np.full((r, K), np.nan)]
            parts["n"] += [b.n, np.full(r, np.nan)]
            parts["created"] += [b.created, np.full(r, -1, dtype=np.int64)]
            parts["last"] += [b.last, np.full(r, -1, dtype=np.int64)]
        self._removed_at = {t: tuple(b.removed.tolist()) for t, b in blocks if len(b.removed)}
        ix.lm_msgs.clear()
        dtypes = {
            "step": np.int64,
            "id": np.int64,
            "status": np.int8,
            "created": np.int64,
            "last": np.int64,
        }
        shapes = {"mean": (0, 3), "cov": (0, 9), "counts": (0, K)}
        cat = {
            k: np.concatenate(v) if v else np.zeros(shapes.get(k, (0,)), dtype=dtypes.get(k, float))
            for k, v in parts.items()
        }
        step_a, id_a = cat["step"], cat["id"]
        order = np.lexsort((step_a, id_a))
        self._lm_step = step_a[order]
        self._lm_id = id_a[order]
        self._lm_status = cat["status"][order]
        self._lm_mean = cat["mean"][order]
        self._lm_cov = cat["cov"].reshape(-1, 3, 3)[order]
        self._lm_counts = cat["counts"][order]
        self._lm_n = cat["n"][order]
        self._lm_created = cat["created"][order]
        self._lm_last = cat["last"][order]
        self._lm_uid, self._lm_first = np.unique(self._lm_id, return_index=True)
        self._lm_key_scale = n + 1
        self._lm_key = self._lm_id * self._lm_key_scale + self._lm_step

    # -- properties -----------------------------------------------------------------------

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """Every metadata record of the file, by name (values are the raw strings)."""
        return {k: dict(v) for k, v in self._ix.metadata.items()}

    @property
    def topic_bytes(self) -> dict[str, int]:
        """Bytes of message data per topic (uncompressed)."""
        return dict(sorted(self._ix.topic_bytes.items()))

    @property
    def topic_messages(self) -> dict[str, int]:
        return dict(sorted(self._ix.topic_messages.items()))

    @property
    def file_size(self) -> int:
        return self._ix.size

    @property
    def counts(self) -> dict[str, int]:
        """Decisions over the complete frames: detections, ambiguous, tempered, births,
        landmark removals and pose updates."""
        c = self._rec_counts.sum(axis=0) if len(self._rec_counts) else np.zeros(4, dtype=int)
        removed = sum(len(v) for t, v in self._removed_at.items() if t < self.num_frames)
        return {
            "frames": self.num_frames,
            "detections": int(c[0]),
            "ambiguous": int(c[1]),
            "tempered": int(c[2]),
            "births": int(c[3]),
            "removed": int(removed),
            "pose_updates": int(self._pu_start[-1]),
        }

    @property
    def loop_closures(self) -> list[dict[str, Any]]:
        """The ``/bpda/loop_closures`` records of the complete frames, in frame order: judged
        candidates (``kind: "candidate"``) and closure events (``kind: "event"``,
        docs/loop-closure.md "Records"); empty for a log without that channel."""
        lc = self._ix.loop_closures
        return [r for t in sorted(lc) if t < self.num_frames for r in lc[t]]

    @property
    def ground_truth_landmarks(self) -> tuple[GroundTruthLandmark, ...] | None:
        raw = self._ix.gt_landmark_msg
        if raw is None:
            return None
        index = {name: i for i, name in enumerate(self.class_names)}
        return tuple(
            GroundTruthLandmark(int(lm["id"]), np.asarray(lm["position"]), index[lm["class"]])
            for lm in json.loads(raw)["landmarks"]
        )

    @property
    def online_trajectory(self) -> np.ndarray:
        """``(N, 4, 4)``: each frame's pose as estimated at that frame (exact)."""
        rows = []
        for t in range(self.num_frames):
            a, b = self._pu_start[t], self._pu_start[t + 1]
            hit = np.flatnonzero(self._pu_frame[a:b] == t)
            rows.append(a + hit[-1] if len(hit) else -1)
        idx = np.asarray(rows, dtype=np.int64)
        if np.any(idx < 0):
            raise RunLogError(f"{self.path}: a frame's own pose is missing from /bpda/poses")
        return _T_from_pose7(self._pu_pose[idx]) if len(idx) else np.zeros((0, 4, 4))

    @property
    def converged(self) -> ConvergedResult | None:
        """The converged trajectory and final landmarks, or ``None`` (run not finished)."""
        conv, loc = self._ix.converged, self._ix.converged_traj
        if conv is None or loc is None:
            return None
        frames = _from_ranges(conv["frames"])
        poses = self._decode_poses_in_frame(loc)
        if len(poses) != len(frames):
            raise RunLogError(
                f"{self.path}: {TRAJECTORY_CONVERGED_TOPIC} has {len(poses)} poses, "
                f"{CONVERGED_TOPIC} lists {len(frames)} frames"
            )
        lms = {int(r["id"]): _landmark_state(r) for r in conv["landmarks"]}
        assoc = conv.get("associations")
        final = (
            None
            if assoc is None
            else {(int(f), int(i)): (None if j < 0 else int(j)) for f, i, j in assoc}
        )
        return ConvergedResult(frames, _T_from_pose7(poses), lms, final)

    # -- access ---------------------------------------------------------------------------

    def _chunk(self, k: int) -> bytes:
        src = self._ix.chunks[k]
        if src.data is not None:
            return src.data
        with self._lock:
            data = self._cache.get(k)
            if data is not None:
                self._cache.move_to_end(k)
                return data
            if self._closed:
                raise RunLogError(f"{self.path}: the log was closed")
            with memoryview(self._buf) as view:
                raw = view[src.offset : src.offset + src.length]
                data = _decompress(src.compression, raw, src.uncompressed_size)
            self._cache[k] = data
            if len(self._cache) > self._CHUNK_CACHE:
                self._cache.popitem(last=False)
        return data

    def _data(self, loc: _Loc) -> bytes:
        return self._chunk(loc.chunk)[loc.start : loc.end]

    def _decode_poses_in_frame(self, loc: _Loc) -> np.ndarray:
        """``(n, 7)`` poses of a ``foxglove.PosesInFrame`` (decoded with protobuf from the
        official descriptor stored in the file)."""
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        schema = foxglove_schema("foxglove.PosesInFrame")
        for name, encoding, data in self._ix.schemas.values():
            if name == "foxglove.PosesInFrame" and encoding == _PROTOBUF:
                schema = _ProtoSchema(name, encoding, bytes(data))
                break
        pool = descriptor_pool.DescriptorPool()
        for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
            pool.Add(fd)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        msg = cls.FromString(self._data(loc))
        return np.array(
            [
                (
                    p.position.x,
                    p.position.y,
                    p.position.z,
                    p.orientation.x,
                    p.orientation.y,
                    p.orientation.z,
                    p.orientation.w,
                )
                for p in msg.poses
            ],
            dtype=float,
        ).reshape(-1, 7)

    def _check_frame(self, frame: int) -> int:
        t = int(frame)
        if not 0 <= t < self.num_frames:
            raise RunLogError(
                f"{self.path}: frame {t} is not in the log "
                f"(complete frames 0..{self.num_frames - 1})"
            )
        return t

    def trajectory_at(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """``(frames (M,), T_world_body (M, 4, 4))`` as estimated online at ``frame``: the
        nearest checkpoint at or before it plus the pose updates after it."""
        t = self._check_frame(frame)
        ck = self._checkpoint_steps[bisect.bisect_right(self._checkpoint_steps, t) - 1]
        base = self._checkpoints[ck]
        a, b = self._pu_start[ck + 1], self._pu_start[t + 1]
        fr = self._pu_frame[a:b]
        width = max(len(base), int(fr.max()) + 1 if len(fr) else 0)
        latest = np.full(width, -1, dtype=np.int64)
        latest[: len(base)] = base
        if len(fr):
            rev = fr[::-1]
            uniq, first = np.unique(rev, return_index=True)
            latest[uniq] = b - 1 - first
        frames = np.flatnonzero(latest >= 0)
        return frames, _T_from_pose7(self._pu_pose[latest[frames]])

    def landmarks_at(self, frame: int) -> LandmarkSet:
        """Every landmark held at ``frame`` (tentative ones included), id -> state: the last
        update of each id at or before ``frame`` (one vectorised search over the history
        sorted by id and frame), without the ids removed by then."""
        t = self._check_frame(frame)
        if len(self._lm_uid) == 0:
            rows = np.zeros(0, dtype=np.int64)
        else:
            q = self._lm_uid * self._lm_key_scale + t
            pos = np.searchsorted(self._lm_key, q, side="right") - 1
            rows = pos[pos >= self._lm_first]
            rows = rows[self._lm_status[rows] != _REMOVED]
        return LandmarkSet(
            ids=self._lm_id[rows],
            means=self._lm_mean[rows],
            covariances=self._lm_cov[rows],
            class_counts=self._lm_counts[rows],
            counts=self._lm_n[rows],
            status_codes=self._lm_status[rows],
            created_frames=self._lm_created[rows],
            last_seen_frames=self._lm_last[rows],
        )

    def detections_at(self, frame: int) -> tuple[Detection, ...]:
        """The frame's detections from the input channel ``/detections``."""
        t = self._check_frame(frame)
        loc = self._ix.detections.get(t)
        if loc is None:
            return ()
        return _detections(json.loads(self._data(loc))["detections"], len(self.class_names))

    def associations_at(self, frame: int) -> tuple[AssociationRecord, ...]:
        """The frame's association records (DESIGN.md §2.8)."""
        t = self._check_frame(frame)
        loc = self._ix.records.get(t)
        if loc is None:
            return ()
        msg = json.loads(self._data(loc))
        return tuple(_record(t, r) for r in msg["records"])

    def existence_at(self, frame: int) -> ExistenceLog | None:
        """The frame's existence changes and learned sensor statistics
        (docs/design-existence.md), or ``None`` (a run under ``landmarks.rule = count``)."""
        t = self._check_frame(frame)
        loc = self._ix.existence.get(t)
        if loc is None:
            return None
        return _existence_of(t, json.loads(self._data(loc)))

    def state_at(self, frame: int) -> FrameState:
        """Everything the estimator held at ``frame`` (see :class:`FrameState`)."""
        t = self._check_frame(frame)
        frames, poses = self.trajectory_at(t)
        hit = np.flatnonzero(frames == t)
        if not len(hit):
            raise RunLogError(f"{self.path}: frame {t}: its own pose is missing from /bpda/poses")
        gt = self._ix.gt_poses.get(t)
        return FrameState(
            frame=t,
            stamp=float(self.stamps[t]),
            trajectory_frames=frames,
            trajectory_poses=poses,
            T_world_body=poses[hit[0]],
            landmarks=self.landmarks_at(t),
            detections=self.detections_at(t),
            associations=self.associations_at(t),
            T_world_body_gt=None if gt is None else _T_from_pose7(gt)[0],
            landmarks_removed=self._removed_at.get(t, ()),
            frontend_ms=float(self.frontend_ms[t]),
            backend_ms=float(self.backend_ms[t]),
        )

    def all_associations(self, ambiguous_only: bool = False) -> Iterator[AssociationRecord]:
        """Every association record in frame order (each carries its ``frame``); with
        ``ambiguous_only``, only those whose posterior was ambiguous (DESIGN.md §2.5)."""
        frames = self.ambiguous_frames if ambiguous_only else range(self.num_frames)
        for t in frames:
            for r in self.associations_at(t):
                if r.ambiguous or not ambiguous_only:
                    yield r

    def snapshot(self, frame: int) -> np.ndarray:
        """``(M, 4, 4)`` poses of the ``/bpda/trajectory`` snapshot written at ``frame`` (pose
        ``k`` is frame ``k``); raises when no snapshot was written then."""
        t = int(frame)
        loc = self._ix.snapshots.get(t)
        if loc is None:
            raise RunLogError(f"{self.path}: no {TRAJECTORY_TOPIC} snapshot at frame {t}")
        return _T_from_pose7(self._decode_poses_in_frame(loc))

    @property
    def snapshot_frames(self) -> list[int]:
        return sorted(self._ix.snapshots)

    # -- lifetime -------------------------------------------------------------------------

    def close(self) -> None:
        """Release the file; safe while other threads read (they finish their chunk first,
        later reads raise :class:`RunLogError`)."""
        with self._lock:
            self._closed = True
            buf = getattr(self, "_buf", None)
            if isinstance(buf, mmap.mmap):
                buf.close()
            self._buf = b""
            fh = getattr(self, "_fh", None)
            if fh is not None:
                fh.close()

    def __enter__(self) -> RunLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        state = "partial" if self.partial else "complete" if self.complete else "incomplete"
        return f"RunLog({str(self.path)!r}, {self.num_frames} frames, {self.strategy}, {state})"


def _maybe_json(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text


def open_log(path: str | os.PathLike[str], *, max_frames: int | None = None) -> RunLog:
    """Open a run log for random access by frame (DESIGN.md §6). Raises :class:`RunLogError`
    for a file that is not one; a truncated file opens with :attr:`RunLog.truncated` set.
    ``max_frames`` reads only the file's first frames (:attr:`RunLog.partial`)."""
    return RunLog(path, max_frames=max_frames)


def summarize_log(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What ``bpda-slam inspect`` prints about a run log: frames, strategy, configuration,
    metrics, decision counts (ambiguous, tempered, births), and bytes of message data per
    topic (DESIGN.md §6)."""
    with open_log(path) as log:
        conv = log._ix.converged
        return {
            "path": str(log.path),
            "file_bytes": log.file_size,
            "frames": log.num_frames,
            "complete": log.complete,
            "truncated": log.truncated,
            "status": log.status.as_dict(),
            "strategy": log.strategy,
            "dataset": log.dataset_name,
            "created": log.created,
            "software_version": log.software_version,
            "classes": list(log.class_names),
            "config": log.config,
            "metrics": log.metrics,
            "counts": log.counts,
            "ambiguous": log.counts["ambiguous"],
            "tempered": log.counts["tempered"],
            "births": log.counts["births"],
            "landmarks_final": None if conv is None else len(conv["landmarks"]),
            "snapshots": len(log.snapshot_frames),
            "bytes_per_topic": log.topic_bytes,
            "messages_per_topic": log.topic_messages,
        }
