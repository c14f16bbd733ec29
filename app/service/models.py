"""The HTTP API's request and response bodies (pydantic models; they make the OpenAPI schema
of ``/openapi.json`` and ``docs/service.md``)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class _Out(BaseModel):
    model_config = ConfigDict(extra="ignore")


class ViewerStatus(_Out):
    running: bool
    log: str | None = Field(description="the log shown")
    compare: str | None = Field(None, description="the second log of a pair, drawn as the ghost")
    port: int | None = Field(description="port the viewer serves on")
    requested_port: int
    url: str | None = Field(None, description="the viewer's address as seen by this request")


class Health(_Out):
    status: Literal["ok"]
    version: str
    logs: int = Field(description="logs in the logs directory")
    runs: dict[str, int] = Field(description="runs by state")
    max_runs: int
    viewer: ViewerStatus
    frame_cache: dict[str, int] = Field(description="encoded frames kept, bytes, hits, misses")


class DatasetOut(_Out):
    name: str
    description: str
    has_ground_truth: bool


class LogInfo(_Out):
    name: str = Field(description="the file name, e.g. office.mcap")
    kind: Literal["runlog", "scenario", "invalid"]
    strategy: str | None
    dataset: str | None
    frames: int | None = Field(description="complete frames")
    complete: bool | None = Field(
        description="false: the file is cut short or damaged (the run did not finish, or the "
        "file ends early); `status` says where and why"
    )
    status: dict[str, Any] | None = Field(
        default=None,
        description="complete, cut short or damaged: state, frames, last_frame, "
        "expected_frames, reason, offset, size, headline (docs/formats.md)",
    )
    metrics: dict[str, Any] | None = Field(description="DESIGN.md §5 metrics of the run")
    size: int = Field(description="bytes")
    created: str = Field(description="ISO 8601")
    error: str | None = Field(description="why an invalid file is not readable")


class LogDetail(LogInfo):
    summary: dict[str, Any] | None = Field(
        description="what `bpda-slam inspect` shows: counts, classes, bytes per channel, ..."
    )
    config: dict[str, Any] | None = Field(description="the run's resolved configuration")


class CandidateOut(_Out):
    landmark: int | None = Field(description="null: the 'new landmark' hypothesis")
    d2: float | None
    prior: float
    log_geometric: float
    log_semantic: float
    posterior: float
    tempered_posterior: float


class AssociationOut(_Out):
    frame: int
    index: int
    decision: Literal["existing", "new", "rejected", "skipped"]
    landmark: int | None
    candidates: list[CandidateOut]
    entropy: float | None
    ambiguous: bool
    tempered: bool
    alpha_t: float | None
    position_world: list[float]
    gt_landmark: int | None
    has_gt: bool


class AssociationPage(_Out):
    log: str
    ambiguous: bool
    total: int = Field(description="records in all (ambiguous ones only with ambiguous=true)")
    offset: int
    limit: int
    items: list[AssociationOut]


class LandmarkOut(_Out):
    id: int
    position: list[float] = Field(description="mean (3,), world frame, m")
    covariance: list[float] = Field(description="3x3, row-major (9,)")
    class_probs: list[float]
    count: float
    status: Literal["tentative", "confirmed", "discarded"]
    created_frame: int
    last_seen_frame: int


class DetectionOut(_Out):
    index: int = Field(description="position in the frame's /detections list")
    position: list[float] = Field(description="(3,), body frame, m")
    covariance: list[float] = Field(description="3x3, row-major (9,)")
    class_probs: list[float]
    score: float | None
    gt_landmark: int | None


class PoseOut(_Out):
    frame: int
    translation: list[float]
    rotation: list[float] = Field(description="[qx, qy, qz, qw]")


class FrameStateOut(_Out):
    log: str
    frame: int
    num_frames: int
    stamp: float
    T_world_body: list[list[float]] = Field(description="4x4, as estimated online at this frame")
    T_world_body_gt: list[list[float]] | None
    trajectory: list[PoseOut] | None = Field(
        None, description="every pose up to this frame as believed then (trajectory=true)"
    )
    landmarks: list[LandmarkOut]
    landmarks_removed: list[int]
    detections: list[DetectionOut]
    associations: list[AssociationOut]
    timings: dict[str, float | None]


class PairRequest(BaseModel):
    """``POST /api/viewer/pair``: two run logs of the same inputs to show side by side."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"a": "gmm.mcap", "b": "nn.mcap"}]},
    )

    a: str = Field(min_length=1, max_length=255, description="the log shown (its map)")
    b: str = Field(min_length=1, max_length=255, description="the log drawn as the ghost")


class RunRequest(BaseModel):
    """``POST /api/runs``: what to run."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "dataset": "sim:office?frames=150",
                    "strategy": "bpda-gmm",
                    "overrides": {"tempering.enabled": False},
                }
            ]
        },
    )

    dataset: str = Field(
        min_length=1,
        max_length=512,
        description="a data set spec (GET /api/datasets, e.g. sim:office?frames=150) or the "
        "name of a log or scenario in the logs directory (its inputs are replayed)",
    )
    strategy: str = Field(
        "bpda-gmm", description="bpda-gmm | oracle | nn | jcbb | pda-fixed | maxmix-fixed"
    )
    overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="configuration overrides by dotted key, as `--set` (core/config.py)",
    )


class Progress(_Out):
    done: int
    total: int | None
    fraction: float


class RunStatus(_Out):
    id: str
    state: Literal["queued", "running", "done", "failed", "cancelled"]
    dataset: str
    strategy: str
    overrides: dict[str, Any]
    log: str = Field(description="the log the run writes (listed once the run is done)")
    log_available: bool
    cancel_requested: bool = False
    progress: Progress
    metrics: dict[str, Any] | None
    error: str | None
    warnings: list[str] = Field(
        default_factory=list,
        description="about the input, e.g. a scenario cut short: where and why (the run uses "
        "its frames up to the cut)",
    )
    created: str
    started: str | None
    finished: str | None
