"""A run's time against its floor (docs/benchmarks.md "The floor"): the ``speed`` suite.

**The floor** of a run is what its back-end costs GTSAM alone: the run is recorded
(:meth:`Backend.record`, :mod:`bpda_slam.core.backend.recording`: every iSAM2 update with its
factors, values, removals and settings, every delta and estimate read, every rebuild and the
converged batch solve) and the recording is replayed into fresh iSAM2 objects with no
front-end, no records and no sinks (:func:`~bpda_slam.core.backend.recording.replay`). The
replay ends at the run's final estimate (checked here, per run).

**A run** is what ``bpda-slam run DATASET --log FILE`` does after opening the data set and
before computing metrics: build the estimator and the run-log writer, run the pipeline
(:func:`~bpda_slam.core.pipeline.run_pipeline`, with :func:`long_lived_heap`) and close the
log.

**Where the time goes.** A second, instrumented run of the same data (recorded as well: it is
the one replayed) times the estimator's own calls by wrapping them on the instance (the same
calls in the same order; the run's results are checked to equal the plain run's), each
call's time counted once, in the innermost category that contains it:

- ``set-up``: building the estimator and the run-log writer (which starts its process);
- ``data set``: reading the next frame; ``first pass``: the calibration pass before the run;
- ``gating``: detections to the world frame and the joint gate (``_prepare``, ``_gate_frame``,
  ``_gate``); ``scoring``: the strategy's ``associate`` (the association itself);
- ``landmark update``: the map's closed-form updates, births, flushes and mean updates;
- ``factor construction``: the back-end's ``add_pose``/``add_landmark``/
  ``add_semantic_factor`` and its Python linearisation of semantic factors;
- ``back-end GTSAM``: every iSAM2 call (the calls the floor replays, as timed in the run);
- ``back-end Python``: the rest of the back-end's methods (bookkeeping, estimate reads);
- ``converged solve``: :meth:`Backend.finalize` after the last frame (its batch solve,
  GTSAM's and Python's parts together);
- ``map management``: confirmation, merging, expiry and the existence updates;
  ``loop closure``: the revisit search and the review of closures; ``calibration``: the
  online noise calibration (its fits, the switch of model);
- ``records``: the association records; ``sinks per step``: the run-log writer's
  ``on_step`` (pickling each step to its writer process); ``sinks start/end``: its
  ``on_start`` (which waits for the writer process to start), ``on_finish`` and ``close``
  (which waits for the file to be complete);
- ``other``: everything else (the step's own bookkeeping and what its helpers do inline:
  pose prediction, drift tracks, the comparison of the trajectory after an update, the
  ``StepResult``).

Plain run, instrumented run and replay alternate ``alternations`` times in one process; the
report gives medians (the machine is shared: compare only within one suite run).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

CATEGORIES = (
    "set-up",
    "data set",
    "first pass",
    "gating",
    "scoring",
    "landmark update",
    "factor construction",
    "back-end GTSAM",
    "back-end Python",
    "converged solve",
    "map management",
    "loop closure",
    "calibration",
    "records",
    "sinks per step",
    "sinks start/end",
    "other",
)
"""The split of an instrumented run (module docstring), in the order of the plot's stack."""

FLOOR_PARTS = (
    ("update", ("NEW", "UPDATE")),
    ("getDelta", ("DELTA",)),
    ("estimate", ("ESTIMATE", "THETA", "MARGINAL")),
    ("variable reads", ("POINT3", "POSE3")),
    ("batch solve", ("BATCH",)),
)
"""The floor's parts: (name, recorded call kinds)."""

SPEED_DATASETS = ("sim:office", "sim:clutter", "victoria-park", "kitti00-stereo")
"""The speed suite's data sets (docs/benchmarks.md "The floor")."""
ALTERNATIONS = 3
TARGET_RATIO = 1.5
"""docs/benchmarks.md "The floor": a run should take at most this many times its floor."""


