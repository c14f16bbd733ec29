"""Scenario file format (DESIGN.md §6): names, tolerances, the errors and small records the
writer and reader share, and the published JSON Schemas.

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
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any, Final

from jsonschema import Draft202012Validator
from mcap.writer import CompressionType

from bpda_slam.core.types import SensorModel

from ..status import TruncatedWarning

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
