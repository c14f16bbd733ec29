"""What a benchmark suite's results say: the comparison, ablation and sensitivity aggregates,
the statements made from them (which strategy is best per column, where ``bpda-gmm`` is not,
what each ablation changes) and the recommended defaults (docs/benchmarks.md).

Everything is computed from the results; :mod:`bpda_slam.app.bench.report` writes it down.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from typing import Any

from bpda_slam.core.config import Strategy

from .runner import ORACLE, RunResult, RunSpec
from .suites import Suite, default_value
from .tables import TABLE_METRICS, aggregate_cells, best_values, format_metric, is_best

BPDA = Strategy.BPDA_GMM.value
SENS_METRICS = (
    ("landmark_f1", "F1"),
    ("duplicate_landmarks", "duplicates"),
    ("ate_rmse", "ATE (m)"),
)
#: F1 values closer than this to the best are a tie, broken by the lower ATE.
F1_TIE = 0.002
#: Mean ATEs within this fraction (or ATE_TIE_ABS metres) of the lowest are a tie, broken by
#: closeness to the current default.
ATE_TIE = 0.02
ATE_TIE_ABS = 0.001
#: The alpha range reported is where F1 stays within this of its best.
F1_BAND = 0.02


# ------------------------------------------------------------------------------ comparison
def comparison(suite: Suite, res: dict[RunSpec, RunResult]) -> dict[tuple[str, str], dict]:
    cells = [(d, s, res[spec]) for d, s, spec in suite.comparison_cells() if spec in res]
    return aggregate_cells(cells)


def comparison_findings(agg: dict[tuple[str, str], dict]) -> list[str]:
    """Plain statements: per data set, the best non-oracle strategy of each column and every
    column where ``bpda-gmm`` is not the best."""
    lines: list[str] = []
    datasets = list(dict.fromkeys(d for d, _ in agg))
    wins: dict[str, int] = {}
    counted: dict[str, int] = {}
    for d in datasets:
        rows = [(s, agg[(dd, s)]) for dd, s in agg if dd == d]
        best = best_values(rows)
        mine = agg.get((d, BPDA))
        lost = []
        for m, head, _ in TABLE_METRICS:
            if m not in best:
                continue
            leaders = [
                s
                for s, r in rows
                if s != ORACLE and r.get(m) is not None and is_best(m, r[m], best[m])
            ]
            if mine is None or mine.get(m) is None:
                continue
            counted[m] = counted.get(m, 0) + 1
            if BPDA in leaders:
                wins[m] = wins.get(m, 0) + 1
            else:
                best_txt, mine_txt = format_metric(m, best[m]), format_metric(m, mine[m])
                lost.append(f"{head} ({'/'.join(leaders)} {best_txt} vs {mine_txt})")
        if mine is None:
            continue
        if lost:
            lines.append(f"- **{d}**: bpda-gmm is not the best non-oracle on " + "; ".join(lost))
        else:
            lines.append(f"- **{d}**: bpda-gmm is the best non-oracle strategy on every column.")
    if counted:
        summary = ", ".join(
            f"{head} {wins.get(m, 0)}/{counted[m]}" for m, head, _ in TABLE_METRICS if m in counted
        )
        lines.insert(0, f"- Data sets where bpda-gmm is best (ties count) per column: {summary}.")
    return lines


def time_ratios(suite: Suite, res: dict[RunSpec, RunResult]) -> dict[str, dict[str, Any]]:
    """Per data set: total run time of bpda-gmm over oracle's, per seed, on the same data in
    the same suite run (mean and std over seeds)."""
    out: dict[str, dict[str, Any]] = {}
    by: dict[tuple[str, str, int], RunResult] = {}
    for d, s, spec in suite.comparison_cells():
        if spec in res and res[spec].ok:
            by[(d, s, spec.seed)] = res[spec]
    for d in suite.comparison:
        ratios, t_b, t_o = [], [], []
        for seed in suite.seeds:
            b, o = by.get((d, BPDA, seed)), by.get((d, ORACLE, seed))
            if b is None or o is None:
                continue
            rb, ro = b.metrics.get("runtime_s"), o.metrics.get("runtime_s")
            if rb and ro:
                ratios.append(rb / ro)
                t_b.append(rb)
                t_o.append(ro)
        if ratios:
            out[d] = {
                "ratio": statistics.fmean(ratios),
                "ratio_std": statistics.stdev(ratios) if len(ratios) > 1 else 0.0,
                "bpda_gmm_s": statistics.fmean(t_b),
                "oracle_s": statistics.fmean(t_o),
                "seeds": len(ratios),
            }
    return out


def backend_profiles(
    suite: Suite, res: dict[RunSpec, RunResult]
) -> dict[str, dict[str, dict[str, list[float]]]]:
    """Per data set and strategy (bpda-gmm, oracle): the binned per-frame timings of the
    first seed's run."""
    out: dict[str, dict[str, dict[str, list[float]]]] = {}
    for d, s, spec in suite.comparison_cells():
        if s not in (BPDA, ORACLE) or spec.seed != suite.seeds[0]:
            continue
        r = res.get(spec)
        if r is not None and r.ok and r.profile:
            out.setdefault(d, {})[s] = r.profile
    return out


# -------------------------------------------------------------------------------- ablation
def ablation(suite: Suite, res: dict[RunSpec, RunResult]) -> dict[tuple[str, str], dict]:
    cells = [(d, v, res[spec]) for d, v, spec in suite.ablation_cells() if spec in res]
    return aggregate_cells(cells)


