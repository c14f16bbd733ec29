"""Scenario files: the project's MCAP input format (DESIGN.md §6), its writer and its streaming
reader. The names are re-exported here so ``bpda_slam.datasets.scenario`` is the one import."""

from .reader import (
    CHANNEL_SCHEMAS,
    DETECTIONS_TOPIC,
    FORMAT_VERSION,
    GT_LANDMARKS_TOPIC,
    GT_POSES_TOPIC,
    METADATA_NAME,
    ODOMETRY_TOPIC,
    CompressionType,
    ScenarioError,
    ScenarioHeader,
    ScenarioReader,
    ScenarioTruncatedWarning,
    ScenarioWriter,
    SkippedDetection,
    detections_message,
    iter_scenario,
    landmarks_message,
    load_schema,
    odometry_message,
    pose_message,
    read_scenario,
    scenario_metadata,
    schema_bytes,
    write_scenario,
)

# Format constants, and the fast paths the tests compare with the references they stand in
# for: module attributes as before, not part of ``__all__``.
from .reader import DEFAULT_CHUNK_SIZE as DEFAULT_CHUNK_SIZE
from .reader import MESSAGE_ENCODING as MESSAGE_ENCODING
from .reader import METADATA_SCHEMA as METADATA_SCHEMA
from .reader import PROB_SUM_TOLERANCE as PROB_SUM_TOLERANCE
from .reader import QUATERNION_NORM_TOLERANCE as QUATERNION_NORM_TOLERANCE
from .reader import SCHEMA_ENCODING as SCHEMA_ENCODING
from .reader import SPD_SYMMETRY_RTOL as SPD_SYMMETRY_RTOL
from .reader import _compile_fast as _compile_fast
from .reader import _is_spd_flat as _is_spd_flat
from .reader import _quat_from_T as _quat_from_T
from .reader import _T_from_quat as _T_from_quat
from .reader import _trusted as _trusted
from .reader import _validator as _validator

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
