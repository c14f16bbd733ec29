"""Simulated worlds: classed landmarks and a ground-truth trajectory (docs/simulation.md).

A :class:`World` holds the landmarks (world positions, class indices) and the trajectory
``T_world_body`` (body x forward, y left, z up): planar motion embedded in SE(3) (z = 0,
roll = pitch = 0) for every world but the handheld one, whose route is lifted to full SE(3)
motion (:func:`handheld_poses`: roll, pitch, yaw sway and vertical motion). The builders below
lay out the presets' worlds; each takes an explicit ``numpy.random.Generator`` so the layout
is a pure function of the seed and the parameters.

Every trajectory follows a closed route of waypoints with a unicycle pure-pursuit controller,
repeating the route until the requested number of frames is reached, so longer runs revisit
places. Landmarks keep a clearance from the first lap of the route (the world does not
depend on ``frames``) and a minimum separation from each other (apart from the deliberate
rows of the aliased world there is no accidental aliasing). There is no occlusion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from bpda_slam.core.geometry import T_planar

from .errors import SimError

CLASS_NAMES: tuple[str, ...] = (
    "chair",
    "table",
    "sofa",
    "shelf",
    "plant",
    "lamp",
    "monitor",
    "cabinet",
    "bookcase",
    "tv",
)
"""The simulator's K = 10 classes (index = position)."""

SIMILAR_PAIRS: tuple[tuple[str, str], ...] = (
    ("chair", "sofa"),
    ("table", "cabinet"),
    ("shelf", "bookcase"),
    ("monitor", "tv"),
    ("plant", "lamp"),
)
"""Classes a classifier confuses with each other (``confusion`` parameter)."""

CLASS_HEIGHT: dict[str, float] = {
    "chair": 0.45,
    "table": 0.75,
    "sofa": 0.45,
    "shelf": 1.0,
    "plant": 0.7,
    "lamp": 1.5,
    "monitor": 1.1,
    "cabinet": 0.8,
    "bookcase": 1.2,
    "tv": 1.3,
}
"""Nominal height (m) of each class's centroid above the floor."""

ROOM_TYPES: dict[str, dict[str, float]] = {
    "office": {"chair": 4, "table": 2, "monitor": 3, "lamp": 1, "cabinet": 2, "plant": 1},
    "lounge": {"sofa": 3, "table": 1, "plant": 2, "lamp": 2, "tv": 1, "chair": 1},
    "library": {"shelf": 3, "bookcase": 3, "chair": 2, "table": 1, "lamp": 1},
    "meeting": {"chair": 5, "table": 2, "tv": 1, "plant": 1, "cabinet": 1},
}
"""Relative class frequencies of each room type (mixed furniture)."""

ALIASED_ROW_CLASSES: tuple[str, ...] = ("chair", "chair", "monitor", "cabinet", "shelf", "table")
"""Class of each row of the aliased world (cycled); neighbouring rows may share a class."""


@dataclass(frozen=True)
class World:
    """Landmarks and ground-truth trajectory of one simulated world.

    ``landmark_positions`` (N, 3) world metres, ``landmark_classes`` (N,) indices into
    ``class_names``; landmark ``i`` has id ``i``. ``T_world_body`` (F, 4, 4), ``stamps`` (F,)
    seconds. ``lap_frames`` is the number of frames one lap of the route takes.
    """

    class_names: tuple[str, ...]
    landmark_positions: np.ndarray
    landmark_classes: np.ndarray
    T_world_body: np.ndarray
    stamps: np.ndarray
    lap_frames: int

    @property
    def num_frames(self) -> int:
        return int(self.T_world_body.shape[0])

    @property
    def num_landmarks(self) -> int:
        return int(self.landmark_positions.shape[0])


