"""A record of the back-end's GTSAM work, and its replay alone: the floor of a run's cost
(docs/benchmarks.md "The floor").

:meth:`Backend.record` hands the back-end a :class:`BackendRecording` before its first
update. From then on every iSAM2 object the back-end creates (the first one, and each rebuild
after a recovery, a QR fallback, :meth:`Backend.rescale_noise`, :meth:`Backend.reinitialize`
or :meth:`Backend.finalize`) is wrapped in a :class:`RecordingISAM2`, which forwards each call
unchanged and appends it to the recording: the iSAM2 settings of each new object, every
``update`` with its new factors, new values, removal indices and constrained keys, and every
``getDelta``, ``calculateEstimate`` (whole or one variable), ``getLinearizationPoint`` and
``marginalCovariance`` call, in order. :meth:`Backend.finalize`'s batch iterations outside
iSAM2 are recorded as a :class:`BatchSolve`: the start values, the graph of GTSAM-built factors
and, per trial step, the linear system solved and whether the step was kept.

:func:`replay` submits the same calls to fresh iSAM2 objects with the same settings (and the
same linear solves and retractions for a batch), with no front-end, no records and no sinks,
and times them. It repeats the run's GTSAM work exactly: the factors and values are the
run's own objects (kept by reference; the back-end builds a fresh graph and ``Values`` per
update and never changes one after submitting it), and GTSAM is deterministic for a given
sequence of calls, so the replay ends at the run's final estimate (tests/test_bench_speed.py
checks it bit for bit).

Recording is off unless asked for: a back-end without a recording creates plain ``gtsam.ISAM2``
objects and pays one ``None`` check per iSAM2 object it creates and per batch solve.
"""

from __future__ import annotations

import contextlib
import enum
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gtsam


class Op(enum.IntEnum):
    """One recorded call (its argument in :attr:`BackendRecording.args`)."""

    NEW = 0  # a fresh iSAM2 object; arg: index into ``settings``
    UPDATE = 1  # arg: index into ``updates``
    DELTA = 2  # getDelta().vector() (the back-end reads the deltas as one array)
    ESTIMATE = 3
    POINT3 = 4  # calculateEstimatePoint3; arg: the key
    POSE3 = 5  # calculateEstimatePose3; arg: the key
    THETA = 6  # getLinearizationPoint
    MARGINAL = 7  # marginalCovariance; arg: the key
    BATCH = 8  # arg: index into ``batches``


@dataclass(frozen=True)
class IsamSettings:
    """The settings of one iSAM2 object (``gtsam.ISAM2Params``, which is neither copyable
    nor picklable in the Python wrapper, and whose relinearisation threshold cannot be read
    back: the back-end states it)."""

    factorization: str
    relinearize_threshold: float
    relinearize_skip: int
    enable_relinearization: bool
    evaluate_nonlinear_error: bool
    cache_linearized_factors: bool
    enable_detailed_results: bool
    enable_partial_relinearization_check: bool
    find_unused_factor_slots: bool

    @classmethod
    def of(cls, params: gtsam.ISAM2Params, relinearize_threshold: float) -> IsamSettings:
        return cls(
            factorization=str(params.getFactorization()),
            relinearize_threshold=float(relinearize_threshold),
            relinearize_skip=int(params.relinearizeSkip),
            enable_relinearization=bool(params.enableRelinearization),
            evaluate_nonlinear_error=bool(params.evaluateNonlinearError),
            cache_linearized_factors=bool(params.cacheLinearizedFactors),
            enable_detailed_results=bool(params.enableDetailedResults),
            enable_partial_relinearization_check=bool(params.enablePartialRelinearizationCheck),
            find_unused_factor_slots=bool(params.findUnusedFactorSlots),
        )

    def params(self) -> gtsam.ISAM2Params:
        p = gtsam.ISAM2Params()
        p.setFactorization(self.factorization)
        p.setRelinearizeThreshold(self.relinearize_threshold)
        p.relinearizeSkip = self.relinearize_skip
        p.enableRelinearization = self.enable_relinearization
        p.evaluateNonlinearError = self.evaluate_nonlinear_error
        p.cacheLinearizedFactors = self.cache_linearized_factors
        p.enableDetailedResults = self.enable_detailed_results
        p.enablePartialRelinearizationCheck = self.enable_partial_relinearization_check
        p.findUnusedFactorSlots = self.find_unused_factor_slots
        return p


