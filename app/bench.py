"""Benchmarks: independent runs of the estimator, executed locally or on a Dask cluster, and
aggregated into mean and standard deviation per group (docs/benchmarks.md).

A suite (``bpda_slam.app.bench_suites``) is a list of :class:`RunSpec`. Each spec is one unit of
work: a run of one strategy on one data set and seed with configuration overrides, or one of the
measurement tasks of the scaling section (``bpda_slam.app.bench_scaling``). Specs are executed
by :func:`run_all` in this process, in ``jobs`` local worker processes, or on an existing Dask
distributed cluster (``scheduler``); every finished spec is appended to a JSON-lines journal so
that an interrupted suite resumes where it stopped. :func:`aggregate_cells` and
:func:`render_table` make the Markdown tables (the best value per column in bold, the oracle
excluded); ``bpda_slam.app.bench_report`` writes the report, ``results.json`` and the plots.
"""

from __future__ import annotations

import enum
import itertools
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from bpda_slam.core.config import Strategy


class BenchError(ValueError):
    """A suite that cannot be planned or executed (unknown suite, bad flag combination)."""


#: (metric key, column header, which value is best) of every comparison/ablation table.
TABLE_METRICS: list[tuple[str, str, Callable[[Iterable[float]], float]]] = [
    ("ate_rmse", "ATE (m)", min),
    ("ate_rmse_aligned", "ATE al. (m)", min),
    ("landmark_f1", "F1", max),
    ("duplicate_landmarks", "dupl.", min),
    ("association_accuracy", "assoc. acc.", max),
    ("ari", "ARI", max),
    ("frames_per_s", "frames/s", max),
]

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
            from bpda_slam.app.bench_scaling import measure_association_scaling

            metrics = measure_association_scaling(
                strategy=spec.strategy, seed=spec.seed, **dict(spec.params)
            )
            return RunResult(spec, metrics, None, time.perf_counter() - t0)
        if spec.kind is TaskKind.LOG_OVERHEAD:
            from bpda_slam.app.bench_scaling import measure_log_overhead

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


# ------------------------------------------------------------------------------ aggregation
def _stats(vals: Sequence[float]) -> tuple[float | None, float | None]:
    """Mean and sample standard deviation (n - 1; 0 for a single value)."""
    if not vals:
        return None, None
    return statistics.fmean(vals), statistics.stdev(vals) if len(vals) > 1 else 0.0


def aggregate_cells(
    cells: Iterable[tuple[str, str, RunResult]],
    metrics: Sequence[str] = tuple(m for m, _, _ in TABLE_METRICS),
) -> dict[tuple[str, str], dict[str, Any]]:
    """Mean and standard deviation of every metric per (group, label); ``cells`` are
    ``(group, label, result)`` (group: the data set; label: the table row). A metric that is
    ``None`` or not finite in a run is left out of that run's contribution."""
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for g, label, r in cells:
        groups.setdefault((g, label), []).append(r)
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for key, rs in groups.items():
        ok = [r for r in rs if r.ok]
        row: dict[str, Any] = {
            "runs": len(rs),
            "ok": len(ok),
            "errors": [r.error for r in rs if r.error and not r.timed_out],
            "timed_out": sum(r.timed_out for r in rs),
            "seeds": sorted({r.spec.seed for r in rs}),
        }
        for m in metrics:
            vals = [
                float(r.metrics[m])
                for r in ok
                if isinstance(r.metrics.get(m), int | float) and math.isfinite(r.metrics[m])
            ]
            row[m], row[m + "_std"] = _stats(vals)
        out[key] = row
    return out


def aggregate(results: Sequence[RunResult]) -> dict[tuple[str, str], dict[str, Any]]:
    """:func:`aggregate_cells` grouped by (data set, label or strategy)."""
    return aggregate_cells((r.spec.dataset, r.spec.label or r.spec.strategy, r) for r in results)


def best_values(
    rows: Sequence[tuple[str, dict[str, Any]]], exclude: Iterable[str] = (ORACLE,)
) -> dict[str, float]:
    """The best mean per metric over the rows whose label is not in ``exclude``."""
    skip = set(exclude)
    best: dict[str, float] = {}
    for m, _, pick in TABLE_METRICS:
        vals = [r[m] for s, r in rows if s not in skip and r.get(m) is not None]
        if vals:
            best[m] = pick(vals)
    return best


def is_best(m: str, v: float, best: float) -> bool:
    """Whether ``v`` equals the best value of metric ``m`` at the precision the tables show
    (differences too small to print are ties)."""
    return _fmt(m, v) == _fmt(m, best)


def _fmt(m: str, v: float) -> str:
    if m == "frames_per_s":
        return f"{v:.0f}" if abs(v) >= 10 else f"{v:.1f}"
    if m == "duplicate_landmarks":
        return f"{v:.2f}"
    return f"{v:.3f}"


