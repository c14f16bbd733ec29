"""Convert any data set into a test input: a scenario file or a ROS 2 bag with scaled covariances.

``bpda-slam convert SOURCE --out FILE.mcap`` (docs/formats.md, "Converting and scaling"). The
source is anything :func:`~.registry.open_dataset` opens: a registered name (``sim:office``,
``victoria-park?odometry=file``, ``rgbd:office``), a scenario file (DESIGN.md §6) or a ROS 2 bag.
The frames are written unchanged except that every odometry covariance ``Q`` (DESIGN.md §1, the
6x6 in tangent order, frame 0's included) becomes ``A Q`` and every detection covariance ``R``
becomes ``B R``. Ground truth (poses, landmarks, per-detection ids) is kept when the source has
it.

Why: recordings arrive with covariances that are wrong by large factors (placeholders, units
confused, a detector's nominal noise). Scaling a data set whose truth is known by ``A`` and ``B``
makes such inputs on purpose, so that an estimator's robustness to them can be measured
(``scripts/robustness.py``, docs/robustness-baseline.md).

What a file cannot carry is dropped and reported (:attr:`ConvertReport.notes`): the estimator
settings a built-in data set states about its data (``InMemoryDataset.settings``; a scenario
file has no place for them, so a converted file is run with the defaults), and the detections a
reader skipped as malformed. A ROS 2 bag (:mod:`.ros2.write`) carries the odometry as absolute
poses; the steps whose covariance the reader cannot recover by difference are counted.

Reading a bag written by :func:`.ros2.write.write_ros2_bag` back keeps its class order, its
ground-truth ids, poses and landmarks (the ``bpda.ros2_bag`` metadata record and
``/ground_truth/pose``), so ``scenario -> bag -> scenario`` returns the same frames.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bpda_slam.core.types import Dataset, Frame, TypesError

from .base import InMemoryDataset, dataset_settings

__all__ = [
    "ConvertError",
    "ConvertReport",
    "CovarianceScales",
    "OutputFormat",
    "convert",
    "open_source",
    "scale_dataset",
    "scale_frame",
]


class ConvertError(ValueError):
    """A conversion cannot be done: a bad scale, output path or frame; the message names the
    file, and the frame and field when they apply."""

    def __init__(
        self,
        problem: str,
        *,
        path: str | os.PathLike[str] | None = None,
        frame: int | None = None,
        field: str | None = None,
    ) -> None:
        self.path = None if path is None else str(path)
        self.frame = frame
        self.field = field
        self.problem = problem
        where = [
            w
            for w in (
                self.path,
                None if frame is None else f"frame {frame}",
                None if field is None else field if field.startswith("--") else f"field {field}",
            )
            if w
        ]
        super().__init__(f"{', '.join(where)}: {problem}" if where else problem)


class OutputFormat(enum.Enum):
    """What :func:`convert` writes."""

    SCENARIO = "scenario"  # DESIGN.md §6 scenario file
    ROS2 = "ros2"  # ROS 2 bag, one .mcap file (datasets/ros2/write.py)


@dataclass(frozen=True)
class CovarianceScales:
    """The factors on every odometry covariance (``odometry``, ``A``) and every detection
    covariance (``detection``, ``B``): finite and positive, so an SPD covariance stays SPD."""

    odometry: float = 1.0
    detection: float = 1.0

    def __post_init__(self) -> None:
        for name, option in (("odometry", "--odometry-scale"), ("detection", "--detection-scale")):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConvertError(f"must be a number, got {value!r}", field=option)
            if not (math.isfinite(value) and value > 0):
                raise ConvertError(
                    f"must be a finite number > 0 (a factor on a covariance), got {value!r}",
                    field=option,
                )

    @property
    def identity(self) -> bool:
        return self.odometry == 1.0 and self.detection == 1.0


@dataclass(frozen=True)
class ConvertReport:
    """What :func:`convert` wrote and what it could not carry over."""

    source: str
    output: Path
    format: OutputFormat
    scales: CovarianceScales
    frames: int
    detections: int
    ground_truth_poses: bool
    ground_truth_landmarks: int | None
    ground_truth_ids: bool
    dropped_settings: dict[str, Any] = field(default_factory=dict)
    notes: tuple[str, ...] = ()

    def summary(self) -> str:
        """One line for the command line."""
        gt = []
        if self.ground_truth_poses:
            gt.append("poses")
        if self.ground_truth_landmarks is not None:
            gt.append(f"{self.ground_truth_landmarks} landmarks")
        if self.ground_truth_ids:
            gt.append("detection ids")
        truth = f"; ground truth: {', '.join(gt)}" if gt else "; no ground truth"
        return (
            f"wrote {self.output} ({self.format.value}): {self.frames} frames, "
            f"{self.detections} detections, odometry covariance x{self.scales.odometry:g}, "
            f"detection covariance x{self.scales.detection:g}{truth}"
        )


# --------------------------------------------------------------------------------------------
# Scaling
# --------------------------------------------------------------------------------------------


def scale_frame(frame: Frame, scales: CovarianceScales) -> Frame:
    """``frame`` with its odometry covariance times ``scales.odometry`` and each detection's
    covariance times ``scales.detection``; everything else (poses, class probabilities, scores,
    ground truth, source indices) unchanged. The core types check the result again."""
    if scales.identity:
        return frame
    try:
        odometry = dataclasses.replace(
            frame.odometry, covariance=scales.odometry * frame.odometry.covariance
        )
        detections = tuple(
            dataclasses.replace(d, covariance=scales.detection * d.covariance)
            for d in frame.detections
        )
    except TypesError as exc:  # a product that underflows is no longer positive definite
        raise ConvertError(f"scaled covariance rejected: {exc}", frame=frame.index) from exc
    return dataclasses.replace(frame, odometry=odometry, detections=detections)


def scale_dataset(dataset: Dataset, scales: CovarianceScales) -> InMemoryDataset:
    """Every frame of ``dataset`` through :func:`scale_frame`, with its class names, sensor,
    ground-truth landmarks and description; no estimator settings (a file cannot carry them)."""
    frames = [scale_frame(f, scales) for f in dataset]
    description = getattr(dataset, "description", "") or ""
    if not scales.identity:
        description = (
            f"{description} [odometry covariance x{scales.odometry:g}, detection covariance "
            f"x{scales.detection:g}]"
        ).strip()
    return InMemoryDataset(
        name=getattr(dataset, "name", "converted"),
        class_names=tuple(dataset.class_names),
        frames=frames,
        sensor=dataset.sensor,
        ground_truth_landmarks=dataset.ground_truth_landmarks,
        description=description,
    )


# --------------------------------------------------------------------------------------------
# Opening a source
# --------------------------------------------------------------------------------------------


def _is_bag(path: str) -> bool:
    """:func:`~.ros2.is_ros2_bag`, with a file whose MCAP header is cut short read as no bag
    (the scenario reader then reports the damage, naming the file)."""
    from .ros2 import is_ros2_bag

    try:
        return is_ros2_bag(path)
    except struct.error:
        return False


def open_source(source: str | os.PathLike[str], ros2: Mapping[str, Any] | None = None) -> Dataset:
    """Open ``source`` as :func:`~.registry.open_dataset` does; a bag written by
    :func:`.ros2.write.write_ros2_bag` is read with its recorded class order and ground truth
    (module docstring). ``ros2``: keyword arguments of :func:`~.ros2.read_ros2_bag`."""
    from .registry import open_dataset

    spec = os.fspath(source)
    is_path = os.path.exists(spec) or spec.endswith(".mcap")
    if is_path and not os.path.exists(spec):
        raise ConvertError("no such file or directory", path=spec)
    if not is_path:
        return open_dataset(spec, ros2=None if ros2 is None else dict(ros2))
    if ros2 is None and not _is_bag(spec):
        from .scenario import read_scenario

        return read_scenario(spec)
    from .ros2 import read_ros2_bag
    from .ros2.write import bag_facts, read_ground_truth_poses

    facts = bag_facts(spec)
    options: dict[str, Any] = {}
    if facts is not None:
        options = {"classes": facts.class_names, "id_is_ground_truth": facts.id_is_ground_truth}
    options.update(ros2 or {})
    ds = read_ros2_bag(spec, **options)
    if facts is None:
        return ds
    poses = read_ground_truth_poses(spec)
    frames = list(ds.frames)
    if poses:
        frames = [
            dataclasses.replace(f, T_world_body_gt=poses.get(round(f.stamp * 1e9))) for f in frames
        ]
    return dataclasses.replace(
        ds, frames=frames, ground_truth_landmarks=facts.ground_truth_landmarks
    )


# --------------------------------------------------------------------------------------------
# The conversion
# --------------------------------------------------------------------------------------------


def _check_output(out: Path, source: str, fmt: OutputFormat) -> None:
    if out.suffix != ".mcap":
        raise ConvertError(
            f"the output must be a .mcap file (a {fmt.value} file is one MCAP file)",
            path=out,
            field="--out",
        )
    if out.is_dir():
        raise ConvertError("is a directory, expected a .mcap file path", path=out, field="--out")
    if not out.parent.is_dir():
        raise ConvertError(f"the folder {out.parent} does not exist", path=out, field="--out")
    if os.path.exists(source) and Path(source).resolve() == out.resolve():
        raise ConvertError("the output would overwrite the source", path=out, field="--out")


def convert(
    source: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    odometry_scale: float = 1.0,
    detection_scale: float = 1.0,
    fmt: OutputFormat | str = OutputFormat.SCENARIO,
    ros2: Mapping[str, Any] | None = None,
) -> ConvertReport:
    """Write ``source`` to ``out`` with scaled covariances (module docstring) and say what was
    written. Raises :class:`ConvertError` for bad scales, format or output path, and the
    source's own error (``DatasetError``, ``ScenarioError``, ``Ros2BagError``, all naming the
    file and field) when it cannot be read."""
    scales = CovarianceScales(odometry_scale, detection_scale)
    try:
        fmt = OutputFormat(fmt)
    except ValueError:
        formats = ", ".join(f.value for f in OutputFormat)
        raise ConvertError(
            f"unknown format {fmt!r} (one of: {formats})", field="--format"
        ) from None
    out = Path(out)
    spec = os.fspath(source)
    _check_output(out, spec, fmt)
    ds = open_source(spec, ros2)
    dropped = dataset_settings(ds)
    scaled = scale_dataset(ds, scales)
    notes: list[str] = []
    if dropped:
        items = ", ".join(f"{k}={v!r}" for k, v in sorted(dropped.items()))
        notes.append(
            f"the source states estimator settings that a file cannot carry; dropped: {items}"
        )
    skipped = sum(f.skipped_detections for f in scaled)
    if skipped:
        notes.append(f"{skipped} detection(s) the reader skipped as malformed are not written")
    if fmt is OutputFormat.SCENARIO:
        from .scenario import write_scenario

        write_scenario(scaled, out)
    else:
        from .ros2.write import odometry_recoverability, write_ros2_bag

        write_ros2_bag(scaled, out)
        ok, steps = odometry_recoverability(scaled)
        if ok < steps:
            notes.append(
                f"{steps - ok} of {steps} odometry steps cannot be recovered from the bag's "
                "absolute covariances (the difference falls below the reader's floor, a "
                "fraction of the accumulated covariance); the ROS 2 reader gives them its "
                "motion model"
            )
        if any(
            d.score is not None and abs(d.score - float(max(d.class_probs))) > 1e-12
            for f in scaled
            for d in f.detections
        ):
            notes.append("detection scores are not carried (the reader uses the top class score)")
    return ConvertReport(
        source=spec,
        output=out,
        format=fmt,
        scales=scales,
        frames=len(scaled),
        detections=sum(len(f.detections) for f in scaled),
        ground_truth_poses=any(f.T_world_body_gt is not None for f in scaled),
        ground_truth_landmarks=None
        if scaled.ground_truth_landmarks is None
        else len(scaled.ground_truth_landmarks),
        ground_truth_ids=any(d.has_gt for f in scaled for d in f.detections),
        dropped_settings=dropped,
        notes=tuple(notes),
    )
