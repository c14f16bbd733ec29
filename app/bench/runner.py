"""Benchmark runs: what one unit of work is, how it executes, and how a suite's units run
locally or on a Dask cluster (docs/benchmarks.md).

A suite (:mod:`bpda_slam.app.bench.suites`) is a list of :class:`RunSpec`. Each spec is one
unit of work: a run of one strategy on one data set and seed with configuration overrides, or
one of the measurement tasks of the scaling section (:mod:`bpda_slam.app.bench.scaling`). Specs
are executed by :func:`run_all` in this process, in ``jobs`` local worker processes, or on an
existing Dask distributed cluster (``scheduler``); every finished spec is appended to a
JSON-lines journal so that an interrupted suite resumes where it stopped.
:mod:`bpda_slam.app.bench.tables` aggregates the results into tables and
:mod:`bpda_slam.app.bench.report` writes the report.
"""

from __future__ import annotations

import enum
import itertools
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bpda_slam.core.config import Strategy

from .scaling import measure_association_scaling, measure_log_overhead


class BenchError(ValueError):
    """A suite that cannot be planned or executed (unknown suite, bad flag combination)."""


#: (metric key, column header, which value is best) of every comparison/ablation table.
DEFAULT_DATASETS = ("sim:office", "sim:aliased", "sim:noisy-classifier", "sim:clutter")
ALL_STRATEGIES = tuple(s.value for s in Strategy)
ORACLE = Strategy.ORACLE.value
PROFILE_BINS = 48


class TaskKind(enum.Enum):
    """What a :class:`RunSpec` executes."""

    RUN = "run"
    """One strategy on one data set and seed (the comparison, ablation and sensitivity)."""
    LOG_OVERHEAD = "log-overhead"
    """The same run with and without a run log, timed back to back."""
    SCALING = "scaling"
    """Association time per detection against synthetic maps of growing size."""
    SPEED = "speed"
    """A run against its floor, alternated (:mod:`bpda_slam.app.bench.speed`)."""


def _freeze(value: Any) -> Any:
    """Lists (from JSON) to tuples, recursively, so that specs stay hashable."""
    if isinstance(value, list | tuple):
        return tuple(_freeze(v) for v in value)
    return value


@dataclass(frozen=True)
class RunSpec:
    """One unit of work. ``overrides`` are dotted configuration keys (``--set`` syntax) sorted
    by key; ``params`` the parameters of a measurement task; ``timebox_s`` stops a run that
    takes longer (reported as timed out, not failed). ``label`` names the row of a custom
    table; the suites leave it empty so that one run serves every section that needs it."""

    dataset: str
    strategy: str
    seed: int
    overrides: tuple[tuple[str, Any], ...] = ()
    label: str = ""
    kind: TaskKind = TaskKind.RUN
    params: tuple[tuple[str, Any], ...] = ()
    timebox_s: float | None = None

    def describe(self) -> str:
        if self.kind is TaskKind.SCALING:
            return f"scaling ({self.strategy})"
        if self.kind is TaskKind.LOG_OVERHEAD:
            return f"log overhead ({self.strategy} on {self.dataset})"
        if self.kind is TaskKind.SPEED:
            return f"speed against the floor ({self.strategy} on {self.dataset})"
        sets = ", ".join(f"{k}={v}" for k, v in self.overrides)
        head = f"{self.strategy} on {self.dataset} seed {self.seed}"
        return head + (f" [{sets}]" if sets else "")


