"""The service's job runner (``docs/service.md``): runs started over HTTP, each in
its own worker process, at most ``max_runs`` at once, the rest queued in order.

A run's state is ``queued`` -> ``running`` -> ``done`` | ``failed`` | ``cancelled``. The worker
(:func:`worker_main`, a fresh interpreter: ``spawn``) builds the configuration, opens the data
set and calls :func:`bpda_slam.app.run.run` exactly as ``bpda-slam run`` does, with a progress
sink that reports over a pipe, and writes its run log to a hidden file in the logs directory;
the log gets its name (``<data set>-<strategy>-<id>.mcap``) only when the run is done. A
failed or cancelled run's partial log is deleted; its state and error stay readable.

Whatever a worker does (raise, crash, get killed), the server only sees a closed pipe and an
exit code: the run is marked ``failed`` with the error it reported, or with the exit code.
Cancelling sets the worker's stop flag, which the pipeline checks before every frame; a worker
that has not stopped ``cancel_grace_s`` later is terminated. Runs live in memory: a restarted
server knows only the logs.
"""

from __future__ import annotations

import contextlib
import enum
import multiprocessing as mp
import os
import re
import secrets
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from .logs import LogStore, LogStoreError, jsonable

PROGRESS_EVERY_S: Final = 0.1
"""A worker reports its progress at most this often (and after its last frame)."""
CANCEL_GRACE_S: Final = 5.0
MAX_KEPT: Final = 1000
"""Finished runs remembered (the oldest are forgotten first)."""


class RunState(enum.Enum):
    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


FINISHED: Final = frozenset({RunState.DONE, RunState.FAILED, RunState.CANCELLED})


class RunNotFound(LookupError):
    """No run has this id."""


class RunFinished(RuntimeError):
    """The run has already finished (it cannot be cancelled)."""


@dataclass(frozen=True)
class RunSpec:
    """What a worker needs: ``source`` is what ``open_dataset`` opens (a data set spec, or the
    path of a log or scenario in the logs directory)."""

    dataset: str
    source: str
    strategy: str
    overrides: dict[str, Any]
    log_path: str


@dataclass
class RunJob:
    id: str
    dataset: str
    strategy: str
    overrides: dict[str, Any]
    log: str
    source: str
    state: RunState = RunState.QUEUED
    created: float = field(default_factory=time.time)
    started: float | None = None
    finished: float | None = None
    done_frames: int = 0
    total_frames: int | None = None
    metrics: dict[str, Any] | None = None
    error: str | None = None
    cancel_requested: bool = False
    process: Any = None
    cancel_event: Any = None
    part: Path | None = None
    warnings: list[str] = field(default_factory=list)

    def status(self) -> dict[str, Any]:
        """The run as the API shows it (``GET /api/runs/{id}``)."""
        total = self.total_frames
        return {
            "id": self.id,
            "state": self.state.value,
            "dataset": self.dataset,
            "strategy": self.strategy,
            "overrides": self.overrides,
            "log": self.log,
            "log_available": self.state is RunState.DONE,
            "cancel_requested": self.cancel_requested,
            "progress": {
                "done": self.done_frames,
                "total": total,
                "fraction": (self.done_frames / total) if total else 0.0,
            },
            "metrics": self.metrics,
            "error": self.error,
            "warnings": list(self.warnings),
            "created": _iso(self.created),
            "started": _iso(self.started),
            "finished": _iso(self.finished),
        }


def _iso(ts: float | None) -> str | None:
    import datetime as dt

    if ts is None:
        return None
    return dt.datetime.fromtimestamp(ts, dt.UTC).isoformat(timespec="milliseconds")


def log_stem(dataset: str, strategy: str, run_id: str) -> str:
    """``sim:office?frames=150`` -> ``sim-office-frames-150-bpda-gmm-<id>`` (a valid name)."""
    base = Path(dataset).stem if dataset.endswith(".mcap") else dataset
    slug = re.sub(r"[^A-Za-z0-9]+", "-", base).strip("-")[:60] or "run"
    return f"{slug}-{strategy}-{run_id}"


# ----------------------------------------------------------------------------- worker process


