"""The detection factors as the back-end keeps them and their vectorised linearisation
(:mod:`.`; DESIGN.md §3): one table over every component of many factors."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from .mixture import (
    _UNIT4,
    FactorError,
    LinearizedMixture,
    MaxMixtureFactor,
    MixtureComponent,
    _checked_measurement,
    _checked_rows,
    _whitened,
    semantic_components,
)


class DetectionFactor:
    """The max-mixture factor of one detection as the back-end keeps it (DESIGN.md §3):
    the factor of :func:`semantic_components` (``candidates`` with the detection covariance
    ``R``, then the null component on the dominant landmark with weight ``null_weight`` and
    covariance ``R * null_sigma_scale**2``; no null component when ``null_weight`` is
    ``None``), validated and with ``R`` factorised once when it is made.

    The :class:`MaxMixtureFactor` itself (``state``) is built only when asked for (the
    ``CustomFactor`` path, queries of the winner); :func:`linearize_detections` linearises
    many of these directly. ``null_weight`` is the weight the null component gets (the
    caller applies any floor).
    """

    __slots__ = (
        "R",
        "_ckeys",
        "_cscales",
        "_cweights",
        "_half_logdet",
        "_state",
        "_whitening",
        "_z_tuple",
        "candidates",
        "decouple_pose",
        "frame",
        "keys",
        "null_sigma_scale",
        "null_weight",
        "xkey",
        "z",
    )

    def __init__(
        self,
        frame: int,
        z: np.ndarray,
        R: np.ndarray,
        candidates: Sequence[tuple[int, float]],
        null_weight: float | None,
        null_sigma_scale: float,
        decouple_pose: bool = False,
    ) -> None:
        z, z_tuple = _checked_measurement(frame, z, len(candidates))
        cands = tuple((int(j), float(w)) for j, w in candidates)
        j0 = cands[0][0]
        Rm, rows = _checked_rows(0, j0, R)
        self._whitening, self._half_logdet = _whitened(frame, rows)
        weights = [w for _, w in cands]
        scales = [1.0] * len(cands)
        ckeys = [L(j) for j, _ in cands]
        if null_weight is not None:
            null_weight = float(null_weight)
            weights.append(null_weight)
            scales.append(float(null_sigma_scale))
            ckeys.append(ckeys[0])
            if not (math.isfinite(scales[-1]) and scales[-1] > 0.0):
                raise FactorError(f"frame {frame}: null_sigma_scale must be > 0")
        for k, w in enumerate(weights):
            if not (math.isfinite(w) and w > 0.0):
                j = cands[k][0] if k < len(cands) else j0
                raise FactorError(f"component {k} (landmark {j}): weight must be > 0, got {w}")
        self.frame = int(frame)
        self.z, self._z_tuple = z, z_tuple
        self.R = Rm
        self.candidates = cands
        self.null_weight = null_weight
        self.null_sigma_scale = float(null_sigma_scale)
        self.decouple_pose = bool(decouple_pose)
        self.xkey = X(self.frame)
        self.keys = (self.xkey, *dict.fromkeys(ckeys))  # distinct, in order of appearance
        self._cweights, self._cscales, self._ckeys = tuple(weights), tuple(scales), tuple(ckeys)
        self._state: MaxMixtureFactor | None = None

    def components(self) -> list[MixtureComponent]:
        """The factor's components (:func:`semantic_components`; ``null_weight`` is final)."""
        if self.null_weight is None:
            return [MixtureComponent(j, w, self.R) for j, w in self.candidates]
        return semantic_components(
            self.candidates, self.R, self.null_weight, self.null_sigma_scale, 0.0
        )

    @property
    def state(self) -> MaxMixtureFactor:
        """The :class:`MaxMixtureFactor` of these components (built on first use)."""
        if self._state is None:
            self._state = MaxMixtureFactor(
                self.frame, self.z, self.components(), self.decouple_pose
            )
        return self._state


_BATCH_MIN = 8  # below this many factors the per-factor path is faster


class DetectionTable(NamedTuple):
    """What :func:`linearize_table` needs of many :class:`DetectionFactor` s, flattened over
    their components (it does not depend on the linearisation point): per component ``W``
    (C, 6) the lower-triangular whitening entries ``(w00, w10, w11, w20, w21, w22)``, ``c``
    (C,) the constant ``c_k``, ``extra`` (C,) ``sqrt(2 (c_k - c_min))`` and ``ckeys`` its
    landmark key; per factor ``sizes`` its number of components, ``xkeys`` the pose key,
    ``z_rows`` (n, 3) the measurement and ``decouple`` the pose flag."""

    sizes: list[int]
    W: np.ndarray
    c: np.ndarray
    extra: np.ndarray
    ckeys: list[int]
    xkeys: list[int]
    z_rows: np.ndarray
    decouple: list[bool]