# --------------------------------------------------------------------------- trajectory


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def follow_route(
    waypoints: np.ndarray,
    frames: int,
    rate_hz: float,
    speed: float,
    max_turn_rate: float = 0.8,
    gain: float = 2.0,
    accept_radius: float = 0.4,
) -> tuple[np.ndarray, int]:
    """Drive a closed route of ``waypoints`` (W, 2) with a unicycle pure-pursuit controller.

    Starts on waypoint 0 facing waypoint 1. Per step of ``dt = 1 / rate_hz``: heading error
    ``e`` to the current target, turn rate ``clip(gain e, ±max_turn_rate)``, forward speed
    ``speed * max(0, cos e)`` (turns on the spot for |e| >= 90°). A target within
    ``accept_radius`` is replaced by the next one, cyclically.

    Returns the planar poses ``(max(frames, lap), 3)`` as (x, y, theta) and the number of
    frames of the first lap (until the robot is back on waypoint 0).
    """
    wp = np.asarray(waypoints, dtype=float)
    if wp.ndim != 2 or wp.shape[0] < 2 or wp.shape[1] != 2:
        raise SimError(f"route: need at least 2 waypoints (W, 2), got shape {wp.shape}")
    dt = 1.0 / rate_hz
    x, y = float(wp[0, 0]), float(wp[0, 1])
    th = math.atan2(wp[1, 1] - y, wp[1, 0] - x)
    length = float(np.sum(np.linalg.norm(np.diff(np.vstack([wp, wp[:1]]), axis=0), axis=1)))
    max_steps = int(10 * rate_hz * length / speed) + 10 * int(rate_hz) + 1000
    target, lap = 1, 0
    out: list[tuple[float, float, float]] = [(x, y, th)]
    while len(out) < frames or lap == 0:
        if len(out) > max(max_steps, frames):
            raise SimError("route: the controller did not complete a lap (waypoints too close?)")
        tx, ty = wp[target]
        err = _wrap(math.atan2(ty - y, tx - x) - th)
        w = max(-max_turn_rate, min(max_turn_rate, gain * err))
        v = speed * max(0.0, math.cos(err))
        th_mid = th + 0.5 * w * dt
        x += v * dt * math.cos(th_mid)
        y += v * dt * math.sin(th_mid)
        th = _wrap(th + w * dt)
        out.append((x, y, th))
        if math.hypot(tx - x, ty - y) < accept_radius:
            if target == 0 and lap == 0:
                lap = len(out)
            target = (target + 1) % wp.shape[0]
    return np.asarray(out), lap


def poses_from_planar(xyt: np.ndarray) -> np.ndarray:
    """(F, 3) planar poses (x, y, theta) to (F, 4, 4) ``T_world_body``."""
    return np.stack([T_planar(x, y, t) for x, y, t in xyt])


# --------------------------------------------------------------------------- landmarks


def place_separated(
    rng: np.random.Generator, candidates: np.ndarray, n: int, min_sep: float
) -> np.ndarray:
    """Greedily accept ``candidates`` (M, 2) in random order keeping ``min_sep`` apart (in xy).

    Returns the indices of the (up to ``n``) accepted candidates, in acceptance order.
    A grid hash with cell ``min_sep`` keeps each check to the 3 x 3 neighbouring cells.
    """
    cells: dict[tuple[int, int], list[int]] = {}
    accepted: list[int] = []
    sep2 = min_sep * min_sep
    for i in rng.permutation(candidates.shape[0]):
        if len(accepted) >= n:
            break
        px, py = candidates[i]
        cx, cy = math.floor(px / min_sep), math.floor(py / min_sep)
        ok = True
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for j in cells.get((cx + dx, cy + dy), ()):
                    qx, qy = candidates[j]
                    if (px - qx) ** 2 + (py - qy) ** 2 < sep2:
                        ok = False
                        break
                if not ok:
                    break
            if not ok:
                break
        if ok:
            accepted.append(int(i))
            cells.setdefault((cx, cy), []).append(int(i))
    return np.asarray(accepted, dtype=np.int64)


def clear_of_path(points_xy: np.ndarray, path_xy: np.ndarray, clearance: float) -> np.ndarray:
    """Mask of points (M, 2) farther than ``clearance`` from every pose of ``path_xy`` (F, 2)."""
    dist, _ = cKDTree(path_xy).query(points_xy, k=1)
    return dist > clearance


