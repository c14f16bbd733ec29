"""A data set held in memory: the common shape every reader and simulator returns, the entry
that lists one (:class:`DatasetInfo`) and the error every reader raises (:class:`DatasetError`).

They live here, below :mod:`.registry`, so that a reader imports them without importing the
registry that imports the readers.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from bpda_slam.core.types import Frame, GroundTruthLandmark, SensorModel


class DatasetError(ValueError):
    """An unknown data set name or a bad parameter in a data set spec."""


@dataclass(frozen=True)
class DatasetInfo:
    name: str
    description: str
    has_ground_truth: bool


@dataclass
class InMemoryDataset:
    """Frames in order plus class names, optional sensor model and ground truth.

    Satisfies :class:`bpda_slam.core.types.Dataset`. ``extra`` carries reader-specific facts
    (for example how many malformed detections were skipped, or where a truncated file stopped).

    ``settings`` are estimator settings, as dotted configuration keys, that are facts of this
    data set's data rather than choices (for example the factor that turns an odometry
    covariance given in the units of the detections back into metres and radians). The run's
    configuration builder applies them below the user's configuration file and ``--set``, and
    records them in ``Config.dataset_settings`` (``bpda_slam.app.run.build_config``;
    docs/datasets.md, "Data set settings"). Never tuning values.
    """

    name: str
    class_names: tuple[str, ...]
    frames: Sequence[Frame]
    sensor: SensorModel | None = None
    ground_truth_landmarks: tuple[GroundTruthLandmark, ...] | None = None
    description: str = ""
    extra: dict = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)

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


def dataset_settings(dataset: object) -> dict[str, Any]:
    """The estimator settings (dotted configuration keys) that ``dataset`` states as facts of
    its data (:attr:`InMemoryDataset.settings`; docs/datasets.md, "Data set settings"); empty
    for a data set that states none (any other frame source)."""
    return dict(getattr(dataset, "settings", None) or {})
