"""The max-mixture semantic factor itself (:mod:`.`; DESIGN.md §3): its components, costs,
whitening, the ``CustomFactor`` and the per-factor linearisation."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

_LOG_2PI = math.log(2.0 * math.pi)
_UNIT4 = gtsam.noiseModel.Unit.Create(4)
_ZEROS_4x6 = np.zeros((4, 6))  # copied by pybind on assignment into the JacobianVector
_ZEROS_4x3 = np.zeros((4, 3))
_LOWER = ((0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2))  # W[i, j] entries of a 3x3 lower


class FactorError(ValueError):
    """A semantic factor was given malformed components (shape, weight or covariance)."""


class MixtureComponent(NamedTuple):
    """One hypothesis of a max-mixture factor: landmark id, weight ``w_k``, covariance ``R_k``."""

    landmark: int
    weight: float
    covariance: np.ndarray


def _checked_rows(k: int, landmark: int, covariance: np.ndarray) -> tuple[np.ndarray, list]:
    """``covariance`` as a float array and its rows as lists, checked finite, 3x3 and
    symmetric (plain-float checks: numpy's per-call overhead dominates at this size)."""
    R = np.asarray(covariance, dtype=float)
    rows = R.tolist() if R.shape == (3, 3) else None
    if rows is None or not all(map(math.isfinite, rows[0] + rows[1] + rows[2])):
        raise FactorError(f"component {k} (landmark {landmark}): covariance must be finite 3x3")
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = rows
    tol = 1e-9 * max(1.0, abs(a00), abs(a11), abs(a22))
    if abs(a01 - a10) > tol or abs(a02 - a20) > tol or abs(a12 - a21) > tol:
        raise FactorError(f"component {k} (landmark {landmark}): covariance is not symmetric")
    return R, rows


def _checked_measurement(
    frame: int, z: np.ndarray, num_components: int
) -> tuple[np.ndarray, tuple[float, ...]]:
    """``z`` as a float array and a tuple, checked finite and (3,); at least one component."""
    z = np.asarray(z, dtype=float)
    z_tuple = tuple(z.tolist()) if z.shape == (3,) else ()
    if not z_tuple or not all(map(math.isfinite, z_tuple)):
        raise FactorError(f"frame {frame}: measurement z must be a finite (3,) vector")
    if not num_components:
        raise FactorError(f"frame {frame}: a max-mixture factor needs at least one component")
    return z, z_tuple


def _check_component(k: int, comp: MixtureComponent) -> tuple[int, float, np.ndarray]:
    landmark, weight, covariance = comp
    w = float(weight)
    if not (math.isfinite(w) and w > 0.0):
        raise FactorError(f"component {k} (landmark {landmark}): weight must be > 0, got {w}")
    R, _ = _checked_rows(k, landmark, covariance)
    return int(landmark), w, R


def _cholesky3(
    covariance: np.ndarray | list,
) -> tuple[float, float, float, float, float, float]:
    """Lower Cholesky factor of a symmetric 3x3 matrix (an array or its rows as lists),
    entries ``(l00, l10, l11, l20, l21, l22)``, in closed form (LAPACK's per-call overhead
    dominates at this size)."""
    rows = covariance if isinstance(covariance, list) else np.asarray(covariance, float).tolist()
    (a00, _, _), (a10, a11, _), (a20, a21, a22) = rows
    tiny = 1e-300
    if not a00 > tiny:
        raise FactorError("covariance is not positive definite")
    l00 = math.sqrt(a00)
    l10, l20 = a10 / l00, a20 / l00
    p11 = a11 - l10 * l10
    if not p11 > 1e-14 * a11:
        raise FactorError("covariance is not positive definite")
    l11 = math.sqrt(p11)
    l21 = (a21 - l20 * l10) / l11
    p22 = a22 - l20 * l20 - l21 * l21
    if not p22 > 1e-14 * a22:
        raise FactorError("covariance is not positive definite")
    return l00, l10, l11, l20, l21, math.sqrt(p22)


def _whitened(frame: int, rows: list) -> tuple[tuple[float, ...], float]:
    """``(w00, w10, w11, w20, w21, w22)`` of ``W = C^-1`` (``R = C C^T``, :func:`whitening`)
    and ``0.5 log det(2 pi R)``, of a covariance given by its rows."""
    try:
        l00, l10, l11, l20, l21, l22 = _cholesky3(rows)
    except FactorError as exc:
        raise FactorError(f"frame {frame}: {exc}") from exc
    w00, w11, w22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    w10 = -l10 * w00 / l11
    w21 = -l21 * w11 / l22
    w20 = -(l20 * w00 + l21 * w10) / l22
    return (w00, w10, w11, w20, w21, w22), 1.5 * _LOG_2PI + math.log(l00 * l11 * l22)


def whitening(covariance: np.ndarray) -> np.ndarray:
    """``W`` with ``W^T W = covariance^-1`` (3x3): the inverse of the lower Cholesky factor
    ``C`` (``R = C C^T`` gives ``R^-1 = C^-T C^-1``), exactly lower triangular."""
    l00, l10, l11, l20, l21, l22 = _cholesky3(covariance)
    w00, w11, w22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    w10 = -l10 * w00 / l11
    w21 = -l21 * w11 / l22
    w20 = -(l20 * w00 + l21 * w10) / l22
    return np.array(((w00, 0.0, 0.0), (w10, w11, 0.0), (w20, w21, w22)))


def component_constant(weight: float, covariance: np.ndarray) -> float:
    """``c_k = -log w_k + 0.5 log det(2 pi R_k)`` (DESIGN.md §3), the cost at zero residual."""
    l00, _, l11, _, _, l22 = _cholesky3(covariance)
    half_logdet = 1.5 * _LOG_2PI + math.log(l00) + math.log(l11) + math.log(l22)
    return -math.log(weight) + half_logdet


def _as_pose(T_world_body: gtsam.Pose3 | np.ndarray) -> gtsam.Pose3:
    if isinstance(T_world_body, gtsam.Pose3):
        return T_world_body
    return gtsam.Pose3(np.asarray(T_world_body, dtype=float))


def mixture_costs(
    T_world_body: gtsam.Pose3 | np.ndarray,
    landmark_points: Mapping[int, np.ndarray],
    z: np.ndarray,
    components: Sequence[MixtureComponent | tuple[int, float, np.ndarray]],
) -> np.ndarray:
    """Per-component negative log-likelihood ``-log(w_k N(z; h(x, l_k), R_k))``, shape (K,).

    A plain reference implementation of DESIGN.md §3 (no whitening tricks, no factor state):
    ``h = R_wb^T (l - t_wb)``, ``0.5 e^T R_k^-1 e + c_k``. ``landmark_points`` maps landmark id
    to its world position (3,). The factor's winner is ``argmin`` of this.
    """
    M = _as_pose(T_world_body).matrix()
    R_wb, t_wb = M[:3, :3], M[:3, 3]
    z = np.asarray(z, dtype=float)
    out = np.empty(len(components))
    for k, comp in enumerate(components):
        landmark, w, R = _check_component(k, MixtureComponent(*comp))
        e = R_wb.T @ (np.asarray(landmark_points[landmark], dtype=float) - t_wb) - z
        out[k] = 0.5 * float(e @ np.linalg.solve(R, e)) + component_constant(w, R)
    return out


def semantic_components(
    candidates: Sequence[tuple[int, float]],
    R: np.ndarray,
    null_weight: float,
    null_sigma_scale: float,
    null_weight_floor: float,
) -> list[MixtureComponent]:
    """The components the estimator hands to a semantic factor (DESIGN.md §3).

    ``candidates`` are ``(landmark id, weight)``, dominant first; each gets the detection
    covariance ``R``. A null component follows on the dominant landmark with covariance
    ``R * null_sigma_scale**2`` and weight ``max(null_weight, null_weight_floor)``.
    """
    if not candidates:
        raise FactorError("a semantic factor needs at least one candidate landmark")
    R = np.asarray(R, dtype=float)
    comps = [MixtureComponent(int(j), float(w), R) for j, w in candidates]
    comps.append(
        MixtureComponent(
            int(candidates[0][0]),
            max(float(null_weight), float(null_weight_floor)),
            R * float(null_sigma_scale) ** 2,
        )
    )
    return comps


class MaxMixtureFactor:
    """State and error function of one max-mixture semantic factor (DESIGN.md §3).

    ``keys`` are ``[X(frame), L(j_1), ..., L(j_m)]`` with the distinct landmarks in order of
    first appearance (dominant first). Build the GTSAM factor with :meth:`to_gtsam`; the
    object holds only precomputed arrays (``W_k``, ``c_k``, the extra-row constants), never the
    ``CustomFactor`` itself (that would be a reference cycle through C++ that Python cannot
    collect).
    """

    __slots__ = (
        "_decouple",
        "_extra",
        "_lkeys",
        "_scalars",
        "_xkey",
        "_z",
        "_z_tuple",
        "c",
        "components",
        "frame",
        "keys",
        "landmarks",
    )

    def __init__(
        self,
        frame: int,
        z: np.ndarray,
        components: Sequence[MixtureComponent | tuple[int, float, np.ndarray]],
        decouple_pose: bool = False,
    ) -> None:
        z, z_tuple = _checked_measurement(frame, z, len(components))
        # Components usually share one covariance object (every candidate gets the detection's
        # R): check and factorise each distinct object once.
        # (the entry keeps R itself alive, so its id cannot be reused within this loop)
        factored: dict[int, tuple[np.ndarray, tuple[float, ...], float, object]] = {}
        comps: list[MixtureComponent] = []
        landmarks: list[int] = []
        scalars: list[tuple] = []
        c_list: list[float] = []
        for k, comp in enumerate(components):
            j, w, R = comp
            entry = factored.get(id(R))
            if entry is None:
                Rm, rows = _checked_rows(k, j, R)
                entry = (Rm, *_whitened(frame, rows), R)
                factored[id(R)] = entry
            Rm, wl, half_logdet, _ = entry
            w = float(w)
            if not (math.isfinite(w) and w > 0.0):
                raise FactorError(f"component {k} (landmark {j}): weight must be > 0, got {w}")
            j = int(j)
            if j not in landmarks:
                landmarks.append(j)
            c_k = -math.log(w) + half_logdet
            comps.append(MixtureComponent(j, w, Rm))
            scalars.append((landmarks.index(j), *wl, c_k))
            c_list.append(c_k)
        c = np.array(c_list)
        c_min = min(c_list)
        self.frame = int(frame)
        self.components = tuple(comps)
        self.landmarks = tuple(landmarks)
        self.c = c
        self._z = z
        self._z_tuple = z_tuple
        self._extra = tuple(math.sqrt(2.0 * (ck - c_min)) for ck in c_list)
        self._scalars = tuple(scalars)
        self._decouple = bool(decouple_pose)
        self._xkey = X(self.frame)
        self._lkeys = tuple(L(j) for j in landmarks)
        self.keys = [self._xkey, *self._lkeys]

    @property
    def decouple_pose(self) -> bool:
        return self._decouple

    @property
    def z(self) -> np.ndarray:
        return self._z

    def to_gtsam(self) -> gtsam.CustomFactor:
        """A new ``gtsam.CustomFactor`` (unit noise, dimension 4) evaluating this factor."""
        return gtsam.CustomFactor(_UNIT4, self.keys, self.error_function)

    def _evaluate(self, values: gtsam.Values) -> tuple[int, tuple, list[tuple], list[float], list]:
        """Winner ``k``, its whitened residual ``W_k e_k``, body-frame landmark points ``q``,
        the cost of every component and the pose's matrix rows.

        Scalar Python arithmetic on 3-vectors: at these sizes numpy's per-call overhead costs
        more than the arithmetic. ``W_k`` is lower triangular.
        """
        rows = values.atPose3(self._xkey).matrix().tolist()
        r00, r01, r02, t0 = rows[0]
        r10, r11, r12, t1 = rows[1]
        r20, r21, r22, t2 = rows[2]
        qs = []
        for key in self._lkeys:
            px, py, pz = values.atPoint3(key).tolist()
            dx, dy, dz = px - t0, py - t1, pz - t2
            # q = R_wb^T (p - t_wb) = x.transformTo(p)
            qs.append(
                (
                    r00 * dx + r10 * dy + r20 * dz,
                    r01 * dx + r11 * dy + r21 * dz,
                    r02 * dx + r12 * dy + r22 * dz,
                )
            )
        z0, z1, z2 = self._z_tuple
        costs = []
        best = math.inf
        k_best = 0
        r_best = (0.0, 0.0, 0.0)
        for k, (s, w00, w10, w11, w20, w21, w22, c) in enumerate(self._scalars):
            qx, qy, qz = qs[s]
            e0, e1, e2 = qx - z0, qy - z1, qz - z2
            a = w00 * e0
            b = w10 * e0 + w11 * e1
            d = w20 * e0 + w21 * e1 + w22 * e2
            cost = 0.5 * (a * a + b * b + d * d) + c
            costs.append(cost)
            if cost < best:
                best, k_best, r_best = cost, k, (a, b, d)
        return k_best, r_best, qs, costs, rows

    def costs(self, values: gtsam.Values) -> np.ndarray:
        """``0.5*||e_k||^2_{R_k} + c_k`` for every component at ``values``, shape (K,)."""
        return np.array(self._evaluate(values)[3])

    def winner(self, values: gtsam.Values) -> int:
        """Index of the component that wins at ``values`` (smallest cost; first on ties)."""
        return self._evaluate(values)[0]

    def _jacobians(
        self, k: int, qs: list[tuple], rows: list
    ) -> tuple[np.ndarray | None, np.ndarray]:
        """Whitened Jacobians of component ``k``: ``W_k [skew(q), -I]`` for the pose (GTSAM's
        (rot, trans) tangent order; ``None`` when decoupled) and ``W_k R_wb^T`` for its
        landmark, each with the zero fourth row."""
        s, w00, w10, w11, w20, w21, w22, _ = self._scalars[k]
        J_pose = None
        if not self._decouple:
            qx, qy, qz = qs[s]
            J_pose = np.array(
                (
                    (0.0, -w00 * qz, w00 * qy, -w00, 0.0, 0.0),
                    (w11 * qz, -w10 * qz, w10 * qy - w11 * qx, -w10, -w11, 0.0),
                    (
                        w21 * qz - w22 * qy,
                        w22 * qx - w20 * qz,
                        w20 * qy - w21 * qx,
                        -w20,
                        -w21,
                        -w22,
                    ),
                    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                )
            )
        (r00, r01, r02, _), (r10, r11, r12, _), (r20, r21, r22, _) = rows[:3]
        J_point = np.array(
            (
                (w00 * r00, w00 * r10, w00 * r20),
                (w10 * r00 + w11 * r01, w10 * r10 + w11 * r11, w10 * r20 + w11 * r21),
                (
                    w20 * r00 + w21 * r01 + w22 * r02,
                    w20 * r10 + w21 * r11 + w22 * r12,
                    w20 * r20 + w21 * r21 + w22 * r22,
                ),
                (0.0, 0.0, 0.0),
            )
        )
        return J_pose, J_point

    def error_function(
        self, this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None
    ) -> np.ndarray:
        """The ``CustomFactor`` callback: ``[W_k e_k; sqrt(2 (c_k - c_min))]`` of the winner.

        With ``H``: the winner's whitened Jacobians (:meth:`_jacobians`), zero blocks for the
        pose when decoupled and for the landmarks not in the winning component.
        """
        k, (a, b, d), qs, _, rows = self._evaluate(values)
        if H is not None:
            J_pose, J_point = self._jacobians(k, qs, rows)
            H[0] = _ZEROS_4x6 if J_pose is None else J_pose
            s = self._scalars[k][0]
            for i in range(len(self._lkeys)):
                H[1 + i] = J_point if i == s else _ZEROS_4x3
        return np.array((a, b, d, self._extra[k]))

    def linearize(self, values: gtsam.Values) -> LinearizedMixture:
        """The factor linearised at ``values`` (which must hold its keys; may hold others),
        without GTSAM calling back into Python: the winning component ``k``, the keys it involves
        (``[X(t), L(j_k)]``, or ``[L(j_k)]`` when decoupled) and a
        ``gtsam.LinearContainerFactor`` holding its whitened Jacobian factor
        (``A = J``, ``b = -r``, unit noise) and the linearisation point of those keys.

        ``0.5*||A delta - b||^2`` is the first-order model of this factor's error around
        ``values`` with the winner fixed; the back-end re-linearises when variables move.
        """
        k, (a, b, d), qs, _, rows = self._evaluate(values)
        J_pose, J_point = self._jacobians(k, qs, rows)
        rhs = np.array((-a, -b, -d, -self._extra[k]))
        lkey = self._lkeys[self._scalars[k][0]]
        if J_pose is None:
            keys: tuple[int, ...] = (lkey,)
            jf = gtsam.JacobianFactor(lkey, J_point, rhs, _UNIT4)
        else:
            keys = (self._xkey, lkey)
            jf = gtsam.JacobianFactor(self._xkey, J_pose, lkey, J_point, rhs, _UNIT4)
        # the container copies the linearisation point of its own keys only (in C++)
        return LinearizedMixture(gtsam.LinearContainerFactor(jf, values), keys, k)


class LinearizedMixture(NamedTuple):
    """A max-mixture factor linearised at one point (:meth:`MaxMixtureFactor.linearize`)."""

    factor: gtsam.LinearContainerFactor | gtsam.JacobianFactor
    keys: tuple[int, ...]
    winner: int


def max_mixture_factor(
    frame: int,
    z: np.ndarray,
    components: Sequence[MixtureComponent | tuple[int, float, np.ndarray]],
    decouple_pose: bool = False,
) -> tuple[gtsam.CustomFactor, MaxMixtureFactor]:
    """Build the semantic factor of DESIGN.md §3 on ``X(frame)`` and the components' ``L(j)``.

    Returns the ``gtsam.CustomFactor`` and the :class:`MaxMixtureFactor` state it evaluates.
    """
    state = MaxMixtureFactor(frame, z, components, decouple_pose)
    return state.to_gtsam(), state
