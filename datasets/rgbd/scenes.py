"""Indoor scenes built from meshes, and the closed routes a robot drives through them.

World frame: metres, z up, the floor at z = 0. A :class:`Scene` holds

- ``objects``: the landmarks, one :class:`SceneObject` each (a class, a mesh in the world
  frame made of boxes, frusta and spheres, and its box: ``center`` is the ground-truth landmark
  position, the centre of the object's bounding box in its own frame);
- ``structure``: floor, walls, ceiling and wall posters, which are background (no landmark);
- ``materials``: the palette of procedural :class:`~.texture.Material` the meshes index;
- ``route``: closed waypoints ``(W, 2)`` of the robot (see :func:`drive_route`).

The scenes are deliberately aliased: rows of identical desks, chairs and monitors, identical
plants in every corner, identical cabinets along the walls. Object poses get a small
seed-dependent jitter (``rng``), so seeds give different but equally structured worlds.

Classes (:data:`CLASS_NAMES`) are shared by every scene; :data:`SIMILAR_PAIRS` are the classes
the classifier model confuses more (``perception``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import meshes as M
from .errors import RgbdError
from .texture import Material

CLASS_NAMES: tuple[str, ...] = (
    "chair",
    "table",
    "monitor",
    "cabinet",
    "plant",
    "lamp",
    "bin",
    "sofa",
)
"""The K = 8 object classes of the RGB-D scenes (index = position)."""

SIMILAR_PAIRS: tuple[tuple[str, str], ...] = (
    ("chair", "sofa"),
    ("table", "cabinet"),
    ("plant", "lamp"),
)
"""Classes the classifier confuses with each other more than with the rest."""

MATERIALS: tuple[Material, ...] = (
    Material("carpet", (0.36, 0.39, 0.44), (0.07, 0.07, 0.07), 2, 0.35, 0.5, 0.18, 1),
    Material("parquet", (0.58, 0.42, 0.27), (0.5, 0.06, 0.06), 2, 0.35, 0.0, 0.0, 2),
    Material("plaster", (0.84, 0.81, 0.74), (0.08, 0.08, 0.08), 3, 0.3, 0.0, 0.0, 3),
    Material("plaster-blue", (0.62, 0.71, 0.80), (0.08, 0.08, 0.08), 3, 0.3, 0.0, 0.0, 4),
    Material("ceiling", (0.92, 0.92, 0.90), (0.25, 0.25, 0.25), 2, 0.12, 0.6, 0.08, 5),
    Material("poster-a", (0.85, 0.45, 0.25), (0.06, 0.06, 0.06), 2, 0.5, 0.0, 0.0, 6),
    Material("poster-b", (0.25, 0.55, 0.80), (0.08, 0.08, 0.08), 2, 0.5, 0.12, 0.3, 7),
    Material("whiteboard", (0.95, 0.95, 0.95), (0.05, 0.05, 0.05), 2, 0.35, 0.0, 0.0, 8),
    Material("wood", (0.62, 0.46, 0.30), (0.4, 0.04, 0.04), 2, 0.3, 0.0, 0.0, 9),
    Material("metal", (0.55, 0.55, 0.58), (0.05, 0.05, 0.05), 2, 0.12, 0.0, 0.0, 10),
    Material("fabric-blue", (0.16, 0.22, 0.48), (0.04, 0.04, 0.04), 2, 0.35, 0.0, 0.0, 11),
    Material("plastic-black", (0.13, 0.13, 0.14), (0.04, 0.04, 0.04), 2, 0.25, 0.0, 0.0, 12),
    Material("screen", (0.22, 0.35, 0.55), (0.05, 0.05, 0.05), 2, 0.5, 0.0, 0.0, 13),
    Material("cabinet", (0.72, 0.72, 0.68), (0.06, 0.06, 0.06), 2, 0.15, 0.35, 0.12, 14),
    Material("terracotta", (0.72, 0.36, 0.20), (0.05, 0.05, 0.05), 2, 0.25, 0.0, 0.0, 15),
    Material("leaves", (0.20, 0.50, 0.16), (0.05, 0.05, 0.05), 2, 0.45, 0.0, 0.0, 16),
    Material("lampshade", (0.95, 0.90, 0.74), (0.05, 0.05, 0.05), 2, 0.15, 0.0, 0.0, 17),
    Material("bin-green", (0.30, 0.56, 0.36), (0.04, 0.04, 0.04), 2, 0.25, 0.0, 0.0, 18),
    Material("fabric-red", (0.58, 0.20, 0.20), (0.05, 0.05, 0.05), 2, 0.3, 0.0, 0.0, 19),
    Material("door", (0.45, 0.30, 0.20), (0.3, 0.3, 0.04), 2, 0.25, 0.0, 0.0, 20),
)
"""The palette every scene indexes (``Mesh.materials`` are indices into it)."""

_MAT = {m.name: i for i, m in enumerate(MATERIALS)}


@dataclass(frozen=True)
class SceneObject:
    """One landmark: ``id``, ``class_index`` into :data:`CLASS_NAMES`, ``mesh`` in the world
    frame, its pose ``T_world_object`` and its box in the object frame (``center_local``,
    ``half_size``)."""

    id: int
    class_index: int
    mesh: M.Mesh
    T_world_object: np.ndarray
    center_local: np.ndarray
    half_size: np.ndarray

    @property
    def center(self) -> np.ndarray:
        """World position of the box centre: the ground-truth landmark position."""
        return self.T_world_object[:3, :3] @ self.center_local + self.T_world_object[:3, 3]

    def to_local(self, p_world: np.ndarray) -> np.ndarray:
        """World points (N, 3) in the object frame."""
        R, t = self.T_world_object[:3, :3], self.T_world_object[:3, 3]
        return (np.atleast_2d(p_world) - t) @ R


@dataclass(frozen=True)
class Scene:
    """An indoor scene (module docstring). ``route`` (W, 2) closed waypoints; ``interior`` the
    room's inner box ``(min, max)`` (walls, floor and ceiling lie outside it)."""

    name: str
    objects: tuple[SceneObject, ...]
    structure: tuple[M.Mesh, ...]
    route: np.ndarray
    interior: tuple[tuple[float, float, float], tuple[float, float, float]] = (
        (0.0, 0.0, 0.0),
        (1.0, 1.0, 1.0),
    )
    materials: tuple[Material, ...] = MATERIALS
    class_names: tuple[str, ...] = CLASS_NAMES
    similar_pairs: tuple[tuple[str, str], ...] = SIMILAR_PAIRS
    description: str = ""

    @property
    def landmark_positions(self) -> np.ndarray:
        return np.array([o.center for o in self.objects]).reshape(-1, 3)

    @property
    def landmark_classes(self) -> np.ndarray:
        return np.array([o.class_index for o in self.objects], dtype=np.int64)


