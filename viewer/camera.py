"""Where one browser's camera looks (docs/viewer.md "Camera"), and how large a landmark is
drawn at least so that it stays visible from there.

Three modes (:class:`CameraMode`): **follow** looks at the robot and moves with the shown
frame; **map** fits the whole map; **user** is wherever the user put the camera (the viewer
then leaves it alone). Following starts by framing the robot's neighbourhood, a disc around
it whose radius comes from the data set: the sensor's range when it declares one (what the
robot can see), else a multiple of the map's landmark spacing; never more than half the
map's extent. So the same rule frames a 10 m office and a 300 m park. Then it keeps the
camera's offset from the robot, so an orbit or a zoom by the user (or viser's arrow keys,
which rotate the camera while they scrub the slider) is kept as the robot moves.

:class:`CameraDirector` tells the viewer's own camera moves from the user's: the look-at
points it commanded lately (with the intermediate ones a browser passes through while
applying a position and a look-at) are remembered, and a camera report from the browser
whose look-at is none of them is the user's: the user moved the camera away from the
robot (a pan, WASD), and following stops.

:func:`pixel_floor` keeps every ellipsoid at least :data:`MIN_LANDMARK_PIXELS` across on the
screen: a half-axis shorter than that at the landmark's depth is drawn at the floor.
"""

from __future__ import annotations

import enum
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

MIN_LANDMARK_PIXELS = 12.0
"""Screen pixels: the smallest diameter a landmark ellipsoid is drawn with."""
VIEW_DIRECTION = np.array([0.0, -0.55, 0.95]) / np.linalg.norm([0.0, -0.55, 0.95])
"""From the look-at point to the camera: from the south (-y), about 60 degrees above the
ground, so that the map reads as a plan with some relief."""
SPACING_RADIUS = 4.0
"""Without a sensor range the neighbourhood radius is this many median landmark spacings."""
MIN_RADIUS = 1.0
"""Metres: the smallest neighbourhood radius (a map of one landmark, a robot standing still)."""
MARGIN = 1.1
"""The framed disc or map is this much larger than the view's narrowest side needs."""
MATCH_TOLERANCE = 0.01
"""A browser's look-at within this fraction of the viewing distance of one the viewer
commanded is the viewer's own, not the user's."""


class CameraMode(enum.Enum):
    FOLLOW = "follow"
    MAP = "map"
    USER = "user"


@dataclass(frozen=True)
class CameraPose:
    """A camera placement: its ``position`` and the point it looks at (world frame, z up)."""

    position: np.ndarray
    look_at: np.ndarray


def neighbourhood_radius(
    sensor_range: float | None, landmark_means: np.ndarray, map_extent: float
) -> float:
    """Metres: the radius of the robot's neighbourhood (see the module docstring).

    ``landmark_means`` ``(L, 3)`` are the map's landmarks, ``map_extent`` the larger side of
    the map's bounding box."""
    if sensor_range is not None and np.isfinite(sensor_range) and sensor_range > 0:
        r = float(sensor_range)
    else:
        r = SPACING_RADIUS * median_spacing(landmark_means)
        if not np.isfinite(r) or r <= 0:
            r = 0.25 * float(map_extent)
    half = 0.5 * float(map_extent)
    if half > MIN_RADIUS:
        r = min(r, half)
    return float(max(r, MIN_RADIUS))


def median_spacing(points: np.ndarray) -> float:
    """The median distance (x, y) from each point ``(N, 3)`` to its nearest other point
    (``nan`` for fewer than two points)."""
    p = np.asarray(points, dtype=float).reshape(-1, 3)[:, :2]
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 2:
        return float("nan")
    if len(p) > 2000:  # a sample bounds the O(N^2) distances; the median barely moves
        p = p[np.random.default_rng(0).choice(len(p), 2000, replace=False)]
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    return float(np.median(d.min(axis=1)))


def _distance_to_hold(look: np.ndarray, points: np.ndarray, fov: float, aspect: float) -> float:
    """The smallest distance along :data:`VIEW_DIRECTION` from ``look`` at which a camera
    looking at ``look`` (vertical field of view ``fov`` radians, width / height ``aspect``)
    has every one of ``points`` ``(N, 3)`` in its image, with :data:`MARGIN` to spare.

    With q = p - look, the camera at look + d u looks along -u; q is in the image when
    d - q.u >= |q.right| / (tan(fov/2) aspect) and >= |q.up| / tan(fov/2)."""
    u = VIEW_DIRECTION
    right = np.cross(-u, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, -u)
    q = np.asarray(points, dtype=float).reshape(-1, 3) - look
    t = max(float(np.tan(0.5 * float(fov))), 1e-6)
    side = np.maximum(np.abs(q @ right) / (t * max(float(aspect), 1e-6)), np.abs(q @ up) / t)
    return float(np.max(q @ u + MARGIN * side))


def _disc(center: np.ndarray, radius: float, n: int = 48) -> np.ndarray:
    """``n`` points on the ground circle of ``radius`` around ``center``."""
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    return np.array([center[0], center[1], 0.0]) + radius * ring