def sample_classes(
    rng: np.random.Generator, room_type: str, n: int, class_names: tuple[str, ...] = CLASS_NAMES
) -> np.ndarray:
    """``n`` class indices drawn from the frequencies of ``room_type``."""
    freq = ROOM_TYPES[room_type]
    names = list(freq)
    p = np.array([freq[k] for k in names], dtype=float)
    idx = np.array([class_names.index(k) for k in names])
    return idx[rng.choice(len(names), size=n, p=p / p.sum())]


def heights_for(
    rng: np.random.Generator,
    classes: np.ndarray,
    jitter: float = 0.15,
    class_names: tuple[str, ...] = CLASS_NAMES,
) -> np.ndarray:
    """Centroid heights (m) of landmarks of ``classes``: nominal ± ``jitter``, within [0.05, 2]."""
    nominal = np.array([CLASS_HEIGHT[class_names[c]] for c in classes])
    return np.clip(nominal + rng.uniform(-jitter, jitter, classes.shape[0]), 0.05, 2.0)


def _fill(
    rng: np.random.Generator,
    lo: np.ndarray,
    hi: np.ndarray,
    n: int,
    path_xy: np.ndarray,
    clearance: float,
    min_sep: float,
    where: str,
    max_clearance: float | None = None,
) -> np.ndarray:
    """``n`` xy positions uniform in the box [lo, hi], clear of the path and separated."""
    if n == 0:
        return np.empty((0, 2))
    area = float(np.prod(hi - lo))
    m = int(min(max(20 * n, 200), max(200, 40 * area / min_sep**2)))
    cand = rng.uniform(lo, hi, size=(m, 2))
    dist, _ = cKDTree(path_xy).query(cand, k=1)
    keep = dist > clearance
    if max_clearance is not None:
        keep &= dist <= max_clearance
    cand = cand[keep]
    chosen = place_separated(rng, cand, n, min_sep)
    if chosen.shape[0] < n:
        raise SimError(
            f"{where}: only {chosen.shape[0]} of {n} landmarks fit with {min_sep} m separation "
            f"and {clearance} m clearance from the route; use fewer landmarks or a larger world"
        )
    return cand[chosen]


def _trajectory(
    waypoints: np.ndarray, frames: int, rate_hz: float, speed: float
) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """(T_world_body (frames, 4, 4), stamps, lap_frames, first-lap xy path) of a route."""
    xyt, lap = follow_route(waypoints, frames, rate_hz, speed)
    lap_xy = xyt[: max(lap, 2), :2]
    xyt = xyt[:frames]
    return poses_from_planar(xyt), np.arange(frames) / rate_hz, lap, lap_xy


def _split(n: int, parts: int) -> list[int]:
    base, rest = divmod(n, parts)
    return [base + (1 if i < rest else 0) for i in range(parts)]


# --------------------------------------------------------------------------- builders


def office_world(
    rng: np.random.Generator,
    *,
    landmarks: int,
    rooms: int,
    room_size: float,
    frames: int,
    rate_hz: float,
    speed: float,
    clearance: float = 0.8,
    min_sep: float = 0.6,
) -> World:
    """Rooms in two rows of ``rooms / 2``, visited in a ring (a loop closing at the start).

    Room ``i`` has type ``ROOM_TYPES`` cycled (office, lounge, library, meeting) and
    ``landmarks / rooms`` objects of its type's classes; the route passes near each room's
    centre (jittered by up to 1 m).
    """
    return _office_layout(
        rng,
        landmarks=landmarks,
        rooms=rooms,
        room_size=room_size,
        frames=frames,
        rate_hz=rate_hz,
        speed=speed,
        clearance=clearance,
        min_sep=min_sep,
    )[0]


