"""Typed boundaries of the estimator (DESIGN.md §1, §2.8).

Every array field states its shape and frame in its name or docstring and is checked on
construction, so a malformed input fails where it is made, not deep in the back-end.
Poses are 4x4 homogeneous matrices named ``T_<to>_<from>`` (``T_world_body`` maps body-frame
points into the world). Covariances of poses are 6x6 in GTSAM's tangent order
(rx, ry, rz, tx, ty, tz).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Generic, NamedTuple, Protocol, TypeVar, runtime_checkable

import numpy as np

_I3 = np.eye(3)
_I3.setflags(write=False)


class TypesError(ValueError):
    """A value handed to a core type has the wrong shape or is not finite."""


def _as_array(value: object, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise TypesError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise TypesError(f"{name}: contains NaN or infinite values")
    return arr


def is_spd(matrix: np.ndarray, tol: float = 1e-9) -> bool:
    """True when a square ``matrix`` is finite, symmetric (to ``tol`` relative to its largest
    entry) and positive definite (its Cholesky factorisation exists)."""
    m = np.asarray(matrix, dtype=float)
    if m.ndim != 2 or m.shape[0] != m.shape[1] or not np.isfinite(m).all():
        return False
    scale = max(1.0, float(np.abs(m).max()))
    if float(np.abs(m - m.T).max()) > tol * scale:
        return False
    try:
        np.linalg.cholesky(m)
    except np.linalg.LinAlgError:
        return False
    return True


class Decision(enum.Enum):
    """What the front-end did with one detection."""

    EXISTING = "existing"  # associated (softly) to existing landmark(s); dominant one recorded
    NEW = "new"  # a landmark was born from it
    REJECTED = "rejected"  # judged a false positive (oracle) or its landmark was discarded
    SKIPPED = "skipped"  # malformed detection, not used


class LandmarkStatus(enum.Enum):
    """Confirmation state of a landmark (DESIGN.md §2.7)."""

    TENTATIVE = "tentative"
    CONFIRMED = "confirmed"
    DISCARDED = "discarded"


class BackendMode(enum.Enum):
    """How semantic factors act on poses (DESIGN.md §3)."""

    COUPLED = "coupled"
    DECOUPLED = "decoupled"
    ADAPTIVE = "adaptive"


@dataclass(frozen=True)
class SensorModel:
    """Range and field of view of the object detector, when known (DESIGN.md §6 ``sensor``).

    The body frame looks along +x, with +y left and +z up.
    """

    max_range: float
    horizontal_fov_deg: float = 360.0
    vertical_fov_deg: float = 180.0

    def visible(self, p_body: np.ndarray) -> np.ndarray:
        """Boolean mask of which body-frame points ``(N, 3)`` the sensor can see."""
        p = np.atleast_2d(p_body)
        rng = np.linalg.norm(p, axis=1)
        ok = rng <= self.max_range
        if self.horizontal_fov_deg < 360.0:
            az = np.degrees(np.abs(np.arctan2(p[:, 1], p[:, 0])))
            ok &= az <= 0.5 * self.horizontal_fov_deg
        if self.vertical_fov_deg < 180.0:
            el = np.degrees(np.abs(np.arctan2(p[:, 2], np.linalg.norm(p[:, :2], axis=1))))
            ok &= el <= 0.5 * self.vertical_fov_deg
        return ok


@dataclass(frozen=True)
class Odometry:
    """Relative motion ``T_prev_curr`` (4x4) with its 6x6 tangent-space covariance.

    For frame 0, ``T_prev_curr`` is the initial pose in the world (DESIGN.md §6).
    """

    T_prev_curr: np.ndarray
    covariance: np.ndarray

    def __post_init__(self) -> None:
        T = _as_array(self.T_prev_curr, (4, 4), "odometry.delta")
        R = T[:3, :3]
        # np.allclose(R R^T, I, atol=1e-6) written out (its rtol 1e-5 included): a third of
        # the cost of building a simulated frame went into np.allclose's generality
        if (
            not (np.abs(R @ R.T - _I3) <= 1e-6 + 1e-5 * _I3).all()
            or abs(np.linalg.det(R) - 1) > 1e-6
        ):
            raise TypesError("odometry.delta: rotation is not orthonormal")
        cov = _as_array(self.covariance, (6, 6), "odometry.covariance")
        if not is_spd(cov):
            raise TypesError("odometry.covariance: not symmetric positive definite")
        object.__setattr__(self, "T_prev_curr", T)
        object.__setattr__(self, "covariance", cov)


@dataclass(frozen=True)
class Detection:
    """One object detection in the body frame (DESIGN.md §1).

    ``position`` (3,) metres in the body frame, ``covariance`` (3, 3), ``class_probs`` (K,)
    summing to 1. ``gt_landmark`` is the ground-truth id in synthetic or annotated data
    (``None`` for a false positive or when unknown: see ``has_gt``). ``source_index`` is the
    detection's position in its frame's list in the source file when a reader skipped
    malformed detections before it (the export's ``associations[*].index``, DESIGN.md §6);
    ``None`` means its position in ``Frame.detections``.
    """

    position: np.ndarray
    covariance: np.ndarray
    class_probs: np.ndarray
    score: float | None = None
    gt_landmark: int | None = None
    has_gt: bool = False
    source_index: int | None = None

    def __post_init__(self) -> None:
        pos = _as_array(self.position, (3,), "position")
        cov = _as_array(self.covariance, (3, 3), "covariance")
        if not is_spd(cov):
            raise TypesError("covariance: not symmetric positive definite")
        probs = np.asarray(self.class_probs, dtype=float)
        if probs.ndim != 1 or probs.size == 0:
            raise TypesError(f"class_probs: expected a vector, got shape {probs.shape}")
        if not np.all(np.isfinite(probs)):
            raise TypesError("class_probs: contains NaN or infinite values")
        if np.any(probs < 0) or abs(float(probs.sum()) - 1.0) > 1e-3:
            raise TypesError(
                f"class_probs: must be non-negative and sum to 1 (sum {probs.sum():.6g})"
            )
        object.__setattr__(self, "position", pos)
        object.__setattr__(self, "covariance", 0.5 * (cov + cov.T))
        object.__setattr__(self, "class_probs", probs / probs.sum())

    @classmethod
    def batch(
        cls,
        positions: np.ndarray,
        covariances: np.ndarray,
        class_probs: np.ndarray,
        scores: np.ndarray | None = None,
        gt_landmarks: np.ndarray | None = None,
        has_gt: bool = False,
    ) -> tuple[Detection, ...]:
        """``N`` detections from stacked arrays ``(N, 3)``, ``(N, 3, 3)``, ``(N, K)``, checked
        as the constructor checks one (same rules, vectorised: one Cholesky of the stack);
        ``gt_landmarks`` ``(N,)`` with ``-1`` for none. A detection that fails is reported by
        the constructor's own error, prefixed with its index in the batch."""
        pos = np.asarray(positions, dtype=float)
        cov = np.asarray(covariances, dtype=float)
        probs = np.asarray(class_probs, dtype=float)
        n = len(pos)
        if not (
            pos.shape == (n, 3)
            and cov.shape == (n, 3, 3)
            and probs.ndim == 2
            and len(probs) == n
            and probs.shape[1] > 0
        ):
            raise TypesError(
                f"detections: expected (N, 3), (N, 3, 3), (N, K) arrays, got {pos.shape}, "
                f"{cov.shape}, {probs.shape}"
            )
        ok = bool(np.isfinite(pos).all() and np.isfinite(cov).all()) and bool(
            np.isfinite(probs).all() and (probs >= 0).all()
        )
        if ok and n:
            sums = probs.sum(axis=1)
            scale = np.maximum(1.0, np.abs(cov).max(axis=(1, 2)))
            asym = np.abs(cov - np.transpose(cov, (0, 2, 1))).max(axis=(1, 2))
            ok = bool((np.abs(sums - 1.0) <= 1e-3).all() and (asym <= 1e-9 * scale).all())
            if ok:
                try:
                    np.linalg.cholesky(cov)
                except np.linalg.LinAlgError:
                    ok = False
        if not ok:  # find the culprit and raise its own error
            for i in range(n):
                try:
                    cls(pos[i], cov[i], probs[i])
                except TypesError as exc:
                    raise TypesError(f"detection {i}: {exc}") from None
            raise AssertionError("the batch failed a check that no single detection fails")
        sym = 0.5 * (cov + np.transpose(cov, (0, 2, 1)))
        norm = probs / probs.sum(axis=1, keepdims=True) if n else probs
        gts = [-1] * n if gt_landmarks is None else np.asarray(gt_landmarks).tolist()
        score_list = [None] * n if scores is None else np.asarray(scores, dtype=float).tolist()
        flag = bool(has_gt)
        new = object.__new__
        out = []
        # the fields go straight into each instance's __dict__ (what object.__setattr__ on a
        # frozen dataclass does, one call per detection instead of one per field)
        for p, c, q, score, g in zip(pos, sym, norm, score_list, gts, strict=True):
            d = new(cls)
            d.__dict__.update(
                position=p,
                covariance=c,
                class_probs=q,
                score=score,
                gt_landmark=None if g < 0 else int(g),
                has_gt=flag,
                source_index=None,
            )
            out.append(d)
        return tuple(out)


@dataclass(frozen=True)
class Frame:
    """Everything the estimator receives at one time step (DESIGN.md §1)."""

    index: int
    stamp: float
    odometry: Odometry
    detections: tuple[Detection, ...] = ()
    T_world_body_gt: np.ndarray | None = None
    skipped_detections: int = 0  # malformed detections dropped by the reader, counted here

    def __post_init__(self) -> None:
        if self.index < 0:
            raise TypesError(f"frame index must be >= 0, got {self.index}")
        if not np.isfinite(self.stamp):
            raise TypesError("stamp: not finite")
        if self.T_world_body_gt is not None:
            object.__setattr__(
                self, "T_world_body_gt", _as_array(self.T_world_body_gt, (4, 4), "gt pose")
            )


@dataclass(frozen=True)
class GroundTruthLandmark:
    """A ground-truth landmark: ``position`` (3,) world, ``class_index`` into the class names."""

    id: int
    position: np.ndarray
    class_index: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _as_array(self.position, (3,), "landmark position"))


