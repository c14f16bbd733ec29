"""Ray-cast RGB-D frames of a :class:`~.scenes.Scene` with open3d's ``RaycastingScene`` (CPU).

Frames and conventions:

- The **body** frame is the robot's base on the floor: x forward, y left, z up (DESIGN.md §1);
  ground-truth poses are ``T_world_body``.
- The **camera** frame is the optical frame: x right, y down, z forward (open3d's and OpenCV's
  pinhole convention). The camera is mounted at ``Camera.T_body_cam``: ``forward`` metres ahead
  of and ``mount_height`` above the body origin, pitched down by ``pitch_deg``. Everything the
  camera measures (depth, RGB-D odometry, detections) is converted to the body frame with this
  extrinsic before it leaves this package (``perception``, ``odometry``).
- Pixel ``(u, v)`` (column, row, integers) looks along ``K^-1 [u, v, 1]``, which has unit z:
  the ray parameter of a hit is its depth. The depth is nevertheless computed from the hit point
  (``(p - o) . z_cam``), as ``NOTES.md`` advises, so it does not depend on how open3d scales
  the directions.

open3d is imported inside :class:`Renderer` only (``import bpda_slam.datasets`` stays light).
The offscreen renderer is not used (it needs a GPU driver and compiles shaders for minutes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bpda_slam.core.geometry import make_T

from .errors import RgbdError
from .scenes import Scene
from .texture import colour

_R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Columns: the optical x (right), y (down), z (forward) axes in body coordinates."""

_FRAMES_RENDERED = [0]


def frames_rendered() -> int:
    """How many frames :meth:`Renderer.render` has ray-cast in this process (tests use it to
    tell a cache hit from a render)."""
    return _FRAMES_RENDERED[0]


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: image ``width`` x ``height`` pixels, focal lengths ``fx``, ``fy`` and
    principal point ``cx``, ``cy`` (pixels), mounted at ``T_body_cam`` (4, 4)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    T_body_cam: np.ndarray = field(repr=False)

    @staticmethod
    def create(
        width: int,
        height: int,
        hfov_deg: float = 60.0,
        mount_height: float = 1.1,
        pitch_deg: float = 12.0,
        forward: float = 0.1,
    ) -> Camera:
        """Square pixels, principal point at the image centre, horizontal field of view
        ``hfov_deg``; mounted ``forward`` m ahead of the body origin at ``mount_height`` m,
        pitched down by ``pitch_deg``."""
        f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
        p = math.radians(pitch_deg)
        # pitch down = rotation about body +y by +p (x forward tilts towards -z)
        R_pitch = np.array(
            [[math.cos(p), 0.0, math.sin(p)], [0.0, 1.0, 0.0], [-math.sin(p), 0.0, math.cos(p)]]
        )
        T = make_T(R_pitch @ _R_BODY_OPTICAL, np.array([forward, 0.0, mount_height]))
        return Camera(width, height, f, f, 0.5 * (width - 1), 0.5 * (height - 1), T)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.fx))

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(0.5 * self.height / self.fy))

    def rays(self) -> np.ndarray:
        """Directions (H*W, 3) in the camera frame, row-major, with unit z: ``K^-1 [u, v, 1]``."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return np.stack(
            [(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones(u.shape)], axis=-1
        ).reshape(-1, 3)

    def project(self, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest pixel ``(row, col)`` (N,) int of camera-frame points (N, 3) with z > 0."""
        z = p_cam[:, 2]
        col = np.rint(self.fx * p_cam[:, 0] / z + self.cx).astype(np.int64)
        row = np.rint(self.fy * p_cam[:, 1] / z + self.cy).astype(np.int64)
        return row, col


@dataclass(frozen=True)
class RenderedFrame:
    """One noise-free ray-cast frame (H x W).

    ``depth`` (H, W) float32 metres along the optical axis (0 where nothing was hit);
    ``object`` (H, W) int32 landmark id of the object hit (-1: background or nothing);
    ``geometry`` (H, W) int32 ray-casting geometry id (-1: nothing); ``colour`` (H, W, 3) float32
    in [0, 1]; ``incidence`` (H, W) float32 cosine between the ray and the surface normal.
    """

    depth: np.ndarray
    object: np.ndarray
    geometry: np.ndarray
    colour: np.ndarray
    incidence: np.ndarray


