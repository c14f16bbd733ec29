"""The texts of a viewer session's side panel (docs/viewer.md): the readout under the slider,
the status line, a landmark's existence section and the metrics table of the Re-run tab.

Each is a pure function of the run model (and the variants shown), so the session only puts
the returned HTML into its widgets.
"""

from __future__ import annotations

import html
from typing import Any

import numpy as np

from bpda_slam.core.config import Config
from bpda_slam.core.types import LandmarkStatus

from .estimator_runs import Toggles, Variant
from .evaluation import TABLE_ROWS
from .inspector import existence_html, statistics_html
from .style import is_false_positive
from .views import FrameView, RunModel


def readout_html(model: RunModel, view: FrameView | None, note: str = "") -> str:
    """The line under the slider: the shown frame, its detections and decisions, the
    landmark counts, the learned sensor statistics and the position error."""
    parts = []
    if view is not None:
        recs = view.associations
        amb = sum(r.ambiguous for r in recs)
        temp = sum(r.tempered for r in recs)
        fp = sum(is_false_positive(r) for r in recs)
        conf = sum(s.status is LandmarkStatus.CONFIRMED for s in view.landmarks.values())
        tent = len(view.landmarks) - conf
        head = f"<b>frame {view.shown}</b> / {max(model.total_frames - 1, 0)}"
        if not view.computed:
            head = f"<b>frame {view.frame}</b> not computed yet — showing frame {view.shown}"
        parts.append(head + f" · t = {view.stamp:.1f} s")
        det = f"{len(recs)} detections"
        extra = [f"{amb} ambiguous"] if amb else []
        if temp:
            extra.append(f"{temp} tempered")
        if fp:
            extra.append(f"{fp} false positive{'s' if fp > 1 else ''}")
        parts.append(det + (f" ({', '.join(extra)})" if extra else ""))
        parts.append(f"landmarks: {conf} confirmed, {tent} tentative")
        learned = statistics_html(model.index.statistics_at(view.shown), model.class_names)
        if learned:
            parts.append(learned)
        if view.T_world_body_gt is not None:
            err = float(np.linalg.norm(view.T_world_body[:3, 3] - view.T_world_body_gt[:3, 3]))
            parts.append(f"position error {err:.3f} m")
    if note:
        parts.append(f"<i>{note}</i>")
    return '<div id="bpda-readout" style="font-size:0.82em">' + " · ".join(parts) + "</div>"


def status_html(v: Variant, base: Variant) -> str:
    """What the session shows (the opened run or which re-run) and how far it is."""
    m = v.model
    if v is base:
        what = f"<b>{m.label}</b>"
    else:
        what = f"<b>re-run: {v.toggles.describe(base.toggles)}</b>"
    fs = getattr(m, "file_status", None)
    if fs is not None and not fs.is_complete and v.status != "failed":
        state = f"<b>{fs.headline()}</b>"
    elif m.finished and v.status != "failed":
        state = f"{m.num_frames()} frames, finished"
    elif v.status == "failed":
        state = f"failed: {v.error}"
    elif v.status == "queued":
        state = "waiting for a worker…"
    elif getattr(m, "loading", False):
        state = f"reading the log: {m.num_frames()} of {m.total_frames} frames so far…"
    else:
        state = f"running: {m.num_frames()} / {m.total_frames} frames"
    trunc = getattr(m, "load_error", None)
    warn = f'<div style="color:#c0392b">{trunc}</div>' if trunc else ""
    return f'<div id="bpda-status" style="font-size:0.85em">{what} · {state}</div>{warn}'


def landmark_existence_html(model: RunModel, landmark: int, frame: int) -> str:
    """The landmark inspector's existence section (docs/design-existence.md) with the
    run's thresholds (its resolved configuration, else the defaults)."""
    lm = Config().landmarks
    cfg = model.config.get("landmarks") if isinstance(model.config, dict) else None
    if isinstance(cfg, dict):
        p_confirm = float(cfg.get("p_confirm", lm.p_confirm))
        p_discard = float(cfg.get("p_discard", lm.p_discard))
        sightings = int(cfg.get("min_sightings", lm.min_sightings))
    else:
        p_confirm, p_discard, sightings = lm.p_confirm, lm.p_discard, lm.min_sightings
    return existence_html(
        model.index.existence_of(landmark, frame), frame, p_confirm, p_discard, sightings
    )


