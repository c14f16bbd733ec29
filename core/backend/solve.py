"""The back-end's converged solve after the last frame (DESIGN.md §3): Gauss-Newton over the
whole graph outside iSAM2, damped by Levenberg-Marquardt when a step does not lower the cost."""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np

from ..factors import detection_table, linearize_table, table_costs
from .registry import _adopts_final, _is_landmark, _unless_indeterminate

# Levenberg-Marquardt damping of the final solve (Backend._batch_iterations)
_LAMBDA_INITIAL = 1e-3
_LAMBDA_MIN = 1e-6  # a kept damped step lowers lambda; below this plain Gauss-Newton again
_LAMBDA_MAX = 1e8  # no descent up to this: the estimate is a local optimum of the model
_MIN_DIAGONAL = 1e-6  # Marquardt scaling floor for a variable the Hessian barely constrains
_TINY = 1e-300
_UNIT = {d: gtsam.noiseModel.Unit.Create(d) for d in (3, 6)}


class _ConvergedSolveMixin:
    """Iterate the whole graph to convergence (:meth:`finalize`). It works on the state
    :class:`~.backend.Backend` sets up; it is not used on its own."""

    @_adopts_final
    def finalize(self) -> int:
        """Iterate until the estimate changes by less than ``final_tolerance`` (max abs change
        of a rotation entry, a translation or a landmark coordinate) or
        ``final_max_iterations`` (DESIGN.md §3); returns the iterations used. Pending changes
        are submitted first (not counted).

        With python linearisation each iteration linearises every factor at the current
        estimate (each semantic factor choosing its winner there) and solves the whole linear
        system (:meth:`_batch_iterations`): a Gauss-Newton step, kept only if it lowers the
        total cost, else Levenberg-Marquardt damped until it does. The result never costs
        more than the incremental estimate it starts from and is a local optimum of the final
        graph (the batch optimum to 1e-7 in the tests) when the iterations converge. The
        result is what the estimates report; iSAM2 itself is rebuilt at it only if the
        back-end is used again (:meth:`_adopt_final`). An indeterminate system falls back to
        rebuilding iSAM2 at every iteration, which recovers (module docstring). With
        ``CustomFactor`` semantic factors it is plain ``isam.update()`` calls, which stop
        short: iSAM2 never relinearises a variable whose delta is below
        ``relinearize_threshold``, leaving the estimate about ``threshold**2`` (1e-4 at 0.01)
        from the optimum.
        """
        if self._pending or self._pending_remove or self._pose_pending:
            self.update()
        if not self._frames:
            return 0
        if self._stale and not self.linearize_in_python:
            self._relinearize_all()
        if self.linearize_in_python:
            try:
                return self._batch_iterations()
            except RuntimeError as exc:
                _unless_indeterminate(
                    exc, f"final iterations failed after frame {self._last_frame()}"
                )
        prev = self._estimate_arrays()
        for it in range(1, self.final_max_iterations + 1):
            if self.linearize_in_python:
                self._relinearize_all()
            else:  # a rebuild would call every CustomFactor, each call costing O(N) here
                self._submit(refresh=False)
            cur = self._estimate_arrays()
            change = _max_change(prev, cur)
            prev = cur
            if change < self.final_tolerance:
                return it
        return self.final_max_iterations

    def _batch_iterations(self) -> int:
        """A descent solve of the whole graph outside iSAM2 (DESIGN.md §3), started from the
        incremental estimate: per iteration the odometry and prior factors linearised by
        GTSAM, the semantic factors by :func:`.linearize_table` (bare Jacobian factors), one
        multifrontal solve, one retraction: Gauss-Newton, the same linear system as
        rebuilding iSAM2 at every iteration without building an iSAM2.

        A step is kept only when it lowers the total cost (:meth:`_total_cost`: the GTSAM
        factors' ``error`` plus each semantic factor's ``0.5*||e_k||^2 + (c_k - c_min)`` at
        its winning component). Otherwise the same linearisation is solved again with
        Levenberg-Marquardt damping ``lambda * diag(H)`` (Marquardt's scaling, one prior-like
        Jacobian factor per variable), ``lambda`` raised tenfold until the cost goes down
        and lowered tenfold after each kept damped step (back to plain Gauss-Newton below
        ``_LAMBDA_MIN``). So every kept step lowers the cost and the result never costs more
        than the incremental estimate; when plain Gauss-Newton lowers the cost at every step
        the iterations are exactly the former ones. Stops when the estimate changes by less
        than ``final_tolerance``, when the cost falls by less than ``final_cost_tolerance``
        relative to it, when no ``lambda`` up to ``_LAMBDA_MAX`` lowers the cost (a local
        optimum of the linearisation's model) or after ``final_max_iterations``. Sets
        :attr:`final_costs` (the cost before and after each kept step). Raises GTSAM's error
        on an indeterminate undamped first system (nothing is changed)."""
        est = gtsam.Values(self._current_estimate())
        semantic = [e for e in self._entries.values() if e.semantic is not None]
        for entry in semantic:  # held landmarks a component refers to
            self._working_values(est, entry.keys)
        others = gtsam.NonlinearFactorGraph()
        for entry in self._entries.values():
            if entry.semantic is None and entry.factor is not None:
                others.add(entry.factor)
        table = detection_table([e.semantic.factor for e in semantic]) if semantic else None
        rec = self._recording
        if rec is not None:
            rec.batch_start(est, others)
        prev = _arrays(est)
        cost = self._total_cost(others, table, est)
        costs = [cost]
        lam = 0.0
        used = self.final_max_iterations
        for it in range(1, self.final_max_iterations + 1):
            linear = others.linearize(est)
            if table is not None:  # the table does not depend on the estimate: built once
                for lin in linearize_table(table, est, containers=False):
                    linear.add(lin.factor)
            diagonal: dict[int, np.ndarray] | None = None
            accepted = False
            while True:
                if lam > 0.0:
                    if diagonal is None:
                        diagonal = _hessian_diagonal(linear)
                    system = _damped(linear, diagonal, lam)
                else:
                    system = linear
                if rec is not None:
                    rec.batch_trial(it, system)
                candidate = est.retract(system.optimize())
                cur = _arrays(candidate)
                change = _max_change(prev, cur)
                new_cost = self._total_cost(others, table, candidate)
                if new_cost <= cost:
                    accepted = True
                    if rec is not None:
                        rec.batch_kept()
                    if lam > 0.0:
                        lam = 0.0 if lam / 10.0 < _LAMBDA_MIN else lam / 10.0
                    break
                if change < self.final_tolerance:  # a step this small: converged
                    break
                lam = _LAMBDA_INITIAL if lam == 0.0 else 10.0 * lam
                if lam > _LAMBDA_MAX:  # no step lowers the cost: a local optimum
                    break
            if not accepted:
                used = it
                break
            relative = (cost - new_cost) / max(abs(cost), _TINY)
            est, prev, cost = candidate, cur, new_cost
            costs.append(cost)
            if change < self.final_tolerance or relative < self.final_cost_tolerance:
                used = it
                break
        self.final_costs = costs
        self._final = est
        return used

    @staticmethod
    def _total_cost(others: gtsam.NonlinearFactorGraph, table: Any, values: gtsam.Values) -> float:
        """The cost the final solve descends (DESIGN.md §3): ``others.error(values)`` (the
        odometry, prior and recovery factors, ``0.5*||whitened residual||^2`` each) plus
        :func:`.table_costs` of the semantic factors."""
        total = float(others.error(values))
        if table is not None:
            total += float(table_costs(table, values).sum())
        return total

    def _adopt_final(self) -> None:
        """After :meth:`finalize`'s batch iterations, before iSAM2 is used again: rebuild it
        with every factor linearised at the final estimate."""
        if self._final is None:
            return
        self._estimate, self._final = self._final, None
        self._relinearize_all()

    def _estimate_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return _arrays(self._current_estimate())