def detection_table(factors: Sequence[DetectionFactor]) -> DetectionTable:
    """The :class:`DetectionTable` of ``factors`` (at least one): the components' whitening
    and constants come from each detection's factorised covariance (the null component's
    ``R * s**2`` has ``W / s`` and ``0.5 log det`` larger by ``3 log s``)."""
    n = len(factors)
    sizes = [len(f._cweights) for f in factors]
    fidx = np.repeat(np.arange(n), sizes)
    scale = np.fromiter(
        (x for f in factors for x in f._cscales), dtype=float, count=int(sum(sizes))
    )
    weights = np.fromiter((x for f in factors for x in f._cweights), dtype=float, count=len(scale))
    W = np.array([f._whitening for f in factors])[fidx] / scale[:, None]
    c = np.array([f._half_logdet for f in factors])[fidx] + 3.0 * np.log(scale) - np.log(weights)
    starts = np.cumsum([0, *sizes[:-1]])
    extra = np.sqrt(2.0 * (c - np.minimum.reduceat(c, starts)[fidx]))
    return DetectionTable(
        sizes,
        W,
        c,
        extra,
        [k for f in factors for k in f._ckeys],
        [f.xkey for f in factors],
        np.array([f._z_tuple for f in factors]),
        [f.decouple_pose for f in factors],
    )


def linearize_detections(
    factors: Sequence[DetectionFactor], values: gtsam.Values, *, containers: bool = True
) -> list[LinearizedMixture]:
    """:meth:`MaxMixtureFactor.linearize` of the states of many ``factors`` at one ``values``
    without building the states, the arithmetic vectorised over every component of every
    factor (:func:`detection_table`, :func:`linearize_table`); only the GTSAM factors are
    built one by one. Equal to the per-state path to rounding. What each back-end update's
    pending factors use; :meth:`.Backend.finalize` keeps the table over its iterations.

    With ``containers=False`` each result's ``factor`` is the bare ``gtsam.JacobianFactor``
    (for a linear solve of its own, :meth:`.Backend.finalize`), not wrapped for iSAM2."""
    n = len(factors)
    if n == 0:
        return []
    if n < _BATCH_MIN and containers:
        return [f.state.linearize(values) for f in factors]
    return linearize_table(detection_table(factors), values, containers)


def _table_residuals(
    table: DetectionTable, values: gtsam.Values
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...], tuple[np.ndarray, ...], np.ndarray]:
    """Every component of ``table`` at ``values``: the factor index of each component, the
    pose matrices (n, 4, 4) per factor, the predicted body-frame point ``(qx, qy, qz)``, the
    whitened residual ``(a, b, d)`` and the cost ``0.5*||W_k e_k||^2 + c_k`` (C,)
    (DESIGN.md §3)."""
    sizes, Wc, cc, _extra, ckeys, xkeys, z_rows, _decouple = table
    n = len(sizes)
    fidx = np.repeat(np.arange(n), sizes)
    # one matrix per distinct pose, one point per distinct landmark
    pose_row: dict[int, int] = {}
    mats = []
    for key in xkeys:
        if key not in pose_row:
            pose_row[key] = len(mats)
            mats.append(values.atPose3(key).matrix())
    lm_row: dict[int, int] = {}
    pts = []
    for key in ckeys:
        if key not in lm_row:
            lm_row[key] = len(pts)
            pts.append(values.atPoint3(key))
    M = np.array(mats)[[pose_row[k] for k in xkeys]]  # (n, 4, 4)
    P = np.array(pts)[[lm_row[k] for k in ckeys]]  # (C, 3)
    Mc = M[fidx]
    dx, dy, dz = (P[:, i] - Mc[:, i, 3] for i in range(3))
    qx = Mc[:, 0, 0] * dx + Mc[:, 1, 0] * dy + Mc[:, 2, 0] * dz
    qy = Mc[:, 0, 1] * dx + Mc[:, 1, 1] * dy + Mc[:, 2, 1] * dz
    qz = Mc[:, 0, 2] * dx + Mc[:, 1, 2] * dy + Mc[:, 2, 2] * dz
    z = z_rows[fidx]
    e0, e1, e2 = qx - z[:, 0], qy - z[:, 1], qz - z[:, 2]
    w00, w10, w11, w20, w21, w22 = (Wc[:, i] for i in range(6))
    a = w00 * e0
    b = w10 * e0 + w11 * e1
    d = w20 * e0 + w21 * e1 + w22 * e2
    cost = 0.5 * (a * a + b * b + d * d) + cc
    return fidx, M, (qx, qy, qz), (a, b, d), cost


