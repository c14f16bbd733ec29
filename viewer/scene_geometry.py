"""Shapes the scene draws, built with numpy: quaternions of rotation matrices, covariance
ellipsoids and their outlines, polylines, boxes, the unit meshes of landmarks and detections,
the sensor's field of view, and picking along a click's ray.
"""

from __future__ import annotations

import numpy as np

from bpda_slam.core.types import SensorModel

SIGMA = 3.0
"""Landmark ellipsoids are drawn at this many standard deviations."""
MIN_AXIS = 0.03
"""Metres: the smallest drawn half-axis of an ellipsoid."""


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
    with trimesh, whose import with scipy's would lengthen the viewer's start.)"""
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


MAX_POLYLINE = 2000
"""Longer trajectories are drawn with every k-th old position (the newest 500 exactly)."""


def polyline_segments(points: np.ndarray, max_points: int = MAX_POLYLINE) -> np.ndarray:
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


def ellipsoid_rings(
    means: np.ndarray,
    covs: np.ndarray,
    sigma: float = SIGMA,
    min_half_axes: np.ndarray | None = None,
) -> np.ndarray:
    """Outlines ``(72 N, 2, 3)`` of the ``sigma`` ellipsoids: their three principal
    ellipses (drawn as lines: cheap to render, unlike wireframe meshes). ``min_half_axes``
    ``(N,)`` raises shorter half-axes to it (the pixel floor of the solids they outline)."""
    means = np.asarray(means, dtype=float).reshape(-1, 3)
    covs = np.asarray(covs, dtype=float).reshape(-1, 3, 3)
    if not len(means):
        return np.zeros((0, 2, 3), dtype=np.float32)
    w, V = np.linalg.eigh(0.5 * (covs + np.transpose(covs, (0, 2, 1))))
    ax = np.maximum(sigma * np.sqrt(np.clip(w, 0.0, None)), MIN_AXIS)  # (N, 3)
    if min_half_axes is not None:
        ax = np.maximum(ax, np.asarray(min_half_axes, dtype=float).reshape(-1, 1))
    out = []
    for a, b in ((0, 1), (1, 2), (0, 2)):
        pa = V[:, :, a] * ax[:, a : a + 1]  # (N, 3)
        pb = V[:, :, b] * ax[:, b : b + 1]
        pts = (
            means[:, None, :] + RING[None, :, 0:1] * pa[:, None] + RING[None, :, 1:2] * pb[:, None]
        )
        out.append(np.stack([pts[:, :-1], pts[:, 1:]], axis=2))  # (N, 24, 2, 3)
    return np.concatenate(out, axis=1).reshape(-1, 2, 3).astype(np.float32)


def fov_segments(sensor: SensorModel) -> np.ndarray:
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
