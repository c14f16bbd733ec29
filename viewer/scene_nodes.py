"""Scene nodes updated in place: a batched mesh and a set of line segments whose sizes may
change between updates (docs/viewer.md "Scene").

Each is created on its first non-empty update and hidden while empty; :meth:`show` hides or
shows it without losing its content.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .scene_geometry import IDENTITY_WXYZ


@dataclass(frozen=True)
class Click:
    """A click on a batched mesh: the instance hit and the pick ray (world frame)."""

    instance: int
    ray_origin: np.ndarray
    ray_direction: np.ndarray


class _Node:
    """A viser node made on first use (``handle``), hidden while it has nothing to draw."""

    def __init__(self, scene: Any, name: str) -> None:
        self.scene = scene
        self.name = name
        self.handle: Any = None
        self.shown = True
        self.empty = True

    def _set_empty(self, empty: bool) -> bool:
        """Record whether the update draws nothing (then hide the node); returns ``empty``."""
        self.empty = empty
        if empty and self.handle is not None:
            self.handle.visible = False
        return empty

    def show(self, shown: bool) -> None:
        self.shown = shown
        if self.handle is not None:
            self.handle.visible = shown and not self.empty


class BatchedMeshes(_Node):
    """A batched-mesh layer (toon-shaded solids) whose instance count may change between
    updates (the arrays are assigned together; callers group a frame's updates in
    ``client.atomic()``).

    Toon shading: the standard PBR material of instanced meshes takes tens of seconds to
    compile in software WebGL (headless Chromium), and wireframe meshes too; outlines are
    therefore drawn with :class:`LineSegments`.
    """

    def __init__(
        self,
        scene: Any,
        name: str,
        mesh: tuple[np.ndarray, np.ndarray],
        *,
        on_click: Callable[[Click], None] | None = None,
    ) -> None:
        super().__init__(scene, name)
        self.mesh = mesh
        self.on_click = on_click

    def set(
        self,
        positions: np.ndarray,
        wxyzs: np.ndarray | None = None,
        scales: np.ndarray | None = None,
        colors: np.ndarray | tuple[int, int, int] = (255, 255, 255),
        opacities: np.ndarray | None = None,
    ) -> None:
        n = len(positions)
        if self._set_empty(n == 0):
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

    def set_scales(self, scales: np.ndarray) -> None:
        """New per-instance scales ``(N, 3)`` for the instances drawn last."""
        if self.handle is None or self.empty:
            return
        self.handle.batched_scales = np.asarray(scales, dtype=np.float32)


class LineSegments(_Node):
    """A line-segment layer whose segment count may change between updates.

    Every line of the viewer is ``thickness`` pixels wide (``units="screen"``): lines in
    world units are a second shader program, which a software-rendered browser compiles
    before it shows the first frame."""

    def __init__(self, scene: Any, name: str, thickness: float, units: str = "screen") -> None:
        super().__init__(scene, name)
        self.thickness = thickness
        self.units = units

    def set(self, segments: np.ndarray, colors: np.ndarray | tuple[int, int, int]) -> None:
        seg = np.asarray(segments, dtype=np.float32).reshape(-1, 2, 3)
        if self._set_empty(len(seg) == 0):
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
