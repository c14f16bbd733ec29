"""The benchmark report: ``report.md``, ``results.json`` and PNG plots (docs/benchmarks.md).

Everything here is computed from the results of a suite; no number is written by hand. Each
table carries a caption with the command, the seeds, the machine and the date. Conclusions are
generated from the same aggregates (which strategy is best per column, where ``bpda-gmm`` is
not, what each ablation changes, the recommended defaults).
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bpda_slam.core.config import Strategy

from .bench import (
    ORACLE,
    TABLE_METRICS,
    RunResult,
    RunSpec,
    _fmt,
    aggregate_cells,
    best_values,
    git_revision,
    is_best,
    json_default,
    machine_line,
    now_utc,
    render_table,
    result_json,
)
from .bench_suites import Suite, default_value, log_range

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
#: The alpha range reported is where F1 stays within this of its best (issue #7).
F1_BAND = 0.02


@dataclass(frozen=True)
class Context:
    """What every table's caption states."""

    command: str
    machine: str
    date: str
    revision: str
    executor: str

    def caption(self, seeds: Sequence[int]) -> str:
        return (
            f"_command: `{self.command}` · seeds: {', '.join(map(str, seeds))} · "
            f"machine: {self.machine} · date: {self.date} · revision: {self.revision}_"
        )


def make_context(
    command: str,
    executor: str,
    load: str | None = None,
    revision: str | None = None,
    date: str | None = None,
) -> Context:
    """The caption of every table; ``load``, ``revision`` and ``date`` as taken when the suite
    started (now when not given)."""
    return Context(
        command, machine_line(load), date or now_utc(), revision or git_revision(), executor
    )


def _by_spec(results: Sequence[RunResult]) -> dict[RunSpec, RunResult]:
    return {r.spec: r for r in results}


def _seeds(cells: Sequence[tuple[Any, ...]]) -> list[int]:
    return sorted({c[-1].seed for c in cells})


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
                lost.append(
                    f"{head} ({'/'.join(leaders)} {_fmt(m, best[m])} vs {_fmt(m, mine[m])})"
                )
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


def _mean_over_datasets(per: dict[str, list[dict]], value: float, m: str) -> float | None:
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
            f1 = _mean_over_datasets(per, v, "landmark_f1")
            ate = _mean_over_datasets(per, v, "ate_rmse")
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
            {"value": v, "landmark_f1": _mean_over_datasets(per, v, "landmark_f1")} for v in values
        ]
        out["mean over data sets"] = f1_band(mean_rows)
    return out


