"""Reading scenario files: :class:`ScenarioReader` streams the frames of a file, validating
as it goes; :func:`iter_scenario` and :func:`read_scenario` open one.

Reading is streaming (:class:`..mcap_io.RecordStream`, over mcap's non-seeking reader), so a file
without a summary section, or one cut short by a crash, is read up to the damage. Malformed
input is either fatal (:class:`ScenarioError`, naming file, channel, frame and field) or, for a
single detection, skipped and counted (``Frame.skipped_detections`` and
:attr:`ScenarioReader.skipped`).

Speed (20,000 frames must read in seconds): every message is first checked by a fast
conservative test generated from its JSON Schema (:class:`.validate._FastCheck`); only a message it
rejects goes through the compiled ``jsonschema`` validator (one per schema), which is then the
judge and produces the error. The numeric rules run in pure Python on the decoded lists (for
3x3 and 6x6 matrices cheaper than numpy's per-call cost), the arrays of a message's detections
are built with a few numpy calls, and the core value objects are built without repeating the
checks (:func:`.numeric._trusted`). Tests compare every shortcut with the reference it replaces
(``jsonschema``, ``core.types.is_spd``, ``core.geometry``, the ``Detection`` constructor).
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.records import Channel, DataEnd, McapRecord, Message, Metadata, Schema

from bpda_slam.core.types import Detection, Frame, GroundTruthLandmark, Odometry

from ..base import InMemoryDataset
from ..mcap_io import MAGIC, ClosingContext, Damage, RecordStream, read_summary
from ..status import RUN_METADATA, SUMMARY_METADATA, FileStatus
from .decode import _MessageDecoder
from .format import (
    CHANNEL_SCHEMAS,
    DETECTIONS_TOPIC,
    GT_POSES_TOPIC,
    MESSAGE_ENCODING,
    METADATA_NAME,
    ODOMETRY_TOPIC,
    SCHEMA_ENCODING,
    ScenarioError,
    ScenarioHeader,
    ScenarioTruncatedWarning,
    SkippedDetection,
)


class ScenarioReader(_MessageDecoder, ClosingContext):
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
