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
    Decision,
    GroundTruthLandmark,
    LandmarkState,
    LandmarkStatus,
    SensorModel,
)

from .closures import ClosureCandidate, closure_segments
from .run_index import Contribution
from .views import FrameView

# ----------------------------------------------------------------------------- colours

PALETTE: np.ndarray = np.array(
    [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ],
    dtype=np.uint8,
)
"""Class colours (matplotlib's tab10, as in the run log's Foxglove scene), by class index
modulo 10."""

DECISION_COLORS: dict[str, tuple[int, int, int]] = {
    "existing": (46, 204, 113),
    "new": (52, 152, 219),
    "ambiguous": (243, 156, 18),
    "tempered": (231, 76, 60),
    "rejected": (149, 165, 166),
}
"""Detection colours by decision (tempered beats ambiguous beats the others)."""
DECISION_LABELS: dict[str, str] = {
    "existing": "joined an existing landmark",
    "new": "started a new landmark",
    "ambiguous": "ambiguous (not tempered)",
    "tempered": "ambiguous, tempered",
    "rejected": "rejected / skipped",
}
ESTIMATE_COLOR = (0, 174, 239)
GT_COLOR = (120, 120, 120)
GHOST_COLOR = (204, 102, 204)
HIGHLIGHT_COLOR = (255, 215, 0)
CANDIDATE_COLOR = (255, 255, 255)
FALSE_POSITIVE_COLOR = (20, 20, 20)
FOV_COLOR = (190, 212, 232)
CLOSURE_COLORS: dict[str, tuple[int, int, int]] = {
    "accepted": (46, 204, 64),  # taken (and not taken back)
    "rejected": (255, 65, 54),  # taken, then rejected on probation
    "deferred": (255, 133, 27),  # unconfirmed or ambiguous: waiting for evidence
    "refused": (170, 170, 170),  # implausible, too few pairs, too large a turn
    "wrong_pair": (177, 13, 201),  # ground truth: the pair joins two different objects
}
"""Colours of loop-closure pairs by :attr:`ClosureCandidate.kind` (docs/viewer.md)."""
GRID_MINOR = (232, 232, 232)
GRID_MAJOR = (200, 200, 200)

SIGMA = 3.0
"""Landmark ellipsoids are drawn at this many standard deviations."""
MIN_AXIS = 0.03
"""Metres: the smallest drawn half-axis of an ellipsoid."""
DETECTION_SIZE = 0.22
GT_LANDMARK_SIZE = 0.3


def class_color(k: int) -> tuple[int, int, int]:
    r, g, b = PALETTE[int(k) % len(PALETTE)]
    return int(r), int(g), int(b)


def decision_kind(r: AssociationRecord) -> str:
    """The colour key of a record: ``tempered``, ``ambiguous``, ``rejected``, ``new`` or
    ``existing``."""
    if r.tempered:
        return "tempered"
    if r.ambiguous:
        return "ambiguous"
    if r.decision in (Decision.REJECTED, Decision.SKIPPED):
        return "rejected"
    if r.decision is Decision.NEW:
        return "new"
    return "existing"


def is_false_positive(r: AssociationRecord) -> bool:
    """Ground truth says the detection is a false positive."""
    return bool(r.has_gt and r.gt_landmark is None)


def landmark_style(
    states: Sequence[LandmarkState], min_observations: float = 3.0
) -> tuple[np.ndarray, np.ndarray]:
    """``(colors (L, 3) uint8, opacities (L,))``: dominant-class colour, opacity from the
    confidence (the probability of the dominant class times ``min(1, n / min_observations)``,
    how far the soft count is towards confirmation); tentative landmarks are dimmed and
    greyed."""
    if not states:
        return np.zeros((0, 3), dtype=np.uint8), np.zeros(0, dtype=np.float32)
    a = np.array([s.class_counts for s in states], dtype=float)
    n = np.array([s.count for s in states], dtype=float)
    k = np.argmax(a, axis=1)
    col = PALETTE[k % len(PALETTE)].astype(float)
    conf = (a.max(axis=1) / a.sum(axis=1)) * np.clip(n / max(min_observations, 1e-9), 0.0, 1.0)
    tentative = np.array([s.status is not LandmarkStatus.CONFIRMED for s in states])
    col[tentative] = 0.5 * col[tentative] + 0.5 * 160.0
    op = np.where(tentative, 0.15 + 0.15 * conf, 0.60 + 0.40 * conf)
    return col.astype(np.uint8), op.astype(np.float32)


