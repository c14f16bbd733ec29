"""The back-end's registry of factors (module docstring of :mod:`.`): the keys, what a factor
was built from, and the bookkeeping of which factors refer to which variables."""

from __future__ import annotations

import bisect
import functools
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import gtsam
import numpy as np

from ..factors import DetectionFactor, FactorError, MaxMixtureFactor

_LANDMARK_CHR = ord("l")
_CHR_SHIFT = 56  # gtsam.Symbol keys: the character in the top byte, the index below
_INDEX_MASK = (1 << _CHR_SHIFT) - 1
_INDETERMINATE = re.compile(r"indetermina(?:n)?te", re.IGNORECASE)
_NEAR_VARIABLE = re.compile(r"near variable\s+(\d+)")
_M = TypeVar("_M", bound=Callable[..., Any])


def _adopts_final(method: _M) -> _M:
    """A :class:`Backend` method that changes the graph or uses iSAM2: after
    :meth:`Backend.finalize`, iSAM2 is first rebuilt at the final estimate
    (:meth:`Backend._adopt_final`), so that pending changes refer to its factors."""

    @functools.wraps(method)
    def wrapper(self: Any, *args: Any, **kwargs: Any) -> Any:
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


def _unless_indeterminate(exc: RuntimeError, failed: str) -> None:
    """Raise ``exc`` as a :class:`BackendError` (``failed`` says what failed where) unless
    GTSAM found the system indeterminate, which the caller recovers from."""
    if not _is_indeterminate(exc):
        raise BackendError(f"{failed}: {_short(str(exc))}") from exc


def _key_name(key: int) -> str:
    return gtsam.DefaultKeyFormatter(key)


def _short(message: str) -> str:
    text = " ".join(message.split())
    return text.split(" Thrown when")[0][:200]


def _is_landmark(key: int) -> bool:
    return key >> _CHR_SHIFT == _LANDMARK_CHR


def _index(key: int) -> int:
    return key & _INDEX_MASK


class _RegistryMixin:
    """Register, rebuild and withdraw factors; count what iSAM2 holds per variable. It works on the
    state :class:`~.backend.Backend` sets up; it is not used on its own."""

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
