"""The browser viewer: a viser application over a run model (docs/viewer.md).

Library entry points (the CLI's ``bpda-slam view`` and ``bpda-slam demo`` call them):

- :func:`serve_log` opens a run log (:class:`~bpda_slam.viewer.model.LogRun`);
- :func:`serve_demo` simulates a data set, runs the estimator live in a background thread and
  streams every step into the view (:class:`~bpda_slam.viewer.model.LiveRun`), then leaves the
  finished run open;
- :func:`serve_model` serves any :class:`~bpda_slam.viewer.model.RunModel`.

Each returns a :class:`ViewerHandle` (``.url``, ``.port``, ``.stop()``). The server binds
``127.0.0.1`` unless told otherwise.

Every browser gets its own :class:`ClientSession`: its own GUI (``client.gui``), scene nodes
(``client.scene``), timeline, selection and shown variant. GUI callbacks only record what was
asked; the session's :class:`~bpda_slam.viewer.timeline.RenderWorker` applies it, drawing the
newest requested frame.
"""

from __future__ import annotations

import html
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bpda_slam.core.config import Config, ConfigError, apply_dataset_settings
from bpda_slam.core.types import LandmarkStatus

from .closures import closure_html, closure_option
from .estimator_runs import (
    BACKEND_MODES,
    STRATEGIES,
    RerunService,
    Toggles,
    Variant,
    config_key,
    resolve_config,
)
from .evaluation import TABLE_ROWS
from .inspector import (
    EMPTY_ASSOCIATION,
    EMPTY_LANDMARK,
    ambiguous_option,
    association_html,
    detection_option,
    existence_html,
    judge,
    landmark_html,
    statistics_html,
)
from .model import (
    DatasetInputs,
    FrameView,
    LiveRun,
    LogRun,
    RunModel,
    ViewerError,
)
from .plots import Plots
from .scene import DETECTION_SIZE, LayerFlags, SceneLayers
from .scene_geometry import nearest_to_ray
from .scene_nodes import Click
from .server import announce as announce_url
from .server import server_url, show_notice, start_server
from .style import is_false_positive, legend_html
from .timeline import SPEEDS, PlayClock, RenderWorker, next_event, slider_marks

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
PANEL_WIDTH = 470
SLOW_REFRESH_S = 1.0
PLOTS_DELAY_S = 2.0
"""While a run streams, plots, marks and lists are refreshed at most this often."""
NONE_OPTION = "(none)"
PICK_RADIUS = 0.75 * DETECTION_SIZE
"""Metres: a landmark click within this distance of a detection selects the detection."""
MAX_LIST = 400
"""At most this many entries in the list of ambiguous decisions."""
AFTER_FIRST_FRAME_S = 3.0
"""A session builds what the first frame does not need this long after drawing it."""
READ_AFTER_FIRST_FRAME_S = 1.0
"""A long log's first frames are shown at once; the rest is read this long after the first
frame is drawn (reading competes with the browser for the CPU and the server's GIL)."""
READ_DEFER_S = 5.0
"""...or this long after the log was opened, when no browser has drawn a frame by then."""


# ----------------------------------------------------------------------------- session


