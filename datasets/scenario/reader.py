"""Scenario files: the project's MCAP input format, its writer and its streaming reader.

The format is DESIGN.md §6 "Scenario input"; ``docs/formats.md`` ("Scenario files") documents it
for outside users. In short, an MCAP file with JSON message encoding and JSON Schema schemas
(the files in ``datasets/schemas/``, published as the schema data of every channel):

- metadata record ``bpda.scenario``: ``format_version`` ``"1"``, ``classes`` (JSON list of
  names), optional ``description``, optional ``sensor`` (JSON object);
- ``/odometry`` (``bpda.Odometry``), one message per frame, frames 0, 1, 2, ... (frame 0's
  delta is the initial pose in the world);
- ``/detections`` (``bpda.Detections``), at most one message per frame;
- optional ``/ground_truth/poses`` (``bpda.Pose``) and ``/ground_truth/landmarks``
  (``bpda.Landmarks``, once).

Reading is streaming (mcap's non-seeking :class:`~mcap.stream_reader.StreamReader`), so a file
without a summary section, or one cut short by a crash, is read up to the damage. Malformed
input is either fatal (:class:`ScenarioError`, naming file, channel, frame and field) or, for a
single detection, skipped and counted (``Frame.skipped_detections`` and
:attr:`ScenarioReader.skipped`).

Speed (20,000 frames must read in seconds): every message is first checked by a fast
conservative test generated from its JSON Schema (:class:`_FastCheck`); only a message it
rejects goes through the compiled ``jsonschema`` validator (one per schema), which is then the
judge and produces the error. The numeric rules run in pure Python on the decoded lists (for
3x3 and 6x6 matrices cheaper than numpy's per-call cost), the arrays of a message's detections
are built with a few numpy calls, and the core value objects are built without repeating the
checks (:func:`_trusted`). Tests compare every shortcut with the reference it replaces
(``jsonschema``, ``core.types.is_spd``, ``core.geometry``, the ``Detection`` constructor).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Final, TypeVar

import numpy as np
from jsonschema import Draft202012Validator
from jsonschema.exceptions import ValidationError, best_match
from mcap.records import Channel, DataEnd, McapRecord, Message, Metadata, Schema
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
from mcap.writer import Writer as McapWriter

from bpda_slam.core.types import (
    Dataset,
    Detection,
    Frame,
    GroundTruthLandmark,
    Odometry,
    SensorModel,
    is_spd,
)

from ..base import InMemoryDataset
from ..mcap_io import MAGIC, Damage, RecordStream, read_summary
from ..status import RUN_METADATA, SUMMARY_METADATA, FileStatus, TruncatedWarning

__all__ = [
    "CHANNEL_SCHEMAS",
    "DETECTIONS_TOPIC",
    "FORMAT_VERSION",
    "GT_LANDMARKS_TOPIC",
    "GT_POSES_TOPIC",
    "METADATA_NAME",
    "ODOMETRY_TOPIC",
    "CompressionType",
    "ScenarioError",
    "ScenarioHeader",
    "ScenarioReader",
    "ScenarioTruncatedWarning",
    "ScenarioWriter",
    "SkippedDetection",
    "detections_message",
    "iter_scenario",
    "landmarks_message",
    "load_schema",
    "odometry_message",
    "pose_message",
    "read_scenario",
    "scenario_metadata",
    "schema_bytes",
    "write_scenario",
]

FORMAT_VERSION: Final = "1"
METADATA_NAME: Final = "bpda.scenario"
ODOMETRY_TOPIC: Final = "/odometry"
DETECTIONS_TOPIC: Final = "/detections"
GT_POSES_TOPIC: Final = "/ground_truth/poses"
GT_LANDMARKS_TOPIC: Final = "/ground_truth/landmarks"
METADATA_SCHEMA: Final = "bpda.scenario.metadata"
CHANNEL_SCHEMAS: Final[dict[str, str]] = {
    ODOMETRY_TOPIC: "bpda.Odometry",
    DETECTIONS_TOPIC: "bpda.Detections",
    GT_POSES_TOPIC: "bpda.Pose",
    GT_LANDMARKS_TOPIC: "bpda.Landmarks",
}
"""The channels of DESIGN.md §6 and the schema name each must carry."""

MESSAGE_ENCODING: Final = "json"
SCHEMA_ENCODING: Final = "jsonschema"
PROB_SUM_TOLERANCE: Final = 1e-3
"""``class_probs`` must sum to 1 within this (the same tolerance as ``core.types.Detection``)."""
QUATERNION_NORM_TOLERANCE: Final = 1e-3
"""Quaternions must have norm 1 within this (as ``core.geometry.T_from_quat``)."""
SPD_SYMMETRY_RTOL: Final = 1e-9
"""Symmetric positive definite, as ``core.types.is_spd``: ``|C - C^T| <= 1e-9 * s`` with
``s = max(1, max|C|)``, and a Cholesky factor exists."""
DEFAULT_CHUNK_SIZE: Final = 1 << 20
"""Uncompressed bytes per MCAP chunk: a truncated file loses at most about this much at its end
(less: the reader recovers the complete compressed blocks of a cut chunk)."""

_COMPRESSIONS: Final = {CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE}

_T = TypeVar("_T")


# --------------------------------------------------------------------------------------------
# Errors, warnings, small records
# --------------------------------------------------------------------------------------------


class ScenarioError(ValueError):
    """A scenario file is unreadable or breaks a fatal rule of DESIGN.md §6.

    The message names the file and, when they apply, the channel (or metadata record), the
    frame and the field: ``"<file>: channel /odometry, frame 12, field covariance: <what>"``.
    The same facts are attributes for programs.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        problem: str,
        *,
        channel: str | None = None,
        frame: int | None = None,
        field: str | None = None,
        message: int | None = None,
    ) -> None:
        self.path = str(path)
        self.channel = channel
        self.frame = frame
        self.field = field
        self.problem = problem
        where = []
        if channel is not None:
            where.append(channel if channel.startswith("metadata") else f"channel {channel}")
        if frame is not None:
            where.append(f"frame {frame}")
        elif message is not None:
            where.append(f"message {message} of the channel")
        if field:
            where.append(f"field {field}")
        location = f"{self.path}: {', '.join(where)}" if where else self.path
        super().__init__(f"{location}: {problem}")


class ScenarioTruncatedWarning(TruncatedWarning):
    """A scenario file ends early or is damaged; the frames before the damage were read."""


@dataclass(frozen=True)
class SkippedDetection:
    """One malformed detection the reader dropped (DESIGN.md §6 validation rules).

    ``index`` is the detection's position in its frame's ``/detections`` list, ``field`` the
    offending field inside the detection (for example ``covariance``), ``reason`` why.
    """

    frame: int
    index: int
    field: str
    reason: str


@dataclass(frozen=True)
class ScenarioHeader:
    """The file-level facts of a scenario (its ``bpda.scenario`` metadata record)."""

    path: str
    format_version: str
    class_names: tuple[str, ...]
    description: str = ""
    sensor: SensorModel | None = None


