"""Scene layers of one browser (docs/viewer.md "Scene"): ground truth, the estimate at the
current frame, detections, the inspector's highlights and the previous run's ghost.

Every layer is one or a few viser nodes updated in place (landmarks are one batched mesh of
3-sigma ellipsoids, not a node each). All drawing happens in the session's render thread.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bpda_slam.core.types import (
    AssociationRecord,
    GroundTruthLandmark,
    LandmarkState,
    LandmarkStatus,
    SensorModel,
)

from .camera import CameraPose, pixel_floor
from .closures import ClosureCandidate, closure_segments
from .run_index import Contribution
from .scene_geometry import (
    CUBE,
    SPHERE,
    box_edges,
    ellipsoid_rings,
    ellipsoids,
    fov_segments,
    polyline_segments,
    wxyz_of,
)
from .scene_geometry import _cube as _cube
from .scene_geometry import _icosphere as _icosphere
from .scene_geometry import wxyz_from_matrix as wxyz_from_matrix
from .scene_nodes import BatchedMeshes, Click, LineSegments
from .style import (
    CANDIDATE_COLOR,
    CLOSURE_COLORS,
    DECISION_COLORS,
    ESTIMATE_COLOR,
    FALSE_POSITIVE_COLOR,
    FOV_COLOR,
    GHOST_COLOR,
    GRID_MAJOR,
    GRID_MINOR,
    GT_LANDMARK_LIGHTEN,
    GT_TRAJECTORY_COLOR,
    HIGHLIGHT_COLOR,
    PALETTE,
    decision_kind,
    is_false_positive,
    landmark_style,
    lighten,
)
from .style import legend_html as legend_html
from .views import FrameView

DETECTION_SIZE = 0.22
"""Metres: the side of a detection's cube."""
GT_LANDMARK_SIZE = 0.3
"""Metres: the side of a ground-truth object's wire box."""
RESCALE_CHANGE = 0.05
"""A camera move redraws the landmarks' sizes when a floored half-axis changes by more than
this fraction."""


@dataclass
class LayerFlags:
    """Which layers are shown (the Layers tab's checkboxes)."""

    ground_truth: bool = True
    trajectory: bool = True
    landmarks: bool = True
    tentative: bool = True
    detections: bool = True
    ghost: bool = True
    closures: bool = True