class ClientSession:
    """One browser: GUI, scene layers, timeline, selection and the variant it shows."""

    def __init__(self, app: ViewerApp, client: Any) -> None:
        self.app = app
        self.client = client
        self.variant: Variant = app.acquire(None)
        self.ghost: Variant | None = None
        self.selection: tuple[int, int] | None = None
        self.landmark: int | None = None
        self.last_view: FrameView | None = None
        self.clock = PlayClock(10.0)
        self.render_ms: deque[float] = deque(maxlen=10_000)
        self.errors: list[str] = []
        self._seen: tuple[Any, ...] = ()
        self._last_slow = 0.0
        self._marks_key: tuple[Any, ...] = ()
        self._det_options: dict[str, int] = {}
        self._amb_options: dict[str, tuple[int, int]] = {}
        self._amb_key: tuple[Any, ...] = ()
        self._lc_options: dict[str, int] = {}
        self._lc_key: tuple[Any, ...] = ()
        self.closure_pick: int | None = None
        """The loop-closure candidate picked from the list (index in the run's candidates)."""
        self._closed = False
        self._plots_due = False
        self._first_draw_at: float | None = None
        self._tabs_built = False
        self.ready = threading.Event()
        """Set once everything is built (the first frame, then :meth:`_after_first_frame`)."""
        model = self.variant.model
        loading = bool(getattr(model, "loading", False))
        self.follow = not model.finished and not loading
        self._reframe = loading
        """Frame the camera and the ground truth again once the whole log is read, and show
        its last frame unless the user went elsewhere."""
        inputs = model.inputs
        self.layers = SceneLayers(
            client.scene,
            model.class_names,
            sensor=getattr(inputs, "sensor", None),
            min_observations=_min_observations(model.config),
            on_detection_click=self._on_detection_click,
            on_landmark_click=self._on_landmark_click,
        )
        self._build_gui()
        self._set_camera()
        self.worker = RenderWorker(
            self._draw,
            tick=self._tick,
            wait_hint=self.clock.wait,
            on_error=self._error,
            name=f"bpda-render-{client.client_id}",
        )
        n = model.num_frames()
        start = (n - 1 if n else 0) if (model.finished or self.follow or loading) else 0
        self._start_frame = start
        self._goto(start)
        # The ground truth, slider marks, lists and plots follow the first frame
        # (:meth:`_after_first_frame`): the browser shows the frame before it works through them.

    # -- GUI ---------------------------------------------------------------------------

    def _build_gui(self) -> None:
        # No icons: viser reads each from a 21,000-entry zip archive on first use, which cost
        # about 0.9 s of the first browser's session for five icons.
        gui = self.client.gui
        gui.configure_theme(control_width="large", show_share_button=False)
        try:
            gui.main_panel.dock_right()
            gui.main_panel.set_width(PANEL_WIDTH)
        except AttributeError:  # older viser: the floating panel is fine
            pass
        model = self.variant.model
        total = max(model.total_frames, 1)
        self.status_html = gui.add_html(self._status_text())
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
        self.det_list.on_update(self._on_detection_list)
        self.amb_list.on_update(self._on_ambiguous_list)
        self.amb_sort.on_click(lambda e: self.worker.post(lambda: self._refresh_ambiguous(True)))
        self.lc_list.on_update(self._on_closure_list)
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

    def _set_camera(self) -> None:
        """Look down at the whole run: the trajectory and the landmarks of its last frame
        (for a run still streaming, the whole ground-truth world when known)."""
        model = self.variant.model
        inputs = model.inputs
        pts: list[np.ndarray] = []
        gt = inputs.ground_truth_positions()
        if gt is not None and len(gt):
            pts.append(np.asarray(gt))
        n = model.num_frames()
        if model.finished and n:
            view = model.frame_view(n - 1)
            pts.append(view.trajectory_positions)
            pts += [np.array([s.mean for s in view.landmarks.values()]).reshape(-1, 3)]
        elif inputs.ground_truth_landmarks:
            pts.append(np.array([g.position for g in inputs.ground_truth_landmarks]))
        if not pts:
            return
        allp = np.concatenate([p.reshape(-1, 3) for p in pts])
        allp = allp[np.isfinite(allp).all(axis=1)]
        if not len(allp):
            return
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        self.layers.set_grid(lo, hi)
        center = 0.5 * (lo + hi)
        center[2] = 0.0
        ext = float(max(np.max((hi - lo)[:2]), 6.0))
        try:
            cam = self.client.camera
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.position = tuple(center + np.array([0.0, -0.55, 0.95]) * ext)
            cam.look_at = tuple(center)  # after position (which moves look_at along)
        except (AttributeError, RuntimeError, ValueError):
            pass

    # -- callbacks (viser's threads): record the intent, let the worker act ------------

    def _on_slider(self, event: Any) -> None:
        if event.client is not None and self.follow:
            head = self.variant.model.num_frames() - 1
            if int(self.slider.value) < head:
                self.worker.post(lambda: self._set_follow(False))
        self.worker.request(int(self.slider.value))

    def _on_follow(self, event: Any) -> None:
        if event.client is not None:
            value = bool(self.follow_box.value)
            self.worker.post(lambda: self._set_follow(value))

    def _on_detection_click(self, click: Click) -> None:
        self.worker.post(lambda: self._click_detection(click.instance))

    def _on_landmark_click(self, click: Click) -> None:
        self.worker.post(lambda: self._click_landmark(click))

    def _on_detection_list(self, event: Any) -> None:
        if event.client is None:
            return
        label = self.det_list.value
        self.worker.post(lambda: self._pick_detection(label))

    def _on_ambiguous_list(self, event: Any) -> None:
        if event.client is None:
            return
        label = self.amb_list.value
        self.worker.post(lambda: self._pick_ambiguous(label))

    def _on_closure_list(self, event: Any) -> None:
        if event.client is None:
            return
        label = self.lc_list.value
        self.worker.post(lambda: self._pick_closure(label))

    def _on_toggle(self, event: Any) -> None:
        if event.client is not None:
            self.worker.post(self._toggles_changed)

    # -- jobs (worker thread) ---------------------------------------------------------

    def _frame(self) -> int:
        t = self.worker.target
        return 0 if t is None else int(t)

    def _goto(self, frame: int) -> None:
        total = max(self.variant.model.total_frames, 1)
        t = int(min(max(frame, 0), total - 1))
        if int(self.slider.value) != t:
            self.slider.value = t  # runs _on_slider (client None) -> request
        self.worker.request(t)

    def _set_follow(self, value: bool) -> None:
        self.follow = value
        if bool(self.follow_box.value) != value:
            self.follow_box.value = value
        if value:
            self._goto(self.variant.model.num_frames() - 1)

    def _toggle_play(self) -> None:
        if self.clock.playing:
            self.clock.stop()
            self.play.label = "Play"
            return
        model = self.variant.model
        if self._frame() >= model.total_frames - 1:
            self._goto(0)
        self._set_follow(False)
        self.clock.start()
        self.play.label = "Pause"

    def _set_speed(self) -> None:
        self.clock.fps = float(self.speed.value)

    def _step(self, label: str) -> None:
        delta = {"−10": -10, "−1": -1, "+1": 1, "+10": 10}.get(label, 0)
        self._set_follow(False)
        self._goto(self._frame() + delta)

    def _jump(self, label: str) -> None:
        model = self.variant.model
        events = model.tempered_frames() if "tempered" in label else model.ambiguous_frames()
        target = next_event(events, self._frame(), forward=label.endswith("▶"))
        if target is None:
            self.readout.content = self._readout(
                self.last_view, note=f"no {label.strip('◀▶ ')} decision that way"
            )
            return
        self._set_follow(False)
        recs = [r for r in model.frame_view(target).associations if r.ambiguous or r.tempered]
        if recs:
            best = max(recs, key=lambda r: r.entropy)
            self.selection = (best.frame, best.index)
            self.landmark = None
        self._goto(target)

    def _click_detection(self, i: int) -> None:
        keys = self.layers.detection_keys
        if 0 <= i < len(keys):
            self._select(keys[i])

    def _click_landmark(self, click: Click) -> None:
        """A landmark was hit; a detection inside its ellipsoid close to the pick ray wins
        (detections usually sit inside the ellipsoid of the landmark they joined)."""
        if self.layers.flags.detections:
            k = nearest_to_ray(
                self.layers.detection_positions,
                click.ray_origin,
                click.ray_direction,
                PICK_RADIUS,
            )
            if k is not None:
                self._click_detection(k)
                return
        ids = self.layers.landmark_ids
        i = click.instance
        if 0 <= i < len(ids):
            self.landmark = int(ids[i])
            self.selection = None
            self._update_selection()

    def _pick_detection(self, label: str) -> None:
        idx = self._det_options.get(label)
        if idx is None:
            self.selection = None
            self._update_selection()
            return
        view = self.last_view
        if view is not None:
            self._select((view.shown, idx))

    def _pick_ambiguous(self, label: str) -> None:
        key = self._amb_options.get(label)
        if key is not None:
            self._select(key)

    def _pick_closure(self, label: str) -> None:
        """Show a candidate closure picked from the list: its frame, its pairs, its scores."""
        k = self._lc_options.get(label)
        cands = self.variant.model.closures.candidates()
        if k is None or not 0 <= k < len(cands):
            self.closure_pick = None
            self.lc_html.content = closure_html(None)
            return
        self.closure_pick = k
        self.lc_html.content = closure_html(cands[k])
        self._set_follow(False)
        self._goto(cands[k].frame)

    def _jump_closure(self, label: str) -> None:
        """The previous or next frame in which a candidate closure was judged."""
        model = self.variant.model
        target = next_event(model.closures.frames(), self._frame(), forward=label.endswith("▶"))
        if target is None:
            self.readout.content = self._readout(
                self.last_view, note="no loop-closure candidate that way"
            )
            return
        cands = model.closures.candidates()
        self.closure_pick = next(k for k, c in enumerate(cands) if c.frame == target)
        self.lc_html.content = closure_html(cands[self.closure_pick])
        self._set_follow(False)
        self._goto(target)

    def _select(self, key: tuple[int, int]) -> None:
        """Select detection ``(frame, index)`` (moving to its frame if needed)."""
        self.selection = key
        self.landmark = None
        if self.last_view is not None and self.last_view.shown == key[0]:
            self._update_selection()
        else:
            self._set_follow(False)
            self._goto(key[0])

    def _apply_layers(self) -> None:
        flags = LayerFlags(**{k: bool(b.value) for k, b in self.layer_boxes.items()})
        self.layers.set_flags(flags)
        self.worker.invalidate()

    def _toggles_changed(self) -> None:
        service = self.app.rerun
        if service is None:
            return
        t = Toggles(
            bool(self.tempering.value),
            str(self.backend_mode.value),
            str(self.strategy.value),
            float(self.alpha.value),
        )
        try:
            config = t.apply(self.app.base_variant.config)
        except (ConfigError, ValueError) as exc:
            self.rerun_html.content = f'<div style="color:#c0392b">{exc}</div>'
            return
        new = service.acquire(config)
        old = self.variant
        if new is old:
            service.release(new)
            return
        if old.status == "finished" or (old.pinned and old.model.finished):
            self.ghost = old
        self.variant = new
        service.release(old)
        self.selection = None
        self.landmark = None
        self.layers.clear_selection()
        self.assoc_html.content = EMPTY_ASSOCIATION
        self.landmark_html.content = EMPTY_LANDMARK
        self._marks_key = ()
        self._amb_key = ()
        self._lc_key = ()
        self.closure_pick = None
        self.lc_html.content = closure_html(None)
        if not new.model.finished:
            self._set_follow(True)
        self._refresh_slow(force=True)
        self.worker.invalidate()

    # -- drawing (worker thread) ------------------------------------------------------

    def _draw(self, frame: int) -> None:
        t0 = time.perf_counter()
        model = self.variant.model
        if model.num_frames() == 0:
            self.readout.content = self._readout(None, note="waiting for the first frame…")
        else:
            view = model.frame_view(frame)
            with self.client.atomic():
                self.layers.draw(view)
                self._draw_closures(view)
                self._draw_ghost(frame)
                self.last_view = view
                self._update_detection_list(view)
                self._update_selection()
                self.readout.content = self._readout(view)
            self.render_ms.append(1e3 * (time.perf_counter() - t0))
        if self._first_draw_at is None:
            self._first_draw_at = time.monotonic()
            read_now = getattr(model, "read_now", None)
            if callable(read_now):  # a long log: the rest waits for the first frame
                t = threading.Timer(READ_AFTER_FIRST_FRAME_S, read_now)
                t.daemon = True
                t.start()
            timer = threading.Timer(
                AFTER_FIRST_FRAME_S, lambda: self.worker.post(self._after_first_frame)
            )
            timer.daemon = True
            timer.start()

    def _after_first_frame(self) -> None:
        """What the first frame does not need, :data:`AFTER_FIRST_FRAME_S` after it (the
        browser shows the frame before it works through these): the Re-run, Plots and
        Layers tabs, the ground-truth layer (its trajectory and landmark boxes cost the
        software-rendered browser about as much as the frame), the slider marks, the
        ambiguous list, the status and the re-run panel."""
        if self._closed:
            return
        self._build_more_tabs()
        inputs = self.variant.model.inputs
        self.layers.set_ground_truth(inputs.ground_truth_positions(), inputs.ground_truth_landmarks)
        self._refresh_slow(force=True)
        self.ready.set()

    def _draw_closures(self, view: FrameView) -> None:
        """The pairs of the candidate closures judged before the shown frame; the panel
        describes that candidate, or keeps the one picked from the list."""
        here = self.variant.model.closures.at(view.shown)
        self.layers.draw_closures(here)
        if here:
            self.lc_html.content = closure_html(here[-1])

    def _draw_ghost(self, frame: int) -> None:
        g = self.ghost
        if g is None or not self.layers.flags.ghost or g.model.num_frames() == 0:
            self.layers.draw_ghost(None)
            return
        self.layers.draw_ghost(g.model.frame_view(min(frame, g.model.num_frames() - 1)))

    def _update_detection_list(self, view: FrameView) -> None:
        self._det_options = {}
        labels = [NONE_OPTION]
        for r in view.associations:
            label = detection_option(r)
            self._det_options[label] = r.index
            labels.append(label)
        self.det_list.options = tuple(labels)

    def _update_selection(self) -> None:
        view = self.last_view
        if view is None:
            return
        model = self.variant.model
        if self.selection is not None and self.selection[0] == view.shown:
            rec = next((r for r in view.associations if r.index == self.selection[1]), None)
            if rec is not None:
                self.layers.highlight_association(rec, view.landmarks)
                det = None
                try:
                    dets = model.inputs.detections(rec.frame)
                    pos = next(
                        (k for k, r in enumerate(view.associations) if r.index == rec.index), None
                    )
                    if pos is not None and pos < len(dets):
                        det = dets[pos]
                except (ViewerError, ValueError, IndexError):
                    det = None
                self.assoc_html.content = association_html(
                    rec,
                    model.class_names,
                    judge(rec, model.index, view.landmarks),
                    det,
                    view.landmarks,
                )
                self.landmark_html.content = EMPTY_LANDMARK
                label = detection_option(rec)
                if label in self._det_options:
                    self.det_list.value = label
                return
        if self.selection is not None:
            self.selection = None
            self.assoc_html.content = EMPTY_ASSOCIATION
        if self.landmark is not None:
            st = view.landmarks.get(self.landmark)
            if st is not None:
                contrib = model.index.contributions.get(self.landmark, [])
                self.layers.highlight_landmark(st, contrib, view.shown)
                self.landmark_html.content = landmark_html(
                    st,
                    model.class_names,
                    contrib,
                    view.shown,
                    model.index.identity(self.landmark),
                    existence=self._existence(self.landmark, view.shown),
                )
                self.assoc_html.content = EMPTY_ASSOCIATION
                return
            self.landmark_html.content = (
                f'<div id="bpda-landmark" style="font-size:0.85em">Landmark L{self.landmark} '
                f"does not exist at frame {view.shown}."
                f"{self._existence(self.landmark, view.shown)}</div>"
            )
        self.layers.clear_selection()

    def _existence(self, landmark: int, frame: int) -> str:
        """The landmark inspector's existence section (docs/design-existence.md) with the
        run's thresholds (its resolved configuration, else the defaults)."""
        model = self.variant.model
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

    def _readout(self, view: FrameView | None, note: str = "") -> str:
        model = self.variant.model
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

    def _status_text(self) -> str:
        v = self.variant
        m = v.model
        base = self.app.base_variant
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

    # -- periodic (worker thread) -------------------------------------------------------

    def _tick(self) -> None:
        if self._closed:
            return
        self._update_plots()
        model = self.variant.model
        n = self.clock.due()
        if n:
            last = model.num_frames() - 1
            t = self._frame() + n
            if t >= last:
                t = last
                if model.finished:
                    self._toggle_play()
            self._goto(t)
        g = self.ghost
        seen = (
            id(self.variant),
            model.version,
            self.variant.status,
            None if g is None else g.model.version,
        )
        if seen != self._seen:
            self._seen = seen
            if self._reframe and model.finished and self.variant is self.app.base_variant:
                self._reframe = False
                self._set_camera()
                if self._frame() == self._start_frame and model.num_frames():
                    self._goto(model.num_frames() - 1)
                if self._tabs_built:
                    inputs = model.inputs
                    self.layers.set_ground_truth(
                        inputs.ground_truth_positions(), inputs.ground_truth_landmarks
                    )
            if self.follow and model.num_frames():
                head = model.num_frames() - 1
                if head != self._frame():
                    self._goto(head)
            done = model.finished
            if done or time.monotonic() - self._last_slow >= SLOW_REFRESH_S:
                self._refresh_slow()

    def _refresh_slow(self, force: bool = False) -> None:
        """Status, slider marks, the ambiguous list, plots and the re-run panel."""
        if not self._tabs_built:
            return
        self._last_slow = time.monotonic()
        model = self.variant.model
        self.status_html.content = self._status_text()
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

    # -- lifetime -----------------------------------------------------------------------

    def _error(self, exc: BaseException) -> None:
        text = "".join(traceback.format_exception(exc))
        self.errors.append(text)
        print(
            f"bpda-slam viewer: error in client {self.client.client_id}:\n{text}", file=sys.stderr
        )

    def close(self) -> None:
        self._closed = True
        self.worker.stop()
        self.app.release(self.variant)