# --------------------------------------------------------------------------------------------
# Schemas
# --------------------------------------------------------------------------------------------


@cache
def schema_bytes(name: str) -> bytes:
    """The exact bytes of schema ``name`` (``bpda.Odometry``, ..., ``bpda.scenario.metadata``),
    as published in the ``schema`` record of every scenario channel."""
    resource = resources.files("bpda_slam.datasets").joinpath("schemas", f"{name}.json")
    try:
        return resource.read_bytes()
    except FileNotFoundError as exc:  # pragma: no cover - packaging error
        raise KeyError(f"no scenario schema named {name!r}") from exc


@cache
def load_schema(name: str) -> dict[str, Any]:
    """Schema ``name`` parsed (JSON Schema draft 2020-12). Do not mutate the result."""
    schema: dict[str, Any] = json.loads(schema_bytes(name))
    Draft202012Validator.check_schema(schema)
    return schema


_FAST_KEYWORDS: Final = frozenset(
    {
        "type",
        "required",
        "properties",
        "additionalProperties",
        "items",
        "minItems",
        "maxItems",
        "minimum",
        "maximum",
        "exclusiveMinimum",
        "exclusiveMaximum",
        "minLength",
        "$ref",
    }
)
_ANNOTATIONS: Final = frozenset(
    {"$schema", "$id", "$comment", "$defs", "title", "description", "examples", "default"}
)
# Python tests of the JSON types as the json module decodes them. Stricter than JSON Schema for
# "integer" (3.0 is a JSON Schema integer): such a value falls back to jsonschema.
_TYPE_TESTS: Final = {
    "object": "type({x}) is dict",
    "array": "type({x}) is list",
    "string": "type({x}) is str",
    "number": "(type({x}) is float or type({x}) is int)",
    "integer": "type({x}) is int",
    "null": "{x} is None",
    "boolean": "type({x}) is bool",
}
_BOUNDS: Final = {
    "minimum": ">=",
    "maximum": "<=",
    "exclusiveMinimum": ">",
    "exclusiveMaximum": "<",
}


def _is_number(x: object) -> bool:
    t = type(x)
    return t is float or t is int


class _FastCheck:
    """Python source generated from a JSON Schema: one function, no per-keyword calls.

    The test is *conservative*: it accepts only instances the full validator accepts (the tests
    check this on mutated messages), and may reject a few valid ones, which then go to
    ``jsonschema``. Generation raises on a keyword it does not know, so a change of a schema
    file cannot silently loosen the fast path.
    """

    def __init__(self, schema: dict[str, Any]) -> None:
        self._defs: dict[str, Any] = schema.get("$defs", {})
        self._lines = ["def check(x0):"]
        self._n = 0
        self._node(schema, "x0", 1)
        self._lines.append("    return True")
        self.source = "\n".join(self._lines)
        namespace: dict[str, Any] = {"_ABSENT": _ABSENT}
        title = schema.get("title", "schema")
        exec(compile(self.source, f"<fast check of {title}>", "exec"), namespace)
        self.check: Callable[[object], bool] = namespace["check"]

    def _emit(self, indent: int, line: str) -> None:
        self._lines.append("    " * indent + line)

    def _var(self) -> str:
        self._n += 1
        return f"x{self._n}"

    def _node(self, node: dict[str, Any], x: str, ind: int) -> None:
        unknown = set(node) - _FAST_KEYWORDS - _ANNOTATIONS
        if unknown:
            raise RuntimeError(f"fast check: unsupported schema keywords {sorted(unknown)}")
        if "$ref" in node:
            ref: str = node["$ref"]
            if not ref.startswith("#/$defs/") or set(node) - _ANNOTATIONS != {"$ref"}:
                raise RuntimeError(f"fast check: unsupported $ref use {ref!r}")
            self._node(self._defs[ref.removeprefix("#/$defs/")], x, ind)
            return
        types = node.get("type")
        names = [] if types is None else [types] if isinstance(types, str) else list(types)
        if names:
            test = " or ".join(_TYPE_TESTS[t].format(x=x) for t in names)
            self._emit(ind, f"if not ({test}): return False")
        for key, op in _BOUNDS.items():
            if key in node:
                bound = float(node[key])
                self._emit(
                    ind,
                    f"if {_TYPE_TESTS['number'].format(x=x)} and not ({x} {op} {bound!r}): "
                    "return False",
                )
        if "minLength" in node:
            self._emit(
                ind, f"if type({x}) is str and len({x}) < {int(node['minLength'])}: return False"
            )
        object_keys = {"required", "properties", "additionalProperties"} & set(node)
        if object_keys:
            inner = self._guard(names, "object", x, ind)
            if "required" in node:
                missing = " or ".join(f"{k!r} not in {x}" for k in node["required"])
                self._emit(inner, f"if {missing}: return False")
            for key, sub in node.get("properties", {}).items():
                y = self._var()
                self._emit(inner, f"{y} = {x}.get({key!r}, _ABSENT)")
                self._emit(inner, f"if {y} is not _ABSENT:")
                self._emit(inner + 1, "pass")
                self._node(sub, y, inner + 1)
            extra = node.get("additionalProperties", True)
            if extra is False:
                allowed = sorted(node.get("properties", {}))
                self._emit(inner, f"if not set({x}) <= {set(allowed)!r}: return False")
            elif extra is not True:
                raise RuntimeError("fast check: additionalProperties must be a boolean")
        array_keys = {"items", "minItems", "maxItems"} & set(node)
        if array_keys:
            inner = self._guard(names, "array", x, ind)
            if "minItems" in node:
                self._emit(inner, f"if len({x}) < {int(node['minItems'])}: return False")
            if "maxItems" in node:
                self._emit(inner, f"if len({x}) > {int(node['maxItems'])}: return False")
            if "items" in node:
                y = self._var()
                self._emit(inner, f"for {y} in {x}:")
                self._emit(inner + 1, "pass")
                self._node(node["items"], y, inner + 1)

    def _guard(self, names: list[str], kind: str, x: str, ind: int) -> int:
        """Keywords of ``kind`` apply only to instances of it: open an ``if`` unless the type
        check above already guarantees it."""
        if names == [kind]:
            return ind
        self._emit(ind, f"if {_TYPE_TESTS[kind].format(x=x)}:")
        self._emit(ind + 1, "pass")
        return ind + 1


class _Absent:
    __slots__ = ()


_ABSENT: Final = _Absent()


def _compile_fast(schema: dict[str, Any]) -> Callable[[object], bool]:
    """The fast conservative test of ``schema`` (see :class:`_FastCheck`)."""
    return _FastCheck(schema).check


_JSON_TYPE_NAMES: Final = {
    dict: "an object",
    list: "an array",
    str: "a string",
    bool: "a boolean",
    type(None): "null",
    int: "an integer",
    float: "a number",
}


def _field_of(path: Iterable[str | int]) -> str:
    """``["detections", 2, "covariance"]`` -> ``"detections[2].covariance"``."""
    out = ""
    for p in path:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += f".{p}" if out else str(p)
    return out


