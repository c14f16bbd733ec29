"""iSAM2 back-end with max-mixture semantic factors (DESIGN.md §3).

Variables are ``X(t)`` (Pose3, one per frame) and ``L(j)`` (Point3, one per landmark). The
first pose gets a prior, every later pose a ``BetweenFactorPose3`` from the previous one, and
every associated detection one max-mixture semantic factor (:mod:`.factors`). Each
:meth:`Backend.update` submits only what was added, removed or re-linearised since the
previous one: a fresh ``NonlinearFactorGraph`` and ``Values`` per step, removals through
iSAM2's remove-indices argument (STYLE.md "Clean incremental GTSAM updates").

**How semantic factors reach iSAM2.** A ``gtsam.CustomFactor`` evaluated by iSAM2 costs time
proportional to the *whole* estimate on every call: the Python binding copies iSAM2's
``Values`` (all poses and landmarks) into a new Python object for each callback (measured:
0.4 ms per call with 1,000 poses in iSAM2, 2 ms with 5,000, 13 ms with 20,000; a built-in
factor costs microseconds). So by default (``linearize_in_python=True``) the back-end
linearises each semantic factor itself, on Python-owned copies of iSAM2's linearisation point,
and gives iSAM2 the result as a ``gtsam.LinearContainerFactor`` (C++: iSAM2 moves its
right-hand side with the variables, first order, without calling Python). The max-mixture
rule "at every linearisation the cheapest component wins" is kept by re-linearising, in every
update, the semantic factors of exactly the variables iSAM2 relinearises in it (read from its
deltas before the update; :meth:`Backend._refresh_relinearized`), at iSAM2's new
linearisation point: the same dynamics as a ``CustomFactor`` in iSAM2 (measured: the same
number of relinearised variables per update). :meth:`Backend.finalize` re-linearises
everything, so the exported estimate is the batch optimum (to 1e-7 in the tests). The linear
factor involves only the winning component's keys (``[X(t), L(j)]``, or ``[L(j)]`` when
decoupled): a landmark that wins nowhere is simply not in iSAM2 (it cannot make the system
indeterminate) and keeps its last value until it wins somewhere. ``linearize_in_python=False``
puts the ``CustomFactor`` itself in iSAM2 (the reference behaviour, fine for small problems).

**Landmark bookkeeping.** A landmark's value lives in iSAM2 only while some submitted factor
involves it; iSAM2 drops a variable together with its last factor, so a landmark that loses
all of them (its factors removed with another landmark, or it stopped winning) keeps its last
estimate here and is re-inserted when a factor involves it again. A landmark added with no
factor waits the same way (iSAM2 would accept the value, but nothing would constrain it).

**Robustness.** An update that GTSAM finds indeterminate or too poorly conditioned
("Indeterminant linear system detected while working near variable ..."; GTSAM 4.3 spells it
"Indeterminate") never ends the run. A failed ``ISAM2.update`` has already inserted the new
factors (at slots it never reported) and lost part of its Bayes tree, so that object is not
trusted again: the back-end adds a weak prior (``recovery_prior_sigma``, at the variable's
current value) on the variables it diagnoses (:meth:`Backend._diagnose`) and rebuilds iSAM2
from its registry of active factors, at the failed object's linearisation point (valid: it
only moves by relinearisation with the previous, successful delta). Each prior is one
``RecoveryEvent`` and one count of ``recoveries``; the priors stay (they go with their
landmark). A long open trajectory is a real case with GTSAM's default Cholesky
factorisation: an odometry-only chain of 5,000 poses is reported "nearly indeterminate" in
one batch (~3,400 incrementally), and a 2,000-frame corridor with landmarks needed 45
recoveries from frame 754 on. iSAM2 with QR factorisation solved all of these without one,
but QR costs about four times as much per update as Cholesky on a revisiting indoor map
(measured on ``sim:office``: 27 ms against 7 ms mean update). So the default
``factorization="AUTO"`` factorises with Cholesky and, the first time GTSAM reports an
indeterminate system, rebuilds iSAM2 with QR from the registry (no prior added) and keeps QR
for the rest of the run (``qr_fallbacks`` counts it); weak priors are the next step only if
QR fails too. ``"CHOLESKY"`` and ``"QR"`` fix one factorisation for the whole run.
"""

from __future__ import annotations

import bisect
import functools
import re
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from .config import BackendConfig
from .factors import (
    DetectionFactor,
    FactorError,
    MaxMixtureFactor,
    detection_table,
    linearize_detections,
    linearize_table,
    table_costs,
)
from .types import Odometry

_LANDMARK_CHR = ord("l")
_CHR_SHIFT = 56  # gtsam.Symbol keys: the character in the top byte, the index below
_INDEX_MASK = (1 << _CHR_SHIFT) - 1
_INDETERMINATE = re.compile(r"indetermina(?:n)?te", re.IGNORECASE)
_NEAR_VARIABLE = re.compile(r"near variable\s+(\d+)")


_M = TypeVar("_M", bound=Callable[..., Any])

# Levenberg-Marquardt damping of the final solve (Backend._batch_iterations)
_LAMBDA_INITIAL = 1e-3
_LAMBDA_MIN = 1e-6  # a kept damped step lowers lambda; below this plain Gauss-Newton again
_LAMBDA_MAX = 1e8  # no descent up to this: the estimate is a local optimum of the model
_MIN_DIAGONAL = 1e-6  # Marquardt scaling floor for a variable the Hessian barely constrains
_TINY = 1e-300
_UNIT = {d: gtsam.noiseModel.Unit.Create(d) for d in (3, 6)}


