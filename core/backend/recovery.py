"""The back-end's rebuilds of iSAM2 and its recovery from an indeterminate system (module
docstring of :mod:`.`, "Robustness")."""

from __future__ import annotations

import gtsam
from gtsam.symbol_shorthand import L

from ..factors import linearize_detections
from .registry import (
    _NEAR_VARIABLE,
    BackendError,
    RecoveryEvent,
    _Entry,
    _index,
    _is_landmark,
    _key_name,
    _short,
    _unless_indeterminate,
)


class _RecoveryMixin:
    """Rebuild iSAM2 from the registry; fall back to QR, then to weak priors. It works on the state
    :class:`~.backend.Backend` sets up; it is not used on its own."""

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
            _unless_indeterminate(exc, f"iSAM2 rebuild failed after frame {self._last_frame()}")
            self._recover(exc, values, [])
        self.relinearized.append(n_semantic)

    def _rebuild(self, values: gtsam.Values) -> None:
        """A fresh iSAM2 holding every registered factor, linearised at ``values``."""
        self._isam = self._new_isam()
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
            _unless_indeterminate(exc, f"iSAM2 rebuild failed at frame {self._last_frame()}")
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
