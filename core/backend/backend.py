"""The back-end object (DESIGN.md §3; module docstring of :mod:`.`): its parameters, state
and the graph-building calls; the solving, estimates, recovery and closure factors are its
mixins."""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from ..config import BackendConfig
from ..types import Odometry
from .closure import _ClosureFactorsMixin
from .estimates import _EstimatesMixin
from .incremental import _IncrementalMixin
from .recording import BackendRecording, IsamSettings, RecordingISAM2
from .recovery import _RecoveryMixin
from .registry import (
    BackendError,
    RecoveryEvent,
    SemanticSpec,
    _adopts_final,
    _Entry,
    _index,
    _RegistryMixin,
)
from .solve import _ConvergedSolveMixin


class Backend(
    _RegistryMixin,
    _IncrementalMixin,
    _RecoveryMixin,
    _ConvergedSolveMixin,
    _ClosureFactorsMixin,
    _EstimatesMixin,
):
    """iSAM2 over poses, landmarks and max-mixture semantic factors (DESIGN.md §3).

    Takes plain arguments (:meth:`from_config` maps a ``BackendConfig``). The backend mode
    (coupled/decoupled/adaptive) is the caller's decision per factor:
    ``add_semantic_factor(..., decouple_pose=...)``. ``linearize_in_python`` chooses how
    semantic factors reach iSAM2 (module docstring); ``factorization`` is iSAM2's:
    ``"AUTO"`` (default: Cholesky, QR from the first indeterminate system on), ``"QR"`` or
    ``"CHOLESKY"`` (which reports long, well-posed pose chains as "nearly indeterminate",
    module docstring).

    Typical use, once per frame: :meth:`add_pose`, :meth:`add_landmark` for births,
    :meth:`add_semantic_factor` per associated detection, :meth:`remove_landmark` for
    discarded ones, then :meth:`update`; read :meth:`pose`, :meth:`landmarks`,
    :meth:`trajectory`. After the last frame, :meth:`finalize`.
    """

    def __init__(
        self,
        *,
        null_sigma_scale: float = 30.0,
        null_weight_floor: float = 0.01,
        prior_sigma_rot: float = 1e-3,
        prior_sigma_trans: float = 1e-3,
        relinearize_threshold: float = 0.01,
        relinearize_skip: int = 1,
        final_max_iterations: int = 20,
        final_tolerance: float = 1e-5,
        final_cost_tolerance: float = 1e-10,
        recovery_prior_sigma: float = 10.0,
        max_recovery_attempts: int = 10,
        linearize_in_python: bool = True,
        factorization: str = "AUTO",
    ) -> None:
        self.null_sigma_scale = float(null_sigma_scale)
        self.null_weight_floor = float(null_weight_floor)
        self.relinearize_threshold = float(relinearize_threshold)
        self.relinearize_skip = int(relinearize_skip)
        self.final_max_iterations = int(final_max_iterations)
        self.final_tolerance = float(final_tolerance)
        self.final_cost_tolerance = float(final_cost_tolerance)
        self.final_costs: list[float] = []  # total cost before and after each kept final step
        self.recovery_prior_sigma = float(recovery_prior_sigma)
        self.max_recovery_attempts = int(max_recovery_attempts)
        self.linearize_in_python = bool(linearize_in_python)
        self._prior_noise = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([prior_sigma_rot] * 3 + [prior_sigma_trans] * 3, dtype=float)
        )
        if factorization not in ("AUTO", "CHOLESKY", "QR"):
            raise BackendError(f"factorization must be AUTO, CHOLESKY or QR, got {factorization!r}")
        self._fallback_to_qr = factorization == "AUTO"
        self.factorization = "CHOLESKY" if factorization == "AUTO" else factorization
        self._params = gtsam.ISAM2Params()
        self._params.setFactorization(self.factorization)
        self._params.setRelinearizeThreshold(self.relinearize_threshold)
        self._params.relinearizeSkip = self.relinearize_skip
        self._isam = gtsam.ISAM2(self._params)

        self._entries: dict[int, _Entry] = {}
        self._next_handle = 0
        self._pending: dict[int, None] = {}  # ordered set of handles to submit
        self._pending_remove: list[int] = []  # iSAM2 slots
        self._refs: dict[int, set[int]] = {}  # key -> handles of factors referring to it
        self._isam_count: dict[int, int] = {}  # key -> factors (with a factor) involving it
        self._detections: dict[tuple[int, int], int] = {}
        self._identity_params: dict[tuple[int, int], tuple[float, float]] = {}

        self._frames: list[int] = []
        self._pose_pending: dict[int, gtsam.Pose3] = {}
        self._landmarks_known: set[int] = set()
        self._landmarks_in_isam: set[int] = set()
        self._landmark_hold: dict[int, np.ndarray] = {}  # values not (or no longer) in iSAM2
        self._dropped: set[int] = set()  # landmarks whose iSAM2 factor count reached zero
        self._removed_since_update: set[int] = set()
        self._estimate: gtsam.Values | None = None  # calculateEstimate() after the last update
        self._final: gtsam.Values | None = None  # finalize()'s result, until iSAM2 is used again
        self._delta: np.ndarray | None = None  # iSAM2's deltas after the last update
        self._isam_updates = 0  # updates of the current iSAM2 object (its relinearize_skip)
        self._stale = False  # registry re-weighted, iSAM2 not yet rebuilt (rescale_noise)

        self.recoveries = 0
        self.qr_fallbacks = 0  # AUTO: Cholesky found the system indeterminate, QR took over
        self.recovery_events: list[RecoveryEvent] = []
        self.update_ms: list[float] = []
        self.relinearized: list[int] = []  # semantic factors re-linearised per update
        self._recording: BackendRecording | None = None  # off: plain iSAM2 objects (record)

    @classmethod
    def from_config(cls, config: BackendConfig) -> Backend:
        """The back-end of a ``BackendConfig`` section (``mode`` and
        ``min_observations_to_couple`` are the estimator's: it decides ``decouple_pose``)."""
        return cls(
            null_sigma_scale=config.null_sigma_scale,
            null_weight_floor=config.null_weight_floor,
            prior_sigma_rot=config.prior_sigma_rot,
            prior_sigma_trans=config.prior_sigma_trans,
            relinearize_threshold=config.relinearize_threshold,
            relinearize_skip=config.relinearize_skip,
            final_max_iterations=config.final_max_iterations,
            final_tolerance=config.final_tolerance,
            final_cost_tolerance=config.final_cost_tolerance,
            recovery_prior_sigma=config.recovery_prior_sigma,
            factorization=config.factorization,
        )

    # ------------------------------------------------------------------ inspection
    @property
    def isam(self) -> gtsam.ISAM2:
        """The current iSAM2 object (replaced after a recovery); for inspection only."""
        self._adopt_final()
        return self._isam

    def record(self, recording: BackendRecording) -> None:
        """Record every GTSAM call of this back-end into ``recording`` from now on (its
        replay is the run's floor, :mod:`.recording`); only before the first update, so that
        the recording starts from an empty iSAM2."""
        if self._isam_updates or self._frames or self._recording is not None:
            raise BackendError("record: only a fresh back-end can be recorded, once")
        self._recording = recording
        self._isam = self._new_isam()

    def _new_isam(self) -> gtsam.ISAM2 | RecordingISAM2:
        """A fresh iSAM2 with the current parameters; wrapped when recording."""
        isam = gtsam.ISAM2(self._params)
        if self._recording is None:
            return isam
        return self._recording.wrap(isam, IsamSettings.of(self._params, self.relinearize_threshold))

    @property
    def frames(self) -> list[int]:
        """Frames with a pose, in order."""
        return list(self._frames)

    def num_factors(self) -> int:
        """Active factors (submitted or pending)."""
        return len(self._entries)

    def num_pending(self) -> int:
        """Factors added or re-built since the last :meth:`update` (not yet in iSAM2)."""
        return len(self._pending)

    def factor_graph(self) -> gtsam.NonlinearFactorGraph:
        """All active factors as one nonlinear graph (semantic factors as their exact
        ``CustomFactor``), for a batch solve or debugging."""
        graph = gtsam.NonlinearFactorGraph()
        for entry in self._entries.values():
            if entry.semantic is not None:
                graph.add(entry.semantic.state.to_gtsam())
            else:
                graph.add(entry.factor)
        return graph

    def semantic_factor(self, handle: int) -> SemanticSpec:
        """What the semantic factor ``handle`` was built from."""
        entry = self._entries.get(handle)
        if entry is None or entry.semantic is None:
            raise BackendError(f"no semantic factor with handle {handle}")
        return entry.semantic

    def detection_handles(self) -> dict[tuple[int, int], int]:
        """``(frame, detection_index) -> handle`` of every active semantic factor."""
        return dict(self._detections)

    # ------------------------------------------------------------------ building the graph
    @_adopts_final
    def add_pose(
        self, frame: int, T_world_body_init: np.ndarray, odometry: Odometry | None
    ) -> None:
        """Add ``X(frame)`` initialised at ``T_world_body_init`` (4x4).

        The first pose gets a prior at its initial value (``prior_sigma_rot``/``_trans``) and
        ``odometry`` is ignored; every later pose needs ``odometry`` and gets a
        ``BetweenFactorPose3`` from the previous frame with its covariance (GTSAM tangent
        order rx, ry, rz, tx, ty, tz). Frames must increase.
        """
        frame = int(frame)
        if self._frames and frame <= self._frames[-1]:
            raise BackendError(f"frame {frame}: frames must increase (last {self._frames[-1]})")
        T = np.asarray(T_world_body_init, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise BackendError(f"frame {frame}: initial pose must be a finite 4x4 matrix")
        try:
            pose = gtsam.Pose3(T)
        except (RuntimeError, ValueError) as exc:
            raise BackendError(f"frame {frame}: initial pose is not a rigid transform") from exc
        if not self._frames:
            factor = gtsam.PriorFactorPose3(X(frame), pose, self._prior_noise)
            self._register(_Entry((X(frame),), "prior", factor, (X(frame),)))
        else:
            if odometry is None:
                raise BackendError(f"frame {frame}: odometry is required after the first frame")
            noise = gtsam.noiseModel.Gaussian.Covariance(odometry.covariance)
            keys = (X(self._frames[-1]), X(frame))
            factor = gtsam.BetweenFactorPose3(*keys, gtsam.Pose3(odometry.T_prev_curr), noise)
            self._register(_Entry(keys, "odometry", factor, keys))
        self._frames.append(frame)
        self._pose_pending[frame] = pose

    @_adopts_final
    def add_landmark(self, j: int, p_world_init: np.ndarray) -> None:
        """Declare landmark ``L(j)`` initialised at ``p_world_init`` (3,). It enters iSAM2
        with the first factor that involves it."""
        j = int(j)
        if j in self._landmarks_known:
            raise BackendError(f"landmark {j} already exists")
        if j in self._removed_since_update:
            raise BackendError(f"landmark {j}: removed in this step; call update() before reuse")
        p = np.asarray(p_world_init, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise BackendError(f"landmark {j}: initial position must be a finite (3,) vector")
        self._landmarks_known.add(j)
        self._landmark_hold[j] = p.copy()

    @_adopts_final
    def add_semantic_factor(
        self,
        frame: int,
        detection_index: int,
        z: np.ndarray,
        R: np.ndarray,
        components: Sequence[tuple[int, float]],
        null_weight: float | None,
        decouple_pose: bool = False,
    ) -> int:
        """Add the max-mixture factor of one detection (DESIGN.md §3); returns its handle.

        ``components`` are ``(landmark id, weight)``, the dominant landmark first; each gets
        the detection covariance ``R`` (3x3, body frame) for the body-frame position ``z``.
        ``null_weight`` adds the null component on the dominant landmark (weight
        ``max(null_weight, null_weight_floor)``, covariance ``R * null_sigma_scale**2``);
        ``None`` builds the factor without one. ``decouple_pose`` zeroes the pose Jacobian.
        """
        frame, detection_index = int(frame), int(detection_index)
        where = f"frame {frame} detection {detection_index}"
        if not self._has_pose(frame):
            raise BackendError(f"frame {frame}: no pose for a semantic factor")
        if (frame, detection_index) in self._detections:
            raise BackendError(f"{where}: already has a factor")
        candidates = tuple((int(j), float(w)) for j, w in components)
        if not candidates:
            raise BackendError(f"{where}: no components")
        ids = [j for j, _ in candidates]
        if len(set(ids)) != len(ids):
            raise BackendError(f"{where}: repeated landmark in {ids}")
        for j in ids:
            if j not in self._landmarks_known:
                raise BackendError(f"{where}: unknown landmark {j}")
        spec = self._build(
            frame,
            detection_index,
            np.asarray(z, dtype=float),
            np.asarray(R, dtype=float),  # shape, symmetry, definiteness: checked by the factor
            candidates,
            None if null_weight is None else float(null_weight),
            bool(decouple_pose),
        )
        handle = self._register(self._semantic_entry(spec))
        self._detections[(frame, detection_index)] = handle
        return handle

    @_adopts_final
    def set_decouple_pose(self, handle: int, decouple_pose: bool) -> None:
        """Rebuild semantic factor ``handle`` with a new ``decouple_pose`` (e.g. the adaptive
        mode coupling a landmark once it has been seen often enough)."""
        spec = self.semantic_factor(handle)
        if spec.decouple_pose == bool(decouple_pose):
            return
        new = self._rebuilt(spec, decouple_pose=bool(decouple_pose))
        self._unregister(handle)
        self._register(self._semantic_entry(new), handle)

    @_adopts_final
    def remove_semantic_factor(self, handle: int) -> None:
        """Remove one semantic factor (its detection no longer constrains the graph)."""
        spec = self.semantic_factor(handle)
        self._unregister(handle)
        del self._detections[(spec.frame, spec.detection_index)]

    @_adopts_final
    def remove_landmark(self, j: int) -> list[tuple[int, int]]:
        """Remove ``L(j)`` and every factor that refers to it (DESIGN.md §2.7 discard).

        Factors where ``j`` was a non-dominant component are rebuilt without it; factors where
        it was dominant are removed and their ``(frame, detection_index)`` returned (those
        detections become rejected). Takes effect at the next :meth:`update`.
        """
        j = int(j)
        if j not in self._landmarks_known:
            raise BackendError(f"landmark {j} does not exist")
        rejected: list[tuple[int, int]] = []
        for handle in sorted(self._refs.get(L(j), ())):
            spec = self._entries[handle].semantic
            self._unregister(handle)
            if spec is None:  # a recovery prior on L(j)
                continue
            if spec.candidates[0][0] == j:
                del self._detections[(spec.frame, spec.detection_index)]
                rejected.append((spec.frame, spec.detection_index))
            else:
                kept = tuple(c for c in spec.candidates if c[0] != j)
                new = self._rebuilt(spec, candidates=kept)
                self._register(self._semantic_entry(new), handle)
        self._forget_landmark(j)
        return rejected

    @_adopts_final
    def merge_landmark(self, j: int, into: int) -> None:
        """Replace ``L(j)`` by ``L(into)`` in every factor and remove ``L(j)`` (a landmark merge).

        Each semantic factor that refers to ``j`` is rebuilt with ``into`` in its place; when
        both were components, one remains with the sum of their weights (capped at 1), in the
        position of the first. An identity (:meth:`add_identity`) is re-targeted, and dropped
        when it would join ``into`` with itself. Recovery priors on ``L(j)`` go with it. Takes
        effect at the next :meth:`update`.
        """
        j, into = int(j), int(into)
        for k in (j, into):
            if k not in self._landmarks_known:
                raise BackendError(f"landmark {k} does not exist")
        if j == into:
            raise BackendError(f"cannot merge landmark {j} into itself")
        for handle in sorted(self._refs.get(L(j), ())):
            entry = self._entries[handle]
            spec = entry.semantic
            self._unregister(handle)
            if entry.kind == "identity":  # a loop closure's identity follows the merge
                a, b = (into if _index(key) == j else _index(key) for key in entry.keys)
                sigma, kernel = self._identity_params[entry.keys]
                if a != b:
                    self._register(self._identity_entry(a, b, sigma, kernel), handle)
                continue
            if spec is None:  # a recovery prior on L(j)
                continue
            weights: dict[int, float] = {}
            for lm, w in spec.candidates:
                lm = into if lm == j else lm
                weights[lm] = min(1.0, weights.get(lm, 0.0) + w)
            new = self._rebuilt(spec, candidates=tuple(weights.items()))
            self._register(self._semantic_entry(new), handle)
        self._forget_landmark(j)

    def has_landmark(self, j: int) -> bool:
        """Is ``L(j)`` known (added and neither removed nor merged away)?"""
        return int(j) in self._landmarks_known

    @_adopts_final
    def rescale_noise(
        self, odometry_factor: np.ndarray, detection_scale: float, rebuild: bool = True
    ) -> None:
        """Re-weight every factor already in the graph for a new noise model (DESIGN.md
        §2.9, :mod:`.noise_calibration`): each odometry ``BetweenFactorPose3`` gets the
        covariance ``D Q D`` (``D = diag(odometry_factor)``, tangent order rx..tz) and each
        semantic factor the detection covariance ``detection_scale * R`` (its null component
        follows, being ``R`` times ``null_sigma_scale**2``).

        How: pending changes are submitted, the registry's factors are replaced in place and
        iSAM2 is rebuilt from the registry at the current estimate (as :meth:`reinitialize`
        does), not updated through factor removal. A new noise model changes every factor of
        the graph, so removing and re-adding them all through iSAM2 would re-eliminate the
        whole Bayes tree anyway, with the bookkeeping of a removal per factor; one batch
        elimination at the current estimate is the same result for less, and the estimator
        switches models only a few times per run. Later factors are built by the caller with
        the new model. ``rebuild=False`` (just before :meth:`finalize`, whose batch iterations
        work from the registry) defers the rebuild to the next use of iSAM2."""
        if self._pending or self._pending_remove or self._pose_pending:
            self._submit(refresh=False)
        d = np.asarray(odometry_factor, dtype=float).reshape(6)
        k = float(detection_scale)
        rescale_odometry = not np.all(d == 1.0)
        for entry in self._entries.values():
            if entry.kind == "odometry" and rescale_odometry:
                old = entry.factor
                cov = old.noiseModel().covariance() * d[:, None] * d[None, :]
                entry.factor = gtsam.BetweenFactorPose3(
                    *entry.keys, old.measured(), gtsam.noiseModel.Gaussian.Covariance(cov)
                )
            elif entry.semantic is not None and k != 1.0:
                spec = entry.semantic
                entry.semantic = self._build(
                    spec.frame,
                    spec.detection_index,
                    spec.z,
                    spec.R * k,
                    spec.candidates,
                    spec.null_weight,
                    spec.decouple_pose,
                )
                if not self.linearize_in_python:
                    entry.factor = entry.semantic.state.to_gtsam()
        if not self._frames:
            return
        if rebuild:
            self._relinearize_all()
        else:
            self._stale = True
