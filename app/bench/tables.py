"""Benchmark tables: mean and standard deviation per group of runs, and the Markdown tables
made of them (the best value per column in bold, the oracle excluded; docs/benchmarks.md).

:func:`format_metric` is the one place that says how a metric is printed: the tables, the
report's findings and the ties of :func:`is_best` all use it.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from .runner import ORACLE, RunResult

TABLE_METRICS: list[tuple[str, str, Callable[[Iterable[float]], float]]] = [
    ("ate_rmse", "ATE (m)", min),
    ("ate_rmse_aligned", "ATE al. (m)", min),
    ("landmark_f1", "F1", max),
    ("duplicate_landmarks", "dupl.", min),
    ("association_accuracy", "assoc. acc.", max),
    ("ari", "ARI", max),
    ("frames_per_s", "frames/s", max),
]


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
    return format_metric(m, v) == format_metric(m, best)


def format_metric(m: str, v: float) -> str:
    """``v`` as the tables print metric ``m`` (frames/s to whole numbers from 10 up,
    duplicates to 2 decimals, every other metric to 3)."""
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
                txt = f"{format_metric(m, v)} ± {format_metric(m, r[m + '_std'])}"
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