@runtime_checkable
class Dataset(Protocol):
    """A source of frames: length, frames by index, class names, optional ground truth."""

    name: str
    class_names: tuple[str, ...]
    sensor: SensorModel | None
    ground_truth_landmarks: tuple[GroundTruthLandmark, ...] | None

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Frame: ...

    def __iter__(self) -> Iterator[Frame]: ...


class Candidate(NamedTuple):
    """One hypothesis of an association (DESIGN.md §2.8).

    Likelihoods are stored as natural logs (densities underflow); ``prior``, ``posterior`` and
    ``tempered_posterior`` are normalised probabilities over the candidates plus "new".
    ``landmark`` is ``None`` for the "new landmark" hypothesis.

    Records and their candidates are immutable named tuples rather than frozen dataclasses:
    the estimator makes one record and a few candidates per detection, and a frozen
    dataclass's ``__init__`` costs five times as much (docs/benchmarks.md).
    """

    landmark: int | None
    d2: float
    prior: float
    log_geometric: float
    log_semantic: float
    posterior: float
    tempered_posterior: float


class AssociationRecord(NamedTuple):
    """The full account of one decision (DESIGN.md §2.8).

    ``candidates`` lists the gated existing landmarks and, last, the "new" hypothesis.
    ``landmark`` is the landmark the detection went to (the dominant one, or the one born);
    ``None`` when skipped. ``entropy`` is normalised to [0, 1] over the hypotheses.
    """

    frame: int
    index: int
    decision: Decision
    landmark: int | None
    candidates: tuple[Candidate, ...]
    entropy: float
    ambiguous: bool
    tempered: bool
    alpha_t: float
    position_world: np.ndarray
    gt_landmark: int | None = None
    has_gt: bool = False

    @property
    def weights(self) -> np.ndarray:
        """The final (tempered when tempering fired) posterior over ``candidates``."""
        return np.array([c.tempered_posterior for c in self.candidates])