def _office_layout(
    rng: np.random.Generator,
    *,
    landmarks: int,
    rooms: int,
    room_size: float,
    frames: int,
    rate_hz: float,
    speed: float,
    clearance: float,
    min_sep: float,
) -> tuple[World, np.ndarray, np.ndarray]:
    """:func:`office_world`'s world, the first lap's xy path (L, 2) and the room centres
    (rooms, 2), for builders that add to the office (:func:`handheld_world`)."""
    cols = rooms // 2
    s = room_size
    centres = np.array(
        [(i * s, 0.0) for i in range(cols)] + [(i * s, s) for i in reversed(range(cols))]
    )
    waypoints = centres + rng.uniform(-1.0, 1.0, centres.shape) * min(1.0, 0.15 * s)
    T, stamps, lap, lap_xy = _trajectory(waypoints, frames, rate_hz, speed)
    types = list(ROOM_TYPES)
    xy_parts, cls_parts = [], []
    margin = 0.3
    for i, (n_i, c) in enumerate(zip(_split(landmarks, rooms), centres, strict=True)):
        lo, hi = c - s / 2 + margin, c + s / 2 - margin
        xy_parts.append(_fill(rng, lo, hi, n_i, lap_xy, clearance, min_sep, f"office room {i}"))
        cls_parts.append(sample_classes(rng, types[i % len(types)], n_i))
    xy, cls = np.concatenate(xy_parts), np.concatenate(cls_parts)
    pos = np.column_stack([xy, heights_for(rng, cls)])
    return World(CLASS_NAMES, pos, cls, T, stamps, lap), lap_xy, centres


def aliased_world(
    rng: np.random.Generator,
    *,
    landmarks: int,
    rows: int,
    spacing: float,
    row_gap: float,
    frames: int,
    rate_hz: float,
    speed: float,
    jitter: float = 0.02,
) -> World:
    """Parallel rows of identical objects ``spacing`` apart, ``row_gap`` between rows.

    Row ``r`` lies along x at ``y = r * row_gap`` and holds one class
    (``ALIASED_ROW_CLASSES`` cycled) at one height. The route is a serpentine through every
    aisle (the ``rows + 1`` lines between and beside the rows), returning to the start around
    the outside of the block, so every lap drives between identical rows again.
    """
    per_row = _split(landmarks, rows)
    length = (max(per_row) - 1) * spacing
    xy_parts, cls_parts, h_parts = [], [], []
    for r, n_r in enumerate(per_row):
        x = np.arange(n_r) * spacing
        xy_parts.append(np.column_stack([x, np.full(n_r, r * row_gap)]))
        c = CLASS_NAMES.index(ALIASED_ROW_CLASSES[r % len(ALIASED_ROW_CLASSES)])
        cls_parts.append(np.full(n_r, c, dtype=np.int64))
        h_parts.append(np.full(n_r, CLASS_HEIGHT[CLASS_NAMES[c]]))
    xy = np.concatenate(xy_parts) + rng.normal(0.0, jitter, (landmarks, 2))
    z = np.concatenate(h_parts) + rng.normal(0.0, jitter, landmarks)
    cls = np.concatenate(cls_parts)
    west, east = -2.0, length + 2.0
    ys = [(a - 0.5) * row_gap for a in range(rows + 1)]
    wp: list[tuple[float, float]] = []
    for a, y in enumerate(ys):
        wp += [(west, y), (east, y)] if a % 2 == 0 else [(east, y), (west, y)]
    end_east = len(ys) % 2 == 1
    outer = east + 2.0 if end_east else west - 2.0
    bottom = ys[0] - row_gap / 2.0
    wp += [(outer, ys[-1]), (outer, bottom)]
    if end_east:
        wp.append((west - 2.0, bottom))
    T, stamps, lap, _ = _trajectory(np.array(wp), frames, rate_hz, speed)
    return World(CLASS_NAMES, np.column_stack([xy, z]), cls, T, stamps, lap)


