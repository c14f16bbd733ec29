"""The ``sim:<preset>`` data sets: named worlds of increasing difficulty (docs/simulation.md).

``open_preset("aliased", {"seed": "3", "landmarks": "400"})`` parses the string parameters
into the preset's typed parameter model (defaults in one place, unknown keys rejected),
builds the world and simulates it. The same parameters always give the same data set.
The registry (``bpda_slam.datasets.registry``) calls :func:`open_preset` and
:func:`list_presets`; every error is a :class:`SimError` (a ``DatasetError``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from bpda_slam.core.types import GroundTruthLandmark, SensorModel
from bpda_slam.datasets.base import DatasetInfo, InMemoryDataset
from bpda_slam.datasets.loading import validation_problems

from . import world as W
from .errors import SimError
from .sensor import (
    HANDHELD_ODOMETRY,
    ClassifierModel,
    DetectorModel,
    OdometryNoiseModel,
    confusion_matrix,
)
from .simulate import SimFrames, simulate

DEFAULT_PRESET = "office"

# Reusable constrained types: a subclass redeclares only the default.
Frames = Annotated[int, Field(ge=2, le=1_000_000, description="number of frames")]
Landmarks = Annotated[int, Field(ge=1, le=1_000_000, description="number of landmarks")]
FpRate = Annotated[float, Field(ge=0, le=100, description="mean false positives per frame")]
Confusion = Annotated[
    float, Field(ge=0, le=0.5, description="probability of predicting a class's similar partner")
]
Speed = Annotated[float, Field(gt=0, le=5, description="cruise speed (m/s)")]
OdomNoise = Annotated[float, Field(ge=0.1, le=100, description="scale of the odometry noise")]


class SimParams(BaseModel):
    """Parameters common to every preset (defaults are the office preset's)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = Field(1, ge=0, description="random seed (same seed -> identical data set)")
    frames: Frames = 1200
    landmarks: Landmarks = 120
    rate: float = Field(10.0, gt=0, le=1000, description="frame rate (Hz)")
    speed: Speed = 0.6
    fp_rate: FpRate = 0.2
    detection_noise: float = Field(
        1.0, ge=0.01, le=100, description="scale of the detection position noise"
    )
    odom_noise: OdomNoise = 1.0
    confusion: Confusion = 0.05
    background_confusion: float = Field(
        0.02,
        ge=0,
        le=0.4,
        description="probability of predicting an unrelated class (spread equally)",
    )
    max_range: float = Field(8.0, gt=0.5, le=200, description="detector range (m)")
    fov: float = Field(100.0, gt=0, le=360, description="horizontal field of view (deg)")
    vertical_fov: float = Field(90.0, gt=0, le=180, description="vertical field of view (deg)")
    p_detect: float = Field(0.95, gt=0, le=1, description="detection probability at range 0")
    p_detect_far: float = Field(0.6, ge=0, le=1, description="detection probability at max_range")

    @model_validator(mode="after")
    def _check(self) -> SimParams:
        if self.confusion + self.background_confusion > 0.9:
            raise ValueError("confusion + background_confusion must be at most 0.9")
        if self.p_detect_far > self.p_detect:
            raise ValueError("p_detect_far must not exceed p_detect")
        return self


class OfficeParams(SimParams):
    """``sim:office``: rooms along a loop."""

    rooms: int = Field(8, ge=4, le=200, multiple_of=2, description="rooms (two rows)")
    room_size: float = Field(6.0, ge=3, le=50, description="side of a square room (m)")


class NoisyClassifierParams(OfficeParams):
    """``sim:noisy-classifier``: the office with 30% confusion between similar classes."""

    confusion: Confusion = 0.3


class ClutterParams(OfficeParams):
    """``sim:clutter``: the office with many false positives."""

    fp_rate: FpRate = 2.5


class PhantomsParams(OfficeParams):
    """``sim:phantoms``: the office with transient false positives near real detections."""

    phantoms: float = Field(
        2.0, ge=0, le=20, description="phantoms per frame near the frame's true detections"
    )
    phantom_min: float = Field(0.4, ge=0, le=10, description="phantom distance, lower (m)")
    phantom_max: float = Field(1.5, gt=0, le=20, description="phantom distance, upper (m)")

    @model_validator(mode="after")
    def _distances(self) -> PhantomsParams:
        if self.phantom_min >= self.phantom_max:
            raise ValueError("phantom_min must be below phantom_max")
        return self


class HandheldParams(OfficeParams):
    """``sim:handheld``: the office plus rows of close same-class objects, seen by a sensor
    carried by a walker (full SE(3) motion: roll, pitch, yaw sway, vertical motion)."""

    frames: Frames = 1500
    vertical_fov: float = Field(
        45.0, gt=0, le=180, description="vertical field of view (deg; an RGB-D camera's)"
    )
    clusters: int = Field(8, ge=0, le=1000, description="rows of close same-class objects")
    cluster_size: int = Field(4, ge=2, le=20, description="objects in a row")
    cluster_spacing: float = Field(
        0.5, ge=0.1, le=5, description="distance between neighbours in a row (m)"
    )
    height: float = Field(1.2, ge=0.3, le=1.9, description="mean sensor height (m)")
    height_sway: float = Field(
        0.2, ge=0, le=1, description="amplitude of the slow height changes (m)"
    )
    tilt: float = Field(12.0, ge=0, le=45, description="bound of the slow roll/pitch sway (deg)")
    yaw_sway: float = Field(5.0, ge=0, le=45, description="bound of the heading sway (deg)")

    @model_validator(mode="after")
    def _height(self) -> HandheldParams:
        if self.height - self.height_sway <= 0.08:
            raise ValueError("height - height_sway must be above 0.08 m (the floor and the gait)")
        return self


class AliasedParams(SimParams):
    """``sim:aliased``: rows of identical objects."""

    frames: Frames = 1800
    landmarks: Landmarks = 48
    speed: Speed = 1.0
    rows: int = Field(4, ge=1, le=100, description="number of rows of identical objects")
    spacing: float = Field(1.0, ge=0.3, le=10, description="distance between objects in a row (m)")
    row_gap: float = Field(3.0, ge=1.5, le=20, description="distance between rows (m)")


class LoopParams(SimParams):
    """``sim:loop``: a long ring corridor with strong drift."""

    frames: Frames = 3000
    landmarks: Landmarks = 300
    speed: Speed = 1.0
    odom_noise: OdomNoise = 3.0
    width: float = Field(60.0, ge=10, le=10_000, description="ring width (m)")
    height: float = Field(40.0, ge=10, le=10_000, description="ring height (m)")


class LargeParams(SimParams):
    """``sim:large``: ~10,000 landmarks, 20,000 frames."""

    frames: Frames = 20_000
    landmarks: Landmarks = 10_000
    speed: Speed = 1.5
    density: float = Field(0.5, gt=0, le=2, description="landmarks per m² of the area")
    lane_spacing: float = Field(12.0, ge=3, le=100, description="distance between lanes (m)")


@dataclass(frozen=True)
class Preset:
    """A named world: its parameter model, a one-line summary and its world builder."""

    name: str
    summary: str
    params: type[SimParams]
    build: Callable[[Any, np.random.Generator], W.World]


def _office(p: OfficeParams, rng: np.random.Generator) -> W.World:
    return W.office_world(
        rng,
        landmarks=p.landmarks,
        rooms=p.rooms,
        room_size=p.room_size,
        frames=p.frames,
        rate_hz=p.rate,
        speed=p.speed,
    )


def _handheld(p: HandheldParams, rng: np.random.Generator) -> W.World:
    return W.handheld_world(
        rng,
        landmarks=p.landmarks,
        rooms=p.rooms,
        room_size=p.room_size,
        frames=p.frames,
        rate_hz=p.rate,
        speed=p.speed,
        clusters=p.clusters,
        cluster_size=p.cluster_size,
        cluster_spacing=p.cluster_spacing,
        height=p.height,
        height_sway=p.height_sway,
        tilt_deg=p.tilt,
        yaw_sway_deg=p.yaw_sway,
    )


def _aliased(p: AliasedParams, rng: np.random.Generator) -> W.World:
    if p.landmarks < p.rows:
        raise SimError(f"landmarks ({p.landmarks}) must be at least rows ({p.rows})")
    return W.aliased_world(
        rng,
        landmarks=p.landmarks,
        rows=p.rows,
        spacing=p.spacing,
        row_gap=p.row_gap,
        frames=p.frames,
        rate_hz=p.rate,
        speed=p.speed,
    )


def _loop(p: LoopParams, rng: np.random.Generator) -> W.World:
    return W.loop_world(
        rng,
        landmarks=p.landmarks,
        width=p.width,
        height=p.height,
        frames=p.frames,
        rate_hz=p.rate,
        speed=p.speed,
    )


def _large(p: LargeParams, rng: np.random.Generator) -> W.World:
    return W.large_world(
        rng,
        landmarks=p.landmarks,
        density=p.density,
        lane_spacing=p.lane_spacing,
        frames=p.frames,
        rate_hz=p.rate,
        speed=p.speed,
    )


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "office",
            "rooms of mixed furniture along a route that closes a loop (the default)",
            OfficeParams,
            _office,
        ),
        Preset(
            "aliased",
            "rows of identical same-class objects 1 m apart: perceptual aliasing",
            AliasedParams,
            _aliased,
        ),
        Preset(
            "noisy-classifier",
            "the office with 30% confusion between similar classes "
            "(chair/sofa, table/cabinet, ...)",
            NoisyClassifierParams,
            _office,
        ),
        Preset(
            "clutter",
            "the office with many false positives (2.5 per frame)",
            ClutterParams,
            _office,
        ),
        Preset(
            "phantoms",
            "the office with two transient false positives per frame 0.4-1.5 m from real "
            "detections, random class evidence",
            PhantomsParams,
            _office,
        ),
        Preset(
            "handheld",
            "the office plus rows of four same-class objects 0.5 m apart, seen by a handheld "
            "sensor: roll and pitch up to ~12 deg, vertical motion, noise on all six axes",
            HandheldParams,
            _handheld,
        ),
        Preset(
            "loop", "a long ring corridor with large odometry drift and revisits", LoopParams, _loop
        ),
        Preset("large", "about 10,000 landmarks and 20,000 frames, for scale", LargeParams, _large),
    )
}