# ------------------------------------------------------------------------------ furniture
# Local frame of every piece: origin on the floor (or on the surface it stands on) under the
# centre of its footprint, z up, the front facing -y.


def table(width: float = 1.4, depth: float = 0.7, height: float = 0.75) -> M.Mesh:
    legs = [
        M.cylinder(
            0.025,
            height - 0.04,
            (sx * (width / 2 - 0.06), sy * (depth / 2 - 0.06), 0.0),
            10,
            _MAT["metal"],
        )
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    top = M.box((width, depth, 0.04), (0.0, 0.0, height - 0.02), _MAT["wood"])
    return M.merge([top, *legs])


def chair(fabric: str = "fabric-blue") -> M.Mesh:
    return M.merge(
        [
            M.cylinder(0.28, 0.04, (0.0, 0.0, 0.0), 16, _MAT["plastic-black"]),
            M.cylinder(0.03, 0.40, (0.0, 0.0, 0.04), 10, _MAT["metal"]),
            M.box((0.46, 0.46, 0.07), (0.0, 0.0, 0.475), _MAT[fabric]),
            M.box((0.44, 0.06, 0.42), (0.0, 0.2, 0.76), _MAT[fabric]),
        ]
    )


def monitor() -> M.Mesh:
    return M.merge(
        [
            M.box((0.22, 0.16, 0.02), (0.0, 0.03, 0.01), _MAT["plastic-black"]),
            M.box((0.05, 0.03, 0.14), (0.0, 0.05, 0.09), _MAT["plastic-black"]),
            M.box((0.56, 0.03, 0.34), (0.0, 0.03, 0.31), _MAT["plastic-black"]),
            M.box((0.52, 0.006, 0.30), (0.0, 0.013, 0.31), _MAT["screen"]),
        ]
    )


def cabinet(width: float = 0.8, depth: float = 0.45, height: float = 1.1) -> M.Mesh:
    return M.merge(
        [
            M.box((width, depth, height), (0.0, 0.0, height / 2), _MAT["cabinet"]),
            M.box((0.3, 0.02, 0.03), (0.0, -depth / 2 - 0.01, height - 0.12), _MAT["metal"]),
        ]
    )


def plant() -> M.Mesh:
    return M.merge(
        [
            M.frustum(0.16, 0.20, 0.32, (0.0, 0.0, 0.0), 16, _MAT["terracotta"]),
            M.sphere(0.3, (0.0, 0.0, 0.62), 8, 16, _MAT["leaves"], squash=1.2),
            M.sphere(0.2, (0.08, 0.05, 0.95), 6, 12, _MAT["leaves"]),
        ]
    )


def lamp() -> M.Mesh:
    return M.merge(
        [
            M.cylinder(0.16, 0.03, (0.0, 0.0, 0.0), 16, _MAT["metal"]),
            M.cylinder(0.015, 1.35, (0.0, 0.0, 0.03), 8, _MAT["metal"]),
            M.frustum(0.23, 0.15, 0.3, (0.0, 0.0, 1.35), 16, _MAT["lampshade"]),
        ]
    )


def waste_bin() -> M.Mesh:
    return M.frustum(0.14, 0.17, 0.38, (0.0, 0.0, 0.0), 16, _MAT["bin-green"])


def sofa(width: float = 1.8, depth: float = 0.85, fabric: str = "fabric-red") -> M.Mesh:
    return M.merge(
        [
            M.box((width, depth, 0.42), (0.0, 0.0, 0.21), _MAT[fabric]),
            M.box((width, 0.2, 0.4), (0.0, depth / 2 - 0.1, 0.62), _MAT[fabric]),
            M.box((0.16, depth, 0.2), (-(width / 2 - 0.08), 0.0, 0.52), _MAT[fabric]),
            M.box((0.16, depth, 0.2), (width / 2 - 0.08, 0.0, 0.52), _MAT[fabric]),
        ]
    )


# ------------------------------------------------------------------------------ structure


def room_shell(
    size_x: float,
    size_y: float,
    height: float,
    floor: str,
    wall: str,
    thickness: float = 0.1,
) -> list[M.Mesh]:
    """Floor, ceiling and four walls of the room ``[0, size_x] x [0, size_y] x [0, height]``
    (their inner faces on the room's boundary)."""
    t = thickness
    return [
        M.box((size_x + 2 * t, size_y + 2 * t, t), (size_x / 2, size_y / 2, -t / 2), _MAT[floor]),
        M.box(
            (size_x + 2 * t, size_y + 2 * t, t),
            (size_x / 2, size_y / 2, height + t / 2),
            _MAT["ceiling"],
        ),
        M.box((t, size_y, height), (-t / 2, size_y / 2, height / 2), _MAT[wall]),
        M.box((t, size_y, height), (size_x + t / 2, size_y / 2, height / 2), _MAT[wall]),
        M.box((size_x, t, height), (size_x / 2, -t / 2, height / 2), _MAT[wall]),
        M.box((size_x, t, height), (size_x / 2, size_y + t / 2, height / 2), _MAT[wall]),
    ]


def wall_panel(
    center: tuple[float, float, float], width: float, height: float, axis: str, material: str
) -> M.Mesh:
    """A thin panel (poster, whiteboard, door) flat on a wall; ``axis`` is the wall's normal
    axis (``"x"`` or ``"y"``)."""
    size = (0.02, width, height) if axis == "x" else (width, 0.02, height)
    return M.box(size, center, _MAT[material])


# ------------------------------------------------------------------------------ builders


class SceneBuilder:
    """Collects the objects of a scene: :meth:`add` places a furniture mesh (its local frame:
    origin under the footprint's centre, front towards -y) at ``xy`` with ``yaw``, raised by
    ``z``, with a uniform jitter of up to ``jitter_xy`` metres and ``jitter_yaw`` radians drawn
    from ``rng``. Ids follow the order of addition."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.objects: list[SceneObject] = []

    def add(
        self,
        cls: str,
        mesh: M.Mesh,
        xy: tuple[float, float],
        yaw: float = 0.0,
        z: float = 0.0,
        jitter_xy: float = 0.0,
        jitter_yaw: float = 0.0,
    ) -> None:
        dx, dy = self.rng.uniform(-jitter_xy, jitter_xy, 2) if jitter_xy > 0 else (0.0, 0.0)
        dyaw = self.rng.uniform(-jitter_yaw, jitter_yaw) if jitter_yaw > 0 else 0.0
        T = M.yaw_transform(yaw + dyaw, (xy[0] + dx, xy[1] + dy, z))
        lo, hi = mesh.bounds
        self.objects.append(
            SceneObject(
                id=len(self.objects),
                class_index=CLASS_NAMES.index(cls),
                mesh=mesh.transformed(T),
                T_world_object=T,
                center_local=0.5 * (lo + hi),
                half_size=0.5 * (hi - lo),
            )
        )


def office_scene(rng: np.random.Generator) -> Scene:
    """An open-plan office, 13 m x 9 m x 2.8 m: two rows of four identical desks (each with a
    chair and a monitor) either side of a middle aisle, three cabinets along each long wall,
    a plant in every corner, a sofa and a floor lamp at each short wall, a bin at each end of
    each desk row (42 objects, 8 classes). The route is a figure of eight: the south loop
    around the south desk row, the middle aisle westwards, the north loop, the middle aisle
    westwards again (50.8 m a lap)."""
    b = SceneBuilder(rng)
    desk_x = (3.8, 5.6, 7.4, 9.2)
    desk, seat, screen = table(), chair(), monitor()
    for row_y, facing in ((2.75, +1), (6.25, -1)):
        for x in desk_x:
            desk_yaw = math.pi if facing > 0 else 0.0  # the desk's front towards the aisle
            b.add("table", desk, (x, row_y), desk_yaw, jitter_xy=0.03, jitter_yaw=0.02)
            b.add(
                "monitor",
                screen,
                (x, row_y - 0.18 * facing),
                desk_yaw,
                z=0.75,
                jitter_xy=0.04,
                jitter_yaw=0.15,
            )
            b.add(
                "chair", seat, (x, row_y + 0.68 * facing), desk_yaw, jitter_xy=0.1, jitter_yaw=0.35
            )
    unit = cabinet()
    for x in (4.5, 6.5, 8.5):
        b.add("cabinet", unit, (x, 0.26), math.pi)
        b.add("cabinet", unit, (x, 8.74), 0.0)
    green = plant()
    for xy in ((0.45, 0.45), (12.55, 0.45), (0.45, 8.55), (12.55, 8.55)):
        b.add("plant", green, xy, 0.0, jitter_yaw=math.pi)
    couch = sofa()
    b.add("sofa", couch, (0.47, 4.5), math.pi / 2)
    b.add("sofa", couch, (12.53, 4.5), -math.pi / 2)
    light = lamp()
    b.add("lamp", light, (0.4, 3.0))
    b.add("lamp", light, (12.6, 6.0))
    can = waste_bin()
    for xy in ((2.8, 2.75), (2.8, 6.25), (10.2, 2.75), (10.2, 6.25)):
        b.add("bin", can, xy, 0.0, jitter_xy=0.1)
    structure = room_shell(13.0, 9.0, 2.8, "carpet", "plaster")
    structure += [
        wall_panel((0.01, 1.6, 1.5), 1.2, 0.9, "x", "poster-a"),
        wall_panel((0.01, 7.2, 1.5), 1.2, 0.9, "x", "poster-b"),
        wall_panel((12.99, 1.8, 1.5), 1.0, 1.2, "x", "poster-b"),
        wall_panel((12.99, 7.4, 1.5), 1.6, 1.0, "x", "whiteboard"),
        wall_panel((2.2, 0.01, 1.5), 1.6, 1.0, "y", "whiteboard"),
        wall_panel((10.8, 0.01, 1.4), 1.0, 1.2, "y", "poster-a"),
        wall_panel((2.4, 8.99, 1.5), 1.0, 0.8, "y", "poster-b"),
        wall_panel((10.6, 8.99, 1.05), 0.9, 2.1, "y", "door"),
    ]
    route = np.array(
        [
            (1.8, 4.5),
            (1.8, 1.2),
            (11.2, 1.2),
            (11.2, 4.5),
            (1.8, 4.5),
            (1.8, 7.8),
            (11.2, 7.8),
            (11.2, 4.5),
        ]
    )
    return Scene(
        "office",
        tuple(b.objects),
        tuple(structure),
        route,
        ((0.0, 0.0, 0.0), (13.0, 9.0, 2.8)),
        description="open-plan office: rows of identical desks, chairs and monitors",
    )


def apartment_scene(rng: np.random.Generator) -> Scene:
    """A two-room apartment, 10 m x 7 m x 2.6 m, split by a wall at x = 5 with a 1.4 m door:
    a living room (two identical sofas facing each other across a coffee table, a monitor on
    a low cabinet, lamps, plants) and a dining kitchen (a table with four identical chairs,
    three identical cabinets, plants, a bin, a lamp); 21 objects. The route loops the living
    room, crosses the door eastwards, loops the kitchen and crosses back (33.8 m a lap)."""
    b = SceneBuilder(rng)
    b.add("table", table(1.0, 0.6, 0.45), (2.5, 3.6), 0.0, jitter_xy=0.05, jitter_yaw=0.1)
    couch = sofa(1.7, 0.85, "fabric-blue")
    b.add("sofa", couch, (2.5, 2.35), math.pi)
    b.add("sofa", couch, (2.5, 4.85), 0.0)
    b.add("cabinet", cabinet(0.9, 0.4, 0.6), (0.25, 3.6), -math.pi / 2)
    b.add("monitor", monitor(), (0.25, 3.6), -math.pi / 2, z=0.6)
    light, green = lamp(), plant()
    b.add("lamp", light, (0.4, 0.45))
    b.add("lamp", light, (4.55, 6.55))
    b.add("plant", green, (4.55, 0.45), 0.0, jitter_yaw=math.pi)
    b.add("plant", green, (0.45, 6.55), 0.0, jitter_yaw=math.pi)
    b.add("table", table(1.6, 0.9, 0.75), (7.5, 3.5), 0.0, jitter_xy=0.05, jitter_yaw=0.05)
    seat = chair("fabric-red")
    for x in (7.1, 7.9):
        b.add("chair", seat, (x, 2.75), math.pi, jitter_xy=0.08, jitter_yaw=0.3)
        b.add("chair", seat, (x, 4.25), 0.0, jitter_xy=0.08, jitter_yaw=0.3)
    unit = cabinet()
    for y in (2.5, 3.5, 4.5):
        b.add("cabinet", unit, (9.76, y), math.pi / 2)
    b.add("plant", green, (9.55, 6.55), 0.0, jitter_yaw=math.pi)
    b.add("plant", green, (9.55, 0.45), 0.0, jitter_yaw=math.pi)
    b.add("bin", waste_bin(), (5.45, 0.4), 0.0, jitter_xy=0.05)
    b.add("lamp", light, (5.45, 6.6))
    structure = room_shell(10.0, 7.0, 2.6, "parquet", "plaster")
    door_lo, door_hi = 2.9, 4.3
    structure += [
        M.box((0.12, door_lo, 2.6), (5.0, door_lo / 2, 1.3), _MAT["plaster-blue"]),
        M.box((0.12, 7.0 - door_hi, 2.6), (5.0, (7.0 + door_hi) / 2, 1.3), _MAT["plaster-blue"]),
        M.box((0.12, door_hi - door_lo, 0.5), (5.0, 3.6, 2.35), _MAT["plaster-blue"]),
        wall_panel((0.01, 1.6, 1.5), 1.0, 0.8, "x", "poster-a"),
        wall_panel((2.5, 6.99, 1.5), 1.4, 0.9, "y", "poster-b"),
        wall_panel((2.5, 0.01, 1.5), 1.2, 0.8, "y", "poster-b"),
        wall_panel((7.5, 6.99, 1.5), 1.2, 0.9, "y", "whiteboard"),
        wall_panel((7.5, 0.01, 1.05), 0.9, 2.1, "y", "door"),
        wall_panel((9.99, 5.8, 1.5), 0.8, 1.0, "x", "poster-a"),
    ]
    route = np.array(
        [
            (1.2, 3.6),
            (1.2, 1.2),
            (3.8, 1.2),
            (3.8, 3.4),
            (6.2, 3.4),
            (6.2, 1.2),
            (8.8, 1.2),
            (8.8, 5.8),
            (6.2, 5.8),
            (6.2, 3.8),
            (3.8, 3.8),
            (3.8, 5.8),
            (1.2, 5.8),
        ]
    )
    return Scene(
        "apartment",
        tuple(b.objects),
        tuple(structure),
        route,
        ((0.0, 0.0, 0.0), (10.0, 7.0, 2.6)),
        description="two-room apartment joined by a door: sofas, dining chairs, cabinets",
    )


SCENES: dict[str, tuple[Callable[[np.random.Generator], Scene], str]] = {
    "office": (
        office_scene,
        "open-plan office: rows of identical desks, chairs and monitors; figure-of-eight route",
    ),
    "apartment": (
        apartment_scene,
        "two rooms joined by a door: sofas, dining chairs, cabinets; the route crosses twice",
    ),
}
"""Scene name -> (builder, one-line summary)."""


def build_scene(name: str, rng: np.random.Generator) -> Scene:
    if name not in SCENES:
        raise RgbdError(
            f"unknown RGB-D scene 'rgbd:{name}' (valid: {', '.join('rgbd:' + k for k in SCENES)})"
        )
    return SCENES[name][0](rng)


# ------------------------------------------------------------------------------ route


def _rounded_loop(waypoints: np.ndarray, radius: float, step: float) -> np.ndarray:
    """Dense points (N, 2), about ``step`` apart, of the closed polyline ``waypoints`` with
    every corner replaced by a quadratic Bézier tangent to both legs (cut back by up to
    ``radius``, at most 45 % of the shorter leg)."""
    wp = np.asarray(waypoints, dtype=float)
    n = wp.shape[0]
    pieces: list[np.ndarray] = []
    cut_in, cut_out = [], []
    for i in range(n):
        prev, cur, nxt = wp[i - 1], wp[i], wp[(i + 1) % n]
        d_in, d_out = cur - prev, nxt - cur
        lin, lout = float(np.linalg.norm(d_in)), float(np.linalg.norm(d_out))
        if lin < 1e-9 or lout < 1e-9:
            raise RgbdError(f"route: waypoints {i - 1 % n} and {i} coincide")
        r = min(radius, 0.45 * lin, 0.45 * lout)
        cut_in.append(cur - d_in / lin * r)
        cut_out.append(cur + d_out / lout * r)
    for i in range(n):
        # corner i: Bézier from cut_in[i] via wp[i] to cut_out[i]
        s = np.linspace(0.0, 1.0, 40, endpoint=False)[:, None]
        pieces.append((1 - s) ** 2 * cut_in[i] + 2 * s * (1 - s) * wp[i] + s**2 * cut_out[i])
        # straight leg from cut_out[i] to cut_in[i + 1]
        a, c = cut_out[i], cut_in[(i + 1) % n]
        k = max(2, int(np.linalg.norm(c - a) / step))
        s = np.linspace(0.0, 1.0, k, endpoint=False)[:, None]
        pieces.append(a + s * (c - a))
    dense = np.concatenate(pieces)
    # resample uniformly by arc length
    seg = np.linalg.norm(np.diff(np.vstack([dense, dense[:1]]), axis=0), axis=1)
    s_cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = s_cum[-1]
    s_new = np.arange(0.0, total, step)
    closed = np.vstack([dense, dense[:1]])
    return np.stack([np.interp(s_new, s_cum, closed[:, k]) for k in range(2)], axis=1)


def drive_route(
    waypoints: np.ndarray,
    frames: int,
    rate_hz: float,
    speed: float,
    max_turn_rate: float,
    max_accel: float = 0.5,
    corner_radius: float = 0.7,
) -> tuple[np.ndarray, int]:
    """Planar poses (frames, 3) ``(x, y, theta)`` of a robot driving the closed route
    ``waypoints`` (W, 2) repeatedly, starting on waypoint 0.

    The corners are rounded (:func:`_rounded_loop`); the heading is the path's tangent; the
    speed is ``speed`` on straight legs and ``max_turn_rate / |curvature|`` in bends (so the
    yaw rate never exceeds ``max_turn_rate`` rad/s), with accelerations limited to
    ``max_accel`` m/s² (forward-backward pass over the loop). Returns the poses at
    ``t = k / rate_hz`` and the number of frames one lap takes.
    """
    step = 0.01
    path = _rounded_loop(waypoints, corner_radius, step)
    nxt = np.roll(path, -1, axis=0)
    heading = np.unwrap(np.arctan2(nxt[:, 1] - path[:, 1], nxt[:, 0] - path[:, 0]))
    ds = np.linalg.norm(nxt - path, axis=1)
    # curvature from the heading change over +-10 cm (smooths the sampling noise)
    w = 10
    dh = np.roll(heading, -w) - np.roll(heading, w)
    dh = (dh + np.pi) % (2 * np.pi) - np.pi
    kappa = np.abs(dh) / (2 * w * step)
    v = np.minimum(speed, max_turn_rate / np.maximum(kappa, 1e-9))
    n = v.shape[0]
    for _ in range(2):  # forward then backward acceleration limits, twice round the loop
        for i in range(2 * n):
            j, k = i % n, (i - 1) % n
            v[j] = min(v[j], math.sqrt(v[k] ** 2 + 2 * max_accel * ds[k]))
        for i in range(2 * n, 0, -1):
            j, k = i % n, (i + 1) % n
            v[j] = min(v[j], math.sqrt(v[k] ** 2 + 2 * max_accel * ds[j]))
    dt = ds / np.maximum(0.5 * (v + np.roll(v, -1)), 1e-3)
    t_cum = np.concatenate([[0.0], np.cumsum(dt)])
    lap_time = float(t_cum[-1])
    lap_frames = math.ceil(lap_time * rate_hz)
    t = np.arange(frames) / rate_hz
    laps, t_in = np.divmod(t, lap_time)
    closed = np.vstack([path, path[:1]])
    heading_closed = np.append(heading, heading[-1] + _wrap(heading[0] - heading[-1]))
    x = np.interp(t_in, t_cum, closed[:, 0])
    y = np.interp(t_in, t_cum, closed[:, 1])
    lap_turn = heading_closed[-1] - heading_closed[0]
    th = np.interp(t_in, t_cum, heading_closed) + laps * lap_turn
    return np.stack([x, y, th], axis=1), lap_frames


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