def _describe(err: ValidationError) -> tuple[list[str | int], str]:
    """Path of the offending field and a short description of a ``jsonschema`` error."""
    path: list[str | int] = list(err.absolute_path)
    inst = err.instance
    kind = err.validator
    value = err.validator_value
    if kind == "required" and isinstance(inst, dict):
        missing = [k for k in value if k not in inst]
        path.append(missing[0] if missing else "?")
        return path, "missing (required)"
    if kind == "type":
        wanted = value if isinstance(value, str) else " or ".join(value)
        got = _JSON_TYPE_NAMES.get(type(inst), type(inst).__name__)
        return path, f"expected {wanted}, got {got}"
    if kind in ("minItems", "maxItems") and isinstance(inst, list):
        bound = "at least" if kind == "minItems" else "at most"
        return path, f"has {len(inst)} entries, expected {bound} {value}"
    text = err.message
    return path, text if len(text) <= 200 else text[:197] + "..."


class _MessageValidator:
    """One compiled ``jsonschema`` validator per schema plus, for the per-frame channel
    schemas, its fast conservative test (the metadata record is read once: no fast path)."""

    def __init__(self, schema_name: str) -> None:
        schema = load_schema(schema_name)
        self.name = schema_name
        self.validator = Draft202012Validator(schema)
        fast = schema_name in CHANNEL_SCHEMAS.values()
        self.fast: Callable[[object], bool] = _compile_fast(schema) if fast else lambda x: False

    def errors(self, instance: object) -> list[ValidationError]:
        """All schema violations of ``instance`` (empty when valid)."""
        if self.fast(instance):
            return []
        return list(self.validator.iter_errors(instance))


@cache
def _validator(schema_name: str) -> _MessageValidator:
    return _MessageValidator(schema_name)


# --------------------------------------------------------------------------------------------
# Numeric checks (vectorised) and trusted construction of core value objects
# --------------------------------------------------------------------------------------------


def _is_spd_flat(a: Sequence[float], n: int) -> bool:
    """``core.types.is_spd`` of the row-major ``n x n`` matrix ``a`` (finite values): symmetric
    to ``1e-9 * max(1, max |a|)`` and positive definite (a Cholesky factor exists).

    ``is_spd`` itself costs tens of microseconds, too much for every detection of a
    20,000-frame file. For 3x3 this runs the same symmetry test, then an LDL^T factorisation of
    the lower triangle (the part numpy's Cholesky reads) unrolled in pure Python: when every
    pivot is positive by a margin far above rounding (``1e-12`` of its diagonal entry), the
    Cholesky factor certainly exists. Anything else (and other sizes) is decided by ``is_spd``
    itself, so the answer is always ``is_spd``'s.
    """
    if n != 3:
        return is_spd(np.array(a, dtype=float).reshape(n, n))
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    sym_tol = SPD_SYMMETRY_RTOL * max(1.0, max(map(abs, a)))
    if abs(a1 - a3) > sym_tol or abs(a2 - a6) > sym_tol or abs(a5 - a7) > sym_tol:
        return False
    if a0 > 0.0:
        d1 = a4 - a3 * a3 / a0
        if d1 > 1e-12 * a4:
            l21 = (a7 - a6 * a3 / a0) / d1
            d2 = a8 - a6 * a6 / a0 - l21 * l21 * d1
            if d2 > 1e-12 * a8:
                return True
    return is_spd(np.array(a, dtype=float).reshape(3, 3))


def _T_from_quat(translation: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    """``core.geometry.T_from_quat`` in pure Python (same norm rule and error; the scipy
    version costs ~0.1 ms, too much per frame of a 20,000-frame file)."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm) or abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ValueError(f"rotation: quaternion norm {norm:.6g} is not 1")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    tx, ty, tz = (float(v) for v in translation)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), tx],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), ty],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), tz],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _quat_from_T(T: np.ndarray) -> list[float]:
    """``core.geometry.quat_from_T`` (``[qx, qy, qz, qw]``, ``qw >= 0``) in pure Python for a
    rotation that is orthonormal (Shepperd's method; the scipy version costs ~0.1 ms)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = T[:3, :3].tolist()
    trace = r00 + r11 + r22
    if trace >= max(r00, r11, r22):
        s = 2.0 * math.sqrt(max(1.0 + trace, 0.0))
        q = [(r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s]
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        q = [0.25 * s, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s]
    elif r11 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 0.0))
        q = [(r01 + r10) / s, 0.25 * s, (r12 + r21) / s, (r02 - r20) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 0.0))
        q = [(r02 + r20) / s, (r12 + r21) / s, 0.25 * s, (r10 - r01) / s]
    norm = math.sqrt(sum(v * v for v in q))
    sign = 1.0 if q[3] >= 0 else -1.0
    return [sign * v / norm for v in q]


@cache
def _field_info(cls: type) -> tuple[frozenset[str], dict[str, Any], dict[str, Callable[[], Any]]]:
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    defaults = {f.name: f.default for f in fields if f.default is not dataclasses.MISSING}
    factories = {
        f.name: f.default_factory for f in fields if f.default_factory is not dataclasses.MISSING
    }
    return frozenset(f.name for f in fields), defaults, factories


def _trusted(cls: type[_T], **values: Any) -> _T:
    """Build a frozen core dataclass without re-running its ``__post_init__`` checks.

    Only for values this module has already checked with the same rules and normalised the
    same way (``Detection``'s own checks cost ~0.2 ms each: a 20,000-frame file would take
    tens of seconds). Fields not given take their defaults, as with the regular constructor;
    a test compares both constructions field by field.
    """
    names, defaults, factories = _field_info(cls)
    state = {**defaults, **values}
    for name, factory in factories.items():
        if name not in state:
            state[name] = factory()
    if state.keys() != names:
        missing = sorted(names - state.keys())
        unknown = sorted(state.keys() - names)
        raise TypeError(f"{cls.__name__}: missing fields {missing}, unknown fields {unknown}")
    obj = object.__new__(cls)
    obj.__dict__.update(state)  # what the frozen dataclass's own __init__ amounts to
    return obj


# --------------------------------------------------------------------------------------------
# Messages (shared with the run-log writer)
# --------------------------------------------------------------------------------------------


def _dumps(msg: dict[str, Any]) -> bytes:
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


def scenario_metadata(
    class_names: Sequence[str],
    *,
    sensor: SensorModel | None = None,
    description: str | None = None,
) -> dict[str, str]:
    """The ``bpda.scenario`` metadata record (string values; ``classes`` and ``sensor`` are
    JSON text), DESIGN.md §6."""
    meta = {"format_version": FORMAT_VERSION, "classes": json.dumps(list(class_names))}
    if description:
        meta["description"] = description
    if sensor is not None:
        meta["sensor"] = json.dumps(
            {
                "max_range": float(sensor.max_range),
                "horizontal_fov_deg": float(sensor.horizontal_fov_deg),
                "vertical_fov_deg": float(sensor.vertical_fov_deg),
            }
        )
    return meta