def _valid_parameters(preset: Preset) -> str:
    fields = preset.params.model_fields
    return ", ".join(f"{k}={f.default}" for k, f in fields.items())


def parse_params(name: str, params: dict[str, str]) -> SimParams:
    """Parse string parameters into preset ``name``'s model; errors name the bad parameter."""
    preset = _preset(name)
    try:
        return preset.params(**params)
    except ValidationError as exc:
        problems = validation_problems(exc, params)
        raise SimError(
            f"sim:{preset.name}: {'; '.join(problems)} "
            f"(valid parameters with defaults: {_valid_parameters(preset)})"
        ) from None


def _preset(name: str) -> Preset:
    key = name or DEFAULT_PRESET
    if key not in PRESETS:
        valid = ", ".join(f"sim:{k}" for k in PRESETS)
        raise SimError(f"unknown simulated world 'sim:{name}' (valid presets: {valid})")
    return PRESETS[key]


def models_for(p: SimParams) -> tuple[DetectorModel, ClassifierModel, OdometryNoiseModel]:
    """The detector, classifier and odometry models a parameter set describes."""
    sensor = SensorModel(
        max_range=p.max_range, horizontal_fov_deg=p.fov, vertical_fov_deg=p.vertical_fov
    )
    odometry = OdometryNoiseModel(scale=p.odom_noise)
    carried: dict[str, Any] = {}
    if isinstance(p, HandheldParams):
        # the sensor is at the body origin, `height` above the floor: clutter lives between
        # the floor and 2 m (the objects' heights), in body-frame heights
        carried["z_band"] = (-p.height, 2.0 - p.height)
        odometry = dataclasses.replace(HANDHELD_ODOMETRY, scale=p.odom_noise)
    detector = DetectorModel(
        sensor=sensor,
        **carried,
        p_near=p.p_detect,
        p_far=p.p_detect_far,
        scale=p.detection_noise,
        fp_rate=p.fp_rate,
        phantom_rate=getattr(p, "phantoms", 0.0),
        phantom_distance=(getattr(p, "phantom_min", 0.4), getattr(p, "phantom_max", 1.5)),
    )
    confusion = confusion_matrix(
        W.CLASS_NAMES, W.SIMILAR_PAIRS, p.confusion, p.background_confusion
    )
    return detector, ClassifierModel(confusion), odometry


