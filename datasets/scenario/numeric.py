"""Numeric rules of scenario messages in pure Python, and trusted construction of core value
objects from values already checked with the same rules (each has a test against the
reference it stands in for: ``core.types.is_spd``, ``core.geometry``, the constructors)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from functools import cache
from typing import Any, TypeVar

import numpy as np

from bpda_slam.core.types import is_spd

from .format import QUATERNION_NORM_TOLERANCE, SPD_SYMMETRY_RTOL

_T = TypeVar("_T")


def _is_spd_flat(a: Sequence[float], n: int) -> bool:
    """``core.types.is_spd`` of the row-major ``n x n`` matrix ``a`` (finite values): symmetric
    to ``1e-9 * max(1, max |a|)`` and positive definite (a Cholesky factor exists).

    ``is_spd`` itself costs tens of microseconds, too much for every detection of a
    20,000-frame file. For 3x3 this runs the same symmetry test, then an LDL^T factorisation of
    the lower triangle (the part numpy's Cholesky reads) unrolled in pure Python: when every
    pivot is positive by a margin far above rounding (``1e-12`` of its diagonal entry), the
    Cholesky factor certainly exists. Anything else (and other sizes) is decided by ``is_spd``
    itself, so the answer is always ``is_spd``'s.
    """
    if n != 3:
        return is_spd(np.array(a, dtype=float).reshape(n, n))
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    sym_tol = SPD_SYMMETRY_RTOL * max(1.0, max(map(abs, a)))
    if abs(a1 - a3) > sym_tol or abs(a2 - a6) > sym_tol or abs(a5 - a7) > sym_tol:
        return False
    if a0 > 0.0:
        d1 = a4 - a3 * a3 / a0
        if d1 > 1e-12 * a4:
            l21 = (a7 - a6 * a3 / a0) / d1
            d2 = a8 - a6 * a6 / a0 - l21 * l21 * d1
            if d2 > 1e-12 * a8:
                return True
    return is_spd(np.array(a, dtype=float).reshape(3, 3))


def _T_from_quat(translation: Sequence[float], quat_xyzw: Sequence[float]) -> np.ndarray:
    """``core.geometry.T_from_quat`` in pure Python (same norm rule and error; scipy's call
    overhead per pose is too much for long files: docs/benchmarks.md, "Measurements behind
    the code's choices")."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm) or abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ValueError(f"rotation: quaternion norm {norm:.6g} is not 1")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    tx, ty, tz = (float(v) for v in translation)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), tx],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), ty],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), tz],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _quat_from_T(T: np.ndarray) -> list[float]:
    """``core.geometry.quat_from_T`` (``[qx, qy, qz, qw]``, ``qw >= 0``) in pure Python for a
    rotation that is orthonormal (Shepperd's method; for the same reason as
    :func:`_T_from_quat`)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = T[:3, :3].tolist()
    trace = r00 + r11 + r22
    if trace >= max(r00, r11, r22):
        s = 2.0 * math.sqrt(max(1.0 + trace, 0.0))
        q = [(r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s]
    elif r00 >= r11 and r00 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        q = [0.25 * s, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s]
    elif r11 >= r22:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 0.0))
        q = [(r01 + r10) / s, 0.25 * s, (r12 + r21) / s, (r02 - r20) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 0.0))
        q = [(r02 + r20) / s, (r12 + r21) / s, 0.25 * s, (r10 - r01) / s]
    norm = math.sqrt(sum(v * v for v in q))
    sign = 1.0 if q[3] >= 0 else -1.0
    return [sign * v / norm for v in q]


@cache
def _field_info(cls: type) -> tuple[frozenset[str], dict[str, Any], dict[str, Callable[[], Any]]]:
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    defaults = {f.name: f.default for f in fields if f.default is not dataclasses.MISSING}
    factories = {
        f.name: f.default_factory for f in fields if f.default_factory is not dataclasses.MISSING
    }
    return frozenset(f.name for f in fields), defaults, factories


def _trusted(cls: type[_T], **values: Any) -> _T:
    """Build a frozen core dataclass without re-running its ``__post_init__`` checks.

    Only for values this module has already checked with the same rules and normalised the
    same way (``Detection``'s own checks per object would dominate reading a long file:
    docs/benchmarks.md, "Measurements behind the code's choices"). Fields not given take
    their defaults, as with the regular constructor; a test compares both constructions
    field by field.
    """
    names, defaults, factories = _field_info(cls)
    state = {**defaults, **values}
    for name, factory in factories.items():
        if name not in state:
            state[name] = factory()
    if state.keys() != names:
        missing = sorted(names - state.keys())
        unknown = sorted(state.keys() - names)
        raise TypeError(f"{cls.__name__}: missing fields {missing}, unknown fields {unknown}")
    obj = object.__new__(cls)
    obj.__dict__.update(state)  # what the frozen dataclass's own __init__ amounts to
    return obj