def worker_main(spec: RunSpec, conn: Any, cancel: Any) -> None:
    """One run, in its own process: messages ``("warning", text)`` (an input cut short or
    damaged), ``("started", total)``, ``("progress", done, total)`` and one of ``("done",
    metrics)``, ``("cancelled",)``, ``("failed", error)``. The run stops, leaving a cut-short
    log, when it is cancelled or when the server that started it is gone (killed): the next
    server recovers that log (:func:`recover_stale_runs`)."""
    server = os.getppid()
    try:
        import warnings

        from bpda_slam.app.run import build_config, run
        from bpda_slam.app.sinks import CallbackSink
        from bpda_slam.core.pipeline import PipelineCancelled
        from bpda_slam.datasets.registry import open_dataset
        from bpda_slam.datasets.status import TruncatedWarning

        warnings.simplefilter("ignore", TruncatedWarning)  # reported as ("warning", ...)
        ds = open_dataset(spec.source)
        status = ds.extra.get("status")
        if status is not None and not status.is_complete:
            conn.send(("warning", f"{Path(spec.source).name}: {status.headline()}"))
        config = build_config(strategy=spec.strategy, overrides=spec.overrides, dataset=ds)
        conn.send(("started", len(ds)))
        last = [0.0]

        def progress(done: int, total: int) -> None:
            now = time.monotonic()
            if done == total or now - last[0] >= PROGRESS_EVERY_S:
                last[0] = now
                conn.send(("progress", done, total))

        try:
            outcome = run(
                ds,
                config,
                [CallbackSink(progress)],
                log=spec.log_path,
                should_stop=lambda: cancel.is_set() or os.getppid() != server,
            )
        except PipelineCancelled:
            conn.send(("cancelled",))
            return
        conn.send(("done", jsonable(outcome.metrics)))
    except BaseException as exc:  # everything is reported; the server decides
        with contextlib.suppress(Exception):
            conn.send(("failed", f"{type(exc).__name__}: {exc}", traceback.format_exc()))
    finally:
        with contextlib.suppress(Exception):
            conn.close()


def recover_stale_runs(store: LogStore) -> list[str]:
    """Publish the run logs an earlier server left half-written (it was killed while runs
    were going): each ``.run-*.part`` that reads as a run log with at least one frame gets
    the name a finished run would have had (:func:`log_stem`, the part's token as its id) and
    is listed as cut short; what cannot be read is left for
    :meth:`LogStore.remove_stale_parts`. Returns the names given."""
    from bpda_slam.datasets.runlog import RunLogError, open_log

    names = []
    for part in sorted(store.root.glob(".run-*.part")):
        token = part.name[len(".run-") : -len(".part")]
        try:
            with open_log(part) as log:
                frames, dataset, strategy = log.num_frames, log.dataset_name, log.strategy
        except (RunLogError, OSError, ValueError):
            continue
        if not frames:
            continue
        name = f"{log_stem(dataset or 'run', strategy or 'run', token)}.mcap"
        with contextlib.suppress(LogStoreError, OSError):
            store.publish(part, name)
            names.append(name)
    return names


# ----------------------------------------------------------------------------- the runner