def _adopts_final(method: _M) -> _M:
    """A :class:`Backend` method that changes the graph or uses iSAM2: after
    :meth:`Backend.finalize`, iSAM2 is first rebuilt at the final estimate
    (:meth:`Backend._adopt_final`), so that pending changes refer to its factors."""

    @functools.wraps(method)
    def wrapper(self: Backend, *args: Any, **kwargs: Any) -> Any:
        self._adopt_final()
        return method(self, *args, **kwargs)

    return wrapper  # type: ignore[return-value]


class BackendError(RuntimeError):
    """Misuse of the back-end (unknown frame or landmark, duplicate detection) or an iSAM2
    failure the back-end could not recover from."""


@dataclass(frozen=True)
class RecoveryEvent:
    """One recovery from an ill-posed update: the latest frame, the variable that received a
    weak prior (``"l12"``, ``"x5"``) and why (GTSAM's message, shortened)."""

    frame: int
    key: str
    reason: str


@dataclass(frozen=True, slots=True)
class SemanticSpec:
    """What a semantic factor was built from, kept so it can be rebuilt without a landmark."""

    frame: int
    detection_index: int
    z: np.ndarray
    R: np.ndarray
    candidates: tuple[tuple[int, float], ...]
    null_weight: float | None
    decouple_pose: bool
    factor: DetectionFactor

    @property
    def state(self) -> MaxMixtureFactor:
        """The factor's :class:`MaxMixtureFactor` (built on first use)."""
        return self.factor.state


@dataclass(slots=True)
class _Entry:
    keys: tuple[int, ...]  # every variable the factor refers to (bookkeeping, removal)
    kind: str  # "prior" | "odometry" | "semantic" | "recovery" | "identity"
    factor: gtsam.NonlinearFactor | None = None  # what iSAM2 holds; None: linearise first
    isam_keys: tuple[int, ...] = ()  # the keys of ``factor``
    semantic: SemanticSpec | None = None
    index: int | None = None  # iSAM2 factor slot; None until submitted
    winner: int = -1  # the max-mixture component linearised (python linearisation)


def _is_indeterminate(exc: BaseException) -> bool:
    return _INDETERMINATE.search(str(exc)) is not None


def _key_name(key: int) -> str:
    return gtsam.DefaultKeyFormatter(key)


def _short(message: str) -> str:
    text = " ".join(message.split())
    return text.split(" Thrown when")[0][:200]


def _is_landmark(key: int) -> bool:
    return key >> _CHR_SHIFT == _LANDMARK_CHR


def _index(key: int) -> int:
    return key & _INDEX_MASK


