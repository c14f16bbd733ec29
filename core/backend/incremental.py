"""The back-end's incremental iSAM2 update (DESIGN.md §3; module docstring of :mod:`.`): what
is submitted per update and which semantic factors are re-linearised in it."""

from __future__ import annotations

import time
from collections.abc import Iterable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from ..factors import linearize_detections
from .registry import _adopts_final, _index, _is_landmark, _unless_indeterminate


class _IncrementalMixin:
    """Submit the pending changes to iSAM2, re-linearising the semantic factors of the variables it
    relinearises. It works on the state :class:`~.backend.Backend` sets up; it is not used on
    its own."""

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
            _unless_indeterminate(exc, f"iSAM2 update failed at frame {self._last_frame()}")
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