def follow_pose(
    T_world_body: np.ndarray,
    radius: float,
    fov: float,
    aspect: float = 1.0,
    offset: np.ndarray | None = None,
) -> CameraPose:
    """The camera that looks at the robot at ``T_world_body`` (4x4) from ``offset`` (camera
    minus look-at), or, without one, frames the disc of ``radius`` around it from
    :data:`VIEW_DIRECTION` (north stays up: scrubbing moves the view, it does not turn it)."""
    T = np.asarray(T_world_body, dtype=float)
    look = T[:3, 3].copy()
    look[2] = 0.0
    if offset is not None and np.all(np.isfinite(offset)) and np.linalg.norm(offset) > 1e-6:
        return CameraPose(look + np.asarray(offset, dtype=float), look)
    d = _distance_to_hold(look, _disc(T[:3, 3], radius), fov, aspect)
    return CameraPose(look + d * VIEW_DIRECTION, look)


def fit_pose(lo: np.ndarray, hi: np.ndarray, fov: float, aspect: float = 1.0) -> CameraPose:
    """The camera that shows the whole box ``lo..hi`` (x, y; on the ground), from
    :data:`VIEW_DIRECTION`."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    look = 0.5 * (lo + hi)
    look[2] = 0.0
    half = np.maximum(0.5 * (hi - lo)[:2], MIN_RADIUS)
    corners = np.array(
        [[look[0] + sx * half[0], look[1] + sy * half[1], 0.0] for sx in (-1, 1) for sy in (-1, 1)]
    )
    d = _distance_to_hold(look, corners, fov, aspect)
    return CameraPose(look + d * VIEW_DIRECTION, look)


def focal_pixels(fov: float, image_height: float) -> float:
    """The camera's focal length in pixels: half the image height over tan(fov / 2)."""
    return float(0.5 * float(image_height) / max(np.tan(0.5 * float(fov)), 1e-6))


def pixel_floor(
    centers: np.ndarray,
    half_axes: np.ndarray,
    camera: CameraPose,
    focal_px: float,
    min_pixels: float = MIN_LANDMARK_PIXELS,
) -> np.ndarray:
    """Half-axes ``(L, 3)`` raised so that each ellipsoid at ``centers`` ``(L, 3)`` is at
    least ``min_pixels`` across seen from ``camera`` (pinhole projection: a length s at depth
    z along the view covers s * focal_px / z pixels); axes already longer keep their length."""
    c = np.asarray(centers, dtype=float).reshape(-1, 3)
    ax = np.asarray(half_axes, dtype=float).reshape(-1, 3)
    if not len(c):
        return ax
    fwd = np.asarray(camera.look_at, dtype=float) - np.asarray(camera.position, dtype=float)
    n = float(np.linalg.norm(fwd))
    if n < 1e-9 or focal_px <= 0:
        return ax
    depth = np.maximum((c - camera.position) @ (fwd / n), 1e-3)
    floor = 0.5 * min_pixels * depth / float(focal_px)
    return np.maximum(ax, floor[:, None])


class CameraDirector:
    """The camera of one browser: the viewer's moves (:meth:`command`) and the user's
    (:meth:`report`, from the browser's camera messages); see the module docstring.

    ``apply(pose)`` moves the real camera (the session sets ``client.camera``). The last
    ``history`` states commanded are remembered: a browser that lags behind (software
    WebGL, a busy machine) still reports states among them while the viewer plays."""

    def __init__(self, apply: Callable[[CameraPose], None], history: int = 3000) -> None:
        self._apply = apply
        self._lock = threading.Lock()
        self._positions = np.full((history, 3), np.nan)
        self._looks = np.full((history, 3), np.nan)
        self._next = 0
        self.mode = CameraMode.FOLLOW
        self.last: CameraPose | None = None
        """The last pose the viewer commanded."""

    def _keep(self, position: np.ndarray, look_at: np.ndarray) -> None:
        i = self._next % len(self._positions)
        self._positions[i] = position
        self._looks[i] = look_at
        self._next += 1

    def remember(self, pose: CameraPose) -> None:
        """Count ``pose`` as the viewer's own (the browser's camera before any command)."""
        with self._lock:
            self._keep(pose.position, pose.look_at)

    def command(self, pose: CameraPose, mode: CameraMode | None = None) -> None:
        """Move the camera to ``pose`` (and switch to ``mode``), remembering the states the
        browser passes through: the new position with the old look-at, the old look-at
        shifted with the position, then ``pose``."""
        pose = _copy(pose)
        with self._lock:
            if mode is not None:
                self.mode = mode
            prev = self.last
            if prev is not None:
                self._keep(pose.position, prev.look_at)
                self._keep(pose.position, prev.look_at + (pose.position - prev.position))
            self._keep(pose.position, pose.look_at)
            self.last = pose
        self._apply(pose)

    def report(self, pose: CameraPose) -> bool:
        """A camera state the browser reported; True (and mode :attr:`CameraMode.USER`) when
        its look-at is none the viewer commanded: the user moved the camera away. (An orbit
        or a zoom keeps the look-at: following goes on from the user's angle and distance.)"""
        q = np.asarray(pose.look_at, dtype=float)
        with self._lock:
            tol = MATCH_TOLERANCE * np.maximum(
                np.linalg.norm(self._looks - self._positions, axis=1), 1e-6
            )
            if (np.linalg.norm(self._looks - q, axis=1) <= tol).any():
                return False
            self.mode = CameraMode.USER
            return True


def _copy(p: CameraPose) -> CameraPose:
    return CameraPose(
        np.array(p.position, dtype=float).copy(), np.array(p.look_at, dtype=float).copy()
    )
