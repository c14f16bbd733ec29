"""Benchmarks: every strategy on every data set and seed, side by side in one run.

Each run is independent, so a suite is a list of :class:`RunSpec` executed by local worker
processes (``jobs``). Results are aggregated into mean and standard deviation per
(data set, strategy) and rendered as Markdown with the command, seeds, machine and date.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from bpda_slam.core.config import Strategy

TABLE_METRICS = [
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


@dataclass(frozen=True)
class RunSpec:
    dataset: str
    strategy: str
    seed: int
    overrides: tuple[tuple[str, Any], ...] = ()
    label: str = ""


@dataclass
class RunResult:
    spec: RunSpec
    metrics: dict[str, Any] = field(default_factory=dict)
    error: str | None = None
    wall_s: float = 0.0


def execute(spec: RunSpec) -> RunResult:
    """Run one spec in this process (the unit of work of every executor)."""
    from bpda_slam.app.run import build_config, run
    from bpda_slam.datasets.registry import open_dataset

    t0 = time.perf_counter()
    try:
        cfg = build_config(strategy=spec.strategy, overrides=dict(spec.overrides), seed=spec.seed)
        ds = open_dataset(spec.dataset, seed=spec.seed)
        out = run(ds, cfg)
        return RunResult(spec, out.metrics, None, time.perf_counter() - t0)
    except Exception as exc:  # a failing run is reported, never ends the suite
        return RunResult(spec, {}, f"{type(exc).__name__}: {exc}", time.perf_counter() - t0)


def result_json(r: RunResult) -> dict[str, Any]:
    return {**asdict(r.spec), "metrics": r.metrics, "error": r.error, "wall_s": r.wall_s}


def result_from_json(d: dict[str, Any]) -> RunResult:
    spec = RunSpec(
        d["dataset"],
        d["strategy"],
        int(d["seed"]),
        tuple(tuple(x) for x in d.get("overrides", ())),
        d.get("label", ""),
    )
    return RunResult(spec, d.get("metrics") or {}, d.get("error"), float(d.get("wall_s", 0.0)))


def run_all(
    specs: Sequence[RunSpec],
    jobs: int = 1,
    progress: Callable[[int, int, RunResult], None] | None = None,
    journal: Path | None = None,
) -> list[RunResult]:
    """Execute every spec, in ``jobs`` local worker processes (1: in this process).

    With ``journal``, every finished run is appended to that JSON-lines file at once, and runs
    already in it are not repeated: an interrupted suite resumes where it stopped.
    """
    results: list[RunResult] = []
    if journal is not None and journal.exists():
        done = [result_from_json(json.loads(x)) for x in journal.read_text().splitlines() if x]
        known = set(specs)
        results = [r for r in done if r.spec in known and r.error is None]
        have = {r.spec for r in results}
        specs_todo = [s for s in specs if s not in have]
    else:
        specs_todo = list(specs)

    def finished(r: RunResult) -> None:
        results.append(r)
        if journal is not None:
            with journal.open("a", encoding="utf-8") as fh:
                fh.write(json.dumps(result_json(r)) + "\n")
        if progress:
            progress(len(results), len(specs), r)

    if jobs <= 1:
        for spec in specs_todo:
            finished(execute(spec))
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(execute, s) for s in specs_todo]
            for fut in as_completed(futures):
                finished(fut.result())
    order = {s: k for k, s in enumerate(specs)}
    return sorted(results, key=lambda r: order[r.spec])


def comparison_specs(
    datasets: Iterable[str] = DEFAULT_DATASETS,
    strategies: Iterable[str] = ALL_STRATEGIES,
    seeds: Iterable[int] = (1, 2, 3),
) -> list[RunSpec]:
    return [RunSpec(d, s, seed) for d in datasets for s in strategies for seed in seeds]


def aggregate(results: Sequence[RunResult]) -> dict[tuple[str, str], dict[str, Any]]:
    """Mean and standard deviation of every table metric per (data set, label or strategy)."""
    groups: dict[tuple[str, str], list[RunResult]] = {}
    for r in results:
        groups.setdefault((r.spec.dataset, r.spec.label or r.spec.strategy), []).append(r)
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for key, rs in groups.items():
        row: dict[str, Any] = {"runs": len(rs), "errors": [r.error for r in rs if r.error]}
        for m, _, _ in TABLE_METRICS:
            vals = [r.metrics[m] for r in rs if r.metrics.get(m) is not None]
            row[m] = statistics.fmean(vals) if vals else None
            row[m + "_std"] = statistics.pstdev(vals) if len(vals) > 1 else 0.0 if vals else None
        out[key] = row
    return out


def machine_line() -> str:
    return (
        f"{platform.node() or 'host'}: {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, Python {platform.python_version()}, {platform.platform()}"
    )


def render_table(agg: dict[tuple[str, str], dict[str, Any]], oracle_label: str = "oracle") -> str:
    """A Markdown table per data set; the best non-oracle value per column in bold."""
    lines: list[str] = []
    datasets = list(dict.fromkeys(d for d, _ in agg))
    for d in datasets:
        rows = [(s, agg[(d, s)]) for dd, s in agg if dd == d]
        lines.append(f"**{d}**\n")
        lines.append("| strategy | " + " | ".join(h for _, h, _ in TABLE_METRICS) + " |")
        lines.append("|---|" + "---|" * len(TABLE_METRICS))
        best: dict[str, float] = {}
        for m, _, pick in TABLE_METRICS:
            vals = [r[m] for s, r in rows if s != oracle_label and r[m] is not None]
            if vals:
                best[m] = pick(vals)
        for s, r in rows:
            cells = []
            for m, _, _ in TABLE_METRICS:
                v = r[m]
                if v is None:
                    cells.append("n/a")
                    continue
                fmt = (
                    ".0f" if m == "frames_per_s" else ".2f" if m == "duplicate_landmarks" else ".3f"
                )
                txt = f"{v:{fmt}} ± {r[m + '_std']:{fmt}}"
                if s != oracle_label and m in best and abs(v - best[m]) < 1e-12:
                    txt = f"**{txt}**"
                cells.append(txt)
            err = f" ({len(r['errors'])} failed)" if r["errors"] else ""
            lines.append(f"| {s}{err} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def write_report(
    out_dir: Path, title: str, command: str, seeds: Sequence[int], results: Sequence[RunResult]
) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    agg = aggregate(results)
    (out_dir / "results.json").write_text(
        json.dumps(
            [
                {**asdict(r.spec), "metrics": r.metrics, "error": r.error, "wall_s": r.wall_s}
                for r in results
            ],
            indent=1,
        ),
        encoding="utf-8",
    )
    text = [
        f"# {title}",
        "",
        f"- command: `{command}`",
        f"- seeds: {', '.join(map(str, seeds))}",
        f"- machine: {machine_line()}",
        f"- date: {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}",
        "- values: mean ± standard deviation over seeds; bold: best non-oracle value per column",
        "- ATE is of the converged trajectory (iSAM2 iterated after the last frame); "
        "'ATE al.' after SE(3) alignment",
        "",
        render_table(agg),
    ]
    path = out_dir / "report.md"
    path.write_text("\n".join(text), encoding="utf-8")
    return path


def main_comparison(
    out: Path, datasets: Sequence[str], strategies: Sequence[str], seeds: Sequence[int], jobs: int
) -> Path:
    """Comparison table of DESIGN §4 strategies (also what docs/results.md is made from)."""
    specs = comparison_specs(datasets, strategies, seeds)

    def progress(i: int, n: int, r: RunResult) -> None:
        state = "failed: " + r.error if r.error else f"{r.wall_s:.1f} s"
        print(
            f"[{i}/{n}] {r.spec.strategy} on {r.spec.dataset} seed {r.spec.seed}: {state}",
            file=sys.stderr,
            flush=True,
        )

    out.mkdir(parents=True, exist_ok=True)
    results = run_all(specs, jobs, progress, journal=out / "journal.jsonl")
    command = "bpda-slam " + " ".join(sys.argv[1:]) if sys.argv else "bpda-slam bench"
    return write_report(out, "Comparison of association strategies", command, seeds, results)