class LandmarkState(NamedTuple):
    """A semantic Gaussian as the estimator holds it (DESIGN.md §1): world mean ``(3,)``,
    covariance ``(3, 3)``, Dirichlet pseudo-counts ``(K,)``, soft count ``n``. A named tuple
    like :class:`AssociationRecord`: every step snapshots each landmark it changed."""

    id: int
    mean: np.ndarray
    covariance: np.ndarray
    class_counts: np.ndarray
    count: float
    status: LandmarkStatus
    created_frame: int
    last_seen_frame: int

    @property
    def class_probs(self) -> np.ndarray:
        return self.class_counts / self.class_counts.sum()


class ExistenceEvent(enum.Enum):
    """What moved a tentative landmark's existence log-odds (docs/design-existence.md §2-§4)."""

    BIRTH = "birth"  # the prior log(lambda_b / lambda_c)
    SIGHTING = "sighting"  # detections went to it in a frame where it was predicted visible
    MISS = "miss"  # predicted visible, no detection: log(1 - P_D)
    MERGE = "merge"  # another landmark's sighting evidence joined it


class ExistenceUpdate(NamedTuple):
    """One change of a tentative landmark's existence (docs/design-existence.md): in
    ``frame``, ``event`` added ``delta`` to the log-odds, leaving ``log_odds``; ``weight`` is the
    summed association weight of the frame's detections (at most 1; 0 for a miss, the merged
    landmark's sightings for a merge); ``status`` is the landmark's status after it (confirmed:
    this update confirmed it; discarded: it fell to ``p_discard``); ``merged_from`` the id that
    was merged in (``MERGE`` only)."""

    frame: int
    landmark: int
    event: ExistenceEvent
    delta: float
    log_odds: float
    weight: float
    status: LandmarkStatus
    merged_from: int | None = None

    @property
    def probability(self) -> float:
        """``P(exists) = 1 / (1 + exp(-log_odds))``."""
        return 1.0 / (1.0 + math.exp(-min(max(self.log_odds, -700.0), 700.0)))