@dataclass
class UpdateCall:
    """The arguments of one ``ISAM2.update`` (the run's own objects) and whether it raised."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    remove: list[int]
    constrained: gtsam.KeyGroupMap | None
    raised: bool = False


@dataclass
class BatchSolve:
    """:meth:`Backend.finalize`'s batch iterations (:mod:`.solve`): ``start`` (the values it
    starts from), ``others`` (the GTSAM-built factors, linearised by GTSAM once per iteration)
    and per trial step ``(iteration, linear system, kept)``."""

    start: gtsam.Values
    others: gtsam.NonlinearFactorGraph
    trials: list[tuple[int, gtsam.GaussianFactorGraph, bool]] = field(default_factory=list)


@dataclass
class BackendRecording:
    """The GTSAM calls of one back-end, in order (module docstring). ``ops``/``args`` are the
    sequence (compact arrays: a run makes one call per landmark estimate read); ``seconds``
    and ``calls`` what the recorded run spent in each kind of call. ``listener``, when set,
    is told the seconds of every forwarded call (a profiler that attributes them)."""

    ops: array = field(default_factory=lambda: array("B"))
    args: array = field(default_factory=lambda: array("Q"))
    settings: list[IsamSettings] = field(default_factory=list)
    updates: list[UpdateCall] = field(default_factory=list)
    batches: list[BatchSolve] = field(default_factory=list)
    seconds: dict[Op, float] = field(default_factory=lambda: dict.fromkeys(Op, 0.0))
    calls: dict[Op, int] = field(default_factory=lambda: dict.fromkeys(Op, 0))
    listener: Callable[[float], None] | None = None

    def _push(self, op: Op, arg: int = 0) -> None:
        self.ops.append(op)
        self.args.append(arg)

    def _spent(self, op: Op, seconds: float) -> None:
        self.seconds[op] += seconds
        self.calls[op] += 1
        if self.listener is not None:
            self.listener(seconds)

    def wrap(self, isam: gtsam.ISAM2, settings: IsamSettings) -> RecordingISAM2:
        """Record a fresh iSAM2 object created with ``settings`` and its calls from now on."""
        self._push(Op.NEW, len(self.settings))
        self.settings.append(settings)
        return RecordingISAM2(isam, self)

    # ------------------------------------------------------------ batch solve (solve.py)
    def batch_start(self, start: gtsam.Values, others: gtsam.NonlinearFactorGraph) -> None:
        self._push(Op.BATCH, len(self.batches))
        self.batches.append(BatchSolve(gtsam.Values(start), others))

    def batch_trial(self, iteration: int, system: gtsam.GaussianFactorGraph) -> None:
        self.batches[-1].trials.append((iteration, system, False))

    def batch_kept(self) -> None:
        it, system, _ = self.batches[-1].trials[-1]
        self.batches[-1].trials[-1] = (it, system, True)

    def __len__(self) -> int:
        return len(self.ops)


class RecordingISAM2:
    """A ``gtsam.ISAM2`` that records the calls the back-end makes (module docstring); any
    other attribute is the wrapped object's, unrecorded (inspection in tests)."""

    def __init__(self, isam: gtsam.ISAM2, recording: BackendRecording) -> None:
        self._isam = isam
        self._rec = recording

    def _timed(self, op: Op, fn: Callable[..., Any], *args: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fn(*args)
        finally:
            self._rec._spent(op, time.perf_counter() - t0)

    def update(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: Sequence[int] = (),
        constrained: gtsam.KeyGroupMap | None = None,
    ) -> gtsam.ISAM2Result:
        rec = self._rec
        call = UpdateCall(graph, values, list(remove), constrained)
        rec._push(Op.UPDATE, len(rec.updates))
        rec.updates.append(call)
        try:
            return self._timed(
                Op.UPDATE, self._isam.update, graph, values, call.remove, constrained
            )
        except RuntimeError:
            call.raised = True
            raise

    def getDelta(self) -> gtsam.VectorValues:
        self._rec._push(Op.DELTA)
        return self._timed(Op.DELTA, self._isam.getDelta)

    def calculateEstimate(self) -> gtsam.Values:
        self._rec._push(Op.ESTIMATE)
        return self._timed(Op.ESTIMATE, self._isam.calculateEstimate)

    def calculateEstimatePoint3(self, key: int) -> Any:
        self._rec._push(Op.POINT3, key)
        return self._timed(Op.POINT3, self._isam.calculateEstimatePoint3, key)

    def calculateEstimatePose3(self, key: int) -> gtsam.Pose3:
        self._rec._push(Op.POSE3, key)
        return self._timed(Op.POSE3, self._isam.calculateEstimatePose3, key)

    def getLinearizationPoint(self) -> gtsam.Values:
        self._rec._push(Op.THETA)
        return self._timed(Op.THETA, self._isam.getLinearizationPoint)

    def marginalCovariance(self, key: int) -> Any:
        self._rec._push(Op.MARGINAL, key)
        return self._timed(Op.MARGINAL, self._isam.marginalCovariance, key)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._isam, name)