# ---------------------------------------------------------------------------------- plots
def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_sensitivity(key: str, per: dict[str, list[dict]], path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, len(SENS_METRICS), figsize=(4.2 * len(SENS_METRICS), 3.4))
    values = sorted({r["value"] for rows in per.values() for r in rows})
    logx = log_range(values)
    current = default_value(key)
    for ax, (m, head) in zip(axes, SENS_METRICS, strict=True):
        for d, rows in per.items():
            xs = [r["value"] for r in rows if r.get(m) is not None]
            ys = [r[m] for r in rows if r.get(m) is not None]
            es = [r[m + "_std"] for r in rows if r.get(m) is not None]
            if xs:
                ax.errorbar(xs, ys, yerr=es, marker="o", ms=3, capsize=2, label=d)
        if logx:
            ax.set_xscale("log")
        ax.axvline(current, color="0.6", ls=":", lw=1)
        ax.set_xlabel(key)
        ax.set_title(head)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"sensitivity to {key} (dotted: current default; mean ± std over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_association_scaling(sc: dict[str, Any], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    n = sc["landmarks"]
    for state, style in (("steady", "-"), ("pending", "--")):
        for q, marker in (("p50", "o"), ("p95", "s"), ("p95_cpu", "^")):
            label = f"{q.replace('_cpu', ' CPU')}, index {state}"
            ax.plot(n, sc[f"{state}_{q}_ms"], style, marker=marker, label=label)
    ax.axhline(1.0, color="r", lw=0.8, ls=":", label="1 ms")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("landmarks in the map")
    ax.set_ylabel("association time per detection (ms)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_backend(profiles: dict[str, dict[str, dict[str, list[float]]]], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for d, by in profiles.items():
        line = None
        for s, style in ((BPDA, "-"), (ORACLE, ":")):
            p = by.get(s)
            if not p:
                continue
            kw = {"color": line.get_color()} if line is not None else {}
            (h,) = ax.plot(p["frame"], p["backend_ms"], style, label=f"{d} {s}", **kw)
            line = line or h
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("trajectory length (frames)")
    ax.set_ylabel("back-end time per frame (ms, bin mean)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------- report
def _num(v: Any, fmt: str = ".3f") -> str:
    return "n/a" if v is None else f"{v:{fmt}}"


def _jsonable(agg: dict[tuple[str, str], dict]) -> dict[str, dict[str, dict]]:
    out: dict[str, dict[str, dict]] = {}
    for (g, label), row in agg.items():
        out.setdefault(g, {})[label] = row
    return out


def write_report(
    out_dir: Path,
    suite: Suite,
    results: Sequence[RunResult],
    ctx: Context,
    wall_s: float | None = None,
) -> Path:
    """Write ``report.md``, ``results.json`` and the plots of ``suite`` into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    res = _by_spec(results)
    md: list[str] = [f"# Benchmark report: suite `{suite.name}`", ""]
    md += [
        f"- command: `{ctx.command}`",
        f"- seeds: {', '.join(map(str, suite.seeds))} (comparison)"
        + (f"; ablation {', '.join(map(str, suite.ablation_seeds))}" if suite.ablation else "")
        + (
            f"; sensitivity {', '.join(map(str, suite.sensitivity_seeds))}"
            if suite.sensitivity
            else ""
        ),
        f"- machine: {ctx.machine}",
        f"- date: {ctx.date}; revision {ctx.revision}",
        f"- executor: {ctx.executor}"
        + (f"; wall time {wall_s:.0f} s" if wall_s is not None else "")
        + f"; sum of the runs' own wall times {sum(r.wall_s for r in results):.0f} s",
        f"- runs: {len(results)} ({sum(r.ok for r in results)} ok, "
        f"{sum(bool(r.error) and not r.timed_out for r in results)} failed, "
        f"{sum(r.timed_out for r in results)} timed out)",
        "- values: mean ± sample standard deviation over seeds; **bold**: the best value per "
        "column, the oracle excluded (every row that shares it).",
        "- ATE is of the converged trajectory (Gauss-Newton iterated after the last frame), "
        "unaligned and SE(3)-aligned ('ATE al.'). Landmark metrics (F1, duplicates) count the "
        "ground-truth landmarks with at least `landmarks.min_observations` true detections in "
        "the sequence (those any strategy can confirm); `results.json` keeps the total as "
        "`gt_landmarks_total`.",
        "- frames/s and every timing are wall-clock on a machine shared with other work; "
        "runs of a suite with `--jobs N` run concurrently.",
    ]
    for note in suite.notes:
        md.append(f"- {note}")
    md.append("")
    data: dict[str, Any] = {
        "suite": suite.name,
        "command": ctx.command,
        "machine": ctx.machine,
        "date": ctx.date,
        "revision": ctx.revision,
        "executor": ctx.executor,
        "wall_s": wall_s,
        "notes": list(suite.notes),
        "seeds": {
            "comparison": list(suite.seeds),
            "ablation": list(suite.ablation_seeds),
            "sensitivity": list(suite.sensitivity_seeds),
        },
    }

    # 1. comparison
    comp = comparison(suite, res)
    if comp:
        md += ["## 1. Comparison of association strategies", ""]
        md += [
            "Every strategy of DESIGN.md §4 on every data set with ground truth "
            f"({len(suite.comparison)} data sets).",
            "",
        ]
        md.append(render_table(comp, caption=ctx.caption(suite.seeds)))
        md += ["**What the numbers say**", ""]
        md += comparison_findings(comp)
        md.append("")
        data["comparison"] = _jsonable(comp)

    # 2. ablation
    abl = ablation(suite, res)
    if abl:
        md += ["## 2. Ablation of bpda-gmm", ""]
        md += [
            "The full method against itself without tempering (`tempering.enabled=false`), "
            "without the CRP prior (`frontend.use_crp=false`: a fixed null weight "
            f"`frontend.fixed_null_weight` = {default_value('frontend.fixed_null_weight'):g} and a "
            "uniform prior over candidates) and with each `backend.mode`. Bold: the best "
            "variant per column.",
            "",
        ]
        md.append(
            render_table(
                abl,
                exclude_from_best=(),
                caption=ctx.caption(suite.ablation_seeds),
                row_header="variant",
            )
        )
        deltas = ablation_deltas(abl)
        if deltas:
            md += [
                "**Change against the full method** (variant minus full, mean over data sets; "
                "positive F1 / accuracy and negative duplicates / ATE are improvements)",
                "",
                "| variant | ΔF1 | Δdupl. | ΔATE (m) | Δassoc. acc. | data sets |",
                "|---|---|---|---|---|---|",
            ]
            for r in deltas:
                md.append(
                    f"| {r['variant']} | {_num(r['landmark_f1'], '+.3f')} | "
                    f"{_num(r['duplicate_landmarks'], '+.2f')} | {_num(r['ate_rmse'], '+.3f')} | "
                    f"{_num(r['association_accuracy'], '+.3f')} | {r['landmark_f1_datasets']} |"
                )
            md += ["", ctx.caption(suite.ablation_seeds), ""]
        data["ablation"] = {"table": _jsonable(abl), "deltas": deltas}

    # 3. sensitivity
    sens = sensitivity(suite, res)
    if any(sens.values()):
        md += _sensitivity_md(suite, sens, out_dir, ctx)
        rec = recommended_defaults(sens, suite.grid)
        data["sensitivity"] = sens
        data["recommended_defaults"] = rec
        data["alpha_f1_band"] = alpha_ranges(sens)

    # 4. scaling
    md += _scaling_md(suite, res, out_dir, ctx, data)

    md.append(
        "_results.json holds every run's metrics and the aggregates of every table; "
        "journal.jsonl the raw results in the order they finished._"
    )
    data["runs"] = [result_json(r) for r in results]
    (out_dir / "results.json").write_text(json.dumps(data, indent=1, default=json_default), "utf-8")
    path = out_dir / "report.md"
    path.write_text("\n".join(md) + "\n", encoding="utf-8")
    return path


def _sensitivity_md(
    suite: Suite, sens: dict[str, dict[str, list[dict]]], out_dir: Path, ctx: Context
) -> list[str]:
    md = ["## 3. Sensitivity", ""]
    md += [
        "One parameter at a time, every other at its default, `bpda-gmm` on "
        f"{', '.join(suite.sensitivity)}. Plots: F1, duplicates and ATE against the parameter "
        "per data set (mean ± std over seeds; the dotted line is the current default).",
        "",
    ]
    for key, values in suite.grid:
        per = sens.get(key) or {}
        if not per:
            continue
        png = f"sensitivity_{key.replace('.', '_')}.png"
        plot_sensitivity(key, per, out_dir / png)
        md += [f"### `{key}`", "", f"![{key}]({png})", ""]
        md.append("| value | " + " | ".join(f"F1 {d}" for d in per) + " | mean F1 | mean ATE (m) |")
        md.append("|---|" + "---|" * (len(per) + 2))
        for v in values:
            cells = []
            for d in per:
                row = next((r for r in per[d] if r["value"] == v), None)
                cells.append(
                    "n/a"
                    if row is None or row.get("landmark_f1") is None
                    else f"{row['landmark_f1']:.3f} ± {row['landmark_f1_std']:.3f}"
                )
            mf1 = _mean_over_datasets(per, v, "landmark_f1")
            mate = _mean_over_datasets(per, v, "ate_rmse")
            mark = " (default)" if v == default_value(key) else ""
            md.append(f"| {v:g}{mark} | " + " | ".join(cells) + f" | {_num(mf1)} | {_num(mate)} |")
        md += ["", ctx.caption(suite.sensitivity_seeds), ""]
    bands = alpha_ranges(sens)
    if bands:
        md += [f"**Range of `alpha` where F1 stays within {F1_BAND} of its best**", ""]
        md += ["| data set | best alpha | best F1 | range | note |", "|---|---|---|---|---|"]
        for d, b in bands.items():
            if b is None:
                continue
            notes = []
            if b["open_low"]:
                notes.append("reaches the lowest value tried")
            if b["open_high"]:
                notes.append("reaches the highest value tried")
            if not b["contiguous"]:
                notes.append("other values outside the range are within the band too")
            md.append(
                f"| {d} | {b['best_value']:g} | {b['best_f1']:.3f} | "
                f"{b['low']:g} – {b['high']:g} | {'; '.join(notes)} |"
            )
        md += ["", ctx.caption(suite.sensitivity_seeds), ""]
    rec = recommended_defaults(sens, suite.grid)
    if rec:
        md += ["### Recommended defaults", ""]
        if len(suite.sensitivity_seeds) < 2:
            md += [
                "**Caution:** this suite runs one seed per value. F1 differences of a few "
                "thousandths are a single landmark here and smaller than the seed-to-seed "
                "spread of the comparison (its ± columns): take the defaults from a suite with "
                "several seeds per value (the full suite).",
                "",
            ]
        md += [
            "The defaults of the configuration (`core/config.py`) are chosen from this study: "
            "per parameter, the value with the highest F1 averaged over the data sets above, "
            f"values within {F1_TIE} of it counting as a tie broken by the lower mean ATE "
            f"(mean ATEs within {ATE_TIE:.0%} or {ATE_TIE_ABS * 1000:g} mm of the lowest tie "
            "again, and the value closest to the current default wins). "
            "Where the current default differs from the recommendation, the table says so.",
            "",
            "| parameter | current default | recommended | mean F1 (rec.) | mean F1 (default) "
            "| mean ATE (rec.) | mean ATE (default) | tied values |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in rec:
            same = "" if r["recommended"] == r["current_default"] else " **(differs)**"
            md.append(
                f"| `{r['key']}` | {r['current_default']:g} | {r['recommended']:g}{same} | "
                f"{_num(r['mean_f1'])} | {_num(r['default_mean_f1'])} | {_num(r['mean_ate'])} | "
                f"{_num(r['default_mean_ate'])} | {', '.join(f'{v:g}' for v in r['tied_values'])} |"
            )
        md += ["", ctx.caption(suite.sensitivity_seeds), ""]
    return md


def _scaling_md(
    suite: Suite,
    res: dict[RunSpec, RunResult],
    out_dir: Path,
    ctx: Context,
    data: dict[str, Any],
) -> list[str]:
    md: list[str] = []
    sc_spec, log_spec = suite.scaling_spec(), suite.log_spec()
    ratios = time_ratios(suite, res)
    profiles = backend_profiles(suite, res)
    if not (sc_spec or log_spec or ratios or profiles):
        return md
    md += ["## 4. How the cost grows", ""]
    sc = res.get(sc_spec) if sc_spec else None
    if sc is not None and sc.ok:
        m = sc.metrics
        plot_association_scaling(m, out_dir / "scaling_association.png")
        md += [
            "### Association time per detection against the size of the map",
            "",
            f"Synthetic maps at a constant density of {m['density_per_m2']} landmarks per m² "
            "(the world grows with the map, so a gate holds as many landmarks as in the "
            f"simulated worlds), {m['frames']} frames of detections at random poses per size, "
            f"associated by `{m['strategy']}` through the estimator's front-end "
            "(`app/bench_scaling.py` explains the set-up). Per-detection time = the frame's "
            "association time / its detections; p50 and p95 over frames (wall clock, and 'CPU': "
            "this process's CPU time, which leaves out time other processes hold the CPU). "
            "'steady': the spatial "
            "index just rebuilt; 'pending': the most moved landmarks it tolerates before a "
            "rebuild (searched by brute force).",
            "",
            "![association scaling](scaling_association.png)",
            "",
            "| landmarks | world (m) | detections/frame | gated candidates/detection | "
            "p50 (ms) | p95 (ms) | p95 CPU (ms) | pending | p50 pending (ms) | "
            "p95 pending (ms) | p95 pending CPU (ms) | build (s) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for k, n in enumerate(m["landmarks"]):
            md.append(
                f"| {n:,} | {m['world_side_m'][k]:.0f} | "
                f"{m['steady_detections_per_frame'][k]:.1f} | {m['steady_candidates'][k]:.2f} | "
                f"{m['steady_p50_ms'][k]:.3f} | {m['steady_p95_ms'][k]:.3f} | "
                f"{m['steady_p95_cpu_ms'][k]:.3f} | {m['pending'][k]:,} | "
                f"{m['pending_p50_ms'][k]:.3f} | {m['pending_p95_ms'][k]:.3f} | "
                f"{m['pending_p95_cpu_ms'][k]:.3f} | {m['build_s'][k]:.1f} |"
            )
        md += ["", ctx.caption([sc.spec.seed]), ""]
        g = m.get("growth_1k_100k")
        if g:
            hi = m["landmarks"].index(g["to"])
            md.append(
                f"Acceptance (issue #7: from {g['from']:,} to {g['to']:,} landmarks p95 grows "
                f"< 3x and stays < 1 ms at {g['to']:,}):"
            )
            md.append("")
            for state in ("steady", "pending"):
                for clock, name in (("", "wall clock"), ("_cpu", "CPU time")):
                    p95 = m[f"{state}_p95{clock}_ms"][hi]
                    ratio = g[f"{state}{clock}"]
                    md.append(
                        f"- index {state}, {name}: p95 grows {ratio:.2f}x "
                        f"({'meets' if ratio < 3.0 else 'misses'} < 3x) and is {p95:.3f} ms "
                        f"at {g['to']:,} ({'meets' if p95 < 1.0 else 'misses'} < 1 ms)."
                    )
            md.append("")
        data["scaling"] = m
    elif sc is not None:
        md += [f"- association scaling failed: {sc.error}", ""]
    if profiles:
        plot_backend(profiles, out_dir / "scaling_backend.png")
        md += [
            "### Back-end time per frame against trajectory length",
            "",
            f"From the comparison runs (seed {suite.seeds[0]}): mean back-end milliseconds of "
            "log-spaced bins of frames (solid: bpda-gmm, dotted: oracle).",
            "",
            "![back-end time](scaling_backend.png)",
            "",
            "| data set | strategy | frames | first 10% (ms/frame) | last 10% (ms/frame) | "
            "growth |",
            "|---|---|---|---|---|---|",
        ]
        for d, by in profiles.items():
            for s, p in by.items():
                first, last = _ends(p)
                growth = last / first if first and last else None
                md.append(
                    f"| {d} | {s} | {int(p['frame'][-1])} | {_num(first, '.2f')} | "
                    f"{_num(last, '.2f')} | {_num(growth, '.1f')}x |"
                )
        md += ["", ctx.caption(suite.seeds[:1]), ""]
        data["backend_profiles"] = profiles
    if ratios:
        md += [
            "### Total time of bpda-gmm relative to the oracle",
            "",
            "Run time of `bpda-gmm` over that of `oracle` on the same data and seed in this "
            "suite run (mean ± std over seeds).",
            "",
            "| data set | bpda-gmm (s) | oracle (s) | ratio |",
            "|---|---|---|---|",
        ]
        for d, r in ratios.items():
            md.append(
                f"| {d} | {r['bpda_gmm_s']:.1f} | {r['oracle_s']:.1f} | "
                f"{r['ratio']:.2f} ± {r['ratio_std']:.2f} |"
            )
        md += ["", ctx.caption(suite.seeds), ""]
        data["time_ratio_bpda_gmm_to_oracle"] = ratios
    lo = res.get(log_spec) if log_spec else None
    if lo is not None and lo.ok:
        m = lo.metrics
        md += [
            "### Logging overhead",
            "",
            f"`bpda-gmm` on {m['dataset']} ({m['frames']} frames) without and with a run log "
            f"(`run(..., log=...)`), alternated {m['repeats']} time(s); ratio of the medians.",
            "",
            "| without log (s) | with log (s) | ratio | log size (MB) | same association |",
            "|---|---|---|---|---|",
            f"| {statistics.median(m['without_log_s']):.2f} | "
            f"{statistics.median(m['with_log_s']):.2f} | {m['ratio']:.2f} | "
            f"{m['log_bytes'] / 1e6:.1f} | {'yes' if m['same_metrics'] else 'no'} |",
            "",
            ctx.caption([lo.spec.seed]),
            "",
        ]
        data["log_overhead"] = m
    elif lo is not None:
        md += [f"- logging overhead failed: {lo.error}", ""]
    return md


def _ends(p: dict[str, list[float]]) -> tuple[float | None, float | None]:
    """Mean back-end ms over the first and the last 10% of frames (from the bins)."""
    frames, ms = p.get("frame") or [], p.get("backend_ms") or []
    if not frames:
        return None, None
    n = frames[-1]
    starts = [0.0, *frames[:-1]]
    first = [(hi - lo, v) for lo, hi, v in zip(starts, frames, ms, strict=True) if hi <= 0.1 * n]
    last = [(hi - lo, v) for lo, hi, v in zip(starts, frames, ms, strict=True) if lo >= 0.9 * n]
    if not first:
        first = [(frames[0], ms[0])]
    if not last:
        last = [(frames[-1] - starts[-1], ms[-1])]

    def wmean(xs: list[tuple[float, float]]) -> float:
        return sum(w * v for w, v in xs) / sum(w for w, _ in xs)

    return wmean(first), wmean(last)
