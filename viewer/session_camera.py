"""The camera half of a browser's session (docs/viewer.md "Camera"): it frames the robot's
neighbourhood and follows the robot as the shown frame changes (keeping the user's orbit and
zoom), fits the whole map on request (the **Camera** buttons, keys F and M), stops following
once the user moves the camera away, and keeps the landmarks' pixel floor
(:func:`~bpda_slam.viewer.camera.pixel_floor`) in step with the view.

:class:`SessionCamera` is mixed into :class:`~bpda_slam.viewer.session.ClientSession`; its
jobs run in the session's render worker, its callbacks in viser's threads.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from .camera import (
    CameraDirector,
    CameraMode,
    CameraPose,
    fit_pose,
    focal_pixels,
    follow_pose,
    neighbourhood_radius,
)
from .estimator_runs import Variant
from .scene import SceneLayers
from .timeline import RenderWorker
from .views import FrameView

FOLLOW_KEY = "F"
"""Keyboard key: the camera follows the robot again."""
MAP_KEY = "M"
"""Keyboard key: the camera shows the whole map."""
ENOUGH_LANDMARKS = 10
"""Without a sensor range, a live run's neighbourhood is measured again at every frame until
its map has this many landmarks (their spacing then stands for the map's)."""
FOLLOW_LABEL = "follow robot"
MAP_LABEL = "whole map"


class SessionCamera:
    """Camera state and jobs of one session (see the module docstring)."""

    client: Any
    variant: Variant
    layers: SceneLayers
    worker: RenderWorker
    _closed: bool

    def _init_camera(self) -> None:
        """The director (the camera starts following the robot); the browser's camera at
        connection counts as the viewer's own."""
        self.director = CameraDirector(self._apply_camera)
        self._bounds: tuple[np.ndarray, np.ndarray] | None = None
        self._radius: float | None = None
        self._frame_next = True
        """The next follow frames the neighbourhood afresh (else it keeps the offset)."""
        self._rescale_lock = threading.Lock()
        self._rescale_due = False
        pose = self._current_pose()
        if pose is not None:
            self.director.remember(pose)

    def _watch_camera(self) -> None:
        """Listen to the browser's camera reports (once the render worker runs)."""
        self.client.camera.on_update(self._on_camera)

    def _build_camera_controls(self, gui: Any) -> None:
        """The **Camera** buttons and their keys (viser commands with hotkeys)."""
        self.camera_buttons = gui.add_button_group(
            "Camera",
            (FOLLOW_LABEL, MAP_LABEL),
            hint=f"{FOLLOW_LABEL} (key {FOLLOW_KEY}): frame the robot's neighbourhood and "
            f"move with it; {MAP_LABEL} (key {MAP_KEY}): fit the whole map. Moving the camera "
            "yourself stops following.",
        )
        self.camera_buttons.on_click(lambda e: self._camera_action(str(e.target.value)))
        follow = gui.add_command("Camera: follow the robot", hotkey=FOLLOW_KEY)
        follow.on_trigger(lambda _: self._camera_action(FOLLOW_LABEL))
        whole = gui.add_command("Camera: whole map", hotkey=MAP_KEY)
        whole.on_trigger(lambda _: self._camera_action(MAP_LABEL))

    def _camera_action(self, label: str) -> None:
        if label == MAP_LABEL:
            self.worker.post(self._fit_map)
        elif label == FOLLOW_LABEL:
            self.worker.post(self._follow_robot)

    # -- callbacks (viser's threads) ---------------------------------------------------

    def _on_camera(self, cam: Any) -> None:
        """A camera report from the browser: a move away from the robot stops following,
        and the landmarks' pixel floor is redrawn for the view (one job at a time, and only
        when it changes)."""
        pose = CameraPose(np.array(cam.position, dtype=float), np.array(cam.look_at, dtype=float))
        self.director.report(pose)
        with self._rescale_lock:
            if self._rescale_due or self._closed:
                return
            self._rescale_due = True
        self.worker.post(self._rescale)

    # -- jobs (worker thread) ----------------------------------------------------------

    def _apply_camera(self, pose: CameraPose) -> None:
        try:
            cam = self.client.camera
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.position = tuple(pose.position)
            cam.look_at = tuple(pose.look_at)  # after position (which moves look_at along)
        except (AttributeError, AssertionError, RuntimeError, ValueError):
            pass

    def _lens(self) -> tuple[float, float, float]:
        """``(vertical fov (rad), aspect, focal length (px))`` of the browser's camera."""
        try:
            cam = self.client.camera
            fov, w, h = float(cam.fov), float(cam.image_width), float(cam.image_height)
        except (AttributeError, AssertionError):
            fov, w, h = 1.0, 4.0, 3.0
        if not (np.isfinite(fov) and fov > 0 and w > 0 and h > 0):
            fov, w, h = 1.0, 4.0, 3.0
        return fov, w / h, focal_pixels(fov, h)

    def _current_pose(self) -> CameraPose | None:
        try:
            cam = self.client.camera
            return CameraPose(np.array(cam.position, dtype=float), np.array(cam.look_at))
        except (AttributeError, AssertionError):
            return None

    def _set_camera(self) -> None:
        """Measure the map (its bounds, the ground grid under it, the neighbourhood radius)
        and put the camera where its mode says: on the robot (at the next frame drawn) or
        on the whole map."""
        model = self.variant.model
        inputs = model.inputs
        pts: list[np.ndarray] = []
        lms: np.ndarray | None = None
        gt = inputs.ground_truth_positions()
        if gt is not None and len(gt):
            pts.append(np.asarray(gt))
        n = model.num_frames()
        if model.finished and n:
            view = model.frame_view(n - 1)
            pts.append(view.trajectory_positions)
            lms = np.array([s.mean for s in view.landmarks.values()]).reshape(-1, 3)
        elif inputs.ground_truth_landmarks:
            lms = np.array([g.position for g in inputs.ground_truth_landmarks]).reshape(-1, 3)
        if lms is not None:
            pts.append(lms)
        if not pts:
            return
        allp = np.concatenate([p.reshape(-1, 3) for p in pts])
        allp = allp[np.isfinite(allp).all(axis=1)]
        if not len(allp):
            return
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        self._bounds = (lo, hi)
        self.layers.set_grid(lo, hi)
        sensor = getattr(inputs, "sensor", None)
        self._radius = neighbourhood_radius(
            None if sensor is None else float(sensor.max_range),
            np.zeros((0, 3)) if lms is None else lms,
            float(np.max((hi - lo)[:2])),
        )
        if self.director.mode is CameraMode.MAP or n == 0:
            self._fit_map(keep_mode=self.director.mode is not CameraMode.MAP)

    def _fit_map(self, keep_mode: bool = False) -> None:
        """Show the whole map (mode map, unless ``keep_mode``)."""
        if self._bounds is None:
            return
        fov, aspect, focal = self._lens()
        pose = fit_pose(*self._bounds, fov, aspect)
        self.director.command(pose, None if keep_mode else CameraMode.MAP)
        self.layers.set_camera(pose, focal)
        self.layers.rescale_landmarks()

    def _follow_robot(self) -> None:
        """Follow the robot again: the next draw frames its neighbourhood."""
        self.director.mode = CameraMode.FOLLOW
        self._frame_next = True
        self.worker.invalidate()

    def _aim(self, view: FrameView) -> None:
        """Before drawing ``view``: look at its pose (mode follow: the neighbourhood framed
        afresh, or from the camera's current offset), and give the scene the camera its
        pixel floor is measured from."""
        fov, aspect, focal = self._lens()
        if self.director.mode is CameraMode.FOLLOW:
            radius = self._radius
            if radius is None:  # the map is not measured yet (a live run): from this frame
                sensor = getattr(self.variant.model.inputs, "sensor", None)
                lms = np.array([s.mean for s in view.landmarks.values()]).reshape(-1, 3)
                ext = np.ptp(np.vstack([view.trajectory_positions.reshape(-1, 3), lms]), axis=0)
                radius = neighbourhood_radius(
                    None if sensor is None else float(sensor.max_range), lms, float(ext[:2].max())
                )
                if sensor is not None or len(lms) >= ENOUGH_LANDMARKS:
                    self._radius = radius  # else measured again as the map grows
            offset = None
            cur = self._current_pose()
            if not self._frame_next and cur is not None:
                offset = cur.position - cur.look_at  # the user's orbit and zoom, if any
            self.director.command(follow_pose(view.T_world_body, radius, fov, aspect, offset))
            self._frame_next = False
        self.layers.set_camera(self._current_pose(), focal)

    def _rescale(self) -> None:
        """The camera moved: redraw the landmarks' pixel floor from there (when it moved
        them by more than :data:`~bpda_slam.viewer.scene.RESCALE_CHANGE`)."""
        with self._rescale_lock:
            self._rescale_due = False
        _, _, focal = self._lens()
        self.layers.set_camera(self._current_pose(), focal)
        self.layers.rescale_landmarks()