def wxyz_of(R: np.ndarray) -> tuple[float, float, float, float]:
    """The quaternion (w, x, y, z) of one rotation matrix (3, 3) (Shepperd's method)."""
    m = [[float(v) for v in row] for row in np.asarray(R)[:3, :3]]
    tr = m[0][0] + m[1][1] + m[2][2]
    if tr > 0:
        s = 2.0 * (tr + 1.0) ** 0.5
        q = (0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = 2.0 * (1.0 + m[0][0] - m[1][1] - m[2][2]) ** 0.5
        q = ((m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s)
    elif m[1][1] > m[2][2]:
        s = 2.0 * (1.0 + m[1][1] - m[0][0] - m[2][2]) ** 0.5
        q = ((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s)
    else:
        s = 2.0 * (1.0 + m[2][2] - m[0][0] - m[1][1]) ** 0.5
        q = ((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s)
    n = sum(v * v for v in q) ** 0.5
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """Quaternions ``(N, 4)`` (w, x, y, z) of rotation matrices ``(N, 3, 3)``."""
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    q = np.empty((len(R), 4))
    cands = np.stack(
        [tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]],
        axis=1,
    )
    k = np.argmax(cands, axis=1)
    for case in range(4):
        m = k == case
        if not m.any():
            continue
        r = R[m]
        if case == 0:
            s = np.sqrt(1.0 + tr[m]) * 2
            q[m] = np.stack(
                [
                    0.25 * s,
                    (r[:, 2, 1] - r[:, 1, 2]) / s,
                    (r[:, 0, 2] - r[:, 2, 0]) / s,
                    (r[:, 1, 0] - r[:, 0, 1]) / s,
                ],
                axis=1,
            )
        elif case == 1:
            s = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
            q[m] = np.stack(
                [
                    (r[:, 2, 1] - r[:, 1, 2]) / s,
                    0.25 * s,
                    (r[:, 0, 1] + r[:, 1, 0]) / s,
                    (r[:, 0, 2] + r[:, 2, 0]) / s,
                ],
                axis=1,
            )
        elif case == 2:
            s = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
            q[m] = np.stack(
                [
                    (r[:, 0, 2] - r[:, 2, 0]) / s,
                    (r[:, 0, 1] + r[:, 1, 0]) / s,
                    0.25 * s,
                    (r[:, 1, 2] + r[:, 2, 1]) / s,
                ],
                axis=1,
            )
        else:
            s = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
            q[m] = np.stack(
                [
                    (r[:, 1, 0] - r[:, 0, 1]) / s,
                    (r[:, 0, 2] + r[:, 2, 0]) / s,
                    (r[:, 1, 2] + r[:, 2, 1]) / s,
                    0.25 * s,
                ],
                axis=1,
            )
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def ellipsoids(covs: np.ndarray, sigma: float = SIGMA) -> tuple[np.ndarray, np.ndarray]:
    """``(wxyz (L, 4), half-axes (L, 3))`` of the ``sigma`` ellipsoids of covariances
    ``(L, 3, 3)`` (a unit sphere scaled per axis, then rotated)."""
    covs = np.asarray(covs, dtype=float).reshape(-1, 3, 3)
    if len(covs) == 0:
        return np.zeros((0, 4)), np.zeros((0, 3))
    sym = 0.5 * (covs + np.transpose(covs, (0, 2, 1)))
    w, V = np.linalg.eigh(sym)
    det = np.linalg.det(V)
    V[det < 0, :, 2] *= -1.0
    axes = np.maximum(sigma * np.sqrt(np.clip(w, 0.0, None)), MIN_AXIS)
    return wxyz_from_matrix(V), axes


def _icosphere(subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere ``(vertices (V, 3) float32, faces (F, 3) uint32)``, faces
    counter-clockwise seen from outside: an icosahedron whose triangles are split in four
    ``subdivisions`` times, the new vertices pushed onto the sphere. (Built here rather than
    with trimesh, whose import with scipy's costs ~0.6 s of the viewer's start.)"""
    g = (1.0 + 5.0**0.5) / 2.0
    v = [
        (-1, g, 0), (1, g, 0), (-1, -g, 0), (1, -g, 0),
        (0, -1, g), (0, 1, g), (0, -1, -g), (0, 1, -g),
        (g, 0, -1), (g, 0, 1), (-g, 0, -1), (-g, 0, 1),
    ]  # fmt: skip
    faces = [
        (0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11),
        (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6), (7, 1, 8),
        (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9),
        (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1),
    ]  # fmt: skip
    verts = [np.asarray(p, dtype=float) / np.linalg.norm(p) for p in v]

    def middle(mid: dict[tuple[int, int], int], a: int, b: int) -> int:
        key = (min(a, b), max(a, b))
        if key not in mid:
            m = verts[a] + verts[b]
            verts.append(m / np.linalg.norm(m))
            mid[key] = len(verts) - 1
        return mid[key]

    for _ in range(subdivisions):
        mid: dict[tuple[int, int], int] = {}
        split = []
        for a, b, c in faces:
            ab, bc, ca = middle(mid, a, b), middle(mid, b, c), middle(mid, c, a)
            split += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = split
    return np.asarray(verts, dtype=np.float32), np.asarray(faces, dtype=np.uint32)


def _cube() -> tuple[np.ndarray, np.ndarray]:
    """Unit cube centred at the origin ``(vertices (8, 3), faces (12, 3))``, faces
    counter-clockwise seen from outside."""
    verts = np.array(
        [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)],
        dtype=np.float32,
    )  # vertex index = 4*ix + 2*iy + iz
    faces = np.array(
        [
            (0, 1, 3), (0, 3, 2),  # x = -0.5
            (4, 6, 7), (4, 7, 5),  # x = +0.5
            (0, 4, 5), (0, 5, 1),  # y = -0.5
            (2, 3, 7), (2, 7, 6),  # y = +0.5
            (0, 2, 6), (0, 6, 4),  # z = -0.5
            (1, 5, 7), (1, 7, 3),  # z = +0.5
        ],
        dtype=np.uint32,
    )  # fmt: skip
    return verts, faces


SPHERE = _icosphere(2)
CUBE = _cube()
IDENTITY_WXYZ = np.array([1.0, 0.0, 0.0, 0.0])


# ----------------------------------------------------------------------------- layers


@dataclass(frozen=True)
class Click:
    """A click on a batched mesh: the instance hit and the pick ray (world frame)."""

    instance: int
    ray_origin: np.ndarray
    ray_direction: np.ndarray


def nearest_to_ray(
    points: np.ndarray, origin: np.ndarray, direction: np.ndarray, radius: float
) -> int | None:
    """Index of the point ``(N, 3)`` closest to the ray (within ``radius`` metres and in
    front of its origin), nearest along the ray first; ``None`` if none is that close."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)
    if not len(p):
        return None
    d = np.asarray(direction, dtype=float)
    d = d / max(float(np.linalg.norm(d)), 1e-12)
    v = p - np.asarray(origin, dtype=float)
    along = v @ d
    perp = np.linalg.norm(v - np.outer(along, d), axis=1)
    ok = (along > 0) & (perp <= radius)
    if not ok.any():
        return None
    idx = np.flatnonzero(ok)
    return int(idx[np.argmin(along[idx])])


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


MAX_POLYLINE = 2000
"""Longer trajectories are drawn with every k-th old position (the newest 500 exactly)."""


def _segments(points: np.ndarray, max_points: int = MAX_POLYLINE) -> np.ndarray:
    """A polyline ``(M, 3)`` as segments ``(M-1, 2, 3)`` (one degenerate segment if M < 2),
    thinned to about ``max_points`` points."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if len(p) > max_points:
        recent = min(500, max_points // 2)
        old = np.linspace(0, len(p) - recent - 1, max_points - recent).astype(int)
        p = np.concatenate([p[old], p[len(p) - recent :]])
    if len(p) < 2:
        p = np.vstack([p, p]) if len(p) else np.zeros((2, 3), dtype=np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def box_edges(centers: np.ndarray, size: float) -> np.ndarray:
    """The 12 edges ``(12 N, 2, 3)`` of axis-aligned cubes of side ``size`` at ``centers``."""
    c = np.asarray(centers, dtype=float).reshape(-1, 3)
    h = 0.5 * size
    corners = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])
    pairs = [
        (a, b)
        for a in range(8)
        for b in range(a + 1, 8)
        if np.count_nonzero(corners[a] != corners[b]) == 1
    ]
    seg = np.array([[corners[a], corners[b]] for a, b in pairs])  # (12, 2, 3)
    return (c[:, None, None, :] + seg[None]).reshape(-1, 2, 3).astype(np.float32)


RING = np.stack(
    [np.cos(np.linspace(0, 2 * np.pi, 25)), np.sin(np.linspace(0, 2 * np.pi, 25))], axis=1
)


def ellipsoid_rings(means: np.ndarray, covs: np.ndarray, sigma: float = SIGMA) -> np.ndarray:
    """Outlines ``(72 N, 2, 3)`` of the ``sigma`` ellipsoids: their three principal
    ellipses (drawn as lines: cheap to render, unlike wireframe meshes)."""
    means = np.asarray(means, dtype=float).reshape(-1, 3)
    covs = np.asarray(covs, dtype=float).reshape(-1, 3, 3)
    if not len(means):
        return np.zeros((0, 2, 3), dtype=np.float32)
    w, V = np.linalg.eigh(0.5 * (covs + np.transpose(covs, (0, 2, 1))))
    ax = np.maximum(sigma * np.sqrt(np.clip(w, 0.0, None)), MIN_AXIS)  # (N, 3)
    out = []
    for a, b in ((0, 1), (1, 2), (0, 2)):
        pa = V[:, :, a] * ax[:, a : a + 1]  # (N, 3)
        pb = V[:, :, b] * ax[:, b : b + 1]
        pts = (
            means[:, None, :] + RING[None, :, 0:1] * pa[:, None] + RING[None, :, 1:2] * pb[:, None]
        )
        out.append(np.stack([pts[:, :-1], pts[:, 1:]], axis=2))  # (N, 24, 2, 3)
    return np.concatenate(out, axis=1).reshape(-1, 2, 3).astype(np.float32)


class _Batched:
    """A batched-mesh layer (toon-shaded solids) whose instance count may change between
    updates (the arrays are assigned together; callers group a frame's updates in
    ``client.atomic()``).

    Toon shading: the standard PBR material of instanced meshes takes tens of seconds to
    compile in software WebGL (headless Chromium), and wireframe meshes too; outlines are
    therefore drawn with :class:`_Lines`.
    """

    def __init__(
        self,
        scene: Any,
        name: str,
        mesh: tuple[np.ndarray, np.ndarray],
        *,
        on_click: Callable[[Click], None] | None = None,
    ) -> None:
        self.scene = scene
        self.name = name
        self.mesh = mesh
        self.on_click = on_click
        self.handle: Any = None
        self.shown = True
        self.empty = True

    def set(
        self,
        positions: np.ndarray,
        wxyzs: np.ndarray | None = None,
        scales: np.ndarray | None = None,
        colors: np.ndarray | tuple[int, int, int] = (255, 255, 255),
        opacities: np.ndarray | None = None,
    ) -> None:
        n = len(positions)
        self.empty = n == 0
        if n == 0:
            if self.handle is not None:
                self.handle.visible = False
            return
        pos = np.asarray(positions, dtype=np.float32).reshape(n, 3)
        wx = (
            np.tile(IDENTITY_WXYZ, (n, 1)).astype(np.float32)
            if wxyzs is None
            else np.asarray(wxyzs, dtype=np.float32)
        )
        sc = None if scales is None else np.asarray(scales, dtype=np.float32)
        col = np.asarray(colors, dtype=np.uint8)
        if col.ndim == 1:
            col = np.tile(col, (n, 1))
        op = None if opacities is None else np.asarray(opacities, dtype=np.float32)
        if self.handle is None:
            self.handle = self.scene.add_batched_meshes_simple(
                self.name,
                self.mesh[0],
                self.mesh[1],
                batched_wxyzs=wx,
                batched_positions=pos,
                batched_scales=sc,
                batched_colors=col,
                batched_opacities=op,
                material="toon3",
                lod="off",
                cast_shadow=False,
                receive_shadow=False,
                visible=self.shown,
            )
            if self.on_click is not None:
                cb = self.on_click

                @self.handle.on_click
                def _(event: Any, cb: Callable[[Click], None] = cb) -> None:
                    idx = getattr(event, "instance_index", None)
                    cb(
                        Click(
                            -1 if idx is None else int(idx),
                            np.asarray(event.ray_origin, dtype=float),
                            np.asarray(event.ray_direction, dtype=float),
                        )
                    )

            return
        h = self.handle
        h.batched_positions = pos
        h.batched_wxyzs = wx
        if sc is not None:
            h.batched_scales = sc
        h.batched_colors = col
        if op is not None:
            h.batched_opacities = op
        h.visible = self.shown

    def show(self, shown: bool) -> None:
        self.shown = shown
        if self.handle is not None:
            self.handle.visible = shown and not self.empty


class _Lines:
    """A line-segment layer whose segment count may change between updates.

    Every line of the viewer is ``thickness`` pixels wide (``units="screen"``): lines in
    world units are a second shader program, which a software-rendered browser compiles
    before it shows the first frame."""

    def __init__(self, scene: Any, name: str, thickness: float, units: str = "screen") -> None:
        self.scene = scene
        self.name = name
        self.thickness = thickness
        self.units = units
        self.handle: Any = None
        self.shown = True
        self.empty = True

    def set(self, segments: np.ndarray, colors: np.ndarray | tuple[int, int, int]) -> None:
        seg = np.asarray(segments, dtype=np.float32).reshape(-1, 2, 3)
        self.empty = len(seg) == 0
        if self.empty:
            if self.handle is not None:
                self.handle.visible = False
            return
        col = np.asarray(colors, dtype=np.uint8)
        if col.shape == (3,):
            col = np.broadcast_to(col, seg.shape).copy()
        elif col.shape == (len(seg), 3):
            col = np.repeat(col[:, None, :], 2, axis=1)
        if self.handle is None:
            self.handle = self.scene.add_line_segments(
                self.name,
                seg,
                col,
                thickness=self.thickness,
                thickness_units=self.units,
                visible=self.shown,
            )
            return
        self.handle.points = seg
        self.handle.colors = col
        self.handle.visible = self.shown

    def show(self, shown: bool) -> None:
        self.shown = shown
        if self.handle is not None:
            self.handle.visible = shown and not self.empty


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
        self._traj = _Lines(scene, "/estimate/trajectory", 3.0)
        self._pose = scene.add_frame(
            "/estimate/pose", axes_length=0.7, axes_radius=0.04, origin_radius=0.09
        )
        if sensor is not None:
            scene.add_line_segments(
                "/estimate/pose/fov",
                _fov_segments(sensor),
                FOV_COLOR,
                thickness=1.0,
                thickness_units="screen",
            )
        self._landmarks = _Batched(scene, "/estimate/landmarks", SPHERE, on_click=on_landmark_click)
        self._rays = _Lines(scene, "/detections/rays", 1.5)
        self._dets = _Batched(scene, "/detections/markers", CUBE, on_click=on_detection_click)
        self._fps = _Lines(scene, "/detections/false_positives", 2.5)
        self._gt_pose: Any = None
        self._ghost_traj = _Lines(scene, "/ghost/trajectory", 2.5)
        self._ghost_lms = _Lines(scene, "/ghost/landmarks", 1.2)
        self._ghost_pose: Any = None
        self._sel_nodes: list[Any] = []
        self._sel_rings = _Lines(scene, "/selection/ellipsoids", 2.5)
        self._closures = _Lines(scene, "/loop_closures/pairs", 3.0)
        self.closure_segments = 0  # segments drawn last (tests)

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
                    _segments(positions, 100_000),
                    GT_COLOR,
                    thickness=2.0,
                    thickness_units="screen",
                )
            )
            self._gt_pose = self.scene.add_frame(
                "/ground_truth/pose",
                axes_length=0.45,
                axes_radius=0.02,
                origin_radius=0.05,
                origin_color=GT_COLOR,
            )
            self._gt_nodes.append(self._gt_pose)
        if landmarks:
            k = np.array([g.class_index for g in landmarks])
            col = np.repeat(PALETTE[k % len(PALETTE)], 12, axis=0)
            self._gt_nodes.append(
                self.scene.add_line_segments(
                    "/ground_truth/landmarks",
                    box_edges(np.array([g.position for g in landmarks]), GT_LANDMARK_SIZE),
                    np.repeat(col[:, None, :], 2, axis=1),
                    thickness=1.5,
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
        self._traj.set(_segments(view.trajectory_positions), ESTIMATE_COLOR)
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
            self._landmarks.set(np.zeros((0, 3)))
            return
        means = np.array([s.mean for s in states])
        wxyz, axes = ellipsoids(np.array([s.covariance for s in states]))
        col, op = landmark_style(states, self.min_observations)
        self._landmarks.set(means, wxyz, axes, col, op)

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
        self._ghost_traj.set(_segments(view.trajectory_positions), GHOST_COLOR)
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
        self._ghost_lms.set(
            ellipsoid_rings(
                np.array([s.mean for s in states]).reshape(-1, 3),
                np.array([s.covariance for s in states]).reshape(-1, 3, 3),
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
            r = ellipsoid_rings(
                np.array([st.mean for _, st in cand]), np.array([st.covariance for _, st in cand])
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
        self._sel_rings.set(
            ellipsoid_rings(state.mean[None], state.covariance[None]), HIGHLIGHT_COLOR
        )
        _, axes = ellipsoids(state.covariance[None])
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


def _fov_segments(sensor: SensorModel) -> np.ndarray:
    """The sensor's horizontal field of view in the body frame: two edges and the range arc."""
    r = float(sensor.max_range)
    half = np.radians(min(sensor.horizontal_fov_deg, 359.0) / 2.0)
    a = np.linspace(-half, half, 25)
    arc = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)], axis=1)
    segs = [np.stack([arc[:-1], arc[1:]], axis=1)]
    if sensor.horizontal_fov_deg < 360.0:
        o = np.zeros(3)
        segs.append(np.array([[o, arc[0]], [o, arc[-1]]]))
    return np.concatenate(segs).astype(np.float32)


def _swatch(color: tuple[int, int, int], shape: str = "square") -> str:
    """A small inline HTML colour sample: ``square``, ``round``, ``box`` (outline) or
    ``line``."""
    rgb = "rgb({},{},{})".format(*color)
    base = "display:inline-block;vertical-align:middle;margin-right:4px;"
    if shape == "line":
        return f'<span style="{base}width:16px;height:3px;background:{rgb}"></span>'
    if shape == "box":
        return f'<span style="{base}width:8px;height:8px;border:2px solid {rgb}"></span>'
    radius = "50%" if shape == "round" else "2px"
    style = f"{base}width:10px;height:10px;border-radius:{radius};background:{rgb}"
    return f'<span style="{style}"></span>'


def _item(swatch: str, text: str) -> str:
    return f'<span style="white-space:nowrap;margin-right:8px">{swatch}{text}</span>'


def legend_html(class_names: Sequence[str], present: Sequence[int] | None = None) -> str:
    """The legend: detection decisions, landmark styles, trajectories, and class colours
    (all classes, or only the ``present`` class indices)."""
    det = "".join(
        _item(_swatch(DECISION_COLORS[k]), k)
        for k in ("existing", "new", "ambiguous", "tempered", "rejected")
    )
    idx = range(len(class_names)) if present is None else sorted(set(present))
    classes = "".join(_item(_swatch(class_color(k), "round"), class_names[k]) for k in idx)
    lines = "".join(
        [
            _item(_swatch(ESTIMATE_COLOR, "line"), "estimate"),
            _item(_swatch(GT_COLOR, "line"), "ground truth"),
            _item(_swatch(GHOST_COLOR, "line"), "previous run"),
            _item(_swatch(FALSE_POSITIVE_COLOR, "box"), "false positive"),
        ]
    )
    return (
        '<div style="font-size:0.78em;line-height:1.55">'
        f"<div><b>Detections</b> (cube + ray from the pose): {det}</div>"
        "<div><b>Landmarks</b>: 3σ ellipsoids in their class colour; opaque = confident, "
        "pale = tentative. Wire boxes: ground-truth objects.</div>"
        f"<div>{classes}</div>"
        f"<div>{lines}</div>"
        "</div>"
    )