def ablation_deltas(agg: dict[tuple[str, str], dict]) -> list[dict[str, Any]]:
    """Per variant: its mean minus the full method's, averaged over the data sets where both
    ran (F1, duplicates, ATE, association accuracy)."""
    full = next((v for _, v in agg if v.startswith("full")), None)
    if full is None:
        return []
    keys = ("landmark_f1", "duplicate_landmarks", "ate_rmse", "association_accuracy")
    out = []
    for v in dict.fromkeys(v for _, v in agg):
        if v == full:
            continue
        row: dict[str, Any] = {"variant": v}
        for m in keys:
            diffs = [
                agg[(d, v)][m] - agg[(d, full)][m]
                for d, vv in agg
                if vv == v
                and (d, full) in agg
                and agg[(d, v)].get(m) is not None
                and agg[(d, full)].get(m) is not None
            ]
            row[m] = statistics.fmean(diffs) if diffs else None
            row[m + "_datasets"] = len(diffs)
        out.append(row)
    return out


# ----------------------------------------------------------------------------- sensitivity
def sensitivity(
    suite: Suite, res: dict[RunSpec, RunResult]
) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """``{key: {data set: [row per value]}}``; each row has ``value`` and the mean/std of the
    table metrics over seeds."""
    out: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for key, values in suite.grid:
        cells = [
            (d, repr(v), res[spec])
            for k, v, d, spec in suite.sensitivity_cells()
            if k == key and spec in res
        ]
        agg = aggregate_cells(cells)
        per: dict[str, list[dict[str, Any]]] = {}
        for d in suite.sensitivity:
            rows = []
            for v in values:
                row = agg.get((d, repr(v)))
                if row is not None:
                    rows.append({"value": v, **row})
            if rows:
                per[d] = rows
        out[key] = per
    return out


def mean_over_datasets(per: dict[str, list[dict]], value: float, m: str) -> float | None:
    vals = []
    for rows in per.values():
        row = next((r for r in rows if r["value"] == value), None)
        if row is None or row.get(m) is None:
            return None
        vals.append(row[m])
    return statistics.fmean(vals) if vals else None


def recommended_defaults(
    sens: dict[str, dict[str, list[dict]]], grid: Sequence[tuple[str, Sequence[float]]]
) -> list[dict[str, Any]]:
    """Per parameter: the value with the highest F1 averaged over the data sets (each data
    set's mean over seeds). Values within ``F1_TIE`` of it tie and the lowest mean ATE among
    them wins; mean ATEs within ``ATE_TIE`` (relative) or ``ATE_TIE_ABS`` (metres) of the
    lowest tie again, and then the
    value closest to the current default (log distance) wins, so that noise never moves a
    default."""
    out = []
    for key, values in grid:
        per = sens.get(key) or {}
        if not per:
            continue
        scored = []
        for v in values:
            f1 = mean_over_datasets(per, v, "landmark_f1")
            ate = mean_over_datasets(per, v, "ate_rmse")
            if f1 is not None:
                scored.append((v, f1, ate))
        if not scored:
            continue
        best_f1 = max(f1 for _, f1, _ in scored)
        current = default_value(key)
        tied = [t for t in scored if t[1] >= best_f1 - F1_TIE]
        finalists = tied
        ates = [t[2] for t in tied if t[2] is not None]
        if ates:  # mean ATEs within ATE_TIE of the lowest tie again
            floor = min(ates) + max(ATE_TIE * min(ates), ATE_TIE_ABS)
            finalists = [t for t in tied if t[2] is not None and t[2] <= floor]

        def distance(t: tuple[float, float, float | None], cur: float = current) -> float:
            v = t[0]
            return abs(math.log(v / cur)) if v > 0 and cur > 0 else abs(v - cur)

        v, f1, ate = min(finalists, key=distance)
        at_default = next((t for t in scored if t[0] == current), None)
        out.append(
            {
                "key": key,
                "current_default": current,
                "recommended": v,
                "mean_f1": f1,
                "mean_ate": ate,
                "default_mean_f1": None if at_default is None else at_default[1],
                "default_mean_ate": None if at_default is None else at_default[2],
                "datasets": sorted(per),
                "tied_values": [t[0] for t in tied],
            }
        )
    return out


def f1_band(rows: Sequence[dict[str, Any]], band: float = F1_BAND) -> dict[str, Any] | None:
    """The contiguous range of grid values around the best F1 where F1 stays within ``band``
    of it; ``open_low``/``open_high`` say the range reaches the end of the grid."""
    pts = [(r["value"], r["landmark_f1"]) for r in rows if r.get("landmark_f1") is not None]
    if not pts:
        return None
    pts.sort()
    k = max(range(len(pts)), key=lambda i: pts[i][1])
    best = pts[k][1]
    lo = hi = k
    while lo > 0 and pts[lo - 1][1] >= best - band:
        lo -= 1
    while hi < len(pts) - 1 and pts[hi + 1][1] >= best - band:
        hi += 1
    inside = [v for v, f in pts if f >= best - band]
    return {
        "best_value": pts[k][0],
        "best_f1": best,
        "low": pts[lo][0],
        "high": pts[hi][0],
        "open_low": lo == 0,
        "open_high": hi == len(pts) - 1,
        "contiguous": len(inside) == hi - lo + 1,
    }


def alpha_ranges(sens: dict[str, dict[str, list[dict]]]) -> dict[str, Any]:
    per = sens.get("frontend.alpha") or {}
    out: dict[str, Any] = {d: f1_band(rows) for d, rows in per.items()}
    if per:
        values = sorted({r["value"] for rows in per.values() for r in rows})
        mean_rows = [
            {"value": v, "landmark_f1": mean_over_datasets(per, v, "landmark_f1")} for v in values
        ]
        out["mean over data sets"] = f1_band(mean_rows)
    return out