class SceneLayers:
    """Every scene node of one client (``client.scene``), see the module docstring.

    ``on_detection_click`` and ``on_landmark_click`` receive a :class:`Click`: its instance
    is the index of the record in the frame drawn last (:attr:`detection_keys`) or of the
    landmark in :attr:`landmark_ids`.
    """

    def __init__(
        self,
        scene: Any,
        class_names: Sequence[str],
        *,
        sensor: SensorModel | None = None,
        min_observations: float = 3.0,
        on_detection_click: Callable[[Click], None] | None = None,
        on_landmark_click: Callable[[Click], None] | None = None,
    ) -> None:
        self.scene = scene
        self.class_names = tuple(class_names)
        self.min_observations = float(min_observations)
        self.flags = LayerFlags()
        self.landmark_ids = np.zeros(0, dtype=np.int64)
        self.detection_keys: list[tuple[int, int]] = []
        self.detection_positions = np.zeros((0, 3))
        self._gt_nodes: list[Any] = []
        scene.set_up_direction("+z")
        scene.configure_default_lights(True, cast_shadow=False)
        self._grid: Any = None
        self._traj = LineSegments(scene, "/estimate/trajectory", 3.0)
        self._pose = scene.add_frame(
            "/estimate/pose", axes_length=0.7, axes_radius=0.04, origin_radius=0.09
        )
        if sensor is not None:
            scene.add_line_segments(
                "/estimate/pose/fov",
                fov_segments(sensor),
                FOV_COLOR,
                thickness=1.0,
                thickness_units="screen",
            )
        self._landmarks = BatchedMeshes(
            scene, "/estimate/landmarks", SPHERE, on_click=on_landmark_click
        )
        self._rays = LineSegments(scene, "/detections/rays", 1.5)
        self._dets = BatchedMeshes(scene, "/detections/markers", CUBE, on_click=on_detection_click)
        self._fps = LineSegments(scene, "/detections/false_positives", 2.5)
        self._gt_pose: Any = None
        self._ghost_traj = LineSegments(scene, "/ghost/trajectory", 2.5)
        self._ghost_lms = LineSegments(scene, "/ghost/landmarks", 1.2)
        self._ghost_pose: Any = None
        self._sel_nodes: list[Any] = []
        self._sel_rings = LineSegments(scene, "/selection/ellipsoids", 2.5)
        self._closures = LineSegments(scene, "/loop_closures/pairs", 3.0)
        self.closure_segments = 0  # segments drawn last (tests)
        self._camera: CameraPose | None = None
        self._focal_px = 0.0
        self._lm_means = np.zeros((0, 3))
        self._lm_axes = np.zeros((0, 3))
        self.landmark_scales = np.zeros((0, 3))
        """Half-axes drawn last: the 3-sigma ones raised to the pixel floor."""

    # -- the pixel floor -----------------------------------------------------------------

    def set_camera(self, camera: CameraPose | None, focal_px: float) -> None:
        """The camera the landmarks are seen from (their pixel floor, docs/viewer.md)."""
        self._camera = camera
        self._focal_px = float(focal_px)

    def floor_axes(self, means: np.ndarray, axes: np.ndarray) -> np.ndarray:
        """``axes`` ``(L, 3)`` raised to the pixel floor at ``means`` (unchanged without a
        camera)."""
        if self._camera is None:
            return np.asarray(axes, dtype=float).reshape(-1, 3)
        return pixel_floor(means, axes, self._camera, self._focal_px)

    def _floor_of(self, means: np.ndarray) -> np.ndarray:
        """The floor half-axis ``(L,)`` at each of ``means`` (zeros without a camera)."""
        m = np.asarray(means, dtype=float).reshape(-1, 3)
        return self.floor_axes(m, np.zeros((len(m), 3)))[:, 0]

    def rescale_landmarks(self) -> bool:
        """Redraw the landmarks' sizes for the current camera when the floor moved them by
        more than :data:`RESCALE_CHANGE`; True if it did."""
        if not len(self._lm_means):
            return False
        new = self.floor_axes(self._lm_means, self._lm_axes)
        old = self.landmark_scales
        if old.shape == new.shape and np.all(np.abs(new - old) <= RESCALE_CHANGE * old):
            return False
        self.landmark_scales = new
        self._landmarks.set_scales(new)
        return True

    # -- static layers -----------------------------------------------------------------

    def set_grid(self, lo: np.ndarray, hi: np.ndarray, cell: float = 1.0) -> None:
        """A ground grid (z = 0) over ``lo..hi`` (x, y) with a margin: 1 m cells, darker
        every 5 m. Drawn as lines (viser's shader grid is slow in software WebGL)."""
        x0, y0 = np.floor((np.asarray(lo[:2]) - 3.0) / 5.0) * 5.0
        x1, y1 = np.ceil((np.asarray(hi[:2]) + 3.0) / 5.0) * 5.0
        xs = np.arange(x0, x1 + 0.5 * cell, cell)
        ys = np.arange(y0, y1 + 0.5 * cell, cell)
        seg = [np.array([[x, y0, 0.0], [x, y1, 0.0]]) for x in xs]
        seg += [np.array([[x0, y, 0.0], [x1, y, 0.0]]) for y in ys]
        major = [abs(v / 5.0 - round(v / 5.0)) < 1e-6 for v in (*xs, *ys)]
        col = np.array([GRID_MAJOR if m else GRID_MINOR for m in major], dtype=np.uint8)
        if self._grid is not None:
            self._grid.remove()
        self._grid = self.scene.add_line_segments(
            "/grid",
            np.array(seg, dtype=np.float32),
            np.repeat(col[:, None, :], 2, axis=1),
            thickness=1.0,
            thickness_units="screen",
        )

    # -- ground truth (static) ---------------------------------------------------------

    def set_ground_truth(
        self,
        positions: np.ndarray | None,
        landmarks: Sequence[GroundTruthLandmark] | None,
    ) -> None:
        """Draw the ground-truth trajectory ``(N, 3)`` and landmarks (once)."""
        for node in self._gt_nodes:
            node.remove()
        self._gt_nodes = []
        if positions is not None and len(positions):
            self._gt_nodes.append(
                self.scene.add_line_segments(
                    "/ground_truth/trajectory",
                    polyline_segments(positions, 100_000),
                    GT_TRAJECTORY_COLOR,
                    thickness=1.5,
                    thickness_units="screen",
                )
            )
            self._gt_pose = self.scene.add_frame(
                "/ground_truth/pose",
                axes_length=0.45,
                axes_radius=0.02,
                origin_radius=0.05,
                origin_color=GT_TRAJECTORY_COLOR,
            )
            self._gt_nodes.append(self._gt_pose)
        if landmarks:
            k = np.array([g.class_index for g in landmarks])
            pale = lighten(PALETTE[k % len(PALETTE)], GT_LANDMARK_LIGHTEN)
            col = np.repeat(pale, 12, axis=0)
            self._gt_nodes.append(
                self.scene.add_line_segments(
                    "/ground_truth/landmarks",
                    box_edges(np.array([g.position for g in landmarks]), GT_LANDMARK_SIZE),
                    np.repeat(col[:, None, :], 2, axis=1),
                    thickness=1.0,
                    thickness_units="screen",
                )
            )
        self._apply_gt_visibility()

    def _apply_gt_visibility(self) -> None:
        for node in self._gt_nodes:
            node.visible = self.flags.ground_truth

    # -- flags -------------------------------------------------------------------------

    def set_flags(self, flags: LayerFlags) -> None:
        self.flags = flags
        self._apply_gt_visibility()
        self._traj.show(flags.trajectory)
        self._landmarks.show(flags.landmarks)
        self._dets.show(flags.detections)
        self._fps.show(flags.detections)
        self._rays.show(flags.detections)
        self._ghost_lms.show(flags.ghost)
        self._ghost_traj.show(flags.ghost)
        if self._ghost_pose is not None:
            self._ghost_pose.visible = flags.ghost
        self._closures.show(flags.closures)

    # -- the estimate at the current frame ----------------------------------------------

    def draw(self, view: FrameView) -> None:
        """Trajectory, pose, landmarks and detections of ``view``."""
        self._traj.set(polyline_segments(view.trajectory_positions), ESTIMATE_COLOR)
        T = view.T_world_body
        self._pose.wxyz = wxyz_of(T)
        self._pose.position = T[:3, 3]
        if self._gt_pose is not None and view.T_world_body_gt is not None:
            G = view.T_world_body_gt
            self._gt_pose.wxyz = wxyz_of(G)
            self._gt_pose.position = G[:3, 3]
        self._draw_landmarks(view.landmarks)
        self._draw_detections(view)

    def _draw_landmarks(self, landmarks: Mapping[int, LandmarkState]) -> None:
        states = [
            s
            for _, s in sorted(landmarks.items())
            if self.flags.tentative or s.status is LandmarkStatus.CONFIRMED
        ]
        self.landmark_ids = np.array([s.id for s in states], dtype=np.int64)
        if not states:
            self._lm_means = self._lm_axes = self.landmark_scales = np.zeros((0, 3))
            self._landmarks.set(np.zeros((0, 3)))
            return
        means = np.array([s.mean for s in states])
        wxyz, axes = ellipsoids(np.array([s.covariance for s in states]))
        col, op = landmark_style(states, self.min_observations)
        self._lm_means, self._lm_axes = means, axes
        self.landmark_scales = self.floor_axes(means, axes)
        self._landmarks.set(means, wxyz, self.landmark_scales, col, op)

    def _draw_detections(self, view: FrameView) -> None:
        recs = view.associations
        self.detection_keys = [(r.frame, r.index) for r in recs]
        self.detection_positions = np.array([r.position_world for r in recs]).reshape(-1, 3)
        if not recs:
            self._dets.set(np.zeros((0, 3)))
            self._fps.set(np.zeros((0, 2, 3)), FALSE_POSITIVE_COLOR)
            self._rays.set(np.zeros((0, 2, 3)), ESTIMATE_COLOR)
            return
        pos = self.detection_positions
        col = np.array([DECISION_COLORS[decision_kind(r)] for r in recs], dtype=np.uint8)
        self._dets.set(pos, scales=np.full((len(recs), 3), DETECTION_SIZE), colors=col)
        fp = np.array([is_false_positive(r) for r in recs])
        self._fps.set(box_edges(pos[fp], 2.4 * DETECTION_SIZE), FALSE_POSITIVE_COLOR)
        origin = view.T_world_body[:3, 3]
        seg = np.stack([np.tile(origin, (len(pos), 1)), pos], axis=1)
        self._rays.set(seg, col)
        self._rays.show(self.flags.detections)
        self._fps.show(self.flags.detections)

    # -- loop closures ----------------------------------------------------------------------

    def draw_closures(self, cands: Sequence[ClosureCandidate]) -> None:
        """The pairs of ``cands`` as segments from the recent landmark to the old one, where
        both were when the candidate was judged, coloured by its fate (:data:`CLOSURE_COLORS`)."""
        seg, col = closure_segments(cands, CLOSURE_COLORS)
        self.closure_segments = len(seg)
        self._closures.set(seg, col)
        self._closures.show(self.flags.closures)

    # -- ghost (the previous run) --------------------------------------------------------

    def draw_ghost(self, view: FrameView | None) -> None:
        """The previous run at the same frame: its trajectory, pose and landmark outlines."""
        if view is None:
            self._ghost_traj.set(np.zeros((0, 2, 3)), GHOST_COLOR)
            self._ghost_lms.set(np.zeros((0, 2, 3)), GHOST_COLOR)
            if self._ghost_pose is not None:
                self._ghost_pose.visible = False
            return
        self._ghost_traj.set(polyline_segments(view.trajectory_positions), GHOST_COLOR)
        if self._ghost_pose is None:
            self._ghost_pose = self.scene.add_frame(
                "/ghost/pose",
                axes_length=0.5,
                axes_radius=0.025,
                origin_radius=0.06,
                origin_color=GHOST_COLOR,
            )
        T = view.T_world_body
        self._ghost_pose.wxyz = wxyz_of(T)
        self._ghost_pose.position = T[:3, 3]
        self._ghost_pose.visible = self.flags.ghost
        states = [s for s in view.landmarks.values() if s.status is LandmarkStatus.CONFIRMED]
        means = np.array([s.mean for s in states]).reshape(-1, 3)
        self._ghost_lms.set(
            ellipsoid_rings(
                means,
                np.array([s.covariance for s in states]).reshape(-1, 3, 3),
                min_half_axes=self._floor_of(means),
            ),
            GHOST_COLOR,
        )
        self._ghost_traj.show(self.flags.ghost)
        self._ghost_lms.show(self.flags.ghost)

    # -- selection highlights ------------------------------------------------------------

    def clear_selection(self) -> None:
        for node in self._sel_nodes:
            node.remove()
        self._sel_nodes = []
        self._sel_rings.set(np.zeros((0, 2, 3)), HIGHLIGHT_COLOR)

    def highlight_association(
        self, record: AssociationRecord, landmarks: Mapping[int, LandmarkState]
    ) -> None:
        """The selected detection, lines to its candidate landmarks (thickness ~ final
        probability; gold for the chosen one) and the candidates' ellipsoid outlines."""
        self.clear_selection()
        z = np.asarray(record.position_world, dtype=float)
        cand = [
            (c, landmarks[c.landmark])
            for c in record.candidates
            if c.landmark is not None and c.landmark in landmarks
        ]
        ranked = sorted(range(len(cand)), key=lambda i: -cand[i][0].tempered_posterior)
        lift = {i: 0.45 + 0.55 * r for r, i in enumerate(ranked)}  # stagger the labels
        for k, (c, st) in enumerate(cand):
            chosen = c.landmark == record.landmark
            color = HIGHLIGHT_COLOR if chosen else CANDIDATE_COLOR
            p = float(c.tempered_posterior)
            self._sel_nodes.append(
                self.scene.add_line_segments(
                    f"/selection/line_{k}",
                    np.array([[z, st.mean]], dtype=np.float32),
                    color,
                    thickness=1.5 + 10.0 * p,
                    thickness_units="screen",
                )
            )
            self._sel_nodes.append(
                self.scene.add_label(
                    f"/selection/label_{k}",
                    f"L{c.landmark}: {p:.2f}",
                    position=tuple(np.asarray(st.mean) + np.array([0.0, 0.0, lift[k]])),
                )
            )
        new = record.candidates[-1] if record.candidates else None
        if new is not None and new.landmark is None and new.tempered_posterior >= 0.01:
            self._sel_nodes.append(
                self.scene.add_label(
                    "/selection/label_new",
                    f"new: {new.tempered_posterior:.2f}",
                    position=tuple(z + np.array([0.0, 0.0, -0.35])),
                )
            )
        rings = [box_edges(z[None], 0.4)]
        colors = [np.tile(HIGHLIGHT_COLOR, (12, 1))]
        if cand:
            means = np.array([st.mean for _, st in cand])
            r = ellipsoid_rings(
                means,
                np.array([st.covariance for _, st in cand]),
                min_half_axes=self._floor_of(means),
            )
            rings.append(r)
            per = len(r) // len(cand)
            colors.append(
                np.repeat(
                    np.array(
                        [
                            HIGHLIGHT_COLOR if c.landmark == record.landmark else CANDIDATE_COLOR
                            for c, _ in cand
                        ]
                    ),
                    per,
                    axis=0,
                )
            )
        self._sel_rings.set(np.concatenate(rings), np.concatenate(colors).astype(np.uint8))

    def highlight_landmark(
        self, state: LandmarkState, contributions: Sequence[Contribution], frame: int
    ) -> None:
        """The selected landmark's outline and lines to the detections (up to ``frame``)
        that built it."""
        self.clear_selection()
        floor = self._floor_of(state.mean[None])
        self._sel_rings.set(
            ellipsoid_rings(state.mean[None], state.covariance[None], min_half_axes=floor),
            HIGHLIGHT_COLOR,
        )
        _, axes = ellipsoids(state.covariance[None])
        axes = np.maximum(axes, floor[:, None])
        pts = np.array(
            [c.position_world for c in contributions if c.frame <= frame][-300:], dtype=float
        ).reshape(-1, 3)
        if len(pts):
            seg = np.stack([pts, np.tile(state.mean, (len(pts), 1))], axis=1).astype(np.float32)
            self._sel_nodes.append(
                self.scene.add_line_segments(
                    "/selection/builders",
                    seg,
                    HIGHLIGHT_COLOR,
                    thickness=1.0,
                    thickness_units="screen",
                )
            )
            self._sel_nodes.append(
                self.scene.add_point_cloud(
                    "/selection/builder_points",
                    pts.astype(np.float32),
                    colors=HIGHLIGHT_COLOR,
                    point_size=0.06,
                )
            )
        self._sel_nodes.append(
            self.scene.add_label(
                "/selection/label_landmark",
                f"L{state.id}",
                position=tuple(state.mean + np.array([0.0, 0.0, float(axes[0].max()) + 0.2])),
            )
        )
