"""Names and settings of the run-log format (``docs/runlog.md``): the channels and their schemas,
the writer's defaults, how landmarks are drawn, and the module's error."""

from __future__ import annotations

import math
from typing import Final

from bpda_slam.core.types import LANDMARK_STATUS_CODES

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

_STATUS_CODES: Final = {st.value: k for st, k in LANDMARK_STATUS_CODES.code.items()}
_STATUS_BY_CODE: Final = LANDMARK_STATUS_CODES.members
_REMOVED: Final = 3  # the landmark was removed in that frame


class RunLogError(ValueError):
    """A run log cannot be written or read; the message names the file and what is wrong."""


def _check_params(snapshot_every: int, chunk_size: int, pose_tolerance: float) -> None:
    if snapshot_every < 1:
        raise RunLogError(f"snapshot_every must be >= 1, got {snapshot_every}")
    if chunk_size < 1024:
        raise RunLogError(f"chunk_size must be >= 1024 bytes, got {chunk_size}")
    if not pose_tolerance >= 0:
        raise RunLogError(f"pose_tolerance must be >= 0, got {pose_tolerance}")
