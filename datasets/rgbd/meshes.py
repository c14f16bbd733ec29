"""Triangle meshes of the primitives the indoor scenes are built from (boxes, frusta, spheres).

Plain numpy, no open3d: a :class:`Mesh` is vertices ``(V, 3)`` and triangles ``(T, 3)`` with
counter-clockwise winding seen from outside (outward normals), plus one material index per
triangle so that one object (one ray-casting geometry) can have parts of different materials.
:func:`sample_surface` draws area-weighted surface points with their outward normals: the
scenes' visibility samples and the viewer's point cloud come from it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Mesh:
    """``vertices`` (V, 3) metres, ``triangles`` (T, 3) vertex indices (outward winding),
    ``materials`` (T,) material index of every triangle."""

    vertices: np.ndarray
    triangles: np.ndarray
    materials: np.ndarray

    @property
    def num_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def transformed(self, T: np.ndarray) -> Mesh:
        """The mesh moved by the rigid transform ``T`` (4, 4)."""
        v = self.vertices @ T[:3, :3].T + T[:3, 3]
        return Mesh(v, self.triangles, self.materials)

    def with_material(self, material: int) -> Mesh:
        return Mesh(self.vertices, self.triangles, np.full(self.num_triangles, material))

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned ``(min (3,), max (3,))`` of the vertices."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


def merge(meshes: Sequence[Mesh]) -> Mesh:
    """One mesh holding every triangle of ``meshes`` (their materials kept)."""
    verts, tris, mats = [], [], []
    offset = 0
    for m in meshes:
        verts.append(m.vertices)
        tris.append(m.triangles + offset)
        mats.append(m.materials)
        offset += m.vertices.shape[0]
    return Mesh(np.concatenate(verts), np.concatenate(tris), np.concatenate(mats))


def box(
    size: Sequence[float], center: Sequence[float] = (0.0, 0.0, 0.0), material: int = 0
) -> Mesh:
    """An axis-aligned box of ``size`` (sx, sy, sz) centred on ``center``: 8 vertices, 12
    triangles."""
    sx, sy, sz = (0.5 * float(s) for s in size)
    c = np.asarray(center, dtype=float)
    v = (
        np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)], dtype=float)
        + c
    )
    # vertex index = 4 * ix + 2 * iy + iz
    quads = [
        (0, 1, 3, 2),  # -x
        (4, 6, 7, 5),  # +x
        (0, 4, 5, 1),  # -y
        (2, 3, 7, 6),  # +y
        (0, 2, 6, 4),  # -z
        (1, 5, 7, 3),  # +z
    ]
    t = []
    for a, b, cc, d in quads:
        t += [(a, b, cc), (a, cc, d)]
    return Mesh(v, np.array(t, dtype=np.int64), np.full(12, material))


def frustum(
    radius_bottom: float,
    radius_top: float,
    height: float,
    base: Sequence[float] = (0.0, 0.0, 0.0),
    segments: int = 16,
    material: int = 0,
) -> Mesh:
    """A closed truncated cone along +z from ``base`` (a cylinder when the radii are equal)."""
    ang = 2.0 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    b = np.asarray(base, dtype=float)
    bottom = np.column_stack([radius_bottom * ring, np.zeros(segments)]) + b
    top = np.column_stack([radius_top * ring, np.full(segments, height)]) + b
    v = np.vstack([bottom, top, b, b + np.array([0.0, 0.0, height])])
    cb, ct = 2 * segments, 2 * segments + 1
    t = []
    for i in range(segments):
        j = (i + 1) % segments
        t += [(i, j, segments + j), (i, segments + j, segments + i)]  # side
        t += [(cb, j, i), (ct, segments + i, segments + j)]  # caps
    return Mesh(v, np.array(t, dtype=np.int64), np.full(len(t), material))


def cylinder(
    radius: float,
    height: float,
    base: Sequence[float] = (0.0, 0.0, 0.0),
    segments: int = 16,
    material: int = 0,
) -> Mesh:
    """A closed cylinder along +z from ``base``."""
    return frustum(radius, radius, height, base, segments, material)


def sphere(
    radius: float,
    center: Sequence[float] = (0.0, 0.0, 0.0),
    rings: int = 8,
    segments: int = 16,
    material: int = 0,
    squash: float = 1.0,
) -> Mesh:
    """A UV sphere (z scaled by ``squash``: an ellipsoid when it is not 1)."""
    c = np.asarray(center, dtype=float)
    verts = [[0.0, 0.0, -radius * squash]]
    for r in range(1, rings):
        phi = np.pi * r / rings - 0.5 * np.pi
        for s in range(segments):
            th = 2.0 * np.pi * s / segments
            verts.append(
                [
                    radius * np.cos(phi) * np.cos(th),
                    radius * np.cos(phi) * np.sin(th),
                    radius * squash * np.sin(phi),
                ]
            )
    verts.append([0.0, 0.0, radius * squash])
    v = np.array(verts) + c
    top = len(verts) - 1

    def idx(r: int, s: int) -> int:
        return 1 + (r - 1) * segments + (s % segments)

    t = []
    for s in range(segments):
        t.append((0, idx(1, s + 1), idx(1, s)))
        t.append((top, idx(rings - 1, s), idx(rings - 1, s + 1)))
    for r in range(1, rings - 1):
        for s in range(segments):
            a, b = idx(r, s), idx(r, s + 1)
            c2, d = idx(r + 1, s + 1), idx(r + 1, s)
            t += [(a, b, c2), (a, c2, d)]
    return Mesh(v, np.array(t, dtype=np.int64), np.full(len(t), material))


def yaw_transform(yaw: float, translation: Sequence[float]) -> np.ndarray:
    """4x4 rotation by ``yaw`` about +z followed by ``translation``."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = translation
    return T


def triangle_normals(mesh: Mesh) -> np.ndarray:
    """Unit outward normals (T, 3)."""
    a, b, c = (mesh.vertices[mesh.triangles[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def triangle_areas(mesh: Mesh) -> np.ndarray:
    a, b, c = (mesh.vertices[mesh.triangles[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(
    mesh: Mesh, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` points uniform over the surface (area-weighted triangle choice, uniform
    barycentric coordinates): points (n, 3), outward normals (n, 3), triangle indices (n,)."""
    areas = triangle_areas(mesh)
    tri = rng.choice(mesh.num_triangles, size=n, p=areas / areas.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    a, b, c = (mesh.vertices[mesh.triangles[tri, k]] for k in range(3))
    p = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    return p, triangle_normals(mesh)[tri], tri
