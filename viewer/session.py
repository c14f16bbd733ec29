"""One browser's session of the viewer (docs/viewer.md): its scene layers, timeline,
selection and the variant it shows.

Every browser gets its own :class:`ClientSession`: its own GUI (``client.gui``, built by
:class:`~bpda_slam.viewer.session_panel.SessionPanel`), scene nodes (``client.scene``),
timeline, selection and shown variant. GUI callbacks only record what was asked; the
session's :class:`~bpda_slam.viewer.timeline.RenderWorker` applies it, drawing the newest
requested frame.
"""

from __future__ import annotations

import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from bpda_slam.core.config import ConfigError

from .closures import closure_html
from .estimator_runs import Toggles, Variant
from .inspector import (
    EMPTY_ASSOCIATION,
    EMPTY_LANDMARK,
    association_html,
    detection_option,
    judge,
    landmark_html,
)
from .panels import landmark_existence_html, readout_html
from .scene import DETECTION_SIZE, LayerFlags, SceneLayers
from .scene_geometry import nearest_to_ray
from .scene_nodes import Click
from .session_camera import SessionCamera
from .session_panel import NONE_OPTION, SessionPanel
from .timeline import PlayClock, RenderWorker, next_event
from .views import FrameView, ViewerError

if TYPE_CHECKING:
    from .app import ViewerApp

SLOW_REFRESH_S = 1.0
"""While a run streams, the status, marks, lists and plots are refreshed at most this often."""
PICK_RADIUS = 0.75 * DETECTION_SIZE
"""Metres: a landmark click within this distance of a detection selects the detection."""
AFTER_FIRST_FRAME_S = 3.0
"""A session builds what the first frame does not need this long after drawing it."""
READ_AFTER_FIRST_FRAME_S = 1.0
"""A long log's first frames are shown at once; the rest is read this long after the first
frame is drawn (reading competes with the browser for the CPU and the server's GIL)."""


class ClientSession(SessionCamera, SessionPanel):
    """One browser: GUI, scene layers, timeline, selection, camera and the variant it shows."""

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
        self._init_camera()
        self._build_gui()
        self._set_camera()
        self.worker = RenderWorker(
            self._draw,
            tick=self._tick,
            wait_hint=self.clock.wait,
            on_error=self._error,
            name=f"bpda-render-{client.client_id}",
        )
        self._watch_camera()
        n = model.num_frames()
        start = (n - 1 if n else 0) if (model.finished or self.follow or loading) else 0
        self._start_frame = start
        self._goto(start)
        # The ground truth, slider marks, lists and plots follow the first frame
        # (:meth:`_after_first_frame`): the browser shows the frame before it works through them.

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

    def _on_pick(self, dropdown: Any, pick: Callable[[str], None]) -> Callable[[Any], None]:
        """The callback of a list (``dropdown``): a user's choice goes to ``pick`` in the
        worker; values set by the session itself (``event.client`` is ``None``) are ignored."""

        def on_update(event: Any) -> None:
            if event.client is None:
                return
            label = dropdown.value
            self.worker.post(lambda: pick(label))

        return on_update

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
            self.readout.content = readout_html(
                self.variant.model,
                self.last_view,
                note=f"no {label.strip('◀▶ ')} decision that way",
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
        if idx is None:  # "(none)": nothing selected
            self.selection = None
            self.landmark = None
            self._update_selection()
            return
        view = self.last_view
        if view is not None:
            self._select((view.shown, idx))

    def _pick_ambiguous(self, label: str) -> None:
        key = self._amb_options.get(label)
        if key is not None:
            self._select(key)
        elif self.selection is not None:  # "(none)": the pick is taken back
            self.selection = None
            self._update_selection()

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
            self.readout.content = readout_html(
                self.variant.model, self.last_view, note="no loop-closure candidate that way"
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
        # The frame and the selected detection stay: a re-run has the same inputs, so
        # (frame, detection index) names the same detection in it. Landmark ids do not.
        self.landmark = None
        self.layers.clear_selection()
        self.landmark_html.content = EMPTY_LANDMARK
        self._marks_key = ()
        self._amb_key = ()
        self._lc_key = ()
        self.closure_pick = None
        self.lc_html.content = closure_html(None)
        self._refresh_slow(force=True)
        self.worker.invalidate()

    # -- drawing (worker thread) ------------------------------------------------------

    def _draw(self, frame: int) -> None:
        t0 = time.perf_counter()
        model = self.variant.model
        if model.num_frames() == 0:
            self.readout.content = readout_html(
                self.variant.model, None, note="waiting for the first frame…"
            )
        else:
            view = model.frame_view(frame)
            with self.client.atomic():
                self._aim(view)
                self.layers.draw(view)
                self._draw_closures(view)
                self._draw_ghost(frame)
                self.last_view = view
                self._update_detection_list(view)
                self._update_selection()
                self.readout.content = readout_html(self.variant.model, view)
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
        if self.selection is not None and self.selection[0] == view.frame and not view.computed:
            self.layers.clear_selection()
            self.assoc_html.content = (
                f'<div id="bpda-assoc" style="font-size:0.85em">Frame {view.frame} · detection '
                f"#{self.selection[1]}: this run has not reached frame {view.frame} yet "
                f"(showing frame {view.shown}).</div>"
            )
            return
        self.selection = None
        self.assoc_html.content = EMPTY_ASSOCIATION
        self.det_list.value = NONE_OPTION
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
                    existence=landmark_existence_html(
                        self.variant.model, self.landmark, view.shown
                    ),
                )
                return
            self.landmark_html.content = (
                f'<div id="bpda-landmark" style="font-size:0.85em">Landmark L{self.landmark} '
                f"does not exist at frame {view.shown}."
                f"{landmark_existence_html(self.variant.model, self.landmark, view.shown)}</div>"
            )
        else:
            self.landmark_html.content = EMPTY_LANDMARK
        self.layers.clear_selection()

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
                self.worker.invalidate()  # the camera follows with the whole map's measure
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
            elif self._waiting_for_frame(model):
                self.worker.invalidate()
            done = model.finished
            if done or time.monotonic() - self._last_slow >= SLOW_REFRESH_S:
                self._refresh_slow()

    def _waiting_for_frame(self, model: Any) -> bool:
        """The frame shown was not computed when drawn and the run has grown since."""
        v = self.last_view
        return v is not None and not v.computed and model.num_frames() - 1 > v.shown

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
    """The run's ``landmarks.min_observations`` (how landmarks are styled), else 3."""
    lm = config.get("landmarks") if isinstance(config, dict) else None
    if isinstance(lm, dict) and isinstance(lm.get("min_observations"), int | float):
        return float(lm["min_observations"])
    return 3.0