class SplitProfiler:
    """Exclusive wall time per category of wrapped calls: a call's time minus that of the
    wrapped calls it makes, so that every second is counted once, in the innermost category."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = dict.fromkeys(CATEGORIES, 0.0)
        self._children: list[float] = []

    def wrap(self, fn: Callable[..., Any], category: str) -> Callable[..., Any]:
        seconds, children, clock = self.seconds, self._children, time.perf_counter

        def timed(*args: Any, **kwargs: Any) -> Any:
            children.append(0.0)
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = clock() - t0
                seconds[category] += dt - children.pop()
                if children:
                    children[-1] += dt

        return timed

    def nested(self, category: str) -> Callable[[float], None]:
        """A listener for time measured elsewhere (the recording's iSAM2 calls): counted in
        ``category`` and taken out of the wrapped call it happened in."""
        seconds, children = self.seconds, self._children

        def add(dt: float) -> None:
            seconds[category] += dt
            if children:
                children[-1] += dt

        return add

    def patch(self, obj: Any, names: tuple[str, ...], category: str) -> None:
        """Wrap the methods ``names`` of ``obj`` on the instance."""
        for name in names:
            setattr(obj, name, self.wrap(getattr(obj, name), category))

    def frames(self, dataset: Any) -> Iterator[Any]:
        """The data set's frames, the time of reading each counted as ``data set``."""
        it = iter(dataset)
        clock = time.perf_counter
        while True:
            t0 = clock()
            try:
                frame = next(it)
            except StopIteration:
                self.seconds["data set"] += clock() - t0
                return
            self.seconds["data set"] += clock() - t0
            yield frame


def _instrument(est: Any, writer: Any, prof: SplitProfiler) -> None:
    """Wrap the estimator's, back-end's, map's and writer's calls (module docstring)."""
    be = est.backend
    prof.patch(est, ("calibrate",), "first pass")
    prof.patch(est, ("_prepare", "_gate_frame", "_gate"), "gating")
    prof.patch(est.strategy, ("associate",), "scoring")
    prof.patch(est.map, ("update", "birth", "flush", "set_means"), "landmark update")
    prof.patch(
        be,
        (
            "add_pose",
            "add_landmark",
            "add_semantic_factor",
            "_linearize_pending",
            "_refresh_relinearized",
            "_relinearized_keys",
            "_relinearize_all",
        ),
        "factor construction",
    )
    prof.patch(
        be,
        (
            "update",
            "pose",
            "landmarks",
            "trajectory",
            "remove_landmark",
            "merge_landmark",
            "rescale_noise",
            "reinitialize",
            "add_identity",
            "remove_factor",
        ),
        "back-end Python",
    )
    prof.patch(be, ("finalize",), "converged solve")
    prof.patch(est, ("_confirm", "_merge", "_expire", "_existence_changes"), "map management")
    prof.patch(est, ("_revisit", "_review_closures"), "loop closure")
    prof.patch(est, ("_calibrate_online", "_fit", "_switch"), "calibration")
    prof.patch(est, ("_record",), "records")
    prof.patch(writer, ("on_step",), "sinks per step")
    prof.patch(writer, ("on_start", "on_finish", "close"), "sinks start/end")


def timed_run(dataset: Any, config: Any, log: Path, instrumented: bool) -> dict[str, Any]:
    """One run (module docstring) into the run log ``log``; ``instrumented``: recorded, with
    the split. Returns the wall and CPU seconds, the final trajectory and landmarks, and for
    an instrumented run the split, the recording and the back-end."""
    from bpda_slam.core.backend.recording import BackendRecording
    from bpda_slam.core.estimator import Estimator
    from bpda_slam.core.pipeline import _first_pass, long_lived_heap, run_pipeline
    from bpda_slam.datasets.runlog import RunLogWriter

    out: dict[str, Any] = {}
    k0 = _children_cpu()
    c0, t0 = time.process_time(), time.perf_counter()
    est = Estimator(config, dataset.class_names, dataset.sensor)
    writer = RunLogWriter(log)
    setup_s = time.perf_counter() - t0
    try:
        with long_lived_heap():
            if instrumented:
                prof = SplitProfiler()
                rec = BackendRecording(listener=prof.nested("back-end GTSAM"))
                est.backend.record(rec)
                _instrument(est, writer, prof)
                _first_pass(dataset, est, None)  # what run_pipeline does without ``frames``
                summary = run_pipeline(dataset, est, [writer], frames=prof.frames(dataset))
            else:
                summary = run_pipeline(dataset, est, [writer])
    finally:
        writer.close()
    out["wall_s"] = time.perf_counter() - t0
    out["cpu_s"] = time.process_time() - c0
    out["writer_cpu_s"] = _children_cpu() - k0
    out["trajectory"] = summary.trajectory
    out["landmarks"] = np.array([lm.mean for lm in summary.landmarks]).reshape(-1, 3)
    if instrumented:
        split = dict(prof.seconds)
        split["set-up"] = setup_s
        split["other"] = max(0.0, out["wall_s"] - sum(split.values()))
        out["split_s"] = split
        out["recording"] = rec
        out["backend"] = est.backend
    return out


def _children_cpu() -> float:
    """CPU seconds of this process's finished child processes (the run-log writer's, once
    ``close`` has waited for it)."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _final_difference(backend: Any, final: Any) -> float:
    """Largest absolute difference between the back-end's final estimate (poses as rows of
    ``extractPose3``, landmarks) and ``final`` (a replay's); inf when they hold other keys."""
    import gtsam

    if final is None:
        return float("inf")
    mine = backend._current_estimate()
    out = 0.0
    for extract in (gtsam.utilities.extractPose3, gtsam.utilities.extractPoint3):
        a, b = extract(mine), extract(final)
        if a.shape != b.shape:
            return float("inf")
        if a.size:
            out = max(out, float(np.max(np.abs(a - b))))
    return out


def floor_parts(seconds: dict[Any, float]) -> dict[str, float]:
    """A replay's (or recording's) seconds per call kind grouped into :data:`FLOOR_PARTS`."""
    by_name = {getattr(k, "name", str(k)): v for k, v in seconds.items()}
    return {part: sum(by_name.get(n, 0.0) for n in names) for part, names in FLOOR_PARTS}


def measure_speed(
    dataset: str, strategy: str, seed: int, alternations: int = ALTERNATIONS
) -> dict[str, Any]:
    """Plain run, instrumented run and floor of ``dataset``, alternated ``alternations``
    times (module docstring). The ratio is of the medians of the plain runs' and the floors'
    wall times; the split is the instrumented run of median wall time's."""
    from bpda_slam.app.run import build_config
    from bpda_slam.core.backend.recording import replay
    from bpda_slam.datasets.registry import open_dataset

    ds = open_dataset(dataset, seed=seed)
    cfg = build_config(strategy=strategy, seed=seed, dataset=ds)
    plain: list[dict[str, Any]] = []
    inst: list[dict[str, Any]] = []
    floors: list[dict[str, Any]] = []
    same_results = True
    max_diff = 0.0
    with tempfile.TemporaryDirectory(prefix="bpda-speed-") as tmp:
        for k in range(alternations):
            a = timed_run(ds, cfg, Path(tmp) / f"plain{k}.mcap", instrumented=False)
            b = timed_run(ds, cfg, Path(tmp) / f"inst{k}.mcap", instrumented=True)
            rec = b.pop("recording")
            c0, t0 = time.process_time(), time.perf_counter()
            r = replay(rec)
            floors.append(
                {
                    "wall_s": time.perf_counter() - t0,
                    "cpu_s": time.process_time() - c0,
                    "parts_s": floor_parts(r.seconds),
                    "calls": {op.name: n for op, n in r.calls.items()},
                    "run_gtsam_s": floor_parts(rec.seconds),
                }
            )
            max_diff = max(max_diff, _final_difference(b.pop("backend"), r.final))
            same_results &= bool(
                np.array_equal(a["trajectory"], b["trajectory"])
                and np.array_equal(a["landmarks"], b["landmarks"])
            )
            plain.append(a)
            inst.append(b)
            del rec, r
    med = statistics.median
    run_s, floor_s = med(p["wall_s"] for p in plain), med(f["wall_s"] for f in floors)
    order = sorted(range(alternations), key=lambda i: inst[i]["wall_s"])
    mid = order[(alternations - 1) // 2]
    return {
        "dataset": ds.name,
        "spec": dataset,
        "frames": len(ds),
        "strategy": strategy,
        "alternations": alternations,
        "run_s": [p["wall_s"] for p in plain],
        "run_cpu_s": [p["cpu_s"] for p in plain],
        "writer_cpu_s": [p["writer_cpu_s"] for p in plain],
        "instrumented_s": [b["wall_s"] for b in inst],
        "floor_s": [f["wall_s"] for f in floors],
        "floor_cpu_s": [f["cpu_s"] for f in floors],
        "run_median_s": run_s,
        "floor_median_s": floor_s,
        "ratio": run_s / floor_s if floor_s > 0 else None,
        "cpu_ratio": med(p["cpu_s"] for p in plain) / med(f["cpu_s"] for f in floors),
        "split_s": inst[mid]["split_s"],
        "split_total_s": inst[mid]["wall_s"],
        "floor_parts_s": floors[mid]["parts_s"],
        "floor_calls": floors[mid]["calls"],
        "run_gtsam_parts_s": floors[mid]["run_gtsam_s"],
        "replay_max_difference": max_diff,
        "same_results": bool(same_results),
    }


# ------------------------------------------------------------------------------- report
def plot_speed(rows: list[dict[str, Any]], path: Path) -> None:
    """Stacked bars per data set in multiples of its floor: the run (height: its ratio to
    the floor; stacked: the instrumented run's split, as shares) and beside it the floor
    (height 1; stacked: its parts, as shares); the target ratio as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")  # headless, as the report's other plots (.plots)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1.9 * len(rows) + 3.4, 4.6))
    x = np.arange(len(rows), dtype=float)
    w = 0.38

    def stack(offset: float, parts: list[str], key: str, height: list[float], colors: Any) -> None:
        shares = [
            np.array([r[key][p] for p in parts]) / sum(r[key][p] for p in parts) for r in rows
        ]
        bottom = np.zeros(len(rows))
        for k, part in enumerate(parts):
            h = np.array([sh[k] for sh in shares]) * np.asarray(height)
            ax.bar(
                x + offset,
                h,
                w,
                bottom=bottom,
                color=colors(k),
                label=part,
                edgecolor="white",
                lw=0.3,
            )
            bottom += h

    tab20 = plt.get_cmap("tab20")
    stack(-w / 2, list(CATEGORIES), "split_s", [r["ratio"] for r in rows], tab20)
    greys = plt.get_cmap("Greys")
    names = [p for p, _ in FLOOR_PARTS]
    stack(w / 2, names, "floor_parts_s", [1.0] * len(rows), lambda k: greys(0.25 + 0.15 * k))
    handles, labels = ax.get_legend_handles_labels()
    labels = labels[: len(CATEGORIES)] + [f"floor: {n}" for n in names]
    ax.axhline(TARGET_RATIO, color="r", ls="--", lw=1)
    ax.text(x[0] - w, TARGET_RATIO, f"target {TARGET_RATIO:g}x", color="r", va="bottom", fontsize=7)
    ax.set_xticks(x, [f"{r['dataset']}\n(run | floor)" for r in rows], fontsize=8)
    ax.set_ylabel("time / floor (wall clock, medians)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(
        handles[: len(labels)], labels, fontsize=6.5, loc="center left", bbox_to_anchor=(1.0, 0.5)
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def updates_ratio(row: dict[str, Any]) -> float:
    """The plain run's median wall time over its floor's updates and batch solve alone (the
    median-time replay's; module docstring)."""
    parts = row["floor_parts_s"]
    core = parts["update"] + parts["batch solve"]
    return row["run_median_s"] / core if core > 0 else float("nan")


def speed_md(
    rows: list[dict[str, Any]], failed: list[str], out_dir: Path, caption: str
) -> list[str]:
    """The speed section of ``report.md`` (table of ratios, split and floor parts, plot)."""
    md = ["## The floor: run time against the back-end's own cost", ""]
    if not rows:
        return md + [f"- {f}" for f in failed] + [""]
    plot_speed(rows, out_dir / "speed_floor.png")
    md += [
        "Per data set: the median wall time of a plain run (`bpda-slam run DATASET --log`, "
        "without opening the data set and without metrics) and of its floor (the run's "
        "recorded GTSAM calls replayed alone into fresh iSAM2 objects), alternated "
        "('alt.' times) in one process; ratio = run / floor (the target is <= "
        f"{TARGET_RATIO:g}); 'ratio to updates': the run against the floor's updates and "
        "batch solve alone (without the deltas and estimates the back-end reads after each "
        "update). The plot stacks each run's bar by the shares of the split below. "
        "'CPU ratio': the same with this process's CPU time (the run-log "
        "writer's own process left out; its CPU time is the next column). 'replay = run': "
        "the largest difference between the replay's final estimate and the run's; "
        "'same results': the instrumented run's trajectory and landmarks equal the plain "
        "run's.",
        "",
        "![run against floor](speed_floor.png)",
        "",
        "| data set | frames | alt. | run (s) | floor (s) | ratio | ratio to updates "
        "| run CPU (s) | floor CPU (s) | CPU ratio | writer CPU (s) | instrumented run (s) "
        "| replay = run | same results |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        md.append(
            f"| {r['dataset']} | {r['frames']:,} | {r['alternations']} | "
            f"{r['run_median_s']:.2f} | {r['floor_median_s']:.3f} | **{r['ratio']:.1f}x** | "
            f"{updates_ratio(r):.1f}x | "
            f"{statistics.median(r['run_cpu_s']):.2f} | "
            f"{statistics.median(r['floor_cpu_s']):.3f} | {r['cpu_ratio']:.1f}x | "
            f"{statistics.median(r['writer_cpu_s']):.2f} | "
            f"{statistics.median(r['instrumented_s']):.2f} | "
            f"{r['replay_max_difference']:.1e} | {'yes' if r['same_results'] else 'no'} |"
        )
    md += ["", caption, ""]
    md += [
        "**Where the run's time goes** (instrumented run of median time, seconds and share; "
        "categories in `app/bench/speed.py`)",
        "",
        "| data set | " + " | ".join(CATEGORIES) + " |",
        "|---|" + "---|" * len(CATEGORIES),
    ]
    for r in rows:
        tot = r["split_total_s"]
        cells = [f"{r['split_s'][c]:.2f} ({100 * r['split_s'][c] / tot:.0f}%)" for c in CATEGORIES]
        md.append(f"| {r['dataset']} | " + " | ".join(cells) + " |")
    names = [p for p, _ in FLOOR_PARTS]
    md += [
        "",
        "**The floor's parts** (seconds in the replay; in brackets the same calls as timed "
        "inside the instrumented run, whose batch solve is part of 'converged solve')",
        "",
        "| data set | " + " | ".join(names) + " | updates | variable reads |",
        "|---|" + "---|" * (len(names) + 2),
    ]
    for r in rows:
        cells = [
            f"{r['floor_parts_s'][p]:.3f}"
            + (f" ({r['run_gtsam_parts_s'][p]:.3f})" if p != "batch solve" else "")
            for p in names
        ]
        calls = r["floor_calls"]
        reads = calls.get("POINT3", 0) + calls.get("POSE3", 0)
        md.append(
            f"| {r['dataset']} | " + " | ".join(cells) + f" | {calls.get('UPDATE', 0):,} | "
            f"{reads:,} |"
        )
    md += ["", caption, ""]
    md += [f"- {f}" for f in failed]
    return md