class Backend:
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

    @_adopts_final
    def add_identity(self, j: int, k: int, sigma: float, kernel: float) -> int:
        """A reversible landmark identity ``L(j) == L(k)`` (a loop closure's pair,
        docs/loop-closure.md "Reversible"): a ``BetweenFactorPoint3`` with measurement zero,
        isotropic ``sigma`` (m) and a Geman-McClure kernel of width ``kernel`` (whitened
        units), whose weight falls towards zero when the rest of the graph pulls the two
        apart. Returns its handle (:meth:`remove_factor`). A merge of either landmark
        re-targets it (:meth:`merge_landmark`); the removal of either removes it."""
        j, k = int(j), int(k)
        for m in (j, k):
            if m not in self._landmarks_known:
                raise BackendError(f"identity: landmark {m} does not exist")
        if j == k:
            raise BackendError(f"identity: landmark {j} with itself")
        return self._register(self._identity_entry(j, k, float(sigma), float(kernel)))

    def _identity_entry(self, j: int, k: int, sigma: float, kernel: float) -> _Entry:
        noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.GemanMcClure.Create(kernel),
            gtsam.noiseModel.Isotropic.Sigma(3, sigma),
        )
        keys = (L(j), L(k))
        factor = gtsam.BetweenFactorPoint3(*keys, np.zeros(3), noise)
        entry = _Entry(keys, "identity", factor, keys)
        self._identity_params[keys] = (sigma, kernel)
        return entry

    def has_landmark(self, j: int) -> bool:
        """Is ``L(j)`` known (added and neither removed nor merged away)?"""
        return int(j) in self._landmarks_known

    def has_factor(self, handle: int) -> bool:
        """Is ``handle`` an active factor (not removed with a landmark)?"""
        return handle in self._entries

    @_adopts_final
    def remove_factor(self, handle: int) -> None:
        """Remove a non-semantic factor added by handle (an identity, :meth:`add_identity`)."""
        entry = self._entries.get(handle)
        if entry is None or entry.semantic is not None:
            raise BackendError(f"no removable factor with handle {handle}")
        self._unregister(handle)

    def identity_residual(self, handle: int) -> float:
        """Whitened distance ``|L(j) - L(k)| / sigma`` of identity ``handle`` at the current
        estimate (the kernel's weight is ``(c^2 / (c^2 + r^2))^2``)."""
        entry = self._entries.get(handle)
        if entry is None or entry.kind != "identity":
            raise BackendError(f"no identity factor with handle {handle}")
        sigma, _ = self._identity_params[entry.keys]
        p = self.landmarks([_index(k) for k in entry.keys])
        return float(np.linalg.norm(p[0] - p[1]) / sigma)

    @_adopts_final
    def reinitialize(self, poses: dict[int, np.ndarray], landmarks: dict[int, np.ndarray]) -> None:
        """Move the linearisation point of the given poses (4x4) and landmarks (3,) and
        re-linearise every factor there (a loop closure after drift, :mod:`.revisit`).

        Pending changes are submitted first; then iSAM2 is rebuilt from the registry with
        every semantic factor linearised at the new point, so each max-mixture factor picks
        its winning component where the corrected estimate puts its variables (DESIGN.md §3),
        not where the drifted one did. Costs one batch elimination.
        """
        if self._pending or self._pending_remove or self._pose_pending:
            self._submit(refresh=False)
        est = gtsam.Values(self._current_estimate())
        for frame, T in poses.items():
            key = X(int(frame))
            if not est.exists(key):
                raise BackendError(f"reinitialize: no pose for frame {frame}")
            est.update(key, gtsam.Pose3(np.asarray(T, dtype=float)))
        for j, p in landmarks.items():
            j = int(j)
            p = np.asarray(p, dtype=float)
            if est.exists(L(j)):
                est.update(L(j), p)
            elif j in self._landmark_hold:
                self._landmark_hold[j] = p.copy()
            else:
                raise BackendError(f"reinitialize: landmark {j} does not exist")
        self._estimate = est
        self._relinearize_all()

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

    def odometry_covariance(self, frame: int) -> np.ndarray:
        """The covariance (6, 6) of the odometry factor that ends at ``frame`` (inspection)."""
        key = X(int(frame))
        for h in self._refs.get(key, ()):
            entry = self._entries[h]
            if entry.kind == "odometry" and entry.keys[1] == key:
                return np.asarray(entry.factor.noiseModel().covariance())
        raise BackendError(f"frame {frame}: no odometry factor ends there")

    # ------------------------------------------------------------------ solving
    @_adopts_final
    def update(self) -> float:
        """Submit what was added, removed or needs re-linearising since the last update;
        returns the milliseconds spent. Recovers from an indeterminate system (module
        docstring), recording the event."""
        t0 = time.perf_counter()
        if self._stale:
            self._stale = False
            self._relinearize_all()
        self._submit(refresh=True)
        ms = 1e3 * (time.perf_counter() - t0)
        self.update_ms.append(ms)
        return ms

    @_adopts_final
    def finalize(self) -> int:
        """Iterate until the estimate changes by less than ``final_tolerance`` (max abs change
        of a rotation entry, a translation or a landmark coordinate) or
        ``final_max_iterations`` (DESIGN.md §3); returns the iterations used. Pending changes
        are submitted first (not counted).

        With python linearisation each iteration linearises every factor at the current
        estimate (each semantic factor choosing its winner there) and solves the whole linear
        system (:meth:`_batch_iterations`): a Gauss-Newton step, kept only if it lowers the
        total cost, else Levenberg-Marquardt damped until it does. The result never costs
        more than the incremental estimate it starts from and is a local optimum of the final
        graph (the batch optimum to 1e-7 in the tests) when the iterations converge. The
        result is what the estimates report; iSAM2 itself is rebuilt at it only if the
        back-end is used again (:meth:`_adopt_final`). An indeterminate system falls back to
        rebuilding iSAM2 at every iteration, which recovers (module docstring). With
        ``CustomFactor`` semantic factors it is plain ``isam.update()`` calls, which stop
        short: iSAM2 never relinearises a variable whose delta is below
        ``relinearize_threshold``, leaving the estimate about ``threshold**2`` (1e-4 at 0.01)
        from the optimum.
        """
        if self._pending or self._pending_remove or self._pose_pending:
            self.update()
        if not self._frames:
            return 0
        if self._stale and not self.linearize_in_python:
            self._relinearize_all()
        if self.linearize_in_python:
            try:
                return self._batch_iterations()
            except RuntimeError as exc:
                if not _is_indeterminate(exc):
                    raise BackendError(
                        f"final iterations failed after frame {self._last_frame()}: "
                        f"{_short(str(exc))}"
                    ) from exc
        prev = self._estimate_arrays()
        for it in range(1, self.final_max_iterations + 1):
            if self.linearize_in_python:
                self._relinearize_all()
            else:  # a rebuild would call every CustomFactor, each call costing O(N) here
                self._submit(refresh=False)
            cur = self._estimate_arrays()
            change = _max_change(prev, cur)
            prev = cur
            if change < self.final_tolerance:
                return it
        return self.final_max_iterations

    def _batch_iterations(self) -> int:
        """A descent solve of the whole graph outside iSAM2 (DESIGN.md §3), started from the
        incremental estimate: per iteration the odometry and prior factors linearised by
        GTSAM, the semantic factors by :func:`.linearize_table` (bare Jacobian factors), one
        multifrontal solve, one retraction: Gauss-Newton, the same linear system as
        rebuilding iSAM2 at every iteration without building an iSAM2.

        A step is kept only when it lowers the total cost (:meth:`_total_cost`: the GTSAM
        factors' ``error`` plus each semantic factor's ``0.5*||e_k||^2 + (c_k - c_min)`` at
        its winning component). Otherwise the same linearisation is solved again with
        Levenberg-Marquardt damping ``lambda * diag(H)`` (Marquardt's scaling, one prior-like
        Jacobian factor per variable), ``lambda`` raised tenfold until the cost goes down
        and lowered tenfold after each kept damped step (back to plain Gauss-Newton below
        ``_LAMBDA_MIN``). So every kept step lowers the cost and the result never costs more
        than the incremental estimate; when plain Gauss-Newton lowers the cost at every step
        the iterations are exactly the former ones. Stops when the estimate changes by less
        than ``final_tolerance``, when the cost falls by less than ``final_cost_tolerance``
        relative to it, when no ``lambda`` up to ``_LAMBDA_MAX`` lowers the cost (a local
        optimum of the linearisation's model) or after ``final_max_iterations``. Sets
        :attr:`final_costs` (the cost before and after each kept step). Raises GTSAM's error
        on an indeterminate undamped first system (nothing is changed)."""
        est = gtsam.Values(self._current_estimate())
        semantic = [e for e in self._entries.values() if e.semantic is not None]
        for entry in semantic:  # held landmarks a component refers to
            self._working_values(est, entry.keys)
        others = gtsam.NonlinearFactorGraph()
        for entry in self._entries.values():
            if entry.semantic is None and entry.factor is not None:
                others.add(entry.factor)
        table = detection_table([e.semantic.factor for e in semantic]) if semantic else None
        prev = _arrays(est)
        cost = self._total_cost(others, table, est)
        costs = [cost]
        lam = 0.0
        used = self.final_max_iterations
        for it in range(1, self.final_max_iterations + 1):
            linear = others.linearize(est)
            if table is not None:  # the table does not depend on the estimate: built once
                for lin in linearize_table(table, est, containers=False):
                    linear.add(lin.factor)
            diagonal: dict[int, np.ndarray] | None = None
            accepted = False
            while True:
                if lam > 0.0:
                    if diagonal is None:
                        diagonal = _hessian_diagonal(linear)
                    system = _damped(linear, diagonal, lam)
                else:
                    system = linear
                candidate = est.retract(system.optimize())
                cur = _arrays(candidate)
                change = _max_change(prev, cur)
                new_cost = self._total_cost(others, table, candidate)
                if new_cost <= cost:
                    accepted = True
                    if lam > 0.0:
                        lam = 0.0 if lam / 10.0 < _LAMBDA_MIN else lam / 10.0
                    break
                if change < self.final_tolerance:  # a step this small: converged
                    break
                lam = _LAMBDA_INITIAL if lam == 0.0 else 10.0 * lam
                if lam > _LAMBDA_MAX:  # no step lowers the cost: a local optimum
                    break
            if not accepted:
                used = it
                break
            relative = (cost - new_cost) / max(abs(cost), _TINY)
            est, prev, cost = candidate, cur, new_cost
            costs.append(cost)
            if change < self.final_tolerance or relative < self.final_cost_tolerance:
                used = it
                break
        self.final_costs = costs
        self._final = est
        return used

    @staticmethod
    def _total_cost(others: gtsam.NonlinearFactorGraph, table: Any, values: gtsam.Values) -> float:
        """The cost the final solve descends (DESIGN.md §3): ``others.error(values)`` (the
        odometry, prior and recovery factors, ``0.5*||whitened residual||^2`` each) plus
        :func:`.table_costs` of the semantic factors."""
        total = float(others.error(values))
        if table is not None:
            total += float(table_costs(table, values).sum())
        return total

    def _adopt_final(self) -> None:
        """After :meth:`finalize`'s batch iterations, before iSAM2 is used again: rebuild it
        with every factor linearised at the final estimate."""
        if self._final is None:
            return
        self._estimate, self._final = self._final, None
        self._relinearize_all()

    # ------------------------------------------------------------------ estimates
    def pose(self, frame: int) -> np.ndarray:
        """Current estimate of ``T_world_body`` at ``frame`` (4x4); the initial value until
        the pose has been submitted."""
        frame = int(frame)
        pending = self._pose_pending.get(frame)
        if pending is not None:
            return pending.matrix()
        if not self._has_pose(frame):
            raise BackendError(f"frame {frame}: no pose")
        if self._final is not None:
            return self._final.atPose3(X(frame)).matrix()
        return self._isam.calculateEstimatePose3(X(frame)).matrix()

    def landmark(self, j: int) -> np.ndarray:
        """Current estimate of landmark ``j`` (3,) in the world."""
        return self.landmarks([j])[0]

    def landmarks(self, ids: Iterable[int]) -> np.ndarray:
        """Estimates of several landmarks, shape (M, 3) in the order of ``ids``."""
        ids = [int(j) for j in ids]
        out = np.empty((len(ids), 3))
        hold, isam, known = self._landmark_hold, self._isam, self._landmarks_known
        final = self._final
        for row, j in enumerate(ids):
            if final is not None and j in known and final.exists(L(j)):
                out[row] = final.atPoint3(L(j))
                continue
            held = hold.get(j)
            if held is not None:
                out[row] = held
            elif j in known:
                out[row] = isam.calculateEstimatePoint3(L(j))
            else:
                raise BackendError(f"landmark {j} does not exist")
        return out

    def landmark_ids(self) -> list[int]:
        """Landmarks the back-end knows (added and not removed), sorted."""
        return sorted(self._landmarks_known)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """``(frames (N,), T_world_body (N, 4, 4))`` of every pose; vectorised over
        ``gtsam.utilities.extractPose3`` (rows ``[R row-major (9), t (3)]`` in key order,
        which is frame order) of the cached iSAM2 estimate."""
        frames = np.asarray(self._frames, dtype=np.int64)
        T = np.zeros((len(frames), 4, 4))
        T[:, 3, 3] = 1.0
        n_isam = len(frames) - len(self._pose_pending)
        if n_isam:
            rows = gtsam.utilities.extractPose3(self._current_estimate())
            if rows.shape[0] != n_isam:
                raise BackendError(
                    f"iSAM2 holds {rows.shape[0]} poses, the back-end expects {n_isam}"
                )
            T[:n_isam, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
            T[:n_isam, :3, 3] = rows[:, 9:]
        for i in range(n_isam, len(frames)):
            T[i] = self._pose_pending[int(frames[i])].matrix()
        return frames, T

    # ------------------------------------------------------------------ internals: registry
    def _has_pose(self, frame: int) -> bool:
        i = bisect.bisect_left(self._frames, frame)  # frames increase
        return i < len(self._frames) and self._frames[i] == frame

    def _build(
        self,
        frame: int,
        detection_index: int,
        z: np.ndarray,
        R: np.ndarray,
        candidates: tuple[tuple[int, float], ...],
        null_weight: float | None,
        decouple_pose: bool,
    ) -> SemanticSpec:
        try:
            factor = DetectionFactor(
                frame,
                z,
                R,
                candidates,
                None if null_weight is None else max(null_weight, self.null_weight_floor),
                self.null_sigma_scale,
                decouple_pose,
            )
        except FactorError as exc:
            raise BackendError(f"frame {frame} detection {detection_index}: {exc}") from exc
        return SemanticSpec(
            frame, detection_index, z, R, candidates, null_weight, decouple_pose, factor
        )

    def _rebuilt(
        self,
        spec: SemanticSpec,
        candidates: tuple[tuple[int, float], ...] | None = None,
        decouple_pose: bool | None = None,
    ) -> SemanticSpec:
        """``spec`` built again with other candidates or another ``decouple_pose``."""
        return self._build(
            spec.frame,
            spec.detection_index,
            spec.z,
            spec.R,
            spec.candidates if candidates is None else candidates,
            spec.null_weight,
            spec.decouple_pose if decouple_pose is None else decouple_pose,
        )

    def _forget_landmark(self, j: int) -> None:
        """``L(j)`` is no longer known (its factors were handled by the caller)."""
        self._landmarks_known.discard(j)
        self._landmark_hold.pop(j, None)
        self._removed_since_update.add(j)

    def _semantic_entry(self, spec: SemanticSpec) -> _Entry:
        keys = spec.factor.keys
        if self.linearize_in_python:
            return _Entry(keys, "semantic", semantic=spec)  # linearised when submitted
        return _Entry(keys, "semantic", spec.state.to_gtsam(), keys, spec)

    def _register(self, entry: _Entry, handle: int | None = None) -> int:
        if handle is None:
            handle = self._next_handle
            self._next_handle += 1
        self._entries[handle] = entry
        self._pending[handle] = None
        for key in entry.keys:
            self._refs.setdefault(key, set()).add(handle)
        if entry.factor is not None:
            self._count(entry.isam_keys, +1)
        return handle

    def _unregister(self, handle: int) -> _Entry:
        entry = self._entries.pop(handle)
        self._withdraw(handle, entry)
        self._pending.pop(handle, None)
        for key in entry.keys:
            refs = self._refs[key]
            refs.discard(handle)
            if not refs:
                del self._refs[key]
        return entry

    def _withdraw(self, handle: int, entry: _Entry) -> None:
        """Take ``entry``'s factor out of iSAM2 (or out of the pending batch)."""
        if entry.index is not None:
            self._pending_remove.append(entry.index)
            entry.index = None
        if entry.factor is not None:
            self._count(entry.isam_keys, -1)
            if entry.semantic is not None and self.linearize_in_python:
                entry.factor, entry.isam_keys = None, ()

    def _count(self, keys: tuple[int, ...], step: int) -> None:
        counts = self._isam_count
        for key in keys:
            n = counts.get(key, 0) + step
            if n:
                counts[key] = n
            else:
                del counts[key]
                if _is_landmark(key):
                    self._dropped.add(_index(key))

    # ------------------------------------------------------------------ internals: updates
    def _current_estimate(self) -> gtsam.Values:
        if self._final is not None:
            return self._final
        if self._estimate is None:
            self._estimate = self._isam.calculateEstimate()
        return self._estimate

    def _working_values(self, base: gtsam.Values, keys: Iterable[int]) -> gtsam.Values:
        """``base`` completed with the held value of any of ``keys`` not in it."""
        for key in keys:
            if not base.exists(key):
                base.insert(key, self._landmark_hold[_index(key)])
        return base

    def _relinearized_keys(self) -> set[int]:
        """The variables iSAM2 relinearises in the coming update (python linearisation).

        iSAM2 relinearises a variable when the max abs entry of its tangent delta reaches
        ``relinearize_threshold``, on the updates ``relinearize_skip`` selects, moving its
        linearisation point to the current estimate. The deltas of the last update
        (``VectorValues.vector()``: key order, all ``L(j)`` with 3 entries, then all ``X(t)``
        with 6) tell which, before the update.
        """
        if self._delta is None or (self._isam_updates + 1) % self.relinearize_skip:
            return set()
        n_poses = len(self._frames) - len(self._pose_pending)
        ids = sorted(self._landmarks_in_isam)
        m = len(ids)
        vec = self._delta
        if vec.size != 3 * m + 6 * n_poses:  # not the layout assumed: re-linearise nothing
            return set()
        thr = self.relinearize_threshold
        keys = {
            L(ids[int(i)])
            for i in np.flatnonzero(
                np.abs(vec[: 3 * m]).reshape(m, 3).max(axis=1, initial=0.0) >= thr
            )
        }
        poses = np.abs(vec[3 * m :]).reshape(n_poses, 6).max(axis=1, initial=0.0) >= thr
        keys.update(X(self._frames[int(i)]) for i in np.flatnonzero(poses))
        return keys

    def _refresh_relinearized(self, relinearized: set[int]) -> int:
        """Withdraw the semantic factors of the variables iSAM2 relinearises in this update,
        so that they are linearised again, max-mixture winner included, at the same new
        point (DESIGN.md §3 "at every linearisation"): the dynamics of a ``CustomFactor``
        inside iSAM2. (Re-linearising at the estimate whenever a variable moved, or a looser
        rule for translations, whose model is linear, made the estimate oscillate.)"""
        entries = self._entries
        handles: set[int] = set()
        for key in relinearized:
            handles.update(h for h in self._refs.get(key, ()) if entries[h].semantic is not None)
        for h in handles:
            entry = entries[h]
            if entry.factor is not None:
                self._withdraw(h, entry)
                self._pending[h] = None
        return len(handles)

    def _linearize_pending(self, relinearized: set[int]) -> None:
        """Linearise the pending semantic factors where iSAM2 will linearise in this update:
        the estimate for relinearised variables, iSAM2's point for the others, the initial or
        held value for variables entering iSAM2 now. One small ``Values`` per update."""
        todo = [e for e in map(self._entries.__getitem__, self._pending) if e.factor is None]
        if not todo:
            return
        theta = self._isam.getLinearizationPoint()  # a reference into iSAM2: read only
        isam = self._isam
        values = gtsam.Values()
        for entry in todo:
            for key in entry.keys:
                if values.exists(key):
                    continue
                j = _index(key)
                if _is_landmark(key):
                    held = self._landmark_hold.get(j)
                    if held is not None:
                        values.insert(key, held)
                    elif key in relinearized:
                        values.insert(key, isam.calculateEstimatePoint3(key))
                    else:
                        values.insert(key, theta.atPoint3(key))
                else:
                    pending = self._pose_pending.get(j)
                    if pending is not None:
                        values.insert(key, pending)
                    elif key in relinearized:
                        values.insert(key, isam.calculateEstimatePose3(key))
                    else:
                        values.insert(key, theta.atPose3(key))
        lins = linearize_detections([e.semantic.factor for e in todo], values)
        for entry, lin in zip(todo, lins, strict=True):
            entry.factor, entry.isam_keys, entry.winner = lin.factor, lin.keys, lin.winner
            self._count(lin.keys, +1)

    def _submit(self, refresh: bool) -> int:
        """One iSAM2 update with the pending changes, recovering if it is indeterminate;
        returns how many semantic factors were re-linearised."""
        relinearized: set[int] = set()
        if refresh and self.linearize_in_python:
            relinearized = self._relinearized_keys()
        refreshed = self._refresh_relinearized(relinearized)
        self._linearize_pending(relinearized)
        counts = self._isam_count
        # landmarks whose last iSAM2 factor goes in this update: iSAM2 drops them; keep value
        leaving = [j for j in self._dropped if j in self._landmarks_in_isam and L(j) not in counts]
        for j in leaving:
            if j in self._landmarks_known:
                self._landmark_hold[j] = self._isam.calculateEstimatePoint3(L(j))
        self._dropped.clear()
        entering = [j for j in self._landmark_hold if L(j) in counts and j not in leaving]
        new_values = gtsam.Values()
        for j in entering:
            new_values.insert(L(j), self._landmark_hold[j])
        for frame, pose in self._pose_pending.items():
            new_values.insert(X(frame), pose)
        handles = list(self._pending)
        graph = gtsam.NonlinearFactorGraph()
        for h in handles:
            graph.add(self._entries[h].factor)
        self._estimate = self._delta = None
        try:
            self._isam_updates += 1
            result = self._isam.update(
                graph, new_values, self._pending_remove, self._constrained_keys()
            )
            indices = list(result.getNewFactorsIndices())
            self._solve_delta()
        except RuntimeError as exc:
            if not _is_indeterminate(exc):
                raise BackendError(
                    f"iSAM2 update failed at frame {self._last_frame()}: {_short(str(exc))}"
                ) from exc
            self._recover(exc, new_values, handles)
        else:
            for h, index in zip(handles, indices, strict=True):
                self._entries[h].index = int(index)
        # commit the bookkeeping of this update
        self._landmarks_in_isam.difference_update(leaving)
        for j in entering:
            del self._landmark_hold[j]
            self._landmarks_in_isam.add(j)
        self._pending.clear()
        self._pending_remove = []
        self._pose_pending.clear()
        self._removed_since_update.clear()
        self.relinearized.append(refreshed)
        return refreshed

    def _constrained_keys(self) -> gtsam.KeyGroupMap | None:
        """Only the newest pose is constrained to the end of the elimination order when it
        enters iSAM2 in this update. iSAM2's default constrains *every* variable of the new
        factors, which for an update carrying several frames (``update_every`` > 1) puts all
        the landmarks they observe at the root and made each update five to ten times
        slower on ``sim:office`` (docs/benchmarks.md, "Back-end update schedule")."""
        if not self._pose_pending:
            return None
        groups = gtsam.KeyGroupMap()
        groups.insert2(X(self._frames[-1]), 1)
        return groups

    def _solve_delta(self) -> None:
        """Back-substitute now (with QR, iSAM2 reports an indeterminate system here, not in
        ``update``) and keep the deltas for the next relinearisation check."""
        self._delta = self._isam.getDelta().vector()

    def _last_frame(self) -> int:
        return self._frames[-1] if self._frames else -1

    # ------------------------------------------------------------------ internals: recovery
    def _relinearize_all(self) -> None:
        """Rebuild iSAM2 with every factor linearised at the current estimate."""
        self._stale = False
        est = self._current_estimate()
        n_semantic = 0
        if self.linearize_in_python:
            semantic = [e for e in self._entries.values() if e.semantic is not None]
            for entry in semantic:
                self._working_values(est, entry.keys)
            lins = linearize_detections([e.semantic.factor for e in semantic], est)
            for entry, lin in zip(semantic, lins, strict=True):
                entry.factor, entry.isam_keys, entry.winner = lin.factor, lin.keys, lin.winner
            n_semantic = len(semantic)
        self._isam_count = {}
        for entry in self._entries.values():
            self._count(entry.isam_keys, +1)
        self._dropped.clear()
        # every pose is in iSAM2 (odometry); landmarks: those some factor involves now
        values = gtsam.Values(est)  # held landmarks were added to ``est`` above
        in_isam: set[int] = set()
        keys = est.keys()  # a KeyVector (gtsam.Values itself is not iterable)
        for key in keys:
            if _is_landmark(key):
                if key in self._isam_count:
                    in_isam.add(_index(key))
                else:
                    values.erase(key)
        for j in self._landmarks_in_isam - in_isam:
            if j in self._landmarks_known:
                self._landmark_hold[j] = est.atPoint3(L(j))
        for j in in_isam - self._landmarks_in_isam:
            self._landmark_hold.pop(j, None)
        self._landmarks_in_isam = in_isam
        try:
            self._rebuild(values)
        except RuntimeError as exc:
            if not _is_indeterminate(exc):
                raise BackendError(
                    f"iSAM2 rebuild failed after frame {self._last_frame()}: {_short(str(exc))}"
                ) from exc
            self._recover(exc, values, [])
        self.relinearized.append(n_semantic)

    def _rebuild(self, values: gtsam.Values) -> None:
        """A fresh iSAM2 holding every registered factor, linearised at ``values``."""
        self._isam = gtsam.ISAM2(self._params)
        handles = list(self._entries)
        graph = gtsam.NonlinearFactorGraph()
        for h in handles:
            graph.add(self._entries[h].factor)
        self._isam_updates = 1
        self._estimate = self._delta = None
        result = self._isam.update(graph, values)
        indices = list(result.getNewFactorsIndices())
        self._solve_delta()
        for h, index in zip(handles, indices, strict=True):
            self._entries[h].index = int(index)

    def _recover(self, exc: RuntimeError, new_values: gtsam.Values, new_handles: list[int]) -> None:
        """Rebuild iSAM2 from the registry: with QR first when ``AUTO`` still factorises with
        Cholesky, then (or else) with weak priors on the indeterminate variables."""
        theta = self._isam.getLinearizationPoint()
        values = gtsam.Values()
        for key in self._isam_count:
            source = new_values if new_values.exists(key) else theta
            if not source.exists(key):
                raise BackendError(f"recovery: no value for {_key_name(key)}") from exc
            if _is_landmark(key):
                values.insert(key, source.atPoint3(key))
            else:
                values.insert(key, source.atPose3(key))
        if self._fallback_to_qr and self.factorization == "CHOLESKY":
            self.factorization = "QR"
            self._params.setFactorization("QR")
            self.qr_fallbacks += 1
            again = self._try_rebuild(values)
            if again is None:
                return
            exc = again
        given: set[int] = set()
        for _ in range(self.max_recovery_attempts):
            diagnosis = self._diagnose(exc, values, new_handles, given, list(new_values.keys()))
            if not diagnosis:
                break
            for key, reason in diagnosis:
                given.add(key)
                self._add_recovery_prior(key, values, reason)
            again = self._try_rebuild(values)
            if again is None:
                return
            exc = again
        raise BackendError(
            f"frame {self._last_frame()}: could not recover from an indeterminate system after "
            f"{len(given)} weak priors: {_short(str(exc))}"
        ) from exc

    def _try_rebuild(self, values: gtsam.Values) -> RuntimeError | None:
        """:meth:`_rebuild`; GTSAM's indeterminate-system error is returned, any other raised."""
        try:
            self._rebuild(values)
        except RuntimeError as exc:
            if not _is_indeterminate(exc):
                raise BackendError(
                    f"iSAM2 rebuild failed at frame {self._last_frame()}: {_short(str(exc))}"
                ) from exc
            return exc
        return None

    def _diagnose(
        self,
        exc: RuntimeError,
        values: gtsam.Values,
        new_handles: list[int],
        given: set[int],
        new_keys: list[int],
    ) -> list[tuple[int, str]]:
        """Which variables get a weak prior, each with the reason for the log.

        GTSAM names the variable it was eliminating, which is not always the culprit (it is
        the first variable of the failing clique). A landmark is certainly unconstrained when
        none of its iSAM2 factors' winning components uses it (all its Jacobian blocks are
        zero; possible with ``linearize_in_python=False``): look for such landmarks among the
        keys of the update's new factors and of the named variable's factors, then among all
        landmarks. Otherwise the named variable gets the prior (a nearly indeterminate, poorly
        conditioned system), or else the first new variable of the update.
        """
        message = _short(str(exc))
        match = _NEAR_VARIABLE.search(str(exc))
        named = int(match.group(1)) if match else None
        if named is not None and not values.exists(named):
            named = None
        suspects: set[int] = set()
        for h in new_handles:
            entry = self._entries.get(h)
            if entry is not None:
                suspects.update(entry.isam_keys)
        if named is not None:
            for h in self._refs.get(named, ()):
                suspects.update(self._entries[h].isam_keys)
        for pool in (suspects, self._isam_count.keys()):
            free = [
                k
                for k in sorted(pool)
                if k not in given and _is_landmark(k) and not self._anchored(k, values)
            ]
            if free:
                return [
                    (k, f"no factor's winning component constrains {_key_name(k)} ({message})")
                    for k in free
                ]
        if named is not None and named not in given:
            return [(named, message)]
        fallback = next((k for k in new_keys if k not in given and values.exists(k)), None)
        return [] if fallback is None else [(fallback, message)]

    def _anchored(self, key: int, values: gtsam.Values) -> bool:
        """Does some iSAM2 factor of landmark ``key`` constrain it at ``values``?"""
        j = gtsam.Symbol(key).index()
        for h in self._refs.get(key, ()):
            entry = self._entries[h]
            if key not in entry.isam_keys:
                continue
            if entry.semantic is None or self.linearize_in_python:
                return True  # a prior, or a linear factor of the winning component
            state = entry.semantic.state
            if state.components[state.winner(values)].landmark == j:
                return True
        return False

    def _add_recovery_prior(self, key: int, values: gtsam.Values, reason: str) -> None:
        sigma = self.recovery_prior_sigma
        if _is_landmark(key):
            noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma)
            factor = gtsam.PriorFactorPoint3(key, values.atPoint3(key), noise)
        else:
            noise = gtsam.noiseModel.Isotropic.Sigma(6, sigma)
            factor = gtsam.PriorFactorPose3(key, values.atPose3(key), noise)
        self._register(_Entry((key,), "recovery", factor, (key,)))
        self.recoveries += 1
        self.recovery_events.append(RecoveryEvent(self._last_frame(), _key_name(key), reason))

    def _estimate_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return _arrays(self._current_estimate())