def _spec(preset: Preset, p: SimParams) -> str:
    """A spec that reopens the same data set: seed plus every non-default parameter."""
    given = p.model_dump(exclude_defaults=True)
    given["seed"] = p.seed
    query = "&".join(f"{k}={given[k]}" for k in type(p).model_fields if k in given)
    return f"sim:{preset.name}?{query}"


def open_preset(name: str, params: dict[str, str]) -> InMemoryDataset:
    """Build the simulated data set ``sim:<name>`` (empty name: the default, office).

    Raises :class:`SimError` for an unknown preset, an unknown parameter, an invalid value, or a
    world the parameters cannot fit (for example too many landmarks for the rooms).
    """
    preset = _preset(name)
    p = parse_params(preset.name, params)
    world_seed, sim_seed = np.random.SeedSequence(p.seed).spawn(2)
    try:
        world = preset.build(p, np.random.default_rng(world_seed))
    except SimError as exc:
        raise SimError(f"sim:{preset.name}: {exc}") from None
    detector, classifier, odometry = models_for(p)
    log = simulate(world, detector, classifier, odometry, sim_seed)
    gt = tuple(
        GroundTruthLandmark(
            id=i, position=world.landmark_positions[i], class_index=int(world.landmark_classes[i])
        )
        for i in range(world.num_landmarks)
    )
    description = (
        f"simulated {preset.name}: {preset.summary}; {world.num_frames} frames at {p.rate:g} Hz, "
        f"{world.num_landmarks} landmarks, {len(world.class_names)} classes, seed {p.seed}"
    )
    extra = {
        "preset": preset.name,
        "params": p.model_dump(),
        "confusion_matrix": classifier.confusion.tolist(),
        "clutter_intensity": detector.clutter_intensity(),
        "lap_frames": world.lap_frames,
        "similar_pairs": [list(pair) for pair in W.SIMILAR_PAIRS],
    }
    return InMemoryDataset(
        name=_spec(preset, p),
        class_names=world.class_names,
        frames=SimFrames(log),
        sensor=detector.sensor,
        ground_truth_landmarks=gt,
        description=description,
        extra=extra,
    )


def list_presets() -> list[DatasetInfo]:
    """One entry per preset, named ``sim:<preset>``."""
    return [DatasetInfo(f"sim:{p.name}", p.summary, True) for p in PRESETS.values()]