def table_costs(table: DetectionTable, values: gtsam.Values) -> np.ndarray:
    """Each factor's cost at ``values`` (n,), vectorised over :func:`linearize_table`'s
    arithmetic: ``0.5*||e_k||^2_{R_k} + (c_k - c_min)`` at its winning component, i.e.
    ``0.5*||r||^2`` of the residual it linearises to (DESIGN.md §3), the quantity a GTSAM
    factor's ``error()`` reports. The sum with the GTSAM factors' ``graph.error(values)`` is
    the total cost :meth:`.Backend.finalize` descends."""
    if not table.sizes:
        return np.zeros(0)
    _fidx, _M, _q, _r, cost = _table_residuals(table, values)
    starts = np.cumsum([0, *table.sizes[:-1]])
    return np.minimum.reduceat(cost, starts) - np.minimum.reduceat(table.c, starts)


def linearize_table(
    table: DetectionTable, values: gtsam.Values, containers: bool = True
) -> list[LinearizedMixture]:
    """The vectorised linearisation at ``values`` of the ``len(table.sizes)`` factors of
    ``table``: each factor's winner (its first component of smallest cost), its whitened
    residual and Jacobians (as :meth:`MaxMixtureFactor.linearize`), one GTSAM factor each."""
    sizes, Wc, _c, extra, ckeys, xkeys, _z, decouple = table
    n = len(sizes)
    fidx, M, (qx, qy, qz), (a, b, d), cost = _table_residuals(table, values)
    # the winner of each factor: its first component of smallest cost
    starts = np.cumsum([0, *sizes[:-1]])
    is_min = cost == np.minimum.reduceat(cost, starts)[fidx]
    cand = np.flatnonzero(is_min)
    win = cand[np.unique(fidx[cand], return_index=True)[1]]  # (n,) component rows
    k_local = (win - starts).tolist()
    # whitened Jacobians of the winners (as MaxMixtureFactor._jacobians)
    W = Wc[win]
    v00, v10, v11, v20, v21, v22 = (W[:, i] for i in range(6))
    ux, uy, uz = qx[win], qy[win], qz[win]
    zero = np.zeros(n)
    J_pose = np.stack(
        [
            np.stack([zero, -v00 * uz, v00 * uy, -v00, zero, zero], axis=1),
            np.stack([v11 * uz, -v10 * uz, v10 * uy - v11 * ux, -v10, -v11, zero], axis=1),
            np.stack(
                [
                    v21 * uz - v22 * uy,
                    v22 * ux - v20 * uz,
                    v20 * uy - v21 * ux,
                    -v20,
                    -v21,
                    -v22,
                ],
                axis=1,
            ),
            np.zeros((n, 6)),
        ],
        axis=1,
    )
    R = M[:, :3, :3]
    J_point = np.zeros((n, 4, 3))
    J_point[:, 0] = v00[:, None] * R[:, :, 0]
    J_point[:, 1] = v10[:, None] * R[:, :, 0] + v11[:, None] * R[:, :, 1]
    J_point[:, 2] = (
        v20[:, None] * R[:, :, 0] + v21[:, None] * R[:, :, 1] + v22[:, None] * R[:, :, 2]
    )
    rhs = np.stack([-a[win], -b[win], -d[win], -extra[win]], axis=1)
    out: list[LinearizedMixture] = []
    lkeys = [ckeys[k] for k in win.tolist()]
    jacobian, container = gtsam.JacobianFactor, gtsam.LinearContainerFactor
    for xkey, lkey, Jx, Jl, r, dec, k in zip(
        xkeys, lkeys, J_pose, J_point, rhs, decouple, k_local, strict=True
    ):
        if dec:
            keys: tuple[int, ...] = (lkey,)
            jf = jacobian(lkey, Jl, r, _UNIT4)
        else:
            keys = (xkey, lkey)
            jf = jacobian(xkey, Jx, lkey, Jl, r, _UNIT4)
        out.append(LinearizedMixture(container(jf, values) if containers else jf, keys, k))
    return out