def odometry_message(frame: Frame) -> dict[str, Any]:
    """The ``bpda.Odometry`` message of a frame (DESIGN.md §6); covariance row-major."""
    T = frame.odometry.T_prev_curr
    return {
        "frame": int(frame.index),
        "stamp": float(frame.stamp),
        "delta": {"translation": T[:3, 3].tolist(), "rotation": _quat_from_T(T)},
        "covariance": frame.odometry.covariance.reshape(-1).tolist(),
    }


def _detection_json(d: Detection) -> dict[str, Any]:
    out: dict[str, Any] = {
        "position": d.position.tolist(),
        "covariance": d.covariance.reshape(-1).tolist(),
        "class_probs": np.asarray(d.class_probs, dtype=float).tolist(),
    }
    if d.score is not None:
        out["score"] = float(d.score)
    if d.has_gt:
        out["gt_landmark"] = None if d.gt_landmark is None else int(d.gt_landmark)
    return out


def detections_message(frame: Frame) -> dict[str, Any]:
    """The ``bpda.Detections`` message of a frame (DESIGN.md §6). ``gt_landmark`` is written
    only for detections that have ground truth (``null`` for a false positive)."""
    return {
        "frame": int(frame.index),
        "stamp": float(frame.stamp),
        "detections": [_detection_json(d) for d in frame.detections],
    }


def pose_message(frame: int, stamp: float, T_world_body: np.ndarray) -> dict[str, Any]:
    """A ``bpda.Pose`` message: ``T_world_body`` as translation and ``[qx, qy, qz, qw]``."""
    T = np.asarray(T_world_body, dtype=float)
    return {
        "frame": int(frame),
        "stamp": float(stamp),
        "translation": T[:3, 3].tolist(),
        "rotation": _quat_from_T(T),
    }


def landmarks_message(
    landmarks: Iterable[GroundTruthLandmark], class_names: Sequence[str]
) -> dict[str, Any]:
    """The ``bpda.Landmarks`` message; each landmark's class is written as its *name*."""
    return {
        "landmarks": [
            {
                "id": int(lm.id),
                "position": np.asarray(lm.position, dtype=float).tolist(),
                "class": class_names[lm.class_index],
            }
            for lm in landmarks
        ]
    }


def _log_time(stamp: float) -> int:
    return round(stamp * 1e9)


def _library_id() -> str:
    try:
        from importlib.metadata import version

        ours = version("bpda-slam")
    except Exception:  # pragma: no cover - not installed
        ours = "unknown"
    return f"bpda-slam/{ours}; {LIBRARY_IDENTIFIER}"


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


