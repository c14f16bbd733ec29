"""A data set held in memory: the common shape every reader and simulator returns."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

from bpda_slam.core.types import Frame, GroundTruthLandmark, SensorModel


@dataclass
class InMemoryDataset:
    """Frames in order plus class names, optional sensor model and ground truth.

    Satisfies :class:`bpda_slam.core.types.Dataset`. ``extra`` carries reader-specific facts
    (for example how many malformed detections were skipped, or where a truncated file stopped).
    """

    name: str
    class_names: tuple[str, ...]
    frames: Sequence[Frame]
    sensor: SensorModel | None = None
    ground_truth_landmarks: tuple[GroundTruthLandmark, ...] | None = None
    description: str = ""
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> Frame:
        return self.frames[index]

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    @property
    def has_ground_truth(self) -> bool:
        return self.ground_truth_landmarks is not None

    @property
    def skipped_detections(self) -> int:
        return sum(f.skipped_detections for f in self.frames)