def _hessian_diagonal(linear: gtsam.GaussianFactorGraph) -> dict[int, np.ndarray]:
    """The diagonal of ``A^T A`` of the whitened linear system, per variable (GTSAM's
    ``hessianDiagonal`` is not in the Python wrapper): the column sums of squares of each
    factor's whitened Jacobian blocks, poses 6 columns, landmarks 3."""
    out: dict[int, np.ndarray] = {}
    for i in range(linear.size()):
        factor = linear.at(i)
        if factor is None:
            continue
        A, _b = factor.jacobian()
        sq = np.einsum("ij,ij->j", A, A)
        col = 0
        keys = factor.keys()
        for key in keys:
            dim = 3 if _is_landmark(key) else 6
            block = sq[col : col + dim]
            col += dim
            prev = out.get(key)
            out[key] = block.copy() if prev is None else prev + block
    return out


def _damped(
    linear: gtsam.GaussianFactorGraph, diagonal: dict[int, np.ndarray], lam: float
) -> gtsam.GaussianFactorGraph:
    """``linear`` with Levenberg-Marquardt damping: one Jacobian factor
    ``sqrt(lam * max(diag(H), _MIN_DIAGONAL)) * dx = 0`` per variable (DESIGN.md §3,
    :meth:`Backend._batch_iterations`)."""
    damped = linear.clone()
    for key, diag in diagonal.items():
        d = np.maximum(diag, _MIN_DIAGONAL)
        A = np.diag(np.sqrt(lam * d))
        damped.add(gtsam.JacobianFactor(key, A, np.zeros(d.size), _UNIT[d.size]))
    return damped


def _arrays(est: gtsam.Values) -> tuple[np.ndarray, np.ndarray]:
    """Every pose (rows of ``extractPose3``) and landmark of ``est``."""
    return gtsam.utilities.extractPose3(est), gtsam.utilities.extractPoint3(est)


def _max_change(prev: tuple[np.ndarray, ...], cur: tuple[np.ndarray, ...]) -> float:
    """Largest absolute change of an entry between two :func:`_arrays` of the same keys."""
    return max(
        (float(np.max(np.abs(a - b))) for a, b in zip(prev, cur, strict=True) if a.size),
        default=0.0,
    )
