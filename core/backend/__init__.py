"""iSAM2 back-end with max-mixture semantic factors (DESIGN.md §3).

Variables are ``X(t)`` (Pose3, one per frame) and ``L(j)`` (Point3, one per landmark). The
first pose gets a prior, every later pose a ``BetweenFactorPose3`` from the previous one, and
every associated detection one max-mixture semantic factor (:mod:`.factors`). Each
:meth:`Backend.update` submits only what was added, removed or re-linearised since the
previous one: a fresh ``NonlinearFactorGraph`` and ``Values`` per step, removals through
iSAM2's remove-indices argument (STYLE.md "Clean incremental GTSAM updates").

**How semantic factors reach iSAM2.** A ``gtsam.CustomFactor`` evaluated by iSAM2 costs time
proportional to the *whole* estimate on every call: the Python binding copies iSAM2's
``Values`` (all poses and landmarks) into a new Python object for each callback, so its cost
grows with the map while a built-in factor's does not (docs/benchmarks.md, "Measurements
behind the code's choices"). So by default (``linearize_in_python=True``) the back-end
linearises each semantic factor itself, on Python-owned copies of iSAM2's linearisation point,
and gives iSAM2 the result as a ``gtsam.LinearContainerFactor`` (C++: iSAM2 moves its
right-hand side with the variables, first order, without calling Python). The max-mixture
rule "at every linearisation the cheapest component wins" is kept by re-linearising, in every
update, the semantic factors of exactly the variables iSAM2 relinearises in it (read from its
deltas before the update; :meth:`Backend._refresh_relinearized`), at iSAM2's new
linearisation point: the same dynamics as a ``CustomFactor`` in iSAM2 (the same
relinearised variables per update). :meth:`Backend.finalize` re-linearises
everything, so the exported estimate is the batch optimum (to 1e-7 in the tests). The linear
factor involves only the winning component's keys (``[X(t), L(j)]``, or ``[L(j)]`` when
decoupled): a landmark that wins nowhere is simply not in iSAM2 (it cannot make the system
indeterminate) and keeps its last value until it wins somewhere. ``linearize_in_python=False``
puts the ``CustomFactor`` itself in iSAM2 (the reference behaviour, fine for small problems).

**Landmark bookkeeping.** A landmark's value lives in iSAM2 only while some submitted factor
involves it; iSAM2 drops a variable together with its last factor, so a landmark that loses
all of them (its factors removed with another landmark, or it stopped winning) keeps its last
estimate here and is re-inserted when a factor involves it again. A landmark added with no
factor waits the same way (iSAM2 would accept the value, but nothing would constrain it).

**Robustness.** An update that GTSAM finds indeterminate or too poorly conditioned
("Indeterminant linear system detected while working near variable ..."; GTSAM 4.3 spells it
"Indeterminate") never ends the run. A failed ``ISAM2.update`` has already inserted the new
factors (at slots it never reported) and lost part of its Bayes tree, so that object is not
trusted again: the back-end adds a weak prior (``recovery_prior_sigma``, at the variable's
current value) on the variables it diagnoses (:meth:`Backend._diagnose`) and rebuilds iSAM2
from its registry of active factors, at the failed object's linearisation point (valid: it
only moves by relinearisation with the previous, successful delta). Each prior is one
``RecoveryEvent`` and one count of ``recoveries``; the priors stay (they go with their
landmark). A long open trajectory is a real case with GTSAM's default Cholesky
factorisation: an odometry-only chain of 5,000 poses is reported "nearly indeterminate" in
one batch (~3,400 incrementally), and a 2,000-frame corridor with landmarks needed 45
recoveries from frame 754 on. iSAM2 with QR factorisation solved all of these without one,
but QR costs several times as much per update as Cholesky on a revisiting indoor map
(docs/benchmarks.md, "Measurements behind the code's choices"). So the default
``factorization="AUTO"`` factorises with Cholesky and, the first time GTSAM reports an
indeterminate system, rebuilds iSAM2 with QR from the registry (no prior added) and keeps QR
for the rest of the run (``qr_fallbacks`` counts it); weak priors are the next step only if
QR fails too. ``"CHOLESKY"`` and ``"QR"`` fix one factorisation for the whole run.

Modules: :mod:`.backend` (the class and the graph-building calls), :mod:`.registry` (the
factors' registry), :mod:`.incremental` (the iSAM2 update), :mod:`.recovery` (rebuilds and
recovery), :mod:`.solve` (the converged solve), :mod:`.closure` (loop-closure factors),
:mod:`.estimates` (reading the estimate), :mod:`.recording` (an opt-in record of every GTSAM
call, and its replay alone: the floor of a run's cost).
"""

from __future__ import annotations

from .backend import Backend
from .registry import BackendError, RecoveryEvent, SemanticSpec

__all__ = ["Backend", "BackendError", "RecoveryEvent", "SemanticSpec"]