def _min_observations(config: dict[str, Any]) -> float:
    lm = config.get("landmarks") if isinstance(config, dict) else None
    if isinstance(lm, dict) and isinstance(lm.get("min_observations"), int | float):
        return float(lm["min_observations"])
    return 3.0


def _metric(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _pending_text(model: RunModel) -> str:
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
            cells += f"<td>{_metric(a) if prev is not None else _pending_text(ghost.model)}</td>"
        cells += f"<td>{_metric(b) if cur is not None else _pending_text(current.model)}</td>"
        if ghost is not None:
            d = ""
            if isinstance(a, int | float) and isinstance(b, int | float):
                diff = float(b) - float(a)
                color = "#555"
                if better and abs(diff) > 1e-12:
                    color = "#1e8449" if diff * better > 0 else "#c0392b"
                d = f'<span style="color:{color}">{diff:+.3g}</span>'
            cells += f"<td>{d}</td>"
        rows.append(f"<tr>{cells}</tr>")
    note = (
        '<div style="font-size:0.75em;color:#666">Δ = this run − previous; green is better, '
        "red worse (DESIGN.md §5 metrics of the converged result).</div>"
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


# ----------------------------------------------------------------------------- app


class ViewerApp:
    """A viser server showing one run (and its live variants) to any number of browsers."""

    def __init__(
        self,
        model: RunModel,
        *,
        source: str | None = None,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        title: str | None = None,
        max_workers: int = 2,
        prewarm: bool = True,
        server: Any = None,
    ) -> None:
        self.model = model
        self.rerun: RerunService | None = None
        if source is not None:
            self.rerun = RerunService(
                source, model, model.inputs, max_workers=max_workers, prewarm=prewarm
            )
            self.base_variant = self.rerun.base
        else:
            cfg = resolve_config(model.config) if model.config else Config().resolved()
            self.base_variant = Variant(
                config_key(cfg), cfg, model, "finished" if model.finished else "running"
            )
            self.base_variant.pinned = True
        label = title or f"bpda-slam · {model.label}"
        if server is None:
            server = start_server(host, port, label)
        else:
            server.gui.set_panel_label(label)
        self.server = server
        self.sessions: dict[int, ClientSession] = {}
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self.server.on_client_disconnect(self._disconnect)
        self.server.on_client_connect(self._connect)  # also runs for clients already here

    @property
    def host(self) -> str:
        return self.server.get_host()

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return server_url(self.server)

    def acquire(self, config: dict[str, Any] | None) -> Variant:
        """The variant for ``config`` (``None``: the base run)."""
        if config is None or self.rerun is None:
            if self.rerun is not None:
                return self.rerun.acquire(self.base_variant.config)
            self.base_variant.subscribers += 1
            return self.base_variant
        return self.rerun.acquire(config)

    def release(self, variant: Variant) -> None:
        if self.rerun is not None:
            self.rerun.release(variant)
        else:
            variant.subscribers = max(0, variant.subscribers - 1)

    def _connect(self, client: Any) -> None:
        session = ClientSession(self, client)
        with self._lock:
            self.sessions[client.client_id] = session

    def _disconnect(self, client: Any) -> None:
        with self._lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None:
            session.close()

    def wait_for_clients(self, n: int = 1, timeout: float = 30.0) -> list[ClientSession]:
        """Block until ``n`` browsers are connected (tests)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                if len(self.sessions) >= n:
                    return list(self.sessions.values())
            time.sleep(0.02)
        raise TimeoutError(f"{n} client(s) did not connect within {timeout} s")

    def stop(self) -> None:
        """Close every session, the re-run workers and the server (idempotent)."""
        if self._stopped.is_set():
            return
        self._stopped.set()
        with self._lock:
            sessions = list(self.sessions.values())
            self.sessions.clear()
        for s in sessions:
            s.close()
        if self.rerun is not None:
            self.rerun.close()
        self.server.stop()
        close = getattr(self.model, "close", None)
        if callable(close):
            close()

    def wait(self) -> None:
        """Block until :meth:`stop` (or Ctrl+C, which stops the app)."""
        try:
            while not self._stopped.wait(0.5):
                pass
        except KeyboardInterrupt:
            self.stop()


class ViewerHandle:
    """A running viewer: ``url``, ``port``, :meth:`stop`, :meth:`wait`; ``model`` is the run
    shown first (for ``serve_demo``, :meth:`wait_finished` waits for the live run)."""

    def __init__(self, app: ViewerApp, thread: threading.Thread | None = None) -> None:
        self.app = app
        self._thread = thread

    @property
    def url(self) -> str:
        return self.app.url

    @property
    def port(self) -> int:
        return self.app.port

    @property
    def model(self) -> RunModel:
        return self.app.model

    def stop(self) -> None:
        self.app.stop()

    def wait(self) -> None:
        self.app.wait()

    def wait_finished(self, timeout: float | None = None) -> bool:
        """Wait for the live run of :func:`serve_demo` to finish (True if it did)."""
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return bool(self.app.model.finished)

    def __enter__(self) -> ViewerHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve_model(
    model: RunModel,
    *,
    source: str | None = None,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    block: bool = True,
    announce: bool = True,
    prewarm: bool = True,
) -> ViewerHandle:
    """Serve any run model; ``source`` (a log path or data set spec) enables re-runs."""
    app = ViewerApp(model, source=source, host=host, port=port, prewarm=prewarm)
    handle = ViewerHandle(app)
    if announce:
        announce_url(app.server, model.label)
    if block:
        handle.wait()
    return handle


def serve_log(
    path: str | Path,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    block: bool = True,
    *,
    announce: bool = True,
    prewarm: bool = True,
    server: Any = None,
) -> ViewerHandle:
    """Open the run log ``path`` in the viewer (``bpda-slam view LOG.mcap``). Raises
    ``RunLogError`` (a ``ValueError``) for a file that is not a run log.

    The server starts first (or is ``server``, from :func:`.server.start_server`) and the URL
    is announced before the log is opened: a browser loads the client while the log is
    indexed (docs/viewer.md, "Performance"). A log that fails to open stops the server."""
    if server is None:
        server = start_server(host, port, f"bpda-slam · {Path(path).name}")
        if announce:
            announce_url(server, str(path))
    notice = show_notice(server, f"opening {Path(path).name}…")
    try:
        model = LogRun(path, defer=READ_DEFER_S)
    except BaseException:
        server.stop()
        raise
    notice.remove()
    app = ViewerApp(model, source=str(path), prewarm=prewarm, server=server)

    def loaded() -> None:  # the whole log is in (LogRun reads it in the background)
        if model.finished and app.base_variant.status == "running":
            app.base_variant.status = "finished"

    model.listeners.append(loaded)
    loaded()
    handle = ViewerHandle(app)
    if block:
        handle.wait()
    return handle


def serve_demo(
    dataset: str = "sim:office",
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    block: bool = True,
    *,
    config: Config | None = None,
    announce: bool = True,
    prewarm: bool = True,
) -> ViewerHandle:
    """Simulate ``dataset``, run the estimator live and stream every step into the viewer
    (``bpda-slam demo``); the finished run stays open for scrubbing and re-runs."""
    from bpda_slam.datasets.base import dataset_settings
    from bpda_slam.datasets.registry import open_dataset

    ds = open_dataset(dataset)
    cfg = (
        config
        if config is not None
        else apply_dataset_settings(Config(), dataset_settings(ds))  # docs/datasets.md
    )
    model = LiveRun(f"{cfg.strategy.value} on {ds.name}", DatasetInputs(ds))
    model.start(cfg.resolved(), len(ds), ds.class_names)
    app = ViewerApp(model, source=dataset, host=host, port=port, prewarm=prewarm)
    thread = threading.Thread(
        target=_run_live, args=(ds, cfg, model, app), name="bpda-demo-run", daemon=True
    )
    handle = ViewerHandle(app, thread)
    if announce:
        announce_url(app.server, f"live run on {dataset}")
    thread.start()
    if block:
        handle.wait()
    return handle


def _run_live(ds: Any, cfg: Config, model: LiveRun, app: ViewerApp) -> None:
    """The demo's run: the pipeline with the live model as its sink, then the metrics."""
    from bpda_slam.core.estimator import Estimator
    from bpda_slam.core.pipeline import PipelineCancelled, run_pipeline

    from .evaluation import compute_run_metrics

    try:
        summary = run_pipeline(
            ds,
            Estimator(cfg, ds.class_names, ds.sensor),
            [model],
            should_stop=app._stopped.is_set,
        )
        model.set_metrics(compute_run_metrics(ds, summary, cfg))
        app.base_variant.status = "finished"
        app.base_variant.done_at = time.perf_counter()
    except PipelineCancelled:
        model.fail("stopped")
    except Exception as exc:
        model.fail(f"{type(exc).__name__}: {exc}")
        app.base_variant.status = "failed"
        traceback.print_exc()