class ScenarioWriter:
    """Writes a scenario incrementally, one frame at a time (DESIGN.md §6).

    ``output`` is a path, a binary stream, or an already started ``mcap.writer.Writer`` owned
    by the caller (the run log embeds the scenario channels this way; then :meth:`close` does
    not finish it). The metadata record and the ``/odometry`` and ``/detections`` channels are
    written at once; ``/ground_truth/poses`` is registered up front when ``ground_truth_poses``
    is true (streaming readers then need not wait for it), else at the first frame with a
    ground-truth pose. Frames must come as 0, 1, 2, ...
    """

    def __init__(
        self,
        output: str | os.PathLike[str] | IO[bytes] | McapWriter,
        class_names: Sequence[str],
        *,
        sensor: SensorModel | None = None,
        description: str | None = None,
        ground_truth_poses: bool = False,
        compression: CompressionType = CompressionType.ZSTD,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> None:
        self._label = str(output) if isinstance(output, str | os.PathLike) else "<stream>"
        names = tuple(class_names)
        if (
            not names
            or len(set(names)) != len(names)
            or not all(isinstance(n, str) and n for n in names)
        ):
            raise ScenarioError(
                self._label,
                f"class names must be unique non-empty strings, got {list(names)!r}",
                channel=f"metadata {METADATA_NAME}",
                field="classes",
            )
        if compression not in _COMPRESSIONS:
            raise ValueError(f"unsupported compression {compression!r}")
        self.class_names = names
        self._file: IO[bytes] | None = None
        if isinstance(output, McapWriter):
            self._mcap = output
            self._owns_writer = False
        else:
            if isinstance(output, str | os.PathLike):
                self._file = open(output, "wb")  # noqa: SIM115 - closed in close()
                stream: IO[bytes] = self._file
            else:
                stream = output
            self._mcap = McapWriter(stream, chunk_size=chunk_size, compression=compression)
            self._mcap.start(profile="", library=_library_id())
            self._owns_writer = True
        self._mcap.add_metadata(
            METADATA_NAME,
            scenario_metadata(names, sensor=sensor, description=description),
        )
        self._channels: dict[str, int] = {}
        self._register(ODOMETRY_TOPIC)
        self._register(DETECTIONS_TOPIC)
        if ground_truth_poses:
            self._register(GT_POSES_TOPIC)
        self._next_frame = 0
        self._wrote_landmarks = False
        self._closed = False

    @property
    def frames_written(self) -> int:
        return self._next_frame

    def _register(self, topic: str) -> int:
        if topic not in self._channels:
            name = CHANNEL_SCHEMAS[topic]
            schema_id = self._mcap.register_schema(name, SCHEMA_ENCODING, schema_bytes(name))
            self._channels[topic] = self._mcap.register_channel(topic, MESSAGE_ENCODING, schema_id)
        return self._channels[topic]

    def _add(self, topic: str, msg: dict[str, Any], log_time: int, sequence: int) -> None:
        self._mcap.add_message(
            self._register(topic),
            log_time=log_time,
            data=_dumps(msg),
            publish_time=log_time,
            sequence=sequence,
        )

    def write_frame(self, frame: Frame) -> None:
        """Append one frame: its odometry, its detections (a message even when empty) and its
        ground-truth pose when it has one."""
        if self._closed:
            raise ScenarioError(self._label, "writer is closed", frame=frame.index)
        if frame.index != self._next_frame:
            raise ScenarioError(
                self._label,
                f"frames must be written as 0, 1, 2, ...; expected frame {self._next_frame}",
                frame=frame.index,
            )
        if frame.stamp < 0:
            raise ScenarioError(
                self._label,
                f"negative stamp {frame.stamp} (MCAP log times are unsigned)",
                frame=frame.index,
                field="stamp",
            )
        K = len(self.class_names)
        for i, d in enumerate(frame.detections):
            if np.shape(d.class_probs) != (K,):
                raise ScenarioError(
                    self._label,
                    f"has {np.size(d.class_probs)} entries, expected {K} (one per class)",
                    channel=DETECTIONS_TOPIC,
                    frame=frame.index,
                    field=f"detections[{i}].class_probs",
                )
        t = _log_time(frame.stamp)
        self._add(ODOMETRY_TOPIC, odometry_message(frame), t, frame.index)
        self._add(DETECTIONS_TOPIC, detections_message(frame), t, frame.index)
        if frame.T_world_body_gt is not None:
            msg = pose_message(frame.index, frame.stamp, frame.T_world_body_gt)
            self._add(GT_POSES_TOPIC, msg, t, frame.index)
        self._next_frame += 1

    def write_ground_truth_landmarks(self, landmarks: Iterable[GroundTruthLandmark]) -> None:
        """Write the ``/ground_truth/landmarks`` message (once per file; log time 0)."""
        if self._wrote_landmarks:
            raise ScenarioError(
                self._label,
                "ground-truth landmarks were already written",
                channel=GT_LANDMARKS_TOPIC,
            )
        items = tuple(landmarks)
        K = len(self.class_names)
        ids = [lm.id for lm in items]
        if len(set(ids)) != len(ids):
            raise ScenarioError(
                self._label, "duplicate landmark ids", channel=GT_LANDMARKS_TOPIC, field="landmarks"
            )
        for i, lm in enumerate(items):
            if not 0 <= lm.class_index < K:
                raise ScenarioError(
                    self._label,
                    f"class index {lm.class_index} is not in 0..{K - 1}",
                    channel=GT_LANDMARKS_TOPIC,
                    field=f"landmarks[{i}].class",
                )
        self._add(GT_LANDMARKS_TOPIC, landmarks_message(items, self.class_names), 0, 0)
        self._wrote_landmarks = True

    def flush(self) -> None:
        """Close the current chunk and push it to the file (a crash after this keeps it)."""
        self._mcap.flush()

    def close(self) -> None:
        """Finish the MCAP file (summary, footer) when this writer owns it; idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._owns_writer:
            self._mcap.finish()
        if self._file is not None:
            self._file.close()

    def __enter__(self) -> ScenarioWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def write_scenario(
    dataset: Dataset | InMemoryDataset,
    path: str | os.PathLike[str],
    *,
    description: str | None = None,
    compression: CompressionType = CompressionType.ZSTD,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> Path:
    """Write a data set as a scenario file (DESIGN.md §6) and return its path.

    ``description`` defaults to the data set's own. The file is written next to ``path`` and
    renamed into place at the end, so ``path`` never holds a half-written scenario.
    """
    path = Path(path)
    if description is None:
        description = getattr(dataset, "description", "") or None
    has_gt_poses = any(f.T_world_body_gt is not None for f in dataset)
    tmp = path.with_name(path.name + ".partial")
    try:
        with ScenarioWriter(
            tmp,
            dataset.class_names,
            sensor=dataset.sensor,
            description=description,
            ground_truth_poses=has_gt_poses,
            compression=compression,
            chunk_size=chunk_size,
        ) as writer:
            writer._label = str(path)
            if dataset.ground_truth_landmarks is not None:
                writer.write_ground_truth_landmarks(dataset.ground_truth_landmarks)
            for frame in dataset:
                writer.write_frame(frame)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


# --------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------


class ScenarioReader:
    """Streams the frames of a scenario file (DESIGN.md §6), validating as it goes.

    Iterate it (once) for :class:`~bpda_slam.core.types.Frame` objects in order; :attr:`header`
    gives the metadata before the first frame. Frames are released as soon as every per-frame
    channel has moved past them, so messages of ``/odometry``, ``/detections`` and
    ``/ground_truth/poses`` may be interleaved in any way as long as the frames increase on each
    channel. After iteration, :attr:`skipped`, :attr:`truncated`, :attr:`source_indices` and
    :attr:`ground_truth_landmarks` are complete.

    Use it as a context manager, or iterate it to the end, to close the file.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._label = str(path)
        try:
            self._size = os.path.getsize(self.path)
        except OSError as exc:
            raise ScenarioError(self._label, f"cannot open: {exc.strerror or exc}") from exc
        if self._size == 0:
            raise ScenarioError(self._label, "empty file (0 bytes), not an MCAP scenario")
        try:
            self._file: IO[bytes] = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise ScenarioError(self._label, f"cannot open: {exc.strerror or exc}") from exc
        head = self._file.read(len(MAGIC))
        if head != MAGIC:
            self._file.close()
            if len(head) < len(MAGIC) and MAGIC.startswith(head):
                raise ScenarioError(
                    self._label,
                    f"truncated: only {len(head)} bytes, the MCAP magic is not complete",
                )
            raise ScenarioError(
                self._label,
                f"not an MCAP file (it starts with {head!r}, not the MCAP magic {MAGIC!r})",
            )
        self._summary_topics = self._read_summary_topics()
        self._file.seek(0)

        self._header: ScenarioHeader | None = None
        self.skipped: list[SkippedDetection] = []
        """Every detection dropped as malformed, in file order."""
        self.source_indices: dict[int, tuple[int, ...]] = {}
        """For frames with skipped detections: the position in the file's ``/detections``
        list of each detection kept in ``Frame.detections`` (elsewhere they are equal)."""
        self.truncated: str | None = None
        """Where and why reading stopped early, or ``None`` when the file is complete."""
        self.status: FileStatus | None = None
        """Complete, cut short or damaged (:mod:`.status`), once the file has been read."""
        self._run_records: dict[str, dict[str, str]] = {}
        self._ground_truth_landmarks: tuple[GroundTruthLandmark, ...] | None = None

        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, str | None] = {}
        self._topics: set[str] = set()
        self._message_counts: dict[str, int] = {}
        self._backlog: list[tuple[str, bytes, int]] = []
        self._odometry: dict[int, tuple[float, Odometry]] = {}
        self._odometry_next = 0
        self._detections: dict[int, tuple[tuple[Detection, ...], int]] = {}
        self._detections_last = -1
        self._gt_poses: dict[int, np.ndarray] = {}
        self._gt_poses_last = -1
        self._next_emit = 0
        self._ready: deque[Frame] = deque()
        self._data_end = False
        self._done = False
        self._stream = RecordStream(self._file, self._size, self._label)
        self._records = iter(self._stream)

        if self._summary_topics is not None:
            for topic in (ODOMETRY_TOPIC, DETECTIONS_TOPIC):
                if topic not in self._summary_topics:
                    self.close()
                    raise ScenarioError(
                        self._label, self._missing_channel_text(topic), channel=topic
                    )

    # -- public -------------------------------------------------------------------------

    @property
    def header(self) -> ScenarioHeader:
        """The ``bpda.scenario`` metadata. Reads ahead (buffering) until it is found."""
        while self._header is None and self._pump():
            pass
        if self._header is None:  # pragma: no cover - _finish raises first
            raise ScenarioError(self._label, "no metadata", channel=f"metadata {METADATA_NAME}")
        return self._header

    @property
    def class_names(self) -> tuple[str, ...]:
        return self.header.class_names

    @property
    def ground_truth_landmarks(self) -> tuple[GroundTruthLandmark, ...] | None:
        """The ground-truth landmarks once their message has been read (complete after
        iteration), else ``None``."""
        return self._ground_truth_landmarks

    @property
    def bytes_read(self) -> int:
        """Bytes of the file decoded so far (for progress reports)."""
        return self._stream.offset

    @property
    def size(self) -> int:
        return self._size

    def __iter__(self) -> Iterator[Frame]:
        while True:
            while self._ready:
                yield self._ready.popleft()
            if not self._pump():
                while self._ready:
                    yield self._ready.popleft()
                return

    def close(self) -> None:
        self._done = True
        self._file.close()

    def __enter__(self) -> ScenarioReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- byte level ---------------------------------------------------------------------

    def _read_summary_topics(self) -> frozenset[str] | None:
        """Channel topics listed in the summary section, or ``None`` when the file has no
        (readable) summary or it does not repeat the channels."""
        summary = read_summary(self._file, self._size, check_end_magic=True)
        if summary is None or not summary.channels:
            return None
        return frozenset(c.topic for c in summary.channels.values())

    def _pump(self) -> bool:
        """Process one record; False when the stream is exhausted."""
        if self._done:
            return False
        item = next(self._records, None)
        if item is None or isinstance(item, Damage):
            self._finish(item)
            return False
        self._process(item)
        return True

    def _process(self, record: McapRecord) -> None:
        if isinstance(record, Message):
            self._on_message(record)
        elif isinstance(record, Schema):
            self._schemas[record.id] = record
        elif isinstance(record, Channel):
            self._on_channel(record)
        elif isinstance(record, Metadata):
            if record.name == METADATA_NAME:
                self._on_metadata(record.metadata)
            elif record.name in (RUN_METADATA, SUMMARY_METADATA):
                self._run_records[record.name] = dict(record.metadata)
        elif isinstance(record, DataEnd):
            self._data_end = True

    # -- records ------------------------------------------------------------------------

    def _fail(self, problem: str, **where: Any) -> ScenarioError:
        self.close()
        return ScenarioError(self._label, problem, **where)

    @staticmethod
    def _missing_channel_text(topic: str) -> str:
        if topic == DETECTIONS_TOPIC:
            return (
                "the file has no /detections channel; it is required: write one "
                "bpda.Detections message per frame, with an empty list when nothing was seen"
            )
        return "the file has no /odometry channel; it is required (one message per frame)"

    def _on_channel(self, channel: Channel) -> None:
        if channel.id in self._channels:
            return  # repeated in the summary section
        topic = channel.topic
        expected = CHANNEL_SCHEMAS.get(topic)
        if expected is None:
            self._channels[channel.id] = None  # not ours: ignored
            return
        schema = self._schemas.get(channel.schema_id)
        name = schema.name if schema is not None else None
        if name != expected:
            got = "no schema" if name is None else f"schema {name!r}"
            raise self._fail(f"has {got}, expected schema {expected!r}", channel=topic)
        if schema is not None and schema.encoding != SCHEMA_ENCODING:
            raise self._fail(
                f"schema encoding is {schema.encoding!r}, expected {SCHEMA_ENCODING!r}",
                channel=topic,
            )
        if channel.message_encoding != MESSAGE_ENCODING:
            raise self._fail(
                f"message encoding is {channel.message_encoding!r}, expected {MESSAGE_ENCODING!r}",
                channel=topic,
            )
        self._channels[channel.id] = topic
        self._topics.add(topic)

    def _on_message(self, message: Message) -> None:
        if message.channel_id not in self._channels:
            raise self._fail(
                f"message on channel id {message.channel_id}, which no channel record defines"
            )
        topic = self._channels[message.channel_id]
        if topic is None:
            return
        k = self._message_counts.get(topic, 0)
        self._message_counts[topic] = k + 1
        if self._header is None:
            self._backlog.append((topic, message.data, k))
        else:
            self._dispatch(topic, message.data, k)

    def _dispatch(self, topic: str, data: bytes, k: int) -> None:
        try:
            msg = json.loads(data)
        except ValueError as exc:
            raise self._fail(
                f"message is not valid JSON ({exc})", channel=topic, message=k
            ) from None
        if topic == ODOMETRY_TOPIC:
            self._on_odometry(msg, k)
        elif topic == DETECTIONS_TOPIC:
            self._on_detections(msg, k)
        elif topic == GT_POSES_TOPIC:
            self._on_gt_pose(msg, k)
        else:
            self._on_gt_landmarks(msg)
        self._emit(final=False)

    def _on_metadata(self, meta: dict[str, str]) -> None:
        where = {"channel": f"metadata {METADATA_NAME}"}
        if self._header is not None:
            raise self._fail(
                f"the file has more than one metadata record {METADATA_NAME!r}", **where
            )
        version = meta.get("format_version")
        if version is not None and version != FORMAT_VERSION:
            raise self._fail(
                f"unsupported format_version {version!r} (this reader reads {FORMAT_VERSION!r})",
                field="format_version",
                **where,
            )
        self._check_schema(METADATA_SCHEMA, meta, where)
        props = load_schema(METADATA_SCHEMA)["properties"]
        decoded: dict[str, Any] = {}
        for key in ("classes", "sensor"):
            if key not in meta:
                continue
            try:
                value = json.loads(meta[key])
            except ValueError as exc:
                raise self._fail(f"not valid JSON ({exc})", field=key, **where) from None
            errors = list(Draft202012Validator(props[key]["contentSchema"]).iter_errors(value))
            if errors:
                path, text = _describe(best_match(errors))
                raise self._fail(text, field=_field_of([key, *path]), **where)
            decoded[key] = value
        sensor = None
        if "sensor" in decoded:
            for k, v in decoded["sensor"].items():
                if _is_number(v) and not math.isfinite(v):
                    raise self._fail("not finite", field=f"sensor.{k}", **where)
            s = decoded["sensor"]
            sensor = SensorModel(
                max_range=float(s["max_range"]),
                horizontal_fov_deg=float(s.get("horizontal_fov_deg", 360.0)),
                vertical_fov_deg=float(s.get("vertical_fov_deg", 180.0)),
            )
        self._header = ScenarioHeader(
            path=self._label,
            format_version=meta["format_version"],
            class_names=tuple(decoded["classes"]),
            description=meta.get("description", ""),
            sensor=sensor,
        )
        backlog, self._backlog = self._backlog, []
        for topic, data, k in backlog:
            self._dispatch(topic, data, k)

    def _check_schema(self, schema_name: str, msg: object, where: dict[str, Any]) -> None:
        errors = _validator(schema_name).errors(msg)
        if errors:
            path, text = _describe(best_match(errors))
            raise self._fail(text, field=_field_of(path), **where)

    @staticmethod
    def _frame_of(msg: object) -> int | None:
        if isinstance(msg, dict) and type(msg.get("frame")) is int:
            return int(msg["frame"])
        return None

    def _check_order(self, topic: str, frame: int, last: int) -> None:
        if frame <= last:
            what = "duplicated" if frame == last else "out of order"
            raise self._fail(
                f"frame {what}: frames must increase on each channel (previous frame {last})",
                channel=topic,
                frame=frame,
            )

    def _pose(self, msg: dict[str, Any], topic: str, frame: int, prefix: str) -> np.ndarray:
        t = msg["translation"]
        q = msg["rotation"]
        for name, value in (("translation", t), ("rotation", q)):
            if not all(math.isfinite(v) for v in value):
                raise self._fail(
                    "contains NaN or infinite values",
                    channel=topic,
                    frame=frame,
                    field=prefix + name,
                )
        try:
            return _T_from_quat(t, q)
        except ValueError as exc:
            raise self._fail(
                str(exc).removeprefix("rotation: "),
                channel=topic,
                frame=frame,
                field=prefix + "rotation",
            ) from None

    def _on_odometry(self, msg: Any, k: int) -> None:
        topic = ODOMETRY_TOPIC
        where = {"channel": topic, "frame": self._frame_of(msg), "message": k}
        self._check_schema(CHANNEL_SCHEMAS[topic], msg, where)
        frame = int(msg["frame"])
        expected = self._odometry_next
        if frame != expected:
            if frame < expected:
                self._check_order(topic, frame, expected - 1)
            if expected == 0:
                problem = "the first odometry frame must be 0"
            else:
                problem = (
                    f"odometry frames must be consecutive: frame {frame} follows frame "
                    f"{expected - 1} (frame {expected} is missing)"
                )
            raise self._fail(problem, channel=topic, frame=frame)
        stamp = msg["stamp"]
        if not math.isfinite(stamp):
            raise self._fail("not finite", channel=topic, frame=frame, field="stamp")
        T = self._pose(msg["delta"], topic, frame, "delta.")
        cov_list = msg["covariance"]
        if not all(map(math.isfinite, cov_list)):
            raise self._fail(
                "contains NaN or infinite values", channel=topic, frame=frame, field="covariance"
            )
        if not _is_spd_flat(cov_list, 6):
            raise self._fail(
                "not symmetric positive definite (6x6 row-major, tangent order "
                "rx, ry, rz, tx, ty, tz)",
                channel=topic,
                frame=frame,
                field="covariance",
            )
        cov = np.array(cov_list, dtype=float).reshape(6, 6)
        self._odometry[frame] = (float(stamp), _trusted(Odometry, T_prev_curr=T, covariance=cov))
        self._odometry_next = frame + 1

    def _on_detections(self, msg: Any, k: int) -> None:
        topic = DETECTIONS_TOPIC
        frame_or_none = self._frame_of(msg)
        where = {"channel": topic, "frame": frame_or_none, "message": k}
        errors = _validator(CHANNEL_SCHEMAS[topic]).errors(msg)
        bad: dict[int, tuple[str, str]] = {}
        envelope: list[ValidationError] = []
        for err in errors:
            p = list(err.absolute_path)
            if len(p) >= 2 and p[0] == "detections" and isinstance(p[1], int):
                path, text = _describe(err)
                bad.setdefault(p[1], (_field_of(path[2:]) or "detection", text))
            else:
                envelope.append(err)
        if envelope:
            path, text = _describe(best_match(envelope))
            raise self._fail(text, field=_field_of(path), **where)
        frame = int(msg["frame"])
        self._check_order(topic, frame, self._detections_last)
        if not math.isfinite(msg["stamp"]):
            raise self._fail("not finite", channel=topic, frame=frame, field="stamp")
        items: list[Any] = msg["detections"]
        assert self._header is not None  # messages are dispatched once the header is known
        K = len(self._header.class_names)
        sources: list[int] = []
        for i, d in enumerate(items):
            problem = bad.get(i) or self._detection_problem(d, K)
            if problem is not None:
                bad[i] = problem
                self.skipped.append(SkippedDetection(frame, i, *problem))
            else:
                sources.append(i)
        kept = self._build_detections([items[i] for i in sources], K, sources if bad else None)
        if bad:
            self.source_indices[frame] = tuple(sources)
        self._detections[frame] = (tuple(kept), len(bad))
        self._detections_last = frame

    @staticmethod
    def _build_detections(
        items: list[dict[str, Any]], K: int, sources: list[int] | None = None
    ) -> list[Detection]:
        """``Detection`` objects of checked detections, normalised as ``Detection`` does
        (symmetrised covariance, probabilities divided by their sum), a few numpy calls per
        message rather than per detection."""
        if not items:
            return []
        m = len(items)
        P = np.array([d["position"] for d in items], dtype=float)
        C = np.array([d["covariance"] for d in items], dtype=float).reshape(m, 3, 3)
        C = 0.5 * (C + C.transpose(0, 2, 1))
        S = np.array([d["class_probs"] for d in items], dtype=float).reshape(m, K)
        S /= S.sum(axis=1, keepdims=True)
        out = []
        for j, d in enumerate(items):
            score = d.get("score")
            gt = d.get("gt_landmark")
            out.append(
                _trusted(
                    Detection,
                    position=P[j],
                    covariance=C[j],
                    class_probs=S[j],
                    score=None if score is None else float(score),
                    gt_landmark=None if gt is None else int(gt),
                    has_gt="gt_landmark" in d,
                    source_index=None if sources is None else sources[j],
                )
            )
        return out

    @staticmethod
    def _detection_problem(d: dict[str, Any], K: int) -> tuple[str, str] | None:
        """The first numeric rule a schema-valid detection breaks, as ``(field, reason)``, or
        ``None``. Pure Python on the decoded lists: cheaper than numpy at a few numbers each."""
        isfinite = math.isfinite
        nan = "contains NaN or infinite values"
        if not all(map(isfinite, d["position"])):
            return "position", nan
        cov = d["covariance"]
        if not all(map(isfinite, cov)):
            return "covariance", nan
        if not _is_spd_flat(cov, 3):
            return "covariance", "not symmetric positive definite"
        probs = d["class_probs"]
        if len(probs) != K:
            return "class_probs", f"has {len(probs)} entries, expected {K} (one per class)"
        if not all(map(isfinite, probs)):
            return "class_probs", nan
        if min(probs) < 0:
            return "class_probs", "has a negative entry"
        total = math.fsum(probs)
        if abs(total - 1.0) > PROB_SUM_TOLERANCE:
            return "class_probs", f"sums to {total:.6g}, not 1 (tolerance {PROB_SUM_TOLERANCE:g})"
        score = d.get("score")
        if score is not None and not isfinite(score):
            return "score", nan
        return None

    def _on_gt_pose(self, msg: Any, k: int) -> None:
        topic = GT_POSES_TOPIC
        where = {"channel": topic, "frame": self._frame_of(msg), "message": k}
        self._check_schema(CHANNEL_SCHEMAS[topic], msg, where)
        frame = int(msg["frame"])
        self._check_order(topic, frame, self._gt_poses_last)
        if frame < self._next_emit:
            raise self._fail(
                "ground-truth pose arrives after its frame was complete (the file's summary "
                f"does not list {GT_POSES_TOPIC}); register the channel before that frame",
                channel=topic,
                frame=frame,
            )
        if not math.isfinite(msg["stamp"]):
            raise self._fail("not finite", channel=topic, frame=frame, field="stamp")
        self._gt_poses[frame] = self._pose(msg, topic, frame, "")
        self._gt_poses_last = frame

    def _on_gt_landmarks(self, msg: Any) -> None:
        topic = GT_LANDMARKS_TOPIC
        if self._ground_truth_landmarks is not None:
            raise self._fail(
                "more than one message (the landmarks are written once)", channel=topic
            )
        self._check_schema(CHANNEL_SCHEMAS[topic], msg, {"channel": topic})
        assert self._header is not None
        index = {name: i for i, name in enumerate(self._header.class_names)}
        out: list[GroundTruthLandmark] = []
        seen: set[int] = set()
        for i, lm in enumerate(msg["landmarks"]):
            if lm["class"] not in index:
                raise self._fail(
                    f"unknown class {lm['class']!r} (classes: {list(index)})",
                    channel=topic,
                    field=f"landmarks[{i}].class",
                )
            if not all(math.isfinite(v) for v in lm["position"]):
                raise self._fail(
                    "contains NaN or infinite values",
                    channel=topic,
                    field=f"landmarks[{i}].position",
                )
            lid = int(lm["id"])
            if lid in seen:
                raise self._fail(
                    f"duplicate landmark id {lid}", channel=topic, field=f"landmarks[{i}].id"
                )
            seen.add(lid)
            position = np.array(lm["position"], dtype=float)
            out.append(GroundTruthLandmark(lid, position, index[lm["class"]]))
        self._ground_truth_landmarks = tuple(out)

    # -- frames -------------------------------------------------------------------------

    def _gt_poses_expected(self) -> bool:
        """Whether ``/ground_truth/poses`` may still deliver messages: it is registered, the
        summary lists it, or there is no summary to say it does not exist."""
        return (
            GT_POSES_TOPIC in self._topics
            or self._summary_topics is None
            or GT_POSES_TOPIC in self._summary_topics
        )

    def _emit(self, final: bool, complete_only: bool = False) -> None:
        """Move frames whose channels have all moved past them to the ready queue.

        ``final``: the stream ended; every frame with odometry is released (a frame without
        a detections message has no detections), unless ``complete_only`` (after damage), which
        keeps only frames that ``/detections`` (and ``/ground_truth/poses`` when the file has
        it) reached: a later frame may have lost messages in the damage."""
        wait_gt = self._gt_poses_expected()
        while self._next_emit < self._odometry_next:
            n = self._next_emit
            if not final and (self._detections_last < n or (wait_gt and self._gt_poses_last < n)):
                break
            if complete_only and (
                self._detections_last < n
                or (GT_POSES_TOPIC in self._topics and self._gt_poses_last < n)
            ):
                break
            stamp, odometry = self._odometry.pop(n)
            detections, skipped = self._detections.pop(n, ((), 0))
            self._ready.append(
                Frame(
                    index=n,
                    stamp=stamp,
                    odometry=odometry,
                    detections=detections,
                    T_world_body_gt=self._gt_poses.pop(n, None),
                    skipped_detections=skipped,
                )
            )
            self._next_emit += 1

    def _finish(self, damage: Damage | None) -> None:
        """End of the byte stream: final checks, release the remaining frames."""
        if damage is not None and self._data_end:
            damage = None  # only the summary section after DataEnd is damaged: data complete
        lost = ""
        if damage is not None:
            lost = (
                f" (the file is truncated or damaged at byte offset {damage.offset} of "
                f"{self._size}: {damage.cause})"
            )
        if self._header is None:
            raise self._fail(
                f"missing metadata record {METADATA_NAME!r} (with format_version and classes)"
                + lost
            )
        if damage is None:
            for topic in (ODOMETRY_TOPIC, DETECTIONS_TOPIC):
                if topic not in self._topics:
                    raise self._fail(self._missing_channel_text(topic), channel=topic)
            if self._odometry_next == 0:
                raise self._fail(
                    "no messages: a scenario needs at least one frame", channel=ODOMETRY_TOPIC
                )
            last = self._odometry_next - 1
            for topic, pending in (
                (DETECTIONS_TOPIC, self._detections),
                (GT_POSES_TOPIC, self._gt_poses),
            ):
                orphans = sorted(f for f in pending if f > last)
                if orphans:
                    raise self._fail(
                        f"no /odometry message for this frame (the last odometry frame is {last})",
                        channel=topic,
                        frame=orphans[0],
                    )
            self._emit(final=True)
            self.close()
            self.status = self._end_status()
            return
        self._emit(final=True, complete_only=True)
        self.close()
        if self._next_emit == 0:
            raise ScenarioError(self._label, "no complete frame before the damage" + lost)
        recovered = (
            f"; {damage.recovered} messages recovered from the cut chunk"
            if damage.recovered
            else ""
        )
        self.truncated = (
            f"{self._label}: truncated or damaged at byte offset {damage.offset} of "
            f"{self._size} ({damage.cause}); stopped after frame {self._next_emit - 1}"
            f"{recovered}"
        )
        self.status = FileStatus.stopped(
            self._next_emit,
            damage.cut,
            damage.offset,
            self._size,
            damage.cause,
            self._expected_frames(),
            damage.recovered,
        )
        warnings.warn(self.truncated, ScenarioTruncatedWarning, stacklevel=4)

    def _expected_frames(self) -> int | None:
        run = self._run_records.get(RUN_METADATA, {})
        return int(run.get("frames_in_dataset", "0") or 0) or None

    def _end_status(self) -> FileStatus:
        """A well-formed file is complete unless it is a run log without its end record (the
        run that wrote it was interrupted)."""
        if RUN_METADATA in self._run_records and SUMMARY_METADATA not in self._run_records:
            return FileStatus.interrupted(self._next_emit, self._size, self._expected_frames())
        return FileStatus.complete(self._next_emit, self._size)


