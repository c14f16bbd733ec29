"""``rgbd:<scene>``: the rendered sequences as data sets of the registry.

:func:`open_rgbd` parses the spec's parameters (:class:`.sequence.RgbdParams`), lays out the
scene, loads the rendered sequence from the cache or renders it, and returns an
:class:`~bpda_slam.datasets.base.InMemoryDataset`:

- frames with RGB-D odometry (body frame), detections (body frame) with their ground-truth
  object ids (``gt_landmark``, ``None`` for false positives, ``has_gt=True``) and the
  ground-truth pose ``T_world_body_gt``;
- ``ground_truth_landmarks``: the objects detected at least once in the sequence (their box
  centres and classes; the rest of the scene is in ``extra["objects_in_scene"]``);
- ``sensor``: range ``max_range`` plus the camera's offset from the body origin, the camera's
  horizontal field of view, and no vertical limit (the camera sits 1.1 m above the body
  origin, so an elevation seen from the body origin is not the camera's);
- ``extra``: the parameters, camera (``K``, ``T_body_cam``, image size), confusion matrix,
  cache source and path, rendering speed, odometry drift and consistency, detection
  statistics, and the scene's point cloud for the viewer: ``scene_points`` (N, 3) float64
  world metres, ``scene_colors`` (N, 3) uint8 RGB, ``scene_point_objects`` (N,) object id or
  -1 for background (:func:`scene_point_cloud`).
"""

from __future__ import annotations

import numpy as np

from bpda_slam.core.types import GroundTruthLandmark, SensorModel
from bpda_slam.datasets.base import DatasetInfo, InMemoryDataset
from bpda_slam.datasets.sim.simulate import SimFrames

from .errors import RgbdError
from .meshes import merge, sample_surface
from .scenes import SCENES, Scene
from .sequence import (
    RgbdParams,
    detection_stats,
    load_or_render,
    models_for,
    odometry_stats,
    parse_params,
    scene_for,
)
from .texture import colour

NAME = "rgbd"
DEFAULT_SCENE = "office"
SCENE_POINTS = 4000
"""Points in the viewer's point cloud of a scene."""


def scene_point_cloud(
    scene: Scene, n: int = SCENE_POINTS, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` points spread uniformly over the scene's visible surfaces (objects, floor,
    walls and posters; not the ceiling, which would hide the room from above; only the
    faces inside the room), coloured by the renderer's texture function with the outward
    normal as shading normal. Returns points (n, 3) float64, colours (n, 3) uint8, owning
    object id (n,) int64 (-1: background)."""
    ceiling = next(i for i, m in enumerate(scene.materials) if m.name == "ceiling")
    parts = [o.mesh for o in scene.objects] + [
        m for m in scene.structure if not np.all(m.materials == ceiling)
    ]
    owners = [o.id for o in scene.objects] + [-1] * (len(parts) - len(scene.objects))
    lo, hi = (np.asarray(b, dtype=float) for b in scene.interior)
    rng = np.random.default_rng(seed)
    # oversample, keep the faces inside the room, then draw n of them
    mesh = merge(parts)
    owner_tri = np.concatenate(
        [np.full(m.num_triangles, o) for m, o in zip(parts, owners, strict=True)]
    )
    p, nrm, tri = sample_surface(mesh, 4 * n, rng)
    inside = np.all(p >= lo - 2e-3, axis=1) & np.all(p <= hi + 2e-3, axis=1)
    keep = np.flatnonzero(inside)
    keep = keep[rng.permutation(keep.size)[:n]]
    p, nrm, tri = p[keep], nrm[keep], tri[keep]
    rgb = colour(p, nrm, mesh.materials[tri], scene.materials)
    return p, np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8), owner_tri[tri]


def _spec(scene: str, p: RgbdParams) -> str:
    """A spec that reopens the same data set: seed plus every non-default parameter."""
    given = p.model_dump(exclude_defaults=True)
    given["seed"] = p.seed
    query = "&".join(
        f"{k}={given[k]:g}" if isinstance(given[k], float) else f"{k}={given[k]}"
        for k in RgbdParams.model_fields
        if k in given
    )
    return f"{NAME}:{scene}?{query}"


def open_rgbd(name: str, params: dict[str, str], use_cache: bool = True) -> InMemoryDataset:
    """The registry's opener for ``rgbd:<scene>`` (empty name: ``office``).

    Raises :class:`RgbdError` for an unknown scene or parameter. The first opening of a
    parameter set renders it (a few minutes for the 900-frame default on two cores; progress
    is logged at INFO by ``bpda_slam.datasets.rgbd.sequence``); later ones read the cache.
    """
    scene_name = name or DEFAULT_SCENE
    if scene_name not in SCENES:
        valid = ", ".join(f"{NAME}:{k}" for k in SCENES)
        raise RgbdError(f"unknown RGB-D scene '{NAME}:{name}' (valid: {valid})")
    p = parse_params(scene_name, params)
    scene = scene_for(scene_name, p)
    seq, source, path = load_or_render(scene_name, scene, p, use_cache=use_cache)
    models = models_for(scene, p)
    cam = models.camera
    det = detection_stats(seq, scene)
    seen = sorted(det["object_detections"])
    gt = tuple(
        GroundTruthLandmark(id=o.id, position=o.center, class_index=o.class_index)
        for o in scene.objects
        if o.id in det["object_detections"]
    )
    points, colours, owners = scene_point_cloud(scene, seed=p.seed)
    sensor = SensorModel(
        max_range=p.max_range + float(np.linalg.norm(cam.T_body_cam[:3, 3])),
        horizontal_fov_deg=cam.hfov_deg,
    )
    timing = seq.timing
    extra = {
        "scene": scene_name,
        "params": p.model_dump(),
        "cache": source,
        "cache_path": str(path),
        "render_frames_per_second": timing.get("frames_per_second"),
        "render_timing_s": timing,
        "camera": {
            "width": cam.width,
            "height": cam.height,
            "K": cam.K.tolist(),
            "T_body_cam": cam.T_body_cam.tolist(),
            "hfov_deg": cam.hfov_deg,
            "vfov_deg": cam.vfov_deg,
        },
        "confusion_matrix": models.classifier.confusion.tolist(),
        "similar_pairs": [list(pair) for pair in scene.similar_pairs],
        "lap_frames": seq.lap_frames,
        "objects_in_scene": len(scene.objects),
        "objects_detected": len(seen),
        "objects_detected_3_plus": sum(1 for c in det["object_detections"].values() if c >= 3),
        "odometry_ok": seq.odom_ok,
        **odometry_stats(seq),
        **det,
        "scene_points": points,
        "scene_colors": colours,
        "scene_point_objects": owners,
    }
    summary = SCENES[scene_name][1]
    description = (
        f"rendered RGB-D {scene_name} (open3d ray casting): {summary}; {p.frames} frames at "
        f"{p.rate:g} Hz, {p.width}x{p.height}, {len(scene.objects)} objects ({len(seen)} "
        f"detected), {len(scene.class_names)} classes, RGB-D odometry, seed {p.seed}"
    )
    return InMemoryDataset(
        name=_spec(scene_name, p),
        class_names=scene.class_names,
        frames=SimFrames(seq.log),
        sensor=sensor,
        ground_truth_landmarks=gt,
        description=description,
        extra=extra,
    )


def list_rgbd() -> list[DatasetInfo]:
    """One entry per scene, named ``rgbd:<scene>``."""
    return [
        DatasetInfo(f"{NAME}:{k}", f"rendered RGB-D (open3d): {summary}", True)
        for k, (_, summary) in SCENES.items()
    ]
