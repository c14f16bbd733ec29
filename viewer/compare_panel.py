"""One browser's session of the two-log view (docs/viewer.md "Two runs side by side").

:class:`PairSession` is a :class:`~bpda_slam.viewer.session.ClientSession` over run A (its
map, timeline, inspector and layers) with run B as the ghost (magenta, drawn by the session's
ghost layer at the same frame), and a **Compare** folder above the tabs: both runs and what
identifies their common inputs, the metrics of both with the difference, the disagreement
list (:mod:`.compare_diff`) sortable by frame and by weight difference with jump buttons, and
the inspector of the selected detection once per run, side by side. Any selected detection
(a list entry, a click on the canvas, the Detection list) shows both inspectors; in the
scene a magenta line joins it to the landmark run B chose.

The HTML builders are pure functions (tested without a browser); element ids
(``bpda-compare``, ``bpda-cmp-head``, ``bpda-cmp-metrics``, ``bpda-cmp-pair``,
``bpda-cmp-a``, ``bpda-cmp-b``) let tests and users find them in the page.
"""

from __future__ import annotations

import contextlib
import html
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from .compare_build import Comparison
from .compare_diff import Disagreement, SortBy, disagreement_option, sort_disagreements
from .estimator_runs import Variant
from .evaluation import TABLE_ROWS
from .inspector import association_html, judge
from .panels import pending_text
from .scene_nodes import LineSegments
from .session import ClientSession
from .session_panel import NONE_OPTION
from .style import GHOST_COLOR
from .views import FrameView, RunModel, ViewerError

if TYPE_CHECKING:
    from .compare import PairApp

PAIR_PANEL_WIDTH = 720
"""Pixels: the side panel is wider in the two-log view (two inspectors side by side)."""
REL_ZERO = 1e-9
"""A metric difference at most this fraction of the larger value (or exactly zero) is shown
neutral: no better or worse."""
BETTER, WORSE, NEUTRAL = "#1e8449", "#c0392b", "#555"
EMPTY_PAIR = (
    '<div id="bpda-cmp-pair" style="font-size:0.85em;color:#666">Pick a disagreement (or '
    "click a detection) to see how each run decided it.</div>"
)


# ----------------------------------------------------------------------------- HTML


def delta_color(a: float, b: float, better: int) -> str:
    """The colour of ``b - a`` for a metric where higher (``better`` = +1) or lower (-1) is
    better: neutral when ``better`` is 0 or the difference is zero or negligible
    (:data:`REL_ZERO` relative)."""
    diff = float(b) - float(a)
    scale = max(abs(float(a)), abs(float(b)))
    if better == 0 or diff == 0 or abs(diff) <= REL_ZERO * scale or not math.isfinite(diff):
        return NEUTRAL
    return BETTER if diff * better > 0 else WORSE


