"""Procedural surface colour: a function of the world point, its normal and its material.

Ray-cast frames have no texture maps, and RGB-D odometry needs image gradients, so every
surface is coloured by a fixed function of where the ray hit it (plain numpy, vectorised over
all pixels and materials at once)::

    albedo(p) = base * (1 - amplitude + 2 * amplitude * n(p))
                * (1 - checker_amplitude * checker(p / checker_size))
    n(p)      = sum_o 0.5^o v(2^o p / scale + offset_o) / sum_o 0.5^o   (o < octaves)
    colour(p) = albedo(p) * (ambient + (1 - ambient) * lambert(normal))

``v`` is smooth 3D value noise in [0, 1] (:func:`value_noise`: random values on a periodic
lattice, trilinear interpolation with a smoothstep weight); every material and octave reads it
at its own offset, so materials are uncorrelated. ``scale`` is per axis (wood grain is
stretched along one axis); ``checker`` tiles floors and drawer fronts. The shading is
Lambertian with one fixed light and the normal turned towards the camera, so it does not
depend on the viewpoint: a surface point keeps its colour from frame to frame (the
brightness-constancy assumption of RGB-D odometry). The finest octave of every material is
kept at 2 cm or coarser, about a pixel at 2 m in a 320x240 image, so that the texture does not
alias from frame to frame. The same function colours the scene's point cloud for the viewer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LIGHT_DIRECTION = np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93])
"""Unit direction towards the light (world frame, mostly from above)."""
AMBIENT = 0.45
"""Share of the light that does not depend on the normal."""

_TABLE_BITS = 6
_TABLE_SIZE = 1 << _TABLE_BITS
_MASK = _TABLE_SIZE - 1
_TABLE = np.random.default_rng(np.random.SeedSequence(0x7E47)).random(
    _TABLE_SIZE**3, dtype=np.float32
)
"""Random lattice values (64^3, flattened, periodic): a fixed part of the texture function."""


@dataclass(frozen=True)
class Material:
    """Colour model of a surface (see the module docstring).

    ``base`` RGB in [0, 1]; ``scale`` (3,) metres per noise cell along world x, y, z of the
    first octave (each further octave halves it); ``octaves``; ``amplitude`` in [0, 0.5];
    ``checker_size`` metres (0: no checker) and ``checker_amplitude``; ``seed`` decorrelates
    the noise of materials.
    """

    name: str
    base: tuple[float, float, float]
    scale: tuple[float, float, float] = (0.08, 0.08, 0.08)
    octaves: int = 2
    amplitude: float = 0.3
    checker_size: float = 0.0
    checker_amplitude: float = 0.0
    seed: int = 0


def value_noise(q: np.ndarray) -> np.ndarray:
    """Smooth value noise (M,) in [0, 1] at points ``q`` (M, 3) in lattice units."""
    f = np.floor(q)
    i = f.astype(np.int64)
    w = q - f
    w = w * w * (3.0 - 2.0 * w)
    x0 = (i[:, 0] & _MASK) << (2 * _TABLE_BITS)
    x1 = ((i[:, 0] + 1) & _MASK) << (2 * _TABLE_BITS)
    y0 = (i[:, 1] & _MASK) << _TABLE_BITS
    y1 = ((i[:, 1] + 1) & _MASK) << _TABLE_BITS
    z0 = i[:, 2] & _MASK
    z1 = (i[:, 2] + 1) & _MASK
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    t = _TABLE

    def lerp(a: np.ndarray, b: np.ndarray, s: np.ndarray) -> np.ndarray:
        return a + s * (b - a)

    def edge(xy: np.ndarray) -> np.ndarray:
        return lerp(t[xy + z0], t[xy + z1], wz)

    return lerp(lerp(edge(x0 + y0), edge(x0 + y1), wy), lerp(edge(x1 + y0), edge(x1 + y1), wy), wx)


@dataclass(frozen=True)
class _Palette:
    """The materials as arrays indexed by material (for per-pixel gathers)."""

    base: np.ndarray  # (P, 3)
    inv_scale: np.ndarray  # (P, 3)
    amplitude: np.ndarray  # (P,)
    weights: np.ndarray  # (P, O) octave weights, normalised, 0 beyond a material's octaves
    offsets: np.ndarray  # (P, O, 3) lattice offsets
    checker_inv: np.ndarray  # (P,) 1 / checker_size or 0
    checker_amplitude: np.ndarray  # (P,)


_PALETTES: dict[tuple[Material, ...], _Palette] = {}


def _palette(materials: tuple[Material, ...]) -> _Palette:
    pal = _PALETTES.get(materials)
    if pal is not None:
        return pal
    octaves = max(m.octaves for m in materials)
    weights = np.zeros((len(materials), octaves), dtype=np.float32)
    offsets = np.zeros((len(materials), octaves, 3), dtype=np.float32)
    for k, m in enumerate(materials):
        w = 0.5 ** np.arange(m.octaves)
        weights[k, : m.octaves] = w / w.sum()
        rng = np.random.default_rng(np.random.SeedSequence([0x51ED, m.seed]))
        offsets[k] = rng.uniform(0.0, _TABLE_SIZE, (octaves, 3))
    pal = _Palette(
        base=np.array([m.base for m in materials], dtype=np.float32),
        inv_scale=1.0 / np.array([m.scale for m in materials], dtype=np.float32),
        amplitude=np.array([m.amplitude for m in materials], dtype=np.float32),
        weights=weights,
        offsets=offsets,
        checker_inv=np.array(
            [1.0 / m.checker_size if m.checker_size > 0 else 0.0 for m in materials],
            dtype=np.float32,
        ),
        checker_amplitude=np.array([m.checker_amplitude for m in materials], dtype=np.float32),
    )
    _PALETTES[materials] = pal
    return pal


def albedo(
    points: np.ndarray, material_index: np.ndarray, materials: tuple[Material, ...]
) -> np.ndarray:
    """Albedo (M, 3) in [0, 1] of world ``points`` (M, 3) with per-point material indices."""
    pal = _palette(materials)
    mat = np.asarray(material_index, dtype=np.int64)
    p = np.asarray(points, dtype=np.float32)
    q = p * pal.inv_scale[mat]
    weights = pal.weights[mat]
    noise = np.zeros(p.shape[0], dtype=np.float32)
    for o in range(pal.weights.shape[1]):
        w = weights[:, o]
        active = w > 0
        if np.all(active):
            noise += w * value_noise(q * np.float32(2.0**o) + pal.offsets[mat, o])
        elif np.any(active):
            sel = np.flatnonzero(active)
            noise[sel] += w[sel] * value_noise(
                q[sel] * np.float32(2.0**o) + pal.offsets[mat[sel], o]
            )
    a = pal.amplitude[mat]
    level = 1.0 - a + 2.0 * a * noise
    cinv = pal.checker_inv[mat]
    cells = np.floor(p * cinv[:, None]).astype(np.int64).sum(axis=1)
    level *= 1.0 - pal.checker_amplitude[mat] * (cells & 1)
    return np.clip(pal.base[mat] * level[:, None], 0.0, 1.0)


def shade(normals: np.ndarray) -> np.ndarray:
    """Lambertian shading factor (M,) of unit ``normals`` (M, 3) (turned towards the camera);
    surfaces facing away from the light get a weaker bounce light."""
    cos = np.asarray(normals, dtype=np.float32) @ LIGHT_DIRECTION.astype(np.float32)
    lambert = np.maximum(np.clip(cos, 0.0, 1.0), 0.35 * np.abs(cos))
    return AMBIENT + (1.0 - AMBIENT) * lambert


def colour(
    points: np.ndarray,
    normals: np.ndarray,
    material_index: np.ndarray,
    materials: tuple[Material, ...],
) -> np.ndarray:
    """Shaded colour (M, 3) float32 in [0, 1] of surface ``points`` (M, 3) with ``normals``
    (M, 3) and per-point indices into ``materials``."""
    return albedo(points, material_index, materials) * shade(normals)[:, None]
