"""Run logs: an MCAP record of one run that is also a scenario, opens in Foxglove, and is read
back with random access by frame (DESIGN.md §6 "Run log"; the format is ``docs/runlog.md``).

One file holds

- the **inputs**, in the scenario channels of DESIGN.md §6 (``/odometry``, ``/detections``,
  ``/ground_truth/poses``, ``/ground_truth/landmarks`` and the ``bpda.scenario`` metadata),
  written by :class:`~bpda_slam.datasets.scenario.ScenarioWriter` into this package's MCAP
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

**Modules**, one concern each: :mod:`.format` (channels, schemas, defaults, the error),
:mod:`.foxglove` (the official schemas and their protobuf wire encoding), :mod:`.encode` (the
JSON payloads and landmark ellipsoids), :mod:`.file_writer` (one log file from the pipeline's
events), :mod:`.process` (the writer process and its pickle protocol), :mod:`.writer`
(:class:`RunLogWriter`), :mod:`.values` (what the reader returns), :mod:`.decode` (JSON
messages into those values), :mod:`.index` (the one pass over the file) and :mod:`.reader`
(:class:`RunLog`). The names are re-exported here, so ``bpda_slam.datasets.runlog`` is the one
import; the private ones imported ``as`` themselves are those the tests compare with the
references they stand in for.
"""

# the run log's quaternion and pose helpers under the names the tests use
from bpda_slam.core.geometry import Ts_from_pose7 as _T_from_pose7  # noqa: F401
from bpda_slam.core.geometry import quat_from_R_rows as _quat_one  # noqa: F401
from bpda_slam.core.geometry import quats_from_Rs as _quat_xyzw  # noqa: F401

from ..mcap_io import MAGIC as _MAGIC  # noqa: F401
from ..status import RUN_METADATA, SUMMARY_METADATA
from .decode import _parse_landmarks as _parse_landmarks
from .decode import _parse_poses as _parse_poses
from .encode import _ellipsoids as _ellipsoids
from .encode import jsonable as jsonable
from .encode import record_fields as record_fields
from .format import _STATUS_CODES as _STATUS_CODES
from .format import (
    ASSOCIATIONS_TOPIC,
    CONVERGED_TOPIC,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_POSE_TOLERANCE,
    DEFAULT_SNAPSHOT_EVERY,
    EVENT_SCHEMAS,
    EXISTENCE_TOPIC,
    FOXGLOVE_SCHEMAS,
    JSON_SCHEMAS,
    LANDMARKS_TOPIC,
    LOOP_CLOSURES_TOPIC,
    POSES_TOPIC,
    RUNLOG_FORMAT_VERSION,
    SCENE_CONVERGED_TOPIC,
    SCENE_TOPIC,
    TF_TOPIC,
    TIMINGS_TOPIC,
    TRAJECTORY_CONVERGED_TOPIC,
    TRAJECTORY_TOPIC,
    RunLogError,
)
from .format import BODY_FRAME as BODY_FRAME
from .format import MIN_ELLIPSOID_SIZE as MIN_ELLIPSOID_SIZE
from .format import PALETTE as PALETTE
from .format import SIGMA_SCALE as SIGMA_SCALE
from .format import WORLD_FRAME as WORLD_FRAME
from .format import pose_decimals as pose_decimals
from .foxglove import foxglove_schema
from .process import MAX_BACKLOG as MAX_BACKLOG
from .process import WRITER_SCRIPT as WRITER_SCRIPT
from .process import _pack_step as _pack_step
from .process import _unpack_step as _unpack_step
from .process import _writer_main as _writer_main
from .reader import RunLog, open_log, summarize_log
from .values import ConvergedResult, ExistenceLog, FrameState, LandmarkSet
from .writer import RunLogWriter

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