def _metric(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "n/a" if v is None else str(v)


def pair_metrics_html(model_a: RunModel, model_b: RunModel) -> str:
    """Both runs' metrics (DESIGN.md §5) and the difference B − A, coloured green when B is
    better, red when worse, grey when neither or when it is (nearly) zero."""
    ma, mb = model_a.metrics, model_b.metrics
    rows = []
    for key, label, better in TABLE_ROWS:
        a = None if ma is None else ma.get(key)
        b = None if mb is None else mb.get(key)
        d = ""
        if isinstance(a, int | float) and isinstance(b, int | float):
            diff = float(b) - float(a)
            color = delta_color(float(a), float(b), better)
            negligible = abs(diff) <= REL_ZERO * max(abs(float(a)), abs(float(b)))
            text = "0" if negligible else f"{diff:+.3g}"
            d = f'<span style="color:{color}">{text}</span>'
        ca = _metric(a) if ma is not None else pending_text(model_a)
        cb = _metric(b) if mb is not None else pending_text(model_b)
        rows.append(f"<tr><td>{label}</td><td>{ca}</td><td>{cb}</td><td>{d}</td></tr>")
    return (
        '<table id="bpda-cmp-metrics" style="width:100%;font-size:0.8em;'
        'border-collapse:collapse"><thead><tr style="text-align:left"><th></th><th>A</th>'
        f"<th>B</th><th>Δ (B − A)</th></tr></thead><tbody>{''.join(rows)}</tbody></table>"
        '<div style="font-size:0.75em;color:#666">green: B is better, red: B is worse, grey: '
        f"neither, or a difference below {REL_ZERO:g} of the value.</div>"
    )


def pair_header_html(c: Comparison) -> str:
    """Which runs are compared, what makes their inputs the same, and the counts."""
    corr = len(c.correspondence.a_to_b)
    src = "final maps" if c.final else "online decisions (a log without a converged result)"
    ids = c.inputs
    return (
        '<div id="bpda-cmp-head" style="font-size:0.82em;line-height:1.45">'
        f"<div><b>A</b> (the map): {html.escape(c.label_a)}</div>"
        f'<div><b style="color:rgb{GHOST_COLOR}">B</b> (the ghost, magenta): '
        f"{html.escape(c.label_b)}</div>"
        f"<div>same inputs: {ids.frames} frames, {sum(ids.detections_per_frame)} detections "
        f"(sha256 {ids.digest[:12]}…)</div>"
        f"<div>landmarks: {c.landmarks_a} in A, {c.landmarks_b} in B, {corr} corresponding "
        f'({src}) · <b id="bpda-cmp-count">{len(c.items)} of {c.detections} detections '
        "associated differently</b></div></div>"
    )


def _landmark(j: int | None) -> str:
    return "none" if j is None else f"L{j}"


def final_line(name: str, final: int | None, counterpart: int | None) -> str:
    """Where run ``name`` left the detection: its final landmark and that landmark's
    counterpart in the other run."""
    other = "B" if name == "A" else "A"
    if final is None:
        return "in no landmark of the final map"
    twin = f"{other}'s L{counterpart}" if counterpart is not None else f"none in {other}"
    return f"final landmark L{final} (≙ {twin})"


def side_html(
    name: str,
    label: str,
    final: int | None,
    counterpart: int | None,
    inspector: str,
    *,
    disagrees: bool = True,
) -> str:
    """One run's column: who it is, the landmark the detection ended in and its
    counterpart in the other run (for a disagreement), then the run's inspector."""
    fin = final_line(name, final, counterpart) if disagrees else ""
    ins = inspector.replace('id="bpda-', f'id="bpda-{name.lower()}-')
    color = f"rgb{GHOST_COLOR}" if name == "B" else "#000"
    return (
        f'<div id="bpda-cmp-{name.lower()}" data-final="{"" if final is None else final}" '
        f'data-counterpart="{"" if counterpart is None else counterpart}" '
        'style="flex:1;min-width:0;overflow-x:auto">'
        f'<div style="font-weight:700;color:{color}">{name}: {html.escape(label)}</div>'
        f'<div style="font-size:0.82em">{fin}</div>{ins}</div>'
    )


def pair_html(left: str, right: str, note: str = "") -> str:
    """The two columns side by side."""
    return (
        f'<div id="bpda-cmp-pair">{note}<div style="display:flex;gap:8px">{left}{right}</div></div>'
    )


# ----------------------------------------------------------------------------- session


class PairSession(ClientSession):
    """A browser's session of the two-log view (see the module docstring)."""

    app: PairApp

    def __init__(self, app: PairApp, client: Any) -> None:
        self.comparison: Comparison = app.comparison
        self.cmp_pick: int | None = None
        """The picked disagreement (its position in ``comparison.items``)."""
        self._cmp_order: list[int] = []
        self._cmp_at = {d.key: k for k, d in enumerate(self.comparison.items)}
        """Position in ``comparison.items`` of each disagreeing detection."""
        self._cmp_options: dict[str, int] = {}
        self._b_read = False
        super().__init__(app, client)
        self.ghost: Variant | None = app.ghost_variant
        self._b_choice = LineSegments(client.scene, "/ghost/choice", 4.0)
        self.worker.invalidate()

    # -- GUI -----------------------------------------------------------------------------

    def _build_gui(self) -> None:
        super()._build_gui()
        gui = self.client.gui
        with contextlib.suppress(AttributeError):  # older viser: the default width
            gui.main_panel.set_width(PAIR_PANEL_WIDTH)
        self.legend.content = self.legend.content.replace("previous run", "run B (ghost)")
        try:
            order: float | None = float(self.tabs.order) - 0.5  # above the tabs
        except (AttributeError, TypeError, ValueError):
            order = None
        with gui.add_folder("Compare A and B", order=order):
            gui.add_html(pair_header_html(self.comparison))
            self.cmp_sort = gui.add_button_group(
                "Disagreements, by", tuple(s.value for s in SortBy)
            )
            self.cmp_jump = gui.add_button_group("Disagreement", ("◀ previous", "next ▶"))
            self.cmp_list = gui.add_dropdown(
                f"Disagreements ({len(self.comparison.items)})",
                (NONE_OPTION,),
                hint="Every detection the two runs associated differently (through their "
                "landmark correspondence); picking one moves the timeline to its frame",
            )
            self.cmp_html = gui.add_html(EMPTY_PAIR)
            self.cmp_metrics = gui.add_html(
                pair_metrics_html(self.variant.model, self.app.ghost_variant.model)
            )
        self._fill_list(SortBy.FRAME)
        self.cmp_sort.on_click(
            lambda e: self._post_value(lambda v: self._fill_list(SortBy(v)), e.target.value)
        )
        self.cmp_jump.on_click(lambda e: self._post_value(self._jump_pair, e.target.value))
        self.cmp_list.on_update(self._on_pick(self.cmp_list, self._pick_pair))

    def _build_more_tabs(self) -> None:
        super()._build_more_tabs()
        self.layer_boxes["ghost"].label = "Run B (ghost)"

    def _fill_list(self, by: SortBy) -> None:
        items = self.comparison.items
        self._cmp_order = [self._cmp_at[d.key] for d in sort_disagreements(items, by)]
        self._cmp_options = {}
        labels = [NONE_OPTION]
        for k in self._cmp_order:
            label = disagreement_option(k, items[k])
            self._cmp_options[label] = k
            labels.append(label)
        self.cmp_list.options = tuple(labels)
        if self.cmp_pick is not None:
            self.cmp_list.value = disagreement_option(self.cmp_pick, items[self.cmp_pick])

    # -- jobs (worker thread) --------------------------------------------------------------

    def _pick_pair(self, label: str) -> None:
        k = self._cmp_options.get(label)
        if k is None:
            self.cmp_pick = None
            self.selection = None
            self._update_selection()
            return
        self._show_pair(k)

    def _show_pair(self, k: int) -> None:
        d: Disagreement = self.comparison.items[k]
        self.cmp_pick = k
        label = disagreement_option(k, d)
        if self.cmp_list.value != label:
            self.cmp_list.value = label
        self._select(d.key)

    def _jump_pair(self, label: str) -> None:
        """The previous or next entry of the list in its current order."""
        order = self._cmp_order
        if not order:
            self.cmp_html.content = pair_html("", "", "<i>the runs agree on every detection</i>")
            return
        forward = label.endswith("▶")
        if self.cmp_pick is None or self.cmp_pick not in order:
            k = order[0] if forward else order[-1]
        else:
            at = order.index(self.cmp_pick) + (1 if forward else -1)
            k = order[min(max(at, 0), len(order) - 1)]
        self._show_pair(k)

    # -- drawing (worker thread) -----------------------------------------------------------

    def _draw(self, frame: int) -> None:
        super()._draw(frame)
        if not self._b_read and self._first_draw_at is not None:
            self._b_read = True
            read_now = getattr(self.app.ghost_variant.model, "read_now", None)
            if callable(read_now):
                read_now()

    def _update_selection(self) -> None:
        super()._update_selection()
        self._update_pair()

    def _update_pair(self) -> None:
        """Both runs' inspectors of the selected detection (when it is in the shown frame)."""
        view = self.last_view
        sel = self.selection
        if view is None or sel is None or sel[0] != view.shown:
            self.cmp_html.content = EMPTY_PAIR
            self._b_choice.set(np.zeros((0, 2, 3)), GHOST_COLOR)
            return
        model_b = self.app.ghost_variant.model
        view_b = _view_at(model_b, sel[0])
        rec_a = next((r for r in view.associations if r.index == sel[1]), None)
        rec_b = (
            None
            if view_b is None
            else next((r for r in view_b.associations if r.index == sel[1]), None)
        )
        c = self.comparison
        k = self._cmp_at.get(sel)
        fa = fb = twin_a = twin_b = None
        if k is not None:
            d = c.items[k]
            option = html.escape(disagreement_option(k, d))
            note = f"<div style='font-size:0.82em'><b>disagreement</b> {option}</div>"
            fa, fb, twin_a = d.a.final, d.b.final, d.counterpart
            twin_b = None if fb is None else c.correspondence.b_to_a.get(fb)
        else:
            note = (
                "<div style='font-size:0.82em;color:#1e8449'>the runs agree on this detection</div>"
            )
        ins_a = _inspector(self.variant.model, view, rec_a)
        ins_b = (
            "<div>still reading run B…</div>"
            if view_b is None
            else _inspector(model_b, view_b, rec_b)
        )
        self.cmp_html.content = pair_html(
            side_html("A", c.label_a, fa, twin_a, ins_a, disagrees=k is not None),
            side_html("B", c.label_b, fb, twin_b, ins_b, disagrees=k is not None),
            note,
        )
        self._draw_b_choice(rec_b, view_b)

    def _draw_b_choice(self, rec: Any, view_b: FrameView | None) -> None:
        """A magenta line from the detection to the landmark run B chose for it."""
        seg = np.zeros((0, 2, 3))
        if rec is not None and view_b is not None and rec.landmark is not None:
            st = view_b.landmarks.get(rec.landmark)
            if st is not None:
                seg = np.array([[np.asarray(rec.position_world), np.asarray(st.mean)]])
        self._b_choice.set(seg, GHOST_COLOR)
        self._b_choice.show(self.layers.flags.ghost)

    def _refresh_rerun(self) -> None:
        """The pair view has no re-runs: the Re-run tab says so; the metrics of both runs
        (which may still be computed) are refreshed in the Compare folder."""
        self.progress.visible = False
        self.rerun_html.content = (
            '<div id="bpda-rerun" style="font-size:0.82em">Re-runs are off in the two-log '
            "view: open one log alone to re-run it.</div>"
        )
        self.metrics_html.content = ""
        self.cmp_metrics.content = pair_metrics_html(
            self.variant.model, self.app.ghost_variant.model
        )


def _view_at(model: RunModel, frame: int) -> FrameView | None:
    """``model``'s view of ``frame``, or ``None`` while that frame is not read yet."""
    if frame >= model.num_frames():
        return None
    try:
        return model.frame_view(frame)
    except ViewerError:
        return None


def _inspector(model: RunModel, view: FrameView, rec: Any) -> str:
    """The existing inspector of one decision (``rec`` in ``view``) for ``model``."""
    if rec is None:
        return "<div>no association record for this detection</div>"
    det = None
    try:
        dets = model.inputs.detections(rec.frame)
        pos = next((k for k, r in enumerate(view.associations) if r.index == rec.index), None)
        if pos is not None and pos < len(dets):
            det = dets[pos]
    except (ViewerError, ValueError, IndexError):
        det = None
    return association_html(
        rec, model.class_names, judge(rec, model.index, view.landmarks), det, view.landmarks
    )