@dataclass
class RunResult:
    """What one :class:`RunSpec` produced. ``metrics`` are the DESIGN.md §5 metrics of a run
    (or the measurement of a measurement task); ``profile`` the run's per-frame timings binned
    by frame (``frame``: last frame of each bin, ``frontend_ms``/``backend_ms``: bin means)."""

    spec: RunSpec
    metrics: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    wall_s: float = 0.0
    timed_out: bool = False
    profile: dict[str, list[float]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.error is None and not self.timed_out

    @property
    def final(self) -> bool:
        """Whether a resumed suite keeps this result (a failure is retried, a timeout is not)."""
        return self.error is None or self.timed_out


# ---------------------------------------------------------------------------------- one run
def binned_profile(
    frontend_ms: np.ndarray, backend_ms: np.ndarray, bins: int = PROFILE_BINS, min_width: int = 5
) -> dict[str, list[float]]:
    """Per-frame timings in at most ``bins`` log-spaced bins of the frame number, each at least
    ``min_width`` frames wide (for log-axis plots of cost against trajectory length; iSAM2's
    periodic relinearisation makes single frames too noisy to read)."""
    n = len(backend_ms)
    if n == 0:
        return {}
    edges = [0]
    for e in np.round(np.geomspace(min(min_width, n), n, bins)).astype(int):
        if e - edges[-1] >= min_width or (e == n and e > edges[-1]):
            edges.append(int(e))
    if edges[-1] != n:
        edges[-1] = n
    out: dict[str, list[float]] = {"frame": [], "frontend_ms": [], "backend_ms": []}
    for lo, hi in itertools.pairwise(edges):
        out["frame"].append(float(hi))
        out["frontend_ms"].append(float(np.mean(frontend_ms[lo:hi])))
        out["backend_ms"].append(float(np.mean(backend_ms[lo:hi])))
    return out


def scope_ground_truth(dataset: Any, min_detections: int) -> Any:
    """The data set with its ground-truth landmarks restricted to those with at least
    ``min_detections`` true detections in its frames (the ones any strategy can confirm under
    the confirmation rule of DESIGN.md §2.7). Shortened sequences would otherwise count every
    landmark they never reach as missed. ``extra["gt_landmarks_total"]`` keeps the full count."""
    import dataclasses

    gt = getattr(dataset, "ground_truth_landmarks", None)
    if gt is None or not dataclasses.is_dataclass(dataset):
        return dataset
    log = getattr(getattr(dataset, "frames", None), "log", None)
    if log is not None and hasattr(log, "det_gt"):  # simulated: packed arrays, no Frame objects
        ids = np.asarray(log.det_gt)
        ids = ids[ids >= 0]
    else:
        ids = np.array(
            [d.gt_landmark for f in dataset for d in f.detections if d.gt_landmark is not None],
            dtype=np.int64,
        )
    uniq, counts = np.unique(ids, return_counts=True)
    seen = set(uniq[counts >= min_detections].tolist())
    extra = {**dataset.extra, "gt_landmarks_total": len(gt)}
    return dataclasses.replace(
        dataset, ground_truth_landmarks=tuple(g for g in gt if g.id in seen), extra=extra
    )


def _execute_run(spec: RunSpec) -> RunResult:
    from bpda_slam.app.run import build_config, run
    from bpda_slam.core.pipeline import PipelineCancelled
    from bpda_slam.datasets.registry import open_dataset

    t0 = time.perf_counter()
    ds = open_dataset(spec.dataset, seed=spec.seed)
    cfg = build_config(
        strategy=spec.strategy, overrides=dict(spec.overrides), seed=spec.seed, dataset=ds
    )
    ds = scope_ground_truth(ds, math.ceil(cfg.landmarks.min_observations))
    stop = None
    if spec.timebox_s is not None:
        deadline = time.perf_counter() + spec.timebox_s
        stop = lambda: time.perf_counter() > deadline  # noqa: E731
    try:
        out = run(ds, cfg, should_stop=stop)
    except PipelineCancelled as exc:
        wall = time.perf_counter() - t0
        return RunResult(spec, {}, f"timed out after {spec.timebox_s:g} s ({exc})", wall, True)
    metrics = dict(out.metrics)
    metrics["gt_landmarks_total"] = ds.extra.get("gt_landmarks_total")
    profile = binned_profile(out.summary.frontend_ms, out.summary.backend_ms)
    return RunResult(spec, metrics, None, time.perf_counter() - t0, False, profile)


def execute(spec: RunSpec) -> RunResult:
    """Execute one spec in this process (the unit of work of every executor). A failure is
    reported in the result, never raised, so that one failing run does not end a suite."""
    t0 = time.perf_counter()
    try:
        if spec.kind is TaskKind.SCALING:
            metrics = measure_association_scaling(
                strategy=spec.strategy, seed=spec.seed, **dict(spec.params)
            )
            return RunResult(spec, metrics, None, time.perf_counter() - t0)
        if spec.kind is TaskKind.SPEED:
            from .speed import measure_speed

            metrics = measure_speed(spec.dataset, spec.strategy, spec.seed, **dict(spec.params))
            return RunResult(spec, metrics, None, time.perf_counter() - t0)
        if spec.kind is TaskKind.LOG_OVERHEAD:
            metrics = measure_log_overhead(
                spec.dataset, spec.strategy, spec.seed, **dict(spec.params)
            )
            return RunResult(spec, metrics, None, time.perf_counter() - t0)
        return _execute_run(spec)
    except Exception as exc:  # a failing run is reported, never ends the suite
        return RunResult(spec, {}, f"{type(exc).__name__}: {exc}", time.perf_counter() - t0)


# ---------------------------------------------------------------------------- serialisation
def spec_json(s: RunSpec) -> dict[str, Any]:
    return {
        "dataset": s.dataset,
        "strategy": s.strategy,
        "seed": s.seed,
        "overrides": [list(kv) for kv in s.overrides],
        "label": s.label,
        "kind": s.kind.value,
        "params": [list(kv) for kv in s.params],
        "timebox_s": s.timebox_s,
    }


def spec_from_json(d: dict[str, Any]) -> RunSpec:
    return RunSpec(
        dataset=d["dataset"],
        strategy=d["strategy"],
        seed=int(d["seed"]),
        overrides=_freeze(d.get("overrides", ())),
        label=d.get("label", ""),
        kind=TaskKind(d.get("kind", TaskKind.RUN.value)),
        params=_freeze(d.get("params", ())),
        timebox_s=d.get("timebox_s"),
    )


def json_default(o: Any) -> Any:
    """numpy scalars and arrays as plain JSON values (``json.dumps(..., default=...)``)."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, enum.Enum):
        return o.value
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def result_json(r: RunResult) -> dict[str, Any]:
    return {
        **spec_json(r.spec),
        "metrics": r.metrics,
        "error": r.error,
        "wall_s": r.wall_s,
        "timed_out": r.timed_out,
        "profile": r.profile,
    }


def result_from_json(d: dict[str, Any]) -> RunResult:
    return RunResult(
        spec_from_json(d),
        d.get("metrics") or {},
        d.get("error"),
        float(d.get("wall_s", 0.0)),
        bool(d.get("timed_out", False)),
        d.get("profile") or {},
    )


def read_journal(path: Path) -> list[RunResult]:
    """Every result in a journal (a truncated last line, from a killed suite, is skipped)."""
    out: list[RunResult] = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        try:
            out.append(result_from_json(json.loads(line)))
        except (json.JSONDecodeError, KeyError, ValueError, TypeError):
            continue
    return out


# -------------------------------------------------------------------------------- executors
Progress = Callable[[int, int, RunResult], None]


def _unique(specs: Sequence[RunSpec]) -> list[RunSpec]:
    return list(dict.fromkeys(specs))


def run_all(
    specs: Sequence[RunSpec],
    jobs: int = 1,
    progress: Progress | None = None,
    journal: Path | None = None,
    scheduler: str | None = None,
) -> list[RunResult]:
    """Execute every spec once (duplicates run once) and return the results in spec order.

    ``jobs`` > 1 runs them in that many local worker processes; ``scheduler`` (the address of
    a running Dask scheduler, e.g. ``tcp://10.0.0.5:8786``) sends them to that cluster
    instead, whose workers must have ``bpda-slam`` installed. With ``journal``, every finished
    spec is appended to that JSON-lines file at once, and specs already in it (finished or
    timed out) are not repeated: an interrupted suite resumes where it stopped.
    """
    specs = _unique(specs)
    wanted = set(specs)
    results: dict[RunSpec, RunResult] = {}
    if journal is not None and journal.exists():
        for r in read_journal(journal):
            if r.spec in wanted and r.final:
                results[r.spec] = r
        text = journal.read_bytes()
        if text and not text.endswith(b"\n"):  # a killed suite's partial last line
            with journal.open("a", encoding="utf-8") as fh:
                fh.write("\n")
    todo = [s for s in specs if s not in results]

    def finished(r: RunResult) -> None:
        results[r.spec] = r
        if journal is not None:
            with journal.open("a", encoding="utf-8") as fh:
                fh.write(json.dumps(result_json(r), default=json_default) + "\n")
        if progress:
            progress(len(results), len(specs), r)

    if progress and results:
        last = next(reversed(results.values()))
        progress(len(results), len(specs), last)
    if scheduler:
        _run_dask(todo, scheduler, finished)
    elif jobs <= 1:
        for spec in todo:
            finished(execute(spec))
    else:
        import multiprocessing

        # spawn, not fork: the parent runs a progress thread, and gtsam is not fork-safe
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futures = {pool.submit(execute, s): s for s in todo}
            for fut in as_completed(futures):
                finished(_outcome(fut, futures[fut]))
    return [results[s] for s in specs]


def _outcome(fut: Any, spec: RunSpec) -> RunResult:
    """The result of a future, or a failed result when the worker itself died."""
    try:
        return fut.result()
    except Exception as exc:
        return RunResult(spec, {}, f"worker failed: {type(exc).__name__}: {exc}")


def _run_dask(
    specs: Sequence[RunSpec], address: str, finished: Callable[[RunResult], None]
) -> None:
    """Send every spec to the Dask cluster at ``address`` as one task and collect results as
    they complete (``dask.distributed`` does the scheduling, retries and data transfer)."""
    try:
        from dask.distributed import Client
        from dask.distributed import as_completed as dask_completed
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise BenchError("--scheduler needs dask.distributed (pip install distributed)") from exc
    if not specs:
        return
    with Client(address) as client:
        futures = client.map(execute, list(specs), pure=False)
        by_key = {f.key: s for f, s in zip(futures, specs, strict=True)}
        for fut in dask_completed(futures):
            finished(_outcome(fut, by_key[fut.key]))


class RichProgress:
    """A rich progress bar over the runs of a suite (on stderr; plain lines when stderr is not a
    terminal, so that logs of a long suite still show progress)."""

    def __init__(self, title: str, enabled: bool = True) -> None:
        self.title = title
        self.enabled = enabled
        self._progress: Any = None
        self._task: Any = None
        self._tty = sys.stderr.isatty()

    def __enter__(self) -> RichProgress:
        if self.enabled and self._tty:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._progress = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                TextColumn("{task.fields[last]}"),
                console=Console(stderr=True),
            )
            self._progress.start()
            self._task = self._progress.add_task(self.title, total=None, last="")
        return self

    def __call__(self, done: int, total: int, r: RunResult) -> None:
        if not self.enabled:
            return
        state = "timed out" if r.timed_out else "failed" if r.error else f"{r.wall_s:.1f} s"
        if self._progress is not None:
            self._progress.update(
                self._task, completed=done, total=total, last=f"{r.spec.describe()}: {state}"
            )
        else:
            msg = f"[{done}/{total}] {r.spec.describe()}: {r.error or state}"
            print(msg, file=sys.stderr, flush=True)

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
