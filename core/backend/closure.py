"""The back-end's loop-closure factors (docs/loop-closure.md "Reversible"): robust landmark
identities and the re-linearisation at a corrected estimate."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from .registry import BackendError, _adopts_final, _Entry, _index


class _ClosureFactorsMixin:
    """Identity factors between landmarks and the move of the linearisation point. It works on the
    state :class:`~.backend.Backend` sets up; it is not used on its own."""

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