def _hessian_diagonal(linear: gtsam.GaussianFactorGraph) -> dict[int, np.ndarray]:
    """The diagonal of ``A^T A`` of the whitened linear system, per variable (GTSAM's
    ``hessianDiagonal`` is not in the Python wrapper): the column sums of squares of each
    factor's whitened Jacobian blocks, poses 6 columns, landmarks 3."""
    out: dict[int, np.ndarray] = {}
    for i in range(linear.size()):
        factor = linear.at(i)
        if factor is None:
            continue
        A, _b = factor.jacobian()
        sq = np.einsum("ij,ij->j", A, A)
        col = 0
        keys = factor.keys()
        for key in keys:
            dim = 3 if _is_landmark(key) else 6
            block = sq[col : col + dim]
            col += dim
            prev = out.get(key)
            out[key] = block.copy() if prev is None else prev + block
    return out


def _damped(
    linear: gtsam.GaussianFactorGraph, diagonal: dict[int, np.ndarray], lam: float
) -> gtsam.GaussianFactorGraph:
    """``linear`` with Levenberg-Marquardt damping: one Jacobian factor
    ``sqrt(lam * max(diag(H), _MIN_DIAGONAL)) * dx = 0`` per variable (DESIGN.md §3,
    :meth:`Backend._batch_iterations`)."""
    damped = linear.clone()
    for key, diag in diagonal.items():
        d = np.maximum(diag, _MIN_DIAGONAL)
        A = np.diag(np.sqrt(lam * d))
        damped.add(gtsam.JacobianFactor(key, A, np.zeros(d.size), _UNIT[d.size]))
    return damped


def _arrays(est: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    """Every pose (rows of ``extractPose3``) and landmark of ``est``."""
    return gtsam.utilities.extractPose3(est), gtsam.utilities.extractPoint3(est)


def _max_change(prev: tuple[np.ndarray, ...], cur: tuple[np.ndarray, ...]) -> float:
    """Largest absolute change of an entry between two :func:`_arrays` of the same keys."""
    return max(
        (float(np.max(np.abs(a - b))) for a, b in zip(prev, cur, strict=True) if a.size),
        default=0.0,
    )


__all__ = ["Backend", "BackendError", "RecoveryEvent", "SemanticSpec"]