def iter_scenario(path: str | os.PathLike[str]) -> ScenarioReader:
    """Open a scenario for streaming: iterate the result for frames; ``.header`` holds the
    metadata (DESIGN.md §6). Raises :class:`ScenarioError` for a file that is not one."""
    return ScenarioReader(path)


def read_scenario(path: str | os.PathLike[str]) -> InMemoryDataset:
    """Read a whole scenario file into memory (DESIGN.md §6).

    ``name`` is the file stem. ``extra`` holds ``"path"``, ``"skipped"`` (one
    ``{"frame", "index", "field", "reason"}`` per dropped detection), ``"truncated"`` (where
    reading stopped, or ``None``), ``"status"`` (:class:`~.status.FileStatus`: complete, cut
    short or damaged) and ``"source_indices"`` (frame -> original ``/detections``
    positions of the kept detections, for frames with skipped ones).
    """
    with ScenarioReader(path) as reader:
        header = reader.header
        frames = list(reader)
    return InMemoryDataset(
        name=Path(path).stem,
        class_names=header.class_names,
        frames=frames,
        sensor=header.sensor,
        ground_truth_landmarks=reader.ground_truth_landmarks,
        description=header.description,
        extra={
            "path": str(path),
            "skipped": [dataclasses.asdict(s) for s in reader.skipped],
            "truncated": reader.truncated,
            "status": reader.status,
            "source_indices": dict(reader.source_indices),
        },
    )
