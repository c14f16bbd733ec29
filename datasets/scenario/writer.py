"""Writing scenario files: :class:`ScenarioWriter` (incremental, one frame at a time) and
:func:`write_scenario` (a whole data set)."""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
from mcap.writer import Writer as McapWriter

from bpda_slam.core.types import Dataset, Frame, GroundTruthLandmark, SensorModel

from ..base import InMemoryDataset
from ..mcap_io import ClosingContext
from .format import (
    _COMPRESSIONS,
    CHANNEL_SCHEMAS,
    DEFAULT_CHUNK_SIZE,
    DETECTIONS_TOPIC,
    GT_LANDMARKS_TOPIC,
    GT_POSES_TOPIC,
    MESSAGE_ENCODING,
    METADATA_NAME,
    ODOMETRY_TOPIC,
    SCHEMA_ENCODING,
    ScenarioError,
    schema_bytes,
)
from .messages import (
    _dumps,
    detections_message,
    landmarks_message,
    odometry_message,
    pose_message,
    scenario_metadata,
)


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


class ScenarioWriter(ClosingContext):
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