def _metric(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def pending_text(model: RunModel) -> str:
    """What a metrics cell says while a run has no metrics."""
    if getattr(model, "loading", False):
        return "reading…"
    if not model.finished:
        return "running…"
    if getattr(model, "index_progress", 1.0) < 1.0:
        return "computing…"
    fs = getattr(model, "file_status", None)
    if fs is not None and not fs.is_complete:
        return "n/a (cut short)"
    return "n/a"


NO_CHANGE_RELATIVE = 1e-9
"""Differences within this fraction of the larger value are "no change" (round-off)."""
NO_CHANGE_ABSOLUTE = 1e-9
"""... and within this absolute floor (a metric of zero against round-off)."""


def delta_html(previous: float, current: float, better: int) -> str:
    """The Δ cell ``current - previous``: green when better (``better`` is +1 when higher is
    better, -1 when lower is, 0 when neither), red when worse, and a grey "no change" when
    the difference is round-off (:data:`NO_CHANGE_RELATIVE`, :data:`NO_CHANGE_ABSOLUTE`)."""
    diff = current - previous
    scale = max(abs(previous), abs(current))
    if not abs(diff) > max(NO_CHANGE_ABSOLUTE, NO_CHANGE_RELATIVE * scale):
        return '<span class="bpda-delta" style="color:#999">no change</span>'
    color = "#555"
    if better:
        color = "#1e8449" if diff * better > 0 else "#c0392b"
    return f'<span class="bpda-delta" style="color:{color}">{diff:+.3g}</span>'


def metrics_table_html(current: Variant, ghost: Variant | None, base: Toggles) -> str:
    """Side-by-side metrics (DESIGN.md §5) of the shown run and the previous one, with the
    difference coloured green when better and red when worse."""
    cur = current.model.metrics
    prev = None if ghost is None else ghost.model.metrics
    head = "<th></th>"
    if ghost is not None:
        head += f"<th>previous<br><small>{ghost.toggles.describe(base)}</small></th>"
    head += f"<th>this run<br><small>{current.toggles.describe(base)}</small></th>"
    if ghost is not None:
        head += "<th>Δ</th>"
    rows = []
    for key, label, better in TABLE_ROWS:
        a = None if prev is None else prev.get(key)
        b = None if cur is None else cur.get(key)
        cells = f"<td>{label}</td>"
        if ghost is not None:
            cells += f"<td>{_metric(a) if prev is not None else pending_text(ghost.model)}</td>"
        cells += f"<td>{_metric(b) if cur is not None else pending_text(current.model)}</td>"
        if ghost is not None:
            d = ""
            if isinstance(a, int | float) and isinstance(b, int | float):
                d = delta_html(float(a), float(b), better)
            cells += f"<td>{d}</td>"
        rows.append(f"<tr>{cells}</tr>")
    note = (
        '<div style="font-size:0.75em;color:#666">Δ = this run − previous; green is better, '
        "red worse, grey no change (DESIGN.md §5 metrics of the converged result).</div>"
        if ghost is not None
        else ""
    )
    sentence = None if cur is None else cur.get("calibration_summary")
    if sentence:  # how wrong the stated covariances are (docs/calibration.md)
        note += (
            '<div id="bpda-calibration" style="font-size:0.75em;color:#444">'
            f"noise calibration: {html.escape(str(sentence))}</div>"
        )
    return (
        '<table id="bpda-metrics" style="width:100%;font-size:0.8em;border-collapse:collapse">'
        f'<thead><tr style="text-align:left">{head}</tr></thead><tbody>{"".join(rows)}</tbody>'
        f"</table>{note}"
    )
