"""Plots over frames (docs/viewer.md "Plots"), drawn with viser's uPlot charts: the online
position error against ground truth, the number of landmarks against ground truth, and the
entropy of the decisions.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .views import FrameSeries

MAX_POINTS = 1500
"""Longer series are reduced to this many points (the maximum of each bin)."""


def _reduce(x: np.ndarray, *ys: np.ndarray) -> tuple[np.ndarray, ...]:
    """Bin long series to at most :data:`MAX_POINTS` (x: bin start; y: bin maximum)."""
    n = len(x)
    if n <= MAX_POINTS:
        return (x, *ys)
    edges = np.linspace(0, n, MAX_POINTS + 1).astype(int)
    out_x = x[edges[:-1]]
    outs = []
    for y in ys:
        yy = np.where(np.isfinite(y), y, -np.inf)
        m = np.maximum.reduceat(yy, edges[:-1])
        outs.append(np.where(np.isfinite(m), m, 0.0))
    return (out_x, *outs)


def _clean(y: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(y), y, 0.0).astype(np.float64)


def error_data(s: FrameSeries) -> tuple[np.ndarray, ...] | None:
    """``(frames, position error, running RMSE)`` or ``None`` without ground truth."""
    if s.position_error is None or len(s.frames) == 0:
        return None
    e = _clean(s.position_error)
    rmse = np.sqrt(np.cumsum(e * e) / np.arange(1, len(e) + 1))
    return _reduce(s.frames.astype(np.float64), e, rmse)


def landmark_data(s: FrameSeries) -> tuple[np.ndarray, ...]:
    """``(frames, confirmed, tentative[, ground truth seen, ground truth total])``."""
    x = s.count_frames.astype(np.float64)
    if len(x) == 0:
        x = np.zeros(1)
        return (x, np.zeros(1), np.zeros(1))
    ys = [_clean(s.confirmed), _clean(s.tentative)]
    if s.gt_seen is not None:
        ys.append(_clean(s.gt_seen))
    if s.gt_total is not None:
        ys.append(np.full(len(x), float(s.gt_total)))
    return _reduce(x, *ys)


def entropy_data(s: FrameSeries) -> tuple[np.ndarray, ...]:
    """``(frames, max entropy, mean entropy)`` of each frame's decisions (0 when none)."""
    if len(s.frames) == 0:
        return (np.zeros(1), np.zeros(1), np.zeros(1))
    return _reduce(s.frames.astype(np.float64), _clean(s.entropy_max), _clean(s.entropy_mean))


def _series(*items: tuple[str, str]) -> tuple[dict[str, Any], ...]:
    out: list[dict[str, Any]] = [{"label": "frame"}]
    out += [{"label": label, "stroke": color, "width": 1.5} for label, color in items]
    return tuple(out)


SCALES = {"x": {"time": False}}
PADDING = (12, 24, 0, 0)
"""Pixels around a chart (top, right, bottom, left): the top y-axis label is centred on the
chart's top edge and needs room above it (viser's default top padding is 0)."""


class Plots:
    """The three charts of one client (in ``container``, a GUI tab), updated when the run
    grows or changes."""

    def __init__(self, gui: Any, container: Any) -> None:
        self.gui = gui
        self.container = container
        self._err: Any = None
        self._lms: Any = None
        self._ent: Any = None
        with container:
            self._note = gui.add_markdown("", order=0.0)
        self._lm_width = 0

    def update(self, s: FrameSeries) -> None:
        with self.container:
            self._update(s)

    def _plot(self, data: tuple[np.ndarray, ...], series: Any, title: str, order: float) -> Any:
        return self.gui.add_uplot(
            data, series, title=title, scales=SCALES, aspect=2.0, padding=PADDING, order=order
        )

    def _update(self, s: FrameSeries) -> None:
        err = error_data(s)
        if err is None:
            self._note.content = "*No ground-truth trajectory: no position error plot.*"
        else:
            self._note.content = ""
            if self._err is None:
                self._err = self._plot(
                    err,
                    _series(("position error (m)", "#00aeef"), ("running RMSE (m)", "#e74c3c")),
                    "Position error of the online estimate (m)",
                    1.0,
                )
            else:
                self._err.data = err
        lm = landmark_data(s)
        items = [("confirmed", "#2ca02c"), ("tentative", "#9e9e9e")]
        if s.gt_seen is not None:
            items.append(("ground truth seen", "#555555"))
        if s.gt_total is not None:
            items.append(("ground truth total", "#bbbbbb"))
        if self._lms is None or self._lm_width != len(lm):
            if self._lms is not None:
                self._lms.remove()
            self._lms = self._plot(lm, _series(*items[: len(lm) - 1]), "Landmarks", 2.0)
            self._lm_width = len(lm)
        else:
            self._lms.data = lm
        ent = entropy_data(s)
        if self._ent is None:
            self._ent = self._plot(
                ent,
                _series(("max entropy", "#e67e22"), ("mean entropy", "#3498db")),
                "Entropy of the decisions (normalised)",
                3.0,
            )
        else:
            self._ent.data = ent