class RunManager:
    """Queue, start, watch and cancel runs; thread-safe."""

    def __init__(
        self, store: LogStore, max_runs: int = 1, *, cancel_grace_s: float = CANCEL_GRACE_S
    ) -> None:
        if max_runs < 1:
            raise ValueError(f"max_runs must be at least 1, got {max_runs}")
        self.store = store
        self.max_runs = int(max_runs)
        self.cancel_grace_s = float(cancel_grace_s)
        self._ctx = mp.get_context("spawn")
        self._lock = threading.Lock()
        self._jobs: dict[str, RunJob] = {}
        self._queue: deque[str] = deque()
        self._running: set[str] = set()
        self._monitors: list[threading.Thread] = []
        self._closed = False

    # -- public --------------------------------------------------------------------------

    def submit(self, dataset: str, source: str, strategy: str, overrides: dict[str, Any]) -> RunJob:
        """Queue a run (already validated by the caller) and start it when a slot is free."""
        with self._lock:
            if self._closed:
                raise RuntimeError("the run manager is shut down")
            run_id = secrets.token_hex(6)
            while run_id in self._jobs:
                run_id = secrets.token_hex(6)
            name = f"{log_stem(dataset, strategy, run_id)}.mcap"
            job = RunJob(run_id, dataset, strategy, dict(overrides), name, source)
            self._jobs[run_id] = job
            self._queue.append(run_id)
            self._forget_old()
        self._schedule()
        return job

    def get(self, run_id: str) -> dict[str, Any]:
        with self._lock:
            job = self._jobs.get(run_id)
            if job is None:
                raise RunNotFound(f"no run with id {run_id!r}")
            return job.status()

    def list(self) -> list[dict[str, Any]]:
        """Every remembered run, newest first."""
        with self._lock:
            jobs = sorted(self._jobs.values(), key=lambda j: j.created, reverse=True)
            return [j.status() for j in jobs]

    def counts(self) -> dict[str, int]:
        with self._lock:
            out = {s.value: 0 for s in RunState}
            for j in self._jobs.values():
                out[j.state.value] += 1
            return out

    def cancel(self, run_id: str) -> dict[str, Any]:
        """Cancel a queued run at once, or ask a running one to stop (it becomes
        ``cancelled`` when its worker has stopped). Raises :class:`RunFinished` for a run
        that has finished."""
        with self._lock:
            job = self._jobs.get(run_id)
            if job is None:
                raise RunNotFound(f"no run with id {run_id!r}")
            if job.state in FINISHED:
                raise RunFinished(f"run {run_id} has already finished ({job.state.value})")
            if job.state is RunState.QUEUED:
                self._queue.remove(run_id)
                job.state, job.finished = RunState.CANCELLED, time.time()
                job.error = "cancelled before it started"
                return job.status()
            job.cancel_requested = True
            job.cancel_event.set()
            proc = job.process
            status = job.status()
        threading.Thread(
            target=self._enforce_cancel, args=(proc,), name=f"bpda-cancel-{run_id}", daemon=True
        ).start()
        return status

    def wait(self, run_id: str, timeout: float) -> dict[str, Any]:
        """Block until run ``run_id`` has finished or ``timeout`` passed (tests, scripts)."""
        end = time.monotonic() + timeout
        while True:
            status = self.get(run_id)
            if status["state"] in {s.value for s in FINISHED} or time.monotonic() > end:
                return status
            time.sleep(0.05)

    def shutdown(self, timeout: float = 5.0) -> None:
        """Cancel everything queued, stop every worker (terminate after ``timeout``)."""
        with self._lock:
            self._closed = True
            for run_id in list(self._queue):
                job = self._jobs[run_id]
                job.state, job.finished = RunState.CANCELLED, time.time()
                job.error = "the server stopped"
            self._queue.clear()
            running = [self._jobs[r] for r in self._running]
            for job in running:
                job.cancel_requested = True
                job.cancel_event.set()
            monitors = list(self._monitors)
            procs = [job.process for job in running if job.process is not None]
        end = time.monotonic() + timeout
        for proc in procs:
            with contextlib.suppress(ValueError):  # closed: its monitor has released it
                proc.join(max(0.0, end - time.monotonic()))
                if proc.is_alive():
                    proc.terminate()
                    proc.join(2.0)
                if proc.is_alive():
                    proc.kill()
        for t in monitors:
            t.join(12.0)  # a monitor joins its worker (10 s at most) and releases it

    # -- internals -------------------------------------------------------------------------

    def _forget_old(self) -> None:
        finished = [j for j in self._jobs.values() if j.state in FINISHED]
        for j in sorted(finished, key=lambda j: j.created)[: max(0, len(self._jobs) - MAX_KEPT)]:
            del self._jobs[j.id]

    def _schedule(self) -> None:
        with self._lock:
            while not self._closed and self._queue and len(self._running) < self.max_runs:
                job = self._jobs[self._queue.popleft()]
                try:
                    self._start(job)
                except Exception as exc:  # could not even start a process: the run fails
                    job.state, job.finished = RunState.FAILED, time.time()
                    job.error = f"cannot start a worker: {type(exc).__name__}: {exc}"
                    if job.part is not None:
                        with contextlib.suppress(OSError):
                            job.part.unlink()

    def _start(self, job: RunJob) -> None:
        """Start ``job``'s worker (called with the lock held)."""
        fd, part = self.store.new_part(".run-")
        os.close(fd)
        job.part = part
        spec = RunSpec(job.dataset, job.source, job.strategy, job.overrides, str(part))
        parent, child = self._ctx.Pipe(duplex=False)
        job.cancel_event = self._ctx.Event()
        job.process = self._ctx.Process(
            target=worker_main,
            args=(spec, child, job.cancel_event),
            name=f"bpda-run-{job.id}",
            daemon=False,  # its run-log writer is a child process of its own
        )
        job.process.start()
        child.close()
        job.state, job.started = RunState.RUNNING, time.time()
        self._running.add(job.id)
        t = threading.Thread(
            target=self._monitor, args=(job, parent), name=f"bpda-run-{job.id}", daemon=True
        )
        self._monitors = [m for m in self._monitors if m.is_alive()]
        self._monitors.append(t)
        t.start()

    def _monitor(self, job: RunJob, conn: Any) -> None:
        """Read the worker's messages until its pipe closes, then settle the run."""
        outcome: tuple[Any, ...] | None = None
        while True:
            try:
                if not conn.poll(0.5):
                    if not job.process.is_alive() and not conn.poll(0.1):
                        break
                    continue
                msg = conn.recv()
            except (EOFError, OSError):
                break
            if msg[0] == "warning":
                with self._lock:
                    job.warnings.append(str(msg[1]))
            elif msg[0] == "started":
                with self._lock:
                    job.total_frames = int(msg[1])
            elif msg[0] == "progress":
                with self._lock:
                    job.done_frames, job.total_frames = int(msg[1]), int(msg[2])
            else:
                outcome = msg
        with contextlib.suppress(OSError):
            conn.close()
        job.process.join(10.0)
        self._settle(job, outcome)
        self._release(job)
        self._schedule()

    def _release(self, job: RunJob) -> None:
        """Free what a finished run's worker held in this process: the process object (its
        sentinel), and the stop flag (named semaphores, which a server must unlink itself:
        the resource tracker reports the ones left as leaked)."""
        with self._lock:
            proc, job.process = job.process, None
            job.cancel_event = None
        if proc is None:
            return
        if proc.is_alive():  # the pipe closed but the process did not end: it must
            proc.kill()
            proc.join(5.0)
        with contextlib.suppress(ValueError):  # still running after SIGKILL: leave it
            proc.close()

    def _settle(self, job: RunJob, outcome: tuple[Any, ...] | None) -> None:
        state, metrics, error = RunState.FAILED, None, None
        if outcome is not None and outcome[0] == "done":
            try:
                self.store.publish(job.part, job.log)  # type: ignore[arg-type]
                state, metrics = RunState.DONE, outcome[1]
            except (LogStoreError, OSError) as exc:
                error = f"the run finished but its log could not be kept: {exc}"
        elif job.cancel_requested:
            state, error = RunState.CANCELLED, "cancelled while running"
        elif outcome is not None and outcome[0] == "failed":
            error = outcome[1]
            print(f"bpda-slam serve: run {job.id} failed:\n{outcome[2]}", file=sys.stderr)
        else:
            code = job.process.exitcode
            error = f"the worker process ended without a result (exit code {code})"
        if state is not RunState.DONE and job.part is not None:
            with contextlib.suppress(OSError):
                job.part.unlink()
        if error is not None:  # name files as the API does, without the server's directory
            error = error.replace(f"{self.store.root}{os.sep}", "")
        with self._lock:  # finished and out of the running set at once
            job.state, job.metrics, job.error = state, metrics, error
            job.finished = time.time()
            self._running.discard(job.id)

    def _enforce_cancel(self, proc: Any) -> None:
        if proc is None:
            return
        with contextlib.suppress(ValueError):  # closed: its monitor has released it
            proc.join(self.cancel_grace_s)
            if proc.is_alive():
                proc.terminate()
                proc.join(2.0)
            if proc.is_alive():
                proc.kill()
