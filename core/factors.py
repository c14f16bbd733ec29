"""Max-mixture semantic factor (DESIGN.md §3).

One factor per detection. Its components are the kept candidate landmarks of the association
(each with its posterior weight and the detection covariance ``R``) plus a *null* component:
the same measurement on the dominant landmark with covariance ``R * null_sigma_scale**2`` and
weight ``max(w_new, null_weight_floor)``. Component ``k`` (landmark ``l_k``, weight ``w_k``,
covariance ``R_k``) explains the body-frame detection ``z`` with

    h(x, l_k) = x.transformTo(l_k)                  (Pose3 X(t), Point3 L(j))
    e_k       = h(x, l_k) - z
    cost_k    = 0.5 * ||e_k||^2_{R_k} + c_k,        c_k = -log w_k + 0.5 * log det(2 pi R_k)

i.e. ``cost_k = -log(w_k N(z; h(x, l_k), R_k))``. At every linearisation the component of
smallest cost wins (max-mixture) and the factor returns the 4-vector

    r = [W_k e_k ; sqrt(2 (c_k - c_min))],          W_k^T W_k = R_k^-1,  c_min = min_k c_k

under a unit noise model, so that least squares sees ``0.5*||r||^2 = cost_k - c_min``: the
factor's ``error()`` is the negative log-likelihood of the winning component minus the constant
``c_min`` (which does not depend on the state). Jacobians are whitened the same way; the extra
row has zero Jacobian, and the blocks of landmarks that are not in the winning component are
zero. With ``decouple_pose`` the pose block is zero too (the residual still uses the pose), so
the factor refines landmarks without pulling the trajectory (DESIGN.md §3 "Decoupled back-end").

Two ways to hand it to GTSAM: :meth:`MaxMixtureFactor.to_gtsam` builds the
``gtsam.CustomFactor`` (the reference; also what batch solvers get), and
:meth:`MaxMixtureFactor.linearize` linearises it in Python at given values into a
``gtsam.LinearContainerFactor`` over the winner's keys only (what the back-end gives iSAM2 by
default, see :mod:`.backend` for why). Both produce the same Jacobian factor.

Choices written down here (DESIGN.md is silent on them):
- a component with zero or negative weight is an error, not an infinitely expensive component;
- on a tie the earlier component wins (the dominant landmark is listed first);
- weights are used as given (not renormalised), so removing a component from a factor
  (``Backend.remove_landmark``) leaves the other components' costs unchanged.
"""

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

        Scalar Python arithmetic on 3-vectors: at these sizes it is several times faster than
        numpy's per-call overhead. ``W_k`` is lower triangular.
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


class LinearizedMixture(NamedTuple):
    """A max-mixture factor linearised at one point (:meth:`MaxMixtureFactor.linearize`)."""

    factor: gtsam.LinearContainerFactor | gtsam.JacobianFactor
    keys: tuple[int, ...]
    winner: int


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
