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

Modules: :mod:`.mixture` (the factor, its costs and per-factor linearisation),
:mod:`.detections` (the back-end's detection factors and their vectorised linearisation).
"""

from __future__ import annotations

from .detections import (
    DetectionFactor,
    DetectionTable,
    detection_table,
    linearize_detections,
    linearize_table,
    table_costs,
)
from .mixture import (
    FactorError,
    LinearizedMixture,
    MaxMixtureFactor,
    MixtureComponent,
    component_constant,
    max_mixture_factor,
    mixture_costs,
    semantic_components,
    whitening,
)

__all__ = [
    "DetectionFactor",
    "DetectionTable",
    "FactorError",
    "LinearizedMixture",
    "MaxMixtureFactor",
    "MixtureComponent",
    "component_constant",
    "detection_table",
    "linearize_detections",
    "linearize_table",
    "max_mixture_factor",
    "mixture_costs",
    "semantic_components",
    "table_costs",
    "whitening",
]
