"""Scenario files: the project's MCAP input format (DESIGN.md §6), its writer and its streaming
reader. The names are re-exported here so ``bpda_slam.datasets.scenario`` is the one import.

The modules, one concern each: :mod:`.format` (names, tolerances, errors, schemas),
:mod:`.validate` (JSON Schema checks), :mod:`.numeric` (numeric rules and trusted
construction), :mod:`.messages` (the JSON messages), :mod:`.writer`, :mod:`.decode` (one
message at a time into the reader's state) and :mod:`.reader` (the stream of frames).

Imported ``as`` themselves, outside ``__all__``: the format constants and the fast paths that
the tests compare with the references they stand in for.
"""

from mcap.writer import CompressionType

from .format import (
    CHANNEL_SCHEMAS,
    DETECTIONS_TOPIC,
    FORMAT_VERSION,
    GT_LANDMARKS_TOPIC,
    GT_POSES_TOPIC,
    METADATA_NAME,
    ODOMETRY_TOPIC,
    ScenarioError,
    ScenarioHeader,
    ScenarioTruncatedWarning,
    SkippedDetection,
    load_schema,
    schema_bytes,
)
from .format import DEFAULT_CHUNK_SIZE as DEFAULT_CHUNK_SIZE
from .format import MESSAGE_ENCODING as MESSAGE_ENCODING
from .format import METADATA_SCHEMA as METADATA_SCHEMA
from .format import PROB_SUM_TOLERANCE as PROB_SUM_TOLERANCE
from .format import QUATERNION_NORM_TOLERANCE as QUATERNION_NORM_TOLERANCE
from .format import SCHEMA_ENCODING as SCHEMA_ENCODING
from .format import SPD_SYMMETRY_RTOL as SPD_SYMMETRY_RTOL
from .messages import (
    detections_message,
    landmarks_message,
    odometry_message,
    pose_message,
    scenario_metadata,
)
from .numeric import _is_spd_flat as _is_spd_flat
from .numeric import _quat_from_T as _quat_from_T
from .numeric import _T_from_quat as _T_from_quat
from .numeric import _trusted as _trusted
from .reader import ScenarioReader, iter_scenario, read_scenario
from .validate import _compile_fast as _compile_fast
from .validate import _validator as _validator
from .writer import ScenarioWriter, write_scenario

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
