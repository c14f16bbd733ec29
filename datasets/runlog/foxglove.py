"""Foxglove's official schemas (as ``foxglove-sdk`` ships them) and the protobuf wire encoding of
the log's Foxglove messages compiled from their descriptors: ``foxglove.SceneUpdate``,
``foxglove.PosesInFrame`` and ``foxglove.FrameTransform`` (``docs/runlog.md``), and the
decoding of a ``PosesInFrame`` with the descriptor a log stores."""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any, Final

import numpy as np

from .format import BODY_FRAME, WORLD_FRAME, RunLogError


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


def decode_poses_in_frame(schema: _ProtoSchema, data: bytes) -> np.ndarray:
    """``(n, 7)`` poses ``[px, py, pz, qx, qy, qz, qw]`` of a ``foxglove.PosesInFrame``
    message, decoded with protobuf from ``schema`` (the official descriptor, or the one stored
    in the file)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    msg = cls.FromString(data)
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