def _zone_classes(rng: np.random.Generator, xy: np.ndarray, zone_size: float) -> np.ndarray:
    """Classes of landmarks at ``xy`` (M, 2): each ``zone_size`` grid cell gets a room type."""
    cells = np.floor(xy / zone_size).astype(np.int64)
    keys, inverse = np.unique(cells, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    types = list(ROOM_TYPES)
    zone_type = rng.integers(0, len(types), keys.shape[0])
    cls = np.empty(xy.shape[0], dtype=np.int64)
    for t, name in enumerate(types):
        members = np.flatnonzero(zone_type[inverse] == t)
        cls[members] = sample_classes(rng, name, members.shape[0])
    return cls


def loop_world(
    rng: np.random.Generator,
    *,
    landmarks: int,
    width: float,
    height: float,
    frames: int,
    rate_hz: float,
    speed: float,
    clearance: float = 1.0,
    band: float = 4.0,
    min_sep: float = 0.7,
    zone_size: float = 10.0,
) -> World:
    """A rectangular ring corridor ``width`` x ``height`` with objects along both sides.

    Waypoints every ~10 m along the ring, jittered by ±0.5 m laterally; landmarks in the band
    ``clearance``..``band`` metres from the route, classes by 10 m zones of room types.
    """
    corners = np.array([(0.0, 0.0), (width, 0.0), (width, height), (0.0, height)])
    pts = []
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        n_seg = max(1, round(np.linalg.norm(b - a) / 10.0))
        pts += [a + (b - a) * k / n_seg for k in range(n_seg)]
    waypoints = np.array(pts) + rng.uniform(-0.5, 0.5, (len(pts), 2))
    T, stamps, lap, lap_xy = _trajectory(waypoints, frames, rate_hz, speed)
    lo, hi = np.array([-band, -band]), np.array([width + band, height + band])
    xy = _fill(rng, lo, hi, landmarks, lap_xy, clearance, min_sep, "loop", band)
    cls = _zone_classes(rng, xy, zone_size)
    return World(CLASS_NAMES, np.column_stack([xy, heights_for(rng, cls)]), cls, T, stamps, lap)


def large_world(
    rng: np.random.Generator,
    *,
    landmarks: int,
    density: float,
    lane_spacing: float,
    frames: int,
    rate_hz: float,
    speed: float,
    clearance: float = 0.8,
    min_sep: float = 0.6,
    zone_size: float = 10.0,
) -> World:
    """A square area of ``landmarks / density`` m² swept by a serpentine of lanes.

    Lanes run along x every ``lane_spacing`` metres; the route returns to the start around the
    area's edge. Landmarks are uniform over the area (clear of the route, separated), classes
    by 10 m zones of room types.
    """
    side = math.sqrt(landmarks / density)
    n_lanes = max(2, math.ceil(side / lane_spacing) + 1)
    ys = np.linspace(0.0, side, n_lanes)
    west, east = -1.0, side + 1.0
    wp: list[tuple[float, float]] = []
    for a, y in enumerate(ys):
        wp += [(west, y), (east, y)] if a % 2 == 0 else [(east, y), (west, y)]
    end_east = n_lanes % 2 == 1
    outer = east + 2.0 if end_east else west - 2.0
    wp += [(outer, ys[-1]), (outer, -2.0)]
    if end_east:
        wp.append((west - 2.0, -2.0))
    T, stamps, lap, lap_xy = _trajectory(np.array(wp), frames, rate_hz, speed)
    xy = _fill(rng, np.zeros(2), np.full(2, side), landmarks, lap_xy, clearance, min_sep, "large")
    cls = _zone_classes(rng, xy, zone_size)
    return World(CLASS_NAMES, np.column_stack([xy, heights_for(rng, cls)]), cls, T, stamps, lap)


# --------------------------------------------------------------------------- handheld (SE(3))


def add_clusters(
    rng: np.random.Generator,
    positions: np.ndarray,
    classes: np.ndarray,
    centres: np.ndarray,
    room_size: float,
    path_xy: np.ndarray,
    *,
    clusters: int,
    size: int,
    spacing: float,
    clearance: float,
    min_sep: float,
    tries: int = 500,
) -> tuple[np.ndarray, np.ndarray]:
    """Append ``clusters`` rows of ``size`` same-class objects ``spacing`` m apart.

    Cluster ``c`` lies in room ``c mod rooms`` (``centres`` (rooms, 2), rooms cycled through
    ``ROOM_TYPES`` as in :func:`office_world`), has one class drawn from that room's type and
    one height (the class's nominal height ± 0.1 m) for all its members (± 2 cm each, like the
    ±2 cm in xy): neither class nor height tells its members apart, as with chairs along a
    table or monitors along a desk. A row is a random direction through a uniform centre;
    it is accepted when every member is inside the room, farther than ``clearance`` from the
    first lap of the route and at least ``min_sep`` from every object placed before (members
    of one row are closer to each other than ``min_sep`` by design).

    Returns the positions (N + clusters * size, 3) and classes (N + clusters * size,).
    """
    types = list(ROOM_TYPES)
    pos, cls = [positions], [classes]
    placed_xy = positions[:, :2]
    half_row = 0.5 * (size - 1) * spacing
    offsets = (np.arange(size) - 0.5 * (size - 1)) * spacing
    path = cKDTree(path_xy)
    for c in range(clusters):
        room = c % centres.shape[0]
        k = int(sample_classes(rng, types[room % len(types)], 1)[0])
        z = CLASS_HEIGHT[CLASS_NAMES[k]] + rng.uniform(-0.1, 0.1)
        lo = centres[room] - room_size / 2 + 0.3
        hi = centres[room] + room_size / 2 - 0.3
        for _ in range(tries):
            centre = rng.uniform(lo, hi)
            phi = rng.uniform(0.0, math.pi)
            xy = centre + offsets[:, None] * np.array([math.cos(phi), math.sin(phi)])
            xy = xy + rng.normal(0.0, 0.02, xy.shape)
            if np.any(xy < lo) or np.any(xy > hi):
                continue
            if path.query(xy, k=1)[0].min() <= clearance:
                continue
            if placed_xy.shape[0] and cKDTree(placed_xy).query(xy, k=1)[0].min() < min_sep:
                continue
            break
        else:
            raise SimError(
                f"cluster {c}: no room for a row of {size} objects ({2 * half_row:.1f} m long) "
                f"in room {room}; use fewer or smaller clusters or larger rooms"
            )
        members = np.column_stack([xy, z + rng.normal(0.0, 0.02, size)])
        pos.append(members)
        cls.append(np.full(size, k, dtype=np.int64))
        placed_xy = np.vstack([placed_xy, xy])
    return np.concatenate(pos), np.concatenate(cls)


def _slow_wave(rng: np.random.Generator, t: np.ndarray, f_lo: float, f_hi: float) -> np.ndarray:
    """A smooth random signal of ``t`` (F,) within [-1, 1]: three sinusoids of frequencies
    uniform in [f_lo, f_hi] Hz, random phases and weights summing to 1."""
    f = rng.uniform(f_lo, f_hi, 3)
    phase = rng.uniform(0.0, 2.0 * math.pi, 3)
    w = rng.uniform(0.5, 1.0, 3)
    w /= w.sum()
    return np.sin(2.0 * math.pi * f[None, :] * t[:, None] + phase[None, :]) @ w


def _rotation_zyx(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """``R = Rz(yaw) Ry(pitch) Rx(roll)`` (F, 3, 3) for angles (F,) in radians."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    R = np.empty((yaw.shape[0], 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def handheld_poses(
    rng: np.random.Generator,
    T_planar_poses: np.ndarray,
    stamps: np.ndarray,
    *,
    height: float,
    height_sway: float,
    tilt_deg: float,
    yaw_sway_deg: float,
    step_hz: float = 1.8,
    step_tilt_deg: float = 1.5,
    bob: float = 0.03,
    lateral: float = 0.02,
) -> np.ndarray:
    """Lift a planar route (F, 4, 4) to the full SE(3) motion of a sensor carried by a walker.

    With slow random waves ``w(t)`` in [-1, 1] (:func:`_slow_wave`, one per quantity) and the
    gait's step frequency ``f_s``::

        roll  = tilt w_r(t)  + step_tilt sin(pi f_s t + a)       (side to side, every 2 steps)
        pitch = tilt w_p(t)  + step_tilt sin(2 pi f_s t + b)     (nodding, every step)
        yaw   = heading(t) + yaw_sway w_y(t)
        z     = height + height_sway w_z(t) + bob sin(2 pi f_s t + b)
        xy    = route(t) + lateral sin(pi f_s t + a) * left(t)

    (slow waves: 0.05-0.35 Hz for the angles, 0.02-0.1 Hz for the height), ``R = Rz Ry Rx``.
    The parameters of the waves come from ``rng``, the values are functions of the stamps, so
    the motion does not depend on the number of frames (a shorter run is a prefix).
    """
    xy = T_planar_poses[:, :2, 3]
    heading = np.arctan2(T_planar_poses[:, 1, 0], T_planar_poses[:, 0, 0])
    t = np.asarray(stamps, dtype=float)
    tilt, step_tilt = math.radians(tilt_deg), math.radians(step_tilt_deg)
    w_roll = _slow_wave(rng, t, 0.05, 0.35)
    w_pitch = _slow_wave(rng, t, 0.05, 0.35)
    w_yaw = _slow_wave(rng, t, 0.05, 0.35)
    w_z = _slow_wave(rng, t, 0.02, 0.1)
    a, b = rng.uniform(0.0, 2.0 * math.pi, 2)
    side = np.sin(math.pi * step_hz * t + a)
    nod = np.sin(2.0 * math.pi * step_hz * t + b)
    roll = tilt * w_roll + step_tilt * side
    pitch = tilt * w_pitch + step_tilt * nod
    yaw = heading + math.radians(yaw_sway_deg) * w_yaw
    left = np.column_stack([-np.sin(heading), np.cos(heading)])
    T = np.zeros_like(T_planar_poses)
    T[:, :3, :3] = _rotation_zyx(yaw, pitch, roll)
    T[:, :2, 3] = xy + (lateral * side)[:, None] * left
    T[:, 2, 3] = height + height_sway * w_z + bob * nod
    T[:, 3, 3] = 1.0
    return T


def handheld_world(
    rng: np.random.Generator,
    *,
    landmarks: int,
    rooms: int,
    room_size: float,
    frames: int,
    rate_hz: float,
    speed: float,
    clusters: int,
    cluster_size: int,
    cluster_spacing: float,
    height: float,
    height_sway: float,
    tilt_deg: float,
    yaw_sway_deg: float,
    clearance: float = 0.8,
    min_sep: float = 0.6,
) -> World:
    """The office (:func:`office_world`'s rooms, objects and route for the same generator
    state) plus ``clusters`` rows of close same-class objects (:func:`add_clusters`), seen by
    a sensor carried along the route with roll, pitch and vertical motion
    (:func:`handheld_poses`). Landmarks ``0..landmarks-1`` are the office's, the clusters'
    follow row by row."""
    base, lap_xy, centres = _office_layout(
        rng,
        landmarks=landmarks,
        rooms=rooms,
        room_size=room_size,
        frames=frames,
        rate_hz=rate_hz,
        speed=speed,
        clearance=clearance,
        min_sep=min_sep,
    )
    pos, cls = add_clusters(
        rng,
        base.landmark_positions,
        base.landmark_classes,
        centres,
        room_size,
        lap_xy,
        clusters=clusters,
        size=cluster_size,
        spacing=cluster_spacing,
        clearance=clearance,
        min_sep=min_sep,
    )
    T = handheld_poses(
        rng,
        base.T_world_body,
        base.stamps,
        height=height,
        height_sway=height_sway,
        tilt_deg=tilt_deg,
        yaw_sway_deg=yaw_sway_deg,
    )
    return World(CLASS_NAMES, pos, cls, T, base.stamps, base.lap_frames)