class Renderer:
    """Ray casts a scene: every object is one geometry (its id maps to the landmark), every
    structural mesh another (background). Colour comes from :func:`.texture.colour` with the
    material of the triangle hit."""

    def __init__(self, scene: Scene, camera: Camera) -> None:
        import open3d as o3d

        self.scene = scene
        self.camera = camera
        self._o3d = o3d
        self._rc = o3d.t.geometry.RaycastingScene()
        meshes = [o.mesh for o in scene.objects] + list(scene.structure)
        owners = [o.id for o in scene.objects] + [-1] * len(scene.structure)
        geom_object, tri_offset, materials = [], [], []
        offset = 0
        for mesh, owner in zip(meshes, owners, strict=True):
            gid = self._rc.add_triangles(
                o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                o3d.core.Tensor(mesh.triangles.astype(np.uint32)),
            )
            if gid != len(geom_object):
                raise RgbdError(
                    f"scene {scene.name!r}: open3d assigned geometry id {gid}, expected "
                    f"{len(geom_object)}"
                )
            geom_object.append(owner)
            tri_offset.append(offset)
            materials.append(mesh.materials)
            offset += mesh.num_triangles
        self.geometry_object = np.array(geom_object, dtype=np.int32)
        self._tri_offset = np.array(tri_offset, dtype=np.int64)
        self._tri_material = np.concatenate(materials).astype(np.int64)
        self._rays_cam = camera.rays().astype(np.float32)
        self._inv_ray_norm = 1.0 / np.linalg.norm(self._rays_cam, axis=1)
        self._buffer = np.empty((self._rays_cam.shape[0], 6), dtype=np.float32)

    def render(self, T_world_cam: np.ndarray) -> RenderedFrame:
        """Ray cast the view of a camera at ``T_world_cam`` (4, 4)."""
        o3d = self._o3d
        H, W = self.camera.height, self.camera.width
        R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
        d = self._rays_cam @ R.T.astype(np.float32)
        self._buffer[:, :3] = o
        self._buffer[:, 3:] = d
        hit = self._rc.cast_rays(o3d.core.Tensor.from_numpy(self._buffer))
        _FRAMES_RENDERED[0] += 1
        t = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        ok = np.isfinite(t) & (gid != o3d.t.geometry.RaycastingScene.INVALID_ID)
        t = np.where(ok, t, 0.0).astype(np.float32)
        g = np.where(ok, gid, 0)
        p = o.astype(np.float32) + d * t[:, None]
        depth = np.where(ok, (p - o.astype(np.float32)) @ R[:, 2].astype(np.float32), 0.0)
        n = hit["primitive_normals"].numpy()
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        dn = np.einsum("ij,ij->i", n, d)
        n = np.where((dn > 0)[:, None], -n, n)  # turn towards the camera
        incidence = np.where(ok, np.abs(dn) * self._inv_ray_norm, 0.0)
        prim = np.where(ok, hit["primitive_ids"].numpy(), 0).astype(np.int64)
        mat = self._tri_material[self._tri_offset[g] + prim]
        rgb = colour(p, n, mat, self.scene.materials)
        rgb[~ok] = 0.0
        geometry = np.where(ok, g, -1).astype(np.int32)
        obj = np.where(ok, self.geometry_object[g], -1).astype(np.int32)
        return RenderedFrame(
            depth=depth.astype(np.float32).reshape(H, W),
            object=obj.reshape(H, W),
            geometry=geometry.reshape(H, W),
            colour=rgb.reshape(H, W, 3),
            incidence=incidence.astype(np.float32).reshape(H, W),
        )


@dataclass(frozen=True)
class DepthSensorModel:
    """Noise of a structured-light / active-stereo RGB-D sensor (Kinect-like).

    Axial depth noise (Nguyen, Izadi and Lovell 2012, for a Kinect)::

        sigma_z(z) = scale * (0.0012 + 0.0019 * (z - 0.4)^2)   metres

    applied per pixel along the optical axis. A pixel has no depth (0) outside
    ``[min_depth, max_depth]`` or where the ray grazes the surface (incidence cosine below
    ``grazing_cos``), as real sensors lose depth there. Colour gets Gaussian noise of
    ``colour_sigma`` (in [0, 1] units) and is quantised to 8 bits.
    """

    scale: float = 1.0
    min_depth: float = 0.3
    max_depth: float = 6.0
    grazing_cos: float = 0.1
    colour_sigma: float = 2.0 / 255.0

    def sigma(self, z: np.ndarray) -> np.ndarray:
        return self.scale * (0.0012 + 0.0019 * (np.asarray(z) - 0.4) ** 2)

    def measure(
        self, frame: RenderedFrame, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """Noisy depth (H, W) float32 (0 = no depth) and colour (H, W, 3) uint8 of ``frame``."""
        z = frame.depth
        valid = (
            (z >= self.min_depth) & (z <= self.max_depth) & (frame.incidence >= self.grazing_cos)
        )
        noisy = z + self.sigma(z) * rng.standard_normal(z.shape)
        depth = np.where(valid, noisy, 0.0).astype(np.float32)
        rgb = frame.colour + self.colour_sigma * rng.standard_normal(frame.colour.shape)
        return depth, np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