@dataclass
class ReplayResult:
    """What :func:`replay` measured: the wall time of the whole replay and per kind of call,
    the calls per kind, and the final estimate (the last ``calculateEstimate`` or batch
    solve result, whichever came last) with the last iSAM2 object."""

    total_s: float
    seconds: dict[Op, float]
    calls: dict[Op, int]
    final: gtsam.Values | None
    isam: gtsam.ISAM2 | None


def replay(rec: BackendRecording) -> ReplayResult:
    """Submit ``rec``'s calls to fresh iSAM2 objects (and its batch solves), timed (module
    docstring). A call that raised in the run raises here too and is passed over."""
    seconds = dict.fromkeys(Op, 0.0)
    calls = dict.fromkeys(Op, 0)
    isam: gtsam.ISAM2 | None = None
    final: gtsam.Values | None = None
    clock = time.perf_counter
    start = clock()
    for op_code, arg in zip(rec.ops, rec.args, strict=True):
        op = Op(op_code)
        t0 = clock()
        if op is Op.NEW:
            isam = gtsam.ISAM2(rec.settings[arg].params())
        elif op is Op.UPDATE:
            call = rec.updates[arg]
            try:
                isam.update(call.graph, call.values, call.remove, call.constrained)
            except RuntimeError:
                if not call.raised:
                    raise
        elif op is Op.DELTA:
            # QR reports an indeterminate system here (.incremental)
            with contextlib.suppress(RuntimeError):
                isam.getDelta().vector()
        elif op is Op.ESTIMATE:
            final = isam.calculateEstimate()
        elif op is Op.POINT3:
            isam.calculateEstimatePoint3(arg)
        elif op is Op.POSE3:
            isam.calculateEstimatePose3(arg)
        elif op is Op.THETA:
            isam.getLinearizationPoint()
        elif op is Op.MARGINAL:
            with contextlib.suppress(RuntimeError, IndexError):
                isam.marginalCovariance(arg)
        elif op is Op.BATCH:
            final = _replay_batch(rec.batches[arg])
        seconds[op] += clock() - t0
        calls[op] += 1
    return ReplayResult(clock() - start, seconds, calls, final, isam)


def _replay_batch(batch: BatchSolve) -> gtsam.Values:
    """The GTSAM part of one batch solve (:meth:`Backend._batch_iterations`): per iteration
    the linearisation of ``others``, per trial the solve, the retraction and the cost of
    ``others``; the kept steps' values are the result."""
    est = batch.start
    batch.others.error(est)
    last = None
    for it, system, kept in batch.trials:
        if it != last:
            batch.others.linearize(est)
            last = it
        try:
            candidate = est.retract(system.optimize())
        except RuntimeError:
            return est
        batch.others.error(candidate)
        if kept:
            est = candidate
    return est
