"""The side panel of one browser's session (docs/viewer.md): its widgets, built in two
steps (what the first frame needs, then the Re-run, Plots and Layers tabs), and the slow
refresh of its status, slider marks, lists, plots and re-run panel.

:class:`SessionPanel` is the GUI half of :class:`~bpda_slam.viewer.session.ClientSession`;
the session's callbacks and jobs act on the widgets made here.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from .closures import closure_html, closure_option
from .estimator_runs import BACKEND_MODES, STRATEGIES, Variant
from .inspector import EMPTY_ASSOCIATION, EMPTY_LANDMARK, ambiguous_option
from .panels import metrics_table_html, status_html
from .plots import Plots
from .scene import SceneLayers
from .style import legend_html
from .timeline import SPEEDS, RenderWorker, slider_marks

if TYPE_CHECKING:
    from .app import ViewerApp

PANEL_WIDTH = 470
PLOTS_DELAY_S = 2.0
"""Plots are first drawn this long after the first frame (their first layout is slow in a
software-rendered browser; the scene comes first)."""
NONE_OPTION = "(none)"
MAX_LIST = 400
"""At most this many entries in the list of ambiguous decisions."""
PANEL_CSS = "<style>.mantine-Slider-markLabel{margin-top:0.32rem}</style>"
"""The slider's mark labels sit close under the track, where the thumb covers the one it
stands on (the last frame, where a log opens): moved down below the thumb."""


def status_with_css(v: Variant, base: Variant) -> str:
    """The status line, carrying :data:`PANEL_CSS` (the status element is always shown)."""
    return PANEL_CSS + status_html(v, base)


class SessionPanel:
    """The widgets of one session's side panel and their refresh (see the module docstring).

    Mixed into :class:`~bpda_slam.viewer.session.ClientSession`, whose state it reads."""

    app: ViewerApp
    client: Any
    variant: Variant
    ghost: Variant | None
    layers: SceneLayers
    worker: RenderWorker
    follow: bool
    _closed: bool
    _first_draw_at: float | None
    _plots_due: bool
    _tabs_built: bool
    _last_slow: float
    _marks_key: tuple[Any, ...]
    _amb_key: tuple[Any, ...]
    _amb_options: dict[str, tuple[int, int]]
    _lc_key: tuple[Any, ...]
    _lc_options: dict[str, int]
    _build_camera_controls: Callable[[Any], None]  # SessionCamera

    # -- GUI ---------------------------------------------------------------------------

    def _build_gui(self) -> None:
        # No icons: viser reads each from a 21,000-entry zip archive on first use, which
        # delays the first browser's session (docs/benchmarks.md).
        gui = self.client.gui
        gui.configure_theme(control_width="large", show_share_button=False)
        try:
            gui.main_panel.dock_right()
            gui.main_panel.set_width(PANEL_WIDTH)
        except AttributeError:  # older viser: the floating panel is fine
            pass
        model = self.variant.model
        total = max(model.total_frames, 1)
        self.status_html = gui.add_html(status_with_css(self.variant, self.app.base_variant))
        self.slider = gui.add_slider(
            "Frame",
            min=0,
            max=total - 1,
            step=1,
            initial_value=0,
            marks=slider_marks(total, []),
            hint="Scrub through the run; marks show frames with ambiguous decisions and "
            "loop-closure candidates (⟲: accepted)",
        )
        self.play = gui.add_button("Play", hint="Play / pause")
        self.speed = gui.add_dropdown("Speed (frames/s)", SPEEDS, initial_value="10")
        self.step = gui.add_button_group("Step", ("−10", "−1", "+1", "+10"))
        self.jump = gui.add_button_group(
            "Jump", ("◀ ambiguous", "ambiguous ▶", "◀ tempered", "tempered ▶")
        )
        self._build_camera_controls(gui)
        self.follow_box = gui.add_checkbox(
            "Follow live",
            self.follow,
            visible=self.follow,
            hint="Keep showing the newest frame while the run streams in",
        )
        self.readout = gui.add_html("")
        self.legend = gui.add_html(legend_html(model.class_names))
        tabs = gui.add_tab_group()
        with tabs.add_tab("Inspect"):
            self.det_list = gui.add_dropdown(
                "Detection", (NONE_OPTION,), hint="This frame's detections"
            )
            self.amb_sort = gui.add_button_group("Ambiguous, by", ("entropy", "frame"))
            self.amb_list = gui.add_dropdown(
                "Ambiguous", (NONE_OPTION,), hint="Every ambiguous decision of the run"
            )
            self.lc_jump = gui.add_button_group("Loop closures", ("◀ candidate", "candidate ▶"))
            self.lc_list = gui.add_dropdown(
                "Closure candidates",
                (NONE_OPTION,),
                hint="Every candidate loop closure the run judged, accepted or not; its pairs "
                "are drawn in the frame it was judged",
            )
            self.lc_html = gui.add_html(closure_html(None))
            self.assoc_html = gui.add_html(EMPTY_ASSOCIATION)
            self.landmark_html = gui.add_html(EMPTY_LANDMARK)
        self.tabs = tabs
        self.slider.on_update(self._on_slider)
        self.play.on_click(lambda _: self.worker.post(self._toggle_play))
        self.speed.on_update(lambda e: self.worker.post(self._set_speed))
        self.step.on_click(lambda e: self._post_value(self._step, e.target.value))
        self.jump.on_click(lambda e: self._post_value(self._jump, e.target.value))
        self.follow_box.on_update(self._on_follow)
        self.det_list.on_update(self._on_pick(self.det_list, self._pick_detection))
        self.amb_list.on_update(self._on_pick(self.amb_list, self._pick_ambiguous))
        self.amb_sort.on_click(lambda e: self.worker.post(lambda: self._refresh_ambiguous(True)))
        self.lc_list.on_update(self._on_pick(self.lc_list, self._pick_closure))
        self.lc_jump.on_click(lambda e: self._post_value(self._jump_closure, e.target.value))

    def _build_more_tabs(self) -> None:
        """The Re-run, Plots and Layers tabs: built after the first frame (each GUI element
        costs the software-rendered browser time before it shows the frame)."""
        gui = self.client.gui
        tabs = self.tabs
        t = self.variant.toggles
        enabled = self.app.rerun is not None
        with tabs.add_tab("Re-run"):
            gui.add_html(
                '<div style="font-size:0.82em">Changing a setting re-runs the estimator on '
                "this run's inputs in a worker process and streams the new run in; the "
                "previous run stays as a ghost (magenta) and in the table below.</div>"
                if enabled
                else '<div style="font-size:0.82em">Re-runs need the run\'s inputs (a log or '
                "a data set); not available here.</div>"
            )
            self.tempering = gui.add_checkbox("Tempering", t.tempering, disabled=not enabled)
            self.backend_mode = gui.add_dropdown(
                "Back-end mode", BACKEND_MODES, initial_value=t.backend_mode, disabled=not enabled
            )
            self.strategy = gui.add_dropdown(
                "Strategy", STRATEGIES, initial_value=t.strategy, disabled=not enabled
            )
            self.alpha = gui.add_number(
                "CRP alpha",
                float(t.alpha),
                min=0.01,
                max=1000.0,
                step=0.01,
                disabled=not enabled,
            )
            self.progress = gui.add_progress_bar(100.0, animated=False)
            self.rerun_html = gui.add_html("")
            self.metrics_html = gui.add_html("")
        plots_tab = tabs.add_tab("Plots")
        self.plots = Plots(gui, plots_tab)
        with tabs.add_tab("Layers"):
            f = self.layers.flags
            self.layer_boxes = {
                "ground_truth": gui.add_checkbox("Ground truth", f.ground_truth),
                "trajectory": gui.add_checkbox("Estimated trajectory", f.trajectory),
                "landmarks": gui.add_checkbox("Landmarks", f.landmarks),
                "tentative": gui.add_checkbox("Tentative landmarks", f.tentative),
                "detections": gui.add_checkbox("Detections and rays", f.detections),
                "ghost": gui.add_checkbox("Previous run (ghost)", f.ghost),
                "closures": gui.add_checkbox("Loop-closure pairs", f.closures),
            }
        for box in (self.tempering, self.backend_mode, self.strategy, self.alpha):
            box.on_update(self._on_toggle)
        for box in self.layer_boxes.values():
            box.on_update(lambda e: self.worker.post(self._apply_layers))
        self._tabs_built = True

    def _post_value(self, fn: Callable[[str], None], value: str) -> None:
        self.worker.post(lambda: fn(value))

    def _refresh_slow(self, force: bool = False) -> None:
        """Status, slider marks, the ambiguous list, plots and the re-run panel."""
        if not self._tabs_built:
            return
        self._last_slow = time.monotonic()
        model = self.variant.model
        self.status_html.content = status_with_css(self.variant, self.app.base_variant)
        total = max(model.total_frames, 1)
        if int(self.slider.max) != total - 1:
            self.slider.max = total - 1
        closures = model.closures
        events = sorted(
            set(model.ambiguous_frames()) | set(model.tempered_frames()) | set(closures.frames())
        )
        accepted = closures.accepted_frames()
        key = (id(self.variant), total, len(events), len(accepted))
        if force or key != self._marks_key:
            self._marks_key = key
            self._set_marks(slider_marks(total, events, labelled=[(f, "⟲") for f in accepted]))
        self.follow_box.visible = not model.finished and not getattr(model, "loading", False)
        if model.finished and self.follow:
            self.follow = False
            self.follow_box.value = False
        self._refresh_ambiguous(force)
        self._refresh_closures(force)
        self._plots_due = True
        self._update_plots()
        self._refresh_rerun()

    def _update_plots(self) -> None:
        """Plots follow the run, but not before :data:`PLOTS_DELAY_S` after the first frame
        (their first layout is slow in a software-rendered browser; the scene comes first)."""
        if not self._plots_due or self._first_draw_at is None:
            return
        if time.monotonic() - self._first_draw_at < PLOTS_DELAY_S:
            return
        self._plots_due = False
        self.plots.update(self.variant.model.series())

    def _set_marks(self, marks: tuple[Any, ...]) -> None:
        from viser._messages import GuiSliderMark

        self.slider._marks = tuple(
            GuiSliderMark(float(m[0]), m[1])
            if isinstance(m, tuple)
            else GuiSliderMark(float(m), None)
            for m in marks
        )

    def _refresh_ambiguous(self, force: bool = False) -> None:
        model = self.variant.model
        by = str(self.amb_sort.value)
        key = (id(self.variant), len(model.index.ambiguous), by)
        if not force and key == self._amb_key:
            return
        self._amb_key = key
        recs = model.index.ambiguous_sorted(by)[:MAX_LIST]
        self._amb_options = {}
        labels = [NONE_OPTION]
        for r in recs:
            label = ambiguous_option(r)
            self._amb_options[label] = (r.frame, r.index)
            labels.append(label)
        self.amb_list.options = tuple(labels)
        self.amb_list.label = f"Ambiguous ({len(model.index.ambiguous)})"

    def _refresh_closures(self, force: bool = False) -> None:
        """The list of candidate closures (docs/viewer.md "Loop closures")."""
        cands = self.variant.model.closures.candidates()
        key = (id(self.variant), len(cands), tuple(c.status for c in cands))
        if not force and key == self._lc_key:
            return
        self._lc_key = key
        self._lc_options = {}
        labels = [NONE_OPTION]
        for k, c in list(enumerate(cands))[:MAX_LIST]:
            label = closure_option(k, c)
            self._lc_options[label] = k
            labels.append(label)
        self.lc_list.options = tuple(labels)
        taken = sum(c.outcome == "accepted" for c in cands)
        self.lc_list.label = f"Closure candidates ({len(cands)}, {taken} accepted)"

    def _refresh_rerun(self) -> None:
        v = self.variant
        self.progress.value = 100.0 * v.progress
        self.progress.visible = not v.model.finished
        base = self.app.base_variant
        lines = []
        if v is not base:
            secs = v.seconds
            took = f" in {secs:.1f} s" if secs is not None and v.status == "finished" else ""
            lines.append(
                f"showing re-run <b>{v.toggles.describe(base.toggles)}</b>: {v.status}{took}"
                + ("" if v.error is None else f" ({v.error})")
            )
        g = self.ghost
        if g is not None:
            lines.append(f"ghost: <b>{g.toggles.describe(base.toggles)}</b>")
        self.rerun_html.content = (
            '<div id="bpda-rerun" style="font-size:0.82em">' + "<br>".join(lines) + "</div>"
        )
        self.metrics_html.content = metrics_table_html(v, g, base.toggles)
