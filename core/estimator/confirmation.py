"""The estimator's confirmation rule (DESIGN.md §2.7, docs/design-existence.md): the existence
update per frame, the discard of tentative landmarks and the existence report."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ..existence import visible_volume
from ..landmarks import CONFIRMED
from ..types import ExistenceStatistics, ExistenceUpdate, LandmarkStatus, SensorModel

OBSERVED_FOV_FLOOR_DEG = 60.0
"""Smallest horizontal field of view (deg) of the clutter volume without sensor metadata."""


class _ConfirmationMixin:
    """Confirm and discard landmarks under ``landmarks.rule``. It works on the state
    :class:`~.estimator.Estimator` sets up; it is not used on its own."""

    def _existence_changes(
        self, removed: Sequence[int]
    ) -> tuple[tuple[ExistenceUpdate, ...], ExistenceStatistics | None]:
        """The step's existence changes and the statistics learned so far, for the step's
        result (docs/design-existence.md; nothing under ``landmarks.rule = count``). A
        landmark that fell to ``p_discard`` but was merged before the discard is reported as
        tentative."""
        if not self._existence:
            return (), None
        updates = self.map.take_existence_updates()
        gone = set(removed)
        updates = [
            u._replace(status=LandmarkStatus.TENTATIVE)
            if u.status is LandmarkStatus.DISCARDED and u.landmark not in gone
            else u
            for u in updates
        ]
        st = self.sensor_stats
        return tuple(updates), ExistenceStatistics(
            st.p_detect_global(),
            st.p_detect(),
            st.clutter_rate(),
            st.birth_rate(),
            st.birth_log_odds(),
        )

    def existence_report(self) -> dict[str, object]:
        """The learned sensor statistics and the rule's thresholds (docs/design-existence.md
        §5), for the run summary; ``{"rule": "count"}`` under the old rule."""
        lm = self.config.landmarks
        if not self._existence:
            return {"rule": lm.rule.value}
        sensor = self._visibility_sensor()
        out: dict[str, object] = {
            "rule": lm.rule.value,
            "p_confirm": lm.p_confirm,
            "p_discard": lm.p_discard,
            "visibility": "sensor metadata"
            if self.sensor is not None
            else "observed field of view",
            "max_range": None if sensor is None else sensor.max_range,
            "horizontal_fov_deg": None if sensor is None else sensor.horizontal_fov_deg,
            "height_band": self._height_band.height(),
            "volume": None if sensor is None else self._visible_volume(),
            "tentative_at_end": int(np.sum(self.map.status[: self.map.size] == 0)),
        }
        out.update(self.sensor_stats.summary(self.class_names))
        return out

    def _visibility_sensor(self) -> SensorModel | None:
        """The sensor that predicts visibility: the data's, else the field of view seen so far
        (:class:`~.existence.ObservedSensor`, docs/design-existence.md §6)."""
        return self.sensor if self.sensor is not None else self._observed_sensor.model()

    def _log_clutter(self) -> np.ndarray:
        """``log kappa`` of a detection by predicted class (K,): the learned clutter rate over
        the visible volume times the class's share (docs/design-existence.md §3, §6)."""
        volume = self._visible_volume()
        st = self.sensor_stats
        return np.log(st.clutter_rate() / volume) + np.log(st.clutter_class_share())

    def _visible_volume(self) -> float:
        """``V`` of docs/design-existence.md §6; with the observed field of view, its horizontal
        angle counts at least ``OBSERVED_FOV_FLOOR_DEG`` (the first detections, all in one
        direction, would otherwise make the volume and so the clutter density degenerate)."""
        sensor = self._visibility_sensor()
        if sensor is None:
            return 1.0
        if self.sensor is None:
            sensor = dataclasses.replace(
                sensor,
                horizontal_fov_deg=max(sensor.horizontal_fov_deg, OBSERVED_FOV_FLOOR_DEG),
            )
        return visible_volume(sensor, self._height_band.height())

    def _confirm(self, frame: int, T: np.ndarray, changed: set[int]) -> list[int]:
        """The confirmation rule of ``landmarks.rule`` (DESIGN.md §2.7 as
        docs/design-existence.md defines it): the existence update of the frame, or the
        soft count (rule = count). Adds the confirmed ids to ``changed`` and returns the ids
        whose existence fell to ``p_discard`` (discarded by :meth:`_expire`)."""
        if not self._existence:
            changed.update(self.map.confirm_ready())
            return []
        self.sensor_stats.add_frame()
        confirmed, doomed = self.map.update_existence(
            frame, T, self._visibility_sensor(), self.sensor_stats, self._log_clutter()
        )
        self.sensor_stats.add_birth(len(confirmed))
        changed.update(confirmed)
        return doomed

    def _expire(
        self, frame: int, T: np.ndarray, doomed: Sequence[int] = ()
    ) -> tuple[list[int], list[tuple[int, int]]]:
        """Discard tentative landmarks: past their timeout (rule = count) or with an existence
        probability at or below ``p_discard`` (docs/design-existence.md §4). Their detections
        are rejected and, with the existence rule, counted as clutter (§5)."""
        m = self.map
        if self._existence:
            expired = [
                j
                for j in doomed
                if m.is_active(j)
                and m.status[j] != CONFIRMED
                and m.log_odds[j] <= m.log_odds_discard
            ]
        else:
            expired = m.age_tentative(frame, T, self.sensor)
        rejected: list[tuple[int, int]] = []
        for j in expired:
            self.backend.remove_landmark(j)
            self.map.discard(j)
            self.counts["discarded"] += 1
            keys = self._by_landmark.pop(j, [])
            for key in keys:
                self.assignment[key] = None
                rejected.append(key)
            if self._existence and keys:
                pc = self._pred_class
                self.sensor_stats.add_clutter(np.array([pc.get(k, 0) for k in keys]))
            if self._oracle:
                for g, lj in list(self.gt_to_landmark.items()):
                    if lj == j:
                        del self.gt_to_landmark[g]
        return expired, rejected
