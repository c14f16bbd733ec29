"""Live re-runs: the estimator re-run on a run's inputs in worker processes (docs/viewer.md).

The viewer's toggles (tempering, ``backend_mode``, strategy, CRP ``alpha``) define a
configuration; :class:`RerunService` gives the :class:`Variant` for it:

- a finished variant is cached per configuration (the run the viewer opened is one of them);
- otherwise a job goes to a worker process (``multiprocessing``, *spawn* context) that reads
  the inputs itself (``read_scenario`` of the log, or ``open_dataset`` of a spec such as
  ``sim:office``), runs ``bpda_slam.core.pipeline.run_estimator`` (the one run composition)
  and streams the steps back as compact :class:`~bpda_slam.viewer.deltas.StepDelta` batches
  (packed into flat arrays by :func:`~bpda_slam.viewer.deltas.pack_deltas`) into a
  :class:`~bpda_slam.viewer.live_model.LiveRun`, then the metrics (DESIGN.md §5);
- viewers :meth:`~RerunService.acquire` the variant they show and
  :meth:`~RerunService.release` it when they switch: a job nobody is waiting for any more is
  cancelled (the worker checks between frames, and is killed if it does not stop).

:meth:`RerunService.prewarm` (called when the service starts, unless ``prewarm=False``)
starts one worker that loads the inputs, so the first toggle does not pay for the process
start and the imports. Workers run at a lower priority (:data:`WORKER_NICENESS`).
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import multiprocessing as mp
import os
import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from bpda_slam.core.config import Config, Strategy, apply_overrides, load_config
from bpda_slam.core.types import BackendMode

from .deltas import DeltaEncoder, StepDelta, pack_deltas, unpack_deltas
from .live_model import LiveRun
from .views import RunInputs, RunModel, ViewerError

BATCH_SECONDS = 0.1
"""A worker sends its steps at least this often (and at most this late)."""
CANCEL_GRACE_SECONDS = 5.0
"""A worker that has not stopped this long after a cancel is killed (and replaced)."""
PARENT_POLL_SECONDS = 1.0
"""An idle worker checks this often whether the viewer that started it still exists."""
WORKER_NICENESS = 10
"""Workers run this much nicer than the viewer: a re-run is background work, the viewer and
the browser showing it come first. On an idle machine it changes nothing; on two cores it is
what lets the worker start (imports, inputs) while a software-rendered browser draws the
first frame without slowing it (docs/viewer.md, "Performance")."""
DEFAULT_MAX_WORKERS = 2
DEFAULT_MAX_CACHED = 8

STRATEGIES: tuple[str, ...] = tuple(s.value for s in Strategy)
BACKEND_MODES: tuple[str, ...] = tuple(m.value for m in BackendMode)


# ----------------------------------------------------------------------------- toggles


@dataclass(frozen=True)
class Toggles:
    """The configuration switches the viewer offers (DESIGN.md §2.2, §2.5, §3, §4)."""

    tempering: bool
    backend_mode: str
    strategy: str
    alpha: float

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> Toggles:
        cfg = load_config(dict(config))
        return cls(
            tempering=cfg.tempering.enabled,
            backend_mode=cfg.backend.mode.value,
            strategy=cfg.strategy.value,
            alpha=float(cfg.frontend.alpha),
        )

    def apply(self, base: Mapping[str, Any]) -> dict[str, Any]:
        """The resolved configuration ``base`` with these toggles (raises ``ConfigError``)."""
        cfg = apply_overrides(
            load_config(dict(base)),
            {
                "tempering.enabled": bool(self.tempering),
                "backend.mode": self.backend_mode,
                "strategy": self.strategy,
                "frontend.alpha": float(self.alpha),
            },
        )
        return cfg.resolved()

    def describe(self, base: Toggles | None = None) -> str:
        """``bpda-gmm · tempering off · alpha 2`` (only what differs from ``base``)."""
        parts = [self.strategy]
        if base is None or self.tempering != base.tempering:
            parts.append("tempering " + ("on" if self.tempering else "off"))
        if base is None or self.backend_mode != base.backend_mode:
            parts.append(f"{self.backend_mode} back-end")
        if base is None or self.alpha != base.alpha:
            parts.append(f"alpha {self.alpha:g}")
        return " · ".join(parts)


def resolve_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """``config`` validated and resolved (defaults filled in), as written in run logs."""
    return load_config(dict(config)).resolved()


def config_key(config: Mapping[str, Any]) -> str:
    """A short stable key of a resolved configuration (the variant cache's key)."""
    text = json.dumps(resolve_config(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha1(text.encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- variants


class Variant:
    """One configuration's run: ``model`` fills while ``status`` is ``running``.

    ``status`` is one of ``queued``, ``running``, ``finished``, ``failed``, ``cancelled``.
    """

    def __init__(self, key: str, config: dict[str, Any], model: RunModel, status: str) -> None:
        self.key = key
        self.config = config
        self.toggles = Toggles.from_config(config)
        self.model = model
        self.status = status
        self.error: str | None = None
        self.subscribers = 0
        self.job_id = 0
        self.pinned = False
        self.requested_at = time.perf_counter()
        self.done_at: float | None = None

    @property
    def done(self) -> bool:
        return self.status in ("finished", "failed", "cancelled")

    @property
    def progress(self) -> float:
        """Fraction of frames computed (1 when finished)."""
        if self.status == "finished":
            return 1.0
        total = max(self.model.total_frames, 1)
        return min(1.0, self.model.num_frames() / total)

    @property
    def seconds(self) -> float | None:
        """Seconds from the request to the end of the run, when it ended."""
        return None if self.done_at is None else self.done_at - self.requested_at

    def __repr__(self) -> str:
        return f"Variant({self.toggles.describe()}, {self.status}, {self.progress:.0%})"


# ----------------------------------------------------------------------------- worker process


def _load_inputs(source: str) -> Any:
    from bpda_slam.datasets.registry import open_dataset

    return open_dataset(source)


class _StreamSink:
    """Pipeline sink of a worker: batches compact steps onto the result queue."""

    def __init__(self, results: Any, job_id: int) -> None:
        self.results = results
        self.job_id = job_id
        self.encoder = DeltaEncoder()
        self.batch: list[StepDelta] = []
        self.last = time.perf_counter()

    def on_start(self, dataset: Any, config: dict) -> None:
        self.results.put(("start", self.job_id, (len(dataset), tuple(dataset.class_names), config)))

    def on_step(self, result: Any) -> None:
        self.batch.append(self.encoder.encode(result))
        now = time.perf_counter()
        if now - self.last >= BATCH_SECONDS:
            self.flush()
            self.last = now

    def flush(self) -> None:
        if self.batch:
            self.results.put(("steps", self.job_id, pack_deltas(self.batch)))
            self.batch = []

    def on_finish(self, summary: Any) -> None:
        self.flush()


def worker_main(jobs: Any, results: Any, cancel: Any, worker_id: int) -> None:
    """Entry point of a re-run worker process: take ``(job_id, source, config)`` jobs until
    ``None``; ``cancel.value == job_id`` stops a job between frames."""
    with contextlib.suppress(OSError, AttributeError):  # AttributeError: no os.nice here
        os.nice(WORKER_NICENESS)
    from bpda_slam.core.pipeline import PipelineCancelled, run_estimator

    cache: dict[str, Any] = {}
    parent = os.getppid()

    def orphaned() -> bool:  # the viewer was killed (SIGKILL, or a SIGTERM not handled)
        return os.getppid() != parent

    results.put(("ready", -worker_id, None))
    while True:
        try:
            job = jobs.get(timeout=PARENT_POLL_SECONDS)
        except queue.Empty:
            if orphaned():
                return
            continue
        if job is None:
            return
        job_id, source, config = job
        try:
            ds = cache.get(source)
            if ds is None:
                cache.clear()
                ds = cache[source] = _load_inputs(source)
            if config is None:  # a prefetch: only load the inputs
                results.put(("loaded", job_id, len(ds)))
                continue
            cfg = load_config(config)
            sink = _StreamSink(results, job_id)
            outcome = run_estimator(
                ds,
                cfg,
                [sink],
                should_stop=lambda jid=job_id: cancel.value == jid or orphaned(),
            )
            sink.flush()
            metrics = outcome.metrics
            results.put(("done", job_id, json.loads(json.dumps(metrics, default=_jsonable))))
        except PipelineCancelled:
            if orphaned():
                return
            results.put(("cancelled", job_id, None))
        except Exception as exc:
            results.put(("error", job_id, f"{type(exc).__name__}: {exc}"))


def _jsonable(value: Any) -> Any:
    try:
        return float(value)
    except (TypeError, ValueError):
        return str(value)


class _Worker:
    def __init__(self, ctx: Any, results: Any, worker_id: int) -> None:
        self.id = worker_id
        self.jobs = ctx.Queue()
        self.cancel = ctx.Value("q", 0)
        self.process = ctx.Process(
            target=worker_main,
            args=(self.jobs, results, self.cancel, worker_id),
            name=f"bpda-rerun-{worker_id}",
            daemon=True,
        )
        self.process.start()
        self.job: Variant | None = None
        self.cancel_at: float | None = None

    def stop(self, timeout: float = 2.0) -> None:
        if self.process.is_alive():
            with contextlib.suppress(OSError, ValueError):
                self.jobs.put(None)
            self.process.join(timeout)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout)

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join(2.0)


# ----------------------------------------------------------------------------- service


class RerunService:
    """Variants of one run's inputs, computed by worker processes (see the module docstring).

    ``source`` is what a worker opens with ``open_dataset``: the run log's path (it is also
    the run's scenario) or a data set spec. ``base`` is the run already shown (never
    recomputed). ``inputs`` are shared by every variant (detections, ground truth).
    """

    def __init__(
        self,
        source: str,
        base: RunModel,
        inputs: RunInputs,
        *,
        max_workers: int = DEFAULT_MAX_WORKERS,
        max_cached: int = DEFAULT_MAX_CACHED,
        prewarm: bool = True,
    ) -> None:
        self.source = str(source)
        self.inputs = inputs
        self.max_workers = max(1, int(max_workers))
        self.max_cached = max(1, int(max_cached))
        self._ctx = mp.get_context("spawn")
        self._results = self._ctx.Queue()
        self._lock = threading.RLock()
        self._workers: list[_Worker] = []
        self._worker_ids = itertools.count(1)
        self._job_ids = itertools.count(1)
        self._jobs: dict[int, Variant] = {}
        self._pending: list[Variant] = []
        self._variants: OrderedDict[str, Variant] = OrderedDict()
        self._closed = False
        base_config = resolve_config(base.config) if base.config else Config().resolved()
        self.base = Variant(
            config_key(base_config),
            base_config,
            base,
            "finished" if base.finished else "running",
        )
        self.base.pinned = True
        self._variants[self.base.key] = self.base
        self._reader = threading.Thread(target=self._read, name="bpda-rerun-reader", daemon=True)
        self._reader.start()
        if prewarm:
            self.prewarm()

    # -- public ------------------------------------------------------------------------

    def acquire(self, config: Mapping[str, Any]) -> Variant:
        """The variant of ``config`` (cached, running, or started now); the caller holds it
        until :meth:`release`."""
        resolved = resolve_config(config)
        key = config_key(resolved)
        with self._lock:
            if self._closed:
                raise ViewerError("the re-run service is closed")
            v = self._variants.get(key)
            if v is not None and v.status in ("failed", "cancelled"):
                del self._variants[key]
                v = None
            if v is None:
                model = LiveRun(Toggles.from_config(resolved).describe(), self.inputs)
                v = Variant(key, resolved, model, "queued")
                self._variants[key] = v
                self._submit(v)
            else:
                self._variants.move_to_end(key)
            v.subscribers += 1
            self._evict()
            return v

    def release(self, variant: Variant) -> None:
        """Stop holding ``variant``; an unfinished one nobody holds is cancelled."""
        with self._lock:
            variant.subscribers = max(0, variant.subscribers - 1)
            if variant.subscribers == 0 and not variant.done and not variant.pinned:
                self._cancel(variant)

    def prewarm(self) -> None:
        """Start one worker and have it load the inputs, so that the first toggle does not
        pay for the process start and the imports (nothing when a worker exists already)."""
        with self._lock:
            if self._closed or self._workers:
                return
            w = self._spawn()
            w.jobs.put((0, self.source, None))

    def variants(self) -> list[Variant]:
        with self._lock:
            return list(self._variants.values())

    def close(self) -> None:
        """Stop every worker (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            workers = list(self._workers)
            self._workers.clear()
        for w in workers:
            if w.job is not None:
                w.cancel.value = w.job.job_id
        for w in workers:
            w.stop()
        with contextlib.suppress(OSError, ValueError):
            self._results.put(("quit", 0, None))
        self._reader.join(2.0)

    # -- scheduling (under the lock) -----------------------------------------------------

    def _spawn(self) -> _Worker:
        w = _Worker(self._ctx, self._results, next(self._worker_ids))
        self._workers.append(w)
        return w

    def _submit(self, v: Variant) -> None:
        v.job_id = next(self._job_ids)
        self._jobs[v.job_id] = v
        self._pending.append(v)
        self._dispatch()

    def _dispatch(self) -> None:
        while self._pending:
            idle = [w for w in self._workers if w.job is None and w.process.is_alive()]
            if not idle and len(self._workers) < self.max_workers:
                idle = [self._spawn()]
            if not idle:
                return
            v = self._pending.pop(0)
            w = idle[0]
            w.job = v
            v.status = "running"
            w.jobs.put((v.job_id, self.source, v.config))

    def _cancel(self, v: Variant) -> None:
        if v in self._pending:
            self._pending.remove(v)
            self._ended(v, "cancelled")
            return
        for w in self._workers:
            if w.job is v:
                w.cancel.value = v.job_id
                w.cancel_at = time.perf_counter()

    def _ended(self, v: Variant, status: str, error: str | None = None) -> None:
        v.status = status
        v.error = error
        v.done_at = time.perf_counter()
        self._jobs.pop(v.job_id, None)
        if status != "finished":
            if self._variants.get(v.key) is v:
                del self._variants[v.key]
            if isinstance(v.model, LiveRun):
                if error:
                    v.model.fail(error)
                else:
                    v.model.finish()

    def _evict(self) -> None:
        done = [v for v in self._variants.values() if v.done and not v.pinned]
        while len(self._variants) > self.max_cached and done:
            v = done.pop(0)
            if v.subscribers == 0:
                del self._variants[v.key]

    def _free(self, job_id: int) -> None:
        for w in self._workers:
            if w.job is not None and w.job.job_id == job_id:
                w.job = None
                w.cancel_at = None
        self._dispatch()

    # -- result reader -------------------------------------------------------------------

    def _read(self) -> None:
        while True:
            try:
                kind, job_id, payload = self._results.get(timeout=0.5)
            except queue.Empty:
                self._watchdog()
                continue
            except (EOFError, OSError):
                return
            if kind == "quit":
                return
            with self._lock:
                v = self._jobs.get(job_id)
            if v is None:
                continue
            model = v.model
            try:
                if kind == "start" and isinstance(model, LiveRun):
                    total, names, config = payload
                    model.start(config, total, names)
                elif kind == "steps" and isinstance(model, LiveRun):
                    for d in unpack_deltas(payload):
                        model.add_delta(d)
                elif kind == "done":
                    if isinstance(model, LiveRun):
                        model.finish(payload)
                    with self._lock:
                        self._ended(v, "finished")
                        self._free(job_id)
                elif kind in ("cancelled", "error"):
                    with self._lock:
                        self._ended(v, kind if kind == "cancelled" else "failed", payload)
                        self._free(job_id)
            except ViewerError as exc:
                with self._lock:
                    self._ended(v, "failed", str(exc))
            self._watchdog()

    def _watchdog(self) -> None:
        """Kill workers that ignore a cancel or died; fail their jobs."""
        with self._lock:
            if self._closed:
                return
            now = time.perf_counter()
            for w in list(self._workers):
                late = w.cancel_at is not None and now - w.cancel_at > CANCEL_GRACE_SECONDS
                dead = not w.process.is_alive()
                if not (late or dead):
                    continue
                if w.job is not None:
                    self._ended(
                        w.job,
                        "cancelled" if late else "failed",
                        None if late else "the re-run worker process died",
                    )
                w.kill()
                self._workers.remove(w)
            self._dispatch()