def render_table(
    agg: dict[tuple[str, str], dict[str, Any]],
    exclude_from_best: Iterable[str] = (ORACLE,),
    caption: str = "",
    row_header: str = "strategy",
) -> str:
    """A Markdown table per group (data set) of ``agg``; the best value per column over the
    rows not in ``exclude_from_best`` is bold (every row sharing it). ``caption`` goes under
    each table (the command, seeds, machine and date)."""
    exclude = tuple(exclude_from_best)
    lines: list[str] = []
    for d in dict.fromkeys(g for g, _ in agg):
        rows = [(s, agg[(g, s)]) for g, s in agg if g == d]
        best = best_values(rows, exclude)
        lines.append(f"**{d}**\n")
        lines.append(f"| {row_header} | " + " | ".join(h for _, h, _ in TABLE_METRICS) + " |")
        lines.append("|---|" + "---|" * len(TABLE_METRICS))
        for s, r in rows:
            cells = []
            for m, _, _ in TABLE_METRICS:
                v = r.get(m)
                if v is None:
                    cells.append("n/a")
                    continue
                txt = f"{_fmt(m, v)} ± {_fmt(m, r[m + '_std'])}"
                if s not in exclude and m in best and is_best(m, v, best[m]):
                    txt = f"**{txt}**"
                cells.append(txt)
            notes = []
            if r["errors"]:
                notes.append(f"{len(r['errors'])} failed")
            if r["timed_out"]:
                notes.append(f"{r['timed_out']} timed out")
            note = f" ({', '.join(notes)})" if notes else ""
            lines.append(f"| {s}{note} | " + " | ".join(cells) + " |")
        if caption:
            lines.append("")
            lines.append(caption)
        lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- context
def cpu_model() -> str:
    """The CPU model name (``/proc/cpuinfo`` on Linux, ``platform.processor()`` otherwise)."""
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, or an empty string where there are none."""
    if not hasattr(os, "getloadavg"):
        return ""
    return "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def machine_line(load: str | None = None) -> str:
    """CPU model, cores, Python and OS of this machine, and ``load`` (the load average when the
    suite started; now when not given)."""
    load = load_average() if load is None else load
    return (
        f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"{platform.system()} {platform.release()}"
        + (f", load average at start {load}" if load else "")
    )


def git_revision() -> str:
    """The checkout's commit (with ``+dirty`` when the tree has changes), or ``unknown``."""
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "")


def now_utc() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")


def command_line() -> str:
    """The command that is running, as the user would type it."""
    argv = sys.argv[1:] if sys.argv else []
    return "bpda-slam " + " ".join(argv) if argv else "bpda-slam bench"


# ------------------------------------------------------------------------------ entry point
def run_suite(
    suite: Any,
    out: Path,
    jobs: int = 1,
    scheduler: str | None = None,
    progress: bool = True,
    command: str | None = None,
) -> Path:
    """Execute every run of ``suite`` (a :class:`bpda_slam.app.bench_suites.Suite`) and write
    ``out/report.md``, ``out/results.json`` and the plots; ``out/journal.jsonl`` makes an
    interrupted suite resume. ``out/invocations.json`` lists every invocation (date, revision,
    load, wall time, runs executed): the report states the date, revision and load of the one
    that started the suite and the wall time of all of them. Returns the report's path."""
    from .bench_report import make_context, write_report

    if jobs < 1:
        raise BenchError(f"--jobs must be at least 1, got {jobs}")
    out.mkdir(parents=True, exist_ok=True)
    specs = suite.specs()
    journal = out / "journal.jsonl"
    wanted = set(specs)
    resumed = (
        len({r.spec for r in read_journal(journal) if r.final and r.spec in wanted})
        if journal.exists()
        else 0
    )
    history_path = out / "invocations.json"
    history: list[dict[str, Any]] = []
    if journal.exists() and history_path.exists():
        try:
            history = list(json.loads(history_path.read_text(encoding="utf-8")))
        except (json.JSONDecodeError, TypeError):
            history = []
    executor = (
        f"Dask distributed scheduler {scheduler}"
        if scheduler
        else f"{jobs} local worker process{'es' if jobs > 1 else ''}"
    )
    this = {
        "date": now_utc(),
        "revision": git_revision(),
        "load": load_average(),
        "command": command or command_line(),
        "executor": executor,
    }
    t0 = time.perf_counter()
    with RichProgress(f"bench {suite.name}", enabled=progress) as bar:
        results = run_all(specs, jobs, bar, journal=journal, scheduler=scheduler)
    this["wall_s"] = time.perf_counter() - t0
    this["executed"] = len(specs) - resumed
    history.append(this)
    history_path.write_text(json.dumps(history, indent=1), encoding="utf-8")
    first = history[0]  # the date, revision and load of the invocation that started the suite
    summary = executor
    if len(history) > 1:
        summary += (
            f"; {len(history)} invocations since {first['date']} executed "
            + " + ".join(str(h.get("executed", "?")) for h in history)
            + " runs"
        )
    wall = sum(float(h.get("wall_s", 0.0)) for h in history)
    ctx = make_context(first["command"], summary, first["load"], first["revision"], first["date"])
    return write_report(out, suite, results, ctx, wall)


def main_comparison(
    out: Path,
    datasets: Sequence[str],
    strategies: Sequence[str],
    seeds: Sequence[int],
    jobs: int,
    scheduler: str | None = None,
) -> Path:
    """The comparison table of DESIGN.md §4 strategies on the given data sets and seeds (the
    ``custom`` suite; also what docs/results.md is made from)."""
    from .bench_suites import custom_suite

    return run_suite(custom_suite(datasets, strategies, seeds), out, jobs, scheduler)
