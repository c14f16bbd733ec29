"""``rgbd:<scene>``: RGB-D indoor sequences rendered with open3d's ray casting (docs/datasets.md).

A robot with an RGB-D camera drives a closed route through a scene of furniture meshes; every
frame is ray cast to depth, per-pixel object ids and a procedurally textured colour image.
Detections are made from the rendered frames the way a real pipeline makes them (instance
masks after an occlusion and size filter, noisy depth, back-projection, centroid and
covariance, a classifier with confusion), and odometry is open3d's RGB-D odometry between
consecutive frames. Rendered sequences are cached on disk.

- :mod:`.meshes`: boxes, frusta and spheres as triangle meshes (numpy);
- :mod:`.texture`: the procedural surface colour;
- :mod:`.scenes`: the scenes (``office``, ``apartment``) and the robot's route;
- :mod:`.render`: the camera, the ray caster and the depth sensor's noise;
- :mod:`.perception`: detections from rendered frames;
- :mod:`.odometry`: open3d RGB-D odometry, its covariance in the body frame;
- :mod:`.sequence`: rendering a sequence, its parameters, the cache, drift statistics;
- :mod:`.dataset`: ``open_rgbd`` / ``list_rgbd`` for the registry.

open3d is imported only inside the functions that render, so importing this package is cheap.
"""

from __future__ import annotations

from .dataset import NAME, list_rgbd, open_rgbd, scene_point_cloud
from .errors import RgbdError

__all__ = ["NAME", "RgbdError", "list_rgbd", "open_rgbd", "scene_point_cloud"]