class ExistenceStatistics(NamedTuple):
    """The sensor statistics the existence rule had learned after a frame
    (docs/design-existence.md §5): ``p_detect`` (global) and ``p_detect_by_class`` (K,), the
    clutter detections and new landmarks per frame, the birth prior's log-odds."""

    p_detect: float
    p_detect_by_class: np.ndarray
    clutter_per_frame: float
    births_per_frame: float
    birth_log_odds: float


@dataclass(frozen=True)
class Timings:
    """Per-step wall-clock costs in milliseconds."""

    frontend_ms: float
    backend_ms: float


@dataclass(frozen=True)
class StepResult:
    """What ``Estimator.step`` returns for one frame.

    ``changed_frames`` (M,) and ``changed_poses`` (M, 4, 4) are the trajectory poses whose
    estimate changed in this step (always including the current frame); ``T_world_body`` is
    the current pose. ``landmarks_changed`` are the landmark states that changed (including
    births and status changes); ``landmarks_removed`` the ids discarded in this step.
    """

    frame: int
    stamp: float
    T_world_body: np.ndarray
    associations: tuple[AssociationRecord, ...]
    landmarks_changed: tuple[LandmarkState, ...]
    landmarks_removed: tuple[int, ...]
    changed_frames: np.ndarray
    changed_poses: np.ndarray
    timings: Timings
    skipped_detections: int = 0
    backend_recoveries: int = 0
    rejected: tuple[tuple[int, int], ...] = field(default_factory=tuple)
    """(frame, index) of earlier detections whose landmark was discarded in this step."""
    existence: tuple[ExistenceUpdate, ...] = ()
    """The step's changes of tentative landmarks' existence (``landmarks.rule = existence``)."""
    sensor_statistics: ExistenceStatistics | None = None
    """The learned ``P_D``, clutter and birth rates after the step (rule = existence)."""
    loop_closures: tuple[dict[str, object], ...] = field(default_factory=tuple)
    """The loop-closure records of this step (docs/loop-closure.md "Records"): each candidate
    judged (``kind: "candidate"``) and each closure accepted, reinforced or rejected
    (``kind: "event"``), as JSON-ready mappings."""


class Sink(Protocol):
    """A subscriber of the pipeline: the run log, the viewer, the service's broadcaster."""

    def on_start(self, dataset: Dataset, config: dict) -> None: ...

    def on_step(self, result: StepResult) -> None: ...

    def on_finish(self, summary: RunSummary) -> None: ...


@dataclass(frozen=True)
class RunSummary:
    """The converged result after the last frame (DESIGN.md §3, §6 export)."""

    frames: np.ndarray  # (N,) frame indices
    stamps: np.ndarray  # (N,)
    trajectory: np.ndarray  # (N, 4, 4) converged T_world_body
    online_trajectory: np.ndarray  # (N, 4, 4) the per-frame (online) estimates
    landmarks: tuple[LandmarkState, ...]  # confirmed landmarks, final
    associations: tuple[tuple[int, int, int | None], ...]  # (frame, index, landmark|None)
    frontend_ms: np.ndarray
    backend_ms: np.ndarray
    skipped_detections: int
    backend_recoveries: int
    runtime_s: float
    config: dict
    extra: dict = field(default_factory=dict)


def frames_of(dataset: Sequence[Frame] | Dataset) -> Iterator[Frame]:
    """Iterate the frames of a data set in order."""
    yield from iter(dataset)


_E = TypeVar("_E", bound=enum.Enum)


class EnumCodes(Generic[_E]):
    """One small-integer code per member of an enum, in declaration order: the one code table
    of every flat-array encoding of records (the run-log writer process, its reader, the
    viewer's step deltas). ``members[code]`` is the member, ``code[member]`` its code."""

    def __init__(self, kind: type[_E]) -> None:
        self.members: tuple[_E, ...] = tuple(kind)
        self.code: dict[_E, int] = {m: i for i, m in enumerate(self.members)}


DECISION_CODES = EnumCodes(Decision)
LANDMARK_STATUS_CODES = EnumCodes(LandmarkStatus)
EXISTENCE_EVENT_CODES = EnumCodes(ExistenceEvent)
